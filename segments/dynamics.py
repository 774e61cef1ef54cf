"""Energies, mass matrix, gravity, Coriolis terms and forward dynamics (docs/model.md §§4, 5, 7).

Pure functions of ``(params, state)`` with a leading batch dimension. Generalized forces are in
N·m per unit curvature (work conjugate to ``q`` in 1/m), i.e. N·m².

    M(q) q̈ + C(q, q̇) q̇ + G(q) + K q + D q̇ + Q_f = J_θᵀ τ + Σ_c J(s_c)ᵀ w_c
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import torch
from torch.func import grad, jvp

from .chain import ChainParams
from .friction import FrictionResult, tendon_friction
from .kinematics import (
    Arcs,
    Kinematics,
    arcs_bl,
    body_twists_bl,
    jacobians_bl,
    kinematics_batch_first,
    node_kinematics,
    node_kinematics_bl,
    points_kinematics,
)
from .params import SegmentParams
from .tensorops import (
    _promote,
    batch_first,
    batch_last,
    cross,
    is_compiling,
    mm_bl,
    mv,
    mv_bl,
    tmv,
    tmv_bl,
)

#: a model the dynamics functions accept: one segment (or a stack) or a coupled chain
Model = SegmentParams | ChainParams

def kinematics(p: Model, q: torch.Tensor) -> Kinematics:
    """Node kinematics of a segment, or of a coupled chain (both node sets, chain Jacobians)."""
    if isinstance(p, ChainParams):
        return p.kinematics(q)  # type: ignore[return-value]
    return node_kinematics(q, p.psi_mid, p.arc_len, p.gauss)


class _Nodes(NamedTuple):
    """Node frames and body Jacobians in the batch-last layout (see ``tensorops.batch_last``)."""

    rotation: torch.Tensor  # (3, 3, K, B)
    position: torch.Tensor  # (3, K, B)
    jacobian: torch.Tensor  # (6, n, K, B)


def _kinematics_both(p: Model, q: torch.Tensor) -> tuple[Kinematics, _Nodes]:
    """Kinematics in the public layout (views, for friction) and the batch-last node terms."""
    if isinstance(p, ChainParams):
        kin = p.kinematics(q)
        return kin, _nodes_bl(kin)  # type: ignore[return-value,arg-type]
    q_bl = batch_last(q, 1).contiguous()  # contiguous: loads along the batch vectorize
    bl = node_kinematics_bl(q_bl, batch_last(p.psi_mid, 1), batch_last(p.arc_len, 0), p.gauss)
    return kinematics_batch_first(bl, contiguous=False), _Nodes(bl.rotation, bl.position,
                                                                bl.jacobian)


def _nodes_bl(kin: Kinematics) -> _Nodes:
    return _Nodes(batch_last(kin.rotation, 2), batch_last(kin.position, 1),
                  batch_last(kin.jacobian, 2))


def friction_terms(p: Model, kin: Kinematics, qd: torch.Tensor,
                   tau: torch.Tensor) -> FrictionResult:
    if isinstance(p, ChainParams):
        return p.friction(kin, qd, tau)  # type: ignore[arg-type]
    return tendon_friction(p, kin, qd, tau)


def _detach(x: Any) -> Any:
    if isinstance(x, torch.Tensor):
        return x.detach()
    if type(x) is tuple:
        return tuple(_detach(v) for v in x)
    return type(x)(*(_detach(v) for v in x))


#: compiled graphs form ``M`` as a GEMM per state up to this batch, as a fused reduction above
GEMM_MASS_MAX_BATCH = 16


def _mass_bl(p: Model, jac: torch.Tensor) -> torch.Tensor:
    """``M = Σ_nodes Jᵀ 𝕄 J + M_A`` (n, n, B) from batch-last Jacobians (6, n, K, B).

    Eager, and compiled at small batches: one GEMM per state, ``(n × 6K)·(6K × n)``. As a fused
    multiply-and-sum, inductor inlines ``𝕄J`` into the reduction and recomputes it for every
    ``(i, j)`` (six times the multiplies, in a scalar loop at batch 1), so the GEMM is the
    cheaper form for the chain's cycle package (n = 12, batch 1). Above
    :data:`GEMM_MASS_MAX_BATCH` the fused form vectorizes over the states (batch-last) and
    needs no transposed copy of ``J``, and is slightly the cheaper per state at large batches
    (docs/performance.md, "Model evaluation", has the figures)."""
    weighted = mm_bl(batch_last(p.node_inertia, 2), jac)  # (6, n, K, B)
    six, n, k = jac.shape[:3]
    batch = math.prod(jac.shape[3:])
    if is_compiling() and batch > GEMM_MASS_MAX_BATCH:  # reduction over (rows, nodes)
        m = (jac.transpose(0, 1).unsqueeze(1) * weighted.transpose(0, 1).unsqueeze(0)).sum((2, 3))
    else:
        a = jac.reshape(six, n, k, -1).permute(3, 1, 0, 2).reshape(-1, n, six * k)
        w = weighted.reshape(six, n, k, -1).permute(3, 0, 2, 1).reshape(-1, six * k, n)
        m = torch.matmul(*_promote(a, w)).permute(1, 2, 0).reshape((n, n) + jac.shape[3:])
    return m + batch_last(p.actuator_mass, 2)


def _gravity_bl(p: Model, nodes: _Nodes, g: torch.Tensor) -> torch.Tensor:
    """``G = ∂V_g/∂q = −Σ Jᵀ [m Rᵀg; m c × Rᵀg]`` (n, B); ``g`` (3, B) or (3, P), batch-last."""
    g_local = tmv_bl(nodes.rotation, g.unsqueeze(1))  # (3, K, B)
    force = batch_last(p.node_mass, 0) * g_local
    moment = cross(batch_last(p.node_mass_com, 1), g_local, dim=0)
    wrench = torch.cat([force, moment], dim=0)  # (6, K, B)
    return -(nodes.jacobian.transpose(0, 1) * wrench).sum((1, 2))


def mass_from_kinematics(p: Model, kin: Kinematics) -> torch.Tensor:
    """``M = Σ_nodes Jᵀ 𝕄 J + M_A`` (B, n, n)."""
    return batch_first(_mass_bl(p, batch_last(kin.jacobian, 2)), 2).contiguous()


def gravity_from_kinematics(p: Model, kin: Kinematics,
                            gravity_base: torch.Tensor | None = None) -> torch.Tensor:
    """``G = ∂V_g/∂q = −Σ Jᵀ [m Rᵀg; m c × Rᵀg]`` (B, n)."""
    g = p.gravity_base if gravity_base is None else gravity_base
    nodes = _nodes_bl(kin)
    return batch_first(_gravity_bl(p, nodes, batch_last(g, 1)), 1).contiguous()


def gravity_potential(p: Model, kin: Kinematics,
                      gravity_base: torch.Tensor | None = None) -> torch.Tensor:
    """``V_g = −Σ gᵀ (m p + R m c)`` (B,), J."""
    g = p.gravity_base if gravity_base is None else gravity_base
    com = kin.position * p.node_mass.unsqueeze(-1) + mv(kin.rotation, p.node_mass_com)
    return -(com.sum(1) * g).sum(-1)


def mass_matrix(p: Model, q: torch.Tensor) -> torch.Tensor:
    return mass_from_kinematics(p, kinematics(p, q))


def stiffness_force(p: Model, q: torch.Tensor) -> torch.Tensor:
    return mv(p.stiffness, q)


def kinetic_energy(p: Model, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
    m = mass_matrix(p, q)
    return 0.5 * (qd * mv(m, qd)).sum(-1)


def total_energy(p: Model, q: torch.Tensor, qd: torch.Tensor,
                 gravity_base: torch.Tensor | None = None) -> torch.Tensor:
    kin = kinematics(p, q)
    m = mass_from_kinematics(p, kin)
    t = 0.5 * (qd * mv(m, qd)).sum(-1)
    v_b = 0.5 * (q * stiffness_force(p, q)).sum(-1)
    return t + v_b + gravity_potential(p, kin, gravity_base)


def coriolis_t_qdot(p: Model, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
    """``Cᵀ q̇ = ∂T/∂q`` (B, n), one reverse-mode gradient of the kinetic energy (§5)."""
    return grad(lambda qq: kinetic_energy(p, qq, qd).sum())(q)


def mass_matrix_rate(p: Model, q: torch.Tensor, qd: torch.Tensor
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(M, Ṁ)`` with ``Ṁ = dM/dq · q̇`` by one forward-mode product."""
    out = jvp(lambda qq: mass_matrix(p, qq), (q,), (qd,))
    return out[0], out[1]


#: complex-step size: derivatives come out exact to rounding (no subtractive cancellation)
_COMPLEX_STEP = 1e-30


def mass_matrix_derivatives(p: Model, q: torch.Tensor, qd: torch.Tensor
                            ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(M, Ṁ, Cᵀq̇)`` from one batched complex-step evaluation of ``M``.

    Every operation in ``M(q)`` is complex-analytic, so ``Im M(q + i h v) / h = (∂M/∂q)·v``
    to rounding for tiny ``h``. One call evaluates ``M`` at ``q + i h q̇`` (giving ``Ṁ``) and at
    ``q + i h e_k`` for every coordinate (giving ``∂M/∂q_k`` and ``Cᵀq̇ = ½ q̇ᵀ ∂M/∂q_k q̇``).
    On CPU this is several times faster than reverse plus forward mode for small batches,
    where operator-call overhead dominates.
    """
    b, n = q.shape
    eye = torch.eye(n, dtype=q.dtype, device=q.device)
    dirs = torch.cat([qd.unsqueeze(1), eye.expand(b, n, n)], 1)  # (B, n+1, n)
    qc = torch.complex(q.unsqueeze(1).expand(b, n + 1, n), _COMPLEX_STEP * dirs)
    pc = p
    if p.node_mass.shape[0] > 1:
        if isinstance(p, ChainParams):
            raise ValueError("stacked chains are not supported; evaluate one chain per call")
        rows = torch.arange(p.node_mass.shape[0], device=q.device).repeat_interleave(n + 1)
        pc = p.select(rows)
    nodes = _kinematics_both(pc, qc.reshape(b * (n + 1), n))[1]
    mc = batch_first(_mass_bl(pc, nodes.jacobian), 2).reshape(b, n + 1, n, n)
    m = mc[:, 0].real
    dm = mc.imag / _COMPLEX_STEP
    ctqd = 0.5 * (qd[:, None, :, None] * dm[:, 1:] * qd[:, None, None, :]).sum((-1, -2))
    return m, dm[:, 0], ctqd


def coriolis_qdot(p: Model, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
    """``C q̇ = Ṁ q̇ − Cᵀ q̇`` (§5)."""
    _, m_dot, ctqd = mass_matrix_derivatives(p, q, qd)
    return mv(m_dot, qd) - ctqd


def christoffel_coriolis(p: Model, q: torch.Tensor, qd: torch.Tensor) -> torch.Tensor:
    """Explicit ``C`` (B, n, n) from Christoffel symbols of ``∂M/∂q`` (tests only; slow)."""
    dm = torch.func.vmap(torch.func.jacfwd(lambda qq: mass_matrix(p, qq.unsqueeze(0))[0]))(q)
    # dm[b, i, j, k] = ∂M_ij/∂q_k ; c_ijk = ½(∂M_ij/∂q_k + ∂M_ik/∂q_j − ∂M_jk/∂q_i)
    c = 0.5 * (dm + dm.permute(0, 1, 3, 2) - dm.permute(0, 3, 1, 2))
    return (c * qd[:, None, None, :]).sum(-1)


def contact_generalized_force(p: Model, q: torch.Tensor, s_c: torch.Tensor,
                              wrench: torch.Tensor, kin: Kinematics | None = None
                              ) -> torch.Tensor:
    """``κ = Σ_c J(s_c)ᵀ w_c``; ``s_c`` (B, C) m, ``wrench`` (B, C, 6) in the local disk frame.

    For a coupled chain ``s_c`` is the arc length along the whole chain (proximal first).
    """
    kin = kinematics(p, q) if kin is None else kin
    if isinstance(p, ChainParams):
        jac = p.chain_points_jacobian(kin, s_c)  # type: ignore[arg-type]
    else:
        _, _, jac = points_kinematics(kin, p.nodes, p.psi_mid, p.gauss, s_c)
    return tmv(jac, wrench).sum(1)


class Contacts(NamedTuple):
    """Contact wrenches: arc lengths (B, C) m and local-frame wrenches (B, C, 6) [N; N·m]."""

    s: torch.Tensor
    wrench: torch.Tensor


def forward_dynamics(p: Model, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor,
                     contacts: Contacts | None = None, gravity_base: torch.Tensor | None = None,
                     with_friction: bool = True) -> torch.Tensor:
    """``q̈`` (B, n) for capstan torques ``tau`` (B, 2) N·m and optional contact wrenches."""
    kin = kinematics(p, q)
    m, m_dot, ctqd = mass_matrix_derivatives(p, q, qd)
    cqd = mv(m_dot, qd) - ctqd
    rhs = tmv(p.capstan_jac, tau)
    rhs = rhs - cqd - gravity_from_kinematics(p, kin, gravity_base) - stiffness_force(p, q)
    rhs = rhs - p.damping.unsqueeze(-1) * qd
    if with_friction:
        rhs = rhs - friction_terms(p, kin, qd, tau).generalized
    if contacts is not None:
        rhs = rhs + contact_generalized_force(p, q, contacts.s, contacts.wrench, kin)
    return torch.linalg.solve(m, rhs)


class CycleTerms(NamedTuple):
    """One state's model terms for the observers (all (B, …))."""

    mass: torch.Tensor  # M (B, n, n)
    coriolis_t_qdot: torch.Tensor  # Cᵀq̇ (B, n)
    gravity: torch.Tensor  # G (B, n)
    stiffness: torch.Tensor  # K q (B, n)
    damping: torch.Tensor  # D q̇ (B, n)
    friction: FrictionResult
    actuation: torch.Tensor  # J_θᵀ τ (B, n)


def cycle_terms(p: Model, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor,
                gravity_base: torch.Tensor | None = None, with_friction: bool = True,
                derivatives: str = "autograd") -> CycleTerms:
    """Everything the momentum observer needs at one state, in one pass.

    :func:`cycle_terms_and_kinematics` also returns the node kinematics it used.
    """
    return cycle_terms_and_kinematics(p, q, qd, tau, gravity_base, with_friction,
                                      derivatives)[0]


def cycle_terms_and_kinematics(p: Model, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor,
                               gravity_base: torch.Tensor | None = None,
                               with_friction: bool = True, derivatives: str = "autograd"
                               ) -> tuple[CycleTerms, Kinematics]:
    """:func:`cycle_terms` and the node kinematics at ``q`` (a :class:`ChainKinematics` for a
    chain): frames and Jacobians for contact localization without a second evaluation.

    ``derivatives="autograd"``: ``Cᵀq̇`` is the gradient of the kinetic energy written as
    ``½ Σ_nodes Vᵀ𝕄V`` with the node twists formed from the arc integrals (for a chain,
    :meth:`ChainParams.twist_energy`), so the reverse pass never forms the Jacobians; the
    frames and arcs of that pass then give ``J``, ``M`` and gravity forward only
    (``torch.func.grad`` with auxiliary outputs; compiles to one graph). ``"complex"``: one
    batched complex-step evaluation of ``M`` (:func:`mass_matrix_derivatives`), cheaper in
    eager mode at small batches.
    """
    if derivatives == "complex":
        m, _, ctqd = mass_matrix_derivatives(p, q, qd)
        kin, nodes = _kinematics_both(p, q)
    elif derivatives == "autograd" and isinstance(p, SegmentParams):
        # T = ½ Σ_nodes Vᵀ 𝕄 V with the node twists V = J q̇ formed without J (6-vectors along
        # the backbone), so the reverse pass runs through frames and arc integrals only; M and
        # the Jacobians come after it, forward only, from the same frames. (M_A is constant.)
        psi = batch_last(p.psi_mid, 1)
        qd_bl = batch_last(qd, 1).contiguous()
        inertia = batch_last(p.node_inertia, 2)

        def twist_energy(qq: torch.Tensor) -> tuple[torch.Tensor, Arcs]:
            arcs = arcs_bl(batch_last(qq, 1).contiguous(), psi, batch_last(p.arc_len, 0), p.gauss)
            v = body_twists_bl(arcs, psi, qd_bl)
            return 0.5 * (v * mv_bl(inertia, v)).sum(), arcs

        ctqd, arcs = grad(twist_energy, has_aux=True)(q)
        kin_bl = jacobians_bl(_detach(arcs), psi)
        nodes = _Nodes(kin_bl.rotation, kin_bl.position, kin_bl.jacobian)
        kin = kinematics_batch_first(kin_bl, contiguous=False)
        m = batch_first(_mass_bl(p, kin_bl.jacobian), 2).contiguous()
    elif derivatives == "autograd" and isinstance(p, ChainParams):
        # coupled chain: the same twist energy over both segments (ChainParams.twist_energy)
        chain = p

        def chain_energy(qq: torch.Tensor) -> tuple[torch.Tensor, Any]:
            return chain.twist_energy(qq, qd)

        ctqd, arcs = grad(chain_energy, has_aux=True)(q)
        chain_kin = chain.kinematics(q, local=chain.local_kinematics(_detach(arcs)))
        kin = chain_kin  # type: ignore[assignment]
        nodes = _nodes_bl(kin)
        m = batch_first(_mass_bl(p, nodes.jacobian), 2).contiguous()
    else:
        raise ValueError(f"derivatives must be 'autograd' or 'complex', not {derivatives!r}")
    g = p.gravity_base if gravity_base is None else gravity_base
    g = batch_first(_gravity_bl(p, nodes, batch_last(g, 1).contiguous()), 1).contiguous()
    fr = friction_terms(p, kin, qd, tau) if with_friction else None
    if fr is None:
        fr = FrictionResult.zeros_like(q, tau)
    return CycleTerms(
        mass=m,
        coriolis_t_qdot=ctqd,
        gravity=g,
        stiffness=stiffness_force(p, q),
        damping=p.damping.unsqueeze(-1) * qd,
        friction=fr,
        actuation=tmv(p.capstan_jac, tau),
    ), kin
