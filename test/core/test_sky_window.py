"""The sky fit's window (polsun_core.sky_window): the neutral-point tracker on a cycle model
whose information changes with q, as δ's does where the Babinet point nears a sensor."""
from __future__ import annotations

import math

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
        window.advance([(1.0, 1.0, _slope(at) ** 2, score, at, 0.0)])
    count = (1.0 - window.forget ** cycles) / (1.0 - window.forget)
    stddev = 1.0 / math.sqrt(count * _slope(truth) ** 2)
    assert abs(window.estimate - truth) < 0.5 * stddev
    assert abs(window.information / (count * _slope(window.estimate) ** 2) - 1.0) < 0.05
