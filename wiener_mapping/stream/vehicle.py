"""Vehicle inputs: body-frame DVL with heading, odometry, vehicle depth + altitude, multibeam.

Real vehicles report velocity in the body frame with an attitude from an AHRS (or a fused
odometry), an altitude above the seabed plus their own depth, and multibeam returns in the
sonar frame. :class:`VehicleInputs` converts each of them into the samples of
:mod:`wiener_mapping.stream.samples` and offers those to an
:class:`~wiener_mapping.stream.mapper.OnlineMapper`, so pairing, the mapper's rejections,
resets and diagnostics work unchanged (docs/vehicle.md):

* **body twist + attitude** (``motion_input = 'body_twist'``): ``v_map = R(ψ̂) v_body`` with the
  yaw ψ̂ of the attitude sample nearest in time (within ``heading_max_age``); the heading error
  adds the process-noise density ``σψ²|v|² max(h, 2τψ)`` and a DVL covariance ``λmax(Σv)·h``
  (h: the sample period, docs/vehicle.md §2);
* **odometry** (``'odometry'``): the pose increments between consecutive messages become the
  velocity sample ``(p_k − p_{k−1})/(t_k − t_{k−1})`` stamped ``t_{k−1}``, so the mapper's
  zero-order-hold integral reproduces the increments exactly (docs/vehicle.md §1); its twist
  covariance is the process-noise density ``λmax(Σv)·h``; its orientation is also an attitude;
* **vehicle depth** (``vehicle_depth_input``): a pressure ``p`` gives
  ``(p − p_atm)/(ρ g)`` (docs/vehicle.md §3), a depth message its value; each sounding is paired
  with the vehicle depth nearest in stamp (the package's approximate-time matcher, slop
  ``vehicle_depth_slop``), the vehicle depth is interpolated linearly to the sounding's stamp
  between the samples around it, and the seabed depth is their sum with the sum of the
  variances;
* **multibeam returns** (``sonar_input = 'multibeam'``): points in the sonar frame rotated by the
  attitude, their horizontal offsets and depths (docs/multibeam.md §1), with their error
  sources: range and pointing per beam, heading and vehicle depth shared by the ping
  (docs/multibeam.md §4).

Rejections of the inputs this module reads itself are counted per stream and reason
(:data:`REJECTIONS`), like the mapper's; the converted samples then pass the mapper's checks.
A sounding without a vehicle depth within the slop is dropped by the vertical matcher and
counted in :meth:`VehicleInputs.drops` (``unmatched``), as the mapper's matcher counts its drops.
An altitude that is not a valid range (REP-117) goes to the mapper unshifted, which rejects and
counts it under its own reason.
"""

from __future__ import annotations

import math
import threading
from bisect import bisect_left
from collections import deque
from dataclasses import dataclass
from typing import Final

import numpy as np

from wiener_mapping.errors import ValidationError
from wiener_mapping.filters.points import PingErrors
from wiener_mapping.models.base import PointSetModel
from wiener_mapping.params import (MOTION_INPUTS, SONAR_INPUTS, VEHICLE_DEPTH_INPUTS,
                                   VEHICLE_PARAMETERS)
from wiener_mapping.stream.inputs import range_rejection
from wiener_mapping.stream.integration import NS_PER_S
from wiener_mapping.stream.mapper import EstimateUpdate, OnlineMapper
from wiener_mapping.stream.matcher import ApproximateTimeMatcher
from wiener_mapping.stream.samples import DepthSample, PingSample, VelocitySample
from wiener_mapping.validation import as_choice, as_int, as_real

#: Standard gravity (m/s²) of the pressure-to-depth conversion (docs/vehicle.md §3).
STANDARD_GRAVITY: Final = 9.80665


#: Rejection reasons of the streams this module reads, checked in this order.
REJECTIONS: Final[dict[str, tuple[str, ...]]] = {
    'attitude': ('zero_stamp', 'non_finite', 'not_unit'),
    'body_velocity': ('zero_stamp', 'non_finite', 'no_attitude'),
    'odometry': ('zero_stamp', 'non_finite', 'not_increasing'),
    'vehicle_depth': ('zero_stamp', 'non_finite'),
    'altitude': (),
    'ping': ('zero_stamp', 'no_attitude'),
    'beams': ('non_finite', 'above_sonar', 'spike', 'decimated'),
}

#: Variance (m²) of each beam beyond its error sources: a floor that keeps a ping's innovation
#: covariance well conditioned when every source is configured away (1 mm standard deviation).
BEAM_VARIANCE_FLOOR: Final = 1e-6

#: Beams in the running median of the spike test (the beam and two on each side in the fan).
SPIKE_WINDOW: Final = 5


#: Robust deviations (1.4826 × the median absolute deviation) a spike must exceed as well.
SPIKE_SIGMAS: Final = 4.0


def spikes(depths: np.ndarray, threshold: float) -> np.ndarray:
    """``(B,)`` mask of the beams whose depth (m) differs from the median of the
    ``SPIKE_WINDOW`` beams around it in fan order by more than ``threshold`` (m) and by more
    than ``SPIKE_SIGMAS`` robust deviations of those differences over the ping
    (docs/multibeam.md §10).

    Neighbouring beams see neighbouring seabed, so a gross range error stands out against
    them whatever the filter's estimate; a median of five tolerates two bad beams in a row.
    Where the fan samples the relief coarsely (wide beam spacing over rough seabed) the
    differences are large for every beam, and the robust deviation keeps the test from taking
    relief for spikes. The window is cut at the ends of the fan (edge beams are compared with
    the nearest five).
    """
    b = depths.shape[0]
    h = SPIKE_WINDOW // 2
    start = np.clip(np.arange(b) - h, 0, b - SPIKE_WINDOW)
    idx = start[:, None] + np.arange(SPIKE_WINDOW)[None, :]
    dev = np.abs(depths - np.median(depths[idx], axis=1))
    scale = 1.4826 * float(np.median(dev))
    return dev > max(threshold, SPIKE_SIGMAS * scale)


#: Attitude samples kept for the nearest-in-time look-up.
ATTITUDE_BUFFER: Final = 2000

#: Vehicle depths kept to interpolate a sounding's vehicle depth.
VEHICLE_DEPTH_BUFFER: Final = 64


def _default(name: str) -> object:
    value = VEHICLE_PARAMETERS[name].default
    return tuple(value) if isinstance(value, list) else value


@dataclass(frozen=True)
class VehicleConfig:
    """Validated configuration of :class:`VehicleInputs`; field names are the node's parameter
    names (:data:`wiener_mapping.params.VEHICLE_PARAMETERS`, docs/parameters.md)."""

    motion_input: str = _default('motion_input')  # type: ignore[assignment]
    sonar_input: str = _default('sonar_input')  # type: ignore[assignment]
    vehicle_depth_input: str = _default('vehicle_depth_input')  # type: ignore[assignment]
    heading_variance: float = _default('heading_variance')  # type: ignore[assignment]
    heading_correlation_time: float = _default('heading_correlation_time')  # type: ignore[assignment]
    heading_max_age: float = _default('heading_max_age')  # type: ignore[assignment]
    water_density: float = _default('water_density')  # type: ignore[assignment]
    atmospheric_pressure: float = _default('atmospheric_pressure')  # type: ignore[assignment]
    vehicle_depth_variance: float = _default('vehicle_depth_variance')  # type: ignore[assignment]
    vehicle_depth_slop: float = _default('vehicle_depth_slop')  # type: ignore[assignment]
    multibeam_range_variance: float = _default('multibeam_range_variance')  # type: ignore[assignment]
    multibeam_angle_variance: float = _default('multibeam_angle_variance')  # type: ignore[assignment]
    multibeam_max_beams: int = _default('multibeam_max_beams')  # type: ignore[assignment]
    multibeam_spike_threshold: float = _default('multibeam_spike_threshold')  # type: ignore[assignment]

    def __post_init__(self) -> None:
        as_choice(self.motion_input, 'motion_input', MOTION_INPUTS)
        as_choice(self.sonar_input, 'sonar_input', SONAR_INPUTS)
        as_choice(self.vehicle_depth_input, 'vehicle_depth_input', VEHICLE_DEPTH_INPUTS)
        for name in ('heading_variance', 'heading_correlation_time', 'vehicle_depth_slop',
                     'multibeam_range_variance', 'multibeam_angle_variance',
                     'atmospheric_pressure', 'multibeam_spike_threshold'):
            as_real(getattr(self, name), name, minimum=0.0)
        for name in ('heading_max_age', 'water_density', 'vehicle_depth_variance'):
            as_real(getattr(self, name), name, minimum=0.0, open_minimum=True)
        as_int(self.multibeam_max_beams, 'multibeam_max_beams', 1)

    @property
    def needs_attitude(self) -> bool:
        """Whether an attitude input (IMU, or the odometry's orientation) is needed."""
        return self.motion_input == 'body_twist' or self.sonar_input == 'multibeam'


def quaternion_matrix(x: float, y: float, z: float, w: float) -> np.ndarray:
    """The rotation matrix (3×3) of a unit quaternion ``(x, y, z, w)`` (body to map, ENU)."""
    return np.array([
        [1.0 - 2.0 * (y * y + z * z), 2.0 * (x * y - z * w), 2.0 * (x * z + y * w)],
        [2.0 * (x * y + z * w), 1.0 - 2.0 * (x * x + z * z), 2.0 * (y * z - x * w)],
        [2.0 * (x * z - y * w), 2.0 * (y * z + x * w), 1.0 - 2.0 * (x * x + y * y)]])


def quaternion_yaw(x: float, y: float, z: float, w: float) -> float:
    """Yaw (rad, ENU: 0 east, counter-clockwise; REP-103) of a unit quaternion."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """The quaternion ``(x, y, z, w)`` of a rotation by ``yaw`` (rad) about z."""
    return 0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw)


def pressure_depth(pressure: float, atmospheric: float, density: float) -> float:
    """Depth (m, positive down) of an absolute pressure (Pa): ``(p − p_atm)/(ρ g)``."""
    return (pressure - atmospheric) / (density * STANDARD_GRAVITY)


def planar_variance(cov2: np.ndarray | None) -> float:
    """The largest eigenvalue of a 2×2 velocity covariance (m²/s², rotation invariant), 0 when
    it is missing, non-finite or not positive (REP: 0 or −1 mean unknown)."""
    if cov2 is None:
        return 0.0
    c = np.asarray(cov2, dtype=float)
    if c.shape != (2, 2) or not np.isfinite(c).all():
        return 0.0
    w = np.linalg.eigvalsh(0.5 * (c + c.T))
    return float(w[-1]) if w[-1] > 0.0 else 0.0


class VehicleInputs:
    """Converts vehicle inputs into the mapper's samples (see the module docstring).

    Args:
        mapper: the pipeline the converted samples are offered to.
        config: a :class:`VehicleConfig`.
        queue_size: messages held per input while a sounding waits for its vehicle depth.

    Every ``add_*`` method returns the mapper's updates the input released. Thread safety as
    for the mapper: one internal lock serializes the calls.
    """

    def __init__(self, mapper: OnlineMapper, config: VehicleConfig | None = None,
                 queue_size: int = 50) -> None:
        self.mapper = mapper
        self.config = VehicleConfig() if config is None else config
        if self.config.sonar_input == 'multibeam' and not isinstance(mapper.model,
                                                                       PointSetModel):
            # the ping update needs the moments of shifted points in closed form
            # (docs/multibeam.md §2, §7): every built-in map model has them
            msg = (f"sonar_input: 'multibeam' needs a map model with point-set moments "
                   f"(got {type(mapper.model).__name__})")
            raise ValidationError(msg)
        self._lock = threading.RLock()
        self.received = dict.fromkeys(REJECTIONS, 0)
        self.rejected = {s: dict.fromkeys(r, 0) for s, r in REJECTIONS.items()}
        self._att_stamps: deque[int] = deque(maxlen=ATTITUDE_BUFFER)
        self._att: deque[tuple[np.ndarray, float, float]] = deque(maxlen=ATTITUDE_BUFFER)
        #: Body velocities and pings waiting for an attitude at or after their stamp.
        self._pending: deque[tuple[int, object]] = deque()
        self._newest_ns = 0
        self._last_body_ns: int | None = None
        self._odom_prev: tuple[int, float, float] | None = None
        self._vertical = ApproximateTimeMatcher(
            2, queue_size, round(self.config.vehicle_depth_slop * NS_PER_S))
        #: accepted vehicle depths ``(stamp, depth)`` in stamp order, for the interpolation
        self._depth_stamps: deque[int] = deque(maxlen=VEHICLE_DEPTH_BUFFER)
        self._depths: deque[float] = deque(maxlen=VEHICLE_DEPTH_BUFFER)

    # -- attitude ---------------------------------------------------------------------------

    def add_attitude(self, stamp_ns: int, quaternion: object,
                     yaw_variance: float = 0.0) -> list[EstimateUpdate]:
        """Offer one attitude (``sensor_msgs/Imu`` orientation, ENU, REP-145); returns the
        updates of the velocities and pings that waited for it.

        ``yaw_variance`` (rad²) is used when finite and > 0, otherwise ``heading_variance``.
        """
        with self._lock:
            self._store_attitude(stamp_ns, quaternion, yaw_variance)
            return self._drain()

    def _store_attitude(self, stamp_ns: int, quaternion: object, yaw_variance: float) -> None:
        self.received['attitude'] += 1
        q = np.asarray(quaternion, dtype=float).reshape(4)
        reason = None
        if stamp_ns <= 0:
            reason = 'zero_stamp'
        elif not np.isfinite(q).all():
            reason = 'non_finite'
        elif abs(float(q @ q) - 1.0) > 1e-3:
            reason = 'not_unit'
        if reason is not None:
            self.rejected['attitude'][reason] += 1
            return
        var = yaw_variance if math.isfinite(yaw_variance) and yaw_variance > 0.0 else \
            self.config.heading_variance
        stamp = int(stamp_ns)
        if self._att_stamps and stamp <= self._att_stamps[-1]:
            # out of order or a time jump: keep the buffer sorted by starting over
            if stamp < self._att_stamps[-1] - round(self.config.heading_max_age * NS_PER_S):
                self._att_stamps.clear()
                self._att.clear()
                self._newest_ns = 0
            else:
                return
        self._att_stamps.append(stamp)
        self._newest_ns = max(self._newest_ns, stamp)
        self._att.append((quaternion_matrix(*q.tolist()), quaternion_yaw(*q.tolist()),
                          float(var)))

    def attitude_at(self, stamp_ns: int) -> tuple[np.ndarray, float] | None:
        """``(R, yaw variance)`` at ``stamp_ns``: between two attitude samples the yaw is
        interpolated linearly (shortest way round; roll and pitch of the nearer sample), outside
        them the nearest sample holds; None when the nearest is further than
        ``heading_max_age``."""
        stamps = self._att_stamps
        if not stamps:
            return None
        i = bisect_left(stamps, stamp_ns)
        best = None
        for j in (i - 1, i):
            if 0 <= j < len(stamps):
                d = abs(stamps[j] - stamp_ns)
                if best is None or d < best[0]:
                    best = (d, j)
        assert best is not None
        if best[0] > self.config.heading_max_age * NS_PER_S:
            return None
        R, yaw, var = self._att[best[1]]
        if 0 < i < len(stamps) and stamps[i] != stamp_ns:
            (_, y0, _), (_, y1, _) = self._att[i - 1], self._att[i]
            a = (stamp_ns - stamps[i - 1]) / (stamps[i] - stamps[i - 1])
            d = math.remainder(y1 - y0, 2.0 * math.pi)
            turn = y0 + a * d - yaw
            c, s_ = math.cos(turn), math.sin(turn)
            R = np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]]) @ R
        return R, var

    def _wait_for_attitude(self, stamp: int, work: object) -> list[EstimateUpdate]:
        """Queue ``work(attitude or None)`` until an attitude at or after ``stamp`` arrived (or
        ``heading_max_age`` of newer data passed), so a heading is never taken from a sample
        older than the velocity or ping while a newer one is on its way."""
        self._pending.append((stamp, work))
        self._newest_ns = max(self._newest_ns, stamp)
        return self._drain()

    def _drain(self) -> list[EstimateUpdate]:
        out: list[EstimateUpdate] = []
        wait = round(self.config.heading_max_age * NS_PER_S)
        while self._pending:
            stamp, work = self._pending[0]
            ready = bool(self._att_stamps) and self._att_stamps[-1] >= stamp
            if not ready and self._newest_ns - stamp <= wait:
                break
            self._pending.popleft()
            out += work(self.attitude_at(stamp))  # type: ignore[operator]
        return out

    # -- motion -----------------------------------------------------------------------------

    def add_body_velocity(self, stamp_ns: int, vx: float, vy: float,
                          covariance: np.ndarray | None = None,
                          frame_id: str = '') -> list[EstimateUpdate]:
        """Offer one body-frame velocity (m/s; DVL ``TwistWithCovarianceStamped`` or
        ``TwistStamped``); ``covariance`` is its 2×2 linear x/y block (m²/s²) or None.

        The sample offered to the mapper carries ``frame_id`` as given: set ``velocity_frame``
        to the DVL's frame to check it.
        """
        with self._lock:
            self.received['body_velocity'] += 1
            reason = None
            if stamp_ns <= 0:
                reason = 'zero_stamp'
            elif not (math.isfinite(vx) and math.isfinite(vy)):
                reason = 'non_finite'
            if reason is not None:
                self.rejected['body_velocity'][reason] += 1
                return []
            stamp = int(stamp_ns)
            h = self._period(stamp)
            dvl_var = planar_variance(covariance)

            def work(att: tuple[np.ndarray, float] | None) -> list[EstimateUpdate]:
                if att is None:
                    self.rejected['body_velocity']['no_attitude'] += 1
                    return []
                R, yaw_var = att
                c, s = R[0, 0], R[1, 0]           # heading direction of the body x axis
                norm = math.hypot(c, s) or 1.0
                c, s = c / norm, s / norm
                q = self._heading_density(yaw_var, vx * vx + vy * vy, h) + dvl_var * h
                return self.mapper.add(VelocitySample(stamp, c * vx - s * vy, s * vx + c * vy,
                                                      frame_id, q))

            return self._wait_for_attitude(stamp, work)

    def _period(self, stamp: int) -> float:
        """Time since the previous motion sample (s; 0 for the first)."""
        last, self._last_body_ns = self._last_body_ns, stamp
        if last is None or stamp <= last:
            return 0.0
        return (stamp - last) / NS_PER_S

    def _heading_density(self, yaw_var: float, speed2: float, h: float) -> float:
        """``σψ² |v|² max(h, 2τψ)`` (m²/s): the heading error's process-noise density
        (docs/vehicle.md §2)."""
        return yaw_var * speed2 * max(h, 2.0 * self.config.heading_correlation_time)

    def add_odometry(self, stamp_ns: int, x: float, y: float, quaternion: object,
                     twist_covariance: np.ndarray | None = None,
                     frame_id: str = '') -> list[EstimateUpdate]:
        """Offer one ``nav_msgs/Odometry``: position ``(x, y)`` (m) in its (odom) frame, whose
        axes are taken as the map's; orientation (also an attitude); the 2×2 linear block of its
        twist covariance (m²/s², body frame) or None."""
        with self._lock:
            self.received['odometry'] += 1
            q = np.asarray(quaternion, dtype=float).reshape(4)
            stamp = int(stamp_ns)
            reason = None
            if stamp <= 0:
                reason = 'zero_stamp'
            elif not (math.isfinite(x) and math.isfinite(y)):
                reason = 'non_finite'
            elif self._odom_prev is not None and stamp <= self._odom_prev[0]:
                if stamp < self._odom_prev[0] - round(self.config.heading_max_age * NS_PER_S):
                    self._odom_prev = None      # a time jump: start over (the mapper resets)
                else:
                    reason = 'not_increasing'
            if reason is not None:
                self.rejected['odometry'][reason] += 1
                return []
            prev, self._odom_prev = self._odom_prev, (stamp, float(x), float(y))
            out = []
            if np.isfinite(q).all() and abs(float(q @ q) - 1.0) <= 1e-3:
                self._store_attitude(stamp, q, 0.0)
                out = self._drain()
        if prev is None:
            return out
        h = (stamp - prev[0]) / NS_PER_S
        vx, vy = (x - prev[1]) / h, (y - prev[2]) / h
        density = planar_variance(twist_covariance) * h
        return out + self.mapper.add(VelocitySample(prev[0], vx, vy, frame_id, density))

    # -- vehicle depth and soundings --------------------------------------------------------

    def add_pressure(self, stamp_ns: int, pressure: float,
                     variance: float = 0.0) -> list[EstimateUpdate]:
        """Offer one absolute pressure (Pa, ``sensor_msgs/FluidPressure``; ``variance`` in Pa²,
        0: unknown) as a vehicle depth (docs/vehicle.md §3)."""
        cfg = self.config
        scale = cfg.water_density * STANDARD_GRAVITY
        depth = pressure_depth(pressure, cfg.atmospheric_pressure, cfg.water_density)
        var = variance / (scale * scale) if math.isfinite(variance) and variance > 0 else 0.0
        return self.add_vehicle_depth(stamp_ns, depth, var)

    def add_vehicle_depth(self, stamp_ns: int, depth: float,
                          variance: float = 0.0) -> list[EstimateUpdate]:
        """Offer one vehicle depth below the datum (m, positive down; ``variance`` m², 0 or
        invalid: ``vehicle_depth_variance``)."""
        with self._lock:
            self.received['vehicle_depth'] += 1
            if stamp_ns <= 0:
                self.rejected['vehicle_depth']['zero_stamp'] += 1
                return []
            if not math.isfinite(depth):
                self.rejected['vehicle_depth']['non_finite'] += 1
                return []
            var = variance if math.isfinite(variance) and variance > 0.0 else \
                self.config.vehicle_depth_variance
            stamp = int(stamp_ns)
            if self._depth_stamps and stamp <= self._depth_stamps[-1]:
                # out of order or a jump back: keep the buffer sorted by starting over
                self._depth_stamps.clear()
                self._depths.clear()
            self._depth_stamps.append(stamp)
            self._depths.append(float(depth))
            return self._release(self._vertical.add(1, stamp, (float(depth), float(var))))

    def vehicle_depth_at(self, stamp_ns: int, nearest: float) -> float:
        """The vehicle depth (m) at ``stamp_ns``: linear between the two buffered vehicle depths
        around it, else ``nearest`` (the one the matcher paired the sounding with).

        The matcher pairs a sounding with the vehicle depth nearest in stamp; a vehicle that
        climbs or dives at ``ż`` m/s then makes an error of up to ``ż`` times half the
        sampling period, shared by every beam of a ping, which a multibeam turns into a
        position error through the seabed slope (docs/vehicle.md §3). The interpolation
        leaves the curvature of the depth between two samples.
        """
        stamps = self._depth_stamps
        i = bisect_left(stamps, stamp_ns)
        if 0 < i < len(stamps):
            t0, t1 = stamps[i - 1], stamps[i]
            a = (stamp_ns - t0) / (t1 - t0)
            return (1.0 - a) * self._depths[i - 1] + a * self._depths[i]
        return nearest

    def add_altitude(self, sample: DepthSample, *, shed: bool = False) -> list[EstimateUpdate]:
        """Offer one altitude (``sensor_msgs/Range`` from the vehicle to the seabed): with a
        vehicle-depth input it waits for the vehicle depth nearest in stamp and becomes the
        reading ``vehicle depth + altitude`` (variances added, the limits shifted alike).
        ``shed`` as for :meth:`OnlineMapper.add_depth` (without a vehicle-depth input; a
        reading paired with a vehicle depth is never shed)."""
        if self.config.vehicle_depth_input == 'none':
            return self.mapper.add(sample, shed=shed)
        with self._lock:
            self.received['altitude'] += 1
            if sample.stamp_ns <= 0 or range_rejection(sample.range, sample.min_range,
                                                       sample.max_range) is not None:
                # the mapper counts the reason, with the unshifted limits
                return self.mapper.add(sample)
            return self._release(self._vertical.add(0, int(sample.stamp_ns), sample))

    def add_returns(self, stamp_ns: int, points: np.ndarray,
                    frame_id: str = '', *, shed: bool = False) -> list[EstimateUpdate]:
        """Offer the returns of one multibeam ping: ``points`` ``(B, 3)`` in the sonar frame
        (m, REP-103 axes, z up; a return below the sonar has z < 0), rotated by the attitude
        nearest in time (docs/multibeam.md §1). ``shed`` as for :meth:`add_altitude`."""
        with self._lock:
            self.received['ping'] += 1
            stamp = int(stamp_ns)
            if stamp <= 0:
                self.rejected['ping']['zero_stamp'] += 1
                return []
            pts = np.asarray(points, dtype=float).reshape(-1, 3)

            def work(att: tuple[np.ndarray, float] | None) -> list[EstimateUpdate]:
                if att is None:
                    self.rejected['ping']['no_attitude'] += 1
                    return []
                beams = self._beams(pts, att)
                if self.config.vehicle_depth_input == 'none':
                    depths, offsets, variances, errors = beams
                    return self.mapper.add(PingSample(stamp, depths, offsets, variances,
                                                      frame_id, errors), shed=shed)
                return self._release(self._vertical.add(0, stamp, (stamp, beams, frame_id)))

            return self._wait_for_attitude(stamp, work)

    def _beams(self, p: np.ndarray, att: tuple[np.ndarray, float]
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, PingErrors]:
        """Depths below the sonar, offsets (map frame), variances and error sources of the
        valid returns (docs/multibeam.md §1, §4), counting the dropped ones."""
        cfg = self.config
        R, yaw_var = att
        self.received['beams'] += int(p.shape[0])
        finite = np.isfinite(p).all(axis=1)
        q = p[finite] @ R.T
        drop = -q[:, 2]
        below = drop > 0.0
        self.rejected['beams']['non_finite'] += int((~finite).sum())
        self.rejected['beams']['above_sonar'] += int((~below).sum())
        q, drop = q[below], drop[below]
        if cfg.multibeam_spike_threshold > 0.0 and drop.shape[0] >= SPIKE_WINDOW:
            ok = ~spikes(drop, cfg.multibeam_spike_threshold)
            self.rejected['beams']['spike'] += int((~ok).sum())
            q, drop = q[ok], drop[ok]
        n = q.shape[0]
        if n > cfg.multibeam_max_beams:
            keep = np.unique(np.round(np.linspace(0, n - 1, cfg.multibeam_max_beams)).astype(int))
            self.rejected['beams']['decimated'] += n - keep.size
            q, drop = q[keep], drop[keep]
        n = q.shape[0]
        offsets = np.ascontiguousarray(q[:, :2])
        unit = q / np.maximum(np.linalg.norm(q, axis=1), 1e-300)[:, None]
        # per-beam sources: the range error along the beam, the pointing error about the
        # vehicle's forward axis (across the fan)
        s_r = math.sqrt(cfg.multibeam_range_variance)
        s_a = math.sqrt(cfg.multibeam_angle_variance)
        turn = np.cross(R[:, 0], q)
        beam_depth = np.stack([-s_r * unit[:, 2], s_a * turn[:, 2]], axis=1)
        beam_offset = np.stack([-s_r * unit[:, :2], s_a * turn[:, :2]], axis=2)
        # shared source: the heading error turns every footprint about the vehicle
        s_h = math.sqrt(yaw_var)
        shared_offset = (s_h * np.stack([offsets[:, 1], -offsets[:, 0]], axis=1))[:, :, None]
        errors = PingErrors(beam_depth, beam_offset, np.zeros((n, 1)), shared_offset)
        var = np.full(n, BEAM_VARIANCE_FLOOR)
        return drop, offsets, var, errors

    def _release(self, pairs: list[tuple[object, ...]]) -> list[EstimateUpdate]:
        """Offer the soundings the vertical matcher paired with a vehicle depth."""
        out: list[EstimateUpdate] = []
        for sounding, (z, z_var) in pairs:  # type: ignore[misc]
            if isinstance(sounding, DepthSample):
                s = sounding
                z = self.vehicle_depth_at(s.stamp_ns, z)
                var = s.variance if math.isfinite(s.variance) and s.variance > 0 else \
                    self.mapper.config.measurement_variance
                out += self.mapper.add(DepthSample(s.stamp_ns, s.range + z, var + z_var,
                                                   s.min_range + z, s.max_range + z, s.frame_id))
            else:
                stamp, (drop, offsets, var, errors), frame = sounding  # type: ignore[misc]
                z = self.vehicle_depth_at(stamp, z)
                # the vehicle-depth error is one more source shared by every beam
                n = drop.shape[0]
                errors = PingErrors(errors.beam_depth, errors.beam_offset,
                                    np.concatenate([errors.shared_depth,
                                                    np.full((n, 1), math.sqrt(z_var))], axis=1),
                                    np.concatenate([errors.shared_offset,
                                                    np.zeros((n, 2, 1))], axis=2))
                out += self.mapper.add(PingSample(stamp, drop + z, offsets, var, frame, errors))
        return out

    def drops(self) -> dict[str, dict[str, int]]:
        """Drops of the vertical matcher: ``{'sounding': {...}, 'vehicle_depth': {...}}``."""
        with self._lock:
            d = self._vertical.drops
            return {'sounding': dict(d[0]), 'vehicle_depth': dict(d[1])}

    def reset(self) -> None:
        """Forget buffered attitudes, the previous odometry pose and queued soundings."""
        with self._lock:
            self._att_stamps.clear()
            self._att.clear()
            self._last_body_ns = None
            self._odom_prev = None
            self._pending.clear()
            self._newest_ns = 0
            self._vertical.reset()
            self._depth_stamps.clear()
            self._depths.clear()


__all__ = ['MOTION_INPUTS', 'REJECTIONS', 'SONAR_INPUTS', 'STANDARD_GRAVITY',
           'VEHICLE_DEPTH_INPUTS', 'VehicleConfig', 'VehicleInputs', 'planar_variance',
           'pressure_depth', 'quaternion_matrix', 'quaternion_yaw', 'yaw_quaternion']
