"""Offline mapping of a bag: the estimator node's pipeline on recorded messages, in one process.

:func:`map_bag` reads a rosbag2 bag (folder or ``.mcap``) in log-time order, reads the velocity
(``geometry_msgs/TwistStamped``) and sonar (``sensor_msgs/Range``) messages into the typed samples
of :mod:`wiener_mapping.stream.samples` (the readers of :mod:`wiener_mapping.io.messages`, or for
whole blocks at once the equivalent :func:`wiener_mapping.io.cdr.decode_stamped`) and feeds them
to the same :class:`~wiener_mapping.stream.mapper.OnlineMapper` the node runs. Fed the messages
in the order a replay delivers them, it computes what ``estimator_node`` computes from that
replay (same updates, same θ̂; ``test/ros/test_offline_vs_node.py``). It imports no rclpy: bags
are read and written with rosbags and mcap (:mod:`wiener_mapping.io.bags`).

The vehicle input modes (body-frame DVL + IMU, odometry, altitude + vehicle depth, multibeam;
docs/vehicle.md) read the topics the node subscribes to with the same settings, deserialized by
rosbags, through the node's own handlers (:func:`wiener_mapping.io.inputs.input_subscriptions`
and a :class:`~wiener_mapping.stream.vehicle.VehicleInputs`) merged in the node's streams; the
result equals the node's on the same messages (``test/ros/test_offline_vehicle_inputs.py``).
With a vehicle-depth input the depths are below ``vertical_datum``, which map.nc, map.tif and
summary.json record with the map origin.

Products, written into ``out_dir``::

    estimates/     rosbag2 MCAP bag with the node's output topics and types:
                   /estimator_node/pose, /theta, /theta_covariance at every update (log time
                   and header stamp = the depth stamp), /basis once before the first update,
                   /path and /map once after the last one, and with refine=True
                   /refined/{theta,theta_covariance,path,path_covariance} (what the node
                   publishes) plus /refined/pose, one PoseWithCovarianceStamped per refined
                   pose (header stamp = the pose's depth stamp), all at the log time of the
                   last update. The messages are those of the node's sink
                   (:class:`~wiener_mapping.io.messages.MessageSink`) built with rosbags'
                   classes; the per-update and refined ones are encoded a block at a time
                   (:mod:`wiener_mapping.io.cdr`, the same bytes).
    summary.json   samples, theta, theta_covariance, final_pose (+ covariance), rejected
                   counts, seconds, the settings used; "refined" with refine=True; ground-truth
                   errors when the bag carries /auv/ground_truth/theta (and .../pose).
    map.nc         the seabed estimate on the ~/map grid: depth and its 1-sigma standard error
                   from Sigma_theta; CF-1.8, NetCDF3 classic (scipy.io.netcdf_file).
    map_refined.nc with refine=True: the same grid from the refined theta and Sigma_theta.
    report.png     map, uncertainty and track (with ground truth: true track, theta error and
                   position error over time).
    map.tif        with map_origin and rasterio installed: depth and depth_std as a GeoTIFF on
                   the map frame's transverse Mercator CRS, for GIS (wiener_mapping.io.geotiff).

``/path`` and ``/map`` are written once, at the end, rather than at the node's wall-clock
rates: each is cumulative, so the last one holds everything, and re-writing the whole path every
second of bag time would make the bag grow quadratically with its length.

Output discipline: everything is written into a temporary directory next to ``out_dir`` and
renamed into place at the end, so an error (bad bag, corrupted data, disk full, Ctrl-C) never
leaves an ``out_dir`` that looks complete. An existing non-empty ``out_dir`` is refused unless
``overwrite`` is set, and even then only if it holds a previous ``summary.json`` (so a typo in
``--out`` cannot replace an unrelated directory).

Parameters: :func:`load_node_settings` reads the node's ``--params-file`` YAML
(``config/estimator.yaml``) with the node's parameter names, defaults, types and ranges
(:mod:`wiener_mapping.params`), so one file configures both.
"""

from __future__ import annotations

import math
import os
import secrets
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np

from wiener_mapping import __version__
from wiener_mapping.errors import ValidationError, WienerMappingError
from wiener_mapping.io import cdr
from wiener_mapping.io import messages as msgs
from wiener_mapping.io.bags import (BagError, BagWriter, RawMessage, deserialize, make_qos,
                                    message_types, open_bag)
from wiener_mapping.io.inputs import (Handler, Subscription, input_subscriptions, input_topics,
                                      is_map_frame)
from wiener_mapping.io.messages import OUTPUTS, MessageSink
from wiener_mapping.io.products import (MapOrigin, Track, position_errors, truth_depth,
                                        write_netcdf, write_report, write_summary)
from wiener_mapping.metrics import theta_error, track_errors
from wiener_mapping.io.params_file import load_node_settings
from wiener_mapping.params import MAPPER_PARAMETERS, NODE_NAME, NODE_PARAMETERS, NodeSettings
from wiener_mapping.stream.reorder import StampMerge
from wiener_mapping.stream.mapper import (EstimateUpdate, MapperConfig, OnlineMapper,
                                          RefineResult, RefineUnavailable, SeabedGrid,
                                          seabed_grid)
from wiener_mapping.stream.samples import DepthSample, VelocitySample
from wiener_mapping.stream.vehicle import VehicleInputs

if TYPE_CHECKING:
    from os import PathLike

__all__ = [
    'GROUND_TRUTH_TOPICS', 'BagSink', 'OfflineError', 'OutputSettings', 'load_node_settings',
    'map_bag', 'run_map', 'summary_text',
]

VELOCITY_TYPE: Final = 'geometry_msgs/msg/TwistStamped'
DEPTH_TYPE: Final = 'sensor_msgs/msg/Range'
ARRAY_TYPE: Final = 'std_msgs/msg/Float64MultiArray'
POSE_TYPE: Final = 'geometry_msgs/msg/PoseStamped'

#: Ground-truth topics of ``sim_node`` that the products use when a bag has them.
GROUND_TRUTH_TOPICS: Final[dict[str, str]] = {
    '/auv/ground_truth/theta': ARRAY_TYPE,
    '/auv/ground_truth/frequencies': ARRAY_TYPE,
    '/auv/ground_truth/pose': POSE_TYPE,
    '/auv/ground_truth/seabed': msgs.CLOUD_TYPE,
}
_TRUE_THETA_TOPIC: Final = '/auv/ground_truth/theta'
_TRUE_POSE_TOPIC: Final = '/auv/ground_truth/pose'
_TRUE_SEABED_TOPIC: Final = '/auv/ground_truth/seabed'

#: The node's outputs are named ``/estimator_node/<output>`` (``~`` = ``/estimator_node``).
NODE: Final = '/' + NODE_NAME

#: The node's offered QoS: reliable keep-last 10 for the streams, latched (reliable +
#: transient-local, depth 1) for map, basis and the refined outputs.
_STREAM_QOS = make_qos('reliable', 'volatile', 'keep_last', depth=10)
_LATCHED_QOS = make_qos('reliable', 'transient_local', 'keep_last', depth=1)

#: Updates per block handed to the sink: the block encoders' numpy calls then cost little per
#: update, and the arrays of a block (about 0.6 MB with K = 11) stay in cache.
_BATCH = 512

#: Input messages read and decoded per block.
_INPUT_BLOCK = 4096


class OfflineError(WienerMappingError):
    """Offline mapping cannot run or finish (the message is one line naming the problem)."""


def _oneline(exc: BaseException) -> str:
    return ' '.join(str(exc).split()) or type(exc).__name__


@dataclass(frozen=True)
class OutputSettings:
    """Node-level settings the products use (names and defaults of the node's parameters).

    Attributes:
        map_frame: frame of every output.
        map_resolution: grid spacing of ~/map and map.nc, metres.
        map_margin: border around the surveyed area, metres.
        map_max_points: cap on grid points (the grid is coarsened to stay below it).
        unobserved_variance: pose variance of z, roll, pitch, yaw (m², rad²).
        map_origin: ``[latitude, longitude]`` of the map frame (degrees) or None: with it,
            map.nc is georeferenced (docs/vehicle.md §4).
        vertical_datum: datum of the depths (``vertical_datum`` with a vehicle-depth input:
            seabed depth = vehicle depth + altitude), or None: depths below the survey plane.
    """

    map_frame: str = NODE_PARAMETERS['map_frame'].default
    map_resolution: float = NODE_PARAMETERS['map_resolution'].default
    map_margin: float = NODE_PARAMETERS['map_margin'].default
    map_max_points: int = NODE_PARAMETERS['map_max_points'].default
    unobserved_variance: float = NODE_PARAMETERS['unobserved_variance'].default
    map_origin: tuple[float, float] | None = None
    vertical_datum: str | None = None

    @classmethod
    def from_node(cls, settings: NodeSettings) -> OutputSettings:
        """The output part of the node's settings."""
        origin = None if settings.map_origin is None else (
            float(settings.map_origin[0]), float(settings.map_origin[1]))
        datum = (None if settings.vehicle.vehicle_depth_input == 'none'
                 else settings.vertical_datum)
        return cls(settings.map_frame, settings.map_resolution, settings.map_margin,
                   settings.map_max_points, settings.unobserved_variance, origin, datum)


def _check_out_dir(out: Path, overwrite: bool) -> None:
    if not out.exists() and not out.is_symlink():
        return
    if not out.is_dir():
        msg = f'output {out} exists and is not a directory'
        raise OfflineError(msg)
    if not any(out.iterdir()):
        return
    if not overwrite:
        msg = (f'output directory {out} exists and is not empty; choose another one, or '
               'overwrite earlier output (--overwrite)')
        raise OfflineError(msg)
    if not (out / 'summary.json').is_file():
        msg = (f'output directory {out} does not look like mapping output (no summary.json); '
               'refusing to replace it')
        raise OfflineError(msg)


def _partial_prefix(out: Path) -> str:
    """Name prefix of the hidden work folders of ``out``: ``.NAME.partial-PID-``."""
    return f'.{out.name}.partial-'


def _remove_stale_partials(out: Path) -> list[Path]:
    """Remove the work folders of ``out`` left by runs that were killed (SIGKILL, power loss):
    those whose process (the PID in their name) no longer exists. Returns what was removed."""
    removed: list[Path] = []
    if not out.parent.is_dir():
        return removed
    prefix = _partial_prefix(out)
    for p in out.parent.glob(prefix + '*'):
        pid_text = p.name[len(prefix):].split('-', 1)[0]
        if not pid_text.isdigit() or not p.is_dir():
            continue
        pid = int(pid_text)
        if pid == os.getpid():
            continue
        try:
            os.kill(pid, 0)
            continue            # that run is still going
        except ProcessLookupError:
            pass
        except PermissionError:
            continue            # another user's live process
        shutil.rmtree(p, ignore_errors=True)
        removed.append(p)
    return removed


def _make_parents(path: Path) -> list[Path]:
    """Create the missing parents of ``path``; return the ones created (outermost first)."""
    missing = [p for p in reversed(path.parents) if not p.exists()]
    for p in missing:
        p.mkdir()
    return missing


def _install(tmp: Path, out: Path) -> None:
    """Move the finished ``tmp`` to ``out``, replacing a previous (checked) output."""
    old: Path | None = None
    if out.is_dir():
        if any(out.iterdir()):
            old = Path(tempfile.mkdtemp(prefix=f'.{out.name}.old-', dir=out.parent))
            os.replace(out, old / out.name)
        else:
            out.rmdir()
    os.replace(tmp, out)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


class BagSink(MessageSink):
    """The node's outputs written into a bag: the node's sink, with a bag writer as ``emit``.

    Every message is the one :class:`~wiener_mapping.io.messages.MessageSink` builds (with
    rosbags' classes), on the topic the node publishes it on, with the node's offered QoS, at
    log time = the product's stamp. :meth:`updates` encodes the three per-update messages of a
    whole block at once (:mod:`wiener_mapping.io.cdr`: the same bytes as building and
    serializing them one by one, which ``fast=False`` does) and keeps the per-update history
    that the report and the ground-truth errors need.

    Args:
        writer: an open bag writer.
        frame_id: frame of every output.
        unobserved_variance: pose variance of z, roll, pitch, yaw (m², rad²).
        fast: encode the per-update messages in blocks.
    """

    def __init__(self, writer: BagWriter, frame_id: str, unobserved_variance: float, *,
                 fast: bool = True) -> None:
        super().__init__(message_types(), frame_id, unobserved_variance, self._write)
        self.writer = writer
        self.counts: dict[str, int] = {}
        self._fast = fast
        self._pose = cdr.PoseBlockEncoder(frame_id, unobserved_variance)
        self._arrays: dict[tuple[int, ...], tuple[cdr.ArrayBlockEncoder, ...]] = {}
        self._parts: list[tuple[np.ndarray, ...]] = []

    def topic(self, name: str) -> str:
        """The bag topic of output ``name`` (added to the bag on first use)."""
        topic = f'{NODE}/{name}'
        if topic not in self.counts:
            out = OUTPUTS[name]
            self.writer.add_topic(topic, out.msgtype,
                                  qos=_LATCHED_QOS if out.latched else _STREAM_QOS)
            self.counts[topic] = 0
        return topic

    def _write(self, name: str, stamp_ns: int, msg: Any) -> None:
        topic = self.topic(name)
        self.writer.write(topic, stamp_ns, msg)
        self.counts[topic] += 1

    def updates(self, updates: Sequence[EstimateUpdate]) -> None:
        if not updates:
            return
        # the local map model's θ holds the active bumps, whose number changes as tiles come and
        # go: encode each run of equal shapes as one block (the messages are the node's)
        shape = updates[0].theta.shape
        cut = next((i for i, u in enumerate(updates) if u.theta.shape != shape), None)
        if cut is not None:
            self.updates(updates[:cut])
            self.updates(updates[cut:])
            return
        stamps = np.fromiter((u.stamp_ns for u in updates), dtype=np.int64, count=len(updates))
        theta = np.stack([u.theta for u in updates])
        if any(u.theta_cov is None for u in updates):
            msg = 'the updates carry no theta covariance (theta_cov_in_updates=False)'
            raise OfflineError(msg)
        theta_cov = np.stack([u.theta_cov for u in updates])
        position = np.stack([u.position for u in updates])
        position_cov = np.stack([u.position_cov for u in updates])
        self._parts.append((stamps, theta, position, np.trace(theta_cov, axis1=1, axis2=2),
                            position_cov[:, 0, 0] + position_cov[:, 1, 1]))
        if not self._fast:
            super().updates(updates)
            return
        k = theta.shape[1]
        arrays = self._arrays.get(theta.shape[1:])
        if arrays is None:
            arrays = (cdr.ArrayBlockEncoder((k,), msgs.THETA_LABELS),
                      cdr.ArrayBlockEncoder((k, k), msgs.THETA_COV_LABELS))
            self._arrays[theta.shape[1:]] = arrays
        try:
            blocks = {self.topic('pose'): cdr.rows(self._pose.encode(stamps, position,
                                                                      position_cov)),
                      self.topic('theta'): cdr.rows(arrays[0].encode(theta)),
                      self.topic('theta_covariance'): cdr.rows(arrays[1].encode(theta_cov))}
        except ValueError as exc:
            msg = f'cannot write the estimates: {exc}'
            raise OfflineError(msg) from None
        self.writer.write_block(stamps.tolist(), blocks)
        for topic in blocks:
            self.counts[topic] += len(updates)

    def refined(self, stamp_ns: int, result: RefineResult) -> None:
        if not self._fast:
            super().refined(stamp_ns, result)
            return
        try:
            encoded = cdr.encode_refined(result, self.frame_id, stamp_ns)
        except ValueError as exc:
            msg = f'cannot write the refined estimates: {exc}'
            raise OfflineError(msg) from None
        for name in msgs.REFINED_OUTPUTS:
            self.writer.write_raw(self.topic(name), stamp_ns, encoded[name])
            self.counts[self.topic(name)] += 1

    def refined_poses(self, stamp_ns: int, result: RefineResult) -> None:
        if not self._fast:
            super().refined_poses(stamp_ns, result)
            return
        topic = self.topic('refined/pose')
        try:
            block = self._pose.encode(result.stamps_ns, result.states, result.states_cov)
        except ValueError as exc:
            msg = f'cannot write the refined poses: {exc}'
            raise OfflineError(msg) from None
        self.writer.write_block([stamp_ns] * result.samples, {topic: cdr.rows(block)})
        self.counts[topic] += result.samples

    def track(self) -> Track:
        """The per-update history of everything :meth:`updates` received."""
        if not self._parts:
            empty = np.zeros(0)
            return Track(np.zeros(0, dtype=np.int64), np.zeros((0, 0)), np.zeros((0, 2)),
                         empty, empty)
        cols = list(zip(*self._parts))
        if len({t.shape[1] for t in cols[1]}) > 1:
            # the local model's active θ changes size: no θ history (it has no θ error either)
            cols[1] = [np.zeros((t.shape[0], 0)) for t in cols[1]]
        return Track(*(np.concatenate(c) for c in cols))


#: Kinds of input record (the first item of each, see :class:`_Inputs`).
_VELOCITY, _DEPTH, _TRUE_THETA, _TRUE_FREQUENCIES, _MESSAGE = range(5)


@dataclass(frozen=True)
class _Handled:
    """What an input topic's messages go to in the vehicle input modes: the merge stream,
    the node's handler and the topic (:mod:`wiener_mapping.io.inputs`)."""

    stream: int
    handler: Handler
    topic: str


class _Inputs:
    """The bag's input messages as ``(kind, value)`` records, in log-time order.

    Velocity and depth messages become :class:`VelocitySample` and :class:`DepthSample`; a block
    of them is decoded at once by :func:`wiener_mapping.io.cdr.decode_stamped`, and any message
    it leaves undecoded goes through rosbags and the readers of :mod:`wiener_mapping.io.messages`
    (which also report undecodable bytes). The values are those rosbags and rclpy give (the
    float32 Range fields included), so the mapper sees what the node sees. The ground-truth
    track (``/auv/ground_truth/pose``) is collected on the way.

    With ``handlers`` (the vehicle input modes: ``{topic: _Handled}``) the messages of those
    topics are deserialized by rosbags and become ``(_MESSAGE, (handled, stamp, message))``
    records for the node's handlers, and the velocity and depth topics are not read.
    """

    def __init__(self, velocity_topic: str, depth_topic: str, pose_topic: str | None,
                 skip_corrupt: bool = False,
                 handlers: Mapping[str, _Handled] | None = None) -> None:
        self._handlers = dict(handlers or {})
        if self._handlers:
            velocity_topic = depth_topic = ''
        self._velocity = velocity_topic
        self._depth = depth_topic
        self._pose = pose_topic
        self._skip_corrupt = skip_corrupt
        inputs = list(self._handlers) or [velocity_topic, depth_topic]
        #: messages read so far per input topic (the index of the next one)
        self._seen = dict.fromkeys(inputs, 0)
        #: undecodable input messages skipped (``skip_corrupt``), per topic
        self.corrupt = dict.fromkeys(inputs, 0)
        self.truth_stamps: list[np.ndarray] = []
        self.truth_xy: list[np.ndarray] = []
        self.seabed_nodes: np.ndarray | None = None   # (n, 3) true depth grid (seabed 'real')
        self.notes: list[str] = []

    def records(self, messages: Iterable[RawMessage],
                progress: _Progress) -> Iterator[tuple[int, Any]]:
        """The records of ``messages`` (input topics and ground truth, log-time order)."""
        block: list[RawMessage] = []
        for m in messages:
            block.append(m)
            if len(block) == _INPUT_BLOCK:
                yield from self._decode(block)
                progress.advance(len(block))
                block = []
        yield from self._decode(block)
        progress.advance(len(block))

    def _decode(self, block: list[RawMessage]) -> list[tuple[int, Any]]:
        velocity = [m for m in block if m.topic == self._velocity]
        depth = [m for m in block if m.topic == self._depth]
        pose = [m for m in block if m.topic == self._pose]
        v_iter = iter(self._samples(velocity, _velocity_samples))
        d_iter = iter(self._samples(depth, _depth_samples))
        if pose:
            self._truth(pose)
        out: list[tuple[int, Any]] = []
        handled = self._handled(block) if self._handlers else {}
        for i, m in enumerate(block):
            topic = m.topic
            if topic in self._handlers:
                msg = handled.get(i)
                if msg is not None:
                    h = self._handlers[topic]
                    out.append((_MESSAGE, (h, msgs.stamp_to_ns(msg.header.stamp), msg)))
            elif topic == self._velocity:
                sample = next(v_iter)
                if sample is not None:
                    out.append((_VELOCITY, sample))
            elif topic == self._depth:
                sample = next(d_iter)
                if sample is not None:
                    out.append((_DEPTH, sample))
            elif topic == _TRUE_SEABED_TOPIC:
                try:
                    self.seabed_nodes = msgs.cloud_points(deserialize(m.raw, m.msgtype))[1]
                except ValueError as exc:
                    self.notes.append(f'ignored a {topic} message: {_oneline(exc)}')
            elif topic != self._pose:
                try:
                    data = msgs.multiarray_to_numpy(deserialize(m.raw, m.msgtype))
                    if topic == _TRUE_THETA_TOPIC:
                        out.append((_TRUE_THETA, data.ravel()))
                    else:
                        out.append((_TRUE_FREQUENCIES, data.reshape(-1, 2)))
                except ValueError as exc:   # ground truth is optional: note it and go on
                    self.notes.append(f'ignored a {topic} message: {_oneline(exc)}')
        return out

    def _handled(self, block: list[RawMessage]) -> dict[int, Any]:
        """The handled topics' messages of ``block`` deserialized by rosbags, by index in the
        block (undecodable ones as :meth:`_samples` treats them)."""
        out: dict[int, Any] = {}
        for topic in self._handlers:
            index = [i for i, m in enumerate(block) if m.topic == topic]
            if not index:
                continue

            def read(part: list[RawMessage], bad: _OnCorrupt) -> list[Any]:
                got: list[Any] = [None] * len(part)
                return _fallback(got, part, range(len(part)), lambda msg: msg, bad)

            for i, msg in zip(index, self._samples([block[i] for i in index], read)):
                if msg is not None:
                    out[i] = msg
        return out

    def _samples(self, block: list[RawMessage],
                 decode: Callable[[list[RawMessage], _OnCorrupt], list[Any]]) -> list[Any]:
        """``decode(block)``; an undecodable message raises a :class:`BagError` naming its
        topic, index on that topic and log time, or (``skip_corrupt``) becomes None, counted
        and noted."""
        if not block:
            return []
        topic = block[0].topic
        first = self._seen[topic]
        self._seen[topic] += len(block)

        def bad(i: int, m: RawMessage, exc: BagError) -> None:
            where = (f'{topic} message {first + i} (0-based; log time {m.timestamp_ns} ns): '
                     f'{exc}')
            if not self._skip_corrupt:
                msg = f'{where}; --skip-corrupt skips and counts such messages'
                raise BagError(msg)
            self.corrupt[topic] += 1
            if self.corrupt[topic] <= 10:
                self.notes.append(f'skipped corrupt {where}')

        return decode(block, bad)

    def _truth(self, pose: list[RawMessage]) -> None:
        got = cdr.decode_stamped([m.raw for m in pose], cdr.POSE_STAMPED)
        stamps, xy = got.stamps_ns, got.fields['position'][:, :2].copy()
        for i in got.undecoded:
            stamps[i], xy[i, 0], xy[i, 1] = msgs.pose_stamped_xy(
                deserialize(pose[i].raw, pose[i].msgtype))
        self.truth_stamps.append(stamps)
        self.truth_xy.append(xy)

    def truth(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The ground-truth track ``(stamps (m,) ns, xy (m, 2) m)`` sorted by stamp, if any."""
        if not self.truth_stamps:
            return None
        stamps = np.concatenate(self.truth_stamps)
        xy = np.concatenate(self.truth_xy)
        order = np.argsort(stamps, kind='stable')
        return stamps[order], xy[order]


#: ``bad(index in block, message, error)``: what to do with an undecodable message.
_OnCorrupt = Callable[[int, RawMessage, BagError], None]


def _fallback(out: list[Any], block: list[RawMessage], undecoded: Iterable[int],
              read: Callable[[Any], Any], bad: _OnCorrupt) -> list[Any]:
    """Decode the ``undecoded`` messages of ``block`` through rosbags and ``read``; the ones
    rosbags cannot decode either go to ``bad`` and become None."""
    for i in undecoded:
        try:
            out[i] = read(deserialize(block[i].raw, block[i].msgtype))
        except BagError as exc:
            bad(i, block[i], exc)
            out[i] = None
    return out


def _velocity_samples(block: list[RawMessage], bad: _OnCorrupt) -> list[VelocitySample | None]:
    got = cdr.decode_stamped([m.raw for m in block], cdr.TWIST_STAMPED)
    lin = got.fields['linear']
    out = list(map(VelocitySample, got.stamps_ns.tolist(), lin[:, 0].tolist(),
                   lin[:, 1].tolist(), got.frame_ids))
    return _fallback(out, block, got.undecoded, msgs.velocity_sample, bad)


def _depth_samples(block: list[RawMessage], bad: _OnCorrupt) -> list[DepthSample | None]:
    got = cdr.decode_stamped([m.raw for m in block], cdr.RANGE)
    f = got.fields
    # float32 -> Python float is exact: the values rosbags and rclpy give
    out = list(map(DepthSample, got.stamps_ns.tolist(), f['range'].tolist(),
                   f['variance'].tolist(), f['min_range'].tolist(), f['max_range'].tolist(),
                   got.frame_ids))
    return _fallback(out, block, got.undecoded, msgs.depth_sample, bad)


class _Progress:
    """A tqdm bar on stderr, only on a terminal (and only if tqdm is installed)."""

    def __init__(self, total: int, enabled: bool, label: str) -> None:
        self._bar: Any = None
        if not enabled or not sys.stderr.isatty():
            return
        try:
            from tqdm import tqdm
        except ImportError:
            return
        self._bar = tqdm(total=total, desc=label, unit='msg', unit_scale=True, file=sys.stderr,
                         mininterval=0.5, leave=False)

    def advance(self, n: int) -> None:
        if self._bar is not None:
            self._bar.update(n)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


def _listify(value: object) -> object:
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, tuple):
        return [_listify(v) for v in value]
    return value


@dataclass
class _Fed:
    """What reading the bag produced besides the updates."""

    updates: int = 0
    true_theta: np.ndarray | None = None
    true_frequencies: np.ndarray | None = None
    events: list[str] = field(default_factory=list)
    #: input messages a handler could not read (a malformed PointCloud2 …), per topic: the
    #: node logs and counts them as internal errors and goes on
    unreadable: dict[str, int] = field(default_factory=dict)


def _feed(records: Iterable[tuple[int, Any]], mapper: OnlineMapper, sink: BagSink) -> _Fed:
    """Feed the input records (log-time order) to the mapper in stamp order across the two
    input topics, as the node's inbox does (:class:`~wiener_mapping.stream.reorder.StampMerge`;
    the vehicle inputs' messages to the node's handlers, in the node's streams); hand every
    update to ``sink``."""
    fed = _Fed()
    batch: list[EstimateUpdate] = []
    add_velocity, add_depth = mapper.add_velocity, mapper.add_depth
    merge = StampMerge(2)

    def handle(item: tuple[_Handled, Any]) -> list[EstimateUpdate]:
        h, msg = item
        try:
            return h.handler(msg)
        except (ValueError, WienerMappingError) as exc:
            n = fed.unreadable.get(h.topic, 0) + 1
            fed.unreadable[h.topic] = n
            if n <= 10:
                fed.events.append(f'ignored a {h.topic} message: {_oneline(exc)}')
            return []

    def process(ready: list[tuple[int, int, Any, float]]) -> None:
        nonlocal batch
        for _, stream, value, _ in ready:
            if isinstance(value[0], _Handled):
                updates = handle(value)
            else:
                updates = add_velocity(*value) if stream == 0 else add_depth(*value)
            if updates:
                # the node latches ~/basis at startup, before every update; the local model
                # has no frequencies and no ~/basis (as estimator_node)
                frequencies = getattr(mapper.basis, 'frequencies', None)
                if fed.updates == 0 and frequencies is not None:
                    sink.basis(updates[0].stamp_ns, frequencies)
                fed.updates += len(updates)
                batch.extend(updates)
                if len(batch) >= _BATCH:
                    sink.updates(batch)
                    batch = []

    for i, (kind, value) in enumerate(records):
        if kind == _VELOCITY:
            merge.put(0, int(value[0]), value)
        elif kind == _DEPTH:
            merge.put(1, int(value[0]), value)
        elif kind == _MESSAGE:
            h, stamp, msg = value
            merge.put(h.stream, stamp, (h, msg))
        else:
            if kind == _TRUE_THETA:
                fed.true_theta = value
            else:
                fed.true_frequencies = value
            continue
        process(merge.pop_ready())
        if not i % _INPUT_BLOCK:
            fed.events.extend(e.message for e in mapper.pop_events())
    process(merge.flush())
    sink.updates(batch)
    fed.events.extend(e.message for e in mapper.pop_events())
    return fed


def map_bag(bag_path: str | PathLike[str], out_dir: str | PathLike[str], *,
            config: MapperConfig, velocity_topic: str = '/auv/velocity',
            depth_topic: str = '/auv/sonar/depth', refine: bool = False,
            progress: bool = True, overwrite: bool = False,
            output: OutputSettings | None = None,
            params_file: str | PathLike[str] | None = None,
            skip_corrupt: bool = False, node: NodeSettings | None = None) -> dict[str, Any]:
    """Map a bag offline with the estimator node's pipeline; write the products into ``out_dir``.

    Args:
        bag_path: rosbag2 folder (``metadata.yaml`` + ``.mcap``) or a ``.mcap`` file.
        out_dir: output directory (created; see the module docstring for its contents).
        config: the estimator configuration (the node's estimator parameters).
        velocity_topic: ``geometry_msgs/msg/TwistStamped`` input topic.
        depth_topic: ``sensor_msgs/msg/Range`` input topic.
        refine: also run the refinement (``refine_method``) over the refine window
            (what ``~/refine`` does at the end of the bag) and write its products.
        progress: show a progress bar on stderr (only when it is a terminal).
        overwrite: replace an existing non-empty ``out_dir`` that holds earlier output.
        output: frame, grid and pose-covariance settings (default: the node's defaults).
        params_file: recorded in the summary as the origin of the settings.
        skip_corrupt: skip velocity and depth messages that cannot be decoded (counted in the
            summary's ``corrupt_skipped``) instead of stopping at the first one.
        node: the node's settings. When they choose a vehicle input mode (``motion_input``,
            ``sonar_input``, ``vehicle_depth_input``, or a ``TwistWithCovarianceStamped``
            velocity; docs/vehicle.md) the bag's inputs are those the node subscribes to, on
            its topics (``velocity_topic`` and ``depth_topic`` are then ignored), and their
            messages go through the node's own handlers
            (:func:`wiener_mapping.io.inputs.input_subscriptions`, a
            :class:`~wiener_mapping.stream.vehicle.VehicleInputs`) in the node's merge order.

    Returns:
        The summary (also written to ``summary.json``).

    Raises:
        BagError: missing, unreadable, truncated or corrupted bag, empty bag, missing topic or
            wrong message type.
        OfflineError: existing output, no velocity/depth pair, or the products cannot be
            written.
        ValidationError: ``config`` is not a :class:`MapperConfig` or the topics are invalid.
    """
    t_start = time.perf_counter()
    if not isinstance(config, MapperConfig):
        msg = f'config: expected a MapperConfig, got {type(config).__name__}'
        raise ValidationError(msg)
    for name, topic in (('velocity_topic', velocity_topic), ('depth_topic', depth_topic)):
        if not isinstance(topic, str) or not topic.strip('/'):
            msg = f'{name}: expected a topic name, got {topic!r}'
            raise ValidationError(msg)
    if node is not None and is_map_frame(node):
        node = None         # the map-frame inputs: the block decoders below
    if node is None and velocity_topic == depth_topic:
        msg = f'velocity_topic and depth_topic are the same topic {velocity_topic!r}'
        raise ValidationError(msg)
    require = ({velocity_topic: VELOCITY_TYPE, depth_topic: DEPTH_TYPE} if node is None
               else input_topics(node))
    out_settings = output or OutputSettings()
    bag_path = Path(bag_path)
    out = Path(out_dir).absolute()
    _check_out_dir(out, overwrite)
    bag = open_bag(bag_path, require=require)
    created: list[Path] = []
    tmp: Path | None = None
    try:
        # ground truth is optional: used when present with the type sim_node publishes
        truth = [t for t, ty in GROUND_TRUTH_TOPICS.items()
                 if t in bag.topics and bag.topics[t].msgtype == ty and t not in require]
        topics = [*require, *truth]
        try:
            created = _make_parents(out)
            _remove_stale_partials(out)
            # named before it exists, so a signal right after the mkdir still finds it to remove
            tmp = out.parent / f'{_partial_prefix(out)}{os.getpid()}-{secrets.token_hex(4)}'
            tmp.mkdir(mode=0o700)
        except OSError as exc:
            msg = f'cannot create the output directory {out}: {_oneline(exc)}'
            raise OfflineError(msg) from None
        progress_bar = _Progress(sum(bag.topics[t].count for t in topics), progress,
                                 bag_path.name)
        try:
            summary = _map_into(bag, bag_path, tmp, topics, velocity_topic, depth_topic,
                                config, out_settings, refine, progress_bar, params_file,
                                skip_corrupt, node)
        finally:
            progress_bar.close()
        try:
            _check_out_dir(out, overwrite)   # again: something may have appeared meanwhile
            summary['seconds'] = time.perf_counter() - t_start
            summary = write_summary(tmp / 'summary.json', summary)
            mode = 0o777 & ~_umask()
            os.chmod(tmp, mode)   # the work folder is private; the result is an ordinary dir
            _install(tmp, out)
        except OSError as exc:
            msg = f'cannot write the results into {out}: {_oneline(exc)}'
            raise OfflineError(msg) from None
        tmp = None
        return summary
    finally:
        bag.close()
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
            for p in reversed(created):
                try:
                    p.rmdir()
                except OSError:
                    break


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _map_into(bag: Any, bag_path: Path, tmp: Path, topics: list[str], velocity_topic: str,
              depth_topic: str, config: MapperConfig, out_settings: OutputSettings,
              refine: bool, progress: _Progress,
              params_file: str | PathLike[str] | None,
              skip_corrupt: bool = False, node: NodeSettings | None = None) -> dict[str, Any]:
    mapper = OnlineMapper(config, theta_cov_in_updates=True)   # /theta_covariance per update
    vehicle: VehicleInputs | None = None
    subs: list[Subscription] = []
    if node is not None:
        # the node's inputs and handlers, fed in the node's merge streams (io.inputs)
        vehicle = VehicleInputs(mapper, node.vehicle, config.sync_queue_size)
        subs = input_subscriptions(node, mapper, vehicle)
    handlers = {sub.topic: _Handled(sub.stream, sub.handler, sub.topic) for sub in subs}
    try:
        writer = BagWriter(tmp / 'estimates').open()
    except BagError as exc:
        msg = f'cannot write the estimates bag in {tmp}: {exc}'
        raise OfflineError(msg) from None
    frame = out_settings.map_frame
    sink = BagSink(writer, frame, out_settings.unobserved_variance)
    inputs = _Inputs(velocity_topic, depth_topic,
                     _TRUE_POSE_TOPIC if _TRUE_POSE_TOPIC in topics else None, skip_corrupt,
                     handlers)
    try:
        fed = _feed(inputs.records(bag.messages(topics), progress), mapper, sink)
        fed.events.extend(inputs.notes)
        if fed.updates == 0:
            st = mapper.stats()
            rej = {f'{s}.{r}': n for s, rs in st.rejected.items() for r, n in rs.items() if n}
            drops = {f'{s}.{r}': n for s, rs in st.sync_drops.items() for r, n in rs.items()
                     if n}
            if vehicle is not None:
                rej.update({f'{s}.{r}': n for s, rs in vehicle.rejected.items()
                            for r, n in rs.items() if n})
                drops.update({f'vertical.{s}.{r}': n for s, rs in vehicle.drops().items()
                              for r, n in rs.items() if n})
                velocity_topic, depth_topic = (
                    next(t for t, h in handlers.items() if h.stream == k) for k in (0, 1))
            msg = (f'bag {bag_path}: no velocity/depth pair could be formed from '
                   f'{st.received["velocity"]} {velocity_topic} and {st.received["depth"]} '
                   f'{depth_topic} messages (rejected: {rej or "none"}; unpaired: '
                   f'{drops or "none"})')
            raise OfflineError(msg)
        path_stamps, path_positions = mapper.path()
        last = int(path_stamps[-1])
        grid = mapper.seabed_grid(out_settings.map_resolution, out_settings.map_margin,
                                  out_settings.map_max_points)
        assert grid is not None   # there was an update, so the path is not empty
        refined: RefineResult | None = None
        refine_note = ''
        if refine:
            try:
                refined = mapper.refine()
            except RefineUnavailable as exc:
                refine_note = str(exc)
            except WienerMappingError as exc:
                refine_note = f'refinement failed: {_oneline(exc)}'
        # what the node publishes last: its cumulative path and map, and a refinement's result
        sink.path(path_stamps, path_positions)
        sink.map(last, grid)
        if refined is not None:
            sink.refined(last, refined)
            sink.refined_poses(last, refined)
        writer.close()
        state = mapper.state
        basis = config.basis
        # the local model has no frequencies (bumps; docs/real_seabed.md §4): no θ to compare
        frequencies = getattr(basis, 'frequencies', None)
        comparable = (fed.true_theta is not None and frequencies is not None
                      and fed.true_theta.shape == (basis.size,) and (
                          fed.true_frequencies is None
                          or (fed.true_frequencies.shape == frequencies.shape
                              and bool(np.allclose(fed.true_frequencies, frequencies)))))
        err = (float(theta_error(fed.true_theta, state.theta)) if comparable
               and fed.true_theta is not None else None)
        title = (f'{bag_path.name}: {fed.updates} updates'
                 + (f', theta error {err:.3g} m^2' if err is not None else '')
                 + ('' if out_settings.vertical_datum is None
                    else f', depth below {out_settings.vertical_datum}'))
        history = (f'{datetime.now(timezone.utc).isoformat(timespec="seconds")}: '
                   f'wiener_mapping {__version__} offline map of {bag_path}')
        try:
            origin = out_settings.map_origin
            datum = out_settings.vertical_datum
            write_netcdf(tmp / 'map.nc', grid, frame=frame,
                         title=f'Seabed map from {bag_path.name}', history=history,
                         theta=state.theta, frequencies=frequencies,
                         origin=None if origin is None else MapOrigin(*origin), datum=datum,
                         model=basis.describe() if frequencies is None else None)
            if refined is not None:
                # map_resolution 0: the online map's spacing from the model
                refined_grid = seabed_grid(basis, refined.states, refined.theta,
                                           refined.theta_cov,
                                           out_settings.map_resolution
                                           or mapper.auto_resolution(),
                                           out_settings.map_margin, out_settings.map_max_points)
                write_netcdf(tmp / 'map_refined.nc', refined_grid, frame=frame,
                             title=f'Refined seabed map from {bag_path.name} '
                                   f'({refined.method} refinement of {refined.samples} pairs)',
                             history=history, theta=refined.theta,
                             frequencies=frequencies,
                             source=f'wiener_mapping {__version__}: {refined.method} refinement '
                                    '(docs/refinement.md) of the online estimate',
                             origin=None if origin is None else MapOrigin(*origin), datum=datum,
                             model=basis.describe() if frequencies is None else None)
        except OSError as exc:
            msg = f'cannot write the map files in {tmp}: {_oneline(exc)}'
            raise OfflineError(msg) from None
        geotiff = _write_geotiff(tmp / 'map.tif', grid, origin, datum)
        track = sink.track()
        gt: dict[str, Any] = {}
        theta_err = refined_err = position_err = true_xy = None
        if comparable and fed.true_theta is not None:
            theta_err = theta_error(fed.true_theta, track.theta)
            if refined is not None:
                refined_err = float(theta_error(fed.true_theta, refined.theta))
        true_track = inputs.truth()
        if true_track is not None:
            true_xy = true_track[1]
            position_err = position_errors(track, *true_track, basis)
            errors = track_errors(track.stamps, track.position, *true_track, model=basis)
            gt['final_position_error_m'] = errors.final()
            gt['final_position_error_wrapped_m'] = errors.final(wrapped=True)
            gt['position_rmse_m'] = errors.rmse()
            gt['position_rmse_wrapped_m'] = errors.rmse(wrapped=True)
        depth_err = None
        if inputs.seabed_nodes is not None:
            try:
                depth_err = grid.depth - truth_depth(inputs.seabed_nodes,
                                                     np.stack([grid.x, grid.y], axis=1))
            except ValueError as exc:
                fed.events.append(f'ignored {_TRUE_SEABED_TOPIC}: {_oneline(exc)}')
        if depth_err is not None:
            seen = np.ones(depth_err.shape, dtype=bool) if grid.observed is None else \
                grid.observed
            gt['map_rmse_m'] = float(np.sqrt(np.mean(depth_err[seen] ** 2))) if seen.any() \
                else math.nan
            gt['map_rmse_all_m'] = float(np.sqrt(np.mean(depth_err ** 2)))
        try:
            write_report(tmp / 'report.png', grid, track, title=title, true_track=true_xy,
                         theta_err=theta_err, position_err=position_err,
                         refined_err=refined_err, depth_err=depth_err)
            report = 'report.png'
        except ImportError:
            report = 'skipped: matplotlib is not installed'
    except OSError as exc:
        msg = f'cannot write the products in {tmp}: {_oneline(exc)}'
        raise OfflineError(msg) from None
    finally:
        try:
            writer.close()
        except BagError:
            pass
    result = {'estimates': dict(sink.counts), 'ground_truth': gt}
    summary = _summary(bag, bag_path, mapper, fed, result, refined, refine, refine_note,
                       velocity_topic, depth_topic, config, out_settings, params_file)
    summary['corrupt_skipped'] = dict(inputs.corrupt)
    summary['unreadable'] = dict(fed.unreadable)
    if vehicle is not None and node is not None:
        summary['vehicle'] = {
            'received': dict(vehicle.received),
            'rejected': {f'{s}.{r}': n for s, rs in vehicle.rejected.items()
                         for r, n in rs.items()},
            'sync_drops': {f'vertical.{s}.{r}': n for s, rs in vehicle.drops().items()
                           for r, n in rs.items()}}
        summary['settings']['inputs'] = {p.parameter: p.topic for p in subs}
        summary['settings'].update(
            {k: _listify(v) for k, v in vars(node.vehicle).items()},
            velocity_message=node.velocity_message,
            vehicle_depth_message=node.vehicle_depth_message)
    if fed.true_theta is not None:
        gt = summary['ground_truth']
        gt['theta'] = fed.true_theta.tolist()
        gt['theta_error'] = err
        if not comparable:
            gt['note'] = ("the bag's ground-truth seabed uses other frequencies than the "
                          'configured basis, so theta errors are not comparable')
        elif refined is not None and fed.true_theta is not None:
            gt['theta_error_refined'] = float(theta_error(fed.true_theta, refined.theta))
        summary['theta_error'] = err
    summary['products'] = {'estimates': 'estimates/', 'summary': 'summary.json',
                           'map': 'map.nc', 'report': report, 'geotiff': geotiff}
    if refined is not None:
        summary['products']['map_refined'] = 'map_refined.nc'
    return summary



def _write_geotiff(path: Path, grid: SeabedGrid, origin: tuple[float, float] | None,
                   datum: str | None = None) -> str:
    """map.tif for GIS when the map is georeferenced and rasterio is installed; the product
    name or why it was skipped (docs/vehicle.md §4)."""
    if origin is None:
        return 'skipped: map_origin is not set'
    try:
        from wiener_mapping.io.geotiff import write_geotiff
        write_geotiff(path, grid, MapOrigin(*origin), datum=datum)
    except ImportError:
        return 'skipped: rasterio is not installed (pip install wiener_mapping[gis])'
    except OSError as exc:
        msg = f'cannot write {path}: {_oneline(exc)}'
        raise OfflineError(msg) from None
    return path.name

def _summary(bag: Any, bag_path: Path, mapper: OnlineMapper, fed: _Fed, result: dict[str, Any],
             refined: RefineResult | None, refine: bool, refine_note: str,
             velocity_topic: str, depth_topic: str, config: MapperConfig,
             out_settings: OutputSettings,
             params_file: str | PathLike[str] | None) -> dict[str, Any]:
    st = mapper.stats()
    state = mapper.state
    summary: dict[str, Any] = {
        'bag': str(bag_path),
        'samples': st.updates,
        'theta': state.theta.tolist(),
        'theta_covariance': state.theta_cov.tolist(),
        'final_pose': state.position.tolist(),
        'final_pose_covariance': state.position_cov.tolist(),
        'final_stamp_ns': st.last_stamp_ns['depth'],
        'rejected': {f'{s}.{r}': n for s, rs in st.rejected.items() for r, n in rs.items()},
        'sync_drops': {f'{s}.{r}': n for s, rs in st.sync_drops.items() for r, n in rs.items()},
        'received': dict(st.received),
        'accepted': st.accepted,
        'outliers': st.outliers,
        'numerical': st.numerical,
        'velocity_gaps': st.velocity_gaps,
        'resets': st.resets,
        'normalized_innovation_rms': st.innovation_rms,
        'events': fed.events[:100],
        'seconds': 0.0,
        'bag_info': {'messages': bag.message_count, 'duration_s': bag.duration_ns / 1e9,
                     'start_ns': bag.start_ns, 'end_ns': bag.end_ns,
                     'topics': {t: i.count for t, i in bag.topics.items()}},
        'estimates': result['estimates'],
        'settings': {
            'params_file': None if params_file is None else str(params_file),
            'velocity_topic': velocity_topic, 'depth_topic': depth_topic, 'refine': refine,
            **{k: _listify(v) for k, v in vars(out_settings).items()},
            **{name: _listify(getattr(config, name)) for name in MAPPER_PARAMETERS}},
    }
    if refine:
        if refined is None:
            summary['refined'] = {'error': refine_note}
        else:
            est = refined.estimate
            summary['refined'] = {
                'method': refined.method,
                'theta': refined.theta.tolist(), 'theta_covariance': refined.theta_cov.tolist(),
                'samples': refined.samples, 'iterations': est.iterations,
                'converged': est.converged, 'stop': getattr(est, 'stop', ''),
                'seconds': refined.seconds,
                'final_pose': refined.states[-1].tolist(),
                'final_pose_covariance': refined.states_cov[-1].tolist()}
    if fed.true_theta is not None or result['ground_truth']:
        summary['ground_truth'] = dict(result['ground_truth'])
    return summary


def run_map(bag: str | PathLike[str], out: str | PathLike[str], *,
            params_file: str | PathLike[str] | None = None, velocity_topic: str | None = None,
            depth_topic: str | None = None, refine: bool = False, overwrite: bool = False,
            progress: bool = True, skip_corrupt: bool = False) -> tuple[dict[str, Any], list[str]]:
    """``wiener-mapping map``: load the node's settings, then :func:`map_bag`.

    Topics given here override those of the parameters file.

    Returns:
        The summary and the parameter names in the file that were ignored.
    """
    settings, ignored = load_node_settings(params_file)
    settings = replace(settings, velocity_topic=velocity_topic or settings.velocity_topic,
                       depth_topic=depth_topic or settings.depth_topic)
    summary = map_bag(bag, out, config=settings.mapper,
                      velocity_topic=settings.velocity_topic,
                      depth_topic=settings.depth_topic, refine=refine,
                      progress=progress, overwrite=overwrite,
                      output=OutputSettings.from_node(settings), params_file=params_file,
                      skip_corrupt=skip_corrupt, node=settings)
    return summary, ignored


def find_bags(folder: str | PathLike[str]) -> list[Path]:
    """The bags directly inside ``folder``: rosbag2 folders (with ``metadata.yaml``) and loose
    ``.mcap`` files, sorted by name."""
    root = Path(folder)
    if not root.is_dir():
        msg = f'not a folder of bags: {root}'
        raise OfflineError(msg)
    return sorted(p for p in root.iterdir()
                  if (p.is_dir() and (p / 'metadata.yaml').is_file())
                  or (p.is_file() and p.suffix == '.mcap'))


@dataclass(frozen=True)
class FolderTask:
    """One bag of :func:`map_folder` (picklable, for worker processes and dask workers)."""

    bag: str
    out: str
    params_file: str | None
    refine: bool
    overwrite: bool


def map_one(task: FolderTask) -> dict[str, Any]:
    """:func:`run_map` of one bag without a progress bar; returns its summary."""
    summary, _ = run_map(task.bag, task.out, params_file=task.params_file, refine=task.refine,
                         overwrite=task.overwrite, progress=False)
    return summary


def map_folder(folder: str | PathLike[str], out: str | PathLike[str], *,
               params_file: str | PathLike[str] | None = None, refine: bool = False,
               overwrite: bool = False, workers: int | None = None,
               scheduler: str | None = None
               ) -> Iterator[tuple[Path, Path, dict[str, Any] | None, BaseException | None]]:
    """``wiener-mapping map-folder``: map every bag of ``folder`` into ``out/<bag name>``.

    The bags are independent tasks (:func:`wiener_mapping.tools.executor.run_tasks`): local
    worker processes by default, a dask.distributed cluster with ``scheduler``. Yields
    ``(bag, out_dir, summary, None)`` or ``(bag, out_dir, None, error)`` per bag as each
    finishes; one bad bag
    does not stop the others (and, like ``map``, leaves no output of its own).
    """
    from wiener_mapping.tools.executor import run_tasks
    bags = find_bags(folder)
    if not bags:
        msg = f'no bags in {folder} (expected rosbag2 folders or .mcap files)'
        raise OfflineError(msg)
    root = Path(out)
    tasks = [FolderTask(str(b), str(root / (b.stem if b.suffix == '.mcap' else b.name)),
                        None if params_file is None else str(params_file), refine, overwrite)
             for b in bags]
    for done in run_tasks(map_one, tasks, workers=workers, scheduler=scheduler):
        yield Path(done.task.bag), Path(done.task.out), done.result, done.error


def summary_text(summary: Mapping[str, Any], out: str | PathLike[str]) -> str:
    """A few lines for the terminal: updates, rejections, θ errors, products, time."""
    rejected = sum(summary['rejected'].values())
    lines = [f'{summary["bag"]}: {summary["samples"]} updates ({summary["accepted"]} accepted, '
             f'{summary["outliers"]} outliers, {rejected} messages rejected) in '
             f'{summary["seconds"]:.1f} s']
    gt = summary.get('ground_truth')
    if gt is not None and gt.get('theta_error') is not None:
        text = f'theta error |theta - theta_hat|^2 = {gt["theta_error"]:.3g} m^2'
        if gt.get('theta_error_refined') is not None:
            text += f' (refined: {gt["theta_error_refined"]:.3g} m^2)'
        if gt.get('final_position_error_wrapped_m') is not None:
            text += (f', final position error {gt["final_position_error_m"]:.2f} m '
                     f'({gt["final_position_error_wrapped_m"]:.2f} m modulo the lattice)')
        lines.append(text)
    refined = summary.get('refined')
    if refined is not None and 'error' in refined:
        lines.append(f'refine: {refined["error"]}')
    lines.append(f'wrote {out}: ' + ', '.join(summary['products'].values()))
    return '\n'.join(lines)




def survey_samples(bag_path: str | PathLike[str], velocity_topic: str = '/auv/velocity',
                   depth_topic: str = '/auv/sonar/depth'
                   ) -> tuple[list[VelocitySample], list[DepthSample]]:
    """The velocity and depth samples of a bag as the mapper would receive them (the same
    decoding as :func:`map_bag`), in log-time order.

    Raises:
        BagError: missing, unreadable or corrupted bag, or a missing topic.
    """
    inputs = _Inputs(velocity_topic, depth_topic, None)
    vel: list[VelocitySample] = []
    dep: list[DepthSample] = []
    with open_bag(Path(bag_path), require={velocity_topic: VELOCITY_TYPE,
                                           depth_topic: DEPTH_TYPE}) as bag:
        for kind, value in inputs.records(bag.messages([velocity_topic, depth_topic]),
                                          _Progress(0, False, '')):
            if kind == _VELOCITY:
                vel.append(value)
            elif kind == _DEPTH:
                dep.append(value)
    return vel, dep
