"""The loop's geometry stage: the backbone's nodes and frames in the robot base frame.

Every ``geometry_every``-th cycle (and at build) `GeometryStage.update` evaluates the
kinematics at the sensed ``q``: node positions (m) and rotations of every segment, the child
drawn from its parent's end disk (elbow locked at zero), and hands the contact stage the disk
Jacobians it localizes with (the per-segment coupling its parent pose). On the coupled chain
the observer's own model call provides the frames and Jacobians, so no second kinematics call
is made. Readers (snapshot, recording, compliance) read `backbone` and `node_rotation`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np
import numpy.typing as npt
import torch

from crguard.segments import SegmentParams
from crguard.segments import dynamics as dyn
from crguard.segments.chain import ChainRows
from crguard.segments.coupling import SegmentCoupling
from crguard.segments.evaluator import Geometry
from crguard.segments.robot import Robot
from crguard.supervisor.contact import ContactStage

FloatArray = npt.NDArray[np.float64]


class GeometryStage:
    """Backbone nodes (P, K, 3) in m and their rotations (P, K, 3, 3), built once."""

    def __init__(self, robot: Robot, names: Sequence[str], params: SegmentParams,
                 contact: ContactStage, coupling: SegmentCoupling | None,
                 chain_rows: ChainRows | None, chain_geometry: Callable[[], Geometry | None]
                 ) -> None:
        p = len(names)
        self.params = params
        self.contact = contact
        self.coupling = coupling
        self.chain_rows = chain_rows
        #: the coupled chain's observer geometry of this cycle (None: not evaluated yet)
        self._chain_geometry = chain_geometry
        k_nodes = int(params.nodes.shape[-1])
        self.disk_nodes = params.disk_nodes.numpy()  # node index of each disk (P, D)
        self.n_disks = int(self.disk_nodes.shape[-1])
        self.backbone: FloatArray = np.zeros((p, k_nodes, 3))
        self.node_rotation: FloatArray = np.zeros((p, k_nodes, 3, 3))
        self.mount_r = np.stack([robot.segments[s].config.mounting.rotation_matrix()
                                 for s in names])
        self.mount_p = np.array([robot.segments[s].config.mounting.position_m for s in names])
        cp = robot.config.coupling
        #: each segment's parent row (None: mounted on the robot base)
        self.parent: list[int | None] = [None] * p
        if cp is not None and cp.parent in names and cp.child in names:
            self.parent[list(names).index(cp.child)] = list(names).index(cp.parent)

    def update(self, q: FloatArray, q_t: torch.Tensor) -> None:
        """Nodes and frames at ``q`` (P, n); ``q_t`` is a torch view of the same memory. A
        non-finite ``q`` keeps the last finite shape for readers."""
        if not np.isfinite(q).all():  # in numpy: one call, cheaper than torch's three ops
            return
        chain = self.chain_rows
        if chain is not None:
            self._update_chain(chain, q_t)
            return
        with torch.no_grad():
            kin = dyn.kinematics(self.params, q_t)
        rot = kin.rotation.numpy()
        pos = kin.position.numpy()
        self.contact.set_jacobians(kin.jacobian.numpy(), self.disk_nodes, rot, pos)
        if self.coupling is not None:
            self.coupling.update_pose(kin)
        for i in range(len(self.parent)):
            parent = self.parent[i]
            if parent is None:
                r_base = self.mount_r[i]
                p_base = self.mount_p[i]
            else:
                r_base = self.node_rotation[parent, -1]
                p_base = self.backbone[parent, -1]
            np.matmul(r_base, rot[i], out=self.node_rotation[i])
            np.matmul(pos[i], r_base.T, out=self.backbone[i])
            self.backbone[i] += p_base

    def _update_chain(self, chain: ChainRows, q_t: torch.Tensor) -> None:
        """The chain's frames of both segments (from the observer's own model call where it
        made one: its disk Jacobians then reach the contact stage every cycle)."""
        geo = self._chain_geometry()
        if geo is not None:
            rot_t, pos_t = geo.rotation, geo.position
        else:
            with torch.no_grad():
                ck = chain.chain.kinematics(chain.to_chain(q_t))
            rot_t, pos_t = ck.rotation, ck.position
            self.contact.set_disk_jacobians(ck.jacobian[:, chain.chain.disk_nodes[0]].numpy())
        k = self.backbone.shape[1]
        p, c = chain.rows
        rot_c, pos_c = rot_t.numpy()[0], pos_t.numpy()[0]
        for i, nodes in ((p, slice(0, k)), (c, slice(k, 2 * k))):
            np.matmul(self.mount_r[p], rot_c[nodes], out=self.node_rotation[i])
            np.matmul(pos_c[nodes], self.mount_r[p].T, out=self.backbone[i])
            self.backbone[i] += self.mount_p[p]

    def disk_point(self, i: int, disk: int) -> FloatArray:
        """Centre of segment i's ``disk`` (1…) in the robot base frame, m (NaN for none)."""
        if disk < 1:
            return np.full(3, math.nan)
        return self.backbone[i, int(self.disk_nodes[i, disk - 1])]

    def to_base(self, i: int, disk: int, force_local: FloatArray) -> FloatArray:
        """A force at segment i's ``disk`` from the disk's frame to the robot base frame
        (zero for no disk)."""
        if disk < 1:
            return np.zeros(3)
        node = int(self.disk_nodes[i, disk - 1])
        return self.node_rotation[i, node] @ force_local
