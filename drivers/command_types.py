"""Typed supervisor → robot commands (quick stop, compliance mode, heartbeat), SI units.

The same dataclasses travel over UDP (`protocol_udp`) and CAN (`protocol_can`). Compliance is
an admittance `M a + D v + K x = f` along a unit wrench direction in the robot base frame:
virtual mass in kg, damping in N·s/m, stiffness in N/m.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Literal


class StopReason(enum.IntEnum):
    """Why the supervisor stopped the robot. A robot must stop on any code, known or not."""

    UNSPECIFIED = 0
    CONTACT_DETECTED = 1
    FORCE_LIMIT = 2
    SENSOR_STALE = 3
    OPERATOR = 4
    FAULT = 5


class SupervisorState(enum.IntEnum):
    """Supervisor state carried by the heartbeat."""

    STARTING = 0
    MONITORING = 1
    COMPLIANT = 2
    STOPPED = 3
    FAULT = 4


DIRECTION_NORM_TOLERANCE = 2e-3
"""How far from 1 a compliance direction's norm may be (covers the CAN i16 quantization)."""


@dataclass(frozen=True, slots=True)
class QuickStop:
    """Stop every axis now. `reason` is a `StopReason` or, from a newer sender, any int."""

    reason: int = StopReason.UNSPECIFIED

    def __post_init__(self) -> None:
        if not 0 <= int(self.reason) <= 255:
            raise ValueError(f"stop reason must fit one byte, got {self.reason}")


@dataclass(frozen=True, slots=True)
class ComplianceMode:
    """Enter (enable=True) or leave compliance; parameters matter only when enabled."""

    enable: bool
    virtual_mass_kg: float = 0.0
    damping_ns_per_m: float = 0.0
    stiffness_n_per_m: float = 0.0
    direction: tuple[float, float, float] = (0.0, 0.0, 0.0)
    segment: int = 0
    disk: int = 0

    def __post_init__(self) -> None:
        for name in ("virtual_mass_kg", "damping_ns_per_m", "stiffness_n_per_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        if len(self.direction) != 3 or not all(math.isfinite(c) for c in self.direction):
            raise ValueError(f"direction must be three finite numbers, got {self.direction}")
        if self.enable:
            norm = math.sqrt(sum(c * c for c in self.direction))
            if abs(norm - 1.0) > DIRECTION_NORM_TOLERANCE:
                raise ValueError(
                    f"an enabling compliance command needs a unit direction, norm was {norm:.6f}"
                )
        if not (0 <= self.segment <= 15 and 0 <= self.disk <= 15):
            raise ValueError("segment and disk must be in 0..15 (0 = unknown)")


@dataclass(frozen=True, slots=True)
class Heartbeat:
    """The supervisor is alive and in `state`."""

    state: int = SupervisorState.MONITORING

    def __post_init__(self) -> None:
        if not 0 <= int(self.state) <= 255:
            raise ValueError(f"heartbeat state must fit one byte, got {self.state}")


Command = QuickStop | ComplianceMode | Heartbeat


@dataclass(frozen=True, slots=True)
class ReceivedCommand:
    """A command as the robot side received it.

    seq: sender's sequence number (u32 over UDP, 8-bit counter over CAN);
    sensor_time_us: sender's microsecond timestamp (UDP) or the bus timestamp in µs (CAN);
    receive_time_s: receiver's monotonic time of the poll that read it.
    """

    seq: int
    sensor_time_us: int
    receive_time_s: float
    transport: Literal["udp", "can"]
    command: Command
