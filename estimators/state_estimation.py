"""Model-based state estimation for the observers: an extended Kalman filter (docs/model.md §§3, 8).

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

Two implementations of one update, chosen at build (``backend``): on the CPU the filter runs
the same sequence of operations in numpy on views of its torch buffers (the matrices are tiny,
18 × 18 for the reference segments, where a torch call's dispatch costs several times a numpy
call's; LAPACK ``gesv`` per segment for the gain, as ``torch.linalg.solve`` does),
with the constant blocks of ``F`` and ``Hᵀ`` built once; elsewhere (or with
``backend="torch"``) the batched torch path. Both give the same estimates to rounding. No
``torch.compile`` is involved: ``config.compile`` concerns the model terms of ``step`` only.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from scipy.linalg import get_lapack_funcs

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
                 n_strings: int | None = None, batch: int | None = None,
                 backend: Literal["numpy", "torch"] | None = None) -> None:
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
        # persistent views handed out by update()
        self._views = (self._x[:, :n], self._x[:, n:2 * n], self._x[:, 2 * n:])
        if backend is None:
            backend = "numpy" if self.device.type == "cpu" else "torch"
        if backend == "numpy" and (self.device.type != "cpu"
                                   or self.dtype not in (torch.float32, torch.float64)):
            raise EstimatorConfigError(
                f"the numpy backend needs float32/float64 CPU tensors, got {self.dtype} on "
                f"{self.device}; use backend='torch'")
        if backend not in ("numpy", "torch"):
            raise EstimatorConfigError(f"backend must be 'numpy' or 'torch', got {backend!r}")
        self.backend = backend
        self._kernel = _NumpyUpdate(self) if backend == "numpy" else None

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
        if self._kernel is not None:
            self._kernel.observe_terms(mass, beta)
            return
        self._mass_inv.copy_(torch.linalg.inv(mass))
        self._beta.copy_(beta)
        self._has_terms.copy_(self._started)

    def update(self, z: torch.Tensor, tau: torch.Tensor) -> StateEstimate:
        """Predict with the stored terms, correct with measurement ``z`` (P, m) → estimate."""
        if self._kernel is not None:
            self._kernel.update(z, tau)
        else:
            self._update_torch(z, tau)
        q, p, d = self._views
        return StateEstimate(q, self._qd, p, d, self._fault)

    def _update_torch(self, z: torch.Tensor, tau: torch.Tensor) -> None:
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


def _numpy(t: torch.Tensor) -> np.ndarray:
    """A CPU tensor's values as an ndarray (shared memory, no copy)."""
    return (t.detach() if t.requires_grad else t).numpy()


class _NumpyUpdate:
    """``KalmanStateEstimator.update`` on the CPU in numpy, on views of the filter's buffers.

    The torch path's operations (full ``H`` with its zero blocks, Joseph form, the same masks
    and fault rules), so the two agree to rounding; branches only skip a masked select when
    its mask is all true. ``F``'s constant blocks (the p and d rows) are written once here;
    its q rows, ``[I 0 0] + M⁻¹ [−dt² K, dt I, dt² I]``, take one product per update.
    """

    def __init__(self, kf: KalmanStateEstimator) -> None:
        n, dt = kf.n_coords, kf.dt
        self.n, self.dt = n, dt
        self.np_dtype = np.dtype(np.float64 if kf.dtype == torch.float64 else np.float32)
        # views of the persistent torch buffers (restart() etc. keep working on them)
        self.x, self.cov, self.qd = _numpy(kf._x), _numpy(kf._cov), _numpy(kf._qd)
        self.mass_inv, self.beta = _numpy(kf._mass_inv), _numpy(kf._beta)
        self.has_terms, self.started = _numpy(kf._has_terms), _numpy(kf._started)
        self.cycles, self.fault = _numpy(kf._cycles), _numpy(kf._fault)
        # constants of the build
        self.h = _numpy(kf._h_full).copy()
        self.h_t = np.ascontiguousarray(self.h.transpose(0, 2, 1))
        self.r = _numpy(kf._r).copy()
        self.pinv = _numpy(kf._pinv).copy()
        self.stiff = np.ascontiguousarray(_numpy(kf._stiff))
        self.eye = _numpy(kf._eye).copy()
        self.eye_n = self.eye[:n, :n].copy()
        self.process = _numpy(kf._process).copy()
        self.cov0 = _numpy(kf._cov0).copy()
        p, nx = self.x.shape
        f = np.zeros((p, nx, nx), dtype=self.np_dtype)
        f[:, n:2 * n, :n] = _numpy(-dt * kf._stiff)
        f[:, n:2 * n, n:2 * n] = self.eye_n
        f[:, n:2 * n, 2 * n:] = _numpy(dt * kf._eye[:n, :n])
        f[:, 2 * n:, 2 * n:] = self.eye_n
        self.f = f
        # the q rows of F are [I 0 0] + M⁻¹ [−dt² K, dt I, dt² I]: one product per update
        self.f_q_rows = np.concatenate(
            [-(dt * dt) * self.stiff, dt * self.eye_n[None].repeat(p, 0),
             (dt * dt) * self.eye_n[None].repeat(p, 0)], axis=-1)
        self.f_q_const = np.zeros((p, n, nx), dtype=self.np_dtype)
        self.f_q_const[:, :, :n] = self.eye_n
        self.x_pred = np.empty((p, nx), dtype=self.np_dtype)
        self.gain = np.empty((p, nx, self.h.shape[1]), dtype=self.np_dtype)
        (self.gesv,) = get_lapack_funcs(("gesv",), (self.h,))
        self.kf = kf

    def observe_terms(self, mass: torch.Tensor, beta: torch.Tensor) -> None:
        try:
            self.mass_inv[...] = np.linalg.inv(_numpy(mass))
        except np.linalg.LinAlgError:  # singular: raise as the torch path does
            self.mass_inv[...] = _numpy(torch.linalg.inv(mass))
        self.beta[...] = _numpy(beta)
        self.has_terms[...] = self.started

    def update(self, z_t: torch.Tensor, tau_t: torch.Tensor) -> None:
        n, dt = self.n, self.dt
        z = np.asarray(_numpy(z_t), dtype=self.np_dtype)
        tau = _numpy(tau_t)
        all_ok = _finite(z) and _finite(tau)
        ok = None if all_ok else np.isfinite(z).all(-1) & np.isfinite(tau).all(-1)
        if ok is not None:
            z = np.where(ok[:, None], z, 0.0)
        x, cov, minv = self.x, self.cov, self.mass_inv
        # prediction: symplectic Euler on [q; p; d]
        x_pred = self.x_pred
        p_new = x_pred[:, n:2 * n]
        np.multiply(dt, self.beta + x[:, 2 * n:], out=p_new)
        p_new += x[:, n:2 * n]
        np.add(x[:, :n], dt * (minv @ p_new[:, :, None])[:, :, 0], out=x_pred[:, :n])
        x_pred[:, 2 * n:] = x[:, 2 * n:]
        f = self.f
        np.add(self.f_q_const, minv @ self.f_q_rows, out=f[:, :n])
        cov_pred = f @ cov @ f.transpose(0, 2, 1) + self.process
        if not (_all(self.started) and _all(self.has_terms)):
            # initialization rows: q from the sensing solve, p = d = 0
            fresh = ~self.started | ~self.has_terms
            q0 = (self.pinv @ z[:, :, None])[:, :, 0]
            x_pred[fresh] = 0.0
            x_pred[fresh, :n] = q0[fresh]
            cov_pred[fresh] = self.cov0
        # correction
        h = self.h
        innov = z - (h @ x_pred[:, :, None])[:, :, 0]
        hc = h @ cov_pred
        s = hc @ self.h_t + self.r
        gain = self.gain
        for i in range(s.shape[0]):  # P Hᵀ S⁻¹ (S symmetric), LAPACK gesv as torch.linalg.solve
            _, _, sol, info = self.gesv(s[i], hc[i])
            if info != 0:  # singular S: the torch solve raises (or returns) as it would
                sol = torch.linalg.solve(torch.from_numpy(s[i]), torch.from_numpy(hc[i])).numpy()
            gain[i] = sol.T
        x_upd = x_pred + (gain @ innov[:, :, None])[:, :, 0]
        ikh = self.eye - gain @ h
        cov_upd = ikh @ cov_pred @ ikh.transpose(0, 2, 1) \
            + gain @ self.r @ gain.transpose(0, 2, 1)
        if all_ok and _finite(x_upd):
            x[...] = x_upd
            cov[...] = cov_upd
            self.started[...] = True
            self.fault[...] = False
            self.cycles += 1
        else:
            good = np.isfinite(x_upd).all(-1)
            if ok is not None:
                good &= ok
            x[...] = np.where(good[:, None], x_upd, x)
            cov[...] = np.where(good[:, None, None], cov_upd, cov)
            self.started[...] = good
            np.logical_not(good, out=self.fault)
            self.cycles += good
            self.cycles *= good
        # velocity from the latest mass matrix (the previous cycle's; M varies slowly)
        if not _all(self.has_terms):
            minv = np.where(self.has_terms[:, None, None], minv, 0.0)
        np.matmul(minv, x[:, n:2 * n, None], out=self.qd[:, :, None])


def _finite(a: np.ndarray) -> bool:
    """Whether every entry is finite (a sum is finite only then; cheaper than isfinite)."""
    return math.isfinite(np.add.reduce(a, None))


def _all(mask: np.ndarray) -> bool:
    """``mask.all()`` for a tiny bool array, at a quarter of the cost."""
    return np.count_nonzero(mask) == mask.size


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
