"""Typed input samples of the online pipeline: what a message carries, without the message.

The readers of :mod:`wiener_mapping.io.messages` turn ROS messages (rclpy's or rosbags'
classes, which share field names) into these; :class:`wiener_mapping.stream.mapper.OnlineMapper`
consumes them (``mapper.add(sample)``, or the positional ``add_velocity(*sample)`` /
``add_depth(*sample)``). Stamps are integer nanoseconds, lengths metres, variances m².
"""

from __future__ import annotations

import math
from typing import NamedTuple


class VelocitySample(NamedTuple):
    """A planar velocity in a frame aligned with the map frame (ENU, docs/ros.md §7).

    Attributes:
        stamp_ns: header stamp (ns).
        vx, vy: velocity east and north (m/s).
        frame_id: header frame id.
    """

    stamp_ns: int
    vx: float
    vy: float
    frame_id: str = ''


class DepthSample(NamedTuple):
    """A sonar range to the seabed (the fields of a ``sensor_msgs/Range``).

    Attributes:
        stamp_ns: header stamp (ns).
        range: measured range, positive down (m); REP-117 special values allowed (rejected).
        variance: its variance (m²); 0 means unknown (the configured default is used).
        min_range, max_range: the sensor's valid interval (m).
        frame_id: header frame id.
    """

    stamp_ns: int
    range: float
    variance: float = 0.0
    min_range: float = 0.0
    max_range: float = math.inf
    frame_id: str = ''


Sample = VelocitySample | DepthSample
