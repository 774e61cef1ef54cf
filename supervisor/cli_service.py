"""The `crguard run` and `crguard sim` commands: build the service (on the robot's buses, or
beside a simulated robot in-process), serve it until stopped, and print its summary."""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import socket
import time
from collections.abc import Callable
from types import FrameType
from typing import TYPE_CHECKING, Any

from crguard.supervisor.cli_common import (
    DEFAULT_SIM_CONFIG,
    CliError,
    load_config,
    log,
    print_line,
)

if TYPE_CHECKING:
    from crguard.supervisor.config_sections import LoopSettings

#: loop rates `crguard sim` steps down to when the configured one cannot be held, Hz; none
#: below 200: the momentum observer needs the rate well above the segments' modes (up to
#: 89 Hz, configs/service/sim.yaml), so a machine that cannot hold 200 Hz is refused instead
SIM_RATES_HZ = (1000.0, 500.0, 250.0, 200.0)

#: SCHED_FIFO priority `crguard sim` gives its loop thread where the process may: above every
#: normal thread (the simulated robot's, the helpers', other programs'), below the kernel's
#: threaded interrupt handlers (50), which deliver the loop's own UDP packets
SIM_FIFO_PRIORITY = 40


def _service_overrides(args: argparse.Namespace) -> list[str]:
    """--set plus the dedicated flags, as dotted overrides (flags win, they come last)."""
    out = list(args.overrides)
    if args.port is not None:
        out.append(f"api.port={args.port}")
    if args.rate is not None:
        out.append(f"loop.rate_hz={args.rate}")
    if args.no_recording:
        out.append("recording.enabled=false")
    if args.no_raw:
        out.append("recording.raw=false")
    if args.recording is not None:
        out += ["recording.enabled=true", "recording.save=true", f"recording.path={args.recording}"]
    if args.spawn:
        out.append("recording.spawn=true")
    if args.connect:
        out.append(f"recording.connect={args.connect}")
    return out


def _check_port(api: Any) -> None:
    """Refuse a REST port that is taken now, before the build (which can take minutes)."""
    if api.port == 0:
        return
    family = socket.AF_INET6 if ":" in api.host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as probe:
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server binds
        try:
            probe.bind((api.host, api.port))
        except OSError as exc:
            raise CliError(
                f"cannot serve REST on {api.host}:{api.port}: {exc.strerror or exc}; stop what "
                "uses it or pick another port with --port (0: any free port)") from None


class _Signals:
    """SIGINT/SIGTERM → `on_stop()`; the previous handlers come back on exit."""

    def __init__(self, on_stop: Callable[[], None]) -> None:
        self._on_stop = on_stop
        self._old: dict[int, Any] = {}
        self.received: int | None = None

    def __enter__(self) -> _Signals:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        self.received = signum
        self._on_stop()

    def __exit__(self, *exc: object) -> None:
        for sig, old in self._old.items():
            signal.signal(sig, old)


class _BuildInterrupt:
    """SIGINT during the build: KeyboardInterrupt at once, as Python's own handler, and
    remembered, so an interrupt that the build's code swallowed (a finalizer or a library's
    broad ``except`` runs where it lands) still ends the command before the loop starts
    (:meth:`interrupted`); the previous handler comes back on exit."""

    def __init__(self) -> None:
        self.received = False
        self._old: Any = None

    def __enter__(self) -> _BuildInterrupt:
        self._old = signal.signal(signal.SIGINT, self._handle)
        return self

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        self.received = True
        raise KeyboardInterrupt

    def __exit__(self, *exc: object) -> None:
        signal.signal(signal.SIGINT, self._old)

    def interrupted(self, built: Any) -> None:
        """Stop ``built`` (the service or run, not started) and raise KeyboardInterrupt if a
        SIGINT came during the build."""
        if self.received:
            built.stop()
            raise KeyboardInterrupt


def _wait(service: Any, duration: float | None, extra_alive: Callable[[], bool] | None = None
          ) -> None:
    """Block until ``service`` stops, ``duration`` s (None: no limit) pass, or
    ``extra_alive()`` says False."""
    deadline = None if duration is None else time.monotonic() + duration
    while service.running:
        if deadline is not None and time.monotonic() >= deadline:
            break
        if extra_alive is not None and not extra_alive():
            log.error("the simulated robot stopped; ending the run")
            break
        service.wait(0.1)


def _building_note(loaded: Any, prog: str) -> str:
    """The line said before the build: the robot, the rate, and where a compiled model goes."""
    from crguard.segments import aot

    est = loaded.service.estimators
    compiled = est.gmo.compile or (est.state_estimator is not None and est.state_estimator.compile)
    note = f"{prog}: building the service ({loaded.robot.name}, {loaded.service.loop.rate_hz:g} Hz"
    if compiled:
        note += ("; compiling the model: minutes the first time, then loaded from "
                 f"{aot.cache_dir() / 'aoti'}")
    return note + ")"


def _summary(service: Any) -> dict[str, Any]:
    """The run's counters and cycle times (µs) as printed at its end."""
    snap = service.handle.snapshot()
    c = service.counters
    loop = snap.loop if snap is not None else None
    return {
        "cycles": c.cycles,
        "rate_hz": service.config.loop.rate_hz,
        "overruns": c.overruns,
        "missed_deadlines": c.missed_deadlines,
        "cycle_p50_us": loop.cycle_p50_us if loop else None,
        "cycle_p99_us": loop.cycle_p99_us if loop else None,
        "cycle_max_us": loop.cycle_max_us if loop else None,
        "build_cycle_us": (round(service.build_cycle_s * 1e6, 1)
                           if math.isfinite(service.build_cycle_s) else None),
        "last_event_id": service.final_event_id,
        "recording": str(service.recording_path) if service.recording_path else None,
    }


def sim_fallback_rate(configured_hz: float, highest_hz: float) -> float | None:
    """The rate `crguard sim` runs at when ``configured_hz`` cannot be held: the highest of
    :data:`SIM_RATES_HZ` below it that the measured cycle fits (``highest_hz``), else None."""
    fits = [r for r in SIM_RATES_HZ if r < configured_hz and r <= highest_hz]
    return fits[0] if fits else None


def _cycle_note(prog: str, service: Any) -> str:
    """The numeric cycle's cost measured at build against the loop period (the rate check)."""
    cost, period = service.build_cycle_s, service.period
    return (f"{prog}: numeric cycle {cost * 1e3:.2f} ms at build, {cost / period:.0%} of the "
            f"{period * 1e3:.3g} ms period at {service.config.loop.rate_hz:g} Hz")


# -- commands ---------------------------------------------------------------------------------


def cmd_run(args: argparse.Namespace) -> int:
    """`crguard run`: the service on the robot's buses until stopped; 1 when it failed."""
    from crguard.supervisor.auth import AuthConfigError, load_token
    from crguard.supervisor.composition import build_service

    overrides = _service_overrides(args)
    if args.dev:
        overrides.append("api.dev=true")
    if args.token_file is not None:
        overrides.append(f"api.token_file={args.token_file}")
    loaded = load_config(args.config, overrides)
    try:
        token = load_token(loaded.service.api)
    except AuthConfigError as exc:
        raise CliError(f"refusing to start: {exc}") from None
    _check_port(loaded.service.api)
    print_line(_building_note(loaded, "crguard run"))
    t0 = time.monotonic()
    with _BuildInterrupt() as build:
        service = build_service(loaded, token=token)
        build.interrupted(service)
    print_line(_cycle_note("crguard run", service))
    if args.build_only:
        service.stop()
        print_line(f"crguard run: built in {time.monotonic() - t0:.1f} s "
                   "(--build-only: not started)")
        return 0
    with _Signals(service.request_stop):
        service.start()
        print_line(f"crguard run: API {service.url}")
        if service.recording_path:
            print_line(f"crguard run: recording {service.recording_path}")
        try:
            _wait(service, args.duration)
        finally:
            service.stop()
    print_line("crguard run: " + json.dumps(_summary(service)))
    return 1 if service.error is not None else 0


def _sim_realtime(args: argparse.Namespace, loop: LoopSettings) -> tuple[str | None, str]:
    """The override that puts `crguard sim`'s loop thread under SCHED_FIFO
    (:data:`SIM_FIFO_PRIORITY`) where this process may and nothing chose otherwise (a
    configured ``loop.realtime_priority``, ``--no-realtime``), and the line that says which
    scheduler the loop gets and why."""
    from crguard.configs.overrides import override_key
    from crguard.configs.realtime import SchedulingError, check_thread_scheduling

    if loop.realtime_priority is not None:
        return None, (f"crguard sim: loop thread under SCHED_FIFO at priority "
                      f"{loop.realtime_priority} (loop.realtime_priority)")
    if args.no_realtime or any(override_key(o) == "loop.realtime_priority"
                               for o in args.overrides):
        return None, "crguard sim: loop thread under the normal scheduler (as asked)"
    try:
        check_thread_scheduling(SIM_FIFO_PRIORITY, loop.cpus)
    except SchedulingError as exc:
        return None, (f"crguard sim: loop thread under the normal scheduler (SCHED_FIFO not "
                      f"permitted here: {exc})")
    return f"loop.realtime_priority={SIM_FIFO_PRIORITY}", (
        f"crguard sim: loop thread under SCHED_FIFO at priority {SIM_FIFO_PRIORITY} (this "
        "process may; --no-realtime keeps the normal scheduler)")


def cmd_sim(args: argparse.Namespace) -> int:
    """`crguard sim`: a simulated robot in-process and the full service beside it, at a lower
    standard rate when the configured one cannot be held; 1 when it failed."""
    from crguard.drivers.sim.scenario import load_scenario
    from crguard.supervisor.auth import TOKEN_ENV, generate_token
    from crguard.supervisor.service import RateError
    from crguard.supervisor.simulation import DEFAULT_SCENARIO, SimulatedRun

    overrides = _service_overrides(args)
    loaded = load_config(args.config, overrides, DEFAULT_SIM_CONFIG)
    realtime, note = _sim_realtime(args, loaded.service.loop)
    if realtime:
        overrides.append(realtime)
        loaded = load_config(args.config, overrides, DEFAULT_SIM_CONFIG)
    token = os.environ.get(TOKEN_ENV, "").strip() or generate_token()
    load_scenario(args.scenario or loaded.service.sim.scenario or DEFAULT_SCENARIO)  # fail now
    _check_port(loaded.service.api)
    print_line(_building_note(loaded, "crguard sim"))
    print_line(note)
    with _BuildInterrupt() as build:
        try:
            run = SimulatedRun(loaded, token=token, scenario=args.scenario)
        except RateError as exc:
            configured = loaded.service.loop.rate_hz
            rate = sim_fallback_rate(configured, exc.highest_rate_hz)
            if args.rate is not None or rate is None:
                raise
            print_line(f"crguard sim: {configured:g} Hz cannot be held here (the numeric "
                       f"cycle takes {exc.cycle_s * 1e3:.2f} ms at build); running at "
                       f"{rate:g} Hz, the highest standard rate that fits (--rate HZ to "
                       "choose one)")
            loaded = load_config(args.config, [*overrides, f"loop.rate_hz={rate:g}"],
                                 DEFAULT_SIM_CONFIG)
            run = SimulatedRun(loaded, token=token, scenario=args.scenario)
        build.interrupted(run)
    print_line(_cycle_note("crguard sim", run.service))
    duration = args.duration if args.duration is not None else loaded.service.sim.duration_s
    with _Signals(run.request_stop):
        run.start()
        print_line(f"crguard sim: API {run.service.url}")
        print_line(f"crguard sim: token {token}")
        print_line(f"crguard sim:   export CRGUARD_TOKEN={token}")
        print_line(f"crguard sim:   curl {run.service.url}/v1/contact")
        print_line(f"crguard sim: scenario {run.scenario_path}")
        if run.service.recording_path:
            print_line(f"crguard sim: recording {run.service.recording_path}")
        print_line(f"crguard sim: event log {run.service.event_log.path}")
        print_line("crguard sim: running" + (f" for {duration:g} s" if duration else " (^C stops)"))
        try:
            _wait(run.service, duration, run.robot_alive)
        finally:
            run.stop()
    print_line("crguard sim: " + json.dumps(_summary(run.service)))
    return 1 if run.service.error is not None else 0

