"""The parameter table of the estimator node: name, type, default, unit, range, choices, meaning.

This is the one place a parameter is defined. Everything else derives from it:

* :class:`~wiener_mapping.stream.config.MapperConfig` takes its field defaults from
  :data:`MAPPER_PARAMETERS` (its fields are those parameters);
* :mod:`wiener_mapping.ros.params` declares every parameter on the node, read-only, with a
  descriptor built from its entry (description, unit, range, choices), and builds
  :class:`NodeSettings` with :func:`node_settings`;
* :mod:`wiener_mapping.io.params_file` reads a ``--params-file`` YAML without ROS and checks each
  value with :meth:`ParamSpec.check`, as the node's declarations do;
* ``config/estimator.yaml`` holds exactly these parameters, and ``docs/parameters.md`` is this
  table as Markdown (``python -m wiener_mapping.params > docs/parameters.md``); tests check both.

The module imports no ROS package.
"""

from __future__ import annotations

import array
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Final

from wiener_mapping.errors import ValidationError
from wiener_mapping.filters.local import LINEARIZATIONS
from wiener_mapping.models.frequencies import PRESETS
from wiener_mapping.models.spectral import KERNELS
from wiener_mapping.stream.integration import INTEGRATION_RULES
from wiener_mapping.validation import as_choice, check_interval

if TYPE_CHECKING:
    from wiener_mapping.stream.config import MapperConfig
    from wiener_mapping.stream.vehicle import VehicleConfig

#: The estimator node's name (its parameter-file block is ``estimator_node:``).
NODE_NAME: Final = 'estimator_node'

FILTERS: Final[tuple[str, ...]] = ('thesis', 'joint', 'rbpf', 'dual_bpf_kf')
"""Online filters (the registry names of :mod:`wiener_mapping.filters`): ``'thesis'`` is the
parallel point filter (thesis Algorithm 6, docs/model.md §3); ``'joint'`` keeps the x–θ
cross-covariance (docs/model.md §8, :mod:`wiener_mapping.filters.joint`); ``'rbpf'`` is the
Rao-Blackwellized particle filter (:mod:`wiener_mapping.filters.rbpf`); ``'dual_bpf_kf'`` the
thesis's dual BPF-KF baseline (docs/model.md §5, :mod:`wiener_mapping.filters.dual_bpf_kf`)."""

REFINE_METHODS: Final[tuple[str, ...]] = ('survey', 'dual')
"""Refinement methods: ``'survey'`` is the survey-scale smoother (docs/refinement.md,
:mod:`wiener_mapping.batch.smoother`), ``'dual'`` the dual estimator as published (thesis
Algorithm 1, docs/model.md §4, :mod:`wiener_mapping.batch.dual_estimator`; short windows)."""

#: What ``~/refine`` does when called while a refinement runs.
REFINE_BUSY_CHOICES: Final[tuple[str, ...]] = ('reject', 'supersede')
REFINE_PRIORITY_CHOICES: Final[tuple[str, ...]] = ('idle', 'low', 'normal')
"""Scheduling of the refine worker process (docs/refinement.md §7): ``'idle'`` (Linux
``SCHED_IDLE``: it runs only on CPU time no other process wants), ``'low'`` (``nice`` 10 above
the node) or ``'normal'`` (the node's own priority)."""
MAP_MODELS: Final[tuple[str, ...]] = ('fourier', 'hsgp', 'local')
"""Map models (docs/real_seabed.md): ``'fourier'`` is the thesis's cosine series (``basis_preset``
or ``basis_frequencies``, uniform prior box); ``'hsgp'`` the Hilbert-space GP on a box around
``map_bounds`` (:mod:`wiener_mapping.models.hilbert`); ``'local'`` the Gaussian bumps on
multi-scale lattices over ``map_bounds``, filtered over the tiles near the vehicle
(:mod:`wiener_mapping.models.local`, :mod:`wiener_mapping.filters.local`). The two seabed models
take their Gaussian prior from ``seabed_*``."""

#: Input QoS choices of the node.
QOS_CHOICES: Final[tuple[str, ...]] = ('reliable', 'sensor_data')

#: Default prior box for the thesis preset over a 40 m deep survey area (docs/model.md §7 example):
#: θ₀ ∈ [35, 45] m (mean depth), θ₁…θ₁₀ ∈ [0.2, 0.8] m (relief).
DEFAULT_PRIOR_LOWER: Final[tuple[float, ...]] = (35.0,) + (0.2,) * 10
DEFAULT_PRIOR_UPPER: Final[tuple[float, ...]] = (45.0,) + (0.8,) * 10

#: Parameter groups in document order: key and title.
GROUPS: Final[dict[str, str]] = {
    'inputs': 'Inputs',
    'model': 'Seabed model (docs/model.md §1, §7)',
    'noise': 'Noise and initial state (docs/model.md §1, §3)',
    'pairing': 'Pairing (approximate time synchronization)',
    'filter': 'Filter',
    'robustness': 'Robustness',
    'health': 'Health (/diagnostics levels, docs/health.md)',
    'recovery': 'Recovery (relocalization and set_pose, docs/health.md §3)',
    'refine': 'Batch refinement (~/refine, docs/refinement.md, docs/model.md §4)',
    'vehicle': 'Vehicle inputs (docs/vehicle.md, docs/multibeam.md)',
    'outputs': 'Outputs',
    'georeference': 'Georeferencing of the products (docs/vehicle.md §4)',
}

#: Motion, sonar and vehicle-depth inputs (:mod:`wiener_mapping.stream.vehicle`).
MOTION_INPUTS: Final[tuple[str, ...]] = ('map_twist', 'body_twist', 'odometry')
SONAR_INPUTS: Final[tuple[str, ...]] = ('range', 'multibeam')
VEHICLE_DEPTH_INPUTS: Final[tuple[str, ...]] = ('none', 'pressure', 'depth')
VELOCITY_MESSAGES: Final[tuple[str, ...]] = ('TwistStamped', 'TwistWithCovarianceStamped')
VEHICLE_DEPTH_MESSAGES: Final[tuple[str, ...]] = ('PoseWithCovarianceStamped', 'Odometry')

#: ROS parameter type names of the Python types a parameter can have.
TYPE_NAMES: Final[dict[type, str]] = {bool: 'bool', int: 'integer', float: 'double',
                                      str: 'string', list: 'double array'}

_EXPECTED = {bool: 'a boolean (true/false)', int: 'an integer',
             float: 'a floating-point number (write 2.0, not 2)', str: 'a string',
             list: 'a list of floating-point numbers (write [1.0, 2.0])'}


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: default, unit, meaning, range, choices, group and type.

    Attributes:
        default: the built-in value; its Python type is the parameter type (a list is a double
            array; ``None`` is a double array that is unset by default).
        unit: unit of the value (``''``: none).
        description: one line saying what the value means.
        low, high: inclusive range of a number (both or neither).
        choices: accepted values of a string.
        group: key of :data:`GROUPS` (``''`` outside the estimator's table).
    """

    default: Any
    unit: str
    description: str
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] = ()
    group: str = ''

    def __post_init__(self) -> None:
        # A table entry whose own default fails its checks is a programming error: fail at
        # import, not when a user first relies on the default.
        if (self.low is None) != (self.high is None):
            msg = f'ParamSpec({self.default!r}): give both low and high, or neither'
            raise ValueError(msg)
        if self.default is not None:
            try:
                self.check('default', self.default)
            except ValidationError as exc:
                raise ValueError(f'ParamSpec: invalid default ({exc})') from None

    @property
    def kind(self) -> type:
        """The parameter type: ``bool``, ``int``, ``float``, ``str`` or ``list`` (doubles)."""
        if self.default is None or isinstance(self.default, (list, tuple)):
            return list
        return type(self.default)

    @property
    def type_name(self) -> str:
        """The ROS name of the type (``'double'``, ``'double array'``, ...)."""
        return TYPE_NAMES[self.kind]

    def check(self, name: str, value: object) -> Any:
        """Validate ``value`` as the node's declaration of this parameter would.

        Types are strict as in ROS 2 (``2`` is not a double, ``2.0`` not an integer), numbers
        must lie in ``[low, high]``, strings among the choices. An empty list unsets a double
        array without a default.

        Returns:
            The value (a double array as a ``list`` of floats; ``None`` for unset).

        Raises:
            ValidationError: one line naming the parameter.
        """
        kind = self.kind
        if kind is list:
            items = list(value) if isinstance(value, (list, tuple, array.array)) else None
            if items is not None and not items and self.default is None:
                return None
            if not items or not all(isinstance(v, float) for v in items):
                raise self._type_error(name, value)
            return items
        if kind is float:
            ok = isinstance(value, float)
        elif kind is int:
            ok = isinstance(value, int) and not isinstance(value, bool)
        else:
            ok = isinstance(value, kind)
        if not ok:
            raise self._type_error(name, value)
        if self.low is not None and self.high is not None and kind in (int, float):
            check_interval(value, name, self.low, self.high,  # type: ignore[arg-type]
                           unit=self.unit, meaning=self.description)
        if self.choices:
            as_choice(value, name, self.choices)
        return value

    def _type_error(self, name: str, value: object) -> ValidationError:
        return ValidationError(f'{name}: expected {_EXPECTED[self.kind]}, got {value!r}')


#: Node-level parameters (topics, QoS, output rates and formats).
NODE_PARAMETERS: Final[dict[str, ParamSpec]] = {
    'velocity_topic': ParamSpec('/auv/velocity', '', 'geometry_msgs/TwistStamped input: planar '
                                'velocity in a frame aligned with map_frame', group='inputs'),
    'depth_topic': ParamSpec('/auv/sonar/depth', '', 'sensor_msgs/Range input: range to the '
                             'seabed', group='inputs'),
    'qos': ParamSpec('reliable', '', 'input QoS: reliable (keep-last qos_depth) or sensor_data '
                     '(best effort, keep-last qos_depth)', choices=QOS_CHOICES, group='inputs'),
    'qos_depth': ParamSpec(1000, 'messages', 'history depth of the input subscriptions (absorbs '
                           'bursts while the worker catches up)', 1, 100000, group='inputs'),
    'shed_backlog': ParamSpec(200, 'depths', 'depths queued for the worker beyond which depths '
                              'get the time update only (shed, still in the refine window)',
                              1, 10_000_000, group='inputs'),
    'reorder_timeout': ParamSpec(0.5, 's', 'wall time without any message on the other input '
                                 'topic after which a sample waiting for it is processed '
                                 '(stamp-order merge)', 0.0, 60.0, group='inputs'),
    'update_cost_warn': ParamSpec(0.01, 's', 'startup warning when one filter update costs more '
                                  '(measured on the configured filter)', 1e-6, 1e3,
                                  group='filter'),
    'velocity_message': ParamSpec('TwistStamped', '', 'message type on velocity_topic '
                                  '(geometry_msgs; TwistWithCovarianceStamped: its covariance is '
                                  'used with motion_input body_twist)', choices=VELOCITY_MESSAGES,
                                  group='vehicle'),
    'imu_topic': ParamSpec('/auv/imu', '', 'sensor_msgs/Imu input: attitude (ENU, REP-145) for '
                           'body_twist and multibeam', group='vehicle'),
    'odometry_topic': ParamSpec('/auv/odometry', '', 'nav_msgs/Odometry input of motion_input '
                                'odometry (pose increments, twist covariance, orientation)',
                                group='vehicle'),
    'vehicle_depth_topic': ParamSpec('/auv/pressure', '', 'vehicle depth input: '
                                     'sensor_msgs/FluidPressure (vehicle_depth_input pressure) or '
                                     'vehicle_depth_message (depth: -z)', group='vehicle'),
    'vehicle_depth_message': ParamSpec('PoseWithCovarianceStamped', '', 'message type of '
                                       'vehicle_depth_input depth (depth = -z, ENU)',
                                       choices=VEHICLE_DEPTH_MESSAGES, group='vehicle'),
    'multibeam_topic': ParamSpec('/auv/multibeam/points', '', 'sensor_msgs/PointCloud2 input '
                                 'of sonar_input multibeam: beam returns (x, y, z) in the sonar '
                                 'frame', group='vehicle'),
    'map_frame': ParamSpec('map', '', 'frame of every output', group='outputs'),
    'base_frame': ParamSpec('base_link', '', 'child_frame_id of ~/odometry', group='outputs'),
    'map_origin': ParamSpec(None, 'deg', 'geographic origin of the map frame [latitude, '
                            'longitude] (WGS 84); recorded in the products, which then carry '
                            'lat/lon; [] = unset', group='georeference'),
    'vertical_datum': ParamSpec('sea_surface', '', 'datum of the vehicle depth and so of the '
                                'mapped depth (sea_surface: depth below the sea surface; any '
                                'other name is recorded as given)', group='georeference'),
    'path_rate_hz': ParamSpec(1.0, 'Hz', 'rate of ~/path (0 disables)', 0.0, 1000.0,
                              group='outputs'),
    'path_max_published': ParamSpec(1000, 'poses', 'most poses in one ~/path message (the '
                                    'history is decimated, the newest pose kept)', 2,
                                    10_000_000, group='outputs'),
    'map_rate_hz': ParamSpec(0.2, 'Hz', 'rate of ~/map (0 disables)', 0.0, 1000.0,
                             group='outputs'),
    'diagnostics_rate_hz': ParamSpec(1.0, 'Hz', 'rate of /diagnostics', 0.001, 1000.0,
                                     group='outputs'),
    'map_resolution': ParamSpec(0.5, 'm', 'grid spacing of ~/map (0: from the map model, a '
                                'quarter of its finest length scale)', 0.0, 1e6,
                                group='outputs'),
    'map_margin': ParamSpec(2.0, 'm', 'border of ~/map around the surveyed area', 0.0, 1e6,
                            group='outputs'),
    'map_max_points': ParamSpec(20000, 'points', 'cap on ~/map points (coarsens the grid)',
                                1, 10_000_000, group='outputs'),
    'unobserved_variance': ParamSpec(1e6, 'm^2 or rad^2', 'pose variance of z, roll, pitch, '
                                     'yaw (not estimated)', 1e-9, 1e12, group='outputs'),
    'refine_when_busy': ParamSpec('reject', '', '~/refine called while a refinement runs: '
                                  'reject (answer busy at once) or supersede (cancel the '
                                  'running one, answer it superseded, refine the newer window)',
                                  choices=REFINE_BUSY_CHOICES, group='refine'),
    'refine_priority': ParamSpec('low', '', 'CPU priority of the refine worker process: low '
                                 '(nice 10 above the node), idle (SCHED_IDLE: only CPU time '
                                 'nothing else wants; starves on a saturated machine) or '
                                 'normal (the node\'s own)',
                                 choices=REFINE_PRIORITY_CHOICES, group='refine'),
}

#: The map models of real seabeds (docs/real_seabed.md), part of :data:`MAPPER_PARAMETERS`.
SEABED_PARAMETERS: Final[dict[str, ParamSpec]] = {
    'map_model': ParamSpec('fourier', '', 'map model: fourier (the thesis series, basis_preset '
                           'or basis_frequencies, prior_lower/upper), hsgp (Hilbert-space GP on a '
                           'box around map_bounds) or local (Gaussian bumps over map_bounds, '
                           'bounded cost; docs/real_seabed.md)', choices=MAP_MODELS,
                           group='model'),
    'map_bounds': ParamSpec(None, 'm', 'hsgp and local: area to map [x_min, x_max, y_min, '
                            'y_max] (the survey area); [] = unset', group='model'),
    'seabed_mean_depth': ParamSpec(40.0, 'm', 'hsgp and local: expected mean depth d0 (prior '
                                   'mean)', 1e-3, 1.2e4, group='model'),
    'seabed_mean_depth_std': ParamSpec(5.0, 'm', 'hsgp and local: prior standard deviation of '
                                       'the mean depth', 1e-3, 1e4, group='model'),
    'seabed_relief_std': ParamSpec(1.5, 'm', 'hsgp and local: standard deviation of the depth '
                                   'about its mean (relief)', 1e-3, 1e4, group='model'),
    'seabed_length_scale': ParamSpec(8.0, 'm', 'hsgp and local: correlation length of the '
                                     'relief (wiener-mapping fit-prior estimates it)', 0.1, 1e5,
                                     group='model'),
    'seabed_lattice_scale': ParamSpec(0.0, 'm', 'local: the length the bump lattices are '
                                      'built for (bump widths: the mixture\'s scales, 0.35, '
                                      '0.8, 1.8 for matern32, x it / sqrt 2; spacing 1.25 '
                                      'widths; smaller: finer relief, more coefficients); the '
                                      'weights still fit seabed_length_scale\'s correlation '
                                      '(docs/multibeam.md §12); 0 = seabed_length_scale', 0.0,
                                      1e5, group='model'),
    'seabed_kernel': ParamSpec('matern32', '', 'hsgp and local: correlation of the relief '
                               '(matern12, matern32, matern52, se)', choices=tuple(KERNELS),
                               group='model'),
    'residual_std': ParamSpec(0.25, 'm', 'local: relief finer than the finest bumps, an '
                              'Ornstein-Uhlenbeck process along the track (0 disables)', 0.0,
                              1e3, group='model'),
    'residual_length': ParamSpec(2.0, 'm', 'local: correlation length of that residual along '
                                 'the track', 1e-3, 1e4, group='model'),
    'map_linearization': ParamSpec('point', '', 'local: features at the position mean (point, '
                                   'an extended Kalman filter) or averaged over its Gaussian '
                                   '(gaussian, the DBS)', choices=LINEARIZATIONS, group='model'),
    'jacobian_lag': ParamSpec(60.0, 's', 'local: the position is linearized on the map as it '
                              'was this long ago, so a first pass over new ground gives no '
                              'position information (0: the current map; docs/real_seabed.md '
                              '§6.2)', 0.0, 1e5, group='model'),
    'residual_kernel': ParamSpec('exponential', '', 'local, multibeam ping: correlation of the '
                                 'residual between beams across the swath: exponential (as along '
                                 'the track) or matern32 (smooth at lags below residual_length, so '
                                 'neighbouring beams share it and a denser swath adds little; '
                                 'docs/multibeam.md §15.2)', choices=('exponential', 'matern32'),
                                 group='model'),
    'residual_beam_std': ParamSpec(0.0, 'm', 'local, multibeam ping: std of a residual of '
                                   'each beam\'s own, independent between the beams (model error '
                                   'below the beam spacing, which no beam-to-beam difference can tell '
                                   'apart; 0 = none; docs/multibeam.md §15.3)', 0.0, 1e3,
                                   group='model'),
    'jacobian_blur': ParamSpec(False, '', 'local, multibeam ping: the position\'s regressors '
                               'are the map\'s gradients averaged over the position\'s '
                               'Gaussian (a statistical linearization) instead of at its mean, '
                               'so relief finer than the position\'s spread does not pull it '
                               '(docs/multibeam.md §14)', group='model'),
    'unresolved_relief': ParamSpec(False, '', 'hsgp (joint filter): add the relief above the '
                                   'basis\'s cut-off to each depth\'s variance and between a '
                                   'ping\'s beams (docs/multibeam.md §11)', group='model'),
}


#: Estimator parameters: the fields of :class:`~wiener_mapping.stream.config.MapperConfig`.
MAPPER_PARAMETERS: Final[dict[str, ParamSpec]] = {
    'basis_preset': ParamSpec('thesis', '', 'frequency preset (thesis: 11 terms, the seabed '
                              'repeats every 10 m in x and 6 m in y)', choices=PRESETS,
                              group='model'),
    'basis_frequencies': ParamSpec(None, 'rad/m', 'explicit frequencies [fx0, fy0, fx1, fy1, '
                                   '...] (first [0.0, 0.0]); overrides basis_preset; [] = unset',
                                   group='model'),
    'prior_lower': ParamSpec(list(DEFAULT_PRIOR_LOWER), 'm', 'uniform prior box of theta, '
                             'lower bounds (1 value or one per coefficient)', group='model'),
    'prior_upper': ParamSpec(list(DEFAULT_PRIOR_UPPER), 'm', 'uniform prior box of theta, '
                             'upper bounds (1 value or one per coefficient)', group='model'),
    'measurement_variance': ParamSpec(0.01, 'm^2', 'sonar variance when Range.variance is 0 or '
                                      'invalid', 1e-12, 1e6, group='noise'),
    'process_noise': ParamSpec([0.01], 'm^2/s', 'process-noise density Q, Sigma_w = Q dt '
                               '(1, 2 or 4 values; positive semi-definite)', group='noise'),
    'initial_position': ParamSpec([0.0, 0.0], 'm', 'prior mean [x, y] of the position at the '
                                  'first measurement', group='noise'),
    'initial_covariance': ParamSpec([0.01], 'm^2', 'prior covariance of that position (1, 2 or '
                                    '4 values; positive definite)', group='noise'),
    'sync_slop': ParamSpec(0.05, 's', 'maximum stamp spread of a velocity/depth pair', 0.0, 10.0,
                           group='pairing'),
    'sync_queue_size': ParamSpec(50, 'messages', 'messages held per input while pairing',
                                 1, 100000, group='pairing'),
    'velocity_min_period': ParamSpec(0.0, 's', 'lower bound on the velocity stamp gap (0: none)',
                                     0.0, 10.0, group='pairing'),
    'depth_min_period': ParamSpec(0.05, 's', 'lower bound on the sonar stamp gap (0: none)',
                                  0.0, 10.0, group='pairing'),
    'velocity_frame': ParamSpec('', '', "expected velocity header.frame_id ('' accepts any)",
                                group='inputs'),
    'depth_frame': ParamSpec('', '', "expected sonar header.frame_id ('' accepts any)",
                             group='inputs'),
    'filter': ParamSpec('joint', '', 'online filter: joint (keeps the x-theta '
                        'cross-covariance, docs/model.md §8), thesis (Algorithm 6 as published), '
                        'rbpf (particle filter) or dual_bpf_kf (the thesis baseline)',
                        choices=FILTERS, group='filter'),
    'rbpf_particles': ParamSpec(200, 'particles', 'particle count of filter rbpf', 1, 100_000,
                                group='filter'),
    'rbpf_outlier_probability': ParamSpec(0.01, '', 'outlier probability in the rbpf '
                                          'likelihood', 0.0, 0.999, group='filter'),
    'rbpf_seed': ParamSpec(0, '', 'seed of the rbpf random numbers', 0, 2**31 - 1,
                           group='filter'),
    'dual_bpf_kf_particles': ParamSpec(1000, 'particles', 'particle count of filter '
                                       'dual_bpf_kf (seed 0)', 1, 100_000, group='filter'),
    'bank_components': ParamSpec(1, 'components', 'joint filter: most components of its '
                                 'Gaussian sum (docs/bank.md; 1: one Gaussian, the plain joint '
                                 'filter; capped by recovery_state_budget)', 1, 1000,
                                 group='filter'),
    'bank_split_threshold': ParamSpec(1.0, 'sigma_v^2', 'joint bank: split a component whose '
                                      'relief nonlinearity exceeds this many sonar variances',
                                      1e-6, 1e6, group='filter'),
    'bank_map_ratio': ParamSpec(1.0, '', 'joint bank: split only where the map explains less '
                                "of the depth's variance than this multiple of the "
                                'nonlinearity (an unknown map lets any position explain the '
                                'depths)', 1e-6, 1e12, group='filter'),
    'bank_publish': ParamSpec('mixture', '', "joint bank: publish the whole mixture's moments "
                              "(mixture) or those of its heaviest mode (mode)",
                              choices=('mixture', 'mode'), group='filter'),
    'bank_prune': ParamSpec(12.0, '', 'joint bank: log-weight below the best at which a '
                            'component is dropped', 1e-3, 1e6, group='filter'),
    'bank_merge_distance': ParamSpec(1.0, 'sigma', 'joint bank: components closer than this '
                                     '(Mahalanobis, heavier position covariance) are merged',
                                     0.0, 1e6, group='filter'),
    'innovation_gate': ParamSpec(4.0, 'sigma', 'outlier gate on the normalized innovation '
                                 '(0 disables)', 0.0, 1e6, group='robustness'),
    'innovation_saturation': ParamSpec(2.0, 'sigma', 'joint filter: innovations beyond this are '
                                       'applied as if this large (0 disables)', 0.0, 1e6,
                                       group='robustness'),
    'velocity_integration': ParamSpec('zero_order_hold', '', 'velocity integration rule',
                                      choices=INTEGRATION_RULES, group='robustness'),
    'max_velocity_gap': ParamSpec(0.5, 's', 'longest tolerated interval without velocity',
                                  1e-6, 1e6, group='robustness'),
    'velocity_gap_variance': ParamSpec(0.25, 'm^2/s^2', 'velocity error variance over a longer '
                                       'gap', 0.0, 1e6, group='robustness'),
    'time_jump_threshold': ParamSpec(5.0, 's', 'a stamp this far ahead of the newest stamp, or '
                                     'behind its own stream, is held until confirmed',
                                     1e-6, 1e9, group='robustness'),
    'time_jump_confirm': ParamSpec(10, 'messages', 'consecutive consistent held messages that '
                                   'confirm a time jump (backward: on both streams)', 1, 10000,
                                   group='robustness'),
    'reset_position_variance': ParamSpec(100.0, 'm^2', 'position variance after a confirmed '
                                         'backward time jump (the map is kept)', 1e-6, 1e12,
                                         group='robustness'),
    'max_speed': ParamSpec(30.0, 'm/s', 'faster velocity samples are rejected (too_fast)',
                           1e-3, 1e6, group='robustness'),
    'max_acceleration': ParamSpec(1000.0, 'm/s^2', 'velocity changes faster than this are '
                                  'rejected (too_accelerating)', 1e-3, 1e9, group='robustness'),
    'velocity_timeout': ParamSpec(2.0, 's', 'a depth this far ahead of the newest velocity is '
                                  'used without it; the position covariance grows with the time '
                                  'since', 1e-3, 1e6, group='robustness'),
    'health_window': ParamSpec(50, 'pairs', 'window of the health statistics', 5, 100000,
                               group='health'),
    'health_gated_warn': ParamSpec(0.2, '', 'share of gated depths in the window that gives WARN',
                                   0.0, 1.0, group='health'),
    'health_gated_error': ParamSpec(0.5, '', 'share of gated depths that gives ERROR (lost)',
                                    0.0, 1.0, group='health'),
    'health_nis_alpha': ParamSpec(1e-3, '', 'tail probability of the NIS chi-square bounds',
                                  1e-12, 0.5, group='health'),
    'health_position_std_warn': ParamSpec(2.0, 'm', 'position standard deviation that gives WARN',
                                          1e-6, 1e9, group='health'),
    'health_position_std_error': ParamSpec(5.0, 'm', 'position standard deviation that gives '
                                           'ERROR', 1e-6, 1e9, group='health'),
    'health_gap_error': ParamSpec(10.0, 's', 'velocity gap that gives ERROR (WARN: '
                                  'max_velocity_gap)', 1e-6, 1e9, group='health'),
    'health_rate_window': ParamSpec(10.0, 's', 'stream time over which input rates are measured',
                                    1e-3, 1e6, group='health'),
    'health_rate_warn': ParamSpec(0.5, '', 'share of the learned nominal input rate below which '
                                  'a stream gives WARN', 0.0, 1.0, group='health'),
    'health_jump_error': ParamSpec(1.5, 'm', 'a relocalization that moves the published estimate '
                                   'farther gives ERROR until the window is clean', 1e-6, 1e9,
                                   group='health'),
    'health_drift_window': ParamSpec(50, 'pairs', 'window over which the estimate\'s move is '
                                     'compared with dead reckoning', 2, 100000, group='health'),
    'health_drift_alpha': ParamSpec(1e-4, '', 'false-alarm probability of that comparison over '
                                    'health_drift_horizon pairs: beyond its chi-square bound WARN '
                                    'and a relocalization (0: off)', 0.0, 0.5, group='health'),
    'health_drift_horizon': ParamSpec(1, 'pairs', 'pairs over which health_drift_alpha '
                                      'holds (each pair is tested at alpha / horizon; 1: per '
                                      'pair)', 1,
                                      1000000000, group='health'),
    'health_accuracy': ParamSpec(1.5, 'm', 'position accuracy needed: ERROR when the '
                                 'position lies farther than this from the published one with '
                                 'probability above 5 % (exact, for a Gaussian and a Gaussian '
                                 'sum; 0: off)', 0.0, 1e9,
                                 group='health'),
    'health_consistency_alpha': ParamSpec(0.01, '', 'false-alarm probability of the '
                                          'consistency CUSUM of the depth innovations over '
                                          'health_consistency_horizon pairs: at its bound '
                                          'log(horizon / alpha), with a drift failure near it, '
                                          'ERROR (lost) until the CUSUM is back at 0 (0: off)',
                                          0.0, 0.5, group='health'),
    'health_consistency_horizon': ParamSpec(10000, 'pairs', 'pairs over which '
                                            'health_consistency_alpha holds', 1, 1000000000,
                                            group='health'),
    'health_consistency_outliers': ParamSpec(0.05, '', 'largest share of depths a consistent '
                                             'filter gates (the sonar\'s outlier rate): the '
                                             'CUSUM\'s null hypothesis', 1e-6, 0.5,
                                             group='health'),
    'health_consistency_gated': ParamSpec(0.25, '', 'share of depths gated by a lost filter: '
                                          'the CUSUM\'s alternative', 1e-6, 0.99,
                                          group='health'),
    'health_consistency_kappa': ParamSpec(3.0, '', 'innovation variance of a lost filter, in '
                                          'units of the predicted one: the CUSUM\'s '
                                          'alternative', 1.001, 1e6, group='health'),
    'health_consistency_warmup': ParamSpec(0, 'pairs', 'pairs after the start or a new epoch '
                                           'that the consistency CUSUM does not test (while '
                                           'the map is being learned)', 0, 1000000000,
                                           group='health'),
    'health_consistency_drift_pairs': ParamSpec(250, 'pairs', 'the consistency CUSUM\'s ERROR '
                                                'also asks for a drift failure within this '
                                                'many pairs before its alarm or since (0: not '
                                                'asked)', 0, 1000000000, group='health'),
    'recovery': ParamSpec(True, '', 'relocalize with a bank of position hypotheses when the '
                          'estimate is lost (moment filters: joint, thesis)', group='recovery'),
    'recovery_trigger': ParamSpec(0.2, '', 'share of gated depths in the health window that '
                                  'starts a relocalization', 0.0, 1.0, group='recovery'),
    'recovery_rewind': ParamSpec(250, 'pairs', 'pairs kept, rewound and replayed by a '
                                 'relocalization', 1, 100000, group='recovery'),
    'recovery_cooldown': ParamSpec(100, 'pairs', 'pairs after a relocalization before the next',
                                   0, 1000000, group='recovery'),
    'recovery_half_width': ParamSpec(3.0, 'm', 'half-width of the hypothesis grid (capped at '
                                     'half the map lattice)', 0.0, 1e6, group='recovery'),
    'recovery_spacing': ParamSpec(0.5, 'm', 'hypothesis grid spacing', 1e-3, 1e6,
                                  group='recovery'),
    'recovery_max_hypotheses': ParamSpec(200, 'hypotheses', 'most hypotheses seeded or kept',
                                         1, 5000, group='recovery'),
    'recovery_state_budget': ParamSpec(250_000, 'floats', 'most hypotheses x (state size)^2 '
                                       'the bank holds: fewer, coarser hypotheses for large '
                                       'map models (156-term hsgp: 10; thesis: 200)', 1,
                                       10**9, group='recovery'),
    'recovery_prune': ParamSpec(12.0, '', 'log-weight ratio below the best at which a '
                                'hypothesis is dropped', 0.0, 1e6, group='recovery'),
    'recovery_merge_distance': ParamSpec(0.25, 'm', 'of two closer hypotheses the lighter is '
                                         'dropped', 0.0, 1e6, group='recovery'),
    'recovery_collapse_weight': ParamSpec(0.99, '', 'weight of the best hypothesis that ends '
                                          'the bank', 0.0, 1.0, group='recovery'),
    'recovery_reference_variance': ParamSpec(1.0, 'm^2', 'allowance for the error of the '
                                             'rewound estimate in the dead-reckoning term',
                                             0.0, 1e12, group='recovery'),
    'recovery_outlier_probability': ParamSpec(0.02, '', 'outlier probability of the bank '
                                              'likelihood', 0.0, 0.999, group='recovery'),
    'recovery_outlier_width': ParamSpec(20.0, 'm', 'width of its uniform outlier density',
                                        1e-6, 1e9, group='recovery'),
    'recovery_cell_margin': ParamSpec(10.0, '', 'log-likelihood margin a hypothesis half a '
                                      'lattice period or more from the dead-reckoned position '
                                      'must win by (periodic maps; 0: none)', 0.0, 1e6,
                                      group='recovery'),
    'recovery_frozen_map': ParamSpec(False, '', 'weigh the hypotheses by the depths the map of '
                                     'the rewound state predicts at their positions, not by '
                                     'their own adapting maps (docs/health.md §5.11)',
                                     group='recovery'),
    'companion_particles': ParamSpec(0, 'particles', 'joint filter: position particles of a '
                                     'companion cloud weighed by the depths against the '
                                     "filter's map, which re-centres the filter on the cloud's "
                                     'main mode when it leaves it (docs/health.md §5.14; 0: off)',
                                     0, 100_000, group='recovery'),
    'companion_alpha': ParamSpec(1e-4, '', 'per-pair probability of re-centring a consistent '
                                 'filter: the bound of the Mahalanobis distance to the mode is '
                                 'chi2_2(1 - alpha)', 1e-300, 0.5, group='recovery'),
    'companion_mode_radius': ParamSpec(2.0, 'm', "radius of the cloud's main mode (under half "
                                       "the map's lattice period)", 1e-3, 1e6,
                                       group='recovery'),
    'refine_method': ParamSpec('survey', '', 'survey (the smoother over the whole window, '
                               'docs/refinement.md) or dual (thesis Algorithm 1 as published, '
                               'windows of at most 2000 pairs)', choices=REFINE_METHODS,
                               group='refine'),
    'refine_max_samples': ParamSpec(1_000_000, 'pairs', 'refine window: the accepted pairs '
                                    'since the last reset, up to this many (then the oldest '
                                    '1/16 are dropped)', 2, 10_000_000, group='refine'),
    'refine_min_samples': ParamSpec(20, 'pairs', 'fewest pairs a refinement accepts', 2,
                                    10_000_000, group='refine'),
    'refine_ping_beams': ParamSpec(32, 'beams', 'refine window: beams kept of each '
                                   'multibeam ping (evenly spread over its accepted beams; 0: '
                                   'all); about 32 bytes per beam (docs/refinement.md §11)',
                                   0, 100_000, group='refine'),
    'refine_epsilon': ParamSpec(1e-4, 'm', 'refinement convergence threshold on the theta '
                                'step', 1e-15, 1e3, group='refine'),
    'refine_max_iterations': ParamSpec(100, 'iterations', 'refinement iteration cap',
                                       1, 100000, group='refine'),
    'refine_residual_std': ParamSpec(0.75, 'm', 'local map model: the along-track residual '
                                     'of the refinement (it can move the whole path to explain '
                                     'a misfit, so it needs a larger one than the filter; '
                                     'docs/refinement.md §10); 0 = residual_std', 0.0, 1e3,
                                     group='refine'),
    'path_max_poses': ParamSpec(10000, 'poses', 'length of the filtered path history',
                                1, 10_000_000, group='outputs'),
    'innovation_window': ParamSpec(50, 'updates', 'window of the normalized-innovation RMS',
                                   1, 1_000_000, group='outputs'),
    **SEABED_PARAMETERS,
}

#: Vehicle-input parameters: the fields of :class:`~wiener_mapping.stream.vehicle.VehicleConfig`.
VEHICLE_PARAMETERS: Final[dict[str, ParamSpec]] = {
    'motion_input': ParamSpec('map_twist', '', 'map_twist (velocity_topic in a frame aligned '
                              'with map_frame), body_twist (velocity_topic in the body frame, '
                              'rotated by the imu_topic yaw) or odometry (odometry_topic)',
                              choices=MOTION_INPUTS, group='vehicle'),
    'sonar_input': ParamSpec('range', '', 'range (depth_topic, sensor_msgs/Range) or multibeam '
                             '(multibeam_topic)', choices=SONAR_INPUTS, group='vehicle'),
    'vehicle_depth_input': ParamSpec('none', '', 'none (depths below the sonar plane), pressure '
                                     'or depth (vehicle_depth_topic): the seabed depth is '
                                     'vehicle depth + altitude', choices=VEHICLE_DEPTH_INPUTS,
                                     group='vehicle'),
    'heading_variance': ParamSpec(3e-4, 'rad^2', 'heading error variance when '
                                  'Imu.orientation_covariance gives none', 0.0, 10.0,
                                  group='vehicle'),
    'heading_correlation_time': ParamSpec(0.0, 's', 'correlation time of the heading error (0: '
                                          'independent per velocity sample)', 0.0, 1e6,
                                          group='vehicle'),
    'heading_max_age': ParamSpec(0.5, 's', 'largest stamp distance of the attitude used for a '
                                 'velocity or a ping', 1e-6, 1e3, group='vehicle'),
    'water_density': ParamSpec(1025.0, 'kg/m^3', 'density of the water column for pressure to '
                               'depth', 900.0, 1100.0, group='vehicle'),
    'atmospheric_pressure': ParamSpec(101325.0, 'Pa', 'pressure at the datum, subtracted from '
                                      'FluidPressure', 0.0, 2e5, group='vehicle'),
    'vehicle_depth_variance': ParamSpec(1e-4, 'm^2', 'vehicle depth variance when its message '
                                        'gives none', 1e-12, 1e4, group='vehicle'),
    'vehicle_depth_slop': ParamSpec(0.05, 's', 'largest stamp spread of a sounding and its '
                                    'vehicle depth', 0.0, 10.0, group='vehicle'),
    'multibeam_range_variance': ParamSpec(0.0025, 'm^2', 'range error variance of a beam',
                                          0.0, 1e4, group='vehicle'),
    'multibeam_angle_variance': ParamSpec(1.2e-5, 'rad^2', 'pointing error variance of a beam',
                                          0.0, 1.0, group='vehicle'),
    'multibeam_max_beams': ParamSpec(256, 'beams', 'beams used per ping (evenly decimated '
                                     'beyond)', 1, 100000, group='vehicle'),
    'multibeam_spike_threshold': ParamSpec(1.0, 'm', 'a beam deeper or shallower than the median '
                                           'of its 5 neighbours in the fan by more is dropped '
                                           '(docs/multibeam.md §10); 0 = keep all', 0.0, 1e4,
                                           group='vehicle'),
}

#: Every parameter of the node, in declaration order.
PARAMETERS: Final[dict[str, ParamSpec]] = {**NODE_PARAMETERS, **MAPPER_PARAMETERS,
                                           **VEHICLE_PARAMETERS}


def mapper_default(name: str) -> Any:
    """The built-in value of a :data:`MAPPER_PARAMETERS` entry as a dataclass default (lists
    become tuples: a frozen configuration must not share a mutable default)."""
    value = MAPPER_PARAMETERS[name].default
    return tuple(value) if isinstance(value, list) else value


@dataclass(frozen=True)
class NodeSettings:
    """Validated node-level settings plus the estimator and vehicle-input configurations."""

    mapper: MapperConfig
    vehicle: VehicleConfig
    velocity_topic: str
    depth_topic: str
    qos: str
    qos_depth: int
    shed_backlog: int
    reorder_timeout: float
    update_cost_warn: float
    velocity_message: str
    imu_topic: str
    odometry_topic: str
    vehicle_depth_topic: str
    vehicle_depth_message: str
    multibeam_topic: str
    map_frame: str
    base_frame: str
    map_origin: list[float] | None
    vertical_datum: str
    path_rate_hz: float
    path_max_published: int
    map_rate_hz: float
    diagnostics_rate_hz: float
    map_resolution: float
    map_margin: float
    map_max_points: int
    unobserved_variance: float
    refine_when_busy: str
    refine_priority: str


def node_settings(values: Mapping[str, Any]) -> NodeSettings:
    """Build the settings from checked values of every :data:`PARAMETERS` entry.

    Raises:
        ValidationError: the estimator configuration is inconsistent (e.g. refine_min_samples
            above refine_max_samples), named as in :class:`MapperConfig`.
    """
    # Imported here: stream.config imports this table for its defaults.
    from wiener_mapping.stream.config import MapperConfig
    from wiener_mapping.stream.vehicle import VehicleConfig

    mapper = MapperConfig(**{k: values[k] for k in MAPPER_PARAMETERS})
    vehicle = VehicleConfig(**{k: values[k] for k in VEHICLE_PARAMETERS})
    origin = values['map_origin']
    if origin is not None:
        check_map_origin(origin)
    return NodeSettings(mapper=mapper, vehicle=vehicle,
                        **{k: values[k] for k in NODE_PARAMETERS})


def check_map_origin(origin: object) -> list[float]:
    """``[latitude, longitude]`` in degrees, latitude in [-90, 90], longitude in [-180, 180].

    Raises:
        ValidationError: anything else, naming ``map_origin``.
    """
    values = list(origin) if isinstance(origin, (list, tuple)) else None
    if values is None or len(values) != 2 or not all(isinstance(v, (int, float)) for v in values):
        msg = f'map_origin: expected [latitude, longitude] in degrees, got {origin!r}'
        raise ValidationError(msg)
    lat, lon = (float(v) for v in values)
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        msg = f'map_origin: latitude must lie in [-90, 90] and longitude in [-180, 180], got {values}'
        raise ValidationError(msg)
    return [lat, lon]


def _cell(text: str) -> str:
    return text.replace('|', '\\|')


def _value_text(value: object) -> str:
    if value is None:
        return 'unset'
    if isinstance(value, list):
        if len(value) > 3 and len(set(value[1:])) == 1:
            return f'`[{value[0]!r}, {value[1]!r} ×{len(value) - 1}]`'
        return f'`[{", ".join(repr(v) for v in value)}]`'
    if isinstance(value, str):
        return f'`{value}`' if value else "`''`"
    if isinstance(value, bool):
        return f'`{str(value).lower()}`'
    return f'`{value!r}`'


def _limits_text(spec: ParamSpec) -> str:
    if spec.choices:
        return ', '.join(f'`{c}`' for c in spec.choices)
    if spec.low is None or spec.high is None:
        return ''
    def num(x: float) -> str:
        return str(x) if isinstance(x, int) else f'{x:g}'

    return f'[{num(spec.low)}, {num(spec.high)}]'


def markdown() -> str:
    """``docs/parameters.md``: the table by group, one row per parameter."""
    lines = [
        f'# Parameters of `{NODE_NAME}`',
        '',
        '<!-- Generated from wiener_mapping/params.py by '
        '`python -m wiener_mapping.params > docs/parameters.md`; do not edit. -->',
        '',
        'Every parameter of the estimator node, from the one parameter table '
        '(`wiener_mapping/params.py`). The node declares them read-only and reads them once at '
        'startup; `wiener-mapping map --params FILE` reads the same file with the same checks. '
        '[`config/estimator.yaml`](../config/estimator.yaml) sets every one of them, with a '
        'longer comment per key.',
        '',
        '- **Types are strict** (ROS 2): a double needs a decimal point (`2.0`, not `2`), also '
        'inside lists (`[0.01]`, not `[1]`); `-p rate_hz:=20` is an integer and is refused '
        'for a double.',
        '- **Covariances** given as a list take 1 value (isotropic), 2 (diagonal) or 4 '
        '(row-major 2×2).',
        '- **Ranges** are inclusive. An invalid value stops the node with one line naming the '
        'parameter (exit status 2).',
        '- **Block key**: the parameters apply under `estimator_node:` for a node in the root '
        'namespace; in a namespace use `/**/estimator_node:` (docs/ros.md §4). Unknown names '
        'and a file without a block for the node are warned about.',
        '',
    ]
    for key, title in GROUPS.items():
        rows = [(n, s) for n, s in PARAMETERS.items() if s.group == key]
        lines += [f'## {title}', '',
                  '| parameter | type | default | unit | range or choices | meaning |',
                  '|---|---|---|---|---|---|']
        for name, spec in rows:
            lines.append(f'| `{name}` | {spec.type_name} | {_value_text(spec.default)} | '
                         f'{_cell(spec.unit)} | {_cell(_limits_text(spec))} | '
                         f'{_cell(spec.description)} |')
        lines.append('')
    return '\n'.join(lines)


__all__ = ['DEFAULT_PRIOR_LOWER', 'DEFAULT_PRIOR_UPPER', 'FILTERS', 'GROUPS', 'MAPPER_PARAMETERS',
           'MAP_MODELS', 'MOTION_INPUTS', 'NODE_NAME', 'NODE_PARAMETERS', 'PARAMETERS',
           'QOS_CHOICES', 'REFINE_BUSY_CHOICES', 'REFINE_METHODS', 'SEABED_PARAMETERS',
           'SONAR_INPUTS', 'TYPE_NAMES', 'VEHICLE_DEPTH_INPUTS', 'VEHICLE_PARAMETERS',
           'NodeSettings', 'ParamSpec', 'check_map_origin', 'mapper_default', 'markdown',
           'node_settings']


if __name__ == '__main__':
    sys.stdout.write(markdown())
