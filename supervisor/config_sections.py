"""The sections of the service configuration: loop, segment wiring, robot I/O, sensors,
commands, estimators, the service's model, the simulated robot.

Units are in the field names (`_hz`, `_s`, `_m`, `_n`) or stated in the description. Sections
reuse the models of the rooms that own them: the drivers' pydantic configs
(`UdpStringEncoderConfig`, `CanMotorConfig`, ...) and the estimators' (`GmoConfig`,
`ThresholdConfig`, ...). `crguard.supervisor.config` assembles them into `ServiceConfig`.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import ConfigDict, Field, model_validator

from crguard.configs import Strict
from crguard.drivers.can_motor import CanMotorConfig
from crguard.drivers.can_skin import CanSkinConfig
from crguard.drivers.commands import CanCommandConfig, UdpCommandConfig
from crguard.drivers.udp_strings import UdpStringEncoderConfig
from crguard.estimators.config import (
    EstimatorConfig,
    GmoConfig,
    JfdConfig,
    SkinFusionConfig,
    StateEstimatorConfig,
    ThresholdConfig,
    VelocityConfig,
    WrenchConfig,
)
from crguard.estimators.registry import available_estimators

__all__ = [
    "CommandSettings",
    "ComplianceSettings",
    "EstimatorSettings",
    "LoopSettings",
    "ModelSettings",
    "RobotIOSettings",
    "SegmentWiring",
    "SensorSettings",
    "SimSettings",
]

PositiveFloat = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]


class LoopSettings(Strict):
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
        "worst cycle a loaded machine shows (docs/performance.md)",
    )
    freeze_gc: bool = Field(
        default=True,
        description="after start-up, freeze every live object out of the cyclic garbage "
        "collector (gc.freeze; crguard.configs.realtime): a full collection of the built "
        "service's heap takes long enough for the watchdog to stop the robot for a stalled "
        "loop; frozen, it visits only objects made since",
    )
    keep_heap: bool = Field(
        default=True,
        description="keep freed heap memory in the process (glibc mallopt: no trimming, no "
        "mmap): the compiled model's per-call pool then never faults its pages in again "
        "(crguard.configs.realtime)",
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


class SegmentWiring(Strict):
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


class RobotIOSettings(Strict):
    """Which hardware interface plugin talks to the robot (crguard.drivers.robot_io)."""

    plugin: str = Field(
        default="can_udp",
        description="robot I/O registry name (entry-point group crguard.robot_io); can_udp: "
        "the reference robot's UDP string encoders and CAN motor bus and skin")
    options: dict[str, Any] = Field(
        default_factory=dict,
        description="the plugin's own settings, validated by the plugin (can_udp takes none: "
        "it reads segments.<name>, sensors and commands)")


class SensorSettings(Strict):
    """Shared sensor buses."""

    motors: CanMotorConfig = Field(default_factory=CanMotorConfig)
    skin: CanSkinConfig | None = None


class ComplianceSettings(Strict):
    """Admittance commanded when the reaction is compliance (`M a + D v + K x = f`)."""

    virtual_mass_kg: NonNegFloat = 2.0
    damping_ns_per_m: NonNegFloat = 40.0
    stiffness_n_per_m: NonNegFloat = 0.0


class CommandSettings(Strict):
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


#: Keys of `estimators:` that are shared settings, not one estimator's section.
SHARED_ESTIMATOR_SECTIONS = ("state_estimator", "thresholds", "wrench", "coupling")
#: The built-in estimators' sections, typed in `EstimatorSettings`.
BUILT_IN_ESTIMATOR_SECTIONS = ("gmo", "jfd", "skin_fusion")


class EstimatorSettings(Strict):
    """Settings of the estimators, one shape for all: each estimator's section sits under its
    registry name (`gmo`, `jfd`, `skin_fusion`, or a plugin's name) beside the shared sections
    (`state_estimator`, `thresholds`, `wrench`, `coupling`). The built-ins' sections are typed
    here; a plugin's is a mapping validated by its own config model when the service is built.
    `dt_s` in each is bound to 1 / loop.rate_hz (`ServiceConfig.estimator_config`)."""

    model_config = ConfigDict(extra="allow")  # plugin sections, checked by _plugin_sections

    gmo: GmoConfig = Field(
        default_factory=lambda: GmoConfig(velocity=VelocityConfig(source="kalman")),
        description="velocity.source kalman (default): the service's state estimator on the "
        "string and motor encoders, sharing the observer's model call",
    )
    jfd: JfdConfig = Field(default_factory=JfdConfig)
    skin_fusion: SkinFusionConfig = Field(
        default_factory=SkinFusionConfig,
        description="the GMO's settings plus the skin's and the residual's noise and contact "
        "levels (a segment with `estimator: skin_fusion`)",
    )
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
        "parent's residual, and a parent residual that fits best as a load on the child's disks "
        "read as the child's (one contact at a time across the pair); independent treats "
        "every segment as on a fixed base (bench setups only: on a coupled robot the parent "
        "reports the child's weight as a contact)",
    )

    @model_validator(mode="after")
    def _plugin_sections(self) -> EstimatorSettings:
        extra = self.model_extra or {}
        if not extra:
            return self
        known = available_estimators()
        for name, section in extra.items():
            if name not in known:
                raise ValueError(
                    f"no estimator registered as {name!r} (registered: "
                    f"{', '.join(sorted(known))}; shared sections: "
                    f"{', '.join(SHARED_ESTIMATOR_SECTIONS)}); check its spelling")
            if not isinstance(section, Mapping):
                raise ValueError(f"{name}: expected a mapping of the estimator's settings, "
                                 f"got {type(section).__name__}")
        return self

    def config_for(self, name: str) -> EstimatorConfig | Mapping[str, Any] | None:
        """The section estimator `name` is built with: a built-in's model, a plugin's mapping
        (validated by the plugin), or None (the plugin's defaults)."""
        if name in BUILT_IN_ESTIMATOR_SECTIONS:
            section: EstimatorConfig = getattr(self, name)
            return section
        return (self.model_extra or {}).get(name)


class ModelSettings(Strict):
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


class SimSettings(Strict):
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
