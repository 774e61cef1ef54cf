"""The simulated robot: segment dynamics behind the same wire protocols as the hardware.

``SimRobot`` runs a scenario (``scenario``) on the segment model (``crguard.segments``) and
talks only through ``transport``'s emitters and command receivers, with the hardware
encoders: one UDP string-encoder stream per segment, CAN motor-state frames per capstan and
CAN skin frames per disk. It obeys the supervisor's commands, so closed-loop behaviour can be
watched. Build, then run::

    robot = load_robot("configs/robots/reference.yaml")
    scenario = load_scenario("configs/scenarios/default.yaml")
    wiring = SimWiring.default_for(robot, strings_port=47801, command_bind_port=47802)
    with SimRobot(robot, scenario, wiring) as sim:      # start(): opens wires, starts threads
        sim.truth()                                     # ground truth, thread-safe
        sim.status()                                    # JSON-ready status
        sim.wait_finished(timeout_s=60.0)

or as a process: ``python -m crguard.drivers.sim.robot --scenario FILE --robot FILE ...``
(one JSON status line per second; see ``main``).

**Two clocks.** Physics runs in its own thread in fixed steps ``dt`` (scenario
``physics.dt_s``, default 1 ms; semi-implicit Euler by default, RK4 by config) as fast as it
can, but never ahead of ``max_realtime_factor`` × wall time. It does not take larger virtual
steps when it falls behind: physics time may lag wall time (``physics_lag_s``), and the
achieved ``realtime_factor`` (physics seconds per wall second) is in ``status()``. A second
thread emits sensor packets on the wall clock at ``sensors.rate_hz`` (default 1 kHz) from the
newest physics state, stamped with that state's physics time (the robot's sensor clock, µs):
when physics is slower than real time consecutive packets repeat a state and its timestamp
(zero-order hold), so a receiver differentiating must use the timestamps. The scenario
unfolds in physics time (contacts, trajectories, dropouts, skin faults).

**Plants.** ``"model"``: the full nonlinear dynamics, eager torch — tens of milliseconds per
two-segment step on a small CPU, so physics runs at a few percent of real time; ``"compiled"``:
the same model through the segments' compiled ``Evaluator`` (minutes of ``torch.compile`` at
build, then about twenty times faster); ``"momentum"`` / ``"momentum_compiled"``: the full
model in momentum form with one evaluation of the observers' own cycle terms per step
(``crguard.segments.simulate.MomentumPlant``; compiled: about 0.3 ms a step after a compile at
build, so real time at 1 kHz); ``"linearized"``: the model linearized about the start
pose, tens of microseconds per step, real time (wire, timing and command work, small
deflections only); or any ``PlantStepper``. Physics is deterministic for a scenario (fixed
steps, scripted inputs); the sensor noise and loss generators are seeded by ``seed``, but which
packet a loss hits depends on wall timing, so loss patterns repeat statistically, not exactly.

**Wiring** (``SimWiring``): each segment sends its four string counts to its own UDP target;
capstan ``j`` of a segment is a CAN motor axis; disk ``i`` of a segment is a CAN skin disk id.
``SimWiring.default_for`` matches the drivers' defaults on the reference robot: distal strings
to port 47801 (proximal 47811), commands in on 47802, proximal capstans on axes 0, 1 and distal
on 2, 3 (the motor driver's default axes 0–3), distal disks 1–6 on skin ids 0–5 (the skin
driver's default), proximal disks on 6–11.

**Sensor model.** String counts ``round((Δℓ + noise) / metres_per_count)`` with the robot
config's per-encoder ``metres_per_count`` (the string driver's default); motor counts
``round(θ / rad_per_count + noise)`` with ``rad_per_count = 2π / (counts_per_motor_rev · R_gh ·
R_gp)``; motor current ``τ / (k_t η R_gh R_gp) + noise`` — the actuation values of the robot
config, i.e. the motor driver's defaults (docs/robot.md). ``Δℓ`` and ``θ`` are the ideal readings
``A q`` of the segment's shape sensor (docs/model.md §3).

**Commands.**

- *Quick stop* (any reason code): **hold position**. When the stop reaches the physics loop
  (within one physics step) the capstan reference latches at ``θ + τ / kp`` — the measured
  capstan angle, offset so the PD keeps applying the torque it applied, so the load does not
  sag onto the controller — with zero reference rate, and the scripted trajectories stop; the
  PD's damping brings the capstan rates to zero while the robot keeps carrying its weight (a
  zero-torque stop would let a horizontal robot drop under gravity). Repeated stops change
  nothing; a stop during compliance ends it where it has yielded to. Motor frames report
  ``QUICK_STOP_ACTIVE`` from the first sensor cycle after the stop arrived. The stop latches
  until ``reset_stop()`` (the wire has no resume command).
- *Compliance mode*: an admittance ``M ẍ + D ẋ + K x = f`` along the commanded unit
  direction ``d`` (in the named segment's base frame; segment 1 = the robot config's first
  segment, 0 = the last; disk 0 = the end disk). The robot holds its reference and shifts it
  by ``x`` along ``d``: ``θ_ref = θ_hold + g x`` with ``g = P⁺ d``, ``P = R J_v S`` the
  disk's displacement per capstan radian through the quasi-static shape response
  ``S = K⁻¹ J_θᵀ (J_θ K⁻¹ J_θᵀ)⁻¹`` (the unactuated modes follow elastically), at the pose when
  compliance was enabled; two capstans reach a plane, so the yield is ``d`` projected on it.
  ``f`` is the robot's own force sensing (the skin's force channel): the scripted contact
  forces on that segment, rotated to the base frame with the disk frames of that pose and
  projected on ``d``. ``|x|`` is bounded by ``controller.compliance_max_displacement_m``.
  Leaving compliance keeps the yielded pose (the trajectory does not resume).
- *Heartbeat watchdog*: with ``heartbeat_timeout_s`` set, a quick stop when no command of any
  kind arrived for that long (wall clock, counted from ``start()``). Off by default.
"""

from __future__ import annotations

import bisect
import collections
import logging
import math
import sys
import threading
import time
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, NamedTuple

import numpy as np
import torch
from typing_extensions import Self

from crguard.segments import Contacts, Robot
from crguard.segments.chain import disk_arc_lengths
from crguard.segments.dynamics import Model
from crguard.segments.evaluator import Evaluator
from crguard.segments.simulate import MomentumPlant

from ..base import Clock, DriverConfigError, DriverError
from ..command_types import ComplianceMode, Heartbeat, QuickStop, ReceivedCommand
from ..protocol_can import CURRENT_LIMIT_A, MotorStatus
from ..protocol_udp import STRING_ENCODERS
from .plant import (
    CoupledPlant,
    EvaluatorForward,
    ForwardDynamics,
    LinearizedPlant,
    ModelPlant,
    PlantStepper,
    rest_pose,
)
from .scenario import Scenario
from .transport import SimTransport, SimTransportConfig, UdpStringEmitter
from .truth import ContactTruth, PastState, SimTruth
from .wiring import SimWiring

__all__ = ["ContactTruth", "PastState", "SimRobot", "SimRobotError", "SimTruth", "SimWiring"]

logger = logging.getLogger(__name__)

_I32 = 2**31 - 1
HISTORY_STEPS = 8192
"""Physics states kept for ``truth_at`` (8 s at 1 ms steps)."""


class SimRobotError(DriverError):
    """The simulated robot could not be built or its physics failed (the message says why)."""


class _State(NamedTuple):
    """What the physics thread publishes each step (read atomically by reference)."""

    step: int
    t_s: float
    q: np.ndarray  # (P, n)
    qd: np.ndarray  # (P, n)
    tau: np.ndarray  # (P, 2)
    theta: np.ndarray  # (P, 2)
    theta_dot: np.ndarray  # (P, 2)
    saturated: np.ndarray  # (P, 2) bool
    contacts: tuple[ContactTruth, ...]
    stopped: bool
    compliant: bool


@dataclass
class _Compliance:
    segment: int
    direction: np.ndarray  # (3,) unit, segment base frame
    gain_rad_per_m: np.ndarray  # (2,) capstan shift per metre along direction
    disk_rotations: np.ndarray  # (D, 3, 3) disk frames at enable time
    mass_kg: float
    damping_ns_per_m: float
    stiffness_n_per_m: float
    x_m: float = 0.0
    v_m_per_s: float = 0.0


@dataclass
class _EmitCounters:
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


class SimRobot:
    """A scenario on the segment model behind the hardware wire protocols (module docstring).

    robot: the built segment model; scenario: what happens; wiring: which wires; plant:
    ``"model"`` (full nonlinear dynamics, eager torch, default), ``"compiled"`` (the same
    through ``crguard.segments.evaluator.Evaluator`` compiled with ``torch.compile``: minutes
    to build, then about 20× faster per step), ``"linearized"`` (about the start pose, fast)
    or any ``PlantStepper``; forward: a ``forward_dynamics``-compatible evaluator for the
    ``"model"`` plant; clock: monotonic seconds; gil_switch_interval_s: when set,
    ``sys.setswitchinterval`` while running (restored by ``stop()``). The physics thread is
    Python-heavy (torch dispatch): with CPython's default 5 ms switch interval the 1 kHz sensor
    thread, which gives the GIL up at every socket send, may wait up to 5 ms to get it back.
    It is process-wide, hence opt-in here; ``main()`` sets 0.5 ms in its own process.
    """

    def __init__(
        self,
        robot: Robot,
        scenario: Scenario,
        wiring: SimWiring,
        plant: PlantStepper | str = "model",
        forward: ForwardDynamics | None = None,
        clock: Clock = time.monotonic,
        gil_switch_interval_s: float | None = None,
    ) -> None:
        scenario.check_against(robot)
        if gil_switch_interval_s is not None and not gil_switch_interval_s > 0.0:
            raise DriverConfigError("gil_switch_interval_s must be > 0")
        self._gil_switch_interval_s = gil_switch_interval_s
        self._saved_switch_interval: float | None = None
        self.robot = robot
        self.scenario = scenario
        self.wiring = wiring
        self._clock = clock
        self.names = list(robot.segments)
        for section, mapping in (("strings", wiring.strings), ("motor_axes", wiring.motor_axes),
                                 ("skin_disks", wiring.skin_disks)):
            for name in mapping:
                if name not in robot.segments:
                    raise DriverConfigError(f"wiring.{section}: no segment {name!r}; the robot "
                                            f"has {self.names}")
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
        try:
            self.params = robot.stacked_params(self.names)
        except ValueError as exc:
            raise SimRobotError(f"segments cannot be simulated in one batch: {exc}") from exc
        segs = [robot.segments[n] for n in self.names]
        self._n_seg = len(segs)
        dtype = self.params.stiffness.dtype
        self._capstan_jac = self.params.capstan_jac.cpu().numpy().copy()  # (P, 2, n)
        self._sensing = [s.sensor.matrix for s in segs]  # (n_strings + 2, n) each
        self._n_strings = [s.sensor.n_strings for s in segs]
        # fault bits of the packet slots a segment with fewer than four strings leaves empty
        self._missing_strings = [((1 << STRING_ENCODERS) - 1) & ~((1 << n) - 1)
                                 for n in self._n_strings]
        self._metres_per_count = [np.array([e.metres_per_count for e in s.config.string_encoders])
                                  for s in segs]
        act = [s.config.actuation for s in segs]
        self._torque_limit = np.array([[a.torque_limit_nm] * 2 for a in act])
        self._rad_per_count = np.array([
            2.0 * math.pi / (a.encoder_counts_per_motor_rev * a.gearhead_ratio
                             * a.pinion_gear_ratio) for a in act])
        self._nm_per_a = np.array([a.torque_constant_nm_per_a * a.efficiency * a.gearhead_ratio
                                   * a.pinion_gear_ratio for a in act])
        self._disk_s = [np.array([d.s_m for d in s.config.disks]) for s in segs]
        self._gravity = (None if scenario.physics.gravity
                         else torch.zeros_like(self.params.gravity_base))
        self._commands = [scenario.capstan_commands(n) for n in self.names]

        # contacts: fixed (P, C) layout, wrenches refreshed in place each step
        per_seg: list[list[int]] = [[] for _ in segs]
        for i, c in enumerate(scenario.contacts):
            per_seg[self.names.index(c.segment)].append(i)
        self._contact_slots = per_seg
        n_slots = max((len(x) for x in per_seg), default=0)
        self._contact_tensors: Contacts | None = None
        self._wrench_np = np.zeros((self._n_seg, max(n_slots, 1), 6))
        if n_slots:
            s = np.zeros((self._n_seg, n_slots))
            for k, slots in enumerate(per_seg):
                s[k, :] = self._disk_s[k][-1]
                for j, ci in enumerate(slots):
                    s[k, j] = self._disk_s[k][scenario.contacts[ci].disk - 1]
            device = self.params.stiffness.device
            self._contact_tensors = Contacts(
                torch.as_tensor(s, dtype=dtype, device=device),
                torch.zeros(self._wrench_np.shape, dtype=dtype, device=device))

        # The mechanism: one coupled chain when the robot says its segments are coupled
        # (the child rides on the parent's end disk), else every segment on its own base.
        # (the adapter maps rows ↔ chain; its `inner` plant is built below)
        try:
            self.chain = (CoupledPlant.for_robot(robot, self.names)
                          if scenario.physics.coupled else None)
        except ValueError as exc:
            raise SimRobotError(f"{exc} (or physics.coupled: false)") from exc
        model: Model = self.params if self.chain is None else self.chain.chain
        gravity = self._gravity
        if self.chain is not None and gravity is not None:
            gravity = gravity[:1]
        self.model = model
        n_model = 1 if self.chain is not None else self._n_seg

        # start pose
        q0 = torch.zeros(self._n_seg, self.params.n_coords, dtype=dtype)
        if scenario.physics.start == "equilibrium":
            self._update_contacts(0.0)
            try:
                q0 = rest_pose(self.params, self._torque_at_rest, self._contact_tensors,
                               self._gravity, self.chain)
            except RuntimeError as exc:
                raise SimRobotError(f"scenario {scenario.name!r}: {exc}") from exc
        self.q0 = q0
        q0_model = q0 if self.chain is None else self.chain.to_chain(q0)
        if isinstance(plant, str):
            if plant == "model":
                plant = ModelPlant(model, scenario.physics.integrator,
                                   scenario.physics.with_friction, gravity, forward)
            elif plant == "compiled":
                plant = ModelPlant(model, scenario.physics.integrator,
                                   scenario.physics.with_friction, gravity,
                                   EvaluatorForward(Evaluator(
                                       model, n_model, compile=True, forward=True,
                                       with_friction=scenario.physics.with_friction)))
                # compile now, in the plant's own calling mode (no_grad; a grad-mode warm-up
                # would be recompiled at the first physics step)
                plant(q0_model, torch.zeros_like(q0_model),
                      torch.zeros(n_model, int(model.capstan_jac.shape[-2]), dtype=dtype,
                                  device=q0.device), None, 0.0)
            elif plant in ("momentum", "momentum_compiled"):
                # the observers' own cycle terms, one evaluation per step (segments.simulate);
                # compiled: built (and compiled) here, before the robot reports ready
                plant = MomentumPlant(model, n_model,
                                      compile=plant == "momentum_compiled",
                                      with_friction=scenario.physics.with_friction,
                                      gravity_base=gravity)
            elif plant == "linearized":
                disk_s = disk_arc_lengths(model).expand(n_model, -1).contiguous()
                plant = LinearizedPlant(model, q0_model, disk_s, gravity,
                                        with_friction=scenario.physics.with_friction)
            else:
                raise DriverConfigError(f"plant must be 'model', 'compiled', 'momentum', "
                                        f"'momentum_compiled', 'linearized' or a "
                                        f"callable, got {plant!r}")
            if self.chain is not None:
                self.chain.inner = plant
                plant = self.chain
        self.plant: PlantStepper = plant

        self._rng_noise = np.random.default_rng(np.random.SeedSequence([scenario.seed, 1]))
        self._rng_loss = np.random.default_rng(np.random.SeedSequence([scenario.seed, 2]))
        self._skin_every = max(1, round(scenario.sensors.rate_hz / scenario.skin.rate_hz))
        self._motor_wiring = [(self.names.index(n), axes) for n, axes in wiring.motor_axes.items()]
        self._skin_wiring = [
            (wire_id,
             tuple(c for c in scenario.contacts if c.segment == n and c.disk == i + 1),
             tuple(f for f in scenario.skin.faults if f.segment == n and f.disk == i + 1))
            for n, ids in wiring.skin_disks.items() for i, wire_id in enumerate(ids)
        ]
        self._lock = threading.Lock()
        self._inbox: collections.deque[tuple[str, Any]] = collections.deque()
        self._history: collections.deque[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = (
            collections.deque(maxlen=HISTORY_STEPS))
        self._started_once = False
        self._reset_runtime()

    # -- lifecycle -----------------------------------------------------------------------------
    def _reset_runtime(self) -> None:
        self._stop_event = threading.Event()
        self._finished = threading.Event()
        self._threads: list[threading.Thread] = []
        self._error: BaseException | None = None
        self._stopped = False
        self._stop_cause = ""
        self._hold: np.ndarray | None = None
        self._compliance: _Compliance | None = None
        self._counters = _EmitCounters()
        self._t_start = math.nan
        self._strings_seq = [0] * self._n_seg
        self._transport: SimTransport | None = None
        self._string_emitters: dict[int, UdpStringEmitter] = {}
        q = self.q0.cpu().numpy().copy()
        zeros = np.zeros((self._n_seg, 2))
        theta = np.einsum("pij,pj->pi", self._capstan_jac, q)
        self._latest = _State(0, 0.0, q, np.zeros_like(q), self._torque_at_rest(
            theta, np.arange(self._n_seg)), theta, zeros, zeros.astype(bool),
            self._contact_truth(0.0), False, False)
        self._history.clear()
        self._history.append((0.0, q, np.zeros_like(q), self._latest.tau))

    @property
    def running(self) -> bool:
        return bool(self._threads)

    def start(self) -> Self:
        """Open the wires and start the physics and sensor threads."""
        if self._threads:
            raise SimRobotError("SimRobot is already running")
        if self._started_once:  # ran before: start again from the scenario's beginning
            self._reset_runtime()
        self._started_once = True
        w = self.wiring
        transport = SimTransport(SimTransportConfig(
            strings=None, can=w.can, command_bind_host=w.command_bind_host,
            command_bind_port=w.command_bind_port), self._clock)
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
        self._transport = transport
        self._string_emitters = emitters
        if self._gil_switch_interval_s is not None:
            self._saved_switch_interval = sys.getswitchinterval()
            sys.setswitchinterval(self._gil_switch_interval_s)
        self._t_start = self._clock()
        self._threads = [
            threading.Thread(target=self._guard, args=(self._physics_loop,),
                             name="simrobot-physics", daemon=True),
            threading.Thread(target=self._guard, args=(self._io_loop,),
                             name="simrobot-sensors", daemon=True),
        ]
        for t in self._threads:
            t.start()
        return self

    def stop(self, join_timeout_s: float = 10.0) -> None:
        """Stop both threads and close the wires (idempotent)."""
        self._stop_event.set()
        for t in self._threads:
            t.join(join_timeout_s)
            if t.is_alive():
                logger.error("simrobot thread %s did not stop within %.1f s", t.name,
                             join_timeout_s)
        self._threads = []
        for e in self._string_emitters.values():
            e.close()
        self._string_emitters = {}
        if self._transport is not None:
            self._transport.close()
            self._transport = None
        if self._saved_switch_interval is not None:
            sys.setswitchinterval(self._saved_switch_interval)
            self._saved_switch_interval = None

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    def wait_finished(self, timeout_s: float | None = None) -> bool:
        """Wait until physics reached ``duration_s``; raises if a thread failed."""
        done = self._finished.wait(timeout_s)
        if self._error is not None:
            raise SimRobotError(f"simulated robot failed: {self._error!r}") from self._error
        return done

    @property
    def error(self) -> BaseException | None:
        return self._error

    def _guard(self, loop: Any) -> None:
        try:
            loop()
        except BaseException as exc:  # a dead thread must not look like a quiet robot
            logger.exception("simrobot thread failed")
            self._error = exc
            self._stop_event.set()
            self._finished.set()

    # -- observers (thread-safe) ---------------------------------------------------------------
    def truth(self) -> SimTruth:
        """Ground truth at the newest physics state."""
        s = self._latest
        names = self.names
        return SimTruth(
            step=s.step, t_s=s.t_s,
            q={n: s.q[k].copy() for k, n in enumerate(names)},
            qd={n: s.qd[k].copy() for k, n in enumerate(names)},
            tau_nm={n: s.tau[k].copy() for k, n in enumerate(names)},
            capstan_angle_rad={n: s.theta[k].copy() for k, n in enumerate(names)},
            capstan_rate_rad_per_s={n: s.theta_dot[k].copy() for k, n in enumerate(names)},
            contacts=s.contacts, stopped=self._stopped, stop_cause=self._stop_cause,
            compliant=s.compliant, finished=self._finished.is_set(),
        )

    def truth_at(self, t_s: float) -> PastState | None:
        """The physics state at time ``t_s`` (within 1 µs; e.g. a packet's sensor time), if it
        is among the last ``HISTORY_STEPS`` states, else None."""
        with self._lock:
            times = [h[0] for h in self._history]
            i = bisect.bisect_left(times, t_s - 1e-6)
            if i >= len(times) or abs(times[i] - t_s) > 1e-6:
                return None
            t, q, qd, tau = self._history[i]
        names = self.names
        return PastState(t, {n: q[k].copy() for k, n in enumerate(names)},
                         {n: qd[k].copy() for k, n in enumerate(names)},
                         {n: tau[k].copy() for k, n in enumerate(names)})

    def status(self) -> dict[str, Any]:
        """Timing, state and counters as a JSON-ready dict."""
        s = self._latest
        wall = self._clock() - self._t_start if self._t_start == self._t_start else 0.0
        target = self.scenario.physics.max_realtime_factor
        c = self._counters
        out: dict[str, Any] = {
            "scenario": self.scenario.name,
            "t_physics_s": round(s.t_s, 6),
            "wall_s": round(wall, 6),
            "steps": s.step,
            "realtime_factor": round(s.t_s / wall, 6) if wall > 0 else None,
            "physics_lag_s": round(max(0.0, wall * target - s.t_s), 6),
            "stopped": self._stopped,
            "stop_cause": self._stop_cause,
            "compliant": s.compliant,
            "finished": self._finished.is_set(),
            "error": repr(self._error) if self._error is not None else None,
            "emitted": {
                "strings": c.strings_sent, "strings_lost": c.strings_lost,
                "motor": c.motor_sent, "motor_lost": c.motor_lost,
                "skin": c.skin_sent, "skin_lost": c.skin_lost,
                "io_cycles": c.io_cycles, "io_overruns": c.io_overruns,
            },
            "commands": dict(c.commands),
        }
        if self._transport is not None:
            out["transport"] = {k: v.as_dict() for k, v in self._transport.part_counters().items()}
        return out

    @property
    def command_port(self) -> int | None:
        """Bound UDP command port (needs the robot running with a command port)."""
        t = self._transport
        if t is None or t.udp_commands is None:
            return None
        return t.udp_commands.bound_address[1]

    def reset_stop(self) -> None:
        """Clear a latched quick stop (operator action); the robot keeps holding its pose."""
        self._inbox.append(("reset_stop", None))

    # -- controller ----------------------------------------------------------------------------
    def _reference(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Scripted (θ_ref, θ̇_ref, τ_direct, is_position) per segment and capstan."""
        p = self._n_seg
        ref, rate, tau = np.zeros((p, 2)), np.zeros((p, 2)), np.zeros((p, 2))
        is_pos = np.zeros((p, 2), dtype=bool)
        for k, pair in enumerate(self._commands):
            for j, cmd in enumerate(pair):
                if cmd.angle_deg is not None:
                    is_pos[k, j] = True
                    ref[k, j] = math.radians(cmd.angle_deg.value_at(t_s))
                    rate[k, j] = math.radians(cmd.angle_deg.rate_at(t_s))
                elif cmd.torque_nm is not None:
                    tau[k, j] = cmd.torque_nm.value_at(t_s)
        return ref, rate, tau, is_pos

    def _pd(self, ref: np.ndarray, rate: np.ndarray, theta: np.ndarray, theta_dot: np.ndarray
            ) -> np.ndarray:
        c = self.scenario.controller
        return c.kp_nm_per_rad * (ref - theta) + c.kd_nm_s_per_rad * (rate - theta_dot)

    def _torque_at_rest(self, theta: np.ndarray, rows: np.ndarray) -> np.ndarray:
        ref, _, tau, is_pos = self._reference(0.0)
        pd = self._pd(ref[rows], np.zeros_like(theta), theta, np.zeros_like(theta))
        out = np.where(is_pos[rows], pd, tau[rows])
        lim = self._torque_limit[rows]
        return np.clip(out, -lim, lim)

    def _update_contacts(self, t_s: float) -> None:
        """Scripted contact wrenches at ``t_s`` into the plant's contact tensors."""
        if self._contact_tensors is None:
            return
        w = self._wrench_np
        for k, slots in enumerate(self._contact_slots):
            for j, ci in enumerate(slots):
                fx, fy = self.scenario.contacts[ci].force_at(t_s)
                w[k, j, 0] = fx
                w[k, j, 1] = fy
        self._contact_tensors.wrench.copy_(torch.from_numpy(w))

    def _contact_truth(self, t_s: float) -> tuple[ContactTruth, ...]:
        out = []
        for c in self.scenario.contacts:
            f = c.force_at(t_s)
            if f != (0.0, 0.0):
                k = self.names.index(c.segment)
                out.append(ContactTruth(c.segment, c.disk, float(self._disk_s[k][c.disk - 1]), f))
        return tuple(out)

    def _apply_inbox(self, state: _State, ref: np.ndarray, is_pos: np.ndarray) -> None:
        """Commands the sensor thread received, applied at the start of a physics step."""
        while self._inbox:
            kind, payload = self._inbox.popleft()
            if kind == "stop":
                comp = self._compliance
                if comp is not None and self._hold is not None:  # end compliance where it is
                    self._hold[comp.segment] += comp.gain_rad_per_m * comp.x_m
                    self._compliance = None
                elif self._hold is None:
                    # keep the torque it applies now: a hold at θ alone would drop the load
                    # (gravity, contact) for an instant and sag by τ / kp before the PD recovers
                    kp = self.scenario.controller.kp_nm_per_rad
                    self._hold = state.theta + state.tau / kp
                # already holding: repeated stops change nothing (no creep under load)
            elif kind == "reset_stop":
                self._stopped = False
                self._stop_cause = ""
            elif kind == "compliance":
                self._set_compliance(payload, state, np.where(is_pos, ref, state.theta))

    def _set_compliance(self, cmd: ComplianceMode, state: _State, hold: np.ndarray) -> None:
        """``hold``: where to hold if not yet holding (scripted reference of position capstans,
        measured angle of torque-driven ones)."""
        comp = self._compliance
        if comp is not None and self._hold is not None:  # keep the yield reached so far
            self._hold[comp.segment] += comp.gain_rad_per_m * comp.x_m
        self._compliance = None
        if not cmd.enable:
            return
        if self._hold is None:
            self._hold = hold.copy()
        k = self._n_seg - 1 if cmd.segment == 0 else cmd.segment - 1
        if k >= self._n_seg:
            logger.warning("compliance command for segment %d ignored: the robot has %d",
                           cmd.segment, self._n_seg)
            return
        seg = self.robot.segments[self.names[k]]
        n_disks = len(self._disk_s[k])
        disk = n_disks if cmd.disk == 0 else min(cmd.disk, n_disks)
        q = torch.as_tensor(state.q[k:k + 1], dtype=self.params.stiffness.dtype)
        s_all = torch.as_tensor(self._disk_s[k], dtype=q.dtype)
        frames = seg.frames_at(q, s_all)
        rot = frames.rotation[0].cpu().numpy()  # (D, 3, 3)
        jac = seg.body_jacobian(q, float(self._disk_s[k][disk - 1]))[0, 0].cpu().numpy()
        jv_base = rot[disk - 1] @ jac[:3]  # (3, n): ∂p/∂q = R J_v
        # quasi-static response of the shape to a capstan shift δθ: the stiffness-weighted
        # δq = K⁻¹ J_θᵀ (J_θ K⁻¹ J_θᵀ)⁻¹ δθ (the unactuated modes follow by elasticity)
        jt = self._capstan_jac[k]
        k_inv_jt = np.linalg.solve(self.params.stiffness[k].cpu().numpy(), jt.T)
        response = k_inv_jt @ np.linalg.inv(jt @ k_inv_jt)  # (n, 2)
        disk_motion = jv_base @ response  # (3, 2): disk displacement per capstan rad
        d = np.asarray(cmd.direction, dtype=float)
        d = d / np.linalg.norm(d)
        gain = np.linalg.pinv(disk_motion) @ d  # rad per metre along d (least squares)
        self._compliance = _Compliance(k, d, gain, rot, cmd.virtual_mass_kg,
                                       cmd.damping_ns_per_m, cmd.stiffness_n_per_m)

    def _compliance_step(self, comp: _Compliance, t_s: float, dt: float) -> None:
        f_base = np.zeros(3)
        for ci in self._contact_slots[comp.segment]:
            c = self.scenario.contacts[ci]
            fx, fy = c.force_at(t_s)
            f_base += comp.disk_rotations[c.disk - 1] @ np.array([fx, fy, 0.0])
        f = float(f_base @ comp.direction)
        m, d, k = comp.mass_kg, comp.damping_ns_per_m, comp.stiffness_n_per_m
        if m > 0.0:
            comp.v_m_per_s += dt * (f - d * comp.v_m_per_s - k * comp.x_m) / m
            comp.x_m += dt * comp.v_m_per_s
        elif d > 0.0:
            comp.v_m_per_s = (f - k * comp.x_m) / d
            comp.x_m += dt * comp.v_m_per_s
        elif k > 0.0:
            comp.x_m, comp.v_m_per_s = f / k, 0.0
        limit = self.scenario.controller.compliance_max_displacement_m
        if abs(comp.x_m) >= limit:
            comp.x_m = math.copysign(limit, comp.x_m)
            comp.v_m_per_s = 0.0

    # -- physics thread ------------------------------------------------------------------------
    def _physics_loop(self) -> None:
        sc = self.scenario
        dt = sc.physics.dt_s
        rtf = sc.physics.max_realtime_factor
        dtype = self.params.stiffness.dtype
        state = self._latest
        device = self.params.stiffness.device
        q = torch.as_tensor(state.q, dtype=dtype, device=device).clone()
        qd = torch.as_tensor(state.qd, dtype=dtype, device=device).clone()
        jt = self._capstan_jac
        step = 0
        stop = self._stop_event
        while not stop.is_set():
            t = step * dt
            if sc.duration_s > 0.0 and t >= sc.duration_s - 1e-12:
                self._finished.set()
                return
            ahead = (t + dt) / rtf - (self._clock() - self._t_start)
            if ahead > 0.0 and stop.wait(ahead):
                return
            ref, rate, tau_direct, is_pos = self._reference(t)
            self._apply_inbox(state, ref, is_pos)
            comp = self._compliance
            if self._hold is not None:
                ref, rate = self._hold.copy(), np.zeros_like(rate)
                is_pos = np.ones_like(is_pos)
                if comp is not None:
                    self._compliance_step(comp, t, dt)
                    ref[comp.segment] += comp.gain_rad_per_m * comp.x_m
                    rate[comp.segment] = comp.gain_rad_per_m * comp.v_m_per_s
            tau = np.where(is_pos, self._pd(ref, rate, state.theta, state.theta_dot),
                           tau_direct)
            lim = self._torque_limit
            saturated = np.abs(tau) >= lim
            tau = np.clip(tau, -lim, lim)
            self._update_contacts(t)
            contacts = self._contact_tensors if self._wrench_np.any() else None
            tau_t = torch.from_numpy(tau).to(dtype=dtype, device=device)
            q, qd = self.plant(q, qd, tau_t, contacts, dt)
            if not (bool(torch.isfinite(q).all()) and bool(torch.isfinite(qd).all())):
                raise SimRobotError(f"physics diverged at t = {t + dt:.4f} s (non-finite "
                                    f"state); reduce physics.dt_s or use rk4")
            step += 1
            qn = q.cpu().numpy().copy()
            qdn = qd.cpu().numpy().copy()
            t_new = step * dt
            state = _State(step, t_new, qn, qdn, tau, np.einsum("pij,pj->pi", jt, qn),
                           np.einsum("pij,pj->pi", jt, qdn), saturated,
                           self._contact_truth(t_new), self._stopped, comp is not None)
            with self._lock:
                self._history.append((t_new, qn, qdn, tau))
            self._latest = state

    # -- sensor thread -------------------------------------------------------------------------
    def _request_stop(self, cause: str) -> None:
        if not self._stopped:
            self._stopped = True
            self._stop_cause = cause
        self._inbox.append(("stop", None))

    def _handle(self, received: ReceivedCommand) -> None:
        cmd = received.command
        self._counters.commands[type(cmd).__name__] += 1
        if isinstance(cmd, QuickStop):
            self._request_stop(f"quick_stop:{int(cmd.reason)}")
        elif isinstance(cmd, ComplianceMode):
            self._inbox.append(("compliance", cmd))
        elif isinstance(cmd, Heartbeat):
            pass  # its arrival is what the watchdog watches

    def _io_loop(self) -> None:
        sc = self.scenario
        period = 1.0 / sc.sensors.rate_hz
        transport = self._transport
        if transport is None:  # pragma: no cover - start() sets it
            raise SimRobotError("transport missing")
        has_commands = transport.udp_commands is not None or transport.can is not None
        next_tick = self._clock()
        stop = self._stop_event
        cycle = 0
        while not stop.is_set():
            now = self._clock()
            if has_commands:
                for received in transport.poll_commands(now):
                    self._handle(received)
            timeout = sc.heartbeat_timeout_s
            if timeout is not None and not self._stopped:
                age = min(transport.command_age_s(now), now - self._t_start)
                if age > timeout:
                    self._request_stop("heartbeat_timeout")
            self._emit(self._latest, cycle)
            cycle += 1
            self._counters.io_cycles = cycle
            next_tick += period
            delay = next_tick - self._clock()
            if delay < -period:
                self._counters.io_overruns += 1
                next_tick = self._clock()
            elif delay > 0.0 and stop.wait(delay):
                return

    def _emit(self, s: _State, cycle: int) -> None:
        sc = self.scenario
        noise = sc.sensors.noise
        rng, loss = self._rng_noise, self._rng_loss
        c = self._counters
        t_us = int(round(s.t_s * 1e6))
        strings_fault = sc.streams.strings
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
        transport = self._transport
        if transport is None or transport.can is None:
            return
        motor_fault = sc.streams.motor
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
            MotorStatus.QUICK_STOP_ACTIVE if self._stopped else MotorStatus.NONE)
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
        if sc.skin.enabled and cycle % self._skin_every == 0:
            self._emit_skin(transport, s)

    def _emit_skin(self, transport: SimTransport, s: _State) -> None:
        sk = self.scenario.skin
        faults = self.scenario.streams.skin
        loss = self._rng_loss
        c = self._counters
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


# -- process entry point ---------------------------------------------------------------------
if __name__ == "__main__":  # python -m crguard.drivers.sim.robot (the CLI: drivers/sim/cli.py)
    from crguard.drivers.sim.cli import main

    raise SystemExit(main())
