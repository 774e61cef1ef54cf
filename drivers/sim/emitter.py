"""The simulated robot's sensor thread: its sensor packets out and the supervisor's commands in.

``SensorEmitter`` runs on the wall clock at ``sensors.rate_hz``: each cycle it polls the
command receivers, watches the heartbeat, and emits one string packet per wired segment, one
motor frame per wired capstan and, every ``sensors.rate_hz / skin.rate_hz`` cycles, one skin
frame per wired disk, all from the newest ``PhysicsState`` and stamped with its physics time.
Commands go to the physics thread through a ``CommandInbox``, which also latches the quick stop.

**Sensor model.** String counts ``round((Δℓ + noise) / metres_per_count)`` with the robot
config's per-encoder ``metres_per_count`` (the string driver's default); motor counts
``round(θ / rad_per_count + noise)`` with ``rad_per_count = 2π / (counts_per_motor_rev · R_gh ·
R_gp)``; motor current ``τ / (k_t η R_gh R_gp) + noise`` — the actuation values of the robot
config, i.e. the motor driver's defaults (docs/robot.md). ``Δℓ`` and ``θ`` are the ideal readings
``A q`` of the segment's shape sensor (docs/model.md §3).
"""

from __future__ import annotations

import collections
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from crguard.segments import Robot

from ..base import Clock, DriverConfigError
from ..command_types import ComplianceMode, QuickStop, ReceivedCommand
from ..protocol_can import CURRENT_LIMIT_A, MotorStatus
from ..protocol_udp import STRING_ENCODERS
from .scenario import Scenario
from .transport import SimTransport, SimTransportConfig, UdpStringEmitter
from .truth import PhysicsState
from .wiring import SimWiring

__all__ = ["CommandInbox", "EmitCounters", "SensorEmitter", "check_wiring"]

_I32 = 2**31 - 1


def check_wiring(robot: Robot, wiring: SimWiring) -> None:
    """Raise ``DriverConfigError`` unless every wired segment exists and fits its wires."""
    names = list(robot.segments)
    for section, mapping in (("strings", wiring.strings), ("motor_axes", wiring.motor_axes),
                             ("skin_disks", wiring.skin_disks)):
        for name in mapping:
            if name not in robot.segments:
                raise DriverConfigError(f"wiring.{section}: no segment {name!r}; the robot "
                                        f"has {names}")
    for name in wiring.strings:
        n_strings = robot.segments[name].sensor.n_strings
        if n_strings > STRING_ENCODERS:
            raise DriverConfigError(
                f"wiring.strings.{name}: the segment has {n_strings} string encoders but a "
                f"string packet carries {STRING_ENCODERS}; leave it out of wiring.strings")
    for name, ids in wiring.skin_disks.items():
        n_disks = len(robot.segments[name].config.disks)
        if len(ids) != n_disks:
            raise DriverConfigError(f"wiring.skin_disks.{name}: {len(ids)} ids for "
                                    f"{n_disks} disks")


class CommandInbox:
    """Commands the sensor thread received, queued for the physics thread as ``(kind,
    payload)`` (``"stop"``, ``"reset_stop"``, ``"compliance"`` with its ``ComplianceMode``), and
    the quick stop latched since the first stop arrived (``stopped``, ``stop_cause``)."""

    def __init__(self) -> None:
        self.queue: collections.deque[tuple[str, Any]] = collections.deque()
        self.stopped = False
        self.stop_cause = ""

    def request_stop(self, cause: str) -> None:
        """Latch a quick stop (the first cause is kept) and queue it for the physics thread."""
        if not self.stopped:
            self.stopped = True
            self.stop_cause = cause
        self.queue.append(("stop", None))

    def clear_stop(self) -> None:
        """Release the latched quick stop."""
        self.stopped = False
        self.stop_cause = ""


@dataclass
class EmitCounters:
    """Packets and frames sent and lost (scripted loss) per stream, sensor cycles run and
    overrun, and commands received by type."""

    strings_sent: int = 0
    strings_lost: int = 0
    motor_sent: int = 0
    motor_lost: int = 0
    skin_sent: int = 0
    skin_lost: int = 0
    io_cycles: int = 0
    io_overruns: int = 0
    commands: dict[str, int] = field(default_factory=lambda: {
        "QuickStop": 0, "ComplianceMode": 0, "Heartbeat": 0})

    def emitted(self) -> dict[str, int]:
        """The stream and cycle counts as the simulated robot's status reports them."""
        return {
            "strings": self.strings_sent, "strings_lost": self.strings_lost,
            "motor": self.motor_sent, "motor_lost": self.motor_lost,
            "skin": self.skin_sent, "skin_lost": self.skin_lost,
            "io_cycles": self.io_cycles, "io_overruns": self.io_overruns,
        }


class SensorEmitter:
    """The simulated robot's wires and its sensor thread (module docstring).

    robot: the segment model; names: its segment names in row order; scenario: sensor rates,
    noise, stream faults, skin; wiring: which wires; inbox: where commands go; clock: monotonic
    seconds. Built once; ``open`` / ``close`` the wires around each run, ``reset`` before a
    rerun. The noise and loss generators are seeded by the scenario's ``seed`` once, here.
    """

    def __init__(self, robot: Robot, names: list[str], scenario: Scenario, wiring: SimWiring,
                 inbox: CommandInbox, clock: Clock) -> None:
        self.scenario = scenario
        self.wiring = wiring
        self.names = names
        self._inbox = inbox
        self._clock = clock
        segs = [robot.segments[n] for n in names]
        self._n_seg = len(segs)
        self._sensing = [s.sensor.matrix for s in segs]  # (n_strings + 2, n) each
        self._n_strings = [s.sensor.n_strings for s in segs]
        # fault bits of the packet slots a segment with fewer than four strings leaves empty
        self._missing_strings = [((1 << STRING_ENCODERS) - 1) & ~((1 << n) - 1)
                                 for n in self._n_strings]
        self._metres_per_count = [np.array([e.metres_per_count for e in s.config.string_encoders])
                                  for s in segs]
        act = [s.config.actuation for s in segs]
        self._rad_per_count = np.array([
            2.0 * math.pi / (a.encoder_counts_per_motor_rev * a.gearhead_ratio
                             * a.pinion_gear_ratio) for a in act])
        self._nm_per_a = np.array([a.torque_constant_nm_per_a * a.efficiency * a.gearhead_ratio
                                   * a.pinion_gear_ratio for a in act])
        self._rng_noise = np.random.default_rng(np.random.SeedSequence([scenario.seed, 1]))
        self._rng_loss = np.random.default_rng(np.random.SeedSequence([scenario.seed, 2]))
        self._skin_every = max(1, round(scenario.sensors.rate_hz / scenario.skin.rate_hz))
        self._motor_wiring = [(names.index(n), axes) for n, axes in wiring.motor_axes.items()]
        self._skin_wiring = [
            (wire_id,
             tuple(c for c in scenario.contacts if c.segment == n and c.disk == i + 1),
             tuple(f for f in scenario.skin.faults if f.segment == n and f.disk == i + 1))
            for n, ids in wiring.skin_disks.items() for i, wire_id in enumerate(ids)
        ]
        self.reset()

    def reset(self) -> None:
        """Zero the counters and sequence numbers and forget the wires (a fresh run)."""
        self.counters = EmitCounters()
        self._strings_seq = [0] * self._n_seg
        self.transport: SimTransport | None = None
        self._string_emitters: dict[int, UdpStringEmitter] = {}

    # -- wires ---------------------------------------------------------------------------------
    def open(self) -> None:
        """Open the transport and the string emitters (all or none: a failure closes those
        already open and raises)."""
        w = self.wiring
        transport = SimTransport(SimTransportConfig(
            strings=None, can=w.can, command_bind_host=w.command_bind_host,
            command_bind_port=w.command_bind_port, can_commands=w.can_commands), self._clock)
        emitters = {self.names.index(n): UdpStringEmitter(t, self._clock)
                    for n, t in w.strings.items()}
        opened: list[Any] = []
        try:
            transport.open()
            opened.append(transport)
            for e in emitters.values():
                e.open()
                opened.append(e)
        except BaseException:
            for part in reversed(opened):
                part.close()
            raise
        self.transport = transport
        self._string_emitters = emitters

    def close(self) -> None:
        """Close the string emitters and the transport (idempotent)."""
        for e in self._string_emitters.values():
            e.close()
        self._string_emitters = {}
        if self.transport is not None:
            self.transport.close()
            self.transport = None

    # -- sensor thread -------------------------------------------------------------------------
    def run(self, transport: SimTransport, stop: threading.Event,
            latest: Callable[[], PhysicsState], t_start: float) -> None:
        """The sensor loop on the open ``transport`` until ``stop`` is set: commands in,
        heartbeat watchdog (its age counted from ``t_start``, clock seconds), one emission of
        ``latest()`` per period."""
        sc = self.scenario
        period = 1.0 / sc.sensors.rate_hz
        has_commands = transport.udp_commands is not None or transport.can is not None
        inbox = self._inbox
        counters = self.counters
        next_tick = self._clock()
        cycle = 0
        while not stop.is_set():
            now = self._clock()
            if has_commands:
                for received in transport.poll_commands(now):
                    self.handle(received)
            timeout = sc.heartbeat_timeout_s
            if timeout is not None and not inbox.stopped:
                age = min(transport.command_age_s(now), now - t_start)
                if age > timeout:
                    inbox.request_stop("heartbeat_timeout")
            self.emit(latest(), cycle)
            cycle += 1
            counters.io_cycles = cycle
            next_tick += period
            delay = next_tick - self._clock()
            if delay < -period:
                counters.io_overruns += 1
                next_tick = self._clock()
            elif delay > 0.0 and stop.wait(delay):
                return

    def handle(self, received: ReceivedCommand) -> None:
        """Count a received command and pass it on to the physics thread."""
        cmd = received.command
        # counted, and a heartbeat's arrival is what the watchdog watches: nothing else to do
        self.counters.commands[type(cmd).__name__] += 1
        if isinstance(cmd, QuickStop):
            self._inbox.request_stop(f"quick_stop:{int(cmd.reason)}")
        elif isinstance(cmd, ComplianceMode):
            self._inbox.queue.append(("compliance", cmd))

    def emit(self, s: PhysicsState, cycle: int) -> None:
        """One sensor cycle of ``s``: string packets, motor frames, and skin frames when
        ``cycle`` is a skin cycle."""
        self._emit_strings(s)
        transport = self.transport
        if transport is None or transport.can is None:
            return
        self._emit_motor(transport, s)
        if self.scenario.skin.enabled and cycle % self._skin_every == 0:
            self._emit_skin(transport, s)

    def _emit_strings(self, s: PhysicsState) -> None:
        strings_fault = self.scenario.streams.strings
        noise = self.scenario.sensors.noise
        rng, loss = self._rng_noise, self._rng_loss
        c = self.counters
        t_us = int(round(s.t_s * 1e6))
        strings_dropped = strings_fault.dropped_at(s.t_s)
        for k, emitter in self._string_emitters.items():
            seq = self._strings_seq[k]
            self._strings_seq[k] = (seq + 1) & 0xFFFF_FFFF
            if strings_dropped or (strings_fault.loss_probability > 0.0
                                   and loss.random() < strings_fault.loss_probability):
                c.strings_lost += 1
                continue
            n_s = self._n_strings[k]
            lengths = self._sensing[k][:n_s] @ s.q[k]
            if noise.string_encoder_m > 0.0:
                lengths += rng.normal(0.0, noise.string_encoder_m, n_s)
            counts = np.rint(lengths / self._metres_per_count[k]).tolist()
            padded = [min(max(int(x), -_I32 - 1), _I32) for x in counts]
            padded += [0] * (STRING_ENCODERS - n_s)
            if emitter.emit(seq, t_us, padded, self._missing_strings[k]):
                c.strings_sent += 1

    def _emit_motor(self, transport: SimTransport, s: PhysicsState) -> None:
        motor_fault = self.scenario.streams.motor
        noise = self.scenario.sensors.noise
        rng, loss = self._rng_noise, self._rng_loss
        c = self.counters
        motor_dropped = motor_fault.dropped_at(s.t_s)
        counts_all = s.theta / self._rad_per_count[:, None]
        current_all = s.tau / self._nm_per_a[:, None]
        if noise.motor_encoder_counts > 0.0:
            counts_all = counts_all + rng.normal(0.0, noise.motor_encoder_counts,
                                                 counts_all.shape)
        if noise.motor_current_a > 0.0:
            current_all = current_all + rng.normal(0.0, noise.motor_current_a,
                                                   current_all.shape)
        counts_list = np.rint(counts_all).tolist()
        current_list = current_all.tolist()
        saturated = s.saturated.tolist()
        status_base = MotorStatus.ENABLED | (
            MotorStatus.QUICK_STOP_ACTIVE if self._inbox.stopped else MotorStatus.NONE)
        for k, axes in self._motor_wiring:
            for j, axis in enumerate(axes):
                if motor_dropped or (motor_fault.loss_probability > 0.0
                                     and loss.random() < motor_fault.loss_probability):
                    transport.skip_motor(axis)
                    c.motor_lost += 1
                    continue
                current = min(max(current_list[k][j], -CURRENT_LIMIT_A), CURRENT_LIMIT_A)
                status = status_base | (MotorStatus.CURRENT_LIMITED if saturated[k][j]
                                        else MotorStatus.NONE)
                counts = min(max(int(counts_list[k][j]), -_I32 - 1), _I32)
                if transport.emit_motor(axis, counts, current, status):
                    c.motor_sent += 1

    def _emit_skin(self, transport: SimTransport, s: PhysicsState) -> None:
        sk = self.scenario.skin
        faults = self.scenario.streams.skin
        loss = self._rng_loss
        c = self.counters
        t_seen = s.t_s - sk.latency_s
        dropped = faults.dropped_at(s.t_s)
        n = len(self._skin_wiring)
        force_noise = (self._rng_noise.normal(0.0, sk.force_noise_n, n).tolist()
                       if sk.force_noise_n > 0.0 else [0.0] * n)
        prox_noise = (self._rng_noise.normal(0.0, sk.proximity_noise_m, n).tolist()
                      if sk.proximity_noise_m > 0.0 else [0.0] * n)
        for i, (wire_id, contacts, disk_faults) in enumerate(self._skin_wiring):
            if dropped or (faults.loss_probability > 0.0
                           and loss.random() < faults.loss_probability):
                transport.skip_skin(wire_id)
                c.skin_lost += 1
                continue
            fx = fy = 0.0
            proximity = math.inf
            for contact in contacts:
                scale = contact.scale_at(t_seen)
                if scale > 0.0:
                    fx += scale * contact.force_n[0]
                    fy += scale * contact.force_n[1]
                    proximity = 0.0
                elif sk.approach_s > 0.0 and 0.0 < contact.start_s - t_seen <= sk.approach_s:
                    frac = (contact.start_s - t_seen) / sk.approach_s
                    proximity = min(proximity, frac * sk.approach_distance_m)
            force = max(0.0, math.hypot(fx, fy) + force_noise[i])
            if proximity != math.inf:
                proximity = max(0.0, proximity + prox_noise[i])
            contact_flag = force > sk.contact_threshold_n
            sensor_fault = False
            for fault in disk_faults:
                if not fault.active_at(t_seen):
                    continue
                if fault.mode == "stuck_off":
                    contact_flag, force, proximity = False, 0.0, math.inf
                elif fault.mode == "stuck_on":
                    contact_flag, force, proximity = True, fault.stuck_force_n, 0.0
                else:
                    sensor_fault = True
            if transport.emit_skin(wire_id, contact_flag, proximity, force, sensor_fault):
                c.skin_sent += 1
