"""Reliability and security figures of the service in one command (issue 22).

Sections, in this order (each can be skipped with --skip NAME, or picked with --only NAME):

- fuzz: hypothesis-generated and mutated inputs for every decoder (UDP string and command
  packets, CAN frames, the CAN and UDP receive drivers on real buses/sockets, service and robot
  files, `--set` overrides, scenario files, replay CSVs): `crguard.supervisor.reliability.fuzz`.
- rest: against a running `crguard sim`: every mutating operation of its OpenAPI schema
  without a valid token (must be 401/403), and schemathesis over every operation with the
  token (5xx counted).
- kill9: `crguard sim` killed with SIGKILL during the default scenario's contact; events a
  polling client saw that the log lacks after a restart; the .rrd read back.
- faults: the fault-injection suite, `pytest -m fault_injection` (faults on the wires of a
  running service, estimator and loop faults, the REST process, the recording writer and the
  service killed, the event log's disk full): each test's outcome, time and printed figures.
- soak: resident memory (MB) of a `crguard sim` process over --soak-s at the sim rate.
- load: the loop's cycle p99 (µs, its own statistics) in-process beside the simulated robot,
  idle, under REST load (--rest-rate GETs/s + --ws-clients WebSocket streams) and beside one
  CPU-bound process per core (bench_service.py's phase and REST load machinery); the last
  again with `loop.realtime_priority` where the process may have it; each phase with the
  service's health read (status, reasons, the loop thread's CPU and run-queue fractions).
  The simulated robot is touched throughout (25 N at the distal 4th disk for 1 s every 4 s,
  `contact_record.py`) and every latch acknowledged once it may be: per phase, the contacts
  that did and did not stop it and the delay from onset to STOP on the robot's clock.

    python benchmarks/reliability.py --quick             # a smoke run, a few minutes
    python benchmarks/reliability.py                     # 100,000 fuzz inputs, 600 s soak

The last line printed is one JSON object: fuzz_inputs, fuzz_uncaught, schemathesis_5xx,
unauthorized_mutations_accepted, kill9_events_lost, faults_injected, faults_failed,
soak_rss_growth_mb, cycle_p99_us, cycle_p99_us_under_load, cycle_p99_us_cpu_contention,
cycle_p99_us_cpu_contention_realtime, contact_stops_missed (null where not measured, with the
reason in notes), and the detail of each section under "detail".
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

from bench_service import _phase
from contact_record import Acker, Contact, contact_scenario, robot_time, stop_record

REPO = Path(__file__).resolve().parent.parent
SIM_CONFIG = REPO / "configs" / "service" / "sim.yaml"
SECTIONS = ("fuzz", "rest", "kill9", "faults", "soak", "load")
#: the loop's SCHED_FIFO priority in the real-time contention phase (crguard sim's: below the
#: kernel's interrupt threads at 50, which deliver the loop's UDP packets)
REALTIME_PRIORITY = 40
#: the load section's phases, in the order they run
LOAD_PHASES = ("idle", "under_load", "cpu_contention", "cpu_contention_realtime")

#: share of --fuzz-inputs per decoder target (the file loaders cost ~10-25 ms an input,
#: the wire decoders ~1 ms)
FUZZ_SHARE = {
    "udp_string_packet": 0.16, "udp_command_packet": 0.16, "can_frames": 0.16,
    "can_drivers": 0.12, "udp_driver": 0.12, "service_config": 0.06, "robot_config": 0.06,
    "service_overrides": 0.04, "scenario": 0.06, "replay_csv": 0.06,
}


def run_fuzz(total: int) -> dict[str, Any]:
    """Every decoder target with its share of `total` inputs; per-target tallies."""
    from crguard.supervisor.reliability.fuzz import decoder_targets, fuzz

    out: dict[str, Any] = {}
    with decoder_targets() as targets:
        for target in targets:
            n = max(10, round(total * FUZZ_SHARE.get(target.name, 0.05)))
            out[target.name] = fuzz(target, n).as_dict()
            print(f"fuzz {target.name}: {json.dumps(out[target.name])[:300]}", flush=True)
    return out


def run_rest(tmp: Path, examples: int) -> dict[str, Any]:
    """Unauthorized mutations and schemathesis against one running `crguard sim`."""
    from crguard.supervisor.reliability.rest import probe_unauthorized, schemathesis_server_errors
    from crguard.supervisor.reliability.sim_process import SimProcess

    sim = SimProcess(tmp, ["--duration", "3600"]).start()
    try:
        probe = probe_unauthorized(sim.url, sim.token)
        with_token = schemathesis_server_errors(sim.url, sim.token, examples)
        without = schemathesis_server_errors(sim.url, None, max(10, examples // 4))
        again = probe_unauthorized(sim.url, sim.token)  # after the fuzz changed state
    finally:
        sim.stop()
    return {"unauthorized": dataclasses.asdict(probe),
            "unauthorized_after_fuzz": dataclasses.asdict(again),
            "schemathesis_with_token": dataclasses.asdict(with_token),
            "schemathesis_without_token": dataclasses.asdict(without)}


def run_kill9(tmp: Path) -> dict[str, Any]:
    """kill -9 during the contact; see `crguard.supervisor.reliability.sim_process`."""
    from crguard.supervisor.reliability.sim_process import kill9_during_contact

    return dataclasses.asdict(kill9_during_contact(tmp))


def run_faults(tmp: Path) -> dict[str, Any]:
    """The tests marked ``fault_injection``, through pytest with a JUnit report: per test its
    outcome (passed, failed, skipped with the reason), seconds and what it printed."""
    report = tmp / "faults.xml"
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-m", "fault_injection", "-p", "no:cacheprovider",
         f"--junitxml={report}", "-o", "junit_logging=system-out", "-o", "junit_family=xunit2"],
        cwd=REPO, capture_output=True, text=True, timeout=3600)
    tests: dict[str, dict[str, Any]] = {}
    for case in ET.parse(report).getroot().iter("testcase"):
        name = f"{case.get('classname', '')}::{case.get('name', '')}"
        outcome, why = "passed", None
        for tag in ("failure", "error", "skipped"):
            node = case.find(tag)
            if node is not None:
                outcome = "failed" if tag != "skipped" else "skipped"
                why = (node.get("message") or "")[:300]
        out = case.find("system-out")
        printed = [line for line in (out.text or "").splitlines()
                   if line.strip() and not line.startswith("-")] if out is not None else []
        tests[name] = {"outcome": outcome, "seconds": round(float(case.get("time", 0.0)), 2),
                       "reason": why, "printed": printed[-6:]}
    return {"pytest_exit_code": proc.returncode, "tests": tests,
            "summary": (proc.stdout.strip().splitlines() or [""])[-1]}


def run_soak(tmp: Path, soak_s: float, sample_s: float = 1.0) -> dict[str, Any]:
    """RSS (MB) of a `crguard sim` process and its helpers over `soak_s`; growth is the
    median of the last 10 samples minus the median of the first 10 after a warm-up of
    max(10 s, 10 %). The depth of the loop's hand-off queues (`/v1/health`'s ``queues``)
    at every sample, their largest over the first and the last third, and the service's own
    high-water marks (``queue_peaks``) after the warm-up and at the end."""
    import httpx

    from crguard.supervisor.reliability.sim_process import (
        SimProcess,
        process_label,
        rss_mb,
        session_pids,
    )

    sim = SimProcess(tmp, ["--duration", str(soak_s + 120.0)]).start()
    service: list[float] = []
    helpers: list[float] = []
    each: dict[str, list[float]] = {}  # per helper, labelled by its command line
    queues: dict[str, list[int]] = {}
    peaks: dict[str, int] = {}  # the service's high-water marks, as last read
    peaks_after_warmup: dict[str, int] = {}
    client = httpx.Client(base_url=sim.url, timeout=2.0)
    try:
        warmup = max(10.0, 0.1 * soak_s)
        time.sleep(warmup)
        with contextlib.suppress(httpx.HTTPError, ValueError, KeyError):
            peaks_after_warmup = client.get("/v1/health").json()["queue_peaks"]
        t0 = time.monotonic()
        while time.monotonic() - t0 < soak_s and sim.proc.poll() is None:
            try:
                health = client.get("/v1/health").json()
                for name, depth in health["queues"].items():
                    queues.setdefault(name, []).append(int(depth))
                peaks = health["queue_peaks"]
            except (httpx.HTTPError, ValueError, KeyError):
                queues.setdefault("unread", []).append(1)
            mine = rss_mb(sim.pid)
            if mine is not None:
                service.append(mine)
                total = 0.0
                for p in session_pids(sim.pid):
                    r = rss_mb(p) if p != sim.pid else None
                    if r is not None:
                        total += r
                        each.setdefault(f"{process_label(p)} ({p})", []).append(r)
                helpers.append(total)
            time.sleep(sample_s)
        alive = sim.proc.poll() is None
    finally:
        client.close()
        sim.stop()
    k = min(10, max(1, len(service) // 4))

    def thirds(series: list[int]) -> dict[str, int]:
        third = max(1, len(series) // 3)
        return {"max": max(series), "max_first_third": max(series[:third]),
                "max_last_third": max(series[-third:]), "samples": len(series)}

    def growth(series: list[float]) -> float | None:
        if len(series) < 2:
            return None
        return round(statistics.median(series[-k:]) - statistics.median(series[:k]), 2)

    return {"soak_s": soak_s, "warmup_s": warmup, "samples": len(service),
            "alive_at_end": alive, "service_rss_mb_start": service[0] if service else None,
            "service_rss_mb_end": service[-1] if service else None,
            "service_rss_growth_mb": growth(service), "helpers_rss_growth_mb": growth(helpers),
            "helper_rss_growth_mb": {name: growth(series) for name, series in each.items()},
            "helper_rss_mb_end": {name: series[-1] for name, series in each.items()},
            "queue_depth": {name: thirds(series) for name, series in queues.items()},
            "queue_peak_after_warmup": peaks_after_warmup, "queue_peak_at_end": peaks}


def ws_load(url: str, clients: int, duration_s: float) -> int:
    """The WebSocket load process: `clients` streams of /v1/stream for duration_s; prints
    {"messages": n, "errors": m}."""
    import websockets

    counts = {"messages": 0, "errors": 0}

    async def one() -> None:
        end = time.monotonic() + duration_s
        try:
            async with websockets.connect(url.replace("http", "ws", 1) + "/v1/stream") as ws:
                while time.monotonic() < end:
                    try:
                        await asyncio.wait_for(ws.recv(), timeout=max(0.01,
                                                                      end - time.monotonic()))
                        counts["messages"] += 1
                    except TimeoutError:
                        break
        except (OSError, websockets.WebSocketException):
            counts["errors"] += 1

    async def all_clients() -> None:
        await asyncio.gather(*(one() for _ in range(clients)))

    asyncio.run(all_clients())
    print(json.dumps(counts), flush=True)
    return 0


def _last_json(out: str) -> dict[str, Any]:
    lines = [line for line in out.strip().splitlines() if line.startswith("{")]
    return json.loads(lines[-1]) if lines else {}


def _health(service: Any) -> dict[str, Any]:
    """The service's own health read (what `/v1/health` answers): status, reasons and the
    loop thread's CPU and run-queue fractions since the previous read."""
    h = service.handle.health()
    cpu = h.loop_thread
    return {"status": h.status, "reasons": list(h.reasons),
            "loop_thread": None if cpu is None else dataclasses.asdict(cpu)}


def _watched_phase(service: Any, load_s: float, contacts: list[Contact]) -> dict[str, Any]:
    """One `_phase` with a health read at its start and end (the end's covers the phase, or
    its last part when REST clients read health meanwhile), and the record of the scripted
    contacts that fell in it (`contact_record.stop_record`)."""
    service.handle.health()
    t_from = robot_time(service)
    out = _phase(service, load_s)
    out["health"] = _health(service)
    out["contacts"] = stop_record(service, contacts, t_from, robot_time(service))
    return out


def _contended(config: Any, load_s: float, contacts: list[Contact]) -> dict[str, Any]:
    """A service of its own beside the simulated robot and one CPU-bound process per core."""
    from crguard.supervisor.auth import generate_token
    from crguard.supervisor.simulation import SimulatedRun

    run = SimulatedRun(config, token=generate_token())
    run.start()
    acker = Acker(run.service).start()
    hogs: list[subprocess.Popen[bytes]] = []
    try:
        _await_cycles(run.service)
        hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
                for _ in range(os.cpu_count() or 1)]
        time.sleep(1.0)
        return {**_watched_phase(run.service, load_s, contacts), "cpu_hogs": len(hogs)}
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()
        acker.stop()
        run.stop()


def _await_cycles(service: Any) -> None:
    deadline = time.monotonic() + 30.0
    while service.counters.cycles < 10 and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(1.0)


def run_load(tmp: Path, load_s: float, rest_rate: float, ws_clients: int) -> dict[str, Any]:
    """Three phases of `load_s` on one in-process service beside the simulated robot: idle,
    REST + WebSocket load (client processes), one CPU-bound process per core; then the last
    again on a service whose loop runs under `loop.realtime_priority` (where permitted)."""
    from crguard.supervisor.auth import generate_token
    from crguard.supervisor.config import load_service_config
    from crguard.supervisor.simulation import SimulatedRun

    bench = str(REPO / "benchmarks" / "bench_service.py")
    scenario, contacts = contact_scenario(REPO, tmp, 4 * load_s + 120.0)
    overrides = [f"eventlog.path={tmp / 'events.sqlite3'}", "recording.enabled=true",
                 f"recording.path={tmp / 'load.rrd'}", "api.port=0",
                 "loop.max_cycle_share=null", f"sim.scenario={scenario}"]
    rate = load_service_config(SIM_CONFIG, overrides).service.loop.rate_hz
    overrides.append(f"loop.stats_window={int(load_s * rate * 1.2) + 100}")
    run = SimulatedRun(load_service_config(SIM_CONFIG, overrides), token=generate_token())
    run.start()
    acker = Acker(run.service).start()
    hogs: list[subprocess.Popen[bytes]] = []
    try:
        _await_cycles(run.service)
        idle = _watched_phase(run.service, load_s, contacts)
        url = str(run.service.url)
        clients = [
            subprocess.Popen([sys.executable, bench, "--rest-load", url, "--rest-rate",
                              str(rest_rate), "--duration", str(load_s + 2.0)],
                             stdout=subprocess.PIPE, text=True),
            subprocess.Popen([sys.executable, __file__, "--ws-load", url, "--ws-clients",
                              str(ws_clients), "--load-s", str(load_s + 2.0)],
                             stdout=subprocess.PIPE, text=True),
        ]
        time.sleep(1.0)
        loaded = _watched_phase(run.service, load_s, contacts)
        rest, ws = (_last_json(c.communicate(timeout=load_s + 60.0)[0]) for c in clients)
        hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"])
                for _ in range(os.cpu_count() or 1)]
        time.sleep(1.0)
        contended = _watched_phase(run.service, load_s, contacts)
    finally:
        for hog in hogs:
            hog.kill()
            hog.wait()
        acker.stop()
        run.stop()
    realtime: dict[str, Any]
    try:
        realtime = _contended(load_service_config(
            SIM_CONFIG, [*overrides, f"loop.realtime_priority={REALTIME_PRIORITY}"]), load_s,
            contacts)
    except Exception as exc:  # not permitted here: the figure is absent, with the reason
        realtime = {"skipped": f"{type(exc).__name__}: {exc}"}
    return {"rate_hz": rate, "period_us": round(1e6 / rate, 1), "phase_s": load_s,
            "idle": idle, "under_load": loaded, "cpu_contention": contended,
            "cpu_contention_realtime": realtime,
            "rest_rate_hz": rest_rate, "rest": rest, "ws_clients": ws_clients, "ws": ws,
            "cpu_hogs": len(hogs)}


def summarize(detail: dict[str, Any], notes: dict[str, str]) -> dict[str, Any]:
    """The issue's keys from the sections' detail (None where a section did not run)."""
    fuzz, rest = detail.get("fuzz"), detail.get("rest")
    kill9, soak, load = detail.get("kill9"), detail.get("soak"), detail.get("load")
    faults = detail.get("faults")
    out: dict[str, Any] = {
        "fuzz_inputs": sum(t["inputs"] for t in fuzz.values()) if fuzz else None,
        "fuzz_uncaught": sum(t["uncaught"] + t["miscounted"] for t in fuzz.values())
        if fuzz else None,
        "schemathesis_5xx": rest["schemathesis_with_token"]["server_errors"]
        + rest["schemathesis_without_token"]["server_errors"] if rest else None,
        "unauthorized_mutations_accepted": rest["unauthorized"]["accepted"]
        + rest["unauthorized_after_fuzz"]["accepted"] if rest else None,
        "kill9_events_lost": kill9["lost"] if kill9 else None,
        "faults_injected": len(faults["tests"]) if faults else None,
        "faults_failed": sum(t["outcome"] == "failed" for t in faults["tests"].values())
        if faults else None,
        "soak_rss_growth_mb": soak["service_rss_growth_mb"] if soak else None,
        "cycle_p99_us": load["idle"]["cycle_p99_us"] if load else None,
        "cycle_p99_us_under_load": load["under_load"]["cycle_p99_us"] if load else None,
        "cycle_p99_us_cpu_contention": load["cpu_contention"]["cycle_p99_us"] if load else None,
        "cycle_p99_us_cpu_contention_realtime":
            load["cpu_contention_realtime"].get("cycle_p99_us") if load else None,
        "contact_stops_missed": sum(
            load[k]["contacts"].get("missed", 0) for k in LOAD_PHASES if "contacts" in load[k])
        if load else None,
    }
    if load and "skipped" in load["cpu_contention_realtime"]:
        notes["cpu_contention_realtime"] = load["cpu_contention_realtime"]["skipped"]
    if kill9 and kill9.get("seen", 0) == 0:
        out["kill9_events_lost"] = None
        notes["kill9"] = "the client saw no event before the kill"
    return {**out, "notes": notes, "detail": detail}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--quick", action="store_true", help="smoke-run sizes")
    parser.add_argument("--fuzz-inputs", type=int, default=None, help="total, all decoders")
    parser.add_argument("--schema-examples", type=int, default=None,
                        help="schemathesis examples per operation")
    parser.add_argument("--soak-s", type=float, default=None)
    parser.add_argument("--load-s", type=float, default=None, help="seconds per load phase")
    parser.add_argument("--rest-rate", type=float, default=200.0, help="REST GETs/s")
    parser.add_argument("--ws-clients", type=int, default=10)
    parser.add_argument("--skip", action="append", default=[], choices=SECTIONS)
    parser.add_argument("--only", action="append", default=[], choices=SECTIONS,
                        help="run only this section (repeatable)")
    parser.add_argument("--ws-load", metavar="URL", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.ws_load:
        return ws_load(args.ws_load, args.ws_clients, args.load_s or 10.0)
    quick = args.quick
    fuzz_inputs = args.fuzz_inputs or (2000 if quick else 100_000)
    examples = args.schema_examples or (20 if quick else 300)
    soak_s = args.soak_s or (30.0 if quick else 600.0)
    load_s = args.load_s or (5.0 if quick else 60.0)

    detail: dict[str, Any] = {"sizes": {"fuzz_inputs": fuzz_inputs, "schema_examples":
                                        examples, "soak_s": soak_s, "load_s": load_s,
                                        "rest_rate": args.rest_rate,
                                        "ws_clients": args.ws_clients},
                              "cpu_count": os.cpu_count()}
    if args.only:
        args.skip = [name for name in SECTIONS if name not in args.only]
    notes: dict[str, str] = {name: "skipped (--skip)" for name in args.skip}
    with tempfile.TemporaryDirectory(prefix="crguard-reliability-") as tmp:
        root = Path(tmp)
        steps = {"fuzz": lambda: run_fuzz(fuzz_inputs),
                 "rest": lambda: run_rest(root / "rest", examples),
                 "kill9": lambda: run_kill9(root / "kill9"),
                 "faults": lambda: run_faults(root / "faults"),
                 "soak": lambda: run_soak(root / "soak", soak_s),
                 "load": lambda: run_load(root / "load", load_s, args.rest_rate,
                                          args.ws_clients)}
        for name in SECTIONS:
            if name in args.skip:
                continue
            (root / name).mkdir()
            t0 = time.monotonic()
            try:
                detail[name] = steps[name]()
            except Exception as exc:  # one section failing still reports the others
                notes[name] = f"failed: {type(exc).__name__}: {exc}"[:500]
            detail.setdefault("seconds", {})[name] = round(time.monotonic() - t0, 1)
            print(f"section {name}: {detail['seconds'][name]} s", flush=True)
    print(json.dumps(summarize(detail, notes)))
    return 0


if __name__ == "__main__":
    # as bench_service.py and the `crguard` command: glibc's malloc tunable first
    from crguard.configs.process_env import reexec_with_malloc_tunables

    reexec_with_malloc_tunables()
    raise SystemExit(main())
