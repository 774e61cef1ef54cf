"""The studies on reduced protocols: files written, tables shaped, physics as expected."""

from __future__ import annotations

import csv

from crguard.estimators.offline.studies import localization_study, main, uncertainty_study

from .conftest import ROBOT_FILE


def test_localization_study(tmp_path) -> None:  # type: ignore[no-untyped-def]
    res = localization_study(ROBOT_FILE, tmp_path, n_poses=2, magnitudes=(10.0, 40.0),
                             n_directions=4, noise_levels=(0.0, 1e-3), progress=False)
    assert res.rows[0]["noise_pp"] == 0.0
    assert res.rows[0]["accuracy_f10_disks3to6"] == 1.0  # noise-free, |f| ≥ 10 N, disks 3–6
    assert all(p.exists() for p in res.files)
    conf = list(csv.DictReader(open(tmp_path / "localization_confusion.csv")))
    assert len(conf) == 2 * 6 and int(conf[3]["est4"]) == 2 * 2 * 4  # all of disk 4 right


def test_uncertainty_study_reduced(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """JFD (filter off) is exact without state error and degrades with it."""
    res = uncertainty_study(ROBOT_FILE, tmp_path, n_wrenches=2, error_levels=(0.0, 0.2),
                            duration_s=0.04, qp_every=4, jfd_filter={"enabled": False},
                            progress=False)
    rows = {(r["estimator"], r["error_pct"]): r for r in res.rows}
    assert rows[("JFD", 0.0)]["rmse_fx_mean"] < 0.5  # N, of forces up to 50 N
    assert rows[("JFD", 20.0)]["rmse_fx_mean"] > 10 * rows[("JFD", 0.0)]["rmse_fx_mean"]
    assert (tmp_path / "uncertainty_polar.png").stat().st_size > 1000
    assert res.extra["conditions"] == 4


def test_cli_quick_localization(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    assert main(["localization", "--quick", "--robot", str(ROBOT_FILE), "--out",
                 str(tmp_path)]) == 0
    assert "accuracy" in capsys.readouterr().out


def test_default_config_files_validate() -> None:
    """configs/estimators/*.yaml load into their config models unchanged."""
    import yaml

    from crguard.estimators import config as c

    from .conftest import ROOT

    models = {"gmo": c.GmoConfig, "jfd": c.JfdConfig, "state_estimator": c.StateEstimatorConfig,
              "thresholds": c.ThresholdConfig, "wrench": c.WrenchConfig}
    for name, model in models.items():
        data = yaml.safe_load(open(ROOT / "configs" / "estimators" / f"{name}.yaml"))
        cfg = model.model_validate(data)
        if name != "gmo":  # the file documents the service default (kalman) for the GMO
            assert cfg == model(), name


def test_simulate_batch_matches_lagrangian_rk4(distal) -> None:  # type: ignore[no-untyped-def]
    """The studies' batched simulation (rigid-body model terms) follows the same RK4
    trajectory as segments.simulate_rk4 on dynamics.forward_dynamics (Lagrangian form)."""
    import torch

    from crguard.estimators.offline.scenarios import simulate_batch
    from crguard.segments import Contacts
    from crguard.segments.simulate import simulate_rk4

    p = distal.params
    f3 = torch.tensor([[30.0, -20.0, 0.0], [-40.0, 10.0, 0.0]], dtype=torch.float64)
    tq = torch.tensor([[1.5, -1.0], [-0.5, 2.0]], dtype=torch.float64)
    s_c = torch.full((2,), distal.length, dtype=torch.float64)
    run = simulate_batch(p, 1e-3, 20, lambda t: tq * (t / 0.02), lambda t: f3 * (t / 0.02), s_c)

    def contacts(t: float) -> Contacts:
        w = torch.zeros(2, 1, 6, dtype=torch.float64)
        w[:, 0, :3] = f3 * (t / 0.02)
        return Contacts(s_c.view(2, 1), w)

    z = torch.zeros(2, 6, dtype=torch.float64)
    ref = simulate_rk4(p, z, z, 1e-3, 20, torque=lambda t: tq * (t / 0.02), contacts=contacts)
    assert float((run.q - ref.q).abs().max() / ref.q.abs().max()) < 1e-11
    assert float((run.qd - ref.qd).abs().max() / ref.qd.abs().max()) < 1e-10


def test_noise_study_quick_eager(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    """Table 6 on a short run: without noise every variant recovers the 25 N force; with
    noise the Kalman GMO stays far better than the GMO on backward differences. ``--eager``
    is the path taken and said."""
    assert main(["noise", "--quick", "--eager", "--robot", str(ROBOT_FILE), "--out",
                 str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert "model eager" in out
    rows = {(r["variant"], float(r["noise_pp"])): float(r["force_rmse_n"])
            for r in csv.DictReader(open(tmp_path / "noise_table.csv"))}
    assert all(rows[(v, 0.0)] < 1.0 for v in ("GMO backward", "GMO Kalman", "JFD centred"))
    assert rows[("GMO Kalman", 1e-3)] < 0.2 * rows[("GMO backward", 1e-3)]


def test_the_studies_compile_only_when_their_packages_are_cached(distal) -> None:  # type: ignore[no-untyped-def]
    """compile=None takes the compiled path only when no package would have to be built: a
    batch no run here has built is not cached; True and False are taken as given."""
    from crguard.estimators.offline.study_common import choose_compile, rigid_body_model

    model = rigid_body_model(distal.params, 997, True)  # an odd batch: never built
    assert model.is_cached() is False
    assert choose_compile(None, model) is False
    assert choose_compile(True, model) is True and choose_compile(False, model) is False
