"""The constant time offset between an IMU's stamps and the head's, measured from a drive.

The sun is fixed in the world (it moves 0.004°/s), so with the right offset τ (attitude.py:
head clock − IMU clock) the head's per-cycle sun vectors s_k rotated by the IMU's attitude at
the same instant, v_k(τ) = R_imu(t_k − τ) s_k, stay still in the IMU's world; a wrong one
smears them by |ω × s| |Δτ| as the vehicle turns and shakes. The IMU's world drifts in yaw
(no magnetometer), so v is compared only within short windows, each against its own line
m + ṁ (t − t̄) (a least-squares fit per window, which also takes up the sun's slow motion).
The scatter S(τ) = Σ rᵀ W r, W = R C⁺ Rᵀ (the sun covariance's pseudo-inverse in the IMU world),
is scanned on a grid of offsets, and its minimum refined by Gauss–Newton on τ with
dv/dτ = −R (ω × s). The 1σ is √((S/dof) / Σ Jᵀ W J): the curvature, scaled by the scatter's
χ²/dof so that a covariance off by a factor does not make it so.

`estimate_time_offset` takes arrays as a bag gives them: the estimator's stamps, sun vectors and
covariances (cycles that are not OK left out or NaN) and the IMU's `ImuSamples`.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from polsun_core.attitude import NS, AttitudeConfig
from polsun_core.attitude_arrays import AttitudeTrack, ImuSamples
from polsun_core.validation import invalid


@dataclass(frozen=True)
class TimeOffsetConfig:
    """Settings of the time-offset estimate (seconds); validated on construction."""

    search: float = 0.25
    """Offsets in [−search, search] are scanned."""
    step: float = 0.01
    """The scan's grid: well inside the scatter's basin, a quarter of the fastest motion's
    period (5 Hz: 50 ms)."""
    window: float = 1.0
    """Length of the windows over which the IMU's world is taken as still but for a linear drift."""
    min_cycles: int = 10
    """Windows with fewer usable cycles are left out."""
    max_iterations: int = 20
    tolerance: float = 1e-6

    def __post_init__(self) -> None:
        for name in ("search", "step", "window", "tolerance"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                invalid(name, f"must be positive seconds, got {value}")
        if self.step > self.search:
            invalid("step", f"must be at most search ({self.search}), got {self.step}")
        for name, low in (("min_cycles", 3), ("max_iterations", 1)):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                invalid(name, f"must be an integer >= {low}, got {value!r}")


@dataclass(frozen=True)
class TimeOffsetEstimate:
    """The offset (attitude.py's time_offset: head clock − IMU clock) and how it was found."""

    offset: float
    """s."""
    stddev: float
    """1σ, s."""
    converged: bool
    """Gauss–Newton met the tolerance within the search range."""
    cycles: int
    """Cycles used (usable at every scanned offset, in windows with enough of them)."""
    windows: int
    chi2_per_dof: float
    """The scatter at the offset per degree of freedom (≈ 1 for honest sun covariances)."""
    candidates: np.ndarray
    """The scanned offsets (s)."""
    scatter: np.ndarray
    """S / dof at each scanned offset."""


class _Problem:
    """The usable cycles in their windows, and S, its derivative and curvature at an offset."""

    def __init__(self, track: AttitudeTrack, stamps: np.ndarray, sun: np.ndarray,
                 weight: np.ndarray, window: np.ndarray) -> None:
        self.track, self.stamps, self.sun, self.weight = track, stamps, sun, weight
        # windows are runs of consecutive cycles (stamps ascending): starts for reduceat
        self.starts = np.flatnonzero(np.r_[True, np.diff(window) != 0])
        counts = np.diff(np.r_[self.starts, window.size])
        seconds = (stamps - stamps[self.starts].repeat(counts)) * NS
        self.counts = counts
        mean_t = np.add.reduceat(seconds, self.starts) / counts
        self.centred = seconds - mean_t.repeat(counts)
        spread = np.add.reduceat(self.centred ** 2, self.starts)
        self.spread = np.where(spread > 0.0, spread, 1.0)
        self.dof = 2 * stamps.size - 4 * self.starts.size - 1

    def _detrended(self, x: np.ndarray) -> np.ndarray:
        """x (N, 3) less its least-squares line per window."""
        mean = np.add.reduceat(x, self.starts) / self.counts[:, None]
        slope = np.add.reduceat(self.centred[:, None] * x, self.starts) / self.spread[:, None]
        counts = self.counts
        return x - mean.repeat(counts, axis=0) - self.centred[:, None] * slope.repeat(counts, axis=0)

    def evaluate(self, offset: float) -> tuple[float, float, float]:
        """(S, Σ Jᵀ W r, Σ Jᵀ W J) at the offset."""
        found = self.track.at(self.stamps - round(offset / NS))
        rotation = found.rotation()
        v = np.einsum("kij,kj->ki", rotation, self.sun)
        dv = -np.einsum("kij,kj->ki", rotation, np.cross(found.angular_velocity, self.sun))
        w = rotation @ self.weight @ np.swapaxes(rotation, 1, 2)
        r, j = self._detrended(v), self._detrended(dv)
        wr = np.einsum("kij,kj->ki", w, r)
        return (float(np.sum(r * wr)), float(np.sum(j * wr)),
                float(np.sum(j * np.einsum("kij,kj->ki", w, j))))


def estimate_time_offset(stamps: ArrayLike, sun: ArrayLike, sun_covariance: ArrayLike, imu: ImuSamples,
                         attitude: AttitudeConfig | None = None,
                         config: TimeOffsetConfig | None = None) -> TimeOffsetEstimate:
    """The IMU's time offset from a drive.

    stamps (N,) int ns of the head's cycles, ascending; sun (N, 3) unit sun vectors in the head
    frame and sun_covariance (N, 3, 3) or (N, 9) (rows with NaN are left out); imu: the IMU's
    samples over the same drive; attitude: how they give the head's attitude (mounting, gaps;
    its time_offset is ignored: it is what is measured).
    """
    cfg = config or TimeOffsetConfig()
    t = np.asarray(stamps)
    if t.ndim != 1 or not np.issubdtype(t.dtype, np.integer):
        invalid("stamps", f"expected integer nanoseconds of shape (N,), got {t.dtype} {t.shape}")
    t = t.astype(np.int64)
    n = t.size
    s = np.asarray(sun, dtype=float)
    c = np.asarray(sun_covariance, dtype=float)
    c = c.reshape(n, 3, 3) if c.shape == (n, 9) else c
    if s.shape != (n, 3):
        invalid("sun", f"expected shape ({n}, 3), got {s.shape}")
    if c.shape != (n, 3, 3):
        invalid("sun_covariance", f"expected shape ({n}, 3, 3) or ({n}, 9), got {c.shape}")
    if np.any(np.diff(t) <= 0):
        invalid("stamps", "must be strictly ascending")
    track = AttitudeTrack(imu, dataclasses.replace(attitude or AttitudeConfig(), time_offset=0.0))

    candidates = np.arange(-cfg.search, cfg.search + 0.5 * cfg.step, cfg.step)
    # interpolated at every offset searched: the same cycles make every S comparable
    search_ns = round(cfg.search / NS)
    usable = (np.all(np.isfinite(s), axis=1) & np.all(np.isfinite(c), axis=(1, 2))
              & track.covers(t - search_ns, t + search_ns))
    window = ((t - t[0]) // round(cfg.window / NS)).astype(np.int64)
    per_window = np.bincount(window[usable], minlength=int(window.max()) + 1 if n else 1)
    usable &= per_window[window] >= cfg.min_cycles
    keep = np.flatnonzero(usable)
    if keep.size == 0:
        invalid("stamps", "no cycle has the IMU's attitude over the whole search range in a full window")
    unit = s[keep] / np.linalg.norm(s[keep], axis=1, keepdims=True)
    weight = np.linalg.pinv(c[keep], hermitian=True)
    problem = _Problem(track, t[keep], unit, weight, window[keep])
    dof = max(problem.dof, 1)

    scatter = np.array([problem.evaluate(float(o))[0] for o in candidates]) / dof
    offset = float(candidates[int(np.argmin(scatter))])
    converged = False
    for _ in range(cfg.max_iterations):
        _, gradient, curvature = problem.evaluate(offset)
        step = float(np.clip(-gradient / curvature, -cfg.step, cfg.step)) if curvature > 0.0 else 0.0
        offset += step
        if abs(step) < cfg.tolerance:
            converged = abs(offset) <= cfg.search
            break
    value, _, curvature = problem.evaluate(offset)
    chi2 = value / dof
    stddev = math.sqrt(chi2 / curvature) if curvature > 0.0 else math.inf
    return TimeOffsetEstimate(offset, stddev, converged, int(keep.size), int(problem.starts.size),
                              chi2, candidates, scatter)
