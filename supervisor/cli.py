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
import logging
import sys
from collections.abc import Sequence

from crguard.supervisor.cli_common import (
    CONFIG_KINDS,
    DEFAULT_SIM_CONFIG,
    DELEGATES,
    CliError,
    delegate,
    log,
)
from crguard.supervisor.cli_config import cmd_config_check, cmd_config_schema, cmd_model
from crguard.supervisor.cli_parser import build_parser
from crguard.supervisor.cli_service import SIM_RATES_HZ, cmd_run, cmd_sim, sim_fallback_rate

__all__ = [
    "CONFIG_KINDS", "DEFAULT_SIM_CONFIG", "DELEGATES", "INTERRUPTED", "SIM_RATES_HZ", "CliError",
    "build_parser", "cmd_config_check", "cmd_config_schema", "cmd_model", "cmd_run", "cmd_sim",
    "entry", "log", "main", "sim_fallback_rate",
]


def entry() -> int:
    """The ``crguard`` command: the native thread pools' sizes and the process's malloc
    tunables first (both can only be set before the libraries load:
    :mod:`crguard.configs.process_env` re-executes the process once), then :func:`main`. Tests
    call :func:`main` in their own process."""
    from crguard.configs.process_env import default_native_threads, reexec_with_malloc_tunables

    try:
        default_native_threads()  # before torch loads; the helper processes inherit it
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
    """The ``crguard`` command on ``argv`` (None: the process's arguments); its exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in DELEGATES:
        # Everything after the command is the tool's own (its --help included).
        module, function = DELEGATES[argv[0]]
        try:
            return delegate(module, function)(argparse.Namespace(args=argv[1:]))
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
