"""Resident memory of a rerun recording stream with a file sink, fed at the recorder's rate,
with nothing of crguard in the process: whether the recording writer's growth
(docs/reliability.md, the soak) is rerun-sdk's own.

    python benchmarks/bench_recording_memory.py [--seconds 90] [--batcher default|never]
        [--sink file_sink|save] [--rotate-s S]

Each block is what the service's writer sends for the reference robot at 200 Hz with
decimation 4 (25 samples of 50 Hz): 40 scalar series and a 25-point backbone strip per
sample, 2 blocks a second. ``--rotate-s``: every S seconds the stream is flushed and
disconnected and a new one (the same recording id) writes the next file, as a recording split
into parts would. The last line is one JSON object: `rss_mb` (samples every 10 s),
`growth_mb_per_min` (least squares over them), `written_mb_per_min` (the .rrd's size).
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import rerun as rr

SAMPLES = 25  # per block
SERIES = 40  # scalar series per block
BLOCK_PERIOD_S = SAMPLES / 50.0  # s: a block holds 0.5 s of the 50 Hz recording


def rss_mb() -> float:
    with open(f"/proc/{os.getpid()}/status") as fh:
        for line in fh:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024 / 1e6
    raise RuntimeError("no VmRSS in /proc/self/status")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=90.0)
    ap.add_argument("--batcher", choices=("default", "never"), default="default")
    ap.add_argument("--sink", choices=("file_sink", "save"), default="file_sink")
    ap.add_argument("--rotate-s", type=float, default=None)
    args = ap.parse_args()
    batcher = rr.ChunkBatcherConfig.NEVER() if args.batcher == "never" else None  # None: default
    rng = np.random.default_rng(0)
    with tempfile.TemporaryDirectory() as tmp:
        paths: list[Path] = []

        def open_stream() -> rr.RecordingStream:
            path = Path(tmp) / f"memory.{len(paths)}.rrd"
            paths.append(path)
            stream = rr.RecordingStream("crguard-recording-memory", recording_id="memory",
                                        batcher_config=batcher)
            if args.sink == "save":
                stream.save(str(path))
            else:
                stream.set_sinks(rr.FileSink(str(path)))
            return stream

        rec = open_stream()
        t, blocks, start = 0.0, 0, time.monotonic()
        rotated = start
        stamps: list[float] = []
        rss: list[float] = []
        while time.monotonic() - start < args.seconds:
            times = [rr.TimeColumn("loop_time", duration=t + np.arange(SAMPLES) * 0.02)]
            for i in range(SERIES):
                rec.send_columns(f"robot/r{i}", indexes=times,
                                 columns=rr.Scalars.columns(scalars=rng.random(SAMPLES)))
            strips = [rng.random((25, 3)) for _ in range(SAMPLES)]
            rec.send_columns("robot/backbone", indexes=times,
                             columns=rr.LineStrips3D.columns(strips=strips).partition(
                                 [1] * SAMPLES))
            t += SAMPLES * 0.02
            blocks += 1
            if blocks % 20 == 0:  # every 10 s
                stamps.append(time.monotonic() - start)
                rss.append(round(rss_mb(), 2))
            time.sleep(BLOCK_PERIOD_S)
            if args.rotate_s is not None and time.monotonic() - rotated >= args.rotate_s:
                rec.flush(timeout_sec=10.0)
                rec.disconnect()
                rec = open_stream()
                rotated = time.monotonic()
        rec.flush(timeout_sec=10.0)
        written = sum(p.stat().st_size for p in paths) / 1e6
        wall = time.monotonic() - start
        rec.disconnect()
    slope = float(np.polyfit(stamps, rss, 1)[0]) * 60.0 if len(rss) >= 2 else None
    print(json.dumps({"seconds": round(wall, 1), "batcher": args.batcher, "sink": args.sink,
                      "rotate_s": args.rotate_s, "files": len(paths),
                      "rerun_sdk": rr.__version__, "blocks": blocks, "rss_mb": rss,
                      "growth_mb_per_min": None if slope is None else round(slope, 2),
                      "written_mb_per_min": round(written / wall * 60.0, 1)}))


if __name__ == "__main__":
    main()
