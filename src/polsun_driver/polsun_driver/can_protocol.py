"""The sensor head's CAN protocol: frames <-> per-sensor voltages, through the DBC.

`config/polsun.dbc` is the source of truth for the frame layout: one message per sensor,
named ``SensorChannels_<k>`` (k = sensor id), DLC 8, signals ``U1``, ``U2`` (signed 16 bit,
0.0001 V/bit), ``Counter`` (8-bit cycle counter), ``Status`` (4 flag bits, see `StatusBit`)
and ``Checksum``. Decoding, at up to 64 kframes/s on the live path, and encoding, the
simulated head's, go through `MessageCodec`: each signal's bit position, width, sign, scale and
offset are read from cantools once at start-up and compiled into one Python function per
message and direction, which applies them, as constants, to the frame read or written as one
integer, and gives the values and bytes cantools gives (property tests check every message of
the DBC).

Checksum (the byte holding the ``Checksum`` signal, byte 7 in the shipped DBC)::

    checksum = 0xFF ^ ((sum(other payload bytes) + (frame_id & 0xFF) + (frame_id >> 8)) & 0xFF)

The frame ID is folded in so that a payload delivered under another sensor's ID fails.
"""
from __future__ import annotations

import enum
import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from os import PathLike
from typing import NamedTuple, cast

import can
import cantools
from cantools.database.can import Database, Message, Signal
from cantools.database.conversion import IdentityConversion, LinearIntegerConversion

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


# Plain ints and a lookup table: IntFlag arithmetic costs a microsecond a frame.
_STATUS_WIDTH = 4
_STATUS_FLAGS = tuple(StatusBit(bits) for bits in range(1 << _STATUS_WIDTH))
_ADC_FAULT = int(StatusBit.ADC_FAULT)
_SATURATION = int(StatusBit.SATURATION)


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


class DecodedFrame(NamedTuple):
    """One sensor's reading from one valid frame (a tuple: built once per frame, cheaply)."""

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


class SignalLayout(NamedTuple):
    """Where one signal sits in a frame read as one integer, and how its raw value scales.

    `big_endian` selects the integer: the payload read little-endian (Intel signals) or
    big-endian (Motorola). The raw value is ``(word >> shift) & mask``; a signed signal's sign
    bit `sign` is extended by ``(raw ^ sign) - sign``; then ``raw * scale + offset``, which is
    cantools' own linear conversion (skipped where cantools' is the identity). Encoding runs
    the other way with cantools' own inverse: the quotient rounded, by exact division where
    the conversion is an integer one (`integer`).
    """

    name: str
    big_endian: bool
    shift: int
    mask: int
    sign: int
    scale: int | float
    offset: int | float
    identity: bool
    integer: bool

    @classmethod
    def of(cls, signal: Signal, frame_length: int) -> SignalLayout:
        """Raises ValueError for what the codec does not handle: float or multiplexed signals."""
        if signal.conversion.is_float or signal.is_multiplexer or signal.multiplexer_ids:
            raise ValueError(f"signal {signal.name}: only plain integer signals can be compiled")
        if signal.byte_order == "little_endian":
            shift = signal.start
        else:
            # cantools numbers a Motorola signal's start by its most significant bit, in the
            # DBC's sawtooth order; in network order (bit 0 = the first byte's MSB) that is:
            msb = 8 * (signal.start // 8) + 7 - signal.start % 8
            shift = 8 * frame_length - msb - signal.length
        return cls(signal.name, signal.byte_order == "big_endian", shift,
                   (1 << signal.length) - 1, 1 << (signal.length - 1) if signal.is_signed else 0,
                   signal.conversion.scale, signal.conversion.offset,
                   isinstance(signal.conversion, IdentityConversion),
                   isinstance(signal.conversion, LinearIntegerConversion))

    def expression(self) -> str:
        """The scaled value as a Python expression of `little` and `big`, the payload read
        little-endian and big-endian, with this signal's constants written in."""
        raw = f"(({'big' if self.big_endian else 'little'} >> {self.shift}) & {self.mask})"
        if self.sign:
            raw = f"(({raw} ^ {self.sign}) - {self.sign})"
        # repr gives back the very float, so the arithmetic is cantools' to the last bit.
        return raw if self.identity else f"({raw} * {self.scale!r} + {self.offset!r})"

    def statements(self, value: str) -> list[str]:
        """Lines that OR the raw value of the scaled `value` (a name) into `little` or `big`,
        raising ValueError for a raw value the signal's bits cannot hold, as cantools does."""
        if self.identity:
            lines = [f"raw = round({value})"]
        elif self.integer:  # cantools' LinearIntegerConversion: exact where it divides
            lines = [f"raw = {value} - {self.offset!r}",
                     f"quotient, remainder = divmod(raw, {self.scale!r})",
                     f"raw = round(quotient if remainder == 0 else raw / {self.scale!r})"]
        else:
            lines = [f"raw = round(({value} - {self.offset!r}) / {self.scale!r})"]
        low, high = (-self.sign, self.sign - 1) if self.sign else (0, self.mask)
        return [*lines,
                f"if not {low} <= raw <= {high}:",
                f"    raise ValueError(f'signal {self.name}: raw value {{raw}} outside {low}..{high}')",
                f"{'big' if self.big_endian else 'little'} |= (raw & {self.mask}) << {self.shift}"]


ValuesOf = Callable[[bytes], tuple[int | float, ...]]
"""A compiled decoder: a payload to its signals' values, in the order they were compiled."""

PayloadOf = Callable[..., bytes]
"""A compiled encoder: the signals' scaled values, in the order they were compiled, to a payload."""


def _compiled(lines: list[str], name: str) -> Callable[..., object]:
    """The function `name` that `lines` define.  The way namedtuple and dataclasses make their
    methods: source built from data known only at start-up, compiled once; here it holds
    nothing but the DBC's numbers."""
    namespace: dict[str, Callable[..., object]] = {}
    exec("\n".join(lines), namespace)
    return namespace[name]


def _check_finite(signals: Sequence[SignalLayout]) -> None:
    for signal in signals:
        if not all(math.isfinite(c) for c in (signal.scale, signal.offset)):
            raise ValueError(f"signal {signal.name}: scale and offset must be finite")


def compile_signals(signals: Sequence[SignalLayout]) -> ValuesOf:
    """One function computing `signals` from a payload, their constants inlined: a frame is
    read as an integer once, and no per-signal call or attribute lookup is left (they were a
    third of the decode's instructions)."""
    _check_finite(signals)
    lines = ["def values(data):"]
    if any(not s.big_endian for s in signals):
        lines.append("    little = int.from_bytes(data, 'little')")
    if any(s.big_endian for s in signals):
        lines.append("    big = int.from_bytes(data, 'big')")
    lines.append(f"    return ({''.join(s.expression() + ', ' for s in signals)})")
    return cast(ValuesOf, _compiled(lines, "values"))


def compile_encoder(signals: Sequence[SignalLayout], length: int) -> PayloadOf:
    """One function packing `signals`' values (positional, in this order) into a payload of
    `length` bytes as cantools' encode does (other bits zero), constants inlined: the
    simulated head encodes every frame it sends (bench/cycle_cost.py times both ways)."""
    _check_finite(signals)
    values = [f"v{k}" for k in range(len(signals))]
    lines = [f"def payload({', '.join(values)}):", "    little = big = 0"]
    for signal, value in zip(signals, values):
        lines += ["    " + line for line in signal.statements(value)]
    if not any(s.big_endian for s in signals):
        lines.append(f"    return little.to_bytes({length}, 'little')")
    else:
        # Motorola bits count from the first byte's MSB: the big-endian word is the payload read so.
        lines.append(f"    return (int.from_bytes(little.to_bytes({length}, 'little'), 'big') | big)"
                     f".to_bytes({length}, 'big')")
    return cast(PayloadOf, _compiled(lines, "payload"))


class MessageCodec:
    """Every signal of one DBC message, decoded and encoded without cantools, as cantools does."""

    def __init__(self, message: Message) -> None:
        """Raises ValueError for a message with signals the codec does not handle."""
        self.length = message.length
        self.signals = {s.name: SignalLayout.of(s, message.length) for s in message.signals}
        self._values = compile_signals(tuple(self.signals.values()))

    def decode(self, data: bytes) -> dict[str, int | float]:
        """All signals of a payload of the message's length (the caller checks the length)."""
        return dict(zip(self.signals, self._values(data)))

    def values(self, names: Sequence[str]) -> ValuesOf:
        """A decoder of just the signals `names`, giving their values in that order."""
        return compile_signals(tuple(self.signals[name] for name in names))

    def payload(self, names: Sequence[str]) -> PayloadOf:
        """An encoder of just the signals `names`, taking their values in that order (the
        message's other bits zero)."""
        return compile_encoder(tuple(self.signals[name] for name in names), self.length)


class _FrameDecoder(NamedTuple):
    """What decoding one head frame ID needs: its sensor, the ID's share of the checksum and
    the compiled decoder of (U1, U2, Status, Counter)."""

    sensor_id: int
    id_checksum: int
    values: ValuesOf


class _FrameEncoder(NamedTuple):
    """What encoding one sensor's frame needs: its frame ID, the ID's share of the checksum
    and the compiled encoder of (U1, U2, Counter, Status), the Checksum byte left zero."""

    frame_id: int
    id_checksum: int
    payload: PayloadOf


def frame_checksum(frame_id: int, data: bytes | bytearray, checksum_byte: int) -> int:
    """Checksum over every payload byte except `checksum_byte` plus both ID bytes."""
    return payload_checksum(data, checksum_byte, id_checksum_share(frame_id))


def id_checksum_share(frame_id: int) -> int:
    """The frame ID's part of `frame_checksum`: the sum of its two bytes."""
    return (frame_id & 0xFF) + ((frame_id >> 8) & 0xFF)


def payload_checksum(data: bytes | bytearray, checksum_byte: int, id_share: int) -> int:
    """`frame_checksum` with the ID's share given (the decoder computes it once per ID)."""
    return 0xFF ^ ((sum(data) - data[checksum_byte] + id_share) & 0xFF)


class HeadProtocol:
    """Encoder and decoder of the head's frames, built from a cantools database."""

    def __init__(self, db: Database, rail_voltage: float = RAIL_VOLTAGE) -> None:
        self.rail_voltage = rail_voltage
        self._encoders: dict[int, _FrameEncoder] = {}
        self._decoders: dict[int, _FrameDecoder] = {}
        checksum_bytes = set()
        messages = []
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
            status = message.get_signal_by_name("Status")
            if (status.length > _STATUS_WIDTH or status.is_signed
                    or not isinstance(status.conversion, IdentityConversion)):
                raise ValueError(f"{message.name}: Status must be an unscaled unsigned field of at "
                                 f"most {_STATUS_WIDTH} bits")
            checksum_bytes.add(checksum.start // 8)
            frame_id = message.frame_id
            share = id_checksum_share(frame_id)
            codec = MessageCodec(message)
            self._encoders[sensor_id] = _FrameEncoder(
                frame_id, share, codec.payload(("U1", "U2", "Counter", "Status")))
            self._decoders[frame_id] = _FrameDecoder(
                sensor_id, share, codec.values(("U1", "U2", "Status", "Counter")))
            messages.append(message)
        if not messages or len(checksum_bytes) != 1:
            raise ValueError("DBC defines no SensorChannels_<k> messages or mixes checksum positions")
        self._checksum_byte = checksum_bytes.pop()
        first = messages[0]
        ranges = []
        for name in ("U1", "U2"):
            low, high = first.get_signal_by_name(name).minimum, first.get_signal_by_name(name).maximum
            if low is None or high is None:
                raise ValueError(f"{first.name}: signal {name} needs a minimum and a maximum")
            ranges.append((float(low), float(high)))
        (self._u1_low, self._u1_high), (self._u2_low, self._u2_high) = ranges

    @classmethod
    def from_dbc(cls, path: str | PathLike[str], rail_voltage: float = RAIL_VOLTAGE) -> HeadProtocol:
        """Load the protocol from a DBC file (normally `config/polsun.dbc`)."""
        db = cantools.database.load_file(str(path), strict=True)
        if not isinstance(db, Database):
            raise ValueError(f"{path}: not a CAN database")
        return cls(db, rail_voltage)

    @property
    def sensor_ids(self) -> tuple[int, ...]:
        """Sensor ids the DBC defines, ascending."""
        return tuple(sorted(self._encoders))

    @property
    def frame_ids(self) -> tuple[int, ...]:
        """Frame IDs of the head, ascending."""
        return tuple(sorted(self._decoders))

    def frame_id(self, sensor_id: int) -> int:
        """The frame ID carrying `sensor_id`."""
        return self._encoders[sensor_id].frame_id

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
        frame_id, id_checksum, payload = self._encoders[sensor_id]
        if not (math.isfinite(u1) and math.isfinite(u2)):
            raise ValueError("voltages must be finite; flag a faulty channel with StatusBit.ADC_FAULT")
        if not 0 <= status_bits <= 0xF:
            raise ValueError(f"status_bits {status_bits} outside 0..15")
        # The Checksum signal is one whole byte (checked in __init__): encoded as zero, then
        # filled in place.
        data = bytearray(payload(min(max(u1, self._u1_low), self._u1_high),
                                 min(max(u2, self._u2_low), self._u2_high),
                                 counter % 256, int(status_bits)))
        checksum_byte = self._checksum_byte
        data[checksum_byte] = payload_checksum(data, checksum_byte, id_checksum)
        return can.Message(timestamp=timestamp, arbitration_id=frame_id, is_extended_id=False, data=data)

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
            known = self._decoders.get(arbitration_id)
            if known is None:
                return Rejection(RejectReason.UNKNOWN_ID, timestamp, arbitration_id)
            data = bytes(msg.data)
            if len(data) != FRAME_LENGTH or msg.dlc != FRAME_LENGTH:
                return Rejection(RejectReason.BAD_DLC, timestamp, arbitration_id, known.sensor_id)
            checksum_byte = self._checksum_byte
            if data[checksum_byte] != payload_checksum(data, checksum_byte, known.id_checksum):
                return Rejection(RejectReason.BAD_CHECKSUM, timestamp, arbitration_id,
                                 known.sensor_id)
            u1, u2, bits, counter = known.values(data)
            u1, u2, bits = float(u1), float(u2), int(bits)
            return DecodedFrame(known.sensor_id, u1, u2, int(counter), _STATUS_FLAGS[bits],
                                timestamp, self._status(u1, u2, bits))
        except Exception:  # noqa: BLE001 - bus garbage must be counted, never crash the driver
            return Rejection(
                RejectReason.DECODE_ERROR,
                _attr_or(msg, "timestamp", float, math.nan),
                int(_attr_or(msg, "arbitration_id", int, -1)),
            )

    def _status(self, u1: float, u2: float, bits: int) -> ChannelStatus:
        if bits & _ADC_FAULT or not (math.isfinite(u1) and math.isfinite(u2)):
            return ChannelStatus.INVALID
        rail = self.rail_voltage
        if bits & _SATURATION or abs(u1) >= rail or abs(u2) >= rail:
            return ChannelStatus.SATURATED
        return ChannelStatus.OK


def _attr_or(msg: object, name: str, convert: type, default: float) -> float | int:
    """`convert(msg.name)`, or `default` when the attribute is missing or malformed."""
    try:
        return convert(getattr(msg, name))
    except (TypeError, ValueError, AttributeError, OverflowError):
        return default
