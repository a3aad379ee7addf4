"""The IMU's time offset from a drive: the simulated head's cycles (50 Hz, 5 sensors, 2 mV) on a
bumpy road through the sun estimator, and a simulated AHRS (100 Hz, its yaw drifting) whose
stamps are off by a known offset: recovered to ±2 ms with an honest 1σ."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from polsun_core.head import EstimateStatus, HeadGeometry
from polsun_core.head_sim import HeadSimConfig, HeadSimulator, parse_utc_iso8601
from polsun_core.pipeline import EstimatorConfig, SunEstimator
from polsun_core.time_offset import TimeOffsetConfig, estimate_time_offset
from polsun_core.vehicle_sim import ImuSimConfig, bumpy_road, simulate_imu

GEOMETRY = HeadGeometry.from_degrees(range(5), [0, 0, 90, 180, 270], [90, 60, 60, 60, 60])
START = "2015-07-06T02:00:00Z"  # the sun 51° up at the seed's site
HEAD_HZ = 50.0
NOISE_V = 0.002


def _drive_and_suns(seconds: float, seed: int):
    """The drive, the head's stamps (ns) and its OK cycles' sun vectors with their covariance."""
    drive = bumpy_road(duration=seconds + 1.0, seed=seed)
    n = round(seconds * HEAD_HZ)
    head = HeadSimulator(HeadSimConfig(sim_start_time=START, rate_hz=HEAD_HZ, voltage_noise_stddev=NOISE_V,
                                       seed=seed), GEOMETRY, drive.quaternion)
    batch = head.simulate_batch(n)
    found = SunEstimator(GEOMETRY, EstimatorConfig(voltage_noise_stddev=NOISE_V)).estimate_batch(
        batch.u1, batch.u2, batch.status)
    start_ns = round(parse_utc_iso8601(START) * 1e9)
    stamps = start_ns + np.round(np.arange(n) / HEAD_HZ * 1e9).astype(np.int64)
    ok = found.status == EstimateStatus.OK
    return drive, start_ns, stamps, np.where(ok[:, None], found.direction, np.nan), found.covariance


@pytest.fixture(scope="module")
def two_minutes():
    return _drive_and_suns(120.0, seed=1)


def _estimate(recording, offset, **imu):
    drive, start_ns, stamps, sun, covariance = recording
    sim = simulate_imu(drive, ImuSimConfig(rate_hz=100.0, time_offset_s=offset, seed=7, **imu), start_ns)
    return estimate_time_offset(stamps, sun, covariance, sim.samples), sim


@pytest.mark.parametrize("offset", [0.020, 0.0, -0.035])
def test_recovers_the_imu_time_offset(two_minutes, offset):
    found, _ = _estimate(two_minutes, offset)
    assert found.converged
    assert abs(found.offset - offset) < 0.002
    assert abs(found.offset - offset) < 4.0 * found.stddev
    assert found.stddev < 0.0005
    assert 0.8 < found.chi2_per_dof < 1.3
    assert found.cycles > 5800 and found.windows == 120


def test_recovers_it_while_the_yaw_drifts_fast(two_minutes):
    found, sim = _estimate(two_minutes, 0.020, gyro_bias_stddev_deg_s=0.5, yaw_random_walk_deg=0.5)
    assert abs(math.degrees(sim.yaw_error[-1] - sim.yaw_error[0])) > 30.0
    assert abs(found.offset - 0.020) < 0.002


def test_recovers_it_without_reported_rates(two_minutes):
    found, _ = _estimate(two_minutes, -0.035, report_rates=False)
    assert abs(found.offset + 0.035) < 0.002


def test_the_refined_offset_is_the_scans_minimum(two_minutes):
    # the scan is a brute-force oracle of the Gauss–Newton minimum
    found, _ = _estimate(two_minutes, 0.013)
    best = int(np.argmin(found.scatter))
    assert abs(found.candidates[best] - found.offset) <= 0.5 * (found.candidates[1] - found.candidates[0])
    assert found.chi2_per_dof <= found.scatter.min() + 1e-12


def test_one_sigma_is_honest_over_drives():
    z = []
    for seed in range(4):
        recording = _drive_and_suns(30.0, seed=10 + seed)
        found, _ = _estimate(recording, 0.020 - 0.01 * seed)
        z.append((found.offset - (0.020 - 0.01 * seed)) / found.stddev)
    assert 0.25 < math.sqrt(np.mean(np.square(z))) < 2.5  # 1 expected


def test_no_cycle_under_the_imu_is_refused(two_minutes):
    drive, start_ns, stamps, sun, covariance = two_minutes
    sim = simulate_imu(dataclasses.replace(drive, duration=0.5), ImuSimConfig(), start_ns)
    with pytest.raises(ValueError, match=r"^stamps: no cycle"):
        estimate_time_offset(stamps, sun, covariance, sim.samples)


def test_bad_input_names_the_field(two_minutes):
    drive, start_ns, stamps, sun, covariance = two_minutes
    imu = simulate_imu(dataclasses.replace(drive, duration=2.0), ImuSimConfig(), start_ns).samples
    cases = {"stamps": (stamps.astype(float), sun, covariance), "sun": (stamps, sun[:, :2], covariance),
             "sun_covariance": (stamps, sun, covariance[:, :4])}
    for name, args in cases.items():
        with pytest.raises(ValueError, match=f"^{name}:"):
            estimate_time_offset(*args, imu)
    with pytest.raises(ValueError, match=r"^stamps: must be strictly ascending"):
        estimate_time_offset(stamps[::-1], sun, covariance, imu)


@pytest.mark.parametrize(("field", "value"), [
    ("search", 0.0), ("step", 1.0), ("window", -1.0), ("min_cycles", 2), ("max_iterations", 0),
    ("tolerance", math.nan)])
def test_config_validation_names_the_field(field, value):
    with pytest.raises(ValueError, match=f"^{field}:"):
        TimeOffsetConfig(**{field: value})
