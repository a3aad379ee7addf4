"""Sun fit under a sky model, honest under model error: the kernel of `sky_model` estimation.

Given the gated polarization angles of a batch of cycles (φ and its noise variance from seed
eq. 5), `SkyFit.fit`:

1. weights each sensor by 1 / (σ_φ² + σ_m²), σ_m = model_error / d the model-error angle at
   the sensor's model degree d (information.model_error_variance: large near the sun, the
   antisun and, for Berry, the neutral points);
2. solves maximum likelihood under the sky model (solvers.ml_model, the model of
   polsun_core.sky, which the simulator uses too, with its analytic Jacobian), re-weighting
   once at the solution;
3. drops χ² outliers (clouds: random E-vectors) one at a time, worst leverage-corrected
   standardized residual first; low degree of polarization is weighted by eq. 5, not gated,
   except where fewer than 4 sensors leave no χ² test to catch a cloud;
4. inflates the covariance by λ = max(1, χ²/dof over the window) (the Birge ratio), and for
   Berry adds the fitted δ's own uncertainty carried into the sun;
5. picks the sign from the probability of a wrong sign (polsun_core.signs).

Slowly varying nuisances tracked over a window of ``window_cycles`` (polsun_core.sky_window:
exponential forgetting, factor 1 − 1/window): λ, and for Berry the neutral-point distance δ
(recursive Gauss-Newton on δ with the sun marginalised, from a prior about the configured δ;
its 1σ from the accumulated information).

Why the model error is a fixed parameter and not also fitted from the residuals: a model
error that is smooth over the sky (Rayleigh on a Berry sky near the sun) looks much like a
shifted sun, so most of it goes into the estimate and little into the residuals. Fitting its
scale to the residuals gave a mean NEES of 13 there, a fixed 1° with λ 2.9, 1.5° 1.4
(bench/sky_accuracy.py).

`fit` uses the state at the start of its cycles, which it then takes in order, so results
depend on how the cycles are split, as a slowly varying estimate does; `fit_batch` splits them
into blocks of BATCH_CYCLES, each at the state the blocks before it leave, vectorised over all
of them. polsun_core.fast_sky is `fit` of one cycle on plain floats (the estimator's single
cycles).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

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

MIN_SENSORS_FOR_SOFT_DEGREE = 4
"""From 4 usable sensors the χ² test (2 residual dof) can catch a cloud, so low degree is only
down-weighted; below that the `min_degree_of_polarization` gate stays."""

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

@dataclass(frozen=True)
class SkyFitConfig:
    """Settings of the sky-model fit (radians unless ``_deg``)."""

    sky_model: str = "rayleigh"
    neutral_point_distance_deg: float = 20.0
    """Berry: δ, the start of the fit (or the value, if not fitted)."""
    fit_neutral_point_distance: bool = True
    model_error_deg: float = -1.0
    """1σ of the model's E-vector angle at model degree 1 (90° from the sun); < 0: the sky
    model's own default (MODEL_ERROR_DEFAULT_DEG)."""
    window_cycles: int = 200
    """Effective length of the window of the χ²/dof, k and δ trackers."""
    min_degree_of_polarization: float = 0.05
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
        if not 0.0 <= self.min_degree_of_polarization < 1.0:
            raise ValueError("min_degree_of_polarization: must be in [0, 1), got "
                             f"{self.min_degree_of_polarization}")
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
    """1σ of the fitted δ (inf while not fitted or not identifiable)."""


BATCH_CYCLES = 20
"""Cycles of `SkyFit.fit_batch` fitted with one window state (inflation, δ). One a block would
follow the state as `estimate` does (tested), at more refits; hundreds would leave the early
cycles of a bag with the configured δ's prior uncertainty in their covariance (NEES 1.2 at 300
cycles in one fit)."""

NEUTRAL_POINT_TOLERANCE = 0.01
"""`SkyFit.fit_batch` fits a block of BATCH_CYCLES again until the δ it was fitted at is within
this many of the window's δ's 1σ of the state's δ at the block's start: its sun then differs
from `fit`'s, block by block, by at most ~1 % of the share δ's uncertainty has in its 1σ."""

MAX_PASSES = 6
"""Passes of `SkyFit.fit_batch` over its cycles at most; the refits converge fast, as each one
follows a linearised score."""

class _Sky:
    """The fit's sky model at its cycles' rows (a, b: (m, 3) shared or (N, m, 3)) and vertical
    ((3,) or (N, 3)), with δ (rad, (N,)) per cycle: residuals and ML, the views computed once."""

    def __init__(self, model: SkyModel, a: np.ndarray, b: np.ndarray, zenith: np.ndarray,
                 delta: np.ndarray | None, views: BerryViews | None = None) -> None:
        self.model, self.a, self.b, self.zenith, self.delta = model, a, b, zenith, delta
        if views is None and isinstance(model, BerrySky):
            views = berry_views(a, b, zenith)
        self.views = views

    def at(self, idx: np.ndarray) -> _Sky:
        """The same for cycles idx."""
        a, b = (self.a, self.b) if self.a.ndim == 2 else (self.a[idx], self.b[idx])
        return _Sky(self.model, a, b, self.zenith if self.zenith.ndim == 1 else self.zenith[idx],
                    None if self.delta is None else self.delta[idx],
                    None if self.views is None else self.views.cycles(idx))

    def residuals(self, phi: np.ndarray, s: np.ndarray, with_delta: bool) -> info.ModelResiduals:
        return info.model_residuals(self.model, phi, self.a, self.b, s, self.zenith, self.views, self.delta,
                                    with_delta)

    def solve(self, phi: np.ndarray, w: np.ndarray, s: np.ndarray) -> np.ndarray:
        return ml_model(self.model, self.a, self.b, phi, w, s, self.zenith, self.views, self.delta)


class _Solved(NamedTuple):
    """Cycles solved under the model, before the window's state enters (unsigned s)."""

    direction: np.ndarray
    residual: np.ndarray
    jacobian: np.ndarray
    basis: np.ndarray
    weight: np.ndarray
    used: np.ndarray
    outlier: np.ndarray
    delta_derivative: np.ndarray | None
    """dφ/dδ of the used measurements, 0 elsewhere (with δ fitted)."""

    def chi2(self) -> tuple[np.ndarray, np.ndarray]:
        """χ² of the used measurements and their count, per cycle."""
        return (np.sum(self.weight * np.where(self.used, self.residual, 0.0) ** 2, axis=-1),
                np.count_nonzero(self.used, axis=-1))

    def merged(self, idx: np.ndarray, part: _Solved) -> _Solved:
        """These cycles with cycles idx replaced by `part`'s."""
        g, h = self.delta_derivative, part.delta_derivative
        return _Solved(_merged(self.direction, idx, part.direction),
                       _merged(self.residual, idx, part.residual),
                       _merged(self.jacobian, idx, part.jacobian), _merged(self.basis, idx, part.basis),
                       _merged(self.weight, idx, part.weight), _merged(self.used, idx, part.used),
                       _merged(self.outlier, idx, part.outlier),
                       None if g is None or h is None else _merged(g, idx, h))


class SkyFit:
    """The fit with its window state (see the module docstring)."""

    def __init__(self, config: SkyFitConfig, a: np.ndarray, b: np.ndarray) -> None:
        self.config = config
        self.a = np.asarray(a, dtype=float)
        self.b = np.asarray(b, dtype=float)
        self._chi2_limits = [math.inf, info.chi2_quantile(1.0 - config.chi2_significance, 1)]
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

    def usable(self, valid: np.ndarray, degree: np.ndarray) -> np.ndarray:
        """Sensors the fit may use: every valid one where a χ² test is possible, else only those
        at or above min_degree_of_polarization."""
        high = valid & (degree >= self.config.min_degree_of_polarization)
        soft = np.count_nonzero(valid, axis=-1) >= MIN_SENSORS_FOR_SOFT_DEGREE
        return np.where(soft[..., None], valid, high)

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
        """
        res = sky.residuals(phi, s, self.fits_delta)
        model_var = info.model_error_variance(res.degree, math.radians(self.model_error_deg))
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

    def _solve(self, sky: _Sky, phi: np.ndarray, noise_var: np.ndarray, used: np.ndarray,
               start: np.ndarray, rounds: int = 2) -> _Solved:
        """Steps 1–3 of the module docstring for N cycles from start directions (N, 3), with
        `rounds` of weights and ML before the final weights."""
        used = np.array(used, dtype=bool)
        phi = np.where(used, phi, 0.0)
        noise_var = np.where(used, noise_var, 1.0)
        s = np.array(start, dtype=float)
        for _ in range(rounds):  # weights at the start, then at the solution
            w, _ = self._weights(sky, phi, s, noise_var, used)
            s = sky.solve(phi, w, s)
        w, res = self._weights(sky, phi, s, noise_var, used)
        r, jac, basis, g = res.residual, res.jacobian, res.basis, res.delta_derivative
        outlier = np.zeros(used.shape, dtype=bool)
        check = np.arange(s.shape[0])
        limits = self.limits(used.shape[-1])
        limits_test = np.where(np.arange(limits.size) >= 2, limits, np.inf)
        while check.size:
            wc = w[check]
            chi2 = np.sum(wc * r[check] ** 2, axis=-1)
            dof = np.count_nonzero(wc > 0.0, axis=-1) - 2
            fail = chi2 > limits_test[np.clip(dof, 0, None)]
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
            # Afresh from the rest's eigenvector: the old solution was pulled by the outlier,
            # and from there the next worst residual can be a good sensor's (masking).
            wi = np.where(used[idx], w[idx], 0.0)
            sub = sky.at(idx)
            si = eigen(e_vectors(sub.a, sub.b, phi[idx]), wi)
            for _ in range(2):
                si = sub.solve(phi[idx], wi, si)
                wi, part = self._weights(sub, phi[idx], si, noise_var[idx], used[idx])
            s[idx], w[idx] = si, wi
            r[idx], jac[idx], basis[idx] = part.residual, part.jacobian, part.basis
            if g is not None and part.delta_derivative is not None:
                g[idx] = part.delta_derivative
            check = idx
        return _Solved(s, r, jac, basis, w, used, outlier, None if g is None else np.where(used, g, 0.0))

    def _window_terms(self, solved: _Solved) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """What the window takes of each cycle: χ², count of measurements, and with δ fitted δ's
        information and score with the sun marginalised (Schur complement; else NaN)."""
        w, jac, g = solved.weight, solved.jacobian, solved.delta_derivative
        chi2, count = solved.chi2()
        if g is None:
            nan = np.full(count.shape, math.nan)
            return chi2, count, nan, nan
        with np.errstate(invalid="ignore", over="ignore"):
            jwg = np.einsum("...ni,...n->...i", jac, w * g)
            finv = info.inverse_2x2(info.fisher_information(jac, w))
            information = np.sum(w * g * g, axis=-1) - np.einsum("...i,...ij,...j->...", jwg, finv, jwg)
        return chi2, count, information, np.sum(w * g * solved.residual, axis=-1)

    def _summarise(self, solved: _Solved, inflation: np.ndarray | float,
                   delta_information: np.ndarray | float) -> dict[str, np.ndarray]:
        """Step 4 with the window's inflation and δ's total information (one value or one per
        cycle): covariance, χ², count, consistency, rcond."""
        w, used, jac, g = solved.weight, solved.used, solved.jacobian, solved.delta_derivative
        f = info.fisher_information(jac, w)
        chi2, count = solved.chi2()
        # What the outlier test left must itself pass a χ² test (dof 1 too, where no sensor can
        # be singled out): else the cycle is inconsistent and must not count as good.
        consistent = ~(chi2 > self.limits(used.shape[-1])[np.clip(count - 2, 0, None)])
        finv = info.inverse_2x2(f)
        cov_t = finv
        with np.errstate(invalid="ignore", over="ignore"):  # inf * 0 where F is singular
            if g is not None:
                # The fitted δ's own 1σ, carried into the sun: ds/dδ = F⁻¹ Jᵀ W g on the tangent plane.
                sens = np.einsum("...ij,...j->...i", finv, np.einsum("...ni,...n->...i", jac, w * g))
                cov_t = finv + np.einsum("...i,...j->...ij", sens, sens) / np.reshape(
                    delta_information, (-1, 1, 1))
            basis = solved.basis
            cov = basis @ cov_t @ np.swapaxes(basis, -1, -2) * np.reshape(inflation, (-1, 1, 1))
        return {"covariance": cov, "chi2": chi2, "count": count, "consistent": consistent,
                "outlier": solved.outlier, "rcond": info.reciprocal_condition(f), "used": used}

    def _terms(self, solved: _Solved, at: np.ndarray) -> list[Terms | None]:
        """The cycles as NuisanceWindow.advance takes them, fitted at δ `at` (deg, one per cycle)."""
        chi2, count, information, score = (v.tolist() for v in self._window_terms(solved))
        angle = np.radians(at).tolist()
        return [(c, n - 2.0, i, sc, d) if n >= 3 else None
                for c, n, i, sc, d in zip(chi2, count, information, score, angle)]

    def fit(self, phi: np.ndarray, noise_var: np.ndarray, used: np.ndarray, start: np.ndarray,
            zenith: Zenith = (0.0, 0.0, 1.0), prior_axis: np.ndarray | None = None,
            rows: tuple[np.ndarray, np.ndarray] | None = None,
            sun_elevation: np.ndarray | None = None, sun_elevation_stddev: float = 0.0
            ) -> dict[str, np.ndarray]:
        """Fit N cycles with the window's state at their start: φ, noise variance σ_φ², use mask
        (N, n) in the rows' order; a start direction (N, 3) of either sign (e.g. the Rayleigh ml
        solution); the local vertical (head frame, (3,) or (N, 3)); the hemisphere prior's axis
        (default `zenith`). Returns direction (sign chosen), covariance (N, 3, 3), chi2, count,
        consistent (the residuals pass the χ² test at their dof), outlier mask, rcond,
        p_wrong_sign and sign_ok, and updates the window state cycle by cycle. `rows` = (a, b)
        of shape (N, m, 3) replace the head's rows, e.g. with a window's older epochs rotated
        into the current head frame. `sun_elevation` (N,) (rad, against `zenith`; from the
        ephemeris, a known site and the head's tilt) replaces the hemisphere prior as the
        sign's evidence."""
        a, b = (self.a, self.b) if rows is None else (np.asarray(rows[0]), np.asarray(rows[1]))
        zen = np.asarray(zenith, dtype=float)
        window = self.window
        solved = self._solve(_Sky(self.model, a, b, zen, None), phi, noise_var, used, start)
        out = self._summarise(solved, window.inflation, window.total_information)
        count = out["count"]
        direction, p_wrong, sign_ok = self._signs(solved.direction, out["covariance"],
                                                  zen if prior_axis is None else prior_axis, count >= 2,
                                                  sun_elevation, sun_elevation_stddev)
        window.advance(self._terms(solved, np.full(count.size, window.delta)))
        out.update({"direction": direction, "p_wrong_sign": p_wrong, "sign_ok": sign_ok})
        return out

    def fit_batch(self, phi: np.ndarray, noise_var: np.ndarray, used: np.ndarray, start: np.ndarray,
                  zenith: np.ndarray, prior_axis: np.ndarray,
                  turns: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """`fit` of consecutive cycles BATCH_CYCLES at a time, each block with the window's state
        at its start, as `fit` called block after block, but vectorised over all N cycles.

        Which state each block starts from depends on the blocks before it, so the cycles are
        fitted in passes: the first at the current δ; then the window takes the cycles in order
        (NuisanceWindow.take, whose linearised score allows for the δ a cycle was fitted at),
        and the blocks whose start δ is more than NEUTRAL_POINT_TOLERANCE of δ's 1σ from the one
        they were fitted at are fitted again, until none is (MAX_PASSES at most). Without a δ
        fit one pass is exact. The covariance takes each block's inflation and δ information,
        the signs go cycle by cycle through the chain (vectorised where every cycle's evidence
        is decisive, SignChain). `zenith` and `prior_axis` are (3,) or (N, 3); `turns` (N, 3, 3)
        rotate the chain's direction from each cycle's head frame into the next's (None: the
        head frame stays)."""
        count = used.shape[0]
        zen = np.asarray(zenith, dtype=float)
        sky = _Sky(self.model, self.a, self.b, zen, None)
        block = np.arange(count) // BATCH_CYCLES
        fitted = np.full(count, self.window.delta, dtype=float)  # the δ each cycle was fitted at (deg)
        fits = self.fits_delta
        if fits:
            sky.delta = np.radians(fitted)
        solved = self._solve(sky, phi, noise_var, used, start)
        terms = self._terms(solved, fitted)
        for _ in range(MAX_PASSES):
            window = NuisanceWindow(self.window.forget, self.window.delta, self.window.information,
                                    self.window.chi2_sum, self.window.dof_sum)
            states = window.advance(terms, BATCH_CYCLES)
            at_start = np.array([w.delta for w in states])[block]
            tolerance = NEUTRAL_POINT_TOLERANCE * np.array([w.delta_stddev_deg for w in states])[block]
            redo = np.flatnonzero(np.abs(at_start - fitted) > tolerance)
            if not fits or redo.size == 0:
                break
            fitted[redo] = at_start[redo]
            sky.delta = np.radians(fitted)
            if self.model_error_deg == 0.0:
                # Without a model error the weights depend on the sun only through the curvature
                # term, ~0 away from singular points: from the last pass's solution, weighted
                # once, the sun is the one from `start` well within the passes' tolerance
                # (tested), for half the Gauss-Newton steps. With one, the weights follow the
                # sun, and so would the result: from `start`, as `fit`.
                part = self._solve(sky.at(redo), phi[redo], noise_var[redo], used[redo],
                                   solved.direction[redo], rounds=1)
            else:
                part = self._solve(sky.at(redo), phi[redo], noise_var[redo], used[redo], start[redo])
            solved = solved.merged(redo, part)
            for k, cycle in zip(redo.tolist(), self._terms(part, fitted[redo])):
                terms[k] = cycle
        self.window = window
        out = self._summarise(solved, np.array([w.inflation for w in states])[block],
                              np.array([w.total_information for w in states])[block])
        direction, sign_ok = self._chain_signs(solved.direction, out["covariance"], prior_axis,
                                               out["count"] >= 2, turns)
        out.update({"direction": direction, "sign_ok": sign_ok})
        return out

    def _signs(self, s: np.ndarray, cov: np.ndarray, axis: Zenith, candidate: np.ndarray,
               reference: np.ndarray | None, reference_stddev: float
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
            sign, p_wrong[k], ok[k] = self.signs.decide(s[k], evidence)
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


def _merged(whole: np.ndarray, idx: np.ndarray, part: np.ndarray) -> np.ndarray:
    """`whole` with the rows idx replaced by `part`."""
    merged = whole.copy()
    merged[idx] = part
    return merged
