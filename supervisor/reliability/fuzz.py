"""Fuzz harness of crguard's decoders: each one, its documented refusal, and hypothesis
strategies of generated and mutated inputs (the REST checks: :mod:`.rest`).

A decoder *refuses* bad input with its documented error type (`MalformedInput` for the UDP
and CAN wire formats, `ConfigError` for service and robot files and `--set` overrides,
`ScenarioError` for scenario files, `ReplayInputError` for replay CSVs); anything else it
raises is *uncaught* (a bug). The receive drivers must raise nothing at all and count every
frame or datagram they read (``received == accepted + dropped``, `DriverCounters`).

`fuzz(target, n)` runs one `FuzzTarget` over ``n`` hypothesis examples and returns its
`FuzzTally`; `decoder_targets()` opens every target (the drivers on python-can's `virtual`
bus and a loopback UDP socket). Used by `tests/reliability/` (CI sizes) and
`benchmarks/reliability.py` (100,000 inputs). Test-support module: it imports hypothesis (the
``dev`` extra).
"""

from __future__ import annotations

import contextlib
import copy
import csv
import io
import socket
import tempfile
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can
import yaml
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st

from crguard.configs import shipped
from crguard.drivers.base import Driver, MalformedInput
from crguard.drivers.can_bus import CanBusConfig
from crguard.drivers.can_motor import CanMotorConfig, CanMotorDriver
from crguard.drivers.can_skin import CanSkinConfig, CanSkinDriver
from crguard.drivers.command_types import ComplianceMode, Heartbeat, QuickStop
from crguard.drivers.protocol_can import (
    MOTOR_STATE_BASE_ID,
    SKIN_DISK_BASE_ID,
    CanCommandAssembler,
    CanProtocol,
)
from crguard.drivers.protocol_udp import (
    COMMAND_BODY,
    COMMAND_MAGIC,
    PROTOCOL_VERSION,
    RECEIVE_BUFFER_SIZE,
    STRING_BODY,
    STRING_MAGIC,
    decode_command_packet,
    decode_string_packet,
    encode_command_packet,
    encode_string_packet,
)
from crguard.drivers.sim.scenario import ScenarioError, load_scenario
from crguard.drivers.udp_strings import UdpStringEncoderConfig, UdpStringEncoderDriver
from crguard.estimators.offline.replay import ReplayInputError, load_columns
from crguard.segments.config import ConfigError
from crguard.supervisor.config import load_robot_file, load_service_config

#: uncaught exceptions kept per target as examples (type, message, input excerpt)
KEPT_EXAMPLES = 5
#: characters of an input shown beside an uncaught exception
SHOWN_INPUT = 200


# -- tallies and the runner -----------------------------------------------------------------
@dataclass
class FuzzTally:
    """Counts of one target's run: inputs fed, refused with the documented error, accepted,
    uncaught (any other exception) and miscounted (a driver's counters that do not add up)."""

    target: str
    inputs: int = 0
    refused: int = 0
    accepted: int = 0
    uncaught: int = 0
    miscounted: int = 0
    seconds: float = 0.0
    examples: list[str] = field(default_factory=list)
    driver_counters: dict[str, int] = field(default_factory=dict)

    def keep(self, what: str) -> None:
        """Keep the description of a failure (the first few only)."""
        if len(self.examples) < KEPT_EXAMPLES:
            self.examples.append(what)

    def as_dict(self) -> dict[str, Any]:
        """Plain copy for JSON output."""
        return {"inputs": self.inputs, "refused": self.refused, "accepted": self.accepted,
                "uncaught": self.uncaught, "miscounted": self.miscounted,
                "seconds": round(self.seconds, 2), "examples": list(self.examples),
                **({"driver_counters": dict(self.driver_counters)} if self.driver_counters
                   else {})}


@dataclass(frozen=True)
class FuzzTarget:
    """One decoder under fuzz: its inputs (`strategy`), how one input is fed (`feed`, which
    returns False when a driver's counters do not add up), and its documented refusal."""

    name: str
    strategy: st.SearchStrategy[Any]
    feed: Callable[[Any], object]
    refusal: tuple[type[BaseException], ...] = ()
    counters: Callable[[], dict[str, int]] | None = None
    """A driver target's counters after the run (its malformed inputs are counted there)."""


def fuzz(target: FuzzTarget, max_examples: int, *, derandomize: bool = False) -> FuzzTally:
    """Feed `target` with up to `max_examples` hypothesis inputs; no exception escapes, each
    outcome is counted in the returned tally (hypothesis may stop early on a small space)."""
    tally = FuzzTally(target.name)

    @settings(max_examples=max_examples, database=None, deadline=None,
              derandomize=derandomize, phases=[Phase.generate],
              suppress_health_check=list(HealthCheck))
    @given(target.strategy)
    def run(value: Any) -> None:
        tally.inputs += 1
        try:
            counted = target.feed(value)
        except target.refusal:
            tally.refused += 1
            return
        except Exception as exc:  # the finding: anything else is a bug
            tally.uncaught += 1
            tally.keep(f"{type(exc).__name__}: {str(exc)[:200]} <- {repr(value)[:SHOWN_INPUT]}")
            return
        tally.accepted += 1
        if counted is False:
            tally.miscounted += 1
            tally.keep(f"counters do not add up <- {repr(value)[:SHOWN_INPUT]}")

    t0 = time.perf_counter()
    run()
    tally.seconds = time.perf_counter() - t0
    if target.counters is not None:
        tally.driver_counters = target.counters()
    return tally


# -- byte and text mutation -----------------------------------------------------------------
@st.composite
def mutated_bytes(draw: st.DrawFn, seed: bytes, max_edits: int = 4) -> bytes:
    """`seed` after 1…`max_edits` edits: bit flips, byte overwrites with boundary values,
    insertions, deletions, duplicated spans and truncation."""
    data = bytearray(seed)
    for _ in range(draw(st.integers(1, max_edits))):
        n = len(data)
        op = draw(st.sampled_from(("flip", "set", "insert", "delete", "dup", "truncate")))
        at = draw(st.integers(0, max(0, n - 1)))
        if op == "flip" and n:
            data[at] ^= 1 << draw(st.integers(0, 7))
        elif op == "set" and n:
            data[at] = draw(st.sampled_from((0x00, 0x01, 0x7F, 0x80, 0xFF, 0x0A, 0x22, 0x3A)))
        elif op == "insert":
            data[at:at] = draw(st.binary(min_size=1, max_size=16))
        elif op == "delete" and n:
            del data[at:at + draw(st.integers(1, 16))]
        elif op == "dup" and n:
            span = data[at:at + draw(st.integers(1, 32))]
            data[at:at] = span
        elif op == "truncate":
            del data[at:]
    return bytes(data)


_CRC_SIZE = 4


def _with_crc(body: bytes) -> bytes:
    """`body` (all but the trailing CRC-32) with its CRC appended, as the senders do."""
    import zlib

    return body + zlib.crc32(body).to_bytes(_CRC_SIZE, "little")


def _resealed(packet: st.SearchStrategy[bytes]) -> st.SearchStrategy[bytes]:
    """Mutated packets with a valid CRC over their mutated body, so the decode goes past the
    CRC check to the fields (a packet of under 4 bytes is left as it is)."""
    return packet.map(lambda b: _with_crc(b[:-_CRC_SIZE]) if len(b) > _CRC_SIZE else b)


u32 = st.integers(0, 2**32 - 1)
u64 = st.integers(0, 2**64 - 1)
i32 = st.integers(-(2**31), 2**31 - 1)
f32 = st.floats(width=32)  # NaN and ±inf included


def string_packet_fields() -> st.SearchStrategy[bytes]:
    """String-encoder packets packed field by field with any value each field's type holds
    (version, flags and reserved too), with a valid CRC."""
    return st.builds(
        lambda v, fl, r, seq, t, c: _with_crc(STRING_BODY.pack(STRING_MAGIC, v, fl, r, seq, t,
                                                               *c)),
        st.sampled_from((PROTOCOL_VERSION, PROTOCOL_VERSION, 0, 2, 255)), st.integers(0, 255),
        st.sampled_from((0, 0, 0, 1, 0xFFFF)), u32, u64, st.tuples(i32, i32, i32, i32))


def command_packet_fields() -> st.SearchStrategy[bytes]:
    """Command packets packed field by field (any kind, code, float incl. NaN/inf), valid CRC."""
    return st.builds(
        lambda kind, r, seq, t, code, seg, disk, fs: _with_crc(COMMAND_BODY.pack(
            COMMAND_MAGIC, PROTOCOL_VERSION, kind, r, seq, t, code, seg, disk, *fs)),
        st.sampled_from((1, 2, 3, 0, 4, 255)), st.sampled_from((0, 0, 0, 1)), u32, u64,
        st.integers(0, 0xFFFF), st.integers(0, 255), st.integers(0, 255),
        st.tuples(f32, f32, f32, f32, f32, f32))


_STRING_SEED = encode_string_packet(7, 1000, (1, -2, 3, -4), 0b0101)
_COMMAND_SEEDS = [encode_command_packet(7, 1000, c) for c in (
    Heartbeat(1), QuickStop(3), ComplianceMode(True, 1.0, 20.0, 0.0, (0.0, 0.0, 1.0), 1, 4),
    ComplianceMode(False))]


def udp_string_inputs() -> st.SearchStrategy[bytes]:
    """Datagrams for the string-encoder decoder: random bytes, field-level packets, and
    mutated valid packets with and without a repaired CRC."""
    mutated = mutated_bytes(_STRING_SEED)
    return st.one_of(st.binary(max_size=96), string_packet_fields(), mutated,
                     _resealed(mutated))


def udp_command_inputs() -> st.SearchStrategy[bytes]:
    """Datagrams for the command decoder (the simulated robot's and a controller's input)."""
    mutated = st.sampled_from(_COMMAND_SEEDS).flatmap(mutated_bytes)
    return st.one_of(st.binary(max_size=96), command_packet_fields(), mutated,
                     _resealed(mutated))


# -- CAN ------------------------------------------------------------------------------------
def can_frames(protocol: CanProtocol) -> st.SearchStrategy[tuple[int, bytes]]:
    """(identifier, payload) pairs: crguard's identifiers with payloads of their length or any
    other, and any 11-bit identifier."""
    known = sorted(protocol.frame_ids)
    frame_id = st.one_of(st.sampled_from(known), st.integers(0, 0x7FF))
    return st.tuples(frame_id, st.binary(max_size=8)) | st.sampled_from(known).flatmap(
        lambda fid: st.tuples(st.just(fid), st.binary(min_size=protocol.expected_dlc(fid),
                                                      max_size=protocol.expected_dlc(fid))))


def can_protocol_target() -> FuzzTarget:
    """The CAN decoders (motor state, skin disk, command assembly, generic signals)."""
    protocol = CanProtocol()
    assembler = CanCommandAssembler(protocol)

    def feed(frame: tuple[int, bytes]) -> None:
        frame_id, data = frame
        if MOTOR_STATE_BASE_ID <= frame_id < SKIN_DISK_BASE_ID:
            protocol.decode_motor_state(frame_id, bytearray(data))
        elif SKIN_DISK_BASE_ID <= frame_id < SKIN_DISK_BASE_ID + 0x100:
            protocol.decode_skin_disk(frame_id, bytearray(data))
        elif CanCommandAssembler.is_command_id(frame_id):
            assembler.feed(frame_id, bytearray(data))
        else:
            protocol.decode_signals(frame_id, bytearray(data))

    return FuzzTarget("can_frames", can_frames(protocol), feed, (MalformedInput,))


def bus_messages(protocol: CanProtocol) -> st.SearchStrategy[list[can.Message]]:
    """Batches of python-can messages as a bus delivers them: data frames of crguard's ids and
    others, extended ids, remote and error frames, any length 0…8."""
    def message(frame: tuple[int, bytes], extended: bool, remote: bool, error: bool,
                high: int) -> can.Message:
        frame_id, data = frame
        return can.Message(arbitration_id=frame_id | (high << 11 if extended else 0),
                           is_extended_id=extended, is_remote_frame=remote,
                           is_error_frame=error, data=data, dlc=len(data), check=False)

    weighted = st.sampled_from((False, False, False, True))
    one = st.builds(message, can_frames(protocol), weighted, weighted, weighted,
                    st.integers(0, 2**18 - 1))
    return st.lists(one, min_size=1, max_size=8)


def _counts_add_up(driver: Driver[Any]) -> bool:
    c = driver.counters
    return c.received == c.accepted + c.dropped and c.dropped == c.malformed + c.late


@contextlib.contextmanager
def can_driver_target() -> Iterator[FuzzTarget]:
    """The CAN receive drivers (motor, skin) on a python-can `virtual` bus of their own; each
    input is a batch of frames sent on the bus, then one poll of both drivers."""
    bus = CanBusConfig(interface="virtual", channel=f"crguard-fuzz-{uuid.uuid4().hex[:8]}")
    motor = CanMotorDriver(CanMotorConfig(bus=bus, axes=(0, 1, 2, 3)))
    skin = CanSkinDriver(CanSkinConfig(bus=bus, disks=tuple(range(6))))
    with motor, skin, bus.open_bus() as sender:
        def feed(batch: list[can.Message]) -> bool:
            for msg in batch:
                sender.send(msg)
            motor.poll()
            skin.poll()
            return _counts_add_up(motor) and _counts_add_up(skin)

        def counters() -> dict[str, int]:
            both = (motor.counters_dict(), skin.counters_dict())
            return {k: both[0][k] + both[1][k] for k in both[0]}

        yield FuzzTarget("can_drivers", bus_messages(motor.protocol), feed, counters=counters)


@contextlib.contextmanager
def udp_driver_target() -> Iterator[FuzzTarget]:
    """The string-encoder receive driver on a loopback UDP socket; each input is a few
    datagrams (fuzzed packets, some larger than the receive buffer), then polls until the
    driver has read them all."""
    driver = UdpStringEncoderDriver(UdpStringEncoderConfig(bind_host="127.0.0.1", bind_port=0))
    big = st.binary(min_size=RECEIVE_BUFFER_SIZE - 8, max_size=RECEIVE_BUFFER_SIZE + 64)
    datagrams = st.lists(udp_string_inputs() | big, min_size=1, max_size=4)
    with driver, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
        address = driver.bound_address

        def feed(batch: list[bytes]) -> bool:
            before = driver.counters.received
            for datagram in batch:
                sender.sendto(datagram, address)
            deadline = time.monotonic() + 1.0
            while driver.counters.received - before < len(batch):
                driver.poll()
                if time.monotonic() > deadline:
                    return False  # a datagram sent on loopback was never counted
            return _counts_add_up(driver)

        yield FuzzTarget("udp_driver", datagrams, feed, counters=driver.counters_dict)


# -- YAML files -----------------------------------------------------------------------------
def _paths(node: Any, prefix: tuple[Any, ...] = ()) -> list[tuple[Any, ...]]:
    """Every node's path (dict keys and list indices) in a parsed YAML tree, root first."""
    out = [prefix]
    if isinstance(node, dict):
        for k, v in node.items():
            out += _paths(v, (*prefix, k))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            out += _paths(v, (*prefix, i))
    return out


yaml_values: st.SearchStrategy[Any] = st.recursive(
    st.none() | st.booleans() | st.integers() | st.integers(-10, 10)
    | st.sampled_from((10**400, -(10**400), 2**63, 0, -1)) | st.floats()
    | st.text(max_size=12) | st.sampled_from(("", "nan", "inf", "-1e999", "1e999", "0x10")),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner,
                                                                max_size=3),
    max_leaves=6)
"""Any value a YAML file can hold, with the boundary cases of numbers and strings."""


@st.composite
def mutated_tree(draw: st.DrawFn, tree: Any, max_edits: int = 3) -> Any:
    """A parsed YAML tree after 1…`max_edits` structural edits: a node replaced by any value,
    a key or item removed, an unknown key added, a list emptied or an item repeated."""
    tree = copy.deepcopy(tree)
    for _ in range(draw(st.integers(1, max_edits))):
        path = draw(st.sampled_from(_paths(tree)))
        if not path:
            continue
        parent = tree
        for part in path[:-1]:
            parent = parent[part]
        leaf = path[-1]
        op = draw(st.sampled_from(("replace", "replace", "replace", "delete", "add", "dup",
                                   "empty")))
        if op == "replace":
            parent[leaf] = draw(yaml_values)
        elif op == "delete":
            del parent[leaf]
        elif op == "add" and isinstance(parent[leaf], dict):
            parent[leaf][draw(st.text(min_size=1, max_size=8))] = draw(yaml_values)
        elif op == "dup" and isinstance(parent[leaf], list) and parent[leaf]:
            parent[leaf].append(copy.deepcopy(parent[leaf][0]))
        elif op == "empty" and isinstance(parent[leaf], list | dict):
            parent[leaf] = type(parent[leaf])()
    return tree


def yaml_file_inputs(seed_text: str) -> st.SearchStrategy[bytes]:
    """File contents: the seed's tree after structural edits (dumped as YAML), the seed's
    bytes after byte edits (also invalid UTF-8), or random text."""
    tree = yaml.safe_load(seed_text)
    structural = mutated_tree(tree).map(
        lambda t: yaml.safe_dump(t, allow_unicode=True, sort_keys=False).encode())
    return st.one_of(structural, structural, mutated_bytes(seed_text.encode(), 6),
                     st.text(max_size=200).map(str.encode))


class _Scratch:
    """A temporary folder where each input is written as a file before it is loaded."""

    def __init__(self, root: Path) -> None:
        self.root = root

    def write(self, name: str, data: bytes) -> Path:
        path = self.root / name
        path.write_bytes(data)
        return path


def _service_seed(name: str) -> str:
    """A shipped service file with its robot file's path made absolute (inputs are loaded
    from a temporary folder)."""
    text = shipped("service", name).read_text()
    robot = shipped("robots", "reference.yaml")
    return "\n".join(f"robot_file: {robot}" if line.startswith("robot_file:") else line
                     for line in text.splitlines())


def config_targets(scratch: _Scratch) -> list[FuzzTarget]:
    """Service files, robot files, `--set` overrides and scenario files, each through the
    loader the CLI uses."""
    service_seeds = st.sampled_from(("sim.yaml", "robot.yaml")).map(_service_seed)
    robot_seed = shipped("robots", "reference.yaml").read_text()
    scenarios = sorted(p.name for p in shipped("scenarios").glob("*.yaml"))
    scenario_seeds = st.sampled_from(scenarios).map(
        lambda n: shipped("scenarios", n).read_text())

    def service(data: bytes) -> None:
        load_service_config(scratch.write("service.yaml", data))

    def robot(data: bytes) -> None:
        load_robot_file(scratch.write("robot.yaml", data))

    def scenario(data: bytes) -> None:
        load_scenario(scratch.write("scenario.yaml", data))

    sim = shipped("service", "sim.yaml")
    keys = sorted({".".join(map(str, p)) for p in _paths(yaml.safe_load(sim.read_text())) if p})
    robot_keys = sorted("robot." + ".".join(map(str, p))
                        for p in _paths(yaml.safe_load(robot_seed).get("robot", {})) if p)
    key = st.sampled_from(keys + robot_keys) | st.text(max_size=20)
    value = yaml_values.map(lambda v: yaml.safe_dump(v, default_flow_style=True).strip()
                            .removesuffix("\n...")) | st.text(max_size=20)
    item = st.builds(lambda k, sep, v: f"{k}{sep}{v}", key, st.sampled_from(("=", "=", "")),
                     value)

    def overrides(items: list[str]) -> None:
        load_service_config(sim, items)

    return [
        FuzzTarget("service_config", service_seeds.flatmap(yaml_file_inputs), service,
                   (ConfigError,)),
        FuzzTarget("robot_config", yaml_file_inputs(robot_seed), robot, (ConfigError,)),
        FuzzTarget("service_overrides", st.lists(item, min_size=1, max_size=3), overrides,
                   (ConfigError,)),
        FuzzTarget("scenario", scenario_seeds.flatmap(yaml_file_inputs), scenario,
                   (ScenarioError,)),
    ]


# -- replay CSV -----------------------------------------------------------------------------
REPLAY_COLUMNS = ("distal.q0", "distal.q1", "distal.tau0", "distal.tau1")
"""The columns the replay CSV fuzz asks `load_columns` for."""


def _replay_seed() -> list[list[str]]:
    """A small valid replay CSV (header and six rows) as rows of cells."""
    header = ["t", *REPLAY_COLUMNS, "note"]
    rows = [[f"{0.001 * k:.3f}", "0.1", "-0.02", "0.5", "-0.3", f"s{k}"] for k in range(6)]
    return [header, *rows]


def _csv_text(rows: Sequence[Sequence[str]]) -> bytes:
    out = io.StringIO()
    csv.writer(out).writerows(rows)
    return out.getvalue().encode()


@st.composite
def mutated_csv(draw: st.DrawFn) -> bytes:
    """The seed CSV with 1…4 cell, row or header edits (any text, numbers, NaN, inf, empty
    cells, missing or repeated rows, renamed columns)."""
    rows = [list(r) for r in _replay_seed()]
    cell = st.sampled_from(("", "nan", "NaN", "inf", "-inf", "1e999", "0.0", "0.001", "-1",
                            "x", " 1", "1,2")) | st.text(max_size=8)
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(("cell", "cell", "drop_row", "dup_row", "extra_cell",
                                   "drop_cell", "header")))
        r = draw(st.integers(0, len(rows) - 1)) if rows else 0
        if not rows:
            break
        if op == "cell" and rows[r]:
            rows[r][draw(st.integers(0, len(rows[r]) - 1))] = draw(cell)
        elif op == "drop_row":
            del rows[r]
        elif op == "dup_row":
            rows.insert(r, list(rows[r]))
        elif op == "extra_cell":
            rows[r].append(draw(cell))
        elif op == "drop_cell" and rows[r]:
            rows[r].pop()
        elif op == "header" and rows[0]:
            rows[0][draw(st.integers(0, len(rows[0]) - 1))] = draw(cell)
    return _csv_text(rows)


def replay_target(scratch: _Scratch) -> FuzzTarget:
    """Replay CSVs through `load_columns` (the replay's and the calibration's reader)."""
    seed = _csv_text(_replay_seed())
    inputs = st.one_of(mutated_csv(), mutated_csv(), mutated_bytes(seed, 6),
                       st.binary(max_size=120))

    def feed(data: bytes) -> None:
        load_columns(scratch.write("replay.csv", data), REPLAY_COLUMNS)

    return FuzzTarget("replay_csv", inputs, feed, (ReplayInputError,))


# -- all decoders ---------------------------------------------------------------------------
@contextlib.contextmanager
def decoder_targets() -> Iterator[list[FuzzTarget]]:
    """Every decoder target, opened (buses, sockets, a scratch folder) for the `with` block."""
    with contextlib.ExitStack() as stack:
        scratch = _Scratch(Path(stack.enter_context(
            tempfile.TemporaryDirectory(prefix="crguard-fuzz-"))))
        targets = [
            FuzzTarget("udp_string_packet", udp_string_inputs(), decode_string_packet,
                       (MalformedInput,)),
            FuzzTarget("udp_command_packet", udp_command_inputs(), decode_command_packet,
                       (MalformedInput,)),
            can_protocol_target(),
            stack.enter_context(can_driver_target()),
            stack.enter_context(udp_driver_target()),
            *config_targets(scratch),
            replay_target(scratch),
        ]
        yield targets
