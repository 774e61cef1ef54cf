"""Calibration against a plant that is not the fit's model: the detection suite's batched plant
(full nonlinear coupled chain with tendon friction, capstan PD control, string encoders with
0.1 mm noise and quantization, motor current noise) records a short chirp on a robot whose
bending stiffness differs from the file; ``crguard calibrate`` must find it.

The compiled model package of 16 rows serves the plant and the fit (built once, minutes, on a
cold cache). The 20-robot study with friction is ``benchmarks/bench_calibrate.py``
(docs/validation.md)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import yaml

from crguard.configs import shipped
from crguard.supervisor.calibration.chirp import ChirpSpec
from crguard.supervisor.calibration.fit import noise_std, smooth, window_samples
from crguard.supervisor.calibration.parameters import configure, parse_parameters
from crguard.supervisor.calibration.simulate import ChirpSimulator, write_recording
from crguard.supervisor.calibration.study import chirp_recordings
from crguard.supervisor.config import load_robot_of, load_service_config

SIM = shipped("service", "sim.yaml")
#: the robot that "is" the plant: distal EI_x +20 %, EI_y −15 % off the file
TRUTH = (1.20, 0.85)
#: a short chirp from rest at 0° on both capstans (no settling at a large first angle), the
#: capstans in phase: the segment bends in both planes at once
SPEC = ChirpSpec(sweep_s=1.0, hold_s=0.2, phases_deg=(0.0, 0.0))


@pytest.fixture(scope="module")
def cfg():
    return load_service_config(SIM).robot


@pytest.fixture(scope="module")
def recorded(cfg):
    params = parse_parameters("EI_x,EI_y", cfg, "distal")
    truth = configure(cfg, params, TRUTH)
    rec = chirp_recordings(cfg, [truth], "distal", SPEC, rate_hz=400.0, seed=3)[0]
    return params, truth, rec


def test_the_torque_driven_model_follows_the_plant_and_tells_the_stiffness_apart(cfg,
                                                                                 recorded):
    """Driven by the recorded torques, the model at the plant's own stiffness departs from the
    record by its sensing noise only; at the file's stiffness by far more."""
    params, truth, rec = recorded
    assert np.ptp(rec.q[:, 8:], axis=0).max() > 0.5  # the distal segment bent (1/m)
    sim = ChirpSimulator(cfg, [rec], 2)
    at_truth, at_file = sim.run([truth, cfg])
    w = window_samples(rec.t)
    slow = [float(np.sqrt(np.mean((smooth(x[1:], w) - smooth(rec.q[1:], w)) ** 2)))
            for x in (at_truth, at_file)]
    noise = float(np.sqrt(np.mean(noise_std(rec.q) ** 2)))  # per sample
    print(f"40 ms means: model at the plant's EI {slow[0]:.4f}, at the file's {slow[1]:.4f} "
          f"1/m; sample noise {noise:.4f} 1/m")
    assert slow[0] < noise, (slow, noise)  # the plant's EI: below one sample's noise
    assert slow[1] > 3 * slow[0], slow  # the file's EI: the stiffness error stands out


def test_calibrate_finds_the_plants_stiffness_writes_an_overlay_and_plots(cfg, recorded,
                                                                          tmp_path):
    params, truth, rec = recorded
    data = tmp_path / "chirp.csv"
    write_recording(data, rec, cfg)
    out = subprocess.run(
        [sys.executable, "-m", "crguard.supervisor", "calibrate", str(data), "--config",
         str(SIM), "--segment", "distal", "--params", "EI_x,EI_y", "--out",
         str(tmp_path / "cal.yaml"), "--plots", str(tmp_path / "plots"), "--no-progress"],
        capture_output=True, text=True, timeout=1200)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "95% interval" in out.stdout and "RMS modal-coefficient error" in out.stdout
    record = yaml.safe_load((tmp_path / "cal.yaml").read_text())["calibration"]["fitted"]
    for p, ratio in zip(params, TRUTH, strict=True):
        want = ratio * p.reference
        got = record[p.name]["value"]
        assert abs(got / want - 1) < 0.02, (p.name, got, want)  # the 2 %
    fitted = load_robot_of([SIM, tmp_path / "cal.yaml"])
    np.testing.assert_allclose(fitted.segments["distal"].backbone.bending_stiffness_nm2,
                               truth.segments["distal"].backbone.bending_stiffness_nm2,
                               rtol=0.02)
    assert fitted.segments["proximal"] == cfg.segments["proximal"]
    import matplotlib.image

    for name in ("calibration_tip.png", "calibration_residuals.png"):
        img = matplotlib.image.imread(tmp_path / "plots" / name)
        assert img.shape[0] > 300 and img.shape[1] > 500
        assert img[..., :3].std() > 0.05  # drawn, not blank


def test_chirp_record_writes_a_recording_calibrate_reads(cfg, tmp_path):
    """`crguard chirp --record` on a robot changed by --set: a calibration input."""
    from crguard.supervisor.calibration.simulate import load_recording

    out = subprocess.run(
        [sys.executable, "-m", "crguard.supervisor", "chirp", "--segment", "distal", "--record",
         "--out", str(tmp_path / "rec.csv"), "--sweep", "0.5", "--hold", "0", "--phases", "0,0",
         "--set", "robot.segments.distal.backbone.bending_stiffness_nm2=[7.0, 5.0]"],
        capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "recorded the distal chirp" in out.stdout
    rec = load_recording(tmp_path / "rec.csv", cfg)
    assert len(rec.t) == 201 and rec.t[-1] == pytest.approx(0.5)  # 400 Hz
    assert np.ptp(rec.tau[:, 2:], axis=0).min() > 0.01  # the distal capstans drove it (N·m)
    assert np.isfinite(rec.q).all() and np.ptp(rec.q[:, 8:], axis=0).max() > 0.05  # it bent


def test_ctrl_c_during_a_fit_exits_130_in_one_line(cfg, recorded, tmp_path):
    """The fits run in threads: Ctrl-C stops the running simulation at its next sample, the
    threads end, and the command exits 130 (not an abort from a thread killed in torch)."""
    import signal
    import time

    _, _, rec = recorded
    data = tmp_path / "chirp.csv"
    write_recording(data, rec, cfg)
    p = subprocess.Popen([sys.executable, "-m", "crguard.supervisor", "calibrate", str(data),
                          "--segment", "distal", "--params", "EI_x,EI_y,mu", "--out",
                          str(tmp_path / "cal.yaml"), "--no-progress"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(12)  # imports, the package loaded, the fit under way
    p.send_signal(signal.SIGINT)
    t0 = time.monotonic()
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err
    assert err.strip() == "crguard calibrate: interrupted", err
    assert time.monotonic() - t0 < 30
    assert not (tmp_path / "cal.yaml").exists()
