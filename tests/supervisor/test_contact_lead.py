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


PLAIN_AND_LEAD = ({"force_lead": False}, {"force_lead": True})


def _stages(gain: float | tuple[float, ...] = K_O, wrenches: tuple[dict, ...] = PLAIN_AND_LEAD
            ) -> tuple[ChainRows, list[ContactStage], np.ndarray, list[str]]:
    robot = load_robot(ROOT / "configs" / "robots" / "reference.yaml")
    names = list(robot.segments)
    rows = ChainRows(robot.chain(), names.index("proximal"), names.index("distal"))
    q = rows.to_chain(torch.tensor(np.random.default_rng(7).uniform(-0.4, 0.4, (2, 6))))
    kin = rows.chain.kinematics(q)
    node = int(rows.chain.disk_nodes[0, rows.parent_disks + 3])
    stages = []
    for wrench in wrenches:
        est = EstimatorSettings.model_validate({
            "gmo": {"gain_per_s": gain, "velocity": {"source": "backward"},
                    "residual_filter": {"order": ORDER, "time_constant_s": T_F}},
            "thresholds": {"residual_noise": 0.01},
            "wrench": wrench})
        stage = ContactStage(robot, names, est, "N", DT, None, rows)
        stage.set_jacobians(kin.jacobian.numpy(), rows.chain.disk_nodes.numpy())
        stages.append(stage)
    unit = kin.jacobian[0, node, :2].numpy().T  # (2n, 2): κ per unit local force
    return rows, stages, unit, names


def _run(ramp: bool, gain: float | tuple[float, ...] = K_O,
         wrenches: tuple[dict, ...] = PLAIN_AND_LEAD) -> dict[str, list[float]]:
    """Both stages (``wrenches``: the first's settings, "plain", and the second's, "lead")
    through the same lagged residual; per cycle after onset the true force, each stage's
    force (distal row) and level. ``gain``: the stages' K_o setting (the lagged residual is
    always at K_O)."""
    rows, (plain, lead), unit, names = _stages(gain, wrenches)
    d = names.index("distal")
    a_o = 1.0 - math.exp(-K_O * DT)
    a_f = 1.0 - math.exp(-DT / T_F)
    r = np.zeros(unit.shape[0])
    sections = [np.zeros_like(r) for _ in range(ORDER)]
    out: dict[str, list[float]] = {k: [] for k in ("t", "true", "plain", "lead", "level_p",
                                                   "level_l", "stop_p", "stop_l", "disk_p",
                                                   "disk_l")}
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
            for key, stage in (("stop_p", plain), ("stop_l", lead)):
                stop = stage.level if stage.stop_level is None else stage.stop_level
                out[key].append(float(stop[d]))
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


LEVEL_LEAD = ({"force_lead": True}, {"force_lead": True, "level_lead": True})


def _first(values: list[float], level: float) -> float:
    """s after onset at which ``values`` (one per cycle) first reach ``level``."""
    return float(np.argmax(np.array(values) >= level)) * DT if max(values) >= level else math.inf


def test_the_stop_level_with_the_lead_reaches_the_stop_threshold_sooner() -> None:
    """level_lead, a 15 N step: the STOP level reaches 12 N (80 %) within 10 ms of the time
    the lagging level reaches 4 N (the CONTACT level) and at least 25 ms before the lagging
    level reaches 12 N; it is never below the lagging level, never above 1.4 × the force, and
    settled (0.5 s) the two are the same. The level (the CONTACT side), the reported force
    and the disk are unchanged."""
    out = _run(ramp=False, wrenches=LEVEL_LEAD)
    true = float(np.hypot(*FORCE))
    lagging, led = np.array(out["stop_p"]), np.array(out["stop_l"])
    assert out["stop_p"] == out["level_p"]  # without level_lead: the level itself
    assert (led >= lagging - 1e-12).all()
    assert led.max() < 1.4 * true
    t_contact, t_stop = _first(out["level_p"], 4.0), _first(out["level_p"], 12.0)
    t_led = _first(out["stop_l"], 12.0)
    assert t_led <= t_contact + 0.010, (t_led, t_contact)
    assert t_led <= t_stop - 0.025, (t_led, t_stop)
    assert abs(_at(out, 0.5, "stop_l") - _at(out, 0.5, "stop_p")) < 1e-3 * true
    assert out["level_l"] == out["level_p"]
    assert out["lead"] == out["plain"] and out["disk_l"] == out["disk_p"]


def test_the_stop_level_with_the_lead_reads_a_ramp_whole() -> None:
    """level_lead, 0.25 s into a 0.3 s ramp: the STOP level is the force within 2 % (the
    lagging level reads it 32 % short)."""
    out = _run(ramp=True, wrenches=LEVEL_LEAD)
    true = _at(out, 0.25, "true")
    assert abs(_at(out, 0.25, "stop_l") - true) < 0.02 * true
    assert _at(out, 0.25, "stop_p") < 0.75 * true


CAPPED = ({"force_lead": True, "level_lead": True},
          {"force_lead": True, "level_lead": True, "level_lead_cap": 1.5})


def test_the_capped_lead_counts_at_most_its_multiple_of_the_level() -> None:
    """level_lead_cap 1.5, the same 15 N step: the STOP level is max(level, min(|f_led|,
    1.5 · level)) every cycle, so it reaches 12 N when the level reaches 8 N: later than the
    uncapped lead, sooner than the level alone; settled the three agree."""
    out = _run(ramp=False, wrenches=CAPPED)
    level, led = np.array(out["level_p"]), np.array(out["stop_p"])
    capped = np.array(out["stop_l"])
    assert np.allclose(capped, np.maximum(level, np.minimum(led, 1.5 * level)), atol=1e-12)
    assert (capped <= 1.5 * level + 1e-12).all()
    t_uncapped, t_capped = _first(out["stop_p"], 12.0), _first(out["stop_l"], 12.0)
    t_level_8, t_level_12 = _first(out["level_p"], 8.0), _first(out["level_p"], 12.0)
    assert t_uncapped < t_capped <= t_level_8 + DT, (t_uncapped, t_capped, t_level_8)
    assert t_capped <= t_level_12 - 0.015, (t_capped, t_level_12)
    true = float(np.hypot(*FORCE))
    assert abs(_at(out, 0.5, "stop_l") - _at(out, 0.5, "level_p")) < 1e-3 * true


def test_the_cap_is_inert_without_the_level_lead_and_at_least_one() -> None:
    """level_lead_cap without level_lead changes nothing (the STOP level is the level, as
    force_lead_window_s without force_lead); a cap under 1 is refused naming the field."""
    out = _run(ramp=False, wrenches=({"force_lead": True, "level_lead_cap": 1.5},
                                     {"force_lead": True}))
    assert out["stop_p"] == out["level_p"] and out["stop_l"] == out["level_l"]
    assert out["level_p"] == out["level_l"]
    sim = ROOT / "configs" / "service" / "sim.yaml"
    loaded = load_service_config(sim, ["estimators.wrench.level_lead=false",
                                       "estimators.wrench.level_lead_cap=1.5"])
    assert loaded.service.estimators.wrench.level_lead_cap == 1.5
    with pytest.raises(ConfigError, match="level_lead_cap"):
        load_service_config(sim, ["estimators.wrench.level_lead=true",
                                  "estimators.wrench.level_lead_cap=0.5"])


def test_the_policy_stops_on_the_stop_level_and_reports_it() -> None:
    """A stop level over `high` while the level is under `low`: STOP after the debounce; the
    event data and message carry the level that was compared, and the contact, which the
    level alone did not report, is reported with the STOP."""
    from crguard.supervisor.events import EventKind, SegmentState
    from crguard.supervisor.policy import Policy
    from crguard.supervisor.settings import PolicySettings

    policy = Policy(PolicySettings(default_thresholds={"low": 4.0, "high": 12.0},
                                   debounce_cycles=3), ["distal"])
    states = []
    for _ in range(3):
        policy.step([3.0], stop_levels=[13.0])
        states.append(policy.segments[0].state)
    assert states == [SegmentState.RUN, SegmentState.RUN, SegmentState.STOP]
    onset, stop = policy.events(0.0)
    assert (onset.kind, stop.kind) == (EventKind.CONTACT_ONSET, EventKind.STOP)
    assert stop.data["stop_level"] == 13.0 and stop.data["level"] == 3.0
    assert "13 N (with the force's lead) ≥ high 12" in stop.message
    assert onset.message == "distal: contact, reported with its stop"
    # the latch is a contact: released only after release_cycles below the release level
    seg = policy.segments[0]
    assert seg.contact and seg.release_count == 0


def test_the_level_lead_needs_the_force_lead_and_a_force_level() -> None:
    """level_lead without force_lead, or with the policy's ratio unit, is refused naming the
    fix."""
    sim = ROOT / "configs" / "service" / "sim.yaml"
    with pytest.raises(ConfigError, match="level_lead.*force_lead: true"):
        load_service_config(sim, ["estimators.wrench.force_lead=false",
                                  "estimators.wrench.level_lead=true"])
    with pytest.raises(ConfigError, match="level_lead.*policy.unit: N"):
        load_service_config(sim, ["estimators.wrench.level_lead=true", "policy.unit=ratio",
                                  "policy.default_thresholds.low=0.5",
                                  "policy.default_thresholds.high=2.0"])


def test_the_lead_is_refused_for_other_estimators() -> None:
    """T is the GMO's lag: a JFD segment with the lead on is refused, naming the fix."""
    sim = ROOT / "configs" / "service" / "sim.yaml"
    with pytest.raises(ConfigError, match="force_lead.*estimator: gmo"):
        load_service_config(sim, ["estimators.wrench.force_lead=true",
                                  "estimators.coupling=per_segment",
                                  "segments.distal.estimator=jfd"])
