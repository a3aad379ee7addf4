"""Block writes give the very bag that rosbags' per-message writes give."""
from __future__ import annotations

import filecmp

import numpy as np
import pytest

from polsun_common.bags import BagReader, BagWriter

TOPICS = ("/a", "/b", "/c")
TYPES = ("std_msgs/msg/String", "std_msgs/msg/UInt8", "geometry_msgs/msg/Vector3Stamped")


def messages(count: int, seed: int) -> tuple[np.ndarray, np.ndarray, list[bytes]]:
    """Random topics, non-decreasing log times and payloads of random sizes (some large)."""
    rng = np.random.default_rng(seed)
    topic = rng.integers(0, 3, count)
    times = np.cumsum(rng.integers(0, 1000, count)) + 10**18
    sizes = np.where(rng.random(count) < 0.01, rng.integers(1, 300_000, count),
                     rng.integers(0, 400, count))
    return topic, times, [rng.bytes(int(n)) for n in sizes]


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
@pytest.mark.parametrize("block", [1, 37, 5000, 100_000])
def test_block_writes_equal_single_writes_byte_for_byte(tmp_path, storage, block):
    topic, times, data = messages(12_000, seed=block)
    one, many = tmp_path / "one" / "bag", tmp_path / "many" / "bag"
    for path in (one, many):
        path.parent.mkdir()
        with BagWriter(path, storage) as writer:
            for name, type_name in zip(TOPICS, TYPES):
                writer.add_topic(name, type_name)
            if path == one:
                for k, t, d in zip(topic.tolist(), times.tolist(), data):
                    writer.write(TOPICS[k], t, d)
            else:
                for start in range(0, len(data), block):
                    end = start + block
                    writer.write_block(TOPICS, topic[start:end], times[start:end],
                                       data[start:end])
            assert writer.count == len(data)
    files = sorted(p.name for p in one.iterdir())
    assert files == sorted(p.name for p in many.iterdir())
    if storage == "mcap":  # sqlite3 files hold page layouts that need not repeat
        match, mismatch, errors = filecmp.cmpfiles(one, many, files, shallow=False)
        assert mismatch == [] and errors == [] and match == files
    with BagReader(many) as reader:
        got = list(reader.messages(TOPICS))
    assert [(t, d) for _, _, t, d in got] == list(zip(times.tolist(), data))
    assert [TOPICS.index(name) for name, _, _, _ in got] == topic.tolist()
