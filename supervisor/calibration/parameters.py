"""The robot-file parameters a calibration may fit, and the overlay that carries the result.

Each :class:`Parameter` names one number of the robot file (its path under ``robot:``), its
SI unit, its value in the file (the reference) and the bounds of the fit. The fit works on the
ratio ``value / reference`` (dimensionless, 1 at the file's value); absolute values are written
to the overlay. ``disk_mass`` is a ratio applied to every disk of the segment (their relative
masses are kept).

Names, per segment (``--params EI_x,EI_y,mu``):

========== ============================================ ====== ================
name        robot-file field                             unit   bounds (ratio)
========== ============================================ ====== ================
EI_x        ``backbone.bending_stiffness_nm2[0]``        N·m²   0.25 … 4
EI_y        ``backbone.bending_stiffness_nm2[1]``        N·m²   0.25 … 4
mu          both capstans' ``tendons.friction_mu``       –      μ in 0.001 … 0.8
mu1, mu2    one capstan's ``tendons.friction_mu[k]``     –      μ in 0.001 … 0.8
pretension  ``tendons.pretension_n``                     N      0.25 … 4
disk_mass   every ``disks[i].mass_kg``, one ratio        kg     0.5 … 2
lumped_mass ``coupling.actuation_unit.mass_kg`` (parent) kg    0.5 … 2
========== ============================================ ====== ================
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from crguard.configs import ConfigError
from crguard.segments.config import RobotConfig

MU_BOUNDS = (0.001, 0.8)  # a Coulomb μ of PTFE-like bushings is well inside (docs/robot.md: 0.10)


@dataclass(frozen=True)
class Parameter:
    """One fitted number: ``path`` under the robot mapping (keys and list indices)."""

    name: str
    path: tuple[str | int, ...]
    unit: str
    reference: float
    lower: float  # ratio bounds
    upper: float
    every_disk: bool = False  # the ratio scales every disk mass of the segment

    def value(self, ratio: float) -> float:
        """The value written to the overlay for a ratio (disk_mass: the ratio itself)."""
        return ratio if self.every_disk else ratio * self.reference


def _segment(cfg: RobotConfig, segment: str) -> Any:
    if segment not in cfg.segments:
        raise ConfigError(f"--segment {segment}: no such segment; the robot has "
                          f"{list(cfg.segments)}")
    return cfg.segments[segment]


def parse_parameters(spec: str, cfg: RobotConfig, segment: str) -> list[Parameter]:
    """The parameters named in ``spec`` (comma-separated) for ``segment``, refused with the
    list of known names when one is unknown, repeated or not applicable."""
    seg = _segment(cfg, segment)
    base: tuple[str | int, ...] = ("segments", segment)
    known = ("EI_x", "EI_y", "mu", "mu1", "mu2", "pretension", "disk_mass", "lumped_mass")
    out: list[Parameter] = []
    for raw in (x.strip() for x in spec.split(",")):
        if not raw:
            continue
        if raw in ("EI_x", "EI_y"):
            k = 0 if raw == "EI_x" else 1
            ref = float(seg.backbone.bending_stiffness_nm2[k])
            out.append(Parameter(f"{segment}.{raw}", (*base, "backbone",
                                                      "bending_stiffness_nm2", k),
                                 "N·m²", ref, 0.25, 4.0))
        elif raw in ("mu", "mu1", "mu2"):
            for k in ((0, 1) if raw == "mu" else (int(raw[-1]) - 1,)):
                ref = float(seg.tendons.friction_mu[k])
                if ref <= 0:
                    raise ConfigError(f"--params {raw}: the robot file's friction_mu[{k}] of "
                                      f"{segment} is {ref}; give it a positive starting value")
                out.append(Parameter(f"{segment}.mu{k + 1}", (*base, "tendons", "friction_mu",
                                                               k),
                                     "", ref, MU_BOUNDS[0] / ref, MU_BOUNDS[1] / ref))
        elif raw == "pretension":
            ref = float(seg.tendons.pretension_n)
            out.append(Parameter(f"{segment}.pretension", (*base, "tendons", "pretension_n"),
                                 "N", ref, 0.25, 4.0))
        elif raw == "disk_mass":
            out.append(Parameter(f"{segment}.disk_mass", (*base, "disks"), "ratio", 1.0, 0.5,
                                 2.0, every_disk=True))
        elif raw == "lumped_mass":
            if cfg.coupling is None or segment != cfg.coupling.parent:
                raise ConfigError("--params lumped_mass: the lumped child mass is fitted on the "
                                  "parent (proximal) segment of a coupled robot")
            ref = float(cfg.coupling.actuation_unit.mass_kg)
            out.append(Parameter("coupling.lumped_mass", ("coupling", "actuation_unit",
                                                          "mass_kg"), "kg", ref, 0.5, 2.0))
        else:
            raise ConfigError(f"--params {raw}: not a parameter a calibration fits; known: "
                              f"{', '.join(known)}")
    names = [p.name for p in out]
    if not out:
        raise ConfigError(f"--params: name at least one of {', '.join(known)}")
    if len(set(names)) != len(names):
        raise ConfigError(f"--params {spec}: a parameter is named twice ({names})")
    return out


def _set(data: dict[str, Any], p: Parameter, ratio: float) -> None:
    node: Any = data
    for key in p.path[:-1]:
        node = node[key]
    last = p.path[-1]
    if p.every_disk:
        for disk in node[last]:
            disk["mass_kg"] *= ratio
    else:
        node[last] = p.reference * ratio


def configure(cfg: RobotConfig, params: Sequence[Parameter],
              ratios: Sequence[float] | np.ndarray) -> RobotConfig:
    """``cfg`` with each parameter at ``reference × ratio`` (validated as a robot file)."""
    data = cfg.model_dump(mode="json")  # lists, not tuples: assignable
    for p, r in zip(params, ratios, strict=True):
        _set(data, p, float(r))
    return RobotConfig.model_validate(data)


def overlay(cfg: RobotConfig, params: Sequence[Parameter],
            ratios: Sequence[float] | np.ndarray) -> dict[str, Any]:
    """The ``robot:`` mapping of an overlay: each fitted field with its new value (short lists
    whole, as the file writes them; disks by index)."""
    fitted = configure(cfg, params, ratios).model_dump(mode="json")
    out: dict[str, Any] = {}
    for p in params:
        path = p.path[:-1] if isinstance(p.path[-1], int) else p.path
        src: Any = fitted
        dst: Any = out
        for key in path[:-1]:
            src = src[key]
            dst = dst.setdefault(key, {})
        value = src[path[-1]]
        if p.every_disk:  # by index, so an override keeps each disk's other fields
            value = {i: {"mass_kg": d["mass_kg"]} for i, d in enumerate(value)}
        dst[path[-1]] = value
    return out
