"""rerun recording of the service: the one place that sets rerun up for the running service
(rerun-sdk 0.41, pinned; an offline replay's comparison file is `recording_compare`'s).

Units: positions m (robot base frame), forces N (drawn at `force_scale` m per N), residuals in
the estimator's units, cycle times µs; the `loop_time` timeline is the loop's time in s.

Build, then run: `Recorder(...)` starts a writer process (:mod:`.recording_writer`) that opens
an explicit `rr.RecordingStream` (never the global one) with its sinks (an .rrd file per run by
default; optionally a spawned or connected viewer), sends the blueprint and logs static data
once; a long run's file is written in parts (``recording.part_s``), each by a writer process
of its own (:mod:`.recording_process`). `log_cycle` is called by the loop every cycle; it
keeps every `decimation`-th cycle by copying floats into a preallocated column block
(:mod:`.recording_layout`), and a forwarding
thread writes each full block to the writer process with one pipe write; the writer sends it
with `send_columns`. Events go to a text log the same way (`log_events`, from the event
writer's thread). The loop's process never calls into rerun after the build.
"""

from __future__ import annotations

import atexit
import contextlib
import dataclasses
import logging
import queue
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Sequence
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np

from crguard.supervisor.events import EventKind, LoggedEvent
from crguard.supervisor.recording_inputs import InputTap
from crguard.supervisor.recording_layout import (
    BACKBONE,
    CONTACT_FORCE,
    CYCLE_US,
    DISKS,
    EVENTS,
    FORCE,
    FORCE_HIGH,
    FORCE_LEVEL,
    FORCE_LOW,
    RESIDUAL,
    RESIDUALS,
    ROBOT,
    THRESHOLD,
    TIMELINE,
    Block,
    Camera,
    RecordingError,
    blueprint,
    side_camera,
)
from crguard.supervisor.recording_process import WriterProcess, part_path
from crguard.supervisor.recording_writer import WriterSpec
from crguard.supervisor.settings import RecordingSettings
from crguard.supervisor.snapshot import Frame, SnapshotLayout

__all__ = [
    "BACKBONE", "CONTACT_FORCE", "CYCLE_US", "DISKS", "EVENTS", "FORCE", "FORCE_HIGH",
    "FORCE_LEVEL", "FORCE_LOW", "RESIDUAL", "RESIDUALS", "ROBOT", "THRESHOLD", "TIMELINE",
    "Camera", "Recorder", "RecordingError", "blueprint", "default_path", "events_path_beside",
    "side_camera",
]

log = logging.getLogger(__name__)

_EVENT_LEVEL = {
    EventKind.STOP: "ERROR",
    EventKind.FAULT: "ERROR",
    EventKind.COMPLIANCE: "WARN",
    EventKind.CONTACT_ONSET: "WARN",
    EventKind.ACK_REFUSED: "WARN",
}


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



_STOP = object()
#: a recording in parts starts the next part's writer this long before the switch, s (its
#: start-up imports rerun: ~1-2 s on a busy 2-core machine)
PART_LEAD_S = 5.0
#: after a part's writer failed to start, the current part goes on this long before a retry, s
PART_RETRY_S = 30.0


class Recorder:
    """The service's rerun recording: build once, then `log_cycle` from the loop.

    Building starts the writer process (``python -m crguard.supervisor.recording``) and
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
        inputs: InputTap | None = None,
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
        #: the loop's raw inputs, recorded every cycle (None: not recorded)
        self.inputs = inputs
        raw = inputs.layout if inputs is not None else None
        self._blocks = [Block(layout, size, raw, self.decimation) for _ in range(2)]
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
        #: the most items the hand-off queue held at once (after a block's hand-over)
        self.peak = 0
        #: blocks the writer process reported written, once closed (None before)
        self.written_blocks: int | None = None
        self._closed = False
        self._spec = WriterSpec(settings, layout, self.path, self.recording_id, camera, size,
                                raw, self.decimation)
        self._writer = WriterProcess(self._spec, start_timeout_s)
        #: the recording's files, one per part (``recording.part_s``), oldest first
        self.paths: list[Path] = [self.path] if self.path is not None else []
        self._part_started = time.monotonic()
        self._next: WriterProcess | None = None  # the next part's writer, started ahead
        self._preparing: threading.Thread | None = None
        self._prepare_after = 0.0  # monotonic time of the next try after a failed start
        self._retiring: list[threading.Thread] = []  # finished parts' writers, finishing
        self._written_parts = 0  # blocks the finished parts' writers reported written
        self._queue: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._thread = threading.Thread(target=self._forward, name="crguard-recorder",
                                        daemon=True)
        self._thread.start()
        # a process that exits without close() still ends the writer (its footer written)
        atexit.register(self.close)

    @property
    def process(self) -> subprocess.Popen[bytes]:
        """The current part's writer process."""
        return self._writer.process

    # -- run ---------------------------------------------------------------------------------

    def log_cycle(self, t: float, frame: Frame) -> None:
        """Record `frame` at loop time `t` (s) if this is a decimated cycle, and this cycle's
        raw inputs if they are recorded; never blocks."""
        if self.inputs is not None:
            raw = self._blocks[self._active]
            self.inputs.capture(raw, frame.cycle, t)
            raw.n_raw += 1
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
                self._blocks[full].n = self._blocks[full].n_raw = 0
                return
            with self._free:
                if not self._free.wait_for(lambda: not self._busy[other], timeout=10.0):
                    log.error("recording sender stuck for 10 s; dropping a block")
                    self.dropped_blocks += 1
                    self._blocks[full].n = self._blocks[full].n_raw = 0
                    return
        self._busy[full] = True
        self._queue.put(self._block_items[full])
        self._active = other
        depth = self._queue.qsize()
        if depth > self.peak:
            self.peak = depth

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
        rerun calls (``send_columns``, Python-heavy, one per column) run in the writer process,
        so they never hold this process's GIL while the loop waits for it."""
        gone = False
        while True:
            item = self._queue.get()
            if item is _STOP:
                if not gone:
                    with contextlib.suppress(OSError):
                        self._writer.conn.send(("stop", None))
                return
            kind, arg = item
            if kind == "block" and self._next_part():
                gone = False  # a new part's writer: the recording goes on there
            conn = self._writer.conn
            try:
                if gone:
                    self.lost_messages += 1
                elif kind == "block":
                    conn.send(("block", (self._blocks[arg].n, self._blocks[arg].n_raw)))
                    conn.send_bytes(self._blocks[arg].buffer)
                else:
                    conn.send(item)
            except OSError:
                gone = True
                self.lost_messages += 1
                log.error("the recording writer process is gone (exit code %s); the rest of "
                          "this part is not recorded", self.process.poll())
            finally:
                if kind == "block":
                    self._blocks[arg].n = self._blocks[arg].n_raw = 0
                    with self._free:
                        self._busy[arg] = False
                        self._free.notify_all()

    def _next_part(self) -> bool:
        """At a block boundary, for a recording in parts: start the next part's writer
        ``PART_LEAD_S`` ahead (on a thread: it imports rerun), and switch to it once the
        current part is ``part_s`` old. True: switched."""
        part_s = self.settings.part_s
        if part_s is None or not self.paths:
            return False
        now = time.monotonic()
        age = now - self._part_started
        if self._next is None:
            idle = self._preparing is None or not self._preparing.is_alive()
            if age >= part_s - PART_LEAD_S and idle and now >= self._prepare_after:
                self._preparing = threading.Thread(
                    target=self._prepare, args=(len(self.paths) + 1,),
                    name="crguard-recorder-part", daemon=True)
                self._preparing.start()
            return False
        if age < part_s:
            return False
        old, self._writer, self._next = self._writer, self._next, None
        if self._writer.path is not None:
            self.paths.append(self._writer.path)
        self._part_started = now
        with contextlib.suppress(OSError):
            old.conn.send(("stop", None))
        retire = threading.Thread(target=self._retire, args=(old,), name="crguard-recorder-end",
                                  daemon=True)
        retire.start()
        self._retiring.append(retire)
        return True

    def _prepare(self, k: int) -> None:
        """Start part ``k``'s writer: the same recording id and blueprint, its own file; a
        viewer this recording spawned is connected to, not spawned again."""
        assert self.path is not None
        settings = self.settings
        if settings.spawn:
            settings = settings.model_copy(update={"spawn": False, "connect": settings.connect
                                                   or f"rerun+http://127.0.0.1:"
                                                   f"{settings.spawn_port}/proxy"})
        spec = dataclasses.replace(self._spec, settings=settings, path=part_path(self.path, k))
        try:
            writer = WriterProcess(spec, 60.0)
        except RecordingError as exc:
            log.error("cannot start the recording's part %d (%s); the current part goes on, "
                      "next try in %.0f s", k, exc, PART_RETRY_S)
            self._prepare_after = time.monotonic() + PART_RETRY_S
            return
        if self._closed:  # closed meanwhile: the part was never used
            writer.finish(5.0)
            if writer.path is not None:
                writer.path.unlink(missing_ok=True)
            return
        self._next = writer

    def _retire(self, writer: WriterProcess) -> None:
        written = writer.finish(10.0, send_stop=False)
        with self._free:
            self._written_parts += written or 0

    def queued(self) -> int:
        """Blocks and event batches handed over and not yet sent to the writer process."""
        return self._queue.qsize()

    def peak_depth(self) -> int:
        """The most items the hand-off queue held at once."""
        return self.peak

    def health_reason(self) -> str | None:
        """Why the recording is not being written (None: it is, or it was closed): the
        current part's writer process has exited before :meth:`close`."""
        if self._closed:
            return None
        code = self.process.poll()
        if code is None:
            return None
        until = ("until the next part's writer takes over (recording.part_s)"
                 if self.settings.part_s is not None and self.paths else "for the rest of the run")
        return (f"the recording writer process has exited (code {code}): nothing is recorded "
                f"{until}; {self.lost_messages} blocks and event batches lost so far")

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
        if (b.n or b.n_raw) and not self._busy[self._active]:
            self._busy[self._active] = True
            self._queue.put(self._block_items[self._active])
        self._queue.put(_STOP)
        self._thread.join(max(0.0, deadline - time.monotonic()))
        if self._thread.is_alive():
            log.error("the recording forwarder did not stop within %.1f s", timeout)
        written = self._writer.finish(max(0.0, deadline - time.monotonic()), send_stop=False)
        if self._preparing is not None:
            self._preparing.join(max(0.0, deadline - time.monotonic()))
        unused, self._next = self._next, None
        if unused is not None:  # started ahead for a part that never came
            unused.finish(5.0)
            if unused.path is not None:
                unused.path.unlink(missing_ok=True)
        for retire in self._retiring:
            retire.join(max(0.0, deadline - time.monotonic()))
        self.written_blocks = None if written is None else written + self._written_parts

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


if __name__ == "__main__":
    # the writer process (started by Recorder): its code and the pickled spec's class come
    # from the package module crguard.supervisor.recording_writer
    from crguard.supervisor.recording_writer import writer_main

    writer_main(int(sys.argv[1]))
