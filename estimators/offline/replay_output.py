"""The replay's detection side and its output CSV (:mod:`.replay`'s columns): thresholds over
the logged states, the k-consecutive detection of each estimator's residual, localization at
the detected samples and one output row per sample, segment and estimator."""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from crguard.segments import SegmentParams

from ..config import ThresholdConfig, WrenchConfig
from ..jfd import RigidBodyModel
from ..thresholds import ThresholdDetector
from ..wrench import WrenchSolver
from . import series

OUTPUT_COLUMNS = ["t", "segment", "estimator", "detected", "disk", "s_c", "fx", "fy",
                  "residual_norm", "margin", "runner_up", "loc_margin", "fit_residual", "fault"]

#: threshold states per batched sensitivity call
THRESHOLD_BATCH = 64
#: states per batched Jacobian call
EAGER_JACOBIAN_BATCH = 256


def _threshold_series(params: SegmentParams, th_cfg: ThresholdConfig, q: torch.Tensor,
                      tau: torch.Tensor, dt: float, every: int, bar: tqdm,
                      compile: bool = False, names: Sequence[str] | None = None) -> np.ndarray:
    """Thresholds (T, P, n) at every ``every``-th sample, held in between: at each, from the
    state ``q`` and its finite differences (zero for the first two samples) where they are
    finite, else the last thresholds (∞ before the first). ``compile``: the sensitivity by
    central differences through the compiled rigid-body model (an AOTInductor package from
    the service's cache, the JFD's), else forward-mode autograd over the eager model.
    ``names``: the segments' names (floors given by segment)."""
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
        one = params.select(torch.tensor([i]))
        det = ThresholdDetector(one, th_cfg, names=None if names is None else [names[i]])
        model = None
        if compile and len(rows):
            model = RigidBodyModel(one, series.COMPILED_BATCH, compile=True,
                                   with_friction=det.include_friction, backend="aot")
        for lo in range(0, len(rows), THRESHOLD_BATCH):
            k = torch.from_numpy(rows[lo:lo + THRESHOLD_BATCH])
            thr_at[np.flatnonzero(ok)[lo:lo + THRESHOLD_BATCH], i] = det.thresholds(
                q[k, i], qd[k, i], qdd[k, i], tau[k, i], model).numpy()
            if i == p - 1:
                bar.update(len(k) * every)
    # hold the last finite evaluation
    have = np.where(ok, np.arange(len(at)), -1)
    last = np.maximum.accumulate(have)
    held = np.where((last >= 0)[:, None, None], thr_at[np.maximum(last, 0)], math.inf)
    bar.update(max(0, t_len - len(rows) * every))
    return np.repeat(held, every, axis=0)[:t_len]


def _write(out_csv: str | Path, header: list[str], raw_rows: list[list[str]],
           carried: list[int], t: np.ndarray, names: Sequence[str],
           results: Mapping[str, series.Estimates],
           thr: np.ndarray | Mapping[str, np.ndarray], params: SegmentParams,
           th_cfg: ThresholdConfig, wr_cfg: WrenchConfig, disk_positions: Any,
           q: torch.Tensor) -> int:
    """Detection, localization at the detected samples, and the output rows; ``thr``: the
    thresholds (T, P, n) of every estimator, or of each by name."""
    fields = {name: _estimator_fields(est, len(t), len(names),
                                      thr[name] if isinstance(thr, Mapping) else thr, params,
                                      th_cfg, wr_cfg, disk_positions, q, names)
              for name, est in results.items()}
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


def _estimator_fields(est: series.Estimates, t_len: int, p: int, thr: np.ndarray,
                      params: SegmentParams, th_cfg: ThresholdConfig, wr_cfg: WrenchConfig,
                      disk_positions: Any, q: torch.Tensor,
                      names: Sequence[str]) -> list[list[str]]:
    """One estimator's output cells from ``disk`` to ``fit_residual``, one list per sample and
    segment (sample-major): its detection against ``thr`` and the localization at the samples
    where a segment detected."""
    detector = ThresholdDetector(params, th_cfg, names=names)
    detected, margin = detector.update_series(est.force, thr, est.valid)
    solver = WrenchSolver(params, disk_positions, wr_cfg)
    hits = np.flatnonzero(detected.any(-1))
    jac = _disk_jacobians(params, disk_positions, wr_cfg,
                          torch.nan_to_num(q[torch.from_numpy(hits)]))
    norm = np.sqrt((est.force ** 2).sum(-1))
    cols: list[list[str]] = []
    hit_index = {int(k): j for j, k in enumerate(hits)}
    idle = 0
    for k in range(t_len):
        j = hit_index.get(k)
        loc = None
        if j is None:
            idle += 1
        else:
            if idle:
                solver.idle(idle)
                idle = 0
            loc = solver.localize(est.force[k], jac[j], detected[k])
        for i in range(p):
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
    return cols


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
