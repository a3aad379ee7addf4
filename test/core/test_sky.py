"""Sky models: Rayleigh (seed eq. 1) and Berry–Dennis–Lee (2004)."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from polsun_core.sky import SKY_MODELS, BerrySky, RayleighSky, make_sky_model


def _random_units(n, seed):
    v = np.random.default_rng(seed).normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _from_elevation(elevation_deg, azimuth_deg=0.0):
    el, az = np.radians(elevation_deg), np.radians(azimuth_deg)
    return np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


def _axial_angle_deg(a, b):
    """Angle between two lines (E-vectors are axial)."""
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1),
                                 np.abs(np.sum(a * b, axis=-1))))


VIEWS = _random_units(3000, 1)
SUN = _random_units(1, 2)[0] * np.sign(_random_units(1, 2)[0][2])  # above the horizon


def test_table_and_validation():
    assert set(SKY_MODELS) == {"rayleigh", "berry"}
    assert isinstance(make_sky_model("berry", max_degree_of_polarization=0.5), BerrySky)
    with pytest.raises(ValueError, match="sky_model"):
        make_sky_model("mie")
    for bad in (0.0, -0.1, 1.01):
        for name in SKY_MODELS:
            with pytest.raises(ValueError, match="max_degree_of_polarization"):
                make_sky_model(name, max_degree_of_polarization=bad)
    with pytest.raises(ValueError, match="neutral_point_distance_deg"):
        BerrySky(neutral_point_distance_deg=95.0)


@pytest.mark.parametrize("name", sorted(SKY_MODELS))
def test_one_sun_per_cycle_in_one_call_equals_a_call_per_sun(name):
    # The simulator evaluates a batch of cycles, each with its own sun, in one call; the
    # zenith sun takes the Berry model's arbitrary-meridian branch.
    sky = make_sky_model(name, max_degree_of_polarization=0.7)
    suns = np.concatenate([_random_units(30, 3), [[0.0, 0.0, 1.0]]])
    views = VIEWS[:40 * len(suns)].reshape(len(suns), 40, 3)
    degree, e = sky.polarization(suns[:, None, :], views)
    for k, sun in enumerate(suns):
        d_k, e_k = sky.polarization(sun, views[k])
        np.testing.assert_allclose(degree[k], d_k, atol=1e-12)
        np.testing.assert_allclose(e[k], e_k, atol=1e-12)


def test_rayleigh_degree_matches_eq1():
    d_max = 0.7
    degree, _ = RayleighSky(d_max).polarization(SUN, VIEWS)
    # independent: γ from atan2(|s×v|, s·v), eq. (1) in the sin² form
    gamma = np.arctan2(np.linalg.norm(np.cross(SUN, VIEWS), axis=1), VIEWS @ SUN)
    np.testing.assert_allclose(degree, d_max * np.sin(gamma) ** 2 / (1 + np.cos(gamma) ** 2),
                               atol=1e-12)


def test_rayleigh_e_vector_perpendicular_to_sun_and_view():
    _, e = RayleighSky().polarization(SUN, VIEWS)
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(e @ SUN, 0.0, atol=1e-12)
    np.testing.assert_allclose(np.sum(e * VIEWS, axis=1), 0.0, atol=1e-12)


def test_rayleigh_at_the_sun_is_unpolarized_with_a_valid_direction():
    degree, e = RayleighSky().polarization(SUN, np.stack([SUN, -SUN]))
    np.testing.assert_allclose(degree, 0.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1.0)
    np.testing.assert_allclose(e @ SUN, 0.0, atol=1e-12)


@settings(max_examples=50, deadline=None)
@given(sun_el=st.floats(-30, 90), sun_az=st.floats(0, 360), delta=st.floats(0, 40),
       d_max=st.floats(0.05, 1.0))
def test_berry_e_vector_perpendicular_to_view(sun_el, sun_az, delta, d_max):
    degree, e = BerrySky(d_max, delta).polarization(_from_elevation(sun_el, sun_az), VIEWS[:200])
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.sum(e * VIEWS[:200], axis=1), 0.0, atol=1e-12)
    assert np.all((degree >= 0.0) & (degree <= d_max + 1e-12))


@pytest.mark.parametrize("sun_el", [5.0, 30.0, 60.0, 80.0])
def test_berry_neutral_points_on_solar_meridian(sun_el):
    delta = 18.0
    sky = BerrySky(0.8, delta)
    sun = _from_elevation(sun_el, 40.0)
    points = sky.neutral_points(sun)
    degree, _ = sky.polarization(sun, np.stack(list(points.values())))
    np.testing.assert_allclose(degree, 0.0, atol=1e-12)
    meridian_normal = np.cross([0.0, 0.0, 1.0], sun)
    for name, p in points.items():
        assert abs(p @ meridian_normal) < 1e-12, name  # on the solar vertical
    sep = {k: np.degrees(np.arccos(np.clip(p @ sun, -1, 1))) for k, p in points.items()}
    np.testing.assert_allclose([sep["babinet"], sep["brewster"]], delta, atol=1e-9)
    np.testing.assert_allclose([sep["arago"], sep["fourth"]], 180.0 - delta, atol=1e-9)
    elevation = {k: np.degrees(np.arcsin(p[2])) for k, p in points.items()}
    # Babinet above the sun (or past the zenith), Brewster below; Arago above the antisun
    assert elevation["brewster"] == pytest.approx(sun_el - delta)
    assert elevation["babinet"] == pytest.approx(min(sun_el + delta, 180.0 - sun_el - delta))
    assert elevation["arago"] == pytest.approx(-sun_el + delta)
    assert elevation["fourth"] == pytest.approx(-elevation["babinet"])


def test_berry_degree_is_zero_only_at_neutral_points():
    sky = BerrySky(1.0, 20.0)
    sun = _from_elevation(30.0, 0.0)
    degree, _ = sky.polarization(sun, VIEWS)
    points = np.stack(list(sky.neutral_points(sun).values()))
    distance = np.degrees(np.arccos(np.clip(VIEWS @ points.T, -1, 1))).min(axis=1)
    # |w| = sin γ_B sin γ_Br ≥ sin²10° there, so d ≥ 0.0304 / (2 − 0.0304)
    assert np.all(degree[distance > 10.0] > 0.015)
    # and not at the sun itself any more (the Rayleigh singularity has split): |w| = sin²δ
    w = np.sin(np.radians(20.0)) ** 2
    assert sky.polarization(sun, sun)[0] == pytest.approx(w / (2.0 - w))


def test_berry_without_separation_is_rayleigh():
    d_r, e_r = RayleighSky(0.6).polarization(SUN, VIEWS)
    d_b, e_b = BerrySky(0.6, 0.0).polarization(SUN, VIEWS)
    np.testing.assert_allclose(d_b, d_r, atol=1e-12)
    far = d_r > 1e-6
    assert _axial_angle_deg(e_b[far], e_r[far]).max() < 1e-6


def test_berry_far_from_neutral_points_approaches_rayleigh():
    sun = _from_elevation(35.0, 120.0)
    _, e_r = RayleighSky().polarization(sun, VIEWS)
    _, e_b = BerrySky(1.0, 20.0).polarization(sun, VIEWS)
    gamma = np.degrees(np.arccos(np.clip(VIEWS @ sun, -1, 1)))
    band = (gamma > 60.0) & (gamma < 120.0)  # the strongly polarized band
    assert _axial_angle_deg(e_b[band], e_r[band]).max() < 3.0
    # and the difference shrinks with the neutral-point distance
    _, e_small = BerrySky(1.0, 5.0).polarization(sun, VIEWS)
    assert _axial_angle_deg(e_small[band], e_r[band]).max() < 0.5


def test_berry_continuous_across_horizon_and_zenith_crossing():
    sky = BerrySky(1.0, 20.0)
    sun = _from_elevation(40.0, 10.0)
    az = np.radians(np.arange(0.0, 360.0, 7.0))
    above = np.stack([np.cos(az), np.sin(az), np.full(az.shape, 1e-9)], axis=1)
    below = above * [1.0, 1.0, -1.0]
    (d_a, e_a), (d_b, e_b) = sky.polarization(sun, above), sky.polarization(sun, below)
    np.testing.assert_allclose(d_a, d_b, atol=1e-6)
    assert _axial_angle_deg(e_a, e_b).max() < 1e-4
    # the Babinet point passes the zenith at sun elevation 70°
    (d_a, e_a), (d_b, e_b) = (sky.polarization(_from_elevation(70.0 + s), VIEWS)
                              for s in (-1e-7, 1e-7))
    np.testing.assert_allclose(d_a, d_b, atol=1e-5)
    assert _axial_angle_deg(e_a[d_a > 1e-3], e_b[d_a > 1e-3]).max() < 1e-3


def test_berry_is_frame_independent():
    # same sky in a rotated frame (the zenith rotates with it)
    sky = BerrySky(0.9, 20.0)
    sun = _from_elevation(25.0, 200.0)
    c, s = np.cos(0.7), np.sin(0.7)
    rot = np.array([[1, 0, 0], [0, c, -s], [0, s, c]]) @ np.array([[c, 0, s], [0, 1, 0],
                                                                  [-s, 0, c]])
    d, e = sky.polarization(sun, VIEWS)
    d_rot, e_rot = sky.polarization(rot @ sun, VIEWS @ rot.T, zenith=rot @ [0.0, 0.0, 1.0])
    np.testing.assert_allclose(d_rot, d, atol=1e-12)
    assert _axial_angle_deg(e_rot, e @ rot.T).max() < 1e-6
