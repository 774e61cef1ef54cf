"""Command outputs to the simulated robot's receivers, over loopback UDP and a virtual CAN bus."""

from __future__ import annotations

import socket
import time
import uuid

import can
import pytest

from crguard.drivers.can_bus import CanBusConfig
from crguard.drivers.command_types import (
    ComplianceMode,
    Heartbeat,
    QuickStop,
    ReceivedCommand,
    StopReason,
    SupervisorState,
)
from crguard.drivers.commands import (
    CanCommandConfig,
    CanCommandOutput,
    UdpCommandConfig,
    UdpCommandOutput,
)
from crguard.drivers.protocol_can import CanProtocol
from crguard.drivers.protocol_udp import encode_command_packet
from crguard.drivers.sim.transport import SimTransport, SimTransportConfig
from crguard.drivers.testing import wait_for
from crguard.drivers.udp_io import UdpTarget

COMPLIANCE = ComplianceMode(True, 0.5, 40.0, 0.0, (0.0, 0.6, 0.8), segment=2, disk=4)


def _collect(port: SimTransport, n: int) -> list[ReceivedCommand]:
    got: list[ReceivedCommand] = []

    def enough() -> bool:
        got.extend(port.poll_commands())
        return len(got) >= n

    assert wait_for(enough)
    return got


def test_udp_commands_reach_the_robot_in_order() -> None:
    with SimTransport(SimTransportConfig(command_bind_port=0)) as robot:
        host, port = robot.udp_commands.bound_address
        config = UdpCommandConfig(target=UdpTarget(host=host, port=port))
        with UdpCommandOutput(config) as out:
            assert out.send_heartbeat(SupervisorState.MONITORING)
            assert out.send_compliance(COMPLIANCE)
            assert out.send_quick_stop(StopReason.CONTACT_DETECTED)
            got = _collect(robot, 3)
            assert out.counters.sent == 3
        assert [r.command for r in got] == [
            Heartbeat(SupervisorState.MONITORING),
            ComplianceMode(True, 0.5, 40.0, 0.0, got[1].command.direction,
                           segment=2, disk=4),
            QuickStop(StopReason.CONTACT_DETECTED),
        ]
        assert got[1].command.direction == pytest.approx((0.0, 0.6, 0.8))
        assert [r.seq for r in got] == [0, 1, 2] and {r.transport for r in got} == {"udp"}
        assert robot.command_age_s() < 5.0


def test_udp_command_receiver_drops_bad_and_replayed_packets() -> None:
    with SimTransport(SimTransportConfig(command_bind_port=0)) as robot:
        address = robot.udp_commands.bound_address
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            good = encode_command_packet(5, 0, QuickStop(9))
            for data in (good, good, good[:-1], b"junk", encode_command_packet(4, 0, QuickStop())):
                sock.sendto(data, address)
            counters = robot.udp_commands.counters
            assert wait_for(lambda: (robot.poll_commands(), counters.received)[1] >= 5)
        finally:
            sock.close()
        assert (counters.accepted, counters.late, counters.malformed) == (1, 2, 2)


def test_udp_send_without_listener_reports_false_not_raise() -> None:
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()  # nobody listens there now: the kernel answers with ICMP port unreachable
    with UdpCommandOutput(UdpCommandConfig(target=UdpTarget(port=port))) as out:
        results = [out.send_heartbeat(1) for _ in range(4)]
        assert False in results
        assert out.counters.send_errors >= 1
        assert out.counters.sent + out.counters.send_errors == 4


def test_can_commands_reach_the_robot_and_pair_compliance() -> None:
    bus = CanBusConfig(channel=f"cmd-{uuid.uuid4().hex}")
    with SimTransport(SimTransportConfig(can=bus)) as robot, \
            CanCommandOutput(CanCommandConfig(bus=bus)) as out:
        assert out.send_heartbeat(SupervisorState.COMPLIANT)
        assert out.send_compliance(COMPLIANCE)
        assert out.send_compliance(ComplianceMode(False))
        assert out.send_quick_stop(200)  # unknown reason codes still stop
        robot.emit_motor(0, 1, 0.0)  # robot state on the same bus is not a command
        got = _collect(robot, 4)
        commands = [r.command for r in got]
        assert commands[0] == Heartbeat(SupervisorState.COMPLIANT)
        assert isinstance(commands[1], ComplianceMode) and commands[1].enable
        assert commands[1].direction == pytest.approx((0.0, 0.6, 0.8), abs=1e-4)
        assert commands[1].damping_ns_per_m == pytest.approx(40.0)
        assert (commands[1].segment, commands[1].disk) == (2, 4)
        assert commands[2] == ComplianceMode(False)
        assert commands[3] == QuickStop(200)
        assert [r.seq for r in got] == [0, 1, 2, 3]
        assert robot.can.counters.sequence_gaps == 0
        assert out.poll() >= 0


def test_a_robot_that_reads_no_can_commands_leaves_the_bus_undrained() -> None:
    """`can_commands: false` (a supervisor that sends its commands by UDP only): the robot
    still sends on the bus but receives nothing from it, so a CAN quick stop is not seen."""
    bus = CanBusConfig(channel=f"cmd-{uuid.uuid4().hex}")
    with SimTransport(SimTransportConfig(can=bus, can_commands=False)) as robot, \
            CanCommandOutput(CanCommandConfig(bus=bus)) as out:
        assert out.send_quick_stop(StopReason.CONTACT_DETECTED)
        assert robot.emit_motor(0, 1, 0.0)
        time.sleep(0.05)
        assert robot.poll_commands() == ()
        assert robot.can.counters.received == 0


def test_can_compliance_mode_without_wrench_is_incomplete() -> None:
    bus = CanBusConfig(channel=f"cmd-{uuid.uuid4().hex}")
    with SimTransport(SimTransportConfig(can=bus)) as robot:
        raw = bus.open_bus()
        try:
            _, mode = CanProtocol().encode_command(COMPLIANCE, 7)
            raw.send(can.Message(arbitration_id=mode[0], data=mode[1], is_extended_id=False))
            counters = robot.can.counters
            assert wait_for(lambda: (robot.poll_commands(), counters.received)[1] >= 1)
        finally:
            raw.shutdown()
        assert robot.can.malformed_by_reason() == {"incomplete": 1}


def test_can_output_discards_inbound_traffic() -> None:
    bus = CanBusConfig(channel=f"cmd-{uuid.uuid4().hex}")
    with SimTransport(SimTransportConfig(can=bus)) as robot, \
            CanCommandOutput(CanCommandConfig(bus=bus)) as out:
        for i in range(50):
            robot.emit_motor(0, i, 0.0)
        assert out.poll() == 50
        assert out.poll() == 0


def test_sim_transport_without_a_wire_says_which() -> None:
    from crguard.drivers.base import DriverConfigError

    with SimTransport(SimTransportConfig()) as robot:
        assert robot.poll_commands() == ()
        with pytest.raises(DriverConfigError, match="strings"):
            robot.emit_strings(0, 0, (0, 0, 0, 0))
        with pytest.raises(DriverConfigError, match="CAN"):
            robot.emit_motor(0, 0, 0.0)
