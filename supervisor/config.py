"""The service's top-level configuration: robot file, loop, wiring, drivers, estimators, policy.

One YAML file (`configs/service/*.yaml`) describes a deployment. Units are in the field names
(`_hz`, `_s`, `_m`, `_n`) or stated in the description. Sections reuse the models of the rooms
that own them: the drivers' pydantic configs (`UdpStringEncoderConfig`, `CanMotorConfig`, ...),
the estimators' (`GmoConfig`, `ThresholdConfig`, ...) and the supervisor's settings
(`PolicySettings`, `ApiSettings`, `RecordingSettings`, `EventLogSettings`).

`load_service_config(path, overrides)` reads the file, applies `--set dotted.key=value`
overrides (values parsed as YAML; keys starting with `robot.` override the robot file instead),
validates the result, loads and validates the robot file it names and checks the two against
each other. Every refusal is a `ConfigError` whose message names the field and the fix.

The estimators' sample period is not configured separately: it is `1 / loop.rate_hz`, and the
estimator configs are re-validated at that period (a GMO gain too high for the rate is refused
at load, not at run time).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from crguard.configs import YAML_ERRORS, yaml_error_line
from crguard.drivers.can_motor import CanMotorConfig
from crguard.drivers.can_skin import CanSkinConfig
from crguard.drivers.commands import CanCommandConfig, UdpCommandConfig
from crguard.drivers.udp_strings import UdpStringEncoderConfig
from crguard.estimators.config import (
    EstimatorConfig,
    GmoConfig,
    JfdConfig,
    StateEstimatorConfig,
    ThresholdConfig,
    VelocityConfig,
    WrenchConfig,
)
from crguard.estimators.registry import available_estimators
from crguard.segments.config import (
    ConfigError,
    RobotConfig,
    apply_overrides,
    load_robot_config,
    parse_robot_config,
)
from crguard.supervisor.settings import (
    ApiSettings,
    EventLogSettings,
    PolicySettings,
    RecordingSettings,
)

__all__ = [
    "CommandSettings",
    "ComplianceSettings",
    "ConfigError",
    "EstimatorSettings",
    "LoadedConfig",
    "LoopSettings",
    "SegmentWiring",
    "SensorSettings",
    "ServiceConfig",
    "SimSettings",
    "check_overrides",
    "config_kind",
    "load_robot_file",
    "load_service_config",
    "parse_service_config",
]

PositiveFloat = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
ROBOT_OVERRIDE_PREFIX = "robot."


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class LoopSettings(_Strict):
    """The fixed-rate loop. Deadlines are absolute (`t0 + k / rate_hz`): a late cycle never
    shifts the later ones; a cycle that finishes after the next deadline is an overrun and the
    missed deadlines are skipped (counted), never caught up in a burst."""

    rate_hz: float = Field(
        default=1000.0, gt=0.0, le=10_000.0, description="loop rate, Hz (the estimators' rate)"
    )
    stats_window: int = Field(default=10_000, ge=10, description="cycles in the p50/p99 window")
    settle_s: float = Field(
        default=0.5,
        ge=0.0,
        le=10.0,
        description="after start-up the residuals are not scored for this long, s: the observer "
        "and the state estimator settle from their initial state (a contact then reads as none; "
        "faults are still acted on). Keep the robot still until it has passed",
    )
    geometry_every: int | None = Field(
        default=None,
        ge=1,
        description="compute backbone points every n-th cycle (default: recording.decimation)",
    )
    switch_interval_s: float = Field(
        default=0.0005,
        gt=0.0,
        le=0.005,
        description="sys.setswitchinterval while the loop runs: how long another thread may "
        "hold the GIL before the loop gets it back (CPython's default is 5 ms)",
    )
    torch_threads: int = Field(default=1, ge=1, description="torch intra-op threads")
    realtime_priority: int | None = Field(
        default=None,
        ge=1,
        le=98,
        description="run the loop thread under SCHED_FIFO at this priority (Linux; needs "
        "CAP_SYS_NICE or RLIMIT_RTPRIO, systemd: LimitRTPRIO=, docs/deploy.md). Other threads "
        "and processes on its CPU then wait for the loop, not the loop for them; the loop sleeps "
        "every cycle; keep its p99 well inside the period: the kernel's RT throttling "
        "(sched_rt_runtime_us, 95 % by default) pauses real-time threads that use more of a CPU "
        "for the rest of that second. Below 99 (the kernel's own watchdogs). None: the normal "
        "scheduler; a priority the process cannot get fails the build",
    )
    cpus: tuple[Annotated[int, Field(ge=0)], ...] | None = Field(
        default=None,
        min_length=1,
        description="CPUs the loop thread may run on (sched_setaffinity; pair with isolcpus= "
        "or systemd CPUAffinity= for the rest of the machine). None: any; a CPU the process may "
        "not use fails the build",
    )
    stall_limit_s: float = Field(
        default=0.25,
        gt=0.0,
        le=1.0,
        description="a loop that completes no cycle for this long (at least 3 periods) is "
        "stalled: a watchdog thread sends quick stop (FAULT) on every command output and logs "
        "where the loop is; its next cycle latches STOP with the fault LOOP_STALL. Slow "
        "cycles are the overrun streak's business; this catches a stuck loop, well above the "
        "worst cycle a loaded machine shows (17 ms measured at 200 Hz under REST load)",
    )
    freeze_gc: bool = Field(
        default=True,
        description="after start-up, freeze every live object out of the cyclic garbage "
        "collector (gc.freeze; crguard.segments.realtime): a full collection of the built "
        "service's ~640 000 objects takes 0.15-0.46 s, long enough for the watchdog to stop the "
        "robot for a stalled loop; frozen, it visits only objects made since",
    )
    keep_heap: bool = Field(
        default=True,
        description="keep freed heap memory in the process (glibc mallopt: no trimming, no "
        "mmap): the compiled model's per-call pool then never faults its pages in again "
        "(crguard.segments.realtime)",
    )
    startup_timeout_s: float = Field(
        default=5.0,
        gt=0.0,
        description="wait this long at start for every sensor's first sample (heartbeat "
        "STARTING meanwhile); then a missing sensor is a SENSOR_MISSING fault → STOP",
    )
    spin_s: float = Field(
        default=0.0002,
        ge=0.0,
        le=0.002,
        description="the last stretch before a deadline is waited in short yields, not one sleep",
    )
    max_cycle_share: float | None = Field(
        default=0.5,
        gt=0.0,
        le=1.0,
        description="at build the numeric cycle (every estimator group's step and the contact "
        "stage) is timed over a few cycles after warm-up; a median above this share of the "
        "period refuses the build, naming the measured cost and the highest rate that fits: "
        "the other half of the period is for driver I/O, the policy, the recorder and the "
        "jitter of a shared machine. None: no check (a benchmark that overruns on purpose)",
    )

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


class SegmentWiring(_Strict):
    """Where one segment's sensors come from and which estimator watches it."""

    estimator: str = Field(default="gmo", description="estimator registry name")
    strings: UdpStringEncoderConfig | None = Field(
        default=None,
        description="this segment's string-encoder stream (robot_io.plugin can_udp: required)")
    capstan_axes: tuple[int, int] | None = Field(
        default=None,
        description="wire axis ids (in sensors.motors.axes) of capstan 1 and capstan 2 "
        "(robot_io.plugin can_udp: required)",
    )
    skin_disks: tuple[int, ...] | None = Field(
        default=None,
        description="wire disk ids (in sensors.skin.disks) of this segment's disks 1..n, "
        "base to tip; None: no skin on this segment",
    )


class RobotIOSettings(_Strict):
    """Which hardware interface plugin talks to the robot (crguard.drivers.robot_io)."""

    plugin: str = Field(
        default="can_udp",
        description="robot I/O registry name (entry-point group crguard.robot_io); can_udp: "
        "the reference robot's UDP string encoders and CAN motor bus and skin")
    options: dict[str, Any] = Field(
        default_factory=dict,
        description="the plugin's own settings, validated by the plugin (can_udp takes none: "
        "it reads segments.<name>, sensors and commands)")


class SensorSettings(_Strict):
    """Shared sensor buses."""

    motors: CanMotorConfig = Field(default_factory=CanMotorConfig)
    skin: CanSkinConfig | None = None


class ComplianceSettings(_Strict):
    """Admittance commanded when the reaction is compliance (`M a + D v + K x = f`)."""

    virtual_mass_kg: NonNegFloat = 2.0
    damping_ns_per_m: NonNegFloat = 40.0
    stiffness_n_per_m: NonNegFloat = 0.0


class CommandSettings(_Strict):
    """Command outputs to the robot controller (at least one)."""

    udp: UdpCommandConfig | None = Field(default_factory=UdpCommandConfig)
    can: CanCommandConfig | None = None
    stop_repeat_s: PositiveFloat = Field(
        default=0.01, description="quick stop re-sent this often while a segment is in STOP"
    )
    heartbeat_period_s: PositiveFloat = Field(
        default=0.02, description="heartbeat with the supervisor state this often"
    )
    compliance: ComplianceSettings = Field(default_factory=ComplianceSettings)

    @model_validator(mode="after")
    def _some_output(self) -> CommandSettings:
        if self.udp is None and self.can is None:
            raise ValueError(
                "commands: no output configured; set commands.udp and/or commands.can — a "
                "supervisor that cannot stop the robot is not a supervisor"
            )
        return self


class EstimatorSettings(_Strict):
    """Settings of the estimators. `dt_s` in each is replaced by 1 / loop.rate_hz."""

    gmo: GmoConfig = Field(
        default_factory=lambda: GmoConfig(velocity=VelocityConfig(source="kalman")),
        description="velocity.source kalman (default): the service's state estimator on the "
        "string and motor encoders, sharing the observer's model call",
    )
    jfd: JfdConfig = Field(default_factory=JfdConfig)
    state_estimator: StateEstimatorConfig | None = Field(
        default_factory=StateEstimatorConfig,
        description="Kalman filter on the string and motor encoders (q, q̇ for the observer "
        "and for readers); null: backward differences",
    )
    thresholds: ThresholdConfig = Field(default_factory=ThresholdConfig)
    wrench: WrenchConfig = Field(default_factory=WrenchConfig)
    coupling: Literal["coupled", "per_segment", "independent"] = Field(
        default="coupled",
        description="two-segment robots (a `coupling` section in the robot file, both segments "
        "watched; docs/model.md §12): coupled (default) runs one observer on the coupled chain and "
        "localizes over the disks of both segments, naming the touched one; per_segment is the "
        "paper's: the parent's observer with the child lumped into its end disk, the child's "
        "with its base gravity from the parent's pose, a child contact removed from the "
        "parent's residual (the lumped child is rigid: its vibration reads as a contact on the "
        "parent); independent treats every segment as on a fixed base (bench setups only: on a "
        "coupled robot the parent reports the child's weight as a contact)",
    )
    plugins: dict[str, dict[str, Any]] = Field(
        default_factory=dict,
        description="configs of estimators registered by other packages, by registry name "
        "(validated by their own config model at start-up)",
    )

    def config_for(self, name: str) -> EstimatorConfig | Mapping[str, Any] | None:
        """The config handed to estimator `name` (a plugin gets its mapping, or None)."""
        if name == "gmo":
            return self.gmo
        if name == "jfd":
            return self.jfd
        return self.plugins.get(name)


class ModelSettings(_Strict):
    """The service's own model of the robot: what its estimators, localization and backbone
    shape evaluate (the simulated robot integrates the robot file as written)."""

    n_nodes: int | None = Field(
        default=None,
        ge=4,
        le=512,
        description="integration intervals per segment in the service's model; default: the "
        "robot file's n_nodes. Fewer cost less per cycle; the inertia and gravity node sums "
        "converge as h²: on the reference robot at 12 intervals gravity is within 2.6e-3 N·m² "
        "and the disk Jacobians within 0.5 % of a 96-interval model (6.2e-4 and 0.11 % at 24; "
        "tests/segments/test_kinematics_dynamics.py), against a residual floor of 0.1 N·m²",
    )


class SimSettings(_Strict):
    """`crguard sim`: the simulated robot run in-process beside the service."""

    scenario: Path | None = Field(
        default=None, description="scenario YAML (relative to this file); None: the default"
    )
    duration_s: PositiveFloat | None = Field(default=None, description="stop after; None: ^C")
    robot_process: bool = Field(
        default=True,
        description="run the simulated robot as a child process (`crguard simrobot`, CAN over "
        "udp_multicast on loopback), so its 1 kHz threads do not share the service's GIL; "
        "false: in-process threads (slows the loop's model evaluation several-fold)",
    )
    can_multicast_group: str = Field(
        default="239.74.163.5", description="udp_multicast group of the child-process CAN bus"
    )
    plant: Literal["linearized", "compiled", "model", "momentum", "momentum_compiled"] = Field(
        default="linearized",
        description="the simulated robot's physics: linearized about the start pose (real "
        "time; no friction, frozen mass matrix), momentum_compiled (the full nonlinear model "
        "in momentum form, one compiled model evaluation per 1 ms step: about real time after "
        "a compile at start-up, cached afterwards), momentum (the same, eager: a fraction of "
        "real time), compiled / model (RK4 or Euler on the compiled / eager forward dynamics)",
    )


class ServiceConfig(_Strict):
    """The whole service. `robot_file` is resolved relative to the service file."""

    robot_file: Path = Field(description="robot description YAML (configs/robots/...)")
    loop: LoopSettings = Field(default_factory=LoopSettings)
    segments: dict[str, SegmentWiring] = Field(
        min_length=1, description="one entry per robot segment, in evaluation order"
    )
    robot_io: RobotIOSettings = Field(default_factory=RobotIOSettings)
    sensors: SensorSettings = Field(default_factory=SensorSettings)
    commands: CommandSettings = Field(default_factory=CommandSettings)
    estimators: EstimatorSettings = Field(default_factory=EstimatorSettings)
    policy: PolicySettings = Field(default_factory=PolicySettings)
    api: ApiSettings = Field(default_factory=ApiSettings)
    recording: RecordingSettings = Field(default_factory=RecordingSettings)
    eventlog: EventLogSettings = Field(default_factory=EventLogSettings)
    sim: SimSettings = Field(default_factory=SimSettings)
    model: ModelSettings = Field(default_factory=ModelSettings)

    @model_validator(mode="after")
    def _consistent(self) -> ServiceConfig:
        axes = self.sensors.motors.axes
        used: dict[int, str] = {}
        ports: dict[tuple[str, int], str] = {}
        can_udp = self.robot_io.plugin == "can_udp"
        for name, seg in self.segments.items():
            if seg.strings is None or seg.capstan_axes is None:
                if can_udp:
                    raise ValueError(
                        f"segments.{name}: robot_io.plugin can_udp reads this segment's "
                        "strings from segments.<name>.strings and its capstans from "
                        "segments.<name>.capstan_axes; set both")
                continue
            for a in seg.capstan_axes:
                if a not in axes:
                    raise ValueError(
                        f"segments.{name}.capstan_axes: axis {a} is not in sensors.motors.axes "
                        f"{list(axes)}; add it there or pick one of those"
                    )
                if a in used:
                    raise ValueError(
                        f"segments.{name}.capstan_axes: axis {a} is already wired to segment "
                        f"{used[a]!r}; each capstan has its own motor axis"
                    )
                used[a] = name
            key = (seg.strings.bind_host, seg.strings.bind_port)
            if seg.strings.bind_port != 0 and key in ports:
                raise ValueError(
                    f"segments.{name}.strings.bind_port {key[1]} is also segment "
                    f"{ports[key]!r}'s; give each segment's string stream its own port"
                )
            ports[key] = name
            if seg.skin_disks is not None:
                if self.sensors.skin is None:
                    raise ValueError(
                        f"segments.{name}.skin_disks is set but sensors.skin is not configured"
                    )
                missing = set(seg.skin_disks) - set(self.sensors.skin.disks)
                if missing:
                    raise ValueError(
                        f"segments.{name}.skin_disks {sorted(missing)} are not in "
                        f"sensors.skin.disks {list(self.sensors.skin.disks)}"
                    )
        unknown = set(self.policy.thresholds) - set(self.segments)
        if unknown:
            raise ValueError(
                f"policy.thresholds names unknown segments {sorted(unknown)}; segments are "
                f"{list(self.segments)}"
            )
        est = self.estimators
        source = est.gmo.velocity.source
        if source in ("kalman", "given") and est.state_estimator is None:
            raise ValueError(
                f"estimators.gmo.velocity.source is {source!r}, which needs the service's "
                "state estimator on the sensors; configure estimators.state_estimator or use "
                "source 'backward' (plain differences, noisy)"
            )
        # The estimators run at the loop's rate: re-validate their configs at that period.
        dt = self.loop.period_s
        updates: dict[str, Any] = {}
        for field in ("gmo", "jfd", "state_estimator"):
            cfg = getattr(est, field)
            if cfg is None:
                continue
            try:
                updates[field] = type(cfg).model_validate({**cfg.model_dump(), "dt_s": dt})
            except ValidationError as exc:
                msgs = "; ".join(e["msg"] for e in exc.errors())
                raise ValueError(
                    f"estimators.{field} at loop.rate_hz = {self.loop.rate_hz:g} "
                    f"(dt_s = {dt:g} s): {msgs}"
                ) from None
        self.estimators = est.model_copy(update=updates)
        return self

    def estimator_config(self, name: str) -> EstimatorConfig | Mapping[str, Any]:
        """The config estimator ``name`` is built with, at the loop's sample period: a
        built-in's model (re-validated at ``dt_s = 1 / loop.rate_hz`` above), or a plugin's
        mapping with ``dt_s`` set to it. The one place an estimator's period is bound."""
        config = self.estimators.config_for(name)
        if config is None or isinstance(config, Mapping):
            return {**(config or {}), "dt_s": self.loop.period_s}
        return config

    @property
    def segment_names(self) -> tuple[str, ...]:
        return tuple(self.segments)

    @property
    def geometry_every(self) -> int:
        if self.loop.geometry_every is not None:
            return self.loop.geometry_every
        return self.recording.decimation if self.recording.enabled else 10


class LoadedConfig(BaseModel):
    """A validated service config together with its validated robot and where they came from."""

    model_config = ConfigDict(arbitrary_types_allowed=True, frozen=True)

    service: ServiceConfig
    #: the robot file as written (overrides applied): what the simulated robot integrates
    robot: RobotConfig
    source: Path | None
    robot_overrides: tuple[str, ...] = ()
    #: the robot as the service models it (``model`` settings applied; else ``robot``)
    model_robot: RobotConfig | None = None

    @property
    def service_robot(self) -> RobotConfig:
        """The robot description the service builds its models from."""
        return self.robot if self.model_robot is None else self.model_robot


def _format(err: ValidationError, source: str, what: str = "service") -> str:
    lines = [f"invalid {what} configuration {source}:"]
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"]) or "<root>"
        msg = e["msg"]
        if e["type"] == "extra_forbidden":
            msg = (
                "unknown key; remove it or check its spelling against "
                f"`crguard config schema --kind {what}`"
            )
        elif e["type"] == "missing":
            example = "service/robot.yaml" if what == "service" else "robots/reference.yaml"
            msg = f"required; add it (see configs/{example} for an example)"
        elif e["type"] == "value_error":
            msg = msg.removeprefix("Value error, ")
        if "input" in e and e["type"] not in ("missing", "extra_forbidden", "value_error"):
            shown = repr(e["input"])
            msg = f"{msg} (got {shown if len(shown) < 80 else shown[:77] + '...'})"
        msg = msg.replace("Value error, ", "")
        lines.append(f"  {loc}: {msg}" if e["loc"] else f"  {msg}")
    return "\n".join(lines)


def check_overrides(overrides: Sequence[str] | None) -> None:
    """ConfigError, in one line naming the item, for a `--set` that is not `key=YAML value`."""
    for item in overrides or ():
        key, eq, raw = item.partition("=")
        if not eq or not key.strip():
            raise ConfigError(f"--set {item!r}: expected dotted.key=value")
        try:
            yaml.safe_load(raw)
        except YAML_ERRORS as err:
            problem = str(getattr(err, "problem", None) or err or "not valid YAML")
            raise ConfigError(f"--set {item!r}: the value is not valid YAML ({problem}); "
                              "quote it or fix its brackets") from None


def split_overrides(overrides: Sequence[str] | None) -> tuple[list[str], list[str]]:
    """(service overrides, robot overrides): `robot.x.y=v` applies `x.y=v` to the robot file."""
    check_overrides(overrides)
    service: list[str] = []
    robot: list[str] = []
    for item in overrides or ():
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected dotted.key=value")
        if item.startswith(ROBOT_OVERRIDE_PREFIX):
            robot.append(item[len(ROBOT_OVERRIDE_PREFIX) :])
        else:
            service.append(item)
    return service, robot


def parse_service_config(
    data: Mapping[str, Any],
    *,
    base_dir: Path | None = None,
    source: str = "",
    robot_overrides: Sequence[str] = (),
) -> LoadedConfig:
    """Validate a service config mapping and the robot file it names."""
    try:
        cfg = ServiceConfig.model_validate(dict(data))
    except ValidationError as err:
        raise ConfigError(_format(err, source)) from None
    base = base_dir if base_dir is not None else Path.cwd()
    robot_path = cfg.robot_file if cfg.robot_file.is_absolute() else base / cfg.robot_file
    robot_path = robot_path.resolve()
    updates: dict[str, Any] = {"robot_file": robot_path}
    if cfg.sim.scenario is not None and not cfg.sim.scenario.is_absolute():
        updates["sim"] = cfg.sim.model_copy(
            update={"scenario": (base / cfg.sim.scenario).resolve()}
        )
    cfg = cfg.model_copy(update=updates)
    if not robot_path.exists():
        raise ConfigError(
            f"invalid service configuration {source}:\n  robot_file: {robot_path} does not "
            "exist; give the robot description's path (relative to the service file)"
        )
    robot = load_robot_file(robot_path, list(robot_overrides))
    missing = [n for n in robot.segments if n not in cfg.segments]
    extra = [n for n in cfg.segments if n not in robot.segments]
    if missing or extra:
        raise ConfigError(
            f"invalid service configuration {source}:\n  segments: the robot {robot.name!r} has "
            f"segments {list(robot.segments)}; wire exactly those"
            + (f" (missing {missing})" if missing else "")
            + (f" (unknown {extra})" if extra else "")
        )
    known = available_estimators()
    for name, wiring in cfg.segments.items():
        if wiring.estimator not in known:
            raise ConfigError(
                f"invalid service configuration {source}:\n  segments.{name}.estimator: no "
                f"estimator named {wiring.estimator!r}; registered: {', '.join(sorted(known))}"
            )
    for name, seg in robot.segments.items():
        n_strings = len(seg.string_encoders)
        if n_strings != 4 and cfg.robot_io.plugin == "can_udp":
            raise ConfigError(
                f"invalid service configuration {source}:\n  segments.{name}.strings: the UDP "
                f"string packet carries 4 encoders but the robot segment has {n_strings}"
            )
        wiring = cfg.segments[name]
        if wiring.skin_disks is not None and len(wiring.skin_disks) != len(seg.disks):
            raise ConfigError(
                f"invalid service configuration {source}:\n  segments.{name}.skin_disks: "
                f"{len(wiring.skin_disks)} ids for {len(seg.disks)} disks; give one per disk"
            )
    model_robot = None
    if cfg.model.n_nodes is not None:
        # the loaded robot with the model's node count, validated again (not re-read)
        dump = robot.model_dump()
        for seg_dump in dump["segments"].values():
            seg_dump["n_nodes"] = cfg.model.n_nodes
        try:
            model_robot = RobotConfig.model_validate(dump)
        except ValidationError as exc:
            raise ConfigError(_format(exc, f"{source} (model.n_nodes = {cfg.model.n_nodes})",
                                      "robot")) from None
    return LoadedConfig(
        service=cfg,
        robot=robot,
        source=None if not source else Path(source),
        robot_overrides=tuple(robot_overrides),
        model_robot=model_robot,
    )


def _read_yaml(path: Path, what: str) -> dict[str, Any]:
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{what} {path} does not exist") from None
    except IsADirectoryError:
        raise ConfigError(f"{what} {path} is a directory; give a YAML file") from None
    except (OSError, UnicodeDecodeError) as err:
        reason = err.strerror if isinstance(err, OSError) else "not UTF-8 text"
        raise ConfigError(f"{what} {path} cannot be read: {reason}") from None
    except YAML_ERRORS as err:
        raise ConfigError(f"{what} {path} is {yaml_error_line(err)}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{what} {path}: expected a mapping at the top level")
    return data


ConfigKind = Literal["service", "robot", "scenario", "overlay"]


def config_kind(path: str | Path) -> ConfigKind:
    """Whether `path` is a service config (has `robot_file`), a robot description (`robot:`),
    a simulated-robot scenario (`scenario:`) or an overlay (`overlay:`, as `crguard calibrate`
    writes) to apply on top of one of the first two."""
    data = _read_yaml(Path(path), "configuration")
    if isinstance(data.get("overlay"), dict):
        return "overlay"
    if "robot_file" in data:
        return "service"
    if "segments" in data or isinstance(data.get("robot"), dict):
        return "robot"
    if isinstance(data.get("scenario"), dict):
        return "scenario"
    raise ConfigError(
        f"{path}: neither a service configuration (no `robot_file` key), a robot "
        "description (no `robot:` or `segments:` key) nor a scenario (no `scenario:` key)"
    )


OVERLAY_SECTIONS = ("robot", "service")


def _flatten(prefix: str, node: Any, out: list[str]) -> None:
    if isinstance(node, dict) and node:
        for key, value in node.items():
            _flatten(f"{prefix}.{key}" if prefix else str(key), value, out)
    else:
        out.append(f"{prefix}={yaml.safe_dump(node, default_flow_style=True).strip()}"
                   .removesuffix("\n..."))


def overlay_overrides(path: str | Path) -> list[str]:
    """An overlay file's settings as `--set` overrides (`robot.`-prefixed for its `robot:`
    section), in file order: an overlay changes only the fields it names.

    Format: ``overlay: {robot: {segments: {distal: {backbone: {bending_stiffness_nm2: [..]}}}},
    service: {...}}`` (list items by index where a list's other items must stay: ``disks:
    {3: {mass_kg: 0.21}}``); any other top-level key (``calibration:``, the fit's record) is
    kept for the reader and ignored here."""
    data = _read_yaml(Path(path), "overlay")
    return overlay_settings(data.get("overlay"), f"overlay {path}")


def overlay_settings(body: Any, source: str = "overlay") -> list[str]:
    """The ``overlay:`` mapping ``{robot: …, service: …}`` as `--set` overrides."""
    if not isinstance(body, dict) or not body:
        raise ConfigError(f"{source}: expected `overlay:` with a `robot:` and/or `service:` "
                          "mapping")
    out: list[str] = []
    for key, section in body.items():
        if key not in OVERLAY_SECTIONS or not isinstance(section, dict):
            raise ConfigError(f"{source}: overlay.{key}: expected one of "
                              f"{', '.join(OVERLAY_SECTIONS)}, each a mapping")
        _flatten(ROBOT_OVERRIDE_PREFIX.rstrip(".") if key == "robot" else "", section, out)
    return out


def compose_configs(paths: Sequence[str | Path], default: str | Path | None = None
                    ) -> tuple[Path, list[str]]:
    """The one base file among repeated ``--config`` paths (``default`` when only overlays
    are given) and the overlays' settings as overrides, in the order given."""
    base: list[Path] = []
    overrides: list[str] = []
    for path in paths:
        if config_kind(path) == "overlay":
            overrides += overlay_overrides(path)
        else:
            base.append(Path(path))
    if not base and default is not None:
        base = [Path(default)]
    if len(base) != 1:
        raise ConfigError(f"--config: give one base configuration and any overlays after it; "
                          f"got {len(base)} base files ({', '.join(map(str, base)) or 'none'})")
    return base[0], overrides


def load_robot_of(paths: Sequence[str | Path], overrides: Sequence[str] | None = None,
                  default: str | Path | None = None) -> RobotConfig:
    """The robot of ``--config`` paths (a service configuration's robot file, or a robot
    description, with any overlays on top), then ``overrides`` (``robot.``-prefixed for a
    service base; either form for a robot file)."""
    base, from_overlays = compose_configs(paths, default)
    kind = config_kind(base)
    if kind == "service":
        return load_service_config(base, [*from_overlays, *(overrides or ())]).robot
    if kind != "robot":
        raise ConfigError(f"{base} is a {kind}; give a robot or service configuration")
    service, robot = split_overrides(from_overlays)
    if service:
        raise ConfigError(f"overlay setting {service[0]}: a service setting, and {base} is a "
                          "robot description; apply the overlay on top of a service "
                          "configuration")
    own = [o.removeprefix(ROBOT_OVERRIDE_PREFIX) for o in overrides or ()]
    return load_robot_file(base, [*robot, *own])


def load_robot_file(path: str | Path, overrides: Sequence[str] | None = None) -> RobotConfig:
    """`load_robot_config` with refusals that show the refused value beside the field."""
    path = Path(path)
    check_overrides(overrides)
    data = _read_yaml(path, "robot configuration")
    body = data.get("robot", data)
    if isinstance(body, dict):
        try:
            RobotConfig.model_validate(apply_overrides(body, list(overrides or ())))
        except ValidationError as err:
            raise ConfigError(_format(err, str(path), "robot")) from None
        except (ValueError, IndexError, TypeError, AttributeError) as exc:
            raise ConfigError(f"--set: cannot apply {list(overrides or ())}: {exc}") from None
        return parse_robot_config(body, str(path))  # and its shape-sensing checks
    return load_robot_config(path, list(overrides or ()))


def load_service_config(path: str | Path, overrides: Sequence[str] | None = None) -> LoadedConfig:
    """Load, override and validate a service config file and its robot file."""
    path = Path(path)
    data = _read_yaml(path, "service configuration")
    service_overrides, robot_overrides = split_overrides(overrides)
    try:
        apply_overrides(data, service_overrides)
    except (ValueError, IndexError, TypeError, AttributeError) as exc:
        raise ConfigError(f"--set: cannot apply {service_overrides}: {exc}") from None
    return parse_service_config(
        data,
        base_dir=path.resolve().parent,
        source=str(path),
        robot_overrides=robot_overrides,
    )
