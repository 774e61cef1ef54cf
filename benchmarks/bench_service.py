"""Benchmark of the supervisor loop: cycle compute time and missed deadlines, alone and under
REST load from another process.

The service is the real one (configs/service/sim.yaml unless --config), fed by the simulated
robot in its own process over loopback UDP and CAN `udp_multicast`. Two phases of --duration
seconds each at the configured loop rate (--rate overrides): the loop alone, then with
--rest-rate requests per second (GET /v1/contact, /v1/health, /v1/segments/distal/state in
turn) from a separate client process. Cycle compute time is the loop's own measurement
(poll → recorder, µs); a missed deadline is a deadline skipped because a cycle ran past it.

    python benchmarks/bench_service.py                  # 30 s + 30 s at the config's rate
    python benchmarks/bench_service.py --duration 5 --rate 100
    python benchmarks/bench_service.py --rate 1000 --pin-robot 0   # robot on CPU 0, all else
                                                                   # on the other CPUs
    python benchmarks/bench_service.py --rate 1000 --loop-cpu 1    # the loop thread alone on
                                                                   # CPU 1, all else elsewhere

The last line printed is one JSON object; keys: cycle_p50_us, cycle_p99_us, cycle_max_us,
missed_deadlines, overruns, cycle_p99_us_under_rest_load, (…_under_rest_load for the others),
rest_requests, rest_errors, rate_hz, build_cycle_us, duration_s, stage_mean_us, cpu_count,
robot_cpu, loop_cpu, malloc_tunables, max_rss_mib (the service process's peak resident memory),
thread_cpu_percent (per process and kernel thread name: the CPU each thread of the service and
of the processes it started used, % of one CPU; Linux).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent
DEFAULT_CONFIG = REPO / "configs" / "service" / "sim.yaml"
REST_PATHS = ("/v1/contact", "/v1/health", "/v1/segments/distal/state")


def rest_load(url: str, rate_hz: float, duration_s: float) -> int:
    """The load process: paced GETs for duration_s; prints {"requests": n, "errors": m}."""
    import httpx

    period = 1.0 / rate_hz
    n = errors = 0
    t0 = time.monotonic()
    with httpx.Client(base_url=url, timeout=2.0) as client:
        while True:
            now = time.monotonic()
            if now - t0 >= duration_s:
                break
            try:
                r = client.get(REST_PATHS[n % len(REST_PATHS)])
                if r.status_code != 200:
                    errors += 1
            except httpx.HTTPError:
                errors += 1
            n += 1
            delay = t0 + n * period - time.monotonic()
            if delay > 0:
                time.sleep(delay)
    print(json.dumps({"requests": n, "errors": errors}), flush=True)
    return 0


def _process_tree(root: int) -> list[int]:
    """``root`` and its descendants (Linux /proc; the service's helpers and the robot)."""
    out, todo = [], [root]
    while todo:
        pid = todo.pop()
        out.append(pid)
        try:
            for tid in os.listdir(f"/proc/{pid}/task"):
                with open(f"/proc/{pid}/task/{tid}/children") as f:
                    todo.extend(int(c) for c in f.read().split())
        except OSError:
            continue
    return out


def _process_label(pid: int) -> str:
    """"service" for this process, else the child's label (`sim_process.process_label`), a
    module shortened to its last two parts (``crguard.drivers.sim.robot`` → ``sim.robot``)."""
    from crguard.supervisor.reliability.sim_process import process_label

    if pid == os.getpid():
        return "service"
    label = process_label(pid)
    return label if " " in label else ".".join(label.split(".")[-2:])


def _thread_ticks() -> dict[str, int]:
    """CPU time (clock ticks, user + system) per process and kernel thread name, summed over
    threads of one name: the service's threads and those of every process it started."""
    ticks: dict[str, int] = {}
    for pid in _process_tree(os.getpid()):
        label = _process_label(pid)
        try:
            tids = os.listdir(f"/proc/{pid}/task")
        except OSError:
            continue
        for tid in tids:
            try:
                with open(f"/proc/{pid}/task/{tid}/stat") as f:
                    stat = f.read()
            except OSError:
                continue
            name = stat[stat.index("(") + 1:stat.rindex(")")]
            fields = stat[stat.rindex(")") + 2:].split()
            key = f"{label}/{name}"
            ticks[key] = ticks.get(key, 0) + int(fields[11]) + int(fields[12])
    return ticks


def _cpu_percent(before: dict[str, int], after: dict[str, int], wall_s: float
                 ) -> dict[str, float]:
    """Per-thread CPU use between two :func:`_thread_ticks`, % of one CPU (≥ 0.5 % only)."""
    hz = os.sysconf("SC_CLK_TCK")
    use = {k: 100.0 * (v - before.get(k, 0)) / hz / wall_s for k, v in after.items()}
    return dict(sorted(((k, round(v, 1)) for k, v in use.items() if v >= 0.5),
                       key=lambda kv: -kv[1]))


def _phase(service: Any, duration_s: float) -> dict[str, Any]:
    """Reset the loop statistics, run duration_s, summarize (with every thread's CPU use)."""
    c = service.counters
    missed0, overruns0, cycles0 = c.missed_deadlines, c.overruns, c.cycles
    service.buffer.stats.reset()
    ticks0, t0 = _thread_ticks(), time.monotonic()
    time.sleep(duration_s)
    cpu = _cpu_percent(ticks0, _thread_ticks(), time.monotonic() - t0)
    s = service.buffer.stats.summary(max_age_s=0.0)
    return {
        "thread_cpu_percent": cpu,
        "cycle_p50_us": round(s.cycle_p50_us, 1),
        "cycle_p99_us": round(s.cycle_p99_us, 1),
        "cycle_max_us": round(s.cycle_max_us, 1),
        "missed_deadlines": c.missed_deadlines - missed0,
        "overruns": c.overruns - overruns0,
        "cycles": c.cycles - cycles0,
    }


def _pin(robot_pid: int | None, cpu: int) -> None:
    """Every thread of the robot's process onto ``cpu``, every thread of this one (the loop,
    REST, writer, recorder; children started later inherit it) onto the other CPUs."""
    if robot_pid is None:
        raise SystemExit("--pin-robot needs the simulated robot in its own process "
                         "(sim.robot_process: true)")
    others = set(range(os.cpu_count() or 1)) - {cpu}
    if not others:
        raise SystemExit("--pin-robot needs at least two CPUs")
    for pid, cpus in ((robot_pid, {cpu}), (os.getpid(), others)):
        for tid in os.listdir(f"/proc/{pid}/task"):
            os.sched_setaffinity(int(tid), cpus)


def _isolate_loop(service: Any, robot_pid: int | None, cpu: int) -> None:
    """The loop thread alone on ``cpu``; every other thread of this process and of the
    robot's (REST, writer, recorder, rerun's, the watchdog) on the other CPUs."""
    thread = service.loop.thread
    if thread is None or thread.native_id is None:
        raise SystemExit("--loop-cpu: the loop thread is not running")
    others = set(range(os.cpu_count() or 1)) - {cpu}
    if not others:
        raise SystemExit("--loop-cpu needs at least two CPUs")
    for pid in (os.getpid(), robot_pid):
        if pid is None:
            continue
        for tid in os.listdir(f"/proc/{pid}/task"):
            os.sched_setaffinity(int(tid), {cpu} if int(tid) == thread.native_id else others)


def _args(argv: list[str] | None) -> argparse.Namespace:
    """The command line."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    parser.add_argument("--rate", type=float, default=None, help="loop rate, Hz")
    parser.add_argument("--duration", type=float, default=30.0, help="seconds per phase")
    parser.add_argument("--rest-rate", type=float, default=200.0, help="REST requests/s")
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    parser.add_argument("--pin-robot", type=int, metavar="CPU", default=None,
                        help="run the simulated robot's process on this CPU and the service "
                        "(and the REST client) on the others (Linux)")
    parser.add_argument("--loop-cpu", type=int, metavar="CPU", default=None,
                        help="run the loop thread alone on this CPU, every other thread (the "
                        "service's helpers, the simulated robot, the REST client) on the "
                        "others (Linux)")
    parser.add_argument("--rest-load", metavar="URL", help=argparse.SUPPRESS)
    return parser.parse_args(argv)


def _overrides(tmp: Path, args: argparse.Namespace) -> list[str]:
    """The config overrides of the benchmarked service: event log and recording in ``tmp``,
    any free API port, no rate check, then the command line's."""
    overrides = [
        f"eventlog.path={tmp / 'events.sqlite3'}",
        "recording.enabled=true",
        f"recording.path={tmp / 'bench.rrd'}",
        "api.port=0",
        # the loop is measured at the rate asked for, also one the build's rate check
        # (loop.max_cycle_share) would refuse; its measured cycle is reported
        "loop.max_cycle_share=null",
        *args.overrides,
    ]
    if args.rate is not None:
        overrides.append(f"loop.rate_hz={args.rate}")
    return overrides


def _measure(run: Any, args: argparse.Namespace
             ) -> tuple[dict[str, Any], dict[str, Any], dict[str, int], dict[str, float]]:
    """The two phases on the started run: the loop alone, then under REST load from a client
    process; returns both summaries, the client's counts and the stages' mean times, µs."""
    deadline = time.monotonic() + 30.0
    while run.service.counters.cycles < 10 and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(1.0)  # settle: first contact of the scenario, caches
    alone = _phase(run.service, args.duration)
    load = subprocess.Popen(
        [sys.executable, __file__, "--rest-load", str(run.service.url),
         "--rest-rate", str(args.rest_rate), "--duration", str(args.duration + 2.0)],
        stdout=subprocess.PIPE, text=True,
    )
    time.sleep(1.0)  # the client process is up and requesting
    loaded_phase = _phase(run.service, args.duration)
    out, _ = load.communicate(timeout=args.duration + 60.0)
    rest = json.loads(out.strip().splitlines()[-1])
    return alone, loaded_phase, rest, run.service.stage_means_us()


def main(argv: list[str] | None = None) -> int:
    args = _args(argv)
    if args.rest_load:
        return rest_load(args.rest_load, args.rest_rate, args.duration)
    if args.pin_robot is not None and args.loop_cpu is not None:
        raise SystemExit("give --pin-robot or --loop-cpu, not both")

    from crguard.supervisor.auth import generate_token
    from crguard.supervisor.config import load_service_config
    from crguard.supervisor.simulation import SimulatedRun

    with tempfile.TemporaryDirectory(prefix="crguard-bench-") as tmp:
        overrides = _overrides(Path(tmp), args)
        loaded = load_service_config(args.config, overrides)
        rate = loaded.service.loop.rate_hz
        window = int(args.duration * rate * 1.2) + 100
        loaded = load_service_config(args.config, [*overrides, f"loop.stats_window={window}"])
        run = SimulatedRun(loaded, token=generate_token())
        run.start()
        if args.pin_robot is not None:
            _pin(run.robot_pid, args.pin_robot)
        if args.loop_cpu is not None:
            _isolate_loop(run.service, run.robot_pid, args.loop_cpu)
        try:
            alone, loaded_phase, rest, stages = _measure(run, args)
        finally:
            run.stop()
    result: dict[str, Any] = {
        **alone,
        **{f"{k}_under_rest_load": v for k, v in loaded_phase.items()},
        "rest_requests": rest["requests"],
        "rest_errors": rest["errors"],
        "rest_rate_hz": args.rest_rate,
        "rate_hz": rate,
        "period_us": round(1e6 / rate, 1),
        "build_cycle_us": round(run.service.build_cycle_s * 1e6, 1),  # the rate check's figure
        "duration_s": args.duration,
        "stage_mean_us": {k: round(v, 1) for k, v in stages.items()},
        "cpu_count": os.cpu_count(),
        "robot_cpu": args.pin_robot,
        "loop_cpu": args.loop_cpu,
    }
    result["malloc_tunables"] = os.environ.get("GLIBC_TUNABLES")
    # the service process's peak resident memory (what the malloc tunable may cost), MiB
    result["max_rss_mib"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    # as the `crguard` command does: glibc's malloc tunable, set by re-executing this script
    # once (crguard.configs.process_env; CRGUARD_MALLOC_TUNABLES=off runs without it)
    from crguard.configs.process_env import reexec_with_malloc_tunables

    reexec_with_malloc_tunables()
    raise SystemExit(main())
