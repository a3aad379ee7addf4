"""Many messages into and out of rosbags' mcap bags at once: rosbags' own records, in numpy.

rosbags' `Writer.write` costs about 15 µs a message in Python (a BytesIO and six small writes
per record), three quarters of process_bag's time. `write_block` appends the same Message
records to the same pending chunk, with the same per-channel index entries, statistics and
chunk boundaries (a chunk closes after the record that takes it past 1 MiB), so the file is
byte for byte the one the per-message writes give (a test checks this), rosbag2's metadata
included; only the record headers and the chunks' message indexes are packed by numpy.

`read_blocks` reads a chunk at a time where rosbags' reader makes a BytesIO and a tuple per
message and merges chunks through a heap (a third of process_bag's time): it finds the wanted
messages through the chunk's message indexes, checks each record header against them, and
gives the messages in rosbags' order (log time, then file order). It serves only bags whose
chunks do not overlap in time, where that order is simply chunk after chunk; for others it
returns None and the caller reads message by message.

Both reach into rosbags' reader and writer state (chunk lists, pending chunk, counters), which
is why rosbags is pinned; the tests that compare them with rosbags' own per-message paths, byte
for byte and message for message, fail on a version that works otherwise.
"""
from __future__ import annotations

import itertools
from collections import defaultdict
from collections.abc import Iterator, Sequence
from io import BytesIO

import numpy as np
from rosbags.interfaces import Connection
from rosbags.rosbag2 import Reader, Writer
from rosbags.rosbag2.enums import CompressionMode
from rosbags.rosbag2.errors import ReaderError
from rosbags.rosbag2.storage_mcap import (
    ChunkInfo,
    McapReader,
    McapWriter,
    PendingChunk,
    decompress,
    read_exact,
)

MESSAGE_OPCODE = 0x05
CHUNK_LIMIT = 2**20
"""rosbags closes a chunk once its records pass this many bytes."""
MESSAGE_RECORD = 31
"""Bytes of a Message record besides its data (opcode, length, channel, sequence, two times)."""
# opcode, record length, channel id, sequence (0), log time, publish time (= log time)
_RECORD_HEADER = np.dtype([("op", "u1"), ("length", "<u8"), ("channel", "<u2"),
                           ("sequence", "<u4"), ("log_time", "<u8"), ("publish_time", "<u8")])


def supports_blocks(writer: Writer) -> bool:
    """True for an open mcap writer without per-message compression."""
    return (isinstance(writer.storage, McapWriter)
            and writer.compression_mode in (CompressionMode.NONE, CompressionMode.STORAGE))


def write_block(writer: Writer, connections: Sequence[Connection], channel: np.ndarray,
                log_times: np.ndarray, data: Sequence[bytes]) -> None:
    """Write data[i] on connections[channel[i]] at log_times[i] (ns), in this order, as
    `writer.write` would one by one. The writer must pass `supports_blocks`."""
    storage = writer.storage
    assert isinstance(storage, McapWriter)
    count = len(data)
    if count == 0:
        return
    ids = np.array([c.id for c in connections], dtype=np.int64)[channel]
    times = np.asarray(log_times, dtype=np.int64)
    headers = np.zeros(count, _RECORD_HEADER)
    sizes = np.fromiter(map(len, data), dtype=np.int64, count=count)
    headers["op"] = MESSAGE_OPCODE
    headers["length"] = sizes + _RECORD_HEADER.itemsize - 9  # the record after op and length
    headers["channel"] = ids
    headers["log_time"] = headers["publish_time"] = times
    record_sizes = sizes + _RECORD_HEADER.itemsize
    packed = headers.tobytes()
    step = _RECORD_HEADER.itemsize
    start = 0
    while start < count:
        chunk = storage.chunk
        filled = chunk.bio.tell()
        # Records up to and including the one that takes the chunk past the limit.
        ends = filled + np.cumsum(record_sizes[start:])
        over = np.flatnonzero(ends > CHUNK_LIMIT)
        stop = start + (int(over[0]) + 1 if over.size else len(ends))
        offsets = np.concatenate(([filled], ends[:stop - start - 1]))
        chunk.bio.write(b"".join(itertools.chain.from_iterable(zip(
            (packed[i * step:(i + 1) * step] for i in range(start, stop)),
            data[start:stop]))))
        part_ids, part_times = ids[start:stop], times[start:stop]
        distinct, first = np.unique(part_ids, return_index=True)
        # Channels in the order they first appear, as the chunk's index lists them.
        for cid in distinct[np.argsort(first)].tolist():
            mine = part_ids == cid
            chunk.msgs[cid].extend(zip(part_times[mine].tolist(), offsets[mine].tolist()))
            storage.channel_stats[cid] += int(mine.sum())
            writer.counts[cid] += int(mine.sum())
        low, high = int(part_times.min()), int(part_times.max())
        chunk.message_start_time = min(low, chunk.message_start_time)
        chunk.message_end_time = max(high, chunk.message_end_time)
        storage.message_start_time = min(low, storage.message_start_time)
        storage.message_end_time = max(high, storage.message_end_time)
        writer.min_timestamp = min(low, writer.min_timestamp)
        writer.max_timestamp = max(high, writer.max_timestamp)
        if chunk.bio.tell() > CHUNK_LIMIT:
            storage.close_chunk()
        start = stop


def _record(opcode: int, body: bytes) -> bytes:
    return bytes((opcode,)) + len(body).to_bytes(8, "little") + body


def _string(text: str) -> bytes:
    data = text.encode()
    return len(data).to_bytes(4, "little") + data


def close_chunk(storage: McapWriter) -> None:
    """rosbags' `McapWriter.close_chunk`: the same records, with each channel's message index
    packed by numpy rather than written entry by entry (a fifth of process_bag's time).
    `bag_storage.DurableMcapWriter` closes its chunks with it."""
    chunk = storage.chunk
    _write_chunk(storage, [chunk.bio.getbuffer()])


def write_large(storage: McapWriter, channel: int, timestamp: int, data: bytes | memoryview) -> None:
    """rosbags' `McapWriter.write` of a message that takes the pending chunk past CHUNK_LIMIT,
    so that the chunk closes after it: the same records, the message written to the file from
    its own buffer. rosbags copies it six times on the way, which for a camera's frames of
    megabytes is most of a recorder's time."""
    chunk = storage.chunk
    storage.message_start_time = min(timestamp, storage.message_start_time)
    storage.message_end_time = max(timestamp, storage.message_end_time)
    storage.channel_stats[channel] += 1
    chunk.message_start_time = min(timestamp, chunk.message_start_time)
    chunk.message_end_time = max(timestamp, chunk.message_end_time)
    chunk.msgs[channel].append((timestamp, chunk.bio.tell()))
    header = np.zeros(1, _RECORD_HEADER)
    header[0] = (MESSAGE_OPCODE, _RECORD_HEADER.itemsize - 9 + len(data), channel, 0, timestamp, timestamp)
    _write_chunk(storage, [chunk.bio.getbuffer(), header.tobytes(), data])


def _write_chunk(storage: McapWriter, records: list[bytes | memoryview]) -> None:
    """The pending chunk's Chunk record, its records being `records` one after another, with its
    message indexes, and a new pending chunk. Without compression the records go to the file
    as they are, each with one write."""
    chunk, out = storage.chunk, storage.bio
    size = sum(len(r) for r in records)
    if storage.compression:
        records = [storage.compressor(b"".join(records))]
    compressed = sum(len(r) for r in records)
    times = (np.array([chunk.message_start_time, chunk.message_end_time], "<u8").tobytes())
    chunk_start = out.tell()
    head = (times + size.to_bytes(8, "little") + bytes(4) + _string(storage.compression)
            + compressed.to_bytes(8, "little"))
    out.write(bytes((0x06,)) + (len(head) + compressed).to_bytes(8, "little") + head)
    for record in records:
        out.write(record)
    chunk_end = out.tell()
    offsets = []
    for cid, msgs in chunk.msgs.items():
        offsets.append((cid, out.tell()))
        entries = np.array(msgs, dtype="<u8").tobytes()
        out.write(_record(0x07, cid.to_bytes(2, "little") + len(entries).to_bytes(4, "little")
                          + entries))
    index = BytesIO()
    index.write(times + chunk_start.to_bytes(8, "little")
                + (chunk_end - chunk_start).to_bytes(8, "little")
                + (len(offsets) * 10).to_bytes(4, "little"))
    for cid, offset in offsets:
        index.write(cid.to_bytes(2, "little") + offset.to_bytes(8, "little"))
    index.write((out.tell() - chunk_end).to_bytes(8, "little") + _string(storage.compression)
                + compressed.to_bytes(8, "little") + size.to_bytes(8, "little"))
    storage.chunks.append(index)
    storage.chunk = PendingChunk(2**63 - 1, 0, BytesIO(), defaultdict(list))


Block = tuple[np.ndarray, np.ndarray, list[bytes]]
"""(index into the topics asked for, log time in ns, CDR bytes) of each message, in order."""


def read_blocks(reader: Reader, topics: Sequence[str]) -> Iterator[Block] | None:
    """The messages of these topics, one block per chunk, in the order of `Reader.messages`;
    None when the bag is not one this can read (then read message by message). Raises
    ReaderError (rosbags') for a chunk whose records disagree with its index."""
    storage = reader.storage
    storages = getattr(storage, "storages", [storage])
    if not all(isinstance(s, McapReader) and s.chunks for s in storages) or \
            reader.compression_mode == "message":
        return None
    for part in storages:
        starts = np.array([c.message_start_time for c in part.chunks])
        ends = np.array([c.message_end_time for c in part.chunks])
        offsets = np.array([c.chunk_start_offset for c in part.chunks])
        if (np.diff(offsets) <= 0).any() or (starts[1:] < ends[:-1]).any():
            return None
    return _blocks(storages, list(topics))


def _blocks(storages: list[McapReader], topics: list[str]) -> Iterator[Block]:
    for part in storages:
        wanted = {c.id: topics.index(c.topic) for c in part.connections if c.topic in topics}
        if not wanted:
            continue
        for chunk in part.chunks:
            block = _chunk_block(part, chunk, wanted)
            if block is not None:
                yield block


def _chunk_block(part: McapReader, chunk: ChunkInfo, wanted: dict[int, int]) -> Block | None:
    channels = [cid for cid in chunk.message_index_offsets if cid in wanted]
    if not channels:
        return None
    bio = part.bio
    assert bio is not None
    bio.seek(chunk.chunk_start_offset + 9 + 24)
    crc = int.from_bytes(read_exact(bio, 4), "little")
    bio.seek(chunk.chunk_start_offset + 9 + 40 + len(chunk.compression))
    raw = decompress(read_exact(bio, chunk.compressed_size), chunk.compression,
                     chunk.uncompressed_size, crc)
    times, offsets, which = [], [], []
    for cid in channels:
        bio.seek(chunk.message_index_offsets[cid] + 9 + 2)
        size = int.from_bytes(read_exact(bio, 4), "little")
        entries = np.frombuffer(read_exact(bio, size), dtype="<u8").reshape(-1, 2)
        times.append(entries[:, 0].astype(np.int64))
        offsets.append(entries[:, 1].astype(np.int64))
        which.append(np.full(len(entries), cid))
    time, offset, channel = (np.concatenate(x) for x in (times, offsets, which))
    order = np.lexsort((offset, time))  # rosbags: log time, then file order
    time, offset, channel = time[order], offset[order], channel[order]
    if (offset < 0).any() or (offset + _RECORD_HEADER.itemsize > len(raw)).any():
        raise ReaderError(f"chunk at {chunk.chunk_start_offset}: message index points outside it")
    view = np.frombuffer(raw, np.uint8)
    headers = view[offset[:, None] + np.arange(_RECORD_HEADER.itemsize)].copy().view(
        _RECORD_HEADER)[:, 0]
    ends = offset + 9 + headers["length"].astype(np.int64)
    if ((headers["op"] != MESSAGE_OPCODE) | (headers["channel"] != channel)
            | (headers["log_time"].astype(np.int64) != time) | (ends > len(raw))).any():
        raise ReaderError(f"chunk at {chunk.chunk_start_offset}: a record disagrees with the "
                          "message index")
    lookup = np.vectorize(wanted.__getitem__, otypes=[np.int64])
    starts = (offset + _RECORD_HEADER.itemsize).tolist()
    return (lookup(channel), time,
            [raw[a:b] for a, b in zip(starts, ends.tolist())])
