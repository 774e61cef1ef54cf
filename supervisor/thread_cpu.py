"""Where the loop thread's time goes, from the kernel's per-thread scheduler counters: how much
of the wall time it ran on a CPU and how much it was runnable but waiting for one (another
task held the core). `/v1/health` reads it to say why cycles overran: a loop that waits for a
CPU shares its core with other programs; one that runs most of the period computes too much
for its rate.

Linux only (`/proc/self/task/<tid>/schedstat`: ns on a CPU, ns waiting on a run queue,
time slices); elsewhere :meth:`ThreadCpuWatch.sample` answers None.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

#: a loop thread that waited for a CPU this fraction of the time shares its core with others
WAIT_SIGNIFICANT = 0.05
#: the shortest interval a sample covers, s: fractions of a shorter one are noise
MIN_INTERVAL_S = 0.05
#: a loop thread that ran this fraction of the time has little left of its period
RUN_SIGNIFICANT = 0.6

_POLICY_NAMES = {getattr(os, name): name for name in
                 ("SCHED_OTHER", "SCHED_FIFO", "SCHED_RR", "SCHED_BATCH", "SCHED_IDLE")
                 if hasattr(os, name)}


@dataclass(frozen=True, slots=True)
class ThreadCpu:
    """One thread over ``interval_s`` (s) of wall time: the fraction it ran on a CPU and the
    fraction it was runnable but waited for one; its scheduling policy and priority."""

    run_fraction: float
    wait_fraction: float
    interval_s: float
    scheduler: str
    priority: int

    def overrun_cause(self) -> str:
        """Why a loop thread with these figures misses deadlines, one clause ('' when the
        counters point at neither cause)."""
        if self.wait_fraction >= WAIT_SIGNIFICANT:
            fix = ("free a core for it (loop.cpus)" if self.scheduler in ("SCHED_FIFO",
                                                                            "SCHED_RR")
                   else "give it loop.realtime_priority or a core of its own (loop.cpus)")
            return (f"the loop thread waited for a CPU {100 * self.wait_fraction:.0f} % of the "
                    f"last {self.interval_s:.1f} s under {self.scheduler} (other programs on "
                    f"its cores): {fix}")
        if self.run_fraction >= RUN_SIGNIFICANT:
            return (f"the loop thread computed {100 * self.run_fraction:.0f} % of the last "
                    f"{self.interval_s:.1f} s: its cycle is too heavy for loop.rate_hz here "
                    "(lower the rate)")
        return ""


def _read_schedstat(path: Path) -> tuple[int, int] | None:
    """(ns on a CPU, ns waiting for one) of a thread; None when unreadable (gone, not Linux)."""
    try:
        fields = path.read_text().split()
        return int(fields[0]), int(fields[1])
    except (OSError, ValueError, IndexError):
        return None


class ThreadCpuWatch:
    """Samples one thread's scheduler counters; each :meth:`sample` covers the time since the
    previous one, or repeats it (None before the first) while less than ``min_interval_s``
    (s, at least :data:`MIN_INTERVAL_S`) has passed: a busy health endpoint must not shrink
    the interval to noise."""

    def __init__(self, tid: int, clock: Callable[[], float] = time.monotonic,
                 min_interval_s: float = 0.5) -> None:
        self.tid = int(tid)
        self._path = Path(f"/proc/self/task/{self.tid}/schedstat")
        self._clock = clock
        self.min_interval_s = float(min_interval_s)
        self._lock = threading.Lock()
        first = _read_schedstat(self._path)
        self._prev = None if first is None else (clock(), *first)
        self._last: ThreadCpu | None = None

    @classmethod
    def of_current_thread(cls, min_interval_s: float = 0.5) -> ThreadCpuWatch:
        """A watch on the calling thread (call it from the thread to watch)."""
        return cls(threading.get_native_id(), min_interval_s=min_interval_s)

    def _scheduling(self) -> tuple[str, int]:
        try:
            policy = os.sched_getscheduler(self.tid)
            priority = os.sched_getparam(self.tid).sched_priority
        except (OSError, AttributeError):
            return "unknown", 0
        return _POLICY_NAMES.get(policy, str(policy)), int(priority)

    def sample(self) -> ThreadCpu | None:
        """The thread's figures since the previous sample (None: counters unreadable)."""
        with self._lock:
            now = self._clock()
            prev = self._prev
            if prev is None:
                return None
            wall = now - prev[0]
            if wall < max(self.min_interval_s, MIN_INTERVAL_S):
                return self._last
            cur = _read_schedstat(self._path)
            if cur is None:
                return None
            scheduler, priority = self._scheduling()
            self._last = ThreadCpu(
                run_fraction=min(1.0, (cur[0] - prev[1]) * 1e-9 / wall),
                wait_fraction=min(1.0, (cur[1] - prev[2]) * 1e-9 / wall),
                interval_s=wall, scheduler=scheduler, priority=priority)
            self._prev = (now, *cur)
            return self._last
