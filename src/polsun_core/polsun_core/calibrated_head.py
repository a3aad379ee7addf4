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

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from polsun_core import calibration as cal
from polsun_core.attitude import Attitude
from polsun_core.calibration_parameters import Calibration
from polsun_core.geometry import HALF_PI, wrap_half_turn
from polsun_core.head import HeadGeometry
from polsun_core.model_error import ModelErrorState
from polsun_core.pipeline import BatchEstimate, Estimate, EstimatorConfig, SunEstimator
from polsun_core.sky_fit import SkyFitState
from polsun_core.validation import invalid

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class CalibratedHead:
    """The estimator's view of a calibration (see the module docstring)."""

    calibration: Calibration
    _mount: FloatArray = field(init=False, repr=False, compare=False)
    _rows: FloatArray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        e = self.calibration.errors
        if np.any(e.mount_azimuth) or np.any(e.mount_elevation) or np.any(e.unit_angle):
            raise ValueError("calibration: mounts and unit angles belong in its geometry")
        # constant for a calibration: computed once, not per cycle
        object.__setattr__(self, "_mount", cal.mount_rows(self.calibration.geometry, e))
        object.__setattr__(self, "_rows", self._turned_rows())

    @property
    def turn(self) -> FloatArray:
        """c = ρ − δ (n,): how far each sensor's frame is turned about its view axis."""
        e = self.calibration.errors
        return np.asarray(e.roll - e.polarizer_offset)

    def rows(self) -> FloatArray:
        """Frames (n, 3, 3) turned by c: a' = cos c a + sin c b, b' = −sin c a + cos c b, z."""
        return np.array(self._rows)

    def _turned_rows(self) -> FloatArray:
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

    def angle_covariance(self, u1: FloatArray, u2: FloatArray, sun: FloatArray) -> FloatArray:
        """sky_kernel.SharedErrors: the covariance (..., n, n) of the φ errors the calibration's own
        uncertainty leaves in corrected voltages (..., n) (`correct`'s), for suns (..., 3): its
        parameters' joint covariance through each φ residual's sensitivity."""
        e = self.calibration.errors
        raw1 = np.asarray(u1, dtype=float) * (1.0 + e.gain[:, 0]) + e.offset[:, 0]
        raw2 = np.asarray(u2, dtype=float) * (1.0 + e.gain[:, 1]) + e.offset[:, 1]
        sens = cal.angle_sensitivity(raw1, raw2, sun, self.calibration.geometry, e, self._mount)
        return cal.angle_covariance(np.nan_to_num(sens), self.calibration.covariance)


def _wrap(angle: float) -> float:
    """geometry.wrap_half_turn on a float, the same arithmetic (NaN stays NaN)."""
    return HALF_PI - (HALF_PI - angle) % math.pi


@dataclass(frozen=True)
class TurnedGeometry(HeadGeometry):
    """A head geometry whose sensor frames are turned about their view axes by `turn` (rad)."""

    turn: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        super().__post_init__()
        rows = np.array(self.rows)
        c = np.broadcast_to(np.asarray(self.turn, dtype=float), (self.size,))[:, None]
        a, b = rows[:, 0].copy(), rows[:, 1].copy()
        rows[:, 0] = np.cos(c) * a + np.sin(c) * b
        rows[:, 1] = -np.sin(c) * a + np.cos(c) * b
        rows.setflags(write=False)
        object.__setattr__(self, "rows", rows)


class CalibratedEstimator:
    """`SunEstimator` of a calibrated head: the calibration applied before the inversion (the
    kernels see corrected voltages, turned frames and α − δ, in the fast and the array path
    alike) and its own uncertainty added to each estimate's covariance.

    The published φ of each sensor is in its mounts (ψ + c); its σ is the noise's alone, the
    calibration's share is in the sun's covariance, with the correlations of what the sensors
    share: the calibration is the inner estimator's shared errors (sky_kernel.SharedErrors,
    `CalibratedHead.angle_covariance`). The estimator carries them through its own solution's
    sensitivity into the covariance before it decides the sign, and expects the χ² they leave
    in its residuals, so neither the sky fit's covariance inflation nor the single-scattering
    model-error check counts a poor calibration a second time. One cycle at a time: with
    window_cycles > 1 the older epochs would share the same calibration errors, which this
    does not propagate, so it is refused.
    """

    def __init__(self, calibration: Calibration, config: EstimatorConfig | None = None,
                 kernel: str = "auto") -> None:
        """kernel: as for SunEstimator (`fast` / `arrays` for every cycle, the tests compare them)."""
        config = config or EstimatorConfig()
        if config.window_cycles != 1:
            invalid("window_cycles", "must be 1 with a calibration (its errors are common to "
                                     f"every epoch of a window), got {config.window_cycles}")
        self.head = CalibratedHead(calibration)
        self.geometry = calibration.geometry
        self.config = config
        g = self.geometry
        noise = np.broadcast_to(np.atleast_1d(np.asarray(config.voltage_noise_stddev, dtype=float)),
                                (g.size,))
        self._turn = self.head.turn
        self._turn_floats = self._turn.tolist()
        self._inner = SunEstimator(
            TurnedGeometry(g.sensor_ids, g.mount_azimuth, g.mount_elevation, self.head.unit_angle(),
                           turn=self._turn),
            dataclasses.replace(config, voltage_noise_stddev=tuple(self.head.noise(noise).tolist())),
            kernel, self.head)
        e = calibration.errors
        self._channels = {sid: (float(e.offset[i, 0]), 1.0 + float(e.gain[i, 0]),
                                float(e.offset[i, 1]), 1.0 + float(e.gain[i, 1]))
                          for i, sid in enumerate(g.sensor_ids)}

    def reset(self) -> None:
        self._inner.reset()

    def sky_state(self) -> SkyFitState | None:
        """The inner estimator's sky fit state (see SunEstimator.sky_state)."""
        return self._inner.sky_state()

    def model_error_state(self) -> ModelErrorState | None:
        """The inner estimator's model-error check (see SunEstimator.model_error_state)."""
        return self._inner.model_error_state()

    def estimate(self, sensor_ids: Sequence[int], u1: Sequence[float], u2: Sequence[float],
                 channel_status: Sequence[int], attitude: Attitude | Sequence[float] | None = None,
                 sun_elevation: float | None = None) -> Estimate:
        """`SunEstimator.estimate` of the calibrated head (the attitude only for its sign's
        continuity: no window; sun_elevation as there, the ephemeris' evidence of the sign)."""
        channels = self._channels
        c1, c2 = [], []
        for sid, x1, x2 in zip(sensor_ids, u1, u2):
            b1, g1, b2, g2 = channels.get(sid, (0.0, 1.0, 0.0, 1.0))  # unknown ids are ignored
            c1.append((x1 - b1) / g1)
            c2.append((x2 - b2) / g2)
        out = self._inner.estimate(sensor_ids, c1, c2, channel_status, attitude, sun_elevation)
        measurements = tuple(dataclasses.replace(m, phi=_wrap(m.phi + c))
                             for m, c in zip(out.measurements, self._turn_floats))
        return dataclasses.replace(out, measurements=measurements)

    def estimate_batch(self, u1: FloatArray, u2: FloatArray, channel_status: NDArray[np.int64],
                       sensors_ignored: NDArray[np.int64] | None = None) -> BatchEstimate:
        """`SunEstimator.estimate_batch` of the calibrated head (columns in geometry order)."""
        c1, c2 = self.head.correct(u1, u2)
        out = self._inner.estimate_batch(c1, c2, channel_status, sensors_ignored)
        return dataclasses.replace(out, phi=wrap_half_turn(out.phi + self._turn))


def estimator_for(geometry: HeadGeometry, config: EstimatorConfig,
                  calibration: Calibration | None) -> SunEstimator | CalibratedEstimator:
    """The estimator of a head, calibrated when a calibration is given (for the nodes)."""
    if calibration is None:
        return SunEstimator(geometry, config)
    return CalibratedEstimator(calibration, config)
