"""Driver benchmarks: decode throughput per protocol (msgs/s), emission-to-sample latency (µs).

Throughput: the protocol decoder alone on valid messages, and the whole driver drain (socket
or bus read + decode + counters) on a backlog. Per-frame cost (µs, median of 7 batches): the
CAN motor and skin decoders against cantools' generic `Message.decode` of the same DBC
message, interleaved in one loop (``can_decode_us``), and python-can's `recv(0.0)` on the
`virtual` bus with and without a backlog (``can_recv_us``). Latency: an emitter sends one
message, the driver is polled in a busy loop until its `latest()` shows it; loopback UDP and
the python-can `virtual` bus (plus `udp_multicast` where it opens). Shared bus
(``poll_motor_and_skin_udp_multicast_us``): a cycle's poll of a motor and a skin driver, each on
its own bus against both on one CanBusHub, alternating. A 200 Hz cycle's motor poll (20 frames)
with each ``current_reading`` (``poll_motor_by_current_reading_us``). Each figure is the median of
`--repeats` runs. The last line printed is one JSON object.

    python benchmarks/bench_drivers.py [--repeats 5] [--latency-samples 2000]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
import uuid
from collections.abc import Callable
from typing import Any

from crguard.drivers.can_bus import CanBusConfig
from crguard.drivers.can_motor import CanMotorConfig, CanMotorDriver
from crguard.drivers.can_skin import CanSkinConfig, CanSkinDriver
from crguard.drivers.command_types import ComplianceMode, Heartbeat
from crguard.drivers.protocol_can import (
    CanCommandAssembler,
    CanProtocol,
    MotorFrame,
    MotorStatus,
    load_database,
)
from crguard.drivers.protocol_udp import (
    decode_command_packet,
    decode_string_packet,
    encode_command_packet,
    encode_string_packet,
)
from crguard.drivers.sim.transport import CanSimPort, UdpStringEmitter
from crguard.drivers.udp_io import UdpTarget
from crguard.drivers.udp_strings import UdpStringEncoderConfig, UdpStringEncoderDriver


def _rate(fn: Callable[[], None], n: int) -> float:
    t0 = time.perf_counter()
    fn()
    return n / (time.perf_counter() - t0)


def decode_throughput(n: int) -> dict[str, float]:
    """Messages per second through each decoder (valid input)."""
    string = encode_string_packet(1, 2, (3, 4, 5, 6))
    command = encode_command_packet(1, 2, ComplianceMode(True, 1.0, 40.0, 0.0, (0.0, 0.0, 1.0)))
    protocol = CanProtocol()
    motor_id, motor = protocol.encode_motor_state(2, 123456, 0.75)
    skin_id, skin = protocol.encode_skin_disk(3, True, 0.02, 3.5)
    hb_id, hb = protocol.encode_command(Heartbeat(1), 0)[0]
    assembler = CanCommandAssembler(protocol)
    motor_data, skin_data = bytearray(motor), bytearray(skin)

    def run(decode: Callable[[], object]) -> Callable[[], None]:
        def loop() -> None:
            for _ in range(n):
                decode()
        return loop

    return {
        "udp_strings": _rate(run(lambda: decode_string_packet(string)), n),
        "udp_commands": _rate(run(lambda: decode_command_packet(command)), n),
        "can_motor": _rate(run(lambda: protocol.decode_motor_state(motor_id, motor_data)), n),
        "can_skin": _rate(run(lambda: protocol.decode_skin_disk(skin_id, skin_data)), n),
        "can_commands": _rate(run(lambda: assembler.feed(hb_id, hb)), n),
    }


def _per_call_us(fns: dict[str, Callable[[], object]], n: int, batches: int = 7
                 ) -> dict[str, float]:
    """Median over batches of µs per call; the functions take turns batch by batch."""
    samples: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(batches):
        for key, fn in fns.items():
            t0 = time.perf_counter()
            for _ in range(n):
                fn()
            samples[key].append((time.perf_counter() - t0) / n * 1e6)
    return {k: round(statistics.median(v), 2) for k, v in samples.items()}


def can_decode_cost(n: int) -> dict[str, float]:
    """µs per frame: crguard's decoders (DBC-built slicers) against cantools' decode."""
    protocol = CanProtocol()
    db = load_database(protocol.dbc_path)
    motor_id, motor = protocol.encode_motor_state(2, -123456, 0.75, 13, 200)
    skin_id, skin = protocol.encode_skin_disk(3, True, 0.02, 3.5)
    motor_msg, skin_msg = db.get_message_by_frame_id(motor_id), db.get_message_by_frame_id(skin_id)
    motor_data, skin_data = bytearray(motor), bytearray(skin)
    def motor_state_via_cantools() -> MotorFrame:  # the decoder before the slicers
        d = motor_msg.decode(bytes(motor_data), decode_choices=False)
        status = MotorStatus(d["Enabled"] | d["Fault"] << 1 | d["CurrentLimited"] << 2
                             | d["QuickStopActive"] << 3)
        return MotorFrame(2, int(d["EncoderCounts"]), float(d["Current"]), status,
                          int(d["Counter"]))

    out = _per_call_us({
        "motor_state": lambda: protocol.decode_motor_state(motor_id, motor_data),
        "motor_state_via_cantools": motor_state_via_cantools,
        "motor_cantools_decode": lambda: motor_msg.decode(bytes(motor_data),
                                                          decode_choices=False),
        "skin_disk": lambda: protocol.decode_skin_disk(skin_id, skin_data),
        "skin_cantools_decode": lambda: skin_msg.decode(bytes(skin_data), decode_choices=False),
    }, n)
    out["motor_via_cantools_over_crguard"] = round(out["motor_state_via_cantools"]
                                                   / out["motor_state"], 2)
    return out


def can_recv_cost(n: int) -> dict[str, float]:
    """µs per python-can `recv(0.0)` on a `virtual` bus: a frame waiting, and none."""
    bus = CanBusConfig(channel=f"bench-{uuid.uuid4().hex}")
    with CanSimPort(bus) as sim:
        rx = bus.open_bus()
        try:
            for i in range(n):
                sim.emit_motor(0, i, 0.1)
            t0 = time.perf_counter()
            got = sum(rx.recv(0.0) is not None for _ in range(n))
            backlog = (time.perf_counter() - t0) / n * 1e6
            t0 = time.perf_counter()
            for _ in range(n):
                rx.recv(0.0)
            empty = (time.perf_counter() - t0) / n * 1e6
        finally:
            rx.shutdown()
        sim.poll_commands(time.monotonic(), n, [])
    if got != n:
        raise RuntimeError(f"virtual bus lost frames: {got} of {n}")
    return {"frame_waiting": round(backlog, 2), "empty": round(empty, 2)}


def driver_throughput(n: int) -> dict[str, float]:
    """Messages per second through a driver's poll() on a backlog (read + decode + count)."""
    out: dict[str, float] = {}
    config = UdpStringEncoderConfig(bind_port=0, max_packets_per_poll=n,
                                    receive_buffer_bytes=1 << 24)
    with UdpStringEncoderDriver(config) as driver:
        with UdpStringEmitter(UdpTarget(port=driver.bound_address[1])) as emitter:
            for seq in range(n):
                emitter.emit(seq, seq, (seq, 0, 0, 0))
        time.sleep(0.05)
        t0 = time.perf_counter()
        got = driver.poll()
        out["udp_strings"] = got / (time.perf_counter() - t0)
    bus = CanBusConfig(channel=f"bench-{uuid.uuid4().hex}")
    with CanMotorDriver(CanMotorConfig(bus=bus, axes=(0,), max_packets_per_poll=n)) as motor, \
            CanSkinDriver(CanSkinConfig(bus=bus, disks=(0,), max_packets_per_poll=n)) as skin, \
            CanSimPort(bus) as sim:
        for i in range(n):
            sim.emit_motor(0, i, 0.1)
        t0 = time.perf_counter()
        got = motor.poll()
        out["can_motor_virtual"] = got / (time.perf_counter() - t0)
        skin.poll()  # discard the motor backlog
        for _ in range(n):
            sim.emit_skin(0, False, 0.1, 0.0)
        t0 = time.perf_counter()
        got = skin.poll()
        out["can_skin_virtual"] = got / (time.perf_counter() - t0)
        motor.poll()
        sim.poll_commands(time.monotonic(), n, [])
    return out


def _percentiles(samples_us: list[float]) -> dict[str, float]:
    q = statistics.quantiles(samples_us, n=100, method="inclusive")
    return {"p50_us": statistics.median(samples_us), "p99_us": q[98]}


def latency_udp(samples: int) -> dict[str, float]:
    lat: list[float] = []
    with UdpStringEncoderDriver(UdpStringEncoderConfig(bind_port=0)) as driver:
        with UdpStringEmitter(UdpTarget(port=driver.bound_address[1])) as emitter:
            for seq in range(samples):
                t0 = time.perf_counter()
                emitter.emit(seq, seq, (seq, 0, 0, 0))
                while True:
                    driver.poll()
                    sample = driver.latest()
                    if sample is not None and sample.seq == seq:
                        break
                lat.append((time.perf_counter() - t0) * 1e6)
    return _percentiles(lat)


def latency_can(samples: int, bus: CanBusConfig) -> dict[str, float]:
    lat: list[float] = []
    with CanMotorDriver(CanMotorConfig(bus=bus, axes=(0,))) as driver, CanSimPort(bus) as sim:
        for i in range(samples):
            t0 = time.perf_counter()
            sim.emit_motor(0, i, 0.0)
            deadline = t0 + 1.0
            while True:
                driver.poll()
                sample = driver.latest()
                if sample is not None and sample.axes[0] is not None \
                        and sample.axes[0].counts == i:
                    break
                if time.perf_counter() > deadline:
                    raise TimeoutError("frame never arrived")
            lat.append((time.perf_counter() - t0) * 1e6)
            sim.poll_commands(time.monotonic(), 64, [])  # keep the sim's own queue empty
    return _percentiles(lat)


def shared_bus_poll(bus: CanBusConfig, cycles: int = 400, motor_frames: int = 4,
                    skin_frames: int = 3) -> dict[str, float]:
    """One loop cycle's poll of a motor and a skin driver on one bus, µs per cycle (median):
    each driver on its own python-can bus (every frame received twice) against both on one
    CanBusHub (once), in alternating cycles, ``motor_frames`` + ``skin_frames`` a cycle (the
    simulated robot at 1 kHz with the skin at 500 Hz)."""
    from crguard.drivers.can_hub import CanBusHub

    times: dict[str, list[float]] = {"own_buses": [], "shared_bus": []}
    motor_cfg = CanMotorConfig(bus=bus, axes=tuple(range(motor_frames)))
    skin_cfg = CanSkinConfig(bus=bus, disks=tuple(range(6)))
    with CanSimPort(bus) as sim, CanBusHub(bus) as hub, \
            CanMotorDriver(motor_cfg) as m_own, CanSkinDriver(skin_cfg) as s_own, \
            CanMotorDriver(motor_cfg, hub=hub) as m_hub, CanSkinDriver(skin_cfg, hub=hub) as s_hub:
        pairs = {"own_buses": (m_own, s_own), "shared_bus": (m_hub, s_hub)}
        for k in range(cycles):
            for key in ("own_buses", "shared_bus") if k % 2 else ("shared_bus", "own_buses"):
                for a in range(motor_frames):
                    sim.emit_motor(a, k, 0.1)
                for d in range(skin_frames):
                    sim.emit_skin((k + d) % 6, False, 0.1, 0.0)
                time.sleep(0.0005)  # the frames arrive (udp_multicast is asynchronous)
                motor, skin = pairs[key]
                t0 = time.perf_counter()
                motor.poll()
                skin.poll()
                times[key].append((time.perf_counter() - t0) * 1e6)
                other = pairs["own_buses" if key == "shared_bus" else "shared_bus"]
                for drv in other:  # the other pair's copies of these frames: not timed
                    drv.poll()
    out = {k: statistics.median(v) for k, v in times.items()}
    out["own_over_shared"] = out["own_buses"] / out["shared_bus"]
    return out


def motor_reading_poll(cycles: int = 400, axes: int = 4, frames_per_axis: int = 5
                       ) -> dict[str, float]:
    """One loop cycle's motor poll, µs (median), for each ``current_reading``: ``axes`` ×
    ``frames_per_axis`` frames a cycle (the simulated robot's 1 kHz stream read by a 200 Hz
    loop), the two drivers on one `virtual` bus polled in alternating order."""
    bus = CanBusConfig(channel=f"bench-{uuid.uuid4().hex}")
    readings = ("period_mean", "latest")
    times: dict[str, list[float]] = {r: [] for r in readings}
    with CanSimPort(bus) as sim, \
            CanMotorDriver(CanMotorConfig(bus=bus, axes=tuple(range(axes)),
                                          current_reading="period_mean")) as mean, \
            CanMotorDriver(CanMotorConfig(bus=bus, axes=tuple(range(axes)),
                                          current_reading="latest")) as latest:
        drivers = {"period_mean": mean, "latest": latest}
        for k in range(cycles):
            for _ in range(frames_per_axis):
                for a in range(axes):
                    sim.emit_motor(a, k, 0.1 * (k % 7))
            for r in readings if k % 2 else readings[::-1]:
                t0 = time.perf_counter()
                drivers[r].poll()
                times[r].append((time.perf_counter() - t0) * 1e6)
    out = {r: statistics.median(v) for r, v in times.items()}
    out["mean_over_latest"] = out["period_mean"] / out["latest"]
    return out


def _multicast_config() -> CanBusConfig | None:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    config = CanBusConfig(interface="udp_multicast", channel="239.74.163.2",
                          bus_kwargs={"port": port})
    try:
        config.open_bus().shutdown()
    except Exception:
        return None
    return config


def _median_dicts(runs: list[dict[str, Any]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in runs[0].items():
        if isinstance(value, dict):
            out[key] = _median_dicts([r[key] for r in runs])
        else:
            out[key] = round(statistics.median(r[key] for r in runs), 1)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--decode-messages", type=int, default=20000)
    parser.add_argument("--drain-messages", type=int, default=5000)
    parser.add_argument("--latency-samples", type=int, default=2000)
    args = parser.parse_args()
    multicast = _multicast_config()
    runs: list[dict[str, Any]] = []
    for _ in range(args.repeats):
        run: dict[str, Any] = {
            "decode_msgs_per_s": decode_throughput(args.decode_messages),
            "can_decode_us": can_decode_cost(args.decode_messages // 7),
            "can_recv_us": can_recv_cost(args.drain_messages),
            "driver_drain_msgs_per_s": driver_throughput(args.drain_messages),
            "poll_motor_by_current_reading_us": motor_reading_poll(),
            "latency_udp_loopback": latency_udp(args.latency_samples),
            "latency_can_virtual": latency_can(
                args.latency_samples, CanBusConfig(channel=f"bench-{uuid.uuid4().hex}")),
        }
        if multicast is not None:
            run["latency_can_udp_multicast"] = latency_can(args.latency_samples, multicast)
            run["poll_motor_and_skin_udp_multicast_us"] = shared_bus_poll(multicast)
        runs.append(run)
    result = _median_dicts(runs)
    result["repeats"] = args.repeats
    result["latency_samples_per_repeat"] = args.latency_samples
    result["python"] = platform.python_version()
    result["machine"] = platform.machine()
    if multicast is None:
        result["latency_can_udp_multicast"] = "unavailable (msgpack missing or no multicast)"
    for key, value in result.items():
        print(f"{key}: {value}")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
