"""The fixed-rate loop: timing, deadlines, the watchdog and the loop counters.

:class:`FixedRateLoop` runs a :class:`CycleTarget` (the service) on a thread of its own. Cycle
``k`` starts at the absolute deadline ``t0 + k·period``, so a late cycle never shifts later
ones; a cycle that ends after the next deadline is an overrun, and the deadlines it ran past
are skipped and counted, never caught up in a burst. Until the target reports its sensors
ready, each period only polls them. A watchdog thread calls the target's ``on_stall`` when no
cycle completes for ``stall_limit_s`` (once per stall) and logs where the loop thread is.
Times in s on the target's monotonic clock; loop time ``t`` in s since the loop started.
"""

from __future__ import annotations

import logging
import math
import sys
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from crguard.configs.realtime import name_os_thread, set_thread_scheduling
from crguard.supervisor.config import LoopSettings

log = logging.getLogger(__name__)


@dataclass
class LoopCounters:
    """Loop timing totals beyond the compute-time window in the snapshot (all since start)."""

    cycles: int = 0
    overruns: int = 0  # cycles that ended after the next deadline
    missed_deadlines: int = 0  # deadlines skipped because a cycle ran past them
    max_wake_late_us: float = 0.0  # how late the loop woke after a deadline, worst case
    estimator_exceptions: int = 0
    commands_sent: int = 0
    command_errors: int = 0
    loop_stalls: int = 0  # stalls the watchdog caught (no cycle for loop.stall_limit_s)
    started_at_t: float = math.nan  # loop time when every sensor had delivered (s)


class CycleTarget(Protocol):
    """What the loop drives: the service's cycle and its reactions to the loop's faults."""

    def loop_started(self, t0: float) -> None:
        """The loop thread runs; ``t0`` is its first deadline (monotonic, s)."""

    def poll_startup(self, start: float, t: float) -> bool:
        """Before stepping begins: poll the sensors at monotonic ``start``, loop time ``t``;
        True once the cycle may step (every sensor seen, or the start-up timeout passed)."""

    def step(self, t: float, now: float) -> None:
        """One cycle at loop time ``t``, begun at monotonic ``now``."""

    def on_stall(self) -> None:
        """From the watchdog thread: no cycle completed for the stall limit."""

    def on_failure(self, exc: BaseException) -> None:
        """On the loop thread, inside its ``except``: the loop itself raised ``exc``."""

    def on_exit(self) -> None:
        """On the loop thread, last: the loop ends (failed or asked to stop)."""


class FixedRateLoop:
    """Build once with the loop settings, then :meth:`start`, :meth:`request_stop` /
    :meth:`stop`. ``last_overrun`` and ``stall_pending`` are read by the target's step (the
    latter set by the watchdog, cleared by the target once it has latched the fault)."""

    def __init__(self, target: CycleTarget, settings: LoopSettings,
                 clock: Callable[[], float] = time.monotonic,
                 counters: LoopCounters | None = None) -> None:
        self.target = target
        self.settings = settings
        self.period = settings.period_s
        self.clock = clock
        self.counters = counters if counters is not None else LoopCounters()
        #: at least three periods: a slow configured rate is no stall
        self.stall_limit_s = max(settings.stall_limit_s, 3.0 * self.period)
        self.last_overrun = False  # the newest cycle ended after the next deadline
        self.stall_pending = False  # a stall the watchdog caught, for the next cycle to latch
        self.thread: threading.Thread | None = None
        self.watchdog: threading.Thread | None = None
        self._stop = threading.Event()
        # monotonic end of the newest loop iteration (inf: the loop has not run yet)
        self._last_cycle_end = math.inf

    @property
    def running(self) -> bool:
        return self.thread is not None and self.thread.is_alive()

    def start(self, record: Callable[[float, bool], None]) -> None:
        """Start the loop thread and the watchdog. ``record(cycle_us, overrun)`` gets every
        stepped cycle's compute time (the snapshot's statistics window)."""
        if self.thread is not None:
            raise RuntimeError("the loop is already started")
        self.thread = threading.Thread(target=self._run, args=(record,), name="crguard-loop",
                                       daemon=True)
        self.thread.start()
        self.watchdog = threading.Thread(target=self._watch, name="crguard-watchdog",
                                         daemon=True)
        self.watchdog.start()

    def request_stop(self) -> None:
        """Ask the loop to end after its current cycle (safe from a signal handler)."""
        self._stop.set()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the loop ends (True) or ``timeout`` passes (False)."""
        thread = self.thread
        if thread is None:
            return True
        thread.join(timeout)
        return not thread.is_alive()

    def stop(self, timeout: float = 10.0) -> None:
        """End the loop and the watchdog, waiting up to ``timeout`` for each. Idempotent."""
        self._stop.set()
        thread, self.thread = self.thread, None
        if thread is not None:
            thread.join(timeout)
            if thread.is_alive():
                log.error("the loop thread did not stop within %.1f s", timeout)
        watchdog, self.watchdog = self.watchdog, None
        if watchdog is not None:
            watchdog.join(timeout)

    def _run(self, record: Callable[[float, bool], None]) -> None:
        old_switch = sys.getswitchinterval()
        sys.setswitchinterval(self.settings.switch_interval_s)
        try:
            name_os_thread("crguard-loop")  # what top -H and per-thread CPU counters show
            # checked at the service's build
            set_thread_scheduling(self.settings.realtime_priority, self.settings.cpus)
            self._cycles(record)
        except BaseException as exc:  # the loop itself broke: the target tells the robot
            self.target.on_failure(exc)
        finally:
            sys.setswitchinterval(old_switch)
            self.target.on_exit()

    def _cycles(self, record: Callable[[float, bool], None]) -> None:
        clock, target = self.clock, self.target
        period = self.period
        spin = self.settings.spin_s
        counters = self.counters
        stop = self._stop
        ready = False
        t0 = clock()
        target.loop_started(t0)
        k = 0
        while not stop.is_set():
            deadline = t0 + k * period
            remaining = deadline - clock()
            if remaining > spin:
                stop.wait(remaining - spin)
            while clock() < deadline:
                time.sleep(0)
            start = clock()
            late_us = (start - deadline) * 1e6
            if late_us > counters.max_wake_late_us:
                counters.max_wake_late_us = late_us
            t = k * period
            if not ready:
                ready = target.poll_startup(start, t)
                if ready:
                    counters.started_at_t = t
            if ready:
                target.step(t, start)
            end = clock()
            cycle_us = (end - start) * 1e6
            next_deadline = t0 + (k + 1) * period
            overrun = end > next_deadline
            k += 1
            if overrun:
                missed = int((end - t0) / period) - k + 1
                counters.overruns += 1
                counters.missed_deadlines += missed
                k += missed
            self.last_overrun = overrun
            self._last_cycle_end = end
            if ready:
                record(cycle_us, overrun)
                counters.cycles += 1

    def _watch(self) -> None:
        """Watchdog thread: a loop that completes no cycle for ``stall_limit_s`` gets
        ``on_stall`` (the robot stopped from here) and its stack logged, once per stall. It
        needs the GIL: it acts while the loop waits (I/O, a lock, a native call that releases
        the GIL), and the robot's own heartbeat watchdog covers a loop that holds it."""
        name_os_thread("crguard-watch")
        limit = self.stall_limit_s
        stalled_since = math.nan
        loop_thread = self.thread
        while not self._stop.wait(limit / 4.0):
            now = self.clock()
            quiet = now - self._last_cycle_end
            if not quiet > limit:
                if math.isfinite(stalled_since):
                    log.warning("the loop resumed after a %.3f s stall", now - stalled_since)
                    stalled_since = math.nan
                continue
            if math.isfinite(stalled_since):
                continue  # this stall is already handled
            stalled_since = self._last_cycle_end
            self.counters.loop_stalls += 1
            self.stall_pending = True
            self.target.on_stall()
            ident = loop_thread.ident if loop_thread is not None else None
            frame = sys._current_frames().get(ident) if ident is not None else None
            where = "".join(traceback.format_stack(frame)) if frame is not None else "?"
            log.error("the loop completed no cycle for %.3f s (limit %.3f s): quick stop sent; "
                      "the loop is at:\n%s", quiet, limit, where)
