"""Voltages of one cycle (or a batch of cycles) -> polarization measurements -> sun estimate.

Stages: sensor-model inversion and gating (channel status, rails, d >= 1, low degree), optional
multi-epoch window (needs the head orientation), solver, chi-squared outlier rejection,
degeneracy test on the Fisher information, sign (hemisphere prior + continuity).
`SunEstimator.estimate` handles one cycle through the plain-Python fast path
(polsun_core.fast_cycle; numpy's per-call overhead dominates a single small cycle);
`estimate_batch` runs the array code, the reference implementation, over many cycles at once
for bag processing.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np

from polsun_core import fast_cycle as fc
from polsun_core import information as info
from polsun_core import sensor_model as sm
from polsun_core.geometry import azimuth_elevation, matrix_from_quaternion
from polsun_core.head import CHANNEL_REASON, ChannelStatus, EstimateStatus, HeadGeometry
from polsun_core.solvers import SOLVERS, e_vectors, solve
from polsun_core.validation import invalid

# Temporary names for the head's vocabulary (polsun_core.head), until the estimator's body is
# rewritten against the enums.
STATUS_OK = EstimateStatus.OK
STATUS_DEGENERATE = EstimateStatus.DEGENERATE
STATUS_INSUFFICIENT = EstimateStatus.INSUFFICIENT
STATUS_AMBIGUOUS = EstimateStatus.AMBIGUOUS
CHANNEL_OK = ChannelStatus.OK
CHANNEL_MISSING = ChannelStatus.MISSING
CHANNEL_INVALID = ChannelStatus.INVALID
_CHANNEL_REASON = np.array(CHANNEL_REASON)
_fail = invalid
_MIN_RESIDUAL_DOF_FOR_TEST = 2  # chi2 test from 4 measurements: dof = n - 2 >= 2


@dataclass(frozen=True)
class EstimatorConfig:
    """Estimator settings (radians); every field is validated on construction."""

    solver: str = "ml"
    min_degree_of_polarization: float = 0.05
    voltage_noise_stddev: float | tuple[float, ...] = 0.005
    """Channel noise stddev (V), one value or one per sensor of the geometry."""
    window_cycles: int = 1
    """Cycles fused (current + K-1 older); needs orientation input, else only the current one."""
    hemisphere_prior_axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    degeneracy_threshold: float = 1e-3
    """Minimum lambda_min / lambda_max of the Fisher information; below it: DEGENERATE."""
    chi2_significance: float = 1e-3
    horizon_margin: float = math.radians(2.0)
    """The prior decides the sign only if the sun is this far from the prior's great circle."""
    continuity_max_angle: float = math.radians(30.0)
    """The last good estimate decides the sign only if within this angle of +-(new estimate)."""

    def __post_init__(self) -> None:
        if self.solver not in SOLVERS:
            _fail("solver", f"unknown solver {self.solver!r}, expected one of {sorted(SOLVERS)}")
        if not 0.0 <= self.min_degree_of_polarization < 1.0:
            _fail("min_degree_of_polarization", f"must be in [0, 1), got {self.min_degree_of_polarization}")
        noise = np.atleast_1d(np.asarray(self.voltage_noise_stddev, dtype=float))
        if noise.ndim != 1 or noise.size == 0 or not np.all(np.isfinite(noise) & (noise > 0.0)):
            _fail("voltage_noise_stddev", f"must be positive finite volts, got {self.voltage_noise_stddev}")
        if isinstance(self.window_cycles, bool) or not isinstance(self.window_cycles, int) \
                or self.window_cycles < 1:
            _fail("window_cycles", f"must be an integer >= 1, got {self.window_cycles!r}")
        axis = np.asarray(self.hemisphere_prior_axis, dtype=float)
        if axis.shape != (3,) or not np.all(np.isfinite(axis)) or not np.linalg.norm(axis) > 0.0:
            _fail("hemisphere_prior_axis",
                  f"must be a finite non-zero 3-vector, got {self.hemisphere_prior_axis}")
        if not 0.0 < self.degeneracy_threshold < 1.0:
            _fail("degeneracy_threshold", f"must be in (0, 1), got {self.degeneracy_threshold}")
        if not 0.0 < self.chi2_significance < 1.0:
            _fail("chi2_significance", f"must be in (0, 1), got {self.chi2_significance}")
        if not 0.0 <= self.horizon_margin < 0.5 * math.pi:
            _fail("horizon_margin", f"must be in [0, pi/2) rad, got {self.horizon_margin}")
        if not 0.0 < self.continuity_max_angle < 0.5 * math.pi:
            _fail("continuity_max_angle", f"must be in (0, pi/2) rad, got {self.continuity_max_angle}")


@dataclass(frozen=True)
class SensorMeasurement:
    """One sensor of one cycle: phi (rad), its stddev, degree d, E-vector (head frame), use."""

    sensor_id: int
    phi: float
    phi_stddev: float
    degree: float
    e_vector: tuple[float, float, float]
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


def _new(cls: type, **fields: object) -> object:
    """Instance of a frozen dataclass without running its __init__, which sets each field through
    object.__setattr__ and is a tenth of the fast path's time for the 7 objects of a cycle.
    Only for classes whose __init__ does nothing else (no __post_init__, no defaults needed)."""
    obj = object.__new__(cls)
    obj.__dict__.update(fields)
    return obj


@dataclass
class _Epoch:
    """Gated measurements of an older cycle, rows in the fixed frame (plain floats)."""

    a: list[tuple[float, float, float]]
    b: list[tuple[float, float, float]]
    z: list[tuple[float, float, float]]
    """View directions a x b, for the fast path."""
    phi: list[float]
    weight: list[float]


FAST_PATH_MAX_MEASUREMENTS = 300
"""Measurements in one cycle (sensors x window epochs) up to which `estimate` uses the
plain-Python fast path (polsun_core.fast_cycle); beyond it the numpy array code is faster
(both take about 4 ms a cycle at 300, bench/estimator_throughput.py)."""


BATCH_CHUNK_ELEMENTS = 65536
"""Cycles x sensors that `estimate_batch` processes at a time: fresh large temporaries cost
page faults and cache misses.  The results depend on it only through BLAS rounding."""


class SunEstimator:
    """Per-cycle sun estimator; keeps the last good estimate and the multi-epoch window."""

    def __init__(self, geometry: HeadGeometry, config: EstimatorConfig | None = None) -> None:
        self.geometry = geometry
        self.config = config or EstimatorConfig()
        noise = np.atleast_1d(np.asarray(self.config.voltage_noise_stddev, dtype=float))
        if noise.size not in (1, geometry.size):
            _fail("voltage_noise_stddev", f"expected 1 or {geometry.size} values, got {noise.size}")
        self._noise = np.broadcast_to(noise, (geometry.size,)).copy()
        self._index = {sid: i for i, sid in enumerate(geometry.sensor_ids)}
        axis = np.asarray(self.config.hemisphere_prior_axis, dtype=float)
        self._axis = axis / np.linalg.norm(axis)
        self._sin_margin = math.sin(self.config.horizon_margin)
        self._cos_continuity = math.cos(self.config.continuity_max_angle)
        self._chi2_limits = np.zeros(0)
        self._chi2_floats: list[float] = []
        # Per-sensor constants of the fast path as floats; cos/sin 2alpha from numpy so both
        # paths start from the same bits.
        rows = geometry.rows
        self._fast_a = [tuple(r) for r in rows[:, 0].tolist()]
        self._fast_b = [tuple(r) for r in rows[:, 1].tolist()]
        self._fast_z = [tuple(r) for r in rows[:, 2].tolist()]
        self._fast_geometry = [a + b + z for a, b, z in zip(self._fast_a, self._fast_b, self._fast_z)]
        self._fast_sensors = list(zip(np.cos(2.0 * geometry.unit_angle).tolist(),
                                      np.sin(2.0 * geometry.unit_angle).tolist(), self._noise.tolist()))
        self._fast_axis = tuple(self._axis.tolist())
        self._last_good: tuple[float, float, float] | None = None
        self._last_rotation: tuple | None = None
        self._window: deque[_Epoch] = deque(maxlen=self.config.window_cycles - 1)

    def reset(self) -> None:
        """Forget the last good estimate and the window."""
        self._last_good = None
        self._last_rotation = None
        self._window.clear()

    # ----------------------------------------------------------------- one cycle
    def estimate(self, sensor_ids: Sequence[int], u1: Sequence[float], u2: Sequence[float],
                 channel_status: Sequence[int], orientation: Sequence[float] | None = None) -> Estimate:
        """Estimate the sun from one cycle; orientation = quaternion (x, y, z, w) head -> fixed.

        Runs polsun_core.fast_cycle (same results as the array code, test_fast_cycle.py), or
        the array code itself beyond FAST_PATH_MAX_MEASUREMENTS.
        """
        if orientation is None:
            self._window.clear()
        older = sum(len(e.phi) for e in self._window) if self._window else 0
        if self.geometry.size + older > FAST_PATH_MAX_MEASUREMENTS:
            return self._estimate_arrays(sensor_ids, u1, u2, channel_status, orientation)
        v1, v2, status, ignored = self._gather(sensor_ids, u1, u2, channel_status)
        rotation = None if orientation is None else fc.matrix_from_quaternion(orientation)
        min_degree = self.config.min_degree_of_polarization
        measure = fc.measure_sensor
        phi, sigma, degree, reason, weight = [], [], [], [], []
        for x1, x2, st, (cos2a, sin2a, noise) in zip(v1, v2, status, self._fast_sensors):
            p, sd, d, why = measure(x1, x2, st, cos2a, sin2a, noise, min_degree)
            phi.append(p)
            sigma.append(sd)
            degree.append(d)
            reason.append(why)
            weight.append(1.0 / (sd * sd) if why == sm.REASON_NONE else 0.0)
        e_vec = [fc.e_vector(ai, bi, p) for ai, bi, p in zip(self._fast_a, self._fast_b, phi)]
        meas = [(*g, p, wi) for g, p, wi in zip(self._fast_geometry, phi, weight)]
        u = list(e_vec)
        if rotation is not None:
            # Older E-vector constraints rotated into the current head frame: u_now = R_now^T R_k u_k.
            for e in self._window:
                ea = [fc.rotate_transposed(rotation, v) for v in e.a]
                eb = [fc.rotate_transposed(rotation, v) for v in e.b]
                ez = [fc.rotate_transposed(rotation, v) for v in e.z]
                meas += fc.pack(ea, eb, ez, e.phi, e.weight)
                u += [fc.e_vector(ai, bi, p) for ai, bi, p in zip(ea, eb, e.phi)]
        s, used, f, chi2, basis, rejected = fc.solve_outliers(self.config.solver, meas, u,
                                                              self._chi2_list(len(meas) + 1))
        for k in rejected:
            if k < len(reason):
                reason[k] = sm.REASON_OUTLIER
        count = len(used)
        rcond = fc.reciprocal_condition(*f)
        status_code = (STATUS_INSUFFICIENT if count < 2 else
                       STATUS_DEGENERATE if rcond < self.config.degeneracy_threshold else STATUS_OK)
        prior_dot = s[0] * self._fast_axis[0] + s[1] * self._fast_axis[1] + s[2] * self._fast_axis[2]
        sign = -1.0 if prior_dot < 0.0 else 1.0
        if status_code == STATUS_OK:
            # pipeline._signs for one candidate cycle: continuity, else the prior, else AMBIGUOUS.
            ref = self._last_good
            if ref is not None and rotation is not None and self._last_rotation is not None:
                ref = fc.rotate_transposed(rotation, fc.rotate(self._last_rotation, ref))
            dot = math.nan if ref is None else s[0] * ref[0] + s[1] * ref[1] + s[2] * ref[2]
            if abs(dot) >= self._cos_continuity:
                sign = -1.0 if dot < 0.0 else 1.0
            elif not abs(prior_dot) >= self._sin_margin:
                status_code = STATUS_AMBIGUOUS
        if status_code == STATUS_INSUFFICIENT:
            s, cov, chi2 = (math.nan,) * 3, [math.nan] * 9, math.nan
        else:
            s = (sign * s[0], sign * s[1], sign * s[2])
            cov = fc.covariance(basis, f)
        az, el, az_sd, el_sd = fc.azimuth_elevation(s, cov)
        return self._finish(phi, sigma, degree, weight, reason, e_vec, rotation,
                            (s, cov, az, el, az_sd, el_sd, status_code, chi2, rcond, count),
                            1 + (len(self._window) if rotation is not None else 0), ignored)

    def _estimate_arrays(self, sensor_ids: Sequence[int], u1: Sequence[float], u2: Sequence[float],
                         channel_status: Sequence[int], orientation: Sequence[float] | None = None
                         ) -> Estimate:
        """`estimate` through the numpy array code: the reference of the fast path, and faster
        than it for very large windows (FAST_PATH_MAX_MEASUREMENTS)."""
        v1, v2, status, ignored = self._gather(sensor_ids, u1, u2, channel_status)
        phi, sigma, degree, reason = self._measure(np.array([v1]), np.array([v2]),
                                                   np.array([status], dtype=np.int64))
        weight = np.where(reason == sm.REASON_NONE, 1.0 / sigma**2, 0.0)
        rows = self.geometry.rows
        a, b, ph, w = rows[:, 0][None], rows[:, 1][None], phi, weight

        rotation = None if orientation is None else matrix_from_quaternion(orientation)
        if rotation is None:
            self._window.clear()
        epochs = 1
        if rotation is not None and self._window:
            # Older E-vector constraints rotated into the current head frame: u_now = R_now^T R_k u_k.
            a = np.concatenate([a[0]] + [np.reshape(e.a, (-1, 3)) @ rotation for e in self._window])[None]
            b = np.concatenate([b[0]] + [np.reshape(e.b, (-1, 3)) @ rotation for e in self._window])[None]
            ph = np.concatenate([phi[0]] + [e.phi for e in self._window])[None]
            w = np.concatenate([weight[0]] + [e.weight for e in self._window])[None]
            epochs += len(self._window)

        result = self._solve(a, b, ph, w, self._reference(rotation))
        reason = np.where(result["outlier"][0, :self.geometry.size], sm.REASON_OUTLIER, reason[0])
        e_vec = e_vectors(rows[:, 0], rows[:, 1], phi[0])
        scalars = tuple(result[k][0].tolist() for k in ("direction", "covariance", "azimuth", "elevation",
                                                         "azimuth_stddev", "elevation_stddev", "status",
                                                         "chi2", "rcond", "count"))
        return self._finish(phi[0].tolist(), sigma[0].tolist(), degree[0].tolist(), weight[0].tolist(),
                            reason.tolist(), [tuple(v) for v in e_vec.tolist()],
                            None if rotation is None else tuple(map(tuple, rotation.tolist())),
                            scalars, epochs, ignored)

    def _gather(self, sensor_ids: Sequence[int], u1: Sequence[float], u2: Sequence[float],
                channel_status: Sequence[int]) -> tuple[list[float], list[float], list[int], int]:
        """Voltages and channel status of one cycle in geometry order; sensors not in it are MISSING."""
        n = self.geometry.size
        if not len(sensor_ids) == len(u1) == len(u2) == len(channel_status):
            _fail("sensor_ids", "sensor_ids, u1, u2 and channel_status must have equal lengths")
        v1 = [math.nan] * n
        v2 = [math.nan] * n
        status = [CHANNEL_MISSING] * n
        ignored = 0
        for sid, x1, x2, st in zip(sensor_ids, u1, u2, channel_status):
            i = self._index.get(sid)
            if i is None:
                ignored += 1
                continue
            v1[i], v2[i], status[i] = float(x1), float(x2), int(st)
        return v1, v2, status, ignored

    def _finish(self, phi: list[float], sigma: list[float], degree: list[float], weight: list[float],
                reason: list[int], e_vec: list[tuple[float, float, float]], rotation: tuple | None,
                result: tuple, epochs: int, ignored: int) -> Estimate:
        """Shared tail of both one-cycle paths: window and continuity state, the Estimate."""
        s, cov, az, el, az_sd, el_sd, status, chi2, rcond, count = result
        if rotation is not None:
            keep = [i for i, wi in enumerate(weight) if wi > 0.0]
            self._window.appendleft(_Epoch([fc.rotate(rotation, self._fast_a[i]) for i in keep],
                                           [fc.rotate(rotation, self._fast_b[i]) for i in keep],
                                           [fc.rotate(rotation, self._fast_z[i]) for i in keep],
                                           [phi[i] for i in keep], [weight[i] for i in keep]))
        if status == STATUS_OK:
            self._last_good = tuple(s)
            self._last_rotation = rotation
        names = sm.REASON_NAMES
        measurements = tuple([
            _new(SensorMeasurement, sensor_id=sid, phi=p, phi_stddev=sd, degree=d, e_vector=u,
                 used=why == sm.REASON_NONE, reason=names[why])
            for sid, p, sd, d, u, why in zip(self.geometry.sensor_ids, phi, sigma, degree, e_vec, reason)])
        return _new(
            Estimate, measurements=measurements, direction=np.array(s), covariance=np.array(cov),
            azimuth=az, elevation=el, azimuth_stddev=az_sd, elevation_stddev=el_sd,
            sensors_used=reason.count(sm.REASON_NONE), solver=self.config.solver, status=status,
            chi2=chi2, reciprocal_condition=rcond, measurements_used=count, epochs_used=epochs,
            sensors_ignored=ignored,
        )

    # ----------------------------------------------------------------- many cycles
    def estimate_batch(self, u1: np.ndarray, u2: np.ndarray, channel_status: np.ndarray) -> BatchEstimate:
        """Estimate N cycles at once; columns follow geometry.sensor_ids; no orientation (no window).

        Gives the same numbers (to rounding) as calling `estimate` on each cycle in order, and
        updates the continuity state the same way.
        """
        u1 = np.asarray(u1, dtype=float)
        u2 = np.asarray(u2, dtype=float)
        status = np.asarray(channel_status, dtype=np.int64)
        shape = (u1.shape[0], self.geometry.size) if u1.ndim == 2 else None
        for name, arr in (("u1", u1), ("u2", u2), ("channel_status", status)):
            if shape is None or arr.shape != shape:
                _fail(name, f"expected shape (N, {self.geometry.size}), got {arr.shape}")
        self._window.clear()
        # Chunks keep the (cycles, sensors) temporaries in cache; the continuity state carries
        # over from chunk to chunk exactly as from cycle to cycle.
        step = max(1, BATCH_CHUNK_ELEMENTS // self.geometry.size)
        parts = [self._estimate_chunk(u1[k:k + step], u2[k:k + step], status[k:k + step])
                 for k in range(0, max(u1.shape[0], 1), step)]
        if len(parts) == 1:
            return parts[0]
        return BatchEstimate(**{f.name: np.concatenate([getattr(p, f.name) for p in parts])
                                for f in fields(BatchEstimate)})

    def _estimate_chunk(self, u1: np.ndarray, u2: np.ndarray, status: np.ndarray) -> BatchEstimate:
        """`estimate_batch` on consecutive cycles, continuing the continuity state."""
        phi, sigma, degree, reason = self._measure(u1, u2, status)
        weight = np.where(reason == sm.REASON_NONE, 1.0 / sigma**2, 0.0)
        rows = self.geometry.rows
        # The rows are shared by all cycles: (n, 3) rather than broadcast to (N, n, 3), so the
        # projections are matrix products.
        result = self._solve(rows[:, 0], rows[:, 1], phi, weight, self._reference(None))
        reason = np.where(result["outlier"], sm.REASON_OUTLIER, reason)
        good = np.flatnonzero(result["status"] == STATUS_OK)
        if good.size:
            self._last_good = tuple(result["direction"][good[-1]].tolist())
            self._last_rotation = None
        return BatchEstimate(
            phi=phi, phi_stddev=sigma, degree=degree,
            e_vector=e_vectors(rows[:, 0], rows[:, 1], phi),
            used=reason == sm.REASON_NONE, reason=reason,
            direction=result["direction"], covariance=result["covariance"],
            azimuth=result["azimuth"], elevation=result["elevation"],
            azimuth_stddev=result["azimuth_stddev"], elevation_stddev=result["elevation_stddev"],
            sensors_used=np.count_nonzero(reason == sm.REASON_NONE, axis=-1),
            status=result["status"], chi2=result["chi2"], reciprocal_condition=result["rcond"],
        )

    # ----------------------------------------------------------------- shared array code
    def _measure(self, u1: np.ndarray, u2: np.ndarray, status: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Invert and gate (N, n) voltages: phi, sigma_phi, d, reason (NaN where not valid)."""
        alpha = self.geometry.unit_angle
        inv = sm.inverse(u1, u2, alpha)
        known = (status >= CHANNEL_OK) & (status <= CHANNEL_INVALID)
        # The driver's verdict wins; an unknown status code is treated as invalid.
        reason = np.where(known, _CHANNEL_REASON[np.where(known, status, 0)], sm.REASON_INVALID_VOLTAGE)
        reason = np.where(reason == sm.REASON_NONE, inv.reason, reason)
        with np.errstate(invalid="ignore", divide="ignore"):
            sigma = np.sqrt(sm.phi_variance(u1, u2, alpha, self._noise))
        low = (reason == sm.REASON_NONE) & ~(inv.degree >= self.config.min_degree_of_polarization)
        # A zero or non-finite sigma cannot weight a measurement: treat it as too weakly polarized.
        low |= (reason == sm.REASON_NONE) & ~(np.isfinite(sigma) & (sigma > 0.0))
        reason = np.where(low, sm.REASON_LOW_DEGREE, reason)
        bad = reason != sm.REASON_NONE
        return inv.phi, np.where(bad, np.nan, sigma), inv.degree, reason

    def _chi2_list(self, size: int) -> list[float]:
        """`_chi2_table` as a list of floats for the fast path."""
        if len(self._chi2_floats) < size:
            self._chi2_floats = self._chi2_table(size).tolist()
        return self._chi2_floats

    def _chi2_table(self, size: int) -> np.ndarray:
        """chi2 test limits indexed by residual dof 0..size-2 (inf where the test does not apply)."""
        if self._chi2_limits.size < size:
            p = 1.0 - self.config.chi2_significance
            self._chi2_limits = np.array([info.chi2_quantile(p, k) if k >= _MIN_RESIDUAL_DOF_FOR_TEST
                                          else np.inf for k in range(size)])
        return self._chi2_limits

    def _reference(self, rotation: np.ndarray | None) -> np.ndarray | None:
        """Last good estimate in the current head frame (rotated when both cycles have attitude)."""
        if self._last_good is None:
            return None
        if rotation is not None and self._last_rotation is not None:
            return rotation.T @ (np.asarray(self._last_rotation) @ np.asarray(self._last_good))
        return np.asarray(self._last_good)

    def _solve(self, a: np.ndarray, b: np.ndarray, phi: np.ndarray, weight: np.ndarray,
               reference: np.ndarray | None) -> dict[str, np.ndarray]:
        """Solve, reject outliers, test degeneracy, fix the sign for (N, m) measurements.

        a, b are (N, m, 3), or (m, 3) when all cycles share the rows.
        """
        name = self.config.solver
        weight = weight.copy()
        # Unused angles are NaN; the solvers need finite numbers even where the weight is 0.
        phi = np.where(weight > 0.0, phi, 0.0)
        outlier = np.zeros(weight.shape, dtype=bool)
        s = solve(name, a, b, phi, weight)
        r, jac, basis = info.residuals(phi, a, b, s)
        f = info.fisher_information(jac, weight)
        chi2 = np.einsum("...n,...n->...", weight, np.where(weight > 0.0, r, 0.0) ** 2)
        limits = self._chi2_table(weight.shape[-1] + 1)
        check = np.arange(weight.shape[0])  # cycles whose solution changed since the last test
        while True:
            dof = np.count_nonzero(weight[check] > 0.0, axis=-1) - 2
            fail = check[chi2[check] > limits[np.maximum(dof, 0)]]
            if fail.size == 0:
                break
            # Worst = largest leverage-corrected standardized residual w r^2 / (1 - h).
            jf, wf = jac[fail], weight[fail]
            lev = wf * np.einsum("...ni,...ij,...nj->...n", jf, info.inverse_2x2(f[fail]), jf)
            score = np.where(wf > 0.0, wf * r[fail] ** 2 / np.maximum(1.0 - lev, 1e-12), -1.0)
            worst = np.argmax(score, axis=-1)
            weight[fail, worst] = 0.0
            outlier[fail, worst] = True
            # Only the failing cycles are solved and linearized again.
            sub_a, sub_b = (a, b) if a.ndim == 2 else (a[fail], b[fail])
            wf, pf = weight[fail], phi[fail]
            s[fail] = solve(name, sub_a, sub_b, pf, wf)
            r[fail], jac[fail], basis[fail] = info.residuals(pf, sub_a, sub_b, s[fail])
            f[fail] = info.fisher_information(jac[fail], wf)
            chi2[fail] = np.einsum("...n,...n->...", wf, np.where(wf > 0.0, r[fail], 0.0) ** 2)
            check = fail

        count = np.count_nonzero(weight > 0.0, axis=-1)
        rcond = info.reciprocal_condition(f)
        status = np.where(count < 2, STATUS_INSUFFICIENT,
                          np.where(rcond < self.config.degeneracy_threshold, STATUS_DEGENERATE, STATUS_OK))
        sign, ambiguous = self._signs(s, status == STATUS_OK, reference)
        s = s * sign[..., None]
        status = np.where(ambiguous, STATUS_AMBIGUOUS, status)

        cov = info.covariance(basis, f)
        insufficient = status == STATUS_INSUFFICIENT
        s = np.where(insufficient[..., None], np.nan, s)
        cov = np.where(insufficient[..., None, None], np.nan, cov)
        az, el = azimuth_elevation(s)
        az_sd, el_sd = info.azimuth_elevation_stddev(s, cov)
        return {"direction": s, "covariance": cov.reshape((*cov.shape[:-2], 9)), "azimuth": az,
                "elevation": el, "azimuth_stddev": az_sd, "elevation_stddev": el_sd,
                "status": status, "chi2": np.where(insufficient, np.nan, chi2), "rcond": rcond,
                "count": count, "outlier": outlier}

    def _signs(self, s: np.ndarray, candidate: np.ndarray, reference: np.ndarray | None
               ) -> tuple[np.ndarray, np.ndarray]:
        """Sign per cycle and AMBIGUOUS flags, processing candidate cycles in order.

        Rule per cycle: continuity with the last good estimate if it is within
        continuity_max_angle of +-s; else the hemisphere prior if s is at least horizon_margin
        off the prior's great circle; else AMBIGUOUS (not a good estimate).  Vectorised as a
        segmented product of sign flips; the sequential rule is used if some cycle is ambiguous,
        because then the 'last good' of the following cycles changes.
        """
        sign = np.where(s @ self._axis < 0.0, -1.0, 1.0)
        ambiguous = np.zeros(s.shape[0], dtype=bool)
        idx = np.flatnonzero(candidate)
        if idx.size == 0:
            return sign, ambiguous
        sc = s[idx]
        prior_dot = sc @ self._axis
        prior_ok = np.abs(prior_dot) >= self._sin_margin
        prev = np.empty_like(sc)
        prev[1:] = sc[:-1]
        prev[0] = np.nan if reference is None else reference
        dot = np.einsum("ij,ij->i", sc, prev)
        cont_ok = np.abs(dot) >= self._cos_continuity  # NaN compares False
        if np.all(cont_ok | prior_ok):
            flips = np.cumsum(cont_ok & (dot < 0.0))
            start = np.maximum.accumulate(np.where(cont_ok, -1, np.arange(idx.size)))
            base = np.where(start >= 0, np.where(prior_dot[start] < 0.0, -1.0, 1.0), 1.0)
            parity = flips - np.where(start >= 0, flips[np.maximum(start, 0)], 0)
            sign[idx] = base * np.where(parity % 2 == 1, -1.0, 1.0)
            return sign, ambiguous
        last = reference
        for j, k in enumerate(idx):
            d = float(sc[j] @ last) if last is not None else 0.0
            if last is not None and abs(d) >= self._cos_continuity:
                sign[k] = -1.0 if d < 0.0 else 1.0
            elif not prior_ok[j]:
                ambiguous[k] = True
                continue
            last = sign[k] * sc[j]
        return sign, ambiguous
