"""`crguard replay RUN.rrd` speed, and what recording the raw inputs costs the loop.

    python benchmarks/bench_replay_recording.py [--duration 6] [--repeats 3] [--rate 200]

Records one `crguard sim` run of the shipped config (default scenario, the coupled chain, GMO on
a backward difference, compiled) with its raw inputs, then replays it `--repeats` times at the
run's own settings through the service's stages. `replay_recording_realtime_factor`: the run's
loop time over the median wall time of stepping its cycles (the build, ~2 s with the packages
in the cache, is `build_s`); `replay_recording_cycle_us` the median per cycle. `raw_capture_us`:
median of 7 × 1000 calls of `InputTap.capture` (two segments of 6 readings, no skin), the loop's
per-cycle cost of ``recording.raw``. Prints one JSON object as its last line.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "service" / "sim.yaml"


def capture_us() -> float:
    from crguard.drivers.robot_io import SegmentChannels
    from crguard.supervisor.recording_inputs import InputTap
    from crguard.supervisor.recording_layout import Block
    from crguard.supervisor.snapshot import SegmentLayout, SnapshotLayout

    class _IO:
        source_names = ("strings.proximal", "strings.distal", "motors")

        def has_skin(self, i: int) -> bool:
            return False

        def sensor_time_s(self, i: int) -> float:
            return 1.0

    class _Loop:
        last_overrun = False

    channels = [SegmentChannels("proximal", 4, 6), SegmentChannels("distal", 4, 6)]
    readings = np.random.default_rng(0).random((2, 6))
    tap = InputTap(readings, np.zeros((2, 2)), np.zeros(3), _IO(),  # type: ignore[arg-type]
                   _Loop(), channels, 200.0)
    layout = SnapshotLayout(tuple(SegmentLayout(c.name, "gmo", 12, 6, 25, 6) for c in channels))
    block = Block(layout, 250, tap.layout, 4)
    runs = []
    for _ in range(7):
        t0 = time.perf_counter()
        for k in range(1000):
            block.n_raw = k
            tap.capture(block, k, k * 0.005)
        runs.append((time.perf_counter() - t0) / 1000 * 1e6)
    return statistics.median(runs)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=6.0, help="simulated run, s")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rate", type=float, default=200.0, help="loop rate of the run, Hz")
    args = ap.parse_args()
    settings = [f"loop.rate_hz={args.rate:g}", "policy.overrun_streak=50",
                "policy.stale_limit_s=0.1"]
    with tempfile.TemporaryDirectory() as tmp:
        rrd = Path(tmp) / "run.rrd"
        argv = [sys.executable, "-m", "crguard.supervisor", "sim", "--port", "0",
                "--recording", str(rrd), "--duration", str(args.duration)]
        for s in settings:
            argv += ["--set", s]
        subprocess.run(argv, cwd=tmp, check=True, capture_output=True, text=True)
        runs = []
        for k in range(args.repeats):
            cmd = [sys.executable, "-m", "crguard.supervisor", "replay", str(rrd), "--config",
                   str(CONFIG), "--out", str(Path(tmp) / f"r{k}.csv"), "--no-progress"]
            for s in settings:
                cmd += ["--set", s]
            done = subprocess.run(cmd, cwd=tmp, check=True, capture_output=True, text=True)
            runs.append(json.loads(done.stdout.strip().splitlines()[-1]))
    wall = statistics.median(r["wall_s"] for r in runs)
    cycles = runs[0]["cycles"]
    out = {
        "replay_recording_realtime_factor": round(runs[0]["duration_s"] / wall, 2),
        "replay_recording_cycle_us": round(wall / cycles * 1e6, 1),
        "build_s": statistics.median(r["build_s"] for r in runs),
        "raw_capture_us": round(capture_us(), 2),
        "cycles": cycles,
        "rate_hz": args.rate,
        "wall_s_runs": [r["wall_s"] for r in runs],
        "stop_disks": runs[0]["stop_disks"],
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
