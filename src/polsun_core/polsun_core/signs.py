"""The sun's sign from the probability of a wrong sign (E-vectors fix the sun only up to ±).

The two candidates ±ŝ differ only in their elevation e = asin(ŝ·zenith) against the prior's
horizon. With the sun's elevation error Gaussian of 1σ σ_e (the estimate's own covariance):

* hemisphere prior (the sun is above the prior's horizon): the likelihood of +ŝ against −ŝ is
  Φ(e/σ_e) / Φ(−e/σ_e), so the upper candidate is wrong with probability Φ(−|e|/σ_e);
* ephemeris elevation e_ref ± σ_ref (known site, time and head tilt): ln LR = 2 e e_ref /
  (σ_e² + σ_ref²), far stronger than the prior at a low sun;
* continuity: the sign chain of earlier estimates carries its own log-odds, combined with
  each cycle's evidence, so a chain that started wrong is dropped once the evidence turns
  against it (it passes through AMBIGUOUS, never OK with the other sign at once).

Log-odds are those of "+ŝ is the sun" (positive: keep ŝ, negative: flip it).
"""
from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

MAX_LOG_ODDS = 30.0
"""Cap of a chain's log-odds (a wrong-sign probability of ~1e-13): a chain however long can
be overturned by a few cycles of strong evidence against it."""


_SQRT_HALF = math.sqrt(0.5)


def _log_lower_tail(x: float) -> float:
    """log Φ(x) for x ≤ −20, where erfc underflows (asymptotic series, exact to ~1e-8)."""
    return -0.5 * x * x - math.log(-x) - 0.5 * math.log(2.0 * math.pi) + math.log1p(-1.0 / (x * x))


def elevation_and_stddev(s: np.ndarray, cov: np.ndarray, zenith: np.ndarray) -> tuple[float, float]:
    """Elevation asin(s·z) (rad) of unit s against unit `zenith` and its first-order 1σ from the
    3×3 covariance `cov` of s."""
    z = np.asarray(zenith, dtype=float)
    return elevation_from(float(s @ z), float(z @ cov @ z))


def tangent_elevation_and_stddev(s: Sequence[float], basis: tuple[Sequence[float], Sequence[float]],
                                 fisher: tuple[float, float, float], zenith: Sequence[float]
                                 ) -> tuple[float, float]:
    """`elevation_and_stddev` with the covariance E F⁻¹ Eᵀ given by its tangent basis E = (e0, e1)
    and the 2×2 Fisher information F = (f00, f01, f11), in plain floats (the estimator's fast
    path): var(s·z) = gᵀ F⁻¹ g with g = Eᵀ z."""
    z0, z1, z2 = zenith
    (a0, a1, a2), (b0, b1, b2) = basis
    g0 = a0 * z0 + a1 * z1 + a2 * z2
    g1 = b0 * z0 + b1 * z1 + b2 * z2
    f00, f01, f11 = fisher
    det = f00 * f11 - f01 * f01
    var = (f11 * g0 * g0 - 2.0 * f01 * g0 * g1 + f00 * g1 * g1) / det if det > 0.0 else math.inf
    return elevation_from(s[0] * z0 + s[1] * z1 + s[2] * z2, var)


def elevation_from(dot: float, var: float) -> tuple[float, float]:
    """asin(dot) and the 1σ of the elevation from var(dot) (first order: d asin = d dot / cos)."""
    if dot > 1.0:
        dot = 1.0
    elif dot < -1.0:
        dot = -1.0
    if var > 0.0:
        cos2 = 1.0 - dot * dot
        return math.asin(dot), math.sqrt(var / cos2) if cos2 > 0.0 else math.inf
    # 0 (or rounding below it): an exact elevation, whatever cos is; NaN: no evidence.
    return math.asin(dot), 0.0 if var <= 0.0 else math.nan


def prior_log_odds(elevation: float, stddev: float) -> float:
    """Log-odds of +ŝ under the hemisphere prior: log Φ(e/σ) − log Φ(−e/σ)."""
    if not stddev > 0.0 or not math.isfinite(stddev):
        return 0.0 if not math.isfinite(stddev) else math.copysign(MAX_LOG_ODDS, elevation)
    t = elevation / stddev
    a = abs(t)
    if a < 20.0:
        # One tail q = Φ(−|t|) gives both terms (this runs once a cycle in the fast path).
        q = 0.5 * math.erfc(a * _SQRT_HALF)
        return math.copysign(math.log1p(-q) - math.log(q), t)
    return math.copysign(-_log_lower_tail(-a), t)  # log Φ(|t|) = log1p(−q) rounds to 0 here


def decisive_ratio(log_odds: float) -> float:
    """The smallest elevation / 1σ whose `prior_log_odds` is at least `log_odds` (> 0), with a
    relative margin of 1e-6 for rounding (bisection; the log-odds grow with the ratio)."""
    low, high = 0.0, 1.0
    while prior_log_odds(high, 1.0) < log_odds:
        low, high = high, 2.0 * high
    for _ in range(100):
        mid = 0.5 * (low + high)
        low, high = (mid, high) if prior_log_odds(mid, 1.0) < log_odds else (low, mid)
    return high * (1.0 + 1e-6)


def ephemeris_log_odds(elevation: float, stddev: float, reference: float, reference_stddev: float
                       ) -> float:
    """Log-odds of +ŝ given the ephemeris elevation `reference` ± `reference_stddev` (rad)."""
    var = stddev * stddev + reference_stddev * reference_stddev
    if not var > 0.0 or not math.isfinite(var):
        return 0.0
    return 2.0 * elevation * reference / var


def decisive_run(chain: SignChain, signed: np.ndarray, ratio: np.ndarray, decisive: float,
                 previous: np.ndarray | None = None) -> bool:
    """`SignChain.decide` over consecutive candidates (K, 3) in one step, where it is trivial:
    each candidate on its prior's side (`signed`) with its elevation over its 1σ (`ratio`, NaN
    where unknown) at least `decisive` (`decisive_ratio` of a full chain plus the threshold:
    the prior evidence outweighs a full chain against it) and none contradicted by continuity
    with the direction before it (`previous` (K, 3) in its frame; default the chain's last,
    then each candidate's predecessor). Then `decide` would keep every prior side as good and
    leave the chain full at the last candidate: so done, and True; else nothing changes, False.
    """
    if previous is None:
        previous = np.empty_like(signed)
        previous[0] = math.nan if chain.last is None else chain.last
        previous[1:] = signed[:-1]
    contradicted = np.einsum("ij,ij->i", signed, previous) <= -chain.cos_continuity  # NaN: False
    if not (np.all(np.abs(ratio) >= decisive) and not np.any(contradicted)):
        return False
    last = signed[-1].tolist()
    chain.last, chain.log_odds = (last[0], last[1], last[2]), MAX_LOG_ODDS
    return True


def wrong_sign_probability(log_odds: float) -> float:
    """Probability that the sign chosen from `log_odds` is wrong: 1 / (1 + e^|L|)."""
    return 1.0 / (1.0 + math.exp(min(abs(log_odds), 700.0)))


class SignChain:
    """The sign decision of consecutive cycles with continuity.

    `decide` takes a cycle's candidate ŝ (either sign) and its evidence log-odds (prior or
    ephemeris); if the last good estimate is within the continuity angle of ±ŝ, the chain's
    log-odds add to the evidence (tempered by `evidence_weight`, so that the epochs a window
    shares with the last cycle are not counted again). The sign follows the total; the cycle
    is good only if the wrong-sign probability is at most `max_error_probability`. A
    continued chain takes the total, good or not, so a chain the evidence contradicts loses
    its hold cycle by cycle (and is AMBIGUOUS while it does).
    """

    def __init__(self, max_error_probability: float, cos_continuity: float) -> None:
        if not 0.0 < max_error_probability < 0.5:
            raise ValueError("max_sign_error_probability: must be in (0, 0.5), got "
                             f"{max_error_probability}")
        self.max_error_probability = max_error_probability
        self.cos_continuity = cos_continuity
        self.last: tuple[float, float, float] | None = None
        """The chain's last direction (signed), plain floats."""
        self.log_odds = 0.0

    def reset(self) -> None:
        self.last = None
        self.log_odds = 0.0

    def continues_full(self, s: Sequence[float], side: float) -> bool:
        """True, and the chain moved on to side·s, when the chain is at MAX_LOG_ODDS and continues
        to s on `side` (±1, the sign of this cycle's evidence for +s): `decide` would then give
        that sign, good, and keep the chain full whatever the evidence's size, so the caller
        may skip computing it (the estimator's fast path does)."""
        last = self.last
        if last is None or self.log_odds < MAX_LOG_ODDS:
            return False
        if side * (s[0] * last[0] + s[1] * last[1] + s[2] * last[2]) >= self.cos_continuity:
            self.last = (side * s[0], side * s[1], side * s[2])
            return True
        return False

    def decide(self, s: Sequence[float], evidence: float, reference: Sequence[float] | None = None,
               evidence_weight: float = 1.0) -> tuple[float, float, bool]:
        """(sign, wrong-sign probability, good) for candidate s; `reference` overrides the
        chain's last good direction (e.g. rotated into the current head frame)."""
        last = self.last if reference is None else reference
        total = evidence_weight * evidence
        # Plain floats: this runs in the estimator's fast path (numpy rows index the same way).
        dot = math.nan if last is None else s[0] * last[0] + s[1] * last[1] + s[2] * last[2]
        continued = abs(dot) >= self.cos_continuity
        if continued:
            total += math.copysign(self.log_odds, dot)
        sign = -1.0 if total < 0.0 else 1.0
        p_wrong = wrong_sign_probability(total)
        good = p_wrong <= self.max_error_probability
        if good or continued or last is None:
            # Sequential Bayes: the chain now holds the combined odds, also when they fell
            # below the threshold or turned against its old sign (it then has to be rebuilt
            # by evidence before the next good cycle); without a chain, weak evidence starts
            # one, so that weak cycles add up.
            self.last = (sign * s[0], sign * s[1], sign * s[2])
            self.log_odds = min(abs(total), MAX_LOG_ODDS)
        return sign, p_wrong, good

    def decide_at(self, s: Sequence[float], basis: tuple[Sequence[float], Sequence[float]],
                  fisher: tuple[float, float, float], up: Sequence[float], reference: float | None,
                  reference_stddev: float, evidence_weight: float = 1.0) -> tuple[float, bool]:
        """(sign, ambiguous) of candidate s whose covariance is E F⁻¹ Eᵀ (tangent basis E, 2×2
        F = (f00, f01, f11)): the evidence is its elevation against its own 1σ above `up`, the
        hemisphere prior's horizon (`reference` None), or with the ephemeris sun's elevation
        `reference` ± `reference_stddev` above the true horizon (`up` the local vertical)."""
        side = s[0] * up[0] + s[1] * up[1] + s[2] * up[2]
        side = -1.0 if (side if reference is None else side * reference) < 0.0 else 1.0
        if self.continues_full(s, side):
            return side, False
        elevation, stddev = tangent_elevation_and_stddev(s, basis, fisher, up)
        evidence = (prior_log_odds(elevation, stddev) if reference is None else
                    ephemeris_log_odds(elevation, stddev, reference, reference_stddev))
        sign, _, good = self.decide(s, evidence, evidence_weight=evidence_weight)
        return sign, not good
