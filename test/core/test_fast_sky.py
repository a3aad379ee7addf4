"""The sky fit's plain-float path (polsun_core.fast_sky) == its array path, over random cycles.

The array path (`SunEstimator(..., kernel="arrays")` with fit_sky_model: sky_fit.SkyFit.fit on
one cycle, sky.berry_angles) is the oracle: random heads of 3-12 sensors under a Berry sky of
random δ, the Berry and the Rayleigh fit, δ fitted or known, noise, missing and bad channels,
clouds, multi-epoch windows with a turning, tilted head. Each cycle's estimate and the window's
state (δ, its 1σ, the inflation) after it must agree.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from polsun_core import fast_sky as fs
from polsun_core import geometry as g
from polsun_core import information as info
from polsun_core import sensor_model as sm
from polsun_core import solvers
from polsun_core.head import EstimateStatus, HeadGeometry
from polsun_core.pipeline import EstimatorConfig, SunEstimator
from polsun_core.sky import BerrySky, RayleighSky, berry_angles, berry_views, predicted_angles

TOL = 1e-12


def _random_head(rng: np.random.Generator) -> HeadGeometry:
    n = int(rng.integers(3, 13))
    return HeadGeometry.from_degrees(list(rng.permutation(100)[:n]), rng.uniform(-180, 180, n),
                                     rng.uniform(5, 90, n), rng.uniform(15, 75, n))


def _random_config(rng: np.random.Generator, model: str, n: int) -> EstimatorConfig:
    axis = (0.0, 0.0, 1.0) if rng.random() < 0.5 else tuple(rng.normal(size=3) * (0.2, 0.2, 1.0) + (0, 0, 1))
    noise = float(rng.uniform(0.001, 0.01)) if rng.random() < 0.7 else tuple(rng.uniform(0.001, 0.01, n))
    return EstimatorConfig(fit_sky_model=model, voltage_noise_stddev=noise,
                           neutral_point_distance_deg=float(rng.uniform(5.0, 35.0)),
                           fit_neutral_point_distance=bool(rng.random() < 0.7),
                           model_error_deg=float(rng.choice([-1.0, 0.0, 1.0, 3.0])),
                           min_degree_of_polarization=float(rng.uniform(0.0, 0.1)),
                           window_cycles=int(rng.integers(1, 4)), hemisphere_prior_axis=axis,
                           degeneracy_threshold=float(10 ** rng.uniform(-4, -2)),
                           chi2_significance=float(10 ** rng.uniform(-3, -1)),
                           max_sign_error_probability=float(10 ** rng.uniform(-6, -1)),
                           nuisance_window_cycles=int(rng.integers(5, 300)))


def _cycles(rng: np.random.Generator, head: HeadGeometry, config: EstimatorConfig, count: int):
    """(ids, u1, u2, status, orientation, ephemeris elevation or None) of a Berry sky over a slowly
    turning, tilted head."""
    n = head.size
    sky = BerrySky(float(rng.uniform(0.3, 0.8)), float(rng.uniform(10.0, 30.0)))
    sun_enu = g.from_azimuth_elevation(rng.uniform(-np.pi, np.pi), rng.uniform(0.05, 1.5))
    ypr = rng.uniform(-np.pi, np.pi, 3) * (1.0, 0.1, 0.1)
    with_attitude = rng.random() < 0.6
    # the ephemeris sun's elevation as the sign's evidence, in some runs (with the attitude)
    elevation = float(np.arcsin(sun_enu[2])) + float(rng.normal(0.0, 0.01)) if rng.random() < 0.4 else None
    sigma = np.broadcast_to(np.asarray(config.voltage_noise_stddev), (n,))
    for _ in range(count):
        ypr = ypr + rng.normal(0, 0.05, 3) * (3.0, 1.0, 1.0)
        r = g.rotation_from_ypr(*ypr)
        phi, degree = predicted_angles(sky, r.T @ sun_enu, head.rows[:, 0], head.rows[:, 1], r[2])
        cloud = rng.random(n) < 0.06
        phi = np.where(cloud, rng.uniform(-1.5, 1.5, n), phi)
        degree = np.where(cloud, rng.uniform(0.02, 0.1, n), degree)
        u1, u2 = sm.forward(phi, degree, head.unit_angle)
        u1 = u1 + rng.normal(0, sigma)
        u2 = u2 + rng.normal(0, sigma)
        u1[rng.random(n) < 0.03] = np.nan
        u2[rng.random(n) < 0.03] = rng.choice([2.0, -2.5])
        status = np.where(rng.random(n) < 0.05, rng.integers(1, 4, n), 0)
        q = g.quaternion_from_matrix(r).tolist() if with_attitude else None
        yield list(head.sensor_ids), u1.tolist(), u2.tolist(), status.tolist(), q, elevation


def _assert_same(fast, ref, where: str, tol0: float = TOL) -> None:
    assert fast.status == ref.status, where
    assert [(m.sensor_id, m.used, m.reason) for m in fast.measurements] == \
        [(m.sensor_id, m.used, m.reason) for m in ref.measurements], where
    for name in ("sensors_used", "measurements_used", "epochs_used"):
        assert getattr(fast, name) == getattr(ref, name), (where, name)
    for name in ("phi", "phi_stddev", "degree"):
        np.testing.assert_allclose([getattr(m, name) for m in fast.measurements],
                                   [getattr(m, name) for m in ref.measurements],
                                   rtol=tol0, atol=tol0, equal_nan=True, err_msg=f"{where} {name}")
    # A DEGENERATE cycle's solution is ill-conditioned by definition: rounding grows ~1/rcond.
    tol = tol0 / ref.reciprocal_condition if ref.status == EstimateStatus.DEGENERATE else tol0
    np.testing.assert_allclose(fast.direction, ref.direction, rtol=0, atol=tol, equal_nan=True,
                               err_msg=f"{where} direction")
    if ref.status == EstimateStatus.INSUFFICIENT:
        return
    np.testing.assert_allclose(fast.reciprocal_condition, ref.reciprocal_condition, rtol=tol, atol=tol0,
                               err_msg=f"{where} reciprocal_condition")
    if ref.status == EstimateStatus.DEGENERATE:
        return
    scale = np.nanmax(np.abs(np.where(np.isinf(ref.covariance), np.nan, ref.covariance)), initial=0.0)
    np.testing.assert_allclose(fast.covariance, ref.covariance, rtol=tol0, atol=tol0 * scale, equal_nan=True,
                               err_msg=f"{where} covariance")
    for name in ("azimuth", "elevation", "azimuth_stddev", "elevation_stddev", "chi2"):
        np.testing.assert_allclose(getattr(fast, name), getattr(ref, name), rtol=tol0, atol=tol0,
                                   equal_nan=True, err_msg=f"{where} {name}")


def _assert_same_state(fast: SunEstimator, ref: SunEstimator, where: str) -> None:
    a, b = fast.sky_state(), ref.sky_state()
    assert a is not None and b is not None
    for name in ("covariance_inflation", "chi2_per_dof", "neutral_point_distance_deg",
                 "neutral_point_distance_stddev_deg"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=TOL, atol=TOL, equal_nan=True,
                                   err_msg=f"{where} {name}")


@pytest.fixture()
def unconverged(monkeypatch):
    """A flag the array path's Gauss-Newton sets when it stops at ML_MAX_ITERATIONS: then
    rounding decides where it stops (a degenerate or inconsistent cycle, whose cost is flat or
    torn along the steps), so that cycle and what follows cannot be compared."""
    flag = [False]
    plain = solvers.gauss_newton

    def counted(s, weight, linearize, damped=False, at_start=None):
        calls = [0 if at_start is None else 1]  # an iteration at the start's given linearisation

        def counting(sub, s_sub):
            calls[0] += 1
            return linearize(sub, s_sub)
        out = plain(s, weight, counting, damped, at_start)
        flag[0] |= calls[0] >= solvers.ML_MAX_ITERATIONS
        return out
    monkeypatch.setattr(solvers, "gauss_newton", counted)
    return flag


@pytest.mark.parametrize("model", ["berry", "rayleigh"])
def test_fast_sky_fit_equals_the_array_path_on_random_cycles(model, unconverged):
    rng = np.random.default_rng({"berry": 1, "rayleigh": 2}[model])
    seen = set()
    compared = 0
    for trial in range(60):
        head = _random_head(rng)
        config = _random_config(rng, model, head.size)
        fast, ref = SunEstimator(head, config, "fast"), SunEstimator(head, config, "arrays")
        unconverged[0] = False
        for k, (ids, u1, u2, status, q, elevation) in enumerate(_cycles(rng, head, config, 6)):
            est = fast.estimate(ids, u1, u2, status, q, elevation)
            other = ref.estimate(ids, u1, u2, status, q, elevation)
            if unconverged[0]:
                break
            _assert_same(est, other, f"trial {trial} cycle {k}")
            _assert_same_state(fast, ref, f"trial {trial} cycle {k}")
            seen.add(est.status)
            compared += 1
    assert compared >= 280, compared
    assert {EstimateStatus.OK, EstimateStatus.AMBIGUOUS} <= seen


def test_berry_field_on_floats_is_the_array_field():
    # fast_sky.berry_residuals against sky.berry_angles at random rows, verticals and suns of
    # either sign, and the single-scattering residuals against information.residuals.
    rng = np.random.default_rng(3)
    for _ in range(200):
        n = int(rng.integers(1, 10))
        rows = g.mount_matrix(rng.uniform(-math.pi, math.pi, n), rng.uniform(-1.2, math.pi / 2, n))
        a, b = rows[:, 0], rows[:, 1]
        sun = rng.normal(size=3)
        sun /= np.linalg.norm(sun)
        zenith = rng.normal(size=3) * (0.3, 0.3, 1.0) + (0.0, 0.0, 1.0)
        delta = math.radians(rng.uniform(0.0, 45.0)) if rng.random() < 0.9 else 0.0
        phi = rng.uniform(-1.5, 1.5, n)
        basis = info.tangent_basis(sun)
        predicted, modulus, jac, d_delta = berry_angles(berry_views(a, b, zenith), sun, basis, delta, True)
        fa, fb = [tuple(v) for v in a.tolist()], [tuple(v) for v in b.tolist()]
        views = fs.berry_views(fa, fb, tuple(zenith.tolist()))
        r, j0, j1, degree, gd, fbasis = fs.berry_residuals(views, phi.tolist(), tuple(sun.tolist()), delta,
                                                           True)
        np.testing.assert_allclose(np.array(fbasis).T, basis, atol=1e-15)
        np.testing.assert_allclose(r, g.wrap_half_turn(phi - predicted), atol=1e-12)
        np.testing.assert_allclose(degree, modulus / (2.0 - modulus), atol=1e-12)
        np.testing.assert_allclose(np.stack([j0, j1], axis=-1), jac, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(gd, d_delta, rtol=1e-12, atol=1e-12)
        r, j0, j1, degree, _, _ = fs.rayleigh_residuals(fa, fb, phi.tolist(), tuple(sun.tolist()))
        ref = info.model_residuals(RayleighSky(), phi, a, b, sun)
        np.testing.assert_allclose(r, ref.residual, atol=1e-12)
        np.testing.assert_allclose(np.stack([j0, j1], axis=-1), ref.jacobian, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(degree, ref.degree, atol=1e-12)


def test_berry_on_floats_without_neutral_point_split_is_single_scattering():
    # δ = 0 on the fast path: the single-scattering angle, degree and Jacobian (fast_cycle's);
    # dφ/d(δ²) is the array path's there (test_berry_field_on_floats_is_the_array_field).
    rng = np.random.default_rng(4)
    for _ in range(200):
        n = int(rng.integers(1, 10))
        rows = g.mount_matrix(rng.uniform(-math.pi, math.pi, n), rng.uniform(-1.2, math.pi / 2, n))
        a, b = [tuple(v) for v in rows[:, 0].tolist()], [tuple(v) for v in rows[:, 1].tolist()]
        sun = rng.normal(size=3)
        s = tuple((sun / np.linalg.norm(sun)).tolist())
        zenith = tuple((rng.normal(size=3) * (0.3, 0.3, 1.0) + (0.0, 0.0, 1.0)).tolist())
        phi = rng.uniform(-1.5, 1.5, n).tolist()
        berry = fs.berry_residuals(fs.berry_views(a, b, zenith), phi, s, 0.0, True)
        single = fs.rayleigh_residuals(a, b, phi, s)
        np.testing.assert_allclose(g.wrap_half_turn(np.subtract(berry[0], single[0])), 0.0, atol=1e-12)
        for got, want in zip(berry[1:4], single[1:4]):
            np.testing.assert_allclose(got, want, rtol=1e-11, atol=1e-11)


@pytest.mark.parametrize("model", ["berry", "rayleigh"])
def test_fast_sky_fit_equals_the_array_path_with_a_calibration(model, unconverged):
    # A calibrated head through both kernels: the calibration's φ errors enter the fit as
    # shared errors (its share of the covariance, the χ² it leaves, δ's share of them).
    from polsun_core import calibration as cal
    from polsun_core.calibrated_head import CalibratedEstimator
    from polsun_core.calibration_parameters import from_parameters, to_parameters

    rng = np.random.default_rng({"berry": 5, "rayleigh": 6}[model])
    compared = 0
    for trial in range(30):
        head = _random_head(rng)
        config = dataclasses.replace(_random_config(rng, model, head.size), window_cycles=1)
        errors = cal.draw_errors(rng, head.size, mount_stddev=0.01, roll_stddev=0.01,
                                 polarizer_offset_stddev=0.02, unit_angle_stddev=0.01,
                                 gain_stddev=0.02, offset_stddev=0.005)
        p = head.size * len(cal.KINDS)
        root = rng.normal(size=(p, p)) * 1e-3
        calibration = from_parameters(to_parameters(head, errors, root @ root.T), head.sensor_ids)
        fast = CalibratedEstimator(calibration, config, "fast")
        ref = CalibratedEstimator(calibration, config, "arrays")
        unconverged[0] = False
        for k, (ids, u1, u2, status, q, elevation) in enumerate(_cycles(rng, head, config, 6)):
            est = fast.estimate(ids, u1, u2, status, q, elevation)
            other = ref.estimate(ids, u1, u2, status, q, elevation)
            if unconverged[0]:
                break
            # the calibration's share at each path's own start, which agree to rounding
            _assert_same(est, other, f"trial {trial} cycle {k}", 1e-10)
            a, b = fast.sky_state(), ref.sky_state()
            assert a is not None and b is not None
            for name in ("covariance_inflation", "neutral_point_distance_deg",
                         "neutral_point_distance_stddev_deg"):
                np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=TOL, atol=TOL,
                                           equal_nan=True)
            compared += 1
    assert compared >= 140, compared
