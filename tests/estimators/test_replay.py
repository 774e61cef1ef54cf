"""Replay of a logged CSV: columns in, one row per sample/segment/estimator out, physics."""

from __future__ import annotations

import csv

import pytest

from crguard.estimators.base import EstimatorConfigError
from crguard.estimators.offline.replay import OUTPUT_COLUMNS, main, replay

from .conftest import ROBOT_FILE


def write_log(path, run, rows: slice, raw: bool = False, sensor=None):  # type: ignore[no-untyped-def]
    head = ["t"] + ([f"distal.string{i}" for i in range(4)] + ["distal.theta0", "distal.theta1"]
                    if raw else [f"distal.q{i}" for i in range(6)])
    head += ["distal.tau0", "distal.tau1", "note"]
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(head)
        for k in range(len(run.t))[rows]:
            vals = sensor.readings(run.q[k]) [0] if raw else run.q[k, 0]
            w.writerow([f"{run.t[k]:.6f}"] + [f"{v:.15g}" for v in vals.tolist()]
                       + [f"{v:.15g}" for v in run.tau[k, 0].tolist()] + [f"s{k}"])


@pytest.mark.parametrize("raw", [False, True])
def test_replay_detects_and_localizes(tmp_path, issue_run, distal, raw) -> None:  # type: ignore[no-untyped-def]
    src, out = tmp_path / "log.csv", tmp_path / "out.csv"
    # 0.47 … 0.57 s: the filter settles (20 cycles) before the contact at 0.50 s
    write_log(src, issue_run, slice(20, 91), raw=raw, sensor=distal.sensor)
    cfg = {"gmo": {"gain_per_s": 100.0}, "thresholds": {"residual_noise": 0.05},
           "threshold_every": 40}
    if raw:  # the Kalman velocity on the raw columns (on q columns it does not apply)
        cfg["state_estimator"] = {"noise": {"string_std_m": 1e-5}, "settle_cycles": 20}
    n = replay(src, ROBOT_FILE, out, ["gmo"], cfg)
    rows = list(csv.DictReader(open(out)))
    assert n == len(rows) == 71
    assert list(rows[0])[: len(OUTPUT_COLUMNS)] == OUTPUT_COLUMNS
    assert rows[5]["note"] == "s25" and rows[5]["estimator"] == "gmo"
    assert all(r["detected"] == "0" for r in rows[:30])  # before the contact at 0.50 s
    last = rows[-1]
    assert last["detected"] == "1" and last["disk"] == "4"
    assert float(last["s_c"]) == pytest.approx(0.213333, abs=1e-5)
    # 40 ms after onset at K_o = 100 (K_o·dt = 0.1): 1 − 0.9⁴⁰ ≈ 98.5 % of [20, −15] N
    assert float(last["fx"]) == pytest.approx(20.0 * 0.985, rel=0.03)
    assert float(last["fy"]) == pytest.approx(-15.0 * 0.985, rel=0.03)


def test_replay_errors(tmp_path) -> None:  # type: ignore[no-untyped-def]
    bad = tmp_path / "bad.csv"
    bad.write_text("t,distal.tau0,distal.tau1\n0,0,0\n")
    with pytest.raises(EstimatorConfigError, match="neither distal.q0"):
        replay(bad, ROBOT_FILE, tmp_path / "o.csv", ["gmo"])
    bad.write_text("time,x\n0,0\n")
    with pytest.raises(EstimatorConfigError, match="no 't' column"):
        replay(bad, ROBOT_FILE, tmp_path / "o.csv", ["gmo"])


def test_cli_entry(tmp_path, issue_run, capsys) -> None:  # type: ignore[no-untyped-def]
    src, out = tmp_path / "log.csv", tmp_path / "out.csv"
    write_log(src, issue_run, slice(0, 5))
    assert main([str(src), "--robot", str(ROBOT_FILE), "--out", str(out),
                 "--estimators", "gmo,jfd"]) == 0
    assert "wrote 10 rows" in capsys.readouterr().out
