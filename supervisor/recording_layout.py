"""What the service's rerun recording holds: its timeline, entity paths, default blueprint, and
the block of decimated samples that carries its columns from the loop's process to the writer.

Units: positions m (robot base frame), forces N, residuals in the estimator's units, cycle
times µs; the `loop_time` timeline is the loop's time in s.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import rerun.blueprint as rrb

from crguard.drivers.playback import LOOP_COLUMNS, InputLayout
from crguard.supervisor.snapshot import FloatArray, SnapshotLayout

TIMELINE = "loop_time"

# Entity paths ("{segment}", "{i}" filled per segment / residual coordinate).
ROBOT = "robot"
BACKBONE = "robot/{segment}/backbone"
DISKS = "robot/{segment}/disks"
CONTACT_FORCE = "robot/{segment}/contact/force"
RESIDUALS = "residuals/{segment}"
RESIDUAL = "residuals/{segment}/r{i}"
THRESHOLD = "residuals/{segment}/threshold{i}"
FORCE = "force/{segment}"
FORCE_LEVEL = "force/{segment}/level"
FORCE_LOW = "force/{segment}/low"
FORCE_HIGH = "force/{segment}/high"
EVENTS = "events"
CYCLE_US = "loop/cycle_us"

#: RGB of each segment's entities, in layout order (repeating past four segments)
SEGMENT_COLOURS = ((66, 135, 245), (245, 166, 35), (80, 200, 120), (200, 80, 200))
#: RGB of the contact-force arrow and the high force level
CONTACT_COLOUR = (230, 40, 40)


class RecordingError(RuntimeError):
    """The recording could not be set up."""


@dataclass(frozen=True)
class Camera:
    """Where the 3D view's eye starts: its position and look target, m, robot base frame."""

    position: tuple[float, float, float]
    look_target: tuple[float, float, float]


def side_camera(base_m: Sequence[float], axis: Sequence[float], length_m: float) -> Camera:
    """An eye beside and a little above a robot that leaves ``base_m`` along the unit
    ``axis`` for ``length_m`` (its straight pose), framing the whole length (+z is up)."""
    base = np.asarray(base_m, dtype=float)
    ax = np.asarray(axis, dtype=float)
    ax = ax / np.linalg.norm(ax)
    up = np.array([0.0, 0.0, 1.0])
    side = np.cross(up, ax)
    if np.linalg.norm(side) < 1e-6:  # a vertical robot: look from −y
        side = np.array([0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    target = base + 0.5 * length_m * ax - 0.1 * length_m * up
    eye = target - 1.6 * length_m * side + 0.5 * length_m * up  # fits a tall, narrow view
    return Camera(tuple(map(float, eye)), tuple(map(float, target)))  # type: ignore[arg-type]


def blueprint(layout: SnapshotLayout, camera: Camera | None = None) -> rrb.Blueprint:
    """Default layout: 3D robot | residuals beside thresholds, force level, loop timing | events.
    ``camera``: the 3D view's starting eye (None: the viewer's own choice)."""
    series: list[Any] = [
        rrb.TimeSeriesView(origin=RESIDUALS.format(segment=s), name=f"{s} residuals")
        for s in layout.names
    ]
    series.append(rrb.TimeSeriesView(origin="force", name=f"force level ({layout.unit})"))
    series.append(rrb.TimeSeriesView(origin="loop", name="loop cycle (µs)"))
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin=ROBOT, name="robot", eye_controls=None if camera is None
                              else rrb.EyeControls3D(position=camera.position,
                                                     look_target=camera.look_target,
                                                     eye_up=(0.0, 0.0, 1.0))),
            rrb.Vertical(*series),
            rrb.TextLogView(origin=EVENTS, name="events"),
            column_shares=[3, 3, 2],
        ),
        collapse_panels=True,
    )


def block_fields(layout: SnapshotLayout, n: int, inputs: InputLayout | None = None,
                 raw_rows: int = 0) -> list[tuple[str, tuple[int, ...], Any]]:
    """(name, shape, dtype) of every column of an ``n``-sample block, in buffer order; with
    ``inputs``, the loop's raw inputs of ``raw_rows`` cycles after them (every cycle, not
    decimated: see crguard.drivers.playback)."""
    fields: list[tuple[str, tuple[int, ...], Any]] = [("t", (n,), np.float64),
                                                      ("cycle_us", (n,), np.float64)]
    for s in layout.segments:
        fields += [("backbone", (n, s.n_points, 3), np.float64),
                   ("disks", (n, s.n_disks, 3), np.float64),
                   ("origin", (n, 3), np.float64),
                   ("vector", (n, 3), np.float64),
                   ("detected", (n,), np.int64),
                   ("residual", (n, s.n_residual), np.float64),
                   ("threshold", (n, s.n_residual), np.float64),
                   ("level", (n, 3), np.float64)]  # level, low, high
    if inputs is not None:
        r = raw_rows
        fields.append(("raw_loop", (r, len(LOOP_COLUMNS) + len(inputs.sources)), np.float64))
        for si in inputs.segments:
            fields += [("raw_readings", (r, si.n_readings), np.float64),
                       ("raw_torques", (r, 2), np.float64),
                       ("raw_sensor_time", (r, 1), np.float64)]
            if si.skin:
                fields += [("raw_skin_contact", (r, si.n_disks), np.float64),
                           ("raw_skin_force", (r, si.n_disks), np.float64)]
    return fields


class Block:
    """Columns for ``size`` decimated samples of every entity, all views into one contiguous
    byte buffer: the loop's process writes it to the writer process with one pipe write, and
    the writer receives it into a block of the same layout. With ``inputs`` it also holds the
    raw inputs of every cycle the block spans (``n_raw`` rows, up to ``size × decimation``);
    a segment without a skin has None in the skin lists."""

    def __init__(self, layout: SnapshotLayout, size: int, inputs: InputLayout | None = None,
                 decimation: int = 1) -> None:
        self.n = 0
        self.n_raw = 0
        fields = block_fields(layout, size, inputs, size * decimation)
        self.buffer = np.zeros(sum(int(np.prod(shape)) * 8 for _, shape, _ in fields),
                               dtype=np.uint8)  # every dtype is 8 bytes: views stay aligned
        views: dict[str, list[Any]] = {}
        offset = 0
        for name, shape, dtype in fields:
            view = np.ndarray(shape, dtype=dtype, buffer=self.buffer, offset=offset)
            offset += view.nbytes
            views.setdefault(name, []).append(view)
        self.t: FloatArray = views["t"][0]
        self.cycle_us: FloatArray = views["cycle_us"][0]
        self.backbone: list[FloatArray] = views.get("backbone", [])
        self.disks: list[FloatArray] = views.get("disks", [])
        self.origin: list[FloatArray] = views.get("origin", [])
        self.vector: list[FloatArray] = views.get("vector", [])
        self.detected: list[npt.NDArray[np.int64]] = views.get("detected", [])
        self.residual: list[FloatArray] = views.get("residual", [])
        self.threshold: list[FloatArray] = views.get("threshold", [])
        self.level: list[FloatArray] = views.get("level", [])
        self.raw_loop: FloatArray | None = views["raw_loop"][0] if inputs is not None else None
        self.raw_readings: list[FloatArray] = views.get("raw_readings", [])
        self.raw_torques: list[FloatArray] = views.get("raw_torques", [])
        self.raw_sensor_time: list[FloatArray] = views.get("raw_sensor_time", [])
        contact = iter(views.get("raw_skin_contact", []))
        force = iter(views.get("raw_skin_force", []))
        skin = [si.skin for si in inputs.segments] if inputs is not None else []
        self.raw_skin_contact: list[FloatArray | None] = [next(contact) if k else None
                                                          for k in skin]
        self.raw_skin_force: list[FloatArray | None] = [next(force) if k else None
                                                        for k in skin]
