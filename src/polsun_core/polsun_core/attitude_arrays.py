"""The head's attitude at many stamps at once, for offline work (bags, the time-offset estimate).

`ImuSamples` is an IMU's recording as arrays, as a bag's sensor_msgs/Imu messages give them;
`AttitudeTrack` runs it through an `attitude.AttitudeBuffer` (so every sample is read, counted
and prepared by the live code) and looks up many head stamps with numpy: the numbers of
`AttitudeBuffer.at(stamp, extrapolate=True)` for each, to rounding (test/core/test_attitude.py),
since offline the sample after a stamp is always in if the IMU sent one.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from polsun_core.attitude import NS, AttitudeBuffer, AttitudeConfig, AttitudeStatus, Held
from polsun_core.geometry import (
    matrix_from_quaternion,
    quaternion_from_rotation_vector,
    quaternion_multiply,
)
from polsun_core.validation import invalid

_EYE = np.eye(3)


@dataclass(frozen=True)
class ImuSamples:
    """N sensor_msgs/Imu samples in arrival order: stamp (N,) int ns, orientation IMU → world
    (N, 4) (x, y, z, w), orientation_covariance (N, 9); angular_velocity (N, 3) rad/s body frame
    and its covariance (N, 9), or None when not reported (REP-145 meanings: attitude.py)."""

    stamp: np.ndarray
    orientation: np.ndarray
    orientation_covariance: np.ndarray
    angular_velocity: np.ndarray | None = None
    angular_velocity_covariance: np.ndarray | None = None

    def __post_init__(self) -> None:
        stamp = np.asarray(self.stamp)
        if stamp.ndim != 1 or not np.issubdtype(stamp.dtype, np.integer):
            invalid("stamp", f"expected integer nanoseconds of shape (N,), got {stamp.dtype} {stamp.shape}")
        n = stamp.shape[0]
        object.__setattr__(self, "stamp", stamp.astype(np.int64))
        fields: tuple[tuple[str, int, bool], ...] = (
            ("orientation", 4, True), ("orientation_covariance", 9, True),
            ("angular_velocity", 3, False), ("angular_velocity_covariance", 9, False))
        for name, width, required in fields:
            value = getattr(self, name)
            if value is None:
                if required:
                    invalid(name, "is required")
                continue
            arr = np.asarray(value, dtype=float)
            if arr.shape != (n, width):
                invalid(name, f"expected shape ({n}, {width}), got {arr.shape}")
            object.__setattr__(self, name, arr)

    def __len__(self) -> int:
        return int(self.stamp.shape[0])


def feed(buffer: AttitudeBuffer, samples: ImuSamples) -> None:
    """Every sample into the buffer, in order, as the live node adds them one by one."""
    rate, rate_cov = samples.angular_velocity, samples.angular_velocity_covariance
    stamps = samples.stamp.tolist()
    orientation = samples.orientation.tolist()
    covariance = samples.orientation_covariance.tolist()
    rates = rate.tolist() if rate is not None else [None] * len(stamps)
    rate_covs = rate_cov.tolist() if rate_cov is not None else [None] * len(stamps)
    for stamp, q, c, w, wc in zip(stamps, orientation, covariance, rates, rate_covs):
        buffer.add(stamp, q, c, w, wc)


@dataclass(frozen=True)
class AttitudeBatch:
    """`AttitudeBuffer.at`'s results stacked over N stamps; NaN where status is not OK."""

    stamp: np.ndarray
    status: np.ndarray
    """AttitudeStatus codes (N,)."""
    quaternion: np.ndarray
    """Head → world (N, 4)."""
    angular_velocity: np.ndarray
    """Head frame (N, 3)."""
    covariance: np.ndarray
    """World frame (N, 3, 3)."""
    motion_covariance: np.ndarray
    extrapolation: np.ndarray

    @property
    def ok(self) -> np.ndarray:
        return self.status == AttitudeStatus.OK

    def rotation(self) -> np.ndarray:
        """Head → world matrices (N, 3, 3), NaN where not OK."""
        q = np.where(self.ok[:, None], self.quaternion, (0.0, 0.0, 0.0, 1.0))
        return np.where(self.ok[:, None, None], matrix_from_quaternion(q), np.nan)


class AttitudeTrack:
    """One IMU's samples as arrays and the attitude at many head stamps at once.

    A recording with a restart (a stamp going backwards) keeps only the run after the last
    one, as the live buffer would; `restarts` and `counts` say what the buffer did.
    """

    def __init__(self, samples: ImuSamples, config: AttitudeConfig | None = None) -> None:
        config = config or AttitudeConfig()
        buffer = AttitudeBuffer(dataclasses.replace(config, capacity=max(2, len(samples))))
        feed(buffer, samples)
        self.config = config
        self.restarts = buffer.restarts
        self.counts = buffer.counts
        self._offset_ns = buffer.offset_ns
        self._max_extrapolation_ns = buffer.max_extrapolation_ns
        self._drift = np.reshape(buffer.drift, (3, 3))
        self._held: Held = buffer.snapshot()

    def __len__(self) -> int:
        return int(self._held.stamp.shape[0])

    @property
    def stamps(self) -> np.ndarray:
        """The samples' stamps (IMU clock, ns)."""
        return self._held.stamp

    def covers(self, low: ArrayLike, high: ArrayLike) -> np.ndarray:
        """Whether every head stamp in [low, high] (ns, arrays) falls between two samples no more
        than max_gap apart: interpolated, neither extrapolated nor refused."""
        held = self._held
        lo = np.searchsorted(held.stamp, np.asarray(low, dtype=np.int64) - self._offset_ns, side="right")
        hi = np.searchsorted(held.stamp, np.asarray(high, dtype=np.int64) - self._offset_ns, side="right")
        gaps = np.concatenate(([0], np.cumsum(held.gap & held.has_bracket)))  # gaps[j]: brackets < j
        inside = (lo > 0) & (hi < len(held.stamp))
        return inside & (gaps[np.minimum(hi + 1, len(held.stamp))] == gaps[np.maximum(lo, 1)])

    def at(self, stamps: ArrayLike) -> AttitudeBatch:
        """The attitude at head stamps (N,) ns: `AttitudeBuffer.at(stamp, extrapolate=True)` of each."""
        s = np.asarray(stamps, dtype=np.int64).reshape(-1)
        held = self._held
        t = s - self._offset_ns
        n, m = len(held.stamp), s.shape[0]
        status = np.full(m, AttitudeStatus.OK, dtype=np.int64)
        quaternion = np.full((m, 4), np.nan)
        rate = np.full((m, 3), np.nan)
        covariance = np.full((m, 3, 3), np.nan)
        motion = np.full((m, 3, 3), np.nan)
        ahead = np.zeros(m)
        out = (quaternion, rate, covariance, motion)
        if n == 0:
            status[:] = AttitudeStatus.EMPTY
            return AttitudeBatch(s, status, *out, ahead)
        i = np.searchsorted(held.stamp, t, side="right")
        status[i == 0] = AttitudeStatus.EXPIRED if held.trimmed else AttitudeStatus.BEFORE_FIRST
        inside = np.flatnonzero((i > 0) & (i < n))
        j = i[inside]
        gap = held.gap[j]
        status[inside[gap]] = AttitudeStatus.GAP
        self._interpolate(inside[~gap], t[inside[~gap]], j[~gap], out)
        past = np.flatnonzero(i == n)
        self._extrapolate(past, t[past] - held.stamp[-1], status, out, ahead)
        return AttitudeBatch(s, status, *out, ahead)

    def _interpolate(self, rows: np.ndarray, t: np.ndarray, j: np.ndarray,
                     out: tuple[np.ndarray, ...]) -> None:
        """`AttitudeBuffer.at` between samples j − 1 and j, written into `out`'s rows."""
        held = self._held
        k = j - 1
        t0, t1 = held.stamp[k], held.stamp[j]
        alpha = (t - t0) / (t1 - t0)
        a, b = (t - t0) * NS, (t1 - t) * NS
        ab = a * b
        phi = alpha[:, None] * held.theta[j] + ab[:, None] * held.correction[j]
        q = quaternion_multiply(held.quaternion[k], quaternion_from_rotation_vector(phi))
        beta = 1.0 - alpha
        half = 0.5 * ab
        rated = held.rated[j]
        rate = np.where(rated[:, None], beta[:, None] * held.rate[k] + alpha[:, None] * held.rate[j],
                        held.mean_rate[j])
        f = half * half
        cubic = ab * (b - a) / 12.0
        quartic = ab * (ab + (b - a) * held.h[j]) / 24.0
        accel_sq = np.sum(held.accel[j] ** 2, axis=-1)
        left = (cubic * cubic * held.jerk_sq[j] + quartic * quartic * held.snap_sq[j]) / 3.0
        isotropic = np.where(rated, left, half * half * accel_sq / 3.0)
        motion = (np.where(rated[:, None, None], f[:, None, None] * held.rate_noise[j], 0.0)
                  + isotropic[:, None, None] * _EYE)
        total = beta[:, None, None] * held.covariance[k] + alpha[:, None, None] * held.covariance[j] + motion
        quaternion, rates, covariance, motion_out = out
        quaternion[rows], rates[rows], covariance[rows], motion_out[rows] = q, rate, total, motion

    def _extrapolate(self, rows: np.ndarray, ahead_ns: np.ndarray, status: np.ndarray,
                     out: tuple[np.ndarray, ...], ahead: np.ndarray) -> None:
        """`AttitudeBuffer._extrapolate` from the newest sample, for rows ahead_ns >= 0 past it."""
        held = self._held
        stale = ahead_ns > self._max_extrapolation_ns
        status[rows[stale]] = AttitudeStatus.STALE
        rows, ahead_ns = rows[~stale], ahead_ns[~stale]
        last = len(held.stamp) - 1
        bracket = bool(held.has_bracket[last] and not held.gap[last])
        reported = bool(np.isfinite(held.rate[last, 0]))
        if not reported and not bracket:
            status[rows] = AttitudeStatus.NO_RATE
            return
        tau = ahead_ns * NS
        accel_sq = float(np.sum(held.accel[last] ** 2)) if bracket else 0.0
        if reported:
            rate = held.rate[last]
            tau2 = tau * tau
            curvature = 0.5 * tau2
            isotropic = curvature * curvature * accel_sq / 3.0
            motion = (tau2[:, None, None] * (held.rate_covariance[last] + self._drift)
                      + isotropic[:, None, None] * _EYE)
        else:
            rate = held.mean_rate[last]
            curvature = 0.5 * tau * (tau + held.h[last])
            isotropic = curvature * curvature * accel_sq / 3.0
            motion = (tau * tau)[:, None, None] * self._drift + isotropic[:, None, None] * _EYE
        q = quaternion_multiply(held.quaternion[last], quaternion_from_rotation_vector(rate * tau[:, None]))
        quaternion, rates, covariance, motion_out = out
        quaternion[rows], rates[rows] = q, rate
        covariance[rows], motion_out[rows] = held.covariance[last] + motion, motion
        ahead[rows] = tau
