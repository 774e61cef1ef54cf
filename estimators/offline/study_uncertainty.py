"""The paper's Table 5 protocol (:func:`uncertainty_study`, behind ``crguard study
uncertainty``): random tip forces and capstan torques ramped over a run, constant state errors
applied to what the estimators see, RMSE of the force components, norm and direction, GMO beside
JFD, and a polar scatter like Figure 6. Forces in N (local disk frame), angles in degrees, times
in s."""

from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from crguard.segments import Robot
from crguard.segments.robot import Segment

from ..jfd import JointForceDeviation, RigidBodyModel
from ..wrench import WrenchSolver
from .scenarios import BatchRun, simulate_batch
from .study_common import (
    StudyResult,
    _bar,
    _direction_deg,
    _momentum_observer,
    _robot,
    _run_estimator,
    _write_csv,
    choose_compile,
    rigid_body_model,
)


def uncertainty_study(robot: Robot | str | Path | None = None, out_dir: str | Path = ".",
                      segment: str = "distal", n_wrenches: int = 21,
                      error_levels: Sequence[float] | None = None, duration_s: float = 1.0,
                      dt: float = 1e-3, seed: int = 0, gain_per_s: float = 20.0,
                      jfd_filter: dict[str, Any] | None = None, qp_every: int = 10,
                      compile: bool | None = None, progress: bool = True) -> StudyResult:
    """Table 5 protocol: ``n_wrenches`` random tip forces f_x, f_y ∈ [−50, 50] N and capstan
    torques ∈ [−2, 2] N·m ramped from zero over ``duration_s``; constant state errors
    ``error_levels`` (fractions, default 0 … 0.2 in 10 steps) scale q, q̇ (and so q̈) seen by
    the estimators. Force RMSE per run over time (QP at the known end disk every
    ``qp_every`` samples), then mean and max over runs per estimator and level.

    The simulation (``n_wrenches`` rows) and the GMO and JFD (all conditions' rows) evaluate
    the rigid-body model eagerly or, with ``compile``, through AOTInductor packages of those
    batches from the service's disk cache (None: compiled when both are cached).
    ``extra["phases_s"]`` gives the seconds spent compiling, simulating, in each estimator and
    in the QPs; ``extra["compiled"]`` the path taken."""
    t0 = time.perf_counter()
    rb = _robot(robot)
    seg = rb.segments[segment]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    levels = np.linspace(0.0, 0.2, 10) if error_levels is None else np.asarray(error_levels)
    n_l, n_w = len(levels), n_wrenches
    rows_total = n_l * n_w
    sim_model = rigid_body_model(seg.params, n_w, True)
    est_model = rigid_body_model(seg.params, rows_total, True)
    compiled = choose_compile(compile, sim_model, est_model)
    if not compiled:  # one eager model serves any number of rows
        sim_model = est_model = rigid_body_model(seg.params, n_w, False)
    run, phases = _simulate(seg, sim_model, n_wrenches, duration_s, dt, seed, progress)
    if compiled:
        phases["compile"] += est_model.warm_up()
    model = est_model
    scale = torch.as_tensor(1.0 + levels, dtype=torch.float64).repeat_interleave(n_w)
    q = run.q.repeat(1, n_l, 1) * scale.view(1, -1, 1)
    qd = run.qd.repeat(1, n_l, 1) * scale.view(1, -1, 1)
    tau = run.tau.repeat(1, n_l, 1)
    r_gmo, r_jfd, valid = _estimate(seg, model, run, q, qd, tau, rows_total, dt, gain_per_s,
                                    jfd_filter, progress, phases)
    tp = time.perf_counter()
    idx = list(range(0, len(run.t), qp_every))
    f_true = run.force[idx, :, :2].repeat(1, n_l, 1).numpy()
    results = _end_disk_wrenches(seg, q, {"GMO": r_gmo, "JFD": r_jfd}, idx, rows_total,
                                 progress)
    phases["qp"] = time.perf_counter() - tp
    # compare where both estimators are warmed up (the JFD's filter needs its window)
    keep = valid[idx]
    if not keep.any():
        raise ValueError(f"the run ({duration_s} s) is shorter than the estimators' warm-up; "
                         "lengthen duration_s or shorten the JFD filter")
    f_true = f_true[keep]
    results = {k: v[keep] for k, v in results.items()}
    rows, per_cond = _error_rows(results, f_true, levels, n_w)
    files = [_write_csv(out / "uncertainty_table.csv", rows),
             _write_csv(out / "uncertainty_conditions.csv", per_cond)]
    files.append(_polar_plot(out / "uncertainty_polar.png", results, f_true, levels, n_w))
    return StudyResult("uncertainty", rows, files, time.perf_counter() - t0,
                       {"conditions": rows_total, "phases_s": phases, "compiled": compiled})


def _simulate(seg: Segment, model: RigidBodyModel, n_wrenches: int, duration_s: float,
              dt: float, seed: int, progress: bool) -> tuple[BatchRun, dict[str, float]]:
    """The ``n_wrenches`` runs of the protocol (forces and torques drawn from ``seed``)
    simulated with ``model``, and the seconds spent compiling (loading) it and simulating."""
    params = seg.params
    gen = torch.Generator().manual_seed(seed)
    fxy = (torch.rand(n_wrenches, 2, generator=gen, dtype=torch.float64) - 0.5) * 100.0
    tq = (torch.rand(n_wrenches, 2, generator=gen, dtype=torch.float64) - 0.5) * 4.0
    f3 = torch.cat([fxy, torch.zeros(n_wrenches, 1, dtype=torch.float64)], 1)
    steps = int(round(duration_s / dt))
    s_c = torch.full((n_wrenches,), seg.length, dtype=torch.float64)
    phases = {"compile": model.warm_up() if model.compiled else 0.0}
    tp = time.perf_counter()
    bar = _bar(steps, "uncertainty: simulate", progress)
    run = simulate_batch(params, dt, steps, lambda t: tq * (t / duration_s),
                         lambda t: f3 * (t / duration_s), s_c, model=model,
                         progress=lambda k: bar.update(1))
    bar.close()
    phases["simulate"] = time.perf_counter() - tp
    return run, phases


def _estimate(seg: Segment, model: RigidBodyModel, run: BatchRun, q: torch.Tensor,
              qd: torch.Tensor, tau: torch.Tensor, rows_total: int, dt: float,
              gain_per_s: float, jfd_filter: dict[str, Any] | None, progress: bool,
              phases: dict[str, float]) -> tuple[torch.Tensor, torch.Tensor, np.ndarray]:
    """The GMO's and the JFD's estimates (T, R, n) on the erroneous states, the JFD's shifted
    to the GMO's sample times, and the (T,) mask where both are valid; their seconds go into
    ``phases``."""
    params = seg.params
    cfg_common = {"dt_s": dt}
    gmo = _momentum_observer(params, model, {**cfg_common, "gain_per_s": gain_per_s,
                                     "velocity": {"source": "given"}}, rows_total)
    jfd = JointForceDeviation(params, {**cfg_common, "filter": jfd_filter or {}},
                              batch=rows_total, model=model)
    bar = _bar(2 * len(run.t), "uncertainty: estimate", progress)
    tp = time.perf_counter()
    r_gmo, v_gmo = _run_estimator(gmo, q, tau, run.t, qd, bar)
    phases["gmo"] = time.perf_counter() - tp
    r_jfd, v_jfd = _run_estimator(jfd, q, tau, run.t, None, bar)
    phases["jfd"] = time.perf_counter() - tp - phases["gmo"]
    bar.close()
    # JFD estimates refer to t_{k−1}: shift by one sample so both compare at the same time
    r_jfd = torch.cat([r_jfd[1:], r_jfd[-1:]], 0)
    v_jfd = np.concatenate([v_jfd[1:], v_jfd[-1:]])
    return r_gmo, r_jfd, v_gmo & v_jfd


def _end_disk_wrenches(seg: Segment, q: torch.Tensor, estimates: dict[str, torch.Tensor],
                       idx: list[int], rows_total: int, progress: bool
                       ) -> dict[str, np.ndarray]:
    """Per estimator the in-plane force (len(idx), R, 2) N that the QP at the known end disk
    fits to its estimates at the samples ``idx``, with the Jacobians at the erroneous state."""
    solver = WrenchSolver(seg.params, seg.disk_positions, batch=rows_total)
    end_disk = len(seg.disk_positions)
    results: dict[str, np.ndarray] = {name: np.empty((len(idx), rows_total, 2))
                                      for name in estimates}
    bar = _bar(len(idx), "uncertainty: wrench QP", progress)
    for i, k in enumerate(idx):
        jac = solver.jacobians(q[k])[:, end_disk - 1]  # at the erroneous state
        for name, r in estimates.items():
            results[name][i] = solver.solve_at(r[k], jac).wrench[:, :2]
        bar.update(1)
    bar.close()
    return results


def _error_rows(results: dict[str, np.ndarray], f_true: np.ndarray, levels: np.ndarray,
                n_w: int) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    """The table (a summary row per estimator over all levels, then a row per estimator and
    level) and the per-condition rows (each run's final force and RMSE)."""
    mask = np.linalg.norm(f_true, axis=-1) > 2.0
    rows: list[dict[str, Any]] = []
    per_cond: list[dict[str, Any]] = []
    for name, est in results.items():
        err = est - f_true
        rmse_xy = np.sqrt((err**2).mean(0))  # (R, 2)
        rmse_norm = np.sqrt(((np.linalg.norm(est, axis=-1) - np.linalg.norm(f_true, axis=-1))
                             ** 2).mean(0))
        dirs = _direction_deg(est, f_true)
        rmse_dir = np.sqrt((np.where(mask, dirs, 0.0) ** 2).sum(0) / np.maximum(mask.sum(0), 1))
        for li, lev in enumerate(levels):
            sl = slice(li * n_w, (li + 1) * n_w)
            rows.append({"estimator": name, "error_pct": round(100 * float(lev), 2),
                         "rmse_fx_mean": float(rmse_xy[sl, 0].mean()),
                         "rmse_fx_max": float(rmse_xy[sl, 0].max()),
                         "rmse_fy_mean": float(rmse_xy[sl, 1].mean()),
                         "rmse_fy_max": float(rmse_xy[sl, 1].max()),
                         "rmse_norm_mean": float(rmse_norm[sl].mean()),
                         "rmse_dir_deg_mean": float(rmse_dir[sl].mean())})
        for j in range(len(levels) * n_w):
            per_cond.append({"estimator": name, "error_pct": round(100 * float(levels[j // n_w]),
                             2), "run": j % n_w, "fx": float(f_true[-1, j, 0]),
                             "fy": float(f_true[-1, j, 1]), "fx_est": float(est[-1, j, 0]),
                             "fy_est": float(est[-1, j, 1]), "rmse_fx": float(rmse_xy[j, 0]),
                             "rmse_fy": float(rmse_xy[j, 1])})
    summary = []
    for name, est in results.items():
        rmse_xy = np.sqrt(((est - f_true) ** 2).mean(0))
        summary.append({"estimator": name, "error_pct": "all",
                        "rmse_fx_mean": float(rmse_xy[:, 0].mean()),
                        "rmse_fx_max": float(rmse_xy[:, 0].max()),
                        "rmse_fy_mean": float(rmse_xy[:, 1].mean()),
                        "rmse_fy_max": float(rmse_xy[:, 1].max()),
                        "rmse_norm_mean": float("nan"), "rmse_dir_deg_mean": float("nan")})
    return summary + rows, per_cond


def _polar_plot(path: Path, results: dict[str, np.ndarray], f_true: np.ndarray,
                levels: np.ndarray, n_w: int) -> Path:
    """Figure 6's scatter: per estimator the final true forces and the estimates at the
    lowest and highest state error, in polar coordinates; returns ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(results), subplot_kw={"projection": "polar"},
                             figsize=(5 * len(results), 5))
    for ax, (name, est) in zip(np.atleast_1d(axes), results.items(), strict=True):
        tr = f_true[-1]
        ax.scatter(np.arctan2(tr[:n_w, 1], tr[:n_w, 0]), np.linalg.norm(tr[:n_w], axis=-1),
                   marker="x", c="k", label="true")
        for li in (0, len(levels) - 1):
            sl = slice(li * n_w, (li + 1) * n_w)
            e = est[-1, sl]
            ax.scatter(np.arctan2(e[:, 1], e[:, 0]), np.linalg.norm(e, axis=-1), s=12,
                       label=f"{name} {100 * levels[li]:.0f} % state error")
        ax.set_title(f"{name}: final force, N")
        ax.legend(loc="lower left", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
