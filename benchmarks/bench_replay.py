"""`crguard replay` speed as a multiple of real time, per velocity source, on one core.

    python benchmarks/bench_replay.py [--seconds 1.5] [--repeats 3] [--no-cold]

Simulates the reference distal segment (`estimators.scenarios.simulate_contact`: RK4 at 2 ms,
sampled at 1 kHz; capstan torques ramping at 1.2 and −0.8 N·m/s; [20, −15] N at disk 4 from
the middle of the run), reads it through the string encoders with the paper's 0.1 mm noise,
and writes two logs: string/capstan columns (the GMO's default velocity on raw columns is the
Kalman filter) and the modal coefficients those readings give (`q` columns, the GMO on a
backward difference). Each is replayed with `--estimators gmo` (shipped settings otherwise)
on the compiled path, its packages already in the cache, `--repeats` times alternating; the
factor is the log's duration over the median wall time of the whole replay (`replay()` from
reading the CSV to writing the output). `*_after_build`: the same over the wall time less the
`build` phase (estimators built, model packages traced and loaded: a fixed cost per replay).
The eager path is timed the same way beside it (`*_eager`). `compile_s`: the same replays on
a 50-sample log in a fresh, empty cache directory (a subprocess each): building every
package they need, cold.

Prints one JSON object as its last line: `replay_realtime_factor_backward`,
`replay_realtime_factor_kalman`, `replay_realtime_factor_chain_backward` (null: the replay
runs segments uncoupled; see `chain`), `compile_s`, the phase times of the median runs and
the settings.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from crguard.configs import shipped
from crguard.estimators.offline.replay import replay
from crguard.estimators.offline.scenarios import ramp_torque, simulate_contact
from crguard.segments import load_robot

DISK4_S = 0.2133333333333333  # the 4th disk of the reference distal segment, m
STRING_NOISE_M = 1.0e-4  # string-encoder noise, std (docs/robot.md: mean error 0.1 mm)


def write_logs(folder: Path, seconds: float, seed: int = 0) -> tuple[Path, Path]:
    """The simulated run as a raw-column log and a q-column log; returns their paths."""
    robot = load_robot(shipped("robots", "reference.yaml"))
    seg = robot.segments["distal"]
    run = simulate_contact(seg.params, dt=1e-3, t_end=seconds,
                           torque=ramp_torque(torch.tensor([[1.2, -0.8]], dtype=torch.float64),
                                              1.0),
                           s_c=torch.tensor([DISK4_S], dtype=torch.float64),
                           force=torch.tensor([[20.0, -15.0, 0.0]], dtype=torch.float64),
                           onset_s=seconds / 2, dt_sim=2e-3, coarse_dt=2e-3)
    z = seg.sensor.readings(run.q[:, 0])  # (T, m): strings then capstans
    gen = np.random.default_rng(seed)
    z = z.clone()
    ns = seg.sensor.n_strings
    z[:, :ns] += torch.from_numpy(gen.normal(0.0, STRING_NOISE_M, (len(z), ns)))
    q = seg.sensor.solve(z)
    raw_path, q_path = folder / "raw.csv", folder / "q.csv"
    tau = run.tau[:, 0].numpy()
    with open(raw_path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t"] + [f"distal.string{i}" for i in range(ns)]
                   + ["distal.theta0", "distal.theta1", "distal.tau0", "distal.tau1"])
        for k in range(len(run.t)):
            w.writerow([f"{run.t[k]:.6f}"] + [repr(float(v)) for v in z[k]]
                       + [repr(float(v)) for v in tau[k]])
    with open(q_path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t"] + [f"distal.q{i}" for i in range(6)] + ["distal.tau0", "distal.tau1"])
        for k in range(len(run.t)):
            w.writerow([f"{run.t[k]:.6f}"] + [repr(float(v)) for v in q[k]]
                       + [repr(float(v)) for v in tau[k]])
    return raw_path, q_path


def timed(log: Path, out: Path, compile: bool) -> tuple[float, dict[str, float], list[str]]:
    phases: dict[str, float] = {}
    notes: list[str] = []
    t0 = time.perf_counter()
    replay(log, shipped("robots", "reference.yaml"), out, ["gmo"], None, compile=compile,
           notes=notes, timings=phases)
    return time.perf_counter() - t0, phases, notes


def cold_compile_s(folder: Path) -> dict[str, float]:
    """Wall seconds of a replay of a 50-sample log per velocity source in an empty cache."""
    out: dict[str, float] = {}
    for kind in ("q", "raw"):
        with open(folder / f"{kind}.csv") as fh:
            head = [next(fh) for _ in range(51)]
        short = folder / f"{kind}_short.csv"
        short.write_text("".join(head))
        cache = Path(tempfile.mkdtemp(prefix="crguard-cold-cache-"))
        code = ("import sys, time, torch; torch.set_num_threads(1)\n"
                "from crguard.configs import shipped\n"
                "from crguard.estimators.offline.replay import replay\n"
                "t0 = time.perf_counter()\n"
                f"replay({str(short)!r}, shipped('robots', 'reference.yaml'), "
                f"{str(folder / 'cold_out.csv')!r}, ['gmo'], None, compile=True)\n"
                "print(time.perf_counter() - t0)\n")
        env = {**os.environ, "CRGUARD_CACHE_DIR": str(cache)}
        r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True,
                           text=True, check=True)
        out["backward" if kind == "q" else "kalman"] = float(r.stdout.strip().splitlines()[-1])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=1.5, help="log duration, s (1 kHz)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--no-cold", action="store_true", help="skip the cold-cache compile")
    args = ap.parse_args()
    torch.set_num_threads(1)
    folder = Path(tempfile.mkdtemp(prefix="crguard-bench-replay-"))
    t0 = time.perf_counter()
    raw_log, q_log = write_logs(folder, args.seconds)
    simulate_s = time.perf_counter() - t0
    duration = args.seconds
    runs = {"backward": q_log, "kalman": raw_log}
    first = {}
    for key, log in runs.items():  # build or load the packages before timing
        first[key] = timed(log, folder / "out.csv", True)[0]
    walls: dict[str, list[float]] = {f"{k}{s}": [] for k in runs for s in ("", "_eager")}
    phases: dict[str, list[dict[str, float]]] = {k: [] for k in walls}
    notes: dict[str, list[str]] = {}
    for _ in range(args.repeats):
        for key, log in runs.items():
            for suffix, compile in (("", True), ("_eager", False)):
                wall, ph, said = timed(log, folder / "out.csv", compile)
                walls[key + suffix].append(wall)
                phases[key + suffix].append(ph)
                notes[key + suffix] = said
                parts = ", ".join(f"{p} {v:.2f}" for p, v in ph.items())
                print(f"{key + suffix}: {wall:.2f} s  ({parts})",
                      flush=True)
    result: dict[str, object] = {}
    for key, values in walls.items():
        median = statistics.median(values)
        result[f"replay_realtime_factor_{key}"] = round(duration / median, 3)
        after = statistics.median(w - ph["build"] for w, ph in zip(values, phases[key],
                                                                    strict=True))
        result[f"replay_realtime_factor_{key}_after_build"] = round(duration / after, 3)
        mid = phases[key][values.index(median)] if median in values else phases[key][0]
        result[f"phases_s_{key}"] = {p: round(v, 3) for p, v in mid.items()}
        result[f"notes_{key}"] = notes[key]
    result["replay_realtime_factor_chain_backward"] = None
    result["chain"] = ("not measured: crguard replay runs each segment on its own model "
                       "(stacked, uncoupled); the coupled chain runs in the service and in "
                       "crguard study detection")
    result["first_run_s"] = {k: round(v, 2) for k, v in first.items()}
    if not args.no_cold:
        cold = cold_compile_s(folder)
        result["compile_s"] = round(sum(cold.values()), 1)
        result["compile_s_per_source"] = {k: round(v, 1) for k, v in cold.items()}
    else:
        result["compile_s"] = None
    result.update(seconds=duration, samples=int(round(duration * 1000)) + 1,
                  repeats=args.repeats, simulate_s=round(simulate_s, 1),
                  torch_threads=torch.get_num_threads(), cpus=os.cpu_count())
    print(json.dumps(result))


if __name__ == "__main__":
    main()
