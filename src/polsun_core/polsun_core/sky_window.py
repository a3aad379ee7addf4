"""The sky fit's slowly varying nuisances over a window (polsun_core.sky_fit): the covariance
inflation's χ² and dof sums and the Berry neutral-point distance δ with its information, in
plain floats, taken cycle by cycle by every path of the fit (sky_fit.SkyFit's array code, its
batch and polsun_core.fast_sky).

Exponential forgetting with the factor 1 − 1/window; δ by recursive Gauss-Newton with the sun
marginalised, from the configured δ.

Why q = δ² is what is fitted: φ is even in δ (sky.berry_angles), so dφ/dδ vanishes at δ = 0
and a fit of δ that reached 0 (a single-scattering sky, or noise) could never leave it; dφ/dq
does not vanish there. On a single-scattering sky q then finds 0 as fast as the data say it,
and a real sky's (δ ~ 15–25°) is found from 0 as well. The tracker's q may go below 0, where
the model takes q = 0 (`square`): clamped in the tracker, every step the data take below 0
would be lost and every one above kept, a ratchet that left q 1σ above 0 on average on a
single-scattering sky.

The prior is what keeps the first cycles, when the data say little, from throwing q (and with
it the sun) about: information NEUTRAL_POINT_PRIOR_INFORMATION that the window never forgets,
added to the window's in each step. It damps the steps but does not pull q towards the
configured value, so the estimate ends where the data put it, 0 included.

The window's information is its count of cycles (forgetting as the sums do) times the mean
information per cycle of the last few (NEUTRAL_POINT_INFORMATION_CYCLES), not the sum of each
cycle's information where it was linearised: q's information per cycle can change tenfold
within its own 1σ (sun at 55° on the config head: ~100 rad⁻⁴ at δ = 20°, ~9 at 28°, as the
Babinet point nears the zenith sensor, whose φ does not depend on δ, and δ's effect becomes a
sun shift), so the early cycles, linearised at the configured δ, would claim the information
of where q was, not of where it is: steps too short, q stuck short of the likelihood's maximum,
its 1σ too small and the sun's covariance with it.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

NEUTRAL_POINT_RANGE_DEG = (0.0, 45.0)
"""Fitted δ is kept within this range (observed values are 15–25°; 0 is single scattering)."""

NEUTRAL_POINT_PRIOR_STDDEV = 0.1
"""rad², 1σ of q = δ² before any cycle: the configured 20° ± 10° at 1σ, 0 within 1.2σ. A cycle
of the config head at 2 mV holds ~2000 rad⁻⁴ of q (100 of this prior), three sensors ~50: the
prior damps the steps of the first cycles of a small head, and weighs nothing after a few."""

NEUTRAL_POINT_PRIOR_INFORMATION = NEUTRAL_POINT_PRIOR_STDDEV ** -2
"""rad⁻⁴ of q as the fit's prior."""

NEUTRAL_POINT_INFORMATION_CYCLES = 5
"""Effective cycles of the mean information per cycle that, times the window's count of cycles,
is the window's information: short, so that it is the information at about the current q."""

_SQUARE_RANGE = (math.radians(NEUTRAL_POINT_RANGE_DEG[0]) ** 2, math.radians(NEUTRAL_POINT_RANGE_DEG[1]) ** 2)
"""q = δ² (rad²) of NEUTRAL_POINT_RANGE_DEG."""


def clamped_square_error(estimate: float, variance: float) -> float:
    """E[(q − max(e, 0))²] for q ~ N(e, variance) restricted to q ≥ 0: the mean square error of
    the q = δ² the model takes, whose estimate is e, given that q cannot be below 0. variance
    where e is well above 0; where e is at 0 or below, the data hold q near 0 and what the
    model takes errs less (a single-scattering sky: half of variance on average)."""
    sd = math.sqrt(variance)
    a = -estimate / sd
    if a > 30.0:  # erfc underflows beyond ~38: the truncated normal's asymptotic moments
        inv = 1.0 / (a * a)
        return variance * inv * (2.0 - inv * (10.0 - 74.0 * inv))
    tail = 0.5 * math.erfc(a / math.sqrt(2.0))  # P(N(e, variance) >= 0)
    mills = math.exp(-0.5 * a * a) / math.sqrt(2.0 * math.pi) / tail
    mean = estimate + sd * mills
    spread = variance * (1.0 + a * mills - mills * mills)
    return spread + (mean - max(estimate, 0.0)) ** 2


CLAMP_FREE_STDDEVS = 10.0
"""Beyond this many of its 1σ above 0, the truncated normal's correction in
`clamped_square_error` (∝ exp(−50)) vanishes in double precision: the error is the variance."""


Terms = tuple[float, float, float, float, float, float]
"""A cycle as the window takes it: χ², dof, q's information and score, the q (rad²) it was
fitted at, and the 1σ of the score that errors the sensors share (a calibration's) give it."""


class NuisanceWindow:
    """The window's trackers of the module docstring (λ's χ² and dof sums, q = δ² and its
    information), in plain floats, shared by every path of the fit."""

    __slots__ = ("chi2_sum", "count", "dof_sum", "estimate", "forget", "information", "recent_count",
                 "recent_gain", "shared")

    def __init__(self, forget: float, delta_deg: float) -> None:
        self.forget = forget
        self.estimate = math.radians(delta_deg) ** 2
        """The tracker's q = δ² (rad²), which may be below 0."""
        self.information = 0.0
        """rad⁻⁴ of q from the window (the prior's apart): its count Σ λᵏ times the recent cycles'
        mean information g (module docstring), Σ λᵏ g_k where g is steady. Its inverse
        is q's variance for a q that drifts as the forgetting allows (for a steady one, about
        half of that): what the estimates take."""
        self.count = 0.0
        """Σ λᵏ over the cycles that held q's information."""
        self.recent_gain = 0.0
        self.recent_count = 0.0
        """Σ μᵏ g_k and Σ μᵏ, μ = 1 − 1/NEUTRAL_POINT_INFORMATION_CYCLES: the recent cycles' mean
        information."""
        self.shared = 0.0
        """Σ λᵏ σ_k of the scores' 1σ σ_k from errors the sensors share: those do not average out
        over the cycles, so they add up as fully correlated, and their share of q's variance is
        (shared / total information)²."""
        self.chi2_sum = 0.0
        self.dof_sum = 0.0

    def copy(self) -> NuisanceWindow:
        other = NuisanceWindow(self.forget, 0.0)
        other.estimate, other.information, other.shared = self.estimate, self.information, self.shared
        other.chi2_sum, other.dof_sum = self.chi2_sum, self.dof_sum
        other.count, other.recent_gain, other.recent_count = self.count, self.recent_gain, self.recent_count
        return other

    @property
    def square(self) -> float:
        """q = δ² (rad²) as the model takes it: the estimate, 0 where that is below."""
        return max(self.estimate, 0.0)

    @property
    def delta(self) -> float:
        """δ (deg)."""
        return math.degrees(math.sqrt(self.square))

    @property
    def delta_rad(self) -> float:
        return math.sqrt(self.square)

    @property
    def inflation(self) -> float:
        return _inflation(self.chi2_sum, self.dof_sum)

    @property
    def total_information(self) -> float:
        """rad⁻⁴ of q: the prior's and the window's."""
        return NEUTRAL_POINT_PRIOR_INFORMATION + self.information

    @property
    def square_stddev(self) -> float:
        """q's 1σ (rad²), the noise's inflated as the covariance is, and the shared errors'."""
        total = self.total_information
        return math.sqrt(self.inflation / total + (self.shared / total) ** 2)

    @property
    def delta_stddev_deg(self) -> float:
        """δ's 1σ: half the width of √q over q ± q's 1σ (√0 below 0), which is q's 1σ / 2δ for
        a δ well determined and stays finite at δ = 0."""
        q, sd = self.estimate, self.square_stddev
        return math.degrees(0.5 * (math.sqrt(max(q + sd, 0.0)) - math.sqrt(max(q - sd, 0.0))))

    def advance(self, cycles: Sequence[Terms | None], block: int = 0) -> Advanced:
        """Take the cycles in order (None: fewer than 3 measurements, nothing to take). Each adds
        its χ² and dof and, with δ fitted (else its information is NaN), q's information and
        score with the sun marginalised, at the q it was fitted at: the score at the current q
        is that one linearised, and a Gauss-Newton step moves q, kept within ± the square of
        NEUTRAL_POINT_RANGE_DEG's end. Returns what `Advanced` lists: with `block`, q and its
        variance before each `block` of cycles."""
        lam, prior = self.forget, NEUTRAL_POINT_PRIOR_INFORMATION
        high = _SQUARE_RANGE[1]
        q, information, shared = self.estimate, self.information, self.shared
        chi2_sum, dof_sum = self.chi2_sum, self.dof_sum
        count, recent_gain, recent_count = self.count, self.recent_gain, self.recent_count
        recent = 1.0 - 1.0 / NEUTRAL_POINT_INFORMATION_CYCLES
        taken = Advanced([], [], [], [], [], [])
        # bound appends and no builtins in the loop: it runs once per cycle and pass of a batch
        begin, begin_variance = taken.begin.append, taken.begin_variance.append
        estimate, total, shares, inflation = (taken.estimate.append, taken.total.append, taken.shared.append,
                                              taken.inflation.append)
        isfinite = math.isfinite
        total_information = prior + information
        for k, cycle in enumerate(cycles):
            inflated = chi2_sum / dof_sum if dof_sum > 0.0 else 1.0  # _inflation
            if not inflated >= 1.0:  # NaN included, as max(1.0, ·)
                inflated = 1.0
            inflation(inflated)
            if block and k % block == 0:
                # square and square_stddev² of the state here
                begin(0.0 if q < 0.0 else q)
                begin_variance(inflated / total_information + (shared / total_information) ** 2)
            if cycle is not None:
                chi2, dof, gain, score, at, wobble = cycle
                chi2_sum = lam * chi2_sum + chi2
                dof_sum = lam * dof_sum + dof
                if gain > 0.0 and isfinite(gain):
                    count = lam * count + 1.0
                    recent_gain = recent * recent_gain + gain
                    recent_count = recent * recent_count + 1.0
                    information = count * recent_gain / recent_count
                    total_information = prior + information
                    shared = lam * shared + wobble
                    q += (score - gain * (q - at)) / total_information
                    q = high if q > high else -high if q < -high else q
            estimate(q)
            total(total_information)
            shares(shared)
        self.estimate, self.information, self.shared = q, information, shared
        self.chi2_sum, self.dof_sum = chi2_sum, dof_sum
        self.count, self.recent_gain, self.recent_count = count, recent_gain, recent_count
        return taken


class Advanced(NamedTuple):
    """What `NuisanceWindow.advance` made of its cycles: q (as the model takes it, `square`) and
    its variance (`square_stddev`²) before each block; after each cycle the tracker's q (the
    model takes 0 where it is below), the total information and the shared errors' sum; the
    inflation before each cycle (a batch's cycles take it as cycle-by-cycle fits do)."""

    begin: list[float]
    begin_variance: list[float]
    estimate: list[float]
    total: list[float]
    shared: list[float]
    inflation: list[float]

    def error(self, k: int) -> float:
        """The mean square error of q after cycle k (`clamped_square_error`, uninflated): asked
        for where a cycle's sun is published, not in every pass over the cycles."""
        total, shared = self.total[k], self.shared[k]
        return clamped_square_error(self.estimate[k], (total + shared * shared) / (total * total))

    def errors(self) -> np.ndarray:
        """`error` of every cycle. Where q lies more than CLAMP_FREE_STDDEVS of its 1σ above 0
        that is its variance to the bit; the others go through `clamped_square_error`."""
        estimate, total, shared = (np.array(v) for v in (self.estimate, self.total, self.shared))
        variance = (total + shared * shared) / (total * total)
        near = np.flatnonzero(~(estimate > CLAMP_FREE_STDDEVS * np.sqrt(variance)))
        variance[near] = [self.error(k) for k in near.tolist()]
        return variance


def _inflation(chi2_sum: float, dof_sum: float) -> float:
    """The covariance's inflation from the window's χ² and dof sums: never below 1."""
    return max(1.0, chi2_sum / dof_sum) if dof_sum > 0.0 else 1.0
