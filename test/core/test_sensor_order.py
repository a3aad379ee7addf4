"""SensorOrder.padded (arrays, as decoded from CDR) maps sensors as SensorOrder.cycle does."""
from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from polsun_core.estimate import SensorOrder
from polsun_core.head import ChannelStatus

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


def reference_cycle(ids, sensor_ids, u1, u2, status):
    """SensorOrder.cycle written plainly: the oracle for its shortcut and its mapping."""
    v1, v2, codes, ignored = [math.nan] * len(ids), [math.nan] * len(ids), [1] * len(ids), 0
    for sid, a, b, s in zip(sensor_ids, u1, u2, status):
        if sid not in ids:
            ignored += 1
            continue
        i = ids.index(sid)
        v1[i], v2[i], codes[i] = float(a), float(b), int(s)
    return v1, v2, codes, ignored


@settings(max_examples=100, derandomize=True, deadline=None)
@given(st.lists(st.tuples(st.floats(allow_nan=True), st.floats(allow_nan=True),
                          st.sampled_from(tuple(ChannelStatus))), min_size=len(IDS),
                max_size=len(IDS)), st.permutations(range(len(IDS))))
def test_a_cycle_in_the_geometrys_order_maps_as_any_other(channels, permutation):
    """The geometry's own ids in its order (the driver's cycles: the shortcut), as a tuple or
    a list, with numpy floats and ChannelStatus members, and the same cycle reordered."""
    order = SensorOrder(IDS)
    u1, u2, status = zip(*channels)
    u1 = tuple(np.float64(x) for x in u1)
    for ids in (IDS, list(IDS), [IDS[k] for k in permutation]):
        rows = [dict(zip(IDS, col)) for col in (u1, u2, status)]
        args = (ids, [rows[0][i] for i in ids], [rows[1][i] for i in ids],
                [rows[2][i] for i in ids])
        got = order.cycle(*args)
        assert repr(got) == repr(reference_cycle(IDS, *args))
        assert all(type(x) is float for x in got[0] + got[1])
        assert all(type(x) is int for x in got[2])
