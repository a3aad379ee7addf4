"""`ros2 run polsun_driver recover_bag IN OUT`: a valid bag from a recording that was never closed.

For an mcap cut off without its summary (a killed recorder, a power cut, a full disk, a copy
that stopped) and a sqlite3 bag without metadata.yaml: every complete message, with its channel
and schema, goes into the new bag OUT, and a report says what was recovered (messages per
topic, time span) and what was cut (bytes lost, where). The input is never modified. Exit code
0 when the input was whole, 3 when something was cut (OUT holds the rest), 1 when nothing could
be read.
"""
from __future__ import annotations

import argparse
import os
import signal
import sys
from pathlib import Path
from types import FrameType

from polsun_common.recovery import STORAGES, RecoveryError, recover

NAME = "recover_bag"
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
EXIT_UNREADABLE = 1
EXIT_CUT = 3


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv if argv is None else argv
    parser = argparse.ArgumentParser(prog=NAME, description=__doc__.splitlines()[0])
    parser.add_argument("input", type=Path, help="the bag directory, .mcap or .db3 to recover")
    parser.add_argument("output", type=Path, help="bag directory to create (must not exist)")
    parser.add_argument("--storage", choices=sorted(STORAGES),
                        help="storage of the new bag (default: that of the input)")
    args = parser.parse_args(argv[1:])
    for stop_signal in STOP_SIGNALS:
        signal.signal(stop_signal, _stop)
    try:
        report = recover(args.input, args.output, args.storage)
    except (RecoveryError, OSError) as error:
        print(f"{NAME}: {error}", file=sys.stderr, flush=True)
        return EXIT_UNREADABLE
    except KeyboardInterrupt:
        # recover() closed OUT on the way out: a readable bag of what was copied so far.
        print(f"{NAME}: stopped by a signal; {args.output} holds the messages recovered so far",
              file=sys.stderr, flush=True)
        return 0
    try:
        for line in report.lines():
            print(line, flush=True)
    except BrokenPipeError:  # `recover_bag IN OUT | head`: the reader has all it wanted
        # Python flushes stdout again at exit: point it at /dev/null so that is quiet too.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return EXIT_CUT if report.bytes_lost or report.orphans else 0


def _stop(_signum: int, _frame: FrameType | None) -> None:
    """The first SIGINT or SIGTERM stops the copy; any later one (a terminal's Ctrl-C and a
    launcher's own SIGINT come together) is ignored, so closing OUT is never interrupted."""
    for stop_signal in STOP_SIGNALS:
        signal.signal(stop_signal, signal.SIG_IGN)
    raise KeyboardInterrupt
