"""SunEstimator with fit_sky_model (the default: berry): the sky fit behind the estimator, on the
simulator's sky."""
from __future__ import annotations

import math

import numpy as np
import pytest

from polsun_core import geometry as g
from polsun_core import information as info
from polsun_core import sensor_model as sm
from polsun_core.head import EstimateStatus, HeadGeometry
from polsun_core.head_sim import HeadSimConfig, HeadSimulator
from polsun_core.pipeline import EstimatorConfig, SunEstimator
from polsun_core.signs import MAX_LOG_ODDS, elevation_and_stddev, prior_log_odds
from polsun_core.sky import BerrySky, predicted_angles

HEAD = HeadGeometry.from_degrees(range(6), [0, 0, 72, 144, 216, 288], [90, 60, 60, 60, 60, 60])
SIGMA = 0.002


def _nees(direction, truth, cov):
    basis = info.tangent_basis(direction)
    sign = np.where(np.sum(direction * truth, axis=-1) < 0, -1.0, 1.0)[:, None]
    e = np.einsum("nij,ni->nj", basis, sign * truth)
    c2 = np.einsum("nia,nij,njb->nab", basis, cov.reshape(-1, 3, 3), basis)
    return np.einsum("na,nab,nb->n", e, np.linalg.inv(c2), e)


@pytest.fixture(scope="module")
def berry_morning():
    """The simulator's Berry sky over the config head, a tilted head turning on a turntable
    (so the local vertical is not the head's +z), 10 Hz for 60 s of a July morning."""
    config = HeadSimConfig(sim_start_time="2015-07-07T01:00:00Z", sky_model="berry",
                           voltage_noise_stddev=SIGMA, head_pitch_deg=8.0, head_roll_deg=-5.0,
                           turntable_step_deg=20.0, turntable_dwell_s=5.0, seed=3)
    return HeadSimulator(config, HEAD).simulate_batch(600)


@pytest.mark.parametrize("window", [1, 3])
def test_berry_fit_is_honest_on_the_simulators_berry_sky_with_the_orientation(berry_morning, window):
    batch = berry_morning
    estimator = SunEstimator(HEAD, EstimatorConfig(voltage_noise_stddev=SIGMA, fit_sky_model="berry",
                                                   window_cycles=window))
    out = [estimator.estimate(HEAD.sensor_ids, batch.u1[k], batch.u2[k], batch.status[k],
                              batch.attitude[k]) for k in range(len(batch))]
    ok = np.array([e.status == EstimateStatus.OK for e in out])
    s = np.array([e.direction for e in out])[ok]
    truth = batch.sun_head[ok]
    assert ok.mean() > 0.95
    assert np.all(np.sum(s * truth, axis=-1) > 0.99)  # no wrong sign, no gross error
    nees = _nees(s, truth, np.array([e.covariance for e in out])[ok])
    assert 1.4 < nees.mean() < 2.6
    state = estimator.sky_state()
    assert abs(state.neutral_point_distance_deg - 20.0) < 3 * state.neutral_point_distance_stddev_deg + 0.5


def test_without_the_orientation_a_tilted_head_costs_accuracy_but_not_honesty(berry_morning):
    # The Berry model needs the local vertical: taking the head's +z for it on a head tilted by
    # ~9° is a model error, which the covariance inflation has to cover.
    batch = berry_morning
    results = {}
    for with_orientation in (True, False):
        estimator = SunEstimator(HEAD, EstimatorConfig(voltage_noise_stddev=SIGMA, fit_sky_model="berry",
                                                       fit_neutral_point_distance=False))
        out = [estimator.estimate(HEAD.sensor_ids, batch.u1[k], batch.u2[k], batch.status[k],
                                  batch.attitude[k] if with_orientation else None)
               for k in range(len(batch))]
        ok = np.array([e.status == EstimateStatus.OK for e in out])
        s = np.array([e.direction for e in out])[ok]
        err = np.arccos(np.clip(np.abs(np.sum(s * batch.sun_head[ok], axis=-1)), -1, 1))
        nees = _nees(s, batch.sun_head[ok], np.array([e.covariance for e in out])[ok])
        results[with_orientation] = (math.sqrt(np.mean(err**2)), nees.mean(),
                                     estimator.sky_state().covariance_inflation)
    assert results[False][0] > 1.2 * results[True][0]
    assert results[False][2] > results[True][2]
    assert results[False][1] < 3.0


def test_batch_path_runs_the_sky_fit_too():
    rng = np.random.default_rng(4)
    config = HeadSimConfig(sim_start_time="2015-07-07T02:00:00Z", sky_model="berry",
                           voltage_noise_stddev=SIGMA, seed=int(rng.integers(1000)))
    batch = HeadSimulator(config, HEAD).simulate_batch(300)
    fitted = SunEstimator(HEAD, EstimatorConfig(voltage_noise_stddev=SIGMA, fit_sky_model="berry"))
    plain = SunEstimator(HEAD, EstimatorConfig(voltage_noise_stddev=SIGMA, fit_sky_model=""))
    blind = SunEstimator(HEAD, EstimatorConfig(voltage_noise_stddev=SIGMA, fit_sky_model="",
                                               model_error="never"))
    errors = {}
    for name, estimator in (("fitted", fitted), ("plain", plain), ("blind", blind)):
        out = estimator.estimate_batch(batch.u1, batch.u2, batch.status)
        ok = out.status == EstimateStatus.OK
        cos = np.abs(np.sum(out.direction[ok] * batch.sun_head[ok], -1))
        errors[name] = (np.sqrt(np.mean(np.arccos(np.clip(cos, -1, 1)) ** 2)),
                        _nees(out.direction[ok], batch.sun_head[ok], out.covariance[ok]).mean())
    assert errors["fitted"][0] < 0.3 * errors["plain"][0]
    assert 1.4 < errors["fitted"][1] < 2.6 and errors["blind"][1] > 5.0
    # The single-scattering estimator sees the sky it does not explain and says so.
    assert plain.model_error_state().active and errors["plain"][1] < 3.0


def test_batch_with_the_orientation_is_the_single_cycle_path(berry_morning):
    # fit_batch's window state follows the cycles as `estimate`'s does: the batch is the
    # single-cycle path, vertical and sign chain through the head's turns included (to 1 % of a
    # sun's 1σ: the passes' δ tolerance, sky_fit.NEUTRAL_POINT_TOLERANCE).
    batch = berry_morning
    config = EstimatorConfig(voltage_noise_stddev=SIGMA, fit_sky_model="berry",
                             neutral_point_distance_deg=23.0)
    single, batched = SunEstimator(HEAD, config), SunEstimator(HEAD, config)
    out = [single.estimate(HEAD.sensor_ids, batch.u1[k], batch.u2[k], batch.status[k], batch.attitude[k])
           for k in range(len(batch))]
    # in two calls: the state carries over from one to the next
    parts = [batched.estimate_batch(batch.u1[k], batch.u2[k], batch.status[k], orientation=batch.attitude[k])
             for k in (slice(0, 250), slice(250, None))]
    np.testing.assert_array_equal(np.concatenate([p.status for p in parts]), [e.status for e in out])
    direction = np.concatenate([p.direction for p in parts])
    reference = np.array([e.direction for e in out])
    ok = np.isfinite(reference[:, 0])
    cos = np.sum(direction[ok] * reference[ok], axis=-1)
    covariance = np.concatenate([p.covariance for p in parts])[ok]
    ref_cov = np.array([e.covariance for e in out])[ok]
    sigma = np.sqrt(ref_cov[:, 0] + ref_cov[:, 4] + ref_cov[:, 8])
    assert np.all(np.arccos(np.clip(cos, -1.0, 1.0)) < 0.01 * sigma)
    scale = np.abs(ref_cov).max(axis=1)[:, None]
    np.testing.assert_allclose(covariance / scale, ref_cov / scale, atol=1e-3)
    a, b = batched.sky_state(), single.sky_state()
    assert a.neutral_point_distance_deg == pytest.approx(b.neutral_point_distance_deg, abs=1e-4)
    assert a.covariance_inflation == pytest.approx(b.covariance_inflation, rel=1e-4)


def test_batch_orientation_is_checked():
    zeros = np.zeros((3, HEAD.size))
    level = np.tile([0.0, 0.0, 0.0, 1.0], (3, 1))
    with pytest.raises(ValueError, match=r"^orientation"):
        SunEstimator(HEAD, EstimatorConfig(fit_sky_model="")).estimate_batch(zeros, zeros, zeros.astype(int),
                                                                          orientation=level)
    sky = SunEstimator(HEAD, EstimatorConfig(fit_sky_model="berry"))
    with pytest.raises(ValueError, match=r"^orientation"):
        sky.estimate_batch(zeros, zeros, zeros.astype(int), orientation=np.zeros((2, 4)))
    with pytest.raises(ValueError, match=r"^orientation"):
        sky.estimate_batch(zeros, zeros, zeros.astype(int), orientation=np.zeros((3, 4)))


def test_a_windows_epochs_count_once_in_the_sign_chain():
    # Oracle: the chain's log-odds rebuilt from what each estimate publishes, its direction's
    # elevation against its own 1σ (signs.prior_log_odds), counted 1/epochs_used: consecutive
    # cycles share their older epochs, so their evidence would otherwise be counted again.
    rng = np.random.default_rng(8)
    sun_enu = g.from_azimuth_elevation(0.3, math.radians(0.4))
    sky = BerrySky(0.6, 20.0)
    estimator = SunEstimator(HEAD, EstimatorConfig(voltage_noise_stddev=SIGMA, window_cycles=3))
    log_odds, epochs = 0.0, []
    for k in range(12):
        r = g.rotation_from_ypr(math.radians(8.0 * k), 0.0, 0.0)  # a level head turning
        phi, degree = predicted_angles(sky, r.T @ sun_enu, HEAD.rows[:, 0], HEAD.rows[:, 1])
        u1, u2 = sm.forward(phi, degree, HEAD.unit_angle)
        u1, u2 = u1 + rng.normal(0, SIGMA, 6), u2 + rng.normal(0, SIGMA, 6)
        e = estimator.estimate(HEAD.sensor_ids, u1.tolist(), u2.tolist(), [0] * 6,
                               g.quaternion_from_matrix(r).tolist())
        elevation, sd = elevation_and_stddev(np.array(e.direction), e.covariance.reshape(3, 3),
                                             np.array([0.0, 0.0, 1.0]))
        log_odds = min(abs(log_odds + prior_log_odds(elevation, sd) / e.epochs_used), MAX_LOG_ODDS)
        epochs.append(e.epochs_used)
        assert estimator._sky.fit.signs.log_odds == pytest.approx(log_odds, rel=1e-9), k
    assert epochs[-1] == 3 and 0.0 < log_odds < MAX_LOG_ODDS


def test_the_covariance_is_tangent_to_the_published_sun(berry_morning):
    """Each cycle's sun moves along ds/dq to the window's δ after the fit: its covariance is
    carried with it, so that it stays rank 2 and tangent to the sun it is published with (the
    message's promise, which markers and consumers' pseudo-inverses rely on), on both paths."""
    b = berry_morning
    single = SunEstimator(HEAD, EstimatorConfig(voltage_noise_stddev=SIGMA))
    cycles = [single.estimate(HEAD.sensor_ids, b.u1[k].tolist(), b.u2[k].tolist(), b.status[k].tolist())
              for k in range(200)]
    batch = SunEstimator(HEAD, EstimatorConfig(voltage_noise_stddev=SIGMA)).estimate_batch(
        b.u1[:200], b.u2[:200], b.status[:200])
    for directions, covariances in (([c.direction for c in cycles], [c.covariance for c in cycles]),
                                    (batch.direction, batch.covariance)):
        s, cov = np.asarray(directions), np.asarray(covariances).reshape(-1, 3, 3)
        ok = np.all(np.isfinite(cov), axis=(1, 2))
        assert np.count_nonzero(ok) > 150
        scale = np.linalg.norm(cov[ok], axis=(1, 2))
        np.testing.assert_array_less(np.linalg.norm(np.einsum("nij,nj->ni", cov[ok], s[ok]), axis=1),
                                     1e-9 * scale)
