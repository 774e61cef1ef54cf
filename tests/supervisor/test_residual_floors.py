"""Residual floors by segment (estimators.thresholds.residual_noise as a mapping).

The observer's residual is not equally noisy on every coordinate: on the reference chain the
proximal segment's first bending mode carries the distal segment and its residual is several
times noisier than the distal's (benchmarks/residual_noise.py). One floor for all coordinates
is then the noisiest coordinate's, and a contact that shows only on quiet coordinates is not
seen. These tests check that the floors resolve per segment, that a config naming other
segments or the wrong number of values is refused with the fix, and that a distal contact
under the uniform floor is found, at the right disk and force, once the distal floor is its
own.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from tqdm import tqdm

from crguard.estimators.base import EstimatorConfigError
from crguard.estimators.config import ThresholdConfig
from crguard.estimators.offline.replay_output import _threshold_series
from crguard.estimators.thresholds import ThresholdDetector
from crguard.segments import load_robot
from crguard.segments.chain import ChainRows
from crguard.supervisor.config import ConfigError, EstimatorSettings, load_service_config
from crguard.supervisor.contact import ContactStage
from crguard.supervisor.detection.cli import _split_top_level

ROOT = Path(__file__).resolve().parents[2]
SIM = ROOT / "configs" / "service" / "sim.yaml"
#: by segment, N·m² per coordinate [x modes 1-3, y modes 1-3]
FLOORS = {"proximal": (0.1, 0.08, 0.1, 0.1, 0.07, 0.1),
          "distal": (0.07, 0.03, 0.05, 0.07, 0.03, 0.05)}


def test_floors_resolve_per_segment_and_refuse_what_does_not_fit() -> None:
    assert ThresholdConfig(residual_noise=0.1).floors(["a", "b"], 2) == ((0.1, 0.1),) * 2
    assert ThresholdConfig(residual_noise=(0.1, 0.2)).floors(["a"], 2) == ((0.1, 0.2),)
    cfg = ThresholdConfig.model_validate({"residual_noise": {"a": 0.1, "b": (0.3, 0.4)}})
    assert cfg.floors(["b", "a"], 2) == ((0.3, 0.4), (0.1, 0.1))
    with pytest.raises(ValueError, match=r"residual_noise.b has 2 values for 3 coordinates"):
        cfg.floors(["a", "b"], 3)
    with pytest.raises(ValueError, match="none for c: give one entry per watched segment"):
        cfg.floors(["a", "c"], 2)
    with pytest.raises(ValueError, match="greater than or equal to 0"):
        ThresholdConfig.model_validate({"residual_noise": {"a": -0.1}})


def test_a_service_config_with_floors_for_other_segments_is_refused_at_load() -> None:
    with pytest.raises(ConfigError, match="residual_noise gives floors for segments "
                                          r"\['proximal'\].*one entry per watched segment"):
        load_service_config(SIM, ["estimators.thresholds.residual_noise={proximal: 0.1}"])
    ok = load_service_config(SIM, ["estimators.thresholds.residual_noise="
                                   + json.dumps({k: list(v) for k, v in FLOORS.items()})])
    assert ok.service.estimators.thresholds.floors(["distal"], 6) == (FLOORS["distal"],)


def test_a_setting_value_may_be_a_list_or_a_mapping() -> None:
    text = "a.b={p: [0.1, 0.2], d: 0.3},c=[1, 2],e=4"
    assert _split_top_level(text) == ["a.b={p: [0.1, 0.2], d: 0.3}", "c=[1, 2]", "e=4"]


def _stage(noise: object) -> tuple[ContactStage, ChainRows, list[str]]:
    robot = load_robot(ROOT / "configs" / "robots" / "reference.yaml")
    names = list(robot.segments)
    rows = ChainRows(robot.chain(), names.index("proximal"), names.index("distal"))
    est = EstimatorSettings.model_validate({
        "thresholds": {"residual_noise": noise, "model_uncertainty": {"stiffness": 0.12}}})
    return ContactStage(robot, names, est, "N", 1e-3, None, rows), rows, names


@pytest.mark.parametrize("disk", [3, 4, 5])
def test_a_distal_contact_under_the_uniform_floor_is_found_with_the_distal_floor(
        disk: int) -> None:
    """A bent, moving robot: the proximal coordinates' thresholds carry 0.12·|Kq| of a large
    stiffness term, so the carried load of a light distal contact hides under them. Its own
    coordinates show it: the force is scaled so that its largest distal coordinate is
    0.09 N·m², under the uniform 0.1 and above the distal floors (0.03 on mode 2)."""
    direction = np.array([0.8, -0.6, 0.0])  # local x and y
    found = {}
    for label, noise in (("uniform", 0.1), ("by_segment", FLOORS)):
        stage, rows, names = _stage(noise)
        qc = torch.zeros(1, rows.chain.n_coords, dtype=torch.float64)
        kin = rows.chain.kinematics(qc)
        node = int(rows.chain.disk_nodes[0, rows.parent_disks + disk - 1])
        p, c = rows.rows
        wrench = np.zeros(6)
        wrench[:3] = direction
        unit = rows.from_chain(torch.as_tensor(
            kin.jacobian[0, node].numpy().T @ wrench).unsqueeze(0)).numpy()
        force = direction * 0.09 / np.abs(unit[c]).max()  # N
        residual = unit * 0.09 / np.abs(unit[c]).max()
        assert np.abs(residual[c]).max() < 0.1  # under the uniform floor on the distal row
        stiffness = np.zeros_like(residual)
        stiffness[p] = 50.0  # N·m²: the proximal thresholds become 0.1 + 6
        zero = np.zeros_like(residual)
        stage.set_model_terms(stiffness, zero, zero)
        stage.set_jacobians(kin.jacobian.numpy(), rows.chain.disk_nodes.numpy())
        assert np.all(np.abs(residual[p]) < stage.threshold[p])
        stage.update(residual, np.ones(2, dtype=bool))
        found[label] = (bool(stage.detected[c]), int(stage.disk[c]),
                        stage.force_local[c, :2].copy())
    assert not found["uniform"][0]
    detected, got_disk, got_force = found["by_segment"]
    assert detected and got_disk == disk
    np.testing.assert_allclose(got_force, force[:2], rtol=1e-3)


def test_the_replay_thresholds_take_each_segments_floor() -> None:
    """The CSV replay's state-uncertainty thresholds are the sensitivity term plus the floor:
    with floors by segment, each segment's rises by exactly its own floor's difference."""
    robot = load_robot(ROOT / "configs" / "robots" / "reference.yaml")
    names = list(robot.segments)
    params = robot.stacked_params(names)
    rng = np.random.default_rng(0)
    q = torch.tensor(rng.uniform(-1.0, 1.0, (12, len(names), params.n_coords)))
    tau = torch.tensor(rng.uniform(-0.5, 0.5, (12, len(names), 2)))
    bar = tqdm(disable=True)
    base = _threshold_series(params, ThresholdConfig(residual_noise=0.05), q, tau, 1e-3, 4,
                             bar, names=names)
    by = _threshold_series(params, ThresholdConfig.model_validate({"residual_noise": FLOORS}),
                           q, tau, 1e-3, 4, bar, names=names)
    rise = np.array([FLOORS[s] for s in names]) - 0.05
    finite = np.isfinite(base)
    assert finite.any()
    np.testing.assert_allclose((by - base)[finite],
                               np.broadcast_to(rise, base.shape)[finite], atol=1e-12)
    with pytest.raises(EstimatorConfigError, match="needs the names of its segments"):
        ThresholdDetector(params, {"residual_noise": FLOORS})
