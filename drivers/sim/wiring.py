"""Which wires carry which segment's sensors in the simulated robot, and where commands come in.

`SimWiring.default_for` is the reference wiring the service's configs expect (capstans of
segment k on CAN axes 2k, 2k+1; the tip segment's disks on skin ids 0…).
"""

from __future__ import annotations

from collections.abc import Mapping

from pydantic import Field, model_validator
from typing_extensions import Self

from crguard.configs import StrictFrozen
from crguard.segments import Robot

from ..can_bus import CanBusConfig
from ..protocol_can import MAX_AXES, MAX_DISKS
from ..udp_io import UdpTarget


class SimWiring(StrictFrozen):
    """Which wires carry which segment's sensors, and where commands come in."""

    strings: dict[str, UdpTarget] = Field(default_factory=dict)
    """Segment name → UDP target of its string-encoder packets (a segment left out sends none)."""
    motor_axes: dict[str, tuple[int, int]] = Field(default_factory=dict)
    """Segment name → CAN motor axis ids of its capstans 1, 2."""
    skin_disks: dict[str, tuple[int, ...]] = Field(default_factory=dict)
    """Segment name → CAN skin disk ids of its disks 1…D (base to tip)."""
    can: CanBusConfig | None = None
    command_bind_host: str = "127.0.0.1"
    command_bind_port: int | None = Field(default=None, ge=0, le=65535)
    can_commands: bool = True
    """Whether commands are read from the CAN bus (False: the supervisor sends them by UDP
    only, and the robot does not drain the bus's echo of its own frames)."""

    @model_validator(mode="after")
    def _distinct_ids(self) -> Self:
        axes = [a for pair in self.motor_axes.values() for a in pair]
        if len(set(axes)) != len(axes) or not all(0 <= a < MAX_AXES for a in axes):
            raise ValueError(f"motor_axes: ids must be distinct, in 0..{MAX_AXES - 1}: {axes}")
        disks = [d for ids in self.skin_disks.values() for d in ids]
        if len(set(disks)) != len(disks) or not all(0 <= d < MAX_DISKS for d in disks):
            raise ValueError(f"skin_disks: ids must be distinct, in 0..{MAX_DISKS - 1}: {disks}")
        if (self.motor_axes or self.skin_disks) and self.can is None:
            raise ValueError("motor_axes / skin_disks need a CAN bus: set `can`")
        return self

    @classmethod
    def default_for(
        cls,
        robot: Robot,
        strings_port: int | Mapping[str, int] | None = None,
        can: CanBusConfig | None = None,
        command_bind_port: int | None = None,
        host: str = "127.0.0.1",
    ) -> SimWiring:
        """Reference wiring.

        Strings: ``strings_port`` maps segment names to ports, or is one port ``N``: the last
        segment (the tip, whose stream the string driver's default port 47801 expects) sends
        to ``N``, the others, in config order, to ``N + 10``, ``N + 20``, … (clear of the
        default command port 47802); None or 0: no string packets. CAN (none when ``can`` is
        None): capstans of segment k on axes 2k, 2k+1; disks of the last segment on skin ids
        0…, then the other segments' disks.
        """
        names = list(robot.segments)
        if isinstance(strings_port, Mapping):
            ports = dict(strings_port)
        elif strings_port:
            ports = {names[-1]: strings_port}
            ports.update({n: strings_port + 10 * (k + 1) for k, n in enumerate(names[:-1])})
        else:
            ports = {}
        strings = {n: UdpTarget(host=host, port=port) for n, port in ports.items()}
        axes: dict[str, tuple[int, int]] = {}
        disks: dict[str, tuple[int, ...]] = {}
        if can is not None:
            axes = {n: (2 * k, 2 * k + 1) for k, n in enumerate(names) if 2 * k + 1 < MAX_AXES}
            next_id = 0
            for n in [names[-1], *names[:-1]]:
                count = len(robot.segments[n].config.disks)
                if next_id + count > MAX_DISKS:
                    break
                disks[n] = tuple(range(next_id, next_id + count))
                next_id += count
        return cls(strings=strings, motor_axes=axes, skin_disks=disks, can=can,
                   command_bind_host=host, command_bind_port=command_bind_port)
