"""The numerics of one estimator cycle behind one narrow interface, in two implementations.

A `CycleKernel` does what needs no memory of earlier cycles:
  measure  voltages in geometry order -> per-sensor phi, sigma, degree, reason, weight, E-vector;
  solve    those plus the window's older epochs (in the current head frame) -> the
           unsigned sun vector, the measurements used, F, chi2, tangent basis, the rejected
           measurements (chi-squared outlier loop) and the reciprocal condition of F;
  spread   covariance and azimuth/elevation with their stddevs of the signed sun vector.
Everything that remembers (the window, the last good estimate, the sign decision, statuses)
is `pipeline.SunEstimator`'s, the same for both kernels.

`ArrayKernel` runs the numpy array code (the reference implementation, also behind
`SunEstimator.estimate_batch`, which calls `measure_arrays` and `solve_arrays` on many cycles at
once); `FastKernel` runs polsun_core.fast_cycle on plain floats, for small cycles where numpy's
per-call overhead dominates.  test/core/test_fast_cycle.py checks one against the other.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from statistics import NormalDist
from typing import NamedTuple, Protocol

import numpy as np

from polsun_core import fast_cycle as fc
from polsun_core import information as info
from polsun_core import sensor_model as sm
from polsun_core.geometry import azimuth_elevation
from polsun_core.head import CHANNEL_REASON
from polsun_core.sky import rayleigh_degree
from polsun_core.solvers import e_vectors, solve

Vec = fc.Vec
Matrix = tuple[Vec, Vec, Vec]
Fisher = tuple[float, float, float]
"""Symmetric 2x2 F on the tangent plane as (f00, f01, f11)."""
Angles = tuple[float, float, float, float]
"""Azimuth, elevation and their stddevs (rad)."""

_MIN_RESIDUAL_DOF_FOR_TEST = 2  # chi2 test from 4 measurements: dof = n - 2 >= 2
_CHANNEL_REASON = np.array(CHANNEL_REASON)


class Measured(NamedTuple):
    """Per-sensor results of one cycle, geometry order; NaN phi/sigma where not usable."""

    phi: Sequence[float]
    sigma: Sequence[float]
    degree: Sequence[float]
    reason: Sequence[int]
    """sensor_model.REASON_* (the outlier test comes later, in `solve`)."""
    weight: Sequence[float]
    """1 / sigma^2 of usable sensors, else 0."""
    e_vector: Sequence[Vec]


class Solution(NamedTuple):
    """A solved cycle; measurements are indexed current sensors first, then older epochs."""

    direction: Vec
    """Unit sun vector up to sign (the sign is the estimator's decision)."""
    used: int
    """Measurements in the solution."""
    fisher: Fisher
    chi2: float
    basis: tuple[Vec, Vec]
    rejected: list[int]
    rcond: float
    """lambda_min / lambda_max of F."""


@dataclass
class Epoch:
    """Used measurements of an older cycle, rows in the current head frame (plain floats;
    polsun_core.window carries them there)."""

    a: list[Vec]
    b: list[Vec]
    z: list[Vec]
    """View directions a x b."""
    phi: list[float]
    weight: list[float]


class Reweighting(NamedTuple):
    """Model-error weights for `solve` (polsun_core.model_error): each measurement's weight
    becomes 1 / (1/w + variance / d²), d the single-scattering degree of its view for `sun`,
    the ordinary solution.  What that solution rejected stays out while its residual there
    exceeds `limit` times its variance as a prediction of the others (noise, model error and
    the sun's F^-1): a fault (a stuck channel, a cloud) is no model error, and the model-error
    weights alone would let a fit with few strong sensors bend to it."""

    sun: Vec
    variance: float
    """(ε)² rad², the model error's variance at degree 1."""
    rejected: Sequence[int]
    basis: tuple[Vec, Vec]
    fisher: Fisher
    """The ordinary solution's rejected measurements, tangent basis and F."""
    limit: float


class CycleKernel(Protocol):
    """One cycle's numerics; see the module docstring."""

    def measure(self, v1: Sequence[float], v2: Sequence[float], status: Sequence[int]) -> Measured: ...

    def solve(self, measured: Measured, window: Sequence[Epoch],
              reweighting: Reweighting | None = None) -> Solution: ...

    def spread(self, s: Vec, solution: Solution) -> tuple[list[float], Angles]: ...

    def degree_test(self, v1: Sequence[float], v2: Sequence[float], measured: Measured,
                    solution: Solution) -> tuple[float, int]: ...


class Chi2Limits:
    """chi2 test limits indexed by residual dof (inf where the test does not apply), grown on demand."""

    def __init__(self, significance: float) -> None:
        self._p = 1.0 - significance
        self._array = np.zeros(0)
        self._floats: list[float] = []

    def array(self, size: int) -> np.ndarray:
        """Limits for dof 0..size-1 at least."""
        if self._array.size < size:
            # at least doubled: a filling window asks for one more epoch's worth each cycle
            more = range(self._array.size, max(size, 2 * self._array.size))
            self._array = np.concatenate([self._array, [info.chi2_quantile(self._p, k)
                                                        if k >= _MIN_RESIDUAL_DOF_FOR_TEST else np.inf
                                                        for k in more]])
        return self._array

    def floats(self, size: int) -> list[float]:
        """`array` as floats, for the fast path."""
        if len(self._floats) < size:
            self._floats = self.array(size).tolist()
        return self._floats


@dataclass(frozen=True)
class KernelSettings:
    """What both kernels need of the head and the configuration."""

    rows: np.ndarray
    """Mount matrices (n, 3, 3): rows a = x_A, b = y_A, z = view direction."""
    unit_angle: np.ndarray
    noise: np.ndarray
    """Voltage noise stddev per sensor (V)."""
    solver: str
    min_degree: float
    chi2: Chi2Limits


# ----------------------------------------------------------------- the array code
def measure_arrays(u1: np.ndarray, u2: np.ndarray, status: np.ndarray, unit_angle: np.ndarray,
                   noise: np.ndarray, min_degree: float
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Invert and gate (N, n) voltages: phi, sigma_phi, d, reason, weight (NaN where not valid)."""
    inv = sm.inverse(u1, u2, unit_angle)
    known = (status >= 0) & (status < _CHANNEL_REASON.size)
    # The driver's verdict wins; an unknown status code is treated as invalid.
    reason = np.where(known, _CHANNEL_REASON[np.where(known, status, 0)], sm.REASON_INVALID_VOLTAGE)
    reason = np.where(reason == sm.REASON_NONE, inv.reason, reason)
    with np.errstate(invalid="ignore", divide="ignore"):
        sigma = np.sqrt(sm.phi_variance(u1, u2, unit_angle, noise))
    low = (reason == sm.REASON_NONE) & ~(inv.degree >= min_degree)
    # A zero or non-finite sigma cannot weight a measurement: treat it as too weakly polarized.
    low |= (reason == sm.REASON_NONE) & ~(np.isfinite(sigma) & (sigma > 0.0))
    reason = np.where(low, sm.REASON_LOW_DEGREE, reason)
    bad = reason != sm.REASON_NONE
    sigma = np.where(bad, np.nan, sigma)
    return inv.phi, sigma, inv.degree, reason, np.where(bad, 0.0, 1.0 / sigma**2)


def model_error_weights(weight: np.ndarray, phi: np.ndarray, a: np.ndarray, b: np.ndarray,
                        sun: np.ndarray, variance: float, rejected: np.ndarray, fisher: np.ndarray,
                        limit: float) -> np.ndarray:
    """`Reweighting` of (N, m) weights: rows a, b (N, m, 3) or (m, 3), the ordinary solutions'
    sun (N, 3), rejected (N, m) and F (N, 2, 2); 0 stays 0."""
    views = np.cross(a, b)
    cos = np.einsum("...mi,...i->...m", views, sun) if views.ndim == 3 else sun @ views.T
    extra = info.model_error_variance(rayleigh_degree(cos), 1.0) * variance
    r, jac, _ = info.residuals(np.where(weight > 0.0, phi, 0.0), a, b, sun)
    spread = np.einsum("...mi,...ij,...mj->...m", jac, info.inverse_2x2(fisher), jac)
    with np.errstate(divide="ignore", invalid="ignore"):
        noise = 1.0 / weight
        out = rejected & (r * r > limit * (noise + extra + spread))
        return np.where((weight > 0.0) & ~out, 1.0 / (noise + extra), 0.0)


def degree_chi2_arrays(degree: np.ndarray, degree_var: np.ndarray, used: np.ndarray, views: np.ndarray,
                       s: np.ndarray, basis: np.ndarray, fisher: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The degree test of polsun_core.model_error over (N, n) current sensors: chi2 and dof (N,).

    The measured degrees d against k times the single-scattering pattern r(s) at the solution s,
    k fitted by generalised least squares (the sky's maximum degree). The residuals' covariance
    is the degrees' (sensor_model.degree_variance), D, plus the pattern's through the sun's
    covariance F^-1, shared by all sensors: C = D + k² G F^-1 G^T, G the rows dr_i/ds on the
    tangent plane, k from the D-weighted fit. C^-1 by Woodbury: W - k² W G (F + k² G^T W G)^-1
    G^T W, W = D^-1; chi2 = d^T C^-1 d - (r^T C^-1 d)² / r^T C^-1 r.
    """
    c = np.clip(s @ views.T, -1.0, 1.0)
    pattern = rayleigh_degree(c)
    g = (-4.0 * c / (1.0 + c * c) ** 2)[..., None] * np.einsum("mi,kia->kma", views, basis)
    d = np.where(used, degree, 0.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.where(used, 1.0 / degree_var, 0.0)
        sdr = np.sum(w * d * pattern, axis=-1)
        srr = np.sum(w * pattern**2, axis=-1)
        k2 = (sdr / srr) ** 2
        gd = np.einsum("km,kma->ka", w * d, g)
        gr = np.einsum("km,kma->ka", w * pattern, g)
        inv = info.inverse_2x2(fisher + k2[:, None, None] * np.einsum("km,kma,kmb->kab", w, g, g))
        dd = np.sum(w * d * d, axis=-1) - k2 * np.einsum("ka,kab,kb->k", gd, inv, gd)
        dr = sdr - k2 * np.einsum("ka,kab,kb->k", gd, inv, gr)
        rr = srr - k2 * np.einsum("ka,kab,kb->k", gr, inv, gr)
        chi2 = dd - dr * dr / rr
    return chi2, np.count_nonzero(used, axis=-1) - 1


class ArraySolution(NamedTuple):
    """`solve_arrays` for N cycles: s (N, 3) unsigned, F (N, 2, 2), basis (N, 3, 2), ..."""

    direction: np.ndarray
    fisher: np.ndarray
    chi2: np.ndarray
    basis: np.ndarray
    outlier: np.ndarray
    """(N, m) rejected measurements."""
    used: np.ndarray
    """(N,) measurements in the solution."""
    rcond: np.ndarray


def solve_arrays(solver: str, a: np.ndarray, b: np.ndarray, phi: np.ndarray, weight: np.ndarray,
                 chi2: Chi2Limits) -> ArraySolution:
    """Solve (N, m) measurements and reject outliers until the chi-squared test passes.

    a, b are (N, m, 3), or (m, 3) when all cycles share the rows.
    """
    weight = weight.copy()
    # Unused angles are NaN; the solvers need finite numbers even where the weight is 0.
    phi = np.where(weight > 0.0, phi, 0.0)
    outlier = np.zeros(weight.shape, dtype=bool)
    s = solve(solver, a, b, phi, weight)
    r, jac, basis = info.residuals(phi, a, b, s)
    f = info.fisher_information(jac, weight)
    chi2_value = np.einsum("...n,...n->...", weight, np.where(weight > 0.0, r, 0.0) ** 2)
    limits = chi2.array(weight.shape[-1] + 1)
    check = np.arange(weight.shape[0])  # cycles whose solution changed since the last test
    while True:
        dof = np.count_nonzero(weight[check] > 0.0, axis=-1) - 2
        fail = check[chi2_value[check] > limits[np.maximum(dof, 0)]]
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
        s[fail] = solve(solver, sub_a, sub_b, pf, wf)
        r[fail], jac[fail], basis[fail] = info.residuals(pf, sub_a, sub_b, s[fail])
        f[fail] = info.fisher_information(jac[fail], wf)
        chi2_value[fail] = np.einsum("...n,...n->...", wf, np.where(wf > 0.0, r[fail], 0.0) ** 2)
        check = fail
    return ArraySolution(s, f, chi2_value, basis, outlier, np.count_nonzero(weight > 0.0, axis=-1),
                         info.reciprocal_condition(f))


REJECTION_ROUNDS = 10
"""Rounds of `solve_rejecting` at most: each drops every measurement beyond its limit at once,
so a cloud over hundreds of a camera's blocks goes in one or two."""


def chi2_limit(significance: float, dof: int) -> float:
    """The χ² test's limit at `dof` residual dof: the 1 − significance quantile (inf below 2 dof,
    where `solve_arrays` does not test either)."""
    if dof < _MIN_RESIDUAL_DOF_FOR_TEST:
        return math.inf
    return info.chi2_limit(1.0 - significance, dof)


def solve_rejecting(solver: str, a: np.ndarray, b: np.ndarray, phi: np.ndarray, weight: np.ndarray,
                    significance: float, rounds: int = REJECTION_ROUNDS) -> ArraySolution:
    """`solve_arrays` for one cycle of many measurements (a camera's blocks: rows a, b (m, 3),
    phi and weight (m,)), its outliers dropped many at a time; an ArraySolution of N = 1.

    One at a time costs a solve per outlier, and a cloud covers hundreds of blocks. Here each
    round scores every measurement at the current solution: one in use by its leverage-corrected
    standardized residual w r² / (1 − h) (the score `solve_arrays` ranks by), one dropped by its
    residual as a prediction, w r² / (1 + h). While the cycle's χ² fails its test (chi2_limit),
    every measurement in use scoring above the one-dof quantile at significance / m (m the
    measurements given: noise alone crosses it with probability `significance` over the whole
    cycle, Bonferroni) is dropped at once, and a dropped one scoring below it is taken back (an
    outlier's pull on the first solution can push good measurements beyond the limit); the
    rest are solved again afresh (the solver from its own start), for at most `rounds` rounds.
    A χ² that still fails with no residual beyond the limit is what no single measurement
    explains (a sky model's error over many blocks): nothing more is dropped, it is the
    model-error check's and the covariance inflation's. Outliers that stand out of the noise
    are each dropped by both, so on such a cycle this gives `solve_arrays`' answer (tested)."""
    given = np.array(weight, dtype=float)
    weight = given.copy()
    phi = np.where(given > 0.0, phi, 0.0)[None]
    limit = NormalDist().inv_cdf(1.0 - 0.5 * significance / max(int(np.count_nonzero(given > 0.0)), 1)) ** 2
    s = solve(solver, a, b, phi, weight[None])
    for round_ in range(rounds + 1):
        r, jac, basis = info.residuals(phi, a, b, s)
        f = info.fisher_information(jac, weight[None])
        used = weight > 0.0
        count = int(np.count_nonzero(used))
        chi2_value = float(np.sum(weight * np.where(used, r[0], 0.0) ** 2))
        if round_ == rounds:
            break
        with np.errstate(invalid="ignore", divide="ignore"):
            lev = given * np.einsum("ni,ij,nj->n", jac[0], info.inverse_2x2(f[0]), jac[0])
            score = given * r[0] ** 2 / np.where(used, np.maximum(1.0 - lev, 1e-12), 1.0 + lev)
        failing = chi2_value > chi2_limit(significance, count - 2)
        beyond = used & (score > limit) & failing
        back = (given > 0.0) & ~used & (score <= limit)
        if not (np.any(beyond) or np.any(back)):
            break
        weight = np.where(beyond, 0.0, np.where(back, given, weight))
        s = solve(solver, a, b, phi, weight[None])
    outlier = (given > 0.0) & ~(weight > 0.0)
    return ArraySolution(s, f, np.array([chi2_value]), basis, outlier[None], np.array([count]),
                         info.reciprocal_condition(f))


def angles_arrays(s: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Azimuth, elevation and their first-order stddevs of s (..., 3) with covariance (..., 3, 3)."""
    az, el = azimuth_elevation(s)
    az_sd, el_sd = info.azimuth_elevation_stddev(s, cov)
    return az, el, az_sd, el_sd


class ArrayKernel:
    """`CycleKernel` on the array code with N = 1: the reference, and faster for large windows."""

    def __init__(self, settings: KernelSettings) -> None:
        self._s = settings

    def measure(self, v1: Sequence[float], v2: Sequence[float], status: Sequence[int]) -> Measured:
        s = self._s
        phi, sigma, degree, reason, weight = measure_arrays(
            np.array([v1], dtype=float), np.array([v2], dtype=float), np.array([status], dtype=np.int64),
            s.unit_angle, s.noise, s.min_degree)
        e_vec = e_vectors(s.rows[:, 0], s.rows[:, 1], phi[0])
        return Measured(phi[0].tolist(), sigma[0].tolist(), degree[0].tolist(), reason[0].tolist(),
                        weight[0].tolist(), [(u[0], u[1], u[2]) for u in e_vec.tolist()])

    def solve(self, measured: Measured, window: Sequence[Epoch],
              reweighting: Reweighting | None = None) -> Solution:
        a, b = self._s.rows[:, 0], self._s.rows[:, 1]
        phi, weight = np.array(measured.phi), np.array(measured.weight)
        if window:
            a = np.concatenate([a] + [np.reshape(e.a, (-1, 3)) for e in window])
            b = np.concatenate([b] + [np.reshape(e.b, (-1, 3)) for e in window])
            phi = np.concatenate([phi] + [np.asarray(e.phi) for e in window])
            weight = np.concatenate([weight] + [np.asarray(e.weight) for e in window])
        if reweighting is not None:
            rejected = np.zeros(weight.shape, dtype=bool)
            rejected[list(reweighting.rejected)] = True
            f00, f01, f11 = reweighting.fisher
            before = weight
            weight = model_error_weights(weight[None], phi[None], a, b, np.array([reweighting.sun]),
                                         reweighting.variance, rejected[None],
                                         np.array([[[f00, f01], [f01, f11]]]), reweighting.limit)[0]
        out = solve_arrays(self._s.solver, a[None], b[None], phi[None], weight[None], self._s.chi2)
        if reweighting is not None:
            out.outlier[0] |= (before > 0.0) & (weight == 0.0)  # kept out: reported as outliers
        s, f, e = out.direction[0].tolist(), out.fisher[0].tolist(), out.basis[0].T.tolist()
        return Solution((s[0], s[1], s[2]), int(out.used[0]), (f[0][0], f[0][1], f[1][1]),
                        float(out.chi2[0]), ((e[0][0], e[0][1], e[0][2]), (e[1][0], e[1][1], e[1][2])),
                        np.flatnonzero(out.outlier[0]).tolist(), float(out.rcond[0]))

    def spread(self, s: Vec, solution: Solution) -> tuple[list[float], Angles]:
        f00, f01, f11 = solution.fisher
        cov = info.covariance(np.array(solution.basis).T, np.array([[f00, f01], [f01, f11]]))
        az, el, az_sd, el_sd = angles_arrays(np.array(s), cov)
        return cov.reshape(9).tolist(), (float(az), float(el), float(az_sd), float(el_sd))

    def degree_test(self, v1: Sequence[float], v2: Sequence[float], measured: Measured,
                    solution: Solution) -> tuple[float, int]:
        st = self._s
        n = len(measured.weight)
        used = np.array(measured.weight) > 0.0
        used[[k for k in solution.rejected if k < n]] = False
        f00, f01, f11 = solution.fisher
        chi2, dof = degree_chi2_arrays(
            np.array([measured.degree]), sm.degree_variance(np.array([v1]), np.array([v2]), st.unit_angle,
                                                            st.noise), used[None], st.rows[:, 2],
            np.array([solution.direction]), np.array(solution.basis).T[None],
            np.array([[[f00, f01], [f01, f11]]]))
        return float(chi2[0]), int(dof[0])


# ----------------------------------------------------------------- the fast path
class FastKernel:
    """`CycleKernel` on polsun_core.fast_cycle (plain floats)."""

    def __init__(self, settings: KernelSettings) -> None:
        rows = settings.rows
        self._a: list[Vec] = [(r[0], r[1], r[2]) for r in rows[:, 0].tolist()]
        self._b: list[Vec] = [(r[0], r[1], r[2]) for r in rows[:, 1].tolist()]
        self._geometry = [tuple(r) for r in rows.reshape(-1, 9).tolist()]
        """a + b + z of each sensor, the head of its fast_cycle.Measurement."""
        # cos/sin 2alpha from numpy, so that both kernels start from the same bits.
        self._sensors = list(zip(np.cos(2.0 * settings.unit_angle).tolist(),
                                 np.sin(2.0 * settings.unit_angle).tolist(), settings.noise.tolist()))
        self._solver = settings.solver
        self._min_degree = settings.min_degree
        self._chi2 = settings.chi2

    def measure(self, v1: Sequence[float], v2: Sequence[float], status: Sequence[int]) -> Measured:
        return Measured(*fc.measure_cycle(v1, v2, status, self._sensors, self._a, self._b, self._min_degree))

    def solve(self, measured: Measured, window: Sequence[Epoch],
              reweighting: Reweighting | None = None) -> Solution:
        meas: list[fc.Measurement] = [(*g, p, wi) for g, p, wi in
                                      zip(self._geometry, measured.phi, measured.weight)]
        u = measured.e_vector
        if window:
            u = list(u)
            for e in window:
                meas += fc.pack(e.a, e.b, e.z, e.phi, e.weight)
                u += [fc.e_vector(ai, bi, p) for ai, bi, p in zip(e.a, e.b, e.phi)]
        kept_out: list[int] = []
        if reweighting is not None:
            meas = fc.model_error_weights(meas, *reweighting)
            kept_out = [k for k in reweighting.rejected if meas[k][10] == 0.0]
        s, used, f, chi2, basis, rejected = fc.solve_outliers(self._solver, meas, u,
                                                              self._chi2.floats(len(meas) + 1))
        rejected = kept_out + rejected
        return Solution(s, len(used), f, chi2, basis, rejected, fc.reciprocal_condition(*f))

    def spread(self, s: Vec, solution: Solution) -> tuple[list[float], Angles]:
        cov = fc.covariance(solution.basis, solution.fisher)
        return cov, fc.azimuth_elevation(s, cov)

    def degree_test(self, v1: Sequence[float], v2: Sequence[float], measured: Measured,
                    solution: Solution) -> tuple[float, int]:
        rejected = solution.rejected
        used = [k for k, wk in enumerate(measured.weight) if wk > 0.0 and k not in rejected]
        return fc.degree_chi2([(v1[k], v2[k], measured.degree[k], self._sensors[k], self._geometry[k][6:9])
                               for k in used], solution.direction, solution.basis, solution.fisher)
