"""Rigid-body form of the model terms ``M, C q̇, Cᵀq̇, G`` from node Jacobians (docs/model.md §4–5).

Every node is a rigid body with spatial inertia 𝕄_i about its frame and body twist
``V_i = J_i q̇``. :func:`rigid_body_terms` evaluates the Euler–Lagrange terms from one
kinematics evaluation and one directional derivative of the Jacobians (instead of the n + 1
complex-step directions of ``dynamics.mass_matrix_derivatives``), for a segment, a stack of
segments or a coupled chain, batch first. The joint-force-deviation estimator and the studies
use it (``estimators/jfd.py``); ``tests/estimators/test_jfd.py`` checks it against the
Lagrangian terms.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch

from . import dynamics as dyn
from .dynamics import Contacts
from .friction import FrictionResult
from .tensorops import cross, is_compiling

#: complex-step size: the directional derivative comes out exact to rounding
_COMPLEX_STEP = 1e-30


class RigidBodyTerms(NamedTuple):
    """Model terms at a batch of states (B rows), N·m² unless noted."""

    mass: torch.Tensor  # M (B, n, n)
    coriolis: torch.Tensor  # C q̇ (B, n)
    coriolis_t: torch.Tensor  # Cᵀ q̇ = ∂T/∂q (B, n)
    gravity: torch.Tensor  # G (B, n)
    friction: FrictionResult  # Q_f, capstan friction torques (zeros when left out)
    contact: torch.Tensor  # κ = Σ_c J(s_c)ᵀ w_c (B, n) of the given contacts (zeros: none)


def _node_products(jac: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """``J v`` for Jacobians (B, …, 6, n) and one vector (B, n) per row: (B, …, 6)."""
    if is_compiling():  # fused multiply-and-sum (see segments.tensorops)
        return (jac * v.view(v.shape[0], *(1,) * (jac.dim() - 2), v.shape[1])).sum(-1)
    b, n = v.shape
    return torch.bmm(jac.reshape(b, -1, n), v.unsqueeze(-1)).view(jac.shape[:-1])


def _node_sum_t(jac: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """``Σ_nodes J_kᵀ x_k`` for Jacobians (B, K, 6, n) and vectors (B, K, 6): (B, n)."""
    if is_compiling():
        return (jac * x.unsqueeze(-1)).sum((1, 2))
    b, n = jac.shape[0], jac.shape[-1]
    return torch.bmm(x.reshape(b, 1, -1), jac.reshape(b, -1, n)).view(b, n)


def _real(x: Any) -> Any:
    """Real parts of a (nested) tuple of tensors, e.g. a chain's kinematics."""
    if isinstance(x, torch.Tensor):
        return x.real
    return type(x)(*(_real(v) for v in x))


def rigid_body_terms(p: dyn.Model, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor,
                     contacts: Contacts | None = None, with_friction: bool = True,
                     derivative: str = "complex") -> RigidBodyTerms:
    """``M, C q̇, Cᵀq̇, G, Q_f`` (and contact forces) from one kinematics evaluation.

    Every node is a rigid body with spatial inertia 𝕄_i about its frame and body twist
    ``V_i = J_i q̇``; with ``J̇_i = (∂J_i/∂q)·q̇`` the Euler–Lagrange terms of
    ``T = ½ Σ V_iᵀ 𝕄_i V_i`` (+ the constant actuator inertia) are

        C q̇  = Σ J_iᵀ (𝕄_i J̇_i q̇ − ad_{V_i}ᵀ 𝕄_i V_i)
        Cᵀq̇ = ∂T/∂q = Σ (J̇_i + ad_{V_i} J_i)ᵀ 𝕄_i V_i

    (the structure equation of body Jacobians, ``∂_j J_k − ∂_k J_j = −ad_{J_j} J_k``, turns
    ``∂V/∂q`` into ``J̇ + ad_V J``). They equal the Lagrangian terms of
    ``dynamics.mass_matrix_derivatives`` to ~1e-12 relative, with one directional derivative
    instead of n + 1. ``derivative``: ``"complex"`` (one complex-step evaluation along ``q̇``;
    the cheaper one in eager mode) or ``"forward"`` (forward mode, ``torch.func.jvp``; the one
    that compiles). Twists are ``[v; ω]``, so ``ad_V = [[ω̂, v̂], [0, ω̂]]``.
    """
    if derivative == "complex":
        kc = dyn.kinematics(p, torch.complex(q, _COMPLEX_STEP * qd))
        kin = _real(kc)
        jac_rate = kc.jacobian.imag / _COMPLEX_STEP
    elif derivative == "forward":
        kin, dkin = torch.func.jvp(lambda x: dyn.kinematics(p, x), (q,), (qd,))[:2]
        jac_rate = dkin.jacobian
    else:
        raise ValueError(f"derivative must be 'complex' or 'forward', not {derivative!r}")
    jac = kin.jacobian  # (B, K, 6, n)
    inertia = p.node_inertia.unsqueeze(-3)  # (P, K, 1, 6, 6)
    # twists V and J̇ q̇ of every node side by side: (B, K, 2, 6)
    rates = _node_products(torch.stack([jac, jac_rate], 2), qd)
    # 𝕄 V and 𝕄 J̇ q̇ (small products as multiply-and-sum: the same in eager and compiled)
    momenta = (inertia * rates.unsqueeze(-2)).sum(-1)
    twist, momentum, bias = rates[:, :, 0], momenta[:, :, 0], momenta[:, :, 1]
    lin, ang = twist[..., :3], twist[..., 3:]
    force, moment = momentum[..., :3], momentum[..., 3:]
    coadjoint = torch.cat([-cross(ang, force), -cross(lin, force) - cross(ang, moment)], -1)
    coriolis = _node_sum_t(jac, bias - coadjoint)
    coriolis_t = _node_sum_t(jac_rate, momentum) + _node_sum_t(jac, coadjoint)
    fr = (dyn.friction_terms(p, kin, qd, tau) if with_friction
          else FrictionResult.zeros_like(q, tau))
    kappa = (torch.zeros_like(q) if contacts is None else
             dyn.contact_generalized_force(p, q, contacts.s, contacts.wrench, kin))
    return RigidBodyTerms(dyn.mass_from_kinematics(p, kin), coriolis, coriolis_t,
                          dyn.gravity_from_kinematics(p, kin), fr, kappa)
