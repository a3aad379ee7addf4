"""Start a node, spin it, and end cleanly: one line and exit 2 on bad parameters, exit 0 on
SIGINT or SIGTERM (however many arrive, see `shutdown`), never a traceback for either. A node
that stops itself may set `exit_code`. Several nodes composed in one process share the
executor; they are closed in the order given."""
from __future__ import annotations

import contextlib
import functools
import sys
from collections.abc import Callable, Iterable, Sequence
from typing import Concatenate, ParamSpec, TypeVar

import rclpy
from rclpy._rclpy_pybind11 import RCLError
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions

from polsun_common.parameters import ConfigError, listed_arguments
from polsun_common.shutdown import stop_request

try:
    # The C++ events executor dispatches a callback in a fraction of the Python executor's
    # time, which is what a 1 kHz head needs on a small computer. Older rclpy lacks it.
    from rclpy.experimental import EventsExecutor as _Executor
except ImportError:  # pragma: no cover - depends on the installed rclpy
    from rclpy.executors import SingleThreadedExecutor as _Executor

EXIT_BAD_CONFIG = 2

P = ParamSpec("P")
N = TypeVar("N", bound=Node)


def close_nodes(nodes: Iterable[Node]) -> None:
    """`close()` each node that has one (the driver: stop its frame thread, close its source),
    in order; before any is destroyed, so that no frame thread feeds a destroyed estimator."""
    for node in nodes:
        close = getattr(node, "close", None)
        if close is not None:
            close()


def destroyed_on_failure(init: Callable[Concatenate[N, P], None]) -> Callable[Concatenate[N, P], None]:
    """A node class's __init__ that closes and destroys the node when it raises (a bad
    parameter, a source that cannot open). The rcl node Node.__init__ made would otherwise
    live on in whoever asked for it, a composed head or a test, until the process ends:
    services and all, a ghost of that name that a `ros2 lifecycle get` may send its request
    to and wait for forever."""
    @functools.wraps(init)
    def init_or_destroy(self: N, *args: P.args, **kwargs: P.kwargs) -> None:
        try:
            init(self, *args, **kwargs)
        except BaseException:
            # AttributeError: Node.__init__ itself failed, or failed before close had anything
            # to close.
            with contextlib.suppress(AttributeError):
                close_nodes([self])
            with contextlib.suppress(AttributeError):
                self.destroy_node()
            raise
    return init_or_destroy


def run(name: str, make_node: Callable[[], Node | Sequence[Node]],
        args: list[str] | None = None) -> int:
    """rclpy.init, build the node(s), spin until a stop signal or shutdown; return the process
    exit code."""
    with stop_request() as stop:
        try:
            rclpy.init(args=listed_arguments(args), signal_handler_options=SignalHandlerOptions.NO)
        except RCLError as error:  # malformed --ros-args: rcl has already said what it could
            print(f"{name}: bad ROS arguments: {str(error).split(', at ')[0]}", file=sys.stderr,
                  flush=True)
            return EXIT_BAD_CONFIG
        try:
            made = make_node()
        except (ConfigError, ValueError) as error:
            # ValueError: polsun_core's validation of the head and solver settings.
            print(f"{name}: {error}", file=sys.stderr, flush=True)
            rclpy.try_shutdown()
            return EXIT_BAD_CONFIG
        nodes = [made] if isinstance(made, Node) else list(made)
        executor = _Executor()
        try:
            for node in nodes:
                executor.add_node(node)
            # Bounded waits: the signal handler runs, and is seen, between two of them (a signal
            # during start-up ends the run before it spins). A node that ends the run itself
            # shuts the context down.
            while nodes[0].context.ok() and not stop.requested:
                executor.spin_once(timeout_sec=0.1)
        except ExternalShutdownException:
            pass
        finally:
            close_nodes(nodes)
            executor.shutdown()
            for node in nodes:
                node.destroy_node()
            rclpy.try_shutdown()
        return max(getattr(node, "exit_code", 0) for node in nodes)


def main_of(name: str, make_node: Callable[[], Node | Sequence[Node]]) -> Callable[[], None]:
    """A console-script entry point for the node."""
    def main() -> None:
        sys.exit(run(name, make_node, sys.argv))
    return main
