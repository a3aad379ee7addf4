"""Pipeline: validation, gating, degeneracy, sign, outliers, multi-epoch window, batch == scalar."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from polsun_core import geometry as g
from polsun_core import sensor_model as sm
from polsun_core.head import EstimateStatus, HeadGeometry
from polsun_core.pipeline import EstimatorConfig, SunEstimator
from polsun_core.sky import RayleighSky

SIX = HeadGeometry.from_degrees([10, 11, 12, 13, 14, 15], [0, 0, 72, 144, 216, 288], [90, 45, 45, 45, 45, 45])
SINGLE = EstimatorConfig(fit_sky_model="")
"""The single-scattering estimator, whose kernels, gates and window most tests here are about."""
PATHS = ["", "berry"]
"""fit_sky_model of both estimator paths, for what both must do alike."""


def _voltages(geometry, sun, degree=0.5, rng=None, sigma=0.0):
    """degree: a value or one per sensor; None: a single-scattering sky's (d_max 0.6), which the
    default estimator's model-error check takes for one (constant degrees it does not)."""
    phi = g.phi_from_sun(sun, geometry.mount_azimuth, geometry.mount_elevation)
    if degree is None:
        degree = RayleighSky(0.6).polarization(sun, geometry.rows[:, 2])[0]
    u1, u2 = sm.forward(phi, degree, geometry.unit_angle)
    if rng is not None:
        u1 = u1 + rng.normal(0, sigma, u1.shape)
        u2 = u2 + rng.normal(0, sigma, u2.shape)
    return u1, u2


def _angle(u, v):
    return float(np.arctan2(np.linalg.norm(np.cross(u, v)), np.dot(u, v)))


def _run(estimator, geometry, u1, u2, status=None, orientation=None):
    status = [0] * geometry.size if status is None else status
    return estimator.estimate(list(geometry.sensor_ids), u1, u2, status, orientation)


# ------------------------------------------------------------------ validation
@pytest.mark.parametrize(("kwargs", "field"), [
    ({"mount_elevation_deg": [90, 91]}, "mount_elevation_deg"),
    ({"unit_angle_deg": 90.0}, "unit_angle_deg"),
    ({"unit_angle_deg": 0.0}, "unit_angle_deg"),
    ({"unit_angle_deg": 90.0 - 1e-8}, "unit_angle_deg"),
    ({"mount_azimuth_deg": [0, float("nan")]}, "mount_azimuth_deg"),
    ({"mount_azimuth_deg": [0]}, "mount_azimuth_deg"),
    ({"sensor_ids": [1, 1]}, "sensor_ids"),
    ({"sensor_ids": [], "mount_azimuth_deg": [], "mount_elevation_deg": []}, "sensor_ids"),
])
def test_head_geometry_from_degrees_names_the_bad_parameter(kwargs, field):
    args = {"sensor_ids": [1, 2], "mount_azimuth_deg": [0, 0], "mount_elevation_deg": [90, 60],
            "unit_angle_deg": 45.0} | kwargs
    with pytest.raises(ValueError, match=f"^{field}: "):
        HeadGeometry.from_degrees(**args)


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"solver": "lsq"}, "solver"), ({"min_degree_of_polarization": 1.0}, "min_degree_of_polarization"),
    ({"voltage_noise_stddev": 0.0}, "voltage_noise_stddev"), ({"window_cycles": 0}, "window_cycles"),
    ({"hemisphere_prior_axis": (0, 0, 0)}, "hemisphere_prior_axis"),
    ({"degeneracy_threshold": 0.0}, "degeneracy_threshold"),
    ({"chi2_significance": 1.5}, "chi2_significance"),
    ({"max_sign_error_probability": 0.5}, "max_sign_error_probability"),
    ({"sun_elevation_stddev": 0.0}, "sun_elevation_stddev"),
    ({"continuity_max_angle": 2.0}, "continuity_max_angle"),
])
def test_config_validation_names_the_field(kwargs, field):
    with pytest.raises(ValueError, match=f"^{field}: "):
        EstimatorConfig(**kwargs)


def test_per_sensor_noise_length_must_match_geometry():
    with pytest.raises(ValueError, match=r"^voltage_noise_stddev: "):
        SunEstimator(SIX, EstimatorConfig(voltage_noise_stddev=(0.01, 0.02)))


# ------------------------------------------------------------------ basic estimate
@pytest.mark.parametrize("sky", PATHS)
def test_noise_free_estimate_recovers_sun_with_consistent_outputs(sky):
    sun = g.from_azimuth_elevation(0.9, 0.7)
    est = _run(SunEstimator(SIX, EstimatorConfig(fit_sky_model=sky, neutral_point_distance_deg=0.0)), SIX,
               *_voltages(SIX, sun))
    assert est.status == EstimateStatus.OK and est.sensors_used == 6 and est.solver == "ml"
    assert _angle(est.direction, sun) < 1e-9
    assert est.azimuth == pytest.approx(0.9) and est.elevation == pytest.approx(0.7)
    assert est.covariance.shape == (9,) and np.all(np.isfinite(est.covariance))
    assert est.azimuth_stddev > 0 and est.elevation_stddev > 0
    assert [m.sensor_id for m in est.measurements] == list(SIX.sensor_ids)
    for m in est.measurements:
        assert m.used and m.reason == "" and abs(np.dot(m.e_vector, sun)) < 1e-12


@pytest.mark.parametrize("sky", PATHS)
def test_channel_status_missing_sensors_and_unknown_ids_are_reported(sky):
    sun = g.from_azimuth_elevation(0.9, 0.7)
    u1, u2 = _voltages(SIX, sun)
    u1[4] = np.nan
    u1[5] = 2.0
    ids = [10, 11, 12, 14, 15, 99]  # 13 is missing, 99 is not in the geometry
    est = SunEstimator(SIX, EstimatorConfig(fit_sky_model=sky)).estimate(
        ids, [u1[0], u1[1], u1[2], u1[4], u1[5], 0.0], [u2[0], u2[1], u2[2], u2[4], u2[5], 0.0],
        [0, 2, 0, 0, 0, 0])
    reasons = {m.sensor_id: m.reason for m in est.measurements}
    assert reasons == {10: "", 11: "saturated", 12: "", 13: "missing", 14: "invalid_voltage", 15: "saturated"}
    assert est.sensors_used == 2 and est.sensors_ignored == 1
    assert math.isnan(est.measurements[3].phi)


@pytest.mark.parametrize("sky", PATHS)
def test_fewer_than_two_usable_sensors_is_insufficient(sky):
    sun = g.from_azimuth_elevation(0.9, 0.7)
    u1, u2 = _voltages(SIX, sun)
    est = _run(SunEstimator(SIX, EstimatorConfig(fit_sky_model=sky)), SIX, u1, u2, [0, 1, 1, 1, 1, 3])
    assert est.status == EstimateStatus.INSUFFICIENT and est.sensors_used == 1
    assert np.all(np.isnan(est.direction))


def test_low_degree_sensors_are_dropped():
    # The single-scattering path's gate (the sky fit's is test_sky_fit's cloud test).
    sun = g.from_azimuth_elevation(0.9, 0.7)
    degree = np.array([0.5, 0.02, 0.5, 0.5, 0.03, 0.5])
    est = _run(SunEstimator(SIX, EstimatorConfig(fit_sky_model="", min_degree_of_polarization=0.05)), SIX,
               *_voltages(SIX, sun, degree))
    assert [m.reason for m in est.measurements] == ["", "low_degree", "", "", "low_degree", ""]
    assert est.sensors_used == 4 and _angle(est.direction, sun) < 1e-9


# ------------------------------------------------------------------ seed two-sensor experiment
def test_seed_two_sensor_jump_is_flagged_degenerate_by_ml():
    # Seed sec. 3: A1 = (0 deg, 90 deg), A2 = (0 deg, 60 deg), low evening sun, turntable steps
    # of 10 deg turn the sun about z; at 90 deg the sun is coplanar with both view directions.
    head = HeadGeometry.from_degrees([1, 2], [0, 0], [90, 60], 45.0)
    rng = np.random.default_rng(7)
    lsq = SunEstimator(head, EstimatorConfig(fit_sky_model="", solver="seed_lsq", voltage_noise_stddev=0.001))
    ml = SunEstimator(head, EstimatorConfig(fit_sky_model="", solver="ml", voltage_noise_stddev=0.001))
    for step in range(0, 190, 10):
        sun = g.from_azimuth_elevation(math.radians(90.0 + step), math.radians(5.0))
        u1, u2 = _voltages(head, sun, 0.6, rng, 0.001)
        e_lsq, e_ml = _run(lsq, head, u1, u2), _run(ml, head, u1, u2)
        if step == 90:
            assert math.degrees(_angle(e_lsq.direction, sun)) > 10.0  # the seed's jump
            assert e_ml.status == EstimateStatus.DEGENERATE
        elif abs(step - 90) >= 20:
            assert e_ml.status == EstimateStatus.OK
            assert math.degrees(_angle(e_ml.direction, sun)) < 2.0


# ------------------------------------------------------------------ sign
@pytest.mark.parametrize("sky", PATHS)
def test_sign_follows_hemisphere_prior_axis(sky):
    sun = g.from_azimuth_elevation(0.9, 0.4)
    u1, u2 = _voltages(SIX, sun, None)
    config = EstimatorConfig(fit_sky_model=sky, neutral_point_distance_deg=0.0)
    up = _run(SunEstimator(SIX, config), SIX, u1, u2)
    down = _run(SunEstimator(SIX, dataclasses.replace(config, hemisphere_prior_axis=(0, 0, -1))), SIX, u1, u2)
    assert _angle(up.direction, sun) < 1e-9 and _angle(down.direction, -sun) < 1e-9


@pytest.mark.parametrize(("noise", "status"), [(0.0005, EstimateStatus.OK),
                                              (0.02, EstimateStatus.AMBIGUOUS)])
def test_sun_near_the_priors_horizon_is_ok_with_a_small_sigma_and_ambiguous_with_a_large_one(noise, status):
    # 1° above the prior's horizon: the sign is wrong with probability Φ(−1° / σ_el) (signs.py),
    # σ_el from the cycle's own covariance, which scales with the configured noise.
    estimator = SunEstimator(SIX, EstimatorConfig(fit_sky_model="", voltage_noise_stddev=noise))
    sun = g.from_azimuth_elevation(0.5, math.radians(1.0))
    est = _run(estimator, SIX, *_voltages(SIX, sun, None))
    p_wrong = 0.5 * math.erfc(math.radians(1.0) / est.elevation_stddev / math.sqrt(2.0))
    assert est.status == status
    assert (p_wrong <= 1e-3) == (status == EstimateStatus.OK)
    assert _angle(est.direction, sun) < 1e-9  # the prior's side either way


def test_sun_on_head_horizon_without_history_is_ambiguous_then_continuity_resolves():
    estimator = SunEstimator(SIX, EstimatorConfig(fit_sky_model="", voltage_noise_stddev=0.02))
    on_horizon = g.from_azimuth_elevation(0.5, math.radians(1.0))
    assert _run(estimator, SIX, *_voltages(SIX, on_horizon)).status == EstimateStatus.AMBIGUOUS
    # A clear sun first, then the horizon sun: continuity with the last good estimate decides.
    clear = g.from_azimuth_elevation(0.5, math.radians(10.0))
    assert _run(estimator, SIX, *_voltages(SIX, clear)).status == EstimateStatus.OK
    below = g.from_azimuth_elevation(0.5, math.radians(-1.0))
    est = _run(estimator, SIX, *_voltages(SIX, below))
    assert est.status == EstimateStatus.OK and _angle(est.direction, below) < 1e-9


def test_a_wrong_sign_carried_by_continuity_is_dropped_once_the_evidence_turns():
    # Two sensors at dusk (the seed's head): the sun 3° up with σ_el ≈ 1°.  The chain starts
    # from a wrong sign at full odds (a noisy cycle that went out OK); noisy cycles each give
    # ~3σ evidence for the true side.  The wrong sign must be dropped via AMBIGUOUS, never
    # flip straight to OK, and never come back.
    head = HeadGeometry.from_degrees([1, 2], [0, 0], [90, 60], [45, 45])
    estimator = SunEstimator(head, EstimatorConfig(fit_sky_model="", voltage_noise_stddev=0.002))
    rng = np.random.default_rng(13)
    sun = g.from_azimuth_elevation(0.3, math.radians(3.0))
    estimator._signs.last, estimator._signs.log_odds = tuple((-sun).tolist()), 30.0
    history = []
    for _ in range(60):
        est = _run(estimator, head, *_voltages(head, sun, None, rng=rng, sigma=0.002))
        if est.status in (EstimateStatus.OK, EstimateStatus.AMBIGUOUS):
            history.append((float(np.dot(est.direction, sun)) > 0.0, est.status == EstimateStatus.OK))
    assert len(history) >= 50
    right = [r for r, _ in history]
    first_right = right.index(True)
    assert 0 < first_right < 20
    assert all(right[first_right:])
    assert not history[first_right][1]  # the turn itself is AMBIGUOUS
    assert any(ok for _, ok in history[first_right:])  # and the right sign is OK again later
# ------------------------------------------------------------------ outliers
def test_chi2_rejects_one_wrong_e_vector_among_six():
    rng = np.random.default_rng(3)
    sun = g.from_azimuth_elevation(-1.2, 0.8)
    phi = g.phi_from_sun(sun, SIX.mount_azimuth, SIX.mount_elevation)
    phi[3] += math.radians(25.0)  # a reflection / calibration fault on sensor 13
    u1, u2 = sm.forward(phi, 0.5, SIX.unit_angle)
    u1 += rng.normal(0, 0.002, 6)
    u2 += rng.normal(0, 0.002, 6)
    est = _run(SunEstimator(SIX, EstimatorConfig(fit_sky_model="", voltage_noise_stddev=0.002)), SIX, u1, u2)
    assert [m.reason for m in est.measurements] == ["", "", "", "outlier", "", ""]
    assert est.status == EstimateStatus.OK and est.sensors_used == 5
    assert math.degrees(_angle(est.direction, sun)) < 1.0


def test_consistent_noisy_cycles_rarely_lose_sensors():
    rng = np.random.default_rng(4)
    estimator = SunEstimator(SIX, EstimatorConfig(fit_sky_model="", voltage_noise_stddev=0.003,
                                                  chi2_significance=0.01))
    sun = g.from_azimuth_elevation(0.3, 0.9)
    n = 400
    u1, u2 = _voltages(SIX, sun, 0.5)
    batch = estimator.estimate_batch(u1 + rng.normal(0, 0.003, (n, 6)), u2 + rng.normal(0, 0.003, (n, 6)),
                                     np.zeros((n, 6), int))
    rate = np.mean(np.any(batch.reason == sm.REASON_OUTLIER, axis=1))
    assert rate < 0.03  # significance 1 %


# ------------------------------------------------------------------ multi-epoch window
def test_three_epochs_of_rotating_two_sensor_head_give_non_degenerate_fix():
    head = HeadGeometry.from_degrees([1, 2], [0, 0], [90, 60], 45.0)
    # 15° up: the fused fix's elevation 1σ is ~2.5°, so the prior decides the sign (at 5° it
    # would be wrong with probability ~2 %: AMBIGUOUS).
    sun_enu = g.from_azimuth_elevation(math.radians(180.0), math.radians(15.0))
    single = SunEstimator(head, SINGLE)
    fused = SunEstimator(head, EstimatorConfig(fit_sky_model="", window_cycles=3))
    for yaw in (20.0, 10.0, 0.0):
        # The turntable turns clockwise: yaw decreases; the last epoch is the degenerate one.
        r = g.rotation_from_ypr(math.radians(yaw), 0.0, 0.0)
        sun_head = r.T @ sun_enu
        u1, u2 = _voltages(head, sun_head, 0.6)
        q = g.quaternion_from_matrix(r)
        est_fused = _run(fused, head, u1, u2, orientation=q)
    est_single = _run(single, head, u1, u2)
    assert est_single.status == EstimateStatus.DEGENERATE
    assert est_fused.status == EstimateStatus.OK
    assert est_fused.epochs_used == 3 and est_fused.measurements_used == 6
    assert _angle(est_fused.direction, sun_head) < 1e-9


def test_window_is_off_without_orientation():
    head = HeadGeometry.from_degrees([1, 2], [0, 0], [90, 60], 45.0)
    fused = SunEstimator(head, EstimatorConfig(fit_sky_model="", window_cycles=3))
    sun = g.from_azimuth_elevation(math.radians(180.0), math.radians(5.0))
    for _ in range(3):
        est = _run(fused, head, *_voltages(head, sun, 0.6))
    assert est.epochs_used == 1 and est.status == EstimateStatus.DEGENERATE


# ------------------------------------------------------------------ batch == scalar
@pytest.mark.parametrize("solver", ["ml", "eigen", "seed_lsq"])
def test_batch_path_equals_scalar_path(solver):
    rng = np.random.default_rng(12)
    n_cycles = 300
    az = np.cumsum(rng.normal(0, 0.05, n_cycles))
    el = np.clip(0.5 + np.cumsum(rng.normal(0, 0.05, n_cycles)), -0.3, 1.4)
    suns = g.from_azimuth_elevation(az, el)
    volts = [_voltages(SIX, s, rng.uniform(0.02, 0.7, 6), rng, 0.004) for s in suns]
    u1 = np.array([v[0] for v in volts])
    u2 = np.array([v[1] for v in volts])
    status = np.where(rng.random((n_cycles, 6)) < 0.1, rng.integers(1, 4, (n_cycles, 6)), 0)
    u2[rng.random((n_cycles, 6)) < 0.03] += 0.3  # outliers
    config = EstimatorConfig(fit_sky_model="", solver=solver, voltage_noise_stddev=0.004)
    batch = SunEstimator(SIX, config).estimate_batch(u1, u2, status)
    scalar = SunEstimator(SIX, config)
    seen = set()
    for k in range(n_cycles):
        est = _run(scalar, SIX, u1[k], u2[k], status[k].tolist())
        seen.add(est.status)
        assert est.status == batch.status[k]
        assert est.sensors_used == batch.sensors_used[k]
        assert [m.reason for m in est.measurements] == [sm.REASON_NAMES[r] for r in batch.reason[k]]
        for name, value in (("direction", est.direction), ("covariance", est.covariance),
                            ("azimuth", est.azimuth), ("elevation", est.elevation),
                            ("azimuth_stddev", est.azimuth_stddev), ("chi2", est.chi2),
                            ("elevation_stddev", est.elevation_stddev)):
            np.testing.assert_allclose(value, getattr(batch, name)[k], rtol=1e-12, atol=1e-12,
                                       equal_nan=True, err_msg=name)
        np.testing.assert_allclose([m.phi for m in est.measurements], batch.phi[k], rtol=0, atol=1e-12)
    assert EstimateStatus.OK in seen
