"""The fixed-rate loop on its own (supervisor/loop.py): start-up polling, skipped deadlines, the
watchdog and the failure path, with a small target in place of the service and the real clock.

Timings are chosen so that a loaded 2-core machine cannot change the outcome: the assertions
read what the loop counted and the loop times it handed the target (exact multiples of the
period by construction), never how late a thread woke.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

import pytest

from crguard.supervisor.config import LoopSettings
from crguard.supervisor.loop import FixedRateLoop

PERIOD = 0.01  # s; loop.rate_hz = 100


class Target:
    """Records what the loop asked of it; `slow_at` cycles sleep `slow_s`, `stall_at` blocks
    until released, `raise_at` raises."""

    def __init__(self, ready_after: int = 0, slow_at: int | None = None, slow_s: float = 0.0,
                 stall_at: int | None = None, raise_at: int | None = None) -> None:
        self.ready_after = ready_after
        self.slow_at, self.slow_s = slow_at, slow_s
        self.stall_at, self.raise_at = stall_at, raise_at
        self.polls: list[float] = []
        self.steps: list[float] = []
        self.stalls = 0
        self.failure: BaseException | None = None
        self.exited = threading.Event()
        self.release = threading.Event()
        self.t0: float | None = None

    def loop_started(self, t0: float) -> None:
        self.t0 = t0

    def poll_startup(self, start: float, t: float) -> bool:
        self.polls.append(t)
        return len(self.polls) > self.ready_after

    def step(self, t: float, now: float) -> None:
        k = len(self.steps)
        self.steps.append(t)
        if k == self.slow_at:
            time.sleep(self.slow_s)
        if k == self.stall_at:
            self.release.wait(5.0)
        if k == self.raise_at:
            raise RuntimeError("estimator blew up")

    def on_stall(self) -> None:
        self.stalls += 1

    def on_failure(self, exc: BaseException) -> None:
        self.failure = exc

    def on_exit(self) -> None:
        self.exited.set()


def _loop(target: Target, **settings: float) -> FixedRateLoop:
    return FixedRateLoop(target, LoopSettings(rate_hz=1.0 / PERIOD, **settings))


def _until(cond: Callable[[], bool], timeout: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.005)
    return False


def test_start_up_polls_until_ready_then_steps_on_the_period_grid() -> None:
    target = Target(ready_after=3)
    loop = _loop(target)
    recorded: list[tuple[float, bool]] = []
    loop.start(lambda us, overrun: recorded.append((us, overrun)))
    try:
        assert _until(lambda: len(target.steps) >= 5)
    finally:
        loop.stop()
    assert not loop.running and target.exited.is_set()
    assert len(target.polls) == 4  # polled until ready, then never again
    assert target.polls[0] == 0.0 and target.polls == sorted(set(target.polls))
    assert loop.counters.started_at_t == target.polls[3]
    assert target.steps[0] == target.polls[3]  # the ready cycle steps at once
    for t in target.polls + target.steps:  # loop times: whole periods since the start
        assert t / PERIOD == pytest.approx(round(t / PERIOD))
    assert len(recorded) == loop.counters.cycles  # only stepped cycles are recorded


def test_a_long_cycle_skips_the_deadlines_it_ran_past_and_counts_them() -> None:
    target = Target(slow_at=2, slow_s=3.5 * PERIOD)
    loop = _loop(target)
    loop.start(lambda us, overrun: None)
    try:
        assert _until(lambda: len(target.steps) >= 6)
    finally:
        loop.stop()
    c = loop.counters
    gaps = [round((b - a) / PERIOD) for a, b in zip(target.steps, target.steps[1:], strict=False)]
    # the slow cycle ran 3.5 periods: the next cycle is at least 4 periods on, never a burst
    assert gaps[2] >= 4
    assert all(g >= 1 for g in gaps)
    assert c.overruns >= 1
    # every deadline skipped between stepped cycles is counted (the last cycle may add more)
    assert c.missed_deadlines >= sum(g - 1 for g in gaps) >= 3


def test_the_watchdog_reports_a_stall_once_and_flags_it_for_the_next_cycle() -> None:
    target = Target(stall_at=1)
    loop = _loop(target, stall_limit_s=0.2)
    loop.start(lambda us, overrun: None)
    try:
        assert _until(lambda: target.stalls == 1, 3.0), "no stall reported"
        time.sleep(2 * loop.stall_limit_s)  # still the same stall: no second report
        assert target.stalls == 1 and loop.counters.loop_stalls == 1
        assert loop.stall_pending  # for the next cycle to latch as a fault
        target.release.set()
        assert _until(lambda: len(target.steps) >= 4), "the loop did not resume"
    finally:
        target.release.set()
        loop.stop()


def test_an_exception_in_the_cycle_reaches_on_failure_and_ends_the_loop() -> None:
    target = Target(raise_at=2)
    loop = _loop(target)
    loop.start(lambda us, overrun: None)
    try:
        assert target.exited.wait(5.0), "on_exit was not called"
        assert loop.wait(5.0)
    finally:
        loop.stop()
    assert isinstance(target.failure, RuntimeError)
    assert len(target.steps) == 3


def test_a_loop_starts_once() -> None:
    target = Target()
    loop = _loop(target)
    loop.start(lambda us, overrun: None)
    try:
        with pytest.raises(RuntimeError, match="already started"):
            loop.start(lambda us, overrun: None)
    finally:
        loop.stop()
