"""The `crguard` command line: run the service, simulate, inspect models and configs.

    crguard run --config FILE [--set k=v]... [--dev] [--build-only]
                                                            the service on the robot's buses
    crguard sim [--config FILE] [--scenario FILE] [--port N] [--recording PATH] [--duration S]
                                                            simulated robot + the full service
    crguard simrobot --scenario FILE ...                    the simulated robot on its own
    crguard replay ... / crguard study ...                  the estimators' offline tools
    crguard model --config FILE [--json]                    natural frequencies, static pose
    crguard config check FILE [--kind K] / crguard config schema [--kind K]
                                                            validate / JSON schema

Every command that takes `--config` takes repeated `--set dotted.key=value` overrides, validated
like the file (for a service config, `--set robot.<key>=v` overrides its robot file). Exit
codes: 0 success, 1 runtime failure, 2 bad usage or configuration, 130 interrupted (Ctrl-C).
Every refusal is one line on stderr, never a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import math
import os
import signal
import socket
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from types import FrameType
from typing import Any

from crguard.configs import shipped

DEFAULT_SIM_CONFIG = shipped("service", "sim.yaml")
#: loop rates `crguard sim` steps down to when the configured one cannot be held, Hz; none
#: below 200: the momentum observer needs the rate well above the segments' modes (up to
#: 89 Hz, configs/service/sim.yaml), so a machine that cannot hold 200 Hz is refused instead
SIM_RATES_HZ = (1000.0, 500.0, 250.0, 200.0)

log = logging.getLogger("crguard")

# Commands that hand their arguments to another room's tool: module, function(argv) -> int.
DELEGATES = {
    "simrobot": ("crguard.drivers.sim.cli", "main"),
    "replay": ("crguard.estimators.offline.replay", "main"),
    # the estimators' studies, with the supervisor's detection suite registered beside them
    "study": ("crguard.supervisor.detection.cli", "study_main"),
    "chirp": ("crguard.supervisor.calibration.cli", "chirp_main"),
    "calibrate": ("crguard.supervisor.calibration.cli", "calibrate_main"),
}


CONFIG_KINDS = ("robot", "service", "scenario")


class CliError(Exception):
    """A usage or configuration problem: printed without a traceback, exit code 2."""


def _add_set(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config value (dotted key, YAML value); repeatable",
    )


def _add_service_options(p: argparse.ArgumentParser) -> None:
    _add_set(p)
    p.add_argument("--port", type=int, default=None, help="REST port (0: any free port)")
    p.add_argument("--recording", type=Path, default=None, help="the .rrd file to write")
    p.add_argument("--no-recording", action="store_true", help="write no rerun recording")
    p.add_argument("--spawn", action="store_true", help="also spawn a rerun viewer")
    p.add_argument("--connect", default=None, metavar="URL", help="also stream to a viewer")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: until SIGINT/SIGTERM)")
    p.add_argument("--rate", type=float, default=None, metavar="HZ",
                   help="loop rate (overrides loop.rate_hz)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="crguard",
        description="Contact-safety supervisor for continuum robots (modal momentum observer).",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("run", help="run the supervisor on the robot (hardware drivers)")
    p.add_argument("--config", type=Path, action="append", required=True,
                   help="service config YAML; again for an overlay on top (crguard calibrate)")
    p.add_argument("--dev", action="store_true",
                   help="development mode: start without an API token (mutating calls open)")
    p.add_argument("--token-file", type=Path, default=None,
                   help="file holding the API token (else CRGUARD_TOKEN / api.token_file)")
    p.add_argument("--build-only", action="store_true",
                   help="build everything (compiles the model into the package cache, opens "
                        "and closes the drivers), then exit without starting the loop")
    _add_service_options(p)
    p.set_defaults(func=cmd_run)

    p = sub.add_parser("sim", help="simulated robot in-process + the full service + REST")
    p.add_argument("--config", type=Path, action="append", default=None,
                   help=f"service config YAML (default {DEFAULT_SIM_CONFIG.name}); again, or "
                        "alone, for an overlay on top (crguard calibrate)")
    p.add_argument("--scenario", type=Path, default=None,
                   help="simulated-robot scenario YAML (default: the config's sim.scenario)")
    _add_service_options(p)
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser("simrobot", add_help=False,
                       help="the simulated robot as its own process (see crguard simrobot -h)")
    p.add_argument("args", nargs=argparse.REMAINDER)
    p.set_defaults(func=_delegate(*DELEGATES["simrobot"]))

    p = sub.add_parser("replay", add_help=False,
                       help="run estimators over a logged CSV (see crguard replay -h)")
    p.add_argument("args", nargs=argparse.REMAINDER)
    p.set_defaults(func=_delegate(*DELEGATES["replay"]))

    p = sub.add_parser("study", add_help=False,
                       help="the paper's studies: uncertainty, noise, localization, "
                            "multisegment (crguard study --help lists them all)")
    p.add_argument("args", nargs=argparse.REMAINDER)
    p.set_defaults(func=_delegate(*DELEGATES["study"]))

    for name, text in (("chirp", "the calibration chirp as a trajectory CSV, a scenario, or "
                                 "recorded on the simulated plant (see crguard chirp -h)"),
                       ("calibrate", "fit stiffness and friction to a recorded chirp; writes "
                                     "a config overlay (see crguard calibrate -h)")):
        p = sub.add_parser(name, add_help=False, help=text)
        p.add_argument("args", nargs=argparse.REMAINDER)
        p.set_defaults(func=_delegate(*DELEGATES[name]))

    p = sub.add_parser("model", help="model summary: natural frequencies, static pose, ...")
    p.add_argument("--config", type=Path, action="append", required=True,
                   help="robot or service config YAML; again for an overlay on top")
    p.add_argument("--json", action="store_true", help="print JSON")
    _add_set(p)
    p.set_defaults(func=cmd_model)

    p = sub.add_parser("config", help="validate a config or print its JSON schema")
    csub = p.add_subparsers(dest="config_command", required=True, metavar="ACTION")
    c = csub.add_parser("check", help="validate a robot, service or scenario file")
    c.add_argument("file", type=Path)
    c.add_argument("--kind", choices=("auto", *CONFIG_KINDS), default="auto",
                   help="what the file is (default: told by its top-level key)")
    _add_set(c)
    c.set_defaults(func=cmd_config_check)
    c = csub.add_parser("schema", help="print the JSON schema of a config file kind")
    c.add_argument("--kind", choices=CONFIG_KINDS, default="robot")
    c.set_defaults(func=cmd_config_schema)
    return parser


# -- helpers ----------------------------------------------------------------------------------


def _delegate(module: str, function: str) -> Callable[[argparse.Namespace], int]:
    def run(args: argparse.Namespace) -> int:
        try:
            mod = importlib.import_module(module)
        except ImportError as exc:
            raise CliError(
                f"{module} is not available ({exc}); is crguard fully installed?"
            ) from exc
        fn = getattr(mod, function, None)
        if fn is None:
            raise CliError(f"{module} has no {function}()")
        rest = list(args.args)
        if rest and rest[0] == "--":
            rest = rest[1:]
        return int(fn(rest) or 0)

    return run


def _service_overrides(args: argparse.Namespace) -> list[str]:
    """--set plus the dedicated flags, as dotted overrides (flags win, they come last)."""
    out = list(args.overrides)
    if args.port is not None:
        out.append(f"api.port={args.port}")
    if args.rate is not None:
        out.append(f"loop.rate_hz={args.rate}")
    if args.no_recording:
        out.append("recording.enabled=false")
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


def _configs(paths: Sequence[Path] | None, default: Path | None = None
             ) -> tuple[Path, list[str]]:
    from crguard.supervisor.config import compose_configs

    return compose_configs(paths or (), default)


def _load(paths: Sequence[Path] | Path, overrides: Sequence[str],
          default: Path | None = None) -> Any:
    """The service config of ``--config`` (base and overlays), then ``--set`` on top."""
    from crguard.supervisor.config import load_service_config

    base, from_overlays = _configs([paths] if isinstance(paths, Path) else paths, default)
    return load_service_config(base, [*from_overlays, *overrides])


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


def _wait(service: Any, duration: float | None, extra_alive: Callable[[], bool] | None = None
          ) -> None:
    deadline = None if duration is None else time.monotonic() + duration
    while service.running:
        if deadline is not None and time.monotonic() >= deadline:
            break
        if extra_alive is not None and not extra_alive():
            log.error("the simulated robot stopped; ending the run")
            break
        service.wait(0.1)


def _building_note(loaded: Any, prog: str) -> str:
    from crguard.segments import aot

    est = loaded.service.estimators
    compiled = est.gmo.compile or (est.state_estimator is not None and est.state_estimator.compile)
    note = f"{prog}: building the service ({loaded.robot.name}, {loaded.service.loop.rate_hz:g} Hz"
    if compiled:
        note += ("; compiling the model: minutes the first time, then loaded from "
                 f"{aot.cache_dir() / 'aoti'}")
    return note + ")"


def _print(line: str) -> None:
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def _summary(service: Any) -> dict[str, Any]:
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
    from crguard.supervisor.auth import AuthConfigError, load_token
    from crguard.supervisor.composition import build_service

    overrides = _service_overrides(args)
    if args.dev:
        overrides.append("api.dev=true")
    if args.token_file is not None:
        overrides.append(f"api.token_file={args.token_file}")
    loaded = _load(args.config, overrides)
    try:
        token = load_token(loaded.service.api)
    except AuthConfigError as exc:
        raise CliError(f"refusing to start: {exc}") from None
    _check_port(loaded.service.api)
    _print(_building_note(loaded, "crguard run"))
    t0 = time.monotonic()
    service = build_service(loaded, token=token)
    _print(_cycle_note("crguard run", service))
    if args.build_only:
        service.stop()
        _print(f"crguard run: built in {time.monotonic() - t0:.1f} s (--build-only: not started)")
        return 0
    with _Signals(service.request_stop):
        service.start()
        _print(f"crguard run: API {service.url}")
        if service.recording_path:
            _print(f"crguard run: recording {service.recording_path}")
        try:
            _wait(service, args.duration)
        finally:
            service.stop()
    _print("crguard run: " + json.dumps(_summary(service)))
    return 1 if service.error is not None else 0


def cmd_sim(args: argparse.Namespace) -> int:
    from crguard.drivers.sim.scenario import load_scenario
    from crguard.supervisor.auth import TOKEN_ENV, generate_token
    from crguard.supervisor.service import RateError
    from crguard.supervisor.simulation import DEFAULT_SCENARIO, SimulatedRun

    loaded = _load(args.config, _service_overrides(args), DEFAULT_SIM_CONFIG)
    token = os.environ.get(TOKEN_ENV, "").strip() or generate_token()
    load_scenario(args.scenario or loaded.service.sim.scenario or DEFAULT_SCENARIO)  # fail now
    _check_port(loaded.service.api)
    _print(_building_note(loaded, "crguard sim"))
    try:
        run = SimulatedRun(loaded, token=token, scenario=args.scenario)
    except RateError as exc:
        configured = loaded.service.loop.rate_hz
        rate = sim_fallback_rate(configured, exc.highest_rate_hz)
        if args.rate is not None or rate is None:
            raise
        _print(f"crguard sim: {configured:g} Hz cannot be held here (the numeric cycle takes "
               f"{exc.cycle_s * 1e3:.2f} ms at build); running at {rate:g} Hz, the highest "
               "standard rate that fits (--rate HZ to choose one)")
        loaded = _load(args.config, [*_service_overrides(args), f"loop.rate_hz={rate:g}"],
                       DEFAULT_SIM_CONFIG)
        run = SimulatedRun(loaded, token=token, scenario=args.scenario)
    _print(_cycle_note("crguard sim", run.service))
    duration = args.duration if args.duration is not None else loaded.service.sim.duration_s
    with _Signals(run.request_stop):
        run.start()
        _print(f"crguard sim: API {run.service.url}")
        _print(f"crguard sim: token {token}")
        _print(f"crguard sim:   export CRGUARD_TOKEN={token}")
        _print(f"crguard sim:   curl {run.service.url}/v1/contact")
        _print(f"crguard sim: scenario {run.scenario_path}")
        if run.service.recording_path:
            _print(f"crguard sim: recording {run.service.recording_path}")
        _print(f"crguard sim: event log {run.service.event_log.path}")
        _print("crguard sim: running" + (f" for {duration:g} s" if duration else " (^C stops)"))
        try:
            _wait(run.service, duration, run.robot_alive)
        finally:
            run.stop()
    _print("crguard sim: " + json.dumps(_summary(run.service)))
    return 1 if run.service.error is not None else 0


def cmd_model(args: argparse.Namespace) -> int:
    from crguard.segments.robot import Robot
    from crguard.segments.summary import format_summary, model_summary
    from crguard.supervisor.config import load_robot_of

    summary = model_summary(Robot(load_robot_of(args.config, args.overrides)))
    _print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
    return 0


def cmd_config_check(args: argparse.Namespace) -> int:
    from crguard.drivers.sim.scenario import load_scenario
    from crguard.supervisor.config import config_kind, load_robot_file

    kind = config_kind(args.file) if args.kind == "auto" else args.kind
    if kind == "scenario":
        if args.overrides:
            raise CliError("--set is not taken for a scenario file; edit the file")
        scenario = load_scenario(args.file)
        _print(f"{args.file}: valid scenario {scenario.name!r} "
               f"({len(scenario.contacts)} contacts, duration {scenario.duration_s:g} s)")
    elif kind == "overlay":
        from crguard.supervisor.config import overlay_overrides

        settings = overlay_overrides(args.file)
        _print(f"{args.file}: valid overlay ({len(settings)} settings; apply it with a second "
               "--config after the robot's service configuration)")
    elif kind == "service":
        loaded = _load(args.file, args.overrides)
        cfg = loaded.service
        _print(
            f"{args.file}: valid service configuration (robot {loaded.robot.name!r} from "
            f"{cfg.robot_file}; segments {', '.join(cfg.segments)}; loop {cfg.loop.rate_hz:g} Hz)"
        )
    else:
        robot = load_robot_file(args.file, args.overrides)
        _print(
            f"{args.file}: valid robot configuration {robot.name!r} "
            f"(segments {', '.join(robot.segments)})"
        )
    return 0


def _file_schema(model: Any, key: str, title: str) -> dict[str, Any]:
    """The JSON schema of a file that nests `model` under its one top-level `key`, as the
    shipped robot (`robot:`) and scenario (`scenario:`) files do."""
    inner = model.model_json_schema()
    defs = inner.pop("$defs", {})
    defs[model.__name__] = inner
    return {
        "title": title,
        "type": "object",
        "properties": {key: {"$ref": f"#/$defs/{model.__name__}"}},
        "required": [key],
        "additionalProperties": False,
        "$defs": defs,
    }


def cmd_config_schema(args: argparse.Namespace) -> int:
    if args.kind == "robot":
        from crguard.segments.config import RobotConfig

        schema = _file_schema(RobotConfig, "robot", "crguard robot file (configs/robots/)")
    elif args.kind == "scenario":
        from crguard.drivers.sim.scenario import Scenario

        schema = _file_schema(Scenario, "scenario", "crguard scenario file (configs/scenarios/)")
    else:
        from crguard.supervisor.config import ServiceConfig

        schema = ServiceConfig.model_json_schema()
    _print(json.dumps(schema, indent=2))
    return 0


def entry() -> int:
    """The ``crguard`` command: the process's malloc tunables first (they can only be set at
    start-up: :mod:`crguard.supervisor.process_env` re-executes the process once), then
    :func:`main`. Tests call :func:`main` in their own process."""
    from crguard.supervisor.process_env import reexec_with_malloc_tunables

    try:
        reexec_with_malloc_tunables()
        return main()
    except KeyboardInterrupt:
        return _interrupted(sys.argv[1:2])


#: the exit status of a command ended by SIGINT (Ctrl-C), as a shell reports a signal death
INTERRUPTED = 130


def _interrupted(command: Sequence[str]) -> int:
    name = " ".join(["crguard", *command[:1]])
    sys.stderr.write(f"{name}: interrupted\n")
    return INTERRUPTED


def _config_error() -> type[Exception]:
    from crguard.segments.config import ConfigError

    return ConfigError


def _scenario_error() -> type[Exception]:
    from crguard.drivers.sim.scenario import ScenarioError

    return ScenarioError


def _service_error() -> type[Exception]:
    from crguard.supervisor.service import ServiceError

    return ServiceError


def _recording_error() -> type[Exception]:
    from crguard.supervisor.recording import RecordingError

    return RecordingError


def _server_error() -> type[Exception]:
    from crguard.supervisor.api.server import ServerError

    return ServerError


def main(argv: Sequence[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in DELEGATES:
        # Everything after the command is the tool's own (its --help included).
        module, function = DELEGATES[argv[0]]
        try:
            return _delegate(module, function)(argparse.Namespace(args=argv[1:]))
        except KeyboardInterrupt:  # first, as in the commands below
            return _interrupted(argv)
        except (CliError, _config_error()) as exc:
            sys.stderr.write(f"crguard {argv[0]}: {exc}\n")
            return 2
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        return int(args.func(args))
    except KeyboardInterrupt:  # first: the clauses below import modules (a half-imported
        return _interrupted([args.command])  # torch after an interrupt would fail them)
    except (CliError, _config_error(), _scenario_error()) as exc:
        sys.stderr.write(f"crguard {args.command}: {exc}\n")
        return 2
    except (_service_error(), _recording_error(), _server_error()) as exc:  # say why
        sys.stderr.write(f"crguard {args.command}: cannot start: {exc}\n")
        return 2


if __name__ == "__main__":
    raise SystemExit(entry())
