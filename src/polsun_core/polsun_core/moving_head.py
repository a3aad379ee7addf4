"""One cycle of a head on a moving vehicle, as the nodes, process_bag and bench/vehicle.py run it.

The estimator's cycle (`estimate_cycle`): the head's attitude at the cycle's stamp from an
attitude source (`attitude.AttitudeBuffer`, fed with the IMU's samples), the ephemeris sun's
elevation there for the sign, and `SunEstimator.estimate` with both; the window carries its
older epochs into the current head frame by the relative rotations of those attitudes.
The compass's (`heading_cycle`): the tilt at the estimate's stamp from the same kind of source
and `heading.solve_heading` with the ephemeris sun there.

A live node calls each with `waited=False` first: WAIT means the IMU's sample after the stamp
has not arrived yet, and the node asks again once it has (or, after its wait, with
`waited=True`, which extrapolates up to the source's `max_extrapolation`). Offline every
sample is in, and `waited=True` gives what the live node gave. Without an attitude at the
stamp (a gap, a stale IMU) the cycle is estimated without one: the window starts again.
"""
from __future__ import annotations

from collections import deque
from collections.abc import Callable, Sequence
from typing import Generic, NamedTuple, Protocol, TypeVar

import numpy as np
from numpy.typing import ArrayLike

from polsun_core.attitude import Attitude, AttitudeStatus
from polsun_core.calibrated_head import CalibratedEstimator
from polsun_core.ephemeris import SunTrack
from polsun_core.estimate import Estimate
from polsun_core.heading import Heading, HeadingConfig, Tilt, solve_heading
from polsun_core.pipeline import SunEstimator

NS = 1e-9
SITE_TOLERANCE_DEG = 1e-3
"""A compass's site moves (a fix) by more than this before its ephemeris is made anew: 110 m
move the sun by less than 0.001°, a fraction of the ephemeris's own 1σ."""
T = TypeVar("T")
R = TypeVar("R")


class AttitudeSource(Protocol):
    """The head's attitude at a head stamp (ns), or why there is none: `AttitudeBuffer.at`."""

    def at(self, stamp: int, extrapolate: bool = False) -> Attitude | AttitudeStatus: ...


class CycleEstimate(NamedTuple):
    estimate: Estimate
    attitude: Attitude | AttitudeStatus | None
    """What the source gave for the stamp (None: no source)."""


def estimate_cycle(estimator: SunEstimator | CalibratedEstimator, stamp: int, sensor_ids: Sequence[int],
                   u1: Sequence[float], u2: Sequence[float], status: Sequence[int],
                   attitudes: AttitudeSource | None = None, ephemeris: SunTrack | None = None,
                   waited: bool = False) -> CycleEstimate | AttitudeStatus:
    """The estimator's cycle at head stamp `stamp` (ns), or WAIT (module docstring).

    With an attitude the ephemeris (if given; the stamp must be a real time) gives the sign's
    evidence; without one the hemisphere prior does, and the window is cleared.
    """
    found = None if attitudes is None else attitudes.at(stamp, extrapolate=waited)
    if found is AttitudeStatus.WAIT:
        return AttitudeStatus.WAIT
    attitude = found if isinstance(found, Attitude) else None
    elevation = (ephemeris.elevation(stamp * NS)
                 if attitude is not None and ephemeris is not None and stamp != 0 else None)
    return CycleEstimate(estimator.estimate(sensor_ids, u1, u2, status, attitude, elevation), found)


class CycleHeading(NamedTuple):
    heading: Heading
    tilt: Tilt


def heading_cycle(direction: ArrayLike, covariance: ArrayLike, stamp: int,
                  attitudes: AttitudeSource, ephemeris: SunTrack, config: HeadingConfig | None = None,
                  waited: bool = False) -> CycleHeading | AttitudeStatus:
    """The compass at an OK estimate's stamp (ns): its sun (head frame) and covariance (9 or
    3×3) levelled with the tilt there (`Attitude.tilt`, the interpolation's error in its
    covariance) against the ephemeris sun; or why there is no tilt (WAIT as in the module
    docstring). The heading's own status says whether it gives a yaw."""
    found = attitudes.at(stamp, extrapolate=waited)
    if isinstance(found, AttitudeStatus):
        return found
    return heading_with(direction, covariance, stamp, found.tilt(), ephemeris, config)


def heading_with(direction: ArrayLike, covariance: ArrayLike, stamp: int, tilt: Tilt,
                 ephemeris: SunTrack, config: HeadingConfig | None = None) -> CycleHeading:
    """The compass at a stamp (ns) with a tilt given (a level head's, the parameters')."""
    return CycleHeading(solve_heading(np.asarray(direction, dtype=float), np.asarray(covariance, dtype=float),
                                      ephemeris.at(stamp * NS), tilt, config), tilt)


class Compass:
    """The sun compass of one head, as the heading node and process_bag run it: the site (the
    parameters', then each fix's), the ephemeris there, and the tilt, from an attitude source
    (the IMU's samples) or given (`tilt`: the parameters')."""

    def __init__(self, site: tuple[float, float, float], config: HeadingConfig,
                 tilt: Tilt | None = None, attitudes: AttitudeSource | None = None) -> None:
        if (tilt is None) == (attitudes is None):
            raise ValueError("tilt: give a tilt or an attitude source, not both or neither")
        self.config, self.tilt, self.attitudes = config, tilt, attitudes
        self.site = site
        self.sun = SunTrack(*site)

    def move_to(self, latitude_deg: float, longitude_deg: float, altitude_m: float) -> None:
        """A new site (a fix); the ephemeris follows it once it has moved SITE_TOLERANCE_DEG."""
        self.site = (latitude_deg, longitude_deg, altitude_m)
        lat, lon, _ = self.sun.site
        if abs(latitude_deg - lat) > SITE_TOLERANCE_DEG or abs(longitude_deg - lon) > SITE_TOLERANCE_DEG:
            self.sun = SunTrack(*self.site)

    def heading(self, direction: ArrayLike, covariance: ArrayLike, stamp: int,
                waited: bool = False) -> CycleHeading | AttitudeStatus:
        """`heading_cycle` or `heading_with` the given tilt."""
        if self.attitudes is None:
            assert self.tilt is not None
            return heading_with(direction, covariance, stamp, self.tilt, self.sun, self.config)
        return heading_cycle(direction, covariance, stamp, self.attitudes, self.sun, self.config, waited)


class Waiting(Generic[T]):
    """What waits, in arrival order, for the attitude sample after its stamp (the attitude and
    the data come in no fixed order). `release` tries each in turn, oldest first, until one
    must still WAIT; an item that has waited `wait_s` (on the caller's clock: the wall clock
    live, the log time offline, so that both give the same results) is tried with
    `waited=True`, which never waits."""

    def __init__(self, wait_s: float) -> None:
        self.wait_s = wait_s
        self._items: deque[tuple[T, float]] = deque()

    def __len__(self) -> int:
        return len(self._items)

    def add(self, item: T, now: float) -> None:
        self._items.append((item, now))

    def release(self, now: float, attempt: Callable[[T, bool], R | AttitudeStatus]) -> list[tuple[T, R]]:
        """(item, result) of every item released now, in order."""
        done: list[tuple[T, R]] = []
        while self._items:
            item, arrived = self._items[0]
            result = attempt(item, now - arrived >= self.wait_s)
            if result is AttitudeStatus.WAIT:
                break
            self._items.popleft()
            done.append((item, result))  # type: ignore[arg-type]
        return done
