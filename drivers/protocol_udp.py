"""UDP wire protocols: string-encoder packets (robot → host) and command packets (host → robot).

Encoders and decoders live together so the simulated robot and the hardware drivers run the
same code. Layouts (little-endian, `struct`-based) are documented byte by byte in
configs/protocols/udp_strings.md; times are microseconds on the sender's clock, counts raw.
Decoders raise `MalformedInput` with a `Malformation` reason and never anything else.
"""

from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass

from .base import Malformation, MalformedInput
from .command_types import Command, ComplianceMode, Heartbeat, QuickStop

PROTOCOL_VERSION = 1

STRING_MAGIC = b"CRSE"
STRING_BODY = struct.Struct("<4sBBHIQ4i")
"""magic, version, fault flags, reserved, seq u32, t_us u64, four encoder counts i32."""
STRING_ENCODERS = 4
STRING_PACKET_SIZE = STRING_BODY.size + 4  # + CRC-32

COMMAND_MAGIC = b"CRCM"
COMMAND_BODY = struct.Struct("<4sBBHIQHBB6f")
"""magic, version, kind, reserved, seq u32, t_us u64, code u16, segment u8, disk u8,
mass kg, damping N·s/m, stiffness N/m, direction x y z (f32)."""
COMMAND_PACKET_SIZE = COMMAND_BODY.size + 4

KIND_HEARTBEAT = 1
KIND_QUICK_STOP = 2
KIND_COMPLIANCE = 3

_CRC = struct.Struct("<I")
_HEADER = struct.Struct("<4sB")
_U32 = 0xFFFF_FFFF
_U64 = 0xFFFF_FFFF_FFFF_FFFF
_I32_MIN, _I32_MAX = -(2**31), 2**31 - 1

RECEIVE_BUFFER_SIZE = 2048
"""Receive-buffer size: larger than any valid packet so an oversized datagram is detected."""


@dataclass(frozen=True, slots=True)
class StringPacket:
    """One decoded string-encoder packet: raw counts and per-encoder fault bits."""

    seq: int
    t_us: int
    counts: tuple[int, int, int, int]
    fault_flags: int = 0


@dataclass(frozen=True, slots=True)
class CommandPacket:
    """One decoded command packet."""

    seq: int
    t_us: int
    command: Command


def _check_seq_time(seq: int, t_us: int) -> None:
    if not 0 <= seq <= _U32:
        raise ValueError(f"seq must be a u32, got {seq}")
    if not 0 <= t_us <= _U64:
        raise ValueError(f"t_us must be a u64, got {t_us}")


def encode_string_packet_into(
    buffer: bytearray,
    seq: int,
    t_us: int,
    counts: Sequence[int],
    fault_flags: int = 0,
) -> int:
    """Pack a string-encoder packet into `buffer` (>= STRING_PACKET_SIZE); returns its size."""
    _check_seq_time(seq, t_us)
    if len(counts) != STRING_ENCODERS:
        raise ValueError(f"need {STRING_ENCODERS} encoder counts, got {len(counts)}")
    c0, c1, c2, c3 = counts
    for c in (c0, c1, c2, c3):
        if not _I32_MIN <= c <= _I32_MAX:
            raise ValueError(f"encoder count {c} does not fit an i32")
    if not 0 <= fault_flags <= 0x0F:
        raise ValueError("fault_flags has one bit per encoder (0..15)")
    STRING_BODY.pack_into(
        buffer, 0, STRING_MAGIC, PROTOCOL_VERSION, fault_flags, 0, seq, t_us, c0, c1, c2, c3
    )
    crc = zlib.crc32(memoryview(buffer)[: STRING_BODY.size])
    _CRC.pack_into(buffer, STRING_BODY.size, crc)
    return STRING_PACKET_SIZE


def encode_string_packet(
    seq: int, t_us: int, counts: Sequence[int], fault_flags: int = 0
) -> bytes:
    """A complete string-encoder packet as bytes."""
    buffer = bytearray(STRING_PACKET_SIZE)
    encode_string_packet_into(buffer, seq, t_us, counts, fault_flags)
    return bytes(buffer)


def _check_frame(
    data: bytes | bytearray | memoryview, n: int, magic: bytes, size: int, body: int
) -> None:
    """Length, magic, version and CRC checks shared by both packet kinds."""
    if n < _HEADER.size:
        raise MalformedInput(Malformation.TRUNCATED, f"{n} bytes")
    got_magic, version = _HEADER.unpack_from(data, 0)
    if got_magic != magic:
        raise MalformedInput(Malformation.BAD_MAGIC, repr(got_magic))
    if version != PROTOCOL_VERSION:
        raise MalformedInput(Malformation.BAD_VERSION, str(version))
    if n < size:
        raise MalformedInput(Malformation.TRUNCATED, f"{n} of {size} bytes")
    if n > size:
        raise MalformedInput(Malformation.OVERSIZED, f"{n} of {size} bytes")
    (crc,) = _CRC.unpack_from(data, body)
    if zlib.crc32(memoryview(data)[:body]) != crc:
        raise MalformedInput(Malformation.BAD_CRC)


def decode_string_packet(
    data: bytes | bytearray | memoryview, n: int | None = None
) -> StringPacket:
    """Validate and decode the first `n` bytes of `data` (all of it when `n` is None)."""
    if n is None:
        n = len(data)
    _check_frame(data, n, STRING_MAGIC, STRING_PACKET_SIZE, STRING_BODY.size)
    _, _, flags, reserved, seq, t_us, c0, c1, c2, c3 = STRING_BODY.unpack_from(data, 0)
    if reserved or flags > 0x0F:
        raise MalformedInput(Malformation.BAD_VALUE, "reserved bits set")
    return StringPacket(seq, t_us, (c0, c1, c2, c3), flags)


def encode_command_packet_into(buffer: bytearray, seq: int, t_us: int, command: Command) -> int:
    """Pack a command packet into `buffer` (>= COMMAND_PACKET_SIZE); returns its size."""
    _check_seq_time(seq, t_us)
    if isinstance(command, Heartbeat):
        fields = (KIND_HEARTBEAT, int(command.state), 0, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    elif isinstance(command, QuickStop):
        fields = (KIND_QUICK_STOP, int(command.reason), 0, 0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    elif isinstance(command, ComplianceMode):
        dx, dy, dz = command.direction
        fields = (
            KIND_COMPLIANCE,
            int(command.enable),
            command.segment,
            command.disk,
            command.virtual_mass_kg,
            command.damping_ns_per_m,
            command.stiffness_n_per_m,
            dx,
            dy,
            dz,
        )
    else:
        raise TypeError(f"not a command: {command!r}")
    try:
        COMMAND_BODY.pack_into(buffer, 0, COMMAND_MAGIC, PROTOCOL_VERSION, fields[0], 0, seq,
                               t_us, *fields[1:])
    except (struct.error, OverflowError) as exc:
        raise ValueError(f"command does not fit the packet: {exc}") from exc
    crc = zlib.crc32(memoryview(buffer)[: COMMAND_BODY.size])
    _CRC.pack_into(buffer, COMMAND_BODY.size, crc)
    return COMMAND_PACKET_SIZE


def encode_command_packet(seq: int, t_us: int, command: Command) -> bytes:
    """A complete command packet as bytes."""
    buffer = bytearray(COMMAND_PACKET_SIZE)
    encode_command_packet_into(buffer, seq, t_us, command)
    return bytes(buffer)


def decode_command_packet(
    data: bytes | bytearray | memoryview, n: int | None = None
) -> CommandPacket:
    """Validate and decode the first `n` bytes of `data` (all of it when `n` is None)."""
    if n is None:
        n = len(data)
    _check_frame(data, n, COMMAND_MAGIC, COMMAND_PACKET_SIZE, COMMAND_BODY.size)
    (_, _, kind, reserved, seq, t_us, code, segment, disk,
     mass, damping, stiffness, dx, dy, dz) = COMMAND_BODY.unpack_from(data, 0)
    if reserved:
        raise MalformedInput(Malformation.BAD_VALUE, "reserved bits set")
    command: Command
    try:
        if kind == KIND_HEARTBEAT:
            command = Heartbeat(code)
        elif kind == KIND_QUICK_STOP:
            command = QuickStop(code)
        elif kind == KIND_COMPLIANCE:
            if code > 1:
                raise ValueError(f"compliance enable must be 0 or 1, got {code}")
            if not all(math.isfinite(v) for v in (mass, damping, stiffness, dx, dy, dz)):
                raise ValueError("non-finite compliance parameter")
            command = ComplianceMode(bool(code), mass, damping, stiffness, (dx, dy, dz),
                                     segment, disk)
        else:
            raise MalformedInput(Malformation.BAD_KIND, str(kind))
    except ValueError as exc:
        raise MalformedInput(Malformation.BAD_VALUE, str(exc)) from exc
    return CommandPacket(seq, t_us, command)
