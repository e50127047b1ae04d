"""The estimator's input subscriptions: :func:`wiener_mapping.io.inputs.input_subscriptions`
(the topics, handlers and merge streams the offline mapper runs too) with rclpy's message
classes. Topic names are parameters and also ordinary ROS names, so
``--ros-args -r /auv/imu:=/my/imu`` remaps them as well.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

from geometry_msgs.msg import PoseWithCovarianceStamped, TwistStamped, TwistWithCovarianceStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import FluidPressure, Imu, PointCloud2, Range

from wiener_mapping.io import inputs
from wiener_mapping.io.inputs import Handler
from wiener_mapping.params import NodeSettings
from wiener_mapping.stream.mapper import OnlineMapper
from wiener_mapping.stream.vehicle import VehicleInputs

__all__ = ['Subscription', 'input_subscriptions']

#: The rclpy class of each input type.
CLASSES: dict[str, Any] = {
    inputs.TWIST: TwistStamped, inputs.TWIST_COV: TwistWithCovarianceStamped,
    inputs.POSE_COV: PoseWithCovarianceStamped, inputs.ODOMETRY: Odometry, inputs.IMU: Imu,
    inputs.RANGE: Range, inputs.PRESSURE: FluidPressure, inputs.CLOUD: PointCloud2}


class Subscription(NamedTuple):
    """One input (:class:`wiener_mapping.io.inputs.Subscription`) with its rclpy class."""

    parameter: str
    msgtype: Any
    topic: str
    handler: Handler
    stream: int


def _never() -> bool:
    return False


def input_subscriptions(s: NodeSettings, mapper: OnlineMapper, vehicle: VehicleInputs,
                        shed: Callable[[], bool] = _never) -> list[Subscription]:
    """The subscriptions the settings ask for, with rclpy's classes."""
    return [Subscription(sub.parameter, CLASSES[sub.msgtype], sub.topic, sub.handler,
                         sub.stream)
            for sub in inputs.input_subscriptions(s, mapper, vehicle, shed)]
