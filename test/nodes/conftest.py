"""In-process rclpy fixtures: a context per test, an executor, and spinning until a condition."""
from __future__ import annotations

import fcntl
import gc
import importlib.util
import os
import shutil
import sys
import time
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path
from types import ModuleType

import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

from polsun_common.runner import close_nodes


def _domain_id() -> int:
    """A DDS domain of this test process's own (inherited by the executables the tests start),
    so a demo, another test run or another worker of this run (pytest-xdist) cannot talk into
    its topics: runs spread over 25 blocks of 8, a run's workers take one domain each in its
    block (Fast DDS takes domains up to 232)."""
    run = os.environ.get("PYTEST_XDIST_TESTRUNUID")
    block = (zlib.crc32(run.encode()) if run else os.getpid()) % 25
    worker = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
    return 1 + 8 * block + int(worker.removeprefix("gw")) % 8


DOMAIN_ID = _domain_id()
os.environ["ROS_DOMAIN_ID"] = str(DOMAIN_ID)


ROOT = Path(__file__).resolve().parents[2]


def load_script(relative: str) -> ModuleType:
    """A script of the repository (bench/…, scripts/…) as a module, loaded once and registered,
    so its dataclasses resolve their types."""
    name = Path(relative).stem
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.spec_from_file_location(name, ROOT / relative)
    assert spec is not None and spec.loader is not None, relative
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def made_once(tmp_path_factory: pytest.TempPathFactory, name: str,
              make: Callable[[Path], object]) -> Path:
    """`name` in a directory this run's worker processes (pytest-xdist) share, made by
    `make(path)` in whichever asks first while the others wait, then used by all: for an input
    that the tests only read and that takes seconds to make."""
    root = tmp_path_factory.getbasetemp()
    shared = (root.parent if "PYTEST_XDIST_WORKER" in os.environ else root) / "made_once"
    shared.mkdir(exist_ok=True)
    path, done = shared / name, shared / f"{name}.done"
    with (shared / f"{name}.lock").open("w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if not done.exists():
            if path.is_dir():  # what a maker that failed left
                shutil.rmtree(path)
            path.unlink(missing_ok=True)
            make(path)
            done.touch()
    return path


@pytest.fixture
def ros_context() -> Iterator[Context]:
    context = Context()
    rclpy.init(context=context)
    yield context
    rclpy.try_shutdown(context=context)
    # A node that is never destroyed keeps its DDS participant, and with it its services,
    # alive after the shutdown: a ghost `/polsun_driver` whose lifecycle services answer
    # discovery but no request. A later `ros2 lifecycle get` then found a server, sent its
    # request before the real driver had matched it, and waited for the ghost forever. The
    # executor below destroys the nodes it was given; this collects the unreachable rest.
    gc.collect()


@pytest.fixture
def executor(ros_context: Context) -> Iterator[SingleThreadedExecutor]:
    executor = SingleThreadedExecutor(context=ros_context)
    yield executor
    # Every node the test added goes now, while its context is up, and not whenever the
    # garbage collector reaches it (see ros_context); as the runner does it.
    nodes = executor.get_nodes()
    close_nodes(nodes)
    for node in nodes:
        node.destroy_node()
    executor.shutdown()


def spin_until(executor: SingleThreadedExecutor, done: Callable[[], bool],
               timeout_s: float = 10.0) -> bool:
    """Spin the executor until done(), the timeout or the context's shutdown; return done()."""
    deadline = time.monotonic() + timeout_s
    while not done() and time.monotonic() < deadline and executor.context.ok():
        try:
            executor.spin_once(timeout_sec=0.05)
        except ExternalShutdownException:
            break
    return done()
