"""The loop's contact stage: generalized contact force κ̂ → contact disk, force, level, margin.

Per segment and cycle (MODEL.md §10): the estimators' `WrenchSolver` (proxsuite QPs built once,
warm-started) solves the configured contact type at every candidate disk and picks the best fit
with hysteresis, reporting the runner-up margin. The Jacobians at the disks come from the
loop's own kinematics evaluation (the backbone geometry), refreshed every
`loop.geometry_every` cycles. A contact is present only where the residual leaves its noise
floor; the policy's level is then `|f|` in N at the chosen disk (unit "N"), or the largest
residual-to-threshold ratio (unit "ratio").

Units: κ̂ in N·m², forces N, arc lengths m; disks numbered 1…D base to tip, 0 = none.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from crguard.estimators.config import ThresholdConfig, WrenchConfig
from crguard.estimators.wrench import WrenchSolver
from crguard.segments.robot import Robot
from crguard.supervisor.config import EstimatorSettings
from crguard.supervisor.policy import RatioLevel

FloatArray = npt.NDArray[np.float64]


class ContactStage:
    """Preallocated outputs, rewritten in place by `update` every cycle."""

    def __init__(self, robot: Robot, names: Sequence[str], estimators: EstimatorSettings,
                 unit: str, period_s: float) -> None:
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
        s_all = np.stack(disks)
        self.solver = WrenchSolver(robot.stacked_params(list(names)), s_all[0],
                                   self.wrench_cfg)
        if not np.allclose(s_all, s_all[0]):
            raise ValueError("every segment needs its disks at the same arc lengths")
        self._jac: FloatArray = np.zeros((p, len(self.candidates), 6, n))
        self._have_jacobians = False
        noise = self.threshold_cfg.residual_noise
        noise_vec = np.broadcast_to(np.asarray(noise, dtype=float), (n,)) if not isinstance(
            noise, tuple) or len(noise) == n else None
        if noise_vec is None:
            raise ValueError(
                f"estimators.thresholds.residual_noise has {len(noise)} values for {n} "  # type: ignore[arg-type]
                "coordinates; give one or one per coordinate"
            )
        # Outputs (P,…): the policy and the snapshot read these.
        self.level: FloatArray = np.zeros(p)
        self.detected = np.zeros(p, dtype=bool)
        self.disk = np.zeros(p, dtype=np.int64)
        self.s_c: FloatArray = np.full(p, math.nan)
        self.force_local: FloatArray = np.zeros((p, 3))
        self.fit_residual: FloatArray = np.full(p, math.nan)
        self.margin: FloatArray = np.full(p, math.nan)
        self.threshold: FloatArray = np.tile(noise_vec, (p, 1)).astype(float)
        self._ratio = RatioLevel(n)

    def set_jacobians(self, node_jacobians: FloatArray, disk_nodes: npt.NDArray[np.int64]
                      ) -> None:
        """Body Jacobians at the candidate disks from the loop's kinematics evaluation.

        `node_jacobians` (P, K, 6, n) at the backbone nodes (the disks are nodes), `disk_nodes`
        (P, D) node index of each disk. The pose changes slowly against the loop rate, so the
        loop refreshes these with the geometry instead of a second kinematics call per cycle.
        """
        for i in range(node_jacobians.shape[0]):
            self._jac[i] = node_jacobians[i, disk_nodes[i, self.candidates - 1]]
        self._have_jacobians = True

    def update(self, residual: FloatArray, valid: npt.NDArray[np.bool_]) -> None:
        """Localize and size the contact of every segment from κ̂ (`residual`, P×n)."""
        p = residual.shape[0]
        finite: npt.NDArray[np.bool_] = np.asarray(np.isfinite(residual).all(axis=1))
        if not finite.any() or not self._have_jacobians:
            self._none(np.ones(p, dtype=bool))
            self.level[:] = np.where(finite, 0.0, math.nan)
            return
        r = np.where(finite[:, None], residual, 0.0)
        # A contact exists only where the residual leaves the noise floor (MODEL.md §11);
        # below it a weakly detectable disk would turn noise into a large fitted force.
        present: npt.NDArray[np.bool_] = np.asarray(
            valid & finite & (np.abs(r) > self.threshold).any(axis=1)
        )
        if not present.any():
            # Nothing over the noise floor: no QP to solve this cycle (most cycles).
            self.solver.reset()
            for i in range(p):
                self._none_row(i)
                if self.unit == "ratio":
                    self.level[i] = (self._ratio(residual[i], self.threshold[i])
                                     if valid[i] and finite[i] else (0.0 if finite[i] else
                                                                     math.nan))
                else:
                    self.level[i] = 0.0 if finite[i] else math.nan
            return
        loc = self.solver.localize(r, self._jac, detect=present)
        for i in range(p):
            if not finite[i]:
                self._none_row(i)
                self.level[i] = math.nan
                continue
            force = loc.wrench[i]
            self.detected[i] = bool(present[i])
            if self.unit == "ratio":
                self.level[i] = self._ratio(residual[i], self.threshold[i]) if valid[i] else 0.0
            else:
                self.level[i] = float(math.hypot(force[0], force[1])) if present[i] else 0.0
            if present[i]:
                self.disk[i] = int(loc.disk[i])
                self.s_c[i] = float(loc.s_c[i])
                self.force_local[i] = force[:3]
                self.fit_residual[i] = float(loc.residual[i])
                self.margin[i] = float(loc.margin[i])
            else:
                self._none_row(i)

    def reset(self) -> None:
        """Forget the chosen disk (hysteresis state) and every output."""
        self.solver.reset()
        self._none(np.ones(len(self.names), dtype=bool))
        self.level[:] = 0.0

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
