"""The window on a moving head (polsun_core.window): the rotation Jacobian of φ against finite
differences, the weights against J Σ Jᵀ, the fused covariance against a Monte Carlo of
correlated rotation errors drawn from the attitude's error model, and the IMU's absolute yaw
error left out."""
from __future__ import annotations

import itertools
import math

import numpy as np
import pytest

from polsun_core import geometry as g
from polsun_core import sensor_model as sm
from polsun_core import window
from polsun_core.attitude import Attitude, between, exact_attitude, relative_errors
from polsun_core.head import EstimateStatus, HeadGeometry
from polsun_core.kernels import Epoch, Measured
from polsun_core.pipeline import EstimatorConfig, SunEstimator
from polsun_core.sky import RayleighSky

HEAD = HeadGeometry.from_degrees(range(5), [0, 0, 90, 180, 270], [90, 60, 60, 60, 60])
SUN_ENU = g.from_azimuth_elevation(math.radians(30.0), math.radians(37.0))


def _phi(rows: np.ndarray, sun: np.ndarray) -> np.ndarray:
    """φ = atan2(b·s, a·s) of rows (n, 3, 3) (a, b, z) and a sun, as the solvers model it."""
    return np.arctan2(rows[:, 1] @ sun, rows[:, 0] @ sun)


def test_phi_rotation_jacobian_is_the_derivative_of_phi_under_a_rotation_of_the_frame():
    rng = np.random.default_rng(1)
    h = 1e-6
    for _ in range(50):
        rows = g.matrix_from_quaternion(rng.normal(size=4))[None]  # a sensor frame in the head
        sun = rng.normal(size=3)
        sun /= np.linalg.norm(sun)
        numeric = []
        for axis in np.eye(3):
            turned = [g.matrix_from_quaternion(g.quaternion_from_rotation_vector(sign * h * axis))
                      for sign in (1, -1)]
            # the true rows are exp([ε]×) a, exp([ε]×) b
            plus, minus = (_phi(np.einsum("ij,nkj->nki", r, rows), sun) for r in turned)
            numeric.append(float(g.wrap_half_turn(plus - minus)[0]) / (2.0 * h))
        z = tuple(rows[0, 2].tolist())
        jacobian = window.phi_rotation_jacobian(z, tuple(sun.tolist()))
        np.testing.assert_allclose(jacobian, numeric, rtol=1e-6, atol=1e-6)
        c = float(rows[0, 2] @ sun)
        assert np.linalg.norm(jacobian) == pytest.approx(1.0 / math.sqrt(1.0 - c * c), rel=1e-12)
        assert np.dot(jacobian, sun) == pytest.approx(0.0, abs=1e-12)  # a turn about the sun moves no φ


def test_rotation_weights_add_each_phis_share_of_the_rotation_variance():
    rng = np.random.default_rng(2)
    rows = HEAD.rows
    a, b, z = ([tuple(v) for v in rows[:, k].tolist()] for k in range(3))
    weight = rng.uniform(1e3, 1e5, HEAD.size).tolist()
    epoch = Epoch(a, b, z, [0.0] * HEAD.size, weight)
    m = rng.normal(size=(3, 3)) * 1e-3
    cov = tuple((m @ m.T).ravel().tolist())
    sun = tuple(SUN_ENU.tolist())
    none = relative_errors(exact_attitude((0, 0, 0, 1)), [])
    carried = window.Carried([epoch, epoch], [cov, (0.0,) * 9], none, True)
    turned, untouched = window.rotation_weights(carried, sun)
    assert untouched is epoch
    h = 1e-6
    for k in range(HEAD.size):
        # J by finite differences, J Σ Jᵀ by numpy: the variance each weight took in
        turned_rows = [rows[k:k + 1] @ g.matrix_from_quaternion(g.quaternion_from_rotation_vector(h * e)).T
                       for e in np.eye(3)]  # a' = R a of each row
        jac = [(float(_phi(r, SUN_ENU)[0]) - float(_phi(rows[k:k + 1], SUN_ENU)[0])) / h for r in turned_rows]
        extra = np.array(jac) @ np.reshape(cov, (3, 3)) @ np.array(jac)
        assert 1.0 / turned.weight[k] - 1.0 / weight[k] == pytest.approx(extra, rel=1e-4)


def _voltages(sun_head: np.ndarray, rng: np.random.Generator, sigma: float) -> tuple[list[float], ...]:
    """A single-scattering sky's (the model-error check takes it for one)."""
    phi = g.phi_from_sun(sun_head, HEAD.mount_azimuth, HEAD.mount_elevation)
    u1, u2 = sm.forward(phi, RayleighSky(0.6).polarization(sun_head, HEAD.rows[:, 2])[0], HEAD.unit_angle)
    return tuple((u + rng.normal(0.0, sigma, HEAD.size)).tolist() for u in (u1, u2))


CYCLES = 6
STEP_S = 0.2
MOTION = np.radians([0.08, 0.05, 0.12, 0.03, 0.1, 0.06])  # 1σ per axis of each lookup's own error
WALK = np.radians([0.2, 0.2, 0.3]) ** 2  # rad²/s, world x, y, z
DRIFT = np.radians([0.05, 0.05, 0.4]) ** 2  # rad²/s²


def _trial(rng: np.random.Generator, estimator: SunEstimator, claimed: bool) -> tuple[np.ndarray, np.ndarray]:
    """One window of CYCLES on a turning, rocking head whose reported attitudes carry errors
    drawn from the model attitude.py states: each lookup's own N(0, M_k), a random walk and a
    constant drift rate (world frame); the attitudes claim that model, or no error at all.
    The last estimate's error against the truth and its covariance."""
    estimator.reset()
    rate = rng.normal(0.0, DRIFT ** 0.5)
    walk = np.zeros(3)
    for k in range(CYCLES):
        t = k * STEP_S
        if k:
            walk = walk + rng.normal(0.0, (WALK * STEP_S) ** 0.5)
        motion = np.diag(np.full(3, MOTION[k] ** 2))
        delta = rng.normal(0.0, MOTION[k], 3) + walk + rate * t
        truth = g.quaternion_from_ypr(math.radians(40.0) * t, 0.1 * math.sin(3.0 * t),
                                      0.1 * math.cos(2.0 * t))
        # the truth is exp([δ]×) the report
        reported = g.quaternion_multiply(g.quaternion_from_rotation_vector(-delta), truth)
        attitude = Attitude(round(t * 1e9), tuple(reported.tolist()), (0.0, 0.0, 0.0),
                            tuple(motion.ravel()), tuple(motion.ravel()), 0.0, tuple(np.diag(WALK).ravel()),
                            tuple(np.diag(DRIFT).ravel()))
        if not claimed:
            attitude = exact_attitude(attitude.quaternion, attitude.stamp)
        sun_head = g.matrix_from_quaternion(truth).T @ SUN_ENU
        u1, u2 = _voltages(sun_head, rng, 0.0005)
        est = estimator.estimate(HEAD.sensor_ids, u1, u2, [0] * HEAD.size, attitude)
    assert est.status == EstimateStatus.OK and est.epochs_used == CYCLES
    return est.direction - sun_head, np.reshape(est.covariance, (3, 3))


def _mean_nees(claimed: bool, trials: int = 200) -> float:
    rng = np.random.default_rng(5)
    estimator = SunEstimator(HEAD, EstimatorConfig(voltage_noise_stddev=0.0005, window_cycles=CYCLES))
    nees = []
    for _ in range(trials):
        error, cov = _trial(rng, estimator, claimed)
        nees.append(error @ np.linalg.pinv(cov, hermitian=True) @ error)
    return float(np.mean(nees))


def test_the_fused_covariance_holds_correlated_rotation_errors():
    # 200 trials: the mean of a 2-dof NEES is known to ±0.14 (1σ)
    assert 1.6 < _mean_nees(claimed=True) < 2.45
    # the oracle can fail: the same errors unclaimed are far outside
    assert _mean_nees(claimed=False, trials=60) > 6.0


def test_weights_alone_understate_the_shared_rotation_errors(monkeypatch):
    # Without the correlations (each φ's own share only) the covariance is too small.
    monkeypatch.setattr(window.Window, "fisher", lambda self, solution, *args: solution.fisher)
    assert _mean_nees(claimed=True, trials=100) > 3.0


def test_the_imus_absolute_yaw_error_does_not_reach_the_window():
    """Two IMUs alike but for a constant yaw error (the IMU's world turned) give the same estimates."""
    rng = np.random.default_rng(7)
    turned = g.quaternion_from_ypr(math.radians(40.0), 0.0, 0.0)
    config = EstimatorConfig(voltage_noise_stddev=0.002, window_cycles=5)
    estimators = [SunEstimator(HEAD, config) for _ in range(2)]
    cov = tuple((np.eye(3) * 1e-6).ravel())
    for k in range(12):
        t = 0.02 * k
        truth = g.quaternion_from_ypr(math.radians(90.0) * t, 0.1 * math.sin(30.0 * t), 0.05)
        u1, u2 = _voltages(g.matrix_from_quaternion(truth).T @ SUN_ENU, rng, 0.002)
        out = []
        for estimator, world in zip(estimators, (np.array([0.0, 0.0, 0.0, 1.0]), turned)):
            q = tuple(g.quaternion_multiply(world, truth).tolist())
            attitude = Attitude(round(t * 1e9), q, (0.0, 0.0, 0.0), cov, cov, 0.0, cov, cov)
            out.append(estimator.estimate(HEAD.sensor_ids, u1, u2, [0] * HEAD.size, attitude))
        assert out[0].epochs_used == min(k + 1, 5)
        np.testing.assert_allclose(out[0].direction, out[1].direction, atol=1e-9)
        np.testing.assert_allclose(out[0].covariance, out[1].covariance, rtol=1e-7, atol=1e-18)


def test_a_jerky_drive_counts_old_epochs_less():
    """The older an epoch, the more of the drift its rotation carries and the less it weighs."""
    held = window.Window([tuple(map(tuple, r)) for r in HEAD.rows.tolist()], 4)
    walk = tuple((np.eye(3) * math.radians(0.5) ** 2).ravel())
    zero = (0.0,) * 9
    weights = np.full(HEAD.size, 1e5)
    n = HEAD.size
    measured = Measured([0.1] * n, [0.003] * n, [0.5] * n, [0] * n, weights.tolist(), [(1.0, 0.0, 0.0)] * n)
    def level(stamp: int) -> Attitude:
        return Attitude(stamp, (0.0, 0.0, 0.0, 1.0), (0.0, 0.0, 0.0), zero, zero, 0.0, walk, zero)

    for k in range(4):
        held.push(level(k * 100_000_000), measured)
    now = level(400_000_000)
    carried = held.carried(now)
    assert carried.uncertain
    epochs = window.rotation_weights(carried, tuple(SUN_ENU.tolist()))
    totals = [sum(e.weight) for e in epochs]  # newest first
    assert all(a > b for a, b in itertools.pairwise(totals))
    assert totals[0] < HEAD.size * 1e5
    # their rotations' errors are `between`'s
    for k, cov in zip(reversed(range(4)), carried.covariances):
        np.testing.assert_allclose(cov, between(now, level(k * 100_000_000)).covariance, rtol=1e-12)
