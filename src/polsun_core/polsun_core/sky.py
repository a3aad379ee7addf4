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

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike

_ZENITH = (0.0, 0.0, 1.0)


class SkyModel(Protocol):
    """What the head simulator needs from a sky model."""

    @property
    def max_degree_of_polarization(self) -> float: ...  # read-only: the models are frozen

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
        cos_sq = np.clip(np.sum(views * sun, axis=-1), -1.0, 1.0) ** 2
        degree = self.max_degree_of_polarization * (1.0 - cos_sq) / (1.0 + cos_sq)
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


def make_sky_model(name: str, **params: float) -> SkyModel:
    """Sky model by name from :data:`SKY_MODELS` with its parameters."""
    try:
        cls = SKY_MODELS[name]
    except KeyError:
        raise ValueError(f"sky_model must be one of {sorted(SKY_MODELS)}, got {name!r}") from None
    return cls(**params)
