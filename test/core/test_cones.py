"""Uncertainty cones against an independent oracle: the pseudo-inverse of the full 3x3
covariance (no tangent basis, no eigen-decomposition) and plain angles between vectors."""
from __future__ import annotations

import math

import numpy as np
import pytest

from polsun_core import cones
from polsun_core.geometry import from_azimuth_elevation


def covariance_for(direction: np.ndarray, sigma_a: float, sigma_b: float, turn: float) -> np.ndarray:
    """A rank-2 covariance on s's tangent plane with stddevs sigma_a, sigma_b along axes turned
    by `turn` from an arbitrary tangent pair (built with cross products, not tangent_basis)."""
    helper = np.array([0.3, -0.5, 0.81])
    u = np.cross(direction, helper)
    u /= np.linalg.norm(u)
    v = np.cross(direction, u)
    a = math.cos(turn) * u + math.sin(turn) * v
    b = -math.sin(turn) * u + math.cos(turn) * v
    return sigma_a**2 * np.outer(a, a) + sigma_b**2 * np.outer(b, b)


CASES = [(math.radians(az), math.radians(el), sa, sb, turn)
         for az, el, sa, sb, turn in [(10, 26, 0.006, 0.003, 0.4), (200, 80, 0.02, 0.02, 0.0),
                                      (-45, -30, 0.05, 0.001, 2.0), (0, 90, 0.01, 0.004, 1.0)]]


@pytest.mark.parametrize(("az", "el", "sigma_a", "sigma_b", "turn"), CASES)
@pytest.mark.parametrize("k", [1.0, 3.0])
def test_rim_is_at_mahalanobis_distance_k(az, el, sigma_a, sigma_b, turn, k):
    s = from_azimuth_elevation(np.array(az), np.array(el))
    cov = covariance_for(s, sigma_a, sigma_b, turn)
    ring = cones.rim(s, cov.reshape(9), k, points=64)
    assert np.allclose(np.linalg.norm(ring, axis=1), 1.0)
    gnomonic = ring / (ring @ s)[:, None] - s
    distance2 = np.einsum("ni,ij,nj->n", gnomonic, np.linalg.pinv(cov, rcond=1e-12), gnomonic)
    assert np.allclose(distance2, k * k, rtol=1e-9)


@pytest.mark.parametrize(("az", "el", "sigma_a", "sigma_b", "turn"), CASES)
@pytest.mark.parametrize("k", [1.0, 3.0])
def test_half_angles_are_the_rims_extreme_angles(az, el, sigma_a, sigma_b, turn, k):
    s = from_azimuth_elevation(np.array(az), np.array(el))
    cov = covariance_for(s, sigma_a, sigma_b, turn)
    major, minor = cones.half_angles(s, cov, k)
    assert major == pytest.approx(math.atan(k * max(sigma_a, sigma_b)), rel=1e-9)
    assert minor == pytest.approx(math.atan(k * min(sigma_a, sigma_b)), rel=1e-9)
    angles = np.arccos(np.clip(cones.rim(s, cov, k, points=3600) @ s, -1.0, 1.0))
    assert angles.max() == pytest.approx(major, rel=1e-4)
    assert angles.min() == pytest.approx(minor, rel=1e-4)


def test_honest_covariance_puts_the_truth_in_the_cones_as_often_as_a_gaussian():
    # Errors drawn from the covariance itself: the 1- and 3-sigma cones hold 1 - exp(-k²/2)
    # of them (39.3 % and 98.9 %), checked by angle against the rim in the error's direction.
    rng = np.random.default_rng(3)
    s = from_azimuth_elevation(np.array(0.7), np.array(0.4))
    cov = covariance_for(s, 0.02, 0.008, 0.9)
    sigma, axes = cones.principal_axes(s, cov)
    draws = rng.standard_normal((20000, 2)) * sigma
    truths = s + draws @ axes.T
    truths /= np.linalg.norm(truths, axis=1, keepdims=True)
    for k in (1.0, 3.0):
        ring = cones.rim(s, cov, k, points=720)
        gnomonic_ring = ring / (ring @ s)[:, None] - s
        gnomonic = truths / (truths @ s)[:, None] - s
        # The rim point nearest in direction around s, and whether the truth is inside it.
        bearing_ring = np.arctan2(gnomonic_ring @ axes[:, 1], gnomonic_ring @ axes[:, 0])
        bearing = np.arctan2(gnomonic @ axes[:, 1], gnomonic @ axes[:, 0])
        nearest = np.abs(np.angle(np.exp(1j * (bearing[:, None] - bearing_ring[None, :])))).argmin(1)
        inside = np.linalg.norm(gnomonic, axis=1) <= np.linalg.norm(gnomonic_ring[nearest], axis=1)
        assert inside.mean() == pytest.approx(1.0 - math.exp(-k * k / 2.0), abs=0.012)
