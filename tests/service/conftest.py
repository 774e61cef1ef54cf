"""Fixtures of the end-to-end service tests: a real service on real sockets and buses.

`WireRobot` stands in for the robot's sensor hardware on the wire: from a test thread it sends
string-encoder packets (one UDP stream per segment) and CAN motor frames of the robot at rest
in its static pose under gravity, with the production encoders (`drivers/sim/transport`), and
records the commands the supervisor sends back. Tests break it on purpose (silence a stream, flag an
encoder invalid, pull a tendon slack); everything downstream is the real service.
Every test here runs under the drivers' leak check (sockets, python-can buses, threads).
"""

from __future__ import annotations

import math
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from crguard.drivers.can_bus import CanBusConfig
from crguard.drivers.can_motor import CanMotorConfig
from crguard.drivers.can_udp_io import CanUdpRobotIO
from crguard.drivers.command_types import ReceivedCommand
from crguard.drivers.sim.plant import CoupledPlant, rest_pose
from crguard.drivers.sim.transport import SimTransport, SimTransportConfig, UdpStringEmitter
from crguard.drivers.testing import leak_check  # noqa: F401  (autouse fixture)
from crguard.drivers.udp_io import UdpTarget
from crguard.segments import Contacts
from crguard.supervisor.composition import build_service
from crguard.supervisor.config import LoadedConfig, load_service_config
from crguard.supervisor.events import LoggedEvent
from crguard.supervisor.service import Service

REPO = Path(__file__).resolve().parents[2]
SIM_CONFIG = REPO / "configs" / "service" / "sim.yaml"
# The service's own model path (the compiled coupled chain, ~3 ms a cycle here with its
# Python side; the first build in a fresh cache compiles it, ~2 min, later builds load it by
# its source key in under a second) at a loop rate a loaded 2-core CI machine sustains with
# a wide margin, and an overrun streak only a real stall reaches; the overrun test sets its
# own streak. The eager chain costs ~23 ms a cycle alone and 30-75 ms beside the wire thread
# and other jobs: at 25 Hz that overran most cycles on a loaded CI machine.
RIG_LOOP = ("loop.rate_hz=25", "estimators.gmo.gain_per_s=10", "policy.overrun_streak=25",
            "estimators.gmo.compile=true", "policy.debounce_cycles=2", "policy.release_cycles=5")


def rest_poses(service: Service, torque_at_rest: Any = None,
               contacts: Contacts | None = None) -> list[torch.Tensor]:
    """Static equilibrium of the robot the service watches, one (1, n) pose per segment: the
    coupled mechanism when the robot couples its segments (the child rides on the parent),
    capstans free (zero torque) unless ``torque_at_rest`` (the sim robot's signature)."""
    def free(theta: np.ndarray, rows: np.ndarray) -> np.ndarray:
        return np.zeros_like(theta)

    chain = CoupledPlant.for_robot(service.robot, list(service.names))
    q = rest_pose(service.params, torque_at_rest or free, contacts, None, chain)
    return [q[i:i + 1] for i in range(q.shape[0])]


class WireRobot:
    """The robot's sensor side on the wire, at rest in its static pose (see module docstring)."""

    def __init__(self, bus: CanBusConfig, rate_hz: float = 1000.0) -> None:
        self.bus = bus
        self.period = 1.0 / rate_hz
        self.transport = SimTransport(SimTransportConfig(can=bus, command_bind_port=0))
        self.string_emitters: list[UdpStringEmitter] = []
        self.string_counts: list[list[int]] = []
        self.motor_counts: list[int] = [0, 0, 0, 0]
        self.motor_current_a: list[float] = [0.0, 0.0, 0.0, 0.0]
        self.strings_on = threading.Event()
        self.strings_on.set()
        self.motors_on = threading.Event()  # cleared: the motor bus goes silent (bus-off)
        self.motors_on.set()
        #: added to the string microcontroller's clock (µs): a test jumps the robot's clock
        self.clock_offset_us = 0
        self.seq = 0  # the sequence number of the string packets sent next
        self.fault_flags = 0
        self.last_string_send = math.nan  # monotonic time of the newest string packet
        #: skin frames to send every cycle, wire disk id → (contact, force N); empty: none
        self.skin: dict[int, tuple[bool, float]] = {}
        self.commands: list[ReceivedCommand] = []
        self._lock = threading.Lock()  # the commands received
        self._frame_lock = threading.Lock()  # one pose per frame: strings and motors together
        self._service: Service | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def command_port(self) -> int:
        udp = self.transport.udp_commands
        assert udp is not None
        return udp.bound_address[1]

    def open(self) -> WireRobot:
        self.transport.open()
        return self

    def wire_to(self, service: Service) -> None:
        """Aim the string streams at the service's receivers; pose = static equilibrium."""
        self._service = service
        io = service.robot_io
        assert isinstance(io, CanUdpRobotIO), "the rig speaks the can_udp wires"
        for wires in io.wires:
            emitter = UdpStringEmitter(UdpTarget(host="127.0.0.1",
                                                 port=wires.strings.bound_address[1]))
            emitter.open()
            self.string_emitters.append(emitter)
            self.string_counts.append([0, 0, 0, 0])
        self.set_pose(rest_poses(service))

    def set_pose(self, poses: list[torch.Tensor], torques: list[np.ndarray] | None = None
                 ) -> None:
        """Send these modal coefficients (one (1, n) tensor per segment) and capstan torques
        (N·m, (2,) per segment; default zero) from now on, quantized like the hardware.
        Every reading is computed first and swapped in at once, under the lock the send
        thread holds for a frame: a robot's pose does not jump segment by segment."""
        service = self._service
        assert service is not None, "wire_to(service) first"
        cfg = CanMotorConfig()
        strings = [list(c) for c in self.string_counts]
        counts, currents = list(self.motor_counts), list(self.motor_current_a)
        for k, (name, q) in enumerate(zip(service.names, poses, strict=True)):
            seg = service.robot.segments[name]
            readings = seg.sensor_readings(q)[0].numpy()
            mpc = np.array([e.metres_per_count for e in seg.config.string_encoders])
            strings[k] = [int(round(x)) for x in readings[:4] / mpc]
            axes = service.config.segments[name].capstan_axes
            assert axes is not None
            for j, axis in enumerate(axes):
                counts[axis] = int(round(float(readings[4 + j]) / cfg.rad_per_count))
                tau = 0.0 if torques is None else float(torques[k][j])
                currents[axis] = tau / cfg.nm_per_a
        with self._frame_lock:
            self.string_counts[:] = strings
            self.motor_counts[:] = counts
            self.motor_current_a[:] = currents

    def start(self) -> WireRobot:
        self._thread = threading.Thread(target=self._run, name="crguard-test-wire", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        t0 = time.monotonic()
        k = 0
        while not self._stop.is_set():
            now = time.monotonic()
            with self._frame_lock:
                if self.strings_on.is_set():
                    t_us = int((now - t0) * 1e6) + self.clock_offset_us
                    for emitter, counts in zip(self.string_emitters, self.string_counts,
                                               strict=True):
                        emitter.emit(self.seq, t_us, counts, self.fault_flags)
                    self.last_string_send = now
                self.seq = (self.seq + 1) & 0xFFFF_FFFF
                if self.motors_on.is_set():
                    for axis in range(4):
                        self.transport.emit_motor(axis, self.motor_counts[axis],
                                                  self.motor_current_a[axis])
            for disk, (contact, force) in list(self.skin.items()):
                self.transport.emit_skin(disk, contact, 0.0 if contact else math.inf, force)
            received = self.transport.poll_commands()
            if received:
                with self._lock:
                    self.commands.extend(received)
            k += 1
            delay = t0 + k * self.period - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)

    def commands_of(self, kind: type) -> list[ReceivedCommand]:
        with self._lock:
            return [c for c in self.commands if isinstance(c.command, kind)]

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
        for e in self.string_emitters:
            e.close()
        self.transport.close()


def load_sim_config(tmp_path: Path, bus: CanBusConfig, command_port: int,
                    *overrides: str) -> LoadedConfig:
    """configs/service/sim.yaml rewired for one test: free ports, its own bus and files."""
    return load_service_config(SIM_CONFIG, [
        "segments.proximal.strings.bind_port=0",
        "segments.distal.strings.bind_port=0",
        f"sensors.motors.bus.channel={bus.channel}",
        f"commands.udp.target.port={command_port}",
        "api.port=0",
        f"eventlog.path={tmp_path / 'events.sqlite3'}",
        "recording.enabled=false",
        "loop.startup_timeout_s=2.0",
        *RIG_LOOP,
        *overrides,
    ])


class Rig:
    """A built service wired to a WireRobot; `start()` runs both."""

    def __init__(self, service: Service, wire: WireRobot) -> None:
        self.service = service
        self.wire = wire

    def start(self, settle_s: float = 0.5) -> Rig:
        self.wire.start()
        self.service.start()
        assert wait(lambda: self.service.counters.cycles > 0, 10.0), "the loop never ran"
        time.sleep(settle_s)
        return self

    def events(self, kind: str | None = None, segment: str | None = None) -> list[LoggedEvent]:
        rows = self.service.event_log.since(0, 1000)
        return [e for e in rows if (kind is None or e.kind.value == kind)
                and (segment is None or e.segment == segment)]


def wait(condition: Callable[[], bool], timeout_s: float, interval_s: float = 0.005) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(interval_s)
    return condition()


@pytest.fixture
def rig_factory(tmp_path: Path) -> Iterator[Callable[..., Rig]]:
    """Build rigs: `rig_factory(*overrides, estimator_classes=...)`; all torn down after."""
    made: list[Rig] = []

    def make(*overrides: str, skin_disks: tuple[int, ...] = (), **service_kwargs: Any) -> Rig:
        """``skin_disks``: wire ids of a sensory skin on the rig's CAN bus, read by the
        service (``sensors.skin``); map them to segments with ``segments.<name>.skin_disks``."""
        bus = CanBusConfig(interface="virtual", channel=f"crguard-test-{uuid.uuid4().hex[:8]}")
        wire = WireRobot(bus).open()
        if skin_disks:
            ids = ", ".join(map(str, skin_disks))
            overrides = (f"sensors.skin={{bus: {{interface: virtual, channel: {bus.channel}}}, "
                         f"disks: [{ids}]}}", *overrides)
            wire.skin = {d: (False, 0.0) for d in skin_disks}
        try:
            loaded = load_sim_config(tmp_path / f"rig{len(made)}", bus, wire.command_port,
                                     *overrides)
            service = build_service(loaded, token="t" * 32, **service_kwargs)
        except BaseException:
            wire.close()
            raise
        wire.wire_to(service)
        rig = Rig(service, wire)
        made.append(rig)
        return rig

    torch.set_num_threads(1)
    try:
        yield make
    finally:
        for rig in made:
            rig.service.stop()
            rig.wire.close()
