"""The sun's sign from the probability of a wrong sign (polsun_core.signs)."""
from __future__ import annotations

import math

import numpy as np
import pytest

from polsun_core import information as info
from polsun_core.signs import (
    MAX_LOG_ODDS,
    SignChain,
    elevation_and_stddev,
    ephemeris_log_odds,
    prior_log_odds,
    wrong_sign_probability,
)


def _phi(x):
    return 0.5 * math.erfc(-x / math.sqrt(2.0))


@pytest.mark.parametrize("t", [-8.0, -3.0, -0.5, 0.0, 0.7, 2.5, 6.0])
def test_prior_log_odds_is_the_truncated_normal_ratio_and_its_wrong_sign_probability_is_phi(t):
    assert prior_log_odds(t, 1.0) == pytest.approx(math.log(_phi(t) / _phi(-t)), rel=1e-12, abs=1e-12)
    assert wrong_sign_probability(prior_log_odds(t, 1.0)) == pytest.approx(_phi(-abs(t)), rel=1e-9)
    assert prior_log_odds(-t, 1.0) == pytest.approx(-prior_log_odds(t, 1.0), abs=1e-12)


def test_prior_log_odds_far_in_the_tail_is_continuous_and_finite():
    below, above = prior_log_odds(19.999, 1.0), prior_log_odds(20.001, 1.0)
    assert above > below and above - below < 0.1
    assert math.isfinite(prior_log_odds(1e3, 1.0)) and prior_log_odds(1e3, 1.0) > 1e5


def test_ephemeris_evidence_is_the_gaussian_likelihood_ratio():
    e, sd, ref, sd_ref = 0.04, 0.02, 0.045, 0.001
    var = sd * sd + sd_ref * sd_ref
    ratio = math.exp(-((ref - e) ** 2) / (2 * var)) / math.exp(-((ref + e) ** 2) / (2 * var))
    assert ephemeris_log_odds(e, sd, ref, sd_ref) == pytest.approx(math.log(ratio), rel=1e-12)


def test_elevation_stddev_matches_monte_carlo():
    rng = np.random.default_rng(1)
    s = np.array([0.6, 0.5, 0.3])
    s /= np.linalg.norm(s)
    basis = info.tangent_basis(s)
    c_t = np.array([[4e-4, 1e-4], [1e-4, 1e-4]])
    cov = basis @ c_t @ basis.T
    elevation, sd = elevation_and_stddev(s, cov, np.array([0.0, 0.0, 1.0]))
    draws = s + rng.multivariate_normal([0.0, 0.0], c_t, 200000) @ basis.T
    draws /= np.linalg.norm(draws, axis=1, keepdims=True)
    assert elevation == pytest.approx(math.asin(s[2]), abs=1e-15)
    assert sd == pytest.approx(np.std(np.arcsin(draws[:, 2])), rel=0.01)


def test_without_a_chain_the_prior_decides_at_the_configured_probability():
    chain = SignChain(1e-3, math.cos(math.radians(30.0)))
    s = np.array([1.0, 0.0, 0.0])
    for t, good in ((3.2, True), (3.0, False), (-3.2, True)):
        chain.reset()
        sign, p_wrong, ok = chain.decide(s, prior_log_odds(t, 1.0))
        assert ok is good and sign == math.copysign(1.0, t)
        assert p_wrong == pytest.approx(_phi(-abs(t)), rel=1e-9)


def test_a_wrong_chain_is_dropped_once_the_evidence_turns_and_never_flips_straight_to_good():
    # A sun 2.5σ above the horizon, a chain holding the wrong sign at full odds.
    rng = np.random.default_rng(2)
    truth = np.array([math.cos(0.04), 0.0, math.sin(0.04)])
    chain = SignChain(1e-3, math.cos(math.radians(30.0)))
    chain.last, chain.log_odds = -truth, MAX_LOG_ODDS
    history = []
    for _ in range(40):
        candidate = truth * (1.0 if rng.random() < 0.5 else -1.0)  # the solver's sign is arbitrary
        elevation = math.asin(candidate[2]) + rng.normal(0.0, 0.016) * np.sign(candidate[2])
        sign, _, good = chain.decide(candidate, prior_log_odds(elevation, 0.016))
        history.append((float(sign * candidate @ truth) > 0.0, good))
    right = [r for r, _ in history]
    first_right = right.index(True)
    assert first_right < 15  # evidence of ~5 per cycle against 30
    assert all(right[first_right:])  # once dropped, the wrong sign does not come back
    assert not history[first_right][1]  # the turn itself is not a good estimate
    assert all(good for _, good in history[first_right + 3:])
