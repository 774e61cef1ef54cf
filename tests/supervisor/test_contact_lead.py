"""The reported force's lead (``estimators.wrench.force_lead``): the residual chain's lag taken
out of the force, and nothing else changed.

The momentum observer at rest obeys ``ṙ = K_o (τ_ext − r)`` (a first-order lag of 1/K_o); the
residual filter's sections ``T ẏ = x − y`` each add T more. A force rising at a constant rate
is then read short by its rate times ``1/K_o + order·T`` (80 ms at the shipped K_o = 20/s and
2 × 15 ms: a 0.3 s ramp read 0.25 s after onset comes out 32 % short). The test drives the
contact stage with that chain, discretized exactly, for a ramp and a step on the coupled
chain's distal 4th disk.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from crguard.segments import load_robot
from crguard.segments.chain import ChainRows
from crguard.supervisor.config import ConfigError, EstimatorSettings, load_service_config
from crguard.supervisor.contact import ContactStage

ROOT = Path(__file__).resolve().parents[2]
DT = 1e-3  # s, the loop period
K_O = 20.0  # 1/s
ORDER, T_F = 2, 0.015  # the residual filter's sections, s
FORCE = np.array([12.0, -9.0])  # N, local frame at the distal 4th disk (|f| = 15 N)
ONSET, RISE = 0.1, 0.3  # s


def _stages(gain: float | tuple[float, ...] = K_O
            ) -> tuple[ChainRows, list[ContactStage], np.ndarray, list[str]]:
    robot = load_robot(ROOT / "configs" / "robots" / "reference.yaml")
    names = list(robot.segments)
    rows = ChainRows(robot.chain(), names.index("proximal"), names.index("distal"))
    q = rows.to_chain(torch.tensor(np.random.default_rng(7).uniform(-0.4, 0.4, (2, 6))))
    kin = rows.chain.kinematics(q)
    node = int(rows.chain.disk_nodes[0, rows.parent_disks + 3])
    stages = []
    for lead in (False, True):
        est = EstimatorSettings.model_validate({
            "gmo": {"gain_per_s": gain, "velocity": {"source": "backward"},
                    "residual_filter": {"order": ORDER, "time_constant_s": T_F}},
            "thresholds": {"residual_noise": 0.01},
            "wrench": {"force_lead": lead}})
        stage = ContactStage(robot, names, est, "N", DT, None, rows)
        stage.set_jacobians(kin.jacobian.numpy(), rows.chain.disk_nodes.numpy())
        stages.append(stage)
    unit = kin.jacobian[0, node, :2].numpy().T  # (2n, 2): κ per unit local force
    return rows, stages, unit, names


def _run(ramp: bool, gain: float | tuple[float, ...] = K_O) -> dict[str, list[float]]:
    """Both stages through the same lagged residual; per cycle after onset the true force,
    each stage's force (distal row) and level. ``gain``: the stages' K_o setting (the lagged
    residual is always at K_O)."""
    rows, (plain, lead), unit, names = _stages(gain)
    d = names.index("distal")
    a_o = 1.0 - math.exp(-K_O * DT)
    a_f = 1.0 - math.exp(-DT / T_F)
    r = np.zeros(unit.shape[0])
    sections = [np.zeros_like(r) for _ in range(ORDER)]
    out: dict[str, list[float]] = {k: [] for k in ("t", "true", "plain", "lead", "level_p",
                                                   "level_l", "disk_p", "disk_l")}
    valid = np.ones(2, dtype=bool)
    for k in range(int(0.8 / DT)):
        t = k * DT
        share = 0.0 if t < ONSET else min(1.0, (t - ONSET) / RISE) if ramp else 1.0
        r += a_o * (unit @ (share * FORCE) - r)  # the observer's first-order lag
        x = r
        for y in sections:
            y += a_f * (x - y)
            x = y
        res = rows.from_chain(torch.as_tensor(x).unsqueeze(0)).numpy()
        for stage in (plain, lead):
            stage.update(res, valid)
        if t >= ONSET:
            out["t"].append(t - ONSET)
            out["true"].append(share * float(np.hypot(*FORCE)))
            out["plain"].append(float(np.hypot(*plain.force_local[d, :2])))
            out["lead"].append(float(np.hypot(*lead.force_local[d, :2])))
            out["level_p"].append(float(plain.level[d]))
            out["level_l"].append(float(lead.level[d]))
            out["disk_p"].append(int(plain.disk[d]))
            out["disk_l"].append(int(lead.disk[d]))
    return out


def _at(out: dict[str, list[float]], after_s: float, key: str) -> float:
    return out[key][int(round(after_s / DT))]


def test_a_ramp_is_read_without_the_lag() -> None:
    """0.25 s into a 0.3 s ramp: 32 % short without the lead, within 2 % with it; the disk
    and the policy's level are the same every cycle."""
    out = _run(ramp=True)
    true = _at(out, 0.25, "true")
    plain_err = abs(_at(out, 0.25, "plain") - true) / true
    lead_err = abs(_at(out, 0.25, "lead") - true) / true
    lag = 1.0 / K_O + ORDER * T_F
    assert abs(plain_err - lag / 0.25) < 0.02, plain_err  # the lag model: 80 ms of 250
    assert lead_err < 0.02, lead_err
    assert out["level_p"] == out["level_l"] and out["disk_p"] == out["disk_l"]
    assert set(out["disk_l"][50:]) == {4}


@pytest.mark.parametrize("per_coordinate", [6, 12])
def test_a_gain_per_coordinate_gives_the_same_lead(per_coordinate: int) -> None:
    """K_o as one value per segment coordinate (6) or per chain coordinate (12) sets the same
    lag on every coordinate as the single value."""
    one = _run(ramp=True)
    each = _run(ramp=True, gain=(K_O,) * per_coordinate)
    assert each["lead"] == one["lead"]


def test_a_settled_step_is_read_the_same() -> None:
    """A step, 0.5 s on (settled: ṙ ≈ 0): the lead adds under 0.1 % of the force; the first
    0.1 s the lead reads nearer the force than the lagging residual, overshooting it by at
    most 40 %."""
    out = _run(ramp=False)
    true = float(np.hypot(*FORCE))
    assert abs(_at(out, 0.5, "lead") - _at(out, 0.5, "plain")) < 1e-3 * true
    assert abs(_at(out, 0.5, "lead") - true) < 0.01 * true
    early = slice(int(0.02 / DT), int(0.1 / DT))
    assert np.mean(np.abs(np.array(out["lead"][early]) - true)) < np.mean(
        np.abs(np.array(out["plain"][early]) - true))
    assert max(out["lead"]) < 1.4 * true
    assert out["level_p"] == out["level_l"]


def test_the_lead_is_refused_for_other_estimators() -> None:
    """T is the GMO's lag: a JFD segment with the lead on is refused, naming the fix."""
    sim = ROOT / "configs" / "service" / "sim.yaml"
    with pytest.raises(ConfigError, match="force_lead.*estimator: gmo"):
        load_service_config(sim, ["estimators.wrench.force_lead=true",
                                  "estimators.coupling=per_segment",
                                  "segments.distal.estimator=jfd"])
