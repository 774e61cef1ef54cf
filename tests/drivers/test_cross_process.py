"""The demo emitter as a subprocess, drivers here: loopback UDP and CAN `udp_multicast`.

Checks sequence gaps (the emitter loses every 10th cycle), commands reaching the other
process, and staleness once the test kills the sender.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Iterator
from typing import Any

import pytest

from crguard.drivers.base import DriverError
from crguard.drivers.can_bus import CanBusConfig
from crguard.drivers.can_motor import CanMotorConfig, CanMotorDriver
from crguard.drivers.can_skin import CanSkinConfig, CanSkinDriver
from crguard.drivers.command_types import StopReason
from crguard.drivers.commands import (
    CanCommandConfig,
    CanCommandOutput,
    UdpCommandConfig,
    UdpCommandOutput,
)
from crguard.drivers.protocol_can import MotorStatus
from crguard.drivers.testing import (
    JsonLinesProcess,
    multicast_bus_config_or_skip,
    wait_for,
)
from crguard.drivers.udp_io import UdpTarget
from crguard.drivers.udp_strings import UdpStringEncoderConfig, UdpStringEncoderDriver

MULTICAST_GROUP = "239.74.163.2"
STALE_LIMIT_S = 0.05


class Emitter(JsonLinesProcess):
    """The sim_transport demo subprocess."""

    def __init__(self, *args: str) -> None:
        super().__init__([sys.executable, "-m", "crguard.drivers.sim.transport", "--demo", *args],
                         "emitter")

    def kill(self) -> None:
        self.stop()


@pytest.fixture
def emitter_factory() -> Iterator[Any]:
    started: list[Emitter] = []

    def start(*args: str) -> Emitter:
        e = Emitter(*args)
        started.append(e)
        return e

    yield start
    for e in started:
        e.kill()




def _multicast_bus_config() -> CanBusConfig:
    """A udp_multicast bus on a fresh port, or skip (saying why) if it cannot work here."""
    config: CanBusConfig = multicast_bus_config_or_skip(MULTICAST_GROUP, "cross-process CAN test")
    return config


def _wait_stale(driver: UdpStringEncoderDriver | CanMotorDriver | CanSkinDriver) -> float:
    """Poll until stale; returns how long it took after the kill."""
    t0 = time.monotonic()
    assert wait_for(lambda: (driver.poll(), driver.is_stale(limit_s=STALE_LIMIT_S))[1], 2.0)
    return time.monotonic() - t0


def test_multicast_bus_pinned_to_loopback_sends_and_receives_there() -> None:
    """`multicast_interface` puts a udp_multicast bus's sends and its group membership on the
    given interface (the simulation's buses stay on loopback, off the network)."""
    import socket

    import can

    config = _multicast_bus_config()  # pinned to 127.0.0.1, probed by a round trip
    a, b = config.open_bus(), config.open_bus()
    try:
        sock = a._multicast._socket  # type: ignore[attr-defined]
        iface = sock.getsockopt(socket.IPPROTO_IP, socket.IP_MULTICAST_IF, 4)
        assert socket.inet_ntoa(iface) == "127.0.0.1"
        a.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))
        got = None
        deadline = time.monotonic() + 1.0
        while got is None and time.monotonic() < deadline:
            msg = b.recv(0.05)
            if msg is not None and msg.arbitration_id == 0x123:
                got = msg
        assert got is not None and bytes(got.data) == b"\x01\x02"
    finally:
        a.shutdown()
        b.shutdown()
    with pytest.raises(DriverError, match="multicast_interface"):
        CanBusConfig(interface="udp_multicast", channel="ff15:7079:7468:6f6e:6465:6d6f:6d63:6173",
                     bus_kwargs={"port": config.bus_kwargs["port"]},
                     multicast_interface="127.0.0.1").open_bus()


def test_udp_strings_and_commands_across_processes(emitter_factory: Any) -> None:
    with UdpStringEncoderDriver(UdpStringEncoderConfig(bind_port=0)) as strings:
        port = strings.bound_address[1]
        emitter = emitter_factory("--strings-port", str(port), "--command-port", "0",
                                  "--drop-every", "10", "--rate-hz", "1000")
        ready = emitter.wait_event(lambda e: e["event"] == "ready")
        assert wait_for(lambda: (strings.poll(), strings.counters.accepted)[1] >= 100, 5.0)
        assert not strings.is_stale(limit_s=STALE_LIMIT_S)
        assert strings.counters.sequence_gaps >= 5  # every 10th packet is lost
        assert strings.counters.malformed == 0
        sample = strings.latest()
        assert sample is not None and sample.sensor_time_us > 0

        target = UdpTarget(host="127.0.0.1", port=ready["command_port"])
        with UdpCommandOutput(UdpCommandConfig(target=target)) as out:
            assert out.send_quick_stop(StopReason.OPERATOR)
            event = emitter.wait_event(lambda e: e["event"] == "command")
        assert (event["kind"], event["reason"], event["transport"]) == ("QuickStop", 4, "udp")

        emitter.kill()
        took = _wait_stale(strings)
        received = strings.counters.received
        strings.poll()
        assert strings.counters.received == received  # nothing after the kill
        assert took < 1.0


def test_can_multicast_across_processes(emitter_factory: Any) -> None:
    bus = _multicast_bus_config()
    bus_kwargs = json.dumps(bus.bus_kwargs)
    with CanMotorDriver(CanMotorConfig(bus=bus, axes=(0, 1, 2, 3))) as motor, \
            CanSkinDriver(CanSkinConfig(bus=bus, disks=(0, 1, 2))) as skin, \
            CanCommandOutput(CanCommandConfig(bus=bus)) as out:
        emitter = emitter_factory("--can-interface", "udp_multicast", "--can-channel",
                                  MULTICAST_GROUP, "--can-bus-kwargs", bus_kwargs,
                                  "--axes", "4", "--disks", "3", "--drop-every", "10")
        emitter.wait_event(lambda e: e["event"] == "ready")

        def flowing() -> bool:
            motor.poll()
            skin.poll()
            out.poll()
            return motor.counters.accepted >= 200 and skin.counters.accepted >= 60
        assert wait_for(flowing, 5.0)
        assert not motor.is_stale(limit_s=STALE_LIMIT_S)
        assert motor.counters.sequence_gaps >= 2  # axis 0 loses every 10th frame
        assert motor.counters.malformed == 0 and skin.counters.malformed == 0
        skin_sample = skin.latest()
        assert skin_sample is not None and skin_sample.contact == (False, False, False)

        assert out.send_quick_stop(StopReason.CONTACT_DETECTED)
        event = emitter.wait_event(lambda e: e["event"] == "command")
        assert (event["kind"], event["reason"], event["transport"]) == ("QuickStop", 1, "can")

        def latched() -> bool:  # closed loop: the emitter reports QUICK_STOP_ACTIVE
            motor.poll()
            out.poll()
            sample = motor.latest()
            return sample is not None and all(
                MotorStatus.QUICK_STOP_ACTIVE in s for s in sample.status)
        assert wait_for(latched, 2.0)

        emitter.kill()
        assert _wait_stale(motor) < 1.0
        assert _wait_stale(skin) < 1.0
