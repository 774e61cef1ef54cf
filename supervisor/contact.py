"""The loop's contact stage: generalized contact force κ̂ → contact disk, force, level, margin.

Per segment and cycle (MODEL.md §10, point contact): at every candidate disk `d` the residual is
explained by a force `f = [f_x, f_y]` in the local disk frame, `κ̂ ≈ J(s_d)ᵀ S f` with `S` the
first two rows of the wrench (no moment, no `f_z`). All (segment, disk) pairs are solved in one
batched least-squares evaluation; the disk with the smallest fit residual wins, with hysteresis
(another disk takes over only when its fit is better by the configured fraction), and the
runner-up margin is reported. The policy's level is `|f|` in N at the chosen disk (unit "N") or
the largest residual-to-threshold ratio (unit "ratio").

Units: κ̂ in N·m², forces N, arc lengths m; disks numbered 1…D base to tip, 0 = none.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
from crguard.estimators.config import ThresholdConfig, WrenchConfig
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
        if self.wrench_cfg.contact != "point":
            raise ValueError(
                f"estimators.wrench.contact {self.wrench_cfg.contact!r}: the service's contact "
                "stage localizes point contacts; use contact: point"
            )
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
        self._s = np.ascontiguousarray(s_all[:, self.candidates - 1])
        self._a: FloatArray = np.zeros((p, len(self.candidates), n, 2))
        self._ata: FloatArray = np.zeros((p, len(self.candidates), 2, 2))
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
        self._bound = float(self.wrench_cfg.force_bound_n)
        self._hysteresis = float(self.wrench_cfg.hysteresis)
        self._eps = float(self.wrench_cfg.regularization)
        self._over = np.zeros(p, dtype=np.int64)
        self._under = np.zeros(p, dtype=np.int64)

    def set_jacobians(self, node_jacobians: FloatArray, disk_nodes: npt.NDArray[np.int64]
                      ) -> None:
        """Body Jacobians at the candidate disks from the loop's kinematics evaluation.

        `node_jacobians` (P, K, 6, n) at the backbone nodes, `disk_nodes` (P, D) node index of
        each disk. The pose changes slowly against the loop rate, so the loop refreshes these
        with the geometry (every `loop.geometry_every` cycles) instead of paying a second
        kinematics evaluation per cycle.
        """
        for i in range(node_jacobians.shape[0]):
            nodes = disk_nodes[i, self.candidates - 1]
            # (C, 6, n) → A = (J S)ᵀ = first two rows, transposed: (C, n, 2)
            self._a[i] = node_jacobians[i, nodes, :2, :].transpose(0, 2, 1)
        a = self._a
        self._ata = np.einsum("pcni,pcnj->pcij", a, a)
        self._ata[..., 0, 0] += self._eps
        self._ata[..., 1, 1] += self._eps
        self._have_jacobians = True

    def update(self, residual: FloatArray, valid: npt.NDArray[np.bool_]) -> None:
        """Localize and size the contact of every segment from κ̂ (`residual`, P×n)."""
        p = residual.shape[0]
        finite = np.isfinite(residual).all(axis=1)
        if not finite.any() or not self._have_jacobians:
            self._none(np.ones(p, dtype=bool))
            self.level[:] = np.where(finite, 0.0, math.nan)
            return
        # Normal equations of min ‖A f − κ̂‖² + ε‖f‖² per (segment, candidate disk).
        a = self._a
        ata = self._ata
        r = np.where(finite[:, None], residual, 0.0)
        atr = np.einsum("pcni,pn->pci", a, r)
        f = np.linalg.solve(ata, atr[..., None])[..., 0]  # (P, C, 2)
        np.clip(f, -self._bound, self._bound, out=f)
        fit = np.linalg.norm(np.einsum("pcni,pci->pcn", a, f) - r[:, None, :], axis=-1)
        order = np.argsort(fit, axis=1)
        r_norm = np.linalg.norm(r, axis=1)
        for i in range(p):
            if not finite[i]:
                self._none_row(i)
                self.level[i] = math.nan
                continue
            best = int(order[i, 0])
            current = int(self.disk[i])
            if current:
                cur_idx = int(np.searchsorted(self.candidates, current))
                if (cur_idx < len(self.candidates) and self.candidates[cur_idx] == current
                        and fit[i, best] > (1.0 - self._hysteresis) * fit[i, cur_idx]):
                    best = cur_idx
            runner = int(order[i, 1]) if order.shape[1] > 1 else best
            if runner == best:
                runner = int(order[i, 0])
            force = f[i, best]
            # A contact exists only where the residual leaves the noise floor (MODEL.md §11);
            # below it a weakly detectable disk would turn noise into a large fitted force.
            present = bool(valid[i]) and bool((np.abs(residual[i]) > self.threshold[i]).any())
            self.detected[i] = present
            if self.unit == "ratio":
                self.level[i] = self._ratio(residual[i], self.threshold[i]) if valid[i] else 0.0
            else:
                self.level[i] = float(math.hypot(force[0], force[1])) if present else 0.0
            if present:
                self.disk[i] = int(self.candidates[best])
                self.s_c[i] = float(self._s[i, best])
                self.force_local[i, 0] = force[0]
                self.force_local[i, 1] = force[1]
                self.force_local[i, 2] = 0.0
                self.fit_residual[i] = float(fit[i, best]) / max(float(r_norm[i]), 1e-12)
                self.margin[i] = (float(fit[i, runner]) - float(fit[i, best])) / max(
                    float(r_norm[i]), 1e-12)
            else:
                self._none_row(i)

    def reset(self) -> None:
        """Forget the chosen disk (hysteresis state) and every output."""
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
