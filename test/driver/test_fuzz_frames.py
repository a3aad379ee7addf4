"""Fuzz decode + assembly with valid, mutated and garbage frames (>= 100,000 in total).

Hypothesis drives two layers: structured frame lists it generates and shrinks itself, and
bulk batches of 10,000 frames each, drawn from a seeded generator whose seed and mix
Hypothesis chooses (generating 100k frames one draw at a time would take minutes).
"""
from __future__ import annotations

import math
import random
from collections import Counter
from pathlib import Path

import can
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from polsun_core.head import ChannelStatus
from polsun_driver.can_protocol import DecodedFrame, HeadProtocol, Rejection, RejectReason
from polsun_driver.cycle_assembly import CycleAssembler

DBC = Path(__file__).resolve().parents[2] / "config" / "polsun.dbc"
PROTOCOL = HeadProtocol.from_dbc(DBC)
SENSORS = (0, 1, 2, 3, 4, 5)
TIMEOUT = 0.004
FD_LENGTHS = (12, 16, 20, 24, 32, 48, 64)
PROTOCOL_REASONS = {
    RejectReason.UNKNOWN_ID, RejectReason.BAD_DLC, RejectReason.BAD_CHECKSUM, RejectReason.ERROR_FRAME,
    RejectReason.REMOTE_FRAME, RejectReason.EXTENDED_ID, RejectReason.FD_FRAME, RejectReason.DECODE_ERROR,
}
BULK_EXAMPLES = 12
BULK_FRAMES = 10_000


def expected_reason(msg: can.Message) -> RejectReason | None:
    """Independent oracle of the protocol's rejection precedence and checksum definition."""
    if msg.is_error_frame:
        return RejectReason.ERROR_FRAME
    if msg.is_remote_frame:
        return RejectReason.REMOTE_FRAME
    if msg.is_fd:
        return RejectReason.FD_FRAME
    if msg.is_extended_id:
        return RejectReason.EXTENDED_ID
    if not 0x300 <= msg.arbitration_id <= 0x33F:
        return RejectReason.UNKNOWN_ID
    data = bytes(msg.data)
    if len(data) != 8 or msg.dlc != 8:
        return RejectReason.BAD_DLC
    fid = msg.arbitration_id
    if data[7] != 0xFF ^ ((sum(data[:7]) + (fid & 0xFF) + (fid >> 8)) & 0xFF):
        return RejectReason.BAD_CHECKSUM
    return None


def feed(frames: list[can.Message]) -> None:
    """Decode and assemble `frames`; check the accounting identities and the cycles."""
    asm = CycleAssembler(SENSORS, TIMEOUT)
    tally: Counter[RejectReason] = Counter()
    decoded = 0
    cycles = []
    for i, msg in enumerate(frames):
        result = PROTOCOL.decode(msg)
        if isinstance(result, Rejection):
            assert result.reason is expected_reason(msg)
            tally[result.reason] += 1
        else:
            assert isinstance(result, DecodedFrame) and expected_reason(msg) is None
            decoded += 1
        cycles += asm.push(result)
        if i % 7 == 0 and math.isfinite(msg.timestamp):
            cycles += asm.poll(msg.timestamp)
    cycles += asm.flush()

    stats = asm.stats()
    assert stats["received"] == len(frames) == stats["accepted"] + stats["rejected_total"]
    for reason in PROTOCOL_REASONS:
        assert stats["rejected"][reason.value] == tally[reason]
    assembly_rejections = stats["duplicates"] + stats["late"] + stats["rejected"]["unconfigured_sensor"]
    assert decoded == stats["accepted"] + assembly_rejections
    numbers = [c.number for c in cycles]
    assert numbers == sorted(set(numbers)) and all(0 <= n < 2**32 for n in numbers)
    assert len(cycles) == stats["cycles_emitted"]
    for cycle in cycles:
        assert tuple(c.sensor_id for c in cycle.channels) == SENSORS
        assert cycle.complete == all(c.status is not ChannelStatus.MISSING for c in cycle.channels)


# --- structured frames, generated and shrunk by Hypothesis -------------------------------

voltages = st.floats(-4.0, 4.0)
valid = st.builds(
    PROTOCOL.encode,
    sensor_id=st.sampled_from((*SENSORS, 6, 63)),
    u1=voltages,
    u2=voltages,
    counter=st.integers(0, 3) | st.integers(0, 255),
    status_bits=st.integers(0, 15),
    timestamp=st.floats(0.0, 0.05),
)


@st.composite
def mutated(draw) -> can.Message:
    msg = draw(valid)
    change = draw(st.sampled_from(("byte", "dlc", "id", "flags")))
    if change == "byte":
        msg.data[draw(st.integers(0, 7))] ^= draw(st.integers(1, 255))
    elif change == "dlc":
        msg.data = msg.data[: draw(st.integers(0, 7))]
        msg.dlc = draw(st.integers(0, 8))
    elif change == "id":
        msg.arbitration_id = draw(st.integers(0, 0x7FF))
    else:
        msg.is_extended_id = draw(st.booleans())
        msg.is_remote_frame = draw(st.booleans())
        msg.is_fd = draw(st.booleans())
        msg.is_error_frame = draw(st.booleans())
    return msg


@st.composite
def garbage(draw) -> can.Message:
    extended = draw(st.booleans())
    fd = draw(st.booleans())
    length = draw(st.sampled_from(FD_LENGTHS) if fd else st.integers(0, 8))
    return can.Message(
        timestamp=draw(st.floats(allow_nan=True, allow_infinity=True) | st.floats(0.0, 0.05)),
        arbitration_id=draw(st.integers(0, 0x1FFFFFFF if extended else 0x7FF)),
        is_extended_id=extended,
        is_fd=fd,
        is_remote_frame=draw(st.booleans()) and not fd,
        is_error_frame=draw(st.integers(0, 9)) == 0,
        dlc=length,
        data=draw(st.binary(min_size=length, max_size=length)),
    )


@settings(max_examples=1000, derandomize=True, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.one_of(valid, mutated(), garbage()), min_size=1, max_size=150))
def test_structured_frames(frames):
    feed(frames)


# --- bulk batches: Hypothesis picks the seed and the mix, a seeded generator the frames --

def bulk_frames(rng: random.Random, n: int, valid_share: float, jitter: float) -> list[can.Message]:
    """A head streaming 6 sensors at 1 kHz, interleaved with mutations and bus garbage."""
    frames = []
    t, counter = 0.0, rng.randrange(256)
    for _ in range(n):
        t += 1e-4 + rng.uniform(-jitter, jitter)
        roll = rng.random()
        if roll < valid_share:
            if rng.random() < 0.2:
                counter = (counter + rng.choice((1, 1, 1, 2, -1, 128, rng.randrange(256)))) % 256
            msg = PROTOCOL.encode(
                rng.choice((*SENSORS, *SENSORS, 7)), rng.uniform(-3, 3), rng.uniform(-3, 3),
                counter, rng.randrange(16), t,
            )
            if rng.random() < 0.1:
                msg.data[rng.randrange(8)] ^= 1 << rng.randrange(8)
        else:
            extended = rng.random() < 0.3
            fd = rng.random() < 0.15
            length = rng.choice(FD_LENGTHS) if fd else rng.randrange(9)
            msg = can.Message(
                timestamp=t if rng.random() < 0.99 else rng.choice((math.nan, math.inf, -1.0, 1e12)),
                arbitration_id=rng.randrange(0x20000000 if extended else 0x800)
                if rng.random() < 0.7 else rng.randrange(0x300, 0x340),
                is_extended_id=extended,
                is_fd=fd,
                is_remote_frame=not fd and rng.random() < 0.05,
                is_error_frame=rng.random() < 0.02,
                dlc=length if rng.random() < 0.9 else rng.randrange(16),
                data=rng.randbytes(length),
            )
        frames.append(msg)
    return frames


@settings(max_examples=BULK_EXAMPLES, derandomize=True, deadline=None)
@given(
    seed=st.integers(0, 2**64 - 1),
    valid_share=st.floats(0.3, 0.95),
    jitter=st.sampled_from((0.0, 5e-5, 5e-3)),
)
def test_bulk_frames(seed, valid_share, jitter):
    feed(bulk_frames(random.Random(seed), BULK_FRAMES, valid_share, jitter))
