"""Benchmark of the estimators' real-time path; prints one JSON object last.

Measured on the reference robot (both segments stacked, P = 2, as the service runs them) with
medians and 99th percentiles of per-call wall time, µs:

- ``gmo_step`` — one MomentumObserver step (one batched model call + the observer update);
- ``jfd_step`` — one JointForceDeviation step (model terms + Ṁ, Gaussian FIR of 200);
- ``qp`` — the known-location wrench QP of one segment (point contact, proxsuite, warm start);
- ``localize6`` — localization of one segment over its 6 disks, given the disk Jacobians
  (the cycle already has the kinematics); ``jacobians6`` — those Jacobians from q;
- ``slsqp_over_proxsuite`` — scipy SLSQP time over proxsuite time on the same QPs;
- ``uncertainty_study_s`` — the Table 5 protocol end to end (``--skip-study``: null), eager
  or with ``--study-compile`` (compile time included); ``uncertainty_study_phases_s`` its
  compile, simulation, GMO, JFD and QP seconds.

Usage: ``python benchmarks/bench_estimators.py [--iters N] [--skip-study] [--study-compile]
[--threads T]``.
"""

from __future__ import annotations

import argparse
import json
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from scipy.optimize import minimize

from crguard.estimators.gmo import MomentumObserver
from crguard.estimators.jfd import JointForceDeviation
from crguard.estimators.wrench import WrenchSolver
from crguard.segments import SegmentParams, load_robot
from crguard.segments import dynamics as dyn

ROBOT = Path(__file__).resolve().parents[1] / "configs" / "robots" / "reference.yaml"


def percentiles(samples: list[float]) -> tuple[float, float]:
    a = np.asarray(samples) * 1e6
    return float(np.median(a)), float(np.percentile(a, 99))


def timed(fn, iters: int, warm: int = 5) -> list[float]:  # type: ignore[no-untyped-def]
    for _ in range(warm):
        fn()
    out = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def _args() -> argparse.Namespace:
    """The command line."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--iters", type=int, default=200)
    ap.add_argument("--skip-study", action="store_true")
    ap.add_argument("--study-compile", action="store_true",
                    help="run the uncertainty study with the compiled model")
    ap.add_argument("--threads", type=int, default=1,
                    help="torch intra-op threads (1: tiny tensors only contend)")
    return ap.parse_args()


def _observer_steps(params: SegmentParams, names: list[str], q0: torch.Tensor,
                    tau: torch.Tensor, iters: int) -> dict[str, object]:
    """Per-step times of the GMO and the JFD on the stacked segments, µs."""
    out: dict[str, object] = {}
    gmo = MomentumObserver(params, {"gain_per_s": 20.0}, segment_names=names)
    jfd = JointForceDeviation(params, segment_names=names)
    for name, est in (("gmo", gmo), ("jfd", jfd)):
        k = [0]

        def step(est=est, k=k):  # type: ignore[no-untyped-def]
            k[0] += 1
            est.step(k[0] * 1e-3, q0 + 1e-4 * k[0], tau)

        p50, p99 = percentiles(timed(step, iters))
        out[f"{name}_step_p50_us"], out[f"{name}_step_p99_us"] = p50, p99
    return out


def _wrench_times(ws: WrenchSolver, q: torch.Tensor, kappa: np.ndarray, jac: torch.Tensor,
                  iters: int) -> dict[str, object]:
    """Times of the known-location QP, the localization over the 6 disks and the disk
    Jacobians of one segment, µs."""
    out: dict[str, object] = {}
    jac4 = jac[:, 3]
    noise = np.random.default_rng(0).normal(scale=1e-3, size=(iters + 10, 1, 6))
    i = [0]

    def qp() -> None:
        i[0] += 1
        ws.solve_at(kappa + noise[i[0] % len(noise)], jac4)

    out["qp_p50_us"], out["qp_p99_us"] = percentiles(timed(qp, iters))
    ws.build_localization()

    def loc() -> None:
        i[0] += 1
        ws.localize(kappa + noise[i[0] % len(noise)], jac)

    out["localize6_p50_us"], out["localize6_p99_us"] = percentiles(timed(loc, iters))
    out["jacobians6_p50_us"], out["jacobians6_p99_us"] = percentiles(
        timed(lambda: ws.jacobians(q), max(20, iters // 4)))
    return out


def _slsqp_vs_proxsuite(seg: Any, kappa: np.ndarray, jac4: torch.Tensor) -> dict[str, object]:
    """SLSQP vs proxsuite on the same bounded QPs (15 N box, a 25 N force: a bound active):
    solver against solver, both given H, g (the proxsuite QP built once, warm-started)."""
    out: dict[str, object] = {}
    bounded = WrenchSolver(seg.params, seg.disk_positions, {"force_bound_n": 15.0})
    a = bounded.design(jac4)[0]
    r = kappa[0] * 1.25
    eps = bounded.config.regularization
    h = a.T @ a + eps * np.eye(2)
    g = -a.T @ r
    qp_obj = bounded._arbitrary[0]

    def prox() -> None:
        qp_obj.update(H=h, g=g, update_preconditioner=True)
        qp_obj.solve()

    def slsqp() -> None:
        minimize(lambda x: 0.5 * x @ h @ x + g @ x, np.zeros(2), jac=lambda x: h @ x + g,
                 method="SLSQP", bounds=list(zip(bounded.lb, bounded.ub, strict=True)),
                 options={"ftol": 1e-12, "maxiter": 200})

    t_sl = timed(slsqp, 100)
    t_px = timed(prox, 100)
    t_e2e = timed(lambda: bounded.solve_at(r[None], jac4), 100)
    x_sl = minimize(lambda x: 0.5 * x @ h @ x + g @ x, np.zeros(2), jac=lambda x: h @ x + g,
                    method="SLSQP", bounds=list(zip(bounded.lb, bounded.ub, strict=True)),
                    options={"ftol": 1e-12, "maxiter": 200}).x
    prox()
    out["slsqp_vs_proxsuite_max_diff_n"] = float(np.abs(np.asarray(qp_obj.results.x) - x_sl).max())
    out["slsqp_p50_us"] = percentiles(t_sl)[0]
    out["proxsuite_p50_us"] = percentiles(t_px)[0]
    out["proxsuite_solve_at_p50_us"] = percentiles(t_e2e)[0]
    out["slsqp_over_proxsuite"] = float(np.median(t_sl) / np.median(t_px))
    out["slsqp_over_proxsuite_solve_at"] = float(np.median(t_sl) / np.median(t_e2e))
    return out


def _study(robot: Any, skip: bool, compile_: bool) -> dict[str, object]:
    """The uncertainty study end to end, s, with its phases (null when skipped)."""
    if skip:
        return {"uncertainty_study_s": None}
    import tempfile

    from crguard.estimators.offline.studies import uncertainty_study

    with tempfile.TemporaryDirectory() as tmp:
        res = uncertainty_study(robot, tmp, compile=compile_, progress=False)
    return {"uncertainty_study_s": res.elapsed_s, "uncertainty_study_compiled": compile_,
            "uncertainty_study_phases_s": res.extra["phases_s"]}


def main() -> None:
    args = _args()
    warnings.filterwarnings("ignore")
    torch.set_num_threads(args.threads)
    robot = load_robot(ROBOT)
    names = ["proximal", "distal"]
    params = robot.stacked_params(names)
    gen = torch.Generator().manual_seed(0)
    q0 = (torch.rand(2, 6, generator=gen, dtype=torch.float64) - 0.5)
    tau = torch.tensor([[0.5, -0.3], [0.2, 0.4]], dtype=torch.float64)
    out: dict[str, object] = {"threads": args.threads, "segments": 2}
    out.update(_observer_steps(params, names, q0, tau, args.iters))

    seg = robot.segments["distal"]
    ws = WrenchSolver(seg.params, seg.disk_positions)
    q = q0[1:2] * 2.0
    jac = ws.jacobians(q)
    w = torch.zeros(1, 1, 6, dtype=torch.float64)
    w[0, 0, :2] = torch.tensor([20.0, -15.0])
    kappa = dyn.contact_generalized_force(seg.params, q, torch.tensor([[seg.disk_positions[3]]],
                                          dtype=torch.float64), w).numpy()
    out.update(_wrench_times(ws, q, kappa, jac, args.iters))
    out.update(_slsqp_vs_proxsuite(seg, kappa, jac[:, 3]))
    out.update(_study(robot, args.skip_study, args.study_compile))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
