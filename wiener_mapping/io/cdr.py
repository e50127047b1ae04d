"""CDR encoding and decoding of whole blocks of fixed-layout messages with numpy (no ROS).

Offline mapping moves about three messages per depth–velocity pair in each direction. Those
messages have a fixed layout once their strings are known (a frame id, dimension labels), so a
block of them is one numpy structured array whose fields sit at the offsets of the CDR
encoding (little endian, XCDR1, alignment counted from the end of the 4-byte encapsulation
header, padding bytes zero as rosbags writes them). The builders and readers of
:mod:`wiener_mapping.io.messages` define the messages; the tests check these blocks against
them, serialized and deserialized by rosbags and by rclpy.

Encoders: :class:`PoseBlockEncoder` (``PoseWithCovarianceStamped`` of the node's ``~/pose``),
:class:`ArrayBlockEncoder` (``Float64MultiArray`` of ``~/theta`` and ``~/theta_covariance``),
:func:`encode_path` (one ``nav_msgs/Path`` of many poses) and :func:`encode_refined` (the
refined outputs: a refinement's path of 10⁵ poses takes milliseconds here and seconds through
the message classes, time the node would otherwise take from its filter thread).
Decoders: :func:`decode_stamped` reads header stamp, frame id and fixed-size trailing fields of
``TwistStamped``, ``Range`` or ``PoseStamped`` messages; messages whose bytes do not have the
expected layout are reported back, so that the caller decodes them one by one.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Final

import numpy as np

from wiener_mapping.io.messages import (NS_PER_S, PATH_COV_LABELS, POSE_COV_INDEX, THETA_COV_LABELS,
                                        THETA_LABELS, array_layout)
from wiener_mapping.stream.refine_window import RefineResult

#: Encapsulation header of little-endian plain CDR (representation id 0x0001, options 0).
CDR_LE: Final = b'\x00\x01\x00\x00'
_HEAD: Final = len(CDR_LE)

_INT32_MIN: Final = -(2**31)
_INT32_MAX: Final = 2**31 - 1


def _align(offset: int, size: int) -> int:
    return -(-offset // size) * size


class _Prefix:
    """A CDR byte string built field by field (offsets relative to the body, as CDR aligns)."""

    def __init__(self) -> None:
        self.body = bytearray()

    def _pad(self, size: int) -> None:
        self.body.extend(bytes(_align(len(self.body), size) - len(self.body)))

    def uint32(self, value: int) -> None:
        self._pad(4)
        self.body.extend(int(value).to_bytes(4, 'little'))

    def string(self, text: str) -> None:
        raw = text.encode() + b'\x00'
        self.uint32(len(raw))
        self.body.extend(raw)


def _stamp_fields(stamps_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(sec, nanosec)`` of ``builtin_interfaces/Time`` for int64 nanosecond stamps.

    Raises:
        ValueError: a stamp whose seconds do not fit the int32 ``sec`` field.
    """
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    sec, nanosec = np.divmod(stamps, NS_PER_S)     # floor, as the builders' divmod
    if stamps.size and (sec.min() < _INT32_MIN or sec.max() > _INT32_MAX):
        msg = 'stamp outside the builtin_interfaces/Time range (int32 seconds)'
        raise ValueError(msg)
    return sec, nanosec


def rows(block: np.ndarray) -> list[memoryview]:
    """The messages of an encoded block ``(n, size)`` of bytes: one ``memoryview`` of CDR bytes
    per row (no copy)."""
    view = memoryview(np.ascontiguousarray(block, dtype=np.uint8)).cast('B')
    size = block.shape[1]
    return [view[i:i + size] for i in range(0, size * block.shape[0], size)]


def _filled(template: np.ndarray, n: int, dtype: np.dtype) -> tuple[np.ndarray, np.ndarray]:
    """``n`` copies of a template message as ``(n, size)`` bytes and as records of ``dtype``
    over the same memory (copying records would leave the bytes between fields undefined)."""
    raw = np.tile(template, (n, 1))
    return raw, raw.view(dtype)[:, 0]


class PoseBlockEncoder:
    """``PoseWithCovarianceStamped`` messages, as built by
    :func:`wiener_mapping.io.messages.pose_with_covariance`, for a block of updates at once.

    Args:
        frame_id: header frame of every message.
        unobserved_variance: covariance diagonal of z, roll, pitch, yaw (m², rad²).
    """

    def __init__(self, frame_id: str, unobserved_variance: float) -> None:
        frame = frame_id.encode() + b'\x00'
        pose = _align(12 + len(frame), 8)           # body offset of pose.pose.position
        self.dtype = np.dtype({
            'names': ['sec', 'nanosec', 'position', 'covariance'],
            'formats': ['<i4', '<u4', ('<f8', 2), ('<f8', 36)],
            'offsets': [_HEAD, _HEAD + 4, _HEAD + pose, _HEAD + pose + 56],
            'itemsize': _HEAD + pose + 56 + 36 * 8})
        template = bytearray(self.dtype.itemsize)
        head = _Prefix()
        head.body.extend(bytes(8))                  # stamp, filled per message
        head.string(frame_id)
        template[:_HEAD] = CDR_LE
        template[_HEAD:_HEAD + len(head.body)] = head.body
        # orientation w = 1 (x, y, z and position z stay 0)
        w = _HEAD + pose + 48
        template[w:w + 8] = np.float64(1.0).tobytes()
        self._template = np.frombuffer(bytes(template), dtype=np.uint8)
        self._unobserved = float(unobserved_variance)

    def encode(self, stamps_ns: np.ndarray, positions: np.ndarray,
               position_covs: np.ndarray) -> np.ndarray:
        """The messages of ``n`` updates as ``(n, size)`` bytes (see :func:`rows`).

        Args:
            stamps_ns: ``(n,)`` header stamps (ns).
            positions: ``(n, 2)`` positions (m).
            position_covs: ``(n, 2, 2)`` their covariances (m²).

        Raises:
            ValueError: mis-shaped input or a stamp outside the int32-seconds range.
        """
        pos = np.asarray(positions, dtype=float)
        cov2 = np.asarray(position_covs, dtype=float)
        n = pos.shape[0]
        if pos.shape != (n, 2) or cov2.shape != (n, 2, 2) or np.shape(stamps_ns) != (n,):
            msg = (f'pose block: expected (n,) stamps, (n, 2) positions and (n, 2, 2) '
                   f'covariances, got {np.shape(stamps_ns)}, {pos.shape}, {cov2.shape}')
            raise ValueError(msg)
        raw, out = _filled(self._template, n, self.dtype)
        out['sec'], out['nanosec'] = _stamp_fields(stamps_ns)
        out['position'] = pos
        # pose_covariance, element by element: the same operations give the same bits
        off = 0.5 * (cov2[:, 0, 1] + cov2[:, 1, 0])
        cov = np.zeros((n, 36))
        cov[:, POSE_COV_INDEX[:4]] = np.stack(
            [0.5 * (cov2[:, 0, 0] + cov2[:, 0, 0]), off, off,
             0.5 * (cov2[:, 1, 1] + cov2[:, 1, 1])], axis=1)
        cov[:, POSE_COV_INDEX[4:]] = self._unobserved
        out['covariance'] = cov
        return raw


class ArrayBlockEncoder:
    """``Float64MultiArray`` messages of one shape, as built by
    :func:`wiener_mapping.io.messages.multiarray`, for a block at once.

    Args:
        shape: the shape of each message's data (at least one element).
        labels: one dimension label per axis.

    Raises:
        ValueError: labels that do not match the shape, or an empty shape.
    """

    def __init__(self, shape: Sequence[int], labels: Sequence[str]) -> None:
        _, dims = array_layout(np.empty(tuple(shape)), labels)
        self.size = int(np.prod(shape, dtype=int))
        if self.size == 0:
            msg = 'array block: each message needs at least one element'
            raise ValueError(msg)
        self.shape = tuple(int(s) for s in shape)
        head = _Prefix()
        head.uint32(len(dims))
        for label, size, stride in dims:
            head.string(label)
            head.uint32(size)
            head.uint32(stride)
        head.uint32(0)                              # data_offset
        head.uint32(self.size)                      # data: sequence length
        start = _align(len(head.body), 8)           # float64 elements are 8-aligned
        self.dtype = np.dtype({'names': ['data'], 'formats': [('<f8', self.size)],
                               'offsets': [_HEAD + start],
                               'itemsize': _HEAD + start + 8 * self.size})
        template = bytearray(self.dtype.itemsize)
        template[:_HEAD] = CDR_LE
        template[_HEAD:_HEAD + len(head.body)] = head.body
        self._template = np.frombuffer(bytes(template), dtype=np.uint8)

    def encode(self, data: np.ndarray) -> np.ndarray:
        """The messages of ``n`` arrays ``data[i]`` of the encoder's shape as ``(n, size)`` bytes
        (see :func:`rows`).

        Raises:
            ValueError: ``data`` is not ``(n, *shape)``.
        """
        arr = np.asarray(data, dtype=float)
        if arr.shape[1:] != self.shape:
            msg = f'array block: expected (n, {", ".join(map(str, self.shape))}), got {arr.shape}'
            raise ValueError(msg)
        raw, out = _filled(self._template, arr.shape[0], self.dtype)
        out['data'] = arr.reshape(arr.shape[0], self.size)
        return raw


def _pose_stamped_dtype(frame_len: int, start: int) -> tuple[np.dtype, int]:
    """Record type of a ``geometry_msgs/PoseStamped`` whose CDR body starts at ``start``
    (4-aligned) with a frame id of ``frame_len`` bytes (null included), and its size."""
    pose = _align(start + 12 + frame_len, 8) - start       # offset of pose.position
    return np.dtype({'names': ['sec', 'nanosec', 'frame_len', 'position', 'w'],
                     'formats': ['<i4', '<u4', '<u4', ('<f8', 2), '<f8'],
                     'offsets': [0, 4, 8, pose, pose + 48],
                     'itemsize': pose + 56}), pose + 56


def encode_path(stamps_ns: np.ndarray, positions: np.ndarray, frame_id: str,
                stamp_ns: int) -> bytes:
    """A ``nav_msgs/Path`` as built by :func:`wiener_mapping.io.messages.path_msg`, as CDR.

    Args:
        stamps_ns: ``(n,)`` stamp of each pose (ns).
        positions: ``(n, 2)`` metres.
        frame_id: frame of every pose and of the path.
        stamp_ns: the path's header stamp (ns).

    Raises:
        ValueError: mis-shaped input or a stamp outside the int32-seconds range.
    """
    pos = np.asarray(positions, dtype=float)
    n = pos.shape[0]
    if pos.shape != (n, 2) or np.shape(stamps_ns) != (n,):
        msg = f'path: expected (n,) stamps and (n, 2) positions, got {np.shape(stamps_ns)}, {pos.shape}'
        raise ValueError(msg)
    frame = frame_id.encode() + b'\x00'
    head = _Prefix()
    sec, nanosec = _stamp_fields(np.array([stamp_ns]))
    head.body.extend(int(sec[0]).to_bytes(4, 'little', signed=True))
    head.body.extend(int(nanosec[0]).to_bytes(4, 'little'))
    head.string(frame_id)
    head.uint32(n)
    start = len(head.body)                                  # 4-aligned
    sec, nanosec = _stamp_fields(stamps_ns)
    first, size0 = _pose_stamped_dtype(len(frame), start)
    rest, size = _pose_stamped_dtype(len(frame), 0)         # later poses start 8-aligned
    total = start + (size0 + (n - 1) * size if n else 0)
    raw = np.zeros(_HEAD + total, dtype=np.uint8)
    raw[:_HEAD] = np.frombuffer(CDR_LE, dtype=np.uint8)
    raw[_HEAD:_HEAD + start] = np.frombuffer(bytes(head.body), dtype=np.uint8)
    for dtype, lo, hi, at in ((first, 0, min(n, 1), _HEAD + start),
                              (rest, 1, n, _HEAD + start + size0)):
        if hi <= lo:
            continue
        rec = raw[at:at + (hi - lo) * dtype.itemsize].view(dtype)
        rec['sec'], rec['nanosec'] = sec[lo:hi], nanosec[lo:hi]
        rec['frame_len'] = len(frame)
        rec['position'] = pos[lo:hi]
        rec['w'] = 1.0
        chars = raw[at:at + (hi - lo) * dtype.itemsize].reshape(hi - lo, dtype.itemsize)
        chars[:, 12:12 + len(frame)] = np.frombuffer(frame, dtype=np.uint8)
    return raw.tobytes()


def encode_refined(result: RefineResult, frame_id: str, stamp_ns: int) -> dict[str, bytes]:
    """The refined outputs of :data:`wiener_mapping.io.messages.REFINED_OUTPUTS` as CDR, as
    :meth:`wiener_mapping.io.messages.MessageSink.refined` builds them."""
    k = result.theta.shape[0]
    n = result.samples
    out = {
        'refined/theta': ArrayBlockEncoder((k,), THETA_LABELS).encode(result.theta[None]),
        'refined/theta_covariance': ArrayBlockEncoder((k, k), THETA_COV_LABELS).encode(
            result.theta_cov[None]),
        'refined/path_covariance': ArrayBlockEncoder((n, 2, 2), PATH_COV_LABELS).encode(
            result.states_cov[None]),
    }
    encoded = {name: block[0].tobytes() for name, block in out.items()}
    encoded['refined/path'] = encode_path(result.stamps_ns, result.states, frame_id, stamp_ns)
    return encoded


#: Trailing fields after the header: ``(name, numpy type)`` in order; only these are read.
TWIST_STAMPED: Final = (('linear', '<f8', 3), ('angular', '<f8', 3))
RANGE: Final = (('radiation_type', 'u1', 1), ('field_of_view', '<f4', 1), ('min_range', '<f4', 1),
                ('max_range', '<f4', 1), ('range', '<f4', 1), ('variance', '<f4', 1))
POSE_STAMPED: Final = (('position', '<f8', 3), ('orientation', '<f8', 4))


@dataclass(frozen=True)
class StampedBlock:
    """What :func:`decode_stamped` read from a block of header-stamped messages.

    Attributes:
        stamps_ns: ``(n,)`` header stamps (ns; 0 where not decoded).
        frame_ids: ``(n,)`` header frame ids (``''`` where not decoded).
        fields: name -> ``(n,)`` or ``(n, k)`` values of the trailing fields.
        undecoded: indices of the messages whose bytes did not have the expected layout (the
            caller decodes those one by one, which also reports real errors).
    """

    stamps_ns: np.ndarray
    frame_ids: list[str]
    fields: dict[str, np.ndarray]
    undecoded: list[int]


@lru_cache(maxsize=64)
def _stamped_dtype(tail: tuple[tuple[str, str, int], ...], frame_len: int) -> np.dtype:
    """The layout of a header-stamped message whose frame id (with its NUL) has ``frame_len``
    bytes."""
    names, formats, offsets = ['enc', 'sec', 'nanosec', 'frame_len', 'nul'], \
        ['<u2', '<i4', '<u4', '<u4', 'u1'], [0, _HEAD, _HEAD + 4, _HEAD + 8,
                                             _HEAD + 12 + frame_len - 1]
    if frame_len > 1:
        names.append('frame')
        formats.append(f'S{frame_len - 1}')
        offsets.append(_HEAD + 12)
    offset = 12 + frame_len
    for name, kind, count in tail:
        size = np.dtype(kind).itemsize
        offset = _align(offset, size)
        names.append(name)
        formats.append((kind, count) if count > 1 else kind)
        offsets.append(_HEAD + offset)
        offset += size * count
    return np.dtype({'names': names, 'formats': formats, 'offsets': offsets,
                     'itemsize': _HEAD + offset})


def decode_stamped(raws: Sequence[bytes | memoryview],
                   tail: tuple[tuple[str, str, int], ...]) -> StampedBlock:
    """Read the header and the fixed-size trailing fields of a block of CDR messages.

    Messages are grouped by length and frame-id length; each group is read as one structured
    array. A message is left for the caller (``undecoded``) unless it is little-endian CDR
    whose length is exactly that of its layout and whose frame id is NUL-terminated UTF-8.

    Args:
        raws: CDR bytes of messages of one type (e.g. every ``TwistStamped`` of a block).
        tail: that type's fields after the header (:data:`TWIST_STAMPED`, :data:`RANGE`,
            :data:`POSE_STAMPED`).

    Returns:
        The stamps, frame ids and trailing fields, in the order of ``raws``.
    """
    n = len(raws)
    stamps = np.zeros(n, dtype=np.int64)
    frames = [''] * n
    fields = {name: np.zeros((n, count) if count > 1 else n, dtype=kind)
              for name, kind, count in tail}
    undecoded: list[int] = []
    if n == 0:
        return StampedBlock(stamps, frames, fields, undecoded)
    lengths = np.fromiter(map(len, raws), dtype=np.int64, count=n)
    frame_lens = np.zeros(n, dtype=np.int64)
    short = lengths < _HEAD + 12
    for i in np.flatnonzero(short).tolist():
        undecoded.append(i)
    for i in np.flatnonzero(~short).tolist():
        frame_lens[i] = int.from_bytes(bytes(raws[i][_HEAD + 8:_HEAD + 12]), 'little')
    keys = lengths * (1 << 32) + frame_lens
    order = np.flatnonzero(~short)
    for key in np.unique(keys[order]).tolist():
        idx = order[keys[order] == key]
        length, frame_len = divmod(int(key), 1 << 32)
        dtype = _stamped_dtype(tail, frame_len) if frame_len >= 1 else None
        if dtype is None or dtype.itemsize != length:
            undecoded.extend(idx.tolist())
            continue
        rec = np.frombuffer(b''.join(raws[i] for i in idx.tolist()), dtype=dtype)
        good = (rec['enc'] == 0x0100) & (rec['nul'] == 0)   # bytes 00 01: little-endian CDR
        names: list[str] = [''] * rec.shape[0]
        if frame_len > 1:
            texts = rec['frame']
            uniq, inverse = np.unique(texts, return_inverse=True)
            decoded = []
            for j, value in enumerate(uniq.tolist()):
                try:
                    text = value.decode('utf-8')
                except UnicodeDecodeError:
                    text = None
                # numpy drops trailing NULs of an 'S' field: a frame id with one inside is not
                # what it reads as, so such messages are decoded by the caller
                if text is not None and len(value) != frame_len - 1:
                    text = None
                decoded.append(text)
            names = [decoded[k] for k in inverse.tolist()]
            good &= np.array([name is not None for name in names])
        ok = np.flatnonzero(good)
        undecoded.extend(idx[~good].tolist())
        at = idx[ok]
        stamps[at] = rec['sec'][ok].astype(np.int64) * NS_PER_S + rec['nanosec'][ok]
        for k, i in zip(ok.tolist(), at.tolist()):
            frames[i] = names[k]
        for name, _, _ in tail:
            fields[name][at] = rec[name][ok]
    undecoded.sort()
    return StampedBlock(stamps, frames, fields, undecoded)
