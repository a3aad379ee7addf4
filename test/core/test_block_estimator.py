"""The sun from a camera's blocks (polsun_core.block_estimator) and the batch outlier rejection
behind it (kernels.solve_rejecting): against the one-at-a-time rejection, against the ML of the
known inliers, and the estimate against the simulated camera's truth within its covariance."""
from __future__ import annotations

import math

import numpy as np
import pytest

from polsun_core import information as info
from polsun_core.block_estimator import BlockEstimator
from polsun_core.camera import CameraConfig, CameraHead
from polsun_core.camera_sim import CameraSimConfig, CameraSimulator
from polsun_core.geometry import wrap_half_turn
from polsun_core.head import EstimateStatus
from polsun_core.kernels import Chi2Limits, chi2_limit, solve_arrays, solve_rejecting
from polsun_core.lens import Intrinsics, meridional_rows
from polsun_core.pipeline import EstimatorConfig
from polsun_core.solvers import solve

SMALL = Intrinsics.ideal_fisheye(640, 512, 185.0)
SIGNIFICANCE = 1e-3


def views(rng: np.random.Generator, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Rows a, b of `count` views spread over the upper hemisphere, as a camera's blocks."""
    z = rng.normal(size=(count, 3))
    z[:, 2] = np.abs(z[:, 2]) + 0.3
    return meridional_rows(z / np.linalg.norm(z, axis=-1, keepdims=True))


def measured(rng: np.random.Generator, a: np.ndarray, b: np.ndarray, sun: np.ndarray, sigma: float
             ) -> np.ndarray:
    """Single-scattering φ of the rows for `sun` with Gaussian noise."""
    return wrap_half_turn(info.predict(a, b, sun)[0] + sigma * rng.normal(size=a.shape[0]))


def gross(rng: np.random.Generator, phi: np.ndarray, index: np.ndarray, sigma: float) -> np.ndarray:
    """φ at `index` moved by 30σ to 90° either way: outliers no noise makes."""
    out = phi.copy()
    shift = rng.uniform(30.0 * sigma, 0.5 * math.pi, index.size) * rng.choice([-1.0, 1.0], index.size)
    out[index] = wrap_half_turn(phi[index] + shift)
    return out


SUN = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])


@pytest.mark.parametrize("seed", range(6))
def test_batch_rejection_gives_the_one_at_a_time_answer_on_a_small_cycle(seed):
    rng = np.random.default_rng(seed)
    a, b = views(rng, 24)
    sigma = math.radians(1.0)
    bad = rng.choice(24, 3, replace=False)
    phi = gross(rng, measured(rng, a, b, SUN, sigma), bad, sigma)
    weight = np.full(24, 1.0 / sigma**2)
    one = solve_arrays("ml", a, b, phi[None], weight[None], Chi2Limits(SIGNIFICANCE))
    many = solve_rejecting("ml", a, b, phi, weight, SIGNIFICANCE)
    np.testing.assert_array_equal(many.outlier, one.outlier)
    assert set(np.flatnonzero(many.outlier[0])) == set(bad.tolist())
    np.testing.assert_allclose(many.direction, one.direction, atol=1e-12)
    np.testing.assert_allclose(many.fisher, one.fisher, rtol=1e-9)
    np.testing.assert_allclose(many.chi2, one.chi2, rtol=1e-9)
    assert many.used[0] == one.used[0] == 21


def test_batch_rejection_drops_a_cloud_of_blocks_and_no_other():
    rng = np.random.default_rng(7)
    count = 6000
    a, b = views(rng, count)
    sigma = math.radians(0.3)
    bad = rng.choice(count, 450, replace=False)
    phi = gross(rng, measured(rng, a, b, SUN, sigma), bad, sigma)
    weight = np.full(count, 1.0 / sigma**2)
    out = solve_rejecting("ml", a, b, phi, weight, SIGNIFICANCE)
    assert set(np.flatnonzero(out.outlier[0])) == set(bad.tolist())
    # the oracle: the ML of exactly the inliers
    inliers = np.where(out.outlier[0], 0.0, weight)
    np.testing.assert_allclose(out.direction[0], solve("ml", a, b, phi[None], inliers[None])[0], atol=1e-12)
    assert out.used[0] == count - 450
    assert out.chi2[0] < chi2_limit(SIGNIFICANCE, count - 452)


def test_noise_alone_loses_nothing():
    rng = np.random.default_rng(11)
    a, b = views(rng, 3000)
    sigma = math.radians(0.5)
    out = solve_rejecting("ml", a, b, measured(rng, a, b, SUN, sigma), np.full(3000, 1.0 / sigma**2),
                          SIGNIFICANCE)
    assert not out.outlier.any() and out.used[0] == 3000


def test_the_chi2_limit_is_the_quantile():
    for dof in (2, 50, 100, 101, 400, 5000):
        assert chi2_limit(SIGNIFICANCE, dof) == pytest.approx(info.chi2_quantile(1.0 - SIGNIFICANCE, dof),
                                                              rel=1e-3)
    assert chi2_limit(SIGNIFICANCE, 1) == math.inf


def frames(sky: str, count: int, block_size: int = 4):
    """(frame, measurement) of `count` frames of the small fisheye camera, suns at 20–70°: blocks
    of 4 superpixels, 2.3° on its sky (a block far wider averages a curved field over itself,
    which the model at its centre does not, and the sky fit's δ takes that up)."""
    head = CameraHead(CameraConfig(block_size=block_size, saturation_dn=4095.0))
    for k in range(count):
        config = CameraSimConfig(sky_model=sky, sim_start_time="2018-06-20T23:30:00", seed=k)
        frame = CameraSimulator(config, SMALL).render((k % 6) * 2700.0)  # every 45 min of a morning
        yield frame, head.measure(frame.image, frame.encoding, SMALL)


def estimate(estimator: BlockEstimator, m):
    return estimator.estimate(m.phi, m.phi_stddev, m.degree, m.degree_stddev, m.ok, m.a, m.b)


@pytest.mark.parametrize(("sky", "fit"), [("rayleigh", ""), ("berry", "berry")])
def test_the_estimate_is_the_truth_within_its_covariance(sky, fit):
    """Mean NEES over 24 frames of χ²(2) has a 1σ of 2/√24 = 0.41: 2 ± 3σ."""
    estimator = BlockEstimator(EstimatorConfig(fit_sky_model=fit))
    nees = []
    for frame, m in frames(sky, 24):
        e = estimate(estimator, m)
        assert e.status == EstimateStatus.OK
        assert float(e.direction @ frame.sun_camera) > 0.999  # the right sign
        nees.append(float(info.nees_from_covariance(e.direction, frame.sun_camera, e.covariance)))
    assert 0.8 < np.mean(nees) < 3.2, nees


def test_single_scattering_on_a_berry_sky_turns_its_model_error_on():
    estimator = BlockEstimator(EstimatorConfig(fit_sky_model=""))
    for truth, m in frames("berry", 2):
        e = estimate(estimator, m)
        frame = truth
    state = estimator.model_error_state()
    assert state is not None and state.active and estimator.sky_state() is None
    # its covariance then covers the model's error
    assert float(info.nees_from_covariance(e.direction, frame.sun_camera, e.covariance)) < 20.0


def test_the_estimate_lists_the_blocks_that_are_measurements():
    _, m = next(frames("rayleigh", 1))
    phi = m.phi.copy()
    ok = np.flatnonzero(m.ok)
    phi[ok[:5]] = wrap_half_turn(phi[ok[:5]] + 1.0)  # five blocks an obstacle spoils
    e = BlockEstimator().estimate(phi, m.phi_stddev, m.degree, m.degree_stddev, m.ok, m.a, m.b)
    assert [s.sensor_id for s in e.measurements] == ok.tolist()
    outliers = [s.sensor_id for s in e.measurements if s.reason == "outlier"]
    assert outliers == ok[:5].tolist()
    assert e.sensors_used == e.measurements_used == ok.size - 5
    np.testing.assert_allclose(e.covariance.reshape(3, 3) @ e.direction, 0.0, atol=1e-15)


def test_a_frame_without_a_usable_block_is_insufficient():
    _, m = next(frames("rayleigh", 1))
    for fit in ("", "berry"):
        e = BlockEstimator(EstimatorConfig(fit_sky_model=fit)).estimate(
            m.phi, m.phi_stddev, m.degree, m.degree_stddev, np.zeros(m.ok.shape, dtype=bool), m.a, m.b)
        assert e.status == EstimateStatus.INSUFFICIENT and e.measurements == ()
        assert np.all(np.isnan(e.direction)) and e.measurements_used == 0


def test_inputs_are_checked_by_name():
    _, m = next(frames("rayleigh", 1))
    with pytest.raises(ValueError, match=r"^phi_stddev"):
        BlockEstimator().estimate(m.phi, m.phi_stddev[:-1], m.degree, m.degree_stddev, m.ok, m.a, m.b)
    with pytest.raises(ValueError, match=r"^a:"):
        BlockEstimator().estimate(m.phi, m.phi_stddev, m.degree, m.degree_stddev, m.ok, m.a[:, :2], m.b)
