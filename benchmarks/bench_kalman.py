"""Kalman state estimator benchmark: one ``update`` (and one ``observe_terms``) at P = 2, µs.

Both reference segments stacked, as the service runs them, with their sensing matrices; the
numpy (CPU default) and the torch backends are timed side by side in one loop, interleaved
call by call so machine load hits both alike. Model terms come from the eager model at a fixed
state (the update's cost does not depend on them). Reports medians and 99th percentiles of
per-call wall time and the torch / numpy ratio of the medians, then the numpy update again in
a loop of its own (``update_numpy_alone``: warm caches, no torch call in between; the
interleaved figure is closer to the service loop, where model evaluation runs between two
updates). The last line printed is one JSON object.

    python benchmarks/bench_kalman.py [--iters 5000] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np
import torch

from crguard.estimators.model_terms import TermsEvaluator
from crguard.estimators.state_estimation import KalmanStateEstimator
from crguard.segments import load_robot

ROBOT = Path(__file__).resolve().parents[1] / "configs" / "robots" / "reference.yaml"


def stats(samples: list[float]) -> dict[str, float]:
    a = np.asarray(samples) * 1e6
    return {"median_us": round(float(np.median(a)), 1),
            "p99_us": round(float(np.percentile(a, 99)), 1)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--iters", type=int, default=5000)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    robot = load_robot(ROBOT)
    names = list(robot.segments)
    params = robot.stacked_params(names)
    sensing = torch.stack([torch.as_tensor(robot.segments[s].sensor.matrix) for s in names])
    filters = {b: KalmanStateEstimator(params, sensing_matrix=sensing, backend=b)
               for b in ("numpy", "torch")}
    p, n = len(names), params.n_coords
    gen = torch.Generator().manual_seed(0)
    q0 = 0.3 * torch.randn(p, n, generator=gen, dtype=torch.float64)
    tau = torch.zeros(p, 2, dtype=torch.float64)
    with torch.no_grad():
        terms = TermsEvaluator(params, p)(q0, torch.zeros_like(q0), tau)
    readings = [filters["torch"].readings(q0 + 1e-4 * k * torch.ones(p, n, dtype=torch.float64))
                for k in range(64)]
    update: dict[str, list[float]] = {b: [] for b in filters}
    observe: dict[str, list[float]] = {b: [] for b in filters}
    for k in range(args.iters + 100):
        z = readings[k % len(readings)]
        for b, kf in filters.items():
            t0 = time.perf_counter()
            kf.update(z, tau)
            t1 = time.perf_counter()
            kf.observe_terms(terms.mass, terms.beta)
            t2 = time.perf_counter()
            if k >= 100:  # warm-up
                update[b].append(t1 - t0)
                observe[b].append(t2 - t1)
    result: dict[str, object] = {
        "segments": p, "state_size": 3 * n, "iters": args.iters, "threads": args.threads,
        "load_1min": round(os.getloadavg()[0], 2),
    }
    for b in filters:
        result[f"update_{b}"] = stats(update[b])
        result[f"observe_terms_{b}"] = stats(observe[b])
    result["update_torch_over_numpy"] = round(
        float(np.median(update["torch"]) / np.median(update["numpy"])), 2)
    alone: list[float] = []
    kf = filters["numpy"]
    for k in range(args.iters):
        t0 = time.perf_counter()
        kf.update(readings[k % len(readings)], tau)
        alone.append(time.perf_counter() - t0)
        kf.observe_terms(terms.mass, terms.beta)
    result["update_numpy_alone"] = stats(alone)
    for key, value in result.items():
        print(f"{key}: {value}")
    print(json.dumps(result))


if __name__ == "__main__":
    main()
