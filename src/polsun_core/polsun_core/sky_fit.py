"""Sun fit under a sky model, honest under model error: the kernel of `sky_model` estimation.

Given the gated polarization angles of a batch of cycles (φ and its noise variance from seed
eq. 5), `SkyFit.fit`:

1. weights each sensor by 1 / (σ_φ² + σ_m²), σ_m = model_error / d the model-error angle at
   the sensor's model degree d (information.model_error_variance: large near the sun, the
   antisun and, for Berry, the neutral points);
2. solves maximum likelihood under the sky model (solvers.ml_model, the model of
   polsun_core.sky, which the simulator uses too), re-weighting once at the solution;
3. drops χ² outliers (clouds: random E-vectors) one at a time, worst leverage-corrected
   standardized residual first; low degree of polarization is weighted by eq. 5, not gated,
   except where fewer than 4 sensors leave no χ² test to catch a cloud;
4. inflates the covariance by λ = max(1, χ²/dof over the window) (the Birge ratio), and for
   Berry adds the fitted δ's own uncertainty carried into the sun;
5. picks the sign from the probability of a wrong sign (polsun_core.signs).

Slowly varying nuisances tracked over a window of ``window_cycles`` (exponential forgetting,
factor 1 − 1/window): λ, and for Berry the neutral-point distance δ (recursive Gauss-Newton on
δ with the sun marginalised, from a prior of NEUTRAL_POINT_PRIOR_STDDEV_DEG about the
configured δ; its 1σ from the accumulated information).

Why the model error is a fixed parameter and not also fitted from the residuals: a model
error that is smooth over the sky (Rayleigh on a Berry sky near the sun) looks much like a
shifted sun, so most of it goes into the estimate and little into the residuals. Fitting its
scale to the residuals gave a mean NEES of 13 there, a fixed 1° with λ 2.9, 1.5° 1.4
(bench/sky_accuracy.py). A batch uses the state at its start; the state then
takes each cycle in order, so results depend on how the cycles are split into batches, as a
slowly varying estimate does.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from polsun_core import information as info
from polsun_core.signs import SignChain, elevation_and_stddev, ephemeris_log_odds, prior_log_odds
from polsun_core.sky import (
    SKY_MODELS,
    BerrySky,
    SkyModel,
    Zenith,
    angle_neutral_point_derivative,
    make_sky_model,
)
from polsun_core.solvers import e_vectors, eigen, ml_model

MIN_SENSORS_FOR_SOFT_DEGREE = 4
"""From 4 usable sensors the χ² test (2 residual dof) can catch a cloud, so low degree is only
down-weighted; below that the `min_degree_of_polarization` gate stays."""

LOCATED_RCOND = 1e-3
"""Reciprocal condition of the other sensors' information from which they locate the sun well
enough for the curvature term (the estimator's default degeneracy threshold)."""

NEUTRAL_POINT_RANGE_DEG = (0.0, 45.0)
"""Fitted δ is kept within this range (observed values are 15–25°)."""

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

NEUTRAL_POINT_PRIOR_STDDEV_DEG = 5.0
"""1σ of the configured δ as a prior of the fit (observed skies: 15–25°): it keeps the first
cycles' steps, when the data say little, from throwing δ (and with it the sun) about."""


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


class SkyFit:
    """The fit with its window state (see the module docstring)."""

    def __init__(self, config: SkyFitConfig, a: np.ndarray, b: np.ndarray) -> None:
        self.config = config
        self.a = np.asarray(a, dtype=float)
        self.b = np.asarray(b, dtype=float)
        self._forget = 1.0 - 1.0 / config.window_cycles
        self._chi2_limits = [math.inf, info.chi2_quantile(1.0 - config.chi2_significance, 1)]
        self.signs = SignChain(config.max_sign_error_probability,
                               math.cos(config.continuity_max_angle))
        self.reset()

    def reset(self) -> None:
        """Back to the configured δ and model error; forget the window and the sign chain."""
        self._delta = self.config.neutral_point_distance_deg
        self._delta_information = 0.0
        self._chi2_sum = 0.0
        self._dof_sum = 0.0
        self.signs.reset()

    @property
    def model(self) -> SkyModel:
        """The sky model with the current δ and d_max = 1 (the estimator's degrees are relative)."""
        if self.config.sky_model == "berry":
            return BerrySky(1.0, self._delta)
        return make_sky_model(self.config.sky_model)

    @property
    def model_error_deg(self) -> float:
        configured = self.config.model_error_deg
        return MODEL_ERROR_DEFAULT_DEG[self.config.sky_model] if configured < 0.0 else configured

    @property
    def _fits_delta(self) -> bool:
        return self.config.sky_model == "berry" and self.config.fit_neutral_point_distance

    @property
    def _delta_total_information(self) -> float:
        """rad⁻² of δ: the prior's and the window's."""
        return math.radians(NEUTRAL_POINT_PRIOR_STDDEV_DEG) ** -2 + self._delta_information

    @property
    def inflation(self) -> float:
        return max(1.0, self._chi2_sum / self._dof_sum) if self._dof_sum > 0.0 else 1.0

    def state(self) -> SkyFitState:
        sd = (math.degrees(math.sqrt(self.inflation / self._delta_total_information))
              if self._fits_delta else math.inf)
        return SkyFitState(
            covariance_inflation=self.inflation,
            chi2_per_dof=self._chi2_sum / self._dof_sum if self._dof_sum > 0.0 else math.nan,
            model_error_deg=self.model_error_deg,
            neutral_point_distance_deg=self._delta if self.config.sky_model == "berry" else math.nan,
            neutral_point_distance_stddev_deg=sd)

    def usable(self, valid: np.ndarray, degree: np.ndarray) -> np.ndarray:
        """Sensors the fit may use: every valid one where a χ² test is possible, else only those
        at or above min_degree_of_polarization."""
        high = valid & (degree >= self.config.min_degree_of_polarization)
        soft = np.count_nonzero(valid, axis=-1) >= MIN_SENSORS_FOR_SOFT_DEGREE
        return np.where(soft[..., None], valid, high)

    def _limits(self, size: int) -> np.ndarray:
        """χ² limits by residual dof 0..size (dof 0: none; dof 1 only for the final check)."""
        while len(self._chi2_limits) <= size:
            self._chi2_limits.append(info.chi2_quantile(1.0 - self.config.chi2_significance,
                                                        len(self._chi2_limits)))
        return np.asarray(self._chi2_limits)

    def _weights(self, a: np.ndarray, b: np.ndarray, s: np.ndarray, phi: np.ndarray,
                 noise_var: np.ndarray, used: np.ndarray, zenith: Zenith
                 ) -> tuple[np.ndarray, np.ndarray]:
        """Weights at sun s and the residuals.

        Besides noise and model error, each sensor's variance has the curvature term
        ½ (|J_i|² σ_s,−i²)², σ_s,−i² = ½ tr F_−i⁻¹ the sun's variance from the other sensors:
        the second-order error of the predicted φ over the sun's uncertainty (|∂²φ| ~ |J|²
        near a singular point, where φ turns about the sun or a neutral point). It vanishes
        for ordinary sensors (~1e-9 rad² against σ_φ² ~ 1e-4) and keeps an estimate that
        sits on a sensor's singular point from claiming that sensor's unbounded information.
        """
        r, jac, _, degree = info.model_residuals(self.model, phi, a, b, s, zenith)
        model_var = info.model_error_variance(degree, math.radians(self.model_error_deg))
        with np.errstate(invalid="ignore", divide="ignore"):
            w = np.where(used, 1.0 / (noise_var + model_var), 0.0)
            own = w[..., None, None] * np.einsum("...ni,...nj->...nij", jac, jac)
            f_others = info.fisher_information(jac, w)[..., None, :, :] - own
            others = info.inverse_2x2(f_others)
            sun_var = 0.5 * (others[..., 0, 0] + others[..., 1, 1])
            curvature = 0.5 * (np.sum(jac * jac, axis=-1) * sun_var) ** 2
            # Only where the others do locate the sun (not with two sensors, say): else their
            # "variance" is that of a degenerate geometry, not of the sun.
            located = info.reciprocal_condition(f_others) >= LOCATED_RCOND
            curvature = np.where(located & np.isfinite(curvature), curvature, 0.0)
            w = np.where(used, 1.0 / (noise_var + model_var + curvature), 0.0)
        return w, r

    def fit(self, phi: np.ndarray, noise_var: np.ndarray, used: np.ndarray, start: np.ndarray,
            zenith: Zenith = (0.0, 0.0, 1.0), prior_axis: np.ndarray | None = None,
            rows: tuple[np.ndarray, np.ndarray] | None = None,
            sun_elevation: np.ndarray | None = None, sun_elevation_stddev: float = 0.0
            ) -> dict[str, np.ndarray]:
        """Fit N cycles: φ, noise variance σ_φ², use mask (N, n) in the rows' order; a start
        direction (N, 3) of either sign (e.g. the Rayleigh ml solution); the local vertical
        (head frame); the hemisphere prior's axis (default `zenith`). Returns direction (sign
        chosen), covariance (N, 3, 3), chi2, count, consistent (the residuals pass the χ² test
        at their dof), outlier mask, rcond, p_wrong_sign and sign_ok, and updates the window
        state cycle by cycle. `rows` = (a, b) of shape (N, m, 3) replace the head's rows, e.g.
        with a window's older epochs rotated into the current head frame. `sun_elevation` (N,)
        (rad, against `zenith`; from the ephemeris, a known site and the head's tilt) replaces
        the hemisphere prior as the sign's evidence."""
        model = self.model
        zen = np.asarray(zenith, dtype=float)

        a, b = (self.a, self.b) if rows is None else (np.asarray(rows[0]), np.asarray(rows[1]))

        def at(idx: np.ndarray) -> np.ndarray:
            return zen if zen.ndim == 1 else zen[idx]

        def rows_at(idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return (a, b) if a.ndim == 2 else (a[idx], b[idx])

        used = np.array(used, dtype=bool)
        phi = np.where(used, phi, 0.0)
        noise_var = np.where(used, noise_var, 1.0)
        s = np.array(start, dtype=float)
        for _ in range(2):  # weights at the start, then at the solution
            w, _ = self._weights(a, b, s, phi, noise_var, used, zenith)
            s = ml_model(model, a, b, phi, w, s, zenith)
        w, r = self._weights(a, b, s, phi, noise_var, used, zenith)
        outlier = np.zeros(used.shape, dtype=bool)
        check = np.arange(s.shape[0])
        limits = self._limits(used.shape[-1])
        limits_test = np.where(np.arange(limits.size) >= 2, limits, np.inf)
        while check.size:
            _, jac, _, _ = info.model_residuals(model, phi[check], *rows_at(check), s[check], at(check))
            wc = w[check]
            chi2 = np.sum(wc * r[check] ** 2, axis=-1)
            dof = np.count_nonzero(wc > 0.0, axis=-1) - 2
            fail = chi2 > limits_test[np.clip(dof, 0, None)]
            if not np.any(fail):
                break
            idx = check[fail]
            jf, wf = jac[fail], wc[fail]
            lev = wf * np.einsum("...ni,...ij,...nj->...n", jf,
                                 info.inverse_2x2(info.fisher_information(jf, wf)), jf)
            score = np.where(wf > 0.0, wf * r[idx] ** 2 / np.maximum(1.0 - lev, 1e-12), -1.0)
            worst = np.argmax(score, axis=-1)
            used[idx, worst] = False
            outlier[idx, worst] = True
            # Afresh from the rest's eigenvector: the old solution was pulled by the outlier,
            # and from there the next worst residual can be a good sensor's (masking).
            wi = np.where(used[idx], w[idx], 0.0)
            ai, bi = rows_at(idx)
            s[idx] = eigen(e_vectors(ai, bi, phi[idx]), wi)
            for _ in range(2):
                s[idx] = ml_model(model, ai, bi, phi[idx], wi, s[idx], at(idx))
                w[idx], r[idx] = self._weights(ai, bi, s[idx], phi[idx], noise_var[idx], used[idx], at(idx))
                wi = w[idx]
            check = idx
        r, jac, basis, _ = info.model_residuals(model, phi, a, b, s, zenith)
        f = info.fisher_information(jac, w)
        chi2 = np.sum(w * np.where(used, r, 0.0) ** 2, axis=-1)
        count = np.count_nonzero(used, axis=-1)
        # What the outlier test left must itself pass a χ² test (dof 1 too, where no sensor can
        # be singled out): else the cycle is inconsistent and must not count as good.
        dof = count - 2
        consistent = ~(chi2 > limits[np.clip(dof, 0, None)])
        rcond = info.reciprocal_condition(f)
        finv = info.inverse_2x2(f)
        cov_t = finv
        g = None
        if self._fits_delta:
            assert isinstance(model, BerrySky)
            g = np.where(used, angle_neutral_point_derivative(model, s, a, b, zenith), 0.0)
            # The fitted δ's own 1σ, carried into the sun: ds/dδ = F⁻¹ Jᵀ W g on the tangent plane.
            with np.errstate(invalid="ignore"):
                sens = np.einsum("...ij,...j->...i", finv, np.einsum("...ni,...n->...i", jac, w * g))
                cov_t = finv + np.einsum("...i,...j->...ij", sens, sens) / self._delta_total_information
        with np.errstate(invalid="ignore"):  # inf * 0 where F is singular
            cov = basis @ cov_t @ np.swapaxes(basis, -1, -2) * self.inflation
        direction, p_wrong, sign_ok = self._signs(s, cov, zenith if prior_axis is None else prior_axis,
                                                  count >= 2, sun_elevation, sun_elevation_stddev)
        self._update(r, jac, w, used, chi2, count, g)
        return {"direction": direction, "covariance": cov, "chi2": chi2, "count": count,
                "consistent": consistent,
                "outlier": outlier, "rcond": rcond, "p_wrong_sign": p_wrong, "sign_ok": sign_ok,
                "used": used}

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

    def _update(self, r: np.ndarray, jac: np.ndarray, w: np.ndarray, used: np.ndarray,
                chi2: np.ndarray, count: np.ndarray, g: np.ndarray | None) -> None:
        """Take the cycles' residuals into the window, in order (g = dφ/dδ when δ is fitted)."""
        rows = np.flatnonzero(count >= 3)
        if rows.size == 0:
            return
        jr, wr = jac[rows], w[rows]
        finv = info.inverse_2x2(info.fisher_information(jr, wr))
        dof = (count[rows] - 2).astype(float)
        if g is not None:
            # δ's information with the sun marginalised (Schur complement) and its score.
            gr = g[rows]
            jwg = np.einsum("...ni,...n->...i", jr, wr * gr)
            info_d = np.sum(wr * gr * gr, axis=-1) - np.einsum("...i,...ij,...j->...", jwg, finv, jwg)
            score_d = np.sum(wr * gr * r[rows], axis=-1)
        lam = self._forget
        start = math.radians(self._delta)  # the residuals of the whole batch are at this δ
        for j in range(rows.size):
            self._chi2_sum = lam * self._chi2_sum + chi2[rows[j]]
            self._dof_sum = lam * self._dof_sum + dof[j]
            if g is not None and np.isfinite(info_d[j]) and info_d[j] > 0.0:
                self._delta_information = lam * self._delta_information + info_d[j]
                # the score at the current δ, from the one at the batch's δ (linearised)
                score = score_d[j] - info_d[j] * (math.radians(self._delta) - start)
                low, high = NEUTRAL_POINT_RANGE_DEG
                step = math.degrees(score / self._delta_total_information)
                self._delta = min(max(self._delta + step, low), high)

