"""The model terms the observers use, from one batched ``cycle_terms`` call (MODEL.md §§7–8).

``β = J_θᵀτ + Cᵀq̇ − G − Kq − Dq̇ − Q_f`` (N·m²) with damping and friction as configured, and
the momentum ``p = M q̇`` (N·m²·s).
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from crguard.segments import SegmentParams
from crguard.segments import dynamics as dyn


class ObserverTerms(NamedTuple):
    mass: torch.Tensor  # M (P, n, n)
    beta: torch.Tensor  # β (P, n), N·m²
    momentum: torch.Tensor  # p = M q̇ (P, n), N·m²·s
    terms: dyn.CycleTerms


def observer_terms(params: SegmentParams, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor,
                   include_friction: bool = True, include_damping: bool = True
                   ) -> ObserverTerms:
    """``M``, ``β`` and ``p`` at one state per segment."""
    ct = dyn.cycle_terms(params, q, qd, tau, with_friction=include_friction)
    beta = ct.actuation + ct.coriolis_t_qdot - ct.gravity - ct.stiffness
    if include_damping:
        beta = beta - ct.damping
    if include_friction:
        beta = beta - ct.friction.generalized
    momentum = (ct.mass @ qd.unsqueeze(-1)).squeeze(-1)
    return ObserverTerms(ct.mass, beta, momentum, ct)
