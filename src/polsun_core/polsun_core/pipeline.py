"""The sun estimator: voltages of one cycle (or a batch of cycles) -> sun estimate.

Stages: sensor-model inversion and gating (channel status, rails, d >= 1, low degree), optional
multi-epoch window (needs the head's attitude: polsun_core.window), solver, chi-squared outlier rejection,
degeneracy test on the Fisher information, sign (polsun_core.signs: the probability of a wrong
sign from the hemisphere prior or the ephemeris, chained by continuity).
`SunEstimator` holds what carries from cycle to cycle (window, last good estimate) and decides
status and sign; the numerics of a cycle are a kernel's (polsun_core.kernels: the plain-Python
fast path, or the numpy array code, the reference implementation, which `estimate_batch` runs
over many cycles at once for bag processing).  Inputs and results: polsun_core.estimate.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from polsun_core import fast_cycle as fc
from polsun_core import information as info
from polsun_core import sensor_model as sm
from polsun_core.attitude import Attitude, exact_attitude
from polsun_core.estimate import BatchEstimate as BatchEstimate  # re-exported for the nodes
from polsun_core.estimate import Estimate as Estimate
from polsun_core.estimate import SensorMeasurement as SensorMeasurement
from polsun_core.estimate import SensorOrder, build_estimate
from polsun_core.geometry import matrix_from_quaternion
from polsun_core.head import EstimateStatus, HeadGeometry
from polsun_core.kernels import (
    Angles,
    ArrayKernel,
    ArraySolution,
    Chi2Limits,
    CycleKernel,
    Epoch,
    FastKernel,
    Fisher,
    KernelSettings,
    Matrix,
    Measured,
    Reweighting,
    Solution,
    Vec,
    angles_arrays,
    degree_chi2_arrays,
    measure_arrays,
    model_error_weights,
    solve_arrays,
)
from polsun_core.model_error import MODEL_ERROR_MODES, ModelErrorCheck, ModelErrorState
from polsun_core.signs import (
    MAX_LOG_ODDS,
    SignChain,
    decisive_ratio,
    decisive_run,
)
from polsun_core.sky_fit import (
    MODEL_ERROR_DEFAULT_DEG,
    MODEL_ERROR_MAX_DEG,
    SkyFitConfig,
    SkyFitState,
    shared_error_terms,
)
from polsun_core.sky_kernel import SharedErrors, SkyCycle, SkyKernel
from polsun_core.solvers import SOLVERS, e_vectors
from polsun_core.validation import invalid, per_sensor
from polsun_core.window import Carried, Window, rotation_weights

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
    """Single-scattering estimator (fit_sky_model ''): sensors below this degree are not used
    (cloud). The sky fit tests a degree against its own prediction (cloud_degree_fraction)."""
    voltage_noise_stddev: float | tuple[float, ...] = 0.005
    """Channel noise stddev (V), one value or one per sensor of the geometry."""
    window_cycles: int = 1
    """Cycles fused (current + K-1 older); needs the attitude of each, else only the current one."""
    hemisphere_prior_axis: tuple[float, float, float] = (0.0, 0.0, 1.0)
    degeneracy_threshold: float = 1e-3
    """Minimum lambda_min / lambda_max of the Fisher information; below it: DEGENERATE."""
    chi2_significance: float = 1e-3
    continuity_max_angle: float = math.radians(30.0)
    """The sign chain (polsun_core.signs) continues only if its last estimate is within this
    angle of +-(new estimate)."""
    max_sign_error_probability: float = 1e-3
    """Above this probability of a wrong sign (hemisphere prior or ephemeris, and the chain's
    continuity) the estimate is AMBIGUOUS."""
    sun_elevation_stddev: float = math.radians(0.5)
    """1σ of the ephemeris sun's elevation in the head frame when `estimate` is given it: the
    tilt of the head orientation dominates (the ephemeris itself is good to 0.004°)."""
    fit_sky_model: str = "berry"
    """berry (default) | rayleigh = the sky fit under that model (polsun_core.sky_kernel: model
    error, covariance inflation, soft weights, the cloud test against the model's degree); '' =
    the single-scattering estimator (hard gates, the plain-float fast path for 1 kHz heads)."""
    cloud_degree_fraction: float = 0.5
    """Sky fit: a sensor whose degree is significantly below this fraction of what the sky
    model predicts there is clouded (sky_fit.SkyFit.clouded); 0: no such test."""
    neutral_point_distance_deg: float = 20.0
    """Berry: the neutral points' distance from the sun (the fit's start, or its value)."""
    fit_neutral_point_distance: bool = True
    model_error_deg: float = -1.0
    """1σ model-error angle at degree 1; < 0: the sky model's default (sky_fit; single
    scattering: rayleigh's)."""
    model_error: str = "auto"
    """Single-scattering path: when its model error applies (polsun_core.model_error): auto
    while the window's χ²/dof shows the sky is not single-scattering, always, never."""
    nuisance_window_cycles: int = 200
    """Effective window of the χ²/dof trackers (both paths) and the neutral-point fit."""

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
        if not 0.0 < self.max_sign_error_probability < 0.5:
            invalid("max_sign_error_probability",
                    f"must be in (0, 0.5), got {self.max_sign_error_probability}")
        if not (math.isfinite(self.sun_elevation_stddev) and self.sun_elevation_stddev > 0.0):
            invalid("sun_elevation_stddev", f"must be positive rad, got {self.sun_elevation_stddev}")
        if not 0.0 < self.continuity_max_angle < 0.5 * math.pi:
            invalid("continuity_max_angle", f"must be in (0, pi/2) rad, got {self.continuity_max_angle}")
        if self.model_error not in MODEL_ERROR_MODES:
            invalid("model_error", f"must be one of {list(MODEL_ERROR_MODES)}, got {self.model_error!r}")
        if not (math.isfinite(self.model_error_deg) and self.model_error_deg <= MODEL_ERROR_MAX_DEG):
            invalid("model_error_deg", f"must be finite and <= {MODEL_ERROR_MAX_DEG:g} (< 0: the model's "
                    f"default), got {self.model_error_deg}")
        if isinstance(self.nuisance_window_cycles, bool) or not isinstance(self.nuisance_window_cycles, int) \
                or self.nuisance_window_cycles < 1:
            invalid("nuisance_window_cycles", f"must be an integer >= 1, got {self.nuisance_window_cycles!r}")
        if not 0.0 <= self.cloud_degree_fraction <= 1.0:
            invalid("cloud_degree_fraction", f"must be in [0, 1], got {self.cloud_degree_fraction}")
        if self.fit_sky_model:
            self.sky_fit_config()  # validates the sky fit's fields

    @property
    def single_scattering_model_error(self) -> float:
        """ε (rad) of the single-scattering path's model-error mode."""
        deg = MODEL_ERROR_DEFAULT_DEG["rayleigh"] if self.model_error_deg < 0.0 else self.model_error_deg
        return math.radians(deg)

    def sky_fit_config(self) -> SkyFitConfig:
        """The sky fit's settings (fit_sky_model must be set)."""
        return SkyFitConfig(
            sky_model=self.fit_sky_model, neutral_point_distance_deg=self.neutral_point_distance_deg,
            fit_neutral_point_distance=self.fit_neutral_point_distance,
            model_error_deg=self.model_error_deg, window_cycles=self.nuisance_window_cycles,
            cloud_degree_fraction=self.cloud_degree_fraction,
            chi2_significance=self.chi2_significance,
            max_sign_error_probability=self.max_sign_error_probability,
            continuity_max_angle=self.continuity_max_angle)


def _fisher_with_share(fisher: Fisher, share: Fisher) -> Fisher:
    """(F⁻¹ + S)⁻¹ of a 2x2 F and a tangent covariance S: the information of a solution with the
    errors its sensors share (S) in it; F where it is singular."""
    f00, f01, f11 = fisher
    det = f00 * f11 - f01 * f01
    if not det > 0.0:
        return fisher
    c00, c01, c11 = f11 / det + share[0], -f01 / det + share[1], f00 / det + share[2]
    det = c00 * c11 - c01 * c01
    return (c11 / det, -c01 / det, c00 / det) if det > 0.0 else fisher


FAST_PATH_MAX_MEASUREMENTS = 300
"""Measurements in one cycle (sensors x window epochs) up to which `estimate` uses the
plain-Python fast kernel (polsun_core.fast_cycle); beyond it the numpy array kernel is faster
(both take about 4 ms a cycle at 300, bench/estimator_throughput.py)."""


KERNELS = ("auto", "fast", "arrays")
"""Choices of `SunEstimator`'s kernel argument."""

BATCH_CHUNK_ELEMENTS = 65536
"""Cycles x sensors that `estimate_batch` processes at a time: fresh large temporaries cost
page faults and cache misses.  The results depend on it only through BLAS rounding."""


class SunEstimator:
    """The estimator's state around the kernels (polsun_core.kernels).

    State: the multi-epoch window (polsun_core.window: used measurements of older cycles with
    the head's attitude at each) and the sign chain (polsun_core.signs.SignChain: last
    direction, its head rotation and log-odds).
    A cycle of `estimate`: input to geometry order (estimate.SensorOrder) -> kernel.measure ->
    kernel.solve with the window carried into the current head frame (again with the rotations'
    uncertainty in the older weights, `_solve`) -> status (insufficient, degenerate) and the sign (`_sign`:
    the probability of a wrong sign, else AMBIGUOUS) -> kernel.spread -> Estimate; then the
    window is updated.  The kernel is the fast one up to FAST_PATH_MAX_MEASUREMENTS, else the
    array one; both see the same state.  `estimate_batch` runs the array code on many cycles at
    once with the same state and the same `_sign`, cycle by cycle.
    """

    def __init__(self, geometry: HeadGeometry, config: EstimatorConfig | None = None,
                 kernel: str = "auto", shared_errors: SharedErrors | None = None) -> None:
        """kernel: `auto`, or `fast` / `arrays` for every cycle (the tests compare the two);
        shared_errors: errors the sensors' angles share beyond their noise (a calibration's,
        calibrated_head), which the sky fit carries into its covariance (sky_kernel)."""
        if kernel not in KERNELS:
            invalid("kernel", f"unknown kernel {kernel!r}, expected one of {list(KERNELS)}")
        self.geometry = geometry
        self.config = config or EstimatorConfig()
        self._choice = kernel
        noise = per_sensor("voltage_noise_stddev", self.config.voltage_noise_stddev, geometry.size)
        self._settings = KernelSettings(
            geometry.rows, geometry.unit_angle, noise,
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
        self._signs = SignChain(self.config.max_sign_error_probability,
                                math.cos(self.config.continuity_max_angle))
        self._decisive_t = decisive_ratio(
            MAX_LOG_ODDS + math.log(1.0 / self.config.max_sign_error_probability))
        """|elevation / 1σ| whose prior evidence outweighs a full chain against it with margin
        (`_batch_signs`' vectorised case)."""
        rows: list[tuple[Vec, Vec, Vec]] = [((a[0], a[1], a[2]), (b[0], b[1], b[2]), (z[0], z[1], z[2]))
                                            for a, b, z in geometry.rows.tolist()]
        self._last_rotation: Matrix | None = None
        """Head rotation of the sign chain's last direction (None: the current head frame)."""
        self._last_sky: tuple[Vec, Matrix] | None = None
        """The last good sky-fit sun and its head rotation, where the next cycle linearises its
        older epochs' rotation errors."""
        self._window = Window(rows, self.config.window_cycles - 1)
        self._sky = (SkyKernel(self._settings, self.config.sky_fit_config(), self._axis,
                               self.config.degeneracy_threshold, kernel, shared_errors)
                     if self.config.fit_sky_model else None)
        self._shared_errors = shared_errors
        # seed_lsq (the seed's own method, unweighted) is far from the χ² minimum and its
        # covariance from the ML one, which both tests assume: `auto` leaves it as it is.
        mode = self.config.model_error
        if mode == "auto" and self.config.solver == "seed_lsq":
            mode = "never"
        self._check = ModelErrorCheck(mode, self.config.nuisance_window_cycles, self.config.chi2_significance)
        self._model_error_variance = self.config.single_scattering_model_error ** 2
        self._readmit_limit = info.chi2_quantile(1.0 - self.config.chi2_significance, 1)
        """r²/var above which a measurement the ordinary solution rejected stays out (Reweighting)."""
        self._angle_test = self.config.solver == "ml"
        """The angle test needs the χ² minimum; eigen's residuals exceed the noise by its own
        inefficiency, so only the degree test watches its sky."""

    def reset(self) -> None:
        """Forget the last good estimate and the window (and the sky fit's trackers)."""
        self._signs.reset()
        self._last_rotation = None
        self._last_sky = None
        self._window.clear()
        self._check.reset()
        if self._sky is not None:
            self._sky.reset()

    def sky_state(self) -> SkyFitState | None:
        """The sky fit's covariance inflation, neutral-point distance and its 1σ (None without)."""
        return None if self._sky is None else self._sky.state()

    def model_error_state(self) -> ModelErrorState | None:
        """The single-scattering path's model-error check (None with the sky fit)."""
        return None if self._sky is not None else self._check.state()

    # ----------------------------------------------------------------- one cycle
    def estimate(self, sensor_ids: Sequence[int], u1: Sequence[float], u2: Sequence[float],
                 channel_status: Sequence[int], attitude: Attitude | Sequence[float] | None = None,
                 sun_elevation: float | None = None) -> Estimate:
        """Estimate the sun from one cycle.

        attitude: the head's at the cycle's stamp, head -> ENU (or the IMU's world, whose yaw
        may be far off): an `attitude.Attitude` with its error (`AttitudeBuffer.at`), or a plain
        quaternion (x, y, z, w) known without error; None: no window, the hemisphere prior.
        sun_elevation: the ephemeris sun's elevation (rad, ENU) at the time of observation; with
        an attitude it is the sign's evidence instead of the hemisphere prior (ignored without).
        """
        now = None if attitude is None else attitude if isinstance(attitude, Attitude) \
            else exact_attitude(attitude)
        if now is None:
            self._window.clear()
        v1, v2, status, ignored = self._order.cycle(sensor_ids, u1, u2, channel_status)
        rotation = None if now is None else fc.matrix_from_quaternion(now.quaternion)
        carried = None if now is None or not self._window else self._window.carried(now)
        if self._sky is not None:
            return self._estimate_sky(v1, v2, status, now, rotation, carried, ignored, sun_elevation)
        kernel = self._kernel()
        measured = kernel.measure(v1, v2, status)
        window, solution = self._solve(kernel, measured, carried)
        epochs = 1 + len(window)
        shared = None
        if self._shared_errors is not None and solution.used >= 2:
            weight = [0.0 if k in solution.rejected else wk for k, wk in enumerate(measured.weight)]
            shared = self._shared_terms(np.array([v1]), np.array([v2]), np.array([weight]),
                                        np.array([solution.direction]))
        solution = self._with_model_error(kernel, v1, v2, measured, window, epochs, solution,
                                          0.0 if shared is None else float(shared[1][0]))
        if shared is not None:
            (t00, t01), (_, t11) = shared[0][0].tolist()
            solution = solution._replace(fisher=_fisher_with_share(solution.fisher, (t00, t01, t11)))
        if carried is not None and carried.uncertain and self._solved(solution):
            solution = solution._replace(fisher=self._window.fisher(solution, measured, carried, window))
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
        if code == _OK:
            sign, ambiguous = self._sign(s, solution.basis, solution.fisher, rotation, epochs,
                                         sun_elevation)
        else:
            sign, ambiguous = self._prior_sign(s), False
        if code == _INSUFFICIENT:
            nan = math.nan
            s, cov, angles, chi2 = (nan, nan, nan), [nan] * 9, (nan, nan, nan, nan), nan
        else:
            if ambiguous and code == _OK:
                code = _AMBIGUOUS
            s = (sign * s[0], sign * s[1], sign * s[2])
            cov, angles = kernel.spread(s, solution)
            chi2 = solution.chi2
        if now is not None:
            self._window.push(now, measured)
        return build_estimate(self.geometry.sensor_ids, measured.phi, measured.sigma, measured.degree,
                              measured.e_vector, reason, np.array(s), np.array(cov), angles,
                              self.config.solver, code, chi2, rcond, count, epochs, ignored)

    def _solve(self, kernel: CycleKernel, measured: Measured, carried: Carried | None
               ) -> tuple[list[Epoch], Solution]:
        """The cycle with the window's older epochs: solved, and when their rotations into the
        current head frame have an error, solved again with it in the older weights at that
        solution (polsun_core.window.rotation_weights); the older epochs as weighted. The
        errors' correlations go into the covariance afterwards (`Window.fisher`). A degenerate
        solution is left as it is: it fixes no sun to linearise at."""
        if carried is None:
            return [], kernel.solve(measured, [])
        solution = kernel.solve(measured, carried.epochs)
        if not carried.uncertain or not self._solved(solution):
            return carried.epochs, solution
        window = rotation_weights(carried, solution.direction)
        return window, kernel.solve(measured, window)

    def _solved(self, solution: Solution) -> bool:
        """A sun the measurements fix: neither INSUFFICIENT nor DEGENERATE."""
        return solution.used >= 2 and solution.rcond >= self.config.degeneracy_threshold

    def _estimate_sky(self, v1: Sequence[float], v2: Sequence[float], status: Sequence[int],
                      now: Attitude | None, rotation: Matrix | None, carried: Carried | None,
                      ignored: int, sun_elevation: float | None) -> Estimate:
        """`estimate` through the sky fit, which decides status and sign itself. The older
        epochs carry their own weights (the fit weights its measurements itself); when their
        rotations into the current head frame have an error, it enters their weights at the
        last sky estimate's sun, carried into this head frame (the sun moves little in a
        cycle), and its correlations the covariance after the fit (`Window.fisher`), as on
        the single-scattering path."""
        assert self._sky is not None
        window = [] if carried is None else carried.epochs
        guess = None
        if carried is not None and carried.uncertain and self._last_sky is not None \
                and rotation is not None:
            last, then = self._last_sky
            guess = fc.rotate_transposed(rotation, fc.rotate(then, last))
            window = rotation_weights(carried, guess)
        c = self._sky.cycle(v1, v2, status, window, rotation, sun_elevation,
                            self.config.sun_elevation_stddev)
        direction, covariance, angles = c.direction, c.covariance, c.angles
        good = c.status in (_OK, _AMBIGUOUS)
        if guess is not None and carried is not None and good:
            covariance, angles = self._with_rotation_errors(c, carried, window)
        self._last_sky = (direction, rotation) if good and rotation is not None else None
        if now is not None:
            self._window.push(now, c.measured)
        m = c.measured
        return build_estimate(self.geometry.sensor_ids, m.phi, m.sigma, m.degree, m.e_vector, c.reason,
                              np.array(direction), np.array(covariance), angles, self.config.solver,
                              c.status, c.chi2, c.rcond, c.used, 1 + len(window), ignored)

    def _with_rotation_errors(self, c: SkyCycle, carried: Carried, window: list[Epoch]
                              ) -> tuple[list[float], Angles]:
        """A sky-fit cycle's covariance and angles with the correlations of the older epochs'
        rotation errors (`Window.fisher`, its F_s the fit's own, inflation included)."""
        s = c.direction
        e1, e2 = fc.tangent_basis(s)
        cov = c.covariance

        def quad(u: Vec, v: Vec) -> float:
            return sum(u[i] * sum(cov[3 * i + j] * v[j] for j in range(3)) for i in range(3))

        t00, t01, t11 = quad(e1, e1), quad(e1, e2), quad(e2, e2)
        det = t00 * t11 - t01 * t01
        if not det > 0.0:
            return cov, c.angles
        n = self.geometry.size
        rejected = [k for k in range(n) if c.measured.weight[k] > 0.0 and c.reason[k] != sm.REASON_NONE]
        solution = Solution(s, c.used, (t11 / det, -t01 / det, t00 / det), c.chi2, (e1, e2), rejected,
                            c.rcond)
        fisher = self._window.fisher(solution, c.measured, carried, window)
        covariance = fc.covariance((e1, e2), fisher)
        return covariance, fc.azimuth_elevation(s, covariance)

    def _shared_terms(self, u1: np.ndarray, u2: np.ndarray, weight: np.ndarray, s: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
        """The shared errors' tangent covariance (N, 2, 2) and expected χ² (N,) of cycles' single-
        scattering solutions s (N, 3) of weights (N, n) (sky_fit.shared_error_terms)."""
        assert self._shared_errors is not None
        rows = self._settings.rows
        _, jac, _ = info.residuals(np.zeros(weight.shape), rows[:, 0], rows[:, 1], s)
        tangent, expected, _ = shared_error_terms(weight, jac,
                                                  self._shared_errors.angle_covariance(u1, u2, s))
        return tangent, expected

    def _with_model_error(self, kernel: CycleKernel, v1: Sequence[float], v2: Sequence[float],
                          measured: Measured, window: list[Epoch], epochs: int,
                          solution: Solution, expected: float = 0.0) -> Solution:
        """The cycle's solution under the model-error check: the ordinary one, or while the
        model error is on, the cycle re-solved with model-error weights at it and its Fisher
        information divided by the inflation.  A degenerate cycle stays as it is: its geometry,
        not the sky, is what is wrong with it.  The window's cycles share their older epochs:
        each cycle's χ² counts 1/epochs in the check's windows (ModelErrorCheck.observe).
        `expected`: the χ² that errors the sensors share (shared_errors) leave, which the angle
        test and the inflation expect beyond the noise's dof."""
        if solution.used < 2:
            return solution
        degree_chi2, degree_dof = (kernel.degree_test(v1, v2, measured, solution)
                                   if self._check.degree_test_due else (math.nan, 0))
        angle_dof = solution.used - 2 + expected if self._angle_test else 0
        share = 1.0 / epochs
        if not self._check.observe(solution.chi2, angle_dof, degree_chi2, degree_dof, share) \
                or solution.rcond < self.config.degeneracy_threshold:
            return solution
        again = kernel.solve(measured, window, Reweighting(
            solution.direction, self._model_error_variance, solution.rejected, solution.basis,
            solution.fisher, self._readmit_limit))
        inflation = self._check.inflation(again.chi2, again.used - 2 + expected, share)
        f00, f01, f11 = again.fisher
        return again._replace(fisher=(f00 / inflation, f01 / inflation, f11 / inflation))

    def _kernel(self) -> CycleKernel:
        """The chosen kernel; `auto`: the fast one unless the cycle and its window hold more
        than FAST_PATH_MAX_MEASUREMENTS measurements (the window is empty without an attitude)."""
        if self._choice != "auto":
            return self._fast if self._choice == "fast" else self._arrays
        if not self._window:
            return self._small
        older = self._window.measurements
        return self._fast if self.geometry.size + older <= FAST_PATH_MAX_MEASUREMENTS else self._arrays

    def _prior_sign(self, s: Sequence[float]) -> float:
        """The hemisphere prior's side of s, for cycles that are not OK (no chain, no flag)."""
        a = self._axis_floats
        return -1.0 if s[0] * a[0] + s[1] * a[1] + s[2] * a[2] < 0.0 else 1.0

    def _sign(self, s: Sequence[float], basis: tuple[Vec, Vec], fisher: tuple[float, float, float],
              rotation: Matrix | None, epochs: int, sun_elevation: float | None) -> tuple[float, bool]:
        """(sign of s, ambiguous) of an otherwise OK cycle, through the sign chain.

        The evidence is the log-odds of +s from its elevation against its own 1σ (the cycle's
        covariance E F^-1 E^T): above the hemisphere prior's horizon, or, with the ephemeris
        sun's elevation and the orientation, above the true horizon (polsun_core.signs).  The
        chain adds its own log-odds when its last direction is within continuity_max_angle of
        +-s and drops a sign the evidence turns against; AMBIGUOUS when the probability of a
        wrong sign exceeds max_sign_error_probability.  A window's epochs enter the evidence
        of consecutive cycles again, so the evidence counts 1/epochs.
        """
        chain = self._signs
        last = chain.last
        if last is not None and rotation is not None and self._last_rotation is not None:
            # Into the current head frame: u_now = R_now^T R_then u_then
            chain.last = fc.rotate_transposed(rotation, fc.rotate(self._last_rotation, last))
        self._last_rotation = rotation
        reference = None if rotation is None else sun_elevation
        # The evidence's vertical: R^T e_z (the ENU vertical in the head frame, R's third row)
        # against the ephemeris, else the prior's axis.
        up = self._axis_floats if rotation is None or reference is None else rotation[2]
        return chain.decide_at(s, basis, fisher, up, reference, self.config.sun_elevation_stddev,
                               1.0 / epochs)

    # ----------------------------------------------------------------- many cycles
    def estimate_batch(self, u1: np.ndarray, u2: np.ndarray, channel_status: np.ndarray,
                       sensors_ignored: np.ndarray | None = None,
                       orientation: np.ndarray | None = None) -> BatchEstimate:
        """Estimate N cycles at once; columns follow geometry.sensor_ids; no window.

        Gives the same numbers (to rounding) as calling `estimate` on each cycle in order, and
        updates the continuity state the same way; the sky fit's to its δ tolerance
        (sky_fit.SkyFit.fit_batch).  sensors_ignored (N,)
        is carried into the result for `BatchEstimate.cycle` (estimate.SensorOrder.batch gives
        all four arrays).  orientation (N, 4): each cycle's head orientation (x, y, z, w, head
        → ENU) for the sky fit, which takes its local vertical from it and carries the sign
        chain through the head's turns, as `estimate` does (without fusing epochs).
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
        rotation = None
        if orientation is not None:
            if self._sky is None:
                invalid("orientation", "a batch's orientation is for the sky fit (fit_sky_model) only")
            quaternions = np.asarray(orientation, dtype=float)
            if quaternions.shape != (shape[0], 4):
                invalid("orientation", f"expected shape ({shape[0]}, 4), got {quaternions.shape}")
            rotation = matrix_from_quaternion(quaternions)
        self._window.clear()
        # Chunks keep the (cycles, sensors) temporaries in cache; the continuity state carries
        # over from chunk to chunk exactly as from cycle to cycle.
        step = max(1, BATCH_CHUNK_ELEMENTS // self.geometry.size)
        parts = [self._estimate_chunk(u1[k:k + step], u2[k:k + step], status[k:k + step],
                                      None if rotation is None else rotation[k:k + step])
                 for k in range(0, max(shape[0], 1), step)]
        arrays = {name: parts[0][name] if len(parts) == 1 else np.concatenate([p[name] for p in parts])
                  for name in parts[0]}
        return BatchEstimate(**arrays, sensors_ignored=ignored, sensor_ids=self.geometry.sensor_ids,
                             solver=self.config.solver)

    def _estimate_chunk(self, u1: np.ndarray, u2: np.ndarray, status: np.ndarray,
                        rotation: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """The array fields of `estimate_batch` for consecutive cycles, continuing the state."""
        if self._sky is not None:
            return self._sky.batch(u1, u2, status, rotation)
        st = self._settings
        phi, sigma, degree, reason, weight = measure_arrays(u1, u2, status, st.unit_angle, st.noise,
                                                            st.min_degree)
        rows = st.rows
        # The rows are shared by all cycles: (n, 3) rather than broadcast to (N, n, 3), so the
        # projections are matrix products.
        ordinary = solve_arrays(st.solver, rows[:, 0], rows[:, 1], phi, weight, st.chi2)
        shared = None
        if self._shared_errors is not None:
            with np.errstate(invalid="ignore"):
                shared = self._shared_terms(u1, u2, np.where(ordinary.outlier, 0.0, weight),
                                            np.where(np.isfinite(ordinary.direction), ordinary.direction,
                                                     (0.0, 0.0, 1.0)))
        out = self._batch_model_error(ordinary, u1, u2, phi, degree, weight,
                                      None if shared is None else shared[1])
        if shared is not None:
            # F⁻¹ + the shared errors' share, back as information (unchanged where F is singular)
            with np.errstate(invalid="ignore", over="ignore"):
                joint = info.inverse_2x2(info.inverse_2x2(out.fisher) + shared[0])
            keep = ~np.all(np.isfinite(joint), axis=(1, 2)) | (out.rcond <= 0.0)
            out = out._replace(fisher=np.where(keep[:, None, None], out.fisher, joint))
        reason = np.where(out.outlier, sm.REASON_OUTLIER, reason)
        code = np.where(out.used < 2, _INSUFFICIENT,
                        np.where(out.rcond < self.config.degeneracy_threshold, _DEGENERATE,
                                 _OK))
        sign, ambiguous = self._batch_signs(out.direction, out.basis, out.fisher, code == _OK)
        code = np.where(ambiguous, _AMBIGUOUS, code)
        insufficient = code == _INSUFFICIENT
        s = np.where(insufficient[..., None], np.nan, out.direction * sign[..., None])
        cov = np.where(insufficient[..., None, None], np.nan, info.covariance(out.basis, out.fisher))
        az, el, az_sd, el_sd = angles_arrays(s, cov)
        used = reason == sm.REASON_NONE
        return {"phi": phi, "phi_stddev": sigma, "degree": degree,
                "e_vector": e_vectors(rows[:, 0], rows[:, 1], phi), "used": used, "reason": reason,
                "direction": s, "covariance": cov.reshape((*cov.shape[:-2], 9)), "azimuth": az,
                "elevation": el, "azimuth_stddev": az_sd, "elevation_stddev": el_sd,
                "sensors_used": np.count_nonzero(used, axis=-1), "status": code,
                "chi2": np.where(insufficient, np.nan, out.chi2), "reciprocal_condition": out.rcond}

    def _batch_model_error(self, out: ArraySolution, u1: np.ndarray, u2: np.ndarray, phi: np.ndarray,
                           degree: np.ndarray, weight: np.ndarray, expected: np.ndarray | None = None
                           ) -> ArraySolution:
        """`_with_model_error` over consecutive cycles (the check's tests do not depend on the
        inflation, so all cycles are observed first, then the re-solved ones inflated in order)."""
        st = self._settings
        rows = st.rows
        solved = np.flatnonzero(out.used >= 2)
        is_due = self._check.degree_tests_due(solved.size)
        due = solved[is_due]
        degree_chi2, degree_dof = np.full(solved.size, math.nan), np.zeros(solved.size, dtype=np.int64)
        with np.errstate(invalid="ignore", divide="ignore"):
            degree_chi2[is_due], degree_dof[is_due] = degree_chi2_arrays(
                degree[due], sm.degree_variance(u1[due], u2[due], st.unit_angle, st.noise),
                (weight[due] > 0.0) & ~out.outlier[due], rows[:, 2], out.direction[due],
                out.basis[due], out.fisher[due])
        more = np.zeros(out.used.shape) if expected is None else expected
        angle_dof = out.used[solved] - 2 + more[solved] if self._angle_test else np.zeros(solved.size)
        active = self._check.observe_many(out.chi2[solved], angle_dof, degree_chi2, degree_dof)
        idx = solved[active & (out.rcond[solved] >= self.config.degeneracy_threshold)]
        if idx.size == 0:
            return out
        a, b = rows[:, 0], rows[:, 1]
        reweighted = model_error_weights(weight[idx], phi[idx], a, b, out.direction[idx],
                                         self._model_error_variance, out.outlier[idx], out.fisher[idx],
                                         self._readmit_limit)
        again = solve_arrays(st.solver, a, b, phi[idx], reweighted, st.chi2)
        again.outlier[...] |= (weight[idx] > 0.0) & (reweighted == 0.0)  # kept out: outliers
        inflation = self._check.inflation_many(again.chi2, again.used - 2 + more[idx])
        merged = []
        for name, before, part in zip(ArraySolution._fields, out, again):
            whole = before.copy()
            whole[idx] = part / inflation[:, None, None] if name == "fisher" else part
            merged.append(whole)
        return ArraySolution(*merged)

    def _batch_signs(self, s: np.ndarray, basis: np.ndarray, fisher: np.ndarray, candidate: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
        """`_sign` over consecutive cycles (no attitude): sign per cycle and AMBIGUOUS flags; the
        cycles that are not candidates (not OK otherwise) take the prior's side unflagged.

        Vectorised when every candidate's prior evidence alone outweighs a full chain against it
        and no continuity contradicts the prior: then `_sign` keeps the prior's side, flags
        nothing and leaves the chain at MAX_LOG_ODDS.  Otherwise `_sign` cycle by cycle.
        """
        sign = np.where(s @ self._axis < 0.0, -1.0, 1.0)
        ambiguous = np.zeros(s.shape[0], dtype=bool)
        idx = np.flatnonzero(candidate)
        if idx.size == 0:
            return sign, ambiguous
        sc, e, f = s[idx], np.swapaxes(basis[idx], -1, -2), fisher[idx]
        g = e @ self._axis
        det = f[:, 0, 0] * f[:, 1, 1] - f[:, 0, 1] ** 2
        with np.errstate(divide="ignore", invalid="ignore"):
            var = (f[:, 1, 1] * g[:, 0] ** 2 - 2.0 * f[:, 0, 1] * g[:, 0] * g[:, 1]
                   + f[:, 0, 0] * g[:, 1] ** 2) / det
            dot = np.clip(sc @ self._axis, -1.0, 1.0)
            t = np.arcsin(dot) * np.sqrt(1.0 - dot * dot) / np.sqrt(var)
        if decisive_run(self._signs, sc * sign[idx, None], np.where(det > 0.0, t, np.nan), self._decisive_t):
            self._last_rotation = None
            return sign, ambiguous
        # Plain floats, as `estimate` gives them to `_sign`: both paths take the same decisions.
        el, fl = e.tolist(), f.tolist()
        for j, (k, v) in enumerate(zip(idx.tolist(), sc.tolist())):
            (f00, f01), (_, f11) = fl[j]
            sign[k], ambiguous[k] = self._sign(v, (el[j][0], el[j][1]), (f00, f01, f11), None, 1, None)
        return sign, ambiguous
