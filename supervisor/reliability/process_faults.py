"""Faults injected into a running ``crguard sim`` from outside, as they happen on a robot
computer: the REST server process killed, the recording writer killed, the event log's file
refused by the operating system (the disk full). Each returns what a client and the event log
saw, with the times it took; `tests/reliability/test_process_faults.py` judges them and
`benchmarks/reliability.py` reports them.

The service runs the scenario :func:`write_scenario` writes: the reference robot holding still
(nothing touches it unless ``contact_at_s``), so any STOP that is not the scripted contact's
is a false one. The disk is "full" through the service process's file-size limit (its soft
``RLIMIT_FSIZE``, set with ``prlimit`` on that process only, at the event log files' current
sizes): every write that would grow a file fails as on a full disk (EFBIG), while the helper
processes (REST, recording, the simulated robot) and the service's output pipe are untouched.
Linux only (/proc, prlimit).
"""

from __future__ import annotations

import os
import resource
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import yaml

from crguard.configs import shipped
from crguard.supervisor.eventlog import EventLog

from .sim_process import SimProcess, process_label, read_recording, session_pids

#: the helper processes by their module (``process_label``)
API_PROCESS = "crguard.supervisor.api.process"
RECORDING_WRITER = "crguard.supervisor.recording"


@dataclass
class FaultRun:
    """What one injected fault left: ``failures`` (empty: as expected) and the figures (s;
    loop time in s where named ``*_t``)."""

    name: str
    failures: list[str] = field(default_factory=list)
    figures: dict[str, Any] = field(default_factory=dict)

    @property
    def passed(self) -> bool:
        return not self.failures

    def expect(self, ok: bool, what: str) -> None:
        if not ok:
            self.failures.append(what)


def write_scenario(folder: Path, contact_at_s: float | None = None) -> Path:
    """The default scenario (configs/scenarios/default.yaml) running until stopped, with no
    contact, or with its distal 4th-disk contact ([20, −15] N) from ``contact_at_s`` for 1.5 s."""
    data = yaml.safe_load(shipped("scenarios", "default.yaml").read_text())
    sc = data["scenario"]
    sc["name"] = "fault-injection"
    sc["duration_s"] = 0.0
    if contact_at_s is None:
        sc["contacts"] = []
    else:
        sc["contacts"][0].update(start_s=contact_at_s, end_s=contact_at_s + 1.5)
    path = folder / "scenario.yaml"
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


def _helper(sim: SimProcess, label: str) -> int | None:
    for pid in session_pids(sim.pid):
        if pid != sim.pid and process_label(pid) == label:
            return pid
    return None


def _until(condition: Callable[[], Any], timeout_s: float, poll_s: float = 0.02) -> float | None:
    """Seconds until ``condition()`` is truthy (exceptions count as not yet), None on timeout."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout_s:
        try:
            if condition():
                return time.monotonic() - t0
        except (httpx.HTTPError, OSError, ValueError):
            pass
        time.sleep(poll_s)
    return None


def _health(client: httpx.Client) -> dict[str, Any]:
    body: dict[str, Any] = client.get("/v1/health").json()
    return body


def _stops(events: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [e for e in events if e["kind"] == "stop"]


def _all_events(client: httpx.Client) -> list[dict[str, Any]]:
    events: list[dict[str, Any]] = []
    since = 0
    while True:
        page = client.get("/v1/events", params={"since": since, "limit": 500}).json()["events"]
        if not page:
            return events
        events.extend(page)
        since = page[-1]["id"]


def _start(cwd: Path, contact_at_s: float | None = None, recording: bool = False
           ) -> SimProcess:
    extra = ["--scenario", str(write_scenario(cwd, contact_at_s)), "--duration", "120"]
    if not recording:
        extra.append("--no-recording")
    return SimProcess(cwd, extra).start()


def rest_process_killed(cwd: Path, *, restart_within_s: float = 15.0) -> FaultRun:
    """SIGKILL of the REST server process: the loop runs on without a STOP, the service
    notes the exit and a new server answers on the same URL within ``restart_within_s``."""
    run = FaultRun("rest_process_killed")
    sim = _start(cwd)
    try:
        with httpx.Client(base_url=sim.url, timeout=2.0) as client:
            before = _health(client)
            pid = _helper(sim, API_PROCESS)
            run.expect(pid is not None, "no REST server process found")
            if pid is None:
                return run
            os.kill(pid, signal.SIGKILL)
            back = _until(lambda: client.get("/v1/health").status_code == 200
                          and _helper(sim, API_PROCESS) not in (None, pid), restart_within_s)
            run.figures["restart_s"] = back
            run.expect(back is not None, f"REST did not answer again within {restart_within_s} s")
            if back is None:
                return run
            after = _health(client)
            events = _all_events(client)
        notes = [e["message"] for e in events if e["kind"] == "service"]
        run.expect(any("REST server process exited" in m for m in notes),
                   f"no event noting the exit (service notes: {notes})")
        run.expect(any("REST server process restarted" in m for m in notes),
                   f"no event noting the restart (service notes: {notes})")
        run.figures["loop_t_before"], run.figures["loop_t_after"] = before["t"], after["t"]
        run.expect(after["t"] > before["t"], "the loop time did not advance")
        run.expect(sim.proc.poll() is None, "the service exited")
        run.expect(not _stops(events), f"STOP events: {_stops(events)}")
    finally:
        sim.stop()
    return run


def recording_writer_killed(cwd: Path, *, reason_within_s: float = 5.0,
                            run_on_s: float = 1.0) -> FaultRun:
    """SIGKILL of the recording writer: the loop runs on without a STOP, ``/v1/health`` names
    the lost recording within ``reason_within_s``, and the ``.rrd`` reads back to about the
    time of the kill."""
    run = FaultRun("recording_writer_killed")
    sim = _start(cwd, recording=True)
    try:
        with httpx.Client(base_url=sim.url, timeout=2.0) as client:
            pid = _helper(sim, RECORDING_WRITER)
            run.expect(pid is not None, "no recording writer process found")
            if pid is None:
                return run
            time.sleep(1.0)  # a second of recording before the kill
            killed_t = _health(client)["t"]
            os.kill(pid, signal.SIGKILL)
            said = _until(lambda: any("recording writer" in r
                                      for r in _health(client)["reasons"]), reason_within_s)
            run.figures["killed_at_t"] = killed_t
            run.figures["health_reason_s"] = said
            run.expect(said is not None,
                       f"/v1/health did not name the recording within {reason_within_s} s")
            time.sleep(run_on_s)
            health = _health(client)
            run.figures["loop_t_after"] = health["t"]
            run.expect(health["t"] > killed_t + 0.5 * run_on_s, "the loop time did not advance")
            run.expect(health["status"] == "degraded", f"status {health['status']!r}")
            events = _all_events(client)
        run.expect(sim.proc.poll() is None, "the service exited")
        run.expect(not _stops(events), f"STOP events: {_stops(events)}")
    finally:
        sim.stop()
    if sim.recording is None or not sim.recording.exists():
        run.expect(False, "no recording file")
        return run
    try:
        chunks, last_t = read_recording(sim.recording)
    except Exception as exc:  # unreadable is the finding
        run.expect(False, f"the recording does not read back: {type(exc).__name__}: {exc}")
        return run
    run.figures["recording_chunks"], run.figures["recording_last_t"] = chunks, last_t
    run.expect(last_t is not None and last_t > 0.5 * killed_t,
               f"the recording reads back to {last_t} s of loop time (killed at {killed_t} s)")
    return run


def _log_files(path: Path) -> list[Path]:
    return [p for p in (path, Path(f"{path}-wal")) if p.exists()]


def event_log_unwritable(cwd: Path, *, contact_at_s: float = 3.0, full_for_s: float = 4.0,
                         commit_within_s: float = 5.0) -> FaultRun:
    """The event log's files may not grow (the disk full) from 1 s of loop time for
    ``full_for_s``, across the scripted contact at ``contact_at_s``: the contacted segment
    still latches STOP (the snapshot shows it), ``/v1/health`` says the log is not
    committing, and once the files may grow again every event, the STOP included, is
    committed within ``commit_within_s``, in order, none lost."""
    run = FaultRun("event_log_unwritable")
    sim = _start(cwd, contact_at_s=contact_at_s)
    assert sim.event_log is not None
    try:
        with httpx.Client(base_url=sim.url, timeout=2.0) as client:
            if _until(lambda: _health(client)["t"] >= 1.0, 30.0) is None:
                run.expect(False, "loop time 1 s not reached")
                return run
            limit = max(p.stat().st_size for p in _log_files(sim.event_log))
            committed_before = _health(client)["last_event_id"]
            # the soft limit only: the hard one stays, so the limit can be lifted again
            soft, hard = resource.prlimit(sim.pid, resource.RLIMIT_FSIZE)
            resource.prlimit(sim.pid, resource.RLIMIT_FSIZE, (limit, hard))
            full_at = time.monotonic()
            try:
                stopped = _until(lambda: any(s["state"] == "STOP" for s in client.get(
                    "/v1/segments").json()), contact_at_s + full_for_s)
                run.figures["stop_in_snapshot_s"] = stopped
                run.expect(stopped is not None, "no STOP in the snapshot while the log was full")
                failing = _until(lambda: "event log not committing" in " ".join(
                    _health(client)["reasons"]), 5.0)
                run.figures["health_reason_s"] = failing
                run.expect(failing is not None, "/v1/health did not say the log is failing")
                health = _health(client)
                run.figures["event_log_error"] = health["event_log_error"]
                run.figures["event_log_failures"] = health["event_log_failures"]
                time.sleep(max(0.0, full_for_s - (time.monotonic() - full_at)))
            finally:
                resource.prlimit(sim.pid, resource.RLIMIT_FSIZE, (soft, hard))
            stops: list[dict[str, Any]] = []

            def committed() -> bool:
                stops[:] = _stops(_all_events(client))
                return bool(stops)

            took = _until(committed, commit_within_s)
            run.figures["commit_after_s"] = took
            run.expect(took is not None, f"the STOP was not committed within {commit_within_s} "
                       "s of the log having room again")
            events = _all_events(client)
        run.expect(sim.proc.poll() is None, "the service exited")
    finally:
        sim.stop()
    ids = [e["id"] for e in events]
    run.expect(ids == sorted(ids) and len(set(ids)) == len(ids), f"event ids {ids}")
    times = [e["t"] for e in events]
    run.expect(times == sorted(times), "events out of loop-time order")
    with EventLog(sim.event_log) as log:
        logged = {e.id for e in log.since(0, limit=100_000)}
    run.expect(set(ids) <= logged, f"events seen but not in the log: {set(ids) - logged}")
    kinds = [e["kind"] for e in events if e["id"] > committed_before]
    run.figures["events_while_full"] = kinds
    run.expect("contact_onset" in kinds and "stop" in kinds,
               f"the contact's events are missing: {kinds}")
    if stops:
        run.figures["stop_t"] = stops[0]["t"]
        run.expect(stops[0]["segment"] == "distal", f"STOP on {stops[0]['segment']}")
    return run


#: every fault of this module, by name
PROCESS_FAULTS: dict[str, Callable[[Path], FaultRun]] = {
    "rest_process_killed": rest_process_killed,
    "recording_writer_killed": recording_writer_killed,
    "event_log_unwritable": event_log_unwritable,
}
