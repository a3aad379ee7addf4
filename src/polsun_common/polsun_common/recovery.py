"""Recover a recording that was never closed: an mcap cut off without its summary, or a sqlite3
bag without metadata.yaml, read as far as it is intact and written out as a valid bag.

mcap: the records are read in file order with the mcap library's non-seeking `StreamReader`
(its reads are made exact here: a short read means the file ends there, never a short
record). Every complete message whose channel and schema are known is kept, also from the
chunk the cut falls in (when it is uncompressed, as rosbags and polsun write it). After
damage that is not the end of the file, reading resumes at the next chunk that parses whole.

sqlite3: a copy of the database (and its journal, so sqlite3 rolls back the transaction that
was open, as it would on the recorder's machine) is read row by row; the input is never
modified.

`recover(IN, OUT)` returns a `RecoveryReport`: messages per topic, time span, what was cut.
"""
from __future__ import annotations

import mmap
import shutil
import sqlite3
import struct
import tempfile
from collections.abc import Iterator
from contextlib import suppress
from dataclasses import dataclass, field
from datetime import UTC, datetime
from io import BytesIO
from pathlib import Path
from typing import BinaryIO

from mcap.exceptions import McapError
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import StreamReader, get_chunk_data_stream
from rosbags.rosbag2.metadata import parse_qos
from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

from polsun_common.bag_storage import DurableWriter
from polsun_common.bags import BAG_VERSION, NS_PER_S, STORAGES

MAGIC = b"\x89MCAP0\r\n"
CHUNK_OPCODE = 0x06
SUFFIXES = {".mcap": "mcap", ".db3": "sqlite3"}
# Chunk header after opcode and length: start, end, uncompressed size, crc, compression length.
_CHUNK_HEAD = struct.Struct("<QQQII")
# What the mcap reader raises on bytes that are not a record.
_PARSE_ERRORS = (McapError, struct.error, ValueError, UnicodeDecodeError, KeyError, MemoryError)


class RecoveryError(Exception):
    """Nothing can be recovered (not a bag, unreadable); the message names the file."""


class _Cut(Exception):
    """The data ends inside a record."""


class _Exact:
    """A stream whose reads return every byte asked for or raise `_Cut`; counts its position."""

    def __init__(self, stream: BinaryIO, position: int = 0) -> None:
        self._stream = stream
        self.position = position

    def read(self, size: int = -1) -> bytes:
        data = self._stream.read(size)
        if size >= 0 and len(data) < size:
            raise _Cut
        self.position += len(data)
        return data


@dataclass
class TopicReport:
    msgtype: str
    messages: int = 0
    first_ns: int | None = None
    last_ns: int | None = None

    def add(self, log_time: int) -> None:
        self.messages += 1
        self.first_ns = log_time if self.first_ns is None else min(self.first_ns, log_time)
        self.last_ns = log_time if self.last_ns is None else max(self.last_ns, log_time)


@dataclass
class RecoveryReport:
    """What a recovery kept and what it could not."""

    source: Path
    target: Path
    storage: str
    size: int = 0
    topics: dict[str, TopicReport] = field(default_factory=dict)
    bytes_lost: int = 0
    orphans: int = 0  # messages whose channel or schema was lost
    problems: list[str] = field(default_factory=list)

    @property
    def messages(self) -> int:
        return sum(t.messages for t in self.topics.values())

    def span_s(self) -> tuple[float, float] | None:
        firsts = [t.first_ns for t in self.topics.values() if t.first_ns is not None]
        lasts = [t.last_ns for t in self.topics.values() if t.last_ns is not None]
        return (min(firsts) / NS_PER_S, max(lasts) / NS_PER_S) if firsts else None

    def lines(self) -> list[str]:
        """The report, one line per fact, for a person deciding what to do next."""
        span = self.span_s()
        lines = [f"{self.source} ({self.storage}, {self.size} bytes) -> {self.target}: "
                 f"{self.messages} messages recovered"
                 + (f", {span[0]:.3f} to {span[1]:.3f} s ({span[1] - span[0]:.3f} s, from "
                    f"{_utc(span[0])} to {_utc(span[1])})" if span else "")]
        lines += [f"  {name} ({t.msgtype}): {t.messages} messages"
                  + (f", {t.first_ns / NS_PER_S:.3f} to {t.last_ns / NS_PER_S:.3f} s"
                     if t.first_ns is not None and t.last_ns is not None else "")
                  for name, t in sorted(self.topics.items())]
        if self.storage == "mcap":
            lines.append(f"  bytes lost: {self.bytes_lost} of {self.size}")
        if self.orphans:
            lines.append(f"  messages dropped, their channel or schema lost: {self.orphans}")
        lines += [f"  {problem}" for problem in self.problems] or ["  nothing was cut"]
        return lines


def _utc(seconds: float) -> str:
    return datetime.fromtimestamp(seconds, UTC).isoformat(timespec="milliseconds")


class _Output:
    """The recovered bag: connections added as their definitions turn up."""

    def __init__(self, path: Path, storage: str) -> None:
        self.writer = DurableWriter(path, version=BAG_VERSION, storage_plugin=STORAGES[storage])
        self.writer.open()
        self._connections: dict[tuple[str, str], object] = {}

    def connection(self, topic: str, msgtype: str, encoding: str, msgdef: str, digest: str,
                   serialization: str, qos: str) -> object:
        key = (topic, msgtype)
        if key not in self._connections:
            self._connections[key] = self.writer.add_connection(
                topic, msgtype, msgdef=msgdef, rihs01=digest or type_hash(msgtype, encoding,
                                                                          msgdef),
                serialization_format=serialization, offered_qos_profiles=parse_qos(qos))
        return self._connections[key]

    def write(self, connection: object, log_time: int, data: bytes) -> None:
        self.writer.write(connection, log_time, data)  # type: ignore[arg-type]

    def close(self) -> None:
        self.writer.close()


def type_hash(msgtype: str, encoding: str, msgdef: str) -> str:
    """RIHS01 hash of a type from its definition text (with its dependencies, as bags keep it)."""
    store = get_typestore(Stores.EMPTY)
    try:
        store.register(get_types_from_idl(msgdef) if encoding == "ros2idl"
                       else get_types_from_msg(msgdef, msgtype))
        return store.hash_rihs01(msgtype)
    except Exception as error:  # noqa: BLE001 - the parsers raise several types on a damaged definition
        raise RecoveryError(f"definition of {msgtype} cannot be parsed: {error}") from None


def storage_files(path: Path) -> list[tuple[Path, str]]:
    """The storage files of a bag directory (in order) or the one file given."""
    if path.is_file():
        if path.suffix not in SUFFIXES:
            raise RecoveryError(f"{path}: not an .mcap or .db3 file")
        return [(path, SUFFIXES[path.suffix])]
    if not path.is_dir():
        raise RecoveryError(f"{path}: no such bag")
    files = [(f, SUFFIXES[f.suffix]) for f in sorted(path.iterdir()) if f.suffix in SUFFIXES]
    if not files:
        raise RecoveryError(f"{path}: no .mcap or .db3 file in it")
    if len({storage for _, storage in files}) > 1:
        raise RecoveryError(f"{path}: holds both mcap and sqlite3 files")
    return files


def recover(source: str | Path, target: str | Path, storage: str | None = None) -> RecoveryReport:
    """Write every intact message of `source` into the new bag `target`; what was kept and cut.

    `storage` of the new bag defaults to that of the input.
    """
    source, target = Path(source), Path(target)
    files = storage_files(source)
    kind = files[0][1]
    report = RecoveryReport(source, target, kind)
    if target.exists():
        raise RecoveryError(f"{target}: exists already, not overwriting")
    output = _Output(target, storage or kind)
    try:
        for path, _ in files:
            report.size += path.stat().st_size
            (_recover_mcap if kind == "mcap" else _recover_sqlite)(path, output, report)
    finally:
        output.close()
    return report


# -- mcap ---------------------------------------------------------------------------------------
class _McapState:
    """Schemas and channels seen so far, and the output connection of each channel.

    Without an output it only follows the records: to try whether a chunk parses.
    """

    def __init__(self, output: _Output | None, report: RecoveryReport) -> None:
        self.output = output
        self.report = report
        self.schemas: dict[int, Schema] = {}
        self.connections: dict[int, tuple[object | None, str, str]] = {}

    def take(self, record: object) -> None:
        if isinstance(record, Schema):
            self.schemas.setdefault(record.id, record)
        elif isinstance(record, Channel) and record.id not in self.connections:
            schema = self.schemas.get(record.schema_id)
            if schema is None:
                return  # its messages count as orphans
            connection = None if self.output is None else self.output.connection(
                record.topic, schema.name, schema.encoding, schema.data.decode(),
                record.metadata.get("topic_type_hash", ""), record.message_encoding,
                record.metadata.get("offered_qos_profiles", ""))
            self.connections[record.id] = (connection, record.topic, schema.name)
        elif isinstance(record, Message):
            known = self.connections.get(record.channel_id)
            if known is None:
                self.report.orphans += 1
                return
            connection, topic, msgtype = known
            if self.output is None:
                return
            self.output.write(connection, record.log_time, record.data)
            self.report.topics.setdefault(topic, TopicReport(msgtype)).add(record.log_time)


def _records(stream: _Exact, size: int, state: _McapState) -> int:
    """Take records from `stream` until `size` or damage; the position after the last whole one.

    A chunk whose inner records do not parse to its end is damaged as a whole: what it
    held before the damage is kept, the rest counted as lost.
    """
    end = stream.position
    reader = StreamReader(stream, skip_magic=True, emit_chunks=True,  # type: ignore[arg-type]
                          record_size_limit=max(0, size - end))
    with suppress(_Cut, *_PARSE_ERRORS):
        for record in reader.records:
            if isinstance(record, Chunk):
                data = get_chunk_data_stream(record)[0].read(record.uncompressed_size)
                if len(data) != record.uncompressed_size:
                    return end
                kept = _records(_Exact(BytesIO(data)), len(data), state)
                if kept != len(data):
                    state.report.bytes_lost += len(data) - kept
                    state.report.problems.append(
                        f"damaged chunk at byte {end}: kept its first {kept} of {len(data)} bytes")
            else:
                state.take(record)
            end = stream.position
    return end


def _partial_chunk(data: mmap.mmap, offset: int, state: _McapState) -> int:
    """The messages of an uncompressed chunk cut off at the end of the file; end of the last."""
    head = offset + 1 + 8
    if len(data) < head + _CHUNK_HEAD.size or data[offset] != CHUNK_OPCODE:
        return offset
    *_, compression_length = _CHUNK_HEAD.unpack_from(data, head)
    records = head + _CHUNK_HEAD.size + compression_length + 8
    if compression_length or len(data) < records:
        return offset  # a compressed chunk cannot be read in part
    (length,) = struct.unpack_from("<Q", data, records - 8)
    available = data[records:min(len(data), records + length)]
    kept = _records(_Exact(BytesIO(available)), len(available), state)
    return records + kept if kept else offset


def _plausible_chunk(data: mmap.mmap, offset: int) -> bool:
    """Whether a chunk record starts at `offset` whose header fits the file."""
    head = offset + 1 + 8
    if len(data) < head + _CHUNK_HEAD.size:
        return False
    (length,) = struct.unpack_from("<Q", data, offset + 1)
    start, end, _, _, compression_length = _CHUNK_HEAD.unpack_from(data, head)
    return (length <= len(data) - head and start <= end and compression_length <= 4
            and bytes(data[head + _CHUNK_HEAD.size:head + _CHUNK_HEAD.size + compression_length])
            in (b"", b"zstd", b"lz4"))


def _next_chunk(data: mmap.mmap, offset: int, state: _McapState) -> int | None:
    """The offset of the next chunk after `offset` that parses whole, if any."""
    position = offset
    while (position := data.find(bytes([CHUNK_OPCODE]), position + 1)) >= 0:
        if not _plausible_chunk(data, position):
            continue
        (length,) = struct.unpack_from("<Q", data, position + 1)
        probe = _McapState(None, RecoveryReport(state.report.source, state.report.target, "mcap"))
        probe.schemas, probe.connections = dict(state.schemas), dict(state.connections)
        record_end = position + 9 + length
        if _records(_Exact(BytesIO(data[position:record_end]), position), record_end,
                    probe) == record_end and not probe.report.problems:
            return position
    return None


def _recover_mcap(path: Path, output: _Output, report: RecoveryReport) -> None:
    state = _McapState(output, report)
    with path.open("rb") as file:
        if file.read(len(MAGIC)) != MAGIC:
            raise RecoveryError(f"{path}: not an mcap file (no magic at its start)")
        size = path.stat().st_size
        data = mmap.mmap(file.fileno(), 0, access=mmap.ACCESS_READ)
        try:
            offset = len(MAGIC)
            while offset < size:
                file.seek(offset)
                end = _records(_Exact(file, offset), size, state)
                if _ends_in_footer(data, end):
                    break
                if end >= size:
                    report.problems.append("the file ends without its summary and footer "
                                           "(the recording was not closed)")
                    break
                kept = _partial_chunk(data, end, state)
                resume = _next_chunk(data, max(end, kept), state)
                stop = size if resume is None else resume
                report.bytes_lost += stop - kept
                where = "the end of the file" if resume is None else f"byte {resume}"
                report.problems.append(
                    f"cut or damaged at byte {kept}: {stop - kept} bytes up to {where} "
                    "could not be read")
                if resume is None:
                    break
                offset = resume
        finally:
            data.close()


def _ends_in_footer(data: mmap.mmap, end: int) -> bool:
    """The reader stops after the footer and its magic: the file is complete."""
    return end + len(MAGIC) == len(data) and data[end:] == MAGIC


# -- sqlite3 ------------------------------------------------------------------------------------
def _recover_sqlite(path: Path, output: _Output, report: RecoveryReport) -> None:
    with tempfile.TemporaryDirectory(prefix="recover_bag_", dir=output.writer.path.parent) as tmp:
        copy = Path(tmp) / path.name
        shutil.copyfile(path, copy)
        for suffix in ("-journal", "-wal"):
            if (side := path.with_name(path.name + suffix)).exists():
                shutil.copyfile(side, copy.with_name(copy.name + suffix))
                report.problems.append(f"{side.name}: the transaction open at the crash was "
                                       "rolled back (messages after the last commit are lost)")
        try:
            connection = sqlite3.connect(copy)
            try:
                _copy_rows(connection, output, report)
            finally:
                connection.close()
        except sqlite3.DatabaseError as error:
            raise RecoveryError(f"{path}: not a readable sqlite3 bag: {error}") from None


def _copy_rows(db: sqlite3.Connection, output: _Output, report: RecoveryReport) -> None:
    definitions = {row[0]: row[1:] for row in db.execute(
        "SELECT topic_type, encoding, encoded_message_definition FROM message_definitions")}
    connections: dict[int, tuple[object, str, str]] = {}
    for tid, name, msgtype, serialization, qos, digest in db.execute(
            "SELECT id, name, type, serialization_format, offered_qos_profiles, "
            "type_description_hash FROM topics"):
        encoding, msgdef = definitions.get(msgtype, ("ros2msg", ""))
        if not msgdef:
            report.problems.append(f"{name}: no definition of {msgtype} in the bag, skipped")
            continue
        connections[tid] = (output.connection(name, msgtype, encoding, msgdef, digest,
                                              serialization, qos), name, msgtype)
    rows: Iterator[tuple[int, int, bytes]] = db.execute(
        "SELECT topic_id, timestamp, data FROM messages ORDER BY id")
    try:
        for tid, log_time, data in rows:
            if tid not in connections:
                report.orphans += 1
                continue
            connection, name, msgtype = connections[tid]
            output.write(connection, log_time, data)
            report.topics.setdefault(name, TopicReport(msgtype)).add(log_time)
    except sqlite3.DatabaseError as error:
        report.problems.append(f"damaged database after {report.messages} messages: {error}")
