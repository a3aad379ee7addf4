"""A head on a moving vehicle end to end (polsun_core.moving_head): the estimator with the
IMU's attitude at each stamp and the compass with its tilt, against the same drive with the
attitude exact; the sign chain, continuity and the model-error check at 90°/s and under
vibration; the cycle functions' waiting and the ephemeris' knots against the SPA."""
from __future__ import annotations

import math

import numpy as np
import pytest

from polsun_core.attitude import Attitude, AttitudeBuffer, AttitudeStatus
from polsun_core.attitude_arrays import feed
from polsun_core.ephemeris import SunTrack
from polsun_core.head import EstimateStatus, HeadGeometry
from polsun_core.head_sim import HeadSimConfig, HeadSimulator, parse_utc_iso8601
from polsun_core.heading import HeadingStatus, wrap_turn
from polsun_core.moving_head import CycleHeading, estimate_cycle, heading_cycle
from polsun_core.pipeline import EstimatorConfig, SunEstimator
from polsun_core.vehicle_sim import (
    Drive,
    DriveAttitude,
    ImuSimConfig,
    bumpy_circuit,
    bumpy_road,
    combined,
    sharp_turn,
    simulate_imu,
)

HEAD = HeadGeometry.from_degrees(range(5), [0, 0, 90, 180, 270], [90, 60, 60, 60, 60])
SITE = (34.1447, 108.5467, 400.0)
SUN_37 = "2015-07-06T00:53:00Z"
SUN_10 = "2015-07-05T22:37:00Z"


def _imu(drive: Drive, start_ns: int, seed: int, **imu) -> AttitudeBuffer:
    """The IMU as it comes (100 Hz, 4 ms off the head's cycles, yaw 40° off and drifting, tilt
    0.1° Gauss–Markov unless told), in a buffer told its errors."""
    config = ImuSimConfig(phase_s=0.004, seed=seed, **imu)
    samples = simulate_imu(drive, config, start_ns).samples
    buffer = AttitudeBuffer(config.attitude_config(capacity=len(samples) + 1))
    feed(buffer, samples)
    return buffer


def _run(drive: Drive, start: str, head_hz: float, seconds: float, window: int, sigma: float, source: str,
         ephemeris: bool = True, seed: int = 0, fit_sky_model: str = "berry", **imu) -> dict[str, np.ndarray]:
    """Every cycle through estimate_cycle and each OK one through heading_cycle, as the nodes
    do; per cycle (after the first second): status, the sun's error (rad), its NEES, the yaw's
    error and NEES (NaN without a heading), whether the single-scattering estimator's model
    error was on, the sky fit's covariance inflation (1 on the other path)."""
    head = HeadSimulator(HeadSimConfig(sim_start_time=start, rate_hz=head_hz, voltage_noise_stddev=sigma,
                                       latitude_deg=SITE[0], longitude_deg=SITE[1], altitude_m=SITE[2],
                                       seed=seed), HEAD, drive.quaternion)
    batch = head.simulate_batch(round(seconds * head_hz))
    start_ns = round(parse_utc_iso8601(start) * 1e9)
    attitudes = (DriveAttitude(drive, start_ns) if source == "exact"
                 else _imu(drive, start_ns, seed + 100, **imu))
    sun = SunTrack(*SITE)
    estimator = SunEstimator(HEAD, EstimatorConfig(voltage_noise_stddev=sigma, window_cycles=window,
                                                    fit_sky_model=fit_sky_model))
    rows, errors, covariances = [], [], []
    for k in range(len(batch)):
        stamp = start_ns + round(k / head_hz * 1e9)
        cycle = estimate_cycle(estimator, stamp, HEAD.sensor_ids, batch.u1[k].tolist(), batch.u2[k].tolist(),
                               batch.status[k].tolist(), attitudes, sun if ephemeris else None, waited=True)
        assert not isinstance(cycle, AttitudeStatus)
        est = cycle.estimate
        check, sky = estimator.model_error_state(), estimator.sky_state()
        active = check is not None and check.active
        inflation = 1.0 if sky is None else sky.covariance_inflation
        if k < head_hz:
            continue
        sun_error = yaw_error = yaw_nees = math.nan
        d = np.full(3, math.nan)
        if est.status == EstimateStatus.OK:
            d = est.direction - batch.sun_head[k]
            sun_error = 2.0 * math.asin(min(1.0, float(np.linalg.norm(d)) / 2.0))
            compass = heading_cycle(est.direction, est.covariance, stamp, attitudes, sun, waited=True)
            assert isinstance(compass, CycleHeading)
            if compass.heading.status == HeadingStatus.OK:
                r = batch.rotation[k]
                yaw_error = float(wrap_turn(compass.heading.yaw - math.atan2(r[1, 0], r[0, 0])))
                yaw_nees = yaw_error ** 2 / float(compass.heading.yaw_variance)
        rows.append((est.status, sun_error, yaw_error, yaw_nees, active, inflation))
        errors.append(d)
        covariances.append(est.covariance)
    out = np.array(rows, dtype=float)
    d = np.array(errors)
    sun_nees = np.full(len(d), math.nan)
    ok = out[:, 0] == EstimateStatus.OK
    sun_nees[ok] = np.einsum("ki,kij,kj->k", d[ok], np.linalg.pinv(
        np.reshape(covariances, (-1, 3, 3))[ok], hermitian=True), d[ok])
    return {"status": out[:, 0].astype(int), "sun_error": out[:, 1], "sun_nees": sun_nees,
            "yaw_error": out[:, 2], "yaw_nees": out[:, 3], "model_error": out[:, 4] > 0.0,
            "inflation": out[:, 5]}


def _rms(x: np.ndarray) -> float:
    x = x[np.isfinite(x)]
    return float(np.sqrt(np.mean(x ** 2)))


def _mean(x: np.ndarray) -> float:
    return float(np.mean(x[np.isfinite(x)]))


@pytest.fixture(scope="module")
def issue_drive() -> dict[tuple[int, str], dict[str, np.ndarray]]:
    """The bumpy circuit (weave to ~44°/s, 6–8° sway, 1.5–2° at 5 Hz), head 50 Hz, 2 mV, sun 37°,
    the default estimator (the sky fit)."""
    drive = bumpy_circuit(duration=31.0, seed=3)
    return {(window, source): _run(drive, SUN_37, 50.0, 30.0, window, 0.002, source, **imu)
            for window, source, imu in ((1, "exact", {}), (1, "imu", {}), (10, "exact", {}),
                                        (10, "imu", {"tilt_stddev_deg": 0.0}))}


def test_the_compass_with_the_imu_as_it_comes_is_as_good_as_with_the_tilt_exact(issue_drive):
    """Single cycle: the tilt at each stamp interpolated from the 100 Hz IMU 4 ms off the cycles
    (its own 0.1° tilt error included): within 10 % of the exact tilt's yaw RMS, honest."""
    exact, imu = issue_drive[(1, "exact")], issue_drive[(1, "imu")]
    assert _rms(imu["yaw_error"]) <= 1.10 * _rms(exact["yaw_error"])
    assert 0.7 <= _mean(imu["yaw_nees"]) <= 1.3
    assert np.mean(np.isfinite(imu["yaw_error"])) >= 0.99


def test_the_window_on_the_moving_head_is_as_good_as_with_the_attitude_exact_and_honest(issue_drive):
    """window_cycles 10 with the IMU's attitude (its tilt exact: its tilt error is the compass's
    floor, not the window's): yaw within 15 % of the exact attitude's, half the single cycle's,
    and honest, as the exact attitude's window is (1 and 2 expected)."""
    exact, imu, single = issue_drive[(10, "exact")], issue_drive[(10, "imu")], issue_drive[(1, "imu")]
    assert _rms(imu["yaw_error"]) <= 1.15 * _rms(exact["yaw_error"])
    assert _rms(imu["yaw_error"]) <= 0.5 * _rms(single["yaw_error"])
    for run in (exact, imu):
        assert 0.7 <= _mean(run["yaw_nees"]) <= 1.3
        assert 1.6 <= _mean(run["sun_nees"]) <= 2.4
        assert np.max(run["inflation"]) < 1.3  # a Rayleigh sky: the fit's χ² that of its noise


FAST_AND_SHAKY = combined("sharp_turns_on_a_bumpy_road",
                          sharp_turn(duration=21.0, rate_deg_s=90.0, straight_s=1.0, seed=4),
                          bumpy_road(duration=21.0, seed=4))
"""90° turns at 90°/s one after the other, on 6–8° of sway and a 1.5–2° vibration at 5 Hz."""


@pytest.mark.parametrize("fit_sky_model", ["berry", ""])
@pytest.mark.parametrize(("head_hz", "window", "start", "sigma", "ephemeris"), [
    (50.0, 1, SUN_37, 0.002, True), (50.0, 10, SUN_37, 0.002, False), (10.0, 10, SUN_37, 0.002, True),
    (50.0, 1, SUN_10, 0.005, False), (50.0, 10, SUN_10, 0.005, False)])
def test_signs_continuity_and_the_model_error_hold_at_90_deg_per_s_under_vibration(
        head_hz, window, start, sigma, ephemeris, fit_sky_model):
    """No wrong sign published, no AMBIGUOUS, the single-scattering model error never on and the
    sky fit's inflation near 1 (a Rayleigh sky), on either estimator. At the 10° sun with the
    hemisphere prior the head's 6–9° tilts leave some single cycles' evidence weak: the chain
    carries their sign (without continuity 9 of them are AMBIGUOUS), its last direction turned
    into the current head frame by the IMU's relative rotation."""
    rates = FAST_AND_SHAKY.angular_velocity(np.linspace(1.0, 20.0, 2000))
    assert np.max(np.abs(rates[:, 2])) > math.radians(85.0)
    run = _run(FAST_AND_SHAKY, start, head_hz, 20.0, window, sigma, "imu", ephemeris,
               fit_sky_model=fit_sky_model)
    ok = run["status"] == EstimateStatus.OK
    assert np.mean(ok) > 0.99
    assert np.all(run["sun_error"][ok] < math.radians(10.0))  # a wrong sign is 2 × elevation or more
    assert np.count_nonzero(run["status"] == EstimateStatus.AMBIGUOUS) <= 1
    assert not np.any(run["model_error"])
    assert np.max(run["inflation"]) < 1.3


def test_without_the_shared_epochs_counted_once_motion_switches_the_model_error_on(monkeypatch):
    """The oracle can fail: the window's cycles counted whole in the check's windows (as
    independent) take the noise of a moving head on a Rayleigh sky for a model error."""
    from polsun_core.model_error import ModelErrorCheck

    observe = ModelErrorCheck.observe
    monkeypatch.setattr(ModelErrorCheck, "observe",
                        lambda self, chi2, dof, degree_chi2, degree_dof, weight=1.0:
                        observe(self, chi2, dof, degree_chi2, degree_dof))
    run = _run(bumpy_circuit(duration=11.0, seed=3), SUN_37, 50.0, 10.0, 10, 0.002, "exact",
               fit_sky_model="")
    assert np.any(run["model_error"])


# ------------------------------------------------------------------ the cycle functions
def test_a_live_cycle_waits_for_the_sample_after_its_stamp_then_extrapolates():
    drive = bumpy_road(duration=3.0, seed=1)
    samples = simulate_imu(drive, ImuSimConfig(phase_s=0.004, seed=1)).samples
    buffer = AttitudeBuffer()
    for k in range(150):  # up to 1.494 s
        buffer.add(int(samples.stamp[k]), samples.orientation[k], samples.orientation_covariance[k],
                   samples.angular_velocity[k], samples.angular_velocity_covariance[k])
    estimator = SunEstimator(HEAD, EstimatorConfig(window_cycles=3))
    u = [0.1] * HEAD.size
    inside, ahead, stale = 1_480_000_000, 1_500_000_000, 1_600_000_000
    assert isinstance(estimate_cycle(estimator, inside, HEAD.sensor_ids, u, u, [0] * 5, buffer), tuple)
    assert estimate_cycle(estimator, ahead, HEAD.sensor_ids, u, u, [0] * 5, buffer) is AttitudeStatus.WAIT
    waited = estimate_cycle(estimator, ahead, HEAD.sensor_ids, u, u, [0] * 5, buffer, waited=True)
    assert not isinstance(waited, AttitudeStatus) and isinstance(waited.attitude, Attitude)
    assert waited.attitude.extrapolation == pytest.approx(0.006, abs=1e-9)
    assert waited.estimate.epochs_used == 2
    # no attitude for the stamp: estimated without one, the window starts again
    late = estimate_cycle(estimator, stale, HEAD.sensor_ids, u, u, [0] * 5, buffer, waited=True)
    assert not isinstance(late, AttitudeStatus) and late.attitude is AttitudeStatus.STALE
    assert late.estimate.epochs_used == 1
    waiting = heading_cycle((0.0, 0.0, 1.0), [1e-6] * 9, ahead, buffer, SunTrack(*SITE))
    assert waiting is AttitudeStatus.WAIT
    # without a source: the hemisphere prior, no window
    alone = estimate_cycle(estimator, inside, HEAD.sensor_ids, u, u, [0] * 5)
    assert not isinstance(alone, AttitudeStatus) and alone.attitude is None
    assert alone.estimate.epochs_used == 1
