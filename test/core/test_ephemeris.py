"""Ephemeris against the SPA paper's example and an independent ephemeris (PyEphem)."""
from __future__ import annotations

from datetime import UTC, datetime, timedelta, timezone

import ephem
import numpy as np
import pytest

from polsun_core.ephemeris import (
    delta_t_seconds,
    posix_seconds,
    sun_azimuth_elevation,
    sun_direction_enu,
)

# PyEphem's dates are Dublin Julian Days (days since 1899-12-31 12:00 UT)
_EPHEM_POSIX_EPOCH = float(ephem.Date("1970/1/1 00:00:00"))


def _enu(azimuth, elevation):
    return np.stack([np.cos(elevation) * np.sin(azimuth), np.cos(elevation) * np.cos(azimuth),
                     np.sin(elevation)], axis=-1)


def _separation_deg(a, b):
    return np.degrees(np.arccos(np.clip(np.sum(a * b, axis=-1), -1.0, 1.0)))


def test_spa_paper_example():
    # Reda & Andreas (2004), NREL/TP-560-34302, Table A5.1 (with refraction, ΔT = 67 s)
    t = datetime(2003, 10, 17, 12, 30, 30, tzinfo=timezone(timedelta(hours=-7)))
    azimuth, elevation = sun_azimuth_elevation(
        t, 39.742476, -105.1786, 1830.14, refraction=True, pressure_hpa=820.0,
        temperature_c=11.0, delta_t_s=67.0)
    assert np.degrees(azimuth) == pytest.approx(194.34024, abs=1e-5)
    assert 90.0 - np.degrees(elevation) == pytest.approx(50.11162, abs=1e-5)


@pytest.fixture(scope="module")
def random_cases():
    """≥ 1,000 random times 1990–2040 and sites with PyEphem's topocentric sun above −5°."""
    rng = np.random.default_rng(20240601)
    n = 2400
    t0, t1 = posix_seconds(np.datetime64("1990-01-01T00:00:00")), posix_seconds(
        np.datetime64("2040-01-01T00:00:00"))
    t = rng.uniform(t0, t1, n)
    lat, lon, alt = rng.uniform(-80, 80, n), rng.uniform(-180, 180, n), rng.uniform(0, 3000, n)
    observer, sun = ephem.Observer(), ephem.Sun()
    observer.pressure = 0.0  # no refraction, as polsun's default
    az, el, dt = np.empty(n), np.empty(n), np.empty(n)
    for i in range(n):
        observer.lat, observer.lon = np.radians(lat[i]), np.radians(lon[i])
        observer.elevation = alt[i]
        observer.date = ephem.Date(_EPHEM_POSIX_EPOCH + t[i] / 86400.0)
        sun.compute(observer)
        az[i], el[i], dt[i] = sun.az, sun.alt, ephem.delta_t(observer.date)
    keep = el > np.radians(-5.0)
    assert keep.sum() >= 1000
    return t[keep], lat[keep], lon[keep], alt[keep], az[keep], el[keep], dt[keep]


def test_matches_pyephem_with_same_delta_t(random_cases):
    t, lat, lon, alt, az, el, dt = random_cases
    sun = sun_direction_enu(t, lat, lon, alt, delta_t_s=dt)
    assert _separation_deg(sun, _enu(az, el)).max() < 1e-3


def test_matches_pyephem_with_polsun_delta_t(random_cases):
    # ΔT only enters the Sun's orbital motion (~1.2e-5° per s), so polsun's own ΔT model
    # (a few seconds off PyEphem's extrapolation after 2005) keeps the same budget.
    t, lat, lon, alt, az, el, _ = random_cases
    sun = sun_direction_enu(t, lat, lon, alt)
    assert _separation_deg(sun, _enu(az, el)).max() < 1e-3


def test_direction_is_unit_and_matches_azimuth_elevation():
    t = np.array([1.0e9, 1.5e9, 1.7e9])
    azimuth, elevation = sun_azimuth_elevation(t, 34.1448, 108.5467, 400.0)
    sun = sun_direction_enu(t, 34.1448, 108.5467, 400.0)
    assert sun.shape == (3, 3)
    np.testing.assert_allclose(np.linalg.norm(sun, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.arcsin(sun[:, 2]), elevation, atol=1e-12)
    # astronomers' azimuth: from north (y) towards east (x)
    np.testing.assert_allclose(np.arctan2(sun[:, 0], sun[:, 1]) % (2 * np.pi), azimuth,
                               atol=1e-12)


def test_time_formats_agree():
    dt = datetime(2015, 7, 6, 11, 40, 28, tzinfo=UTC)  # the seed's first experiment
    expected = sun_direction_enu(dt.timestamp(), 34.1448, 108.5467, 400.0)
    for t in (dt, np.datetime64("2015-07-06T11:40:28"),
              dt.astimezone(timezone(timedelta(hours=8)))):
        np.testing.assert_allclose(sun_direction_enu(t, 34.1448, 108.5467, 400.0), expected,
                                   atol=1e-12)
    np.testing.assert_allclose(sun_direction_enu([dt, dt], 34.1448, 108.5467, 400.0),
                               [expected, expected], atol=1e-12)


def test_naive_datetime_rejected():
    with pytest.raises(ValueError, match="naive"):
        sun_direction_enu(datetime(2015, 7, 6, 11, 40, 28), 34.0, 108.0, 0.0)


def test_refraction_raises_the_sun():
    t = datetime(2015, 7, 6, 11, 40, 28, tzinfo=UTC)  # sun a few degrees high
    _, geometric = sun_azimuth_elevation(t, 34.1448, 108.5467, 400.0)
    _, apparent = sun_azimuth_elevation(t, 34.1448, 108.5467, 400.0, refraction=True)
    assert 0.0 < geometric < np.radians(10.0)
    assert np.radians(0.05) < apparent - geometric < np.radians(0.5)


def test_delta_t_model_against_observed_values():
    # IERS/USNO observed ΔT (s) at the start of these years
    observed = {1970: 40.18, 1990: 56.86, 2000: 63.83, 2005: 64.69}
    t = np.array([np.datetime64(f"{y}-01-01") for y in observed])
    np.testing.assert_allclose(delta_t_seconds(t), list(observed.values()), atol=1.0)


def test_the_sun_track_is_the_spa_on_its_knots_and_within_1e_8_rad_between(monkeypatch):
    from polsun_core import ephemeris

    site = (-33.9, 18.4, 10.0)
    track = ephemeris.SunTrack(*site, origin_s=1436227200.25)
    knots = track.origin_s + np.arange(5) * ephemeris.KNOT_S
    np.testing.assert_allclose(track.at(knots), ephemeris.sun_direction_enu(knots, *site), rtol=0, atol=1e-15)
    between = track.origin_s + np.random.default_rng(2).uniform(0.0, 120.0, 300)
    direct = ephemeris.sun_direction_enu(between, *site)
    angle = 2.0 * np.arcsin(np.linalg.norm(track.at(between) - direct, axis=-1) / 2.0)
    assert angle.max() < 1e-8
    # A time on a knot costs that knot alone; the cache keeps the newest knots.
    calls: list[int] = []
    real = ephemeris.sun_direction_enu
    monkeypatch.setattr(ephemeris, "sun_direction_enu",
                        lambda t, *a: calls.append(np.size(t)) or real(t, *a))
    fresh = ephemeris.SunTrack(*site)
    fresh.at(1436227300.0)
    assert calls == [1]
    fresh.at(1436227300.5)
    assert calls == [1, 1]  # the knot before it is cached
    fresh.at(1436227300.0 + np.arange(200))
    assert len(fresh._knots) == ephemeris.KNOT_CACHE and max(fresh._knots) == 1436227499
