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

import numpy as np

MAX_LOG_ODDS = 30.0
"""Cap of a chain's log-odds (a wrong-sign probability of ~1e-13): a chain however long can
be overturned by a few cycles of strong evidence against it."""


def _log_ndtr(x: float) -> float:
    """log Φ(x), accurate in the far lower tail (asymptotic series) and near 0."""
    if x > -20.0:
        return math.log(0.5 * math.erfc(-x / math.sqrt(2.0)))
    return -0.5 * x * x - math.log(-x) - 0.5 * math.log(2.0 * math.pi) + math.log1p(-1.0 / (x * x))


def elevation_and_stddev(s: np.ndarray, cov: np.ndarray, zenith: np.ndarray) -> tuple[float, float]:
    """Elevation asin(s·z) (rad) of unit s against unit `zenith` and its first-order 1σ from the
    3×3 covariance `cov` of s."""
    z = np.asarray(zenith, dtype=float)
    dot = float(np.clip(s @ z, -1.0, 1.0))
    var = float(z @ cov @ z)
    cos_e = math.sqrt(max(1.0 - dot * dot, 1e-300))
    return math.asin(dot), math.sqrt(max(var, 0.0)) / cos_e


def prior_log_odds(elevation: float, stddev: float) -> float:
    """Log-odds of +ŝ under the hemisphere prior: log Φ(e/σ) − log Φ(−e/σ)."""
    if not stddev > 0.0 or not math.isfinite(stddev):
        return 0.0 if not math.isfinite(stddev) else math.copysign(MAX_LOG_ODDS, elevation)
    t = elevation / stddev
    return _log_ndtr(t) - _log_ndtr(-t)


def ephemeris_log_odds(elevation: float, stddev: float, reference: float, reference_stddev: float
                       ) -> float:
    """Log-odds of +ŝ given the ephemeris elevation `reference` ± `reference_stddev` (rad)."""
    var = stddev * stddev + reference_stddev * reference_stddev
    if not var > 0.0 or not math.isfinite(var):
        return 0.0
    return 2.0 * elevation * reference / var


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
        self.last: np.ndarray | None = None
        self.log_odds = 0.0

    def reset(self) -> None:
        self.last = None
        self.log_odds = 0.0

    def decide(self, s: np.ndarray, evidence: float, reference: np.ndarray | None = None,
               evidence_weight: float = 1.0) -> tuple[float, float, bool]:
        """(sign, wrong-sign probability, good) for candidate s; `reference` overrides the
        chain's last good direction (e.g. rotated into the current head frame)."""
        last = self.last if reference is None else reference
        total = evidence_weight * evidence
        dot = math.nan if last is None else float(s @ last)
        continued = abs(dot) >= self.cos_continuity
        if continued:
            total += math.copysign(self.log_odds, dot)
        sign = -1.0 if total < 0.0 else 1.0
        p_wrong = wrong_sign_probability(total)
        good = p_wrong <= self.max_error_probability
        if good or continued:
            # Sequential Bayes: the chain now holds the combined odds, also when they fell
            # below the threshold or turned against its old sign (it then has to be rebuilt
            # by evidence before the next good cycle).
            self.last = sign * np.asarray(s, dtype=float)
            self.log_odds = min(abs(total), MAX_LOG_ODDS)
        return sign, p_wrong, good
