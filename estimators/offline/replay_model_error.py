"""The running service's model-error thresholds over a logged series (``crguard replay`` with
``thresholds.model_uncertainty`` set, e.g. a service config).

The loop's contact stage bounds the residual a contact-free robot shows when it differs from
its model: ``r_th = noise + f_K·H{|Kq|} + f_G·H{|G|} + f_F·H{|Q_f|} + f_M·|m|``
(:func:`~crguard.estimators.thresholds.model_error_threshold`). The terms come from the
observer's model call. ``H`` is the observer's own lag (:class:`~..thresholds.ResidualLag`),
and ``m`` its inertia response (:class:`~..thresholds.InertiaResponse`). The service glues
them in ``supervisor/estimation_stage.py``; here the same classes are stepped along the
series, per estimator:

- an estimator that gives model terms (the GMO) gets the terms at the logged states
  ``(q_k, (q_k − q_{k−1})/dt, τ_k)``, with zeros where a sample is not finite (as the
  estimators neutralize such rows). For a GMO on a backward difference these are its own
  model calls. A Kalman GMO's calls are at its filtered state, which differs from the logged
  one by about the sensor noise.
- an estimator without model terms (the JFD) gets the noise floor alone, as in the service.

Units: N·m² throughout.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt
import torch

from crguard.segments import SegmentParams
from crguard.segments.evaluator import Evaluator

from ..base import Estimator, EstimatorConfigError
from ..capabilities import LagsResidual, ProvidesModelTerms
from ..config import ThresholdConfig
from ..gmo import MomentumObserver
from ..thresholds import model_error_threshold
from . import series

FloatArray = npt.NDArray[np.float64]


class LoggedTerms:
    """The model terms at every logged state of P segments (T, P, n): ``|Kq|``, ``|G|``,
    ``|Q_f|``, the momentum ``p = M q̇`` and ``Cᵀq̇``."""

    def __init__(self, params: SegmentParams, q: torch.Tensor, tau: torch.Tensor, dt: float,
                 compile: bool, with_friction: bool = True) -> None:
        t_len, p, n = q.shape
        finite = (torch.isfinite(q).all(-1) & torch.isfinite(tau).all(-1)).unsqueeze(-1)
        qs = torch.where(finite, q, torch.zeros_like(q))
        ts = torch.where(finite, tau, torch.zeros_like(tau))
        qd = torch.zeros_like(qs)
        torch.sub(qs[1:], qs[:-1], out=qd[1:])
        qd[1:] *= 1.0 / dt
        qd[1:] *= finite[:-1] & finite[1:]  # from rest again after a non-finite sample
        fields = [np.zeros((t_len, p, n)) for _ in range(5)]
        batch = series.COMPILED_BATCH if compile else series.EAGER_BATCH
        for i in range(p):
            ev = Evaluator(params.select(torch.tensor([i])), batch, compile=compile,
                           with_friction=with_friction)

            def terms(q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor,
                      ev: Evaluator = ev) -> _Terms:
                ct = ev.cycle(q, qd, tau)
                return _Terms(ct.stiffness.abs(), ct.gravity.abs(),
                              ct.friction.generalized.abs(),
                              (ct.mass @ qd.unsqueeze(-1)).squeeze(-1), ct.coriolis_t_qdot)

            got = series.in_batches(terms, [qs[:, i], qd[:, i], ts[:, i]], batch)
            for out, x in zip(fields, got, strict=True):
                out[:, i] = x.numpy()
        self.stiffness, self.gravity, self.friction, self.momentum, self.coriolis_t_qdot = (
            fields)


class _Terms(NamedTuple):
    """One batch of :class:`LoggedTerms`' fields (B, n)."""

    stiffness: torch.Tensor
    gravity: torch.Tensor
    friction: torch.Tensor
    momentum: torch.Tensor
    coriolis_t_qdot: torch.Tensor


def model_error_thresholds(params: SegmentParams, names: Sequence[str],
                           th_cfg: ThresholdConfig, terms: LoggedTerms,
                           estimators: Mapping[str, Estimator],
                           results: Mapping[str, series.Estimates]) -> dict[str, FloatArray]:
    """Per estimator the thresholds (T, P, n) its residual is judged against in the running
    service. ``estimators``: an instance of each (its lag and inertia response are asked of
    it); ``results``: its estimates (whose validity marks the samples the observer counted
    as started)."""
    n = params.n_coords
    noise = np.array(_floors(th_cfg, names, n))  # (P, n) N·m²
    unc = th_cfg.model_uncertainty
    out: dict[str, FloatArray] = {}
    for name, est in estimators.items():
        shape = terms.stiffness.shape
        if not isinstance(est, ProvidesModelTerms):
            out[name] = np.broadcast_to(noise, shape).copy()
            continue
        parts = [terms.stiffness, terms.gravity, terms.friction]
        if isinstance(est, LagsResidual):
            parts = [_lagged(est, x) for x in parts]
        inertia = None
        if unc.inertia and isinstance(est, MomentumObserver):
            inertia = _inertia(est, terms, results[name].valid)
        k, g, f = parts
        out[name] = model_error_threshold(noise, unc, k, g, f, inertia=inertia)
    return out


def _floors(th_cfg: ThresholdConfig, names: Sequence[str], n: int
            ) -> tuple[tuple[float, ...], ...]:
    """Each segment's residual floor, or the config's refusal as the estimators' error."""
    try:
        return th_cfg.floors(names, n)
    except ValueError as exc:
        raise EstimatorConfigError(str(exc)) from exc


def _lagged(est: LagsResidual, x: FloatArray) -> FloatArray:
    """``H{x}`` (T, P, n): the observer's lag stepped along the series."""
    lag = est.residual_lag()
    y = np.empty_like(x)
    for k in range(len(x)):
        y[k] = lag.update(x[k])
    return y


def _inertia(est: MomentumObserver, terms: LoggedTerms, started: np.ndarray) -> FloatArray:
    """The inertia response ``m`` (T, P, n) along the series."""
    tracker = est.inertia_tracker()
    m = np.empty_like(terms.momentum)
    for k in range(len(m)):
        m[k] = tracker.update(terms.momentum[k], terms.coriolis_t_qdot[k], started[k])
    return m


def instances(estimators: Sequence[str], cfg: Mapping[str, Any], params: SegmentParams,
              names: Sequence[str], dt: float) -> dict[str, Estimator]:
    """An eager instance of each replayed estimator at the log's period, to ask for its lag
    and inertia response (the velocity source does not change either: a GMO is built on a
    backward difference here)."""
    from ..registry import resolve_estimator

    out: dict[str, Estimator] = {}
    for name in estimators:
        cls = resolve_estimator(name)
        ecfg = {**(cfg.get(name, {}) or {}), "dt_s": dt}
        if cls is MomentumObserver:
            ecfg["velocity"] = {"source": "backward"}
            ecfg["compile"] = False
        out[name] = cls(params, ecfg, segment_names=list(names))
    return out
