"""`make bench`: run the benchmarks the docs quote and write their output into the docs.

A figure in the docs lives in a generated block, which names the command that prints it:

    <!-- bench: python bench/estimator_accuracy.py -->
    ...that command's standard output, as it printed it...
    <!-- end bench -->

(`<!-- bench text: ... -->` puts a command's plain-text output in a code fence.)

This script runs each block's command from the repository root (in the sourced workspace) and
replaces the block's body with what the command printed, followed by a line naming the machine
it ran on (CPU model, cores, the load average before and after) and the date. A command that
appears in several blocks runs once. So no figure can go stale by hand: rerun `make bench`.

    python bench/update_docs.py                 # every block of README.md and docs/*.md
    python bench/update_docs.py --only sky      # the blocks whose command contains "sky"
    python bench/update_docs.py --list          # the commands, without running them
"""
from __future__ import annotations

import argparse
import os
import platform
import re
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BLOCK = re.compile(r"(<!-- bench(?P<text> text)?: (?P<command>.+?) -->\n)(?P<body>.*?)(<!-- end bench -->)",
                   re.DOTALL)


@dataclass(frozen=True)
class Block:
    path: Path
    command: str


def documents() -> list[Path]:
    return [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def blocks(paths: list[Path]) -> list[Block]:
    return [Block(path, m["command"]) for path in paths for m in BLOCK.finditer(path.read_text())]


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def load() -> str:
    one, five, _ = os.getloadavg()
    return f"{one:.2f} (5 min {five:.2f})"


def run(command: str) -> tuple[str, str]:
    """The command's output and the machine line; a failing command stops the update."""
    before, start = load(), time.monotonic()
    print(f"$ {command}", file=sys.stderr, flush=True)
    result = subprocess.run(shlex.split(command), cwd=ROOT, capture_output=True, text=True)
    if result.returncode != 0:
        sys.stderr.write(result.stderr)
        raise SystemExit(f"update_docs: '{command}' failed with exit code {result.returncode}")
    took = time.monotonic() - start
    machine = (f"*Measured {time.strftime('%Y-%m-%d')} on {cpu_model()}, {os.cpu_count()} cores, "
               f"load {before} before and {load()} after; {took:.0f} s.*")
    return result.stdout.rstrip(), machine


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("files", nargs="*", type=Path, help="markdown files (default: README.md, docs/*.md)")
    parser.add_argument("--only", default="", help="only the blocks whose command contains this")
    parser.add_argument("--list", action="store_true", help="print the commands and stop")
    args = parser.parse_args()
    paths = [p.resolve() for p in args.files] or documents()
    wanted = [b for b in blocks(paths) if args.only in b.command]
    if args.list:
        for command in dict.fromkeys(b.command for b in wanted):
            print(command)
        return 0
    # Each command's blocks are written as soon as it has run, the file read afresh: a command
    # that fails later loses nothing, and runs on different files do not overwrite each other.
    for command in dict.fromkeys(b.command for b in wanted):
        output, machine = run(command)

        def filled(m: re.Match[str]) -> str:
            if m["command"] != command:
                return m[0]
            body = f"```\n{output}\n```\n" if m["text"] else f"{output}\n"
            return f"{m[1]}{body}\n{machine}\n{m[5]}"

        for path in dict.fromkeys(b.path for b in wanted if b.command == command):
            path.write_text(BLOCK.sub(filled, path.read_text()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
