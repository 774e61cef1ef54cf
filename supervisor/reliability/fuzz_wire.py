"""Fuzz inputs and targets of crguard's wire formats: byte mutation, the UDP string-encoder
and command packets (generated field by field and mutated, with and without a repaired CRC),
the CAN decoders and the CAN and UDP receive drivers (which must count every frame or datagram
they read)."""

from __future__ import annotations

import contextlib
import socket
import time
import uuid
from collections.abc import Iterator
from typing import Any

import can
from hypothesis import strategies as st

from crguard.drivers.base import Driver, MalformedInput
from crguard.drivers.can_bus import CanBusConfig
from crguard.drivers.can_motor import CanMotorConfig, CanMotorDriver
from crguard.drivers.can_skin import CanSkinConfig, CanSkinDriver
from crguard.drivers.command_types import ComplianceMode, Heartbeat, QuickStop
from crguard.drivers.protocol_can import (
    MOTOR_STATE_BASE_ID,
    SKIN_DISK_BASE_ID,
    CanCommandAssembler,
    CanProtocol,
)
from crguard.drivers.protocol_udp import (
    COMMAND_BODY,
    COMMAND_MAGIC,
    PROTOCOL_VERSION,
    RECEIVE_BUFFER_SIZE,
    STRING_BODY,
    STRING_MAGIC,
    encode_command_packet,
    encode_string_packet,
)
from crguard.drivers.udp_strings import UdpStringEncoderConfig, UdpStringEncoderDriver

from .fuzz_runner import FuzzTarget


# -- byte and text mutation -----------------------------------------------------------------
@st.composite
def mutated_bytes(draw: st.DrawFn, seed: bytes, max_edits: int = 4) -> bytes:
    """`seed` after 1…`max_edits` edits: bit flips, byte overwrites with boundary values,
    insertions, deletions, duplicated spans and truncation."""
    data = bytearray(seed)
    for _ in range(draw(st.integers(1, max_edits))):
        n = len(data)
        op = draw(st.sampled_from(("flip", "set", "insert", "delete", "dup", "truncate")))
        at = draw(st.integers(0, max(0, n - 1)))
        if op == "flip" and n:
            data[at] ^= 1 << draw(st.integers(0, 7))
        elif op == "set" and n:
            data[at] = draw(st.sampled_from((0x00, 0x01, 0x7F, 0x80, 0xFF, 0x0A, 0x22, 0x3A)))
        elif op == "insert":
            data[at:at] = draw(st.binary(min_size=1, max_size=16))
        elif op == "delete" and n:
            del data[at:at + draw(st.integers(1, 16))]
        elif op == "dup" and n:
            span = data[at:at + draw(st.integers(1, 32))]
            data[at:at] = span
        elif op == "truncate":
            del data[at:]
    return bytes(data)


_CRC_SIZE = 4


def _with_crc(body: bytes) -> bytes:
    """`body` (all but the trailing CRC-32) with its CRC appended, as the senders do."""
    import zlib

    return body + zlib.crc32(body).to_bytes(_CRC_SIZE, "little")


def _resealed(packet: st.SearchStrategy[bytes]) -> st.SearchStrategy[bytes]:
    """Mutated packets with a valid CRC over their mutated body, so the decode goes past the
    CRC check to the fields (a packet of under 4 bytes is left as it is)."""
    return packet.map(lambda b: _with_crc(b[:-_CRC_SIZE]) if len(b) > _CRC_SIZE else b)


u32 = st.integers(0, 2**32 - 1)
u64 = st.integers(0, 2**64 - 1)
i32 = st.integers(-(2**31), 2**31 - 1)
f32 = st.floats(width=32)  # NaN and ±inf included


def string_packet_fields() -> st.SearchStrategy[bytes]:
    """String-encoder packets packed field by field with any value each field's type holds
    (version, flags and reserved too), with a valid CRC."""
    return st.builds(
        lambda v, fl, r, seq, t, c: _with_crc(STRING_BODY.pack(STRING_MAGIC, v, fl, r, seq, t,
                                                               *c)),
        st.sampled_from((PROTOCOL_VERSION, PROTOCOL_VERSION, 0, 2, 255)), st.integers(0, 255),
        st.sampled_from((0, 0, 0, 1, 0xFFFF)), u32, u64, st.tuples(i32, i32, i32, i32))


def command_packet_fields() -> st.SearchStrategy[bytes]:
    """Command packets packed field by field (any kind, code, float incl. NaN/inf), valid CRC."""
    return st.builds(
        lambda kind, r, seq, t, code, seg, disk, fs: _with_crc(COMMAND_BODY.pack(
            COMMAND_MAGIC, PROTOCOL_VERSION, kind, r, seq, t, code, seg, disk, *fs)),
        st.sampled_from((1, 2, 3, 0, 4, 255)), st.sampled_from((0, 0, 0, 1)), u32, u64,
        st.integers(0, 0xFFFF), st.integers(0, 255), st.integers(0, 255),
        st.tuples(f32, f32, f32, f32, f32, f32))


_STRING_SEED = encode_string_packet(7, 1000, (1, -2, 3, -4), 0b0101)
_COMMAND_SEEDS = [encode_command_packet(7, 1000, c) for c in (
    Heartbeat(1), QuickStop(3), ComplianceMode(True, 1.0, 20.0, 0.0, (0.0, 0.0, 1.0), 1, 4),
    ComplianceMode(False))]


def udp_string_inputs() -> st.SearchStrategy[bytes]:
    """Datagrams for the string-encoder decoder: random bytes, field-level packets, and
    mutated valid packets with and without a repaired CRC."""
    mutated = mutated_bytes(_STRING_SEED)
    return st.one_of(st.binary(max_size=96), string_packet_fields(), mutated,
                     _resealed(mutated))


def udp_command_inputs() -> st.SearchStrategy[bytes]:
    """Datagrams for the command decoder (the simulated robot's and a controller's input)."""
    mutated = st.sampled_from(_COMMAND_SEEDS).flatmap(mutated_bytes)
    return st.one_of(st.binary(max_size=96), command_packet_fields(), mutated,
                     _resealed(mutated))


# -- CAN ------------------------------------------------------------------------------------
def can_frames(protocol: CanProtocol) -> st.SearchStrategy[tuple[int, bytes]]:
    """(identifier, payload) pairs: crguard's identifiers with payloads of their length or any
    other, and any 11-bit identifier."""
    known = sorted(protocol.frame_ids)
    frame_id = st.one_of(st.sampled_from(known), st.integers(0, 0x7FF))
    return st.tuples(frame_id, st.binary(max_size=8)) | st.sampled_from(known).flatmap(
        lambda fid: st.tuples(st.just(fid), st.binary(min_size=protocol.expected_dlc(fid),
                                                      max_size=protocol.expected_dlc(fid))))


def can_protocol_target() -> FuzzTarget:
    """The CAN decoders (motor state, skin disk, command assembly, generic signals)."""
    protocol = CanProtocol()
    assembler = CanCommandAssembler(protocol)

    def feed(frame: tuple[int, bytes]) -> None:
        frame_id, data = frame
        if MOTOR_STATE_BASE_ID <= frame_id < SKIN_DISK_BASE_ID:
            protocol.decode_motor_state(frame_id, bytearray(data))
        elif SKIN_DISK_BASE_ID <= frame_id < SKIN_DISK_BASE_ID + 0x100:
            protocol.decode_skin_disk(frame_id, bytearray(data))
        elif CanCommandAssembler.is_command_id(frame_id):
            assembler.feed(frame_id, bytearray(data))
        else:
            protocol.decode_signals(frame_id, bytearray(data))

    return FuzzTarget("can_frames", can_frames(protocol), feed, (MalformedInput,))


def bus_messages(protocol: CanProtocol) -> st.SearchStrategy[list[can.Message]]:
    """Batches of python-can messages as a bus delivers them: data frames of crguard's ids and
    others, extended ids, remote and error frames, any length 0…8."""
    def message(frame: tuple[int, bytes], extended: bool, remote: bool, error: bool,
                high: int) -> can.Message:
        frame_id, data = frame
        return can.Message(arbitration_id=frame_id | (high << 11 if extended else 0),
                           is_extended_id=extended, is_remote_frame=remote,
                           is_error_frame=error, data=data, dlc=len(data), check=False)

    weighted = st.sampled_from((False, False, False, True))
    one = st.builds(message, can_frames(protocol), weighted, weighted, weighted,
                    st.integers(0, 2**18 - 1))
    return st.lists(one, min_size=1, max_size=8)


def _counts_add_up(driver: Driver[Any]) -> bool:
    c = driver.counters
    return c.received == c.accepted + c.dropped and c.dropped == c.malformed + c.late


@contextlib.contextmanager
def can_driver_target() -> Iterator[FuzzTarget]:
    """The CAN receive drivers (motor, skin) on a python-can `virtual` bus of their own; each
    input is a batch of frames sent on the bus, then one poll of both drivers."""
    bus = CanBusConfig(interface="virtual", channel=f"crguard-fuzz-{uuid.uuid4().hex[:8]}")
    motor = CanMotorDriver(CanMotorConfig(bus=bus, axes=(0, 1, 2, 3)))
    skin = CanSkinDriver(CanSkinConfig(bus=bus, disks=tuple(range(6))))
    with motor, skin, bus.open_bus() as sender:
        def feed(batch: list[can.Message]) -> bool:
            for msg in batch:
                sender.send(msg)
            motor.poll()
            skin.poll()
            return _counts_add_up(motor) and _counts_add_up(skin)

        def counters() -> dict[str, int]:
            both = (motor.counters_dict(), skin.counters_dict())
            return {k: both[0][k] + both[1][k] for k in both[0]}

        yield FuzzTarget("can_drivers", bus_messages(motor.protocol), feed, counters=counters)


@contextlib.contextmanager
def udp_driver_target() -> Iterator[FuzzTarget]:
    """The string-encoder receive driver on a loopback UDP socket; each input is a few
    datagrams (fuzzed packets, some larger than the receive buffer), then polls until the
    driver has read them all."""
    driver = UdpStringEncoderDriver(UdpStringEncoderConfig(bind_host="127.0.0.1", bind_port=0))
    big = st.binary(min_size=RECEIVE_BUFFER_SIZE - 8, max_size=RECEIVE_BUFFER_SIZE + 64)
    datagrams = st.lists(udp_string_inputs() | big, min_size=1, max_size=4)
    with driver, socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sender:
        address = driver.bound_address

        def feed(batch: list[bytes]) -> bool:
            before = driver.counters.received
            for datagram in batch:
                sender.sendto(datagram, address)
            deadline = time.monotonic() + 1.0
            while driver.counters.received - before < len(batch):
                driver.poll()
                if time.monotonic() > deadline:
                    return False  # a datagram sent on loopback was never counted
            return _counts_add_up(driver)

        yield FuzzTarget("udp_driver", datagrams, feed, counters=driver.counters_dict)
