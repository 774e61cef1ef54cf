"""``crguard study detection``: the supervisor's detection record, measured offline.

Runs the suite (:mod:`.suite`) through the service's own estimator, contact and policy stages
(:mod:`.watch`) over a batched plant that differs from the estimators' model (:mod:`.plant`),
writes ``runs.csv``, ``summary.json`` and PNG figures into ``--out``, prints the summary table
and, as its last line, one JSON object with the shipped setting's record and every setting's.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from crguard.configs import shipped
from crguard.segments.draws import FACTORS, ModelError

from .plant import SensorModel
from .report import figures, format_table, jsonable, metrics, read_runs, write_runs_csv
from .run import DEFAULT_SETTINGS, SETTINGS, Setting, run_suite
from .suite import SuiteSpec, build_suite
from .tune import GRID, candidates, choose, parse_grid

#: the plant's capstan-torque readings --torque-reading offers (:class:`.plant.SensorModel`)
TORQUE_READINGS = ("sample", "mean")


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
    ap.add_argument("--setting", dest="custom", action="append", default=[],
                    metavar="NAME:KEY=VALUE,…",
                    help="one more setting to compare: the config with these overrides "
                         "(repeatable), e.g. low4:policy.default_thresholds.low=4")
    ap.add_argument("--model-error", default="", metavar="FACTOR=HALF_WIDTH,…",
                    help="the plant's parameter draws, relative half-widths replacing the "
                         "defaults (" + ", ".join(f"{k}={getattr(ModelError(), k):g}"
                                                  for k in FACTORS)
                         + "), e.g. a calibrated robot: bending_stiffness=0.01,friction_mu=0.05")
    ap.add_argument("--torque-reading", choices=TORQUE_READINGS, default="mean",
                    help="what the plant's capstan-torque reading is: 'mean' (default), its "
                         "mean over the loop period, as the service's motor driver reports a "
                         "stream faster than the loop (sensors.motors.current_reading); "
                         "'sample', the PD torque at the sample instant")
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
    ap.add_argument("--tune", action="store_true",
                    help="choose thresholds on the suite of --seed (training) and report them "
                         "on the suite of --holdout-seed beside the config as given")
    ap.add_argument("--holdout-seed", type=int, default=None,
                    help="with --tune: the held-out suite's seed (default: --seed + 1)")
    ap.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2",
                    help="with --tune: the values tried for a config key (repeatable; "
                         "default grid: " + "; ".join(
                             f"{k}={','.join(str(v) for v in vs)}" for k, vs in GRID.items())
                         + ")")
    return ap


def parse_model_error(text: str) -> ModelError:
    """``FACTOR=HALF_WIDTH,…`` over the defaults of :class:`ModelError`; a bad item is a
    ``ValueError`` that names the factors and the range."""
    values: dict[str, float] = {}
    for item in (x.strip() for x in text.split(",")):
        if not item:
            continue
        name, sep, value = item.partition("=")
        name = name.strip()
        if not sep or name not in FACTORS:
            raise ValueError(f"--model-error {item!r}: give FACTOR=HALF_WIDTH with FACTOR one "
                             f"of {', '.join(FACTORS)}")
        try:
            width = float(value)
        except ValueError:
            width = math.nan
        if not 0.0 <= width < 1.0:
            raise ValueError(f"--model-error {item!r}: the half-width is a fraction in "
                             "[0, 1), e.g. 0.1 for ±10 %")
        values[name] = width
    return dataclasses.replace(ModelError(), **values)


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


def _split_top_level(text: str) -> list[str]:
    """``text`` split at the commas outside brackets and braces: a setting's value may be a
    YAML list or mapping (``residual_noise={proximal: [0.1, 0.04], distal: 0.03}``)."""
    parts, depth, start = [], 0, 0
    for i, ch in enumerate(text):
        if ch in "[{":
            depth += 1
        elif ch in "]}":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append(text[start:i])
            start = i + 1
    parts.append(text[start:])
    return parts


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    torch.set_num_threads(1)  # small tensors: a second intra-op thread only contends
    known = {s.name: s for s in SETTINGS}
    chosen = [x.strip() for x in args.settings.split(",") if x.strip()]
    for item in args.custom:
        name, sep, text = item.partition(":")
        pairs = [x.strip() for x in _split_top_level(text) if x.strip()]
        if not sep or not name.strip() or not pairs or any("=" not in x for x in pairs) \
                or name.strip() in known:
            print(f"crguard study detection: --setting {item!r}: give NAME:KEY=VALUE,… with a "
                  f"new name (not {', '.join(known)})", file=sys.stderr)
            return 2
        known[name.strip()] = Setting(name.strip(), tuple(pairs))
        chosen.append(name.strip())
    unknown = [x for x in chosen if x not in known]
    if unknown or not chosen:
        print(f"crguard study detection: unknown settings {unknown}; choose from "
              f"{', '.join(known)}", file=sys.stderr)
        return 2
    try:
        model_error = parse_model_error(args.model_error)
    except ValueError as exc:
        print(f"crguard study detection: {exc}", file=sys.stderr)
        return 2
    config = args.config or shipped("service", "sim.yaml")
    overrides = list(args.overrides)
    if args.no_compile:
        overrides.append("estimators.gmo.compile=false")
    from crguard.supervisor.config import load_service_config

    settle = load_service_config(config, overrides).service.loop.settle_s
    if not args.combine and args.duration <= settle:
        print(f"crguard study detection: --duration {args.duration:g} s is not longer than "
              f"loop.settle_s ({settle:g} s), before which nothing is judged; give a longer "
              "--duration", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    if args.tune:
        if args.combine or args.shard:
            print("crguard study detection: --tune runs whole suites; leave out --shard and "
                  "--combine", file=sys.stderr)
            return 2
        try:
            grid = parse_grid(args.grid)
        except ValueError as exc:
            print(f"crguard study detection: {exc}", file=sys.stderr)
            return 2
        return _tune(args, config, overrides, grid, model_error, t0)
    drawn: dict[str, float] | None = dataclasses.asdict(model_error)
    if args.combine:
        widths = {json.dumps(json.loads((d / "summary.json").read_text()).get("model_error"))
                  for d in args.combine}
        if len(widths) != 1:
            print("crguard study detection: the shards were drawn with different "
                  "--model-error; combine shards of one suite", file=sys.stderr)
            return 2
        drawn = json.loads(widths.pop())
        run = read_runs(list(args.combine))
        chosen = [c for c in chosen if c in run.outcomes] or list(run.outcomes)
    else:
        spec = SuiteSpec(contact_free=args.contact_free, with_contact=args.with_contact,
                         duration_s=args.duration, model_error=model_error)
        k, n = _shard(args.shard)
        scenarios = [s for s in build_suite(spec, args.seed) if s.index % n == k]
        run = run_suite(config, scenarios, args.duration, args.rate,
                        [known[x] for x in chosen], overrides, sensors=_sensors(args),
                        compile=not args.no_compile, progress=not args.quiet,
                        seed=args.seed + 1000 * k)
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
               "preroll_s": run.preroll_s,
               "model_error": drawn, "torque_reading": args.torque_reading,
               "wall_s": (run.wall_s if args.combine else time.perf_counter() - t0),
               "by_setting": records}
    files.append(args.out / "summary.json")
    files[-1].write_text(json.dumps(jsonable(summary), indent=2) + "\n")
    print(format_table(records))
    print("wrote " + ", ".join(str(f) for f in files))
    print(json.dumps(jsonable(summary)))
    return 0


def _sensors(args: argparse.Namespace) -> SensorModel:
    """The plant's sensor model of ``--torque-reading``."""
    return SensorModel(torque_interval_mean=args.torque_reading == "mean")


def _tune(args: argparse.Namespace, config: Path, overrides: list[str],
          grid: dict[str, tuple[float, ...]], model_error: ModelError, t0: float) -> int:
    """``--tune``: the grid on the training seed, the pick on the held-out seed."""
    from crguard.supervisor.config import load_service_config

    settle = load_service_config(config, overrides).service.loop.settle_s
    spec = SuiteSpec(contact_free=args.contact_free, with_contact=args.with_contact,
                     duration_s=args.duration, model_error=model_error)
    cands = candidates(grid)
    given = Setting("shipped")
    train = run_suite(config, build_suite(spec, args.seed), args.duration, args.rate,
                      [given, *(s for s, _ in cands)], overrides, sensors=_sensors(args),
                      compile=not args.no_compile,
                      progress=not args.quiet, seed=args.seed)
    train_records = {name: metrics(train, name, settle) for name in train.outcomes}
    choice = choose(train_records, cands)
    held_seed = args.seed + 1 if args.holdout_seed is None else args.holdout_seed
    tuned = Setting("tuned", choice.setting.overrides)
    held = run_suite(config, build_suite(spec, held_seed), args.duration, args.rate,
                     [given, tuned], overrides, sensors=_sensors(args),
                     compile=not args.no_compile,
                     progress=not args.quiet, seed=held_seed)
    held_records = {name: metrics(held, name, settle) for name in held.outcomes}
    args.out.mkdir(parents=True, exist_ok=True)
    files = [write_runs_csv(args.out / "runs.csv", held)]
    if not args.no_figures:
        files += figures(args.out, held, "tuned")
    keys = ("false_stop_per_hour", "false_contact_per_hour", "detect_rate_10n",
            "right_disk_rate", "stop_delay_p50_ms_25n")
    summary = {**held_records["tuned"], "setting": "tuned",
               "tuned_overrides": list(tuned.overrides), "tuned_values": choice.values,
               "feasible_on_training": choice.feasible, "choice": choice.reason,
               "train_seed": args.seed, "holdout_seed": held_seed, "rate_hz": held.rate_hz,
               "duration_s": held.duration_s, "grid": {k: list(v) for k, v in grid.items()},
               "model_error": dataclasses.asdict(model_error),
               "torque_reading": args.torque_reading,
               "training": {name: {k: r[k] for k in keys} for name, r in train_records.items()},
               "as_given": held_records["shipped"],
               "wall_s": time.perf_counter() - t0}
    files.append(args.out / "tune.json")
    files[-1].write_text(json.dumps(jsonable(summary), indent=2) + "\n")
    print(f"training seed {args.seed}, {len(cands)} candidates:")
    for (s, v) in cands:
        r = train_records[s.name]
        print(f"  {s.name}: " + ", ".join(f"{k.rsplit('.', 1)[-1]}={v[k]:g}" for k in v)
              + " → " + ", ".join(f"{k} {_fmt(r[k])}" for k in keys))
    print(f"chosen: {', '.join(tuned.overrides)} ({choice.reason})")
    print(f"held-out seed {held_seed}:")
    print(format_table(held_records))
    print("wrote " + ", ".join(str(f) for f in files))
    print(json.dumps(jsonable(summary)))
    return 0


def _fmt(x: Any) -> str:
    return f"{x:.3g}" if isinstance(x, float) else str(x)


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
