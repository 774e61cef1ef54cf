"""Snapshot double buffer: consistent copies under a concurrent writer; loop statistics."""

from __future__ import annotations

import math
import threading

import numpy as np
import pytest

from crguard.supervisor.events import SegmentState
from crguard.supervisor.snapshot import (
    LoopStats,
    SegmentLayout,
    SnapshotBuffer,
    SnapshotError,
    SnapshotLayout,
    layout_for,
)


def test_read_before_and_after_publish() -> None:
    buf = SnapshotBuffer(layout_for(["a", "b"], ["gmo", "jfd"], driver_counters=["rx"]))
    assert buf.read() is None and buf.latest_t is None
    f = buf.begin()
    f.t = 0.25
    f.segments[1].set_contact(int(SegmentState.STOP), True, 4, 0.2133, 20.0, 5.0, 15.0, 0, 3)
    f.segments[1].wrench[:3] = (1.0, 2.0, 3.0)
    f.driver_counters[0] = 42
    buf.publish()
    snap = buf.read()
    assert snap is not None and snap.seq == 1 and snap.t == 0.25
    b = snap.segment("b")
    assert b.state is SegmentState.STOP and b.detected and b.disk == 4
    assert b.s_c == pytest.approx(0.2133) and b.margin == pytest.approx(-5.0)
    assert b.estimator == "jfd" and b.latch_id == 3
    assert b.wrench.tolist()[:3] == [1.0, 2.0, 3.0]
    a = snap.segment("a")
    assert not a.detected and a.disk is None and a.s_c is None
    assert snap.driver_counters == {"rx": 42}
    # The copy is private: the loop's next writes do not change it.
    f2 = buf.begin()
    f2.segments[1].wrench[:] = 0.0
    buf.publish()
    assert b.wrench[0] == 1.0


def test_the_estimator_diagnostic_is_published_by_name() -> None:
    """A segment whose estimator names diagnostic codes (skin fusion) gets the name of the
    code the loop wrote; a code out of range, or an estimator without any, reads None."""
    names = ("agree", "skin_without_residual", "residual_without_skin")
    layout = SnapshotLayout((SegmentLayout("p", "gmo", 6, 6, 10, 6),
                             SegmentLayout("d", "skin_fusion", 6, 6, 10, 6, names)))
    buf = SnapshotBuffer(layout)
    f = buf.begin()
    assert f.segments[0].diagnostic == -1 and f.segments[1].diagnostic == -1
    f.segments[1].diagnostic = 1
    buf.publish()
    snap = buf.read()
    assert snap is not None
    assert snap.segment("d").diagnostic == "skin_without_residual"
    assert snap.segment("p").diagnostic is None
    f = buf.begin()
    f.segments[1].diagnostic = 7
    buf.publish()
    snap = buf.read()
    assert snap is not None and snap.segment("d").diagnostic is None


def test_publish_needs_begin() -> None:
    buf = SnapshotBuffer(layout_for(["a"], ["gmo"]))
    with pytest.raises(SnapshotError):
        buf.publish()


def test_layout_validation() -> None:
    with pytest.raises(SnapshotError):
        SegmentLayout("a", "gmo", 0, 6, 10, 6)
    seg = SegmentLayout("a", "gmo", 6, 6, 10, 6)
    with pytest.raises(SnapshotError):
        SnapshotLayout((seg, seg))


def test_readers_never_see_torn_frames() -> None:
    """The writer stamps every field of a frame with its cycle number; readers check it."""
    buf = SnapshotBuffer(layout_for(["a", "b"], ["gmo", "gmo"], n_points=200))
    stop = threading.Event()
    errors: list[str] = []
    reads = [0]

    def writer() -> None:
        c = 0
        while not stop.is_set():
            c += 1
            f = buf.begin()
            f.cycle = c
            f.t = float(c)
            for s in f.segments:
                s.level = float(c)
                s.q[:] = c
                s.backbone[:] = c
                s.residual[:] = c
            buf.publish()

    def reader() -> None:
        while not stop.is_set():
            snap = buf.read()
            if snap is None:
                continue
            reads[0] += 1
            c = snap.cycle
            for s in snap.segments:
                if not (
                    s.level == c
                    and (s.q == c).all()
                    and (s.backbone == c).all()
                    and (s.residual == c).all()
                    and snap.t == c
                ):
                    errors.append(f"torn frame at cycle {c}")

    threads = [threading.Thread(target=writer, name="crguard-test-w")] + [
        threading.Thread(target=reader, name=f"crguard-test-r{i}") for i in range(2)
    ]
    for t in threads:
        t.start()
    stop.wait(0.5)
    stop.set()
    for t in threads:
        t.join(5)
    assert not errors, errors[:3]
    assert reads[0] > 50


def test_loop_stats_percentiles_and_window() -> None:
    stats = LoopStats(window=100)
    s0 = stats.summary()
    assert s0.cycles == 0 and math.isnan(s0.cycle_p50_us)
    for v in range(1, 201):
        stats.record(float(v), overrun=v > 195)
    s = stats.summary()
    assert s.cycles == 200 and s.overruns == 5 and s.window == 100
    assert s.cycle_max_us == 200.0 and s.cycle_last_us == 200.0
    window = np.arange(101, 201, dtype=float)
    assert s.cycle_p50_us == pytest.approx(np.percentile(window, 50))
    assert s.cycle_p99_us == pytest.approx(np.percentile(window, 99))
    stats.reset()
    assert stats.summary().cycles == 0


def test_loop_stats_reuse_percentiles_only_while_the_window_barely_changed() -> None:
    """Readers share one percentile pass while under 1 % of the window is new (and it is at
    most max_age_s old); the totals are always current."""
    stats = LoopStats(window=1000)
    for _ in range(1000):
        stats.record(100.0)
    assert stats.summary().cycle_p50_us == 100.0
    for _ in range(9):  # 0.9 % of the window
        stats.record(900.0)
    s = stats.summary()
    assert s.cycle_p50_us == 100.0 and s.cycle_p99_us == 100.0  # reused
    assert s.cycles == 1009 and s.cycle_max_us == 900.0 and s.cycle_last_us == 900.0
    assert stats._percentiles is not None and stats._percentiles[1] == 1000  # the pass reused
    stats.summary(max_age_s=0.0)  # too old for this caller: computed afresh
    assert stats._percentiles[1] == 1009
    for _ in range(600):
        stats.record(900.0)
    assert stats.summary().cycle_p50_us == 900.0  # 60 % new: computed afresh
    stats.reset()
    stats.record(5.0)
    assert stats.summary().cycle_p50_us == 5.0  # a reset forgets the old pass
