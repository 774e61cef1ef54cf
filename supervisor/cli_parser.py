"""The `crguard` command's argument parser: every sub-command, its options and help text."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TypeAlias

from crguard.supervisor.cli_common import (
    CONFIG_KINDS,
    DEFAULT_SIM_CONFIG,
    DELEGATES,
    delegate,
)
from crguard.supervisor.cli_config import cmd_config_check, cmd_config_schema, cmd_model
from crguard.supervisor.cli_service import cmd_run, cmd_sim

#: the sub-command table of a parser
_Commands: TypeAlias = "argparse._SubParsersAction[argparse.ArgumentParser]"

def _add_set(p: argparse.ArgumentParser) -> None:
    """The repeatable ``--set KEY=VALUE`` config override."""
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a config value (dotted key, YAML value); repeatable",
    )


def _add_service_options(p: argparse.ArgumentParser) -> None:
    """The options `crguard run` and `crguard sim` share: overrides, REST port, recording,
    duration, rate."""
    _add_set(p)
    p.add_argument("--port", type=int, default=None, help="REST port (0: any free port)")
    p.add_argument("--recording", type=Path, default=None, help="the .rrd file to write")
    p.add_argument("--no-recording", action="store_true", help="write no rerun recording")
    p.add_argument("--no-raw", action="store_true", help="leave the loop's raw inputs out of "
                   "the recording (smaller; it cannot be replayed)")
    p.add_argument("--spawn", action="store_true", help="also spawn a rerun viewer")
    p.add_argument("--connect", default=None, metavar="URL", help="also stream to a viewer")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: until SIGINT/SIGTERM)")
    p.add_argument("--rate", type=float, default=None, metavar="HZ",
                   help="loop rate (overrides loop.rate_hz)")


def build_parser() -> argparse.ArgumentParser:
    """The parser of every command but the delegated ones' own arguments; each sub-command
    sets ``func``, the function that runs it."""
    parser = argparse.ArgumentParser(
        prog="crguard",
        description="Contact-safety supervisor for continuum robots (modal momentum observer).",
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_service_commands(sub)
    _add_delegated_commands(sub)
    _add_model_and_config_commands(sub)
    return parser


def _add_service_commands(sub: _Commands) -> None:
    """`crguard run` and `crguard sim`."""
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
    p.add_argument("--no-realtime", action="store_true",
                   help="keep the loop thread under the normal scheduler (by default it runs "
                        "under SCHED_FIFO where this process may, unless "
                        "loop.realtime_priority is set)")
    _add_service_options(p)
    p.set_defaults(func=cmd_sim)


def _add_delegated_commands(sub: _Commands) -> None:
    """The commands whose arguments go to another room's tool (:data:`DELEGATES`)."""
    p = sub.add_parser("simrobot", add_help=False,
                       help="the simulated robot as its own process (see crguard simrobot -h)")
    p.add_argument("args", nargs=argparse.REMAINDER)
    p.set_defaults(func=delegate(*DELEGATES["simrobot"]))

    p = sub.add_parser("replay", add_help=False,
                       help="run estimators over a logged CSV (see crguard replay -h)")
    p.add_argument("args", nargs=argparse.REMAINDER)
    p.set_defaults(func=delegate(*DELEGATES["replay"]))

    p = sub.add_parser("study", add_help=False,
                       help="the paper's studies: uncertainty, noise, localization, "
                            "multisegment (crguard study --help lists them all)")
    p.add_argument("args", nargs=argparse.REMAINDER)
    p.set_defaults(func=delegate(*DELEGATES["study"]))

    for name, text in (("chirp", "the calibration chirp as a trajectory CSV, a scenario, or "
                                 "recorded on the simulated plant (see crguard chirp -h)"),
                       ("calibrate", "fit stiffness and friction to a recorded chirp; writes "
                                     "a config overlay (see crguard calibrate -h)"),
                       ("floors", "residual floors from contact-free service recordings; "
                                  "writes a config overlay (see crguard floors -h)")):
        p = sub.add_parser(name, add_help=False, help=text)
        p.add_argument("args", nargs=argparse.REMAINDER)
        p.set_defaults(func=delegate(*DELEGATES[name]))


def _add_model_and_config_commands(sub: _Commands) -> None:
    """`crguard model` and `crguard config check|schema`."""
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
