"""Calibration pieces checked against closed forms: the chirp formula, the statistics of the
fit (noise estimate, averaging, HAC covariance against OLS), the fit's refusals, parameter
parsing, and the overlay through the config loader and the CLI."""

from __future__ import annotations

import csv
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from crguard.configs import ConfigError, shipped
from crguard.drivers.sim.scenario import load_scenario
from crguard.supervisor.calibration.chirp import ChirpSpec, trajectory
from crguard.supervisor.calibration.fit import (
    fit,
    hac_covariance,
    noise_std,
    smooth,
    with_input_noise,
)
from crguard.supervisor.calibration.parameters import Parameter, configure, parse_parameters
from crguard.supervisor.calibration.simulate import (
    CalibrationError,
    Recording,
    load_recording,
    write_recording,
)
from crguard.supervisor.config import load_robot_of, load_service_config

SIM = shipped("service", "sim.yaml")


@pytest.fixture(scope="module")
def cfg():
    return load_service_config(SIM).robot


def _crguard(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "crguard.supervisor", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=300)


# -- the chirp -------------------------------------------------------------------------------
def test_chirp_defaults_are_the_shipped_scenarios():
    shipped_profiles = [c.angle_deg for c in load_scenario(shipped("scenarios", "chirp.yaml"))
                        .capstans["distal"]]
    assert [p.model_dump() for p in ChirpSpec().profiles()] == [
        p.model_dump() for p in shipped_profiles]


def test_chirp_trajectory_is_the_closed_form_and_its_rate_the_derivative(cfg):
    spec = ChirpSpec()
    t, cols = trajectory(spec, list(cfg.segments), "distal", 1000.0)
    f1, f0, tf = 0.01, 0.25, 6.0
    inside = t <= tf
    for k, phase in enumerate((90.0, 0.0)):
        want = math.radians(360.0) * np.sin(
            2 * math.pi * (f1 * t[inside] + (f0 - f1) * t[inside] ** 2 / (2 * tf))
            + math.radians(phase))
        np.testing.assert_allclose(cols[f"distal.theta{k}"][inside], want, atol=1e-12)
        # held after the sweep
        assert np.ptp(cols[f"distal.theta{k}"][~inside]) == 0.0
        # the rate is the angle's derivative (central differences, interior of the sweep)
        a, r = cols[f"distal.theta{k}"], cols[f"distal.theta{k}_rate"]
        fd = (a[2:] - a[:-2]) / 2e-3
        sel = inside[1:-1] & inside[2:] & inside[:-2]
        np.testing.assert_allclose(r[1:-1][sel], fd[sel], atol=2e-4 * np.abs(r).max())
    for k in range(2):  # the other segment holds
        assert not cols[f"proximal.theta{k}"].any()
    assert t[-1] == pytest.approx(spec.duration_s)


def test_chirp_command_writes_trajectory_and_a_scenario_the_config_check_accepts(tmp_path):
    out = _crguard("chirp", "--segment", "proximal", "--out", "p.csv", "--sweep", "2",
                   "--rate", "100", cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    with open(tmp_path / "p.csv") as fh:
        rows = list(csv.reader(fh))
    assert rows[0][:3] == ["t", "proximal.theta0", "proximal.theta0_rate"]
    assert len(rows) == 1 + 251  # 2.5 s at 100 Hz, both ends
    assert float(rows[1][1]) == pytest.approx(2 * math.pi)  # 360° at phase 90°

    out = _crguard("chirp", "--segment", "distal", "--out", "c.yaml", "--amplitude", "180",
                   cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    sc = load_scenario(tmp_path / "c.yaml")
    assert sc.capstans["distal"][0].angle_deg.amplitude == 180.0
    assert not sc.contacts
    check = _crguard("config", "check", "c.yaml", cwd=tmp_path)
    assert check.returncode == 0 and "valid scenario" in check.stdout

    for bad, says in ((["--segment", "elbow", "--out", "x.csv"], "no such segment"),
                      (["--segment", "distal", "--out", "x.txt"], ".csv"),
                      (["--segment", "distal", "--out", "x.csv", "--sweep", "-1"], "sweep_s"),
                      (["--segment", "distal", "--out", "x.csv", "--phases", "90"], "phase")):
        out = _crguard("chirp", *bad, cwd=tmp_path)
        assert out.returncode == 2 and says in out.stderr, out.stderr
        assert len(out.stderr.strip().splitlines()) == 1, out.stderr


# -- statistics of the fit -------------------------------------------------------------------
def test_noise_std_recovers_white_noise_under_a_slow_signal():
    rng = np.random.default_rng(1)
    t = np.linspace(0, 6, 2401)[:, None]
    x = 0.3 * np.sin(2 * np.pi * 0.2 * t) + rng.normal(0, [0.001, 0.004], (len(t), 2))
    np.testing.assert_allclose(noise_std(x), [0.001, 0.004], rtol=0.05)
    # bursts of fast content in 5 % of the record (a PD torque while the chain moves fast)
    burst = np.zeros_like(x)
    burst[1000:1120] = 0.05 * np.sin(2 * np.pi * 60 * t[1000:1120] + 0.3)
    np.testing.assert_allclose(noise_std(x + burst), [0.001, 0.004], rtol=0.1)
    assert (np.diff(x + burst, n=2, axis=0).std(axis=0) / math.sqrt(6) > 0.0015).all()


def test_smooth_is_the_window_mean_every_half_window():
    x = np.arange(20.0)[:, None] * [1.0, -2.0]
    s = smooth(x, 4)
    np.testing.assert_allclose(s[:, 0], [1.5, 3.5, 5.5, 7.5, 9.5, 11.5, 13.5, 15.5, 17.5])
    np.testing.assert_allclose(s[:, 1], -2 * s[:, 0])
    assert smooth(x, 1) is x


def test_hac_covariance_is_ols_for_white_residuals_and_larger_for_correlated_ones():
    rng = np.random.default_rng(3)
    n_t, sigma = 4000, 0.5
    x = np.stack([np.ones(n_t), np.linspace(-1, 1, n_t)], axis=1)  # (T, p), one channel
    ols = sigma ** 2 * np.linalg.inv(x.T @ x)
    hac = np.mean([hac_covariance(x, rng.normal(0, sigma, n_t), n_t)[0] for _ in range(40)],
                  axis=0)
    np.testing.assert_allclose(np.diag(hac), np.diag(ols), rtol=0.15)
    # AR(1), ρ = 0.9: the long-run variance of the mean is (1 + ρ)/(1 − ρ) = 19 × the white one
    e = np.zeros(n_t)
    w = rng.normal(0, sigma * math.sqrt(1 - 0.81), n_t)
    for k in range(1, n_t):
        e[k] = 0.9 * e[k - 1] + w[k]
    cov, lag = hac_covariance(x, e, n_t)
    assert lag >= 10
    assert 8.0 < cov[0, 0] / ols[0, 0] < 30.0


def _linear_problem(truth, cols=2):
    t = np.linspace(0, 1, 400)[:, None]
    basis = np.concatenate([np.sin(3 * t), t ** 2][:cols], axis=1)  # (T, 2) one coord each

    def simulate(rows):
        return np.stack([basis * r[None, :] for r in rows])

    return basis, simulate


def test_fit_recovers_a_known_model_and_its_intervals_cover():
    rng = np.random.default_rng(5)
    params = [Parameter(f"p{i}", ("x", i), "", 2.0, 0.2, 5.0) for i in range(2)]
    truth = np.array([1.3, 0.7])
    basis, simulate = _linear_problem(truth)
    covered = 0
    for _ in range(20):
        measured = basis * truth + rng.normal(0, 0.01, basis.shape)
        r = fit(params, simulate, measured, window=1)
        assert r.good, r.problems
        np.testing.assert_allclose(r.ratios, truth, rtol=0.02)
        lo, hi = r.interval()
        covered += bool(((lo <= 2 * truth) & (2 * truth <= hi)).all())
    assert covered >= 17  # 95 % intervals, 20 draws (P(≤ 16 | 0.9025) < 0.2 %)


def test_fit_names_a_parameter_at_its_bound_and_an_unidentifiable_pair():
    params = [Parameter(f"p{i}", ("x", i), "", 1.0, 0.5, 2.0) for i in range(2)]
    basis, simulate = _linear_problem(None)
    r = fit(params, simulate, basis * [3.0, 1.0], window=1)
    assert not r.good and any("p0 is at its bound" in p for p in r.problems)

    same = np.sin(np.linspace(0, 3, 400))[:, None]

    def sum_only(rows):  # only p0 + p1 is observable
        return np.stack([same * (r[0] + r[1]) for r in rows])

    measured = same * 2.2 + np.random.default_rng(0).normal(0, 1e-3, same.shape)
    r = fit(params, sum_only, measured, window=1)
    assert not r.good
    assert any("ill-conditioned" in p or "correlated" in p for p in r.problems), r.problems


def test_input_noise_spread_widens_the_intervals_by_its_own_variance():
    """Re-noised runs that move the trajectory as a parameter change d_m would: noise on the
    inputs pulls the fit by −d_m (it matches the data with the moved trajectory), so the mean
    shift reported is −mean(d), the estimate stays, and var(d) is added to its variance."""
    rng = np.random.default_rng(2)
    params = [Parameter(f"p{i}", ("x", i), "", 1.0, 0.2, 5.0) for i in range(2)]
    truth = np.array([1.3, 0.7])
    basis, simulate = _linear_problem(truth)
    r = fit(params, simulate, basis * truth + rng.normal(0, 0.01, basis.shape), window=4)
    d = rng.normal([0.02, -0.01], [0.004, 0.002], (64, 2))
    renoised = np.stack([basis * (r.ratios + dm) for dm in d])
    out = with_input_noise(r, renoised)
    np.testing.assert_allclose(out.input_shift, -d.mean(axis=0), rtol=1e-6)
    np.testing.assert_array_equal(out.ratios, r.ratios)
    np.testing.assert_allclose(out.ratio_std ** 2, r.ratio_std ** 2 + d.var(axis=0, ddof=1),
                               rtol=1e-6)
    assert "re-noised fits included" in out.table()


# -- parameters and the overlay --------------------------------------------------------------
def test_parameters_are_parsed_with_their_units_and_bad_names_refused(cfg):
    ps = parse_parameters("EI_x,EI_y,mu", cfg, "distal")
    assert [p.name for p in ps] == ["distal.EI_x", "distal.EI_y", "distal.mu1", "distal.mu2"]
    assert ps[0].unit == "N·m²"
    assert ps[0].reference == cfg.segments["distal"].backbone.bending_stiffness_nm2[0]
    for spec, says in (("EI_z", "known: EI_x"), ("mu,mu1", "named twice"), ("", "at least"),
                       ("lumped_mass", "parent")):
        with pytest.raises(ConfigError, match=says):
            parse_parameters(spec, cfg, "distal")
    with pytest.raises(ConfigError, match="no such segment"):
        parse_parameters("EI_x", cfg, "elbow")


def test_overlay_round_trips_through_the_config_loader_and_the_cli(cfg, tmp_path):
    from crguard.supervisor.calibration.cli import write_overlay
    from crguard.supervisor.calibration.fit import FitResult

    params = parse_parameters("EI_x,mu2,disk_mass", cfg, "distal")
    ratios = np.array([1.21, 0.6, 1.1])
    result = FitResult(params=params, ratios=ratios, ratio_std=np.full(3, 0.01),
                       correlation=np.eye(3), rms_before=0.1, rms_after=0.01, nfev=5, status=1,
                       message="", condition=10.0, lag=3, q_before=np.zeros((2, 1)),
                       q_after=np.zeros((2, 1)))
    path = tmp_path / "overlay.yaml"
    write_overlay(path, cfg, params, result, Path("chirp.csv"), "distal")
    got = load_robot_of([SIM, path])
    want = configure(cfg, params, ratios)
    assert got.segments["distal"].backbone == want.segments["distal"].backbone
    assert got.segments["distal"].tendons.friction_mu == pytest.approx(
        (cfg.segments["distal"].tendons.friction_mu[0],
         0.6 * cfg.segments["distal"].tendons.friction_mu[1]))
    assert [d.mass_kg for d in got.segments["distal"].disks] == pytest.approx(
        [1.1 * d.mass_kg for d in cfg.segments["distal"].disks])
    assert got.segments["proximal"] == cfg.segments["proximal"]
    record = yaml.safe_load(path.read_text())["calibration"]
    assert record["fitted"]["distal.EI_x"]["value"] == pytest.approx(
        1.21 * params[0].reference)

    model = _crguard("model", "--config", str(SIM), "--config", str(path), "--json",
                     cwd=tmp_path)
    assert model.returncode == 0, model.stderr
    check = _crguard("config", "check", str(path), cwd=tmp_path)
    assert check.returncode == 0 and "valid overlay" in check.stdout
    two = _crguard("model", "--config", str(SIM), "--config", str(SIM), cwd=tmp_path)
    assert two.returncode == 2 and "one base configuration" in two.stderr


# -- calibration inputs ----------------------------------------------------------------------
def test_calibrate_refuses_unusable_inputs_in_one_line(cfg, tmp_path):
    rrd = tmp_path / "run.rrd"
    rrd.write_bytes(b"RRF2")
    with pytest.raises(CalibrationError, match="raw inputs"):
        load_recording(rrd, cfg)
    n = 2 * cfg.segments["proximal"].n_modes + 2 * cfg.segments["distal"].n_modes
    rec = Recording(t=np.arange(100) / 400.0, q=np.zeros((100, n)), tau=np.zeros((100, 4)),
                    segments=("proximal", "distal"))
    good = tmp_path / "rec.csv"
    write_recording(good, rec, cfg)
    back = load_recording(good, cfg)
    np.testing.assert_array_equal(back.t, rec.t)
    short = tmp_path / "short.csv"
    short.write_text("\n".join(good.read_text().splitlines()[:10]) + "\n")
    missing = tmp_path / "missing.csv"
    missing.write_text("t,distal.q0\n0,0\n")
    for data, says in ((rrd, "raw inputs"), (short, "samples"), (missing, "proximal.q0"),
                       (tmp_path / "absent.csv", "absent.csv")):
        out = _crguard("calibrate", str(data), "--segment", "distal", "--out", "o.yaml",
                       cwd=tmp_path)
        assert out.returncode == 2 and says in out.stderr, out.stderr
        assert len(out.stderr.strip().splitlines()) == 1, out.stderr
    out = _crguard("calibrate", str(good), "--segment", "distal", "--params", "EI_q",
                   "--out", "o.yaml", cwd=tmp_path)
    assert out.returncode == 2 and "known: EI_x" in out.stderr
    assert not (tmp_path / "o.yaml").exists()
