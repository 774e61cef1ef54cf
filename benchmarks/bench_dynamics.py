"""Benchmark: one real-time cycle's model evaluation and batched per-state cost.

One cycle = ``M``, ``Cᵀq̇``, ``G``, ``Kq`` and tendon friction for both reference segments in
one batched call (what the momentum observer needs each sample). Runs on one CPU thread.
The compiled evaluator's default backend (AOTInductor packages, ``segments/aot.py``) is timed
beside ``torch.compile`` (dynamo) in the same process, and the service's model call (the coupled
chain with its frames and disk Jacobians, batch 1) after them. Prints progress lines, then one
JSON object as the last line. Like the service, it keeps freed heap memory in the process
(``configs/realtime.py``; ``--default-malloc`` to compare).

    python benchmarks/bench_dynamics.py [--calls 5000] [--batches 1,64,1024,4096] [--eager]
                                        [--no-dynamo] [--no-chain] [--default-malloc]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from crguard.configs.realtime import keep_heap
from crguard.segments import Robot, load_robot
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


def _args() -> argparse.Namespace:
    """The command line."""
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--calls", type=int, default=5000)
    ap.add_argument("--batches", default="1,64,1024,4096")
    ap.add_argument("--eager", action="store_true", help="skip compilation")
    ap.add_argument("--no-dynamo", action="store_true",
                    help="skip the torch.compile (dynamo) comparison")
    ap.add_argument("--no-chain", action="store_true", help="skip the coupled-chain cycle")
    ap.add_argument("--default-malloc", action="store_true",
                    help="leave glibc's heap trimming on (the service turns it off: "
                         "loop.keep_heap, crguard.configs.realtime)")
    return ap.parse_args()


def _two_segments(robot: Robot, compile_: bool, dynamo: bool, calls: int) -> dict[str, object]:
    """The two-segment cycle: compile time, s, and per-call µs of the default backend, eager
    and (``dynamo``) torch.compile, the compiled backends in interleaved rounds."""
    result: dict[str, object] = {}
    stacked = robot.stacked_params(["proximal", "distal"])
    ev = Evaluator(stacked, batch=2, compile=compile_)
    result["compile_s_two_segments"] = round(ev.warm_up(), 1)
    q, qd, tau = _states(2)
    runners: dict[str, Callable[[], object]] = {"main": lambda: ev.cycle(q, qd, tau)}
    eager = Evaluator(stacked, batch=2, compile=False)
    if compile_ and dynamo:
        dyn_ev = Evaluator(stacked, batch=2, compile=True, backend="dynamo")
        result["compile_s_two_segments_dynamo"] = round(dyn_ev.warm_up(), 1)
        runners["dynamo"] = lambda: dyn_ev.cycle(q, qd, tau)
    # interleaved rounds: the backends see the same machine load
    times: dict[str, list[np.ndarray]] = {k: [] for k in runners}
    for _ in range(3):
        for key, fn in runners.items():
            times[key].append(_time_calls(fn, max(1, calls // 3)))
    t = np.concatenate(times["main"])
    t_eager = _time_calls(lambda: eager.cycle(q, qd, tau), max(200, calls // 25))
    result.update(
        backend=ev.backend,
        cycle_eval_two_segments_p50_us=round(float(np.median(t)), 1),
        cycle_eval_two_segments_p99_us=round(float(np.percentile(t, 99)), 1),
        cycle_eval_two_segments_max_us=round(float(t.max()), 1),
        cycle_eval_two_segments_eager_p50_us=round(float(np.median(t_eager)), 1),
        cycle_calls=int(t.size),
    )
    print(f"two-segment cycle ({ev.backend}): p50 {np.median(t):.1f} µs, "
          f"p99 {np.percentile(t, 99):.1f} µs (eager p50 {np.median(t_eager):.1f} µs)",
          flush=True)
    if "dynamo" in times:
        td = np.concatenate(times["dynamo"])
        result["cycle_eval_two_segments_dynamo_p50_us"] = round(float(np.median(td)), 1)
        result["cycle_eval_two_segments_dynamo_p99_us"] = round(float(np.percentile(td, 99)), 1)
        result["dynamo_over_aot_p50"] = round(float(np.median(td) / np.median(t)), 2)
        print(f"  torch.compile (dynamo), same rounds: p50 {np.median(td):.1f} µs", flush=True)
    return result


def _chain_cycle(robot: Robot, compile_: bool, calls: int) -> dict[str, object]:
    """The service's model call: the coupled chain with its geometry, batch 1; compile time,
    s, and per-call µs."""
    chain = robot.chain()
    ev_c = Evaluator(chain, batch=1, compile=compile_, geometry=compile_)
    result: dict[str, object] = {"compile_s_chain": round(ev_c.warm_up(), 1)}
    g = torch.Generator().manual_seed(3)
    qc = 2 * torch.rand(1, chain.n_coords, generator=g, dtype=torch.float64) - 1
    qdc = 2 * torch.rand(1, chain.n_coords, generator=g, dtype=torch.float64) - 1
    tauc = torch.zeros(1, int(chain.capstan_jac.shape[-2]), dtype=torch.float64)
    tc = _time_calls(lambda: ev_c.cycle(qc, qdc, tauc), max(200, calls // 2))
    result["cycle_eval_chain_p50_us"] = round(float(np.median(tc)), 1)
    result["cycle_eval_chain_p99_us"] = round(float(np.percentile(tc, 99)), 1)
    print(f"coupled chain cycle with geometry (batch 1): p50 {np.median(tc):.1f} µs, "
          f"p99 {np.percentile(tc, 99):.1f} µs", flush=True)
    return result


def _per_state(robot: Robot, compile_: bool, batches: list[int]) -> dict[str, float]:
    """Median µs per state of the distal segment's batched cycle, by batch size."""
    per_state: dict[str, float] = {}
    distal = robot.segments["distal"].params
    for b in batches:
        evb = Evaluator(distal, batch=b, compile=compile_)
        evb.warm_up()
        qb, qdb, taub = _states(b, seed=b)
        calls = max(20, min(2000, 200_000 // b))
        tb = _time_calls(lambda: evb.cycle(qb, qdb, taub), calls)  # noqa: B023
        per_state[str(b)] = float(np.median(tb)) / b
        print(f"batch {b}: {np.median(tb):.1f} µs per call, {per_state[str(b)]:.2f} µs per state",
              flush=True)
    return per_state


def main() -> None:
    args = _args()
    torch.set_num_threads(1)
    kept = False if args.default_malloc else keep_heap()
    compile_ = not args.eager
    robot = load_robot(REFERENCE)
    result: dict[str, object] = {"compiled": compile_, "threads": 1,
                                 "machine": platform.processor() or platform.machine(),
                                 "torch": torch.__version__, "keep_heap": kept}
    result.update(_two_segments(robot, compile_, not args.no_dynamo, args.calls))
    if not args.no_chain:
        result.update(_chain_cycle(robot, compile_, args.calls))

    per_state = _per_state(robot, compile_, [int(x) for x in args.batches.split(",")])
    result["per_state_us"] = {k: round(v, 3) for k, v in per_state.items()}
    if "1024" in per_state:
        result["per_state_us_b1024"] = round(per_state["1024"], 3)
        if "1" in per_state:
            result["per_state_speedup_b1024"] = round(per_state["1"] / per_state["1024"], 1)
    result["targets"] = {"cycle_eval_two_segments_p50_us": 250, "per_state_us_b1024": 20}
    result["malloc_tunables"] = os.environ.get("GLIBC_TUNABLES")
    print(json.dumps(result))


if __name__ == "__main__":
    # as the `crguard` command does: glibc's malloc tunable, set by re-executing this script
    # once (crguard.configs.process_env; CRGUARD_MALLOC_TUNABLES=off runs without it)
    from crguard.configs.process_env import reexec_with_malloc_tunables

    reexec_with_malloc_tunables()
    main()
