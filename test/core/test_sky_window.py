"""The sky fit's window (polsun_core.sky_window): the neutral-point tracker on a cycle model
whose information changes with q, as δ's does where the Babinet point nears a sensor."""
from __future__ import annotations

import math
import random

from polsun_core.sky_window import NuisanceWindow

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
        window.advance([(1.0, 1.0, _slope(at) ** 2, score, at, 0.0, _slope(at) ** 2)])
    count = (1.0 - window.forget ** cycles) / (1.0 - window.forget)
    stddev = 1.0 / math.sqrt(count * _slope(truth) ** 2)
    assert abs(window.estimate - truth) < 0.5 * stddev
    assert abs(window.information / (count * _slope(window.estimate) ** 2) - 1.0) < 0.05


def test_qs_mean_square_error_covers_the_truth_where_its_information_falls_with_q():
    # Noisy cycles of the model above, q uniform in 0.07–0.27 rad² (δ 15–30°) from the
    # configured 20°: q's information per cycle falls from ~13 to ~0.03 over that range, so a q
    # that noise puts low claims more information than the truth's. With each cycle's least
    # information over q's 1σ the claimed mean square error covers the error made (against the
    # truth); with the information at q alone it does not.
    def mean_z2(least: bool) -> float:
        rng = random.Random(1)
        noise, z2 = 20.0, []
        for _ in range(200):
            truth = rng.uniform(0.07, 0.27)
            window = NuisanceWindow(1.0 - 1.0 / 200, 20.0)
            for _ in range(200):
                at, reach = window.square, window.square_reach
                gain = (_slope(at) / noise) ** 2
                floor = min(_slope(max(at + side * reach, 0.0)) for side in (-1.0, 1.0)) ** 2 / noise**2
                residual = (_response(truth) - _response(at) + rng.gauss(0.0, noise)) / noise
                _, _, _, error, _ = window.advance([(1.0, 1.0, gain, _slope(at) / noise * residual, at, 0.0,
                                                     floor if least else gain)])
                z2.append((window.square - truth) ** 2 / error[0])
        return sum(z2) / len(z2)
    assert 0.3 < mean_z2(True) < 1.1
    assert mean_z2(False) > 1.5
