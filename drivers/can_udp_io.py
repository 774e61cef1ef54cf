"""The reference robot's hardware interface (`robot_io.plugin: can_udp`): UDP and CAN.

State interfaces (see `crguard.drivers.robot_io`), per segment ``segments.<name>`` of the
service config:

- ``string_lengths``: one UDP string-encoder stream per segment (``strings``,
  `UdpStringEncoderDriver`); a packet flagged invalid reads NaN;
- ``capstan_angles`` and ``capstan_torques``: the CAN motor bus (``sensors.motors``,
  `CanMotorDriver`), the segment's two axes ``capstan_axes``;
- ``skin_contact`` / ``skin_force``: the optional CAN skin (``sensors.skin``, `CanSkinDriver`),
  the segment's disks ``skin_disks`` (wire ids, base to tip).

Command interfaces: ``commands.udp`` and/or ``commands.can`` (`UdpCommandOutput`,
`CanCommandOutput`). Drivers and outputs on the same CAN bus share one python-can bus
(`CanBusHub`): each frame is received and unpacked once, not once per user.
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt

from .base import Clock, CommandOutput, Driver, DriverConfigError, DriverCounters
from .can_bus import CanBusConfig
from .can_hub import CanBusHub
from .can_motor import CanMotorConfig, CanMotorDriver
from .can_skin import CanSkinConfig, CanSkinDriver, SkinSample
from .command_types import Command
from .commands import CanCommandConfig, CanCommandOutput, UdpCommandConfig, UdpCommandOutput
from .protocol_can import MotorStatus
from .robot_io import RobotIO, SegmentChannels
from .udp_strings import UdpStringEncoderConfig, UdpStringEncoderDriver

_QUICK_STOP_ACTIVE = int(MotorStatus.QUICK_STOP_ACTIVE)
#: the decoded status words (4 bits) with the quick-stop bit: a set lookup per axis and cycle
#: costs a fraction of an IntFlag ``&``, which builds a new flag member
_QUICK_STOP_STATUSES = frozenset(b for b in range(16) if b & _QUICK_STOP_ACTIVE)


class _Wiring(Protocol):
    """What this plugin reads of ``segments.<name>`` (supervisor.config.SegmentWiring)."""

    @property
    def strings(self) -> UdpStringEncoderConfig | None: ...
    @property
    def capstan_axes(self) -> tuple[int, int] | None: ...
    @property
    def skin_disks(self) -> tuple[int, ...] | None: ...


class _Sensors(Protocol):
    @property
    def motors(self) -> CanMotorConfig: ...
    @property
    def skin(self) -> CanSkinConfig | None: ...


class _Commands(Protocol):
    @property
    def udp(self) -> UdpCommandConfig | None: ...
    @property
    def can(self) -> CanCommandConfig | None: ...


class _Options(Protocol):
    @property
    def options(self) -> Mapping[str, Any]: ...


class CanUdpSettings(Protocol):
    """The sections of the service config this plugin reads."""

    @property
    def segments(self) -> Mapping[str, _Wiring]: ...
    @property
    def sensors(self) -> _Sensors: ...
    @property
    def commands(self) -> _Commands: ...
    @property
    def robot_io(self) -> _Options: ...


class _Opens(Protocol):
    """An endpoint or a shared bus: opened before use, closed once."""

    def open(self) -> Any: ...
    def close(self) -> None: ...


class _SegmentWires:
    """One segment's string stream and its slots in the motor and skin samples."""

    def __init__(self, channels: SegmentChannels, strings: UdpStringEncoderDriver,
                 motor_slots: tuple[int, int], skin_slots: tuple[int, ...] | None) -> None:
        self.name = channels.name
        self.n_strings = channels.n_strings
        self.strings = strings
        self.motor_slots = motor_slots
        self.skin_slots = skin_slots


def skin_disk_states(sample: SkinSample | None, slots: Sequence[int],
                     contact: npt.NDArray[np.bool_], force_n: npt.NDArray[np.float64]) -> None:
    """Disks ``slots`` of a skin sample (base to tip) → ``contact`` and ``force_n`` (N): a disk
    never heard from or flagged faulty reports no contact, a non-finite force reads 0 N, and no
    sample at all is no contact anywhere."""
    if sample is None or not slots:
        contact[...] = False
        force_n[...] = 0.0
        return
    for j, k in enumerate(slots):
        disk = sample.disks[k]
        contact[j] = bool(sample.contact[k]) and disk is not None and not disk.sensor_fault
        f = sample.force_n[k]
        force_n[j] = f if math.isfinite(f) else 0.0


class CanUdpRobotIO(RobotIO):
    """UDP string encoders, the CAN motor bus and skin, UDP/CAN command outputs."""

    def __init__(self, settings: CanUdpSettings, segments: Sequence[SegmentChannels], *,
                 clock: Clock = time.monotonic) -> None:
        super().__init__(settings, segments, clock=clock)
        self.parse_options(settings)  # it takes none: it reads the sections below
        sensors, commands = settings.sensors, settings.commands
        self._users: list[CanBusConfig] = [sensors.motors.bus]
        if sensors.skin is not None:
            self._users.append(sensors.skin.bus)
        if commands.can is not None:
            self._users.append(commands.can.bus)
        self._hubs: dict[str, CanBusHub] = {}
        self.motors = CanMotorDriver(sensors.motors, clock=clock,
                                     hub=self._hub_for(sensors.motors.bus))
        self.skin = (CanSkinDriver(sensors.skin, clock=clock, hub=self._hub_for(sensors.skin.bus))
                     if sensors.skin is not None else None)
        axes = sensors.motors.axes
        skin_ids = sensors.skin.disks if sensors.skin is not None else ()
        self.wires: list[_SegmentWires] = []
        for ch in self.segments:
            wiring = settings.segments[ch.name]
            if wiring.strings is None or wiring.capstan_axes is None:
                raise DriverConfigError(
                    f"segments.{ch.name}: the can_udp robot I/O needs its string stream "
                    "(segments.<name>.strings) and its two motor axes "
                    "(segments.<name>.capstan_axes)")
            skin_slots = None
            if wiring.skin_disks is not None:
                if len(wiring.skin_disks) != ch.n_disks:
                    raise DriverConfigError(
                        f"segments.{ch.name}.skin_disks lists {len(wiring.skin_disks)} wire "
                        f"ids; the segment has {ch.n_disks} disks (one id per disk, base to "
                        "tip)")
                skin_slots = tuple(skin_ids.index(d) for d in wiring.skin_disks)
            a, b = wiring.capstan_axes
            self.wires.append(_SegmentWires(
                ch, UdpStringEncoderDriver(wiring.strings, clock=clock),
                (axes.index(a), axes.index(b)), skin_slots))
        self.drivers: list[Driver[Any]] = [w.strings for w in self.wires]
        self.drivers.append(self.motors)
        if self.skin is not None:
            self.drivers.append(self.skin)
        self.outputs: list[CommandOutput] = []
        if commands.udp is not None:
            self.outputs.append(UdpCommandOutput(commands.udp, clock=clock))
        if commands.can is not None:
            self.outputs.append(CanCommandOutput(commands.can, clock=clock,
                                                 hub=self._hub_for(commands.can.bus)))
        names = [f"strings.{w.name}" for w in self.wires] + ["motors"]
        if self.skin is not None:
            names.append("skin")
        self._names = tuple(names)
        #: the sources' counters, bound once (a driver never rebinds its counters object)
        self._counters = tuple(d.counters for d in self.drivers)
        self._opened: list[_Opens] = []

    def _hub_for(self, bus: CanBusConfig) -> CanBusHub | None:
        """The shared bus for ``bus`` when more than one CAN user names it, else None (the
        user opens its own). Built now, opened by `open` before its users."""
        if sum(u == bus for u in self._users) < 2:
            return None
        key = bus.model_dump_json()
        hub = self._hubs.get(key)
        if hub is None:
            hub = self._hubs[key] = CanBusHub(bus)
        return hub

    # -- lifecycle ---------------------------------------------------------------------------

    def open(self) -> None:
        try:
            endpoints: list[_Opens] = [*self._hubs.values(), *self.drivers, *self.outputs]
            for endpoint in endpoints:
                endpoint.open()
                self._opened.append(endpoint)
        except BaseException:
            self.close()
            raise

    def close(self) -> None:
        first: BaseException | None = None
        while self._opened:
            endpoint = self._opened.pop()  # users before their shared bus
            try:
                endpoint.close()
            except Exception as exc:  # close the rest; report the first
                first = first or exc
        if first is not None:
            raise first

    # -- state interfaces --------------------------------------------------------------------

    @property
    def source_names(self) -> tuple[str, ...]:
        return self._names

    def poll(self, now: float) -> None:
        for d in self.drivers:
            d.poll(now)
        for o in self.outputs:
            o.poll(now)

    def ages(self, now: float, out: npt.NDArray[np.float64]) -> float:
        oldest = 0.0
        for j, d in enumerate(self.drivers):
            a = d.age_s(now)
            out[j] = a
            if not a <= oldest and oldest == oldest:  # inf, then NaN, stay: missing
                oldest = a
        return oldest

    def read(self, readings: npt.NDArray[np.float64], torques: npt.NDArray[np.float64]) -> None:
        motor = self.motors.latest()
        nan = math.nan
        for i, w in enumerate(self.wires):
            r = readings[i]
            ns = w.n_strings
            s = w.strings.latest()
            if s is None or s.fault_flags:
                r[:ns] = nan  # an encoder flagged invalid is not a reading
            else:
                lengths = s.lengths_m
                for k in range(ns):
                    r[k] = lengths[k]
            a, b = w.motor_slots
            if motor is None:
                r[ns] = r[ns + 1] = nan
                torques[i, 0] = torques[i, 1] = nan
            else:
                r[ns] = motor.angle_rad[a]
                r[ns + 1] = motor.angle_rad[b]
                torques[i, 0] = motor.torque_nm[a]
                torques[i, 1] = motor.torque_nm[b]

    def all_seen(self) -> bool:
        return all(d.latest() is not None for d in self.drivers)

    def sensor_time_s(self, segment: int) -> float:
        newest = self.wires[segment].strings.latest()
        return newest.sensor_time_us * 1e-6 if newest is not None else math.nan

    def source_counters(self) -> Sequence[DriverCounters]:
        return self._counters

    def has_skin(self, segment: int) -> bool:
        return self.skin is not None and self.wires[segment].skin_slots is not None

    def read_skin(self, segment: int, contact: npt.NDArray[np.bool_],
                  force_n: npt.NDArray[np.float64]) -> None:
        slots = self.wires[segment].skin_slots
        sample = self.skin.latest() if self.skin is not None else None
        skin_disk_states(sample, slots or (), contact, force_n)

    def quick_stop_active_axes(self) -> int:
        motor = self.motors.latest()
        stopped = 0
        if motor is not None:
            for status in motor.status:
                if status in _QUICK_STOP_STATUSES:
                    stopped += 1
        return stopped

    # -- command interfaces ------------------------------------------------------------------

    def send(self, command: Command) -> tuple[int, int]:
        sent = failed = 0
        for o in self.outputs:
            if not o.is_open:
                continue
            if o.send(command):
                sent += 1
            else:
                failed += 1
        return sent, failed
