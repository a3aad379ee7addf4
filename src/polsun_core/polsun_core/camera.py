"""A polarization camera as a head of many sensors: a raw mosaic → one measurement per block of
superpixels, in polsun's sensor-frame convention, for the estimator core.

Each block is a sensor whose frame is the camera's optical frame carried along the block's view
ray r (through the block centre, polsun_core.lens) by the minimal rotation onto the optical
axis: rows a = x_A, b = y_A with a × b = z_A = r (:func:`polsun_core.lens.meridional_rows`). The
head frame is the camera's optical frame (x right, y down, z forward). An ideal lens keeps the
light's s and p components, so the E-vector e at the sensor has optical-frame components
(a·e, b·e); the mosaic measures it as the AoLP ψ counted counter-clockwise on the displayed image
(from +x towards −y), (a·e, b·e) ∝ (cos ψ, −sin ψ). In polsun's convention u = −sin φ a + cos φ b,
so φ = −ψ − π/2, wrapped to (−π/2, π/2], and σ_φ = σ_ψ.

Blocks are left out with a :class:`BlockStatus`: masked (any pixel of the mask nonzero), off
the lens (the lens model has no ray for the block centre), saturated (any pixel at or above the
saturation level: the sun's glare), dark (any pixel at 0, clipped below the converter's
range), no noise (the frame had too few usable superpixels to measure its noise), dark also
with S0 below ``min_intensity_snr`` of its own noise, and inconsistent, in that order.
Inconsistent is two χ² tests of what the measurement assumes, each at half
``inconsistency_significance``: the superpixels'
redundancies n·I, zero for any light, against their noise (B² dof), and each channel's
residual from a plane across the block against its noise (4(B² − 3) dof). Either finds an
edge inside the block (the horizon, a cloud's border, the lens's field stop), which would bias
its angle; an edge through the middle of a superpixel, along its rows or columns, is invisible
to the first, so one-superpixel blocks are tested weakly. Rays and rows are computed once per
intrinsics (:class:`CameraHead` keeps the last few).
"""
from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from polsun_core import mosaic
from polsun_core.geometry import wrap_half_turn
from polsun_core.head import Status
from polsun_core.information import chi2_quantile
from polsun_core.lens import Intrinsics, meridional_rows
from polsun_core.validation import invalid, setting

MAX_BLOCK_SIZE = 256
"""Superpixels per block side (a block of 512 × 512 pixels is far beyond any use)."""

_GEOMETRY_CACHE = 4
BAND_SUPERPIXELS = 1 << 17
"""About this many superpixels (2 MB of float32 planes) are processed at a time."""


class BlockStatus(Status):
    """Why a block is (not) a measurement."""

    OK = 0
    MASKED = 1
    OFF_LENS = 2
    SATURATED = 3
    NO_NOISE = 4
    DARK = 5
    INCONSISTENT = 6
    """The block's superpixels disagree with any polarized light beyond their noise: an edge
    inside it (the horizon, a cloud's border, the lens's field stop, an obstacle not masked)."""


@dataclass(frozen=True)
class CameraConfig:
    """The camera head's settings (the node's parameters; degrees where suffixed ``_deg``).

    ``layout_deg``: the sensor's polarizer angles, row-major 2 × 2 as the sensor reads out
    unmirrored; ``angle_direction``: how they count on the displayed image from +x
    (``counter_clockwise``, Sony's, or ``clockwise``); ``grid_angle_deg``: the grid's 0° axis
    from image +x, counted the same way; ``reverse_x``/``reverse_y``: the camera's ReverseX /
    ReverseY readout (the layout and direction follow, :meth:`MosaicLayout.flipped`);
    ``block_size``: superpixels per block side; ``black_level_dn``: the pixels' offset;
    ``saturation_dn``: a pixel at or above it is saturated (None: the encoding's top code; a
    12-bit camera in mono16 tops out at 4095, or 65520 left-aligned); ``min_intensity_snr``:
    blocks whose S0 is below this many of its own standard deviations are dark;
    ``inconsistency_significance``: the chance that a block without an edge is called
    inconsistent (module docstring);
    ``gain_e_per_dn`` and ``read_noise_e``: the camera's stated noise, both or neither (None:
    measured from each frame); ``mask``: an image of the frame's size, nonzero = excluded
    (mast, vehicle, trees). The fields made with `setting` are the camera node's parameters
    (polsun_camera.camera_parameters, where 0 stands for None).
    """

    layout_deg: tuple[float, ...] = setting(
        mosaic.SONY_IMX250MZR, "deg, the four polarizer angles of the 2x2 calculation unit, row-major, "
        "as the sensor reads out unmirrored (Sony IMX250MZR: 90, 45, 135, 0).")
    angle_direction: str = setting(
        "counter_clockwise", "How layout_deg counts on the displayed image from image +x: "
        "counter_clockwise (towards -y, Sony's) or clockwise.")
    grid_angle_deg: float = setting(
        0.0, "deg, the polarizer grid's 0° axis from image +x, counted as angle_direction says "
        "(a sensor glued in rotated).", (-180.0, 180.0))
    reverse_x: bool = setting(False, "The camera reads out mirrored left to right (GenICam ReverseX).")
    reverse_y: bool = setting(False, "The camera reads out mirrored top to bottom (GenICam ReverseY).")
    block_size: int = setting(12, "Superpixels (2x2 pixels) per block side: one measurement per block "
                              "(12: 2.2° of a 5-megapixel fisheye's sky; docs/camera.md, the sun estimate).",
                              (1, MAX_BLOCK_SIZE))
    black_level_dn: float = setting(0.0, "DN, the pixels' offset (the camera's black level).",
                                    (0.0, 65535.0))
    saturation_dn: float | None = setting(
        None, "DN, a pixel at or above it is saturated; 0 = the encoding's top code (a 12-bit "
        "camera in mono16: 4095, or 65520 left-aligned).", (0.0, 65535.0))
    min_intensity_snr: float = setting(
        10.0, "Blocks whose S0 is below this many of its own standard deviations are dark.",
        (0.0, 1e6))
    inconsistency_significance: float = setting(
        1e-6, "The chance that a block without an edge inside is called inconsistent (two χ² tests).",
        (1e-15, 0.5))
    gain_e_per_dn: float | None = setting(
        None, "e-/DN, the camera's stated conversion gain; 0 = measure the noise from each frame "
        "(with read_noise_e).", (0.0, 1e6))
    read_noise_e: float | None = setting(
        None, "e- rms, the camera's stated read noise, used with gain_e_per_dn.", (0.0, 1e6))
    mask: np.ndarray | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        _ = self.layout  # checks the layout's three settings
        if int(self.block_size) != self.block_size or not 1 <= self.block_size <= MAX_BLOCK_SIZE:
            invalid("block_size", f"must be an integer in [1, {MAX_BLOCK_SIZE}], got {self.block_size}")
        if not (math.isfinite(self.black_level_dn) and self.black_level_dn >= 0.0):
            invalid("black_level_dn", f"must be >= 0, got {self.black_level_dn}")
        if self.saturation_dn is not None and not (math.isfinite(self.saturation_dn)
                                                   and self.saturation_dn > self.black_level_dn):
            invalid("saturation_dn", f"must be above black_level_dn, got {self.saturation_dn}")
        if not (math.isfinite(self.min_intensity_snr) and self.min_intensity_snr >= 0.0):
            invalid("min_intensity_snr", f"must be >= 0, got {self.min_intensity_snr}")
        if not 0.0 < self.inconsistency_significance < 1.0:
            invalid("inconsistency_significance",
                    f"must be in (0, 1), got {self.inconsistency_significance}")
        if (self.gain_e_per_dn is None) != (self.read_noise_e is None):
            invalid("gain_e_per_dn", "give gain_e_per_dn and read_noise_e together, or neither "
                                     "to measure the noise from each frame")
        if self.gain_e_per_dn is not None and self.read_noise_e is not None:
            mosaic.sensor_noise(self.gain_e_per_dn, self.read_noise_e)
        if self.mask is not None and np.ndim(self.mask) != 2:
            invalid("mask", f"must be a 2-D image, got shape {np.shape(self.mask)}")

    @property
    def layout(self) -> mosaic.MosaicLayout:
        """The mosaic as the image shows it, after the readout's flips."""
        return mosaic.MosaicLayout(tuple(self.layout_deg), self.angle_direction,
                                   self.grid_angle_deg).flipped(self.reverse_x, self.reverse_y)


@dataclass(frozen=True)
class BlockGeometry:
    """What a camera's blocks look at, for one intrinsics and block size (all flat, row-major
    over the block grid): centres (n, 2) pixel (u, v), view rays (n, 3), rows a, b (n, 3), and
    the blocks the mask or the lens model leave out."""

    grid_shape: tuple[int, int]
    centres: np.ndarray
    rays: np.ndarray
    a: np.ndarray
    b: np.ndarray
    masked: np.ndarray
    off_lens: np.ndarray
    excluded_superpixels: np.ndarray | None
    """(H/2, W/2) True where the mask covers any pixel of a superpixel, for the noise fit."""


def block_centres(shape: tuple[int, int], block_size: int) -> np.ndarray:
    """Pixel (u, v) of every whole block's centre (rows, columns, 2): a block of B superpixels
    spans 2B pixels from 2B·index, so its centre is at 2B·index + B − ½."""
    rows, columns = mosaic.block_grid(shape, block_size)
    side = 2 * block_size
    u = side * np.arange(columns) + block_size - 0.5
    v = side * np.arange(rows) + block_size - 0.5
    return np.stack(np.meshgrid(u, v), axis=-1)


@dataclass(frozen=True)
class CameraMeasurement:
    """One frame's blocks (flat, row-major over ``grid_shape``) as the estimator takes them.

    ``a``, ``b``, ``view`` (n, 3): rows x_A, y_A and z_A = a × b in the camera's optical frame;
    ``phi``, ``phi_stddev``, ``degree``, ``degree_stddev``, ``intensity`` (S0 per superpixel
    above black, DN): NaN unless ``status`` is OK; ``centres`` (n, 2) pixel (u, v); ``noise``:
    the pixel noise used (None if it could not be measured); ``images``: per-superpixel AoLP and
    DoLP when asked for, ``images.valid`` also False where the mask covers a pixel.
    """

    grid_shape: tuple[int, int]
    a: np.ndarray
    b: np.ndarray
    view: np.ndarray
    phi: np.ndarray
    phi_stddev: np.ndarray
    degree: np.ndarray
    degree_stddev: np.ndarray
    intensity: np.ndarray
    status: np.ndarray
    centres: np.ndarray
    noise: mosaic.NoiseModel | None
    images: mosaic.PolarizationImages | None = None

    @property
    def ok(self) -> np.ndarray:
        """The blocks that are measurements."""
        return self.status == BlockStatus.OK

    def counts(self) -> dict[str, int]:
        """Blocks per status label."""
        return {s.label: int(np.count_nonzero(self.status == s)) for s in BlockStatus}


class CameraHead:
    """A camera's measurement model under one configuration: frames in, block measurements out."""

    def __init__(self, config: CameraConfig) -> None:
        self.config = config
        self.layout = config.layout
        self._sensor_noise = (None if config.gain_e_per_dn is None or config.read_noise_e is None
                              else mosaic.sensor_noise(config.gain_e_per_dn, config.read_noise_e))
        self._geometry: OrderedDict[Intrinsics, BlockGeometry] = OrderedDict()
        # the redundancies' dof (one per superpixel) and the four planes' (N − 3 each), each
        # test at half the significance; a one-superpixel block has no plane to test
        count = config.block_size * config.block_size
        p = 1.0 - 0.5 * config.inconsistency_significance
        self._chi2_limit = (chi2_quantile(p, count),
                            chi2_quantile(p, 4 * (count - 3)) if count > 3 else math.inf)

    def geometry(self, intrinsics: Intrinsics) -> BlockGeometry:
        """The blocks' rays, rows and exclusions for `intrinsics`, computed once for the last
        few intrinsics seen."""
        cached = self._geometry.get(intrinsics)
        if cached is not None:
            self._geometry.move_to_end(intrinsics)
            return cached
        shape = (intrinsics.height, intrinsics.width)
        if shape[0] % 2 or shape[1] % 2:
            invalid("image", f"a 2x2 polarizer mosaic needs an even width and height, got "
                             f"{shape[1]} x {shape[0]}")
        b = self.config.block_size
        centres = block_centres(shape, b).reshape(-1, 2)
        rays = intrinsics.rays(centres)
        row_a, row_b = meridional_rows(rays)
        grid = mosaic.block_grid(shape, b)
        excluded = None
        masked = np.zeros(grid[0] * grid[1], dtype=bool)
        if self.config.mask is not None:
            mask = np.asarray(self.config.mask) != 0
            if mask.shape != shape:
                invalid("mask", f"shape {mask.shape} does not match the camera's {shape}")
            excluded = mask.reshape(shape[0] // 2, 2, shape[1] // 2, 2).any(axis=(1, 3))
            masked = mosaic.block_range(mask.astype(np.uint8), b)[1].reshape(-1) > 0
        geometry = BlockGeometry(grid, centres, rays, row_a, row_b, masked,
                                 ~np.all(np.isfinite(rays), axis=-1), excluded)
        for value in (centres, rays, row_a, row_b, masked, geometry.off_lens):
            value.setflags(write=False)
        self._geometry[intrinsics] = geometry
        if len(self._geometry) > _GEOMETRY_CACHE:
            self._geometry.popitem(last=False)
        return geometry

    def measure(self, image: np.ndarray, encoding: str, intrinsics: Intrinsics, *,
                images: bool = False, noise: mosaic.NoiseModel | None = None) -> CameraMeasurement:
        """Blocks of one raw mosaic; `images` adds the per-superpixel AoLP/DoLP; `noise` replaces
        the configured or measured pixel noise (the simulator's truth, for a bound)."""
        raw = mosaic.raw_mosaic(image, encoding)
        if raw.shape != (intrinsics.height, intrinsics.width):
            invalid("image", f"{raw.shape[1]} x {raw.shape[0]} does not match the camera info's "
                             f"{intrinsics.width} x {intrinsics.height}")
        cfg, layout = self.config, self.layout
        geometry = self.geometry(intrinsics)
        saturation = float(mosaic.top_code(encoding) if cfg.saturation_dn is None else cfg.saturation_dn)
        b = cfg.block_size
        count = b * b
        bands = _Bands(raw.shape, b, layout, cfg.black_level_dn, saturation, images)
        for start in range(0, raw.shape[0] // 2, bands.rows):
            excluded = (None if geometry.excluded_superpixels is None
                        else geometry.excluded_superpixels[start:start + bands.rows])
            bands.add(raw[2 * start:2 * (start + bands.rows)], start, excluded)
        if noise is None:
            noise = self._sensor_noise or mosaic.fit_noise(*bands.noise_samples())
        low, high = bands.low.reshape(-1), bands.high.reshape(-1)
        plain, centre = bands.plain.reshape(4, -1), bands.centre.reshape(4, -1)
        saturated = high >= saturation
        # a pixel at 0 is clipped whatever the noise: dark before the noise is asked for
        status = np.select(
            [geometry.masked, geometry.off_lens, saturated, low <= 0,
             np.full(saturated.shape, noise is None)],
            [BlockStatus.MASKED, BlockStatus.OFF_LENS, BlockStatus.SATURATED, BlockStatus.DARK,
             BlockStatus.NO_NOISE], BlockStatus.OK).astype(np.int64)
        n = status.size
        phi = phi_stddev = degree = degree_stddev = intensity = np.full(n, np.nan)
        if noise is not None:
            pol = mosaic.block_polarization(centre, count, layout, noise, cfg.black_level_dn,
                                            mosaic.centre_variance_factor(b))
            signal = plain - count * cfg.black_level_dn
            # Σ r² over the block against its expectation: χ² with one dof per superpixel; and
            # each channel's residual from its plane against the channel's pixel variance
            redundancy_chi2 = (bands.redundancy_total.reshape(-1)
                               / noise.variance((layout.redundancy**2) @ signal, count))
            plane_chi2 = np.sum(bands.plane_residual.reshape(4, -1) / noise.variance(signal / count, 1.0),
                                axis=0)
            with np.errstate(invalid="ignore", divide="ignore"):
                dark = ~(pol.intensity > cfg.min_intensity_snr * np.sqrt(pol.intensity_variance))
            inconsistent = ~(redundancy_chi2 <= self._chi2_limit[0]) | ~(plane_chi2 <= self._chi2_limit[1])
            status = np.select([status != BlockStatus.OK, dark, inconsistent],
                               [status, BlockStatus.DARK, BlockStatus.INCONSISTENT], BlockStatus.OK)
            ok = status == BlockStatus.OK
            phi = np.where(ok, wrap_half_turn(-pol.aolp - 0.5 * math.pi), np.nan)
            phi_stddev = np.where(ok, np.sqrt(pol.aolp_variance), np.nan)
            degree = np.where(ok, pol.dolp, np.nan)
            degree_stddev = np.where(ok, np.sqrt(pol.dolp_variance), np.nan)
            intensity = np.where(ok, pol.intensity, np.nan)
        return CameraMeasurement(
            grid_shape=geometry.grid_shape, a=geometry.a, b=geometry.b, view=geometry.rays,
            phi=phi, phi_stddev=phi_stddev, degree=degree, degree_stddev=degree_stddev,
            intensity=intensity, status=status, centres=geometry.centres, noise=noise,
            images=bands.images)


class _Bands:
    """A frame taken in bands of whole block rows, so that each band's float32 planes and their
    temporaries stay in the processor's cache: the blocks' sums, ranges and χ² terms, the noise
    samples on the frame's sampling grid, and the per-superpixel images when asked for."""

    def __init__(self, shape: tuple[int, int], block_size: int, layout: mosaic.MosaicLayout,
                 black_level: float, saturation: float, images: bool) -> None:
        superpixel_rows, superpixel_columns = shape[0] // 2, shape[1] // 2
        self.rows = block_size * max(1, BAND_SUPERPIXELS // (superpixel_columns * block_size))
        self.block_size, self.layout = block_size, layout
        self.black_level, self.saturation = black_level, saturation
        self.stride = mosaic.noise_stride(superpixel_rows * superpixel_columns)
        self._samples: list[tuple[np.ndarray, np.ndarray]] = []
        grid = mosaic.block_grid(shape, block_size)
        self.low = np.empty(grid, dtype=np.int64)
        self.high = np.empty(grid, dtype=np.int64)
        self.plain, self.centre, self.plane_residual = (np.empty((4, *grid)) for _ in range(3))
        self.redundancy_total = np.empty(grid)
        """Per block: the raw range, each channel's plain and centre sums and plane residual
        (4, rows, columns), Σ r² of its superpixels."""
        shape = (superpixel_rows, superpixel_columns)
        self.images = (mosaic.PolarizationImages(
            np.empty(shape, dtype=np.float32), np.empty(shape, dtype=np.float32),
            np.empty(shape, dtype=np.float32), np.empty(shape, dtype=bool)) if images else None)

    def add(self, raw: np.ndarray, start: int, excluded: np.ndarray | None) -> None:
        """The band of pixel rows `raw` that starts at superpixel row `start`."""
        b = self.block_size
        planes = mosaic.superpixel_planes(raw)
        residual = mosaic.redundancy(planes, self.layout)
        self._samples.append(mosaic.noise_samples(planes, residual, self.layout, self.black_level,
                                                  self.saturation, self.stride, -start % self.stride,
                                                  excluded))
        sums = mosaic.block_sums(planes, b)
        blocks = slice(start // b, start // b + sums.plain.shape[1])
        self.low[blocks], self.high[blocks] = mosaic.block_range(raw, b)
        self.plain[:, blocks], self.centre[:, blocks] = sums.plain, sums.centre
        self.plane_residual[:, blocks] = sums.plane_residual
        residual *= residual
        self.redundancy_total[blocks] = mosaic.block_total(residual, b)
        if self.images is not None:
            band = mosaic.polarization_images(planes, self.layout, self.black_level, self.saturation)
            rows = slice(start, start + planes.shape[1])
            self.images.aolp[rows], self.images.dolp[rows] = band.aolp, band.dolp
            self.images.intensity[rows] = band.intensity
            # masked superpixels are not valid either
            self.images.valid[rows] = band.valid if excluded is None else band.valid & ~excluded

    def noise_samples(self) -> tuple[np.ndarray, np.ndarray]:
        """The frame's noise samples, x and r²."""
        return (np.concatenate([x for x, _ in self._samples]),
                np.concatenate([r2 for _, r2 in self._samples]))
