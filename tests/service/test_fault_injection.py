"""Faults injected on the wires of a running service (real UDP sockets, a python-can virtual
bus, the real policy; `WireRobot` holds the robot at rest): what each must leave, within the
time stated in each test. Every one also checks that the loop runs on and that the event log
lost nothing it held before the fault. The rest of the fault-injection suite
(`pytest -m fault_injection`): `test_faults.py` (stream stopped, NaN, an estimator that
raises, overrun streak, stall, slack tendon, missing sensors) and
`tests/reliability/test_process_faults.py` (REST process and recording writer killed, disk
full)."""

from __future__ import annotations

import time
from typing import Any

import can
import pytest

from crguard.drivers.base import DriverCounters
from crguard.drivers.can_udp_io import CanUdpRobotIO
from crguard.drivers.command_types import QuickStop
from crguard.drivers.sim.transport import UdpStringEmitter
from crguard.drivers.udp_io import UdpTarget

from .conftest import Rig, wait

pytestmark = pytest.mark.fault_injection

#: SocketCAN's error frame classes (linux/can/error.h): controller problems, bus-off
CAN_ERR_CRTL = 0x004
CAN_ERR_BUSOFF = 0x040


def _io(rig: Rig) -> CanUdpRobotIO:
    io = rig.service.robot_io
    assert isinstance(io, CanUdpRobotIO)
    return io


def _runs_on(rig: Rig, seconds: float = 0.3) -> None:
    """The loop completes cycles for ``seconds`` more."""
    c0 = rig.service.counters.cycles
    time.sleep(seconds)
    assert rig.service.running
    assert rig.service.counters.cycles >= c0 + int(0.5 * seconds / rig.service.period), (
        "the loop stopped cycling")


def _kept(rig: Rig, before: list[Any]) -> None:
    """Every event logged before the fault is still there, unchanged."""
    now = {e.id: e for e in rig.events()}
    for e in before:
        assert now.get(e.id) == e, f"event {e.id} lost or changed"


def _dropped_and_counted(c: DriverCounters, counted: Any, accepted_at_least: int) -> None:
    """The injected frames or packets are all counted (``counted()`` true within 3 s), every
    one accounted for (``received = accepted + dropped``), and the stream's own taken. The
    loop thread counts while this thread reads (``received`` first, the outcome after it):
    a read that falls inside its poll can see a frame received but not yet judged, so the
    balance is read until a snapshot falls between two polls."""
    assert wait(counted, 3.0), c

    def balanced() -> bool:
        d = c.as_dict()
        return d["received"] == d["accepted"] + d["dropped"]

    assert wait(balanced, 2.0), c
    assert c.accepted >= accepted_at_least, "the stream's own frames or packets were not taken"


def _nothing_stopped(rig: Rig, before: list[Any]) -> None:
    """No STOP, the loop runs on, and the log kept what it held before the fault."""
    assert not rig.events("stop"), [e.message for e in rig.events("stop")]
    _runs_on(rig)
    _kept(rig, before)


def test_can_error_frames_are_counted_and_dropped_and_the_loop_runs_on(rig_factory: Any
                                                                       ) -> None:
    rig = rig_factory().start()
    before = rig.events()
    motors = _io(rig).motors.counters
    malformed0, accepted0 = motors.malformed, motors.accepted
    with can.Bus(interface="virtual", channel=rig.wire.bus.channel) as bus:
        for k in range(200):  # controller warnings, 100 frames a second for 2 s
            bus.send(can.Message(arbitration_id=CAN_ERR_CRTL, is_error_frame=True,
                                 is_extended_id=False, data=bytes([0, 0x04 * (k % 2), 0, 0,
                                                                   0, 0, 0, 0])))
            time.sleep(0.01)
    _dropped_and_counted(motors, lambda: motors.malformed >= malformed0 + 200, accepted0 + 100)
    _nothing_stopped(rig, before)


def test_a_bus_off_motor_bus_stops_on_stale_sensors_within_the_limit(rig_factory: Any
                                                                     ) -> None:
    """The controller reports bus-off and the motor frames cease: both segments STOP with
    SENSOR_STALE by the cycle after the motor sample's age passed ``policy.stale_limit_s``
    (the loop polls ages once a period)."""
    rig = rig_factory().start()
    before = rig.events()
    limit, period = rig.service.config.policy.stale_limit_s, rig.service.period
    with can.Bus(interface="virtual", channel=rig.wire.bus.channel) as bus:
        bus.send(can.Message(arbitration_id=CAN_ERR_BUSOFF, is_error_frame=True,
                             is_extended_id=False, data=bytes(8)))
        rig.wire.motors_on.clear()
        off = time.monotonic()
    assert wait(lambda: len(rig.events("stop")) >= 2, 5.0), "no STOP after bus-off"
    for e in rig.events("stop"):
        assert "SENSOR_STALE" in e.data["faults"], e.data
        age = e.data["sensor_age_s"]["motors"]
        print(f"STOP {e.segment}: motor sample {age * 1e3:.1f} ms old (limit "
              f"{limit * 1e3:.0f} ms, period {period * 1e3:.0f} ms)")
        assert limit < age <= limit + 2 * period + 0.05, age
    assert wait(lambda: bool(rig.wire.commands_of(QuickStop)), 2.0), "no quick stop sent"
    print(f"both STOPs logged {time.monotonic() - off:.3f} s after the bus went off")
    _runs_on(rig)
    _kept(rig, before)


def test_duplicate_late_and_reordered_string_packets_are_dropped_and_counted(
        rig_factory: Any) -> None:
    """A second sender on the distal stream repeats the newest packet, resends one ten
    behind and jumps two ahead (so the robot's own next two arrive out of order): those are
    dropped and counted as late, the stream's fresh packets are taken, and nothing stops."""
    rig = rig_factory().start()
    before = rig.events()
    strings = _io(rig).wires[1].strings
    c = strings.counters
    late0, accepted0 = c.late, c.accepted
    with UdpStringEmitter(UdpTarget(host="127.0.0.1", port=strings.bound_address[1])) as tx:
        for _ in range(100):
            s = strings.latest()
            assert s is not None
            tx.emit(s.seq, s.sensor_time_us, s.counts)  # a duplicate
            tx.emit((s.seq - 10) % 2**32, max(0, s.sensor_time_us - 10_000), s.counts)  # late
            tx.emit((s.seq + 3) % 2**32, s.sensor_time_us + 3_000, s.counts)  # ahead
            time.sleep(0.01)
    _dropped_and_counted(c, lambda: c.late >= late0 + 200, accepted0 + 300)
    _nothing_stopped(rig, before)


def test_a_jump_of_the_robots_clock_changes_no_state(rig_factory: Any) -> None:
    """The string microcontroller's clock jumps an hour ahead, then back: samples are
    ordered by their sequence numbers and aged by the host's monotonic clock, so nothing
    stops; the snapshot's sensor time follows the robot's clock."""
    rig = rig_factory().start()
    before = rig.events()
    snapshot = rig.service.handle.snapshot
    rig.wire.clock_offset_us = 3_600_000_000
    assert wait(lambda: (s := snapshot()) is not None and s.sensor_time > 3600.0, 2.0)
    _runs_on(rig)
    rig.wire.clock_offset_us = 0
    assert wait(lambda: (s := snapshot()) is not None and s.sensor_time < 3600.0, 2.0)
    _nothing_stopped(rig, before)


@pytest.mark.parametrize("counts", [
    pytest.param((2_000_000_000, -2_000_000_000, 2_000_000_000, -2_000_000_000),
                 id="kilometres"),
    pytest.param((40_000, -40_000, 40_000, -40_000), id="centimetres-too-far"),
])
def test_absurd_string_readings_stop_that_segment_as_implausible(rig_factory: Any,
                                                                 counts: tuple[int, ...]
                                                                 ) -> None:
    """Finite but impossible encoder counts on the distal stream (±2·10⁹: kilometres of
    string; ±40,000: a shape that would strain the backbone past its limit): the distal
    segment STOPs with SENSOR_IMPLAUSIBLE on the cycle that reads them (within 0.5 s here:
    the rig's 25 Hz loop and the event writer), the quick stop goes out, the loop runs on."""
    rig = rig_factory().start()
    before = rig.events()
    seg = rig.service.robot.segments["distal"]
    mpc = seg.config.string_encoders[0].metres_per_count
    rig.wire.string_counts[1] = list(counts)
    t0 = time.monotonic()
    assert wait(lambda: bool(rig.events("stop", "distal")), 0.5), (
        f"no STOP from string readings of ±{counts[0] * mpc:.3g} m")
    e = rig.events("stop", "distal")[0]
    print(f"STOP distal {time.monotonic() - t0:.3f} s after string readings of "
          f"±{counts[0] * mpc:.3g} m: {e.message} (faults {e.data.get('faults')})")
    assert "SENSOR_IMPLAUSIBLE" in e.data["faults"], e.data
    assert wait(lambda: bool(rig.wire.commands_of(QuickStop)), 2.0), "no quick stop sent"
    _runs_on(rig)
    _kept(rig, before)
