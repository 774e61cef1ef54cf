"""The loop's sensing stage: shape sensing (the readings → modal coefficients ``q``) and the
slack-tendon test on the capstan torques.

Each segment's shape sensor is a least-squares map from its readings (string lengths in m,
capstan angles in rad) to ``q`` (modal curvature coefficients, 1/m); it is linear, so it is
held as one matrix per segment and applied in place. A released tendon goes slack when its
side's tension at the capstan, pretension ∓ τ/(2 r_c), reaches zero (the test of
segments/friction.py): where |τ| ≥ 2 r_c · pretension. A shape whose curvature somewhere
along the segment would strain the backbone past ``backbone.max_strain`` (|κ| > 2 ε_max/d) is
implausible: a faulty or mis-wired encoder, not a bend (kilometres of string from a corrupted
count are finite and would otherwise pass as a pose). Nothing here allocates per cycle.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
import torch

from crguard.drivers.robot_io import SegmentChannels
from crguard.segments.basis import psi
from crguard.segments.robot import Robot
from crguard.supervisor.errors import ServiceError
from crguard.supervisor.events import Fault

FloatArray = npt.NDArray[np.float64]

#: arc-length points per segment (ends included) at which the curvature is checked: the
#: basis is a few Chebyshev modes, smooth between them
CURVATURE_POINTS = 17
_SLACK = int(Fault.TENDON_SLACK)
_IMPLAUSIBLE = int(Fault.SENSOR_IMPLAUSIBLE)


class SensingStage:
    """Shape sensing and the slack test for the service's segments, built once."""

    def __init__(self, robot: Robot, names: list[str]) -> None:
        channels = []
        #: per segment, the shape sensor's least-squares map as a matrix (n, readings)
        self.pinv: list[FloatArray] = []
        for name in names:
            seg = robot.segments[name]
            n_readings = seg.sensor.matrix.shape[0]
            if n_readings != seg.sensor.n_strings + 2:
                raise ServiceError(
                    f"segment {name!r}: the shape sensor reads {n_readings} values; the robot "
                    f"I/O gives it {seg.sensor.n_strings} strings and 2 capstan angles")
            channels.append(SegmentChannels(name, seg.sensor.n_strings, len(seg.config.disks)))
            # solve(I) = pinvᵀ: the least-squares map applied to every unit reading
            eye = torch.eye(n_readings, dtype=seg.params.stiffness.dtype)
            self.pinv.append(np.ascontiguousarray(seg.sensor.solve(eye).numpy().T))
        if len({c.n_readings for c in channels}) != 1:
            raise ServiceError("every segment needs the same sensor layout")
        #: what the robot I/O reads per segment (strings, capstans, skin disks)
        self.channels = tuple(channels)
        pretension = np.array([robot.segments[s].config.tendons.pretension_n for s in names])
        capstan_radius = np.array(
            [robot.segments[s].config.tendons.capstan_radius_m for s in names])
        #: capstan torque (N·m) at which a released tendon goes slack, per segment (P, 1)
        self.slack_torque = (2.0 * capstan_radius * pretension)[:, None]
        p = len(names)
        #: per segment, the basis at the checked points (S, n/2): κ_x = ψ q_x, κ_y = ψ q_y
        self.psi = [np.ascontiguousarray(psi(np.linspace(0.0, robot.segments[s].length,
                                                         CURVATURE_POINTS),
                                             robot.segments[s].length,
                                             robot.segments[s].n_coords // 2)) for s in names]
        #: the largest plausible curvature² per segment, (1/m)²
        self.max_curvature_sq = np.array([
            (2.0 * robot.segments[s].config.backbone.max_strain
             / robot.segments[s].config.backbone.diameter_m) ** 2 for s in names])
        self._kx = np.zeros(CURVATURE_POINTS)
        self._ky = np.zeros(CURVATURE_POINTS)
        self._implausible = np.zeros(p, dtype=bool)
        self._faults = np.zeros(p, dtype=np.int64)
        self._fault_scratch = np.zeros(p, dtype=np.int64)
        self._abs_tau = np.zeros((p, 2))
        self._slack_sides = np.zeros((p, 2), dtype=bool)
        self._slack_rows = np.zeros(p, dtype=bool)

    def shape(self, z: FloatArray, q: FloatArray) -> None:
        """``q`` (P, n) from the readings ``z`` (P, m), in place."""
        for i, pinv in enumerate(self.pinv):
            np.matmul(pinv, z[i], out=q[i])

    def slack(self, tau: FloatArray) -> npt.NDArray[np.bool_]:
        """(P,) whether a tendon of the segment is slack at capstan torques ``tau`` (P, 2),
        N·m (NaN τ: not slack; a missing sensor faults on its own). A view, reused."""
        torque = self._abs_tau
        np.abs(tau, out=torque)
        np.greater_equal(torque, self.slack_torque, out=self._slack_sides)
        return np.logical_or(self._slack_sides[:, 0], self._slack_sides[:, 1],
                             out=self._slack_rows)

    def implausible(self, q: FloatArray) -> npt.NDArray[np.bool_]:
        """(P,) whether the shape ``q`` (P, n), 1/m, bends the backbone past its strain limit
        anywhere along the segment (NaN q: not implausible; it faults as non-finite). A view,
        reused."""
        kx, ky, out = self._kx, self._ky, self._implausible
        for i, basis in enumerate(self.psi):
            h = basis.shape[1]
            np.matmul(basis, q[i, :h], out=kx)
            np.matmul(basis, q[i, h:2 * h], out=ky)
            np.multiply(kx, kx, out=kx)
            np.multiply(ky, ky, out=ky)
            np.add(kx, ky, out=kx)
            out[i] = kx.max() > self.max_curvature_sq[i]
        return out

    def faults(self, q: FloatArray, tau: FloatArray) -> npt.NDArray[np.int64]:
        """(P,) the sensing faults per segment: TENDON_SLACK at capstan torques ``tau``,
        SENSOR_IMPLAUSIBLE for the shape ``q``. A view, reused."""
        out, scratch = self._faults, self._fault_scratch
        np.multiply(self.slack(tau), _SLACK, out=out)
        np.multiply(self.implausible(q), _IMPLAUSIBLE, out=scratch)
        np.bitwise_or(out, scratch, out=out)
        return out
