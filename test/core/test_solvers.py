"""Solvers: noise-free recovery and agreement with an independent brute-force search."""

from __future__ import annotations

import numpy as np
import pytest

from polsun_core import geometry as g
from polsun_core import information as info
from polsun_core import solvers
from polsun_core.sky import BerrySky, RayleighSky, predicted_angles
from polsun_core.solvers import SOLVERS, e_vectors, solve


def _head(rng, n):
    az = rng.uniform(-np.pi, np.pi, n)
    el = rng.uniform(np.radians(20.0), np.radians(90.0), n)
    m = g.mount_matrix(az, el)
    return az, el, m[:, 0], m[:, 1]


def _angle(u, v):
    # atan2 form: arccos loses half the digits near 0.
    return float(np.arctan2(np.linalg.norm(np.cross(u, v)), abs(float(np.dot(u, v)))))


@pytest.mark.parametrize("name", sorted(SOLVERS))
def test_noise_free_recovery_for_random_heads(name):
    rng = np.random.default_rng(21)
    for n in range(3, 13):
        for _ in range(10):
            az, el, a, b = _head(rng, n)
            # Sun well above the XY plane: away from the seed's singular plane z_s = 0.
            sun = g.from_azimuth_elevation(rng.uniform(-np.pi, np.pi), rng.uniform(0.3, 1.4))
            phi = g.phi_from_sun(sun, az, el)
            s = solve(name, a, b, phi, np.full(n, 1.0))
            assert _angle(s, sun) < 1e-9, (n, name)


def test_unknown_solver_name_is_rejected():
    with pytest.raises(ValueError, match="solver"):
        solve("nope", np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(3), np.ones(3))


def _fibonacci_hemisphere(count):
    k = np.arange(count) + 0.5
    z = k / count
    lon = np.pi * (1 + 5**0.5) * k
    r = np.sqrt(1 - z * z)
    return np.stack((r * np.cos(lon), r * np.sin(lon), z), axis=1)


def _brute_force(cost, count=40000):
    """Grid over the hemisphere (costs are sign invariant), then shrinking pattern search;
    `cost` takes points (..., 3), the whole grid at once."""
    grid = _fibonacci_hemisphere(count)
    best = grid[np.argmin(cost(grid))]
    az, el = g.azimuth_elevation(best)
    az, el = float(az), float(el)
    step = 0.02
    value = float(cost(best))
    while step > 1e-11:
        moved = False
        for daz, de in ((step, 0), (-step, 0), (0, step), (0, -step)):
            p = g.from_azimuth_elevation(az + daz / max(np.cos(el), 1e-3), el + de)
            c = float(cost(p))
            if c < value:
                value, az, el, moved = c, az + daz / max(np.cos(el), 1e-3), el + de, True
        if not moved:
            step *= 0.5
    return g.from_azimuth_elevation(az, el)


def test_ml_and_eigen_match_brute_force_minimum():
    rng = np.random.default_rng(8)
    for n in (3, 5, 8):
        az, el, a, b = _head(rng, n)
        sun = g.from_azimuth_elevation(rng.uniform(-np.pi, np.pi), rng.uniform(0.3, 1.2))
        sigma = rng.uniform(0.005, 0.02, n)
        phi = g.wrap_half_turn(g.phi_from_sun(sun, az, el) + rng.normal(0, sigma))
        w = 1.0 / sigma**2

        def ml_cost(p):
            # g.phi_from_sun of each point: its sun in the sensor frames, M p, with M (n, 3, 3)
            s_a = np.einsum("nij,...j->...ni", g.mount_matrix(az, el), p)
            predicted = g.wrap_half_turn(np.arctan2(s_a[..., 1], s_a[..., 0]))
            r = (phi - predicted + np.pi / 2) % np.pi - np.pi / 2
            return np.sum(w * r * r, axis=-1)

        u = np.array([np.cos(x) * m[1] - np.sin(x) * m[0] for x, m in zip(phi, g.mount_matrix(az, el))])

        def tls_cost(p):
            return np.sum(w * (p @ u.T) ** 2, axis=-1)

        assert _angle(solve("ml", a, b, phi, w), _brute_force(ml_cost)) < 1e-7
        assert _angle(solve("eigen", a, b, phi, w), _brute_force(tls_cost)) < 1e-7


def test_solvers_broadcast_over_batches():
    rng = np.random.default_rng(9)
    az, el, a, b = _head(rng, 6)
    suns = g.from_azimuth_elevation(rng.uniform(-3, 3, 5), rng.uniform(0.3, 1.3, 5))
    phi = np.stack([g.phi_from_sun(s, az, el) + rng.normal(0, 0.01, 6) for s in suns])
    w = np.ones((5, 6))
    for name in SOLVERS:
        batch = solve(name, np.broadcast_to(a, (5, 6, 3)), np.broadcast_to(b, (5, 6, 3)), phi, w)
        for k in range(5):
            single = solve(name, a, b, phi[k], w[k])
            assert _angle(batch[k], single) < 1e-12


def test_e_vectors_match_geometry_eq12():
    az, el = np.array([0.2, 1.0]), np.array([0.5, 1.4])
    m = g.mount_matrix(az, el)
    np.testing.assert_allclose(e_vectors(m[:, 0], m[:, 1], [0.3, -1.2]), g.e_vector_head([0.3, -1.2], az, el))


def _berry_cycles(count, seed):
    """Random 3-5 sensor heads under a Berry sky (δ 15-30°), 2 mV-like angle noise, eq. 5-like
    weights: the cycles where φ turns fastest (sensors near the sun or a neutral point) and the
    fewest sensors hold the sun."""
    rng = np.random.default_rng(seed)
    cycles = []
    for _ in range(count):
        n = int(rng.integers(3, 6))
        a_az, a_el = rng.uniform(-np.pi, np.pi, n), rng.uniform(np.radians(30.0), np.radians(90.0), n)
        rows = g.mount_matrix(a_az, a_el)
        sky = BerrySky(1.0, float(rng.uniform(15.0, 30.0)))
        sun = g.from_azimuth_elevation(rng.uniform(-np.pi, np.pi), np.arcsin(rng.uniform(0.26, 1.0)))
        phi, degree = predicted_angles(sky, sun, rows[:, 0], rows[:, 1])
        sd = 0.003 / np.maximum(degree, 1e-3)
        cycles.append((sky, rows[:, 0], rows[:, 1], phi + rng.normal(0.0, sd), 1.0 / (sd * sd + 1e-4), sun))
    return cycles


def _model_gauss_newton(sky, a, b, phi, w, start, damped):
    """solvers.gauss_newton on the Berry model's residuals (ml_model's), with the number of
    linearisations it took."""
    calls = [0]

    def linearize(sub, s):
        calls[0] += 1
        out = info.model_residuals(sky, phi[None], a, b, s)
        return out.residual, out.jacobian, out.basis
    s = solvers.gauss_newton(np.array(start[None], dtype=float), w[None], linearize, damped)[0]
    return s, calls[0]


def _cost(sky, a, b, phi, w, s):
    """The weighted squared residuals at a sun s (3,), or at each of suns (k, 3)."""
    return np.sum(w * info.model_residuals(sky, phi, a, b, s).residual ** 2, axis=-1)


def test_damped_gauss_newton_converges_where_the_undamped_one_cycles():
    # Oracles: undamped Gauss-Newton on the same residuals, and the cost on a ring of points
    # around the solution (a minimum has no lower neighbour). Where the solution is one to use
    # (well conditioned, its residuals consistent) the undamped iteration ran out of steps in
    # some cycles, the damped one in none.
    stuck = {True: 0, False: 0}
    checked = 0
    limits = {dof: info.chi2_quantile(0.999, dof) for dof in range(1, 4)}  # 3-5 sensors
    for sky, a, b, phi, w, _ in _berry_cycles(1000, 31):
        start = solvers.ml(a, b, phi, w, solvers.eigen(e_vectors(a, b, phi), w))
        for damped in (True, False):
            s, calls = _model_gauss_newton(sky, a, b, phi, w, start, damped)
            res = info.model_residuals(sky, phi, a, b, s)
            cost = float(np.sum(w * res.residual**2))
            usable = (info.reciprocal_condition(info.fisher_information(res.jacobian, w)) >= 1e-3
                      and (w.size < 3 or cost < limits[w.size - 2]))
            stuck[damped] += usable and calls >= solvers.ML_MAX_ITERATIONS
            if not damped:
                continue
            assert cost <= _cost(sky, a, b, phi, w, start) * (1.0 + 1e-12)  # never uphill
            # (an inconsistent cycle's cost can be torn: a sensor's φ turns by π/2 across a
            # neutral point, and its solution sit at the edge)
            if usable and calls < solvers.ML_MAX_ITERATIONS:
                checked += 1
                basis = info.tangent_basis(s)
                t = np.linspace(0.0, 2.0 * np.pi, 12, endpoint=False)[:, None]
                ring = s + 1e-3 * (np.cos(t) * basis[:, 0] + np.sin(t) * basis[:, 1])
                lowest = np.min(_cost(sky, a, b, phi, w, ring / np.linalg.norm(ring, axis=1, keepdims=True)))
                assert lowest >= cost * (1 - 1e-9)
    assert stuck[False] >= 2 and stuck[True] == 0, stuck
    assert checked > 900


def test_damped_gauss_newton_takes_undamped_steps_where_it_converges_well():
    # Little noise and many sensors: quadratic convergence, no step rejected, the solution is
    # undamped Gauss-Newton's (to its stop, ML_STEP_TOLERANCE: the last steps, too small to
    # matter, may be extended).
    rng = np.random.default_rng(32)
    for _ in range(50):
        _, _, a, b = _head(rng, 8)
        sun = g.from_azimuth_elevation(rng.uniform(-np.pi, np.pi), rng.uniform(0.3, 1.4))
        phi = np.arctan2(b @ sun, a @ sun) + rng.normal(0.0, 1e-3, 8)
        w = np.full(8, 1e6)
        start = sun + rng.normal(0.0, 0.05, 3)
        start /= np.linalg.norm(start)
        np.testing.assert_allclose(solvers.ml_model(RayleighSky(), a, b, phi, w, start),
                                   solvers.ml(a, b, phi, w, start), rtol=0,
                                   atol=0.1 * solvers.ML_STEP_TOLERANCE)
