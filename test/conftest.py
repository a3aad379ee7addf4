"""A watchdog over every test: one that hangs is stopped with every thread's traceback."""
from __future__ import annotations

import faulthandler
import os
from collections.abc import Iterator

import pytest

HANG_S = 600.0
"""No test takes a tenth of this; a test past it is hung (CI would otherwise sit out its whole
time limit, as it did once in test_faults, with nothing to say where)."""

_STDERR = pytest.StashKey[int]()


def pytest_configure(config: pytest.Config) -> None:
    # The terminal's stderr, taken while output capture is suspended: a captured test's
    # output dies with the process the watchdog ends.
    config.stash[_STDERR] = os.dup(2)


def pytest_unconfigure(config: pytest.Config) -> None:
    os.close(config.stash[_STDERR])


@pytest.fixture(autouse=True)
def hang_watchdog(request: pytest.FixtureRequest) -> Iterator[None]:
    # Set up before and torn down after every other function fixture, so their set-up and
    # teardown (contexts, executors, processes) are watched too.
    faulthandler.dump_traceback_later(HANG_S, exit=True, file=request.config.stash[_STDERR])
    yield
    faulthandler.cancel_dump_traceback_later()
