"""Frame sources: a live CAN bus, a recorded log, or the simulated head.

All three deliver `can.Message`s through one interface (`FrameSource`) so the driver runs
the same decode and assembly path on each. `open_source(name, protocol, **params)` picks the
implementation from `SOURCES`. Errors surface as `polsun_driver.errors.SourceError`
subclasses; a source that raised is not reused: the node logs once, closes it and calls
`open_source` again with back-off.

`now()` is a clock in the time base of the frames' timestamps, to feed
`CycleAssembler.poll`; at the end of a log (`finished`) the node calls `CycleAssembler.flush`.
"""
from __future__ import annotations

import contextlib
import ctypes
import errno
import logging
import math
import os
import time
from collections import deque
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from types import TracebackType
from typing import Any, Protocol, Self

import can
import numpy as np
from can.io.generic import TextIOMessageReader
from can.io.player import MESSAGE_READERS

from polsun_driver.can_protocol import HeadProtocol, StatusBit
from polsun_driver.errors import LogCorrupted, SourceFailed, SourceMisconfigured, SourceUnavailable

STANDARD_ID_MASK = 0x7FF
WAKE_EARLY_S = 0.0001
_PR_SET_TIMERSLACK = 29
# python-can logs some failures itself (to stderr, unformatted, when nothing is configured);
# the node reports each in one line of its own.
logging.getLogger("can").addHandler(logging.NullHandler())

# errno of a bus that cannot work as configured, whatever is plugged in later, and the
# parameter to fix. Any other errno (ENODEV: no such interface yet, ENETDOWN: interface down,
# ENOENT: no such tty yet, EBUSY, EIO, ...) is a bus that may come back: retried with back-off.
PERMANENT_ERRNOS = {
    errno.EAFNOSUPPORT: "can_interface",     # socketcan: the kernel has no SocketCAN
    errno.EPROTONOSUPPORT: "can_interface",
    errno.EACCES: "can_channel",             # no permission for the device
    errno.EPERM: "can_channel",
    errno.EINVAL: "can_channel",             # not a valid channel name
    errno.ENAMETOOLONG: "can_channel",
}


def permanent_bus_error(error: BaseException) -> str | None:
    """The parameter to blame if `error` from opening a bus is permanent, else None."""
    if isinstance(error, (can.CanInterfaceNotImplementedError, ImportError, NameError)):
        # Unknown interface type, or its backend's module or library is missing (python-can
        # raises NameError for kvaser without canlib).
        return "can_interface"
    if isinstance(error, (TypeError, ValueError)):
        return "can_channel"  # a channel or option the backend rejects outright
    os_error = error if isinstance(error, OSError) else error.__cause__
    if isinstance(os_error, OSError):
        if os_error.errno is None:
            # A backend's own OSError: a driver library not found (pcan), unless it is about
            # reaching something that may come up later (socketcand's server).
            return None if isinstance(os_error, (TimeoutError, ConnectionError)) else "can_interface"
        return PERMANENT_ERRNOS.get(os_error.errno)
    return None

FrameCycle = tuple[float, Sequence[int], "Sequence[float] | np.ndarray", "Sequence[float] | np.ndarray",
                   "Sequence[bool] | np.ndarray"]
"""(time, sensor_ids, u1, u2, present): what the simulated head sends in one cycle."""


class FrameSource(Protocol):
    """What the driver node reads frames from."""

    @property
    def finished(self) -> bool:
        """True once the source will deliver no more frames (end of a log or a simulation)."""
        ...

    def recv(self, timeout: float | None) -> can.Message | None:
        """Next frame, or None if none arrived within `timeout` seconds."""
        ...

    def now(self) -> float:
        """Current time in the frames' time base."""
        ...

    def close(self) -> None:
        """Release the bus or file; idempotent."""
        ...

    def __enter__(self) -> Self: ...

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None: ...


class _Closing:
    """Context-manager support shared by the sources."""

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self):
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def head_filters(frame_ids: Sequence[int]) -> list[can.typechecking.CanFilter]:
    """Exact `can_filters` for `frame_ids`: aligned power-of-two blocks of standard IDs.

    The shipped DBC (0x300..0x33F) gives the single filter 0x300/0x7C0.
    """
    wanted = set(frame_ids)
    filters: list[can.typechecking.CanFilter] = []
    for frame_id in sorted(wanted):
        if any((frame_id ^ f["can_id"]) & f["can_mask"] == 0 for f in filters):
            continue
        size = 1
        while frame_id % (2 * size) == 0 and all(i in wanted for i in range(frame_id, frame_id + 2 * size)):
            size *= 2
        filters.append({"can_id": frame_id, "can_mask": STANDARD_ID_MASK & ~(size - 1), "extended": False})
    return filters


class CanSource(_Closing):
    """A python-can bus (socketcan, virtual, ...) with kernel filters for the head's IDs.

    Opening raises `SourceMisconfigured` for a bus that can never open as configured
    (`permanent_bus_error`) and `SourceUnavailable` for one that may appear later.
    """

    finished = False

    def __init__(
        self,
        protocol: HeadProtocol,
        interface: str = "socketcan",
        channel: str = "can0",
        bitrate: int | None = None,
        **bus_kwargs: Any,
    ) -> None:
        if bitrate is not None:
            bus_kwargs["bitrate"] = bitrate
        self.description = f"{interface}:{channel}"
        try:
            self._bus = can.Bus(
                interface=interface, channel=channel, can_filters=head_filters(protocol.frame_ids),
                **bus_kwargs,
            )
        except (can.CanError, OSError, ImportError, NameError, TypeError, ValueError) as exc:
            message = f"cannot open CAN {self.description}: {exc}"
            if (parameter := permanent_bus_error(exc)) is not None:
                raise SourceMisconfigured(parameter, message) from exc
            raise SourceUnavailable(message) from exc

    def recv(self, timeout: float | None) -> can.Message | None:
        try:
            return self._bus.recv(timeout)
        except (can.CanError, OSError) as exc:
            raise SourceFailed(f"CAN {self.description} failed: {exc}") from exc

    def now(self) -> float:
        # python-can stamps received frames with the host's epoch time.
        return time.time()

    def close(self) -> None:
        self._bus.shutdown()


class _Truncated(Exception):
    """A text log ends inside a line."""


class _CompleteLines:
    """A text file whose iteration raises `_Truncated` on a last line without newline.

    Every python-can text writer ends its lines with a newline, so a missing one means the
    file was cut; without this check the reader would deliver the cut line as a short frame.
    """

    def __init__(self, path: Path) -> None:
        self._file = path.open(encoding="utf-8")

    def __iter__(self) -> _CompleteLines:
        return self

    def __next__(self) -> str:
        line = self._file.readline()
        if not line:
            raise StopIteration
        if not line.endswith("\n"):
            raise _Truncated("file ends inside a line (truncated)")
        return line

    def close(self) -> None:
        self._file.close()


# ASC files carry their start date; absolute stamps make replays match the live run.
_READER_OPTIONS: dict[str, dict[str, object]] = {".asc": {"relative_timestamp": False}}


class LogSource(_Closing):
    """Replays a python-can log (.log candump, .asc, .blf, ...).

    `playback_rate` 1.0 replays in real time, 2.0 twice as fast, 0 as fast as possible.
    A damaged file raises `LogCorrupted` (naming the file and the frames read) once the
    frames before the damage have been delivered. A candump or ASC file cut exactly at a line
    end cannot be told from a complete one.
    """

    def __init__(self, protocol: HeadProtocol, path: str | os.PathLike[str],
                 playback_rate: float = 0.0) -> None:
        if playback_rate < 0 or not math.isfinite(playback_rate):
            raise ValueError(f"playback_rate must be >= 0, got {playback_rate}")
        self.path = Path(path)
        self.playback_rate = playback_rate
        self._wanted = frozenset(protocol.frame_ids)
        self.frames_read = 0
        self.finished = False
        self._pending: can.Message | None = None
        self._last_stamp = -math.inf
        self._origin: tuple[float, float] | None = None  # (first frame stamp, monotonic time)
        reader_type = MESSAGE_READERS.get(self.path.suffix.lower())
        if reader_type is None:
            raise ValueError(f"{self.path}: unsupported log format (have {sorted(MESSAGE_READERS)})")
        if not self.path.is_file():
            raise SourceUnavailable(f"{self.path}: no such log file")
        options = _READER_OPTIONS.get(self.path.suffix.lower(), {})
        try:
            file = _CompleteLines(self.path) if issubclass(reader_type, TextIOMessageReader) else self.path
            # python-can's readers iterate whatever they are given; its hints say "a path".
            self._reader = reader_type(file, **options)  # type: ignore[arg-type]
        except Exception as exc:
            raise LogCorrupted(self.path, 0, f"unreadable header ({exc})") from exc
        self._frames = iter(self._reader)

    def recv(self, timeout: float | None) -> can.Message | None:
        if self._pending is None:
            self._pending = self._next_frame()
            if self._pending is None:
                return None
        if self.playback_rate > 0:
            stamp0, wall0 = self._origin or (self._pending.timestamp, time.monotonic())
            self._origin = (stamp0, wall0)
            wait = wall0 + (self._pending.timestamp - stamp0) / self.playback_rate - time.monotonic()
            if timeout is not None and wait > timeout:
                time.sleep(timeout)
                return None
            if wait > 0:
                time.sleep(wait)
        msg, self._pending = self._pending, None
        self._last_stamp = msg.timestamp
        return msg

    def now(self) -> float:
        # The stamp of the last frame read, at any playback rate: a wall-clock-scaled time
        # would time cycles out while their frames are still being read at fast playback.
        return self._last_stamp

    def close(self) -> None:
        self._reader.stop()

    def _next_frame(self) -> can.Message | None:
        """Next head frame from the file, None at its end; raises `LogCorrupted`."""
        while not self.finished:
            try:
                msg = next(self._frames, None)
            except Exception as exc:
                self.finished = True
                raise LogCorrupted(self.path, self.frames_read,
                                   f"garbled ({type(exc).__name__}: {exc})") from exc
            if msg is None:
                self.finished = True
                self._check_complete()
                return None
            self.frames_read += 1
            # Same selection as the kernel filters of a live bus.
            if msg.arbitration_id in self._wanted and not msg.is_extended_id and not msg.is_error_frame:
                return msg
        return None

    def _check_complete(self) -> None:
        # A BLF header carries the file size; its reader stops silently at a cut container.
        if isinstance(self._reader, can.BLFReader):
            size = self.path.stat().st_size
            if size != self._reader.file_size:
                raise LogCorrupted(self.path, self.frames_read,
                                   f"truncated ({size} of {self._reader.file_size} bytes)")


def _least_timer_slack() -> None:
    """Linux: 1 ns of timer slack for the calling thread instead of 50 µs, so that its sleeps
    wake within the scheduler's latency and the spin after them is short (elsewhere the
    default stays, and the spin covers less of the lateness)."""
    with contextlib.suppress(OSError, AttributeError):  # no libc prctl: not Linux
        ctypes.CDLL(None).prctl(_PR_SET_TIMERSLACK, 1, 0, 0, 0)


class SimSource(_Closing):
    """Simulated head: `step()` cycles, encoded by `HeadProtocol` into the frames a head sends.

    `step` returns a `FrameCycle` ``(time, sensor_ids, u1, u2, present)`` per call, or None
    when the simulation is over. Absent sensors send no frame; a present sensor with a
    non-finite voltage sends an ADC-fault frame. Frames are stamped with the simulated time
    and go through the node's decode and assembly path like a bus's. A cycle is simulated and
    encoded before it is due (that is the head's work, not the host's), then its frames are
    delivered: `wall_clock` at the wall-clock time equal to their stamp (a live head),
    otherwise paced by `playback_rate` like `LogSource`.
    """

    def __init__(
        self,
        protocol: HeadProtocol,
        step: Callable[[], FrameCycle | None],
        playback_rate: float = 0.0,
        wall_clock: bool = False,
    ) -> None:
        if playback_rate < 0 or not math.isfinite(playback_rate):
            raise ValueError(f"playback_rate must be >= 0, got {playback_rate}")
        self._protocol = protocol
        self._step = step
        self.playback_rate = playback_rate
        self.wall_clock = wall_clock
        self.finished = False
        self._counter = 0
        self._due: deque[can.Message] = deque()
        self._staged: tuple[float, list[can.Message]] | None = None
        self._last_time = -math.inf
        self._origin: tuple[float, float] | None = None
        self._slack_set = False

    def recv(self, timeout: float | None) -> can.Message | None:
        if self._due or self.finished:
            return self._due.popleft() if self._due else None
        if self._staged is None:
            cycle = self._step()
            if cycle is None:
                self.finished = True
                return None
            self._staged = (float(cycle[0]), list(self._frames(cycle)))
            self._counter = (self._counter + 1) % 256
        sim_time, frames = self._staged
        wait = self._wait(sim_time)
        if timeout is not None and wait > timeout:
            time.sleep(timeout)
            return None
        if wait > 0 and self.wall_clock:
            # time.sleep wakes late (the timer slack, then scheduling): sleep short of the
            # stamp and spin the rest, so the frames arrive when they are stamped, as a bus's.
            # The spin ends on the monotonic clock, so a step of the wall clock cannot prolong it.
            if not self._slack_set:  # in the thread that reads, once
                _least_timer_slack()
                self._slack_set = True
            due = time.monotonic() + wait
            time.sleep(max(0.0, wait - WAKE_EARLY_S))
            while time.monotonic() < due:
                pass
        elif wait > 0:
            time.sleep(wait)
        self._staged = None
        self._last_time = sim_time
        self._due.extend(frames)
        return self._due.popleft() if self._due else None

    def _wait(self, sim_time: float) -> float:
        """Seconds until the cycle at `sim_time` is due."""
        if self.wall_clock:
            return sim_time - time.time()
        if self.playback_rate > 0:
            stamp0, wall0 = self._origin or (sim_time, time.monotonic())
            self._origin = (stamp0, wall0)
            return wall0 + (sim_time - stamp0) / self.playback_rate - time.monotonic()
        return 0.0

    def now(self) -> float:
        # The simulated time of the last cycle sent. A cycle's frames go out together, so a
        # cycle times out only once the next one is on the bus, at any playback rate.
        return self._last_time

    def close(self) -> None:
        self.finished = True
        self._due.clear()

    def _frames(self, cycle: FrameCycle) -> Iterator[can.Message]:
        sim_time, sensor_ids, u1, u2, present = cycle
        for sensor_id, v1, v2, here in zip(sensor_ids, u1, u2, present):
            if not here:
                continue
            if math.isfinite(v1) and math.isfinite(v2):
                yield self._protocol.encode(sensor_id, v1, v2, self._counter, 0, sim_time)
            else:
                yield self._protocol.encode(sensor_id, 0.0, 0.0, self._counter, StatusBit.ADC_FAULT, sim_time)


SOURCES: dict[str, Callable[..., FrameSource]] = {"can": CanSource, "log": LogSource, "sim": SimSource}


def open_source(name: str, protocol: HeadProtocol, **params: object) -> FrameSource:
    """Open the source called `name` ("can", "log" or "sim") with its keyword parameters."""
    try:
        factory = SOURCES[name]
    except KeyError:
        raise ValueError(f"unknown source {name!r}; choose one of {sorted(SOURCES)}") from None
    return factory(protocol, **params)
