"""A head's calibration as ordinary node parameters, and back.

The calibrated values are the head's own parameters (``mount_azimuth_deg``,
``mount_elevation_deg``, ``unit_angle_deg``, one value per sensor) plus the per-sensor
``sensor_roll_deg``, ``polarizer_offset_deg``, ``channel_gain_u1``/``_u2`` (factors, 1 = ideal)
and ``channel_offset_u1_v``/``_u2_v``; next to each its ``*_stddev``. The joint covariance of
the errors (SI: rad, relative gain, V) is ``calibration_covariance`` (row-major, over
``calibration_parameter_names``), for sensors ``calibration_sensor_ids``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from polsun_core import calibration as cal
from polsun_core.head import HeadGeometry

FloatArray = NDArray[np.float64]

SENSOR_IDS = "calibration_sensor_ids"
NAMES = "calibration_parameter_names"
COVARIANCE = "calibration_covariance"
STDDEV_SUFFIX = "_stddev"

# parameter, kind (calibration.KINDS), file units per SI unit, value of the ideal head
# (None: the nominal geometry's)
TABLE: tuple[tuple[str, str, float, float | None], ...] = (
    ("mount_azimuth_deg", "mount_azimuth", math.degrees(1.0), None),
    ("mount_elevation_deg", "mount_elevation", math.degrees(1.0), None),
    ("sensor_roll_deg", "roll", math.degrees(1.0), 0.0),
    ("polarizer_offset_deg", "polarizer_offset", math.degrees(1.0), 0.0),
    ("unit_angle_deg", "unit_angle", math.degrees(1.0), None),
    ("channel_gain_u1", "gain_u1", 1.0, 1.0),
    ("channel_gain_u2", "gain_u2", 1.0, 1.0),
    ("channel_offset_u1_v", "offset_u1", 1.0, 0.0),
    ("channel_offset_u2_v", "offset_u2", 1.0, 0.0),
)


@dataclass(frozen=True)
class Calibration:
    """A calibrated head: its geometry as built, the remaining errors on that geometry, and the
    covariance (SI) of the errors over `names` (9 per sensor, calibration.KINDS order)."""

    geometry: HeadGeometry
    errors: cal.SensorErrors
    covariance: FloatArray
    names: tuple[str, ...]


def to_parameters(geometry: HeadGeometry, errors: cal.SensorErrors,
                  covariance: FloatArray) -> dict[str, Any]:
    """Parameter values of a calibration: `errors` relative to the nominal `geometry`, with their
    (9n × 9n, calibration.KINDS order per sensor) covariance."""
    n = geometry.size
    p = n * len(cal.KINDS)
    cov = np.array(covariance, dtype=float)
    if cov.shape != (p, p):
        raise ValueError(f"covariance: expected {p}x{p}, got {cov.shape}")
    matrix = errors.as_matrix().copy()
    absolute = {"mount_azimuth": geometry.mount_azimuth + matrix[:, 0],
                "mount_elevation": geometry.mount_elevation + matrix[:, 1],
                "unit_angle": geometry.unit_angle + matrix[:, 4]}
    # θ beyond ±90° (a zenith sensor tilted past its zenith) is the same frame as
    # (λ + 180°, ±180° − θ) turned half a turn about the view, which no axial angle sees
    over = np.abs(absolute["mount_elevation"]) > 0.5 * math.pi
    sign = np.where(over, -1.0, 1.0)
    absolute["mount_elevation"] = np.where(
        over, np.copysign(math.pi, absolute["mount_elevation"]) - absolute["mount_elevation"],
        absolute["mount_elevation"])
    absolute["mount_azimuth"] = np.where(over, absolute["mount_azimuth"] + math.pi,
                                         absolute["mount_azimuth"])
    absolute["mount_azimuth"] = np.angle(np.exp(1j * absolute["mount_azimuth"]))
    flip = np.ones(p)
    flip[np.arange(n) * len(cal.KINDS) + 1] = sign
    cov = cov * np.outer(flip, flip)
    sd = np.sqrt(np.diag(cov)).reshape(n, len(cal.KINDS))
    values: dict[str, Any] = {}
    for name, kind, scale, ideal in TABLE:
        j = cal.KINDS.index(kind)
        si = absolute[kind] if ideal is None else matrix[:, j] + (ideal / scale)
        values[name] = [float(v) for v in si * scale]
        values[name + STDDEV_SUFFIX] = [float(v) for v in sd[:, j] * scale]
    values[SENSOR_IDS] = [int(i) for i in geometry.sensor_ids]
    values[NAMES] = list(cal.KINDS)
    values[COVARIANCE] = [float(v) for v in cov.ravel()]
    return values


def from_parameters(values: Mapping[str, Any], sensor_ids: Sequence[int]) -> Calibration:
    """The calibration in node parameters, for a head of `sensor_ids`.

    Raises ValueError with one line naming the mismatch when the calibration is of another
    head, or a parameter of the wrong size.
    """
    ids = [int(i) for i in sensor_ids]
    theirs = [int(i) for i in values.get(SENSOR_IDS, [])]
    if theirs != ids:
        raise ValueError(f"{SENSOR_IDS}: the calibration is of sensors {theirs}, this head has "
                         f"sensors {ids}")
    n = len(ids)
    columns = {}
    for name, kind, scale, ideal in TABLE:
        arr = np.asarray(values.get(name, []), dtype=float)
        if arr.shape != (n,) or not np.all(np.isfinite(arr)):
            raise ValueError(f"{name}: expected {n} finite values (one per sensor), got {arr.size}")
        columns[kind] = arr / scale - (0.0 if ideal is None else ideal / scale)
    if list(values.get(NAMES, [])) != list(cal.KINDS):
        raise ValueError(f"{NAMES}: expected {list(cal.KINDS)}, got {list(values.get(NAMES, []))}")
    p = n * len(cal.KINDS)
    cov = np.asarray(values.get(COVARIANCE, []), dtype=float)
    if cov.size != p * p or not np.all(np.isfinite(cov)):
        raise ValueError(f"{COVARIANCE}: expected {p}x{p} = {p * p} finite values, got {cov.size}")
    geometry = HeadGeometry(tuple(ids), columns["mount_azimuth"], columns["mount_elevation"],
                            columns["unit_angle"])
    zeros = np.zeros(n)
    errors = cal.SensorErrors(zeros, zeros, columns["roll"], columns["polarizer_offset"], zeros,
                              np.column_stack([columns["gain_u1"], columns["gain_u2"]]),
                              np.column_stack([columns["offset_u1"], columns["offset_u2"]]))
    names = tuple(f"{kind}[{sid}]" for sid in ids for kind in cal.KINDS)
    return Calibration(geometry, errors, cov.reshape(p, p), names)
