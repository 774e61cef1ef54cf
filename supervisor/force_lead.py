"""The contact stage's force lead (``estimators.wrench.force_lead``, docs/model.md §10).

The momentum observer at rest obeys ``ṙ = K_o (τ_ext − r)`` and each residual-filter section
``T ẏ = x − y`` adds ``T``: a force rising at a constant rate is read short by its rate times
``T_lag = 1/K_o + order·T``. :class:`ForceLead` keeps the judged residuals of the last
``W + 1`` cycles in a ring (allocated once) and adds to a fitted force the unweighted
least-squares force of ``T_lag ⊙ ṙ`` at the chosen disk, ``ṙ`` the backward difference over
the ``W`` cycles. Units: residuals N·m², forces N (local disk frame), times s.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from crguard.estimators.config import GmoConfig, WrenchConfig

FloatArray = npt.NDArray[np.float64]


class ForceLead:
    """``p`` rows of ``n`` coordinates; a fit over ``width`` coordinates (``n``, or ``2n`` on
    the coupled chain, whose rows are the parent's and the child's)."""

    def __init__(self, wrench: WrenchConfig, gmo: GmoConfig, p: int, n: int, width: int,
                 period_s: float) -> None:
        # K_o: one value, one per segment coordinate (each segment's), or one per row coordinate
        gain = np.asarray(gmo.gain_per_s, dtype=float).reshape(-1)
        gain = (np.broadcast_to(gain, (width,)) if gain.size in (1, width)
                else np.tile(gain, width // gain.size))
        flt = gmo.residual_filter
        lag = 1.0 / gain + flt.order * flt.time_constant_s  # s, per coordinate
        span = max(1, round(wrench.force_lead_window_s / period_s))
        self._gain: FloatArray = lag / (span * period_s)  # T / (W·dt), per coordinate
        self._ring: FloatArray = np.zeros((span + 1, p, n))
        self._next = 0
        self._count = 0
        self._v: FloatArray = np.zeros(width)  # T ⊙ ṙ, N·m²
        self._w: FloatArray = (np.ones(width) if wrench.weights is None else
                               np.tile(np.asarray(wrench.weights, float), width // n))
        self._eps = float(wrench.regularization)
        self._aw: FloatArray = np.zeros((2, width))
        self._h: FloatArray = np.zeros((2, 2))
        self._b: FloatArray = np.zeros(2)

    def push(self, residual: FloatArray, valid: npt.NDArray[np.bool_]) -> None:
        """This cycle's judged residuals (p, n) into the ring; a non-finite or invalid one
        empties it (ṙ across a gap is not a rate)."""
        if not (bool(valid.all()) and bool(np.isfinite(residual).all())):
            self._count = 0
            return
        np.copyto(self._ring[self._next], residual)
        self._next = (self._next + 1) % len(self._ring)
        self._count = min(self._count + 1, len(self._ring))

    def add(self, force: FloatArray, jac: FloatArray, residual: FloatArray,
            rows: tuple[int, ...]) -> None:
        """Add to ``force`` (3,) N the lead at the chosen disk (body Jacobian ``jac``
        (6, width)); ṙ from ``residual`` (p, n), this cycle's, at ``rows`` (one row, or the
        chain's parent and child) against the ring's oldest. No lead until the ring is full
        (the first W cycles after start or a gap)."""
        if self._count < len(self._ring):
            return
        old = self._ring[self._next]
        v = self._v
        n = old.shape[1]
        for k, i in enumerate(rows):
            np.subtract(residual[i], old[i], out=v[k * n:(k + 1) * n])
        v *= self._gain
        a, aw, h, b = jac[:2], self._aw, self._h, self._b
        np.multiply(a, self._w, out=aw)
        np.matmul(aw, a.T, out=h)
        np.matmul(aw, v, out=b)
        h00, h11, h01 = h[0, 0] + self._eps, h[1, 1] + self._eps, h[0, 1]
        det = h00 * h11 - h01 * h01
        if det > 0.0 and math.isfinite(det):
            force[0] += (h11 * b[0] - h01 * b[1]) / det
            force[1] += (h00 * b[1] - h01 * b[0]) / det
