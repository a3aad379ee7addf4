"""Fast kernel (polsun_core.fast_cycle) == numpy array kernel, over random cycles.

The array kernel (`SunEstimator(..., kernel="arrays")`, the code behind `estimate_batch`) is
the oracle: random heads of 3-12 sensors, random suns, noise, missing/bad channels, low degree,
outliers, all three solvers, multi-epoch windows with orientations (quaternions, and attitudes
whose errors reweight the older epochs and enter the covariance).  Also: the chunked batch
path equals one pass.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from polsun_core import fast_cycle as fc
from polsun_core import geometry as g
from polsun_core import pipeline
from polsun_core import sensor_model as sm
from polsun_core.attitude import Attitude
from polsun_core.estimate import SensorOrder
from polsun_core.head import ChannelStatus, EstimateStatus, HeadGeometry
from polsun_core.pipeline import FAST_PATH_MAX_MEASUREMENTS, EstimatorConfig, SunEstimator

SINGLE = EstimatorConfig(fit_sky_model="")
"""The single-scattering estimator, whose kernels this module compares."""
TOL = 1e-9


def _random_head(rng: np.random.Generator) -> HeadGeometry:
    n = int(rng.integers(3, 13))
    return HeadGeometry.from_degrees(list(rng.permutation(100)[:n]), rng.uniform(-180, 180, n),
                                     rng.uniform(5, 90, n), rng.uniform(15, 75, n))


def _random_config(rng: np.random.Generator, solver: str, n: int) -> EstimatorConfig:
    axis = (0.0, 0.0, 1.0) if rng.random() < 0.5 else tuple(rng.normal(size=3))
    noise = float(rng.uniform(0.001, 0.01)) if rng.random() < 0.7 else tuple(rng.uniform(0.001, 0.01, n))
    return EstimatorConfig(fit_sky_model="", solver=solver,
                           min_degree_of_polarization=float(rng.uniform(0.0, 0.1)),
                           voltage_noise_stddev=noise, window_cycles=int(rng.integers(1, 4)),
                           hemisphere_prior_axis=axis, degeneracy_threshold=float(10 ** rng.uniform(-4, -2)),
                           chi2_significance=float(10 ** rng.uniform(-3, -1)),
                           max_sign_error_probability=float(10 ** rng.uniform(-6, -1)),
                           model_error=str(rng.choice(["auto", "never", "always"])),
                           nuisance_window_cycles=int(rng.integers(5, 300)))


def _random_covariance(rng: np.random.Generator, scale: float) -> tuple[float, ...]:
    m = rng.normal(size=(3, 3)) * scale
    return tuple((m @ m.T).ravel().tolist())


def _cycles(rng: np.random.Generator, head: HeadGeometry, config: EstimatorConfig, count: int,
            errors: np.random.Generator | None = None):
    """Sequences of (ids, u1, u2, status, attitude) with a slowly moving sun and head; the
    attitude a quaternion, or with `errors` (their own stream) half the time an Attitude with
    an error (interpolation, drift) of its own."""
    n = head.size
    sun_enu = g.from_azimuth_elevation(rng.uniform(-np.pi, np.pi), rng.uniform(-0.2, 1.5))
    ypr = rng.uniform(-np.pi, np.pi, 3) * (1.0, 0.1, 0.1)
    with_attitude = rng.random() < 0.6
    with_error = errors is not None and errors.random() < 0.5
    if errors is not None:
        walk, drift = _random_covariance(errors, 0.003), _random_covariance(errors, 0.003)
    sigma = np.broadcast_to(np.asarray(config.voltage_noise_stddev), (n,))
    for k in range(count):
        ypr = ypr + rng.normal(0, 0.05, 3) * (3.0, 1.0, 1.0)
        r = g.rotation_from_ypr(*ypr)
        sun = r.T @ sun_enu if with_attitude else sun_enu
        phi = g.phi_from_sun(sun, head.mount_azimuth, head.mount_elevation)
        degree = np.where(rng.random(n) < 0.1, rng.uniform(0.0, 0.08, n), rng.uniform(0.05, 0.8, n))
        phi = phi + np.where(rng.random(n) < 0.08, rng.uniform(-0.6, 0.6, n), 0.0)  # outliers
        u1, u2 = sm.forward(phi, degree, head.unit_angle)
        u1 = u1 + rng.normal(0, sigma)
        u2 = u2 + rng.normal(0, sigma)
        u1[rng.random(n) < 0.03] = np.nan
        u2[rng.random(n) < 0.03] = rng.choice([2.0, -2.5, 1e3])
        status = np.where(rng.random(n) < 0.08, rng.integers(1, 8, n), 0)
        ids = list(head.sensor_ids)
        keep = rng.random(n) > 0.05
        order = rng.permutation(n)
        ids = [ids[i] for i in order if keep[i]] + ([1000] if rng.random() < 0.1 else [])
        pick = [i for i in order if keep[i]]
        extra = [0.1] if len(ids) > len(pick) else []
        q = g.quaternion_from_matrix(r).tolist() if with_attitude else None
        if q is not None and errors is not None and with_error:
            motion = _random_covariance(errors, 0.002)
            q = Attitude(20_000_000 * k, tuple(q), (0.0, 0.0, 0.0), motion, motion, 0.0, walk, drift)
        yield (ids, u1[pick].tolist() + extra, u2[pick].tolist() + extra,
               status[pick].tolist() + [0] * len(extra), q)


def _assert_same(fast, ref, where: str) -> None:
    assert fast.status == ref.status, where
    # A DEGENERATE cycle's solution is ill-conditioned by definition: rounding grows ~1/rcond.
    tol = TOL / ref.reciprocal_condition if ref.status == EstimateStatus.DEGENERATE else TOL
    assert [(m.sensor_id, m.used, m.reason) for m in fast.measurements] == \
        [(m.sensor_id, m.used, m.reason) for m in ref.measurements], where
    for name in ("sensors_used", "measurements_used", "epochs_used", "sensors_ignored", "solver"):
        assert getattr(fast, name) == getattr(ref, name), (where, name)
    for name in ("phi", "phi_stddev", "degree", "e_vector"):
        np.testing.assert_allclose([getattr(m, name) for m in fast.measurements],
                                   [getattr(m, name) for m in ref.measurements],
                                   rtol=TOL, atol=TOL, equal_nan=True, err_msg=f"{where} {name}")
    np.testing.assert_allclose(fast.direction, ref.direction, rtol=0, atol=tol, equal_nan=True,
                               err_msg=f"{where} direction")
    if ref.status != EstimateStatus.INSUFFICIENT:  # with < 2 measurements F and its condition are arbitrary
        np.testing.assert_allclose(fast.reciprocal_condition, ref.reciprocal_condition, rtol=tol, atol=TOL,
                                   err_msg=f"{where} reciprocal_condition")
    if ref.status == EstimateStatus.DEGENERATE:
        return  # its covariance (~1/lambda_min) amplifies rounding further still
    # The covariance scales with 1/lambda_min(F): relative to its largest entry.
    scale = np.nanmax(np.abs(np.where(np.isinf(ref.covariance), np.nan, ref.covariance)), initial=0.0)
    np.testing.assert_allclose(fast.covariance, ref.covariance, rtol=TOL, atol=TOL * scale, equal_nan=True,
                               err_msg=f"{where} covariance")
    for name in ("azimuth", "elevation", "azimuth_stddev", "elevation_stddev", "chi2"):
        np.testing.assert_allclose(getattr(fast, name), getattr(ref, name), rtol=TOL, atol=TOL,
                                   equal_nan=True, err_msg=f"{where} {name}")


@pytest.mark.parametrize("solver", ["ml", "eigen", "seed_lsq"])
def test_fast_path_equals_array_path_on_random_cycles(solver):
    rng = np.random.default_rng({"ml": 1, "eigen": 2, "seed_lsq": 3}[solver])
    errors = np.random.default_rng(11)
    seen = set()
    cycles = 0
    for trial in range(120):
        head = _random_head(rng)
        config = _random_config(rng, solver, head.size)
        fast, ref = SunEstimator(head, config, "fast"), SunEstimator(head, config, "arrays")
        for k, (ids, u1, u2, status, q) in enumerate(_cycles(rng, head, config, 8, errors)):
            est = fast.estimate(ids, u1, u2, status, q)
            _assert_same(est, ref.estimate(ids, u1, u2, status, q), f"trial {trial} cycle {k}")
            seen.add(est.status)
            cycles += 1
    assert cycles >= 900
    assert {EstimateStatus.OK, EstimateStatus.INSUFFICIENT, EstimateStatus.DEGENERATE} <= seen


def test_sign_and_window_states_agree_through_ambiguous_and_rotating_sequences():
    # Sun near the head's horizon: AMBIGUOUS until continuity takes over; the window fuses epochs.
    head = HeadGeometry.from_degrees([1, 2, 3], [0, 0, 120], [90, 45, 45])
    config = EstimatorConfig(fit_sky_model="", window_cycles=3)
    fast, ref = SunEstimator(head, config, "fast"), SunEstimator(head, config, "arrays")
    rng = np.random.default_rng(5)
    seen = set()
    for k in range(60):
        r = g.rotation_from_ypr(math.radians(-3.0 * k), 0.02 * math.sin(k), 0.0)
        if k == 30:
            fast.reset()
            ref.reset()
        sun = r.T @ g.from_azimuth_elevation(1.0, math.radians(1.0 + 8.0 * math.sin(0.2 * (k % 30))))
        phi = g.phi_from_sun(sun, head.mount_azimuth, head.mount_elevation)
        u1, u2 = sm.forward(phi, 0.5, head.unit_angle)
        u1, u2 = (u1 + rng.normal(0, 0.005, 3)).tolist(), (u2 + rng.normal(0, 0.005, 3)).tolist()
        q = None if k % 17 == 16 else g.quaternion_from_matrix(r).tolist()
        est = fast.estimate([1, 2, 3], u1, u2, [0, 0, 0], q)
        _assert_same(est, ref.estimate([1, 2, 3], u1, u2, [0, 0, 0], q), f"cycle {k}")
        seen.add(est.status)
    assert EstimateStatus.AMBIGUOUS in seen and EstimateStatus.OK in seen


def test_large_windows_use_the_array_path_with_the_same_state():
    head = HeadGeometry.from_degrees(range(64), np.linspace(0, 360, 64, endpoint=False), np.full(64, 45.0))
    config = EstimatorConfig(fit_sky_model="", window_cycles=6)
    est = SunEstimator(head, config)
    sun = g.from_azimuth_elevation(0.3, 0.8)
    phi = g.phi_from_sun(sun, head.mount_azimuth, head.mount_elevation)
    u1, u2 = sm.forward(phi, 0.5, head.unit_angle)
    q = [0.0, 0.0, 0.0, 1.0]
    for k in range(6):
        result = est.estimate(list(range(64)), u1.tolist(), u2.tolist(), [0] * 64, q)
        assert result.epochs_used == k + 1
        assert result.measurements_used == 64 * (k + 1)
    assert FAST_PATH_MAX_MEASUREMENTS < 64 * 6
    assert result.status == EstimateStatus.OK and float(np.dot(result.direction, sun)) > 1.0 - 1e-12


def test_bad_orientation_is_rejected_by_both_paths():
    head = HeadGeometry.from_degrees([1, 2, 3], [0, 0, 120], [90, 45, 45])
    for kernel in ("fast", "arrays"):
        with pytest.raises(ValueError, match=r"^orientation: "):
            SunEstimator(head, SINGLE, kernel).estimate([1, 2, 3], [0.1] * 3, [0.1] * 3, [0] * 3,
                                                       [0.0, 0.0, 0.0, 0.0])


def test_batch_chunks_equal_one_pass_including_the_sign_state(monkeypatch):
    # Low suns around the head's horizon: AMBIGUOUS cycles and continuity across chunk borders.
    head = HeadGeometry.from_degrees([1, 2, 3, 4], [0, 0, 120, 240], [90, 45, 45, 45])
    rng = np.random.default_rng(6)
    count = 500
    suns = g.from_azimuth_elevation(np.cumsum(rng.normal(0, 0.05, count)),
                                    np.radians(3.0 * np.sin(np.arange(count) / 15.0)))
    phi = np.stack([g.phi_from_sun(s, head.mount_azimuth, head.mount_elevation) for s in suns])
    u1, u2 = sm.forward(phi, 0.4, head.unit_angle)
    u1 = u1 + rng.normal(0, 0.005, u1.shape)
    u2 = u2 + rng.normal(0, 0.005, u2.shape)
    status = np.zeros(u1.shape, dtype=int)
    config = EstimatorConfig(fit_sky_model="")
    whole = SunEstimator(head, config)
    one = whole.estimate_batch(u1, u2, status)
    monkeypatch.setattr(pipeline, "BATCH_CHUNK_ELEMENTS", 4 * 7)
    chunked = SunEstimator(head, config)
    parts = chunked.estimate_batch(u1, u2, status)
    assert EstimateStatus.AMBIGUOUS in one.status and EstimateStatus.OK in one.status
    for name in one.__dataclass_fields__:
        if not isinstance(getattr(one, name), np.ndarray):
            assert getattr(parts, name) == getattr(one, name), name
        elif getattr(one, name).dtype.kind == "f":  # BLAS rounding depends on the matrix size
            np.testing.assert_allclose(getattr(parts, name), getattr(one, name), rtol=1e-12, atol=1e-12,
                                       equal_nan=True, err_msg=name)
        else:
            np.testing.assert_array_equal(getattr(parts, name), getattr(one, name), err_msg=name)
    np.testing.assert_allclose(chunked._signs.last, whole._signs.last, rtol=0, atol=1e-12)
    assert chunked._signs.log_odds == pytest.approx(whole._signs.log_odds, rel=1e-9)


def test_batch_cycle_k_equals_estimate_cycle_by_cycle():
    # Ragged input as from messages (any order, missing and unknown sensors), one block through
    # SensorOrder.batch + estimate_batch, and cycle by cycle through estimate (no orientation).
    rng = np.random.default_rng(8)
    compared, seen = 0, set()
    for trial in range(40):
        head = _random_head(rng)
        solver = ("ml", "eigen", "seed_lsq")[trial % 3]
        config = _random_config(rng, solver, head.size)
        cycles = [(ids, u1, u2, status) for ids, u1, u2, status, _ in _cycles(rng, head, config, 25)]
        u1, u2, status, ignored = SensorOrder(head.sensor_ids).batch(cycles)
        batch = SunEstimator(head, config).estimate_batch(u1, u2, status, ignored)
        scalar = SunEstimator(head, config)
        assert len(batch) == len(cycles)
        for k, cycle in enumerate(cycles):
            est = scalar.estimate(*cycle)
            _assert_same(batch.cycle(k), est, f"trial {trial} cycle {k}")
            unknown = sum(i not in head.sensor_ids for i in cycle[0])
            assert batch.cycle(k).sensors_ignored == unknown
            seen.add(est.status)
            compared += 1
    assert compared == 1000
    assert {EstimateStatus.OK, EstimateStatus.INSUFFICIENT, EstimateStatus.DEGENERATE} <= seen


def test_sensor_order_maps_ragged_input_to_the_geometry():
    order = SensorOrder((7, 3, 5))
    v1, v2, codes, ignored = order.cycle([5, 9, 7], [0.5, 0.9, 0.7], [-0.5, -0.9, -0.7], [2, 0, 0])
    assert v1[0] == 0.7 and math.isnan(v1[1]) and v1[2] == 0.5
    assert v2[0] == -0.7 and math.isnan(v2[1]) and v2[2] == -0.5
    assert codes == [0, ChannelStatus.MISSING, 2] and ignored == 1
    u1, u2, status, ignored_n = order.batch([([3], [0.3], [0.1], [0]),
                                             ([1, 2], [0.0, 0.0], [0.0, 0.0], [0, 0])])
    np.testing.assert_array_equal(u1, [[np.nan, 0.3, np.nan], [np.nan] * 3])
    np.testing.assert_array_equal(status, [[1, 0, 1], [1, 1, 1]])
    assert ignored_n.tolist() == [0, 2] and u2[0, 1] == 0.1
    assert order.batch([])[0].shape == (0, 3)
    with pytest.raises(ValueError, match=r"^sensor_ids: .*equal lengths"):
        order.cycle([7, 3], [0.1], [0.1, 0.2], [0, 0])


def test_the_state_rotations_equal_numpy():
    # The estimator's state turns quaternions into matrices and rotates the window and the last
    # good estimate with fast_cycle's plain-float helpers, for both kernels: numpy is the oracle.
    rng = np.random.default_rng(9)
    for _ in range(200):
        q = rng.normal(size=4) * 10.0 ** rng.uniform(-3, 3)
        v = tuple(rng.normal(size=3).tolist())
        r = fc.matrix_from_quaternion(q.tolist())
        np.testing.assert_allclose(r, g.matrix_from_quaternion(q), rtol=0, atol=1e-14)
        np.testing.assert_allclose(fc.rotate(r, v), np.asarray(r) @ v, rtol=0, atol=1e-14)
        np.testing.assert_allclose(fc.rotate_transposed(r, v), np.asarray(r).T @ v, rtol=0, atol=1e-14)
    for bad in ([0.0] * 4, [math.nan, 0.0, 0.0, 1.0], [math.inf, 0.0, 0.0, 1.0]):
        with pytest.raises(ValueError, match=r"^orientation: "):
            g.matrix_from_quaternion(bad)
        with pytest.raises(ValueError, match=r"^orientation: "):
            fc.matrix_from_quaternion(bad)


@pytest.mark.parametrize("decisive", [True, False])
def test_vectorised_batch_signs_equal_the_rule_applied_in_order(decisive):
    # Random walks of s, some cycles not candidates, covariances from a tangent basis and a
    # Fisher information: all decisive (|elevation| / 1σ large, no contradicting continuity)
    # takes _batch_signs' vectorised form; otherwise its loop.  The oracle is `_sign` applied
    # cycle by cycle on a second estimator.
    rng = np.random.default_rng(10 + decisive)
    head = HeadGeometry.from_degrees([1, 2, 3], [0, 0, 120], [90, 45, 45])
    checked, flagged = 0, 0
    for _ in range(50):
        count = 60
        el = np.cumsum(rng.normal(0, 0.04, count)) + rng.uniform(-0.3, 0.3)
        if decisive:  # the sun stays on one side, far from the prior's horizon
            el = np.abs(el) + 0.2
        steps = np.where(rng.random(count) < 0.1, rng.uniform(-np.pi, np.pi, count),
                         rng.normal(0, 0.1, count))
        s = g.from_azimuth_elevation(np.cumsum(steps), el)
        s *= np.where(rng.random(count) < 0.5, -1.0, 1.0)[:, None]
        e0 = np.cross(s, [0.0, 0.0, 1.0])
        e0 /= np.linalg.norm(e0, axis=1)[:, None]
        basis = np.stack([e0, np.cross(s, e0)], axis=-1)
        scale = 10.0 ** (rng.uniform(4, 6, count) if decisive else rng.uniform(1, 5, count))
        f01 = rng.uniform(-0.3, 0.3, count) * scale
        fisher = np.stack([np.stack([scale, f01], -1), np.stack([f01, scale * 1.3], -1)], axis=-2)
        candidate = rng.random(count) < 0.9
        batch, scalar = SunEstimator(head, SINGLE), SunEstimator(head, SINGLE)
        if rng.random() < 0.5:  # a chain from earlier cycles
            odds = float(rng.uniform(0, 30))
            for est in (batch, scalar):
                est._signs.last, est._signs.log_odds = tuple(s[0].tolist()), odds
        sign, flags = batch._batch_signs(s, basis, fisher, candidate)
        for k in range(count):
            if candidate[k]:
                b = basis[k].T.tolist()
                rule, amb = scalar._sign(s[k].tolist(), (b[0], b[1]),
                                         (fisher[k, 0, 0], fisher[k, 0, 1], fisher[k, 1, 1]), None, 1, None)
            else:
                rule, amb = (-1.0 if s[k, 2] < 0.0 else 1.0), False
            assert sign[k] == rule and flags[k] == amb, k
            checked += 1
        assert batch._signs.log_odds == pytest.approx(scalar._signs.log_odds, rel=1e-9, abs=1e-12)
        np.testing.assert_allclose(batch._signs.last, scalar._signs.last, rtol=0, atol=1e-15)
        flagged += bool(np.any(flags))
    assert checked == 3000
    assert flagged == 0 if decisive else flagged > 10


def test_fast_path_equals_array_path_with_a_calibration():
    """A calibrated head (polsun_core.calibrated_head) through both kernels: the same numbers."""
    from polsun_core import calibration as cal
    from polsun_core.calibrated_head import CalibratedEstimator
    from polsun_core.calibration_parameters import from_parameters, to_parameters

    rng = np.random.default_rng(4)
    cycles = 0
    for trial in range(40):
        head = _random_head(rng)
        config = dataclasses.replace(_random_config(rng, "ml", head.size), window_cycles=1)
        errors = cal.draw_errors(rng, head.size, mount_stddev=0.01, roll_stddev=0.01,
                                 polarizer_offset_stddev=0.02, unit_angle_stddev=0.01,
                                 gain_stddev=0.02, offset_stddev=0.005)
        p = head.size * len(cal.KINDS)
        root = rng.normal(size=(p, p)) * 1e-3
        calibration = from_parameters(to_parameters(head, errors, root @ root.T), head.sensor_ids)
        fast = CalibratedEstimator(calibration, config, "fast")
        ref = CalibratedEstimator(calibration, config, "arrays")
        for k, (ids, u1, u2, status, q) in enumerate(_cycles(rng, head, config, 6)):
            _assert_same(fast.estimate(ids, u1, u2, status, q), ref.estimate(ids, u1, u2, status, q),
                         f"trial {trial} cycle {k}")
            cycles += 1
    assert cycles >= 200
