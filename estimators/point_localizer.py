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


class _Buffers:
    """The arrays of one call over ``k`` right-hand sides (1, or 2 for a pair), allocated once;
    laid out (D, 2, k) so each numpy call serves every right-hand side."""

    def __init__(self, d: int, n: int, k: int) -> None:
        self.rs = np.zeros((k, n))  # the residuals, one per row
        self.rs_t = self.rs.T  # (n, k) view
        self.b = np.empty((d, 2, k))  # AᵀWr
        self.b0, self.b1 = self.b[:, 0, :], self.b[:, 1, :]
        self.lam = np.empty((d, 2, k))
        self.lam0, self.lam1 = self.lam[:, 0, :], self.lam[:, 1, :]
        self.lam_t = np.swapaxes(self.lam, 1, 2)  # (D, k, 2) view
        self.t = np.empty((d, k))
        self.abs = np.empty((d, 2, k))
        self.in2 = np.empty((d, 2, k), dtype=bool)
        self.in2_0, self.in2_1 = self.in2[:, 0, :], self.in2[:, 1, :]
        self.inside = np.empty((d, k), dtype=bool)
        self.inside3 = self.inside[:, None, :]
        self.ok = np.ones((d, k), dtype=bool)  # False: proxsuite did not converge there
        self.fit = np.empty((d, k, n))  # Aλ − r per disk and row
        self.res = np.empty((d, k))  # ‖Aλ − r‖_W per disk and row, N·m²


class PointLocalizer:
    """One row's point-contact localization on a :class:`WrenchSolver` (build once, then
    :meth:`localize` every cycle). Outputs are attributes rewritten by each call.

    :meth:`pair` with a second localizer over the same candidates and weights lets
    :meth:`localize_pair` fit two residuals on one Jacobian in one pass (the design and
    every numpy call shared), each with its own solver's hysteresis and outputs."""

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
        self._det = np.empty(d)
        self._det3 = self._det[:, None, None]
        self._td = np.empty(d)
        self._td3 = self._td[:, None, None]
        self._h00 = np.empty(d)
        self._h11 = np.empty(d)
        self._h00c, self._h11c = self._h00[:, None], self._h11[:, None]
        self._h01c = self._hd[:, 1, None]
        self._pos = np.empty(d, dtype=bool)
        self._posc = self._pos[:, None]
        self._r2 = np.empty(n)
        self._one = _Buffers(d, n, 1)
        self._two: _Buffers | None = None  # allocated by :meth:`pair`
        self._partner: PointLocalizer | None = None
        self.bound = float(solver.ub[0])  # the point box is symmetric: ±force_bound_n
        # outputs of the last call
        self.disk = 0  # 1-based candidate disk number
        self.s_c = math.nan  # m
        self.force = np.zeros(2)  # [f_x, f_y] N, local disk frame
        self.residual = math.nan  # fit residual at the chosen disk, N·m²
        self.converged = True
        self.runner_up = 0
        self.margin = math.nan  # (runner-up residual − chosen) / ‖r‖_W, 0 … 1
        self.residuals = np.full(d, math.nan)  # (D,) at every candidate, N·m²
        self.forces = np.zeros((d, 2))  # (D, 2) [f_x, f_y] N at every candidate
        self.index = -1  # the chosen disk's index into the candidates

    def pair(self, other: PointLocalizer) -> None:
        """Build step of :meth:`localize_pair`: ``other`` fits its residual on the same design,
        so it needs the same candidates, weights, regularization and force box."""
        a, b = self.solver, other.solver
        same = (a.n_coords == b.n_coords
                and np.array_equal(a.disk_numbers, b.disk_numbers)
                and np.array_equal(a.disk_positions, b.disk_positions)
                and np.array_equal(self.weights, other.weights)
                and self.eps == other.eps and self.bound == other.bound)
        if not same:
            raise ValueError("a paired localization shares its design: both solvers need the "
                             "same candidates, weights, regularization and force bound")
        self._two = _Buffers(a.n_candidates, a.n_coords, 2)
        self._partner = other

    @property
    def paired(self) -> bool:
        """Whether :meth:`pair` named a partner (so :meth:`localize_pair` may be called)."""
        return self._partner is not None

    def localize(self, r: np.ndarray, jac: np.ndarray) -> None:
        """Localize ``r`` (n,) N·m² over the candidates' body Jacobians ``jac`` (D, 6, n)."""
        buf = self._one
        buf.rs[0] = r
        self._solve(buf, jac, (self,))

    def localize_pair(self, r: np.ndarray, r_other: np.ndarray, jac: np.ndarray) -> None:
        """:meth:`localize` of ``r`` into this localizer and of ``r_other`` into the one
        :meth:`pair` named, on the same Jacobians, in one pass."""
        buf, other = self._two, self._partner
        if buf is None or other is None:
            raise RuntimeError("localize_pair needs pair() at build")
        buf.rs[0], buf.rs[1] = r, r_other
        self._solve(buf, jac, (self, other))

    def _solve(self, buf: _Buffers, jac: np.ndarray, outs: tuple[PointLocalizer, ...]
               ) -> None:
        at = jac[:, :2, :]  # Aᵀ = SᵀJ: S picks the force's local x and y
        atw, h, hd, det, td = self._atw, self._h, self._hd, self._det, self._td
        h00, h11 = self._h00, self._h11
        np.multiply(at, self.weights, out=atw)
        np.matmul(atw, np.swapaxes(at, 1, 2), out=h)
        np.add(hd[:, 0], self.eps, out=h00)
        np.add(hd[:, 3], self.eps, out=h11)
        np.multiply(h00, h11, out=det)
        np.multiply(hd[:, 1], hd[:, 1], out=td)
        det -= td
        b, lam, t = buf.b, buf.lam, buf.t
        np.matmul(atw, buf.rs_t, out=b)
        # Cramer's rule on the adjugate: λ·det = [h11 b0 − h01 b1, h00 b1 − h01 b0], det =
        # h00 h11 − h01²; inside the box (±bound) iff det > 0 and |λ·det| ≤ bound·det, which
        # needs no division (a singular system, det ≤ 0 or NaN, goes to the box's edges)
        np.multiply(self._h11c, buf.b0, out=buf.lam0)
        np.multiply(self._h01c, buf.b1, out=t)
        buf.lam0 -= t
        np.multiply(self._h00c, buf.b1, out=buf.lam1)
        np.multiply(self._h01c, buf.b0, out=t)
        buf.lam1 -= t
        inside = buf.inside
        np.abs(lam, out=buf.abs)
        np.multiply(det, self.bound, out=td)
        np.less_equal(buf.abs, self._td3, out=buf.in2)
        np.logical_and(buf.in2_0, buf.in2_1, out=inside)
        np.greater(det, 0.0, out=self._pos)
        inside &= self._posc
        np.divide(lam, self._det3, out=lam, where=buf.inside3)
        ok = buf.ok
        ok[:] = True
        if not inside.all():
            self._edges(buf, h, outs)
        fit, res = buf.fit, buf.res
        np.matmul(buf.lam_t, at, out=fit)
        fit -= buf.rs
        np.multiply(fit, fit, out=fit)
        np.matmul(fit, self.weights, out=res)
        np.sqrt(res, out=res)
        for k, out in enumerate(outs):
            out._pick(buf, k)

    def _edges(self, buf: _Buffers, h: np.ndarray, outs: tuple[PointLocalizer, ...]) -> None:
        """The disks whose optimum leaves the box: on the box's edges (scalar arithmetic), a
        degenerate design by the solver's proxsuite QP."""
        hd, lam, b, eps = self._hd, buf.lam, buf.b, self.eps
        for k, out in enumerate(outs):
            rows = np.flatnonzero(~buf.inside[:, k])
            if not len(rows):
                continue
            degenerate = []
            for i, (g00, g01, _, g11), (c0, c1) in zip(rows.tolist(), hd[rows].tolist(),
                                                       b[rows, :, k].tolist(), strict=True):
                x = box_qp2_one(g00 + eps, g01, g11 + eps, c0, c1, self.bound)
                if x is None:
                    degenerate.append(i)
                else:
                    lam[i, 0, k], lam[i, 1, k] = x
            solver = out.solver
            solver.box_solves += len(rows) - len(degenerate)
            if degenerate:  # a degenerate design: the general path's proxsuite solve
                qps = solver._qps[0]
                hr = h[degenerate] + solver._eps_eye
                lam[degenerate, :, k], buf.ok[degenerate, k] = solver._solve_qps(
                    [qps[i] for i in degenerate], hr, b[degenerate, :, k])

    def _pick(self, buf: _Buffers, k: int) -> None:
        """Row ``k`` of the call's fits: the disk (the solver's hysteresis), its outputs."""
        solver = self.solver
        np.copyto(self.residuals, buf.res[:, k])
        np.copyto(self.forces, buf.lam[:, :, k])
        fits = self.residuals.tolist()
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
        r = buf.rs[k]
        np.multiply(r, r, out=self._r2)
        norm_r = math.sqrt(float(np.dot(self._r2, self.weights)))
        margin = (fits[runner] - fits[chosen]) / max(norm_r, 1e-300)
        self.disk = int(solver.disk_numbers[chosen])
        self.s_c = float(solver.disk_positions[chosen])
        self.force[:] = self.forces[chosen]
        self.residual = fits[chosen]
        self.runner_up = int(solver.disk_numbers[runner])
        self.converged = bool(buf.ok[chosen, k])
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
