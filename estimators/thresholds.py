"""Dynamic detection thresholds from state uncertainty, and the detection logic (MODEL.md §11).

The observers' steady-state residual is the model's inverse-dynamics deviation at the state
``x = [q; q̇; q̈]`` (1/m, 1/(m·s), 1/(m·s²)):

    r(x) = M q̈ + C q̇ + G + K q + D q̇ + Q_f − J_θᵀ τ        (N·m²)

A constant unmodelled state error ``Δx`` moves it by ``Δr ≈ (∂r/∂x) Δx``. The sensitivity
``∂r/∂x`` (P, n, 3n) comes from forward-mode autograd, all 3n directions in one batched call;
with ``|Δx| = fraction·|x| + floor`` per block, the per-coordinate threshold is

    r_th,i = Σ_j |∂r_i/∂x_j| |Δx_j| + r_noise,i.

Contact is declared when some ``|r_i| > r_th,i`` for ``consecutive`` cycles and released after
``release`` cycles with none over (a GMO ``reset`` window dips to zero every ``n_w`` cycles:
make ``release`` longer than its re-convergence to the threshold). The margin is
``max_i |r_i|/r_th,i − 1`` (> 0: over threshold).

:func:`model_error_threshold` is the loop's threshold under *parameter* uncertainty: the
residual of a contact-free robot whose stiffness, masses and friction are off by the given
fractions is about ``ΔK q + ΔG + ΔQ_f``, bounded per coordinate by
``f_K |Kq| + f_G |G| + f_F |Q_f|``, which is added to the noise floor.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import torch
from torch.func import jvp

from crguard.segments import SegmentParams
from crguard.segments import dynamics as dyn
from crguard.segments.friction import tendon_friction

from .base import EstimatorConfigError
from .config import ModelUncertainty, ThresholdConfig


def steady_residual(params: SegmentParams, q: torch.Tensor, qd: torch.Tensor,
                    qdd: torch.Tensor, tau: torch.Tensor, include_friction: bool = True
                    ) -> torch.Tensor:
    """``M q̈ + C q̇ + G + K q + D q̇ + Q_f − J_θᵀτ`` (B, n), N·m²."""
    kin = dyn.kinematics(params, q)
    m = dyn.mass_from_kinematics(params, kin)
    out = (m @ qdd.unsqueeze(-1)).squeeze(-1) + dyn.coriolis_qdot(params, q, qd)
    out = out + dyn.gravity_from_kinematics(params, kin) + dyn.stiffness_force(params, q)
    out = out + params.damping.unsqueeze(-1) * qd
    if include_friction:
        out = out + tendon_friction(params, kin, qd, tau).generalized
    act = (params.capstan_jac.transpose(-1, -2) @ tau.unsqueeze(-1)).squeeze(-1)
    return out - act


def residual_sensitivity(params: SegmentParams, q: torch.Tensor, qd: torch.Tensor,
                         qdd: torch.Tensor, tau: torch.Tensor, include_friction: bool = True
                         ) -> torch.Tensor:
    """``∂r/∂x`` (B, n, 3n) by forward-mode autograd, the 3n tangents batched in one call.

    ``params`` has P = 1 or P = B rows; B states are evaluated together.
    """
    b, n = q.shape
    nx = 3 * n
    x = torch.cat([q, qd, qdd], -1)  # (B, 3n)
    xr = x.unsqueeze(0).expand(nx, b, nx).reshape(nx * b, nx).clone()
    tangents = torch.eye(nx, dtype=q.dtype, device=q.device).unsqueeze(1).expand(nx, b, nx)
    tangents = tangents.reshape(nx * b, nx).clone()
    tau_r = tau.unsqueeze(0).expand(nx, b, -1).reshape(nx * b, -1)
    p_r = params if params.stiffness.shape[0] == 1 else params.select(
        torch.arange(b, device=q.device).repeat(nx))

    def f(xx: torch.Tensor) -> torch.Tensor:
        return steady_residual(p_r, xx[:, :n], xx[:, n:2 * n], xx[:, 2 * n:], tau_r,
                               include_friction)

    cols = jvp(f, (xr,), (tangents,))[1]  # (3n·B, n): column j of every sample
    return cols.view(nx, b, n).permute(1, 2, 0)


@dataclass
class Detection:
    """Per-segment detection state after one cycle."""

    detected: torch.Tensor  # (P,) bool
    over: torch.Tensor  # (P, n) bool: |r_i| > r_th,i this cycle
    margin: torch.Tensor  # (P,) max_i |r_i|/r_th,i − 1
    count: torch.Tensor  # (P,) consecutive cycles over (or under, while detected)


class ThresholdDetector:
    """Per-coordinate dynamic thresholds and k-consecutive-cycle detection for P segments."""

    def __init__(self, params: SegmentParams,
                 config: ThresholdConfig | Mapping[str, Any] | None = None,
                 include_friction: bool = True) -> None:
        if config is None:
            config = ThresholdConfig()
        elif not isinstance(config, ThresholdConfig):
            try:
                config = ThresholdConfig.model_validate(dict(config))
            except Exception as exc:
                raise EstimatorConfigError(f"threshold config: {exc}") from exc
        self.config = config
        self.params = params
        self.include_friction = include_friction
        p, n = int(params.stiffness.shape[0]), params.n_coords
        self.n_segments, self.n_coords = p, n
        dtype, device = params.stiffness.dtype, params.stiffness.device
        noise = config.residual_noise
        noise_t = (noise,) * n if not isinstance(noise, tuple) else noise
        if len(noise_t) != n:
            raise EstimatorConfigError(f"residual_noise has {len(noise_t)} values for {n}")
        self.noise = torch.tensor(noise_t, dtype=dtype, device=device)
        self._frac = torch.tensor(config.state_error_fraction, dtype=dtype,
                                  device=device).repeat_interleave(n)
        self._floor = torch.tensor(config.state_error_floor, dtype=dtype,
                                   device=device).repeat_interleave(n)
        self._detected = torch.zeros(p, dtype=torch.bool, device=device)
        self._over_count = torch.zeros(p, dtype=torch.long, device=device)
        self._under_count = torch.zeros(p, dtype=torch.long, device=device)

    def reset(self) -> None:
        self._detected.zero_()
        self._over_count.zero_()
        self._under_count.zero_()

    def state_error(self, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor
                    ) -> torch.Tensor:
        """Characterized ``|Δx|`` (B, 3n) = fraction·|x| + floor."""
        x = torch.cat([q, qd, qdd], -1)
        return self._frac * x.abs() + self._floor

    def thresholds(self, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor,
                   tau: torch.Tensor) -> torch.Tensor:
        """``r_th`` (B, n), N·m², at states (B, n) and torques (B, 2)."""
        with torch.no_grad():
            sens = residual_sensitivity(self.params, q, qd, qdd, tau, self.include_friction)
        dx = self.state_error(q, qd, qdd)
        return (sens.abs() @ dx.unsqueeze(-1)).squeeze(-1) + self.noise

    def update(self, residual: torch.Tensor, threshold: torch.Tensor,
               valid: torch.Tensor | None = None) -> Detection:
        """One cycle of the k-consecutive logic for residuals (P, n) against thresholds."""
        ratio = residual.abs() / threshold
        over = ratio > 1.0
        if valid is not None:
            over &= valid.unsqueeze(-1)
        any_over = over.any(-1)
        self._over_count = torch.where(any_over, self._over_count + 1,
                                       torch.zeros_like(self._over_count))
        self._under_count = torch.where(any_over, torch.zeros_like(self._under_count),
                                        self._under_count + 1)
        self._detected = torch.where(
            self._detected, self._under_count < self.config.release,
            self._over_count >= self.config.consecutive)
        count = torch.where(self._detected, self._under_count, self._over_count)
        return Detection(self._detected.clone(), over, ratio.max(-1).values - 1.0, count)


def model_error_threshold(noise: npt.NDArray[np.float64], uncertainty: ModelUncertainty,
                          stiffness: npt.NDArray[np.float64], gravity: npt.NDArray[np.float64],
                          friction: npt.NDArray[np.float64],
                          out: npt.NDArray[np.float64] | None = None,
                          scratch: npt.NDArray[np.float64] | None = None
                          ) -> npt.NDArray[np.float64]:
    """``r_th = noise + f_K|Kq| + f_G|G| + f_F|Q_f|`` (…, n), N·m², from the model's terms at
    this cycle's state (…, n) and the noise floor (n,) or (…, n); into ``out`` if given, with
    ``scratch`` (same shape) as the one temporary (a per-cycle caller allocates nothing)."""
    shape = np.broadcast_shapes(stiffness.shape, np.shape(noise))
    out = np.empty(shape) if out is None else out
    tmp = np.empty(shape) if scratch is None else scratch
    np.abs(stiffness, out=out)
    out *= uncertainty.stiffness
    for term, fraction in ((gravity, uncertainty.gravity), (friction, uncertainty.friction)):
        np.abs(term, out=tmp)
        tmp *= fraction
        out += tmp
    out += noise
    return out
