"""`crguard replay RUN.rrd`: a `crguard sim` recording replayed through the service's stages.

One simulated run (the shipped default scenario: the distal 4th-disk contact from 1.0 s of
physics time) is recorded with its raw inputs; the replay at the run's own settings must give
the recorded residuals, thresholds and force levels (to 1e-9) and the same policy events, and
with another observer gain other estimates, written beside the original in one .rrd that
rerun's reader opens.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import rerun as rr
from rerun.chunk import RrdReader

from crguard.configs import shipped
from crguard.drivers.playback import (
    INPUTS,
    LAYOUT_COMPONENT,
    LOOP_INPUTS,
    InputLayout,
    InputsError,
    SegmentInputs,
    read_inputs,
)
from crguard.supervisor.config import load_service_config
from crguard.supervisor.eventlog import EventLog
from crguard.supervisor.events import EventKind
from crguard.supervisor.recording_compare import recorded_scalars
from crguard.supervisor.replay_recording import replay_main

REPO = Path(__file__).resolve().parents[2]
SIM_CONFIG = REPO / "configs" / "service" / "sim.yaml"
DURATION_S = 3.0
#: the run's settings beside the shipped config (a loaded CI machine must not end the run on
#: an overrun or a starved simulated robot); the replay gets the same
SETTINGS = ["loop.rate_hz=200", "policy.overrun_streak=50", "policy.stale_limit_s=0.1"]
SEGMENTS = ("proximal", "distal")
N_RESIDUAL = 6


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    tmp = tmp_path_factory.mktemp("sim-run")
    rrd = tmp / "run.rrd"
    argv = [sys.executable, "-m", "crguard.supervisor", "sim", "--port", "0",
            "--recording", str(rrd), "--duration", str(DURATION_S),
            "--set", f"eventlog.path={tmp / 'run.events.sqlite3'}"]
    for s in SETTINGS:
        argv += ["--set", s]
    done = subprocess.run(argv, cwd=tmp, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    yield rrd


def _replay(run: Path, out: Path, *extra: str) -> list[str]:
    argv = [str(run), "--config", str(SIM_CONFIG), "--out", str(out), "--no-progress"]
    for s in SETTINGS:
        argv += ["--set", s]
    return argv + list(extra)


def _csv(path: Path) -> np.ndarray:
    return np.genfromtxt(path, delimiter=",", names=True)


def _at_recorded(rep: np.ndarray, rrd: Path, entity: str, column: str
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(recorded, replayed) values of one entity at the recorded (decimated) cycles."""
    t, recorded = recorded_scalars(rrd, entity)
    assert len(t) > 20, entity
    k = np.searchsorted(rep["t"], t - 1e-7)
    assert np.allclose(rep["t"][k], t, atol=1e-6), "the replay has a cycle at every sample"
    return recorded, rep[column][k]


def test_the_recording_holds_every_cycles_raw_inputs(run: Path) -> None:
    inputs = read_inputs(run)
    assert [s.name for s in inputs.layout.segments] == list(SEGMENTS)
    assert inputs.layout.rate_hz == 200.0
    assert (inputs.cycles == np.arange(len(inputs))).all()
    assert len(inputs) >= 0.8 * DURATION_S * 200  # every executed cycle (a loaded CI may skip)
    for readings in inputs.readings:
        assert readings.shape == (len(inputs), 6) and np.isfinite(readings).all()
        assert np.ptp(readings[:, :4], axis=0).max() > 0  # the strings moved (the contact)


def test_a_replay_at_the_recorded_settings_gives_the_recorded_estimates(
        run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "replay.csv"
    assert replay_main(_replay(run, out)) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    rep = _csv(out)
    assert summary["cycles"] == len(rep) == len(read_inputs(run))
    wrench = load_service_config(shipped("service", "sim.yaml")).service.estimators.wrench
    assert wrench.level_lead and wrench.level_lead_cap is not None
    cap = wrench.level_lead_cap
    worst = 0.0
    for seg in SEGMENTS:
        for i in range(N_RESIDUAL):
            for entity, column in ((f"residuals/{seg}/r{i}", f"{seg}_r{i}"),
                                   (f"residuals/{seg}/threshold{i}", f"{seg}_threshold{i}")):
                recorded, replayed = _at_recorded(rep, run, entity, column)
                worst = max(worst, float(np.max(np.abs(recorded - replayed))))
        recorded, replayed = _at_recorded(rep, run, f"force/{seg}/level", f"{seg}_level")
        worst = max(worst, float(np.max(np.abs(recorded - replayed))))
        # sim.yaml's STOP level: the led force, at least the level, at most the cap × the
        # level (estimators.wrench.level_lead_cap)
        level, stop = rep[f"{seg}_level"], rep[f"{seg}_stop_level"]
        judged = np.isfinite(level)
        assert judged.any()
        assert (stop[judged] >= level[judged]).all()
        assert (stop[judged] <= cap * level[judged] + 1e-12).all()
        if seg == "distal":  # the contact: the lead counted
            assert (stop[judged] > level[judged] + 0.1).any()
    assert worst <= 1e-9, worst
    # the same policy events at the same loop times
    with EventLog(run.with_name("run.events.sqlite3")) as log:
        original = [(e.kind, e.segment, round(e.t, 9)) for e in log.since(0, limit=1000)
                    if e.kind in (EventKind.CONTACT_ONSET, EventKind.STOP)]
    with EventLog(Path(summary["events_path"])) as log:
        replayed_events = [(e.kind, e.segment, round(e.t, 9)) for e in log.since(0, limit=1000)
                           if e.kind in (EventKind.CONTACT_ONSET, EventKind.STOP)]
    assert original and replayed_events == original
    assert summary["stop_disks"] == {"distal": 4}


def test_another_gain_gives_other_estimates_and_one_recording_with_both(
        run: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out, cmp = tmp_path / "gain40.csv", tmp_path / "compare.rrd"
    argv = _replay(run, out, "--set", "estimators.gmo.gain_per_s=40", "--recording", str(cmp))
    assert replay_main(argv) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    rep = _csv(out)
    recorded, replayed = _at_recorded(rep, run, "residuals/distal/r0", "distal_r0")
    assert np.max(np.abs(recorded - replayed)) > 1e-3 * np.max(np.abs(recorded))
    assert summary["stop_disks"] == {"distal": 4}  # the contact, still found at its disk
    entities: dict[str, int] = {}
    texts: list[str] = []
    for chunk in RrdReader(cmp).store().stream():
        if not chunk.is_static:  # rows on the timeline (the static styles left out)
            entities[chunk.entity_path] = entities.get(chunk.entity_path, 0) + chunk.num_rows
        if chunk.entity_path == "/replay/events":
            texts += [t for row in chunk.to_record_batch().column("TextLog:text").to_pylist()
                      if row for t in row]
    for seg in SEGMENTS:
        assert entities.get(f"/residuals/{seg}/r0", 0) > 20  # the original run
        assert entities.get(f"/replay/residuals/{seg}/r0", 0) == len(rep)  # the replay
        assert entities.get(f"/replay/force/{seg}/level", 0) == len(rep)
    assert "/robot/distal/backbone" in entities and f"/{LOOP_INPUTS}" in entities
    assert any("stop" in t for t in texts), texts
    replayed_t, replayed_r0 = recorded_scalars(cmp, "replay/residuals/distal/r0")
    assert np.array_equal(replayed_r0, rep["distal_r0"])


def _write_inputs(path: Path, cycles: np.ndarray) -> None:
    """A recording with the raw inputs' layout and ``inputs/loop`` rows at ``cycles``."""
    layout = InputLayout((SegmentInputs("distal", 6, 6, False),), ("strings.distal",), 200.0)
    rec = rr.RecordingStream("crguard-test")
    rec.set_sinks(rr.FileSink(str(path)))
    text: dict[str, Any] = {LAYOUT_COMPONENT: layout.to_json()}
    rec.log(INPUTS, rr.AnyValues(**text), static=True)
    t = cycles * 0.005
    rows = np.column_stack([cycles, t, np.zeros_like(t), np.zeros_like(t), np.zeros_like(t)])
    times = [rr.TimeColumn("loop_time", duration=t)]
    rec.send_columns(LOOP_INPUTS, indexes=times, columns=rr.Scalars.columns(scalars=rows))
    for name, width in (("readings", 6), ("torques", 2), ("sensor_time", 1)):
        rec.send_columns(f"inputs/distal/{name}", indexes=times,
                         columns=rr.Scalars.columns(scalars=np.zeros((len(t), width))))
    rec.flush()
    rec.disconnect()


def test_missing_cycles_are_refused_naming_the_gap(tmp_path: Path) -> None:
    whole = tmp_path / "whole.rrd"
    _write_inputs(whole, np.arange(40.0))
    assert len(read_inputs(whole)) == 40
    gap = tmp_path / "gap.rrd"
    _write_inputs(gap, np.r_[np.arange(20.0), np.arange(25.0, 40.0)])
    with pytest.raises(InputsError, match=r"miss cycles 20…24 \(t = 0\.095 s\).*dropped"):
        read_inputs(gap)


def test_a_recording_without_raw_inputs_is_refused_naming_what_is_missing(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bare = tmp_path / "bare.rrd"
    rec = rr.RecordingStream("crguard-test")
    rec.set_sinks(rr.FileSink(str(bare)))
    rec.set_time("loop_time", duration=0.0)
    rec.log("residuals/distal/r0", rr.Scalars(0.0))
    rec.flush()
    rec.disconnect()
    with pytest.raises(InputsError, match="no raw loop inputs.*string lengths.*recording.raw"):
        read_inputs(bare)
    argv = [str(bare), "--config", str(SIM_CONFIG), "--out", str(tmp_path / "x.csv"),
            "--no-progress"]
    assert replay_main(argv) == 2
    err = capsys.readouterr().err
    assert "robot_io.options.recording" in err and "--no-raw" in err
    assert not (tmp_path / "x.csv").exists()


def test_a_corrupt_recording_is_an_error_naming_the_file_never_a_crash(
        run: Path, tmp_path: Path) -> None:
    """rerun's reader aborts the process on some damaged files (a Rust panic): the inputs are
    read in a child process, so each damage below is an `InputsError` or a clean read."""
    data = run.read_bytes()
    rng = np.random.default_rng(7)
    outcomes: list[str] = []
    for k in range(6):
        damaged = bytearray(data[: len(data) * (k + 2) // 8] if k % 2 else data)
        for i in rng.integers(0, len(damaged), size=4):
            damaged[int(i)] = int(rng.integers(0, 256))
        path = tmp_path / f"damaged{k}.rrd"
        path.write_bytes(bytes(damaged))
        try:
            read_inputs(path)
            outcomes.append("read")
        except InputsError as exc:
            assert str(path) in str(exc)
            outcomes.append("refused")
    assert "refused" in outcomes, outcomes
