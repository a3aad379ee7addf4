"""A calibration as the estimator uses it: corrected voltages, the kernels' inputs, and the
calibration's own share of the sun's covariance.

With the calibrated geometry (mounts and α_i from the calibration's parameters), what is left
of :class:`polsun_core.calibration.SensorErrors` is per sensor a roll ρ, the first pair's
offset δ, and per channel a gain and an offset. The inversion of :func:`calibration.inverse`
is then exactly the ideal one on corrected voltages (U − b)/(1 + g) with unit angle α − δ,
giving ψ = φ + δ − ρ; and ψ measured in frames turned by c = ρ − δ about each view axis is φ
in the mounts. So the kernels run unchanged on `rows` (the frames turned by c), `unit_angle`
(α − δ) and the corrected voltages; only the covariance gains a term.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from polsun_core import calibration as cal
from polsun_core import information as info
from polsun_core.calibration_parameters import Calibration

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class CalibratedHead:
    """The estimator's view of a calibration (see the module docstring)."""

    calibration: Calibration

    def __post_init__(self) -> None:
        e = self.calibration.errors
        if np.any(e.mount_azimuth) or np.any(e.mount_elevation) or np.any(e.unit_angle):
            raise ValueError("calibration: mounts and unit angles belong in its geometry")

    @property
    def turn(self) -> FloatArray:
        """c = ρ − δ (n,): how far each sensor's frame is turned about its view axis."""
        e = self.calibration.errors
        return np.asarray(e.roll - e.polarizer_offset)

    def rows(self) -> FloatArray:
        """Frames (n, 3, 3) turned by c: a' = cos c a + sin c b, b' = −sin c a + cos c b, z."""
        rows = np.array(self.calibration.geometry.rows, dtype=float)
        c = self.turn[:, None]
        a, b = rows[:, 0].copy(), rows[:, 1].copy()
        rows[:, 0] = np.cos(c) * a + np.sin(c) * b
        rows[:, 1] = -np.sin(c) * a + np.cos(c) * b
        return rows

    def unit_angle(self) -> FloatArray:
        return np.asarray(self.calibration.geometry.unit_angle - self.calibration.errors.polarizer_offset)

    def noise(self, voltage_stddev: FloatArray) -> FloatArray:
        """σ per sensor of the corrected voltages: σ / √((1 + g1)(1 + g2)) (the two channels'
        gains differ by a few per cent, so σ_φ is right to a fraction of that)."""
        g = 1.0 + self.calibration.errors.gain
        return np.asarray(np.asarray(voltage_stddev) / np.sqrt(g[:, 0] * g[:, 1]))

    def correct(self, u1: FloatArray, u2: FloatArray) -> tuple[FloatArray, FloatArray]:
        """(U − b) / (1 + g) per channel, (..., n)."""
        e = self.calibration.errors
        return ((np.asarray(u1, dtype=float) - e.offset[:, 0]) / (1.0 + e.gain[:, 0]),
                (np.asarray(u2, dtype=float) - e.offset[:, 1]) / (1.0 + e.gain[:, 1]))

    def correct_floats(self, u1: Sequence[float], u2: Sequence[float]) -> tuple[list[float], list[float]]:
        """`correct` for one cycle of plain floats (the fast path); the same arithmetic."""
        c1, c2 = self.correct(np.asarray(u1, dtype=float), np.asarray(u2, dtype=float))
        return c1.tolist(), c2.tolist()

    def sun_covariance(self, u1: FloatArray, u2: FloatArray, sun: FloatArray,
                       weight: FloatArray) -> FloatArray:
        """The calibration's share (..., 3, 3) of the covariance of the sun `sun` (..., 3) solved
        from measured voltages (..., n) with `weight` (..., n) (0 = not used): its parameters'
        joint covariance through each φ residual's sensitivity and the solution's (ds/dφ)."""
        geometry, errors = self.calibration.geometry, self.calibration.errors
        sens = cal.angle_sensitivity(u1, u2, sun, geometry, errors)
        angle_cov = cal.angle_covariance(np.nan_to_num(sens), self.calibration.covariance)
        rows = self.rows()
        _, jac, basis = info.residuals(np.zeros(np.shape(weight)), rows[:, 0], rows[:, 1], sun)
        return cal.sun_covariance(jac, np.asarray(weight, dtype=float), basis, angle_cov)

