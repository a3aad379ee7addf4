"""Sun fit under a sky model, honest under model error: the estimator's default kernel.

Given the polarization angles of a batch of cycles (φ and its noise variance from seed eq. 5)
and their degrees, `SkyFit.fit`:

1. weights each sensor by 1 / (σ_φ² + σ_m²), σ_m = model_error / d the model-error angle at
   the sensor's model degree d (information.model_error_variance: large near the sun, the
   antisun and, for Berry, the neutral points);
2. solves maximum likelihood under the sky model (solvers.ml_model, the model of
   polsun_core.sky, which the simulator uses too, with its analytic Jacobian), re-weighting
   once at the solution;
3. drops clouded sensors: a measured degree far below what the model predicts at the sensor
   for that sun (`clouded`), all of them at once, and solves again without them; there is no
   degree gate where the model itself expects a low degree (near the sun, the antisun and the
   neutral points eq. 5 weights the sensor down instead);
4. drops χ² outliers (a cloud's random E-vector at a degree the test above cannot tell) one at
   a time, worst leverage-corrected standardized residual first (at most `max_outliers` a
   cycle: a camera's frame has dropped its own many at a time before, kernels.solve_rejecting),
   the χ² without what δ's uncertainty explains (`delta_share`);
5. for Berry, moves the sun to the window's δ after the cycle (`_settle`), inflates the
   covariance by λ = max(1, χ²/dof over the window) (the Birge ratio) and adds the fitted δ's
   own uncertainty carried into the sun;
6. picks the sign from the probability of a wrong sign (polsun_core.signs).

Slowly varying nuisances tracked over a window of ``window_cycles`` (polsun_core.sky_window:
exponential forgetting, factor 1 − 1/window): λ, and for Berry the neutral-point distance δ
(recursive Gauss-Newton on q = δ² with the sun marginalised, from the configured δ; its 1σ
from the accumulated information). A cycle's sun is taken at the δ the window holds once it
has taken that cycle: the joint estimate of the sun and δ, so that the first cycles, which
move δ most, are not left at the configured one.

Why the model error is a fixed parameter and not also fitted from the residuals: a model
error that is smooth over the sky (Rayleigh on a Berry sky near the sun) looks much like a
shifted sun, so most of it goes into the estimate and little into the residuals. Fitting its
scale to the residuals gave a mean NEES of 13 there, a fixed 1° with λ 2.9, 1.5° 1.4
(bench/sky_accuracy.py).

`fit` uses the state at the start of its cycles, which it then takes in order, so results
depend on how the cycles are split, as a slowly varying estimate does; `fit_batch` fits each
cycle at the state the cycles before it leave, as `fit` one cycle at a time (the live path),
vectorised over all of them in passes (`_settle`). polsun_core.fast_sky is `fit` of one cycle
on plain floats (the estimator's single cycles).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from statistics import NormalDist
from typing import NamedTuple, TypeVar

import numpy as np

from polsun_core import information as info
from polsun_core.fast_cycle import rotate
from polsun_core.signs import (
    MAX_LOG_ODDS,
    SignChain,
    decisive_ratio,
    decisive_run,
    elevation_and_stddev,
    elevation_from,
    ephemeris_log_odds,
    prior_log_odds,
)
from polsun_core.sky import SKY_MODELS, BerrySky, BerryViews, SkyModel, Zenith, berry_views, make_sky_model
from polsun_core.sky_window import NEUTRAL_POINT_RANGE_DEG, NuisanceWindow, Terms
from polsun_core.solvers import e_vectors, eigen, ml_model

FloatOrArray = TypeVar("FloatOrArray", float, np.ndarray)

LOCATED_RCOND = 1e-3
"""Reciprocal condition of the other sensors' information from which they locate the sun well
enough for the curvature term (the estimator's default degeneracy threshold)."""

MODEL_ERROR_DEFAULT_DEG = {"rayleigh": 1.5, "berry": 0.0}
"""Default model-error angle (1σ at degree 1) per sky model. Rayleigh: its angles differ from
Berry's (δ = 20°) by 0.25–1.8° × 1/d, 1.1–1.8° away from 90° from the sun
(bench/sky_accuracy.py --model-error-profile), and measured skies differ from Rayleigh by < 1°
at 40 % and < 5° at 90 % of points (Wang et al., Sensors 2014); 1.5° keeps Rayleigh's NEES on
a Berry sky ≤ 3 at every sun elevation of the config head (1° did on the mean only, with 5.5
at 45°). Berry: 0, it is the simulator's sky and no measured residual of it is at hand; on a
real sky set it from data, the covariance inflation covers what residuals show."""

MODEL_ERROR_MAX_DEG = 30.0
"""Largest model-error angle accepted (at degree 1)."""

CLOUD_REFERENCE_DEGREE = 0.25
"""Model degree (d_max = 1) from which a sensor's measured degree over the model's is taken as
the sky's maximum degree in `SkyFit.clouded`: nearer the sun, the antisun or a neutral point
that ratio is noise over a small number."""

CLOUD_ROUNDS = 3
"""Rounds of the cloud test at most, each on the sun solved without the sensors the rounds
before it dropped (a cloud pulls the first sun, and with it the predictions)."""

REFIT_STDDEVS = 1.0
"""A cycle whose δ² moves by more than this many of its 1σ when the window takes it is fitted
again at the new δ (`SkyFit._settle`); a smaller move is followed to first order."""


RESOLVED_RATIO = 2.0
"""Measured degree over its own 1σ below which a sensor's angle is not resolved (`resolved`)."""

LOW_RATIO_WEIGHT = 1.0
"""c of `angle_variance`."""


def angle_variance(phi_var: FloatOrArray, degree: FloatOrArray, degree_var: FloatOrArray) -> FloatOrArray:
    """σ_φ² (seed eq. 5 at the measured voltages) × (1 + c σ_d² / d²): at a low degree over its own
    noise the measured degree is biased up (its noise adds in quadrature) and eq. 5, ~1/d², too
    small; the angle's tails are heavier than a normal's."""
    return phi_var * (1.0 + LOW_RATIO_WEIGHT * degree_var / (degree * degree))


def resolved(degree: np.ndarray, degree_var: np.ndarray) -> np.ndarray:
    """Whether a measured degree is RESOLVED_RATIO of its 1σ above 0: else the angle is noise."""
    return degree * degree >= RESOLVED_RATIO * RESOLVED_RATIO * degree_var


@dataclass(frozen=True)
class SkyFitConfig:
    """Settings of the sky-model fit (radians unless ``_deg``)."""

    sky_model: str = "berry"
    neutral_point_distance_deg: float = 20.0
    """Berry: δ, the start of the fit (or the value, if not fitted)."""
    fit_neutral_point_distance: bool = True
    model_error_deg: float = -1.0
    """1σ of the model's E-vector angle at model degree 1 (90° from the sun); < 0: the sky
    model's own default (MODEL_ERROR_DEFAULT_DEG)."""
    window_cycles: int = 200
    """Effective length of the window of the χ²/dof and δ trackers."""
    cloud_degree_fraction: float = 0.5
    """A sensor whose measured degree is significantly below this fraction of the degree the
    sky model predicts there (times the cycle's maximum degree) is clouded (`SkyFit.clouded`);
    0: no cloud test."""
    chi2_significance: float = 1e-3
    max_sign_error_probability: float = 1e-3
    continuity_max_angle: float = math.radians(30.0)

    def __post_init__(self) -> None:
        if self.sky_model not in SKY_MODELS:
            raise ValueError(f"sky_model: must be one of {sorted(SKY_MODELS)}, got {self.sky_model!r}")
        low, high = NEUTRAL_POINT_RANGE_DEG
        if not low <= self.neutral_point_distance_deg <= high:
            raise ValueError(f"neutral_point_distance_deg: must be in [{low:g}, {high:g}], got "
                             f"{self.neutral_point_distance_deg}")
        if not (math.isfinite(self.model_error_deg) and self.model_error_deg <= MODEL_ERROR_MAX_DEG):
            raise ValueError(f"model_error_deg: must be finite and <= {MODEL_ERROR_MAX_DEG:g} (< 0: "
                             f"the model's default), got {self.model_error_deg}")
        if isinstance(self.window_cycles, bool) or not isinstance(self.window_cycles, int) \
                or self.window_cycles < 1:
            raise ValueError(f"window_cycles: must be an integer >= 1, got {self.window_cycles!r}")
        if not 0.0 <= self.cloud_degree_fraction <= 1.0:
            raise ValueError(f"cloud_degree_fraction: must be in [0, 1], got {self.cloud_degree_fraction}")
        if not 0.0 < self.chi2_significance < 1.0:
            raise ValueError(f"chi2_significance: must be in (0, 1), got {self.chi2_significance}")
        if not 0.0 < self.max_sign_error_probability < 0.5:
            raise ValueError("max_sign_error_probability: must be in (0, 0.5), got "
                             f"{self.max_sign_error_probability}")


@dataclass(frozen=True)
class SkyFitState:
    """The window's nuisance estimates, for /diagnostics."""

    covariance_inflation: float
    """λ ≥ 1 applied to the covariance."""
    chi2_per_dof: float
    """Window mean of χ²/dof with the current weights (NaN before any cycle)."""
    model_error_deg: float
    """The model-error angle in use (at degree 1)."""
    neutral_point_distance_deg: float
    neutral_point_distance_stddev_deg: float
    """1σ of the fitted δ (inf while not fitted)."""


NEUTRAL_POINT_TOLERANCE = 0.01
"""`SkyFit.fit_batch` fits a cycle again until the δ² (and δ²'s spread) it was fitted at is
within this many of the window's δ²'s 1σ (of the spread) of the state before it: its sun then
differs from `fit`'s, cycle by cycle, by at most ~1 % of the share δ's uncertainty has in its
1σ (seen: 1e-4 of the 1σ)."""

MAX_PASSES = 6
"""Passes of `SkyFit.fit_batch` over its cycles at most; the refits converge fast, as each one
follows a linearised score."""


class Degrees(NamedTuple):
    """What the cloud test needs of each measurement (N, n): the measured degree (NaN where it
    is not to be tested, e.g. a window's older epochs) and its variance."""

    degree: np.ndarray
    variance: np.ndarray

    def at(self, idx: np.ndarray) -> Degrees:
        return Degrees(self.degree[idx], self.variance[idx])


class _Sky:
    """The fit's sky model at its cycles' rows (a, b: (m, 3) shared or (N, m, 3)) and vertical
    ((3,) or (N, 3)), with δ (rad, (N,)) and, with δ fitted, q = δ²'s variance (rad⁴, (N,)) per
    cycle: residuals and ML, the views computed once."""

    def __init__(self, model: SkyModel, a: np.ndarray, b: np.ndarray, zenith: np.ndarray,
                 delta: np.ndarray | None, views: BerryViews | None = None,
                 spread: np.ndarray | None = None, shared: np.ndarray | None = None) -> None:
        self.model, self.a, self.b, self.zenith, self.delta = model, a, b, zenith, delta
        if views is None and isinstance(model, BerrySky):
            views = berry_views(a, b, zenith)
        self.views = views
        self.spread = spread
        self.shared = shared
        """(N, m, m): the φ errors the measurements share beyond their noise (`SkyFit.fit`)."""

    def at(self, idx: np.ndarray) -> _Sky:
        """The same for cycles idx."""
        a, b = (self.a, self.b) if self.a.ndim == 2 else (self.a[idx], self.b[idx])
        return _Sky(self.model, a, b, self.zenith if self.zenith.ndim == 1 else self.zenith[idx],
                    None if self.delta is None else self.delta[idx],
                    None if self.views is None else self.views.cycles(idx),
                    None if self.spread is None else self.spread[idx],
                    None if self.shared is None else self.shared[idx])

    def residuals(self, phi: np.ndarray, s: np.ndarray, with_delta: bool) -> info.ModelResiduals:
        return info.model_residuals(self.model, phi, self.a, self.b, s, self.zenith, self.views, self.delta,
                                    with_delta)

    def solve(self, phi: np.ndarray, w: np.ndarray, s: np.ndarray,
              at_start: info.ModelResiduals | None = None) -> np.ndarray:
        """ML from s; `at_start`: the residuals there (`residuals`), not computed again."""
        return ml_model(self.model, self.a, self.b, phi, w, s, self.zenith, self.views, self.delta,
                        None if at_start is None else at_start[:3])


class _Solved(NamedTuple):
    """Cycles solved under the model, before the window's state enters (unsigned s)."""

    direction: np.ndarray
    residual: np.ndarray
    jacobian: np.ndarray
    basis: np.ndarray
    weight: np.ndarray
    used: np.ndarray
    outlier: np.ndarray
    clouded: np.ndarray
    delta_derivative: np.ndarray | None
    """dφ/dq (q = δ²) of the used measurements, 0 elsewhere (with δ fitted)."""

    def chi2(self) -> tuple[np.ndarray, np.ndarray]:
        """χ² of the used measurements and their count, per cycle."""
        return (np.sum(self.weight * np.where(self.used, self.residual, 0.0) ** 2, axis=-1),
                np.count_nonzero(self.used, axis=-1))

    def merged(self, idx: np.ndarray, part: _Solved) -> _Solved:
        """These cycles with cycles idx replaced by `part`'s."""
        g, h = self.delta_derivative, part.delta_derivative
        d, r, j, b, w, u, o, c = (_merged(whole, idx, piece) for whole, piece in zip(self[:8], part[:8]))
        return _Solved(d, r, j, b, w, u, o, c, None if g is None or h is None else _merged(g, idx, h))

    def sensitivity(self) -> np.ndarray:
        """ds/dq on the tangent plane (N, 2), −F⁻¹ Jᵀ W g (0 where F is singular): how the sun
        moves with δ²."""
        assert self.delta_derivative is not None
        jac, w = self.jacobian, self.weight
        with np.errstate(invalid="ignore", over="ignore"):
            sens = np.einsum("...ij,...j->...i", info.inverse_2x2(info.fisher_information(jac, w)),
                             np.einsum("...ni,...n->...i", jac, w * self.delta_derivative))
        return np.where(np.isfinite(sens), -sens, 0.0)


class SkyFit:
    """The fit with its window state (see the module docstring)."""

    def __init__(self, config: SkyFitConfig, a: np.ndarray, b: np.ndarray,
                 max_outliers: int | None = None) -> None:
        """max_outliers: χ² outliers a cycle may drop one at a time (None: until its χ² passes)."""
        self.config = config
        self.max_outliers = max_outliers
        self.a = np.asarray(a, dtype=float)
        self.b = np.asarray(b, dtype=float)
        self._chi2_limits = [math.inf, info.chi2_quantile(1.0 - config.chi2_significance, 1)]
        self._cloud_z = NormalDist().inv_cdf(1.0 - config.chi2_significance)
        """Standard-normal quantile by which a degree must fall short to count as clouded."""
        self.signs = SignChain(config.max_sign_error_probability,
                               math.cos(config.continuity_max_angle))
        self._decisive = decisive_ratio(MAX_LOG_ODDS + math.log(1.0 / config.max_sign_error_probability))
        """|elevation / 1σ| whose prior evidence outweighs a full chain against it (`fit_batch`)."""
        self.window = NuisanceWindow(1.0 - 1.0 / config.window_cycles, config.neutral_point_distance_deg)
        self.reset()

    def reset(self) -> None:
        """Back to the configured δ and model error; forget the window and the sign chain."""
        self.window = NuisanceWindow(self.window.forget, self.config.neutral_point_distance_deg)
        self.signs.reset()

    @property
    def model(self) -> SkyModel:
        """The sky model with the current δ and d_max = 1 (the estimator's degrees are relative)."""
        if self.config.sky_model == "berry":
            return BerrySky(1.0, self.window.delta)
        return make_sky_model(self.config.sky_model)

    @property
    def model_error_deg(self) -> float:
        configured = self.config.model_error_deg
        return MODEL_ERROR_DEFAULT_DEG[self.config.sky_model] if configured < 0.0 else configured

    @property
    def fits_delta(self) -> bool:
        return self.config.sky_model == "berry" and self.config.fit_neutral_point_distance

    @property
    def cloud_z(self) -> float:
        return self._cloud_z

    @property
    def inflation(self) -> float:
        return self.window.inflation

    def state(self) -> SkyFitState:
        window = self.window
        sd = window.delta_stddev_deg if self.fits_delta else math.inf
        return SkyFitState(
            covariance_inflation=window.inflation,
            chi2_per_dof=window.chi2_sum / window.dof_sum if window.dof_sum > 0.0 else math.nan,
            model_error_deg=self.model_error_deg,
            neutral_point_distance_deg=window.delta if self.config.sky_model == "berry" else math.nan,
            neutral_point_distance_stddev_deg=sd)

    def clouded(self, model_degree: np.ndarray, degrees: Degrees, used: np.ndarray) -> np.ndarray:
        """Used measurements (N, n) whose measured degree d_i falls significantly short of the
        prediction: f k m_i − d_i > z σ_d,i, m_i the model's degree at the sensor (d_max = 1)
        for the cycle's sun, f = cloud_degree_fraction, z the standard-normal quantile at
        1 − chi2_significance and k the sky's maximum degree, the cycle's largest d_i / m_i of
        the sensors at m_i ≥ CLOUD_REFERENCE_DEGREE (at most 1; none: no test).

        Why the largest: a cloud lowers the degree, never raises it, and usually on several
        sensors at once; a sky that is evenly thinned (haze, thin overcast) keeps its angle
        pattern and is no reason to drop a sensor. Why a fraction f < 1 of the prediction: the
        models' degree patterns are coarser than their angles (real skies fall short of them
        near the horizon), while a cloud takes the degree to a small fraction of the sky's."""
        fraction = self.config.cloud_degree_fraction
        if fraction <= 0.0:
            return np.zeros(used.shape, dtype=bool)
        d = degrees.degree
        with np.errstate(invalid="ignore", divide="ignore"):
            reference = used & (model_degree >= CLOUD_REFERENCE_DEGREE) & np.isfinite(d)
            ratio = np.where(reference, d / np.where(reference, model_degree, 1.0), -np.inf)
            k = np.minimum(np.max(ratio, axis=-1, keepdims=True, initial=-np.inf), 1.0)
            short = fraction * np.where(np.isfinite(k), k, 0.0) * model_degree - d
            return used & np.isfinite(k) & (short > self._cloud_z * np.sqrt(degrees.variance))

    def limits(self, size: int) -> np.ndarray:
        """χ² limits by residual dof 0..size (dof 0: none; dof 1 only for the final check)."""
        while len(self._chi2_limits) <= size:
            self._chi2_limits.append(info.chi2_limit(1.0 - self.config.chi2_significance,
                                                     len(self._chi2_limits)))
        return np.asarray(self._chi2_limits)

    def _weights(self, sky: _Sky, phi: np.ndarray, s: np.ndarray, noise_var: np.ndarray, used: np.ndarray
                 ) -> tuple[np.ndarray, info.ModelResiduals]:
        """Weights at sun s and the model's residuals there.

        Besides noise and model error, each sensor's variance has the curvature term
        ½ (|J_i|² σ_s,−i²)², σ_s,−i² = ½ tr F_−i⁻¹ the sun's variance from the other sensors:
        the second-order error of the predicted φ over the sun's uncertainty (|∂²φ| ~ |J|²
        near a singular point, where φ turns about the sun or a neutral point). It vanishes
        for ordinary sensors (~1e-9 rad² against σ_φ² ~ 1e-4) and keeps an estimate that
        sits on a sensor's singular point from claiming that sensor's unbounded information.
        With δ fitted, the same of q = δ²'s uncertainty, ½ (g_i² σ_q²)², g_i = dφ_i/dq: near
        the sun at a small δ, g grows as 1/(distance from the sun)² and φ is linear in q only
        over a range ~ that distance², so without it a sensor there claimed both the sun's and
        δ's information from a linearisation that does not hold (δ on a single-scattering sky
        wandered over 3σ of its claimed 1σ).
        """
        res = sky.residuals(phi, s, self.fits_delta)
        model_var = info.model_error_variance(res.degree, math.radians(self.model_error_deg))
        g = res.delta_derivative
        if g is not None and sky.spread is not None:
            with np.errstate(over="ignore", invalid="ignore"):
                split = 0.5 * (g * g * np.reshape(sky.spread, (-1, 1))) ** 2
            model_var = model_var + np.where(np.isfinite(split), split, np.inf)
        jac = res.jacobian
        j0, j1 = jac[..., 0], jac[..., 1]
        with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
            w = np.where(used, 1.0 / (noise_var + model_var), 0.0)
            # F − w_i J_iᵀ J_i of each sensor, by its components
            w0, w1 = w * j0, w * j1
            o00 = np.sum(w0 * j0, axis=-1, keepdims=True) - w0 * j0
            o01 = np.sum(w0 * j1, axis=-1, keepdims=True) - w0 * j1
            o11 = np.sum(w1 * j1, axis=-1, keepdims=True) - w1 * j1
            det = o00 * o11 - o01 * o01
            sun_var = np.where(det > 0.0, 0.5 * (o00 + o11) / det, np.inf)
            curvature = 0.5 * ((j0 * j0 + j1 * j1) * sun_var) ** 2
            # Only where the others do locate the sun (not with two sensors, say): else their
            # "variance" is that of a degenerate geometry, not of the sun.
            located = info.reciprocal_condition_of(o00, o01, o11) >= LOCATED_RCOND
            curvature = np.where(located & np.isfinite(curvature), curvature, 0.0)
            w = np.where(used, 1.0 / (noise_var + model_var + curvature), 0.0)
        return w, res

    def _afresh(self, sky: _Sky, phi: np.ndarray, noise_var: np.ndarray, used: np.ndarray, w: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, info.ModelResiduals]:
        """Cycles solved again from their used measurements' eigenvector at weights w (not from
        the old solution, which what was dropped had pulled: from there the next worst residual
        can be a good sensor's): sun, weights and residuals."""
        w = np.where(used, w, 0.0)
        s = eigen(e_vectors(sky.a, sky.b, phi), w)
        s = sky.solve(phi, w, s)
        w, part = self._weights(sky, phi, s, noise_var, used)
        s = sky.solve(phi, w, s, part)
        w, part = self._weights(sky, phi, s, noise_var, used)
        return s, w, part

    def _solve(self, sky: _Sky, phi: np.ndarray, noise_var: np.ndarray, used: np.ndarray,
               start: np.ndarray, degrees: Degrees | None, rounds: int = 2) -> _Solved:
        """Steps 1–4 of the module docstring for N cycles from start directions (N, 3), with
        `rounds` of weights and ML before the final weights; no cloud test without `degrees`."""
        used = np.array(used, dtype=bool)
        phi = np.where(used, phi, 0.0)
        noise_var = np.where(used, noise_var, 1.0)
        s = np.array(start, dtype=float)
        for _ in range(rounds):  # weights at the start, then at the solution
            w, there = self._weights(sky, phi, s, noise_var, used)
            s = sky.solve(phi, w, s, there)
        w, res = self._weights(sky, phi, s, noise_var, used)
        r, jac, basis, g = res.residual, res.jacobian, res.basis, res.delta_derivative
        model_degree = res.degree
        clouded = np.zeros(used.shape, dtype=bool)
        outlier = np.zeros(used.shape, dtype=bool)

        def again(idx: np.ndarray) -> None:
            sub = sky.at(idx)
            s[idx], w[idx], part = self._afresh(sub, phi[idx], noise_var[idx], used[idx], w[idx])
            r[idx], jac[idx], basis[idx] = part.residual, part.jacobian, part.basis
            model_degree[idx] = part.degree
            if g is not None and part.delta_derivative is not None:
                g[idx] = part.delta_derivative

        check = np.arange(s.shape[0])
        for _ in range(CLOUD_ROUNDS if degrees is not None else 0):
            found = self.clouded(model_degree[check], degrees.at(check), used[check])  # type: ignore[union-attr]
            hit = np.any(found, axis=-1)
            if not np.any(hit):
                break
            check = check[hit]
            used[check] &= ~found[hit]
            clouded[check] |= found[hit]
            again(check)
        limits = self.limits(used.shape[-1])
        limits_test = np.where(np.arange(limits.size) >= 2, limits, np.inf)
        check = np.arange(s.shape[0])
        dropped = 0
        while check.size and (self.max_outliers is None or dropped < self.max_outliers):
            dropped += 1
            wc = w[check]
            chi2 = np.sum(wc * r[check] ** 2, axis=-1)
            dof = np.count_nonzero(wc > 0.0, axis=-1) - 2
            limit = limits_test[np.clip(dof, 0, None)]
            fail = chi2 > limit
            if g is not None and sky.spread is not None and np.any(fail):
                # δ's share only where the χ² fails without it: it can only lower the χ²
                at = check[fail]
                share = delta_share(w[at], jac[at], g[at], r[at], sky.spread[at])
                fail[fail] = chi2[fail] - share > limit[fail]
            if not np.any(fail):
                break
            idx = check[fail]
            jf, wf = jac[idx], w[idx]
            with np.errstate(invalid="ignore", over="ignore"):
                lev = wf * np.einsum("...ni,...ij,...nj->...n", jf,
                                     info.inverse_2x2(info.fisher_information(jf, wf)), jf)
                score = np.where(wf > 0.0, wf * r[idx] ** 2 / np.maximum(1.0 - lev, 1e-12), -1.0)
            worst = np.argmax(score, axis=-1)
            used[idx, worst] = False
            outlier[idx, worst] = True
            again(idx)
            check = idx
        return _Solved(s, r, jac, basis, w, used, outlier, clouded,
                       None if g is None else np.where(used, g, 0.0))

    def _window_terms(self, solved: _Solved) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """What the window takes of each cycle: χ², count of measurements, and with δ fitted q's
        information and score with the sun marginalised (Schur complement; else NaN)."""
        w, jac, g = solved.weight, solved.jacobian, solved.delta_derivative
        chi2, count = solved.chi2()
        if g is None:
            nan = np.full(count.shape, math.nan)
            return chi2, count, nan, nan
        return (chi2, count, *delta_information(w, jac, g, solved.residual))

    @staticmethod
    def _shared(solved: _Solved, shared: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`shared_error_terms` of the cycles."""
        return shared_error_terms(solved.weight, solved.jacobian, shared, solved.delta_derivative)

    def _summarise(self, solved: _Solved, inflation: np.ndarray | float, delta_error: np.ndarray | float,
                   shared: np.ndarray | None = None, spread: np.ndarray | None = None
                   ) -> dict[str, np.ndarray]:
        """Step 5 with the window's inflation and the mean square error of q the model takes
        (one value or one per cycle), and the errors the measurements share (`_shared`; not
        inflated: the inflation is what the residuals show beyond them): covariance, χ², count,
        consistency, rcond. `spread`: the variance of q each cycle was fitted with."""
        w, used, jac, g = solved.weight, solved.used, solved.jacobian, solved.delta_derivative
        f = info.fisher_information(jac, w)
        chi2, count = solved.chi2()
        # What the outlier test left must itself pass a χ² test (dof 1 too, where no sensor can
        # be singled out), δ's share taken off as there: else the cycle is inconsistent and
        # must not count as good.
        limit = self.limits(used.shape[-1])[np.clip(count - 2, 0, None)]
        consistent = ~(chi2 > limit)
        if g is not None and spread is not None and not np.all(consistent):
            at = np.flatnonzero(~consistent)
            share = delta_share(w[at], jac[at], g[at], solved.residual[at], spread[at])
            consistent[at] = ~(chi2[at] - share > limit[at])
        cov_t = info.inverse_2x2(f)
        with np.errstate(invalid="ignore", over="ignore"):  # inf * 0 where F is singular
            if g is not None:
                # The fitted δ²'s own error, carried into the sun along ds/dq.
                sens = solved.sensitivity()
                cov_t = cov_t + np.einsum("...i,...j->...ij", sens, sens) * np.reshape(delta_error,
                                                                                        (-1, 1, 1))
            basis = solved.basis
            cov = basis @ cov_t @ np.swapaxes(basis, -1, -2) * np.reshape(inflation, (-1, 1, 1))
            if shared is not None:
                cov = cov + basis @ self._shared(solved, shared)[0] @ np.swapaxes(basis, -1, -2)
        return {"covariance": cov, "chi2": chi2, "count": count, "consistent": consistent,
                "outlier": solved.outlier, "clouded": solved.clouded, "rcond": info.reciprocal_condition(f),
                "used": used}

    def _terms(self, solved: _Solved, at: np.ndarray, weight: float = 1.0,
               shared: np.ndarray | None = None) -> list[Terms | None]:
        """The cycles as NuisanceWindow.advance takes them, fitted at q = δ² `at` (rad², one per
        cycle), each counted `weight` (1 / epochs of a window, whose epochs consecutive cycles
        share). The χ² that errors the measurements share (`shared`, `_shared`) are expected to
        leave counts as dof: the inflation is what the residuals show beyond noise and them."""
        chi2, count, information, score = (v.tolist() for v in self._window_terms(solved))
        expected = wobble = [0.0] * len(chi2)
        if shared is not None:
            _, more, spread = self._shared(solved, shared)
            expected, wobble = more.tolist(), spread.tolist()
        return [(weight * c, weight * (n - 2.0 + e), weight * i, weight * sc, q, weight * o)
                if n >= 3 else None
                for c, n, i, sc, q, e, o in zip(chi2, count, information, score, at.tolist(), expected,
                                                 wobble)]

    class _Taken(NamedTuple):
        """What the window made of the cycles: q (as the model takes it), its total information
        and its mean square error after each cycle, and the window itself."""

        after: np.ndarray
        total: np.ndarray
        error: np.ndarray
        window: NuisanceWindow
        spread: np.ndarray | None
        """The variance of q each cycle was fitted with (None without a δ fit)."""

    def _settle(self, sky: _Sky, solved: _Solved, phi: np.ndarray, noise_var: np.ndarray, used: np.ndarray,
                start: np.ndarray, degrees: Degrees | None, fitted: np.ndarray, terms: list[Terms | None],
                weight: float, block: int, provisional: bool = False
                ) -> tuple[_Solved, _Taken, np.ndarray, int]:
        """The window's passes over the cycles (solved, with their terms, at q `fitted`),
        blocks of `block` cycles each fitted at the state the blocks before it leave; then
        each cycle moved to the window's q after it. Returns the cycles, what the window made
        of them, each cycle's inflation and how many of the first cycles settled (all unless the
        passes ran out: the others are to be fitted again from the state before them).
        `provisional`: the cycles were solved only to place the states (one round of weights, at
        one q for all, where nearly every cycle's state lies too far from it anyway): the first
        pass fits every cycle again at the state before it, as `fit` does first.

        A cycle's q to be fitted at, its target: its block's start, or where q moved by more
        than REFIT_STDDEVS of its 1σ from there with that cycle (the first cycles from the
        configured δ), q after it; there it is linearised, as the window keeps a cycle's δ
        information as linearised where it took it. The cycles more than NEUTRAL_POINT_TOLERANCE
        of the start's 1σ from their target are fitted again there, and the window takes them
        again, until none is (MAX_PASSES at most): which state each block starts from depends
        on the blocks before it. Without a δ fit one pass is exact. Then the joint estimate of
        the sun and δ: each cycle's own score moved q from its block's start, and the sun moves
        with it along ds/dq (to first order, from where it was fitted)."""
        count = used.shape[0]
        index = np.arange(count) // block
        fitted = fitted.copy()
        fits = self.fits_delta
        spread_at = np.zeros(count) if sky.spread is None else sky.spread.copy()
        anchor = fitted.copy()  # the q each cycle's chain of solves began at, from `start`
        settled = 0
        for _ in range(MAX_PASSES):
            window = self.window.copy()
            advanced = window.advance(terms, block)
            after, total = np.maximum(advanced.estimate, 0.0), np.array(advanced.total)
            inflation = np.array(advanced.inflation)
            if not fits:
                break
            begin = np.array(advanced.begin)[index]
            spread = np.array(advanced.begin_variance)[index]
            variance = inflation / total
            # a provisional pass fits each cycle at the state before it, as `fit` first does
            own = ~provisional & (np.abs(after - begin) > REFIT_STDDEVS * np.sqrt(variance))
            target = np.where(own, after, begin)
            weighed = np.where(own, variance, spread)
            # the spread too where the weights take the state's (a cycle fitted at its own q
            # keeps the variance it was fitted with, as `fit` does)
            redo = np.flatnonzero((np.abs(target - fitted) > NEUTRAL_POINT_TOLERANCE * np.sqrt(spread))
                                  | (~own & (np.abs(spread - spread_at) > NEUTRAL_POINT_TOLERANCE * spread))
                                  | provisional)
            # the cycles before the first to redo are settled: they depend on none after them
            settled = count if redo.size == 0 else int(redo[0])
            if redo.size == 0:
                break
            # Without a model error the weights depend on the sun only through the curvature
            # terms, ~0 away from singular points: from the last pass's solution, weighted once,
            # the sun is the one from `start` well within the passes' tolerance (tested), for half
            # the Gauss-Newton steps. With one, the weights follow the sun, and so would the
            # result; and after a move of q by more than its 1σ the last solution may lie in
            # another basin (the configured δ on a single-scattering sky): from `start`, as `fit`.
            far = np.abs(target - fitted) > REFIT_STDDEVS * np.sqrt(variance)
            # from the last solution only where it descends from a solve from `start` at the
            # cycle's state before it, as `fit` goes on from its first solve: elsewhere from
            # `start`, as `fit` begins (a cycle of two or three sensors can have another
            # minimum near the one at another δ)
            anchored = np.abs(anchor - begin) <= NEUTRAL_POINT_TOLERANCE * np.sqrt(spread)
            fitted[redo] = target[redo]
            spread_at[redo] = weighed[redo]
            quick = (self.model_error_deg == 0.0 and not provisional) & ~far[redo] & anchored[redo]
            anchor[redo[~quick]] = begin[redo[~quick]]
            for group, again in ((redo[quick], True), (redo[~quick], False)):
                if group.size == 0:
                    continue
                sub = sky.at(group)
                sub.delta = np.sqrt(fitted[group])
                sub.spread = weighed[group]
                part = self._solve(sub, phi[group], noise_var[group], used[group],
                                   solved.direction[group] if again else start[group],
                                   None if degrees is None else degrees.at(group), rounds=1 if again else 2)
                solved = solved.merged(group, part)
                for k, cycle in zip(group.tolist(), self._terms(part, fitted[group], weight, sub.shared)):
                    terms[k] = cycle
            provisional = False
        if not fits:  # no δ error to carry into the sun
            return solved, SkyFit._Taken(after, total, np.zeros(count), window, None), inflation, count
        taken = SkyFit._Taken(after, total, advanced.errors(), window, spread_at)
        step = solved.sensitivity() * (after - fitted)[:, None]
        s = solved.direction + np.einsum("nij,nj->ni", solved.basis, step)
        s = s / np.linalg.norm(s, axis=-1, keepdims=True)
        # the tangent basis carried to the moved sun (to first order), so that the covariance is
        # tangent to the sun it is published with
        basis = solved.basis - s[:, :, None] * np.einsum("ni,nij->nj", s, solved.basis)[:, None, :]
        return solved._replace(direction=s, basis=basis), taken, inflation, settled

    def fit(self, phi: np.ndarray, noise_var: np.ndarray, used: np.ndarray, start: np.ndarray,
            zenith: Zenith = (0.0, 0.0, 1.0), prior_axis: np.ndarray | None = None,
            rows: tuple[np.ndarray, np.ndarray] | None = None,
            sun_elevation: np.ndarray | None = None, sun_elevation_stddev: float = 0.0,
            degrees: Degrees | None = None, epochs: int = 1,
            shared: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Fit N cycles with the window's state at their start (`_settle` with one block): φ,
        noise variance σ_φ², use mask (N, n) in the rows' order; a start direction (N, 3) of
        either sign (e.g. the Rayleigh ml solution); the local vertical (head frame, (3,) or
        (N, 3)); the hemisphere prior's axis (default `zenith`). Returns direction (sign
        chosen), covariance (N, 3, 3), chi2, count, consistent (the residuals pass the χ² test
        at their dof), outlier and clouded masks, rcond, p_wrong_sign and sign_ok, and updates
        the window state cycle by cycle. `rows` = (a, b) of shape (N, m, 3) replace the head's
        rows, e.g. with a window's older epochs rotated into the current head frame, whose
        cycles then hold `epochs` epochs: each cycle's evidence for the sign and for the window
        counts 1/epochs, as consecutive cycles share their older epochs. `sun_elevation` (N,)
        (rad, against `zenith`; from the ephemeris, a known site and the head's tilt) replaces
        the hemisphere prior as the sign's evidence. `degrees`: the measured degrees for the
        cloud test (none without). `shared` (N, m, m): errors the measurements share beyond
        their noise (a calibration's, calibrated_head), in the covariance before the sign is
        decided, and expected in the window's χ²."""
        a, b = (self.a, self.b) if rows is None else (np.asarray(rows[0]), np.asarray(rows[1]))
        zen = np.asarray(zenith, dtype=float)
        count = phi.shape[0]
        sky = _Sky(self.model, a, b, zen, None, shared=shared)
        if self.fits_delta:
            sky.delta = np.full(count, self.window.delta_rad)
            sky.spread = np.full(count, self.window.square_stddev**2)
        solved = self._solve(sky, phi, noise_var, used, start, degrees)
        fitted = np.full(count, self.window.square)
        terms = self._terms(solved, fitted, 1.0 / epochs, shared)
        solved, taken, inflation, _ = self._settle(sky, solved, phi, noise_var, used, start, degrees, fitted,
                                                   terms, 1.0 / epochs, max(count, 1))
        self.window = taken.window
        out = self._summarise(solved, inflation, taken.error, shared, taken.spread)
        direction, p_wrong, sign_ok = self._signs(solved.direction, out["covariance"],
                                                  zen if prior_axis is None else prior_axis,
                                                  out["count"] >= 2, sun_elevation, sun_elevation_stddev,
                                                  1.0 / epochs)
        out.update({"direction": direction, "p_wrong_sign": p_wrong, "sign_ok": sign_ok})
        return out

    def fit_batch(self, phi: np.ndarray, noise_var: np.ndarray, used: np.ndarray, start: np.ndarray,
                  zenith: np.ndarray, prior_axis: np.ndarray, turns: np.ndarray | None = None,
                  degrees: Degrees | None = None, shared: np.ndarray | None = None,
                  settled_only: bool = False) -> dict[str, np.ndarray] | None:
        """`fit` of consecutive cycles, each at the window's state the cycles before it leave, as
        `fit` called cycle after cycle, but vectorised over all N cycles (`_settle`). The
        covariance takes each cycle's inflation and q's information after it, and the signs go
        cycle by cycle through the chain (vectorised where every cycle's evidence is decisive,
        SignChain). `zenith` and `prior_axis` are (3,) or (N, 3);
        `turns` (N, 3, 3) rotate the chain's direction from each cycle's head frame into the
        next's (None: the head frame stays). Where the passes do not settle within MAX_PASSES
        the cycles go through `fit` one by one, or with `settled_only` None is returned and
        nothing of the state changed."""
        count = used.shape[0]
        zen = np.asarray(zenith, dtype=float)
        sky = _Sky(self.model, self.a, self.b, zen, None, shared=shared)
        if self.fits_delta:
            sky.delta = np.full(count, self.window.delta_rad)
            sky.spread = np.full(count, self.window.square_stddev**2)
        # with δ fitted, the states before the cycles lie apart and each cycle is fitted again at
        # its own: a first solve that only places them (_settle's `provisional`)
        solved = self._solve(sky, phi, noise_var, used, start, degrees, rounds=1 if self.fits_delta else 2)
        fitted = np.full(count, self.window.square)
        terms = self._terms(solved, fitted, 1.0, shared)
        solved, taken, inflation, settled = self._settle(sky, solved, phi, noise_var, used, start, degrees,
                                                         fitted, terms, 1.0, 1, self.fits_delta)
        if settled < count:
            # the state untouched: the caller can take them cycle by cycle on its own path
            return None if settled_only else self._cycle_by_cycle(phi, noise_var, used, start, zen,
                                                                   prior_axis, turns, degrees, shared)
        self.window = taken.window
        out = self._summarise(solved, inflation, taken.error, shared, taken.spread)
        direction, sign_ok = self._chain_signs(solved.direction, out["covariance"], prior_axis,
                                               out["count"] >= 2, turns)
        out.update({"direction": direction, "sign_ok": sign_ok})
        return out

    def _cycle_by_cycle(self, phi: np.ndarray, noise_var: np.ndarray, used: np.ndarray, start: np.ndarray,
                        zenith: np.ndarray, prior_axis: np.ndarray, turns: np.ndarray | None,
                        degrees: Degrees | None, shared: np.ndarray | None) -> dict[str, np.ndarray]:
        """`fit_batch` as `fit` one cycle after the other, the live path itself: where the
        batch's passes did not settle within MAX_PASSES (a δ that its cycles pull about while it
        is learnt, a head whose shared errors leave δ barely identified)."""
        count = used.shape[0]
        zen = np.broadcast_to(np.asarray(zenith, dtype=float), (count, 3))
        axis = np.broadcast_to(np.asarray(prior_axis, dtype=float), (count, 3))
        parts = []
        for k in range(count):
            if turns is not None and k > 0 and self.signs.last is not None:
                self.signs.last = rotate(turns[k].tolist(), self.signs.last)  # as _chain_signs
            one = slice(k, k + 1)
            parts.append(self.fit(phi[one], noise_var[one], used[one], start[one], zen[k], axis[k],
                                  degrees=None if degrees is None else degrees.at(np.arange(k, k + 1)),
                                  shared=None if shared is None else shared[one]))
        return {name: np.concatenate([p[name] for p in parts]) for name in parts[0] if name != "p_wrong_sign"}

    def _signs(self, s: np.ndarray, cov: np.ndarray, axis: Zenith, candidate: np.ndarray,
               reference: np.ndarray | None, reference_stddev: float, weight: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        axes = np.broadcast_to(np.asarray(axis, dtype=float), s.shape)
        p_wrong = np.full(s.shape[0], math.nan)
        ok = np.zeros(s.shape[0], dtype=bool)
        out = s.copy()
        for k in np.flatnonzero(candidate):
            z = axes[k] / np.linalg.norm(axes[k])
            elevation, sd = elevation_and_stddev(s[k], cov[k], z)
            evidence = (prior_log_odds(elevation, sd) if reference is None else
                        ephemeris_log_odds(elevation, sd, float(reference[k]), reference_stddev))
            sign, p_wrong[k], ok[k] = self.signs.decide(s[k], evidence, evidence_weight=weight)
            out[k] = sign * s[k]
        return out, p_wrong, ok

    def _chain_signs(self, s: np.ndarray, cov: np.ndarray, axis: np.ndarray, candidate: np.ndarray,
                     turns: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """`_signs` with the hemisphere prior over consecutive cycles (direction, good), the head
        frame turning by `turns` from each cycle to the next: in one step where every candidate's
        evidence is decisive (signs.decisive_run; with turns, only when every cycle is one),
        else cycle by cycle in plain floats as `_signs`."""
        count = s.shape[0]
        axes = np.broadcast_to(np.asarray(axis, dtype=float), s.shape)
        axes = axes / np.linalg.norm(axes, axis=-1, keepdims=True)
        dot = np.clip(np.einsum("ni,ni->n", s, axes), -1.0, 1.0)
        var = np.einsum("ni,nij,nj->n", axes, cov, axes)
        chain = self.signs
        idx = np.flatnonzero(candidate)
        if idx.size and (turns is None or idx.size == count):
            signed = s[idx] * np.where(dot[idx] < 0.0, -1.0, 1.0)[:, None]
            previous = None
            if turns is not None:
                previous = np.empty_like(signed)
                previous[0] = math.nan if chain.last is None else chain.last
                previous[1:] = np.einsum("nij,nj->ni", turns[1:], signed[:-1])
            with np.errstate(invalid="ignore", divide="ignore"):
                ratio = np.arcsin(dot[idx]) * np.sqrt(1.0 - dot[idx] ** 2) / np.sqrt(var[idx])
            ratio = np.where(var[idx] > 0.0, ratio, math.nan)
            if decisive_run(chain, signed, ratio, self._decisive, previous):
                out = s.copy()
                out[idx] = signed
                return out, candidate.copy()
        out = s.copy()
        ok = np.zeros(count, dtype=bool)
        rows, dots, variances = s.tolist(), dot.tolist(), var.tolist()
        turned = None if turns is None else turns.tolist()
        for k in range(count):
            if turned is not None and k > 0 and chain.last is not None:
                chain.last = rotate(turned[k], chain.last)
            if candidate[k]:
                sign, _, ok[k] = chain.decide(rows[k], prior_log_odds(*elevation_from(dots[k], variances[k])))
                out[k] = sign * s[k]
        return out, ok


def delta_information(weight: np.ndarray, jacobian: np.ndarray, derivative: np.ndarray, residual: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray]:
    """q = δ²'s information and score of cycles (N,) with the sun marginalised (Schur
    complement), from the weights, the sun's Jacobian, dφ/dq and the residuals."""
    wg = weight * derivative
    with np.errstate(invalid="ignore", over="ignore"):
        jwg = np.einsum("...ni,...n->...i", jacobian, wg)
        finv = info.inverse_2x2(info.fisher_information(jacobian, weight))
        information = np.sum(wg * derivative, axis=-1) - np.einsum("...i,...ij,...j->...", jwg, finv, jwg)
    return information, np.sum(wg * residual, axis=-1)


def delta_share(weight: np.ndarray, jacobian: np.ndarray, derivative: np.ndarray, residual: np.ndarray,
                spread: np.ndarray) -> np.ndarray:
    """What q = δ²'s uncertainty explains of a cycle's χ² (N,): with q free within its variance
    `spread` (N,) about the q it was fitted at, the χ² falls by spread score² / (1 + spread I),
    I and the score `delta_information`'s. The outlier test takes the χ² without it: where q is
    still uncertain (the first cycles from the configured δ on a sky whose δ differs) its error
    leaves residuals on every sensor, and the test would drop good sensors for it."""
    information, score = delta_information(weight, jacobian, derivative, residual)
    with np.errstate(invalid="ignore", over="ignore"):
        share = spread * score * score / (1.0 + spread * information)
    return np.where(np.isfinite(share) & (share > 0.0), share, 0.0)


def shared_error_terms(weight: np.ndarray, jacobian: np.ndarray, shared: np.ndarray,
                       delta_derivative: np.ndarray | None = None
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What errors e ~ N(0, C), C (N, m, m), that the measurements share beyond their noise
    (a calibration's) do to weighted least-squares suns of weights W (N, m) and Jacobians J
    (N, m, 2): the suns' tangent covariance F⁻¹ Jᵀ W C W J F⁻¹ (N, 2, 2); the expected χ²
    tr(W C) − tr(F⁻¹ Jᵀ W C W J) (N,), E[rᵀ W r] of the residuals r = (I − J F⁻¹ Jᵀ W) e they
    leave; and, with dφ/dq g (N, m), the 1σ (N,) of δ²'s score gᵀ W r from them, √(hᵀ C h),
    h = (I − W J F⁻¹ Jᵀ) W g (else 0)."""
    w, jac = weight, jacobian
    wj = w[..., None] * jac
    m = np.einsum("nia,nij,njb->nab", wj, shared, wj)
    with np.errstate(invalid="ignore", over="ignore"):
        finv = info.inverse_2x2(info.fisher_information(jac, w))
        tangent = finv @ m @ finv
        expected = np.einsum("ni,nii->n", w, shared) - np.einsum("nab,nba->n", finv, m)
        wobble = np.zeros(expected.shape)
        if delta_derivative is not None:
            g = delta_derivative
            h = w * g - np.einsum("nia,na->ni", wj, np.einsum("nab,nib,ni->na", finv, wj, g))
            wobble = np.sqrt(np.maximum(np.einsum("ni,nij,nj->n", h, shared, h), 0.0))
    return (tangent, np.where(np.isfinite(expected), expected, 0.0),
            np.where(np.isfinite(wobble), wobble, 0.0))


def _merged(whole: np.ndarray, idx: np.ndarray, part: np.ndarray) -> np.ndarray:
    """`whole` with the rows idx replaced by `part`."""
    merged = whole.copy()
    merged[idx] = part
    return merged
