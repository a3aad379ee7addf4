"""The live path's per-cycle Python cost against an earlier revision's, on this machine.

A target like "from 163 µs to ≤ 80 µs" was set on one machine; another machine, or the same
one under load, gives other microseconds for the same code. This runs `cycle_cost.py` as it
was at REV, on REV's own sources, and as it is here, alternately, `--runs` times each, and
prints each run's sum and the ratio of the best sums: the fraction of REV's per-cycle cost
that is left, which is what such a target asks for (80 / 163 = 0.49). REV's bench, src and
config come from `git archive`; the messages (polsun_msgs) are the sourced workspace's, and
REV must have the same .msg files. Run in the sourced workspace (make build && source
scripts/env.sh):

    python bench/cycle_cost_against.py 1cd5f78^ [--runs 3] [--repeat 7]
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
SUM = re.compile(r"\*\*sum: ([^*]+)\*\* \| \*\*([\d.]+)\*\*")


def git(*args: str) -> bytes:
    return subprocess.run(["git", "-C", str(ROOT), *args], check=True, capture_output=True).stdout


def unpack(rev: str, into: Path) -> None:
    """REV's bench, src and config into `into`; refuses a REV whose messages differ."""
    if subprocess.run(["git", "-C", str(ROOT), "diff", "--quiet", rev, "HEAD", "--", "src/polsun_msgs"]
                      ).returncode != 0:
        raise SystemExit(f"{rev}: its polsun_msgs differ from HEAD's; its code would run on other messages")
    with tarfile.open(fileobj=io.BytesIO(git("archive", rev, "bench", "src", "config"))) as archive:
        archive.extractall(into, filter="data")


def sums(checkout: Path, repeat: int, own_sources: bool) -> dict[str, float]:
    """The sum rows (label -> µs) of one run of `checkout`'s cycle_cost.py."""
    env = dict(os.environ)
    args = [sys.executable, str(checkout / "bench" / "cycle_cost.py"), "--repeat", str(repeat)]
    if own_sources:
        env["PYTHONPATH"] = os.pathsep.join(
            [str(checkout / "src" / p) for p in PACKAGES] + [env.get("PYTHONPATH", "")])
    else:
        args.append("--no-nodes")  # the node table is not part of the sum
    out = subprocess.run(args, env=env, check=True, capture_output=True, text=True).stdout
    found = {label: float(value) for label, value in SUM.findall(out)}
    if not found:
        raise SystemExit(f"no sum row in the output of {checkout}'s cycle_cost.py:\n{out}")
    return found


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("rev", help="the earlier revision (e.g. 1cd5f78^, before issue #14)")
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--repeat", type=int, default=7)
    args = parser.parse_args()
    label = git("rev-parse", "--short", args.rev).decode().strip()
    with tempfile.TemporaryDirectory() as tmp:
        before_root = Path(tmp)
        unpack(args.rev, before_root)
        runs = []
        for _ in range(args.runs):
            runs.append((sums(before_root, args.repeat, own_sources=True),
                         sums(ROOT, args.repeat, own_sources=False)))
    before_label = next(iter(runs[0][0]))
    after_labels = list(runs[0][1])
    print(f"## Per-cycle Python cost (µs), {label} against this checkout, alternating, "
          f"{args.runs} runs (cycle_cost.py --repeat {args.repeat})\n")
    print("| run | " + " | ".join([f"{label}: {before_label}", *after_labels]) + " |")
    print("|---" * (2 + len(after_labels)) + "|")
    for k, (before, after) in enumerate(runs, 1):
        print(f"| {k} | {before[before_label]:.1f} | "
              + " | ".join(f"{after[a]:.1f}" for a in after_labels) + " |")
    best_before = min(b[before_label] for b, _ in runs)
    print(f"| best | {best_before:.1f} | "
          + " | ".join(f"{min(a[x] for _, a in runs):.1f}" for x in after_labels) + " |")
    print(f"| best ÷ {label}'s best | 1 | "
          + " | ".join(f"{min(a[x] for _, a in runs) / best_before:.3f}" for x in after_labels) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
