"""Robot description schema: one pydantic model per physical part, SI units in every field name.

A robot file (``configs/robots/*.yaml``) describes the mounting, gravity and each segment
(backbone, disks, tendons, capstans, actuation chain, string encoders). Loading refuses unsafe
or inconsistent values with a message that names the field and the fix. Sources of the reference
numbers are in the YAML comments (docs/model.md, docs/robot.md).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import Field, ValidationError, field_validator, model_validator

from crguard.configs import (
    ConfigError,
    StrictFrozen,
    format_validation_error,
    read_yaml_mapping,
)
from crguard.configs.overrides import apply_overrides

PositiveFloat = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]
FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]

#: Shape-sensing systems worse conditioned than this are refused at load (the readings' noise
#: would be amplified by more than this factor into the modal coefficients).
MAX_SENSING_CONDITION = 1.0e4


class Mounting(StrictFrozen):
    """Pose of a segment base in the world frame."""

    position_m: tuple[FiniteFloat, FiniteFloat, FiniteFloat] = (0.0, 0.0, 0.0)
    #: roll-pitch-yaw (x, then y, then z, fixed axes), degrees. Default: pitch 90° puts base z
    #: along world x (a horizontal segment).
    rotation_rpy_deg: tuple[FiniteFloat, FiniteFloat, FiniteFloat] = (0.0, 90.0, 0.0)

    def rotation_matrix(self) -> np.ndarray:
        r, p, y = (math.radians(a) for a in self.rotation_rpy_deg)
        cr, sr = math.cos(r), math.sin(r)
        cp, sp = math.cos(p), math.sin(p)
        cy, sy = math.cos(y), math.sin(y)
        rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
        ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
        rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
        return rz @ ry @ rx


class Backbone(StrictFrozen):
    """Central NiTi rod (plus bellows stiffness)."""

    bending_stiffness_nm2: tuple[PositiveFloat, PositiveFloat] = Field(
        description="EI about local x and y, N·m²"
    )
    mass_per_length_kg_per_m: NonNegFloat = Field(description="ρA of the rod, kg/m")
    #: ρI (density × area moment), kg·m; defaults to the solid-rod value from ρA and diameter.
    rotational_inertia_per_length_kg_m: NonNegFloat | None = None
    diameter_m: PositiveFloat = 0.006
    max_strain: float = Field(
        default=0.08, gt=0.0, le=0.2,
        description="largest bending strain the rod takes without lasting damage (superelastic "
        "NiTi recovers 6-8 %): a shape reading whose curvature anywhere means more strain, "
        "|κ| > 2·max_strain/diameter_m, is a faulty sensor, not a bend (SENSOR_IMPLAUSIBLE)")


class Disk(StrictFrozen):
    """A spacer disk or the end disk, rigidly attached to the backbone at ``s_m``."""

    s_m: PositiveFloat
    mass_kg: NonNegFloat
    radius_m: PositiveFloat
    #: principal inertia about the disk frame axes, kg·m²; default: thin disk of that radius.
    inertia_kgm2: tuple[NonNegFloat, NonNegFloat, NonNegFloat] | None = None
    com_offset_m: tuple[FiniteFloat, FiniteFloat, FiniteFloat] = (0.0, 0.0, 0.0)
    skin: bool = Field(True, description="covered by a sensory-skin module")

    def principal_inertia(self) -> tuple[float, float, float]:
        if self.inertia_kgm2 is not None:
            return self.inertia_kgm2
        ixy = 0.25 * self.mass_kg * self.radius_m**2
        return (ixy, ixy, 2.0 * ixy)


class Tendons(StrictFrozen):
    """Two capstans, each driving one fixed-length wire loop (docs/model.md §3)."""

    pitch_radius_m: PositiveFloat
    #: angle of side A of each capstan's loop in the cross-section, degrees (side B is +180°)
    loop_angles_deg: tuple[FiniteFloat, FiniteFloat] = (90.0, 180.0)
    legs_per_side: Annotated[int, Field(ge=1, le=8)] = 2
    capstan_radius_m: PositiveFloat
    pretension_n: PositiveFloat
    friction_mu: tuple[NonNegFloat, NonNegFloat] = (0.1, 0.1)
    friction_v_eps_m_per_s: PositiveFloat = 1.0e-3

    @field_validator("friction_mu")
    @classmethod
    def _mu_below_one(cls, v: tuple[float, float]) -> tuple[float, float]:
        if any(m >= 1.0 for m in v):
            raise ValueError("friction coefficients must be < 1 (the closed form needs |μ| < 1)")
        return v


class Actuation(StrictFrozen):
    """Per-axis drive train, motor to capstan (docs/model.md §4); inertias at each part's shaft."""

    motor_rotor_inertia_kgm2: NonNegFloat
    gearhead_inertia_kgm2: NonNegFloat
    gearhead_ratio: PositiveFloat
    pinion_inertia_kgm2: NonNegFloat
    gear_inertia_kgm2: NonNegFloat
    pinion_gear_ratio: PositiveFloat
    capstan_inertia_kgm2: NonNegFloat
    torque_constant_nm_per_a: PositiveFloat
    efficiency: Annotated[float, Field(gt=0.0, le=1.0)]
    encoder_counts_per_motor_rev: Annotated[int, Field(gt=0)]
    torque_limit_nm: PositiveFloat

    def capstan_inertia(self) -> float:
        """Reflected inertia seen at the capstan, kg·m²."""
        rg, rp = self.gearhead_ratio, self.pinion_gear_ratio
        return (
            (self.motor_rotor_inertia_kgm2 + self.gearhead_inertia_kgm2) * rg**2 * rp**2
            + self.pinion_inertia_kgm2 * rp**2
            + self.gear_inertia_kgm2
            + self.capstan_inertia_kgm2
        )


class StringEncoder(StrictFrozen):
    """A string from a spacer disk to the end disk at (angle, radius) of the cross-section."""

    from_disk: Annotated[int, Field(ge=1)] = Field(description="disk number, 1 = nearest the base")
    angle_deg: FiniteFloat
    radius_m: PositiveFloat
    metres_per_count: PositiveFloat = 2.0 * math.pi * 0.005 / 4096


class SegmentConfig(StrictFrozen):
    """One continuum segment."""

    length_m: PositiveFloat
    n_modes: Annotated[int, Field(ge=1, le=8)] = 3
    #: integration intervals along the backbone (disk locations are added as extra nodes)
    n_nodes: Annotated[int, Field(ge=4, le=512)] = 24
    backbone: Backbone
    disks: list[Disk]
    tendons: Tendons
    actuation: Actuation
    string_encoders: list[StringEncoder]
    #: optional linear damping, N·m·s per unit modal rate (diagonal), default none (paper)
    damping: NonNegFloat = 0.0
    mounting: Mounting = Mounting()

    @model_validator(mode="after")
    def _check_geometry(self) -> SegmentConfig:
        if not self.disks:
            raise ValueError("disks: at least the end disk is required (add one at s_m = length_m)")
        prev = 0.0
        for i, d in enumerate(self.disks):
            if d.s_m > self.length_m + 1e-12:
                raise ValueError(
                    f"disks[{i}].s_m = {d.s_m} m lies beyond the segment length_m = "
                    f"{self.length_m} m; move the disk onto the segment"
                )
            if d.s_m <= prev:
                raise ValueError(
                    f"disks[{i}].s_m = {d.s_m} m is not after the previous disk ({prev} m); "
                    "list disks from base to tip, each at a distinct arc length"
                )
            prev = d.s_m
        if abs(self.disks[-1].s_m - self.length_m) > 1e-9:
            raise ValueError(
                f"disks[-1].s_m = {self.disks[-1].s_m} m: the last disk is the end disk and must "
                f"sit at length_m = {self.length_m} m"
            )
        for k, enc in enumerate(self.string_encoders):
            if enc.from_disk >= len(self.disks):
                raise ValueError(
                    f"string_encoders[{k}].from_disk = {enc.from_disk}: strings run from a spacer "
                    f"disk (1…{len(self.disks) - 1}) to the end disk"
                )
        return self


class Elbow(StrictFrozen):
    """Motor between proximal end disk and distal base (docs/model.md §12)."""

    #: rotation axis in the proximal end-disk frame (docs/robot.md: its z, a choice)
    axis: tuple[FiniteFloat, FiniteFloat, FiniteFloat] = (0.0, 0.0, 1.0)
    actuated: bool = False
    rotor_inertia_kgm2: NonNegFloat = 2.0e-3
    #: offset from proximal end disk to distal base along the axis, m
    offset_m: NonNegFloat = 0.0


class LumpedBody(StrictFrozen):
    """The distal segment + its actuation unit + elbow motor lumped into the proximal end disk."""

    mass_kg: NonNegFloat
    com_offset_m: tuple[FiniteFloat, FiniteFloat, FiniteFloat]
    inertia_kgm2: tuple[NonNegFloat, NonNegFloat, NonNegFloat]


class Coupling(StrictFrozen):
    """How the distal segment sits on the proximal one."""

    parent: str = "proximal"
    child: str = "distal"
    elbow: Elbow = Elbow()
    lumped_child: LumpedBody
    #: the distal actuation unit + elbow motor alone, on the proximal end disk (coupled chain,
    #: where the distal segment itself is modelled); reference values make the lumped totals
    #: of docs/robot.md (2.6 kg, centre of mass 0.16 m beyond the end disk) come out
    actuation_unit: LumpedBody = LumpedBody(mass_kg=1.142, com_offset_m=(0.0, 0.0, 0.104),
                                            inertia_kgm2=(2.0e-3, 2.0e-3, 2.0e-3))
    #: axes, in the proximal end-disk frame, of the reaction moments of the child's capstan
    #: motors (one per capstan) and of the elbow motor
    child_motor_axes: tuple[
        tuple[FiniteFloat, FiniteFloat, FiniteFloat], tuple[FiniteFloat, FiniteFloat, FiniteFloat]
    ] = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0))
    #: whether the per-segment parent model adds those motors' reaction moments at its end
    #: disk (docs/model.md §12, as the paper did). False for the reference robot: the child's motors
    #: sit in its actuation unit, part of the lumped body, and their capstan angles are
    #: measured against it, so the reaction is internal (the coupled chain, which is exact,
    #: has no such term; a static check against it: 0.0003 N·m² parent residual without the
    #: term, 0.042 with it). True where the child's motors push against the parent otherwise.
    motor_reaction_on_parent: bool = False


class RobotConfig(StrictFrozen):
    name: str = "robot"
    gravity_world_m_per_s2: tuple[FiniteFloat, FiniteFloat, FiniteFloat] = (0.0, 0.0, -9.81)
    segments: dict[str, SegmentConfig]
    coupling: Coupling | None = None
    dtype: Literal["float64", "float32"] = "float64"

    @model_validator(mode="after")
    def _check_coupling(self) -> RobotConfig:
        if self.coupling is not None:
            for role in ("parent", "child"):
                name = getattr(self.coupling, role)
                if name not in self.segments:
                    raise ValueError(
                        f"coupling.{role} = {name!r} names no segment; choose one of "
                        f"{sorted(self.segments)}"
                    )
        return self


def parse_robot_config(data: dict[str, Any], source: str = "") -> RobotConfig:
    """Validate a robot description, including the shape-sensing rank/conditioning check."""
    try:
        cfg = RobotConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(format_validation_error(err, source, "robot")) from None
    from .sensing import sensing_matrix  # local: sensing imports this module's types

    for name, seg in cfg.segments.items():
        a = sensing_matrix(seg)
        sv = np.linalg.svd(a, compute_uv=False)
        n = 2 * seg.n_modes
        if a.shape[0] < n or sv[-1] <= 1e-12 * sv[0]:
            raise ConfigError(
                f"invalid robot configuration {source}:\n  segments.{name}.string_encoders: "
                f"the shape-sensing matrix ({a.shape[0]} rows: strings + capstan angles) has "
                f"rank < {n} = 2·n_modes; add string encoders from other disks or angles, "
                "or reduce n_modes"
            )
        cond = float(sv[0] / sv[-1])
        if cond > MAX_SENSING_CONDITION:
            raise ConfigError(
                f"invalid robot configuration {source}:\n  segments.{name}.string_encoders: "
                f"the shape-sensing matrix has condition number {cond:.3g} > "
                f"{MAX_SENSING_CONDITION:g}; spread the encoders over more distinct disks and "
                "angles"
            )
    return cfg


def load_robot_config(path: str | Path, overrides: list[str] | None = None) -> RobotConfig:
    """Read, override and validate robot file ``path`` (``robot:`` at the top is optional)."""
    data = read_yaml_mapping(path, "robot configuration")
    data = data.get("robot", data)
    apply_overrides(data, overrides)
    return parse_robot_config(data, str(path))
