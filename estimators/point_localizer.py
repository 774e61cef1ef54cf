"""The real-time loop's localization: :meth:`WrenchSolver.localize` for one row and a point
contact, into buffers allocated once.

The same problem and the same answer as the solver's general path (docs/model.md §10): at every
candidate disk the two-variable QP ``min ½‖Aλ − r‖²_W + ½ε‖λ‖²`` over the force box, with
``A = J(s)ᵀS``; the disk is the best fit with the solver's hysteresis, and the margin is the
runner-up's. For a point contact ``Aᵀ`` is the first two rows of the disk's body Jacobian, so
no design product is formed; the 2×2 normal equations are solved by Cramer's rule for all
disks at once, the few disks whose optimum leaves the box on the box's edges
(:func:`box_qp2_one`, in scalar arithmetic), a degenerate design by the solver's proxsuite
QP. About thirty numpy calls on arrays of D in all; the general path, built for P rows,
tracking windows and any contact type, makes about three times as many, each on fresh arrays
(``benchmarks/bench_stages.py``: contact stage).

Not computed here: the per-disk detectability and wrenches (``Localization.detectability``,
``.wrenches``), which the loop does not read. The hysteresis state is the solver's own, so
:meth:`WrenchSolver.reset` and the general path see the disk this one holds.
"""

from __future__ import annotations

import math

import numpy as np

from .wrench import WrenchSolver


class PointLocalizer:
    """One row's point-contact localization on a :class:`WrenchSolver` (build once, then
    :meth:`localize` every cycle). Outputs are attributes rewritten by each call."""

    def __init__(self, solver: WrenchSolver) -> None:
        if solver.n_vars != 2 or solver.cone.shape[0] or solver.config.contact != "point":
            raise ValueError("PointLocalizer serves point contacts only (estimators.wrench."
                             f"contact = point, not {solver.config.contact!r})")
        if solver.config.track_window is not None:
            raise ValueError("PointLocalizer solves every candidate: estimators.wrench."
                             "track_window must be unset")
        self.solver = solver
        d, n = solver.n_candidates, solver.n_coords
        self.weights = solver.weights
        self.eps = float(solver.config.regularization)
        self.keep = 1.0 - float(solver.config.hysteresis)
        self._atw = np.empty((d, 2, n))  # AᵀW
        self._h = np.empty((d, 2, 2))  # AᵀWA (ε added on the diagonal below)
        self._hd = self._h.reshape(d, 4)  # its entries 00, 01, 10, 11
        self._b = np.empty((d, 2))  # AᵀWr
        self._lam = np.empty((d, 2))
        self._det = np.empty(d)
        self._t = np.empty(d)
        self._h00 = np.empty(d)
        self._h11 = np.empty(d)
        self._fit = np.empty((d, 1, n))  # Aλ − r per disk
        self._res = np.empty(d)  # ‖Aλ − r‖_W per disk, N·m²
        self._inside = np.empty(d, dtype=bool)
        self._ok = np.ones(d, dtype=bool)  # False: proxsuite did not converge there
        self._abs = np.empty((d, 2))
        self._in2 = np.empty((d, 2), dtype=bool)
        self._pos = np.empty(d, dtype=bool)
        self._r2 = np.empty(n)
        self.bound = float(solver.ub[0])  # the point box is symmetric: ±force_bound_n
        # outputs of the last call
        self.disk = 0  # 1-based candidate disk number
        self.s_c = math.nan  # m
        self.force = np.zeros(2)  # [f_x, f_y] N, local disk frame
        self.residual = math.nan  # fit residual at the chosen disk, N·m²
        self.converged = True
        self.runner_up = 0
        self.margin = math.nan  # (runner-up residual − chosen) / ‖r‖_W, 0 … 1
        self.residuals = self._res  # (D,) at every candidate
        self.forces = self._lam  # (D, 2) [f_x, f_y] N at every candidate
        self.index = -1  # the chosen disk's index into the candidates

    def localize(self, r: np.ndarray, jac: np.ndarray) -> None:
        """Localize ``r`` (n,) N·m² over the candidates' body Jacobians ``jac`` (D, 6, n)."""
        solver = self.solver
        at = jac[:, :2, :]  # Aᵀ = SᵀJ: S picks the force's local x and y
        atw, h, hd, b, lam = self._atw, self._h, self._hd, self._b, self._lam
        det, t, h00, h11 = self._det, self._t, self._h00, self._h11
        np.multiply(at, self.weights, out=atw)
        np.matmul(atw, np.swapaxes(at, 1, 2), out=h)
        np.matmul(atw, r, out=b)
        np.add(hd[:, 0], self.eps, out=h00)
        np.add(hd[:, 3], self.eps, out=h11)
        h01 = hd[:, 1]
        b0, b1 = b[:, 0], b[:, 1]
        # Cramer's rule on the adjugate: λ·det = [h11 b0 − h01 b1, h00 b1 − h01 b0], det =
        # h00 h11 − h01²; inside the box (±bound) iff det > 0 and |λ·det| ≤ bound·det, which
        # needs no division (a singular system, det ≤ 0 or NaN, goes to the box's edges)
        np.multiply(h00, h11, out=det)
        np.multiply(h01, h01, out=t)
        det -= t
        np.multiply(h11, b0, out=lam[:, 0])
        np.multiply(h01, b1, out=t)
        lam[:, 0] -= t
        np.multiply(h00, b1, out=lam[:, 1])
        np.multiply(h01, b0, out=t)
        lam[:, 1] -= t
        inside, scaled = self._inside, self._abs
        np.abs(lam, out=scaled)
        np.multiply(det, self.bound, out=t)
        np.less_equal(scaled, t[:, None], out=self._in2)
        np.logical_and(self._in2[:, 0], self._in2[:, 1], out=inside)
        np.greater(det, 0.0, out=self._pos)
        inside &= self._pos
        np.divide(lam, det[:, None], out=lam, where=inside[:, None])
        ok = self._ok
        ok[:] = True
        if not inside.all():
            degenerate = []
            rows = np.flatnonzero(~inside)
            eps = self.eps
            for i, (g00, g01, _, g11), (c0, c1) in zip(rows.tolist(), hd[rows].tolist(),
                                                       b[rows].tolist(), strict=True):
                x = box_qp2_one(g00 + eps, g01, g11 + eps, c0, c1, self.bound)
                if x is None:
                    degenerate.append(i)
                else:
                    lam[i, 0], lam[i, 1] = x
            solver.box_solves += len(rows) - len(degenerate)
            if degenerate:  # a degenerate design: the general path's proxsuite solve
                qps = solver._qps[0]
                hr = h[degenerate] + solver._eps_eye
                lam[degenerate], ok[degenerate] = solver._solve_qps(
                    [qps[i] for i in degenerate], hr, b[degenerate])
        fit, res = self._fit, self._res
        np.matmul(lam[:, None, :], at, out=fit)
        fit -= r
        np.multiply(fit, fit, out=fit)
        np.matmul(fit[:, 0, :], self.weights, out=res)
        np.sqrt(res, out=res)
        fits = res.tolist()
        order = sorted(range(len(fits)), key=fits.__getitem__)  # exact ties aside, as argsort
        best = order[0]
        second = order[1] if len(order) > 1 else best
        chosen = best
        cur = int(solver._current[0])
        if cur >= 0 and fits[best] >= self.keep * fits[cur]:
            chosen = cur
        runner = second if chosen == best else best
        solver._current[0] = chosen
        self.index = chosen
        np.multiply(r, r, out=self._r2)
        norm_r = math.sqrt(float(np.dot(self._r2, self.weights)))
        margin = (fits[runner] - fits[chosen]) / max(norm_r, 1e-300)
        self.disk = int(solver.disk_numbers[chosen])
        self.s_c = float(solver.disk_positions[chosen])
        self.force[:] = lam[chosen]
        self.residual = fits[chosen]
        self.runner_up = int(solver.disk_numbers[runner])
        self.converged = bool(ok[chosen])
        self.margin = min(max(margin, 0.0), 1.0)


def box_qp2_one(h00: float, h01: float, h11: float, b0: float, b1: float, bound: float
                ) -> tuple[float, float] | None:
    """``argmin ½λᵀHλ − bᵀλ`` over ``|λ_i| ≤ bound`` for one two-variable QP whose
    unconstrained optimum lies outside the box (H = [[h00, h01], [h01, h11]] SPD): the best of
    the four edge minima, each the clipped vertex of a convex parabola (the scalar form of
    :func:`~crguard.estimators.wrench._box_qp2`). None for a non-positive diagonal (a
    degenerate design)."""
    if not (h00 > 0.0 and h11 > 0.0):
        return None
    best: tuple[float, float] = (0.0, 0.0)
    best_cost = math.inf
    for held in (-bound, bound):
        # λ0 held: λ1 = clip((b1 − h01 λ0)/h11); λ1 held: λ0 = clip((b0 − h01 λ1)/h00)
        for x0, x1 in ((held, min(max((b1 - h01 * held) / h11, -bound), bound)),
                       (min(max((b0 - h01 * held) / h00, -bound), bound), held)):
            cost = 0.5 * (h00 * x0 * x0 + 2.0 * h01 * x0 * x1 + h11 * x1 * x1) - b0 * x0 - b1 * x1
            if cost < best_cost:
                best, best_cost = (x0, x1), cost
    return best
