"""Two-segment robots: the per-segment model of the paper and the coupled chain (docs/model.md §12).

**Per-segment** (:func:`per_segment_params`): the proximal segment carries the distal segment,
its actuation unit and the elbow motor as one rigid body lumped into its end disk, plus the
reaction moments of the distal capstan motors and the elbow motor as a wrench at its end disk
(:func:`reaction_generalized_force`). Each segment keeps its own 6 coordinates.

**Coupled chain** (:class:`ChainParams`): one model with ``q = [q_p; φ_e; q_d]`` (``φ_e``
only when the elbow is actuated; a locked elbow is fixed at 0). Distal frames compose
``T_p(L) · Rot(a_e, φ_e) · T_d(s)``; a distal node's body Jacobian is
``[Ad_{T_pd(s)⁻¹} J_p(L), Ad_{T_d(s)⁻¹} [0; a_e], J_d(s)]`` with ``T_pd = Rot(a_e, φ_e) T_d``,
the exact derivative of the composed frames, so the single-segment mass and gravity formulas
apply unchanged over the union of both node sets. Torques are ``[τ_p (2); τ_d (2); τ_e]``.
Frames are in the proximal base; lengths m, masses kg, torques N·m.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

from .config import RobotConfig
from .friction import FrictionResult, tendon_friction
from .kinematics import (
    Arcs,
    Kinematics,
    _adjoint_inverse,
    _to_body,
    arcs_bl,
    body_twists_bl,
    jacobians_bl,
    kinematics_batch_first,
    node_kinematics,
    points_kinematics,
)
from .params import SegmentParams, build_params
from .tensorops import batch_last, mm, mm_bl, mv, mv_bl


def _rotation_about(axis: torch.Tensor, angle: torch.Tensor) -> torch.Tensor:
    """Rodrigues rotation (B, 3, 3) about a unit ``axis`` (3,) by ``angle`` (B,)."""
    zero = torch.zeros_like(axis[0])
    k = torch.stack([
        torch.stack([zero, -axis[2], axis[1]]),
        torch.stack([axis[2], zero, -axis[0]]),
        torch.stack([-axis[1], axis[0], zero]),
    ])
    eye = torch.eye(3, dtype=axis.dtype, device=axis.device)
    s, c = torch.sin(angle)[:, None, None], torch.cos(angle)[:, None, None]
    return eye + s * k + (1 - c) * (k @ k)


class ChainKinematics(NamedTuple):
    rotation: torch.Tensor  # (B, Kp + Kd, 3, 3) in the proximal base
    position: torch.Tensor  # (B, Kp + Kd, 3)
    jacobian: torch.Tensor  # (B, Kp + Kd, 6, n) body Jacobians w.r.t. the chain coordinates
    proximal: Kinematics  # segment-local kinematics (for points and friction)
    distal: Kinematics
    mount_rotation: torch.Tensor  # (B, 3, 3) distal base in the proximal base
    mount_position: torch.Tensor  # (B, 3)
    tip_jacobian: torch.Tensor  # (B, 6, n_p) proximal end-disk body Jacobian


@dataclass(frozen=True)
class ChainParams:
    """Constant tensors of a coupled proximal–distal chain (parameter dimension P = 1)."""

    proximal: SegmentParams
    distal: SegmentParams
    elbow_axis: torch.Tensor  # (3,) unit, proximal end-disk frame
    elbow_offset: float  # m along the axis
    elbow_actuated: bool
    node_inertia: torch.Tensor  # (1, Kp + Kd, 6, 6)
    node_mass: torch.Tensor  # (1, Kp + Kd)
    node_mass_com: torch.Tensor  # (1, Kp + Kd, 3)
    stiffness: torch.Tensor  # (1, n, n)
    damping: torch.Tensor  # (1,)
    capstan_jac: torch.Tensor  # (1, n_act, n): actuator angles = J q
    actuator_mass: torch.Tensor  # (1, n, n)
    gravity_base: torch.Tensor  # (1, 3) in the proximal base
    disk_nodes: torch.Tensor  # (1, Dp + Dd) node indices of all disks, proximal first

    @property
    def n_coords(self) -> int:
        return int(self.stiffness.shape[-1])

    @property
    def n_prox(self) -> int:
        return self.proximal.n_coords

    @property
    def n_dist(self) -> int:
        return self.distal.n_coords

    @property
    def distal_slice(self) -> slice:
        start = self.n_prox + (1 if self.elbow_actuated else 0)
        return slice(start, start + self.n_dist)

    def split(self, q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(q_p, φ_e (B,), q_d) from chain coordinates (B, n)."""
        qp = q[:, : self.n_prox]
        qd = q[:, self.distal_slice]
        phi = q[:, self.n_prox] if self.elbow_actuated else torch.zeros_like(q[:, 0])
        return qp, phi, qd

    def kinematics(self, q: torch.Tensor,
                   local: tuple[Kinematics, Kinematics] | None = None) -> ChainKinematics:
        """Chain frames and Jacobians; ``local`` = both segments' own kinematics at ``q``'s
        parts when the caller already has them (:func:`dynamics.cycle_terms`)."""
        qp, phi, qd = self.split(q)
        b = q.shape[0]
        if local is None:
            kp = node_kinematics(qp, self.proximal.psi_mid, self.proximal.arc_len,
                                 self.proximal.gauss)
            kd = node_kinematics(qd, self.distal.psi_mid, self.distal.arc_len, self.distal.gauss)
        else:
            kp, kd = local
        r_tip, p_tip = kp.rotation[:, -1], kp.position[:, -1]
        r_e = _rotation_about(self.elbow_axis, phi)  # elbow in the proximal end-disk frame
        p_e = (self.elbow_offset * self.elbow_axis).expand(b, 3)
        # distal nodes relative to the proximal end disk: T_pd = E · T_d(s)
        r_pd = mm(r_e.unsqueeze(1), kd.rotation)
        p_pd = p_e.unsqueeze(1) + mv(r_e.unsqueeze(1), kd.position)
        # ... and in the proximal base
        rot_d = mm(r_tip.unsqueeze(1), r_pd)
        pos_d = p_tip.unsqueeze(1) + mv(r_tip.unsqueeze(1), p_pd)

        n = self.n_coords
        k_p, k_d = kp.rotation.shape[1], kd.rotation.shape[1]
        j_tip = kp.jacobian[:, -1]  # (B, 6, n_p)
        jac_p = torch.cat([kp.jacobian, torch.zeros(b, k_p, 6, n - self.n_prox, dtype=q.dtype,
                                                    device=q.device)], dim=-1)
        moved = _to_body(r_pd, p_pd, j_tip.unsqueeze(1).expand(b, k_d, 6, self.n_prox))
        cols = [moved]
        if self.elbow_actuated:
            joint = torch.cat([torch.zeros_like(self.elbow_axis), self.elbow_axis])
            joint = joint.view(1, 1, 6, 1).expand(b, k_d, 6, 1)
            cols.append(_to_body(kd.rotation, kd.position, joint))
        cols.append(kd.jacobian)
        jac = torch.cat([jac_p, torch.cat(cols, dim=-1)], dim=1)
        rot = torch.cat([kp.rotation, rot_d], dim=1)
        pos = torch.cat([kp.position, pos_d], dim=1)
        mount_r = mm(r_tip, r_e)
        mount_p = p_tip + mv(r_tip, p_e)
        return ChainKinematics(rot, pos, jac, kp, kd, mount_r, mount_p, j_tip)

    def twist_energy(self, q: torch.Tensor, qdot: torch.Tensor
                     ) -> tuple[torch.Tensor, tuple[Arcs, Arcs]]:
        """``T − ½q̇ᵀM_Aq̇ = ½ Σ_nodes Vᵀ𝕄V`` summed over the batch, and both segments' arcs.

        The node twists are formed without the chain Jacobians: proximal ones from the arc
        integrals times curvature rates; a distal node's twist is the proximal end disk's twist
        moved by ``Ad_{T_pd⁻¹}``, plus the elbow rate's, plus the distal segment's own. Its
        gradient in ``q`` is ``Cᵀq̇`` (the actuator inertia ``M_A`` is constant).
        """
        qp, phi, qdist = self.split(q)
        qdp, phid, qdd = self.split(qdot)
        pp, pd = self.proximal, self.distal
        psi_p, psi_d = batch_last(pp.psi_mid, 1), batch_last(pd.psi_mid, 1)
        ap = arcs_bl(batch_last(qp, 1).contiguous(), psi_p, batch_last(pp.arc_len, 0), pp.gauss)
        ad = arcs_bl(batch_last(qdist, 1).contiguous(), psi_d, batch_last(pd.arc_len, 0),
                     pd.gauss)
        vp = body_twists_bl(ap, psi_p, batch_last(qdp, 1).contiguous())  # (6, Kp, B)
        vd = body_twists_bl(ad, psi_d, batch_last(qdd, 1).contiguous())  # (6, Kd, B)
        r_e = batch_last(_rotation_about(self.elbow_axis, phi), 2).unsqueeze(2)  # (3, 3, 1, B)
        p_e = (self.elbow_offset * self.elbow_axis).view(3, 1, 1)
        r_pd = mm_bl(r_e, ad.rotation)  # distal nodes in the proximal end-disk frame
        p_pd = p_e + mv_bl(r_e, ad.position)
        tip = vp[:, -1:].unsqueeze(1)  # (6, 1, 1, B)
        vd = vd + _adjoint_inverse(r_pd, p_pd, tip).squeeze(1)
        if self.elbow_actuated:
            joint = torch.cat([torch.zeros_like(self.elbow_axis), self.elbow_axis])
            rate = joint.view(6, 1, 1, 1) * batch_last(phid, 0).view(1, 1, 1, -1)
            vd = vd + _adjoint_inverse(ad.rotation, ad.position, rate).squeeze(1)
        inertia = batch_last(self.node_inertia, 2)  # (6, 6, Kp + Kd, 1)
        k_p = vp.shape[1]
        t_p = (vp * mv_bl(inertia[:, :, :k_p], vp)).sum()
        t_d = (vd * mv_bl(inertia[:, :, k_p:], vd)).sum()
        return 0.5 * (t_p + t_d), (ap, ad)

    def local_kinematics(self, arcs: tuple[Arcs, Arcs]) -> tuple[Kinematics, Kinematics]:
        """Both segments' own kinematics (public layout) from :meth:`twist_energy`'s arcs."""
        kp = jacobians_bl(arcs[0], batch_last(self.proximal.psi_mid, 1))
        kd = jacobians_bl(arcs[1], batch_last(self.distal.psi_mid, 1))
        return (kinematics_batch_first(kp, contiguous=False),
                kinematics_batch_first(kd, contiguous=False))

    def friction(self, kin: ChainKinematics, qdot: torch.Tensor, tau: torch.Tensor
                 ) -> FrictionResult:
        """Tendon friction of both segments, mapped into chain coordinates."""
        qdp, _, qdd = self.split(qdot)
        fp = tendon_friction(self.proximal, kin.proximal, qdp, tau[:, 0:2])
        fd = tendon_friction(self.distal, kin.distal, qdd, tau[:, 2:4])
        elbow = torch.zeros_like(qdot[:, self.n_prox:self.distal_slice.start])  # no friction
        gen = torch.cat([fp.generalized, elbow, fd.generalized], dim=-1)
        return FrictionResult(gen, torch.cat([fp.capstan_torque, fd.capstan_torque], -1),
                              torch.cat([fp.side_tension, fd.side_tension], 1),
                              fp.slack | fd.slack)

    def points_jacobian(self, kin: ChainKinematics, segment: str, s: torch.Tensor
                        ) -> torch.Tensor:
        """Chain body Jacobians (B, C, 6, n) at arc lengths ``s`` (B, C) on one segment."""
        b, c = s.shape
        n = self.n_coords
        if segment == "proximal":
            _, _, j = points_kinematics(kin.proximal, self.proximal.nodes, self.proximal.psi_mid,
                                        self.proximal.gauss, s)
            pad = torch.zeros(b, c, 6, n - self.n_prox, dtype=j.dtype, device=j.device)
            return torch.cat([j, pad], -1)
        r, p, j = points_kinematics(kin.distal, self.distal.nodes, self.distal.psi_mid,
                                    self.distal.gauss, s)
        # elbow transform E relative to the proximal tip, then T_pd(s) = E · T_d(s)
        r_e = mm(kin.proximal.rotation[:, -1].transpose(-1, -2), kin.mount_rotation)
        p_e = mv(kin.proximal.rotation[:, -1].transpose(-1, -2),
                 kin.mount_position - kin.proximal.position[:, -1])
        r_pd = mm(r_e.unsqueeze(1), r)
        p_pd = p_e.unsqueeze(1) + mv(r_e.unsqueeze(1), p)
        cols = [_to_body(r_pd, p_pd, kin.tip_jacobian.unsqueeze(1).expand(b, c, 6, self.n_prox))]
        if self.elbow_actuated:
            joint = torch.cat([torch.zeros_like(self.elbow_axis), self.elbow_axis])
            cols.append(_to_body(r, p, joint.view(1, 1, 6, 1).expand(b, c, 6, 1)))
        cols.append(j)
        return torch.cat(cols, -1)


    def chain_points_jacobian(self, kin: ChainKinematics, s: torch.Tensor) -> torch.Tensor:
        """Jacobians (B, C, 6, n) at *chain* arc lengths ``s`` (B, C): ``[0, L_p]`` on the
        proximal segment, ``(L_p, L_p + L_d]`` on the distal one (``s − L_p`` there)."""
        l_p = self.proximal.length[0]
        on_distal = s > l_p
        jp = self.points_jacobian(kin, "proximal", s.clamp(max=float(l_p)))
        jd = self.points_jacobian(kin, "distal", (s - l_p).clamp(min=0.0))
        return torch.where(on_distal[..., None, None], jd, jp)

    @property
    def disk_positions(self) -> torch.Tensor:
        """Chain arc lengths (Dp + Dd,) of every disk, proximal disks first, m."""
        sp = torch.gather(self.proximal.nodes, 1, self.proximal.disk_nodes)[0]
        sd = torch.gather(self.distal.nodes, 1, self.distal.disk_nodes)[0]
        return torch.cat([sp, sd + self.proximal.length[0]])


def _block(*blocks: torch.Tensor) -> torch.Tensor:
    return torch.block_diag(*blocks)


def chain_params(cfg: RobotConfig, dtype: torch.dtype = torch.float64,
                 device: torch.device | str = "cpu") -> ChainParams:
    """Build the coupled chain of ``cfg.coupling`` (parent = proximal, child = distal)."""
    if cfg.coupling is None:
        raise ValueError("robot config has no `coupling` section; add one to build the chain")
    cp = cfg.coupling
    pc, dc = cfg.segments[cp.parent], cfg.segments[cp.child]
    unit = cp.actuation_unit
    extra = (unit.mass_kg, np.array(unit.com_offset_m), np.array(unit.inertia_kgm2))
    prox = build_params(pc, cfg.gravity_world_m_per_s2, dtype, device, extra_end_body=extra)
    dist = build_params(dc, cfg.gravity_world_m_per_s2, dtype, device)
    if abs(pc.damping - dc.damping) > 0:
        raise ValueError("coupled chain: give both segments the same `damping` (or none)")
    axis = torch.tensor(cp.elbow.axis, dtype=dtype, device=device)
    axis = axis / axis.norm()
    act = cp.elbow.actuated
    n_p, n_d = prox.n_coords, dist.n_coords
    n = n_p + n_d + (1 if act else 0)
    z = lambda r, c: torch.zeros(r, c, dtype=dtype, device=device)  # noqa: E731
    j_e = cp.elbow.rotor_inertia_kgm2
    mid = [torch.full((1, 1), j_e, dtype=dtype, device=device)] if act else []
    actuator_mass = _block(prox.actuator_mass[0], *mid, dist.actuator_mass[0]).unsqueeze(0)
    stiffness = _block(prox.stiffness[0], *([z(1, 1)] if act else []), dist.stiffness[0])
    rows = [torch.cat([prox.capstan_jac[0], z(2, n - n_p)], 1),
            torch.cat([z(2, n - n_d), dist.capstan_jac[0]], 1)]
    if act:
        e = z(1, n)
        e[0, n_p] = 1.0
        rows.append(e)
    k_p = prox.nodes.shape[1]
    return ChainParams(
        proximal=prox, distal=dist, elbow_axis=axis, elbow_offset=cp.elbow.offset_m,
        elbow_actuated=act,
        node_inertia=torch.cat([prox.node_inertia, dist.node_inertia], 1),
        node_mass=torch.cat([prox.node_mass, dist.node_mass], 1),
        node_mass_com=torch.cat([prox.node_mass_com, dist.node_mass_com], 1),
        stiffness=stiffness.unsqueeze(0), damping=prox.damping,
        capstan_jac=torch.cat(rows, 0).unsqueeze(0), actuator_mass=actuator_mass,
        gravity_base=prox.gravity_base,
        disk_nodes=torch.cat([prox.disk_nodes, dist.disk_nodes + k_p], 1),
    )


# --- per-segment mode (the paper's) ---------------------------------------------------------

def per_segment_params(cfg: RobotConfig, dtype: torch.dtype = torch.float64,
                       device: torch.device | str = "cpu") -> dict[str, SegmentParams]:
    """Per-segment models: the proximal one with the whole distal side lumped at its end disk."""
    if cfg.coupling is None:
        raise ValueError("robot config has no `coupling` section")
    cp = cfg.coupling
    lump = cp.lumped_child
    extra = (lump.mass_kg, np.array(lump.com_offset_m), np.array(lump.inertia_kgm2))
    return {
        cp.parent: build_params(cfg.segments[cp.parent], cfg.gravity_world_m_per_s2, dtype,
                                device, extra_end_body=extra),
        cp.child: build_params(cfg.segments[cp.child], cfg.gravity_world_m_per_s2, dtype, device),
    }


def reaction_axes(cfg: RobotConfig, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """(3, 3): rows = axes of distal capstan 1, 2 and the elbow motor, proximal end-disk frame."""
    if cfg.coupling is None:
        raise ValueError("robot config has no `coupling` section")
    axes = [*cfg.coupling.child_motor_axes, cfg.coupling.elbow.axis]
    a = torch.tensor(axes, dtype=dtype)
    return a / a.norm(dim=-1, keepdim=True)


def reaction_generalized_force(prox: SegmentParams, kin_p: Kinematics, axes: torch.Tensor,
                               tau_child: torch.Tensor, tau_elbow: torch.Tensor) -> torch.Tensor:
    """``Q_react = J_p(L)ᵀ [0; −(Σ_j τ_d,j a_j + τ_e a_e)]`` (B, n_p) (docs/model.md §12)."""
    moment = -(tau_child[:, 0:1] * axes[0] + tau_child[:, 1:2] * axes[1]
               + tau_elbow.view(-1, 1) * axes[2])
    wrench = torch.cat([torch.zeros_like(moment), moment], -1)
    return (kin_p.jacobian[:, -1] * wrench.unsqueeze(-1)).sum(-2)


def distal_gravity_base(cfg: RobotConfig, kin_p: Kinematics, phi_e: torch.Tensor,
                        gravity_base_p: torch.Tensor) -> torch.Tensor:
    """Gravity (B, 3) in the distal base frame for the current proximal pose and elbow angle."""
    if cfg.coupling is None:
        raise ValueError("robot config has no `coupling` section")
    axis = torch.tensor(cfg.coupling.elbow.axis, dtype=kin_p.rotation.dtype)
    r = mm(kin_p.rotation[:, -1], _rotation_about(axis / axis.norm(), phi_e))
    return mv(r.transpose(-1, -2), gravity_base_p.expand(r.shape[0], 3))


def disk_arc_lengths(p: SegmentParams | ChainParams) -> torch.Tensor:
    """(P, D) arc length of every disk, m: along the segment, or along the chain (proximal
    disks first, distal ones offset by the proximal length)."""
    if isinstance(p, ChainParams):
        return p.disk_positions.unsqueeze(0)
    return torch.gather(p.nodes, 1, p.disk_nodes)


class ChainRows:
    """Segment rows ↔ chain coordinates of a two-segment chain with a locked elbow.

    Callers that keep one row per segment (sensing, motors, per-segment state) map them to the
    chain's ``[q_parent; q_child]`` and back; contact arc lengths along each segment map to
    chain arc lengths (child ``s + L_parent``) and chain disks (1…D_p + D_d) back to
    (row, disk 1…D).
    """

    def __init__(self, chain: ChainParams, parent_row: int, child_row: int) -> None:
        if chain.elbow_actuated:
            raise ValueError("segment rows map onto a chain with a locked elbow only; set "
                             "coupling.elbow.actuated: false")
        if {parent_row, child_row} != {0, 1}:
            raise ValueError("the robot's two segments must be rows 0 and 1")
        if chain.n_prox != chain.n_dist:
            raise ValueError("segment rows need both segments with the same modal coordinates")
        self.chain = chain
        self.rows = (parent_row, child_row)
        self.parent_length = float(chain.proximal.length[0])
        self.parent_disks = int(chain.proximal.disk_nodes.shape[1])

    def to_chain(self, x: torch.Tensor) -> torch.Tensor:
        """Rows (2, w) → chain (1, 2w) (coordinates, rates, torques, residuals)."""
        return torch.cat([x[self.rows[0]], x[self.rows[1]]]).unsqueeze(0)

    def from_chain(self, x: torch.Tensor) -> torch.Tensor:
        """Chain (1, 2w) → rows (2, w)."""
        w = x.shape[1] // 2
        out = torch.empty(2, w, dtype=x.dtype, device=x.device)
        out[self.rows[0]] = x[0, :w]
        out[self.rows[1]] = x[0, w:]
        return out

    def chain_s(self, s: torch.Tensor) -> torch.Tensor:
        """Arc lengths per row (2, C) along each segment → chain arc lengths (1, 2C)."""
        return torch.cat([s[self.rows[0]], s[self.rows[1]] + self.parent_length]).unsqueeze(0)

    def segment_disk(self, chain_disk: int) -> tuple[int, int]:
        """Chain disk number (1-based, parent's first) → (row, disk number on that segment)."""
        if chain_disk <= self.parent_disks:
            return self.rows[0], chain_disk
        return self.rows[1], chain_disk - self.parent_disks
