"""The paper's studies as batched protocols (docs/model.md §14), behind ``crguard study …``.

- :func:`uncertainty_study` (:mod:`.study_uncertainty`) — Table 5: random tip forces and
  capstan torques ramped over a 1 s run; constant state errors of 0 … 20 % applied to what the
  estimators see; RMSE of the force components, norm and direction, GMO beside JFD; polar
  scatter like Figure 6.
- :func:`noise_study` — Table 6: 2 s runs with a contact in the second second and uniform
  noise on the modal coefficients; GMO with backward differences and with the Kalman state
  estimator, JFD with a centred and a half Gaussian; time series like Figure 7.
- :func:`localization_study` — every disk, several directions, magnitudes and poses, noise on
  the state used for the Jacobians; confusion matrix and accuracy per disk.

Each simulates every condition in one batch (no Python loop over conditions), shows a tqdm
progress bar, writes CSV and PNG files into ``out_dir`` and returns a :class:`StudyResult`
(:mod:`.study_common`: what the studies share).
Forces in N (local disk frame), angles in degrees, times in s.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from crguard.segments import Robot
from crguard.segments.evaluator import Evaluator

from ..gmo import MomentumObserver
from ..jfd import JointForceDeviation
from ..wrench import WrenchSolver
from .scenarios import simulate_batch
from .study_common import (
    DEFAULT_ROBOT,
    StudyResult,
    _bar,
    _robot,
    _run_estimator,
    _write_csv,
    choose_compile,
    rigid_body_model,
)
from .study_uncertainty import uncertainty_study

__all__ = ["DEFAULT_ROBOT", "OWN_STUDIES", "STUDY_COMMANDS", "StudyResult", "localization_study",
           "main", "noise_study", "uncertainty_study"]


# --- Table 6 --------------------------------------------------------------------------------
def noise_study(robot: Robot | str | Path | None = None, out_dir: str | Path = ".",
                segment: str = "distal", noise_levels: Sequence[float] = (0.0, 1e-3, 2e-3, 5e-3),
                seeds: int = 2, duration_s: float = 2.0, onset_s: float = 1.0,
                disk: int = 4, force_n: tuple[float, float] = (20.0, -15.0),
                torque_rate: tuple[float, float] = (1.2, -0.8), dt: float = 1e-3,
                gain_per_s: float = 20.0, settle_s: float = 0.25, qp_every: int = 5,
                compile: bool | None = None, progress: bool = True) -> StudyResult:
    """Table 6 protocol: a constant point force at ``disk`` from ``onset_s``, capstan torques
    ramping at ``torque_rate`` N·m/s, uniform noise of each peak-to-peak level on q (1/m).
    Variants: GMO on backward differences, GMO on the Kalman state estimator, JFD with the
    centred Gaussian (200 samples), JFD with the half Gaussian peaked at lag 0. RMSE of the
    force over [onset + settle, end] per variant and level (mean over seeds). The model runs
    eagerly or, with ``compile``, through AOTInductor packages from the service's disk cache
    (the simulation's row, the JFDs' and the GMOs' rows; None: compiled when all are cached)."""
    t0 = time.perf_counter()
    rb = _robot(robot)
    seg = rb.segments[segment]
    params = seg.params
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    steps = int(round(duration_s / dt))
    rate = torch.tensor([torque_rate], dtype=torch.float64)
    f3 = torch.tensor([[force_n[0], force_n[1], 0.0]], dtype=torch.float64)
    s_c = torch.tensor([seg.disk_positions[disk - 1]], dtype=torch.float64)
    levels = list(noise_levels)
    rows_total = len(levels) * seeds
    model, jfd_model = rigid_body_model(params, 1, True), rigid_body_model(params, rows_total, True)
    compile = choose_compile(compile, model, jfd_model,
                             Evaluator(params, rows_total, compile=True))
    if compile:
        model.warm_up()
        jfd_model.warm_up()
    else:  # one eager model serves any number of rows
        model = jfd_model = rigid_body_model(params, 1, False)
    bar = _bar(steps, "noise: simulate", progress)
    run = simulate_batch(params, dt, steps, lambda t: rate * t,
                         lambda t: f3 * (1.0 if t >= onset_s - 1e-9 else 0.0), s_c,
                         model=model, progress=lambda k: bar.update(1))
    bar.close()
    gen = torch.Generator().manual_seed(11)
    pp = torch.tensor(levels, dtype=torch.float64).repeat_interleave(seeds).view(1, -1, 1)
    t_n = len(run.t)
    noise = (torch.rand(t_n, rows_total, 6, generator=gen, dtype=torch.float64) - 0.5) * pp
    q = run.q.expand(t_n, rows_total, 6) + noise
    tau = run.tau.expand(t_n, rows_total, 2).contiguous()
    common = {"dt_s": dt, "compile": compile}
    variants: dict[str, Any] = {}
    for name, src in (("GMO backward", "backward"), ("GMO Kalman", "kalman")):
        kal = {"noise": {"modal_std_per_m": max(max(levels), 1e-4) / math.sqrt(12.0)}}
        variants[name] = MomentumObserver(params, {**common, "gain_per_s": gain_per_s,
                                          "velocity": {"source": src, "kalman": kal}},
                                          batch=rows_total)
    variants["JFD centred"] = JointForceDeviation(params, common, batch=rows_total,
                                                  model=jfd_model)
    variants["JFD half"] = JointForceDeviation(params, {**common, "filter": {
        "centre_samples": 0.0}}, batch=rows_total, model=jfd_model)
    bar = _bar(len(variants) * t_n, "noise: estimate", progress)
    est_r: dict[str, torch.Tensor] = {}
    for name, est in variants.items():
        r, _valid = _run_estimator(est, q, tau, run.t, None, bar)
        if name.startswith("JFD"):
            r = torch.cat([r[1:], r[-1:]], 0)
        est_r[name] = r
    bar.close()
    solver = WrenchSolver(params, seg.disk_positions, batch=rows_total)
    idx = list(range(0, t_n, qp_every))
    t_q = run.t[idx]
    f_true = run.force[idx, 0, :2].numpy()
    window = t_q >= onset_s + settle_s
    rows: list[dict[str, Any]] = []
    series: dict[str, np.ndarray] = {n: np.empty((len(idx), rows_total, 2)) for n in est_r}
    for i, k in enumerate(idx):
        jac = solver.jacobians(q[k])[:, disk - 1]  # at the sensed (noisy) state
        for name, r in est_r.items():
            series[name][i] = solver.solve_at(r[k], jac).wrench[:, :2]
    for name, est in series.items():
        err = est - f_true[:, None, :]
        rmse = np.sqrt((np.linalg.norm(err, axis=-1)[window] ** 2).mean(0))  # (R,)
        for li, lev in enumerate(levels):
            sl = slice(li * seeds, (li + 1) * seeds)
            rows.append({"variant": name, "noise_pp": lev,
                         "force_rmse_n": float(rmse[sl].mean()),
                         "rel_rmse": float(rmse[sl].mean() / np.linalg.norm(force_n))})
    files = [_write_csv(out / "noise_table.csv", rows)]
    files.append(_series_plot(out / "noise_series.png", t_q, f_true, series, levels, seeds))
    return StudyResult("noise", rows, files, time.perf_counter() - t0,
                       {"compiled": compile})


def _series_plot(path: Path, t: np.ndarray, f_true: np.ndarray, series: dict[str, np.ndarray],
                 levels: list[float], seeds: int) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    li = 1 if len(levels) > 1 else 0
    # one colour per estimator in both panels (the legend is drawn in the upper one only)
    colours = {name: f"C{k}" for k, name in enumerate(series)}
    fig, axes = plt.subplots(2, 1, sharex=True, figsize=(8, 6))
    for ax, c, lab in zip(axes, (0, 1), ("f_x", "f_y"), strict=True):
        # noisiest first, so the quieter estimates and the truth stay visible on top
        order = sorted(series, key=lambda n: -float(np.std(series[n][:, li * seeds, c])))
        for name in order:
            ax.plot(t, series[name][:, li * seeds, c], lw=0.8, label=name, alpha=0.8,
                    color=colours[name])
        ax.plot(t, f_true[:, c], "k", lw=1.5, label="true")
        ax.set_ylabel(f"{lab}, N")
        ax.grid(alpha=0.3)
    axes[0].set_title(f"noise {levels[li]:g} (1/m) peak-to-peak on q")
    axes[0].legend(fontsize=7, ncol=3)
    axes[1].set_xlabel("t, s")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# --- localization ---------------------------------------------------------------------------
def localization_study(robot: Robot | str | Path | None = None, out_dir: str | Path = ".",
                       segment: str = "distal", n_poses: int = 8,
                       magnitudes: Sequence[float] = (5.0, 10.0, 25.0, 50.0),
                       n_directions: int = 8, noise_levels: Sequence[float] = (0.0, 1e-3, 2e-3),
                       residual_std: Sequence[float] | None = None,
                       seed: int = 0, progress: bool = True) -> StudyResult:
    """Every disk × direction × magnitude × random pose (q uniform in ±2 1/m): the exact
    generalized force at the true pose, Jacobians at the pose plus uniform noise of each
    peak-to-peak level, and Gaussian noise of ``residual_std[i]`` N·m² on the generalized force
    (default 0, 0.02, 0.04 N·m²: roughly the GMO-on-Kalman residual error at 0 / 0.001 /
    0.002 noise); confusion matrix and accuracy per disk (and for |f| ≥ 10 N at disks 3–6)."""
    t0 = time.perf_counter()
    rb = _robot(robot)
    seg = rb.segments[segment]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    from crguard.segments import dynamics as dyn

    disks = seg.disk_positions
    n_d = len(disks)
    gen = torch.Generator().manual_seed(seed)
    poses = (torch.rand(n_poses, 6, generator=gen, dtype=torch.float64) - 0.5) * 4.0
    angles = np.linspace(0, 2 * np.pi, n_directions, endpoint=False)
    grid = [(p, d, m, a) for p in range(n_poses) for d in range(n_d) for m in magnitudes
            for a in angles]
    rows_n = len(grid)
    pose_idx = torch.tensor([g[0] for g in grid])
    disk_idx = np.array([g[1] for g in grid])
    mags = np.array([g[2] for g in grid])
    q = poses[pose_idx]
    w = torch.zeros(rows_n, 1, 6, dtype=torch.float64)
    w[:, 0, 0] = torch.tensor([g[2] * math.cos(g[3]) for g in grid])
    w[:, 0, 1] = torch.tensor([g[2] * math.sin(g[3]) for g in grid])
    s = torch.tensor(disks[disk_idx], dtype=torch.float64).view(-1, 1)
    kappa = dyn.contact_generalized_force(seg.params, q, s, w)
    solver = WrenchSolver(seg.params, disks, batch=rows_n)
    rows: list[dict[str, Any]] = []
    confusion: dict[float, np.ndarray] = {}
    bar = _bar(len(noise_levels), "localization", progress)
    r_std = [0.02 * lev / 1e-3 for lev in noise_levels] if residual_std is None else residual_std
    for lev, rs in zip(noise_levels, r_std, strict=True):
        qn = q + (torch.rand(q.shape, generator=gen, dtype=torch.float64) - 0.5) * lev
        rn = kappa + rs * torch.randn(kappa.shape, generator=gen, dtype=torch.float64)
        solver.reset()
        loc = solver.localize(rn, solver.jacobians(qn))
        conf = np.zeros((n_d, n_d), dtype=int)
        np.add.at(conf, (disk_idx, loc.disk - 1), 1)
        confusion[lev] = conf
        strong = (mags >= 10.0) & (disk_idx >= 2)
        hit = loc.disk - 1 == disk_idx
        rows.append({"noise_pp": lev, "residual_std": rs, "accuracy": float(hit.mean()),
                     "accuracy_f10_disks3to6": float(hit[strong].mean()),
                     **{f"disk{d + 1}": float(conf[d, d] / conf[d].sum()) for d in range(n_d)}})
        bar.update(1)
    bar.close()
    files = [_write_csv(out / "localization_table.csv", rows)]
    conf_rows = [{"noise_pp": lev, "true_disk": d + 1,
                  **{f"est{e + 1}": int(c[d, e]) for e in range(n_d)}}
                 for lev, c in confusion.items() for d in range(n_d)]
    files.append(_write_csv(out / "localization_confusion.csv", conf_rows))
    files.append(_confusion_plot(out / "localization_confusion.png", confusion))
    return StudyResult("localization", rows, files, time.perf_counter() - t0,
                       {"trials_per_level": rows_n})


def _confusion_plot(path: Path, confusion: dict[float, np.ndarray]) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(confusion), figsize=(4 * len(confusion), 4))
    for ax, (lev, c) in zip(np.atleast_1d(axes), confusion.items(), strict=True):
        ax.imshow(c / np.maximum(c.sum(1, keepdims=True), 1), vmin=0, vmax=1, cmap="viridis")
        ax.set_title(f"noise {lev:g} 1/m p-p")
        ax.set_xlabel("estimated disk")
        ax.set_ylabel("true disk")
        ticks = np.arange(c.shape[0])
        ax.set_xticks(ticks, [str(t + 1) for t in ticks])
        ax.set_yticks(ticks, [str(t + 1) for t in ticks])
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# --- CLI ------------------------------------------------------------------------------------
def _multisegment(argv: list[str]) -> int:
    from .study_multisegment import main as multisegment_main

    return multisegment_main(argv)


#: studies with options of their own: name → (main(argv) -> exit code, one-line help). Register
#: a new one here; `crguard study --help` lists every name in this table.
STUDY_COMMANDS: dict[str, tuple[Callable[[list[str]], int], str]] = {
    "multisegment": (_multisegment, "two-segment replica: per-segment vs coupled "
                                    "(crguard study multisegment --help)"),
}
#: the studies this module runs itself, with the options below
OWN_STUDIES = ("uncertainty", "noise", "localization")


def main(argv: Sequence[str] | None = None) -> int:
    """``crguard study {uncertainty,noise,localization,…} [--robot R] [--out DIR]``; the names
    in `STUDY_COMMANDS` take their own options."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] and argv[0] in STUDY_COMMANDS:
        return STUDY_COMMANDS[argv[0]][0](argv[1:])
    others = "; ".join(f"{name}: {text}" for name, (_, text) in STUDY_COMMANDS.items())
    ap = argparse.ArgumentParser(
        prog="crguard study", description=__doc__.split("\n")[0],
        epilog=f"also: {others}" if others else None)
    ap.add_argument("study", choices=(*OWN_STUDIES, *STUDY_COMMANDS),
                    help="which study: " + ", ".join((*OWN_STUDIES, *STUDY_COMMANDS)))
    ap.add_argument("--robot", type=Path, default=DEFAULT_ROBOT)
    ap.add_argument("--out", type=Path, default=Path("study-out"))
    ap.add_argument("--segment", default="distal")
    ap.add_argument("--dt", type=float, default=1e-3, help="sample period, s")
    how = ap.add_mutually_exclusive_group()
    how.add_argument("--compile", dest="compile", action="store_const", const=True,
                     default=None, help="evaluate the model through AOTInductor packages in "
                     "the service's disk cache (built there once: minutes on 2 cores); "
                     "default: when the study's packages are all cached")
    how.add_argument("--eager", dest="compile", action="store_const", const=False,
                     help="evaluate the model eagerly")
    ap.add_argument("--quick", action="store_true", help="a reduced protocol (smoke test)")
    args = ap.parse_args(argv)
    # the model's tensors are small: a second intra-op thread only contends (here, 4-5× slower
    # on 2 shared cores)
    torch.set_num_threads(1)
    kw: dict[str, Any] = {"robot": args.robot, "out_dir": args.out, "segment": args.segment}
    if args.study == "uncertainty":
        if args.quick:
            kw.update(n_wrenches=3, error_levels=[0.0, 0.2], duration_s=0.2)
        res = uncertainty_study(dt=args.dt, compile=args.compile, **kw)
    elif args.study == "noise":
        if args.quick:
            kw.update(noise_levels=[0.0, 1e-3], seeds=1, duration_s=0.5, onset_s=0.2)
        res = noise_study(dt=args.dt, compile=args.compile, **kw)
    else:
        if args.quick:
            kw.update(n_poses=2, magnitudes=[10.0], n_directions=4)
        res = localization_study(**kw)
    print(res.format_table())
    path = res.extra.get("compiled")
    said = ("" if path is None else "; model compiled (disk-cache packages)" if path
            else "; model eager")
    print(f"{res.name} study: {res.elapsed_s:.1f} s{said}; wrote "
          + ", ".join(map(str, res.files)))
    return 0
