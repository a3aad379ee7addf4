"""Group decoded frames into acquisition cycles.

Rules (all times are in the frames' time base; `poll(now)` takes a clock in that base):

* Frames with the same 8-bit counter belong to one cycle. The counter is extended to a
  monotonically increasing cycle number: a counter is placed within -128..+127 cycles of the
  newest cycle number seen, so 255 -> 0 continues as 256. The first frame ever seen starts
  the numbering at its counter value; frames that would fall below 0 are late.
* A cycle is released when every configured sensor has a reading, or by `poll` once
  `cycle_timeout_s` has passed since its earliest frame (missing sensors -> STATUS_MISSING).
  Cycles are released in cycle-number order: a complete cycle waits for older open ones.
  At most `max_open_cycles` are open; opening one more releases the oldest as timed out.
* A frame for a sensor that already has a reading in its cycle is a duplicate; a frame for
  a cycle already released (or older than every cycle of a full window) is late. Both are
  dropped and counted as rejections.
* A frame whose counter maps into the released past although it arrives more than
  `cycle_timeout_s` after the newest accepted frame cannot be a late member of any known
  cycle: the head restarted or was silent for >= 128 cycles. The numbering resynchronises to
  the next number (above all numbers used) with that counter, and `resyncs` is counted.
* A bad-checksum frame from a configured sensor cannot tell its cycle (its counter is not
  trusted). Best guess: it belongs to the newest open cycle if that sensor has no reading
  there yet, otherwise to the next cycle to open (if one opens within `cycle_timeout_s`).
  That sensor is then STATUS_INVALID (u1, u2 NaN) in that cycle unless a valid frame for it
  arrives. The frame itself is counted as rejected under `bad_checksum`.

Every pushed item is counted once: ``received == accepted + sum(rejected.values())``.

The open cycles live in `max_open_cycles` slots made once, each with one list entry per
configured sensor, reused cycle after cycle: a frame is written into its slot by the sensor's
index, so assembling allocates nothing per frame (the lists of released cycles aside) and a
released cycle is three tuples (`Cycle.channels` builds per-sensor readings only on demand).
"""
from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from polsun_core.head import ChannelStatus
from polsun_driver.can_protocol import DecodedFrame, Rejection, RejectReason


@dataclass(frozen=True, slots=True)
class ChannelReading:
    """One sensor in one cycle; u1, u2 are NaN when there is no trustworthy value."""

    sensor_id: int
    u1: float
    u2: float
    status: ChannelStatus


@dataclass(frozen=True, slots=True)
class Cycle:
    """An assembled cycle; the per-sensor tuples follow the configured sensor order."""

    number: int
    stamp: float
    complete: bool
    sensor_ids: tuple[int, ...]
    u1: tuple[float, ...]
    u2: tuple[float, ...]
    status: tuple[ChannelStatus, ...]

    @property
    def channels(self) -> tuple[ChannelReading, ...]:
        """The cycle as one reading per configured sensor."""
        return tuple(map(ChannelReading, self.sensor_ids, self.u1, self.u2, self.status))


class _Slot:
    """One open cycle: a reading per configured sensor, at the sensor's index."""

    __slots__ = ("_blank", "count", "guessed", "number", "present", "stamp", "status", "u1", "u2")

    def __init__(self, size: int) -> None:
        # Templates the lists are refilled from, in place, when the slot opens a cycle.
        self._blank = ([False] * size, [math.nan] * size, [ChannelStatus.MISSING] * size)
        self.present = [False] * size
        self.guessed = [False] * size  # marked INVALID by a bad checksum, no frame of its own yet
        self.u1 = [math.nan] * size
        self.u2 = [math.nan] * size
        self.status = [ChannelStatus.MISSING] * size
        self.number = -1
        self.stamp = math.inf
        self.count = 0  # sensors with a reading, guessed ones included

    def open(self, number: int, stamp: float) -> None:
        no, nan, missing = self._blank
        self.present[:] = no
        self.guessed[:] = no
        self.u1[:] = nan
        self.u2[:] = nan
        self.status[:] = missing
        self.number, self.stamp, self.count = number, stamp, 0

    def set(self, index: int, u1: float, u2: float, status: ChannelStatus) -> None:
        if not self.present[index]:
            self.present[index] = True
            self.count += 1
        self.u1[index] = u1
        self.u2[index] = u2
        self.status[index] = status


class CycleAssembler:
    """Assembles `DecodedFrame`s / `Rejection`s into `Cycle`s; see the module rules."""

    def __init__(
        self,
        sensor_ids: Iterable[int],
        cycle_timeout_s: float,
        counter_modulo: int = 256,
        max_open_cycles: int = 4,
    ) -> None:
        self.sensor_ids = tuple(sensor_ids)
        if not self.sensor_ids or len(set(self.sensor_ids)) != len(self.sensor_ids):
            raise ValueError("sensor_ids must be non-empty and unique")
        if cycle_timeout_s <= 0 or max_open_cycles < 1 or counter_modulo < 2:
            raise ValueError("cycle_timeout_s > 0, max_open_cycles >= 1, counter_modulo >= 2 required")
        self.cycle_timeout_s = cycle_timeout_s
        self.counter_modulo = counter_modulo
        self.max_open_cycles = max_open_cycles
        self._index = {s: i for i, s in enumerate(self.sensor_ids)}
        size = len(self.sensor_ids)
        self._open: list[_Slot] = []  # ascending cycle numbers
        self._free = [_Slot(size) for _ in range(max_open_cycles)]
        self._newest: int | None = None  # highest cycle number used so far
        self._released: int | None = None  # highest cycle number released
        self._last_accept_time = -math.inf
        self._pending_invalid: dict[int, float] = {}  # sensor index -> bad-checksum time
        self.received = 0
        self.accepted = 0
        self._rejected = dict.fromkeys(RejectReason, 0)
        self.cycles_complete = 0
        self.cycles_timed_out = 0
        self.resyncs = 0
        self.invalid_marks = 0
        self._status_counts = [[0] * len(ChannelStatus) for _ in self.sensor_ids]

    def push(self, item: DecodedFrame | Rejection) -> list[Cycle]:
        """Account for one decoded frame or rejection; returns the cycles it released."""
        self.received += 1
        if isinstance(item, Rejection):
            self._rejected[item.reason] += 1
            index = self._index.get(item.sensor_id) if item.sensor_id is not None else None
            if item.reason is RejectReason.BAD_CHECKSUM and index is not None:
                self._mark_invalid(index, item.timestamp)
            return self._release_ready([])
        index = self._index.get(item.sensor_id)
        if index is None:
            self._rejected[RejectReason.UNCONFIGURED_SENSOR] += 1
            return []
        timestamp = item.timestamp
        number = self._cycle_number(item.counter, timestamp)
        if number is None:
            self._rejected[RejectReason.LATE] += 1
            return []
        released: list[Cycle] = []
        cycle = self._find(number)
        if cycle is None:
            if len(self._open) >= self.max_open_cycles:
                if number < self._open[0].number:
                    # Older than a full window: opening it would force a release out of order.
                    self._rejected[RejectReason.LATE] += 1
                    return released
                self._release_through(self._open[0].number, released)
            cycle = self._open_cycle(number, timestamp)
        elif cycle.present[index] and not cycle.guessed[index]:
            self._rejected[RejectReason.DUPLICATE] += 1
            return released
        cycle.guessed[index] = False
        cycle.set(index, item.u1, item.u2, item.status)
        if timestamp < cycle.stamp:
            cycle.stamp = timestamp
        self.accepted += 1
        if timestamp > self._last_accept_time:
            self._last_accept_time = timestamp
        return self._release_ready(released)

    def poll(self, now: float) -> list[Cycle]:
        """Release cycles whose timeout has expired at `now` (frames' time base)."""
        timeout = self.cycle_timeout_s
        if self._pending_invalid:
            self._pending_invalid = {i: t for i, t in self._pending_invalid.items()
                                     if now - t < timeout}
        expired = None
        for cycle in self._open:
            if now - cycle.stamp >= timeout:
                expired = cycle.number
        if expired is None:
            return []  # whatever completed a cycle released it already
        released: list[Cycle] = []
        # Older cycles go first so numbers stay monotonic, even if they have not expired yet.
        self._release_through(expired, released)
        return self._release_ready(released)

    def flush(self) -> list[Cycle]:
        """Release every open cycle (end of a log or shutdown)."""
        self._pending_invalid.clear()
        released: list[Cycle] = []
        if self._open:
            self._release_through(self._open[-1].number, released)
        return released

    def stats(self) -> dict[str, Any]:
        """Snapshot of the counters for diagnostics."""
        rejected = {reason.value: count for reason, count in self._rejected.items()}
        return {
            "received": self.received,
            "accepted": self.accepted,
            "rejected": rejected,
            "rejected_total": sum(rejected.values()),
            "duplicates": rejected[RejectReason.DUPLICATE.value],
            "late": rejected[RejectReason.LATE.value],
            "cycles_emitted": self.cycles_complete + self.cycles_timed_out,
            "cycles_complete": self.cycles_complete,
            "cycles_timed_out": self.cycles_timed_out,
            "resyncs": self.resyncs,
            "invalid_marks": self.invalid_marks,
            "open_cycles": len(self._open),
            "per_sensor": {s: {status.name: counts[status] for status in ChannelStatus}
                           for s, counts in zip(self.sensor_ids, self._status_counts)},
        }

    def _cycle_number(self, counter: int, timestamp: float) -> int | None:
        """Extended cycle number of `counter`, or None when the frame is late."""
        modulo = self.counter_modulo
        counter %= modulo
        if self._newest is None:
            self._newest = counter
            return counter
        delta = (counter - self._newest) % modulo
        if delta >= modulo // 2:
            delta -= modulo
        number = self._newest + delta
        if number < 0:
            return None  # a straggler from before the first cycle seen; numbers stay unsigned
        if self._released is not None and number <= self._released:
            if timestamp - self._last_accept_time <= self.cycle_timeout_s:
                return None
            self.resyncs += 1
            number = self._newest + 1 + (counter - self._newest - 1) % modulo
        self._newest = max(self._newest, number)
        return number

    def _find(self, number: int) -> _Slot | None:
        for cycle in reversed(self._open):  # most frames belong to the newest cycle
            if cycle.number == number:
                return cycle
        return None

    def _open_cycle(self, number: int, stamp: float) -> _Slot:
        cycle = self._free.pop()
        cycle.open(number, stamp)
        position = len(self._open)
        while position and self._open[position - 1].number > number:
            position -= 1
        self._open.insert(position, cycle)
        for index, timestamp in self._pending_invalid.items():
            self._set_invalid(cycle, index, timestamp)
        self._pending_invalid.clear()
        return cycle

    def _mark_invalid(self, index: int, timestamp: float) -> None:
        if self._open:
            newest = self._open[-1]
            if not newest.present[index]:
                self._set_invalid(newest, index, timestamp)
                return
        self._pending_invalid[index] = timestamp

    def _set_invalid(self, cycle: _Slot, index: int, timestamp: float) -> None:
        cycle.set(index, math.nan, math.nan, ChannelStatus.INVALID)
        cycle.guessed[index] = True
        cycle.stamp = min(cycle.stamp, timestamp)
        self.invalid_marks += 1

    def _release_ready(self, released: list[Cycle]) -> list[Cycle]:
        """Release complete cycles from the oldest open one on, appending to `released`."""
        size = len(self.sensor_ids)
        while self._open and self._open[0].count >= size:
            released.append(self._release())
        return released

    def _release_through(self, number: int, released: list[Cycle]) -> None:
        """Release every open cycle numbered <= `number`, complete or not."""
        while self._open and self._open[0].number <= number:
            released.append(self._release())

    def _release(self) -> Cycle:
        """Release the oldest open cycle and free its slot."""
        cycle = self._open.pop(0)
        self._free.append(cycle)
        self._released = cycle.number if self._released is None else max(self._released, cycle.number)
        for counts, status in zip(self._status_counts, cycle.status):
            counts[status] += 1
        complete = cycle.count == len(self.sensor_ids)
        if complete:
            self.cycles_complete += 1
        else:
            self.cycles_timed_out += 1
        return Cycle(cycle.number, cycle.stamp, complete, self.sensor_ids, tuple(cycle.u1),
                     tuple(cycle.u2), tuple(cycle.status))
