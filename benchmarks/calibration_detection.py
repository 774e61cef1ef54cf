"""Closing the loop: the detection record with a calibrated robot file against the file.

    python benchmarks/calibration_detection.py [--contact-free 128] [--with-contact 128]
        [--duration 3.0] [--rate 1000] [--seed 11]

The robot is the shipped one with its distal segment off the file (EI_x +25 %, EI_y −20 %,
μ₁ +40 %, μ₂ −40 %; the proximal segment as the file). The distal chirp is recorded on it
(the detection plant: full nonlinear coupled chain, tendon friction, capstan PD control,
string encoders with 0.1 mm noise, motor encoders, current noise) and fitted with
`crguard calibrate`'s defaults (EI_x, EI_y, μ). Then the same held-out detection scenarios
(seed ``--seed``, every run at that robot exactly: no further model error) run twice through
the service's stages: once with the estimators on the robot file, once on the file with the
calibration overlay.

Prints the fit and, as its last line, one JSON object: ``fit`` (each parameter's true, fitted
and file value), and per file (``uncalibrated``, ``calibrated``) the record's keys
``false_stop_per_hour``, ``false_contact_per_hour``, ``detect_rate_10n``,
``right_disk_rate``, ``stop_delay_p95_ms_25n``; ``wall_s``.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

from crguard.configs import shipped
from crguard.segments.draws import ModelError
from crguard.supervisor.calibration.chirp import ChirpSpec
from crguard.supervisor.calibration.parameters import configure, overlay, parse_parameters
from crguard.supervisor.calibration.study import chirp_recordings, fit_together
from crguard.supervisor.config import load_service_config, overlay_settings
from crguard.supervisor.detection.report import jsonable, metrics
from crguard.supervisor.detection.run import SETTINGS, run_suite
from crguard.supervisor.detection.suite import SuiteSpec, build_suite

TRUTH = {"EI_x": 1.25, "EI_y": 0.80, "mu1": 1.40, "mu2": 0.60}
KEYS = ("false_stop_per_hour", "false_contact_per_hour", "detect_rate_10n", "right_disk_rate",
        "stop_delay_p95_ms_25n")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--contact-free", type=int, default=128)
    ap.add_argument("--with-contact", type=int, default=128)
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--rate", type=float, default=1000.0)
    ap.add_argument("--seed", type=int, default=11)
    args = ap.parse_args()
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    config = shipped("service", "sim.yaml")
    cfg = load_service_config(config).robot
    params = parse_parameters("EI_x,EI_y,mu", cfg, "distal")
    ratios = np.array([TRUTH[p.name.split(".")[-1]] for p in params])
    truth = configure(cfg, params, ratios)
    rec = chirp_recordings(cfg, [truth], "distal", ChirpSpec(), seed=args.seed)[0]
    result = fit_together(cfg, params, [rec], seed=args.seed)[0]
    print(result.table(), flush=True)
    if not result.good:
        print("the fit is not good: " + "; ".join(result.problems), flush=True)
    overrides = overlay_settings({"robot": overlay(cfg, params, result.ratios)})

    spec = SuiteSpec(contact_free=args.contact_free, with_contact=args.with_contact,
                     duration_s=args.duration,
                     onset_range_s=(0.8, max(0.9, args.duration - 0.5)),
                     model_error=ModelError(0.0, 0.0, 0.0, 0.0, 0.0))
    scenarios = build_suite(spec, args.seed)
    shipped_setting = [s for s in SETTINGS if s.name == "shipped"]
    settle = load_service_config(config).service.loop.settle_s
    record = {}
    for name, extra in (("uncalibrated", []), ("calibrated", overrides)):
        run = run_suite(config, scenarios, args.duration, args.rate, shipped_setting, extra,
                        progress=False, seed=args.seed, plant_robot=truth)
        m = metrics(run, "shipped", settle)
        record[name] = {k: m[k] for k in KEYS}
        print(name, json.dumps(jsonable(record[name])), flush=True)
    out = {"fit": {p.name: {"true": p.value(ratios[i]), "fitted": float(result.values[i]),
                            "file": p.reference} for i, p in enumerate(params)},
           "fit_good": result.good, "runs": len(scenarios), "duration_s": args.duration,
           "rate_hz": args.rate, "seed": args.seed, **record,
           "wall_s": time.perf_counter() - t0}
    print(json.dumps(jsonable(out)))


if __name__ == "__main__":
    main()
