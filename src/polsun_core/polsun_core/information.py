"""Measurement model of the sun direction, Fisher information, covariance, CRLB, degeneracy.

A measurement is a sensor's rows a = x_A, b = y_A (head frame) and its polarization angle phi;
the model predicts phi(s) = atan2(b.s, a.s) (axial, period pi).  The sun s lives on the unit
sphere; errors and information are expressed on its 2-D tangent plane with basis B(s) (3x2).
All functions broadcast over leading batch axes; per-measurement weights w = 1/sigma_phi^2 and
w = 0 marks a measurement that is not used.
"""

from __future__ import annotations

import functools
import math
from statistics import NormalDist
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike

from polsun_core.geometry import wrap_half_turn
from polsun_core.model_error import chi2_upper_quantile
from polsun_core.sky import BerrySky, BerryViews, RayleighSky, SkyModel, Zenith, berry_angles, berry_views

_TINY = 1e-300


def tangent_basis(s: np.ndarray) -> np.ndarray:
    """Orthonormal basis (..., 3, 2) of the plane perpendicular to unit vector(s) s (..., 3)."""
    s = np.asarray(s, dtype=float)
    x, y, z = s[..., 0], s[..., 1], s[..., 2]
    # e1 = s x (axis least aligned with s), written out per component: np.cross and stacking
    # candidate vectors are slow on many small vectors.
    ax, ay, az = np.abs(x), np.abs(y), np.abs(z)
    first = (ax <= ay) & (ax <= az)
    second = ay <= az
    zero = np.zeros_like(x)
    e1x = np.where(first, zero, np.where(second, -z, y))
    e1y = np.where(first, z, np.where(second, zero, -x))
    e1z = np.where(first, -y, np.where(second, x, zero))
    norm = np.sqrt(e1x * e1x + e1y * e1y + e1z * e1z)
    e1x, e1y, e1z = e1x / norm, e1y / norm, e1z / norm
    basis = np.empty((*s.shape, 2))
    basis[..., 0, 0], basis[..., 1, 0], basis[..., 2, 0] = e1x, e1y, e1z
    basis[..., 0, 1] = y * e1z - z * e1y
    basis[..., 1, 1] = z * e1x - x * e1z
    basis[..., 2, 1] = x * e1y - y * e1x
    return basis


def predict(a: np.ndarray, b: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Predicted phi (..., n) for sun s (..., 3) and its gradient d phi / d s (..., n, 3)."""
    p = np.einsum("...ij,...j->...i", a, s)
    q = np.einsum("...ij,...j->...i", b, s)
    # rho^2 = sin^2(sun, view direction); a sensor looking at the sun has no phi.
    rho2 = np.maximum(p * p + q * q, _TINY)
    grad = (p[..., None] * b - q[..., None] * a) / rho2[..., None]
    return np.arctan2(q, p), grad


def _project(rows: np.ndarray, v: np.ndarray) -> np.ndarray:
    """rows . v per row: rows (..., n, 3), or (n, 3) shared by every v (..., 3); shape (..., n).

    The shared form is one matrix product, which is what makes the batch path fast.
    """
    if rows.ndim == 2:
        return v @ rows.T
    return np.einsum("...ij,...j->...i", rows, v)


def residuals(phi: np.ndarray, a: np.ndarray, b: np.ndarray, s: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Axial residuals phi - phi(s) in (-pi/2, pi/2], tangent Jacobian J (..., n, 2), basis B.

    a, b may also be (n, 3) rows shared by all leading axes of phi and s.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    p = _project(a, s)
    q = _project(b, s)
    rho2 = np.maximum(p * p + q * q, _TINY)
    basis = tangent_basis(s)
    # The gradient of `predict` is (p b - q a) / rho^2 = (z x s) / rho^2 with the view
    # direction z = a x b; on the basis (e1, e2 = s x e1) that is (z.e2, -z.e1) / rho^2.
    z = np.cross(a, b)
    jac = np.empty((*rho2.shape, 2))
    jac[..., 0] = _project(z, basis[..., 1]) / rho2
    jac[..., 1] = -_project(z, basis[..., 0]) / rho2
    return wrap_half_turn(phi - np.arctan2(q, p)), jac, basis


class ModelResiduals(NamedTuple):
    """`model_residuals`: residual r (..., n), Jacobian J (..., n, 2) on basis B (..., 3, 2), the
    model's degree d (..., n) and, when asked for, dφ/dδ (..., n) per rad (zeros for Rayleigh)."""

    residual: np.ndarray
    jacobian: np.ndarray
    basis: np.ndarray
    degree: np.ndarray
    delta_derivative: np.ndarray | None


def model_residuals(model: SkyModel, phi: np.ndarray, a: np.ndarray, b: np.ndarray, s: np.ndarray,
                    zenith: Zenith = (0.0, 0.0, 1.0), views: BerryViews | None = None,
                    delta: ArrayLike | None = None, with_delta: bool = False) -> ModelResiduals:
    """`residuals` under a sky model (polsun_core.sky), both analytic.

    Rayleigh takes the path above (the exact special case), the Berry model sky.berry_angles;
    `views` (sky.berry_views of these rows and `zenith`) saves recomputing what does not depend
    on the sun, `delta` (rad, one per sun) replaces the model's neutral-point distance.
    """
    if isinstance(model, RayleighSky):
        r, jac, basis = residuals(phi, a, b, s)
        sin_sq = 1.0 - np.clip(np.sum(np.cross(a, b) * np.asarray(s)[..., None, :], axis=-1), -1, 1) ** 2
        return ModelResiduals(r, jac, basis, model.max_degree_of_polarization * sin_sq / (2.0 - sin_sq),
                              np.zeros(r.shape) if with_delta else None)
    if not isinstance(model, BerrySky):
        raise TypeError(f"model_residuals: no Jacobian for {type(model).__name__}")
    basis = tangent_basis(s)
    angle = math.radians(model.neutral_point_distance_deg) if delta is None else delta
    predicted, modulus, jac, d_delta = berry_angles(berry_views(a, b, zenith) if views is None else views,
                                                    s, basis, angle, with_delta)
    degree = model.max_degree_of_polarization * modulus / (2.0 - modulus)
    return ModelResiduals(wrap_half_turn(phi - predicted), jac, basis, degree, d_delta)


def model_error_variance(degree: np.ndarray, model_error: float) -> np.ndarray:
    """Variance (rad²) of the sky model's angle error at sensors whose model degree (d_max = 1)
    is `degree`: (model_error / d)².

    Why 1/d: a model error is an error of the polarization field w, whose angle is ½ arg w;
    a fixed error of w turns the angle by ~1/|w|. Rayleigh against Berry (δ = 20°) bears this
    out: the angle difference times Rayleigh's d is 0.25–1.4° from 20° to 160° from the sun
    (bench/sky_accuracy.py --model-error-profile), where the difference itself runs from
    0.26° to 11°. So `model_error` is the error at d = 1, i.e. 90° from the sun. Not capped at
    the spread of a uniform angle: where the model's φ turns fastest (|dφ/ds| ~ 1/ρ at a
    distance ρ from the sun, d ~ ρ²) the weight must vanish faster than the Jacobian grows,
    or an estimate sitting on a sensor's view would claim that sensor's infinite information.
    """
    d = np.maximum(np.asarray(degree, dtype=float), 1e-12)
    return (model_error / d) ** 2


def fisher_information(jac: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """F = sum_i w_i J_i^T J_i on the tangent plane; shape (..., 2, 2)."""
    j0, j1 = jac[..., 0], jac[..., 1]
    wj0 = weight * j0
    wj1 = weight * j1
    f = np.empty((*np.broadcast_shapes(j0.shape, np.shape(weight))[:-1], 2, 2))
    f[..., 0, 0] = np.einsum("...n,...n->...", wj0, j0)
    f[..., 0, 1] = f[..., 1, 0] = np.einsum("...n,...n->...", wj0, j1)
    f[..., 1, 1] = np.einsum("...n,...n->...", wj1, j1)
    return f


def inverse_2x2(f: np.ndarray) -> np.ndarray:
    """Closed-form inverse of symmetric 2x2 matrices (..., 2, 2); inf where singular."""
    det = f[..., 0, 0] * f[..., 1, 1] - f[..., 0, 1] * f[..., 1, 0]
    adj = np.empty(np.shape(f))
    adj[..., 0, 0], adj[..., 0, 1] = f[..., 1, 1], -f[..., 0, 1]
    adj[..., 1, 0], adj[..., 1, 1] = -f[..., 1, 0], f[..., 0, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = adj / det[..., None, None]
    return np.where((det > 0.0)[..., None, None], inv, np.inf)


def reciprocal_condition(f: np.ndarray) -> np.ndarray:
    """lambda_min / lambda_max of symmetric PSD 2x2 matrices (0 when singular or non-finite)."""
    return reciprocal_condition_of(f[..., 0, 0], f[..., 0, 1], f[..., 1, 1])


def reciprocal_condition_of(f00: np.ndarray, f01: np.ndarray, f11: np.ndarray) -> np.ndarray:
    """`reciprocal_condition` of the symmetric 2x2 matrices with these components."""
    tr = f00 + f11
    det = f00 * f11 - f01 * f01
    with np.errstate(invalid="ignore", divide="ignore"):
        root = np.sqrt(np.maximum(0.25 * tr * tr - det, 0.0))
        lmax = 0.5 * tr + root
        # det / lmax is the accurate form of the small eigenvalue.
        rc = (det / lmax) / lmax
    return np.where(np.isfinite(rc) & (rc > 0.0), rc, 0.0)


def covariance(basis: np.ndarray, f: np.ndarray) -> np.ndarray:
    """3x3 covariance (rank 2) of the unit sun vector, B F^-1 B^T; shape (..., 3, 3)."""
    with np.errstate(invalid="ignore"):  # inf * 0 where F is singular
        return basis @ inverse_2x2(f) @ np.swapaxes(basis, -1, -2)


def azimuth_elevation_stddev(s: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """First-order stddev of azimuth atan2(y, x) and elevation asin(z) from the 3x3 covariance."""
    x, y = s[..., 0], s[..., 1]
    hsq = np.maximum(x * x + y * y, _TINY)
    g_az = np.stack((-y / hsq, x / hsq, np.zeros_like(x)), axis=-1)
    var_az = np.einsum("...i,...ij,...j->...", g_az, cov, g_az)
    # d(asin z) = dz / sqrt(1 - z^2); 1 - z^2 = x^2 + y^2 on the sphere.
    var_el = cov[..., 2, 2] / hsq
    return np.sqrt(var_az), np.sqrt(var_el)


def crlb(sun: np.ndarray, a: np.ndarray, b: np.ndarray, phi_stddev: np.ndarray) -> np.ndarray:
    """Cramer-Rao bound of the direction: trace F^-1 (rad^2, expected squared angular error).

    Evaluate it at the TRUE sun with phi_stddev from the sensor model at the true phi and d.
    """
    _, grad = predict(a, b, sun)
    f = fisher_information(grad @ tangent_basis(sun), 1.0 / np.asarray(phi_stddev) ** 2)
    inv = inverse_2x2(f)
    return inv[..., 0, 0] + inv[..., 1, 1]


def crlb_model(model: SkyModel, sun: np.ndarray, a: np.ndarray, b: np.ndarray,
               phi_stddev: np.ndarray, zenith: Zenith = (0.0, 0.0, 1.0)) -> np.ndarray:
    """`crlb` under a sky model: trace F⁻¹ (rad²) with F = Σ J_iᵀ J_i / σ_i² of the model's
    E-vector field at the TRUE sun (the Berry model's bound for BerrySky; δ known)."""
    jac = model_residuals(model, np.zeros(np.shape(phi_stddev)), a, b, sun, zenith).jacobian
    inv = inverse_2x2(fisher_information(jac, 1.0 / np.asarray(phi_stddev) ** 2))
    return inv[..., 0, 0] + inv[..., 1, 1]


def nees(estimate: np.ndarray, truth: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Normalised estimation error squared e^T F e (2 DOF) with e on the estimate's tangent plane."""
    basis = tangent_basis(estimate)
    # Align the sign first: the direction is axial as far as phi is concerned.
    sign = np.where(np.einsum("...i,...i->...", estimate, truth) < 0.0, -1.0, 1.0)
    e = np.einsum("...ij,...i->...j", basis, sign[..., None] * truth)
    return np.einsum("...i,...ij,...j->...", e, f, e)


def nees_from_covariance(estimate: np.ndarray, truth: np.ndarray, covariance: np.ndarray) -> np.ndarray:
    """`nees` with F from a published rank-2 covariance C (..., 9) or (..., 3, 3) of the unit vector.

    C = B P B^T lives on the estimate's tangent plane, so B^T C B is P (2x2) and e^T P^-1 e the
    NEES (2 DOF); the pseudo-inverse of C is not needed.
    """
    estimate = np.asarray(estimate, dtype=float)
    basis = tangent_basis(estimate)
    c = np.reshape(covariance, (*estimate.shape[:-1], 3, 3))
    return nees(estimate, truth, inverse_2x2(np.swapaxes(basis, -1, -2) @ c @ basis))


def _regularized_gamma_p(a: float, x: float) -> float:
    """P(a, x), series for x < a + 1, Lentz continued fraction otherwise."""
    if x <= 0.0:
        return 0.0
    log_front = a * math.log(x) - x - math.lgamma(a)
    if x < a + 1.0:
        term = total = 1.0 / a
        k = a
        while abs(term) > abs(total) * 1e-16:
            k += 1.0
            term *= x / k
            total += term
        return total * math.exp(log_front)
    b = x + 1.0 - a
    c = 1.0 / 1e-300
    d = 1.0 / b
    h = d
    for i in range(1, 500):
        an = -i * (i - a)
        b += 2.0
        d = an * d + b
        d = 1e-300 if abs(d) < 1e-300 else d
        c = b + an / c
        c = 1e-300 if abs(c) < 1e-300 else c
        d = 1.0 / d
        step = d * c
        h *= step
        if abs(step - 1.0) < 1e-16:
            break
    return 1.0 - h * math.exp(log_front)


@functools.lru_cache(maxsize=1024)
def chi2_quantile(probability: float, dof: int) -> float:
    """x with P(chi2_dof <= x) = probability (bisection on the regularized gamma function;
    remembered, as every estimator asks for the same few)."""
    lo, hi = 0.0, max(1.0, 4.0 * dof)
    while _regularized_gamma_p(0.5 * dof, 0.5 * hi) < probability:
        hi *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        if _regularized_gamma_p(0.5 * dof, 0.5 * mid) < probability:
            lo = mid
        else:
            hi = mid
        if hi - lo <= 1e-12 * hi:
            break
    return 0.5 * (lo + hi)


EXACT_CHI2_DOF = 100
"""dof up to which `chi2_limit` is the exact quantile; beyond, Wilson–Hilferty's."""


def chi2_limit(probability: float, dof: int) -> float:
    """`chi2_quantile`, exact up to EXACT_CHI2_DOF dof; beyond, Wilson–Hilferty's
    (model_error.chi2_upper_quantile, within 1 % from 10 dof), whose cost does not grow with
    the dof: a camera's frame has thousands."""
    if dof <= EXACT_CHI2_DOF:
        return chi2_quantile(probability, dof)
    return float(chi2_upper_quantile(float(dof), NormalDist().inv_cdf(probability)))
