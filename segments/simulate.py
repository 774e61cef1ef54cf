"""Simulators for the segment dynamics (MODEL.md §7).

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

from .dynamics import Contacts, forward_dynamics
from .params import SegmentParams

TorqueFn = Callable[[float], torch.Tensor]
ContactFn = Callable[[float], Contacts | None]


class Trajectory(NamedTuple):
    t: np.ndarray  # (T,) s
    q: torch.Tensor  # (T, B, n) 1/m
    qd: torch.Tensor  # (T, B, n) 1/(m·s)
    qdd: torch.Tensor | None  # (T, B, n) when recorded


def _zero_torque(p: SegmentParams, batch: int, like: torch.Tensor) -> TorqueFn:
    z = torch.zeros(batch, int(p.capstan_jac.shape[-2]), dtype=like.dtype, device=like.device)
    return lambda t: z


def simulate_ivp(p: SegmentParams, q0: torch.Tensor, qd0: torch.Tensor, t_eval: np.ndarray,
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


def rk4_step(p: SegmentParams, q: torch.Tensor, qd: torch.Tensor, t: float, dt: float,
             torque: TorqueFn, contacts: ContactFn | None = None,
             gravity_base: torch.Tensor | None = None, with_friction: bool = True
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One classical RK4 step of the batched dynamics; returns (q, q̇, q̈ at the step start)."""

    def f(tt: float, qq: torch.Tensor, vv: torch.Tensor) -> torch.Tensor:
        c = contacts(tt) if contacts else None
        return forward_dynamics(p, qq, vv, torque(tt), c, gravity_base, with_friction)

    a1 = f(t, q, qd)
    q2, v2 = q + 0.5 * dt * qd, qd + 0.5 * dt * a1
    a2 = f(t + 0.5 * dt, q2, v2)
    q3, v3 = q + 0.5 * dt * v2, qd + 0.5 * dt * a2
    a3 = f(t + 0.5 * dt, q3, v3)
    q4, v4 = q + dt * v3, qd + dt * a3
    a4 = f(t + dt, q4, v4)
    q_new = q + dt / 6.0 * (qd + 2 * v2 + 2 * v3 + v4)
    qd_new = qd + dt / 6.0 * (a1 + 2 * a2 + 2 * a3 + a4)
    return q_new, qd_new, a1


def simulate_rk4(p: SegmentParams, q0: torch.Tensor, qd0: torch.Tensor, dt: float, steps: int,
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
