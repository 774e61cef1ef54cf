"""Sensory-skin fusion: contact location from the skin, magnitude fused with the residual.

The sensory disks report, per disk, a contact flag and a force magnitude (N). Where the skin
reports contact, the location is known, so the wrench QP is solved at that disk (docs/model.md §10,
known-location mode) on the momentum-observer residual; the force magnitude is then the
inverse-variance weighted least-squares combination of the residual's magnitude ``|λ_r|`` and
the skin's ``f_s``:

    |f| = (|λ_r|/σ_r² + f_s/σ_s²) / (1/σ_r² + 1/σ_s²),   direction from the residual fit,

and the estimate is ``κ̂ = J(s_d)ᵀ S λ_fused`` (N·m²). Without skin contact the GMO residual
passes through unchanged. Disagreement is a diagnostic per segment:

- ``SKIN_WITHOUT_RESIDUAL``: the skin feels contact but the residual force is below the
  contact level — a light touch, or a skin fault;
- ``RESIDUAL_WITHOUT_SKIN``: the residual says contact but no disk feels it — contact on an
  uncovered area, or model error — for at least ``residual_without_skin_hold_s``: the skin's
  frame of a press can reach the loop a cycle or two after the strings' one.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from crguard.segments import SegmentParams
from crguard.segments import dynamics as dyn

from .base import Estimator
from .capabilities import Diagnoses, ReadsSkin, ReportsResidualForce, TakesVelocity
from .config import GmoConfig, SkinFusionConfig
from .gmo import MomentumObserver
from .velocity import VelocitySource
from .wrench import WrenchSolver

AGREE = 0
SKIN_WITHOUT_RESIDUAL = 1
RESIDUAL_WITHOUT_SKIN = 2
DIAGNOSTIC_NAMES = {AGREE: "agree", SKIN_WITHOUT_RESIDUAL: "skin_without_residual",
                    RESIDUAL_WITHOUT_SKIN: "residual_without_skin"}


class SkinFusion(Estimator, TakesVelocity, ReadsSkin, Diagnoses, ReportsResidualForce):
    """GMO residual + skin: known-location QP, fused magnitude, disagreement diagnostics."""

    name = "skin_fusion"
    config_model = SkinFusionConfig
    accepts_known_force = True
    diagnostic_names = tuple(DIAGNOSTIC_NAMES[k] for k in sorted(DIAGNOSTIC_NAMES))
    config: SkinFusionConfig

    def __init__(self, params: SegmentParams,
                 config: SkinFusionConfig | Mapping[str, Any] | None = None,
                 segment_names: Sequence[str] | None = None, batch: int | None = None,
                 velocity: VelocitySource | None = None) -> None:
        self._velocity_override = velocity
        super().__init__(params, config, segment_names, batch)

    def _build(self) -> None:
        cfg = self.config
        gmo_fields = set(GmoConfig.model_fields)
        gmo_cfg = GmoConfig(**{k: v for k, v in cfg.model_dump().items() if k in gmo_fields})
        # compiled, the observer's model call also returns the disk Jacobians (no second
        # kinematics evaluation per cycle)
        self.gmo = MomentumObserver(self.params, gmo_cfg, self.segment_names,
                                    velocity=self._velocity_override, batch=self.n_segments,
                                    geometry=gmo_cfg.compile)
        disk_s = torch.gather(self.params.nodes, 1, self.params.disk_nodes)[0]
        self.solver = WrenchSolver(self.params, disk_s.cpu().numpy(), cfg.wrench)
        p, d = self.n_segments, len(disk_s)
        self.n_disks = d
        self._skin_contact = np.zeros((p, d), dtype=bool)
        self._skin_force = np.zeros((p, d))
        self.diagnostic = np.zeros(p, dtype=int)
        self.disk = np.zeros(p, dtype=int)  # 1-based disk used this cycle (0: none)
        self.force_local = np.zeros((p, 3))  # fused local-frame force, N
        #: the contact force as the observer residual alone fits it (local frame, N; at the
        #: skin's disk where the skin feels contact): what another segment's observer, which
        #: lags the same way, sees of this contact through the coupling
        self.residual_force_local = np.zeros((p, 3))
        self.residual_force_n = np.zeros(p)
        #: sample time since which the residual has said contact with no skin contact, s
        #: (NaN: not now)
        self._residual_alone_since = np.full(p, np.nan)
        self._w_r = 1.0 / cfg.residual_force_std_n**2
        self._w_s = 1.0 / cfg.skin_force_std_n**2

    def set_skin(self, contact: np.ndarray | Sequence[Sequence[bool]],
                 force_n: np.ndarray | Sequence[Sequence[float]]) -> None:
        """Latest skin sample: contact flags (P, D) and force magnitudes (P, D) in N."""
        c = np.asarray(contact, dtype=bool).reshape(self.n_segments, self.n_disks)
        f = np.asarray(force_n, dtype=float).reshape(self.n_segments, self.n_disks)
        np.copyto(self._skin_contact, c)
        np.copyto(self._skin_force, np.where(np.isfinite(f), f, 0.0))

    def _restart(self, mask: torch.Tensor) -> None:
        self.gmo.reset(mask)
        self._residual_alone_since[mask.cpu().numpy()] = np.nan

    def _update(self, t: float, q: torch.Tensor, tau: torch.Tensor, qd: torch.Tensor | None,
                ok: torch.Tensor) -> float:
        res = self.gmo.step(t, q, tau, qd, self.known if self._known_set else None)
        r = res.force
        self._force.copy_(r)
        geo = self.gmo.geometry()
        if geo is not None:  # at the observer's (filtered) state, from its own model call
            jac_all = geo.disk_jacobians
        else:
            kin = dyn.kinematics(self.params, q)
            jac_all = kin.jacobian[:, self.params.disk_nodes[0]]  # (P, D, 6, n)
        fit = self.solver.localize(r, jac_all)
        # This cycle's outputs are built in locals and published together at the end: a
        # reader on another thread (a test, a debugger) sees last cycle's or this one's,
        # never the zeros in between.
        residual_force_n = np.linalg.norm(fit.wrench[:, :3], axis=-1)
        skin_any = self._skin_contact.any(-1)
        disk_used = np.zeros_like(self.disk)
        force_local = fit.wrench[:, :3].copy()
        residual_force_local = fit.wrench[:, :3].copy()
        resid_contact = residual_force_n > self.config.residual_contact_n
        if skin_any.any():
            loaded = np.where(self._skin_contact, self._skin_force, -np.inf)
            disk = loaded.argmax(-1) + 1
            known = self.solver.solve_at_disk(r, jac_all, disk)
            lam = known.wrench[:, :3]
            mag_r = np.linalg.norm(lam, axis=-1)
            f_s = self._skin_force[np.arange(self.n_segments), disk - 1]
            fused = (mag_r * self._w_r + f_s * self._w_s) / (self._w_r + self._w_s)
            unit = np.where(mag_r[:, None] > 1e-9, lam / np.maximum(mag_r, 1e-300)[:, None], 0.0)
            rows = np.nonzero(skin_any)[0]
            for i in rows:
                disk_used[i] = disk[i]
                force_local[i] = unit[i] * fused[i]
                residual_force_local[i] = lam[i]
                resid_contact[i] = mag_r[i] > self.config.residual_contact_n
                residual_force_n[i] = mag_r[i]
            wrench = torch.zeros(self.n_segments, 6, dtype=self.dtype, device=self.device)
            wrench[:, :3] = torch.as_tensor(force_local, dtype=self.dtype)
            j = jac_all[torch.arange(self.n_segments), torch.as_tensor(disk - 1)]
            kappa = (j * wrench.unsqueeze(-1)).sum(-2)
            sel = torch.as_tensor(skin_any, device=self.device).unsqueeze(-1)
            self._force.copy_(torch.where(sel, kappa, r))
        diagnostic = np.full_like(self.diagnostic, AGREE)
        diagnostic[skin_any & ~resid_contact] = SKIN_WITHOUT_RESIDUAL
        alone = resid_contact & ~skin_any
        since = self._residual_alone_since
        since[~alone] = np.nan
        since[alone & np.isnan(since)] = t
        held = alone & (t - since >= self.config.residual_without_skin_hold_s - 1e-9)
        diagnostic[held] = RESIDUAL_WITHOUT_SKIN
        np.copyto(self.residual_force_n, residual_force_n)
        np.copyto(self.force_local, force_local)
        np.copyto(self.residual_force_local, residual_force_local)
        np.copyto(self.disk, disk_used)
        np.copyto(self.diagnostic, diagnostic)
        self._valid.copy_(res.valid)
        return res.t_estimate
