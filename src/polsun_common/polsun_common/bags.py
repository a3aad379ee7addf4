"""rosbag2 files (sqlite3 and mcap) through the pure-Python `rosbags` library.

The pip-wheel setup has no rosbag2, so polsun reads and writes bags itself; the bags follow
rosbag2 Jazzy's conventions (metadata.yaml version 9, CDR, the message definitions and type
hashes in the bag) so `ros2 bag info/play` on an apt machine read them, and polsun reads what
`ros2 bag record` wrote. Message types come from a rosbags typestore for Jazzy plus the
project's own .msg files, found the way ROS finds them (the ament index).
"""
from __future__ import annotations

import functools
import importlib
import itertools
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from types import TracebackType
from typing import Literal, Self

import numpy as np
from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
from rclpy.qos import QoSProfile
from rosbags.interfaces import (
    Connection,
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import Reader, StoragePlugin, WriterError
from rosbags.typesys import Stores, get_types_from_msg, get_typestore
from rosbags.typesys.store import Typestore

from polsun_common import mcap_block
from polsun_common.bag_storage import DurableWriter, WriteFailed
from polsun_common.stamps import NS_PER_S

MSGS_PACKAGE = "polsun_msgs"
STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
# rosbag2 Jazzy writes metadata version 9 (QoS profiles as a list, the type description hash).
BAG_VERSION: Literal[9] = 9
EXIT_BAG_ERROR = 1
"""Exit code of a bag tool whose bag cannot be read or written."""


class BagError(Exception):
    """A bag that cannot be opened, read or written; the message names the file."""


class BagWriteError(BagError):
    """A write failed (disk full, I/O error); the bag keeps `kept` messages."""

    def __init__(self, failure: WriteFailed) -> None:
        super().__init__(str(failure))
        self.kept = failure.kept


RECOVER_HINT = "run `recover_bag {path} OUT` to recover what it holds"


def unfinished_recording(path: Path) -> str | None:
    """Why `path` looks like a recording that was never closed (killed, power cut), else None.

    A bag directory with a storage file but no metadata.yaml, or an mcap file without the
    magic that ends a finished one.
    """
    files = [path] if path.is_file() else (
        [] if (path / "metadata.yaml").exists() else
        sorted(path.glob("*.mcap")) + sorted(path.glob("*.db3")))
    if path.is_dir() and files:
        return f"no metadata.yaml next to {files[0].name}"
    if path.is_file() and path.suffix == ".mcap" and path.stat().st_size >= 8:
        with path.open("rb") as file:
            file.seek(-8, 2)
            if file.read(8) != b"\x89MCAP0\r\n":
                return "the mcap file has no footer"
    return None


def msg_directory(package: str) -> Path:
    """The package's installed msg/ directory; for polsun_msgs the source tree as a fallback."""
    try:
        return Path(get_package_share_directory(package)) / "msg"
    except PackageNotFoundError:
        # src/polsun_common/polsun_common/bags.py -> src/polsun_msgs/msg (an unsourced checkout).
        source = Path(__file__).resolve().parents[2] / package / "msg"
        if package == MSGS_PACKAGE and source.is_dir():
            return source
        raise BagError(f"message package '{package}' is not installed (ament index)") from None


def register_package(store: Typestore, package: str) -> None:
    """Register every .msg of a package in the typestore, from its own definition files."""
    files = sorted(msg_directory(package).glob("*.msg"))
    if not files:
        raise BagError(f"no .msg files for '{package}' in {msg_directory(package)}")
    types = {}
    for path in files:
        types.update(get_types_from_msg(path.read_text(), f"{package}/msg/{path.stem}"))
    store.register(types)


@functools.cache
def typestore() -> Typestore:
    """ROS 2 Jazzy's types plus polsun_msgs (one store per process: registering parses files)."""
    store = get_typestore(Stores.ROS2_JAZZY)
    register_package(store, MSGS_PACKAGE)
    return store


def ensure_type(store: Typestore, type_name: str) -> None:
    """Make a message type known to the store, loading its package's .msg files if needed."""
    if type_name not in store.fielddefs:
        register_package(store, type_name.split("/")[0])
    if type_name not in store.fielddefs:
        raise BagError(f"message type '{type_name}' is not defined by its package's .msg files")


def message_class(type_name: str) -> type:
    """The rclpy message class of 'pkg/msg/Type'."""
    package, interface, name = type_name.split("/")
    try:
        return getattr(importlib.import_module(f"{package}.{interface}"), name)
    except (ImportError, AttributeError):
        raise BagError(f"message type '{type_name}' is not installed") from None


def topic_name(name: str) -> str:
    """Fully qualified, as rosbag2 stores topic names."""
    return name if name.startswith("/") else "/" + name


def _qos_time(nanoseconds: int) -> QosTime:
    return QosTime(sec=nanoseconds // NS_PER_S, nsec=nanoseconds % NS_PER_S)


def bag_qos(profile: QoSProfile) -> Qos:
    """An rclpy QoS profile as rosbag2 keeps it in the metadata (same enum values)."""
    return Qos(
        history=QosHistory(int(profile.history)), depth=profile.depth,
        reliability=QosReliability(int(profile.reliability)),
        durability=QosDurability(int(profile.durability)),
        deadline=_qos_time(profile.deadline.nanoseconds),
        lifespan=_qos_time(profile.lifespan.nanoseconds),
        liveliness=QosLiveliness(int(profile.liveliness)),
        liveliness_lease_duration=_qos_time(profile.liveliness_lease_duration.nanoseconds),
        avoid_ros_namespace_conventions=profile.avoid_ros_namespace_conventions)


class BagReader:
    """A bag (directory, .mcap or .db3) opened for reading; every failure is a BagError."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            self._reader = Reader(self.path)
            self._reader.open()
        except Exception as error:  # noqa: BLE001 - rosbags raises several types for unreadable files
            if (why := unfinished_recording(self.path)) is not None:
                raise BagError(
                    f"{self.path}: an unfinished recording ({why}); {RECOVER_HINT.format(path=self.path)}"
                ) from None
            raise BagError(f"{self.path}: cannot open bag: {error}") from None

    def topics(self) -> dict[str, tuple[str, int]]:
        """Topic name -> (type name, message count)."""
        return {name: (info.msgtype or "", info.msgcount)
                for name, info in self._reader.topics.items()}

    def messages(self, topics: Iterable[str]) -> Iterator[tuple[str, str, int, bytes]]:
        """(topic, type, log time ns, CDR bytes) in log-time order, for the given topics."""
        wanted = {topic_name(t) for t in topics}
        connections = [c for c in self._reader.connections if c.topic in wanted]
        if not connections:
            return
        try:
            for connection, timestamp, data in self._reader.messages(connections):
                yield connection.topic, connection.msgtype, timestamp, bytes(data)
        except Exception as error:  # noqa: BLE001 - corrupt chunks, pages or records surface as many types
            raise BagError(f"{self.path}: corrupt or truncated bag: {error}") from None

    def message_blocks(self, topics: Sequence[str], size: int = 4096
                       ) -> Iterator[mcap_block.Block]:
        """The messages of `messages(topics)` as blocks (a chunk at a time from mcap bags):
        (index into topics, log time ns, CDR bytes) per message, in log-time order."""
        names = [topic_name(t) for t in topics]
        try:
            blocks = mcap_block.read_blocks(self._reader, names)
            if blocks is not None:
                yield from blocks
                return
        except Exception as error:  # noqa: BLE001 - as in messages(): every kind of damage
            raise BagError(f"{self.path}: corrupt or truncated bag: {error}") from None
        pending: list[tuple[str, str, int, bytes]] = []
        for message in itertools.chain(self.messages(names), [None]):
            if message is not None:
                pending.append(message)
            if pending and (message is None or len(pending) == size):
                yield (np.array([names.index(m[0]) for m in pending], dtype=np.int64),
                       np.array([m[2] for m in pending], dtype=np.int64),
                       [m[3] for m in pending])
                pending = []

    def close(self) -> None:
        self._reader.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 traceback: TracebackType | None) -> None:
        self.close()


class BagWriter:
    """A new bag (mcap by default) with rosbag2 Jazzy metadata; close() makes it readable.

    With `max_loss_s`, a crash loses at most that much of the recording (log time): messages
    are flushed to disk (mcap chunk closed and fsynced, sqlite3 committed) once the oldest one
    not on disk is half that old, and by `flush_due`, which a recorder calls from a timer
    every quarter of it. A failed write raises `BagWriteError` with the bag cut back to what
    was flushed and closed if there is room.
    """

    def __init__(self, path: str | Path, storage: str = "mcap",
                 store: Typestore | None = None, max_loss_s: float | None = None) -> None:
        self.path = Path(path)
        if storage not in STORAGES:
            raise BagError(f"{self.path}: unknown storage '{storage}', expected one of "
                           f"{sorted(STORAGES)}")
        self.store = store or typestore()
        self._connections: dict[str, Connection] = {}
        flush_after_ns = 0 if max_loss_s is None else round(max_loss_s * NS_PER_S / 2)
        try:
            self._writer = DurableWriter(self.path, version=BAG_VERSION,
                                         storage_plugin=STORAGES[storage],
                                         flush_after_ns=flush_after_ns)
            self._writer.open()
        except (WriterError, OSError) as error:
            raise BagError(f"{self.path}: cannot create bag: {error}") from None

    def add_topic(self, topic: str, type_name: str, qos: Iterable[QoSProfile] = ()) -> None:
        """Declare a topic; its definition and type hash go into the bag."""
        ensure_type(self.store, type_name)
        try:
            self._connections[topic_name(topic)] = self._writer.add_connection(
                topic_name(topic), type_name, typestore=self.store,
                offered_qos_profiles=[bag_qos(p) for p in qos])
        except WriteFailed as failure:
            raise BagWriteError(failure) from None

    def has_topic(self, topic: str) -> bool:
        return topic_name(topic) in self._connections

    @property
    def count(self) -> int:
        """Messages in the bag (after a failed write: those kept)."""
        return sum(self._writer.counts.values())

    @property
    def flushes(self) -> int:
        return self._writer.flushes

    def write(self, topic: str, log_time: int, data: bytes) -> None:
        try:
            self._writer.write(self._connections[topic_name(topic)], log_time, data)
        except WriteFailed as failure:
            raise BagWriteError(failure) from None

    def flush_due(self, now_ns: int) -> None:
        """Flush if the oldest message not on disk is half of `max_loss_s` old at `now_ns`."""
        try:
            self._writer.flush_due(now_ns)
        except WriteFailed as failure:
            raise BagWriteError(failure) from None

    def write_block(self, topics: Sequence[str], topic: np.ndarray, log_times: np.ndarray,
                    data: Sequence[bytes]) -> None:
        """Write data[i] on topics[topic[i]] at log_times[i], in order: the same bag as that
        many `write` calls, and for mcap several times faster (`mcap_block`)."""
        try:
            self._writer.write_block([self._connections[topic_name(t)] for t in topics], topic,
                                     log_times, data)
        except WriteFailed as failure:
            raise BagWriteError(failure) from None

    def close(self) -> None:
        """Write the index and metadata.yaml; safe to call twice."""
        if self._writer.storage is not None:
            try:
                self._writer.close()
            except WriteFailed as failure:
                raise BagWriteError(failure) from None

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 traceback: TracebackType | None) -> None:
        # Close even on errors: what was written up to the failure stays a readable bag.
        self.close()
