"""The estimator's cycle under a sky model (`EstimatorConfig.fit_sky_model`): polsun_core.sky_fit
behind the same measure step and window as the other kernels.

Unlike `kernels.CycleKernel`, whose sign and status are the estimator's, this path decides the
sign itself: it comes from the probability of a wrong sign, which needs the (inflated)
covariance, and its continuity is sky_fit's sign chain. It also keeps the fit's slowly varying
state (covariance inflation, neutral-point distance), shown by `SunEstimator.sky_state`.

The local vertical (the Berry model's neutral points are on the solar meridian) and the
hemisphere prior: with the head orientation (head → ENU) of the cycle, Rᵀ e_z; without it,
`hemisphere_prior_axis` (default the head's +z, i.e. a level head).
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace
from typing import NamedTuple

import numpy as np

from polsun_core import sensor_model as sm
from polsun_core.head import EstimateStatus
from polsun_core.kernels import (
    ArrayKernel,
    Epoch,
    KernelSettings,
    Matrix,
    Measured,
    angles_arrays,
    measure_arrays,
)
from polsun_core.sky_fit import SkyFit, SkyFitConfig, SkyFitState
from polsun_core.solvers import e_vectors, eigen, ml

BATCH_CYCLES = 20
"""Cycles of a batch fitted with one window state (inflation, δ): fewer would cost time, more
would leave the early cycles of a bag with the configured δ's prior uncertainty in their
covariance (NEES 1.2 at 300 cycles in one fit, tested)."""


class SkyCycle(NamedTuple):
    """One cycle through the sky fit, in the estimator's terms."""

    measured: Measured
    reason: list[int]
    direction: tuple[float, float, float]
    covariance: list[float]
    angles: tuple[float, float, float, float]
    status: int
    chi2: float
    rcond: float
    used: int


class SkyKernel:
    """measure → sky fit (with the window) → status and sign, for one cycle or a batch."""

    def __init__(self, settings: KernelSettings, config: SkyFitConfig, prior_axis: np.ndarray,
                 degeneracy_threshold: float) -> None:
        # Low degree is the fit's to weight (or gate, with too few sensors for a χ² test).
        self._settings = replace(settings, min_degree=0.0)
        self._measure = ArrayKernel(self._settings)
        rows = settings.rows
        self.fit = SkyFit(config, rows[:, 0], rows[:, 1])
        self._axis = np.asarray(prior_axis, dtype=float)
        self._degeneracy = degeneracy_threshold
        self._last_rotation: np.ndarray | None = None

    def reset(self) -> None:
        self.fit.reset()
        self._last_rotation = None

    def state(self) -> SkyFitState:
        return self.fit.state()

    def _status(self, count: np.ndarray, rcond: np.ndarray, good: np.ndarray) -> np.ndarray:
        return np.where(count < 2, EstimateStatus.INSUFFICIENT,
                        np.where(rcond < self._degeneracy, EstimateStatus.DEGENERATE,
                                 np.where(good, EstimateStatus.OK, EstimateStatus.AMBIGUOUS)))

    def cycle(self, v1: Sequence[float], v2: Sequence[float], status: Sequence[int],
              window: Sequence[Epoch], rotation: Matrix | None) -> SkyCycle:
        measured = self._measure.measure(v1, v2, status)
        rows = self._settings.rows
        n = rows.shape[0]
        a, b = rows[:, 0], rows[:, 1]
        phi = np.nan_to_num(np.array(measured.phi))
        sigma = np.array(measured.sigma)
        valid = np.array(measured.reason) == sm.REASON_NONE
        noise_var = np.where(valid, sigma**2, 1.0)
        degree = np.nan_to_num(np.array(measured.degree))
        if rotation is None:
            zenith = self._axis
        else:
            r = np.array(rotation)
            zenith = r[2]  # Rᵀ e_z: the ENU vertical in the head frame
            if window:
                # the older epochs' rows, already in the current head frame (polsun_core.window)
                a = np.concatenate([a] + [np.reshape(e.a, (-1, 3)) for e in window])
                b = np.concatenate([b] + [np.reshape(e.b, (-1, 3)) for e in window])
                older_phi = np.concatenate([np.asarray(e.phi, dtype=float) for e in window])
                older_var = 1.0 / np.concatenate([np.asarray(e.weight, dtype=float) for e in window])
                phi = np.concatenate([phi, older_phi])
                noise_var = np.concatenate([noise_var, older_var])
                valid = np.concatenate([valid, np.ones(older_phi.size, dtype=bool)])
                degree = np.concatenate([degree, np.full(older_phi.size, np.inf)])
            last = self.fit.signs.last
            if last is not None and self._last_rotation is not None:
                x, y, z = (r.T @ (self._last_rotation @ last)).tolist()
                self.fit.signs.last = (x, y, z)
        used = self.fit.usable(valid, degree)
        start_w = np.where(used, 1.0 / noise_var, 0.0)
        start = ml(a, b, phi, start_w, eigen(e_vectors(a, b, phi), start_w))
        out = self.fit.fit(phi[None], noise_var[None], used[None], start[None], zenith, zenith,
                           rows=(a[None], b[None]))
        self._last_rotation = None if rotation is None else np.array(rotation)
        reason = list(measured.reason)
        for k in range(n):
            if valid[k] and not used[k]:
                reason[k] = sm.REASON_LOW_DEGREE
            elif out["outlier"][0, k]:
                reason[k] = sm.REASON_OUTLIER
        count = int(out["count"][0])
        code = int(self._status(out["count"], out["rcond"], out["sign_ok"] & out["consistent"])[0])
        if code == EstimateStatus.INSUFFICIENT:
            nan = math.nan
            return SkyCycle(measured, reason, (nan, nan, nan), [nan] * 9, (nan, nan, nan, nan), code,
                            nan, float(out["rcond"][0]), count)
        s = out["direction"][0]
        cov = out["covariance"][0]
        az, el, az_sd, el_sd = angles_arrays(s, cov)
        return SkyCycle(measured, reason, (float(s[0]), float(s[1]), float(s[2])), cov.reshape(9).tolist(),
                        (float(az), float(el), float(az_sd), float(el_sd)), code, float(out["chi2"][0]),
                        float(out["rcond"][0]), count)

    def batch(self, u1: np.ndarray, u2: np.ndarray, status: np.ndarray) -> dict[str, np.ndarray]:
        """`SunEstimator.estimate_batch`'s fields for consecutive cycles without orientation, fitted
        BATCH_CYCLES at a time so that the window state follows the cycles."""
        parts = [self._batch(u1[k:k + BATCH_CYCLES], u2[k:k + BATCH_CYCLES], status[k:k + BATCH_CYCLES])
                 for k in range(0, max(u1.shape[0], 1), BATCH_CYCLES)]
        return {name: np.concatenate([p[name] for p in parts]) for name in parts[0]}

    def _batch(self, u1: np.ndarray, u2: np.ndarray, status: np.ndarray) -> dict[str, np.ndarray]:
        st = self._settings
        phi, sigma, degree, reason, _ = measure_arrays(u1, u2, status, st.unit_angle, st.noise, 0.0)
        valid = reason == sm.REASON_NONE
        used = self.fit.usable(valid, np.nan_to_num(degree))
        noise_var = np.where(valid, sigma**2, 1.0)
        rows = st.rows
        a, b = rows[:, 0], rows[:, 1]
        phi0 = np.nan_to_num(phi)
        start_w = np.where(used, 1.0 / noise_var, 0.0)
        start = ml(a, b, phi0, start_w, eigen(e_vectors(a, b, phi0), start_w))
        out = self.fit.fit(phi0, noise_var, used, start, self._axis, self._axis)
        self._last_rotation = None
        reason = np.where(valid & ~used, sm.REASON_LOW_DEGREE, np.where(out["outlier"], sm.REASON_OUTLIER,
                                                                          reason))
        code = self._status(out["count"], out["rcond"], out["sign_ok"] & out["consistent"])
        insufficient = code == EstimateStatus.INSUFFICIENT
        s = np.where(insufficient[..., None], np.nan, out["direction"])
        cov = np.where(insufficient[..., None, None], np.nan, out["covariance"])
        az, el, az_sd, el_sd = angles_arrays(s, cov)
        in_use = reason == sm.REASON_NONE
        return {"phi": phi, "phi_stddev": sigma, "degree": degree, "e_vector": e_vectors(a, b, phi),
                "used": in_use, "reason": reason, "direction": s,
                "covariance": cov.reshape((*cov.shape[:-2], 9)), "azimuth": az, "elevation": el,
                "azimuth_stddev": az_sd, "elevation_stddev": el_sd,
                "sensors_used": np.count_nonzero(in_use, axis=-1), "status": code,
                "chi2": np.where(insufficient, np.nan, out["chi2"]), "reciprocal_condition": out["rcond"]}
