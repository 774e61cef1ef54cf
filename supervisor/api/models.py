"""Public (response) and update (request) models of the REST API.

Units: forces N, moments N·m, `s_c` m from the segment base, positions m in the robot base
frame, times s, cycle times µs. Non-finite numbers are sent as null (JSON has no NaN).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from crguard.supervisor.events import LoggedEvent, SegmentState, fault_names
from crguard.supervisor.handle import AckOutcome, HealthStatus, Mode, ServiceHealth
from crguard.supervisor.settings import Reaction, Thresholds
from crguard.supervisor.snapshot import LoopStatsSnapshot, SegmentSnapshot, Snapshot
from crguard.supervisor.thread_cpu import ThreadCpu

StateName = Literal["RUN", "CONTACT", "STOP", "COMPLIANCE"]
_STATE_NAMES: dict[SegmentState, StateName] = {
    SegmentState.RUN: "RUN",
    SegmentState.CONTACT: "CONTACT",
    SegmentState.STOP: "STOP",
    SegmentState.COMPLIANCE: "COMPLIANCE",
}


def state_name(state: SegmentState) -> StateName:
    """The API's name of a policy state."""
    return _STATE_NAMES[state]


def _f(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _fl(a: np.ndarray) -> list[float | None]:
    return [_f(v) for v in a.ravel().tolist()]


def _pts(a: np.ndarray) -> list[list[float | None]]:
    return [[_f(v) for v in row] for row in a.tolist()]


class _Public(BaseModel):
    model_config = ConfigDict(frozen=True)


# -- health -----------------------------------------------------------------------------------


class LoopStatsPublic(_Public):
    cycles: int
    overruns: int
    cycle_p50_us: float | None
    cycle_p99_us: float | None
    cycle_max_us: float | None
    cycle_last_us: float | None
    window: int = Field(description="cycles in the percentile window")

    @classmethod
    def of(cls, s: LoopStatsSnapshot) -> LoopStatsPublic:
        return cls(
            cycles=s.cycles,
            overruns=s.overruns,
            cycle_p50_us=_f(s.cycle_p50_us),
            cycle_p99_us=_f(s.cycle_p99_us),
            cycle_max_us=_f(s.cycle_max_us),
            cycle_last_us=_f(s.cycle_last_us),
            window=s.window,
        )


class ModePublic(_Public):
    motion: Literal["run", "hold"]
    reaction: Reaction

    @classmethod
    def of(cls, m: Mode) -> ModePublic:
        return cls(motion=m.motion, reaction=m.reaction)


class LoopThreadPublic(_Public):
    run_fraction: float = Field(description="of the interval, the loop thread ran on a CPU")
    wait_fraction: float = Field(
        description="of the interval, the loop thread was runnable but waited for a CPU "
        "(other programs on its cores)")
    interval_s: float = Field(description="wall time these fractions cover, s")
    scheduler: str = Field(description="its scheduling policy, e.g. SCHED_OTHER, SCHED_FIFO")
    priority: int = Field(description="its real-time priority (0 under SCHED_OTHER)")

    @classmethod
    def of(cls, c: ThreadCpu) -> LoopThreadPublic:
        return cls(run_fraction=c.run_fraction, wait_fraction=c.wait_fraction,
                   interval_s=c.interval_s, scheduler=c.scheduler, priority=c.priority)


class HealthPublic(_Public):
    status: HealthStatus = Field(
        description="ok; starting (no cycle yet); stalled (no cycle lately, 503); stopped (a "
        "segment latched); degraded (faults, overruns or the event log failing)")
    reasons: list[str] = Field(description="why the status is not ok, one line each")
    alive: bool
    uptime_s: float
    snapshot_age_s: float | None
    t: float | None = Field(description="loop time of the newest snapshot, s")
    loop: LoopStatsPublic | None
    driver_counters: dict[str, int]
    events_committed: int
    last_event_id: int
    event_log_failures: int
    event_log_error: str | None
    mode: ModePublic
    loop_thread: LoopThreadPublic | None = Field(
        default=None, description="where the loop thread's time went since the previous "
        "health read (Linux; null before the loop starts)")
    queues: dict[str, int] = Field(
        default_factory=dict, description="items waiting in each hand-off queue off the loop: "
        "events (to the event log's writer), recording (to the recording writer process)")
    queue_peaks: dict[str, int] = Field(
        default_factory=dict, description="the most items each of those queues held at once "
        "since the start")

    @classmethod
    def of(cls, h: ServiceHealth, snap: Snapshot | None, mode: Mode) -> HealthPublic:
        return cls(
            status=h.status,
            reasons=list(h.reasons),
            alive=h.alive,
            uptime_s=h.uptime_s,
            snapshot_age_s=h.snapshot_age_s,
            t=snap.t if snap else None,
            loop=LoopStatsPublic.of(snap.loop) if snap else None,
            driver_counters=snap.driver_counters if snap else {},
            events_committed=h.events_committed,
            last_event_id=h.last_event_id,
            event_log_failures=h.event_log_failures,
            event_log_error=h.event_log_error,
            mode=ModePublic.of(mode),
            loop_thread=None if h.loop_thread is None else LoopThreadPublic.of(h.loop_thread),
            queues=dict(h.queues),
            queue_peaks=dict(h.queue_peaks),
        )


# -- contact ----------------------------------------------------------------------------------


class WrenchPublic(_Public):
    force: list[float | None] = Field(description="N, robot base frame")
    moment: list[float | None] = Field(description="N·m, robot base frame")


class ThresholdsPublic(_Public):
    low: float
    high: float


class ContactPublic(_Public):
    segment: str
    state: StateName
    detected: bool
    disk: int | None = Field(description="contact disk, 1..n base to tip")
    s_c: float | None = Field(description="contact arc length from the segment base, m")
    wrench: WrenchPublic
    contact_point: list[float | None] | None
    level: float | None = Field(description="force level the policy saw (unit)")
    unit: str
    thresholds: ThresholdsPublic
    margin: float | None = Field(description="high − level")
    residual: list[float | None]
    residual_threshold: list[float | None]
    estimator: str
    diagnostic: str | None = Field(
        description="the estimator's judgement of its sources, where it has one (skin_fusion: "
        "agree, skin_without_residual, residual_without_skin)")
    faults: list[str]
    latch_id: int | None

    @classmethod
    def of(cls, s: SegmentSnapshot, unit: str) -> ContactPublic:
        return cls(
            segment=s.name,
            state=state_name(s.state),
            detected=s.detected,
            disk=s.disk,
            s_c=s.s_c,
            wrench=WrenchPublic(force=_fl(s.wrench[:3]), moment=_fl(s.wrench[3:])),
            contact_point=_fl(s.contact_point) if s.detected else None,
            level=_f(s.level),
            unit=unit,
            thresholds=ThresholdsPublic(low=s.low, high=s.high),
            margin=_f(s.margin),
            residual=_fl(s.residual),
            residual_threshold=_fl(s.residual_threshold),
            estimator=s.estimator,
            diagnostic=s.diagnostic,
            faults=fault_names(s.faults),
            latch_id=s.latch_id or None,
        )


class ContactListPublic(_Public):
    t: float = Field(description="loop time of the cycle, s since the loop started")
    sensor_time: float | None = Field(
        description="the robot's clock of the samples that cycle used (string encoders), s; "
        "compare contact times with the robot's own logs on this clock")
    cycle: int
    seq: int
    segments: list[ContactPublic]

    @classmethod
    def of(cls, snap: Snapshot) -> ContactListPublic:
        return cls(
            t=snap.t,
            sensor_time=_f(snap.sensor_time),
            cycle=snap.cycle,
            seq=snap.seq,
            segments=[ContactPublic.of(s, snap.unit) for s in snap.segments],
        )


# -- segments ---------------------------------------------------------------------------------


class SegmentPublic(_Public):
    name: str
    estimator: str
    state: StateName | None
    n_coords: int
    n_disks: int


class SegmentStatePublic(_Public):
    name: str
    t: float
    q: list[float | None] = Field(description="modal coordinates")
    qdot: list[float | None] = Field(description="filtered modal velocities")
    backbone: list[list[float | None]] = Field(description="backbone points, m, base to tip")
    disks: list[list[float | None]] = Field(description="disk centres, m, disk 1..n")

    @classmethod
    def of(cls, s: SegmentSnapshot, t: float) -> SegmentStatePublic:
        return cls(
            name=s.name,
            t=t,
            q=_fl(s.q),
            qdot=_fl(s.qdot),
            backbone=_pts(s.backbone),
            disks=_pts(s.disks),
        )


# -- events -----------------------------------------------------------------------------------


class EventPublic(_Public):
    id: int
    wall_time: float = Field(description="UTC seconds since the epoch at commit")
    t: float = Field(description="loop time, s")
    kind: str
    segment: str | None
    state: str | None
    faults: list[str]
    latch_id: int | None
    message: str
    data: dict[str, Any]
    ack_of: int | None
    by: str | None
    acked: bool
    acked_by: str | None
    ack_id: int | None

    @classmethod
    def of(cls, e: LoggedEvent) -> EventPublic:
        return cls(
            id=e.id,
            wall_time=e.wall_time,
            t=e.t,
            kind=e.kind.value,
            segment=e.segment,
            state=e.state.name if e.state is not None else None,
            faults=fault_names(e.faults),
            latch_id=e.latch_id or None,
            message=e.message,
            data=e.data,
            ack_of=e.ack_of,
            by=e.by,
            acked=e.ack_id is not None,
            acked_by=e.acked_by,
            ack_id=e.ack_id,
        )


class EventListPublic(_Public):
    events: list[EventPublic]
    next_since: int = Field(description="pass as ?since= to get the events after these")
    last_id: int

    @classmethod
    def of(cls, events: Iterable[LoggedEvent], since: int, last_id: int) -> EventListPublic:
        items = [EventPublic.of(e) for e in events]
        return cls(events=items, next_since=items[-1].id if items else since, last_id=last_id)


class AckUpdate(BaseModel):
    """Optional body of POST /v1/events/{id}/ack."""

    model_config = ConfigDict(extra="forbid")

    by: str = Field(default="operator", min_length=1, max_length=100)


class AckPublic(_Public):
    event_id: int
    ack_id: int
    result: str = Field(description="released | not_latched | superseded | recorded")
    released: list[str]
    message: str

    @classmethod
    def of(cls, o: AckOutcome) -> AckPublic:
        return cls(
            event_id=o.event.id,
            ack_id=o.ack.id,
            result=o.result.value if o.result is not None else "recorded",
            released=list(o.released),
            message=o.message,
        )


# -- mode and thresholds ----------------------------------------------------------------------


class ModeUpdate(BaseModel):
    """PUT /v1/mode: change motion (run/hold) and/or the reaction (stop/compliance)."""

    model_config = ConfigDict(extra="forbid")

    motion: Literal["run", "hold"] | None = None
    reaction: Reaction | None = None
    by: str = Field(default="operator", min_length=1, max_length=100)

    @model_validator(mode="after")
    def _something(self) -> ModeUpdate:
        if self.motion is None and self.reaction is None:
            raise ValueError(
                "give motion ('run' or 'hold') and/or reaction ('stop' or 'compliance')"
            )
        return self


class ThresholdsListPublic(_Public):
    unit: str
    segments: dict[str, ThresholdsPublic]

    @classmethod
    def of(cls, th: dict[str, Thresholds], unit: str) -> ThresholdsListPublic:
        return cls(
            unit=unit, segments={n: ThresholdsPublic(low=t.low, high=t.high) for n, t in th.items()}
        )


#: a threshold as the API takes it: a JSON number (no strings, no booleans), finite, positive
StrictThreshold = Annotated[float, Field(strict=True, gt=0.0, allow_inf_nan=False)]


class ThresholdsInput(BaseModel):
    """One segment's new pair; the configured maximum is checked by the service."""

    model_config = ConfigDict(extra="forbid", strict=True)

    low: StrictThreshold = Field(description="CONTACT above this (unit)")
    high: StrictThreshold = Field(description="STOP/COMPLIANCE above this (unit)")

    @model_validator(mode="after")
    def _low_below_high(self) -> ThresholdsInput:
        if not self.low < self.high:
            raise ValueError(
                f"low threshold ({self.low}) must be below the high threshold ({self.high})"
            )
        return self

    def to_thresholds(self) -> Thresholds:
        return Thresholds(low=self.low, high=self.high)


class ThresholdsUpdate(BaseModel):
    """PUT /v1/thresholds: new low/high per named segment (others unchanged)."""

    model_config = ConfigDict(extra="forbid")

    segments: dict[str, ThresholdsInput] = Field(min_length=1, max_length=64)
    by: str = Field(default="operator", min_length=1, max_length=100)

    def thresholds(self) -> dict[str, Thresholds]:
        return {name: th.to_thresholds() for name, th in self.segments.items()}
