"""Fisher information, covariance, CRLB, NEES, chi2 quantiles."""

from __future__ import annotations

import math

import numpy as np
import pytest

from polsun_core import geometry as g
from polsun_core import information as info
from polsun_core import sensor_model as sm
from polsun_core.solvers import solve


def _trials(rng, count, n, sigma_u):
    az = np.radians(np.r_[0.0, np.arange(n - 1) * 360.0 / (n - 1)])
    el = np.radians(np.r_[90.0, np.full(n - 1, 45.0)])
    m = g.mount_matrix(az, el)
    a = np.broadcast_to(m[:, 0], (count, n, 3))
    b = np.broadcast_to(m[:, 1], (count, n, 3))
    suns = g.from_azimuth_elevation(rng.uniform(-np.pi, np.pi, count), rng.uniform(0.2, 1.3, count))
    phi_true = np.stack([g.phi_from_sun(s, az, el) for s in suns])
    d = np.full((count, n), 0.5)
    alpha = np.radians(45.0)
    u1, u2 = sm.forward(phi_true, d, alpha)
    u1 = u1 + rng.normal(0, sigma_u, u1.shape)
    u2 = u2 + rng.normal(0, sigma_u, u2.shape)
    inv = sm.inverse(u1, u2, alpha)
    sigma = np.sqrt(sm.phi_variance(u1, u2, alpha, sigma_u))
    sigma_true = np.sqrt(sm.phi_variance_eq5(phi_true, d, alpha, sigma_u))
    return a, b, suns, inv.phi, sigma, sigma_true


def test_nees_of_ml_averages_two_and_error_matches_crlb():
    rng = np.random.default_rng(2024)
    a, b, suns, phi, sigma, sigma_true = _trials(rng, 3000, 6, 0.003)
    w = 1.0 / sigma**2
    s = solve("ml", a, b, phi, w)
    _, jac, _ = info.residuals(phi, a, b, s)
    f = info.fisher_information(jac, w)
    nees = info.nees(s, suns, f)
    assert 1.85 < float(np.mean(nees)) < 2.15
    err2 = np.arctan2(np.linalg.norm(np.cross(s, suns), axis=1), np.abs(np.sum(s * suns, axis=1))) ** 2
    bound = info.crlb(suns, a, b, sigma_true)
    assert 0.9 < math.sqrt(np.mean(err2) / np.mean(bound)) < 1.1


def test_covariance_is_rank_two_and_tangent():
    rng = np.random.default_rng(3)
    a, b, _suns, phi, sigma, _ = _trials(rng, 5, 6, 0.003)
    s = solve("ml", a, b, phi, 1.0 / sigma**2)
    _, jac, basis = info.residuals(phi, a, b, s)
    cov = info.covariance(basis, info.fisher_information(jac, 1.0 / sigma**2))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", cov, s), 0.0, atol=1e-18)
    np.testing.assert_allclose(cov, np.swapaxes(cov, 1, 2), atol=1e-20)
    eig = np.linalg.eigvalsh(cov)
    assert np.all(eig[:, 0] < 1e-12 * eig[:, 2]) and np.all(eig[:, 1] > 0)


def test_azimuth_elevation_stddev_matches_sampled_propagation():
    # Oracle: sample directions from the covariance and measure az/el spread directly.
    rng = np.random.default_rng(4)
    s = g.from_azimuth_elevation(0.8, 0.6)
    basis = info.tangent_basis(s)
    f = np.array([[4e6, 1e6], [1e6, 2e6]])
    cov = info.covariance(basis, f)
    az_sd, el_sd = info.azimuth_elevation_stddev(s, cov)
    e = rng.multivariate_normal([0, 0], np.linalg.inv(f), 200000)
    p = s + e @ basis.T
    az, el = g.azimuth_elevation(p)
    assert float(az_sd) == pytest.approx(np.std(az), rel=0.02)
    assert float(el_sd) == pytest.approx(np.std(el), rel=0.02)


def test_tangent_basis_is_orthonormal_and_perpendicular():
    rng = np.random.default_rng(5)
    s = rng.normal(size=(100, 3))
    s /= np.linalg.norm(s, axis=1, keepdims=True)
    s[0] = [0, 0, 1]
    s[1] = [1, 0, 0]
    basis = info.tangent_basis(s)
    np.testing.assert_allclose(np.einsum("nij,nik->njk", basis, basis),
                               np.broadcast_to(np.eye(2), (100, 2, 2)),
                               atol=1e-15)
    np.testing.assert_allclose(np.einsum("nij,ni->nj", basis, s), 0.0, atol=1e-15)


def test_reciprocal_condition_of_2x2():
    f = np.array([[[3.0, 1.0], [1.0, 2.0]], [[1.0, 1.0], [1.0, 1.0]]])
    eig = np.linalg.eigvalsh(f[0])
    np.testing.assert_allclose(info.reciprocal_condition(f), [eig[0] / eig[1], 0.0], atol=1e-15)


@pytest.mark.parametrize(("p", "dof", "expected"),
                         [(0.95, 2, 5.991464547107979), (0.999, 1, 10.827566170662733),
                          (0.99, 10, 23.209251158954356), (0.999, 40, 73.40195751899103)])
def test_chi2_quantile_matches_tables(p, dof, expected):
    assert info.chi2_quantile(p, dof) == pytest.approx(expected, rel=1e-8)


def _tangent_case(rng, count):
    """Estimates s, an orthonormal tangent basis built from a random vector (not tangent_basis),
    SPD 2x2 covariances P and the published C = B P B^T (rank 2)."""
    s = rng.normal(size=(count, 3))
    s /= np.linalg.norm(s, axis=1, keepdims=True)
    e1 = np.cross(s, rng.normal(size=(count, 3)))
    e1 /= np.linalg.norm(e1, axis=1, keepdims=True)
    basis = np.stack([e1, np.cross(s, e1)], axis=-1)
    root = rng.normal(size=(count, 2, 2)) * 10.0 ** rng.uniform(-4, -2, (count, 1, 1))
    p = root @ np.swapaxes(root, 1, 2) + 1e-10 * np.eye(2)
    return s, basis, p, basis @ p @ np.swapaxes(basis, 1, 2)


def test_nees_from_covariance_equals_the_pseudo_inverse_form():
    # Oracle: e^T C^+ e with numpy's pseudo-inverse of the 3x3 C, e the truth's tangent part.
    rng = np.random.default_rng(17)
    s, basis, _, cov = _tangent_case(rng, 200)
    truth = s + np.einsum("nij,nj->ni", basis, rng.normal(0.0, 0.01, (200, 2)))
    truth /= np.linalg.norm(truth, axis=1, keepdims=True)
    e = truth - np.sum(truth * s, axis=1, keepdims=True) * s
    expected = [ek @ np.linalg.pinv(c, rcond=1e-9, hermitian=True) @ ek for ek, c in zip(e, cov)]
    got = info.nees_from_covariance(s, truth, cov.reshape(200, 9))
    np.testing.assert_allclose(got, expected, rtol=1e-7)
    # Axial: the truth on the other side gives the same NEES; one cycle works unbatched.
    np.testing.assert_allclose(info.nees_from_covariance(s, -truth, cov), got, rtol=1e-12)
    one = float(info.nees_from_covariance(s[0], truth[0], cov[0].ravel()))
    assert one == pytest.approx(got[0], rel=1e-12)


def test_nees_from_covariance_is_chi2_with_two_dof_on_sampled_errors():
    # Monte Carlo: tangent errors drawn from each P; the NEES must average 2 and exceed the 95 %
    # quantile of chi2(2) (5.991) in 5 % of the draws.
    rng = np.random.default_rng(18)
    count = 20000
    s, basis, p, cov = _tangent_case(rng, count)
    err = np.einsum("nij,nj->ni", np.linalg.cholesky(p), rng.normal(size=(count, 2)))
    truth = s + np.einsum("nij,nj->ni", basis, err)
    truth /= np.linalg.norm(truth, axis=1, keepdims=True)
    nees = info.nees_from_covariance(s, truth, cov.reshape(count, 9))
    assert 1.95 < float(np.mean(nees)) < 2.05
    assert 0.045 < float(np.mean(nees > 5.991)) < 0.055
