"""CAN motor driver: per-axis encoder counts → capstan angle (rad), current (A) → torque (N·m).

Capstan angle `θ = s (counts − zero) · 2π / (counts_per_motor_rev · R_gh · R_gp)` and capstan
torque `τ = s · i · k_t · η · R_gh · R_gp` (docs/robot.md "torque": current × torque constant ×
efficiency × ratios), `s` = ±1 the axis direction; a sample's current is the mean over the
frames since the previous sample (``current_reading``). Defaults are docs/robot.md's reference
values: Maxon DCX22L k_t 0.0192 N·m/A (reference guess), efficiency 0.75 (reference guess),
GPX22HP gearhead 62:1 (paper), pinion–gear 2:1 (docs/robot.md), 4096 encoder counts per motor
revolution (reference guess). Calibration replaces them. An axis with a different drive train
(the elbow) gets its own driver instance.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Literal

from pydantic import Field, model_validator
from typing_extensions import Self

from crguard.configs import StrictFrozen

from .base import Clock, DriverConfigError
from .can_bus import CanBusConfig, CanDriver
from .can_hub import CanBusHub
from .protocol_can import COUNTER_MODULUS, MAX_AXES, MOTOR_STATE_BASE_ID, MotorFrame, MotorStatus
from .sequence import SequenceTracker


class CanMotorConfig(StrictFrozen):
    """Motor driver configuration, SI units in the field names."""

    bus: CanBusConfig = Field(default_factory=CanBusConfig)
    axes: tuple[int, ...] = Field(default=(0, 1, 2, 3), min_length=1)
    """Wire axis ids (frame 0x100 + id), in the order of the sample's tuples."""
    counts_per_motor_rev: int = Field(default=4096, gt=0)
    gearhead_ratio: float = Field(default=62.0, gt=0.0)
    pinion_gear_ratio: float = Field(default=2.0, gt=0.0)
    torque_constant_nm_per_a: float = Field(default=0.0192, gt=0.0)
    efficiency: float = Field(default=0.75, gt=0.0, le=1.0)
    direction_signs: tuple[int, ...] | None = None
    """±1 per axis (default all +1)."""
    zero_offset_counts: tuple[int, ...] | None = None
    """Encoder counts at θ = 0, per axis (default all 0)."""
    max_packets_per_poll: int = Field(default=512, ge=1)
    reorder_window: int = Field(default=16, ge=0, lt=COUNTER_MODULUS // 2)
    resync_after_s: float = Field(default=0.05, gt=0.0)
    """Silence after which a backwards counter means a sender restart (not a late frame)."""
    current_reading: Literal["period_mean", "latest"] = "period_mean"
    """Each sample's motor current: ``period_mean``, the mean over the frames accepted since
    the previous sample (one loop period of a stream faster than the loop); ``latest``, the
    newest frame's. The momentum observer integrates the torque over the period, and one
    sample of a torque that changes within the period aliases (at a 200 Hz loop, into false
    STOPs in fast moves; docs/validation.md, "The torque reading")."""

    @model_validator(mode="after")
    def _check_axes(self) -> Self:
        if len(set(self.axes)) != len(self.axes) or not all(0 <= a < MAX_AXES for a in self.axes):
            raise ValueError(f"axes must be distinct ids in 0..{MAX_AXES - 1}, got {self.axes}")
        n = len(self.axes)
        if self.direction_signs is not None and (
            len(self.direction_signs) != n or any(s not in (-1, 1) for s in self.direction_signs)
        ):
            raise ValueError(f"direction_signs needs {n} entries of +1 or -1")
        if self.zero_offset_counts is not None and len(self.zero_offset_counts) != n:
            raise ValueError(f"zero_offset_counts needs {n} entries")
        return self

    @property
    def rad_per_count(self) -> float:
        """Capstan radians per motor encoder count."""
        return 2.0 * math.pi / (self.counts_per_motor_rev * self.gearhead_ratio
                                * self.pinion_gear_ratio)

    @property
    def nm_per_a(self) -> float:
        """Capstan N·m per motor ampere."""
        return (self.torque_constant_nm_per_a * self.efficiency * self.gearhead_ratio
                * self.pinion_gear_ratio)


@dataclass(frozen=True, slots=True)
class MotorAxisState:
    """One axis as last received; ``current_a`` and ``torque_nm`` are the sample's
    (:attr:`CanMotorConfig.current_reading`: the period's mean by default)."""

    axis: int
    counter: int
    bus_time_us: int
    receive_time_s: float
    counts: int
    angle_rad: float
    current_a: float
    torque_nm: float
    status: MotorStatus


@dataclass(frozen=True, slots=True)
class MotorSample:
    """All configured axes (config order); NaN / None for an axis not heard from yet.

    seq: driver update number (+1 per poll that brought news); sensor_time_us: newest bus
    timestamp among the axes; receive_time_s: oldest axis receive time (what staleness uses).
    """

    seq: int
    sensor_time_us: int
    receive_time_s: float
    angle_rad: tuple[float, ...]
    torque_nm: tuple[float, ...]
    current_a: tuple[float, ...]
    status: tuple[MotorStatus, ...]
    axes: tuple[MotorAxisState | None, ...]


class CanMotorDriver(CanDriver[MotorSample]):
    """Motor state of the configured axes from CRG_MotorState_NN frames."""

    config_model = CanMotorConfig

    def __init__(self, config: CanMotorConfig | None = None, clock: Clock = time.monotonic,
                 hub: CanBusHub | None = None):
        self.config = config if config is not None else CanMotorConfig()
        n = len(self.config.axes)
        super().__init__(self.config.bus, n, self.config.max_packets_per_poll, clock,
                         self.config.resync_after_s, hub)
        self._slot_of_frame = {MOTOR_STATE_BASE_ID + a: i for i, a in enumerate(self.config.axes)}
        self._signs = self.config.direction_signs or (1,) * n
        self._zeros = self.config.zero_offset_counts or (0,) * n
        self._rad_per_count = self.config.rad_per_count
        self._nm_per_a = self.config.nm_per_a
        if not math.isfinite(self._rad_per_count * self._nm_per_a):
            raise DriverConfigError("motor transmission parameters give a non-finite conversion")
        self._trackers = [
            SequenceTracker(COUNTER_MODULUS, self.config.reorder_window) for _ in range(n)
        ]
        self._frames: list[tuple[MotorFrame, int, float] | None] = [None] * n
        self._mean = self.config.current_reading == "period_mean"
        # frames' currents accepted since the last sample, per axis (A, count)
        self._current_sum = [0.0] * n
        self._current_n = [0] * n
        self._current_a = [math.nan] * n  # each axis' current of the last sample, A

    def _owns(self, frame_id: int) -> bool:
        return frame_id in self._slot_of_frame

    def _on_frame(self, frame_id: int, data: bytearray, bus_time_us: int, now: float) -> None:
        frame = self.protocol.decode_motor_state(frame_id, data)
        slot = self._slot_of_frame[frame_id]
        if not self._accept_sequence(self._trackers[slot], frame.counter, slot, now):
            return
        self._frames[slot] = (frame, bus_time_us, now)
        self._current_sum[slot] += frame.current_a
        self._current_n[slot] += 1
        self._mark_received(slot, now)

    def _build_sample(self, now: float) -> MotorSample:
        states: list[MotorAxisState | None] = []
        for slot, entry in enumerate(self._frames):
            if entry is None:
                states.append(None)
                continue
            frame, bus_us, rx = entry
            count = self._current_n[slot]
            if count:  # news on this axis: its current of this sample
                self._current_a[slot] = (self._current_sum[slot] / count if self._mean
                                         else frame.current_a)
                self._current_sum[slot], self._current_n[slot] = 0.0, 0
            current = self._current_a[slot]
            sign = self._signs[slot]
            states.append(MotorAxisState(
                axis=frame.axis,
                counter=frame.counter,
                bus_time_us=bus_us,
                receive_time_s=rx,
                counts=frame.counts,
                angle_rad=sign * (frame.counts - self._zeros[slot]) * self._rad_per_count,
                current_a=current,
                torque_nm=sign * current * self._nm_per_a,
                status=frame.status,
            ))
        nan = math.nan
        return MotorSample(
            seq=self._update_seq,
            sensor_time_us=max((s.bus_time_us for s in states if s is not None), default=0),
            receive_time_s=min(self._channel_receive_s),
            angle_rad=tuple(s.angle_rad if s else nan for s in states),
            torque_nm=tuple(s.torque_nm if s else nan for s in states),
            current_a=tuple(s.current_a if s else nan for s in states),
            status=tuple(s.status if s else MotorStatus.NONE for s in states),
            axes=tuple(states),
        )
