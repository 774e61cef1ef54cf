"""``crguard study detection``: the supervisor's detection record, measured offline.

Runs the suite (:mod:`.suite`) through the service's own estimator, contact and policy stages
(:mod:`.watch`) over a batched plant that differs from the estimators' model (:mod:`.plant`),
writes ``runs.csv``, ``summary.json`` and PNG figures into ``--out``, prints the summary table
and, as its last line, one JSON object with the shipped setting's record and every setting's.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path

import torch

from crguard.configs import shipped

from .report import figures, format_table, jsonable, metrics, read_runs, write_runs_csv
from .run import DEFAULT_SETTINGS, SETTINGS, run_suite
from .suite import SuiteSpec, build_suite


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="crguard study detection", description=__doc__.split(
        "\n")[0])
    ap.add_argument("--config", type=Path, default=None,
                    help="service config (default: the shipped configs/service/sim.yaml)")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="KEY=VALUE", help="service config override (repeatable)")
    ap.add_argument("--contact-free", type=int, default=450, help="contact-free runs")
    ap.add_argument("--with-contact", type=int, default=600, help="runs with one contact")
    ap.add_argument("--duration", type=float, default=4.0, help="seconds per run")
    ap.add_argument("--rate", type=float, default=1000.0, help="loop rate, Hz")
    ap.add_argument("--seed", type=int, default=1, help="scenario seed (held-out: 2)")
    ap.add_argument("--settings", default=",".join(DEFAULT_SETTINGS),
                    help="estimator settings to compare: " + ", ".join(s.name for s in SETTINGS))
    ap.add_argument("--no-compile", action="store_true",
                    help="evaluate the models eagerly (small suites; no compile)")
    ap.add_argument("--no-figures", action="store_true")
    ap.add_argument("--out", type=Path, default=Path("study-out/detection"))
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    ap.add_argument("--shard", default=None, metavar="K/N",
                    help="run only the suite's runs with index ≡ K (mod N), e.g. one shard per "
                         "core; then --combine their --out folders")
    ap.add_argument("--combine", type=Path, nargs="+", default=None, metavar="DIR",
                    help="no simulation: the record over the runs.csv of these shard folders")
    return ap


def _shard(text: str | None) -> tuple[int, int]:
    if text is None:
        return 0, 1
    try:
        k, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise SystemExit(f"crguard study detection: --shard {text!r}: give K/N, e.g. 0/2"
                         ) from None
    if not 0 <= k < n:
        raise SystemExit(f"crguard study detection: --shard {text!r}: need 0 ≤ K < N")
    return k, n


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    torch.set_num_threads(1)  # small tensors: a second intra-op thread only contends
    known = {s.name: s for s in SETTINGS}
    chosen = [x.strip() for x in args.settings.split(",") if x.strip()]
    unknown = [x for x in chosen if x not in known]
    if unknown or not chosen:
        print(f"crguard study detection: unknown settings {unknown}; choose from "
              f"{', '.join(known)}", file=sys.stderr)
        return 2
    config = args.config or shipped("service", "sim.yaml")
    overrides = list(args.overrides)
    if args.no_compile:
        overrides.append("estimators.gmo.compile=false")
    t0 = time.perf_counter()
    if args.combine:
        run = read_runs(list(args.combine))
        chosen = [c for c in chosen if c in run.outcomes] or list(run.outcomes)
    else:
        spec = SuiteSpec(contact_free=args.contact_free, with_contact=args.with_contact,
                         duration_s=args.duration)
        k, n = _shard(args.shard)
        scenarios = [s for s in build_suite(spec, args.seed) if s.index % n == k]
        run = run_suite(config, scenarios, args.duration, args.rate,
                        [known[x] for x in chosen], overrides, compile=not args.no_compile,
                        progress=not args.quiet, seed=args.seed + 1000 * k)
    from crguard.supervisor.config import load_service_config

    settle = load_service_config(config, overrides).service.loop.settle_s
    records = {name: metrics(run, name, settle) for name in run.outcomes}
    args.out.mkdir(parents=True, exist_ok=True)
    files = [] if args.combine else [write_runs_csv(args.out / "runs.csv", run)]
    if not args.no_figures:
        for name in run.outcomes:
            files += figures(args.out, run, name)
    head = records[chosen[0]]
    summary = {**head, "setting": chosen[0], "rate_hz": run.rate_hz,
               "duration_s": run.duration_s, "seed": args.seed, "shard": args.shard,
               "combined": [str(p) for p in args.combine] if args.combine else None,
               "plant_substeps": run.substeps, "compile_s": run.compile_s,
               "wall_s": (run.wall_s if args.combine else time.perf_counter() - t0),
               "by_setting": records}
    files.append(args.out / "summary.json")
    files[-1].write_text(json.dumps(jsonable(summary), indent=2) + "\n")
    print(format_table(records))
    print("wrote " + ", ".join(str(f) for f in files))
    print(json.dumps(jsonable(summary)))
    return 0


def study_main(argv: Sequence[str] | None = None) -> int:
    """``crguard study …``: the estimators' studies (:mod:`crguard.estimators.offline.studies`) with
    ``detection`` registered in their table (it runs the service's stages, so it lives in the
    supervisor, above the estimators)."""
    from crguard.estimators.offline import studies

    studies.STUDY_COMMANDS.setdefault("detection", (
        lambda rest: main(rest),
        "the supervisor's detection record in motion and under model error "
        "(crguard study detection --help)"))
    return studies.main(argv)


if __name__ == "__main__":
    raise SystemExit(main())
