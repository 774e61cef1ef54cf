"""Backbone frames and body Jacobians on a node grid (MODEL.md §§1–2), batched torch.

Each interval is a constant-curvature arc with the modal curvature at its midpoint, so the
interval transform is the exact exponential of a constant twist ``[e3; u]``. The body Jacobian is
the *exact* derivative of these discrete frames: with Ψ held at the midpoint over each arc,

    J(s) = Ad_{T(s)}⁻¹ Σ_arcs ∫_arc Ad_{T(σ)} B dσ Ψ_mid,

whose within-arc integrals use 3-point Gauss–Legendre quadrature (error ~ (h|u|)⁶). Finite
differences of :func:`frames` therefore match :func:`node_jacobians` to rounding, and gravity
built from these Jacobians is the exact gradient of the discrete potential energy.

Shapes: batch ``B`` leads; ``K`` nodes (``N = K − 1`` arcs); ``n = 2·n_modes``. Twists and
Jacobian rows are ``[v; ω]`` (linear first). Arc lengths m, curvatures 1/m.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from .tensorops import cross, mm, mv

_GAUSS_X, _GAUSS_W = np.polynomial.legendre.leggauss(3)
#: Gauss nodes on [0, 1] and weights summing to 1
GAUSS_FRACTIONS = 0.5 * (_GAUSS_X + 1.0)
GAUSS_WEIGHTS = 0.5 * _GAUSS_W


class Frames(NamedTuple):
    rotation: torch.Tensor  # (B, K, 3, 3)
    position: torch.Tensor  # (B, K, 3)


class Kinematics(NamedTuple):
    """Everything one state's evaluation needs along the backbone."""

    rotation: torch.Tensor  # (B, K, 3, 3) node frames in the segment base
    position: torch.Tensor  # (B, K, 3)
    jacobian: torch.Tensor  # (B, K, 6, n) body Jacobians at the nodes
    cumulative: torch.Tensor  # (B, K, 6, n) Σ ∫ Ad_T B Ψ up to each node (base-frame form)
    curvature: torch.Tensor  # (B, N, 2) midpoint curvature per arc


def _series_safe(theta_sq: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``sinθ/θ``, ``(1−cosθ)/θ²``, ``(θ−sinθ)/θ³`` as smooth functions of θ² (autograd-safe)."""
    small = theta_sq.real < 1e-6  # .real: also valid for complex-step evaluation
    x = torch.where(small, torch.ones_like(theta_sq), theta_sq)
    th = torch.sqrt(x)
    s, c = torch.sin(th), torch.cos(th)
    t2 = theta_sq
    f1 = torch.where(small, 1.0 - t2 / 6.0 + t2**2 / 120.0, s / th)
    f2 = torch.where(small, 0.5 - t2 / 24.0 + t2**2 / 720.0, (1.0 - c) / x)
    f3 = torch.where(small, 1.0 / 6.0 - t2 / 120.0 + t2**2 / 5040.0, (th - s) / (x * th))
    return f1, f2, f3


def arc_transform(curvature: torch.Tensor, length: torch.Tensor
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """Transform ``exp(length·[e3; u])`` of a torsion-free arc.

    ``curvature`` (..., 2) = (u_x, u_y) in 1/m, ``length`` broadcastable to (...) in m.
    Returns rotation (..., 3, 3) and translation (..., 3).
    """
    ax = curvature[..., 0] * length
    ay = curvature[..., 1] * length
    th2 = ax * ax + ay * ay
    f1, f2, f3 = _series_safe(th2)
    one = torch.ones_like(ax)
    rot = torch.stack(
        [
            one + f2 * (ax * ax - th2), f2 * ax * ay, f1 * ay,
            f2 * ax * ay, one + f2 * (ay * ay - th2), -f1 * ax,
            -f1 * ay, f1 * ax, one - f2 * th2,
        ],
        dim=-1,
    ).reshape(ax.shape + (3, 3))
    length_b = length * one
    trans = torch.stack([f2 * ay * length_b, -f2 * ax * length_b, (one - f3 * th2) * length_b], -1)
    return rot, trans


def compose_scan(rot: torch.Tensor, trans: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Inclusive prefix product of transforms along dim 1 (log-depth Hillis–Steele scan)."""
    n = rot.shape[1]
    shift = 1
    while shift < n:
        r_prev, p_prev = rot[:, :-shift], trans[:, :-shift]
        r_tail = mm(r_prev, rot[:, shift:])
        p_tail = p_prev + mv(r_prev, trans[:, shift:])
        rot = torch.cat([rot[:, :shift], r_tail], dim=1)
        trans = torch.cat([trans[:, :shift], p_tail], dim=1)
        shift *= 2
    return rot, trans


def gauss_rule(dtype: torch.dtype, device: torch.device | str) -> torch.Tensor:
    """(2, 3): Gauss fractions on [0, 1] and weights, as a tensor built once per model."""
    return torch.tensor(np.stack([GAUSS_FRACTIONS, GAUSS_WEIGHTS]), dtype=dtype, device=device)


def _arc_integral(rot0: torch.Tensor, pos0: torch.Tensor, curvature: torch.Tensor,
                  length: torch.Tensor, rule: torch.Tensor) -> torch.Tensor:
    """``∫_0^length Ad_{T0·exp(σξ)} B[:, :2] dσ`` (..., 6, 2) by 3-point Gauss quadrature."""
    frac, wts = rule[0], rule[1]
    sig = length.unsqueeze(-1) * frac  # (..., 3)
    e_rot, e_pos = arc_transform(curvature.unsqueeze(-2), sig)  # (..., 3, 3, 3), (..., 3, 3)
    r0 = rot0.unsqueeze(-3)
    rg = mm(r0, e_rot[..., :, :2])  # first two columns of R(σ): (..., 3, 3, 2)
    pg = pos0.unsqueeze(-2) + mv(r0, e_pos)  # (..., 3, 3)
    lin = cross(pg.unsqueeze(-1), rg, dim=-2)
    y = torch.cat([lin, rg], dim=-2)  # (..., 3 gauss, 6, 2)
    return (y * (wts * length.unsqueeze(-1)).unsqueeze(-1).unsqueeze(-1)).sum(-3)


def _spread_modes(y: torch.Tensor, psi: torch.Tensor) -> torch.Tensor:
    """(..., 6, 2) ⊗ ψ (..., m) → (..., 6, 2m) in the [q_x; q_y] column order."""
    out = y.unsqueeze(-1) * psi.unsqueeze(-2).unsqueeze(-2)
    return out.flatten(-2)


def _to_body(rot: torch.Tensor, pos: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Apply ``Ad_T⁻¹`` to base-frame columns ``s`` (..., 6, n)."""
    sv, sw = s[..., :3, :], s[..., 3:, :]
    rt = rot.transpose(-1, -2)
    lin = sv - cross(pos.unsqueeze(-1), sw, dim=-2)
    return torch.cat([mm(rt, lin), mm(rt, sw)], dim=-2)


def midpoint_curvature(q: torch.Tensor, psi_mid: torch.Tensor) -> torch.Tensor:
    """(B, n) modal coefficients, (P, N, m) basis at arc midpoints → (B, N, 2) curvature."""
    m = psi_mid.shape[-1]
    qx, qy = q[..., :m], q[..., m:]
    ux = (psi_mid * qx.unsqueeze(-2)).sum(-1)
    uy = (psi_mid * qy.unsqueeze(-2)).sum(-1)
    return torch.stack([ux, uy], dim=-1)


def node_kinematics(q: torch.Tensor, psi_mid: torch.Tensor, arc_len: torch.Tensor,
                    rule: torch.Tensor) -> Kinematics:
    """Frames and body Jacobians at every node for states ``q`` (B, n)."""
    u = midpoint_curvature(q, psi_mid)  # (B, N, 2)
    e_rot, e_pos = arc_transform(u, arc_len)
    cum_r, cum_p = compose_scan(e_rot, e_pos)  # frames at nodes 1..N
    b = q.shape[0]
    eye = torch.eye(3, dtype=q.dtype, device=q.device).expand(b, 1, 3, 3)
    rot = torch.cat([eye, cum_r], dim=1)
    pos = torch.cat([torch.zeros(b, 1, 3, dtype=q.dtype, device=q.device), cum_p], dim=1)
    y = _arc_integral(rot[:, :-1], pos[:, :-1], u, arc_len.expand(u.shape[:-1]), rule)
    z = _spread_modes(y, psi_mid.expand(b, -1, -1))  # (B, N, 6, n)
    cumulative = torch.cat([torch.zeros_like(z[:, :1]), torch.cumsum(z, dim=1)], dim=1)
    jac = _to_body(rot, pos, cumulative)
    return Kinematics(rot, pos, jac, cumulative, u)


def points_kinematics(kin: Kinematics, nodes: torch.Tensor, psi_mid: torch.Tensor,
                      rule: torch.Tensor, s: torch.Tensor
                      ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Frames and body Jacobians at arbitrary arc lengths ``s`` (B, C) within [0, L].

    Continues the discrete arcs of :func:`node_kinematics` from the node below each point, so
    results at node locations coincide with the node values. Returns R (B,C,3,3), p (B,C,3),
    J (B,C,6,n).
    """
    b, c = s.shape
    nodes_b = nodes.expand(b, -1).contiguous()
    n_arcs = nodes_b.shape[1] - 1
    idx = (torch.searchsorted(nodes_b, s.contiguous(), right=True) - 1).clamp(0, n_arcs - 1)
    delta = s - torch.gather(nodes_b, 1, idx)
    u = torch.gather(kin.curvature, 1, idx.unsqueeze(-1).expand(b, c, 2))
    r0 = torch.gather(kin.rotation, 1, idx.view(b, c, 1, 1).expand(b, c, 3, 3))
    p0 = torch.gather(kin.position, 1, idx.view(b, c, 1).expand(b, c, 3))
    nq = kin.jacobian.shape[-1]
    s0 = torch.gather(kin.cumulative, 1, idx.view(b, c, 1, 1).expand(b, c, 6, nq))
    psi = torch.gather(psi_mid.expand(b, -1, -1), 1,
                       idx.unsqueeze(-1).expand(b, c, psi_mid.shape[-1]))
    e_rot, e_pos = arc_transform(u, delta)
    rot = mm(r0, e_rot)
    pos = p0 + mv(r0, e_pos)
    partial = _spread_modes(_arc_integral(r0, p0, u, delta, rule), psi)
    jac = _to_body(rot, pos, s0 + partial)
    return rot, pos, jac
