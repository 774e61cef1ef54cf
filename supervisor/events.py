"""Event types of the supervisor: segment states, fault codes and the records of the event log.

Times: `t` is the loop's monotonic time in seconds since the service started; `wall_time` is UTC
seconds since the epoch, stamped when the event log commits the row. Forces are in N, torques in
N·m, arc lengths in m.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Any


class SegmentState(enum.IntEnum):
    """Per-segment state of the event policy; STOP and COMPLIANCE are latched until ack."""

    RUN = 0
    CONTACT = 1
    STOP = 2
    COMPLIANCE = 3

    @property
    def latched(self) -> bool:
        return self in (SegmentState.STOP, SegmentState.COMPLIANCE)


class Fault(enum.IntFlag):
    """Fault flags, one bit per distinct fault code; any fault drives its segment to STOP."""

    NONE = 0
    SENSOR_STALE = 1  # newest sample older than the staleness limit (default 5 ms)
    SENSOR_MISSING = 2  # no sample received at all, or its age is not a finite number
    NON_FINITE_STATE = 4  # NaN/inf in q, q̇, residual or estimated force
    ESTIMATOR_EXCEPTION = 8  # the estimator raised during its step
    OVERRUN_STREAK = 16  # too many consecutive loop deadline overruns
    TENDON_SLACK = 32  # a released tendon went slack (tension below its floor)
    LOOP_STALL = 64  # the loop completed no cycle for loop.stall_limit_s (watchdog thread)
    SENSOR_IMPLAUSIBLE = 128  # a shape reading the backbone cannot take (backbone.max_strain)


def fault_names(flags: int) -> list[str]:
    """Names of the fault bits set in `flags`, lowest bit first (e.g. ["SENSOR_STALE"])."""
    return [f.name for f in Fault if f.value and flags & f.value and f.name is not None]


class EventKind(str, enum.Enum):
    """What an event log row records."""

    CONTACT_ONSET = "contact_onset"
    CONTACT_RELEASED = "contact_released"
    STOP = "stop"  # latched STOP (from force over the high threshold or from a fault)
    COMPLIANCE = "compliance"  # latched COMPLIANCE (force over the high threshold)
    FAULT = "fault"  # a new fault while the segment was already latched
    RELEASED = "released"  # a latched segment released by an acknowledgement
    ACK = "ack"  # an acknowledgement of an earlier event (`ack_of` names it)
    ACK_REFUSED = "ack_refused"  # an acknowledgement refused because the condition persists
    MODE = "mode"  # operator changed motion mode or reaction
    THRESHOLDS = "thresholds"  # operator changed thresholds
    SERVICE = "service"  # service start/stop and other lifecycle notes


@dataclass(frozen=True, slots=True)
class Event:
    """An event as the loop or the service produces it, before the log gives it an id.

    `segment` is None for service-wide events. `latch_id` ties a latching event (STOP,
    COMPLIANCE, FAULT) to the latch an acknowledgement must name; 0 when not latching.
    """

    kind: EventKind
    t: float
    segment: str | None = None
    state: SegmentState | None = None
    faults: int = 0
    latch_id: int = 0
    message: str = ""
    data: dict[str, Any] = field(default_factory=dict)
    ack_of: int | None = None
    by: str | None = None


@dataclass(frozen=True, slots=True)
class LoggedEvent:
    """An event as committed to the log: `id` is monotonic; `acked_by`/`ack_id` filled on read."""

    id: int
    wall_time: float
    kind: EventKind
    t: float
    segment: str | None
    state: SegmentState | None
    faults: int
    latch_id: int
    message: str
    data: dict[str, Any]
    ack_of: int | None
    by: str | None
    ack_id: int | None = None
    acked_by: str | None = None

    @property
    def latching(self) -> bool:
        return self.kind in (EventKind.STOP, EventKind.COMPLIANCE, EventKind.FAULT)
