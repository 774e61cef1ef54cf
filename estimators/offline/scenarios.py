"""Batched contact scenarios for tests, studies and benchmarks (docs/model.md §14).

A scenario is B simulated runs of one segment model from the straight pose at rest: capstan
torques ``τ(t)`` (B, 2) N·m and one point contact per run at arc length ``s_c`` (B,) m with a
local-frame force (B, 3) N switched on at ``onset_s`` (optionally ramped). The truth returned
beside the trajectory is the generalized contact force ``κ(t) = J(q(t), s_c)ᵀ w`` (T, B, n).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from crguard.segments import Contacts, SegmentParams
from crguard.segments import dynamics as dyn
from crguard.segments.simulate import rk4_advance, simulate_rk4
from crguard.segments.tensorops import tmv

from ..jfd import RigidBodyModel


@dataclass
class ContactRun:
    """A simulated batch: times (T,), states (T, B, n), torques (T, B, 2), true κ (T, B, n)."""

    t: np.ndarray
    q: torch.Tensor
    qd: torch.Tensor
    tau: torch.Tensor
    kappa: torch.Tensor
    s_c: torch.Tensor  # (B,) m
    force: torch.Tensor  # (B, 3) N, local disk frame, final value
    onset_s: float


def ramp_torque(final: torch.Tensor, ramp_s: float) -> Callable[[float], torch.Tensor]:
    """``τ(t) = final · min(t/ramp_s, 1)`` — torques (B, 2) N·m ramping from zero."""
    return lambda t: final * min(max(t / ramp_s, 0.0), 1.0)


def _hermite(t_knots: np.ndarray, q: torch.Tensor, qd: torch.Tensor, t_out: np.ndarray
             ) -> tuple[torch.Tensor, torch.Tensor]:
    """Cubic Hermite interpolation of (q, q̇) knots (T, B, n) at times ``t_out``."""
    h = float(t_knots[1] - t_knots[0])
    idx = np.clip(np.floor((t_out - t_knots[0]) / h + 1e-9).astype(int), 0, len(t_knots) - 2)
    x = torch.as_tensor((t_out - t_knots[idx]) / h, dtype=q.dtype).view(-1, 1, 1)
    i0 = torch.as_tensor(idx)
    q0, q1, v0, v1 = q[i0], q[i0 + 1], qd[i0] * h, qd[i0 + 1] * h
    h00, h10 = 2 * x**3 - 3 * x**2 + 1, x**3 - 2 * x**2 + x
    h01, h11 = -2 * x**3 + 3 * x**2, x**3 - x**2
    d00, d10 = 6 * x**2 - 6 * x, 3 * x**2 - 4 * x + 1
    d01, d11 = -6 * x**2 + 6 * x, 3 * x**2 - 2 * x
    qi = h00 * q0 + h10 * v0 + h01 * q1 + h11 * v1
    vi = (d00 * q0 + d10 * v0 + d01 * q1 + d11 * v1) / h
    return qi, vi


def simulate_contact(params: SegmentParams, dt: float, t_end: float,
                     torque: Callable[[float], torch.Tensor], s_c: torch.Tensor,
                     force: torch.Tensor, onset_s: float = 0.0, force_ramp_s: float = 0.0,
                     t_start: float = 0.0, dt_sim: float | None = None,
                     coarse_dt: float | None = None) -> ContactRun:
    """Simulate ``B = len(s_c)`` runs with fixed-step RK4 and return them with the truth κ.

    Samples every ``dt`` from ``t_start`` to ``t_end``. The dynamics are integrated with step
    ``dt_sim`` (default ``dt``; a multiple of ``dt``, samples then by cubic Hermite
    interpolation of (q, q̇)); the stretch before ``t_start`` with the coarser ``coarse_dt``
    (default ``dt_sim``) — it only has to bring the slow, actuated motion to ``t_start``.
    """
    b = s_c.shape[0]
    dtype, device = params.stiffness.dtype, params.stiffness.device
    s_c = s_c.to(dtype=dtype, device=device)
    force = force.to(dtype=dtype, device=device)
    wrench = torch.zeros(b, 1, 6, dtype=dtype, device=device)
    wrench[:, 0, :3] = force
    s_col = s_c.view(b, 1)
    dt_sim = dt if dt_sim is None else dt_sim
    coarse_dt = dt_sim if coarse_dt is None else coarse_dt

    def scale(t: float) -> float:
        if t < onset_s - 1e-9:
            return 0.0
        if force_ramp_s <= 0.0:
            return 1.0
        return min((t - onset_s) / force_ramp_s, 1.0)

    def shifted(t0: float) -> tuple[Callable[[float], torch.Tensor],
                                     Callable[[float], Contacts | None]]:
        def contacts(t: float) -> Contacts | None:
            a = scale(t + t0)
            return None if a == 0.0 else Contacts(s_col, wrench * a)

        return (lambda t: torque(t + t0)), contacts

    q = torch.zeros(b, params.n_coords, dtype=dtype, device=device)
    qd = torch.zeros_like(q)
    if t_start > 0.0:
        n1 = max(1, int(round(t_start / coarse_dt)))
        tq, cf = shifted(0.0)
        pre = simulate_rk4(params, q, qd, t_start / n1, n1, torque=tq, contacts=cf,
                           record_every=n1)
        q, qd = pre.q[-1], pre.qd[-1]
    n2 = int(round((t_end - t_start) / dt_sim))
    tq, cf = shifted(t_start)
    traj = simulate_rk4(params, q, qd, dt_sim, n2, torque=tq, contacts=cf)
    t_knots = traj.t + t_start
    n_out = int(round((t_end - t_start) / dt)) + 1
    tt = t_start + dt * np.arange(n_out)
    if abs(dt_sim - dt) < 1e-15:
        qs, qds = traj.q, traj.qd
    else:
        qs, qds = _hermite(t_knots, traj.q, traj.qd, tt)
    tau = torch.stack([torque(float(x)) for x in tt])
    scales = torch.tensor([scale(float(x)) for x in tt], dtype=dtype, device=device)
    tn, _, n = qs.shape
    qf = qs.reshape(tn * b, n)
    w = (wrench.unsqueeze(0) * scales.view(tn, 1, 1, 1)).reshape(tn * b, 1, 6)
    kappa = dyn.contact_generalized_force(params, qf, s_col.repeat(tn, 1), w).view(tn, b, n)
    return ContactRun(tt, qs, qds, tau, kappa, s_c, force, onset_s)


def uniform_noise(shape: tuple[int, ...], peak_to_peak: float, generator: torch.Generator,
                  dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """Uniform noise of the given peak-to-peak amplitude (std = pp/√12)."""
    return (torch.rand(shape, generator=generator, dtype=dtype) - 0.5) * peak_to_peak


@dataclass
class BatchRun:
    """A batched simulation sampled every ``dt``: times (T,), states (T, B, n), torques
    (T, B, 2) N·m, contact arc lengths (B,) m, local forces (T, B, 3) N and true κ (T, B, n)."""

    t: np.ndarray
    q: torch.Tensor
    qd: torch.Tensor
    tau: torch.Tensor
    s_c: torch.Tensor
    force: torch.Tensor
    kappa: torch.Tensor


def simulate_batch(params: SegmentParams, dt: float, steps: int,
                   torque: Callable[[float], torch.Tensor],
                   force: Callable[[float], torch.Tensor], s_c: torch.Tensor,
                   compile: bool = False, progress: Callable[[int], None] | None = None,
                   model: RigidBodyModel | None = None) -> BatchRun:
    """RK4 over B runs of one segment (P = 1) with a point force per run.

    ``torque(t)`` (B, 2) N·m and ``force(t)`` (B, 3) N (local frame of the disk at ``s_c``).
    The accelerations come from the rigid-body model terms (:class:`~.jfd.RigidBodyModel`,
    equal to ``dynamics.forward_dynamics`` to rounding): ``model`` if given (built for B rows,
    e.g. shared with the estimators that run on the result), else one built here, compiled
    when ``compile`` (one compile at the start, then a fraction of the eager cost per step).
    ``progress(k)`` is called after every step (e.g. a tqdm update).
    """
    b = s_c.shape[0]
    dtype, device = params.stiffness.dtype, params.stiffness.device
    s_col = s_c.to(dtype=dtype, device=device).view(b, 1)
    n = params.n_coords
    if model is None:
        model = RigidBodyModel(params, b, compile=compile)
        if compile:
            model.warm_up()

    def wrench(t: float) -> torch.Tensor:
        w = torch.zeros(b, 1, 6, dtype=dtype, device=device)
        w[:, 0, :3] = force(t)
        return w

    def accel(t: float, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
        tq = torque(t)
        m = model(q, qd, tq, Contacts(s_col, wrench(t)))
        rhs = (tmv(params.capstan_jac, tq) + m.contact - m.coriolis - m.gravity
               - dyn.stiffness_force(params, q) - params.damping.unsqueeze(-1) * qd
               - m.friction.generalized)
        return torch.linalg.solve(m.mass, rhs)

    q = torch.zeros(b, n, dtype=dtype, device=device)
    qd = torch.zeros_like(q)
    qs = torch.empty(steps + 1, b, n, dtype=dtype, device=device)
    qds = torch.empty_like(qs)
    qs[0], qds[0] = q, qd
    with torch.no_grad():
        for k in range(steps):
            q, qd, _ = rk4_advance(accel, k * dt, q, qd, dt)
            qs[k + 1], qds[k + 1] = q, qd
            if progress is not None:
                progress(k)
        tt = dt * np.arange(steps + 1)
        tau = torch.stack([torque(float(x)) for x in tt])
        forces = torch.stack([force(float(x)) for x in tt])
        w = torch.zeros(steps + 1, b, 1, 6, dtype=dtype, device=device)
        w[:, :, 0, :3] = forces
        kappa = dyn.contact_generalized_force(
            params, qs.reshape(-1, n), s_col.repeat(steps + 1, 1), w.reshape(-1, 1, 6)
        ).view(steps + 1, b, n)
    return BatchRun(tt, qs, qds, tau, s_c, forces, kappa)
