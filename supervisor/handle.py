"""The service's state seam: what clients (the REST API) read and command, and how the core
holds a REST front end without importing it.

`ServiceHandle` is the ABC; `LocalService` the real in-process implementation, built from the
event log, its writer, the policy and the snapshot buffer; the real-time loop drives the same
objects (`step_policy`, `snapshot_buffer.begin/publish`) while REST threads call the handle.
`RestEndpoint` / `RestLauncher` are the shape of a REST front end as the service builds, starts
and stops it; `crguard.supervisor.api.hosting.launch_rest` is the implementation the
composition root (`crguard.supervisor.composition`) passes in. Times in s.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

from crguard.supervisor.eventlog import EventLog, EventLogError, EventWriter, NotAcknowledgeable
from crguard.supervisor.events import Event, EventKind, LoggedEvent, SegmentState, fault_names
from crguard.supervisor.policy import AckResult, Policy, StopLevels
from crguard.supervisor.settings import ApiSettings, Reaction, Thresholds, threshold_over_max
from crguard.supervisor.snapshot import Frame, Snapshot, SnapshotBuffer
from crguard.supervisor.thread_cpu import ThreadCpu, ThreadCpuWatch

log = logging.getLogger(__name__)

Motion = Literal["run", "hold"]
HealthStatus = Literal["ok", "starting", "stalled", "degraded", "stopped"]

#: health is "degraded" when more than this fraction of the statistics window's cycles overran
OVERRUN_DEGRADED_FRACTION = 0.05


class RestEndpoint(Protocol):
    """A REST front end as the service holds it: launched at the service's build (a server
    process may bind meanwhile), serving once `wait_serving` returns, ended by `stop`."""

    @property
    def url(self) -> str | None: ...

    def wait_serving(self) -> object: ...

    def health_reason(self) -> str | None:
        """Why it is not serving now (None: it is); shown by ``/v1/health``."""
        ...

    def stop(self) -> None: ...

    def close(self) -> None: ...


class RestLauncher(Protocol):
    """Builds the REST front end of one service from its handle, settings and token."""

    def __call__(
        self, handle: ServiceHandle, settings: ApiSettings, token: str | None
    ) -> RestEndpoint: ...


class ThresholdRefused(ValueError):
    """A threshold change outside what the configuration allows (policy.max_thresholds)."""


class EarlierRunEvent(NotAcknowledgeable):
    """The event was logged by an earlier run of the service; this run holds none of its
    latches."""


@dataclass(frozen=True, slots=True)
class Mode:
    """Operator mode: `motion` hold commands every segment to hold position; `reaction` is
    what a force over the high threshold triggers."""

    motion: Motion
    reaction: Reaction


@dataclass(frozen=True, slots=True)
class AckOutcome:
    """What an acknowledgement did: the ack row, the policy's answer, released segments."""

    event: LoggedEvent
    ack: LoggedEvent
    result: AckResult | None  # None: the event was not a latching one
    released: tuple[str, ...]
    message: str


class AckRefused(Exception):
    """The latch's condition persists; the refusal is logged as `refusal` and nothing changed."""

    def __init__(self, message: str, refusal: LoggedEvent) -> None:
        super().__init__(message)
        self.refusal = refusal

    def __reduce__(self) -> tuple[Any, ...]:  # to the API's process and back
        return type(self), (str(self), self.refusal)


@dataclass(frozen=True, slots=True)
class ServiceHealth:
    """Liveness: `alive` when the loop published a snapshot within `stale_after_s`.
    "stopped": alive, a segment latched in STOP or COMPLIANCE; "degraded": alive, but faults,
    overruns or a failing event log; `reasons` says which."""

    status: HealthStatus
    alive: bool
    uptime_s: float
    snapshot_age_s: float | None
    events_committed: int
    last_event_id: int
    event_log_failures: int
    event_log_error: str | None
    details: dict[str, Any] = field(default_factory=dict)
    reasons: tuple[str, ...] = ()
    #: items waiting in each hand-off queue off the loop (``events``: to the event writer,
    #: ``recording``: to the recording writer process), and the most each held at once
    queues: dict[str, int] = field(default_factory=dict)
    queue_peaks: dict[str, int] = field(default_factory=dict)
    #: the loop thread's CPU and run-queue time since the previous health read (None: the
    #: loop has not started, or the counters are not readable here)
    loop_thread: ThreadCpu | None = None


class ServiceHandle(ABC):
    """What the REST/WebSocket layer needs from the running service (thread-safe)."""

    @property
    @abstractmethod
    def segment_names(self) -> tuple[str, ...]: ...

    @property
    @abstractmethod
    def event_log(self) -> EventLog: ...

    @abstractmethod
    def snapshot(self) -> Snapshot | None:
        """A consistent copy of the newest loop state; None before the first cycle."""

    @abstractmethod
    def health(self) -> ServiceHealth: ...

    @abstractmethod
    def ack(self, event_id: int, by: str) -> AckOutcome:
        """Acknowledge an event; releases its latch if the condition is gone.

        Raises UnknownEvent, NotAcknowledgeable, AlreadyAcknowledged or AckRefused.
        """

    @abstractmethod
    def mode(self) -> Mode: ...

    @abstractmethod
    def set_mode(self, *, motion: Motion | None, reaction: Reaction | None, by: str) -> Mode: ...

    @abstractmethod
    def thresholds(self) -> dict[str, Thresholds]: ...

    @abstractmethod
    def set_thresholds(self, update: Mapping[str, Thresholds], by: str) -> dict[str, Thresholds]:
        """Replace thresholds of the named segments; KeyError for an unknown name."""


class LocalService(ServiceHandle):
    """The in-process handle over the real event log, writer, policy and snapshot buffer."""

    def __init__(
        self,
        policy: Policy,
        event_log: EventLog,
        writer: EventWriter,
        snapshot_buffer: SnapshotBuffer,
        *,
        stale_after_s: float = 0.1,
        clock: Any = time.monotonic,
    ) -> None:
        if tuple(snapshot_buffer.layout.names) != policy.names:
            raise ValueError(
                f"snapshot segments {snapshot_buffer.layout.names} differ from the policy's "
                f"{policy.names}"
            )
        self.policy = policy
        self._log = event_log
        self.writer = writer
        self.snapshot_buffer = snapshot_buffer
        self.stale_after_s = stale_after_s
        self._clock = clock
        self._started = clock()
        #: the first event id of this run: older rows of a shared log are an earlier run's
        self.first_event_id = event_log.last_id() + 1
        self._loop_t0: float | None = None
        self._loop_cpu: ThreadCpuWatch | None = None
        #: the service's parts that can degrade without stopping the robot (the REST front
        #: end, the recording): each answers why it is degraded, or None
        self._health_checks: list[Callable[[], str | None]] = []
        #: the loop's hand-off queues by name: callables giving the depth and the peak depth
        self._queues: dict[str, tuple[Callable[[], int], Callable[[], int]]] = {
            "events": (writer.queued, lambda: writer.peak)}
        self.hold = False  # read by the loop every cycle: True commands a hold
        self._mode_lock = threading.Lock()
        # Acks are serialised: a release and its record must not interleave with another ack
        # of the same event (else a lost race could re-latch an already-acknowledged event).
        self._ack_lock = threading.Lock()

    # -- loop side ---------------------------------------------------------------------------

    def step_policy(
        self,
        frame: Frame,
        t: float,
        levels: Sequence[float],
        faults: Sequence[int] | None = None,
        sensor_age_s: float = 0.0,
        overrun: bool = False,
        context: Sequence[Mapping[str, Any]] | None = None,
        stop_levels: Sequence[float] | StopLevels | None = None,
    ) -> int:
        """Run the policy for one cycle, queue its events, write its outputs into `frame`.

        Writes state, level, thresholds, faults and latch id per segment; the loop writes the
        estimator's outputs (detected, disk, s_c, wrench, residual) itself. `stop_levels`:
        the levels compared with the high thresholds where they differ (Policy.step).
        """
        policy = self.policy
        changed = policy.step(levels, faults, sensor_age_s, overrun, stop_levels)
        if changed:
            for event in policy.events(t, context):
                self.writer.submit(event)
        for seg, out in zip(policy.segments, frame.segments, strict=True):
            out.state = seg.state
            out.level = seg.level
            out.low = seg.low
            out.high = seg.high
            out.faults = seg.latched_faults | seg.active_faults
            out.latch_id = seg.latch_id if seg.state >= SegmentState.STOP else 0
        return changed

    # -- ServiceHandle -----------------------------------------------------------------------

    @property
    def segment_names(self) -> tuple[str, ...]:
        return self.policy.names

    @property
    def event_log(self) -> EventLog:
        return self._log

    def snapshot(self) -> Snapshot | None:
        return self.snapshot_buffer.read()

    def add_health_check(self, check: Callable[[], str | None]) -> None:
        """Have ``/v1/health`` show ``check()``'s answer as a reason while it is not None."""
        self._health_checks.append(check)

    def add_queue(self, name: str, depth: Callable[[], int], peak: Callable[[], int]) -> None:
        """Have ``/v1/health`` report ``depth()`` under ``queues[name]`` and ``peak()``
        under ``queue_peaks[name]``."""
        self._queues[name] = (depth, peak)

    def health(self) -> ServiceHealth:
        snap = self.snapshot_buffer.read()
        age = None if snap is None else max(0.0, time.time() - snap.wall_time)
        writer_ok = self.writer.running and not self.writer.failing
        reasons: list[str] = []
        stopped = False
        cpu = None if self._loop_cpu is None else self._loop_cpu.sample()
        if not writer_ok:
            reasons.append("event log not committing: " + (self.writer.last_error or "writer "
                                                            "stopped"))
        for check in self._health_checks:
            try:
                reason = check()
            except Exception as exc:  # a broken check must not break the health answer
                reason = f"health check {check!r} failed: {exc!r}"
            if reason:
                reasons.append(reason)
        if snap is not None:
            loop = snap.loop
            if loop.window and loop.window_overruns > OVERRUN_DEGRADED_FRACTION * loop.window:
                cause = "" if cpu is None else cpu.overrun_cause()
                reasons.append(f"{loop.window_overruns} of the last {loop.window} cycles "
                               f"overran ({100.0 * loop.window_overruns / loop.window:.0f} %)"
                               + (f": {cause}" if cause else ""))
            for seg in snap.segments:
                if SegmentState(seg.state).latched:
                    stopped = True
                    reasons.append(f"{seg.name}: latched {SegmentState(seg.state).name} "
                                   f"(latch {seg.latch_id}; acknowledge it)")
                if seg.faults:
                    reasons.append(f"{seg.name}: faults {', '.join(fault_names(seg.faults))}")
        status: HealthStatus
        if snap is None:
            status = "starting"
        elif age is not None and age > self.stale_after_s:
            status = "stalled"
            reasons.insert(0, f"no loop cycle published for {age:.3f} s")
        elif stopped:
            status = "stopped"
        elif reasons:
            status = "degraded"
        else:
            status = "ok"
        return ServiceHealth(
            status=status,
            alive=status in ("ok", "degraded", "stopped"),
            uptime_s=self._clock() - self._started,
            snapshot_age_s=age,
            events_committed=self.writer.committed,
            last_event_id=self._log.last_id(),
            event_log_failures=self.writer.failures,
            event_log_error=self.writer.last_error,
            details={"writer_running": self.writer.running},
            reasons=tuple(reasons),
            loop_thread=cpu,
            queues={name: depth() for name, (depth, _) in self._queues.items()},
            queue_peaks={name: peak() for name, (_, peak) in self._queues.items()},
        )

    def ack(self, event_id: int, by: str) -> AckOutcome:
        with self._ack_lock:
            outcome = self._ack(event_id, by)
        if outcome.released:
            self._await_frame_after(self.snapshot_buffer.published)
        return outcome

    def _await_frame_after(self, seq: int) -> None:
        """Return once the loop published a frame begun after frame `seq` was published, so a
        snapshot read after a release shows it (read-your-writes for REST clients). Frame
        seq + 1 may have been begun before the release; seq + 2 was not. Bounded by
        `stale_after_s`: a loop that does not cycle is reported by `health`, not waited for."""
        published_at = self.snapshot_buffer.latest_wall_time
        if published_at is None or time.time() - published_at > self.stale_after_s:
            return  # no loop cycling: nothing to wait for
        deadline = time.monotonic() + self.stale_after_s  # real time: `_clock` may be a test's
        while self.snapshot_buffer.published < seq + 2 and time.monotonic() < deadline:
            time.sleep(0.0005)

    def _ack(self, event_id: int, by: str) -> AckOutcome:
        target = self._log.check_ackable(event_id)
        if event_id < self.first_event_id:
            raise EarlierRunEvent(
                f"event {event_id} belongs to an earlier run of the service (this run's events "
                f"start at id {self.first_event_id}); its latches ended with that run")
        t = self._now()
        if not (target.latching and target.segment in self.policy.index):
            ack = self._log.ack(event_id, by, t=t)
            self.writer.publish([ack])
            return AckOutcome(target, ack, None, (), f"event {event_id} acknowledged")
        segment = target.segment
        result, message = self.policy.acknowledge(segment, target.latch_id)
        if result is AckResult.CONDITION_ACTIVE:
            refusal = self._append(
                Event(
                    kind=EventKind.ACK_REFUSED,
                    t=t,
                    segment=segment,
                    state=SegmentState(self.policy.segments[self.policy.index[segment]].state),
                    latch_id=target.latch_id,
                    message=message,
                    ack_of=event_id,
                    by=by,
                )
            )
            raise AckRefused(message, refusal)
        also: tuple[Event, ...] = ()
        if result is AckResult.RELEASED:
            also = (
                Event(
                    kind=EventKind.RELEASED,
                    t=t,
                    segment=segment,
                    state=SegmentState.RUN,
                    latch_id=target.latch_id,
                    message=message,
                    by=by,
                ),
            )
        try:
            ack = self._log.ack(event_id, by, t=t, message=message, also=also)
        except BaseException:
            if result is AckResult.RELEASED:
                # No release without a durable record: put the latch back.
                self.policy.relatch(segment, target.latch_id)
            raise
        rows = [ack]
        if also:
            rows += self._log.since(ack.id, limit=len(also))
        self.writer.publish(rows)
        released = (segment,) if result is AckResult.RELEASED else ()
        return AckOutcome(target, ack, result, released, message)

    def mode(self) -> Mode:
        return Mode(motion="hold" if self.hold else "run", reaction=self.policy.reaction)

    def set_mode(self, *, motion: Motion | None, reaction: Reaction | None, by: str) -> Mode:
        with self._mode_lock:
            old = self.mode()
            new = Mode(motion=motion or old.motion, reaction=reaction or old.reaction)
            if new == old:
                return old
            event = Event(
                kind=EventKind.MODE,
                t=self._now(),
                by=by,
                message=f"mode {old.motion}/{old.reaction} -> {new.motion}/{new.reaction} by {by}",
                data={
                    "old": {"motion": old.motion, "reaction": old.reaction},
                    "new": {"motion": new.motion, "reaction": new.reaction},
                },
            )
            if new.motion == "hold":
                self.hold = True  # the safe direction takes effect before the record
            self._append(event)  # a failed commit leaves run/reaction unchanged
            self.policy.set_reaction(new.reaction)
            self.hold = new.motion == "hold"
            return new

    def thresholds(self) -> dict[str, Thresholds]:
        return self.policy.thresholds()

    def set_thresholds(self, update: Mapping[str, Thresholds], by: str) -> dict[str, Thresholds]:
        unknown = [n for n in update if n not in self.policy.index]
        if unknown:
            raise KeyError(f"unknown segments {unknown}; segments are {list(self.policy.names)}")
        cap = self.policy.settings.max_thresholds
        for name, th in update.items():
            problem = threshold_over_max(th, cap)
            if problem:
                raise ThresholdRefused(f"segments.{name}: {problem}, set in the service's "
                                       "configuration")
        old = self.policy.thresholds()
        self._append(
            Event(
                kind=EventKind.THRESHOLDS,
                t=self._now(),
                by=by,
                message=f"thresholds of {sorted(update)} changed by {by}",
                data={
                    n: {"old": old[n].model_dump(), "new": th.model_dump()}
                    for n, th in update.items()
                },
            )
        )
        return self.policy.set_thresholds(update)

    # -- lifecycle ---------------------------------------------------------------------------

    def note(self, message: str, **data: Any) -> int:
        """Append a service event (start, stop) durably; return its id."""
        return self._append(
            Event(kind=EventKind.SERVICE, t=self._now(), message=message, data=data)
        ).id

    def close(self, timeout: float = 5.0) -> None:
        """Commit queued events and stop the writer (the caller closes the log)."""
        self.writer.close(timeout)

    def _append(self, event: Event) -> LoggedEvent:
        event_id = self._log.append(event)
        row = self._log.get(event_id)
        if row is None:
            raise EventLogError(f"event {event_id} not readable after commit")
        self.writer.publish([row])
        return row

    def loop_started(self, t0: float) -> None:
        """The loop's time zero (this handle's clock, s): events before its first published
        cycle are stamped with loop time from here, and with 0 before the loop runs."""
        self._loop_t0 = t0
        self._loop_cpu = ThreadCpuWatch.of_current_thread()  # called in the loop's thread

    def _now(self) -> float:
        """Loop time (s) for an event: the newest published cycle's, else the time since the
        loop started, else 0 (start-up, before the loop runs)."""
        t = self.snapshot_buffer.latest_t
        if t is not None and math.isfinite(t):
            return t
        t0 = self._loop_t0
        return 0.0 if t0 is None else max(0.0, self._clock() - t0)
