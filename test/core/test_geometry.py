"""Mount geometry (seed eqs. 10-12), angles, rotations, quaternions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from polsun_core import geometry as g


def test_mount_matrix_is_rotation_and_broadcasts():
    rng = np.random.default_rng(1)
    az, el = rng.uniform(-np.pi, np.pi, 7), rng.uniform(-np.pi / 2, np.pi / 2, 7)
    m = g.mount_matrix(az, el)
    assert m.shape == (7, 3, 3)
    np.testing.assert_allclose(m @ np.swapaxes(m, 1, 2), np.broadcast_to(np.eye(3), (7, 3, 3)), atol=1e-15)
    np.testing.assert_allclose(np.linalg.det(m), 1.0, atol=1e-15)
    np.testing.assert_allclose(m[:, 2], g.view_direction(az, el), atol=1e-15)


def test_mount_matrix_is_seed_rotation_sequence():
    # Seed: rotate P about z by lambda, then about the new y by (90 deg - theta).
    lam, th = 0.4, 1.1
    rz = np.array([[math.cos(lam), math.sin(lam), 0], [-math.sin(lam), math.cos(lam), 0], [0, 0, 1]])
    b = math.pi / 2 - th
    ry = np.array([[math.cos(b), 0, -math.sin(b)], [0, 1, 0], [math.sin(b), 0, math.cos(b)]])
    np.testing.assert_allclose(g.mount_matrix(lam, th), ry @ rz, atol=1e-15)


def test_zenith_sensor_views_up():
    np.testing.assert_allclose(g.view_direction(0.3, math.pi / 2), [0, 0, 1], atol=1e-15)


def test_e_vector_is_perpendicular_to_sun_and_view():
    rng = np.random.default_rng(2)
    az, el = rng.uniform(-np.pi, np.pi, 20), rng.uniform(-0.5, np.pi / 2, 20)
    sun = g.from_azimuth_elevation(1.3, 0.4)
    phi = g.phi_from_sun(sun, az, el)
    assert np.all((phi > -np.pi / 2) & (phi <= np.pi / 2))
    u = g.e_vector_head(phi, az, el)
    np.testing.assert_allclose(np.linalg.norm(u, axis=1), 1.0, atol=1e-15)
    np.testing.assert_allclose(u @ sun, 0.0, atol=1e-14)
    np.testing.assert_allclose(np.einsum("ij,ij->i", u, g.view_direction(az, el)), 0.0, atol=1e-14)


def test_phi_from_sun_is_same_for_opposite_sun():
    sun = g.from_azimuth_elevation(-2.0, 0.7)
    np.testing.assert_allclose(g.phi_from_sun(sun, [0.1, 1.0], [1.2, 0.3]),
                               g.phi_from_sun(-sun, [0.1, 1.0], [1.2, 0.3]), atol=1e-14)


def test_azimuth_elevation_round_trip_and_convention():
    az, el = g.azimuth_elevation([0.0, 2.0, 0.0])
    assert az == pytest.approx(math.pi / 2) and el == pytest.approx(0.0)
    rng = np.random.default_rng(3)
    a, e = rng.uniform(-np.pi, np.pi, 50), rng.uniform(-1.5, 1.5, 50)
    a2, e2 = g.azimuth_elevation(g.from_azimuth_elevation(a, e))
    np.testing.assert_allclose(a2, a, atol=1e-12)
    np.testing.assert_allclose(e2, e, atol=1e-12)


def test_rotation_from_ypr_yaw_turns_x_towards_y():
    np.testing.assert_allclose(g.rotation_from_ypr(math.pi / 2, 0, 0) @ [1, 0, 0], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(g.rotation_from_ypr(0, 0, math.pi / 2) @ [0, 1, 0], [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(g.rotation_from_ypr(0, math.pi / 2, 0) @ [0, 0, 1], [1, 0, 0], atol=1e-15)


def test_quaternion_round_trip_including_half_turns():
    rng = np.random.default_rng(4)
    cases = [g.rotation_from_ypr(*rng.uniform(-3, 3, 3)) for _ in range(50)]
    cases += [np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0]), np.eye(3)]
    for r in cases:
        q = g.quaternion_from_matrix(r)
        assert np.linalg.norm(q) == pytest.approx(1.0) and q[3] >= 0.0
        np.testing.assert_allclose(g.matrix_from_quaternion(q), r, atol=1e-14)


def test_quaternion_of_yaw_is_about_z():
    q = g.quaternion_from_matrix(g.rotation_from_ypr(0.6, 0, 0))
    np.testing.assert_allclose(q, [0, 0, math.sin(0.3), math.cos(0.3)], atol=1e-15)


def test_matrix_from_zero_quaternion_is_rejected():
    with pytest.raises(ValueError, match="orientation"):
        g.matrix_from_quaternion([0, 0, 0, 0])


def _skew(v):
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _rotation_vectors(rng, n):
    """Random axes with angles from 1e-12 rad to just under π (the log's branch cut)."""
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    angle = np.concatenate([[0.0, 1e-12, 1e-7], rng.uniform(0.0, math.pi - 1e-6, n - 4), [math.pi - 1e-6]])
    return axis * angle[:, None]


def test_quaternion_of_a_rotation_vector_is_the_matrix_exponential():
    from scipy.linalg import expm
    v = _rotation_vectors(np.random.default_rng(4), 40)
    r = g.matrix_from_quaternion(g.quaternion_from_rotation_vector(v))
    for vk, rk in zip(v, r):
        np.testing.assert_allclose(rk, expm(_skew(vk)), atol=2e-15)


def test_rotation_vector_inverts_the_exponential_for_either_sign():
    v = _rotation_vectors(np.random.default_rng(5), 40)
    q = g.quaternion_from_rotation_vector(v)
    np.testing.assert_allclose(g.rotation_vector_from_quaternion(q), v, atol=1e-9, rtol=1e-12)
    np.testing.assert_allclose(g.rotation_vector_from_quaternion(-q), v, atol=1e-9, rtol=1e-12)
    np.testing.assert_allclose(g.rotation_vector_from_quaternion(q[:3]), v[:3], atol=1e-22, rtol=1e-15)


def test_quaternion_product_is_the_matrix_product_and_conjugate_the_inverse():
    rng = np.random.default_rng(6)
    a, b = (x / np.linalg.norm(x, axis=1, keepdims=True) for x in rng.normal(size=(2, 20, 4)))
    np.testing.assert_allclose(g.matrix_from_quaternion(g.quaternion_multiply(a, b)),
                               g.matrix_from_quaternion(a) @ g.matrix_from_quaternion(b), atol=1e-15)
    np.testing.assert_allclose(g.matrix_from_quaternion(g.quaternion_conjugate(a)),
                               np.swapaxes(g.matrix_from_quaternion(a), 1, 2), atol=1e-15)


def test_quaternion_from_ypr_is_rotation_from_ypr_and_broadcasts():
    rng = np.random.default_rng(7)
    yaw, pitch, roll = rng.uniform(-4.0, 4.0, (3, 25))
    q = g.quaternion_from_ypr(yaw, pitch, roll)
    assert q.shape == (25, 4)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-15)
    for k in range(25):
        np.testing.assert_allclose(g.matrix_from_quaternion(q[k]),
                                   g.rotation_from_ypr(yaw[k], pitch[k], roll[k]), atol=1e-15)
    assert g.quaternion_from_ypr(0.3, 0.0, [0.1, 0.2]).shape == (2, 4)
