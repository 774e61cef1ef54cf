"""The `crguard model` and `crguard config` commands: a robot model's summary, a config file
validated, a config file kind's JSON schema."""

from __future__ import annotations

import argparse
import json
from typing import Any

from crguard.supervisor.cli_common import CliError, load_config, print_line


def cmd_model(args: argparse.Namespace) -> int:
    """`crguard model`: the robot's natural frequencies, static pose, ... (text or JSON)."""
    from crguard.segments.robot import Robot
    from crguard.segments.summary import format_summary, model_summary
    from crguard.supervisor.config import load_robot_of

    summary = model_summary(Robot(load_robot_of(args.config, args.overrides)))
    print_line(json.dumps(summary, indent=2) if args.json else format_summary(summary))
    return 0


def cmd_config_check(args: argparse.Namespace) -> int:
    """`crguard config check`: validate a robot, service, overlay or scenario file."""
    from crguard.drivers.sim.scenario import load_scenario
    from crguard.supervisor.config import config_kind, load_robot_file

    kind = config_kind(args.file) if args.kind == "auto" else args.kind
    if kind == "scenario":
        if args.overrides:
            raise CliError("--set is not taken for a scenario file; edit the file")
        scenario = load_scenario(args.file)
        print_line(f"{args.file}: valid scenario {scenario.name!r} "
               f"({len(scenario.contacts)} contacts, duration {scenario.duration_s:g} s)")
    elif kind == "overlay":
        from crguard.supervisor.config import overlay_overrides

        settings = overlay_overrides(args.file)
        print_line(f"{args.file}: valid overlay ({len(settings)} settings; apply it with a second "
               "--config after the robot's service configuration)")
    elif kind == "service":
        loaded = load_config(args.file, args.overrides)
        cfg = loaded.service
        print_line(
            f"{args.file}: valid service configuration (robot {loaded.robot.name!r} from "
            f"{cfg.robot_file}; segments {', '.join(cfg.segments)}; loop {cfg.loop.rate_hz:g} Hz)"
        )
    else:
        robot = load_robot_file(args.file, args.overrides)
        print_line(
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
    """`crguard config schema`: print the JSON schema of a config file kind."""
    if args.kind == "robot":
        from crguard.segments.config import RobotConfig

        schema = _file_schema(RobotConfig, "robot", "crguard robot file (configs/robots/)")
    elif args.kind == "scenario":
        from crguard.drivers.sim.scenario import Scenario

        schema = _file_schema(Scenario, "scenario", "crguard scenario file (configs/scenarios/)")
    else:
        from crguard.supervisor.config import ServiceConfig

        schema = ServiceConfig.model_json_schema()
    print_line(json.dumps(schema, indent=2))
    return 0
