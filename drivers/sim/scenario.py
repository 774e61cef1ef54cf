"""Scenarios of the simulated robot: a validated YAML schema and its time profiles (SI units).

A scenario file (``configs/scenarios/*.yaml``, top-level key ``scenario:``) says what the
simulated robot does and how its sensors misbehave: capstan trajectories per segment (position
references for the robot's PD capstan controller, or torques directly), contact forces on disks,
sensor noise, packet loss and dropouts per stream, and the sensory skin's behaviour and faults.
Every field names its unit (``_s``, ``_hz``, ``_deg``, ``_n``, ``_m``, ``_nm``); unknown keys
are refused, and a validation error names the field::

    scenario = load_scenario("configs/scenarios/default.yaml")   # ScenarioError if invalid
    scenario.check_against(robot)                                # segment / disk names exist

**Time base.** Every time in a scenario is *simulation time*: seconds of physics since the run
started. The simulated robot's physics may run slower than the wall clock (robot.py); the
scenario unfolds in physics time, and so do the stream dropouts and the skin (they describe
the state a packet carries, whose timestamp is that physics time).

Profiles are pure functions of time with an analytic rate, so a position reference also gives
the controller its velocity feed-forward. The chirp is docs/model.md §13's calibration excitation:
``θ(t) = A sin(2π (f₁ t + (f₀ − f₁) t² / (2 t_f)) + φ₀)`` for ``0 ≤ t ≤ t_f``, then held.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Literal

from pydantic import Field, ValidationError, model_validator
from typing_extensions import Self

from crguard.configs import StrictFrozen, format_validation_error, read_yaml_mapping

if TYPE_CHECKING:
    from crguard.segments import Robot

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
PositiveFloat = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
Probability = Annotated[float, Field(ge=0.0, lt=1.0, allow_inf_nan=False)]

SKIN_PROXIMITY_RANGE_M = 0.655
"""Range of the skin's proximity sensor; beyond it the skin reports 'nothing in range'."""


class ScenarioError(ValueError):
    """A scenario is invalid; the message names the field and what to change."""


# -- time profiles ---------------------------------------------------------------------------
class ConstantProfile(StrictFrozen):
    """``value`` for all time (unit: the parent key's, e.g. degrees under ``angle_deg``)."""

    kind: Literal["constant"]
    value: FiniteFloat = 0.0

    def value_at(self, t_s: float) -> float:
        return self.value

    def rate_at(self, t_s: float) -> float:
        return 0.0


class RampProfile(StrictFrozen):
    """``start_value`` until ``start_s``, linear to ``end_value`` at ``end_s``, then held."""

    kind: Literal["ramp"]
    start_value: FiniteFloat = 0.0
    end_value: FiniteFloat
    start_s: NonNegFloat = 0.0
    end_s: PositiveFloat

    @model_validator(mode="after")
    def _ordered(self) -> Self:
        if self.end_s <= self.start_s:
            raise ValueError(f"end_s = {self.end_s} s must be after start_s = {self.start_s} s")
        return self

    def value_at(self, t_s: float) -> float:
        if t_s <= self.start_s:
            return self.start_value
        if t_s >= self.end_s:
            return self.end_value
        frac = (t_s - self.start_s) / (self.end_s - self.start_s)
        return self.start_value + frac * (self.end_value - self.start_value)

    def rate_at(self, t_s: float) -> float:
        if self.start_s < t_s < self.end_s:
            return (self.end_value - self.start_value) / (self.end_s - self.start_s)
        return 0.0


class SineProfile(StrictFrozen):
    """``offset + amplitude · sin(2π f (t − start_s) + phase)`` from ``start_s`` on."""

    kind: Literal["sine"]
    amplitude: FiniteFloat
    frequency_hz: PositiveFloat
    phase_deg: FiniteFloat = 0.0
    offset: FiniteFloat = 0.0
    start_s: NonNegFloat = 0.0

    def value_at(self, t_s: float) -> float:
        tt = max(0.0, t_s - self.start_s)
        arg = 2.0 * math.pi * self.frequency_hz * tt + math.radians(self.phase_deg)
        return self.offset + self.amplitude * math.sin(arg)

    def rate_at(self, t_s: float) -> float:
        if t_s < self.start_s:
            return 0.0
        w = 2.0 * math.pi * self.frequency_hz
        arg = w * (t_s - self.start_s) + math.radians(self.phase_deg)
        return self.amplitude * w * math.cos(arg)


class ChirpProfile(StrictFrozen):
    """Linear chirp (docs/model.md §13) from ``f_start_hz`` to ``f_end_hz`` over ``sweep_s``, held.

    Defaults are the calibration excitation: 0.01 → 0.25 Hz over 6 s, amplitude 360° (under
    ``angle_deg``), phase 90° (so it starts at the peak).
    """

    kind: Literal["chirp"]
    amplitude: FiniteFloat = 360.0
    f_start_hz: PositiveFloat = 0.01
    f_end_hz: PositiveFloat = 0.25
    sweep_s: PositiveFloat = 6.0
    phase_deg: FiniteFloat = 90.0
    offset: FiniteFloat = 0.0
    start_s: NonNegFloat = 0.0

    def _phase(self, tt: float) -> float:
        f1, f0, tf = self.f_start_hz, self.f_end_hz, self.sweep_s
        return 2.0 * math.pi * (f1 * tt + (f0 - f1) * tt * tt / (2.0 * tf)) + math.radians(
            self.phase_deg
        )

    def value_at(self, t_s: float) -> float:
        tt = min(max(0.0, t_s - self.start_s), self.sweep_s)
        return self.offset + self.amplitude * math.sin(self._phase(tt))

    def rate_at(self, t_s: float) -> float:
        tt = t_s - self.start_s
        if not 0.0 <= tt <= self.sweep_s:
            return 0.0
        f_inst = self.f_start_hz + (self.f_end_hz - self.f_start_hz) * tt / self.sweep_s
        return self.amplitude * 2.0 * math.pi * f_inst * math.cos(self._phase(tt))


Profile = Annotated[
    ConstantProfile | RampProfile | SineProfile | ChirpProfile, Field(discriminator="kind")
]


# -- capstans --------------------------------------------------------------------------------
class CapstanCommand(StrictFrozen):
    """What one capstan does: a position reference (degrees, tracked by the robot's PD capstan
    controller) or a torque (N·m, applied directly, clipped to the axis' torque limit)."""

    angle_deg: Profile | None = None
    torque_nm: Profile | None = None

    @model_validator(mode="after")
    def _exactly_one(self) -> Self:
        if (self.angle_deg is None) == (self.torque_nm is None):
            raise ValueError("give exactly one of angle_deg (position) or torque_nm (torque)")
        return self

    @property
    def is_position(self) -> bool:
        return self.angle_deg is not None


def _hold_zero() -> CapstanCommand:
    return CapstanCommand(angle_deg=ConstantProfile(kind="constant", value=0.0))


class Controller(StrictFrozen):
    """The robot's capstan controller: PD on capstan angle, saturated at the torque limit.

    ``τ = clip(kp (θ_ref − θ) + kd (θ̇_ref − θ̇), ±torque_limit)``. Quick stop latches the
    reference at the capstan angle measured when it arrived (hold, θ̇_ref = 0): the damping
    brings the capstan rates to zero while the robot keeps carrying its own weight.
    """

    kp_nm_per_rad: PositiveFloat = 20.0
    kd_nm_s_per_rad: NonNegFloat = 1.0
    compliance_max_displacement_m: PositiveFloat = 0.05
    """Bound on the admittance's yield along the commanded direction."""


# -- contacts --------------------------------------------------------------------------------
class Contact(StrictFrozen):
    """A force on one disk, ``[fx, fy]`` N in the local disk frame (no moment, no fz).

    kind: ``step`` jumps to the force at ``start_s`` and off at ``end_s``; ``ramp`` rises
    linearly over ``ramp_s`` from ``start_s`` (and falls over ``ramp_s`` from ``end_s``);
    ``constant`` is present for the whole run (leave start_s and end_s out).
    """

    segment: str
    disk: Annotated[int, Field(ge=1, le=16)]
    """1 = the disk nearest the segment base; the end disk is last."""
    force_n: tuple[FiniteFloat, FiniteFloat]
    kind: Literal["step", "ramp", "constant"] = "step"
    start_s: NonNegFloat = 0.0
    end_s: PositiveFloat | None = None
    ramp_s: PositiveFloat = 0.1

    @model_validator(mode="after")
    def _times(self) -> Self:
        if self.kind == "constant" and (self.start_s != 0.0 or self.end_s is not None):
            raise ValueError("a constant contact lasts the whole run: leave out start_s and end_s")
        if self.end_s is not None and self.end_s <= self.start_s:
            raise ValueError(f"end_s = {self.end_s} s must be after start_s = {self.start_s} s")
        return self

    def scale_at(self, t_s: float) -> float:
        """Fraction of ``force_n`` applied at time ``t_s`` (0…1)."""
        if self.kind == "constant":
            return 1.0
        if t_s < self.start_s:
            return 0.0
        if self.kind == "step":
            return 0.0 if self.end_s is not None and t_s >= self.end_s else 1.0
        rise = min(1.0, (t_s - self.start_s) / self.ramp_s)
        if self.end_s is not None and t_s >= self.end_s:
            return max(0.0, rise - (t_s - self.end_s) / self.ramp_s)
        return rise

    def force_at(self, t_s: float) -> tuple[float, float]:
        k = self.scale_at(t_s)
        return (k * self.force_n[0], k * self.force_n[1])


# -- sensors, streams, skin ------------------------------------------------------------------
class SensorNoise(StrictFrozen):
    """Gaussian noise (standard deviations) added before quantization to counts."""

    string_encoder_m: NonNegFloat = 1.0e-4
    """docs/robot.md: mean string-encoder error 0.1 mm."""
    motor_encoder_counts: NonNegFloat = 0.0
    motor_current_a: NonNegFloat = 0.002


class Window(StrictFrozen):
    """A time interval ``[start_s, end_s)``; ``end_s`` left out means until the run ends."""

    start_s: NonNegFloat
    end_s: PositiveFloat | None = None

    @model_validator(mode="after")
    def _ordered(self) -> Self:
        if self.end_s is not None and self.end_s <= self.start_s:
            raise ValueError(f"end_s = {self.end_s} s must be after start_s = {self.start_s} s")
        return self

    def contains(self, t_s: float) -> bool:
        return t_s >= self.start_s and (self.end_s is None or t_s < self.end_s)


class StreamFaults(StrictFrozen):
    """Loss on one stream: each packet/frame lost with ``loss_probability``; nothing sent during
    a dropout. Lost packets still consume a sequence number (the sensor sampled, the wire lost
    it), so receivers count sequence gaps."""

    loss_probability: Probability = 0.0
    dropouts: list[Window] = Field(default_factory=list)

    def dropped_at(self, t_s: float) -> bool:
        return any(w.contains(t_s) for w in self.dropouts)


class Streams(StrictFrozen):
    strings: StreamFaults = StreamFaults()
    motor: StreamFaults = StreamFaults()
    skin: StreamFaults = StreamFaults()


class SkinFault(StrictFrozen):
    """A misbehaving skin disk: ``stuck_off`` never reports contact, ``stuck_on`` always reports
    contact with ``stuck_force_n``, ``sensor_fault`` sets the frame's fault bit."""

    segment: str
    disk: Annotated[int, Field(ge=1, le=16)]
    mode: Literal["stuck_off", "stuck_on", "sensor_fault"]
    start_s: NonNegFloat = 0.0
    end_s: PositiveFloat | None = None
    stuck_force_n: NonNegFloat = 10.0

    @model_validator(mode="after")
    def _ordered(self) -> Self:
        if self.end_s is not None and self.end_s <= self.start_s:
            raise ValueError(f"end_s = {self.end_s} s must be after start_s = {self.start_s} s")
        return self

    def active_at(self, t_s: float) -> bool:
        return t_s >= self.start_s and (self.end_s is None or t_s < self.end_s)


class Skin(StrictFrozen):
    """The sensory skin on every disk: contact flag, proximity and normal force per disk.

    The skin sees the scripted contact force ``latency_s`` late; its force reading is the
    in-plane force magnitude plus noise, its contact flag that reading over
    ``contact_threshold_n``. Proximity falls linearly from ``approach_distance_m`` to 0 over the
    ``approach_s`` before a contact starts (an obstacle closing in), is 0 during contact and
    'nothing in range' otherwise.
    """

    enabled: bool = True
    rate_hz: PositiveFloat = 500.0
    """At most the sensor rate; all disks' frames go out every round(sensor rate / rate_hz)
    sensor cycles (default every 2nd: twelve frames per cycle at 1 kHz would double the CAN
    load of the motor frames for a sensor that is slower than the encoders)."""
    contact_threshold_n: NonNegFloat = 0.5
    force_noise_n: NonNegFloat = 0.1
    proximity_noise_m: NonNegFloat = 0.001
    latency_s: NonNegFloat = 0.0
    approach_s: NonNegFloat = 0.5
    approach_distance_m: Annotated[float, Field(gt=0.0, le=SKIN_PROXIMITY_RANGE_M)] = 0.3
    faults: list[SkinFault] = Field(default_factory=list)


class Sensors(StrictFrozen):
    rate_hz: Annotated[float, Field(gt=0.0, le=10000.0)] = 1000.0
    """Wall-clock rate of string packets and motor frames."""
    noise: SensorNoise = SensorNoise()


class Physics(StrictFrozen):
    """How the segment dynamics are integrated (docs/model.md §7)."""

    dt_s: Annotated[float, Field(gt=0.0, le=0.01)] = 0.001
    integrator: Literal["semi_implicit_euler", "rk4"] = "semi_implicit_euler"
    with_friction: bool = True
    gravity: bool = True
    start: Literal["equilibrium", "straight"] = "equilibrium"
    """``equilibrium``: at rest where the t = 0 commands, gravity and contacts balance;
    ``straight``: q = 0 at rest (it then sags under gravity)."""
    max_realtime_factor: PositiveFloat = 1.0
    """Physics never runs ahead of ``max_realtime_factor`` × wall time (it may lag)."""
    coupled: bool = True
    """A robot with a ``coupling`` section is one mechanism: simulate it as the coupled chain
    (the child segment's base rides on the parent's end disk, docs/model.md §12). False: every
    segment on its own fixed base (bench tests of one segment)."""


class Scenario(StrictFrozen):
    name: str = "scenario"
    description: str = ""
    duration_s: NonNegFloat = 10.0
    """Simulation time to run; 0 runs until stopped."""
    seed: int = 0
    physics: Physics = Physics()
    sensors: Sensors = Sensors()
    streams: Streams = Streams()
    skin: Skin = Skin()
    controller: Controller = Controller()
    capstans: dict[str, tuple[CapstanCommand, CapstanCommand]] = Field(default_factory=dict)
    """Per segment name, its two capstans; a segment left out holds both at 0°."""
    contacts: list[Contact] = Field(default_factory=list)
    heartbeat_timeout_s: PositiveFloat | None = None
    """Quick stop when no command arrived for this long (wall clock); None: no watchdog."""

    @model_validator(mode="after")
    def _skin_rate(self) -> Self:
        if self.skin.rate_hz > self.sensors.rate_hz:
            raise ValueError(
                f"skin.rate_hz = {self.skin.rate_hz} exceeds sensors.rate_hz = "
                f"{self.sensors.rate_hz}; the skin cannot be faster than the sensor loop"
            )
        return self

    def capstan_commands(self, segment: str) -> tuple[CapstanCommand, CapstanCommand]:
        return self.capstans.get(segment, (_hold_zero(), _hold_zero()))

    def check_against(self, robot: Robot) -> None:
        """Refuse segment names and disk numbers the robot does not have."""
        names = list(robot.segments)
        problems = []
        for seg in self.capstans:
            if seg not in robot.segments:
                problems.append(f"capstans.{seg}: no segment {seg!r}; the robot has {names}")
        placed: list[tuple[str, Sequence[Contact | SkinFault]]] = [
            ("contacts", self.contacts), ("skin.faults", self.skin.faults)]
        for kind, items in placed:
            for i, item in enumerate(items):
                seg_obj = robot.segments.get(item.segment)
                if seg_obj is None:
                    problems.append(f"{kind}.{i}.segment: no segment {item.segment!r}; the "
                                    f"robot has {names}")
                    continue
                n_disks = len(seg_obj.config.disks)
                if item.disk > n_disks:
                    problems.append(f"{kind}.{i}.disk: {item.disk} but segment {item.segment!r} "
                                    f"has disks 1…{n_disks}")
        if problems:
            raise ScenarioError(f"scenario {self.name!r} does not fit robot "
                                f"{robot.config.name!r}:\n  " + "\n  ".join(problems))


def parse_scenario(data: Any, source: str = "") -> Scenario:
    """Validate a scenario mapping (with or without the top-level ``scenario:`` key)."""
    if isinstance(data, dict) and set(data) == {"scenario"}:
        data = data["scenario"]
    if not isinstance(data, dict):
        raise ScenarioError(f"scenario {source}: expected a mapping at the top level")
    try:
        return Scenario.model_validate(data)
    except ValidationError as err:
        raise ScenarioError(format_validation_error(err, source, "scenario")) from None


def load_scenario(path: str | Path) -> Scenario:
    """Load and validate a scenario YAML file; `ScenarioError` names the file and field."""
    return parse_scenario(read_yaml_mapping(path, "scenario file", ScenarioError), str(path))
