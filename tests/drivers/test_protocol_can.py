"""CAN protocol from the DBC: round trips (hypothesis), id map, each malformation, DBC checks."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from crguard.drivers.base import DriverConfigError, Malformation, MalformedInput
from crguard.drivers.command_types import ComplianceMode, Heartbeat, QuickStop
from crguard.drivers.protocol_can import (
    COMPLIANCE_MODE_ID,
    COMPLIANCE_WRENCH_ID,
    DEFAULT_DBC_PATH,
    HEARTBEAT_ID,
    QUICK_STOP_ID,
    CanCommandAssembler,
    CanProtocol,
    MotorFrame,
    MotorStatus,
    SignalSlicer,
    SkinFrame,
    load_database,
)

# Deterministic examples (same on every run and machine); no deadline on slow CI machines.
DETERMINISTIC = settings(derandomize=True, database=None, deadline=None)


@pytest.fixture(scope="module")
def protocol() -> CanProtocol:
    return CanProtocol()


def test_dbc_ids_are_standard_and_documented() -> None:
    db = load_database(DEFAULT_DBC_PATH)
    assert all(not m.is_extended_frame and m.frame_id < 0x800 for m in db.messages)
    text = DEFAULT_DBC_PATH.read_text()
    for needle in ("0x010 CRG_QuickStop", "0x100+axis", "0x200+disk", "Identifier map"):
        assert needle in text
    assert all(m.comment for m in db.messages)


@DETERMINISTIC
@given(st.integers(0, 15), st.integers(-(2**31), 2**31 - 1),
       st.floats(-32.767, 32.767), st.integers(0, 15), st.integers(0, 255))
def test_motor_state_round_trips(axis: int, counts: int, current: float, status: int,
                                 counter: int) -> None:
    protocol = CanProtocol()
    frame_id, data = protocol.encode_motor_state(axis, counts, current, status, counter)
    assert frame_id == 0x100 + axis and len(data) == 8
    frame = protocol.decode_motor_state(frame_id, data)
    assert (frame.axis, frame.counts, frame.status, frame.counter) == (
        axis, counts, MotorStatus(status), counter)
    assert abs(frame.current_a - current) <= 0.0005 + 1e-9


@DETERMINISTIC
@given(st.integers(0, 15), st.booleans(), st.booleans(),
       st.one_of(st.floats(0.0, 0.65534), st.just(math.inf)), st.floats(0.0, 655.34),
       st.integers(0, 255))
def test_skin_disk_round_trips(disk: int, contact: bool, fault: bool, proximity: float,
                               force: float, counter: int) -> None:
    protocol = CanProtocol()
    frame_id, data = protocol.encode_skin_disk(disk, contact, proximity, force, fault, counter)
    assert frame_id == 0x200 + disk and len(data) == 6
    frame = protocol.decode_skin_disk(frame_id, data)
    assert (frame.disk, frame.contact, frame.sensor_fault, frame.counter) == (
        disk, contact, fault, counter)
    if math.isinf(proximity):
        assert math.isinf(frame.proximity_m)
    else:
        assert abs(frame.proximity_m - proximity) <= 5e-6 + 1e-12
    assert abs(frame.force_n - force) <= 0.005 + 1e-9


def _exactly(values: dict[str, Any]) -> dict[str, tuple[type, str]]:
    """Values with their types and exact reprs (a float's repr round-trips its bits)."""
    return {k: (type(v), repr(v)) for k, v in values.items()}


def _cantools_motor(protocol: CanProtocol, frame_id: int, data: bytes) -> MotorFrame:
    """The motor frame as decoded before the slicers: cantools' decode of the DBC message."""
    d = load_database(protocol.dbc_path).get_message_by_frame_id(frame_id).decode(
        data, decode_choices=False)
    status = MotorStatus(d["Enabled"] | d["Fault"] << 1 | d["CurrentLimited"] << 2
                         | d["QuickStopActive"] << 3)
    return MotorFrame(frame_id - 0x100, int(d["EncoderCounts"]), float(d["Current"]), status,
                      int(d["Counter"]))


def _cantools_skin(protocol: CanProtocol, frame_id: int, data: bytes) -> SkinFrame:
    d = load_database(protocol.dbc_path).get_message_by_frame_id(frame_id).decode(
        data, decode_choices=False)
    proximity = math.inf if d["Proximity"] >= 655.35 - 0.005 else d["Proximity"] * 1e-3
    return SkinFrame(frame_id - 0x200, bool(d["Contact"]), bool(d["SensorFault"]), proximity,
                     float(d["Force"]), int(d["Counter"]))


_FRAME_IDS = sorted(m.frame_id for m in load_database(DEFAULT_DBC_PATH).messages)


@DETERMINISTIC
@given(st.sampled_from(_FRAME_IDS), st.data())
def test_slicers_equal_cantools_on_every_payload(frame_id: int, data: st.DataObject) -> None:
    """Every crguard frame, any payload of its length: the slicer's signals are cantools'
    decode of the DBC, value for value, type for type, bit for bit."""
    protocol = CanProtocol()
    message = load_database(DEFAULT_DBC_PATH).get_message_by_frame_id(frame_id)
    payload = data.draw(st.binary(min_size=message.length, max_size=message.length))
    got = protocol.decode_signals(frame_id, bytearray(payload))
    assert _exactly(got) == _exactly(message.decode(payload, decode_choices=False))
    assert list(got) == [s.name for s in message.signals]
    if 0x100 <= frame_id < 0x110:
        assert repr(protocol.decode_motor_state(frame_id, payload)) == repr(
            _cantools_motor(protocol, frame_id, payload))
    if 0x200 <= frame_id < 0x210:
        assert repr(protocol.decode_skin_disk(frame_id, payload)) == repr(
            _cantools_skin(protocol, frame_id, payload))


@DETERMINISTIC
@given(st.integers(0, 15), st.integers(-(2**31), 2**31 - 1), st.integers(-(2**15), 2**15 - 1),
       st.integers(0, 15), st.integers(0, 255))
def test_motor_frames_equal_cantools_over_the_signal_ranges(
        axis: int, counts: int, current_raw: int, status: int, counter: int) -> None:
    """Raw values over each motor signal's whole range (ends included), encoded by cantools."""
    protocol = CanProtocol()
    frame_id = 0x100 + axis
    message = load_database(DEFAULT_DBC_PATH).get_message_by_frame_id(frame_id)
    payload = message.encode(
        {"EncoderCounts": counts, "Current": current_raw, "Enabled": status & 1,
         "Fault": status >> 1 & 1, "CurrentLimited": status >> 2 & 1,
         "QuickStopActive": status >> 3 & 1, "Counter": counter}, scaling=False)
    frame = protocol.decode_motor_state(frame_id, bytearray(payload))
    assert repr(frame) == repr(_cantools_motor(protocol, frame_id, payload))
    assert (frame.counts, frame.status, frame.counter) == (counts, MotorStatus(status), counter)


@DETERMINISTIC
@given(st.integers(0, 15), st.booleans(), st.booleans(), st.integers(0, 2**16 - 1),
       st.integers(0, 2**16 - 1), st.integers(0, 255))
def test_skin_frames_equal_cantools_over_the_signal_ranges(
        disk: int, contact: bool, fault: bool, proximity_raw: int, force_raw: int,
        counter: int) -> None:
    protocol = CanProtocol()
    frame_id = 0x200 + disk
    message = load_database(DEFAULT_DBC_PATH).get_message_by_frame_id(frame_id)
    payload = message.encode(
        {"Contact": int(contact), "SensorFault": int(fault), "Counter": counter,
         "Proximity": proximity_raw, "Force": force_raw}, scaling=False)
    frame = protocol.decode_skin_disk(frame_id, bytearray(payload))
    assert repr(frame) == repr(_cantools_skin(protocol, frame_id, payload))


_MIXED_DBC = """VERSION ""

NS_ :

BS_:

BU_: A

BO_ 100 Mixed: 8 A
 SG_ BigSigned : 7|12@0- (0.5,-3) [-1024|1023] "" A
 SG_ BigUnsigned : 11|9@0+ (1,0) [0|511] "" A
 SG_ LittleScaled : 24|13@1- (0.25,10) [-1014|1033] "" A
 SG_ Choice : 40|3@1+ (1,0) [0|7] "" A
 SG_ IntScaled : 43|5@1+ (2,1) [1|63] "" A
 SG_ Tail : 48|16@1+ (0.001,0) [0|65.535] "" A

BO_ 101 WithFloat: 8 A
 SG_ Value : 0|32@1- (1,0) [0|0] "" A
 SG_ Byte : 32|8@1+ (1,0) [0|255] "" A

BO_ 102 Muxed: 4 A
 SG_ Mux M : 0|8@1+ (1,0) [0|255] "" A
 SG_ Low m0 : 8|16@1+ (1,0) [0|65535] "" A
 SG_ Wide m1 : 8|24@1- (0.1,0) [0|0] "" A

VAL_ 100 Choice 0 "Off" 1 "On" 2 "Fault" ;
SIG_VALTYPE_ 101 Value : 1;
"""


@DETERMINISTIC
@given(st.binary(min_size=8, max_size=8))
def test_slicer_covers_motorola_signed_scaled_and_choice_signals(payload: bytes) -> None:
    """Beyond the crguard layouts: big-endian, signed, integer and float scaling, value
    choices (off, as the protocol decodes); float signals and multiplexed messages go through
    cantools itself."""
    db = cantools.database.load_string(_MIXED_DBC, database_format="dbc")
    mixed = db.get_message_by_name("Mixed")
    slicer = SignalSlicer(mixed)
    assert slicer.sliced
    want = mixed.decode(payload, decode_choices=False)
    assert _exactly(dict(zip(slicer.names, slicer(payload), strict=True))) == _exactly(want)
    with_float = SignalSlicer(db.get_message_by_name("WithFloat"))
    assert not with_float.sliced
    assert _exactly(dict(zip(with_float.names, with_float(payload), strict=True))) == _exactly(
        db.get_message_by_name("WithFloat").decode(payload, decode_choices=False))
    muxed = db.get_message_by_name("Muxed")
    slicer = SignalSlicer(muxed, ["Mux"])
    assert not slicer.sliced
    short = payload[:4]
    if short[0] in (0, 1):
        assert slicer(short) == (muxed.decode(short, decode_choices=False)["Mux"],)
    else:
        with pytest.raises(Exception):  # noqa: B017 - cantools' own error for an unknown mux
            muxed.decode(short, decode_choices=False)
        with pytest.raises(Exception):  # noqa: B017
            slicer(short)


def test_skin_beyond_range_is_nothing_in_range_and_force_saturates(protocol: CanProtocol) -> None:
    frame = protocol.decode_skin_disk(*protocol.encode_skin_disk(0, True, 2.0, 1e4))
    assert math.isinf(frame.proximity_m) and frame.force_n == pytest.approx(655.35)


unit = st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1)).filter(
    lambda v: math.sqrt(sum(c * c for c in v)) > 1e-2
).map(lambda v: tuple(c / math.sqrt(sum(x * x for x in v)) for c in v))
commands = st.one_of(
    st.builds(QuickStop, st.integers(0, 255)),
    st.builds(Heartbeat, st.integers(0, 255)),
    st.builds(ComplianceMode, st.just(True), st.floats(0, 65.535), st.floats(0, 6553.5),
              st.floats(0, 65535), unit, st.integers(0, 15), st.integers(0, 15)),
    st.builds(ComplianceMode, st.just(False), st.floats(0, 65.535)),
)


@DETERMINISTIC
@given(commands, st.integers(0, 255))
def test_commands_round_trip(command: object, counter: int) -> None:
    protocol = CanProtocol()
    assembler = CanCommandAssembler(protocol)
    frames = protocol.encode_command(command, counter)
    results = [assembler.feed(fid, data) for fid, data in frames]
    assert results[:-1] == [None] * (len(frames) - 1)
    done = results[-1]
    assert done is not None and done[0] == counter
    got = done[1]
    assert type(got) is type(command)
    if isinstance(command, ComplianceMode):
        assert isinstance(got, ComplianceMode)
        assert got.enable == command.enable
        assert got.virtual_mass_kg == pytest.approx(command.virtual_mass_kg, abs=0.0005)
        assert got.damping_ns_per_m == pytest.approx(command.damping_ns_per_m, abs=0.05)
        assert got.stiffness_n_per_m == pytest.approx(command.stiffness_n_per_m, abs=0.5)
        if command.enable:
            assert got.direction == pytest.approx(command.direction, abs=2e-5)
            assert (got.segment, got.disk) == (command.segment, command.disk)
    else:
        assert got == command


def test_compliance_on_sends_wrench_then_mode(protocol: CanProtocol) -> None:
    frames = protocol.encode_command(ComplianceMode(True, 1.0, 50.0, 0.0, (0.0, 0.0, 1.0)), 3)
    assert [fid for fid, _ in frames] == [COMPLIANCE_WRENCH_ID, COMPLIANCE_MODE_ID]
    assert [fid for fid, _ in protocol.encode_command(QuickStop(1), 0)] == [QUICK_STOP_ID]
    assert [fid for fid, _ in protocol.encode_command(Heartbeat(1), 0)] == [HEARTBEAT_ID]


def test_compliance_mode_without_matching_wrench_is_incomplete(protocol: CanProtocol) -> None:
    assembler = CanCommandAssembler(protocol)
    wrench, mode = protocol.encode_command(
        ComplianceMode(True, 1.0, 50.0, 0.0, (1.0, 0.0, 0.0)), 5)
    with pytest.raises(MalformedInput) as info:
        assembler.feed(*mode)
    assert info.value.reason is Malformation.INCOMPLETE
    _, other_mode = protocol.encode_command(
        ComplianceMode(True, 1.0, 50.0, 0.0, (1.0, 0.0, 0.0)), 6)
    assembler.feed(*wrench)
    with pytest.raises(MalformedInput):
        assembler.feed(*other_mode)


@pytest.mark.parametrize(
    ("frame_id", "data", "reason"),
    [
        (0x100, bytes(7), Malformation.WRONG_DLC),
        (0x100, bytes(9), Malformation.WRONG_DLC),
        (0x200, bytes(8), Malformation.WRONG_DLC),
        (0x300, bytes(8), Malformation.UNKNOWN_ID),
        (0x210, bytes(6), Malformation.UNKNOWN_ID),
    ],
)
def test_wrong_dlc_and_unknown_ids(protocol: CanProtocol, frame_id: int, data: bytes,
                                   reason: Malformation) -> None:
    decode = protocol.decode_skin_disk if frame_id >= 0x200 else protocol.decode_motor_state
    with pytest.raises(MalformedInput) as info:
        decode(frame_id, data)
    assert info.value.reason is reason


def test_command_frame_with_wrong_dlc(protocol: CanProtocol) -> None:
    with pytest.raises(MalformedInput) as info:
        CanCommandAssembler(protocol).feed(QUICK_STOP_ID, bytes(3))
    assert info.value.reason is Malformation.WRONG_DLC


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"axis": 16}, "axis"), ({"counts": 2**31}, "i32"), ({"current_a": 40.0}, "current"),
     ({"current_a": math.nan}, "current")],
)
def test_motor_encoder_refuses_unrepresentable_values(protocol: CanProtocol, kwargs: dict,
                                                      match: str) -> None:
    args = {"axis": 0, "counts": 0, "current_a": 0.0} | kwargs
    with pytest.raises(ValueError, match=match):
        protocol.encode_motor_state(**args)


def test_dbc_that_lacks_a_frame_is_refused_with_the_fix(tmp_path: Path) -> None:
    text = DEFAULT_DBC_PATH.read_text().replace("BO_ 32 CRG_Heartbeat", "BO_ 33 CRG_Heartbeat")
    broken = tmp_path / "broken.dbc"
    broken.write_text(text.replace("CM_ BO_ 32 ", "CM_ BO_ 33 ").replace("VAL_ 32 ", "VAL_ 33 "))
    with pytest.raises(DriverConfigError, match="0x020 is missing"):
        CanProtocol(broken)


def test_dbc_with_inconsistent_motor_layout_is_refused(tmp_path: Path) -> None:
    text = DEFAULT_DBC_PATH.read_text()
    head, sep, tail = text.partition("BO_ 259 CRG_MotorState_03: 8 ROBOT\n")
    tail = tail.replace(' SG_ Current : 32|16@1- (0.001,0)', ' SG_ Current : 32|16@1- (0.01,0)', 1)
    broken = tmp_path / "broken.dbc"
    broken.write_text(head + sep + tail)
    with pytest.raises(DriverConfigError, match="differs in layout"):
        CanProtocol(broken)


def test_missing_dbc_file_names_the_config_field(tmp_path: Path) -> None:
    with pytest.raises(DriverConfigError, match="dbc_path"):
        CanProtocol(tmp_path / "nope.dbc")


def test_unparseable_dbc_is_a_config_error(tmp_path: Path) -> None:
    broken = tmp_path / "broken.dbc"
    broken.write_text("BO_ this is not a dbc")
    with pytest.raises(DriverConfigError, match="not a valid DBC"):
        CanProtocol(broken)
