"""CDR of polsun's bag topics, many messages at a time, in numpy (no rclpy).

The wire format is what rmw writes and rosbag2 stores: a 4-byte encapsulation header
(``00 01 00 00``, plain CDR little-endian), then the fields in .msg order, each primitive
aligned to its own size (at most 8) counted from the end of that header; a string is a uint32
length including its NUL, the UTF-8 bytes and the NUL; a sequence a uint32 count and its
elements; fixed arrays have no count; there is no padding after the last field, but Fast DDS
pads what it delivers to another process (a raw subscription's bytes, so a recording's) to a
multiple of 4 bytes, and the decoders accept that.

Apart from `frame_id` and the sequences every layout is fixed, so messages are grouped by
their variable lengths (usually one group), the byte offset of every field is worked out once
per group (`Layout`), and each field is read or written for the whole group as one numpy
gather or scatter. Padding is written as zeros, as rosbags writes it; rclpy's
`serialize_message` leaves it uninitialised (it differs from call to call), so the bytes equal
rclpy's everywhere but there.
"""
from __future__ import annotations

import functools
import itertools
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

ENCAPSULATION = b"\x00\x01\x00\x00"
"""CDR_LE, options 0: the only representation ROS 2 Jazzy's rmw write."""
_HEADER = len(ENCAPSULATION)
_U32 = np.dtype("<u4")
_STRUCT_CODES = {"<i4": "i", "<u4": "I", "<u2": "H", "|u1": "B", "<f8": "d"}


def padded_size(size: int) -> int:
    """A message of `size` bytes as Fast DDS delivers it to another process: padded to a
    multiple of 4 (the padding's value unspecified)."""
    return size + (-size % 4)


class CdrError(ValueError):
    """Bytes that are not a message of the expected type; the text says which and why."""

    def __init__(self, text: str, index: int = -1, reason: str = "malformed") -> None:
        super().__init__(text)
        self.index = index
        """The message's position in the caller's numbering (see `first`), -1 if unknown."""
        self.reason = reason
        """A short key for counting rejections by kind (`unpack_voltages` sets it)."""


class Layout:
    """Byte offsets (from the start of the message, header included) of every field."""

    def __init__(self) -> None:
        self.size = _HEADER
        self.fields: dict[str, tuple[np.dtype, list[int]]] = {}
        self.strings: dict[str, int] = {}
        """Byte length (NUL included) of each string field."""
        self._steps: dict[str, int | None] = {}
        """Each field's even spacing of its elements (None: uneven), once asked for."""

    def put(self, name: str, dtype: str) -> None:
        """One primitive, aligned to its size; a name put again is the next element of a sequence."""
        self._steps.pop(name, None)
        kind = np.dtype(dtype)
        position = self.size - _HEADER
        self.size += -position % kind.itemsize
        self.fields.setdefault(name, (kind, []))[1].append(self.size)
        self.size += kind.itemsize

    def string(self, name: str, length: int) -> None:
        """A string of `length` bytes including its NUL: its length field, then the bytes."""
        self.put(f"{name}.length", "<u4")
        self.fields[name] = (np.dtype("u1"), [self.size])
        self.strings[name] = length
        self.size += length

    def header(self, frame_id_length: int) -> None:
        """std_msgs/Header."""
        self.put("stamp.sec", "<i4")
        self.put("stamp.nanosec", "<u4")
        self.string("frame_id", frame_id_length)

    @functools.cached_property
    def packer(self) -> struct.Struct:
        """One message as one struct: the fields in wire order (the .msg's), zero padding, the
        encapsulation header first; strings as raw bytes, NUL included."""
        entries = sorted((offsets[k], name, kind) for name, (kind, offsets) in self.fields.items()
                         for k in range(len(offsets)))
        codes, position = ["4s"], _HEADER
        for offset, name, kind in entries:
            codes.append("x" * (offset - position))
            if name in self.strings:
                codes.append(f"{self.strings[name]}s")
                position = offset + self.strings[name]
                continue
            codes.append(_STRUCT_CODES[kind.str])
            position = offset + kind.itemsize
        return struct.Struct("<" + "".join(codes))

    def indices(self, name: str) -> np.ndarray:
        """Byte indices of the field, shape (elements, itemsize)."""
        kind, offsets = self.fields[name]
        return np.asarray(offsets)[:, None] + np.arange(kind.itemsize)

    def view(self, rows: np.ndarray, name: str) -> np.ndarray | None:
        """The field in rows (messages × size, uint8) as a strided (messages, elements) view,
        or None when its elements are not evenly spaced (then it is gathered)."""
        kind, offsets = self.fields[name]
        if name not in self._steps:
            # checked once per field: a PolarizationArray of a camera has thousands of elements
            even = offsets[1] - offsets[0] if len(offsets) > 1 else kind.itemsize
            self._steps[name] = (None if any(b - a != even for a, b in itertools.pairwise(offsets))
                                 else even)
        step = self._steps[name]
        if step is None or not rows.flags.c_contiguous:
            return None
        return np.ndarray((len(rows), len(offsets)), kind, buffer=rows, offset=offsets[0],
                          strides=(rows.strides[0], step))

    def read(self, rows: np.ndarray, name: str) -> np.ndarray:
        """The field from rows (messages × size, uint8): shape (messages, elements)."""
        view = self.view(rows, name)
        if view is not None:
            return view.copy()
        kind = self.fields[name][0]
        return np.ascontiguousarray(rows[:, self.indices(name)]).view(kind)[..., 0]

    def write(self, rows: np.ndarray, name: str, values: np.ndarray | float) -> None:
        """Set the field in rows; values broadcast to (messages, elements)."""
        kind, offsets = self.fields[name]
        typed = np.broadcast_to(np.asarray(values, dtype=kind), (len(rows), len(offsets)))
        view = self.view(rows, name)
        if view is not None:
            view[...] = typed
            return
        rows[:, self.indices(name)] = np.ascontiguousarray(typed).view(np.uint8).reshape(
            len(rows), len(offsets), kind.itemsize)


# -- layouts of the five topics' types, from src/polsun_msgs/msg and the ROS 2 interfaces ----

@functools.lru_cache(maxsize=256)
def voltages_layout(frame_id_length: int, sensors: int) -> Layout:
    """polsun_msgs/SensorVoltages (bounded: the live node's garbage input must not grow it)."""
    layout = Layout()
    layout.header(frame_id_length)
    layout.put("cycle", "<u4")
    layout.put("sensors.count", "<u4")
    for _ in range(sensors):
        layout.put("sensor_id", "<u2")
        layout.put("u1", "<f8")
        layout.put("u2", "<f8")
        layout.put("status", "u1")
    return layout


def _stamped_axes(frame_id_length: int, axes: str) -> Layout:
    """A Header and float64 fields: the stamped geometry types."""
    layout = Layout()
    layout.header(frame_id_length)
    for axis in axes:
        layout.put(axis, "<f8")
    return layout


@functools.cache
def quaternion_layout(frame_id_length: int) -> Layout:
    """geometry_msgs/QuaternionStamped."""
    return _stamped_axes(frame_id_length, "xyzw")


@functools.cache
def vector3_layout(frame_id_length: int) -> Layout:
    """geometry_msgs/Vector3Stamped."""
    return _stamped_axes(frame_id_length, "xyz")


@functools.cache
def sun_estimate_layout(frame_id_length: int, sensors_used: int, solver_length: int) -> Layout:
    """polsun_msgs/SunEstimate."""
    layout = Layout()
    layout.header(frame_id_length)
    for _ in range(3):
        layout.put("direction", "<f8")
    for _ in range(9):
        layout.put("covariance", "<f8")
    for name in ("azimuth", "elevation", "azimuth_stddev", "elevation_stddev"):
        layout.put(name, "<f8")
    layout.put("sensors_used.count", "<u4")
    for _ in range(sensors_used):
        layout.put("sensors_used", "<u2")
    layout.string("solver", solver_length)
    layout.put("status", "u1")
    layout.put("chi2", "<f8")
    return layout


@functools.lru_cache(maxsize=16)
def polarization_layout(frame_id_length: int, measurements: int) -> Layout:
    """polsun_msgs/PolarizationArray (bounded: a camera's block count follows its camera info,
    and a layout of tens of thousands of measurements takes megabytes)."""
    layout = Layout()
    layout.header(frame_id_length)
    layout.put("measurements.count", "<u4")
    for _ in range(measurements):
        layout.put("sensor_id", "<u2")
        for name in ("angle", "angle_stddev", "degree", "e_vector.x", "e_vector.y",
                     "e_vector.z"):
            layout.put(name, "<f8")
        layout.put("used", "u1")
    return layout


# -- decoding -----------------------------------------------------------------------------

@dataclass(frozen=True)
class Stamped:
    """What every decoded batch has: per message its stamp and the index of its frame_id."""

    sec: np.ndarray
    """int32 seconds of header.stamp."""
    nanosec: np.ndarray
    """uint32 nanoseconds of header.stamp."""
    frame: np.ndarray
    """Index into `frame_ids` per message."""
    frame_ids: tuple[str, ...]

    @property
    def stamp_ns(self) -> np.ndarray:
        """header.stamp in int64 nanoseconds."""
        return self.sec.astype(np.int64) * 1_000_000_000 + self.nanosec

    def headers(self, which: np.ndarray | slice = slice(None)) -> Stamped:
        """The stamps and frames of some messages (an index, mask or slice), for encoding."""
        return Stamped(self.sec[which], self.nanosec[which], self.frame[which], self.frame_ids)


@dataclass(frozen=True)
class VoltagesBatch(Stamped):
    """SensorVoltages messages as arrays; rows shorter than the longest are padded."""

    cycle: np.ndarray
    count: np.ndarray
    """Sensors in each message; entries at and beyond it are padding (id 0, NaN, status 0)."""
    sensor_id: np.ndarray
    u1: np.ndarray
    u2: np.ndarray
    status: np.ndarray


@dataclass(frozen=True)
class QuaternionBatch(Stamped):
    """QuaternionStamped messages as arrays; quaternion (x, y, z, w) per row."""

    quaternion: np.ndarray


def _distinct_rows(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct rows and each row's index among them; fast when all rows are equal."""
    if (rows == rows[:1]).all():
        return rows[:1], np.zeros(len(rows), dtype=np.int64)
    distinct, inverse = np.unique(rows, axis=0, return_inverse=True)
    return distinct, inverse.reshape(-1)


class _Messages:
    """Many messages in one buffer, with the checks and gathers every decoder needs."""

    def __init__(self, messages: Sequence[bytes], what: str, first: int) -> None:
        self.what, self.first = what, first
        self.lengths = np.fromiter(map(len, messages), dtype=np.int64, count=len(messages))
        self.starts = np.zeros(len(messages), dtype=np.int64)
        np.cumsum(self.lengths[:-1], out=self.starts[1:])
        # Spare zeros at the end so that reading a too-short message's fields stays in bounds;
        # its length is checked against its layout before any field is used.
        self.buffer = np.frombuffer(b"".join(messages) + bytes(64), dtype=np.uint8)
        short = np.flatnonzero(self.lengths < _HEADER + 12)
        if short.size:
            self.fail(int(short[0]), f"{self.lengths[short[0]]} bytes is too short")
        header = self.buffer[self.starts[:, None] + np.arange(_HEADER)]
        wrong = np.flatnonzero((header != np.frombuffer(ENCAPSULATION, np.uint8)).any(axis=1))
        if wrong.size:
            self.fail(int(wrong[0]), f"encapsulation {header[wrong[0]].tobytes().hex()} is "
                      f"not little-endian CDR ({ENCAPSULATION.hex()})")
        self.frame_length = self.u32(np.full(len(messages), _HEADER + 8))
        too_long = np.flatnonzero(self.frame_length > self.lengths - _HEADER - 12)
        if too_long.size:
            self.fail(int(too_long[0]), f"frame_id of {self.frame_length[too_long[0]]} bytes "
                      "runs past the end")

    def fail(self, index: int, why: str) -> None:
        raise CdrError(f"{self.what} {self.first + index + 1}: {why}", self.first + index)

    def u32(self, offsets: np.ndarray) -> np.ndarray:
        """The uint32 at each message's offset, as int64."""
        gathered = self.buffer[(self.starts + offsets)[:, None] + np.arange(4)]
        return np.ascontiguousarray(gathered).view(_U32)[:, 0].astype(np.int64)

    def after_header(self) -> np.ndarray:
        """Offset just past each message's frame_id, before alignment."""
        return _HEADER + 12 + self.frame_length

    def groups(self, keys: np.ndarray, layout_of: Callable[..., Layout]
               ) -> list[tuple[np.ndarray, Layout, np.ndarray]]:
        """(message indices, their layout, their rows) for each distinct row of keys."""
        distinct, inverse = _distinct_rows(keys)
        result = []
        for g, key in enumerate(distinct):
            members = np.flatnonzero(inverse == g)
            layout = layout_of(*(int(k) for k in key))
            lengths = self.lengths[members]
            # A raw subscription from another process (record_bag's) gets what Fast DDS sent:
            # the message padded to a multiple of 4 bytes.
            wrong = members[(lengths != layout.size) & (lengths != padded_size(layout.size))]
            if wrong.size:
                self.fail(int(wrong[0]), f"{self.lengths[wrong[0]]} bytes, expected "
                          f"{layout.size} for its frame_id and sequence lengths")
            if len(members) == len(self.lengths) and (lengths == lengths[0]).all():
                # One layout and one length for all: the joined messages are already the rows.
                stride = int(lengths[0])
                rows = self.buffer[:len(members) * stride].reshape(len(members), stride)
                if stride != layout.size:
                    rows = np.ascontiguousarray(rows[:, :layout.size])
            else:
                rows = self.buffer[self.starts[members][:, None] + np.arange(layout.size)]
            result.append((members, layout, rows))
        return result

    def stamped(self, groups: list[tuple[np.ndarray, Layout, np.ndarray]]
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, tuple[str, ...]]:
        """`Stamped`'s fields (sec, nanosec, frame, frame_ids) of all messages, from their groups."""
        count = len(self.lengths)
        sec, nanosec = np.empty(count, np.int32), np.empty(count, np.uint32)
        frame = np.empty(count, np.int64)
        names: dict[bytes, int] = {}
        for members, layout, rows in groups:
            sec[members] = layout.read(rows, "stamp.sec")[:, 0]
            nanosec[members] = layout.read(rows, "stamp.nanosec")[:, 0]
            start = layout.fields["frame_id"][1][0]
            text = rows[:, start:start + int(self.frame_length[members[0]])]
            distinct, inverse = _distinct_rows(text)
            codes = np.array([names.setdefault(bytes(row), len(names)) for row in distinct])
            frame[members] = codes[inverse]
        frame_ids = []
        for raw in names:
            if raw[-1:] != b"\x00":
                self.fail(int(np.flatnonzero(frame == names[raw])[0]), "frame_id has no NUL")
            try:
                frame_ids.append(raw[:-1].decode())
            except UnicodeDecodeError:
                self.fail(int(np.flatnonzero(frame == names[raw])[0]), "frame_id is not UTF-8")
        return sec, nanosec, frame, tuple(frame_ids)


def decode_voltages(messages: Sequence[bytes], first: int = 0) -> VoltagesBatch:
    """SensorVoltages CDR messages as arrays. Raises CdrError naming the first bad message,
    counted from `first` (the number of messages before these)."""
    batch = _Messages(messages, "SensorVoltages message", first)
    cycle_at = batch.after_header() + (-(batch.after_header() - _HEADER) % 4)
    count = batch.u32(cycle_at + 4)
    too_many = np.flatnonzero(count * 24 > batch.lengths)
    if too_many.size:
        batch.fail(int(too_many[0]), f"{count[too_many[0]]} sensors do not fit in "
                   f"{batch.lengths[too_many[0]]} bytes")
    groups = batch.groups(np.stack([batch.frame_length, count], axis=1), voltages_layout)
    size, width = len(messages), int(count.max(initial=0))
    sensor_id, status = np.zeros((size, width), np.uint16), np.zeros((size, width), np.uint8)
    u1, u2 = np.full((size, width), np.nan), np.full((size, width), np.nan)
    cycles = np.empty(size, np.uint32)
    for members, layout, rows in groups:
        cycles[members] = layout.read(rows, "cycle")[:, 0]
        n = len(layout.fields.get("u1", (None, []))[1])
        if n:
            for name, out in (("sensor_id", sensor_id), ("u1", u1), ("u2", u2),
                              ("status", status)):
                out[members, :n] = layout.read(rows, name)
    return VoltagesBatch(*batch.stamped(groups), cycle=cycles, count=count, sensor_id=sensor_id,
                         u1=u1, u2=u2, status=status)


def decode_quaternions(messages: Sequence[bytes], first: int = 0) -> QuaternionBatch:
    """QuaternionStamped CDR messages as arrays. Raises CdrError naming the first bad message,
    counted from `first`."""
    batch = _Messages(messages, "QuaternionStamped message", first)
    groups = batch.groups(batch.frame_length[:, None], quaternion_layout)
    quaternion = np.empty((len(messages), 4))
    for members, layout, rows in groups:
        quaternion[members] = np.concatenate([layout.read(rows, a) for a in "xyzw"], axis=1)
    return QuaternionBatch(*batch.stamped(groups), quaternion=quaternion)


# -- encoding -----------------------------------------------------------------------------

def _encode(headers: Stamped, keys: list[np.ndarray], layout_of: Callable[..., Layout],
            fill: Callable[[Layout, np.ndarray, np.ndarray], None]) -> list[bytes]:
    """One CDR message per row of headers; fill(layout, rows, members) writes a group's fields.

    keys are per-message integers that, with the frame_id, fix the layout.
    """
    names = [f.encode() + b"\x00" for f in headers.frame_ids]
    count = len(headers.frame)
    out: list[bytes] = [b""] * count
    if not count:
        return out
    distinct, inverse = _distinct_rows(np.stack([headers.frame, *keys], axis=1))
    for g, (frame, *key) in enumerate(distinct.tolist()):
        members = np.flatnonzero(inverse == g)
        name = names[frame]
        layout = layout_of(len(name), *key)
        rows = np.zeros((len(members), layout.size), np.uint8)
        rows[:, :_HEADER] = np.frombuffer(ENCAPSULATION, np.uint8)
        layout.write(rows, "stamp.sec", headers.sec[members, None])
        layout.write(rows, "stamp.nanosec", headers.nanosec[members, None])
        layout.write(rows, "frame_id.length", len(name))
        start = layout.fields["frame_id"][1][0]
        rows[:, start:start + len(name)] = np.frombuffer(name, np.uint8)
        fill(layout, rows, members)
        blob, size = rows.tobytes(), layout.size
        pieces = [blob[i:i + size] for i in range(0, len(blob), size)]
        if len(members) == count:
            return pieces
        for index, piece in zip(members.tolist(), pieces):
            out[index] = piece
    return out


def encode_vectors(headers: Stamped, vector: np.ndarray) -> list[bytes]:
    """geometry_msgs/Vector3Stamped, vector (N, 3)."""
    def fill(layout: Layout, rows: np.ndarray, members: np.ndarray) -> None:
        for k, axis in enumerate("xyz"):
            layout.write(rows, axis, vector[members, k, None])
    return _encode(headers, [], vector3_layout, fill)


def encode_sun_estimates(headers: Stamped, *, direction: np.ndarray, covariance: np.ndarray,
                         azimuth: np.ndarray, elevation: np.ndarray,
                         azimuth_stddev: np.ndarray, elevation_stddev: np.ndarray,
                         used: np.ndarray, sensor_ids: Sequence[int], solver: str,
                         status: np.ndarray, chi2: np.ndarray) -> list[bytes]:
    """polsun_msgs/SunEstimate; sensors_used = the sensor_ids whose column of used (N, n) is set."""
    solver_bytes = solver.encode() + b"\x00"
    ids = np.asarray(sensor_ids, dtype=np.uint16)
    used = np.asarray(used, dtype=bool)

    def fill(layout: Layout, rows: np.ndarray, members: np.ndarray) -> None:
        layout.write(rows, "direction", direction[members])
        layout.write(rows, "covariance", covariance[members].reshape(len(members), 9))
        for name, values in (("azimuth", azimuth), ("elevation", elevation),
                             ("azimuth_stddev", azimuth_stddev),
                             ("elevation_stddev", elevation_stddev), ("status", status),
                             ("chi2", chi2)):
            layout.write(rows, name, values[members, None])
        chosen = used[members]
        layout.write(rows, "sensors_used.count", chosen.sum(axis=1)[:, None])
        if "sensors_used" in layout.fields:
            # Every row of the group uses as many sensors; in geometry order, as the node lists them.
            layout.write(rows, "sensors_used",
                         np.broadcast_to(ids, chosen.shape)[chosen].reshape(len(members), -1))
        layout.write(rows, "solver.length", len(solver_bytes))
        start = layout.fields["solver"][1][0]
        rows[:, start:start + len(solver_bytes)] = np.frombuffer(solver_bytes, np.uint8)

    return _encode(headers, [used.sum(axis=1)],
                   lambda frame, n: sun_estimate_layout(frame, n, len(solver_bytes)), fill)


def encode_polarization(headers: Stamped, *, sensor_ids: Sequence[int], angle: np.ndarray,
                        angle_stddev: np.ndarray, degree: np.ndarray, e_vector: np.ndarray,
                        used: np.ndarray) -> list[bytes]:
    """polsun_msgs/PolarizationArray, one measurement per sensor; per-sensor arrays (N, n)."""
    n = len(sensor_ids)

    def fill(layout: Layout, rows: np.ndarray, members: np.ndarray) -> None:
        layout.write(rows, "measurements.count", n)
        if not n:
            return
        layout.write(rows, "sensor_id", np.asarray(sensor_ids, dtype=np.uint16))
        for name, values in (("angle", angle), ("angle_stddev", angle_stddev),
                             ("degree", degree), ("used", used)):
            layout.write(rows, name, values[members])
        for k, axis in enumerate("xyz"):
            layout.write(rows, f"e_vector.{axis}", e_vector[members, :, k])

    return _encode(headers, [], lambda frame: polarization_layout(frame, n), fill)


def encode_voltages(headers: Stamped, *, cycle: np.ndarray, sensor_ids: Sequence[int],
                    u1: np.ndarray, u2: np.ndarray, status: np.ndarray) -> list[bytes]:
    """polsun_msgs/SensorVoltages, every sensor of sensor_ids in every message (N, n)."""
    n = len(sensor_ids)

    def fill(layout: Layout, rows: np.ndarray, members: np.ndarray) -> None:
        layout.write(rows, "cycle", cycle[members, None])
        layout.write(rows, "sensors.count", n)
        if n:
            layout.write(rows, "sensor_id", np.asarray(sensor_ids, dtype=np.uint16))
            for name, values in (("u1", u1), ("u2", u2), ("status", status)):
                layout.write(rows, name, values[members])

    return _encode(headers, [], lambda frame: voltages_layout(frame, n), fill)


# -- one message at a time, for the live node ---------------------------------------------

def pack_sun_estimate(sec: int, nanosec: int, frame_id: str, direction: Sequence[float],
                      covariance: Sequence[float], azimuth: float, elevation: float,
                      azimuth_stddev: float, elevation_stddev: float,
                      sensors_used: Sequence[int], solver: str, status: int, chi2: float) -> bytes:
    """One polsun_msgs/SunEstimate: the bytes `encode_sun_estimates` gives, without numpy."""
    frame, name = frame_id.encode() + b"\x00", solver.encode() + b"\x00"
    layout = sun_estimate_layout(len(frame), len(sensors_used), len(name))
    return layout.packer.pack(ENCAPSULATION, sec, nanosec, len(frame), frame, *direction,
                              *covariance, azimuth, elevation, azimuth_stddev, elevation_stddev,
                              len(sensors_used), *sensors_used, len(name), name, status, chi2)


def pack_vector3_stamped(sec: int, nanosec: int, frame_id: str, vector: Sequence[float]) -> bytes:
    """One geometry_msgs/Vector3Stamped: the bytes `encode_vectors` gives, without numpy."""
    frame = frame_id.encode() + b"\x00"
    return vector3_layout(len(frame)).packer.pack(ENCAPSULATION, sec, nanosec, len(frame), frame,
                                                  *vector)


_IMAGE_SIZE = struct.Struct("<III")
"""sensor_msgs/Image's height, width and the encoding's length."""
_IMAGE_DATA = struct.Struct("<II")
"""sensor_msgs/Image's step and the data's length."""


def pack_image(sec: int, nanosec: int, frame_id: str, height: int, width: int, encoding: str,
               is_bigendian: bool, step: int, data: bytes | memoryview) -> bytes:
    """One sensor_msgs/Image (padding zeroed), its pixels copied once: a camera's frames are
    megabytes, which an rclpy message would copy three more times on the way out."""
    frame, name = frame_id.encode() + b"\x00", encoding.encode() + b"\x00"
    fixed = bytearray(ENCAPSULATION)
    fixed += _STAMP_AND_LENGTH.pack(sec, nanosec, len(frame)) + frame
    fixed += bytes(-(len(fixed) - _HEADER) % 4)
    fixed += _IMAGE_SIZE.pack(height, width, len(name)) + name + bytes([bool(is_bigendian)])
    fixed += bytes(-(len(fixed) - _HEADER) % 4)
    fixed += _IMAGE_DATA.pack(step, len(data))
    return b"".join((fixed, data))


class Voltages(NamedTuple):
    """One SensorVoltages as plain values: what the driver hands the composed head's estimator,
    packs with `pack_voltages`, and what `unpack_voltages` reads back (per-sensor sequences in
    message order)."""

    sec: int
    nanosec: int
    frame_id: str
    cycle: int
    sensor_ids: Sequence[int]
    u1: Sequence[float]
    u2: Sequence[float]
    status: Sequence[int]


def pack_voltages(voltages: Voltages) -> bytes:
    """One polsun_msgs/SensorVoltages: the bytes `encode_voltages` gives, without numpy."""
    frame = voltages.frame_id.encode() + b"\x00"
    ids = voltages.sensor_ids
    return voltages_layout(len(frame), len(ids)).packer.pack(
        ENCAPSULATION, voltages.sec, voltages.nanosec, len(frame), frame, voltages.cycle, len(ids),
        *itertools.chain.from_iterable(zip(ids, voltages.u1, voltages.u2, voltages.status)))


_STAMP_AND_LENGTH = struct.Struct("<iII")
_SENSOR_COUNT = struct.Struct("<I")
_SENSOR_FIELDS = 7
"""Fields of `Layout.packer` before the first sensor: encapsulation, stamp (2), frame_id
length and bytes, cycle, sensor count."""


def unpack_voltages(data: bytes) -> Voltages:
    """One SensorVoltages from its CDR bytes, as `pack_voltages` or rclpy wrote them (and a
    raw subscription receives them: up to 3 bytes of padding at the end).

    Raises CdrError saying what is wrong (its `reason` a key for counting) for bytes that are
    not one such message: too short, another encapsulation, a frame_id past the end or without
    its NUL or not UTF-8 (rclpy's take would replace what is not), or a size that does not
    match the frame_id and sensor count.
    """
    size = len(data)
    if size < _HEADER + _STAMP_AND_LENGTH.size:
        raise CdrError(f"SensorVoltages: {size} bytes is too short", reason="size")
    if data[:_HEADER] != ENCAPSULATION:
        raise CdrError(f"SensorVoltages: encapsulation {data[:_HEADER].hex()} is not "
                       f"little-endian CDR ({ENCAPSULATION.hex()})", reason="encapsulation")
    frame_length = _STAMP_AND_LENGTH.unpack_from(data, _HEADER)[2]
    after = _HEADER + _STAMP_AND_LENGTH.size + frame_length
    count_at = after + (-(after - _HEADER) % 4) + 4
    if count_at + 4 > size:
        raise CdrError(f"SensorVoltages: a frame_id of {frame_length} bytes, cycle and sensor "
                       f"count do not fit in {size} bytes", reason="size")
    count = _SENSOR_COUNT.unpack_from(data, count_at)[0]
    # Every sensor takes at least 19 bytes: no layout is made for a count that cannot fit.
    layout = voltages_layout(frame_length, count) if count * 19 <= size else None
    if layout is None or size not in (layout.size, padded_size(layout.size)):
        expected = "" if layout is None else f" ({layout.size})"
        raise CdrError(f"SensorVoltages: {size} bytes do not hold a frame_id of {frame_length} "
                       f"bytes and {count} sensors{expected}", reason="size")
    fields = layout.packer.unpack_from(data)
    frame = fields[4]
    if frame[-1:] != b"\x00":
        raise CdrError("SensorVoltages: frame_id has no NUL", reason="frame_id")
    try:
        # Up to the first NUL, as rclpy reads it (a C string).
        frame_id = frame[:frame.index(b"\x00")].decode()
    except UnicodeDecodeError:
        raise CdrError("SensorVoltages: frame_id is not UTF-8", reason="frame_id") from None
    first = _SENSOR_FIELDS
    return Voltages(fields[1], fields[2], frame_id, fields[5], fields[first::4],
                    fields[first + 1::4], fields[first + 2::4], fields[first + 3::4])
