"""The single-scattering estimator's model-error check (polsun_core.model_error): its tests
against independent oracles, its decisions on skies it does and does not explain, and that both
estimator paths take the same decisions."""
from __future__ import annotations

import dataclasses
import math
from statistics import NormalDist

import numpy as np
import pytest

from polsun_core import geometry as g
from polsun_core import information as info
from polsun_core import sensor_model as sm
from polsun_core.head import EstimateStatus, HeadGeometry
from polsun_core.kernels import degree_chi2_arrays
from polsun_core.model_error import (
    DEGREE_TEST_EVERY,
    DEGREE_TEST_TOLERANCE,
    ModelErrorCheck,
    chi2_upper_quantile,
)
from polsun_core.pipeline import EstimatorConfig, SunEstimator
from polsun_core.sky import BerrySky, RayleighSky, predicted_angles

SIX = HeadGeometry.from_degrees(range(6), [0, 0, 72, 144, 216, 288], [90, 45, 45, 45, 45, 45])
DUSK = HeadGeometry.from_degrees([1, 2], [0, 0], [90, 60], [45, 45])
SIGMA = 0.002


def _single(**settings) -> EstimatorConfig:
    """The single-scattering estimator, whose model-error check this module tests."""
    return EstimatorConfig(fit_sky_model="", voltage_noise_stddev=SIGMA, **settings)


def _voltages(head, sky, sun, cycles, rng, sigma=SIGMA):
    phi, degree = predicted_angles(sky, sun, head.rows[:, 0], head.rows[:, 1])
    u1, u2 = sm.forward(phi, degree, head.unit_angle)
    noise = rng.normal(0.0, sigma, (2, cycles, head.size))
    return u1 + noise[0], u2 + noise[1]


def _nees(estimates, sun):
    ok = [e for e in estimates if e.status == EstimateStatus.OK]
    s = np.array([e.direction for e in ok])
    s = s * np.where(s @ sun < 0.0, -1.0, 1.0)[:, None]
    return info.nees_from_covariance(s, np.broadcast_to(sun, s.shape), np.array([e.covariance for e in ok]))


def _run(estimator, head, u1, u2):
    status = [0] * head.size
    return [estimator.estimate(head.sensor_ids, a.tolist(), b.tolist(), status) for a, b in zip(u1, u2)]


@pytest.mark.parametrize("dof", [10, 37, 200, 5000])
@pytest.mark.parametrize("significance", [1e-3, 0.1587])
def test_wilson_hilferty_is_the_chi2_quantile(dof, significance):
    z = NormalDist().inv_cdf(1.0 - significance)
    assert chi2_upper_quantile(dof, z) == pytest.approx(info.chi2_quantile(1.0 - significance, dof), rel=1e-2)


def test_degree_variance_is_the_inversions_own():
    rng = np.random.default_rng(1)
    u1, u2 = rng.uniform(-0.4, 0.4, (2, 200))
    alpha = rng.uniform(0.3, 1.2, 200)
    h = 1e-7
    d = lambda a, b: sm.inverse(a, b, alpha).degree  # noqa: E731
    j1 = (d(u1 + h, u2) - d(u1 - h, u2)) / (2 * h)
    j2 = (d(u1, u2 + h) - d(u1, u2 - h)) / (2 * h)
    ok = np.isfinite(j1) & np.isfinite(j2)
    assert ok.sum() > 150
    np.testing.assert_allclose(sm.degree_variance(u1, u2, alpha, 0.003)[ok], 0.003**2 * (j1**2 + j2**2)[ok],
                               rtol=1e-5)


def _degree_case(rng, head):
    sun = g.from_azimuth_elevation(rng.uniform(-np.pi, np.pi), rng.uniform(0.1, 1.3))
    u1, u2 = _voltages(head, BerrySky(0.6, 20.0) if rng.random() < 0.5 else RayleighSky(0.6), sun, 1, rng)
    estimator = SunEstimator(head, _single(model_error="never"))
    kernel = estimator._fast
    m = kernel.measure(u1[0].tolist(), u2[0].tolist(), [0] * head.size)
    return u1[0], u2[0], m, kernel.solve(m, []), kernel


def test_degree_test_fast_equals_arrays_equals_explicit_generalised_least_squares():
    rng = np.random.default_rng(2)
    for trial in range(60):
        head = SIX if trial % 2 else DUSK
        u1, u2, m, sol, kernel = _degree_case(rng, head)
        used = np.array(m.weight) > 0.0
        used[[k for k in sol.rejected if k < head.size]] = False
        if used.sum() < 2:
            continue
        fast = kernel.degree_test(u1.tolist(), u2.tolist(), m, sol)
        f00, f01, f11 = sol.fisher
        f = np.array([[f00, f01], [f01, f11]])
        basis = np.array(sol.basis).T
        chi2, dof = degree_chi2_arrays(np.array([m.degree]), sm.degree_variance(u1[None], u2[None],
                                       head.unit_angle, SIGMA), used[None], head.rows[:, 2],
                                       np.array([sol.direction]), basis[None], f[None])
        assert fast[1] == dof[0] == used.sum() - 1
        assert fast[0] == pytest.approx(chi2[0], rel=1e-9)
        # The oracle: C = D + k² G F⁻¹ Gᵀ built and solved outright, k from the D-weighted fit.
        s = np.array(sol.direction)
        views = head.rows[used, 2]
        c = views @ s
        r = (1 - c**2) / (1 + c**2)
        gm = (-4 * c / (1 + c**2) ** 2)[:, None] * (views @ basis)
        dvar = sm.degree_variance(u1[used], u2[used], head.unit_angle[used], SIGMA)
        d = np.array(m.degree)[used]
        k = np.sum(d * r / dvar) / np.sum(r * r / dvar)
        cov = np.diag(dvar) + k**2 * gm @ np.linalg.inv(f) @ gm.T
        ci_d, ci_r = np.linalg.solve(cov, d), np.linalg.solve(cov, r)
        assert fast[0] == pytest.approx(d @ ci_d - (r @ ci_d) ** 2 / (r @ ci_r), rel=1e-8, abs=1e-10)


def _degree_ratio(head, sigma):
    """The degree test's Σχ² / Σdof over single cycles of a single-scattering sky."""
    total, dof = 0.0, 0
    rng = np.random.default_rng(4)
    estimator = SunEstimator(head, dataclasses.replace(_single(model_error="never"),
                                                       voltage_noise_stddev=sigma))
    kernel = estimator._fast
    for _ in range(1500):
        sun = g.from_azimuth_elevation(rng.uniform(-np.pi, np.pi), rng.uniform(0.1, 1.3))
        u1, u2 = _voltages(head, RayleighSky(0.6), sun, 1, rng, sigma)
        m = kernel.measure(u1[0].tolist(), u2[0].tolist(), [0] * head.size)
        sol = kernel.solve(m, [])
        if sol.used < 2:
            continue
        chi2, k = kernel.degree_test(u1[0].tolist(), u2[0].tolist(), m, sol)
        total, dof = total + chi2, dof + k
    assert dof > 1000
    return total / dof


@pytest.mark.parametrize(("head", "sigma"), [(SIX, 0.0005), (SIX, SIGMA), (SIX, 0.01), (DUSK, 0.0005),
                                             (DUSK, SIGMA)])
def test_degree_test_is_chi2_distributed_on_a_single_scattering_sky(head, sigma):
    # Within DEGREE_TEST_TOLERANCE: its variances are first-order, which shows most with two
    # sensors (the sun's σ ~2° at dusk, over a curved pattern).
    assert 0.85 < _degree_ratio(head, sigma) < DEGREE_TEST_TOLERANCE


def test_the_first_order_degree_test_beyond_its_tolerance_costs_nothing_but_caution():
    # Two sensors at 5 mV: the sun's σ (~5°) over the pattern's curvature puts the first-order
    # test at ~2.9, and `auto` turns the model error on on a single-scattering sky. Harmless:
    # two sensors leave no residual to reweight, so the estimates are never's, only their
    # covariance is larger (never too small).
    sigma = 0.005
    assert _degree_ratio(DUSK, sigma) > DEGREE_TEST_TOLERANCE
    rng = np.random.default_rng(7)
    config = dataclasses.replace(_single(), voltage_noise_stddev=sigma)
    auto = SunEstimator(DUSK, config)
    never = SunEstimator(DUSK, dataclasses.replace(config, model_error="never"))
    compared, on = 0, 0
    for _ in range(400):  # a sky that stays put, a sun anywhere: the first-order test's worst
        sun = g.from_azimuth_elevation(rng.uniform(-np.pi, np.pi), rng.uniform(0.1, 1.3))
        u1, u2 = _voltages(DUSK, RayleighSky(0.6), sun, 1, rng, sigma)
        a, n = _run(auto, DUSK, u1, u2)[0], _run(never, DUSK, u1, u2)[0]
        on += auto.model_error_state().active
        if a.status == n.status == EstimateStatus.OK:
            compared += 1
            assert abs(float(np.dot(a.direction, n.direction))) > 1.0 - 1e-12
            assert np.trace(a.covariance.reshape(3, 3)) >= np.trace(n.covariance.reshape(3, 3))
    assert on > 50 and compared > 200


def test_single_scattering_sky_leaves_the_estimator_as_it_was():
    rng = np.random.default_rng(5)
    for el in (5, 30, 60, 80):
        sun = g.from_azimuth_elevation(rng.uniform(-np.pi, np.pi), math.radians(el))
        u1, u2 = _voltages(SIX, RayleighSky(0.6), sun, 300, rng)
        auto = SunEstimator(SIX, _single())
        never = SunEstimator(SIX, _single(model_error="never"))
        for a, b in zip(_run(auto, SIX, u1, u2), _run(never, SIX, u1, u2)):
            assert a.status == b.status
            np.testing.assert_array_equal(a.direction, b.direction)
            np.testing.assert_array_equal(a.covariance, b.covariance)
        state = auto.model_error_state()
        assert not state.active and 0.8 < state.chi2_per_dof < 1.25 and 0.6 < state.degree_chi2_per_dof < 1.25


@pytest.mark.parametrize("el", [10, 45, 70])
def test_a_sky_with_neutral_points_turns_the_model_error_on_at_once_and_keeps_the_covariance_honest(el):
    rng = np.random.default_rng(6 + el)
    sun = g.from_azimuth_elevation(rng.uniform(-np.pi, np.pi), math.radians(el))
    u1, u2 = _voltages(SIX, BerrySky(0.6, 20.0), sun, 200, rng)
    auto = SunEstimator(SIX, _single())
    first = auto.estimate(SIX.sensor_ids, u1[0].tolist(), u2[0].tolist(), [0] * 6)
    assert auto.model_error_state().active  # the degree test of the very first cycle
    rest = _run(auto, SIX, u1[1:], u2[1:])
    never = _run(SunEstimator(SIX, _single(model_error="never")),
                 SIX, u1, u2)
    assert np.mean(_nees([first, *rest], sun)) < 3.0
    assert np.mean(_nees(never, sun)) > 8.0


def test_the_model_error_goes_off_when_the_sky_is_explained_again():
    rng = np.random.default_rng(7)
    sun = g.from_azimuth_elevation(0.4, math.radians(40.0))
    berry = _voltages(SIX, BerrySky(0.6, 20.0), sun, 100, rng)
    rayleigh = _voltages(SIX, RayleighSky(0.6), sun, 400, rng)
    estimator = SunEstimator(SIX, _single(nuisance_window_cycles=50))
    _run(estimator, SIX, *berry)
    assert estimator.model_error_state().active
    states = []
    for a, b in zip(*rayleigh):
        estimator.estimate(SIX.sensor_ids, a.tolist(), b.tolist(), [0] * 6)
        states.append(estimator.model_error_state().active)
    # Both ratios forget the Berry part at e^-1 a window (the degree ratio starts from ~20).
    off = states.index(False)
    assert off < 8 * 50 and not any(states[off:])


def test_always_is_conservative_on_a_single_scattering_sky_and_never_is_blind():
    rng = np.random.default_rng(8)
    sun = g.from_azimuth_elevation(1.0, math.radians(35.0))
    u1, u2 = _voltages(SIX, RayleighSky(0.6), sun, 300, rng)
    always = _run(SunEstimator(SIX, _single(model_error="always")),
                  SIX, u1, u2)
    never = _run(SunEstimator(SIX, _single(model_error="never")),
                 SIX, u1, u2)
    assert np.mean(_nees(always, sun)) < 0.5 < 1.5 < np.mean(_nees(never, sun)) < 2.6
    err = [math.degrees(math.acos(min(1.0, abs(float(np.dot(e.direction, sun)))))) for e in always]
    ref = [math.degrees(math.acos(min(1.0, abs(float(np.dot(e.direction, sun)))))) for e in never]
    assert np.sqrt(np.mean(np.square(err))) < 1.1 * np.sqrt(np.mean(np.square(ref)))


def test_batch_and_single_cycles_take_the_same_decisions_through_the_switches(monkeypatch):
    from polsun_core import pipeline
    rng = np.random.default_rng(9)
    sun = g.from_azimuth_elevation(-2.0, math.radians(30.0))
    parts = [_voltages(SIX, sky, sun, 150, rng) for sky in (RayleighSky(0.6), BerrySky(0.6, 20.0),
                                                           RayleighSky(0.6))]
    u1 = np.concatenate([p[0] for p in parts])
    u2 = np.concatenate([p[1] for p in parts])
    config = _single(nuisance_window_cycles=30)
    single = SunEstimator(SIX, config)
    cycles = _run(single, SIX, u1, u2)
    monkeypatch.setattr(pipeline, "BATCH_CHUNK_ELEMENTS", 6 * 37)  # chunk borders inside the runs
    batch = SunEstimator(SIX, config)
    out = batch.estimate_batch(u1, u2, np.zeros(u1.shape, dtype=int))
    assert [e.status for e in cycles] == out.status.tolist()
    np.testing.assert_allclose(np.array([e.direction for e in cycles]), out.direction, atol=1e-9)
    np.testing.assert_allclose(np.array([e.covariance for e in cycles]), out.covariance, rtol=1e-7,
                               atol=1e-15)
    a, b = single.model_error_state(), batch.model_error_state()
    assert a.active == b.active
    assert (a.chi2_per_dof, a.degree_chi2_per_dof) == pytest.approx((b.chi2_per_dof, b.degree_chi2_per_dof),
                                                                    rel=1e-9)
    # it did switch: on in the Berry part, off before and after
    inflated = [np.trace(np.reshape(e.covariance, (3, 3))) for e in cycles]
    assert np.median(inflated[150:300]) > 10 * np.median(inflated[:150])


def test_the_degree_test_runs_every_few_cycles_in_auto_only():
    check = ModelErrorCheck("auto", 200, 1e-3)
    for k in range(3 * DEGREE_TEST_EVERY):
        assert check.degree_test_due == (k % DEGREE_TEST_EVERY == 0)
        check.observe(4.0, 4, math.nan, 0)
    np.testing.assert_array_equal(check.degree_tests_due(DEGREE_TEST_EVERY + 1),
                                  [True] + [False] * (DEGREE_TEST_EVERY - 1) + [True])
    assert not ModelErrorCheck("never", 200, 1e-3).degree_test_due
    assert ModelErrorCheck("always", 200, 1e-3).observe(1.0, 4, math.nan, 0)


def test_a_bad_mode_is_refused_naming_the_parameter():
    with pytest.raises(ValueError, match="model_error: must be one of"):
        EstimatorConfig(model_error="sometimes")
    with pytest.raises(ValueError, match="model_error_deg"):
        EstimatorConfig(model_error_deg=45.0)
    with pytest.raises(ValueError, match="nuisance_window_cycles"):
        EstimatorConfig(nuisance_window_cycles=0)


@pytest.mark.parametrize("window", [1, 3, 200, 100000])
def test_forgetting_sums_are_the_recursion(window):
    from polsun_core.model_error import forgetting_sums

    rng = np.random.default_rng(window)
    x = rng.exponential(2.0, 1000) * (rng.random(1000) < 0.9)
    forget = 1.0 - 1.0 / window
    expected, y = [], 3.5
    for v in x:
        y = forget * y + v
        expected.append(y)
    np.testing.assert_allclose(forgetting_sums(x, forget, 3.5), expected, rtol=1e-12, atol=0.0)
    assert forgetting_sums(np.zeros(0), forget, 1.0).size == 0
