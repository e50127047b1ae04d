"""ROS 2 survey simulator node: publishes velocity, sonar depth and ground truth in sim time.

A thin adapter over :class:`wiener_mapping_sim.trajectories.SurveySimulator`: the node reads and
validates its parameters, ticks the simulator against absolute wall time (scaled by
``speed_factor``) and converts each tick into messages. All simulation maths live in
``trajectories.py``.

Topics (names are relative, so they resolve to ``/auv/...`` in the root namespace):

* ``auv/velocity`` (geometry_msgs/TwistStamped, frame ``map_frame``): measured planar velocity
  ``v(t_k)`` in the ENU map frame, m/s. It holds from its stamp until the next one, i.e. the
  displacement over ``[t_k, t_{k+1})`` is ``v(t_k)·dt`` plus process noise.
* ``auv/sonar/depth`` (sensor_msgs/Range, frame ``sonar_frame``): depth below the vehicle in
  metres (positive), ``variance = sonar_variance``, stamped with the (jittered) ping time.
  Readings that noise or outliers push outside ``[min_range, max_range]`` are ``-inf``/``+inf``
  (REP-117).
* ``auv/ground_truth/pose`` (geometry_msgs/PoseStamped, frame ``map_frame``): true position at
  the velocity stamps; orientation is not simulated (identity).
* ``auv/ground_truth/theta``, ``auv/ground_truth/frequencies``, ``auv/ground_truth/prior_box``
  (std_msgs/Float64MultiArray, reliable + transient-local): true θ (K), the frequencies (K × 2,
  rad/m) and, when known, the matching prior box (2 × K: lower, upper). Not published for
  ``seabed: real`` (a gridded elevation model, ``terrain_*``: it has no coefficients).
* ``auv/ground_truth/seabed`` (sensor_msgs/PointCloud2, frame ``map_frame``, float32 x, y, z,
  reliable + transient-local), ``seabed: real`` only: the true depth (z, m, positive down) at
  every node of the rescaled grid, row by row in y then x; its bicubic interpolant is the
  seabed the pings measure (docs/real_seabed.md §1).
* ``/clock`` (rosgraph_msgs/Clock) at every tick when ``publish_clock`` is true.

With ``vehicle_sensors`` (docs/vehicle.md §5: terrain following at ``altitude``, heading along
the track, :class:`~wiener_mapping_sim.trajectories.VehicleSimulator`), also:

* ``auv/dvl/twist`` (geometry_msgs/TwistWithCovarianceStamped, frame ``base_frame``): the
  measured velocity in the body frame, covariance ``dvl_variance`` on linear x, y;
* ``auv/imu`` (sensor_msgs/Imu, frame ``base_frame``): orientation with the measured yaw
  (``heading_std`` noise), ``orientation_covariance`` yaw entry ``heading_std²``; no angular
  velocity or acceleration (covariance[0] = -1);
* ``auv/odometry`` (nav_msgs/Odometry, frame ``odom``, child ``base_frame``): the dead-reckoned
  pose (integrated measured velocity, measured yaw) and the body twist;
* ``auv/altimeter`` (sensor_msgs/Range, frame ``sonar_frame``): range from the vehicle to the
  seabed, at the sonar pings;
* ``auv/pressure`` (sensor_msgs/FluidPressure): absolute pressure of the vehicle depth, Pa;
* ``auv/multibeam/points`` (sensor_msgs/PointCloud2, frame ``multibeam_frame``, float32
  x, y, z) when ``multibeam_beams`` > 0: the beam returns in the sonar frame at the pings
  (NaN for a beam without a return);
* ``auv/ground_truth/vehicle_depth`` (geometry_msgs/PoseStamped, z = -depth).

Run::

    sim_node --ros-args --params-file config/sim.yaml -p speed_factor:=20.0
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from builtin_interfaces.msg import Time as TimeMsg
from geometry_msgs.msg import PoseStamped, TwistStamped, TwistWithCovarianceStamped
from nav_msgs.msg import Odometry
from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import FluidPressure, Imu, PointCloud2, PointField, Range
from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from wiener_mapping.errors import ValidationError
from wiener_mapping.ros.params import ParamSpec
from wiener_mapping.ros.params import declare as declare_parameter
from wiener_mapping.ros.runner import EXIT_CONFIG_ERROR, NodeRunner, run_node, usage_text
from wiener_mapping_sim.terrain import GriddedSeabed, make_terrain
from wiener_mapping_sim.trajectories import (
    SEABED_KINDS,
    TRAJECTORY_KINDS,
    Seabed,
    SurveySimulator,
    Tick,
    VehicleSimulator,
    VehicleTick,
    VelocityProfile,
    check_ranges_representable,
    make_seabed,
    make_velocity_profile,
)

NODE_NAME = 'sim_node'

_NS = 1_000_000_000
# Ticks processed per loop iteration at most, so a lagging simulator still services the executor.
_MAX_TICKS_PER_ITERATION = 200
# Wall-clock lag (s) after which the node warns that it cannot keep up with speed_factor.
_LAG_WARN_SEC = 1.0


#: Seabeds of the node: the Fourier seabeds of :func:`make_seabed` and ``'real'``, a gridded
#: elevation model rescaled to survey scale (:func:`~wiener_mapping_sim.terrain.make_terrain`).
SIM_SEABEDS = (*SEABED_KINDS, 'real')

#: Parameter specification (default, unit, meaning, range, choices): the estimator node's type.
ParameterSpec = ParamSpec


#: Every parameter of the node. The default's Python type is the parameter type; ``None`` means
#: a double array without a default value.
PARAMETERS: dict[str, ParameterSpec] = {
    'velocity_rate_hz': ParameterSpec(
        10.0, 'Hz', 'velocity / ground-truth publish rate = base tick', low=0.1, high=1000.0),
    'sonar_rate_hz': ParameterSpec(
        10.0, 'Hz', 'sonar ping rate, independent of the velocity rate', low=0.01, high=1000.0),
    'sonar_jitter_sec': ParameterSpec(
        0.0, 's', 'ping times jitter uniformly by +-this relative to the velocity stream '
        '(below half a ping period)', low=0.0, high=10.0),
    'speed_factor': ParameterSpec(
        1.0, '', 'sim seconds per wall second (20 = 20x faster than real time)', low=0.01,
        high=1000.0),
    'start_time_sec': ParameterSpec(
        0.0, 's', 'sim time of the first tick; 0 = wall time at startup (stamps are never zero)',
        low=0.0, high=4.0e9),
    'duration_sec': ParameterSpec(
        0.0, 's', 'sim seconds after which the node stops and exits with 0; 0 = run forever',
        low=0.0, high=1.0e9),
    'wait_for_subscribers': ParameterSpec(
        0, 'subscribers', 'before the first tick, wait until auv/velocity and auv/sonar/depth each '
        'have this many subscribers (0 = start at once), so a consumer sees the survey from its '
        'first ping', low=0, high=100),
    'wait_for_ground_truth_subscribers': ParameterSpec(
        0, 'subscribers', 'also wait until auv/ground_truth/pose has this many subscribers, so '
        'an evaluator sees the truth from the first tick (0 = do not wait)', low=0, high=100),
    'wait_for_subscribers_timeout_sec': ParameterSpec(
        30.0, 's', 'longest wait for wait_for_subscribers (wall seconds); then start anyway with '
        'a warning', low=0.0, high=3600.0),
    'publish_clock': ParameterSpec(
        False, '', 'publish rosgraph_msgs/Clock on /clock at every tick'),
    'qos_depth': ParameterSpec(
        1000, 'messages', 'history depth of the reliable publishers (10 s of a stream '
        'at 10× speed: room for a subscriber that stalls)', low=1, high=10000),
    'map_frame': ParameterSpec(
        'map', '', 'frame of velocity and ground-truth pose (ENU)'),
    'sonar_frame': ParameterSpec(
        'sonar', '', 'frame of the Range messages'),
    'trajectory': ParameterSpec(
        'lawnmower', '', 'velocity profile', choices=TRAJECTORY_KINDS),
    'multisine_amplitude': ParameterSpec(
        4.5, 'm/s', 'multisine amplitude A (thesis: 4.5)', low=1e-06, high=1000.0),
    'lawnmower_leg_length': ParameterSpec(
        40.0, 'm', 'lawnmower rectangle extent along x', low=1e-3, high=1e6),
    'lawnmower_leg_spacing': ParameterSpec(
        2.3, 'm', 'distance between legs; keep it incommensurate with the seabed periods '
        '(not 3 m for a 6 m period)', low=1e-3, high=1e6),
    'lawnmower_n_legs': ParameterSpec(
        10, '', 'number of legs', low=1, high=100000),
    'lawnmower_speed': ParameterSpec(
        1.5, 'm/s', 'lawnmower along-track speed', low=1e-3, high=100.0),
    'random_walk_speed': ParameterSpec(
        1.5, 'm/s', 'random walk mean speed', low=1e-3, high=100.0),
    'random_walk_speed_std': ParameterSpec(
        0.3, 'm/s', 'random walk speed standard deviation', low=0.0, high=100.0),
    'random_walk_turn_rate_std': ParameterSpec(
        0.1, 'rad/s', 'random walk heading-rate standard deviation', low=0.0, high=10.0),
    'random_walk_correlation_time': ParameterSpec(
        10.0, 's', 'random walk OU time constant', low=1e-3, high=1e6),
    'random_walk_max_acceleration': ParameterSpec(
        0.5, 'm/s^2', 'random walk speed-change limit', low=1e-06, high=100.0),
    'initial_position': ParameterSpec(
        [0.0, 0.0], 'm', 'true start position [x, y] (lawnmower: SW corner of the rectangle)'),
    'seabed': ParameterSpec(
        'survey', '', "'survey' (40 m mean depth, positive), 'thesis' (theta ~ U[2,8]^11, "
        "negative depths), 'explicit' (theta) or 'real' (a gridded elevation model, terrain_*; "
        "docs/real_seabed.md §1)", choices=SIM_SEABEDS),
    'theta': ParameterSpec(
        None, 'm', "the 11 coefficients for seabed 'explicit' (thesis frequencies)"),
    'seed': ParameterSpec(
        0, '', 'random seed of seabed, trajectory and noise', low=0, high=2**31 - 1),
    'survey_mean_depth': ParameterSpec(
        40.0, 'm', "theta_0 of seabed 'survey'", low=1e-3, high=1.1e4),
    'survey_relief_min': ParameterSpec(
        0.2, 'm', "lower bound of theta_1..N of seabed 'survey'", low=0.0, high=1000.0),
    'survey_relief_max': ParameterSpec(
        0.8, 'm', "upper bound of theta_1..N of seabed 'survey'", low=0.0, high=1000.0),
    'terrain_source': ParameterSpec(
        'jacksboro', '', "seabed 'real': jacksboro or topobathy (matplotlib's sample elevation "
        "models), fractal (a Matern-3/2 field drawn with seed) or the path of a .npz / netCDF "
        "grid"),
    'terrain_array': ParameterSpec(
        '', '', "seabed 'real' from a file: the array (netCDF variable) holding the elevations; "
        "empty = the only 2-D one"),
    'terrain_window_row': ParameterSpec(
        0, 'cells', "seabed 'real': grid row of the south-west corner of the window used",
        low=0, high=10**7),
    'terrain_window_col': ParameterSpec(
        0, 'cells', "seabed 'real': grid column of that corner", low=0, high=10**7),
    'terrain_cell_size': ParameterSpec(
        1.0, 'm', "seabed 'real': metres per grid cell", low=1e-3, high=1e4),
    'terrain_relief_std': ParameterSpec(
        1.5, 'm', "seabed 'real': standard deviation of the depth over terrain_box",
        low=1e-3, high=1e4),
    'terrain_mean_depth': ParameterSpec(
        40.0, 'm', "seabed 'real': mean depth over terrain_box", low=1e-3, high=1.1e4),
    'terrain_box': ParameterSpec(
        None, 'm', "seabed 'real': area [x_min, x_max, y_min, y_max] over which the relief is "
        "scaled; unset = the lawnmower's rectangle"),
    'terrain_margin': ParameterSpec(
        15.0, 'm', "seabed 'real': terrain kept around terrain_box (the true track leaves the "
        "box by the drift; beyond the grid the edge depth is held)", low=0.0, high=1e5),
    'terrain_length_scale': ParameterSpec(
        8.0, 'm', "seabed 'real', terrain_source fractal: correlation length of the field",
        low=1e-3, high=1e5),
    'allow_negative_ranges': ParameterSpec(
        False, '', 'publish raw depths even if negative or outside [min_range, max_range] '
        '(REP-117-invalid; thesis seabed only)'),
    'process_noise_density': ParameterSpec(
        0.01, 'm^2/s', 'q: true step = v*dt + N(0, q*dt*I)', low=0.0, high=1000.0),
    'sonar_variance': ParameterSpec(
        0.01, 'm^2', 'sonar noise variance (also Range.variance)', low=1e-12, high=1e4),
    'dropout_probability': ParameterSpec(
        0.0, '', 'probability that a ping is lost', low=0.0, high=1.0),
    'outlier_probability': ParameterSpec(
        0.0, '', 'probability that a ping gets an outlier offset', low=0.0, high=1.0),
    'outlier_magnitude': ParameterSpec(
        5.0, 'm', 'outlier offset size (random sign)', low=0.0, high=1e4),
    'min_range': ParameterSpec(
        0.5, 'm', 'Range.min_range (negative only with allow_negative_ranges)', low=-1e5,
        high=1e5),
    'max_range': ParameterSpec(
        200.0, 'm', 'Range.max_range', low=1e-3, high=1e5),
    'field_of_view': ParameterSpec(
        0.1, 'rad', 'Range.field_of_view (beam width)', low=1e-06, high=math.pi),
    'vehicle_sensors': ParameterSpec(
        False, '', 'also publish DVL, IMU, odometry, altimeter, pressure (and multibeam)'),
    'base_frame': ParameterSpec('base_link', '', 'frame of the DVL, IMU and odometry child'),
    'multibeam_frame': ParameterSpec('multibeam', '', 'frame of the multibeam returns'),
    'altitude': ParameterSpec(
        15.0, 'm', 'terrain-following target altitude above the seabed', low=0.1, high=1e4),
    'depth_time_constant': ParameterSpec(
        2.0, 's', 'lag of the vehicle depth behind the terrain', low=1e-3, high=1e6),
    'heading_std': ParameterSpec(
        0.005, 'rad', 'AHRS yaw noise standard deviation', low=0.0, high=1.0),
    'dvl_variance': ParameterSpec(
        1e-4, 'm^2/s^2', 'velocity variance written into the DVL twist covariance', low=0.0,
        high=100.0),
    'pressure_std': ParameterSpec(
        50.0, 'Pa', 'pressure noise standard deviation', low=0.0, high=1e6),
    'water_density': ParameterSpec(
        1025.0, 'kg/m^3', 'water density of the pressure', low=900.0, high=1100.0),
    'atmospheric_pressure': ParameterSpec(
        101325.0, 'Pa', 'pressure at the surface', low=0.0, high=2e5),
    'multibeam_beams': ParameterSpec(
        0, 'beams', 'multibeam beam count (0: none)', low=0, high=4096),
    'multibeam_swath': ParameterSpec(
        2.0 * math.pi / 3.0, 'rad', 'multibeam swath angle', low=0.0, high=3.1),
    'multibeam_range_std': ParameterSpec(
        0.05, 'm', 'multibeam range noise standard deviation', low=0.0, high=100.0),
    'multibeam_angle_std': ParameterSpec(
        0.0035, 'rad', 'multibeam pointing noise standard deviation', low=0.0, high=1.0),
}

@dataclass(frozen=True)
class SimConfig:
    """Validated parameter values of :class:`SimNode` (see :data:`PARAMETERS` for units)."""

    values: dict[str, Any]

    def __getattr__(self, name: str) -> Any:
        try:
            return self.values[name]
        except KeyError:
            raise AttributeError(name) from None


def real_seabed(cfg: SimConfig) -> GriddedSeabed:
    """The seabed ``'real'`` of the node's ``terrain_*`` parameters (docs/real_seabed.md §1).

    The box over which the relief is scaled is ``terrain_box``, or the lawnmower's rectangle
    (``initial_position``, ``lawnmower_leg_length``, ``(lawnmower_n_legs − 1) ·
    lawnmower_leg_spacing``).

    Raises:
        ValidationError: no box (another trajectory without ``terrain_box``), a window that does
            not fit in the grid, an unreadable file.
    """
    if cfg.terrain_box:
        if len(cfg.terrain_box) != 4:
            msg = f'terrain_box: expected [x_min, x_max, y_min, y_max] in metres, got {cfg.terrain_box}'
            raise ValidationError(msg)
        box = tuple(float(v) for v in cfg.terrain_box)
    elif cfg.trajectory == 'lawnmower':
        x0, y0 = (float(v) for v in cfg.initial_position)
        box = (x0, x0 + cfg.lawnmower_leg_length, y0,
               y0 + max(cfg.lawnmower_n_legs - 1, 1) * cfg.lawnmower_leg_spacing)
    else:
        msg = f"terrain_box: seabed 'real' with trajectory {cfg.trajectory!r} needs the box"
        raise ValidationError(msg)
    try:
        return make_terrain(cfg.terrain_source, window=(cfg.terrain_window_row,
                                                        cfg.terrain_window_col),
                            cell_size=cfg.terrain_cell_size, relief_std=cfg.terrain_relief_std,
                            mean_depth=cfg.terrain_mean_depth, box=box,  # type: ignore[arg-type]
                            margin=cfg.terrain_margin, length_scale=cfg.terrain_length_scale,
                            seed=cfg.seed, array=cfg.terrain_array)
    except ValidationError as exc:
        msg = f'terrain_*: {exc}'
        raise ValidationError(msg) from None
    except OSError as exc:
        msg = f'terrain_source: cannot read {cfg.terrain_source!r}: {exc}'
        raise ValidationError(msg) from None


def _stamp(ns: int) -> TimeMsg:
    return TimeMsg(sec=ns // _NS, nanosec=ns % _NS)


def _multiarray(data: np.ndarray, labels: Sequence[str]) -> Float64MultiArray:
    """A row-major Float64MultiArray whose layout names every dimension."""
    msg = Float64MultiArray()
    shape = data.shape
    for i, label in enumerate(labels):
        stride = int(np.prod(shape[i:]))
        msg.layout.dim.append(MultiArrayDimension(label=label, size=int(shape[i]),
                                                  stride=stride))
    msg.data = [float(v) for v in data.ravel()]
    return msg


def _cloud(stamp: TimeMsg, frame: str, points: np.ndarray) -> PointCloud2:
    """An unorganized float32 ``x, y, z`` PointCloud2 of ``(n, 3)`` points (m)."""
    msg = PointCloud2()
    msg.header.stamp = stamp
    msg.header.frame_id = frame
    msg.height, msg.width = 1, int(points.shape[0])
    msg.fields = [PointField(name=n, offset=4 * i, datatype=PointField.FLOAT32, count=1)
                  for i, n in enumerate('xyz')]
    msg.is_bigendian = False
    msg.point_step = 12
    msg.row_step = 12 * msg.width
    data = np.ascontiguousarray(points, dtype='<f4')
    msg.is_dense = bool(np.isfinite(data).all())
    msg.data = data.tobytes()
    return msg


class SimNode(Node):
    """The survey simulator node; see the module docstring for topics and conventions.

    Construction declares and validates every parameter (raising
    :class:`~wiener_mapping.errors.ValidationError` with a one-line message) and publishes the
    latched ground truth. :meth:`start` anchors sim time to wall time; :meth:`publish_due` then
    publishes every tick whose wall deadline has passed.
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        try:
            self.config = self._read_parameters()
            self.seabed, self.simulator = self._build_simulator(self.config)
        except ValidationError:
            self.destroy_node()
            raise
        cfg = self.config
        self._dt = 1.0 / cfg.velocity_rate_hz
        self._wall_period = self._dt / cfg.speed_factor
        self._start_ns = (time.time_ns() if cfg.start_time_sec == 0.0
                          else round(cfg.start_time_sec * _NS))
        self._wall_start: float | None = None
        self._last_lag_warning = -math.inf
        self.finished = False

        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=cfg.qos_depth,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
        latched = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self._pub_velocity = self.create_publisher(TwistStamped, 'auv/velocity', qos)
        self._pub_sonar = self.create_publisher(Range, 'auv/sonar/depth', qos)
        self._pub_pose = self.create_publisher(PoseStamped, 'auv/ground_truth/pose', qos)
        self._pub_theta = self.create_publisher(Float64MultiArray, 'auv/ground_truth/theta',
                                                latched)
        self._pub_freq = self.create_publisher(Float64MultiArray,
                                               'auv/ground_truth/frequencies', latched)
        self._pub_prior = self.create_publisher(Float64MultiArray,
                                                'auv/ground_truth/prior_box', latched)
        self._pub_seabed = self.create_publisher(PointCloud2, 'auv/ground_truth/seabed', latched)
        self._pub_clock = (self.create_publisher(Clock, '/clock', QoSProfile(depth=10))
                           if cfg.publish_clock else None)
        self.vehicle: VehicleSimulator | None = None
        if cfg.vehicle_sensors:
            self.vehicle = self._build_vehicle(cfg, self.simulator)
            self._odom = np.array(cfg.initial_position, dtype=float)
            self._pub_dvl = self.create_publisher(TwistWithCovarianceStamped, 'auv/dvl/twist', qos)
            self._pub_imu = self.create_publisher(Imu, 'auv/imu', qos)
            self._pub_odom = self.create_publisher(Odometry, 'auv/odometry', qos)
            self._pub_alt = self.create_publisher(Range, 'auv/altimeter', qos)
            self._pub_pressure = self.create_publisher(FluidPressure, 'auv/pressure', qos)
            self._pub_vdepth = self.create_publisher(PoseStamped,
                                                     'auv/ground_truth/vehicle_depth', qos)
            self._pub_mb = (self.create_publisher(PointCloud2, 'auv/multibeam/points', qos)
                            if cfg.multibeam_beams else None)
        self._publish_ground_truth()
        self._log_configuration()

    # -- configuration ----------------------------------------------------------------------

    def _declare(self, name: str, spec: ParameterSpec) -> Any:
        value = declare_parameter(self, name, spec)
        return [] if value is None and spec.default is None else value

    def _read_parameters(self) -> SimConfig:
        values = {name: self._declare(name, spec) for name, spec in PARAMETERS.items()}
        if len(values['initial_position']) != 2:
            msg = f'initial_position: expected [x, y] in metres, got {values["initial_position"]}'
            raise ValidationError(msg)
        if values['survey_relief_max'] <= values['survey_relief_min']:
            msg = (f'survey_relief_max: must exceed survey_relief_min '
                   f'({values["survey_relief_min"]} m), got {values["survey_relief_max"]} m')
            raise ValidationError(msg)
        if values['max_range'] <= values['min_range']:
            msg = (f'max_range: must exceed min_range ({values["min_range"]} m), '
                   f'got {values["max_range"]} m')
            raise ValidationError(msg)
        if values['min_range'] < 0 and not values['allow_negative_ranges']:
            msg = (f'min_range: a Range cannot be negative (REP-117), got {values["min_range"]} m;'
                   ' set allow_negative_ranges to publish raw depths')
            raise ValidationError(msg)
        if values['seabed'] != 'explicit' and values['theta']:
            msg = f"theta: only used with seabed 'explicit', but seabed is {values['seabed']!r}"
            raise ValidationError(msg)
        for name in ('map_frame', 'sonar_frame', 'base_frame', 'multibeam_frame'):
            if not values[name]:
                msg = f'{name}: must not be empty'
                raise ValidationError(msg)
        return SimConfig(values)

    @staticmethod
    def _build_vehicle(cfg: SimConfig, simulator: SurveySimulator) -> VehicleSimulator:
        """The vehicle's sensors on ``simulator`` (``vehicle_sensors``, docs/vehicle.md §5)."""
        return VehicleSimulator(
            simulator, altitude=cfg.altitude, depth_time_constant=cfg.depth_time_constant,
            heading_std=cfg.heading_std, pressure_std=cfg.pressure_std,
            water_density=cfg.water_density, atmospheric_pressure=cfg.atmospheric_pressure,
            beams=cfg.multibeam_beams, swath=cfg.multibeam_swath,
            range_std=cfg.multibeam_range_std, angle_std=cfg.multibeam_angle_std)

    @staticmethod
    def _build_simulator(cfg: SimConfig) -> tuple[Seabed | GriddedSeabed, SurveySimulator]:
        options: dict[str, dict[str, float]] = {
            'multisine': {'amplitude': cfg.multisine_amplitude},
            'lawnmower': {'leg_length': cfg.lawnmower_leg_length,
                          'leg_spacing': cfg.lawnmower_leg_spacing,
                          'n_legs': cfg.lawnmower_n_legs, 'speed': cfg.lawnmower_speed},
            'random_walk': {'mean_speed': cfg.random_walk_speed,
                            'speed_std': cfg.random_walk_speed_std,
                            'turn_rate_std': cfg.random_walk_turn_rate_std,
                            'correlation_time': cfg.random_walk_correlation_time,
                            'max_acceleration': cfg.random_walk_max_acceleration},
        }
        try:
            velocity: VelocityProfile = make_velocity_profile(
                cfg.trajectory, seed=cfg.seed, origin=cfg.initial_position,
                **options[cfg.trajectory])
        except ValidationError as exc:
            # the library names its arguments; say which parameter group they come from
            msg = f'{cfg.trajectory}_* parameters: {exc}'
            raise ValidationError(msg) from None
        seabed: Seabed | GriddedSeabed
        if cfg.seabed == 'real':
            seabed = real_seabed(cfg)
            lo, hi = seabed.depth_range()
            if not cfg.allow_negative_ranges and (lo < cfg.min_range or hi > cfg.max_range):
                msg = (f"seabed 'real': depths in [{lo:.2f}, {hi:.2f}] m do not fit in "
                       f"[min_range, max_range] = [{cfg.min_range:g}, {cfg.max_range:g}] m; "
                       'change terrain_mean_depth or terrain_relief_std')
                raise ValidationError(msg)
        else:
            seabed = make_seabed(cfg.seabed, seed=cfg.seed, theta=cfg.theta or None,
                                 mean_depth=cfg.survey_mean_depth,
                                 relief=(cfg.survey_relief_min, cfg.survey_relief_max))
            if not cfg.allow_negative_ranges:
                check_ranges_representable(seabed, cfg.min_range, cfg.max_range)
        try:
            simulator = SurveySimulator(
                velocity, seabed, dt=1.0 / cfg.velocity_rate_hz,  # type: ignore[arg-type]
                process_noise_density=cfg.process_noise_density,
                sonar_rate_hz=cfg.sonar_rate_hz, sonar_variance=cfg.sonar_variance,
                sonar_jitter=cfg.sonar_jitter_sec,
                dropout_probability=cfg.dropout_probability,
                outlier_probability=cfg.outlier_probability,
                outlier_magnitude=cfg.outlier_magnitude,
                initial_position=cfg.initial_position,
                range_limits=None if cfg.allow_negative_ranges else (cfg.min_range,
                                                                     cfg.max_range),
                seed=cfg.seed)
        except ValidationError as exc:
            # name the ROS parameter rather than the library argument
            text = str(exc).replace('sonar_jitter:', 'sonar_jitter_sec:', 1)
            raise ValidationError(text) from None
        return seabed, simulator

    def _log_configuration(self) -> None:
        cfg = self.config
        log = self.get_logger()
        log.info(self.seabed.describe())
        log.info(f'trajectory {cfg.trajectory!r}, velocity {cfg.velocity_rate_hz:g} Hz, sonar '
                 f'{cfg.sonar_rate_hz:g} Hz, speed factor {cfg.speed_factor:g}, sim start '
                 f'{self._start_ns / _NS:.3f} s, duration '
                 f'{cfg.duration_sec:g} s' + (' (forever)' if cfg.duration_sec == 0 else ''))
        if cfg.allow_negative_ranges:
            log.warn('allow_negative_ranges is set: raw depths are published even when negative '
                     'or outside [min_range, max_range], which REP-117 consumers discard')

    def _publish_ground_truth(self) -> None:
        if isinstance(self.seabed, GriddedSeabed):
            # no coefficients: the truth is the grid itself (and the pose topic)
            grid = self.seabed
            ny, nx = grid.depths.shape
            yy, xx = np.meshgrid(grid.origin[1] + grid.cell_size * np.arange(ny),
                                 grid.origin[0] + grid.cell_size * np.arange(nx), indexing='ij')
            nodes = np.stack([xx.ravel(), yy.ravel(), grid.depths.ravel()], axis=1)
            self._pub_seabed.publish(_cloud(_stamp(self._start_ns), self.config.map_frame, nodes))
            return
        msg = _multiarray(np.asarray(self.seabed.theta), ['theta'])
        self._pub_theta.publish(msg)
        self._pub_freq.publish(_multiarray(np.asarray(self.seabed.basis.frequencies),
                                           ['theta', 'axis']))
        prior = self.seabed.prior
        if prior is not None:
            self._pub_prior.publish(_multiarray(np.stack([prior.lower, prior.upper]),
                                                ['bound', 'theta']))

    # -- publishing -------------------------------------------------------------------------

    def start(self, wall_now: float | None = None) -> None:
        """Anchor tick 0 to the monotonic wall time ``wall_now`` (s; default: now)."""
        self._wall_start = time.monotonic() if wall_now is None else wall_now
        if self.config.start_time_sec == 0.0:
            self._start_ns = time.time_ns()   # sim time starts when publishing does

    def subscribers_ready(self) -> bool:
        """Whether velocity and sonar each have ``wait_for_subscribers`` subscribers and the
        ground-truth pose ``wait_for_ground_truth_subscribers``."""
        need = self.config.wait_for_subscribers
        return (self._pub_velocity.get_subscription_count() >= need
                and self._pub_sonar.get_subscription_count() >= need
                and self._pub_pose.get_subscription_count()
                >= self.config.wait_for_ground_truth_subscribers)

    def next_deadline(self) -> float:
        """Monotonic wall time (s) at which the next tick is due."""
        if self._wall_start is None:
            msg = 'SimNode.start() has not been called'
            raise RuntimeError(msg)
        return self._wall_start + self.simulator.tick_index * self._wall_period

    def publish_due(self, wall_now: float | None = None) -> bool:
        """Publish every tick whose deadline is at or before ``wall_now`` (monotonic s).

        Deadlines are ``start + k·dt / speed_factor``, absolute, so timing errors never
        accumulate. Returns False once ``duration_sec`` of sim time has been published.
        """
        now = time.monotonic() if wall_now is None else wall_now
        duration = self.config.duration_sec
        for _ in range(_MAX_TICKS_PER_ITERATION):
            if duration > 0 and self.simulator.time > duration + 1e-9 * self._dt:
                self.finished = True
                return False
            if self.next_deadline() > now:
                break
            if self.vehicle is None:
                self._publish_tick(self.simulator.tick())
            else:
                vt = self.vehicle.tick()
                self._publish_tick(vt.tick)
                self._publish_vehicle(vt)
        lag = now - self.next_deadline()
        if lag > _LAG_WARN_SEC and now - self._last_lag_warning > 10.0:
            self._last_lag_warning = now
            self.get_logger().warn(f'falling behind real time by {lag:.1f} s: the host cannot '
                                   f'sustain speed_factor {self.config.speed_factor:g}')
        return True

    def _publish_tick(self, tick: Tick) -> None:
        cfg = self.config
        stamp = _stamp(self._start_ns + round(tick.time * _NS))
        twist = TwistStamped()
        twist.header.stamp = stamp
        twist.header.frame_id = cfg.map_frame
        twist.twist.linear.x = float(tick.velocity[0])
        twist.twist.linear.y = float(tick.velocity[1])
        pose = PoseStamped()
        pose.header.stamp = stamp
        pose.header.frame_id = cfg.map_frame
        pose.pose.position.x = float(tick.position[0])
        pose.pose.position.y = float(tick.position[1])
        pose.pose.orientation.w = 1.0
        if self._pub_clock is not None:
            self._pub_clock.publish(Clock(clock=stamp))
        self._pub_velocity.publish(twist)
        self._pub_pose.publish(pose)
        for ping in tick.sonar:
            rng = Range()
            rng.header.stamp = _stamp(self._start_ns + round(ping.time * _NS))
            rng.header.frame_id = cfg.sonar_frame
            rng.radiation_type = Range.ULTRASOUND
            rng.field_of_view = cfg.field_of_view
            rng.min_range = cfg.min_range
            rng.max_range = cfg.max_range
            rng.range = ping.depth
            rng.variance = cfg.sonar_variance
            self._pub_sonar.publish(rng)

    def _publish_vehicle(self, vt: VehicleTick) -> None:
        """The vehicle sensors of one tick (module docstring)."""
        cfg = self.config
        tick = vt.tick
        stamp = _stamp(self._start_ns + round(tick.time * _NS))
        qz, qw = math.sin(0.5 * vt.measured_heading), math.cos(0.5 * vt.measured_heading)
        dvl = TwistWithCovarianceStamped()
        dvl.header.stamp = stamp
        dvl.header.frame_id = cfg.base_frame
        dvl.twist.twist.linear.x = float(vt.body_velocity[0])
        dvl.twist.twist.linear.y = float(vt.body_velocity[1])
        cov = np.zeros(36)
        cov[[0, 7]] = cfg.dvl_variance
        cov[[14, 21, 28, 35]] = 1e6
        dvl.twist.covariance = cov
        imu = Imu()
        imu.header = dvl.header
        imu.orientation.z, imu.orientation.w = qz, qw
        ocov = np.zeros(9)
        ocov[[0, 4]] = 1e-4
        ocov[8] = max(cfg.heading_std ** 2, 1e-12)
        imu.orientation_covariance = ocov
        imu.angular_velocity_covariance[0] = -1.0
        imu.linear_acceleration_covariance[0] = -1.0
        odom = Odometry()
        odom.header.stamp = stamp
        odom.header.frame_id = 'odom'
        odom.child_frame_id = cfg.base_frame
        odom.pose.pose.position.x = float(self._odom[0])
        odom.pose.pose.position.y = float(self._odom[1])
        odom.pose.pose.orientation.z, odom.pose.pose.orientation.w = qz, qw
        odom.twist = dvl.twist
        self._odom = self._odom + tick.velocity * self._dt
        pressure = FluidPressure()
        pressure.header.stamp = stamp
        pressure.header.frame_id = cfg.base_frame
        pressure.fluid_pressure = float(vt.pressure)
        pressure.variance = float(cfg.pressure_std ** 2)
        vdepth = PoseStamped()
        vdepth.header.stamp = stamp
        vdepth.header.frame_id = cfg.map_frame
        vdepth.pose.position.x = float(tick.position[0])
        vdepth.pose.position.y = float(tick.position[1])
        vdepth.pose.position.z = -float(vt.vehicle_depth)
        vdepth.pose.orientation.w = 1.0
        self._pub_imu.publish(imu)
        self._pub_dvl.publish(dvl)
        self._pub_odom.publish(odom)
        self._pub_pressure.publish(pressure)
        self._pub_vdepth.publish(vdepth)
        for ping in vt.pings:
            pstamp = _stamp(self._start_ns + round(ping.sonar.time * _NS))
            alt = Range()
            alt.header.stamp = pstamp
            alt.header.frame_id = cfg.sonar_frame
            alt.radiation_type = Range.ULTRASOUND
            alt.field_of_view = cfg.field_of_view
            alt.min_range = 0.1
            alt.max_range = cfg.max_range
            alt.range = float(ping.altitude)
            alt.variance = cfg.sonar_variance
            self._pub_alt.publish(alt)
            if self._pub_mb is not None and ping.returns is not None:
                self._pub_mb.publish(_cloud(pstamp, cfg.multibeam_frame, ping.returns))

    def flush(self, timeout_sec: float = 2.0) -> None:
        """Wait until subscribers acknowledged the published data, ``timeout_sec`` s at most.

        Lets the last ticks of a finite run reach reliable subscribers before the node exits.
        """
        deadline = time.monotonic() + timeout_sec
        extra = [] if self.vehicle is None else [self._pub_dvl, self._pub_imu, self._pub_odom,
                                                 self._pub_alt, self._pub_pressure, self._pub_mb]
        for pub in (self._pub_velocity, self._pub_pose, self._pub_sonar, self._pub_clock, *extra):
            remaining = deadline - time.monotonic()
            if pub is None or remaining <= 0:
                continue
            pub.wait_for_all_acked(Duration(nanoseconds=round(remaining * _NS)))


def main(args: list[str] | None = None) -> int:
    """Run the simulator until SIGINT/SIGTERM or ``duration_sec``; returns the exit status.

    Returns:
        0 on a normal stop, :data:`EXIT_CONFIG_ERROR` for an invalid configuration (one FATAL
        line on stderr; :mod:`wiener_mapping.ros.runner`).
    """
    def body(run: NodeRunner) -> None:
        node = run.own(SimNode())
        executor = run.executor(node)
        if node.config.wait_for_subscribers > 0 or node.config.wait_for_ground_truth_subscribers > 0:
            deadline = time.monotonic() + node.config.wait_for_subscribers_timeout_sec
            while not node.subscribers_ready() and run.ok():
                if time.monotonic() > deadline:
                    node.get_logger().warn(
                        'starting without the requested subscribers on velocity, sonar and '
                        f'ground truth after {node.config.wait_for_subscribers_timeout_sec:g} s')
                    break
                executor.spin_once(timeout_sec=0.05)
        node.start()
        while run.ok():
            if not node.publish_due():
                break
            wait = min(max(node.next_deadline() - time.monotonic(), 0.0), 0.1)
            executor.spin_once(timeout_sec=wait)
        if node.finished:
            node.flush()
            node.get_logger().info(f'duration of {node.config.duration_sec:g} s reached')

    return run_node(NODE_NAME, body, args, usage=usage_text('sim_node', __doc__ or '', PARAMETERS))


if __name__ == '__main__':
    sys.exit(main())
