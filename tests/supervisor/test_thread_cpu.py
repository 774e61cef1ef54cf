"""The loop thread's CPU and run-queue time, from the kernel's counters, under real contention:
a CPU-bound process pinned to the thread's core makes it wait; `/v1/health` names that cause
for overruns."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from crguard.supervisor.thread_cpu import ThreadCpu, ThreadCpuWatch

from .conftest import Api, Rig

pytestmark = pytest.mark.skipif(
    not Path(f"/proc/self/task/{threading.get_native_id()}/schedstat").exists()
    or not hasattr(os, "sched_setaffinity"),
    reason="needs Linux per-thread scheduler counters and CPU affinity")


def _cpu() -> int:
    return min(os.sched_getaffinity(0))


@contextlib.contextmanager
def _competitor(cpu: int) -> Iterator[None]:
    """A CPU-bound process pinned to ``cpu``."""
    proc = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        os.sched_setaffinity(proc.pid, {cpu})
        yield
    finally:
        proc.kill()
        proc.wait(5.0)


@contextlib.contextmanager
def _busy_thread(cpu: int, started: Callable[[], object]) -> Iterator[object]:
    """A thread pinned to ``cpu`` that calls ``started()`` in itself, then computes until the
    block ends; yields what ``started`` returned."""
    stop, ready = threading.Event(), threading.Event()
    box: list[object] = []

    def work() -> None:
        os.sched_setaffinity(0, {cpu})  # 0: this thread
        box.append(started())
        ready.set()
        x = 0
        while not stop.is_set():
            for _ in range(2000):
                x += 1

    thread = threading.Thread(target=work, daemon=True)
    thread.start()
    assert ready.wait(5.0)
    try:
        yield box[0]
    finally:
        stop.set()
        thread.join(5.0)


def test_a_thread_sharing_its_core_waits_for_it_and_alone_it_runs() -> None:
    cpu = _cpu()
    with _busy_thread(cpu, lambda: ThreadCpuWatch.of_current_thread(min_interval_s=0.0)) as w:
        assert isinstance(w, ThreadCpuWatch)
        with _competitor(cpu):
            time.sleep(0.3)
            w.sample()  # from here on the competitor runs
            time.sleep(1.0)
            shared = w.sample()
        time.sleep(0.3)
        w.sample()
        time.sleep(1.0)
        alone = w.sample()
    assert shared is not None and alone is not None
    # one core, two CPU-bound tasks: the fair scheduler gives each about half
    assert shared.wait_fraction > 0.25, shared
    assert shared.run_fraction > 0.2, shared
    assert shared.run_fraction + shared.wait_fraction <= 1.05, shared
    assert shared.interval_s == pytest.approx(1.0, abs=0.3)
    assert shared.scheduler == "SCHED_OTHER" and shared.priority == 0
    assert "waited for a CPU" in shared.overrun_cause()
    assert "loop.realtime_priority" in shared.overrun_cause()
    # alone on its core it computes nearly all the time: the cause is its own compute
    assert alone.wait_fraction < shared.wait_fraction / 2, (alone, shared)
    assert alone.run_fraction > 0.6, alone
    assert alone.overrun_cause().startswith("the loop thread computed")


def test_the_causes_read_from_the_figures() -> None:
    idle = ThreadCpu(0.1, 0.0, 1.0, "SCHED_OTHER", 0)
    assert idle.overrun_cause() == ""
    fifo = ThreadCpu(0.3, 0.2, 1.0, "SCHED_FIFO", 40)
    assert "under SCHED_FIFO" in fifo.overrun_cause()
    assert "loop.cpus" in fifo.overrun_cause()
    assert "realtime_priority" not in fifo.overrun_cause()


def test_a_watch_on_a_thread_that_is_gone_reads_none() -> None:
    box: list[ThreadCpuWatch] = []
    t = threading.Thread(target=lambda: box.append(
        ThreadCpuWatch.of_current_thread(min_interval_s=0.0)))
    t.start()
    t.join()
    task = Path(f"/proc/self/task/{box[0].tid}")
    deadline = time.monotonic() + 5.0
    while task.exists() and time.monotonic() < deadline:  # the kernel reaps it after join
        time.sleep(0.01)
    time.sleep(0.06)  # past the shortest interval a sample covers
    assert box[0].sample() is None


def test_a_sample_covers_at_least_the_shortest_interval() -> None:
    w = ThreadCpuWatch.of_current_thread(min_interval_s=0.0)
    assert w.sample() is None  # nothing yet to measure over
    time.sleep(0.06)
    first = w.sample()
    assert first is not None and first.interval_s >= 0.05
    assert w.sample() is first  # at once again: the same figures


def test_health_names_a_shared_core_as_the_cause_of_overruns(rig: Rig, api: Api) -> None:
    cpu = _cpu()
    rig.cycle(1)
    with _busy_thread(cpu, lambda: rig.service.loop_started(0.0)), _competitor(cpu):
        api.client.get("/v1/health")  # the first read starts the interval
        time.sleep(1.0)
        for _ in range(10):
            rig.buffer.stats.record(900.0, overrun=True)
        rig.cycle(1)
        h = api.client.get("/v1/health").json()
    assert h["status"] == "degraded", h
    assert len(h["reasons"]) == 1, h["reasons"]
    assert h["reasons"][0].startswith("10 of the last 12 cycles overran (83 %): the loop "
                                      "thread waited for a CPU"), h["reasons"]
    lt = h["loop_thread"]
    assert lt["scheduler"] == "SCHED_OTHER" and lt["wait_fraction"] > 0.25, lt
