"""The sun from measured blocks: a polarization camera's frame as one cycle of many sensors.

A block (polsun_core.camera) is a sensor whose rows a = x_A, b = y_A come with its measurement
and whose φ, σ_φ, degree and the degree's σ are measured, not inverted from voltages.
`BlockEstimator.estimate` runs the estimator's own steps on them, with the settings of
`pipeline.EstimatorConfig` (its voltage noise and window do not apply):

- single scattering (`fit_sky_model` ''): blocks below `min_degree_of_polarization` out, the
  maximum likelihood of the array code (kernels; a frame is one cycle of n blocks) with its χ²
  outliers dropped many at a time (kernels.solve_rejecting), the model-error check
  (polsun_core.model_error; its degree test on the blocks' own degree σ) and while it is on the
  model-error weights, re-solved, and the covariance inflation;
- the sky fit (`fit_sky_model` rayleigh | berry, polsun_core.sky_fit), taking the blocks as
  it takes a head's sensors (no degree gate but the noise's, the angle's variance widened at a
  low degree, the cloud test on the blocks' degrees): started from the single-scattering
  solution under the model-error weights (which keep a sky the model explains), outliers
  dropped many at a time there, then SkyFit.fit on the rest with its window (inflation, the
  neutral-point distance) and its own sign;
- the degeneracy test, and the sign from the probability of a wrong sign through the sign chain
  (signs.SignChain.decide_at: the hemisphere prior, or the ephemeris sun's elevation with the
  head orientation).

The result is the estimator's `Estimate`, so polsun_common.messages builds its sun_estimate and
sun_vector: its measurements are the blocks given as valid (sensor_id = the block's index),
reasons low_degree and outlier where they are not used.
"""
from __future__ import annotations

import math

import numpy as np

from polsun_core import information as info
from polsun_core import sensor_model as sm
from polsun_core.estimate import Estimate, build_estimate
from polsun_core.geometry import matrix_from_quaternion
from polsun_core.head import EstimateStatus
from polsun_core.kernels import (
    ArraySolution,
    angles_arrays,
    degree_chi2_arrays,
    model_error_weights,
    solve_rejecting,
)
from polsun_core.model_error import ModelErrorCheck, ModelErrorState
from polsun_core.pipeline import EstimatorConfig
from polsun_core.signs import SignChain
from polsun_core.sky_fit import Degrees, SkyFit, SkyFitState, angle_variance, resolved
from polsun_core.solvers import e_vectors
from polsun_core.validation import invalid

_NOTHING = (np.full(3, math.nan), np.full((3, 3), math.nan), math.nan)
"""Direction, covariance and χ² of a frame that estimates nothing."""


class BlockEstimator:
    """The estimator's state (sign chain, model-error check or sky fit) for frames of blocks."""

    def __init__(self, config: EstimatorConfig | None = None) -> None:
        self.config = config or EstimatorConfig()
        cfg = self.config
        axis = np.asarray(cfg.hemisphere_prior_axis, dtype=float)
        self._axis = axis / np.linalg.norm(axis)
        self._signs = SignChain(cfg.max_sign_error_probability, math.cos(cfg.continuity_max_angle))
        self._last_rotation: np.ndarray | None = None
        """Head rotation of the sign chain's last direction (None: the current head frame)."""
        mode = "never" if cfg.model_error == "auto" and cfg.solver == "seed_lsq" else cfg.model_error
        self._check = ModelErrorCheck(mode, cfg.nuisance_window_cycles, cfg.chi2_significance)
        self._model_error_variance = cfg.single_scattering_model_error ** 2
        self._readmit_limit = info.chi2_quantile(1.0 - cfg.chi2_significance, 1)
        none = np.zeros((0, 3))
        # the frame's outliers dropped many at a time before the fit (`_sky_fit`); one at a time
        # the fit would drop a block per refit while a model error that no block explains (a δ
        # still far from the sky's) fails its χ² test
        self._sky = SkyFit(cfg.sky_fit_config(), none, none, max_outliers=0) if cfg.fit_sky_model else None

    def reset(self) -> None:
        """Forget the sign chain and the model-error check's or the sky fit's window."""
        self._signs.reset()
        self._last_rotation = None
        self._check.reset()
        if self._sky is not None:
            self._sky.reset()

    def sky_state(self) -> SkyFitState | None:
        """The sky fit's covariance inflation and neutral-point distance (None without)."""
        return None if self._sky is None else self._sky.state()

    def model_error_state(self) -> ModelErrorState | None:
        """The single-scattering path's model-error check (None with the sky fit)."""
        return None if self._sky is not None else self._check.state()

    def estimate(self, phi: np.ndarray, phi_stddev: np.ndarray, degree: np.ndarray,
                 degree_stddev: np.ndarray, valid: np.ndarray, a: np.ndarray, b: np.ndarray,
                 orientation: np.ndarray | None = None, sun_elevation: float | None = None) -> Estimate:
        """The sun from one frame's blocks: φ, σ_φ, degree, its σ (rad; (n,)), which are
        measurements (`valid`, (n,) bool), and the rows a, b (n, 3) in the head frame.

        orientation: the head's (x, y, z, w), head → ENU, at the frame's stamp: the sky fit's
        vertical and the sign chain's turns; with `sun_elevation` (the ephemeris sun's, rad) the
        sign's evidence. None: the hemisphere prior's axis is the vertical.
        """
        n = np.shape(valid)[0] if np.ndim(valid) == 1 else -1
        for name, value, shape in (("valid", valid, (n,)), ("phi", phi, (n,)),
                                   ("phi_stddev", phi_stddev, (n,)), ("degree", degree, (n,)),
                                   ("degree_stddev", degree_stddev, (n,)), ("a", a, (n, 3)),
                                   ("b", b, (n, 3))):
            if np.shape(value) != shape:
                invalid(name, f"expected shape {shape} (valid is (n,)), got {np.shape(value)}")
        sigma = np.asarray(phi_stddev, dtype=float)
        index = np.flatnonzero(np.asarray(valid, dtype=bool) & np.isfinite(phi) & np.isfinite(sigma)
                               & (sigma > 0.0))
        p, sd, d = np.asarray(phi, dtype=float)[index], sigma[index], np.asarray(degree, dtype=float)[index]
        ra, rb = np.asarray(a, dtype=float)[index], np.asarray(b, dtype=float)[index]
        rotation = (None if orientation is None
                    else matrix_from_quaternion(np.asarray(orientation, dtype=float)))
        up = self._axis if rotation is None else rotation[2]  # Rᵀ e_z: the ENU vertical, head frame
        reason = np.full(index.size, sm.REASON_NONE, dtype=np.int64)
        d_sd = np.asarray(degree_stddev, dtype=float)[index]
        if self._sky is not None:
            found = self._sky_fit(p, sd, d, d_sd, ra, rb, rotation, up, sun_elevation, reason)
        else:
            found = self._single_scattering(p, sd, d, d_sd, ra, rb, rotation, up, sun_elevation, reason)
        s, cov, chi2, count, rcond, code = found
        angles: tuple[float, float, float, float] = (math.nan,) * 4
        if code == EstimateStatus.INSUFFICIENT:
            s, cov, chi2 = np.full(3, math.nan), np.full((3, 3), math.nan), math.nan
        else:
            az, el, az_sd, el_sd = angles_arrays(s, cov)
            angles = (float(az), float(el), float(az_sd), float(el_sd))
        e = e_vectors(ra, rb, p)
        return build_estimate(index.tolist(), p.tolist(), sd.tolist(), d.tolist(),
                              [(u[0], u[1], u[2]) for u in e.tolist()], reason.tolist(), s,
                              cov.reshape(9), angles, self.config.solver, code, chi2, rcond, count, 1, 0)

    # -- the two paths: (direction, 3×3 covariance, χ², measurements used, rcond, status) -----
    def _single_scattering(self, p: np.ndarray, sd: np.ndarray, d: np.ndarray, d_sd: np.ndarray,
                           a: np.ndarray, b: np.ndarray, rotation: np.ndarray | None, up: np.ndarray,
                           sun_elevation: float | None, reason: np.ndarray
                           ) -> tuple[np.ndarray, np.ndarray, float, int, float, int]:
        cfg = self.config
        low = ~(d >= cfg.min_degree_of_polarization)
        reason[low] = sm.REASON_LOW_DEGREE
        weight = np.where(low, 0.0, 1.0 / sd**2)
        if np.count_nonzero(weight) < 2:
            return (*_NOTHING, int(np.count_nonzero(weight)), 0.0, int(EstimateStatus.INSUFFICIENT))
        out = solve_rejecting(cfg.solver, a, b, p, weight, cfg.chi2_significance)
        if int(out.used[0]) >= 2:
            out = self._with_model_error(out, p, d, d_sd, a, b, weight)
        reason[out.outlier[0]] = sm.REASON_OUTLIER
        count, rcond = int(out.used[0]), float(out.rcond[0])
        code = self._status(count, rcond)
        s, basis, fisher = out.direction[0], out.basis[0], out.fisher[0]
        if code == EstimateStatus.OK:
            sign, ambiguous = self._sign(s, basis, fisher, rotation, up, sun_elevation)
            code = EstimateStatus.AMBIGUOUS if ambiguous else code
        else:
            sign = -1.0 if s @ self._axis < 0.0 else 1.0
        return sign * s, info.covariance(basis, fisher), float(out.chi2[0]), count, rcond, int(code)

    def _with_model_error(self, out: ArraySolution, p: np.ndarray, d: np.ndarray, d_sd: np.ndarray,
                          a: np.ndarray, b: np.ndarray, weight: np.ndarray) -> ArraySolution:
        """The frame under the model-error check (pipeline.SunEstimator._with_model_error's steps
        on the array code, the degree test on the blocks' degree σ)."""
        cfg = self.config
        used = (weight > 0.0) & ~out.outlier[0]
        degree_chi2, degree_dof = math.nan, 0
        if self._check.degree_test_due:
            with np.errstate(invalid="ignore", divide="ignore"):
                chi2, dof = degree_chi2_arrays(np.where(used, d, 0.0)[None],
                                               np.where(used, d_sd**2, 1.0)[None], used[None], np.cross(a, b),
                                               out.direction, out.basis, out.fisher)
            degree_chi2, degree_dof = float(chi2[0]), int(dof[0])
        count = int(out.used[0])
        angle_dof = count - 2 if cfg.solver == "ml" else 0
        if not self._check.observe(float(out.chi2[0]), angle_dof, degree_chi2, degree_dof) \
                or out.rcond[0] < cfg.degeneracy_threshold:
            return out
        reweighted = model_error_weights(weight[None], p[None], a, b, out.direction,
                                         self._model_error_variance, out.outlier, out.fisher,
                                         self._readmit_limit)[0]
        again = solve_rejecting(cfg.solver, a, b, p, reweighted, cfg.chi2_significance)
        again.outlier[0] |= (weight > 0.0) & (reweighted == 0.0)  # kept out: outliers
        inflation = self._check.inflation(float(again.chi2[0]), int(again.used[0]) - 2)
        return again._replace(fisher=again.fisher / inflation)

    def _sky_fit(self, p: np.ndarray, sd: np.ndarray, d: np.ndarray, d_sd: np.ndarray, a: np.ndarray,
                 b: np.ndarray, rotation: np.ndarray | None, up: np.ndarray, sun_elevation: float | None,
                 reason: np.ndarray) -> tuple[np.ndarray, np.ndarray, float, int, float, int]:
        cfg, fit = self.config, self._sky
        assert fit is not None
        # as the sky fit takes a head's sensors (sky_kernel.measure_for_fit): no degree gate but
        # the noise's, the angle's variance widened at a low degree over its noise
        faint = ~resolved(d, d_sd**2)
        reason[faint] = sm.REASON_LOW_DEGREE
        noise_var = angle_variance(sd**2, d, d_sd**2)
        weight = np.where(faint, 0.0, 1.0 / noise_var)
        if np.count_nonzero(weight) < 2:
            return (*_NOTHING, int(np.count_nonzero(weight)), 0.0, int(EstimateStatus.INSUFFICIENT))
        # the start: single scattering under the model-error weights, which cover a sky the
        # model explains (the Berry sky near the sun), its outliers (clouds) out many at a time
        ordinary = solve_rejecting(cfg.solver, a, b, p, weight, cfg.chi2_significance, rounds=0)
        reweighted = model_error_weights(weight[None], p[None], a, b, ordinary.direction,
                                         self._model_error_variance, np.zeros((1, p.size), dtype=bool),
                                         ordinary.fisher, self._readmit_limit)[0]
        start = solve_rejecting(cfg.solver, a, b, p, reweighted, cfg.chi2_significance)
        used = (reweighted > 0.0) & ~start.outlier[0]
        elevation = None if rotation is None or sun_elevation is None else np.array([sun_elevation])
        if rotation is not None:
            self._turn_chain(fit.signs, rotation)
        out = fit.fit(p[None], np.where(faint, 1.0, noise_var)[None], used[None], start.direction, up, up,
                      rows=(a[None], b[None]), sun_elevation=elevation,
                      sun_elevation_stddev=cfg.sun_elevation_stddev,
                      degrees=Degrees(d[None], (d_sd**2)[None]))
        reason[out["clouded"][0]] = sm.REASON_LOW_DEGREE
        reason[(start.outlier[0] | out["outlier"][0])] = sm.REASON_OUTLIER
        count, rcond = int(out["count"][0]), float(out["rcond"][0])
        code = self._status(count, rcond)
        if code == EstimateStatus.OK and not (out["sign_ok"][0] and out["consistent"][0]):
            code = EstimateStatus.AMBIGUOUS
        return out["direction"][0], out["covariance"][0], float(out["chi2"][0]), count, rcond, int(code)

    # -- status and sign ---------------------------------------------------------------------
    def _status(self, count: int, rcond: float) -> EstimateStatus:
        """INSUFFICIENT below two measurements, DEGENERATE below the degeneracy threshold, else
        OK (the sign may still make it AMBIGUOUS)."""
        if count < 2:
            return EstimateStatus.INSUFFICIENT
        return EstimateStatus.DEGENERATE if rcond < self.config.degeneracy_threshold else EstimateStatus.OK

    def _turn_chain(self, chain: SignChain, rotation: np.ndarray) -> None:
        """The chain's last direction into this frame's head frame: u_now = R_nowᵀ R_then u_then."""
        if chain.last is not None and self._last_rotation is not None:
            x, y, z = (rotation.T @ (self._last_rotation @ np.array(chain.last))).tolist()
            chain.last = (x, y, z)
        self._last_rotation = rotation

    def _sign(self, s: np.ndarray, basis: np.ndarray, fisher: np.ndarray, rotation: np.ndarray | None,
              up: np.ndarray, sun_elevation: float | None) -> tuple[float, bool]:
        """(sign of s, ambiguous) of an otherwise OK frame, through the sign chain."""
        if rotation is not None:
            self._turn_chain(self._signs, rotation)
        reference = None if rotation is None else sun_elevation
        vertical = self._axis if reference is None else up
        (e00, e01), (e10, e11), (e20, e21) = basis.tolist()
        (f00, f01), (_, f11) = fisher.tolist()
        x, y, z = s.tolist()
        u0, u1, u2 = vertical.tolist()
        return self._signs.decide_at((x, y, z), ((e00, e10, e20), (e01, e11, e21)), (f00, f01, f11),
                                     (u0, u1, u2), reference, self.config.sun_elevation_stddev)
