"""The DBC-driven head protocol: round trips, checksum, status and every rejection reason."""
from __future__ import annotations

from pathlib import Path

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from polsun_driver.can_protocol import (
    ChannelStatus,
    DecodedFrame,
    HeadProtocol,
    Rejection,
    RejectReason,
    StatusBit,
)

DBC = Path(__file__).resolve().parents[2] / "config" / "polsun.dbc"
PROTOCOL = HeadProtocol.from_dbc(DBC)
SCALE = 0.0001
U_MIN, U_MAX = -3.2768, 3.2767


def test_dbc_defines_64_sensors_at_0x300():
    assert PROTOCOL.sensor_ids == tuple(range(64))
    assert PROTOCOL.frame_ids == tuple(range(0x300, 0x340))
    assert all(PROTOCOL.frame_id(k) == 0x300 + k for k in range(64))


@settings(max_examples=500, derandomize=True)
@given(
    sensor_id=st.integers(0, 63),
    u1=st.floats(U_MIN, U_MAX),
    u2=st.floats(U_MIN, U_MAX),
    counter=st.integers(0, 255),
    status=st.integers(0, 15),
    timestamp=st.floats(0, 2e9),
)
def test_round_trip_every_signal(sensor_id, u1, u2, counter, status, timestamp):
    msg = PROTOCOL.encode(sensor_id, u1, u2, counter, status, timestamp)
    assert msg.arbitration_id == 0x300 + sensor_id and not msg.is_extended_id and msg.dlc == 8
    frame = PROTOCOL.decode(msg)
    assert isinstance(frame, DecodedFrame)
    assert frame.sensor_id == sensor_id
    assert abs(frame.u1 - u1) <= SCALE / 2 + 1e-12
    assert abs(frame.u2 - u2) <= SCALE / 2 + 1e-12
    assert frame.counter == counter
    assert frame.status_bits == status
    assert frame.timestamp == timestamp


def test_checksum_definition():
    msg = PROTOCOL.encode(5, 0.5, -0.25, 17, 0)
    data = bytes(msg.data)
    expected = 0xFF ^ ((sum(data[:7]) + 0x05 + 0x03) & 0xFF)
    assert data[7] == expected


def test_out_of_range_voltages_clip_and_non_finite_is_refused():
    frame = PROTOCOL.decode(PROTOCOL.encode(0, 10.0, -10.0, 0))
    assert (frame.u1, frame.u2) == (pytest.approx(U_MAX), pytest.approx(U_MIN))
    with pytest.raises(ValueError):
        PROTOCOL.encode(0, float("nan"), 0.0, 0)
    with pytest.raises(ValueError):
        PROTOCOL.encode(0, 0.0, 0.0, 0, status_bits=16)


def test_counter_is_taken_modulo_256():
    assert PROTOCOL.decode(PROTOCOL.encode(1, 0.0, 0.0, 257)).counter == 1


@pytest.mark.parametrize(
    ("u1", "u2", "bits", "status"),
    [
        (0.3, -0.4, 0, ChannelStatus.OK),
        (1.9999, -1.9999, 0, ChannelStatus.OK),
        (2.0, 0.0, 0, ChannelStatus.SATURATED),
        (0.0, -2.0, 0, ChannelStatus.SATURATED),
        (0.1, 0.1, StatusBit.SATURATION, ChannelStatus.SATURATED),
        (0.1, 0.1, StatusBit.ADC_FAULT, ChannelStatus.INVALID),
        (2.5, 0.1, StatusBit.ADC_FAULT | StatusBit.SATURATION, ChannelStatus.INVALID),
        (0.1, 0.1, StatusBit.OVER_TEMPERATURE, ChannelStatus.OK),
    ],
)
def test_channel_status(u1, u2, bits, status):
    frame = PROTOCOL.decode(PROTOCOL.encode(3, u1, u2, 9, bits))
    assert frame.status is status
    assert frame.status_bits == bits


def _valid(**changes) -> can.Message:
    msg = PROTOCOL.encode(7, 0.1, 0.2, 3, 0, timestamp=4.5)
    for name, value in changes.items():
        setattr(msg, name, value)
    return msg


def _bad_checksum() -> can.Message:
    msg = _valid()
    msg.data[7] ^= 0x01
    return msg


@pytest.mark.parametrize(
    ("msg", "reason"),
    [
        (can.Message(is_error_frame=True, timestamp=4.5), RejectReason.ERROR_FRAME),
        (_valid(is_remote_frame=True), RejectReason.REMOTE_FRAME),
        (_valid(is_fd=True), RejectReason.FD_FRAME),
        (_valid(is_extended_id=True), RejectReason.EXTENDED_ID),
        (_valid(arbitration_id=0x123), RejectReason.UNKNOWN_ID),
        (_valid(arbitration_id=0x340), RejectReason.UNKNOWN_ID),
        (_valid(data=bytearray(7), dlc=7), RejectReason.BAD_DLC),
        (_valid(dlc=6), RejectReason.BAD_DLC),
        (_bad_checksum(), RejectReason.BAD_CHECKSUM),
        (_valid(data="not bytes"), RejectReason.DECODE_ERROR),
        (_valid(timestamp="soon"), RejectReason.DECODE_ERROR),
    ],
)
def test_rejections(msg, reason):
    result = PROTOCOL.decode(msg)
    assert isinstance(result, Rejection)
    assert result.reason is reason


def test_bad_checksum_names_the_sensor():
    result = PROTOCOL.decode(_bad_checksum())
    assert result.sensor_id == 7 and result.timestamp == 4.5 and result.arbitration_id == 0x307


def test_payload_under_another_sensors_id_fails_the_checksum():
    msg = _valid(arbitration_id=0x308)
    assert PROTOCOL.decode(msg).reason is RejectReason.BAD_CHECKSUM
