"""The detection suite's plant: the full nonlinear coupled chain, one model draw per row.

Each batch row is the two-segment robot of the robot file with its own parameter draw
(:func:`crguard.segments.draws.draw_chains`), integrated with tendon friction by semi-implicit
Euler in the momentum form (:class:`crguard.segments.draws.ChainDynamics`), in substeps of the
loop period. A capstan PD controller (the simulated robot's,
``kp`` N·m/rad, ``kd`` N·m·s/rad, clipped at each capstan's torque limit) follows the run's
capstan-angle reference; a point contact acts at its disk as ``κ = J(s_c)ᵀ w`` (body Jacobian
at the disk, force in the disk plane).

**Stability.** Semi-implicit Euler is stable for ``ω·h < 2`` on an undamped mode of angular
frequency ω. :meth:`ChainPlant.substeps_for` takes the highest mode of the linearized chain
at the start pose (``M⁻¹K``, every row) and picks the smallest number of substeps with
``ω_max·h ≤ STABILITY_MARGIN``; a step that would exceed it is refused, never run silently.

**Sensors** (:meth:`ChainPlant.sense`), as the simulated robot emits them: string lengths with
Gaussian noise, quantized to each encoder's metres per count; capstan angles quantized to the
motor encoder's counts through the gear train; capstan torques from motor currents with
Gaussian current noise. Units SI (m, rad, N·m, s).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from crguard.segments.chain import ChainParams
from crguard.segments.draws import ChainDynamics, highest_mode_rad_s
from crguard.segments.evaluator import Evaluator
from crguard.segments.robot import Robot

#: ω_max·h kept at or below this (semi-implicit Euler's limit is 2)
STABILITY_MARGIN = 1.0
#: start-up: the plant settles at its start pose with its velocity decayed by this factor per
#: substep (not seen by the estimators)
PREROLL_S = 0.6
PREROLL_DECAY = 0.97


class PlantStabilityError(ValueError):
    """The plant's step is too long for its stiffest mode; the message gives the fix."""


@dataclass(frozen=True)
class SensorModel:
    """Sensor noise (standard deviations) of the simulated robot (drivers/sim/scenario.py)."""

    string_std_m: float = 1.0e-4  # docs/robot.md: mean string-encoder error 0.1 mm
    motor_current_std_a: float = 0.002
    motor_encoder_std_counts: float = 0.0
    #: the torque reading is the mean over the last sample interval (a motor driver's current
    #: averaged over the loop period), not the instantaneous PD torque at the sample: within an
    #: interval the PD torque follows the chain's fast modes, and a sample of it aliases them
    #: (driven by instantaneous samples, the chain simulated open loop departs from the
    #: plant by ~0.2 1/m over a chirp; by the mean, ~2e-3, the encoders' quantization)
    torque_interval_mean: bool = False


class ChainPlant:
    """B rows of the coupled chain (proximal row first), stepped together."""

    def __init__(self, robot: Robot, params: ChainParams, names: tuple[str, str],
                 gravity_base: torch.Tensor, period_s: float, compile: bool,
                 kp: float = 20.0, kd: float = 1.0, sensors: SensorModel | None = None,
                 seed: int = 0, chunk: int = 128) -> None:
        self.robot = robot
        self.names = names
        self.params = params
        self.batch = int(params.node_mass.shape[0])
        self.n = params.n_coords
        self.period = float(period_s)
        self.dynamics = ChainDynamics(params, compile=compile, chunk=chunk)
        # kinematics do not depend on the drawn parameters: the reference chain's disk
        # Jacobians serve every row
        ref = robot.chain()
        self._geometry = Evaluator(ref, self.batch, compile=compile)
        self.gravity = gravity_base.to(params.stiffness.dtype).contiguous()
        self.kp, self.kd = float(kp), float(kd)
        segs = [robot.segments[n] for n in names]
        self.capstan_jac = params.capstan_jac[0].numpy()  # (4, n) θ = J q
        self.torque_limit = np.array([[s.config.actuation.torque_limit_nm] * 2
                                      for s in segs]).ravel()
        self.sensing = [s.sensor.matrix for s in segs]  # (n_strings + 2, n/2) per segment
        self.n_strings = [s.sensor.n_strings for s in segs]
        self.metres_per_count = [np.array([e.metres_per_count for e in s.config.string_encoders])
                                 for s in segs]
        act = [s.config.actuation for s in segs]
        self.rad_per_count = np.repeat([2 * math.pi / (a.encoder_counts_per_motor_rev
                                                       * a.gearhead_ratio * a.pinion_gear_ratio)
                                        for a in act], 2)
        self.nm_per_a = np.repeat([a.torque_constant_nm_per_a * a.efficiency * a.gearhead_ratio
                                   * a.pinion_gear_ratio for a in act], 2)
        self.sensors = sensors or SensorModel()
        self.rng = np.random.default_rng(seed)
        dtype = params.stiffness.dtype
        self.q = torch.zeros(self.batch, self.n, dtype=dtype)
        self.qd = torch.zeros_like(self.q)
        self.tau = np.zeros((self.batch, 4))
        self.tau_mean = np.zeros((self.batch, 4))  # over the last step's substeps
        self.substeps = 1
        disk_s = [np.array([d.s_m for d in s.config.disks]) for s in segs]
        self.n_disks = len(disk_s[0])

    # --- build ----------------------------------------------------------------------------
    def highest_mode_rad_s(self) -> float:
        """ω_max of the linearized chain at the current state, rad/s (every row)."""
        return highest_mode_rad_s(self.robot.chain(), self.params, self.q[:1])

    def substeps_for(self, period_s: float) -> int:
        """Substeps per loop period that keep ω_max·h ≤ STABILITY_MARGIN."""
        omega = self.highest_mode_rad_s()
        return max(1, math.ceil(omega * period_s / STABILITY_MARGIN))

    def start(self, theta_ref: np.ndarray, substeps: int | None = None,
              max_substeps: int = 64) -> None:
        """Choose the substeps, then settle every row at the reference ``theta_ref`` (B, 4)."""
        need = self.substeps_for(self.period)
        if substeps is not None and substeps < need:
            raise PlantStabilityError(
                f"plant step {self.period / substeps * 1e3:.3f} ms is beyond the stability "
                f"limit of its stiffest mode ({self.highest_mode_rad_s() / 2 / math.pi:.0f} "
                f"Hz): use at least {need} substeps per {self.period * 1e3:.1f} ms period")
        self.substeps = need if substeps is None else substeps
        if self.substeps > max_substeps:
            raise PlantStabilityError(
                f"the stiffest mode needs {self.substeps} substeps per period; lengthen the "
                "period or integrate with a stiff solver")
        zero = np.zeros_like(theta_ref)
        kappa = torch.zeros_like(self.q)
        for _ in range(self.preroll_steps):
            self.step(theta_ref, zero, kappa, decay=PREROLL_DECAY)

    @property
    def preroll_steps(self) -> int:
        """Loop periods :meth:`start` steps to settle the rows (:data:`PREROLL_S`)."""
        return int(round(PREROLL_S / self.period))

    def warm_up(self) -> None:
        """Make the first model calls (they compile or load the packages)."""
        tau = torch.zeros(self.batch, 4, dtype=self.q.dtype)
        self.dynamics.terms(self.q, self.qd, tau, self.gravity)
        self._geometry.disk_jacobians(self.q)

    # --- run ------------------------------------------------------------------------------
    def disk_jacobians(self) -> torch.Tensor:
        """Body Jacobians (B, D_p + D_d, 6, n) at every disk of the chain, proximal first."""
        return self._geometry.disk_jacobians(self.q)

    def step(self, theta_ref: np.ndarray, theta_rate: np.ndarray, kappa: torch.Tensor,
             decay: float = 1.0) -> None:
        """Advance one loop period under the PD torques and contact forces ``kappa`` (B, n)."""
        h = self.period / self.substeps
        jac = self.capstan_jac
        self.tau_mean.fill(0.0)
        for _ in range(self.substeps):
            q, qd = self.q.numpy(), self.qd.numpy()
            theta, theta_dot = q @ jac.T, qd @ jac.T
            tau = self.kp * (theta_ref - theta) + self.kd * (theta_rate - theta_dot)
            np.clip(tau, -self.torque_limit, self.torque_limit, out=self.tau)
            self.tau_mean += self.tau / self.substeps
            q_new, qd_new = self.dynamics.step(self.q, self.qd, torch.from_numpy(self.tau),
                                               self.gravity, kappa, h)
            self.q.copy_(q_new)
            self.qd.copy_(qd_new)
            if decay != 1.0:
                # the next step's momentum is M(q)·q̇ from the kept M(q) of this state, so the
                # decayed q̇ needs no second model call for it
                self.qd *= decay

    def sense(self) -> tuple[np.ndarray, np.ndarray]:
        """Sensor readings (B, 2, n_strings + 2) [string lengths m; capstan angles rad] per
        segment (proximal first), and measured capstan torques (B, 4) N·m (the last substep's,
        or the last step's mean: :attr:`SensorModel.torque_interval_mean`)."""
        b, half = self.batch, self.n // 2
        q = self.q.numpy()
        s = self.sensors
        out = np.zeros((b, 2, self.sensing[0].shape[0]))
        for k in range(2):
            qk = q[:, k * half:(k + 1) * half]
            ns = self.n_strings[k]
            lengths = qk @ self.sensing[k][:ns].T
            if s.string_std_m > 0:
                lengths = lengths + self.rng.normal(0.0, s.string_std_m, lengths.shape)
            out[:, k, :ns] = np.rint(lengths / self.metres_per_count[k]) * self.metres_per_count[k]
        theta = q @ self.capstan_jac.T
        counts = theta / self.rad_per_count
        if s.motor_encoder_std_counts > 0:
            counts = counts + self.rng.normal(0.0, s.motor_encoder_std_counts, counts.shape)
        theta_meas = np.rint(counts) * self.rad_per_count
        out[:, 0, -2:], out[:, 1, -2:] = theta_meas[:, :2], theta_meas[:, 2:]
        current = (self.tau_mean if s.torque_interval_mean else self.tau) / self.nm_per_a
        if s.motor_current_std_a > 0:
            current = current + self.rng.normal(0.0, s.motor_current_std_a, current.shape)
        return out, current * self.nm_per_a


def gravity_for(robot: Robot, base: str, rows: int) -> torch.Tensor:
    """Gravity in the proximal base (rows, 3), m/s²: the robot file's mounting (horizontal)
    or the base turned to point up (vertical: base z along world z)."""
    g_world = np.array(robot.config.gravity_world_m_per_s2)
    if base == "vertical":
        rot = np.eye(3)
    else:
        rot = robot.segments[next(iter(robot.segments))].config.mounting.rotation_matrix()
    g = rot.T @ g_world
    return torch.tensor(g, dtype=torch.float64).expand(rows, 3).clone()
