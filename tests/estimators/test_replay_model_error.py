"""The replay's model-error thresholds (estimators/offline/replay_model_error.py) against the
service's way of forming them: the observer stepped sample by sample, its own model terms
after each step through its own lags (one per term) and its inertia response, as
`supervisor/estimation_stage.py` hands them to the contact stage."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from crguard.estimators.config import ThresholdConfig
from crguard.estimators.gmo import MomentumObserver
from crguard.estimators.offline.replay import replay
from crguard.estimators.thresholds import model_error_threshold

from .conftest import ROBOT_FILE, logged_inputs

DATA = Path(__file__).parent / "data"
CONFIG = {
    "gmo": {"gain_per_s": 100.0, "residual_filter": {"order": 2, "time_constant_s": 0.005}},
    "thresholds": {"residual_noise": 0.05, "model_uncertainty": {
        "stiffness": 0.12, "gravity": 0.05, "friction": 1.0, "inertia": 0.1}},
}


def _stepped_margins(distal) -> np.ndarray:  # type: ignore[no-untyped-def]
    inputs = logged_inputs()
    obs = MomentumObserver(distal.params, {**CONFIG["gmo"], "dt_s": 1e-3},
                           segment_names=["distal"])
    obs.track_inertia()
    lags = [obs.residual_lag() for _ in range(3)]
    th = ThresholdConfig.model_validate(CONFIG["thresholds"])
    noise = np.full(6, th.residual_noise)
    margins = []
    for k in range(len(inputs)):
        res = obs.step(float(inputs.t[k]), inputs.q[k], inputs.tau[k])
        terms = obs.model_terms()
        assert terms is not None
        k_, g_, f_ = (lag.update(np.abs(x.numpy())) for lag, x in zip(
            lags, (terms.stiffness, terms.gravity, terms.friction.generalized), strict=True))
        thr = model_error_threshold(noise, th.model_uncertainty, k_, g_, f_,
                                    inertia=obs.inertia_response())
        margins.append(float((np.abs(res.force.numpy()) / thr).max() - 1.0))
    return np.asarray(margins)


@pytest.mark.parametrize("compile", [False, True])
def test_the_replay_judges_the_residual_against_the_services_thresholds(
        distal, tmp_path: Path, compile: bool) -> None:  # type: ignore[no-untyped-def]
    """Eager, and compiled (the packages of the service's cache: minutes to build cold)."""
    notes: list[str] = []
    out = tmp_path / "out.csv"
    replay(DATA / "replay_log.csv", ROBOT_FILE, out, ["gmo", "jfd"], CONFIG, compile=compile,
           notes=notes)
    assert any(n.startswith("thresholds: the running service's") for n in notes), notes
    with open(out, newline="") as fh:
        rows = list(csv.DictReader(fh))
    gmo = [r for r in rows if r["estimator"] == "gmo"]
    got = np.array([float(r["margin"]) for r in gmo])
    want = _stepped_margins(distal)
    np.testing.assert_allclose(got, want, rtol=0.0, atol=1.01e-4)  # printed to 4 decimals
    assert want.max() > 0.5 and want.min() < -0.5  # over and under its threshold: not vacuous
    assert any(r["detected"] == "1" and r["disk"] == "4" for r in gmo)
    # the JFD gives no model terms: in the service its rows are judged on the floor alone,
    # so max_i |r_i| / 0.05 lies between ‖r‖/(√6·0.05) and ‖r‖/0.05
    jfd = [r for r in rows if r["estimator"] == "jfd"]
    ratio = np.array([float(r["margin"]) for r in jfd]) + 1.0
    norm = np.array([float(r["residual_norm"]) for r in jfd]) / 0.05
    tol = 1e-3 * (1.0 + norm)  # the printed digits of both columns
    assert (ratio <= norm + tol).all() and (ratio >= norm / np.sqrt(6.0) - tol).all()
    assert norm.max() > 10.0  # the contact is far over that floor
