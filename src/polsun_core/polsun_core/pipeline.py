"""The sun estimator: voltages of one cycle (or a batch of cycles) -> sun estimate.

Stages: sensor-model inversion and gating (channel status, rails, d >= 1, low degree), optional
multi-epoch window (needs the head orientation), solver, chi-squared outlier rejection,
degeneracy test on the Fisher information, sign (hemisphere prior + continuity).
`SunEstimator` holds what carries from cycle to cycle (window, last good estimate) and decides
status and sign; the numerics of a cycle are a kernel's (polsun_core.kernels: the plain-Python
fast path, or the numpy array code, the reference implementation, which `estimate_batch` runs
over many cycles at once for bag processing).  Inputs and results: polsun_core.estimate.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from polsun_core import fast_cycle as fc
from polsun_core import information as info
from polsun_core import sensor_model as sm
from polsun_core.estimate import BatchEstimate as BatchEstimate  # re-exported for the nodes
from polsun_core.estimate import Estimate as Estimate
from polsun_core.estimate import SensorMeasurement as SensorMeasurement
from polsun_core.estimate import SensorOrder, build_estimate
from polsun_core.head import EstimateStatus, HeadGeometry
from polsun_core.kernels import (
    ArrayKernel,
    Chi2Limits,
    CycleKernel,
    Epoch,
    FastKernel,
    KernelSettings,
    Matrix,
    Measured,
    Vec,
    angles_arrays,
    measure_arrays,
    solve_arrays,
)
from polsun_core.sky_fit import SkyFitConfig, SkyFitState
from polsun_core.sky_kernel import SkyKernel
from polsun_core.solvers import SOLVERS, e_vectors
from polsun_core.validation import invalid

# The statuses as module constants for `estimate`: an attribute of an enum class costs
# 0.16 us a read on Python 3.11, ten times a global's.
_OK = EstimateStatus.OK
_DEGENERATE = EstimateStatus.DEGENERATE
_INSUFFICIENT = EstimateStatus.INSUFFICIENT
_AMBIGUOUS = EstimateStatus.AMBIGUOUS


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
    fit_sky_model: str = ""
    """'' = the single-scattering estimator above (hard gates, fixed horizon margin, the fast
    path); rayleigh | berry = the sky fit under that model (polsun_core.sky_kernel: model
    error, covariance inflation, soft weights, the sign from the probability of a wrong sign)."""
    neutral_point_distance_deg: float = 20.0
    """Berry: the neutral points' distance from the sun (the fit's start, or its value)."""
    fit_neutral_point_distance: bool = True
    model_error_deg: float = -1.0
    """1σ model-error angle at degree 1; < 0: the sky model's default (sky_fit)."""
    max_sign_error_probability: float = 1e-3
    nuisance_window_cycles: int = 200
    """Effective window of the sky fit's χ²/dof and neutral-point trackers."""

    def __post_init__(self) -> None:
        if self.solver not in SOLVERS:
            invalid("solver", f"unknown solver {self.solver!r}, expected one of {sorted(SOLVERS)}")
        if not 0.0 <= self.min_degree_of_polarization < 1.0:
            invalid("min_degree_of_polarization", f"must be in [0, 1), got {self.min_degree_of_polarization}")
        noise = np.atleast_1d(np.asarray(self.voltage_noise_stddev, dtype=float))
        if noise.ndim != 1 or noise.size == 0 or not np.all(np.isfinite(noise) & (noise > 0.0)):
            invalid("voltage_noise_stddev", f"must be positive finite volts, got {self.voltage_noise_stddev}")
        if isinstance(self.window_cycles, bool) or not isinstance(self.window_cycles, int) \
                or self.window_cycles < 1:
            invalid("window_cycles", f"must be an integer >= 1, got {self.window_cycles!r}")
        axis = np.asarray(self.hemisphere_prior_axis, dtype=float)
        if axis.shape != (3,) or not np.all(np.isfinite(axis)) or not np.linalg.norm(axis) > 0.0:
            invalid("hemisphere_prior_axis",
                  f"must be a finite non-zero 3-vector, got {self.hemisphere_prior_axis}")
        if not 0.0 < self.degeneracy_threshold < 1.0:
            invalid("degeneracy_threshold", f"must be in (0, 1), got {self.degeneracy_threshold}")
        if not 0.0 < self.chi2_significance < 1.0:
            invalid("chi2_significance", f"must be in (0, 1), got {self.chi2_significance}")
        if not 0.0 <= self.horizon_margin < 0.5 * math.pi:
            invalid("horizon_margin", f"must be in [0, pi/2) rad, got {self.horizon_margin}")
        if not 0.0 < self.continuity_max_angle < 0.5 * math.pi:
            invalid("continuity_max_angle", f"must be in (0, pi/2) rad, got {self.continuity_max_angle}")
        if self.fit_sky_model:
            self.sky_fit_config()  # validates the sky fit's fields

    def sky_fit_config(self) -> SkyFitConfig:
        """The sky fit's settings (fit_sky_model must be set)."""
        return SkyFitConfig(
            sky_model=self.fit_sky_model, neutral_point_distance_deg=self.neutral_point_distance_deg,
            fit_neutral_point_distance=self.fit_neutral_point_distance,
            model_error_deg=self.model_error_deg, window_cycles=self.nuisance_window_cycles,
            min_degree_of_polarization=self.min_degree_of_polarization,
            chi2_significance=self.chi2_significance,
            max_sign_error_probability=self.max_sign_error_probability,
            continuity_max_angle=self.continuity_max_angle)


FAST_PATH_MAX_MEASUREMENTS = 300
"""Measurements in one cycle (sensors x window epochs) up to which `estimate` uses the
plain-Python fast kernel (polsun_core.fast_cycle); beyond it the numpy array kernel is faster
(both take about 4 ms a cycle at 300, bench/estimator_throughput.py)."""


KERNELS = ("auto", "fast", "arrays")
"""Choices of `SunEstimator`'s kernel argument."""

BATCH_CHUNK_ELEMENTS = 65536
"""Cycles x sensors that `estimate_batch` processes at a time: fresh large temporaries cost
page faults and cache misses.  The results depend on it only through BLAS rounding."""


def choose_sign(s: Sequence[float], reference: Sequence[float] | None, axis: Sequence[float],
                sin_margin: float, cos_continuity: float) -> tuple[float, bool]:
    """The sign rule of one cycle: (sign of s, ambiguous).

    Continuity with the reference (the last good estimate) if it is within continuity_max_angle
    of +-s; else the hemisphere prior if s is at least horizon_margin off the prior's great
    circle; else the prior's sign, flagged ambiguous.  Without a reference: the prior.
    """
    if reference is not None:
        dot = s[0] * reference[0] + s[1] * reference[1] + s[2] * reference[2]
        if abs(dot) >= cos_continuity:
            return (-1.0 if dot < 0.0 else 1.0), False
    prior = s[0] * axis[0] + s[1] * axis[1] + s[2] * axis[2]
    return (-1.0 if prior < 0.0 else 1.0), not abs(prior) >= sin_margin


class SunEstimator:
    """The estimator's state around the kernels (polsun_core.kernels).

    State: the multi-epoch window (used measurements of older cycles in the fixed frame), the
    last good estimate and its head rotation (continuity of the sign).  A cycle of `estimate`:
    input to geometry order (estimate.SensorOrder) -> kernel.measure -> kernel.solve with the
    window -> status (insufficient, degenerate) and the sign (`choose_sign`: continuity, prior,
    else ambiguous) -> kernel.spread -> Estimate; then the window and the last good estimate are
    updated.  The kernel is the fast one up to FAST_PATH_MAX_MEASUREMENTS, else the array one;
    both see the same state.  `estimate_batch` runs the array code on many cycles at once with
    the same state and the vectorised form of the same sign rule (`_signs`).
    """

    def __init__(self, geometry: HeadGeometry, config: EstimatorConfig | None = None,
                 kernel: str = "auto") -> None:
        """kernel: `auto`, or `fast` / `arrays` for every cycle (the tests compare the two)."""
        if kernel not in KERNELS:
            invalid("kernel", f"unknown kernel {kernel!r}, expected one of {list(KERNELS)}")
        self.geometry = geometry
        self.config = config or EstimatorConfig()
        self._choice = kernel
        noise = np.atleast_1d(np.asarray(self.config.voltage_noise_stddev, dtype=float))
        if noise.size not in (1, geometry.size):
            invalid("voltage_noise_stddev", f"expected 1 or {geometry.size} values, got {noise.size}")
        self._settings = KernelSettings(
            geometry.rows, geometry.unit_angle, np.broadcast_to(noise, (geometry.size,)).copy(),
            self.config.solver, self.config.min_degree_of_polarization,
            Chi2Limits(self.config.chi2_significance))
        self._fast: CycleKernel = FastKernel(self._settings)
        self._arrays: CycleKernel = ArrayKernel(self._settings)
        self._small = self._fast if geometry.size <= FAST_PATH_MAX_MEASUREMENTS else self._arrays
        """The kernel of a cycle without older epochs."""
        self._order = SensorOrder(geometry.sensor_ids)
        axis = np.asarray(self.config.hemisphere_prior_axis, dtype=float)
        self._axis = axis / np.linalg.norm(axis)
        self._axis_floats = tuple(self._axis.tolist())
        self._sin_margin = math.sin(self.config.horizon_margin)
        self._cos_continuity = math.cos(self.config.continuity_max_angle)
        self._rows: list[tuple[Vec, Vec, Vec]] = [((a[0], a[1], a[2]), (b[0], b[1], b[2]), (z[0], z[1], z[2]))
                                                  for a, b, z in geometry.rows.tolist()]
        self._last_good: Vec | None = None
        self._last_rotation: Matrix | None = None
        self._window: deque[Epoch] = deque(maxlen=self.config.window_cycles - 1)
        self._sky = (SkyKernel(self._settings, self.config.sky_fit_config(), self._axis,
                               self.config.degeneracy_threshold)
                     if self.config.fit_sky_model else None)

    def reset(self) -> None:
        """Forget the last good estimate and the window (and the sky fit's trackers)."""
        self._last_good = None
        self._last_rotation = None
        self._window.clear()
        if self._sky is not None:
            self._sky.reset()

    def sky_state(self) -> SkyFitState | None:
        """The sky fit's covariance inflation, neutral-point distance and its 1σ (None without)."""
        return None if self._sky is None else self._sky.state()

    # ----------------------------------------------------------------- one cycle
    def estimate(self, sensor_ids: Sequence[int], u1: Sequence[float], u2: Sequence[float],
                 channel_status: Sequence[int], orientation: Sequence[float] | None = None) -> Estimate:
        """Estimate the sun from one cycle; orientation = quaternion (x, y, z, w) head -> fixed."""
        if orientation is None:
            self._window.clear()
        v1, v2, status, ignored = self._order.cycle(sensor_ids, u1, u2, channel_status)
        rotation = None if orientation is None else fc.matrix_from_quaternion(orientation)
        if self._sky is not None:
            return self._estimate_sky(v1, v2, status, rotation, ignored)
        kernel = self._kernel()
        measured = kernel.measure(v1, v2, status)
        solution = kernel.solve(measured, self._window, rotation)
        n = self.geometry.size
        reason = measured.reason
        if solution.rejected:
            reason = list(reason)
            for k in solution.rejected:
                if k < n:
                    reason[k] = sm.REASON_OUTLIER
        count, rcond = solution.used, solution.rcond
        code = (_INSUFFICIENT if count < 2 else
                _DEGENERATE if rcond < self.config.degeneracy_threshold else _OK)
        s = solution.direction
        sign, ambiguous = choose_sign(s, self._reference(rotation) if code == _OK else None,
                                      self._axis_floats, self._sin_margin, self._cos_continuity)
        if code == _INSUFFICIENT:
            nan = math.nan
            s, cov, angles, chi2 = (nan, nan, nan), [nan] * 9, (nan, nan, nan, nan), nan
        else:
            if ambiguous and code == _OK:
                code = _AMBIGUOUS
            s = (sign * s[0], sign * s[1], sign * s[2])
            cov, angles = kernel.spread(s, solution)
            chi2 = solution.chi2
        epochs = 1
        if rotation is not None:
            epochs += len(self._window)
            self._remember(rotation, measured)
        if code == _OK:
            self._last_good = s
            self._last_rotation = rotation
        return build_estimate(self.geometry.sensor_ids, measured.phi, measured.sigma, measured.degree,
                              measured.e_vector, reason, np.array(s), np.array(cov), angles,
                              self.config.solver, code, chi2, rcond, count, epochs, ignored)

    def _estimate_sky(self, v1: Sequence[float], v2: Sequence[float], status: Sequence[int],
                      rotation: Matrix | None, ignored: int) -> Estimate:
        """`estimate` through the sky fit, which decides status and sign itself."""
        assert self._sky is not None
        c = self._sky.cycle(v1, v2, status, self._window, rotation)
        epochs = 1
        if rotation is not None:
            epochs += len(self._window)
            self._remember(rotation, c.measured)
        if c.status == _OK:
            self._last_good = c.direction
            self._last_rotation = rotation
        m = c.measured
        return build_estimate(self.geometry.sensor_ids, m.phi, m.sigma, m.degree, m.e_vector, c.reason,
                              np.array(c.direction), np.array(c.covariance), c.angles, self.config.solver,
                              c.status, c.chi2, c.rcond, c.used, epochs, ignored)

    def _kernel(self) -> CycleKernel:
        """The chosen kernel; `auto`: the fast one unless the cycle and its window hold more
        than FAST_PATH_MAX_MEASUREMENTS measurements (the window is empty without orientation)."""
        if self._choice != "auto":
            return self._fast if self._choice == "fast" else self._arrays
        if not self._window:
            return self._small
        older = sum(len(e.phi) for e in self._window)
        return self._fast if self.geometry.size + older <= FAST_PATH_MAX_MEASUREMENTS else self._arrays

    def _remember(self, rotation: Matrix, measured: Measured) -> None:
        """Push this cycle's used measurements into the window, rows in the fixed frame."""
        keep = [i for i, wi in enumerate(measured.weight) if wi > 0.0]
        rows, rotate = self._rows, fc.rotate
        self._window.appendleft(Epoch([rotate(rotation, rows[i][0]) for i in keep],
                                      [rotate(rotation, rows[i][1]) for i in keep],
                                      [rotate(rotation, rows[i][2]) for i in keep],
                                      [measured.phi[i] for i in keep], [measured.weight[i] for i in keep]))

    def _reference(self, rotation: Matrix | None) -> Vec | None:
        """Last good estimate in the current head frame (rotated when both cycles have attitude)."""
        ref = self._last_good
        if ref is not None and rotation is not None and self._last_rotation is not None:
            # u_now = R_now^T R_then u_then
            return fc.rotate_transposed(rotation, fc.rotate(self._last_rotation, ref))
        return ref

    # ----------------------------------------------------------------- many cycles
    def estimate_batch(self, u1: np.ndarray, u2: np.ndarray, channel_status: np.ndarray,
                       sensors_ignored: np.ndarray | None = None) -> BatchEstimate:
        """Estimate N cycles at once; columns follow geometry.sensor_ids; no orientation (no window).

        Gives the same numbers (to rounding) as calling `estimate` on each cycle in order, and
        updates the continuity state the same way.  sensors_ignored (N,) is carried into the
        result for `BatchEstimate.cycle` (estimate.SensorOrder.batch gives all four arrays).
        """
        u1 = np.asarray(u1, dtype=float)
        u2 = np.asarray(u2, dtype=float)
        status = np.asarray(channel_status, dtype=np.int64)
        expected = f"expected shape (N, {self.geometry.size}), got"
        if u1.ndim != 2:
            invalid("u1", f"{expected} {u1.shape}")
        shape = (u1.shape[0], self.geometry.size)
        for name, arr in (("u1", u1), ("u2", u2), ("channel_status", status)):
            if arr.shape != shape:
                invalid(name, f"{expected} {arr.shape}")
        ignored = np.zeros(shape[0], dtype=np.int64) if sensors_ignored is None else \
            np.asarray(sensors_ignored, dtype=np.int64)
        if ignored.shape != shape[:1]:
            invalid("sensors_ignored", f"expected shape ({shape[0]},), got {ignored.shape}")
        self._window.clear()
        # Chunks keep the (cycles, sensors) temporaries in cache; the continuity state carries
        # over from chunk to chunk exactly as from cycle to cycle.
        step = max(1, BATCH_CHUNK_ELEMENTS // self.geometry.size)
        parts = [self._estimate_chunk(u1[k:k + step], u2[k:k + step], status[k:k + step])
                 for k in range(0, max(shape[0], 1), step)]
        arrays = {name: parts[0][name] if len(parts) == 1 else np.concatenate([p[name] for p in parts])
                  for name in parts[0]}
        return BatchEstimate(**arrays, sensors_ignored=ignored, sensor_ids=self.geometry.sensor_ids,
                             solver=self.config.solver)

    def _estimate_chunk(self, u1: np.ndarray, u2: np.ndarray, status: np.ndarray) -> dict[str, np.ndarray]:
        """The array fields of `estimate_batch` for consecutive cycles, continuing the state."""
        if self._sky is not None:
            return self._sky.batch(u1, u2, status)
        st = self._settings
        phi, sigma, degree, reason, weight = measure_arrays(u1, u2, status, st.unit_angle, st.noise,
                                                            st.min_degree)
        rows = st.rows
        # The rows are shared by all cycles: (n, 3) rather than broadcast to (N, n, 3), so the
        # projections are matrix products.
        out = solve_arrays(st.solver, rows[:, 0], rows[:, 1], phi, weight, st.chi2)
        reason = np.where(out.outlier, sm.REASON_OUTLIER, reason)
        code = np.where(out.used < 2, _INSUFFICIENT,
                        np.where(out.rcond < self.config.degeneracy_threshold, _DEGENERATE,
                                 _OK))
        reference = self._last_good  # batch cycles carry no attitude
        sign, ambiguous = self._signs(out.direction, code == _OK, reference)
        code = np.where(ambiguous, _AMBIGUOUS, code)
        insufficient = code == _INSUFFICIENT
        s = np.where(insufficient[..., None], np.nan, out.direction * sign[..., None])
        cov = np.where(insufficient[..., None, None], np.nan, info.covariance(out.basis, out.fisher))
        az, el, az_sd, el_sd = angles_arrays(s, cov)
        good = np.flatnonzero(code == _OK)
        if good.size:
            last = s[good[-1]].tolist()
            self._last_good = (last[0], last[1], last[2])
            self._last_rotation = None
        used = reason == sm.REASON_NONE
        return {"phi": phi, "phi_stddev": sigma, "degree": degree,
                "e_vector": e_vectors(rows[:, 0], rows[:, 1], phi), "used": used, "reason": reason,
                "direction": s, "covariance": cov.reshape((*cov.shape[:-2], 9)), "azimuth": az,
                "elevation": el, "azimuth_stddev": az_sd, "elevation_stddev": el_sd,
                "sensors_used": np.count_nonzero(used, axis=-1), "status": code,
                "chi2": np.where(insufficient, np.nan, out.chi2), "reciprocal_condition": out.rcond}

    def _signs(self, s: np.ndarray, candidate: np.ndarray, reference: Vec | None
               ) -> tuple[np.ndarray, np.ndarray]:
        """`choose_sign` over consecutive cycles: sign per cycle and AMBIGUOUS flags.

        Only candidate (otherwise good) cycles take part in continuity.  Vectorised as a
        segmented product of sign flips; if some cycle is ambiguous the 'last good' of the
        following cycles changes, and `choose_sign` is applied cycle by cycle instead.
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
        last: Sequence[float] | None = reference
        for k, v in zip(idx.tolist(), sc.tolist()):
            sk, ambiguous[k] = choose_sign(v, last, self._axis_floats, self._sin_margin,
                                           self._cos_continuity)
            sign[k] = sk
            if not ambiguous[k]:
                last = (sk * v[0], sk * v[1], sk * v[2])
        return sign, ambiguous
