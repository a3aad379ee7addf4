"""Calibrated sensor model: the ideal special case, forward/inverse, what voltages cannot separate."""
from __future__ import annotations

import dataclasses
import re

import numpy as np
import pytest

from polsun_core import calibration as cal
from polsun_core import sensor_model as sm
from polsun_core.geometry import phi_from_sun, wrap_half_turn
from polsun_core.head import HeadGeometry
from polsun_core.head_sim import HeadSimConfig, HeadSimulator

HEAD = HeadGeometry.from_degrees(range(6), [0, 0, 72, 144, 216, 288], [90, 60, 60, 60, 60, 60], 45.0)
N = HEAD.size


def _eq2_ratio(phi, d, alpha):
    """Seed eq. 2 in its published ratio form (the oracle)."""
    c1, c2 = d * np.cos(2 * phi), d * np.cos(2 * (phi + alpha))
    return 0.5 * np.log10((1 - c1) / (1 + c1)), 0.5 * np.log10((1 - c2) / (1 + c2))


def _random_errors(seed: int, scale: float = 1.0) -> cal.SensorErrors:
    return cal.draw_errors(np.random.default_rng(seed), N, mount_stddev=np.radians(0.5) * scale,
                           roll_stddev=np.radians(0.5) * scale,
                           polarizer_offset_stddev=np.radians(1.0) * scale,
                           unit_angle_stddev=np.radians(0.5) * scale, gain_stddev=0.02 * scale,
                           offset_stddev=0.005 * scale)


def _polarization(k: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.uniform(-np.pi / 2, np.pi / 2, (k, N)), rng.uniform(0.05, 0.9, (k, N))


def test_ideal_model_is_eq2_and_todays_inverse():
    phi, d = _polarization(2000)
    ideal = cal.SensorErrors.zeros(N)
    u1, u2 = cal.forward(phi, d, HEAD, ideal)
    r1, r2 = _eq2_ratio(phi, d, HEAD.unit_angle)
    np.testing.assert_allclose(u1, r1, rtol=0, atol=1e-12)
    np.testing.assert_allclose(u2, r2, rtol=0, atol=1e-12)
    # today's inversion, bit for bit, reasons included
    u1[0, 0], u2[1, 2] = np.nan, 2.5
    mine, today = cal.inverse(u1, u2, HEAD, ideal), sm.inverse(u1, u2, HEAD.unit_angle)
    for a, b in zip(mine, today):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(cal.sensor_frames(HEAD, ideal), HEAD.rows)


def test_forward_then_inverse_is_identity_with_errors():
    phi, d = _polarization(5000, seed=1)
    errors = _random_errors(3, scale=3.0)
    u1, u2 = cal.forward(phi, d, HEAD, errors)
    back = cal.inverse(u1, u2, HEAD, errors)
    assert np.all(back.reason == sm.REASON_NONE)
    np.testing.assert_allclose(wrap_half_turn(back.phi - phi), 0.0, atol=1e-9)
    np.testing.assert_allclose(back.degree, d, atol=1e-9)
    # and the ideal inverse is wrong on the same voltages: the errors matter
    naive = sm.inverse(u1, u2, HEAD.unit_angle)
    assert np.nanmax(np.abs(wrap_half_turn(naive.phi - phi))) > np.radians(1.0)


def test_forward_matches_the_written_model():
    phi, d = _polarization(100, seed=2)
    e = _random_errors(4)
    u1, u2 = cal.forward(phi, d, HEAD, e)
    p = phi - e.roll
    r1, _ = _eq2_ratio(p + e.polarizer_offset, d, 0.0)
    r2, _ = _eq2_ratio(p + HEAD.unit_angle + e.unit_angle, d, 0.0)
    np.testing.assert_allclose(u1, (1 + e.gain[:, 0]) * r1 + e.offset[:, 0], atol=1e-12)
    np.testing.assert_allclose(u2, (1 + e.gain[:, 1]) * r2 + e.offset[:, 1], atol=1e-12)


def test_rail_is_judged_on_the_measured_voltages():
    errors = dataclasses.replace(cal.SensorErrors.zeros(N), gain=np.full((N, 2), -0.05))
    u1 = np.array([[2.0, 1.95, 0.1, 0.1, 0.1, 0.1]])
    u2 = np.full((1, N), -0.1)
    back = cal.inverse(u1, u2, HEAD, errors)
    assert back.reason[0, 0] == sm.REASON_SATURATED
    # 1.95 V is below the rail, but 2.05 V after the gain: beyond the model, not saturated
    assert back.reason[0, 1] == sm.REASON_INVALID_VOLTAGE
    assert np.all(back.reason[0, 2:] == sm.REASON_NONE)
    assert np.all(np.isnan(back.phi[0, :2])) and np.all(np.isfinite(back.phi[0, 2:]))


def test_roll_moves_voltages_exactly_like_a_common_polarizer_offset():
    phi, d = _polarization(500, seed=5)
    base = _random_errors(6)
    eps = np.radians(0.7)
    rolled = dataclasses.replace(base, roll=base.roll + eps)
    turned = dataclasses.replace(base, polarizer_offset=base.polarizer_offset - eps,
                                 unit_angle=base.unit_angle - eps)
    for a, b in zip(cal.forward(phi, d, HEAD, rolled), cal.forward(phi, d, HEAD, turned)):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-14)


def test_zenith_sensor_mount_azimuth_is_a_roll():
    sun = np.array([0.3, -0.5, 0.8])
    sun /= np.linalg.norm(sun)
    base = _random_errors(7, scale=0.0)
    eps = np.radians(1.3)
    turned = dataclasses.replace(base, mount_azimuth=base.mount_azimuth + eps * (HEAD.mount_elevation > 1.5))
    rolled = dataclasses.replace(base, roll=base.roll + eps * (HEAD.mount_elevation > 1.5))
    phi_turned = phi_from_sun(sun, *(g + e for g, e in ((HEAD.mount_azimuth, turned.mount_azimuth),
                                                         (HEAD.mount_elevation, turned.mount_elevation))))
    phi_nominal = phi_from_sun(sun, HEAD.mount_azimuth, HEAD.mount_elevation)
    d = np.full(N, 0.5)
    a = cal.forward(phi_turned, d, HEAD, turned)
    b = cal.forward(phi_nominal, d, HEAD, rolled)
    np.testing.assert_allclose(a[0][0], b[0][0], atol=1e-14)  # the zenith sensor: identical
    np.testing.assert_allclose(a[1][0], b[1][0], atol=1e-14)


def test_extinction_is_not_separable_from_gain_at_skylight_degrees():
    """Oracle: U = (1 + g) F(e d cos 2φ); the correlation of dU/dg and dU/de over a full turn."""
    phi = np.linspace(-np.pi / 2, np.pi / 2, 721)
    for d in (0.2, 0.4, 0.6):
        x = d * np.cos(2 * phi)
        du_dg = -np.arctanh(x) / sm.LN10
        du_de = -x / (sm.LN10 * (1 - x**2))
        corr = np.dot(du_dg, du_de) / np.linalg.norm(du_dg) / np.linalg.norm(du_de)
        assert corr > 0.99, (d, corr)


def test_simulator_draws_in_this_parametrisation():
    config = HeadSimConfig(sim_start_time="2015-07-07T00:00:00Z", turntable_step_deg=30.0,
                           turntable_dwell_s=0.5, mount_error_stddev_deg=0.5, roll_error_stddev_deg=0.5,
                           polarizer_offset_stddev_deg=1.0, unit_angle_error_stddev_deg=0.5,
                           gain_error_stddev=0.02, offset_error_stddev_v=0.005, seed=3)
    sim = HeadSimulator(config, HEAD)
    e = sim.errors
    expected = _random_errors(0)  # same stddevs; the draw itself comes from the sim's stream
    for f in dataclasses.fields(e):
        value = getattr(e, f.name)
        assert value.shape == getattr(expected, f.name).shape and np.all(value != 0.0), f.name
    batch = sim.simulate_batch(60)
    # oracle: Rayleigh φ in the mounts as built, from the head-frame sun (geometry.phi_from_sun)
    for k in (0, 17, 59):
        phi = phi_from_sun(batch.sun_head[k], HEAD.mount_azimuth + e.mount_azimuth,
                           HEAD.mount_elevation + e.mount_elevation)
        np.testing.assert_allclose(wrap_half_turn(batch.phi[k] - phi), 0.0, atol=1e-9)
    u1, u2 = cal.forward(batch.phi, batch.degree, HEAD, e)
    np.testing.assert_allclose(batch.u1, u1, atol=1e-15)
    np.testing.assert_allclose(batch.u2, u2, atol=1e-15)
    back = cal.inverse(batch.u1, batch.u2, HEAD, e)
    np.testing.assert_allclose(wrap_half_turn(back.phi - batch.phi), 0.0, atol=1e-9)


def test_parameters_round_trip_gives_the_same_voltages():
    from polsun_core import calibration_parameters as cp
    from polsun_core.sky import RayleighSky

    errors = _random_errors(8)
    # the zenith sensor tilted past its zenith: written as (λ + 180°, 180° − θ)
    errors = dataclasses.replace(errors, mount_elevation=np.abs(errors.mount_elevation))
    cov = np.diag(np.arange(1.0, 6 * len(cal.KINDS) + 1)) * 1e-8
    values = cp.to_parameters(HEAD, errors, cov)
    assert max(values["mount_elevation_deg"]) <= 90.0
    back = cp.from_parameters(values, HEAD.sensor_ids)
    rng = np.random.default_rng(9)
    sun = rng.normal(size=(200, 3))
    sun /= np.linalg.norm(sun, axis=1, keepdims=True)
    rotation = np.broadcast_to(np.eye(3), (200, 3, 3))
    sky = RayleighSky(0.7)
    phi_a, d_a = cal.sensor_polarization(sky, sun, rotation, cal.sensor_frames(HEAD, errors))
    phi_b, d_b = cal.sensor_polarization(sky, sun, rotation, cal.sensor_frames(back.geometry, back.errors))
    written = cal.forward(phi_b, d_b, back.geometry, back.errors)
    for a, b in zip(cal.forward(phi_a, d_a, HEAD, errors), written):
        np.testing.assert_allclose(a, b, atol=1e-12)
    np.testing.assert_allclose(np.diag(back.covariance), np.diag(cov))
    assert values["mount_elevation_deg_stddev"][1] == np.degrees(np.sqrt(cov[10, 10]))


def test_parameters_of_another_head_are_refused_naming_the_mismatch():
    from polsun_core import calibration_parameters as cp

    values = cp.to_parameters(HEAD, cal.SensorErrors.zeros(N), np.eye(6 * len(cal.KINDS)))
    expected = ("calibration_sensor_ids: the calibration is of sensors [0, 1, 2, 3, 4, 5], "
                "this head has sensors [0, 1, 2, 3, 4, 7]")
    with pytest.raises(ValueError, match=re.escape(expected) + "$"):
        cp.from_parameters(values, [0, 1, 2, 3, 4, 7])
    with pytest.raises(ValueError, match=r"^channel_gain_u2: expected 6 finite values"):
        cp.from_parameters({**values, "channel_gain_u2": values["channel_gain_u2"][:5]}, HEAD.sensor_ids)


def test_angle_sensitivity_matches_finite_differences():
    """Oracle: the residual φ(voltages; calibration) − φ(sun; mounts), differenced numerically."""
    errors = _random_errors(12)
    sun = np.array([0.4, -0.3, 0.85])
    sun /= np.linalg.norm(sun)
    phi, d = _polarization(40, seed=13)
    u1, u2 = cal.forward(phi, d, HEAD, errors)

    def residual(matrix):
        e = cal.SensorErrors.from_matrix(matrix)
        measured = cal.inverse(u1, u2, HEAD, e).phi
        predicted = phi_from_sun(sun, HEAD.mount_azimuth + e.mount_azimuth,
                                 HEAD.mount_elevation + e.mount_elevation)
        return wrap_half_turn(measured - predicted)

    base = errors.as_matrix()
    analytic = cal.angle_sensitivity(u1, u2, sun, HEAD, errors)
    for j in range(len(cal.KINDS)):
        h = np.zeros_like(base)
        h[:, j] = 1e-6
        numeric = (residual(base + h) - residual(base - h)) / 2e-6
        np.testing.assert_allclose(analytic[..., j], numeric, atol=1e-6, err_msg=cal.KINDS[j])
    # and the variance from noise through the gains
    sigma = np.full(N, 0.002)
    var = cal.phi_variance(u1, u2, HEAD, errors, sigma)
    j1 = (cal.inverse(u1 + 1e-7, u2, HEAD, errors).phi - cal.inverse(u1 - 1e-7, u2, HEAD, errors).phi) / 2e-7
    j2 = (cal.inverse(u1, u2 + 1e-7, HEAD, errors).phi - cal.inverse(u1, u2 - 1e-7, HEAD, errors).phi) / 2e-7
    np.testing.assert_allclose(var, sigma**2 * (j1**2 + j2**2), rtol=1e-5)


def test_angle_covariance_is_the_monte_carlo_spread():
    rng = np.random.default_rng(14)
    errors = _random_errors(15)
    sun = np.array([0.1, 0.5, 0.86])
    sun /= np.linalg.norm(sun)
    phi, d = _polarization(1, seed=16)
    u1, u2 = cal.forward(phi, d, HEAD, errors)
    p = 6 * len(cal.KINDS)
    root = rng.normal(size=(p, p)) * 1e-4
    cov = root @ root.T  # correlated across sensors
    sens = cal.angle_sensitivity(u1, u2, sun, HEAD, errors)[0]
    predicted = cal.angle_covariance(sens, cov)
    draws = rng.multivariate_normal(np.zeros(p), cov, size=20000).reshape(-1, 6, len(cal.KINDS))
    spread = np.einsum("ia,kia->ki", sens, draws)
    np.testing.assert_allclose(np.cov(spread.T), predicted, atol=0.05 * np.max(np.abs(predicted)))


def test_sun_covariance_is_the_spread_of_perturbed_solutions():
    """Oracle: the ML solver itself on angles perturbed by errors drawn from C."""
    from polsun_core import information as info
    from polsun_core.solvers import solve

    rng = np.random.default_rng(17)
    sun = np.array([0.3, 0.2, 0.93])
    sun /= np.linalg.norm(sun)
    a, b = HEAD.rows[:, 0, :], HEAD.rows[:, 1, :]
    phi = phi_from_sun(sun, HEAD.mount_azimuth, HEAD.mount_elevation)
    _, jac, basis = info.residuals(phi, a, b, sun)
    weight = rng.uniform(5e3, 5e4, N)
    root = rng.normal(size=(N, N)) * 2e-3
    angle_cov = root @ root.T
    predicted = cal.sun_covariance(jac, weight, basis, angle_cov)
    errors = rng.multivariate_normal(np.zeros(N), angle_cov, size=4000)
    solved = solve("ml", a, b, wrap_half_turn(phi + errors), np.broadcast_to(weight, errors.shape))
    solved *= np.sign(solved @ sun)[:, None]
    spread = np.cov((solved - sun).T)
    np.testing.assert_allclose(spread, predicted, atol=0.06 * np.max(np.abs(predicted)))


def test_calibrated_head_is_the_ideal_inversion_in_turned_frames():
    """The kernels' inputs of a calibration reproduce calibration.inverse's E-vectors."""
    from polsun_core.calibrated_head import CalibratedHead
    from polsun_core.calibration_parameters import from_parameters, to_parameters
    from polsun_core.solvers import e_vectors

    errors = _random_errors(21, scale=2.0)
    calibration = from_parameters(to_parameters(HEAD, errors, np.eye(6 * len(cal.KINDS)) * 1e-8),
                                  HEAD.sensor_ids)
    head = CalibratedHead(calibration)
    phi, d = _polarization(300, seed=22)
    u1, u2 = cal.forward(phi, d, HEAD, errors)
    truth = cal.inverse(u1, u2, calibration.geometry, calibration.errors)
    frames = cal.sensor_frames(calibration.geometry, calibration.errors)
    want = e_vectors(frames[:, 0], frames[:, 1], truth.phi)
    c1, c2 = head.correct(u1, u2)
    psi = sm.inverse(c1, c2, head.unit_angle())
    rows = head.rows()
    got = e_vectors(rows[:, 0], rows[:, 1], psi.phi)
    # E-vectors are axial: the two wrap their angles at different places
    got *= np.sign(np.sum(got * want, axis=-1, keepdims=True))
    np.testing.assert_allclose(got, want, atol=1e-12)
    np.testing.assert_allclose(np.cross(rows[:, 0], rows[:, 1]), frames[:, 2], atol=1e-15)
    # and the true E-vector: the light's, in the mounts as built
    np.testing.assert_allclose(np.abs(np.sum(want * e_vectors(frames[:, 0], frames[:, 1], phi), axis=-1)),
                               1.0, atol=1e-9)
    f1, f2 = head.correct_floats(u1[0].tolist(), u2[0].tolist())
    assert f1 == c1[0].tolist() and f2 == c2[0].tolist()
