"""A division-of-focal-plane polarization mosaic: raw image → superpixels and blocks → Stokes,
angle and degree of polarization with their variances, and the frame's own noise.

**Layout.** Each 2 × 2 calculation unit holds four polarizers; a :class:`MosaicLayout` names the
polarizer angle at each position, row-major ((0,0), (0,1), (1,0), (1,1)). The default is Sony's
IMX250MZR (and IMX253/264MZR): 90° 45° over 135° 0°, its angles counting counter-clockwise on
the displayed image (the 45° polarizer rises to the right), from image +x towards −y. Every
angle here (polarizer axes, AoLP) counts that way, from image +x: the direction a layout's
labels count, and the angle of its grid to the image x axis, are part of the layout.

**Stokes.** With polarizer axes β_k, an ideal polarizer passes I_k = ½ (S0 + S1 cos 2β_k +
S2 sin 2β_k). Four measurements of three unknowns: S = P I with P the pseudo-inverse (for the
default S0 = ½ ΣI, S1 = I0 − I90, S2 = I45 − I135), AoLP ψ = ½ atan2(S2, S1), DoLP
d = √(S1² + S2²)/S0. The fourth combination, the unit vector n orthogonal to the model
(n·I = ½(I0 + I90 − I45 − I135) for the default), is zero for any light and measures the
noise.

**Noise.** A pixel's variance is slope·(I − black) + intercept in DN² (shot noise at 1/gain DN
per DN, read noise and quantisation). By default both are measured from the frame: n·I of a
superpixel has the variance slope·x + intercept at x = Σ n_k² (I_k − black), fitted across a
subsample of superpixels robustly (:func:`frame_noise`), so that edges and clouds inside a
superpixel do not inflate it. For the default layout n·I is the 2 × 2 checkerboard, blind to
linear gradients. The variances of ψ and d are first order (the camera's analogue of seed
eq. 5), from the pixel variances of the four channels.

**Blocks.** B × B superpixels; a block's four channels are each fitted with a plane over its
B² samples and evaluated at the block centre, since the four polarizers of a superpixel sit
half a pixel from its centre in different directions (a gradient of the sky across the block
would otherwise bias the angle); the partial blocks at the right and bottom edges are dropped.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from polsun_core.validation import invalid

SONY_IMX250MZR: tuple[float, ...] = (90.0, 45.0, 135.0, 0.0)
"""Polarizer angles (deg) of Sony's calculation unit, row-major: 90° 45° over 135° 0°."""

DIRECTIONS: dict[str, float] = {"counter_clockwise": 1.0, "clockwise": -1.0}
"""The sense in which a layout's angles count on the displayed image, from image +x."""

ENCODINGS: dict[str, type[np.unsignedinteger]] = {
    "mono8": np.uint8, "mono16": np.uint16,
    **{f"bayer_{order}{bits}": dtype for order in ("rggb", "bggr", "gbrg", "grbg")
       for bits, dtype in (("8", np.uint8), ("16", np.uint16))},
}
"""sensor_msgs/Image encodings that carry a raw polarizer mosaic. Polarization drivers publish
it as mono or as a Bayer encoding; either way the values are the raw mosaic, read like mono."""

QUANTIZATION_VARIANCE = 1.0 / 12.0
"""DN², the variance of rounding to an integer: the floor of a pixel's variance."""

NOISE_SAMPLES = 16384
"""Superpixels (a regular subsample) the frame's noise is fitted on: per-bin variances to a few
per cent for a few milliseconds."""

MIN_NOISE_SAMPLES = 1024
"""Fewer usable superpixels than this and the frame's noise is not measured."""

NOISE_BINS = 16
NOISE_PASSES = 4
"""Reweighting passes of the noise fit after its binned start (each clips at _CLIP σ of the last)."""
_CLIP = 2.5
"""Noise samples beyond this many of their σ are not noise; 2.5 rather than 3 trades a little
precision on a clean sky for less inflation by edges and texture of a few σ."""
_MEDIAN_CHI2_1 = 0.4549364231195724
"""Median of χ²(1): median(r²) / this estimates the variance of a Gaussian r."""
_CLIPPED_MEAN = 1.0 - 2.0 * _CLIP * math.exp(-0.5 * _CLIP**2) / math.sqrt(2.0 * math.pi) / math.erf(
    _CLIP / math.sqrt(2.0))
"""E[z² | |z| < _CLIP] for a standard normal z: the mean of clipped squares is this times σ²."""


@dataclass(frozen=True)
class MosaicLayout:
    """The polarizers of a 2 × 2 calculation unit and how their angles are counted.

    ``angles_deg`` row-major ((0,0), (0,1), (1,0), (1,1)); ``direction`` how they count on the
    displayed image from image +x (``counter_clockwise``: towards −y, Sony's); ``grid_angle_deg``
    the angle of the grid's 0° axis from image +x, counted the same way. The derived fields are
    the polarizer axes β_k (rad, counter-clockwise on the displayed image from +x), the Stokes
    matrix P (3 × 4) and the redundancy vector n (4,).
    """

    angles_deg: tuple[float, ...] = SONY_IMX250MZR
    direction: str = "counter_clockwise"
    grid_angle_deg: float = 0.0
    axes: np.ndarray = field(init=False, repr=False, compare=False)
    stokes_matrix: np.ndarray = field(init=False, repr=False, compare=False)
    redundancy: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        angles = tuple(float(a) for a in self.angles_deg)
        if len(angles) != 4 or not all(math.isfinite(a) for a in angles):
            invalid("layout_deg", f"expected 4 finite polarizer angles (row-major 2x2), got {list(angles)}")
        if self.direction not in DIRECTIONS:
            invalid("angle_direction", f"must be one of {sorted(DIRECTIONS)}, got {self.direction!r}")
        if not math.isfinite(self.grid_angle_deg):
            invalid("grid_angle_deg", f"must be finite, got {self.grid_angle_deg}")
        axes = DIRECTIONS[self.direction] * np.radians(np.asarray(angles) + self.grid_angle_deg)
        design = 0.5 * np.stack([np.ones(4), np.cos(2.0 * axes), np.sin(2.0 * axes)], axis=-1)
        left, singular, _ = np.linalg.svd(design)
        if singular[-1] < 1e-6 * singular[0]:
            invalid("layout_deg", f"needs three different polarizer angles (mod 180°), got {list(angles)}")
        redundancy = left[:, 3] * np.sign(left[np.argmax(np.abs(left[:, 3])), 3])
        for name, value in (("angles_deg", angles), ("axes", axes),
                            ("stokes_matrix", np.linalg.pinv(design)), ("redundancy", redundancy)):
            if isinstance(value, np.ndarray):
                value.setflags(write=False)
            object.__setattr__(self, name, value)

    def flipped(self, reverse_x: bool, reverse_y: bool) -> MosaicLayout:
        """The layout of the same sensor read out mirrored (GenICam ReverseX / ReverseY).

        A mirror moves each polarizer to the mirrored position of the (even-sized) image's
        unit and turns every angle into its negative, so one flip reverses the direction the
        labels count; both flips are a half turn, which changes neither. The grid angle stays.
        """
        order = [0, 1, 2, 3]
        if reverse_x:
            order = [order[1], order[0], order[3], order[2]]
        if reverse_y:
            order = [order[2], order[3], order[0], order[1]]
        direction = self.direction
        if reverse_x != reverse_y:
            direction = "clockwise" if direction == "counter_clockwise" else "counter_clockwise"
        return MosaicLayout(tuple(self.angles_deg[k] for k in order), direction, self.grid_angle_deg)


def image_array(data: bytes | bytearray | memoryview | np.ndarray, encoding: str, height: int, width: int,
                step: int, is_bigendian: bool = False) -> np.ndarray:
    """The raw mosaic (height, width) of a sensor_msgs/Image's fields (``data`` any buffer, as
    rclpy's array.array), as a view of it where the byte order allows."""
    dtype = _encoding_dtype(encoding)
    item = np.dtype(dtype).itemsize
    buffer = (data.reshape(-1).view(np.uint8) if isinstance(data, np.ndarray)
              else np.frombuffer(data, dtype=np.uint8))
    if step < width * item or buffer.size < step * height:
        invalid("image", f"{buffer.size} bytes at step {step} cannot hold {height} rows of {width} "
                         f"{encoding} pixels")
    rows = buffer[:step * height].reshape(height, step)[:, :width * item]
    stored = np.dtype(dtype).newbyteorder(">" if is_bigendian else "<")
    return rows.view(stored).astype(dtype, copy=False)


def _encoding_dtype(encoding: str) -> type[np.unsignedinteger]:
    try:
        return ENCODINGS[encoding]
    except KeyError:
        invalid("encoding", f"must be one of {sorted(ENCODINGS)}, got {encoding!r}")


def top_code(encoding: str) -> int:
    """The largest value an encoding can carry: a pixel there is saturated by default."""
    return int(np.iinfo(_encoding_dtype(encoding)).max)


def raw_mosaic(image: np.ndarray, encoding: str) -> np.ndarray:
    """Check a raw mosaic (height, width) against its encoding; both sides must be even."""
    dtype = _encoding_dtype(encoding)
    if image.ndim != 2 or image.dtype != dtype:
        invalid("image", f"{encoding} needs a 2-D {np.dtype(dtype).name} array, got {image.ndim}-D "
                         f"{image.dtype}")
    height, width = image.shape
    if height % 2 or width % 2:
        invalid("image", f"a 2x2 polarizer mosaic needs an even width and height, got {width} x {height}")
    return image


def superpixel_planes(raw: np.ndarray) -> np.ndarray:
    """The four polarizer channels (4, H/2, W/2) float32, one plane per 2 × 2 position
    (row-major, as the layout's angles): plane 2p + q is raw[p::2, q::2]."""
    height, width = raw.shape
    planes = np.empty((2, 2, height // 2, width // 2), dtype=np.float32)
    planes[...] = raw.reshape(height // 2, 2, width // 2, 2).transpose(1, 3, 0, 2)
    return planes.reshape(4, height // 2, width // 2)


def block_grid(shape: tuple[int, int], block_size: int) -> tuple[int, int]:
    """Whole blocks (rows, columns) of `block_size` superpixels in an image of `shape` pixels."""
    return shape[0] // (2 * block_size), shape[1] // (2 * block_size)


class BlockSums(NamedTuple):
    """Per channel and whole block (4, rows, columns), float64: the sum as measured, the sum as
    if every sample sat at the block centre, and the squared residual of the channel's plane
    (:func:`block_sums`)."""

    plain: np.ndarray
    centre: np.ndarray
    plane_residual: np.ndarray


def block_sums(planes: np.ndarray, block_size: int) -> BlockSums:
    """Each channel's block sums, plain and at the block centre, and how far its samples are
    from a plane.

    The centre sum is N times the value at the block centre of the least-squares plane through
    the channel's N = B² samples: channel 2p + q sits (q − ½, p − ½) pixels from its
    superpixel's centre, so without it a gradient across the block shifts the four channels
    against each other. The plane's residual sum of squares (N − 3 dof) shows what a plane
    cannot follow: an edge or texture inside the block. A one-superpixel block has no plane:
    its centre sums are its sums and its residual is zero.
    """
    b = block_size
    rows, columns = planes.shape[1] // b, planes.shape[2] // b
    if b == 1:
        plain = planes[:, :rows, :columns].astype(np.float64)
        return BlockSums(plain, plain, np.zeros_like(plain))
    view = planes[:, :rows * b, :columns * b].reshape(4 * rows, b, columns * b)
    local = np.arange(b) - 0.5 * (b - 1)  # superpixel offsets from the block centre
    # Down the rows, then across by strided slices, in float32: Σ I of 16-bit samples is exact up
    # to B = 16 (below 2^24) and within 1e-7 beyond. Plain ufunc loops: BLAS would thread these
    # small products, which costs more than it saves on a loaded machine.
    down = np.empty((3, 4 * rows, columns * b), dtype=np.float32)
    view.sum(axis=1, out=down[0])
    np.einsum("kic,i->kc", view, local.astype(np.float32), out=down[1])
    np.einsum("kic,kic->kc", view, view, out=down[2])
    across = down[:, :, 0::b].copy()
    moment_x = np.float32(local[0]) * down[0, :, 0::b]
    for j in range(1, b):
        across += down[:, :, j::b]
        moment_x += np.float32(local[j]) * down[0, :, j::b]
    shape = (4, rows, columns)
    plain, moment_y, residual = (a.reshape(shape).astype(np.float64) for a in across)
    moment_x = moment_x.reshape(shape).astype(np.float64)
    count = b * b
    second = count * (count - 1) / 12.0  # Σ of a local coordinate squared over the block
    offset_x = 0.5 * (np.array([0.0, 1.0, 0.0, 1.0]) - 0.5)[:, None, None]  # px → superpixels
    offset_y = 0.5 * (np.array([0.0, 0.0, 1.0, 1.0]) - 0.5)[:, None, None]
    centre = plain - (count / second) * (offset_x * moment_x + offset_y * moment_y)
    # Σ I² less what the plane explains, (Σ I)²/N + (Σ I x)²/Σx² + (Σ I y)²/Σy², in place
    residual -= plain * plain / count
    moment_x *= moment_x
    moment_y *= moment_y
    moment_x += moment_y
    moment_x /= second
    residual -= moment_x
    return BlockSums(plain, centre, np.maximum(residual, 0.0, out=residual))


def block_total(plane: np.ndarray, block_size: int) -> np.ndarray:
    """The sum of one per-superpixel quantity (H/2, W/2) over every whole block, float64 (added
    in the plane's dtype, as :func:`block_sums`)."""
    b = block_size
    rows, columns = plane.shape[0] // b, plane.shape[1] // b
    down = plane[:rows * b, :columns * b].reshape(rows, b, columns * b).sum(axis=1)
    total = down[:, 0::b].copy()
    for j in range(1, b):
        total += down[:, j::b]
    return total.astype(np.float64)


def centre_variance_factor(block_size: int) -> float:
    """How much a centre sum's variance exceeds the plain sum's: the plane's slopes come from the
    same samples, 1 + 1.5 / (B² − 1) (1 for B = 1)."""
    return 1.0 if block_size == 1 else 1.0 + 1.5 / (block_size * block_size - 1.0)


def block_range(raw: np.ndarray, block_size: int) -> tuple[np.ndarray, np.ndarray]:
    """The smallest and largest raw value in every whole block (rows, columns): a pixel at the
    bottom of the converter's range is clipped dark, one at the top saturated."""
    rows, columns = block_grid(raw.shape, block_size)
    side = 2 * block_size
    view = raw[:rows * side, :columns * side].reshape(rows, side, columns * side)
    # down the rows, then across by strided slices: numpy reduces a short last axis slowly
    low, high = view.min(axis=1), view.max(axis=1)
    block_low, block_high = low[:, 0::side].copy(), high[:, 0::side].copy()
    for j in range(1, side):
        np.minimum(block_low, low[:, j::side], out=block_low)
        np.maximum(block_high, high[:, j::side], out=block_high)
    return block_low, block_high


def _combine(planes: np.ndarray, coefficients: np.ndarray) -> np.ndarray:
    """Σ c_k planes_k in the planes' dtype, adding planes of equal |c_k| before scaling once
    (the default layout's rows are ±1 and ±½, so this is mostly additions)."""
    total: np.ndarray | None = None
    for magnitude in np.unique(np.round(np.abs(coefficients), 12)):
        if magnitude < 1e-12:
            continue
        group: np.ndarray | None = None
        for c, plane in zip(coefficients, planes):
            if abs(abs(c) - magnitude) < 1e-12:
                if group is None:
                    group = plane.copy() if c > 0 else -plane
                elif c > 0:
                    group += plane
                else:
                    group -= plane
        assert group is not None  # the magnitude came from these coefficients
        if magnitude != 1.0:
            group *= planes.dtype.type(magnitude)
        total = group if total is None else np.add(total, group, out=total)
    assert total is not None  # a layout has no zero row (its design has rank 3)
    return total


def stokes(intensity: np.ndarray, layout: MosaicLayout) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """S0, S1, S2 of the four channels' intensities (4, ...): P I, in their dtype (new arrays)."""
    p = layout.stokes_matrix
    return _combine(intensity, p[0]), _combine(intensity, p[1]), _combine(intensity, p[2])


@dataclass(frozen=True)
class PolarizationImages:
    """Per-superpixel images (H/2, W/2) float32: AoLP (rad, counter-clockwise on the displayed
    image from +x, in [−π/2, π/2]), DoLP and S0 above the black level (DN); and bool `valid`:
    the superpixels whose four pixels are inside the converter's range (above 0, below the
    saturation level) with S0 above black, where AoLP and DoLP mean something."""

    aolp: np.ndarray
    dolp: np.ndarray
    intensity: np.ndarray
    valid: np.ndarray


def polarization_images(planes: np.ndarray, layout: MosaicLayout, black_level: float = 0.0,
                        saturation: float = math.inf) -> PolarizationImages:
    """AoLP, DoLP and S0 of every superpixel, in float32 (exact Stokes for integer data), and
    which are valid (pixels below `saturation`)."""
    valid = planes.max(axis=0) < np.float32(saturation)
    valid &= planes.min(axis=0) > 0.0
    s0, s1, s2 = stokes(planes, layout)
    # S0 = Σ P₀ₖ Iₖ and Σ P₀ₖ = 2: the black level of every channel counts twice
    s0 -= np.float32(2.0 * black_level)
    valid &= s0 > 0.0
    aolp = np.arctan2(s2, s1)
    aolp *= np.float32(0.5)
    s1 *= s1
    s2 *= s2
    s1 += s2
    np.sqrt(s1, out=s1)
    with np.errstate(divide="ignore", invalid="ignore"):
        s1 /= s0
    return PolarizationImages(aolp, s1, s0, valid)


@dataclass(frozen=True)
class NoiseModel:
    """A pixel's variance in DN², slope · (I − black) + intercept, and how it was found:
    ``samples`` superpixels of the frame, or 0 for a camera's stated gain and read noise."""

    slope: float
    intercept: float
    samples: int = 0

    def variance(self, signal: np.ndarray, count: float) -> np.ndarray:
        """Variance of sums of `count` pixels whose signal above black sums to `signal`."""
        return self.slope * np.maximum(signal, 0.0) + count * self.intercept

    @property
    def gain_e_per_dn(self) -> float:
        """The conversion gain (e⁻/DN) of this noise's shot noise, 1/slope (inf without any)."""
        return 1.0 / self.slope if self.slope > 0.0 else math.inf

    @property
    def read_noise_e(self) -> float:
        """The read noise (e⁻ rms) of this noise: what the intercept holds beyond rounding, in
        electrons (NaN without shot noise to convert by)."""
        if self.slope <= 0.0:
            return math.nan
        return math.sqrt(max(self.intercept - QUANTIZATION_VARIANCE, 0.0)) / self.slope


def sensor_noise(gain_e_per_dn: float, read_noise_e: float) -> NoiseModel:
    """The noise of a camera's stated conversion gain (e⁻/DN) and read noise (e⁻ rms):
    shot noise 1/gain DN² per DN, read noise (read/gain)², and quantisation."""
    if not (math.isfinite(gain_e_per_dn) and gain_e_per_dn > 0.0):
        invalid("gain_e_per_dn", f"must be positive, got {gain_e_per_dn}")
    if not (math.isfinite(read_noise_e) and read_noise_e >= 0.0):
        invalid("read_noise_e", f"must be >= 0, got {read_noise_e}")
    return NoiseModel(1.0 / gain_e_per_dn, (read_noise_e / gain_e_per_dn) ** 2 + QUANTIZATION_VARIANCE)


def redundancy(planes: np.ndarray, layout: MosaicLayout) -> np.ndarray:
    """n·I of every superpixel (H/2, W/2), in the planes' dtype: zero but for noise and for
    structure inside the superpixel (an edge), whatever the light's polarization."""
    return _combine(planes, layout.redundancy)


def noise_stride(superpixels: int) -> int:
    """Every how many superpixel rows and columns the frame's noise is sampled, for about
    NOISE_SAMPLES samples of a frame of `superpixels`."""
    return max(1, math.ceil(math.sqrt(superpixels / NOISE_SAMPLES)))


def noise_samples(planes: np.ndarray, residual: np.ndarray, layout: MosaicLayout, black_level: float,
                  saturation: float, stride: int, first_row: int = 0,
                  excluded: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """x = Σ n_k² (I_k − black) and r² of the superpixels on the sampling grid (rows
    first_row, first_row + stride, ..., every stride-th column) whose channels are all inside
    the converter's range (above 0, below `saturation`) and which `excluded` (True = not used)
    leaves; `residual` is their redundancy n·I."""
    rows = slice(first_row, None, stride)
    sample = planes[:, rows, ::stride].reshape(4, -1).astype(np.float64)
    r2 = residual[rows, ::stride].reshape(-1).astype(np.float64) ** 2
    usable = (sample.max(axis=0) < saturation) & (sample.min(axis=0) > 0.0)
    if excluded is not None:
        usable &= ~excluded[rows, ::stride].reshape(-1)
    n = layout.redundancy
    return (n * n) @ (sample[:, usable] - black_level), r2[usable]


def fit_noise(x: np.ndarray, r2: np.ndarray) -> NoiseModel | None:
    """The pixel noise from samples of x and r² (:func:`noise_samples`); None with fewer than
    MIN_NOISE_SAMPLES.

    Iteratively reweighted least squares of r² on x (weights 1/σ⁴(x), the inverse variance of
    r²), each pass keeping the samples within 2.5 of their σ(x) and dividing by the mean of
    clipped squares; it starts from sigma-clipped variances of equal-count bins of x, so that
    edges and cloud borders, whose |r| is far above the noise, drop out.
    """
    if x.size < MIN_NOISE_SAMPLES:
        return None
    bins = min(NOISE_BINS, x.size // (MIN_NOISE_SAMPLES // 4))
    per_bin = x.size // bins
    order = np.argsort(x)[:bins * per_bin].reshape(bins, per_bin)
    bin_r2 = r2[order]
    variance = np.maximum(np.median(bin_r2, axis=1) / _MEDIAN_CHI2_1, QUANTIZATION_VARIANCE)
    for _ in range(3):
        kept = bin_r2 < _CLIP * _CLIP * variance[:, None]
        variance = np.maximum((bin_r2 * kept).sum(axis=1) / np.maximum(kept.sum(axis=1), 1)
                              / _CLIPPED_MEAN, QUANTIZATION_VARIANCE)
    slope, intercept = _fit_variance(np.median(x[order], axis=1), variance, variance)
    for _ in range(NOISE_PASSES):
        line = slope * x + intercept
        kept = r2 < _CLIP * _CLIP * line
        slope, intercept = _fit_variance(x[kept], r2[kept] / _CLIPPED_MEAN, line[kept])
    return NoiseModel(slope, intercept, int(x.size))


def frame_noise(planes: np.ndarray, residual: np.ndarray, layout: MosaicLayout, black_level: float,
                saturation: float, excluded: np.ndarray | None = None) -> NoiseModel | None:
    """The noise of a whole frame (module docstring) from its superpixels' redundancy
    `residual` (H/2, W/2): :func:`noise_samples` on its sampling grid, :func:`fit_noise`."""
    return fit_noise(*noise_samples(planes, residual, layout, black_level, saturation,
                                    noise_stride(residual.size), excluded=excluded))


def _fit_variance(x: np.ndarray, variance: np.ndarray, weight_variance: np.ndarray) -> tuple[float, float]:
    """Least squares variance ≈ slope x + intercept, weights 1 / weight_variance², with slope ≥ 0
    and intercept ≥ the quantisation floor."""
    w = 1.0 / weight_variance**2
    sw, sx, sy = w.sum(), (w * x).sum(), (w * variance).sum()
    sxx, sxy = (w * x * x).sum(), (w * x * variance).sum()
    det = sw * sxx - sx * sx
    if det > 1e-9 * sw * sxx:
        slope = (sw * sxy - sx * sy) / det
        intercept = (sy - slope * sx) / sw
    else:  # no spread in x: all of it shot noise above the floor
        slope, intercept = (sy / sw - QUANTIZATION_VARIANCE) / max(sx / sw, 1e-12), QUANTIZATION_VARIANCE
    if slope < 0.0:
        slope, intercept = 0.0, sy / sw
    if intercept < QUANTIZATION_VARIANCE:
        intercept = QUANTIZATION_VARIANCE
        slope = max(0.0, float((w * x * (variance - intercept)).sum() / max(sxx, 1e-300)))
    return float(slope), float(intercept)


@dataclass(frozen=True)
class BlockPolarization:
    """Per block (any shape): AoLP ψ (rad, as :class:`PolarizationImages`), DoLP, S0 above black
    per superpixel (DN) and their first-order variances."""

    aolp: np.ndarray
    aolp_variance: np.ndarray
    dolp: np.ndarray
    dolp_variance: np.ndarray
    intensity: np.ndarray
    intensity_variance: np.ndarray


def block_polarization(sums: np.ndarray, count: int, layout: MosaicLayout, noise: NoiseModel,
                       black_level: float = 0.0, variance_factor: float = 1.0) -> BlockPolarization:
    """ψ, d, S0 and their variances from each channel's sum over the `count` superpixels of a
    block (4, ...).

    Channels are independent with variance variance_factor · noise.variance(sum − count·black);
    ψ = ½ atan2(S2, S1) has gradient (S1 ∇S2 − S2 ∇S1) / (2 L²) and d = L/S0 has
    (S1 ∇S1 + S2 ∇S2)/(L S0) − L ∇S0/S0² (L² = S1² + S2², ∇Sⱼ = row j of P: S = P I).
    """
    p = layout.stokes_matrix
    signal = np.asarray(sums, dtype=float) - count * black_level
    v = variance_factor * noise.variance(signal, count)
    s0, s1, s2 = np.einsum("jk,k...->j...", p, signal)
    # Σ_k P_ik P_jk v_k for (i, j) = 00, 11, 22, 01, 02, 12: every variance below is a quadratic
    # form in these, so no per-channel gradient is ever formed
    pairs = np.stack([p[0] * p[0], p[1] * p[1], p[2] * p[2], p[0] * p[1], p[0] * p[2], p[1] * p[2]])
    v00, v11, v22, v01, v02, v12 = np.einsum("jk,k...->j...", pairs, v)
    with np.errstate(divide="ignore", invalid="ignore"):
        l2 = s1 * s1 + s2 * s2
        length = np.sqrt(l2)
        # ∇ψ = (S1 ∇S2 − S2 ∇S1) / (2 L²); unpolarized to the last count, the angle is anything
        angle_variance = (s1 * s1 * v22 - 2.0 * s1 * s2 * v12 + s2 * s2 * v11) / (4.0 * l2 * l2)
        # ∇d = a ∇S1 + b ∇S2 + c ∇S0 with a, b = S1, S2 / (L S0) and c = −L / S0²
        a, b, c = s1 / (length * s0), s2 / (length * s0), -length / (s0 * s0)
        degree_variance = (a * a * v11 + b * b * v22 + c * c * v00
                           + 2.0 * (a * b * v12 + a * c * v01 + b * c * v02))
        return BlockPolarization(
            aolp=0.5 * np.arctan2(s2, s1),
            aolp_variance=np.where(l2 > 0.0, angle_variance, np.inf),
            dolp=length / s0,
            dolp_variance=degree_variance,
            intensity=s0 / count,
            intensity_variance=v00 / count**2)
