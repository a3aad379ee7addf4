"""What one cycle's Python costs when the process has slept before it, as a live head's has.

`cycle_cost.py` times each stage over thousands of cycles back to back: warm caches, warm
branch predictors, a core that never idles. A live node sleeps between cycles (1 ms at 1 kHz)
and wakes for each one; this times the composed head's critical path (decode the 6 frames,
assemble them, estimate, pack the outputs) cycle by cycle, sleeping `--gaps-ms` before each,
and prints the median and 90th percentile per gap, and their ratio to the back-to-back
median. Run in the sourced workspace (make build && source scripts/env.sh):

    python bench/cold_cycle.py [--cycles 1000] [--gaps-ms 0 1 5]
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import cycle_cost  # the same input as cycle_cost.py's

from polsun_common.messages import estimate_cdr
from polsun_core.pipeline import EstimatorConfig, SunEstimator


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=1000)
    parser.add_argument("--gaps-ms", type=float, nargs="+", default=[0.0, 1.0, 5.0])
    args = parser.parse_args()
    geometry = cycle_cost.head_geometry()
    _, protocol, frames, _, _ = cycle_cost.simulated(geometry, args.cycles)
    print(f"## One cycle's Python after a sleep, 6 sensors ({args.cycles} cycles per gap)\n")
    print("| sleep before each cycle (ms) | median (µs) | p90 (µs) | median ÷ back-to-back median |")
    print("|---|---|---|---|")
    first_median = None
    for gap in args.gaps_ms:
        assemble = cycle_cost.assembling(geometry.sensor_ids)
        estimator = SunEstimator(geometry, EstimatorConfig(solver="ml",
                                                           voltage_noise_stddev=cycle_cost.SIM_NOISE))
        costs = []
        for cycle_frames in frames:
            if gap:
                time.sleep(gap / 1000.0)
            start = time.perf_counter()
            for c in assemble([protocol.decode(f) for f in cycle_frames]):
                estimate_cdr(estimator.estimate(c.sensor_ids, c.u1, c.u2, c.status), 0, 0, "polsun_head")
            costs.append(time.perf_counter() - start)
        costs.sort()
        median = statistics.median(costs) * 1e6
        first_median = first_median or median
        print(f"| {gap:g} | {median:.1f} | {costs[int(0.9 * (len(costs) - 1))] * 1e6:.1f} | "
              f"{median / first_median:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
