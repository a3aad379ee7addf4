"""The head's vocabulary, which every other module speaks: its sensor layout and status codes.

`ChannelStatus` is what the driver reports per sensor and cycle, `EstimateStatus` what the
estimator says of a sun estimate; both are the constants of polsun_msgs (SensorChannels and
SunEstimate STATUS_*), checked against the .msg files by test/core/test_head.py.
"""
from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from polsun_core import sensor_model as sm
from polsun_core.geometry import mount_matrix
from polsun_core.validation import invalid, per_sensor


class Status(enum.IntEnum):
    """A status code with the lower-case label that diagnostics and summaries print."""

    @property
    def label(self) -> str:
        return self.name.lower()


class ChannelStatus(Status):
    """Per-sensor status of one cycle (polsun_msgs/SensorChannels STATUS_*)."""

    OK = 0
    MISSING = 1
    """No frame from this sensor in this cycle; u1, u2 are NaN."""
    SATURATED = 2
    INVALID = 3
    """Checksum failure, ADC fault or a value the sensor cannot produce."""


class EstimateStatus(Status):
    """What the estimator says of one sun estimate (polsun_msgs/SunEstimate STATUS_*)."""

    OK = 0
    DEGENERATE = 1
    """The E-vectors do not fix the sun (parallel E-vectors, coplanar views)."""
    INSUFFICIENT = 2
    """Fewer than two usable sensors."""
    AMBIGUOUS = 3
    """The sign of the sun vector cannot be resolved."""


def status_label(code: int) -> str:
    """The label of an estimate status code; an unknown code prints as its number."""
    try:
        return EstimateStatus(code).label
    except ValueError:
        return str(code)


CHANNEL_REASON: tuple[int, ...] = (sm.REASON_NONE, sm.REASON_MISSING, sm.REASON_SATURATED,
                                   sm.REASON_INVALID_VOLTAGE)
"""Why the estimator does not use a sensor, by its ChannelStatus (an unknown code: invalid)."""


@dataclass(frozen=True)
class HeadGeometry:
    """Sensor layout: ids, mount azimuth lambda and elevation theta (rad), unit angle alpha (rad)."""

    sensor_ids: tuple[int, ...]
    mount_azimuth: np.ndarray
    mount_elevation: np.ndarray
    unit_angle: np.ndarray
    rows: np.ndarray = field(init=False, repr=False, compare=False)
    """Mount matrices M_i (n, 3, 3) of seed eq. 10."""

    def __post_init__(self) -> None:
        ids = tuple(int(i) for i in self.sensor_ids)
        az, el, alpha = (np.atleast_1d(np.asarray(v, dtype=float)).copy()
                         for v in (self.mount_azimuth, self.mount_elevation, self.unit_angle))
        _check_head(ids, az, el, alpha, ("mount_azimuth", "mount_elevation", "unit_angle"),
                    0.5 * math.pi)
        for value in (az, el, alpha):
            value.setflags(write=False)
        object.__setattr__(self, "sensor_ids", ids)
        object.__setattr__(self, "mount_azimuth", az)
        object.__setattr__(self, "mount_elevation", el)
        object.__setattr__(self, "unit_angle", alpha)
        m = mount_matrix(az, el)
        m.setflags(write=False)
        object.__setattr__(self, "rows", m)

    @classmethod
    def from_degrees(cls, sensor_ids: Sequence[int], mount_azimuth_deg: Sequence[float],
                     mount_elevation_deg: Sequence[float],
                     unit_angle_deg: float | Sequence[float] = 45.0) -> HeadGeometry:
        """Build from degrees; unit_angle_deg may be one value for all sensors."""
        ids = tuple(sensor_ids)
        az, el = (np.atleast_1d(np.asarray(v, dtype=float))
                  for v in (mount_azimuth_deg, mount_elevation_deg))
        alpha = per_sensor("unit_angle_deg", unit_angle_deg, len(ids))
        _check_head(ids, az, el, alpha,
                    ("mount_azimuth_deg", "mount_elevation_deg", "unit_angle_deg"), 90.0)
        return cls(ids, np.radians(az), np.radians(el), np.radians(alpha))

    @property
    def size(self) -> int:
        return len(self.sensor_ids)


def _check_head(ids: tuple[int, ...], az: np.ndarray, el: np.ndarray, alpha: np.ndarray,
                names: tuple[str, str, str], right_angle: float) -> None:
    """Validate a head layout in degrees (right_angle=90) or radians (right_angle=pi/2)."""
    n = len(ids)
    if n < 1:
        invalid("sensor_ids", "at least one sensor is required")
    if len(set(ids)) != n:
        invalid("sensor_ids", f"ids must be unique, got {list(ids)}")
    for name, value in zip(names, (az, el, alpha)):
        if value.ndim != 1 or value.size != n:
            invalid(name, f"expected {n} values (one per sensor id), got {value.size}")
        if not np.all(np.isfinite(value)):
            invalid(name, f"values must be finite, got {value.tolist()}")
    if np.any(np.abs(el) > right_angle):
        invalid(names[1], f"must be within [-{right_angle:g}, {right_angle:g}], got {el.tolist()}")
    tol = 1e-6 * right_angle / 90.0
    if np.any((alpha <= tol) | (alpha >= right_angle - tol)):
        invalid(names[2], f"must be strictly between 0 and {right_angle:g} (1e-6 deg away), "
                          f"got {alpha.tolist()}")
