"""rerun recording of the service: the one place that sets rerun up (rerun-sdk 0.41, pinned).

Units: positions m (robot base frame), forces N (drawn at `force_scale` m per N), residuals in
the estimator's units, cycle times µs; the `loop_time` timeline is the loop's time in s.

Build, then run: `Recorder(...)` opens an explicit `rr.RecordingStream` (never the global one)
with its sinks (an .rrd file per run by default; optionally a spawned or connected viewer),
sends the blueprint and logs static data once. `log_cycle` is called by the loop every cycle;
it keeps every `decimation`-th cycle by copying floats into a preallocated column block, and a
background thread sends full blocks with `send_columns`, so the loop never calls into rerun.
Events go to a text log from the event writer's thread (`log_events`).
"""

from __future__ import annotations

import logging
import queue
import threading
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from crguard.supervisor.events import EventKind, LoggedEvent
from crguard.supervisor.settings import RecordingSettings
from crguard.supervisor.snapshot import FloatArray, Frame, SnapshotLayout

log = logging.getLogger(__name__)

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

_SEGMENT_COLOURS = ((66, 135, 245), (245, 166, 35), (80, 200, 120), (200, 80, 200))
_CONTACT_COLOUR = (230, 40, 40)
_EVENT_LEVEL = {
    EventKind.STOP: "ERROR",
    EventKind.FAULT: "ERROR",
    EventKind.COMPLIANCE: "WARN",
    EventKind.CONTACT_ONSET: "WARN",
    EventKind.ACK_REFUSED: "WARN",
}


class RecordingError(RuntimeError):
    """The recording could not be set up."""


def default_path(settings: RecordingSettings, now: datetime | None = None) -> Path:
    """`settings.path`, or `<directory>/crguard-<UTC timestamp>.rrd` for this run."""
    if settings.path is not None:
        return settings.path
    now = now or datetime.now(timezone.utc)
    return settings.directory / f"crguard-{now.strftime('%Y%m%dT%H%M%SZ')}.rrd"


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


class _Block:
    """Preallocated columns for `n` decimated samples of every entity."""

    def __init__(self, layout: SnapshotLayout, n: int) -> None:
        self.n = 0
        self.t: FloatArray = np.zeros(n)
        self.cycle_us: FloatArray = np.zeros(n)
        self.backbone = [np.zeros((n, s.n_points, 3)) for s in layout.segments]
        self.disks = [np.zeros((n, s.n_disks, 3)) for s in layout.segments]
        self.origin = [np.zeros((n, 3)) for _ in layout.segments]
        self.vector = [np.zeros((n, 3)) for _ in layout.segments]
        self.detected = [np.zeros(n, dtype=np.int64) for _ in layout.segments]
        self.residual = [np.zeros((n, s.n_residual)) for s in layout.segments]
        self.threshold = [np.zeros((n, s.n_residual)) for s in layout.segments]
        self.level = [np.zeros((n, 3)) for _ in layout.segments]  # level, low, high


_STOP = object()


class Recorder:
    """The service's rerun recording: build once, then `log_cycle` from the loop."""

    def __init__(
        self,
        settings: RecordingSettings,
        layout: SnapshotLayout,
        *,
        force_scale: float = 0.01,
        recording_id: str | None = None,
        camera: Camera | None = None,
    ) -> None:
        if not settings.enabled:
            raise RecordingError("recording is disabled in the settings; build no Recorder")
        self.settings = settings
        self.layout = layout
        self.force_scale = float(force_scale)
        self.decimation = settings.decimation
        self.path: Path | None = default_path(settings) if settings.save else None
        self.recording_id = recording_id or str(uuid.uuid4())
        self.rec = rr.RecordingStream(settings.application_id, recording_id=self.recording_id)
        self._blueprint = blueprint(layout, camera)
        self._open_sinks()
        self._log_static()
        size = settings.block_samples
        self._blocks = [_Block(layout, size), _Block(layout, size)]
        self._active = 0
        self._busy = [False, False]
        self._free = threading.Condition()
        self._count = 0
        self.samples = 0
        self.dropped_blocks = 0
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._run, name="crguard-recorder", daemon=True)
        self._thread.start()
        self._closed = False

    # -- build -------------------------------------------------------------------------------

    def _open_sinks(self) -> None:
        sinks: list[Any] = []
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(self.path)))
        url = self.settings.connect
        if self.settings.spawn:
            port = self.settings.spawn_port
            self.rec.spawn(port=port, connect=False)
            url = url or f"rerun+http://127.0.0.1:{port}/proxy"
        if url:
            sinks.append(rr.GrpcSink(url))
        if not sinks:
            raise RecordingError("no recording sink: enable save, spawn or connect")
        try:
            self.rec.set_sinks(*sinks, default_blueprint=self._blueprint)
        except Exception as exc:
            raise RecordingError(f"cannot open the recording sinks: {exc}") from exc

    def _log_static(self) -> None:
        rec = self.rec
        rec.log(ROBOT, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        for k, seg in enumerate(self.layout.segments):
            colour = _SEGMENT_COLOURS[k % len(_SEGMENT_COLOURS)]
            name = seg.name
            for i in range(seg.n_residual):
                rec.log(
                    RESIDUAL.format(segment=name, i=i),
                    rr.SeriesLines(colors=[colour], names=[f"r{i}"], widths=[1.5]),
                    static=True,
                )
                rec.log(
                    THRESHOLD.format(segment=name, i=i),
                    rr.SeriesLines(colors=[(150, 150, 150)], names=[f"threshold{i}"], widths=[1.0]),
                    static=True,
                )
            rec.log(
                FORCE_LEVEL.format(segment=name),
                rr.SeriesLines(colors=[colour], names=[f"{name} level"]),
                static=True,
            )
            rec.log(
                FORCE_LOW.format(segment=name),
                rr.SeriesLines(colors=[(240, 200, 0)], names=[f"{name} low"]),
                static=True,
            )
            rec.log(
                FORCE_HIGH.format(segment=name),
                rr.SeriesLines(colors=[_CONTACT_COLOUR], names=[f"{name} high"]),
                static=True,
            )
            # Colours and radii are static; the geometry itself is sent per sample.
            rec.log(
                BACKBONE.format(segment=name),
                rr.LineStrips3D.from_fields(colors=[colour], radii=[0.004]),
                static=True,
            )
            rec.log(
                DISKS.format(segment=name),
                rr.Points3D.from_fields(colors=[colour], radii=[0.012]),
                static=True,
            )
            rec.log(
                CONTACT_FORCE.format(segment=name),
                rr.Arrows3D.from_fields(colors=[_CONTACT_COLOUR], radii=[0.003]),
                static=True,
            )
        rec.log(CYCLE_US, rr.SeriesLines(names=["cycle compute (µs)"]), static=True)
        # Not static: a static text would shadow every later event on the same entity.
        rec.set_time(TIMELINE, duration=0.0)
        rec.log(EVENTS, rr.TextLog(f"recording {self.recording_id} started", level="INFO"))

    # -- run ---------------------------------------------------------------------------------

    def log_cycle(self, t: float, frame: Frame) -> None:
        """Record `frame` at loop time `t` (s) if this is a decimated cycle; never blocks."""
        c = self._count + 1
        if c < self.decimation:
            self._count = c
            return
        self._count = 0
        b = self._blocks[self._active]
        j = b.n
        b.t[j] = t
        b.cycle_us[j] = frame.cycle_us
        scale = self.force_scale
        for k, s in enumerate(frame.segments):
            b.backbone[k][j] = s.backbone
            b.disks[k][j] = s.disks
            if s.detected:
                b.detected[k][j] = 1
                v = b.vector[k][j]
                np.multiply(s.wrench[:3], scale, out=v)
                np.subtract(s.contact_point, v, out=b.origin[k][j])
            else:
                b.detected[k][j] = 0
            b.residual[k][j] = s.residual
            b.threshold[k][j] = s.residual_threshold
            lv = b.level[k][j]
            lv[0] = s.level
            lv[1] = s.low
            lv[2] = s.high
        b.n = j + 1
        self.samples += 1
        if b.n == b.t.shape[0]:
            self._hand_over()

    def _hand_over(self) -> None:
        full = self._active
        other = 1 - full
        if self._busy[other]:
            if self.settings.drop_when_behind:
                # The sender is behind: drop this block rather than make the loop wait.
                self.dropped_blocks += 1
                self._blocks[full].n = 0
                return
            with self._free:
                if not self._free.wait_for(lambda: not self._busy[other], timeout=10.0):
                    log.error("recording sender stuck for 10 s; dropping a block")
                    self.dropped_blocks += 1
                    self._blocks[full].n = 0
                    return
        self._busy[full] = True
        self._queue.put(full)
        self._active = other

    def log_events(self, events: Sequence[LoggedEvent]) -> None:
        """Text-log committed events at their loop time (an EventWriter listener)."""
        for e in events:
            self.rec.set_time(TIMELINE, duration=e.t)
            where = f"[{e.segment}] " if e.segment else ""
            self.rec.log(
                EVENTS,
                rr.TextLog(f"#{e.id} {where}{e.message}", level=_EVENT_LEVEL.get(e.kind, "INFO")),
            )

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            try:
                self._send(self._blocks[item])
            except Exception:
                log.exception("sending a recording block failed")
            finally:
                self._blocks[item].n = 0
                with self._free:
                    self._busy[item] = False
                    self._free.notify_all()

    def _send(self, b: _Block) -> None:
        n = b.n
        if n == 0:
            return
        rec = self.rec
        times = [rr.TimeColumn(TIMELINE, duration=b.t[:n].copy())]
        rec.send_columns(
            CYCLE_US, indexes=times, columns=rr.Scalars.columns(scalars=b.cycle_us[:n])
        )
        for k, seg in enumerate(self.layout.segments):
            name = seg.name
            rec.send_columns(
                BACKBONE.format(segment=name),
                indexes=times,
                columns=rr.LineStrips3D.columns(strips=list(b.backbone[k][:n])).partition(
                    np.ones(n, dtype=np.int64)
                ),
            )
            rec.send_columns(
                DISKS.format(segment=name),
                indexes=times,
                columns=rr.Points3D.columns(
                    positions=b.disks[k][:n].reshape(n * seg.n_disks, 3)
                ).partition(np.full(n, seg.n_disks, dtype=np.int64)),
            )
            mask = b.detected[k][:n].astype(bool)
            rec.send_columns(
                CONTACT_FORCE.format(segment=name),
                indexes=times,
                columns=rr.Arrows3D.columns(
                    origins=b.origin[k][:n][mask],
                    vectors=b.vector[k][:n][mask],
                ).partition(b.detected[k][:n]),
            )
            for i in range(seg.n_residual):
                rec.send_columns(
                    RESIDUAL.format(segment=name, i=i),
                    indexes=times,
                    columns=rr.Scalars.columns(scalars=b.residual[k][:n, i]),
                )
                rec.send_columns(
                    THRESHOLD.format(segment=name, i=i),
                    indexes=times,
                    columns=rr.Scalars.columns(scalars=b.threshold[k][:n, i]),
                )
            lv = b.level[k][:n]
            for path, col in ((FORCE_LEVEL, 0), (FORCE_LOW, 1), (FORCE_HIGH, 2)):
                rec.send_columns(
                    path.format(segment=name),
                    indexes=times,
                    columns=rr.Scalars.columns(scalars=lv[:, col]),
                )

    # -- lifecycle ---------------------------------------------------------------------------

    def close(self, timeout: float = 10.0) -> None:
        """Send the partial block, stop the sender, flush and finish the .rrd (its footer)."""
        if self._closed:
            return
        self._closed = True
        deadline = time.monotonic() + timeout
        b = self._blocks[self._active]
        if b.n and not self._busy[self._active]:
            self._busy[self._active] = True
            self._queue.put(self._active)
        self._queue.put(_STOP)
        self._thread.join(max(0.0, deadline - time.monotonic()))
        if self._thread.is_alive():
            log.error("the recording sender did not stop within %.1f s", timeout)
        self.rec.flush(timeout_sec=max(0.1, deadline - time.monotonic()))
        self.rec.disconnect()

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
