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
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from pydantic import ValidationError

from crguard.configs import shipped
from crguard.segments import Robot, load_robot
from crguard.segments.config import ConfigError

from .base import Estimator, EstimatorConfigError
from .config import StateEstimatorConfig, ThresholdConfig, WrenchConfig
from .gmo import MomentumObserver
from .registry import resolve_estimator
from .state_estimation import KalmanStateEstimator
from .thresholds import ThresholdDetector
from .wrench import WrenchSolver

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
           faulted_rows: list[int] | None = None) -> int:
    """Run ``estimators`` over a logged CSV; write ``out_csv``; return the rows written.
    ``faulted_rows``, when given, receives the file lines of samples with a NaN/infinite value.

    ``config`` (a mapping or a YAML file) may hold ``gmo``, ``jfd`` (or any registered name),
    ``state_estimator``, ``thresholds`` and ``wrench`` sections; an ``estimators:`` section
    of a service config is accepted too. ``segments`` defaults to every segment of the robot
    with columns in the file.
    """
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
    instances: dict[str, Estimator] = {}
    for name in estimators:
        cls = resolve_estimator(name)
        ecfg = dict(cfg.get(name, {}) or {})
        ecfg["dt_s"] = dt
        if cls is MomentumObserver and have_raw:
            src = ecfg.get("velocity", {}).get("source", "kalman")
            if src == "kalman":
                kcfg = dict(cfg.get("state_estimator", {}) or {})
                kcfg["dt_s"] = dt
                kf = KalmanStateEstimator(params, StateEstimatorConfig.model_validate(kcfg),
                                          sensing_matrix=sensing)
                instances[name] = MomentumObserver(params, ecfg, segment_names=names,
                                                   velocity=kf.as_velocity_source())
                continue
        instances[name] = cls(params, ecfg, segment_names=names)
    th_cfg = ThresholdConfig.model_validate(cfg.get("thresholds", {}) or {})
    detectors = {name: ThresholdDetector(params, th_cfg) for name in instances}
    wr_cfg = WrenchConfig.model_validate(cfg.get("wrench", {}) or {})
    solvers = {name: WrenchSolver(params, rb.segments[names[0]].disk_positions, wr_cfg)
               for name in instances}
    every = int(cfg.get("threshold_every", 10))

    out_rows = 0
    with open(out_csv, "w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(OUTPUT_COLUMNS + [header[i] for i in carried])
        q_prev = q_prev2 = None
        thr = None
        for k in range(len(t)):
            qk, tk = q[k], tau[k]
            jac = solvers[next(iter(solvers))].jacobians(torch.nan_to_num(qk))
            if k % every == 0 or thr is None:
                if q_prev is not None and q_prev2 is not None:
                    qd_k = (qk - q_prev) / dt
                    qdd_k = (qk - 2 * q_prev + q_prev2) / dt**2
                else:
                    qd_k = qdd_k = torch.zeros_like(qk)
                if torch.isfinite(qk).all() and torch.isfinite(qd_k).all():
                    thr = detectors[next(iter(detectors))].thresholds(qk, qd_k, qdd_k, tk)
                elif thr is None:
                    thr = torch.full_like(qk, math.inf)
            q_prev2, q_prev = q_prev, qk
            extra = [raw_rows[k][i] for i in carried]
            for name, est in instances.items():
                res = est.step(float(t[k]), qk, tk)
                force = res.force.clone()
                det = detectors[name].update(force, thr, res.valid)
                loc = solvers[name].localize(force, jac, det.detected.numpy())
                for i, s in enumerate(names):
                    hit = bool(det.detected[i])
                    row = [f"{t[k]:.6f}", s, name, int(hit),
                           int(loc.disk[i]) if hit else 0,
                           f"{loc.s_c[i]:.6f}" if hit else "",
                           f"{loc.wrench[i, 0]:.4f}" if hit else "",
                           f"{loc.wrench[i, 1]:.4f}" if hit else "",
                           f"{float(force[i].norm()):.6g}", f"{float(det.margin[i]):.4f}",
                           int(loc.runner_up[i]) if hit else 0,
                           f"{loc.margin[i]:.4f}" if hit else "",
                           f"{loc.residual[i]:.6g}" if hit else "",
                           int(res.fault_code[i])]
                    writer.writerow(row + extra)
                    out_rows += 1
    return out_rows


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
        rows = replay(args.data, robot_path, args.out, args.estimators.split(","), args.config,
                      args.segments.split(",") if args.segments else None, faulted)
    except (EstimatorConfigError, ConfigError, ValidationError, OSError, yaml.YAMLError) as exc:
        message = " ".join(str(exc).split())  # a config error's field list, on one line
        sys.stderr.write(f"crguard replay: {message}\n")
        return 2
    print(f"wrote {rows} rows to {args.out}")
    if faulted:
        shown = ", ".join(map(str, faulted[:10])) + (", …" if len(faulted) > 10 else "")
        print(f"{len(faulted)} input rows held a NaN or infinite sample (rows {shown}): their "
              "outputs carry the estimators' fault codes")
    return 0
