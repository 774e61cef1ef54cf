"""Offline replay of logged experiments through the estimators (``crguard replay``).

Input CSV (one row per sample, SI units): ``t`` (s); per segment ``<seg>.q0 … <seg>.q{n-1}``
(modal coefficients as sensed, 1/m) and ``<seg>.tau0, <seg>.tau1`` (capstan torques, N·m).
Raw sensor columns ``<seg>.string0 … string3`` (string-encoder length changes, m) and
``<seg>.theta0, theta1`` (capstan angles, rad), instead of or beside ``q``, feed shape sensing
(when ``q`` is absent) and the Kalman state estimator (the GMO's velocity source then). Any
other column is carried through to every output row of its sample.

Output CSV: one row per sample, segment and estimator with ``t, segment, estimator, detected,
disk, s_c, fx, fy, residual_norm, margin`` — ``detected`` 0/1 after the k-consecutive logic;
``disk`` 1…D from base to tip (end disk last, 0 when no contact), ``s_c`` m, ``fx, fy`` N in
the local disk frame (empty when no contact); ``residual_norm`` ‖κ̂‖ (N·m²); ``margin`` the
detection margin max_i |r_i|/r_th,i − 1 — then ``runner_up, loc_margin, fit_residual, fault``
(the localization's second-best disk, its relative margin, the QP fit residual N·m², the
estimator's fault code) and the carried columns.

Input is checked before any estimator runs, each refusal one line naming the file, the row (its
line in the file, the header is line 1) and the column: an empty file, no data rows, a row with
another number of fields than the header, text in a column the estimators read, and time that
is not finite or does not increase strictly. A NaN or infinite sensor or torque value is a
sample the estimators are meant to survive (they raise a fault code for it): the replay runs and
says how many rows held one.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from pydantic import ValidationError
from tqdm import tqdm

from crguard.configs import read_yaml_mapping, shipped
from crguard.segments import Robot, SegmentParams, load_robot
from crguard.segments.aot import cache_dir
from crguard.segments.config import ConfigError
from crguard.segments.evaluator import Evaluator

from ..base import Estimator, EstimatorConfigError
from ..config import StateEstimatorConfig, ThresholdConfig, WrenchConfig
from ..gmo import MomentumObserver
from ..jfd import JointForceDeviation, RigidBodyModel
from ..registry import resolve_estimator
from ..state_estimation import KalmanStateEstimator
from . import series
from .replay_input import ReplayInputError, _check_values, _columns, _read_csv, load_columns
from .replay_model_error import LoggedTerms, instances, model_error_thresholds
from .replay_output import OUTPUT_COLUMNS, _threshold_series, _write
from .signal_noise import white_noise_std

__all__ = ["COMPILE_FROM_ROWS", "OUTPUT_COLUMNS", "ReplayInputError", "load_columns", "main",
           "replay"]


def replay(data_csv: str | Path, robot: Robot | str | Path, out_csv: str | Path,
           estimators: Sequence[str] = ("gmo", "jfd"),
           config: Mapping[str, Any] | str | Path | None = None,
           segments: Sequence[str] | None = None,
           faulted_rows: list[int] | None = None, compile: bool | None = None,
           progress: bool = False, notes: list[str] | None = None,
           timings: dict[str, float] | None = None) -> int:
    """Run ``estimators`` over a logged CSV; write ``out_csv``; return the rows written.
    ``faulted_rows``, when given, receives the file lines of samples with a NaN/infinite value.

    ``config`` (a mapping or a YAML file) may hold ``gmo``, ``jfd`` (or any registered name),
    ``state_estimator``, ``thresholds`` and ``wrench`` sections; an ``estimators:`` section
    of a service config is accepted too. ``segments`` defaults to every segment of the robot
    with columns in the file. ``compile``: evaluate the model through compiled packages (the
    service's cache; minutes the first time), None: when the log is long enough to pay for
    it (:data:`COMPILE_FROM_ROWS`) or when every package it needs is in the cache already
    (loading them takes milliseconds). ``notes``, when given, receives one line per choice the
    replay made (the model path, where the noise on ``q`` came from); ``timings`` the wall
    seconds of its phases (``read``, ``build``: the estimators and their model packages,
    compiled or loaded, ``estimators``: their runs, ``thresholds``, ``write``).
    """
    clock = _Clock(timings)
    cfg, from_service = _load_config(config)
    rb = robot if isinstance(robot, Robot) else load_robot(robot)
    log = _read_log(data_csv, rb, segments, faulted_rows)
    t, names = log.t, log.names
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1e-3
    params = rb.stacked_params(names)
    if not estimators:
        raise EstimatorConfigError("no estimators to replay")
    said = notes if notes is not None else []
    try:
        _check_applies(cfg, estimators, log.have_raw)
    except EstimatorConfigError as exc:
        if not from_service:
            raise
        # a service config's Kalman filter serves the service's estimators: a replay that
        # has no use for it leaves it out, and says so
        cfg.pop("state_estimator")
        said.append(f"state_estimator: not used by this replay ({exc})")
    inputs = series.Inputs(t, log.q, log.tau)
    clock.lap("read")
    why_eager = "asked for"
    if compile is None:
        compile = (len(t) * len(names) >= COMPILE_FROM_ROWS
                   or _packages_cached(estimators, cfg, params, dt, log.have_raw))
        why_eager = ("a short log, and its compiled packages are not in the cache; --compile "
                     "builds them, minutes once")
    said.append("model: compiled packages (cache: " + str(cache_dir() / "aoti") + ")"
                if compile else f"model: eager ({why_eager})")
    clock.lap("choose")
    bar = tqdm(total=len(t) * (len(estimators) + 1), desc="replay", unit="sample",
               disable=not progress, leave=False, delay=2.0)
    results, building, running = _run_estimators(estimators, cfg, log, params, dt, compile,
                                                 inputs, bar, said)
    clock.lap("estimators")
    if timings is not None:  # the estimators' phase split: models built (and the path
        # chosen: whether the packages are cached), then run
        timings["build"] = building + timings.pop("choose")
        timings["estimators"] = running
    th_cfg = ThresholdConfig.model_validate(cfg.get("thresholds", {}) or {})
    thr: np.ndarray | dict[str, np.ndarray]
    if th_cfg.model_uncertainty.any:
        gmo_cfg = cfg.get("gmo", {}) or {}
        terms = LoggedTerms(params, log.q, log.tau, dt, compile,
                            bool(gmo_cfg.get("include_friction", True)))
        thr = model_error_thresholds(params, names, th_cfg, terms,
                                     instances(estimators, cfg, params, names, dt), results)
        said.append("thresholds: the running service's, from the model's error "
                    "(thresholds.model_uncertainty) through each observer's lag, at the "
                    "logged states")
        bar.update(len(t))
    else:
        every = int(cfg.get("threshold_every", 10))
        thr = _threshold_series(params, th_cfg, log.q, log.tau, dt, every, bar, compile,
                                names)
    bar.close()
    clock.lap("thresholds")
    wr_cfg = WrenchConfig.model_validate(cfg.get("wrench", {}) or {})
    disk_positions = rb.segments[names[0]].disk_positions
    rows = _write(out_csv, log.header, log.raw_rows, log.carried, t, names, results, thr, params,
                  th_cfg, wr_cfg, disk_positions, log.q)
    clock.lap("write")
    return rows


@dataclass
class _Log:
    """A logged CSV read and checked for a replay: its header and raw rows, the columns
    carried through to the output, the replayed segments, the sample times (s), the modal
    coefficients ``q`` (T, P, n; 1/m) as logged or from the raw sensor columns, the capstan
    torques (T, P, 2; N·m), the segments' sensing matrices and whether the raw sensor columns
    are there for every segment."""

    header: list[str]
    raw_rows: list[list[str]]
    carried: list[int]
    names: list[str]
    t: np.ndarray
    q: torch.Tensor
    tau: torch.Tensor
    sensing: torch.Tensor
    have_raw: bool


@dataclass
class _SegmentColumns:
    """Per replayed segment the column indices of ``q``, the torques and the raw sensors
    (None: absent), and every column an estimator reads (time included)."""

    q: list[list[int] | None]
    tau: list[list[int]]
    raw: list[list[int] | None]
    used: set[int]


def _read_log(data_csv: str | Path, rb: Robot, segments: Sequence[str] | None,
              faulted_rows: list[int] | None) -> _Log:
    """Read and check ``data_csv`` for the replay of ``segments`` (default: every segment of
    ``rb`` with torque columns); ``faulted_rows`` receives the lines of rows with a
    NaN/infinite sample. ``q`` comes from the raw sensor columns when a segment has no ``q``
    columns."""
    header, raw_rows, data, lines = _read_csv(Path(data_csv))
    if "t" not in header:
        raise EstimatorConfigError(f"{data_csv}: no 't' column")
    names = list(segments) if segments is not None else [
        s for s in rb.segments if f"{s}.tau0" in header]
    if not names:
        raise EstimatorConfigError(f"{data_csv}: no '<segment>.tau0' column for any of "
                                   f"{list(rb.segments)}")
    cols = _segment_columns(data_csv, header, rb, names)
    carried = [i for i in range(len(header)) if i not in cols.used]
    faulted = _check_values(Path(data_csv), header, raw_rows, data, lines, sorted(cols.used),
                            header.index("t"))
    if faulted_rows is not None:
        faulted_rows[:] = faulted
    t = data[:, header.index("t")]
    tau = torch.from_numpy(np.stack([data[:, c] for c in cols.tau], 1))  # (T, P, 2)
    have_raw = all(c is not None for c in cols.raw)
    sensing = torch.from_numpy(np.stack([rb.segments[s].sensor.matrix for s in names]))
    if all(c is not None for c in cols.q):
        q = torch.from_numpy(np.stack([data[:, c] for c in cols.q], 1))
    else:
        z_all = np.stack([data[:, c] for c in cols.raw], 1)
        q = torch.from_numpy(np.stack([rb.segments[s].sensor.solve(
            torch.from_numpy(z_all[:, i])).numpy() for i, s in enumerate(names)], 1))
    return _Log(header, raw_rows, carried, names, t, q, tau, sensing, have_raw)


def _segment_columns(data_csv: str | Path, header: list[str], rb: Robot,
                     names: Sequence[str]) -> _SegmentColumns:
    """The columns of each segment in ``names``: the torques, and ``q`` or the raw sensor
    columns (an error names what a segment lacks)."""
    n = rb.segments[names[0]].n_coords
    cols = _SegmentColumns([], [], [], {header.index("t")})
    for s in names:
        seg = rb.segments[s]
        qc = _columns(header, [f"{s}.q{i}" for i in range(n)])
        tc = _columns(header, [f"{s}.tau0", f"{s}.tau1"])
        ns = seg.sensor.n_strings
        rc = _columns(header, [f"{s}.string{i}" for i in range(ns)] + [f"{s}.theta0",
                                                                         f"{s}.theta1"])
        if tc is None:
            raise EstimatorConfigError(f"{data_csv}: missing {s}.tau0/{s}.tau1")
        if qc is None and rc is None:
            raise EstimatorConfigError(
                f"{data_csv}: segment {s} has neither {s}.q0…q{n - 1} nor raw sensor columns "
                f"{s}.string0…{ns - 1}, {s}.theta0/1")
        cols.q.append(qc)
        cols.tau.append(tc)
        cols.raw.append(rc)
        cols.used.update(qc or [])
        cols.used.update(tc)
        cols.used.update(rc or [])
    return cols


def _run_estimators(estimators: Sequence[str], cfg: Mapping[str, Any], log: _Log,
                    params: SegmentParams, dt: float, compile: bool, inputs: series.Inputs,
                    bar: tqdm, said: list[str]
                    ) -> tuple[dict[str, series.Estimates], float, float]:
    """Build and run each estimator over ``inputs`` in turn (how each ran into ``said``);
    return their estimates and the wall seconds spent building and running them."""
    results: dict[str, series.Estimates] = {}
    building = running = 0.0
    for name in estimators:
        t_build = time.perf_counter()
        cls = resolve_estimator(name)
        ecfg = dict(cfg.get(name, {}) or {})
        ecfg["dt_s"] = dt
        if cls is MomentumObserver:
            ecfg = _gmo_velocity(ecfg, log.q, log.have_raw, said, name)
        make = _stepped_factory(cls, params, ecfg, log.names, cfg, dt, log.have_raw,
                                log.sensing, compile)
        how = series.plan(cls, params, ecfg, log.names, compile, make)
        t_run = time.perf_counter()
        results[name], _ = series.run(how, inputs, bar)
        running += time.perf_counter() - t_run
        building += t_run - t_build
        path = results[name].path
        said.append(f"{name}: {how.how}" + (f", {path}" if path else ""))
    return results, building, running


class _Clock:
    """Wall seconds per phase into ``into`` (None: not kept)."""

    def __init__(self, into: dict[str, float] | None) -> None:
        self.into = into
        self.t = time.perf_counter()

    def lap(self, phase: str) -> None:
        now = time.perf_counter()
        if self.into is not None:
            self.into[phase] = now - self.t
        self.t = now


#: samples × segments from which a replay compiles its model by default even when its
#: packages are not in the cache yet (20 s at 1 kHz of one segment); with them there, it
#: always does. Measured on one core (docs/performance.md): the eager path costs ~2 ms a
#: sample with a backward difference and ~6 ms with the Kalman filter, the compiled one
#: ~0.17 ms and ~0.6 ms after milliseconds of loading its packages from the cache, or
#: 1–1.5 min of building each when it is not there.
COMPILE_FROM_ROWS = 20_000


def _packages_cached(estimators: Sequence[str], cfg: Mapping[str, Any],
                     params: SegmentParams, dt: float, have_raw: bool) -> bool:
    """Whether every compiled package a compiled replay of ``estimators`` would build is in
    the disk cache: per segment the batched cycle (a GMO on a backward or given velocity;
    the model-error thresholds), the stepped cycle of all segments (a GMO on the Kalman
    velocity) and the rigid-body model (the state-error thresholds; the JFD). False for any
    other estimator (its packages are not known here) and for a config the estimators refuse
    (the replay then says why)."""
    p = int(params.stiffness.shape[0])
    rows = [params.select(torch.tensor([i])) for i in range(p)]
    batch = series.COMPILED_BATCH
    try:
        th_cfg = ThresholdConfig.model_validate(cfg.get("thresholds", {}) or {})
    except ValidationError:
        return False
    if th_cfg.model_uncertainty.any:
        fr = bool((cfg.get("gmo", {}) or {}).get("include_friction", True))
        need = [partial(_cycle_cached, one, batch, fr) for one in rows]
    else:
        need = [partial(_rigid_body_cached, one, True) for one in rows]
    try:
        for name in estimators:
            cls = resolve_estimator(name)
            ecfg = {**(cfg.get(name, {}) or {}), "dt_s": dt}
            if cls is MomentumObserver:
                if have_raw:
                    ecfg["velocity"] = {"source": "kalman", **(ecfg.get("velocity") or {})}
                gcfg = MomentumObserver.validate_config(ecfg)
                fr = gcfg.include_friction
                need += ([partial(_cycle_cached, params, p, fr)]
                         if gcfg.velocity.source == "kalman"
                         else [partial(_cycle_cached, one, batch, fr) for one in rows])
            elif cls is JointForceDeviation:
                fr = JointForceDeviation.validate_config(ecfg).include_friction
                need += [partial(_rigid_body_cached, one, fr) for one in rows]
            else:
                return False
    except EstimatorConfigError:
        return False
    return all(check() for check in need)


def _rigid_body_cached(params: SegmentParams, with_friction: bool) -> bool:
    return RigidBodyModel(params, series.COMPILED_BATCH, compile=True,
                          with_friction=with_friction, backend="aot").is_cached()


def _cycle_cached(params: SegmentParams, batch: int, with_friction: bool) -> bool:
    return Evaluator(params, batch, compile=True, with_friction=with_friction).cycle_is_cached()


def _check_applies(cfg: Mapping[str, Any], estimators: Sequence[str], have_raw: bool) -> None:
    """A ``state_estimator`` section that this replay would not use is an error that says
    where the setting goes."""
    if "state_estimator" not in cfg:
        return
    if not have_raw:
        raise EstimatorConfigError(
            "the state_estimator section applies to raw sensor columns (<segment>.string…, "
            "<segment>.theta0/1), and this log has q columns: set the GMO's Kalman velocity "
            "under gmo.velocity.kalman instead (its noise on q: "
            "gmo.velocity.kalman.noise.modal_std_per_m, 1/m)")
    gmo = [e for e in estimators if resolve_estimator(e) is MomentumObserver]
    sources = {e: ((cfg.get(e) or {}).get("velocity") or {}).get("source", "kalman")
               for e in gmo}
    if not any(src == "kalman" for src in sources.values()):
        raise EstimatorConfigError(
            "the state_estimator section is the GMO's Kalman velocity on raw sensor columns, "
            f"and no replayed estimator uses one ({', '.join(estimators)}"
            f"{'; velocity ' + ', '.join(sources.values()) if sources else ''}): drop it, or "
            "replay gmo with velocity.source: kalman")


def _gmo_velocity(ecfg: dict[str, Any], q: torch.Tensor, have_raw: bool, said: list[str],
                  name: str) -> dict[str, Any]:
    """The GMO's velocity settings: on raw columns the Kalman filter by default; on ``q``
    columns a Kalman velocity's noise on ``q`` from the config, or estimated from the data
    (said in ``said``), never zero."""
    vel = dict(ecfg.get("velocity", {}) or {})
    if have_raw:
        vel.setdefault("source", "kalman")
        ecfg["velocity"] = vel
        return ecfg
    if vel.get("source") != "kalman":
        return ecfg
    kal = dict(vel.get("kalman", {}) or {})
    noise = dict(kal.get("noise", {}) or {})
    if float(noise.get("modal_std_per_m", 0.0)) > 0.0:
        said.append(f"{name}: noise on q from the config: {noise['modal_std_per_m']:.3g} (1/m)")
        return ecfg
    flat = q.reshape(len(q), -1).numpy()
    flat = flat[np.isfinite(flat).all(-1)]
    std = float(np.median(white_noise_std(flat))) if len(flat) > 3 else 0.0
    if not std > 0.0:
        raise EstimatorConfigError(
            f"{name}: the noise on q cannot be estimated from this log (too short or "
            "constant); set gmo.velocity.kalman.noise.modal_std_per_m (1/m)")
    said.append(f"{name}: noise on q estimated from the data: {std:.3g} (1/m) "
                "(set gmo.velocity.kalman.noise.modal_std_per_m to override)")
    noise["modal_std_per_m"] = std
    kal["noise"] = noise
    vel["kalman"] = kal
    ecfg["velocity"] = vel
    return ecfg


def _stepped_factory(cls: type[Estimator], params: SegmentParams, ecfg: dict[str, Any],
                     names: Sequence[str], cfg: Mapping[str, Any], dt: float, have_raw: bool,
                     sensing: torch.Tensor, compile: bool) -> Callable[[], Estimator]:
    """The estimator to step sample by sample (compiled per-cycle model call if asked)."""
    def make() -> Estimator:
        conf = dict(ecfg)
        if "compile" in cls.config_model.model_fields:
            conf["compile"] = compile
        if cls is MomentumObserver and have_raw:
            kcfg = dict(cfg.get("state_estimator", {}) or {})
            kcfg["dt_s"] = dt
            kf = KalmanStateEstimator(params, StateEstimatorConfig.model_validate(kcfg),
                                      sensing_matrix=sensing)
            return MomentumObserver(params, conf, segment_names=names,
                                    velocity=kf.as_velocity_source())
        return cls(params, conf, segment_names=names)

    return make


def _load_config(config: Mapping[str, Any] | str | Path | None) -> tuple[dict[str, Any], bool]:
    """The estimator settings, and whether they are a service config's ``estimators:``
    section (written for the service, of which a replay may use only a part)."""
    if config is None:
        return {}, False
    if isinstance(config, Mapping):
        data = dict(config)
    else:
        data = read_yaml_mapping(config, "replay configuration")
    if "estimators" in data and isinstance(data["estimators"], Mapping):
        return dict(data["estimators"]), True
    return data, False


def main(argv: Sequence[str] | None = None) -> int:
    """``crguard replay DATA.csv --robot ROBOT.yaml --out OUT.csv [--config FILE]
    [--estimators gmo,jfd]``."""
    ap = argparse.ArgumentParser(prog="crguard replay", description=__doc__.split("\n")[0])
    ap.add_argument("data", type=Path, help="logged CSV (see the module docs for columns)")
    ap.add_argument("--out", type=Path, required=True, help="output CSV")
    ap.add_argument("--config", type=Path, default=None,
                    help="estimator settings YAML (or a service config: its robot_file and "
                    "estimators sections are used)")
    ap.add_argument("--robot", type=Path, default=None, help="robot YAML (default: the "
                    "config's robot_file, else configs/robots/reference.yaml)")
    ap.add_argument("--estimators", default="gmo,jfd", help="comma-separated registry names")
    ap.add_argument("--segments", default=None, help="comma-separated segments (default: all "
                    "with columns in the file)")
    how = ap.add_mutually_exclusive_group()
    how.add_argument("--compile", dest="compile", action="store_const", const=True,
                     default=None, help="evaluate the model through compiled packages (cached "
                     "like the service's; minutes the first time); default: when they are "
                     f"in the cache, or for logs of {COMPILE_FROM_ROWS} samples × segments "
                     "or more")
    how.add_argument("--eager", dest="compile", action="store_const", const=False,
                     help="evaluate the model eagerly (no compile)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    faulted: list[int] = []
    try:
        robot_path = args.robot
        if robot_path is None and args.config is not None:
            raw = read_yaml_mapping(args.config, "replay configuration")
            if "robot_file" in raw:
                robot_path = (args.config.parent / raw["robot_file"]).resolve()
        if robot_path is None:
            robot_path = shipped("robots", "reference.yaml")
        notes: list[str] = []
        rows = replay(args.data, robot_path, args.out, args.estimators.split(","), args.config,
                      args.segments.split(",") if args.segments else None, faulted,
                      compile=args.compile, progress=not args.no_progress and sys.stderr.isatty(),
                      notes=notes)
    except (EstimatorConfigError, ConfigError, ValidationError, OSError, yaml.YAMLError) as exc:
        message = " ".join(str(exc).split())  # a config error's field list, on one line
        sys.stderr.write(f"crguard replay: {message}\n")
        return 2
    for line in notes:
        print(line)
    print(f"wrote {rows} rows to {args.out}")
    if faulted:
        shown = ", ".join(map(str, faulted[:10])) + (", …" if len(faulted) > 10 else "")
        print(f"{len(faulted)} input rows held a NaN or infinite sample (rows {shown}): their "
              "outputs carry the estimators' fault codes")
    return 0
