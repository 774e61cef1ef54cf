"""The model terms the observers use, from one batched ``cycle_terms`` call (docs/model.md §§7–8).

``β = J_θᵀτ + Cᵀq̇ − G − Kq − Dq̇ − Q_f`` (N·m²) with damping and friction as configured, and
the momentum ``p = M q̇`` (N·m²·s).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import torch

from crguard.segments import SegmentParams
from crguard.segments import dynamics as dyn
from crguard.segments.evaluator import Evaluator, Geometry


class ObserverTerms(NamedTuple):
    mass: torch.Tensor  # M (P, n, n)
    beta: torch.Tensor  # β (P, n), N·m²
    momentum: torch.Tensor  # p = M q̇ (P, n), N·m²·s
    terms: dyn.CycleTerms | None  # the model call's terms (None: not kept, e.g. played back)


#: a source of observer terms: ``(q, q̇, τ) → ObserverTerms`` for a fixed set of rows
TermsFunction = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], ObserverTerms]


def observer_terms(params: SegmentParams, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor,
                   include_friction: bool = True, include_damping: bool = True
                   ) -> ObserverTerms:
    """``M``, ``β`` and ``p`` at one state per segment."""
    ct = dyn.cycle_terms(params, q, qd, tau, with_friction=include_friction)
    return combine_terms(ct, qd, include_friction, include_damping)


def combine_terms(ct: dyn.CycleTerms, qd: torch.Tensor, include_friction: bool,
                  include_damping: bool) -> ObserverTerms:
    """``β`` and ``p = M q̇`` from a model call's terms (damping and friction as configured)."""
    beta = ct.actuation + ct.coriolis_t_qdot - ct.gravity - ct.stiffness
    if include_damping:
        beta = beta - ct.damping
    if include_friction:
        beta = beta - ct.friction.generalized
    momentum = (ct.mass @ qd.unsqueeze(-1)).squeeze(-1)
    return ObserverTerms(ct.mass, beta, momentum, ct)


class TermsEvaluator:
    """Observer terms for a fixed batch through the segment model's batched evaluator.

    ``compile=True`` compiles the model's cycle function once at build (``torch.compile``;
    tens of seconds, then a fraction of a millisecond per cycle on CPU).
    """

    def __init__(self, params: SegmentParams, batch: int, include_friction: bool = True,
                 include_damping: bool = True, compile: bool = False,
                 geometry: bool = False) -> None:
        self.include_friction = include_friction
        self.include_damping = include_damping
        self._ev = Evaluator(params, batch, compile=compile, with_friction=include_friction,
                             geometry=geometry)
        #: the model terms of the last call (stiffness, gravity, friction, … per row)
        self.last_terms: dyn.CycleTerms | None = None
        if compile:
            self._ev.warm_up()

    @property
    def geometry(self) -> Geometry | None:
        """Frames and disk Jacobians at the last evaluated state (compiled with geometry)."""
        return self._ev.last_geometry

    def set_gravity(self, gravity_base: torch.Tensor) -> None:
        """Gravity per row in its base frame (batch, 3), m/s² (see ``Evaluator.set_gravity``)."""
        self._ev.set_gravity(gravity_base)

    def __call__(self, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor) -> ObserverTerms:
        ct = self._ev.cycle(q, qd, tau)
        self.last_terms = ct
        return combine_terms(ct, qd, self.include_friction, self.include_damping)

    def into_numpy(self, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor,
                   beta: np.ndarray, momentum: np.ndarray) -> torch.Tensor:
        """β and p written into ``beta`` (P, n) and ``momentum`` (P, n, 1) with numpy (CPU
        tensors only); returns M. The same sums as :meth:`__call__`, in its order."""
        ct = self._ev.cycle(q, qd, tau)
        self.last_terms = ct
        np.add(ct.actuation.numpy(), ct.coriolis_t_qdot.numpy(), out=beta)
        beta -= ct.gravity.numpy()
        beta -= ct.stiffness.numpy()
        if self.include_damping:
            beta -= ct.damping.numpy()
        if self.include_friction:
            beta -= ct.friction.generalized.numpy()
        np.matmul(ct.mass.numpy(), qd.numpy()[..., None], out=momentum)
        return ct.mass


def observer_terms_numpy(terms: TermsEvaluator | TermsFunction, q: torch.Tensor,
                         qd: torch.Tensor, tau: torch.Tensor, beta: np.ndarray,
                         momentum: np.ndarray) -> torch.Tensor:
    """β and p of ``terms`` (a TermsEvaluator, or any callable returning ObserverTerms) written
    into ``beta`` (P, n) and ``momentum`` (P, n, 1); returns M. CPU tensors only."""
    if isinstance(terms, TermsEvaluator):
        return terms.into_numpy(q, qd, tau, beta, momentum)
    out = terms(q, qd, tau)
    beta[...] = out.beta.numpy()
    momentum[..., 0] = out.momentum.numpy()
    return out.mass
