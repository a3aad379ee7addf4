"""Simulated sensor head: attitude and turntable, sky → per-sensor (φ, d) → voltages.

Pure numpy and deterministic for a given seed. Per cycle k at t = start + k / rate:
sun ENU from the ephemeris (evaluated once a second and interpolated: ephemeris.SunTrack);
head attitude R (head → ENU: the configured one, the turntable decreasing yaw; or an attitude
function of the elapsed seconds, e.g. a `vehicle_sim.Drive`, evaluated at each cycle's time);
each sensor's view R z_A in ENU; the sky model's d and E-vector there (ENU, zenith +z);
the E-vector in the sensor frame A_i as built gives φ; then the calibrated sensor model
(polsun_core.calibration: mount, roll and polarizer errors, seed eq. 2, gains and offsets),
Gaussian noise and the log-amplifier rails.

Random numbers come from independent streams (calibration, noise, cloud) with a fixed
number of draws per cycle, so `simulate_batch(n)` gives the same numbers as n `step()`s.
"""
from __future__ import annotations

import time as _time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime

import numpy as np
from numpy.typing import ArrayLike

from polsun_core import calibration as cal
from polsun_core import sensor_model as sm
from polsun_core.ephemeris import SunTrack
from polsun_core.geometry import (
    matrix_from_quaternion,
    quaternion_from_matrix,
    rotation_from_ypr,
    wrap_half_turn,
)
from polsun_core.head import ChannelStatus, HeadGeometry
from polsun_core.sky import SKY_MODELS, make_sky_model
from polsun_core.validation import invalid, per_sensor, setting


def parse_utc_iso8601(text: str) -> float:
    """ISO-8601 time → POSIX seconds; without a UTC offset the time is taken as UTC."""
    try:
        parsed = datetime.fromisoformat(text.strip())
    except ValueError as exc:
        raise ValueError(f"sim_start_time: not ISO-8601: {text!r}") from exc
    if parsed.tzinfo is None:
        parsed = parsed.replace(tzinfo=UTC)
    return parsed.timestamp()


@dataclass(frozen=True)
class HeadSimConfig:
    """Simulator settings (degrees where suffixed ``_deg``); validated on construction.

    The head's errors are drawn in the parametrisation of :mod:`polsun_core.calibration` from
    the ``*_stddev`` fields (``polarizer_offset``: the first polarizer pair's; ``unit_angle``:
    the second pair's angle). Per-sensor explicit arrays (``polarizer_offset_deg``,
    ``gain_error``, ``offset_error_v``) replace the matching draws; gain and offset are per
    channel: one value per sensor (both channels) or pairs (n, 2). ``dropout`` entries
    are (sensor_id, start_s, end_s), seconds since the start, half-open [start_s, end_s).
    """

    # Settings with a `setting` description are the driver's simulator parameters, declared
    # from this table (polsun_driver.simulated_head); the site and the noise are the head's own
    # shared parameters (polsun_common.parameters), the explicit error arrays are for tests.
    latitude_deg: float = 34.1447  # the seed's site, Xi'an (34°8′41″ N, 108°32′48″ E)
    longitude_deg: float = 108.5467
    altitude_m: float = 400.0
    sim_start_time: str = setting(
        "", "ISO-8601 UTC time of the first simulated cycle; empty = now (the wall clock at "
        "the first cycle, and the cycles go out at their stamps).")
    rate_hz: float = setting(10.0, "Hz, simulated acquisition rate.", (0.001, 100000.0))
    head_yaw_deg: float = setting(0.0, "deg, head yaw in ENU (counter-clockwise from east).",
                                   (-360.0, 360.0))
    head_pitch_deg: float = setting(0.0, "deg, head pitch.", (-90.0, 90.0))
    head_roll_deg: float = setting(0.0, "deg, head roll.", (-180.0, 180.0))
    turntable_step_deg: float = setting(
        0.0, "deg per turntable step, clockwise seen from above (yaw decreases); 0 = no turntable.",
        (0.0, 360.0))
    turntable_dwell_s: float = setting(12.0, "s at each turntable position.", (0.001, 1e6))
    turntable_max_deg: float = setting(
        180.0, "deg, last turntable position (0, step, ..., <= max; the seed: 10° steps, "
        "0-180°) before it starts again at 0.", (0.0, 360.0))
    sky_model: str = setting("rayleigh", "rayleigh or berry.")
    max_degree_of_polarization: float = setting(
        0.6, "Sky's maximum degree of polarization (seed eq. 1).", (0.001, 1.0))
    neutral_point_distance_deg: float = setting(
        20.0, "deg, berry sky only: the neutral points' distance from the sun and antisun.",
        (0.0, 89.9))
    voltage_noise_stddev: float | tuple[float, ...] = 0.0
    """V, 1σ of each channel: one value, or one per sensor."""
    polarizer_offset_stddev_deg: float = setting(
        0.0, "deg, 1σ of each sensor's first polarizer pair's offset.", (0.0, 45.0))
    gain_error_stddev: float = setting(0.0, "1σ relative gain error of each channel.", (0.0, 1.0))
    offset_error_stddev_v: float = setting(0.0, "V, 1σ offset error of each channel.", (0.0, 1.0))
    mount_error_stddev_deg: float = setting(
        0.0, "deg, 1σ of each of a sensor's mount azimuth and elevation errors.", (0.0, 45.0))
    roll_error_stddev_deg: float = setting(
        0.0, "deg, 1σ of each sensor's roll about its view axis.", (0.0, 45.0))
    unit_angle_error_stddev_deg: float = setting(
        0.0, "deg, 1σ of each sensor's second polarizer pair's angle error.", (0.0, 45.0))
    polarizer_offset_deg: Sequence[float] | None = None
    gain_error: Sequence[float] | Sequence[Sequence[float]] | None = None
    offset_error_v: Sequence[float] | Sequence[Sequence[float]] | None = None
    clouded_sensors: Sequence[int] = setting(
        (), "Sensors under cloud throughout: d uniform in cloud_degree_range, random E-vector.")
    cloud_probability: float = setting(
        0.0, "Chance per sensor and cycle of a passing cloud (independent of clouded_sensors).",
        (0.0, 1.0))
    cloud_degree_range: tuple[float, float] = setting(
        (0.02, 0.05), "Degree of polarization under a cloud: low, high.")
    dropout: Sequence[tuple[int, float, float]] = setting(
        (), "Triples sensor_id, start_s, end_s (since the start, half-open): the sensor sends "
        "nothing then.")
    seed: int = setting(0, "Seed of the simulator's random numbers.", (0, 2**31 - 1))

    def __post_init__(self) -> None:
        if not -90.0 <= self.latitude_deg <= 90.0:
            invalid("latitude_deg", f"must be in [-90, 90], got {self.latitude_deg}")
        if not -180.0 <= self.longitude_deg <= 180.0:
            invalid("longitude_deg", f"must be in [-180, 180], got {self.longitude_deg}")
        if not np.isfinite(self.altitude_m):
            invalid("altitude_m", f"must be finite, got {self.altitude_m}")
        if self.sim_start_time:
            parse_utc_iso8601(self.sim_start_time)
        if not (np.isfinite(self.rate_hz) and self.rate_hz > 0.0):
            invalid("rate_hz", f"must be positive, got {self.rate_hz}")
        for name in ("head_yaw_deg", "head_pitch_deg", "head_roll_deg"):
            if not np.isfinite(getattr(self, name)):
                invalid(name, f"must be finite, got {getattr(self, name)}")
        if not 0.0 <= self.turntable_step_deg <= 360.0:
            invalid("turntable_step_deg", f"must be in [0, 360], got {self.turntable_step_deg}")
        if self.turntable_step_deg > 0.0 and not self.turntable_dwell_s > 0.0:
            invalid("turntable_dwell_s", f"must be positive, got {self.turntable_dwell_s}")
        if not 0.0 <= self.turntable_max_deg <= 360.0:
            invalid("turntable_max_deg", f"must be in [0, 360], got {self.turntable_max_deg}")
        if self.sky_model not in SKY_MODELS:
            invalid("sky_model", f"must be one of {sorted(SKY_MODELS)}, got {self.sky_model!r}")
        if not 0.0 < self.max_degree_of_polarization <= 1.0:
            invalid("max_degree_of_polarization",
                  f"must be in (0, 1], got {self.max_degree_of_polarization}")
        if not 0.0 <= self.neutral_point_distance_deg < 90.0:
            invalid("neutral_point_distance_deg",
                  f"must be in [0, 90), got {self.neutral_point_distance_deg}")
        noise = np.atleast_1d(np.asarray(self.voltage_noise_stddev, dtype=float))
        if noise.ndim != 1 or noise.size == 0 or not np.all(np.isfinite(noise) & (noise >= 0.0)):
            invalid("voltage_noise_stddev", f"must be >= 0 V, got {self.voltage_noise_stddev}")
        for name in ("polarizer_offset_stddev_deg", "gain_error_stddev", "offset_error_stddev_v",
                     "mount_error_stddev_deg", "roll_error_stddev_deg", "unit_angle_error_stddev_deg"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0.0):
                invalid(name, f"must be >= 0, got {value}")
        if not 0.0 <= self.cloud_probability <= 1.0:
            invalid("cloud_probability", f"must be in [0, 1], got {self.cloud_probability}")
        low, high = self.cloud_degree_range
        if not 0.0 <= low <= high < 1.0:
            invalid("cloud_degree_range", f"need 0 <= low <= high < 1, got {self.cloud_degree_range}")
        for entry in self.dropout:
            if len(entry) != 3 or not entry[1] <= entry[2]:
                invalid("dropout", f"entries are (sensor_id, start_s, end_s), start <= end; got {entry}")


@dataclass(frozen=True)
class SimCycle:
    """One acquisition cycle: what the head sends, and the truth.

    ``status`` holds `ChannelStatus` codes (OK, MISSING, SATURATED); u1, u2 are NaN
    where the sensor is not present. ``phi``/``degree`` are the light's (after any cloud,
    before the polarizer offset); ``attitude`` is the head → ENU quaternion (x, y, z, w).
    """

    index: int
    time: float
    """POSIX seconds (UTC) of the observation."""
    sensor_ids: tuple[int, ...]
    u1: np.ndarray
    u2: np.ndarray
    present: np.ndarray
    status: np.ndarray
    sun_head: np.ndarray
    sun_enu: np.ndarray
    attitude: np.ndarray
    turntable_angle: float
    """rad, clockwise seen from above (head yaw = head_yaw − this)."""
    phi: np.ndarray
    degree: np.ndarray
    clouded: np.ndarray


@dataclass(frozen=True)
class SimBatch:
    """Many cycles: the fields of :class:`SimCycle` stacked along a leading cycle axis."""

    index: np.ndarray
    time: np.ndarray
    sensor_ids: tuple[int, ...]
    u1: np.ndarray
    u2: np.ndarray
    present: np.ndarray
    status: np.ndarray
    sun_head: np.ndarray
    sun_enu: np.ndarray
    attitude: np.ndarray
    turntable_angle: np.ndarray
    phi: np.ndarray
    degree: np.ndarray
    clouded: np.ndarray
    rotation: np.ndarray = field(repr=False)
    """Head → ENU rotation matrices (n_cycles, 3, 3)."""

    def __len__(self) -> int:
        return len(self.index)

    def __getitem__(self, k: int) -> SimCycle:
        return SimCycle(
            index=int(self.index[k]), time=float(self.time[k]), sensor_ids=self.sensor_ids,
            u1=self.u1[k], u2=self.u2[k], present=self.present[k], status=self.status[k],
            sun_head=self.sun_head[k], sun_enu=self.sun_enu[k], attitude=self.attitude[k],
            turntable_angle=float(self.turntable_angle[k]), phi=self.phi[k],
            degree=self.degree[k], clouded=self.clouded[k])


AttitudeFunction = Callable[[np.ndarray], np.ndarray]
"""Head → ENU quaternions (n, 4) (x, y, z, w) at elapsed seconds (n,) since the start."""


class HeadSimulator:
    """Simulated head of a sensor layout (the forward model the estimator inverts).

    attitude: the head's attitude as a function of the elapsed seconds (`AttitudeFunction`,
    e.g. `vehicle_sim.Drive.quaternion`) in place of the configured yaw, pitch, roll and
    turntable, which must then stay at their defaults.
    """

    def __init__(self, config: HeadSimConfig, geometry: HeadGeometry,
                 attitude: AttitudeFunction | None = None) -> None:
        if attitude is not None:
            for name in ("head_yaw_deg", "head_pitch_deg", "head_roll_deg", "turntable_step_deg"):
                if getattr(config, name) != 0.0:
                    invalid(name, f"must be 0 with an attitude function, which replaces it; got "
                                  f"{getattr(config, name)}")
        self.config = config
        self.geometry = geometry
        self._attitude = attitude
        ids = self.geometry.sensor_ids
        n = len(ids)
        # Empty sim_start_time: the wall clock at the first cycle (not at construction), so a
        # live simulated head's stamps track the time its frames go out.
        self.start_time: float | None = (parse_utc_iso8601(config.sim_start_time)
                                         if config.sim_start_time else None)
        self._sky = make_sky_model(config.sky_model, **self._sky_params(config))
        for sid in config.clouded_sensors:
            if sid not in ids:
                invalid("clouded_sensors", f"unknown sensor id {sid}, ids are {list(ids)}")
        self._always_clouded = np.isin(ids, list(config.clouded_sensors))
        for sid, _, _ in config.dropout:
            if sid not in ids:
                invalid("dropout", f"unknown sensor id {sid}, ids are {list(ids)}")

        seeds = np.random.SeedSequence(config.seed).spawn(3)
        calibration = np.random.default_rng(seeds[0])
        # always draw, so explicit values of one error keep the others' draws unchanged
        drawn = cal.draw_errors(
            calibration, n, mount_stddev=np.radians(config.mount_error_stddev_deg),
            roll_stddev=np.radians(config.roll_error_stddev_deg),
            polarizer_offset_stddev=np.radians(config.polarizer_offset_stddev_deg),
            unit_angle_stddev=np.radians(config.unit_angle_error_stddev_deg),
            gain_stddev=config.gain_error_stddev, offset_stddev=config.offset_error_stddev_v)
        self.errors = cal.SensorErrors(
            drawn.mount_azimuth, drawn.mount_elevation, drawn.roll,
            self._explicit("polarizer_offset_deg", config.polarizer_offset_deg, (n,),
                           drawn.polarizer_offset, np.radians),
            drawn.unit_angle,
            self._explicit("gain_error", config.gain_error, (n, 2), drawn.gain),
            self._explicit("offset_error_v", config.offset_error_v, (n, 2), drawn.offset))
        """The head's true errors (polsun_core.calibration)."""
        self._frames = cal.sensor_frames(self.geometry, self.errors)
        self._noise_stddev = per_sensor("voltage_noise_stddev", config.voltage_noise_stddev, n)[:, None]
        self._noise_rng = np.random.default_rng(seeds[1])
        self._cloud_rng = np.random.default_rng(seeds[2])
        self._next_index = 0
        self._sun: SunTrack | None = None

    def _start(self) -> float:
        """The start time, taken from the wall clock at the first use when none was set."""
        if self.start_time is None:
            self.start_time = _time.time()
        return self.start_time

    def sun_enu(self, elapsed_s: np.ndarray) -> np.ndarray:
        """Sun direction in ENU `elapsed_s` seconds after the start (ephemeris.SunTrack)."""
        if self._sun is None:
            cfg = self.config
            self._sun = SunTrack(cfg.latitude_deg, cfg.longitude_deg, cfg.altitude_m, self._start())
        return self._sun.at(self._start() + np.asarray(elapsed_s, dtype=float))

    @staticmethod
    def _sky_params(config: HeadSimConfig) -> dict[str, float]:
        params = {"max_degree_of_polarization": config.max_degree_of_polarization}
        if config.sky_model == "berry":
            params["neutral_point_distance_deg"] = config.neutral_point_distance_deg
        return params

    @staticmethod
    def _explicit(name: str, value: ArrayLike | None, shape: tuple[int, ...], drawn: np.ndarray,
                  convert: Callable[[np.ndarray], np.ndarray] = np.asarray) -> np.ndarray:
        if value is None:
            return drawn
        arr = np.asarray(convert(np.asarray(value, dtype=float)), dtype=float)
        if len(shape) == 2 and arr.shape == shape[:1]:
            arr = np.repeat(arr[:, None], 2, axis=1)  # one value for both channels
        if arr.shape != shape or not np.all(np.isfinite(arr)):
            invalid(name, f"expected finite values of shape {shape}, got {np.shape(value)}")
        return arr

    def turntable_angle(self, elapsed_s: np.ndarray) -> np.ndarray:
        """Turntable angle [rad] (clockwise from above) after `elapsed_s` seconds."""
        cfg = self.config
        elapsed_s = np.asarray(elapsed_s, dtype=float)
        if cfg.turntable_step_deg == 0.0:
            return np.zeros_like(elapsed_s)
        # tiny epsilon: a cycle landing exactly on a dwell boundary belongs to the next step
        positions = int(np.floor(cfg.turntable_max_deg / cfg.turntable_step_deg + 1e-9)) + 1
        step = np.floor(elapsed_s / cfg.turntable_dwell_s + 1e-9).astype(np.int64) % positions
        return np.radians(step * cfg.turntable_step_deg)

    def rotation(self, turntable_angle: float) -> np.ndarray:
        """Head → ENU rotation for a turntable angle [rad]."""
        cfg = self.config
        return rotation_from_ypr(np.radians(cfg.head_yaw_deg) - turntable_angle,
                                 np.radians(cfg.head_pitch_deg), np.radians(cfg.head_roll_deg))

    def step(self) -> SimCycle:
        """The next cycle."""
        return self.simulate_batch(1)[0]

    def simulate_batch(self, n_cycles: int) -> SimBatch:
        """The next `n_cycles` cycles at once (identical to as many `step()` calls)."""
        if n_cycles < 1:
            invalid("n_cycles", f"must be >= 1, got {n_cycles}")
        cfg, geo = self.config, self.geometry
        n = geo.size
        index = np.arange(self._next_index, self._next_index + n_cycles)
        self._next_index += n_cycles
        # fixed draws per cycle from each stream, in cycle order (see module docstring)
        noise = self._noise_rng.standard_normal((n_cycles, n, 2))
        cloud = self._cloud_rng.random((n_cycles, n, 3))

        elapsed = index / cfg.rate_hz
        times = self._start() + elapsed
        sun_enu = self.sun_enu(elapsed)
        angle = self.turntable_angle(elapsed)
        if self._attitude is None:
            # the attitude only changes at turntable steps: one rotation per distinct angle
            unique_angle, which = np.unique(angle, return_inverse=True)
            rotations = np.stack([self.rotation(a) for a in unique_angle])
            quaternions = np.stack([quaternion_from_matrix(r) for r in rotations])
            rotation, attitude = rotations[which], quaternions[which]
        else:
            q = np.asarray(self._attitude(elapsed), dtype=float).reshape(n_cycles, 4)
            # unit, w >= 0: the form quaternion_from_matrix gives the configured attitude in
            attitude = q * (np.where(q[:, 3:] < 0.0, -1.0, 1.0) / np.linalg.norm(q, axis=-1, keepdims=True))
            rotation = matrix_from_quaternion(attitude)
        sun_head = np.einsum("kji,kj->ki", rotation, sun_enu)  # Rᵀ s

        phi, degree = cal.sensor_polarization(self._sky, sun_enu, rotation, self._frames)

        clouded = self._always_clouded[None, :] | (cloud[..., 0] < cfg.cloud_probability)
        low, high = cfg.cloud_degree_range
        degree = np.where(clouded, low + (high - low) * cloud[..., 1], degree)
        phi = np.where(clouded, wrap_half_turn(np.pi * cloud[..., 2]), phi)

        with np.errstate(divide="ignore"):  # d cos 2φ = ±1 gives ±inf, clipped at the rail
            u1, u2 = cal.forward(phi, degree, geo, self.errors)
        volts = np.stack([u1, u2], axis=-1) + self._noise_stddev * noise
        saturated = np.any(np.abs(volts) >= sm.RAIL_VOLTAGE, axis=-1)
        volts = np.clip(volts, -sm.RAIL_VOLTAGE, sm.RAIL_VOLTAGE)

        present = np.ones((n_cycles, n), dtype=bool)
        for sid, start_s, end_s in cfg.dropout:
            column = geo.sensor_ids.index(sid)
            present[:, column] &= ~((elapsed >= start_s) & (elapsed < end_s))
        status = np.where(~present, ChannelStatus.MISSING,
                          np.where(saturated, ChannelStatus.SATURATED, ChannelStatus.OK)).astype(np.int64)
        volts = np.where(present[..., None], volts, np.nan)
        return SimBatch(
            index=index, time=times, sensor_ids=geo.sensor_ids, u1=volts[..., 0],
            u2=volts[..., 1], present=present, status=status, sun_head=sun_head,
            sun_enu=sun_enu, attitude=attitude, turntable_angle=angle, phi=phi, degree=degree,
            clouded=clouded, rotation=rotation)
