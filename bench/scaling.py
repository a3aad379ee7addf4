"""How the cost grows: per-cycle cost against n sensors and window_cycles, process_bag against
bag size. Prints one Markdown table and writes docs/figures/scaling.png (log-log).

Each sweep is fitted with cost = a + b·x (least squares on relative errors); a row is called
linear when that fit is within 15 % of it and the fixed part a is under a fifth of it, and
otherwise says which of the two it fails and by how much, so the verdicts are the data's.
Run in the sourced workspace (make build && source scripts/env.sh):

    python bench/scaling.py [--cycles 1000] [--repeat 5] [--max-bag 1000000]
"""
from __future__ import annotations

import argparse
import multiprocessing
import sys
import tempfile
from pathlib import Path

import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from cycle_cost import stage_costs
from estimator_throughput import head
from process_bag_throughput import CONFIG, SIM_BLOCK, simulate, timed_process_bag, write_bag_fast

from polsun_estimator.process_bag import load_parameters

ROOT = Path(__file__).resolve().parents[1]
SENSORS = (3, 6, 12, 24, 48, 64)
WINDOWS = (1, 2, 5, 10, 20)
BAGS = (10_000, 100_000, 1_000_000, 10_000_000)
LINEAR_FIT, FIXED_SHARE = 0.15, 0.2


def verdicts(x: np.ndarray, y: np.ndarray, unit: str) -> list[str]:
    """Per point: is y = a + b·x linear there, and if not, why (from the fit)."""
    # Weighted by 1/y: relative errors, so the small end of a sweep counts as much as the large.
    b, a = np.polyfit(x, y, 1, w=1 / y)
    out = []
    for xi, yi in zip(x, y):
        fit = a + b * xi
        if abs(fit - yi) > LINEAR_FIT * yi:
            word = "above" if yi > fit else "below"
            out.append(f"not linear: {word} a + b·x by {abs(yi - fit) / yi:.0%}")
        elif a > FIXED_SHARE * yi:
            out.append(f"affine: a fixed {a:.3g} {unit} is {a / yi:.0%} of it")
        else:
            out.append(f"linear ({b:.3g} {unit} per step of x)")
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=1000)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--max-bag", type=int, default=1_000_000,
                        help="largest bag of the process_bag sweep (10000000 for the full one)")
    args = parser.parse_args()

    per_n = [sum(c for _, c in stage_costs(head(n), args.cycles, args.repeat)) for n in SENSORS]
    per_window = [sum(c for _, c in stage_costs(head(6), args.cycles, args.repeat,
                                                window_cycles=k)) for k in WINDOWS]
    sizes = [s for s in BAGS if s <= args.max_bag]
    parameters = load_parameters([str(CONFIG)], None)
    sim = simulate(SIM_BLOCK)
    seconds, rss = [], []
    for size in sizes:
        with tempfile.TemporaryDirectory() as tmp:
            write_bag_fast(Path(tmp) / "in", sim, size)
            with multiprocessing.get_context("spawn").Pool(1) as pool:
                _, wall, peak = pool.apply(timed_process_bag, (Path(tmp) / "in", Path(tmp) / "out",
                                                               *parameters, "mcap"))
        seconds.append(wall)
        rss.append(peak)

    print("| sweep | x | cost | verdict |\n|---|---|---|---|")
    for label, xs, ys, unit in (
            ("per-cycle µs, live path, vs sensors n", SENSORS, per_n, "µs"),
            ("per-cycle µs, live path, 6 sensors, vs window_cycles", WINDOWS, per_window, "µs"),
            ("process_bag seconds vs bag cycles", sizes, seconds, "s")):
        for x, y, verdict in zip(xs, ys, verdicts(np.asarray(xs, float), np.asarray(ys), unit)):
            print(f"| {label} | {x:,} | {y:.4g} | {verdict} |")
    for size, wall, peak in zip(sizes, seconds, rss):
        print(f"\nprocess_bag {size:,} cycles: {size / wall:,.0f} cycles/s, peak RSS {peak:.0f} MiB",
              end="")
    print()

    figure, axes = plt.subplots(1, 3, figsize=(13, 4))
    for axis, xs, ys, xlabel, ylabel in (
            (axes[0], SENSORS, per_n, "sensors n", "µs per cycle (live path)"),
            (axes[1], WINDOWS, per_window, "window_cycles (6 sensors)", "µs per cycle (live path)"),
            (axes[2], sizes, seconds, "cycles in the bag", "process_bag seconds")):
        axis.loglog(xs, ys, "o-", label="measured")
        # A line of slope 1 through the last point: where the data bend away, it is not linear.
        xs_arr = np.asarray(xs, float)
        axis.loglog(xs_arr, ys[-1] * xs_arr / xs_arr[-1], "--", color="grey", label="∝ x")
        axis.set_xticks(xs, [f"{x:,}" if x < 10**5 else f"{x:.0e}" for x in xs])
        axis.minorticks_off()
        axis.set_xlabel(xlabel)
        axis.set_ylabel(ylabel)
        axis.grid(True, which="both", alpha=0.3)
        axis.legend()
    figure.tight_layout()
    out = ROOT / "docs" / "figures" / "scaling.png"
    figure.savefig(out, dpi=110)
    print(f"figure: {out.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
