"""The simulated robot holding its pose: after a quick stop, and in compliance mode.

``HoldControl`` owns the held capstan reference (rad, per segment row and capstan) and the
compliance admittance ``M ẍ + D ẋ + K x = f`` along the commanded unit direction ``d`` (in the
named segment's base frame) that shifts it by ``x`` along ``d``: ``θ_ref = θ_hold + g x`` with
``g = P⁺ d``, ``P = R J_v S`` the disk's displacement per capstan radian through the
quasi-static shape response ``S = K⁻¹ J_θᵀ (J_θ K⁻¹ J_θᵀ)⁻¹`` (the unactuated modes follow
elastically), at the pose when compliance was enabled; two capstans reach a plane, so the yield
is ``d`` projected on it. ``f``: the scripted contact forces on that segment, rotated to the
base frame with the disk frames of that pose and projected on ``d``; ``|x|`` is bounded by
``controller.compliance_max_displacement_m``. The physics thread calls it at each step (the
simulated robot's module docstring, *Commands*).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from crguard.segments import Robot, SegmentParams

from ..command_types import ComplianceMode
from .scenario import Scenario

__all__ = ["ActiveCompliance", "HoldControl"]


@dataclass
class ActiveCompliance:
    """Compliance as enabled: segment row, unit direction (3,) in its base frame, capstan
    shift per metre along it (2,) rad/m, disk frames (D, 3, 3) at enable time, the admittance's
    mass kg, damping N·s/m and stiffness N/m, and its state: yield m and rate m/s."""

    segment: int
    direction: np.ndarray
    gain_rad_per_m: np.ndarray
    disk_rotations: np.ndarray
    mass_kg: float
    damping_ns_per_m: float
    stiffness_n_per_m: float
    x_m: float = 0.0
    v_m_per_s: float = 0.0


class HoldControl:
    """The held capstan reference and the compliance that shifts it (module docstring).

    robot: the segment model; names: its segment names in row order; params: their stacked
    parameters; capstan_jac: (P, 2, n) capstan Jacobians; disk_s: per row the disks' arc
    lengths, m; contact_slots: per row the indices of its scripted contacts; scenario: the
    contacts and the controller gains. Built once; ``reset`` before each run.
    """

    def __init__(self, robot: Robot, names: list[str], params: SegmentParams,
                 capstan_jac: np.ndarray, disk_s: list[np.ndarray],
                 contact_slots: list[list[int]], scenario: Scenario) -> None:
        self.robot = robot
        self.names = names
        self.params = params
        self.scenario = scenario
        self._capstan_jac = capstan_jac
        self._disk_s = disk_s
        self._contact_slots = contact_slots
        self._n_seg = len(names)
        self.reset()

    def reset(self) -> None:
        """Not holding, not compliant."""
        self.hold: np.ndarray | None = None
        self.active: ActiveCompliance | None = None

    def stop(self, theta: np.ndarray, tau: np.ndarray) -> None:
        """A quick stop reached physics at capstan angles ``theta`` (rad) applying ``tau``
        (N·m): hold there, or end compliance where it has yielded to."""
        if self.active is not None and self.hold is not None:  # end compliance where it is
            self.release()
        elif self.hold is None:
            # keep the torque it applies now: a hold at θ alone would drop the load
            # (gravity, contact) for an instant and sag by τ / kp before the PD recovers
            kp = self.scenario.controller.kp_nm_per_rad
            self.hold = theta + tau / kp
        # already holding: repeated stops change nothing (no creep under load)

    def release(self) -> None:
        """End compliance, keeping the yield reached so far in the held reference."""
        comp = self.active
        if comp is not None and self.hold is not None:
            self.hold[comp.segment] += comp.gain_rad_per_m * comp.x_m
        self.active = None

    def set_compliance(self, cmd: ComplianceMode, q: np.ndarray, hold: np.ndarray) -> bool:
        """Apply a compliance command at the pose ``q`` (P, n); ``hold``: where to hold if not
        yet holding (scripted reference of position capstans, measured angle of torque-driven
        ones). False when it names a segment the robot lacks (then it only holds)."""
        self.release()
        if not cmd.enable:
            return True
        if self.hold is None:
            self.hold = hold.copy()
        k = self._n_seg - 1 if cmd.segment == 0 else cmd.segment - 1
        if k >= self._n_seg:
            return False
        seg = self.robot.segments[self.names[k]]
        n_disks = len(self._disk_s[k])
        disk = n_disks if cmd.disk == 0 else min(cmd.disk, n_disks)
        q_k = torch.as_tensor(q[k:k + 1], dtype=self.params.stiffness.dtype)
        s_all = torch.as_tensor(self._disk_s[k], dtype=q_k.dtype)
        frames = seg.frames_at(q_k, s_all)
        rot = frames.rotation[0].cpu().numpy()  # (D, 3, 3)
        jac = seg.body_jacobian(q_k, float(self._disk_s[k][disk - 1]))[0, 0].cpu().numpy()
        jv_base = rot[disk - 1] @ jac[:3]  # (3, n): ∂p/∂q = R J_v
        # quasi-static response of the shape to a capstan shift δθ: the stiffness-weighted
        # δq = K⁻¹ J_θᵀ (J_θ K⁻¹ J_θᵀ)⁻¹ δθ (the unactuated modes follow by elasticity)
        jt = self._capstan_jac[k]
        k_inv_jt = np.linalg.solve(self.params.stiffness[k].cpu().numpy(), jt.T)
        response = k_inv_jt @ np.linalg.inv(jt @ k_inv_jt)  # (n, 2)
        disk_motion = jv_base @ response  # (3, 2): disk displacement per capstan rad
        d = np.asarray(cmd.direction, dtype=float)
        d = d / np.linalg.norm(d)
        gain = np.linalg.pinv(disk_motion) @ d  # rad per metre along d (least squares)
        self.active = ActiveCompliance(k, d, gain, rot, cmd.virtual_mass_kg,
                                       cmd.damping_ns_per_m, cmd.stiffness_n_per_m)
        return True

    def track(self, t_s: float, dt: float, rate: np.ndarray, is_pos: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """While holding: the (θ_ref, θ̇_ref, is_position) the capstans track over the step
        from ``t_s`` of ``dt`` s, advancing compliance; ``rate`` and ``is_pos`` give the shapes."""
        hold = self.hold
        if hold is None:  # pragma: no cover - callers check
            raise RuntimeError("not holding")
        ref, rate = hold.copy(), np.zeros_like(rate)
        is_pos = np.ones_like(is_pos)
        comp = self.active
        if comp is not None:
            self._step(comp, t_s, dt)
            ref[comp.segment] += comp.gain_rad_per_m * comp.x_m
            rate[comp.segment] = comp.gain_rad_per_m * comp.v_m_per_s
        return ref, rate, is_pos

    def _step(self, comp: ActiveCompliance, t_s: float, dt: float) -> None:
        f_base = np.zeros(3)
        for ci in self._contact_slots[comp.segment]:
            c = self.scenario.contacts[ci]
            fx, fy = c.force_at(t_s)
            f_base += comp.disk_rotations[c.disk - 1] @ np.array([fx, fy, 0.0])
        f = float(f_base @ comp.direction)
        m, d, k = comp.mass_kg, comp.damping_ns_per_m, comp.stiffness_n_per_m
        if m > 0.0:
            comp.v_m_per_s += dt * (f - d * comp.v_m_per_s - k * comp.x_m) / m
            comp.x_m += dt * comp.v_m_per_s
        elif d > 0.0:
            comp.v_m_per_s = (f - k * comp.x_m) / d
            comp.x_m += dt * comp.v_m_per_s
        elif k > 0.0:
            comp.x_m, comp.v_m_per_s = f / k, 0.0
        limit = self.scenario.controller.compliance_max_displacement_m
        if abs(comp.x_m) >= limit:
            comp.x_m = math.copysign(limit, comp.x_m)
            comp.v_m_per_s = 0.0
