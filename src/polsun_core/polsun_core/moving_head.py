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

from collections.abc import Sequence
from typing import NamedTuple, Protocol

import numpy as np

from polsun_core.attitude import Attitude, AttitudeStatus
from polsun_core.calibrated_head import CalibratedEstimator
from polsun_core.ephemeris import SunTrack
from polsun_core.estimate import Estimate
from polsun_core.heading import Heading, HeadingConfig, Tilt, solve_heading
from polsun_core.pipeline import SunEstimator

NS = 1e-9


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


def heading_cycle(direction: Sequence[float], covariance: Sequence[float], stamp: int,
                  attitudes: AttitudeSource, ephemeris: SunTrack, config: HeadingConfig | None = None,
                  waited: bool = False) -> CycleHeading | AttitudeStatus:
    """The compass at an OK estimate's stamp (ns): its sun (head frame) and covariance (9 or
    3×3) levelled with the tilt there (`Attitude.tilt`, the interpolation's error in its
    covariance) against the ephemeris sun; or why there is no tilt (WAIT as in the module
    docstring). The heading's own status says whether it gives a yaw."""
    found = attitudes.at(stamp, extrapolate=waited)
    if isinstance(found, AttitudeStatus):
        return found
    tilt = found.tilt()
    return CycleHeading(solve_heading(np.asarray(direction, dtype=float), np.asarray(covariance, dtype=float),
                                      ephemeris.at(stamp * NS), tilt, config), tilt)
