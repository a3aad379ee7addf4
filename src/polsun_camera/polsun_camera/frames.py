"""A polarization camera's frames through the camera head (polsun_core.camera), and the outputs
they make: the one place for the per-frame code of the live node and process_camera_bag, so
both publish equal messages for equal input.

**Inputs, checked at the door.** A CameraInfo is taken once it gives a lens the head can use
(polsun_core.lens: plumb_bob or equidistant, positive focal lengths, finite K and D, no
binning, even sizes and region-of-interest offsets, a mask of its size, and no more blocks than
a PolarizationArray can number); else it is rejected with the field at fault as its reason and
the last good one stays. An image is rejected with a reason when it is no polarizer mosaic
(`encoding`), of odd or no size (`size`), when its data cannot hold its rows (`data_size`),
before any camera info (`no_camera_info`), or when it does not fit its camera info
(`size_mismatch`). Drivers publish a camera_info with every image, at its stamp: an image
takes the camera info of its own stamp when one came, else the latest.

**Outputs.** Every number is finite, as polsun_common.messages says: `aolp` and `dolp` per
superpixel (32FC1), a superpixel that is not valid (saturated, clipped at 0, masked) has AoLP 0
and DoLP −1 (not measured); `aolp_color` (rgb8) shows the AoLP as hue and the DoLP as value, the
invalid superpixels black; `polarization` has one measurement per block, sensor_id its index
(row-major over the block grid), the angle φ in the block's sensor frame, its σ, the degree
and the head-frame E-vector, `used` where the block is a measurement; a block without one has
angle 0, −1 as σ and degree, and a zero E-vector; `sun_estimate` and `sun_vector` are the
estimator's (polsun_common.messages: `sun_estimate` every frame, INSUFFICIENT when no block is
a measurement, `sun_vector` only when it is OK), from the frame's blocks
(polsun_core.block_estimator). All are stamped with the image's stamp and carry the camera's
frame (`camera_frame_id`, else the image's).
"""
from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass
from typing import Any

import numpy as np

from polsun_common import cdr, inputs
from polsun_common.inputs import Rejected
from polsun_common.messages import NOT_REPORTED, estimate_cdr
from polsun_common.stamps import NS_PER_S
from polsun_core import mosaic
from polsun_core.block_estimator import BlockEstimator
from polsun_core.camera import BlockStatus, CameraConfig, CameraHead, CameraMeasurement
from polsun_core.estimate import Estimate
from polsun_core.lens import Intrinsics
from polsun_core.solvers import e_vectors

MAX_BLOCKS = 2**16
"""Blocks a PolarizationArray can number (PolarizationMeasurement.sensor_id is uint16)."""
CAMERA_INFO_BUFFER = 32
"""Camera infos kept by stamp, for images that arrive after the next one's camera info."""
_NO_MEASUREMENT_IGNORES = (BlockStatus.OK, BlockStatus.MASKED, BlockStatus.OFF_LENS)


@dataclass(frozen=True)
class Frame:
    """One image measured: its blocks (and per-superpixel images when asked for), the stamp and
    the frame of its outputs."""

    measurement: CameraMeasurement
    sec: int
    nanosec: int
    frame_id: str

    def unusable(self) -> str | None:
        """Why the frame has no measurement (the status most of its blocks have, beyond the
        mask and the lens's edge), or None when it has one."""
        status = self.measurement.status
        if np.any(status == BlockStatus.OK):
            return None
        counts = np.bincount(status, minlength=len(BlockStatus))
        for ignored in _NO_MEASUREMENT_IGNORES:
            counts[ignored] = 0
        if not counts.any():
            return BlockStatus(int(np.bincount(status).argmax())).label
        return BlockStatus(int(counts.argmax())).label


class FrameProcessor:
    """image_raw and camera_info messages in, the camera node's outputs out."""

    def __init__(self, config: CameraConfig, frame_id: str = "") -> None:
        self.head = CameraHead(config)
        self.frame_id = frame_id
        """The outputs' frame; empty: the image's."""
        self.intrinsics: Intrinsics | None = None
        """The latest camera info taken."""
        self._by_stamp: OrderedDict[int, Intrinsics] = OrderedDict()

    def camera_info(self, msg: Any, now_ns: int) -> Intrinsics:
        """Take a sensor_msgs/CameraInfo; raises inputs.Rejected with the field it cannot take."""
        stamp = inputs.stamp(msg.header.stamp, now_ns)
        roi = msg.roi
        try:
            intrinsics = Intrinsics.from_camera_info(
                int(msg.width), int(msg.height), msg.k, msg.d, msg.distortion_model,
                int(msg.binning_x), int(msg.binning_y),
                (int(roi.x_offset), int(roi.y_offset), int(roi.width), int(roi.height)))
        except ValueError as error:
            raise Rejected(str(error).split(":")[0], str(error)) from None
        if intrinsics.width % 2 or intrinsics.height % 2:
            raise Rejected("size", f"a 2x2 polarizer mosaic needs an even width and height, got "
                                   f"{intrinsics.width} x {intrinsics.height}")
        rows, columns = mosaic.block_grid((intrinsics.height, intrinsics.width),
                                          self.head.config.block_size)
        if rows * columns > MAX_BLOCKS:
            raise Rejected("too_many_blocks",
                           f"block_size {self.head.config.block_size} makes {rows * columns} blocks "
                           f"of this {intrinsics.width} x {intrinsics.height} camera, more than the "
                           f"{MAX_BLOCKS} a PolarizationArray numbers: use a larger block_size")
        try:
            self.head.geometry(intrinsics)  # its rays, rows and the mask's fit, once per camera
        except ValueError as error:
            raise Rejected(str(error).split(":")[0], str(error)) from None
        self.intrinsics = intrinsics
        self._by_stamp[stamp] = intrinsics
        self._by_stamp.move_to_end(stamp)
        while len(self._by_stamp) > CAMERA_INFO_BUFFER:
            self._by_stamp.popitem(last=False)
        return intrinsics

    def image(self, msg: Any, now_ns: int, images: bool) -> Frame:
        """Measure a sensor_msgs/Image (`images`: with the per-superpixel AoLP/DoLP); raises
        inputs.Rejected with the reason it cannot."""
        encoding = msg.encoding
        if encoding not in mosaic.ENCODINGS:
            raise Rejected("encoding", f"{encoding!r} carries no polarizer mosaic; expected one of "
                                       f"{', '.join(sorted(mosaic.ENCODINGS))}")
        height, width, step = int(msg.height), int(msg.width), int(msg.step)
        if height < 2 or width < 2 or height % 2 or width % 2:
            raise Rejected("size", f"a 2x2 polarizer mosaic needs an even width and height, got "
                                   f"{width} x {height}")
        item = np.dtype(mosaic.ENCODINGS[encoding]).itemsize
        if step < width * item or len(msg.data) < step * height:
            raise Rejected("data_size", f"{len(msg.data)} bytes at step {step} cannot hold {height} "
                                        f"rows of {width} {encoding} pixels")
        stamp = inputs.stamp(msg.header.stamp, now_ns)
        intrinsics = self._by_stamp.get(stamp, self.intrinsics)
        if intrinsics is None:
            raise Rejected("no_camera_info", "no camera_info taken yet")
        if (width, height) != (intrinsics.width, intrinsics.height):
            raise Rejected("size_mismatch", f"{width} x {height} does not match the camera info's "
                                            f"{intrinsics.width} x {intrinsics.height}")
        raw = mosaic.image_array(msg.data, encoding, height, width, step, bool(msg.is_bigendian))
        measurement = self.head.measure(raw, encoding, intrinsics, images=images)
        sec, nanosec = divmod(stamp, NS_PER_S)
        return Frame(measurement, sec, nanosec, self.frame_id or msg.header.frame_id)


# -- the outputs ------------------------------------------------------------------------------

def _image(frame: Frame, values: np.ndarray, encoding: str) -> bytes:
    """A sensor_msgs/Image of little-endian `values` (rows, columns[, channels])."""
    data = values.tobytes()
    return cdr.pack_image(frame.sec, frame.nanosec, frame.frame_id, values.shape[0], values.shape[1],
                          encoding, False, len(data) // values.shape[0], data)


def polarization_images(frame: Frame) -> tuple[np.ndarray, np.ndarray]:
    """The per-superpixel AoLP and DoLP as published: float32, AoLP 0 and DoLP −1 where a
    superpixel is not valid."""
    images = frame.measurement.images
    assert images is not None, "measured without images"
    aolp = np.where(images.valid, images.aolp, np.float32(0.0))
    dolp = np.where(images.valid, images.dolp, np.float32(NOT_REPORTED))
    return aolp, dolp


def false_colour(aolp: np.ndarray, dolp: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """rgb8 (..., 3) for people: hue = AoLP (0 at ±90°, axial), saturation 1, value = DoLP
    (clipped to [0, 1]), black where not valid."""
    hue = aolp.astype(np.float32) + np.float32(0.5 * math.pi)
    hue *= np.float32(6.0 / math.pi)  # [0, 6]: the six sectors of the HSV hexcone
    value = np.where(valid, np.clip(dolp, 0.0, 1.0), 0.0).astype(np.float32)
    value *= np.float32(255.0)
    out = np.empty((*aolp.shape, 3), dtype=np.uint8)
    # with s = 1, each channel is a trapezoid in the hue: r = |h − 3| − 1, g = 2 − |h − 2|,
    # b = 2 − |h − 4|, each clipped to [0, 1]
    for channel, (centre, sign, offset) in enumerate(((3.0, 1.0, -1.0), (2.0, -1.0, 2.0), (4.0, -1.0, 2.0))):
        level = np.abs(hue - np.float32(centre))
        level *= np.float32(sign)
        level += np.float32(offset)
        np.clip(level, 0.0, 1.0, out=level)
        level *= value
        out[..., channel] = np.rint(level)
    return out


def image_outputs(frame: Frame) -> tuple[bytes, bytes, bytes]:
    """aolp and dolp (32FC1) and aolp_color (rgb8), as CDR bytes."""
    aolp, dolp = polarization_images(frame)
    assert frame.measurement.images is not None
    colour = false_colour(aolp, dolp, frame.measurement.images.valid)
    little = np.dtype("<f4")
    return (_image(frame, aolp.astype(little), "32FC1"), _image(frame, dolp.astype(little), "32FC1"),
            _image(frame, colour, "rgb8"))


def polarization_fields(m: CameraMeasurement) -> dict[str, np.ndarray]:
    """Each block's numbers as published (n,) and (n, 3), named as cdr.encode_polarization
    takes them: what a block did not measure is not reported."""
    measured = m.ok & np.isfinite(m.phi) & np.isfinite(m.phi_stddev)
    phi = np.where(measured, m.phi, 0.0)
    return {"angle": phi,
            "angle_stddev": np.where(measured, m.phi_stddev, NOT_REPORTED),
            "degree": np.where(measured & np.isfinite(m.degree), m.degree, NOT_REPORTED),
            "e_vector": np.where(measured[:, None], e_vectors(m.a, m.b, phi), 0.0),
            "used": measured}


def polarization_output(frame: Frame) -> bytes:
    """polarization (polsun_msgs/PolarizationArray), as CDR bytes."""
    fields = polarization_fields(frame.measurement)
    headers = cdr.Stamped(np.array([frame.sec], np.int32), np.array([frame.nanosec], np.uint32),
                          np.zeros(1, np.int64), (frame.frame_id,))
    return cdr.encode_polarization(headers, sensor_ids=range(fields["used"].size),
                                   **{name: values[None] for name, values in fields.items()})[0]


def sun_estimate(estimator: BlockEstimator, frame: Frame) -> Estimate:
    """The frame's sun from its blocks (the estimator's state carries from frame to frame)."""
    m = frame.measurement
    return estimator.estimate(m.phi, m.phi_stddev, m.degree, m.degree_stddev, m.ok, m.a, m.b)


def sun_outputs(estimate: Estimate, frame: Frame) -> tuple[bytes | None, bytes | None]:
    """sun_estimate (None if it fails its check) and sun_vector (None unless OK), as CDR bytes
    (polsun_common.messages.estimate_cdr, the estimator's)."""
    return estimate_cdr(estimate, frame.sec, frame.nanosec, frame.frame_id)
