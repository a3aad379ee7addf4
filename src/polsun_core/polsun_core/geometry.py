"""Mount geometry (seed eqs. 10-12), azimuth/elevation, rotations and quaternions.

Head frame P: z up through the head's zenith, azimuth = atan2(y, x), elevation = asin(z).
Sensor frame A_i: x_A = M_i x_P, z_A is the view direction.  Quaternions are (x, y, z, w)
(Hamilton: q1 ⊗ q2 is the rotation R1 R2); a rotation vector is axis × angle (rad).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

HALF_PI = 0.5 * np.pi


def wrap_half_turn(angle: np.ndarray) -> np.ndarray:
    """Wrap an axial angle (period pi) into (-pi/2, pi/2]."""
    return HALF_PI - np.mod(HALF_PI - np.asarray(angle), np.pi)


def mount_matrix(azimuth: np.ndarray, elevation: np.ndarray) -> np.ndarray:
    """Eq. 10: M(lambda, theta), head -> sensor frame; broadcasts to (..., 3, 3)."""
    lam = np.asarray(azimuth, dtype=float)
    th = np.asarray(elevation, dtype=float)
    lam, th = np.broadcast_arrays(lam, th)
    sl, cl, st, ct = np.sin(lam), np.cos(lam), np.sin(th), np.cos(th)
    rows = (
        (st * cl, st * sl, -ct),
        (-sl, cl, np.zeros_like(lam)),
        (ct * cl, ct * sl, st),
    )
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def view_direction(azimuth: np.ndarray, elevation: np.ndarray) -> np.ndarray:
    """Sensor view direction z_A in the head frame (third row of M); shape (..., 3)."""
    return from_azimuth_elevation(azimuth, elevation)


def phi_from_sun(sun_head: np.ndarray, azimuth: np.ndarray, elevation: np.ndarray) -> np.ndarray:
    """Single-scattering polarization angle seen by each sensor for a sun `sun_head` (3,).

    u_A is parallel to z_A x (M s), so phi = atan2(s_Ay, s_Ax), wrapped to (-pi/2, pi/2].
    """
    s_a = mount_matrix(azimuth, elevation) @ np.asarray(sun_head, dtype=float)
    return wrap_half_turn(np.arctan2(s_a[..., 1], s_a[..., 0]))


def e_vector_head(phi: np.ndarray, azimuth: np.ndarray, elevation: np.ndarray) -> np.ndarray:
    """Eq. 12: E-vector u_P = M^T (-sin phi, cos phi, 0) in the head frame; shape (..., 3)."""
    m = mount_matrix(azimuth, elevation)
    phi = np.asarray(phi, dtype=float)[..., None]
    return -np.sin(phi) * m[..., 0, :] + np.cos(phi) * m[..., 1, :]


def azimuth_elevation(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(azimuth, elevation) of vector(s) v (..., 3); v need not be unit length."""
    v = np.asarray(v, dtype=float)
    norm = np.linalg.norm(v, axis=-1)
    return np.arctan2(v[..., 1], v[..., 0]), np.arcsin(np.clip(v[..., 2] / norm, -1.0, 1.0))


def from_azimuth_elevation(azimuth: np.ndarray, elevation: np.ndarray) -> np.ndarray:
    """Unit vector(s) (..., 3) from azimuth and elevation."""
    az = np.asarray(azimuth, dtype=float)
    el = np.asarray(elevation, dtype=float)
    ce = np.cos(el)
    return np.stack(np.broadcast_arrays(ce * np.cos(az), ce * np.sin(az), np.sin(el)), axis=-1)


def rotation_from_ypr(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Head -> ENU rotation R = Rz(yaw) Ry(pitch) Rx(roll)."""
    cy, sy = np.cos(yaw), np.sin(yaw)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cr, sr = np.cos(roll), np.sin(roll)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx


def quaternion_from_matrix(r: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w), w >= 0, of a rotation matrix (Shepperd's method)."""
    r = np.asarray(r, dtype=float)
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    # Pick the largest of 4w^2, 4x^2, 4y^2, 4z^2 to divide by, for accuracy near 180 deg.
    diag = (trace, r[0, 0], r[1, 1], r[2, 2])
    k = int(np.argmax(diag))
    if k == 0:
        t = np.sqrt(1.0 + trace) * 2.0
        q = ((r[2, 1] - r[1, 2]) / t, (r[0, 2] - r[2, 0]) / t, (r[1, 0] - r[0, 1]) / t, 0.25 * t)
    elif k == 1:
        t = np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2.0
        q = (0.25 * t, (r[0, 1] + r[1, 0]) / t, (r[0, 2] + r[2, 0]) / t, (r[2, 1] - r[1, 2]) / t)
    elif k == 2:
        t = np.sqrt(1.0 - r[0, 0] + r[1, 1] - r[2, 2]) * 2.0
        q = ((r[0, 1] + r[1, 0]) / t, 0.25 * t, (r[1, 2] + r[2, 1]) / t, (r[0, 2] - r[2, 0]) / t)
    else:
        t = np.sqrt(1.0 - r[0, 0] - r[1, 1] + r[2, 2]) * 2.0
        q = ((r[0, 2] + r[2, 0]) / t, (r[1, 2] + r[2, 1]) / t, 0.25 * t, (r[1, 0] - r[0, 1]) / t)
    unit = np.array(q) / np.linalg.norm(q)
    return -unit if unit[3] < 0.0 else unit


def matrix_from_quaternion(q: ArrayLike) -> np.ndarray:
    """Rotation matrix of quaternion(s) (..., 4) = (x, y, z, w); normalises; shape (..., 3, 3)."""
    q = np.asarray(q, dtype=float)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(~np.isfinite(norm)) or np.any(norm == 0.0):
        raise ValueError("orientation: quaternion must be finite and non-zero")
    x, y, z, w = np.moveaxis(q / norm, -1, 0)
    rows = (
        (1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)),
        (2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)),
        (2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)),
    )
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def quaternion_from_ypr(yaw: ArrayLike, pitch: ArrayLike, roll: ArrayLike) -> np.ndarray:
    """Quaternion(s) (..., 4) of R = Rz(yaw) Ry(pitch) Rx(roll), i.e. qz ⊗ qy ⊗ qx; broadcasts.

    The sign is the product's (w may be negative): a yaw running past ±π stays continuous.
    """
    y, p, r = np.broadcast_arrays(*(0.5 * np.asarray(a, dtype=float) for a in (yaw, pitch, roll)))
    cy, sy, cp, sp, cr, sr = np.cos(y), np.sin(y), np.cos(p), np.sin(p), np.cos(r), np.sin(r)
    return np.stack((cy * cp * sr - sy * sp * cr, cy * sp * cr + sy * cp * sr,
                     sy * cp * cr - cy * sp * sr, cy * cp * cr + sy * sp * sr), axis=-1)


def quaternion_multiply(a: ArrayLike, b: ArrayLike) -> np.ndarray:
    """Hamilton product a ⊗ b of quaternions (..., 4) (x, y, z, w): the rotation R_a R_b."""
    ax, ay, az, aw = np.moveaxis(np.asarray(a, dtype=float), -1, 0)
    bx, by, bz, bw = np.moveaxis(np.asarray(b, dtype=float), -1, 0)
    return np.stack((aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw,
                     aw * bw - ax * bx - ay * by - az * bz), axis=-1)


def quaternion_conjugate(q: ArrayLike) -> np.ndarray:
    """The inverse rotation of unit quaternion(s) (..., 4)."""
    return np.asarray(q, dtype=float) * np.array([-1.0, -1.0, -1.0, 1.0])


def quaternion_from_rotation_vector(v: ArrayLike) -> np.ndarray:
    """Unit quaternion(s) (..., 4) of rotation vector(s) (..., 3): exp of axis × angle."""
    v = np.asarray(v, dtype=float)
    angle = np.linalg.norm(v, axis=-1)
    positive = angle > 0.0
    # sin(θ/2)/θ, and its limit 1/2 at θ = 0
    scale = np.where(positive, np.sin(0.5 * angle) / np.where(positive, angle, 1.0), 0.5)
    return np.concatenate((v * scale[..., None], np.cos(0.5 * angle)[..., None]), axis=-1)


def rotation_vector_from_quaternion(q: ArrayLike) -> np.ndarray:
    """Rotation vector(s) (..., 3), angle in [0, π], of unit quaternion(s) (..., 4): its log.

    q and −q are the same rotation; the shorter way round is taken.
    """
    q = np.asarray(q, dtype=float)
    q = np.where(q[..., 3:] < 0.0, -q, q)
    v, w = q[..., :3], q[..., 3]
    sine = np.linalg.norm(v, axis=-1)
    positive = sine > 0.0
    # θ / sin(θ/2) = 2 atan2(|v|, w) / |v|, and its limit 2 / w at |v| = 0
    scale = np.where(positive, 2.0 * np.arctan2(sine, w) / np.where(positive, sine, 1.0), 2.0 / w)
    return v * scale[..., None]
