"""Head simulator: truth geometry, voltages, schedule, noise, faults, determinism."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from polsun_core import sensor_model as sm
from polsun_core.ephemeris import sun_direction_enu
from polsun_core.geometry import (
    e_vector_head,
    matrix_from_quaternion,
    phi_from_sun,
    rotation_from_ypr,
    view_direction,
    wrap_half_turn,
)
from polsun_core.head import ChannelStatus, HeadGeometry
from polsun_core.head_sim import HeadSimConfig, HeadSimulator
from polsun_core.sky import BerrySky

IDS = (1, 2, 3, 4, 5, 6)
AZ = np.radians([0.0, 0.0, 90.0, 180.0, 270.0, 45.0])
EL = np.radians([90.0, 60.0, 60.0, 60.0, 60.0, 30.0])
ALPHA = np.radians(np.full(6, 45.0))
# the seed's first experiment: 2015-07-06 19:40:28 Beijing time
BASE = HeadSimConfig(sim_start_time="2015-07-06T11:40:28Z", rate_hz=10.0,
                     head_yaw_deg=30.0, head_pitch_deg=2.0, head_roll_deg=-1.5,
                     turntable_step_deg=10.0, turntable_dwell_s=1.0)
NOISY = dataclasses.replace(
    BASE, sky_model="berry", voltage_noise_stddev=0.01, polarizer_offset_stddev_deg=0.5,
    gain_error_stddev=0.02, offset_error_stddev_v=0.005, cloud_probability=0.1,
    clouded_sensors=(6,), dropout=((2, 0.5, 1.5),), seed=7)


def _sim(config=BASE):
    return HeadSimulator(config, HeadGeometry(IDS, AZ, EL, ALPHA))


def _eq2(phi, d, alpha):
    """Seed eq. (2), written out independently of sensor_model."""
    ratio = lambda c: (1.0 - d * c) / (1.0 + d * c)  # noqa: E731
    return 0.5 * np.log10(ratio(np.cos(2 * phi))), 0.5 * np.log10(ratio(np.cos(2 * (phi + alpha))))


def test_noise_free_rayleigh_phi_is_single_scattering():
    batch = _sim().simulate_batch(40)
    for k in range(len(batch)):
        expected = phi_from_sun(batch.sun_head[k], AZ, EL)
        np.testing.assert_allclose(wrap_half_turn(batch.phi[k] - expected), 0.0, atol=1e-9)
        cos_gamma = view_direction(AZ, EL) @ batch.sun_head[k]
        np.testing.assert_allclose(batch.degree[k], 0.6 * (1 - cos_gamma**2) / (1 + cos_gamma**2),
                                   atol=1e-12)
    assert np.all(batch.status == ChannelStatus.OK) and np.all(batch.present)


def test_noise_free_voltages_follow_eq2_and_invert_back():
    batch = _sim().simulate_batch(20)
    u1, u2 = _eq2(batch.phi, batch.degree, ALPHA)
    np.testing.assert_allclose(batch.u1, u1, atol=1e-12)
    np.testing.assert_allclose(batch.u2, u2, atol=1e-12)
    inv = sm.inverse(batch.u1, batch.u2, ALPHA)
    np.testing.assert_allclose(wrap_half_turn(inv.phi - batch.phi), 0.0, atol=1e-9)
    np.testing.assert_allclose(inv.degree, batch.degree, atol=1e-9)


def test_sky_e_vector_reaches_the_sensor_frame():
    # Berry: φ is not the single-scattering one, yet its head-frame E-vector (eq. 12) is the
    # sky model's E-vector at that view, rotated from ENU into the head frame.
    config = dataclasses.replace(BASE, sky_model="berry")
    batch = _sim(config).simulate_batch(15)
    sky = BerrySky(0.6, 20.0)
    worst = 0.0
    for k in range(len(batch)):
        r = batch.rotation[k]
        d, e_enu = sky.polarization(batch.sun_enu[k], view_direction(AZ, EL) @ r.T)
        np.testing.assert_allclose(batch.degree[k], d, atol=1e-12)
        u_head = e_vector_head(batch.phi[k], AZ, EL)
        np.testing.assert_allclose(np.abs(np.sum(u_head * (e_enu @ r), axis=1)), 1.0, atol=1e-9)
        worst = max(worst, np.abs(wrap_half_turn(
            batch.phi[k] - phi_from_sun(batch.sun_head[k], AZ, EL))).max())
    assert worst > np.radians(0.1)  # the Berry pattern differs from single scattering


def test_turntable_schedule_clockwise_steps_to_max_then_restarts():
    config = dataclasses.replace(BASE, rate_hz=1.0, turntable_dwell_s=2.0)
    batch = _sim(config).simulate_batch(42)
    t = np.arange(42.0)
    expected = np.radians(10.0 * (np.floor(t / 2.0) % 19))  # 0, 10, ..., 180, 0, ...
    np.testing.assert_allclose(batch.turntable_angle, expected, atol=1e-12)
    assert np.degrees(batch.turntable_angle).max() == pytest.approx(180.0)
    # clockwise from above: the head's x axis azimuth (yaw) decreases
    yaw = np.degrees(np.arctan2(batch.rotation[:, 1, 0], batch.rotation[:, 0, 0]))
    np.testing.assert_allclose(wrap_half_turn(np.radians(yaw - (30.0 - np.degrees(expected))) / 2),
                               0.0, atol=1e-12)
    assert yaw[2] < yaw[0]
    off = _sim(dataclasses.replace(config, turntable_step_deg=0.0)).simulate_batch(10)
    np.testing.assert_array_equal(off.turntable_angle, 0.0)


def test_attitude_quaternion_rotation_and_sun_truth_consistent():
    batch = _sim().simulate_batch(30)
    for k in range(len(batch)):
        np.testing.assert_allclose(matrix_from_quaternion(batch.attitude[k]), batch.rotation[k],
                                   atol=1e-12)
        np.testing.assert_allclose(
            batch.rotation[k],
            rotation_from_ypr(np.radians(30.0) - batch.turntable_angle[k], np.radians(2.0),
                              np.radians(-1.5)), atol=1e-15)
        np.testing.assert_allclose(batch.rotation[k] @ batch.sun_head[k], batch.sun_enu[k],
                                   atol=1e-12)
    assert np.all(batch.attitude[:, 3] >= 0.0)
    np.testing.assert_allclose(batch.time - batch.time[0], np.arange(30) / 10.0, atol=1e-6)
    np.testing.assert_allclose(
        batch.sun_enu, sun_direction_enu(batch.time, BASE.latitude_deg, BASE.longitude_deg,
                                         BASE.altitude_m), atol=1e-15)


def test_voltage_noise_stddev_matches_config():
    sigma = 0.01
    clean = _sim().simulate_batch(1500)
    noisy = _sim(dataclasses.replace(BASE, voltage_noise_stddev=sigma, seed=3)).simulate_batch(1500)
    for channel in ("u1", "u2"):
        residual = getattr(noisy, channel) - getattr(clean, channel)
        assert np.std(residual) == pytest.approx(sigma, rel=0.03)  # 9,000 samples: ±0.75 % 1σ
        assert abs(np.mean(residual)) < 4 * sigma / np.sqrt(residual.size)
    r1, r2 = (noisy.u1 - clean.u1).ravel(), (noisy.u2 - clean.u2).ravel()
    assert abs(np.corrcoef(r1, r2)[0, 1]) < 0.05


def test_dropout_sends_nothing():
    config = dataclasses.replace(BASE, dropout=((3, 1.0, 2.0),))
    batch = _sim(config).simulate_batch(30)
    gone = (np.arange(30) >= 10) & (np.arange(30) < 20)
    col = IDS.index(3)
    np.testing.assert_array_equal(batch.present[:, col], ~gone)
    assert np.all(np.isnan(batch.u1[gone, col])) and np.all(np.isnan(batch.u2[gone, col]))
    np.testing.assert_array_equal(batch.status[gone, col], ChannelStatus.MISSING)
    assert np.all(batch.present[:, [c for c in range(6) if c != col]])
    assert np.all(np.isfinite(batch.phi))  # the truth is still there


def test_saturation_clipped_at_rail_and_flagged():
    offsets = np.zeros((6, 2))
    offsets[2, 1] = 3.0  # sensor 3, channel U2 pushed beyond the rail
    config = dataclasses.replace(BASE, offset_error_v=offsets.tolist(), max_degree_of_polarization=1.0)
    batch = _sim(config).simulate_batch(5)
    np.testing.assert_array_equal(batch.status[:, 2], ChannelStatus.SATURATED)
    np.testing.assert_array_equal(batch.u2[:, 2], sm.RAIL_VOLTAGE)
    assert np.all(np.abs(batch.u1[:, 2]) < sm.RAIL_VOLTAGE)
    others = [0, 1, 3, 4, 5]
    saturated = np.maximum(np.abs(batch.u1), np.abs(batch.u2))[:, others] >= sm.RAIL_VOLTAGE
    np.testing.assert_array_equal(batch.status[:, others] == ChannelStatus.SATURATED, saturated)


def test_calibration_errors_explicit_and_drawn():
    offset_deg = np.array([1.0, -2.0, 0.5, 0.0, 3.0, -1.0])
    gain = np.array([0.1, 0.0, -0.05, 0.0, 0.0, 0.02])
    config = dataclasses.replace(BASE, polarizer_offset_deg=offset_deg.tolist(), gain_error=gain.tolist())
    batch = _sim(config).simulate_batch(5)
    # the polarizer offset turns the first pair only (the second pair's angle is its own error)
    u1, _ = _eq2(batch.phi + np.radians(offset_deg), batch.degree, ALPHA)
    _, u2 = _eq2(batch.phi, batch.degree, ALPHA)
    np.testing.assert_allclose(batch.u1, (1 + gain) * u1, atol=1e-12)
    np.testing.assert_allclose(batch.u2, (1 + gain) * u2, atol=1e-12)
    drawn = _sim(dataclasses.replace(BASE, polarizer_offset_stddev_deg=1.0, seed=11))
    assert drawn.errors.polarizer_offset.shape == (6,) and np.all(drawn.errors.polarizer_offset != 0.0)
    assert drawn.errors.gain.shape == (6, 2) and not np.any(drawn.errors.unit_angle)
    with pytest.raises(ValueError, match="gain_error"):
        _sim(dataclasses.replace(BASE, gain_error=[0.1, 0.2]))


def test_clouds():
    config = dataclasses.replace(BASE, clouded_sensors=(4,), cloud_probability=0.2, seed=5)
    batch = _sim(config).simulate_batch(500)
    col = IDS.index(4)
    assert np.all(batch.clouded[:, col])
    d = batch.degree[batch.clouded]
    assert np.all((d >= 0.02) & (d <= 0.05))
    others = np.delete(batch.clouded, col, axis=1)
    assert others.mean() == pytest.approx(0.2, abs=0.03)
    assert np.std(batch.phi[:, col]) > 0.8  # random E-vector, uniform over a half-turn: π/√12


def test_deterministic_with_seed():
    a, b = _sim(NOISY).simulate_batch(30), _sim(NOISY).simulate_batch(30)
    for name in ("u1", "u2", "phi", "degree", "status", "clouded"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    c = _sim(dataclasses.replace(NOISY, seed=8)).simulate_batch(30)
    assert not np.allclose(np.nan_to_num(a.u1), np.nan_to_num(c.u1))


def test_batch_equals_steps():
    stepper, batcher = _sim(NOISY), _sim(NOISY)
    steps = [stepper.step() for _ in range(25)]
    parts = [batcher.simulate_batch(10), batcher.simulate_batch(15)]
    cycles = [p[k] for p in parts for k in range(len(p))]
    for s, c in zip(steps, cycles, strict=True):
        assert s.index == c.index and s.time == c.time and s.turntable_angle == c.turntable_angle
        for name in ("u1", "u2", "present", "status", "sun_head", "sun_enu", "attitude", "phi",
                     "degree", "clouded"):
            np.testing.assert_array_equal(getattr(s, name), getattr(c, name), err_msg=name)
    assert [s.index for s in steps] == list(range(25))


@pytest.mark.parametrize("field, value", [
    ("rate_hz", 0.0), ("latitude_deg", 91.0), ("sky_model", "mie"),
    ("max_degree_of_polarization", 1.5), ("voltage_noise_stddev", -0.1),
    ("turntable_step_deg", -10.0), ("cloud_probability", 2.0), ("sim_start_time", "yesterday"),
    ("dropout", ((1, 5.0, 1.0),)), ("cloud_degree_range", (0.5, 0.1)),
])
def test_config_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=field):
        dataclasses.replace(BASE, **{field: value})


def test_unknown_sensor_ids_rejected():
    with pytest.raises(ValueError, match="clouded_sensors"):
        _sim(dataclasses.replace(BASE, clouded_sensors=(9,)))
    with pytest.raises(ValueError, match="dropout"):
        _sim(dataclasses.replace(BASE, dropout=((9, 0.0, 1.0),)))


def test_interpolated_sun_matches_the_ephemeris_within_1e_8_rad():
    from polsun_core.ephemeris import sun_direction_enu

    sim = HeadSimulator(HeadSimConfig(sim_start_time="2015-07-07T00:00:00Z", rate_hz=1000.0),
                        HeadGeometry((0,), np.zeros(1), np.full(1, np.pi / 2),
                                     np.full(1, np.pi / 4)))
    elapsed = np.random.default_rng(5).uniform(0.0, 300.0, 400)
    direct = sun_direction_enu(sim.start_time + elapsed, 34.1447, 108.5467, 400.0)
    # chord → angle: arccos has no resolution below ~1e-8 rad
    angle = 2.0 * np.arcsin(np.linalg.norm(sim.sun_enu(elapsed) - direct, axis=-1) / 2.0)
    assert angle.max() < 1e-8
