"""Event policy per segment: RUN / CONTACT / latched STOP or COMPLIANCE, and fail-safe faults.

Modelled on a cobot's contact/collision thresholds with a latched reflex (Franka): the input each
cycle is the segment's estimated force level (N, or a residual-to-threshold ratio when the
thresholds are set in that unit) plus fault flags.

- level ≥ low for `debounce_cycles` consecutive cycles: contact detected, state CONTACT
  (reported, motion continues);
- level ≥ high for `debounce_cycles` consecutive cycles: STOP or COMPLIANCE (the configured
  reaction), latched (the level compared with high may be another, the stop level: the contact
  stage's `estimators.wrench.level_lead`); a contact whose onset was not reported before its
  latch (it crossed both in one cycle, or only the stop level crossed) is reported with it, as
  a CONTACT_ONSET event just before the latch's;
- contact released after `release_cycles` consecutive cycles below low · hysteresis_factor;
- any fault (stale/missing sensor, non-finite state, estimator exception, overrun streak, slack
  tendon) goes to STOP at once, without debounce, latched; a fault while in COMPLIANCE upgrades
  it to STOP.

A latched state leaves only through `acknowledge(latch_id)`, and only when its condition is gone:
no contact detected and no fault for `release_cycles` cycles. Otherwise the acknowledgement is
refused (AckResult.CONDITION_ACTIVE), the latch stays, and the operator must remove the cause
and acknowledge again; an acknowledgement never arms a delayed release.

`SegmentPolicy.step` allocates no containers: it updates preallocated slots with plain floats
and ints. Events (which allocate) are built only on a transition, by `Policy.events`.
"""

from __future__ import annotations

import enum
import math
import threading
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from crguard.supervisor.events import Event, EventKind, Fault, SegmentState, fault_names
from crguard.supervisor.settings import PolicySettings, Reaction, Thresholds

#: the levels compared with the high thresholds, one per segment (ContactStage.stop_level)
StopLevels = npt.NDArray[np.float64]

_RUN = int(SegmentState.RUN)
_CONTACT = int(SegmentState.CONTACT)
_STOP = int(SegmentState.STOP)
_COMPLIANCE = int(SegmentState.COMPLIANCE)
_STALE = int(Fault.SENSOR_STALE)
_MISSING = int(Fault.SENSOR_MISSING)
_NON_FINITE = int(Fault.NON_FINITE_STATE)
_OVERRUN = int(Fault.OVERRUN_STREAK)


class Transition(enum.IntEnum):
    """What one policy step changed for a segment (at most one per step)."""

    NONE = 0
    CONTACT_ONSET = 1
    CONTACT_RELEASED = 2
    STOP = 3
    COMPLIANCE = 4
    FAULT = 5  # new fault bits while already latched in STOP


_NONE = int(Transition.NONE)
_T_ONSET = int(Transition.CONTACT_ONSET)
_T_RELEASED = int(Transition.CONTACT_RELEASED)
_T_STOP = int(Transition.STOP)
_T_COMPLIANCE = int(Transition.COMPLIANCE)
_T_FAULT = int(Transition.FAULT)

_TRANSITION_KIND = {
    _T_ONSET: EventKind.CONTACT_ONSET,
    _T_RELEASED: EventKind.CONTACT_RELEASED,
    _T_STOP: EventKind.STOP,
    _T_COMPLIANCE: EventKind.COMPLIANCE,
    _T_FAULT: EventKind.FAULT,
}


class AckResult(enum.Enum):
    """Outcome of an acknowledgement of a latch."""

    RELEASED = "released"  # the latch was cleared; the segment is in RUN again
    CONDITION_ACTIVE = "condition_active"  # refused: contact or fault still present
    SUPERSEDED = "superseded"  # that latch is over; a later latch is active (ack that one)
    NOT_LATCHED = "not_latched"  # the segment is not latched; nothing to release


class PolicyError(ValueError):
    """A policy was given an invalid configuration or input shape."""


class _LatchCounter:
    """Monotonic latch ids shared by the segments of one policy (0 means no latch)."""

    __slots__ = ("value",)

    def __init__(self) -> None:
        self.value = 0

    def next(self) -> int:
        self.value += 1
        return self.value


class SegmentPolicy:
    """The debounced, hysteretic, latching state machine of one segment (not thread-safe)."""

    __slots__ = (
        "name",
        "low",
        "high",
        "release_level",
        "reaction",
        "debounce_cycles",
        "release_cycles",
        "hysteresis_factor",
        "stale_limit_s",
        "state",
        "contact",
        "level",
        "stop_level",
        "active_faults",
        "latched_faults",
        "latch_id",
        "onset_at_latch",
        "low_count",
        "high_count",
        "release_count",
        "fault_clear_count",
        "_latches",
    )

    def __init__(
        self,
        name: str,
        thresholds: Thresholds,
        *,
        reaction: Reaction = "stop",
        debounce_cycles: int = 3,
        release_cycles: int = 20,
        hysteresis_factor: float = 0.8,
        stale_limit_s: float = 0.005,
        latches: _LatchCounter | None = None,
    ) -> None:
        if debounce_cycles < 1 or release_cycles < 1:
            raise PolicyError("debounce_cycles and release_cycles must be at least 1")
        if not 0.0 < hysteresis_factor <= 1.0:
            raise PolicyError(f"hysteresis_factor must be in (0, 1], got {hysteresis_factor}")
        if not stale_limit_s > 0.0:
            raise PolicyError(f"stale_limit_s must be positive, got {stale_limit_s}")
        self.name = name
        self.reaction: Reaction = reaction
        self.debounce_cycles = int(debounce_cycles)
        self.release_cycles = int(release_cycles)
        self.hysteresis_factor = float(hysteresis_factor)
        self.stale_limit_s = float(stale_limit_s)
        self.low = 0.0
        self.high = 0.0
        self.release_level = 0.0
        self.set_thresholds(thresholds)
        self._latches = latches if latches is not None else _LatchCounter()
        self.state = _RUN
        self.contact = False
        self.level = 0.0
        self.stop_level = 0.0
        self.active_faults = 0
        self.latched_faults = 0
        self.latch_id = 0
        self.onset_at_latch = False
        self.low_count = 0
        self.high_count = 0
        self.release_count = 0
        self.fault_clear_count = 0

    def set_thresholds(self, thresholds: Thresholds) -> None:
        """Replace the threshold pair (validated by the Thresholds model)."""
        self.low = float(thresholds.low)
        self.high = float(thresholds.high)
        self.release_level = self.low * self.hysteresis_factor

    @property
    def thresholds(self) -> Thresholds:
        return Thresholds(low=self.low, high=self.high)

    @property
    def condition_clear(self) -> bool:
        """True when a latch may be released: no contact and no fault for release_cycles."""
        return (not self.contact) and self.fault_clear_count >= self.release_cycles

    def step(self, level: float, faults: int = 0, sensor_age_s: float = 0.0,
             stop_level: float | None = None) -> int:
        """Advance one cycle; return the Transition code (int, 0 for none).

        `level`: estimated force level in the thresholds' unit; `faults`: Fault bits raised by
        the caller (estimator exception, slack tendon, non-finite state, ...); `sensor_age_s`:
        age of the newest sensor sample, NaN or inf when there is none; `stop_level`: the
        level compared with `high` where it differs from `level` (the contact stage's
        `estimators.wrench.level_lead`), `level` when None or not finite.
        """
        f = int(faults)
        if not math.isfinite(sensor_age_s):
            f |= _MISSING
        elif sensor_age_s > self.stale_limit_s:
            f |= _STALE
        if math.isfinite(level):
            self.level = level
            s = level if stop_level is None or not math.isfinite(stop_level) else stop_level
            self.stop_level = s
            # Counters saturate at the count that matters, so they stay small cached ints.
            k = self.debounce_cycles
            m = self.release_cycles
            c = self.low_count
            self.low_count = (c + 1 if c < k else k) if level >= self.low else 0
            c = self.high_count
            self.high_count = (c + 1 if c < k else k) if s >= self.high else 0
            c = self.release_count
            self.release_count = (c + 1 if c < m else m) if level < self.release_level else 0
        else:
            # An unknown level is neither over a threshold nor clear of one.
            f |= _NON_FINITE
            self.level = math.nan
            self.stop_level = math.nan
            self.low_count = 0
            self.high_count = 0
            self.release_count = 0
        self.active_faults = f
        c = self.fault_clear_count
        self.fault_clear_count = 0 if f else (c + 1 if c < self.release_cycles else c)

        onset = False
        released = False
        if not self.contact:
            if self.low_count >= self.debounce_cycles:
                self.contact = True
                onset = True
        elif self.release_count >= self.release_cycles:
            self.contact = False
            released = True

        state = self.state
        if f:
            if state != _STOP:
                # Fail safe: any fault goes to STOP now (COMPLIANCE included), no debounce.
                self.state = _STOP
                self.latch_id = self._latches.next()
                self.latched_faults = f
                return _T_STOP
            new = f & ~self.latched_faults
            if new:
                self.latched_faults |= new
                return _T_FAULT
            return _NONE
        if state == _STOP or state == _COMPLIANCE:
            return _NONE
        if self.high_count >= self.debounce_cycles:
            self.latch_id = self._latches.next()
            self.latched_faults = 0
            # A force latch is a contact: one not reported yet (state RUN) is reported with
            # the latch (Policy.events), and its release counts from here.
            self.onset_at_latch = state == _RUN
            if not self.contact:
                self.contact = True
                self.release_count = 0
            if self.reaction == "compliance":
                self.state = _COMPLIANCE
                return _T_COMPLIANCE
            self.state = _STOP
            return _T_STOP
        if state == _RUN and (onset or self.contact):
            self.state = _CONTACT
            return _T_ONSET
        if state == _CONTACT and (released or not self.contact):
            self.state = _RUN
            return _T_RELEASED
        return _NONE

    def acknowledge(self, latch_id: int) -> AckResult:
        """Release the latch `latch_id` if its condition is gone (see the module docstring)."""
        if self.state != _STOP and self.state != _COMPLIANCE:
            return AckResult.NOT_LATCHED
        if latch_id != self.latch_id:
            return AckResult.SUPERSEDED
        if not self.condition_clear:
            return AckResult.CONDITION_ACTIVE
        self.state = _RUN
        self.latched_faults = 0
        self.high_count = 0
        return AckResult.RELEASED

    def refusal_reason(self) -> str:
        """Why the current latch cannot be released yet (for messages to the operator)."""
        reasons = []
        if self.contact:
            reasons.append(
                f"contact still detected (level {self.level:.3g}, release below "
                f"{self.release_level:.3g} for {self.release_cycles} cycles)"
            )
        if self.fault_clear_count < self.release_cycles:
            active = fault_names(self.active_faults) or ["cleared too recently"]
            reasons.append("fault " + ", ".join(active))
        return "; ".join(reasons) or "condition clear"


class RatioLevel:
    """Per-coordinate residual-to-threshold ratio as a policy level: max_i |r_i| / th_i.

    Use with thresholds in unit "ratio" (e.g. low 1.0, high 2.0). Preallocated scratch, so a
    call allocates no arrays. A non-positive or non-finite threshold yields NaN (a fault).
    """

    __slots__ = ("_scratch",)

    def __init__(self, n: int) -> None:
        if n < 1:
            raise PolicyError("a ratio level needs at least one coordinate")
        self._scratch = np.zeros(n)

    def __call__(
        self, residual: npt.NDArray[np.float64], threshold: npt.NDArray[np.float64]
    ) -> float:
        if not (float(threshold.min()) > 0.0 and math.isfinite(float(threshold.max()))):
            return math.nan  # also catches NaN thresholds
        s = self._scratch
        np.abs(residual, out=s)
        np.divide(s, threshold, out=s)
        value = float(s.max())
        return value if math.isfinite(value) else math.nan


class Policy:
    """The event policy of all segments: one lock-protected SegmentPolicy each, plus the
    service-wide overrun streak. The loop calls `step` every cycle; REST threads call
    `acknowledge`, `set_thresholds` and `set_reaction`."""

    def __init__(self, settings: PolicySettings, segments: Sequence[str]) -> None:
        if not segments:
            raise PolicyError("the policy needs at least one segment")
        if len(set(segments)) != len(segments):
            raise PolicyError(f"segment names must be unique, got {list(segments)}")
        unknown = set(settings.thresholds) - set(segments)
        if unknown:
            raise PolicyError(
                f"thresholds given for unknown segments {sorted(unknown)}; segments are "
                f"{list(segments)}"
            )
        self.settings = settings
        self.names: tuple[str, ...] = tuple(segments)
        self.index: dict[str, int] = {n: i for i, n in enumerate(self.names)}
        self._latches = _LatchCounter()
        self.segments: tuple[SegmentPolicy, ...] = tuple(
            SegmentPolicy(
                n,
                settings.thresholds_for(n),
                reaction=settings.reaction,
                debounce_cycles=settings.debounce_cycles,
                release_cycles=settings.release_cycles,
                hysteresis_factor=settings.hysteresis_factor,
                stale_limit_s=settings.stale_limit_s,
                latches=self._latches,
            )
            for n in self.names
        )
        self.transitions: list[int] = [0] * len(self.names)
        self.overrun_streak_limit = settings.overrun_streak
        self.overrun_count = 0
        self._lock = threading.Lock()

    def step(
        self,
        levels: Sequence[float],
        faults: Sequence[int] | None = None,
        sensor_age_s: float = 0.0,
        overrun: bool = False,
        stop_levels: Sequence[float] | StopLevels | None = None,
    ) -> int:
        """Advance every segment one cycle; return how many segments changed.

        `levels[i]`, `faults[i]`: segment i's force level and Fault bits; `sensor_age_s` applies
        to all segments; `overrun`: whether the previous cycle missed its deadline;
        `stop_levels[i]`: where given, segment i's level compared with its high threshold.
        The per-segment transitions of this step are in `self.transitions`.
        """
        n = len(self.segments)
        if len(levels) != n or (faults is not None and len(faults) != n) or (
                stop_levels is not None and len(stop_levels) != n):
            raise PolicyError(f"expected {n} levels/faults/stop levels, got {len(levels)}")
        c = self.overrun_count
        self.overrun_count = (c + 1 if c < self.overrun_streak_limit else c) if overrun else 0
        shared = _OVERRUN if self.overrun_count >= self.overrun_streak_limit else 0
        changed = 0
        tr = self.transitions
        with self._lock:
            for i in range(n):
                f = shared if faults is None else faults[i] | shared
                code = self.segments[i].step(levels[i], f, sensor_age_s,
                                             None if stop_levels is None else stop_levels[i])
                tr[i] = code
                if code:
                    changed += 1
        return changed

    def events(self, t: float, context: Sequence[Mapping[str, Any]] | None = None) -> list[Event]:
        """Events for the transitions of the last step (call only when step returned > 0).

        `context[i]`, when given, is merged into segment i's event data (e.g. disk, s_c).
        """
        out: list[Event] = []
        with self._lock:
            for i, code in enumerate(self.transitions):
                if not code:
                    continue
                seg = self.segments[i]
                data: dict[str, Any] = {
                    "level": seg.level if math.isfinite(seg.level) else None,
                    "low": seg.low,
                    "high": seg.high,
                    "unit": self.settings.unit,
                }
                if math.isfinite(seg.stop_level) and seg.stop_level != seg.level:
                    data["stop_level"] = seg.stop_level  # what `high` was compared with
                if context is not None:
                    data.update(context[i])
                kind = _TRANSITION_KIND[code]
                faults = seg.latched_faults if code in (_T_STOP, _T_FAULT) else 0
                if faults:
                    data["faults"] = fault_names(faults)
                elif code in (_T_STOP, _T_COMPLIANCE) and seg.onset_at_latch:
                    out.append(Event(kind=EventKind.CONTACT_ONSET, t=t, segment=seg.name,
                                     state=SegmentState.CONTACT, faults=0, latch_id=0,
                                     message=f"{seg.name}: contact, reported with its "
                                             f"{kind.value}", data=dict(data)))
                out.append(
                    Event(
                        kind=kind,
                        t=t,
                        segment=seg.name,
                        state=SegmentState(seg.state),
                        faults=faults,
                        latch_id=seg.latch_id if code >= _T_STOP else 0,
                        message=_describe(kind, seg, faults, self.settings.unit),
                        data=data,
                    )
                )
        return out

    def acknowledge(self, segment: str, latch_id: int) -> tuple[AckResult, str]:
        """Try to release `segment`'s latch `latch_id`; return the outcome and a message."""
        seg = self.segments[self._segment_index(segment)]
        with self._lock:
            result = seg.acknowledge(latch_id)
            if result is AckResult.RELEASED:
                return result, f"{segment}: latch {latch_id} released, state RUN"
            if result is AckResult.CONDITION_ACTIVE:
                return result, f"{segment}: latch {latch_id} kept: {seg.refusal_reason()}"
            if result is AckResult.SUPERSEDED:
                return result, (
                    f"{segment}: latch {latch_id} is over; latch {seg.latch_id} is active"
                )
            return result, f"{segment}: not latched"

    def relatch(self, segment: str, latch_id: int) -> None:
        """Put a just-released latch back into STOP (its acknowledgement failed to commit)."""
        seg = self.segments[self._segment_index(segment)]
        with self._lock:
            if seg.state < _STOP:
                seg.state = _STOP
                seg.latch_id = latch_id

    def latched(self) -> dict[str, int]:
        """Active latch id per latched segment."""
        with self._lock:
            return {s.name: s.latch_id for s in self.segments if s.state >= _STOP}

    def thresholds(self) -> dict[str, Thresholds]:
        with self._lock:
            return {s.name: s.thresholds for s in self.segments}

    def set_thresholds(self, update: Mapping[str, Thresholds]) -> dict[str, Thresholds]:
        """Replace the thresholds of the named segments (all or none); return all thresholds."""
        for name in update:
            self._segment_index(name)
        with self._lock:
            for name, th in update.items():
                self.segments[self.index[name]].set_thresholds(th)
            return {s.name: s.thresholds for s in self.segments}

    @property
    def reaction(self) -> Reaction:
        return self.segments[0].reaction

    def set_reaction(self, reaction: Reaction) -> None:
        """Reaction to a force over the high threshold from now on (active latches stay)."""
        if reaction not in ("stop", "compliance"):
            raise PolicyError(f"reaction must be 'stop' or 'compliance', got {reaction!r}")
        with self._lock:
            for s in self.segments:
                s.reaction = reaction

    def _segment_index(self, name: str) -> int:
        try:
            return self.index[name]
        except KeyError:
            raise KeyError(f"unknown segment {name!r}; segments are {list(self.names)}") from None


def _describe(kind: EventKind, seg: SegmentPolicy, faults: int, unit: str) -> str:
    level = f"{seg.level:.3g} {unit}" if math.isfinite(seg.level) else "non-finite"
    if faults:
        return f"{seg.name}: {kind.value} on fault {', '.join(fault_names(faults))}"
    if kind is EventKind.CONTACT_ONSET:
        return f"{seg.name}: contact, level {level} ≥ low {seg.low:.3g}"
    if kind is EventKind.CONTACT_RELEASED:
        return f"{seg.name}: contact released, level {level}"
    if math.isfinite(seg.stop_level) and seg.stop_level != seg.level:
        level = f"{seg.stop_level:.3g} {unit} (with the force's lead)"
    return f"{seg.name}: {kind.value}, level {level} ≥ high {seg.high:.3g}"
