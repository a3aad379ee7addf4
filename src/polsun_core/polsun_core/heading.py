"""Sun compass: the head's yaw in ENU from the measured sun, the ephemeris sun and the tilt.

The head attitude is R = Rz(yaw) T with the tilt T = Ry(pitch) Rx(roll) (head → ENU, REP-103).
Levelling the measured sun, l = T s, leaves only the yaw between l and the ephemeris sun e:
yaw = atan2(e_y, e_x) − atan2(l_y, l_x), wrapped to (−π, π]. The elevations of l and e must
agree whatever the yaw; their difference is a 1-DOF consistency test of sun, tilt and time.

Variances are first order: the sun's rank-2 covariance, the tilt's 2×2 covariance and an
isotropic ephemeris error (σ_e on the sphere: σ_e / cos(el) in azimuth, σ_e in elevation)
through the Jacobians of the two atan2 terms. The yaw's error grows as 1 / cos(elevation),
hence the zenith limit. All functions broadcast over leading batch axes.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from numpy.typing import ArrayLike

from polsun_core.head import Status
from polsun_core.information import chi2_quantile
from polsun_core.validation import invalid


class HeadingStatus(Status):
    """Why a sun estimate does or does not give a heading."""

    OK = 0
    SUN_TOO_HIGH = 1
    """The ephemeris sun is above max_sun_elevation: its azimuth, hence the yaw, is ill-defined."""
    SUN_TOO_LOW = 2
    """The ephemeris sun is below min_sun_elevation (near or below the horizon)."""
    INCONSISTENT = 3
    """The levelled measured sun's elevation disagrees with the ephemeris beyond the χ² gate."""


_TINY = 1e-300


@dataclass(frozen=True)
class HeadingConfig:
    """Sun compass settings (radians); validated on construction."""

    max_sun_elevation: float = math.radians(80.0)
    min_sun_elevation: float = math.radians(5.0)
    consistency_significance: float = 1e-3
    """False-alarm probability of the elevation test; 0 switches the test off."""
    ephemeris_stddev: float = math.radians(0.004)
    """Angular 1σ of the ephemeris sun: SPA with UT1 = UTC is good to ≈ 0.004° (see
    polsun_core.ephemeris); a clock error adds 15″ (0.0042°) per second."""

    def __post_init__(self) -> None:
        if not 0.0 < self.max_sun_elevation < 0.5 * math.pi:
            invalid("max_sun_elevation", f"must be in (0, pi/2) rad, got {self.max_sun_elevation}")
        if not -0.5 * math.pi <= self.min_sun_elevation < self.max_sun_elevation:
            invalid("min_sun_elevation",
                  f"must be in [-pi/2, max_sun_elevation) rad, got {self.min_sun_elevation}")
        if not 0.0 <= self.consistency_significance < 1.0:
            invalid("consistency_significance",
                  f"must be in [0, 1), got {self.consistency_significance}")
        # Positive, so the consistency test never divides by a zero variance.
        if not (math.isfinite(self.ephemeris_stddev) and self.ephemeris_stddev > 0.0):
            invalid("ephemeris_stddev", f"must be positive rad, got {self.ephemeris_stddev}")


@dataclass(frozen=True)
class Tilt:
    """Roll and pitch (rad) of the head with their 2×2 covariance (roll, pitch) (..., 2, 2)."""

    roll: np.ndarray
    pitch: np.ndarray
    covariance: np.ndarray

    @classmethod
    def from_stddev(cls, roll: ArrayLike, pitch: ArrayLike, roll_stddev: ArrayLike,
                    pitch_stddev: ArrayLike) -> Tilt:
        """Uncorrelated roll and pitch."""
        roll, pitch, sr, sp = np.broadcast_arrays(*(np.asarray(v, dtype=float) for v in
                                                    (roll, pitch, roll_stddev, pitch_stddev)))
        zero = np.zeros_like(roll)
        cov = np.stack((np.stack((sr * sr, zero), -1), np.stack((zero, sp * sp), -1)), -2)
        return cls(roll, pitch, cov)

    @classmethod
    def from_rotation(cls, rotation: np.ndarray, covariance: np.ndarray) -> Tilt:
        """Roll and pitch of a head → ENU rotation Rz(yaw) Ry(pitch) Rx(roll); its yaw is ignored.

        The last row of R is (−sin p, cos p sin r, cos p cos r), free of the yaw.
        """
        r = np.asarray(rotation, dtype=float)
        roll = np.arctan2(r[..., 2, 1], r[..., 2, 2])
        pitch = np.arctan2(-r[..., 2, 0], np.hypot(r[..., 2, 1], r[..., 2, 2]))
        return cls(roll, pitch, np.asarray(covariance, dtype=float))


@dataclass(frozen=True)
class Heading:
    """Yaw of the head frame in ENU; yaw is NaN wherever status is not STATUS_OK."""

    status: np.ndarray
    yaw: np.ndarray
    yaw_variance: np.ndarray
    covariance: np.ndarray
    """(..., 3, 3) of (roll, pitch, yaw), the angles of Rz(yaw) Ry(pitch) Rx(roll); the yaw
    is correlated with the tilt it was levelled with."""
    sun_elevation: np.ndarray
    """Elevation of the ephemeris sun (ENU), rad."""
    elevation_residual: np.ndarray
    """Elevation of the levelled measured sun minus the ephemeris', rad."""
    elevation_residual_variance: np.ndarray
    consistency_chi2: np.ndarray
    """elevation_residual² / elevation_residual_variance (1 DOF)."""


@lru_cache(maxsize=16)
def _chi2_limit(significance: float) -> float:
    return math.inf if significance == 0.0 else chi2_quantile(1.0 - significance, 1)


def wrap_turn(angle: np.ndarray) -> np.ndarray:
    """Wrap an angle into (−π, π]."""
    return np.pi - np.mod(np.pi - np.asarray(angle), 2.0 * np.pi)


def tilt_matrices(roll: np.ndarray, pitch: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """T = Ry(pitch) Rx(roll) and its derivatives dT/droll, dT/dpitch; each (..., 3, 3)."""
    roll, pitch = np.broadcast_arrays(np.asarray(roll, dtype=float), np.asarray(pitch, dtype=float))
    cr, sr, cp, sp = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch)
    zero, one = np.zeros_like(roll), np.ones_like(roll)

    def matrix(rows: tuple[tuple[np.ndarray, ...], ...]) -> np.ndarray:
        return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)

    ry = matrix(((cp, zero, sp), (zero, one, zero), (-sp, zero, cp)))
    rx = matrix(((one, zero, zero), (zero, cr, -sr), (zero, sr, cr)))
    d_ry = matrix(((-sp, zero, cp), (zero, zero, zero), (-cp, zero, -sp)))
    d_rx = matrix(((zero, zero, zero), (zero, -sr, -cr), (zero, cr, -sr)))
    return ry @ rx, ry @ d_rx, d_ry @ rx


def solve_heading(sun_head: np.ndarray, sun_covariance: np.ndarray, sun_enu: np.ndarray,
                  tilt: Tilt, config: HeadingConfig | None = None) -> Heading:
    """Yaw of the head (REP-103) and its covariance with the tilt.

    sun_head: measured unit sun (..., 3) in the head frame with its 3×3 covariance (..., 3, 3)
    (or row-major (..., 9)); sun_enu: the ephemeris sun (..., 3); tilt: the head's roll, pitch.
    """
    config = config or HeadingConfig()
    s = np.asarray(sun_head, dtype=float)
    s = s / np.linalg.norm(s, axis=-1, keepdims=True)
    cov_s = np.asarray(sun_covariance, dtype=float)
    cov_s = cov_s.reshape((*cov_s.shape[:-1], 3, 3)) if cov_s.shape[-1] == 9 else cov_s
    e = np.asarray(sun_enu, dtype=float)
    e = e / np.linalg.norm(e, axis=-1, keepdims=True)

    t, d_roll, d_pitch = tilt_matrices(tilt.roll, tilt.pitch)
    level = np.einsum("...ij,...j->...i", t, s)
    # E-vectors fix the sun only up to its sign, and the estimator's head-frame prior can pick
    # the wrong one when the head is tilted towards a low sun. Here the ephemeris says which
    # side of the horizon the sun is on: take the sign that agrees (the covariance is even).
    flip = np.where(level[..., 2] * e[..., 2] < 0.0, -1.0, 1.0)[..., None]
    s, level = flip * s, flip * level
    h2_l = np.maximum(level[..., 0] ** 2 + level[..., 1] ** 2, _TINY)
    h2_e = np.maximum(e[..., 0] ** 2 + e[..., 1] ** 2, _TINY)
    yaw = wrap_turn(np.arctan2(e[..., 1], e[..., 0]) - np.arctan2(level[..., 1], level[..., 0]))
    sun_elevation = np.arcsin(np.clip(e[..., 2], -1.0, 1.0))
    residual = np.arcsin(np.clip(level[..., 2], -1.0, 1.0)) - sun_elevation

    # Gradients in the levelled frame: d atan2(l_y, l_x) / dl and d asin(l_z) / dl.
    zero = np.zeros_like(h2_l)
    g_az = np.stack((-level[..., 1], level[..., 0], zero), -1) / h2_l[..., None]
    g_el = np.stack((zero, zero, np.ones_like(h2_l)), -1) / np.sqrt(h2_l)[..., None]
    # Rows: yaw and elevation; columns: the sun (3) and roll, pitch, through l = T s.
    grads = np.stack((-g_az, g_el), -2)
    jac_sun = grads @ t
    jac_tilt = np.stack((np.einsum("...ki,...ij,...j->...k", grads, d_roll, s),
                         np.einsum("...ki,...ij,...j->...k", grads, d_pitch, s)), -1)
    cov_tilt = np.asarray(tilt.covariance, dtype=float)
    ephemeris = config.ephemeris_stddev ** 2 * np.stack(
        np.broadcast_arrays(1.0 / h2_e, 1.0), -1)  # azimuth, elevation: uncorrelated
    cov_out = (jac_sun @ cov_s @ np.swapaxes(jac_sun, -1, -2)
               + jac_tilt @ cov_tilt @ np.swapaxes(jac_tilt, -1, -2)
               + ephemeris[..., None] * np.eye(2))
    yaw_variance = cov_out[..., 0, 0]
    residual_variance = cov_out[..., 1, 1]
    chi2 = residual ** 2 / residual_variance

    # (roll, pitch, yaw) = (roll, pitch, f(roll, pitch, s)): the tilt block, its cross terms.
    cross = np.einsum("...ij,...j->...i", cov_tilt, jac_tilt[..., 0, :])
    cov_tilt = np.broadcast_to(cov_tilt, (*cross.shape, 2))
    top = np.concatenate((cov_tilt, cross[..., :, None]), -1)
    bottom = np.concatenate((cross, yaw_variance[..., None]), -1)[..., None, :]
    covariance = np.concatenate((top, bottom), -2)

    status = np.where(sun_elevation > config.max_sun_elevation, HeadingStatus.SUN_TOO_HIGH,
                      np.where(sun_elevation < config.min_sun_elevation, HeadingStatus.SUN_TOO_LOW,
                               np.where(chi2 > _chi2_limit(config.consistency_significance),
                                        HeadingStatus.INCONSISTENT, HeadingStatus.OK)))
    return Heading(status=status, yaw=np.where(status == HeadingStatus.OK, yaw, np.nan),
                   yaw_variance=yaw_variance, covariance=covariance,
                   sun_elevation=sun_elevation, elevation_residual=residual,
                   elevation_residual_variance=residual_variance, consistency_chi2=chi2)
