"""Constant tensors of a segment model, built once from its config (the build phase).

Every field carries a leading parameter dimension ``P``: 1 for one segment, or several segments
of the same shape stacked so one call evaluates them all (the real-time cycle evaluates the
proximal and distal segments together). ``P`` broadcasts against the state batch ``B``
(``P == 1`` or ``P == B``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np
import torch

from .basis import psi
from .config import SegmentConfig
from .kinematics import gauss_rule
from .sensing import capstan_jacobian


@dataclass(frozen=True)
class SegmentParams:
    nodes: torch.Tensor  # (P, K) node arc lengths, m
    arc_len: torch.Tensor  # (P, N) interval lengths, m
    psi_mid: torch.Tensor  # (P, N, m) basis at interval midpoints
    node_inertia: torch.Tensor  # (P, K, 6, 6) spatial inertia lumped at nodes, about node frames
    node_mass: torch.Tensor  # (P, K) kg
    node_mass_com: torch.Tensor  # (P, K, 3) mass × centre-of-mass offset, kg·m (node frame)
    disk_nodes: torch.Tensor  # (P, D) node index of each disk (base to tip), long
    stiffness: torch.Tensor  # (P, n, n) K, N·m (per unit curvature²·m)
    damping: torch.Tensor  # (P,) diagonal D, N·m·s
    capstan_jac: torch.Tensor  # (P, 2, n) J_θ, rad per (1/m)
    actuator_mass: torch.Tensor  # (P, n, n) M_A = J_θᵀ diag(J_A) J_θ
    gravity_base: torch.Tensor  # (P, 3) g in the segment base frame, m/s²
    pitch_radius: torch.Tensor  # (P,) r_t, m
    loop_angles: torch.Tensor  # (P, 2) side-A angle per capstan, rad
    capstan_radius: torch.Tensor  # (P,) r_c, m
    pretension: torch.Tensor  # (P,) f_pl, N
    friction_mu: torch.Tensor  # (P, 2)
    friction_v_eps: torch.Tensor  # (P,) m/s
    legs_per_side: int
    length: torch.Tensor  # (P,) m
    gauss: torch.Tensor  # (2, 3) quadrature fractions and weights within an arc (shared)

    @property
    def n_coords(self) -> int:
        return int(self.stiffness.shape[-1])

    @property
    def n_modes(self) -> int:
        return int(self.psi_mid.shape[-1])

    def map_tensors(self, fn: Callable[[torch.Tensor], torch.Tensor]) -> SegmentParams:
        """Apply ``fn`` to every tensor field (device/dtype moves, indexing)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = fn(v) if isinstance(v, torch.Tensor) else v
        return replace(self, **out)

    def to(self, dtype: torch.dtype | None = None, device: torch.device | str | None = None
           ) -> SegmentParams:
        def move(t: torch.Tensor) -> torch.Tensor:
            if t.is_floating_point():
                return t.to(device=device, dtype=dtype)
            return t.to(device=device)

        return self.map_tensors(move)

    def select(self, index: torch.Tensor) -> SegmentParams:
        """Rows of the parameter dimension, e.g. to give each sample of a batch its segment."""
        idx = index.to(self.nodes.device)
        out: dict[str, Any] = {}
        for f in fields(self):
            v = getattr(self, f.name)
            shared = f.name == "gauss" or not isinstance(v, torch.Tensor)
            out[f.name] = v if shared else v.index_select(0, idx)
        return replace(self, **out)

    def with_gravity(self, gravity_base: torch.Tensor) -> SegmentParams:
        return replace(self, gravity_base=gravity_base)


def _grid(cfg: SegmentConfig) -> np.ndarray:
    uniform = np.linspace(0.0, cfg.length_m, cfg.n_nodes + 1)
    pts = np.concatenate([uniform, [d.s_m for d in cfg.disks]])
    pts = np.unique(np.round(pts, 12))
    keep = np.concatenate([[True], np.diff(pts) > 1e-9])
    return pts[keep]


def _spatial_inertia(mass: float, com: np.ndarray, inertia_c: np.ndarray) -> np.ndarray:
    """6×6 ``[[m I, −m[c]×], [m[c]×, I_c − m[c]×²]]`` about the frame origin (linear first)."""
    cx = np.array([[0, -com[2], com[1]], [com[2], 0, -com[0]], [-com[1], com[0], 0]])
    out = np.zeros((6, 6))
    out[:3, :3] = mass * np.eye(3)
    out[:3, 3:] = -mass * cx
    out[3:, :3] = mass * cx
    out[3:, 3:] = inertia_c - mass * cx @ cx
    return out


def _lumped_backbone(cfg: SegmentConfig, arc: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The backbone lumped at the nodes by trapezoid weights: spatial inertia (K, 6, 6), mass
    (K,) kg and mass × centre-of-mass offset (K, 3) kg·m (zero: the rod is centred). ρI defaults
    to the solid rod, ρA·d²/16."""
    bb = cfg.backbone
    k_nodes = len(arc) + 1
    w = np.zeros(k_nodes)
    w[:-1] += 0.5 * arc
    w[1:] += 0.5 * arc
    rho_a = bb.mass_per_length_kg_per_m
    rho_i = bb.rotational_inertia_per_length_kg_m
    if rho_i is None:
        rho_i = rho_a * bb.diameter_m**2 / 16.0
    inertia = np.zeros((k_nodes, 6, 6))
    inertia[:] = np.diag([rho_a, rho_a, rho_a, rho_i, rho_i, 2 * rho_i])[None] * w[:, None, None]
    mass = rho_a * w
    mass_com = np.zeros((k_nodes, 3))
    return inertia, mass, mass_com


def _add_bodies(cfg: SegmentConfig, nodes: np.ndarray, inertia: np.ndarray, mass: np.ndarray,
                mass_com: np.ndarray,
                extra_end_body: tuple[float, np.ndarray, np.ndarray] | None) -> list[int]:
    """Add the disks (and ``extra_end_body`` at the end) to the nearest nodes' inertia, mass
    and mass × offset, in place; return the node index of each disk (base to tip)."""
    bodies = [(d.s_m, d.mass_kg, np.array(d.com_offset_m), np.diag(d.principal_inertia()))
              for d in cfg.disks]
    if extra_end_body is not None:
        m_e, c_e, i_e = extra_end_body
        bodies.append((cfg.length_m, m_e, np.asarray(c_e, float), np.diag(i_e)))
    for s, m, c, ic in bodies:
        k = int(np.argmin(np.abs(nodes - s)))
        inertia[k] += _spatial_inertia(m, c, ic)
        mass[k] += m
        mass_com[k] += m * c
    return [int(np.argmin(np.abs(nodes - d.s_m))) for d in cfg.disks]


def _bending_stiffness(cfg: SegmentConfig, psi_mid: np.ndarray, arc: np.ndarray) -> np.ndarray:
    """Stiffness K (n, n) of the discrete model's bending energy, N·m per unit curvature²·m.

    Each arc bends with its midpoint curvature, so V_B = ½ Σ_arcs h EI |u_mid|² — the same
    quadrature as the kinematics. (The exact Gram ∫ψψᵀ differs by O(h²) and would make a pure
    end moment bend the arcs non-uniformly.)
    """
    gram = (psi_mid * arc[:, None]).T @ psi_mid
    ei_x, ei_y = cfg.backbone.bending_stiffness_nm2
    m_ = cfg.n_modes
    stiff = np.zeros((2 * m_, 2 * m_))
    stiff[:m_, :m_] = ei_x * gram
    stiff[m_:, m_:] = ei_y * gram
    return stiff


def build_params(cfg: SegmentConfig, gravity_world: tuple[float, float, float],
                 dtype: torch.dtype = torch.float64, device: torch.device | str = "cpu",
                 extra_end_body: tuple[float, np.ndarray, np.ndarray] | None = None
                 ) -> SegmentParams:
    """Build the constant tensors of one segment (P = 1).

    ``extra_end_body`` = (mass kg, com offset m, principal inertia kg·m²) adds a rigid body to
    the end disk: the lumped child segment of the per-segment two-segment model (docs/model.md §12).
    """
    nodes = _grid(cfg)
    arc = np.diff(nodes)
    mids = 0.5 * (nodes[:-1] + nodes[1:])
    psi_mid = psi(mids, cfg.length_m, cfg.n_modes)
    inertia, mass, mass_com = _lumped_backbone(cfg, arc)
    disk_nodes = _add_bodies(cfg, nodes, inertia, mass, mass_com, extra_end_body)
    stiff = _bending_stiffness(cfg, psi_mid, arc)

    jt = capstan_jacobian(cfg)
    j_a = cfg.actuation.capstan_inertia()
    m_a = jt.T @ (j_a * jt)

    r_wb = cfg.mounting.rotation_matrix()
    g_b = r_wb.T @ np.asarray(gravity_world, float)

    t = cfg.tendons

    def tt(x: object, long: bool = False) -> torch.Tensor:
        a = torch.as_tensor(np.asarray(x), device=device)
        a = a.long() if long else a.to(dtype)
        return a.unsqueeze(0)

    return SegmentParams(
        nodes=tt(nodes),
        arc_len=tt(arc),
        psi_mid=tt(psi_mid),
        node_inertia=tt(inertia),
        node_mass=tt(mass),
        node_mass_com=tt(mass_com),
        disk_nodes=tt(disk_nodes, long=True),
        stiffness=tt(stiff),
        damping=tt(cfg.damping),
        capstan_jac=tt(jt),
        actuator_mass=tt(m_a),
        gravity_base=tt(g_b),
        pitch_radius=tt(t.pitch_radius_m),
        loop_angles=tt([math.radians(a) for a in t.loop_angles_deg]),
        capstan_radius=tt(t.capstan_radius_m),
        pretension=tt(t.pretension_n),
        friction_mu=tt(list(t.friction_mu)),
        friction_v_eps=tt(t.friction_v_eps_m_per_s),
        legs_per_side=t.legs_per_side,
        length=tt(cfg.length_m),
        gauss=gauss_rule(dtype, device),
    )


def stack_params(items: list[SegmentParams]) -> SegmentParams:
    """Stack segments of equal shape (nodes, modes, disks) along the parameter dimension."""
    first = items[0]
    for other in items[1:]:
        for f in fields(first):
            a, b = getattr(first, f.name), getattr(other, f.name)
            if f.name == "gauss":
                continue
            if isinstance(a, torch.Tensor) and a.shape[1:] != b.shape[1:]:
                raise ValueError(
                    f"cannot stack segments: field {f.name} has shape {tuple(a.shape[1:])} vs "
                    f"{tuple(b.shape[1:])}; give the segments the same n_modes, n_nodes and "
                    "disk count, or evaluate them separately"
                )
            if not isinstance(a, torch.Tensor) and a != b:
                raise ValueError(f"cannot stack segments: {f.name} differs ({a} vs {b})")
    out: dict[str, Any] = {}
    for f in fields(first):
        v = getattr(first, f.name)
        out[f.name] = (torch.cat([getattr(i, f.name) for i in items], 0)
                       if isinstance(v, torch.Tensor) and f.name != "gauss" else v)
    return replace(first, **out)
