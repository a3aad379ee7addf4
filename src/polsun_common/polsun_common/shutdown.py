"""Stop requests by SIGINT and SIGTERM that no later signal can interrupt.

A terminal's Ctrl-C reaches every process of its group, and `ros2 launch` then sends its own
SIGINT to each node, so a node sees two or three signals within milliseconds. rclpy's handler
shuts the context down from another thread and chains to Python's, which raises
`KeyboardInterrupt` wherever the main thread is (often inside the shutdown itself); and once
the interpreter is finalizing, Python restores the default action, so a late signal kills the
process (exit -2). Here the first signal only sets a flag that the loops read, later ones are
absorbed by the same handler, and on leaving the `with` block both signals are ignored by the
kernel for the rest of the process: an ignored signal is the one disposition that Python's
finalization leaves alone. Executables that use this pass `SignalHandlerOptions.NO` to
`rclpy.init`.
"""
from __future__ import annotations

import ctypes
import signal
from types import FrameType, TracebackType
from typing import Self

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
_LIBC = ctypes.CDLL(None)
_LIBC.signal.argtypes = (ctypes.c_int, ctypes.c_void_p)
_LIBC.signal.restype = ctypes.c_void_p
_SIG_IGN = 1


class StopRequest:
    """The process's stop request (`stop_request()`), used as `with stop_request() as stop:`
    in the main thread; `stop.requested` once a signal came."""

    def __init__(self) -> None:
        self.requested = False

    def install(self) -> Self:
        for signum in STOP_SIGNALS:
            signal.signal(signum, self._on_signal)
        return self

    def __enter__(self) -> Self:
        return self.install()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 traceback: TracebackType | None) -> None:
        # First in the kernel, so no signal arrives any more; then in Python, whose
        # signal.signal() runs this handler for any signal already caught before switching.
        # In the other order a signal caught in between would find its handler gone, and
        # Python would print a "race condition" error.
        for signum in STOP_SIGNALS:
            _LIBC.signal(signum, _SIG_IGN)
        for signum in STOP_SIGNALS:
            signal.signal(signum, signal.SIG_IGN)

    def _on_signal(self, _signum: int, _frame: FrameType | None) -> None:
        self.requested = True


_PROCESS_REQUEST = StopRequest()


def stop_request() -> StopRequest:
    """The one stop request of this process: a signal caught by the entry point while the
    node's modules were still importing (`polsun_common.entry_points`) is seen by the run."""
    return _PROCESS_REQUEST
