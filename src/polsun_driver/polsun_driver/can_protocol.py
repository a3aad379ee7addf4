"""The sensor head's CAN protocol: frames <-> per-sensor voltages, through the DBC.

`config/polsun.dbc` is the source of truth for the frame layout: one message per sensor,
named ``SensorChannels_<k>`` (k = sensor id), DLC 8, signals ``U1``, ``U2`` (signed 16 bit,
0.0001 V/bit), ``Counter`` (8-bit cycle counter), ``Status`` (4 flag bits, see `StatusBit`)
and ``Checksum``. All bit packing goes through cantools.

Checksum (the byte holding the ``Checksum`` signal, byte 7 in the shipped DBC)::

    checksum = 0xFF ^ ((sum(other payload bytes) + (frame_id & 0xFF) + (frame_id >> 8)) & 0xFF)

The frame ID is folded in so that a payload delivered under another sensor's ID fails.
"""
from __future__ import annotations

import enum
import math
import re
from dataclasses import dataclass
from os import PathLike

import can
import cantools
from cantools.database.can import Database, Message

from polsun_core.head import ChannelStatus
from polsun_core.sensor_model import RAIL_VOLTAGE

_NAME = re.compile(r"SensorChannels_(\d+)$")
_SIGNALS = ("U1", "U2", "Counter", "Status", "Checksum")
FRAME_LENGTH = 8


class StatusBit(enum.IntFlag):
    """Bits of the ``Status`` signal as sent by the head."""

    SATURATION = 0x1
    ADC_FAULT = 0x2
    OVER_TEMPERATURE = 0x4  # informational: reported, does not change the channel status
    RESERVED = 0x8


class RejectReason(enum.Enum):
    """Why a frame did not contribute a reading.

    `HeadProtocol.decode` produces the first eight; `CycleAssembler` adds the last three.
    """

    UNKNOWN_ID = "unknown_id"
    BAD_DLC = "bad_dlc"
    BAD_CHECKSUM = "bad_checksum"
    ERROR_FRAME = "error_frame"
    REMOTE_FRAME = "remote_frame"
    EXTENDED_ID = "extended_id"
    FD_FRAME = "fd_frame"
    DECODE_ERROR = "decode_error"
    DUPLICATE = "duplicate"
    LATE = "late"
    UNCONFIGURED_SENSOR = "unconfigured_sensor"


@dataclass(frozen=True, slots=True)
class DecodedFrame:
    """One sensor's reading from one valid frame."""

    sensor_id: int
    u1: float
    u2: float
    counter: int
    status_bits: StatusBit
    timestamp: float
    status: ChannelStatus


@dataclass(frozen=True, slots=True)
class Rejection:
    """A frame that was not decoded; `sensor_id` is set when its ID names a head sensor."""

    reason: RejectReason
    timestamp: float
    arbitration_id: int
    sensor_id: int | None = None


def frame_checksum(frame_id: int, data: bytes, checksum_byte: int) -> int:
    """Checksum over every payload byte except `checksum_byte` plus both ID bytes."""
    total = sum(data) - data[checksum_byte] + (frame_id & 0xFF) + ((frame_id >> 8) & 0xFF)
    return 0xFF ^ (total & 0xFF)


class HeadProtocol:
    """Encoder and decoder of the head's frames, built from a cantools database."""

    def __init__(self, db: Database, rail_voltage: float = RAIL_VOLTAGE) -> None:
        self.rail_voltage = rail_voltage
        self._by_id: dict[int, tuple[int, Message]] = {}
        self._by_sensor: dict[int, Message] = {}
        checksum_bytes = set()
        for message in db.messages:
            match = _NAME.match(message.name)
            if match is None:
                continue
            sensor_id = int(match.group(1))
            names = {s.name for s in message.signals}
            if message.is_extended_frame or message.length != FRAME_LENGTH or not names >= set(_SIGNALS):
                raise ValueError(f"{message.name}: expected a standard-ID, DLC 8 frame with {_SIGNALS}")
            checksum = message.get_signal_by_name("Checksum")
            if checksum.length != 8 or checksum.start % 8 or checksum.byte_order != "little_endian":
                raise ValueError(f"{message.name}: Checksum must be one whole byte")
            checksum_bytes.add(checksum.start // 8)
            self._by_id[message.frame_id] = (sensor_id, message)
            self._by_sensor[sensor_id] = message
        if not self._by_sensor or len(checksum_bytes) != 1:
            raise ValueError("DBC defines no SensorChannels_<k> messages or mixes checksum positions")
        self._checksum_byte = checksum_bytes.pop()
        first = next(iter(self._by_sensor.values()))
        self._u_range = {
            name: (first.get_signal_by_name(name).minimum, first.get_signal_by_name(name).maximum)
            for name in ("U1", "U2")
        }

    @classmethod
    def from_dbc(cls, path: str | PathLike[str], rail_voltage: float = RAIL_VOLTAGE) -> HeadProtocol:
        """Load the protocol from a DBC file (normally `config/polsun.dbc`)."""
        return cls(cantools.database.load_file(str(path), strict=True), rail_voltage)

    @property
    def sensor_ids(self) -> tuple[int, ...]:
        """Sensor ids the DBC defines, ascending."""
        return tuple(sorted(self._by_sensor))

    @property
    def frame_ids(self) -> tuple[int, ...]:
        """Frame IDs of the head, ascending."""
        return tuple(sorted(self._by_id))

    def frame_id(self, sensor_id: int) -> int:
        """The frame ID carrying `sensor_id`."""
        return self._by_sensor[sensor_id].frame_id

    def encode(
        self,
        sensor_id: int,
        u1: float,
        u2: float,
        counter: int,
        status_bits: int = 0,
        timestamp: float = 0.0,
    ) -> can.Message:
        """One sensor's frame with the checksum filled in.

        Voltages beyond the signal range are clipped to it (the head's ADC saturates the same
        way); `counter` is taken modulo 256. Raises ValueError for non-finite voltages or
        status bits outside 0..15, KeyError for a sensor the DBC does not define.
        """
        message = self._by_sensor[sensor_id]
        if not (math.isfinite(u1) and math.isfinite(u2)):
            raise ValueError("voltages must be finite; flag a faulty channel with StatusBit.ADC_FAULT")
        if not 0 <= status_bits <= 0xF:
            raise ValueError(f"status_bits {status_bits} outside 0..15")
        values = {
            "U1": min(max(u1, self._u_range["U1"][0]), self._u_range["U1"][1]),
            "U2": min(max(u2, self._u_range["U2"][0]), self._u_range["U2"][1]),
            "Counter": counter % 256,
            "Status": int(status_bits),
            "Checksum": 0,
        }
        # Values are clipped to their ranges above, so cantools' range check is redundant; and
        # the Checksum signal is one whole byte (checked in __init__), so it is filled in place
        # rather than by encoding the frame a second time.
        data = bytearray(message.encode(values, strict=False))
        data[self._checksum_byte] = frame_checksum(message.frame_id, data, self._checksum_byte)
        return can.Message(
            timestamp=timestamp,
            arbitration_id=message.frame_id,
            is_extended_id=False,
            data=data,
        )

    def decode(self, msg: can.Message) -> DecodedFrame | Rejection:
        """Decode one frame; never raises, anything unusable comes back as a `Rejection`."""
        try:
            timestamp = float(msg.timestamp)
            arbitration_id = int(msg.arbitration_id)
            if msg.is_error_frame:
                return Rejection(RejectReason.ERROR_FRAME, timestamp, arbitration_id)
            if msg.is_remote_frame:
                return Rejection(RejectReason.REMOTE_FRAME, timestamp, arbitration_id)
            if msg.is_fd:
                return Rejection(RejectReason.FD_FRAME, timestamp, arbitration_id)
            if msg.is_extended_id:
                return Rejection(RejectReason.EXTENDED_ID, timestamp, arbitration_id)
            known = self._by_id.get(arbitration_id)
            if known is None:
                return Rejection(RejectReason.UNKNOWN_ID, timestamp, arbitration_id)
            sensor_id, message = known
            data = bytes(msg.data)
            if len(data) != FRAME_LENGTH or msg.dlc != FRAME_LENGTH:
                return Rejection(RejectReason.BAD_DLC, timestamp, arbitration_id, sensor_id)
            if data[self._checksum_byte] != frame_checksum(arbitration_id, data, self._checksum_byte):
                return Rejection(RejectReason.BAD_CHECKSUM, timestamp, arbitration_id, sensor_id)
            values = message.decode(data, decode_choices=False)
            u1, u2 = float(values["U1"]), float(values["U2"])
            bits = StatusBit(int(values["Status"]))
            return DecodedFrame(
                sensor_id, u1, u2, int(values["Counter"]), bits, timestamp, self._status(u1, u2, bits)
            )
        except Exception:  # noqa: BLE001 - bus garbage must be counted, never crash the driver
            return Rejection(
                RejectReason.DECODE_ERROR,
                _attr_or(msg, "timestamp", float, math.nan),
                _attr_or(msg, "arbitration_id", int, -1),
            )

    def _status(self, u1: float, u2: float, bits: StatusBit) -> ChannelStatus:
        if bits & StatusBit.ADC_FAULT or not (math.isfinite(u1) and math.isfinite(u2)):
            return ChannelStatus.INVALID
        if bits & StatusBit.SATURATION or abs(u1) >= self.rail_voltage or abs(u2) >= self.rail_voltage:
            return ChannelStatus.SATURATED
        return ChannelStatus.OK


def _attr_or(msg: object, name: str, convert: type, default: float) -> float | int:
    """`convert(msg.name)`, or `default` when the attribute is missing or malformed."""
    try:
        return convert(getattr(msg, name))
    except (TypeError, ValueError, AttributeError, OverflowError):
        return default
