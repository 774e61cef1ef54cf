"""Per-segment observers: whether the parent's residual is a load carried from its child.

With ``estimators.coupling: per_segment`` the parent segment's observer sees a contact on the
child through the child's base wrench, a force and a moment at the parent's end disk. The
contact stage removes the child's fitted load from the parent's residual once the child's own
residual is over its noise floor, but the parent's residual gets there first: for a 25 N step
at the distal 4th disk of the reference robot it was 3.4× its floor on the cycle the distal's
was at 0.9–1.1× (the test rig's 25 Hz loop). Fitted on the parent's own disks, that carried
load reads as a parent contact of 15–21 N, a phantom STOP at the proximal end disk; the
distal's vibration after the step does the same (``benchmarks/compare_coupling.py``).

:class:`CarriedLoadCheck` fits the parent's residual as one point contact over the parent's
disks and the child's disks carried to the parent (:meth:`SegmentCoupling.transfer`, which is
linear in the force): when a child disk fits best, the parent has no contact of its own this
cycle and the child's observer decides. As on the coupled chain, this is one contact at a time
across the pair: a parent contact smaller than a child contact held at the same time is not
reported while the child's lasts.

Units: residuals N·m², forces N (local disk frame).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from crguard.estimators.config import WrenchConfig
from crguard.estimators.point_localizer import PointLocalizer
from crguard.estimators.wrench import WrenchSolver
from crguard.segments.coupling import SegmentCoupling
from crguard.segments.robot import Robot

FloatArray = npt.NDArray[np.float64]


class CarriedLoadCheck:
    """Build once per per-segment pair; :meth:`set_pose` with the geometry, then
    :meth:`carried` on the cycles the parent's residual is over its floor."""

    def __init__(self, robot: Robot, names: tuple[str, ...], coupling: SegmentCoupling,
                 wrench: WrenchConfig) -> None:
        self.parent, self.child = coupling.parent, coupling.child
        parent, child = names[self.parent], names[self.child]
        own = np.array([d.s_m for d in robot.segments[parent].config.disks])
        carried = np.array([d.s_m for d in robot.segments[child].config.disks])
        self.n_own = len(own)
        self.n_child = len(carried)
        # every disk of both segments, unweighted: the question is which segment, not which
        # disk (the stage's own fit names the disk)
        cfg = wrench.model_copy(update={"weighting": "identity", "candidate_disks": None,
                                        "weights": None, "track_window": None})
        params = robot.segments[parent].params
        self.solver = WrenchSolver(params, np.concatenate([own, carried]), cfg)
        self._loc = PointLocalizer(self.solver)
        n = params.n_coords
        d = self.n_child
        #: rows 0…D_p−1 the parent's disk Jacobians, then per child disk the generalized
        #: forces of its local x and y unit forces carried to the parent, in the first two
        #: rows (all the point fit reads)
        self._jac: FloatArray = np.zeros((self.n_own + d, 6, n))
        self._carried_rows = self._jac[self.n_own:, :2, :]  # (D_c, 2, n) view
        self._w: FloatArray = np.zeros((d, 2, 6))  # the unit forces' wrenches at the child base
        self._tmp: FloatArray = np.zeros((d, 2))
        self.ready = False

    def set_pose(self, tip_jacobian: FloatArray, disk_rotation: FloatArray,
                 disk_position: FloatArray, parent_disk_jacobians: FloatArray) -> None:
        """Refresh with the geometry: the parent's end-disk body Jacobian (6, n), the child's
        disk frames in its base frame (D_c, 3, 3) and positions (D_c, 3), m, and the
        parent's disk body Jacobians (D_p, 6, n). A unit force ``e_j`` at child disk ``d``
        gives the parent ``Jᵀ [R_d e_j; p_d × R_d e_j]`` (:meth:`SegmentCoupling.transfer`)."""
        np.copyto(self._jac[:self.n_own], parent_disk_jacobians)
        w, tmp = self._w, self._tmp
        f = w[:, :, :3]
        np.copyto(f, np.swapaxes(disk_rotation[:, :, :2], 1, 2))  # rows R e_x, R e_y
        px, py, pz = (disk_position[:, k:k + 1] for k in range(3))
        fx, fy, fz = f[:, :, 0], f[:, :, 1], f[:, :, 2]
        for k, (a1, b1, a2, b2) in enumerate(((py, fz, pz, fy), (pz, fx, px, fz),
                                              (px, fy, py, fx))):
            np.multiply(a1, b1, out=w[:, :, 3 + k])  # (p × f)_k = a1 b1 − a2 b2
            np.multiply(a2, b2, out=tmp)
            w[:, :, 3 + k] -= tmp
        np.matmul(w, tip_jacobian, out=self._carried_rows)
        self.ready = True

    def carried(self, r: FloatArray) -> bool:
        """Whether the parent's residual ``r`` (n,) N·m² fits best as a point contact on one
        of the child's disks (False before the first :meth:`set_pose`)."""
        if not self.ready:
            return False
        self._loc.localize(r, self._jac)
        return self._loc.index >= self.n_own

    def reset(self) -> None:
        """A cycle without a parent residual over its floor: forget the fit's hysteresis."""
        self.solver.reset()
