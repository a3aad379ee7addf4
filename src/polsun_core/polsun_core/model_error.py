"""The single-scattering estimator's check of its own sky model, and its model-error mode.

Why: the default estimator (pipeline.SunEstimator without fit_sky_model) assumes every E-vector
perpendicular to the sun. Under a sky with neutral points (the simulator's Berry sky) or on an
uncalibrated head, its covariance understated the squared error 10- to 170-fold (docs/sky.md).
A single cycle's few residual dof cannot tell; a window of cycles can, by two tests of the
estimator's ordinary (noise-weighted) solutions, each a Birge ratio (χ² per dof) over an
exponentially forgetting window:

- angles: the solution's own χ²; 1 on a single-scattering sky. It misses a model error that
  looks like a shifted sun, which then goes into the estimate, not the residuals: on the Berry
  sky at 2 mV its window ratio went down to 1.09, below its switch-on level;
- degrees: the measured degrees of polarization against k times the single-scattering pattern
  at the solution (kernels.degree_chi2_arrays); the neutral points, multiple scattering and
  channel gain errors all break that pattern. Its window ratio is 0.6–1.5 on a
  single-scattering sky and 15–62 on the Berry sky at 2 mV, 1.1–4.3 at 10 mV, suns at 5–80°
  (bench/sky_accuracy.py --model-error-tests, the 6-sensor head). Its variances are
  first-order (with two sensors its ratio strays to 1.75 at 0.5 mV), so it is held to
  DEGREE_TEST_TOLERANCE.
  A sky changes slowly: it runs, and the switch below is decided, on every
  DEGREE_TEST_EVERY-th cycle (of those with a solution), in `auto` only; the first cycle is
  one of them.

`auto` turns the model error on when either ratio is significantly above its level (the
window's χ² above its 1 − chi2_significance quantile, times the tolerance) and off once
neither is above it at SWITCH_OFF_Z (hysteresis: the mode does not flap near a threshold). It
starts off, and the first cycle takes the degree test: a sky far from single scattering is
caught at once (the Berry sky at 2 mV on the first cycle), one closer to it the later the
smaller its effect on the estimate is against the noise.
`always` and `never` fix the mode. With the seed's own solver (seed_lsq) `auto` is `never`:
both tests assume the χ² minimum and its covariance; the angle test runs with `ml` only.

While it is on, the estimator re-solves each cycle with the sky fit's model-error weights
1 / (σ_φ² + (ε/d)²), d the single-scattering degree at the ordinary solution
(information.model_error_variance), and multiplies the covariance by the Birge ratio of the
re-solved cycles, λ = max(1, Σχ² / Σdof), as the sky fit does. A DEGENERATE cycle is not
re-solved: its geometry, not the sky, is what is wrong with it.

The tests always take the ordinary solutions, whatever the mode: the mode does not feed back
into its own tests, so `estimate` and `estimate_batch` take the same decisions. With a
multi-epoch window consecutive cycles share their older epochs, and each measurement's residual
is in up to K cycles' χ²: each cycle's angle χ² and dof count 1/epochs, so that the window sums
count every measurement about once (counted K times, the ratio's spread is √K times what its dof
claim, and a moving head on a single-scattering sky switched the model error on).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from statistics import NormalDist
from typing import TypeVar

import numpy as np

FloatOrArray = TypeVar("FloatOrArray", float, np.ndarray)

MODEL_ERROR_MODES = ("auto", "always", "never")

DEGREE_TEST_TOLERANCE = 1.25
"""The degree test's level: its residual variances are first-order, and its mean on a
single-scattering sky stays below this for six sensors and for two (test_model_error.py)."""


DEGREE_TEST_EVERY = 8
"""Cycles (of those with a solution) from one degree test, and switch decision, to the next."""

SWITCH_OFF_Z = 1.0
"""The model error goes off once neither ratio is above its level at this standard-normal
quantile (84 %): a sky that fits gets there within a few cycles, while the switch-on quantile
(1 − chi2_significance) keeps a fluctuation from turning it on."""


def chi2_upper_quantile(dof: FloatOrArray, z: float) -> FloatOrArray:
    """Wilson–Hilferty: the χ² quantile at the standard-normal quantile z for (fractional) dof;
    within 1 % of the exact quantile from 10 dof (tested), and the window holds hundreds."""
    c = 2.0 / (9.0 * dof)
    return dof * (1.0 - c + z * c**0.5) ** 3


class _BirgeRatio:
    """Σχ² / Σdof over an exponentially forgetting window."""

    def __init__(self, forget: float) -> None:
        self.forget = forget
        self.chi2 = self.dof = 0.0

    def add(self, chi2: float, dof: float, weight: float = 1.0) -> None:
        if dof >= 1 and math.isfinite(chi2):
            self.chi2 = self.forget * self.chi2 + weight * chi2
            self.dof = self.forget * self.dof + weight * dof

    @property
    def ratio(self) -> float:
        return self.chi2 / self.dof if self.dof > 0.0 else math.nan

    def above(self, level: float, z: float) -> bool:
        """Significantly above `level` (at the standard-normal quantile z)."""
        return self.dof > 0.0 and self.chi2 > level * chi2_upper_quantile(self.dof, z)


FORGETTING_BLOCK = 64
"""Elements summed at once by `forgetting_sums`: the block's largest term, x f^−64 (2^64 x at the
shortest window), stays far from overflow, and the rounding of the sum is relative to its
newest terms, which dominate y."""


def forgetting_sums(x: np.ndarray, forget: float, start: float) -> np.ndarray:
    """y[k] = forget · y[k − 1] + x[k] from y[−1] = start, for every k (1-D).

    Within a block, y[k] = f^(k+1) (y_before + Σ_{j ≤ k} x_j f^−(j+1)): a cumulative sum, the
    blocks chained one after the other. (scipy.signal.lfilter computes the same; importing
    scipy.signal costs every node 1.5 s at start-up.)
    """
    x = np.asarray(x, dtype=float)
    if forget == 0.0:  # a window of one: nothing is remembered
        return x.copy()
    out = np.empty_like(x)
    powers = forget ** np.arange(1, min(FORGETTING_BLOCK, x.size) + 1)
    y = float(start)
    for k in range(0, x.size, FORGETTING_BLOCK):
        block = x[k:k + FORGETTING_BLOCK]
        p = powers[:block.size]
        out[k:k + block.size] = p * (y + np.cumsum(block / p))
        y = float(out[k + block.size - 1])
    return out


def _forgetting_sums(ratio: _BirgeRatio, chi2: np.ndarray, dof: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`ratio.add` over a sequence, from its current sums: the sums after each element."""
    valid = (dof >= 1) & np.isfinite(chi2)
    f = ratio.forget
    return (forgetting_sums(np.where(valid, chi2, 0.0), f, ratio.chi2),
            forgetting_sums(np.where(valid, dof, 0).astype(float), f, ratio.dof))


def _above(chi2: np.ndarray, dof: np.ndarray, level: float, z: float) -> np.ndarray:
    """`_BirgeRatio.above` over arrays of sums."""
    with np.errstate(divide="ignore", invalid="ignore"):
        return (dof > 0.0) & (chi2 > level * chi2_upper_quantile(dof, z))


@dataclass(frozen=True)
class ModelErrorState:
    """The check's state, for /diagnostics."""

    active: bool
    chi2_per_dof: float
    """The angle test's ratio (NaN before any cycle with residual dof)."""
    degree_chi2_per_dof: float
    """The degree test's ratio."""
    covariance_inflation: float
    """λ of the model-error solutions (1 while off)."""


class ModelErrorCheck:
    """See the module docstring; one per estimator, cycles in time order."""

    def __init__(self, mode: str, window_cycles: int, significance: float) -> None:
        if mode not in MODEL_ERROR_MODES:
            raise ValueError(f"model_error: must be one of {list(MODEL_ERROR_MODES)}, got {mode!r}")
        self.mode = mode
        self._forget = 1.0 - 1.0 / window_cycles
        self._z = NormalDist().inv_cdf(1.0 - significance)
        self.reset()

    def reset(self) -> None:
        self._angles = _BirgeRatio(self._forget)
        self._degrees = _BirgeRatio(self._forget ** DEGREE_TEST_EVERY)
        self._inflation = _BirgeRatio(self._forget)
        self._active = self.mode == "always"
        self._cycles = 0

    @property
    def degree_test_due(self) -> bool:
        """Whether the next cycle `observe` takes should carry the degree test."""
        return self.mode == "auto" and self._cycles % DEGREE_TEST_EVERY == 0

    def degree_tests_due(self, count: int) -> np.ndarray:
        """`degree_test_due` of the next `count` cycles: (count,) bool."""
        if self.mode != "auto":
            return np.zeros(count, dtype=bool)
        return (self._cycles + np.arange(count)) % DEGREE_TEST_EVERY == 0

    def observe(self, chi2: float, dof: float, degree_chi2: float, degree_dof: int,
                weight: float = 1.0) -> bool:
        """Take a cycle's ordinary χ² and degree χ² (NaN where not due); whether the model error
        applies to this cycle, decided on the window including it (on the degree test's cycles:
        a sky changes slowly, and the decision costs as much as the rest of this). `weight`:
        the share of the cycle's angle χ² that is its own (1 / epochs of a multi-epoch window,
        whose epochs consecutive cycles share)."""
        self._angles.add(chi2, dof, weight)
        if self.degree_test_due:
            self._degrees.add(degree_chi2, degree_dof)
            z = SWITCH_OFF_Z if self._active else self._z
            self._active = self._angles.above(1.0, z) or self._degrees.above(DEGREE_TEST_TOLERANCE, z)
        self._cycles += 1
        return self._active

    def inflation(self, chi2: float, dof: float, weight: float = 1.0) -> float:
        """Take a model-error solution's χ² (`weight` as in `observe`; `dof` with the χ² that
        shared errors leave); λ = max(1, the window's χ²/dof of those)."""
        self._inflation.add(chi2, dof, weight)
        return self._lambda

    @property
    def _lambda(self) -> float:
        ratio = self._inflation.ratio
        return ratio if ratio > 1.0 else 1.0  # NaN: none yet

    def observe_many(self, chi2: np.ndarray, dof: np.ndarray, degree_chi2: np.ndarray,
                     degree_dof: np.ndarray) -> np.ndarray:
        """`observe` over consecutive cycles: (N,) bool. The window sums by linear filters and
        the tests at every decision vectorised; only the switch's hysteresis goes in order."""
        angles, degrees = self._angles, self._degrees
        chi2_sums, dof_sums = _forgetting_sums(angles, chi2, dof)
        active = np.full(chi2.shape, self._active)
        if self.mode == "auto":
            due = np.flatnonzero(self.degree_tests_due(chi2.size))
            a_chi2, a_dof = chi2_sums[due], dof_sums[due]
            d_chi2, d_dof = _forgetting_sums(degrees, degree_chi2[due], degree_dof[due])
            switch_on = (_above(a_chi2, a_dof, 1.0, self._z)
                         | _above(d_chi2, d_dof, DEGREE_TEST_TOLERANCE, self._z))
            stay_on = (_above(a_chi2, a_dof, 1.0, SWITCH_OFF_Z)
                       | _above(d_chi2, d_dof, DEGREE_TEST_TOLERANCE, SWITCH_OFF_Z))
            state = self._active
            for j, on, stay in zip(due.tolist(), switch_on.tolist(), stay_on.tolist()):
                if (stay if state else on) != state:
                    state = not state
                    active[j:] = state
            self._active = state
            if due.size:
                degrees.chi2, degrees.dof = float(d_chi2[-1]), float(d_dof[-1])
        if chi2.size:
            angles.chi2, angles.dof = float(chi2_sums[-1]), float(dof_sums[-1])
        self._cycles += chi2.size
        return active

    def inflation_many(self, chi2: np.ndarray, dof: np.ndarray) -> np.ndarray:
        """`inflation` over consecutive model-error cycles: (N,)."""
        inflation = self.inflation
        return np.array([inflation(c, k) for c, k in zip(chi2.tolist(), dof.tolist())], dtype=float)

    def state(self) -> ModelErrorState:
        return ModelErrorState(self._active, self._angles.ratio, self._degrees.ratio,
                               self._lambda if self._active else 1.0)
