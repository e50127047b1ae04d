"""Rosbag2 bags without ROS: open, check, read and write (metadata version 8, MCAP storage).

The package records and replays its own bags (there is no ``ros2 bag`` on PyPI), on top of
`rosbags <https://gitlab.com/ternaris/rosbags>`_. This module never imports rclpy: the nodes in
:mod:`wiener_mapping.ros.bag_record` and :mod:`wiener_mapping.ros.bag_replay` move raw CDR bytes
between this module and the ROS graph.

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

import heapq
import shutil
import struct
import zlib
from collections.abc import Iterable, Iterator, Mapping, Sequence
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

from rosbags.interfaces import (
    Connection,
    ConnectionExtRosbag2,
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)
from rosbags.rosbag2 import (CompressionMode, Reader, ReaderError, StoragePlugin, Writer,
                             WriterError)
from rosbags.rosbag2.reader import DirectoryReader
from rosbags.rosbag2.storage_mcap import McapReader, McapWriter, decompress
from rosbags.typesys import Stores, get_typestore

from wiener_mapping.errors import WienerMappingError

if TYPE_CHECKING:
    from os import PathLike
    from types import TracebackType

    from rosbags.typesys.store import Typestore

__all__ = [
    'NS_PER_S',
    'Bag',
    'BagError',
    'BagWriter',
    'DecodedMessage',
    'RawMessage',
    'TopicInfo',
    'deserialize',
    'make_qos',
    'open_bag',
    'read_messages',
    'serialize',
    'typestore',
]

NS_PER_S = 1_000_000_000

#: rmw's "infinite" duration (RMW_DURATION_INFINITE), as rosbag2 writes it into metadata.
_INFINITE = QosTime(9_223_372_036, 854_775_807)

_MCAP_MAGIC = b'\x89MCAP0\r\n'
# footer record: opcode 1 + length 8 + summary start 8 + summary offset start 8 + crc 4, + magic 8
_MCAP_FOOTER_LEN = 37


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


# ---------------------------------------------------------------------------------------------
# Types and (de)serialization
# ---------------------------------------------------------------------------------------------


@lru_cache(maxsize=1)
def typestore() -> Typestore:
    """The ROS 2 Jazzy typestore (message definitions and rosbags dataclasses), built once."""
    return get_typestore(Stores.ROS2_JAZZY)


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


# ---------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------


def _oneline(exc: BaseException) -> str:
    text = ' '.join(str(exc).split()).rstrip('.')
    return text or type(exc).__name__


def _check_mcap_file(file: Path, bag: Path) -> None:
    """Structural check of one MCAP file before rosbags reads it (cheap: no message data).

    rosbags already rejects a missing footer; this adds the chunk index check, which catches a
    file whose summary points at garbage (cut and re-appended, or overwritten in the middle),
    and phrases every failure the same way.
    """
    where = f'bag {bag}' if file == bag else f'bag {bag} ({file.name})'
    try:
        size = file.stat().st_size
        with file.open('rb') as f:
            if size == 0:
                msg = f'{where}: the .mcap file is empty (0 bytes)'
                raise BagError(msg)
            head = f.read(len(_MCAP_MAGIC))
            if head != _MCAP_MAGIC:
                msg = f'{where}: not an MCAP file (bad magic at the start)'
                raise BagError(msg)
            if size < 2 * len(_MCAP_MAGIC) + _MCAP_FOOTER_LEN:
                msg = f'{where}: truncated .mcap file ({size} bytes, no footer)'
                raise BagError(msg)
            f.seek(size - _MCAP_FOOTER_LEN)
            footer = f.read(_MCAP_FOOTER_LEN)
            if footer[-8:] != _MCAP_MAGIC or footer[0] != 0x02:
                msg = (f'{where}: truncated or corrupted .mcap file (no valid footer: the file '
                       'was cut short, or the recording was not finalized)')
                raise BagError(msg)
            summary_start = struct.unpack_from('<Q', footer, 9)[0]
            if summary_start and not 8 <= summary_start < size - _MCAP_FOOTER_LEN:
                msg = (f'{where}: corrupted .mcap file (summary offset {summary_start} is '
                       'outside the file)')
                raise BagError(msg)
    except OSError as exc:
        msg = f'{where}: cannot read the .mcap file: {exc.strerror or exc}'
        raise BagError(msg) from None


def _check_chunks(reader: Reader, bag: Path) -> None:
    """Each indexed chunk must start with a chunk record of the indexed length."""
    storages = getattr(reader.storage, 'storages', None) or [reader.storage]
    for storage in storages:
        chunks = getattr(storage, 'chunks', None)
        bio = getattr(storage, 'bio', None)
        if not chunks or bio is None:
            continue  # another storage plugin, or an unchunked file: nothing to check
        pos = bio.tell()
        try:
            for chunk in chunks:
                bio.seek(chunk.chunk_start_offset)
                head = bio.read(9)
                if len(head) != 9 or head[0] != 0x06 \
                        or struct.unpack_from('<Q', head, 1)[0] + 9 != chunk.chunk_length:
                    name = Path(str(storage.path)).name
                    msg = (f'bag {bag}: corrupted .mcap file {name} (chunk index does not match '
                           f'the data at offset {chunk.chunk_start_offset})')
                    raise BagError(msg)
        finally:
            bio.seek(pos)


def _qos_tuple(conn: Connection) -> tuple[Qos, ...]:
    ext = conn.ext
    return tuple(ext.offered_qos_profiles) if isinstance(ext, ConnectionExtRosbag2) else ()


#: MCAP record head (opcode, length) and message record head (channel, sequence, log time,
#: publish time).
_RECORD_HEAD = struct.Struct('<BQ')
_MESSAGE_FIELDS = struct.Struct('<HIQQ')
_OP_MESSAGE = 0x05


def _chunk_messages(storage: McapReader, chunk: Any, channels: Mapping[int, Connection],
                    start: int, stop: int) -> list[tuple[int, int, Connection, bytes]]:
    """One chunk's messages as rosbags' ``msgsrc`` yields them, parsed in place.

    rosbags reads every record through ``BytesIO`` objects; this reads the same fields with
    ``struct.unpack_from`` on the chunk. Same checks (CRC and size, by rosbags' ``decompress``),
    same filter, same order: sorted by log time, stable.
    """
    bio = storage.bio
    assert bio is not None
    bio.seek(chunk.chunk_start_offset + 9 + 24)
    head = bio.read(4)
    bio.seek(chunk.chunk_start_offset + 9 + 40 + len(chunk.compression))
    data = bio.read(chunk.compressed_size)
    if len(head) != 4 or len(data) != chunk.compressed_size:
        msg = f'Truncated chunk at offset {chunk.chunk_start_offset}.'
        raise ReaderError(msg)
    raw = decompress(data, chunk.compression, chunk.uncompressed_size,
                     struct.unpack('<I', head)[0])
    out = []
    pos, end = 0, len(raw)
    record, fields = _RECORD_HEAD.unpack_from, _MESSAGE_FIELDS.unpack_from
    while pos < end:
        op_, size = record(raw, pos)
        body = pos + 9
        pos = body + size
        if pos > end:
            msg = f'Truncated record in the chunk at offset {chunk.chunk_start_offset}.'
            raise ReaderError(msg)
        if op_ == _OP_MESSAGE:
            channel_id, _, log_time, _ = fields(raw, body)
            if start <= log_time < stop and channel_id in channels:
                out.append((log_time, chunk.chunk_start_offset, channels[channel_id],
                            raw[body + 22:pos]))
    out.sort(key=_log_time)
    return out


def _log_time(message: tuple[int, int, Connection, bytes]) -> int:
    return message[0]


class _McapReader(McapReader):
    """rosbags' MCAP storage reader with a faster indexed :meth:`messages` (same results)."""

    def messages(self, connections: Iterable[Connection], start: int | None = None,
                 stop: int | None = None) -> Iterator[tuple[Connection, int, bytes]]:
        if not self.chunks:
            yield from super().messages(list(connections), start, stop)
            return
        channels = {conn.id: conn for conn in connections}
        chunks = [x for x in self.chunks
                  if (start is None or start < x.message_end_time + 1)
                  and (stop is None or x.message_start_time < stop)
                  and any(x.channel_count.get(cid, 0) for cid in channels)]
        sources = [(x, x.message_start_time if start is None else start,
                    x.message_end_time + 1 if stop is None else stop) for x in chunks]
        # rosbags merges the chunks' messages by (log time, chunk offset), reading each chunk
        # when the merge reaches its first log time. Chunks that follow each other in time
        # (what a recorder writes) merge to their concatenation, which needs no heap.
        sources.sort(key=lambda src: (src[0].message_start_time, src[0].chunk_start_offset))
        ordered = all((a.message_end_time, a.chunk_start_offset)
                      < (b.message_start_time, b.chunk_start_offset)
                      for (a, _, _), (b, _, _) in zip(sources, sources[1:]))
        if ordered:
            for chunk, t0, t1 in sources:
                for timestamp, _, conn, data in _chunk_messages(self, chunk, channels, t0, t1):
                    yield conn, timestamp, data
            return
        merged = heapq.merge(*(self._lazy(chunk, channels, t0, t1) for chunk, t0, t1 in sources))
        for timestamp, offset, conn, data in merged:
            if offset >= 0:
                yield conn, timestamp, data

    def _lazy(self, chunk: Any, channels: Mapping[int, Connection], start: int,
              stop: int) -> Iterator[tuple[int, int, Any, Any]]:
        yield chunk.message_start_time, -1, None, None   # the chunk is read when merged
        yield from _chunk_messages(self, chunk, channels, start, stop)


class _DirectoryReader(DirectoryReader):
    STORAGE_PLUGINS = {**DirectoryReader.STORAGE_PLUGINS, 'mcap': _McapReader}


class _Reader(Reader):
    STORAGE_PLUGINS = {**Reader.STORAGE_PLUGINS, 'dir': _DirectoryReader, '.mcap': _McapReader}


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

    # ------------------------------------------------------------------ checks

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

    # ------------------------------------------------------------------ reading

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
                       f'(log time {last} ns): {_oneline(exc)}')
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

    The file structure is checked up front (header, footer, chunk index); message data is
    checked while reading (chunk CRCs where present, record framing, sizes).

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
        reader = _Reader(target)
        reader.open()
    except BagError:
        raise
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
        _check_chunks(reader, given)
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


# ---------------------------------------------------------------------------------------------
# Writing
# ---------------------------------------------------------------------------------------------


class _CrcMcapWriter(McapWriter):
    """rosbags' MCAP storage, plus chunk CRCs so that readers can detect corrupted data.

    rosbags writes CRC 0 ("not computed"); the CRC-32 sits at a fixed offset of the chunk
    record (opcode 1 + length 8 + start 8 + end 8 + uncompressed size 8), so it is patched in
    after the chunk is written.
    """

    def close_chunk(self) -> None:
        crc = zlib.crc32(self.chunk.bio.getbuffer())
        start = self.bio.tell()
        super().close_chunk()
        end = self.bio.tell()
        self.bio.seek(start + 33)
        self.bio.write(struct.pack('<I', crc))
        self.bio.seek(end)

    def write(self, connection: Connection, timestamp: int, data: bytes | memoryview) -> None:
        # rosbags' McapWriter.write, byte for byte, with the record header packed in one call
        # (rosbags builds each record in a BytesIO of its own: most of the cost per message)
        if timestamp < self.message_start_time:
            self.message_start_time = timestamp
        if timestamp > self.message_end_time:
            self.message_end_time = timestamp
        self.channel_stats[connection.id] += 1
        chunk = self.chunk
        if timestamp < chunk.message_start_time:
            chunk.message_start_time = timestamp
        if timestamp > chunk.message_end_time:
            chunk.message_end_time = timestamp
        bio = chunk.bio
        chunk.msgs[connection.id].append((timestamp, bio.tell()))
        bio.write(_MESSAGE_HEAD.pack(_OP_MESSAGE, _MESSAGE_HEAD.size - 9 + len(data),
                                     connection.id, 0, timestamp, timestamp))
        bio.write(data)
        if bio.tell() > _CHUNK_BYTES:
            self.close_chunk()


#: MCAP message record: opcode, record length, then channel id, sequence, log and publish time.
_MESSAGE_HEAD = struct.Struct('<BQHIQQ')
_OP_MESSAGE = 0x05
#: rosbags closes a chunk once it holds more than this many bytes.
_CHUNK_BYTES = 2**20


class _Writer(Writer):
    STORAGE_PLUGINS = {**Writer.STORAGE_PLUGINS, StoragePlugin.MCAP: _CrcMcapWriter}

    def write(self, connection: Connection, timestamp: int, data: bytes | memoryview) -> None:
        # rosbags' Writer.write without its linear search of the connection list; BagWriter
        # writes only uncompressed bags, through connections this writer made
        storage = self.storage
        if (storage is None or connection.owner is not self
                or self.compression_mode != CompressionMode.NONE):
            super().write(connection, timestamp, data)
            return
        storage.write(connection, timestamp, data)
        self.counts[connection.id] += 1
        if timestamp < self.min_timestamp:
            self.min_timestamp = timestamp
        if timestamp > self.max_timestamp:
            self.max_timestamp = timestamp


def _is_bag_folder(path: Path) -> bool:
    if not path.is_dir():
        return False
    names = {p.name for p in path.iterdir()}
    return bool(names) and all(n == 'metadata.yaml' or n.endswith(('.mcap', '.yaml.tmp'))
                               for n in names)


class BagWriter:
    """Write a rosbag2 bag: metadata version 8, one uncompressed ``.mcap`` file, CDR messages.

    A context manager: the bag is always finalized on exit (index, footer, ``metadata.yaml``),
    also when the body raised, so that everything written so far stays readable.

    Args:
        path: the bag folder to create (its parents are created as needed).
        overwrite: replace an existing *bag* folder at ``path`` (anything else is refused).

    Raises:
        BagError: ``path`` exists (and ``overwrite`` is false or it is not a bag).
    """

    def __init__(self, path: str | PathLike[str], overwrite: bool = False) -> None:
        self.path = Path(path)
        self._overwrite = overwrite
        self._writer: _Writer | None = None
        self._conns: dict[str, Connection] = {}
        self._types: dict[str, str] = {}
        self._known: set[str] = set()      # Jazzy types written so far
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

    def open(self) -> BagWriter:
        """Create the bag folder and the ``.mcap`` file (done by ``with``)."""
        if self._writer is not None:
            return self
        self._check_target()
        if self.path.exists():
            shutil.rmtree(self.path)
        try:
            writer = _Writer(self.path, version=8, storage_plugin=StoragePlugin.MCAP)
            writer.open()
        except (WriterError, OSError) as exc:
            msg = f'cannot create bag {self.path}: {_oneline(exc)}'
            raise BagError(msg) from None
        self._writer = writer
        return self

    @property
    def topics(self) -> dict[str, str]:
        """``{topic: msgtype}`` of the topics added so far."""
        return dict(self._types)

    def _w(self) -> _Writer:
        if self._writer is None:
            msg = f'bag {self.path} is not open for writing'
            raise BagError(msg)
        return self._writer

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
        if topic in self._types:
            if self._types[topic] != msgtype:
                msg = (f'bag {self.path}: topic {topic} was added as {self._types[topic]}, '
                       f'cannot add it again as {msgtype}')
                raise BagError(msg)
            return
        if msgdef is None or rihs01 is None:
            _check_type(msgtype)
        profiles = [] if qos is None else [qos] if isinstance(qos, Qos) else list(qos)
        try:
            conn = w.add_connection(topic, msgtype, typestore=typestore(), msgdef=msgdef,
                                    rihs01=rihs01, offered_qos_profiles=profiles)
        except (WriterError, KeyError, ValueError) as exc:
            msg = f'bag {self.path}: cannot add topic {topic} ({msgtype}): {_oneline(exc)}'
            raise BagError(msg) from None
        self._conns[topic] = conn
        self._types[topic] = msgtype

    def write_raw(self, topic: str, stamp_ns: int, raw: bytes | memoryview) -> None:
        """Append CDR bytes to ``topic`` at log time ``stamp_ns`` (ns).

        Raises:
            BagError: the topic was not added, a negative stamp, or the bag is not open.
        """
        w = self._w()
        conn = self._conns.get(topic)
        if conn is None:
            msg = f'bag {self.path}: topic {topic} was not added (call add_topic first)'
            raise BagError(msg)
        if stamp_ns < 0:
            msg = f'bag {self.path}: negative log time {stamp_ns} ns on {topic}'
            raise BagError(msg)
        w.write(conn, stamp_ns, raw)
        self.message_count += 1

    def write(self, topic: str, stamp_ns: int, msg: Any) -> None:
        """Serialize a rosbags dataclass and append it to ``topic`` at ``stamp_ns`` (ns).

        Raises:
            BagError: the topic was not added, or ``msg`` does not fit the topic's type.
        """
        msgtype = self._types.get(topic)
        if msgtype is None:
            text = f'bag {self.path}: topic {topic} was not added (call add_topic first)'
            raise BagError(text)
        if msgtype not in self._known:
            _check_type(msgtype)
            self._known.add(msgtype)
        self.write_raw(topic, stamp_ns, _serialize(msg, msgtype))

    def close(self) -> None:
        """Finalize: write the MCAP index and footer and ``metadata.yaml`` (idempotent).

        Raises:
            BagError: the files could not be written (the bag is then left unfinalized).
        """
        writer, self._writer = self._writer, None
        if writer is None:
            return
        try:
            writer.close()
        except Exception as exc:
            writer.abort()
            msg = f'cannot finalize bag {self.path}: {_oneline(exc)}'
            raise BagError(msg) from None

    def __enter__(self) -> BagWriter:
        return self.open()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        # Finalize also on errors (unlike rosbags' Writer, which aborts): a recording that was
        # interrupted must stay readable up to the last message written.
        self.close()
