"""Timing of the detection suite (`crguard study detection`): throughput of the batched plant
plus every estimator setting's stages, and the time a full suite would take at that rate.

    python benchmarks/bench_detection.py [--contact-free 64] [--with-contact 64]
        [--duration 2.0] [--rate 1000] [--settings shipped,gmo_kalman]

Prints the settings' headline record and, as its last line, one JSON object: `wall_s`,
`compile_s` (loading or compiling the model packages; a cold cache compiles for minutes),
`preroll_s` (settling the plant's rows before t = 0, inside the rate below),
`row_cycles_per_s` (runs × loop cycles simulated and watched per second of wall time),
`full_suite_s` (the shipped suite's 1050 runs of 4 s at this rate) and the record's keys.
Runs on one torch thread; rows are batched in chunks of 128 (use multiples of 128 to reuse
the compiled packages).
"""

from __future__ import annotations

import argparse
import json
import time

import torch

from crguard.configs import shipped
from crguard.supervisor.config import load_service_config
from crguard.supervisor.detection.report import jsonable, metrics
from crguard.supervisor.detection.run import DEFAULT_SETTINGS, SETTINGS, run_suite
from crguard.supervisor.detection.suite import SuiteSpec, build_suite

FULL_RUNS = 1050
FULL_DURATION_S = 4.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--contact-free", type=int, default=64)
    ap.add_argument("--with-contact", type=int, default=64)
    ap.add_argument("--duration", type=float, default=2.0)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--settings", default=",".join(DEFAULT_SETTINGS))
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args()
    torch.set_num_threads(1)
    known = {s.name: s for s in SETTINGS}
    chosen = [known[x] for x in args.settings.split(",")]
    spec = SuiteSpec(contact_free=args.contact_free, with_contact=args.with_contact,
                     duration_s=args.duration, onset_range_s=(0.8, max(0.9,
                                                                        args.duration - 0.5)))
    scenarios = build_suite(spec, args.seed)
    config = shipped("service", "sim.yaml")
    t0 = time.perf_counter()
    run = run_suite(config, scenarios, args.duration, args.rate, chosen, args.overrides,
                    progress=False, seed=args.seed)
    wall = time.perf_counter() - t0
    settle = load_service_config(config, args.overrides).service.loop.settle_s
    cycles = len(scenarios) * round(args.duration * args.rate)
    rate = cycles / max(wall - run.compile_s, 1e-9)
    record = metrics(run, chosen[0].name, settle)
    out = {"runs": len(scenarios), "duration_s": args.duration, "rate_hz": args.rate,
           "settings": [s.name for s in chosen], "plant_substeps": run.substeps,
           "wall_s": wall, "compile_s": run.compile_s, "preroll_s": run.preroll_s,
           "row_cycles_per_s": rate,
           "full_suite_s": FULL_RUNS * FULL_DURATION_S * args.rate / rate,
           "torch_threads": torch.get_num_threads(),
           **{k: record[k] for k in ("false_stop_per_hour", "false_contact_per_hour",
                                     "detect_rate_10n", "stop_delay_p95_ms_25n",
                                     "right_disk_rate")}}
    print(json.dumps(jsonable(out)))


if __name__ == "__main__":
    main()
