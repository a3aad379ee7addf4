"""rosbags' storage writers made durable: bounded loss on a crash, and a clean stop on a full disk.

rosbags keeps an mcap chunk in memory until it holds 1 MiB and commits a sqlite3 bag only when
it is closed, so a killed recorder loses everything still pending: seconds of an mcap recording,
the whole of a sqlite3 one. `DurableWriter` is rosbags' `Writer` with its own storage plug-ins
(the same `STORAGE_PLUGINS` table rosbags chooses from) that can `flush()`: close the pending
mcap chunk and fsync the file, or commit the sqlite3 transaction. The writer flushes once the
oldest message not yet on disk is `flush_after_ns` old in log time, so what a SIGKILL or a power
cut loses is bounded by the recording's own time.

A write that fails (ENOSPC, EIO, a sqlite3 error) raises `WriteFailed` after `salvage()`: the
bag is cut back to the last complete chunk or commit, its counts to what is on disk, and closed
with index and metadata.yaml when there is room for them; when there is not, it is left cut at
a chunk boundary, which `recover_bag` reads.
"""
from __future__ import annotations

import os
import sqlite3
from collections import defaultdict
from contextlib import suppress
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, Protocol

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.rosbag2.storage_mcap import McapWriter, PendingChunk
from rosbags.rosbag2.storage_sqlite3 import Sqlite3Writer

from polsun_common import mcap_block

if TYPE_CHECKING:
    from collections.abc import Mapping, Sequence

    from rosbags.interfaces import Connection
    from rosbags.rosbag2.enums import CompressionMode

# Errors a storage raises when the disk refuses a write.
WRITE_ERRORS = (OSError, sqlite3.Error)
NO_MESSAGE = 2**63 - 1


class WriteFailed(Exception):
    """A write failed; the bag holds the messages flushed before it (`kept`)."""

    def __init__(self, path: Path, error: BaseException, kept: int, closed: bool) -> None:
        self.path = path
        self.error = error
        self.kept = kept
        self.closed = closed
        state = ("closed, readable" if closed else
                 "no room for its index: run `recover_bag` on it")
        super().__init__(f"{path}: write failed ({_describe(error)}); recording stopped, "
                         f"{kept} messages kept ({state})")


def _describe(error: BaseException) -> str:
    if isinstance(error, OSError) and error.strerror:
        return f"{error.strerror}, errno {error.errno}"
    return str(error) or type(error).__name__


@dataclass
class OnDisk:
    """What a storage holds once flushed: messages per connection id and their time span."""

    counts: dict[int, int] = field(default_factory=dict)
    start: int = NO_MESSAGE
    end: int = 0


class DurableStorage(Protocol):
    """What `DurableWriter` needs of a storage beyond rosbags' `StorageWriter`."""

    path: Path

    def write(self, connection: Connection, timestamp: int, data: bytes | memoryview) -> None: ...

    def flush(self) -> None:
        """Make every message written so far survive a crash and a power cut."""

    def salvage(self) -> OnDisk:
        """Drop what was not flushed and say what is on disk."""

    def close(self, version: int, metadata: str) -> None: ...

    def abort(self) -> None: ...


def _write_all(fd: int, data: memoryview) -> int:
    """os.write until all of `data` is written (a write near a full disk can be short)."""
    written = 0
    while written < len(data):
        written += os.write(fd, data[written:])
    return written


class _File:
    """An unbuffered file for McapWriter: every write reaches the OS whole or raises.

    McapWriter builds chunks in memory and writes each as a few large records, so a buffer
    would only hide, until close, whether a chunk is on disk.
    """

    def __init__(self, fd: int) -> None:
        self._fd = fd

    def write(self, data: bytes | bytearray | memoryview) -> int:
        return _write_all(self._fd, memoryview(data).cast("B"))

    def tell(self) -> int:
        return os.lseek(self._fd, 0, os.SEEK_CUR)

    def fileno(self) -> int:
        return self._fd

    def truncate(self, size: int) -> None:
        os.ftruncate(self._fd, size)
        os.lseek(self._fd, size, os.SEEK_SET)

    def sync(self) -> None:
        os.fsync(self._fd)

    def close(self) -> None:
        """fsync and close: a bag closed is a bag on disk."""
        if self._fd >= 0:
            fd, self._fd = self._fd, -1
            try:
                os.fsync(fd)
            finally:
                os.close(fd)


def _sync_directory(path: Path) -> None:
    """fsync a directory, so a file just created in it survives a power cut."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


class DurableMcapWriter(McapWriter):
    """McapWriter whose chunks can be closed and fsynced on demand, and cut back on failure."""

    def __init__(self, path: Path, compression: CompressionMode) -> None:
        super().__init__(path, compression)
        buffered = self.bio
        buffered.flush()  # the magic and header record
        self.bio = _File(os.dup(buffered.fileno()))  # type: ignore[assignment]
        buffered.close()
        _sync_directory(path)
        self._on_disk = OnDisk()
        self._on_disk_end = self.bio.tell()
        self._on_disk_chunks = 0

    def write(self, connection: Connection, timestamp: int, data: bytes | memoryview) -> None:
        if self.chunk.bio.tell() + mcap_block.MESSAGE_RECORD + len(data) <= mcap_block.CHUNK_LIMIT:
            super().write(connection, timestamp, data)
            return
        # The message closes the chunk (a camera's frame does on its own): the same records,
        # written from the message's buffer rather than copied into the chunk's.
        mcap_block.write_large(self, connection.id, timestamp, data)
        self._chunk_written()

    def close_chunk(self) -> None:
        mcap_block.close_chunk(self)  # rosbags' records, written faster
        self._chunk_written()

    def _chunk_written(self) -> None:
        # A chunk and its message index are in the file: that much survives a SIGKILL.
        self._on_disk = OnDisk(dict(self.channel_stats), self.message_start_time,
                               self.message_end_time)
        self._on_disk_end = self.bio.tell()
        self._on_disk_chunks = len(self.chunks)

    def flush(self) -> None:
        if self.chunk.msgs:
            self.close_chunk()
        self.bio.sync()  # type: ignore[attr-defined]

    def salvage(self) -> OnDisk:
        # Cut a chunk written in part; what follows the last complete chunk is lost anyway.
        self.bio.truncate(self._on_disk_end)
        del self.chunks[self._on_disk_chunks:]
        self.channel_stats = {cid: self._on_disk.counts.get(cid, 0) for cid in self.channel_stats}
        self.message_start_time, self.message_end_time = self._on_disk.start, self._on_disk.end
        self.chunk = PendingChunk(NO_MESSAGE, 0, BytesIO(), defaultdict(list))
        return self._on_disk


class DurableSqlite3Writer(Sqlite3Writer):
    """Sqlite3Writer that can commit on demand and roll back to the last commit on failure."""

    def __init__(self, path: Path, compression: CompressionMode) -> None:
        super().__init__(path, compression)
        _sync_directory(path)

    def flush(self) -> None:
        # The default synchronous=FULL fsyncs the commit.
        self.conn.commit()

    def salvage(self) -> OnDisk:
        self.conn.rollback()
        rows = self.conn.execute(
            "SELECT topic_id, COUNT(*), MIN(timestamp), MAX(timestamp) FROM messages "
            "GROUP BY topic_id").fetchall()
        return OnDisk({cid: n for cid, n, _, _ in rows},
                      min((r[2] for r in rows), default=NO_MESSAGE),
                      max((r[3] for r in rows), default=0))


class DurableWriter(Writer):
    """rosbags' Writer with bounded loss on a crash and a clean stop when a write fails.

    `flush_after_ns` > 0: flush once the oldest message not on disk is that old (log time),
    checked on each write and by `flush_due`, which a recorder calls from a timer so that a
    quiet topic is flushed too. 0: never flush before close (rosbags' behaviour).
    """

    STORAGE_PLUGINS: Mapping[StoragePlugin, type[DurableStorage]] = {  # type: ignore[assignment]
        StoragePlugin.SQLITE3: DurableSqlite3Writer,
        StoragePlugin.MCAP: DurableMcapWriter,
    }

    def __init__(self, path: Path | str, *, version: Literal[8, 9],
                 storage_plugin: StoragePlugin, flush_after_ns: int = 0) -> None:
        super().__init__(path, version=version, storage_plugin=storage_plugin)
        self.flush_after_ns = flush_after_ns
        self.flushes = 0
        self._pending_since: int | None = None  # log time of the oldest message not on disk

    def _storage(self) -> DurableStorage:
        assert self.storage is not None
        return self.storage  # type: ignore[return-value]

    def add_connection(self, *args: Any, **kwargs: Any) -> Connection:
        try:
            return super().add_connection(*args, **kwargs)
        except WRITE_ERRORS as error:  # sqlite3 inserts the topic at once
            raise self._salvage(error) from error

    def write(self, connection: Connection, timestamp: int, data: bytes | memoryview) -> None:
        try:
            super().write(connection, timestamp, data)
        except WRITE_ERRORS as error:
            raise self._salvage(error) from error
        if self._pending_since is None:
            self._pending_since = timestamp
        self.flush_due(timestamp)

    def write_block(self, connections: Sequence[Connection], channel: np.ndarray,
                    log_times: np.ndarray, data: Sequence[bytes]) -> None:
        """data[i] on connections[channel[i]] at log_times[i]: what as many `write` calls
        would do, in one go for mcap (`mcap_block.write_block`)."""
        if not len(data):
            return
        if not mcap_block.supports_blocks(self):
            for index, timestamp, payload in zip(channel.tolist(), log_times.tolist(), data):
                self.write(connections[index], timestamp, payload)
            return
        try:
            mcap_block.write_block(self, connections, channel, log_times, data)
        except WRITE_ERRORS as error:
            raise self._salvage(error) from error
        if self._pending_since is None:
            self._pending_since = int(log_times[0])
        self.flush_due(int(log_times[-1]))

    def flush_due(self, now_ns: int) -> None:
        """Flush if the oldest message not on disk is `flush_after_ns` old at `now_ns`."""
        if (self.flush_after_ns and self._pending_since is not None
                and now_ns - self._pending_since >= self.flush_after_ns):
            self.flush()

    def flush(self) -> None:
        try:
            self._storage().flush()
        except WRITE_ERRORS as error:
            raise self._salvage(error) from error
        self._pending_since = None
        self.flushes += 1

    def close(self) -> None:
        try:
            super().close()
        except WRITE_ERRORS as error:
            if self.storage is None:  # the storage closed, metadata.yaml could not be written
                raise WriteFailed(self.path, error, sum(self.counts.values()), False) from error
            raise self._salvage(error) from error

    def _salvage(self, error: BaseException) -> WriteFailed:
        """Cut the bag back to what is on disk and close it if there is room."""
        storage = self._storage()
        try:
            on_disk = storage.salvage()
        except WRITE_ERRORS:
            on_disk = OnDisk()
        self.counts = {cid: on_disk.counts.get(cid, 0) for cid in self.counts}
        self.min_timestamp, self.max_timestamp = on_disk.start, on_disk.end
        self._pending_since = None
        kept = sum(self.counts.values())
        try:
            super().close()
        except WRITE_ERRORS:
            # No room for the index either: leave the storage as salvage() cut it.
            if self.storage is not None:
                with suppress(*WRITE_ERRORS):
                    if isinstance(storage, DurableMcapWriter):
                        storage.salvage()
                    storage.abort()
                self.storage = None
            return WriteFailed(self.path, error, kept, False)
        return WriteFailed(self.path, error, kept, True)
