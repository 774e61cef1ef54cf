"""A robot with another sensor set is a robot I/O plugin, not an edit to the supervisor.

`InMemoryRobot` is a complete, small `RobotIO` defined here: its state interfaces are arrays the
test writes (string lengths, capstan angles and torques of the robot in its static equilibrium),
its command interface a list of what the service sent. It is registered through the registry
(`register_robot_io`, as an installed package would through the ``crguard.robot_io`` entry
point), named by the config's ``robot_io.plugin`` with its own validated options, and the real
service runs on it: it holds the robot at rest without a STOP, stops it when the pose says a
force pushes the distal 4th disk and names that disk, and fails safe when the plugin's sensors
go silent.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
import yaml
from pydantic import BaseModel, ConfigDict

from crguard.drivers.base import DriverCounters
from crguard.drivers.command_types import Command, Heartbeat, QuickStop, StopReason
from crguard.drivers.registry import register_robot_io, unregister_robot_io
from crguard.drivers.robot_io import RobotIO, SegmentChannels
from crguard.segments import Contacts
from crguard.supervisor.composition import build_service
from crguard.supervisor.config import ConfigError, load_service_config
from crguard.supervisor.events import SegmentState
from crguard.supervisor.service import Service, ServiceError

from .conftest import RIG_LOOP, SIM_CONFIG, rest_poses, wait

PLUGIN = "in_memory_test"
KP_NM_PER_RAD = 20.0  # the holding controller's stiffness: capstan torque −kp·θ (N·m)
DISK = 4
FORCE_N = (20.0, -15.0)


class InMemoryOptions(BaseModel):
    """The plugin's own options (``robot_io.options``)."""

    model_config = ConfigDict(extra="forbid")
    label: str  # its one source's name in counters and sensor ages


class InMemoryRobot(RobotIO):
    """State interfaces from arrays set by `set_state`; commands kept in `commands`."""

    options_model = InMemoryOptions

    def __init__(self, settings: Any, segments: Sequence[SegmentChannels], *,
                 clock: Any = time.monotonic) -> None:
        super().__init__(settings, segments, clock=clock)
        self.options: InMemoryOptions = self.parse_options(settings)
        p = len(self.segments)
        self._readings = np.full((p, self.segments[0].n_readings), math.nan)
        self._torques = np.full((p, 2), math.nan)
        self._sample_time = math.nan  # monotonic time of the newest sample, s
        self.live = threading.Event()  # set: a new sample every poll; clear: silent
        self.counters = DriverCounters()
        self.commands: list[Command] = []
        self.opened = self.closed = False

    def set_state(self, readings: np.ndarray, torques: np.ndarray) -> None:
        """From now on the sensors read these values (one reference swap each)."""
        self._readings, self._torques = readings.copy(), torques.copy()
        self.live.set()

    def open(self) -> None:
        self.opened = True

    def close(self) -> None:
        self.closed = True

    @property
    def source_names(self) -> tuple[str, ...]:
        return (self.options.label,)

    def poll(self, now: float) -> None:
        if self.live.is_set():
            self._sample_time = now
            self.counters.received += 1
            self.counters.accepted += 1

    def ages(self, now: float, out: np.ndarray) -> float:
        out[0] = now - self._sample_time if math.isfinite(self._sample_time) else math.inf
        return float(out[0])

    def read(self, readings: np.ndarray, torques: np.ndarray) -> None:
        readings[...] = self._readings
        torques[...] = self._torques

    def all_seen(self) -> bool:
        return math.isfinite(self._sample_time)

    def sensor_time_s(self, segment: int) -> float:
        return self._sample_time

    def source_counters(self) -> Sequence[DriverCounters]:
        return (self.counters,)

    def send(self, command: Command) -> tuple[int, int]:
        self.commands.append(command)
        return 1, 0


@pytest.fixture
def plugin_config(tmp_path: Path) -> Iterator[Path]:
    """configs/service/sim.yaml without its UDP/CAN wiring, on the in-memory plugin."""
    register_robot_io(PLUGIN, InMemoryRobot)
    data = yaml.safe_load(SIM_CONFIG.read_text())
    data["robot_file"] = str((SIM_CONFIG.parent / data["robot_file"]).resolve())
    for wiring in data["segments"].values():
        del wiring["strings"], wiring["capstan_axes"]
    data.pop("sensors")
    data["robot_io"] = {"plugin": PLUGIN, "options": {"label": "bench"}}
    path = tmp_path / "plugin.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    yield path
    unregister_robot_io(PLUGIN)


def _load(path: Path, tmp_path: Path, *overrides: str) -> Any:
    return load_service_config(path, [
        "api.port=0", f"eventlog.path={tmp_path / 'events.sqlite3'}", "recording.enabled=false",
        "loop.startup_timeout_s=2.0", *RIG_LOOP, *overrides])


def _state(service: Service, force: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Readings (P, 6) and capstan torques (P, 2) of the robot at rest, held by its capstans,
    with ``force`` (N, local x/y) on the distal DISK-th disk."""
    s = torch.tensor([[service.robot.segments["distal"].config.disks[DISK - 1].s_m]] * 2,
                     dtype=torch.float64)
    wrench = torch.zeros(2, 1, 6, dtype=torch.float64)
    d = service.names.index("distal")
    wrench[d, 0, 0], wrench[d, 0, 1] = force

    def holding(theta: Any, rows: Any = None) -> Any:
        return -KP_NM_PER_RAD * theta

    q = torch.cat(rest_poses(service, holding, Contacts(s, wrench)))
    readings = np.stack([service.robot.segments[name].sensor_readings(q[i:i + 1])[0].numpy()
                         for i, name in enumerate(service.names)])
    theta = (service.params.capstan_jac @ q.unsqueeze(-1)).squeeze(-1)
    return readings, (-KP_NM_PER_RAD * theta).numpy()


def test_the_service_runs_on_a_registered_robot_io(plugin_config: Path, tmp_path: Path) -> None:
    service = build_service(_load(plugin_config, tmp_path), token="t" * 32)
    try:
        io = service.robot_io
        assert isinstance(io, InMemoryRobot) and io.opened
        assert service.layout.driver_counters[0] == "bench.received"
        io.set_state(*_state(service, (0.0, 0.0)))
        service.start()
        assert wait(lambda: service.counters.cycles > 10, 10.0), "the loop never ran"
        time.sleep(1.0)
        events = service.event_log.since(0, 1000)
        assert not [e for e in events if e.kind.value == "stop"], [e.message for e in events]
        assert any(isinstance(c, Heartbeat) for c in io.commands)
        assert not any(isinstance(c, QuickStop) for c in io.commands)

        io.set_state(*_state(service, FORCE_N))  # a force pushes the distal 4th disk
        assert wait(lambda: any(e.kind.value == "stop" and e.segment == "distal"
                                for e in service.event_log.since(0, 1000)), 10.0)
        stops = [c for c in io.commands if isinstance(c, QuickStop)]
        assert stops and stops[0].reason == StopReason.FORCE_LIMIT
        time.sleep(0.5)  # the observer converges (1/K_o = 0.1 s) before the fit is judged
        snap = service.handle.snapshot()
        assert snap is not None
        distal = snap.segment("distal")
        assert distal.state is SegmentState.STOP and distal.disk == DISK, distal
        assert abs(distal.level - float(np.hypot(*FORCE_N))) < 2.5
        assert snap.segment("proximal").state is SegmentState.RUN

        io.live.clear()  # the plugin's sensors go silent: a stale stop within the limit
        silent = time.monotonic()
        assert wait(lambda: any(isinstance(c, QuickStop) and c.reason == StopReason.SENSOR_STALE
                                for c in io.commands), 5.0)
        assert time.monotonic() - silent < 2.0
        assert service.running, "a silent sensor stops the robot, not the loop"
    finally:
        service.stop()
    assert io.closed


def test_unknown_plugin_and_bad_options_are_named(plugin_config: Path, tmp_path: Path) -> None:
    with pytest.raises(ServiceError, match="robot_io.plugin: no robot I/O named 'nope'"):
        build_service(_load(plugin_config, tmp_path, "robot_io.plugin=nope"), token="t" * 32)
    with pytest.raises(ServiceError, match="robot_io.options.label: Field required"):
        build_service(_load(plugin_config, tmp_path, "robot_io.options={}"), token="t" * 32)
    # the reference robot's plugin needs its wiring, and says where it goes
    with pytest.raises(ConfigError, match=r"segments.proximal: robot_io.plugin can_udp"):
        _load(plugin_config, tmp_path, "robot_io.plugin=can_udp", "robot_io.options={}")
