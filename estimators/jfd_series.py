"""The joint-force deviation over a whole series at once (``crguard replay``'s path).

:class:`~.jfd.JointForceDeviation` steps one sample at a time: finite differences of the last
three ``q``, the inverse dynamics there (:func:`~.jfd.inverse_dynamics`), and a causal Gaussian
FIR over those raw estimates, renormalized while it fills. None of it feeds back, so over a log
known in advance the states of every sample are found first, the model is evaluated for all of
them in batches, and the FIR runs along time at once (``scipy.signal.lfilter``): the stepped
estimator's sums in another order, equal to rounding
(``tests/estimators/test_jfd_series.py``).

As the stepped estimator counts them: samples 0 and 1 have no complete difference and report
zero; sample ``k ≥ 2`` reports the FIR over the raw estimates 2…k divided by the kernel weight
of the lags that hold one, and is valid from ``k − 1 ≥ L`` (a full window). With ``central``
differences the estimate of sample ``k`` is the inverse dynamics at ``k − 1``.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import torch
from scipy.signal import lfilter

from crguard.segments import SegmentParams
from crguard.segments.rigid_body import RigidBodyTerms

from .config import JfdConfig
from .gmo_series import clean_series
from .jfd import gaussian_kernel, inverse_dynamics

FloatArray = npt.NDArray[np.float64]

#: samples before the first complete difference (the stepped count's ``count ≥ 3``)
START = 2


class JfdSeries:
    """The JFD of ``config`` over a series of P segments (``params``)."""

    def __init__(self, params: SegmentParams, config: JfdConfig) -> None:
        self.params = params
        self.config = config
        self.dt = float(config.dt_s)
        f = config.filter
        self.length = f.length_samples if f.enabled else 1
        kern = (gaussian_kernel(self.length, f.width, f.centre, torch.float64,
                                torch.device("cpu")) if f.enabled
                else torch.ones(1, dtype=torch.float64))
        self.kernel = kern.numpy()  # weight of lag 0 (newest) … L − 1
        self.lag_cumsum = np.cumsum(self.kernel)

    def applies(self, config: JfdConfig, t: FloatArray, *inputs: FloatArray) -> bool:
        return clean_series(config.dt_s, config.timing_tolerance, t, *inputs)

    def states(self, q: torch.Tensor, tau: torch.Tensor) -> list[torch.Tensor]:
        """The model call's arguments at every sample (T, P, …) and, after them, ``q̈`` there:
        ``[q, q̇, τ, q̈]`` by the stepped estimator's differences over a history that starts
        at zero."""
        dt = self.dt
        pad = torch.zeros((2, *q.shape[1:]), dtype=q.dtype)
        qp = torch.cat([pad, q])  # qp[k + 2] = q_k
        h0, h1, h2 = qp[2:], qp[1:-1], qp[:-2]
        qdd = (h0 - 2.0 * h1 + h2) / (dt * dt)
        if self.config.differences == "central":
            tau_prev = torch.cat([torch.zeros_like(tau[:1]), tau[:-1]])
            return [h1, (h0 - h2) / (2.0 * dt), tau_prev, qdd]
        return [h0, (h0 - h1) / dt, tau, qdd]

    def take(self, answer: RigidBodyTerms, args: list[torch.Tensor]) -> tuple[FloatArray]:
        """A window's raw estimates (K, P, n), N·m², from its model answers."""
        q, qd, tau, qdd = args
        cfg = self.config
        raw = inverse_dynamics(self.params, answer, q, qd, qdd, tau, cfg.include_damping,
                               cfg.include_friction)
        return (raw.numpy(),)

    def run(self, raw: FloatArray) -> tuple[FloatArray, npt.NDArray[np.bool_]]:
        """The estimates (T, P, n) and their validity (T, P) from the raw ones (T, P, n)."""
        t_len = raw.shape[0]
        force = np.zeros(raw.shape)
        valid = np.zeros(raw.shape[:2], dtype=bool)
        if t_len <= START:
            return force, valid
        s = START
        force[s:] = lfilter(self.kernel, [1.0], raw[s:], axis=0)
        have = np.minimum(np.arange(s, t_len) - 1, self.length)  # lags holding an estimate
        force[s:] /= self.lag_cumsum[have - 1][:, None, None]
        valid[s:] = (np.arange(s, t_len) - 1 >= self.length)[:, None]
        return force, valid
