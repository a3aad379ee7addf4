"""Simulated polarization camera: a site, a time and an attitude → the sky through a lens onto a
polarizer mosaic, as a raw image with noise, and the truth.

Each pixel sees along its own ray (polsun_core.lens, so the four polarizers of a superpixel look
half a pixel apart, as on the sensor). The view in ENU (attitude: camera optical frame → ENU;
the default looks at the zenith with image +x east and image down north) gets the sky model's
degree and E-vector (polsun_core.sky), the E-vector reaches the sensor through the ideal lens
(polsun_core.lens.meridional_rows) and the pixel's polarizer passes
I = L (1 + d cos 2(ψ − β)) of the sky radiance L, i.e. S0 + S1 cos 2β + S2 sin 2β of the
sky's Stokes vector in the sensor frame. That Stokes vector is worked out on a grid of pixels
at most SKY_GRID_DEG apart on the sky (every pixel of a coarse camera) and interpolated
linearly to the pixels between, so a 5-megapixel frame costs a fraction of a second: the
horizon and the clouds' edges are ramps a grid step wide; the field stop is per pixel, and so
is the sun's disc, which no grid resolves. The radiance is the CIE standard clear sky
(CIE S 011/E:2003, type 12: gradation a = −1, b = −0.32, indicatrix c = 10, d = −3, e = 0.45),
brighter near the sun and the horizon, relative to the zenith; the sun's disc is far brighter
(it saturates), the ground below the horizon is unpolarized at GROUND_RADIANCE, and nothing
reaches the sensor from beyond the lens's field of view. Clouds, as in polsun_core.head_sim,
are patches of low degree and random E-vector (each cloud its own), brighter than the sky.
Counts: electrons with shot noise (Poisson, its Gaussian above GAUSSIAN_SHOT_NOISE_E electrons)
and Gaussian read noise, a conversion gain, the black level and rounding, clipped at the bit
depth's top code. Deterministic per seed.
"""
from __future__ import annotations

import math
import time as _time
from dataclasses import dataclass

import numpy as np

from polsun_core.camera import CameraHead
from polsun_core.ephemeris import sun_direction_enu
from polsun_core.geometry import matrix_from_quaternion
from polsun_core.head_sim import HeadSimConfig, parse_utc_iso8601
from polsun_core.information import crlb_model
from polsun_core.lens import Intrinsics, meridional_rows
from polsun_core.mosaic import MosaicLayout, NoiseModel, sensor_noise
from polsun_core.sky import SKY_MODELS, SkyModel, make_sky_model
from polsun_core.validation import invalid, setting

CIE_CLEAR_SKY = (-1.0, -0.32, 10.0, -3.0, 0.45)
"""CIE standard sky type 12 (clear, low turbidity): a, b of the gradation, c, d, e of the
scattering indicatrix."""

SUN_RADIUS = math.radians(0.2666)
SUN_RADIANCE = 1.0e5
"""The sun's disc relative to the zenith sky: it saturates any exposure of the sky."""
GROUND_RADIANCE = 0.3
SKY_GRID_DEG = 0.5
"""The sky is evaluated on a grid of pixels at most about this far apart on the sky and
interpolated between (CameraSimulator): the sky's Stokes vector varies over tens of degrees, so
linear interpolation over half a degree is exact to about 10⁻⁴ of it (tested)."""
GAUSSIAN_SHOT_NOISE_E = 100.0
"""Electrons from which shot noise is drawn as the Gaussian of the Poisson's mean and variance."""
_ROWS_PER_CHUNK = 128
"""Grid and image rows worked on at a time, which bounds the temporaries of a large frame."""
_SUN_WINDOW = 512
"""Largest half-width (pixels) of the window searched for the sun's disc."""
_STEP_SAMPLES = 17
"""Points per side of the lattice on which the widest pixel is looked for."""


@dataclass(frozen=True)
class CameraSimConfig:
    """Simulated camera settings (degrees where suffixed ``_deg``); validated on construction.

    ``zenith_level``: the exposure, the zenith's mean pixel as a fraction of the range above
    the black level; ``field_of_view_deg``: the lens's field stop; ``attitude_xyzw``: camera
    optical frame → ENU quaternion; ``sim_start_time``: ISO-8601 UTC of the first frame (empty:
    the wall clock at the first frame). The fields made with `setting` are the camera
    simulator node's parameters (polsun_camera.camera_sim_node).
    """

    latitude_deg: float = HeadSimConfig.latitude_deg
    longitude_deg: float = HeadSimConfig.longitude_deg
    altitude_m: float = HeadSimConfig.altitude_m
    sim_start_time: str = setting(
        "2018-06-21T02:00:00", "ISO-8601 UTC time of the first simulated frame; empty = now (the "
        "wall clock at the first frame, and the frames go out at their stamps).")
    attitude_xyzw: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    sky_model: str = setting("rayleigh", "rayleigh or berry.")
    max_degree_of_polarization: float = setting(0.7, "The sky's largest degree of polarization.",
                                                (0.01, 1.0))
    neutral_point_distance_deg: float = setting(
        20.0, "deg, berry: the neutral points' distance from the sun and the antisun.", (0.0, 45.0))
    field_of_view_deg: float = setting(
        180.0, "deg, the lens's field stop: no light reaches the sensor from beyond half of it "
        "off the axis.", (1.0, 360.0))
    bit_depth: int = setting(12, "Bits of the converter: 8 or fewer publish mono8, more mono16 "
                                 "(right-aligned).", (1, 16))
    black_level_dn: float = setting(0.0, "DN, the offset the simulated camera adds.", (0.0, 65534.0))
    gain_e_per_dn: float = setting(2.5, "e-/DN, the simulated camera's conversion gain.", (1e-3, 1e4))
    read_noise_e: float = setting(2.5, "e- rms, the simulated camera's read noise.", (0.0, 1e4))
    zenith_level: float = setting(
        0.25, "The exposure: the zenith's mean pixel as a fraction of the range above black.",
        (1e-6, 100.0))
    cloud_count: int = setting(0, "Clouds in the sky (random places; each its own E-vector).",
                               (0, 1000))
    cloud_radius_deg: float = setting(10.0, "deg, each cloud's radius.", (0.1, 90.0))
    cloud_degree_range: tuple[float, float] = setting(
        (0.02, 0.05), "Degree of polarization under a cloud: low, high.")
    cloud_brightness: float = setting(1.5, "A cloud's radiance relative to the clear sky it covers.",
                                      (0.01, 100.0))
    seed: int = setting(0, "Seed of the simulator's random numbers (noise and clouds).", (0, 2**31 - 1))

    def __post_init__(self) -> None:
        if self.sim_start_time:
            parse_utc_iso8601(self.sim_start_time)
        if self.sky_model not in SKY_MODELS:
            invalid("sky_model", f"must be one of {sorted(SKY_MODELS)}, got {self.sky_model!r}")
        attitude = np.asarray(self.attitude_xyzw, dtype=float)
        if attitude.shape != (4,) or not np.all(np.isfinite(attitude)) or not np.any(attitude):
            invalid("attitude_xyzw", f"must be a finite, non-zero quaternion (x, y, z, w), got "
                                     f"{self.attitude_xyzw}")
        if not 0.0 < self.field_of_view_deg <= 360.0:
            invalid("field_of_view_deg", f"must be in (0, 360], got {self.field_of_view_deg}")
        if self.bit_depth not in range(1, 17):
            invalid("bit_depth", f"must be an integer in [1, 16], got {self.bit_depth}")
        if not 0.0 <= self.black_level_dn < 2**self.bit_depth - 1:
            invalid("black_level_dn", f"must be in [0, top code), got {self.black_level_dn}")
        sensor_noise(self.gain_e_per_dn, self.read_noise_e)
        if not self.zenith_level > 0.0:
            invalid("zenith_level", f"must be positive, got {self.zenith_level}")
        if self.cloud_count < 0:
            invalid("cloud_count", f"must be >= 0, got {self.cloud_count}")
        low, high = self.cloud_degree_range
        if not 0.0 <= low <= high < 1.0:
            invalid("cloud_degree_range", f"need 0 <= low <= high < 1, got {self.cloud_degree_range}")
        if not (self.cloud_radius_deg > 0.0 and self.cloud_brightness > 0.0):
            invalid("cloud_radius_deg", "cloud radius and brightness must be positive")

    @property
    def encoding(self) -> str:
        return "mono8" if self.bit_depth <= 8 else "mono16"

    @property
    def top_code(self) -> int:
        return 2**self.bit_depth - 1


@dataclass(frozen=True)
class CameraFrame:
    """One simulated frame: what the camera sends and the truth.

    ``image`` and ``noiseless`` (the same exposure without noise, rounded) are raw mosaics in
    ``encoding``; ``rotation`` is camera optical frame → ENU; ``noise`` the pixels' true noise.
    """

    image: np.ndarray
    noiseless: np.ndarray
    encoding: str
    intrinsics: Intrinsics
    time: float
    sun_enu: np.ndarray
    sun_camera: np.ndarray
    zenith_camera: np.ndarray
    rotation: np.ndarray
    noise: NoiseModel


def clear_sky_radiance(sun: np.ndarray, views: np.ndarray, zenith: np.ndarray,
                       sun_disc: bool = True) -> np.ndarray:
    """CIE clear-sky radiance (...,) of unit views relative to the zenith's; the ground below
    the horizon at GROUND_RADIANCE, the sun's disc at SUN_RADIANCE (unless `sun_disc` is
    False: the sky around it only)."""
    a, b, c, d, e = CIE_CLEAR_SKY
    cos_z = views @ zenith
    cos_sun_zenith = float(sun @ zenith)
    scatter = np.arccos(np.clip(views @ sun, -1.0, 1.0))

    def indicatrix(angle: np.ndarray | float) -> np.ndarray:
        angle = np.asarray(angle)
        return 1.0 + c * (np.exp(d * angle) - math.exp(0.5 * d * math.pi)) + e * np.cos(angle) ** 2

    with np.errstate(divide="ignore", over="ignore"):
        gradation = 1.0 + a * np.exp(b / np.maximum(cos_z, 1e-9))
    radiance = (indicatrix(scatter) * gradation
                / (indicatrix(math.acos(np.clip(cos_sun_zenith, -1.0, 1.0))) * (1.0 + a * math.exp(b))))
    radiance = np.where(cos_z > 0.0, radiance, GROUND_RADIANCE)
    return np.where(scatter < SUN_RADIUS, SUN_RADIANCE, radiance) if sun_disc else radiance


class CameraSimulator:
    """A simulated camera of given intrinsics and mosaic (as its image shows it).

    Everything that does not change from frame to frame is worked out once: the rays of the
    sky grid (every `sky_step` pixels; None: the largest step whose neighbours are at most
    SKY_GRID_DEG apart on the sky, 1 for a coarse camera), their sensor rows and ENU views, and
    which pixels the field stop lets light onto.
    """

    def __init__(self, config: CameraSimConfig, intrinsics: Intrinsics,
                 layout: MosaicLayout | None = None, sky_step: int | None = None) -> None:
        self.config = config
        self.intrinsics = intrinsics
        self.layout = MosaicLayout() if layout is None else layout
        self.noise = sensor_noise(config.gain_e_per_dn, config.read_noise_e)
        """The pixels' true noise (what a camera head should measure from the frames)."""
        params = {"max_degree_of_polarization": config.max_degree_of_polarization}
        if config.sky_model == "berry":
            params["neutral_point_distance_deg"] = config.neutral_point_distance_deg
        self.sky: SkyModel = make_sky_model(config.sky_model, **params)
        self.start_time: float | None = (parse_utc_iso8601(config.sim_start_time)
                                         if config.sim_start_time else None)
        self.rotation = matrix_from_quaternion(config.attitude_xyzw)
        if sky_step is not None and not (int(sky_step) == sky_step and sky_step >= 1):
            invalid("sky_step", f"must be a positive integer, got {sky_step}")
        self.sky_step = sky_step_for(intrinsics) if sky_step is None else int(sky_step)
        """Pixels between the points of the sky grid."""
        step, width, height = self.sky_step, intrinsics.width, intrinsics.height
        # grid points at 0, step, ..., up to the last pixel or beyond it, so that every pixel
        # lies between two of them in each direction
        columns, rows = -(-(width - 1) // step) + 1, -(-(height - 1) // step) + 1
        grid = np.stack(np.meshgrid(step * np.arange(columns, dtype=float),
                                    step * np.arange(rows, dtype=float)), axis=-1)
        rays = intrinsics.rays(grid)
        found = np.all(np.isfinite(rays), axis=-1)
        rays = np.where(found[..., None], rays, np.array([0.0, 0.0, 1.0]))
        row_a, row_b = meridional_rows(rays)
        # in ENU, where the sky is: views, and the rows that take an ENU E-vector to the sensor
        self._views, self._a, self._b = (v @ self.rotation.T for v in (rays, row_a, row_b))
        stop = math.cos(math.radians(min(0.5 * config.field_of_view_deg, 180.0)))
        # the cosine of each pixel's angle from the axis, interpolated like the sky: NaN near
        # the grid points the lens has no ray for, which get no light either
        axis_cosine = _upsample(np.where(found, rays[..., 2], np.nan)[None], step, height, width)[0]
        self._lit = axis_cosine >= stop
        axes = self.layout.axes.reshape(2, 2)
        self._polarizer = np.stack([np.tile(np.cos(2.0 * axes), (1, width // 2 + 1))[:, :width],
                                    np.tile(np.sin(2.0 * axes), (1, width // 2 + 1))[:, :width]]
                                   ).astype(np.float32)
        """cos 2β and sin 2β of each pixel's polarizer (2, row parity, width)."""
        seeds = np.random.SeedSequence(config.seed).spawn(2)
        self._noise_rng = np.random.default_rng(seeds[0])
        clouds = np.random.default_rng(seeds[1])
        n = config.cloud_count
        height_z = clouds.uniform(math.sin(math.radians(10.0)), 1.0, n)
        azimuth = clouds.uniform(0.0, 2.0 * math.pi, n)
        ring = np.sqrt(1.0 - height_z**2)
        self.cloud_centres = np.stack([ring * np.cos(azimuth), ring * np.sin(azimuth), height_z], -1)
        """Unit ENU directions of the clouds' centres."""
        reference = clouds.normal(size=(n, 3))
        self._cloud_reference = reference / np.linalg.norm(reference, axis=-1, keepdims=True)
        low, high = config.cloud_degree_range
        self._cloud_degree = clouds.uniform(low, high, n)

    def render(self, elapsed_s: float = 0.0) -> CameraFrame:
        """The frame `elapsed_s` seconds after the start (each call draws new noise)."""
        cfg = self.config
        if self.start_time is None:
            self.start_time = _time.time()
        t = self.start_time + elapsed_s
        sun_enu = np.asarray(sun_direction_enu(t, cfg.latitude_deg, cfg.longitude_deg, cfg.altitude_m))
        sun_camera = self.rotation.T @ sun_enu
        expected = self._expected(sun_enu, sun_camera)
        gain, top = cfg.gain_e_per_dn, np.float32(cfg.top_code)
        electrons = np.minimum(expected - np.float32(cfg.black_level_dn), 2.0 * top)
        np.maximum(electrons, 0.0, out=electrons)
        electrons *= np.float32(gain)
        # Shot noise is Poisson; above GAUSSIAN_SHOT_NOISE_E electrons its Gaussian of equal mean
        # and variance (skewness below 0.1), drawn with the read noise as one, since numpy's
        # Poisson draws cost several times its normal ones
        few = electrons < GAUSSIAN_SHOT_NOISE_E
        shot = self._noise_rng.poisson(electrons[few])
        spread = electrons + np.float32(cfg.read_noise_e**2)
        np.sqrt(spread, out=spread)
        spread[few] = cfg.read_noise_e
        counts = self._noise_rng.standard_normal(expected.shape, dtype=np.float32)
        counts *= spread
        counts += electrons
        counts[few] += shot - electrons[few]
        counts /= np.float32(gain)
        counts += np.float32(cfg.black_level_dn)
        dtype = np.uint8 if cfg.encoding == "mono8" else np.uint16
        zenith = self.rotation.T @ np.array([0.0, 0.0, 1.0])
        return CameraFrame(_counts(counts, top, dtype), _counts(expected, top, dtype), cfg.encoding,
                           self.intrinsics, t, sun_enu, sun_camera, zenith, self.rotation, self.noise)

    def _expected(self, sun_enu: np.ndarray, sun_camera: np.ndarray) -> np.ndarray:
        """Noise-free counts (H, W) float32: the sky's Stokes vector in each grid point's sensor
        frame, interpolated to the pixels and seen through their polarizers; the sun's disc,
        which no grid resolves, added pixel by pixel."""
        cfg = self.config
        stokes = np.empty((3, *self._views.shape[:2]), dtype=np.float32)
        for start in range(0, stokes.shape[1], _ROWS_PER_CHUNK):
            rows = slice(start, start + _ROWS_PER_CHUNK)
            stokes[:, rows] = self._stokes(sun_enu, self._views[rows], self._a[rows], self._b[rows])
        height, width = self.intrinsics.height, self.intrinsics.width
        expected = _upsample(stokes, self.sky_step, height, width, self._polarizer)
        self._add_sun_disc(expected, sun_camera)
        expected *= self._lit
        expected += np.float32(cfg.black_level_dn)
        return expected

    def _stokes(self, sun_enu: np.ndarray, views: np.ndarray, row_a: np.ndarray,
                row_b: np.ndarray) -> np.ndarray:
        """S0, S1, S2 (3, ...) in counts above black, in the sensor frame of each view: the
        pixel behind a polarizer at β sees S0 + S1 cos 2β + S2 sin 2β."""
        cfg = self.config
        up = np.array([0.0, 0.0, 1.0])
        degree, e_enu = self.sky.polarization(sun_enu, views)
        radiance = clear_sky_radiance(sun_enu, views, up, sun_disc=False)
        below = views @ up <= 0.0
        degree = np.where(below, 0.0, degree)
        cos_radius = math.cos(math.radians(cfg.cloud_radius_deg))
        for centre, reference, cloud_degree in zip(self.cloud_centres, self._cloud_reference,
                                                   self._cloud_degree):
            inside = (views @ centre > cos_radius) & ~below
            across = reference - (views @ reference)[..., None] * views
            across /= np.linalg.norm(across, axis=-1, keepdims=True)
            e_enu = np.where(inside[..., None], across, e_enu)
            degree = np.where(inside, cloud_degree, degree)
            radiance = np.where(inside, cfg.cloud_brightness * radiance, radiance)
        # the sensor-plane E-vector (a·e, b·e) ∝ (cos ψ, −sin ψ): ψ counter-clockwise on screen
        along_a, along_b = np.sum(row_a * e_enu, axis=-1), np.sum(row_b * e_enu, axis=-1)
        norm = along_a * along_a + along_b * along_b
        s0 = cfg.zenith_level * (cfg.top_code - cfg.black_level_dn) * radiance
        s0_d = s0 * degree / np.where(norm > 0.0, norm, 1.0)
        return np.stack([s0, s0_d * (along_a * along_a - along_b * along_b),
                         -2.0 * s0_d * along_a * along_b])

    def _add_sun_disc(self, expected: np.ndarray, sun_camera: np.ndarray) -> None:
        """The pixels whose rays fall inside the sun's disc (unpolarized, SUN_RADIANCE)."""
        centre = self.intrinsics.project(sun_camera)
        if not np.all(np.isfinite(centre)):
            return
        height, width = expected.shape
        u, v = (round(float(c)) for c in centre)
        near = self.intrinsics.rays(np.array([[u - 1.0, v], [u + 1.0, v], [u, v - 1.0], [u, v + 1.0]]))
        with np.errstate(invalid="ignore"):
            apart = np.arccos(np.clip(np.sum(near[::2] * near[1::2], axis=-1), -1.0, 1.0))
        apart = apart[np.isfinite(apart) & (apart > 0.0)]
        half = (min(_SUN_WINDOW, math.ceil(2.0 * SUN_RADIUS / float(apart.min())) + 2) if apart.size
                else _SUN_WINDOW)
        columns = np.arange(max(0, u - half), min(width, u + half + 1))
        rows = np.arange(max(0, v - half), min(height, v + half + 1))
        if not (columns.size and rows.size):
            return
        window = np.stack(np.meshgrid(columns.astype(float), rows.astype(float)), axis=-1)
        with np.errstate(invalid="ignore"):
            inside = self.intrinsics.rays(window) @ sun_camera > math.cos(SUN_RADIUS)
        level = self.config.zenith_level * (self.config.top_code - self.config.black_level_dn)
        block = expected[rows[0]:rows[-1] + 1, columns[0]:columns[-1] + 1]
        block[inside] = np.float32(level * SUN_RADIANCE)


def sky_step_for(intrinsics: Intrinsics) -> int:
    """The largest sky-grid step (pixels) whose neighbouring grid points are at most
    SKY_GRID_DEG apart on the sky, from the widest pixel on a lattice across the image."""
    u = np.linspace(0.0, intrinsics.width - 2.0, _STEP_SAMPLES)
    v = np.linspace(0.0, intrinsics.height - 2.0, _STEP_SAMPLES)
    points = np.stack(np.meshgrid(u, v), axis=-1).reshape(-1, 2)
    rays = intrinsics.rays(np.concatenate([points, points + np.array([1.0, 0.0]),
                                           points + np.array([0.0, 1.0])]))
    centre, across, down = rays.reshape(3, -1, 3)
    with np.errstate(invalid="ignore"):
        pixel = np.arccos(np.clip(np.concatenate([np.sum(centre * across, axis=-1),
                                                  np.sum(centre * down, axis=-1)]), -1.0, 1.0))
    widest = float(np.nanmax(pixel)) if np.any(np.isfinite(pixel)) else 0.0
    return max(1, math.floor(math.radians(SKY_GRID_DEG) / widest)) if widest > 0.0 else 1


def _upsample(grid: np.ndarray, step: int, height: int, width: int,
              polarizer: np.ndarray | None = None) -> np.ndarray:
    """Fields on the grid of every `step` pixels (k, rows, columns) linearly interpolated to
    every pixel (k, height, width) float32; with `polarizer` (cos 2β, sin 2β per row parity
    and column, as CameraSimulator keeps them) the Stokes fields S0, S1, S2 are combined as
    each pixel's polarizer sees them, into one image (height, width)."""
    grid = grid.astype(np.float32, copy=False)
    if step == 1:
        across = grid[:, :, :width]
    else:
        across = np.empty((grid.shape[0], grid.shape[1], width), dtype=np.float32)
        across[:, :, 0::step] = grid[:, :, :len(range(0, width, step))]
        for phase in range(1, step):
            count = len(range(phase, width, step))
            left = grid[:, :, :count]
            across[:, :, phase::step] = left + np.float32(phase / step) * (grid[:, :, 1:count + 1] - left)
    rows = np.arange(height)
    index = rows // step
    below = np.minimum(index + 1, across.shape[1] - 1)
    weight = ((rows % step) / step).astype(np.float32)[:, None]
    on_grid = rows % step == 0  # exactly: a NaN next to a grid point must not reach it

    def between(band: slice) -> np.ndarray:
        upper = across[:, index[band]]
        fields = upper + weight[band] * (across[:, below[band]] - upper)
        fields[:, on_grid[band]] = upper[:, on_grid[band]]
        return fields

    if polarizer is None:
        return between(slice(None))
    out = np.empty((height, width), dtype=np.float32)
    for start in range(0, height, _ROWS_PER_CHUNK):
        band = slice(start, start + _ROWS_PER_CHUNK)
        fields = between(band)
        parity = rows[band] % 2
        out[band] = fields[0] + polarizer[0][parity] * fields[1] + polarizer[1][parity] * fields[2]
    return out


def _counts(values: np.ndarray, top: np.float32, dtype: type[np.unsignedinteger]) -> np.ndarray:
    """Float counts rounded and clipped into the converter's range, as integers."""
    rounded = np.rint(values)
    np.clip(rounded, 0.0, top, out=rounded)
    return rounded.astype(dtype)


def sun_crlb(frame: CameraFrame, head: CameraHead, model: SkyModel) -> float:
    """Cramér–Rao bound (rad², trace of F⁻¹) of the sun direction from the blocks `head` uses,
    at the truth: the noiseless frame measured with the true noise gives each block's σ_φ, and
    polsun_core.information.crlb_model the Fisher information of the model's φ(sun)."""
    truth = head.measure(frame.noiseless, frame.encoding, frame.intrinsics, noise=frame.noise)
    ok = truth.ok
    return float(crlb_model(model, frame.sun_camera, truth.a[ok], truth.b[ok], truth.phi_stddev[ok],
                            frame.zenith_camera))
