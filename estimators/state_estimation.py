"""Model-based state estimation for the observers: an extended Kalman filter (MODEL.md §§3, 8).

State per segment ``x = [q; p; d]`` (3n): modal coefficients q (1/m), generalized momentum
``p = M q̇`` (N·m²·s) and an unknown generalized force d (N·m², contact plus model error) as a
random walk. Process model, symplectic Euler with the model terms of the previous cycle:

    p⁺ = p + dt (β(q, q̇, τ) + d),   q⁺ = q + dt M⁻¹ p⁺,   d⁺ = d

with the covariance propagated through the approximate Jacobian ``∂β/∂q ≈ −K`` (stiffness
dominates; gravity, Coriolis and friction slopes are left to the process noise). Measurements
are the sensors themselves, ``z = A q``: string-encoder length changes (m) and capstan angles
``θ = J_θ q`` (rad) from the motor encoders, with noise given at the sensors (string std in m,
motor quantization in counts) — the fine capstan angles then carry the actuated directions,
where the actuator inertia makes ``M`` large. Without a sensing matrix the filter measures
``q`` directly with ``noise.modal_std_per_m``.

One ``cycle_terms`` call per cycle; inside the momentum observer (``velocity.source = kalman``)
the filter reuses the observer's own call, so GMO + filter still cost one model call.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import torch

from crguard.segments import SegmentParams

from .base import EstimatorConfigError
from .config import StateEstimatorConfig
from .model_terms import TermsEvaluator
from .velocity import VelocitySource


@dataclass
class StateEstimate:
    """Filtered state for P segments (views into the filter's buffers)."""

    q: torch.Tensor  # (P, n) 1/m
    qd: torch.Tensor  # (P, n) 1/(m·s)
    momentum: torch.Tensor  # (P, n) N·m²·s
    force: torch.Tensor  # (P, n) N·m², the filter's own estimate of the unknown force
    fault: torch.Tensor  # (P,) bool


def measurement_covariance(cfg: StateEstimatorConfig, sensing: torch.Tensor | None,
                           n_strings: int, n_coords: int, dtype: torch.dtype,
                           device: torch.device) -> torch.Tensor:
    """``R`` (P or 1, m, m) from the sensor noise (and any modal noise mapped through A)."""
    nz = cfg.noise
    if sensing is None:
        if nz.modal_std_per_m <= 0.0:
            raise EstimatorConfigError(
                "state estimator without a sensing matrix measures q directly: set "
                "noise.modal_std_per_m > 0, or pass the segment's sensing matrix "
                "(Segment.sensor.matrix) to use the string and motor encoders")
        return (nz.modal_std_per_m**2) * torch.eye(n_coords, dtype=dtype, device=device)[None]
    m = sensing.shape[-2]
    rad_per_count = 2.0 * math.pi / (nz.counts_per_motor_rev * nz.motor_to_capstan_ratio)
    theta_std = nz.motor_counts * rad_per_count / math.sqrt(12.0)
    diag = torch.full((m,), theta_std**2, dtype=dtype, device=device)
    diag[:n_strings] = nz.string_std_m**2
    r = torch.diag_embed(diag).expand(sensing.shape[0], m, m).clone()
    if nz.modal_std_per_m > 0.0:
        r = r + (nz.modal_std_per_m**2) * sensing @ sensing.transpose(-1, -2)
    return r


class KalmanStateEstimator:
    """Extended Kalman filter over P segments; see the module docstring."""

    def __init__(self, params: SegmentParams,
                 config: StateEstimatorConfig | Mapping[str, Any] | None = None,
                 sensing_matrix: torch.Tensor | Any | None = None,
                 n_strings: int | None = None, batch: int | None = None) -> None:
        if config is None:
            config = StateEstimatorConfig()
        elif not isinstance(config, StateEstimatorConfig):
            try:
                config = StateEstimatorConfig.model_validate(dict(config))
            except Exception as exc:
                raise EstimatorConfigError(f"state estimator config: {exc}") from exc
        self.config = config
        self.params = params
        self.dt = config.dt_s
        self.dtype, self.device = params.stiffness.dtype, params.stiffness.device
        p, n = int(params.stiffness.shape[0]) if batch is None else int(batch), params.n_coords
        self.n_segments, self.n_coords = p, n
        if sensing_matrix is not None:
            a = torch.as_tensor(sensing_matrix, dtype=self.dtype, device=self.device)
            a = a.unsqueeze(0) if a.dim() == 2 else a
            if a.shape[-1] != n or a.shape[0] not in (1, p):
                raise EstimatorConfigError(
                    f"sensing matrix shape {tuple(a.shape)} does not fit {p} segments × {n} "
                    "coordinates")
            if int(torch.linalg.matrix_rank(a).min()) < n:
                raise EstimatorConfigError("sensing matrix is rank deficient: q unobservable")
            self._h = a.expand(p, -1, -1).contiguous()
            ns = a.shape[-2] - 2 if n_strings is None else n_strings
        else:
            self._h = torch.eye(n, dtype=self.dtype, device=self.device).expand(p, n, n).clone()
            ns = 0
        self._r = measurement_covariance(config, sensing_matrix if sensing_matrix is None
                                         else self._h, ns, n, self.dtype, self.device)
        self._r = self._r.expand(p, -1, -1).contiguous()
        self._pinv = torch.linalg.pinv(self._h)
        nx = 3 * n
        self._x = torch.zeros(p, nx, dtype=self.dtype, device=self.device)
        self._cov = torch.zeros(p, nx, nx, dtype=self.dtype, device=self.device)
        self._eye = torch.eye(nx, dtype=self.dtype, device=self.device)
        self._f = torch.zeros(p, nx, nx, dtype=self.dtype, device=self.device)
        self._qd = torch.zeros(p, n, dtype=self.dtype, device=self.device)
        self._mass_inv = torch.zeros(p, n, n, dtype=self.dtype, device=self.device)
        self._beta = torch.zeros(p, n, dtype=self.dtype, device=self.device)
        self._has_terms = torch.zeros(p, dtype=torch.bool, device=self.device)
        self._started = torch.zeros(p, dtype=torch.bool, device=self.device)
        self._cycles = torch.zeros(p, dtype=torch.long, device=self.device)
        self._fault = torch.zeros(p, dtype=torch.bool, device=self.device)
        dt = self.dt
        qn = torch.zeros(nx, dtype=self.dtype, device=self.device)
        qn[n:2 * n] = config.force_noise**2 * dt
        qn[2 * n:] = config.force_walk**2 * dt
        self._process = torch.diag(qn)
        s_q, s_p, s_d = config.initial_std
        self._cov0 = torch.diag(torch.cat([
            torch.full((n,), s_q**2), torch.full((n,), s_p**2), torch.full((n,), s_d**2)
        ]).to(self.dtype)).to(self.device)
        self._stiff = params.stiffness.expand(p, n, n)
        self._h_full = torch.zeros(p, self._h.shape[1], nx, dtype=self.dtype, device=self.device)
        self._h_full[:, :, :n] = self._h
        self._terms: TermsEvaluator | None = None  # built on the first standalone step

    # --- public API -----------------------------------------------------------------------
    @property
    def ready(self) -> torch.Tensor:
        """(P,) bool: started, with model terms, and settled for ``settle_cycles``."""
        return self._has_terms & (self._cycles > self.config.settle_cycles) & ~self._fault

    @property
    def measurement_matrix(self) -> torch.Tensor:
        return self._h

    def restart(self, mask: torch.Tensor | None = None) -> None:
        m = torch.ones(self.n_segments, dtype=torch.bool, device=self.device) if mask is None \
            else mask.to(torch.bool)
        self._started[m] = False
        self._has_terms[m] = False
        self._cycles[m] = 0

    def observe_terms(self, mass: torch.Tensor, beta: torch.Tensor) -> None:
        """Model terms at this cycle's estimate, for the next prediction."""
        self._mass_inv.copy_(torch.linalg.inv(mass))
        self._beta.copy_(beta)
        self._has_terms.copy_(self._started)

    def update(self, z: torch.Tensor, tau: torch.Tensor) -> StateEstimate:
        """Predict with the stored terms, correct with measurement ``z`` (P, m) → estimate."""
        n = self.n_coords
        x, cov = self._x, self._cov
        ok = torch.isfinite(z).all(-1) & torch.isfinite(tau).all(-1)
        z = torch.where(ok.unsqueeze(-1), z, torch.zeros_like(z))
        fresh = ~self._started | ~self._has_terms
        # prediction (rows with terms): symplectic Euler on [q; p; d]
        dt = self.dt
        q, p, d = x[:, :n], x[:, n:2 * n], x[:, 2 * n:]
        p_new = p + dt * (self._beta + d)
        q_new = q + dt * (self._mass_inv @ p_new.unsqueeze(-1)).squeeze(-1)
        mk = self._mass_inv @ self._stiff
        f = self._f
        f.zero_()
        eye_n = self._eye[:n, :n]
        f[:, :n, :n] = eye_n - dt * dt * mk
        f[:, :n, n:2 * n] = dt * self._mass_inv
        f[:, :n, 2 * n:] = dt * dt * self._mass_inv
        f[:, n:2 * n, :n] = -dt * self._stiff
        f[:, n:2 * n, n:2 * n] = eye_n
        f[:, n:2 * n, 2 * n:] = dt * eye_n
        f[:, 2 * n:, 2 * n:] = eye_n
        x_pred = torch.cat([q_new, p_new, d], dim=-1)
        cov_pred = f @ cov @ f.transpose(-1, -2) + self._process
        # initialization rows: q from the sensing solve, p = d = 0
        q0 = (self._pinv @ z.unsqueeze(-1)).squeeze(-1)
        x_init = torch.cat([q0, torch.zeros_like(q0), torch.zeros_like(q0)], -1)
        x_pred = torch.where(fresh.unsqueeze(-1), x_init, x_pred)
        cov_pred = torch.where(fresh.view(-1, 1, 1), self._cov0.expand_as(cov_pred), cov_pred)
        # correction
        h = self._h_full
        innov = z - (h @ x_pred.unsqueeze(-1)).squeeze(-1)
        s = h @ cov_pred @ h.transpose(-1, -2) + self._r
        gain = torch.linalg.solve(s, h @ cov_pred).transpose(-1, -2)  # P Hᵀ S⁻¹ (S symmetric)
        x_upd = x_pred + (gain @ innov.unsqueeze(-1)).squeeze(-1)
        ikh = self._eye - gain @ h
        cov_upd = ikh @ cov_pred @ ikh.transpose(-1, -2) + gain @ self._r @ gain.transpose(-1, -2)
        good = ok & torch.isfinite(x_upd).all(-1)
        x.copy_(torch.where(good.unsqueeze(-1), x_upd, x))
        cov.copy_(torch.where(good.view(-1, 1, 1), cov_upd, cov))
        self._started |= good
        self._started &= good
        self._fault.copy_(~good)
        self._cycles.add_(good.long())
        self._cycles.masked_fill_(~good, 0)
        # velocity from the latest mass matrix (the previous cycle's; M varies slowly)
        minv = torch.where(self._has_terms.view(-1, 1, 1), self._mass_inv, torch.zeros_like(
            self._mass_inv))
        self._qd.copy_((minv @ x[:, n:2 * n].unsqueeze(-1)).squeeze(-1))
        return StateEstimate(x[:, :n], self._qd, x[:, n:2 * n], x[:, 2 * n:], self._fault)

    def step(self, z: torch.Tensor, tau: torch.Tensor) -> StateEstimate:
        """Standalone cycle: update with ``z``, then evaluate the model at the estimate."""
        est = self.update(z, tau)
        q = torch.where(self._fault.unsqueeze(-1), torch.zeros_like(est.q), est.q)
        qd = torch.where(self._fault.unsqueeze(-1), torch.zeros_like(est.qd), est.qd)
        tau = torch.where(self._fault.unsqueeze(-1), torch.zeros_like(tau), tau)
        if self._terms is None:
            self._terms = TermsEvaluator(self.params, self.n_segments,
                                         self.config.include_friction,
                                         self.config.include_damping, self.config.compile)
        with torch.no_grad():
            terms = self._terms(q, qd, tau)
        self.observe_terms(terms.mass, terms.beta)
        if not bool(self._has_terms.all()):  # first cycle: velocity needs M at the estimate
            self._qd.copy_((self._mass_inv @ est.momentum.unsqueeze(-1)).squeeze(-1))
        return est

    def readings(self, q: torch.Tensor) -> torch.Tensor:
        """Ideal measurement for modal coefficients ``q`` (P, n)."""
        return (self._h @ q.unsqueeze(-1)).squeeze(-1)

    def as_velocity_source(self) -> VelocitySource:
        return KalmanVelocity(self)


class KalmanVelocity(VelocitySource):
    """Adapter: the filter as the momentum observer's velocity source (fed with sensed q)."""

    def __init__(self, kf: KalmanStateEstimator) -> None:
        self.kf = kf

    def restart(self, mask: torch.Tensor) -> None:
        self.kf.restart(mask)

    def estimate(self, q: torch.Tensor, tau: torch.Tensor, qd_given: torch.Tensor | None
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        est = self.kf.update(self.kf.readings(q), tau)
        return est.q, est.qd, self.kf.ready

    def observe_terms(self, mass: torch.Tensor, beta: torch.Tensor) -> None:
        self.kf.observe_terms(mass, beta)
