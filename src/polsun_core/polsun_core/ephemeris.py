"""Sun direction from time and site: NREL SPA (Reda & Andreas 2004) through `sunposition`.

One implementation, shared by the head simulator and the heading estimator.

Time scales
-----------
Input times are UTC (tz-aware ``datetime``, ``numpy.datetime64`` read as UTC, or POSIX
seconds). SPA needs UT1 for the Earth's rotation and TT for the Sun's orbital position:

* UT1 = UTC + ``dut1_s`` (default 0). |UT1 − UTC| < 0.9 s by IERS rule; ignoring it moves
  the sun by up to 0.9 s × 15″/s ≈ 0.004° along its diurnal circle. This is the dominant
  time error; pass the IERS Bulletin A value of DUT1 when that matters.
* TT = UT1 + ΔT. By default ΔT comes from :func:`delta_t_seconds` (Espenak & Meeus 2006
  polynomials). ΔT only enters the Sun's orbital motion (≈ 1.1e-5° per second of ΔT), so
  the model's few-second uncertainty costs < 1e-4°; ``delta_t_s`` overrides it.

No atmospheric refraction unless ``refraction=True`` (SPA eq. 42 with the given pressure
and temperature): the polarization pattern is set by the geometric sun direction.
"""
from __future__ import annotations

import math
from datetime import datetime
from typing import Any

import numpy as np
import sunposition
from numpy.typing import ArrayLike

_SECONDS_PER_YEAR = 365.2425 * 86400.0
TimeLike = datetime | ArrayLike
"""A UTC time or times: tz-aware datetime(s), numpy datetime64 or POSIX seconds."""


def posix_seconds(time_utc: TimeLike) -> np.ndarray:
    """UTC time(s) as POSIX seconds (float64 array; scalar input gives a 0-d array).

    Accepts a tz-aware ``datetime`` (or a sequence of them), ``numpy.datetime64`` (UTC) or
    POSIX seconds. Naive datetimes are rejected: `sunposition` would read them as local time.
    """
    if isinstance(time_utc, datetime):
        if time_utc.tzinfo is None or time_utc.utcoffset() is None:
            raise ValueError("time_utc: naive datetime; give a tz-aware UTC datetime")
        return np.asarray(time_utc.timestamp(), dtype=np.float64)
    arr = np.asarray(time_utc)
    if arr.dtype.kind == "M":
        # microseconds keep ±290,000 years in int64 and sub-µs is beyond SPA's resolution
        return arr.astype("datetime64[us]").astype(np.int64) * 1e-6
    if arr.dtype == object:
        return np.vectorize(lambda t: float(posix_seconds(t)), otypes=[np.float64])(arr)
    if arr.dtype.kind in "iuf":
        return arr.astype(np.float64)
    raise ValueError(f"time_utc: unsupported type {arr.dtype}")


def delta_t_seconds(time_utc: TimeLike) -> np.ndarray:
    """ΔT = TT − UT1 [s] from the Espenak & Meeus (2006) polynomials (NASA Five Millennium
    Canon of Solar Eclipses), segments 1961–1986, 1986–2005, 2005–2050, 2050–2150 and
    their long-term parabola outside. Within ~1 s of the IERS values 1961–2005; the
    2005–2050 segment runs a few seconds high since (e.g. 74.5 s vs 69.2 s in 2025),
    which is harmless here (see module docstring).
    """
    y = 1970.0 + posix_seconds(time_utc) / _SECONDS_PER_YEAR
    u = (y - 1820.0) / 100.0
    t61, t00 = y - 1975.0, y - 2000.0
    return np.select(
        [y < 1961.0, y < 1986.0, y < 2005.0, y < 2050.0, y < 2150.0],
        [
            -20.0 + 32.0 * u**2,
            45.45 + 1.067 * t61 - t61**2 / 260.0 - t61**3 / 718.0,
            63.86 + 0.3345 * t00 - 0.060374 * t00**2 + 0.0017275 * t00**3
            + 0.000651814 * t00**4 + 0.00002373599 * t00**5,
            62.92 + 0.32217 * t00 + 0.005589 * t00**2,
            -20.0 + 32.0 * u**2 - 0.5628 * (2150.0 - y),
        ],
        default=-20.0 + 32.0 * u**2,
    )


def sun_azimuth_elevation(
    time_utc: TimeLike,
    latitude_deg: ArrayLike,
    longitude_deg: ArrayLike,
    altitude_m: ArrayLike,
    *,
    refraction: bool = False,
    pressure_hpa: float = 1013.25,
    temperature_c: float = 10.0,
    delta_t_s: ArrayLike | None = None,
    dut1_s: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Topocentric sun azimuth and elevation [rad] at a site (WGS-84 lat/lon, height in m).

    Azimuth is the astronomers'/navigators' one: from north, positive towards east
    (clockwise seen from above), in [0, 2π). Note this is *not* the head-frame
    ``atan2(y, x)`` convention; use :func:`sun_direction_enu` for vectors.
    Vectorised over ``time_utc`` (and broadcasts site arrays). ``delta_t_s`` None = the
    :func:`delta_t_seconds` model. Pressure and temperature only matter with refraction.
    """
    t_ut1 = posix_seconds(time_utc) + dut1_s
    if delta_t_s is None:
        delta_t_s = delta_t_seconds(t_ut1)
    # SPA's refraction term (eq. 42) is proportional to pressure: 0 hPa switches it off
    # exactly, whatever the sun's elevation.
    pressure = pressure_hpa if refraction else 0.0
    azimuth, zenith = sunposition.sunposition(
        t_ut1, latitude_deg, longitude_deg, altitude_m,
        temperature=temperature_c, pressure=pressure, delta_t=delta_t_s, radians=True,
    )[:2]
    return np.asarray(azimuth), np.pi / 2.0 - np.asarray(zenith)


def sun_direction_enu(
    time_utc: TimeLike,
    latitude_deg: ArrayLike,
    longitude_deg: ArrayLike,
    altitude_m: ArrayLike,
    **kwargs: Any,
) -> np.ndarray:
    """Unit sun vector(s) in the local ENU frame (x east, y north, z up), shape (..., 3).

    Same arguments and time scales as :func:`sun_azimuth_elevation`.
    """
    azimuth, elevation = sun_azimuth_elevation(
        time_utc, latitude_deg, longitude_deg, altitude_m, **kwargs
    )
    cos_el = np.cos(elevation)
    return np.stack(
        [cos_el * np.sin(azimuth), cos_el * np.cos(azimuth), np.sin(elevation)], axis=-1
    )


KNOT_S = 1.0
"""s between the SPA evaluations of a `SunTrack`: the sun moves ~7e-5 rad/s, so a linear
interpolation between knots 1 s apart is off by a few 1e-9 rad (tested < 1e-8), while the SPA
costs milliseconds a time (sunposition evaluates one time at a time)."""
KNOT_CACHE = 64


class SunTrack:
    """The sun in ENU at one site at any instants: the SPA at knots `origin_s + k · KNOT_S`,
    linearly interpolated, the knots cached (the newest kept: time runs forward). A time on a
    knot is the SPA's own value (renormalised). For the simulator (knots from its start), the sun compass and
    the tools that process recordings, where one SPA per estimate would cost more than the
    estimate."""

    def __init__(self, latitude_deg: float, longitude_deg: float, altitude_m: float,
                 origin_s: float = 0.0) -> None:
        self.site = (float(latitude_deg), float(longitude_deg), float(altitude_m))
        self.origin_s = float(origin_s)
        self._knots: dict[int, np.ndarray] = {}

    def at(self, time_s: ArrayLike) -> np.ndarray:
        """Unit sun vectors (..., 3) at POSIX seconds (...,)."""
        position = (np.asarray(time_s, dtype=float) - self.origin_s) / KNOT_S
        left = np.floor(position).astype(np.int64)
        fraction = position - left
        # A knot only weighs where the time falls between it and the one before.
        wanted = np.unique(np.concatenate([left.ravel(), (left + 1)[fraction > 0.0]]))
        missing = [int(k) for k in wanted if int(k) not in self._knots]
        if missing:
            suns = sun_direction_enu(self.origin_s + np.array(missing) * KNOT_S, *self.site)
            self._knots.update(zip(missing, np.atleast_2d(suns)))
        table = np.stack([self._knots[int(k)] for k in wanted])
        i = np.searchsorted(wanted, left)
        after = np.minimum(i + 1, len(wanted) - 1)
        f = fraction[..., None]
        sun = np.where(f > 0.0, (1.0 - f) * table[i] + f * table[after], table[i])
        if len(self._knots) > KNOT_CACHE:
            for k in sorted(self._knots)[:-KNOT_CACHE]:
                del self._knots[k]
        return sun / np.linalg.norm(sun, axis=-1, keepdims=True)

    def elevation(self, time_s: float) -> float:
        """The sun's elevation (rad) at POSIX seconds."""
        return math.asin(min(1.0, max(-1.0, float(self.at(time_s)[2]))))
