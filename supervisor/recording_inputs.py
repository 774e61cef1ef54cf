"""The loop's raw inputs into the recording: every cycle, what the loop read (the layout and
its reader are crguard.drivers.playback's; a ``crguard replay RUN.rrd`` runs on them).

`InputTap` is built once with views of the loop's buffers and copies them into preallocated
rows of the recorder's active block each cycle: the readings (m, rad), capstan torques (N·m), the
robot's clock of each segment's shape sample (s), the skin's contact and force (N) of a
segment with a skin, and the cycle index, loop time (s), source ages (s) and the overrun flag
the policy saw.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np

from crguard.drivers.playback import InputLayout, SegmentInputs
from crguard.drivers.robot_io import RobotIO, SegmentChannels
from crguard.supervisor.recording_layout import Block
from crguard.supervisor.snapshot import FloatArray


class OverrunFlag(Protocol):
    """The loop's overrun flag, as the policy reads it (supervisor.loop.FixedRateLoop)."""

    last_overrun: bool


class InputTap:
    """Copies one cycle's raw inputs into a block's next raw row."""

    def __init__(self, readings: FloatArray, torques: FloatArray, ages: FloatArray,
                 io: RobotIO, loop: OverrunFlag, channels: Sequence[SegmentChannels],
                 rate_hz: float) -> None:
        self.readings, self.torques, self.ages = readings, torques, ages
        self.io, self.loop = io, loop
        skin = [io.has_skin(i) for i in range(len(channels))]
        #: what the recording's raw inputs hold (written once, as static text)
        self.layout = InputLayout(
            tuple(SegmentInputs(c.name, c.n_readings, c.n_disks, s)
                  for c, s in zip(channels, skin, strict=True)),
            tuple(io.source_names), float(rate_hz))
        n_disks = max((c.n_disks for c in channels), default=0)
        self._contact = np.zeros(n_disks, dtype=bool)
        self._skin = skin

    def capture(self, b: Block, cycle: int, t: float) -> None:
        """This cycle's inputs into ``b``'s row ``b.n_raw`` (the recorder advances it)."""
        j = b.n_raw
        assert b.raw_loop is not None
        row = b.raw_loop[j]
        row[0] = cycle
        row[1] = t
        row[2] = self.ages.max()  # NaN where a source's age is NaN, as RobotIO.ages returns
        row[3] = 1.0 if self.loop.last_overrun else 0.0
        row[4:] = self.ages
        for i in range(len(self._skin)):
            b.raw_readings[i][j] = self.readings[i]
            b.raw_torques[i][j] = self.torques[i]
            b.raw_sensor_time[i][j, 0] = self.io.sensor_time_s(i)
            if self._skin[i]:
                contact, force = b.raw_skin_contact[i], b.raw_skin_force[i]
                assert contact is not None and force is not None
                c = self._contact[:force.shape[1]]
                self.io.read_skin(i, c, force[j])
                contact[j] = c
