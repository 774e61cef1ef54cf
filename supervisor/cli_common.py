"""What the `crguard` command's parts share: its refusal error, the commands handed to other
rooms' tools, config loading and line output."""

from __future__ import annotations

import argparse
import importlib
import logging
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from crguard.configs import shipped

DEFAULT_SIM_CONFIG = shipped("service", "sim.yaml")

#: the command line's logger
log = logging.getLogger("crguard")

# Commands that hand their arguments to another room's tool: module, function(argv) -> int.
DELEGATES = {
    "simrobot": ("crguard.drivers.sim.cli", "main"),
    # a service recording (.rrd) through the service's stages, a CSV log by the estimators' replay
    "replay": ("crguard.supervisor.replay_recording", "replay_main"),
    # the estimators' studies, with the supervisor's detection suite registered beside them
    "study": ("crguard.supervisor.detection.cli", "study_main"),
    "chirp": ("crguard.supervisor.calibration.cli", "chirp_main"),
    "calibrate": ("crguard.supervisor.calibration.cli", "calibrate_main"),
    "floors": ("crguard.supervisor.floors", "main"),
}


CONFIG_KINDS = ("robot", "service", "scenario")


class CliError(Exception):
    """A usage or configuration problem: printed without a traceback, exit code 2."""


def delegate(module: str, function: str) -> Callable[[argparse.Namespace], int]:
    """The command that imports ``module`` and runs its ``function(argv)`` on the command's
    remaining arguments (a leading ``--`` dropped); its exit status is the function's."""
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


def _configs(paths: Sequence[Path] | None, default: Path | None = None
             ) -> tuple[Path, list[str]]:
    from crguard.supervisor.config import compose_configs

    return compose_configs(paths or (), default)


def load_config(paths: Sequence[Path] | Path, overrides: Sequence[str],
                default: Path | None = None) -> Any:
    """The service config of ``--config`` (base and overlays), then ``--set`` on top."""
    from crguard.supervisor.config import load_service_config

    base, from_overlays = _configs([paths] if isinstance(paths, Path) else paths, default)
    return load_service_config(base, [*from_overlays, *overrides])


def print_line(line: str) -> None:
    """Write ``line`` to stdout and flush it (the commands' progress reaches a pipe at once)."""
    sys.stdout.write(line + "\n")
    sys.stdout.flush()
