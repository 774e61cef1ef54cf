"""The momentum observer's recursion over a whole series at once (``crguard replay``'s path).

:mod:`.gmo` steps the observer one cycle at a time. Over a log whose model terms are all known
in advance (a backward-difference velocity: the states are the logged ``q`` and their
differences), the recursion of its plain and reset windows is a first-order linear filter
along time, and so is each residual-filter section:

    u_k = (p_k − p_{k−1}) − ½ dt (β_k + β_{k−1})
    r_k = (1 − K_o dt) r_{k−1} + K_o u_k                 (the GMO's ΔS_k update, rearranged)
    y_k = (1 − a) y_{k−1} + a x_k                         (each filter section)

evaluated here by ``scipy.signal.lfilter`` per coordinate. The same recursion as the stepped
observer, summed in another order: the two agree to rounding (a few ulp per step, not
accumulating: |1 − K_o dt| < 1), which ``tests/estimators/test_gmo_series.py`` checks against
:class:`~.gmo.MomentumObserver` stepped sample by sample.

The observer starts on the first sample (its backward difference has no previous ``q``
there): ``r`` and the reported residual are zero and not valid for samples 0 and 1, as the
stepped observer's count gives. A ``reset`` window sets ``r`` to zero after the update of
every sample ``k ≥ n_w + 1`` with ``(k − 1) mod n_w = 0`` (the stepped count there is a
multiple of ``n_w``); the filter sections run on through it. Other cases (a ``sliding``
window, samples that are not finite, a gap in time) are left to the stepped observer: see
:meth:`SeriesRecursion.applies`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import torch
from scipy.signal import lfilter

from .config import GmoConfig
from .model_terms import ObserverTerms

FloatArray = npt.NDArray[np.float64]

#: samples before the observer is started (backward difference: the first has no previous q;
#: the observer's count: the second starts the recursion)
START = 2


@dataclass
class SeriesRecursion:
    """The recursion's constants for P segments of n coordinates: gain ``K_o`` (n,) 1/s, the
    period ``dt`` s, the reset window (None: plain) and the filter sections' ``a`` (order of
    them; none: the residual is reported)."""

    gain: FloatArray
    dt: float
    reset_every: int | None
    filter_order: int
    filter_a: float

    @classmethod
    def from_config(cls, config: GmoConfig, n_coords: int) -> SeriesRecursion:
        gains = (config.gain_per_s if isinstance(config.gain_per_s, tuple)
                 else (config.gain_per_s,) * n_coords)
        filt = config.residual_filter
        return cls(np.asarray(gains, dtype=float), float(config.dt_s),
                   config.window.n_w if config.window.kind == "reset" else None, filt.order,
                   1.0 - math.exp(-config.dt_s / filt.time_constant_s))

    def states(self, q: torch.Tensor, tau: torch.Tensor) -> list[torch.Tensor]:
        """The model call's arguments at every sample, (T, P, …): ``q``, the backward
        difference ``(q_k − q_{k−1})/dt`` (the velocity source's operations; zero at the
        first sample) and ``τ``."""
        qd = torch.zeros_like(q)
        torch.sub(q[1:], q[:-1], out=qd[1:])
        qd[1:] *= 1.0 / self.dt
        return [q, qd, tau]

    @staticmethod
    def take(answer: ObserverTerms, args: list[torch.Tensor]) -> tuple[FloatArray, ...]:
        """What :meth:`run` reads of a window's model answers: ``p`` and ``β`` (K, P, n)."""
        return answer.momentum.numpy(), answer.beta.numpy()

    def run(self, momentum: FloatArray, beta: FloatArray) -> tuple[FloatArray, npt.NDArray[
            np.bool_]]:
        """The reported residual (T, P, n) N·m² and its validity (T, P) from the momentum
        ``p`` (T, P, n) N·m²·s and ``β`` (T, P, n) N·m² of every sample."""
        t_len = momentum.shape[0]
        force = np.zeros(momentum.shape)
        valid = np.zeros(momentum.shape[:2], dtype=bool)
        if t_len <= START:
            return force, valid
        s = START
        u = momentum[s:] - momentum[s - 1:-1]
        u -= 0.5 * self.dt * (beta[s:] + beta[s - 1:-1])
        r = np.empty_like(u)
        for lo, hi in self._blocks(t_len):  # r = 0 before each block (start or reset)
            seg = slice(lo - s, hi - s)
            for i, k in enumerate(self.gain):
                r[seg, :, i] = lfilter([k], [1.0, -(1.0 - k * self.dt)], u[seg, :, i], axis=0)
        if self.reset_every is not None:
            hits = self._hits(t_len)
            r[hits - s] = 0.0
        x = r
        for _ in range(self.filter_order):
            x = lfilter([self.filter_a], [1.0, -(1.0 - self.filter_a)], x, axis=0)
        force[s:] = x
        valid[s:] = True
        return force, valid

    def _hits(self, t_len: int) -> npt.NDArray[np.int64]:
        """Samples whose update ends with r reset to zero."""
        n_w = self.reset_every
        assert n_w is not None
        return np.arange(n_w + 1, t_len, n_w, dtype=np.int64)

    def _blocks(self, t_len: int) -> list[tuple[int, int]]:
        """Spans [lo, hi) of samples whose r starts from zero at lo − 1."""
        if self.reset_every is None:
            return [(START, t_len)]
        edges = [START, *(int(h) + 1 for h in self._hits(t_len)), t_len]
        return [(lo, hi) for lo, hi in zip(edges[:-1], edges[1:], strict=True) if hi > lo]


    def applies(self, config: GmoConfig, t: FloatArray, *inputs: FloatArray) -> bool:
        """Whether this gives the observer's estimates over the series: a backward-difference
        velocity, a plain or reset window and :func:`clean_series`."""
        return (config.velocity.source == "backward" and config.window.kind != "sliding"
                and clean_series(config.dt_s, config.timing_tolerance, t, *inputs))


def clean_series(dt: float, tolerance: float, t: FloatArray, *inputs: FloatArray) -> bool:
    """Every input finite and every interval of ``t`` within ``tolerance``·``dt`` of the
    period ``dt``: a series on which a stepped estimator never restarts (it does on a
    non-finite sample or a gap in time; the series forms do not)."""
    if not all(bool(np.isfinite(x).all()) for x in (t, *inputs)):
        return False
    return bool(len(t) < 2 or (np.abs(np.diff(t) - dt) <= tolerance * dt).all())
