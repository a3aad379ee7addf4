"""What the sun estimator takes and gives: ragged sensor input and the result records.

`SensorOrder` maps a message's sensor list (any order, any subset, unknown ids) onto the
geometry's order, for one cycle or for a block of cycles.  `Estimate` is one cycle's result,
`BatchEstimate` the same fields stacked over many cycles; `BatchEstimate.cycle(k)` gives back
cycle k as an `Estimate`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np

from polsun_core import sensor_model as sm
from polsun_core.head import ChannelStatus
from polsun_core.validation import invalid

Vec = tuple[float, float, float]
_MISSING = int(ChannelStatus.MISSING)  # read once: an enum attribute costs 0.16 us a read


class SensorOrder:
    """A cycle's sensors in geometry order: absent sensors MISSING, unknown ids counted."""

    def __init__(self, sensor_ids: Sequence[int]) -> None:
        self.size = len(sensor_ids)
        self._index = {sid: i for i, sid in enumerate(sensor_ids)}
        self._ids = tuple(sensor_ids)
        """The geometry's ids: a cycle listing exactly these, in this order (the driver's
        configured order), needs no mapping."""

    def cycle(self, sensor_ids: Sequence[int], u1: Sequence[float], u2: Sequence[float],
              status: Sequence[int]) -> tuple[list[float], list[float], list[int], int]:
        """Voltages u1, u2 and channel status in geometry order, and the count of ignored ids.

        Raises ValueError when the four sequences differ in length.
        """
        n = self.size
        if not len(sensor_ids) == len(u1) == len(u2) == len(status):
            invalid("sensor_ids", "sensor_ids, u1, u2 and channel_status must have equal lengths")
        if tuple(sensor_ids) == self._ids:
            return list(map(float, u1)), list(map(float, u2)), list(map(int, status)), 0
        v1 = [math.nan] * n
        v2 = [math.nan] * n
        codes = [_MISSING] * n
        ignored = 0
        index = self._index
        for sid, x1, x2, st in zip(sensor_ids, u1, u2, status):
            i = index.get(sid)
            if i is None:
                ignored += 1
                continue
            v1[i], v2[i], codes[i] = float(x1), float(x2), int(st)
        return v1, v2, codes, ignored

    def padded(self, sensor_id: np.ndarray, u1: np.ndarray, u2: np.ndarray, status: np.ndarray,
               count: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """`cycle` over many cycles given as arrays (N, w) whose row k holds count[k] sensors
        (the rest padding), e.g. decoded from CDR: u1, u2 (N, n), status (N, n) int64, ignored
        (N,) int64. A sensor listed twice in a cycle keeps its last entry, as in `cycle`."""
        cycles, width = np.shape(sensor_id)
        column = np.full(cycles * width, -1, dtype=np.int64)
        listed = (np.arange(width) < np.asarray(count)[:, None]).reshape(-1)
        ids = np.asarray(sensor_id, dtype=np.int64).reshape(-1)
        known = np.zeros(listed.shape, dtype=bool)
        for sid, i in self._index.items():
            match = listed & (ids == sid)
            column[match] = i
            known |= match
        rows = np.repeat(np.arange(cycles), width)
        # Entries in order, so that a repeated sensor's last entry is the one that stays.
        take = np.flatnonzero(known)
        into = (rows[take], column[take])
        v1, v2 = np.full((cycles, self.size), math.nan), np.full((cycles, self.size), math.nan)
        codes = np.full((cycles, self.size), _MISSING, dtype=np.int64)
        v1[into] = np.asarray(u1, dtype=float).reshape(-1)[take]
        v2[into] = np.asarray(u2, dtype=float).reshape(-1)[take]
        codes[into] = np.asarray(status).reshape(-1)[take]
        ignored = (listed & ~known).reshape(cycles, width).sum(axis=1).astype(np.int64)
        return v1, v2, codes, ignored

    def batch(self, cycles: Iterable[tuple[Sequence[int], Sequence[float], Sequence[float], Sequence[int]]]
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """`cycle` over many cycles: u1, u2 (N, n), status (N, n) int64, ignored (N,) int64."""
        rows = [self.cycle(*c) for c in cycles]
        shape = (len(rows), self.size)
        return (np.array([r[0] for r in rows], dtype=float).reshape(shape),
                np.array([r[1] for r in rows], dtype=float).reshape(shape),
                np.array([r[2] for r in rows], dtype=np.int64).reshape(shape),
                np.array([r[3] for r in rows], dtype=np.int64))


@dataclass(frozen=True)
class SensorMeasurement:
    """One sensor of one cycle: phi (rad), its stddev, degree d, E-vector (head frame), use."""

    sensor_id: int
    phi: float
    phi_stddev: float
    degree: float
    e_vector: Vec
    used: bool
    reason: str
    """'' when used, else invalid_voltage, saturated, low_degree, outlier or missing."""


@dataclass(frozen=True)
class Estimate:
    """Sun estimate of one cycle in the head frame."""

    measurements: tuple[SensorMeasurement, ...]
    direction: np.ndarray
    covariance: np.ndarray
    """3x3 row-major float64[9] of the unit vector (rank 2)."""
    azimuth: float
    elevation: float
    azimuth_stddev: float
    elevation_stddev: float
    sensors_used: int
    solver: str
    status: int
    chi2: float
    reciprocal_condition: float
    measurements_used: int
    """Measurements in the solution, including older cycles of the window."""
    epochs_used: int
    sensors_ignored: int
    """Input sensors that are not in the geometry."""


def build_estimate(sensor_ids: Sequence[int], phi: Sequence[float], sigma: Sequence[float],
                   degree: Sequence[float], e_vector: Sequence[Vec], reason: Sequence[int],
                   direction: np.ndarray, covariance: np.ndarray, angles: Sequence[float],
                   solver: str, status: int, chi2: float, rcond: float, measurements_used: int,
                   epochs_used: int, sensors_ignored: int) -> Estimate:
    """The one place an `Estimate` is assembled (per-sensor lists in geometry order, reason
    codes sensor_model.REASON_*; angles = azimuth, elevation and their stddevs).

    The instances are made without running the dataclasses' __init__, which sets each field
    through object.__setattr__ and took a tenth of the fast path's time for the 7 objects of a
    cycle; they have no __post_init__ and no defaults to fill in.
    """
    names, new, none = sm.REASON_NAMES, object.__new__, sm.REASON_NONE
    measurements = []
    for sid, p, sd, d, u, why in zip(sensor_ids, phi, sigma, degree, e_vector, reason):
        # The fields set one by one into the instance's fresh dict, faster than building a
        # dict and copying it in.
        m = new(SensorMeasurement)
        f = m.__dict__
        f["sensor_id"], f["phi"], f["phi_stddev"], f["degree"] = sid, p, sd, d
        f["e_vector"], f["used"], f["reason"] = u, why == none, names[why]
        measurements.append(m)
    az, el, az_sd, el_sd = angles
    estimate = new(Estimate)
    estimate.__dict__.update({
        "measurements": tuple(measurements), "direction": direction, "covariance": covariance,
        "azimuth": az, "elevation": el, "azimuth_stddev": az_sd, "elevation_stddev": el_sd,
        "sensors_used": reason.count(none), "solver": solver, "status": status, "chi2": chi2,
        "reciprocal_condition": rcond, "measurements_used": measurements_used,
        "epochs_used": epochs_used, "sensors_ignored": sensors_ignored})
    return estimate


@dataclass(frozen=True)
class BatchEstimate:
    """`Estimate` fields stacked over N cycles (per-sensor fields (N, n) in geometry order)."""

    phi: np.ndarray
    phi_stddev: np.ndarray
    degree: np.ndarray
    e_vector: np.ndarray
    used: np.ndarray
    reason: np.ndarray
    """Reason codes (sensor_model.REASON_*), names in sensor_model.REASON_NAMES."""
    direction: np.ndarray
    covariance: np.ndarray
    azimuth: np.ndarray
    elevation: np.ndarray
    azimuth_stddev: np.ndarray
    elevation_stddev: np.ndarray
    sensors_used: np.ndarray
    status: np.ndarray
    chi2: np.ndarray
    reciprocal_condition: np.ndarray
    sensors_ignored: np.ndarray
    """Input sensors per cycle that are not in the geometry (0 for input already in its order)."""
    sensor_ids: tuple[int, ...]
    solver: str

    def __len__(self) -> int:
        return int(self.status.shape[0])

    def cycle(self, k: int) -> Estimate:
        """Cycle k as the `Estimate` that `SunEstimator.estimate` gives for it (to rounding)."""
        rows = self._rows
        phi, sigma, degree, e_vec, reason, az, el, az_sd, el_sd, status, chi2, rcond, used, ignored = (
            column[k] for column in rows)
        return build_estimate(
            self.sensor_ids, phi, sigma, degree, [(u[0], u[1], u[2]) for u in e_vec], reason,
            self.direction[k].copy(), self.covariance[k].copy(), (az, el, az_sd, el_sd),
            # One epoch: the batch path runs without the window.
            self.solver, status, chi2, rcond, used, 1, ignored)

    @cached_property
    def _rows(self) -> list[list[Any]]:
        """The arrays `cycle` reads, as Python lists once: per-row conversion costs 10x more."""
        return [getattr(self, name).tolist() for name in (
            "phi", "phi_stddev", "degree", "e_vector", "reason", "azimuth", "elevation",
            "azimuth_stddev", "elevation_stddev", "status", "chi2", "reciprocal_condition",
            "sensors_used", "sensors_ignored")]
