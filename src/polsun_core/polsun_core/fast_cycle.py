"""The numerics of one small cycle in plain Python floats (kernels.FastKernel).

Why it exists: one cycle has a handful of sensors, and the numpy array code (sensor_model,
solvers, information, kernels.solve_arrays) spends almost all of its time in per-call overhead
when N = 1 (about 1 ms a cycle against a 50 us budget for a 20 kHz cycle rate).  This module
implements the same equations a second time on Python floats: inversion and gating (seed
eqs. 2-5), E-vectors (eq. 12), the three solvers, the chi-squared outlier loop, degeneracy,
covariance and azimuth/elevation stddevs; plus the small rotations the estimator's state uses.

The array code stays the reference implementation (kernels.ArrayKernel, and `estimate_batch`);
test/core/test_fast_cycle.py is this module's oracle, comparing both kernels over thousands of
random cycles.  Every step mirrors the array code's formulas (same basis choice,
same Gauss-Newton iterates and stopping rule, same IEEE handling of singular matrices), so the
two agree to rounding; only rare slowly converging cycles (large residuals, little redundancy)
can differ by up to the Gauss-Newton step tolerance when a step straddles it.  A change to the
array code must be made here too.

Vectors are 3-tuples; a measurement is a flat tuple of the rows a = x_A, b = y_A, the view
direction z = a x b, phi and its weight (`pack`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from math import atan2, hypot, isfinite, sqrt, tanh

from polsun_core import sensor_model as sm
from polsun_core.head import CHANNEL_REASON
from polsun_core.solvers import ML_MAX_ITERATIONS, ML_STEP_TOLERANCE, SEED_RCOND

Vec = tuple[float, float, float]

_HALF_PI = 0.5 * math.pi
_PI = math.pi
_TINY = 1e-300
_INF = math.inf
_NAN = math.nan
_LN10 = sm.LN10
_RAIL = sm.RAIL_VOLTAGE
_NONE = sm.REASON_NONE
_INVALID = sm.REASON_INVALID_VOLTAGE
_LOW = sm.REASON_LOW_DEGREE
_CHANNEL_REASON = CHANNEL_REASON


def _sqrt(x: float) -> float:
    """numpy's sqrt on floats: NaN for negative input instead of an exception."""
    return sqrt(x) if x >= 0.0 else _NAN


# ----------------------------------------------------------------- sensor model
def measure_cycle(v1: Sequence[float], v2: Sequence[float], status: Sequence[int],
                  sensors: Sequence[tuple[float, float, float]], a: Sequence[Vec], b: Sequence[Vec],
                  min_degree: float) -> tuple[Sequence[float], Sequence[float], Sequence[float],
                                              Sequence[int], Sequence[float], Sequence[Vec]]:
    """kernels.measure_arrays for one cycle: phi, sigma, d, reason, weight 1/sigma^2 (0 unused)
    and the E-vector (eq. 12) of each sensor; sensors: its (cos 2alpha, sin 2alpha, noise), a, b:
    its rows.  One loop, no call per sensor (the E-vector is `e_vector` written in)."""
    rows = []
    sin, cos = math.sin, math.cos
    for u1, u2, code, (cos2a, sin2a, noise), (ax, ay, az), (bx, by, bz) in zip(v1, v2, status, sensors, a, b):
        x = -tanh(u1 * _LN10)
        c2 = -tanh(u2 * _LN10)
        y = (x * cos2a - c2) / sin2a
        degree = hypot(x, y)
        phi = 0.5 * atan2(y, x)
        if phi <= -_HALF_PI:
            phi += _PI
        if not (isfinite(u1) and isfinite(u2)):
            inv_reason = _INVALID
        elif abs(u1) >= _RAIL or abs(u2) >= _RAIL:
            inv_reason = sm.REASON_SATURATED
        else:
            inv_reason = _NONE if degree < 1.0 else _INVALID
        if inv_reason != _NONE:
            phi = degree = _NAN
        reason = _CHANNEL_REASON[code] if 0 <= code <= 3 else _INVALID
        if reason == _NONE:
            reason = inv_reason
        # Exact Jacobian of the atan2 inverse, as sensor_model.phi_jacobian.
        # (dphi/dU1, dphi/dU2) = (c2 (1 - c1^2), -c1 (1 - c2^2)) * -ln10 / (2 sin2a d^2), c1 = x.
        den = sin2a * (x * x + y * y)
        if den != 0.0:
            h1 = c2 * (1.0 - x * x)
            h2 = x * (1.0 - c2 * c2)
            sigma = sqrt(h1 * h1 + h2 * h2) * abs(noise * 0.5 * _LN10 / den)  # NaN stays NaN
        else:
            sigma = _NAN  # 0/0 in the array code: not a usable weight
        if reason == _NONE and (not degree >= min_degree or not (isfinite(sigma) and sigma > 0.0)):
            reason = _LOW
        if reason != _NONE:
            sigma, weight = _NAN, 0.0
        else:
            weight = 1.0 / (sigma * sigma)
        sp, cp = sin(phi), cos(phi)
        rows.append((phi, sigma, degree, reason, weight,
                     (-sp * ax + cp * bx, -sp * ay + cp * by, -sp * az + cp * bz)))
    if not rows:
        return (), (), (), (), (), ()
    phis, sigmas, degrees, reasons, weights, e_vectors = zip(*rows)
    return phis, sigmas, degrees, reasons, weights, e_vectors


def e_vector(a: Vec, b: Vec, phi: float) -> Vec:
    """Eq. 12: u = -sin(phi) a + cos(phi) b."""
    sp, cp = math.sin(phi), math.cos(phi)
    return (-sp * a[0] + cp * b[0], -sp * a[1] + cp * b[1], -sp * a[2] + cp * b[2])


# ----------------------------------------------------------------- small linear algebra
def _normalized(x: float, y: float, z: float) -> Vec:
    norm = sqrt(x * x + y * y + z * z)
    if norm == 0.0:
        return (_NAN, _NAN, _NAN)
    return (x / norm, y / norm, z / norm)


def _inverse_2x2(f00: float, f01: float, f11: float) -> tuple[float, float, float]:
    """information.inverse_2x2 of a symmetric matrix: (i00, i01, i11), inf where det <= 0."""
    det = f00 * f11 - f01 * f01
    if det > 0.0:
        return f11 / det, -f01 / det, f00 / det
    return _INF, _INF, _INF


def tangent_basis(s: Vec) -> tuple[Vec, Vec]:
    """information.tangent_basis: e1 = s x (axis least aligned with s), e2 = s x e1."""
    x, y, z = s
    ax, ay, az = abs(x), abs(y), abs(z)
    if ax <= ay and ax <= az:
        e = (0.0, z, -y)
    elif ay <= az:
        e = (-z, 0.0, x)
    else:
        e = (y, -x, 0.0)
    norm = sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2])
    if norm == 0.0:
        e1 = (_NAN, _NAN, _NAN)
    else:
        e1 = (e[0] / norm, e[1] / norm, e[2] / norm)
    return e1, (y * e1[2] - z * e1[1], z * e1[0] - x * e1[2], x * e1[1] - y * e1[0])


Measurement = tuple[float, float, float, float, float, float, float, float, float, float, float]
"""Flat (a_x, a_y, a_z, b_x, b_y, b_z, z_x, z_y, z_z, phi, weight): unpacks fastest in the hot loop."""


def pack(a: Sequence[Vec], b: Sequence[Vec], z: Sequence[Vec], phi: Sequence[float],
         w: Sequence[float]) -> list[Measurement]:
    """Measurements as flat tuples for `linearize`; z = a x b is the view direction."""
    return [ai + bi + zi + (p, wi) for ai, bi, zi, p, wi in zip(a, b, z, phi, w)]


def linearize(meas: Sequence[Measurement], s: Vec
              ) -> tuple[tuple[float, float, float], float, float, float, tuple[Vec, Vec]]:
    """Normal equations at s: F (f00, f01, f11), gradient J^T W r (g0, g1), chi2, basis (e1, e2).

    Same quantities as information.residuals + fisher_information in solvers.ml and
    kernels.solve_arrays.  With the view direction z = a x b, d phi / d s = (p b - q a) / rho^2
    = (z x s) / rho^2, so on the basis (e1, e2 = s x e1) J = (z.e2, -z.e1) / rho^2.
    """
    sx, sy, sz = s
    e1, e2 = basis = tangent_basis(s)
    e1x, e1y, e1z = e1
    e2x, e2y, e2z = e2
    f00 = f01 = f11 = g0 = g1 = chi2 = 0.0
    tiny, half_pi, pi = _TINY, _HALF_PI, _PI  # locals: this is the hot loop
    for ax, ay, az, bx, by, bz, zx, zy, zz, ph, wi in meas:
        p = ax * sx + ay * sy + az * sz
        q = bx * sx + by * sy + bz * sz
        rho2 = p * p + q * q
        if rho2 < tiny:  # a sensor looking at the sun has no phi
            rho2 = tiny
        j0 = (zx * e2x + zy * e2y + zz * e2z) / rho2
        j1 = -(zx * e1x + zy * e1y + zz * e1z) / rho2
        r = half_pi - (half_pi - (ph - atan2(q, p))) % pi
        wj0 = wi * j0
        wj1 = wi * j1
        f00 += wj0 * j0
        f01 += wj0 * j1
        f11 += wj1 * j1
        wr = wi * r
        g0 += j0 * wr
        g1 += j1 * wr
        chi2 += wr * r
    return (f00, f01, f11), g0, g1, chi2, basis


def _jacobian_residual(m: Measurement, s: Vec, e1: Vec, e2: Vec) -> tuple[float, float, float]:
    """Tangent Jacobian (j0, j1) and axial residual of one measurement at s, as in `linearize`."""
    ax, ay, az, bx, by, bz, zx, zy, zz, phi, _ = m
    p = ax * s[0] + ay * s[1] + az * s[2]
    q = bx * s[0] + by * s[1] + bz * s[2]
    rho2 = p * p + q * q
    if rho2 < _TINY:
        rho2 = _TINY
    return ((zx * e2[0] + zy * e2[1] + zz * e2[2]) / rho2, -(zx * e1[0] + zy * e1[1] + zz * e1[2]) / rho2,
            _HALF_PI - (_HALF_PI - (phi - atan2(q, p))) % _PI)


def model_error_weights(meas: Sequence[Measurement], sun: Vec, variance: float, rejected: Sequence[int],
                        basis: tuple[Vec, Vec], f: tuple[float, float, float], limit: float
                        ) -> list[Measurement]:
    """kernels.model_error_weights: w -> 1 / (1/w + variance / d²), d = (1 - c²)/(1 + c²) the
    single-scattering degree (sky.rayleigh_degree) at c = sun . view; 0 stays 0, and so does a
    rejected measurement whose residual r at sun has r² > limit (1/w + variance/d² + J F^-1 J^T)."""
    sx, sy, sz = sun
    i00, i01, i11 = _inverse_2x2(*f)
    e1, e2 = basis
    out = []
    for k, m in enumerate(meas):
        w = m[10]
        if w > 0.0:
            c = m[6] * sx + m[7] * sy + m[8] * sz
            c = c * c if c * c <= 1.0 else 1.0
            d = (1.0 - c) / (1.0 + c)
            if d < 1e-12:
                d = 1e-12
            noise, extra = 1.0 / w, variance / (d * d)
            w = 1.0 / (noise + extra)
            if k in rejected:
                j0, j1, r = _jacobian_residual(m, sun, e1, e2)
                if r * r > limit * (noise + extra + j0 * (i00 * j0 + i01 * j1) + j1 * (i01 * j0 + i11 * j1)):
                    w = 0.0
        out.append((*m[:10], w))
    return out


def degree_chi2(sensors: Sequence[tuple[float, float, float, tuple[float, float, float], Vec]], s: Vec,
                basis: tuple[Vec, Vec], f: tuple[float, float, float]) -> tuple[float, int]:
    """kernels.degree_chi2_arrays of one cycle; sensors: the used ones' (u1, u2, d, (cos 2alpha,
    sin 2alpha, noise), view)."""
    (e1x, e1y, e1z), (e2x, e2y, e2z) = basis
    sx, sy, sz = s
    sdd = sdr = srr = gd0 = gd1 = gr0 = gr1 = h00 = h01 = h11 = 0.0
    for u1, u2, d, (cos2a, sin2a, noise), (zx, zy, zz) in sensors:
        x = -tanh(u1 * _LN10)
        c2 = -tanh(u2 * _LN10)
        y = (x * cos2a - c2) / sin2a
        j1 = (x + y * cos2a / sin2a) * (1.0 - x * x) / d
        j2 = y * (1.0 - c2 * c2) / (sin2a * d)
        w = 1.0 / (noise * noise * _LN10 * _LN10 * (j1 * j1 + j2 * j2))
        c = zx * sx + zy * sy + zz * sz
        c = min(max(c, -1.0), 1.0)
        cc = 1.0 + c * c
        r = (1.0 - c * c) / cc
        slope = -4.0 * c / (cc * cc)
        g0 = slope * (zx * e1x + zy * e1y + zz * e1z)
        g1 = slope * (zx * e2x + zy * e2y + zz * e2z)
        wd, wr = w * d, w * r
        sdd += wd * d
        sdr += wd * r
        srr += wr * r
        gd0 += wd * g0
        gd1 += wd * g1
        gr0 += wr * g0
        gr1 += wr * g1
        h00 += w * g0 * g0
        h01 += w * g0 * g1
        h11 += w * g1 * g1
    k2 = (sdr / srr) ** 2 if srr > 0.0 else _NAN
    i00, i01, i11 = _inverse_2x2(f[0] + k2 * h00, f[1] + k2 * h01, f[2] + k2 * h11)
    dd = sdd - k2 * (gd0 * (i00 * gd0 + i01 * gd1) + gd1 * (i01 * gd0 + i11 * gd1))
    dr = sdr - k2 * (gd0 * (i00 * gr0 + i01 * gr1) + gd1 * (i01 * gr0 + i11 * gr1))
    rr = srr - k2 * (gr0 * (i00 * gr0 + i01 * gr1) + gr1 * (i01 * gr0 + i11 * gr1))
    return dd - dr * dr / rr, len(sensors) - 1


# ----------------------------------------------------------------- solvers
def seed_lsq(u: Sequence[Vec]) -> Vec:
    """solvers.seed_lsq over the used E-vectors u."""
    for fixed, i, j in ((2, 0, 1), (1, 0, 2), (0, 1, 2)):
        n00 = n01 = n11 = r0 = r1 = 0.0
        for v in u:
            vi, vj, rhs = v[i], v[j], -v[fixed]
            n00 += vi * vi
            n01 += vi * vj
            n11 += vj * vj
            r0 += vi * rhs
            r1 += vj * rhs
        tr = n00 + n11
        det = n00 * n11 - n01 * n01
        if det > SEED_RCOND * tr * tr:
            i00, i01, i11 = _inverse_2x2(n00, n01, n11)
            s = [0.0, 0.0, 0.0]
            s[fixed] = 1.0
            s[i] = i00 * r0 + i01 * r1
            s[j] = i01 * r0 + i11 * r1
            return _normalized(s[0], s[1], s[2])
    return (_NAN, _NAN, _NAN)


def eigen(u: Sequence[Vec], w: Sequence[float]) -> Vec:
    """solvers.eigen (solvers.smallest_eigenvector, which explains the method) on floats."""
    s00 = s01 = s02 = s11 = s12 = s22 = 0.0
    for (x, y, z), wi in zip(u, w):
        wx, wy = wi * x, wi * y
        s00 += wx * x
        s01 += wx * y
        s02 += wx * z
        s11 += wy * y
        s12 += wy * z
        s22 += wi * z * z
    m = (s00 + s11 + s22) / 3.0
    k00, k11, k22 = s00 - m, s11 - m, s22 - m
    p = (k00 * k00 + k11 * k11 + k22 * k22 + 2.0 * (s01 * s01 + s02 * s02 + s12 * s12)) / 6.0
    if not p > 0.0:
        return (1.0, 0.0, 0.0)  # S = c I (no measurements): every vector is an eigenvector
    det_k = (k00 * (k11 * k22 - s12 * s12) - s01 * (s01 * k22 - s12 * s02)
             + s02 * (s01 * s12 - k11 * s02))
    ratio = min(max(0.5 * det_k / (p * sqrt(p)), -1.0), 1.0)
    shift = m + 2.0 * sqrt(p) * math.cos(math.acos(ratio) / 3.0 + 2.0 * math.pi / 3.0)
    d0, d1, d2 = s00 - shift, s11 - shift, s22 - shift
    # Columns of adj(S - shift I) = cross products of its rows (symmetric, so rows = columns).
    c0 = (d1 * d2 - s12 * s12, s12 * s02 - s01 * d2, s01 * s12 - d1 * s02)
    c1 = (c0[1], d0 * d2 - s02 * s02, s02 * s01 - d0 * s12)
    c2 = (c0[2], c1[2], d0 * d1 - s01 * s01)
    n0 = c0[0] * c0[0] + c0[1] * c0[1] + c0[2] * c0[2]
    n1 = c1[0] * c1[0] + c1[1] * c1[1] + c1[2] * c1[2]
    n2 = c2[0] * c2[0] + c2[1] * c2[1] + c2[2] * c2[2]
    # The largest column, the first of equals (np.argmax); NaN norms compare False.
    best = c2 if n2 > n0 and n2 > n1 else c1 if n1 > n0 else c0
    x, y, z = _normalized(*best)
    return _normalized(c0[0] * x + c1[0] * y + c2[0] * z, c0[1] * x + c1[1] * y + c2[1] * z,
                       c0[2] * x + c1[2] * y + c2[2] * z)


def gauss_newton(meas: Sequence[Measurement], start: Vec) -> Vec:
    """solvers.ml: Gauss-Newton on the tangent plane from `start`, same iterates and stopping rule."""
    sx, sy, sz = start
    for _ in range(ML_MAX_ITERATIONS):
        (f00, f01, f11), g0, g1, _, (e1, e2) = linearize(meas, (sx, sy, sz))
        det = f00 * f11 - f01 * f01
        if det > 0.0:
            st0 = (f11 / det) * g0 + (-f01 / det) * g1
            st1 = (-f01 / det) * g0 + (f00 / det) * g1
            # An overflow gives a zero step (the array code's np.where(isfinite(step), step, 0)).
            if not isfinite(st0):
                st0 = 0.0
            if not isfinite(st1):
                st1 = 0.0
        else:
            st0 = st1 = 0.0  # singular F: the inf inverse gives a non-finite, hence zero, step
        x = sx + (e1[0] * st0 + e2[0] * st1)
        y = sy + (e1[1] * st0 + e2[1] * st1)
        z = sz + (e1[2] * st0 + e2[2] * st1)
        norm = sqrt(x * x + y * y + z * z)
        sx, sy, sz = (x / norm, y / norm, z / norm) if norm != 0.0 else (_NAN, _NAN, _NAN)
        if not sqrt(st0 * st0 + st1 * st1) > ML_STEP_TOLERANCE:
            break
    return sx, sy, sz


def solve(name: str, meas: Sequence[Measurement], u: Sequence[Vec]) -> Vec:
    """Run solver `name` on the used measurements (all weights > 0); u are their E-vectors."""
    if name == "seed_lsq":
        return seed_lsq(u)
    start = eigen(u, [m[10] for m in meas])
    if name == "eigen":
        return start
    return gauss_newton(meas, start)


# ----------------------------------------------------------------- kernels.solve_arrays
def argmax_nan_first(values: Sequence[float]) -> int:
    """np.argmax: the first NaN if there is one, else the first maximum."""
    best = 0
    for k, v in enumerate(values):
        if v != v:
            return k
        if v > values[best]:
            best = k
    return best


def reciprocal_condition(f00: float, f01: float, f11: float) -> float:
    """information.reciprocal_condition of a symmetric 2x2 matrix."""
    tr = f00 + f11
    det = f00 * f11 - f01 * f01
    lmax = 0.5 * tr + _sqrt(max(0.25 * tr * tr - det, 0.0))
    if lmax == 0.0 or not isfinite(lmax):
        return 0.0  # the array code's 0/0 or x/inf: not a positive finite ratio
    rc = (det / lmax) / lmax
    return rc if isfinite(rc) and rc > 0.0 else 0.0


def solve_outliers(name: str, meas: Sequence[Measurement], u: Sequence[Vec],
                   chi2_limits: Sequence[float]) -> tuple[Vec, list[int], tuple[float, float, float],
                                                          float, tuple[Vec, Vec], list[int]]:
    """Solver + chi-squared rejection of the worst measurement until the test passes.

    Returns s, the indices of the used measurements, F at s, chi2, the tangent basis at s and the
    rejected indices (in rejection order).  chi2_limits is indexed by max(dof, 0).
    """
    used = [k for k, m in enumerate(meas) if m[10] > 0.0]
    rejected: list[int] = []
    while True:
        if len(used) == len(meas):  # the common case: no copies
            um, uu = meas, u
        else:
            um, uu = [meas[k] for k in used], [u[k] for k in used]
        s = solve(name, um, uu)
        f, _, _, chi2, basis = linearize(um, s)
        if not chi2 > chi2_limits[max(len(used) - 2, 0)]:
            return s, used, f, chi2, basis, rejected
        # Worst = largest leverage-corrected standardized residual w r^2 / (1 - h).
        i00, i01, i11 = _inverse_2x2(*f)
        e1, e2 = basis
        scores = []
        for m in um:
            j0, j1, r = _jacobian_residual(m, s, e1, e2)
            wk = m[10]
            lev = wk * (j0 * (i00 * j0 + i01 * j1) + j1 * (i01 * j0 + i11 * j1))
            scores.append(wk * r * r / max(1.0 - lev, 1e-12))
        rejected.append(used.pop(argmax_nan_first(scores)))


def covariance(basis: tuple[Vec, Vec], f: tuple[float, float, float]) -> list[float]:
    """information.covariance B F^-1 B^T, row-major 9 values (NaN/inf where F is singular)."""
    i00, i01, i11 = _inverse_2x2(*f)
    (e1x, e1y, e1z), (e2x, e2y, e2z) = basis
    tx0, tx1 = e1x * i00 + e2x * i01, e1x * i01 + e2x * i11
    ty0, ty1 = e1y * i00 + e2y * i01, e1y * i01 + e2y * i11
    tz0, tz1 = e1z * i00 + e2z * i01, e1z * i01 + e2z * i11
    return [tx0 * e1x + tx1 * e2x, tx0 * e1y + tx1 * e2y, tx0 * e1z + tx1 * e2z,
            ty0 * e1x + ty1 * e2x, ty0 * e1y + ty1 * e2y, ty0 * e1z + ty1 * e2z,
            tz0 * e1x + tz1 * e2x, tz0 * e1y + tz1 * e2y, tz0 * e1z + tz1 * e2z]


def azimuth_elevation(s: Vec, cov: Sequence[float]) -> tuple[float, float, float, float]:
    """geometry.azimuth_elevation + information.azimuth_elevation_stddev: az, el, sd_az, sd_el."""
    x, y, z = s
    norm = sqrt(x * x + y * y + z * z)
    el = math.asin(min(max(z / norm, -1.0), 1.0)) if norm != 0.0 else _NAN
    hsq = x * x + y * y
    if hsq < _TINY:  # NaN stays NaN, as with np.maximum
        hsq = _TINY
    g0, g1 = -y / hsq, x / hsq
    # The zero third component still multiplies: 0 * inf must give NaN as in the array code.
    var_az = (g0 * (cov[0] * g0 + cov[1] * g1 + cov[2] * 0.0)
              + g1 * (cov[3] * g0 + cov[4] * g1 + cov[5] * 0.0)
              + 0.0 * (cov[6] * g0 + cov[7] * g1 + cov[8] * 0.0))
    return atan2(y, x), el, _sqrt(var_az), _sqrt(cov[8] / hsq)


def rotate(r: Sequence[Sequence[float]], v: Vec) -> Vec:
    """R v."""
    return (r[0][0] * v[0] + r[0][1] * v[1] + r[0][2] * v[2],
            r[1][0] * v[0] + r[1][1] * v[1] + r[1][2] * v[2],
            r[2][0] * v[0] + r[2][1] * v[1] + r[2][2] * v[2])


def rotate_transposed(r: Sequence[Sequence[float]], v: Vec) -> Vec:
    """R^T v (= v R for a row vector)."""
    return (v[0] * r[0][0] + v[1] * r[1][0] + v[2] * r[2][0],
            v[0] * r[0][1] + v[1] * r[1][1] + v[2] * r[2][1],
            v[0] * r[0][2] + v[1] * r[1][2] + v[2] * r[2][2])


def matrix_from_quaternion(q: Sequence[float]) -> tuple[Vec, Vec, Vec]:
    """geometry.matrix_from_quaternion for one (x, y, z, w), same validation message."""
    x, y, z, w = (float(c) for c in q)
    norm = sqrt(x * x + y * y + z * z + w * w)
    if not isfinite(norm) or norm == 0.0:
        raise ValueError("orientation: quaternion must be finite and non-zero")
    x, y, z, w = x / norm, y / norm, z / norm, w / norm
    return ((1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)),
            (2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)),
            (2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)))
