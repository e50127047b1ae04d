"""The rclpy message classes for the builders and readers of :mod:`wiener_mapping.io.messages`.

The estimator node builds every message it publishes with those builders, bound here to
rclpy's classes (:data:`RCLPY`); the offline mapper binds the same builders to rosbags'
dataclasses, so both produce the same messages. Conventions: see :mod:`wiener_mapping.io.messages`.
"""

from __future__ import annotations

from array import array
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import (Point, Pose, PoseStamped, PoseWithCovariance,
                               PoseWithCovarianceStamped, Quaternion, Twist,
                               TwistWithCovariance)
from nav_msgs.msg import Odometry, Path
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Float64MultiArray, Header, MultiArrayDimension, MultiArrayLayout

from wiener_mapping.io import messages
from wiener_mapping.io.messages import (MessageTypes, multiarray_to_numpy, point_cloud_fields,
                                        stamp_to_ns)

__all__ = ['RCLPY', 'message_class', 'multiarray_to_numpy', 'ns_to_stamp', 'point_cloud_fields',
           'stamp_to_ns']

_CLASSES = {f'{cls.__module__.split(".")[0]}/msg/{cls.__name__}': cls for cls in (
    Time, Header, Point, Quaternion, Pose, PoseStamped, PoseWithCovariance,
    PoseWithCovarianceStamped, MultiArrayDimension, MultiArrayLayout, Float64MultiArray, Path,
    Odometry, Twist, TwistWithCovariance,
    PointField, PointCloud2, KeyValue, DiagnosticStatus, DiagnosticArray)}


def _new(msgtype: str) -> Any:
    return _CLASSES[msgtype]()


def message_class(msgtype: str) -> Any:
    """The rclpy class of an output type (``pkg/msg/Name``)."""
    return _CLASSES[msgtype]


#: rclpy's message classes. Arrays go in as ``array.array``, which rclpy's setters take as is
#: (a list or numpy array is checked element by element); a ``byte`` field is a bytes object.
RCLPY = MessageTypes(
    _new,
    float64_sequence=lambda a: array('d', np.ascontiguousarray(a, dtype=np.float64).tobytes()),
    uint8_sequence=lambda b: array('B', b),
    byte=lambda v: bytes((v,)))


def ns_to_stamp(ns: int) -> Any:
    """Integer nanoseconds -> rclpy ``builtin_interfaces/Time``."""
    return messages.ns_to_stamp(RCLPY, ns)
