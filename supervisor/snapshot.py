"""State snapshot shared between the real-time loop (one writer) and REST/WebSocket readers.

Units: forces N, torques N·m, arc length `s_c` m (from the segment base), positions m in the
robot base frame, times s, cycle times µs; `q`, `q̇` in the segment's modal coordinates.

The loop owns two preallocated frames (double buffer). Each cycle it fills the back frame in
place (`begin()` returns it; plain float/int attributes and `arr[...] = value` copies into fixed
numpy arrays) and `publish()` flips it to the front. Readers copy the front frame and check a
sequence counter afterwards: if the writer started to overwrite that buffer during the copy they
retry, so a reader never sees a torn frame and the writer never waits for a reader. This relies
on attribute reads and writes of ints being atomic, which CPython guarantees.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from crguard.supervisor.events import SegmentState

FloatArray = npt.NDArray[np.float64]

WRENCH_SIZE = 6  # force (N) then moment (N·m), robot base frame


class SnapshotError(RuntimeError):
    """A snapshot could not be built or read."""


@dataclass(frozen=True, slots=True)
class SegmentLayout:
    """Static shape of one segment's snapshot: sizes are fixed at build time."""

    name: str
    estimator: str
    n_coords: int  # modal coordinates (q, q̇)
    n_residual: int  # estimator residual coordinates
    n_points: int  # backbone sample points
    n_disks: int  # disks including the end disk, numbered 1..n_disks base to tip
    #: names of the estimator's diagnostic codes (code i → name i); empty: it has none
    diagnostic_names: tuple[str, ...] = ()

    def diagnostic_name(self, code: int) -> str | None:
        """The name of an estimator diagnostic code; None for -1, unknown codes, or none."""
        return self.diagnostic_names[code] if 0 <= code < len(self.diagnostic_names) else None

    def __post_init__(self) -> None:
        for field in ("n_coords", "n_residual", "n_points", "n_disks"):
            if getattr(self, field) < 1:
                raise SnapshotError(f"segment {self.name!r}: {field} must be at least 1")


@dataclass(frozen=True, slots=True)
class SnapshotLayout:
    """Static shape of the whole snapshot."""

    segments: tuple[SegmentLayout, ...]
    driver_counters: tuple[str, ...] = ()
    unit: str = "N"  # unit of level/thresholds: "N" or "ratio"

    def __post_init__(self) -> None:
        names = [s.name for s in self.segments]
        if not names or len(set(names)) != len(names):
            raise SnapshotError(f"segment names must be unique and non-empty, got {names}")

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.segments)


class SegmentFrame:
    """Preallocated per-segment buffers the loop writes in place every cycle.

    `disk` is the contact disk number (1..n_disks, base to tip) or 0 when nothing is detected;
    `s_c` is NaN then. `level` is the force level the policy saw; `low`/`high` its thresholds.
    """

    __slots__ = (
        "state",
        "detected",
        "disk",
        "s_c",
        "level",
        "low",
        "high",
        "faults",
        "latch_id",
        "diagnostic",
        "wrench",
        "contact_point",
        "residual",
        "residual_threshold",
        "q",
        "qdot",
        "backbone",
        "disks",
    )

    def __init__(self, layout: SegmentLayout) -> None:
        self.state = int(SegmentState.RUN)
        self.detected = False
        self.disk = 0
        self.s_c = math.nan
        self.level = 0.0
        self.low = math.nan
        self.high = math.nan
        self.faults = 0
        self.latch_id = 0
        self.diagnostic = -1  # the estimator's diagnostic code (SegmentLayout); -1: none
        self.wrench: FloatArray = np.zeros(WRENCH_SIZE)
        self.contact_point: FloatArray = np.full(3, np.nan)
        self.residual: FloatArray = np.zeros(layout.n_residual)
        self.residual_threshold: FloatArray = np.full(layout.n_residual, np.nan)
        self.q: FloatArray = np.zeros(layout.n_coords)
        self.qdot: FloatArray = np.zeros(layout.n_coords)
        self.backbone: FloatArray = np.zeros((layout.n_points, 3))
        self.disks: FloatArray = np.zeros((layout.n_disks, 3))

    def set_contact(
        self,
        state: int,
        detected: bool,
        disk: int,
        s_c: float,
        level: float,
        low: float,
        high: float,
        faults: int = 0,
        latch_id: int = 0,
    ) -> None:
        """Write the scalar contact fields in one call (no allocation)."""
        self.state = state
        self.detected = detected
        self.disk = disk
        self.s_c = s_c
        self.level = level
        self.low = low
        self.high = high
        self.faults = faults
        self.latch_id = latch_id


class Frame:
    """One cycle's worth of loop state: time, per-segment buffers, driver counters."""

    __slots__ = ("t", "sensor_time", "cycle", "wall_time", "cycle_us", "segments",
                 "driver_counters")

    def __init__(self, layout: SnapshotLayout) -> None:
        self.t = 0.0
        self.sensor_time = math.nan  # the robot's clock of the samples this cycle used, s
        self.cycle = 0
        self.wall_time = 0.0
        self.cycle_us = 0.0
        self.segments = tuple(SegmentFrame(s) for s in layout.segments)
        self.driver_counters = np.zeros(len(layout.driver_counters), dtype=np.int64)


#: loop-time percentiles a reader gets may be this old, s (LoopStats.summary)
PERCENTILES_MAX_AGE_S = 0.1


class LoopStats:
    """Cycle compute times over a sliding window plus totals; written by the loop only."""

    __slots__ = ("_ring", "_late", "_i", "_n", "cycles", "overruns", "window_overruns",
                 "max_us", "last_us", "_lock", "_percentiles")

    def __init__(self, window: int = 10_000) -> None:
        if window < 1:
            raise SnapshotError("the loop statistics window must hold at least 1 cycle")
        self._ring: FloatArray = np.zeros(window)
        #: which of the window's cycles overran (a Python list: one item set per cycle)
        self._late: list[bool] = [False] * window
        self._i = 0
        self._n = 0
        self.cycles = 0
        self.overruns = 0
        self.window_overruns = 0  # overruns among the window's cycles (health's fraction)
        self.max_us = 0.0
        self.last_us = 0.0
        self._lock = threading.Lock()  # only for reset() vs. summary(); record() takes none
        #: (monotonic time, cycles recorded, p50, p99) at the last percentile computation
        self._percentiles: tuple[float, int, float, float] | None = None

    def record(self, cycle_us: float, overrun: bool = False) -> None:
        """Add one cycle's compute time (µs); `overrun`: it missed its deadline."""
        i = self._i
        self._ring[i] = cycle_us
        if self._late[i] != overrun:
            self.window_overruns += 1 if overrun else -1
            self._late[i] = overrun
        i += 1
        self._i = 0 if i == self._ring.shape[0] else i
        if self._n < self._ring.shape[0]:
            self._n += 1
        self.cycles += 1
        if overrun:
            self.overruns += 1
        if cycle_us > self.max_us:
            self.max_us = cycle_us
        self.last_us = cycle_us

    def summary(self, max_age_s: float = PERCENTILES_MAX_AGE_S) -> LoopStatsSnapshot:
        """Percentiles over the window (computed on the reader's time, not the loop's); the
        totals, the maximum and the last cycle are current.

        The percentiles of the previous call are reused while they are at most ``max_age_s``
        old and less than 1 % of the window has been recorded since: a pass over a window of
        thousands of cycles is a sort, costly beside a cycle's budget, and every REST read of
        the snapshot paid it in the loop's process (with the default ``max_age_s`` of 0.1 s,
        any request rate now costs at most about 10 passes a second)."""
        now = time.monotonic()
        with self._lock:
            n = self._n
            cycles = self.cycles
            cached = self._percentiles
            fresh = (cached is not None and now - cached[0] <= max_age_s
                     and 0 <= cycles - cached[1] < max(1, n // 100))
            window = None if fresh or not n else self._ring[:n].copy()
        if cached is not None and fresh:
            p50, p99 = cached[2], cached[3]
        elif window is not None:
            p50, p99 = (float(v) for v in np.percentile(window, [50.0, 99.0]))
            with self._lock:
                if self._percentiles is cached:  # no reset() in between
                    self._percentiles = (now, cycles, p50, p99)
        else:
            p50 = p99 = math.nan
        return LoopStatsSnapshot(
            cycles=self.cycles,
            overruns=self.overruns,
            window_overruns=self.window_overruns,
            cycle_p50_us=float(p50),
            cycle_p99_us=float(p99),
            cycle_max_us=self.max_us if n else math.nan,
            cycle_last_us=self.last_us if n else math.nan,
            window=n,
        )

    def reset(self) -> None:
        with self._lock:
            self._percentiles = None
            self._i = 0
            self._n = 0
            self.cycles = 0
            self.overruns = 0
            self.window_overruns = 0
            self._late = [False] * len(self._late)
            self.max_us = 0.0
            self.last_us = 0.0


@dataclass(frozen=True, slots=True)
class LoopStatsSnapshot:
    """Loop timing summary: cycle compute time percentiles (µs) and totals."""

    cycles: int
    overruns: int
    cycle_p50_us: float
    cycle_p99_us: float
    cycle_max_us: float
    cycle_last_us: float
    window: int
    window_overruns: int = 0  # of the window's cycles, how many overran


@dataclass(frozen=True, slots=True)
class SegmentSnapshot:
    """A reader's copy of one segment (arrays are private copies).

    `margin` = high − level: how far the force level is below the high threshold (negative
    above it).
    """

    name: str
    estimator: str
    state: SegmentState
    detected: bool
    disk: int | None
    s_c: float | None
    level: float
    low: float
    high: float
    margin: float
    faults: int
    latch_id: int
    #: the estimator's judgement of its sources (skin fusion: agree, skin_without_residual,
    #: residual_without_skin); None for estimators without one
    diagnostic: str | None
    wrench: FloatArray
    contact_point: FloatArray
    residual: FloatArray
    residual_threshold: FloatArray
    q: FloatArray
    qdot: FloatArray
    backbone: FloatArray
    disks: FloatArray


@dataclass(frozen=True, slots=True)
class Snapshot:
    """A consistent copy of one published frame plus loop statistics."""

    seq: int  # number of frames published so far; this copy is frame `seq`
    t: float
    cycle: int
    wall_time: float
    segments: tuple[SegmentSnapshot, ...]
    loop: LoopStatsSnapshot
    driver_counters: dict[str, int]
    unit: str
    sensor_time: float = math.nan  # robot clock of the samples the cycle used, s (NaN: none)

    def segment(self, name: str) -> SegmentSnapshot:
        for s in self.segments:
            if s.name == name:
                return s
        raise KeyError(name)


class SnapshotBuffer:
    """Double-buffered snapshot: one writer (`begin`/`publish`), any number of readers."""

    def __init__(self, layout: SnapshotLayout, *, stats_window: int = 10_000) -> None:
        self.layout = layout
        self._frames = (Frame(layout), Frame(layout))
        self._published = 0  # frames published; frame k lives in buffer (k - 1) % 2
        self._writing = 0  # number of the frame the writer is filling (or filled last)
        self.stats = LoopStats(stats_window)

    def begin(self) -> Frame:
        """The back frame to fill for this cycle; every field should be written."""
        n = self._published + 1
        self._writing = n  # announce before touching the buffer readers might be copying
        return self._frames[(n - 1) % 2]

    def publish(self) -> None:
        """Make the frame from `begin()` the one readers see."""
        if self._writing != self._published + 1:
            raise SnapshotError("publish() without a matching begin()")
        frame = self._frames[(self._writing - 1) % 2]
        frame.wall_time = time.time()
        self._published = self._writing

    @property
    def published(self) -> int:
        return self._published

    def newest(self) -> Frame:
        """The newest published frame itself, not a copy: for the writer's own thread (an
        offline replay reads it between cycles); other readers take a `Snapshot`."""
        if self._published == 0:
            raise SnapshotError("no frame is published yet")
        return self._frames[(self._published - 1) % 2]

    @property
    def latest_t(self) -> float | None:
        """Loop time (s) of the newest published frame; None before the first publish."""
        seq = self._published
        return None if seq == 0 else float(self._frames[(seq - 1) % 2].t)

    @property
    def latest_wall_time(self) -> float | None:
        """Wall time (s, `time.time`) the newest frame was published; None before the first."""
        seq = self._published
        return None if seq == 0 else float(self._frames[(seq - 1) % 2].wall_time)

    def read(self, *, retries: int = 50) -> Snapshot | None:
        """A consistent copy of the newest frame; None before the first publish."""
        for _ in range(retries):
            seq = self._published
            if seq == 0:
                return None
            copy = self._copy(self._frames[(seq - 1) % 2], seq)
            if self._writing < seq + 2:  # that buffer was not reused while we copied
                return copy
            time.sleep(0)
        raise SnapshotError(f"snapshot read kept racing the writer ({retries} tries)")

    def _copy(self, f: Frame, seq: int) -> Snapshot:
        segs = []
        for lay, s in zip(self.layout.segments, f.segments, strict=True):
            detected = bool(s.detected)
            level = float(s.level)
            high = float(s.high)
            segs.append(
                SegmentSnapshot(
                    name=lay.name,
                    estimator=lay.estimator,
                    state=SegmentState(s.state),
                    detected=detected,
                    disk=int(s.disk) if detected and s.disk else None,
                    s_c=float(s.s_c) if detected and math.isfinite(s.s_c) else None,
                    level=level,
                    low=float(s.low),
                    high=high,
                    margin=high - level,
                    faults=int(s.faults),
                    latch_id=int(s.latch_id),
                    diagnostic=lay.diagnostic_name(s.diagnostic),
                    wrench=s.wrench.copy(),
                    contact_point=s.contact_point.copy(),
                    residual=s.residual.copy(),
                    residual_threshold=s.residual_threshold.copy(),
                    q=s.q.copy(),
                    qdot=s.qdot.copy(),
                    backbone=s.backbone.copy(),
                    disks=s.disks.copy(),
                )
            )
        counters = {
            name: int(v)
            for name, v in zip(self.layout.driver_counters, f.driver_counters.tolist(), strict=True)
        }
        return Snapshot(
            seq=seq,
            t=float(f.t),
            cycle=int(f.cycle),
            wall_time=float(f.wall_time),
            segments=tuple(segs),
            loop=self.stats.summary(),
            driver_counters=counters,
            unit=self.layout.unit,
            sensor_time=float(f.sensor_time),
        )


def layout_for(
    names: Sequence[str],
    estimators: Sequence[str],
    *,
    n_coords: int = 6,
    n_residual: int = 6,
    n_points: int = 33,
    n_disks: int = 6,
    driver_counters: Sequence[str] = (),
    unit: str = "N",
) -> SnapshotLayout:
    """A layout with the same sizes for every segment (the reference robot's case)."""
    return SnapshotLayout(
        segments=tuple(
            SegmentLayout(n, e, n_coords, n_residual, n_points, n_disks)
            for n, e in zip(names, estimators, strict=True)
        ),
        driver_counters=tuple(driver_counters),
        unit=unit,
    )
