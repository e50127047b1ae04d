"""Offline mapping of a bag: the estimator node's pipeline run on recorded messages, no DDS.

:func:`map_bag` reads a rosbag2 bag (folder or ``.mcap``) in log-time order, decodes the
velocity (``geometry_msgs/TwistStamped``) and sonar (``sensor_msgs/Range``) messages with
:mod:`wiener_mapping.io.bags`, converts them with the node's own helpers
(:mod:`wiener_mapping.ros.conversions`) and feeds them to the same
:class:`~wiener_mapping.stream.mapper.OnlineMapper` the node runs. Fed the messages in the order a
replay delivers them, it computes what ``estimator_node`` computes from that replay (same
updates, same θ̂; ``test/test_offline_vs_node.py``).

Products, written into ``out_dir``::

    estimates/     rosbag2 MCAP bag with the node's output topics and types:
                   /estimator_node/pose, /theta, /theta_covariance at every update (log time
                   and header stamp = the depth stamp), /basis once before the first update,
                   /path and /map once after the last one, and /refined/{theta,
                   theta_covariance,path} with refine=True. Messages are built by the node's
                   conversion helpers and serialized by rclpy (no rclpy.init, no DDS); the
                   three per-update ones by the helpers' rosbags twins (``bag_*``: the same
                   messages) and serialized by rosbags, which costs a third as much.
    summary.json   samples, theta, theta_covariance, final_pose (+ covariance), rejected
                   counts, seconds, the settings used; "refined" with refine=True; ground-truth
                   errors when the bag carries /auv/ground_truth/theta (and .../pose).
    map.nc         the seabed estimate on the ~/map grid: depth and its 1-sigma standard error
                   from Sigma_theta; CF-1.8, NetCDF3 classic (scipy.io.netcdf_file).
    report.png     map, uncertainty and track (with ground truth: true track, theta error and
                   position error over time).

``/path`` and ``/map`` are written once, at the end, rather than at the node's wall-clock
rates: each is cumulative, so the last one holds everything, and re-writing the whole path every
second of bag time would make the bag grow quadratically with its length.

Output discipline: everything is written into a temporary directory next to ``out_dir`` and
renamed into place at the end, so an error (bad bag, corrupted data, disk full, Ctrl-C) never
leaves an ``out_dir`` that looks complete. An existing non-empty ``out_dir`` is refused unless
``overwrite`` is set, and even then only if it holds a previous ``summary.json`` (so a typo in
``--out`` cannot replace an unrelated directory).

Throughput: on long bags (:data:`PARALLEL_MIN_DEPTH_MESSAGES`) the work is shared with a
second, spawned process, which writes ``estimates/`` and ``report.png``, reads the ground-truth
track, and decodes the input: the mapping process reads the bag itself only until that process
is up (about half a second), then receives the decoded input in chunks and only estimates; its
updates go the other way in batches. Both ways give the same products.

Parameters: :func:`load_node_settings` reads the node's ``--params-file`` YAML
(``config/estimator.yaml``) with the node's parameter names, defaults, types and ranges
(:mod:`wiener_mapping.ros.params`), so one file configures both.

This module needs the ROS 2 message packages (rclpy's Python message classes and
``rclpy.serialization``) but never initializes rclpy.
"""

from __future__ import annotations

import json
import math
import os
import re
import shutil
import sys
import tempfile
import time
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np
from rclpy.serialization import serialize_message

from wiener_mapping import __version__
from wiener_mapping.io.bags import BagError, BagWriter, deserialize, make_qos, open_bag
from wiener_mapping.models.fourier import FourierBasis
from wiener_mapping.errors import ValidationError, WienerMappingError
from wiener_mapping.metrics import theta_error, wrap_to_lattice
from wiener_mapping.stream.mapper import (EstimateUpdate, MapperConfig, OnlineMapper, RefineResult,
                                     RefineUnavailable, SeabedGrid)
from wiener_mapping.io import messages as _messages
from wiener_mapping.io.bags import message_types as _bag_types
from wiener_mapping.ros import conversions as conv
from wiener_mapping.ros.estimator_node import NODE_NAME
from wiener_mapping.ros.params import (MAPPER_PARAMETERS, NODE_PARAMETERS, PARAMETERS,
                                       NodeSettings, ParamSpec)

if TYPE_CHECKING:
    from os import PathLike

__all__ = [
    'GROUND_TRUTH_TOPICS', 'OfflineError', 'OutputSettings', 'load_node_settings', 'map_bag',
    'run_map', 'summary_text',
]

VELOCITY_TYPE: Final = 'geometry_msgs/msg/TwistStamped'
DEPTH_TYPE: Final = 'sensor_msgs/msg/Range'
ARRAY_TYPE: Final = 'std_msgs/msg/Float64MultiArray'
POSE_TYPE: Final = 'geometry_msgs/msg/PoseStamped'
POSE_COV_TYPE: Final = 'geometry_msgs/msg/PoseWithCovarianceStamped'

#: Ground-truth topics of ``sim_node`` that the products use when a bag has them.
GROUND_TRUTH_TOPICS: Final[dict[str, str]] = {
    '/auv/ground_truth/theta': ARRAY_TYPE,
    '/auv/ground_truth/frequencies': ARRAY_TYPE,
    '/auv/ground_truth/pose': POSE_TYPE,
}

#: Output topics, named as the node (``~`` = ``/estimator_node``) publishes them.
NODE: Final = '/' + NODE_NAME
TOPIC_POSE: Final = f'{NODE}/pose'
TOPIC_THETA: Final = f'{NODE}/theta'
TOPIC_THETA_COV: Final = f'{NODE}/theta_covariance'
TOPIC_PATH: Final = f'{NODE}/path'
TOPIC_MAP: Final = f'{NODE}/map'
TOPIC_BASIS: Final = f'{NODE}/basis'
TOPIC_REFINED_THETA: Final = f'{NODE}/refined/theta'
TOPIC_REFINED_THETA_COV: Final = f'{NODE}/refined/theta_covariance'
TOPIC_REFINED_PATH: Final = f'{NODE}/refined/path'

#: The node's offered QoS: reliable keep-last 10 for the streams, latched (reliable +
#: transient-local, depth 1) for map, basis and the refined outputs.
_STREAM_QOS = make_qos('reliable', 'volatile', 'keep_last', depth=10)
_LATCHED_QOS = make_qos('reliable', 'transient_local', 'keep_last', depth=1)
OUTPUT_TOPICS: Final[dict[str, bool]] = {
    TOPIC_BASIS: True, TOPIC_POSE: False, TOPIC_THETA: False, TOPIC_THETA_COV: False,
    TOPIC_PATH: False, TOPIC_MAP: True, TOPIC_REFINED_THETA: True,
    TOPIC_REFINED_THETA_COV: True, TOPIC_REFINED_PATH: True,
}
"""``{topic: latched}`` of everything ``estimates/`` may hold. The message type of each topic
is that of the message the node's helper builds (``pkg/msg/Name`` of its class)."""

#: Messages handled between two progress-bar refreshes (keeps the bar's cost negligible).
_PROGRESS_CHUNK = 4096

#: Updates per batch handed to the products writer (about 0.6 MB with K = 11). Fewer, larger
#: batches wake the products process less often; its reading thread takes the interpreter lock
#: in between.
_BATCH = 512

#: Socket buffer size asked for between the two processes (the kernel may give less): a batch
#: then fits, and sending it does not wait for the products process to read.
_SOCKET_BUFFER = 4 << 20

#: Input records per message from the products process to the mapping process (about 100 kB).
_INPUT_CHUNK = 2048

#: The mapping process checks every this many input messages whether the products process is
#: up (and can take over reading the bag).
_POLL_EVERY = 256

#: Tests set this to hand the reading over after exactly this many input messages.
_HANDOVER_AFTER: int | None = None

#: Seconds the products process tries to report its own failure before it gives up and exits.
_ERROR_SEND_TIMEOUT = 5.0

#: From this many depth messages on, the products are written by a second process: a spawned
#: interpreter costs about a second to start, which only pays off on long bags.
PARALLEL_MIN_DEPTH_MESSAGES = 10_000

#: At most this many points per line in report.png (a plot cannot show more anyway).
_PLOT_POINTS = 20_000


class OfflineError(WienerMappingError):
    """Offline mapping cannot run or finish (the message is one line naming the problem)."""


def _oneline(exc: BaseException) -> str:
    return ' '.join(str(exc).split()) or type(exc).__name__


# ------------------------------------------------------------------------------ parameters

_TYPE_NAMES = {bool: 'a boolean (true/false)', int: 'an integer',
               float: 'a floating-point number (write 2.0, not 2)', str: 'a string',
               list: 'a list of floating-point numbers (write [1.0, 2.0])'}
# Doubles that rcl's YAML parser reads but PyYAML (YAML 1.1) leaves as strings: an exponent
# without a decimal point (1e-4), and inf/nan without the leading dot.
_FLOAT_TEXT = re.compile(r'^[-+]?(\d+\.?\d*|\.\d+)[eE][-+]?\d+$|^[-+]?\.?(inf|nan)$',
                         re.IGNORECASE)


def _as_float(value: object) -> float | None:
    """A YAML double as rcl reads it (PyYAML leaves ``1e-4``, without a dot, as a string)."""
    if isinstance(value, float):
        return value
    if isinstance(value, str) and _FLOAT_TEXT.match(value.strip()):
        return float(value.strip().lower().replace('.inf', 'inf').replace('.nan', 'nan'))
    return None


def _check_value(name: str, spec: ParamSpec, value: object, source: str) -> object:
    """Type, range and choice checks of one parameter value, as the node's declaration does."""
    kind: type = list if spec.default is None else type(spec.default)
    got = f'got {value!r}'
    bad = ValidationError(f'{source}: {name}: expected {_TYPE_NAMES[kind]}, {got}')
    if kind is float:
        x = _as_float(value)
        if x is None:
            raise bad
        value = x
    elif kind is list:
        if not isinstance(value, list):
            raise bad
        items = [_as_float(v) for v in value]
        if any(v is None for v in items):
            raise bad
        value = items
    elif kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise bad
    elif kind is bool:
        if not isinstance(value, bool):
            raise bad
    elif not isinstance(value, str):
        raise bad
    if (spec.low is not None and spec.high is not None and isinstance(value, (int, float))
            and not isinstance(value, bool) and not spec.low <= value <= spec.high):
        unit = f' {spec.unit}' if spec.unit else ''
        msg = (f'{source}: {name}: {value!r} is outside [{spec.low:g}, {spec.high:g}]{unit} '
               f'({spec.description})')
        raise ValidationError(msg)
    if spec.choices and value not in spec.choices:
        msg = f'{source}: {name}: expected one of {", ".join(spec.choices)}, got {value!r}'
        raise ValidationError(msg)
    return value


def _node_pattern(key: str) -> re.Pattern[str]:
    """The node names a parameter-file block applies to (rcl's ``/**`` and ``*`` wildcards)."""
    name = key if key.startswith('/') else '/' + key
    out = ''
    for part in name.split('/')[1:]:
        if part == '**':
            out += r'(/[^/]+)*'
        else:
            out += '/' + re.escape(part).replace(r'\*', '[^/]*')
    return re.compile(f'^{out}$')


def _flatten(prefix: str, data: Mapping[str, Any], out: dict[str, Any]) -> None:
    for key, value in data.items():
        name = f'{prefix}{key}'
        if isinstance(value, Mapping):
            _flatten(name + '.', value, out)
        else:
            out[name] = value


def load_node_settings(params_file: str | PathLike[str] | None = None,
                       node_name: str = NODE_NAME) -> tuple[NodeSettings, list[str]]:
    """The estimator node's settings: its defaults, overridden by a ``--params-file`` YAML.

    The blocks that apply are those whose key matches ``/<node_name>`` (``estimator_node:``,
    ``/**:``, ``/**/estimator_node:``, ...), in file order, later ones winning, as rclpy
    applies them. Values are checked like the node's parameter declarations: strict types
    (``2`` is not a double), ranges and choices.

    Args:
        params_file: the YAML file; None gives the node's defaults.
        node_name: node name whose blocks apply.

    Returns:
        The validated settings and the names in the file that are not estimator parameters
        (e.g. ``use_sim_time``), which the node would ignore too.

    Raises:
        ValidationError: unreadable file, no block for the node, or an invalid value (one
            line naming the file and the parameter).
    """
    values: dict[str, Any] = {name: spec.default for name, spec in PARAMETERS.items()}
    ignored: list[str] = []
    if params_file is not None:
        import yaml

        path = Path(params_file)
        source = f'params file {path}'
        try:
            data = yaml.safe_load(path.read_text())
        except FileNotFoundError:
            msg = f'{source}: not found'
            raise ValidationError(msg) from None
        except (OSError, UnicodeDecodeError) as exc:
            msg = f'{source}: cannot read it ({_oneline(exc)})'
            raise ValidationError(msg) from None
        except yaml.YAMLError as exc:
            msg = f'{source}: not valid YAML ({_oneline(exc)})'
            raise ValidationError(msg) from None
        if not isinstance(data, Mapping):
            msg = f'{source}: expected a mapping of node names to "ros__parameters" blocks'
            raise ValidationError(msg)
        fqn = '/' + node_name
        matched = False
        for key, block in data.items():
            if not _node_pattern(str(key)).match(fqn):
                continue
            params = block.get('ros__parameters') if isinstance(block, Mapping) else None
            if not isinstance(params, Mapping):
                msg = f'{source}: block {key!r} has no "ros__parameters" mapping'
                raise ValidationError(msg)
            matched = True
            flat: dict[str, Any] = {}
            _flatten('', params, flat)
            for name, value in flat.items():
                spec = PARAMETERS.get(name)
                if spec is None:
                    if name not in ignored:
                        ignored.append(name)
                    continue
                if spec.default is None and value == []:
                    values[name] = None       # an empty list: "unset", as the node reads it
                    continue
                values[name] = _check_value(name, spec, value, source)
        if not matched:
            keys = ', '.join(repr(str(k)) for k in data) or 'none'
            msg = (f'{source}: no parameters for {node_name} (blocks: {keys}); expected a '
                   f'"{node_name}:" or "/**:" block')
            raise ValidationError(msg)
    try:
        mapper = MapperConfig(**{k: values[k] for k in MAPPER_PARAMETERS})
    except ValidationError as exc:
        if params_file is None:
            raise
        msg = f'params file {params_file}: {exc}'
        raise ValidationError(msg) from None
    settings = NodeSettings(mapper=mapper, **{k: values[k] for k in NODE_PARAMETERS})
    return settings, ignored


@dataclass(frozen=True)
class OutputSettings:
    """Node-level settings the products use (names and defaults of the node's parameters).

    Attributes:
        map_frame: frame of every output.
        map_resolution: grid spacing of ~/map and map.nc, metres.
        map_margin: border around the surveyed area, metres.
        map_max_points: cap on grid points (the grid is coarsened to stay below it).
        unobserved_variance: pose variance of z, roll, pitch, yaw (m², rad²).
    """

    map_frame: str = NODE_PARAMETERS['map_frame'].default
    map_resolution: float = NODE_PARAMETERS['map_resolution'].default
    map_margin: float = NODE_PARAMETERS['map_margin'].default
    map_max_points: int = NODE_PARAMETERS['map_max_points'].default
    unobserved_variance: float = NODE_PARAMETERS['unobserved_variance'].default

    @classmethod
    def from_node(cls, settings: NodeSettings) -> OutputSettings:
        """The output part of the node's settings."""
        return cls(settings.map_frame, settings.map_resolution, settings.map_margin,
                   settings.map_max_points, settings.unobserved_variance)


# ------------------------------------------------------------------------------ output dir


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


# ------------------------------------------------------------------------------ products


@dataclass(frozen=True)
class _Track:
    """Per-update history for the report and the ground-truth errors.

    Attributes:
        stamps: ``(n,)`` depth stamps (ns).
        theta: ``(n, K)`` θ̂ after each update (m).
        position: ``(n, 2)`` position estimates (m).
        theta_var: ``(n,)`` ``tr Σθ`` (m²).
        position_var: ``(n,)`` ``tr P`` (m²).
    """

    stamps: np.ndarray
    theta: np.ndarray
    position: np.ndarray
    theta_var: np.ndarray
    position_var: np.ndarray


class _Batch:
    """Updates packed into arrays: what crosses to the products writer, in one piece."""

    def __init__(self, size: int = _BATCH) -> None:
        self._size = size
        self._stamps: list[int] = []
        self._rows: tuple[list[np.ndarray], ...] = ([], [], [], [])

    @property
    def n(self) -> int:
        return len(self._stamps)

    def add(self, u: EstimateUpdate) -> bool:
        """Append one update (its arrays are copies already); True when the batch is full."""
        self._stamps.append(u.stamp_ns)
        theta, theta_cov, position, position_cov = self._rows
        theta.append(u.theta)
        theta_cov.append(u.theta_cov)
        position.append(u.position)
        position_cov.append(u.position_cov)
        return len(self._stamps) == self._size

    def arrays(self) -> tuple[np.ndarray, ...]:
        """``(stamps (n,), theta (n, K), theta_cov (n, K, K), position (n, 2), position_cov
        (n, 2, 2))``."""
        return (np.array(self._stamps, dtype=np.int64), *(np.array(r) for r in self._rows))


@dataclass(frozen=True)
class _ProductSpec:
    """What the products writer needs before the first update (picklable).

    Attributes:
        tmp: the temporary output directory.
        bag: the input bag.
        pose_topic: ground-truth pose topic to read (None: the bag has none).
        frame: frame of every output.
        unobserved_variance: pose variance of the unestimated variables.
        frequencies: ``(K, 2)`` basis frequencies (rad/m).
        velocity_topic, depth_topic: the input topics.
        input_topics: every topic the mapper is fed (the two above and ground-truth θ).
    """

    tmp: str
    bag: str
    pose_topic: str | None
    frame: str
    unobserved_variance: float
    frequencies: np.ndarray
    velocity_topic: str
    depth_topic: str
    input_topics: tuple[str, ...]


@dataclass(frozen=True)
class _Final:
    """End-of-bag results the products need (picklable)."""

    stamp_ns: int
    path_stamps: np.ndarray
    path_positions: np.ndarray
    grid: SeabedGrid
    refined: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None
    true_theta: np.ndarray | None
    title: str


#: Kinds of input record (the first item of each, see :class:`_Inputs`).
_VELOCITY, _DEPTH, _TRUE_THETA, _TRUE_FREQUENCIES = range(4)


class _Inputs:
    """The bag's input messages as ``(kind, fields)`` records for :func:`_feed`.

    Decoded with bagio and converted by the node's helpers, which accept rosbags messages (same
    field names): the mapper sees the values the node sees (float32 fields included). Records
    are plain tuples, so that they cross from the products process cheaply.
    """

    def __init__(self, velocity_topic: str, depth_topic: str) -> None:
        self._velocity_topic = velocity_topic
        self._depth_topic = depth_topic

    def record(self, m: Any) -> tuple[int, Any]:
        """The record of a :class:`~wiener_mapping.io.bags.RawMessage` of an input topic."""
        msg = deserialize(m.raw, m.msgtype)
        topic = m.topic
        if topic == self._velocity_topic:
            return _VELOCITY, _messages.velocity_sample(msg)
        if topic == self._depth_topic:
            return _DEPTH, _messages.depth_sample(msg)
        if topic == '/auv/ground_truth/theta':
            return _TRUE_THETA, conv.multiarray_to_numpy(msg).ravel()
        return _TRUE_FREQUENCIES, conv.multiarray_to_numpy(msg).reshape(-1, 2)


class _Products:
    """Writes estimates/ and report.png, and reads the ground-truth track for them.

    Runs in the mapping process (short bags) or alone in a second process (long bags, see
    :class:`_ProductsProcess`): building and serializing three messages per update costs about
    as much as the update itself, so on two cores the products keep pace with the mapper.
    """

    def __init__(self, spec: _ProductSpec) -> None:
        self.spec = spec
        self._frame = spec.frame
        self._unobserved = spec.unobserved_variance
        self._writer = BagWriter(Path(spec.tmp) / 'estimates')
        self._writer.open()
        self._added: set[str] = set()
        self.counts: dict[str, int] = {}
        self._parts: list[tuple[np.ndarray, ...]] = []
        self._truth_stamps: list[int] = []
        self._truth_xy: list[tuple[float, float]] = []
        self._bag_read = False

    # -- estimates/ -----------------------------------------------------------------------

    def _topic(self, topic: str, msgtype: str) -> None:
        if topic not in self._added:
            qos = _LATCHED_QOS if OUTPUT_TOPICS[topic] else _STREAM_QOS
            self._writer.add_topic(topic, msgtype, qos=qos)
            self._added.add(topic)
            self.counts[topic] = 0

    def _write(self, topic: str, stamp_ns: int, msg: Any) -> None:
        """One rclpy message, built by the node's helper, serialized by rclpy."""
        cls = type(msg)
        self._topic(topic, f'{cls.__module__.split(".")[0]}/msg/{cls.__name__}')
        self._writer.write_raw(topic, stamp_ns, serialize_message(msg))
        self.counts[topic] += 1

    def basis(self, stamp_ns: int, frequencies: np.ndarray) -> None:
        """``~/basis``, which the node latches at startup, i.e. before its first update."""
        self._write(TOPIC_BASIS, stamp_ns, _messages.multiarray(conv.RCLPY, frequencies, ('term', 'axis')))

    def updates(self, batch: tuple[np.ndarray, ...]) -> None:
        """What the node publishes for each update (``EstimatorNode._emit``).

        The messages are the node's, built as rosbags dataclasses by the helpers' ``bag_``
        twins and serialized by rosbags: a third of the cost of rclpy messages.
        """
        stamps, theta, theta_cov, position, position_cov = batch
        for topic, msgtype in ((TOPIC_POSE, POSE_COV_TYPE), (TOPIC_THETA, ARRAY_TYPE),
                               (TOPIC_THETA_COV, ARRAY_TYPE)):
            self._topic(topic, msgtype)
        frame, unobserved, write = self._frame, self._unobserved, self._writer.write
        bt = _bag_types()

        def pose(*args: Any) -> Any:
            return _messages.pose_with_covariance(bt, *args)

        def array(*args: Any) -> Any:
            return _messages.multiarray(bt, *args)
        for stamp, th, cov, pos, pos_cov in zip(stamps.tolist(), theta, theta_cov, position,
                                                position_cov):
            write(TOPIC_POSE, stamp, pose(stamp, frame, pos, pos_cov, unobserved))
            write(TOPIC_THETA, stamp, array(th, ('coefficient',)))
            write(TOPIC_THETA_COV, stamp, array(cov, ('row', 'col')))
        n = len(stamps)
        for topic in (TOPIC_POSE, TOPIC_THETA, TOPIC_THETA_COV):
            self.counts[topic] += n
        self._parts.append((stamps, theta, position, np.trace(theta_cov, axis1=1, axis2=2),
                            position_cov[:, 0, 0] + position_cov[:, 1, 1]))

    # -- input and ground truth -------------------------------------------------------------

    def inputs(self, bag: Any, topics: list[str], decode: Any) -> Iterator[tuple[int, Any]]:
        """The input records for :func:`_feed`, decoded in this process."""
        return (decode(m) for m in bag.messages(topics))

    def read_bag(self, skip: int = 0, emit: Any = None) -> None:
        """Read the ground-truth track; with ``emit``, also the input records.

        Input records after the first ``skip`` input messages go to ``emit`` in chunks,
        ``('input', records)``, then ``('input_end', None)``. One pass over the bag in log-time
        order, so the records come in the order the mapping process reads them.
        """
        spec = self.spec
        topics = [*(spec.input_topics if emit is not None else ()),
                  *((spec.pose_topic,) if spec.pose_topic is not None else ())]
        if topics:
            decode = _Inputs(spec.velocity_topic, spec.depth_topic).record
            chunk: list[tuple[int, Any]] = []
            seen = 0
            with open_bag(spec.bag) as bag:
                for m in bag.messages(topics):
                    if m.topic == spec.pose_topic:
                        msg = deserialize(m.raw, m.msgtype)
                        p = msg.pose.position
                        self._truth_stamps.append(conv.stamp_to_ns(msg.header.stamp))
                        self._truth_xy.append((float(p.x), float(p.y)))
                        continue
                    seen += 1
                    if seen > skip:
                        chunk.append(decode(m))
                        if len(chunk) == _INPUT_CHUNK:
                            emit(('input', chunk))
                            chunk = []
            if chunk:
                emit(('input', chunk))
        if emit is not None:
            emit(('input_end', None))
        self._bag_read = True

    # -- the end --------------------------------------------------------------------------

    def finish(self, final: _Final) -> dict[str, Any]:
        """Write the end-of-bag topics and report.png; return what the summary needs."""
        frame, stamp = self._frame, final.stamp_ns
        self._write(TOPIC_PATH, stamp, _messages.path_msg(conv.RCLPY, final.path_stamps, final.path_positions,
                                                     frame))
        grid = final.grid
        self._write(TOPIC_MAP, stamp, _messages.point_cloud(conv.RCLPY, stamp, frame, {
            'x': grid.x, 'y': grid.y, 'z': -grid.depth, 'depth_std': grid.depth_std}))
        if final.refined is not None:
            r_theta, r_cov, r_stamps, r_states = final.refined
            self._write(TOPIC_REFINED_THETA, stamp, _messages.multiarray(conv.RCLPY, r_theta, ('coefficient',)))
            self._write(TOPIC_REFINED_THETA_COV, stamp,
                        _messages.multiarray(conv.RCLPY, r_cov, ('row', 'col')))
            self._write(TOPIC_REFINED_PATH, stamp, _messages.path_msg(conv.RCLPY, r_stamps, r_states, frame))
        self._writer.close()
        if not self._bag_read:
            self.read_bag()
        cols = list(zip(*self._parts))
        track = _Track(*(np.concatenate(c) for c in cols))
        result: dict[str, Any] = {'estimates': dict(self.counts), 'ground_truth': {}}
        gt = result['ground_truth']
        theta_err = None
        refined_err = None
        if final.true_theta is not None:
            theta_err = theta_error(final.true_theta, track.theta)
            if final.refined is not None:
                refined_err = float(theta_error(final.true_theta, final.refined[0]))
        true_xy = None
        position_err = None
        if self._truth_stamps:
            ts = np.array(self._truth_stamps, dtype=np.int64)
            xy = np.array(self._truth_xy)
            order = np.argsort(ts, kind='stable')
            ts, true_xy = ts[order], xy[order]
            rel = (ts - ts[0]) / 1e9
            at = (track.stamps - ts[0]) / 1e9
            # the simulator's truth between ticks is the linear interpolation the sonar sees
            truth_at = np.stack([np.interp(at, rel, true_xy[:, 0]),
                                 np.interp(at, rel, true_xy[:, 1])], axis=1)
            err = track.position - truth_at
            wrapped = wrap_to_lattice(err, FourierBasis(self.spec.frequencies))
            position_err = np.stack([np.linalg.norm(err, axis=1),
                                     np.linalg.norm(wrapped, axis=1)], axis=1)
            gt['final_position_error_m'] = float(position_err[-1, 0])
            gt['final_position_error_wrapped_m'] = float(position_err[-1, 1])
            gt['position_rmse_m'] = float(np.sqrt(np.mean(position_err[:, 0] ** 2)))
            gt['position_rmse_wrapped_m'] = float(np.sqrt(np.mean(position_err[:, 1] ** 2)))
        try:
            write_report(Path(self.spec.tmp) / 'report.png', grid, track, title=final.title,
                         true_track=true_xy, theta_err=theta_err, position_err=position_err,
                         refined_err=refined_err)
            result['report'] = 'report.png'
        except ImportError:
            result['report'] = 'skipped: matplotlib is not installed'
        return result

    def close(self) -> None:
        """Release the files after an error (idempotent)."""
        try:
            self._writer.close()
        except BagError:
            pass


def _worker_message(exc: BaseException) -> tuple[str, tuple[str, str]]:
    kind = 'BagError' if isinstance(exc, BagError) else type(exc).__name__
    return 'error', (kind, _oneline(exc))


def _products_worker(fd: int) -> int:
    """The products process (``python -m wiener_mapping.ros.offline --products-worker FD``).

    Receives the :class:`_ProductSpec` on the socket ``fd`` and answers ``('ready', None)``.
    Then ``('read', k)`` makes a thread read the bag: the ground-truth track, and the input
    records after the first ``k`` input messages (those the mapping process read itself while
    this process started), sent in chunks. Meanwhile it receives the updates, then the
    :class:`_Final`, and replies ``('done', result)``; any failure is ``('error', (kind,
    message))``.
    """
    import threading
    from multiprocessing.connection import Connection

    conn = Connection(fd)
    lock = threading.Lock()

    def send(item: Any, timeout: float = -1) -> None:
        # Both threads send. A failure is reported with a timeout: the reading thread may be
        # blocked in a send that waits for the mapping process, which may wait for this one.
        if lock.acquire(timeout=timeout):
            try:
                conn.send(item)
            finally:
                lock.release()

    def read(skip: int) -> None:
        try:
            products.read_bag(skip, send)
        except (BrokenPipeError, ConnectionResetError):
            return      # the mapping process is gone: it cleans up
        except Exception as exc:  # noqa: BLE001 - reported to the mapping process as one line
            send(_worker_message(exc), _ERROR_SEND_TIMEOUT)
            return
        _import_report_modules()     # while updates arrive, so that it costs no wall time

    products: _Products | None = None
    reader: threading.Thread | None = None
    try:
        products = _Products(conn.recv())
        send(('ready', None))
        while True:
            kind, payload = conn.recv()
            if kind == 'updates':
                products.updates(payload)
            elif kind == 'read':
                reader = threading.Thread(target=read, args=(payload,), name='products-reader',
                                          daemon=True)
                reader.start()
            elif kind == 'basis':
                products.basis(*payload)
            elif kind == 'final':
                if reader is not None:
                    reader.join()
                send(('done', products.finish(payload)))
                return 0
    except (KeyboardInterrupt, EOFError, BrokenPipeError, ConnectionResetError):
        return 1    # interrupted, or the mapping process is gone: it cleans up
    except Exception as exc:  # noqa: BLE001 - reported to the mapping process as one line
        try:
            send(_worker_message(exc), _ERROR_SEND_TIMEOUT)
        except OSError:
            pass
        return 1
    finally:
        if products is not None:
            products.close()
        conn.close()


class _ProductsProcess:
    """:class:`_Products` in a second process, fed through a socket (same interface).

    The process is a fresh interpreter started with ``subprocess`` (not ``multiprocessing``,
    whose spawn re-runs the caller's main script) and connected by a socket pair. It also
    decodes the input: the mapping process reads the bag itself only until the products
    process is up (about half a second), then receives the rest as records, and only
    estimates. What the mapping process hands over before that is kept here and sent then, so
    that mapping never waits for the process to start (several megabytes of updates pile up
    meanwhile, more than a socket holds). This process has no second thread: one that waits
    for the interpreter lock is woken by every release of it, which numpy's BLAS calls make
    many times per update.
    """

    def __init__(self, spec: _ProductSpec) -> None:
        import socket
        import subprocess
        from multiprocessing.connection import Connection

        ours, theirs = socket.socketpair()
        ours.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, _SOCKET_BUFFER)
        try:
            self._proc = subprocess.Popen(
                [sys.executable, '-m', 'wiener_mapping.ros.offline', '--products-worker',
                 str(theirs.fileno())],
                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, pass_fds=[theirs.fileno()])
        finally:
            theirs.close()
        self._conn = Connection(ours.detach())
        self._write(spec)       # small: the socket holds it until the process reads it
        self._backlog: list[Any] | None = []     # None once the process is up

    @staticmethod
    def _error(payload: tuple[str, str]) -> WienerMappingError:
        """The mapping-side error for an ``('error', (kind, message))`` of the process."""
        kind, text = payload
        if kind == 'BagError':
            return BagError(text)
        return OfflineError(f'writing the products failed: {kind}: {text}')

    def _failure(self) -> WienerMappingError:
        try:    # the process's last word, behind what it sent before
            while self._conn.poll(5.0):
                kind, payload = self._conn.recv()
                if kind == 'error':
                    return self._error(payload)
        except (EOFError, OSError):
            pass
        try:
            code: int | None = self._proc.wait(5.0)
        except Exception:  # noqa: BLE001 - still running: say so
            code = None
        msg = f'the products writer process stopped unexpectedly (exit code {code})'
        return OfflineError(msg)

    def _write(self, item: Any) -> None:
        try:
            self._conn.send(item)
        except (BrokenPipeError, ConnectionResetError, EOFError):
            raise self._failure() from None

    def _send(self, item: Any) -> None:
        if self._backlog is None:
            self._write(item)
        else:
            self._backlog.append(item)

    def basis(self, stamp_ns: int, frequencies: np.ndarray) -> None:
        self._send(('basis', (stamp_ns, np.asarray(frequencies))))

    def updates(self, batch: tuple[np.ndarray, ...]) -> None:
        self._send(('updates', batch))

    def _recv(self) -> tuple[str, Any]:
        try:
            kind, payload = self._conn.recv()
        except (EOFError, OSError):
            raise self._failure() from None
        if kind == 'error':
            raise self._error(payload)
        return kind, payload

    def inputs(self, bag: Any, topics: list[str], decode: Any) -> Iterator[tuple[int, Any]]:
        """The input records for :func:`_feed`: decoded here until the process is up, then
        decoded there, from where this process stopped, and received in chunks."""
        done, limit = 0, _HANDOVER_AFTER
        if limit != 0:
            for m in bag.messages(topics):
                yield decode(m)
                done += 1
                if done == limit or (limit is None and not done % _POLL_EVERY
                                     and self._conn.poll()):    # it is up (or failed)
                    break
        self._write(('read', done))
        backlog, self._backlog = self._backlog or [], None
        for item in backlog:
            self._write(item)
        while True:     # ('ready', None) comes first, unless it failed to start
            kind, payload = self._recv()
            if kind == 'input':
                yield from payload
            elif kind == 'input_end':
                return

    def start_finish(self, final: _Final) -> None:
        """Send the end-of-bag results; the process then writes the rest (see :meth:`wait`)."""
        self._send(('final', final))

    def finish(self, final: _Final) -> dict[str, Any]:
        self.start_finish(final)
        return self.wait()

    def wait(self) -> dict[str, Any]:
        """The process's reply to :meth:`start_finish` (after it has written everything)."""
        kind, payload = self._recv()
        if kind != 'done':
            msg = f'the products writer process sent {kind!r} instead of its results'
            raise OfflineError(msg)
        return payload  # type: ignore[no-any-return]

    def close(self) -> None:
        """Stop the process if it still runs (after an error) and release the socket."""
        import subprocess

        self._conn.close()   # a running process sees EOF and ends
        try:
            self._proc.wait(10.0)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()


# ------------------------------------------------------------------------------ mapping
# ------------------------------------------------------------------------------ map.nc


def grid_axes(grid: SeabedGrid) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``(x (nx,), y (ny,), depth (ny, nx), depth_std (ny, nx))`` of a flattened grid."""
    n = grid.x.shape[0]
    nx = int(np.searchsorted(grid.y, grid.y[0], side='right'))   # rows run along x
    ny = n // nx
    return (grid.x[:nx].copy(), grid.y[::nx].copy(), grid.depth.reshape(ny, nx),
            grid.depth_std.reshape(ny, nx))


def write_netcdf(path: Path, grid: SeabedGrid, *, frame: str, title: str, history: str,
                 theta: np.ndarray, frequencies: np.ndarray) -> None:
    """The seabed estimate as a CF-1.8 NetCDF3 classic grid (readable by xarray and GMT).

    ``depth`` is ``h_θ̂(x)``, the depth of the seabed below the survey plane (``z = 0`` at the
    sonar) in metres, positive down. That is the height of the survey plane above the sea
    floor, hence the CF standard name ``height_above_sea_floor``; ``depth_std`` is its standard
    error (the CF modifier) from Σθ alone, i.e. at a known position.
    """
    from scipy.io import netcdf_file

    gx, gy, depth, std = grid_axes(grid)
    with netcdf_file(path, 'w', version=1) as nc:
        nc.Conventions = 'CF-1.8'
        nc.title = title
        nc.history = history
        nc.institution = 'wiener_mapping'
        nc.source = (f'wiener_mapping {__version__}: parallel point filter (OnlineMapper), '
                     'Fourier seabed h(x) = sum_n theta_n phi_n(x)')
        nc.references = 'Nonlinear Bayesian Estimation for the Wiener Model (MSc thesis)'
        nc.comment = (f'Planar coordinates in the {frame} frame (ENU, REP-103). depth is the '
                      'seabed below the survey plane (z = 0 at the sonar), positive down.')
        nc.frame_id = frame
        nc.grid_resolution_m = float(grid.resolution)
        nc.theta = np.asarray(theta, dtype='f8')
        nc.basis_frequencies = np.asarray(frequencies, dtype='f8').ravel()
        for name, values, direction in (('x', gx, 'easting'), ('y', gy, 'northing')):
            nc.createDimension(name, values.size)
            coord = nc.createVariable(name, 'f8', (name,))
            coord[:] = values
            coord.units = 'm'
            coord.axis = name.upper()
            coord.standard_name = f'projection_{name}_coordinate'
            coord.long_name = f'{direction} in the {frame} frame'
        vd = nc.createVariable('depth', 'f4', ('y', 'x'))
        vd[:] = depth.astype('f4')
        vd.units = 'm'
        vd.standard_name = 'height_above_sea_floor'
        vd.long_name = 'estimated seabed depth below the survey plane (positive down)'
        vd.ancillary_variables = 'depth_std'
        vd.actual_range = np.array([depth.min(), depth.max()], dtype='f4')
        vs = nc.createVariable('depth_std', 'f4', ('y', 'x'))
        vs[:] = std.astype('f4')
        vs.units = 'm'
        vs.standard_name = 'height_above_sea_floor standard_error'
        vs.long_name = '1-sigma uncertainty of depth from the parameter covariance'
        vs.actual_range = np.array([std.min(), std.max()], dtype='f4')


# ------------------------------------------------------------------------------ report.png


def _import_report_modules() -> None:
    """Import what :func:`write_report` needs (about 0.3 s) ahead of time, if it can.

    A failure is left to :func:`write_report`, which meets it again and reports it.
    """
    try:
        import matplotlib.backends.backend_agg  # noqa: F401, PLC0415
        import matplotlib.figure  # noqa: F401, PLC0415
    except Exception:  # noqa: BLE001, S110
        pass


def _decimate(n: int) -> slice:
    return slice(None, None, max(1, -(-n // _PLOT_POINTS)))


def write_report(path: Path, grid: SeabedGrid, track: _Track, *, title: str,
                 true_track: np.ndarray | None, theta_err: np.ndarray | None,
                 position_err: np.ndarray | None, refined_err: float | None) -> None:
    """report.png: map, uncertainty and track, plus error curves when ground truth exists.

    Raises:
        ImportError: matplotlib is not installed.
    """
    from matplotlib.figure import Figure

    gx, gy, depth, std = grid_axes(grid)
    n = track.stamps.shape[0]
    t = (track.stamps - track.stamps[0]) / 1e9
    sl = _decimate(n)
    xy = track.position[sl]
    fig = Figure(figsize=(13, 9.5), layout='constrained')
    fig.suptitle(title)
    axes = fig.subplots(2, 2)
    for ax, data, label, cmap in ((axes[0, 0], depth, 'depth below the survey plane (m)',
                                   'viridis_r'),
                                  (axes[0, 1], std, '1-sigma depth uncertainty (m)', 'magma')):
        mesh = ax.pcolormesh(gx, gy, data, shading='nearest', cmap=cmap)
        fig.colorbar(mesh, ax=ax, label=label)
        if true_track is not None:
            tt = true_track[_decimate(true_track.shape[0])]
            ax.plot(tt[:, 0], tt[:, 1], color='tab:red', lw=0.6, ls='--', label='true track')
        ax.plot(xy[:, 0], xy[:, 1], color='white', lw=0.6, alpha=0.8,
                label='estimated track')
        ax.set_xlabel('x / east (m)')
        ax.set_ylabel('y / north (m)')
        ax.set_aspect('equal')
        ax.legend(loc='upper right', fontsize=8, facecolor='0.85')
    ax = axes[1, 0]
    if theta_err is not None:
        ax.semilogy(t[sl], theta_err[sl], lw=0.8, label='online filter')
        if refined_err is not None:
            ax.axhline(refined_err, color='tab:green', ls='--', lw=1.0,
                       label=f'refined (last window): {refined_err:.3g}')
        ax.set_ylabel('theta error |theta - theta_hat|^2 (m^2)')
        ax.legend(fontsize=8)
    else:
        ax.semilogy(t[sl], track.theta_var[sl], lw=0.8)
        ax.set_ylabel('tr Sigma_theta (m^2)')
    ax.set_xlabel('time since the first update (s)')
    ax.grid(True, which='both', alpha=0.3)
    ax = axes[1, 1]
    if position_err is not None:
        ax.plot(t[sl], position_err[sl, 0], lw=1.2, label='|x - x_hat|')
        ax.plot(t[sl], position_err[sl, 1], lw=0.6, ls='--',
                label='modulo the seabed period lattice')
        ax.set_ylabel('position error (m)')
        ax.legend(fontsize=8)
    else:
        ax.plot(t[sl], np.sqrt(track.position_var[sl]), lw=0.8)
        ax.set_ylabel('position standard deviation sqrt(tr P) (m)')
    ax.set_xlabel('time since the first update (s)')
    ax.grid(True, alpha=0.3)
    fig.savefig(path, dpi=100)


# ------------------------------------------------------------------------------ mapping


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


def _feed(records: Iterable[tuple[int, Any]], mapper: OnlineMapper,
          products: _Products | _ProductsProcess, progress: _Progress) -> _Fed:
    """Feed the input records (log-time order) to the mapper; hand every update on."""
    fed = _Fed()
    batch = _Batch()
    shown = 0
    add_velocity, add_depth = mapper.add_velocity, mapper.add_depth
    for i, (kind, fields) in enumerate(records):
        if kind == _VELOCITY:
            updates = add_velocity(*fields)
        elif kind == _DEPTH:
            updates = add_depth(*fields)
        else:
            if kind == _TRUE_THETA:
                fed.true_theta = fields
            else:
                fed.true_frequencies = fields
            continue
        for u in updates:
            if fed.updates == 0:
                products.basis(u.stamp_ns, mapper.basis.frequencies)
            fed.updates += 1
            if batch.add(u):
                products.updates(batch.arrays())
                batch = _Batch()
        if i - shown >= _PROGRESS_CHUNK:
            progress.advance(i - shown)
            shown = i
            fed.events.extend(e.message for e in mapper.pop_events())
    if batch.n:
        products.updates(batch.arrays())
    fed.events.extend(e.message for e in mapper.pop_events())
    return fed


def map_bag(bag_path: str | PathLike[str], out_dir: str | PathLike[str], *,
            config: MapperConfig, velocity_topic: str = '/auv/velocity',
            depth_topic: str = '/auv/sonar/depth', refine: bool = False,
            progress: bool = True, overwrite: bool = False,
            output: OutputSettings | None = None,
            params_file: str | PathLike[str] | None = None,
            parallel: bool | None = None) -> dict[str, Any]:
    """Map a bag offline with the estimator node's pipeline; write the products into ``out_dir``.

    Args:
        bag_path: rosbag2 folder (``metadata.yaml`` + ``.mcap``) or a ``.mcap`` file.
        out_dir: output directory (created; see the module docstring for its contents).
        config: the estimator configuration (the node's estimator parameters).
        velocity_topic: ``geometry_msgs/msg/TwistStamped`` input topic.
        depth_topic: ``sensor_msgs/msg/Range`` input topic.
        refine: also run the batch dual estimator on the last ``refine_max_samples`` pairs
            (what ``~/refine`` does at the end of the bag) and write its products.
        progress: show a progress bar on stderr (only when it is a terminal).
        overwrite: replace an existing non-empty ``out_dir`` that holds earlier output.
        output: frame, grid and pose-covariance settings (default: the node's defaults).
        params_file: recorded in the summary as the origin of the settings.
        parallel: write estimates/ and report.png in a second process (None: when the bag has
            at least :data:`PARALLEL_MIN_DEPTH_MESSAGES` depth messages). The results are the
            same either way.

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
    if velocity_topic == depth_topic:
        msg = f'velocity_topic and depth_topic are the same topic {velocity_topic!r}'
        raise ValidationError(msg)
    out_settings = output or OutputSettings()
    bag_path = Path(bag_path)
    out = Path(out_dir).absolute()
    _check_out_dir(out, overwrite)
    bag = open_bag(bag_path, require={velocity_topic: VELOCITY_TYPE, depth_topic: DEPTH_TYPE})
    created: list[Path] = []
    tmp: Path | None = None
    try:
        # ground truth is optional: used when present with the type sim_node publishes
        truth = [t for t, ty in GROUND_TRUTH_TOPICS.items()
                 if t in bag.topics and bag.topics[t].msgtype == ty
                 and t not in (velocity_topic, depth_topic)]
        pose_topic = '/auv/ground_truth/pose' if '/auv/ground_truth/pose' in truth else None
        topics = [velocity_topic, depth_topic, *(t for t in truth if t != pose_topic)]
        if parallel is None:
            parallel = bag.topics[depth_topic].count >= PARALLEL_MIN_DEPTH_MESSAGES
        try:
            created = _make_parents(out)
            tmp = Path(tempfile.mkdtemp(prefix=f'.{out.name}.partial-', dir=out.parent))
        except OSError as exc:
            msg = f'cannot create the output directory {out}: {_oneline(exc)}'
            raise OfflineError(msg) from None
        spec = _ProductSpec(str(tmp), str(bag_path), pose_topic, out_settings.map_frame,
                            out_settings.unobserved_variance,
                            np.array(config.basis.frequencies), velocity_topic, depth_topic,
                            tuple(topics))
        progress_bar = _Progress(sum(bag.topics[t].count for t in topics), progress,
                                 bag_path.name)
        try:
            summary = _map_into(bag, bag_path, tmp, topics, velocity_topic, depth_topic,
                                config, out_settings, refine, spec, parallel, progress_bar,
                                params_file)
        finally:
            progress_bar.close()
        try:
            _check_out_dir(out, overwrite)   # again: something may have appeared meanwhile
            summary['seconds'] = time.perf_counter() - t_start
            summary = _json_safe(summary)
            (tmp / 'summary.json').write_text(json.dumps(summary, indent=2, allow_nan=False)
                                              + '\n')
            mode = 0o777 & ~_umask()
            os.chmod(tmp, mode)   # mkdtemp makes it private; the result is an ordinary dir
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


def _json_safe(value: Any) -> Any:
    """``value`` with non-finite floats as None (JSON has no NaN or infinity)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _map_into(bag: Any, bag_path: Path, tmp: Path, topics: list[str], velocity_topic: str,
              depth_topic: str, config: MapperConfig, out_settings: OutputSettings,
              refine: bool, spec: _ProductSpec, parallel: bool, progress: _Progress,
              params_file: str | PathLike[str] | None) -> dict[str, Any]:
    mapper = OnlineMapper(config)
    products: _Products | _ProductsProcess
    try:
        # started first, so that the second process imports while this one reads; where no
        # interpreter can be started, everything is written here
        try:
            products = _ProductsProcess(spec) if parallel else _Products(spec)
        except OSError:
            if not parallel:
                raise
            products = _Products(spec)
    except OSError as exc:
        msg = f'cannot write the estimates bag in {tmp}: {_oneline(exc)}'
        raise OfflineError(msg) from None
    try:
        decode = _Inputs(velocity_topic, depth_topic).record
        fed = _feed(products.inputs(bag, topics, decode), mapper, products, progress)
        if fed.updates == 0:
            st = mapper.stats()
            rej = {f'{s}.{r}': n for s, rs in st.rejected.items() for r, n in rs.items() if n}
            drops = {f'{s}.{r}': n for s, rs in st.sync_drops.items() for r, n in rs.items()
                     if n}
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
        state = mapper.state
        basis = config.basis
        comparable = fed.true_theta is not None and fed.true_theta.shape == (basis.size,) and (
            fed.true_frequencies is None
            or (fed.true_frequencies.shape == basis.frequencies.shape
                and bool(np.allclose(fed.true_frequencies, basis.frequencies))))
        err = (float(theta_error(fed.true_theta, state.theta)) if comparable
               and fed.true_theta is not None else None)
        title = (f'{bag_path.name}: {fed.updates} updates'
                 + (f', theta error {err:.3g} m^2' if err is not None else ''))
        final = _Final(last, path_stamps, path_positions, grid,
                       None if refined is None else (refined.dual.theta, refined.dual.theta_cov,
                                                     refined.stamps_ns, refined.dual.states),
                       fed.true_theta if comparable else None, title)
        if isinstance(products, _ProductsProcess):
            products.start_finish(final)   # the report is drawn while map.nc is written
            write_map = True
        else:
            write_map = False
            result = products.finish(final)
        history = (f'{datetime.now(timezone.utc).isoformat(timespec="seconds")}: '
                   f'wiener_mapping {__version__} offline map of {bag_path}')
        try:
            write_netcdf(tmp / 'map.nc', grid, frame=out_settings.map_frame,
                         title=f'Seabed map from {bag_path.name}', history=history,
                         theta=state.theta, frequencies=basis.frequencies)
        except OSError as exc:
            msg = f'cannot write {tmp / "map.nc"}: {_oneline(exc)}'
            raise OfflineError(msg) from None
        if write_map:
            assert isinstance(products, _ProductsProcess)
            result = products.wait()
    except OSError as exc:
        msg = f'cannot write the products in {tmp}: {_oneline(exc)}'
        raise OfflineError(msg) from None
    finally:
        products.close()
    summary = _summary(bag, bag_path, mapper, fed, result, refined, refine, refine_note,
                       velocity_topic, depth_topic, config, out_settings, params_file)
    if fed.true_theta is not None:
        gt = summary['ground_truth']
        gt['theta'] = fed.true_theta.tolist()
        gt['theta_error'] = err
        if not comparable:
            gt['note'] = ("the bag's ground-truth seabed uses other frequencies than the "
                          'configured basis, so theta errors are not comparable')
        elif refined is not None and fed.true_theta is not None:
            gt['theta_error_refined'] = float(theta_error(fed.true_theta, refined.dual.theta))
        summary['theta_error'] = err
    summary['products'] = {'estimates': 'estimates/', 'summary': 'summary.json',
                           'map': 'map.nc', 'report': result['report']}
    return summary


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
            dual = refined.dual
            summary['refined'] = {
                'theta': dual.theta.tolist(), 'theta_covariance': dual.theta_cov.tolist(),
                'samples': refined.samples, 'iterations': dual.iterations,
                'converged': dual.converged, 'seconds': refined.seconds,
                'final_pose': dual.states[-1].tolist(),
                'final_pose_covariance': dual.state_marginals()[-1].tolist()}
    if fed.true_theta is not None or result['ground_truth']:
        summary['ground_truth'] = dict(result['ground_truth'])
    return summary


# ------------------------------------------------------------------------------ command line


def run_map(bag: str | PathLike[str], out: str | PathLike[str], *,
            params_file: str | PathLike[str] | None = None, velocity_topic: str | None = None,
            depth_topic: str | None = None, refine: bool = False, overwrite: bool = False,
            progress: bool = True) -> tuple[dict[str, Any], list[str]]:
    """``wiener-mapping map``: load the node's settings, then :func:`map_bag`.

    Topics given here override those of the parameters file.

    Returns:
        The summary and the parameter names in the file that were ignored.
    """
    settings, ignored = load_node_settings(params_file)
    summary = map_bag(bag, out, config=settings.mapper,
                      velocity_topic=velocity_topic or settings.velocity_topic,
                      depth_topic=depth_topic or settings.depth_topic, refine=refine,
                      progress=progress, overwrite=overwrite,
                      output=OutputSettings.from_node(settings), params_file=params_file)
    return summary, ignored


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


if __name__ == '__main__':
    if len(sys.argv) == 3 and sys.argv[1] == '--products-worker':
        from wiener_mapping.ros.offline import _products_worker as _worker

        sys.exit(_worker(int(sys.argv[2])))
    print('usage: wiener-mapping map BAG --out DIR (this module is not a command)',
          file=sys.stderr)
    sys.exit(2)
