"""The compiled DBC codec gives cantools' values and bytes, for every signal of every message."""
from __future__ import annotations

import functools
import math

import can
import cantools
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_fuzz_frames import DBC, PROTOCOL, expected_reason

from polsun_driver.can_protocol import DecodedFrame, MessageCodec, Rejection, StatusBit, compile_signals

DATABASE = cantools.database.load_file(str(DBC), strict=True)
DECODERS = {m.frame_id: (m, MessageCodec(m)) for m in DATABASE.messages}

# Signals the head's DBC does not use, so that the decoder's general cases are exercised too:
# Motorola byte order, offsets, integer scales, odd widths and positions, a 64-bit field.
OTHER_LAYOUTS = """VERSION ""
BS_:
BU_: A
BO_ 1 Motorola: 8 A
 SG_ Wide : 7|16@0- (0.01,-5) [-400|400] "" A
 SG_ Odd : 20|11@0+ (3,7) [0|10000] "" A
 SG_ Nibble : 35|4@0- (1,0) [-8|7] "" A
 SG_ Tail : 47|17@0+ (0.5,0) [0|100000] "" A
BO_ 2 Intel: 8 A
 SG_ Offset : 3|13@1- (2,-100) [-10000|10000] "" A
 SG_ Bit : 16|1@1+ (1,0) [0|1] "" A
 SG_ Scaled : 17|31@1+ (0.125,0.5) [0|1e9] "" A
 SG_ Top : 48|16@1- (1,-3) [-40000|40000] "" A
BO_ 3 Whole: 8 A
 SG_ All : 0|64@1- (1,0) [0|0] "" A
BO_ 4 Short: 3 A
 SG_ Mid : 5|14@0+ (0.1,1) [0|2000] "" A
 SG_ Low : 16|8@1- (1,0) [-128|127] "" A
"""
OTHER = cantools.database.load_string(OTHER_LAYOUTS, database_format="dbc", strict=False)


@functools.cache
def codec(message) -> MessageCodec:
    """One compiled codec per message for all of a test's examples (compiling is most of an
    example's time otherwise); MessageCodec compiles the same code for the same message."""
    return MessageCodec(message)


@functools.cache
def encoder(message):
    """The compiled encoder of all of `message`'s signals, in the DBC's order, once."""
    return codec(message).payload([s.name for s in message.signals])


def same(compiled: dict, reference: dict) -> None:
    """Equal values of equal type (cantools gives ints for unscaled and integer-scaled signals)."""
    assert compiled.keys() == reference.keys()
    for name, value in reference.items():
        assert type(compiled[name]) is type(value), name
        assert compiled[name] == value, name


@settings(max_examples=2000, derandomize=True)
@given(frame_id=st.sampled_from(sorted(DECODERS)), data=st.binary(min_size=8, max_size=8))
def test_every_message_of_the_head_dbc_decodes_as_cantools(frame_id, data):
    message, decoder = DECODERS[frame_id]
    same(decoder.decode(data), message.decode(data, decode_choices=False))


@pytest.mark.parametrize("message", OTHER.messages, ids=lambda m: m.name)
@settings(max_examples=500, derandomize=True)
@given(data=st.data())
def test_other_layouts_decode_as_cantools(message, data):
    payload = data.draw(st.binary(min_size=message.length, max_size=message.length))
    same(codec(message).decode(payload), message.decode(payload, decode_choices=False))


def test_float_signals_are_refused():
    db = cantools.database.load_string(
        'VERSION ""\nBS_:\nBU_: A\nBO_ 5 F: 8 A\n SG_ X : 0|32@1- (1,0) [0|0] "" A\n'
        'SIG_VALTYPE_ 5 X : 1;\n', database_format="dbc")
    with pytest.raises(ValueError, match="X"):
        MessageCodec(db.messages[0])


@settings(max_examples=3000, derandomize=True)
@given(
    frame_id=st.sampled_from(PROTOCOL.frame_ids) | st.integers(0, 0x7FF),
    data=st.binary(min_size=8, max_size=8) | st.binary(min_size=0, max_size=8),
    fix_checksum=st.booleans(),
    timestamp=st.floats(0, 2e9),
)
def test_head_frames_decode_as_cantools_and_are_rejected_as_before(frame_id, data, fix_checksum,
                                                                  timestamp):
    """Random payloads: decoded as cantools decodes them, or rejected for the same reason."""
    data = bytearray(data)
    if fix_checksum and len(data) == 8:
        data[7] = 0xFF ^ ((sum(data[:7]) + (frame_id & 0xFF) + (frame_id >> 8)) & 0xFF)
    msg = can.Message(timestamp=timestamp, arbitration_id=frame_id, is_extended_id=False,
                      data=data)
    result = PROTOCOL.decode(msg)
    reason = expected_reason(msg)
    if reason is not None:
        assert isinstance(result, Rejection) and result.reason is reason
        return
    values = DATABASE.get_message_by_frame_id(frame_id).decode(bytes(data), decode_choices=False)
    assert isinstance(result, DecodedFrame)
    assert result.sensor_id == frame_id - 0x300
    assert (result.u1, result.u2, result.counter) == (values["U1"], values["U2"], values["Counter"])
    assert result.status_bits == StatusBit(values["Status"])
    assert result.timestamp == timestamp


def test_a_non_finite_scale_is_refused_before_it_is_compiled():
    signal = MessageCodec(DATABASE.messages[0]).signals["U1"]
    for bad in ({"scale": math.inf}, {"offset": math.nan}):
        with pytest.raises(ValueError, match="U1"):
            compile_signals([signal._replace(**bad)])


@functools.cache
def raw_values(low: int, high: int) -> st.SearchStrategy[int]:
    """Raw values over a signal's whole range, both ends included: built once per range, not
    per draw (building and validating strategies was most of an example's time)."""
    return st.integers(low, high) | st.sampled_from([low, high])


NUDGED = st.booleans()
NUDGE = st.floats(-0.4, 0.4)


def scaled_values(message, data) -> dict:
    """Random scaled values that every signal of `message` can hold: raw values drawn over the
    signal's whole range (both ends included), scaled as cantools scales them, sometimes
    nudged by a fraction of a step (rounded back by the encoder)."""
    values = {}
    for signal in message.signals:
        low, high = (-(1 << signal.length - 1), (1 << signal.length - 1) - 1) if signal.is_signed \
            else (0, (1 << signal.length) - 1)
        raw = data.draw(raw_values(low, high))
        value = signal.conversion.raw_to_scaled(raw)
        if data.draw(NUDGED) and not isinstance(value, int) and abs(raw) < 2**40:
            value += data.draw(NUDGE) * signal.conversion.scale
        values[signal.name] = value
    return values


def encodes_as_cantools(message, values: dict) -> None:
    compiled = encoder(message)(*(values[s.name] for s in message.signals))
    assert compiled == message.encode(values, strict=False)


@settings(max_examples=2000, derandomize=True)
@given(frame_id=st.sampled_from(sorted(DECODERS)), data=st.data())
def test_every_message_of_the_head_dbc_encodes_as_cantools(frame_id, data):
    message, _ = DECODERS[frame_id]
    encodes_as_cantools(message, scaled_values(message, data))


@pytest.mark.parametrize("message", OTHER.messages, ids=lambda m: m.name)
@settings(max_examples=500, derandomize=True)
@given(data=st.data())
def test_other_layouts_encode_as_cantools(message, data):
    encodes_as_cantools(message, scaled_values(message, data))


@pytest.mark.parametrize("message", OTHER.messages, ids=lambda m: m.name)
def test_a_value_beyond_the_signals_bits_is_refused_as_cantools_refuses_it(message):
    signal = message.signals[0]
    values = {s.name: s.conversion.raw_to_scaled(0) for s in message.signals}
    high = (1 << signal.length - 1) if signal.is_signed else (1 << signal.length)
    values[signal.name] = signal.conversion.raw_to_scaled(high)  # one step past the top
    with pytest.raises(Exception):  # noqa: B017 - bitstruct's own error type
        message.encode(values, strict=False)
    names = [s.name for s in message.signals]
    with pytest.raises(ValueError, match=signal.name):
        MessageCodec(message).payload(names)(*(values[n] for n in names))


@settings(max_examples=2000, derandomize=True)
@given(sensor_id=st.sampled_from(PROTOCOL.sensor_ids), u1=st.floats(-5.0, 5.0), u2=st.floats(-5.0, 5.0),
       counter=st.integers(0, 10_000), bits=st.integers(0, 15), timestamp=st.floats(0, 2e9))
def test_head_frames_encode_as_cantools_with_the_checksum(sensor_id, u1, u2, counter, bits, timestamp):
    """HeadProtocol.encode gives the bytes cantools encodes for the clipped values, checksum in
    its byte, and decodes back to them."""
    message = DATABASE.get_message_by_frame_id(PROTOCOL.frame_id(sensor_id))
    clip = {n: (message.get_signal_by_name(n).minimum, message.get_signal_by_name(n).maximum)
            for n in ("U1", "U2")}
    values = {"U1": min(max(u1, clip["U1"][0]), clip["U1"][1]),
              "U2": min(max(u2, clip["U2"][0]), clip["U2"][1]),
              "Counter": counter % 256, "Status": bits, "Checksum": 0}
    reference = bytearray(message.encode(values, strict=False))
    reference[7] = 0xFF ^ ((sum(reference[:7]) + (message.frame_id & 0xFF) + (message.frame_id >> 8)) & 0xFF)
    msg = PROTOCOL.encode(sensor_id, u1, u2, counter, bits, timestamp)
    assert bytes(msg.data) == bytes(reference)
    assert (msg.arbitration_id, msg.timestamp, msg.is_extended_id, msg.dlc) == \
        (message.frame_id, timestamp, False, 8)
    frame = PROTOCOL.decode(msg)
    assert isinstance(frame, DecodedFrame)
    assert (frame.u1, frame.u2) == tuple(message.decode(bytes(reference))[n] for n in ("U1", "U2"))
