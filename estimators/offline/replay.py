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
import csv
import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from pydantic import ValidationError
from tqdm import tqdm

from crguard.configs import shipped
from crguard.segments import Robot, SegmentParams, load_robot
from crguard.segments.aot import cache_dir
from crguard.segments.config import ConfigError

from ..base import Estimator, EstimatorConfigError
from ..config import StateEstimatorConfig, ThresholdConfig, WrenchConfig
from ..gmo import MomentumObserver
from ..registry import resolve_estimator
from ..state_estimation import KalmanStateEstimator
from ..thresholds import ThresholdDetector
from ..wrench import WrenchSolver
from . import series
from .signal_noise import white_noise_std

OUTPUT_COLUMNS = ["t", "segment", "estimator", "detected", "disk", "s_c", "fx", "fy",
                  "residual_norm", "margin", "runner_up", "loc_margin", "fit_residual", "fault"]


class ReplayInputError(EstimatorConfigError):
    """The input CSV cannot be replayed; the message names the file, row and column."""


def _float(v: str) -> float:
    try:
        return float(v)
    except ValueError:
        return math.nan


def _read_csv(path: Path) -> tuple[list[str], list[list[str]], np.ndarray, list[int]]:
    """Header, the raw rows (strings, for carried columns), all values as floats (NaN where
    a cell is not a number) and each row's line in the file."""
    try:
        with open(path, newline="") as fh:
            reader = csv.reader(fh)
            header = next(reader, None)
            if header is None:
                raise ReplayInputError(f"{path}: the file is empty; expected a header row "
                                       "(t, <segment>.q0…, <segment>.tau0, …)")
            raw: list[list[str]] = []
            lines: list[int] = []
            for row in reader:
                if not row:
                    continue
                if len(row) != len(header):
                    raise ReplayInputError(
                        f"{path}: row {reader.line_num} has {len(row)} fields, the header "
                        f"has {len(header)}")
                raw.append(row)
                lines.append(reader.line_num)
    except FileNotFoundError:
        raise ReplayInputError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise ReplayInputError(f"{path}: cannot be read as CSV: {exc}") from None
    if not raw:
        raise ReplayInputError(f"{path}: a header but no data rows")
    values = np.asarray([[_float(v) for v in row] for row in raw], dtype=float)
    return header, raw, values.reshape(len(raw), len(header)), lines


def _check_values(path: Path, header: list[str], raw: list[list[str]], values: np.ndarray,
                  lines: list[int], used: Sequence[int], t_col: int) -> list[int]:
    """Refuse text in the used columns and time that is not finite or not increasing; return
    the lines of rows with a NaN/infinite sample (which the estimators fault on)."""
    cols = sorted(used)
    for k, row in enumerate(raw):
        for c in cols:
            if math.isnan(values[k, c]) and row[c].strip().lower() not in ("nan", "+nan", "-nan"):
                raise ReplayInputError(
                    f"{path}: row {lines[k]}, column {header[c]}: {row[c][:40]!r} is not a number")
    t = values[:, t_col]
    for k in range(len(t)):
        if not math.isfinite(t[k]):
            raise ReplayInputError(
                f"{path}: row {lines[k]}, column t: time {raw[k][t_col]!r} is not finite")
        if k and not t[k] > t[k - 1]:
            how = "repeats" if t[k] == t[k - 1] else "goes back from"
            raise ReplayInputError(
                f"{path}: row {lines[k]}, column t: time {raw[k][t_col]} {how} the previous "
                f"row's {raw[k - 1][t_col]}; time must increase strictly")
    bad = ~np.isfinite(values[:, cols]).all(axis=1)
    return [lines[k] for k in np.flatnonzero(bad).tolist()]


def load_columns(path: str | Path, names: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """Sample times (T,) and the named columns (T, len(names)) of a log in this module's CSV
    format, with its checks (numbers, strictly increasing time); a missing column is a
    :class:`ReplayInputError` naming it and the columns the file has."""
    path = Path(path)
    header, raw, values, lines = _read_csv(path)
    missing = [c for c in ("t", *names) if c not in header]
    if missing:
        raise ReplayInputError(f"{path}: no column {', '.join(missing)} (the file has "
                               f"{', '.join(header[:12])}{', …' if len(header) > 12 else ''})")
    cols = [header.index(c) for c in names]
    t_col = header.index("t")
    bad = _check_values(path, header, raw, values, lines, cols, t_col)
    if bad:
        raise ReplayInputError(f"{path}: rows {bad[:5]} hold a NaN or infinite value in "
                               f"{', '.join(names[:4])}…")
    return values[:, t_col].copy(), values[:, cols].copy()


def _columns(header: list[str], names: Sequence[str]) -> list[int] | None:
    try:
        return [header.index(c) for c in names]
    except ValueError:
        return None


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
    it (:data:`COMPILE_FROM_ROWS`). ``notes``, when given, receives one line per choice the
    replay made (the model path, where the noise on ``q`` came from); ``timings`` the wall
    seconds of its phases (``read``, ``build``: the estimators and their model packages,
    compiled or loaded, ``estimators``: their runs, ``thresholds``, ``write``).
    """
    clock = _Clock(timings)
    cfg = _load_config(config)
    rb = robot if isinstance(robot, Robot) else load_robot(robot)
    header, raw_rows, data, lines = _read_csv(Path(data_csv))
    if "t" not in header:
        raise EstimatorConfigError(f"{data_csv}: no 't' column")
    names = list(segments) if segments is not None else [
        s for s in rb.segments if f"{s}.tau0" in header]
    if not names:
        raise EstimatorConfigError(f"{data_csv}: no '<segment>.tau0' column for any of "
                                   f"{list(rb.segments)}")
    n = rb.segments[names[0]].n_coords
    used: set[int] = {header.index("t")}
    q_cols, tau_cols, raw_cols = [], [], []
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
        q_cols.append(qc)
        tau_cols.append(tc)
        raw_cols.append(rc)
        used.update(qc or [])
        used.update(tc)
        used.update(rc or [])
    carried = [i for i in range(len(header)) if i not in used]
    faulted = _check_values(Path(data_csv), header, raw_rows, data, lines, sorted(used),
                            header.index("t"))
    if faulted_rows is not None:
        faulted_rows[:] = faulted
    t = data[:, header.index("t")]
    tau = torch.from_numpy(np.stack([data[:, c] for c in tau_cols], 1))  # (T, P, 2)
    have_raw = all(c is not None for c in raw_cols)
    sensing = torch.from_numpy(np.stack([rb.segments[s].sensor.matrix for s in names]))
    if all(c is not None for c in q_cols):
        q = torch.from_numpy(np.stack([data[:, c] for c in q_cols], 1))
    else:
        z_all = np.stack([data[:, c] for c in raw_cols], 1)
        q = torch.from_numpy(np.stack([rb.segments[s].sensor.solve(
            torch.from_numpy(z_all[:, i])).numpy() for i, s in enumerate(names)], 1))
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1e-3
    params = rb.stacked_params(names)
    if not estimators:
        raise EstimatorConfigError("no estimators to replay")
    _check_applies(cfg, estimators, have_raw)
    said = notes if notes is not None else []
    if compile is None:
        compile = len(t) * len(names) >= COMPILE_FROM_ROWS
    said.append("model: compiled packages (cache: " + str(cache_dir() / "aoti") + ")"
                if compile else "model: eager (short log; --compile to use the compiled path)")
    inputs = series.Inputs(t, q, tau)
    clock.lap("read")
    bar = tqdm(total=len(t) * (len(estimators) + 1), desc="replay", unit="sample",
               disable=not progress, leave=False, delay=2.0)
    results: dict[str, series.Estimates] = {}
    building = running = 0.0
    for name in estimators:
        t_build = time.perf_counter()
        cls = resolve_estimator(name)
        ecfg = dict(cfg.get(name, {}) or {})
        ecfg["dt_s"] = dt
        if cls is MomentumObserver:
            ecfg = _gmo_velocity(ecfg, q, have_raw, said, name)
        make = _stepped_factory(cls, params, ecfg, names, cfg, dt, have_raw, sensing, compile)
        how = series.plan(cls, params, ecfg, names, compile, make)
        t_run = time.perf_counter()
        results[name], _ = series.run(how, inputs, bar)
        running += time.perf_counter() - t_run
        building += t_run - t_build
        said.append(f"{name}: {how.how}")
    clock.lap("estimators")
    if timings is not None:  # the estimators' phase split: models built, then run
        timings["build"], timings["estimators"] = building, running
    th_cfg = ThresholdConfig.model_validate(cfg.get("thresholds", {}) or {})
    every = int(cfg.get("threshold_every", 10))
    thr = _threshold_series(params, th_cfg, q, tau, dt, every, bar)
    bar.close()
    clock.lap("thresholds")
    wr_cfg = WrenchConfig.model_validate(cfg.get("wrench", {}) or {})
    disk_positions = rb.segments[names[0]].disk_positions
    rows = _write(out_csv, header, raw_rows, carried, t, names, results, thr, params, th_cfg,
                  wr_cfg, disk_positions, q)
    clock.lap("write")
    return rows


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


#: samples × segments from which a replay compiles its model by default (20 s at 1 kHz of
#: one segment). Measured on one core (docs/performance.md): the eager model costs ~1.8 ms a
#: sample with a backward difference and ~7 ms with the Kalman filter, the compiled one
#: 0.3–0.6 ms after 2–3 s of loading its packages from the cache, or 1–1.5 min of building
#: each when it is not there.
COMPILE_FROM_ROWS = 20_000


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


def _threshold_series(params: SegmentParams, th_cfg: ThresholdConfig, q: torch.Tensor,
                      tau: torch.Tensor, dt: float, every: int, bar: tqdm) -> np.ndarray:
    """Thresholds (T, P, n) at every ``every``-th sample, held in between: at each, from the
    state ``q`` and its finite differences (zero for the first two samples) where they are
    finite, else the last thresholds (∞ before the first)."""
    t_len, p, n = q.shape
    at = np.arange(0, t_len, every)
    qd = torch.zeros_like(q)
    qdd = torch.zeros_like(q)
    qd[2:] = (q[2:] - q[1:-1]) / dt
    qdd[2:] = (q[2:] - 2 * q[1:-1] + q[:-2]) / dt**2
    ok = (torch.isfinite(q).all(-1) & torch.isfinite(qd).all(-1)).all(-1).numpy()[at]
    rows = at[ok]
    thr_at = np.full((len(at), p, n), math.inf)
    for i in range(p):
        det = ThresholdDetector(params.select(torch.tensor([i])), th_cfg)
        for lo in range(0, len(rows), THRESHOLD_BATCH):
            k = torch.from_numpy(rows[lo:lo + THRESHOLD_BATCH])
            thr_at[np.flatnonzero(ok)[lo:lo + THRESHOLD_BATCH], i] = det.thresholds(
                q[k, i], qd[k, i], qdd[k, i], tau[k, i]).numpy()
            if i == p - 1:
                bar.update(len(k) * every)
    # hold the last finite evaluation
    have = np.where(ok, np.arange(len(at)), -1)
    last = np.maximum.accumulate(have)
    held = np.where((last >= 0)[:, None, None], thr_at[np.maximum(last, 0)], math.inf)
    bar.update(max(0, t_len - len(rows) * every))
    return np.repeat(held, every, axis=0)[:t_len]


#: threshold states per batched sensitivity call
THRESHOLD_BATCH = 64


def _write(out_csv: str | Path, header: list[str], raw_rows: list[list[str]],
           carried: list[int], t: np.ndarray, names: Sequence[str],
           results: Mapping[str, series.Estimates], thr: np.ndarray, params: SegmentParams,
           th_cfg: ThresholdConfig, wr_cfg: WrenchConfig, disk_positions: Any,
           q: torch.Tensor) -> int:
    """Detection, localization at the detected samples, and the output rows."""
    fields: dict[str, list[list[str]]] = {}
    for name, est in results.items():
        detector = ThresholdDetector(params, th_cfg)
        detected, margin = detector.update_series(est.force, thr, est.valid)
        solver = WrenchSolver(params, disk_positions, wr_cfg)
        hits = np.flatnonzero(detected.any(-1))
        jac = _disk_jacobians(params, disk_positions, wr_cfg,
                              torch.nan_to_num(q[torch.from_numpy(hits)]))
        norm = np.sqrt((est.force ** 2).sum(-1))
        cols: list[list[str]] = []
        hit_index = {int(k): j for j, k in enumerate(hits)}
        idle = 0
        for k in range(len(t)):
            j = hit_index.get(k)
            loc = None
            if j is None:
                idle += 1
            else:
                if idle:
                    solver.idle(idle)
                    idle = 0
                loc = solver.localize(est.force[k], jac[j], detected[k])
            for i in range(len(names)):
                hit = bool(detected[k, i])
                if hit and loc is not None:
                    cols.append([f"{int(loc.disk[i])}", f"{loc.s_c[i]:.6f}",
                                 f"{loc.wrench[i, 0]:.4f}", f"{loc.wrench[i, 1]:.4f}",
                                 f"{float(norm[k, i]):.6g}", f"{float(margin[k, i]):.4f}",
                                 f"{int(loc.runner_up[i])}", f"{loc.margin[i]:.4f}",
                                 f"{loc.residual[i]:.6g}"])
                else:
                    cols.append(["0", "", "", "", f"{float(norm[k, i]):.6g}",
                                 f"{float(margin[k, i]):.4f}", "0", "", ""])
        fields[name] = cols
    out_rows = 0
    with open(out_csv, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(OUTPUT_COLUMNS + [header[i] for i in carried])
        p = len(names)
        for k in range(len(t)):
            extra = [raw_rows[k][i] for i in carried]
            stamp = f"{t[k]:.6f}"
            for name, est in results.items():
                rows = fields[name]
                for i, s in enumerate(names):
                    f = rows[k * p + i]
                    writer.writerow([stamp, s, name, "1" if f[0] != "0" else "0", *f,
                                     str(int(est.code[k, i]))] + extra)
                    out_rows += 1
    return out_rows


def _disk_jacobians(params: SegmentParams, disk_positions: Any, wr_cfg: WrenchConfig,
                    q: torch.Tensor) -> np.ndarray:
    """Body Jacobians at every candidate disk (K, P, D, 6, n) for states ``q`` (K, P, n),
    per segment in batched calls."""
    k, p, _ = q.shape
    if k == 0:
        return np.zeros((0,))
    out = []
    for i in range(p):
        parts = []
        for lo in range(0, k, EAGER_JACOBIAN_BATCH):
            rows = q[lo:lo + EAGER_JACOBIAN_BATCH, i]
            # the solver's Jacobians are per parameter row: one row per state
            solver = WrenchSolver(params.select(torch.full((len(rows),), i)), disk_positions,
                                  wr_cfg)
            parts.append(solver.jacobians(rows))
        out.append(torch.cat(parts).numpy())
    return np.stack(out, 1)


#: states per batched Jacobian call
EAGER_JACOBIAN_BATCH = 256


def _load_config(config: Mapping[str, Any] | str | Path | None) -> dict[str, Any]:
    if config is None:
        return {}
    if isinstance(config, Mapping):
        data = dict(config)
    else:
        with open(config) as fh:
            data = yaml.safe_load(fh) or {}
    if "estimators" in data and isinstance(data["estimators"], Mapping):
        data = dict(data["estimators"])
    return data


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
                     "like the service's; minutes the first time); default: for logs of "
                     f"{COMPILE_FROM_ROWS} samples × segments or more")
    how.add_argument("--eager", dest="compile", action="store_const", const=False,
                     help="evaluate the model eagerly (no compile)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    faulted: list[int] = []
    try:
        robot_path = args.robot
        if robot_path is None and args.config is not None:
            with open(args.config) as fh:
                raw = yaml.safe_load(fh) or {}
            if isinstance(raw, Mapping) and "robot_file" in raw:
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
