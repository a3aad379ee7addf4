"""The sky fit of one small cycle in plain Python floats (sky_kernel.SkyKernel's fast path).

Why it exists: as for fast_cycle, the numpy array code of the sky fit (sky_fit.SkyFit.fit with
N = 1, and the Berry field of sky.berry_angles) spends nearly all its time in per-call overhead
on one cycle of a few sensors (several ms a cycle at 6 sensors, bench/sky_accuracy.py
--throughput). This module computes the same a second time on Python floats and complex
numbers: the Berry field, its analytic Jacobian and dφ/dδ (sky.berry_angles, whose docstring
has the formulas), the single-scattering one (information.residuals), the weights with their
curvature term, Gauss–Newton on the sphere under the model, the χ² outlier loop, the
covariance with δ's share and the inflation, the sign, and the window's update
(sky_window.NuisanceWindow, shared). The Rayleigh start is fast_cycle's.

The array code stays the reference: test/core/test_fast_sky.py compares both paths through
`SunEstimator` over random cycles. Every step mirrors the array code's formulas, in the same
order, so the two agree to rounding, but for the rare cycle whose Gauss–Newton step straddles
its tolerance (fast_cycle's caveat). A change to sky_fit, sky.berry_angles or the residuals
there must be made here too.

Vectors are 3-tuples; a cycle's measurements are lists (current sensors first, then the
window's older epochs, as sky_kernel orders them).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from math import atan2, isfinite, sqrt
from typing import NamedTuple

from polsun_core import fast_cycle as fc
from polsun_core import sensor_model as sm
from polsun_core.signs import elevation_from, ephemeris_log_odds, prior_log_odds
from polsun_core.sky import TINY
from polsun_core.sky_fit import (
    CLOUD_REFERENCE_DEGREE,
    CLOUD_ROUNDS,
    LOCATED_RCOND,
    MAX_PASSES,
    NEUTRAL_POINT_TOLERANCE,
    REFIT_STDDEVS,
    SkyFit,
)
from polsun_core.solvers import (
    ACCELERATE_COSINE2,
    ACCELERATE_MAX,
    ACCELERATE_RATIO,
    ML_MAX_ITERATIONS,
    ML_STEP_TOLERANCE,
    TRUST_GROW,
    TRUST_SHRINK,
)

Vec = tuple[float, float, float]

_HALF_PI = 0.5 * math.pi
_PAIRS = [(i, j) for i in range(3) for j in range(3)]
_LN10 = sm.LN10
_PI = math.pi
_INF = math.inf
_NAN = math.nan


class Views(NamedTuple):
    """sky.berry_views of one cycle's measurements: per measurement ζ, its conjugate, sign, ψ,
    −½ sign (1 + |ζ|²) and 4 / (1 + |ζ|²)²; the fixed frame's axes."""

    sensors: list[tuple[complex, complex, float, float, float, float]]
    ex: Vec
    ey: Vec
    ez: Vec


def cross(a: Vec, b: Vec) -> Vec:
    """a × b (np.cross)."""
    return (a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0])


def _dot(a: Sequence[float], b: Sequence[float]) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _unit(v: Vec) -> Vec:
    norm = sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    return (v[0] / norm, v[1] / norm, v[2] / norm)


def berry_views(a: Sequence[Vec], b: Sequence[Vec], zenith: Vec) -> Views:
    """sky.berry_views for one cycle: rows a, b of its measurements and the vertical (any length)."""
    ez = _unit(zenith)
    # sky._perpendicular(ez, x): x made horizontal, else the axis least aligned with ez
    c = ez[0]
    ex = (1.0 - c * ez[0], -c * ez[1], -c * ez[2])
    norm = sqrt(ex[0] * ex[0] + ex[1] * ex[1] + ex[2] * ex[2])
    if norm > 1e-12:
        ex = (ex[0] / norm, ex[1] / norm, ex[2] / norm)
    else:
        magnitudes = (abs(ez[0]), abs(ez[1]), abs(ez[2]))
        k = magnitudes.index(min(magnitudes))
        ex = _unit(cross(ez, (1.0 if k == 0 else 0.0, 1.0 if k == 1 else 0.0, 1.0 if k == 2 else 0.0)))
    ey = cross(ez, ex)
    sensors = []
    for ai, bi in zip(a, b):
        view = cross(ai, bi)
        x, y, z = _dot(ex, view), _dot(ey, view), _dot(ez, view)
        sign = -1.0 if z < 0.0 else 1.0
        x, y, z = sign * x, sign * y, sign * z
        re, im = x / (1.0 + z), y / (1.0 + z)
        r2 = re * re + im * im
        c0, c1, c2 = 1.0 + r2 - 2.0 * re * re, 2.0 * re * im, 2.0 * re
        u = (c0 * ex[0] - c1 * ey[0] - c2 * ez[0], c0 * ex[1] - c1 * ey[1] - c2 * ez[1],
             c0 * ex[2] - c1 * ey[2] - c2 * ez[2])
        scale = 1.0 + r2
        sensors.append((complex(re, im), complex(re, -im), sign, atan2(-_dot(u, ai), _dot(u, bi)),
                        -0.5 * sign * scale, 4.0 / (scale * scale)))
    return Views(sensors, ex, ey, ez)


# ----------------------------------------------------------------- the models at one sun
Linear = tuple[list[float], list[float], list[float], list[float], list[float] | None, tuple[Vec, Vec]]
"""A model at one sun: residuals, J columns j0 and j1, degrees (d_max 1), dφ/dδ (or None) per
measurement, and the tangent basis (e1, e2)."""


_Sun = tuple[tuple[Vec, Vec], complex, complex, complex, complex, complex, complex,
             tuple[complex, complex, complex], float]
"""sky.berry_angles' terms of one sun: the basis, the neutral points ζ_B and ζ_Br, their moves
along the two basis columns, `sky._split_terms` (ζ_S, c, K) and the pairs' normalisation
(1 + |ζ_B|²)(1 + |ζ_Br|²)."""


def _sun(views: Views, s: Vec, delta: float) -> _Sun:
    basis = fc.tangent_basis(s)
    e1, e2 = basis
    big_t = math.tan(0.5 * delta)
    norm = sqrt(s[0] * s[0] + s[1] * s[1] + s[2] * s[2])
    sx, sy, sz = s[0] / norm, s[1] / norm, s[2] / norm
    (xx, xy, xz), (yx, yy, yz), (zx, zy, zz) = views.ex, views.ey, views.ez
    hz = sx * zx + sy * zy + sz * zz
    kappa = -1.0 if hz < 0.0 else 1.0
    ki = kappa * (1.0 / (1.0 + kappa * hz))
    zs = ki * complex(sx * xx + sy * xy + sz * xz, sx * yx + sy * yy + sz * yz)
    tau = abs(zs)
    u = zs / tau if tau > 0.0 else 1.0 + 0.0j
    up, down = 1.0 + big_t * tau, 1.0 - big_t * tau
    z_b, z_br = (zs - big_t * u) / up, (zs + big_t * u) / down
    ratio = big_t / (tau if tau > TINY else TINY)
    u_conj = u.conjugate()
    moved = []
    for c0, c1, c2 in (e1, e2):
        d_zs = ki * (complex(c0 * xx + c1 * xy + c2 * xz, c0 * yx + c1 * yy + c2 * yz)
                     - zs * (c0 * zx + c1 * zy + c2 * zz))
        turned = u_conj * d_zs
        t_du = 1j * u * (turned.imag * ratio)
        t_dtau = turned.real * big_t
        moved.append((d_zs - t_du - z_b * t_dtau) / up)
        moved.append((d_zs + t_du + z_br * t_dtau) / down)
    c = u * (1.0 + tau * tau)
    split = big_t / delta if delta > 0.0 else 0.5
    k = c * (split * 0.5 * (1.0 + big_t * big_t) / (1.0 - big_t * big_t * tau * tau) ** 2)
    return (basis, z_b, z_br, moved[0], moved[1], moved[2], moved[3], (zs, c, k),
            (1.0 + (z_b * z_b.conjugate()).real) * (1.0 + (z_br * z_br.conjugate()).real))


def berry_residuals(views: Views, phi: Sequence[float], s: Vec, delta: float, with_delta: bool) -> Linear:
    """information.model_residuals of the Berry model (sky.berry_angles) at δ (rad); with
    `with_delta` its dφ/dq, q = δ²."""
    basis, z_b, z_br, d_b0, d_br0, d_b1, d_br1, (zs, c, k), norm_pairs = _sun(views, s, delta)
    r_out, j0_out, j1_out, d_out = [], [], [], []
    g_out: list[float] | None = [] if with_delta else None
    half_pi, pi, tiny = _HALF_PI, _PI, TINY
    tau2 = 2.0 * abs(zs)
    for (zeta, zc, sign, psi, factor, gain), ph in zip(views.sensors, phi):
        dist_b, dist_br = zeta - z_b, zeta - z_br
        pair_b, pair_br = 1.0 + z_b * zc, 1.0 + z_br * zc
        e_b, e_br = dist_b * pair_b, dist_br * pair_br
        w = dist_b * dist_br * (pair_b * pair_br).conjugate()
        predicted = psi + sign * (0.5 * atan2(w.imag, w.real) + half_pi)
        abs_b, abs_br = abs(e_b), abs(e_br)
        modulus = abs_b * abs_br * gain / norm_pairs
        sq_b, sq_br = abs_b * abs_b, abs_br * abs_br
        c_b = e_b.conjugate() * (factor / (sq_b if sq_b > tiny else tiny))
        c_br = e_br.conjugate() * (factor / (sq_br if sq_br > tiny else tiny))
        r_out.append(half_pi - (half_pi - (ph - predicted)) % pi)
        j0_out.append((d_b0 * c_b + d_br0 * c_br).imag)
        j1_out.append((d_b1 * c_b + d_br1 * c_br).imag)
        d_out.append(modulus / (2.0 - modulus))
        if g_out is not None:
            e_s = (zeta - zs) * (1.0 + zs * zc)
            slope = zeta * zc - 1.0 - 2.0 * zs * zc
            g_out.append((k * (tau2 * e_s - c * slope) * c_b * e_br.conjugate()
                          / (sq_br if sq_br > tiny else tiny)).imag)
    return r_out, j0_out, j1_out, d_out, g_out, basis


def berry_normal(views: Views, phi: Sequence[float], w: Sequence[float], s: Vec, delta: float
                 ) -> tuple[float, float, float, float, float, float, tuple[Vec, Vec]]:
    """`berry_residuals` summed into Gauss-Newton's normal equations: F (f00, f01, f11), Jᵀ W r
    (g0, g1), the cost Σ w r² and the basis; measurements of weight 0 add nothing and are
    skipped."""
    basis, z_b, z_br, d_b0, d_br0, d_b1, d_br1, _, _ = _sun(views, s, delta)
    f00 = f01 = f11 = g0 = g1 = cost = 0.0
    half_pi, pi, tiny = _HALF_PI, _PI, TINY
    for (zeta, zc, sign, psi, factor, _), ph, wi in zip(views.sensors, phi, w):
        if wi == 0.0:
            continue
        dist_b, dist_br = zeta - z_b, zeta - z_br
        pair_b, pair_br = 1.0 + z_b * zc, 1.0 + z_br * zc
        e_b, e_br = dist_b * pair_b, dist_br * pair_br
        v = dist_b * dist_br * (pair_b * pair_br).conjugate()
        abs_b, abs_br = abs(e_b), abs(e_br)
        sq_b, sq_br = abs_b * abs_b, abs_br * abs_br
        c_b = e_b.conjugate() * (factor / (sq_b if sq_b > tiny else tiny))
        c_br = e_br.conjugate() * (factor / (sq_br if sq_br > tiny else tiny))
        r = half_pi - (half_pi - (ph - (psi + sign * (0.5 * atan2(v.imag, v.real) + half_pi)))) % pi
        j0 = (d_b0 * c_b + d_br0 * c_br).imag
        j1 = (d_b1 * c_b + d_br1 * c_br).imag
        wa, wb = wi * j0, wi * j1
        f00 += wa * j0
        f01 += wa * j1
        f11 += wb * j1
        wr = wi * r
        g0 += j0 * wr
        g1 += j1 * wr
        cost += wr * r
    return f00, f01, f11, g0, g1, cost, basis


def rayleigh_residuals(a: Sequence[Vec], b: Sequence[Vec], phi: Sequence[float], s: Vec) -> Linear:
    """information.model_residuals of RayleighSky (d_max 1): information.residuals and the
    single-scattering degree."""
    basis = fc.tangent_basis(s)
    (e1x, e1y, e1z), (e2x, e2y, e2z) = basis
    sx, sy, sz = s
    r_out, j0_out, j1_out, d_out = [], [], [], []
    half_pi, pi, tiny = _HALF_PI, _PI, TINY
    for ai, bi, ph in zip(a, b, phi):
        p = ai[0] * sx + ai[1] * sy + ai[2] * sz
        q = bi[0] * sx + bi[1] * sy + bi[2] * sz
        rho2 = p * p + q * q
        if rho2 < tiny:
            rho2 = tiny
        zx, zy, zz = cross(ai, bi)
        j0_out.append((zx * e2x + zy * e2y + zz * e2z) / rho2)
        j1_out.append(-(zx * e1x + zy * e1y + zz * e1z) / rho2)
        r_out.append(half_pi - (half_pi - (ph - atan2(q, p))) % pi)
        c = zx * sx + zy * sy + zz * sz
        c = -1.0 if c < -1.0 else 1.0 if c > 1.0 else c
        sin_sq = 1.0 - c * c
        d_out.append(sin_sq / (2.0 - sin_sq))
    return r_out, j0_out, j1_out, d_out, None, basis


class _Model:
    """The fit's model at one cycle: Berry (its views and δ, rad) or Rayleigh (the rows)."""

    __slots__ = ("a", "b", "delta", "views")

    def __init__(self, a: Sequence[Vec], b: Sequence[Vec], views: Views | None, delta: float) -> None:
        self.a, self.b, self.views, self.delta = a, b, views, delta

    def residuals(self, phi: Sequence[float], s: Vec, with_delta: bool) -> Linear:
        if self.views is None:
            return rayleigh_residuals(self.a, self.b, phi, s)
        return berry_residuals(self.views, phi, s, self.delta, with_delta)

    def normal(self, phi: Sequence[float], w: Sequence[float], s: Vec
               ) -> tuple[float, float, float, float, float, float, tuple[Vec, Vec]]:
        """Gauss-Newton's normal equations at s: F, Jᵀ W r, the cost Σ w r², basis."""
        if self.views is not None:
            return berry_normal(self.views, phi, w, s, self.delta)
        r, j0, j1, _, _, basis = rayleigh_residuals(self.a, self.b, phi, s)
        f00 = f01 = f11 = g0 = g1 = cost = 0.0
        for a, b, wi, ri in zip(j0, j1, w, r):
            wa, wb = wi * a, wi * b
            f00 += wa * a
            f01 += wa * b
            f11 += wb * b
            wr = wi * ri
            g0 += a * wr
            g1 += b * wr
            cost += wr * ri
        return f00, f01, f11, g0, g1, cost, basis


# ----------------------------------------------------------------- the fit of one cycle
def _fisher(j0: Sequence[float], j1: Sequence[float], w: Sequence[float]) -> tuple[float, float, float]:
    f00 = f01 = f11 = 0.0
    for a, b, wi in zip(j0, j1, w):
        wa = wi * a
        f00 += wa * a
        f01 += wa * b
        f11 += wi * b * b
    return f00, f01, f11


def _inverse(f00: float, f01: float, f11: float) -> tuple[float, float, float]:
    """information.inverse_2x2: inf where det <= 0."""
    det = f00 * f11 - f01 * f01
    if det > 0.0:
        return f11 / det, -f01 / det, f00 / det
    return _INF, _INF, _INF


def gauss_newton(model: _Model, phi: Sequence[float], w: Sequence[float], start: Vec) -> Vec:
    """solvers.gauss_newton (damped) under the model, one cycle: same iterates, same stop."""
    sx, sy, sz = start
    best = radius = _INF  # the cost where the steps start from, and how far they may go
    ax, ay, az = sx, sy, sz
    a1 = a2 = (0.0, 0.0, 0.0)
    d0 = d1 = taken = expected = 0.0
    px = py = pz = _NAN  # the last Gauss-Newton step taken from a point that kept the cost
    for _ in range(ML_MAX_ITERATIONS):
        f00, f01, f11, g0, g1, cost, (e1, e2) = model.normal(phi, w, (sx, sy, sz))
        if cost > best:
            radius = 0.5 * taken
        else:
            if best < _INF:
                gain = best - cost
                if gain > TRUST_GROW * expected:
                    if taken >= 0.5 * radius:
                        radius *= 2.0
                elif gain < TRUST_SHRINK * expected:
                    radius = 0.5 * taken
            best, ax, ay, az, a1, a2 = cost, sx, sy, sz, e1, e2
            h00, h01, h11, k0, k1 = f00, f01, f11, g0, g1
            det = f00 * f11 - f01 * f01
            if det > 0.0:
                d0 = (f11 / det) * g0 + (-f01 / det) * g1
                d1 = (-f01 / det) * g0 + (f00 / det) * g1
                if not isfinite(d0):
                    d0 = 0.0
                if not isfinite(d1):
                    d1 = 0.0
            else:
                d0 = d1 = 0.0
            qx, qy, qz = e1[0] * d0 + e2[0] * d1, e1[1] * d0 + e2[1] * d1, e1[2] * d0 + e2[2] * d1
            along = qx * px + qy * py + qz * pz
            last = px * px + py * py + pz * pz
            px, py, pz = qx, qy, qz
            if abs(along) > ACCELERATE_RATIO * last:  # NaN (no last step): False
                ratio = along / last
                length2 = qx * qx + qy * qy + qz * qz
                if -1.0 < ratio < 1.0 and along * along > ACCELERATE_COSINE2 * last * length2:
                    scale = min(1.0 / (1.0 - ratio), ACCELERATE_MAX)
                    d0, d1 = d0 * scale, d1 * scale
        length = sqrt(d0 * d0 + d1 * d1)
        scale = radius / length if length > radius else 1.0
        st0, st1 = d0 * scale, d1 * scale
        # the cost's fall the linearised model expects: 2 gᵀp − pᵀ F p
        expected = 2.0 * (k0 * st0 + k1 * st1) - (st0 * (h00 * st0 + h01 * st1)
                                                  + st1 * (h01 * st0 + h11 * st1))
        x = ax + (a1[0] * st0 + a2[0] * st1)
        y = ay + (a1[1] * st0 + a2[1] * st1)
        z = az + (a1[2] * st0 + a2[2] * st1)
        norm = sqrt(x * x + y * y + z * z)
        sx, sy, sz = (x / norm, y / norm, z / norm) if norm != 0.0 else (_NAN, _NAN, _NAN)
        taken = sqrt(st0 * st0 + st1 * st1)
        if not taken > ML_STEP_TOLERANCE:
            if cost > best:
                sx, sy, sz = ax, ay, az
            break
    else:
        sx, sy, sz = ax, ay, az  # out of steps: the last one was not tried
    return sx, sy, sz


def weights(model: _Model, phi: Sequence[float], s: Vec, noise_var: Sequence[float], used: Sequence[bool],
            model_error: float, spread: float | None) -> tuple[list[float], Linear]:
    """SkyFit._weights of one cycle (model_error in rad; `spread`: q = δ²'s variance with δ
    fitted, else None)."""
    lin = model.residuals(phi, s, spread is not None)
    _, j0, j1, degree, g, _ = lin
    base, w = [], []
    f00 = f01 = f11 = 0.0
    for k, (a, b, d, nv, u) in enumerate(zip(j0, j1, degree, noise_var, used)):
        if u:
            q = model_error / (d if d > 1e-12 else 1e-12)
            if g is not None and spread is not None:
                gk = g[k]
                split = gk * gk * spread
                split = 0.5 * (split * split)
                v = nv + (q * q + (split if isfinite(split) else _INF))
            else:
                v = nv + q * q
            wi = 1.0 / v
            wa = wi * a
            f00 += wa * a
            f01 += wa * b
            f11 += wi * b * b
        else:
            v = wi = 0.0
        base.append(v)
        w.append(wi)
    out = []
    for a, b, wi, v, u in zip(j0, j1, w, base, used):
        if not u:
            out.append(0.0)
            continue
        wa, wb = wi * a, wi * b
        o00, o01, o11 = f00 - wa * a, f01 - wa * b, f11 - wb * b
        det = o00 * o11 - o01 * o01
        curvature = 0.0
        if det > 0.0:
            # located: the others' reciprocal condition (fast_cycle.reciprocal_condition)
            tr = o00 + o11
            lmax = 0.5 * tr + sqrt(max(0.25 * tr * tr - det, 0.0))
            if lmax != 0.0 and isfinite(lmax) and (det / lmax) / lmax >= LOCATED_RCOND:
                x = (a * a + b * b) * (0.5 * tr / det)
                curvature = 0.5 * (x * x)
                if not isfinite(curvature):
                    curvature = 0.0
        out.append(1.0 / (v + curvature))
    return out, lin


def degree_variance(u1: float, u2: float, cos2a: float, sin2a: float, noise: float) -> float:
    """sensor_model.degree_variance of one sensor."""
    x = -math.tanh(u1 * _LN10)
    c2 = -math.tanh(u2 * _LN10)
    y = (x * cos2a - c2) / sin2a
    d = math.hypot(x, y)
    dc1 = -_LN10 * (1.0 - x * x)
    dc2 = -_LN10 * (1.0 - c2 * c2)
    j1 = (x + y * cos2a / sin2a) * dc1 / d
    j2 = -y * dc2 / (sin2a * d)
    return noise * noise * (j1 * j1 + j2 * j2)


class CycleFit(NamedTuple):
    """`SkyFit.fit` of one cycle: the signed direction, its covariance (9, row-major), χ², the
    number of measurements used, consistency, outlier and clouded flags, rcond of F and whether
    the sign is good."""

    direction: Vec
    covariance: list[float]
    chi2: float
    measurements: int
    consistent: bool
    outlier: list[bool]
    clouded: list[bool]
    rcond: float
    sign_ok: bool


def clouded(fit: SkyFit, model_degree: Sequence[float], degree: Sequence[float], degree_var: Sequence[float],
            used: Sequence[bool]) -> list[bool]:
    """SkyFit.clouded of one cycle."""
    fraction = fit.config.cloud_degree_fraction
    if fraction <= 0.0:
        return [False] * len(used)
    k = -_INF
    for m, d, u in zip(model_degree, degree, used):
        if u and m >= CLOUD_REFERENCE_DEGREE and isfinite(d):
            ratio = d / m
            if ratio > k:
                k = ratio
    if k == -_INF:
        return [False] * len(used)
    k = min(k, 1.0)
    z = fit.cloud_z
    return [bool(u and fraction * k * m - d > z * sqrt(v))
            for m, d, v, u in zip(model_degree, degree, degree_var, used)]


class _Solved(NamedTuple):
    """SkyFit._solve of one cycle: the unsigned sun, weights, the model at it, the use and the
    outlier and clouded flags."""

    direction: Vec
    weight: list[float]
    linear: Linear
    used: list[bool]
    outlier: list[bool]
    clouded: list[bool]


def _solve(fit: SkyFit, model: _Model, a: Sequence[Vec], b: Sequence[Vec], phi: Sequence[float],
           noise_var: Sequence[float], used: Sequence[bool], start: Vec, degree: Sequence[float] | None,
           degree_var: Sequence[float], rounds: int, spread: float | None) -> _Solved:
    """SkyFit._solve of one cycle (φ and σ_φ² as SkyFit._solve makes them; `spread` as for
    `weights`)."""
    model_error = math.radians(fit.model_error_deg)
    used = list(used)
    m = len(used)
    s = start
    for _ in range(rounds):
        w, _ = weights(model, phi, s, noise_var, used, model_error, spread)
        s = gauss_newton(model, phi, w, s)
    w, lin = weights(model, phi, s, noise_var, used, model_error, spread)

    def again(w: list[float]) -> tuple[Vec, list[float], Linear]:
        # Afresh from the rest's eigenvector (SkyFit._afresh)
        w = [wi if u else 0.0 for wi, u in zip(w, used)]
        s = fc.eigen([fc.e_vector(ai, bi, p) for ai, bi, p in zip(a, b, phi)], w)
        for _ in range(2):
            s = gauss_newton(model, phi, w, s)
            w, lin = weights(model, phi, s, noise_var, used, model_error, spread)
        return s, w, lin
    cloud = [False] * m
    for _ in range(CLOUD_ROUNDS if degree is not None else 0):
        found = clouded(fit, lin[3], degree, degree_var, used)  # type: ignore[arg-type]
        if not any(found):
            break
        for k, f in enumerate(found):
            if f:
                used[k] = False
                cloud[k] = True
        s, w, lin = again(w)
    outlier = [False] * m
    limits = fit.limits(m).tolist()
    while True:
        r, j0, j1, _, g, _ = lin
        chi2 = 0.0
        for wi, ri in zip(w, r):
            chi2 += wi * (ri * ri)
        dof = sum(1 for wi in w if wi > 0.0) - 2
        # δ's share only where the χ² fails without it: it can only lower the χ²
        if not (dof >= 2 and chi2 > limits[dof]) or \
                (g is not None and spread and not chi2 - _delta_share(w, lin, used, spread) > limits[dof]):
            break
        i00, i01, i11 = _inverse(*_fisher(j0, j1, w))
        scores = []
        for ja, jb, wi, ri in zip(j0, j1, w, r):
            if wi > 0.0:
                lev = wi * (ja * (i00 * ja + i01 * jb) + jb * (i01 * ja + i11 * jb))
                scores.append(wi * (ri * ri) / max(1.0 - lev, 1e-12))
            else:
                scores.append(-1.0)
        worst = fc.argmax_nan_first(scores)
        used[worst] = False
        outlier[worst] = True
        s, w, lin = again(w)
    return _Solved(s, w, lin, used, outlier, cloud)


def _transported(e: Vec, s: Vec) -> Vec:
    """A tangent vector carried to the moved sun s, to first order (SkyFit._settle)."""
    k = _dot(e, s)
    return (e[0] - k * s[0], e[1] - k * s[1], e[2] - k * s[2])


def _sensitivity(i00: float, i01: float, i11: float, jwg0: float, jwg1: float) -> tuple[float, float]:
    """SkyFit's ds/dq, −F⁻¹ Jᵀ W g, 0 where not finite."""
    sens0 = -(i00 * jwg0 + i01 * jwg1)
    sens1 = -(i01 * jwg0 + i11 * jwg1)
    return sens0 if isfinite(sens0) else 0.0, sens1 if isfinite(sens1) else 0.0


def _delta_share(w: Sequence[float], lin: Linear, used: Sequence[bool], spread: float) -> float:
    """sky_fit.delta_share of one cycle."""
    _, _, information, score = _delta_terms(lin, w, used)
    share = spread * score * score / (1.0 + spread * information)
    return share if isfinite(share) and share > 0.0 else 0.0


def _delta_terms(lin: Linear, w: Sequence[float], used: Sequence[bool]) -> tuple[float, float, float, float]:
    """Jᵀ W g and q's Schur information and score of one cycle (sky_fit.delta_information)."""
    r, j0, j1, _, g, _ = lin
    assert g is not None
    jwg0 = jwg1 = gg = score = 0.0
    for ja, jb, wi, gi, ri, u in zip(j0, j1, w, g, r, used):
        wg = wi * (gi if u else 0.0)
        jwg0 += ja * wg
        jwg1 += jb * wg
        gg += wg * (gi if u else 0.0)
        score += wg * ri
    i00, i01, i11 = _inverse(*_fisher(j0, j1, w))
    return jwg0, jwg1, gg - (jwg0 * (i00 * jwg0 + i01 * jwg1) + jwg1 * (i01 * jwg0 + i11 * jwg1)), score


def _shared(solved: _Solved, shared: Sequence[Sequence[float]]) -> tuple[float, float, float, float, float]:
    """SkyFit._shared of one cycle: the tangent covariance (t00, t01, t11), the expected χ² and
    δ²'s score's 1σ of the errors `shared` (m × m) the measurements share beyond their noise."""
    _, j0, j1, _, g, _ = solved.linear
    w = solved.weight
    a0 = [wi * x for wi, x in zip(w, j0)]
    a1 = [wi * x for wi, x in zip(w, j1)]
    m00 = m01 = m11 = diagonal = 0.0
    for i, row in enumerate(shared):
        c0 = c1 = 0.0
        for j, cij in enumerate(row):
            c0 += cij * a0[j]
            c1 += cij * a1[j]
        m00 += a0[i] * c0
        m01 += a0[i] * c1
        m11 += a1[i] * c1
        diagonal += w[i] * row[i]
    i00, i01, i11 = _inverse(*_fisher(j0, j1, w))
    # F⁻¹ M F⁻¹ and tr(F⁻¹ M)
    p00, p01 = i00 * m00 + i01 * m01, i00 * m01 + i01 * m11
    p10, p11 = i01 * m00 + i11 * m01, i01 * m01 + i11 * m11
    expected = diagonal - (p00 + p11)
    wobble = 0.0
    if g is not None:
        gu = [gi if u else 0.0 for gi, u in zip(g, solved.used)]
        v0 = v1 = 0.0
        for x, y, gi in zip(a0, a1, gu):
            v0 += x * gi
            v1 += y * gi
        k0, k1 = i00 * v0 + i01 * v1, i01 * v0 + i11 * v1
        h = [wi * gi - (x * k0 + y * k1) for wi, gi, x, y in zip(w, gu, a0, a1)]
        hch = 0.0
        for i, row in enumerate(shared):
            ci = 0.0
            for j, cij in enumerate(row):
                ci += cij * h[j]
            hch += h[i] * ci
        wobble = sqrt(hch) if hch > 0.0 else 0.0
        if not isfinite(wobble):
            wobble = 0.0
    return (p00 * i00 + p01 * i01, p00 * i01 + p01 * i11, p10 * i01 + p11 * i11,
            expected if isfinite(expected) else 0.0, wobble)


def fit_cycle(fit: SkyFit, a: Sequence[Vec], b: Sequence[Vec], phi: Sequence[float],
              noise_var: Sequence[float], used: Sequence[bool], start: Vec, views: Views | None,
              prior_axis: Vec, degree: Sequence[float] | None = None, degree_var: Sequence[float] = (),
              epochs: int = 1, shared: Sequence[Sequence[float]] | None = None,
              sun_elevation: float | None = None, sun_elevation_stddev: float = 0.0) -> CycleFit:
    """`fit.fit` of one cycle (hemisphere prior on `prior_axis`), with its window and sign chain:
    rows a, b, φ, σ_φ² and use of its measurements; `views` (berry_views of the rows and the
    vertical) for the Berry model, None for Rayleigh; the measured degrees (NaN: not tested) and
    their variances for the cloud test (none without); `epochs` of the window in the cycle;
    `shared` (m × m): errors the measurements share beyond their noise; `sun_elevation` (rad,
    against `prior_axis`, then the vertical): the ephemeris' evidence of the sign instead of
    the hemisphere prior."""
    window = fit.window
    fits_delta = fit.fits_delta
    q_at = window.square
    model = _Model(a, b, views, window.delta_rad)
    phi = [p if u else 0.0 for p, u in zip(phi, used)]
    noise_var = [v if u else 1.0 for v, u in zip(noise_var, used)]
    fitted_spread = window.square_stddev**2 if fits_delta else None  # q's variance in the last solve
    solved = _solve(fit, model, a, b, phi, noise_var, used, start, degree, degree_var, 2, fitted_spread)
    limits = fit.limits(len(phi)).tolist()
    weight = 1.0 / epochs
    lam = window.inflation

    def tally(solved: _Solved) -> tuple[float, int]:
        chi2 = 0.0
        count = 0
        for wi, ri, u in zip(solved.weight, solved.linear[0], solved.used):
            rr = ri if u else 0.0
            chi2 += wi * (rr * rr)
            count += u
        return chi2, count
    chi2, count = tally(solved)

    def expected(solved: _Solved) -> tuple[float, float]:
        """The shared errors' expected χ² and δ²'s score's 1σ from them."""
        if shared is None:
            return 0.0, 0.0
        _, _, _, more, wobble = _shared(solved, shared)
        return more, wobble
    error = 0.0
    if fits_delta:
        # SkyFit._settle, one cycle in its block
        spread = window.square_stddev**2
        fitted = q_at
        for _ in range(MAX_PASSES):
            terms = None
            if count >= 3:
                _, _, information, score = _delta_terms(solved.linear, solved.weight, solved.used)
                more, wobble = expected(solved)
                terms = (weight * chi2, weight * (count - 2.0 + more), weight * information, weight * score,
                         fitted, weight * wobble)
            moved = window.copy()
            advanced = moved.advance([terms])
            after, total, error = max(advanced.estimate[0], 0.0), advanced.total[0], advanced.error(0)
            variance = lam / total
            own = abs(after - q_at) > REFIT_STDDEVS * sqrt(variance)
            target = after if own else q_at
            if not abs(target - fitted) > NEUTRAL_POINT_TOLERANCE * sqrt(spread):
                break
            quick = fit.model_error_deg == 0.0 and not abs(target - fitted) > REFIT_STDDEVS * sqrt(variance)
            fitted = target
            fitted_spread = variance if own else spread
            solved = _solve(fit, _Model(a, b, views, sqrt(fitted)), a, b, phi, noise_var, used,
                            solved.direction if quick else start, degree, degree_var, 1 if quick else 2,
                            fitted_spread)
            chi2, count = tally(solved)
        fit.window = moved
        if after != fitted:
            _, j0, j1, _, _, (e1, e2) = solved.linear
            jwg0, jwg1, _, _ = _delta_terms(solved.linear, solved.weight, solved.used)
            sens0, sens1 = _sensitivity(*_inverse(*_fisher(j0, j1, solved.weight)), jwg0, jwg1)
            st0, st1 = sens0 * (after - fitted), sens1 * (after - fitted)
            sx, sy, sz = solved.direction
            x, y, z = (sx + (e1[0] * st0 + e2[0] * st1), sy + (e1[1] * st0 + e2[1] * st1),
                       sz + (e1[2] * st0 + e2[2] * st1))
            norm = sqrt(x * x + y * y + z * z)
            solved = solved._replace(direction=(x / norm, y / norm, z / norm))
    elif count >= 3:
        more, wobble = expected(solved)
        window.advance([(weight * chi2, weight * (count - 2.0 + more), _NAN, _NAN, q_at, weight * wobble)])
    _, j0, j1, _, g, (e1, e2) = solved.linear
    if fits_delta and after != fitted:
        e1, e2 = _transported(e1, solved.direction), _transported(e2, solved.direction)
    w = solved.weight
    f00, f01, f11 = _fisher(j0, j1, w)
    limit = limits[max(count - 2, 0)]
    # δ's share taken off as in the outlier test (SkyFit._summarise)
    consistent = not chi2 > limit or (
        g is not None and fitted_spread is not None and fitted_spread > 0.0
        and not chi2 - _delta_share(w, solved.linear, solved.used, fitted_spread) > limit)
    i00, i01, i11 = _inverse(f00, f01, f11)
    c00, c01, c11 = i00, i01, i11
    if fits_delta and g is not None:
        jwg0, jwg1, _, _ = _delta_terms(solved.linear, solved.weight, solved.used)
        sens0, sens1 = _sensitivity(i00, i01, i11, jwg0, jwg1)
        c00, c01, c11 = i00 + sens0 * sens0 * error, i01 + sens0 * sens1 * error, i11 + sens1 * sens1 * error
    # B C Bᵀ λ, as fast_cycle.covariance
    tx0, tx1 = e1[0] * c00 + e2[0] * c01, e1[0] * c01 + e2[0] * c11
    ty0, ty1 = e1[1] * c00 + e2[1] * c01, e1[1] * c01 + e2[1] * c11
    tz0, tz1 = e1[2] * c00 + e2[2] * c01, e1[2] * c01 + e2[2] * c11
    cov = [v * lam for v in (tx0 * e1[0] + tx1 * e2[0], tx0 * e1[1] + tx1 * e2[1], tx0 * e1[2] + tx1 * e2[2],
                             ty0 * e1[0] + ty1 * e2[0], ty0 * e1[1] + ty1 * e2[1], ty0 * e1[2] + ty1 * e2[2],
                             tz0 * e1[0] + tz1 * e2[0], tz0 * e1[1] + tz1 * e2[1], tz0 * e1[2] + tz1 * e2[2])]
    if shared is not None:  # not inflated (SkyFit._summarise)
        t00, t01, t11, _, _ = _shared(solved, shared)
        rows = [(e1[k] * t00 + e2[k] * t01, e1[k] * t01 + e2[k] * t11) for k in range(3)]
        cov = [c + rows[i][0] * e1[j] + rows[i][1] * e2[j] for c, (i, j) in zip(cov, _PAIRS)]
    s = solved.direction
    sign_ok = False
    if count >= 2:
        zz = _unit(prior_axis)
        var = (zz[0] * (cov[0] * zz[0] + cov[3] * zz[1] + cov[6] * zz[2])
               + zz[1] * (cov[1] * zz[0] + cov[4] * zz[1] + cov[7] * zz[2])
               + zz[2] * (cov[2] * zz[0] + cov[5] * zz[1] + cov[8] * zz[2]))
        elevation, sd = elevation_from(_dot(s, zz), var)
        evidence = (prior_log_odds(elevation, sd) if sun_elevation is None else
                    ephemeris_log_odds(elevation, sd, sun_elevation, sun_elevation_stddev))
        sign, _, sign_ok = fit.signs.decide(s, evidence, evidence_weight=weight)
        s = (sign * s[0], sign * s[1], sign * s[2])
    return CycleFit(s, cov, chi2, count, consistent, solved.outlier, solved.clouded,
                    fc.reciprocal_condition(f00, f01, f11), sign_ok)
