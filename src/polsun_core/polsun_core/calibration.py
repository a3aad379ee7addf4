"""Calibrated sensor model: the forward model of a real head, written once, and its inverse.

Per sensor i, as errors relative to the nominal :class:`HeadGeometry` (radians, relative gain, V):

* mount: azimuth δλ_i and elevation δθ_i, so the sensor frame is M(λ_i + δλ_i, θ_i + δθ_i) (seed
  eq. 10) and φ_i is the E-vector angle in that frame;
* roll ρ_i of the sensor about its own view axis: it sees φ' = φ − ρ;
* the first polarizer pair's offset δ_i and the second pair's actual angle α_i + δα_i;
* per channel c a gain g_c and an offset b_c on the log-amplifier output.

    U1 = (1 + g_1) · 0.5 log10((1 − d cos 2(φ' + δ)) / (1 + d cos 2(φ' + δ))) + b_1
    U2 = (1 + g_2) · 0.5 log10((1 − d cos 2(φ' + α + δα)) / (1 + d cos 2(φ' + α + δα))) + b_2

(seed eq. 2: a pair at angle β enters as cos 2(φ + β)). With all errors zero this is eq. 2
exactly, and the inverse is :func:`polsun_core.sensor_model.inverse` bit for bit.

What voltages can and cannot tell apart (tests in test/core/test_calibration.py):

* ρ_i, δ_i and δα_i enter only as δ − ρ and δα − ρ: a roll about the view axis shifts φ exactly
  like a common offset of both polarizer pairs. No data separate them; the field fit holds ρ_i
  at its prior unless the polarizer angles are fixed (from the lab).
* At θ_i = ±90° (a zenith sensor) M(λ, θ) is a rotation about the view axis: δλ_i is a roll.
  A tilt of such a sensor across its azimuth is not in this parametrisation (use θ = 89.x to
  have it).
* A per-channel polarizer efficiency (extinction) e_c would enter as (1 + g_c) F(e_c d cos 2·):
  to first order in d it is the gain again, separated only by the curvature of artanh. It is
  left out: at the skylight's d ≲ 0.6 the two are correlated beyond 0.99 (measured in the
  tests), so a fit would return the prior for one of them.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import NDArray

from polsun_core import information as info
from polsun_core import sensor_model as sm
from polsun_core.geometry import mount_matrix, wrap_half_turn
from polsun_core.head import HeadGeometry
from polsun_core.sky import SkyModel

FloatArray = NDArray[np.float64]

PER_SENSOR = ("mount_azimuth", "mount_elevation", "roll", "polarizer_offset", "unit_angle")
"""Per-sensor angle errors (rad), in the order of :meth:`SensorErrors.as_matrix`."""
PER_CHANNEL = ("gain", "offset")
"""Per-channel errors, (n, 2): relative gain and offset (V) of U1 and U2."""
KINDS = (*PER_SENSOR, "gain_u1", "gain_u2", "offset_u1", "offset_u2")
"""The columns of :meth:`SensorErrors.as_matrix`."""


@dataclass(frozen=True)
class SensorErrors:
    """A head's calibration as errors from its nominal geometry; arrays of n sensors (n, 2 per
    channel). Zero everywhere (:meth:`zeros`) is the ideal head."""

    mount_azimuth: FloatArray
    mount_elevation: FloatArray
    roll: FloatArray
    polarizer_offset: FloatArray
    unit_angle: FloatArray
    """δα_i: the second pair's actual angle minus the nominal α_i."""
    gain: FloatArray
    offset: FloatArray

    def __post_init__(self) -> None:
        n = np.size(self.mount_azimuth)
        for f in fields(self):
            value = np.array(getattr(self, f.name), dtype=float)
            shape = (n, 2) if f.name in PER_CHANNEL else (n,)
            if value.shape != shape or not np.all(np.isfinite(value)):
                raise ValueError(f"{f.name}: expected finite values of shape {shape}, got {value.shape}")
            value.setflags(write=False)
            object.__setattr__(self, f.name, value)

    @classmethod
    def zeros(cls, n: int) -> SensorErrors:
        return cls.from_matrix(np.zeros((n, len(KINDS))))

    @classmethod
    def from_matrix(cls, matrix: FloatArray) -> SensorErrors:
        """From an (n, 9) array with the columns of :data:`KINDS`."""
        m = np.asarray(matrix, dtype=float)
        return cls(m[:, 0], m[:, 1], m[:, 2], m[:, 3], m[:, 4], m[:, 5:7], m[:, 7:9])

    def as_matrix(self) -> FloatArray:
        """(n, 9) array with the columns of :data:`KINDS`."""
        return np.column_stack([*(getattr(self, name) for name in PER_SENSOR), self.gain, self.offset])

    @property
    def size(self) -> int:
        return int(np.size(self.mount_azimuth))

    def is_ideal(self) -> bool:
        return not np.any(self.as_matrix())


def sensor_frames(geometry: HeadGeometry, errors: SensorErrors) -> FloatArray:
    """Head → sensor matrices (n, 3, 3) of the mounts as built: M(λ + δλ, θ + δθ)."""
    if errors.is_ideal():
        return np.asarray(geometry.rows)
    return mount_matrix(geometry.mount_azimuth + errors.mount_azimuth,
                        geometry.mount_elevation + errors.mount_elevation)


def sensor_polarization(sky: SkyModel, sun_enu: FloatArray, rotation: FloatArray,
                        frames: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Sky → (φ (K, n) in each sensor frame, d (K, n)) for K cycles.

    sun_enu (K, 3); rotation (K, 3, 3) head → ENU; frames (n, 3, 3) head → sensor (their third
    rows are the views). The sky is evaluated in ENU, where its zenith is +z.
    """
    views_enu = np.einsum("kij,nj->kni", rotation, frames[:, 2, :])
    degree, e_enu = sky.polarization(sun_enu[:, None, :], views_enu, (0.0, 0.0, 1.0))
    e_head = np.einsum("kji,knj->kni", rotation, e_enu)
    e_sensor = np.einsum("nij,knj->kni", frames, e_head)
    # u_A = (−sin φ, cos φ, 0)
    phi = wrap_half_turn(np.arctan2(-e_sensor[..., 0], e_sensor[..., 1]))
    return phi, np.asarray(degree, dtype=float)


def forward(phi: FloatArray, degree: FloatArray, geometry: HeadGeometry,
            errors: SensorErrors) -> tuple[FloatArray, FloatArray]:
    """Noise-free voltages (U1, U2) (..., n) for φ (in the frames of :func:`sensor_frames`) and d."""
    phi = np.asarray(phi, dtype=float)
    # pair 1 sees φ' + δ; pair 2 is at (α + δα − δ) from pair 1, which is eq. 2's unit angle
    u1, u2 = sm.forward(phi - errors.roll + errors.polarizer_offset, degree,
                        geometry.unit_angle + errors.unit_angle - errors.polarizer_offset)
    return ((1.0 + errors.gain[:, 0]) * u1 + errors.offset[:, 0],
            (1.0 + errors.gain[:, 1]) * u2 + errors.offset[:, 1])


def inverse(u1: FloatArray, u2: FloatArray, geometry: HeadGeometry,
            errors: SensorErrors) -> sm.Inversion:
    """Measured voltages (..., n) → (φ in the sensor frames, d, reason), the inverse of :func:`forward`.

    The rails apply to the measured voltages; the rest of the gating is the ideal inversion's.
    """
    u1 = np.asarray(u1, dtype=float)
    u2 = np.asarray(u2, dtype=float)
    if errors.is_ideal():
        return sm.inverse(u1, u2, geometry.unit_angle)
    ideal = sm.inverse((u1 - errors.offset[:, 0]) / (1.0 + errors.gain[:, 0]),
                       (u2 - errors.offset[:, 1]) / (1.0 + errors.gain[:, 1]),
                       geometry.unit_angle + errors.unit_angle - errors.polarizer_offset)
    with np.errstate(invalid="ignore"):
        railed = (np.abs(u1) >= sm.RAIL_VOLTAGE) | (np.abs(u2) >= sm.RAIL_VOLTAGE)
    # a channel below the rail that the correction lifts past it is beyond the model: invalid
    reason = np.where(railed & np.isfinite(u1) & np.isfinite(u2), sm.REASON_SATURATED,
                      np.where(ideal.reason == sm.REASON_SATURATED, sm.REASON_INVALID_VOLTAGE,
                               ideal.reason))
    phi = wrap_half_turn(ideal.phi - errors.polarizer_offset + errors.roll)
    bad = reason != sm.REASON_NONE
    return sm.Inversion(np.where(bad, np.nan, phi), np.where(bad, np.nan, ideal.degree),
                        reason.astype(np.int64))


def draw_errors(rng: np.random.Generator, n: int, *, mount_stddev: float = 0.0,
                roll_stddev: float = 0.0, polarizer_offset_stddev: float = 0.0,
                unit_angle_stddev: float = 0.0, gain_stddev: float = 0.0,
                offset_stddev: float = 0.0) -> SensorErrors:
    """Gaussian errors (rad, relative, V) in this parametrisation; a fixed number of draws per
    kind, in the order polarizer offset, gain, offset, mounts, roll, unit angle."""
    polarizer = rng.standard_normal(n) * polarizer_offset_stddev
    gain = rng.standard_normal((n, 2)) * gain_stddev
    offset = rng.standard_normal((n, 2)) * offset_stddev
    mounts = rng.standard_normal((n, 2)) * mount_stddev
    roll = rng.standard_normal(n) * roll_stddev
    alpha = rng.standard_normal(n) * unit_angle_stddev
    return SensorErrors(mounts[:, 0], mounts[:, 1], roll, polarizer, alpha, gain, offset)


def phi_variance(u1: FloatArray, u2: FloatArray, geometry: HeadGeometry, errors: SensorErrors,
                 voltage_stddev: FloatArray) -> FloatArray:
    """Variance of the calibrated φ from channel noise σ_U on the measured voltages (..., n)."""
    g1, g2 = 1.0 + errors.gain[:, 0], 1.0 + errors.gain[:, 1]
    j1, j2 = sm.phi_jacobian((np.asarray(u1) - errors.offset[:, 0]) / g1,
                             (np.asarray(u2) - errors.offset[:, 1]) / g2,
                             geometry.unit_angle + errors.unit_angle - errors.polarizer_offset)
    return np.asarray(voltage_stddev) ** 2 * ((j1 / g1) ** 2 + (j2 / g2) ** 2)


def mount_rows(geometry: HeadGeometry, errors: SensorErrors) -> FloatArray:
    """(5, n, 3): rows a, b of M(λ, θ) as built and da/dλ, db/dλ, da/dθ, for
    :func:`angle_sensitivity` (constant for a calibration: compute once)."""
    lam = geometry.mount_azimuth + errors.mount_azimuth
    th = geometry.mount_elevation + errors.mount_elevation
    frames = mount_matrix(lam, th)
    sl, cl, st, ct = np.sin(lam), np.cos(lam), np.sin(th), np.cos(th)
    zero = np.zeros_like(lam)
    return np.stack([frames[:, 0, :], frames[:, 1, :], np.stack([-st * sl, st * cl, zero], axis=-1),
                     np.stack([-cl, -sl, zero], axis=-1), np.stack([ct * cl, ct * sl, st], axis=-1)])


def angle_sensitivity(u1: FloatArray, u2: FloatArray, sun_head: FloatArray, geometry: HeadGeometry,
                      errors: SensorErrors, mount: FloatArray | None = None) -> FloatArray:
    """d(φ residual)/d(calibration parameter) (..., n, 9) in :data:`KINDS` order.

    The residual is the calibrated φ of the voltages minus the φ a sun `sun_head` (..., 3) gives
    in the mounts: an error e in the calibration moves it by this times e. `mount`: the
    calibration's :func:`mount_rows`, if at hand.
    """
    cu1 = (np.asarray(u1, dtype=float) - errors.offset[:, 0]) / (1.0 + errors.gain[:, 0])
    cu2 = (np.asarray(u2, dtype=float) - errors.offset[:, 1]) / (1.0 + errors.gain[:, 1])
    alpha = geometry.unit_angle + errors.unit_angle - errors.polarizer_offset
    j1, j2 = sm.phi_jacobian(cu1, cu2, alpha)
    # the ideal inversion's ψ = atan2(Y, X)/2, X = c1, Y = (c1 cos 2α − c2)/sin 2α, against α
    c1, c2 = -np.tanh(cu1 * sm.LN10), -np.tanh(cu2 * sm.LN10)
    s2a, c2a = np.sin(2.0 * alpha), np.cos(2.0 * alpha)
    y = (c1 * c2a - c2) / s2a
    dpsi_dalpha = -c1 * (c1 - c2 * c2a) / (s2a**2 * (c1**2 + y**2))
    # the prediction atan2(b·s, a·s), and its derivatives through a and b
    rows = mount_rows(geometry, errors) if mount is None else mount
    p, q, a_lam, b_lam, a_th = np.moveaxis(np.einsum("rnj,...j->...rn", rows, sun_head), -2, 0)
    rho2 = np.maximum(p * p + q * q, 1e-300)
    dpred_dlam = (p * b_lam - q * a_lam) / rho2
    dpred_dth = -q * a_th / rho2
    g1, g2 = 1.0 + errors.gain[:, 0], 1.0 + errors.gain[:, 1]
    columns = np.broadcast_arrays(-dpred_dlam, -dpred_dth, np.ones_like(alpha), -1.0 - dpsi_dalpha,
                                  dpsi_dalpha, -j1 * cu1 / g1, -j2 * cu2 / g2, -j1 / g1, -j2 / g2)
    return np.stack(columns, axis=-1)


def angle_covariance(sensitivity: FloatArray, covariance: FloatArray) -> FloatArray:
    """Covariance (..., n, n) of the φ residuals from the calibration's own (9n × 9n)
    covariance: per-sensor variances and the correlations of shared parameters."""
    sens = np.asarray(sensitivity, dtype=float)
    n, k = sens.shape[-2:]
    blocks = np.asarray(covariance, dtype=float).reshape(n, k, n, k)
    return np.asarray(np.einsum("...ia,iajb,...jb->...ij", sens, blocks, sens))


def sun_covariance(jac: FloatArray, weight: FloatArray, basis: FloatArray,
                   angle_cov: FloatArray) -> FloatArray:
    """What φ residual errors of covariance `angle_cov` (..., n, n) do to a weighted least-squares
    sun: B F⁻¹ Jᵀ W C W J F⁻¹ Bᵀ (..., 3, 3), with J (..., n, 2), W = diag(weight) and basis B
    (..., 3, 2) of :func:`polsun_core.information.residuals` at the solution."""
    with np.errstate(invalid="ignore"):  # a singular F (no solution) gives NaN, as its estimate
        gain = info.inverse_2x2(info.fisher_information(jac, weight)) @ (
            np.swapaxes(jac, -1, -2) * np.asarray(weight)[..., None, :])
        tangent = gain @ angle_cov @ np.swapaxes(gain, -1, -2)
    return np.asarray(basis @ tangent @ np.swapaxes(basis, -1, -2))
