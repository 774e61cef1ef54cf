"""The replay's batched path: the same numbers as the estimators stepped sample by sample.

`data/replay_log.csv` is the distal segment of `conftest.issue_run` (0.45–0.76 s at 1 kHz,
[20, −15] N at disk 4 from 0.5 s, torques ramping) as `q` columns, `data/replay_log_raw.csv`
the same run as string-encoder and capstan readings. `data/replay_reference*.csv` are what
`crguard replay` wrote for them at commit 9bd3f04, when it evaluated the model sample by
sample (every estimator, threshold and Jacobian call eager and one sample at a time).
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from crguard.estimators.base import EstimatorConfigError
from crguard.estimators.gmo import MomentumObserver
from crguard.estimators.jfd import JointForceDeviation
from crguard.estimators.offline import series
from crguard.estimators.offline.replay import main, replay
from crguard.estimators.offline.signal_noise import white_noise_std
from crguard.estimators.thresholds import ThresholdDetector

from .conftest import ROBOT_FILE

DATA = Path(__file__).parent / "data"
GAIN = {"gmo": {"gain_per_s": 100.0}, "thresholds": {"residual_noise": 0.05}}
RAW = {**GAIN, "state_estimator": {"noise": {"string_std_m": 1e-5}, "settle_cycles": 20}}


def _rows(path: Path) -> list[dict[str, str]]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def assert_same_output(got: Path, want: Path) -> None:
    """Every field equal; numbers to their printed precision (one unit in the last digit)."""
    a, b = _rows(got), _rows(want)
    assert len(a) == len(b) and list(a[0]) == list(b[0])
    for x, y in zip(a, b, strict=True):
        for key in x:
            if x[key] == y[key]:
                continue
            assert x[key] and y[key], (key, x, y)
            digits = len(y[key].split(".")[-1]) if "." in y[key] else 0
            assert math.isclose(float(x[key]), float(y[key]),
                                abs_tol=1.01 * 10.0 ** -digits, rel_tol=1e-5), (key, x, y)


@pytest.mark.parametrize(("log", "reference", "estimators", "config", "how"), [
    ("replay_log.csv", "replay_reference.csv", ["gmo", "jfd"], GAIN,
     ["gmo: batched model calls, series form", "jfd: batched model calls, series form"]),
    ("replay_log_raw.csv", "replay_reference_raw.csv", ["gmo"], RAW,
     ["gmo: per-sample model calls"]),
])
def test_replay_gives_the_per_sample_numbers(tmp_path: Path, log: str, reference: str,
                                             estimators: list[str], config: dict,  # type: ignore[type-arg]
                                             how: list[str]) -> None:
    notes: list[str] = []
    out = tmp_path / "out.csv"
    replay(DATA / log, ROBOT_FILE, out, estimators, config, notes=notes)
    assert_same_output(out, DATA / reference)
    assert all(line in notes for line in how), notes
    rows = _rows(out)
    assert any(r["detected"] == "1" and r["disk"] == "4" for r in rows)  # not a vacuous match


def _log_inputs(faults: bool) -> series.Inputs:
    with open(DATA / "replay_log.csv", newline="") as fh:
        body = [[float(v) for v in row[:9]] for row in list(csv.reader(fh))[1:]]
    a = np.asarray(body)
    t = a[:, 0].copy()
    q = torch.from_numpy(a[:, 1:7].copy()).reshape(-1, 1, 6)
    tau = torch.from_numpy(a[:, 7:9].copy()).reshape(-1, 1, 2)
    if faults:
        q[100, 0, 2] = math.nan  # a sensor NaN
        tau[200, 0, 1] = math.inf  # an absurd torque
        t[250:] += 0.004  # a gap in time: a timing fault
    return series.Inputs(t, q, tau)


@pytest.mark.parametrize(("cls", "config"), [
    (MomentumObserver, {"gain_per_s": 100.0}),
    (MomentumObserver, {"gain_per_s": 50.0, "window": {"kind": "sliding", "n_w": 50},
                        "residual_filter": {"order": 2}}),
    (MomentumObserver, {"gain_per_s": 50.0, "window": {"kind": "reset", "n_w": 40}}),
    (JointForceDeviation, {"filter": {"length_samples": 40}}),
])
def test_batched_estimates_equal_the_stepped_ones_through_faults(distal, cls, config) -> None:  # type: ignore[no-untyped-def]
    """Sensor NaN, an infinite torque and a gap in time, windows of 64 samples: the batched
    run's estimates, validity and fault codes are those of the estimator stepped sample by
    sample, and every model call was answered from a batch."""
    inputs = _log_inputs(faults=True)
    cfg = {**config, "dt_s": 1e-3}
    ref = series.run_stepped(cls(distal.params, cfg, segment_names=["distal"]), inputs)
    plan = series.plan(cls, distal.params, cfg, ["distal"], False, lambda: None)
    assert plan.batched is not None
    got, misses = series.run(plan, inputs, window=64)
    assert misses == 0
    np.testing.assert_allclose(got.force, ref.force, rtol=1e-9, atol=1e-12)
    np.testing.assert_array_equal(got.valid, ref.valid)
    np.testing.assert_array_equal(got.code, ref.code)
    assert ref.code[100, 0] and ref.code[200, 0] and ref.code[250, 0]  # the faults were seen
    assert ref.valid.any() and np.abs(ref.force).max() > 0.2  # and a contact estimated (N·m²)


def test_a_kalman_velocity_is_stepped(distal) -> None:  # type: ignore[no-untyped-def]
    made = []
    plan = series.plan(MomentumObserver, distal.params,
                       {"velocity": {"source": "kalman", "kalman": {
                           "noise": {"modal_std_per_m": 1e-4}}}, "dt_s": 1e-3},
                       ["distal"], False, lambda: made.append(1) or MomentumObserver(  # type: ignore[func-returns-value]
                           distal.params, {"dt_s": 1e-3}))
    assert plan.batched is None and made == [1] and plan.how == "per-sample model calls"


def test_series_detection_is_the_per_sample_logic(distal) -> None:  # type: ignore[no-untyped-def]
    gen = np.random.default_rng(3)
    r = gen.normal(0.0, 1.0, (300, 2, 6)) * (gen.random((300, 1, 1)) < 0.4)
    thr = np.full((300, 2, 6), 1.5)
    valid = gen.random((300, 2)) > 0.1
    cfg = {"consecutive": 3, "release": 4}
    params = distal.params.select(torch.tensor([0, 0]))
    one = ThresholdDetector(params, cfg)
    want_det, want_margin = [], []
    for k in range(300):
        d = one.update(torch.from_numpy(r[k]), torch.from_numpy(thr[k]),
                       torch.from_numpy(valid[k]))
        want_det.append(d.detected.numpy())
        want_margin.append(d.margin.numpy())
    got_det, got_margin = ThresholdDetector(params, cfg).update_series(r, thr, valid)
    np.testing.assert_array_equal(got_det, np.asarray(want_det))
    np.testing.assert_allclose(got_margin, np.asarray(want_margin), rtol=1e-15)
    assert got_det.any() and not got_det.all()


# -- settings that apply, or an error -----------------------------------------------------------

def test_a_state_estimator_section_on_q_columns_is_an_error(tmp_path: Path) -> None:
    with pytest.raises(EstimatorConfigError, match="gmo.velocity.kalman"):
        replay(DATA / "replay_log.csv", ROBOT_FILE, tmp_path / "o.csv", ["gmo"], RAW)


def test_a_state_estimator_section_without_a_kalman_gmo_is_an_error(tmp_path: Path) -> None:
    cfg = {**RAW, "gmo": {"velocity": {"source": "backward"}}}
    with pytest.raises(EstimatorConfigError, match="velocity.source: kalman"):
        replay(DATA / "replay_log_raw.csv", ROBOT_FILE, tmp_path / "o.csv", ["gmo", "jfd"], cfg)


def _noisy_log(path: Path, std: float) -> None:
    """The log's 50 samples before the contact (whose own second differences are far below
    the noise added; after the step the segment's fast modes ring at the noise's level)."""
    rows = _rows(DATA / "replay_log.csv")[:50]
    gen = np.random.default_rng(0)
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(list(rows[0]))
        for r in rows:
            vals = dict(r)
            for i in range(6):
                vals[f"distal.q{i}"] = repr(float(r[f"distal.q{i}"]) + gen.normal(0.0, std))
            w.writerow(vals.values())


def test_the_noise_on_q_is_estimated_from_the_data_and_said(tmp_path: Path) -> None:
    log = tmp_path / "noisy.csv"
    _noisy_log(log, 2e-4)
    notes: list[str] = []
    kalman = {"gmo": {"velocity": {"source": "kalman"}}}
    replay(log, ROBOT_FILE, tmp_path / "o.csv", ["gmo"], kalman, notes=notes)
    (said,) = [n for n in notes if "noise on q" in n]
    assert "estimated from the data" in said
    assert 1.6e-4 < float(said.split(": ")[2].split()[0]) < 2.4e-4, said
    notes.clear()
    kalman["gmo"]["velocity"]["kalman"] = {"noise": {"modal_std_per_m": 3e-4}}
    replay(log, ROBOT_FILE, tmp_path / "o.csv", ["gmo"], kalman, notes=notes)
    assert "gmo: noise on q from the config: 0.0003 (1/m)" in notes


def test_q_noise_estimate_ignores_a_smooth_signal() -> None:
    t = np.linspace(0.0, 2.0, 2001)[:, None]
    x = 0.5 * np.sin(2 * np.pi * 1.3 * t) + np.random.default_rng(1).normal(0, 1e-4, (2001, 3))
    np.testing.assert_allclose(white_noise_std(x), 1e-4, rtol=0.15)


@pytest.mark.parametrize("log", ["replay_log.csv", "replay_log_raw.csv"])
def test_a_service_config_replays_with_the_services_thresholds(tmp_path: Path,
                                                               log: str) -> None:
    """The shipped service config replays a log of either kind. Its Kalman filter section,
    which its backward-difference GMO does not use, is left out, and its model-error
    thresholds (the running contact stage's) are applied. The replay says both (a replay
    config of one's own with such a section is an error: tests above)."""
    sim = Path(__file__).resolve().parents[2] / "configs" / "service" / "sim.yaml"
    notes: list[str] = []
    replay(DATA / log, ROBOT_FILE, tmp_path / "o.csv", ["gmo"], sim, compile=False,
           notes=notes)
    assert any(n.startswith("thresholds: the running service's") for n in notes), notes
    assert any(n.startswith("state_estimator: not used by this replay") for n in notes), notes
    assert any(r["detected"] == "1" and r["disk"] == "4" for r in _rows(tmp_path / "o.csv"))
    notes.clear()
    replay(DATA / "replay_log.csv", ROBOT_FILE, tmp_path / "o.csv", ["gmo"], GAIN,
           compile=False, notes=notes)
    assert not any(n.startswith("thresholds:") for n in notes), notes


def test_cli_says_how_it_replayed(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "out.csv"
    assert main([str(DATA / "replay_log.csv"), "--robot", str(ROBOT_FILE), "--out", str(out),
                 "--estimators", "gmo", "--eager"]) == 0
    text = capsys.readouterr().out
    assert "model: eager" in text and "gmo: batched model calls" in text
    assert "wrote 311 rows" in text


def test_the_compiled_path_gives_the_same_numbers(tmp_path: Path) -> None:
    """`--compile`: the batched calls through AOTInductor packages (the service's cache; a
    cold build takes minutes), the model's compiled forms (autograd and forward-mode
    derivatives where the eager model takes complex steps): the same output to the printed
    precision."""
    notes: list[str] = []
    out = tmp_path / "out.csv"
    replay(DATA / "replay_log.csv", ROBOT_FILE, out, ["gmo", "jfd"], GAIN, compile=True,
           notes=notes)
    assert notes[0].startswith("model: compiled packages"), notes
    assert_same_output(out, DATA / "replay_reference.csv")


def test_a_short_log_compiles_when_its_packages_are_cached(tmp_path: Path,
                                                           monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """By default a short log takes the compiled path when every package it needs is in the
    cache (loading them costs milliseconds), and the eager one when any is not (building
    them costs minutes)."""
    out = tmp_path / "out.csv"
    replay(DATA / "replay_log.csv", ROBOT_FILE, out, ["gmo", "jfd"], GAIN, compile=True)
    notes: list[str] = []
    replay(DATA / "replay_log.csv", ROBOT_FILE, out, ["gmo", "jfd"], GAIN, notes=notes)
    assert notes[0].startswith("model: compiled packages"), notes
    monkeypatch.setenv("CRGUARD_CACHE_DIR", str(tmp_path / "empty-cache"))
    notes.clear()
    replay(DATA / "replay_log.csv", ROBOT_FILE, out, ["gmo", "jfd"], GAIN, notes=notes)
    assert notes[0].startswith("model: eager"), notes
    assert not (tmp_path / "empty-cache").exists()  # nothing was built
    assert_same_output(out, DATA / "replay_reference.csv")
