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
    """Build once per per-segment pair; :meth:`set_parent_jacobians` with the geometry, then
    :meth:`carried` on the cycles the parent's residual is over its floor."""

    def __init__(self, robot: Robot, names: tuple[str, ...], coupling: SegmentCoupling,
                 wrench: WrenchConfig) -> None:
        self.coupling = coupling
        parent, child = names[coupling.parent], names[coupling.child]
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
        #: rows 0…D_p−1 the parent's disk Jacobians, then per child disk the carried unit
        #: forces' generalized forces in its first two rows (all the point fit reads)
        self._jac: FloatArray = np.zeros((self.n_own + self.n_child, 6, n))
        self._unit: FloatArray = np.eye(3)[:2]  # local x and y unit forces, N

    def set_parent_jacobians(self, disk_jacobians: FloatArray) -> None:
        """The parent's body Jacobians at every one of its disks (D_p, 6, n)."""
        np.copyto(self._jac[:self.n_own], disk_jacobians)

    def carried(self, r: FloatArray) -> bool:
        """Whether the parent's residual ``r`` (n,) N·m² fits best as a point contact on one
        of the child's disks (the child's pose maps as of the coupling's last refresh)."""
        jac, d0 = self._jac, self.n_own
        for d in range(self.n_child):
            for j in range(2):
                jac[d0 + d, j] = self.coupling.transfer(self._unit[j], d + 1)
        self._loc.localize(r, jac)
        return self._loc.index >= d0

    def reset(self) -> None:
        """A cycle without a parent residual over its floor: forget the fit's hysteresis."""
        self.solver.reset()
