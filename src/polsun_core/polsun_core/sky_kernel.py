"""The estimator's cycle under a sky model (`EstimatorConfig.fit_sky_model`): polsun_core.sky_fit
behind the same measure step and window as the other kernels.

Unlike `kernels.CycleKernel`, whose sign and status are the estimator's, this path decides the
sign itself: it comes from the probability of a wrong sign, which needs the (inflated)
covariance, and its continuity is sky_fit's sign chain. It also keeps the fit's slowly varying
state (covariance inflation, neutral-point distance), shown by `SunEstimator.sky_state`.

The local vertical (the Berry model's neutral points are on the solar meridian) and the
hemisphere prior: with the head orientation (head → ENU) of the cycle, Rᵀ e_z; without it,
`hemisphere_prior_axis` (default the head's +z, i.e. a level head). Both `cycle` and `batch`
take an orientation per cycle.

A single cycle runs on plain floats (polsun_core.fast_sky) up to FAST_SKY_MAX_MEASUREMENTS
measurements, else, or with kernel `arrays`, the array code (SkyFit.fit), the reference; a
batch runs SkyFit.fit_batch.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace
from typing import NamedTuple, Protocol

import numpy as np

from polsun_core import fast_cycle as fc
from polsun_core import fast_sky as fs
from polsun_core import sensor_model as sm
from polsun_core.head import EstimateStatus
from polsun_core.kernels import (
    ArrayKernel,
    Epoch,
    FastKernel,
    KernelSettings,
    Matrix,
    Measured,
    Vec,
    angles_arrays,
    measure_arrays,
)
from polsun_core.sky_fit import (
    RESOLVED_RATIO,
    Degrees,
    SkyFit,
    SkyFitConfig,
    SkyFitState,
    angle_variance,
    resolved,
)
from polsun_core.solvers import e_vectors, eigen, ml

FAST_SKY_MAX_MEASUREMENTS = 250
"""Measurements of a cycle (sensors × window epochs) up to which `SkyKernel.cycle` runs the
plain-float fit (polsun_core.fast_sky), beyond which the array code: the two cost the same
between 192 and 384 sensors (bench/sky_accuracy.py --throughput)."""


class SharedErrors(Protocol):
    """Errors of a cycle's angles that its sensors share beyond their noise, e.g. a calibration's
    uncertainty (calibrated_head.CalibratedHead), which the sky fit carries into each estimate's
    covariance before it decides the sign, and expects in its residuals (sky_fit.SkyFit.fit)."""

    def angle_covariance(self, u1: np.ndarray, u2: np.ndarray, sun: np.ndarray) -> np.ndarray:
        """Covariance (..., n, n) of the φ errors of voltages (..., n) in the geometry's order, as
        the estimator takes them, for suns (..., 3) of either sign."""
        ...


class FitInputs(NamedTuple):
    """Cycles (N, n) measured as the sky fit takes them (`measure_for_fit`)."""

    phi: np.ndarray
    sigma: np.ndarray
    """σ_φ of eq. 5 (NaN where not valid)."""
    degree: np.ndarray
    reason: np.ndarray
    """sensor_model.REASON_*; REASON_LOW_DEGREE where the degree is not resolved."""
    noise_var: np.ndarray
    """sky_fit.angle_variance where the sensor is used, else 1."""
    degrees: Degrees


def measure_for_fit(u1: np.ndarray, u2: np.ndarray, status: np.ndarray, unit_angle: np.ndarray,
                    noise: np.ndarray) -> FitInputs:
    """Voltages (N, n) inverted and gated for the sky fit: no degree gate but the noise's
    (sky_fit.resolved), each angle's variance at its degree over its noise
    (sky_fit.angle_variance), and the degrees with their variances for the cloud test."""
    phi, sigma, degree, reason, _ = measure_arrays(u1, u2, status, unit_angle, noise, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        degree_var = sm.degree_variance(u1, u2, unit_angle, noise)
        faint = (reason == sm.REASON_NONE) & ~resolved(degree, degree_var)
        valid = (reason == sm.REASON_NONE) & ~faint
        noise_var = np.where(valid, angle_variance(sigma**2, degree, degree_var), 1.0)
    return FitInputs(phi, sigma, degree, np.where(faint, sm.REASON_LOW_DEGREE, reason), noise_var,
                     Degrees(np.where(valid, degree, np.nan), degree_var))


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
                 degeneracy_threshold: float, kernel: str = "auto",
                 shared: SharedErrors | None = None) -> None:
        """kernel: `auto` (plain floats up to FAST_SKY_MAX_MEASUREMENTS measurements a cycle),
        `fast` or `arrays` for every cycle (pipeline.KERNELS); `shared`: errors the sensors
        share (evaluated at each cycle's single-scattering start)."""
        self._shared = shared
        # Low degree is the fit's to weight, and a degree below the model's the fit's to gate.
        self._settings = replace(settings, min_degree=0.0)
        self._arrays = ArrayKernel(self._settings)
        self._fast = FastKernel(self._settings)
        self._choice = kernel
        rows = settings.rows
        self.fit = SkyFit(config, rows[:, 0], rows[:, 1])
        self._axis = np.asarray(prior_axis, dtype=float)
        self._axis_floats: Vec = (float(self._axis[0]), float(self._axis[1]), float(self._axis[2]))
        self._a: list[Vec] = [(r[0], r[1], r[2]) for r in rows[:, 0].tolist()]
        self._b: list[Vec] = [(r[0], r[1], r[2]) for r in rows[:, 1].tolist()]
        self._geometry = [ai + bi + fs.cross(ai, bi) for ai, bi in zip(self._a, self._b)]
        """a + b + a × b of each sensor, the head of its fast_cycle.Measurement."""
        self._sensors = list(zip(np.cos(2.0 * settings.unit_angle).tolist(),
                                 np.sin(2.0 * settings.unit_angle).tolist(), settings.noise.tolist()))
        """(cos 2α, sin 2α, noise) of each sensor, as kernels.FastKernel has them."""
        self._berry = config.sky_model == "berry"
        self._views = fs.berry_views(self._a, self._b, self._axis_floats) if self._berry else None
        """The Berry field's views of the head's sensors about the prior axis (no orientation)."""
        self._degeneracy = degeneracy_threshold
        self._last_rotation: Matrix | None = None

    def reset(self) -> None:
        self.fit.reset()
        self._last_rotation = None

    def state(self) -> SkyFitState:
        return self.fit.state()

    def _status(self, count: np.ndarray, rcond: np.ndarray, good: np.ndarray) -> np.ndarray:
        return np.where(count < 2, EstimateStatus.INSUFFICIENT,
                        np.where(rcond < self._degeneracy, EstimateStatus.DEGENERATE,
                                 np.where(good, EstimateStatus.OK, EstimateStatus.AMBIGUOUS)))

    def _code(self, count: int, rcond: float, good: bool) -> int:
        """`_status` of one cycle."""
        if count < 2:
            return int(EstimateStatus.INSUFFICIENT)
        if rcond < self._degeneracy:
            return int(EstimateStatus.DEGENERATE)
        return int(EstimateStatus.OK if good else EstimateStatus.AMBIGUOUS)

    def cycle(self, v1: Sequence[float], v2: Sequence[float], status: Sequence[int],
              window: Sequence[Epoch], rotation: Matrix | None, sun_elevation: float | None = None,
              sun_elevation_stddev: float = 0.0) -> SkyCycle:
        """One cycle; `window`: older epochs, rows already in this cycle's head frame (the window
        needs this cycle's `rotation`, which also gives the vertical); `sun_elevation` (rad, ENU;
        with a rotation only): the ephemeris sun's, the sign's evidence instead of the
        hemisphere prior."""
        reference = None if rotation is None else sun_elevation
        older = sum(len(e.phi) for e in window) if rotation is not None else 0
        fast = (self._choice == "fast" or (self._choice == "auto"
                and self._settings.rows.shape[0] + older <= FAST_SKY_MAX_MEASUREMENTS))
        measured = (self._fast if fast else self._arrays).measure(v1, v2, status)
        n = len(measured.phi)
        a, b = self._a, self._b
        phi = [0.0 if p != p else p for p in measured.phi]
        valid = [why == sm.REASON_NONE for why in measured.reason]
        degree_var = [fs.degree_variance(x1, x2, *sensor) if ok else math.nan
                      for x1, x2, sensor, ok in zip(v1, v2, self._sensors, valid)]
        floor = RESOLVED_RATIO * RESOLVED_RATIO
        faint = [ok and not d * d >= floor * v for d, v, ok in zip(measured.degree, degree_var, valid)]
        valid = [ok and not f for ok, f in zip(valid, faint)]
        noise_var = [float(angle_variance(sd * sd, d, v)) if ok else 1.0
                     for sd, d, v, ok in zip(measured.sigma, measured.degree, degree_var, valid)]
        measured = measured._replace(weight=[1.0 / v if ok else 0.0 for v, ok in zip(noise_var, valid)])
        degree = [d if ok else math.nan for d, ok in zip(measured.degree, valid)]
        zenith, views, geometry = self._axis_floats, self._views, self._geometry
        epochs = 1
        if rotation is not None:
            zenith = rotation[2]  # Rᵀ e_z: the ENU vertical in the head frame
            if window:
                # the older epochs' rows, already in the current head frame (polsun_core.window)
                a = a + [v for e in window for v in e.a]
                b = b + [v for e in window for v in e.b]
                geometry = geometry + [ai + bi + fs.cross(ai, bi) for ai, bi in zip(a[n:], b[n:])]
                phi = phi + [p for e in window for p in e.phi]
                noise_var = noise_var + [1.0 / wk for e in window for wk in e.weight]
                valid = valid + [True] * older
                degree = degree + [math.nan] * older  # tested when they were current
                degree_var = degree_var + [math.nan] * older
                epochs += len(window)
            last = self.fit.signs.last
            if last is not None and self._last_rotation is not None:
                self.fit.signs.last = fc.rotate_transposed(rotation, fc.rotate(self._last_rotation, last))
            views = fs.berry_views(a, b, zenith) if self._berry else None
        self._last_rotation = rotation
        used = valid
        start_w = [1.0 / v if u else 0.0 for v, u in zip(noise_var, used)]
        if fast:
            # the measured E-vectors, but with φ = 0 (e = b) where φ is NaN, as the array code has it
            u = [e if ok else bi for e, ok, bi in zip(measured.e_vector, valid, b)]
            u += [fc.e_vector(ai, bi, p) for ai, bi, p in zip(a[n:], b[n:], phi[n:])]
            start = fc.gauss_newton([(*g, p, wi) for g, p, wi in zip(geometry, phi, start_w)],
                                    fc.eigen(u, start_w))
            shared = self._shared_at(v1, v2, np.array(start), len(phi))
            out = fs.fit_cycle(self.fit, a, b, phi, noise_var, used, start, views, zenith, degree, degree_var,
                               epochs, None if shared is None else shared.tolist(), reference,
                               sun_elevation_stddev)
            s, cov, chi2, count = out.direction, out.covariance, out.chi2, out.measurements
            rcond, outlier, clouded = out.rcond, out.outlier, out.clouded
            good = out.sign_ok and out.consistent
        else:
            degrees = Degrees(np.array([degree]), np.array([degree_var]))
            s, cov, chi2, count, rcond, outlier, clouded, good = self._fit_arrays(
                a, b, phi, noise_var, used, start_w, zenith, degrees, epochs, v1, v2, reference,
                sun_elevation_stddev)
        reason = list(measured.reason)
        for k in range(n):
            if clouded[k] or faint[k]:
                reason[k] = sm.REASON_LOW_DEGREE
            elif outlier[k]:
                reason[k] = sm.REASON_OUTLIER
        code = self._code(count, rcond, good)
        if code == EstimateStatus.INSUFFICIENT:
            nan = math.nan
            return SkyCycle(measured, reason, (nan, nan, nan), [nan] * 9, (nan, nan, nan, nan), code,
                            nan, rcond, count)
        angles = fc.azimuth_elevation(s, cov) if fast else angles_arrays(np.array(s), np.reshape(cov, (3, 3)))
        return SkyCycle(measured, reason, s, cov, (float(angles[0]), float(angles[1]), float(angles[2]),
                                                   float(angles[3])), code, chi2, rcond, count)

    def _shared_at(self, v1: Sequence[float], v2: Sequence[float], sun: np.ndarray, size: int
                   ) -> np.ndarray | None:
        """The shared errors' covariance (size, size) of one cycle at `sun`: the current sensors',
        0 for a window's older epochs (none without shared errors)."""
        if self._shared is None:
            return None
        n = len(v1)
        out = np.zeros((size, size))
        out[:n, :n] = self._shared.angle_covariance(np.array(v1, dtype=float), np.array(v2, dtype=float), sun)
        return out

    def _fit_arrays(self, a: list[Vec], b: list[Vec], phi: list[float], noise_var: list[float],
                    used: list[bool], start_w: list[float], zenith: Sequence[float], degrees: Degrees,
                    epochs: int, v1: Sequence[float], v2: Sequence[float], reference: float | None,
                    reference_stddev: float
                    ) -> tuple[Vec, list[float], float, int, float, list[bool], list[bool], bool]:
        """The cycle through the array code (SkyFit.fit with N = 1), the reference."""
        ra, rb, p, w = np.array(a), np.array(b), np.array(phi), np.array(start_w)
        start = ml(ra, rb, p, w, eigen(e_vectors(ra, rb, p), w))
        zen = np.array(zenith, dtype=float)
        shared = self._shared_at(v1, v2, start, len(phi))
        out = self.fit.fit(p[None], np.array(noise_var)[None], np.array(used)[None], start[None], zen, zen,
                           rows=(ra[None], rb[None]), degrees=degrees, epochs=epochs,
                           shared=None if shared is None else shared[None],
                           sun_elevation=None if reference is None else np.array([reference]),
                           sun_elevation_stddev=reference_stddev)
        x, y, z = out["direction"][0].tolist()
        return ((x, y, z), out["covariance"][0].reshape(9).tolist(), float(out["chi2"][0]),
                int(out["count"][0]), float(out["rcond"][0]), out["outlier"][0].tolist(),
                out["clouded"][0].tolist(), bool(out["sign_ok"][0] and out["consistent"][0]))

    def batch(self, u1: np.ndarray, u2: np.ndarray, status: np.ndarray,
              rotation: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """`SunEstimator.estimate_batch`'s fields for consecutive cycles (SkyFit.fit_batch: the
        window's state follows them cycle by cycle); `rotation` (N, 3, 3): each cycle's
        head orientation (head → ENU), as `cycle` takes it, else None."""
        st = self._settings
        phi, sigma, degree, reason, noise_var, degrees = measure_for_fit(u1, u2, status, st.unit_angle,
                                                                         st.noise)
        used = reason == sm.REASON_NONE
        rows = st.rows
        a, b = rows[:, 0], rows[:, 1]
        phi0 = np.nan_to_num(phi)
        start_w = np.where(used, 1.0 / noise_var, 0.0)
        start = ml(a, b, phi0, start_w, eigen(e_vectors(a, b, phi0), start_w))
        turns = None
        chain = self.fit.signs.last
        if rotation is None or not len(rotation):
            zenith = self._axis
        else:
            r = np.asarray(rotation, dtype=float)
            zenith = r[:, 2]  # Rᵀ e_z: the ENU vertical in each cycle's head frame
            if chain is not None and self._last_rotation is not None:
                x, y, z = (r[0].T @ (np.array(self._last_rotation) @ chain)).tolist()
                self.fit.signs.last = (x, y, z)
            # u_k = R_kᵀ R_(k-1) u_(k-1): the chain's direction from one cycle's frame into the next's
            turns = np.swapaxes(r, -1, -2) @ np.concatenate([r[:1], r[:-1]])
        shared = None if self._shared is None else self._shared.angle_covariance(u1, u2, start)
        out = self.fit.fit_batch(phi0, noise_var, used, start, zenith, zenith, turns, degrees, shared,
                                 settled_only=True)
        if out is None:  # the batch's passes did not settle: the live path, cycle by cycle
            self.fit.signs.last = chain
            return self._one_by_one(u1, u2, status, rotation)
        if rotation is None or not len(rotation):
            self._last_rotation = None
        else:
            (r0, r1, r2) = np.asarray(rotation[-1], dtype=float).tolist()
            self._last_rotation = ((r0[0], r0[1], r0[2]), (r1[0], r1[1], r1[2]), (r2[0], r2[1], r2[2]))
        reason = np.where(out["clouded"], sm.REASON_LOW_DEGREE, np.where(out["outlier"], sm.REASON_OUTLIER,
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

    def _one_by_one(self, u1: np.ndarray, u2: np.ndarray, status: np.ndarray,
                    rotation: np.ndarray | None) -> dict[str, np.ndarray]:
        """`batch`'s fields from `cycle` on each cycle, the live path itself."""
        count, n = u1.shape
        out: dict[str, np.ndarray] = {name: np.full((count, n), np.nan)
                                      for name in ("phi", "phi_stddev", "degree")}
        out["e_vector"] = np.full((count, n, 3), np.nan)
        out["reason"] = np.zeros((count, n), dtype=int)
        out["direction"], out["covariance"] = np.full((count, 3), np.nan), np.full((count, 9), np.nan)
        for name in ("azimuth", "elevation", "azimuth_stddev", "elevation_stddev", "chi2",
                     "reciprocal_condition"):
            out[name] = np.full(count, np.nan)
        out["status"] = np.zeros(count, dtype=int)
        turns = None if rotation is None or not len(rotation) else np.asarray(rotation, dtype=np.float64)
        for k in range(count):
            r = None
            if turns is not None:
                (r0, r1, r2) = turns[k].tolist()
                r = ((r0[0], r0[1], r0[2]), (r1[0], r1[1], r1[2]), (r2[0], r2[1], r2[2]))
            c = self.cycle(u1[k].tolist(), u2[k].tolist(), status[k].tolist(), [], r)
            m = c.measured
            out["phi"][k], out["phi_stddev"][k], out["degree"][k] = m.phi, m.sigma, m.degree
            out["e_vector"][k], out["reason"][k] = m.e_vector, c.reason
            out["status"][k], out["reciprocal_condition"][k] = c.status, c.rcond
            if c.status != EstimateStatus.INSUFFICIENT:
                out["direction"][k], out["covariance"][k], out["chi2"][k] = c.direction, c.covariance, c.chi2
                (out["azimuth"][k], out["elevation"][k], out["azimuth_stddev"][k],
                 out["elevation_stddev"][k]) = c.angles
        out["used"] = out["reason"] == sm.REASON_NONE
        out["sensors_used"] = np.count_nonzero(out["used"], axis=-1)
        return out
