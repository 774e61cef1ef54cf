"""The two-segment replica (issue 4): the coupled chain beats the per-segment model, names the
touched segment, and the per-segment proximal observer shows the paper's phantom contact."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from crguard.estimators.offline.study_multisegment import ReplicaSettings, multisegment_study
from crguard.segments import load_robot_config

REFERENCE = Path(__file__).resolve().parents[2] / "configs" / "robots" / "reference.yaml"


@pytest.mark.slow
def test_replica_coupled_chain_halves_the_per_segment_error(tmp_path):
    """The study's own replica protocol (ReplicaSettings defaults), without the trials."""
    cfg = load_robot_config(REFERENCE)
    s = multisegment_study(cfg, tmp_path, ReplicaSettings(trial_directions=0), progress=False)
    assert s["coupled_rmse_n"] <= 0.5 * s["per_segment_rmse_n"], s
    # the per-segment proximal observer reports a contact that is not there
    assert s["proximal_phantom_force_max_n"] > 0.2 * s["peak_force_n"], s
    assert math.isnan(s["segment_identified_fraction"])  # no trials were run
    assert (tmp_path / "multisegment_force.png").stat().st_size > 10_000
    assert (tmp_path / "multisegment_replica.csv").read_text().count("\n") > 500


@pytest.mark.slow
def test_coupled_chain_names_the_touched_segment(tmp_path):
    """Noise-free trials at all 12 disks (shorter press-and-release than the replica)."""
    cfg = load_robot_config(REFERENCE)
    short = ReplicaSettings(duration_s=0.7, press_start_s=0.15, peak_s=0.4, release_s=0.65,
                            trial_directions=1)
    s = multisegment_study(cfg, None, short, progress=False)
    assert s["segment_identified_fraction"] >= 0.95, s
    assert min(s["identified_fraction_per_disk"].values()) >= 0.8, s
