"""The detection record from a suite run: per-run CSV, metrics, a summary table, figures.

Definitions (per estimator setting; times on the loop clock):

- *contact-free time*: every contact-free run after the settle window, and every contact run
  between the settle window and its onset; an alarm there is false. ``false_contact_per_hour``
  counts CONTACT onsets and STOPs (a STOP straight from RUN is also a contact report),
  ``false_stop_per_hour`` the STOPs alone.
- *detected*: a CONTACT or STOP at or after the onset, before the run ends, in a run without
  an earlier false STOP (a latched robot reports nothing more).
- *target disks*: distal 2–6 and proximal 3–6 (the disks nearest a segment's base move least
  under a contact and are excluded from the sensitivity target).
- ``min_detectable_n`` per disk: the smallest force F such that the runs on that disk with at
  least F are detected in ≥ 95 % (at least five such runs; None where no F qualifies).
- *isolation*, 0.25 s after the onset, runs of ≥ 10 N as steps or ramps (an impulse is over by
  then) that have a contact estimate then: the right segment, the right disk, the force error
  ``|‖f̂‖ − F(t)|/F(t)`` and the direction error in the disk plane.
- delays: onset → first CONTACT (or STOP) and onset → first STOP, p50 and p95 over the runs
  counted (an undetected run counts as an infinite delay, so a p95 is finite only when ≥ 95 %
  of them are detected).

Forces N, times s (delays ms), rates as fractions 0…1.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from .run import ISOLATION_S, SuiteRun
from .suite import Scenario
from .watch import Outcome

TARGET_DISKS = {"distal": range(2, 7), "proximal": range(3, 7)}


def _finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _pct(values: np.ndarray, q: float) -> float:
    if values.size == 0:
        return math.nan
    return float(np.percentile(values, q, method="higher"))


def metrics(run: SuiteRun, setting: str, settle_s: float) -> dict[str, Any]:
    """The detection record of one setting (see the module docstring)."""
    sc = run.scenarios
    out = run.outcomes[setting]
    dur = run.duration_s
    onset = np.array([s.onset_s for s in sc])
    contact = np.array([s.has_contact for s in sc])
    free_s = float(np.where(contact, np.clip(onset - settle_s, 0, dur - settle_s),
                            dur - settle_s).sum())
    hours = free_s / 3600.0
    alarms = out.early_contacts + out.early_stops
    force = np.array([s.force_n for s in sc])
    shape = np.array([s.shape for s in sc])
    seg = np.array([s.segment or "" for s in sc])
    disk = np.array([s.disk for s in sc])
    detected = contact & np.isfinite(out.late_contact_t) & (out.early_stops == 0)
    target = contact & np.array([s.segment is not None and s.disk in TARGET_DISKS.get(
        s.segment, ()) for s in sc])
    sel10 = target & (force >= 10.0)
    # minimum detectable force per disk
    min_force: dict[str, float | None] = {}
    for name in sorted(set(seg[contact])):
        for d in sorted(set(disk[contact & (seg == name)])):
            rows = contact & (seg == name) & (disk == d)
            f, hit = force[rows], detected[rows]
            best = None
            for cut in np.sort(f)[::-1]:
                m = f >= cut
                if m.sum() >= 5 and hit[m].mean() >= 0.95:
                    best = float(cut)
            min_force[f"{name}_{d}"] = best
    # delays
    with np.errstate(invalid="ignore"):  # inf − inf where neither happened
        delay_c = np.where(detected, out.late_contact_t - onset, math.inf)
        delay_s = np.where(contact & (out.early_stops == 0), out.late_stop_t - onset, math.inf)
    step25 = contact & (shape == "step") & (force >= 25.0)
    # isolation
    seg_row = np.array([(["proximal", "distal"].index(s.segment) if s.segment else -1)
                        for s in sc])
    iso = contact & (force >= 10.0) & (shape != "impulse") & (out.iso_row >= 0)
    right_seg = out.iso_row == seg_row
    right_disk = right_seg & (out.iso_disk == disk)
    f_true = force * np.array([float(s.contact_scale(s.onset_s + ISOLATION_S)) for s in sc])
    f_est = np.hypot(out.iso_force[:, 0], out.iso_force[:, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        f_err = np.abs(f_est - f_true) / f_true * 100.0
    true_dir = np.array([s.direction_rad for s in sc])
    est_dir = np.arctan2(out.iso_force[:, 1], out.iso_force[:, 0])
    dir_err = np.degrees(np.abs(np.angle(np.exp(1j * (est_dir - true_dir)))))
    return {
        "runs": len(sc),
        "contact_free_minutes": free_s / 60.0,
        "false_stop_per_hour": float(out.early_stops.sum()) / hours if hours else math.nan,
        "false_contact_per_hour": float(alarms.sum()) / hours if hours else math.nan,
        "false_alarm_runs": int((alarms > 0).sum()),
        "detect_rate_10n": float(detected[sel10].mean()) if sel10.any() else math.nan,
        "detect_runs_10n": int(sel10.sum()),
        "min_detectable_n": min_force,
        "contact_delay_p50_ms": _pct(delay_c[contact], 50) * 1e3,
        "contact_delay_p95_ms": _pct(delay_c[contact], 95) * 1e3,
        "stop_delay_p50_ms_25n": _pct(delay_s[step25], 50) * 1e3,
        "stop_delay_p95_ms_25n": _pct(delay_s[step25], 95) * 1e3,
        "stop_runs_25n": int(step25.sum()),
        "right_segment_rate": float(right_seg[iso].mean()) if iso.any() else math.nan,
        "right_disk_rate": float(right_disk[iso].mean()) if iso.any() else math.nan,
        "isolation_runs": int(iso.sum()),
        "isolation_missing": int((contact & (force >= 10.0) & (shape != "impulse")
                                  & (out.iso_row < 0)).sum()),
        "force_error_median_pct": (float(np.median(f_err[iso & right_disk]))
                                   if (iso & right_disk).any() else math.nan),
        "direction_error_median_deg": (float(np.median(dir_err[iso & right_disk]))
                                       if (iso & right_disk).any() else math.nan),
    }


def jsonable(x: Any) -> Any:
    """Non-finite floats as None, recursively (JSON has no inf or NaN)."""
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items()}
    if isinstance(x, float):
        return _finite_or_none(x)
    return x


def write_runs_csv(path: Path, run: SuiteRun) -> Path:
    """One row per run and setting: the scenario and what the stages reported."""
    fields = ["setting", "index", "seed", "motion", "base", "segment", "disk", "force_n",
              "direction_deg", "shape", "onset_s", *[f"factor_{k}" for k in
                                                    run.scenarios[0].factors],
              "first_contact_s", "first_stop_s", "stop_faults", "early_contacts",
              "early_stops", "late_contact_s", "late_stop_s", "iso_segment", "iso_disk",
              "iso_fx_n", "iso_fy_n"]
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(fields)
        for name, out in run.outcomes.items():
            for i, s in enumerate(run.scenarios):
                w.writerow(_row(name, s, out, i))
    return path


def _row(name: str, s: Scenario, out: Outcome, i: int) -> list[Any]:
    seg_names = ("proximal", "distal")
    return [name, s.index, s.seed, s.motion, s.base, s.segment or "", s.disk,
            f"{s.force_n:.6f}", f"{math.degrees(s.direction_rad):.6f}", s.shape,
            f"{s.onset_s:.4f}" if math.isfinite(s.onset_s) else "",
            *[f"{v:.4f}" for v in s.factors.values()],
            _t(out.first_contact_t[i]), _t(out.first_stop_t[i]), int(out.stop_faults[i]),
            int(out.early_contacts[i]), int(out.early_stops[i]), _t(out.late_contact_t[i]),
            _t(out.late_stop_t[i]),
            seg_names[out.iso_row[i]] if out.iso_row[i] >= 0 else "", int(out.iso_disk[i]),
            f"{out.iso_force[i, 0]:.6f}", f"{out.iso_force[i, 1]:.6f}"]


def _t(x: float) -> str:
    return f"{x:.6f}" if math.isfinite(x) else ""


def format_table(records: dict[str, dict[str, Any]]) -> str:
    """The headline metrics of every setting, one column each."""
    keys = ["runs", "contact_free_minutes", "false_stop_per_hour", "false_contact_per_hour",
            "detect_rate_10n", "contact_delay_p50_ms", "contact_delay_p95_ms",
            "stop_delay_p95_ms_25n", "right_segment_rate", "right_disk_rate",
            "force_error_median_pct", "direction_error_median_deg"]
    names = list(records)
    width = max(len(k) for k in keys)
    lines = [" " * width + "  " + "  ".join(f"{n:>14}" for n in names)]
    for k in keys:
        cells = []
        for n in names:
            v = records[n].get(k)
            cells.append(f"{v:>14.3f}" if isinstance(v, float) else f"{v!s:>14}")
        lines.append(f"{k:<{width}}  " + "  ".join(cells))
    for n in names:
        md = records[n]["min_detectable_n"]
        lines.append(f"min detectable force ({n}), N: " + ", ".join(
            f"{k} {'-' if v is None else f'{v:.1f}'}" for k, v in md.items()))
    return "\n".join(lines)


def _save(fig: Any, path: Path) -> Path:
    """Lay out, write (PNG, 110 dpi) and close a figure of :func:`figures`; returns its path."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def figures(out_dir: Path, run: SuiteRun, setting: str) -> list[Path]:
    """Sensitivity per disk, delay histograms, disk confusion, false alarms over time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sc = run.scenarios
    out = run.outcomes[setting]
    onset = np.array([s.onset_s for s in sc])
    contact = np.array([s.has_contact for s in sc])
    force = np.array([s.force_n for s in sc])
    detected = contact & np.isfinite(out.late_contact_t) & (out.early_stops == 0)
    files: list[Path] = []

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    bins = np.geomspace(3.0, 40.0, 7)
    centres = np.sqrt(bins[:-1] * bins[1:])
    for ax, name in zip(axes, ("proximal", "distal"), strict=True):
        for d in range(1, 7):
            rows = contact & (np.array([s.segment for s in sc]) == name) & (
                np.array([s.disk for s in sc]) == d)
            rate = [detected[rows & (force >= lo) & (force < hi)].mean()
                    if (rows & (force >= lo) & (force < hi)).any() else np.nan
                    for lo, hi in zip(bins[:-1], bins[1:], strict=True)]
            ax.plot(centres, rate, marker="o", label=f"disk {d}")
        ax.axhline(0.95, color="grey", lw=0.8, ls="--")
        ax.set_xscale("log")
        ax.set_xlim(bins[0], bins[-1])  # also when a small suite has no run in a bin
        ax.set_title(f"{name}: detection probability ({setting})")
        ax.set_xlabel("contact force, N")
    axes[0].set_ylabel("detected")
    axes[1].legend(fontsize=8)
    files.append(_save(fig, out_dir / f"sensitivity_{setting}.png"))

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    stopped = contact & np.isfinite(out.late_stop_t)
    # masked first: a contact-free row's onset is inf (inf − inf warns)
    dc = (out.late_contact_t[detected] - onset[detected]) * 1e3
    ds = (out.late_stop_t[stopped] - onset[stopped]) * 1e3
    for ax, data, title in ((axes[0], dc, "onset → CONTACT"), (axes[1], ds, "onset → STOP")):
        ax.hist(data, bins=30, color="tab:blue")
        ax.set_title(f"{title}, ms ({len(data)} runs)")
        ax.set_xlabel("delay, ms")
    files.append(_save(fig, out_dir / f"delays_{setting}.png"))

    conf = np.zeros((13, 13))  # true chain disk (1…12) × reported (0: none)
    for i, s in enumerate(sc):
        if not s.has_contact or s.shape == "impulse" or s.force_n < 10.0:
            continue
        true = (6 if s.segment == "distal" else 0) + s.disk
        rep = 0 if out.iso_row[i] < 0 else 6 * int(out.iso_row[i]) + int(out.iso_disk[i])
        conf[true, rep] += 1
    fig, ax = plt.subplots(figsize=(6, 5))
    im = ax.imshow(conf[1:], cmap="Blues", aspect="auto")
    labels = ["none"] + [f"P{d}" for d in range(1, 7)] + [f"D{d}" for d in range(1, 7)]
    ax.set_xticks(range(13), labels, fontsize=7)
    ax.set_yticks(range(12), labels[1:], fontsize=7)
    ax.set_xlabel("reported 0.25 s after onset")
    ax.set_ylabel("touched disk")
    ax.set_title(f"disk confusion, ≥ 10 N ({setting})")
    fig.colorbar(im, ax=ax)
    files.append(_save(fig, out_dir / f"confusion_{setting}.png"))

    fig, ax = plt.subplots(figsize=(8, 3.2))
    t_alarm = out.first_contact_t[(out.early_contacts + out.early_stops) > 0]
    ax.hist(t_alarm, bins=list(np.linspace(0, run.duration_s, 41)), color="tab:red")
    ax.set_title(f"false alarms over run time ({len(t_alarm)} runs of {len(sc)}, {setting})")
    ax.set_xlabel("loop time of the first false alarm, s")
    files.append(_save(fig, out_dir / f"false_alarms_{setting}.png"))
    return files


def read_runs(paths: list[Path]) -> SuiteRun:
    """The suite run written by :func:`write_runs_csv` into ``runs.csv`` (one or several
    shards, each with its ``summary.json``), for metrics and figures over all of them."""
    from .watch import Outcome

    scenarios: dict[tuple[int, int], Scenario] = {}
    rows: dict[str, dict[tuple[int, int], dict[str, str]]] = {}
    meta = [json.loads((p / "summary.json").read_text()) for p in paths]
    if len({(m["rate_hz"], m["duration_s"]) for m in meta}) != 1:
        raise ValueError("the shards ran at different rates or durations; combine like runs")
    for p in paths:
        with open(p / "runs.csv", newline="") as fh:
            for r in csv.DictReader(fh):
                key = (int(r["seed"]), int(r["index"]))
                rows.setdefault(r["setting"], {})[key] = r
                if key not in scenarios:
                    scenarios[key] = _scenario(r)
    keys = sorted(scenarios)
    outcomes = {}
    seg_names = ("proximal", "distal")
    for name, by_key in rows.items():
        missing = [k for k in keys if k not in by_key]
        if missing:
            raise ValueError(f"setting {name} lacks {len(missing)} runs; combine shards that "
                             "ran the same settings")
        out = Outcome(len(keys))
        for i, k in enumerate(keys):
            r = by_key[k]
            out.first_contact_t[i], out.first_stop_t[i] = _f(r["first_contact_s"]), _f(
                r["first_stop_s"])
            out.stop_faults[i] = int(r["stop_faults"])
            out.early_contacts[i], out.early_stops[i] = int(r["early_contacts"]), int(
                r["early_stops"])
            out.late_contact_t[i], out.late_stop_t[i] = _f(r["late_contact_s"]), _f(
                r["late_stop_s"])
            out.iso_row[i] = seg_names.index(r["iso_segment"]) if r["iso_segment"] else -1
            out.iso_disk[i] = int(r["iso_disk"])
            out.iso_force[i] = float(r["iso_fx_n"]), float(r["iso_fy_n"])
        outcomes[name] = out
    m = meta[0]
    return SuiteRun([scenarios[k] for k in keys], outcomes, float(m["rate_hz"]),
                    float(m["duration_s"]), int(m["plant_substeps"]),
                    sum(float(x["wall_s"]) for x in meta),
                    sum(float(x["compile_s"]) for x in meta),
                    preroll_s=sum(float(x.get("preroll_s") or 0.0) for x in meta))


def _f(text: str) -> float:
    return float(text) if text else math.inf


def _scenario(r: dict[str, str]) -> Scenario:
    factors = {k[len("factor_"):]: float(v) for k, v in r.items() if k.startswith("factor_")}
    return Scenario(index=int(r["index"]), seed=int(r["seed"]), motion=r["motion"],
                    base=r["base"], segment=r["segment"] or None, disk=int(r["disk"]),
                    force_n=float(r["force_n"]), direction_rad=math.radians(
                        float(r["direction_deg"])), shape=r["shape"],
                    onset_s=_f(r["onset_s"]), factors=factors)
