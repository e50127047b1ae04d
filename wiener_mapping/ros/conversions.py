"""Message <-> numpy conversions used by the estimator node (no estimation logic here).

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

The helpers build rclpy messages. The two that run once per estimator update,
:func:`pose_with_covariance` and :func:`multiarray`, also come as :func:`bag_pose_with_covariance`
and :func:`bag_multiarray`, which build the same messages as rosbags dataclasses for writing
bags (``wiener-mapping map``): same fields, same values, from the same layout code, without
rclpy's per-field setters (a third of the cost), and serialized by rosbags.
"""

from __future__ import annotations

from array import array
from collections.abc import Mapping, Sequence
from functools import lru_cache
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped, TwistStamped
from nav_msgs.msg import Path
from sensor_msgs.msg import PointCloud2, PointField, Range
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

NS_PER_S = 1_000_000_000


def stamp_to_ns(stamp: Any) -> int:
    """``builtin_interfaces/Time`` -> integer nanoseconds."""
    return int(stamp.sec) * NS_PER_S + int(stamp.nanosec)


def ns_to_stamp(ns: int) -> Time:
    """Integer nanoseconds (≥ 0) -> ``builtin_interfaces/Time``."""
    ns = int(ns)
    return Time(sec=ns // NS_PER_S, nanosec=ns % NS_PER_S)


def velocity_fields(msg: TwistStamped) -> tuple[int, float, float, str]:
    """``(stamp_ns, vx, vy, frame_id)`` of a planar velocity (m/s; only linear x, y are used)."""
    lin = msg.twist.linear
    return stamp_to_ns(msg.header.stamp), float(lin.x), float(lin.y), msg.header.frame_id


def range_fields(msg: Range) -> tuple[int, float, float, float, float, str]:
    """``(stamp_ns, range, variance, min_range, max_range, frame_id)`` of a sonar reading (m, m²)."""
    return (stamp_to_ns(msg.header.stamp), float(msg.range), float(msg.variance),
            float(msg.min_range), float(msg.max_range), msg.header.frame_id)


#: Row-major indices of the 6×6 pose covariance entries that :func:`pose_covariance` fills:
#: the 2×2 position block, then the diagonal of z, rot X, rot Y, rot Z.
_POSE_COV_INDEX = np.array([0, 1, 6, 7, 14, 21, 28, 35])


def pose_covariance(position_cov: np.ndarray, unobserved_variance: float) -> np.ndarray:
    """The row-major 36-vector of a planar position covariance (see the module docstring)."""
    (pxx, pxy), (pyx, pyy) = np.asarray(position_cov, dtype=float).tolist()
    off = 0.5 * (pxy + pyx)                  # the symmetrized block 0.5 (P + Pᵀ)
    u = float(unobserved_variance)
    cov = np.zeros(36)
    cov[_POSE_COV_INDEX] = (0.5 * (pxx + pxx), off, off, 0.5 * (pyy + pyy), u, u, u, u)
    return cov


def pose_with_covariance(stamp_ns: int, frame_id: str, position: np.ndarray,
                         position_cov: np.ndarray,
                         unobserved_variance: float) -> PoseWithCovarianceStamped:
    """A ``PoseWithCovarianceStamped`` at ``(x, y, 0)`` with identity orientation."""
    msg = PoseWithCovarianceStamped()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.pose.pose.position.x = float(position[0])
    msg.pose.pose.position.y = float(position[1])
    msg.pose.pose.orientation.w = 1.0
    msg.pose.covariance = pose_covariance(position_cov, unobserved_variance)
    return msg


def _array_layout(data: np.ndarray, labels: Sequence[str]) -> tuple[np.ndarray,
                                                                    list[tuple[str, int, int]]]:
    """``data`` as float64 and the ``(label, size, stride)`` of each row-major dimension."""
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


def multiarray(data: np.ndarray, labels: Sequence[str]) -> Float64MultiArray:
    """A row-major ``Float64MultiArray`` whose layout names every dimension."""
    arr, dims = _array_layout(data, labels)
    out = Float64MultiArray()
    for label, size, stride in dims:
        out.layout.dim.append(MultiArrayDimension(label=label, size=size, stride=stride))
    # an array('d') is taken as is; a numpy array or list is checked element by element
    out.data = array('d', np.ascontiguousarray(arr).tobytes())
    return out


def multiarray_to_numpy(msg: Float64MultiArray) -> np.ndarray:
    """Inverse of :func:`multiarray` (shape from the layout; flat if it has no dimensions)."""
    data = np.asarray(msg.data, dtype=float)
    shape = tuple(int(d.size) for d in msg.layout.dim)
    return data.reshape(shape) if shape else data


# ------------------------------------------------------------------ the same, as rosbags messages


@lru_cache(maxsize=1)
def _bag_types() -> dict[str, Any]:
    from wiener_mapping.io.bags import typestore   # noqa: PLC0415  (only bag writers need it)

    return typestore().types


@lru_cache(maxsize=64)
def _bag_layout(shape: tuple[int, ...], labels: tuple[str, ...]) -> Any:
    # shared by every message with this layout: rosbags messages are plain data, never mutated
    t = _bag_types()
    dim = t['std_msgs/msg/MultiArrayDimension']
    _, dims = _array_layout(np.empty(shape), labels)
    return t['std_msgs/msg/MultiArrayLayout'](
        dim=[dim(label=label, size=size, stride=stride) for label, size, stride in dims],
        data_offset=0)


def bag_pose_with_covariance(stamp_ns: int, frame_id: str, position: np.ndarray,
                             position_cov: np.ndarray, unobserved_variance: float) -> Any:
    """:func:`pose_with_covariance` as a rosbags message (same type, same field values)."""
    t = _bag_types()
    sec, nanosec = divmod(int(stamp_ns), NS_PER_S)
    x, y = np.asarray(position, dtype=float).tolist()
    return t['geometry_msgs/msg/PoseWithCovarianceStamped'](
        header=t['std_msgs/msg/Header'](
            stamp=t['builtin_interfaces/msg/Time'](sec=sec, nanosec=nanosec), frame_id=frame_id),
        pose=t['geometry_msgs/msg/PoseWithCovariance'](
            pose=t['geometry_msgs/msg/Pose'](
                position=t['geometry_msgs/msg/Point'](x=x, y=y, z=0.0),
                orientation=t['geometry_msgs/msg/Quaternion'](x=0.0, y=0.0, z=0.0, w=1.0)),
            covariance=pose_covariance(position_cov, unobserved_variance)))


def bag_multiarray(data: np.ndarray, labels: Sequence[str]) -> Any:
    """:func:`multiarray` as a rosbags ``std_msgs/msg/Float64MultiArray`` (data copied)."""
    arr = np.asarray(data, dtype=float)
    return _bag_types()['std_msgs/msg/Float64MultiArray'](
        layout=_bag_layout(arr.shape, tuple(labels)), data=arr.flatten())


def path_msg(stamps_ns: np.ndarray, positions: np.ndarray, frame_id: str,
             stamp_ns: int | None = None) -> Path:
    """A ``nav_msgs/Path`` of planar positions (identity orientations).

    Args:
        stamps_ns: ``(n,)`` stamp of each pose (ns).
        positions: ``(n, 2)`` metres.
        frame_id: frame of every pose and of the path.
        stamp_ns: path header stamp; defaults to the last pose's stamp (0 if empty).
    """
    out = Path()
    out.header.frame_id = frame_id
    if stamp_ns is None:
        stamp_ns = int(stamps_ns[-1]) if len(stamps_ns) else 0
    out.header.stamp = ns_to_stamp(stamp_ns)
    poses = []
    for t, (x, y) in zip(np.asarray(stamps_ns).tolist(), np.asarray(positions).tolist()):
        ps = PoseStamped()
        ps.header.stamp = ns_to_stamp(t)
        ps.header.frame_id = frame_id
        ps.pose.position.x = x
        ps.pose.position.y = y
        ps.pose.orientation.w = 1.0
        poses.append(ps)
    out.poses = poses
    return out


def point_cloud(stamp_ns: int, frame_id: str, fields: Mapping[str, np.ndarray]) -> PointCloud2:
    """An unorganized little-endian ``PointCloud2`` with one float32 field per entry of ``fields``.

    Args:
        stamp_ns: header stamp (ns).
        frame_id: header frame.
        fields: name -> ``(n,)`` values, in field order (e.g. ``x, y, z, depth_std``).
    """
    names = list(fields)
    n = int(np.asarray(fields[names[0]]).shape[0]) if names else 0
    dtype = np.dtype([(name, '<f4') for name in names])
    rec = np.empty(n, dtype=dtype)
    for name in names:
        rec[name] = np.asarray(fields[name], dtype=np.float32)
    out = PointCloud2()
    out.header.stamp = ns_to_stamp(stamp_ns)
    out.header.frame_id = frame_id
    out.height = 1
    out.width = n
    out.fields = [PointField(name=name, offset=4 * i, datatype=PointField.FLOAT32, count=1)
                  for i, name in enumerate(names)]
    out.is_bigendian = False
    out.point_step = 4 * len(names)
    out.row_step = out.point_step * n
    out.is_dense = bool(all(np.all(np.isfinite(rec[name])) for name in names))
    out.data = rec.tobytes()
    return out


def point_cloud_fields(msg: PointCloud2) -> dict[str, np.ndarray]:
    """Inverse of :func:`point_cloud` for float32 fields: name -> ``(n,)`` float64 values."""
    dtype = np.dtype({'names': [f.name for f in msg.fields],
                      'formats': ['<f4'] * len(msg.fields),
                      'offsets': [int(f.offset) for f in msg.fields],
                      'itemsize': int(msg.point_step)})
    rec = np.frombuffer(bytes(msg.data), dtype=dtype, count=int(msg.width) * int(msg.height))
    return {f.name: rec[f.name].astype(float) for f in msg.fields}


def diagnostic_status(name: str, level: bytes, message: str,
                      values: Mapping[str, object]) -> DiagnosticStatus:
    """A ``DiagnosticStatus`` (``level``: ``DiagnosticStatus.OK``/``WARN``/``ERROR``).

    Floats are written with 6 significant digits, everything else with ``str``.
    """
    status = DiagnosticStatus(name=name, message=message, hardware_id='', level=level)
    kvs = []
    for key, value in values.items():
        text = f'{value:.6g}' if isinstance(value, float) else str(value)
        kvs.append(KeyValue(key=key, value=text))
    status.values = kvs
    return status
