"""Rosbag2 bags without ROS: open, check, read and write (metadata version 8, MCAP storage).

The package records and replays its own bags (there is no ``ros2 bag`` on PyPI). This module
never imports rclpy: the nodes in :mod:`wiener_mapping.ros.bag_record` and
:mod:`wiener_mapping.ros.bag_replay` move raw CDR bytes between this module and the ROS graph.
It uses the public APIs of two libraries:

* `rosbags <https://gitlab.com/ternaris/rosbags>`_: its ``Reader`` reads every bag (rosbag2
  folders of metadata versions 1 to 9 with MCAP or SQLite storage, single ``.mcap`` files; it
  checks chunk sizes and CRCs while reading), and its typestore holds the ROS 2 Jazzy message
  definitions and (de)serializes CDR.
* `mcap <https://github.com/foxglove/mcap>`_: its ``Writer`` writes the ``.mcap`` file with
  chunk CRCs, and its reader checks the file structure (magic, footer, summary) on open.

Reading::

    with open_bag('bags/survey_0', require={'/auv/velocity': 'geometry_msgs/msg/TwistStamped'}) \
            as bag:
        print(bag.topics['/auv/velocity'].count, bag.duration_ns)
        for m in bag.messages(['/auv/velocity'], start_offset_ns=2 * NS_PER_S):
            twist = deserialize(m.raw, m.msgtype)

    msgs = read_messages('bags/survey_0', ['/auv/altimeter'])     # small bags: decoded list

Writing::

    with BagWriter('bags/out') as w:
        w.add_topic('/auv/altimeter', 'sensor_msgs/msg/Range', qos=make_qos(depth=50))
        w.write('/auv/altimeter', stamp_ns, range_msg)             # a rosbags dataclass
        w.write_raw('/auv/altimeter', stamp_ns, cdr_bytes)         # already serialized

Every problem with a bag raises :class:`BagError` with a one-line message that names the bag
and the problem. Timestamps are integer nanoseconds; a bag's timestamps are *log times*, which
for recorded bags is the receive time at the recorder (see ``docs/bags.md``).
"""

from __future__ import annotations

import os
import shutil
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from functools import lru_cache, partial
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, NamedTuple

import numpy as np
import yaml
from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from rosbags.interfaces import (
    Connection,
    ConnectionExtRosbag2,
    Nodetype,
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import Reader, ReaderError
from rosbags.typesys import Stores, get_typestore

from wiener_mapping import __version__
from wiener_mapping.errors import WienerMappingError
from wiener_mapping.io.messages import MessageTypes

if TYPE_CHECKING:
    from os import PathLike
    from types import TracebackType

    from rosbags.typesys.store import Typestore

__all__ = [
    'NS_PER_S',
    'Bag',
    'BagError',
    'BagWriter',
    'RecoveryReport',
    'DecodedMessage',
    'RawMessage',
    'TopicInfo',
    'deserialize',
    'make_qos',
    'message_types',
    'open_bag',
    'read_messages',
    'recover_bag',
    'serialize',
    'typestore',
]

NS_PER_S = 1_000_000_000

#: rmw's "infinite" duration (RMW_DURATION_INFINITE), as rosbag2 writes it into metadata.
_INFINITE = QosTime(9_223_372_036, 854_775_807)

#: The MCAP magic, at the start and at the end of every complete file (MCAP specification).
_MCAP_MAGIC = b'\x89MCAP0\r\n'
#: Footer record (opcode 1 + length 8 + summary start 8 + summary offset start 8 + crc 4) plus
#: the closing magic: the shortest tail a finished file has.
_MCAP_FOOTER_LEN = 29
_MCAP_MIN_SIZE = 2 * len(_MCAP_MAGIC) + _MCAP_FOOTER_LEN

#: Chunks are closed once they hold this many bytes (rosbag2's and rosbags' default, 1 MiB).
CHUNK_BYTES = 1 << 20

#: What an unfinished or cut-short bag's error message says to do about it.
RECOVER_HINT = ('; `wiener-mapping bag-recover BAG OUT` rewrites its complete messages into '
                'a valid bag')


class BagError(WienerMappingError):
    """A bag is missing, unreadable, corrupted, empty or lacks what the caller needs.

    The message is a single line naming the bag (or file) and the problem.
    """


class TopicInfo(NamedTuple):
    """What a bag holds on one topic.

    Attributes:
        name: topic name.
        msgtype: message type, e.g. ``sensor_msgs/msg/Range`` (several types recorded on one
            topic are joined with ``' | '``).
        count: number of messages.
        offered_qos: the QoS profiles the publishers offered while recording (may be empty).
    """

    name: str
    msgtype: str
    count: int
    offered_qos: tuple[Qos, ...]


class RawMessage(NamedTuple):
    """One serialized message as stored in the bag.

    Attributes:
        topic: topic name.
        timestamp_ns: log time (ns since the epoch of the recording clock).
        msgtype: message type name.
        raw: CDR bytes (with the 4-byte encapsulation header).
    """

    topic: str
    timestamp_ns: int
    msgtype: str
    raw: bytes


class DecodedMessage(NamedTuple):
    """One message decoded into a rosbags dataclass (see :func:`deserialize`).

    Attributes:
        topic: topic name.
        timestamp_ns: log time (ns).
        msgtype: message type name.
        msg: the decoded message.
    """

    topic: str
    timestamp_ns: int
    msgtype: str
    msg: Any


@lru_cache(maxsize=1)
def typestore() -> Typestore:
    """The ROS 2 Jazzy typestore (message definitions and rosbags dataclasses), built once."""
    return get_typestore(Stores.ROS2_JAZZY)


#: numpy types of rosbags' primitive arrays and sequences (``bool`` and ``string`` are lists).
_NUMPY = {'byte': np.uint8, 'char': np.uint8, 'int8': np.int8, 'uint8': np.uint8,
          'int16': np.int16, 'uint16': np.uint16, 'int32': np.int32, 'uint32': np.uint32,
          'int64': np.int64, 'uint64': np.uint64, 'float32': np.float32, 'float64': np.float64}


def _base_default(name: str) -> Any:
    if name == 'string':
        return ''
    if name == 'bool':
        return False
    return 0.0 if name.startswith('float') else 0


@lru_cache(maxsize=None)
def _default_factory(msgtype: str) -> Callable[[], Any]:
    """A function that makes a default rosbags message of ``msgtype``: zeros, empty strings and
    sequences, nested messages likewise (rosbags' dataclasses need every field)."""
    cls = typestore().types[msgtype]
    makers: list[tuple[str, Callable[[], Any]]] = []
    for name, (kind, desc) in typestore().fielddefs[msgtype][1]:
        if kind == Nodetype.BASE:
            makers.append((name, partial(_base_default, desc[0])))
        elif kind == Nodetype.NAME:
            makers.append((name, _default_factory(desc)))
        else:   # an array (fixed length) or a sequence (empty)
            (elem_kind, elem), length = desc
            length = length if kind == Nodetype.ARRAY else 0
            if elem_kind == Nodetype.BASE and elem[0] in _NUMPY:
                makers.append((name, partial(np.zeros, length, dtype=_NUMPY[elem[0]])))
            elif elem_kind == Nodetype.BASE:
                makers.append((name, partial(_base_list, elem[0], length)))
            else:
                makers.append((name, partial(_message_list, _default_factory(elem), length)))

    def make() -> Any:
        return cls(**{name: maker() for name, maker in makers})

    return make


def _base_list(name: str, length: int) -> list[Any]:
    return [_base_default(name)] * length


def _message_list(make: Callable[[], Any], length: int) -> list[Any]:
    return [make() for _ in range(length)]


def _new_message(msgtype: str) -> Any:
    return _default_factory(msgtype)()


@lru_cache(maxsize=1)
def message_types() -> MessageTypes:
    """rosbags' dataclasses for the builders of :mod:`wiener_mapping.io.messages`."""
    return MessageTypes(_new_message,
                        float64_sequence=lambda a: np.array(a, dtype=np.float64),
                        uint8_sequence=lambda b: np.frombuffer(b, dtype=np.uint8).copy(),
                        byte=int)


def _check_type(msgtype: str) -> None:
    if msgtype not in typestore().fielddefs:
        msg = (f'unknown message type {msgtype!r}: not a ROS 2 Jazzy type '
               '(expected e.g. "sensor_msgs/msg/Range")')
        raise BagError(msg)


def deserialize(raw: bytes | memoryview, msgtype: str) -> Any:
    """Decode CDR bytes into a rosbags dataclass of ``msgtype``.

    Args:
        raw: CDR bytes including the encapsulation header.
        msgtype: ROS 2 Jazzy message type name, e.g. ``geometry_msgs/msg/TwistStamped``.

    Returns:
        The message; field names as in the ``.msg`` definition, arrays as numpy arrays.

    Raises:
        BagError: unknown type, or the bytes are not a valid ``msgtype`` message.
    """
    _check_type(msgtype)
    try:
        return typestore().deserialize_cdr(raw, msgtype)
    except Exception as exc:  # rosbags raises struct/index/value errors on garbage
        msg = f'cannot decode a {msgtype} message ({len(raw)} bytes): {_oneline(exc)}'
        raise BagError(msg) from None


def serialize(msg: Any, msgtype: str) -> bytes:
    """Encode a rosbags dataclass as CDR bytes (little endian, with encapsulation header).

    Raises:
        BagError: unknown type, or ``msg`` does not fit ``msgtype``.
    """
    _check_type(msgtype)
    return bytes(_serialize(msg, msgtype))


def _serialize(msg: Any, msgtype: str) -> memoryview:
    """:func:`serialize` of a known type, as rosbags returns it (no copy)."""
    try:
        return typestore().serialize_cdr(msg, msgtype)
    except Exception as exc:  # field type mismatches surface as various builtin errors
        text = f'cannot serialize {type(msg).__name__} as {msgtype}: {_oneline(exc)}'
        raise BagError(text) from None


_RELIABILITY = {'reliable': QosReliability.RELIABLE, 'best_effort': QosReliability.BEST_EFFORT,
                'system_default': QosReliability.SYSTEM_DEFAULT}
_DURABILITY = {'volatile': QosDurability.VOLATILE,
               'transient_local': QosDurability.TRANSIENT_LOCAL,
               'system_default': QosDurability.SYSTEM_DEFAULT}
_HISTORY = {'keep_last': QosHistory.KEEP_LAST, 'keep_all': QosHistory.KEEP_ALL,
            'system_default': QosHistory.SYSTEM_DEFAULT, 'unknown': QosHistory.UNKNOWN}


def make_qos(reliability: str = 'reliable', durability: str = 'volatile',
             history: str = 'keep_last', depth: int = 10) -> Qos:
    """Build an offered-QoS profile to store with a topic (see :meth:`BagWriter.add_topic`).

    Deadline, lifespan and liveliness lease are "infinite" (rmw defaults) and liveliness is
    automatic, as for any publisher that does not set them.

    Args:
        reliability: ``'reliable'``, ``'best_effort'`` or ``'system_default'``.
        durability: ``'volatile'``, ``'transient_local'`` or ``'system_default'``.
        history: ``'keep_last'``, ``'keep_all'``, ``'system_default'`` or ``'unknown'`` (what
            DDS discovery reports for remote publishers).
        depth: history depth (0 when unknown).

    Raises:
        BagError: an unknown policy name or a negative depth.
    """
    for name, value, table in (('reliability', reliability, _RELIABILITY),
                               ('durability', durability, _DURABILITY),
                               ('history', history, _HISTORY)):
        if value not in table:
            msg = f'make_qos: {name} {value!r} is not one of {sorted(table)}'
            raise BagError(msg)
    if depth < 0:
        msg = f'make_qos: depth must be >= 0, got {depth}'
        raise BagError(msg)
    return Qos(_HISTORY[history], int(depth), _RELIABILITY[reliability],
               _DURABILITY[durability], _INFINITE, _INFINITE, QosLiveliness.AUTOMATIC,
               _INFINITE, False)


def _qos_yaml(profiles: Sequence[Qos]) -> str:
    """Offered QoS profiles as rosbag2 stores them in version-8 metadata: a YAML *string* of a
    list with integer enums ('' for none), also used as the MCAP channel metadata."""
    if not profiles:
        return ''
    items = [{'history': int(q.history.value), 'depth': int(q.depth),
              'reliability': int(q.reliability.value), 'durability': int(q.durability.value),
              'deadline': {'sec': q.deadline.sec, 'nsec': q.deadline.nsec},
              'lifespan': {'sec': q.lifespan.sec, 'nsec': q.lifespan.nsec},
              'liveliness': int(q.liveliness.value),
              'liveliness_lease_duration': {'sec': q.liveliness_lease_duration.sec,
                                            'nsec': q.liveliness_lease_duration.nsec},
              'avoid_ros_namespace_conventions': bool(q.avoid_ros_namespace_conventions)}
             for q in profiles]
    return yaml.safe_dump(items, default_flow_style=None).strip()


def _oneline(exc: BaseException) -> str:
    text = ' '.join(str(exc).split()).rstrip('.')
    return text or type(exc).__name__


def _check_mcap_file(file: Path, bag: Path) -> None:
    """Structural check of one MCAP file before rosbags reads it (cheap: no message data).

    The magic at both ends tells a truncated or unfinished file (a recorder that was killed
    writes no footer) from a damaged one; the mcap library then reads footer and summary and
    the chunk index must point into the data section. Chunk contents are checked while reading
    (rosbags compares each chunk's size and CRC).
    """
    where = f'bag {bag}' if file == bag else f'bag {bag} ({file.name})'
    try:
        size = file.stat().st_size
        with file.open('rb') as f:
            if size == 0:
                msg = (f'{where}: the .mcap file is empty (0 bytes: the recording wrote '
                       'nothing, or was killed before its first flush)')
                raise BagError(msg)
            if f.read(len(_MCAP_MAGIC)) != _MCAP_MAGIC:
                msg = f'{where}: not an MCAP file (bad magic at the start)'
                raise BagError(msg)
            if size < _MCAP_MIN_SIZE:
                msg = f'{where}: truncated .mcap file ({size} bytes, no footer){RECOVER_HINT}'
                raise BagError(msg)
            f.seek(size - len(_MCAP_MAGIC))
            if f.read(len(_MCAP_MAGIC)) != _MCAP_MAGIC:
                msg = (f'{where}: truncated or corrupted .mcap file (no valid footer: the file '
                       f'was cut short, or the recording was not finalized){RECOVER_HINT}')
                raise BagError(msg)
            _check_summary(f, size, where)
    except OSError as exc:
        msg = f'{where}: cannot read the .mcap file: {exc.strerror or exc}'
        raise BagError(msg) from None


def _check_summary(f: IO[bytes], size: int, where: str) -> None:
    """Footer, summary and chunk index of an MCAP file, read by the mcap library."""
    f.seek(0)
    try:
        summary = make_reader(f).get_summary()
    except Exception as exc:  # noqa: BLE001 - the mcap reader raises many kinds on garbage
        msg = f'{where}: corrupted .mcap file (cannot read its footer and summary: {_oneline(exc)})'
        raise BagError(msg) from None
    if summary is None:
        return    # no summary section: rosbags scans the file instead
    for chunk in summary.chunk_indexes:
        end = chunk.chunk_start_offset + chunk.chunk_length
        if not (len(_MCAP_MAGIC) <= chunk.chunk_start_offset < end
                <= size - _MCAP_FOOTER_LEN - len(_MCAP_MAGIC)):
            msg = (f'{where}: corrupted .mcap file (chunk index does not match the data at '
                   f'offset {chunk.chunk_start_offset})')
            raise BagError(msg)


def _qos_tuple(conn: Connection) -> tuple[Qos, ...]:
    ext = conn.ext
    return tuple(ext.offered_qos_profiles) if isinstance(ext, ConnectionExtRosbag2) else ()


class Bag:
    """An open bag. Get one from :func:`open_bag`; use it as a context manager or :meth:`close`.

    Attributes:
        path: the bag as given (a rosbag2 folder or a ``.mcap`` file).
        topics: per-topic :class:`TopicInfo`, sorted by topic name.
        message_count: total number of messages.
        start_ns: log time of the earliest message (ns).
        end_ns: log time of the latest message (ns).
    """

    def __init__(self, path: Path, reader: Reader) -> None:
        self.path = path
        self._reader: Reader | None = reader
        conns: dict[str, list[Connection]] = {}
        for c in reader.connections:
            conns.setdefault(c.topic, []).append(c)
        self._connections = conns
        self.topics: dict[str, TopicInfo] = {}
        for name in sorted(conns):
            cs = conns[name]
            types = list(dict.fromkeys(c.msgtype for c in cs))
            qos = tuple(q for c in cs for q in _qos_tuple(c))
            self.topics[name] = TopicInfo(name, ' | '.join(types), sum(c.msgcount for c in cs),
                                          qos)
        self.message_count = int(reader.message_count)
        self.start_ns = int(reader.start_time) if self.message_count else 0
        # rosbags reports end_time one past the last message
        self.end_ns = int(reader.end_time) - 1 if self.message_count else 0

    @property
    def duration_ns(self) -> int:
        """Log time from the first to the last message (ns); 0 for one message or none."""
        return self.end_ns - self.start_ns

    def __repr__(self) -> str:
        return (f'Bag({str(self.path)!r}, {self.message_count} messages, '
                f'{len(self.topics)} topics, {self.duration_ns / NS_PER_S:.3f} s)')


    def require(self, topics: Mapping[str, str | None] | Iterable[str]) -> None:
        """Check that the bag has ``topics`` (and, for a mapping, with those types).

        Args:
            topics: topic names, or ``{topic: msgtype}`` (a ``None`` type accepts any).

        Raises:
            BagError: a topic is missing (the message lists what the bag has) or has another type.
        """
        wanted: dict[str, str | None] = (dict(topics) if isinstance(topics, Mapping)
                                         else dict.fromkeys(topics))
        missing = [t for t in wanted if t not in self.topics]
        if missing:
            have = ', '.join(f'{t} ({i.msgtype})' for t, i in self.topics.items()) or 'nothing'
            plural = 's' if len(missing) > 1 else ''
            msg = f'bag {self.path}: missing topic{plural} {", ".join(missing)}; it has {have}'
            raise BagError(msg)
        for topic, msgtype in wanted.items():
            if msgtype is not None and self.topics[topic].msgtype != msgtype:
                msg = (f'bag {self.path}: topic {topic} has type {self.topics[topic].msgtype}, '
                       f'expected {msgtype}')
                raise BagError(msg)


    def messages(self, topics: Iterable[str] | None = None, *,
                 start_offset_ns: int = 0) -> Iterator[RawMessage]:
        """Iterate over raw messages in log-time order.

        Args:
            topics: only these topics (all must exist); None for every topic.
            start_offset_ns: skip messages logged earlier than ``start_ns + start_offset_ns``
                (ns, >= 0).

        Yields:
            :class:`RawMessage` tuples ``(topic, timestamp_ns, msgtype, raw)``.

        Raises:
            BagError: a requested topic is missing, a negative offset, the bag is closed, or the
                data turns out to be corrupted or truncated while reading.
        """
        reader = self._open_reader()
        if start_offset_ns < 0:
            msg = f'start offset must be >= 0 ns, got {start_offset_ns}'
            raise BagError(msg)
        if topics is None:
            conns = [c for cs in self._connections.values() for c in cs]
        else:
            names = list(dict.fromkeys(topics))
            self.require(names)
            conns = [c for t in names for c in self._connections[t]]
        start = self.start_ns + start_offset_ns if start_offset_ns else None
        return self._iterate(reader, conns, start)

    def _iterate(self, reader: Reader, conns: list[Connection],
                 start: int | None) -> Iterator[RawMessage]:
        if not conns:
            return
        it = reader.messages(conns, start=start)
        n = 0
        last = self.start_ns
        while True:
            try:
                conn, ts, raw = next(it)
            except StopIteration:
                return
            except Exception as exc:  # corrupt data shows up as many builtin error types
                msg = (f'bag {self.path}: corrupted or truncated data after {n} messages '
                       f'(log time {last} ns): {_oneline(exc)}{RECOVER_HINT}')
                raise BagError(msg) from None
            n += 1
            last = ts
            yield RawMessage(conn.topic, ts, conn.msgtype, raw)

    def decoded(self, topics: Iterable[str] | None = None, *,
                start_offset_ns: int = 0) -> Iterator[DecodedMessage]:
        """Like :meth:`messages`, but each message decoded with :func:`deserialize`."""
        for m in self.messages(topics, start_offset_ns=start_offset_ns):
            yield DecodedMessage(m.topic, m.timestamp_ns, m.msgtype, deserialize(m.raw, m.msgtype))

    def _open_reader(self) -> Reader:
        if self._reader is None:
            msg = f'bag {self.path} is closed'
            raise BagError(msg)
        return self._reader

    def close(self) -> None:
        """Release the files (idempotent)."""
        reader, self._reader = self._reader, None
        if reader is not None:
            reader.close()

    def __enter__(self) -> Bag:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def _resolve(path: Path) -> tuple[Path, list[Path]]:
    """The path rosbags should open and the MCAP files to pre-check."""
    if not path.exists():
        msg = f'bag not found: {path}'
        raise BagError(msg)
    if path.is_dir():
        if (path / 'metadata.yaml').is_file():
            return path, sorted(path.glob('*.mcap'))
        mcaps = sorted(path.glob('*.mcap'))
        if len(mcaps) == 1:
            # A folder without metadata.yaml is an unfinished recording (the recorder was
            # killed); its .mcap may still be complete enough to read on its own.
            return mcaps[0], mcaps
        msg = (f'not a bag: {path} is a folder without metadata.yaml '
               f'({len(mcaps)} .mcap files; expected a rosbag2 folder or a .mcap file)')
        raise BagError(msg)
    if path.name == 'metadata.yaml':
        return _resolve(path.parent)
    if path.suffix == '.mcap':
        return path, [path]
    if path.suffix == '.db3':
        return path, []
    msg = f'not a bag: {path} (expected a rosbag2 folder with metadata.yaml, or a .mcap file)'
    raise BagError(msg)


def open_bag(path: str | PathLike[str], *,
             require: Mapping[str, str | None] | Iterable[str] | None = None,
             allow_empty: bool = False) -> Bag:
    """Open a rosbag2 bag: a folder (``metadata.yaml`` + ``.mcap``) or a single ``.mcap`` file.

    The file structure is checked up front (header, footer, summary, chunk index bounds);
    message data is checked while reading (chunk sizes and CRCs where present, record framing).

    Args:
        path: the bag folder, its ``metadata.yaml``, or a ``.mcap`` file.
        require: topics that must be present, optionally ``{topic: msgtype}`` (see
            :meth:`Bag.require`).
        allow_empty: accept a bag without messages (default: :class:`BagError`).

    Returns:
        The open :class:`Bag`.

    Raises:
        BagError: missing path, not a bag, truncated or corrupted file, empty bag, missing
            topic or wrong type.
    """
    given = Path(path)
    target, mcaps = _resolve(given)
    for f in mcaps:
        _check_mcap_file(f, given)
    try:
        reader = Reader(target)
        reader.open()
    except (ReaderError, FileNotFoundError) as exc:
        detail = _oneline(exc)
        low = detail.lower()
        if any(w in low for w in ('metadata', 'yaml', 'version', 'plugin', 'format')):
            kind = 'invalid or unsupported metadata.yaml'
        elif 'missing' in low:
            kind = 'incomplete bag folder'
        else:
            kind = 'truncated or corrupted'
        msg = f'bag {given}: {kind} ({detail})'
        raise BagError(msg) from None
    except Exception as exc:  # malformed records inside the summary section
        msg = f'bag {given}: truncated or corrupted ({_oneline(exc)})'
        raise BagError(msg) from None
    try:
        bag = Bag(given, reader)
        if bag.message_count == 0 and not allow_empty:
            listed = ', '.join(bag.topics) or 'no topics'
            msg = f'bag {given} is empty: no messages ({listed})'
            raise BagError(msg)
        if require is not None:
            bag.require(require)
    except BaseException:
        reader.close()
        raise
    return bag


def read_messages(path: str | PathLike[str],
                  topics: Mapping[str, str | None] | Iterable[str] | None = None, *,
                  start_offset_ns: int = 0) -> list[DecodedMessage]:
    """Read and decode a (small) bag in one call.

    Args:
        path: see :func:`open_bag`.
        topics: topics to read (all must exist), optionally ``{topic: msgtype}`` to also check
            types; None reads everything.
        start_offset_ns: see :meth:`Bag.messages` (ns).

    Returns:
        Decoded messages in log-time order. For large bags iterate :meth:`Bag.decoded` instead.

    Raises:
        BagError: as :func:`open_bag` and :meth:`Bag.messages`, or undecodable data.
    """
    with open_bag(path, require=topics) as bag:
        names = None if topics is None else list(topics)
        return list(bag.decoded(names, start_offset_ns=start_offset_ns))


def _is_bag_folder(path: Path) -> bool:
    if not path.is_dir():
        return False
    names = {p.name for p in path.iterdir()}
    return bool(names) and all(n == 'metadata.yaml' or n.endswith(('.mcap', '.yaml.tmp'))
                               for n in names)


class _Topic:
    """One topic of a bag being written: its MCAP channel and what metadata.yaml lists."""

    __slots__ = ('channel', 'count', 'msgtype', 'name', 'qos', 'rihs01')

    def __init__(self, name: str, msgtype: str, channel: int, qos: str, rihs01: str) -> None:
        self.name = name
        self.msgtype = msgtype
        self.channel = channel
        self.qos = qos
        self.rihs01 = rihs01
        self.count = 0


class BagWriter:
    """Write a rosbag2 bag: metadata version 8, one uncompressed ``.mcap`` file, CDR messages.

    The ``.mcap`` file is written by the mcap library (profile ``ros2``, schemas ``ros2msg``
    from the Jazzy typestore, chunks of about 1 MiB with their CRC-32), ``metadata.yaml`` by
    this class (what rosbag2 writes for version 8). A context manager: the bag is always
    finalized on exit (index, footer, ``metadata.yaml``), also when the body raised, so that
    everything written so far stays readable.

    Crash safety: with ``flush_period_s`` set, the chunk in progress is closed, written and
    ``os.fsync``-ed at most that long after its first message (checked on every write and by
    :meth:`maybe_flush`), so a process killed without finalizing loses at most the last
    ``flush_period_s`` of messages; :func:`recover_bag` rewrites the rest into a valid bag
    (docs/bags.md, "Crash safety").

    Args:
        path: the bag folder to create (its parents are created as needed).
        overwrite: replace an existing *bag* folder at ``path`` (anything else is refused).
        flush_period_s: longest time (s) a written message waits in memory before it reaches
            the file and the disk; None: only when a chunk is full (1 MiB) and on close.

    Raises:
        BagError: ``path`` exists (and ``overwrite`` is false or it is not a bag), or a
            non-positive ``flush_period_s``.
    """

    def __init__(self, path: str | PathLike[str], overwrite: bool = False, *,
                 flush_period_s: float | None = None) -> None:
        if flush_period_s is not None and not flush_period_s > 0:
            msg = f'flush period must be > 0 s, got {flush_period_s}'
            raise BagError(msg)
        self.path = Path(path)
        self._overwrite = overwrite
        self._flush_period = flush_period_s
        #: monotonic time (s) by which the unflushed messages must be on disk (inf: none)
        self._flush_due = float('inf')
        self.flushes = 0
        self._file: IO[bytes] | None = None
        self._mcap: McapWriter | None = None
        self._topics: dict[str, _Topic] = {}
        self._schemas: dict[str, int] = {}
        self._known: set[str] = set()      # Jazzy types written so far
        self._start = 2**63 - 1
        self._end = 0
        self.message_count = 0
        self._check_target()

    def _check_target(self) -> None:
        if not self.path.exists() and not self.path.is_symlink():
            return
        if not self._overwrite:
            msg = f'output {self.path} exists already; choose a new path (or overwrite it)'
            raise BagError(msg)
        if not _is_bag_folder(self.path):
            msg = f'output {self.path} exists and is not a bag folder; refusing to overwrite it'
            raise BagError(msg)

    @property
    def mcap_path(self) -> Path:
        """The ``.mcap`` file inside the bag folder (``NAME/NAME.mcap``)."""
        return self.path / f'{self.path.name}.mcap'

    def open(self) -> BagWriter:
        """Create the bag folder and the ``.mcap`` file (done by ``with``)."""
        if self._mcap is not None:
            return self
        self._check_target()
        try:
            if self.path.exists():
                shutil.rmtree(self.path)
            self.path.mkdir(mode=0o755, parents=True)
            self._file = self.mcap_path.open('xb')
        except OSError as exc:
            msg = f'cannot create bag {self.path}: {_oneline(exc)}'
            raise BagError(msg) from None
        writer = McapWriter(self._file, chunk_size=CHUNK_BYTES,
                            compression=CompressionType.NONE, enable_crcs=True)
        writer.start(profile='ros2', library=f'wiener_mapping-{__version__} (mcap python)')
        self._mcap = writer
        return self

    @property
    def topics(self) -> dict[str, str]:
        """``{topic: msgtype}`` of the topics added so far."""
        return {name: t.msgtype for name, t in self._topics.items()}

    def _w(self) -> McapWriter:
        if self._mcap is None:
            msg = f'bag {self.path} is not open for writing'
            raise BagError(msg)
        return self._mcap

    def add_topic(self, topic: str, msgtype: str, qos: Qos | Sequence[Qos] | None = None, *,
                  msgdef: str | None = None, rihs01: str | None = None) -> None:
        """Declare a topic before writing to it.

        Args:
            topic: topic name.
            msgtype: message type name; a ROS 2 Jazzy type unless ``msgdef`` and ``rihs01``
                are given.
            qos: the offered QoS profile(s) to store (see :func:`make_qos`); None stores none,
                and players then use their default (reliable, volatile).
            msgdef: message definition text (``.msg`` concatenation) for non-Jazzy types.
            rihs01: type hash (``RIHS01_...``) for non-Jazzy types.

        Raises:
            BagError: unknown type, or the topic was already added with another type.
        """
        w = self._w()
        known = self._topics.get(topic)
        if known is not None:
            if known.msgtype != msgtype:
                msg = (f'bag {self.path}: topic {topic} was added as {known.msgtype}, '
                       f'cannot add it again as {msgtype}')
                raise BagError(msg)
            return
        if msgdef is None or rihs01 is None:
            _check_type(msgtype)
            try:
                msgdef, _ = typestore().generate_msgdef(msgtype, ros_version=2)
                rihs01 = typestore().hash_rihs01(msgtype)
            except Exception as exc:  # noqa: BLE001 - a definition rosbags cannot render
                msg = f'bag {self.path}: cannot add topic {topic} ({msgtype}): {_oneline(exc)}'
                raise BagError(msg) from None
        profiles = [] if qos is None else [qos] if isinstance(qos, Qos) else list(qos)
        dumped = _qos_yaml(profiles)
        schema = self._schemas.get(msgtype)
        if schema is None:
            schema = w.register_schema(msgtype, 'ros2msg', msgdef.encode())
            self._schemas[msgtype] = schema
        channel = w.register_channel(topic, 'cdr', schema, {'offered_qos_profiles': dumped})
        self._topics[topic] = _Topic(topic, msgtype, channel, dumped, rihs01)

    def _topic(self, topic: str) -> _Topic:
        t = self._topics.get(topic)
        if t is None:
            msg = f'bag {self.path}: topic {topic} was not added (call add_topic first)'
            raise BagError(msg)
        return t

    def write_raw(self, topic: str, stamp_ns: int, raw: bytes | memoryview) -> None:
        """Append CDR bytes to ``topic`` at log time ``stamp_ns`` (ns).

        The MCAP publish time is the log time too (the send time is not known).

        Raises:
            BagError: the topic was not added, a negative stamp, or the bag is not open.
        """
        w = self._w()
        t = self._topic(topic)
        if stamp_ns < 0:
            msg = f'bag {self.path}: negative log time {stamp_ns} ns on {topic}'
            raise BagError(msg)
        w.add_message(t.channel, stamp_ns, raw, stamp_ns)
        t.count += 1
        self.message_count += 1
        if stamp_ns < self._start:
            self._start = stamp_ns
        if stamp_ns > self._end:
            self._end = stamp_ns
        if self._flush_period is not None:
            self._schedule_flush()

    def _schedule_flush(self) -> None:
        now = time.monotonic()
        if self._flush_due == float('inf'):
            self._flush_due = now + self._flush_period   # type: ignore[operator]
        elif now >= self._flush_due:
            self.flush()

    def maybe_flush(self) -> bool:
        """:meth:`flush` if the oldest unflushed message is ``flush_period_s`` old; True if it did.

        A recorder calls it when idle too, so the last messages before a pause reach the disk.
        """
        if time.monotonic() >= self._flush_due:
            self.flush()
            return True
        return False

    def flush(self) -> None:
        """Close the chunk in progress and write it through to the disk (``os.fsync``).

        Everything written before the call is then readable by :func:`recover_bag` even if the
        process dies before :meth:`close`. Each call costs a chunk record and its message
        indexes (about 100 bytes per topic) and an fsync.

        Raises:
            BagError: the file could not be written, or the bag is not open.
        """
        w = self._w()
        self._flush_due = float('inf')
        try:
            w.flush()
            assert self._file is not None
            os.fsync(self._file.fileno())
        except OSError as exc:
            msg = f'bag {self.path}: cannot write to {self.mcap_path.name}: {_oneline(exc)}'
            raise BagError(msg) from None
        self.flushes += 1

    def write_block(self, stamps_ns: Sequence[int],
                    blocks: Mapping[str, Sequence[bytes | memoryview]]) -> None:
        """Append one message per topic at each of many log times (ns).

        For each ``i`` in turn, ``blocks[topic][i]`` (CDR bytes) is written to each topic of
        ``blocks`` (in its order) at ``stamps_ns[i]``: the same as that many calls of
        :meth:`write_raw`, with the checks done once per block.

        Raises:
            BagError: a topic was not added, a negative stamp, a block whose length differs
                from that of ``stamps_ns``, or the bag is not open.
        """
        w = self._w()
        topics = [self._topic(topic) for topic in blocks]
        stamps = [int(s) for s in stamps_ns]
        n = len(stamps)
        for t, raws in zip(topics, blocks.values()):
            if len(raws) != n:
                msg = f'bag {self.path}: {n} log times but {len(raws)} messages for {t.name}'
                raise BagError(msg)
        if not n:
            return
        lo, hi = min(stamps), max(stamps)
        if lo < 0:
            msg = f'bag {self.path}: negative log time {lo} ns on {topics[0].name}'
            raise BagError(msg)
        add = w.add_message
        channels = [t.channel for t in topics]
        for stamp, *raws in zip(stamps, *blocks.values()):
            for channel, raw in zip(channels, raws):
                add(channel, stamp, raw, stamp)
        for t in topics:
            t.count += n
        self.message_count += n * len(topics)
        self._start = min(self._start, lo)
        self._end = max(self._end, hi)
        if self._flush_period is not None:
            self._schedule_flush()

    def write(self, topic: str, stamp_ns: int, msg: Any) -> None:
        """Serialize a rosbags dataclass and append it to ``topic`` at ``stamp_ns`` (ns).

        Raises:
            BagError: the topic was not added, or ``msg`` does not fit the topic's type.
        """
        msgtype = self._topic(topic).msgtype
        if msgtype not in self._known:
            _check_type(msgtype)
            self._known.add(msgtype)
        self.write_raw(topic, stamp_ns, _serialize(msg, msgtype))

    def _metadata(self) -> dict[str, Any]:
        """``rosbag2_bagfile_information`` of version 8, as rosbag2 and rosbags write it."""
        count = self.message_count
        start = self._start if count else 0
        duration = self._end - self._start if count else 0
        return {
            'version': 8,
            'storage_identifier': 'mcap',
            'relative_file_paths': [self.mcap_path.name],
            'duration': {'nanoseconds': duration},
            'starting_time': {'nanoseconds_since_epoch': start},
            'message_count': count,
            'topics_with_message_count': [
                {'topic_metadata': {'name': t.name, 'type': t.msgtype,
                                    'serialization_format': 'cdr',
                                    'offered_qos_profiles': t.qos,
                                    'type_description_hash': t.rihs01},
                 'message_count': t.count}
                for t in self._topics.values()],
            'compression_format': '',
            'compression_mode': '',
            'files': [{'path': self.mcap_path.name,
                       'starting_time': {'nanoseconds_since_epoch': start},
                       'duration': {'nanoseconds': duration}, 'message_count': count}],
            'custom_data': None,
            'ros_distro': 'jazzy',
        }

    def close(self) -> None:
        """Finalize: write the MCAP index and footer and ``metadata.yaml`` (idempotent).

        Raises:
            BagError: the files could not be written (the bag is then left unfinalized).
        """
        writer, self._mcap = self._mcap, None
        file, self._file = self._file, None
        if writer is None or file is None:
            return
        try:
            info = self._metadata()
            # rosbag2 also stores the metadata inside the file, so that a lone .mcap is complete
            writer.add_metadata('rosbag2', {'serialized_metadata': yaml.safe_dump(info)})
            writer.finish()
            file.close()
            tmp = self.path / 'metadata.yaml.tmp'
            tmp.write_text(yaml.safe_dump({'rosbag2_bagfile_information': info},
                                          default_flow_style=False), 'utf8')
            os.replace(tmp, self.path / 'metadata.yaml')
        except Exception as exc:
            file.close()
            msg = f'cannot finalize bag {self.path}: {_oneline(exc)}'
            raise BagError(msg) from None

    def __enter__(self) -> BagWriter:
        return self.open()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        # Finalize also on errors: a recording that was interrupted must stay readable up to
        # the last message written.
        self.close()


class RecoveryReport(NamedTuple):
    """What :func:`recover_bag` rewrote.

    Attributes:
        messages: messages written to the new bag.
        topics: ``{topic: messages}`` of the new bag.
        bytes_read: bytes of the input files up to the end of the last complete record.
        bytes_total: size of the input files (bytes).
        stopped: why reading stopped before the end of the input (None: it did not).
    """

    messages: int
    topics: dict[str, int]
    bytes_read: int
    bytes_total: int
    stopped: str | None


_QOS_HISTORY = {int(v.value): v for v in QosHistory}
_QOS_RELIABILITY = {int(v.value): v for v in QosReliability}
_QOS_DURABILITY = {int(v.value): v for v in QosDurability}
_QOS_LIVELINESS = {int(v.value): v for v in QosLiveliness}


def _qos_from_yaml(text: str) -> list[Qos]:
    """The inverse of :func:`_qos_yaml` (an MCAP channel's ``offered_qos_profiles``); profiles
    it cannot read are dropped (they only guide a player's QoS)."""
    try:
        items = yaml.safe_load(text) if text else []
    except yaml.YAMLError:
        return []
    out: list[Qos] = []

    def t(d: Any) -> QosTime:
        return QosTime(int(d['sec']), int(d['nsec']))

    for q in items if isinstance(items, list) else []:
        try:
            out.append(Qos(_QOS_HISTORY[int(q['history'])], int(q['depth']),
                           _QOS_RELIABILITY[int(q['reliability'])],
                           _QOS_DURABILITY[int(q['durability'])], t(q['deadline']),
                           t(q['lifespan']), _QOS_LIVELINESS[int(q['liveliness'])],
                           t(q['liveliness_lease_duration']),
                           bool(q['avoid_ros_namespace_conventions'])))
        except (KeyError, TypeError, ValueError):
            continue
    return out


def _recover_inputs(path: Path) -> list[Path]:
    if not path.exists():
        msg = f'bag not found: {path}'
        raise BagError(msg)
    if path.is_dir():
        files = sorted(path.glob('*.mcap'))
        if not files:
            msg = f'{path}: no .mcap file to recover'
            raise BagError(msg)
        return files
    if path.name == 'metadata.yaml':
        return _recover_inputs(path.parent)
    return [path]


def recover_bag(src: str | PathLike[str], dst: str | PathLike[str], *,
                overwrite: bool = False) -> RecoveryReport:
    """Rewrite every complete message of a (possibly unfinished or cut-short) bag into a new one.

    The ``.mcap`` file(s) of ``src`` are read front to back with the mcap library's stream
    reader (chunk CRCs checked), so neither a footer, a summary nor ``metadata.yaml`` is
    needed. Reading stops at the first incomplete or damaged record: what a killed recorder
    had not yet flushed is lost, everything before it is kept. The new bag at ``dst`` is
    written by :class:`BagWriter` (finalized, with ``metadata.yaml``), in the input's order.
    Topics keep their type, message definition and offered QoS.

    Args:
        src: the bag folder (with or without ``metadata.yaml``) or a ``.mcap`` file.
        dst: the bag folder to create (see :class:`BagWriter`).
        overwrite: replace an existing bag folder at ``dst``.

    Returns:
        A :class:`RecoveryReport`.

    Raises:
        BagError: ``src`` is missing or not an MCAP file, ``dst`` exists, no complete message
            was found, or the new bag could not be written.
    """
    source = Path(src)
    files = _recover_inputs(source)
    if Path(dst).resolve() == source.resolve():
        msg = f'bag-recover: the output must differ from the input ({source})'
        raise BagError(msg)
    total = sum(f.stat().st_size for f in files)
    read_bytes = 0
    stopped: str | None = None
    writer = BagWriter(dst, overwrite=overwrite)
    counts: dict[str, int] = {}
    with writer:
        for file in files:
            with file.open('rb') as f:
                schemas: dict[int, Schema] = {}
                channels: dict[int, str] = {}
                done = 0
                try:
                    for record in StreamReader(f, validate_crcs=True).records:
                        if isinstance(record, Message):
                            topic = channels.get(record.channel_id)
                            if topic is None:
                                continue    # a message of a channel never declared: unusable
                            writer.write_raw(topic, record.log_time, record.data)
                            counts[topic] = counts.get(topic, 0) + 1
                        elif isinstance(record, Schema):
                            schemas[record.id] = record
                        elif isinstance(record, Channel):
                            if record.id not in channels:
                                channels[record.id] = _recover_topic(writer, record, schemas)
                        done = f.tell()
                    done = f.tell()
                except BagError:
                    raise
                except Exception as exc:  # noqa: BLE001 - the reader raises many kinds at a cut
                    size = file.stat().st_size
                    stopped = (f'{file.name} ends after {done} bytes without a footer (the '
                               'recording was not finalized)' if done == size else
                               f'{file.name}: incomplete or damaged record at byte {done} of '
                               f'{size} ({_oneline(exc)})')
                read_bytes += done
                if stopped is not None:
                    break
        if not counts:
            msg = f'bag-recover: no complete message in {source}' + (
                f' ({stopped})' if stopped else '')
            writer.close()
            shutil.rmtree(writer.path, ignore_errors=True)
            raise BagError(msg)
    return RecoveryReport(sum(counts.values()), counts, read_bytes, total, stopped)


def _recover_topic(writer: BagWriter, channel: Channel, schemas: Mapping[int, Schema]) -> str:
    """Declare ``channel``'s topic in ``writer`` from its MCAP schema and metadata; its name."""
    schema = schemas.get(channel.schema_id)
    msgtype = schema.name if schema is not None else ''
    qos = _qos_from_yaml(channel.metadata.get('offered_qos_profiles', ''))
    if msgtype in typestore().fielddefs:
        writer.add_topic(channel.topic, msgtype, qos)
    else:
        msgdef = schema.data.decode('utf8', 'replace') if schema is not None else ''
        writer.add_topic(channel.topic, msgtype or 'unknown/msg/Unknown', qos, msgdef=msgdef,
                         rihs01='RIHS01_' + '0' * 64)
    return channel.topic
