"""Polarization sensor model (seed eqs. 2-5): voltages <-> (phi, d), phi variance, validity.

One sensor has two log-amplifier channels behind polarizer pairs at (0 deg, 90 deg) and
(alpha, 90 deg + alpha):
    U1 = 0.5 log10((1 - d cos 2phi) / (1 + d cos 2phi))
    U2 = 0.5 log10((1 - d cos 2(phi + alpha)) / (1 + d cos 2(phi + alpha)))
Everything is vectorised with numpy broadcasting; angles are radians.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

RAIL_VOLTAGE = 2.0
"""Log-amplifier rail (V); a channel at or beyond +-RAIL_VOLTAGE is saturated."""

LN10 = float(np.log(10.0))

# Reason codes why a sensor is not used; index into REASON_NAMES.
REASON_NONE = 0
REASON_INVALID_VOLTAGE = 1
REASON_SATURATED = 2
REASON_LOW_DEGREE = 3
REASON_OUTLIER = 4
REASON_MISSING = 5
REASON_NAMES = ("", "invalid_voltage", "saturated", "low_degree", "outlier", "missing")


class Inversion(NamedTuple):
    """Result of `inverse`: phi and d are NaN wherever `reason` is not REASON_NONE."""

    phi: np.ndarray
    degree: np.ndarray
    reason: np.ndarray


def forward(phi: np.ndarray, degree: np.ndarray, unit_angle: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 2: voltages (U1, U2) for polarization angle phi, degree d and unit angle alpha."""
    c1 = np.asarray(degree) * np.cos(2.0 * np.asarray(phi))
    c2 = np.asarray(degree) * np.cos(2.0 * (np.asarray(phi) + np.asarray(unit_angle)))
    # 0.5 log10((1-c)/(1+c)) = -artanh(c) / ln10, which is exact where the ratio form loses digits.
    return -np.arctanh(c1) / LN10, -np.arctanh(c2) / LN10


def _cosines(u1: np.ndarray, u2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Invert each channel of eq. 2: c1 = d cos 2phi, c2 = d cos 2(phi + alpha)."""
    with np.errstate(over="ignore"):  # a voltage beyond any rail: tanh saturates, as it should
        return -np.tanh(np.asarray(u1) * LN10), -np.tanh(np.asarray(u2) * LN10)


def inverse(u1: np.ndarray, u2: np.ndarray, unit_angle: np.ndarray) -> Inversion:
    """Voltages -> (phi in (-pi/2, pi/2], d) with a reason code per element.

    Eq. 3 (arctan) knows phi only modulo 90 deg; here X = d cos 2phi and
    Y = d sin 2phi = (X cos 2alpha - c2) / sin 2alpha, so phi = atan2(Y, X) / 2 over the full range.
    """
    u1 = np.asarray(u1, dtype=float)
    u2 = np.asarray(u2, dtype=float)
    alpha = np.asarray(unit_angle, dtype=float)
    with np.errstate(invalid="ignore", over="ignore"):
        x, c2 = _cosines(u1, u2)
        y = (x * np.cos(2.0 * alpha) - c2) / np.sin(2.0 * alpha)
        degree = np.hypot(x, y)
        phi = 0.5 * np.arctan2(y, x)
        # atan2 returns -pi for Y = -0.0: keep the half-open range (-pi/2, pi/2].
        phi = np.where(phi <= -0.5 * np.pi, phi + np.pi, phi)
        finite = np.isfinite(u1) & np.isfinite(u2)
        saturated = finite & ((np.abs(u1) >= RAIL_VOLTAGE) | (np.abs(u2) >= RAIL_VOLTAGE))
        # d >= 1 cannot come out of eq. 2: the two channels disagree with any physical light.
        # A railed channel is clipped, so its d is meaningless: saturation wins over d >= 1.
        reason = np.where(
            ~finite, REASON_INVALID_VOLTAGE,
            np.where(saturated, REASON_SATURATED,
                     np.where(degree < 1.0, REASON_NONE, REASON_INVALID_VOLTAGE)),
        )
    bad = reason != REASON_NONE
    return Inversion(np.where(bad, np.nan, phi), np.where(bad, np.nan, degree), reason.astype(np.int64))


def phi_variance_eq5(phi: np.ndarray, degree: np.ndarray, unit_angle: np.ndarray,
                     voltage_stddev: np.ndarray) -> np.ndarray:
    """Seed eq. 5: E[dphi^2] for independent channel noise of stddev sigma_U (V)."""
    phi = np.asarray(phi)
    d = np.asarray(degree)
    alpha = np.asarray(unit_angle)
    c1sq = np.cos(2.0 * phi) ** 2
    c2sq = np.cos(2.0 * (phi + alpha)) ** 2
    scale = np.asarray(voltage_stddev) ** 2 * LN10**2 / (4.0 * d**2 * np.sin(2.0 * alpha) ** 2)
    return scale * (c1sq * (1.0 - d**2 * c2sq) ** 2 + c2sq * (1.0 - d**2 * c1sq) ** 2)


def phi_jacobian(u1: np.ndarray, u2: np.ndarray, unit_angle: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Exact partial derivatives (dphi/dU1, dphi/dU2) of the atan2 inverse at the measured voltages."""
    c1, c2 = _cosines(u1, u2)
    alpha = np.asarray(unit_angle)
    s2a = np.sin(2.0 * alpha)
    y = (c1 * np.cos(2.0 * alpha) - c2) / s2a
    dsq = c1**2 + y**2
    # phi = atan2(Y, X)/2 with X = c1, Y = (c1 cos2a - c2)/sin2a, dc/dU = -ln10 (1 - c^2):
    # X dY - Y dX reduces to (c2 dc1 - c1 dc2) / sin 2alpha.
    dc1 = -LN10 * (1.0 - c1**2)
    dc2 = -LN10 * (1.0 - c2**2)
    return 0.5 * c2 * dc1 / (s2a * dsq), -0.5 * c1 * dc2 / (s2a * dsq)


def phi_variance(u1: np.ndarray, u2: np.ndarray, unit_angle: np.ndarray,
                 voltage_stddev: np.ndarray) -> np.ndarray:
    """Variance of phi from the exact Jacobian, for independent channels of stddev sigma_U (V)."""
    j1, j2 = phi_jacobian(u1, u2, unit_angle)
    return np.asarray(voltage_stddev) ** 2 * (j1**2 + j2**2)


def degree_variance(u1: np.ndarray, u2: np.ndarray, unit_angle: np.ndarray,
                    voltage_stddev: np.ndarray) -> np.ndarray:
    """Variance of d from the exact Jacobian of d = hypot(X, Y) (as `phi_variance` for phi)."""
    c1, c2 = _cosines(u1, u2)
    alpha = np.asarray(unit_angle)
    s2a = np.sin(2.0 * alpha)
    y = (c1 * np.cos(2.0 * alpha) - c2) / s2a
    d = np.hypot(c1, y)
    # dd = (X dX + Y dY) / d with dX = dc1, dY = (dc1 cos 2alpha - dc2) / sin 2alpha.
    dc1 = -LN10 * (1.0 - c1**2)
    dc2 = -LN10 * (1.0 - c2**2)
    j1 = (c1 + y * np.cos(2.0 * alpha) / s2a) * dc1 / d
    j2 = -y * dc2 / (s2a * d)
    return np.asarray(voltage_stddev) ** 2 * (j1**2 + j2**2)
