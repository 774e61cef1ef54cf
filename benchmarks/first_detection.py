"""Where the first detection lands: the chain localization, cycle by cycle, after a step contact.

The real service (configs/service/sim.yaml: coupled chain, compiled model, backward difference)
runs beside the simulated robot, as `crguard sim` does. The scenario is the end-to-end test's:
a [20, −15] N step at the distal 4th disk from 1.0 s to 1.8 s. Every localization the contact
stage makes is recorded (the localizer's own outputs, read after each call), and the script
reports, from the step on:

- each cycle's best disk, the fit residual of the true disk and of the best other disk, and
  the fitted force;
- the first cycle from which the true disk stays the best fit, and the force then;
- the disks named by the first CONTACT and STOP events;
- at rest before the step: how many cycles the residual left its floor, and its largest norm.

Options change what the observer is fed, to tell the causes apart:

    python benchmarks/first_detection.py                          # the shipped config
    python benchmarks/first_detection.py --string-noise-m 0        # noise-free string encoders
    python benchmarks/first_detection.py --set estimators.gmo.velocity.source=backward
    python benchmarks/first_detection.py --set estimators.state_estimator.force_walk=10

Units: fit residuals N·m², forces N, times s (loop time). The last line printed is one JSON
object.
"""

from __future__ import annotations

import argparse
import json
import sqlite3
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "service" / "sim.yaml"
SCENARIO = REPO / "configs" / "scenarios" / "default.yaml"
ONSET_S, END_S = 1.0, 1.8
REST_FROM_S = 0.3  # loop time from which the rest statistics count (filters settled)
DISTAL_DISK = 4


def _scenario(path: Path, string_noise_m: float | None) -> Path:
    data = yaml.safe_load(SCENARIO.read_text())
    data["scenario"]["contacts"] = [{
        "segment": "distal", "disk": DISTAL_DISK, "force_n": [20.0, -15.0], "kind": "step",
        "start_s": ONSET_S, "end_s": END_S,
    }]
    if string_noise_m is not None:
        data["scenario"]["sensors"]["noise"]["string_encoder_m"] = string_noise_m
    path.write_text(yaml.safe_dump(data))
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--string-noise-m", type=float, default=None,
                    help="string-encoder noise of the simulated robot, m (scenario: 1e-4)")
    ap.add_argument("--duration", type=float, default=3.5, help="seconds of loop time")
    ap.add_argument("--rows", type=int, default=16, help="cycles printed from the step on")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args(argv)

    from crguard.supervisor.auth import generate_token
    from crguard.supervisor.config import load_service_config
    from crguard.supervisor.simulation import SimulatedRun

    with tempfile.TemporaryDirectory(prefix="crguard-first-") as tmp:
        events = Path(tmp) / "events.sqlite3"
        loaded = load_service_config(CONFIG, [
            f"eventlog.path={events}", "recording.enabled=false", "api.port=0",
            f"sim.scenario={_scenario(Path(tmp) / 'scenario.yaml', args.string_noise_m)}",
            "policy.overrun_streak=50", "policy.stale_limit_s=0.1", *args.overrides])
        run = SimulatedRun(loaded, token=generate_token())
        svc = run.service
        chain = svc.contact.chain
        if chain is None:
            raise SystemExit("this diagnosis needs the coupled chain (estimators.coupling)")
        solver = svc.contact.chain_solver
        localize = solver.localize
        rows: list[tuple[float, np.ndarray, np.ndarray, int, np.ndarray]] = []

        def recorded(r: Any, jac: Any, detect: Any = None) -> Any:
            loc = localize(r, jac, detect)
            rows.append((svc.t, np.array(r[0]), loc.residuals[0].copy(), int(loc.disk[0]),
                         loc.wrench[0, :2].copy()))
            return loc

        point = svc.contact._chain_fast  # the loop's point localizer, where it runs
        if point is not None:
            point_localize = point.localize

            def recorded_point(r: Any, jac: Any) -> None:
                point_localize(r, jac)
                rows.append((svc.t, np.array(r), point.residuals.copy(), point.disk,
                             point.force.copy()))

            point.localize = recorded_point  # type: ignore[method-assign]
        solver.localize = recorded  # type: ignore[method-assign,assignment]
        run.start()
        try:
            time.sleep(args.duration)
        finally:
            run.stop()
        first = _first_events(events)
    numbers = list(solver.disk_numbers)
    true_idx = numbers.index(chain.parent_disks + DISTAL_DISK)
    report = _report(rows, numbers, true_idx, chain.parent_disks, first, args.rows, svc.period)
    print(json.dumps(report))
    return 0


def _first_events(path: Path) -> dict[str, Any]:
    out: dict[str, Any] = {}
    with sqlite3.connect(path) as db:
        for kind, t, data in db.execute(
                "SELECT kind, t, data FROM events WHERE segment = 'distal' AND kind IN "
                "('contact_onset', 'stop') ORDER BY id"):
            d = json.loads(data)
            out.setdefault(kind, {"t": t, "sensor_time_s": d.get("sensor_time_s"),
                                  "disk": d.get("disk")})
    return out


def _report(rows: list[tuple[float, np.ndarray, np.ndarray, int, np.ndarray]],
            numbers: list[int], true_idx: int, parent_disks: int, first: dict[str, Any],
            n_print: int, period: float) -> dict[str, Any]:
    def name(i: int) -> str:
        d = numbers[i]
        return f"distal {d - parent_disks}" if d > parent_disks else f"proximal {d}"

    # the loop time at which the step began: the first event's loop time less its delay on
    # the robot's clock (the samples behind it were taken at sensor_time_s)
    ev = first.get("contact_onset") or first.get("stop")
    t_step = None if ev is None else ev["t"] - (ev["sensor_time_s"] - ONSET_S)
    rest = [float(np.linalg.norm(r)) for t, r, *_ in rows
            if t_step is not None and REST_FROM_S < t < t_step]
    start = None if t_step is None else next(
        (k for k, row in enumerate(rows) if row[0] >= t_step), None)
    settled_from = None
    printed: list[dict[str, Any]] = []
    if start is not None and t_step is not None:
        for k in range(start, len(rows)):
            t, r, res, disk, f = rows[k]
            if t > t_step + 0.3:
                break
            others = np.delete(res, true_idx)
            best_other = int(np.argmin(others))
            best_other += best_other >= true_idx
            if res[true_idx] < res[best_other]:
                settled_from = settled_from if settled_from is not None else k
            else:
                settled_from = None
            if len(printed) < n_print:
                printed.append({
                    "t": round(t, 4), "norm_r": round(float(np.linalg.norm(r)), 3),
                    "chosen": name(numbers.index(disk)),
                    "fit_true": round(float(res[true_idx]), 4),
                    "fit_best_other": round(float(res[best_other]), 4),
                    "best_other": name(best_other),
                    "force_n": round(float(np.hypot(*f)), 1)})
        for p in printed:
            print(p)
    out: dict[str, Any] = {
        "onset": first.get("contact_onset"), "stop": first.get("stop"),
        "true_disk_best_from_t": None, "true_disk_best_from_force_n": None,
        "step_loop_t": None if t_step is None else round(t_step, 4),
        "rest_cycles": None if t_step is None else round((t_step - REST_FROM_S) / period),
        "rest_cycles_over_floor": len(rest),
        "rest_max_norm_r": round(max(rest), 3) if rest else 0.0,
    }
    if settled_from is not None:
        t, _, _, _, f = rows[settled_from]
        out["true_disk_best_from_t"] = round(t, 4)
        out["true_disk_best_from_force_n"] = round(float(np.hypot(*f)), 1)
        out["cycles_after_contact_start"] = settled_from - (start or 0)
    return out


if __name__ == "__main__":
    raise SystemExit(main())
