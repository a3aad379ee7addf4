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
from dataclasses import dataclass
from typing import NamedTuple, Protocol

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

Zenith = np.ndarray | tuple[float, float, float]

TINY = 1e-300
"""Floor of what the Berry Jacobian divides by at its singular points (:func:`berry_angles`), as
information.residuals floors a sensor's distance from the sun."""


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


class BerryViews(NamedTuple):
    """What the Berry field needs of sensors' views and the local vertical, whatever the sun
    (:func:`berry_views`). Per-sensor fields (n, 1) for rows and vertical shared by every sun,
    else (n, M) for M suns (sensors first: berry_angles takes them one at a time)."""

    zeta: np.ndarray
    """ζ of each view (of its antipode below the horizon) in the vertical's fixed frame."""
    zeta_conj: np.ndarray
    sign: np.ndarray
    """+1, or −1 where the antipode was taken: there the angle turns the other way."""
    psi: np.ndarray
    """φ of the ζ-plane's real axis carried to the view, as the sensor measures φ."""
    factor: np.ndarray
    """−½ sign (1 + |ζ|²), the Jacobian's factor."""
    gain: np.ndarray
    """4 / (1 + |ζ|²)², the modulus' factor."""
    axes: np.ndarray
    """ex, ey, ez of the fixed frame: (3, 3), or (M, 3, 3) with one vertical per sun."""

    def cycles(self, index: np.ndarray | slice) -> BerryViews:
        """These views for the suns `index` of M (all of them when shared)."""
        if self.axes.ndim == 2 and self.zeta.shape[1] == 1:
            return self
        return BerryViews(self.zeta[:, index], self.zeta_conj[:, index], self.sign[:, index],
                          self.psi[:, index], self.factor[:, index], self.gain[:, index],
                          self.axes[index] if self.axes.ndim == 3 else self.axes)


def berry_views(a: np.ndarray, b: np.ndarray, zenith: Zenith = _ZENITH) -> BerryViews:
    """The sun-independent half of :func:`berry_angles` for sensor rows a = x_A, b = y_A
    ((n, 3), or (..., n, 3) for as many suns) and the local vertical ((3,), or (..., 3)).

    The fixed frame: ez the vertical, ex the head's x made horizontal (as BerrySky takes for
    a sun at the zenith), ey = ez × ex. A view's ζ = (x + iy)/(1 + z) there. The inverse
    projection is conformal and keeps the orientation, so the E-vector at angle χ from the
    image U = ∂P/∂Re ζ of the real axis (counter-clockwise about the outward normal) has
    φ = ψ + χ, ψ = atan2(−U·a, U·b); at an antipode (normal −view) φ = ψ − χ.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    ez = _unit(np.asarray(zenith, dtype=float))
    lead = np.broadcast_shapes(a.shape[:-2], ez.shape[:-1])
    n = a.shape[-2]
    if lead:
        a = np.broadcast_to(a, (*lead, n, 3)).reshape(-1, n, 3)
        b = np.broadcast_to(b, (*lead, n, 3)).reshape(-1, n, 3)
        ez = np.broadcast_to(ez, (*lead, 3)).reshape(-1, 3)
    ex = _perpendicular(ez, np.array([1.0, 0.0, 0.0]))
    axes = np.stack([ex, np.cross(ez, ex), ez], axis=-2)
    views = np.cross(a, b)
    local = np.einsum("...ij,...nj->...in", axes, views)  # (3, n) or (M, 3, n)
    sign = np.where(local[..., 2, :] < 0.0, -1.0, 1.0)  # antipodal symmetry (BerrySky.polarization)
    x, y, z = (sign * local[..., k, :] for k in range(3))
    re, im = x / (1.0 + z), y / (1.0 + z)
    r2 = re * re + im * im
    u = np.einsum("...n,...i->...ni", 1.0 + r2 - 2.0 * re * re, axes[..., 0, :]) \
        - np.einsum("...n,...i->...ni", 2.0 * re * im, axes[..., 1, :]) \
        - np.einsum("...n,...i->...ni", 2.0 * re, axes[..., 2, :])
    psi = np.arctan2(-np.sum(u * a, axis=-1), np.sum(u * b, axis=-1))

    def sensors_first(v: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(v.T) if lead else v[:, None]
    scale = 1.0 + r2
    return BerryViews(sensors_first(re + 1j * im), sensors_first(re - 1j * im), sensors_first(sign),
                      sensors_first(psi), sensors_first(-0.5 * sign * scale),
                      sensors_first(4.0 / (scale * scale)), axes)


def berry_angles(views: BerryViews, sun: np.ndarray, basis: np.ndarray, delta: ArrayLike,
                 with_delta: bool = False
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """The Berry field at the sensors of `views` for suns (..., 3): φ (..., n) modulo π, |w|
    (..., n) (BerrySky's degree is d_max |w| / (2 − |w|)), the analytic Jacobian dφ/dt
    (..., n, 2) on the sun's tangent plane with basis B (..., 3, 2) and, with `with_delta`,
    dφ/dq (..., n) per rad², q = δ². δ (rad) is one value or one per sun (...,). With one
    vertical per sun, `views` must have been made for as many suns.

    In the vertical's fixed frame (berry_views) the neutral points are ζ_B = (ζ_S − T u)/(1 + Tτ)
    and ζ_Br = (ζ_S + T u)/(1 − Tτ): tan((θ_S ∓ δ)/2) e^{iα} written with the sun's own
    ζ_S = τ u (τ = tan(θ_S/2), u = e^{iα}) and T = tan(δ/2). The pattern is antipodally symmetric
    in the sun too (ζ_p ↦ −1/ζ_p* maps each pair of neutral points onto itself), so a sun below
    the horizon is taken at its antipode, which keeps τ ≤ 1 and Tτ < 1. Then
    arg w = π + Σ_p arg((ζ − ζ_p)(1 + ζ_p* ζ)), χ = ½ arg w, and the change of each pair's arg
    with ζ_p is −Im(dζ_p (1 + |ζ|²) / E_p), E_p = (ζ − ζ_p)(1 + ζ_p ζ*), so
    dφ = −½ sign (1 + |ζ|²) Im(Σ_p dζ_p / E_p). The sun moves ζ_S by (dH − ζ_S dh_z)/(1 + h_z)
    (H, h_z: its horizontal and vertical components), u by i u Im(u* dζ_S)/τ and τ by
    Re(u* dζ_S).

    Why q = δ² and not δ: swapping T for −T swaps the two points of each pair, so φ is even in
    δ and dφ/dδ vanishes at δ = 0, where a fit of δ could never move again. In T,
    dζ_B/dT = −c/(1 + Tτ)² and dζ_Br/dT = c/(1 − Tτ)² with c = u (1 + τ²), and since E is
    quadratic in ζ_p (E(ζ_S + Δ) = E_S + E'_S Δ − ζ* Δ², E' = |ζ|² − 1 − 2 ζ_p ζ*) the sum
    Σ_p (dζ_p/dT) / E_p is exactly 2T c (2τ E_S − c E'_S) / ((1 − T²τ²)² E_B E_Br): dφ/dq =
    −½ sign (1 + |ζ|²) Im of that times (1 + T²) / (4δ) (dT/dδ / 2δ), T / δ → ½ at δ = 0. So
    dφ/dq is finite at δ = 0, with no cancellation near it.

    Singular points, where the field's angle is undefined: a view at a neutral point, E_p = 0
    (|w| = 0, so the degree vanishes, and the Jacobian grows as 1/distance: the sky fit's
    curvature term takes the sensor's weight away near it); |E_p|² is floored at TINY, so at
    the point itself that pair adds nothing to a finite Jacobian, as information.residuals
    gives a view at the sun none. For δ > 0, the sun at the zenith, where the meridian is
    arbitrary: τ is floored at TINY in T/τ, the meridian taken along ex. δ = 0 (T = 0) is
    single scattering, smooth at the zenith, its singular point the view at the sun (E_p = 0).
    The Babinet point crossing the zenith (θ_S = δ, ζ_B = 0) is no singular point: the field
    and its derivatives are continuous there (tested).
    """
    sun = np.asarray(sun, dtype=float)
    lead = sun.shape[:-1]
    s = sun.reshape(-1, 3)
    s = s / np.sqrt(s[:, 0] * s[:, 0] + s[:, 1] * s[:, 1] + s[:, 2] * s[:, 2])[:, None]
    t = np.broadcast_to(np.asarray(basis, dtype=float), (*lead, 3, 2)).reshape(-1, 3, 2)
    axes = views.axes
    # the sun and the basis columns in the fixed frame (M, 3)
    if axes.ndim == 2:
        h, h0, h1 = s @ axes.T, t[:, :, 0] @ axes.T, t[:, :, 1] @ axes.T
    else:
        h, h0, h1 = (np.einsum("mji,mi->mj", axes, v) for v in (s, t[:, :, 0], t[:, :, 1]))
    # the antipode of a sun below the horizon: the same field, and φ(−s − h t) = φ(s + h t)
    kappa = np.where(h[:, 2] < 0.0, -1.0, 1.0)
    inv = 1.0 / (1.0 + kappa * h[:, 2])
    zs = kappa * inv * (h[:, 0] + 1j * h[:, 1])
    tau = np.abs(zs)
    u = np.where(tau > 0.0, zs / np.where(tau > 0.0, tau, 1.0), 1.0)
    big_t = np.broadcast_to(np.tan(0.5 * np.asarray(delta, dtype=float)), lead).reshape(-1)
    up, down = 1.0 + big_t * tau, 1.0 - big_t * tau
    z_b, z_br = (zs - big_t * u) / up, (zs + big_t * u) / down
    ratio = big_t / np.maximum(tau, TINY)
    u_conj = np.conj(u)

    def moved(hk: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """dζ_B, dζ_Br (M,) along the basis column whose fixed-frame components are hk."""
        d_zs = kappa * inv * (hk[:, 0] + 1j * hk[:, 1] - zs * hk[:, 2])
        turned = u_conj * d_zs
        t_du = 1j * u * (turned.imag * ratio)  # T du
        t_dtau = turned.real * big_t  # T dτ
        return (d_zs - t_du - z_b * t_dtau) / up, (d_zs + t_du + z_br * t_dtau) / down

    count, n = s.shape[0], views.zeta.shape[0]
    norm = (1.0 + (z_b * np.conj(z_b)).real) * (1.0 + (z_br * np.conj(z_br)).real)
    moved0, moved1 = moved(h0), moved(h1)
    split = None
    if with_delta:
        split = _split_terms(zs, u, tau, big_t,
                             np.broadcast_to(np.asarray(delta, dtype=float), lead).reshape(-1))
    phi, modulus, jac = np.empty((count, n)), np.empty((count, n)), np.empty((count, n, 2))
    d_delta = np.empty((count, n)) if with_delta else None
    # Sensors in groups whose (sensors, M) temporaries stay small (all at once for a small
    # cycle, one by one for a large batch, thousands of a camera's blocks in a few groups): big
    # fresh temporaries cost page faults, small calls numpy's overhead.
    step = max(1, BERRY_BULK_ELEMENTS // max(count, 1))
    for index in (slice(k, k + step) for k in range(0, n, step)):
        zeta, zc, sign, psi, factor, gain = (v[index] for v in views[:6])
        field = _field(zeta, zc, sign, psi, factor, gain, z_b, z_br, norm, moved0, moved1, split)
        for target, values in zip((phi, modulus, jac[..., 0], jac[..., 1], d_delta), field):
            if target is not None and values is not None:
                target[:, index] = values.T

    def out(v: np.ndarray) -> np.ndarray:
        return v.reshape(*lead, *v.shape[1:])
    return out(phi), out(modulus), out(jac), None if d_delta is None else out(d_delta)


BERRY_BULK_ELEMENTS = 4096
"""Sensors × suns that :func:`berry_angles` takes in one go."""


def _split_terms(zs: np.ndarray, u: np.ndarray, tau: np.ndarray, big_t: np.ndarray, delta: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What dφ/dq (`berry_angles`) needs of each sun (M,): ζ_S, c = u (1 + τ²) and
    K = c (1 + T²) T / (2δ (1 − T²τ²)²) (T / δ = ½ at δ = 0)."""
    c = u * (1.0 + tau * tau)
    with np.errstate(invalid="ignore", divide="ignore"):
        ratio = np.where(delta > 0.0, big_t / delta, 0.5)
    return zs, c, c * (ratio * 0.5 * (1.0 + big_t * big_t) / (1.0 - big_t * big_t * tau * tau) ** 2)


def _field(zeta: np.ndarray, zc: np.ndarray, sign: np.ndarray, psi: np.ndarray, factor: np.ndarray,
           gain: np.ndarray, z_b: np.ndarray, z_br: np.ndarray, norm: np.ndarray,
           moved0: tuple[np.ndarray, np.ndarray], moved1: tuple[np.ndarray, np.ndarray],
           split: tuple[np.ndarray, np.ndarray, np.ndarray] | None
           ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]:
    """`berry_angles` at views (BerryViews' first six fields: one sensor's, or every sensor's)
    for the suns' neutral points (M,): φ, |w|, the Jacobian's two columns and dφ/dq (without
    `split`, `_split_terms` of the suns: None)."""
    dist_b, dist_br = zeta - z_b, zeta - z_br
    pair_b, pair_br = 1.0 + z_b * zc, 1.0 + z_br * zc
    e_b, e_br = dist_b * pair_b, dist_br * pair_br
    # arg w = π + arg((ζ − ζ_B)(1 + ζ_B* ζ)(ζ − ζ_Br)(1 + ζ_Br* ζ)); 1 + ζ_p* ζ = (1 + ζ_p ζ*)*
    chi = 0.5 * np.angle(dist_b * dist_br * np.conj(pair_b * pair_br))
    abs_b, abs_br = np.abs(e_b), np.abs(e_br)
    # Im(d / E) = Im(d E*) / |E|²
    c_b = np.conj(e_b) * (factor / np.maximum(abs_b * abs_b, TINY))
    c_br = np.conj(e_br) * (factor / np.maximum(abs_br * abs_br, TINY))
    d_split = None
    if split is not None:
        zs, c, k = split
        # K (2τ E_S − c E'_S) × factor / (E_B E_Br), factor / E_B being c_b
        e_s = (zeta - zs) * (1.0 + zs * zc)
        slope = zeta * zc - 1.0 - 2.0 * zs * zc
        tau2 = 2.0 * np.abs(zs)
        d_split = np.imag(k * (tau2 * e_s - c * slope) * c_b * np.conj(e_br)
                          / np.maximum(abs_br * abs_br, TINY))
    return (psi + sign * (chi + 0.5 * math.pi), abs_b * abs_br * gain / norm,
            np.imag(moved0[0] * c_b + moved0[1] * c_br), np.imag(moved1[0] * c_b + moved1[1] * c_br),
            d_split)


def make_sky_model(name: str, **params: float) -> SkyModel:
    """Sky model by name from :data:`SKY_MODELS` with its parameters."""
    try:
        cls = SKY_MODELS[name]
    except KeyError:
        raise ValueError(f"sky_model must be one of {sorted(SKY_MODELS)}, got {name!r}") from None
    return cls(**params)
