"""rosbag2 I/O with rosbags, messages as rclpy objects (CDR via rclpy.serialization).

Connections carry the ROS 2 Jazzy message definitions of rosbags' typestore, so ``ros2 bag``
and rosbags both read what we write. Neither importing the message packages nor
``rclpy.serialization`` starts DDS.

Interrupted writes: rosbags' sqlite3 writer keeps one transaction open until ``close()``, and
its mcap writer keeps the chunk index in memory until the footer. With ``storage='sqlite3'``
(and the default ``crash_safe=True``) every message is committed at once (or at each
``flush()`` with ``commit_each=False``), so a killed process leaves a ``.db3`` that
``read_messages`` still reads (it falls back to the storage file when
``metadata.yaml`` is missing). An interrupted ``.mcap`` cannot be read; use sqlite3 where a run
may be killed.
"""
from __future__ import annotations

import importlib
import struct
from collections.abc import Iterable, Iterator
from contextlib import suppress
from functools import cache
from pathlib import Path
from types import TracebackType
from typing import Any, Literal

from rclpy.serialization import deserialize_message, serialize_message
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability
from rosbags.interfaces import QosTime as _QosTime
from rosbags.rosbag2 import CompressionFormat, CompressionMode, Reader, StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore

from stereo_dic.errors import BagError
from stereo_dic.ros import topics as names
from stereo_dic.ros.image import stamp_to_ns
from stereo_dic.ros.sync import PairSynchronizer, Stamped

_STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}
_INFINITE = _QosTime(9223372036, 854775807)  # RMW_DURATION_INFINITE as rosbag2 records it
#: offered QoS recorded in a bag's metadata for latched topics (camera_info, seeds), in rosbags'
#: own type: ros/qos.latched_qos() as rosbag2 writes it, so ``ros2 bag play`` latches them
LATCHED_QOS = Qos(QosHistory.KEEP_LAST, 1, QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL,
                  _INFINITE, _INFINITE, QosLiveliness.AUTOMATIC, _INFINITE, False)


@cache
def typestore():
    """The ROS 2 Jazzy typestore of rosbags (message definitions and hashes)."""
    return get_typestore(Stores.ROS2_JAZZY)


def msgtype_of(msg: Any) -> str:
    """'sensor_msgs/msg/Image' for an rclpy sensor_msgs.msg.Image instance."""
    cls = type(msg)
    package = cls.__module__.split(".")[0]
    return f"{package}/msg/{cls.__name__}"


@cache
def message_class(msgtype: str) -> type:
    """The rclpy message class of 'pkg/msg/Name'."""
    try:
        package, kind, name = msgtype.split("/")
        return getattr(importlib.import_module(f"{package}.{kind}"), name)
    except (ValueError, ImportError, AttributeError):
        raise BagError(f"message type {msgtype!r} is not installed as a Python message "
                       "package; install it or skip that topic") from None


def message_to_raw(msg: Any) -> bytes:
    """rclpy message -> CDR bytes (what a bag stores and rclpy publishes raw)."""
    return serialize_message(msg)


@cache
def starts_with_header(msgtype: str) -> bool:
    """Whether messages of 'pkg/msg/Name' start with a std_msgs/Header (so that
    ``header_stamp_ns`` and ``shift_header_stamp`` apply to their CDR bytes); cached: the
    player asks it for every message of a looped pass."""
    fields = message_class(msgtype).get_fields_and_field_types()
    return next(iter(fields.items()), None) == ("header", "std_msgs/Header")


def header_stamp_ns(raw: bytes | memoryview) -> int:
    """The header stamp of a CDR-serialised message whose first field is a std_msgs/Header
    (int32 sec, uint32 nanosec after the 4-byte encapsulation), without deserialising it."""
    order = "<" if raw[1] & 1 else ">"
    sec, nanosec = struct.unpack_from(f"{order}iI", raw, 4)
    return sec * 1_000_000_000 + nanosec


def shift_header_stamp(raw: bytes | memoryview, shift_ns: int) -> bytes:
    """The CDR bytes of such a message with its header stamp moved by ``shift_ns``, the rest
    byte for byte: what deserialising, shifting and serialising again gives, for a copy of the
    bytes (a looped 1.25 MB image costs the player about 0.1 ms instead of a few ms)."""
    out = bytearray(raw)
    order = "<" if out[1] & 1 else ">"
    sec, nanosec = divmod(header_stamp_ns(out) + shift_ns, 1_000_000_000)
    struct.pack_into(f"{order}iI", out, 4, sec, nanosec)
    return bytes(out)


def raw_to_message(raw: bytes | memoryview, msgtype: str) -> Any:
    """CDR bytes of type 'pkg/msg/Name' -> rclpy message."""
    try:
        return deserialize_message(bytes(raw), message_class(msgtype))
    except BagError:
        raise
    except Exception as err:  # rclpy raises a bare RuntimeError-like on bad CDR
        if isinstance(err.__cause__ or err.__context__, KeyboardInterrupt):
            # Ctrl-C while rclpy's extension built the message: pybind11 turns it into a
            # TypeError ("Unable to convert function return value"); a stop, not a bad message
            raise KeyboardInterrupt from None
        raise BagError(f"cannot deserialise a {msgtype} message: {err}") from None


class BagWriter:
    """Writes rclpy messages to a new rosbag2 directory; use as a context manager.

    ``latched_suffixes``: topics ending in one of these are recorded with the transient-local
    QoS, so ``ros2 bag play`` republishes them latched (camera_info). ``page_size`` (sqlite3):
    bytes per database page; 65536 halves the CPU of writing megabyte images (fewer overflow
    pages per message: 0.9 instead of 1.7-2.3 ms per 1.25 MB image, docs/record.md).
    """

    def __init__(self, path: str | Path, *, storage: Literal["mcap", "sqlite3"] = "mcap",
                 compress: bool = False, crash_safe: bool = True, commit_each: bool = True,
                 latched_suffixes: tuple[str, ...] = ("camera_info",),
                 page_size: int | None = None) -> None:
        if storage not in _STORAGES:
            raise BagError(f"unknown bag storage {storage!r}; use 'mcap' or 'sqlite3'")
        self.path = Path(path)
        if self.path.exists():
            raise BagError(f"{self.path} exists already; choose a new output path")
        self.storage = storage
        self.crash_safe = crash_safe
        self.commit_each = commit_each
        self.latched_suffixes = latched_suffixes
        self.page_size = page_size
        self._writer = Writer(self.path, version=Writer.VERSION_LATEST,
                              storage_plugin=_STORAGES[storage])
        if compress:
            # mcap compresses chunks; sqlite3 can only compress each message (both zstd)
            mode = CompressionMode.STORAGE if storage == "mcap" else CompressionMode.MESSAGE
            self._writer.set_compression(mode, CompressionFormat.ZSTD)
        self._connections: dict[str, Any] = {}
        self._open = False
        self.counts: dict[str, int] = {}

    def open(self) -> BagWriter:
        try:
            self._writer.open()
        except Exception as err:
            raise BagError(f"cannot create bag {self.path}: {err}") from None
        self._open = True
        conn = getattr(getattr(self._writer, "storage", None), "conn", None)
        if self.crash_safe and conn is not None:
            # A commit then hands the data to the OS without waiting for the disk (fsync):
            # ~1 ms instead of ~18 ms per message. A killed process still leaves every
            # committed message readable; only an OS crash or power cut could lose the tail.
            conn.execute("PRAGMA synchronous=OFF")
        if self.page_size and conn is not None:
            # takes effect on the still empty database with a VACUUM (instant now)
            conn.execute(f"PRAGMA page_size={int(self.page_size)}")
            conn.execute("VACUUM")
        return self

    def __enter__(self) -> BagWriter:
        return self.open()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        if exc is None:
            self.close()
            return
        # keep what was written readable, and let the original error through
        with suppress(Exception):
            self.close()

    def close(self) -> None:
        """Finish the bag (index, metadata.yaml). Safe to call twice."""
        if self._open:
            self._open = False
            self._writer.close()

    def _connection(self, topic: str, msgtype: str) -> Any:
        conn = self._connections.get(topic)
        if conn is not None:
            if conn.msgtype != msgtype:
                raise BagError(f"topic {topic} already holds {conn.msgtype}, not {msgtype}")
            return conn
        if msgtype not in typestore().fielddefs:
            raise BagError(f"message type {msgtype} is not in the ROS 2 Jazzy typestore")
        qos = [LATCHED_QOS] if topic.endswith(self.latched_suffixes) else []
        conn = self._writer.add_connection(topic, msgtype, typestore=typestore(),
                                           offered_qos_profiles=qos)
        self._connections[topic] = conn
        self.counts[topic] = 0
        return conn

    def write(self, topic: str, msg: Any, stamp_ns: int) -> None:
        """Append an rclpy message, registering the topic on first use."""
        self.write_raw(topic, msgtype_of(msg), serialize_message(msg), stamp_ns)

    def write_raw(self, topic: str, msgtype: str, raw: bytes | memoryview,
                  stamp_ns: int) -> None:
        """Append CDR bytes of ``msgtype`` (e.g. copied from another bag)."""
        if not self._open:
            raise BagError(f"bag {self.path} is not open for writing")
        conn = self._connection(topic, msgtype)
        self._writer.write(conn, int(stamp_ns), raw)
        self.counts[topic] += 1
        if self.crash_safe and self.commit_each:
            self.flush()

    def flush(self) -> None:
        """Commit what was written (sqlite3): a killed process leaves it readable. A commit
        costs ~1-2 ms (the rollback journal is created and removed), so a writer of many
        messages per step (``commit_each=False``) commits once per step instead."""
        # rosbags has no public flush; its sqlite3 storage exposes the connection
        conn = getattr(getattr(self._writer, "storage", None), "conn", None)
        if self._open and conn is not None:
            conn.commit()


def _open_reader(path: str | Path) -> Reader:
    path = Path(path)
    if not path.exists():
        raise BagError(f"bag {path} does not exist")
    target = path
    if path.is_dir() and not (path / "metadata.yaml").exists():
        # an interrupted recording: read the storage file itself
        files = sorted([*path.glob("*.db3"), *path.glob("*.mcap")])
        if not files:
            raise BagError(f"{path} is not a rosbag2 directory (no metadata.yaml, .db3, .mcap)")
        target = files[0]
    try:
        reader = Reader(target)
        reader.open()
    except Exception as err:
        raise BagError(f"cannot read bag {path}: {' '.join(str(err).split())}") from None
    return reader


def bag_topics(path: str | Path) -> dict[str, tuple[str, int]]:
    """topic -> (msgtype, message count)."""
    reader = _open_reader(path)
    try:
        return {name: (info.msgtype or "", int(info.msgcount))
                for name, info in reader.topics.items()}
    finally:
        reader.close()


def bag_extent(path: str | Path) -> tuple[int, int, int]:
    """(message count, first and last bag time in ns) from the bag's index, without reading
    the messages."""
    reader = _open_reader(path)
    try:
        count = int(reader.message_count)
        return count, int(reader.start_time) if count else 0, int(reader.end_time) if count else 0
    finally:
        reader.close()


def require_topics(path: str | Path, topics: Iterable[str]) -> dict[str, tuple[str, int]]:
    """bag_topics, or BagError naming the missing topics and the ones present."""
    present = bag_topics(path)
    missing = [t for t in topics if t not in present]
    if missing:
        raise BagError(f"bag {path} has no topic {', '.join(missing)}; it has: "
                       f"{', '.join(sorted(present)) or 'none'}")
    return present


def read_raw(path: str | Path, topics: Iterable[str] | None = None
             ) -> Iterator[tuple[str, str, int, bytes]]:
    """(topic, msgtype, bag time ns, CDR bytes) in bag time order."""
    reader = _open_reader(path)
    try:
        if reader.message_count == 0:
            raise BagError(f"bag {path} holds no messages")
        wanted = None if topics is None else set(topics)
        conns = [c for c in reader.connections if wanted is None or c.topic in wanted]
        if not conns:
            return
        try:
            for conn, stamp, raw in reader.messages(connections=conns):
                yield conn.topic, conn.msgtype, stamp, raw
        except BagError:
            raise
        except Exception as err:
            raise BagError(f"bag {path} is corrupt: {' '.join(str(err).split())}") from None
    finally:
        reader.close()


def read_messages(path: str | Path, topics: Iterable[str] | None = None
                  ) -> Iterator[tuple[str, int, Any]]:
    """(topic, bag time ns, rclpy message) in bag time order, optionally for some topics."""
    for topic, msgtype, stamp, raw in read_raw(path, topics):
        yield topic, stamp, raw_to_message(raw, msgtype)


def read_result_clouds(path: str | Path, *, namespace: str = names.NAMESPACE,
                       present: dict[str, tuple[str, int]] | None = None
                       ) -> Iterator[tuple[str, int, Any]]:
    """(role, header stamp ns, PointCloud2) of every result-topic message, in bag time order.

    Roles are the keys of ``topics.RESULT_TOPICS``; ``present``: the bag's ``bag_topics``
    when the caller has them already. BagError when the bag has none of the result topics.
    """
    role_of = {names.absolute(rel, namespace): role for role, rel in names.RESULT_TOPICS.items()}
    present = bag_topics(path) if present is None else present
    wanted = [t for t in role_of if t in present]
    if not wanted:
        raise BagError(f"bag {path} holds none of the result topics {', '.join(role_of)}; it "
                       f"has: {', '.join(sorted(present)) or 'none'}; is it the results of "
                       f"`stereo-dic process` (namespace {namespace})?")
    # checked here, not on the first next(): callers get the BagError before reading anything
    return ((role_of[topic], stamp_to_ns(msg.header.stamp), msg)
            for topic, _, msg in read_messages(path, wanted))


def iter_stereo_pairs(path: str | Path, *, left_topic: str = names.LEFT_IMAGE,
                      right_topic: str = names.RIGHT_IMAGE, slop_s: float = 0.0,
                      queue_size: int = 10) -> Iterator[tuple[int, Any, Any]]:
    """(left header stamp ns, left Image, right Image) per synchronised pair, in order."""
    require_topics(path, [left_topic, right_topic])
    ready: list[tuple[Stamped, Stamped]] = []
    sync = PairSynchronizer(lambda lft, rgt: ready.append((lft, rgt)), slop_s=slop_s,
                            queue_size=queue_size)
    for topic, msgtype, _, raw in read_raw(path, [left_topic, right_topic]):
        msg = raw_to_message(raw, msgtype)
        add = sync.add_left if topic == left_topic else sync.add_right
        add(stamp_to_ns(msg.header.stamp), msg)
        yield from _drain(ready)
    sync.flush()
    yield from _drain(ready)


def _drain(ready: list[tuple[Stamped, Stamped]]) -> Iterator[tuple[int, Any, Any]]:
    while ready:
        left, right = ready.pop(0)
        yield left.stamp_ns, left.payload, right.payload
