"""Errors of the frame sources, so the node handles one family whatever the backend."""
from __future__ import annotations

from os import PathLike


class SourceError(Exception):
    """A frame source cannot deliver frames; the node logs once, closes it and re-creates it."""


class SourceUnavailable(SourceError):
    """The source could not be opened (no such interface or channel, driver missing)."""


class SourceFailed(SourceError):
    """An open source stopped working (bus error, unreadable log)."""


class LogCorrupted(SourceFailed):
    """A log file is truncated or garbled; the frames before the damage were delivered."""

    def __init__(self, path: str | PathLike[str], frames_read: int, detail: str) -> None:
        self.path = str(path)
        self.frames_read = frames_read
        super().__init__(f"{self.path}: {detail} after {frames_read} frames")


class SourceMisconfigured(Exception):
    """A source that can never open as configured (unknown interface type, backend library
    missing, no SocketCAN in the kernel, no permission): a configuration error, not a bus
    fault, so the node stops (exit code 2) instead of retrying. `parameter` is the one to fix."""

    def __init__(self, parameter: str, message: str) -> None:
        self.parameter = parameter
        super().__init__(message)
