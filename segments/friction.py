"""Tendon friction at the disk bushings in closed form (docs/model.md §6, paper §5.3).

Per leg and disk, smooth Coulomb friction gives ``T_out = T_in − c·N`` with
``N = |T_in t_in − T_out t_out|`` and ``c = μ tanh(v/v_ε)``; its physical root is

    T_out / T_in = ρ = [(1 − c² cosφ) − c √((1 − cosφ)(2 − c²(1 + cosφ)))] / (1 − c²),

so the tension along a leg is a cumulative product of per-disk ratios. The wire path of side A
of capstan ``j`` runs from the capstan through the base and every spacer disk to the end-disk
pulley (no friction there) and back down ``legs_per_side − 1`` times; side B likewise at
``α + π``. Tension lost along side A resists pulling, tension gained along side B resists paying
out: ``τ_f,j = r_c [T_A0 (1 − Π_A ρ) − T_B0 (1 − Π_B ρ)]`` and ``Q_f = J_θᵀ τ_f``.
Forces in N, torques N·m, speeds m/s.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from .kinematics import Kinematics
from .params import SegmentParams
from .tensorops import mv, tmv

#: keeps ``sqrt`` differentiable at the straight pose (where the argument is exactly 0)
SQRT_EPS = 1e-24


class FrictionResult(NamedTuple):
    generalized: torch.Tensor  # Q_f (B, n)
    capstan_torque: torch.Tensor  # τ_f (B, 2), N·m
    side_tension: torch.Tensor  # (B, 2, 2) tension at the capstan, [capstan, side A/B], N
    slack: torch.Tensor  # (B,) bool: a side's tension at the capstan reached zero

    @staticmethod
    def zeros_like(q: torch.Tensor, tau: torch.Tensor) -> FrictionResult:
        b = q.shape[0]
        return FrictionResult(torch.zeros_like(q), torch.zeros_like(tau),
                              torch.zeros(b, 2, 2, dtype=q.dtype, device=q.device),
                              torch.zeros(b, dtype=torch.bool, device=q.device))


def tension_ratio(c: torch.Tensor, cos_phi: torch.Tensor, one_minus_cos: torch.Tensor
                  ) -> torch.Tensor:
    """``T_out/T_in`` for friction factor ``c`` (|c| < 1) and turning angle ``φ``."""
    c2 = c * c
    root = torch.sqrt(one_minus_cos * (2.0 - c2 * (1.0 + cos_phi)) + SQRT_EPS)
    return ((1.0 - c2 * cos_phi) - c * root) / (1.0 - c2)


def leg_turn_cosines(p: SegmentParams, kin: Kinematics) -> tuple[torch.Tensor, torch.Tensor]:
    """cos φ and 1 − cos φ at the base and each spacer disk, per side: (B, 4, D) each.

    Sides are ordered [capstan 1 A, capstan 1 B, capstan 2 A, capstan 2 B].
    """
    b = kin.rotation.shape[0]
    idx = torch.cat([torch.zeros_like(p.disk_nodes[:, :1]), p.disk_nodes], dim=1)  # base + disks
    idx = idx.expand(b, -1)
    d1 = idx.shape[1]
    rot = torch.gather(kin.rotation, 1, idx.view(b, d1, 1, 1).expand(b, d1, 3, 3))
    pos = torch.gather(kin.position, 1, idx.view(b, d1, 1).expand(b, d1, 3))
    ang = torch.stack([p.loop_angles[:, 0], p.loop_angles[:, 0] + torch.pi,
                       p.loop_angles[:, 1], p.loop_angles[:, 1] + torch.pi], dim=-1)  # (P, 4)
    r = p.pitch_radius.unsqueeze(-1)
    offs = torch.stack([r * torch.cos(ang), r * torch.sin(ang), torch.zeros_like(ang)], -1)
    holes = pos.unsqueeze(1) + mv(rot.unsqueeze(1), offs.view(-1, 4, 1, 3))
    seg = holes[:, :, 1:] - holes[:, :, :-1]  # (B, 4, D, 3)
    t = seg / seg.norm(dim=-1, keepdim=True)
    e3 = torch.zeros_like(t[:, :, :1])
    e3[..., 2] = 1.0
    before = torch.cat([e3, t[:, :, :-1]], dim=2)  # direction entering base and each spacer
    diff = t - before
    one_minus_cos = 0.5 * (diff * diff).sum(-1)
    return 1.0 - one_minus_cos, one_minus_cos


def tendon_friction(p: SegmentParams, kin: Kinematics, qd: torch.Tensor, tau: torch.Tensor
                    ) -> FrictionResult:
    """Capstan friction torques and generalized friction for rates ``qd`` and torques ``tau``."""
    cos_phi, omc = leg_turn_cosines(p, kin)
    # Wire path: up through [base, spacers], back down through them reversed, repeated per leg.
    legs = []
    for leg in range(p.legs_per_side):
        legs.append((cos_phi, omc) if leg % 2 == 0 else (cos_phi.flip(-1), omc.flip(-1)))
    cos_path = torch.cat([c for c, _ in legs], -1)
    omc_path = torch.cat([o for _, o in legs], -1)

    theta_dot = mv(p.capstan_jac, qd)  # (B, 2)
    r_c = p.capstan_radius.unsqueeze(-1)
    sigma = torch.tanh(r_c * theta_dot / p.friction_v_eps.unsqueeze(-1))
    c_cap = p.friction_mu * sigma  # (B, 2): side A slides toward its capstan when θ̇ > 0
    c_side = torch.stack([c_cap[:, 0], -c_cap[:, 0], c_cap[:, 1], -c_cap[:, 1]], -1)  # (B, 4)
    ratio = tension_ratio(c_side.unsqueeze(-1), cos_path, omc_path)
    through = ratio.prod(-1)  # (B, 4)

    half = tau / (2.0 * r_c)
    pre = p.pretension.unsqueeze(-1)
    t0 = torch.stack([pre[:, 0] + half[:, 0], pre[:, 0] - half[:, 0],
                      pre[:, 0] + half[:, 1], pre[:, 0] - half[:, 1]], -1)  # (B, 4)
    slack = (t0 <= 0.0).any(-1)
    loss = t0.clamp(min=0.0) * (1.0 - through)
    tau_f = r_c * torch.stack([loss[:, 0] - loss[:, 1], loss[:, 2] - loss[:, 3]], -1)
    q_f = tmv(p.capstan_jac, tau_f)
    return FrictionResult(q_f, tau_f, t0.view(-1, 2, 2), slack)
