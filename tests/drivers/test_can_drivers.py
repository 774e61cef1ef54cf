"""Motor and skin drivers on the python-can `virtual` bus: conversions, counters, staleness."""

from __future__ import annotations

import math
import uuid
from collections.abc import Iterator

import can
import pytest

from crguard.drivers.can_bus import CanBusConfig
from crguard.drivers.can_motor import CanMotorConfig, CanMotorDriver
from crguard.drivers.can_skin import CanSkinConfig, CanSkinDriver
from crguard.drivers.protocol_can import CanProtocol, MotorStatus
from crguard.drivers.sim.transport import CanSimPort
from crguard.drivers.testing import wait_for


@pytest.fixture
def bus_config() -> CanBusConfig:
    return CanBusConfig(interface="virtual", channel=f"test-{uuid.uuid4().hex}")


@pytest.fixture
def sim(bus_config: CanBusConfig) -> Iterator[CanSimPort]:
    with CanSimPort(bus_config) as port:
        yield port


@pytest.fixture
def raw_bus(bus_config: CanBusConfig) -> Iterator[can.BusABC]:
    bus = bus_config.open_bus()
    yield bus
    bus.shutdown()


def _poll_until(driver: CanMotorDriver | CanSkinDriver, received: int) -> None:
    assert wait_for(lambda: (driver.poll(), driver.counters.received)[1] >= received)


def test_motor_counts_and_current_use_the_reference_drive_train(
    bus_config: CanBusConfig, sim: CanSimPort
) -> None:
    config = CanMotorConfig(bus=bus_config, axes=(0, 1), direction_signs=(1, -1),
                            zero_offset_counts=(0, 4096))
    with CanMotorDriver(config) as driver:
        one_capstan_turn = 4096 * 62 * 2
        sim.emit_motor(0, one_capstan_turn, 1.0)
        sim.emit_motor(1, 4096 + one_capstan_turn // 4, -0.5,
                       MotorStatus.ENABLED | MotorStatus.CURRENT_LIMITED)
        _poll_until(driver, 2)
        sample = driver.latest()
        assert sample is not None
        assert sample.angle_rad == pytest.approx((2 * math.pi, -math.pi / 2))
        nm_per_a = 0.0192 * 0.75 * 62 * 2
        assert sample.torque_nm == pytest.approx((nm_per_a, 0.5 * nm_per_a), abs=1e-9)
        assert sample.current_a == pytest.approx((1.0, -0.5))
        assert sample.status[1] == MotorStatus.ENABLED | MotorStatus.CURRENT_LIMITED
        assert config.nm_per_a == pytest.approx(1.7856)
        axis1 = sample.axes[1]
        assert axis1 is not None and axis1.counts == 4096 + one_capstan_turn // 4
        assert sample.sensor_time_us > 0


def test_a_samples_current_is_the_mean_of_the_frames_since_the_last_sample(
    bus_config: CanBusConfig, sim: CanSimPort
) -> None:
    """A stream faster than the loop: the sample's current is the mean over the frames since
    the previous sample (what the observer integrates over the period), not the newest
    frame's; an axis without news keeps its current; ``latest`` gives the newest frame."""
    nm_per_a = CanMotorConfig().nm_per_a
    for reading, first, second in (("period_mean", 0.4, -1.0), ("latest", 0.6, -1.0)):
        config = CanMotorConfig(bus=bus_config, axes=(0, 1), current_reading=reading)
        with CanMotorDriver(config) as driver:
            for current in (0.2, 0.4, 0.6):  # three frames of one loop period on axis 0
                sim.emit_motor(0, 10, current)
            sim.emit_motor(1, 10, 0.5)
            _poll_until(driver, 4)
            sample = driver.latest()
            assert sample is not None
            assert sample.current_a == pytest.approx((first, 0.5), abs=2e-3), reading
            assert sample.torque_nm[0] == pytest.approx(first * nm_per_a, abs=5e-3)
            sim.emit_motor(0, 11, -1.0)  # the next period: news on axis 0 only
            _poll_until(driver, 5)
            sample = driver.latest()
            assert sample is not None
            assert sample.current_a == pytest.approx((second, 0.5), abs=2e-3), reading


def test_motor_axis_not_heard_from_is_nan_and_stale(bus_config: CanBusConfig,
                                                    sim: CanSimPort) -> None:
    with CanMotorDriver(CanMotorConfig(bus=bus_config, axes=(0, 1, 2))) as driver:
        sim.emit_motor(0, 1, 0.0)
        sim.emit_motor(2, 1, 0.0)
        _poll_until(driver, 2)
        sample = driver.latest()
        assert sample is not None and math.isnan(sample.angle_rad[1]) and sample.axes[1] is None
        assert driver.is_stale(limit_s=10.0)
        assert driver.channel_age_s(0) < 10.0
        sim.emit_motor(1, 1, 0.0)
        _poll_until(driver, 3)
        assert not driver.is_stale(limit_s=10.0)


def test_motor_gaps_and_duplicates_per_axis(bus_config: CanBusConfig, sim: CanSimPort,
                                            raw_bus: can.BusABC) -> None:
    with CanMotorDriver(CanMotorConfig(bus=bus_config, axes=(0, 1))) as driver:
        sim.emit_motor(0, 0, 0.0)
        sim.skip_motor(0)
        sim.skip_motor(0)
        sim.emit_motor(0, 0, 0.0)  # two lost
        sim.emit_motor(1, 0, 0.0)
        frame_id, data = CanProtocol().encode_motor_state(1, 0, 0.0, counter=0)
        raw_bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
        _poll_until(driver, 4)
        c = driver.counters
        assert (c.accepted, c.sequence_gaps, c.late) == (3, 2, 1)


def test_counters_wrap_at_256_without_gaps(bus_config: CanBusConfig, sim: CanSimPort) -> None:
    with CanMotorDriver(CanMotorConfig(bus=bus_config, axes=(0,))) as driver:
        for i in range(300):
            sim.emit_motor(0, i, 0.0)
        _poll_until(driver, 300)
        assert driver.counters.sequence_gaps == 0 and driver.counters.accepted == 300
        assert driver.latest().axes[0].counts == 299


def test_bad_frames_are_counted_and_dropped(bus_config: CanBusConfig,
                                            raw_bus: can.BusABC) -> None:
    bad = [
        can.Message(arbitration_id=0x100, data=bytes(7), is_extended_id=False),  # wrong DLC
        can.Message(arbitration_id=0x100, data=bytes(6), is_extended_id=False),
        can.Message(arbitration_id=0x7F0, data=bytes(8), is_extended_id=False),  # unknown id
        can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=True),  # extended
        can.Message(arbitration_id=0x100, is_remote_frame=True, dlc=8, is_extended_id=False),
        can.Message(arbitration_id=0x0, is_error_frame=True, is_extended_id=False),
    ]
    with CanMotorDriver(CanMotorConfig(bus=bus_config, axes=(0,))) as driver:
        for msg in bad:
            raw_bus.send(msg)
        _poll_until(driver, len(bad))
        assert driver.malformed_by_reason() == {
            "wrong_dlc": 2, "unknown_id": 2, "not_data_frame": 2}
        assert driver.latest() is None
        assert driver.counters.dropped == len(bad)


def test_frames_of_other_drivers_are_skipped_uncounted(bus_config: CanBusConfig,
                                                       sim: CanSimPort) -> None:
    with CanMotorDriver(CanMotorConfig(bus=bus_config, axes=(0,))) as motor, \
            CanSkinDriver(CanSkinConfig(bus=bus_config, disks=(0,))) as skin:
        sim.emit_skin(0, True, 0.01, 2.5)
        sim.emit_motor(3, 0, 0.0)  # axis not configured here
        sim.emit_motor(0, 0, 0.0)
        _poll_until(motor, 1)
        _poll_until(skin, 1)
        assert motor.counters.received == 1 and motor.counters.malformed == 0
        assert skin.counters.received == 1


def test_skin_contact_proximity_force(bus_config: CanBusConfig, sim: CanSimPort) -> None:
    with CanSkinDriver(CanSkinConfig(bus=bus_config, disks=(3, 5))) as driver:
        sim.emit_skin(3, True, 0.0123, 4.56)
        sim.emit_skin(5, False, math.inf, 0.0, sensor_fault=True)
        _poll_until(driver, 2)
        sample = driver.latest()
        assert sample is not None
        assert sample.contact == (True, False)
        assert sample.proximity_m[0] == pytest.approx(0.0123, abs=1e-5)
        assert math.isinf(sample.proximity_m[1])
        assert sample.force_n == pytest.approx((4.56, 0.0), abs=0.005)
        disk5 = sample.disks[1]
        assert disk5 is not None and disk5.sensor_fault and disk5.disk == 5
        assert not driver.is_stale(limit_s=5.0)


def test_config_validation_names_the_problem(bus_config: CanBusConfig) -> None:
    with pytest.raises(ValueError, match="distinct"):
        CanMotorConfig(bus=bus_config, axes=(0, 0))
    with pytest.raises(ValueError, match="direction_signs"):
        CanMotorConfig(bus=bus_config, axes=(0, 1), direction_signs=(1,))
    with pytest.raises(ValueError):
        CanMotorConfig(bus=bus_config, efficiency=1.5)
    with pytest.raises(ValueError, match="distinct"):
        CanSkinConfig(bus=bus_config, disks=(16,))


def test_unknown_interface_is_a_driver_error() -> None:
    from crguard.drivers.base import DriverError

    driver = CanMotorDriver(CanMotorConfig(bus=CanBusConfig(interface="no_such_interface")))
    with pytest.raises(DriverError, match="no_such_interface"):
        driver.open()
    assert not driver.is_open


def test_backwards_counter_after_silence_is_a_restart_not_late(bus_config: CanBusConfig,
                                                               raw_bus: can.BusABC) -> None:
    clock = [0.0]
    protocol = CanProtocol()

    def send(counter: int) -> None:
        frame_id, data = protocol.encode_motor_state(0, counter, 0.0, counter=counter)
        raw_bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))

    config = CanMotorConfig(bus=bus_config, axes=(0,), resync_after_s=0.05)
    with CanMotorDriver(config, clock=lambda: clock[0]) as driver:
        send(10)
        _poll_until(driver, 1)
        clock[0] = 0.001
        send(250)  # 16 back: inside the reorder window, and the sender was not silent
        _poll_until(driver, 2)
        assert driver.counters.late == 1
        clock[0] = 0.5
        send(251)  # after 0.5 s of silence: the sender restarted (or lost 240 frames)
        _poll_until(driver, 3)
        assert (driver.counters.late, driver.counters.resyncs) == (1, 1)
        assert driver.latest().axes[0].counter == 251


def test_a_shared_bus_gives_each_driver_what_its_own_bus_would(bus_config: CanBusConfig,
                                                                sim: CanSimPort,
                                                                raw_bus: can.BusABC) -> None:
    """Motor and skin drivers (and a command output) on one CanBusHub: one python-can bus
    receives each frame once; each driver ends with the samples and counters of a driver on
    its own bus beside them; the output sends on the shared bus and reads nothing."""
    from crguard.drivers.can_hub import CanBusHub
    from crguard.drivers.command_types import Heartbeat, SupervisorState
    from crguard.drivers.commands import CanCommandConfig, CanCommandOutput

    # the newest frame's current: a period's mean depends on when each driver polled
    motor_cfg = CanMotorConfig(bus=bus_config, axes=(0, 1), current_reading="latest")
    skin_cfg = CanSkinConfig(bus=bus_config, disks=(0, 1, 2))
    with CanBusHub(bus_config) as hub, \
            CanMotorDriver(motor_cfg, hub=hub) as m_shared, \
            CanSkinDriver(skin_cfg, hub=hub) as s_shared, \
            CanCommandOutput(CanCommandConfig(bus=bus_config), hub=hub) as out, \
            CanMotorDriver(motor_cfg) as m_own, CanSkinDriver(skin_cfg) as s_own:
        for k in range(50):
            sim.emit_motor(k % 2, 1000 + k, 0.1 * k)
            sim.emit_skin(k % 3, k % 2 == 0, 0.01, float(k))
        raw_bus.send(can.Message(arbitration_id=0x7F0, data=bytes(8), is_extended_id=False))
        raw_bus.send(can.Message(arbitration_id=0x100, data=bytes(7), is_extended_id=False))
        for d in (m_own, s_own, m_shared, s_shared):
            assert wait_for(lambda d=d: (d.poll(), d.counters.received)[1] >= 52 - 25)
        for _ in range(5):  # let every frame arrive everywhere
            for d in (m_own, s_own, m_shared, s_shared):
                d.poll()
        assert m_shared.counters.as_dict() == m_own.counters.as_dict()
        assert s_shared.counters.as_dict() == s_own.counters.as_dict()
        assert m_shared.malformed_by_reason() == m_own.malformed_by_reason() == {
            "wrong_dlc": 1, "unknown_id": 1}
        values = [[(a.counter, a.bus_time_us, a.counts, a.torque_nm) for a in d.latest().axes]
                  for d in (m_shared, m_own)]  # (receive times differ: each its own poll)
        assert values[0] == values[1]
        assert s_shared.latest().force_n == s_own.latest().force_n
        assert hub.received == 102  # 50 motor + 50 skin + 2 bad frames, each read once
        assert out.poll() == 0 and out.send(Heartbeat(SupervisorState.MONITORING))
        assert m_own.poll() == 0  # the heartbeat is not a motor frame
    with pytest.raises(Exception, match="shared bus is virtual"):
        CanMotorDriver(CanMotorConfig(bus=CanBusConfig(interface="virtual", channel="other")),
                       hub=CanBusHub(bus_config))


def test_a_shared_bus_counts_frames_lost_to_a_full_queue(bus_config: CanBusConfig,
                                                         sim: CanSimPort) -> None:
    from crguard.drivers.can_hub import CanBusHub

    with CanBusHub(bus_config, queue_size=8) as hub, \
            CanMotorDriver(CanMotorConfig(bus=bus_config, axes=(0,)), hub=hub) as slow, \
            CanMotorDriver(CanMotorConfig(bus=bus_config, axes=(0,),
                                          max_packets_per_poll=64), hub=hub) as fast:
        for k in range(20):
            sim.emit_motor(0, k, 0.0)
        assert wait_for(lambda: (fast.poll(), fast.counters.accepted)[1] >= 8)
        slow.poll()
        assert slow.counters.io_errors >= 12 - 8  # frames that fell off its 8-frame queue


def test_receive_filter_lists_the_dbc_identifiers_and_refuses_two_filters(
        bus_config: CanBusConfig) -> None:
    assert bus_config.receive_filters() is None
    filtered = bus_config.model_copy(update={"receive_filter": "crguard"})
    filters = filtered.receive_filters()
    assert filters is not None
    ids = sorted(CanProtocol().frame_ids)
    assert [f["can_id"] for f in filters] == ids and len(ids) > 4
    assert all(f["can_mask"] == 0x7FF and f["extended"] is False for f in filters)
    with pytest.raises(ValueError, match="can_filters"):
        CanBusConfig(interface="virtual", receive_filter="crguard",
                     bus_kwargs={"can_filters": [{"can_id": 1, "can_mask": 0x7FF}]})


def test_python_can_software_filter_stops_a_zero_timeout_recv() -> None:
    """Why a software-filtering interface keeps no filter: python-can's ``recv(0.0)`` returns
    None at the first frame its filter rejects, with wanted frames still queued behind it."""
    channel = f"test-{uuid.uuid4().hex}"
    rx = can.Bus(interface="virtual", channel=channel,
                 can_filters=[{"can_id": 0x100, "can_mask": 0x7FF, "extended": False}])
    tx = can.Bus(interface="virtual", channel=channel)
    try:
        tx.send(can.Message(arbitration_id=0x7F0, data=bytes(8), is_extended_id=False))
        tx.send(can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=False))
        assert rx.recv(0.0) is None  # the 0x100 frame waits behind the rejected one
        assert rx.recv(0.0) is not None
    finally:
        rx.shutdown()
        tx.shutdown()


def test_receive_filter_on_a_software_interface_loses_no_frame(bus_config: CanBusConfig,
                                                               raw_bus: can.BusABC) -> None:
    """`receive_filter: crguard` on `virtual` (no kernel filter): the bus keeps no python-can
    filter, so one poll drains a foreign frame and the motor frames behind it; the foreign
    identifier is counted by the driver's own check."""
    from crguard.drivers.can_bus import kernel_filtered

    filtered = bus_config.model_copy(update={"receive_filter": "crguard"})
    bus = filtered.open_bus()
    try:
        assert not kernel_filtered(bus) and bus.filters is None
    finally:
        bus.shutdown()
    protocol = CanProtocol()
    with CanMotorDriver(CanMotorConfig(bus=filtered, axes=(0, 1))) as driver:
        raw_bus.send(can.Message(arbitration_id=0x7F0, data=bytes(8), is_extended_id=False))
        for axis in (0, 1):
            frame_id, data = protocol.encode_motor_state(axis, 10, 0.0, counter=0)
            raw_bus.send(can.Message(arbitration_id=frame_id, data=data, is_extended_id=False))
        queue = driver._bus.queue  # type: ignore[union-attr]  # the virtual bus's receive queue
        assert wait_for(lambda: queue.qsize() == 3)
        driver.poll()  # one poll: all three
        assert driver.counters.accepted == 2
        assert driver.malformed_by_reason() == {"unknown_id": 1}
