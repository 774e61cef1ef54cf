"""CAN skin driver: per sensory disk contact flag, proximity (m) and normal force (N).

Wire disk ids 0..15 are frames 0x200 + id; `disks` maps them, in order, to the sample's tuples
(e.g. distal spacer disks 1..6 of docs/robot.md on ids 0..5). Proximity is `inf` when the
sensor sees nothing in range (0.655 m).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

from pydantic import Field, field_validator

from crguard.configs import StrictFrozen

from .base import Clock
from .can_bus import CanBusConfig, CanDriver
from .can_hub import CanBusHub
from .protocol_can import COUNTER_MODULUS, MAX_DISKS, SKIN_DISK_BASE_ID, SkinFrame
from .sequence import SequenceTracker


class CanSkinConfig(StrictFrozen):
    """Skin driver configuration."""

    bus: CanBusConfig = Field(default_factory=CanBusConfig)
    disks: tuple[int, ...] = Field(default=(0, 1, 2, 3, 4, 5), min_length=1)
    """Wire disk ids (frame 0x200 + id), in the order of the sample's tuples."""
    max_packets_per_poll: int = Field(default=512, ge=1)
    reorder_window: int = Field(default=16, ge=0, lt=COUNTER_MODULUS // 2)
    resync_after_s: float = Field(default=0.05, gt=0.0)
    """Silence after which a backwards counter means a sender restart (not a late frame)."""

    @field_validator("disks")
    @classmethod
    def _check_disks(cls, disks: tuple[int, ...]) -> tuple[int, ...]:
        if len(set(disks)) != len(disks) or not all(0 <= d < MAX_DISKS for d in disks):
            raise ValueError(f"disks must be distinct ids in 0..{MAX_DISKS - 1}, got {disks}")
        return disks


@dataclass(frozen=True, slots=True)
class SkinDiskState:
    """One disk as last received."""

    disk: int
    counter: int
    bus_time_us: int
    receive_time_s: float
    contact: bool
    sensor_fault: bool
    proximity_m: float
    force_n: float


@dataclass(frozen=True, slots=True)
class SkinSample:
    """All configured disks (config order); defaults (no contact, inf, NaN) until heard from.

    seq: driver update number; sensor_time_us: newest bus timestamp; receive_time_s: oldest
    disk receive time (what staleness uses).
    """

    seq: int
    sensor_time_us: int
    receive_time_s: float
    contact: tuple[bool, ...]
    proximity_m: tuple[float, ...]
    force_n: tuple[float, ...]
    disks: tuple[SkinDiskState | None, ...]


class CanSkinDriver(CanDriver[SkinSample]):
    """Skin state of the configured disks from CRG_SkinDisk_NN frames."""

    config_model = CanSkinConfig

    def __init__(self, config: CanSkinConfig | None = None, clock: Clock = time.monotonic,
                 hub: CanBusHub | None = None):
        self.config = config if config is not None else CanSkinConfig()
        n = len(self.config.disks)
        super().__init__(self.config.bus, n, self.config.max_packets_per_poll, clock,
                         self.config.resync_after_s, hub)
        self._slot_of_frame = {SKIN_DISK_BASE_ID + d: i for i, d in enumerate(self.config.disks)}
        self._trackers = [
            SequenceTracker(COUNTER_MODULUS, self.config.reorder_window) for _ in range(n)
        ]
        self._frames: list[tuple[SkinFrame, int, float] | None] = [None] * n

    def _owns(self, frame_id: int) -> bool:
        return frame_id in self._slot_of_frame

    def _on_frame(self, frame_id: int, data: bytearray, bus_time_us: int, now: float) -> None:
        frame = self.protocol.decode_skin_disk(frame_id, data)
        slot = self._slot_of_frame[frame_id]
        if not self._accept_sequence(self._trackers[slot], frame.counter, slot, now):
            return
        self._frames[slot] = (frame, bus_time_us, now)
        self._mark_received(slot, now)

    def _build_sample(self, now: float) -> SkinSample:
        states: list[SkinDiskState | None] = []
        for entry in self._frames:
            if entry is None:
                states.append(None)
                continue
            f, bus_us, rx = entry
            states.append(SkinDiskState(f.disk, f.counter, bus_us, rx, f.contact, f.sensor_fault,
                                        f.proximity_m, f.force_n))
        return SkinSample(
            seq=self._update_seq,
            sensor_time_us=max((s.bus_time_us for s in states if s is not None), default=0),
            receive_time_s=min(self._channel_receive_s),
            contact=tuple(bool(s and s.contact) for s in states),
            proximity_m=tuple(s.proximity_m if s else math.inf for s in states),
            force_n=tuple(s.force_n if s else math.nan for s in states),
            disks=tuple(states),
        )
