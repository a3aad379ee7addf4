"""SensorOrder.padded (arrays, as decoded from CDR) maps sensors as SensorOrder.cycle does."""
from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from polsun_core.estimate import SensorOrder

IDS = (7, 0, 3, 12, 5)


@settings(max_examples=200, derandomize=True, deadline=None)
@given(st.lists(st.lists(st.tuples(st.sampled_from((*IDS, 1, 99, 65535)),
                                   st.floats(allow_nan=True), st.floats(allow_nan=True),
                                   st.integers(0, 255)), max_size=9), min_size=1, max_size=12))
def test_padded_rows_map_as_each_cycle(cycles):
    """Ragged rows (missing, reordered, repeated and unknown sensors) padded to one width."""
    order = SensorOrder(IDS)
    width = max(len(c) for c in cycles)
    shape = (len(cycles), width)
    sensor_id, status = np.zeros(shape, np.uint16), np.zeros(shape, np.uint8)
    u1, u2 = np.full(shape, np.nan), np.full(shape, np.nan)
    # Padding holds id 0, a configured sensor: it must not count.
    for k, cycle in enumerate(cycles):
        for j, (sid, a, b, s) in enumerate(cycle):
            sensor_id[k, j], u1[k, j], u2[k, j], status[k, j] = sid, a, b, s
    got = order.padded(sensor_id, u1, u2, status, np.array([len(c) for c in cycles]))
    for k, cycle in enumerate(cycles):
        expected = order.cycle(*(list(x) for x in zip(*cycle))) if cycle else \
            order.cycle([], [], [], [])
        np.testing.assert_array_equal(got[0][k], expected[0])
        np.testing.assert_array_equal(got[1][k], expected[1])
        assert got[2][k].tolist() == expected[2] and got[3][k] == expected[3]
