"""Contact wrench from a generalized force, and contact localization (docs/model.md §10, paper §7).

Given ``r ≈ J(s_c)ᵀ w`` (n equations, N·m²) solve the small QP

    min_λ  ½ ‖J(s_c)ᵀ S λ − r‖²_W + ½ ε ‖λ‖²   s.t.  lb ≤ λ ≤ ub,  C λ ≤ 0,   w = S λ

in closed form where the unconstrained optimum ``(AᵀWA + εI)⁻¹AᵀWr`` (``A = J(s_c)ᵀS``)
already satisfies the constraints (then it is the QP's solution: the QP is strictly convex);
else, for a point contact (two variables, box bounds), exactly on the box's edges; else with
proxsuite's dense solver: one QP object per (segment, candidate disk), built once at
construction and warm-started from its previous solution. Contact types:

- ``point`` (default): λ = [f_x, f_y] in the local disk frame, no moment, f_z = 0 (the
  inextensible segment cannot resist along its tangent, docs/model.md §10);
- ``wrench``: λ = [f; m], the full local wrench (f_z, m_z are unobservable and stay ≈ 0 by ε);
- ``normal``: a point contact with a known normal n (local frame, the direction of the force
  on the robot): λ = [f_n, f_t] along n and t = e_z × n, with f_n ≥ 0 and the friction cone
  |f_t| ≤ μ f_n as the inequality rows C.

**Localization** solves at every candidate disk in one batched set-up (all (segment, disk)
Jacobians from one kinematics call), scores each by the fit residual ‖J(s_i)ᵀSλ_i − r‖_W,
keeps the current disk unless another fits better by the ``hysteresis`` fraction, and reports
the runner-up margin and each disk's detectability, the smallest singular value of
``J(s_i)ᵀ S`` (near zero: a force there barely moves the generalized coordinates; paper: disks
1–2). Forces N, moments N·m, arc lengths m, disks numbered 1…D from base to tip.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import proxsuite
import torch

from crguard.segments import SegmentParams
from crguard.segments import dynamics as dyn
from crguard.segments.kinematics import points_kinematics

from .base import EstimatorConfigError
from .config import WrenchConfig


@dataclass
class WrenchEstimate:
    """Solution at one location per segment (NumPy arrays, P rows)."""

    disk: np.ndarray  # (P,) 1-based disk number (0 = an arbitrary arc length)
    s_c: np.ndarray  # (P,) m
    wrench: np.ndarray  # (P, 6) local frame [f (N); m (N·m)]
    residual: np.ndarray  # (P,) fit residual ‖J(s)ᵀSλ − r‖_W, N·m²
    converged: np.ndarray  # (P,) bool


@dataclass
class Localization(WrenchEstimate):
    """Best disk per segment plus the evidence for it."""

    runner_up: np.ndarray  # (P,) 1-based disk with the second-best fit
    margin: np.ndarray  # (P,) (residual of runner-up − best) / ‖r‖_W, 0 … 1
    residuals: np.ndarray  # (P, D) fit residual at every candidate, N·m² (inf: not solved
    # this call: outside a `track_window`)
    detectability: np.ndarray  # (P, D) σ_min(J(s_i)ᵀ S), m
    wrenches: np.ndarray  # (P, D, 6) solution at every candidate


def contact_basis(cfg: WrenchConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``S`` (6, m), bounds ``lb, ub`` (m,) and inequality rows ``C`` (k, m) for the type."""
    fb, mb = cfg.force_bound_n, cfg.moment_bound_nm
    if cfg.contact == "point":
        s = np.zeros((6, 2))
        s[0, 0] = s[1, 1] = 1.0
        return s, -fb * np.ones(2), fb * np.ones(2), np.zeros((0, 2))
    if cfg.contact == "wrench":
        b = np.array([fb, fb, fb, mb, mb, mb])
        return np.eye(6), -b, b, np.zeros((0, 6))
    n = np.asarray(cfg.normal, dtype=float)
    t = np.cross([0.0, 0.0, 1.0], n)
    if np.linalg.norm(t) < 1e-6:
        raise EstimatorConfigError(
            "contact normal along the backbone tangent (local z) is unobservable; give a "
            "normal with an x or y component")
    t /= np.linalg.norm(t)
    s = np.zeros((6, 2))
    s[:3, 0], s[:3, 1] = n, t
    mu = cfg.friction_coefficient
    c = np.array([[-mu, 1.0], [-mu, -1.0]])
    return s, np.array([0.0, -fb]), np.array([fb, fb]), c


class WrenchSolver:
    """Prebuilt QPs for P segments × D candidate disks; see the module docstring."""

    def __init__(self, params: SegmentParams, disk_positions: Sequence[float] | np.ndarray,
                 config: WrenchConfig | dict[str, Any] | None = None,
                 batch: int | None = None) -> None:
        if config is None:
            config = WrenchConfig()
        elif not isinstance(config, WrenchConfig):
            try:
                config = WrenchConfig.model_validate(dict(config))
            except Exception as exc:
                raise EstimatorConfigError(f"wrench solver config: {exc}") from exc
        self.config = config
        self.params = params
        n_params = int(params.stiffness.shape[0])
        self.n_segments = n_params if batch is None else int(batch)
        if n_params not in (1, self.n_segments):
            raise EstimatorConfigError(
                f"{n_params} stacked segments cannot serve a batch of {self.n_segments} rows")
        self.n_coords = params.n_coords
        disks = np.asarray(disk_positions, dtype=float)
        cand = (np.arange(1, len(disks) + 1) if config.candidate_disks is None
                else np.asarray(config.candidate_disks))
        if cand.max() > len(disks):
            raise EstimatorConfigError(
                f"candidate disk {int(cand.max())} does not exist: the segment has "
                f"{len(disks)} disks (numbered 1…{len(disks)} from the base)")
        self.disk_numbers = cand.astype(int)
        self.disk_positions = disks[cand - 1]
        self.n_candidates = len(cand)
        s, lb, ub, c = contact_basis(config)
        self.basis, self.lb, self.ub, self.cone = s, lb, ub, c
        self.n_vars = s.shape[1]
        n = self.n_coords
        w = np.ones(n) if config.weights is None else np.asarray(config.weights, float)
        if len(w) != n:
            raise EstimatorConfigError(f"{len(w)} residual weights for {n} coordinates")
        self.weights = w
        dtype, device = params.stiffness.dtype, params.stiffness.device
        self._s_t = torch.as_tensor(s, dtype=dtype, device=device)
        self._s_pts = torch.as_tensor(self.disk_positions, dtype=dtype, device=device).expand(
            self.n_segments, -1).contiguous()
        # per (row, disk): built now for a real-time solver, on first use for a large study
        # batch that may only need known-location solves
        self._qps_built: list[list[Any]] | None = None
        if self.n_segments * self.n_candidates <= 64:
            self.build_localization()
        self._arbitrary = [self._new_qp() for _ in range(self.n_segments)]
        self._current = np.zeros(self.n_segments, dtype=int)  # index into candidates, −1 none
        self._current[:] = -1
        self._calls = -1  # localize calls so far − 1 (the first call sweeps every candidate)
        self._eps_eye = self.config.regularization * np.eye(self.n_vars)
        #: QPs handed to proxsuite so far (the others had a feasible closed-form optimum, or
        #: were two-variable box QPs solved exactly on their edges: ``box_solves``)
        self.qp_solves = 0
        self.box_solves = 0
        self._box2 = self.n_vars == 2 and self.cone.shape[0] == 0

    def _new_qp(self) -> Any:
        m, k = self.n_vars, self.cone.shape[0]
        qp = proxsuite.proxqp.dense.QP(m, 0, k, True)
        st = qp.settings
        st.eps_abs = self.config.eps_abs
        st.eps_rel = 0.0
        st.max_iter = self.config.max_iter
        st.verbose = False
        h = np.eye(m)
        cone = self.cone if k else None
        lo = -1e20 * np.ones(k) if k else None
        up = np.zeros(k) if k else None
        qp.init(h, np.zeros(m), None, None, cone, lo, up, self.lb, self.ub)
        st.initial_guess = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
        return qp

    @property
    def _qps(self) -> list[list[Any]]:
        if self._qps_built is None:
            self._qps_built = [[self._new_qp() for _ in range(self.n_candidates)]
                               for _ in range(self.n_segments)]
        return self._qps_built

    def build_localization(self) -> None:
        """Build the (row, disk) QPs now rather than on the first localization."""
        _ = self._qps

    def reset(self) -> None:
        """Forget the localization hysteresis (current disk) of every segment."""
        self._current[:] = -1

    def idle(self, calls: int = 1) -> None:
        """Account for ``calls`` localizations in which no segment was in contact, without
        solving them: the state :meth:`localize` leaves then (no current disk, and the call
        count that schedules the full sweeps of a ``track_window``)."""
        self._current[:] = -1
        self._calls += calls

    # --- Jacobians ------------------------------------------------------------------------
    def jacobians(self, q: torch.Tensor) -> torch.Tensor:
        """Body Jacobians at every candidate disk, (P, D, 6, n), from one kinematics call."""
        kin = dyn.kinematics(self.params, q)
        _, _, jac = points_kinematics(kin, self.params.nodes, self.params.psi_mid,
                                      self.params.gauss, self._s_pts)
        return jac

    def design(self, jac: torch.Tensor | np.ndarray) -> np.ndarray:
        """``A = J(s)ᵀ S`` (…, n, m) for Jacobians (…, 6, n)."""
        j = jac.detach().cpu().numpy() if isinstance(jac, torch.Tensor) else np.asarray(jac)
        return np.swapaxes(j, -1, -2) @ self.basis

    def detectability(self, jac: torch.Tensor | np.ndarray) -> np.ndarray:
        """σ_min(J(s)ᵀ S) per Jacobian (…), m (force-to-generalized-force gain)."""
        a = self.design(jac) * np.sqrt(self.weights)[:, None]
        return np.linalg.svd(a, compute_uv=False)[..., -1]

    # --- solves ---------------------------------------------------------------------------
    def _normal_matrix(self, a: np.ndarray) -> np.ndarray:
        """``AᵀWA`` (…, m, m) for designs ``a`` (…, n, m)."""
        return np.swapaxes(a, -1, -2) @ (a * self.weights[:, None])

    def _solve_batch(self, qps: Sequence[Any], a: np.ndarray, r: np.ndarray,
                     normal: np.ndarray | None = None
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Solve QPs ``qps`` (k) for designs ``a`` (k, n, m) and targets ``r`` (k, n).

        The QP is strictly convex (ε > 0 or A of full column rank), so where the unconstrained
        minimizer ``(AᵀWA + εI)⁻¹AᵀWr`` satisfies the bounds and the cone it is the solution:
        it is taken in closed form (one batched solve), and proxsuite runs only for the other
        rows. A point contact goes to :meth:`_solve_point` (its other rows on the box's
        edges). ``normal``: ``AᵀWA`` when the caller has it.
        """
        if self._box2:
            return self._solve_point(qps, a, r, normal)
        w = self.weights
        aw = a * w[:, None]
        h = (self._normal_matrix(a) if normal is None else normal) + self._eps_eye
        rhs = (np.swapaxes(aw, -1, -2) @ r[..., None])  # AᵀWr (k, m, 1)
        k = len(qps)
        lam = np.empty((k, self.n_vars))
        ok = np.ones(k, dtype=bool)
        feasible: np.ndarray
        try:
            lam[:] = np.linalg.solve(h, rhs)[..., 0]
            feasible = np.asarray(np.isfinite(lam).all(-1))
        except np.linalg.LinAlgError:  # a singular design (ε = 0): every row to the QP
            feasible = np.zeros(k, dtype=bool)
        feasible &= ((lam >= self.lb) & (lam <= self.ub)).all(-1)
        if self.cone.shape[0]:
            feasible &= ((lam @ self.cone.T) <= 0.0).all(-1)
        if not feasible.all():
            rest = np.flatnonzero(~feasible)
            lam[rest], ok[rest] = self._solve_qps([qps[int(i)] for i in rest], h[rest],
                                                  rhs[rest, :, 0])
        res = (a @ lam[..., None])[..., 0] - r
        return lam, np.sqrt((res * res * w).sum(-1)), ok

    def _solve_point(self, qps: Sequence[Any], a: np.ndarray, r: np.ndarray,
                     normal: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`_solve_batch` for a point contact (two variables, box bounds, no cone): the
        2×2 systems ``(AᵀWA + εI) λ = AᵀWr`` solved by Cramer's rule on arrays of k, the rows
        whose λ leaves the box (or whose system is singular) on the box's edges
        (:func:`_box_qp2`), and only degenerate designs (a zero column) to proxsuite. The
        same problems as the general path, without its per-call LAPACK and broadcasting
        overhead: tens of numpy calls on arrays of k in all."""
        w = self.weights
        aw = a * w[:, None]
        if normal is None:
            normal = self._normal_matrix(a)
        eps = self.config.regularization
        h00, h01, h11 = normal[:, 0, 0] + eps, normal[:, 0, 1], normal[:, 1, 1] + eps
        b = np.einsum("knm,kn->km", aw, r)  # AᵀWr (k, 2)
        det = h00 * h11 - h01 * h01
        k = len(b)
        lam = np.empty((k, 2))
        with np.errstate(divide="ignore", invalid="ignore"):
            np.divide(h11 * b[:, 0] - h01 * b[:, 1], det, out=lam[:, 0])
            np.divide(h00 * b[:, 1] - h01 * b[:, 0], det, out=lam[:, 1])
        # NaN (a singular system) fails every comparison: it goes to the box's edges too
        inside = (det > 0.0) & ((lam >= self.lb) & (lam <= self.ub)).all(-1)
        ok = np.ones(k, dtype=bool)
        if not inside.all():
            rows = np.flatnonzero(~inside)
            h = normal[rows] + self._eps_eye
            lam_b, good = _box_qp2(h, b[rows], self.lb, self.ub)
            lam[rows[good]] = lam_b[good]
            self.box_solves += int(good.sum())
            if not good.all():  # a degenerate design: the general path's proxsuite solve
                rest = rows[~good]
                lam[rest], ok[rest] = self._solve_qps([qps[int(i)] for i in rest], h[~good],
                                                      b[rest])
        res = (a @ lam[..., None])[..., 0] - r
        return lam, np.sqrt((res * res * w).sum(-1)), ok

    def _solve_qps(self, qps: Sequence[Any], h: np.ndarray, b: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
        """proxsuite on ``min ½λᵀHλ − bᵀλ`` in the bounds and cone, one QP object each."""
        solved = proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
        lam = np.empty((len(qps), self.n_vars))
        ok = np.ones(len(qps), dtype=bool)
        for i, qp in enumerate(qps):
            qp.update(H=h[i], g=-b[i], update_preconditioner=True)
            qp.solve()
            lam[i] = qp.results.x
            ok[i] = qp.results.info.status == solved
            self.qp_solves += 1
        return lam, ok

    def solve_at(self, r: torch.Tensor | np.ndarray, jac: torch.Tensor | np.ndarray,
                 s_c: np.ndarray | None = None) -> WrenchEstimate:
        """Known location: ``r`` (P, n), ``jac`` (P, 6, n) the Jacobians at the contact."""
        rr = _np(r)
        a = self.design(jac)
        p = rr.shape[0]
        lam, res, ok = self._solve_batch(self._arbitrary, a, rr)
        s = np.full(p, np.nan) if s_c is None else np.asarray(s_c, float)
        return WrenchEstimate(np.zeros(p, dtype=int), s, lam @ self.basis.T, res, ok)

    def solve_at_disk(self, r: torch.Tensor | np.ndarray, jac_all: torch.Tensor | np.ndarray,
                      disk: Sequence[int] | np.ndarray) -> WrenchEstimate:
        """Known disk (1-based, e.g. from the sensory skin), with ``jac_all`` (P, D, 6, n)."""
        rr = _np(r)
        a_all = self.design(jac_all)
        p = rr.shape[0]
        idx = np.array([self._candidate_index(int(d)) for d in disk])
        qps = [self._qps[i][idx[i]] for i in range(p)]
        lam, res, ok = self._solve_batch(qps, a_all[np.arange(p), idx], rr)
        return WrenchEstimate(self.disk_numbers[idx], self.disk_positions[idx],
                              lam @ self.basis.T, res, ok)

    def localize(self, r: torch.Tensor | np.ndarray, jac_all: torch.Tensor | np.ndarray,
                 detect: np.ndarray | None = None) -> Localization:
        """Solve at every candidate, pick the best fit with hysteresis (P rows).

        ``detect`` (P,) bool: segments currently in contact; the others keep no current disk
        (their hysteresis restarts), though their fits are still reported.
        """
        rr = _np(r)
        a_all = self.design(jac_all)
        p, d = rr.shape[0], self.n_candidates
        solve = self._tracked(p, d)  # (P, D) bool: the candidates solved this call
        rows_i, disks_i = np.nonzero(solve)
        qps = _QpView(self._qps, rows_i, disks_i)
        normal = self._normal_matrix(a_all)  # (P, D, m, m): the solves and detectability
        lam_f, res_f, ok_f = self._solve_batch(qps, a_all[rows_i, disks_i], rr[rows_i],
                                               normal[rows_i, disks_i])
        lam = np.zeros((p, d, self.n_vars))
        res = np.full((p, d), np.inf)  # not solved this call: never the best fit
        ok = np.zeros((p, d), dtype=bool)
        lam[rows_i, disks_i], res[rows_i, disks_i], ok[rows_i, disks_i] = lam_f, res_f, ok_f
        order = np.argsort(res, axis=1)
        best, second = order[:, 0], order[:, 1] if d > 1 else order[:, 0]
        chosen = best.copy()
        for i in range(p):
            cur = self._current[i]
            if cur >= 0 and res[i, best[i]] >= (1.0 - self.config.hysteresis) * res[i, cur]:
                chosen[i] = cur
        runner = np.where(chosen == best, second, best)
        rows = np.arange(p)
        norm_r = np.sqrt((rr * rr * self.weights).sum(-1))
        margin = (res[rows, runner] - res[rows, chosen]) / np.maximum(norm_r, 1e-300)
        if detect is None:
            self._current = chosen.copy()
        else:
            self._current = np.where(np.asarray(detect, bool), chosen, -1)
        # σ_min(W^½ A) = √λ_min(AᵀWA): the eigenvalues of the m×m normal matrices already
        # formed, rather than an SVD of every n×m design
        sing = np.sqrt(np.maximum(_lambda_min(normal), 0.0))
        wr = lam @ self.basis.T
        return Localization(self.disk_numbers[chosen], self.disk_positions[chosen],
                            wr[rows, chosen], res[rows, chosen], ok[rows, chosen],
                            self.disk_numbers[runner], np.clip(margin, 0.0, 1.0), res, sing, wr)

    def _tracked(self, p: int, d: int) -> np.ndarray:
        """Which (row, candidate) QPs to solve: all, or a window around each held disk."""
        w = self.config.track_window
        self._calls += 1
        if w is None or self._calls % self.config.full_sweep_every == 0:
            return np.ones((p, d), dtype=bool)
        cur = self._current[:p]
        idx = np.arange(d)
        near = np.abs(idx[None, :] - cur[:, None]) <= w
        return np.where((cur >= 0)[:, None], near, True)

    def _candidate_index(self, disk: int) -> int:
        hits = np.nonzero(self.disk_numbers == disk)[0]
        if len(hits) == 0:
            raise EstimatorConfigError(
                f"disk {disk} is not a candidate (candidates: {self.disk_numbers.tolist()})")
        return int(hits[0])


class _QpView(Sequence[Any]):
    """The (row, candidate) QP objects of a localization, looked up only when one is used."""

    def __init__(self, qps: list[list[Any]], rows: np.ndarray, disks: np.ndarray) -> None:
        self._qps, self._rows, self._disks = qps, rows, disks

    def __len__(self) -> int:
        return len(self._rows)

    def __getitem__(self, i: int) -> Any:  # type: ignore[override]
        return self._qps[self._rows[i]][self._disks[i]]


def _lambda_min(h: np.ndarray) -> np.ndarray:
    """Smallest eigenvalue of symmetric matrices ``h`` (…, m, m): closed form for m = 2."""
    if h.shape[-1] != 2:
        return np.linalg.eigvalsh(h)[..., 0]
    h00, h01, h11 = h[..., 0, 0], h[..., 0, 1], h[..., 1, 1]
    half_trace = 0.5 * (h00 + h11)
    return half_trace - np.sqrt(0.25 * (h00 - h11) ** 2 + h01 * h01)


def _box_qp2(h: np.ndarray, b: np.ndarray, lb: np.ndarray, ub: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray]:
    """Exact ``argmin ½λᵀHλ − bᵀλ`` over the box ``lb ≤ λ ≤ ub`` for k two-variable QPs whose
    unconstrained optimum lies outside the box (``h`` (k, 2, 2) SPD, ``b`` (k, 2)).

    The optimum is then on the box's boundary; on each of its four edges (one variable at a
    bound) the objective is a convex parabola in the other, minimized by clipping its vertex to
    the edge. The best of the four edge minima is the solution. Returns (λ (k, 2), usable (k,)):
    rows with a non-positive diagonal (a degenerate design) are not usable.
    """
    h00, h01, h11 = h[:, 0, 0], h[:, 0, 1], h[:, 1, 1]
    usable = (h00 > 0.0) & (h11 > 0.0)
    d00 = np.where(usable, h00, 1.0)
    d11 = np.where(usable, h11, 1.0)
    # edges 0, 1: λ0 held at lb0, ub0, λ1 = clip((b1 − h01 λ0)/h11); edges 2, 3: λ1 held at
    # lb1, ub1, λ0 = clip((b0 − h01 λ1)/h00); the two pairs each in one set of array calls
    cand = np.empty((4, len(b), 2))
    held0 = np.array([lb[0], ub[0]])[:, None]
    held1 = np.array([lb[1], ub[1]])[:, None]
    cand[:2, :, 0] = held0
    cand[2:, :, 1] = held1
    np.clip((b[:, 1] - h01 * held0) / d11, lb[1], ub[1], out=cand[:2, :, 1])
    np.clip((b[:, 0] - h01 * held1) / d00, lb[0], ub[0], out=cand[2:, :, 0])
    x0, x1 = cand[..., 0], cand[..., 1]
    cost = 0.5 * (h00 * x0 * x0 + 2.0 * h01 * x0 * x1 + h11 * x1 * x1) - b[:, 0] * x0 \
        - b[:, 1] * x1
    best = np.argmin(cost, axis=0)
    return cand[best, np.arange(len(b))], usable


def _np(x: torch.Tensor | np.ndarray) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x, float)
