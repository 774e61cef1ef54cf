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

**Plants.** ``"model"``: the full nonlinear dynamics, eager torch — bound by operator-call
overhead, so physics runs far slower than real time; ``"compiled"``: the same model through the
segments' compiled ``Evaluator`` (minutes of ``torch.compile`` at build, then an order of
magnitude faster); ``"momentum"`` / ``"momentum_compiled"``: the full model in momentum form
with one evaluation of the observers' own cycle terms per step
(``crguard.segments.simulate.MomentumPlant``; compiled: fast enough for real time at 1 kHz
after a compile at build); ``"linearized"``: the model linearized about the start pose, cheap
enough per step for real time (wire, timing and command work, small deflections only;
docs/performance.md, "Simulated robot", has the figures); or any ``PlantStepper``. Physics is
deterministic for a scenario (fixed steps, scripted inputs); the sensor noise and loss
generators are seeded by ``seed``, but which packet a loss hits depends on wall timing, so loss
patterns repeat statistically, not exactly.

**Wiring** (``SimWiring``): each segment sends its four string counts to its own UDP target;
capstan ``j`` of a segment is a CAN motor axis; disk ``i`` of a segment is a CAN skin disk id.
``SimWiring.default_for`` matches the drivers' defaults on the reference robot: distal strings
to port 47801 (proximal 47811), commands in on 47802, proximal capstans on axes 0, 1 and distal
on 2, 3 (the motor driver's default axes 0–3), distal disks 1–6 on skin ids 0–5 (the skin
driver's default), proximal disks on 6–11.

**Sensor model** (``emitter``): string counts, motor counts and motor current from the ideal
shape-sensor readings, with the robot config's encoder and actuation values (the drivers'
defaults) and the scenario's noise.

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
- *Compliance mode* (``compliance``): an admittance ``M ẍ + D ẋ + K x = f`` along the
  commanded unit direction ``d`` (in the named segment's base frame; segment 1 = the robot
  config's first segment, 0 = the last; disk 0 = the end disk). The robot holds its reference
  and shifts it by ``x`` along ``d``; two capstans reach a plane, so the yield is ``d``
  projected on it. ``f`` is the robot's own force sensing (the skin's force channel): the
  scripted contact forces on that segment, projected on ``d``. ``|x|`` is bounded by
  ``controller.compliance_max_displacement_m``. Leaving compliance keeps the yielded pose (the
  trajectory does not resume).
- *Heartbeat watchdog*: with ``heartbeat_timeout_s`` set, a quick stop when no command of any
  kind arrived for that long (wall clock, counted from ``start()``). Off by default.
"""


from __future__ import annotations

import logging
import math
import sys
import threading
import time
from types import TracebackType
from typing import Any

import numpy as np
import torch
from typing_extensions import Self

from crguard.configs.realtime import name_os_thread
from crguard.segments import Contacts, Robot
from crguard.segments.dynamics import Model

from ..base import Clock, DriverConfigError, DriverError
from .build import build_plant, contact_layout
from .compliance import HoldControl
from .emitter import CommandInbox, SensorEmitter, check_wiring
from .plant import CoupledPlant, ForwardDynamics, PlantStepper, rest_pose
from .scenario import Scenario
from .truth import ContactTruth, PastState, PhysicsState, SimTruth, StateHistory
from .wiring import SimWiring

__all__ = ["ContactTruth", "PastState", "SimRobot", "SimRobotError", "SimTruth", "SimWiring"]

logger = logging.getLogger(__name__)

HISTORY_STEPS = 8192
"""Physics states kept for ``truth_at`` (8 s at 1 ms steps)."""


class SimRobotError(DriverError):
    """The simulated robot could not be built or its physics failed (the message says why)."""


class SimRobot:
    """A scenario on the segment model behind the hardware wire protocols (module docstring).

    robot: the built segment model; scenario: what happens; wiring: which wires; plant:
    ``"model"`` (full nonlinear dynamics, eager torch, default), ``"compiled"`` (the same
    through ``crguard.segments.evaluator.Evaluator`` compiled with ``torch.compile``: minutes
    to build, then an order of magnitude faster per step), ``"linearized"`` (about the start
    pose, fast) or any ``PlantStepper``; forward: a ``forward_dynamics``-compatible evaluator
    for the ``"model"`` plant; clock: monotonic seconds; gil_switch_interval_s: when set,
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
        check_wiring(robot, wiring)
        self._build_segments()
        self._contact_tensors: Contacts | None
        self._contact_slots, self._contact_tensors, self._wrench_np = contact_layout(
            scenario.contacts, self.names, self._disk_s, self.params.stiffness.dtype,
            self.params.stiffness.device)
        gravity, n_model = self._build_mechanism()
        self.q0 = self._start_pose()
        self.plant: PlantStepper = (
            plant if not isinstance(plant, str) else build_plant(
                plant, self.model, self.chain, self.q0, gravity, n_model, scenario.physics,
                forward, self.params.stiffness.dtype))
        self._inbox = CommandInbox()
        self._hold_control = HoldControl(robot, self.names, self.params, self._capstan_jac,
                                         self._disk_s, self._contact_slots, scenario)
        self._emitter = SensorEmitter(robot, self.names, scenario, wiring, self._inbox, clock)
        self._history = StateHistory(HISTORY_STEPS)
        self._started_once = False
        self._reset_runtime()

    # -- build ---------------------------------------------------------------------------------
    def _build_segments(self) -> None:
        """The stacked segment parameters and the per-row values the controller reads."""
        try:
            self.params = self.robot.stacked_params(self.names)
        except ValueError as exc:
            raise SimRobotError(f"segments cannot be simulated in one batch: {exc}") from exc
        segs = [self.robot.segments[n] for n in self.names]
        self._n_seg = len(segs)
        self._capstan_jac = self.params.capstan_jac.cpu().numpy().copy()  # (P, 2, n)
        self._torque_limit = np.array([[s.config.actuation.torque_limit_nm] * 2 for s in segs])
        self._disk_s = [np.array([d.s_m for d in s.config.disks]) for s in segs]
        self._gravity = (None if self.scenario.physics.gravity
                         else torch.zeros_like(self.params.gravity_base))
        self._commands = [self.scenario.capstan_commands(n) for n in self.names]

    def _build_mechanism(self) -> tuple[torch.Tensor | None, int]:
        """``chain`` and ``model``: one coupled chain when the robot says its segments are
        coupled (the child rides on the parent's end disk), else every segment on its own base
        (the adapter maps rows ↔ chain; its ``inner`` plant is ``build_plant``'s).
        Returns the model's gravity override and its batch rows."""
        try:
            self.chain = (CoupledPlant.for_robot(self.robot, self.names)
                          if self.scenario.physics.coupled else None)
        except ValueError as exc:
            raise SimRobotError(f"{exc} (or physics.coupled: false)") from exc
        model: Model = self.params if self.chain is None else self.chain.chain
        gravity = self._gravity
        if self.chain is not None and gravity is not None:
            gravity = gravity[:1]
        self.model = model
        return gravity, 1 if self.chain is not None else self._n_seg

    def _start_pose(self) -> torch.Tensor:
        """The start pose (P, n): straight, or the scenario's static equilibrium."""
        q0 = torch.zeros(self._n_seg, self.params.n_coords, dtype=self.params.stiffness.dtype)
        if self.scenario.physics.start == "equilibrium":
            self._update_contacts(0.0)
            try:
                q0 = rest_pose(self.params, self._torque_at_rest, self._contact_tensors,
                               self._gravity, self.chain)
            except RuntimeError as exc:
                raise SimRobotError(f"scenario {self.scenario.name!r}: {exc}") from exc
        return q0

    # -- lifecycle -----------------------------------------------------------------------------
    def _reset_runtime(self) -> None:
        self._stop_event = threading.Event()
        self._finished = threading.Event()
        self._threads: list[threading.Thread] = []
        # torch's intra-op thread count as the builder set it: OpenMP keeps it per thread, so
        # the physics thread sets it again for itself (_physics_loop)
        self._torch_threads = torch.get_num_threads()
        self._error: BaseException | None = None
        self._inbox.clear_stop()
        self._hold_control.reset()
        self._emitter.reset()
        self._t_start = math.nan
        q = self.q0.cpu().numpy().copy()
        zeros = np.zeros((self._n_seg, 2))
        theta = np.einsum("pij,pj->pi", self._capstan_jac, q)
        self._latest = PhysicsState(0, 0.0, q, np.zeros_like(q), self._torque_at_rest(
            theta, np.arange(self._n_seg)), theta, zeros, zeros.astype(bool),
            self._contact_truth(0.0), False, False)
        self._history.restart(0.0, q, np.zeros_like(q), self._latest.tau)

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
        self._emitter.open()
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
        self._emitter.close()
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
        name_os_thread(threading.current_thread().name)  # top -H, per-thread CPU counters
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
            contacts=s.contacts, stopped=self._inbox.stopped, stop_cause=self._inbox.stop_cause,
            compliant=s.compliant, finished=self._finished.is_set(),
        )

    def truth_at(self, t_s: float) -> PastState | None:
        """The physics state at time ``t_s`` (within 1 µs; e.g. a packet's sensor time), if it
        is among the last ``HISTORY_STEPS`` states, else None."""
        return self._history.at(t_s, self.names)

    def status(self) -> dict[str, Any]:
        """Timing, state and counters as a JSON-ready dict."""
        s = self._latest
        wall = self._clock() - self._t_start if self._t_start == self._t_start else 0.0
        target = self.scenario.physics.max_realtime_factor
        c = self._emitter.counters
        out: dict[str, Any] = {
            "scenario": self.scenario.name,
            "t_physics_s": round(s.t_s, 6),
            "wall_s": round(wall, 6),
            "steps": s.step,
            "realtime_factor": round(s.t_s / wall, 6) if wall > 0 else None,
            "physics_lag_s": round(max(0.0, wall * target - s.t_s), 6),
            "stopped": self._inbox.stopped,
            "stop_cause": self._inbox.stop_cause,
            "compliant": s.compliant,
            "finished": self._finished.is_set(),
            "error": repr(self._error) if self._error is not None else None,
            "emitted": c.emitted(),
            "commands": dict(c.commands),
        }
        transport = self._emitter.transport
        if transport is not None:
            out["transport"] = {k: v.as_dict() for k, v in transport.part_counters().items()}
        return out

    @property
    def command_port(self) -> int | None:
        """Bound UDP command port (needs the robot running with a command port)."""
        t = self._emitter.transport
        if t is None or t.udp_commands is None:
            return None
        return t.udp_commands.bound_address[1]

    def reset_stop(self) -> None:
        """Clear a latched quick stop (operator action); the robot keeps holding its pose."""
        self._inbox.queue.append(("reset_stop", None))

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


    def _apply_inbox(self, state: PhysicsState, ref: np.ndarray, is_pos: np.ndarray) -> None:
        """Commands the sensor thread received, applied at the start of a physics step."""
        inbox = self._inbox
        queue = inbox.queue
        holding = self._hold_control
        while queue:
            kind, payload = queue.popleft()
            if kind == "stop":
                holding.stop(state.theta, state.tau)
            elif kind == "reset_stop":
                inbox.clear_stop()
            elif kind == "compliance":
                hold = np.where(is_pos, ref, state.theta)
                if not holding.set_compliance(payload, state.q, hold):
                    logger.warning("compliance command for segment %d ignored: the robot has "
                                   "%d", payload.segment, self._n_seg)

    # -- physics thread ------------------------------------------------------------------------
    def _physics_loop(self) -> None:
        torch.set_num_threads(self._torch_threads)
        sc = self.scenario
        dt = sc.physics.dt_s
        rtf = sc.physics.max_realtime_factor
        dtype = self.params.stiffness.dtype
        state = self._latest
        device = self.params.stiffness.device
        q = torch.as_tensor(state.q, dtype=dtype, device=device).clone()
        qd = torch.as_tensor(state.qd, dtype=dtype, device=device).clone()
        jt = self._capstan_jac
        holding = self._hold_control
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
            compliant = holding.active is not None
            if holding.hold is not None:
                ref, rate, is_pos = holding.track(t, dt, rate, is_pos)
            tau = np.where(is_pos, self._pd(ref, rate, state.theta, state.theta_dot),
                           tau_direct)
            lim = self._torque_limit
            saturated = np.abs(tau) >= lim
            tau = np.clip(tau, -lim, lim)
            self._update_contacts(t)
            contacts = self._contact_tensors if self._wrench_np.any() else None
            tau_t = torch.from_numpy(tau).to(dtype=dtype, device=device)
            q, qd = self.plant(q, qd, tau_t, contacts, dt)
            qn = q.detach().cpu().numpy().copy()
            qdn = qd.detach().cpu().numpy().copy()
            if not (np.isfinite(qn).all() and np.isfinite(qdn).all()):
                raise SimRobotError(f"physics diverged at t = {t + dt:.4f} s (non-finite "
                                    f"state); reduce physics.dt_s or use rk4")
            step += 1
            t_new = step * dt
            state = PhysicsState(step, t_new, qn, qdn, tau, np.einsum("pij,pj->pi", jt, qn),
                                 np.einsum("pij,pj->pi", jt, qdn), saturated,
                                 self._contact_truth(t_new), self._inbox.stopped, compliant)
            self._history.append(t_new, qn, qdn, tau)
            self._latest = state

    # -- sensor thread -------------------------------------------------------------------------
    def _newest(self) -> PhysicsState:
        return self._latest

    def _io_loop(self) -> None:
        transport = self._emitter.transport
        if transport is None:  # pragma: no cover - start() opens it
            raise SimRobotError("transport missing")
        self._emitter.run(transport, self._stop_event, self._newest, self._t_start)


# -- process entry point ---------------------------------------------------------------------
if __name__ == "__main__":  # python -m crguard.drivers.sim.robot (the CLI: drivers/sim/cli.py)
    from crguard.drivers.sim.cli import main

    raise SystemExit(main())
