"""The service's top-level configuration: robot file, loop, wiring, drivers, estimators, policy.

One YAML file (`configs/service/*.yaml`) describes a deployment; its sections are the models of
`crguard.supervisor.config_sections` and the supervisor's settings (`PolicySettings`,
`ApiSettings`, `RecordingSettings`, `EventLogSettings`).

`load_service_config(path, overrides)` reads the file, applies `--set dotted.key=value`
overrides (values parsed as YAML; keys starting with `robot.` override the robot file instead),
validates the result, loads and validates the robot file it names and checks the two against
each other. Every refusal is a `ConfigError` whose message names the field and the fix.

The estimators' sample period is not configured separately: it is `1 / loop.rate_hz`, and the
estimator sections are validated at that period (a GMO gain too high for the rate is refused
at load, not at run time).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from crguard.configs import ConfigError, Strict, format_validation_error, read_yaml_mapping
from crguard.configs.overrides import (
    ROBOT_OVERRIDE_PREFIX,
    apply_overrides,
    check_overrides,
    split_overrides,
)
from crguard.estimators.config import EstimatorConfig
from crguard.estimators.registry import available_estimators
from crguard.segments.config import RobotConfig, load_robot_config, parse_robot_config
from crguard.supervisor.config_sections import (
    BUILT_IN_ESTIMATOR_SECTIONS,
    CommandSettings,
    ComplianceSettings,
    EstimatorSettings,
    LoopSettings,
    ModelSettings,
    RobotIOSettings,
    SegmentWiring,
    SensorSettings,
    SimSettings,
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
    "ModelSettings",
    "RobotIOSettings",
    "SegmentWiring",
    "SensorSettings",
    "ServiceConfig",
    "SimSettings",
    "check_overrides",
    "config_kind",
    "load_robot_file",
    "load_service_config",
    "parse_service_config",
    "split_overrides",
]

#: The typed estimator sections; those in use are validated at the loop's period at load.
BUILT_IN_SECTIONS = (*BUILT_IN_ESTIMATOR_SECTIONS, "state_estimator")


class ServiceConfig(Strict):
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
        floors = est.thresholds.residual_noise  # by segment: every watched one needs its own
        if isinstance(floors, dict) and not set(self.segments) <= set(floors):
            raise ValueError(
                f"estimators.thresholds.residual_noise gives floors for segments "
                f"{sorted(floors)}, the config watches {sorted(self.segments)}: give one entry "
                "per watched segment, or one value (or one per coordinate) for all")
        # (an unregistered name is refused after validation, naming the registry)
        registered = available_estimators()
        other = sorted(n for n, seg in self.segments.items()
                       if seg.estimator != "gmo" and seg.estimator in registered)
        if est.wrench.force_lead and other:
            raise ValueError(
                f"estimators.wrench.force_lead takes out the GMO's lag (1/K_o and its residual "
                f"filter); segments {other} run another estimator: set their estimator: gmo or "
                "force_lead: false (with level_lead: false)")
        if est.wrench.level_lead and self.policy.unit == "ratio":
            raise ValueError("estimators.wrench.level_lead reads a force level (N); policy.unit "
                             "is 'ratio': set policy.unit: N or level_lead: false")
        # The estimators run at the loop's rate: the sections in use are validated at that
        # period (an unused one's gain need not suit this rate).
        in_use = {seg.estimator for seg in self.segments.values()} | {"state_estimator"}
        updates: dict[str, Any] = {}
        for field in BUILT_IN_SECTIONS:
            cfg = getattr(est, field)
            if cfg is not None and field in in_use:
                updates[field] = self._at_loop_period(cfg, f"estimators.{field}")
        self.estimators = est.model_copy(update=updates)
        return self

    def _at_loop_period(self, config: EstimatorConfig | Mapping[str, Any] | None, where: str
                        ) -> EstimatorConfig | dict[str, Any]:
        """``config`` with ``dt_s = 1 / loop.rate_hz``: a model re-validated at that period (a
        gain too high for the rate is refused naming the section; one already at it is
        returned as it is), a plugin's mapping with ``dt_s`` set (its own model validates it
        at build). The one place a period is bound."""
        dt = self.loop.period_s
        if config is None or isinstance(config, Mapping):
            return {**(config or {}), "dt_s": dt}
        if config.dt_s == dt:
            return config
        try:
            return type(config).model_validate({**config.model_dump(), "dt_s": dt})
        except ValidationError as exc:
            msgs = "; ".join(e["msg"] for e in exc.errors())
            raise ValueError(f"{where} at loop.rate_hz = {self.loop.rate_hz:g} "
                             f"(dt_s = {dt:g} s): {msgs}") from None

    def estimator_config(self, name: str) -> EstimatorConfig | Mapping[str, Any]:
        """The config estimator ``name`` is built with, at the loop's sample period."""
        return self._at_loop_period(self.estimators.config_for(name), f"estimators.{name}")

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
        raise ConfigError(format_validation_error(err, source)) from None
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
        # the loaded robot with the model's node count (ModelSettings bounds it as the robot
        # file's own field is bounded; nothing else in a segment depends on it)
        n_nodes = cfg.model.n_nodes
        model_robot = robot.model_copy(update={"segments": {
            name: seg.model_copy(update={"n_nodes": n_nodes})
            for name, seg in robot.segments.items()}})
    return LoadedConfig(
        service=cfg,
        robot=robot,
        source=None if not source else Path(source),
        robot_overrides=tuple(robot_overrides),
        model_robot=model_robot,
    )


ConfigKind = Literal["service", "robot", "scenario", "overlay"]


def config_kind(path: str | Path) -> ConfigKind:
    """Whether `path` is a service config (has `robot_file`), a robot description (`robot:`),
    a simulated-robot scenario (`scenario:`) or an overlay (`overlay:`, as `crguard calibrate`
    writes) to apply on top of one of the first two."""
    data = read_yaml_mapping(Path(path), "configuration")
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
    data = read_yaml_mapping(Path(path), "overlay")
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
    data = read_yaml_mapping(path, "robot configuration")
    body = data.get("robot", data)
    if isinstance(body, dict):
        try:
            RobotConfig.model_validate(apply_overrides(body, list(overrides or ())))
        except ValidationError as err:
            raise ConfigError(format_validation_error(err, str(path), "robot")) from None
        except (ValueError, IndexError, TypeError, AttributeError) as exc:
            raise ConfigError(f"--set: cannot apply {list(overrides or ())}: {exc}") from None
        return parse_robot_config(body, str(path))  # and its shape-sensing checks
    return load_robot_config(path, list(overrides or ()))


def load_service_config(path: str | Path, overrides: Sequence[str] | None = None) -> LoadedConfig:
    """Load, override and validate a service config file and its robot file."""
    path = Path(path)
    data = read_yaml_mapping(path, "service configuration")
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
