"""Rotations and covariances in floats (polsun_core.float_rotations) == geometry's arrays and numpy."""
from __future__ import annotations

import math

import numpy as np

from polsun_core import float_rotations as fr
from polsun_core import geometry as g


def _vectors(rng, n):
    axis = rng.normal(size=(n, 3))
    axis /= np.linalg.norm(axis, axis=1, keepdims=True)
    return axis * np.r_[0.0, 1e-12, rng.uniform(0.0, math.pi - 1e-6, n - 2)][:, None]


def test_quaternion_exp_and_log_are_geometrys():
    v = _vectors(np.random.default_rng(1), 50)
    q = g.quaternion_from_rotation_vector(v)
    for vk, qk in zip(v, q):
        np.testing.assert_allclose(fr.quaternion_from_rotation_vector(*vk), qk, rtol=1e-15, atol=1e-16)
        for sign in (1.0, -1.0):
            np.testing.assert_allclose(fr.rotation_vector_from_quaternion(tuple(sign * qk)),
                                       g.rotation_vector_from_quaternion(sign * qk), rtol=1e-14, atol=1e-22)


def test_quaternion_product_is_geometrys():
    rng = np.random.default_rng(2)
    for a, b in rng.normal(size=(30, 2, 4)):
        np.testing.assert_allclose(fr.quaternion_multiply(tuple(a), tuple(b)), g.quaternion_multiply(a, b),
                                   rtol=1e-15, atol=1e-15)


def test_sandwich_transpose_and_sums_are_the_matrix_algebra():
    rng = np.random.default_rng(3)
    for _ in range(20):
        r = g.matrix_from_quaternion(rng.normal(size=4))
        a = rng.normal(size=(3, 3))
        c, m = a @ a.T, rng.normal(size=(3, 3))
        rows = tuple(map(tuple, r))
        np.testing.assert_allclose(np.reshape(fr.sandwich(rows, c.ravel()), (3, 3)), r @ c @ r.T, atol=1e-14)
        np.testing.assert_array_equal(np.array(fr.transposed(rows)), r.T)
        cc, mm = tuple(c.ravel()), tuple(m.ravel())
        np.testing.assert_allclose(fr.blend(0.3, cc, 0.7, mm, mm), (0.3 * c + 1.7 * m).ravel(), rtol=1e-14)
        np.testing.assert_allclose(fr.scaled(2.0, cc, 0.5), (2.0 * c + 0.5 * np.eye(3)).ravel(), rtol=1e-15)
        np.testing.assert_allclose(fr.plus(cc, mm), (c + m).ravel(), rtol=1e-15)
    np.testing.assert_array_equal(fr.diagonal(2.0), (2.0 * np.eye(3)).ravel())
