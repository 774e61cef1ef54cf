"""The calibration excitation (docs/model.md §13): a linear chirp on both capstans of one segment.

``θ(t) = θ_max sin(2π (f₁ t + (f₀ − f₁) t²/(2 t_f)) + φ₀)`` for ``0 ≤ t ≤ t_f``, then held;
defaults ``f₁ = 0.01 Hz → f₀ = 0.25 Hz`` over ``t_f = 6 s``, ``θ_max = 360°``, ``φ₀ = 90°`` on
the first capstan and 0° on the second (a quarter period behind, so the segment bends in both
planes), every other segment holding at 0°. The curve is the simulated robot's
:class:`~crguard.drivers.sim.scenario.ChirpProfile`, so the trajectory written for a robot's
own motion controller and the scenario written for the simulated robot are the same command.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from crguard.configs import read_yaml_mapping, shipped
from crguard.drivers.sim.scenario import ChirpProfile, Scenario, ScenarioError, parse_scenario

#: the shipped chirp scenario, whose physics, sensors and controller a written scenario keeps
CHIRP_SCENARIO = "scenarios/chirp.yaml"


@dataclass(frozen=True)
class ChirpSpec:
    """The chirp's parameters (Hz, s, degrees); ``hold_s`` of rest after the sweep."""

    f_start_hz: float = 0.01
    f_end_hz: float = 0.25
    sweep_s: float = 6.0
    amplitude_deg: float = 360.0
    phases_deg: tuple[float, float] = (90.0, 0.0)
    hold_s: float = 0.5

    def __post_init__(self) -> None:
        for name in ("f_start_hz", "f_end_hz", "sweep_s", "amplitude_deg"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"chirp {name} must be a positive number, got {v}")
        if not (math.isfinite(self.hold_s) and self.hold_s >= 0):
            raise ValueError(f"chirp hold_s must be ≥ 0, got {self.hold_s}")
        if len(self.phases_deg) != 2:
            raise ValueError("chirp phases_deg: one phase per capstan (two)")

    @property
    def duration_s(self) -> float:
        return self.sweep_s + self.hold_s

    def profiles(self) -> list[ChirpProfile]:
        """One profile per capstan (degrees)."""
        return [ChirpProfile(kind="chirp", amplitude=self.amplitude_deg,
                             f_start_hz=self.f_start_hz, f_end_hz=self.f_end_hz,
                             sweep_s=self.sweep_s, phase_deg=phase)
                for phase in self.phases_deg]


def trajectory(spec: ChirpSpec, segments: Sequence[str], segment: str, rate_hz: float
               ) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Sample times (s) and, per capstan of every segment, the angle (``<seg>.theta<k>``, rad)
    and rate (``<seg>.theta<k>_rate``, rad/s) at ``rate_hz``; only ``segment`` moves."""
    if segment not in segments:
        raise ValueError(f"no segment {segment!r}; the robot has {list(segments)}")
    if not (math.isfinite(rate_hz) and rate_hz > 0):
        raise ValueError(f"rate_hz must be positive, got {rate_hz}")
    t = np.arange(int(math.floor(spec.duration_s * rate_hz)) + 1) / rate_hz
    cols: dict[str, np.ndarray] = {}
    profiles = spec.profiles()
    for name in segments:
        for k in range(2):
            angle = np.zeros_like(t)
            rate = np.zeros_like(t)
            if name == segment:
                angle = np.radians([profiles[k].value_at(float(x)) for x in t])
                rate = np.radians([profiles[k].rate_at(float(x)) for x in t])
            cols[f"{name}.theta{k}"] = angle
            cols[f"{name}.theta{k}_rate"] = rate
    return t, cols


def write_csv(path: Path, t: np.ndarray, cols: dict[str, np.ndarray]) -> None:
    """``t`` then the columns, full precision (``repr`` of each float)."""
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t", *cols])
        for i in range(len(t)):
            w.writerow([repr(float(t[i])), *(repr(float(c[i])) for c in cols.values())])


def scenario(spec: ChirpSpec, segment: str, base: Path | None = None) -> Scenario:
    """The chirp on ``segment`` as a scenario for the simulated robot: the shipped chirp
    scenario's physics, sensors and controller (or ``base``'s), its capstans replaced."""
    data = read_yaml_mapping(base or shipped(CHIRP_SCENARIO), "scenario file", ScenarioError)
    body: dict[str, Any] = data.get("scenario", data)
    body["name"] = f"chirp-{segment}"
    body["description"] = (f"{segment} calibration chirp {spec.f_start_hz:g} -> "
                           f"{spec.f_end_hz:g} Hz over {spec.sweep_s:g} s, "
                           f"{spec.amplitude_deg:g} deg, no contact")
    body["duration_s"] = spec.duration_s
    body["capstans"] = {segment: [{"angle_deg": p.model_dump()} for p in spec.profiles()]}
    body["contacts"] = []
    return parse_scenario(body, f"chirp on {segment}")


def write_scenario(path: Path, sc: Scenario) -> None:
    header = ("# Calibration chirp written by `crguard chirp` (docs/model.md §13): run it with\n"
              f"# `crguard simrobot --scenario {path.name}` or `crguard sim --scenario "
              f"{path.name}`.\n")
    body = sc.model_dump(mode="json", exclude_defaults=False)
    path.write_text(header + yaml.safe_dump({"scenario": body}, sort_keys=False))
