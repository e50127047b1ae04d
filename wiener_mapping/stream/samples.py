"""Typed input samples of the online pipeline: what a message carries, without the message.

The readers of :mod:`wiener_mapping.io.messages` turn ROS messages (rclpy's or rosbags'
classes, which share field names) into these; :class:`wiener_mapping.stream.mapper.OnlineMapper`
consumes them (``mapper.add(sample)``, or the positional ``add_velocity(*sample)`` /
``add_depth(*sample)``). Stamps are integer nanoseconds, lengths metres, variances m².
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np


class VelocitySample(NamedTuple):
    """A planar velocity in a frame aligned with the map frame (ENU, docs/ros.md §7).

    Attributes:
        stamp_ns: header stamp (ns).
        vx, vy: velocity east and north (m/s).
        frame_id: header frame id.
        variance: extra process-noise density while this sample holds, per axis (m²/s; 0:
            covered by ``process_noise``), e.g. from a DVL's covariance or a heading error
            (docs/vehicle.md §2).
    """

    stamp_ns: int
    vx: float
    vy: float
    frame_id: str = ''
    variance: float = 0.0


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


class PingSample(NamedTuple):
    """The soundings of one multibeam ping, already in the map frame (docs/multibeam.md §1).

    Attributes:
        stamp_ns: header stamp (ns).
        depths: ``(B,)`` seabed depths of the beams, positive down (m), finite.
        offsets: ``(B, 2)`` horizontal footprint offsets from the vehicle, map frame (m).
        variances: ``(B,)`` their variances (m², > 0) beyond ``errors``.
        frame_id: header frame id of the returns.
        errors: error sources acting through the seabed slope
            (:class:`~wiener_mapping.filters.points.PingErrors`: range, pointing, heading,
            vehicle depth; docs/multibeam.md §4), or None.
    """

    stamp_ns: int
    depths: np.ndarray
    offsets: np.ndarray
    variances: np.ndarray
    frame_id: str = ''
    errors: object | None = None


Sample = VelocitySample | DepthSample | PingSample
