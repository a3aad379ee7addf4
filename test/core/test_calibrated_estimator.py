"""The estimator of a calibrated head: the ideal case is today's estimator, both paths agree,
and the calibration's own uncertainty makes the covariance honest."""
from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from polsun_core import calibration as cal
from polsun_core.calibrated_head import CalibratedEstimator
from polsun_core.calibration_parameters import Calibration, from_parameters, to_parameters
from polsun_core.head import ChannelStatus, EstimateStatus, HeadGeometry
from polsun_core.head_sim import HeadSimConfig, HeadSimulator
from polsun_core.pipeline import EstimatorConfig, SunEstimator

HEAD = HeadGeometry.from_degrees(range(6), [0, 0, 72, 144, 216, 288], [90, 60, 60, 60, 60, 60], 45.0)
P = 6 * len(cal.KINDS)
CONFIG = EstimatorConfig(voltage_noise_stddev=0.002, min_degree_of_polarization=0.1)
SIM = HeadSimConfig(sim_start_time="2015-07-20T03:00:00Z", rate_hz=10.0, head_yaw_deg=40.0,
                    head_pitch_deg=1.5, head_roll_deg=-1.0, turntable_step_deg=20.0,
                    turntable_dwell_s=2.0, turntable_max_deg=340.0, voltage_noise_stddev=0.002,
                    latitude_deg=34.14, longitude_deg=108.55, altitude_m=400.0)


def calibration_of(errors: cal.SensorErrors, covariance: np.ndarray) -> Calibration:
    return from_parameters(to_parameters(HEAD, errors, covariance), HEAD.sensor_ids)


def drawn_errors(seed: int) -> cal.SensorErrors:
    return cal.draw_errors(np.random.default_rng(seed), 6, mount_stddev=math.radians(0.5),
                           roll_stddev=math.radians(0.5), polarizer_offset_stddev=math.radians(1.0),
                           unit_angle_stddev=math.radians(0.5), gain_stddev=0.02, offset_stddev=0.005)


def simulate(errors: cal.SensorErrors | None, cycles: int, seed: int = 0):
    sim = HeadSimulator(dataclasses.replace(SIM, seed=seed), HEAD)
    if errors is not None:  # the head as built: these errors instead of drawn ones
        object.__setattr__(sim, "errors", errors)
        object.__setattr__(sim, "_frames", cal.sensor_frames(HEAD, errors))
    return sim.simulate_batch(cycles)


def nees(direction: np.ndarray, covariance: np.ndarray, truth: np.ndarray) -> np.ndarray:
    e = truth - direction
    inv = np.linalg.pinv(covariance.reshape(-1, 3, 3), rcond=1e-10, hermitian=True)
    return np.einsum("ki,kij,kj->k", e, inv, e)


def test_ideal_calibration_is_todays_estimator():
    batch = simulate(None, 200)
    ideal = CalibratedEstimator(calibration_of(cal.SensorErrors.zeros(6), np.zeros((P, P))), CONFIG)
    today = SunEstimator(HEAD, CONFIG)
    a = ideal.estimate_batch(batch.u1, batch.u2, batch.status)
    b = today.estimate_batch(batch.u1, batch.u2, batch.status)
    for name in ("direction", "covariance", "phi", "phi_stddev", "azimuth_stddev", "status"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=1e-12, atol=1e-15, err_msg=name)
    ids = list(HEAD.sensor_ids)
    for k in (0, 77, 199):
        x, y = ideal.estimate(ids, batch.u1[k].tolist(), batch.u2[k].tolist(), batch.status[k].tolist()), \
            today.estimate(ids, batch.u1[k].tolist(), batch.u2[k].tolist(), batch.status[k].tolist())
        np.testing.assert_allclose(x.direction, y.direction, rtol=0, atol=1e-12)
        np.testing.assert_allclose(x.covariance, y.covariance, rtol=1e-12, atol=1e-18)


def test_batch_and_single_cycles_agree_on_a_calibrated_head():
    # The single-scattering path, whose batch is its single cycles to rounding (the sky fit's to
    # its δ tolerance; its kernels are compared in test_fast_sky).
    errors = drawn_errors(1)
    root = np.random.default_rng(2).normal(size=(P, P)) * 1e-4
    config = dataclasses.replace(CONFIG, fit_sky_model="")
    est_a = CalibratedEstimator(calibration_of(errors, root @ root.T), config)
    est_b = CalibratedEstimator(calibration_of(errors, root @ root.T), config)
    batch = simulate(errors, 150)
    together = est_a.estimate_batch(batch.u1, batch.u2, batch.status)
    ids = list(HEAD.sensor_ids)
    for k in range(150):
        one = est_b.estimate(ids, batch.u1[k].tolist(), batch.u2[k].tolist(), batch.status[k].tolist())
        assert one.status == together.status[k]
        if one.status == EstimateStatus.INSUFFICIENT:
            continue
        np.testing.assert_allclose(one.direction, together.direction[k], atol=1e-9)
        np.testing.assert_allclose(one.covariance, together.covariance[k], rtol=1e-7, atol=1e-14)
        np.testing.assert_allclose([m.phi for m in one.measurements], together.phi[k], atol=1e-9)
        assert one.azimuth_stddev == pytest.approx(together.azimuth_stddev[k], rel=1e-7)


def test_the_true_calibration_gives_the_ideal_heads_accuracy():
    errors = drawn_errors(3)
    batch = simulate(errors, 1500, seed=4)
    ideal_batch = simulate(cal.SensorErrors.zeros(6), 1500, seed=4)
    calibrated = CalibratedEstimator(calibration_of(errors, np.zeros((P, P))), CONFIG)
    a = calibrated.estimate_batch(batch.u1, batch.u2, batch.status)
    b = SunEstimator(HEAD, CONFIG).estimate_batch(ideal_batch.u1, ideal_batch.u2, ideal_batch.status)
    c = SunEstimator(HEAD, CONFIG).estimate_batch(batch.u1, batch.u2, batch.status)
    err = {name: np.degrees(np.arccos(np.clip(np.sum(r.direction * truth.sun_head, axis=1), -1, 1)))
           for name, r, truth in (("calibrated", a, batch), ("ideal", b, ideal_batch), ("naive", c, batch))}
    rms = {k: float(np.sqrt(np.nanmean(v**2))) for k, v in err.items()}
    assert rms["calibrated"] < 1.1 * rms["ideal"], rms
    assert rms["naive"] > 2 * rms["calibrated"], rms
    assert 1.8 < np.nanmean(nees(a.direction, a.covariance, batch.sun_head)) < 2.2


def _poor_calibrations(config, heads=12):
    """NEES with and without the calibration's covariance of heads whose calibration errs as its
    own covariance says (a poor one, so that its share stands out of the noise's, σ_φ ~
    0.2-0.4°), and the estimators."""
    truth = drawn_errors(5)
    rng = np.random.default_rng(6)
    k = len(cal.KINDS)
    sd = np.tile([math.radians(0.3), math.radians(0.3), 0.0, math.radians(0.4), math.radians(0.4),
                  0.01, 0.01, 0.002, 0.002], 6)
    cov = np.diag(sd**2)
    with_term, without, estimators = [], [], []
    for head in range(heads):
        off = rng.normal(size=P) * sd
        believed = cal.SensorErrors.from_matrix(truth.as_matrix() + off.reshape(6, k))
        batch = simulate(truth, 120, seed=100 + head)
        honest = CalibratedEstimator(calibration_of(believed, cov), config)
        a = honest.estimate_batch(batch.u1, batch.u2, batch.status)
        b = CalibratedEstimator(calibration_of(believed, np.zeros((P, P))), config).estimate_batch(
            batch.u1, batch.u2, batch.status)
        ok = a.status == EstimateStatus.OK
        with_term.append(nees(a.direction[ok], a.covariance[ok], batch.sun_head[ok]))
        without.append(nees(b.direction[ok], b.covariance[ok], batch.sun_head[ok]))
        estimators.append(honest)
    return np.mean(np.concatenate(with_term)), np.mean(np.concatenate(without)), estimators


@pytest.mark.parametrize("config", [CONFIG,
                                    dataclasses.replace(CONFIG, fit_sky_model="", model_error="never")],
                         ids=["berry", "single scattering never"])
def test_the_calibrations_uncertainty_makes_the_covariance_honest(config):
    """Calibration errors drawn from the file's own covariance: NEES 2 only with its term. The
    default sky fit expects the χ² the calibration leaves, so that its inflation does not cover
    the calibration a second time (nothing is switched off for this)."""
    honest, claimed, estimators = _poor_calibrations(config)
    # the sky fit's somewhat conservative: errors this large leave δ barely identified, and its
    # whole uncertainty is in the covariance
    assert (1.2 if config.fit_sky_model else 1.5) < honest < 2.6, honest
    assert claimed > 1.5 * honest, (claimed, honest)
    if config.fit_sky_model:
        assert max(e.sky_state().covariance_inflation for e in estimators) < 1.2


def test_the_model_error_check_expects_the_calibrations_chi2():
    # The single-scattering check's angle test and inflation take the χ² the calibration's own
    # uncertainty leaves as expected: they stay at 1 where the share already covers it. (Its
    # degree test still takes the calibration's gain residuals for the sky's, test below.)
    _, _, estimators = _poor_calibrations(dataclasses.replace(CONFIG, fit_sky_model=""), heads=6)
    states = [e.model_error_state() for e in estimators]
    assert np.median([s.chi2_per_dof for s in states]) < 1.1
    assert all(s.covariance_inflation < 1.2 for s in states)


def test_an_uncalibrated_head_turns_the_model_error_on_and_its_calibration_off():
    truth = drawn_errors(5)
    batch = simulate(truth, 200, seed=9)
    config = dataclasses.replace(CONFIG, fit_sky_model="")
    raw = SunEstimator(HEAD, config)
    plain = raw.estimate_batch(batch.u1, batch.u2, batch.status)
    calibrated = CalibratedEstimator(calibration_of(truth, np.zeros((P, P))), config)
    fixed = calibrated.estimate_batch(batch.u1, batch.u2, batch.status)
    assert raw.model_error_state().active and not calibrated.model_error_state().active
    ok = plain.status == EstimateStatus.OK
    assert 0.5 < np.mean(nees(plain.direction[ok], plain.covariance[ok], batch.sun_head[ok])) < 4.0
    ok = fixed.status == EstimateStatus.OK
    assert 1.5 < np.mean(nees(fixed.direction[ok], fixed.covariance[ok], batch.sun_head[ok])) < 2.6


def test_the_sky_fit_sees_an_uncalibrated_head_and_not_a_calibrated_one():
    # The default sky fit's residuals show an uncalibrated head's errors (its inflation), but
    # only their part that a shifted sun does not absorb: without a calibration (or a model
    # error for it, model_error_deg) its covariance is too small. With the true calibration
    # there is nothing left to see.
    truth = drawn_errors(5)
    batch = simulate(truth, 300, seed=9)
    raw = SunEstimator(HEAD, CONFIG)
    plain = raw.estimate_batch(batch.u1, batch.u2, batch.status)
    calibrated = CalibratedEstimator(calibration_of(truth, np.zeros((P, P))), CONFIG)
    fixed = calibrated.estimate_batch(batch.u1, batch.u2, batch.status)
    assert raw.sky_state().covariance_inflation > 1.5
    assert calibrated.sky_state().covariance_inflation < 1.2
    ok = plain.status == EstimateStatus.OK
    assert np.mean(nees(plain.direction[ok], plain.covariance[ok], batch.sun_head[ok])) > 4.0
    ok = fixed.status == EstimateStatus.OK
    assert 1.5 < np.mean(nees(fixed.direction[ok], fixed.covariance[ok], batch.sun_head[ok])) < 2.6


def test_window_with_a_calibration_is_refused():
    with pytest.raises(ValueError, match="window_cycles: must be 1 with a calibration"):
        CalibratedEstimator(calibration_of(cal.SensorErrors.zeros(6), np.zeros((P, P))),
                            dataclasses.replace(CONFIG, window_cycles=3))


def test_status_codes_pass_through():
    errors = drawn_errors(7)
    batch = simulate(errors, 5)
    status = batch.status.copy()
    status[:, 1:] = ChannelStatus.MISSING
    out = CalibratedEstimator(calibration_of(errors, np.zeros((P, P))), CONFIG).estimate_batch(
        batch.u1, batch.u2, status)
    assert np.all(out.status == EstimateStatus.INSUFFICIENT)
