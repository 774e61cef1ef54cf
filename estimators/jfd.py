"""Joint force/torque deviation (MODEL.md §9, paper §9); forces in N·m².

    κ̂ = M q̈ + C q̇ + G + K q + D q̇ + Q_f − J_θᵀ τ

with ``q̇, q̈`` from finite differences of the sensed ``q``. ``central`` (default) evaluates at
sample ``k−1`` with ``q̇ = (q_k − q_{k−2})/2dt``, ``q̈ = (q_k − 2q_{k−1} + q_{k−2})/dt²`` and
``τ_{k−1}`` (one sample of delay, O(dt²)); ``backward`` evaluates at ``k`` with backward
differences (O(dt)). ``C q̇ = Ṁ q̇ − Cᵀ q̇`` comes from one complex-step evaluation of ``M`` (MODEL.md
§5). The raw estimate then passes a causal Gaussian FIR (:class:`~.config.FilterConfig`);
``t_estimate`` accounts for the difference delay, not for the filter's group delay (the centre
lag, reported as :attr:`JointForceDeviation.filter_delay_s`).
"""

from __future__ import annotations

import math

import torch

from crguard.segments import dynamics as dyn

from .base import Estimator
from .config import JfdConfig


def gaussian_kernel(length: int, width: float, centre: float, dtype: torch.dtype,
                    device: torch.device) -> torch.Tensor:
    """Weights (length,) over lags 0 (newest) … length−1, normalized to sum 1."""
    lags = torch.arange(length, dtype=dtype, device=device)
    w = torch.exp(-0.5 * ((lags - centre) / width) ** 2)
    return w / w.sum()


class JointForceDeviation(Estimator):
    """Inverse-dynamics residual with finite differences and a causal Gaussian filter."""

    name = "jfd"
    config_model = JfdConfig
    config: JfdConfig

    def _build(self) -> None:
        p, n = self.n_segments, self.n_coords
        f = self.config.filter
        self._length = f.length_samples if f.enabled else 1
        # lag-ordered kernel, stored oldest→newest to match the ring window below
        kern = (gaussian_kernel(self._length, f.width, f.centre, self.dtype, self.device)
                if f.enabled else torch.ones(1, dtype=self.dtype, device=self.device))
        self._kernel_oldest_first = kern.flip(0).contiguous()
        self._lag_cumsum = kern.cumsum(0)
        self.filter_delay_s = (f.centre if f.enabled else 0.0) * self.dt
        # doubled ring: sample k stored at pos and pos + L so the last L are contiguous
        self._ring = torch.zeros(2 * self._length, p, n, dtype=self.dtype, device=self.device)
        self._pos = 0
        self._hist = torch.zeros(3, p, n, dtype=self.dtype, device=self.device)  # q_k, k−1, k−2
        self._tau_prev = torch.zeros(p, 2, dtype=self.dtype, device=self.device)
        self._count = torch.zeros(p, dtype=torch.long, device=self.device)
        self._raw = torch.zeros(p, n, dtype=self.dtype, device=self.device)

    def _restart(self, mask: torch.Tensor) -> None:
        self._count[mask] = 0
        self._ring[:, mask] = 0.0

    def _update(self, t: float, q: torch.Tensor, tau: torch.Tensor, qd: torch.Tensor | None,
                ok: torch.Tensor) -> float:
        cfg = self.config
        h = self._hist
        h[2].copy_(h[1])
        h[1].copy_(h[0])
        h[0].copy_(q)
        dt = self.dt
        if cfg.differences == "central":
            q_at, tau_at = h[1], self._tau_prev
            qd_at = (h[0] - h[2]) / (2.0 * dt)
            t_est = t - dt
        else:
            q_at, tau_at = h[0], tau
            qd_at = (h[0] - h[1]) / dt
            t_est = t
        qdd_at = (h[0] - 2.0 * h[1] + h[2]) / (dt * dt)
        self._raw.copy_(self._inverse_dynamics(q_at, qd_at, qdd_at, tau_at))
        self._tau_prev.copy_(tau)
        self._count.add_(ok.long())
        self._count.masked_fill_(~ok, 0)
        diff_ready = self._count >= 3
        self._raw.masked_fill_(~diff_ready.unsqueeze(-1), 0.0)
        # causal FIR over the raw estimates of the ready samples
        n_ready = (self._count - 2).clamp(min=0)
        length = self._length
        self._ring[self._pos].copy_(self._raw)
        self._ring[self._pos + length].copy_(self._raw)
        window = self._ring[self._pos + 1: self._pos + length + 1]  # oldest → newest
        self._pos = (self._pos + 1) % length
        torch.tensordot(self._kernel_oldest_first, window, dims=1, out=self._force)
        # warm-up: renormalize by the weight of the lags that hold data
        have = n_ready.clamp(max=length)
        mass = torch.where(have > 0, self._lag_cumsum[(have - 1).clamp(min=0)],
                           torch.ones_like(self._lag_cumsum[:1]).expand_as(have))
        self._force.div_(mass.unsqueeze(-1))
        self._force.masked_fill_(~diff_ready.unsqueeze(-1), 0.0)
        self._valid.copy_(n_ready >= length)
        return t_est if math.isfinite(t_est) else t

    def _inverse_dynamics(self, q: torch.Tensor, qd: torch.Tensor, qdd: torch.Tensor,
                          tau: torch.Tensor) -> torch.Tensor:
        cfg = self.config
        p = self.params
        # M, Ṁ and Cᵀq̇ from one complex-step evaluation of M (MODEL.md §5)
        m, m_dot, ct_qd = dyn.mass_matrix_derivatives(p, q, qd)
        kin = dyn.kinematics(p, q)
        c_qd = (m_dot @ qd.unsqueeze(-1)).squeeze(-1) - ct_qd
        out = (m @ qdd.unsqueeze(-1)).squeeze(-1) + c_qd + dyn.gravity_from_kinematics(p, kin)
        out = out + dyn.stiffness_force(p, q)
        out = out - (p.capstan_jac.transpose(-1, -2) @ tau.unsqueeze(-1)).squeeze(-1)
        if cfg.include_damping:
            out = out + p.damping.unsqueeze(-1) * qd
        if cfg.include_friction:
            out = out + dyn.friction_terms(p, kin, qd, tau).generalized
        return out
