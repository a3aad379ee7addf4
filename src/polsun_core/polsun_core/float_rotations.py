"""Rotations, quaternions (x, y, z, w) and 3×3 covariances (row-major 9-tuples) in plain Python
floats, for the per-sample paths of polsun_core.attitude: numpy's per-call overhead would be
most of a lookup's few µs. The counterparts of geometry's array functions carry their names and
are tested against them (test/core/test_attitude.py); fast_cycle has matrix_from_quaternion and
rotate_transposed. The covariance sums are written out: a comprehension over 9 values costs a µs.
"""
from __future__ import annotations

from collections.abc import Sequence
from math import atan2, cos, hypot, sin, sqrt

Vec = tuple[float, float, float]
Quat = tuple[float, float, float, float]
Matrix = tuple[Vec, Vec, Vec]
Cov = tuple[float, ...]
"""A 3×3 covariance, row-major, 9 floats (REP-103)."""


def quaternion_multiply(a: Quat, b: Quat) -> Quat:
    """geometry.quaternion_multiply of two quaternions: the rotation R_a R_b."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return (aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz)


def quaternion_from_rotation_vector(x: float, y: float, z: float) -> Quat:
    """geometry.quaternion_from_rotation_vector of one vector."""
    angle = sqrt(x * x + y * y + z * z)
    if angle > 0.0:
        s = sin(0.5 * angle) / angle
        return (x * s, y * s, z * s, cos(0.5 * angle))
    return (0.5 * x, 0.5 * y, 0.5 * z, 1.0)


def rotation_vector_from_quaternion(q: Quat) -> Vec:
    """geometry.rotation_vector_from_quaternion of one unit quaternion."""
    x, y, z, w = q
    if w < 0.0:
        x, y, z, w = -x, -y, -z, -w
    sine = sqrt(x * x + y * y + z * z)
    scale = 2.0 * atan2(sine, w) / sine if sine > 0.0 else 2.0 / w
    return (x * scale, y * scale, z * scale)


def sandwich(r: Matrix, c: Sequence[float]) -> Cov:
    """R C Rᵀ of a row-major 3×3 C."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = r
    c00, c01, c02, c10, c11, c12, c20, c21, c22 = c
    t00 = r00 * c00 + r01 * c10 + r02 * c20
    t01 = r00 * c01 + r01 * c11 + r02 * c21
    t02 = r00 * c02 + r01 * c12 + r02 * c22
    t10 = r10 * c00 + r11 * c10 + r12 * c20
    t11 = r10 * c01 + r11 * c11 + r12 * c21
    t12 = r10 * c02 + r11 * c12 + r12 * c22
    t20 = r20 * c00 + r21 * c10 + r22 * c20
    t21 = r20 * c01 + r21 * c11 + r22 * c21
    t22 = r20 * c02 + r21 * c12 + r22 * c22
    return (t00 * r00 + t01 * r01 + t02 * r02, t00 * r10 + t01 * r11 + t02 * r12,
            t00 * r20 + t01 * r21 + t02 * r22,
            t10 * r00 + t11 * r01 + t12 * r02, t10 * r10 + t11 * r11 + t12 * r12,
            t10 * r20 + t11 * r21 + t12 * r22,
            t20 * r00 + t21 * r01 + t22 * r02, t20 * r10 + t21 * r11 + t22 * r12,
            t20 * r20 + t21 * r21 + t22 * r22)


def transposed(r: Matrix) -> Matrix:
    """Rᵀ."""
    return ((r[0][0], r[1][0], r[2][0]), (r[0][1], r[1][1], r[2][1]), (r[0][2], r[1][2], r[2][2]))


def euler_axes(q: Quat) -> Matrix:
    """E (rows) of a unit quaternion: δ_world = E (droll, dpitch, dyaw) for R = Rz Ry Rx.

    Its columns are the axes of the three angles in the world: R e_x, Rz(yaw) e_y, e_z.
    """
    x, y, z, w = q
    r00, r10, r20 = 1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y + z * w), 2.0 * (x * z - y * w)
    horizontal = hypot(r00, r10)
    cy, sy = (r00 / horizontal, r10 / horizontal) if horizontal > 0.0 else (1.0, 0.0)
    return ((r00, -sy, 0.0), (r10, cy, 0.0), (r20, 0.0, 1.0))


def scaled(f: float, c: Cov, variance: float) -> Cov:
    """f C + variance I."""
    return (f * c[0] + variance, f * c[1], f * c[2], f * c[3], f * c[4] + variance, f * c[5],
            f * c[6], f * c[7], f * c[8] + variance)


def diagonal(variance: float) -> Cov:
    """variance I."""
    return (variance, 0.0, 0.0, 0.0, variance, 0.0, 0.0, 0.0, variance)


def blend(beta: float, c0: Cov, alpha: float, c1: Cov, m: Cov) -> Cov:
    """beta C0 + alpha C1 + M."""
    return (beta * c0[0] + alpha * c1[0] + m[0], beta * c0[1] + alpha * c1[1] + m[1],
            beta * c0[2] + alpha * c1[2] + m[2], beta * c0[3] + alpha * c1[3] + m[3],
            beta * c0[4] + alpha * c1[4] + m[4], beta * c0[5] + alpha * c1[5] + m[5],
            beta * c0[6] + alpha * c1[6] + m[6], beta * c0[7] + alpha * c1[7] + m[7],
            beta * c0[8] + alpha * c1[8] + m[8])


def plus(c: Cov, m: Cov) -> Cov:
    """C + M."""
    return (c[0] + m[0], c[1] + m[1], c[2] + m[2], c[3] + m[3], c[4] + m[4], c[5] + m[5],
            c[6] + m[6], c[7] + m[7], c[8] + m[8])
