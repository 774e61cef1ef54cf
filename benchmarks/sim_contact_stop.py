"""How often the README's main job shows what it is for: `crguard sim` on the default scenario
(25 N at the distal 4th disk from t = 1 s), run again and again, and where each run's first
STOP came from.

Each run is the real command in its own process and temporary directory (its own event log,
no recording, any free REST port). A run *passes* when its first STOP is the distal segment's,
from force (no fault names on it), at the 4th disk, after the contact's onset, and the run
logged no fault event at all. The event log is the record: the command's own SQLite file,
read after it exited. Events carry loop time and the scenario runs on the robot's physics
clock, which started a little earlier; the "sensors ready" event holds both (the newest
sample's robot time at that loop time), so times are moved onto the robot's clock (to within
a sensor period and the wire's latency) before they are compared with the onset.

    python benchmarks/sim_contact_stop.py [--runs 10] [--duration 3] [--set KEY=VALUE …]

The last line printed is one JSON object; keys: runs, contact_stops (runs that passed),
first_stop_causes (count per cause: contact, fault names, none), fault_events, stop_delay_ms
(first STOP after the onset on the robot's clock, per passing run), cycle_p50_us /
cycle_p99_us / missed_deadlines (per run, the command's own summary), wall_s.
"""

from __future__ import annotations

import argparse
import json
import sqlite3
import subprocess
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
CRGUARD = Path(sys.executable).with_name("crguard")
ONSET_S = 1.0  # configs/scenarios/default.yaml: the contact's start, physics time
SEGMENT, DISK = "distal", 4


def _events(db: Path) -> list[dict[str, Any]]:
    with sqlite3.connect(db) as con:
        rows = con.execute("SELECT kind, t, segment, faults, data FROM events ORDER BY id")
        return [{"kind": k, "t": t, "segment": s, "faults": f, "data": json.loads(d)}
                for k, t, s, f, d in rows]


def _first_stop_cause(events: list[dict[str, Any]]) -> tuple[str, dict[str, Any] | None]:
    """The first STOP event's cause ("contact" or its fault names) and the event."""
    for e in events:
        if e["kind"] == "stop":
            faults = e["data"].get("faults")
            return ("+".join(faults) if faults else "contact"), e
    return "none", None


def _robot_clock_offset_s(events: list[dict[str, Any]]) -> float:
    """Robot (physics) time minus loop time, from the "sensors ready" event."""
    for e in events:
        if e["kind"] == "service" and "sensor_time_s" in e["data"]:
            return float(e["data"]["sensor_time_s"]) - float(e["t"])
    raise SystemExit("the run logged no 'sensors ready' event with the robot's time")


def one_run(duration_s: float, overrides: list[str]) -> dict[str, Any]:
    """One `crguard sim` run; its summary, first STOP cause and delay."""
    with tempfile.TemporaryDirectory(prefix="crguard-simstop-") as tmp:
        db = Path(tmp) / "events.sqlite3"
        cmd = [str(CRGUARD), "sim", "--duration", str(duration_s), "--no-recording",
               "--port", "0", "--set", f"eventlog.path={db}"]
        for o in overrides:
            cmd += ["--set", o]
        proc = subprocess.run(cmd, cwd=tmp, capture_output=True, text=True, timeout=900)
        if proc.returncode != 0:
            raise SystemExit(f"crguard sim failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
        last = [ln for ln in proc.stdout.splitlines() if ln.startswith("crguard sim: {")][-1]
        summary = json.loads(last.split("crguard sim: ", 1)[1])  # the command's own summary
        events = _events(db)
    cause, stop = _first_stop_cause(events)
    offset = _robot_clock_offset_s(events)
    delay_s = stop["t"] + offset - ONSET_S if stop else None  # on the robot's clock
    faults = sum(1 for e in events if e["kind"] == "fault" or e["faults"])
    passed = (cause == "contact" and stop is not None and delay_s is not None and delay_s >= 0.0
              and stop["segment"] == SEGMENT and stop["data"].get("disk") == DISK
              and faults == 0)
    return {
        "passed": passed,
        "cause": cause,
        "segment": stop["segment"] if stop else None,
        "disk": stop["data"].get("disk") if stop else None,
        "stop_delay_ms": round(delay_s * 1e3, 1) if delay_s is not None else None,
        "robot_clock_offset_ms": round(offset * 1e3, 1),
        "fault_events": faults,
        "cycle_p50_us": round(summary["cycle_p50_us"], 1),
        "cycle_p99_us": round(summary["cycle_p99_us"], 1),
        "missed_deadlines": summary["missed_deadlines"],
        "cycles": summary["cycles"],
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=10)
    ap.add_argument("--duration", type=float, default=3.0, help="seconds per run (the "
                    "scenario's contact is from 1 s to 2.5 s)")
    ap.add_argument("--set", dest="overrides", action="append", default=[],
                    help="config override for every run, as `crguard sim --set`")
    args = ap.parse_args(argv)
    if not CRGUARD.exists():
        raise SystemExit(f"no crguard command beside {sys.executable}; install the package")
    t0 = time.monotonic()
    runs = []
    for i in range(args.runs):
        r = one_run(args.duration, args.overrides)
        runs.append(r)
        print(f"run {i + 1}/{args.runs}: {json.dumps(r)}", flush=True)
    result = {
        "runs": len(runs),
        "contact_stops": sum(r["passed"] for r in runs),
        "first_stop_causes": dict(Counter(r["cause"] for r in runs)),
        "fault_events": sum(r["fault_events"] for r in runs),
        "stop_delay_ms": [r["stop_delay_ms"] for r in runs if r["passed"]],
        "cycle_p50_us": [r["cycle_p50_us"] for r in runs],
        "cycle_p99_us": [r["cycle_p99_us"] for r in runs],
        "missed_deadlines": [r["missed_deadlines"] for r in runs],
        "overrides": args.overrides,
        "wall_s": round(time.monotonic() - t0, 1),
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
