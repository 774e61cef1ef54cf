"""`crguard floors`: residual floors from contact-free service recordings.

A `crguard sim` run of the calibration chirp (the distal segment sweeping 360°, no contact) is
recorded with its raw inputs and measured. The floors it writes, applied as an overlay, must
hold every replayed cycle's residual within the margin of its new threshold (so the replay
reports no contact), raise each threshold by exactly the floor's change (the threshold is
additive in the floor), and be the smallest such floors on the step's grid.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from crguard.supervisor.config import load_service_config
from crguard.supervisor.events import EventKind
from crguard.supervisor.floors import (
    MARGIN,
    STEP,
    FloorsError,
    main,
    measure_floors,
    required_floors,
    rounded_floors,
)
from crguard.supervisor.replay_recording import replay_recording

REPO = Path(__file__).resolve().parents[2]
SIM_CONFIG = REPO / "configs" / "service" / "sim.yaml"
CHIRP = REPO / "configs" / "scenarios" / "chirp.yaml"
DURATION_S = 3.0
#: as tests/service/test_replay_recording.py: a loaded CI machine must not end the run early
SETTINGS = ["loop.rate_hz=200", "policy.overrun_streak=50", "policy.stale_limit_s=0.1"]


def _sets(settings: list[str]) -> list[str]:
    return [x for s in settings for x in ("--set", s)]


@pytest.fixture(scope="module")
def chirp_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("chirp-run")
    rrd = tmp / "chirp.rrd"
    argv = [sys.executable, "-m", "crguard.supervisor", "sim", "--port", "0",
            "--scenario", str(CHIRP), "--recording", str(rrd), "--duration", str(DURATION_S),
            "--set", f"eventlog.path={tmp / 'run.events.sqlite3'}", *_sets(SETTINGS)]
    done = subprocess.run(argv, cwd=tmp, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    return rrd


def test_the_rule_is_the_smallest_floor_that_keeps_the_margin() -> None:
    """|r| = 0.3 over a model-error bound of 0.1 at margin 0.6 needs 0.3/0.6 − 0.1 = 0.4; a
    coordinate the bound alone holds needs none and gets the step."""
    mag = np.array([[0.3, 0.01], [0.2, 0.02]])
    bound = np.array([[0.1, 0.5], [0.0, 0.5]])
    need = required_floors(mag, bound, 0.6)
    np.testing.assert_allclose(need, [0.4, 0.02 / 0.6 - 0.5])
    np.testing.assert_allclose(rounded_floors(need, 0.005), [0.4, 0.005])
    np.testing.assert_allclose(rounded_floors(np.array([0.4001]), 0.005), [0.405])
    with pytest.raises(ValueError, match="margin"):
        required_floors(mag, bound, 0.0)


def test_floors_from_a_chirp_hold_it_and_are_the_smallest(chirp_run: Path, tmp_path: Path,
                                                          capsys: pytest.CaptureFixture[str]
                                                          ) -> None:
    overlay = tmp_path / "floors.yaml"
    rc = main([str(chirp_run), "--config", str(SIM_CONFIG), *_sets(SETTINGS),
               "--write", str(overlay), "--no-progress"])
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc == 0
    assert out["rate_hz"] == 200.0 and out["margin"] == MARGIN
    assert set(out["floors"]) == {"proximal", "distal"}

    before = replay_recording(chirp_run, [SIM_CONFIG], SETTINGS, tmp_path / "a.sqlite3")
    after = replay_recording(chirp_run, [SIM_CONFIG, overlay], SETTINGS,
                             tmp_path / "b.sqlite3")
    assert not [e for e in after.events if e.kind == EventKind.CONTACT_ONSET]
    settle_s = load_service_config(SIM_CONFIG, SETTINGS).service.loop.settle_s
    keep = before.t - before.t[0] >= settle_s
    for old, new in zip(before.segments, after.segments, strict=True):
        floors = np.array(out["floors"][old.name])
        seg = out["segments"][old.name]
        config_floor = np.array(seg["config_floor"])
        assert (floors >= STEP - 1e-12).all()
        # the threshold is additive in the floor, through the service's own stages
        np.testing.assert_allclose(new.threshold - old.threshold,
                                   np.broadcast_to(floors - config_floor, old.threshold.shape),
                                   atol=1e-12)
        np.testing.assert_array_equal(new.residual, old.residual)
        r = np.abs(old.residual[keep])
        assert (r <= MARGIN * new.threshold[keep] + 1e-12).all(), old.name
        # one step lower breaks the margin on every coordinate the step does not bound
        bound = old.threshold[keep] - config_floor
        tight = floors > STEP + 1e-12
        assert tight.any()
        lower = (r / (bound + floors - STEP)).max(0)
        assert (lower[tight] > MARGIN).all(), (old.name, lower, floors)
        assert seg["cycles"] == int(keep.sum())
    text = overlay.read_text()
    assert "residual_noise" in text and "crguard floors" in text


def test_a_segment_off_the_gmo_is_refused_with_the_fix(tmp_path: Path) -> None:
    with pytest.raises(FloorsError, match="segments.<name>.estimator=gmo"):
        measure_floors([tmp_path / "none.rrd"], [SIM_CONFIG],
                       [*SETTINGS, "estimators.coupling=per_segment",
                        "estimators.wrench.force_lead=false", "estimators.wrench.level_lead=false",
                        "segments.distal.estimator=jfd"])
