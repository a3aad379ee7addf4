"""Simulated polarization camera: a site, a time and an attitude → the sky through a lens onto a
polarizer mosaic, as a raw image with noise, and the truth.

Each pixel sees along its own ray (polsun_core.lens, so the four polarizers of a superpixel look
half a pixel apart, as on the sensor). Its view in ENU (attitude: camera optical frame → ENU;
the default looks at the zenith with image +x east and image down north) gets the sky model's
degree and E-vector (polsun_core.sky), the E-vector reaches the sensor through the ideal lens
(polsun_core.lens.meridional_rows) and the pixel's polarizer passes
I = L (1 + d cos 2(ψ − β)) of the sky radiance L. The radiance is the CIE standard clear sky
(CIE S 011/E:2003, type 12: gradation a = −1, b = −0.32, indicatrix c = 10, d = −3, e = 0.45),
brighter near the sun and the horizon, relative to the zenith; the sun's disc is far brighter
(it saturates), the ground below the horizon is unpolarized at GROUND_RADIANCE, and nothing
reaches the sensor from beyond the lens's field of view. Clouds, as in polsun_core.head_sim,
are patches of low degree and random E-vector (each cloud its own), brighter than the sky.
Counts: electrons with Poisson shot noise and Gaussian read noise, a conversion gain, the black
level and rounding, clipped at the bit depth's top code. Deterministic per seed.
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
from polsun_core.validation import invalid

CIE_CLEAR_SKY = (-1.0, -0.32, 10.0, -3.0, 0.45)
"""CIE standard sky type 12 (clear, low turbidity): a, b of the gradation, c, d, e of the
scattering indicatrix."""

SUN_RADIUS = math.radians(0.2666)
SUN_RADIANCE = 1.0e5
"""The sun's disc relative to the zenith sky: it saturates any exposure of the sky."""
GROUND_RADIANCE = 0.3
_ROWS_PER_CHUNK = 128
"""Image rows rendered at a time, which bounds the temporaries of a large frame."""


@dataclass(frozen=True)
class CameraSimConfig:
    """Simulated camera settings (degrees where suffixed ``_deg``); validated on construction.

    ``zenith_level``: the exposure, the zenith's mean pixel as a fraction of the range above
    the black level; ``field_of_view_deg``: the lens's field stop; ``attitude_xyzw``: camera
    optical frame → ENU quaternion; ``sim_start_time``: ISO-8601 UTC of the first frame (empty:
    the wall clock at the first frame).
    """

    latitude_deg: float = HeadSimConfig.latitude_deg
    longitude_deg: float = HeadSimConfig.longitude_deg
    altitude_m: float = HeadSimConfig.altitude_m
    sim_start_time: str = "2018-06-21T02:00:00"
    attitude_xyzw: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    sky_model: str = "rayleigh"
    max_degree_of_polarization: float = 0.7
    neutral_point_distance_deg: float = 20.0
    field_of_view_deg: float = 180.0
    bit_depth: int = 12
    black_level_dn: float = 0.0
    gain_e_per_dn: float = 2.5
    read_noise_e: float = 2.5
    zenith_level: float = 0.25
    cloud_count: int = 0
    cloud_radius_deg: float = 10.0
    cloud_degree_range: tuple[float, float] = (0.02, 0.05)
    cloud_brightness: float = 1.5
    seed: int = 0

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


def clear_sky_radiance(sun: np.ndarray, views: np.ndarray, zenith: np.ndarray) -> np.ndarray:
    """CIE clear-sky radiance (...,) of unit views relative to the zenith's; the ground below
    the horizon at GROUND_RADIANCE, the sun's disc at SUN_RADIANCE."""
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
    return np.where(scatter < SUN_RADIUS, SUN_RADIANCE, radiance)


class CameraSimulator:
    """A simulated camera of given intrinsics and mosaic (as its image shows it)."""

    def __init__(self, config: CameraSimConfig, intrinsics: Intrinsics,
                 layout: MosaicLayout | None = None) -> None:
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
        width, height = intrinsics.width, intrinsics.height
        pixels = np.stack(np.meshgrid(np.arange(width, dtype=float), np.arange(height, dtype=float)), -1)
        self._rays = intrinsics.rays(pixels)
        stop = math.cos(math.radians(min(0.5 * config.field_of_view_deg, 180.0)))
        self._lit = np.all(np.isfinite(self._rays), axis=-1) & (self._rays[..., 2] >= stop)
        self._rays = np.where(self._lit[..., None], self._rays, np.array([0.0, 0.0, 1.0]))
        axes = self.layout.axes.reshape(2, 2)
        self._axes = np.tile(axes, (height // 2 + 1, width // 2 + 1))[:height, :width]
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
        expected = np.empty((self.intrinsics.height, self.intrinsics.width))
        for start in range(0, expected.shape[0], _ROWS_PER_CHUNK):
            rows = slice(start, start + _ROWS_PER_CHUNK)
            expected[rows] = self._expected(sun_enu, self._rays[rows], self._lit[rows], self._axes[rows])
        electrons = np.minimum(expected - cfg.black_level_dn, 2.0 * cfg.top_code) * cfg.gain_e_per_dn
        electrons = self._noise_rng.poisson(np.maximum(electrons, 0.0)) + self._noise_rng.normal(
            0.0, cfg.read_noise_e, expected.shape)
        dtype = np.uint8 if cfg.encoding == "mono8" else np.uint16
        image = np.clip(np.rint(electrons / cfg.gain_e_per_dn + cfg.black_level_dn), 0, cfg.top_code)
        noiseless = np.clip(np.rint(expected), 0, cfg.top_code)
        zenith = self.rotation.T @ np.array([0.0, 0.0, 1.0])
        return CameraFrame(image.astype(dtype), noiseless.astype(dtype), cfg.encoding, self.intrinsics,
                           t, sun_enu, self.rotation.T @ sun_enu, zenith, self.rotation, self.noise)

    def _expected(self, sun_enu: np.ndarray, rays: np.ndarray, lit: np.ndarray,
                  axes: np.ndarray) -> np.ndarray:
        """Noise-free counts of a band of pixels."""
        cfg = self.config
        up = np.array([0.0, 0.0, 1.0])
        views = rays @ self.rotation.T
        degree, e_enu = self.sky.polarization(sun_enu, views)
        radiance = clear_sky_radiance(sun_enu, views, up)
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
        e_camera = e_enu @ self.rotation
        row_a, row_b = meridional_rows(rays)
        # the sensor-plane E-vector (a·e, b·e) ∝ (cos ψ, −sin ψ): ψ counter-clockwise on screen
        psi = np.arctan2(-np.sum(row_b * e_camera, axis=-1), np.sum(row_a * e_camera, axis=-1))
        level = cfg.zenith_level * (cfg.top_code - cfg.black_level_dn)
        signal = level * radiance * (1.0 + degree * np.cos(2.0 * (psi - axes)))
        return cfg.black_level_dn + np.where(lit, signal, 0.0)


def sun_crlb(frame: CameraFrame, head: CameraHead, model: SkyModel) -> float:
    """Cramér–Rao bound (rad², trace of F⁻¹) of the sun direction from the blocks `head` uses,
    at the truth: the noiseless frame measured with the true noise gives each block's σ_φ, and
    polsun_core.information.crlb_model the Fisher information of the model's φ(sun)."""
    truth = head.measure(frame.noiseless, frame.encoding, frame.intrinsics, noise=frame.noise)
    ok = truth.ok
    return float(crlb_model(model, frame.sun_camera, truth.a[ok], truth.b[ok], truth.phi_stddev[ok],
                            frame.zenith_camera))
