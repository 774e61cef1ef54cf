"""CAN wire protocol from configs/can/crguard.dbc: motor state, skin disks, commands (SI units).

One module encodes and decodes, so the simulated robot and the hardware drivers share code.
Python-side values are SI (A, m, N, kg, N·s/m, N/m); wire units are the DBC's (A, mm, N, ...).
The DBC is loaded lazily with cantools and checked against the layout this module relies on
(identifier map, DLCs, signal names); a DBC that does not match raises `DriverConfigError`.
Decoders raise `MalformedInput` (wrong DLC, unknown or extended identifier, remote/error frame,
values out of range) and nothing else.

Decoding goes through `SignalSlicer`, built at start-up from each cantools message: the
payload as one integer, each signal a shift and mask (sign-extended where signed), scaled with
the signal's own cantools conversion. It gives exactly `Message.decode(data,
decode_choices=False)` (tests: every payload of every crguard frame) at a fraction of the cost
(cantools' generic decode is 5–30 µs a frame; a motor frame here about 2 µs). Messages it does
not cover (multiplexed, containers, IEEE float signals) decode through cantools itself.
"""

from __future__ import annotations

import enum
import functools
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NamedTuple, cast

import cantools
from cantools.database.can import Database, Message
from cantools.database.conversion import (
    IdentityConversion,
    LinearConversion,
    LinearIntegerConversion,
)

from crguard.configs import shipped

from .base import DriverConfigError, Malformation, MalformedInput
from .command_types import Command, ComplianceMode, Heartbeat, QuickStop

DEFAULT_DBC_PATH = shipped("can", "crguard.dbc")

QUICK_STOP_ID = 0x010
COMPLIANCE_WRENCH_ID = 0x011
COMPLIANCE_MODE_ID = 0x012
HEARTBEAT_ID = 0x020
MOTOR_STATE_BASE_ID = 0x100
SKIN_DISK_BASE_ID = 0x200
MAX_AXES = 16
MAX_DISKS = 16
COUNTER_MODULUS = 256

CURRENT_LIMIT_A = 32.767
PROXIMITY_RANGE_M = 0.65534
"""Largest proximity the wire carries; anything beyond (or inf) is sent as 'nothing in range'."""
_PROXIMITY_NONE_MM = 655.35
FORCE_MAX_N = 655.35
_I32_MIN, _I32_MAX = -(2**31), 2**31 - 1
_MOTOR_SIGNALS = frozenset(
    {"EncoderCounts", "Current", "Enabled", "Fault", "CurrentLimited", "QuickStopActive", "Counter"}
)
_SKIN_SIGNALS = frozenset({"Contact", "SensorFault", "Counter", "Proximity", "Force"})
_COMMAND_SIGNALS = {
    QUICK_STOP_ID: frozenset({"Reason", "Counter"}),
    COMPLIANCE_WRENCH_ID: frozenset(
        {"DirectionX", "DirectionY", "DirectionZ", "Segment", "Disk", "Counter"}
    ),
    COMPLIANCE_MODE_ID: frozenset({"Enable", "Counter", "VirtualMass", "Damping", "Stiffness"}),
    HEARTBEAT_ID: frozenset({"State", "Counter"}),
}


class MotorStatus(enum.IntFlag):
    """Status bits of one motor axis."""

    NONE = 0
    ENABLED = 1
    FAULT = 2
    CURRENT_LIMITED = 4
    QUICK_STOP_ACTIVE = 8


_MOTOR_STATUS = tuple(MotorStatus(bits) for bits in range(16))
_MOTOR_FIELDS = ("EncoderCounts", "Current", "Enabled", "Fault", "CurrentLimited",
                 "QuickStopActive", "Counter")
_SKIN_FIELDS = ("Contact", "SensorFault", "Proximity", "Force", "Counter")


class MotorFrame(NamedTuple):
    """One decoded motor-state frame (raw counts, current in A); immutable."""

    axis: int
    counts: int
    current_a: float
    status: MotorStatus
    counter: int


class SkinFrame(NamedTuple):
    """One decoded skin-disk frame (proximity in m, inf = nothing in range; force in N)."""

    disk: int
    contact: bool
    sensor_fault: bool
    proximity_m: float
    force_n: float
    counter: int


@functools.lru_cache(maxsize=8)
def load_database(path: str | Path = DEFAULT_DBC_PATH) -> Database:
    """Load (once per path) and return the cantools database of a DBC file."""
    p = Path(path)
    if not p.is_file():
        raise DriverConfigError(
            f"DBC file not found at {p}; pass dbc_path=... in the driver config "
            f"(the repository ships configs/can/crguard.dbc)"
        )
    try:
        db = cantools.database.load_file(str(p), database_format="dbc")
    except (cantools.database.UnsupportedDatabaseFormatError, OSError) as exc:
        raise DriverConfigError(f"{p} is not a valid DBC file: {exc}") from exc
    if not isinstance(db, Database):
        raise DriverConfigError(f"{p} is not a CAN database")
    return db


class SignalSlicer:
    """Decoder of one cantools message: ``slicer(data)`` is the tuple of its signal values, in
    ``names`` order (the message's signals, or those given), also ``slicer.decode(data)``;
    equal to ``message.decode(data, decode_choices=False)``'s values.

    Built from the message's signal definitions (start bit, length, byte order, signedness,
    conversion), so the DBC stays the only description of the layout: at build it writes one
    small Python function for the layout (the payload read once as an integer; per signal a
    shift, a mask, a sign extension and ``raw * scale + offset`` with the conversion's own
    scale and offset, or the conversion itself where it has value choices) and compiles it.
    The caller checks the length (``len(data) == slicer.length``) first, as cantools does.
    """

    __slots__ = ("names", "length", "sliced", "decode")

    def __init__(self, message: Message, names: Sequence[str] | None = None) -> None:
        by_name = {s.name: s for s in message.signals}
        self.names: tuple[str, ...] = tuple(by_name) if names is None else tuple(names)
        signals = [by_name[n] for n in self.names]
        self.length: int = message.length
        self.sliced = not (message.is_container or message.is_multiplexed()
                           or any(s.conversion.is_float for s in message.signals))
        if not self.sliced:
            order = self.names

            def fallback(data: bytes | bytearray) -> tuple[Any, ...]:
                decoded = cast(dict[str, Any], message.decode(bytes(data), decode_choices=False))
                return tuple(decoded[n] for n in order)

            self.decode: Callable[[bytes | bytearray], tuple[Any, ...]] = fallback
            return
        env: dict[str, Any] = {"_from_bytes": int.from_bytes}
        body = ["def decode(data):", "    little = _from_bytes(data, 'little')"]
        if any(sig.byte_order != "little_endian" for sig in signals):
            body.append("    big = _from_bytes(data, 'big')")
        values = []
        for k, sig in enumerate(signals):
            if sig.byte_order == "little_endian":
                word, shift = "little", sig.start
            else:  # Motorola: start is the MSB in sawtooth numbering
                msb = 8 * (sig.start // 8) + 7 - sig.start % 8
                word, shift = "big", 8 * self.length - msb - sig.length
            body.append(f"    r{k} = ({word} >> {shift}) & {(1 << sig.length) - 1}")
            if sig.is_signed:
                body.append(f"    if r{k} & {1 << (sig.length - 1)}:")
                body.append(f"        r{k} -= {1 << sig.length}")
            conv = sig.conversion
            if type(conv) is IdentityConversion:
                values.append(f"r{k}")
            elif type(conv) in (LinearIntegerConversion, LinearConversion):
                env[f"scale{k}"], env[f"offset{k}"] = conv.scale, conv.offset
                values.append(f"r{k} * scale{k} + offset{k}")  # what raw_to_scaled computes
            else:  # e.g. with value choices: cantools' own conversion, choices off
                env[f"convert{k}"] = conv.raw_to_scaled
                values.append(f"convert{k}(r{k}, False)")
        body.append(f"    return ({''.join(v + ', ' for v in values)})")
        exec(compile("\n".join(body), f"<SignalSlicer {message.name}>", "exec"), env)
        self.decode = env["decode"]

    def __call__(self, data: bytes | bytearray) -> tuple[Any, ...]:
        return self.decode(data)


class CanProtocol:
    """Encoders and decoders for every crguard frame, built from a checked DBC."""

    def __init__(self, dbc_path: str | Path = DEFAULT_DBC_PATH) -> None:
        self.dbc_path = Path(dbc_path)
        db = load_database(self.dbc_path)
        self._messages: dict[int, Message] = {}
        for frame_id, signals in _COMMAND_SIGNALS.items():
            self._messages[frame_id] = self._checked(db, frame_id, signals, None)
        motor0 = self._checked(db, MOTOR_STATE_BASE_ID, _MOTOR_SIGNALS, 8)
        skin0 = self._checked(db, SKIN_DISK_BASE_ID, _SKIN_SIGNALS, 6)
        for i in range(MAX_AXES):
            self._messages[MOTOR_STATE_BASE_ID + i] = self._checked(
                db, MOTOR_STATE_BASE_ID + i, _MOTOR_SIGNALS, 8, like=motor0
            )
        for i in range(MAX_DISKS):
            self._messages[SKIN_DISK_BASE_ID + i] = self._checked(
                db, SKIN_DISK_BASE_ID + i, _SKIN_SIGNALS, 6, like=skin0
            )
        self._dlc = {fid: m.length for fid, m in self._messages.items()}
        self._frame_ids = frozenset(self._messages)
        # a slicer per message (signals in the DBC's order, for decode_signals), and for the
        # motor and skin frames one giving the fields in the order the frame types take them
        self._slicers = {fid: SignalSlicer(m) for fid, m in self._messages.items()}
        self._frame_slicers = {
            fid: SignalSlicer(m, _MOTOR_FIELDS if fid < SKIN_DISK_BASE_ID else _SKIN_FIELDS)
            for fid, m in self._messages.items() if fid >= MOTOR_STATE_BASE_ID
        }

    def _checked(
        self,
        db: Database,
        frame_id: int,
        signals: frozenset[str],
        length: int | None,
        like: Message | None = None,
    ) -> Message:
        where = f"{self.dbc_path} frame 0x{frame_id:03X}"
        try:
            message = db.get_message_by_frame_id(frame_id)
        except KeyError:
            raise DriverConfigError(f"{where} is missing; the crguard id map needs it") from None
        if message.is_extended_frame:
            raise DriverConfigError(f"{where} must use an 11-bit standard identifier")
        names = {s.name for s in message.signals}
        if names != signals:
            raise DriverConfigError(
                f"{where} ({message.name}) has signals {sorted(names)}, expected {sorted(signals)}"
            )
        if length is not None and message.length != length:
            raise DriverConfigError(f"{where} must have DLC {length}, has {message.length}")
        if like is not None and _layout(message) != _layout(like):
            raise DriverConfigError(f"{where} ({message.name}) differs in layout from {like.name}")
        return message

    # -- classification ------------------------------------------------------------------
    def is_known(self, frame_id: int) -> bool:
        return frame_id in self._messages

    @property
    def frame_ids(self) -> frozenset[int]:
        """Every identifier of the crguard id map."""
        return self._frame_ids

    def expected_dlc(self, frame_id: int) -> int:
        return self._dlc[frame_id]

    def decode_signals(self, frame_id: int, data: bytes | bytearray) -> dict[str, Any]:
        """Signal values of one frame after the identifier and DLC checks."""
        slicer = self._slicers.get(frame_id)
        if slicer is None:
            raise MalformedInput(Malformation.UNKNOWN_ID, f"0x{frame_id:X}")
        return dict(zip(slicer.names, self._sliced(slicer, frame_id, data), strict=True))

    @staticmethod
    def _sliced(slicer: SignalSlicer, frame_id: int, data: bytes | bytearray) -> tuple[Any, ...]:
        if len(data) != slicer.length:
            raise MalformedInput(
                Malformation.WRONG_DLC, f"0x{frame_id:03X}: {len(data)} of {slicer.length}"
            )
        try:
            return slicer.decode(data)
        except Exception as exc:  # cantools raises several types; all mean malformed input
            raise MalformedInput(Malformation.DECODE_ERROR, str(exc)) from exc

    # -- motor state ---------------------------------------------------------------------
    def encode_motor_state(
        self,
        axis: int,
        counts: int,
        current_a: float,
        status: int = MotorStatus.ENABLED,
        counter: int = 0,
    ) -> tuple[int, bytes]:
        """(frame id, payload) of one axis' motor-state frame."""
        if not 0 <= axis < MAX_AXES:
            raise ValueError(f"axis must be in 0..{MAX_AXES - 1}, got {axis}")
        if not _I32_MIN <= counts <= _I32_MAX:
            raise ValueError(f"encoder counts {counts} do not fit an i32")
        if not (math.isfinite(current_a) and abs(current_a) <= CURRENT_LIMIT_A):
            raise ValueError(f"current {current_a} A outside ±{CURRENT_LIMIT_A} A")
        frame_id = MOTOR_STATE_BASE_ID + axis
        s = int(status)
        data = self._messages[frame_id].encode(
            {
                "EncoderCounts": counts,
                "Current": current_a,
                "Enabled": s & 1,
                "Fault": (s >> 1) & 1,
                "CurrentLimited": (s >> 2) & 1,
                "QuickStopActive": (s >> 3) & 1,
                "Counter": counter & 0xFF,
            },
            strict=False,
        )
        return frame_id, data

    def decode_motor_state(self, frame_id: int, data: bytes | bytearray) -> MotorFrame:
        axis = frame_id - MOTOR_STATE_BASE_ID
        if not 0 <= axis < MAX_AXES:
            raise MalformedInput(Malformation.UNKNOWN_ID, f"0x{frame_id:X} is not a motor frame")
        counts, current, enabled, fault, limited, quick_stop, counter = self._sliced(
            self._frame_slicers[frame_id], frame_id, data)
        status = _MOTOR_STATUS[enabled | fault << 1 | limited << 2 | quick_stop << 3]
        return MotorFrame(axis, int(counts), float(current), status, int(counter))

    # -- skin ----------------------------------------------------------------------------
    def encode_skin_disk(
        self,
        disk: int,
        contact: bool,
        proximity_m: float,
        force_n: float,
        sensor_fault: bool = False,
        counter: int = 0,
    ) -> tuple[int, bytes]:
        """(frame id, payload) of one disk's skin frame; force saturates at FORCE_MAX_N."""
        if not 0 <= disk < MAX_DISKS:
            raise ValueError(f"disk must be in 0..{MAX_DISKS - 1}, got {disk}")
        if math.isnan(proximity_m) or proximity_m < 0.0:
            raise ValueError(f"proximity must be >= 0 m or inf, got {proximity_m}")
        if math.isnan(force_n) or force_n < 0.0:
            raise ValueError(f"force must be >= 0 N, got {force_n}")
        proximity_mm = (
            _PROXIMITY_NONE_MM if proximity_m > PROXIMITY_RANGE_M else proximity_m * 1000.0
        )
        frame_id = SKIN_DISK_BASE_ID + disk
        data = self._messages[frame_id].encode(
            {
                "Contact": int(bool(contact)),
                "SensorFault": int(bool(sensor_fault)),
                "Counter": counter & 0xFF,
                "Proximity": proximity_mm,
                "Force": min(force_n, FORCE_MAX_N),
            },
            strict=False,
        )
        return frame_id, data

    def decode_skin_disk(self, frame_id: int, data: bytes | bytearray) -> SkinFrame:
        disk = frame_id - SKIN_DISK_BASE_ID
        if not 0 <= disk < MAX_DISKS:
            raise MalformedInput(Malformation.UNKNOWN_ID, f"0x{frame_id:X} is not a skin frame")
        contact, fault, proximity, force, counter = self._sliced(
            self._frame_slicers[frame_id], frame_id, data)
        proximity_m = math.inf if proximity >= _PROXIMITY_NONE_MM - 0.005 else proximity * 1e-3
        return SkinFrame(disk, bool(contact), bool(fault), proximity_m, float(force),
                         int(counter))

    # -- commands ------------------------------------------------------------------------
    def encode_command(self, command: Command, counter: int) -> list[tuple[int, bytes]]:
        """Frames for one command, in send order (compliance-on is wrench, then mode)."""
        counter &= 0xFF
        if isinstance(command, QuickStop):
            data = self._messages[QUICK_STOP_ID].encode(
                {"Reason": int(command.reason), "Counter": counter}
            )
            return [(QUICK_STOP_ID, data)]
        if isinstance(command, Heartbeat):
            data = self._messages[HEARTBEAT_ID].encode(
                {"State": int(command.state), "Counter": counter}
            )
            return [(HEARTBEAT_ID, data)]
        if isinstance(command, ComplianceMode):
            frames: list[tuple[int, bytes]] = []
            if command.enable:
                dx, dy, dz = command.direction
                if max(abs(dx), abs(dy), abs(dz)) > 1.0:
                    raise ValueError("direction components must be within [-1, 1]")
                frames.append((COMPLIANCE_WRENCH_ID, self._messages[COMPLIANCE_WRENCH_ID].encode(
                    {"DirectionX": dx, "DirectionY": dy, "DirectionZ": dz,
                     "Segment": command.segment, "Disk": command.disk, "Counter": counter},
                    strict=False,
                )))
            limits = (("virtual_mass_kg", 65.535), ("damping_ns_per_m", 6553.5),
                      ("stiffness_n_per_m", 65535.0))
            for name, limit in limits:
                if getattr(command, name) > limit:
                    raise ValueError(f"{name} above the CAN range ({limit})")
            frames.append((COMPLIANCE_MODE_ID, self._messages[COMPLIANCE_MODE_ID].encode(
                {"Enable": int(command.enable), "Counter": counter,
                 "VirtualMass": command.virtual_mass_kg, "Damping": command.damping_ns_per_m,
                 "Stiffness": command.stiffness_n_per_m},
                strict=False,
            )))
            return frames
        raise TypeError(f"not a command: {command!r}")


class CanCommandAssembler:
    """Turns command frames into `Command`s, pairing the two compliance frames by counter."""

    _COMMAND_IDS = frozenset(_COMMAND_SIGNALS)

    def __init__(self, protocol: CanProtocol) -> None:
        self._protocol = protocol
        self._pending_wrench: tuple[int, tuple[float, float, float], int, int] | None = None

    @classmethod
    def is_command_id(cls, frame_id: int) -> bool:
        return frame_id in cls._COMMAND_IDS

    def feed(self, frame_id: int, data: bytes | bytearray) -> tuple[int, Command] | None:
        """(counter, command) once a command is complete; None after a wrench frame."""
        if frame_id not in self._COMMAND_IDS:
            raise MalformedInput(Malformation.UNKNOWN_ID, f"0x{frame_id:X} is not a command")
        d = self._protocol.decode_signals(frame_id, data)
        counter = int(d["Counter"])
        try:
            if frame_id == QUICK_STOP_ID:
                return counter, QuickStop(int(d["Reason"]))
            if frame_id == HEARTBEAT_ID:
                return counter, Heartbeat(int(d["State"]))
            if frame_id == COMPLIANCE_WRENCH_ID:
                direction = (float(d["DirectionX"]), float(d["DirectionY"]),
                             float(d["DirectionZ"]))
                self._pending_wrench = (counter, direction, int(d["Segment"]), int(d["Disk"]))
                return None
            pending, self._pending_wrench = self._pending_wrench, None
            mass, damping = float(d["VirtualMass"]), float(d["Damping"])
            stiffness = float(d["Stiffness"])
            if not d["Enable"]:
                return counter, ComplianceMode(False, mass, damping, stiffness)
            if pending is None or pending[0] != counter:
                raise MalformedInput(
                    Malformation.INCOMPLETE, "compliance mode without its wrench frame"
                )
            _, direction, segment, disk = pending
            return counter, ComplianceMode(True, mass, damping, stiffness, direction, segment,
                                           disk)
        except ValueError as exc:
            raise MalformedInput(Malformation.BAD_VALUE, str(exc)) from exc


def _layout(message: Message) -> list[tuple[Any, ...]]:
    return sorted(
        (s.name, s.start, s.length, s.byte_order, s.is_signed, s.scale, s.offset)
        for s in message.signals
    )
