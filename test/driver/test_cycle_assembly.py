"""Cycle assembly: completion, timeouts, wrap-around, duplicates, late and foreign frames."""
from __future__ import annotations

import math
from pathlib import Path

import pytest

from polsun_core.head import ChannelStatus
from polsun_driver.can_protocol import HeadProtocol, RejectReason, StatusBit
from polsun_driver.cycle_assembly import CycleAssembler

DBC = Path(__file__).resolve().parents[2] / "config" / "polsun.dbc"
PROTOCOL = HeadProtocol.from_dbc(DBC)
SENSORS = (4, 1, 2)  # deliberately not sorted: cycles follow the configured order
TIMEOUT = 0.05


def frame(sensor_id, counter, t, u1=0.1, u2=-0.2, bits=0):
    return PROTOCOL.decode(PROTOCOL.encode(sensor_id, u1, u2, counter, bits, t))


def bad_checksum(sensor_id, t):
    msg = PROTOCOL.encode(sensor_id, 0.1, 0.1, 0, 0, t)
    msg.data[7] ^= 0xFF
    return PROTOCOL.decode(msg)


def push_all(asm, items):
    return [c for item in items for c in asm.push(item)]


def assert_invariant(asm):
    stats = asm.stats()
    assert stats["received"] == stats["accepted"] + stats["rejected_total"]


@pytest.fixture
def asm():
    return CycleAssembler(SENSORS, TIMEOUT)


def test_complete_cycle_is_released_on_its_last_frame(asm):
    assert push_all(asm, [frame(1, 7, 10.002), frame(4, 7, 10.001, u1=0.5)]) == []
    (cycle,) = asm.push(frame(2, 7, 10.003, u1=2.0))
    assert cycle.number == 7 and cycle.complete and cycle.stamp == 10.001
    assert [c.sensor_id for c in cycle.channels] == list(SENSORS)
    assert [c.status for c in cycle.channels] == [ChannelStatus.OK, ChannelStatus.OK, ChannelStatus.SATURATED]
    assert cycle.channels[0].u1 == pytest.approx(0.5)
    stats = asm.stats()
    assert stats["cycles_complete"] == 1 and stats["cycles_emitted"] == 1 and stats["accepted"] == 3
    assert stats["per_sensor"][2]["SATURATED"] == 1


def test_timeout_marks_missing_sensors(asm):
    push_all(asm, [frame(4, 0, 1.0), frame(2, 0, 1.01)])
    assert asm.poll(1.0 + TIMEOUT * 0.9) == []
    (cycle,) = asm.poll(1.0 + TIMEOUT)
    assert not cycle.complete
    missing = cycle.channels[1]
    assert missing.status is ChannelStatus.MISSING and math.isnan(missing.u1) and math.isnan(missing.u2)
    stats = asm.stats()
    assert stats["cycles_timed_out"] == 1 and stats["per_sensor"][1]["MISSING"] == 1


def test_wrap_around_keeps_cycle_numbers_increasing(asm):
    numbers = []
    for k in range(600):  # wraps twice
        counter = (250 + k) % 256
        numbers += [c.number for c in push_all(asm, [frame(s, counter, k * 0.01) for s in SENSORS])]
    assert numbers == list(range(250, 850))
    assert asm.stats()["resyncs"] == 0


def test_duplicates_are_counted_and_ignored(asm):
    push_all(asm, [frame(4, 3, 0.0, u1=0.3), frame(4, 3, 0.001, u1=0.9), frame(1, 3, 0.002)])
    (cycle,) = asm.push(frame(2, 3, 0.003))
    assert cycle.channels[0].u1 == pytest.approx(0.3)
    assert asm.stats()["duplicates"] == 1
    assert_invariant(asm)


def test_late_frames_are_counted_and_dropped(asm):
    push_all(asm, [frame(s, 9, 0.0) for s in SENSORS])
    push_all(asm, [frame(4, 10, 0.01)])
    assert asm.push(frame(1, 9, 0.011)) == []  # cycle 9 already released
    stats = asm.stats()
    assert stats["late"] == 1 and stats["accepted"] == 4
    assert_invariant(asm)


def test_unconfigured_sensors_are_counted(asm):
    assert asm.push(frame(5, 0, 0.0)) == []
    stats = asm.stats()
    assert stats["rejected"][RejectReason.UNCONFIGURED_SENSOR.value] == 1 and stats["open_cycles"] == 0


def test_out_of_order_frames_across_two_open_cycles(asm):
    items = [frame(4, 20, 0.0), frame(4, 21, 0.01), frame(1, 21, 0.011), frame(1, 20, 0.012)]
    assert push_all(asm, items) == []
    assert asm.push(frame(2, 21, 0.013)) == []  # 21 complete but waits for 20
    released = asm.push(frame(2, 20, 0.014))
    assert [c.number for c in released] == [20, 21] and all(c.complete for c in released)
    assert released[0].stamp == 0.0 and released[1].stamp == 0.01


def test_timeout_of_newer_cycle_releases_older_first(asm):
    push_all(asm, [frame(4, 30, 0.02), frame(1, 31, 0.0)])  # odd timestamps: 31 opened first
    released = asm.poll(0.0 + TIMEOUT)
    assert [c.number for c in released] == [30, 31]


def test_window_bound_releases_oldest():
    asm = CycleAssembler(SENSORS, TIMEOUT, max_open_cycles=2)
    push_all(asm, [frame(4, 0, 0.0), frame(4, 1, 0.001)])
    (oldest,) = asm.push(frame(4, 2, 0.002))
    assert oldest.number == 0 and not oldest.complete
    assert asm.push(frame(4, 0, 0.003)) == []  # now behind the window
    assert asm.stats()["late"] == 1


def test_bad_checksum_marks_sensor_invalid_in_open_cycle(asm):
    push_all(asm, [frame(4, 5, 0.0), frame(1, 5, 0.001)])
    (cycle,) = asm.push(bad_checksum(2, 0.002))
    assert cycle.complete and cycle.channels[2].status is ChannelStatus.INVALID
    assert math.isnan(cycle.channels[2].u1)
    stats = asm.stats()
    assert stats["rejected"]["bad_checksum"] == 1 and stats["invalid_marks"] == 1
    assert_invariant(asm)


def test_bad_checksum_with_no_open_cycle_goes_to_the_next_cycle(asm):
    asm.push(bad_checksum(1, 0.0))
    (cycle,) = push_all(asm, [frame(4, 6, 0.001), frame(2, 6, 0.002)])
    assert cycle.channels[1].status is ChannelStatus.INVALID
    assert cycle.stamp == 0.0


def test_expired_bad_checksum_guess_is_dropped(asm):
    asm.push(bad_checksum(1, 0.0))
    asm.poll(TIMEOUT)
    assert push_all(asm, [frame(4, 6, 0.1), frame(2, 6, 0.101)]) == []


def test_valid_frame_supersedes_a_bad_checksum_guess(asm):
    asm.push(frame(4, 8, 0.0))
    asm.push(bad_checksum(1, 0.001))
    push_all(asm, [frame(1, 8, 0.002, u1=0.7)])
    (cycle,) = asm.push(frame(2, 8, 0.003))
    assert cycle.channels[1].status is ChannelStatus.OK and cycle.channels[1].u1 == pytest.approx(0.7)
    assert asm.stats()["duplicates"] == 0


def test_adc_fault_frame_is_invalid(asm):
    (cycle,) = push_all(asm, [frame(4, 1, 0.0, bits=StatusBit.ADC_FAULT), frame(1, 1, 0.0), frame(2, 1, 0.0)])
    assert cycle.channels[0].status is ChannelStatus.INVALID


def test_head_restart_resynchronises_numbering(asm):
    for k in range(60):
        push_all(asm, [frame(s, k, k * 0.01) for s in SENSORS])
    # The head reboots: its counter starts again at 0, a second later.
    after = [c.number for k in range(3)
             for c in push_all(asm, [frame(s, k, 2.0 + k * 0.01) for s in SENSORS])]
    assert after == [256, 257, 258]
    assert asm.stats()["resyncs"] == 1 and asm.stats()["late"] == 0


def test_flush_releases_everything(asm):
    push_all(asm, [frame(4, 1, 0.0), frame(4, 2, 0.01)])
    assert [c.number for c in asm.flush()] == [1, 2]
    assert asm.stats()["open_cycles"] == 0


def test_rejections_from_the_protocol_are_counted_by_reason(asm):
    msg = PROTOCOL.encode(1, 0.0, 0.0, 0)
    msg.arbitration_id = 0x100
    asm.push(PROTOCOL.decode(msg))
    assert asm.stats()["rejected"]["unknown_id"] == 1
    assert_invariant(asm)


def test_bad_parameters():
    with pytest.raises(ValueError):
        CycleAssembler([], TIMEOUT)
    with pytest.raises(ValueError):
        CycleAssembler([1, 1], TIMEOUT)
    with pytest.raises(ValueError):
        CycleAssembler([1], 0.0)
