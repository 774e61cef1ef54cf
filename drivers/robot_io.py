"""The robot's hardware interface: what the loop reads from a robot and writes to it.

In the spirit of ros2_control's hardware interface, one `RobotIO` plugin owns every transport
to one robot and exposes, per segment, named **state interfaces** and, for the robot, the
**command interfaces**:

=====================  ===========================================================  =========
state interface        what                                                         unit
=====================  ===========================================================  =========
``string_lengths``     the shape sensor's string length changes, as the robot file  m
                       orders them (``n_strings`` per segment)
``capstan_angles``     the segment's two capstan angles                             rad
``capstan_torques``    the two capstan torques (motor current × torque constant)    N·m
``skin_contact``       per disk: the sensory skin reports contact (optional)        bool
``skin_force``         per disk: the skin's force magnitude (optional)              N
=====================  ===========================================================  =========

Command interfaces: ``quick_stop``, ``compliance``, ``heartbeat`` (the typed commands of
`crguard.drivers.command_types`).

The readings' layout comes from the robot file (`SegmentChannels`): the loop hands `read` one
row per segment, ``[string lengths …, capstan angle 1, capstan angle 2]``, the vector the shape
sensor solves. Which wire carries what is the plugin's business: the service config names the
plugin (``robot_io.plugin``) and the registry (`crguard.drivers.registry`, entry-point group
``crguard.robot_io``) resolves it, so a robot with another sensor set is a new plugin and no
edit to the supervisor. The built-in ``can_udp`` (`crguard.drivers.can_udp_io`) is the reference
robot's set (one UDP string-encoder stream per segment, the CAN motor bus, an optional CAN
skin); the simulated robot speaks those same wires.

Lifecycle: build (nothing opened) → `open()` (ports bound: a port in use fails the build, not a
cycle) → per cycle `poll`, `ages`, `read`, `read_skin`, `send` → `close()` (idempotent). The
per-cycle calls write into the loop's preallocated arrays and must not raise on bad input: a
missing or invalid reading is NaN (the loop faults on it), malformed input is counted.
"""

from __future__ import annotations

import time
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Any

import numpy as np
import numpy.typing as npt
from pydantic import ValidationError
from typing_extensions import Self

from .base import Clock, DriverConfigError, DriverCounters
from .command_types import Command

#: the counters every source reports, in the snapshot's order (see `DriverCounters`)
SOURCE_COUNTERS = ("received", "accepted", "malformed", "dropped", "sequence_gaps", "io_errors")


@dataclass(frozen=True)
class SegmentChannels:
    """One segment's state interfaces as the robot file shapes them."""

    name: str  # the segment's name in the robot file and the service config
    n_strings: int  # string encoders of its shape sensor: readings 0 … n_strings-1 (m)
    n_disks: int  # disks 1 … n_disks, base to tip (the skin's per-disk interfaces)

    @property
    def n_readings(self) -> int:
        """Length of the segment's reading row: its strings, then its two capstan angles."""
        return self.n_strings + 2


class RobotIO(ABC):
    """One robot's state and command interfaces (see the module docstring).

    ``settings`` is the service config (a plugin reads its own section, e.g.
    ``settings.robot_io.options``, and validates it); ``segments`` the robot file's layout of
    the watched segments in the service's order; ``clock`` the monotonic time base (s).
    """

    #: the plugin's config model for ``robot_io.options`` (None: it takes none)
    options_model: Any = None

    def __init__(self, settings: Any, segments: Sequence[SegmentChannels], *,
                 clock: Clock = time.monotonic) -> None:
        self.segments = tuple(segments)
        self.clock = clock

    def parse_options(self, settings: Any) -> Any:
        """``settings.robot_io.options`` validated by `options_model` (None without one);
        a bad option raises `DriverConfigError` naming ``robot_io.options.<field>``."""
        raw = dict(settings.robot_io.options)
        model = self.options_model
        if model is None:
            if raw:
                raise DriverConfigError(
                    f"robot_io.options: the {type(self).__name__} robot I/O takes no options; "
                    f"remove {sorted(raw)}")
            return None
        try:
            return model.model_validate(raw)
        except ValidationError as exc:
            raise DriverConfigError("; ".join(
                f"robot_io.options.{'.'.join(map(str, e['loc']))}: {e['msg']}"
                for e in exc.errors())) from None

    # -- lifecycle ---------------------------------------------------------------------------

    @abstractmethod
    def open(self) -> None:
        """Open every transport (raises when one cannot be opened: a port in use, no bus)."""

    @abstractmethod
    def close(self) -> None:
        """Close every transport; idempotent, never raises for an already closed one."""

    def __enter__(self) -> Self:
        self.open()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # -- state interfaces --------------------------------------------------------------------

    @property
    @abstractmethod
    def source_names(self) -> tuple[str, ...]:
        """One name per independent sensor source (its age and counters are reported)."""

    @abstractmethod
    def poll(self, now: float) -> None:
        """Take in what the wires hold (non-blocking; called once per cycle, loop thread)."""

    @abstractmethod
    def ages(self, now: float, out: npt.NDArray[np.float64]) -> float:
        """Each source's sample age (s; inf before its first) into ``out``; returns the
        largest (NaN or inf where a source is missing)."""

    @abstractmethod
    def read(self, readings: npt.NDArray[np.float64], torques: npt.NDArray[np.float64]) -> None:
        """The newest samples → ``readings`` (P, n_strings + 2) in the robot file's layout
        (m, then rad) and ``torques`` (P, 2) capstan torques (N·m); NaN where a value is
        missing or flagged invalid."""

    @abstractmethod
    def all_seen(self) -> bool:
        """Every source has delivered at least one sample (start-up)."""

    @abstractmethod
    def sensor_time_s(self, segment: int) -> float:
        """The robot's clock (s) of the segment's newest shape sample (NaN before the first)."""

    @abstractmethod
    def source_counters(self) -> Sequence[DriverCounters]:
        """Each source's counters, in `source_names`' order (read every cycle: return a
        sequence built once, not a new one per call)."""

    def has_skin(self, segment: int) -> bool:
        """Segment ``segment`` (its index in ``segments``) has the skin interfaces."""
        return False

    def read_skin(self, segment: int, contact: npt.NDArray[np.bool_],
                  force_n: npt.NDArray[np.float64]) -> None:
        """The newest skin state of the segment's disks 1..n into ``contact`` and ``force_n``
        (N): no contact and 0 N for a disk not heard from, faulty or with a non-finite
        force."""
        contact[...] = False
        force_n[...] = 0.0

    def quick_stop_active_axes(self) -> int:
        """Actuators whose controller reports its quick stop active (0 when unknown)."""
        return 0

    # -- command interfaces ------------------------------------------------------------------

    @abstractmethod
    def send(self, command: Command) -> tuple[int, int]:
        """Send one command on every command output; returns (outputs that took it, outputs
        that failed). Never raises: a failed send is counted and the next cycle repeats."""
