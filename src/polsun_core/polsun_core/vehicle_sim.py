"""Simulated drives and the IMU on the vehicle: the head's exact attitude at any instant, and
what an IMU without magnetometer reports of it.

A `Drive` is roll, pitch and yaw (head → ENU, R = Rz(yaw) Ry(pitch) Rx(roll)) as analytic
signals of the drive's time t (s since the start, the head simulator's elapsed seconds), so
the attitude and the body angular velocity are exact at any stamp; the body rate follows from
the Euler rates, ω = (ṙ − sin p ẏ, cos r ṗ + cos p sin r ẏ, −sin r ṗ + cos p cos r ẏ).
The profiles (`DRIVES`) are parameterised and seeded: `circuit` (laps with a weave, yaw rate
to ~40°/s), `bumpy_road` (6–8° of roll and pitch sway and a 1.5–2° vibration at 5 Hz),
`stop_and_go`, `sharp_turn` (90° at 90°/s) and `bumpy_circuit` (the circuit on the bumpy road,
`combined`). `Drive.quaternion` is the attitude function
`head_sim.HeadSimulator` takes, so the head's cycles see the drive at their exact times.

`simulate_imu` samples a drive as an AHRS does (attitude.py's conventions): a free-running
clock (its rate, its phase against the head's cycles, a constant offset of its stamps), a
mounting, roll and pitch held by gravity within a Gauss–Markov error, a yaw that starts far
off and drifts with the gyro's bias and a random walk, and gyro noise; it reports the
orientation covariance (roll, pitch, yaw) and the angular velocity as a driver does;
`ImuSimConfig.attitude_config` states its errors to an attitude buffer, and `DriveAttitude` is
the drive's exact attitude as a source to score against.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike

from polsun_core.attitude import Attitude, AttitudeConfig, AttitudeStatus, exact_attitude
from polsun_core.attitude_arrays import ImuSamples
from polsun_core.geometry import (
    matrix_from_quaternion,
    quaternion_conjugate,
    quaternion_from_rotation_vector,
    quaternion_from_ypr,
    quaternion_multiply,
)
from polsun_core.validation import invalid

TWO_PI = 2.0 * math.pi


class Signal(Protocol):
    """An angle (rad) of the drive's time t (s) and its derivative, both exact."""

    def __call__(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


@dataclass(frozen=True)
class Sines:
    """offset + rate t + Σ amplitude sin(2π frequency t + phase)."""

    amplitude: tuple[float, ...] = ()
    frequency: tuple[float, ...] = ()
    phase: tuple[float, ...] = ()
    offset: float = 0.0
    rate: float = 0.0

    def __call__(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        value = self.offset + self.rate * t
        derivative = np.full_like(t, self.rate)
        for a, f, p in zip(self.amplitude, self.frequency, self.phase):
            angle = TWO_PI * f * t + p
            value = value + a * np.sin(angle)
            derivative = derivative + a * TWO_PI * f * np.cos(angle)
        return value, derivative


def _step_shape(u: np.ndarray, order: int) -> np.ndarray:
    """The order-th derivative (−1: the integral from 0) of the C² step S(u) = u − sin(2πu)/2π
    on [0, 1] (0 before, 1 after)."""
    inside = (u > 0.0) & (u < 1.0)
    s, c = np.sin(TWO_PI * u), np.cos(TWO_PI * u)
    if order == -1:
        return np.where(u <= 0.0, 0.0, np.where(u >= 1.0, u - 0.5,
                                                0.5 * u * u + (c - 1.0) / (TWO_PI * TWO_PI)))
    if order == 0:
        return np.where(u <= 0.0, 0.0, np.where(u >= 1.0, 1.0, u - s / TWO_PI))
    if order == 1:
        return np.where(inside, 1.0 - c, 0.0)
    return np.where(inside, TWO_PI * s, 0.0)


@dataclass(frozen=True)
class SmoothSteps:
    """Σ height S((t − start) / duration) with the C² step S: at order 0 the steps, at order 1
    their derivative (smooth pulses), at order −1 their integral (a rate switched on and off)."""

    start: tuple[float, ...]
    height: tuple[float, ...]
    duration: tuple[float, ...]
    order: int = 0

    def __call__(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        value, derivative = np.zeros_like(t), np.zeros_like(t)
        for s, h, d in zip(self.start, self.height, self.duration):
            u = (t - s) / d
            value = value + h * d ** -self.order * _step_shape(u, self.order)
            derivative = derivative + h * d ** -(self.order + 1) * _step_shape(u, self.order + 1)
        return value, derivative


@dataclass(frozen=True)
class Sum:
    terms: tuple[Signal, ...]

    def __call__(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        value, derivative = np.zeros_like(t), np.zeros_like(t)
        for term in self.terms:
            v, d = term(t)
            value, derivative = value + v, derivative + d
        return value, derivative


@dataclass(frozen=True)
class Product:
    """a b, e.g. a vibration (b) whose amplitude follows the speed (a)."""

    a: Signal
    b: Signal

    def __call__(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        va, da = self.a(t)
        vb, db = self.b(t)
        return va * vb, da * vb + va * db


@dataclass(frozen=True)
class Drive:
    """Head → ENU attitude as roll, pitch, yaw signals of the drive's time (s)."""

    name: str
    duration: float
    roll: Signal
    pitch: Signal
    yaw: Signal

    def euler(self, t: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """(roll, pitch, yaw) (N, 3) rad and their rates (N, 3) rad/s at times t (N,)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        parts = [signal(t) for signal in (self.roll, self.pitch, self.yaw)]
        return np.stack([p[0] for p in parts], -1), np.stack([p[1] for p in parts], -1)

    def quaternion(self, t: ArrayLike) -> np.ndarray:
        """Head → ENU quaternions (N, 4) (x, y, z, w): `head_sim.HeadSimulator`'s attitude function."""
        angles, _ = self.euler(t)
        return quaternion_from_ypr(angles[:, 2], angles[:, 1], angles[:, 0])

    def rotation(self, t: ArrayLike) -> np.ndarray:
        """Head → ENU matrices (N, 3, 3)."""
        return matrix_from_quaternion(self.quaternion(t))

    def angular_velocity(self, t: ArrayLike) -> np.ndarray:
        """Body (head-frame) angular velocity (N, 3) rad/s."""
        angles, rates = self.euler(t)
        sr, cr = np.sin(angles[:, 0]), np.cos(angles[:, 0])
        sp, cp = np.sin(angles[:, 1]), np.cos(angles[:, 1])
        dr, dp, dy = rates[:, 0], rates[:, 1], rates[:, 2]
        return np.stack((dr - sp * dy, cr * dp + cp * sr * dy, -sr * dp + cp * cr * dy), -1)


def _phases(rng: np.random.Generator, n: int) -> tuple[float, ...]:
    return tuple(rng.uniform(0.0, TWO_PI, n).tolist())


def _vibration(rng: np.random.Generator, amplitude: float, frequency: float) -> Sines:
    """Three components within ±8 % of `frequency`, peak `amplitude` (rad)."""
    share = np.array([0.6, 0.25, 0.15])
    freqs = frequency * (1.0 + rng.uniform(-0.08, 0.08, 3))
    return Sines(tuple((amplitude * share).tolist()), tuple(freqs.tolist()), _phases(rng, 3))


def circuit(duration: float = 120.0, lap_s: float = 60.0, weave_deg: float = 15.0,
            weave_hz: float = 0.4, lean_s: float = 0.05, sway_deg: float = 1.0,
            start_yaw_deg: float = 0.0, seed: int = 0) -> Drive:
    """Laps (one turn per lap_s) with a weave: yaw rate 360/lap_s + 2π weave_hz weave_deg
    (43.7°/s by default); the body leans lean_s × the yaw rate and pitches gently."""
    rng = np.random.default_rng(seed)
    phase = float(rng.uniform(0.0, TWO_PI))
    weave, turn = math.radians(weave_deg), TWO_PI / lap_s
    yaw = Sines((weave,), (weave_hz,), (phase,), math.radians(start_yaw_deg), turn)
    roll = Sines((lean_s * weave * TWO_PI * weave_hz,), (weave_hz,), (phase + 0.5 * math.pi,),
                 lean_s * turn)
    pitch = Sines((math.radians(sway_deg),), (0.27,), _phases(rng, 1))
    return Drive("circuit", duration, roll, pitch, yaw)


def bumpy_road(duration: float = 120.0, sway_deg: float = 7.0, vibration_deg: float = 1.75,
               vibration_hz: float = 5.0, heading_deg: float = 30.0, meander_deg: float = 10.0,
               seed: int = 0) -> Drive:
    """Roll and pitch sway (three components at 0.2–0.8 Hz, peak sway_deg) and a vibration
    (three components near vibration_hz, peak vibration_deg); the heading meanders slowly."""
    rng = np.random.default_rng(seed)
    share = np.array([0.5, 0.3, 0.2])
    sway, vibration = math.radians(sway_deg), math.radians(vibration_deg)

    def axis() -> Sum:
        slow = Sines(tuple((sway * share).tolist()), tuple(rng.uniform(0.2, 0.8, 3).tolist()),
                     _phases(rng, 3))
        return Sum((slow, _vibration(rng, vibration, vibration_hz)))

    roll, pitch = axis(), axis()
    yaw = Sum((Sines((math.radians(meander_deg),), (0.05,), _phases(rng, 1), math.radians(heading_deg)),
               _vibration(rng, 0.2 * vibration, vibration_hz)))
    return Drive("bumpy_road", duration, roll, pitch, yaw)


def stop_and_go(duration: float = 120.0, stop_s: float = 4.0, ramp_s: float = 3.0,
                cruise_s: float = 8.0, turn_rate_deg_s: float = 8.0, dive_deg: float = 2.0,
                vibration_deg: float = 1.0, vibration_hz: float = 5.0, heading_deg: float = 0.0,
                seed: int = 0) -> Drive:
    """Stopped, away (a C² speed ramp), cruising, braking, stopped again, ...: the yaw turns at
    turn_rate_deg_s × the speed, the nose squats and dives (peak dive_deg) with the
    acceleration, and the vibration grows with the speed."""
    rng = np.random.default_rng(seed)
    period = stop_s + 2.0 * ramp_s + cruise_s
    cycles = math.ceil(duration / period)
    starts = [k * period + stop_s + offset for k in range(cycles) for offset in (0.0, ramp_s + cruise_s)]
    signs = [1.0, -1.0] * cycles
    ramps = (ramp_s,) * len(starts)
    speed = SmoothSteps(tuple(starts), tuple(signs), ramps)
    turn, dive = math.radians(turn_rate_deg_s), math.radians(dive_deg)
    yaw = Sum((Sines(offset=math.radians(heading_deg)),
               SmoothSteps(tuple(starts), tuple(turn * s for s in signs), ramps, order=-1)))
    # peak of the speed's derivative: 2 / ramp_s (S' peaks at 2); squat (nose up, pitch < 0) on
    # accelerating, dive on braking
    squat = SmoothSteps(tuple(starts), tuple(-0.5 * dive * ramp_s * s for s in signs), ramps, order=1)
    vibration = math.radians(vibration_deg)
    roll = Product(speed, _vibration(rng, vibration, vibration_hz))
    pitch = Sum((squat, Product(speed, _vibration(rng, vibration, vibration_hz))))
    return Drive("stop_and_go", duration, roll, pitch, yaw)


def sharp_turn(duration: float = 60.0, turn_deg: float = 90.0, rate_deg_s: float = 90.0,
               straight_s: float = 4.0, lean_s: float = 0.05, vibration_deg: float = 0.5,
               vibration_hz: float = 5.0, heading_deg: float = 0.0, seed: int = 0) -> Drive:
    """Straight, a turn_deg turn left with a peak yaw rate of rate_deg_s, straight, the same turn
    right, ...; the body leans lean_s × the yaw rate, and vibrates a little."""
    rng = np.random.default_rng(seed)
    turn_s = 2.0 * turn_deg / rate_deg_s  # S' peaks at 2
    period = straight_s + turn_s
    count = math.ceil(duration / period)
    starts = tuple(straight_s + k * period for k in range(count))
    heights = tuple(math.radians(turn_deg) * (1.0 if k % 2 == 0 else -1.0) for k in range(count))
    durations = (turn_s,) * count
    yaw = Sum((Sines(offset=math.radians(heading_deg)), SmoothSteps(starts, heights, durations)))
    vibration = math.radians(vibration_deg)
    roll = Sum((SmoothSteps(starts, tuple(lean_s * h for h in heights), durations, order=1),
                _vibration(rng, vibration, vibration_hz)))
    pitch = _vibration(rng, vibration, vibration_hz)
    return Drive("sharp_turn", duration, roll, pitch, yaw)


def combined(name: str, *drives: Drive) -> Drive:
    """Drives superposed: roll, pitch and yaw the sums of theirs, as long as the shortest."""
    return Drive(name, min(d.duration for d in drives), Sum(tuple(d.roll for d in drives)),
                 Sum(tuple(d.pitch for d in drives)), Sum(tuple(d.yaw for d in drives)))


def bumpy_circuit(duration: float = 120.0, seed: int = 0) -> Drive:
    """The circuit's laps and weave (yaw rate ~44°/s) on the bumpy road: its sway (6–8°), its
    vibration (1.5–2° at 5 Hz) and its yaw's meander and shake (peak yaw rate ~55°/s)."""
    return combined("bumpy_circuit", circuit(duration, seed=seed), bumpy_road(duration, seed=seed))


DRIVES: dict[str, Callable[..., Drive]] = {
    "circuit": circuit, "bumpy_road": bumpy_road, "stop_and_go": stop_and_go, "sharp_turn": sharp_turn,
    "bumpy_circuit": bumpy_circuit}
"""The drive profiles by name; each takes its parameters as keywords, and a seed."""


@dataclass(frozen=True)
class ImuSimConfig:
    """A simulated AHRS on the vehicle (degrees where suffixed); validated on construction."""

    rate_hz: float = 100.0
    phase_s: float = 0.004
    """The first sample's time after the drive's start: the head's cycles are at k / its rate."""
    rate_error_ppm: float = 0.0
    """The IMU's oscillator against the head's: its samples slide across the head's cycles."""
    time_offset_s: float = 0.0
    """Head clock − IMU clock (attitude.py): a sample taken at t is stamped t − time_offset_s."""
    mounting: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    """The head frame's orientation in the IMU frame (attitude.py)."""
    tilt_stddev_deg: float = 0.1
    """1σ of the roll and pitch error (Gauss–Markov: gravity holds it), also reported."""
    tilt_correlation_s: float = 2.0
    yaw_error_deg: float = 40.0
    """The yaw's error at the start: without magnetometer the IMU's world is ENU turned by it."""
    yaw_random_walk_deg: float = 0.05
    """deg/√s of the yaw error's random walk (besides the gyro bias's drift)."""
    reported_yaw_stddev_deg: float = 60.0
    gyro_noise_stddev_deg_s: float = 0.05
    """Per sample and axis, also reported as angular_velocity_covariance."""
    gyro_bias_stddev_deg_s: float = 0.05
    """1σ per axis of the gyro's constant bias, drawn per run: it drifts the yaw."""
    report_rates: bool = True
    report_covariance: bool = True
    """False: orientation and angular velocity covariances all zeros (unknown)."""
    seed: int = 0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.rate_hz) and self.rate_hz > 0.0):
            invalid("rate_hz", f"must be positive, got {self.rate_hz}")
        for name in ("phase_s", "rate_error_ppm", "time_offset_s", "yaw_error_deg"):
            if not math.isfinite(getattr(self, name)):
                invalid(name, f"must be finite, got {getattr(self, name)}")
        if not self.phase_s >= 0.0:
            invalid("phase_s", f"must be >= 0, got {self.phase_s}")
        q = np.asarray(self.mounting, dtype=float)
        if q.shape != (4,) or not np.all(np.isfinite(q)) or not np.linalg.norm(q) > 0.0:
            invalid("mounting", f"must be a finite non-zero quaternion, got {self.mounting}")
        for name in ("tilt_stddev_deg", "yaw_random_walk_deg", "reported_yaw_stddev_deg",
                     "gyro_noise_stddev_deg_s", "gyro_bias_stddev_deg_s"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0.0):
                invalid(name, f"must be >= 0, got {getattr(self, name)}")
        if not self.tilt_correlation_s > 0.0:
            invalid("tilt_correlation_s", f"must be positive, got {self.tilt_correlation_s}")


    def attitude_config(self, **changes: Any) -> AttitudeConfig:
        """The attitude buffer's settings that state this IMU's errors as its model takes them:
        the gyro bias drifts the yaw (gravity holds the tilt), the yaw's random walk, and the
        Gauss–Markov tilt's over times short against its correlation time, σ √(2 / τ); its time
        offset and mounting. `changes` replace fields (capacity, an unknown time_offset: 0)."""
        tilt_walk = math.radians(self.tilt_stddev_deg) * math.sqrt(2.0 / self.tilt_correlation_s)
        fields: dict[str, Any] = {
            "drift_rate": math.radians(self.gyro_bias_stddev_deg_s), "tilt_drift_rate": 0.0,
            "random_walk": math.radians(self.yaw_random_walk_deg), "tilt_random_walk": tilt_walk,
            "time_offset": self.time_offset_s, "mounting": self.mounting}
        return AttitudeConfig(**(fields | changes))


@dataclass(frozen=True)
class ImuSimulation:
    """The IMU's messages (`samples`) and the truth behind them, per sample."""

    samples: ImuSamples
    time: np.ndarray
    """The drive's time (s) at which each sample was taken."""
    orientation: np.ndarray
    """True IMU → ENU quaternions (N, 4)."""
    angular_velocity: np.ndarray
    """True body rates in the IMU frame (N, 3)."""
    tilt_error: np.ndarray
    """The roll and pitch error as a rotation about ENU's x and y (N, 2) rad."""
    yaw_error: np.ndarray
    """The IMU's world's yaw from ENU (N,) rad."""


class DriveAttitude:
    """The drive's attitude at each head stamp without error: an attitude source (as
    `AttitudeBuffer.at`) to score an IMU's against; stamps ns, the drive's time 0 at start_ns."""

    def __init__(self, drive: Drive, start_ns: int = 0) -> None:
        self.drive, self.start_ns = drive, start_ns

    def at(self, stamp: int, extrapolate: bool = False) -> Attitude | AttitudeStatus:
        return exact_attitude(self.drive.quaternion([(stamp - self.start_ns) * 1e-9])[0].tolist(), stamp)


def simulate_imu(drive: Drive, config: ImuSimConfig | None = None, start_ns: int = 0) -> ImuSimulation:
    """The IMU's samples over the drive; stamps start_ns + (t − time_offset_s) in ns.

    Reported orientation = Rz(yaw error) exp([tilt error]×) R_imu→ENU: the tilt error is a
    Gauss–Markov process in ENU's x and y, the yaw error starts at yaw_error_deg and integrates
    the vertical part of the gyro's bias plus a random walk. Reported rate = truth + bias + noise.
    """
    cfg = config or ImuSimConfig()
    streams = [np.random.default_rng(s) for s in np.random.SeedSequence(cfg.seed).spawn(4)]
    tilt_rng, yaw_rng, bias_rng, noise_rng = streams
    step = (1.0 + cfg.rate_error_ppm * 1e-6) / cfg.rate_hz
    t = cfg.phase_s + step * np.arange(math.floor((drive.duration - cfg.phase_s) / step) + 1)
    n = t.shape[0]
    mounting = np.asarray(cfg.mounting, dtype=float) / np.linalg.norm(cfg.mounting)
    head_to_imu = matrix_from_quaternion(mounting)
    # R_imu→ENU = R_head→ENU R_head→imuᵀ; ω_imu = R_head→imu ω_head
    truth = quaternion_multiply(drive.quaternion(t), quaternion_conjugate(mounting))
    rate_truth = drive.angular_velocity(t) @ head_to_imu.T

    sigma, tau = math.radians(cfg.tilt_stddev_deg), cfg.tilt_correlation_s
    rho = np.exp(-np.diff(t, prepend=t[0]) / tau)
    tilt = np.empty((n, 2))
    draws = tilt_rng.standard_normal((n, 2))
    tilt[0] = sigma * draws[0]
    for k in range(1, n):  # exact discretisation of the Gauss–Markov process
        tilt[k] = rho[k] * tilt[k - 1] + sigma * math.sqrt(1.0 - rho[k] ** 2) * draws[k]
    bias = math.radians(cfg.gyro_bias_stddev_deg_s) * bias_rng.standard_normal(3)
    vertical_bias = (matrix_from_quaternion(truth) @ bias)[:, 2]
    dt = np.diff(t, prepend=t[0])
    walk = math.radians(cfg.yaw_random_walk_deg) * np.sqrt(dt) * yaw_rng.standard_normal(n)
    yaw = math.radians(cfg.yaw_error_deg) + np.cumsum(vertical_bias * dt + walk)

    zero = np.zeros(n)
    reported = quaternion_multiply(
        quaternion_from_ypr(yaw, zero, zero),
        quaternion_multiply(quaternion_from_rotation_vector(np.stack((tilt[:, 0], tilt[:, 1], zero), -1)),
                            truth))
    noise = math.radians(cfg.gyro_noise_stddev_deg_s)
    rates = rate_truth + bias + noise * noise_rng.standard_normal((n, 3))
    stamps = start_ns + np.round((t - cfg.time_offset_s) * 1e9).astype(np.int64)
    keep = 1.0 if cfg.report_covariance else 0.0
    orientation_cov = keep * np.diag([sigma ** 2, sigma ** 2, math.radians(cfg.reported_yaw_stddev_deg) ** 2])
    rate_cov = keep * noise ** 2 * np.eye(3)
    samples = ImuSamples(stamps, reported, np.tile(orientation_cov.ravel(), (n, 1)),
                         rates if cfg.report_rates else None,
                         np.tile(rate_cov.ravel(), (n, 1)) if cfg.report_rates else None)
    return ImuSimulation(samples, t, truth, rate_truth, tilt, yaw)
