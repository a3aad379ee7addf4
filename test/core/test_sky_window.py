"""The sky fit's window (polsun_core.sky_window): the neutral-point tracker on a cycle model
whose information changes with q, as δ's does where the Babinet point nears a sensor."""
from __future__ import annotations

import math

import numpy as np

from polsun_core.sky_window import NuisanceWindow, clamped_square_error

SCALE = 0.05
"""rad²: φ's response to q = δ² falls by e over this, so its information by e² (the config head's
at a 55° sun falls tenfold between δ = 20° and 28°)."""


def _response(q: float) -> float:
    return -40.0 * math.exp(-q / SCALE)


def _slope(q: float) -> float:
    return 40.0 / SCALE * math.exp(-q / SCALE)


def test_the_window_holds_the_information_at_its_q_and_reaches_the_likelihoods_maximum():
    # Noise-free cycles of q = 0.25 rad² (δ 28.6°) from the configured 20°, each linearised at
    # the window's q as the fit does: the exact maximum is the truth, and the window's
    # information must be its count of cycles times one cycle's information there, not that of
    # the q the early cycles were linearised at (~10× more: q then stops short).
    truth, cycles = 0.25, 200
    window = NuisanceWindow(1.0 - 1.0 / cycles, 20.0)
    for _ in range(cycles):
        at = window.square
        score = _slope(at) * (_response(truth) - _response(at))
        window.advance([(1.0, 1.0, _slope(at) ** 2, score, at, 0.0)])
    count = (1.0 - window.forget ** cycles) / (1.0 - window.forget)
    stddev = 1.0 / math.sqrt(count * _slope(truth) ** 2)
    assert abs(window.estimate - truth) < 0.5 * stddev
    assert abs(window.information / (count * _slope(window.estimate) ** 2) - 1.0) < 0.05


def test_a_pass_over_cycles_is_the_cycle_by_cycle_window_and_its_errors_the_scalar_ones():
    # Oracle: the window taking the cycles one at a time (and None where a cycle holds too
    # little), and clamped_square_error of each state; cycles that pull q from the configured
    # 20° through 0 and back, with shared errors, so that every branch of the error is met.
    rng = np.random.default_rng(4)
    cycles = [None if k % 17 == 5 else
              (float(rng.chisquare(4)), 4.0, float(rng.uniform(0.0, 3e3)) if k % 11 else math.nan,
               float(rng.normal(-80.0 if k < 60 else 40.0, 20.0)),
               float(rng.uniform(0.0, 0.05 if k < 60 else 0.2)),
               float(rng.uniform(0.0, 2.0)))
              for k in range(150)]
    batch, one = NuisanceWindow(0.98, 20.0), NuisanceWindow(0.98, 20.0)
    taken = batch.advance(cycles, 1)
    for k, cycle in enumerate(cycles):
        assert taken.begin[k] == one.square
        assert math.isclose(taken.begin_variance[k], one.square_stddev ** 2, rel_tol=1e-12)
        assert taken.inflation[k] == one.inflation
        step = one.advance([cycle])
        assert (taken.estimate[k], taken.total[k]) == (one.estimate, one.total_information)
        total, shared = taken.total[k], taken.shared[k]
        assert taken.error(k) == clamped_square_error(one.estimate, (total + shared**2) / total**2)
        assert step.error(0) == taken.error(k)
    errors = taken.errors()
    assert np.array_equal(errors, [taken.error(k) for k in range(len(cycles))])
    near = np.array(taken.estimate) < 10.0 * np.sqrt(errors)
    assert near.sum() > 10 and (~near).sum() > 10 and np.min(taken.estimate) < 0.0  # every branch
