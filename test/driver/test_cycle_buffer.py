"""The slot-based cycle buffer gives exactly what the dict-based assembler it replaced gave."""
from __future__ import annotations

import math
import random

from assembly_oracle import ReferenceAssembler
from hypothesis import given, settings
from hypothesis import strategies as st
from test_fuzz_frames import PROTOCOL, SENSORS, bulk_frames

from polsun_driver.cycle_assembly import CycleAssembler


def as_tuples(cycles) -> list[tuple]:
    """Cycles as plain tuples, NaN replaced so that equal cycles compare equal."""
    def value(x: float) -> object:
        return "nan" if math.isnan(x) else x
    return [(c.number, value(c.stamp), c.complete,
             tuple((r.sensor_id, value(r.u1), value(r.u2), r.status) for r in c.channels))
            for c in cycles]


@settings(max_examples=30, derandomize=True, deadline=None)
@given(
    seed=st.integers(0, 2**64 - 1),
    valid_share=st.floats(0.3, 1.0),
    jitter=st.sampled_from((0.0, 5e-5, 5e-3)),
    timeout=st.sampled_from((0.0003, 0.004, 0.05)),
    max_open=st.integers(1, 6),
    poll_every=st.integers(1, 9),
)
def test_same_cycles_and_counts_as_the_reference(seed, valid_share, jitter, timeout, max_open,
                                                 poll_every):
    frames = bulk_frames(random.Random(seed), 3000, valid_share, jitter)
    new = CycleAssembler(SENSORS[::-1], timeout, max_open_cycles=max_open)
    old = ReferenceAssembler(SENSORS[::-1], timeout, max_open_cycles=max_open)
    out_new, out_old = [], []
    for i, msg in enumerate(frames):
        item = PROTOCOL.decode(msg)
        out_new += new.push(item)
        out_old += old.push(item)
        if i % poll_every == 0 and math.isfinite(msg.timestamp):
            out_new += new.poll(msg.timestamp)
            out_old += old.poll(msg.timestamp)
        assert len(out_new) == len(out_old), f"frame {i}"
    out_new += new.flush()
    out_old += old.flush()
    assert as_tuples(out_new) == as_tuples(out_old)
    assert new.stats() == old.stats()
    assert new.stats()["cycles_emitted"] > 0
