"""Calibration from a chirp (`crguard calibrate`): accuracy, interval coverage and wall time.

    python benchmarks/bench_calibrate.py [--segment distal] [--runs 20] [--params EI_x,EI_y,mu]
        [--sweep 6.0] [--ei 0.30] [--mu 0.50] [--seed 0] [--eager]

Draws ``--runs`` robots from the shipped robot file (EI_x and EI_y each within ±``--ei``, each
capstan's μ within ±``--mu``, seeded), records the chirp on each with the detection suite's
plant (full nonlinear coupled chain, tendon friction, capstan PD controller, string encoders
with 0.1 mm noise, motor encoders, current noise), then fits every recording from the
unchanged robot file, all fits side by side. Then times one calibration alone, as a user runs
it: ``crguard calibrate`` on the first recording written as a replay CSV, in a subprocess.

Prints one line per run and, as its last line, one JSON object: ``ei_error_max_pct`` and
``mu_error_max_pct`` (the largest |fitted − true| / true over the runs), ``ci_coverage`` (the
fraction of runs whose 95 % intervals hold every true value), ``wall_s`` (the one calibration
alone, 6 s chirp), ``fits_wall_s`` (all runs' fits together), ``record_s`` and the settings.
The compiled model package is built on first use (minutes) and cached; ``compile_s`` says
how long loading or building it took in this run.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from crguard.configs import shipped
from crguard.segments import Robot
from crguard.segments.chain import chain_params
from crguard.segments.draws import ChainDynamics, stack_chains
from crguard.supervisor.calibration.chirp import ChirpSpec
from crguard.supervisor.calibration.parameters import parse_parameters
from crguard.supervisor.calibration.simulate import CHUNK, write_recording
from crguard.supervisor.calibration.study import chirp_recordings, draw_truths, fit_together
from crguard.supervisor.config import load_service_config
from crguard.supervisor.detection.plant import gravity_for


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--segment", default="distal")
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--params", default="EI_x,EI_y,mu")
    ap.add_argument("--sweep", type=float, default=6.0, help="chirp sweep time, s")
    ap.add_argument("--ei", type=float, default=0.30)
    ap.add_argument("--mu", type=float, default=0.50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-nfev", type=int, default=30)
    ap.add_argument("--eager", action="store_true", help="no compiled package (slow)")
    ap.add_argument("--no-cli", action="store_true", help="skip the timed `crguard calibrate`")
    args = ap.parse_args()
    torch.set_num_threads(1)
    compile = not args.eager
    config = shipped("service", "sim.yaml")
    cfg = load_service_config(config).robot
    params = parse_parameters(args.params, cfg, args.segment)
    spec = ChirpSpec(sweep_s=args.sweep)

    t0 = time.perf_counter()  # load (or build) the compiled package: one step of the model
    stacked = stack_chains([chain_params(cfg)] * CHUNK)
    q = torch.zeros(CHUNK, stacked.n_coords, dtype=torch.float64)
    ChainDynamics(stacked, compile=compile, chunk=CHUNK).step(
        q, q, torch.zeros(CHUNK, 4, dtype=torch.float64),
        gravity_for(Robot(cfg), "mounted", CHUNK), q, 1e-4)
    compile_s = time.perf_counter() - t0

    truths, values = draw_truths(cfg, params, args.runs, args.ei, args.mu, args.seed)
    t0 = time.perf_counter()
    recs = chirp_recordings(cfg, truths, args.segment, spec, seed=args.seed, compile=compile)
    record_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    results = fit_together(cfg, params, recs, compile=compile, max_nfev=args.max_nfev)
    fits_wall = time.perf_counter() - t0

    err = np.array([100.0 * (r.values - v) / v for r, v in zip(results, values, strict=True)])
    covered = []
    for i, (r, v) in enumerate(zip(results, values, strict=True)):
        lo, hi = r.interval()
        inside = (lo <= v) & (v <= hi)
        covered.append(bool(inside.all()))
        cells = "  ".join(f"{p.name.split('.')[-1]} {v[j]:.4g}->{r.values[j]:.4g} "
                          f"({err[i, j]:+.2f}%{'' if inside[j] else ' OUT'})"
                          for j, p in enumerate(params))
        print(f"run {i:2d}: {cells}  nfev {r.nfev}"
              + ("" if r.good else f"  PROBLEMS: {'; '.join(r.problems)}"), flush=True)
    is_mu = np.array([".mu" in p.name for p in params])

    wall = None
    if not args.no_cli:
        with tempfile.TemporaryDirectory() as tmp:
            data = Path(tmp) / "chirp.csv"
            write_recording(data, recs[0], cfg)
            cmd = [sys.executable, "-m", "crguard.supervisor", "calibrate", str(data),
                   "--config", str(config), "--segment", args.segment, "--params", args.params,
                   "--out", str(Path(tmp) / "overlay.yaml"), "--no-progress"]
            if args.eager:
                cmd.append("--eager")
            t0 = time.perf_counter()
            done = subprocess.run(cmd, capture_output=True, text=True)
            wall = time.perf_counter() - t0
            print(done.stdout + done.stderr, flush=True)
            if done.returncode != 0:
                print(f"crguard calibrate exited {done.returncode}", flush=True)

    out = {"segment": args.segment, "params": [p.name for p in params], "runs": args.runs,
           "sweep_s": args.sweep, "ei_spread": args.ei, "mu_spread": args.mu,
           "ei_error_max_pct": float(np.abs(err[:, ~is_mu]).max()) if (~is_mu).any() else None,
           "mu_error_max_pct": float(np.abs(err[:, is_mu]).max()) if is_mu.any() else None,
           "ci_coverage": float(np.mean(covered)),
           "good_fits": int(sum(r.good for r in results)),
           "nfev_median": float(np.median([r.nfev for r in results])),
           "wall_s": wall, "fits_wall_s": fits_wall, "record_s": record_s,
           "compile_s": compile_s, "compiled": compile,
           "torch_threads": torch.get_num_threads()}
    print(json.dumps(out))


if __name__ == "__main__":
    main()
