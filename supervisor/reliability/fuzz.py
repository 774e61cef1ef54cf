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

The parts, each importable from here: the runner (:mod:`.fuzz_runner`), the wire formats'
inputs and targets (:mod:`.fuzz_wire`), the file formats' (:mod:`.fuzz_files`).
"""

from __future__ import annotations

import contextlib
import tempfile
from collections.abc import Iterator
from pathlib import Path

from crguard.drivers.base import MalformedInput
from crguard.drivers.protocol_udp import decode_command_packet, decode_string_packet

from .fuzz_files import (
    REPLAY_COLUMNS,
    _Scratch,
    config_targets,
    mutated_csv,
    mutated_tree,
    replay_target,
    yaml_file_inputs,
    yaml_values,
)
from .fuzz_runner import KEPT_EXAMPLES, SHOWN_INPUT, FuzzTally, FuzzTarget, fuzz
from .fuzz_wire import (
    bus_messages,
    can_driver_target,
    can_frames,
    can_protocol_target,
    command_packet_fields,
    f32,
    i32,
    mutated_bytes,
    string_packet_fields,
    u32,
    u64,
    udp_command_inputs,
    udp_driver_target,
    udp_string_inputs,
)

__all__ = [
    "KEPT_EXAMPLES", "REPLAY_COLUMNS", "SHOWN_INPUT", "FuzzTally", "FuzzTarget", "bus_messages",
    "can_driver_target", "can_frames", "can_protocol_target", "command_packet_fields",
    "config_targets", "decoder_targets", "f32", "fuzz", "i32", "mutated_bytes", "mutated_csv",
    "mutated_tree", "replay_target", "string_packet_fields", "u32", "u64", "udp_command_inputs",
    "udp_driver_target", "udp_string_inputs", "yaml_file_inputs", "yaml_values",
]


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
