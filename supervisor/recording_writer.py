"""The writer process of the service's rerun recording: it opens an explicit
`rr.RecordingStream` (never the global one) with its sinks, sends the blueprint and logs static
data once, then sends each block of samples the loop's process writes to it with
`send_columns`, and event texts as a text log.

Why a process: rerun's Python side spends several cycles' worth of interpreter time per block
(one `send_columns` per entity column). On a thread of the loop's process it held the GIL while
the loop waited for it, and the loop's p99 cycle time grew well past that of a run with the
sends replaced by a sleep (benchmarks/bench_service.py; docs/performance.md, "The service
loop", has the figures).
"""

from __future__ import annotations

import contextlib
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr

from crguard.configs.process_env import become_helper_process
from crguard.drivers.playback import (
    INPUTS,
    LAYOUT_COMPONENT,
    LOOP_INPUTS,
    READINGS,
    SENSOR_TIME,
    SKIN_CONTACT,
    SKIN_FORCE,
    TORQUES,
    InputLayout,
)
from crguard.supervisor.recording_layout import (
    BACKBONE,
    CONTACT_COLOUR,
    CONTACT_FORCE,
    CYCLE_US,
    DISKS,
    EVENTS,
    FORCE_HIGH,
    FORCE_LEVEL,
    FORCE_LOW,
    RESIDUAL,
    ROBOT,
    SEGMENT_COLOURS,
    THRESHOLD,
    TIMELINE,
    Block,
    Camera,
    RecordingError,
    blueprint,
)
from crguard.supervisor.settings import RecordingSettings
from crguard.supervisor.snapshot import SnapshotLayout

#: the recording's logger, one for both processes
log = logging.getLogger("crguard.supervisor.recording")


@dataclass(frozen=True)
class WriterSpec:
    """What the writer process needs to open the recording (pickled to it at start)."""

    settings: RecordingSettings
    layout: SnapshotLayout
    path: Path | None
    recording_id: str
    camera: Camera | None
    block_samples: int
    inputs: InputLayout | None = None  # the loop's raw inputs' layout (None: not recorded)
    decimation: int = 1  # cycles per decimated sample (a block's raw rows: size × this)


class Writer:
    """The rerun side, in the writer process: the stream, its sinks, blueprint and static
    data; then blocks of samples and event texts as they come."""

    def __init__(self, spec: WriterSpec) -> None:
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
            colour = SEGMENT_COLOURS[k % len(SEGMENT_COLOURS)]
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
                rr.SeriesLines(colors=[CONTACT_COLOUR], names=[f"{name} high"]),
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
                rr.Arrows3D.from_fields(colors=[CONTACT_COLOUR], radii=[0.003]),
                static=True,
            )
        rec.log(CYCLE_US, rr.SeriesLines(names=["cycle compute (µs)"]), static=True)
        if self.spec.inputs is not None:
            layout: dict[str, Any] = {LAYOUT_COMPONENT: self.spec.inputs.to_json()}
            rec.log(INPUTS, rr.AnyValues(**layout), static=True)
        # Not static: a static text would shadow every later event on the same entity.
        rec.set_time(TIMELINE, duration=0.0)
        rec.log(EVENTS, rr.TextLog(f"recording {self.spec.recording_id} started", level="INFO"))

    def log_events(self, events: Sequence[tuple[float, str, str]]) -> None:
        """``(loop time s, text, level)`` of committed events, as a text log."""
        for t, text, level in events:
            self.rec.set_time(TIMELINE, duration=t)
            self.rec.log(EVENTS, rr.TextLog(text, level=level))

    def send_inputs(self, b: Block, m: int) -> None:
        """Send the first ``m`` raw-input rows of ``b`` (one per cycle), one ``send_columns``
        per entity (crguard.drivers.playback names them)."""
        if m == 0 or b.raw_loop is None or self.spec.inputs is None:
            return
        rec = self.rec
        times = [rr.TimeColumn(TIMELINE, duration=b.raw_loop[:m, 1].copy())]
        rec.send_columns(LOOP_INPUTS, indexes=times,
                         columns=rr.Scalars.columns(scalars=b.raw_loop[:m].copy()))
        for k, seg in enumerate(self.spec.inputs.segments):
            columns = [(READINGS, b.raw_readings[k]), (TORQUES, b.raw_torques[k]),
                       (SENSOR_TIME, b.raw_sensor_time[k]), (SKIN_CONTACT, b.raw_skin_contact[k]),
                       (SKIN_FORCE, b.raw_skin_force[k])]
            for path, values in columns:
                if values is not None:
                    rec.send_columns(path.format(segment=seg.name), indexes=times,
                                     columns=rr.Scalars.columns(scalars=values[:m].copy()))

    def send(self, b: Block, n: int, m: int = 0) -> None:
        """Send the first ``n`` samples of ``b`` with one ``send_columns`` per entity, and its
        first ``m`` raw-input rows."""
        self.send_inputs(b, m)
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


def writer_main(fd: int) -> None:
    """The writer process on socket ``fd``: read the spec, open the recording, report ready
    (or why not), then log what the loop's process sends until it says stop or goes away (its
    end of the socket closes)."""
    # signals ignored: it ends when its parent closes the recording, so the file is finished
    become_helper_process("crguard-recorder")
    conn = Connection(fd)
    try:
        spec: WriterSpec = conn.recv()
        writer = Writer(spec)
    except Exception as exc:  # the reason goes to the build, which raises RecordingError
        with contextlib.suppress(OSError):
            conn.send(("error", f"{type(exc).__name__}: {exc}"))
        return
    conn.send(("ready", None))
    block = Block(spec.layout, spec.block_samples, spec.inputs, spec.decimation)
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
                    writer.send(block, *arg)
                    blocks += 1
                elif kind == "events":
                    writer.log_events(arg)
            except Exception:
                log.exception("writing to the recording failed")
    finally:
        writer.close()
        with contextlib.suppress(OSError):
            conn.send(("closed", blocks))
