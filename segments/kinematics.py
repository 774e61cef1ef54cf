"""Backbone frames and body Jacobians on a node grid (docs/model.md §§1–2), batched torch.

Each interval is a constant-curvature arc with the modal curvature at its midpoint, so the
interval transform is the exact exponential of a constant twist ``[e3; u]``. The body Jacobian is
the *exact* derivative of these discrete frames: with Ψ held at the midpoint over each arc,

    J(s) = Ad_{T(s)}⁻¹ Σ_arcs ∫_arc Ad_{T(σ)} B dσ Ψ_mid,

whose within-arc integrals use 3-point Gauss–Legendre quadrature (error ~ (h|u|)⁶). Finite
differences of :func:`frames` therefore match :func:`node_jacobians` to rounding, and gravity
built from these Jacobians is the exact gradient of the discrete potential energy.

Shapes: the public functions (:func:`node_kinematics`, :func:`points_kinematics`,
:class:`Kinematics`) take and return batch ``B`` first; ``K`` nodes (``N = K − 1`` arcs);
``n = 2·n_modes``. Internally every field is batch-last (components first, then nodes, then
states; see ``tensorops.batch_last``), which lets compiled loops vectorize over states and
nodes; :func:`node_kinematics_bl` is that form. Twists and Jacobian rows are ``[v; ω]``
(linear first). Arc lengths m, curvatures 1/m.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import torch

from .tensorops import batch_first, batch_last, cross, mm_bl, mv_bl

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
    """Transform ``exp(length·[e3; u])`` of a torsion-free arc (batch-last layout).

    ``curvature`` (2, ...) = (u_x, u_y) in 1/m, ``length`` broadcastable to (...) in m.
    Returns rotation (3, 3, ...) and translation (3, ...).
    """
    ax = curvature[0] * length
    ay = curvature[1] * length
    th2 = ax * ax + ay * ay
    f1, f2, f3 = _series_safe(th2)
    one = torch.ones_like(ax)
    rot = torch.stack(
        [
            one + f2 * (ax * ax - th2), f2 * ax * ay, f1 * ay,
            f2 * ax * ay, one + f2 * (ay * ay - th2), -f1 * ax,
            -f1 * ay, f1 * ax, one - f2 * th2,
        ],
        dim=0,
    ).reshape((3, 3) + ax.shape)
    length_b = length * one
    trans = torch.stack([f2 * ay * length_b, -f2 * ax * length_b, (one - f3 * th2) * length_b], 0)
    return rot, trans


def compose_scan(rot: torch.Tensor, trans: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Inclusive prefix product of transforms (3, 3, N, B), (3, N, B) along the arc dim N.

    Log-depth Hillis–Steele scan.
    """
    n = rot.shape[-2]
    shift = 1
    while shift < n:
        r_prev, p_prev = rot[..., :-shift, :], trans[..., :-shift, :]
        r_tail = mm_bl(r_prev, rot[..., shift:, :])
        p_tail = p_prev + mv_bl(r_prev, trans[..., shift:, :])
        rot = torch.cat([rot[..., :shift, :], r_tail], dim=-2)
        trans = torch.cat([trans[..., :shift, :], p_tail], dim=-2)
        shift *= 2
    return rot, trans


def gauss_rule(dtype: torch.dtype, device: torch.device | str) -> torch.Tensor:
    """(2, 3): Gauss fractions on [0, 1] and weights, as a tensor built once per model."""
    return torch.tensor(np.stack([GAUSS_FRACTIONS, GAUSS_WEIGHTS]), dtype=dtype, device=device)


def _arc_integral(rot0: torch.Tensor, pos0: torch.Tensor, curvature: torch.Tensor,
                  length: torch.Tensor, rule: torch.Tensor) -> torch.Tensor:
    """``∫_0^length Ad_{T0·exp(σξ)} B[:, :2] dσ`` (6, 2, ...) by 3-point Gauss quadrature.

    Batch-last: ``rot0`` (3, 3, ...), ``pos0`` (3, ...), ``curvature`` (2, ...), ``length`` (...).
    """
    shape = (3,) + (1,) * (rot0.dim() - 2)
    frac, wts = rule[0].reshape(shape), rule[1].reshape(shape)
    sig = frac * length  # (3 gauss, ...)
    e_rot, e_pos = arc_transform(curvature.unsqueeze(1), sig)  # (3, 3, 3g, ...), (3, 3g, ...)
    r0 = rot0.unsqueeze(2)
    rg = mm_bl(r0, e_rot[:, :2])  # first two columns of R(σ): (3, 2, 3g, ...)
    pg = pos0.unsqueeze(1) + mv_bl(r0, e_pos)  # (3, 3g, ...)
    lin = cross(pg.unsqueeze(1), rg, dim=0)
    y = torch.cat([lin, rg], dim=0)  # (6, 2, 3g, ...)
    return (y * (wts * length)).sum(2)


def _spread_modes(y: torch.Tensor, psi: torch.Tensor) -> torch.Tensor:
    """(6, 2, ...) ⊗ ψ (m, ...) → (6, 2m, ...) in the [q_x; q_y] column order (batch-last)."""
    return (y.unsqueeze(2) * psi).flatten(1, 2)


def _prefix_sums(z: torch.Tensor) -> torch.Tensor:
    """(..., N, B) → (..., N + 1, B): exclusive-then-inclusive running sums along the arcs.

    A running sum rather than ``torch.cumsum``: inductor has no CPU scan and calls ATen's
    cumsum, which is slow along a non-innermost dimension; the sum fuses into the loops.
    """
    acc = [torch.zeros_like(z[..., 0, :])]
    for k in range(z.shape[-2]):
        acc.append(acc[-1] + z[..., k, :])
    return torch.stack(acc, dim=-2)


def _adjoint_inverse(rot: torch.Tensor, pos: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Apply ``Ad_T⁻¹`` to base-frame columns ``s`` (6, n, ...) (batch-last)."""
    sv, sw = s[:3], s[3:]
    rt = rot.transpose(0, 1)
    lin = sv - cross(pos.unsqueeze(1), sw, dim=0)
    return torch.cat([mm_bl(rt, lin), mm_bl(rt, sw)], dim=0)


def _to_body(rot: torch.Tensor, pos: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Apply ``Ad_T⁻¹`` to base-frame columns ``s`` (..., 6, n); batch-first layout."""
    out = _adjoint_inverse(batch_last(rot, 2), batch_last(pos, 1), batch_last(s, 2))
    return batch_first(out, 2).contiguous()


def midpoint_curvature(q: torch.Tensor, psi_mid: torch.Tensor) -> torch.Tensor:
    """(n, B) modal coefficients, (m, N, P) basis at arc midpoints → (2, N, B) curvature."""
    m = psi_mid.shape[0]
    ux = (psi_mid * q[:m].unsqueeze(1)).sum(0)
    uy = (psi_mid * q[m:].unsqueeze(1)).sum(0)
    return torch.stack([ux, uy], dim=0)


#: component dims of each Kinematics field
_COMPONENTS = (2, 1, 2, 2, 1)


def kinematics_batch_first(kin: Kinematics, contiguous: bool = True) -> Kinematics:
    """A batch-last :class:`Kinematics` (from :func:`node_kinematics_bl`) in the public layout."""
    out = (batch_first(x, c) for x, c in zip(kin, _COMPONENTS, strict=True))
    return Kinematics(*(x.contiguous() if contiguous else x for x in out))


class Arcs(NamedTuple):
    """The first stage of :func:`node_kinematics_bl`: frames and per-arc integrals (batch-last)."""

    rotation: torch.Tensor  # (3, 3, K, B)
    position: torch.Tensor  # (3, K, B)
    integral: torch.Tensor  # (6, 2, N, B) ∫_arc Ad_T B[:, :2] dσ, base frame
    curvature: torch.Tensor  # (2, N, B)


def arcs_bl(q: torch.Tensor, psi_mid: torch.Tensor, arc_len: torch.Tensor, rule: torch.Tensor
            ) -> Arcs:
    """Node frames and arc integrals for ``q`` (n, B), ``psi_mid`` (m, N, P), ``arc_len`` (N, P)."""
    u = midpoint_curvature(q, psi_mid)  # (2, N, B)
    e_rot, e_pos = arc_transform(u, arc_len)
    cum_r, cum_p = compose_scan(e_rot, e_pos)  # frames at nodes 1..N
    b = q.shape[-1]
    eye = torch.eye(3, dtype=q.dtype, device=q.device).view(3, 3, 1, 1).expand(3, 3, 1, b)
    rot = torch.cat([eye, cum_r], dim=-2)
    pos = torch.cat([torch.zeros(3, 1, b, dtype=q.dtype, device=q.device), cum_p], dim=-2)
    y = _arc_integral(rot[..., :-1, :], pos[..., :-1, :], u, arc_len, rule)  # (6, 2, N, B)
    return Arcs(rot, pos, y, u)


def jacobians_bl(arcs: Arcs, psi_mid: torch.Tensor) -> Kinematics:
    """Second stage: body Jacobians from :func:`arcs_bl`; a batch-last :class:`Kinematics`."""
    z = _spread_modes(arcs.integral, psi_mid)  # (6, n, N, B)
    cumulative = _prefix_sums(z)
    jac = _adjoint_inverse(arcs.rotation, arcs.position, cumulative)
    return Kinematics(arcs.rotation, arcs.position, jac, cumulative, arcs.curvature)


def body_twists_bl(arcs: Arcs, psi_mid: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
    """Node body twists ``V = J q̇`` (6, K, B) for rates ``qd`` (n, B), without forming ``J``.

    ``J q̇ = Ad_T⁻¹ Σ_arcs (∫ Ad_T B[:, :2]) u̇_mid``: the arc integrals times the midpoint
    curvature rates, summed along the backbone (6-vectors instead of 6×n columns).
    """
    u_dot = midpoint_curvature(qd, psi_mid)  # (2, N, B)
    spatial = _prefix_sums((arcs.integral * u_dot.unsqueeze(0)).sum(1))  # (6, K, B)
    return _adjoint_inverse(arcs.rotation, arcs.position, spatial.unsqueeze(1)).squeeze(1)


def node_kinematics_bl(q: torch.Tensor, psi_mid: torch.Tensor, arc_len: torch.Tensor,
                       rule: torch.Tensor) -> Kinematics:
    """:func:`node_kinematics` in the batch-last layout: ``q`` (n, B), ``psi_mid`` (m, N, P),
    ``arc_len`` (N, P); fields (3, 3, K, B), (3, K, B), (6, n, K, B), (6, n, K, B), (2, N, B)."""
    return jacobians_bl(arcs_bl(q, psi_mid, arc_len, rule), psi_mid)


def node_kinematics(q: torch.Tensor, psi_mid: torch.Tensor, arc_len: torch.Tensor,
                    rule: torch.Tensor) -> Kinematics:
    """Frames and body Jacobians at every node for states ``q`` (B, n)."""
    kin = node_kinematics_bl(batch_last(q, 1), batch_last(psi_mid, 1), batch_last(arc_len, 0),
                             rule)
    return kinematics_batch_first(kin)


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
    delta = batch_last(s - torch.gather(nodes_b, 1, idx), 0)
    u = batch_last(torch.gather(kin.curvature, 1, idx.unsqueeze(-1).expand(b, c, 2)), 1)
    r0 = batch_last(torch.gather(kin.rotation, 1, idx.view(b, c, 1, 1).expand(b, c, 3, 3)), 2)
    p0 = batch_last(torch.gather(kin.position, 1, idx.view(b, c, 1).expand(b, c, 3)), 1)
    nq = kin.jacobian.shape[-1]
    s0 = batch_last(torch.gather(kin.cumulative, 1, idx.view(b, c, 1, 1).expand(b, c, 6, nq)), 2)
    psi = batch_last(torch.gather(psi_mid.expand(b, -1, -1), 1,
                                  idx.unsqueeze(-1).expand(b, c, psi_mid.shape[-1])), 1)
    e_rot, e_pos = arc_transform(u, delta)
    rot = mm_bl(r0, e_rot)
    pos = p0 + mv_bl(r0, e_pos)
    partial = _spread_modes(_arc_integral(r0, p0, u, delta, rule), psi)
    jac = _adjoint_inverse(rot, pos, s0 + partial)
    return (batch_first(rot, 2).contiguous(), batch_first(pos, 1).contiguous(),
            batch_first(jac, 2).contiguous())
