"""The simulated robot's wire side: emitters for sensor packets/frames and command receivers.

The simulated robot (drivers/sim/robot.py, physics on top of `segments/`) talks to the
supervisor only through this module, with the same encoders and decoders as the hardware
(`protocol_udp`, `protocol_can`), so the drivers under test are the production drivers.

API for a 1 kHz loop (all calls non-blocking, no per-call buffers; SI units)::

    config = SimTransportConfig(
        strings=UdpTarget(host="127.0.0.1", port=47801),      # where string packets go
        can=CanBusConfig(interface="virtual", channel="crguard"),
        command_bind_port=47802,                              # UDP command packets in
    )
    with SimTransport(config) as port:
        port.emit_strings(seq, t_us, (c0, c1, c2, c3))        # u32 seq, u64 µs, i32 counts
        port.emit_motor(axis, counts, current_a)              # axis 0..15, status optional
        port.emit_skin(disk, contact, proximity_m, force_n)   # disk 0..15, proximity inf = none
        port.skip_motor(axis); port.skip_skin(disk)           # simulate a lost frame
        for received in port.poll_commands():                 # ReceivedCommand tuple, () if none
            ...                                               # QuickStop, ComplianceMode, ...
        port.command_age_s()                                  # since the last command (heartbeat)

Emit methods return False (and count `send_errors`) when the OS or bus refuses a packet;
invalid values (counts beyond i32, current beyond ±32.767 A) raise ValueError. One CAN bus
serves emission and command reception, so a `virtual` queue never fills unread.

`python -m crguard.drivers.sim.transport --demo ...` runs a synthetic emitter (sine counts,
optional periodic loss, quick stop latches QUICK_STOP_ACTIVE) and prints one JSON line per
event; the cross-process tests drive it.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import socket
import sys
import time
from collections.abc import Sequence
from types import FrameType

import can
from pydantic import Field

from crguard.configs import StrictFrozen

from ..base import (
    Clock,
    DriverConfigError,
    DriverCounters,
    Endpoint,
    Malformation,
    MalformedInput,
)
from ..can_bus import CanBusConfig
from ..command_types import ComplianceMode, Heartbeat, QuickStop, ReceivedCommand
from ..protocol_can import (
    COUNTER_MODULUS,
    MAX_AXES,
    MAX_DISKS,
    MOTOR_STATE_BASE_ID,
    SKIN_DISK_BASE_ID,
    CanCommandAssembler,
    CanProtocol,
    MotorStatus,
)
from ..protocol_udp import (
    RECEIVE_BUFFER_SIZE,
    STRING_PACKET_SIZE,
    decode_command_packet,
    encode_string_packet_into,
)
from ..sequence import SequenceTracker
from ..udp_io import UdpTarget, open_udp_receiver, open_udp_sender

_NO_COMMANDS: tuple[ReceivedCommand, ...] = ()


class SimTransportConfig(StrictFrozen):
    """Which wires the simulated robot uses; leave one out (None) to run without it."""

    strings: UdpTarget | None = None
    can: CanBusConfig | None = None
    command_bind_host: str = "127.0.0.1"
    command_bind_port: int | None = Field(default=None, ge=0, le=65535)
    max_commands_per_poll: int = Field(default=256, ge=1)
    can_commands: bool = True
    """Read commands from the CAN bus too; False for a supervisor that sends none there (on a
    `udp_multicast` bus every frame the robot sends comes back to it, to be drained)."""


class UdpStringEmitter(Endpoint):
    """Sends string-encoder packets to one UDP target."""

    def __init__(self, target: UdpTarget, clock: Clock = time.monotonic) -> None:
        super().__init__(clock)
        self.target = target
        self._sock: socket.socket | None = None
        self._buffer = bytearray(STRING_PACKET_SIZE)
        self._view = memoryview(self._buffer)

    def _open_transport(self) -> None:
        self._sock = open_udp_sender(self.target)

    def _close_transport(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def emit(self, seq: int, t_us: int, counts: Sequence[int], fault_flags: int = 0) -> bool:
        sock = self._sock
        if sock is None:
            self._require_open()
            return False
        n = encode_string_packet_into(self._buffer, seq, t_us, counts, fault_flags)
        try:
            sock.send(self._view[:n])
        except OSError:  # nobody listening yet (ECONNREFUSED) or buffer full
            self._counters.send_errors += 1
            return False
        self._counters.sent += 1
        return True


class CanSimPort(Endpoint):
    """One python-can bus: emits motor and skin frames, receives command frames."""

    def __init__(self, bus_config: CanBusConfig, clock: Clock = time.monotonic) -> None:
        super().__init__(clock)
        self.bus_config = bus_config
        self.protocol = CanProtocol(bus_config.dbc_path)
        self._assembler = CanCommandAssembler(self.protocol)
        self._tracker = SequenceTracker(COUNTER_MODULUS, 16)
        self._bus: can.BusABC | None = None
        self._motor_counter = [0] * MAX_AXES
        self._skin_counter = [0] * MAX_DISKS
        self._messages = {
            fid: can.Message(arbitration_id=fid, data=bytes(8), is_extended_id=False)
            for fid in [MOTOR_STATE_BASE_ID + a for a in range(MAX_AXES)]
            + [SKIN_DISK_BASE_ID + d for d in range(MAX_DISKS)]
        }

    def _open_transport(self) -> None:
        self._tracker.reset()
        self._assembler = CanCommandAssembler(self.protocol)
        self._bus = self.bus_config.open_bus()

    def _close_transport(self) -> None:
        bus, self._bus = self._bus, None
        if bus is not None:
            bus.shutdown()

    def _send(self, frame_id: int, data: bytes) -> bool:
        bus = self._bus
        if bus is None:
            self._require_open()
            return False
        msg = self._messages[frame_id]  # reused: python-can serializes (or copies) on send
        msg.data = bytearray(data)
        msg.dlc = len(data)
        msg.timestamp = time.time()
        try:
            bus.send(msg, timeout=self.bus_config.send_timeout_s)
        except can.CanError:
            self._counters.send_errors += 1
            return False
        self._counters.sent += 1
        return True

    def emit_motor(
        self, axis: int, counts: int, current_a: float, status: int = MotorStatus.ENABLED
    ) -> bool:
        counter = self._motor_counter[axis]
        self._motor_counter[axis] = (counter + 1) & 0xFF
        frame_id, data = self.protocol.encode_motor_state(axis, counts, current_a, status,
                                                          counter)
        return self._send(frame_id, data)

    def emit_skin(
        self,
        disk: int,
        contact: bool,
        proximity_m: float,
        force_n: float,
        sensor_fault: bool = False,
    ) -> bool:
        counter = self._skin_counter[disk]
        self._skin_counter[disk] = (counter + 1) & 0xFF
        frame_id, data = self.protocol.encode_skin_disk(disk, contact, proximity_m, force_n,
                                                        sensor_fault, counter)
        return self._send(frame_id, data)

    def skip_motor(self, axis: int) -> None:
        """Advance the axis counter without sending: a frame lost on the wire."""
        self._motor_counter[axis] = (self._motor_counter[axis] + 1) & 0xFF

    def skip_skin(self, disk: int) -> None:
        self._skin_counter[disk] = (self._skin_counter[disk] + 1) & 0xFF

    def poll_commands(self, now: float, budget: int, out: list[ReceivedCommand]) -> None:
        """Drain up to `budget` frames; completed commands are appended to `out`."""
        bus = self._bus
        if bus is None:
            self._require_open()
            return
        counters = self._counters
        for _ in range(budget):
            try:
                msg = bus.recv(0.0)
            except can.CanError:
                counters.io_errors += 1
                return
            if msg is None:
                return
            frame_id = msg.arbitration_id
            if msg.is_extended_id or msg.is_error_frame or msg.is_remote_frame:
                counters.received += 1
                self._count_malformed(Malformation.NOT_DATA_FRAME)
                continue
            if not CanCommandAssembler.is_command_id(frame_id):
                continue  # other robots' state frames on a shared bus
            counters.received += 1
            try:
                done = self._assembler.feed(frame_id, msg.data)
            except MalformedInput as exc:
                self._count_malformed(exc.reason)
                continue
            if done is None:
                continue
            counter, command = done
            if not self._track_sequence(self._tracker, counter):
                continue
            counters.accepted += 1
            out.append(ReceivedCommand(counter, int(msg.timestamp * 1e6), now, "can", command))


class UdpCommandReceiver(Endpoint):
    """Receives UDP command packets on a bound port."""

    def __init__(self, bind_host: str, bind_port: int, clock: Clock = time.monotonic) -> None:
        super().__init__(clock)
        self.bind_host = bind_host
        self.bind_port = bind_port
        self._sock: socket.socket | None = None
        self._buffer = bytearray(RECEIVE_BUFFER_SIZE)
        self._tracker = SequenceTracker(2**32, 64)

    @property
    def bound_address(self) -> tuple[str, int]:
        self._require_open()
        if self._sock is None:  # pragma: no cover - open() sets it
            raise RuntimeError("socket missing")
        host, port = self._sock.getsockname()[:2]
        return host, port

    def _open_transport(self) -> None:
        self._tracker.reset()
        self._sock = open_udp_receiver(self.bind_host, self.bind_port)

    def _close_transport(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def poll_commands(self, now: float, budget: int, out: list[ReceivedCommand]) -> None:
        sock = self._sock
        if sock is None:
            self._require_open()
            return
        counters = self._counters
        for _ in range(budget):
            try:
                n = sock.recv_into(self._buffer)
            except BlockingIOError:
                return
            except OSError:
                counters.io_errors += 1
                return
            counters.received += 1
            try:
                packet = decode_command_packet(self._buffer, n)
            except MalformedInput as exc:
                self._count_malformed(exc.reason)
                continue
            if not self._track_sequence(self._tracker, packet.seq):
                continue
            counters.accepted += 1
            out.append(ReceivedCommand(packet.seq, packet.t_us, now, "udp", packet.command))


class SimTransport(Endpoint):
    """Everything the simulated robot sends and receives, behind one lifecycle."""

    def __init__(self, config: SimTransportConfig, clock: Clock = time.monotonic) -> None:
        super().__init__(clock)
        self.config = config
        self.strings = UdpStringEmitter(config.strings, clock) if config.strings else None
        self.can = CanSimPort(config.can, clock) if config.can else None
        self.udp_commands = (
            UdpCommandReceiver(config.command_bind_host, config.command_bind_port, clock)
            if config.command_bind_port is not None
            else None
        )
        self._pending: list[ReceivedCommand] = []
        self._last_command_s = -math.inf

    def _parts(self) -> list[Endpoint]:
        return [p for p in (self.strings, self.can, self.udp_commands) if p is not None]

    def _open_transport(self) -> None:
        opened: list[Endpoint] = []
        try:
            for part in self._parts():
                part.open()
                opened.append(part)
        except BaseException:
            for part in reversed(opened):
                part.close()
            raise

    def _close_transport(self) -> None:
        for part in reversed(self._parts()):
            part.close()

    def part_counters(self) -> dict[str, DriverCounters]:
        names = {"strings": self.strings, "can": self.can, "udp_commands": self.udp_commands}
        return {k: v.counters for k, v in names.items() if v is not None}

    def emit_strings(
        self, seq: int, t_us: int, counts: Sequence[int], fault_flags: int = 0
    ) -> bool:
        if self.strings is None:
            raise DriverConfigError("SimTransportConfig.strings is not set: no string target")
        return self.strings.emit(seq, t_us, counts, fault_flags)

    def _can(self) -> CanSimPort:
        if self.can is None:
            raise DriverConfigError("SimTransportConfig.can is not set: no CAN bus")
        return self.can

    def emit_motor(
        self, axis: int, counts: int, current_a: float, status: int = MotorStatus.ENABLED
    ) -> bool:
        return self._can().emit_motor(axis, counts, current_a, status)

    def emit_skin(
        self,
        disk: int,
        contact: bool,
        proximity_m: float,
        force_n: float,
        sensor_fault: bool = False,
    ) -> bool:
        return self._can().emit_skin(disk, contact, proximity_m, force_n, sensor_fault)

    def skip_motor(self, axis: int) -> None:
        self._can().skip_motor(axis)

    def skip_skin(self, disk: int) -> None:
        self._can().skip_skin(disk)

    def poll_commands(self, now: float | None = None) -> tuple[ReceivedCommand, ...]:
        """Every command that arrived since the last call, in arrival order (UDP, then CAN)."""
        self._require_open()
        if now is None:
            now = self._clock()
        pending = self._pending
        budget = self.config.max_commands_per_poll
        if self.udp_commands is not None:
            self.udp_commands.poll_commands(now, budget, pending)
        if self.can is not None and self.config.can_commands:
            self.can.poll_commands(now, budget, pending)
        if not pending:
            return _NO_COMMANDS
        self._last_command_s = now
        out = tuple(pending)
        pending.clear()
        return out

    def command_age_s(self, now: float | None = None) -> float:
        """Seconds since the last command of any kind (the heartbeat watchdog's input)."""
        if now is None:
            now = self._clock()
        return now - self._last_command_s


# -- demo emitter (cross-process tests, manual checks) ---------------------------------------
def _describe(received: ReceivedCommand) -> dict[str, object]:
    c = received.command
    out: dict[str, object] = {"event": "command", "transport": received.transport,
                              "seq": received.seq, "kind": type(c).__name__}
    if isinstance(c, QuickStop):
        out["reason"] = int(c.reason)
    elif isinstance(c, Heartbeat):
        out["state"] = int(c.state)
    elif isinstance(c, ComplianceMode):
        out.update(enable=c.enable, virtual_mass_kg=c.virtual_mass_kg,
                   damping_ns_per_m=c.damping_ns_per_m, direction=list(c.direction))
    return out


def _print(obj: dict[str, object]) -> None:
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


def run_demo(args: argparse.Namespace) -> int:
    """Emit synthetic sensor traffic at `rate_hz` until `duration_s` or SIGTERM."""
    can_config = None
    if args.can_interface:
        can_config = CanBusConfig(interface=args.can_interface, channel=args.can_channel,
                                  bus_kwargs=json.loads(args.can_bus_kwargs))
    config = SimTransportConfig(
        strings=UdpTarget(host=args.host, port=args.strings_port) if args.strings_port else None,
        can=can_config,
        command_bind_host=args.host,
        command_bind_port=args.command_port,
    )
    stop = False

    def on_term(signum: int, frame: FrameType | None) -> None:
        nonlocal stop
        stop = True

    signal.signal(signal.SIGTERM, on_term)
    period = 1.0 / args.rate_hz
    with SimTransport(config) as port:
        ready: dict[str, object] = {"event": "ready"}
        if port.udp_commands is not None:
            ready["command_port"] = port.udp_commands.bound_address[1]
        _print(ready)
        t0 = time.monotonic()
        cycle = 0
        seq = 0
        quick_stop = False
        while not stop and (args.duration_s <= 0 or cycle * period < args.duration_s):
            t = cycle * period
            lost = args.drop_every > 0 and cycle % args.drop_every == args.drop_every - 1
            counts = [int(1000 * math.sin(2 * math.pi * 0.5 * t + k)) for k in range(4)]
            if port.strings is not None:
                if not lost:
                    port.emit_strings(seq, int(t * 1e6), counts)
                seq = (seq + 1) & 0xFFFF_FFFF
            if port.can is not None:
                status = MotorStatus.ENABLED | (
                    MotorStatus.QUICK_STOP_ACTIVE if quick_stop else MotorStatus.NONE
                )
                for axis in range(args.axes):
                    if lost and axis == 0:
                        port.skip_motor(axis)
                    else:
                        port.emit_motor(axis, counts[axis % 4] * 10, 0.0 if quick_stop else 0.5,
                                        status)
                for disk in range(args.disks):
                    port.emit_skin(disk, False, math.inf, 0.0)
            for received in port.poll_commands():
                if isinstance(received.command, QuickStop):
                    quick_stop = True
                _print(_describe(received))
            cycle += 1
            delay = t0 + cycle * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        _print({"event": "done", "cycles": cycle,
                "counters": {k: v.as_dict() for k, v in port.part_counters().items()}})
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m crguard.drivers.sim.transport",
        description="Synthetic robot-side emitter over the crguard wire protocols.",
    )
    parser.add_argument("--demo", action="store_true", required=True,
                        help="run the synthetic emitter (the only mode)")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--strings-port", type=int, default=0,
                        help="UDP port of the string-encoder driver (0: no string packets)")
    parser.add_argument("--command-port", type=int, default=None,
                        help="UDP port to receive command packets on (0: any free port, "
                        "printed in the ready event)")
    parser.add_argument("--can-interface", default="", help="python-can interface (empty: no CAN)")
    parser.add_argument("--can-channel", default="crguard")
    parser.add_argument("--can-bus-kwargs", default="{}", help="JSON object for can.Bus(...)")
    parser.add_argument("--axes", type=int, default=4, choices=range(0, MAX_AXES + 1))
    parser.add_argument("--disks", type=int, default=6, choices=range(0, MAX_DISKS + 1))
    parser.add_argument("--rate-hz", type=float, default=1000.0)
    parser.add_argument("--duration-s", type=float, default=0.0, help="0: until SIGTERM")
    parser.add_argument("--drop-every", type=int, default=0,
                        help="lose every N-th cycle's string packet and axis-0 frame (0: none)")
    args = parser.parse_args(argv)
    if args.rate_hz <= 0:
        parser.error("--rate-hz must be positive")
    return run_demo(args)


if __name__ == "__main__":
    raise SystemExit(main())
