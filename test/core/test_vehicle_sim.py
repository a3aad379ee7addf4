"""Drives and the IMU simulator: rates against finite differences of the attitude, the profiles'
motion against their specification, the IMU's clock, mounting and errors, and the head
simulator's attitude hook (the configured and turntable paths bit for bit as they were)."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from polsun_core.geometry import (
    matrix_from_quaternion,
    quaternion_conjugate,
    quaternion_from_matrix,
    quaternion_from_ypr,
    quaternion_multiply,
    rotation_from_ypr,
    rotation_vector_from_quaternion,
)
from polsun_core.head import HeadGeometry
from polsun_core.head_sim import HeadSimConfig, HeadSimulator
from polsun_core.heading import Tilt
from polsun_core.vehicle_sim import (
    DRIVES,
    Drive,
    DriveAttitude,
    ImuSimConfig,
    Sines,
    SmoothSteps,
    bumpy_circuit,
    bumpy_road,
    circuit,
    combined,
    sharp_turn,
    simulate_imu,
    stop_and_go,
)

GEOMETRY = HeadGeometry.from_degrees(range(5), [0, 0, 90, 180, 270], [90, 60, 60, 60, 60])
START = "2015-07-06T02:00:00Z"


def _finite_difference_rate(drive: Drive, t: np.ndarray, h: float = 1e-5) -> np.ndarray:
    """ω_body from R(t − h)ᵀ R(t + h) = exp([2h ω]×), an oracle independent of the Euler rates."""
    q0, q1 = drive.quaternion(t - h), drive.quaternion(t + h)
    return rotation_vector_from_quaternion(quaternion_multiply(quaternion_conjugate(q0), q1)) / (2.0 * h)


@pytest.mark.parametrize("name", sorted(DRIVES))
def test_body_rate_is_the_derivative_of_the_attitude(name):
    drive = DRIVES[name](seed=3)
    t = np.linspace(0.05, drive.duration - 0.05, 3001)
    np.testing.assert_allclose(drive.angular_velocity(t), _finite_difference_rate(drive, t), atol=1e-6)
    np.testing.assert_allclose(drive.rotation(t[:5]),
                               [rotation_from_ypr(y, p, r) for r, p, y in drive.euler(t[:5])[0]], atol=1e-15)


@pytest.mark.parametrize("order", [-1, 0, 1])
def test_smooth_steps_derivative_is_their_rate_of_change(order):
    steps = SmoothSteps((0.5, 2.0), (1.0, -0.7), (1.0, 0.6), order=order)
    t = np.linspace(0.0, 3.0, 20001)
    value, derivative = steps(t)
    # away from the steps' ends, where the third derivative jumps and a central difference of
    # the pulses is off by O(dt)
    ends = np.array([0.5, 1.5, 2.0, 2.6])
    away = np.min(np.abs(t[1:-1, None] - ends), axis=1) > 2.5 * (t[1] - t[0])
    central = (value[2:] - value[:-2]) / (t[2] - t[0])
    np.testing.assert_allclose(derivative[1:-1][away], central[away], rtol=1e-6, atol=2e-6)
    # the next order's value is this order's derivative
    np.testing.assert_allclose(SmoothSteps(steps.start, steps.height, steps.duration, order + 1)(t)[0],
                               derivative, atol=1e-12)


def test_the_step_is_c2_and_goes_from_0_to_1():
    steps = SmoothSteps((0.0,), (1.0,), (1.0,))
    value, _ = steps(np.array([-1.0, 0.0, 0.5, 1.0, 2.0]))
    np.testing.assert_allclose(value, [0.0, 0.0, 0.5, 1.0, 1.0], atol=1e-15)
    ends = np.array([0.0, 1e-9, 1.0 - 1e-9, 1.0])
    for order in (1, 2):  # rate and its derivative vanish at both ends
        np.testing.assert_allclose(SmoothSteps((0.0,), (1.0,), (1.0,), order)(ends)[0], 0.0, atol=1e-7)


def test_sines_are_offset_trend_and_sinusoids():
    sines = Sines((0.5, 0.1), (2.0, 7.0), (0.3, -1.0), offset=1.0, rate=0.2)
    t = np.array([0.0, 0.37])
    expected = 1.0 + 0.2 * t + 0.5 * np.sin(4 * np.pi * t + 0.3) + 0.1 * np.sin(14 * np.pi * t - 1.0)
    np.testing.assert_allclose(sines(t)[0], expected, atol=1e-15)


def _peak(x: np.ndarray) -> float:
    return float(np.degrees(np.max(np.abs(x))))


def test_circuit_weaves_at_about_forty_degrees_a_second():
    drive = circuit(seed=1)
    t = np.linspace(0.0, drive.duration, 60001)
    angles, rates = drive.euler(t)
    assert 38.0 < _peak(rates[:, 2]) < 46.0
    assert 1.0 < _peak(angles[:, 0]) < 4.0  # the lean into the weave


def test_bumpy_road_sways_six_to_eight_degrees_and_vibrates_at_five_hertz():
    t = np.linspace(0.0, 120.0, 240001)
    still = bumpy_road(vibration_deg=0.0, seed=2)  # the same draws: the sway alone
    drive = bumpy_road(seed=2)
    sway, _ = still.euler(t)
    angles, _ = drive.euler(t)
    for axis in (0, 1):
        assert 6.0 < _peak(sway[:, axis]) <= 7.0 + 1e-9
        vibration = angles[:, axis] - sway[:, axis]
        assert 1.5 < _peak(vibration) <= 1.75 + 1e-9
        crossings = np.count_nonzero(np.diff(np.signbit(vibration)))
        assert crossings / (2 * 120.0) == pytest.approx(5.0, rel=0.1)


def test_sharp_turn_turns_ninety_degrees_at_ninety_degrees_a_second():
    drive = sharp_turn(seed=4)
    t = np.linspace(0.0, drive.duration, 120001)
    angles, rates = drive.euler(t)
    assert _peak(rates[:, 2]) == pytest.approx(90.0, rel=1e-4)
    first = angles[(t > 3.0) & (t < 4.0), 2]  # straight before the first turn
    after = angles[(t > 6.1) & (t < 9.9), 2]  # straight after it
    assert math.degrees(float(np.mean(after) - np.mean(first))) == pytest.approx(90.0, abs=1e-9)


def test_the_bumpy_circuit_is_the_circuit_on_the_bumpy_road():
    drive = bumpy_circuit(duration=60.0, seed=6)
    t = np.linspace(0.0, 60.0, 60001)
    parts = [part.euler(t) for part in (circuit(60.0, seed=6), bumpy_road(60.0, seed=6))]
    angles, rates = drive.euler(t)
    np.testing.assert_allclose(angles, parts[0][0] + parts[1][0], atol=1e-15)
    np.testing.assert_allclose(rates, parts[0][1] + parts[1][1], atol=1e-15)
    assert 50.0 < _peak(rates[:, 2]) < 60.0  # the weave, and the road's own meander and shake
    assert 6.0 < _peak(angles[:, 1]) < 10.0
    assert combined("two", circuit(10.0), circuit(20.0)).duration == 10.0


def test_stop_and_go_stands_still_when_stopped():
    drive = stop_and_go(seed=5)
    stopped = np.linspace(0.1, 3.9, 100)  # the first stop: 0 to 4 s
    np.testing.assert_array_equal(drive.angular_velocity(stopped), 0.0)
    cruising = np.linspace(7.2, 14.8, 100)  # away 4-7 s, cruise 7-15 s
    _, rates = drive.euler(cruising)
    np.testing.assert_allclose(rates[:, 2], math.radians(8.0), atol=1e-12)
    later = np.linspace(18.1, 21.9, 50)  # the second stop: braking ends at 18 s
    assert np.all(drive.angular_velocity(later) == 0.0)


# ------------------------------------------------------------------ the IMU
def test_the_drives_attitude_source_is_the_drive_without_error():
    drive = circuit(duration=10.0, seed=2)
    source = DriveAttitude(drive, start_ns=7_000_000_000)
    found = source.at(7_000_000_000 + 3_250_000_000)
    np.testing.assert_allclose(found.quaternion, drive.quaternion([3.25])[0], atol=1e-15)
    assert found.stamp == 10_250_000_000
    assert not any(found.covariance) and not any(found.random_walk_covariance)


def test_the_imus_errors_as_the_attitude_buffer_takes_them():
    imu = ImuSimConfig(tilt_stddev_deg=0.2, tilt_correlation_s=8.0, yaw_random_walk_deg=0.03,
                       gyro_bias_stddev_deg_s=0.07, time_offset_s=0.015, mounting=(0.0, 0.0, 1.0, 0.0))
    config = imu.attitude_config(capacity=99)
    assert config.capacity == 99 and config.time_offset == 0.015 and config.mounting == (0.0, 0.0, 1.0, 0.0)
    assert config.drift_rate == pytest.approx(math.radians(0.07)) and config.tilt_drift_rate == 0.0
    assert config.random_walk == pytest.approx(math.radians(0.03))
    assert config.tilt_random_walk == pytest.approx(math.radians(0.1))  # 0.2° √(2 / 8 s)
    assert imu.attitude_config(time_offset=0.0).time_offset == 0.0


def test_imu_clock_rate_phase_and_offset():
    drive = bumpy_road(duration=10.0)
    config = ImuSimConfig(rate_hz=200.0, phase_s=0.004, rate_error_ppm=100.0, time_offset_s=0.02)
    sim = simulate_imu(drive, config, start_ns=5_000_000_000)
    step = (1.0 + 100e-6) / 200.0
    np.testing.assert_allclose(sim.time, 0.004 + step * np.arange(len(sim.time)), atol=1e-12)
    assert sim.time[-1] <= 10.0 < sim.time[-1] + step
    np.testing.assert_array_equal(sim.samples.stamp, 5_000_000_000 + np.round((sim.time - 0.02) * 1e9))


def test_clean_imu_reports_the_truth_through_its_mounting():
    mounting = tuple(quaternion_from_ypr(0.5, -0.2, 2.0).tolist())
    drive = circuit(duration=5.0, seed=6)
    sim = simulate_imu(drive, ImuSimConfig(mounting=mounting, tilt_stddev_deg=0.0, yaw_error_deg=0.0,
                                           yaw_random_walk_deg=0.0, gyro_noise_stddev_deg_s=0.0,
                                           gyro_bias_stddev_deg_s=0.0))
    head_to_imu = matrix_from_quaternion(np.array(mounting))
    # R_imu→ENU R_head→imu = R_head→ENU and ω_imu = R_head→imu ω_head
    imu = matrix_from_quaternion(sim.samples.orientation)
    np.testing.assert_allclose(imu @ head_to_imu, drive.rotation(sim.time), atol=1e-14)
    np.testing.assert_allclose(sim.samples.angular_velocity, drive.angular_velocity(sim.time) @ head_to_imu.T,
                               atol=1e-14)


def _tilted(tilt: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """exp([tilt]×) R for rows, through scipy's matrix exponential (an independent construction)."""
    from scipy.linalg import expm
    out = []
    for v, r in zip(tilt, truth):
        skew = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
        out.append(quaternion_from_matrix(expm(skew) @ r))
    return np.array(out)


def test_ahrs_errors_are_as_configured():
    drive = bumpy_road(duration=600.0, seed=7)
    config = ImuSimConfig(rate_hz=50.0, seed=8)
    sim = simulate_imu(drive, config)
    s = sim.samples
    # the reported attitude is Rz(yaw error) exp([tilt error]×) truth: its roll and pitch are
    # the truth's moved by the tilt error alone
    truth = matrix_from_quaternion(sim.orientation)
    reported = matrix_from_quaternion(s.orientation)
    tilt = np.stack((sim.tilt_error[:, 0], sim.tilt_error[:, 1], np.zeros(len(s))), -1)
    some = slice(0, None, 100)
    shaken = matrix_from_quaternion(quaternion_multiply(
        quaternion_from_ypr(sim.yaw_error[some], 0.0, 0.0), _tilted(tilt[some], truth[some])))
    np.testing.assert_allclose(reported[some], shaken, atol=1e-12)
    rp = Tilt.from_rotation(reported, np.zeros((2, 2)))
    rp_true = Tilt.from_rotation(truth, np.zeros((2, 2)))
    assert np.degrees(np.std(rp.roll - rp_true.roll)) == pytest.approx(0.1, rel=0.3)
    assert np.degrees(np.std(sim.tilt_error, axis=0)) == pytest.approx([0.1, 0.1], rel=0.3)
    # one correlation time apart, the tilt error's correlation is e^-1
    lag = round(config.tilt_correlation_s * config.rate_hz)
    x = sim.tilt_error[:, 0]
    assert np.corrcoef(x[:-lag], x[lag:])[0, 1] == pytest.approx(math.exp(-1.0), abs=0.15)
    assert math.degrees(sim.yaw_error[0]) == pytest.approx(40.0, abs=0.01)
    rate_error = s.angular_velocity - sim.angular_velocity
    assert np.degrees(np.std(rate_error, axis=0)) == pytest.approx([0.05] * 3, rel=0.05)
    bias = np.mean(rate_error, axis=0)
    drift = np.sum((truth @ bias)[:, 2] * np.diff(sim.time, prepend=sim.time[0]))
    walk = math.radians(config.yaw_random_walk_deg) * math.sqrt(600.0)
    assert sim.yaw_error[-1] - sim.yaw_error[0] == pytest.approx(drift, abs=4.0 * walk + 1e-3)
    np.testing.assert_allclose(s.orientation_covariance[0].reshape(3, 3),
                               np.diag(np.radians([0.1, 0.1, 60.0]) ** 2), rtol=1e-12)
    np.testing.assert_allclose(s.angular_velocity_covariance[0].reshape(3, 3),
                               np.radians(0.05) ** 2 * np.eye(3), rtol=1e-12)


def test_imu_reports_unknown_covariance_or_no_rates_as_configured():
    drive = bumpy_road(duration=2.0)
    quiet = simulate_imu(drive, ImuSimConfig(report_covariance=False))
    assert not np.any(quiet.samples.orientation_covariance)
    assert quiet.samples.angular_velocity_covariance is not None
    assert not np.any(quiet.samples.angular_velocity_covariance)
    bare = simulate_imu(drive, ImuSimConfig(report_rates=False))
    assert bare.samples.angular_velocity is None and bare.samples.angular_velocity_covariance is None


def test_imu_is_deterministic_for_a_seed():
    drive = bumpy_road(duration=3.0)
    a, b = (simulate_imu(drive, ImuSimConfig(seed=9)) for _ in range(2))
    np.testing.assert_array_equal(a.samples.orientation, b.samples.orientation)
    other = simulate_imu(drive, ImuSimConfig(seed=10))
    assert not np.array_equal(a.samples.orientation, other.samples.orientation)


@pytest.mark.parametrize(("field", "value"), [
    ("rate_hz", 0.0), ("phase_s", -0.1), ("time_offset_s", math.nan), ("mounting", (0, 0, 0, 0)),
    ("tilt_stddev_deg", -1.0), ("tilt_correlation_s", 0.0), ("gyro_noise_stddev_deg_s", math.inf)])
def test_imu_config_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=f"^{field}:"):
        ImuSimConfig(**{field: value})


# ------------------------------------------------------------------ the head simulator's hook
def _head(attitude=None, **fields):
    config = HeadSimConfig(sim_start_time=START, rate_hz=50.0, voltage_noise_stddev=0.002,
                           cloud_probability=0.05, seed=11, **fields)
    return HeadSimulator(config, GEOMETRY, attitude)


def test_head_sees_the_drive_at_each_cycles_exact_time():
    drive = bumpy_road(duration=10.0, seed=12)
    batch = _head(drive.quaternion).simulate_batch(200)
    elapsed = np.arange(200) / 50.0
    truth = drive.quaternion(elapsed)
    truth *= np.where(truth[:, 3:] < 0.0, -1.0, 1.0)
    np.testing.assert_allclose(batch.attitude, truth, atol=1e-15)
    assert np.all(batch.attitude[:, 3] >= 0.0)
    np.testing.assert_allclose(batch.rotation, drive.rotation(elapsed), atol=1e-15)
    np.testing.assert_allclose(batch.sun_head, np.einsum("kji,kj->ki", batch.rotation, batch.sun_enu),
                               atol=1e-15)


def test_head_with_a_drive_gives_the_same_cycles_in_one_batch_or_many_steps():
    drive = stop_and_go(duration=10.0, seed=13)
    whole = _head(drive.quaternion).simulate_batch(30)
    stepped = _head(drive.quaternion)
    parts = [stepped.simulate_batch(10) for _ in range(3)]
    for name in ("u1", "u2", "attitude", "sun_head", "status"):
        np.testing.assert_array_equal(getattr(whole, name), np.concatenate([getattr(p, name) for p in parts]))


def test_a_still_drive_gives_the_configured_attitudes_cycles():
    # the hook and the configured attitude build R differently (quaternion vs matrix product):
    # equal to rounding, and the same random draws
    yaw, pitch, roll = 30.0, 2.0, -1.5
    still = Drive("still", 10.0, Sines(offset=math.radians(roll)), Sines(offset=math.radians(pitch)),
                  Sines(offset=math.radians(yaw)))
    hooked = _head(still.quaternion).simulate_batch(100)
    fixed = _head(head_yaw_deg=yaw, head_pitch_deg=pitch, head_roll_deg=roll).simulate_batch(100)
    for name in ("rotation", "attitude", "sun_head", "phi", "degree", "u1", "u2"):
        np.testing.assert_allclose(getattr(hooked, name), getattr(fixed, name), atol=1e-12, err_msg=name)
    np.testing.assert_array_equal(hooked.clouded, fixed.clouded)
    np.testing.assert_array_equal(hooked.status, fixed.status)


@pytest.mark.parametrize("turntable", [0.0, 10.0])
def test_configured_attitude_is_still_built_from_the_matrix_product_bit_for_bit(turntable):
    # Without a drive the attitude is rotation_from_ypr's matrix and its quaternion, exactly as
    # before the hook existed: static and turntable runs keep their numbers.
    sim = _head(head_yaw_deg=30.0, head_pitch_deg=2.0, head_roll_deg=-1.5, turntable_step_deg=turntable,
                turntable_dwell_s=0.5)
    batch = sim.simulate_batch(120)
    for k in range(120):
        yaw = math.radians(30.0) - batch.turntable_angle[k]
        r = rotation_from_ypr(yaw, math.radians(2.0), math.radians(-1.5))
        assert np.array_equal(batch.rotation[k], r)
        assert np.array_equal(batch.attitude[k], quaternion_from_matrix(r))
    assert len(np.unique(batch.turntable_angle)) == (1 if turntable == 0.0 else 5)


@pytest.mark.parametrize("field", ["head_yaw_deg", "head_pitch_deg", "head_roll_deg", "turntable_step_deg"])
def test_a_drive_replaces_the_configured_attitude(field):
    with pytest.raises(ValueError, match=f"^{field}:"):
        _head(bumpy_road().quaternion, **{field: 5.0})


def test_imu_simulation_keeps_quaternions_continuous():
    # a yaw running round past ±π: quaternion_from_ypr's sign stays continuous, the IMU's too
    drive = circuit(duration=70.0, seed=14)
    sim = simulate_imu(drive, dataclasses.replace(ImuSimConfig(), rate_hz=50.0))
    dots = np.sum(sim.samples.orientation[1:] * sim.samples.orientation[:-1], axis=1)
    assert np.all(dots > 0.99)
