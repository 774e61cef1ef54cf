"""Why the GMO and Kalman updates exist in numpy and in torch: each timed both ways, µs a call.

The per-cycle service path runs P = 2 segment rows; the offline batched path (studies,
calibration, replay of many settings) runs hundreds of rows at once. Each update is timed on
both backends at both sizes, interleaved call by call so machine load hits both alike:

- the Kalman state estimator's ``update`` (``backend='numpy'`` against ``backend='torch'``);
- the momentum observer's ``step`` with its numpy update (``numpy_update``, the CPU default)
  against the torch update (``numpy_update = None``), both on model terms evaluated once
  beforehand (``terms=``, as a replay gives them), so what is timed is the observer's own
  work around the model call, which the service adds to its model evaluation every cycle.

Reports medians and 99th percentiles and the torch / numpy ratio of the medians per size.
Where CUDA is present, the torch updates are timed on it too at the batched size
(``*_cuda``): the numpy path runs on the CPU only. The last line printed is one JSON object.

    python benchmarks/bench_backends.py [--iters 2000] [--batch 256] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch

from crguard.estimators.config import GmoConfig, VelocityConfig
from crguard.estimators.gmo import MomentumObserver
from crguard.estimators.model_terms import ObserverTerms, TermsEvaluator
from crguard.estimators.state_estimation import KalmanStateEstimator
from crguard.segments import SegmentParams, load_robot
from crguard.segments.params import stack_params

ROBOT = Path(__file__).resolve().parents[1] / "configs" / "robots" / "reference.yaml"
WARM_UP = 50  # calls per backend before timing starts


def stats(samples: list[float]) -> dict[str, float]:
    a = np.asarray(samples) * 1e6
    return {"median_us": round(float(np.median(a)), 1),
            "p99_us": round(float(np.percentile(a, 99)), 1)}


def time_kalman(params: SegmentParams, sensing: torch.Tensor, rows: int, iters: int
                ) -> dict[str, object]:
    """``update`` + ``observe_terms`` on both backends over ``rows`` stacked segments."""
    params = stack_params([params] * rows)
    sensing = sensing.expand(rows, -1, -1).contiguous()
    filters = {b: KalmanStateEstimator(params, sensing_matrix=sensing, backend=b)
               for b in ("numpy", "torch")}
    n = params.n_coords
    gen = torch.Generator().manual_seed(0)
    q0 = 0.3 * torch.randn(rows, n, generator=gen, dtype=torch.float64)
    tau = torch.zeros(rows, 2, dtype=torch.float64)
    with torch.no_grad():
        terms = TermsEvaluator(params, rows)(q0, torch.zeros_like(q0), tau)
    readings = [filters["torch"].readings(q0 + 1e-4 * k) for k in range(16)]
    times: dict[str, list[float]] = {b: [] for b in filters}
    for k in range(iters + WARM_UP):
        for b, kf in filters.items():
            t0 = time.perf_counter()
            kf.update(readings[k % len(readings)], tau)
            t1 = time.perf_counter()
            kf.observe_terms(terms.mass, terms.beta)
            if k >= WARM_UP:
                times[b].append(t1 - t0)
    return _compare(times)


def time_gmo(params: SegmentParams, rows: int, iters: int) -> dict[str, object]:
    """The observer's ``step`` with the numpy update and with the torch update."""
    params = stack_params([params] * rows)
    cfg = GmoConfig(velocity=VelocityConfig(source="given"), compile=False)
    n = params.n_coords
    gen = torch.Generator().manual_seed(1)
    q = [0.3 * torch.randn(rows, n, generator=gen, dtype=torch.float64) for _ in range(16)]
    qd = torch.zeros(rows, n, dtype=torch.float64)
    tau = torch.zeros(rows, 2, dtype=torch.float64)
    with torch.no_grad():
        fixed = TermsEvaluator(params, rows)(q[0], qd, tau)

    def terms(q: torch.Tensor, qd: torch.Tensor, tau: torch.Tensor) -> ObserverTerms:
        return fixed

    observers = {b: MomentumObserver(params, cfg, batch=rows, terms=terms)
                 for b in ("numpy", "torch")}
    observers["torch"].numpy_update = None
    times: dict[str, list[float]] = {b: [] for b in observers}
    with torch.no_grad():
        for k in range(iters + WARM_UP):
            for b, obs in observers.items():
                t0 = time.perf_counter()
                obs.step(k * obs.dt, q[k % len(q)], tau, qd)
                if k >= WARM_UP:
                    times[b].append(time.perf_counter() - t0)
    return _compare(times)


def time_cuda(params: SegmentParams, sensing: torch.Tensor, rows: int, iters: int
              ) -> dict[str, object]:
    """The torch Kalman update and GMO step on CUDA at ``rows`` (synchronized per call)."""
    dev = torch.device("cuda")
    params = stack_params([params] * rows).to(device=dev)
    kf = KalmanStateEstimator(params, sensing_matrix=sensing.expand(rows, -1, -1).to(dev),
                              backend="torch")
    n = params.n_coords
    q0 = 0.3 * torch.randn(rows, n, dtype=torch.float64, device=dev)
    qd = torch.zeros(rows, n, dtype=torch.float64, device=dev)
    tau = torch.zeros(rows, 2, dtype=torch.float64, device=dev)
    with torch.no_grad():
        fixed = TermsEvaluator(params, rows)(q0, qd, tau)
    obs = MomentumObserver(params, GmoConfig(velocity=VelocityConfig(source="given"),
                                             compile=False), batch=rows,
                           terms=lambda q, v, t: fixed)
    z = kf.readings(q0)
    times: dict[str, list[float]] = {"kalman": [], "gmo": []}
    with torch.no_grad():
        for k in range(iters + WARM_UP):
            torch.cuda.synchronize()
            t0 = time.perf_counter()
            kf.update(z, tau)
            torch.cuda.synchronize()
            t1 = time.perf_counter()
            kf.observe_terms(fixed.mass, fixed.beta)
            obs.step(k * obs.dt, q0, tau, qd)
            torch.cuda.synchronize()
            t2 = time.perf_counter()
            if k >= WARM_UP:
                times["kalman"].append(t1 - t0)
                times["gmo"].append(t2 - t1)
    return {k: stats(v) for k, v in times.items()}


def _compare(times: dict[str, list[float]]) -> dict[str, object]:
    out: dict[str, object] = {b: stats(t) for b, t in times.items()}
    numpy_us = float(np.median(times["numpy"])) * 1e6
    torch_us = float(np.median(times["torch"])) * 1e6
    out["torch_over_numpy"] = round(torch_us / numpy_us, 2)
    out["numpy_saves_us"] = round(torch_us - numpy_us, 1)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iters", type=int, default=2000)
    ap.add_argument("--batch", type=int, default=256, help="rows of the batched case")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    robot = load_robot(ROBOT)
    names = list(robot.segments)
    distal = robot.segments[names[-1]]
    sensing = torch.as_tensor(distal.sensor.matrix).unsqueeze(0)
    result: dict[str, object] = {"iters": args.iters, "threads": args.threads,
                                 "load_1min_start": round(os.getloadavg()[0], 2)}
    for rows, iters in ((2, args.iters), (args.batch, max(50, args.iters // 10))):
        result[f"kalman_p{rows}"] = time_kalman(distal.params, sensing, rows, iters)
        result[f"gmo_p{rows}"] = time_gmo(distal.params, rows, iters)
    if torch.cuda.is_available():
        result[f"cuda_p{args.batch}"] = time_cuda(distal.params, sensing, args.batch,
                                                  args.iters // 10)
    result["load_1min_end"] = round(os.getloadavg()[0], 2)
    for key, value in result.items():
        print(f"{key}: {value}")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
