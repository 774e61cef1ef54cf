"""Joint force/torque deviation (docs/model.md §9, paper §9); forces in N·m².

    κ̂ = M q̈ + C q̇ + G + K q + D q̇ + Q_f − J_θᵀ τ

with ``q̇, q̈`` from finite differences of the sensed ``q``. ``central`` (default) evaluates at
sample ``k−1`` with ``q̇ = (q_k − q_{k−2})/2dt``, ``q̈ = (q_k − 2q_{k−1} + q_{k−2})/dt²`` and
``τ_{k−1}`` (one sample of delay, O(dt²)); ``backward`` evaluates at ``k`` with backward
differences (O(dt)). ``M`` and ``C q̇`` come from the rigid-body form of the model
(``crguard.segments.rigid_body``: the node Jacobians and one directional derivative of them).
The raw estimate then passes a causal Gaussian FIR (:class:`~.config.FilterConfig`); ``t_estimate``
accounts for the difference delay, not for the filter's group delay (the centre lag, reported
as :attr:`JointForceDeviation.filter_delay_s`).

:class:`RigidBodyModel` evaluates those terms for any number of rows, eagerly or through one
compiled graph of a fixed batch; a study shares one between its simulation and its estimators.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import torch

from crguard.segments import Contacts, SegmentParams
from crguard.segments import dynamics as dyn
from crguard.segments.aot import LazyCompiled, options_for_batch
from crguard.segments.friction import FrictionResult
from crguard.segments.rigid_body import RigidBodyTerms, rigid_body_terms
from crguard.segments.tensorops import mv, tmv

from .base import Estimator
from .config import JfdConfig

#: a source of the rigid-body terms of a fixed set of rows: ``(q, q̇, τ) → RigidBodyTerms``
RigidBodyFunction = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], RigidBodyTerms]


def _terms_tuple(p: dyn.Model, with_friction: bool, derivative: str
                 ) -> Callable[..., tuple[torch.Tensor, ...]]:
    def fn(q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor, s: torch.Tensor,
           w: torch.Tensor) -> tuple[torch.Tensor, ...]:
        t = rigid_body_terms(p, q, qd, tau, Contacts(s, w), with_friction, derivative)
        f = t.friction
        return (t.mass, t.coriolis, t.coriolis_t, t.gravity, f.generalized, f.capstan_torque,
                f.side_tension, f.slack, t.contact)

    return fn


def _terms_from_tuple(x: Sequence[torch.Tensor]) -> RigidBodyTerms:
    return RigidBodyTerms(x[0], x[1], x[2], x[3], FrictionResult(x[4], x[5], x[6], x[7]), x[8])


class RigidBodyModel:
    """:func:`rigid_body_terms` for any number of rows (states), eager or compiled.

    Eager (default): the complex step, all rows in one call. ``compile=True``: forward mode in
    one graph of ``batch`` rows with ``n_contacts`` contacts per row (static shapes, then far
    cheaper per row than eager; docs/performance.md has the figures); more rows are evaluated
    in chunks of ``batch`` (the last one zero-padded), so one graph serves a simulation of
    ``batch`` runs and estimators over any multiple of them. ``backend``: ``"dynamo"`` is
    ``torch.compile`` (tens of seconds to build in every process), ``"aot"`` an AOTInductor
    package from the disk cache the service's evaluator uses (minutes to build once, seconds
    to load after).
    """

    def __init__(self, params: dyn.Model, batch: int, compile: bool = False,
                 with_friction: bool = True, n_contacts: int = 1,
                 backend: str = "dynamo") -> None:
        if backend not in ("dynamo", "aot"):
            raise ValueError(f"backend must be 'dynamo' or 'aot', not {backend!r}")
        self.params = params
        self.batch = int(batch)
        self.compiled = compile
        self.with_friction = with_friction
        dtype, device = params.stiffness.dtype, params.stiffness.device
        self._s0 = torch.zeros(self.batch, n_contacts, dtype=dtype, device=device)
        self._w0 = torch.zeros(self.batch, n_contacts, 6, dtype=dtype, device=device)
        self._fn: Callable[..., Any] | None = None
        if compile and backend == "aot":
            self._fn = LazyCompiled(_terms_tuple(params, with_friction, "forward"),
                                    "rigid_body", options_for_batch(self.batch))
        elif compile:
            # one cache entry per model a process builds (each closes over its own constants)
            dynamo_config = torch._dynamo.config
            dynamo_config.recompile_limit = max(dynamo_config.recompile_limit, 64)
            self._fn = torch.compile(_terms_tuple(params, with_friction, "forward"),
                                     fullgraph=True, dynamic=False,
                                     options={"cpp_wrapper": True})
        self.warmup_s = 0.0

    def is_cached(self) -> bool:
        """Whether :meth:`warm_up` would load the AOTInductor package from the disk cache
        rather than build it (minutes); False unless compiled with ``backend="aot"``."""
        if not isinstance(self._fn, LazyCompiled):
            return False
        n = self.params.n_coords
        q = torch.zeros(self.batch, n, dtype=self._s0.dtype, device=self._s0.device)
        tau = torch.zeros(self.batch, int(self.params.capstan_jac.shape[-2]), dtype=q.dtype,
                          device=q.device)
        return self._fn.is_cached(q, q.clone(), tau, self._s0, self._w0)

    def warm_up(self) -> float:
        """Evaluate once (compiles when compiled); returns the seconds it took."""
        import time

        t0 = time.perf_counter()
        n = self.params.n_coords
        q = torch.zeros(self.batch, n, dtype=self._s0.dtype, device=self._s0.device)
        qd = torch.zeros_like(q)  # a tensor of its own: a compiled graph guards on aliasing
        tau = torch.zeros(self.batch, int(self.params.capstan_jac.shape[-2]), dtype=q.dtype,
                          device=q.device)
        self(q, qd, tau, Contacts(self._s0.clone(), self._w0.clone()))
        self.warmup_s = time.perf_counter() - t0
        return self.warmup_s

    def __call__(self, q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor,
                 contacts: Contacts | None = None) -> RigidBodyTerms:
        with torch.no_grad():  # one grad mode for every call: a compiled graph guards on it
            if self._fn is None:
                return rigid_body_terms(self.params, q, qd, tau, contacts, self.with_friction)
            return self._chunked(self._fn, q, qd, tau, contacts)

    def _chunked(self, fn: Callable[..., Any], q: torch.Tensor, qd: torch.Tensor,
                 tau: torch.Tensor, contacts: Contacts | None) -> RigidBodyTerms:
        rows, b = q.shape[0], self.batch
        outs = []
        for i in range(0, rows, b):
            j = min(i + b, rows)
            args = [q[i:j], qd[i:j], tau[i:j]]
            if contacts is None:
                args += [self._s0[: j - i], self._w0[: j - i]]
            else:
                args += [contacts.s[i:j], contacts.wrench[i:j]]
            if j - i < b:
                args = [torch.cat([a, a.new_zeros((b - (j - i),) + a.shape[1:])]) for a in args]
            else:
                args = [a.contiguous() for a in args]
            outs.append(fn(*args))
        if len(outs) == 1 and rows == b:
            return _terms_from_tuple(outs[0])
        return _terms_from_tuple([torch.cat(parts)[:rows] for parts in zip(*outs, strict=True)])


class JointForceDeviation(Estimator):
    """Inverse-dynamics residual with finite differences and a causal Gaussian filter.

    ``model``: what evaluates the model terms of its rows: a :class:`RigidBodyModel` of these
    parameters (e.g. one compiled graph shared with a simulation) or any callable
    ``(q, q̇, τ) → RigidBodyTerms`` (a replay's precomputed terms); by default the JFD builds
    its own, compiled when ``config.compile``.
    """

    name = "jfd"
    config_model = JfdConfig
    config: JfdConfig
    accepts_known_force = True

    def __init__(self, params: SegmentParams, config: JfdConfig | Mapping[str, Any] | None = None,
                 segment_names: Sequence[str] | None = None, batch: int | None = None,
                 model: RigidBodyModel | RigidBodyFunction | None = None) -> None:
        self._model_override = model
        super().__init__(params, config, segment_names, batch)

    def _build(self) -> None:
        p, n = self.n_segments, self.n_coords
        f = self.config.filter
        self._length = f.length_samples if f.enabled else 1
        # lag-ordered kernel, stored oldest→newest to match the ring window below
        kern = (gaussian_kernel(self._length, f.width, f.centre, self.dtype, self.device)
                if f.enabled else torch.ones(1, dtype=self.dtype, device=self.device))
        self._kernel_oldest_first = kern.flip(0).contiguous()
        self._lag_cumsum = kern.cumsum(0)
        self.filter_delay_s = (f.centre if f.enabled else 0.0) * self.dt
        # doubled ring: sample k stored at pos and pos + L so the last L are contiguous
        self._ring = torch.zeros(2 * self._length, p, n, dtype=self.dtype, device=self.device)
        self._pos = 0
        self._hist = torch.zeros(3, p, n, dtype=self.dtype, device=self.device)  # q_k, k−1, k−2
        self._tau_prev = torch.zeros(p, self.n_actuators, dtype=self.dtype, device=self.device)
        self._known_prev = torch.zeros(p, n, dtype=self.dtype, device=self.device)
        self._count = torch.zeros(p, dtype=torch.long, device=self.device)
        self._raw = torch.zeros(p, n, dtype=self.dtype, device=self.device)
        self._model: RigidBodyModel | RigidBodyFunction = (
            self._model_override or RigidBodyModel(self.params, p, compile=self.config.compile,
                                                   with_friction=self.config.include_friction))
        if (isinstance(self._model, RigidBodyModel) and self._model.compiled
                and self._model.warmup_s == 0.0):
            self._model.warm_up()

    @property
    def model_function(self) -> RigidBodyModel | RigidBodyFunction:
        """What answers this estimator's model calls: ``(q, q̇, τ) → RigidBodyTerms``."""
        return self._model

    def _restart(self, mask: torch.Tensor) -> None:
        self._count[mask] = 0
        self._ring[:, mask] = 0.0

    def _update(self, t: float, q: torch.Tensor, tau: torch.Tensor, qd: torch.Tensor | None,
                ok: torch.Tensor) -> float:
        cfg = self.config
        h = self._hist
        h[2].copy_(h[1])
        h[1].copy_(h[0])
        h[0].copy_(q)
        dt = self.dt
        if cfg.differences == "central":
            q_at, tau_at, known_at = h[1], self._tau_prev, self._known_prev
            qd_at = (h[0] - h[2]) / (2.0 * dt)
            t_est = t - dt
        else:
            q_at, tau_at, known_at = h[0], tau, self.known
            qd_at = (h[0] - h[1]) / dt
            t_est = t
        qdd_at = (h[0] - 2.0 * h[1] + h[2]) / (dt * dt)
        self._raw.copy_(self._inverse_dynamics(q_at, qd_at, qdd_at, tau_at))
        self._raw.sub_(known_at)  # known generalized forces (coupling terms) are not contact
        self._tau_prev.copy_(tau)
        self._known_prev.copy_(self.known)
        self._count.add_(ok.long())
        self._count.masked_fill_(~ok, 0)
        diff_ready = self._count >= 3
        self._raw.masked_fill_(~diff_ready.unsqueeze(-1), 0.0)
        # causal FIR over the raw estimates of the ready samples
        n_ready = (self._count - 2).clamp(min=0)
        length = self._length
        self._ring[self._pos].copy_(self._raw)
        self._ring[self._pos + length].copy_(self._raw)
        window = self._ring[self._pos + 1: self._pos + length + 1]  # oldest → newest
        self._pos = (self._pos + 1) % length
        torch.tensordot(self._kernel_oldest_first, window, dims=1, out=self._force)
        # warm-up: renormalize by the weight of the lags that hold data
        have = n_ready.clamp(max=length)
        mass = torch.where(have > 0, self._lag_cumsum[(have - 1).clamp(min=0)],
                           torch.ones_like(self._lag_cumsum[:1]).expand_as(have))
        self._force.div_(mass.unsqueeze(-1))
        self._force.masked_fill_(~diff_ready.unsqueeze(-1), 0.0)
        self._valid.copy_(n_ready >= length)
        return t_est if math.isfinite(t_est) else t

    def _inverse_dynamics(self, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor,
                          tau: torch.Tensor) -> torch.Tensor:
        return inverse_dynamics(self.params, self._model(q, qd, tau), q, qd, qdd, tau,
                                self.config.include_damping, self.config.include_friction)


def inverse_dynamics(p: SegmentParams, terms: RigidBodyTerms, q: torch.Tensor,
                     qd: torch.Tensor, qdd: torch.Tensor, tau: torch.Tensor,
                     include_damping: bool, include_friction: bool) -> torch.Tensor:
    """``M q̈ + C q̇ + G + K q (+ D q̇) (+ Q_f) − J_θᵀτ`` (…, P, n), N·m², from the model's
    ``terms`` at the states (…, P, n) of P segments (leading sample dimensions broadcast)."""
    out = mv(terms.mass, qdd) + terms.coriolis + terms.gravity + dyn.stiffness_force(p, q)
    out = out - tmv(p.capstan_jac, tau)
    if include_damping:
        out = out + p.damping.unsqueeze(-1) * qd
    if include_friction:
        out = out + terms.friction.generalized
    return out


def gaussian_kernel(length: int, width: float, centre: float, dtype: torch.dtype,
                    device: torch.device) -> torch.Tensor:
    """Weights (length,) over lags 0 (newest) … length−1, normalized to sum 1."""
    lags = torch.arange(length, dtype=dtype, device=device)
    w = torch.exp(-0.5 * ((lags - centre) / width) ** 2)
    return w / w.sum()
