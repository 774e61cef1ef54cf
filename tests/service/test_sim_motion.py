"""`crguard sim` on a moving robot, end to end: the calibration chirp with nothing touching the
robot must not stop it; a contact during motion must stop it, at the touched segment.

The command runs as a subprocess (its own simulated-robot child process, loopback UDP and
CAN), to its `--duration`; the run's events are then read from its own event log on disk. A
run whose loop did not hold its rate (more than a fifth of its cycles late, which a loaded CI
machine can cause) and whose checks failed is run again, up to ATTEMPTS times, then the test
fails; a run whose checks held passes, its load printed.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx

from crguard.configs import shipped
from crguard.supervisor.eventlog import EventLog

ATTEMPTS = 3


def _run(tmp: Path, scenario: str, duration_s: float) -> tuple[list[Any], str]:
    log = tmp / "events.sqlite3"
    argv = [sys.executable, "-m", "crguard.supervisor", "sim", "--port", "0",
            "--no-recording", "--scenario", str(shipped("scenarios", scenario)),
            "--duration", str(duration_s), "--set", f"eventlog.path={log}",
            # overruns and staleness have tests of their own; here CI load must not end a run
            "--set", "policy.overrun_streak=50", "--set", "policy.stale_limit_s=0.1"]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=600, cwd=tmp)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    with EventLog(log) as events:
        return events.since(0, 10_000), proc.stdout + proc.stderr


def _overloaded(output: str) -> str | None:
    """From the run's closing summary (a JSON line): whether its loop fell behind."""
    for line in reversed(output.splitlines()):
        if '{"cycles"' in line:  # "crguard sim: {...}"
            summary = json.loads(line[line.index("{"):])
            overruns, cycles = int(summary["overruns"]), int(summary["cycles"])
            return (f"{overruns} of {cycles} cycles overran"
                    if overruns > 0.2 * max(cycles, 1) else None)
    return "no loop summary printed"


def _attempts(tmp_path: Path, run: Callable[[Path], tuple[Any, str]],
              check: Callable[[Any], None]) -> None:
    """``check`` the outcome of ``run`` on every attempt; a failed check on an overloaded loop
    is run again (up to ATTEMPTS), one on a loop that kept its rate fails at once."""
    for attempt in range(ATTEMPTS):
        tmp = tmp_path / f"attempt{attempt}"
        tmp.mkdir()
        outcome, output = run(tmp)
        reason = _overloaded(output)
        if reason is not None:
            print(f"attempt {attempt + 1}: {reason}")
        try:
            check(outcome)
            return
        except AssertionError:
            if reason is None or attempt + 1 == ATTEMPTS:
                raise


def test_the_chirp_without_contact_stops_nothing(tmp_path: Path) -> None:
    """No STOP and no fault while the distal capstans sweep 360° and nothing touches the
    robot. (A CONTACT report can occur: the simulated robot integrates the linearized plant,
    which departs from the service's nonlinear model at this bending; docs/known-issues.md.)"""
    def check(events: list[Any]) -> None:
        assert any(e.message == "sensors ready" for e in events), [e.message for e in events]
        stops = [e for e in events if e.kind.value in ("stop", "compliance", "fault")]
        assert not stops, [(e.kind.value, e.segment, e.message, json.dumps(e.data)[:200])
                           for e in stops]
        for e in events:
            if e.kind.value == "contact_onset":
                print(f"contact report during the chirp: {e.segment} {e.message}")

    _attempts(tmp_path, lambda tmp: _run(tmp, "chirp.yaml", 7.0), check)


def _contact_run(tmp: Path) -> tuple[list[Any], str, list[dict[str, Any]]]:
    """The motion-contact scenario with the REST API polled: the distal segment's contact
    report while the contact is on (robot clock 2.5–3.4 s; the STOP halted the motion)."""
    log = tmp / "events.sqlite3"
    argv = [sys.executable, "-m", "crguard.supervisor", "sim", "--port", "0",
            "--no-recording", "--scenario", str(shipped("scenarios", "motion_contact.yaml")),
            "--duration", "6", "--set", f"eventlog.path={log}",
            "--set", "policy.overrun_streak=50", "--set", "policy.stale_limit_s=0.1"]
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd=tmp)
    assert proc.stdout is not None
    lines: list[str] = []
    url = None
    deadline = time.monotonic() + 240.0
    while time.monotonic() < deadline and url is None:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        m = re.search(r"crguard sim: API (http://\S+)", line)
        url = m.group(1) if m else None
    reports: list[dict[str, Any]] = []
    try:
        assert url is not None, "".join(lines)
        with httpx.Client(base_url=url, timeout=5.0) as c:
            end = time.monotonic() + 60.0
            while time.monotonic() < end and proc.poll() is None:
                try:
                    body = c.get("/v1/contact").json()
                except httpx.HTTPError:
                    break
                t = body.get("sensor_time")
                if t is not None and t >= 3.4:
                    break
                if t is not None and t >= 2.5:
                    reports += [dict(seg, sensor_time=t) for seg in body["segments"]
                                if seg["segment"] == "distal"]
                time.sleep(0.05)
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(30)
    with EventLog(log) as events:
        return events.since(0, 10_000), "".join(lines) + out, reports


def test_a_contact_during_motion_stops_the_robot_at_the_touched_disk(tmp_path: Path) -> None:
    """STOP on the distal segment, caused by the contact (no fault), within 0.2 s of its
    onset and none before it; while the contact is on, the contact report names the touched
    disk. (The disk in the STOP event is the localization at that instant, while the residual
    of the still-moving robot is rising; it is printed.)"""
    def run(tmp: Path) -> tuple[Any, str]:
        events, output, reports = _contact_run(tmp)
        return (events, reports), output

    _attempts(tmp_path, run, _check_contact)


def _check_contact(outcome: tuple[list[Any], list[dict[str, Any]]]) -> None:
    events, reports = outcome
    stops = [e for e in events if e.kind.value == "stop"]
    assert stops, [(e.kind.value, e.segment, e.message) for e in events]
    first = stops[0]
    assert first.segment == "distal" and first.faults == 0, (first.message, first.data)
    print(f"STOP at distal disk {first.data['disk']} (touched: 4)")
    onset_s = 2.0
    assert onset_s <= first.data["sensor_time_s"] < onset_s + 0.2, first.data
    for e in events:
        if e.kind.value == "contact_onset" and e.data["sensor_time_s"] < onset_s:
            print(f"contact report before the onset: {e.segment} at "
                  f"{e.data['sensor_time_s']:.3f} s, {e.message}")
    assert reports, "no contact report read while the contact was on"
    disks = [r["disk"] for r in reports]
    print(f"contact reports while touched: disks {sorted(set(disks))} over {len(disks)} reads")
    assert all(r["detected"] for r in reports), reports[:3]
    assert sum(d == 4 for d in disks) >= 0.9 * len(disks), disks
