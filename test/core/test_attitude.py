"""Attitude at the instant of observation: slerp and its rate correction against the matrix
exponential and the drive's exact attitude, extrapolation, the error model's honesty (NEES on
vibrating drives), relative rotations' joint errors, reasons, the mounting's and time offset's
signs, covariance frames, and the array path against the buffer."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy.linalg import expm, logm

from polsun_core import float_rotations as fr
from polsun_core.attitude import (
    Attitude,
    AttitudeBuffer,
    AttitudeConfig,
    AttitudeStatus,
    SampleStatus,
    between,
    exact_attitude,
    relative_errors,
)
from polsun_core.attitude_arrays import AttitudeTrack, ImuSamples, feed
from polsun_core.geometry import (
    matrix_from_quaternion,
    quaternion_conjugate,
    quaternion_from_matrix,
    quaternion_from_rotation_vector,
    quaternion_from_ypr,
    quaternion_multiply,
    rotation_from_ypr,
    rotation_vector_from_quaternion,
)
from polsun_core.heading import Tilt
from polsun_core.vehicle_sim import ImuSimConfig, bumpy_road, simulate_imu

MS = 1_000_000
CLEAN = ImuSimConfig(tilt_stddev_deg=0.0, yaw_error_deg=0.0, yaw_random_walk_deg=0.0,
                     gyro_bias_stddev_deg_s=0.0)
"""Orientation exact, gyro noise only: what is left of an error is the lookup's own."""
NOISY = ImuSimConfig(yaw_random_walk_deg=0.1)
"""An AHRS: tilt 0.1° (Gauss–Markov, 2 s), yaw 40° off and drifting, gyro bias and noise."""
NOISY_CONFIG = NOISY.attitude_config()
"""The AHRS as the buffer is told it (ImuSimConfig.attitude_config)."""
SMALL_COV = [1e-8, 0, 0, 0, 1e-8, 0, 0, 0, 1e-8]


def _skew(v):
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _world_error(truth, estimate):
    """δ with truth = exp([δ]×) estimate, for quaternion arrays (N, 4)."""
    return rotation_vector_from_quaternion(quaternion_multiply(truth, quaternion_conjugate(estimate)))


def _nees(error, covariance):
    return np.einsum("ki,ki->k", error, np.linalg.solve(covariance, error[..., None])[..., 0])


def _buffer(samples: ImuSamples, config: AttitudeConfig | None = None) -> AttitudeBuffer:
    buffer = AttitudeBuffer(dataclasses.replace(config or AttitudeConfig(), capacity=max(2, len(samples))))
    feed(buffer, samples)
    return buffer


def _fixed_axis_samples(times, angle, rate, rated):
    """A rotation about one fixed axis by angle(t) after a fixed start: exact quaternions and
    body rates (about a fixed axis the body rate is the axis times the angle's rate)."""
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    start = quaternion_from_ypr(0.4, -0.2, 0.1)
    q = quaternion_multiply(start, quaternion_from_rotation_vector(angle(times)[:, None] * axis))
    stamps = np.round(times * 1e9).astype(np.int64)
    n = len(times)
    samples = ImuSamples(stamps, q, np.tile(SMALL_COV, (n, 1)),
                         rate(times)[:, None] * axis if rated else None,
                         np.tile(SMALL_COV, (n, 1)) if rated else None)
    return samples, start, axis


# ------------------------------------------------------------------ interpolation
def test_slerp_without_rates_is_the_matrix_exponential_between_the_samples():
    rng = np.random.default_rng(1)
    buffer = AttitudeBuffer(AttitudeConfig(max_gap=1.0))
    r0 = rotation_from_ypr(*rng.uniform(-3, 3, 3))
    r1 = r0 @ expm(_skew(rng.normal(size=3) * 0.7))
    buffer.add(0, quaternion_from_matrix(r0), SMALL_COV)
    buffer.add(100 * MS, -quaternion_from_matrix(r1), SMALL_COV)  # either sign of a quaternion
    between = np.real(logm(r0.T @ r1))
    for fraction in (0.0, 0.1, 0.37, 0.5, 0.93):
        found = buffer.at(round(fraction * 100 * MS))
        assert not isinstance(found, AttitudeStatus)
        np.testing.assert_allclose(np.array(found.rotation()), r0 @ expm(fraction * between), atol=1e-12)
        np.testing.assert_allclose(found.angular_velocity,
                                   [between[2, 1] / 0.1, between[0, 2] / 0.1, between[1, 0] / 0.1], atol=1e-9)


def test_rate_correction_is_exact_for_a_constant_angular_acceleration():
    # angle = ω0 t + ½ ω̇ t² about a fixed axis: the corrected slerp is exact, plain slerp is off
    # by ½ a b |ω̇| (a, b: the stamp's distances to the two samples)
    w0, dw = 0.8, 30.0
    angle = lambda t: w0 * t + 0.5 * dw * t * t  # noqa: E731
    rate = lambda t: w0 + dw * t  # noqa: E731
    times = np.arange(0.0, 0.2, 0.01)
    query = np.array([0.0123, 0.0571, 0.1049, 0.1333])
    truth_rotations = matrix_from_quaternion(_fixed_axis_samples(query, angle, rate, False)[0].orientation)
    for rated in (True, False):
        samples, _, axis = _fixed_axis_samples(times, angle, rate, rated)
        buffer = _buffer(samples)
        for t, truth in zip(query, truth_rotations):
            found = buffer.at(round(t * 1e9))
            assert not isinstance(found, AttitudeStatus)
            off = np.real(logm(np.array(found.rotation()).T @ truth))
            error = np.linalg.norm([off[2, 1], off[0, 2], off[1, 0]])
            a = t - math.floor(t / 0.01 + 1e-9) * 0.01
            b = 0.01 - a
            if rated:
                assert error < 1e-12
                np.testing.assert_allclose(found.angular_velocity, rate(t) * axis, atol=1e-12)
            else:
                np.testing.assert_allclose(error, 0.5 * a * b * dw, rtol=1e-6)


def test_interpolation_follows_the_drive_far_better_than_the_sample_before():
    drive = bumpy_road(duration=20.0, seed=3)
    sim = simulate_imu(drive, dataclasses.replace(CLEAN, rate_hz=100.0, phase_s=0.0031))
    t = np.arange(1.0, 19.0, 0.02)
    stamps = np.round(t * 1e9).astype(np.int64)
    truth = drive.quaternion(t)
    found = AttitudeTrack(sim.samples).at(stamps)
    assert np.all(found.ok)
    error = np.degrees(np.linalg.norm(_world_error(truth, found.quaternion), axis=1))
    before = np.searchsorted(sim.samples.stamp, stamps, side="right") - 1
    held = np.degrees(np.linalg.norm(_world_error(truth, sim.samples.orientation[before]), axis=1))
    assert error.max() < 0.002 and held.max() > 0.3
    # the rate is interpolated linearly: off by up to h²/8 |ω̈| (0.013 rad/s here)
    np.testing.assert_allclose(found.angular_velocity, drive.angular_velocity(t), atol=0.02)


# ------------------------------------------------------------------ extrapolation
@pytest.mark.parametrize("rated", [True, False])
def test_extrapolating_a_constant_rate_is_exact(rated):
    samples, start, axis = _fixed_axis_samples(np.arange(0.0, 0.1, 0.01), lambda t: 1.3 * t,
                                               lambda t: np.full_like(t, 1.3), rated)
    buffer = _buffer(samples, AttitudeConfig(max_extrapolation=0.04))
    for ahead in (0.0, 0.004, 0.035):
        t = 0.09 + ahead
        found = buffer.at(round(t * 1e9), extrapolate=True)
        assert not isinstance(found, AttitudeStatus)
        truth = matrix_from_quaternion(start) @ expm(_skew(1.3 * t * axis))
        np.testing.assert_allclose(np.array(found.rotation()), truth, atol=1e-12)
        assert found.extrapolation == pytest.approx(ahead, abs=1e-12)
        np.testing.assert_allclose(found.angular_velocity, 1.3 * axis, atol=1e-9)


# ------------------------------------------------------------------ the error model
@pytest.mark.parametrize("rate_hz", [50.0, 100.0, 200.0, 400.0])
@pytest.mark.parametrize("rated", [True, False])
def test_interpolation_error_model_is_an_honest_one_sigma_on_a_vibrating_drive(rate_hz, rated):
    # 5 Hz, 2° vibration on 7° of sway: the motion share of the covariance against the error
    # left by the interpolation, at the head's 50 Hz cycles, over a few IMU phases
    errors, covariances = [], []
    for seed in range(3):
        drive = bumpy_road(duration=12.0, vibration_deg=2.0, seed=seed)
        phase = (seed + 0.37) / 3.0 / rate_hz
        sim = simulate_imu(drive, dataclasses.replace(CLEAN, rate_hz=rate_hz, phase_s=phase,
                                                      rate_error_ppm=50.0, report_rates=rated, seed=seed))
        t = np.arange(1.0, 11.0, 0.02)
        found = AttitudeTrack(sim.samples).at(np.round(t * 1e9).astype(np.int64))
        assert np.all(found.ok)
        errors.append(_world_error(drive.quaternion(t), found.quaternion))
        covariances.append(found.motion_covariance)
    error, covariance = np.concatenate(errors), np.concatenate(covariances)
    ratio = math.sqrt(np.mean(np.sum(error ** 2, axis=1)) / np.mean(np.trace(covariance, axis1=1, axis2=2)))
    nees = float(np.mean(_nees(error, covariance)))
    assert 0.8 < ratio < 1.25, ratio
    assert 2.0 < nees < 6.0, nees  # 3 for an honest 3-D covariance


@pytest.mark.parametrize("rated", [True, False])
def test_extrapolation_error_model_is_an_honest_one_sigma(rated):
    drive = bumpy_road(duration=10.0, seed=4)
    sim = simulate_imu(drive, dataclasses.replace(CLEAN, report_rates=rated))
    samples = sim.samples
    buffer = AttitudeBuffer()
    errors, covariances = [], []
    for k in range(len(samples)):
        buffer.add(int(samples.stamp[k]), samples.orientation[k], samples.orientation_covariance[k],
                   None if not rated else samples.angular_velocity[k],
                   None if not rated else samples.angular_velocity_covariance[k])
        if k < 3:
            continue
        for ahead in (0.003, 0.008):
            found = buffer.at(int(samples.stamp[k]) + round(ahead * 1e9), extrapolate=True)
            assert not isinstance(found, AttitudeStatus)
            truth = drive.quaternion([sim.time[k] + ahead])
            errors.append(_world_error(truth, np.array([found.quaternion]))[0])
            covariances.append(np.reshape(found.motion_covariance, (3, 3)))
    nees = float(np.mean(_nees(np.array(errors), np.array(covariances))))
    assert 2.0 < nees < 6.0, nees


def test_tilt_and_relative_rotations_are_honest_with_a_noisy_ahrs():
    tilt_nees, relative_nees = [], []
    for seed in range(3):
        drive = bumpy_road(duration=30.0, seed=seed)
        sim = simulate_imu(drive, dataclasses.replace(NOISY, seed=seed + 20))
        buffer = _buffer(sim.samples, NOISY_CONFIG)
        for t in np.arange(1.0, 29.0, 0.1):
            tilt = buffer.tilt_at(round(t * 1e9))
            assert isinstance(tilt, Tilt)
            true = Tilt.from_rotation(drive.rotation([t])[0], np.zeros((2, 2)))
            d = np.array([float(tilt.roll - true.roll), float(tilt.pitch - true.pitch)])
            tilt_nees.append(d @ np.linalg.solve(tilt.covariance, d))
            relative = buffer.relative(round(t * 1e9), round((t - 0.2) * 1e9))
            assert not isinstance(relative, AttitudeStatus)
            r_now, r_then = drive.rotation([t, t - 0.2])
            truth = quaternion_from_matrix(r_now.T @ r_then)[None]
            e = _world_error(truth, np.array([relative.quaternion]))[0]
            relative_nees.append(e @ np.linalg.solve(np.reshape(relative.covariance, (3, 3)), e))
    assert 1.3 < np.mean(tilt_nees) < 3.0  # 2 expected
    assert 2.0 < np.mean(relative_nees) < 4.5  # 3 expected


def test_a_relative_rotation_leaves_out_the_common_yaw_error():
    drive = bumpy_road(duration=5.0, seed=1)
    far_off, level = (simulate_imu(drive, dataclasses.replace(NOISY, yaw_error_deg=yaw, seed=2))
                      for yaw in (40.0, 0.0))
    a, b = _buffer(far_off.samples, NOISY_CONFIG), _buffer(level.samples, NOISY_CONFIG)
    now, then = 3_000 * MS + 7 * MS, 2_800 * MS + 3 * MS
    ra, rb = a.relative(now, then), b.relative(now, then)
    assert not isinstance(ra, AttitudeStatus) and not isinstance(rb, AttitudeStatus)
    np.testing.assert_allclose(np.array(ra.rotation()), np.array(rb.rotation()), atol=1e-9)
    np.testing.assert_allclose(ra.covariance, rb.covariance, rtol=1e-6, atol=1e-20)
    absolute = a.at(now)
    assert not isinstance(absolute, AttitudeStatus)
    assert absolute.covariance[8] > math.radians(50.0) ** 2  # the reported 60° yaw
    assert max(ra.covariance) < math.radians(0.1) ** 2


def test_relative_errors_are_betweens_jointly_and_the_drift_is_per_world_axis():
    """The joint errors of several relative rotations against the attitude's model in numpy:
    Cov(ε_k, ε_l) = Rᵀ (M_now + [k = l] M_k + min(span) W + span_k span_l D) R, R = R_now."""
    rng = np.random.default_rng(4)
    config = AttitudeConfig(drift_rate=0.01, random_walk=0.02, tilt_drift_rate=0.0, tilt_random_walk=0.005)
    walk, drift = np.diag([0.005 ** 2, 0.005 ** 2, 0.02 ** 2]), np.diag([0.0, 0.0, 0.01 ** 2])

    def lookup(stamp: int) -> Attitude:
        m = rng.normal(size=(3, 3)) * 1e-3
        motion = tuple((m @ m.T).ravel().tolist())
        q = tuple(quaternion_from_ypr(*rng.uniform(-3, 3, 3)).tolist())
        return Attitude(stamp, q, (0.0, 0.0, 0.0), motion, motion, 0.0,
                        config.per_axis(config.tilt_random_walk, config.random_walk),
                        config.per_axis(config.tilt_drift_rate, config.drift_rate))

    now = lookup(2_000 * MS)
    thens = [lookup(stamp * MS) for stamp in (1_900, 1_500, 200)]
    errors = relative_errors(now, thens)
    r = matrix_from_quaternion(np.array(now.quaternion))
    span = np.array([0.1, 0.5, 1.8])
    np.testing.assert_allclose(errors.span, span, rtol=1e-12)
    for k, then in enumerate(thens):
        for j in range(3):
            joint = (np.reshape(errors.common, (3, 3)) + (k == j) * np.reshape(errors.own[k], (3, 3))
                     + min(span[k], span[j]) * np.reshape(errors.random_walk, (3, 3))
                     + span[k] * span[j] * np.reshape(errors.drift_rate, (3, 3)))
            model = r.T @ (np.reshape(now.motion_covariance, (3, 3))
                           + (k == j) * np.reshape(thens[k].motion_covariance, (3, 3))
                           + min(span[k], span[j]) * walk + span[k] * span[j] * drift) @ r
            np.testing.assert_allclose(joint, model, rtol=1e-12, atol=1e-20)
        alone = r.T @ (np.reshape(now.motion_covariance, (3, 3)) + np.reshape(then.motion_covariance, (3, 3))
                       + span[k] * walk + span[k] ** 2 * drift) @ r
        np.testing.assert_allclose(np.reshape(between(now, then).covariance, (3, 3)), alone, rtol=1e-12,
                                   atol=1e-20)
    # None: the tilt's as the yaw's (isotropic)
    assert AttitudeConfig(drift_rate=0.01).per_axis(None, 0.01) == tuple((np.eye(3) * 1e-4).ravel())


def test_an_exact_attitude_is_the_quaternion_without_error():
    found = exact_attitude([0.0, 0.0, 2.0, 2.0], 7)
    np.testing.assert_allclose(found.quaternion, [0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5)], rtol=1e-15)
    assert found.stamp == 7 and not any(found.covariance) and not any(between(found, found).covariance)
    with pytest.raises(ValueError, match=r"^orientation: "):
        exact_attitude([0.0, 0.0, 0.0, 0.0])


# ------------------------------------------------------------------ conventions
def test_mounting_and_time_offset_have_the_documented_signs():
    mounting = tuple(quaternion_from_ypr(1.2, 0.3, math.pi).tolist())  # an IMU upside down, turned
    offset = 0.030
    drive = bumpy_road(duration=6.0, seed=5)
    sim = simulate_imu(drive, dataclasses.replace(CLEAN, mounting=mounting, time_offset_s=offset))
    t = np.arange(1.0, 5.0, 0.0137)
    stamps = np.round(t * 1e9).astype(np.int64)
    right = AttitudeConfig(mounting=mounting, time_offset=offset)
    wrong = {"mounting inverted": dataclasses.replace(
                 right, mounting=tuple(quaternion_conjugate(mounting).tolist())),
             "offset negated": dataclasses.replace(right, time_offset=-offset)}
    found = AttitudeTrack(sim.samples, right).at(stamps)
    error = np.degrees(np.linalg.norm(_world_error(drive.quaternion(t), found.quaternion), axis=1))
    assert error.max() < 0.002
    np.testing.assert_allclose(found.angular_velocity, drive.angular_velocity(t), atol=0.02)
    for config in wrong.values():
        off = AttitudeTrack(sim.samples, config).at(stamps).quaternion
        assert np.degrees(np.linalg.norm(_world_error(drive.quaternion(t), off), axis=1)).max() > 1.0


def test_euler_axes_are_the_derivative_of_the_rotation():
    rng = np.random.default_rng(2)
    eps = 1e-7
    for roll, pitch, yaw in rng.uniform([-3, -1.4, -3], [3, 1.4, 3], (10, 3)):
        q = tuple(quaternion_from_ypr(yaw, pitch, roll).tolist())
        r = rotation_from_ypr(yaw, pitch, roll)
        columns = []
        for d in np.eye(3) * eps:
            moved = rotation_from_ypr(yaw + d[2], pitch + d[1], roll + d[0])
            columns.append(rotation_vector_from_quaternion(quaternion_from_matrix(moved @ r.T)) / eps)
        np.testing.assert_allclose(np.array(fr.euler_axes(q)), np.array(columns).T, atol=1e-6)


def test_roll_and_pitch_covariance_comes_back_through_the_world_frame():
    # orientation_covariance (roll, pitch, yaw) in, world frame inside, tilt out: the tilt's
    # block of what went in, correlations included, whatever the yaw and its variance
    rng = np.random.default_rng(3)
    for _ in range(10):
        roll, pitch, yaw = rng.uniform([-0.5, -0.5, -3], [0.5, 0.5, 3])
        a = rng.normal(size=(3, 3)) * 0.01
        rpy = a @ a.T + np.diag([0.0, 0.0, rng.uniform(0, 2)])
        buffer = AttitudeBuffer()
        q = quaternion_from_ypr(yaw, pitch, roll)
        buffer.add(0, q, rpy.ravel())
        buffer.add(10 * MS, q, rpy.ravel())
        tilt = buffer.tilt_at(4 * MS)
        assert isinstance(tilt, Tilt)
        assert float(tilt.roll) == pytest.approx(roll, abs=1e-12)
        assert float(tilt.pitch) == pytest.approx(pitch, abs=1e-12)
        np.testing.assert_allclose(tilt.covariance, rpy[:2, :2], rtol=1e-9, atol=1e-18)


def test_tilt_is_the_compass_tilt_of_the_rotation():
    rng = np.random.default_rng(4)
    buffer = AttitudeBuffer()
    for k, q in enumerate(rng.normal(size=(20, 4))):
        buffer.add(k * 10 * MS, q, SMALL_COV)
        if k == 0:
            continue
        found = buffer.at(k * 10 * MS - 3 * MS)
        assert not isinstance(found, AttitudeStatus)
        reference = Tilt.from_rotation(np.array(found.rotation()), np.zeros((2, 2)))
        tilt = found.tilt()
        assert float(tilt.roll) == pytest.approx(float(reference.roll), abs=1e-12)
        assert float(tilt.pitch) == pytest.approx(float(reference.pitch), abs=1e-12)


def test_unknown_covariances_take_the_configured_stddevs():
    config = AttitudeConfig(unknown_orientation_stddev=(0.01, 0.02, 0.5), unknown_rate_stddev=0.03,
                            drift_rate=0.0)
    buffer = AttitudeBuffer(config)
    buffer.add(0, (0, 0, 0, 1), [0.0] * 9, (0.0, 0.0, 0.0), [0.0] * 9)
    found = buffer.at(10 * MS, extrapolate=True)
    assert not isinstance(found, AttitudeStatus)
    np.testing.assert_allclose(np.reshape(found.covariance, (3, 3)),
                               np.diag([0.01 ** 2, 0.02 ** 2, 0.5 ** 2]) + 0.01 ** 2 * 0.03 ** 2 * np.eye(3),
                               rtol=1e-12)


# ------------------------------------------------------------------ reasons
def test_every_reason_for_no_attitude():
    buffer = AttitudeBuffer(AttitudeConfig(max_gap=0.1, max_extrapolation=0.05, capacity=6))
    assert buffer.at(0) is AttitudeStatus.WAIT
    assert buffer.at(0, extrapolate=True) is AttitudeStatus.EMPTY
    for stamp in (100, 110, 120, 500, 510):
        assert buffer.add(stamp * MS, (0, 0, 0, 1), SMALL_COV) is SampleStatus.ACCEPTED
    assert buffer.at(50 * MS) is AttitudeStatus.BEFORE_FIRST
    assert not isinstance(buffer.at(105 * MS), AttitudeStatus)
    assert buffer.at(300 * MS) is AttitudeStatus.GAP
    # On the newest sample: that sample, at once; after it, the one after it may still come.
    on_newest = buffer.at(510 * MS)
    assert isinstance(on_newest, Attitude) and on_newest == buffer.at(510 * MS, extrapolate=True)
    assert buffer.at(515 * MS) is AttitudeStatus.WAIT
    assert not isinstance(buffer.at(510 * MS, extrapolate=True), AttitudeStatus)
    assert not isinstance(buffer.at(560 * MS, extrapolate=True), AttitudeStatus)
    assert buffer.at(561 * MS, extrapolate=True) is AttitudeStatus.STALE
    buffer.add(700 * MS, (0, 0, 0, 1), SMALL_COV)  # after a gap: no bracket gives it a rate
    assert buffer.at(705 * MS, extrapolate=True) is AttitudeStatus.NO_RATE
    assert buffer.add(700 * MS, (0, 0, 0, 1), SMALL_COV) is SampleStatus.DUPLICATE
    for stamp in (710, 720):
        buffer.add(stamp * MS, (0, 0, 0, 1), SMALL_COV)
    assert buffer.at(105 * MS) is AttitudeStatus.EXPIRED  # capacity 6: 100, 110 are gone
    assert buffer.add(800 * MS, (0, 0, 0, 1), [-1.0] + [0.0] * 8) is SampleStatus.NO_ORIENTATION
    assert buffer.add(800 * MS, (0, 0, 0, 0), SMALL_COV) is SampleStatus.INVALID
    assert buffer.add(800 * MS, (0, 0, math.nan, 1), SMALL_COV) is SampleStatus.INVALID
    assert buffer.add(800 * MS, (0, 0, 0, 1), [-1e-6] + [0.0] * 8) is SampleStatus.INVALID
    assert buffer.add(800 * MS, (0, 0, 0, 1), SMALL_COV, (0, math.inf, 0)) is SampleStatus.INVALID
    assert buffer.restarts == 0
    assert buffer.add(5 * MS, (0, 0, 0, 1), SMALL_COV) is SampleStatus.RESTARTED
    assert buffer.restarts == 1 and len(buffer) == 1
    assert buffer.at(2 * MS) is AttitudeStatus.BEFORE_FIRST  # a fresh start, nothing dropped yet
    assert buffer.counts == {"accepted": 8, "duplicate": 1, "no_orientation": 1, "invalid": 4,
                             "restarted": 1}


def test_a_rate_reported_as_not_reported_is_no_rate():
    buffer = AttitudeBuffer()
    buffer.add(0, (0, 0, 0, 1), SMALL_COV, (0.1, 0.0, 0.0), [-1.0] + [0.0] * 8)
    assert buffer.at(1 * MS, extrapolate=True) is AttitudeStatus.NO_RATE
    buffer.add(10 * MS, (0, 0, 0, 1), SMALL_COV, (0.1, 0.0, 0.0), SMALL_COV)
    assert not isinstance(buffer.at(11 * MS, extrapolate=True), AttitudeStatus)


# ------------------------------------------------------------------ the array path
def test_array_path_gives_the_buffers_numbers():
    rng = np.random.default_rng(8)
    for case in range(6):
        rated = case % 2 == 0
        drive = bumpy_road(duration=4.0, seed=case)
        mounting = tuple(quaternion_from_ypr(*rng.uniform(-3, 3, 3)).tolist())
        sim = simulate_imu(drive, dataclasses.replace(NOISY, rate_hz=float(rng.choice([50, 100, 400])),
                                                      mounting=mounting, report_rates=rated, seed=case))
        s = sim.samples
        keep = rng.random(len(s)) > 0.02  # a few lost samples
        keep[len(s) // 2: len(s) // 2 + 30] = False  # and a gap
        cut = ImuSamples(s.stamp[keep], s.orientation[keep], s.orientation_covariance[keep],
                         None if not rated else s.angular_velocity[keep],
                         None if not rated else s.angular_velocity_covariance[keep])
        config = AttitudeConfig(time_offset=float(rng.uniform(-0.05, 0.05)), mounting=mounting,
                                max_gap=0.06,
                                tilt_drift_rate=None if case < 2 else float(rng.uniform(0.0, 0.01)))
        buffer = _buffer(cut, config)
        stamps = np.sort(rng.integers(-200 * MS, 4_200 * MS, 400))
        batch = AttitudeTrack(cut, config).at(stamps)
        seen = set()
        for k, stamp in enumerate(stamps.tolist()):
            found = buffer.at(stamp, extrapolate=True)
            if isinstance(found, AttitudeStatus):
                assert batch.status[k] == found
                seen.add(found)
                continue
            seen.add(AttitudeStatus.OK)
            assert batch.status[k] == AttitudeStatus.OK
            np.testing.assert_allclose(batch.quaternion[k], found.quaternion, rtol=1e-13, atol=1e-15)
            np.testing.assert_allclose(batch.angular_velocity[k], found.angular_velocity,
                                       rtol=1e-13, atol=1e-15)
            np.testing.assert_allclose(batch.covariance[k].ravel(), found.covariance, rtol=1e-12, atol=1e-24)
            np.testing.assert_allclose(batch.motion_covariance[k].ravel(), found.motion_covariance,
                                       rtol=1e-12, atol=1e-24)
            assert batch.extrapolation[k] == pytest.approx(found.extrapolation, abs=1e-15)
        assert {AttitudeStatus.OK, AttitudeStatus.GAP, AttitudeStatus.BEFORE_FIRST,
                AttitudeStatus.STALE} <= seen


def test_covers_is_every_lookup_in_the_interval_interpolated():
    rng = np.random.default_rng(9)
    stamps = np.cumsum(rng.choice([10, 10, 10, 10, 250], 60)) * MS  # some gaps over max_gap
    n = len(stamps)
    samples = ImuSamples(stamps, np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)), np.tile(SMALL_COV, (n, 1)))
    track = AttitudeTrack(samples, AttitudeConfig(time_offset=0.003))
    low = rng.integers(int(stamps[0]) - 50 * MS, int(stamps[-1]), 300)
    high = low + rng.integers(0, 80 * MS, 300)
    covered = track.covers(low, high)
    for lo, hi, answer in zip(low, high, covered):
        grid = np.linspace(lo, hi, 400).astype(np.int64)
        found = track.at(np.concatenate([grid, stamps + 3 * MS]))  # and every sample's own stamp
        inside = (grid <= hi) & (grid >= lo)
        within = (stamps + 3 * MS >= lo) & (stamps + 3 * MS <= hi)
        ok = found.ok & (found.extrapolation == 0.0)
        assert answer == bool(np.all(ok[:400][inside]) and np.all(ok[400:][within]))
    assert 0 < np.count_nonzero(covered) < covered.size


def test_array_path_of_an_empty_recording():
    empty = ImuSamples(np.zeros(0, dtype=np.int64), np.zeros((0, 4)), np.zeros((0, 9)))
    assert np.all(AttitudeTrack(empty).at([0, 5]).status == AttitudeStatus.EMPTY)


# ------------------------------------------------------------------ bad settings
@pytest.mark.parametrize(("field", "value"), [
    ("capacity", 1), ("capacity", 2.5), ("max_gap", 0.0), ("max_extrapolation", -1.0),
    ("time_offset", math.nan), ("mounting", (0, 0, 0, 0)), ("unknown_orientation_stddev", (1, 1, -1)),
    ("unknown_rate_stddev", -1.0), ("drift_rate", math.inf), ("random_walk", -0.1),
    ("tilt_drift_rate", -1e-3), ("tilt_random_walk", math.nan)])
def test_config_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=f"^{field}:"):
        AttitudeConfig(**{field: value})


@pytest.mark.parametrize(("field", "value"), [
    ("stamp", np.zeros(3)), ("orientation", np.zeros((3, 3))), ("orientation_covariance", None),
    ("angular_velocity", np.zeros((2, 3))), ("angular_velocity_covariance", np.zeros((3, 3)))])
def test_imu_samples_validation_names_the_field(field, value):
    fields = {"stamp": np.arange(3), "orientation": np.zeros((3, 4)),
              "orientation_covariance": np.zeros((3, 9)), "angular_velocity": np.zeros((3, 3)),
              "angular_velocity_covariance": np.zeros((3, 9))}
    with pytest.raises(ValueError, match=f"^{field}:"):
        ImuSamples(**{**fields, field: value})
