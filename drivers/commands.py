"""Command outputs to the robot controller: quick stop, compliance mode, heartbeat, over UDP/CAN.

`send(command)` (or the `send_quick_stop` / `send_compliance` / `send_heartbeat` shortcuts)
stamps a sequence number (u32 over UDP, 8-bit rolling counter over CAN) and the sender's
monotonic time in µs, and returns False instead of raising when the OS or bus refuses it
(counted in `send_errors`), so the loop keeps running and policy can escalate.
"""

from __future__ import annotations

import socket
import time

import can
from pydantic import Field

from crguard.configs import StrictFrozen

from .base import Clock, CommandOutput, DriverConfigError
from .can_bus import CanBusConfig
from .can_hub import CanBusHub
from .command_types import Command
from .protocol_can import CanProtocol
from .protocol_udp import COMMAND_PACKET_SIZE, encode_command_packet_into
from .udp_io import UdpTarget, open_udp_sender


class UdpCommandConfig(StrictFrozen):
    """Where UDP command packets go."""

    target: UdpTarget = Field(default_factory=lambda: UdpTarget(port=47802))


class CanCommandConfig(StrictFrozen):
    """Which CAN bus commands go on."""

    bus: CanBusConfig = Field(default_factory=CanBusConfig)
    max_discard_per_poll: int = Field(default=4096, ge=1)


class UdpCommandOutput(CommandOutput):
    """Sends command packets (configs/protocols/udp_strings.md) to the robot controller."""

    config_model = UdpCommandConfig

    def __init__(self, config: UdpCommandConfig | None = None, clock: Clock = time.monotonic):
        super().__init__(clock)
        self.config = config if config is not None else UdpCommandConfig()
        self._sock: socket.socket | None = None
        self._buffer = bytearray(COMMAND_PACKET_SIZE)
        self._seq = 0

    def _open_transport(self) -> None:
        self._sock = open_udp_sender(self.config.target)

    def _close_transport(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def send(self, command: Command) -> bool:
        """Send one command; False (and `send_errors` + 1) if the OS refused it."""
        self._require_open()
        sock = self._sock
        if sock is None:  # pragma: no cover - open() sets it
            return False
        seq = self._seq
        self._seq = (seq + 1) & 0xFFFF_FFFF
        n = encode_command_packet_into(self._buffer, seq, int(self._clock() * 1e6), command)
        try:
            sock.send(memoryview(self._buffer)[:n])
        except OSError:  # ECONNREFUSED after ICMP, ENOBUFS, EAGAIN: report, do not raise
            self._counters.send_errors += 1
            return False
        self._counters.sent += 1
        return True


class CanCommandOutput(CommandOutput):
    """Sends command frames (configs/can/crguard.dbc) on a python-can bus.

    Call `poll()` once per cycle: on its own bus it discards inbound frames so the bus's
    receive queue (a `virtual` bus queues every frame for every instance) cannot grow. On a
    shared bus (``hub``, drivers/can_hub.py) it only sends: it reads nothing.
    """

    config_model = CanCommandConfig

    def __init__(self, config: CanCommandConfig | None = None, clock: Clock = time.monotonic,
                 hub: CanBusHub | None = None):
        super().__init__(clock)
        self.config = config if config is not None else CanCommandConfig()
        if hub is not None and hub.config != self.config.bus:
            raise DriverConfigError(
                f"CanCommandOutput: the shared bus is {hub.config.interface}/"
                f"{hub.config.channel}, the output's config names {self.config.bus.interface}/"
                f"{self.config.bus.channel}")
        self.protocol = CanProtocol(self.config.bus.dbc_path)
        self._bus: can.BusABC | None = None
        self._hub = hub
        self._counter = 0

    def _open_transport(self) -> None:
        self._bus = self._hub.bus if self._hub is not None else self.config.bus.open_bus()

    def _close_transport(self) -> None:
        bus, self._bus = self._bus, None
        if bus is not None and self._hub is None:  # a shared bus is the hub's to close
            bus.shutdown()

    def poll(self, now: float | None = None) -> int:
        """Discard waiting inbound frames (bounded); returns how many were discarded."""
        self._require_open()
        bus = self._bus
        if bus is None or self._hub is not None:
            return 0
        n = 0
        try:
            while n < self.config.max_discard_per_poll and bus.recv(0.0) is not None:
                n += 1
        except can.CanError:
            self._counters.io_errors += 1
        return n

    def send(self, command: Command) -> bool:
        """Send one command's frames; False (and `send_errors` + 1) if the bus refused one."""
        self._require_open()
        bus = self._bus
        if bus is None:  # pragma: no cover - open() sets it
            return False
        counter = self._counter
        self._counter = (counter + 1) & 0xFF
        frames = self.protocol.encode_command(command, counter)
        timestamp = time.time()
        ok = True
        for frame_id, data in frames:
            msg = can.Message(arbitration_id=frame_id, data=data, is_extended_id=False,
                              timestamp=timestamp)
            try:
                bus.send(msg, timeout=self.config.bus.send_timeout_s)
            except can.CanError:
                ok = False
        if ok:
            self._counters.sent += 1
        else:
            self._counters.send_errors += 1
        self.poll()
        return ok
