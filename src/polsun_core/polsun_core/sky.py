"""Clear-sky polarization: degree of polarization d and E-vector for a sun and view directions.

Two models, selected by name from :data:`SKY_MODELS`:

* ``rayleigh`` — single scattering, seed eq. (1).
* ``berry`` — Berry, Dennis & Lee (2004), "Polarization singularities in the clear sky",
  New J. Phys. 6, 162: multiple scattering splits the sun's and antisun's index-1
  singularities into two pairs of neutral points (Babinet/Brewster, Arago/fourth point).

Vectors are unit 3-vectors in any one right-handed frame; ``views`` has shape (..., 3) and
``sun`` broadcasts against it, so one call evaluates many cycles, each with its own sun.
The Berry model needs the local vertical (``zenith``, default +z as in ENU) because its
neutral points lie on the solar *vertical* (meridian). E-vectors are axial: their sign is
arbitrary, and where d = 0 (at the sun, the antisun or a neutral point) so is the direction.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike

from polsun_core.geometry import wrap_half_turn

_ZENITH = (0.0, 0.0, 1.0)


class SkyModel(Protocol):
    """What the head simulator and the estimator's sky fit need from a sky model."""

    @property
    def max_degree_of_polarization(self) -> float: ...

    def polarization(self, sun: ArrayLike, views: ArrayLike,
                     zenith: ArrayLike = _ZENITH) -> tuple[np.ndarray, np.ndarray]:
        """(degree (...,), unit E-vector (..., 3) perpendicular to each view)."""
        ...


def _validate_max_degree(value: float) -> None:
    if not 0.0 < value <= 1.0:
        raise ValueError(f"max_degree_of_polarization must be in (0, 1], got {value}")


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _perpendicular(views: np.ndarray, candidate: np.ndarray) -> np.ndarray:
    """Unit `candidate` projected perpendicular to `views`; where that vanishes, any unit
    perpendicular (the E-vector is undefined there and d = 0)."""
    e = candidate - np.sum(candidate * views, axis=-1, keepdims=True) * views
    norm = np.linalg.norm(e, axis=-1, keepdims=True)
    # the axis least aligned with the view always gives a non-zero cross product
    axis = np.eye(3)[np.argmin(np.abs(views), axis=-1)]
    fallback = _unit(np.cross(views, axis))
    return np.where(norm > 1e-12, e / np.where(norm > 0.0, norm, 1.0), fallback)


def rayleigh_degree(cos_angle: ArrayLike) -> np.ndarray:
    """Seed eq. (1) with d_max = 1: (1 − cos²γ)/(1 + cos²γ), γ the angle sun–view."""
    cos_sq = np.clip(np.asarray(cos_angle, dtype=float), -1.0, 1.0) ** 2
    return (1.0 - cos_sq) / (1.0 + cos_sq)


@dataclass(frozen=True)
class RayleighSky:
    """Single scattering, seed eq. (1): d = d_max (1 − cos²γ)/(1 + cos²γ), γ = ∠(sun, view);
    the E-vector is normal to the scattering plane, ∝ sun × view."""

    max_degree_of_polarization: float = 1.0

    def __post_init__(self) -> None:
        _validate_max_degree(self.max_degree_of_polarization)

    def polarization(self, sun: ArrayLike, views: ArrayLike,
                     zenith: ArrayLike = _ZENITH) -> tuple[np.ndarray, np.ndarray]:
        """``zenith`` is unused: single scattering depends on the sun only."""
        sun = _unit(np.asarray(sun, dtype=float))
        views = _unit(np.asarray(views, dtype=float))
        degree = self.max_degree_of_polarization * rayleigh_degree(np.sum(views * sun, axis=-1))
        return degree, _perpendicular(views, np.cross(np.broadcast_to(sun, views.shape), views))


@dataclass(frozen=True)
class BerrySky:
    """Berry, Dennis & Lee (2004), New J. Phys. 6, 162, eqs. for w(ζ).

    Sky directions map to the complex plane by stereographic projection from the nadir,
    ζ = tan(θ/2) e^{iϕ} (θ zenith angle, ϕ azimuth; the real axis is the sun's azimuth).
    The neutral points lie on the solar meridian: Babinet ζ_B at zenith angle θ_S − δ (above
    the sun), Brewster ζ_Br at θ_S + δ (below), and their antipodes −1/ζ* (Arago δ above the
    antisun, the fourth point δ below it). The polarization is the complex field

        w(ζ) = −4 g_B(ζ) g_Br(ζ),
        g_p(ζ) = (ζ − ζ_p)(1 + ζ_p* ζ) / ((1 + |ζ_p|²)(1 + |ζ|²)),

    i.e. BDL's −4 (ζ−ζ_B)(ζ−ζ_Br)(ζ+1/ζ_B*)(ζ+1/ζ_Br*) / ((1+|ζ|²)² |ζ_B+1/ζ_B*| |ζ_Br+1/ζ_Br*|)
    with each antipodal pair's constant phase e^{i arg ζ_p} removed (it is 1 in BDL's
    configuration; removing it keeps the pattern continuous when the Babinet point crosses
    the zenith, at sun elevations above 90° − δ, and makes w rotate as a spin-2 field).
    The E-vector makes the angle ½ arg w with the real axis of the (conformal) ζ-plane, and
    |w| = sin γ_B sin γ_Br (angles to the two neutral points near the sun). The degree uses
    the Rayleigh-consistent normalisation d = d_max |w| / (2 − |w|): for δ = 0, |w| = sin²γ
    and this is exactly seed eq. (1) (BDL's extra horizon depolarisation is not modelled).
    Cross-checked against the OpenSky implementation (github ALGSS/OpenSky,
    Matlab_version/Simu_Berry.m), which uses the same w and d for skies below 90° − δ.

    ``neutral_point_distance_deg`` is δ, the angular distance of each neutral point from the
    sun (Babinet, Brewster) or the antisun (Arago, fourth point); observed values are ~15–20°.
    """

    max_degree_of_polarization: float = 1.0
    neutral_point_distance_deg: float = 20.0

    def __post_init__(self) -> None:
        _validate_max_degree(self.max_degree_of_polarization)
        if not 0.0 <= self.neutral_point_distance_deg < 90.0:
            raise ValueError(
                "neutral_point_distance_deg must be in [0, 90), got "
                f"{self.neutral_point_distance_deg}")

    def neutral_points(self, sun: ArrayLike, zenith: ArrayLike = _ZENITH) -> dict[str, np.ndarray]:
        """Unit directions of the Babinet, Brewster, Arago and fourth neutral points."""
        ex, _ey, ez, theta_sun = self._sky_frame(sun, zenith)
        delta = np.radians(self.neutral_point_distance_deg)

        def on_meridian(theta: np.ndarray) -> np.ndarray:
            return np.sin(theta)[..., None] * ex + np.cos(theta)[..., None] * ez

        babinet, brewster = on_meridian(theta_sun - delta), on_meridian(theta_sun + delta)
        return {"babinet": babinet, "brewster": brewster, "arago": -brewster,
                "fourth": -babinet}

    def polarization(self, sun: ArrayLike, views: ArrayLike,
                     zenith: ArrayLike = _ZENITH) -> tuple[np.ndarray, np.ndarray]:
        ex, ey, ez, theta_sun = self._sky_frame(sun, zenith)
        views = _unit(np.asarray(views, dtype=float))
        basis = np.stack(np.broadcast_arrays(ex, ey, ez), axis=-2)  # rows: sky-frame axes
        local = np.einsum("...ij,...j->...i", basis, views)
        # The pattern is antipodally symmetric (|w| and the line field both are, since the
        # neutral points come in antipodal pairs), so evaluate the lower hemisphere at the
        # antipode: this keeps ζ finite (the projection is singular at the nadir).
        local = np.where(local[..., 2:3] < 0.0, -local, local)
        x, y, z = local[..., 0], local[..., 1], local[..., 2]
        zeta = (x + 1j * y) / (1.0 + z)
        delta = np.radians(self.neutral_point_distance_deg)
        w = -4.0 * self._pair(zeta, np.tan((theta_sun - delta) / 2.0)) * self._pair(
            zeta, np.tan((theta_sun + delta) / 2.0))
        modulus = np.minimum(np.abs(w), 1.0)
        degree = self.max_degree_of_polarization * modulus / (2.0 - modulus)
        # Direction ½ arg w in the ζ-plane, carried to the sphere by the Jacobian of the
        # inverse projection (conformal: the two columns are orthogonal, equal length 1+|ζ|²).
        chi = 0.5 * np.angle(w)
        c, s = np.cos(chi), np.sin(chi)
        a, b = zeta.real, zeta.imag
        r2 = a * a + b * b
        tangent = np.stack([c * (1 + r2 - 2 * a * a) - s * 2 * a * b,
                            -c * 2 * a * b + s * (1 + r2 - 2 * b * b),
                            -2 * (c * a + s * b)], axis=-1) / (1.0 + r2)[..., None]
        # back to the input frame; the projection onto the view only removes rounding
        return degree, _perpendicular(views, np.einsum("...i,...ij->...j", tangent, basis))

    @staticmethod
    def _pair(zeta: np.ndarray, zeta_p: float) -> np.ndarray:
        """g_p: the factor of an antipodal pair of neutral points (ζ_p, −1/ζ_p*); ζ_p real."""
        return (zeta - zeta_p) * (1.0 + zeta_p * zeta) / ((1.0 + zeta_p**2) * (1.0 + np.abs(zeta) ** 2))

    @staticmethod
    def _sky_frame(sun: ArrayLike, zenith: ArrayLike
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Axes (x towards the sun's azimuth, y, z = zenith), each (..., 3), and the sun's
        zenith angle (...,), for suns of shape (..., 3)."""
        sun = _unit(np.asarray(sun, dtype=float))
        ez = np.broadcast_to(_unit(np.asarray(zenith, dtype=float)), sun.shape)
        horizontal = sun - np.sum(sun * ez, axis=-1, keepdims=True) * ez
        # sun at the zenith or nadir: its azimuth, hence the meridian, is arbitrary
        vertical = np.linalg.norm(horizontal, axis=-1, keepdims=True) < 1e-12
        horizontal = np.where(vertical, _perpendicular(ez, np.array([1.0, 0.0, 0.0])),
                              horizontal)
        ex = _unit(horizontal)
        ey = np.cross(ez, ex)
        theta_sun = np.arctan2(np.sum(sun * ex, axis=-1), np.sum(sun * ez, axis=-1))
        return ex, ey, ez, theta_sun


SKY_MODELS: dict[str, type] = {"rayleigh": RayleighSky, "berry": BerrySky}

ANGLE_STEP = 1e-5
"""rad, step of the central differences in :func:`angle_jacobian` and
:func:`angle_neutral_point_derivative`: truncation ~ step² φ‴ and rounding ~ 1e-16 / step are
both ~1e-10 of a unit derivative; near a neutral point, where φ turns fast, d is ~0 and so is
the sensor's weight."""

Zenith = np.ndarray | tuple[float, float, float]


def _rows_project(rows: np.ndarray, v: np.ndarray) -> np.ndarray:
    """rows . v per sensor: rows (n, 3) shared or (..., n, 3); v (..., n, 3)."""
    return np.sum(rows * v, axis=-1)


def predicted_angles(model: SkyModel, sun: np.ndarray, a: np.ndarray, b: np.ndarray,
                     zenith: Zenith = _ZENITH) -> tuple[np.ndarray, np.ndarray]:
    """The polarization angle φ (..., n) and degree d (..., n) that sensors with rows a = x_A,
    b = y_A (head frame, (n, 3) or (..., n, 3)) see under `model` for suns (..., 3).

    The view is z_A = a × b; the model's E-vector e there is u_A = (−sin φ, cos φ, 0) of seed
    eq. 12, so φ = atan2(−e·a, e·b), wrapped to (−π/2, π/2] (e is axial). ``zenith`` is the
    local vertical in the same frame, (3,) or one per sun (..., 3) (the Berry model's neutral
    points are on the solar meridian). The simulator goes through the same ``model.polarization``.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    views = np.cross(a, b)
    sun = np.asarray(sun, dtype=float)[..., None, :]
    views = np.broadcast_to(views, np.broadcast_shapes(views.shape, sun.shape))
    zenith = np.asarray(zenith, dtype=float)
    if zenith.ndim > 1:  # one vertical per sun: shared by that sun's sensors
        zenith = zenith[..., None, :]
    degree, e = model.polarization(sun, views, zenith)
    return wrap_half_turn(np.arctan2(-_rows_project(a, e), _rows_project(b, e))), degree


def angle_jacobian(model: SkyModel, sun: np.ndarray, a: np.ndarray, b: np.ndarray,
                   basis: np.ndarray, zenith: Zenith = _ZENITH
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """φ (..., n), d (..., n) and dφ/dt (..., n, 2) on the tangent plane of the sun with basis
    B (..., 3, 2), by central differences along B's columns (:data:`ANGLE_STEP`).

    The five suns go through the model in one call. For ``RayleighSky`` the analytic
    Jacobian of polsun_core.information.residuals agrees to ~1e-9 (tested).
    """
    sun = np.asarray(sun, dtype=float)
    h = ANGLE_STEP
    steps = np.stack([sun, sun + h * basis[..., 0], sun - h * basis[..., 0],
                      sun + h * basis[..., 1], sun - h * basis[..., 1]])
    phi, degree = predicted_angles(model, steps, a, b, zenith)
    jac = np.stack([wrap_half_turn(phi[1] - phi[2]), wrap_half_turn(phi[3] - phi[4])], axis=-1)
    return phi[0], degree[0], jac / (2.0 * h)


def angle_neutral_point_derivative(model: BerrySky, sun: np.ndarray, a: np.ndarray, b: np.ndarray,
                                   zenith: Zenith = _ZENITH) -> np.ndarray:
    """dφ/dδ (..., n) per radian of the neutral-point distance δ, by central differences."""
    h = math.degrees(ANGLE_STEP)
    delta = model.neutral_point_distance_deg
    up = replace(model, neutral_point_distance_deg=delta + h)
    down = replace(model, neutral_point_distance_deg=max(delta - h, 0.0))
    span = math.radians(up.neutral_point_distance_deg - down.neutral_point_distance_deg)
    return wrap_half_turn(predicted_angles(up, sun, a, b, zenith)[0]
                          - predicted_angles(down, sun, a, b, zenith)[0]) / span


def make_sky_model(name: str, **params: float) -> SkyModel:
    """Sky model by name from :data:`SKY_MODELS` with its parameters."""
    try:
        cls = SKY_MODELS[name]
    except KeyError:
        raise ValueError(f"sky_model must be one of {sorted(SKY_MODELS)}, got {name!r}") from None
    return cls(**params)
