"""Console-script entry points that take Ctrl-C from their first instant.

Importing a node's modules (rclpy, numpy, the messages) takes most of a second; a signal then
would meet Python's default handler and end the process with a traceback. The entry point
installs the stop handlers (`polsun_common.shutdown`) first and imports the node's module after;
a signal during the import is a stop request that the run sees at once.
"""
from __future__ import annotations

import importlib
import sys
from collections.abc import Callable

from polsun_common.shutdown import stop_request


def entry_point(module: str) -> Callable[[], None]:
    """The console script of `module`, whose `main()` returns (or exits with) the exit code."""
    def main() -> None:
        stop_request().install()
        sys.exit(importlib.import_module(module).main())
    return main
