"""The simulated robot's ground truth: its state and the scripted contacts it applied."""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np


@dataclass(frozen=True, slots=True)
class ContactTruth:
    """One active scripted contact: force in the local disk frame, N."""

    segment: str
    disk: int
    s_m: float
    force_local_n: tuple[float, float]

    @property
    def wrench_local(self) -> tuple[float, float, float, float, float, float]:
        """``[f; m]`` in the local disk frame, N and N·m (what the dynamics applied)."""
        return (self.force_local_n[0], self.force_local_n[1], 0.0, 0.0, 0.0, 0.0)


@dataclass(frozen=True)
class SimTruth:
    """The simulated robot's true state at physics time ``t_s`` (arrays per segment name)."""

    step: int
    t_s: float
    q: dict[str, np.ndarray]
    """Modal coefficients (n,), 1/m."""
    qd: dict[str, np.ndarray]
    """Modal rates (n,), 1/(m·s)."""
    tau_nm: dict[str, np.ndarray]
    """Capstan torques applied over the step that led here (2,), N·m."""
    capstan_angle_rad: dict[str, np.ndarray]
    capstan_rate_rad_per_s: dict[str, np.ndarray]
    contacts: tuple[ContactTruth, ...]
    stopped: bool
    stop_cause: str
    compliant: bool
    finished: bool


class PastState(NamedTuple):
    """A kept physics state: time s, q (1/m), q̇ (1/(m·s)) and the torques (N·m) that led
    there, per segment name."""

    t_s: float
    q: dict[str, np.ndarray]
    qd: dict[str, np.ndarray]
    tau_nm: dict[str, np.ndarray]
