"""`crguard sim` end to end, through a real HTTP client against the running command.

The command runs as a subprocess (its own simulated-robot child process, loopback UDP and CAN
`udp_multicast`), REST on an ephemeral port, the token from CRGUARD_TOKEN. The scenario: the
shipped default (robot horizontal, holding; the distal 4th-disk contact [20, −15] N from
t = 1.0 s to 2.5 s, physics time), so the README's acknowledgement works once the contact is
gone. A run whose story failed on an overloaded loop is run again with the loop at 100 Hz, up
to ATTEMPTS runs, then the test fails; a loaded run whose story held passes, its load printed.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import yaml
from rerun.chunk import RrdReader

from crguard.supervisor import recording as rec_mod

REPO = Path(__file__).resolve().parents[2]
ONSET_S = 1.0
CONTACT_END_S = 2.5
DURATION_S = 12.0
TOKEN = "e2e-test-token-0123456789abcdef"
#: runs of a story that failed on an overloaded loop (more than a fifth of its cycles late)
#: before the test fails; never skipped
ATTEMPTS = 3
#: the loop rate of each attempt: the shipped 200 Hz first; an attempt after an overloaded one
#: runs the loop slower (100 Hz: 10 ms a cycle), which a loaded 2-core machine can hold
RATES_HZ = (200.0, 100.0, 100.0)


class SimProcess:
    def __init__(self, proc: subprocess.Popen[str], url: str, rrd: Path, lines: list[str]
                 ) -> None:
        self.proc = proc
        self.url = url
        self.rrd = rrd
        self.lines = lines
        self.auth = {"Authorization": f"Bearer {TOKEN}"}
        self.first_detection: dict[str, Any] | None = None
        self.overloaded: str | None = None
        self.story_error: AssertionError | None = None

    def events(self, c: httpx.Client, since: int = 0) -> list[dict[str, Any]]:
        r = c.get("/v1/events", params={"since": since, "limit": 1000})
        r.raise_for_status()
        events: list[dict[str, Any]] = r.json()["events"]
        return events

    def finish(self, timeout_s: float = 60.0) -> str:
        out, _ = self.proc.communicate(timeout=timeout_s)
        return out


def test_the_default_scenario_releases_its_contact() -> None:
    data = yaml.safe_load((REPO / "configs" / "scenarios" / "default.yaml").read_text())
    (contact,) = data["scenario"]["contacts"]
    assert (contact["segment"], contact["disk"], contact["start_s"], contact["end_s"]) == (
        "distal", 4, ONSET_S, CONTACT_END_S)
    assert np.hypot(*contact["force_n"]) == 25.0


def _launch(tmp: Path, rate_hz: float) -> SimProcess:
    rrd = tmp / "run.rrd"
    argv = [
        sys.executable, "-m", "crguard.supervisor", "sim",
        "--port", "0", "--recording", str(rrd), "--duration", str(DURATION_S),
        "--set", f"loop.rate_hz={rate_hz:g}",
        "--set", f"eventlog.path={tmp / 'events.sqlite3'}",
        # The overrun fault has its own test; here a loaded CI machine must not end the story.
        "--set", "policy.overrun_streak=50",
        # Staleness has its own test too; a simulated robot starved of CPU for a few tens of ms
        # by other CI jobs must not end this one.
        "--set", "policy.stale_limit_s=0.1",
        # The compiled model path (~0.25 ms instead of ~8 ms a cycle on the chain; cached
        # after the first compile) keeps the loop near its rate beside the simulated robot.
        "--set", "estimators.gmo.compile=true",
    ]
    env = {**os.environ, "CRGUARD_TOKEN": TOKEN}
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env=env, cwd=tmp)
    assert proc.stdout is not None
    lines: list[str] = []
    url = None
    deadline = time.monotonic() + 240.0  # a cold torch.compile cache takes a while
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        m = re.search(r"crguard sim: API (http://\S+)", line)
        if m:
            url = m.group(1)
        if "crguard sim: running" in line:
            break
    if url is None:
        proc.kill()
        pytest.fail("crguard sim did not come up:\n" + "".join(lines) + proc.stdout.read())
    return SimProcess(proc, url, rrd, lines)


def _end(s: SimProcess) -> None:
    if s.proc.poll() is None:
        s.proc.terminate()
        s.proc.wait(30)


@pytest.fixture(scope="module")
def sim(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SimProcess]:
    """The first run whose story held (up to ATTEMPTS runs). A run whose story failed on an
    overloaded loop is run again (slower); a story that failed on a loop that kept its rate
    fails at once. The story's own targets (detection within 100 ms at the touched disk,
    STOP, quick stop, acknowledgement) are asserted on every run, loaded or not."""
    runs: list[SimProcess] = []
    try:
        for attempt in range(ATTEMPTS):
            s = _launch(tmp_path_factory.mktemp(f"sim{attempt}"), RATES_HZ[attempt])
            runs.append(s)
            with httpx.Client(base_url=s.url, timeout=5.0) as c:
                s.story_error = None
                try:
                    _story(s, c)
                except AssertionError as exc:
                    s.story_error = exc
            if s.overloaded is not None:
                print(f"attempt {attempt + 1}: {s.overloaded}")
            if s.story_error is None or s.overloaded is None:
                break
            if attempt + 1 < ATTEMPTS:
                _end(s)  # the last run is kept: its recording is checked below
        yield runs[-1]
    finally:
        for s in runs:
            _end(s)


def _wait(predicate: Any, timeout_s: float, interval_s: float = 0.02) -> Any:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval_s)
    return predicate()


def test_contact_detected_stopped_acknowledged(sim: SimProcess) -> None:
    if sim.story_error is not None:
        if sim.overloaded is not None:
            raise AssertionError(f"{sim.overloaded}, and the story failed in all {ATTEMPTS} "
                                 f"runs: {sim.story_error}") from sim.story_error
        raise sim.story_error


def _story(sim: SimProcess, c: httpx.Client) -> None:
    # alive: "ok", or "degraded" by overruns on a loaded machine (judged at the end)
    assert _wait(lambda: c.get("/v1/health").json()["alive"], 30.0)
    printed = "".join(sim.lines)
    assert TOKEN in printed and sim.url in printed  # the command prints what a user needs

    def distal(kind: str) -> list[dict[str, Any]]:
        return [e for e in sim.events(c) if e["kind"] == kind and e["segment"] == "distal"]

    # The loop scores residuals only after `loop.settle_s` of sensor samples; a contact that
    # starts before then is detected when the window ends, not at its onset. `crguard sim`
    # starts the robot after the service is built, so the window must close (robot clock)
    # well before the scenario's onset.
    ready = [e for e in sim.events(c) if e["message"] == "sensors ready"]
    assert ready, sim.events(c)
    scoring_from = ready[0]["data"]["sensor_time_s"] + ready[0]["data"]["settle_s"]
    assert scoring_from < ONSET_S - 0.2, (
        f"the service scores residuals from robot time {scoring_from:.3f} s: start-up took "
        f"{ready[0]['data']['sensor_time_s']:.3f} s of the scenario's clock")
    # the loop's load is judged over the story (from here to the detection), not over the
    # start-up, whose first cycles load packages and warm caches before anything is scored
    before = c.get("/v1/health").json()["loop"]
    onset = _wait(lambda: distal("contact_onset") or distal("stop"), 15.0)
    assert onset, f"no contact detected; events: {sim.events(c)}"
    first = onset[0]
    health = c.get("/v1/health").json()
    loop = health["loop"]
    detect_s = first["data"]["sensor_time_s"] - ONSET_S
    print(f"detection {detect_s * 1e3:.0f} ms after onset (robot clock), disk "
          f"{first['data']['disk']}, loop {health['mode']} p50 {loop['cycle_p50_us']:.0f} µs "
          f"p99 {loop['cycle_p99_us']:.0f} µs overruns {loop['overruns']}/{loop['cycles']}")
    sim.first_detection = first
    # The loop's load over the story: noted, and a reason to run again only if the story
    # then fails (an overloaded run can stop the robot on its overrun streak first).
    overruns = loop["overruns"] - before["overruns"]
    cycles = loop["cycles"] - before["cycles"]
    if overruns > 0.2 * max(1, cycles):
        sim.overloaded = (f"loop overloaded ({overruns} of the story's {cycles} cycles "
                          f"overran; first detection {detect_s * 1e3:.0f} ms after onset)")
    assert detect_s > 0.0, "detected before the contact began"
    assert first["data"]["disk"] is not None

    stops = _wait(lambda: distal("stop"), 5.0)
    assert stops, "contact over the high threshold did not STOP"
    stop = stops[0]
    assert stop["state"] == "STOP" and stop["latch_id"]
    # the STOP is the contact's own, at the touched disk, not a fault's
    assert not stop["data"].get("faults") and stop["data"]["disk"] == 4, stop["data"]
    assert not [e for e in sim.events(c) if e["kind"] == "stop" and e["segment"] == "proximal"], (
        "phantom STOP on the proximal segment")

    # The simulated robot stopped: its motor frames report the quick stop on every axis.
    assert _wait(lambda: c.get("/v1/health").json()["driver_counters"][
        "motors.quick_stop_active"] == 4, 5.0)

    # Mutating calls need the token.
    assert c.post(f"/v1/events/{stop['id']}/ack").status_code == 401
    assert c.post(f"/v1/events/{stop['id']}/ack",
                  headers={"Authorization": "Bearer wrong-token-0123456789"}).status_code == 401
    assert c.put("/v1/mode", json={"motion": "hold"}).status_code == 401

    # Once the contact is gone (and stayed gone for release_cycles), the ack releases the latch.
    def ack() -> httpx.Response | None:
        r = c.post(f"/v1/events/{stop['id']}/ack", headers=sim.auth, json={"by": "e2e"})
        return r if r.status_code == 200 else None

    r = _wait(ack, 10.0, interval_s=0.25)
    assert r is not None, "ack never accepted after the contact ended"
    assert r.json()["released"] == ["distal"]
    released = [e for e in sim.events(c) if e["kind"] == "released" and e["segment"] == "distal"]
    assert released and released[0]["latch_id"] == stop["latch_id"]
    acks = [e for e in sim.events(c) if e["kind"] == "ack" and e["ack_of"] == stop["id"]]
    assert len(acks) == 1 and acks[0]["by"] == "e2e"
    contact = c.get("/v1/contact").json()
    # the robot's clock of the samples behind it, beside the loop time
    assert contact["sensor_time"] is not None and contact["sensor_time"] > ONSET_S, contact
    distal_now = next(s for s in contact["segments"] if s["segment"] == "distal")
    # Released: RUN, or (the simulated robot still pressing its held pose on the observer) a
    # new latch, never the acknowledged one.
    assert distal_now["state"] in ("RUN", "CONTACT") or distal_now["latch_id"] != stop[
        "latch_id"], distal_now

    assert detect_s <= 0.100, f"detected {detect_s * 1e3:.0f} ms after onset"


def test_first_detection_is_at_the_fourth_disk(sim: SimProcess) -> None:
    """The first detection (the 5 N onset, tens of ms into the step) names the touched disk.
    The sim config's backward-difference velocity and residual filter keep the step's
    direction from its first cycles (disk 4 at onset and STOP in 11 of 11 runs of
    benchmarks/first_detection.py); on the Kalman velocity the onset named disk 4 in 5 of 16
    runs and the STOP in 12 of 16."""
    first = sim.first_detection
    assert sim.story_error is None and first is not None, (
        f"the end-to-end story did not get to a detection: {sim.story_error}")
    print(f"first detection at disk {first['data']['disk']}")
    assert first["data"]["disk"] == 4, first["data"]


def _chunks(path: Path) -> dict[str, list[Any]]:
    store = RrdReader(path).store()
    out: dict[str, list[Any]] = {}
    for chunk in store.stream():
        out.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    return out


def _column(batches: list[Any], name: str) -> list[Any]:
    values: list[Any] = []
    for b in batches:
        if name in b.schema.names:
            values += b.column(name).to_pylist()
    return values


def test_recording_holds_the_robot_and_a_contact_arrow(sim: SimProcess) -> None:
    out = sim.finish(timeout_s=DURATION_S + 60.0)
    assert sim.proc.returncode == 0, out
    assert sim.rrd.exists() and sim.rrd.stat().st_size > 0
    chunks = _chunks(sim.rrd)
    for seg in ("proximal", "distal"):
        for tmpl in (rec_mod.BACKBONE, rec_mod.DISKS, rec_mod.CONTACT_FORCE):
            assert "/" + tmpl.format(segment=seg) in chunks, (tmpl, sorted(chunks))
        assert "/" + rec_mod.RESIDUAL.format(segment=seg, i=0) in chunks
        assert "/" + rec_mod.THRESHOLD.format(segment=seg, i=0) in chunks
    assert "/" + rec_mod.EVENTS in chunks and "/" + rec_mod.CYCLE_US in chunks
    arrows = [a for a in _column(chunks["/robot/distal/contact/force"], "Arrows3D:vectors") if a]
    assert arrows, "no contact arrow in the recording"
    strips = [s for s in _column(chunks["/robot/distal/backbone"], "LineStrips3D:strips") if s]
    assert strips and len(strips[0][0]) > 10
    # The distal backbone starts at the proximal tip (drawn as one robot), ~0.3 m out.
    start = np.array(strips[0][0][0])
    assert np.linalg.norm(start) > 0.2
    texts = [t for row in _column(chunks["/events"], "TextLog:text") if row for t in row]
    assert any("distal: stop" in t for t in texts), texts[:20]
