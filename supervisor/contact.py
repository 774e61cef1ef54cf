"""The loop's contact stage: generalized contact force κ̂ → contact disk, force, level, margin.

Per segment and cycle (docs/model.md §10): the estimators' `WrenchSolver` (proxsuite QPs built once,
warm-started) solves the configured contact type at every candidate disk and picks the best fit
with hysteresis, reporting the runner-up margin (a point contact with every candidate solved,
the default, through the one-row `PointLocalizer` on the solver, its arrays allocated once).
The Jacobians at the disks come from the
loop's own kinematics evaluation (the backbone geometry), refreshed every
`loop.geometry_every` cycles. A contact is present only where the residual leaves its noise
floor; the policy's level is then `|f|` in N at the chosen disk (unit "N"), or the largest
residual-to-threshold ratio (unit "ratio"). With `thresholds.model_uncertainty` the floor of
each coordinate grows with the model's own terms (`set_model_terms`): the bias a robot that
differs from its model shows is not read as a contact.

Two-segment robots: with the coupled chain (`chain`), one localization over the disks of both
segments on the chain residual `[κ̂_parent; κ̂_child]` names the touched segment and disk (one
point contact at a time). With per-segment observers (segments/coupling.py) the child segment
is solved first, and its contact's load on the parent's end disk is removed from the parent's
residual before the parent is solved (`residual` holds what each segment was judged on).

Units: κ̂ in N·m², forces N, arc lengths m; disks numbered 1…D base to tip, 0 = none.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from crguard.estimators.config import ThresholdConfig, WrenchConfig
from crguard.estimators.error_covariance import ModelErrorWhitening
from crguard.estimators.point_localizer import PointLocalizer
from crguard.estimators.thresholds import model_error_threshold
from crguard.estimators.wrench import WrenchSolver
from crguard.segments.chain import ChainRows
from crguard.segments.coupling import SegmentCoupling
from crguard.segments.robot import Robot
from crguard.supervisor.carried_load import CarriedLoadCheck
from crguard.supervisor.config import EstimatorSettings
from crguard.supervisor.contact_baseline import ResidualBaseline
from crguard.supervisor.force_lead import ForceLead
from crguard.supervisor.policy import RatioLevel

FloatArray = npt.NDArray[np.float64]


class ContactStage:
    """Preallocated outputs, rewritten in place by `update` every cycle."""

    def __init__(self, robot: Robot, names: Sequence[str], estimators: EstimatorSettings,
                 unit: str, period_s: float, coupling: SegmentCoupling | None = None,
                 chain: ChainRows | None = None) -> None:
        self.names = tuple(names)
        n = robot.segments[self.names[0]].n_coords
        self.wrench_cfg: WrenchConfig = estimators.wrench
        self.threshold_cfg: ThresholdConfig = estimators.thresholds
        self.unit = unit
        p = len(self.names)
        disks = [np.array([d.s_m for d in robot.segments[s].config.disks]) for s in names]
        n_disks = {len(d) for d in disks}
        if len(n_disks) != 1:
            raise ValueError("every segment needs the same number of disks")
        self.n_disks = n_disks.pop()
        candidates = self.wrench_cfg.candidate_disks or tuple(range(1, self.n_disks + 1))
        if max(candidates) > self.n_disks:
            raise ValueError(
                f"estimators.wrench.candidate_disks {candidates} name disks beyond "
                f"{self.n_disks}"
            )
        self.candidates = np.array(candidates, dtype=np.int64)  # 1-based
        # one solver per segment (its own localization hysteresis), solved in dependency order
        self.solvers = [WrenchSolver(robot.segments[name].params, disks[i], self.wrench_cfg)
                        for i, name in enumerate(self.names)]
        self._fast = [_point_localizer(s) for s in self.solvers]
        #: estimators.wrench.level_fit identity under a weighting, or a pre-contact baseline:
        #: the unweighted fit of the residual as it is, on solvers of its own (their own
        #: hysteresis), gives the policy's level
        self.weighting = self.wrench_cfg.weighting
        lookback_s = self.wrench_cfg.baseline_lookback_s
        self.level_from_plain = lookback_s is not None or (
            self.weighting != "identity" and self.wrench_cfg.level_fit == "identity")
        plain_cfg = self.wrench_cfg.model_copy(update={"weighting": "identity"})
        self._plain = ([WrenchSolver(robot.segments[name].params, disks[i], plain_cfg)
                        for i, name in enumerate(self.names)] if self.level_from_plain else [])
        self._plain_fast = [_point_localizer(s) for s in self._plain]
        #: unweighted, the fit for the disk and the plain fit share their design: one pass
        #: (per row; the chain's in `_build_chain`)
        pairable = self.weighting == "identity" and self.level_from_plain
        self._paired = [False] * p
        if pairable:
            for i, (fast, plain_fast) in enumerate(zip(self._fast, self._plain_fast,
                                                       strict=True)):
                if fast is not None and plain_fast is not None:
                    fast.pair(plain_fast)
                    self._paired[i] = True
        self._chain_paired = pairable  # `_build_chain` pairs the chain's localizers if so
        self.coupling = coupling
        self._order = list(range(p))
        if coupling is not None:  # the child first: its contact loads the parent
            self._order.remove(coupling.child)
            self._order.insert(0, coupling.child)
        #: per-segment observers, a point contact: whether the parent's residual is the
        #: child's load (supervisor/carried_load.py)
        self._carried = (CarriedLoadCheck(robot, self.names, coupling, self.wrench_cfg)
                         if coupling is not None and chain is None
                         and self.wrench_cfg.contact == "point" else None)
        self.chain = chain
        #: the pre-contact residual per fitted row (the chain: one over both segments)
        lookback = 0 if lookback_s is None else max(1, round(lookback_s / period_s))
        self._bases = ([] if not lookback else
                       [ResidualBaseline(2 * n, lookback)] if chain is not None else
                       [ResidualBaseline(n, lookback) for _ in range(p)])
        self._fit_r: FloatArray = np.zeros(2 * n if chain is not None else n)
        if chain is not None:
            self._build_chain(chain, n)
        self._jac: FloatArray = np.zeros((p, len(self.candidates), 6, n))
        self._have_jacobians = False
        #: each row's residual floor (P, n), N·m² (estimators.thresholds.residual_noise)
        self._noise: FloatArray = np.array(self.threshold_cfg.floors(self.names, n), dtype=float)
        # Outputs (P,…): the policy and the snapshot read these.
        self.level: FloatArray = np.zeros(p)
        self.detected = np.zeros(p, dtype=bool)
        self.disk = np.zeros(p, dtype=np.int64)
        self.s_c: FloatArray = np.full(p, math.nan)
        self.force_local: FloatArray = np.zeros((p, 3))
        self.fit_residual: FloatArray = np.full(p, math.nan)
        self.margin: FloatArray = np.full(p, math.nan)
        self.threshold: FloatArray = self._noise.copy()
        self._scratch: FloatArray = np.zeros_like(self.threshold)
        #: whether the threshold follows the model's terms (thresholds.model_uncertainty):
        #: the loop then hands them over every cycle (:meth:`set_model_terms`)
        self.uses_model_terms = self.threshold_cfg.model_uncertainty.any
        self.residual: FloatArray = np.zeros((p, n))  # what each segment was judged on
        self._ratio = RatioLevel(n)
        self._detect = np.ones(1, dtype=bool)
        self._set_up_weighting(robot, n, p)
        #: estimators.wrench.force_lead: the reported force with the residual's lag taken out
        self._lead = (ForceLead(self.wrench_cfg, estimators.gmo, p, n,
                                2 * n if chain is not None else n, period_s)
                      if self.wrench_cfg.force_lead else None)
        #: estimators.wrench.level_lead (unit N): the level the policy compares with its STOP
        #: threshold, the larger of `level` and the led force's magnitude (P,), N; None
        #: without it (the policy compares `level`)
        lead_level = self._lead is not None and self.wrench_cfg.level_lead and unit != "ratio"
        self.stop_level: FloatArray | None = np.zeros(p) if lead_level else None
        self._led: FloatArray = np.zeros(p)  # this cycle's led force magnitude per row, N
        #: estimators.wrench.level_lead_cap (None: uncapped) and the capped led force (P,), N
        self._lead_cap = self.wrench_cfg.level_lead_cap
        self._led_capped: FloatArray = np.zeros(p)

    def _build_chain(self, chain: ChainRows, n: int) -> None:
        """The coupled chain's solver over the candidates of both segments (numbered along the
        chain, the parent's first) and its buffers."""
        cand = np.concatenate([self.candidates, self.candidates + chain.parent_disks])
        cfg = self.wrench_cfg.model_copy(
            update={"candidate_disks": tuple(int(c) for c in cand)})
        self.chain_solver = WrenchSolver(chain.chain,  # type: ignore[arg-type]
                                         chain.chain.disk_positions.numpy(), cfg)
        self._chain_fast = _point_localizer(self.chain_solver)
        self._chain_plain = (WrenchSolver(chain.chain,  # type: ignore[arg-type]
                                          chain.chain.disk_positions.numpy(),
                                          cfg.model_copy(update={"weighting": "identity"}))
                             if self.level_from_plain else None)
        self._chain_plain_fast = (None if self._chain_plain is None
                                  else _point_localizer(self._chain_plain))
        fast, plain_fast = self._chain_fast, self._chain_plain_fast
        if self._chain_paired and fast is not None and plain_fast is not None:
            fast.pair(plain_fast)
        self._chain_paired = fast is not None and fast.paired
        self._chain_cand = cand
        self._chain_jac: FloatArray = np.zeros((1, len(cand), 6, 2 * n))
        self._chain_r: FloatArray = np.zeros((1, 2 * n))
        self._chain_thr: FloatArray = np.zeros(2 * n)
        self._chain_force: FloatArray = np.zeros(3)  # N, local frame

    def _set_up_weighting(self, robot: Robot, n: int, p: int) -> None:
        """Buffers of `estimators.wrench.weighting` (docs/model.md §10): the solvers' own
        weight arrays (the fast path holds the same arrays) rescaled per fit (``threshold``),
        or the model error's covariance whitening each fit (``model_error``)."""
        self._base_weights = [s.weights.copy() for s in self.solvers]
        if self.chain is not None:
            self._chain_base_weights = self.chain_solver.weights.copy()
            rows = self.chain.rows
            self._chain_noise: FloatArray = np.concatenate([self._noise[rows[0]],
                                                            self._noise[rows[1]]])
        #: the signed, lagged model terms the covariance is built from (set_model_directions)
        self.uses_model_directions = self.weighting == "model_error"
        if not self.uses_model_directions:
            return
        mu = self.threshold_cfg.model_uncertainty
        if not mu.any:
            raise ValueError("estimators.wrench.weighting: model_error scales the model error "
                             "by estimators.thresholds.model_uncertainty; set its fractions or "
                             "use weighting: identity")
        modes = {robot.segments[s].config.n_modes for s in self.names}
        m = next(iter(modes))
        if len(modes) != 1 or 2 * m != n:
            raise ValueError("weighting: model_error needs every segment's coordinates as "
                             "[x modes; y modes] of one n_modes")
        axes = [np.arange(m), np.arange(m, n)]
        #: the Jacobian rows the contact type's design reads (a point contact: f_x, f_y)
        self._design_rows = 2 if self.wrench_cfg.contact == "point" else 6
        fractions = (mu.stiffness, mu.gravity, mu.friction, mu.inertia)
        self._whiten = [ModelErrorWhitening(self._noise[i], axes, [np.arange(n)], *fractions)
                        for i in range(p)]
        self._dir_k: FloatArray = np.zeros((p, n))  # signed lagged K q per row, N·m²
        self._dir_g: FloatArray = np.zeros((p, n))  # signed lagged G per row, N·m²
        self._bound_f: FloatArray = np.zeros((p, n))  # lagged |Q_f| per row, N·m²
        self._bound_m: FloatArray = np.zeros((p, n))  # |m| per row (0: not tracked)
        self._white_r: FloatArray = np.zeros(n)
        self._white_jac: FloatArray = np.zeros(self._jac.shape[1:])
        if self.chain is not None:
            two = [np.arange(2 * n)[:n], np.arange(2 * n)[n:]]
            self._chain_whiten = ModelErrorWhitening(
                self._chain_noise, [a + k * n for k in (0, 1) for a in axes], two, *fractions)
            self._chain_white_r: FloatArray = np.zeros(2 * n)
            self._chain_white_jac: FloatArray = np.zeros(self._chain_jac.shape[1:])
            self._chain_terms: FloatArray = np.zeros((4, 2 * n))

    def set_jacobians(self, node_jacobians: FloatArray, disk_nodes: npt.NDArray[np.int64],
                      rotation: FloatArray | None = None, position: FloatArray | None = None
                      ) -> None:
        """Body Jacobians at the candidate disks from the loop's kinematics evaluation.

        `node_jacobians` (P, K, 6, n) at the backbone nodes (the disks are nodes), `disk_nodes`
        (P, D) node index of each disk. The pose changes slowly against the loop rate, so the
        loop refreshes these with the geometry instead of a second kinematics call per cycle.
        Per-segment observers also need the nodes' frames, `rotation` (P, K, 3, 3) and
        `position` (P, K, 3) m, each in its segment's base frame: the child's disks carried to
        the parent (supervisor/carried_load.py).
        """
        rows = np.arange(node_jacobians.shape[0])[:, None]
        self.set_disk_jacobians(node_jacobians[rows, disk_nodes])
        check = self._carried
        if check is not None:
            if rotation is None or position is None:
                raise ValueError("per-segment observers: set_jacobians needs the nodes' "
                                 "rotation and position (the child's disks for the parent)")
            p, c = check.parent, check.child
            check.set_pose(node_jacobians[p, -1], rotation[c, disk_nodes[c]],
                           position[c, disk_nodes[c]], node_jacobians[p, disk_nodes[p]])

    def set_disk_jacobians(self, disk_jacobians: FloatArray) -> None:
        """Body Jacobians (P, D, 6, n) at every disk, base to tip (a chain: (1, D_p + D_d, 6,
        n_p + n_d), the parent's disks first)."""
        if self.chain is not None:  # np.take into the preallocated buffer: no copy made
            np.take(disk_jacobians[0], self._chain_cand - 1, axis=0, out=self._chain_jac[0])
        else:
            np.take(disk_jacobians, self.candidates - 1, axis=1, out=self._jac)
        self._have_jacobians = True

    def set_model_terms(self, stiffness: FloatArray, gravity: FloatArray,
                        friction: FloatArray, inertia: FloatArray | None = None) -> None:
        """This cycle's model terms per segment (P, n), N·m² (``Kq``, ``G``, ``Q_f`` from the
        observer's model call, and the observer's inertia response ``m`` where it tracks one):
        the per-coordinate threshold becomes the noise floor plus their configured relative
        uncertainty (``model_error_threshold``)."""
        model_error_threshold(self._noise, self.threshold_cfg.model_uncertainty, stiffness,
                              gravity, friction, out=self.threshold, scratch=self._scratch,
                              inertia=inertia)
        if self.uses_model_directions:
            np.copyto(self._bound_f, friction)
            if inertia is not None:
                np.copyto(self._bound_m, inertia)

    def set_model_directions(self, stiffness: FloatArray, gravity: FloatArray) -> None:
        """This cycle's signed ``K q`` and ``G`` per segment (P, n), N·m², through the
        observer's lag as the bounds of :meth:`set_model_terms` (``H`` is linear: a
        stiffness off by δ leaves δ·H{Kq}): the directions of the model error's covariance
        (``weighting: model_error``)."""
        np.copyto(self._dir_k, stiffness)
        np.copyto(self._dir_g, gravity)

    def update(self, residual: FloatArray, valid: npt.NDArray[np.bool_],
               observed_force: FloatArray | None = None) -> None:
        """Localize and size the contact of every segment from κ̂ (`residual`, P×n).

        Per-segment coupling removes the child's contact load from the parent's residual.
        ``observed_force`` (P, 3), N, local frame: where a row is finite, the child's contact
        force as its observer residual alone sees it (an estimator that fuses a lag-free
        sensor, such as the skin, reports more than the parent's lagging observer holds yet);
        elsewhere the child's fitted force is used."""
        np.copyto(self.residual, residual)
        self._led[:] = 0.0
        if self.chain is not None:
            self._update_chain(valid)
        else:
            self._update_rows(valid, observed_force)
        if self._lead is not None:
            self._lead.push(self.residual, valid)
        if self.stop_level is not None:  # NaN where the level is (a fault)
            led = self._led
            if self._lead_cap is not None:
                np.multiply(self.level, self._lead_cap, out=self._led_capped)
                np.minimum(led, self._led_capped, out=self._led_capped)
                led = self._led_capped
            np.maximum(self.level, led, out=self.stop_level)

    def _update_rows(self, valid: npt.NDArray[np.bool_], observed_force: FloatArray | None
                     ) -> None:
        coupling = self.coupling
        for i in self._order:
            if coupling is not None and i == coupling.parent and self._carried_from_child(
                    i, bool(valid[i])):
                continue
            if coupling is not None and i == coupling.parent and self.detected[coupling.child]:
                c = coupling.child
                force = self.force_local[c]
                if observed_force is not None and np.isfinite(observed_force[c]).all():
                    force = observed_force[c]
                self.residual[i] -= coupling.transfer(force, int(self.disk[c]))
            self._update_row(i, self.residual[i], bool(valid[i]))

    def _carried_from_child(self, i: int, valid: bool) -> bool:
        """Per-segment observers: when the parent's residual as it is, over its floor, fits
        best as a load on one of the child's disks, the parent row reports no contact of its
        own (level 0) and its pre-contact reference is left as it was."""
        check = self._carried
        if check is None:
            return False
        r = self.residual[i]
        if not (valid and self._have_jacobians and bool(np.isfinite(r).all())
                and bool((np.abs(r) > self.threshold[i]).any())):
            check.reset()
            return False
        if not check.carried(r):
            return False
        self.solvers[i].reset()
        if self._plain:
            self._plain[i].reset()
        self._none_row(i)
        self.level[i] = 0.0
        return True

    def _update_chain(self, valid: npt.NDArray[np.bool_]) -> None:
        """One localization over both segments' disks on the chain residual."""
        chain = self.chain
        assert chain is not None
        p, c = chain.rows
        n = self.residual.shape[1]
        r = self._chain_r
        r[0, :n], r[0, n:] = self.residual[p], self.residual[c]
        self._chain_thr[:n], self._chain_thr[n:] = self.threshold[p], self.threshold[c]
        ok = bool(valid[p] and valid[c])
        finite = bool(np.isfinite(r).all())
        for i in (p, c):
            self._none_row(i)
            rr = self.residual[i]
            self.level[i] = (math.nan if not finite else
                             self._ratio(rr, self.threshold[i]) if self.unit == "ratio" and ok
                             else 0.0)
        present = (finite and ok and self._have_jacobians
                   and bool((np.abs(r[0]) > self._chain_thr).any()))
        if not present:
            if self._bases:
                self._contact_free(self._bases[0], r[0], ok, finite)
            self.chain_solver.reset()
            if self._chain_plain is not None:
                self._chain_plain.reset()
            return
        jac = self._chain_jac[0]
        r0 = r[0]
        held = bool(self._bases) and self._bases[0].contact()
        if held:  # the disk from the change since before the contact
            r0 = np.subtract(r0, self._bases[0].value, out=self._fit_r)
        if self.weighting == "threshold":
            _threshold_weights(self.chain_solver.weights, self._chain_base_weights,
                               self._chain_noise, self._chain_thr)
        elif self.weighting == "model_error":
            terms = self._chain_terms
            for k, x in enumerate((self._dir_k, self._dir_g, self._bound_f, self._bound_m)):
                terms[k, :n], terms[k, n:] = x[p], x[c]
            sigma = self._chain_whiten.covariance(*terms)
            if self._chain_whiten.whiten(sigma, r0, jac, self._chain_white_r,
                                         self._chain_white_jac, self._design_rows):
                r0, jac = self._chain_white_r, self._chain_white_jac
        fast = self._chain_fast
        force = self._chain_force
        paired = self._chain_paired
        if fast is not None:
            if paired:  # and the plain fit of the residual as it is, in the same pass
                fast.localize_pair(r0, self._chain_r[0], jac)
            else:
                fast.localize(r0, jac)
            chain_disk, s_c, index = fast.disk, fast.s_c, fast.index
            force[:2], force[2] = fast.force, 0.0
            fit, margin = fast.residual, fast.margin
        else:
            loc = self.chain_solver.localize(r0[None], jac[None], detect=self._detect)
            chain_disk, s_c = int(loc.disk[0]), float(loc.s_c[0])
            index = int(np.flatnonzero(self.chain_solver.disk_numbers == chain_disk)[0])
            force[:] = loc.wrench[0, :3]
            fit, margin = float(loc.residual[0]), float(loc.margin[0])
        row, disk = chain.segment_disk(chain_disk)
        self.detected[row] = True
        plain = self._chain_plain
        if plain is not None and (held or self.unit != "ratio"):
            # the force at the chosen disk from the residual as it is (`held`); the level
            # on the segment the plain fit names: the policy sees the plain fit alone
            level, plain_disk = self._plain_fit(plain, self._chain_plain_fast, self._chain_r[0],
                                                self._chain_jac[0], index if held else None,
                                                force, paired)
            if self.unit != "ratio":
                self.level[chain.segment_disk(plain_disk)[0]] = level
        elif self.unit != "ratio":
            self.level[row] = float(math.hypot(force[0], force[1]))
        if self._lead is not None:
            self._lead.add(force, self._chain_jac[0, index], self.residual, (p, c))
            if self.stop_level is not None:
                self._led[row] = math.hypot(force[0], force[1])
        self.disk[row] = disk
        self.s_c[row] = s_c - chain.parent_length if row == c else s_c
        self.force_local[row] = force
        self.fit_residual[row] = fit
        self.margin[row] = margin

    def _update_row(self, i: int, r: FloatArray, valid: bool) -> None:
        finite = bool(np.isfinite(r).all())
        if not finite or not self._have_jacobians:
            if self._bases:
                self._contact_free(self._bases[i], r, valid, finite)
            self.solvers[i].reset()
            if self._plain:
                self._plain[i].reset()
            self._none_row(i)
            self.level[i] = 0.0 if finite else math.nan
            return
        # A contact exists only where the residual leaves the noise floor (docs/model.md §11);
        # below it a weakly detectable disk would turn noise into a large fitted force.
        present = valid and bool((np.abs(r) > self.threshold[i]).any())
        ratio = self.unit == "ratio"
        if not present:
            # Nothing over the noise floor: no QP to solve this cycle (most cycles).
            if self._bases:
                self._contact_free(self._bases[i], r, valid, finite)
            self.solvers[i].reset()
            if self._plain:
                self._plain[i].reset()
            self._none_row(i)
            self.level[i] = self._ratio(r, self.threshold[i]) if ratio and valid else 0.0
            return
        fast = self._fast[i]
        self.detected[i] = True
        jac = self._jac[i]
        fit_r = r
        held = bool(self._bases) and self._bases[i].contact()
        if held:  # the disk from the change since before the contact
            fit_r = np.subtract(r, self._bases[i].value, out=self._fit_r)
        if self.weighting == "threshold":
            _threshold_weights(self.solvers[i].weights, self._base_weights[i], self._noise[i],
                               self.threshold[i])
        elif self.weighting == "model_error":
            whiten = self._whiten[i]
            sigma = whiten.covariance(self._dir_k[i], self._dir_g[i], self._bound_f[i],
                                      self._bound_m[i])
            if whiten.whiten(sigma, fit_r, jac, self._white_r, self._white_jac,
                             self._design_rows):
                fit_r, jac = self._white_r, self._white_jac
        paired = self._paired[i]
        if fast is not None:
            if paired:  # and the plain fit of the residual as it is, in the same pass
                fast.localize_pair(fit_r, r, jac)
            else:
                fast.localize(fit_r, jac)
            self.disk[i], self.s_c[i], index = fast.disk, fast.s_c, fast.index
            self.force_local[i, :2], self.force_local[i, 2] = fast.force, 0.0
            self.fit_residual[i], self.margin[i] = fast.residual, fast.margin
        else:
            loc = self.solvers[i].localize(fit_r[None], jac[None], detect=self._detect)
            self.disk[i], self.s_c[i] = int(loc.disk[0]), float(loc.s_c[0])
            index = int(np.flatnonzero(self.solvers[i].disk_numbers == self.disk[i])[0])
            self.force_local[i] = loc.wrench[0, :3]
            self.fit_residual[i], self.margin[i] = float(loc.residual[0]), float(loc.margin[0])
        force = self.force_local[i]
        if self.level_from_plain and (held or not ratio):
            # the force at the chosen disk from the residual as it is (`held`); the policy's
            # level from the unweighted fit at its own disk
            level, _ = self._plain_fit(self._plain[i], self._plain_fast[i], r, self._jac[i],
                                       index if held else None, force, paired)
            if not ratio:
                self.level[i] = level
        if ratio:
            self.level[i] = self._ratio(r, self.threshold[i])
        elif not self.level_from_plain:
            self.level[i] = float(math.hypot(force[0], force[1]))
        if self._lead is not None:
            self._lead.add(force, self._jac[i, index], self.residual, (i,))
            if self.stop_level is not None:
                self._led[i] = math.hypot(force[0], force[1])

    @property
    def uses_baseline(self) -> bool:
        """Whether the stage needs every cycle's residual, contact-free ones too
        (:meth:`contact_free`): the contact placed on the residual's change since before it
        (``estimators.wrench.baseline_lookback_s``), or the force's lead
        (``force_lead``: ṙ over the last cycles)."""
        return bool(self._bases) or self._lead is not None

    def contact_free(self, residual: FloatArray, valid: npt.NDArray[np.bool_]) -> None:
        """What :meth:`update` does with ``residual`` (P, n) on a cycle its caller knows to
        be contact-free (finite, within every threshold) when the outputs already say "no
        contact": only the pre-contact baselines and the lead's ring see it (the detection
        study's shortcut)."""
        if self._lead is not None:
            np.copyto(self.residual, residual)
            self._lead.push(residual, valid)
        if not self._bases:
            return
        if self.chain is not None:
            p, c = self.chain.rows
            n = residual.shape[1]
            r = self._fit_r
            r[:n], r[n:] = residual[p], residual[c]
            self._contact_free(self._bases[0], r, bool(valid[p] and valid[c]), True)
            return
        for i, base in enumerate(self._bases):
            self._contact_free(base, residual[i], bool(valid[i]), True)

    @staticmethod
    def _contact_free(base: ResidualBaseline, r: FloatArray, valid: bool, finite: bool
                      ) -> None:
        if not finite:
            base.reset()
        elif valid:
            base.quiet(r)

    def _plain_fit(self, solver: WrenchSolver, fast: PointLocalizer | None, r: FloatArray,
                   jac: FloatArray, at: int | None, force: FloatArray, fitted: bool = False
                   ) -> tuple[float, int]:
        """The unweighted fit of the residual as it is, ``r``: the force magnitude (N) at its
        own best disk and that disk (1-based, the solver's numbering), the level the policy
        compares (under a weighting with `level_fit: identity`, or on a pre-contact
        baseline); the chain puts it on the segment this disk is on. With ``at`` (a candidate
        index) it also writes its force at that disk into ``force`` (3,), N, local frame.
        ``fitted``: ``fast`` already holds this fit (:meth:`PointLocalizer.localize_pair`).

        On a pre-contact baseline the disk comes from the change since before the contact,
        which a bias that was there before does not pull, and the force from the residual as
        it is at that disk: a contact that rose more slowly than the lookback is partly in the
        reference, and the change alone would read it short for as long as it lasts."""
        if fast is not None:
            if not fitted:
                fast.localize(r, jac)
            if at is not None:
                force[:2], force[2] = fast.forces[at], 0.0
            return float(math.hypot(fast.force[0], fast.force[1])), fast.disk
        loc = solver.localize(r[None], jac[None], detect=self._detect)
        if at is not None:
            force[:] = loc.wrenches[0, at, :3]
        return float(math.hypot(loc.wrench[0, 0], loc.wrench[0, 1])), int(loc.disk[0])

    def reset(self) -> None:
        """Forget the chosen disk (hysteresis state) and every output."""
        for solver in (*self.solvers, *self._plain):
            solver.reset()
        for base in self._bases:
            base.reset()
        if self.chain is not None:
            self.chain_solver.reset()
            if self._chain_plain is not None:
                self._chain_plain.reset()
        self._none(np.ones(len(self.names), dtype=bool))
        self.level[:] = 0.0
        if self.stop_level is not None:
            self.stop_level[:] = 0.0

    def _none(self, mask: npt.NDArray[np.bool_]) -> None:
        for i in np.flatnonzero(mask):
            self._none_row(int(i))

    def _none_row(self, i: int) -> None:
        self.detected[i] = False
        self.disk[i] = 0
        self.s_c[i] = math.nan
        self.force_local[i] = 0.0
        self.fit_residual[i] = math.nan
        self.margin[i] = math.nan


def _threshold_weights(out: FloatArray, base: FloatArray, floor: FloatArray,
                       threshold: FloatArray) -> None:
    """``out = base · (floor / threshold)²`` in place (no allocation)."""
    np.divide(floor, threshold, out=out)
    np.square(out, out=out)
    np.multiply(out, base, out=out)


def _point_localizer(solver: WrenchSolver) -> PointLocalizer | None:
    """The loop's fast path where it applies (a point contact, every candidate solved), else
    None: the solver's general localization."""
    cfg = solver.config
    if cfg.contact != "point" or cfg.track_window is not None:
        return None
    return PointLocalizer(solver)
