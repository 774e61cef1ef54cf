"""UDP protocol: round trips (hypothesis), the documented byte layout, each malformation."""

from __future__ import annotations

import math
import struct
import zlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crguard.drivers.base import Malformation, MalformedInput
from crguard.drivers.command_types import ComplianceMode, Heartbeat, QuickStop
from crguard.drivers.protocol_udp import (
    COMMAND_PACKET_SIZE,
    STRING_PACKET_SIZE,
    decode_command_packet,
    decode_string_packet,
    encode_command_packet,
    encode_string_packet,
)

u32 = st.integers(0, 2**32 - 1)
u64 = st.integers(0, 2**64 - 1)
i32 = st.integers(-(2**31), 2**31 - 1)

# Deterministic examples (same on every run and machine); no deadline on slow CI machines.
DETERMINISTIC = settings(derandomize=True, database=None, deadline=None)


@DETERMINISTIC
@given(u32, u64, st.tuples(i32, i32, i32, i32), st.integers(0, 15))
def test_string_packet_round_trips(seq: int, t_us: int, counts: tuple[int, int, int, int],
                                   flags: int) -> None:
    data = encode_string_packet(seq, t_us, counts, flags)
    assert len(data) == STRING_PACKET_SIZE == 40
    packet = decode_string_packet(data)
    assert (packet.seq, packet.t_us, packet.counts, packet.fault_flags) == (seq, t_us, counts,
                                                                            flags)


def test_string_packet_matches_documented_layout() -> None:
    data = encode_string_packet(0x01020304, 0x1122334455667788, (1, -2, 3, -4), fault_flags=0b0101)
    body = (b"CRSE" + bytes([1, 0b0101, 0, 0]) + bytes.fromhex("04030201")
            + bytes.fromhex("8877665544332211") + struct.pack("<4i", 1, -2, 3, -4))
    assert data == body + struct.pack("<I", zlib.crc32(body))


unit = st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(
    lambda v: math.sqrt(sum(c * c for c in v)) > 1e-3
).map(lambda v: tuple(c / math.sqrt(sum(x * x for x in v)) for c in v))
non_negative = st.floats(0.0, 1e6, allow_nan=False)
commands = st.one_of(
    st.builds(QuickStop, st.integers(0, 255)),
    st.builds(Heartbeat, st.integers(0, 255)),
    st.builds(ComplianceMode, st.just(True), non_negative, non_negative, non_negative, unit,
              st.integers(0, 15), st.integers(0, 15)),
    st.builds(ComplianceMode, st.just(False)),
)


def _f32(x: float) -> float:
    return float(struct.unpack("<f", struct.pack("<f", x))[0])


@DETERMINISTIC
@given(u32, u64, commands)
def test_command_packet_round_trips(seq: int, t_us: int, command: object) -> None:
    data = encode_command_packet(seq, t_us, command)
    assert len(data) == COMMAND_PACKET_SIZE == 52
    packet = decode_command_packet(data)
    assert (packet.seq, packet.t_us) == (seq, t_us)
    if isinstance(command, ComplianceMode):
        expected = ComplianceMode(command.enable, _f32(command.virtual_mass_kg),
                                  _f32(command.damping_ns_per_m), _f32(command.stiffness_n_per_m),
                                  tuple(_f32(c) for c in command.direction),
                                  command.segment, command.disk)
        assert packet.command == expected
    else:
        assert packet.command == command
    assert decode_command_packet(encode_command_packet(seq, t_us, packet.command)) == packet


def _recrc(data: bytearray) -> bytes:
    struct.pack_into("<I", data, len(data) - 4, zlib.crc32(bytes(data[:-4])))
    return bytes(data)


GOOD_STRING = encode_string_packet(7, 1000, (1, 2, 3, 4))
GOOD_COMMAND = encode_command_packet(7, 1000, Heartbeat(1))


def _with(data: bytes, offset: int, value: bytes) -> bytearray:
    b = bytearray(data)
    b[offset:offset + len(value)] = value
    return b


MALFORMED_STRINGS = {
    "empty": (b"", Malformation.TRUNCATED),
    "header only": (GOOD_STRING[:5], Malformation.TRUNCATED),
    "truncated": (GOOD_STRING[:-1], Malformation.TRUNCATED),
    "oversized": (GOOD_STRING + b"\0", Malformation.OVERSIZED),
    "bad magic": (_recrc(_with(GOOD_STRING, 0, b"XRSE")), Malformation.BAD_MAGIC),
    "command magic": (GOOD_COMMAND, Malformation.BAD_MAGIC),
    "wrong version": (_recrc(_with(GOOD_STRING, 4, b"\x02")), Malformation.BAD_VERSION),
    "bad crc": (bytes(_with(GOOD_STRING, 20, b"\x09")), Malformation.BAD_CRC),
    "reserved set": (_recrc(_with(GOOD_STRING, 6, b"\x01")), Malformation.BAD_VALUE),
    "unknown flag bit": (_recrc(_with(GOOD_STRING, 5, b"\x10")), Malformation.BAD_VALUE),
}


@pytest.mark.parametrize("case", sorted(MALFORMED_STRINGS))
def test_malformed_string_packet_is_rejected_with_its_reason(case: str) -> None:
    data, reason = MALFORMED_STRINGS[case]
    with pytest.raises(MalformedInput) as info:
        decode_string_packet(data)
    assert info.value.reason is reason


MALFORMED_COMMANDS = {
    "truncated": (GOOD_COMMAND[:30], Malformation.TRUNCATED),
    "oversized": (GOOD_COMMAND + b"\0\0", Malformation.OVERSIZED),
    "bad magic": (GOOD_STRING, Malformation.BAD_MAGIC),
    "wrong version": (_recrc(_with(GOOD_COMMAND, 4, b"\x00")), Malformation.BAD_VERSION),
    "bad crc": (bytes(_with(GOOD_COMMAND, 0x30, b"\x00\x00\x00\x00")), Malformation.BAD_CRC),
    "unknown kind": (_recrc(_with(GOOD_COMMAND, 5, b"\x09")), Malformation.BAD_KIND),
    "reserved set": (_recrc(_with(GOOD_COMMAND, 7, b"\x80")), Malformation.BAD_VALUE),
    "nan damping": (
        _recrc(_with(encode_command_packet(1, 1, ComplianceMode(False)), 28,
                     struct.pack("<f", math.nan))),
        Malformation.BAD_VALUE,
    ),
    "compliance without unit direction": (
        _recrc(_with(encode_command_packet(1, 1, ComplianceMode(False)), 20, b"\x01\x00")),
        Malformation.BAD_VALUE,
    ),
}


@pytest.mark.parametrize("case", sorted(MALFORMED_COMMANDS))
def test_malformed_command_packet_is_rejected_with_its_reason(case: str) -> None:
    data, reason = MALFORMED_COMMANDS[case]
    with pytest.raises(MalformedInput) as info:
        decode_command_packet(data)
    assert info.value.reason is reason


@DETERMINISTIC
@given(st.binary(max_size=80))
def test_random_bytes_never_raise_anything_but_malformed(data: bytes) -> None:
    for decode in (decode_string_packet, decode_command_packet):
        try:
            decode(data)
        except MalformedInput:
            pass


@pytest.mark.parametrize(
    ("seq", "t_us", "counts"),
    [(-1, 0, (0, 0, 0, 0)), (2**32, 0, (0, 0, 0, 0)), (0, -1, (0, 0, 0, 0)),
     (0, 0, (2**31, 0, 0, 0)), (0, 0, (0, 0, 0))],
)
def test_encoder_refuses_values_the_layout_cannot_carry(seq: int, t_us: int,
                                                        counts: tuple[int, ...]) -> None:
    with pytest.raises(ValueError):
        encode_string_packet(seq, t_us, counts)


def test_command_values_are_validated_at_construction() -> None:
    with pytest.raises(ValueError, match="unit direction"):
        ComplianceMode(True, 1.0, 1.0, 0.0, (1.0, 1.0, 0.0))
    with pytest.raises(ValueError, match="damping"):
        ComplianceMode(False, 1.0, -1.0)
    with pytest.raises(ValueError):
        QuickStop(256)


@DETERMINISTIC
@given(st.integers(0, STRING_PACKET_SIZE - 1), st.integers(1, 255))
def test_any_single_byte_corruption_is_rejected(offset: int, flip: int) -> None:
    data = bytearray(GOOD_STRING)
    data[offset] ^= flip
    with pytest.raises(MalformedInput):
        decode_string_packet(data)
    command = bytearray(GOOD_COMMAND)
    command[offset] ^= flip
    with pytest.raises(MalformedInput):
        decode_command_packet(command)
