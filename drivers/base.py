"""Driver base classes: lifecycle, monotonic timing, staleness and counters (times in seconds).

Every transport endpoint is an `Endpoint` (open / close / context manager, idempotent close).
Receive side: `Driver`, drained by a non-blocking `poll()` that the 1 kHz loop calls at the
start of each cycle. Send side: `CommandOutput`.

Why `poll()` and not a receive thread: the loop reads a sample once per cycle, so draining the
socket at the cycle start gives the freshest data the wire holds, with no thread to wake, no
GIL hand-over jitter against the loop's own work and no cross-thread locking. The socket buffer
is the queue. `poll()` decodes every waiting packet (so sequence gaps and malformed input are
all counted) but builds the typed sample only once per poll, from the newest state, and
publishes it by a single reference assignment: `latest()` is atomic from any thread (a REST
reader, a recorder) without locks. Call `poll()` from one thread only (the loop's).

Steady-state allocation: receive buffers are preallocated (`recv_into`), per-packet work is
a struct unpack (UDP) or a cantools decode (CAN) into a small record, and the typed sample is
built once per poll that brought news (a poll with nothing waiting builds nothing). No
per-packet lists, buffers or copies; CPython still boxes the ints and floats it touches.

The base owns the invariants; a concrete driver implements `_open_transport`,
`_close_transport`, `_drain` (read and decode up to a budget of packets) and `_build_sample`.
Malformed input is counted and dropped inside `poll()`, never raised into the loop. Time is
`time.monotonic()` unless a `clock` is injected (tests).
"""

from __future__ import annotations

import enum
import logging
import math
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import asdict, dataclass
from types import TracebackType
from typing import Generic, TypeVar

from typing_extensions import Self

from .command_types import Command, ComplianceMode, Heartbeat, QuickStop, StopReason
from .sequence import LATE, SequenceTracker

logger = logging.getLogger(__name__)

Clock = Callable[[], float]


class DriverError(Exception):
    """Base of the errors a driver raises to its owner (never for malformed input)."""


class DriverClosedError(DriverError):
    """An operation needed an open endpoint; call `open()` or use it as a context manager."""


class DriverConfigError(DriverError, ValueError):
    """A driver configuration that cannot work (the message says what to change)."""


class Malformation(enum.Enum):
    """Why an input packet or frame was rejected; each is counted separately."""

    TRUNCATED = "truncated"
    OVERSIZED = "oversized"
    BAD_MAGIC = "bad_magic"
    BAD_VERSION = "bad_version"
    BAD_CRC = "bad_crc"
    BAD_KIND = "bad_kind"
    BAD_VALUE = "bad_value"
    WRONG_DLC = "wrong_dlc"
    UNKNOWN_ID = "unknown_id"
    NOT_DATA_FRAME = "not_data_frame"
    INCOMPLETE = "incomplete"
    DECODE_ERROR = "decode_error"


class MalformedInput(Exception):
    """Raised by protocol decoders; drivers catch it, count `reason` and drop the input."""

    def __init__(self, reason: Malformation, detail: str = "") -> None:
        super().__init__(f"{reason.value}: {detail}" if detail else reason.value)
        self.reason = reason
        self.detail = detail


@dataclass
class DriverCounters:
    """Running counts for one endpoint.

    received: packets/frames read for this driver (all, before validation);
    accepted: valid and applied; malformed: failed validation (see `malformed_by_reason`);
    late: valid but not newer than the last accepted (reordered or duplicate);
    dropped: discarded, `malformed + late` (so `received == accepted + dropped`);
    sequence_gaps: sequence numbers skipped on the wire (packets lost before us);
    resyncs: sender restarts (sequence jumped far backwards and was re-adopted);
    io_errors: socket/bus errors swallowed so the loop keeps running;
    sent / send_errors: command outputs only.
    """

    received: int = 0
    accepted: int = 0
    malformed: int = 0
    dropped: int = 0
    late: int = 0
    sequence_gaps: int = 0
    resyncs: int = 0
    io_errors: int = 0
    sent: int = 0
    send_errors: int = 0

    def as_dict(self) -> dict[str, int]:
        """Plain copy for logs, REST and recordings."""
        return asdict(self)


class Endpoint(ABC):
    """One transport endpoint with an owned lifecycle: open, close (idempotent), `with`."""

    def __init__(self, clock: Clock = time.monotonic) -> None:
        self._clock = clock
        self._is_open = False
        self._counters = DriverCounters()
        self._malformed_by_reason: dict[Malformation, int] = {m: 0 for m in Malformation}

    # -- lifecycle -------------------------------------------------------------------------
    @property
    def is_open(self) -> bool:
        return self._is_open

    def open(self) -> Self:
        """Open the socket/bus; opening an open endpoint is an error (it would leak one)."""
        if self._is_open:
            raise DriverError(f"{type(self).__name__} is already open")
        self._open_transport()
        self._is_open = True
        return self

    def close(self) -> None:
        """Release the socket/bus; safe to call more than once."""
        if not self._is_open:
            return
        self._is_open = False
        self._close_transport()

    def __enter__(self) -> Self:
        if not self._is_open:
            self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _require_open(self) -> None:
        if not self._is_open:
            raise DriverClosedError(
                f"{type(self).__name__} is not open: call open() or use it in a `with` block"
            )

    @abstractmethod
    def _open_transport(self) -> None:
        """Create the socket or bus."""

    @abstractmethod
    def _close_transport(self) -> None:
        """Release the socket or bus (called once per open)."""

    # -- counters --------------------------------------------------------------------------
    @property
    def counters(self) -> DriverCounters:
        return self._counters

    def counters_dict(self) -> dict[str, int]:
        """Counters as a plain dict (a copy)."""
        return self._counters.as_dict()

    def malformed_by_reason(self) -> dict[str, int]:
        """Malformed counts per `Malformation` value, zero entries omitted."""
        return {m.value: n for m, n in self._malformed_by_reason.items() if n}

    def _count_malformed(self, reason: Malformation) -> None:
        self._counters.malformed += 1
        self._counters.dropped += 1
        self._malformed_by_reason[reason] += 1

    def _count_late(self) -> None:
        self._counters.late += 1
        self._counters.dropped += 1

    def _track_sequence(self, tracker: SequenceTracker, seq: int, resync: bool = False) -> bool:
        """Update `tracker` with `seq`, count gaps/late/resyncs; False means drop it (late)."""
        resyncs = tracker.resyncs
        gap = tracker.update(seq, resync)
        if gap == LATE:
            self._count_late()
            return False
        self._counters.sequence_gaps += gap
        self._counters.resyncs += tracker.resyncs - resyncs
        return True


SampleT = TypeVar("SampleT")


class Driver(Endpoint, Generic[SampleT]):
    """Receive-side endpoint: `poll()` drains the transport, `latest()` reads the sample.

    A driver has `n_channels` independent inputs (one per motor axis, skin disk, or one for a
    whole string-encoder packet). Staleness is that of the oldest channel, so a silent axis
    makes the whole driver stale (fail-safe).
    """

    def __init__(
        self,
        n_channels: int,
        max_packets_per_poll: int,
        clock: Clock = time.monotonic,
        resync_after_s: float = 0.05,
    ) -> None:
        super().__init__(clock)
        if not resync_after_s > 0.0:
            raise DriverConfigError("resync_after_s must be > 0")
        self._resync_after_s = resync_after_s
        if n_channels < 1:
            raise DriverConfigError("a driver needs at least one input channel")
        if max_packets_per_poll < 1:
            raise DriverConfigError("max_packets_per_poll must be >= 1")
        self._max_packets_per_poll = max_packets_per_poll
        self._channel_receive_s = [-math.inf] * n_channels
        self._latest: SampleT | None = None
        self._dirty = False
        self._update_seq = 0

    def poll(self, now: float | None = None) -> int:
        """Drain waiting input without blocking; returns how many packets were accepted.

        `now` is the loop's monotonic cycle time (read from the clock when omitted): it is the
        receive time stamped on everything this poll accepts. At most `max_packets_per_poll`
        packets are read, so a flood cannot stall the loop.
        """
        self._require_open()
        if now is None:
            now = self._clock()
        before = self._counters.accepted
        try:
            self._drain(now, self._max_packets_per_poll)
        except OSError:
            self._counters.io_errors += 1
            if self._counters.io_errors % 1000 == 1:  # first, then every 1000th: no log flood
                logger.warning("%s: transport error while polling (%d so far)",
                               type(self).__name__, self._counters.io_errors, exc_info=True)
        accepted = self._counters.accepted - before
        if self._dirty:
            self._dirty = False
            self._update_seq += 1
            self._latest = self._build_sample(now)
        return accepted

    def latest(self) -> SampleT | None:
        """The newest published sample, or None before the first one (atomic read)."""
        return self._latest

    def age_s(self, now: float | None = None) -> float:
        """Seconds since the oldest channel last accepted input (inf if one never did)."""
        if now is None:
            now = self._clock()
        return now - min(self._channel_receive_s)

    def channel_age_s(self, channel: int, now: float | None = None) -> float:
        """Seconds since one channel last accepted input (inf if it never did)."""
        if now is None:
            now = self._clock()
        return now - self._channel_receive_s[channel]

    def is_stale(self, now: float | None = None, limit_s: float = 0.01) -> bool:
        """True when any channel is older than `limit_s` (or never received)."""
        return self.age_s(now) > limit_s

    def _accept_sequence(
        self, tracker: SequenceTracker, seq: int, channel: int, now: float
    ) -> bool:
        """Sequence check of one packet of `channel`; after `resync_after_s` of silence a
        backwards number is a sender restart, not a late packet."""
        silent = now - self._channel_receive_s[channel] > self._resync_after_s
        return self._track_sequence(tracker, seq, resync=silent)

    def _mark_received(self, channel: int, now: float) -> None:
        """A concrete driver calls this for every accepted packet of `channel`."""
        self._channel_receive_s[channel] = now
        self._counters.accepted += 1
        self._dirty = True

    @abstractmethod
    def _drain(self, now: float, budget: int) -> None:
        """Read up to `budget` waiting packets, decode, count and store state; never block."""

    @abstractmethod
    def _build_sample(self, now: float) -> SampleT:
        """Build the immutable sample from the stored state (once per poll with news)."""


class CommandOutput(Endpoint):
    """Send-side endpoint: typed commands out, with `sent` / `send_errors` counted.

    Send methods return False instead of raising when the OS refuses a packet, so the loop
    keeps running and can escalate by policy.
    """

    def poll(self, now: float | None = None) -> int:
        """Housekeeping once per cycle (e.g. discard inbound frames); returns 0 by default."""
        self._require_open()
        return 0

    @abstractmethod
    def send(self, command: Command) -> bool:
        """Send one command; False (and `send_errors` + 1) if the OS or bus refused it."""

    def send_quick_stop(self, reason: int = StopReason.UNSPECIFIED) -> bool:
        return self.send(QuickStop(reason))

    def send_compliance(self, command: ComplianceMode) -> bool:
        return self.send(command)

    def send_heartbeat(self, state: int) -> bool:
        return self.send(Heartbeat(state))
