"""The model error's covariance in the residual, and the whitening of a contact fit by it.

A robot that differs from its model leaves its model error in the observer's residual beside
a contact's ``J(s)ᵀ w`` (docs/model.md §10–11). The error is not spread over the coordinates
at random: a bending stiffness off by ``δ`` leaves ``δ · H{K q}`` (``H`` the observer's lag,
linear), all coordinates of a segment's bending axis in one proportion; mass errors leave
``δ_G · H{G}`` per segment. Those are directions with unknown sizes. The contact fit weighted
by the inverse of

    Σ = diag(floor² + (f_F · H{|Q_f|})² + (f_M · |m|)²)
        + Σ_{segment, axis} f_K² t_K t_Kᵀ + Σ_{segment} f_G² t_G t_Gᵀ,

(``t_K`` the lagged, signed ``K q`` on one segment's one bending axis, zero elsewhere; ``t_G``
the lagged signed ``G`` on one segment; ``f`` the ``thresholds.model_uncertainty``
fractions, each taken as its error's scale) is the generalized least-squares fit of the force
with those directions discounted: a residual the stiffness error explains does not pull the
fit toward a disk whose Jacobian resembles ``K q``. Tendon friction (one μ per tendon) and
inertia keep the per-coordinate form of the threshold: their error has no one direction.

Whitening: with ``Σ = L Lᵀ`` (Cholesky), ``r̃ = c L⁻¹ r`` and ``Ã = c L⁻¹ A`` turn the
weighted fit into the identity-weighted one the localizers solve, for the force ``λ``
unchanged. ``c`` is the smallest floor, so a robot at rest (Σ = diag(floor²)) with a uniform
floor fits exactly as unweighted, and fit residuals stay in N·m².

Allocation: the Cholesky factor and the triangular solve for ``L⁻¹`` allocate small arrays
(n ≤ 2·6·2 coordinates); they run only on cycles where a contact is present.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
import scipy.linalg

FloatArray = npt.NDArray[np.float64]


class ModelErrorWhitening:
    """Σ of the module docstring over ``n`` coordinates, built per call from the terms.

    ``axes``: index arrays of the coordinates of each (segment, bending axis), for the
    stiffness directions; ``segments``: index arrays of each segment's coordinates, for the
    gravity directions. ``floor`` (n,) N·m²: the residual noise floor.
    """

    def __init__(self, floor: FloatArray, axes: Sequence[npt.NDArray[np.int64]],
                 segments: Sequence[npt.NDArray[np.int64]], stiffness: float, gravity: float,
                 friction: float, inertia: float) -> None:
        self.floor = np.asarray(floor, dtype=float)
        n = self.floor.shape[0]
        self.n = n
        self.fractions = (float(stiffness), float(gravity), float(friction), float(inertia))
        self.axes = [np.asarray(a, dtype=np.int64) for a in axes]
        self.segments = [np.asarray(s, dtype=np.int64) for s in segments]
        self.scale = float(self.floor.min())
        k = (len(self.axes) if stiffness else 0) + (len(self.segments) if gravity else 0)
        self._dirs = np.zeros((k, n))  # the scaled directions, one per row (each row writes
        # only its own coordinates; the others stay 0)
        self._floor2 = self.floor ** 2
        self._diag = np.zeros(n)
        self._sigma = np.zeros((n, n))
        self._eye = np.eye(n)

    def covariance(self, stiffness: FloatArray, gravity: FloatArray,
                   friction_bound: FloatArray, inertia_bound: FloatArray | None = None
                   ) -> FloatArray:
        """Σ (n, n), N²·m⁴, from this cycle's signed lagged ``K q`` and ``G`` (n,) and the
        nonnegative lagged ``|Q_f|`` (and inertia response ``|m|``) bounds (n,)."""
        f_k, f_g, f_f, f_m = self.fractions
        dirs = self._dirs
        row = 0
        if f_k:
            for idx in self.axes:
                dirs[row, idx] = f_k * stiffness[idx]
                row += 1
        if f_g:
            for idx in self.segments:
                dirs[row, idx] = f_g * gravity[idx]
                row += 1
        sigma = self._sigma
        np.matmul(dirs.T, dirs, out=sigma)
        diag = self._diag
        np.multiply(friction_bound, f_f, out=diag)
        np.square(diag, out=diag)
        diag += self._floor2
        if inertia_bound is not None and f_m:
            diag += (f_m * inertia_bound) ** 2
        sigma.flat[::self.n + 1] += diag
        return sigma

    def whiten(self, sigma: FloatArray, r: FloatArray, jac: FloatArray,
               r_out: FloatArray, jac_out: FloatArray, rows: int = 6) -> bool:
        """``r_out = c L⁻¹ r`` (n,) and ``jac_out[:, :rows] = c · jac[:, :rows] · L⁻ᵀ``
        (D, 6, n) for Σ = L Lᵀ (the body Jacobians' rows are the design's columns; a point
        contact's design reads the first two). False, and nothing written, where Σ is not
        finite (non-finite model terms): the caller fits unweighted. (A finite Σ is positive
        definite: a positive floor on the diagonal plus Gram matrices.)"""
        if not np.isfinite(sigma).all():
            return False
        inv = scipy.linalg.solve_triangular(np.linalg.cholesky(sigma), self._eye, lower=True,
                                            check_finite=False)
        inv *= self.scale  # c L⁻¹
        np.matmul(inv, r, out=r_out)
        np.matmul(jac[:, :rows, :], inv.T, out=jac_out[:, :rows, :])
        return True


__all__ = ["ModelErrorWhitening"]
