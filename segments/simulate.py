"""Simulators for the segment dynamics (docs/model.md §7).

- :func:`simulate_ivp` — one run with ``scipy.integrate.solve_ivp`` (RK45 by default, the
  paper's Dormand–Prince), adaptive steps, dense output at requested times.
- :func:`simulate_rk4` — many runs at once with a fixed-step RK4 in torch (batched over the
  leading dimension), for studies and the simulated robot.

Inputs are callables of time: ``torque(t) -> (B, 2)`` N·m and ``contacts(t) -> Contacts | None``
(arc lengths m, local-frame wrenches N / N·m). States are ``x = [q; q̇]``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import torch
from scipy.integrate import solve_ivp

from .chain import disk_arc_lengths
from .dynamics import Contacts, Model, forward_dynamics
from .evaluator import Evaluator

TorqueFn = Callable[[float], torch.Tensor]
ContactFn = Callable[[float], Contacts | None]


class Trajectory(NamedTuple):
    t: np.ndarray  # (T,) s
    q: torch.Tensor  # (T, B, n) 1/m
    qd: torch.Tensor  # (T, B, n) 1/(m·s)
    qdd: torch.Tensor | None  # (T, B, n) when recorded


def _zero_torque(p: Model, batch: int, like: torch.Tensor) -> TorqueFn:
    z = torch.zeros(batch, int(p.capstan_jac.shape[-2]), dtype=like.dtype, device=like.device)
    return lambda t: z


def simulate_ivp(p: Model, q0: torch.Tensor, qd0: torch.Tensor, t_eval: np.ndarray,
                 torque: TorqueFn | None = None, contacts: ContactFn | None = None,
                 gravity_base: torch.Tensor | None = None, with_friction: bool = True,
                 method: str = "RK45", rtol: float = 1e-8, atol: float = 1e-10,
                 max_step: float = np.inf) -> Trajectory:
    """Integrate one state (``q0`` (n,) or (1, n)) with scipy; returns samples at ``t_eval``."""
    q0 = q0.reshape(1, -1)
    qd0 = qd0.reshape(1, -1)
    n = q0.shape[1]
    torque = torque or _zero_torque(p, 1, q0)
    dtype, device = q0.dtype, q0.device

    def rhs(t: float, x: np.ndarray) -> np.ndarray:
        xt = torch.as_tensor(x, dtype=dtype, device=device).view(1, 2 * n)
        q, qd = xt[:, :n], xt[:, n:]
        qdd = forward_dynamics(p, q, qd, torque(t), contacts(t) if contacts else None,
                               gravity_base, with_friction)
        return torch.cat([qd, qdd], 1).reshape(-1).cpu().numpy()

    x0 = torch.cat([q0, qd0], 1).reshape(-1).cpu().numpy()
    sol = solve_ivp(rhs, (float(t_eval[0]), float(t_eval[-1])), x0, method=method,
                    t_eval=t_eval, rtol=rtol, atol=atol, max_step=max_step)
    if not sol.success:
        raise RuntimeError(f"solve_ivp failed: {sol.message}")
    x = torch.as_tensor(sol.y.T, dtype=dtype, device=device).view(-1, 1, 2 * n)
    return Trajectory(sol.t, x[..., :n], x[..., n:], None)


def rk4_step(p: Model, q: torch.Tensor, qd: torch.Tensor, t: float, dt: float,
             torque: TorqueFn, contacts: ContactFn | None = None,
             gravity_base: torch.Tensor | None = None, with_friction: bool = True
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One classical RK4 step of the batched dynamics; returns (q, q̇, q̈ at the step start)."""

    def f(tt: float, qq: torch.Tensor, vv: torch.Tensor) -> torch.Tensor:
        c = contacts(tt) if contacts else None
        return forward_dynamics(p, qq, vv, torque(tt), c, gravity_base, with_friction)

    return rk4_advance(f, t, q, qd, dt)


AccelFn = Callable[[float, torch.Tensor, torch.Tensor], torch.Tensor]


def rk4_advance(accel: AccelFn, t: float, q: torch.Tensor, qd: torch.Tensor, dt: float
                ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One classical RK4 step of ``q̈ = accel(t, q, q̇)``; returns (q, q̇, q̈ at the start)."""
    a1 = accel(t, q, qd)
    q2, v2 = q + 0.5 * dt * qd, qd + 0.5 * dt * a1
    a2 = accel(t + 0.5 * dt, q2, v2)
    q3, v3 = q + 0.5 * dt * v2, qd + 0.5 * dt * a2
    a3 = accel(t + 0.5 * dt, q3, v3)
    q4, v4 = q + dt * v3, qd + dt * a3
    a4 = accel(t + dt, q4, v4)
    q_new = q + dt / 6.0 * (qd + 2 * v2 + 2 * v3 + v4)
    qd_new = qd + dt / 6.0 * (a1 + 2 * a2 + 2 * a3 + a4)
    return q_new, qd_new, a1


def simulate_rk4(p: Model, q0: torch.Tensor, qd0: torch.Tensor, dt: float, steps: int,
                 torque: TorqueFn | None = None, contacts: ContactFn | None = None,
                 gravity_base: torch.Tensor | None = None, with_friction: bool = True,
                 record_every: int = 1) -> Trajectory:
    """Fixed-step RK4 for a batch of initial states (B, n); records every ``record_every``."""
    torque = torque or _zero_torque(p, q0.shape[0], q0)
    q, qd = q0.clone(), qd0.clone()
    ts, qs, qds, qdds = [], [], [], []
    with torch.no_grad():
        for k in range(steps + 1):
            t = k * dt
            if k == steps:
                c = contacts(t) if contacts else None
                a = forward_dynamics(p, q, qd, torque(t), c, gravity_base, with_friction)
            else:
                q_next, qd_next, a = rk4_step(p, q, qd, t, dt, torque, contacts, gravity_base,
                                              with_friction)
            if k % record_every == 0:
                ts.append(t)
                qs.append(q)
                qds.append(qd)
                qdds.append(a)
            if k < steps:
                q, qd = q_next, qd_next
    return Trajectory(np.array(ts), torch.stack(qs), torch.stack(qds), torch.stack(qdds))


class MomentumPlant:
    """Semi-implicit stepping of the momentum form of the equations of motion.

    Euler–Lagrange in momentum form needs no ``Ṁ``: ``d/dt (M q̇) = Cᵀq̇ − G − Kq − Dq̇ − Q_f
    + J_θᵀτ + κ`` (``Cᵀq̇ = ∂T/∂q``). Per step of ``dt``:

        q_{k+1} = q_k + dt q̇_k
        p_{k+1} = M(q_k) q̇_k + dt · f(q_{k+1}, q̇_k, τ_k)
        q̇_{k+1} = M(q_{k+1})⁻¹ p_{k+1}

    — one evaluation of the observer's own cycle terms per step (:class:`Evaluator`, compiled
    or eager), first order and symplectic-Euler-like (energy oscillates, does not drift, for
    ``ω dt`` well below 2; the reference robot's fastest mode is ~90 Hz, ω·1 ms ≈ 0.56).
    Contacts must sit at disks (their arc lengths are matched to the disk positions). Call
    with ``(q, q̇, τ, contacts, dt)`` like any plant stepper; returns ``(q, q̇)``.
    """

    def __init__(self, params: Model, batch: int, compile: bool = False,
                 with_friction: bool = True, gravity_base: torch.Tensor | None = None) -> None:
        self.params = params
        self.evaluator = Evaluator(params, batch, compile=compile, with_friction=with_friction)
        dtype, device = params.stiffness.dtype, params.stiffness.device
        # a contiguous copy: a compiled graph guards on strides, an expanded view would
        # recompile at the first step
        self.gravity_base = (None if gravity_base is None else
                             gravity_base.to(dtype).expand(batch, 3).contiguous().clone())
        z = torch.zeros(batch, params.n_coords, dtype=dtype, device=device)
        with torch.no_grad():  # warm up (compile) in the mode the steps run in
            self.evaluator.cycle(z, z.clone(),  # distinct: the graph guards on aliasing
                                 torch.zeros(batch, int(params.capstan_jac.shape[-2]),
                                             dtype=dtype, device=device), self.gravity_base)
            self.evaluator.disk_jacobians(z)
        self._disk_s = disk_arc_lengths(params)  # (P, D)
        self._mass_prev: torch.Tensor | None = None
        self._q_prev: torch.Tensor | None = None

    def contact_force(self, q: torch.Tensor, contacts: Contacts | None) -> torch.Tensor:
        """``κ = Σ J(s_c)ᵀ w_c`` (B, n) with the contacts snapped to their disks."""
        kappa = torch.zeros_like(q)
        if contacts is None:
            return kappa
        jac = self.evaluator.disk_jacobians(q)  # (B, D, 6, n)
        gap = (contacts.s.unsqueeze(-1) - self._disk_s.unsqueeze(1)).abs()  # (B, C, D)
        idx = gap.argmin(-1)  # (B, C)
        if bool((gap.min(-1).values > 1e-6).any()):
            raise ValueError("MomentumPlant: contacts must sit at disks")
        b, c = idx.shape
        j = torch.gather(jac, 1, idx.view(b, c, 1, 1).expand(b, c, 6, jac.shape[-1]))
        return (j * contacts.wrench.unsqueeze(-1)).sum((1, 2))

    def __call__(self, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor,
                 contacts: Contacts | None, dt: float) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.no_grad():
            if self._mass_prev is None or self._q_prev is None or not torch.equal(q, self._q_prev):
                self._mass_prev = self.evaluator.cycle(q, qd, tau, self.gravity_base).mass
            if dt == 0.0:
                return q, qd
            q_new = q + dt * qd
            t = self.evaluator.cycle(q_new, qd, tau, self.gravity_base)
            force = (t.actuation + t.coriolis_t_qdot - t.gravity - t.stiffness - t.damping
                     - t.friction.generalized + self.contact_force(q_new, contacts))
            momentum = (self._mass_prev @ qd.unsqueeze(-1)).squeeze(-1) + dt * force
            qd_new = torch.linalg.solve(t.mass, momentum)
            self._mass_prev = t.mass
            self._q_prev = q_new
            return q_new, qd_new
