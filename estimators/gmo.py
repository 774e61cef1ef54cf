"""Generalized momentum observer in modal space (docs/model.md §8, paper §6); forces in N·m².

Per cycle ``k`` (period ``dt``), with ``p = M(q) q̇`` and
``β = J_θᵀτ + Cᵀq̇ − G − Kq − Dq̇ − Q_f (+ known coupling forces)`` integrated by the
trapezoidal rule:

    ΔS_k = (p_k − p_{k−1}) − (½(β_k + β_{k−1}) + r_{k−1}) dt
    none:     r_k = r_{k−1} + K_o ΔS_k          (ṙ = K_o(κ − r): first-order lag 1/K_o)
    reset:    the same, with r set to 0 every n_w cycles (dips, re-converges with 1/K_o)
    sliding:  r_k = K_o Σ_{j=k−n_w+1}^{k} ΔS_j  (DC gain K_o T_w/(1 + K_o T_w), T_w = n_w dt)

The residual starts at zero on the first sample after a (re)start, i.e. assumes no contact
then. One batched ``cycle_terms`` call per cycle evaluates all P segments.

``residual_filter`` (order 1 or 2) reports ``r`` through that many first-order low-pass
sections ``y += a (x − y)``, ``a = 1 − e^{−dt/T}``, outside the recursion (which keeps using
the unfiltered ``r_{k−1}``). One scalar filter for every coordinate: it quiets a
backward-difference velocity's residual without turning it, so the residual keeps the
direction localization reads (a velocity filter whose lag differs per direction does not).

On the CPU the update after the model call (``β``, ``p``, the recursion and its masks) runs in
numpy on views of the same buffers (:class:`_NumpyUpdate`): the same operations in the same
order, so the two paths agree to rounding, at a fraction of the cost of the ~20 small torch
calls it replaces, whose dispatch overhead is a real-time budget item at 1 kHz
(docs/performance.md has the figures).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from crguard.segments import SegmentParams
from crguard.segments.dynamics import CycleTerms
from crguard.segments.evaluator import Geometry

from .base import Estimator
from .capabilities import (
    LagsResidual,
    ProvidesModelTerms,
    ReportsInertiaResponse,
    TakesGravity,
    TakesVelocity,
)
from .config import GmoConfig
from .model_terms import TermsEvaluator, TermsFunction, observer_terms_numpy
from .thresholds import InertiaResponse, ResidualLag, filter_sections
from .velocity import BackwardDifference, GivenVelocity, VelocitySource


class MomentumObserver(Estimator, TakesVelocity, ProvidesModelTerms, ReportsInertiaResponse,
                       LagsResidual, TakesGravity):
    """Discrete GMO with diagonal gain, configurable window and velocity source."""

    name = "gmo"
    config_model = GmoConfig
    accepts_known_force = True
    provides_geometry = True
    config: GmoConfig

    def __init__(self, params: SegmentParams, config: GmoConfig | Mapping[str, Any] | None = None,
                 segment_names: Sequence[str] | None = None,
                 velocity: VelocitySource | None = None, batch: int | None = None,
                 geometry: bool = False, terms: TermsFunction | None = None) -> None:
        """``terms``: the model terms' source in place of the observer's own evaluator, a
        callable ``(q, q̇, τ) → ObserverTerms`` for its rows (a study's shared model, a
        replay's precomputed terms); ``geometry`` and ``compile`` then do not apply."""
        self._velocity_override = velocity
        self._want_geometry = geometry
        self._terms_override = terms
        super().__init__(params, config, segment_names, batch)

    def _build(self) -> None:
        p, n = self.n_segments, self.n_coords
        cfg = self.config
        gains = cfg.gain_per_s if isinstance(cfg.gain_per_s, tuple) else (cfg.gain_per_s,) * n
        if len(gains) != n:
            from .base import EstimatorConfigError

            raise EstimatorConfigError(
                f"gain_per_s has {len(gains)} values for {n} generalized coordinates")
        self.gain = torch.tensor(gains, dtype=self.dtype, device=self.device)
        z = torch.zeros(p, n, dtype=self.dtype, device=self.device)
        filt = cfg.residual_filter
        #: the residual's low-pass sections (order, P, n), the last one reported; None: off
        self._stages = (torch.zeros(filt.order, p, n, dtype=self.dtype, device=self.device)
                        if filt.order else None)
        self._filter_a = 1.0 - math.exp(-self.dt / filt.time_constant_s)
        # the residual is the estimate, unless it is filtered for reporting
        self._r = self._force if self._stages is None else z.clone()
        self._p_prev = z.clone()
        self._beta_prev = z.clone()
        self._ds = z.clone()
        self._count = torch.zeros(p, dtype=torch.long, device=self.device)
        kind = cfg.window.kind
        self._n_w = cfg.window.n_w
        self._ring = (torch.zeros(self._n_w, p, n, dtype=self.dtype, device=self.device)
                      if kind == "sliding" else None)
        self._pos = 0
        self.velocity = self._velocity_override or self._make_velocity()
        self._terms: TermsEvaluator | TermsFunction = (
            self._terms_override if self._terms_override is not None else TermsEvaluator(
                self.params, p, cfg.include_friction, cfg.include_damping, cfg.compile,
                self._want_geometry))
        #: the inertia error's residual, tracked once asked (track_inertia)
        self._inertia: InertiaResponse | None = None
        #: the numpy update on the CPU (None: the torch update; set it None to force that)
        self.numpy_update: _NumpyUpdate | None = (
            _NumpyUpdate(self) if self.device.type == "cpu" else None)

    def _make_velocity(self) -> VelocitySource:
        src = self.config.velocity.source
        if src == "given":
            return GivenVelocity(self.n_segments, self.device)
        if src == "backward":
            return BackwardDifference(self.n_segments, self.n_coords, self.dt, self.dtype,
                                      self.device)
        from .state_estimation import KalmanStateEstimator

        kcfg = self.config.velocity.kalman
        kdict = {} if kcfg is None else kcfg.model_dump()
        kdict["dt_s"] = self.dt
        return KalmanStateEstimator(self.params, kdict,
                                    batch=self.n_segments).as_velocity_source()

    @property
    def model_function(self) -> TermsEvaluator | TermsFunction:
        """What answers this observer's model calls: ``(q, q̇, τ) → ObserverTerms``."""
        return self._terms

    def geometry(self) -> Geometry | None:
        """Frames and disk Jacobians at the (filtered) state of the last step, from the same
        compiled model call as the residual (None unless built with ``geometry=True`` and
        ``compile``)."""
        terms = self._terms
        return terms.geometry if isinstance(terms, TermsEvaluator) else None

    def model_terms(self) -> CycleTerms | None:
        """The model terms of the last step's model call (stiffness ``Kq``, gravity, friction,
        … per row, N·m²), for thresholds that follow the state; None before the first step or
        with a study's injected evaluator."""
        terms = self._terms
        return terms.last_terms if isinstance(terms, TermsEvaluator) else None

    def track_inertia(self) -> None:
        if self._inertia is None:
            self._inertia = self.inertia_tracker()

    def inertia_tracker(self) -> InertiaResponse:
        """A new inertia response of this observer's rows (its gain, period and residual
        filter), for a caller that steps it itself (a replay over a whole series)."""
        filt = self.config.residual_filter
        return InertiaResponse(self.gain.cpu().numpy(), self.dt, self.n_segments, filt.order,
                               self._filter_a)

    def inertia_response(self) -> np.ndarray | None:
        return None if self._inertia is None else self._inertia.response

    def residual_lag(self) -> ResidualLag:
        """The plain recursion's lag ``1/K_o`` and the residual filter (a window's dips and
        sliding sums are not modelled: the lag bounds the plain observer)."""
        filt = self.config.residual_filter
        return ResidualLag(self.gain.cpu().numpy(), self.dt, self.n_segments, filt.order,
                           self._filter_a)

    def _coriolis_t_qdot(self) -> np.ndarray | None:
        """``Cᵀq̇`` of the last model call on the host (None: the terms source keeps none)."""
        terms = self._terms
        last = terms.last_terms if isinstance(terms, TermsEvaluator) else None
        return None if last is None else last.coriolis_t_qdot.cpu().numpy()

    def set_gravity(self, gravity_base: torch.Tensor) -> None:
        """Gravity in each row's base frame (rows, 3), m/s²: rows watching robots on bases
        mounted differently from the robot file's (the model's gravity is an input of its
        compiled call)."""
        terms = self._terms
        if not isinstance(terms, TermsEvaluator):
            raise TypeError("set_gravity needs the observer's own model evaluator")
        terms.set_gravity(gravity_base)

    def _restart(self, mask: torch.Tensor) -> None:
        self._count[mask] = 0
        self._r[mask] = 0.0
        if self._stages is not None:
            self._stages[:, mask] = 0.0
        if self._ring is not None:
            self._ring[:, mask] = 0.0
        self.velocity.restart(mask)

    def _update(self, t: float, q: torch.Tensor, tau: torch.Tensor, qd: torch.Tensor | None,
                ok: torch.Tensor) -> float:
        cfg = self.config
        q_used, qd_used, ready = self.velocity.estimate(q, tau, qd)
        if self.numpy_update is not None:
            self.numpy_update(q_used, qd_used, tau, ready, ok)
            return t
        ready = ready & ok
        terms = self._terms(q_used, qd_used, tau)
        # known generalized forces (coupling terms) belong to β like the actuation
        beta = terms.beta + self.known if self._known_set else terms.beta
        self.velocity.observe_terms(terms.mass, beta)
        started = (self._count > 0) & ready
        # ΔS_k = (p_k − p_{k−1}) − (½(β_k + β_{k−1}) + r_{k−1}) dt
        torch.sub(terms.momentum, self._p_prev, out=self._ds)
        self._ds.sub_(self.dt * (0.5 * (beta + self._beta_prev) + self._r))
        self._ds.masked_fill_(~started.unsqueeze(-1), 0.0)
        kind = cfg.window.kind
        if self._ring is not None:
            self._ring[self._pos].copy_(self._ds)
            self._pos = (self._pos + 1) % self._n_w
            torch.sum(self._ring, dim=0, out=self._r)
            self._r.mul_(self.gain)
        else:
            self._r.addcmul_(self.gain.expand_as(self._ds), self._ds)
            if kind == "reset":
                hit = started & (self._count % self._n_w == 0)
                self._r.masked_fill_(hit.unsqueeze(-1), 0.0)
        self._r.masked_fill_(~started.unsqueeze(-1), 0.0)
        if self._stages is not None:
            x = self._r
            for stage in self._stages:
                stage.add_(self._filter_a * (x - stage))
                stage.masked_fill_(~started.unsqueeze(-1), 0.0)
                x = stage
            self._force.copy_(x)
        if self._inertia is not None:
            cor = None if terms.terms is None else terms.terms.coriolis_t_qdot.cpu().numpy()
            self._inertia.update(terms.momentum.cpu().numpy(), cor, started.cpu().numpy())
        self._p_prev.copy_(terms.momentum)
        self._beta_prev.copy_(beta)
        self._count.add_(ready.long())
        self._count.masked_fill_(~ready, 0)
        if not bool(ok.all()):
            self.velocity.restart(~ok)
        self._valid.copy_(started)
        return t


class _NumpyUpdate:
    """:meth:`MomentumObserver._update` after the velocity estimate, in numpy on views of the
    observer's torch buffers (CPU only): the torch path's operations in its order."""

    def __init__(self, obs: MomentumObserver) -> None:
        self.obs = obs
        p, n = obs.n_segments, obs.n_coords
        self.dt = obs.dt
        self.r = obs._r.numpy()
        self.p_prev = obs._p_prev.numpy()
        self.beta_prev = obs._beta_prev.numpy()
        self.ds = obs._ds.numpy()
        self.count = obs._count.numpy()
        self.valid = obs._valid.numpy()
        self.known = obs.known.numpy()
        self.gain = obs.gain.numpy()
        self.ring = obs._ring.numpy() if obs._ring is not None else None
        self.stages = obs._stages.numpy() if obs._stages is not None else None
        self.force = obs._force.numpy()
        self.filter_a = obs._filter_a
        self.beta_t = torch.zeros(p, n, dtype=obs.dtype)
        self.beta = self.beta_t.numpy()
        self.momentum = np.zeros((p, n, 1), dtype=self.beta.dtype)
        self.tmp = np.zeros((p, n), dtype=self.beta.dtype)
        self.started = np.zeros(p, dtype=bool)
        self.not_started = np.zeros((p, 1), dtype=bool)  # broadcasts over coordinates
        self.ready = np.zeros(p, dtype=bool)
        self.reset_window = obs.config.window.kind == "reset"

    def __call__(self, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor,
                 ready_t: torch.Tensor, ok_t: torch.Tensor) -> None:
        obs = self.obs
        beta, tmp, ds, r = self.beta, self.tmp, self.ds, self.r
        # β = J_θᵀτ + Cᵀq̇ − G − Kq (− Dq̇) (− Q_f) (+ known), p = M q̇
        mass = observer_terms_numpy(obs._terms, q, qd, tau, beta, self.momentum)
        if obs._known_set:
            beta += self.known
        momentum = self.momentum[..., 0]
        obs.velocity.observe_terms(mass, self.beta_t)
        ready, started = self.ready, self.started
        np.logical_and(ready_t.numpy(), ok_t.numpy(), out=ready)
        np.greater(self.count, 0, out=started)
        started &= ready
        # ΔS_k = (p_k − p_{k−1}) − (½(β_k + β_{k−1}) + r_{k−1}) dt
        np.subtract(momentum, self.p_prev, out=ds)
        np.add(beta, self.beta_prev, out=tmp)
        tmp *= 0.5
        tmp += r
        tmp *= self.dt
        ds -= tmp
        not_started = self.not_started
        np.logical_not(started[:, None], out=not_started)
        np.copyto(ds, 0.0, where=not_started)
        if self.ring is not None:
            self.ring[obs._pos] = ds
            obs._pos = (obs._pos + 1) % obs._n_w
            np.sum(self.ring, axis=0, out=r)
            r *= self.gain
        else:
            np.multiply(self.gain, ds, out=tmp)
            r += tmp
            if self.reset_window:
                hit = started & (self.count % obs._n_w == 0)
                r[hit] = 0.0
        np.copyto(r, 0.0, where=not_started)
        if self.stages is not None:
            np.copyto(self.force, filter_sections(r, self.stages, self.filter_a, tmp,
                                                  not_started))
        if obs._inertia is not None:
            obs._inertia.update(momentum, obs._coriolis_t_qdot(), started)
        self.p_prev[...] = momentum
        self.beta_prev[...] = beta
        self.count += ready
        self.count *= ready  # a row not ready restarts its count
        ok = ok_t.numpy()
        if not ok.all():
            obs.velocity.restart(torch.from_numpy(~ok))
        self.valid[...] = started
