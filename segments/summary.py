"""Per-segment model summary: natural frequencies, static pose under gravity, inertia shares.

Backs ``crguard model``. Frequencies in Hz (generalized eigenproblem ``K v = ω² M(0) v`` at
the straight pose), tip position in m in the segment base frame, shares dimensionless.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import scipy.linalg
import torch

from . import dynamics as dyn
from .robot import Robot, Segment


def natural_frequencies_hz(seg: Segment) -> np.ndarray:
    q0 = torch.zeros(1, seg.n_coords, dtype=seg.params.stiffness.dtype)
    m0 = seg.mass_matrix(q0)[0].cpu().numpy()
    k = seg.stiffness_matrix().cpu().numpy()
    w2 = scipy.linalg.eigh(k, m0, eigvals_only=True)
    return np.sqrt(np.clip(w2, 0.0, None)) / (2.0 * np.pi)


def static_pose(seg: Segment, tau: torch.Tensor | None = None, tol: float = 1e-12,
                max_iter: int = 50) -> torch.Tensor:
    """Equilibrium ``K q + G(q) = J_θᵀ τ`` by Newton's method (Jacobian by autograd)."""
    p = seg.params
    q = torch.zeros(1, seg.n_coords, dtype=p.stiffness.dtype, device=p.stiffness.device)
    tau = torch.zeros(1, 2, dtype=q.dtype, device=q.device) if tau is None else tau.view(1, 2)
    act = (p.capstan_jac.transpose(-1, -2) @ tau.unsqueeze(-1)).squeeze(-1)

    def residual(qq: torch.Tensor) -> torch.Tensor:
        kin = dyn.kinematics(p, qq.unsqueeze(0))
        return (dyn.gravity_from_kinematics(p, kin) + dyn.stiffness_force(p, qq.unsqueeze(0))
                - act)[0]

    for _ in range(max_iter):
        r = residual(q[0])
        if float(r.abs().max()) < tol:
            break
        jac = torch.autograd.functional.jacobian(residual, q[0])
        q = q - torch.linalg.solve(jac, r).unsqueeze(0)
    else:
        raise RuntimeError(f"static pose of {seg.name} did not converge")
    return q


def model_summary(robot: Robot) -> dict[str, Any]:
    out: dict[str, Any] = {"robot": robot.config.name, "segments": {}}
    for name, seg in robot.segments.items():
        q_static = static_pose(seg)
        tip = seg.frames(q_static).position[0, -1]
        q0 = torch.zeros(1, seg.n_coords, dtype=q_static.dtype)
        m0 = seg.mass_matrix(q0)[0]
        m_a = seg.params.actuator_mass[0]
        out["segments"][name] = {
            "natural_frequencies_hz": natural_frequencies_hz(seg).tolist(),
            "static_tip_position_m": tip.tolist(),
            "static_modal_coefficients_per_m": q_static[0].tolist(),
            # share of the actuation chain in M(0), by the trace (actuated directions dominate)
            "actuation_mass_share": float(torch.trace(m_a) / torch.trace(m0)),
            "sensing_condition_number": seg.sensor.condition_number,
            "n_coords": seg.n_coords,
            "n_nodes": int(seg.params.nodes.shape[-1]),
        }
    return out


def format_summary(summary: dict[str, Any]) -> str:
    lines = [f"robot: {summary['robot']}"]
    for name, s in summary["segments"].items():
        f = ", ".join(f"{x:.3f}" for x in s["natural_frequencies_hz"])
        tip = ", ".join(f"{x * 1000:.2f}" for x in s["static_tip_position_m"])
        lines += [
            f"segment {name}:",
            f"  natural frequencies at the straight pose: {f} Hz",
            f"  static tip position under gravity (base frame): [{tip}] mm",
            f"  actuation-chain share of M(0) (trace): {s['actuation_mass_share']:.3f}",
            f"  shape-sensing condition number: {s['sensing_condition_number']:.2f}",
        ]
    return "\n".join(lines)
