"""`python -m crguard.drivers.sim.robot` (and `crguard simrobot`): a scenario as its own process.

Prints JSON lines on stdout: ``ready`` (ports), ``status`` every ``--status-interval-s``,
``done`` at the end; exit status 0 done, 1 failed, 2 usage.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from collections.abc import Sequence
from types import FrameType
from typing import Any

import torch

from crguard.configs import shipped
from crguard.configs.realtime import freeze_objects, keep_heap
from crguard.segments import load_robot

from ..base import DriverError
from ..can_bus import CanBusConfig
from .robot import SimRobot, SimRobotError
from .scenario import load_scenario
from .wiring import SimWiring

DEFAULT_ROBOT = shipped("robots", "reference.yaml")


def _print(obj: dict[str, Any]) -> None:
    sys.stdout.write(json.dumps(obj) + "\n")
    sys.stdout.flush()


def _strings_ports(text: str) -> int | dict[str, int]:
    """``N`` or ``name=port,name=port`` (argparse type of ``--strings-port``)."""
    text = text.strip()
    try:
        if "=" not in text:
            port = int(text)
            if not 0 <= port <= 65535:
                raise ValueError
            return port
        out: dict[str, int] = {}
        for item in text.split(","):
            name, port_text = item.split("=", 1)
            out[name.strip()] = int(port_text)
        return out
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a port or name=port,name=port, got {text!r}") from None


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m crguard.drivers.sim.robot",
        description="Simulated continuum robot: segment dynamics behind the crguard wire "
                    "protocols. Prints one JSON status line per second.",
    )
    parser.add_argument("--scenario", required=True, help="scenario YAML (configs/scenarios/)")
    parser.add_argument("--robot", default=str(DEFAULT_ROBOT), help="robot YAML")
    parser.add_argument("--host", default="127.0.0.1", help="address of the supervisor side")
    parser.add_argument("--strings-port", default="47801", type=_strings_ports,
                        help="UDP port(s) of the string packets: N (the last segment sends to "
                             "N, the others to N+10, N+20, ...), or name=port,name=port; "
                             "0: none (default 47801)")
    parser.add_argument("--command-port", type=int, default=47802,
                        help="UDP port to receive commands on (0: any free port, printed in "
                             "the ready line; -1: no UDP commands; default 47802)")
    parser.add_argument("--can-interface", default="",
                        help="python-can interface, e.g. udp_multicast or socketcan (empty: "
                             "no CAN)")
    parser.add_argument("--can-channel", default="crguard")
    parser.add_argument("--can-bus-kwargs", default="{}", help="JSON object for can.Bus(...)")
    parser.add_argument("--can-multicast-interface", default=None,
                        help="udp_multicast: IPv4 address of the interface to use (127.0.0.1 "
                             "keeps the frames on this host)")
    parser.add_argument("--no-skin", action="store_true",
                        help="emit no skin frames (for a supervisor that reads no skin)")
    parser.add_argument("--no-can-commands", action="store_true",
                        help="read no commands from the CAN bus (for a supervisor that sends "
                             "its commands by UDP only)")
    parser.add_argument("--plant", choices=["model", "compiled", "momentum", "momentum_compiled",
                                            "linearized"], default="model",
                        help="full nonlinear model (eager torch), the same compiled with "
                             "torch.compile (minutes to build, ~20x faster steps), or "
                             "linearized about the start pose (fast, small deflections)")
    parser.add_argument("--duration-s", type=float, default=None,
                        help="override the scenario's duration (0: until SIGTERM/SIGINT)")
    parser.add_argument("--torch-threads", type=int, default=1,
                        help="torch intra-op threads for the physics (1 leaves a core for "
                             "the sensor thread)")
    parser.add_argument("--gil-switch-interval-s", type=float, default=5e-4,
                        help="sys.setswitchinterval for this process: short, so the 1 kHz "
                             "sensor thread gets the GIL back promptly from the physics thread")
    parser.add_argument("--status-interval-s", type=float, default=1.0)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run a scenario as its own process; returns the exit status (0 done, 1 failed, 2 usage).

    Lines on stdout: ``{"event": "ready", ...}`` (ports), ``{"event": "status", ...}`` every
    ``--status-interval-s`` (``SimRobot.status()``), ``{"event": "done", ...}`` at the end.
    """
    parser = build_parser()
    args = parser.parse_args(list(argv) if argv is not None else None)
    if args.status_interval_s <= 0:
        parser.error("--status-interval-s must be positive")
    try:
        robot = load_robot(args.robot)
        scenario = load_scenario(args.scenario)
        if args.duration_s is not None:
            if args.duration_s < 0:
                parser.error("--duration-s must be >= 0")
            scenario = scenario.model_copy(update={"duration_s": args.duration_s})
        can_config = None
        if args.can_interface:
            can_config = CanBusConfig(interface=args.can_interface, channel=args.can_channel,
                                      bus_kwargs=json.loads(args.can_bus_kwargs),
                                      multicast_interface=args.can_multicast_interface)
        command_port = None if args.command_port < 0 else args.command_port
        wiring = SimWiring.default_for(robot, args.strings_port, can_config, command_port,
                                       args.host)
        if args.no_skin:
            wiring = wiring.model_copy(update={"skin_disks": {}})
        if args.no_can_commands:
            wiring = wiring.model_copy(update={"can_commands": False})
        unknown = set(wiring.strings) - set(robot.segments)
        if unknown:
            parser.error(f"--strings-port names no segment {sorted(unknown)}; the robot has "
                         f"{list(robot.segments)}")
        if command_port and command_port in {t.port for t in wiring.strings.values()}:
            parser.error(f"--command-port {command_port} is also a string-packet port")
        torch.set_num_threads(max(1, args.torch_threads))
        keep_heap()  # as the service does: compiled plant steps without page faults
        if not args.gil_switch_interval_s > 0:
            parser.error("--gil-switch-interval-s must be positive")
        sys.setswitchinterval(args.gil_switch_interval_s)
        sim = SimRobot(robot, scenario, wiring, plant=args.plant)
    except (ValueError, DriverError, OSError) as exc:
        sys.stderr.write(f"simrobot: {exc}\n")
        return 2
    quit_requested = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        quit_requested.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    # As the service does: the build's heap (torch, the model, ~10^5 objects) out of the
    # collector's sight. Unfrozen, the full collection the physics and sensor threads'
    # allocations trigger sooner or later scans all of it and stops both threads for
    # ~0.13 s, and the service rightly stops the robot on SENSOR_STALE.
    freeze_objects()
    try:
        sim.start()
    except (DriverError, OSError) as exc:
        sys.stderr.write(f"simrobot: {exc}\n")
        return 2
    try:
        _print({"event": "ready", "scenario": scenario.name, "command_port": sim.command_port,
                "strings": {k: v.port for k, v in wiring.strings.items()},
                "motor_axes": wiring.motor_axes, "skin_disks": wiring.skin_disks})
        while not quit_requested.is_set() and sim.error is None:
            try:
                if sim.wait_finished(args.status_interval_s):
                    break
            except SimRobotError:
                break
            _print({"event": "status", **sim.status()})
    finally:
        sim.stop()
    final = sim.status()
    _print({"event": "done", **final})
    return 1 if sim.error is not None else 0

