"""Block writes give the very bag that rosbags' per-message writes give."""
from __future__ import annotations

import filecmp

import numpy as np
import pytest
from rosbags.rosbag2 import StoragePlugin, Writer

from polsun_common import mcap_block
from polsun_common.bags import BagError, BagReader, BagWriter, typestore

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


def flat(blocks, topics) -> list[tuple[str, int, bytes]]:
    return [(topics[k], t, d) for index, times, data in blocks
            for k, t, d in zip(index.tolist(), times.tolist(), data)]


@pytest.mark.parametrize(("storage", "ordered", "fast"), [
    ("mcap", True, True), ("mcap", False, False), ("sqlite3", True, False)])
def test_blocks_read_what_rosbags_reads_message_by_message(tmp_path, storage, ordered, fast):
    """Same messages, same order; chunk by chunk where the chunks do not overlap in time
    (ties at chunk boundaries included), else through rosbags' own reader."""
    topic, times, data = messages(20_000, seed=3)
    times = times // 4000 * 4000  # many equal log times, some across chunk boundaries
    if not ordered:
        times = np.random.default_rng(0).permutation(times)
    path = tmp_path / "bag"
    with BagWriter(path, storage) as writer:
        for name, type_name in zip(TOPICS, TYPES):
            writer.add_topic(name, type_name)
        writer.write_block(TOPICS, topic, times, data)
    for wanted in (TOPICS, TOPICS[1:], ("/c", "/a")):
        with BagReader(path) as reader:
            expected = [(name, t, d) for name, _, t, d in reader.messages(wanted)]
            assert (mcap_block.read_blocks(reader._reader, wanted) is not None) == fast
            assert flat(reader.message_blocks(wanted), wanted) == expected
        assert len(expected) == sum(TOPICS[k] in wanted for k in topic.tolist())


def test_a_record_that_disagrees_with_the_index_is_refused(tmp_path):
    topic, times, data = messages(3000, seed=4)
    path = tmp_path / "bag"
    with BagWriter(path) as writer:
        for name, type_name in zip(TOPICS, TYPES):
            writer.add_topic(name, type_name)
        writer.write_block(TOPICS, topic, times, data)
    file = path / "bag.mcap"
    raw = bytearray(file.read_bytes())
    first = raw.index(bytes([0x05]) + (len(data[0]) + 22).to_bytes(8, "little"))
    raw[first + 11 + 6] ^= 0xFF  # the first message's log time
    file.write_bytes(bytes(raw))
    with BagReader(path) as reader, pytest.raises(BagError, match="disagrees with the message"):
        list(reader.message_blocks(TOPICS))


def test_bag_writer_chunks_equal_rosbags_own_byte_for_byte(tmp_path):
    """BagWriter closes its chunks with mcap_block.close_chunk: the file is the one rosbags'
    own Writer gives for the same messages."""
    topic, times, data = messages(8000, seed=9)
    ours, theirs = tmp_path / "ours" / "bag", tmp_path / "theirs" / "bag"
    ours.parent.mkdir()
    theirs.parent.mkdir()
    with BagWriter(ours) as writer:
        for name, type_name in zip(TOPICS, TYPES):
            writer.add_topic(name, type_name)
        writer.write_block(TOPICS, topic, times, data)
    reference = Writer(theirs, version=9, storage_plugin=StoragePlugin.MCAP)
    reference.open()
    connections = [reference.add_connection(name, type_name, typestore=typestore(),
                                            offered_qos_profiles=[])
                   for name, type_name in zip(TOPICS, TYPES)]
    for k, t, d in zip(topic.tolist(), times.tolist(), data):
        reference.write(connections[k], t, d)
    reference.close()
    files = sorted(p.name for p in theirs.iterdir())
    match, mismatch, errors = filecmp.cmpfiles(ours, theirs, files, shallow=False)
    assert match == files and mismatch == errors == []


def test_messages_larger_than_a_chunk_are_written_as_rosbags_writes_them(tmp_path):
    """A camera's frames close their chunk on their own: BagWriter writes them from their own
    buffers (mcap_block.write_large), and the file is the one rosbags' Writer gives."""
    rng = np.random.default_rng(12)
    count = 60
    topic = rng.integers(0, 3, count)
    times = np.cumsum(rng.integers(0, 1000, count)) + 10**18
    # small ones between frames of 1-3 MB, and some just around the chunk's limit
    sizes = np.where(rng.random(count) < 0.5, rng.integers(1_000_000, 3_000_000, count),
                     rng.integers(0, 2000, count))
    sizes[:6] = [mcap_block.CHUNK_LIMIT - mcap_block.MESSAGE_RECORD - d for d in (-1, 0, 1, 2, 100, 5000)]
    data = [rng.bytes(int(n)) for n in sizes]
    ours, theirs = tmp_path / "ours" / "bag", tmp_path / "theirs" / "bag"
    ours.parent.mkdir()
    theirs.parent.mkdir()
    with BagWriter(ours) as writer:
        for name, type_name in zip(TOPICS, TYPES):
            writer.add_topic(name, type_name)
        for k, t, d in zip(topic.tolist(), times.tolist(), data):
            writer.write(TOPICS[k], t, memoryview(d))
    reference = Writer(theirs, version=9, storage_plugin=StoragePlugin.MCAP)
    reference.open()
    connections = [reference.add_connection(name, type_name, typestore=typestore(),
                                            offered_qos_profiles=[])
                   for name, type_name in zip(TOPICS, TYPES)]
    for k, t, d in zip(topic.tolist(), times.tolist(), data):
        reference.write(connections[k], t, d)
    reference.close()
    files = sorted(p.name for p in theirs.iterdir())
    match, mismatch, errors = filecmp.cmpfiles(ours, theirs, files, shallow=False)
    assert match == files and mismatch == errors == []
    with BagReader(ours) as reader:
        assert [(t, d) for _, _, t, d in reader.messages(TOPICS)] == list(zip(times.tolist(), data))
