"""The simulated robot's ground truth: its state and the scripted contacts it applied, the
state its physics thread publishes each step (``PhysicsState``) and the recent states it keeps
(``StateHistory``)."""

from __future__ import annotations

import bisect
import collections
import threading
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


class PhysicsState(NamedTuple):
    """What the physics thread publishes each step (read atomically by reference): step count,
    physics time s, per segment row q (P, n) 1/m, q̇ (P, n) 1/(m·s), the capstan torques (P, 2)
    N·m applied over the step that led here, capstan angles (P, 2) rad and rates (P, 2) rad/s,
    which torques hit their limit (P, 2), the active contacts, and the stop / compliance flags."""

    step: int
    t_s: float
    q: np.ndarray
    qd: np.ndarray
    tau: np.ndarray
    theta: np.ndarray
    theta_dot: np.ndarray
    saturated: np.ndarray
    contacts: tuple[ContactTruth, ...]
    stopped: bool
    compliant: bool


class StateHistory:
    """The last ``steps`` physics states ``(t_s, q, q̇, τ)`` (row arrays as ``PhysicsState``'s),
    appended by the physics thread and searched by time from any thread."""

    def __init__(self, steps: int) -> None:
        self._lock = threading.Lock()
        self._states: collections.deque[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = (
            collections.deque(maxlen=steps))

    def restart(self, t_s: float, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> None:
        """Forget every state and keep this one (before the physics thread runs)."""
        self._states.clear()
        self._states.append((t_s, q, qd, tau))

    def append(self, t_s: float, q: np.ndarray, qd: np.ndarray, tau: np.ndarray) -> None:
        """Keep a new state (the oldest goes when full)."""
        with self._lock:
            self._states.append((t_s, q, qd, tau))

    def at(self, t_s: float, names: list[str]) -> PastState | None:
        """The kept state at time ``t_s`` (within 1 µs) by segment name (``names``: the rows'),
        or None."""
        with self._lock:
            times = [h[0] for h in self._states]
            i = bisect.bisect_left(times, t_s - 1e-6)
            if i >= len(times) or abs(times[i] - t_s) > 1e-6:
                return None
            t, q, qd, tau = self._states[i]
        return PastState(t, {n: q[k].copy() for k, n in enumerate(names)},
                         {n: qd[k].copy() for k, n in enumerate(names)},
                         {n: tau[k].copy() for k, n in enumerate(names)})
