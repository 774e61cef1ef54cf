"""Tendon friction closed form, shape sensing, and configuration validation."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.optimize import brentq

from crguard.segments import ConfigError, load_robot
from crguard.segments.config import load_robot_config, parse_robot_config
from crguard.segments.friction import tension_ratio

REFERENCE = Path(__file__).resolve().parents[2] / "configs" / "robots" / "reference.yaml"
F64 = torch.float64


@pytest.fixture(scope="module")
def robot():
    return load_robot(REFERENCE)


@settings(max_examples=60, deadline=None, derandomize=True)
@given(c=st.floats(-0.6, 0.6), phi=st.floats(1e-3, 0.8), t_in=st.floats(1.0, 500.0))
def test_closed_form_equals_numeric_root(c, phi, t_in):
    """T_out = T_in − c·sqrt(T_in² + T_out² − 2 T_in T_out cos φ), solved numerically."""

    def residual(t_out: float) -> float:
        return t_out - t_in + c * math.sqrt(t_in**2 + t_out**2 - 2 * t_in * t_out * math.cos(phi))

    numeric = brentq(residual, 1e-9, 3 * t_in, xtol=1e-13, rtol=1e-14)
    cos_phi = torch.tensor(math.cos(phi), dtype=F64)
    closed = t_in * float(tension_ratio(torch.tensor(c, dtype=F64), cos_phi, 1 - cos_phi))
    assert closed == pytest.approx(numeric, rel=1e-9)


def test_friction_zero_without_mu():
    r = load_robot(REFERENCE, ["segments.distal.tendons.friction_mu=[0.0, 0.0]"])
    seg = r.segments["distal"]
    q = torch.tensor([[1.0, -0.5, 0.3, 0.8, 0.2, -0.4]], dtype=F64)
    qd = torch.tensor([[0.5, 0.1, -0.2, -0.3, 0.4, 0.1]], dtype=F64)
    fr = seg.friction(q, qd, torch.tensor([[1.0, -0.5]], dtype=F64))
    assert float(fr.generalized.abs().max()) < 1e-12


def test_friction_dissipates_and_grows_with_bending(robot):
    seg = robot.segments["distal"]
    g = torch.Generator().manual_seed(7)
    q = 3 * (2 * torch.rand(64, 6, generator=g, dtype=F64) - 1)
    qd = 2 * (2 * torch.rand(64, 6, generator=g, dtype=F64) - 1)
    tau = 1.5 * (2 * torch.rand(64, 2, generator=g, dtype=F64) - 1)
    fr = seg.friction(q, qd, tau)
    power = (fr.generalized * qd).sum(-1)  # Q_f·q̇ = τ_f·θ̇ ≥ 0: friction only removes energy
    assert bool((power >= -1e-12).all())
    # straight vs bent: more wrap angle, more friction at the same rate
    qd1 = torch.tensor([[1.0, 0, 0, 0, 0, 0]], dtype=F64)
    straight = seg.friction(torch.zeros(1, 6, dtype=F64), qd1, torch.zeros(1, 2, dtype=F64))
    bent = seg.friction(torch.tensor([[3.0, 0, 0, 0, 0, 0]], dtype=F64), qd1,
                        torch.zeros(1, 2, dtype=F64))
    assert float(bent.capstan_torque.abs().sum()) > float(straight.capstan_torque.abs().sum())


def test_released_tendon_going_slack_is_reported(robot):
    seg = robot.segments["distal"]
    t = seg.config.tendons
    limit = 2 * t.capstan_radius_m * t.pretension_n  # τ at which side B reaches zero tension
    q = torch.zeros(2, 6, dtype=F64)
    tau = torch.tensor([[0.9 * limit, 0.0], [1.1 * limit, 0.0]], dtype=F64)
    fr = seg.friction(q, q, tau)
    assert fr.slack.tolist() == [False, True]
    assert float(fr.side_tension[1, 0, 1]) < 0


def test_shape_sensing_round_trip(robot):
    seg = robot.segments["distal"]
    g = torch.Generator().manual_seed(8)
    q = 4 * (2 * torch.rand(32, 6, generator=g, dtype=F64) - 1)
    readings = seg.sensor_readings(q)
    assert torch.allclose(seg.shape_from_sensors(readings), q, atol=1e-10)
    assert 1.0 < seg.sensor.condition_number < 1e4


def test_capstan_jacobian_matches_paper_bending_ratio(robot):
    """360° of capstan ≈ 42° of bending on the paper's robot (docs/robot.md)."""
    seg = robot.segments["distal"]
    jt = seg.params.capstan_jac[0]
    # constant curvature u in x: bending angle uL; capstan 1 angle = J_θ[0, 0]·u
    u = 1.0
    theta = float(jt[0, 0]) * u
    bend = u * seg.length
    assert abs(math.degrees(bend) / math.degrees(abs(theta)) * 360.0 - 42.0) < 4.0


def _reference_dict() -> dict:
    return yaml.safe_load(REFERENCE.read_text())["robot"]


@pytest.mark.parametrize(
    ("mutate", "field", "hint"),
    [
        (lambda d: d["segments"]["distal"]["backbone"].update(bending_stiffness_nm2=[-6.0, 6.0]),
         "segments.distal.backbone.bending_stiffness_nm2", "positive"),
        (lambda d: d["segments"]["distal"]["backbone"].update(bending_stiffness_nm2=[0.0, 6.0]),
         "segments.distal.backbone.bending_stiffness_nm2", "positive"),
        (lambda d: d["segments"]["distal"]["disks"][2].update(s_m=0.5),
         "disks[2].s_m", "beyond"),
        (lambda d: d["segments"]["distal"]["disks"][2].update(s_m=0.05),
         "disks[2].s_m", "base to tip"),
        (lambda d: d["segments"]["distal"].update(surprise=1), "segments.distal.surprise",
         "unknown key"),
        (lambda d: d["segments"]["distal"].update(string_encoders=[]),
         "segments.distal.string_encoders", "rank"),
        (lambda d: [e.update(from_disk=2) for e in d["segments"]["distal"]["string_encoders"]],
         "segments.distal.string_encoders", "rank"),
        (lambda d: d["segments"]["distal"]["tendons"].update(friction_mu=[1.2, 0.1]),
         "friction_mu", "< 1"),
    ],
)
def test_bad_config_names_field_and_fix(mutate, field, hint):
    data = _reference_dict()
    mutate(data)
    with pytest.raises(ConfigError) as err:
        parse_robot_config(data, "test")
    msg = str(err.value)
    assert field in msg, msg
    assert hint in msg, msg


def test_badly_conditioned_sensing_refused():
    data = _reference_dict()
    for enc in data["segments"]["distal"]["string_encoders"]:
        enc["radius_m"] = 1e-6  # strings at the backbone: they see almost no bending
    with pytest.raises(ConfigError, match="condition number"):
        parse_robot_config(data, "test")


def test_overrides_are_validated():
    cfg = load_robot_config(REFERENCE, ["segments.distal.backbone.bending_stiffness_nm2=[5, 5]"])
    assert cfg.segments["distal"].backbone.bending_stiffness_nm2 == (5.0, 5.0)
    with pytest.raises(ConfigError, match="bending_stiffness_nm2"):
        load_robot_config(REFERENCE, ["segments.distal.backbone.bending_stiffness_nm2=[-1, 5]"])


def test_reference_values_from_robot_md():
    cfg = load_robot_config(REFERENCE)
    d = cfg.segments["distal"]
    assert d.length_m == 0.32 and d.tendons.pretension_n == 208.0
    assert d.disks[3].s_m == pytest.approx(0.213333, abs=1e-6)
    assert len(d.disks) == 6 and d.disks[-1].s_m == d.length_m
    assert np.allclose(cfg.segments["proximal"].backbone.bending_stiffness_nm2, 20.0)


@pytest.mark.parametrize("args", [["model", "--config", str(REFERENCE), "--json"]])
def test_cli_model_json(args):
    out = subprocess.run([sys.executable, "-m", "crguard.supervisor", *args], capture_output=True,
                         text=True, timeout=120, check=True)
    summary = json.loads(out.stdout)
    seg = summary["segments"]["distal"]
    assert len(seg["natural_frequencies_hz"]) == 6
    assert seg["natural_frequencies_hz"][0] > 0.1
    assert len(seg["static_tip_position_m"]) == 3
    assert seg["sensing_condition_number"] > 1
