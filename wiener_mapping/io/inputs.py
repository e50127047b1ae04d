"""The estimator's inputs, chosen by ``motion_input``, ``sonar_input`` and
``vehicle_depth_input`` (docs/vehicle.md): topic, message type and handler of each.

Each handler reads its message with a reader of :mod:`wiener_mapping.io.messages` and hands the
values to the mapper (map-frame twist, Range) or to
:class:`~wiener_mapping.stream.vehicle.VehicleInputs` (body twist + IMU, odometry, vehicle
depth, multibeam returns). The readers take rclpy messages and rosbags' dataclasses alike (the
same field names), so ``estimator_node`` (:mod:`wiener_mapping.ros.inputs` binds the types to
rclpy's classes) and the offline mapper (:mod:`wiener_mapping.tools.offline`, messages
deserialized by rosbags) run these same handlers, in the same order: every message goes
through :class:`~wiener_mapping.stream.reorder.StampMerge` by its header stamp, in the stream
:attr:`Subscription.stream` names (the motion topic is stream 0 and the sonar topic stream 1,
merged by stamp; the others, :data:`OTHER`, are released at once in stamp order).

``shed`` (optional) says whether the node is overloaded: sonar readings and pings offered while
it is true get the time update only
(:meth:`~wiener_mapping.stream.mapper.OnlineMapper.add_depth`); offline it is never true.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Final, NamedTuple

from wiener_mapping.errors import ValidationError
from wiener_mapping.io import messages
from wiener_mapping.params import NodeSettings
from wiener_mapping.stream.mapper import EstimateUpdate, OnlineMapper
from wiener_mapping.stream.vehicle import VehicleInputs

__all__ = ['MOTION', 'OTHER', 'SOUNDING', 'Subscription', 'input_subscriptions', 'input_topics',
           'is_map_frame']

Handler = Callable[[Any], list[EstimateUpdate]]

#: Merge streams (:class:`~wiener_mapping.stream.reorder.StampMerge` indices): the motion topic
#: and the sonar topic are watermarked; the attitude and vehicle-depth inputs go out at once
#: (the vehicle inputs wait for them themselves, docs/vehicle.md §1, §3). 2 is the node's
#: operator fix (``~/set_pose``).
MOTION: Final = 0
SOUNDING: Final = 1
OTHER: Final = 3

TWIST: Final = 'geometry_msgs/msg/TwistStamped'
TWIST_COV: Final = 'geometry_msgs/msg/TwistWithCovarianceStamped'
POSE_COV: Final = messages.POSE_COV_TYPE
ODOMETRY: Final = messages.ODOMETRY_TYPE
IMU: Final = 'sensor_msgs/msg/Imu'
RANGE: Final = 'sensor_msgs/msg/Range'
PRESSURE: Final = 'sensor_msgs/msg/FluidPressure'
CLOUD: Final = 'sensor_msgs/msg/PointCloud2'


class Subscription(NamedTuple):
    """One input: the parameter naming its topic, the message type (``pkg/msg/Name``), the
    topic, the handler (message → the mapper's updates it released) and its merge stream."""

    parameter: str
    msgtype: str
    topic: str
    handler: Handler
    stream: int


def _never() -> bool:
    return False


def is_map_frame(s: NodeSettings) -> bool:
    """Whether the settings read only the map-frame inputs: a ``TwistStamped`` velocity and a
    ``Range`` depth below the survey plane (the offline mapper decodes those a block at a
    time)."""
    v = s.vehicle
    return (v.motion_input == 'map_twist' and v.sonar_input == 'range'
            and v.vehicle_depth_input == 'none' and s.velocity_message == 'TwistStamped')


def input_subscriptions(s: NodeSettings, mapper: OnlineMapper, vehicle: VehicleInputs,
                        shed: Callable[[], bool] = _never) -> list[Subscription]:
    """The inputs the settings ask for (see the module docstring)."""
    v = s.vehicle
    subs: list[Subscription] = []
    twist_type = TWIST_COV if s.velocity_message == 'TwistWithCovarianceStamped' else TWIST
    if v.motion_input == 'map_twist':
        reader = (messages.velocity_with_covariance_sample if twist_type == TWIST_COV
                  else messages.velocity_sample)
        subs.append(Subscription('velocity_topic', twist_type, s.velocity_topic,
                                 lambda m: mapper.add(reader(m)), MOTION))
    elif v.motion_input == 'body_twist':
        def on_body(m: Any) -> list[EstimateUpdate]:
            stamp, vx, vy, cov, frame = messages.body_twist(m)
            return vehicle.add_body_velocity(stamp, vx, vy, cov, frame)

        subs.append(Subscription('velocity_topic', twist_type, s.velocity_topic, on_body,
                                 MOTION))
    else:
        subs.append(Subscription('odometry_topic', ODOMETRY, s.odometry_topic,
                                 lambda m: vehicle.add_odometry(*messages.odometry_sample(m)),
                                 MOTION))
    if v.needs_attitude and v.motion_input != 'odometry':
        def on_imu(m: Any) -> list[EstimateUpdate]:
            att = messages.imu_attitude(m)
            if att is None:
                vehicle.received['attitude'] += 1
                vehicle.rejected['attitude']['non_finite'] += 1
                return []
            return vehicle.add_attitude(*att)

        subs.append(Subscription('imu_topic', IMU, s.imu_topic, on_imu, OTHER))
    if v.sonar_input == 'range':
        subs.append(Subscription('depth_topic', RANGE, s.depth_topic,
                                 lambda m: vehicle.add_altitude(messages.depth_sample(m),
                                                                shed=shed()), SOUNDING))
    else:
        def on_cloud(m: Any) -> list[EstimateUpdate]:
            stamp, pts, frame = messages.cloud_points(m)
            return vehicle.add_returns(stamp, pts, frame, shed=shed())

        subs.append(Subscription('multibeam_topic', CLOUD, s.multibeam_topic, on_cloud,
                                 SOUNDING))
    if v.vehicle_depth_input == 'pressure':
        subs.append(Subscription('vehicle_depth_topic', PRESSURE, s.vehicle_depth_topic,
                                 lambda m: vehicle.add_pressure(*messages.fluid_pressure(m)),
                                 OTHER))
    elif v.vehicle_depth_input == 'depth':
        depth_type = ODOMETRY if s.vehicle_depth_message == 'Odometry' else POSE_COV
        subs.append(Subscription('vehicle_depth_topic', depth_type, s.vehicle_depth_topic,
                                 lambda m: vehicle.add_vehicle_depth(*messages.pose_depth(m)),
                                 OTHER))
    return subs


def input_topics(s: NodeSettings) -> dict[str, str]:
    """``{topic: message type}`` of the inputs the settings ask for (those a bag must hold).

    Raises:
        ValidationError: two inputs on one topic.
    """
    # the handlers are only listed here, never called: no mapper is needed
    subs = input_subscriptions(s, None, None)  # type: ignore[arg-type]
    out: dict[str, str] = {}
    for sub in subs:
        if sub.topic in out:
            msg = f'{sub.parameter}: topic {sub.topic!r} is also another input\'s topic'
            raise ValidationError(msg)
        out[sub.topic] = sub.msgtype
    return out
