"""The estimator's input subscriptions, chosen by ``motion_input``, ``sonar_input`` and
``vehicle_depth_input`` (docs/vehicle.md).

Each subscription reads its message with a reader of :mod:`wiener_mapping.io.messages` and
hands the values to the mapper (map-frame twist, Range) or to
:class:`~wiener_mapping.stream.vehicle.VehicleInputs` (body twist + IMU, odometry, vehicle
depth, multibeam returns). ``shed`` (optional) says whether the node is overloaded: sonar
readings and pings offered while it is true get the time update only
(:meth:`~wiener_mapping.stream.mapper.OnlineMapper.add_depth`). Topic names are parameters and also ordinary ROS names, so
``--ros-args -r /auv/imu:=/my/imu`` remaps them as well.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

from geometry_msgs.msg import PoseWithCovarianceStamped, TwistStamped, TwistWithCovarianceStamped
from nav_msgs.msg import Odometry
from sensor_msgs.msg import FluidPressure, Imu, PointCloud2, Range

from wiener_mapping.io import messages
from wiener_mapping.params import NodeSettings
from wiener_mapping.stream.mapper import EstimateUpdate, OnlineMapper
from wiener_mapping.stream.vehicle import VehicleInputs

__all__ = ['Subscription', 'input_subscriptions']

Handler = Callable[[Any], list[EstimateUpdate]]


class Subscription(NamedTuple):
    """One input: the parameter naming its topic, the message class, the topic, the handler
    (message → the mapper's updates it released)."""

    parameter: str
    msgtype: Any
    topic: str
    handler: Handler


def _none(_updates: object = None) -> list[EstimateUpdate]:
    return []


def _never() -> bool:
    return False


def input_subscriptions(s: NodeSettings, mapper: OnlineMapper, vehicle: VehicleInputs,
                        shed: Callable[[], bool] = _never) -> list[Subscription]:
    """The subscriptions the settings ask for (see the module docstring)."""
    v = s.vehicle
    subs: list[Subscription] = []
    twist_type = (TwistWithCovarianceStamped if s.velocity_message == 'TwistWithCovarianceStamped'
                  else TwistStamped)
    if v.motion_input == 'map_twist':
        reader = (messages.velocity_with_covariance_sample if twist_type is not TwistStamped
                  else messages.velocity_sample)
        subs.append(Subscription('velocity_topic', twist_type, s.velocity_topic,
                                 lambda m: mapper.add(reader(m))))
    elif v.motion_input == 'body_twist':
        def on_body(m: Any) -> list[EstimateUpdate]:
            stamp, vx, vy, cov, frame = messages.body_twist(m)
            return vehicle.add_body_velocity(stamp, vx, vy, cov, frame)

        subs.append(Subscription('velocity_topic', twist_type, s.velocity_topic, on_body))
    else:
        subs.append(Subscription('odometry_topic', Odometry, s.odometry_topic,
                                 lambda m: vehicle.add_odometry(*messages.odometry_sample(m))))
    if v.needs_attitude and v.motion_input != 'odometry':
        def on_imu(m: Any) -> list[EstimateUpdate]:
            att = messages.imu_attitude(m)
            if att is None:
                vehicle.received['attitude'] += 1
                vehicle.rejected['attitude']['non_finite'] += 1
                return []
            return vehicle.add_attitude(*att)

        subs.append(Subscription('imu_topic', Imu, s.imu_topic, on_imu))
    if v.sonar_input == 'range':
        subs.append(Subscription('depth_topic', Range, s.depth_topic,
                                 lambda m: vehicle.add_altitude(messages.depth_sample(m),
                                                                shed=shed())))
    else:
        def on_cloud(m: Any) -> list[EstimateUpdate]:
            stamp, pts, frame = messages.cloud_points(m)
            return vehicle.add_returns(stamp, pts, frame, shed=shed())

        subs.append(Subscription('multibeam_topic', PointCloud2, s.multibeam_topic, on_cloud))
    if v.vehicle_depth_input == 'pressure':
        subs.append(Subscription('vehicle_depth_topic', FluidPressure, s.vehicle_depth_topic,
                                 lambda m: vehicle.add_pressure(*messages.fluid_pressure(m))))
    elif v.vehicle_depth_input == 'depth':
        depth_type = Odometry if s.vehicle_depth_message == 'Odometry' else \
            PoseWithCovarianceStamped
        subs.append(Subscription('vehicle_depth_topic', depth_type, s.vehicle_depth_topic,
                                 lambda m: vehicle.add_vehicle_depth(*messages.pose_depth(m))))
    return subs
