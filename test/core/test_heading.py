"""Sun compass: exact noise-free yaw, Jacobians against numbers, NEES in simulation, limits."""
from __future__ import annotations

import copy
import dataclasses
import math
from datetime import UTC, datetime

import numpy as np
import pytest

from polsun_core.ephemeris import sun_direction_enu
from polsun_core.geometry import azimuth_elevation, from_azimuth_elevation, rotation_from_ypr
from polsun_core.head import EstimateStatus, HeadGeometry
from polsun_core.head_sim import HeadSimConfig, HeadSimulator
from polsun_core.heading import HeadingConfig, HeadingStatus, Tilt, solve_heading, wrap_turn
from polsun_core.information import tangent_basis
from polsun_core.pipeline import EstimatorConfig, SunEstimator

# The 6-sensor head of config/polsun.yaml.
HEAD = {"sensor_ids": range(6), "mount_azimuth": np.radians([0, 0, 72, 144, 216, 288]),
            "mount_elevation": np.radians([90, 60, 60, 60, 60, 60]),
            "unit_angle": np.radians(np.full(6, 45.0))}
YEAR_2015 = datetime(2015, 1, 1, tzinfo=UTC).timestamp()
CONFIG = HeadingConfig()
# Numbers only: no gate, and an ephemeris floor too small to hide the sun's and tilt's terms.
NO_EPHEMERIS = HeadingConfig(ephemeris_stddev=1e-15, consistency_significance=0.0)


def _scenes(rng: np.random.Generator, count: int, low_deg: float, high_deg: float,
            near_noon: bool = False):
    """`count` (time, latitude, longitude) with the sun's elevation in [low, high] deg, and
    the sun there (ENU, (count, 3)).

    near_noon: tropical sites within 40 min of local noon, where the sun comes near the zenith.
    """
    picked: list[np.ndarray] = []
    found = 0
    while found < count:
        size = 2 * count  # SPA costs ~0.5 ms a time: draw in modest chunks
        lon = rng.uniform(-180.0, 180.0, size)
        day = YEAR_2015 + 86400.0 * rng.integers(0, 365, size)
        if near_noon:
            lat = rng.uniform(-23.4, 23.4, size)
            times = day + 3600.0 * (12.0 - lon / 15.0 + rng.uniform(-0.67, 0.67, size))
        else:
            lat = rng.uniform(-60.0, 60.0, size)
            times = day + rng.uniform(0.0, 86400.0, size)
        # the SPA in pieces, up to the piece that completes `count`: the rest would be dropped
        for start in range(0, size, 128):
            piece = slice(start, start + 128)
            sun = sun_direction_enu(times[piece], lat[piece], lon[piece], 0.0)
            el = np.degrees(np.arcsin(sun[:, 2]))
            keep = (el >= low_deg) & (el <= high_deg)
            picked.append(np.vstack((times[piece][keep], lat[piece][keep], lon[piece][keep], sun[keep].T)))
            found += int(np.count_nonzero(keep))
            if found >= count:
                break
    scenes = np.concatenate(picked, axis=1)[:, :count]
    return scenes[0], scenes[1], scenes[2], scenes[3:].T


def _simulate(rng, count, low_deg, high_deg, voltage_noise, tilt_stddev, near_noon=False, scenes=None):
    """Per trial: a HeadSimulator cycle at a random attitude, site and time, the pipeline's
    estimate on its noisy voltages, and a tilt measured with `tilt_stddev` rad of noise.

    scenes: `_scenes(rng, count, low_deg, high_deg, near_noon)` drawn before, `rng` as it was
    after them.
    """
    rows = []
    if scenes is None:
        scenes = _scenes(rng, count, low_deg, high_deg, near_noon)
    # Noise-free voltages still need a noise model; it weights, the estimate stays exact.
    # One cycle of an estimator reset before each (a fresh one's, without its χ² limits
    # computed again) on the simulator's single-scattering sky, so the single-scattering
    # estimator: the compass is what is tested, and the default sky fit learns its
    # neutral-point distance over its first cycles.
    geometry = HeadGeometry(**HEAD)
    estimator = SunEstimator(geometry, EstimatorConfig(
        voltage_noise_stddev=voltage_noise or 0.002, fit_sky_model=""))
    for k, (t, lat, lon) in enumerate(zip(*scenes[:3])):
        yaw = rng.uniform(-180.0, 180.0)
        pitch, roll = rng.uniform(-10.0, 10.0, 2)
        sim = HeadSimulator(HeadSimConfig(
            latitude_deg=lat, longitude_deg=lon, altitude_m=0.0,
            sim_start_time=datetime.fromtimestamp(t, UTC).isoformat(),
            head_yaw_deg=yaw, head_pitch_deg=pitch, head_roll_deg=roll,
            voltage_noise_stddev=voltage_noise, seed=k), geometry)
        cycle = sim.step()
        estimator.reset()
        estimate = estimator.estimate(cycle.sensor_ids, cycle.u1, cycle.u2, cycle.status)
        measured_tilt = np.radians([roll, pitch]) + rng.normal(0.0, tilt_stddev, 2)
        rows.append((math.radians(yaw), cycle, estimate, measured_tilt))
    return rows


def _heading(cycle_estimate, tilt, tilt_stddev, config=CONFIG):
    _, cycle, estimate, _ = cycle_estimate
    return solve_heading(estimate.direction, estimate.covariance, cycle.sun_enu,
                         Tilt.from_stddev(tilt[0], tilt[1], tilt_stddev, tilt_stddev), config)


def test_noise_free_yaw_is_exact_for_random_attitudes_sites_and_times():
    rng = np.random.default_rng(3)
    times, _, _, sun_enu = _scenes(rng, 1000, 5.0, 80.0)
    yaw = rng.uniform(-np.pi, np.pi, times.size)
    pitch, roll = rng.uniform(-0.5, 0.5, (2, times.size))
    rotation = np.stack([rotation_from_ypr(*a) for a in zip(yaw, pitch, roll)])
    sun_head = np.einsum("kji,kj->ki", rotation, sun_enu)  # R^T e
    heading = solve_heading(sun_head, np.zeros((times.size, 3, 3)), sun_enu,
                            Tilt.from_stddev(roll, pitch, 0.0, 0.0))
    assert np.all(heading.status == HeadingStatus.OK)
    assert np.max(np.abs(wrap_turn(heading.yaw - yaw))) < 1e-9
    assert np.all((heading.yaw > -np.pi) & (heading.yaw <= np.pi))
    assert np.max(np.abs(heading.elevation_residual)) < 1e-9


def test_noise_free_simulated_head_through_the_pipeline_gives_the_true_yaw():
    rng = np.random.default_rng(4)
    rows = [row for row in _simulate(rng, 100, 5.0, 80.0, voltage_noise=0.0, tilt_stddev=0.0)
            if row[2].status == EstimateStatus.OK]  # AMBIGUOUS: the sun near a tilted head's horizon
    assert len(rows) >= 90
    for row in rows:
        heading = _heading(row, row[3], 0.0)
        assert heading.status == HeadingStatus.OK
        # the solver's convergence, not the compass, sets this tolerance
        assert abs(wrap_turn(heading.yaw - row[0])) < 1e-7


def test_yaw_is_wrapped_into_the_half_open_turn():
    assert wrap_turn(np.pi) == np.pi
    assert wrap_turn(-np.pi) == np.pi
    np.testing.assert_allclose(wrap_turn(np.array([3 * np.pi / 2, -3 * np.pi / 2, 0.1])),
                               [-np.pi / 2, np.pi / 2, 0.1])
    e = from_azimuth_elevation(np.pi / 2, 0.4)
    heading = solve_heading(rotation_from_ypr(np.pi, 0.0, 0.0).T @ e, np.zeros((3, 3)), e,
                            Tilt.from_stddev(0.0, 0.0, 0.0, 0.0))
    assert heading.yaw == pytest.approx(np.pi, abs=1e-12)


def test_tilt_from_a_rotation_ignores_the_yaw():
    for yaw, pitch, roll in [(0.3, 0.2, -0.4), (-2.9, -1.2, 2.5), (1.0, 0.0, 0.0)]:
        tilt = Tilt.from_rotation(rotation_from_ypr(yaw, pitch, roll), np.eye(2))
        assert (float(tilt.roll), float(tilt.pitch)) == pytest.approx((roll, pitch), abs=1e-12)


def _yaw(sun_head, sun_enu, roll, pitch):
    return float(solve_heading(sun_head, np.zeros((3, 3)), sun_enu,
                               Tilt.from_stddev(roll, pitch, 0.0, 0.0), NO_EPHEMERIS).yaw)


def _elevation_residual(sun_head, sun_enu, roll, pitch):
    return float(solve_heading(sun_head, np.zeros((3, 3)), sun_enu,
                               Tilt.from_stddev(roll, pitch, 0.0, 0.0),
                               NO_EPHEMERIS).elevation_residual)


@pytest.mark.parametrize(("yaw", "pitch", "roll", "az", "el"),
                         [(0.4, 0.1, -0.2, 1.0, 0.3), (-2.5, -0.3, 0.25, -2.0, 1.1),
                          (3.0, 0.05, 0.4, 0.2, 0.6)])
def test_variances_match_numerical_derivatives(yaw, pitch, roll, az, el):
    e = from_azimuth_elevation(az, el)
    s = rotation_from_ypr(yaw, pitch, roll).T @ e
    h = 1e-6
    for f, row in ((_yaw, 0), (_elevation_residual, 1)):
        # Tangent directions of the sun: a unit covariance along each gives (J b)^2.
        for b in tangent_basis(s).T:
            numeric = (f(s + h * b, e, roll, pitch) - f(s - h * b, e, roll, pitch)) / (2 * h)
            out = solve_heading(s, np.outer(b, b), e, Tilt.from_stddev(roll, pitch, 0.0, 0.0),
                                NO_EPHEMERIS)
            var = out.yaw_variance if row == 0 else out.elevation_residual_variance
            assert var == pytest.approx(numeric ** 2, rel=1e-6, abs=1e-14)
        for k in range(2):
            step = np.eye(2)[k] * h
            numeric = (f(s, e, roll + step[0], pitch + step[1])
                       - f(s, e, roll - step[0], pitch - step[1])) / (2 * h)
            out = solve_heading(s, np.zeros((3, 3)), e,
                                Tilt(np.float64(roll), np.float64(pitch), np.diag(np.eye(2)[k])),
                                NO_EPHEMERIS)
            if row == 0:
                assert out.yaw_variance == pytest.approx(numeric ** 2, rel=1e-6, abs=1e-14)
                # cov(tilt angle k, yaw) = J_k for a unit variance of angle k
                assert out.covariance[k, 2] == pytest.approx(numeric, rel=1e-6, abs=1e-9)
                assert out.covariance[2, k] == out.covariance[k, 2]
            else:
                assert out.elevation_residual_variance == pytest.approx(numeric ** 2, rel=1e-6,
                                                                        abs=1e-14)


def test_variance_matches_monte_carlo_of_sun_and_tilt_noise():
    rng = np.random.default_rng(5)
    yaw, pitch, roll = 1.2, 0.15, -0.1
    e = from_azimuth_elevation(-0.7, 0.9)
    s = rotation_from_ypr(yaw, pitch, roll).T @ e
    basis = tangent_basis(s)
    tangent_cov = np.array([[4e-5, 1e-5], [1e-5, 1e-5]])
    cov_s = basis @ tangent_cov @ basis.T
    cov_tilt = np.array([[3e-5, -1e-5], [-1e-5, 2e-5]])
    n = 200_000
    ds = rng.multivariate_normal(np.zeros(2), tangent_cov, n) @ basis.T
    noisy = s + ds
    noisy /= np.linalg.norm(noisy, axis=1, keepdims=True)
    tilt = rng.multivariate_normal([roll, pitch], cov_tilt, n)
    samples = solve_heading(noisy, np.zeros((n, 3, 3)), e,
                            Tilt.from_stddev(tilt[:, 0], tilt[:, 1], 0.0, 0.0), NO_EPHEMERIS)
    predicted = solve_heading(s, cov_s, e, Tilt(np.float64(roll), np.float64(pitch), cov_tilt),
                              NO_EPHEMERIS)
    err = wrap_turn(samples.yaw - yaw)
    assert np.var(err) == pytest.approx(float(predicted.yaw_variance), rel=0.02)
    full = np.cov(np.stack((tilt[:, 0], tilt[:, 1], err)))
    np.testing.assert_allclose(full, predicted.covariance, rtol=0.05, atol=2e-7)
    assert np.var(samples.elevation_residual) == pytest.approx(
        float(predicted.elevation_residual_variance), rel=0.02)


@pytest.fixture(scope="module")
def nees_scenes():
    """The NEES test's scenes and its generator after them: each noise case draws the same,
    their ephemeris computed once."""
    rng = np.random.default_rng(11)
    return _scenes(rng, 1100, 5.0, 80.0), rng


@pytest.mark.parametrize(("voltage_noise", "tilt_stddev_deg"),
                         [(0.002, 0.2), (0.005, 0.05), (0.001, 0.5)],
                         ids=["balanced", "sun_dominated", "tilt_dominated"])
def test_nees_over_simulated_cycles_is_one(voltage_noise, tilt_stddev_deg, nees_scenes):
    scenes, after = nees_scenes
    rng = copy.deepcopy(after)
    tilt_stddev = math.radians(tilt_stddev_deg)
    rows = [row for row in _simulate(rng, 1100, 5.0, 80.0, voltage_noise, tilt_stddev, scenes=scenes)
            if row[2].status == EstimateStatus.OK]
    yaw, cycles, estimates, tilt = zip(*rows)
    tilt = np.array(tilt)
    # the batch of the compass (test_batch_equals_one_by_one)
    heading = solve_heading(np.array([e.direction for e in estimates]),
                            np.array([e.covariance for e in estimates]),
                            np.array([c.sun_enu for c in cycles]),
                            Tilt.from_stddev(tilt[:, 0], tilt[:, 1], tilt_stddev, tilt_stddev), CONFIG)
    ok = heading.status == HeadingStatus.OK
    nees = wrap_turn(heading.yaw[ok] - np.array(yaw)[ok]) ** 2 / heading.yaw_variance[ok]
    assert len(nees) >= 1000
    assert 0.8 <= np.mean(nees) <= 1.2, np.mean(nees)
    # 1-DOF: 99.7 % within 3 sigma when the covariance is honest
    assert np.mean(nees <= 9.0) >= 0.99


@pytest.mark.parametrize(("low", "high", "expected"),
                         [(80.5, 89.0, HeadingStatus.SUN_TOO_HIGH), (-20.0, 4.5, HeadingStatus.SUN_TOO_LOW)])
def test_no_yaw_with_the_sun_beyond_the_limits_in_simulation(low, high, expected):
    rng = np.random.default_rng(12)
    near_noon = expected == HeadingStatus.SUN_TOO_HIGH
    for row in _simulate(rng, 100, low, high, 0.002, 0.0, near_noon):
        heading = _heading(row, row[3], 0.0)
        assert heading.status == expected and np.isnan(heading.yaw)


def test_configured_limits_apply():
    config = HeadingConfig(max_sun_elevation=math.radians(60.0),
                           min_sun_elevation=math.radians(20.0))
    el = np.radians([10.0, 19.9, 20.1, 40.0, 59.9, 60.1, 75.0])
    e = from_azimuth_elevation(np.zeros(el.size), el)
    heading = solve_heading(e, np.zeros((el.size, 3, 3)), e, Tilt.from_stddev(0.0, 0.0, 0.0, 0.0),
                            config)
    np.testing.assert_array_equal(
        heading.status,
        [HeadingStatus.SUN_TOO_LOW] * 2 + [HeadingStatus.OK] * 3 + [HeadingStatus.SUN_TOO_HIGH] * 2)
    assert np.all(np.isnan(heading.yaw[heading.status != HeadingStatus.OK]))
    np.testing.assert_allclose(heading.yaw[heading.status == HeadingStatus.OK], 0.0, atol=1e-12)


def test_the_ephemeris_fixes_the_suns_sign_and_a_wrong_tilt_is_inconsistent():
    e = from_azimuth_elevation(0.5, 0.7)
    s = rotation_from_ypr(0.2, 0.0, 0.0).T @ e
    cov = 1e-6 * (np.eye(3) - np.outer(s, s))
    tilt = Tilt.from_stddev(0.0, 0.0, math.radians(0.1), math.radians(0.1))
    right = solve_heading(s, cov, e, tilt)
    assert right.status == HeadingStatus.OK and abs(right.yaw - 0.2) < 1e-12
    # An estimator's wrong sign (the sun below the horizon) gives the same yaw.
    flipped = solve_heading(-s, cov, e, tilt)
    assert flipped.status == HeadingStatus.OK and abs(flipped.yaw - 0.2) < 1e-12
    wrong = Tilt.from_stddev(0.0, math.radians(5.0), math.radians(0.1), math.radians(0.1))
    assert solve_heading(s, cov, e, wrong).status == HeadingStatus.INCONSISTENT
    off = dataclasses.replace(CONFIG, consistency_significance=0.0)
    assert solve_heading(s, cov, e, wrong, off).status == HeadingStatus.OK


@pytest.mark.parametrize(("field", "value"), [
    ("max_sun_elevation", 0.0), ("max_sun_elevation", math.pi / 2),
    ("min_sun_elevation", math.radians(80.0)), ("min_sun_elevation", -2.0),
    ("consistency_significance", 1.0), ("ephemeris_stddev", 0.0)])
def test_bad_config_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        HeadingConfig(**{field: value})


def test_batch_equals_one_by_one():
    rng = np.random.default_rng(6)
    el = rng.uniform(0.1, 1.3, 20)
    e = from_azimuth_elevation(rng.uniform(-np.pi, np.pi, 20), el)
    s = e + rng.normal(0.0, 0.01, e.shape)
    cov = np.stack([1e-4 * (np.eye(3) - np.outer(v, v) / (v @ v)) for v in s])
    roll, pitch = rng.normal(0.0, 0.1, (2, 20))
    batch = solve_heading(s, cov.reshape(20, 9), e, Tilt.from_stddev(roll, pitch, 0.01, 0.02))
    for k in range(20):
        one = solve_heading(s[k], cov[k], e[k], Tilt.from_stddev(roll[k], pitch[k], 0.01, 0.02))
        assert one.status == batch.status[k]
        np.testing.assert_allclose(one.covariance, batch.covariance[k], rtol=1e-12, atol=1e-18)
        np.testing.assert_allclose(one.yaw, batch.yaw[k], rtol=1e-12)
    assert azimuth_elevation(e)[1] == pytest.approx(batch.sun_elevation)
