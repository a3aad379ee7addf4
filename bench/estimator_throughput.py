"""Throughput of the sun estimator: scalar `estimate` calls/s and batch cycles/s versus n.

Usage: python bench/estimator_throughput.py [--seconds 1.0] [--repeat 1] [--step-tolerance 1e-5]
With --repeat R every rate is measured R times: the table shows the best and the spread
(best - worst) / best, which tells how much other load on the machine disturbed the run.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src" / "polsun_core"))

from polsun_core import fast_cycle as fc
from polsun_core import geometry as g
from polsun_core import sensor_model as sm
from polsun_core import solvers
from polsun_core.head import HeadGeometry
from polsun_core.pipeline import SunEstimator
from polsun_core.sky import RayleighSky, predicted_angles

SIZES = (3, 6, 12, 24, 64)
BATCH = 20000


def head(n: int) -> HeadGeometry:
    az = np.r_[0.0, np.linspace(0.0, 360.0, n - 1, endpoint=False)]
    return HeadGeometry.from_degrees(range(n), az, np.r_[90.0, np.full(n - 1, 45.0)])


def cycles(geometry: HeadGeometry, count: int, rng: np.random.Generator):
    # A clear single-scattering sky: what the default estimator's model-error check takes for one.
    sun = g.from_azimuth_elevation(0.7, 0.6)
    phi, degree = predicted_angles(RayleighSky(0.6), sun, geometry.rows[:, 0], geometry.rows[:, 1])
    u1, u2 = sm.forward(phi, degree, geometry.unit_angle)
    shape = (count, geometry.size)
    return u1 + rng.normal(0, 0.003, shape), u2 + rng.normal(0, 0.003, shape), np.zeros(shape, dtype=int)


def scalar_rate(geometry, u1, u2, status, seconds):
    estimator = SunEstimator(geometry)
    ids = list(geometry.sensor_ids)
    rows = [(a.tolist(), b.tolist(), s.tolist()) for a, b, s in zip(u1, u2, status)]
    done, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        for a, b, s in rows[:200]:
            estimator.estimate(ids, a, b, s)
        done += 200
    return done / (time.perf_counter() - start)


def batch_rate(geometry, u1, u2, status, seconds):
    estimator = SunEstimator(geometry)
    done, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        estimator.estimate_batch(u1, u2, status)
        done += u1.shape[0]
    return done / (time.perf_counter() - start)


def set_step_tolerance(tolerance: float) -> None:
    """Gauss-Newton's stop (solvers.ML_STEP_TOLERANCE) for both kernels, to compare values."""
    solvers.ML_STEP_TOLERANCE = fc.ML_STEP_TOLERANCE = tolerance


def linearisations_per_cycle(geometry, u1, u2, status) -> float:
    """Calls of fast_cycle.linearize per SunEstimator.estimate over these cycles."""
    calls = [0]
    linearize = fc.linearize

    def counted(*args):
        calls[0] += 1
        return linearize(*args)

    fc.linearize = counted
    try:
        estimator = SunEstimator(geometry)
        ids = list(geometry.sensor_ids)
        for a, b, s in zip(u1.tolist(), u2.tolist(), status.tolist()):
            estimator.estimate(ids, a, b, s)
    finally:
        fc.linearize = linearize
    return calls[0] / u1.shape[0]


def best_and_spread(measure, repeat: int) -> str:
    rates = [measure() for _ in range(repeat)]
    best = max(rates)
    text = f"{best:,.0f} ({1e6 / best:.1f} us)"
    return text if repeat == 1 else f"{text} ±{100 * (best - min(rates)) / best:.0f} %"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=1.0, help="time per measurement")
    parser.add_argument("--repeat", type=int, default=1, help="measurements per rate (best is shown)")
    parser.add_argument("--step-tolerance", type=float, default=solvers.ML_STEP_TOLERANCE,
                        help="Gauss-Newton's stop (rad)")
    args = parser.parse_args()
    set_step_tolerance(args.step_tolerance)
    rng = np.random.default_rng(0)
    print("solver ml, one core; scalar = SunEstimator.estimate per cycle, "
          f"batch = estimate_batch on {BATCH} cycles\n")
    print("| n sensors | scalar estimate (calls/s) | batch (cycles/s) |")
    print("|---|---|---|")
    for n in SIZES:
        geometry = head(n)
        data = cycles(geometry, BATCH, rng)
        scalar = best_and_spread(lambda: scalar_rate(geometry, *data, args.seconds), args.repeat)
        batch = best_and_spread(lambda: batch_rate(geometry, *data, args.seconds), args.repeat)
        print(f"| {n} | {scalar} | {batch} |")
    geometry = head(6)
    print(f"\nGauss-Newton step tolerance {args.step_tolerance:g} rad: "
          f"{linearisations_per_cycle(geometry, *cycles(geometry, 2000, rng)):.2f} linearisations "
          "per single-cycle estimate at n = 6")


if __name__ == "__main__":
    main()
