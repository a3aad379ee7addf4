"""Start a node, spin it, and end cleanly: one line and exit 2 on bad parameters, exit 0 on
SIGINT or SIGTERM, never a traceback for either. A node that stops itself may set `exit_code`.
Several nodes composed in one process share the executor; they are closed in the order given."""
from __future__ import annotations

import sys
from collections.abc import Callable, Sequence

import rclpy
from rclpy._rclpy_pybind11 import RCLError
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node

from polsun_common.parameters import ConfigError

try:
    # The C++ events executor dispatches a callback in a fraction of the Python executor's
    # time, which is what a 1 kHz head needs on a small computer. Older rclpy lacks it.
    from rclpy.experimental import EventsExecutor as _Executor
except ImportError:  # pragma: no cover - depends on the installed rclpy
    from rclpy.executors import SingleThreadedExecutor as _Executor

EXIT_BAD_CONFIG = 2


def run(name: str, make_node: Callable[[], Node | Sequence[Node]],
        args: list[str] | None = None) -> int:
    """rclpy.init, build the node(s), spin until shutdown; return the process exit code."""
    # rclpy installs handlers for SIGINT and SIGTERM that shut the context down, so spin()
    # returns through ExternalShutdownException for both.
    try:
        rclpy.init(args=args)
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
    except (KeyboardInterrupt, ExternalShutdownException):
        rclpy.try_shutdown()
        return 0
    nodes = [made] if isinstance(made, Node) else list(made)
    executor = _Executor()
    try:
        for node in nodes:
            executor.add_node(node)
        # Bounded waits, so a shutdown from the signal handler is seen at once.
        while nodes[0].context.ok():
            executor.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        for node in nodes:
            close = getattr(node, "close", None)
            if close is not None:
                close()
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
