"""rerun recording of the service: the one place that sets rerun up (rerun-sdk 0.41, pinned).

Units: positions m (robot base frame), forces N (drawn at `force_scale` m per N), residuals in
the estimator's units, cycle times µs; the `loop_time` timeline is the loop's time in s.

Build, then run: `Recorder(...)` starts a writer process that opens an explicit
`rr.RecordingStream` (never the global one) with its sinks (an .rrd file per run by default;
optionally a spawned or connected viewer), sends the blueprint and logs static data once.
`log_cycle` is called by the loop every cycle; it keeps every `decimation`-th cycle by copying
floats into a preallocated column block, and a forwarding thread writes each full block to the
writer process with one pipe write; the writer sends it with `send_columns`. Events go to a text
log the same way (`log_events`, from the event writer's thread). The loop's process never calls
into rerun after the build.

Why a process: rerun's Python side spends ~4 ms of interpreter time per block (37 entity
columns, measured). On a thread of the loop's process it held the GIL in 0.5 ms slices while
the loop waited for it: at 1 kHz the loop's p99 cycle was 2.3-2.4 ms with the sends and
1.4 ms with them replaced by a sleep (benchmarks/bench_service.py, README).
"""

from __future__ import annotations

import atexit
import contextlib
import logging
import queue
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timezone
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import rerun as rr
import rerun.blueprint as rrb

from crguard.supervisor.events import EventKind, LoggedEvent
from crguard.supervisor.process_env import become_helper_process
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


def events_path_beside(recording: Path) -> Path:
    """A new event log for the run that writes `recording`: `<name>.events.sqlite3` beside it,
    or `<name>-2.events.sqlite3`, … when a run of the same second (or an earlier run that wrote
    the same recording path) has one there already: runs never share a log by default."""
    path = recording.with_suffix(".events.sqlite3")
    k = 2
    while path.exists():
        path = recording.with_name(f"{recording.stem}-{k}.events.sqlite3")
        k += 1
    return path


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


def _block_fields(layout: SnapshotLayout, n: int) -> list[tuple[str, tuple[int, ...], Any]]:
    """(name, shape, dtype) of every column of an ``n``-sample block, in buffer order."""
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
    return fields


class _Block:
    """Columns for ``size`` decimated samples of every entity, all views into one contiguous
    byte buffer: the loop's process writes it to the writer process with one pipe write, and
    the writer receives it into a block of the same layout."""

    def __init__(self, layout: SnapshotLayout, size: int) -> None:
        self.n = 0
        fields = _block_fields(layout, size)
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


@dataclass(frozen=True)
class _WriterSpec:
    """What the writer process needs to open the recording (pickled to it at start)."""

    settings: RecordingSettings
    layout: SnapshotLayout
    path: Path | None
    recording_id: str
    camera: Camera | None
    block_samples: int


class _Writer:
    """The rerun side, in the writer process: the stream, its sinks, blueprint and static
    data; then blocks of samples and event texts as they come."""

    def __init__(self, spec: _WriterSpec) -> None:
        self.spec = spec
        self.rec = rr.RecordingStream(spec.settings.application_id,
                                      recording_id=spec.recording_id)
        self._blueprint = blueprint(spec.layout, spec.camera)
        self._open_sinks()
        self._log_static()

    def _open_sinks(self) -> None:
        sinks: list[Any] = []
        if self.spec.path is not None:
            self.spec.path.parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(self.spec.path)))
        url = self.spec.settings.connect
        if self.spec.settings.spawn:
            port = self.spec.settings.spawn_port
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
        for k, seg in enumerate(self.spec.layout.segments):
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
        rec.log(EVENTS, rr.TextLog(f"recording {self.spec.recording_id} started", level="INFO"))

    def log_events(self, events: Sequence[tuple[float, str, str]]) -> None:
        """``(loop time s, text, level)`` of committed events, as a text log."""
        for t, text, level in events:
            self.rec.set_time(TIMELINE, duration=t)
            self.rec.log(EVENTS, rr.TextLog(text, level=level))

    def send(self, b: _Block, n: int) -> None:
        """Send the first ``n`` samples of ``b`` with one ``send_columns`` per entity."""
        if n == 0:
            return
        rec = self.rec
        times = [rr.TimeColumn(TIMELINE, duration=b.t[:n].copy())]
        rec.send_columns(
            CYCLE_US, indexes=times, columns=rr.Scalars.columns(scalars=b.cycle_us[:n])
        )
        for k, seg in enumerate(self.spec.layout.segments):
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

    def close(self) -> None:
        """Flush every sink and finish the .rrd (its footer)."""
        self.rec.flush(timeout_sec=10.0)
        self.rec.disconnect()


def _writer_main(fd: int) -> None:
    """The writer process on socket ``fd``: read the spec, open the recording, report ready
    (or why not), then log what the loop's process sends until it says stop or goes away (its
    end of the socket closes)."""
    # signals ignored: it ends when its parent closes the recording, so the file is finished
    become_helper_process("crguard-recorder")
    conn = Connection(fd)
    try:
        spec: _WriterSpec = conn.recv()
        writer = _Writer(spec)
    except Exception as exc:  # the reason goes to the build, which raises RecordingError
        with contextlib.suppress(OSError):
            conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ready", None))
    block = _Block(spec.layout, spec.block_samples)
    blocks = 0
    try:
        while True:
            try:
                kind, arg = conn.recv()
                if kind == "block":
                    conn.recv_bytes_into(block.buffer)
            except (EOFError, OSError):
                log.error("the supervisor's process went away; finishing the recording")
                break
            if kind == "stop":
                break
            try:
                if kind == "block":
                    writer.send(block, arg)
                    blocks += 1
                elif kind == "events":
                    writer.log_events(arg)
            except Exception:
                log.exception("writing to the recording failed")
    finally:
        writer.close()
        with contextlib.suppress(OSError):
            conn.send(("closed", blocks))


_STOP = object()


class Recorder:
    """The service's rerun recording: build once, then `log_cycle` from the loop.

    Building starts the writer process (``python -m crguard.supervisor.recording``, ~0.6 s) and
    waits until it has opened the sinks; a sink that cannot open is a :class:`RecordingError`
    here, at build. ``start_timeout_s`` bounds that wait (a spawned viewer can be slow).
    """

    def __init__(
        self,
        settings: RecordingSettings,
        layout: SnapshotLayout,
        *,
        force_scale: float = 0.01,
        recording_id: str | None = None,
        camera: Camera | None = None,
        start_timeout_s: float = 60.0,
    ) -> None:
        if not settings.enabled:
            raise RecordingError("recording is disabled in the settings; build no Recorder")
        self.settings = settings
        self.layout = layout
        self.force_scale = float(force_scale)
        self.decimation = settings.decimation
        self.path: Path | None = default_path(settings) if settings.save else None
        self.recording_id = recording_id or str(uuid.uuid4())
        size = settings.block_samples
        self._blocks = [_Block(layout, size), _Block(layout, size)]
        self._active = 0
        #: the forwarder's message for each full block, built once (the loop allocates nothing)
        self._block_items = (("block", 0), ("block", 1))
        self._busy = [False, False]
        self._free = threading.Condition()
        self._count = 0
        self.samples = 0
        self.dropped_blocks = 0
        #: blocks or event batches the writer process could not be sent (it had gone)
        self.lost_messages = 0
        #: blocks the writer process reported written, once closed (None before)
        self.written_blocks: int | None = None
        self._closed = False
        # The writer is `python -m crguard.supervisor.recording FD`, not a multiprocessing
        # child: spawn would re-run the parent's main script, and fork is unsafe in a threaded
        # process. The spec goes over the socket as the first message.
        ours, theirs = socket.socketpair()
        try:
            self.process = subprocess.Popen(
                [sys.executable, "-m", "crguard.supervisor.recording", str(theirs.fileno())],
                pass_fds=(theirs.fileno(),), stdin=subprocess.DEVNULL)
        except OSError as exc:
            ours.close()
            raise RecordingError(f"cannot start the recording writer: {exc}") from exc
        finally:
            theirs.close()
        self._conn = Connection(ours.detach())
        self._conn.send(_WriterSpec(settings, layout, self.path, self.recording_id, camera,
                                    size))
        self._await_ready(start_timeout_s)
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._forward, name="crguard-recorder",
                                        daemon=True)
        self._thread.start()
        # a process that exits without close() still ends the writer (its footer written)
        atexit.register(self.close)

    def _await_ready(self, timeout_s: float) -> None:
        reason = f"it did not report ready within {timeout_s:.0f} s"
        try:
            if self._conn.poll(timeout_s):
                kind, message = self._conn.recv()
                if kind == "ready":
                    return
                reason = str(message)
        except (EOFError, OSError):
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.process.wait(5.0)
            reason = f"it exited with code {self.process.returncode} before opening the sinks"
        self._end_process(5.0)
        self._conn.close()
        raise RecordingError(f"cannot open the recording ({self.path or 'no file'}): {reason}")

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
        self._queue.put(self._block_items[full])
        self._active = other

    def log_events(self, events: Sequence[LoggedEvent]) -> None:
        """Text-log committed events at their loop time (an EventWriter listener)."""
        if self._closed:
            return
        items = [(e.t, f"#{e.id} {f'[{e.segment}] ' if e.segment else ''}{e.message}",
                  _EVENT_LEVEL.get(e.kind, "INFO")) for e in events]
        self._queue.put(("events", items))

    def _forward(self) -> None:
        """This process's side of the pipe: full blocks and event texts to the writer, in
        order. Python work here is a pickled tuple and one buffer write per block; the
        rerun calls (``send_columns``, ~4 ms of Python a block) run in the writer process,
        so they never hold this process's GIL while the loop waits for it."""
        conn = self._conn
        gone = False
        while True:
            item = self._queue.get()
            if item is _STOP:
                if not gone:
                    with contextlib.suppress(OSError):
                        conn.send(("stop", None))
                return
            kind, arg = item
            try:
                if gone:
                    self.lost_messages += 1
                elif kind == "block":
                    conn.send(("block", self._blocks[arg].n))
                    conn.send_bytes(self._blocks[arg].buffer)
                else:
                    conn.send(item)
            except OSError:
                gone = True
                self.lost_messages += 1
                log.error("the recording writer process is gone (exit code %s); the rest of "
                          "this run is not recorded", self.process.poll())
            finally:
                if kind == "block":
                    self._blocks[arg].n = 0
                    with self._free:
                        self._busy[arg] = False
                        self._free.notify_all()

    # -- lifecycle ---------------------------------------------------------------------------

    def close(self, timeout: float = 10.0) -> None:
        """Send the partial block, stop the writer and wait for it to flush and finish the
        .rrd (its footer)."""
        if self._closed:
            return
        self._closed = True
        atexit.unregister(self.close)
        deadline = time.monotonic() + timeout
        b = self._blocks[self._active]
        if b.n and not self._busy[self._active]:
            self._busy[self._active] = True
            self._queue.put(self._block_items[self._active])
        self._queue.put(_STOP)
        self._thread.join(max(0.0, deadline - time.monotonic()))
        if self._thread.is_alive():
            log.error("the recording forwarder did not stop within %.1f s", timeout)
        with contextlib.suppress(EOFError, OSError):  # a writer gone already: nothing to read
            while self._conn.poll(max(0.0, deadline - time.monotonic())):
                kind, arg = self._conn.recv()
                if kind == "closed":
                    self.written_blocks = int(arg)
                    break
        self._end_process(max(0.0, deadline - time.monotonic()))
        self._conn.close()

    def _end_process(self, timeout: float) -> None:
        try:
            self.process.wait(timeout)
        except subprocess.TimeoutExpired:
            log.error("the recording writer did not finish within %.1f s; killing it", timeout)
            self.process.kill()
            self.process.wait(5.0)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


if __name__ == "__main__":
    # the writer process (started by Recorder): its classes come from the package module, so
    # the pickled spec and this code agree
    from crguard.supervisor.recording import _writer_main as main

    main(int(sys.argv[1]))
