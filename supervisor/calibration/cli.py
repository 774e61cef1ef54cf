"""``crguard chirp`` and ``crguard calibrate``: the calibration chirp, and the fit to its record.

    crguard chirp --config FILE --segment NAME --out traj.csv|scenario.yaml [--record]
    crguard calibrate DATA.csv --config FILE --segment NAME --params EI_x,EI_y,mu
        --out overlay.yaml [--plots DIR]

``chirp`` writes the command for the robot's own motion controller (a CSV of capstan angles
and rates), or a scenario for the simulated robot (``.yaml``), or, with ``--record``, the
chirp recorded on the simulated plant of ``--config`` (a calibration input, for trying the
fit on a robot whose file is changed with ``--set``). ``calibrate`` fits, writes the overlay
only when the fit is good, and exits 1 naming what is wrong otherwise.
"""

from __future__ import annotations

import argparse
import datetime as dt
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydantic import ValidationError

from crguard.configs import ConfigError

from .simulate import CalibrationError

DEFAULT_PARAMS = "EI_x,EI_y,mu"


def _common(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--config", type=Path, action="append", default=None,
                    help="service or robot config YAML (default configs/service/sim.yaml); "
                         "again for an overlay on top")
    ap.add_argument("--segment", required=True, help="the segment to excite / fit")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    metavar="KEY=VALUE", help="override a config value (robot.… for the robot "
                    "file); repeatable")
    ap.add_argument("--eager", action="store_true",
                    help="run the model eager instead of the compiled package (no build "
                         "minutes on a cold cache; each simulation several times slower)")


def _robot(args: argparse.Namespace) -> Any:
    from crguard.configs import shipped
    from crguard.supervisor.config import load_robot_of

    return load_robot_of(args.config or (), args.overrides, shipped("service", "sim.yaml"))


def _fail(command: str, exc: BaseException) -> int:
    message = " ".join(str(exc).split())  # a validation error's field list, on one line
    sys.stderr.write(f"crguard {command}: {message}\n")
    return 2


def _spec(args: argparse.Namespace) -> Any:
    from .chirp import ChirpSpec

    try:
        phases = tuple(float(x) for x in args.phases.split(","))
    except ValueError:
        raise CalibrationError(f"--phases {args.phases}: two numbers in degrees, e.g. 90,0"
                               ) from None
    try:
        return ChirpSpec(f_start_hz=args.f_start, f_end_hz=args.f_end, sweep_s=args.sweep,
                         amplitude_deg=args.amplitude, phases_deg=phases,  # type: ignore[arg-type]
                         hold_s=args.hold)
    except ValueError as exc:
        raise CalibrationError(str(exc)) from None


def chirp_main(argv: Sequence[str] | None = None) -> int:
    from .chirp import ChirpSpec

    d = ChirpSpec()
    ap = argparse.ArgumentParser(prog="crguard chirp", description=(
        "The calibration chirp on one segment's two capstans (the others holding): a CSV of "
        "capstan angles (rad) and rates (rad/s) for the robot's motion controller, a scenario "
        "(.yaml) for the simulated robot, or with --record the chirp recorded on the "
        "simulated plant (a `crguard calibrate` input). Defaults: configs/scenarios/chirp.yaml."))
    _common(ap)
    ap.add_argument("--out", type=Path, required=True, help="output .csv or .yaml")
    ap.add_argument("--f-start", type=float, default=d.f_start_hz, help="start frequency, Hz")
    ap.add_argument("--f-end", type=float, default=d.f_end_hz, help="end frequency, Hz")
    ap.add_argument("--sweep", type=float, default=d.sweep_s, help="sweep time, s")
    ap.add_argument("--amplitude", type=float, default=d.amplitude_deg,
                    help="capstan amplitude, degrees")
    ap.add_argument("--phases", default=",".join(f"{p:g}" for p in d.phases_deg),
                    help="phase of each capstan, degrees")
    ap.add_argument("--hold", type=float, default=d.hold_s, help="rest after the sweep, s")
    ap.add_argument("--rate", type=float, default=None,
                    help="sample rate of a CSV, Hz (default 1000; 400 with --record, the "
                         "simulated robot's sensor rate)")
    ap.add_argument("--record", action="store_true",
                    help="record the chirp on the simulated plant of --config (CSV only)")
    ap.add_argument("--seed", type=int, default=0, help="sensor noise seed (--record)")
    args = ap.parse_args(argv)
    from .chirp import scenario, trajectory, write_csv, write_scenario

    try:
        spec = _spec(args)
        cfg = _robot(args)
        suffix = args.out.suffix.lower()
        if suffix not in (".csv", ".yaml", ".yml"):
            raise CalibrationError(f"--out {args.out}: .csv (a trajectory or a recording) or "
                                   ".yaml (a scenario)")
        if args.record and suffix != ".csv":
            raise CalibrationError("--record writes a recording: give --out a .csv")
        if args.segment not in cfg.segments:
            raise CalibrationError(f"--segment {args.segment}: no such segment; the robot has "
                                   f"{list(cfg.segments)}")
        if args.record:
            from .simulate import write_recording
            from .study import chirp_recordings

            rate = args.rate or 400.0
            t0 = time.perf_counter()
            rec = chirp_recordings(cfg, [cfg], args.segment, spec, rate_hz=rate,
                                   seed=args.seed, compile=not args.eager)[0]
            write_recording(args.out, rec, cfg)
            print(f"recorded the {args.segment} chirp on the simulated plant of {cfg.name} "
                  f"({len(rec.t)} samples at {rate:g} Hz, {time.perf_counter() - t0:.0f} s) to "
                  f"{args.out}; fit it with `crguard calibrate {args.out} --segment "
                  f"{args.segment} …`")
        elif suffix == ".csv":
            rate = args.rate or 1000.0
            t, cols = trajectory(spec, list(cfg.segments), args.segment, rate)
            write_csv(args.out, t, cols)
            print(f"wrote the {args.segment} chirp ({len(t)} samples at {rate:g} Hz, "
                  f"{spec.duration_s:g} s; capstan angles in rad, rates in rad/s) to {args.out}")
        else:
            sc = scenario(spec, args.segment)
            write_scenario(args.out, sc)
            print(f"wrote scenario {sc.name!r} ({sc.duration_s:g} s) to {args.out}; run it with "
                  f"`crguard sim --scenario {args.out}`")
    except (CalibrationError, ConfigError, ValidationError, OSError, yaml.YAMLError,
            RuntimeError) as exc:
        return _fail("chirp", exc)
    return 0


def calibrate_main(argv: Sequence[str] | None = None) -> int:
    try:
        return _calibrate(argv)
    except KeyboardInterrupt:
        # The fits ran torch in worker threads (stopped and joined by now); an interpreter
        # shutdown after an interrupt there can abort in torch's thread pool's destructor
        # ("terminate called without an active exception"). Nothing is left to write: the
        # overlay is written last, whole.
        sys.stdout.flush()
        sys.stderr.write("crguard calibrate: interrupted\n")
        sys.stderr.flush()
        os._exit(130)


def _calibrate(argv: Sequence[str] | None) -> int:
    ap = argparse.ArgumentParser(prog="crguard calibrate", description=(
        "Fit robot-file parameters of one segment to a recorded chirp by bounded nonlinear "
        "least squares: the coupled chain model driven by the recorded capstan torques, "
        "compared with the recorded modal coefficients. Prints each parameter with its 95%% "
        "interval and their correlations; writes a config overlay (apply it with a second "
        "--config) only when the fit is good, else exits 1 naming the problem."))
    ap.add_argument("data", type=Path, help="replay CSV: t, <seg>.q0…, <seg>.tau0, <seg>.tau1")
    _common(ap)
    ap.add_argument("--params", default=DEFAULT_PARAMS,
                    help=f"comma-separated (default {DEFAULT_PARAMS}); of EI_x, EI_y, mu, mu1, "
                         "mu2, pretension, disk_mass, lumped_mass")
    ap.add_argument("--out", type=Path, required=True, help="overlay YAML to write")
    ap.add_argument("--plots", type=Path, default=None,
                    help="folder for calibration_tip.png and calibration_residuals.png")
    ap.add_argument("--max-nfev", type=int, default=30,
                    help="most batched simulations the fit may use (default 30)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    from tqdm import tqdm

    from .parameters import parse_parameters
    from .simulate import load_recording
    from .study import fit_together

    t_start = time.perf_counter()
    try:
        if args.max_nfev < 2:
            raise CalibrationError("--max-nfev: at least 2 simulations")
        cfg = _robot(args)
        params = parse_parameters(args.params, cfg, args.segment)
        rec = load_recording(args.data, cfg)
        if args.out.suffix.lower() not in (".yaml", ".yml"):
            raise CalibrationError(f"--out {args.out}: the overlay is a .yaml file")
        rate = (len(rec.t) - 1) / rec.duration_s
        print(f"{args.data}: {len(rec.t)} samples over {rec.duration_s:.2f} s ({rate:.0f} Hz). "
              "The coupled chain model is driven by the recorded capstan torques (not the "
              "angles through the controller: a tracked angle fixes the bending whatever EI "
              f"is); fitting {', '.join(p.name for p in params)} on the modal coefficients.",
              flush=True)
        with tqdm(total=args.max_nfev, desc="calibrate: batched simulations", leave=False,
                  disable=args.no_progress) as bar:
            result = fit_together(cfg, params, [rec], compile=not args.eager,
                                  max_nfev=args.max_nfev, on_batch=lambda: bar.update(1))[0]
    except (CalibrationError, ConfigError, ValidationError, OSError, yaml.YAMLError,
            RuntimeError) as exc:  # RuntimeError: a fit's own failure, with its reason
        return _fail("calibrate", exc)
    print(result.table())
    if args.plots is not None:
        try:
            written = plot_fit(args.plots, cfg, args.segment, rec, result)
            print("plots: " + ", ".join(map(str, written)))
        except OSError as exc:
            return _fail("calibrate", exc)
    wall = time.perf_counter() - t_start
    if not result.good:
        sys.stderr.write("crguard calibrate: the fit is not good, no overlay written:\n"
                         + "".join(f"  - {p}\n" for p in result.problems))
        return 1
    write_overlay(args.out, cfg, params, result, args.data, args.segment)
    print(f"wrote {args.out} ({wall:.0f} s); use it with --config BASE --config {args.out}")
    return 0


def write_overlay(path: Path, cfg: Any, params: Sequence[Any], result: Any, data: Path,
                  segment: str) -> None:
    """The fitted values as an overlay, with the fit's record under ``calibration:``."""
    from .parameters import overlay

    lo, hi = result.interval()
    record = {
        "data": str(data), "segment": segment,
        "written": dt.datetime.now(dt.timezone.utc).isoformat(timespec="seconds"),
        "fitted": {p.name: {"file": float(1.0 if p.every_disk else p.reference),
                            "value": float(result.values[i]),
                            "ci95": [float(lo[i]), float(hi[i])], "unit": p.unit}
                   for i, p in enumerate(params)},
        "rms_before_per_m": result.rms_before, "rms_after_per_m": result.rms_after,
        "simulations": result.nfev, "condition": result.condition,
    }
    body = {"overlay": {"robot": overlay(cfg, params, result.ratios)}, "calibration": record}
    header = ("# Robot-file overlay written by `crguard calibrate`: apply it on top of the base\n"
              f"# configuration with `--config BASE --config {path.name}`. `calibration:` is the\n"
              "# fit's record (values with 95 % intervals); only `overlay:` is applied.\n")
    part = path.with_name(path.name + ".part")  # whole or not at all: written, then renamed
    part.write_text(header + yaml.safe_dump(body, sort_keys=False))
    os.replace(part, path)


def tip_positions(cfg: Any, segment: str, q: np.ndarray) -> np.ndarray:
    """End-disk position of ``segment`` (m, in the robot's base frame) for chain coordinates
    ``q`` (T, n)."""
    import torch

    from crguard.segments.chain import chain_params

    chain = chain_params(cfg)
    kin = chain.kinematics(torch.from_numpy(np.ascontiguousarray(q)))
    if cfg.coupling is not None and segment == cfg.coupling.parent:
        return kin.proximal.position[:, -1].numpy()
    return kin.position[:, -1].numpy()


def plot_fit(folder: Path, cfg: Any, segment: str, rec: Any, result: Any) -> list[Path]:
    """The paper's Figure 5 (simulated against measured tip x, y, z, before and after the
    fit) and the residuals, as PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    folder.mkdir(parents=True, exist_ok=True)
    measured = tip_positions(cfg, segment, rec.q) * 1e3
    before = tip_positions(cfg, segment, result.q_before) * 1e3
    after = tip_positions(cfg, segment, result.q_after) * 1e3
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for k, ax in enumerate(axes):
        ax.plot(rec.t, measured[:, k], "k", lw=1.2, label="measured")
        ax.plot(rec.t, before[:, k], "C3--", lw=1, label="robot file")
        ax.plot(rec.t, after[:, k], "C0", lw=1, label="calibrated")
        ax.set_ylabel(f"{'xyz'[k]} (mm)")
    axes[0].set_title(f"{segment} end disk during the chirp")
    axes[0].legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("t (s)")
    fig.tight_layout()
    tip = folder / "calibration_tip.png"
    fig.savefig(tip, dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for k in range(3):
        axes[0].plot(rec.t, after[:, k] - measured[:, k], lw=0.8, label=f"{'xyz'[k]} calibrated")
    axes[0].plot(rec.t, np.linalg.norm(before - measured, axis=1), "C3--", lw=0.8,
                 label="|error| robot file")
    axes[0].set_ylabel("tip error (mm)")
    axes[0].legend(loc="best", fontsize=8)
    res = result.q_after - rec.q
    for i in range(res.shape[1]):
        axes[1].plot(rec.t, res[:, i], lw=0.6)
    axes[1].set_ylabel("modal coeff. residual (1/m)")
    axes[1].set_xlabel("t (s)")
    axes[0].set_title(f"residuals after the fit (RMS {result.rms_before:.3g} -> "
                      f"{result.rms_after:.3g} 1/m)")
    fig.tight_layout()
    resid = folder / "calibration_residuals.png"
    fig.savefig(resid, dpi=110)
    plt.close(fig)
    return [tip, resid]
