"""rerun recording round trip: write an .rrd, read it back with rerun's own reader."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from rerun.chunk import RrdReader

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



def test_log_cycle_is_cheap(rig: Rig, tmp_path: Path) -> None:
    import time

    recorder = Recorder(
        RecordingSettings(path=tmp_path / "c.rrd", decimation=1, block_samples=10_000), rig.layout
    )
    try:
        rig.cycle()
        frame = rig.buffer._frames[0]
        times = []
        for i in range(2000):
            t0 = time.perf_counter()
            recorder.log_cycle(i * 1e-3, frame)
            times.append(time.perf_counter() - t0)
    finally:
        recorder.close()
    assert float(np.percentile(times, 99)) < 200e-6  # µs-scale copy, no rerun call
