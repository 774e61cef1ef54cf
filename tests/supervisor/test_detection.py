"""The detection study: model draws, the perturbed plant, the watcher's shortcuts, the metrics
and the command (eager, small batches; the compiled suite runs in benchmarks/)."""

from __future__ import annotations

import csv
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from crguard.configs import shipped
from crguard.segments.chain import chain_params
from crguard.segments.config import load_robot_config
from crguard.segments.draws import (
    EXACT,
    ChainDynamics,
    ModelError,
    draw_chains,
    perturb_config,
)
from crguard.segments.evaluator import Evaluator
from crguard.segments.robot import Robot
from crguard.supervisor.detection.cli import parse_model_error
from crguard.supervisor.detection.plant import ChainPlant, PlantStabilityError, gravity_for
from crguard.supervisor.detection.report import metrics
from crguard.supervisor.detection.run import Setting, SuiteRun, run_suite
from crguard.supervisor.detection.suite import Scenario, SuiteSpec, build_suite
from crguard.supervisor.detection.watch import Outcome

ROBOT = shipped("robots", "reference.yaml")
SIM = shipped("service", "sim.yaml")
EAGER = ["estimators.gmo.compile=false"]


@pytest.fixture(scope="module")
def cfg():
    return load_robot_config(ROBOT)


def test_perturb_config_scales_each_parameter_and_refuses_unknown_factors(cfg):
    f = {"bending_stiffness": 1.1, "friction_mu": 0.5, "disk_mass": 1.05,
         "actuation_unit_mass": 0.95, "pretension": 0.9}
    out = perturb_config(cfg, f)
    for name, seg in out.segments.items():
        ref = cfg.segments[name]
        assert seg.backbone.bending_stiffness_nm2[0] == pytest.approx(
            1.1 * ref.backbone.bending_stiffness_nm2[0])
        assert seg.tendons.friction_mu[1] == pytest.approx(0.5 * ref.tendons.friction_mu[1])
        assert seg.tendons.pretension_n == pytest.approx(0.9 * ref.tendons.pretension_n)
        assert seg.disks[-1].mass_kg == pytest.approx(1.05 * ref.disks[-1].mass_kg)
    assert out.coupling is not None and cfg.coupling is not None
    assert out.coupling.actuation_unit.mass_kg == pytest.approx(
        0.95 * cfg.coupling.actuation_unit.mass_kg)
    with pytest.raises(ValueError, match="unknown model-error factors"):
        perturb_config(cfg, {"stifness": 1.0})


def test_model_error_draws_stay_within_their_half_widths():
    draws = ModelError().draw(200, np.random.default_rng(3))
    ei = np.array([d["bending_stiffness"] for d in draws])
    mu = np.array([d["friction_mu"] for d in draws])
    assert ei.min() >= 0.9 and ei.max() <= 1.1 and ei.std() > 0.03
    assert mu.min() >= 0.5 and mu.max() <= 1.5


def test_stacked_draws_evaluate_like_each_draw_alone(cfg):
    """Batched against per-sample: each row of the stack is its own robot."""
    factors = [EXACT, *ModelError().draw(2, np.random.default_rng(0))]
    stacked = ChainDynamics(draw_chains(cfg, factors), compile=False)
    gen = torch.Generator().manual_seed(1)
    q = 2.0 * torch.randn(3, 12, generator=gen, dtype=torch.float64)
    qd = 0.5 * torch.randn(3, 12, generator=gen, dtype=torch.float64)
    tau = 0.5 * torch.randn(3, 4, generator=gen, dtype=torch.float64)
    g = chain_params(cfg).gravity_base.expand(3, 3).clone()
    mass, force = stacked.terms(q, qd, tau, g)
    for i, f in enumerate(factors):
        c = Evaluator(chain_params(perturb_config(cfg, f)), 1).cycle(q[i:i + 1], qd[i:i + 1],
                                                                     tau[i:i + 1])
        expect = (c.actuation + c.coriolis_t_qdot - c.gravity - c.stiffness - c.damping
                  - c.friction.generalized)
        torch.testing.assert_close(mass[i], c.mass[0], rtol=1e-10, atol=1e-12)
        torch.testing.assert_close(force[i], expect[0], rtol=1e-9, atol=1e-9)
    # and the draws differ: the stiffness term of row 1 is not row 0's
    assert not torch.allclose(force[1], force[0])


def _plant(cfg, period_s: float, rows: int = 1) -> ChainPlant:
    robot = Robot(cfg)
    params = draw_chains(cfg, [EXACT] * rows)
    return ChainPlant(robot, params, ("proximal", "distal"), gravity_for(robot, "horizontal",
                                                                          rows),
                      period_s, compile=False)


def test_plant_refuses_a_step_beyond_its_stability_limit(cfg):
    plant = _plant(cfg, 0.005)
    omega = plant.highest_mode_rad_s()
    # the reference chain's stiffest mode is tens of Hz (crguard model): ω·5 ms is above 1
    assert 2 * math.pi * 30 < omega < 2 * math.pi * 300
    need = plant.substeps_for(0.005)
    assert need == math.ceil(omega * 0.005)
    with pytest.raises(PlantStabilityError, match="substeps"):
        plant.start(np.zeros((1, 4)), substeps=need - 1)


def test_plant_settles_at_the_static_equilibrium_and_senses_it(cfg):
    """The momentum stepper at rest under gravity: zero acceleration where it settled, and the
    sensors read the pose to their quantization."""
    plant = _plant(cfg, 0.002)
    calls = 0
    model = plant.dynamics._run

    def counted(*args: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        nonlocal calls
        calls += 1
        return model(*args)

    plant.dynamics._run = counted
    plant.start(np.zeros((1, 4)))
    # one model call per substep, and one for the first mass matrix: the decay of the
    # velocity keeps the mass matrix of the state valid
    assert calls == plant.preroll_steps * plant.substeps + 1
    q, qd = plant.q.clone(), plant.qd.clone()
    assert float(qd.abs().max()) < 5e-3  # at rest (1/(m·s))
    mass, force = plant.dynamics.terms(q, torch.zeros_like(qd),
                                       torch.from_numpy(plant.tau), plant.gravity)
    # the residual generalized force at the settled pose, against gravity's size there
    grav = Evaluator(Robot(cfg).chain(), 1).cycle(q, torch.zeros_like(qd),
                                                  torch.from_numpy(plant.tau)).gravity
    assert float(force.abs().max()) < 1e-2 * float(grav.abs().max())
    readings, tau = plant.sense()
    mpc = plant.metres_per_count[0]
    counts = readings[0, 0, :4] / mpc
    np.testing.assert_allclose(counts, np.rint(counts), atol=1e-6)
    ideal = q.numpy()[0, :6] @ plant.sensing[0][:4].T
    assert np.abs(readings[0, 0, :4] - ideal).max() < 6e-4  # 0.1 mm noise, quantized
    assert tau.shape == (1, 4)


def _scenarios() -> list[Scenario]:
    hold = dict(motion="hold", base="horizontal", seed=0)
    return [Scenario(index=0, **hold),
            Scenario(index=1, segment="distal", disk=4, force_n=25.0, direction_rad=0.3,
                     shape="step", onset_s=0.6,
                     factors={**EXACT, "bending_stiffness": 1.08, "friction_mu": 1.4},
                     **hold)]


@pytest.fixture(scope="module")
def small_run() -> SuiteRun:
    return run_suite(SIM, _scenarios(), 1.0, rate_hz=200.0, overrides=EAGER,
                     compile=False, progress=False)


def test_a_step_contact_on_a_perturbed_plant_stops_at_the_right_disk(small_run):
    out = small_run.outcomes["shipped"]
    # contact-free row: no alarm; contact row: detected, STOP, distal disk 4 named
    assert out.early_contacts[0] == 0 and out.early_stops[0] == 0
    assert math.isinf(out.first_contact_t[0])
    assert out.late_stop_t[1] - 0.6 < 0.1
    assert out.iso_row[1] == 1 and out.iso_disk[1] == 4
    f = float(np.hypot(*out.iso_force[1]))
    assert f == pytest.approx(25.0, rel=0.15)


def test_the_jfd_baseline_runs_in_the_suite_on_the_coupled_chain():
    """The JFD's model call gives no disk Jacobians: the suite's contact stage takes them from
    a kinematics evaluator at the sensed state, and the JFD on the coupled chain stops the
    perturbed plant's 25 N step at the distal 4th disk (its Gaussian window shortened to
    40 samples, 0.2 s at 200 Hz, as the paper's 200 at 1 kHz)."""
    jfd = Setting("jfd", ("segments.proximal.estimator=jfd", "segments.distal.estimator=jfd",
                          "estimators.jfd.compile=false", "estimators.wrench.force_lead=false",
                          "estimators.wrench.level_lead=false",
                          "estimators.jfd.filter.length_samples=40"))
    run = run_suite(SIM, _scenarios(), 1.0, rate_hz=200.0, overrides=EAGER, compile=False,
                    progress=False, settings=[jfd])
    out = run.outcomes["jfd"]
    assert out.early_contacts.tolist() == [0, 0] and out.early_stops.tolist() == [0, 0]
    assert math.isinf(out.first_contact_t[0])
    assert 0.6 < out.late_stop_t[1] < 0.6 + 0.2  # the window's centre lag is 0.1 s
    assert out.iso_row[1] == 1 and out.iso_disk[1] == 4
    assert float(np.hypot(*out.iso_force[1])) == pytest.approx(25.0, rel=0.1)


def test_watcher_shortcuts_change_no_outcome(small_run):
    plain = run_suite(SIM, _scenarios(), 1.0, rate_hz=200.0, overrides=EAGER, compile=False,
                      progress=False, shortcuts=False)
    for name, a in small_run.outcomes.items():
        b = plain.outcomes[name]
        for field in ("first_contact_t", "first_stop_t", "early_contacts", "early_stops",
                      "late_contact_t", "late_stop_t", "iso_row", "iso_disk"):
            np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
        np.testing.assert_allclose(a.iso_force, b.iso_force, rtol=1e-12, atol=1e-12)


def test_watcher_shortcuts_keep_the_pre_contact_baseline_fed():
    """With estimators.wrench.baseline_lookback_s the contact stage needs every contact-free
    residual: the shortcut hands it over, and the outcome is that of every row stepped."""
    base = [Setting("baseline", ("estimators.wrench.baseline_lookback_s=0.05",))]
    runs = [run_suite(SIM, _scenarios(), 1.0, rate_hz=200.0, overrides=EAGER, compile=False,
                      progress=False, settings=base, shortcuts=cut) for cut in (True, False)]
    a, b = (r.outcomes["baseline"] for r in runs)
    for field in ("first_contact_t", "first_stop_t", "early_contacts", "early_stops",
                  "late_contact_t", "late_stop_t", "iso_row", "iso_disk"):
        np.testing.assert_array_equal(getattr(a, field), getattr(b, field), err_msg=field)
    np.testing.assert_allclose(a.iso_force, b.iso_force, rtol=1e-12, atol=1e-12)
    assert a.iso_row[1] == 1 and a.iso_disk[1] == 4
    assert float(np.hypot(*a.iso_force[1])) == pytest.approx(25.0, rel=0.15)


def test_settings_that_differ_after_the_observer_share_it(small_run):
    """A second setting with other thresholds and policy levels rides on the shipped
    setting's observer (one model call per cycle for both) and reports exactly what it
    reports with an observer of its own."""
    tight = Setting("tight", ("policy.default_thresholds.low=3", "policy.debounce_cycles=2",
                              "estimators.thresholds.model_uncertainty.inertia=0.1"))
    both = run_suite(SIM, _scenarios(), 1.0, rate_hz=200.0, overrides=EAGER, compile=False,
                     progress=False, settings=[Setting("shipped"), tight])
    alone = run_suite(SIM, _scenarios(), 1.0, rate_hz=200.0, overrides=EAGER, compile=False,
                      progress=False, settings=[tight])
    assert both.observers == 1 and small_run.observers == 2  # shipped and gmo_kalman
    for name, ref in (("shipped", small_run.outcomes["shipped"]),
                      ("tight", alone.outcomes["tight"])):
        got = both.outcomes[name]
        for field in ("first_contact_t", "first_stop_t", "early_contacts", "early_stops",
                      "late_contact_t", "late_stop_t", "iso_row", "iso_disk"):
            np.testing.assert_array_equal(getattr(got, field), getattr(ref, field),
                                          err_msg=f"{name}.{field}")
        np.testing.assert_allclose(got.iso_force, ref.iso_force, rtol=1e-9, atol=1e-9)


def test_metrics_follow_their_definitions():
    sc = [Scenario(index=i, seed=0, motion="hold", base="horizontal") for i in range(2)]
    sc += [Scenario(index=2 + i, seed=0, motion="hold", base="horizontal", segment="distal",
                    disk=4, force_n=f, direction_rad=0.0, shape="step", onset_s=2.0)
           for i, f in enumerate((12.0, 30.0))]
    out = Outcome(4)
    out.early_contacts[:] = [1, 0, 0, 0]
    out.first_contact_t[:] = [1.5, math.inf, 2.02, 2.01]
    out.late_contact_t[:] = [math.inf, math.inf, 2.02, 2.01]
    out.late_stop_t[:] = [math.inf, math.inf, 2.04, 2.03]
    out.iso_row[:] = [-1, -1, 1, 1]
    out.iso_disk[:] = [0, 0, 4, 5]
    out.iso_force[:] = [[0, 0], [0, 0], [11.0, 0.0], [30.0, 0.0]]
    run = SuiteRun(sc, {"s": out}, 1000.0, 4.0, 1, 0.0, 0.0)
    m = metrics(run, "s", settle_s=0.5)
    # contact-free: 2 × 3.5 s + 2 × 1.5 s before the onsets = 10 s
    assert m["contact_free_minutes"] == pytest.approx(10.0 / 60.0)
    assert m["false_contact_per_hour"] == pytest.approx(1 / (10.0 / 3600.0))
    assert m["false_stop_per_hour"] == 0.0
    assert m["detect_rate_10n"] == 1.0
    assert m["right_segment_rate"] == 1.0 and m["right_disk_rate"] == 0.5
    assert m["force_error_median_pct"] == pytest.approx(100 * 1.0 / 12.0)
    assert m["stop_delay_p95_ms_25n"] == pytest.approx(30.0)


def test_suite_is_reproducible_and_covers_every_disk():
    spec = SuiteSpec(contact_free=10, with_contact=24)
    a, b = build_suite(spec, 5), build_suite(spec, 5)
    assert a == b
    assert build_suite(spec, 6) != a
    touched = {(s.segment, s.disk) for s in a if s.has_contact}
    assert len(touched) == 12
    assert sum(1 for s in a if s.factors == EXACT) >= 2


def test_study_detection_command_prints_the_record_as_its_last_line(tmp_path: Path):
    proc = subprocess.run(
        [sys.executable, "-m", "crguard.supervisor.cli", "study", "detection", "--no-compile",
         "--contact-free", "1", "--with-contact", "1", "--duration", "0.8", "--rate", "200",
         "--settings", "shipped", "--out", str(tmp_path), "--quiet", "--torque-reading", "sample",
         "--model-error", "bending_stiffness=0.01,friction_mu=0.05"],
        capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr
    record = json.loads(proc.stdout.strip().splitlines()[-1])
    assert record["model_error"]["bending_stiffness"] == 0.01
    assert record["model_error"]["disk_mass"] == 0.05  # the default where not given
    assert record["torque_reading"] == "sample"
    with (tmp_path / "runs.csv").open() as f:
        rows = list(csv.DictReader(f))
    for r in rows:  # the plant's draws within the half-widths asked for
        assert abs(float(r["factor_bending_stiffness"]) - 1.0) <= 0.01 + 1e-4
        assert abs(float(r["factor_friction_mu"]) - 1.0) <= 0.05 + 1e-4
    for key in ("runs", "contact_free_minutes", "false_stop_per_hour", "false_contact_per_hour",
                "detect_rate_10n", "min_detectable_n", "stop_delay_p95_ms_25n",
                "right_segment_rate", "right_disk_rate", "force_error_median_pct", "wall_s"):
        assert key in record
    assert record["runs"] == 2
    assert (tmp_path / "runs.csv").is_file() and (tmp_path / "summary.json").is_file()
    assert (tmp_path / "sensitivity_shipped.png").stat().st_size > 10_000


def test_model_error_option_replaces_half_widths_and_refuses_bad_items():
    me = parse_model_error("bending_stiffness=0.01, friction_mu=0.05")
    assert me.bending_stiffness == 0.01 and me.friction_mu == 0.05
    assert me.disk_mass == ModelError().disk_mass
    assert parse_model_error("") == ModelError()
    with pytest.raises(ValueError, match="FACTOR one of bending_stiffness"):
        parse_model_error("stiffness=0.01")
    for bad in ("disk_mass=1.0", "disk_mass=-0.1", "disk_mass=abc", "disk_mass=nan"):
        with pytest.raises(ValueError, match=r"half-width is a fraction in \[0, 1\)"):
            parse_model_error(bad)


def test_combining_shards_drawn_with_different_model_errors_is_refused(tmp_path: Path, capsys):
    from crguard.supervisor.detection.cli import main

    for name, width in (("a", 0.1), ("b", 0.01)):
        (tmp_path / name).mkdir()
        (tmp_path / name / "summary.json").write_text(json.dumps(
            {"model_error": {"bending_stiffness": width}, "rate_hz": 1000.0,
             "duration_s": 1.0}))
        (tmp_path / name / "runs.csv").write_text("")
    assert main(["--combine", str(tmp_path / "a"), str(tmp_path / "b"), "--out",
                 str(tmp_path / "out")]) == 2
    assert "different --model-error" in capsys.readouterr().err


def test_a_run_no_longer_than_the_settle_window_is_refused(tmp_path: Path, capsys):
    """Nothing is judged before loop.settle_s: such a suite would report no contact-free time
    (negative minutes), so the command refuses it before simulating."""
    from crguard.supervisor.detection.cli import main

    assert main(["--duration", "0.2", "--out", str(tmp_path), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "--duration 0.2 s is not longer than loop.settle_s" in err
    assert not any(tmp_path.iterdir())


def test_model_uncertainty_threshold_covers_a_miscalibrated_robot_at_rest(cfg):
    """A robot 10 % stiffer and 5 % heavier than its model, at rest under gravity: the
    residual the model reads there (−β at q̇ = 0: J_θᵀτ − G − Kq) is the calibration bias. It
    exceeds the shipped noise floor, and stays inside the floor plus f_K|Kq| + f_G|G| with the
    fractions of the error."""
    from crguard.estimators.config import ModelUncertainty
    from crguard.estimators.thresholds import model_error_threshold
    from crguard.supervisor.config import load_service_config

    robot = Robot(cfg)
    off = {**EXACT, "bending_stiffness": 1.10, "disk_mass": 1.05, "actuation_unit_mass": 1.05}
    plant = ChainPlant(robot, draw_chains(cfg, [off]), ("proximal", "distal"),
                       gravity_for(robot, "horizontal", 1), 0.002, compile=False)
    plant.start(np.zeros((1, 4)))
    q, tau = plant.q.clone(), torch.from_numpy(plant.tau.copy())
    c = Evaluator(robot.chain(), 1).cycle(q, torch.zeros_like(q), tau)
    bias = -(c.actuation - c.gravity - c.stiffness)[0].numpy()
    th = load_service_config(SIM).service.estimators.thresholds
    floor = np.concatenate(th.floors(["proximal", "distal"], 6))  # the chain's order
    assert (np.abs(bias) > floor).any()
    thr = model_error_threshold(floor, ModelUncertainty(stiffness=0.11, gravity=0.06),
                                c.stiffness[0].numpy(), c.gravity[0].numpy(),
                                np.zeros(12))
    assert (np.abs(bias) <= thr).all(), (bias, thr)


def test_runs_csv_round_trip_gives_the_same_record(small_run, tmp_path: Path):
    """Shards are combined from their runs.csv: the record read back is the one computed."""
    from crguard.supervisor.detection.report import read_runs, write_runs_csv

    write_runs_csv(tmp_path / "runs.csv", small_run)
    (tmp_path / "summary.json").write_text(json.dumps(
        {"rate_hz": small_run.rate_hz, "duration_s": small_run.duration_s,
         "plant_substeps": small_run.substeps, "wall_s": 1.0, "compile_s": 0.0,
         "preroll_s": 2.5}))
    back = read_runs([tmp_path])
    assert back.preroll_s == 2.5
    for name in small_run.outcomes:
        a, b = metrics(small_run, name, 0.5), metrics(back, name, 0.5)
        for key, value in a.items():
            if isinstance(value, float) and math.isfinite(value):
                assert b[key] == pytest.approx(value, rel=1e-3, abs=1e-2), key
            else:
                assert b[key] == value or (value != value and b[key] != b[key]), key
