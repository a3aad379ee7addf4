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
from polsun_core import information as info
from polsun_core.attitude import Attitude
from polsun_core.calibration_parameters import Calibration
from polsun_core.geometry import HALF_PI, wrap_half_turn
from polsun_core.head import EstimateStatus, HeadGeometry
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

    def sun_covariance(self, u1: FloatArray, u2: FloatArray, sun: FloatArray,
                       weight: FloatArray) -> FloatArray:
        """The calibration's share (..., 3, 3) of the covariance of the sun `sun` (..., 3) solved
        from measured voltages (..., n) with `weight` (..., n) (0 = not used): its parameters'
        joint covariance through each φ residual's sensitivity and the solution's (ds/dφ)."""
        geometry, errors = self.calibration.geometry, self.calibration.errors
        sens = cal.angle_sensitivity(u1, u2, sun, geometry, errors, self._mount)
        angle_cov = cal.angle_covariance(np.nan_to_num(sens), self.calibration.covariance)
        rows = self._rows
        _, jac, basis = info.residuals(np.zeros(np.shape(weight)), rows[:, 0], rows[:, 1], sun)
        return cal.sun_covariance(jac, np.asarray(weight, dtype=float), basis, angle_cov)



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
    share. That share is linearised through the single-scattering weighted solution; with the
    sky fit (`fit_sky_model`) it is the same first-order term, not the sky fit's own
    sensitivity. One cycle at a time: with window_cycles > 1 the older epochs would share the
    same calibration errors, which this does not propagate, so it is refused.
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
            kernel)
        e = calibration.errors
        self._channels = {sid: (float(e.offset[i, 0]), 1.0 + float(e.gain[i, 0]),
                                float(e.offset[i, 1]), 1.0 + float(e.gain[i, 1]))
                          for i, sid in enumerate(g.sensor_ids)}
        self._index = {sid: i for i, sid in enumerate(g.sensor_ids)}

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
        n = self.geometry.size
        raw1, raw2 = np.full(n, np.nan), np.full(n, np.nan)
        for sid, x1, x2 in zip(sensor_ids, u1, u2):
            i = self._index.get(sid)
            if i is not None:
                raw1[i], raw2[i] = x1, x2
        weight = np.array([1.0 / (m.phi_stddev * m.phi_stddev) if m.used else 0.0 for m in out.measurements])
        measurements = tuple(dataclasses.replace(m, phi=_wrap(m.phi + c))
                             for m, c in zip(out.measurements, self._turn_floats))
        if out.status == EstimateStatus.INSUFFICIENT:
            return dataclasses.replace(out, measurements=measurements)
        cov = out.covariance.reshape(3, 3) + self.head.sun_covariance(raw1, raw2, out.direction, weight)
        az_sd, el_sd = info.azimuth_elevation_stddev(out.direction, cov)
        return dataclasses.replace(out, measurements=measurements, covariance=cov.reshape(9),
                                   azimuth_stddev=float(az_sd), elevation_stddev=float(el_sd))

    def estimate_batch(self, u1: FloatArray, u2: FloatArray, channel_status: NDArray[np.int64],
                       sensors_ignored: NDArray[np.int64] | None = None) -> BatchEstimate:
        """`SunEstimator.estimate_batch` of the calibrated head (columns in geometry order)."""
        c1, c2 = self.head.correct(u1, u2)
        out = self._inner.estimate_batch(c1, c2, channel_status, sensors_ignored)
        weight = np.where(out.used, 1.0 / out.phi_stddev**2, 0.0)
        # cycles without a sun (NaN) get NaN anyway; a placeholder keeps the algebra finite
        direction = np.where(np.isfinite(out.direction), out.direction, (0.0, 0.0, 1.0))
        extra = self.head.sun_covariance(np.asarray(u1, dtype=float), np.asarray(u2, dtype=float),
                                         direction, weight)
        cov = out.covariance.reshape(-1, 3, 3) + extra
        az_sd, el_sd = info.azimuth_elevation_stddev(out.direction, cov)
        return dataclasses.replace(out, phi=wrap_half_turn(out.phi + self._turn),
                                   covariance=cov.reshape(-1, 9), azimuth_stddev=az_sd,
                                   elevation_stddev=el_sd)


def estimator_for(geometry: HeadGeometry, config: EstimatorConfig,
                  calibration: Calibration | None) -> SunEstimator | CalibratedEstimator:
    """The estimator of a head, calibrated when a calibration is given (for the nodes)."""
    if calibration is None:
        return SunEstimator(geometry, config)
    return CalibratedEstimator(calibration, config)
