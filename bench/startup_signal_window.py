"""How long after its start an executable still dies of a Ctrl-C: SIGINT at increasing delays
after the process starts, and the exit code and whether a traceback was printed at each.

Usage (workspace built and sourced): python bench/startup_signal_window.py [--executable
polsun_estimator/head] [--delays 0.02 0.05 0.1 ...] [--repeat 2]
Before the console scripts installed the stop handlers first (polsun_common.entry_points),
every delay up to the end of the imports (most of a second here) gave exit -2 and a traceback.
"""
from __future__ import annotations

import argparse
import signal
import subprocess
import time
from pathlib import Path

from ament_index_python.packages import get_package_prefix

CONFIG = Path(__file__).resolve().parents[1] / "config" / "polsun.yaml"
DELAYS = (0.02, 0.05, 0.08, 0.1, 0.12, 0.15, 0.2, 0.3, 0.5, 0.8)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--executable", default="polsun_estimator/head", help="PACKAGE/NAME")
    parser.add_argument("--delays", type=float, nargs="+", default=DELAYS)
    parser.add_argument("--repeat", type=int, default=2)
    args = parser.parse_args()
    package, name = args.executable.split("/")
    command = [str(Path(get_package_prefix(package)) / "lib" / package / name),
               "--ros-args", "--params-file", str(CONFIG)]
    print(f"{args.executable}: SIGINT at a delay after the start (s) -> exit codes, tracebacks")
    last_bad = 0.0
    for delay in args.delays:
        codes, tracebacks = [], 0
        for _ in range(args.repeat):
            process = subprocess.Popen(command, stdout=subprocess.DEVNULL,
                                       stderr=subprocess.PIPE, text=True)
            time.sleep(delay)
            process.send_signal(signal.SIGINT)
            _, stderr = process.communicate(timeout=30)
            codes.append(process.returncode)
            tracebacks += "Traceback" in stderr
        if any(codes) or tracebacks:
            last_bad = delay
        print(f"  {delay:5.2f} s: exit {codes}, {tracebacks} tracebacks")
    print(f"latest delay that did not end cleanly: {last_bad:.2f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
