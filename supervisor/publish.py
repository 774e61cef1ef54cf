"""The loop's publish stage: this cycle's snapshot frame and the context of its events.

`PublishStage.fill` writes the frame the REST API and the recorder read (supervisor/snapshot.py)
in place: per segment the contact (disk, arc length s_c in m, the force at the disk in the
robot base frame, N), the residual as judged and its threshold, q, q̇ and the backbone (m); the
robot I/O's per-source counters, its actuators in quick stop, and the loop's counters.
`PublishStage.event_context` builds the data of an event only when the policy asks for one (on
a transition). Nothing here allocates per cycle but CPython's float boxing.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from crguard.drivers.robot_io import SOURCE_COUNTERS, RobotIO
from crguard.estimators.capabilities import Diagnoses
from crguard.supervisor.config import ServiceConfig
from crguard.supervisor.contact import ContactStage
from crguard.supervisor.estimation import EstimatorGroup
from crguard.supervisor.geometry import GeometryStage
from crguard.supervisor.loop import LoopCounters
from crguard.supervisor.snapshot import SegmentLayout, SnapshotBuffer, SnapshotLayout

FloatArray = npt.NDArray[np.float64]

#: (segment row, an estimator's diagnostic codes, its row there): the estimators that judge
#: their sources (skin fusion)
Diagnostics = Sequence[tuple[int, npt.NDArray[np.integer], int]]


class PublishStage:
    """Fills each cycle's snapshot frame from the stages' buffers (read, never copied twice)."""

    def __init__(self, layout: SnapshotLayout, buffer: SnapshotBuffer, io: RobotIO,
                 contact: ContactStage, geometry: GeometryStage, q: FloatArray, qd: FloatArray,
                 counters: LoopCounters, diagnostics: Diagnostics, estimators: Sequence[str],
                 estimator_error: list[str | None], ages: FloatArray) -> None:
        self.layout = layout
        self.buffer = buffer
        self.io = io
        self.contact = contact
        self.geometry = geometry
        self.q, self.qd = q, qd
        self.counters = counters
        self.diagnostics = list(diagnostics)
        self.estimators = tuple(estimators)  # each segment's estimator name
        self.estimator_error = estimator_error  # each segment's estimator exception, or None
        self.ages = ages  # each source's sample age when this cycle polled, s

    def fill(self, frame: Any, t: float, cycle: int) -> None:
        """Frame ``cycle`` at loop time ``t`` (s)."""
        frame.t = t
        frame.sensor_time = self.io.sensor_time_s(0)
        frame.cycle = cycle
        frame.cycle_us = self.buffer.stats.last_us
        contact = self.contact
        geo = self.geometry
        backbone, node_rotation, disk_nodes = geo.backbone, geo.node_rotation, geo.disk_nodes
        for i, out in enumerate(frame.segments):
            detected = bool(contact.detected[i])
            disk = int(contact.disk[i])
            out.detected = detected and disk > 0
            out.disk = disk
            out.s_c = float(contact.s_c[i]) if detected else math.nan
            if out.detected:
                node = int(disk_nodes[i, disk - 1])
                np.matmul(node_rotation[i, node], contact.force_local[i], out=out.wrench[:3])
                out.wrench[3:] = 0.0
                out.contact_point[:] = backbone[i, node]
            else:
                out.wrench[:] = 0.0
                out.contact_point[:] = math.nan
            out.residual[:] = contact.residual[i]  # as judged (child load removed)
            out.residual_threshold[:] = contact.threshold[i]
            out.q[:] = self.q[i]
            out.qdot[:] = self.qd[i]
            out.backbone[:] = backbone[i]
            np.take(backbone[i], disk_nodes[i], axis=0, out=out.disks)
        segments = frame.segments
        for i, codes, j in self.diagnostics:
            segments[i].diagnostic = int(codes[j])
        self._fill_counters(frame.driver_counters)

    def _fill_counters(self, dc: Any) -> None:
        j = 0
        for c in self.io.source_counters():
            dc[j] = c.received
            dc[j + 1] = c.accepted
            dc[j + 2] = c.malformed
            dc[j + 3] = c.dropped
            dc[j + 4] = c.sequence_gaps
            dc[j + 5] = c.io_errors
            j += 6
        dc[j] = self.io.quick_stop_active_axes()  # controllers reporting their quick stop
        counters = self.counters
        dc[j + 1] = counters.missed_deadlines
        dc[j + 2] = counters.overruns
        dc[j + 3] = counters.commands_sent
        dc[j + 4] = counters.command_errors
        dc[j + 5] = counters.estimator_exceptions

    def event_context(self, i: int) -> dict[str, Any]:
        """Extra data of segment i's events: contact estimate, sensor ages, faults' causes."""
        contact = self.contact
        data: dict[str, Any] = {
            "estimator": self.estimators[i],
            "detected": bool(contact.detected[i]),
            "disk": int(contact.disk[i]) or None,
            "s_c": float(contact.s_c[i]) if contact.detected[i] else None,
            "force_local_n": [float(v) for v in contact.force_local[i]],
            "margin": float(contact.margin[i]),
            "diagnostic": self.layout.segments[i].diagnostic_name(
                next((int(codes[j]) for row, codes, j in self.diagnostics if row == i), -1)),
            # ages when this cycle polled (what the staleness check saw)
            "sensor_age_s": {
                name: float(a) for name, a in zip(self.io.source_names, self.ages, strict=True)
            },
        }
        # The robot's clock (physics time in the simulation) of the sample this cycle used.
        sensor_time = self.io.sensor_time_s(i)
        data["sensor_time_s"] = sensor_time if math.isfinite(sensor_time) else None
        if self.estimator_error[i] is not None:
            data["estimator_error"] = self.estimator_error[i]
        return data

    def contexts(self) -> EventContexts:
        """Every segment's event context, built only when the policy reads one."""
        return EventContexts(self)


class EventContexts(Sequence[Mapping[str, Any]]):
    """Event context per segment, built only when the policy asks (on a transition)."""

    def __init__(self, stage: PublishStage) -> None:
        self._stage = stage

    def __len__(self) -> int:
        return len(self._stage.estimators)

    def __getitem__(self, i: int) -> Mapping[str, Any]:  # type: ignore[override]
        return self._stage.event_context(i)

    def __iter__(self) -> Iterator[Mapping[str, Any]]:
        return (self[i] for i in range(len(self)))


def snapshot_layout(config: ServiceConfig, names: Sequence[str], groups: Sequence[EstimatorGroup],
                    io: RobotIO, n_coords: int, k_nodes: int, n_disks: int
                    ) -> tuple[SnapshotLayout, list[tuple[int, npt.NDArray[np.integer], int]]]:
    """The snapshot's layout (per segment: its estimator, sizes and diagnostic names; the
    robot I/O's per-source counters, then the loop's) and the diagnostics to copy into each
    frame: (segment row, the estimator's diagnostic codes, its row there) for the estimators
    among ``groups`` that judge their sources (skin fusion)."""
    counters = [f"{d}.{c}" for d in io.source_names for c in SOURCE_COUNTERS]
    counters += ["motors.quick_stop_active", "loop.missed_deadlines", "loop.overruns",
                 "commands.sent", "commands.errors", "estimators.exceptions"]
    diagnosing = [(g, g.estimator) for g in groups if isinstance(g.estimator, Diagnoses)]
    diagnostics = [(i, e.diagnostic, j) for g, e in diagnosing for j, i in enumerate(g.rows)]
    diagnostic_names = {i: e.diagnostic_names for g, e in diagnosing for i in g.rows}
    layout = SnapshotLayout(
        segments=tuple(
            SegmentLayout(name, config.segments[name].estimator, n_coords, n_coords, k_nodes,
                          n_disks, diagnostic_names.get(i, ()))
            for i, name in enumerate(names)),
        driver_counters=tuple(counters),
        unit=config.policy.unit,
    )
    return layout, diagnostics
