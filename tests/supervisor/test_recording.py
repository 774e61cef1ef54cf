"""rerun recording round trip: write an .rrd, read it back with rerun's own reader."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from crguard.configs.process_env import HELPER_PROCESS_NICE
from crguard.supervisor import recording as rec_mod
from crguard.supervisor.recording import (
    Recorder,
    RecordingError,
    blueprint,
    default_path,
    side_camera,
)
from crguard.supervisor.settings import RecordingSettings

from .conftest import SEGMENTS, Rig


def read_chunks(path: Path) -> dict[str, list[Any]]:
    """entity path → record batches of its chunks (rerun's reader, no footer shortcuts)."""
    store = RrdReader(path).store()
    out: dict[str, list[Any]] = {}
    for chunk in store.stream():
        out.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    return out


def column(batches: list[Any], name: str) -> list[Any]:
    values: list[Any] = []
    for b in batches:
        if name in b.schema.names:
            values += b.column(name).to_pylist()
    return values


def test_rrd_round_trip_has_entities_and_a_contact_arrow(rig: Rig, tmp_path: Path) -> None:
    path = tmp_path / "run.rrd"
    settings = RecordingSettings(path=path, decimation=10, block_samples=8, drop_when_behind=False)
    recorder = Recorder(settings, rig.layout, force_scale=0.01)
    rig.service.writer.add_listener(recorder.log_events)
    try:
        rig.cycle(100)
        rig.levels[1] = 20.0  # contact on the distal segment
        for _ in range(200):
            rig.cycle()
            recorder.log_cycle(rig.t, rig.buffer._frames[(rig.buffer.published - 1) % 2])
        assert rig.service.writer.flush(5.0)
    finally:
        recorder.close()
    assert recorder.samples == 20 and recorder.dropped_blocks == 0

    chunks = read_chunks(path)
    for seg in SEGMENTS:
        for tmpl in (rec_mod.BACKBONE, rec_mod.DISKS, rec_mod.CONTACT_FORCE):
            assert "/" + tmpl.format(segment=seg) in chunks
        for i in range(6):
            assert "/" + rec_mod.RESIDUAL.format(segment=seg, i=i) in chunks
            assert "/" + rec_mod.THRESHOLD.format(segment=seg, i=i) in chunks
    assert "/" + rec_mod.CYCLE_US in chunks and "/" + rec_mod.EVENTS in chunks

    arrows = column(chunks["/robot/distal/contact/force"], "Arrows3D:vectors")
    drawn = [a for a in arrows if a]
    assert drawn, "no contact arrow recorded"
    # 20 N along x at 0.01 m/N, ending at the contact point (0, 0, 0.2).
    assert np.allclose(drawn[-1][0], [0.2, 0.0, 0.0])
    origins = [o for o in column(chunks["/robot/distal/contact/force"], "Arrows3D:origins") if o]
    assert np.allclose(origins[-1][0], [-0.2, 0.0, 0.2])
    assert not [a for a in column(chunks["/robot/proximal/contact/force"], "Arrows3D:vectors") if a]
    strips = column(chunks["/robot/distal/backbone"], "LineStrips3D:strips")
    assert len([s for s in strips if s]) == 20
    assert not [b for b in chunks["/events"] if "loop_time" not in b.schema.names], (
        "static event text would shadow the event log"
    )
    texts = column(chunks["/events"], "TextLog:text")
    assert any("distal: stop" in t for row in texts if row for t in row)
    thresholds = column(chunks["/residuals/distal/threshold0"], "Scalars:scalars")
    assert [v for v in thresholds if v] and all(v == [0.5] for v in thresholds if v)


def test_a_long_recording_is_written_in_parts_by_a_process_each(rig: Rig, tmp_path: Path
                                                                ) -> None:
    """``recording.part_s``: each part is a file of its own written by a writer process of its
    own (rerun-sdk's memory grows with a process's writing); read together, the parts hold
    every sample exactly once, and the writers of finished parts have exited."""
    path = tmp_path / "long.rrd"
    recorder = Recorder(RecordingSettings(path=path, decimation=1, block_samples=10,
                                          drop_when_behind=False, part_s=2.0), rig.layout)
    processes = {recorder.process.pid: recorder.process}
    rig.cycle()
    frame = rig.buffer._frames[0]
    n = 0
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < 7.0:  # 500 samples a second, in blocks of 10
            for _ in range(10):
                recorder.log_cycle(n * 1e-3, frame)
                n += 1
            processes.setdefault(recorder.process.pid, recorder.process)
            time.sleep(0.02)
    finally:
        recorder.close()
    print(f"{len(recorder.paths)} parts in {time.monotonic() - t0:.1f} s, {n} samples")
    assert len(recorder.paths) >= 2, "no second part in 7 s of 2 s parts"
    assert recorder.paths[:2] == [path, tmp_path / "long.part2.rrd"]
    assert sorted(tmp_path.glob("*.rrd")) == sorted(recorder.paths)  # no unused part left
    assert len(processes) == len(recorder.paths)
    assert all(p.poll() == 0 for p in processes.values()), "a part's writer did not finish"
    times: list[int] = []  # loop time, ns
    for part in recorder.paths:
        batches = read_chunks(part)["/" + rec_mod.CYCLE_US]
        part_times = [v for b in batches if "loop_time" in b.schema.names
                      for v in b.column("loop_time").cast(pa.int64()).to_pylist()]
        assert part_times, f"{part.name} holds no sample"
        assert not times or min(part_times) > max(times), "parts overlap or are out of order"
        times += part_times
    assert len(times) == n and len(set(times)) == n
    assert recorder.written_blocks == n // 10 and recorder.dropped_blocks == 0


def test_default_path_and_blueprint(rig: Rig, tmp_path: Path) -> None:
    p = default_path(RecordingSettings(directory=tmp_path))
    assert p.parent == tmp_path and p.name.startswith("crguard-") and p.suffix == ".rrd"
    assert blueprint(rig.layout) is not None
    with pytest.raises(RecordingError):
        Recorder(RecordingSettings(enabled=False, path=tmp_path / "x.rrd"), rig.layout)


def test_side_camera_frames_the_straight_robot(rig: Rig) -> None:
    """A horizontal 0.6 m robot along +x: the eye looks at its middle from the side (−y) and
    above, far enough back to see both ends; a vertical robot is seen from the side too."""
    cam = side_camera((0.0, 0.0, 0.0), (1.0, 0.0, 0.0), 0.6)
    target, eye = np.array(cam.look_target), np.array(cam.position)
    assert abs(target[0] - 0.3) < 1e-9 and abs(target[1]) < 1e-9
    view = target - eye
    assert eye[1] < 0 and eye[2] > target[2]
    assert abs(view[0]) < 1e-9  # square to the robot's axis
    half_angle = np.degrees(np.arctan(0.3 / np.linalg.norm(view)))
    assert 10.0 < half_angle < 30.0  # both ends inside a normal field of view
    up = side_camera((0.1, 0.2, 0.0), (0.0, 0.0, 1.0), 0.5)
    assert np.isfinite(up.position).all() and abs(up.look_target[2] - 0.2) < 1e-9
    assert blueprint(rig.layout, cam) is not None


def test_the_loop_process_never_calls_rerun_after_the_build(
        rig: Rig, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Every rerun call of a running recording happens in the writer process: with rerun's
    logging calls broken in this process, 50 blocks still arrive whole in the file."""
    path = tmp_path / "w.rrd"
    recorder = Recorder(RecordingSettings(path=path, decimation=1, block_samples=10,
                                          drop_when_behind=False), rig.layout)
    assert recorder.process.pid != os.getpid() and recorder.process.poll() is None
    # below the loop under the normal scheduler (crguard.configs.process_env)
    assert (os.getpriority(os.PRIO_PROCESS, recorder.process.pid)
            == min(19, os.getpriority(os.PRIO_PROCESS, 0) + HELPER_PROCESS_NICE))

    def refused(*args: object, **kwargs: object) -> None:
        raise AssertionError("rerun called from the loop's process")

    for name in ("send_columns", "log", "set_time", "flush"):
        monkeypatch.setattr(rr.RecordingStream, name, refused)
    try:
        rig.cycle()
        frame = rig.buffer._frames[0]
        for i in range(500):
            recorder.log_cycle(i * 1e-3, frame)
    finally:
        recorder.close()
    monkeypatch.undo()
    assert recorder.written_blocks == 50 and recorder.dropped_blocks == 0
    assert recorder.process.returncode == 0
    times = column(read_chunks(path)["/" + rec_mod.CYCLE_US], "loop_time")
    assert len(times) == 500


def test_an_unopenable_sink_fails_the_build_with_the_reason(rig: Rig, tmp_path: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    with pytest.raises(RecordingError, match="cannot open the recording.*a-file"):
        Recorder(RecordingSettings(path=blocker / "run.rrd"), rig.layout)


WRITER_SCRIPT = """
import os, signal, sys, time
from crguard.supervisor.recording import Recorder
from crguard.configs.process_env import HELPER_PROCESS_NICE
from crguard.supervisor.settings import RecordingSettings
from crguard.supervisor.snapshot import SnapshotBuffer, layout_for

layout = layout_for(("proximal", "distal"), ("gmo", "gmo"))
buffer = SnapshotBuffer(layout)
frame = buffer.begin()
recorder = Recorder(RecordingSettings(path=sys.argv[1], decimation=1, block_samples=10,
                                      drop_when_behind=False), layout)
os.kill(recorder.process.pid, signal.SIGINT)  # a terminal's Ctrl-C reaches it too
os.kill(recorder.process.pid, signal.SIGTERM)
for i in range(300):
    recorder.log_cycle(i * 1e-3, frame)
while any(recorder._busy):
    time.sleep(0.01)
print(recorder.process.pid, flush=True)
os._exit(0)  # no close(), no atexit: the writer must notice by itself
"""


@pytest.mark.fault_injection
def test_the_writer_outlives_signals_and_finishes_the_file_when_the_loop_dies(
        tmp_path: Path) -> None:
    path = tmp_path / "orphan.rrd"
    out = subprocess.run([sys.executable, "-c", WRITER_SCRIPT, str(path)], capture_output=True,
                         text=True, timeout=120, check=True)
    writer_pid = int(out.stdout.split()[-1])
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline and Path(f"/proc/{writer_pid}").exists():
        time.sleep(0.05)
    assert not Path(f"/proc/{writer_pid}").exists(), "the orphaned writer did not exit"
    times = column(read_chunks(path)["/" + rec_mod.CYCLE_US], "loop_time")
    assert len(times) == 300  # every forwarded block, in a file rerun reads back


class _InputsIO:
    """The robot I/O calls the input tap makes: two sources, a skin on the second segment."""

    source_names = ("strings", "motors")

    def __init__(self) -> None:
        self.k = 0

    def has_skin(self, i: int) -> bool:
        return i == 1

    def sensor_time_s(self, i: int) -> float:
        return 10.0 + self.k * 1e-3 + i

    def read_skin(self, i: int, contact: np.ndarray, force_n: np.ndarray) -> None:
        contact[...] = False
        contact[self.k % len(contact)] = True
        force_n[...] = 0.5 * self.k


def test_every_cycles_raw_inputs_are_recorded_across_parts(rig: Rig, tmp_path: Path) -> None:
    """``recording.raw``: decimated samples every 3rd cycle, the raw inputs of every cycle,
    in parts; read back (crguard.drivers.playback) each cycle is there once with its values."""
    from types import SimpleNamespace

    from crguard.drivers.playback import read_inputs
    from crguard.drivers.robot_io import SegmentChannels
    from crguard.supervisor.recording_inputs import InputTap

    z, tau, ages = np.zeros((2, 6)), np.zeros((2, 2)), np.zeros(2)
    io, loop = _InputsIO(), SimpleNamespace(last_overrun=False)
    channels = [SegmentChannels(s, 4, 6) for s in SEGMENTS]
    tap = InputTap(z, tau, ages, io, loop, channels, 1000.0)  # type: ignore[arg-type]
    path = tmp_path / "raw.rrd"
    recorder = Recorder(RecordingSettings(path=path, decimation=3, block_samples=10,
                                          drop_when_behind=False, part_s=2.0), rig.layout,
                        inputs=tap)
    rig.cycle()
    frame = rig.buffer._frames[0]
    n = 0
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < 5.0 or len(recorder.paths) < 2:
            for _ in range(30):
                io.k = n
                z[:] = n + np.arange(12).reshape(2, 6)
                tau[:] = (n * 1e-3, -n * 1e-3)
                ages[:] = (n * 1e-4, 2e-3)
                loop.last_overrun = n % 7 == 0
                frame.cycle = n
                recorder.log_cycle(n * 1e-3, frame)
                n += 1
            time.sleep(0.02)
            assert time.monotonic() - t0 < 30.0, "no second part"
        n_partial = 13  # cycles after the last full block: a partial block, sent at close
        for _ in range(n_partial):
            frame.cycle = n
            io.k = n
            z[:] = n + np.arange(12).reshape(2, 6)
            recorder.log_cycle(n * 1e-3, frame)
            n += 1
    finally:
        recorder.close()
    assert len(recorder.paths) >= 2 and recorder.dropped_blocks == 0
    got = read_inputs(path)
    assert (got.cycles == np.arange(n)).all(), "every cycle once, in order, across the parts"
    k = np.arange(n)
    assert np.array_equal(got.t, k * 1e-3)
    assert np.array_equal(got.readings[0], k[:, None] + np.arange(6))
    assert np.array_equal(got.readings[1], k[:, None] + np.arange(6, 12))
    assert np.array_equal(got.sensor_time[1], 11.0 + k * 1e-3)
    m = n - n_partial  # the rows before the partial block had all their values set
    assert np.array_equal(got.loop[:m, 3], (k[:m] % 7 == 0).astype(float))
    assert np.array_equal(got.loop[:m, 2], np.maximum(k[:m] * 1e-4, 2e-3))
    assert got.skin_contact[0] is None and got.skin_contact[1] is not None
    assert got.skin_force[1] is not None
    assert np.array_equal(got.skin_force[1][:, 0], 0.5 * k)
    assert np.array_equal(got.skin_contact[1].argmax(axis=1), k % 6)
    assert [s.skin for s in got.layout.segments] == [False, True]
