"""Per-segment observers of a two-segment robot and their coupling terms (docs/model.md §12).

The paper's per-segment model, as the service runs it:

- the **parent** (proximal) observer runs on the parent model with the child side (distal
  segment, its actuation unit, the elbow motor) lumped as one rigid body into its end disk
  (:meth:`crguard.segments.Robot.observer_params`). Where the robot config says the child's
  capstan motors push against the parent (``coupling.motor_reaction_on_parent``), their
  reaction moments are a known generalized force at that end disk,
  ``Q_react = J_p(L)ᵀ [0; −Σ_j τ_d,j a_j]``
  (:func:`crguard.segments.chain.reaction_generalized_force`); on the reference robot they do
  not (the motors are part of the lumped actuation unit, the reaction is internal to it);
- the **child** (distal) observer runs on the child model, whose base rides on the parent's
  end disk: gravity in its base frame turns with the parent's pose. Its model terms are
  evaluated with the gravity of its configured mounting ``g₀``; the difference
  ``−(G_d(q_d, g) − G_d(q_d, g₀)) = −Γ_d(q_d)(g − g₀)`` (G is linear in g) is its known force.

A contact on the child loads the parent too, through its end disk. The contact stage takes
the child's estimate first and removes its load from the parent's residual,
``κ_p −= J_p(L)ᵀ [f; p_c × f]`` (the child's contact force ``f`` at its disk position ``p_c``,
both in the child base = parent end-disk frame; :meth:`SegmentCoupling.transfer`), so a touch
on the child is not also reported as one on the parent's end disk. Both observers filter with
the same dynamics (same estimator and gain), so the two cancel during onset as well.

Both are linear in quantities that change at the loop rate (the child's capstan torques) times
pose-dependent maps that change slowly; the maps are refreshed with the loop's geometry (every
``geometry_every`` cycles, from the same kinematics evaluation), the products every cycle.
Without this, a lumped parent would carry neither the child's motor reactions nor its weight
(a phantom contact at the parent's end disk whenever the child moves), and the child would
report its own weight as a contact when the parent bends.

Units: generalized forces N·m², torques N·m, gravity m/s².
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt
import torch

from crguard.segments import dynamics as dyn
from crguard.segments.chain import distal_gravity_base, reaction_axes, reaction_generalized_force
from crguard.segments.kinematics import Kinematics
from crguard.segments.robot import Robot

FloatArray = npt.NDArray[np.float64]


def _row(kin: Kinematics, i: int, times: int = 1) -> Kinematics:
    """Row ``i`` of a stacked kinematics evaluation, repeated ``times`` times."""
    return Kinematics(*(x[i:i + 1].expand(times, *x.shape[1:]) for x in kin))


class SegmentCoupling:
    """Known generalized forces of the parent and child observers, rows in ``names`` order."""

    def __init__(self, robot: Robot, names: Sequence[str]) -> None:
        cfg = robot.config
        if cfg.coupling is None:
            raise ValueError("the robot has no `coupling` section")
        cp = cfg.coupling
        if cp.elbow.actuated:
            raise ValueError("the per-segment service model assumes a locked elbow "
                             "(coupling.elbow.actuated: false)")
        self.motor_reaction = cp.motor_reaction_on_parent
        self.names = tuple(names)
        self.parent = self.names.index(cp.parent)
        self.child = self.names.index(cp.child)
        self._cfg = cfg
        self._parent_params = robot.segments[cp.parent].params
        self._child_params = robot.segments[cp.child].params
        n = robot.segments[cp.parent].n_coords
        dtype = self._parent_params.stiffness.dtype
        self._axes = reaction_axes(cfg, dtype)
        self._unit_tau = torch.eye(2, dtype=dtype)
        self._zero_elbow = torch.zeros(1, dtype=dtype)
        self._basis = torch.eye(3, dtype=dtype)
        self._g_parent = self._parent_params.gravity_base  # (1, 3), parent base frame
        self._g_child0 = self._child_params.gravity_base[0].numpy().copy()
        # maps refreshed with the pose: Q_react = react @ τ_child; ΔG_known = −Γ (g − g₀)
        self.react: FloatArray = np.zeros((n, 2))
        self.gravity_known: FloatArray = np.zeros(n)
        self.child_gravity_base: FloatArray = self._g_child0.copy()
        self._child_disk_nodes = self._child_params.disk_nodes[0].numpy()
        d = len(self._child_disk_nodes)
        self._tip_jac: FloatArray = np.zeros((6, n))
        self._disk_rot: FloatArray = np.tile(np.eye(3), (d, 1, 1))
        self._disk_pos: FloatArray = np.zeros((d, 3))
        self._wrench: FloatArray = np.zeros(6)
        self.transferred: FloatArray = np.zeros(n)
        self.known: FloatArray = np.zeros((len(self.names), n))
        self.known_t = torch.from_numpy(self.known)
        self.ready = False

    def update_pose(self, kin: Kinematics) -> None:
        """Refresh the pose-dependent maps from the loop's stacked kinematics (rows = names)."""
        with torch.no_grad():
            if self.motor_reaction:
                kin_p = _row(kin, self.parent, 2)
                q_react = reaction_generalized_force(self._parent_params, kin_p, self._axes,
                                                     self._unit_tau, self._zero_elbow.expand(2))
                self.react[:] = q_react.numpy().T
            g = distal_gravity_base(self._cfg, _row(kin, self.parent), self._zero_elbow,
                                    self._g_parent)[0].numpy()
            gamma = dyn.gravity_from_kinematics(self._child_params, _row(kin, self.child, 3),
                                                self._basis).numpy().T  # (n, 3): G = Γ g
        self._tip_jac[:] = kin.jacobian[self.parent, -1].numpy()
        self._disk_rot[:] = kin.rotation[self.child, self._child_disk_nodes].numpy()
        self._disk_pos[:] = kin.position[self.child, self._child_disk_nodes].numpy()
        self.child_gravity_base[:] = g
        np.matmul(gamma, self._g_child0 - g, out=self.gravity_known)
        self.ready = True

    def compute(self, tau: FloatArray) -> FloatArray:
        """Known forces (P, n) for this cycle's capstan torques ``tau`` (P, 2), N·m."""
        np.matmul(self.react, tau[self.child], out=self.known[self.parent])
        self.known[self.child] = self.gravity_known
        return self.known

    def transfer(self, force_local: FloatArray, disk: int) -> FloatArray:
        """The parent's generalized force (n,), N·m², from the child's contact force
        ``force_local`` (3,) N in the local frame of its disk ``disk`` (1-based)."""
        f = self._disk_rot[disk - 1] @ force_local
        self._wrench[:3] = f
        self._wrench[3:] = np.cross(self._disk_pos[disk - 1], f)
        np.matmul(self._tip_jac.T, self._wrench, out=self.transferred)
        return self.transferred
