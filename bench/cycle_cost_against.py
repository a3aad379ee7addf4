"""The live path's per-cycle Python cost against an earlier revision's, on this machine.

Microseconds measured on one machine, or on the same one under another load, do not compare
with another's for the same code. This runs `cycle_cost.py` as it was at REV, on REV's own
sources, and as it is here, alternately, `--runs` times each, and prints each run's totals and
the ratio of the best ones: the fraction of REV's per-cycle cost that is left. `--nodes` adds
the nodes' table (rclpy's publish included) on both sides.
REV's bench, src and config come from `git archive`; the messages (polsun_msgs) are the sourced
workspace's, and REV must have the same .msg files. Run in the sourced workspace (make build &&
source scripts/env.sh):

    python bench/cycle_cost_against.py 6a8a646 [--runs 3] [--repeat 7] [--nodes]
"""
from __future__ import annotations

import argparse
import io
import os
import re
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
PACKAGES = ("polsun_core", "polsun_common", "polsun_driver", "polsun_estimator")
TOTAL = re.compile(r"\| \*\*((?:sum|all in)[^*]+)\*\* \| \*\*([\d.]+)\*\* \|")
"""A bold total row of cycle_cost.py: its sums of the stages, and of the nodes' code (all in)."""
RENAMED = {"sum: frames to sun_vector, both processes": "sum: frames to sun_vector, separate processes"}
"""Earlier labels of the same totals."""


def git(*args: str) -> bytes:
    return subprocess.run(["git", "-C", str(ROOT), *args], check=True, capture_output=True).stdout


def unpack(rev: str, into: Path) -> None:
    """REV's bench, src and config into `into`; refuses a REV whose messages differ."""
    if subprocess.run(["git", "-C", str(ROOT), "diff", "--quiet", rev, "HEAD", "--", "src/polsun_msgs"]
                      ).returncode != 0:
        raise SystemExit(f"{rev}: its polsun_msgs differ from HEAD's; its code would run on other messages")
    with tarfile.open(fileobj=io.BytesIO(git("archive", rev, "bench", "src", "config"))) as archive:
        archive.extractall(into, filter="data")


def totals(checkout: Path, repeat: int, own_sources: bool, nodes: bool) -> dict[str, float]:
    """The total rows (label -> µs) of one run of `checkout`'s cycle_cost.py."""
    env = dict(os.environ)
    args = [sys.executable, str(checkout / "bench" / "cycle_cost.py"), "--repeat", str(repeat)]
    if own_sources:
        env["PYTHONPATH"] = os.pathsep.join(
            [str(checkout / "src" / p) for p in PACKAGES] + [env.get("PYTHONPATH", "")])
    if not nodes:
        args.append("--no-nodes")
    out = subprocess.run(args, env=env, check=True, capture_output=True, text=True).stdout
    found = {RENAMED.get(label, label): float(value) for label, value in TOTAL.findall(out)}
    if not found:
        raise SystemExit(f"no total row in the output of {checkout}'s cycle_cost.py:\n{out}")
    return found


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rev", help="the revision to compare with (a commit, tag or branch)")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--repeat", type=int, default=7)
    parser.add_argument("--nodes", action="store_true",
                        help="also the nodes' table on both sides (REV's cycle_cost.py must have it, "
                             "and accept --no-nodes)")
    args = parser.parse_args()
    label = git("rev-parse", "--short", args.rev).decode().strip()
    runs: list[tuple[dict[str, float], dict[str, float]]] = []
    with tempfile.TemporaryDirectory() as tmp:
        before_root = Path(tmp)
        unpack(args.rev, before_root)
        for _ in range(args.runs):
            # An older cycle_cost.py without --no-nodes has no nodes' table either.
            runs.append((totals(before_root, args.repeat, True,
                                nodes=args.nodes or not _knows_no_nodes(before_root)),
                         totals(ROOT, args.repeat, False, nodes=args.nodes)))
    labels = list(dict.fromkeys([*runs[0][0], *runs[0][1]]))
    print(f"## Per-cycle Python cost (µs), {label} against this checkout, alternating, "
          f"{args.runs} runs (cycle_cost.py --repeat {args.repeat})\n")
    print(f"| total | {label}, each run | this checkout, each run | {label}, best | this, best | "
          "this ÷ before |\n|---|---|---|---|---|---|")
    for name in labels:
        before = [b[name] for b, _ in runs if name in b]
        after = [a[name] for _, a in runs if name in a]
        ratio = f"{min(after) / min(before):.3f}" if before and after else "—"
        print(f"| {name} | {', '.join(f'{v:.1f}' for v in before) or '—'} | "
              f"{', '.join(f'{v:.1f}' for v in after) or '—'} | {min(before, default=float('nan')):.1f} | "
              f"{min(after, default=float('nan')):.1f} | {ratio} |")
    return 0


def _knows_no_nodes(checkout: Path) -> bool:
    return "--no-nodes" in (checkout / "bench" / "cycle_cost.py").read_text()


if __name__ == "__main__":
    sys.exit(main())
