"""Instructions per cycle of the live path's Python stages, counted by valgrind, not timed.

`cycle_cost.py` times the stages; on a shared or throttled machine its figures move by half
between runs of the same code, more than a change to a stage is worth. The number of machine
instructions a stage executes does not move with the load: this counts them with
`valgrind --tool=callgrind` for `--cycles` cycles and for none (the same start-up, imports and
input), and prints the difference per cycle. `--src` runs another checkout's polsun sources
(e.g. a `git worktree` of an earlier commit) on the same input, for a before/after pair; the
messages (polsun_msgs) are the sourced workspace's. Run in the sourced workspace
(make build && source scripts/env.sh); valgrind makes a run about 50 × slower:

    python bench/stage_instructions.py [--cycles 1000] [--src DIR]
"""
from __future__ import annotations

import argparse
import os
import pickle
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("polsun_core", "polsun_common", "polsun_driver", "polsun_estimator")
STAGES = ("decode", "assemble", "estimate")
COLLECTED = re.compile(r"Collected : (\d+)")


def make_input(path: Path, cycles: int) -> None:
    """The frames of `cycles` cycles of the simulated head (cycle_cost's input), pickled, so
    that every counted run reads the same bytes and encodes nothing."""
    sys.path.insert(0, str(ROOT / "bench"))
    import cycle_cost
    geometry = cycle_cost.head_geometry()
    _, _, frames, _, _ = cycle_cost.simulated(geometry, cycles)
    path.write_bytes(pickle.dumps((geometry, frames)))


def run_stage(stage: str, input_path: str, cycles: int) -> None:
    """The counted child: the stages up to `stage` over the first `cycles` cycles (0: only the
    set-up). Each stage's input is made by the earlier ones, so a stage's count is the
    difference of two runs (see `main`)."""
    from polsun_core.pipeline import EstimatorConfig, SunEstimator
    from polsun_driver.can_protocol import HeadProtocol
    from polsun_driver.cycle_assembly import CycleAssembler

    geometry, frames = pickle.loads(Path(input_path).read_bytes())
    protocol = HeadProtocol.from_dbc(ROOT / "config" / "polsun.dbc")
    assembler = CycleAssembler(geometry.sensor_ids, 0.0005)
    estimator = SunEstimator(geometry, EstimatorConfig(solver="ml", voltage_noise_stddev=0.005))
    depth = STAGES.index(stage)
    for cycle_frames in frames[:cycles]:
        decoded = [protocol.decode(f) for f in cycle_frames]
        if depth < 1:
            continue
        released = []
        for item in decoded:
            released += assembler.push(item)
            released += assembler.poll(item.timestamp)
        if depth < 2:
            continue
        for c in released:
            estimator.estimate(c.sensor_ids, c.u1, c.u2, c.status)


def count(stage: str, input_path: Path, cycles: int, src: Path) -> int:
    """Instructions of one child run under callgrind."""
    env = dict(os.environ)
    # One hash seed for every run: str hashes decide dict layouts and so the counts.
    env["PYTHONHASHSEED"] = "0"
    env["PYTHONPATH"] = os.pathsep.join(
        [str(src / "src" / p) for p in PACKAGES] + [env.get("PYTHONPATH", "")])
    result = subprocess.run(
        ["valgrind", "--tool=callgrind", "--callgrind-out-file=/dev/null", "--trace-children=yes",
         sys.executable, __file__, "--child", stage, str(input_path), str(cycles)],
        env=env, capture_output=True, text=True, check=True)
    counts = [int(n) for n in COLLECTED.findall(result.stderr)]
    if not counts:
        raise RuntimeError(f"no instruction count from valgrind:\n{result.stderr[-2000:]}")
    return sum(counts)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cycles", type=int, default=1000)
    parser.add_argument("--src", type=Path, default=ROOT,
                        help="the checkout whose src/ is counted (default: this one)")
    parser.add_argument("--child", nargs=3, metavar=("STAGE", "INPUT", "CYCLES"),
                        help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        stage, input_path, cycles = args.child
        run_stage(stage, input_path, int(cycles))
        return 0
    if shutil.which("valgrind") is None:
        print("valgrind is not installed", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory() as directory:
        input_path = Path(directory) / "frames.pickle"
        make_input(input_path, args.cycles)
        totals = {stage: count(stage, input_path, args.cycles, args.src) for stage in STAGES}
        base = count(STAGES[0], input_path, 0, args.src)
    print(f"## Instructions per cycle, 6 sensors ({args.cycles} cycles, sources of {args.src})\n")
    print("| stage | instructions per cycle |")
    print("|---|---|")
    previous = base
    for stage in STAGES:
        print(f"| {stage} | {(totals[stage] - previous) / args.cycles:,.0f} |")
        previous = totals[stage]
    print(f"| **decode + assemble + estimate** | **{(totals[STAGES[-1]] - base) / args.cycles:,.0f}** |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
