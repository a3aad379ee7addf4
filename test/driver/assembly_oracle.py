"""Oracle for the cycle buffer: the dict-per-cycle assembler it replaced, kept as it was.

`polsun_driver.cycle_assembly.CycleAssembler` implements the same rules (that module's
docstring) over preallocated slots; test_cycle_buffer.py checks that both give the same cycles,
counts and statistics on fuzzed frame streams. This one builds a dict and readings per cycle,
which is slow and obviously right.
"""
from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field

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
    """An assembled cycle; `channels` follow the configured sensor order."""

    number: int
    stamp: float
    complete: bool
    channels: tuple[ChannelReading, ...]


@dataclass(slots=True)
class _OpenCycle:
    number: int
    stamp: float
    readings: dict[int, ChannelReading] = field(default_factory=dict)
    guessed: set[int] = field(default_factory=set)  # sensors marked INVALID by a bad checksum


class ReferenceAssembler:
    """The former CycleAssembler: a dict of readings per open cycle."""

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
        self._configured = frozenset(self.sensor_ids)
        self._open: dict[int, _OpenCycle] = {}
        self._newest: int | None = None  # highest cycle number used so far
        self._released: int | None = None  # highest cycle number released
        self._last_accept_time = -math.inf
        self._pending_invalid: dict[int, float] = {}  # sensor -> bad-checksum time, next cycle
        self.received = 0
        self.accepted = 0
        self.rejected: Counter[str] = Counter({r.value: 0 for r in RejectReason})
        self.cycles_complete = 0
        self.cycles_timed_out = 0
        self.resyncs = 0
        self.invalid_marks = 0
        self.status_counts: dict[int, Counter[str]] = {
            s: Counter({c.name: 0 for c in ChannelStatus}) for s in self.sensor_ids
        }

    def push(self, item: DecodedFrame | Rejection) -> list[Cycle]:
        """Account for one decoded frame or rejection; returns the cycles it released."""
        self.received += 1
        if isinstance(item, Rejection):
            self._reject(item.reason)
            if item.reason is RejectReason.BAD_CHECKSUM and item.sensor_id in self._configured:
                self._mark_invalid(item.sensor_id, item.timestamp)
            return self._release_ready()
        if item.sensor_id not in self._configured:
            self._reject(RejectReason.UNCONFIGURED_SENSOR)
            return []
        number = self._cycle_number(item.counter, item.timestamp)
        if number is None:
            self._reject(RejectReason.LATE)
            return []
        released: list[Cycle] = []
        cycle = self._open.get(number)
        if cycle is None:
            if len(self._open) >= self.max_open_cycles:
                if number < min(self._open):
                    # Older than a full window: opening it would force a release out of order.
                    self._reject(RejectReason.LATE)
                    return released
                released += self._release_through(min(self._open))
            cycle = self._open[number] = _OpenCycle(number, item.timestamp)
            self._attach_pending(cycle)
        elif item.sensor_id in cycle.readings and item.sensor_id not in cycle.guessed:
            self._reject(RejectReason.DUPLICATE)
            return released
        cycle.guessed.discard(item.sensor_id)
        cycle.readings[item.sensor_id] = ChannelReading(item.sensor_id, item.u1, item.u2, item.status)
        cycle.stamp = min(cycle.stamp, item.timestamp)
        self.accepted += 1
        self._last_accept_time = max(self._last_accept_time, item.timestamp)
        return released + self._release_ready()

    def poll(self, now: float) -> list[Cycle]:
        """Release cycles whose timeout has expired at `now` (frames' time base)."""
        timeout = self.cycle_timeout_s
        self._pending_invalid = {s: t for s, t in self._pending_invalid.items() if now - t < timeout}
        expired = [n for n, c in self._open.items() if now - c.stamp >= timeout]
        # Older cycles go first so numbers stay monotonic, even if they have not expired yet.
        released = self._release_through(max(expired)) if expired else []
        return released + self._release_ready()

    def flush(self) -> list[Cycle]:
        """Release every open cycle (end of a log or shutdown)."""
        self._pending_invalid.clear()
        return self._release_through(max(self._open)) if self._open else []

    def stats(self) -> dict[str, object]:
        """Snapshot of the counters for diagnostics."""
        return {
            "received": self.received,
            "accepted": self.accepted,
            "rejected": dict(self.rejected),
            "rejected_total": sum(self.rejected.values()),
            "duplicates": self.rejected[RejectReason.DUPLICATE.value],
            "late": self.rejected[RejectReason.LATE.value],
            "cycles_emitted": self.cycles_complete + self.cycles_timed_out,
            "cycles_complete": self.cycles_complete,
            "cycles_timed_out": self.cycles_timed_out,
            "resyncs": self.resyncs,
            "invalid_marks": self.invalid_marks,
            "open_cycles": len(self._open),
            "per_sensor": {s: dict(c) for s, c in self.status_counts.items()},
        }

    def _reject(self, reason: RejectReason) -> None:
        self.rejected[reason.value] += 1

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

    def _mark_invalid(self, sensor_id: int, timestamp: float) -> None:
        if self._open:
            newest = self._open[max(self._open)]
            if sensor_id not in newest.readings:
                self._set_invalid(newest, sensor_id, timestamp)
                return
        self._pending_invalid[sensor_id] = timestamp

    def _attach_pending(self, cycle: _OpenCycle) -> None:
        for sensor_id, timestamp in self._pending_invalid.items():
            self._set_invalid(cycle, sensor_id, timestamp)
        self._pending_invalid.clear()

    def _set_invalid(self, cycle: _OpenCycle, sensor_id: int, timestamp: float) -> None:
        cycle.readings[sensor_id] = ChannelReading(sensor_id, math.nan, math.nan, ChannelStatus.INVALID)
        cycle.guessed.add(sensor_id)
        cycle.stamp = min(cycle.stamp, timestamp)
        self.invalid_marks += 1

    def _release_ready(self) -> list[Cycle]:
        """Release complete cycles from the oldest open one on."""
        released = []
        while self._open:
            oldest = self._open[min(self._open)]
            if len(oldest.readings) < len(self.sensor_ids):
                break
            released.append(self._release(oldest))
        return released

    def _release_through(self, number: int) -> list[Cycle]:
        """Release every open cycle numbered <= `number`, complete or not."""
        return [self._release(self._open[n]) for n in sorted(self._open) if n <= number]

    def _release(self, cycle: _OpenCycle) -> Cycle:
        del self._open[cycle.number]
        self._released = cycle.number if self._released is None else max(self._released, cycle.number)
        channels = tuple(
            cycle.readings.get(s) or ChannelReading(s, math.nan, math.nan, ChannelStatus.MISSING)
            for s in self.sensor_ids
        )
        for reading in channels:
            self.status_counts[reading.sensor_id][reading.status.name] += 1
        complete = len(cycle.readings) == len(self.sensor_ids)
        if complete:
            self.cycles_complete += 1
        else:
            self.cycles_timed_out += 1
        return Cycle(cycle.number, cycle.stamp, complete, channels)
