"""Uncertainty cones of a unit-vector estimate: the directions at Mahalanobis distance k.

The covariance of a unit vector s is rank 2, in the plane tangent to s. A direction p near s
maps to that plane by the gnomonic projection g = p / (p·s) − s; the k-sigma cone is the set of
p with gᵀ C⁺ g = k², an elliptic cone whose half-angles along the principal axes are
atan(k σ_major) and atan(k σ_minor).
"""
from __future__ import annotations

import numpy as np

from polsun_core.information import tangent_basis


def principal_axes(direction: np.ndarray, covariance: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The tangent covariance's standard deviations (2,), largest first, and their axes
    (3, 2), columns in the head frame; covariance is 3x3 or row-major (9,)."""
    basis = tangent_basis(np.asarray(direction, dtype=float))
    tangent = basis.T @ np.asarray(covariance, dtype=float).reshape(3, 3) @ basis
    variances, vectors = np.linalg.eigh(tangent)
    order = np.argsort(variances)[::-1]
    return np.sqrt(np.clip(variances[order], 0.0, None)), basis @ vectors[:, order]


def half_angles(direction: np.ndarray, covariance: np.ndarray, k: float) -> np.ndarray:
    """rad, the k-sigma cone's half-angles along its major and minor axes."""
    sigma, _ = principal_axes(direction, covariance)
    return np.arctan(k * sigma)


def rim(direction: np.ndarray, covariance: np.ndarray, k: float, points: int = 32) -> np.ndarray:
    """Unit vectors (points, 3) around the k-sigma cone, in order."""
    s = np.asarray(direction, dtype=float)
    sigma, axes = principal_axes(s, covariance)
    angle = np.linspace(0.0, 2.0 * np.pi, points, endpoint=False)
    offsets = k * (np.outer(np.cos(angle), sigma[0] * axes[:, 0])
                   + np.outer(np.sin(angle), sigma[1] * axes[:, 1]))
    ring = s + offsets
    return ring / np.linalg.norm(ring, axis=1, keepdims=True)
