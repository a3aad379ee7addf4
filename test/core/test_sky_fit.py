"""The estimator's side of the sky models: predicted angles and their derivatives (polsun_core.sky),
the model's residuals, ML and CRLB (information, solvers), the sky fit (polsun_core.sky_fit)."""
from __future__ import annotations

import math
from statistics import NormalDist

import numpy as np
import pytest

from polsun_core import geometry as g
from polsun_core import information as info
from polsun_core import sensor_model as sm
from polsun_core.head import HeadGeometry
from polsun_core.sky import BerrySky, RayleighSky, SkyModel, berry_angles, berry_views, predicted_angles
from polsun_core.sky_fit import (
    CLOUD_REFERENCE_DEGREE,
    Degrees,
    SkyFit,
    SkyFitConfig,
    delta_share,
    shared_error_terms,
)
from polsun_core.sky_window import clamped_square_error
from polsun_core.solvers import e_vectors, eigen, ml, ml_model

HEAD = HeadGeometry.from_degrees(range(6), [0, 0, 72, 144, 216, 288], [90, 60, 60, 60, 60, 60])
A, B = HEAD.rows[:, 0], HEAD.rows[:, 1]


def _suns(count, seed, low_deg=5.0, high_deg=80.0):
    rng = np.random.default_rng(seed)
    return g.from_azimuth_elevation(rng.uniform(-math.pi, math.pi, count),
                                    np.radians(rng.uniform(low_deg, high_deg, count)))


def _angle_deg(s, t):
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(s, t), axis=-1), np.abs(np.sum(s * t, axis=-1))))


def test_rayleigh_predicted_angle_is_the_seeds_phi_of_the_sun():
    suns = _suns(200, 1)
    phi, degree = predicted_angles(RayleighSky(0.7), suns, A, B)
    expected = np.stack([g.phi_from_sun(s, HEAD.mount_azimuth, HEAD.mount_elevation) for s in suns])
    np.testing.assert_allclose(g.wrap_half_turn(phi - expected), 0.0, atol=1e-12)
    gamma_cos = np.cross(A, B) @ suns.T
    np.testing.assert_allclose(degree, 0.7 * (1 - gamma_cos.T**2) / (1 + gamma_cos.T**2), atol=1e-12)


def test_berry_predicted_angle_is_the_simulators_e_vector_in_the_sensor_frame():
    # The simulator's rule (head_sim): phi = atan2(-e_Ax, e_Ay) with e_A = M e.
    sky = BerrySky(0.6, 18.0)
    zenith = np.array([0.1, -0.2, 1.0]) / math.sqrt(1.05)  # a tilted head
    for sun in _suns(20, 2):
        phi, _ = predicted_angles(sky, sun, A, B, zenith)
        _, e = sky.polarization(sun, np.cross(A, B), zenith)
        e_a = np.einsum("nij,nj->ni", HEAD.rows, e)
        np.testing.assert_allclose(g.wrap_half_turn(phi - np.arctan2(-e_a[:, 0], e_a[:, 1])), 0.0,
                                   atol=1e-12)


STEP = 3e-5
"""rad, step of the central differences below, Richardson-extrapolated from h and 2h: their
truncation (~h⁴ φ⁽⁵⁾) and rounding (~1e-16 / h) stay below ~1e-10 of a unit derivative away from
the neutral points."""


def _richardson(f, h):
    """(4 D(h) − D(2h)) / 3 of the central difference D of f along a step h."""
    d1 = g.wrap_half_turn(f(h) - f(-h)) / (2 * h)
    d2 = g.wrap_half_turn(f(2 * h) - f(-2 * h)) / (4 * h)
    return (4 * d1 - d2) / 3


def central_jacobian(model: SkyModel, sun, a, b, basis, zenith=(0.0, 0.0, 1.0)):
    """The oracle: dφ/dt (..., n, 2) along the basis columns by central differences of φ from
    the model's E-vector field (predicted_angles, the simulator's path)."""
    def along(k):
        return lambda h: predicted_angles(model, sun + h * basis[..., k], a, b, zenith)[0]
    return np.stack([_richardson(along(k), STEP) for k in range(2)], axis=-1)


SQUARE_STEP = 1e-6
"""rad², step in q = δ² of the differences below."""


def central_square_derivative(delta_deg, sun, a, b, zenith=(0.0, 0.0, 1.0)):
    """The oracle: dφ/dq per rad², q = δ², by differences of predicted_angles in q: central and
    Richardson-extrapolated where q is 4 steps from 0, else one-sided (2 D(h) − D(2h), as φ is
    only defined for q ≥ 0)."""
    q = math.radians(delta_deg) ** 2

    def phi(dq):
        return predicted_angles(BerrySky(1.0, math.degrees(math.sqrt(q + dq))), sun, a, b, zenith)[0]
    if q >= 4 * SQUARE_STEP:
        return _richardson(phi, SQUARE_STEP)
    base = phi(0.0)
    one, two = (g.wrap_half_turn(phi(k * SQUARE_STEP) - base) / (k * SQUARE_STEP) for k in (1, 2))
    return 2 * one - two


def _random_cycles(count, seed):
    """Random rows of 6 sensors (views over the whole sphere), suns of either sign and tilted
    verticals, one of each per cycle."""
    rng = np.random.default_rng(seed)
    rows = g.mount_matrix(rng.uniform(-math.pi, math.pi, (count, 6)),
                          rng.uniform(-1.2, math.pi / 2, (count, 6)))
    sun = rng.normal(size=(count, 3))
    zenith = rng.normal(size=(count, 3)) * [0.3, 0.3, 1.0]
    zenith *= np.where(zenith[:, 2:] < 0.0, -1.0, 1.0)
    return (rows[..., 0, :], rows[..., 1, :], sun / np.linalg.norm(sun, axis=1, keepdims=True),
            zenith / np.linalg.norm(zenith, axis=1, keepdims=True))


def test_rayleigh_central_differences_match_the_analytic_jacobian():
    # The oracle itself, where the exact Jacobian is known.
    suns = _suns(500, 3)
    basis = info.tangent_basis(suns)
    jac = central_jacobian(RayleighSky(), suns, A, B, basis)
    _, exact, _ = info.residuals(np.zeros((500, 6)), A, B, suns)
    np.testing.assert_allclose(jac, exact, atol=1e-6 * max(1.0, np.abs(exact).max()))


@pytest.mark.parametrize("delta", [0.0, 1.0, 10.0, 20.0, 40.0])
def test_berry_angles_are_the_simulators_and_their_derivatives_its_differences(delta):
    # Oracle: φ and d from the E-vector of BerrySky.polarization (predicted_angles), its
    # derivatives by central differences; random rows, verticals, suns above and below the
    # horizon, away from the neutral points (d > 0.05), where the differences hold to ~1e-10.
    a, b, suns, zenith = _random_cycles(3000, 20)
    basis = info.tangent_basis(suns)
    views = berry_views(a, b, zenith)
    phi, modulus, jac, d_delta = berry_angles(views, suns, basis, math.radians(delta), True)
    phi_ref, degree = predicted_angles(BerrySky(1.0, delta), suns, a, b, zenith)
    np.testing.assert_allclose(g.wrap_half_turn(phi - phi_ref)[degree > 1e-6], 0.0, atol=1e-12)
    np.testing.assert_allclose(modulus / (2.0 - modulus), degree, atol=1e-12)
    ok = degree > 0.05
    numeric = central_jacobian(BerrySky(1.0, delta), suns, a, b, basis, zenith)
    assert np.max((np.abs(jac - numeric) / np.maximum(1.0, np.abs(numeric)))[ok]) < 1e-8
    # dφ/d(δ²), also at δ = 0, where it is what moves a fit of δ away from single scattering;
    # one-sided there, its error ~ h² times the third derivative plus 1e-16 / h
    numeric = central_square_derivative(delta, suns, a, b, zenith)
    error = (np.abs(d_delta - numeric) / np.maximum(1.0, np.abs(numeric)))[ok]
    assert np.max(error) < (1e-8 if delta > 0.0 else 1e-6)
    assert np.median(np.abs(d_delta[ok])) > 0.01


@pytest.mark.parametrize("delta", [10.0, 20.0])
def test_berry_jacobian_matches_geodesic_differences_in_any_direction(delta):
    # Oracle: phi along the great circle cos(h) s + sin(h) t, a route the central differences
    # along the basis columns do not take, with a 10x larger step.
    sky = BerrySky(1.0, delta)
    suns = _suns(300, 4)
    rng = np.random.default_rng(5)
    c = rng.normal(size=(300, 2))
    c /= np.linalg.norm(c, axis=1, keepdims=True)
    res = info.model_residuals(sky, np.zeros((300, 6)), A, B, suns)
    t = np.einsum("nij,nj->ni", res.basis, c)
    h = 1e-4
    up, _ = predicted_angles(sky, math.cos(h) * suns + math.sin(h) * t, A, B)
    down, _ = predicted_angles(sky, math.cos(h) * suns - math.sin(h) * t, A, B)
    numeric = g.wrap_half_turn(up - down) / (2 * h)
    ok = res.degree > 0.05  # away from the neutral points, where phi turns fast
    err = np.abs(np.einsum("nki,ni->nk", res.jacobian, c) - numeric)[ok]
    assert err.max() < 1e-5 * max(1.0, np.abs(numeric[ok]).max())


def test_berry_with_no_neutral_point_split_is_rayleigh():
    # δ = 0: the analytic Berry field is single scattering, angle, degree and Jacobian (so the
    # δ fit loses nothing on a Rayleigh sky).
    a, b, suns, zenith = _random_cycles(1000, 6)
    phi = np.random.default_rng(7).uniform(-1.5, 1.5, (1000, 6))
    berry = info.model_residuals(BerrySky(0.7, 0.0), phi, a, b, suns, zenith, with_delta=True)
    rayleigh = info.model_residuals(RayleighSky(0.7), phi, a, b, suns)
    lit = rayleigh.degree > 1e-9  # not a view at the sun
    np.testing.assert_allclose(g.wrap_half_turn(berry.residual - rayleigh.residual)[lit], 0.0, atol=1e-12)
    np.testing.assert_allclose(berry.degree, rayleigh.degree, atol=1e-12)
    scale = np.maximum(1.0, np.abs(rayleigh.jacobian))
    np.testing.assert_allclose((berry.jacobian / scale)[lit], (rayleigh.jacobian / scale)[lit], atol=1e-11)


def test_zenith_sensor_does_not_see_the_neutral_points_move():
    # Symmetry: the zenith sensor sees the E-vector across the solar meridian whatever δ is.
    res = info.model_residuals(BerrySky(1.0, 20.0), np.zeros(6), A, B, _suns(50, 7), with_delta=True)
    np.testing.assert_allclose(res.delta_derivative[:, 0], 0.0, atol=1e-12)
    assert np.all(np.abs(res.delta_derivative[:, 1:]) > 1e-6)


def test_berry_singular_points_stay_finite_and_the_zenith_crossing_is_smooth():
    sky = BerrySky(1.0, 20.0)
    sun = g.from_azimuth_elevation(0.4, math.radians(30.0))
    points = sky.neutral_points(sun)
    # A sensor looking at a neutral point: d = 0 and a finite Jacobian.
    for name, p in points.items():
        look = np.cross(p, [0.3, -0.5, 0.8])
        a_row = look / np.linalg.norm(look)
        rows = np.array([[a_row, np.cross(p, a_row)]])  # a, b with a × b = p
        res = info.model_residuals(sky, np.zeros(1), rows[:, 0], rows[:, 1], sun)
        assert res.degree[0] < 1e-12, name
        assert np.all(np.isfinite(res.jacobian)), name
    # The Babinet point passes the zenith at a sun elevation of 70°: φ and its Jacobian are
    # continuous there, also for the zenith sensor looking at it.
    suns = g.from_azimuth_elevation(0.4, np.radians([70.0 - 1e-6, 70.0 + 1e-6]))
    near = [info.model_residuals(sky, np.zeros(6), A, B, sun) for sun in suns]
    ok = near[0].degree > 1e-3
    np.testing.assert_allclose(near[0].jacobian[ok], near[1].jacobian[ok], atol=1e-3)
    np.testing.assert_allclose(g.wrap_half_turn(near[0].residual - near[1].residual)[ok], 0.0, atol=1e-6)
    # The sun at the zenith: the meridian is arbitrary, the Jacobian finite.
    res = info.model_residuals(sky, np.zeros(6), A, B, np.array([0.0, 0.0, 1.0]))
    assert np.all(np.isfinite(res.jacobian))


def test_model_residuals_of_rayleigh_are_the_analytic_residuals():
    suns = _suns(50, 8)
    phi = np.random.default_rng(9).uniform(-1.5, 1.5, (50, 6))
    r, jac, _, degree, _ = info.model_residuals(RayleighSky(), phi, A, B, suns)
    r0, jac0, _ = info.residuals(phi, A, B, suns)
    np.testing.assert_array_equal(r, r0)
    np.testing.assert_array_equal(jac, jac0)
    np.testing.assert_allclose(degree, predicted_angles(RayleighSky(), suns, A, B)[1], atol=1e-12)


def test_model_error_variance_follows_one_over_degree():
    d = np.array([1.0, 0.5, 0.1, 0.0])
    var = info.model_error_variance(d, math.radians(1.0))
    np.testing.assert_allclose(np.sqrt(var[:3]), np.radians([1.0, 2.0, 10.0]))
    assert var[3] > 1e10  # no information at all where the model has no polarization
    assert not np.any(info.model_error_variance(d, 0.0))


def test_ml_model_recovers_a_noise_free_berry_sun_from_a_rayleigh_start():
    sky = BerrySky(1.0, 20.0)
    suns = _suns(200, 10)
    phi, degree = predicted_angles(sky, suns, A, B)
    # Weights as eq. 5 gives them (~d²). With equal weights a sensor near a neutral point can
    # put Rayleigh's start 17° off and Gauss-Newton into a local minimum (1 sun in 200 here).
    weight = degree**2
    start = ml(A, B, phi, weight, suns)  # Rayleigh's answer to Berry's angles: degrees off
    assert np.sqrt(np.mean(_angle_deg(start, suns) ** 2)) > 1.0
    s = ml_model(sky, A, B, phi, weight, start)
    assert np.max(_angle_deg(s, suns)) < 1e-5
    np.testing.assert_array_equal(ml_model(RayleighSky(), A, B, phi, weight, start),
                                  ml(A, B, phi, weight, start))
    # the residuals at the start, given (as the sky fit's weights computed them), save the first
    # linearisation and change nothing
    noisy = phi + np.random.default_rng(5).normal(0.0, 0.01, phi.shape)
    for model in (sky, RayleighSky()):
        there = info.model_residuals(model, noisy, A, B, start)
        np.testing.assert_array_equal(ml_model(model, A, B, noisy, weight, start, at_start=there[:3]),
                                      ml_model(model, A, B, noisy, weight, start))
        elsewhere = info.model_residuals(model, noisy, A, B, suns)  # taken, not recomputed
        assert not np.array_equal(ml_model(model, A, B, noisy, weight, start, at_start=elsewhere[:3]),
                                  ml_model(model, A, B, noisy, weight, start))


def _berry_voltages(suns, sigma, rng, delta=20.0):
    phi, degree = predicted_angles(BerrySky(0.6, delta), suns, A, B)
    u1, u2 = sm.forward(phi, degree, HEAD.unit_angle)
    return phi, degree, u1 + rng.normal(0, sigma, u1.shape), u2 + rng.normal(0, sigma, u2.shape)


def _measure(u1, u2, sigma):
    """φ, σ_φ², valid, and the degrees as the cloud test takes them."""
    inv = sm.inverse(u1, u2, HEAD.unit_angle)
    var = sm.phi_variance(u1, u2, HEAD.unit_angle, sigma)
    valid = np.isfinite(inv.phi) & np.isfinite(var)
    return inv.phi, var, valid, Degrees(np.where(valid, inv.degree, np.nan),
                                        sm.degree_variance(u1, u2, HEAD.unit_angle, sigma))


def test_berry_ml_meets_the_berry_crlb():
    # Oracle: the Cramer-Rao bound of the Berry measurement model at the true sun. (Its NEES
    # is the sky fit's business: plain ML's F claims unbounded information from a sensor at a
    # neutral point, see SkyFit._weights.)
    rng = np.random.default_rng(11)
    sigma = 0.002
    suns = _suns(3000, 12)
    phi_true, degree, u1, u2 = _berry_voltages(suns, sigma, rng)
    phi, var, used, _ = _measure(u1, u2, sigma)
    sky = BerrySky(1.0, 20.0)
    w = np.where(used, 1.0 / var, 0.0)
    start = ml(A, B, np.nan_to_num(phi), w, suns)
    s = ml_model(sky, A, B, np.nan_to_num(phi), w, start)
    bound = info.crlb_model(sky, suns, A, B, np.sqrt(sm.phi_variance_eq5(phi_true, degree, HEAD.unit_angle,
                                                                         sigma)))
    ratio = math.sqrt(np.mean(np.radians(_angle_deg(s, suns)) ** 2) / np.mean(bound))
    assert 0.95 < ratio < 1.08


def test_crlb_model_of_rayleigh_is_crlb():
    suns = _suns(100, 13)
    sd = np.full((100, 6), 0.01)
    a = np.broadcast_to(A, (100, 6, 3))
    b = np.broadcast_to(B, (100, 6, 3))
    np.testing.assert_allclose(info.crlb_model(RayleighSky(), suns, A, B, sd), info.crlb(suns, a, b, sd),
                               rtol=1e-12)


def _run_fit(config, suns_per_run, cycles, sigma, rng, delta=20.0):
    """(squared errors rad², NEES, fits) over runs of a static sun, fitted in batches of 20."""
    err2, nees, fits = [], [], []
    for sun in suns_per_run:
        fit = SkyFit(config, A, B)
        _, _, u1, u2 = _berry_voltages(np.broadcast_to(sun, (cycles, 3)), sigma, rng, delta)
        phi, var, valid, degree = _measure(u1, u2, sigma)
        start = ml(A, B, np.nan_to_num(phi), np.where(valid, 1.0 / np.where(valid, var, 1.0), 0.0),
                   np.broadcast_to(sun, (cycles, 3)) + 0.05)
        for k in range(0, cycles, 20):
            sl = slice(k, k + 20)
            res = fit.fit(phi[sl], var[sl], valid[sl], start[sl], degrees=degree.at(sl))
            truth = np.broadcast_to(sun, res["direction"].shape)
            err2.append(np.radians(_angle_deg(res["direction"], truth)) ** 2)
            basis = info.tangent_basis(res["direction"])
            e = np.einsum("nij,ni->nj", basis, np.sign(np.sum(res["direction"] * truth, -1))[:, None] * truth)
            c2 = np.einsum("nia,nij,njb->nab", basis, res["covariance"], basis)
            nees.append(np.einsum("na,nab,nb->n", e, np.linalg.inv(c2), e))
        fits.append(fit)
    return np.concatenate(err2), np.concatenate(nees), fits


def test_sky_fit_berry_is_accurate_and_honest_and_rayleigh_on_berry_is_honest():
    rng = np.random.default_rng(14)
    suns = _suns(12, 15, 10.0, 70.0)
    err2, nees, fits = _run_fit(SkyFitConfig(sky_model="berry"), suns, 100, 0.002, rng)
    assert 1.5 < nees.mean() < 2.4
    assert all(abs(f.state().neutral_point_distance_deg - 20.0)
               < 4 * f.state().neutral_point_distance_stddev_deg for f in fits)
    assert all(f.state().covariance_inflation < 1.3 for f in fits)
    err2_r, nees_r, _ = _run_fit(SkyFitConfig(sky_model="rayleigh"), suns, 100, 0.002, rng)
    assert err2_r.mean() > 10 * err2.mean()  # Rayleigh's model is wrong here ...
    assert nees_r.mean() < 3.5  # ... and its covariance says so (it would be ~50 without)
    plain = SkyFitConfig(sky_model="rayleigh", model_error_deg=0.0)
    _, nees_plain, fits_plain = _run_fit(plain, suns[:4], 40, 0.002, rng)
    assert nees_plain.mean() > 10
    # Without a model error the residuals exceed the noise model, and the covariance grows.
    assert max(f.state().covariance_inflation for f in fits_plain) > 2.0


def test_sky_fit_finds_the_neutral_point_distance():
    rng = np.random.default_rng(16)
    suns = _suns(3, 17, 10.0, 30.0)
    _, nees, fits = _run_fit(SkyFitConfig(sky_model="berry", neutral_point_distance_deg=24.0), suns, 200,
                             0.002, rng, delta=17.0)
    for f in fits:
        state = f.state()
        assert state.neutral_point_distance_stddev_deg < 1.5
        assert abs(state.neutral_point_distance_deg - 17.0) < 4 * state.neutral_point_distance_stddev_deg
    assert nees.mean() < 3.0


def test_clouded_sensor_with_random_e_vectors_is_caught():
    # A cloud: d in [0.02, 0.1] with a random E-vector on one sensor of six. The degree test
    # (the degree far below the model's) catches most; the χ² test what is left (a cloud over
    # a sensor whose model degree is itself low).
    rng = np.random.default_rng(18)
    sigma, cycles = 0.002, 2000
    suns = _suns(cycles, 19, 10.0, 70.0)
    phi, degree = predicted_angles(BerrySky(0.6, 20.0), suns, A, B)
    cloud = rng.integers(0, 6, cycles)
    rows = np.arange(cycles)
    phi[rows, cloud] = rng.uniform(-math.pi / 2, math.pi / 2, cycles)
    degree[rows, cloud] = rng.uniform(0.02, 0.1, cycles)
    u1, u2 = sm.forward(phi, degree, HEAD.unit_angle)
    u1, u2 = u1 + rng.normal(0, sigma, u1.shape), u2 + rng.normal(0, sigma, u2.shape)
    p, var, valid, degrees = _measure(u1, u2, sigma)
    fit = SkyFit(SkyFitConfig(sky_model="berry", fit_neutral_point_distance=False), A, B)
    start = ml(A, B, np.nan_to_num(p), np.where(valid, 1.0 / np.where(valid, var, 1.0), 0.0), suns)
    res = fit.fit(p, var, valid, start, degrees=degrees)
    # A random angle is harmless (and undetectable) when it happens to be near the true one.
    true_phi, true_degree = predicted_angles(BerrySky(0.6, 20.0), suns, A, B)
    off = np.abs(g.wrap_half_turn(phi[rows, cloud] - true_phi[rows, cloud])) > math.radians(15.0)
    by_degree = res["clouded"][rows, cloud]
    caught = by_degree | res["outlier"][rows, cloud]
    assert caught[off].mean() > 0.97
    # the degree test, where the clear sky's degree is well above a cloud's
    assert by_degree[true_degree[rows, cloud] > 0.2].mean() > 0.99
    dropped = res["outlier"] | res["clouded"]
    assert dropped.sum() - caught.sum() < 0.01 * cycles  # good sensors rarely dropped
    err = _angle_deg(res["direction"], suns)
    good = res["consistent"] & (res["rcond"] >= 1e-3)  # what the estimator would call OK
    assert good.mean() > 0.995
    # Oracle: the Berry CRLB of the five clear sensors.
    sd = np.sqrt(sm.phi_variance_eq5(true_phi, degree, HEAD.unit_angle, sigma))
    sd[rows, cloud] = np.inf
    bound = info.crlb_model(BerrySky(1.0, 20.0), suns, A, B, sd)
    assert np.mean(np.radians(err[good]) ** 2) < 1.25**2 * np.mean(bound[good])
    assert err[good].max() < 5.0


def test_the_cloud_test_is_against_the_models_degree_not_a_constant():
    # Oracle: the Berry sky's own degree (BerrySky.polarization, the simulator's) at the true
    # sun, d_max 0.6. Clouds over several sensors at once take the degree to a tenth and are
    # caught; near the sun and the neutral points the sky's degree is low by itself and kept,
    # whatever a constant gate would say; an evenly thinned sky (haze) keeps every sensor.
    fit = SkyFit(SkyFitConfig(sky_model="berry", fit_neutral_point_distance=False), A, B)
    suns = _suns(400, 26, 5.0, 85.0)
    _, model_degree = predicted_angles(BerrySky(1.0, 20.0), suns, A, B)
    clear = 0.6 * model_degree
    sd = np.full(clear.shape, 0.004)
    used = np.ones(clear.shape, dtype=bool)
    rng = np.random.default_rng(27)
    cloud = rng.random(clear.shape) < 0.3
    cloud[:, 0] &= model_degree[:, 0] < 0.5  # one clear sensor with a high degree is always left
    measured = np.where(cloud, 0.1 * clear, clear)
    found = fit.clouded(model_degree, Degrees(measured, sd**2), used)
    reference = np.any(~cloud & (model_degree >= CLOUD_REFERENCE_DEGREE), axis=1)
    z = NormalDist().inv_cdf(1.0 - 1e-3)
    deep = cloud & (0.5 * 0.6 * model_degree - measured > z * sd)  # f k m − d > z σ, k the sky's d_max
    np.testing.assert_array_equal(found[reference], deep[reference])
    assert found[reference].sum() > 100
    low = ~cloud & (clear < 0.05)  # what min_degree_of_polarization 0.05 would drop
    assert low.sum() > 20 and not np.any(found[low])
    assert not np.any(fit.clouded(model_degree, Degrees(0.3 * clear, sd**2), used))
    assert not np.any(SkyFit(SkyFitConfig(cloud_degree_fraction=0.0), A, B).clouded(
        model_degree, Degrees(measured, sd**2), used))


def test_config_validation_names_the_parameter():
    for kwargs, name in (({"sky_model": "mie"}, "sky_model"),
                         ({"neutral_point_distance_deg": 60.0}, "neutral_point_distance_deg"),
                         ({"model_error_deg": math.nan}, "model_error_deg"),
                         ({"window_cycles": 0}, "window_cycles"),
                         ({"max_sign_error_probability": 0.6}, "max_sign_error_probability"),
                         ({"cloud_degree_fraction": 1.5}, "cloud_degree_fraction")):
        with pytest.raises(ValueError, match=name):
            SkyFitConfig(**kwargs)


def _fit_inputs(suns, sigma, rng, delta=20.0):
    _, _, u1, u2 = _berry_voltages(suns, sigma, rng, delta)
    phi, var, valid, degrees = _measure(u1, u2, sigma)
    phi, var = np.nan_to_num(phi), np.where(valid, var, 1.0)
    w = np.where(valid, 1.0 / var, 0.0)
    return phi, var, valid, ml(A, B, phi, w, eigen(e_vectors(A, B, phi), w)), degrees


@pytest.mark.parametrize(("sky_model", "fitted", "offset", "model_error"),
                         [("berry", True, 3.0, -1.0), ("berry", True, -4.0, -1.0), ("berry", True, 2.0, 1.5),
                          ("berry", False, 0.0, -1.0), ("rayleigh", False, 0.0, -1.0)])
def test_fit_batch_fits_cycle_after_cycle_as_fit_does(sky_model, fitted, offset, model_error):
    # Oracle: `fit` called on one cycle at a time, each at the window's state after the cycles
    # before it (the live path). fit_batch refits until every cycle's δ is within
    # NEUTRAL_POINT_TOLERANCE of δ's 1σ of that state's: the suns then agree to 1 % of their 1σ
    # (δ's share of it is smaller), the covariances to 0.2 %, δ to 1 % of its 1σ, the inflation
    # and δ's 1σ to 0.1 %; without a δ fit it is one pass, the same to rounding. Refits without
    # a model error start from the last pass's solution, with one (1.5°) from the Rayleigh start.
    rng = np.random.default_rng(21)
    config = SkyFitConfig(sky_model=sky_model, neutral_point_distance_deg=20.0 + offset,
                          fit_neutral_point_distance=fitted, model_error_deg=model_error)
    # the low sun's sign evidence is not decisive: the batch's signs go cycle by cycle there
    for sun in np.concatenate([_suns(3, 22, 10.0, 75.0), _suns(1, 25, 1.0, 2.0)]):
        cycles = 143
        phi, var, used, start, degrees = _fit_inputs(np.broadcast_to(sun, (cycles, 3)), 0.002, rng)
        zenith = np.array([0.0, 0.0, 1.0])
        ref_fit, fit = SkyFit(config, A, B), SkyFit(config, A, B)
        blocks = [slice(k, k + 1) for k in range(cycles)]
        parts = [ref_fit.fit(phi[k], var[k], used[k], start[k], zenith, zenith, degrees=degrees.at(k))
                 for k in blocks]
        ref = {name: np.concatenate([p[name] for p in parts]) for name in parts[0]}
        out = fit.fit_batch(phi, var, used, start, zenith, zenith, degrees=degrees)
        exact = not fitted
        for name in ("count", "consistent", "outlier", "clouded", "sign_ok"):
            np.testing.assert_array_equal(out[name], ref[name], err_msg=name)
        angle = np.radians(_angle_deg(out["direction"], ref["direction"]))
        sigma = np.sqrt(np.trace(ref["covariance"], axis1=1, axis2=2))
        assert np.all(angle < (1e-12 if exact else 0.01 * sigma))
        assert np.all(np.sum(out["direction"] * ref["direction"], axis=-1) > 0.0)  # the same signs
        scale = np.abs(ref["covariance"]).max(axis=(1, 2))[:, None, None]
        off = np.abs(out["covariance"] - ref["covariance"]).max(axis=(1, 2)) / scale[:, 0, 0]
        # A cycle whose δ² moves by about REFIT_STDDEVS of its 1σ with it is fitted again at the
        # new δ on one side of that threshold and followed to first order on the other: with
        # the states 1 % of δ's 1σ apart, the odd cycle falls on either side.
        assert np.all(off < (1e-10 if exact else 0.15))
        assert np.mean(off < (1e-10 if exact else 2e-3)) > 0.98
        chi2_off = np.abs(out["chi2"] - ref["chi2"])
        assert np.all(chi2_off < (1e-10 if exact else 0.5))
        assert np.mean(chi2_off < (1e-10 if exact else 1e-2)) > 0.98
        a, b = fit.state(), ref_fit.state()
        rel = 1e-10 if exact else 1e-3
        assert a.neutral_point_distance_deg == pytest.approx(
            b.neutral_point_distance_deg, abs=0.01 * b.neutral_point_distance_stddev_deg, nan_ok=True)
        assert a.covariance_inflation == pytest.approx(b.covariance_inflation, rel=rel)
        assert a.neutral_point_distance_stddev_deg == pytest.approx(b.neutral_point_distance_stddev_deg,
                                                                    rel=rel)


def test_berry_fit_at_no_neutral_point_split_is_the_rayleigh_fit():
    # δ = 0 is single scattering, so the Berry fit there is the Rayleigh fit, cycle for cycle.
    rng = np.random.default_rng(23)
    suns = _suns(200, 24)
    phi, degree = predicted_angles(RayleighSky(0.6), suns, A, B)
    u1, u2 = sm.forward(phi, degree, HEAD.unit_angle)
    u1, u2 = u1 + rng.normal(0, 0.002, u1.shape), u2 + rng.normal(0, 0.002, u2.shape)
    phi, var, valid, degrees = _measure(u1, u2, 0.002)
    berry = SkyFit(SkyFitConfig(sky_model="berry", neutral_point_distance_deg=0.0,
                                fit_neutral_point_distance=False, model_error_deg=1.5), A, B)
    rayleigh = SkyFit(SkyFitConfig(sky_model="rayleigh"), A, B)
    phi, var = np.nan_to_num(phi), np.where(valid, var, 1.0)
    w = np.where(valid, 1.0 / var, 0.0)
    start = ml(A, B, phi, w, eigen(e_vectors(A, B, phi), w))
    out_b, out_r = (fit.fit(phi, var, valid, start, degrees=degrees) for fit in (berry, rayleigh))
    for name in ("count", "outlier", "clouded", "consistent", "sign_ok"):
        np.testing.assert_array_equal(out_b[name], out_r[name], err_msg=name)
    np.testing.assert_allclose(out_b["direction"], out_r["direction"], atol=1e-9)
    scale = np.abs(out_r["covariance"]).max()
    np.testing.assert_allclose(out_b["covariance"], out_r["covariance"], atol=1e-9 * scale)
    np.testing.assert_allclose(out_b["chi2"], out_r["chi2"], rtol=1e-9, atol=1e-9)
    assert berry.state().neutral_point_distance_deg == 0.0
    inflation = rayleigh.state().covariance_inflation
    assert berry.state().covariance_inflation == pytest.approx(inflation, rel=1e-9)


FIRST_CYCLES = 20
"""The cycles in which δ is still being learnt from the configured one."""


@pytest.mark.parametrize("start_deg", [20.0, 0.0])
def test_the_neutral_point_fit_finds_a_single_scattering_sky_and_a_berry_sky_from_either_side(start_deg):
    # Oracles: the true δ, and the fit with δ known. On a Rayleigh sky δ² goes to 0 within a
    # block of cycles and the sun loses almost nothing against the fit with δ = 0 known; on a
    # Berry sky (δ = 20°) it is found from 0 as from 20°: δ = 0 is no trap.
    rng = np.random.default_rng(28)
    for sky, truth in ((RayleighSky(0.6), 0.0), (BerrySky(0.6, 20.0), 20.0)):
        suns = _suns(600, 29, 10.0, 75.0)
        phi, degree = predicted_angles(sky, suns, A, B)
        u1, u2 = sm.forward(phi, degree, HEAD.unit_angle)
        u1, u2 = u1 + rng.normal(0, 0.002, u1.shape), u2 + rng.normal(0, 0.002, u2.shape)
        p, var, valid, degrees = _measure(u1, u2, 0.002)
        p, var = np.nan_to_num(p), np.where(valid, var, 1.0)
        w = np.where(valid, 1.0 / var, 0.0)
        start = ml(A, B, p, w, eigen(e_vectors(A, B, p), w))
        fitted = SkyFit(SkyFitConfig(neutral_point_distance_deg=start_deg), A, B)
        known = SkyFit(SkyFitConfig(neutral_point_distance_deg=truth, fit_neutral_point_distance=False), A, B)
        zenith = np.array([0.0, 0.0, 1.0])
        out_f = fitted.fit_batch(p, var, valid, start, zenith, zenith, degrees=degrees)
        out_k = known.fit_batch(p, var, valid, start, zenith, zenith, degrees=degrees)
        state = fitted.state()
        assert abs(state.neutral_point_distance_deg - truth) < 3.5
        assert state.neutral_point_distance_stddev_deg < 2.0
        if truth > 0.0:
            sd = state.neutral_point_distance_stddev_deg
            assert abs(state.neutral_point_distance_deg - truth) < 3.0 * sd
        after = slice(FIRST_CYCLES, None)
        err_f, err_k = (np.mean(np.radians(_angle_deg(o["direction"][after], suns[after])) ** 2)
                        for o in (out_f, out_k))
        assert math.sqrt(err_f / err_k) < 1.03
        if start_deg == 20.0:  # the configured default: its first cycles follow δ too
            first = np.radians(_angle_deg(out_f["direction"][:FIRST_CYCLES], suns[:FIRST_CYCLES]))
            assert math.sqrt(np.mean(first**2)) < 1.5 * math.sqrt(err_k)


def test_clamped_square_error_is_the_truncated_normals():
    # Oracle: draws of N(e, 1) kept where >= 0, against the q the model takes, max(e, 0).
    rng = np.random.default_rng(40)
    for e in (3.0, 1.0, 0.0, -0.7, -2.0, -2.5):
        q = rng.normal(e, 1.0, 2_000_000)
        q = q[q >= 0.0]
        assert clamped_square_error(e, 1.0) == pytest.approx(np.mean((q - max(e, 0.0)) ** 2), rel=0.02)
    assert clamped_square_error(20.0, 4.0) == pytest.approx(4.0, rel=1e-12)
    # the asymptotic branch joins the exact one
    below, above = clamped_square_error(-30.0 - 1e-9, 1.0), clamped_square_error(-30.0 + 1e-9, 1.0)
    assert below == pytest.approx(above, rel=1e-6)


def test_shared_error_terms_are_those_of_perturbed_solutions():
    # Oracle: errors drawn from C added to noise-free angles of the Berry sky, each set solved
    # again by ml_model: the spread of the suns, the mean χ² they leave and the spread of δ²'s
    # score are what shared_error_terms says.
    rng = np.random.default_rng(41)
    sky = BerrySky(1.0, 20.0)
    suns = _suns(6, 42, 15.0, 70.0)
    draws = 4000
    for sun in suns:
        phi, degree = predicted_angles(sky, sun, A, B)
        w = (degree / 0.005) ** 2
        root = rng.normal(size=(6, 6)) * math.radians(0.05)
        cov = root @ root.T
        e = rng.multivariate_normal(np.zeros(6), cov, draws)
        s = ml_model(sky, A, B, phi + e, np.broadcast_to(w, e.shape), np.broadcast_to(sun, (draws, 3)))
        res = info.model_residuals(sky, phi, A, B, sun, with_delta=True)
        tangent, expected, wobble = shared_error_terms(w[None], res.jacobian[None], cov[None],
                                                       res.delta_derivative[None])
        t = np.einsum("ij,ni->nj", res.basis, s - sun)  # tangent displacements
        np.testing.assert_allclose(np.cov(t.T), tangent[0], rtol=0.1, atol=0.03 * np.abs(tangent[0]).max())
        after = info.model_residuals(sky, phi + e, A, B, s, with_delta=True)
        assert np.mean(np.sum(w * after.residual**2, axis=-1)) == pytest.approx(expected[0], rel=0.1)
        score = np.sum(w * res.delta_derivative * after.residual, axis=-1)
        assert np.std(score) == pytest.approx(wobble[0], rel=0.1)


def test_delta_share_is_what_a_free_delta_within_its_prior_takes_off_the_chi2():
    # Oracle: the linear least squares over the sun's tangent step t and q's step Δq with q's
    # prior, min ‖W^½ (r − J t − g Δq)‖² + Δq² / spread, from lstsq, at residuals that are the
    # sun's optimum (Jᵀ W r = 0, as after the fit); and the plain-float path's the same.
    from polsun_core.fast_sky import _delta_share  # the plain-float path
    rng = np.random.default_rng(8)
    for _ in range(50):
        n = int(rng.integers(3, 9))
        w, jac, g = rng.uniform(0.5, 2.0, n), rng.normal(0.0, 1.0, (n, 2)), rng.normal(0.0, 3.0, n)
        r0 = rng.normal(0.0, 1.0, n)
        f = jac.T @ (w[:, None] * jac)
        r = r0 - jac @ np.linalg.solve(f, jac.T @ (w * r0))
        spread = float(rng.uniform(0.01, 10.0))
        design = np.vstack([np.sqrt(w)[:, None] * np.column_stack([jac, g]), [0.0, 0.0, spread ** -0.5]])
        target = np.r_[np.sqrt(w) * r, 0.0]
        step = np.linalg.lstsq(design, target, rcond=None)[0]
        minimum = np.sum((target - design @ step) ** 2)
        share = delta_share(w[None], jac[None], g[None], r[None], np.array([spread]))[0]
        assert np.sum(w * r * r) - share == pytest.approx(minimum, rel=1e-9, abs=1e-12)
        lin = (r.tolist(), jac[:, 0].tolist(), jac[:, 1].tolist(), None, g.tolist(), None)
        assert _delta_share(w.tolist(), lin, [True] * n, spread) == pytest.approx(share, rel=1e-12)
    assert delta_share(w[None], jac[None], g[None], r[None], np.zeros(1))[0] == 0.0  # δ known
