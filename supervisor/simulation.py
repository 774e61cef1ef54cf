"""`crguard sim`: the simulated robot beside the full service, wired over real sockets.

The service is built exactly as on the robot (the same drivers, estimators, policy, API and
recording); only its wires change: the string-encoder receivers bind free loopback ports, the
UDP command output points at the simulated robot's command port, and the CAN motor bus is a
loopback bus shared with the simulated robot. The simulated robot (drivers/sim/robot.py) sends
to those ports with the hardware encoders and obeys the supervisor's quick stop and
compliance commands.

Two ways to run the robot (`sim.robot_process`):

- a child process, `python -m crguard.drivers.sim.robot` (the default), with CAN over
  `udp_multicast` on loopback. The robot's 1 kHz physics and sensor threads then run on their
  own interpreter: in-process they contend with the loop for the GIL at every torch operation
  and slow its model evaluation several-fold (measured ~9 ms → ~40-60 ms per cycle on 2 cores).
- in-process threads (`SimRobot`), on a `virtual` CAN bus; here an acknowledgement that
  releases the last latch also re-enables the robot (`SimRobot.reset_stop`, the operator's step
  the wire cannot carry). A child-process robot keeps holding after a quick stop, as the real
  one does until its operator re-enables it.

Order: build the service (binding its ports), start the robot and wait for its first status,
then start the loop, so the scenario's clock starts only when the supervisor is ready to watch.
"""

from __future__ import annotations

import json
import logging
import os
import select
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from crguard.configs import shipped
from crguard.drivers.can_bus import CanBusConfig
from crguard.drivers.sim.robot import SimRobot, SimWiring
from crguard.drivers.sim.scenario import Scenario, load_scenario
from crguard.drivers.udp_io import UdpTarget
from crguard.segments.robot import Robot
from crguard.supervisor.composition import build_service
from crguard.supervisor.config import LoadedConfig, ServiceConfig
from crguard.supervisor.events import EventKind, LoggedEvent
from crguard.supervisor.service import ServiceError

log = logging.getLogger(__name__)

DEFAULT_SCENARIO = shipped("scenarios", "default.yaml")
HOST = "127.0.0.1"


def free_udp_ports(count: int, extra: int = 0, host: str = HOST) -> list[int]:
    """`count` consecutive UDP ports plus `extra` more, all free a moment ago and distinct.

    Every port stays bound until all are chosen (so the OS cannot hand one out twice), then
    all are released for their users to bind; a small race with other programs remains.
    """
    held: list[socket.socket] = []

    def bind(port: int) -> int:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            s.bind((host, port))
        except OSError:
            s.close()
            raise
        held.append(s)
        return int(s.getsockname()[1])

    try:
        for _ in range(100):
            base = bind(0)
            try:
                run = [base] + [bind(p) for p in range(base + 1, base + count)]
            except (OSError, OverflowError):
                continue
            others = [bind(0) for _ in range(extra)]
            return run + others
        raise ServiceError(f"found no {count} consecutive free UDP ports on {host}")
    finally:
        for s in held:
            s.close()


class _RobotProcess:
    """`python -m crguard.drivers.sim.robot` as a child, its JSON status lines read on a thread."""

    def __init__(self, argv: list[str]) -> None:
        self.argv = argv
        self.proc: subprocess.Popen[bytes] | None = None
        self.ready = threading.Event()
        self.last_status: dict[str, Any] = {}
        self.stderr_tail: list[str] = []
        self._reader: threading.Thread | None = None

    def start(self, timeout_s: float = 900.0) -> None:
        self.proc = subprocess.Popen(
            self.argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=os.environ.copy()
        )
        self._reader = threading.Thread(target=self._read, name="crguard-sim-robot-io",
                                        daemon=True)
        self._reader.start()
        deadline = time.monotonic() + timeout_s
        while not self.ready.wait(0.05):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.stop()
                raise ServiceError(
                    "the simulated robot did not come up: " + " | ".join(self.stderr_tail[-5:])
                )

    def _read(self) -> None:
        proc = self.proc
        if proc is None or proc.stdout is None or proc.stderr is None:
            return
        out, err = proc.stdout.fileno(), proc.stderr.fileno()
        buffers = {out: b"", err: b""}
        open_fds = [out, err]
        while open_fds:
            readable, _, _ = select.select(open_fds, [], [], 0.2)
            for fd in readable:
                chunk = os.read(fd, 65536)
                if not chunk:
                    open_fds.remove(fd)
                    continue
                buffers[fd] += chunk
                *lines, buffers[fd] = buffers[fd].split(b"\n")
                for line in lines:
                    self._line(fd == out, line.decode(errors="replace"))

    def _line(self, stdout: bool, line: str) -> None:
        if not stdout:
            self.stderr_tail = [*self.stderr_tail[-49:], line]
            return
        try:
            event = json.loads(line)
        except ValueError:
            return
        if event.get("event") == "ready":
            self.ready.set()
        self.last_status = event

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout_s: float = 10.0) -> None:
        proc = self.proc
        if proc is None:
            return
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5.0)
        if self._reader is not None:
            self._reader.join(5.0)
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()


def _strings(wiring: Any) -> Any:
    """A segment's string stream (the can_udp config validation made sure it is set)."""
    assert wiring.strings is not None
    return wiring.strings


def _loopback_bus(cfg: ServiceConfig, can_port: int) -> CanBusConfig:
    """The CAN bus a child-process robot shares with the service: multicast on loopback only,
    so the frames never reach the network (or a VM's virtual NIC)."""
    return CanBusConfig(interface="udp_multicast", channel=cfg.sim.can_multicast_group,
                        bus_kwargs={"port": can_port}, multicast_interface=HOST)


def _loopback_service(cfg: ServiceConfig, bus: CanBusConfig, string_ports: list[int],
                      command_port: int) -> ServiceConfig:
    """``cfg`` rewired to the simulated robot: the string receivers on loopback
    ``string_ports`` (one per segment, in order), the UDP commands to ``command_port``, the
    CAN commands and sensors on ``bus``."""
    segments = {
        name: w.model_copy(update={"strings": _strings(w).model_copy(
            update={"bind_host": HOST, "bind_port": string_ports[k]})})
        for k, (name, w) in enumerate(cfg.segments.items())
    }
    commands = cfg.commands
    if commands.udp is not None:
        commands = commands.model_copy(update={"udp": commands.udp.model_copy(
            update={"target": UdpTarget(host=HOST, port=command_port)})})
    if commands.can is not None:
        commands = commands.model_copy(update={"can": commands.can.model_copy(
            update={"bus": bus})})
    sensors = cfg.sensors.model_copy(update={
        "motors": cfg.sensors.motors.model_copy(update={"bus": bus}),
        "skin": (cfg.sensors.skin.model_copy(update={"bus": bus})
                 if cfg.sensors.skin is not None else None),
    })
    return cfg.model_copy(
        update={"commands": commands, "segments": segments, "sensors": sensors}
    )


def _in_process_robot(loaded: LoadedConfig, service_cfg: ServiceConfig, bus: CanBusConfig,
                      string_ports: list[int], command_port: int,
                      scenario: Scenario) -> SimRobot:
    """The simulated robot as threads of this process, wired to the rewired ``service_cfg``."""
    names = list(service_cfg.segments)
    wiring = SimWiring(
        strings={n: UdpTarget(host=HOST, port=string_ports[k])
                 for k, n in enumerate(names)},
        motor_axes={n: w.capstan_axes for n, w in service_cfg.segments.items()
                    if w.capstan_axes is not None},
        skin_disks={n: w.skin_disks for n, w in service_cfg.segments.items()
                    if w.skin_disks is not None and service_cfg.sensors.skin},
        can=bus,
        command_bind_host=HOST,
        command_bind_port=command_port if service_cfg.commands.udp is not None else None,
    )
    return SimRobot(Robot(loaded.robot), scenario, wiring, plant=service_cfg.sim.plant)


def _robot_argv(service_cfg: ServiceConfig, bus: CanBusConfig, string_ports: list[int],
                command_port: int, scenario_path: Path) -> list[str]:
    """The command line of the child-process simulated robot, wired to the rewired
    ``service_cfg`` (its default wiring otherwise: :meth:`SimulatedRun._check_default_wiring`)."""
    names = list(service_cfg.segments)
    return [
        sys.executable, "-m", "crguard.drivers.sim.robot",
        "--scenario", str(scenario_path),
        "--robot", str(service_cfg.robot_file),
        "--host", HOST,
        "--strings-port",
        ",".join(f"{n}={string_ports[k]}" for k, n in enumerate(names)),
        "--command-port", str(command_port if service_cfg.commands.udp is not None else -1),
        "--can-interface", bus.interface,
        "--can-channel", bus.channel,
        "--can-bus-kwargs", json.dumps(bus.bus_kwargs),
        *(["--can-multicast-interface", bus.multicast_interface]
          if bus.multicast_interface else []),
        # the robot sends the sensors the supervisor reads: no skin frames to a
        # service without a skin driver (they would only be drained and dropped)
        *(["--no-skin"] if service_cfg.sensors.skin is None else []),
        # nor does it drain the CAN bus for commands a supervisor never sends there
        *(["--no-can-commands"] if service_cfg.commands.can is None else []),
        "--plant", service_cfg.sim.plant,
        "--duration-s", "0",
    ]


class SimulatedRun:
    """The simulated robot plus the service, started and stopped together."""

    def __init__(
        self,
        loaded: LoadedConfig,
        *,
        token: str | None,
        scenario: Path | None = None,
        robot_process: bool | None = None,
        **service_kwargs: Any,
    ) -> None:
        cfg = loaded.service
        if cfg.robot_io.plugin != "can_udp":
            raise ServiceError(
                f"robot_io.plugin is {cfg.robot_io.plugin!r}: the simulated robot speaks the "
                "reference robot's wires; run it with robot_io.plugin can_udp")
        self.scenario_path = Path(scenario or cfg.sim.scenario or DEFAULT_SCENARIO)
        scen: Scenario = load_scenario(self.scenario_path)  # fail here, not in the child
        self.scenario = scen.model_copy(update={"duration_s": 0.0})  # the CLI bounds the run
        self.in_process = not (cfg.sim.robot_process if robot_process is None else robot_process)
        names = list(cfg.segments)
        ports = free_udp_ports(len(names), extra=2)
        string_ports, command_port, can_port = ports[: len(names)], ports[-2], ports[-1]
        bus = cfg.sensors.motors.bus if self.in_process else _loopback_bus(cfg, can_port)
        service_cfg = _loopback_service(cfg, bus, string_ports, command_port)
        self.loaded = loaded.model_copy(update={"service": service_cfg})
        self._robot: SimRobot | None = None
        self._process: _RobotProcess | None = None
        self.service = build_service(self.loaded, token=token, **service_kwargs)
        try:
            if self.in_process:
                self._robot = _in_process_robot(loaded, service_cfg, bus, string_ports,
                                                command_port, self.scenario)
                self.service.writer.add_listener(self._on_events)
            else:
                self._check_default_wiring(
                    service_cfg.segments, names,
                    {n: len(loaded.robot.segments[n].disks) for n in names})
                self._process = _RobotProcess(_robot_argv(service_cfg, bus, string_ports,
                                                          command_port, self.scenario_path))
        except BaseException:
            self.service.stop()
            raise

    @staticmethod
    def _check_default_wiring(segments: dict[str, Any], names: list[str],
                              disk_counts: dict[str, int]) -> None:
        """The child uses SimWiring.default_for: capstans of segment k on axes 2k, 2k+1;
        skin ids 0… on the last segment's disks, then the other segments' in order."""
        for k, name in enumerate(names):
            if tuple(segments[name].capstan_axes) != (2 * k, 2 * k + 1):
                raise ServiceError(
                    f"segments.{name}.capstan_axes must be [{2 * k}, {2 * k + 1}] for the "
                    "child-process simulated robot (its default wiring); or set "
                    "sim.robot_process: false"
                )
        next_id = 0
        for name in [names[-1], *names[:-1]]:
            ids = list(range(next_id, next_id + disk_counts[name]))
            next_id += disk_counts[name]
            wired = segments[name].skin_disks
            if wired is not None and list(wired) != ids:
                raise ServiceError(
                    f"segments.{name}.skin_disks must be {ids} for the child-process simulated "
                    "robot (its default wiring: the tip segment's disks first); or set "
                    "sim.robot_process: false")

    @property
    def robot(self) -> SimRobot | None:
        """The in-process simulated robot (None when it runs as a child process)."""
        return self._robot

    def start(self) -> SimulatedRun:
        """Start the simulated robot, then the service (it waits for the first samples)."""
        if self._robot is not None:
            self._robot.start()
        elif self._process is not None:
            self._process.start()
        try:
            self.service.start()
        except BaseException:
            self._stop_robot()
            raise
        return self

    @property
    def robot_pid(self) -> int | None:
        """Process id of the simulated robot's child process (None: in-process or not
        started)."""
        proc = self._process.proc if self._process is not None else None
        return proc.pid if proc is not None else None

    def robot_alive(self) -> bool:
        if self._robot is not None:
            return self._robot.error is None and self._robot.running
        return self._process is not None and self._process.alive()

    def robot_status(self) -> dict[str, Any]:
        """The simulated robot's newest status (`SimRobot.status()` fields)."""
        if self._robot is not None:
            return self._robot.status()
        return dict(self._process.last_status) if self._process is not None else {}

    def request_stop(self) -> None:
        self.service.request_stop()

    def _stop_robot(self) -> None:
        if self._robot is not None:
            self._robot.stop()
        if self._process is not None:
            self._process.stop()

    def stop(self) -> None:
        """Stop the service (it sends its last heartbeat), then the simulated robot."""
        try:
            self.service.stop()
        finally:
            self._stop_robot()
        if self._robot is not None and self._robot.error is not None:
            raise ServiceError(f"the simulated robot failed: {self._robot.error!r}")

    def __enter__(self) -> SimulatedRun:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _on_events(self, events: list[LoggedEvent]) -> None:
        """The operator's re-enable after the last latch is released (module docstring)."""
        robot = self._robot
        if robot is None:
            return
        if any(e.kind is EventKind.RELEASED for e in events) and not self.service.policy.latched():
            log.info("all latches released: re-enabling the simulated robot")
            robot.reset_stop()
