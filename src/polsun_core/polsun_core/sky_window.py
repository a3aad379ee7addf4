"""The sky fit's slowly varying nuisances over a window (polsun_core.sky_fit): the covariance
inflation's χ² and dof sums and the Berry neutral-point distance δ with its information, in
plain floats, taken cycle by cycle by every path of the fit (sky_fit.SkyFit's array code, its
batch and polsun_core.fast_sky).

Exponential forgetting with the factor 1 − 1/window; δ by recursive Gauss-Newton with the sun
marginalised, from a prior of NEUTRAL_POINT_PRIOR_STDDEV_DEG about the configured δ.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

NEUTRAL_POINT_RANGE_DEG = (0.0, 45.0)
"""Fitted δ is kept within this range (observed values are 15–25°)."""

NEUTRAL_POINT_PRIOR_STDDEV_DEG = 5.0
"""1σ of the configured δ as a prior of the fit (observed skies: 15–25°): it keeps the first
cycles' steps, when the data say little, from throwing δ (and with it the sun) about."""

NEUTRAL_POINT_PRIOR_INFORMATION = math.radians(NEUTRAL_POINT_PRIOR_STDDEV_DEG) ** -2
"""rad⁻² of the configured δ as the fit's prior."""


Terms = tuple[float, float, float, float, float]
"""A cycle as the window takes it: χ², dof, δ's information and score, the δ (rad) it was
fitted at."""


class NuisanceWindow:
    """The window's trackers of the module docstring (λ's χ² and dof sums, δ and its
    information), in plain floats, shared by every path of the fit."""

    __slots__ = ("chi2_sum", "delta", "dof_sum", "forget", "information")

    def __init__(self, forget: float, delta_deg: float, information: float = 0.0, chi2_sum: float = 0.0,
                 dof_sum: float = 0.0) -> None:
        self.forget = forget
        self.delta = float(delta_deg)
        """δ (deg)."""
        self.information = information
        """rad⁻² of δ from the window (the prior's apart)."""
        self.chi2_sum = chi2_sum
        self.dof_sum = dof_sum

    @property
    def inflation(self) -> float:
        return max(1.0, self.chi2_sum / self.dof_sum) if self.dof_sum > 0.0 else 1.0

    @property
    def total_information(self) -> float:
        """rad⁻² of δ: the prior's and the window's."""
        return NEUTRAL_POINT_PRIOR_INFORMATION + self.information

    @property
    def delta_stddev_deg(self) -> float:
        """δ's 1σ, inflated as the covariance is."""
        return math.degrees(math.sqrt(self.inflation / self.total_information))

    def advance(self, cycles: Sequence[Terms | None], block: int = 0) -> list[NuisanceWindow]:
        """Take the cycles in order (None: fewer than 3 measurements, nothing to take); with
        `block`, return the state before each `block` of them. Each adds its χ² and dof and,
        with δ fitted (else its information is NaN), δ's information and score with the sun
        marginalised, at the δ it was fitted at: the score at the current δ is that one
        linearised, and a Gauss-Newton step moves δ."""
        lam, prior = self.forget, NEUTRAL_POINT_PRIOR_INFORMATION
        low, high = NEUTRAL_POINT_RANGE_DEG
        delta, information, chi2_sum, dof_sum = self.delta, self.information, self.chi2_sum, self.dof_sum
        states = []
        for k, cycle in enumerate(cycles):
            if block and k % block == 0:
                states.append(NuisanceWindow(lam, delta, information, chi2_sum, dof_sum))
            if cycle is None:
                continue
            chi2, dof, gain, score, at = cycle
            chi2_sum = lam * chi2_sum + chi2
            dof_sum = lam * dof_sum + dof
            if gain > 0.0 and math.isfinite(gain):
                information = lam * information + gain
                step = math.degrees((score - gain * (math.radians(delta) - at)) / (prior + information))
                delta = min(max(delta + step, low), high)
        self.delta, self.information, self.chi2_sum, self.dof_sum = delta, information, chi2_sum, dof_sum
        return states
