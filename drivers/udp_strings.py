"""UDP string-encoder driver: four encoder counts per packet → string length changes (m).

`length_m = sign · (counts − zero) · metres_per_count`. Reference `metres_per_count`: a Renishaw
AM4096 12-bit encoder (paper) on a 5 mm-radius drum (reference guess), 2π · 0.005 / 4096 m.
Packet layout: configs/protocols/udp_strings.md; sensor time in µs on the robot's clock.
"""

from __future__ import annotations

import math
import socket
import time
from dataclasses import dataclass

from pydantic import Field, field_validator

from crguard.configs import StrictFrozen

from .base import Clock, Driver, MalformedInput
from .protocol_udp import RECEIVE_BUFFER_SIZE, STRING_ENCODERS, decode_string_packet
from .sequence import SequenceTracker
from .udp_io import DEFAULT_RECEIVE_BUFFER_BYTES, open_udp_receiver

AM4096_5MM_DRUM_M_PER_COUNT = 2.0 * math.pi * 0.005 / 4096
SEQUENCE_MODULUS = 2**32


class UdpStringEncoderConfig(StrictFrozen):
    """String-encoder driver configuration (SI units in field names)."""

    bind_host: str = "127.0.0.1"
    bind_port: int = Field(default=47801, ge=0, le=65535)
    """0 binds a free port (tests); read it back from `bound_address`."""
    metres_per_count: float = Field(default=AM4096_5MM_DRUM_M_PER_COUNT, gt=0.0)
    direction_signs: tuple[int, int, int, int] = (1, 1, 1, 1)
    zero_offset_counts: tuple[int, int, int, int] = (0, 0, 0, 0)
    receive_buffer_bytes: int = Field(default=DEFAULT_RECEIVE_BUFFER_BYTES, ge=4096)
    max_packets_per_poll: int = Field(default=256, ge=1)
    reorder_window: int = Field(default=64, ge=0, lt=2**31)
    max_gap: int = Field(default=65_536, ge=0, lt=2**31)
    """Most packets a forward jump of the sequence counts as lost (65 s at 1 kHz, long after
    the stream went stale); a larger jump is counted as a sender restart (`resyncs`)."""
    resync_after_s: float = Field(default=0.05, gt=0.0)
    """Silence after which a backwards counter means a sender restart (not a late frame)."""

    @field_validator("direction_signs")
    @classmethod
    def _check_signs(cls, signs: tuple[int, int, int, int]) -> tuple[int, int, int, int]:
        if any(s not in (-1, 1) for s in signs):
            raise ValueError("direction_signs must be +1 or -1")
        return signs


@dataclass(frozen=True, slots=True)
class StringEncoderSample:
    """The newest string-encoder packet.

    seq: packet sequence number; sensor_time_us: robot-clock µs; receive_time_s: host
    monotonic time of the poll that read it; fault_flags: bit i set = encoder i invalid.
    """

    seq: int
    sensor_time_us: int
    receive_time_s: float
    counts: tuple[int, int, int, int]
    lengths_m: tuple[float, float, float, float]
    fault_flags: int


class UdpStringEncoderDriver(Driver[StringEncoderSample]):
    """Receives string-encoder packets on a bound UDP port."""

    config_model = UdpStringEncoderConfig

    def __init__(
        self, config: UdpStringEncoderConfig | None = None, clock: Clock = time.monotonic
    ) -> None:
        self.config = config if config is not None else UdpStringEncoderConfig()
        super().__init__(1, self.config.max_packets_per_poll, clock, self.config.resync_after_s)
        self._buffer = bytearray(RECEIVE_BUFFER_SIZE)
        self._view = memoryview(self._buffer)
        self._sock: socket.socket | None = None
        self._tracker = SequenceTracker(SEQUENCE_MODULUS, self.config.reorder_window,
                                        self.config.max_gap)
        self._scale = tuple(s * self.config.metres_per_count for s in self.config.direction_signs)
        self._newest: tuple[int, int, tuple[int, int, int, int], int, float] | None = None

    @property
    def bound_address(self) -> tuple[str, int]:
        """(host, port) the socket is bound to; needs the driver open."""
        self._require_open()
        if self._sock is None:  # pragma: no cover - open() sets it
            raise RuntimeError("socket missing")
        host, port = self._sock.getsockname()[:2]
        return host, port

    def _open_transport(self) -> None:
        self._tracker.reset()
        self._sock = open_udp_receiver(
            self.config.bind_host, self.config.bind_port, self.config.receive_buffer_bytes
        )

    def _close_transport(self) -> None:
        sock, self._sock = self._sock, None
        if sock is not None:
            sock.close()

    def _drain(self, now: float, budget: int) -> None:
        sock = self._sock
        if sock is None:
            return
        recv_into = sock.recv_into
        buffer = self._buffer
        counters = self._counters
        for _ in range(budget):
            try:
                n = recv_into(buffer)
            except BlockingIOError:
                return
            counters.received += 1
            try:
                packet = decode_string_packet(buffer, n)
            except MalformedInput as exc:
                self._count_malformed(exc.reason)
                continue
            if not self._accept_sequence(self._tracker, packet.seq, 0, now):
                continue
            self._newest = (packet.seq, packet.t_us, packet.counts, packet.fault_flags, now)
            self._mark_received(0, now)

    def _build_sample(self, now: float) -> StringEncoderSample:
        newest = self._newest
        if newest is None:  # pragma: no cover - only called after an accepted packet
            raise RuntimeError("no packet to build a sample from")
        seq, t_us, counts, flags, rx = newest
        z = self.config.zero_offset_counts
        k = self._scale
        lengths = tuple((counts[i] - z[i]) * k[i] for i in range(STRING_ENCODERS))
        return StringEncoderSample(seq, t_us, rx, counts, lengths, flags)  # type: ignore[arg-type]
