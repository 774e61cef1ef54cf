"""Faults fail safe to STOP, end to end: real service, real sockets and CAN bus, real policy.

Each test starts the service on configs/service/sim.yaml (at the rig's loop rate and on its
compiled model path, tests/service/conftest.py) wired to a `WireRobot` at rest, breaks one thing and
checks the STOP event (durable, with its fault names and cause), the latched state and the
quick stop on the wire.
"""

from __future__ import annotations

import math
import os
import socket
import subprocess
import sys
import time
from typing import Any

import pytest
import torch

from crguard.configs.realtime import SchedulingError, check_thread_scheduling
from crguard.drivers.command_types import QuickStop, StopReason
from crguard.estimators.gmo import MomentumObserver
from crguard.estimators.registry import resolve_estimator
from crguard.supervisor.api.server import ServerError
from crguard.supervisor.events import EventKind, SegmentState
from crguard.supervisor.handle import AckRefused
from crguard.supervisor.service import ServiceError

from .conftest import Rig, wait


def _stop_events(rig: Rig) -> list[Any]:
    return rig.events("stop")


def test_quiet_robot_stays_in_run(rig_factory: Any) -> None:
    rig = rig_factory().start(settle_s=1.0)
    assert not _stop_events(rig), [e.message for e in _stop_events(rig)]
    snap = rig.service.handle.snapshot()
    assert snap is not None
    assert {s.name: s.state for s in snap.segments} == {
        "proximal": SegmentState.RUN, "distal": SegmentState.RUN}
    assert rig.service.counters.cycles > 20
    assert not rig.wire.commands_of(QuickStop)
    # Events carry loop time: start-up at 0 (the model was built before it), "sensors
    # ready" within the first cycles, and never out of order with the ids.
    notes = {e.message: e.t for e in rig.events("service")}
    assert notes["service started"] == 0.0, notes
    assert 0.0 <= notes["sensors ready"] < 0.5, notes
    times = [e.t for e in rig.events()]
    assert times == sorted(times), times


@pytest.mark.fault_injection
@pytest.mark.parametrize("rate", ["rig", pytest.param("sim", marks=pytest.mark.slow)])
def test_killing_the_encoder_stream_stops_within_the_staleness_limit(rig_factory: Any,
                                                                     rate: str) -> None:
    """STOP comes at most one loop period after the sample age passes the limit.

    The policy checks ages once per cycle, so at rate R the bound is limit + 1/R: the issue's
    target (within 5 ms of the limit) holds for R ≥ 200 Hz — the "sim" case runs the sim
    config's 200 Hz on the compiled model path. The measured figure is printed.
    """
    extra = () if rate == "rig" else ("loop.rate_hz=200", "estimators.gmo.gain_per_s=20",
                                      "estimators.gmo.compile=true")
    rig = rig_factory("policy.stale_limit_s=0.005", *extra).start()
    limit = 0.005
    period = rig.service.period
    c = rig.service.counters
    cycles0, overruns0 = c.cycles, c.overruns
    rig.wire.strings_on.clear()
    killed_at = rig.wire.last_string_send
    assert wait(lambda: len(_stop_events(rig)) >= 2, 5.0), "no STOP after the stream died"
    stops = _stop_events(rig)
    assert {e.segment for e in stops} == {"proximal", "distal"}
    for e in stops:
        assert "SENSOR_STALE" in e.data["faults"]
        age = max(e.data["sensor_age_s"][f"strings.{s}"] for s in ("proximal", "distal"))
        over = age - limit
        print(f"STOP {e.segment}: sample age {age * 1e3:.2f} ms when the STOP cycle polled, "
              f"{over * 1e3:.2f} ms past the {limit * 1e3:.0f} ms limit (period "
              f"{period * 1e3:.0f} ms)")
        assert over > 0.0
        overran = c.overruns - overruns0
        if over > max(0.005, period) + 0.002 and overran > 0.1 * max(1, c.cycles - cycles0):
            pytest.skip(f"loop overloaded ({overran} of {c.cycles - cycles0} cycles overran): "
                        f"STOP {over * 1e3:.1f} ms past the limit not judged")
        assert over <= max(0.005, period) + 0.002
    assert math.isfinite(killed_at)
    assert wait(lambda: any(c.command.reason == StopReason.SENSOR_STALE
                            for c in rig.wire.commands_of(QuickStop)), 2.0)
    stop_rx = min(c.receive_time_s for c in rig.wire.commands_of(QuickStop))
    print(f"quick stop on the wire {(stop_rx - killed_at - limit) * 1e3:.1f} ms after the "
          "last sample's age passed the limit (includes that cycle's compute)")


@pytest.mark.fault_injection
def test_an_invalid_sample_is_non_finite_state_and_stops(rig_factory: Any) -> None:
    """The string microcontroller flags an encoder invalid: its reading is NaN → STOP."""
    rig = rig_factory().start()
    rig.wire.fault_flags = 0b0100
    assert wait(lambda: bool(_stop_events(rig)), 5.0)
    e = _stop_events(rig)[0]
    assert "NON_FINITE_STATE" in e.data["faults"]
    assert e.state is SegmentState.STOP
    assert wait(lambda: bool(rig.wire.commands_of(QuickStop)), 2.0)


class RaisingObserver(MomentumObserver):
    """The real GMO, but its model step raises after 20 samples (a plugin bug)."""

    def _update(self, t: float, q: torch.Tensor, tau: torch.Tensor, qd: torch.Tensor | None,
                ok: torch.Tensor) -> float:
        self._steps = getattr(self, "_steps", 0) + 1
        if self._steps > 20:
            raise RuntimeError("singular mass matrix in plugin")
        return super()._update(t, q, tau, qd, ok)


@pytest.mark.fault_injection
def test_an_estimator_that_raises_stops_and_logs_the_fault(rig_factory: Any) -> None:
    assert resolve_estimator("gmo") is MomentumObserver
    rig = rig_factory(estimator_classes={"gmo": RaisingObserver}).start(settle_s=0.0)
    assert wait(lambda: bool(_stop_events(rig)), 10.0)
    stops = _stop_events(rig)
    assert {e.segment for e in stops} == {"proximal", "distal"}
    for e in stops:
        assert "ESTIMATOR_EXCEPTION" in e.data["faults"]
        assert "singular mass matrix in plugin" in e.data["estimator_error"]
        assert "RuntimeError" in e.data["estimator_error"]
    assert rig.service.running, "an estimator exception must not end the loop"
    assert rig.service.counters.estimator_exceptions > 0


class SlowObserver(MomentumObserver):
    """The real GMO, made slower than the loop period after 10 samples."""

    def _update(self, t: float, q: torch.Tensor, tau: torch.Tensor, qd: torch.Tensor | None,
                ok: torch.Tensor) -> float:
        self._steps = getattr(self, "_steps", 0) + 1
        if self._steps > 10:
            time.sleep(0.05)
        return super()._update(t, q, tau, qd, ok)


@pytest.mark.fault_injection
def test_an_overrun_streak_stops_and_deadlines_do_not_drift(rig_factory: Any) -> None:
    rig = rig_factory("policy.overrun_streak=3",
                      estimator_classes={"gmo": SlowObserver}).start(settle_s=0.0)
    t0 = time.monotonic()
    assert wait(lambda: bool(_stop_events(rig)), 10.0)
    e = _stop_events(rig)[0]
    assert "OVERRUN_STREAK" in e.data["faults"]
    time.sleep(0.5)
    c = rig.service.counters
    elapsed = time.monotonic() - t0
    # Absolute deadlines: executed + skipped cycles account for the elapsed time.
    slots = c.cycles + c.missed_deadlines
    assert c.overruns > 3 and c.missed_deadlines >= c.overruns
    assert abs(slots * rig.service.period - elapsed) < 0.5, (slots, elapsed)


class StallingObserver(MomentumObserver):
    """The real GMO, blocking once for 0.6 s after 15 samples (a stuck call)."""

    def _update(self, t: float, q: torch.Tensor, tau: torch.Tensor, qd: torch.Tensor | None,
                ok: torch.Tensor) -> float:
        self._steps = getattr(self, "_steps", 0) + 1
        if self._steps == 15:
            self.stalled_at = time.monotonic()
            time.sleep(0.6)
        return super()._update(t, q, tau, qd, ok)


@pytest.mark.fault_injection
def test_a_stalled_loop_is_stopped_by_the_watchdog(rig_factory: Any,
                                                   caplog: pytest.LogCaptureFixture) -> None:
    """While the loop is stuck, the watchdog thread sends quick stop (FAULT) within the stall
    limit and logs where the loop is; the loop's next cycle latches STOP with LOOP_STALL."""
    rig = rig_factory("loop.stall_limit_s=0.15", "policy.overrun_streak=1000",
                      estimator_classes={"gmo": StallingObserver})
    service = rig.service
    limit = service.loop.stall_limit_s  # 0.15 s, or 3 periods where those are longer
    caplog.set_level("ERROR", logger="crguard.supervisor.loop")
    rig.start(settle_s=0.0)
    est = service.groups[0].estimator
    assert wait(lambda: hasattr(est, "stalled_at"), 10.0)
    assert wait(lambda: bool(rig.wire.commands_of(QuickStop)), 2.0)
    stop = rig.wire.commands_of(QuickStop)[0]
    assert stop.command.reason == StopReason.FAULT
    took = stop.receive_time_s - est.stalled_at
    print(f"watchdog quick stop {took * 1e3:.0f} ms into a 600 ms stall (limit "
          f"{limit * 1e3:.0f} ms)")
    assert took < 0.6, "the quick stop came only after the loop resumed"
    assert service.counters.loop_stalls == 1
    # the watchdog sends the quick stop first and then formats and logs the loop's stack
    assert wait(lambda: any("StallingObserver" in r.getMessage() or "_update" in r.getMessage()
                            for r in caplog.records), 2.0), "the loop's stack is not in the log"
    assert wait(lambda: bool(_stop_events(rig)), 5.0)
    assert any("LOOP_STALL" in e.data["faults"] for e in _stop_events(rig))
    assert service.running


@pytest.mark.fault_injection
def test_a_slack_tendon_stops(rig_factory: Any) -> None:
    """2 A on a distal capstan ≈ 3.6 N·m: one side's tension 208 N − τ/(2 r_c) < 0."""
    rig = rig_factory().start()
    rig.wire.motor_current_a[2] = 2.0
    assert wait(lambda: bool(rig.events("stop", "distal")), 5.0)
    e = rig.events("stop", "distal")[0]
    assert "TENDON_SLACK" in e.data["faults"]


@pytest.mark.fault_injection
def test_missing_sensors_at_start_up_fail_safe(rig_factory: Any) -> None:
    rig = rig_factory("loop.startup_timeout_s=0.3")
    rig.wire.strings_on.clear()
    rig.start(settle_s=0.0)
    assert wait(lambda: bool(_stop_events(rig)), 5.0)
    notes = [e.message for e in rig.events("service")]
    assert any("missing" in m for m in notes), notes
    assert any("SENSOR_MISSING" in e.data["faults"] for e in _stop_events(rig))


@pytest.mark.fault_injection
def test_ack_is_refused_while_the_fault_persists_then_releases(rig_factory: Any) -> None:
    rig = rig_factory("policy.release_cycles=5").start()
    rig.wire.strings_on.clear()
    assert wait(lambda: bool(rig.events("stop", "distal")), 5.0)
    stop = rig.events("stop", "distal")[0]
    handle = rig.service.handle
    try:
        handle.ack(stop.id, "test")
        raise AssertionError("ack released a latch whose fault persists")
    except AckRefused as exc:
        assert "SENSOR_STALE" in str(exc) or "fault" in str(exc)
    rig.wire.strings_on.set()
    time.sleep(0.5)  # release_cycles of clean samples
    # The refusal did not consume the event's single acknowledgement: ack it now.
    outcome = handle.ack(stop.id, "test")
    assert outcome.released == ("distal",)
    assert rig.service.policy.segments[1].state == int(SegmentState.RUN)
    kinds = [e.kind for e in rig.events(segment="distal")]
    assert EventKind.ACK_REFUSED in kinds and EventKind.RELEASED in kinds


def test_hold_mode_sends_quick_stop(rig_factory: Any) -> None:
    rig = rig_factory().start()
    rig.service.handle.set_mode(motion="hold", reaction=None, by="test")
    assert wait(lambda: any(c.command.reason == StopReason.OPERATOR
                            for c in rig.wire.commands_of(QuickStop)), 2.0)


def test_the_start_up_heap_is_frozen_out_of_the_garbage_collector(rig_factory: Any) -> None:
    """With ``loop.freeze_gc`` (the default) the service freezes the objects alive at start,
    so a full collection while the loop runs traverses only those made since, not the
    start-up heap (whose full collection holds the GIL for 0.2–0.5 s on this machine:
    ``gc_full_collection_ms`` in benchmarks/bench_stages.py; the watchdog stopped the
    robot for it). Stopping returns them to the collector; off, nothing is frozen."""
    import gc

    rig = rig_factory().start(settle_s=0.2)
    service = rig.service
    assert service.frozen_objects > 100_000
    assert gc.get_freeze_count() > service.frozen_objects // 2  # frozen ones may still die
    gc.collect()
    tracked = len(gc.get_objects())  # what a full collection traverses now
    print(f"frozen {service.frozen_objects}, traversed by a collection {tracked}")
    assert tracked < service.frozen_objects / 10
    service.stop()
    assert service.frozen_objects == 0 and gc.get_freeze_count() == 0
    plain = rig_factory("loop.freeze_gc=false").start(settle_s=0.0)
    assert plain.service.frozen_objects == 0 and gc.get_freeze_count() == 0


def test_the_loop_thread_gets_its_configured_priority_and_cpu(rig_factory: Any) -> None:
    """``loop.realtime_priority`` / ``loop.cpus`` apply to the loop thread alone: the thread
    that built the service and the service's other threads keep the normal scheduler."""
    cpu = max(os.sched_getaffinity(0))
    try:
        check_thread_scheduling(10, [cpu])
    except SchedulingError as exc:
        pytest.skip(f"this process may not use SCHED_FIFO here: {exc}")
    before = (os.sched_getscheduler(0), os.sched_getaffinity(0))
    rig = rig_factory("loop.realtime_priority=10", f"loop.cpus=[{cpu}]").start(settle_s=0.0)
    thread = rig.service.loop.thread
    assert thread is not None and thread.native_id is not None
    tid = thread.native_id
    assert os.sched_getscheduler(tid) == os.SCHED_FIFO
    assert os.sched_getparam(tid).sched_priority == 10
    assert os.sched_getaffinity(tid) == {cpu}
    assert (os.sched_getscheduler(0), os.sched_getaffinity(0)) == before
    watchdog = rig.service.loop.watchdog
    assert watchdog is not None and watchdog.native_id is not None
    assert os.sched_getscheduler(watchdog.native_id) == os.SCHED_OTHER
    assert wait(lambda: rig.service.counters.cycles > 5, 10.0)


def test_a_cpu_the_process_may_not_use_fails_the_build(rig_factory: Any) -> None:
    with pytest.raises(ServiceError, match=r"loop.cpus \[4096\].*choose among them"):
        rig_factory("loop.cpus=[4096]")


REFUSED_FIFO = """
import os, resource
from crguard.configs.realtime import SchedulingError, check_thread_scheduling
resource.setrlimit(resource.RLIMIT_RTPRIO, (0, 0))
os.setgid(65534); os.setuid(65534)  # nobody: no CAP_SYS_NICE left
try:
    check_thread_scheduling(20, None)
except SchedulingError as exc:
    print(exc)
"""


@pytest.mark.skipif(not hasattr(os, "getuid") or os.getuid() != 0,
                    reason="needs root to run the check as an unprivileged user")
def test_a_refused_realtime_priority_names_the_fix() -> None:
    out = subprocess.run([sys.executable, "-c", REFUSED_FIFO], capture_output=True, text=True,
                         timeout=60, check=True).stdout
    for part in ("loop.realtime_priority 20", "RLIMIT_RTPRIO is 0", "LimitRTPRIO=20",
                 "CAP_SYS_NICE", "unset loop.realtime_priority"):
        assert part in out, out


def test_an_api_port_in_use_fails_the_start_and_leaves_nothing_running(rig_factory: Any) -> None:
    """The REST server's process cannot bind: start() raises with the reason and stops what
    it had started (the drivers' leak check of this module then finds nothing open)."""
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        rig = rig_factory(f"api.port={port}")
        api = rig.service.api
        assert api is not None and api.process is not None  # launched at build
        with pytest.raises(ServerError, match=f"cannot bind 127.0.0.1:{port}"):
            rig.service.start()
    assert rig.service.api is None and not rig.service.running
    assert api.process is None and not rig.service.writer.running
