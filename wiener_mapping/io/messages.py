"""The node's messages, built and read once for rclpy classes and rosbags dataclasses (no ROS).

rclpy's message classes and rosbags' dataclasses have the same field names, so one builder
serves both: it takes a :class:`MessageTypes`, which makes default messages of one library by
ROS type name and holds the few container conversions in which the libraries differ. :mod:`wiener_mapping.ros.conversions`
binds rclpy's classes (the estimator node publishes what they build), :func:`wiener_mapping.io.bags.message_types`
binds rosbags' (the offline mapper writes what they build), and neither has message code of its
own, so the node and the offline products agree by construction. This module imports neither
library.

Conventions (docs/ros.md §7):

* Stamps are integer nanoseconds; outputs carry the stamp of the measurement they describe.
* Positions are planar ``(x, y)`` metres in the map frame (ENU, REP-103); a published pose has
  ``z = 0`` and the identity orientation.
* 6×6 pose covariances are row-major in ``(x, y, z, rot X, rot Y, rot Z)`` order (REP-103): the
  2×2 position block is copied (symmetrized) into the top-left, every unestimated variable gets
  ``unobserved_variance`` on the diagonal, all other entries are 0. A large *finite* value is
  used rather than 1e308-style "ignore me" values, which turn into NaN downstream
  (yujinrobot/kobuki#383); robot_localization users should still disable z, roll, pitch and yaw
  in the ``poseN_config`` of this input instead of relying on the variance.
* Map point clouds use ``z = -depth``: the sonar measures depth positive down, the map frame has
  z up (ENU), and ``z = 0`` is the plane of the sonar (the vehicle's survey plane).

Readers turn input messages of either library into the typed samples of
:mod:`wiener_mapping.stream.samples`. A *sink* (:class:`Sink`) receives what the mapper produces;
:class:`MessageSink` turns it into the node's messages and hands each to an ``emit`` callable
(a publisher's ``publish`` in the node, a bag writer offline).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any, Final, NamedTuple, Protocol

import numpy as np

from wiener_mapping.stream.samples import DepthSample, VelocitySample

if TYPE_CHECKING:
    # annotations only: the bag tools use this module without the estimation stack, whose
    # import is most of a bag_record or bag_replay process's start-up CPU
    from wiener_mapping.stream.mapper import EstimateUpdate, RefineResult, SeabedGrid

NS_PER_S: Final = 1_000_000_000

#: ``diagnostic_msgs/DiagnosticStatus`` levels.
OK: Final = 0
WARN: Final = 1
ERROR: Final = 2

#: ``sensor_msgs/PointField.FLOAT32``.
_FLOAT32: Final = 7

ARRAY_TYPE: Final = 'std_msgs/msg/Float64MultiArray'
POSE_COV_TYPE: Final = 'geometry_msgs/msg/PoseWithCovarianceStamped'
PATH_TYPE: Final = 'nav_msgs/msg/Path'
CLOUD_TYPE: Final = 'sensor_msgs/msg/PointCloud2'
ODOMETRY_TYPE: Final = 'nav_msgs/msg/Odometry'


class MessageTypes:
    """How one library (rclpy or rosbags) makes messages, for the builders of this module.

    The builders take a default message (zeros, empty strings and sequences, nested messages
    likewise) and set its fields, the way rclpy messages are cheapest to build (a constructor
    with keyword arguments first builds the defaults it then replaces, which doubles the cost
    of a nested message).

    Args:
        new: ``new('pkg/msg/Name')`` -> a default message of that type.
        float64_sequence: ``(n,)`` float64 array -> the value of a ``float64[]`` field.
        uint8_sequence: bytes -> the value of a ``uint8[]`` field.
        byte: int -> the value of a ``byte`` field.
    """

    def __init__(self, new: Callable[[str], Any], *,
                 float64_sequence: Callable[[np.ndarray], Any],
                 uint8_sequence: Callable[[bytes], Any], byte: Callable[[int], Any]) -> None:
        self.new = new
        self.float64_sequence = float64_sequence
        self.uint8_sequence = uint8_sequence
        self.byte = byte


def stamp_to_ns(stamp: Any) -> int:
    """``builtin_interfaces/Time`` -> integer nanoseconds."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def velocity_sample(msg: Any) -> VelocitySample:
    """A ``geometry_msgs/TwistStamped`` as a planar velocity (m/s; only linear x, y are used)."""
    lin = msg.twist.linear
    return VelocitySample(stamp_to_ns(msg.header.stamp), float(lin.x), float(lin.y),
                          msg.header.frame_id)


def depth_sample(msg: Any) -> DepthSample:
    """A ``sensor_msgs/Range`` as a sonar reading (range and limits in m, variance in m²)."""
    return DepthSample(stamp_to_ns(msg.header.stamp), float(msg.range), float(msg.variance),
                       float(msg.min_range), float(msg.max_range), msg.header.frame_id)


def _linear_xy(covariance: Any) -> np.ndarray | None:
    """The 2×2 linear x/y block of a row-major 6×6 covariance (None if it is all zero or
    malformed: unknown)."""
    c = np.asarray(covariance, dtype=float).reshape(-1)
    if c.size != 36:
        return None
    block = c[[0, 1, 6, 7]].reshape(2, 2)
    return None if not np.any(block) else block


def body_twist(msg: Any) -> tuple[int, float, float, np.ndarray | None, str]:
    """``(stamp_ns, vx, vy, covariance 2×2 or None, frame_id)`` of a ``TwistStamped`` or a
    ``TwistWithCovarianceStamped`` (m/s, m²/s²; only linear x, y are used)."""
    twist = msg.twist
    cov = None
    if hasattr(twist, 'covariance'):        # TwistWithCovariance
        cov = _linear_xy(twist.covariance)
        twist = twist.twist
    lin = twist.linear
    return stamp_to_ns(msg.header.stamp), float(lin.x), float(lin.y), cov, msg.header.frame_id


def velocity_with_covariance_sample(msg: Any) -> VelocitySample:
    """A map-frame ``TwistWithCovarianceStamped`` as a planar velocity (its covariance is not
    used: a map-frame velocity's noise is ``process_noise``)."""
    stamp, vx, vy, _, frame = body_twist(msg)
    return VelocitySample(stamp, vx, vy, frame)


def imu_attitude(msg: Any) -> tuple[int, np.ndarray, float] | None:
    """``(stamp_ns, quaternion (x, y, z, w), yaw variance rad²)`` of a ``sensor_msgs/Imu``;
    None when it carries no orientation (``orientation_covariance[0] = -1``, REP-145)."""
    cov = msg.orientation_covariance
    if float(cov[0]) == -1.0:
        return None
    o = msg.orientation
    return (stamp_to_ns(msg.header.stamp), np.array([o.x, o.y, o.z, o.w], dtype=float),
            float(cov[8]))


def odometry_sample(msg: Any) -> tuple[int, float, float, np.ndarray, np.ndarray | None, str]:
    """``(stamp_ns, x, y, quaternion, twist covariance 2×2 or None, frame_id)`` of a
    ``nav_msgs/Odometry`` (m, m²/s²)."""
    p, o = msg.pose.pose.position, msg.pose.pose.orientation
    return (stamp_to_ns(msg.header.stamp), float(p.x), float(p.y),
            np.array([o.x, o.y, o.z, o.w], dtype=float), _linear_xy(msg.twist.covariance),
            msg.header.frame_id)


def fluid_pressure(msg: Any) -> tuple[int, float, float]:
    """``(stamp_ns, pressure Pa, variance Pa²)`` of a ``sensor_msgs/FluidPressure``."""
    return stamp_to_ns(msg.header.stamp), float(msg.fluid_pressure), float(msg.variance)


def pose_depth(msg: Any) -> tuple[int, float, float]:
    """``(stamp_ns, depth m, variance m²)`` of a ``PoseWithCovarianceStamped`` or an
    ``Odometry``: depth is ``−z`` (ENU, z up), its variance the z entry of the covariance."""
    pose = msg.pose
    return (stamp_to_ns(msg.header.stamp), -float(pose.pose.position.z),
            float(pose.covariance[14]))


#: ``sensor_msgs/PointField`` datatypes that :func:`cloud_points` reads.
_FIELD_DTYPES: Final = {7: 'f4', 8: 'f8'}


def cloud_points(msg: Any) -> tuple[int, np.ndarray, str]:
    """``(stamp_ns, points (n, 3) m, frame_id)`` of the ``x, y, z`` fields of a ``PointCloud2``
    (float32 or float64, either byte order, organized or not).

    Raises:
        ValueError: a field is missing or of another type.
    """
    fields = {f.name: f for f in msg.fields}
    order = '>' if msg.is_bigendian else '<'
    names, formats, offsets = [], [], []
    for name in ('x', 'y', 'z'):
        f = fields.get(name)
        if f is None or int(f.datatype) not in _FIELD_DTYPES:
            msg_ = f'PointCloud2: needs float32 or float64 fields x, y, z (missing or bad: {name})'
            raise ValueError(msg_)
        names.append(name)
        formats.append(order + _FIELD_DTYPES[int(f.datatype)])
        offsets.append(int(f.offset))
    dtype = np.dtype({'names': names, 'formats': formats, 'offsets': offsets,
                      'itemsize': int(msg.point_step)})
    n = int(msg.width) * int(msg.height)
    rec = np.frombuffer(bytes(msg.data), dtype=dtype, count=n)
    pts = np.stack([rec[k].astype(float) for k in names], axis=1)
    return stamp_to_ns(msg.header.stamp), pts, msg.header.frame_id


def pose_stamped_xy(msg: Any) -> tuple[int, float, float]:
    """``(stamp_ns, x, y)`` of a ``geometry_msgs/PoseStamped`` (m)."""
    p = msg.pose.position
    return stamp_to_ns(msg.header.stamp), float(p.x), float(p.y)


def multiarray_to_numpy(msg: Any) -> np.ndarray:
    """Inverse of :func:`multiarray` (shape from the layout; flat if it has no dimensions)."""
    data = np.asarray(msg.data, dtype=float)
    shape = tuple(int(d.size) for d in msg.layout.dim)
    return data.reshape(shape) if shape else data


def point_cloud_fields(msg: Any) -> dict[str, np.ndarray]:
    """Inverse of :func:`point_cloud` for float32 fields: name -> ``(n,)`` float64 values."""
    dtype = np.dtype({'names': [f.name for f in msg.fields],
                      'formats': ['<f4'] * len(msg.fields),
                      'offsets': [int(f.offset) for f in msg.fields],
                      'itemsize': int(msg.point_step)})
    rec = np.frombuffer(bytes(msg.data), dtype=dtype, count=int(msg.width) * int(msg.height))
    return {f.name: rec[f.name].astype(float) for f in msg.fields}


def ns_to_stamp(t: MessageTypes, ns: int) -> Any:
    """Integer nanoseconds -> ``builtin_interfaces/Time`` (``sec`` floors, ``nanosec`` ≥ 0)."""
    stamp = t.new('builtin_interfaces/msg/Time')
    _set_stamp(stamp, ns)
    return stamp


def _set_stamp(stamp: Any, ns: int) -> None:
    stamp.sec, stamp.nanosec = divmod(int(ns), NS_PER_S)


def _set_header(h: Any, stamp_ns: int, frame_id: str) -> None:
    _set_stamp(h.stamp, stamp_ns)
    h.frame_id = frame_id


def header(t: MessageTypes, stamp_ns: int, frame_id: str) -> Any:
    """A ``std_msgs/Header``."""
    h = t.new('std_msgs/msg/Header')
    _set_header(h, stamp_ns, frame_id)
    return h


#: Row-major indices of the 6×6 pose covariance entries that :func:`pose_covariance` fills:
#: the 2×2 position block, then the diagonal of z, rot X, rot Y, rot Z.
POSE_COV_INDEX: Final = np.array([0, 1, 6, 7, 14, 21, 28, 35])


def pose_covariance(position_cov: np.ndarray, unobserved_variance: float) -> np.ndarray:
    """The row-major 36-vector of a planar position covariance (see the module docstring)."""
    (pxx, pxy), (pyx, pyy) = np.asarray(position_cov, dtype=float).tolist()
    off = 0.5 * (pxy + pyx)                  # the symmetrized block 0.5 (P + Pᵀ)
    u = float(unobserved_variance)
    cov = np.zeros(36)
    cov[POSE_COV_INDEX] = (0.5 * (pxx + pxx), off, off, 0.5 * (pyy + pyy), u, u, u, u)
    return cov


def _set_pose(pose: Any, x: float, y: float) -> None:
    """``geometry_msgs/Pose`` at ``(x, y, 0)`` with identity orientation (a default pose has
    zeros elsewhere)."""
    pose.position.x = x
    pose.position.y = y
    pose.orientation.w = 1.0


def pose_with_covariance(t: MessageTypes, stamp_ns: int, frame_id: str, position: np.ndarray,
                         position_cov: np.ndarray, unobserved_variance: float) -> Any:
    """A ``PoseWithCovarianceStamped`` at ``(x, y, 0)`` m with identity orientation."""
    x, y = np.asarray(position, dtype=float).tolist()
    msg = t.new(POSE_COV_TYPE)
    _set_header(msg.header, stamp_ns, frame_id)
    _set_pose(msg.pose.pose, x, y)
    msg.pose.covariance = pose_covariance(position_cov, unobserved_variance)
    return msg


def odometry(t: MessageTypes, stamp_ns: int, frame_id: str, child_frame_id: str,
             position: np.ndarray, position_cov: np.ndarray, unobserved_variance: float) -> Any:
    """A ``nav_msgs/Odometry`` of the corrected pose in ``frame_id``: the pose of
    :func:`pose_with_covariance`; the twist is not estimated (zero, with
    ``unobserved_variance`` on its diagonal)."""
    x, y = np.asarray(position, dtype=float).tolist()
    msg = t.new(ODOMETRY_TYPE)
    _set_header(msg.header, stamp_ns, frame_id)
    msg.child_frame_id = child_frame_id
    _set_pose(msg.pose.pose, x, y)
    msg.pose.covariance = pose_covariance(position_cov, unobserved_variance)
    msg.twist.covariance = np.eye(6).ravel() * float(unobserved_variance)
    return msg


def array_layout(data: np.ndarray, labels: Sequence[str]) -> tuple[np.ndarray,
                                                                   list[tuple[str, int, int]]]:
    """``data`` as float64 and the ``(label, size, stride)`` of each row-major dimension.

    Raises:
        ValueError: the number of labels differs from the number of dimensions.
    """
    arr = np.asarray(data, dtype=float)
    if arr.ndim != len(labels):
        msg = f'multiarray: {arr.ndim}-d data needs {arr.ndim} labels, got {len(labels)}'
        raise ValueError(msg)
    dims = []
    stride = arr.size
    for label, size in zip(labels, arr.shape):
        dims.append((label, size, stride))
        stride //= max(size, 1)
    return arr, dims


def multiarray(t: MessageTypes, data: np.ndarray, labels: Sequence[str]) -> Any:
    """A row-major ``Float64MultiArray`` whose layout names every dimension."""
    arr, dims = array_layout(data, labels)
    msg = t.new(ARRAY_TYPE)
    out = []
    for label, size, stride in dims:
        dim = t.new('std_msgs/msg/MultiArrayDimension')
        dim.label, dim.size, dim.stride = label, size, stride
        out.append(dim)
    msg.layout.dim = out
    msg.data = t.float64_sequence(np.ascontiguousarray(arr).ravel())
    return msg


def path_msg(t: MessageTypes, stamps_ns: np.ndarray, positions: np.ndarray, frame_id: str,
             stamp_ns: int | None = None) -> Any:
    """A ``nav_msgs/Path`` of planar positions (identity orientations).

    Args:
        t: the message classes.
        stamps_ns: ``(n,)`` stamp of each pose (ns).
        positions: ``(n, 2)`` metres.
        frame_id: frame of every pose and of the path.
        stamp_ns: path header stamp; defaults to the last pose's stamp (0 if empty).
    """
    if stamp_ns is None:
        stamp_ns = int(stamps_ns[-1]) if len(stamps_ns) else 0
    msg = t.new(PATH_TYPE)
    _set_header(msg.header, stamp_ns, frame_id)
    poses = []
    for s, (x, y) in zip(np.asarray(stamps_ns).tolist(),
                         np.asarray(positions, dtype=float).tolist()):
        ps = t.new('geometry_msgs/msg/PoseStamped')
        _set_header(ps.header, s, frame_id)
        _set_pose(ps.pose, x, y)
        poses.append(ps)
    msg.poses = poses
    return msg


def point_cloud(t: MessageTypes, stamp_ns: int, frame_id: str,
                fields: Mapping[str, np.ndarray]) -> Any:
    """An unorganized little-endian ``PointCloud2`` with one float32 field per entry of ``fields``.

    Args:
        t: the message classes.
        stamp_ns: header stamp (ns).
        frame_id: header frame.
        fields: name -> ``(n,)`` values, in field order (e.g. ``x, y, z, depth_std``).
    """
    names = list(fields)
    n = int(np.asarray(fields[names[0]]).shape[0]) if names else 0
    rec = np.empty(n, dtype=np.dtype([(name, '<f4') for name in names]))
    for name in names:
        rec[name] = np.asarray(fields[name], dtype=np.float32)
    msg = t.new(CLOUD_TYPE)
    _set_header(msg.header, stamp_ns, frame_id)
    msg.height = 1
    msg.width = n
    out = []
    for i, name in enumerate(names):
        f = t.new('sensor_msgs/msg/PointField')
        f.name, f.offset, f.datatype, f.count = name, 4 * i, _FLOAT32, 1
        out.append(f)
    msg.fields = out
    msg.is_bigendian = False
    msg.point_step = 4 * len(names)
    msg.row_step = msg.point_step * n
    msg.is_dense = bool(all(np.all(np.isfinite(rec[name])) for name in names))
    msg.data = t.uint8_sequence(rec.tobytes())
    return msg


def diagnostic_status(t: MessageTypes, name: str, level: int, message: str,
                      values: Mapping[str, object]) -> Any:
    """A ``DiagnosticStatus`` (``level``: :data:`OK`, :data:`WARN` or :data:`ERROR`).

    Floats are written with 6 significant digits, everything else with ``str``.
    """
    status = t.new('diagnostic_msgs/msg/DiagnosticStatus')
    status.level = t.byte(level)
    status.name, status.message, status.hardware_id = name, message, ''
    out = []
    for key, value in values.items():
        kv = t.new('diagnostic_msgs/msg/KeyValue')
        kv.key = key
        kv.value = f'{value:.6g}' if isinstance(value, float) else str(value)
        out.append(kv)
    status.values = out
    return status


def diagnostic_array(t: MessageTypes, stamp_ns: int, statuses: Sequence[Any]) -> Any:
    """A ``DiagnosticArray`` of ``statuses`` (header frame empty)."""
    msg = t.new('diagnostic_msgs/msg/DiagnosticArray')
    _set_header(msg.header, stamp_ns, '')
    msg.status = list(statuses)
    return msg


class Output(NamedTuple):
    """One output of the estimator node.

    Attributes:
        msgtype: its message type.
        latched: reliable + transient-local depth 1 (REP-2003 map QoS); otherwise reliable,
            volatile, keep-last 10.
    """

    msgtype: str
    latched: bool


#: The estimator node's outputs, named relative to the node (``~/pose`` is ``'pose'``).
OUTPUTS: Final[dict[str, Output]] = {
    'basis': Output(ARRAY_TYPE, True),
    'pose': Output(POSE_COV_TYPE, False),
    'odometry': Output(ODOMETRY_TYPE, False),
    'theta': Output(ARRAY_TYPE, False),
    'theta_covariance': Output(ARRAY_TYPE, False),
    'path': Output(PATH_TYPE, False),
    'map': Output(CLOUD_TYPE, True),
    'refined/theta': Output(ARRAY_TYPE, True),
    'refined/theta_covariance': Output(ARRAY_TYPE, True),
    'refined/path': Output(PATH_TYPE, True),
    'refined/path_covariance': Output(ARRAY_TYPE, True),
    # one message per refined pose: written into offline bags, not published by the node
    # (docs/refinement.md §7)
    'refined/pose': Output(POSE_COV_TYPE, False),
}

#: The refined outputs the node publishes after a successful refinement (latched).
REFINED_OUTPUTS: Final = ('refined/theta', 'refined/theta_covariance', 'refined/path',
                          'refined/path_covariance')

#: Dimension labels of the array outputs.
THETA_LABELS: Final = ('coefficient',)
THETA_COV_LABELS: Final = ('row', 'col')
PATH_COV_LABELS: Final = ('pose', 'row', 'col')
BASIS_LABELS: Final = ('term', 'axis')


class Sink(Protocol):
    """Where the mapper's products go: the node publishes them, the offline mapper writes them.

    ``stamp_ns`` is the time the product belongs to (ns): the log time for a recorder, ignored by
    a publisher (the messages carry their own header stamps).
    """

    def basis(self, stamp_ns: int, frequencies: np.ndarray) -> None:
        """The basis frequencies ``(K, 2)`` in rad/m (``~/basis``)."""

    def updates(self, updates: Sequence[EstimateUpdate]) -> None:
        """Per update: pose, θ̂ and Σθ (``~/pose``, ``~/theta``, ``~/theta_covariance``)."""

    def path(self, stamps_ns: np.ndarray, positions: np.ndarray) -> None:
        """The filtered path: ``(n,)`` stamps (ns), ``(n, 2)`` positions in m (``~/path``)."""

    def map(self, stamp_ns: int, grid: SeabedGrid) -> None:
        """The seabed estimate on a grid (``~/map``)."""

    def refined(self, stamp_ns: int, result: RefineResult) -> None:
        """A refinement's θ̂, Σθ, path and per-pose covariances (:data:`REFINED_OUTPUTS`)."""

    def refined_poses(self, stamp_ns: int, result: RefineResult) -> None:
        """One ``~/refined/pose`` per refined pose (offline bags only)."""


class MessageSink:
    """A :class:`Sink` that builds the node's messages and hands each to ``emit``.

    Args:
        types: the message classes to build.
        frame_id: frame of every output.
        unobserved_variance: pose variance of z, roll, pitch and yaw (m², rad²).
        emit: called as ``emit(output, stamp_ns, msg)`` with an :data:`OUTPUTS` name.
        odometry_child_frame: when given, :meth:`updates` also emits ``'odometry'``
            (``nav_msgs/Odometry`` with this ``child_frame_id``).
    """

    def __init__(self, types: MessageTypes, frame_id: str, unobserved_variance: float,
                 emit: Callable[[str, int, Any], None],
                 odometry_child_frame: str | None = None) -> None:
        self.types = types
        self.frame_id = frame_id
        self.unobserved_variance = float(unobserved_variance)
        self.emit = emit
        self.odometry_child_frame = odometry_child_frame

    def basis(self, stamp_ns: int, frequencies: np.ndarray) -> None:
        self.emit('basis', stamp_ns, multiarray(self.types, frequencies, BASIS_LABELS))

    def update_messages(self, u: EstimateUpdate) -> tuple[Any, Any, Any]:
        """The ``(pose, theta, theta_covariance)`` messages of one update (its record must
        carry Σθ: a mapper built with ``theta_cov_in_updates=True``)."""
        t = self.types
        if u.theta_cov is None:
            msg = ('the update carries no theta covariance: build the OnlineMapper with '
                   'theta_cov_in_updates=True to publish ~/theta_covariance')
            raise ValueError(msg)
        return (pose_with_covariance(t, u.stamp_ns, self.frame_id, u.position, u.position_cov,
                                     self.unobserved_variance),
                multiarray(t, u.theta, THETA_LABELS),
                multiarray(t, u.theta_cov, THETA_COV_LABELS))

    def updates(self, updates: Sequence[EstimateUpdate]) -> None:
        emit = self.emit
        for u in updates:
            pose, theta, theta_cov = self.update_messages(u)
            emit('pose', u.stamp_ns, pose)
            emit('theta', u.stamp_ns, theta)
            emit('theta_covariance', u.stamp_ns, theta_cov)
            if self.odometry_child_frame is not None:
                emit('odometry', u.stamp_ns, odometry(
                    self.types, u.stamp_ns, self.frame_id, self.odometry_child_frame,
                    u.position, u.position_cov, self.unobserved_variance))

    def path(self, stamps_ns: np.ndarray, positions: np.ndarray) -> None:
        if len(stamps_ns):
            self.emit('path', int(stamps_ns[-1]),
                      path_msg(self.types, stamps_ns, positions, self.frame_id))

    def map(self, stamp_ns: int, grid: SeabedGrid) -> None:
        fields = {'x': grid.x, 'y': grid.y, 'z': -grid.depth, 'depth_std': grid.depth_std}
        if grid.prior_std is not None and grid.observed is not None:
            # the seabed models (hsgp, local) cover map_bounds: 'observed' (1/0) masks the
            # cells the survey informed, as map.nc's mask (docs/real_seabed.md §8)
            fields['observed'] = grid.observed.astype(np.float32)
        self.emit('map', stamp_ns, point_cloud(self.types, stamp_ns, self.frame_id, fields))

    def refined(self, stamp_ns: int, result: RefineResult) -> None:
        t = self.types
        self.emit('refined/theta', stamp_ns, multiarray(t, result.theta, THETA_LABELS))
        self.emit('refined/theta_covariance', stamp_ns,
                  multiarray(t, result.theta_cov, THETA_COV_LABELS))
        self.emit('refined/path', stamp_ns,
                  path_msg(t, result.stamps_ns, result.states, self.frame_id, stamp_ns))
        self.emit('refined/path_covariance', stamp_ns,
                  multiarray(t, result.states_cov, PATH_COV_LABELS))

    def refined_poses(self, stamp_ns: int, result: RefineResult) -> None:
        t, emit = self.types, self.emit
        for s, x, p in zip(result.stamps_ns.tolist(), result.states, result.states_cov):
            emit('refined/pose', stamp_ns, pose_with_covariance(
                t, s, self.frame_id, x, p, self.unobserved_variance))
