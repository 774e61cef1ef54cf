"""The detection suite's tuner: its grid is valid service config, its pick follows its rule,
and the CLI runs training and held-out suites end to end (supervisor/detection/tune.py)."""

from __future__ import annotations

import json
import math

import pytest

from crguard.configs import shipped
from crguard.supervisor.config import load_service_config
from crguard.supervisor.detection.cli import main as detection_main
from crguard.supervisor.detection.tune import GRID, candidates, choose, parse_grid

SIM = shipped("service", "sim.yaml")


def _record(stop: float, contact: float, detect: float, disk: float = 0.5,
            delay: float = 60.0) -> dict[str, float]:
    return {"false_stop_per_hour": stop, "false_contact_per_hour": contact,
            "detect_rate_10n": detect, "right_disk_rate": disk, "stop_delay_p50_ms_25n": delay}


def test_every_candidate_is_a_valid_service_config() -> None:
    cands = candidates()
    assert len(cands) == math.prod(len(v) for v in GRID.values())
    assert len({s.overrides for s, _ in cands}) == len(cands)
    for setting, values in cands:
        cfg = load_service_config(SIM, list(setting.overrides)).service
        assert cfg.policy.debounce_cycles == values["policy.debounce_cycles"]
        assert cfg.policy.default_thresholds.low == values["policy.default_thresholds.low"]
        unc = cfg.estimators.thresholds.model_uncertainty
        assert unc.inertia == values["estimators.thresholds.model_uncertainty.inertia"]
        assert unc.friction == values["estimators.thresholds.model_uncertainty.friction"]


def test_the_pick_is_the_most_sensitive_candidate_within_the_false_alarm_limit() -> None:
    cands = candidates({"policy.default_thresholds.low": (3.0, 4.0, 5.0, 6.0)})
    names = [s.name for s, _ in cands]
    records = {names[0]: _record(0.0, 20.0, 0.99),  # most sensitive, too many false alarms
               names[1]: _record(1.0, 1.0, 0.98),  # a false STOP rules it out
               names[2]: _record(0.0, 5.0, 0.95),
               names[3]: _record(0.0, 0.0, 0.90)}
    choice = choose(records, cands)
    assert choice.feasible and choice.setting.name == names[2]
    assert choice.values == {"policy.default_thresholds.low": 5.0}
    # none within the limit: the fewest false alarms, and the choice says it failed
    records = {n: _record(0.0, 30.0 + i, 0.9) for i, n in enumerate(names)}
    records[names[3]] = _record(2.0, 7.0, 0.95)
    choice = choose(records, cands)
    assert not choice.feasible and choice.setting.name == names[0]
    assert "no candidate met" in choice.reason


def test_grid_items_replace_the_default_values_and_bad_ones_say_how() -> None:
    grid = parse_grid(["policy.debounce_cycles=2,4", "estimators.thresholds.residual_noise=0.1"])
    assert grid["policy.debounce_cycles"] == (2, 4)
    assert isinstance(grid["policy.debounce_cycles"][0], int)
    assert grid["estimators.thresholds.residual_noise"] == (0.1,)
    assert grid["policy.default_thresholds.low"] == GRID["policy.default_thresholds.low"]
    for bad in ("policy.debounce_cycles", "=1", "policy.debounce_cycles=a,b"):
        with pytest.raises(ValueError, match="--grid"):
            parse_grid([bad])


def test_tune_runs_training_and_held_out_suites(tmp_path, capsys) -> None:
    """The smallest end-to-end run (two candidates, one contact-free and one contact run of
    0.6 s at 200 Hz, just past the 0.5 s settle window; eager model): tune.json holds the
    pick, both seeds' records and the JSON line's keys."""
    rc = detection_main(["--tune", "--contact-free", "1", "--with-contact", "1",
                         "--duration", "0.6", "--rate", "200", "--no-compile", "--no-figures",
                         "--quiet", "--seed", "3",
                         "--grid", "estimators.thresholds.model_uncertainty.inertia=0.1",
                         "--grid", "estimators.thresholds.model_uncertainty.friction=1.0",
                         "--grid", "policy.default_thresholds.low=5.0",
                         "--grid", "policy.debounce_cycles=3,10", "--out", str(tmp_path)])
    assert rc == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    saved = json.loads((tmp_path / "tune.json").read_text())
    assert line["tuned_overrides"] == saved["tuned_overrides"]
    assert line["train_seed"] == 3 and line["holdout_seed"] == 4
    assert set(saved["training"]) == {"shipped", "tune00", "tune01"}
    assert "policy.debounce_cycles=3" in line["tuned_overrides"] or \
        "policy.debounce_cycles=10" in line["tuned_overrides"]
    for key in ("false_stop_per_hour", "false_contact_per_hour", "detect_rate_10n",
                "runs", "wall_s", "as_given"):
        assert key in line
    assert line["runs"] == 2 and (tmp_path / "runs.csv").exists()


def test_tune_refuses_shards_and_bad_grids(capsys) -> None:
    assert detection_main(["--tune", "--shard", "0/2"]) == 2
    assert "--shard" in capsys.readouterr().err
    assert detection_main(["--tune", "--grid", "oops"]) == 2
    assert "KEY=V1,V2" in capsys.readouterr().err


def test_a_custom_setting_is_compared_beside_the_given_one(tmp_path, capsys) -> None:
    """``--setting NAME:KEY=VALUE,…`` adds a setting; it shares the observer (thresholds and
    policy only) and appears in the record; a bad one is refused with the format."""
    rc = detection_main(["--settings", "shipped", "--setting",
                         "low4:policy.default_thresholds.low=4,policy.debounce_cycles=5",
                         "--contact-free", "1", "--with-contact", "0", "--duration", "0.6",
                         "--rate", "200", "--no-compile", "--no-figures", "--quiet",
                         "--out", str(tmp_path)])
    assert rc == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(line["by_setting"]) == {"shipped", "low4"}
    assert detection_main(["--setting", "shipped:policy.debounce_cycles=5"]) == 2
    assert "NAME:KEY=VALUE" in capsys.readouterr().err
