"""Benchmark: one real-time cycle's model evaluation and batched per-state cost.

One cycle = ``M``, ``Cᵀq̇``, ``G``, ``Kq`` and tendon friction for both reference segments in
one batched call (what the momentum observer needs each sample). Runs on one CPU thread.
Prints progress lines, then one JSON object as the last line.

    python benchmarks/bench_dynamics.py [--calls 5000] [--batches 1,64,1024,4096] [--eager]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np
import torch

from crguard.segments import load_robot
from crguard.segments.evaluator import Evaluator

REFERENCE = Path(__file__).resolve().parents[1] / "configs" / "robots" / "reference.yaml"


def _time_calls(fn, calls: int) -> np.ndarray:  # type: ignore[no-untyped-def]
    for _ in range(min(50, calls)):
        fn()
    out = np.empty(calls)
    for i in range(calls):
        t0 = time.perf_counter_ns()
        fn()
        out[i] = (time.perf_counter_ns() - t0) / 1000.0
    return out


def _states(batch: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    q = 2 * (2 * torch.rand(batch, 6, generator=g, dtype=torch.float64) - 1)
    qd = 2 * torch.rand(batch, 6, generator=g, dtype=torch.float64) - 1
    tau = 2 * torch.rand(batch, 2, generator=g, dtype=torch.float64) - 1
    return q, qd, tau


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--calls", type=int, default=5000)
    ap.add_argument("--batches", default="1,64,1024,4096")
    ap.add_argument("--eager", action="store_true", help="skip torch.compile")
    args = ap.parse_args()
    torch.set_num_threads(1)
    compile_ = not args.eager
    robot = load_robot(REFERENCE)
    result: dict[str, object] = {"compiled": compile_, "threads": 1,
                                 "machine": platform.processor() or platform.machine(),
                                 "torch": torch.__version__}

    stacked = robot.stacked_params(["proximal", "distal"])
    ev = Evaluator(stacked, batch=2, compile=compile_)
    result["compile_s_two_segments"] = round(ev.warm_up(), 1)
    q, qd, tau = _states(2)
    t = _time_calls(lambda: ev.cycle(q, qd, tau), args.calls)
    eager = Evaluator(stacked, batch=2, compile=False)
    t_eager = _time_calls(lambda: eager.cycle(q, qd, tau), max(200, args.calls // 25))
    result.update(
        cycle_eval_two_segments_p50_us=round(float(np.median(t)), 1),
        cycle_eval_two_segments_p99_us=round(float(np.percentile(t, 99)), 1),
        cycle_eval_two_segments_max_us=round(float(t.max()), 1),
        cycle_eval_two_segments_eager_p50_us=round(float(np.median(t_eager)), 1),
        cycle_calls=args.calls,
    )
    print(f"two-segment cycle: p50 {np.median(t):.1f} µs, p99 {np.percentile(t, 99):.1f} µs "
          f"(eager p50 {np.median(t_eager):.1f} µs)", flush=True)

    per_state: dict[str, float] = {}
    distal = robot.segments["distal"].params
    for b in [int(x) for x in args.batches.split(",")]:
        evb = Evaluator(distal, batch=b, compile=compile_)
        evb.warm_up()
        qb, qdb, taub = _states(b, seed=b)
        calls = max(20, min(2000, 200_000 // b))
        tb = _time_calls(lambda: evb.cycle(qb, qdb, taub), calls)  # noqa: B023
        per_state[str(b)] = float(np.median(tb)) / b
        print(f"batch {b}: {np.median(tb):.1f} µs per call, {per_state[str(b)]:.2f} µs per state",
              flush=True)
    result["per_state_us"] = {k: round(v, 3) for k, v in per_state.items()}
    if "1024" in per_state:
        result["per_state_us_b1024"] = round(per_state["1024"], 3)
        if "1" in per_state:
            result["per_state_speedup_b1024"] = round(per_state["1"] / per_state["1024"], 1)
    result["targets"] = {"cycle_eval_two_segments_p50_us": 250, "per_state_us_b1024": 20}
    print(json.dumps(result))


if __name__ == "__main__":
    main()
