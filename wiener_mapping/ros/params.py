"""Parameters of the estimator node: one table with default, unit, range and meaning.

Every parameter is declared read-only with a descriptor (description with unit, range or
choices), read once at startup and validated; an invalid value raises
:class:`~wiener_mapping.errors.ValidationError` with a one-line message that names the parameter.
Estimator parameters have the names of the :class:`~wiener_mapping.stream.mapper.MapperConfig`
fields, so its messages name the parameter too. ``config/estimator.yaml`` documents them all.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import (InvalidParameterTypeException, InvalidParameterValueException,
                              ParameterUninitializedException)
from rclpy.node import Node
from rclpy.parameter import Parameter

from wiener_mapping.models.fourier import PRESETS
from wiener_mapping.errors import ValidationError
from wiener_mapping.stream.mapper import (DEFAULT_PRIOR_LOWER, DEFAULT_PRIOR_UPPER, FILTERS,
                                     INTEGRATION_RULES, MapperConfig)

QOS_CHOICES = ('reliable', 'sensor_data')


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: default (``None``: an unset float list), unit, meaning, range, choices."""

    default: Any
    unit: str
    description: str
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] = ()


#: Node-level parameters (topics, QoS, output rates and formats).
NODE_PARAMETERS: dict[str, ParamSpec] = {
    'velocity_topic': ParamSpec('/auv/velocity', '', 'geometry_msgs/TwistStamped input'),
    'depth_topic': ParamSpec('/auv/sonar/depth', '', 'sensor_msgs/Range input'),
    'qos': ParamSpec('reliable', '', 'input QoS: reliable (keep-last qos_depth) or sensor_data '
                     '(best effort, keep-last qos_depth)', choices=QOS_CHOICES),
    'qos_depth': ParamSpec(50, 'messages', 'history depth of the input subscriptions', 1, 100000),
    'map_frame': ParamSpec('map', '', 'frame of every output'),
    'path_rate_hz': ParamSpec(1.0, 'Hz', 'rate of ~/path (0 disables)', 0.0, 1000.0),
    'map_rate_hz': ParamSpec(0.2, 'Hz', 'rate of ~/map (0 disables)', 0.0, 1000.0),
    'diagnostics_rate_hz': ParamSpec(1.0, 'Hz', 'rate of /diagnostics', 0.001, 1000.0),
    'map_resolution': ParamSpec(0.5, 'm', 'grid spacing of ~/map', 1e-3, 1e6),
    'map_margin': ParamSpec(2.0, 'm', 'border of ~/map around the surveyed area', 0.0, 1e6),
    'map_max_points': ParamSpec(20000, 'points', 'cap on ~/map points (coarsens the grid)',
                                1, 10_000_000),
    'unobserved_variance': ParamSpec(1e6, 'm^2 or rad^2', 'pose variance of z, roll, pitch, '
                                     'yaw (not estimated)', 1e-9, 1e12),
}

#: Estimator parameters (names of the MapperConfig fields).
MAPPER_PARAMETERS: dict[str, ParamSpec] = {
    'basis_preset': ParamSpec('thesis', '', 'frequency preset', choices=PRESETS),
    'basis_frequencies': ParamSpec(None, 'rad/m', 'explicit frequencies [fx0, fy0, fx1, fy1, '
                                   '...] (first [0, 0]); overrides basis_preset'),
    'prior_lower': ParamSpec(list(DEFAULT_PRIOR_LOWER), 'm', 'prior box lower bounds (1 or K)'),
    'prior_upper': ParamSpec(list(DEFAULT_PRIOR_UPPER), 'm', 'prior box upper bounds (1 or K)'),
    'measurement_variance': ParamSpec(0.01, 'm^2', 'sonar variance when Range.variance is 0',
                                      1e-12, 1e6),
    'process_noise': ParamSpec([0.01], 'm^2/s', 'process-noise density Q (1, 2 or 4 values)'),
    'initial_position': ParamSpec([0.0, 0.0], 'm', 'prior mean [x, y] of the first position'),
    'initial_covariance': ParamSpec([0.01], 'm^2', 'prior covariance of the first position '
                                    '(1, 2 or 4 values)'),
    'sync_slop': ParamSpec(0.05, 's', 'maximum stamp spread of a velocity/depth pair', 0.0, 10.0),
    'sync_queue_size': ParamSpec(50, 'messages', 'messages held per input while pairing',
                                 1, 100000),
    'velocity_min_period': ParamSpec(0.0, 's', 'lower bound on the velocity stamp gap (0: none)',
                                     0.0, 10.0),
    'depth_min_period': ParamSpec(0.05, 's', 'lower bound on the sonar stamp gap (0: none)',
                                  0.0, 10.0),
    'velocity_frame': ParamSpec('', '', "expected velocity frame_id ('' accepts any)"),
    'depth_frame': ParamSpec('', '', "expected sonar frame_id ('' accepts any)"),
    'filter': ParamSpec('joint', '', 'online filter: joint (default; keeps the x-theta '
                        'cross-covariance, docs/model.md §8), thesis (Algorithm 6 as published), rbpf '
                        '(particle filter) or dual_bpf_kf (the thesis baseline)',
                        choices=FILTERS),
    'rbpf_particles': ParamSpec(200, 'particles', 'particle count of filter rbpf', 1, 1_000_000),
    'rbpf_outlier_probability': ParamSpec(0.01, '', 'outlier probability in the rbpf '
                                          'likelihood', 0.0, 0.999),
    'rbpf_seed': ParamSpec(0, '', 'seed of the rbpf random numbers', 0, 2**31 - 1),
    'dual_bpf_kf_particles': ParamSpec(1000, 'particles', 'particle count of filter dual_bpf_kf',
                                       1, 1_000_000),
    'innovation_gate': ParamSpec(4.0, 'sigma', 'outlier gate on the innovation (0 disables)',
                                 0.0, 1e6),
    'innovation_saturation': ParamSpec(2.0, 'sigma', 'joint filter: innovations beyond this are '
                                       'applied as if this large (0 disables)', 0.0, 1e6),
    'velocity_integration': ParamSpec('zero_order_hold', '', 'velocity integration rule',
                                      choices=INTEGRATION_RULES),
    'max_velocity_gap': ParamSpec(0.5, 's', 'longest tolerated velocity gap', 1e-6, 1e6),
    'velocity_gap_variance': ParamSpec(0.25, 'm^2/s^2', 'velocity error variance over a gap',
                                       0.0, 1e6),
    'time_jump_threshold': ParamSpec(5.0, 's', 'backward stamp jump that resets the estimator',
                                     1e-6, 1e9),
    'refine_max_samples': ParamSpec(300, 'pairs', 'refine window length', 2, 100000),
    'refine_min_samples': ParamSpec(20, 'pairs', 'fewest pairs a refinement accepts', 2, 100000),
    'refine_epsilon': ParamSpec(1e-4, 'm', 'dual estimator convergence threshold', 1e-15, 1e3),
    'refine_max_iterations': ParamSpec(100, 'iterations', 'dual estimator iteration cap',
                                       1, 100000),
    'path_max_poses': ParamSpec(10000, 'poses', 'length of the filtered path history',
                                1, 10_000_000),
    'innovation_window': ParamSpec(50, 'updates', 'window of the innovation RMS', 1, 1_000_000),
}

PARAMETERS: dict[str, ParamSpec] = {**NODE_PARAMETERS, **MAPPER_PARAMETERS}

_TYPE_NAMES = {bool: 'a boolean (true/false)', int: 'an integer',
               float: 'a floating-point number (write 2.0, not 2)', str: 'a string',
               list: 'a list of floating-point numbers (write [1.0, 2.0])'}


@dataclass(frozen=True)
class NodeSettings:
    """Validated node-level settings plus the estimator configuration."""

    mapper: MapperConfig
    velocity_topic: str
    depth_topic: str
    qos: str
    qos_depth: int
    map_frame: str
    path_rate_hz: float
    map_rate_hz: float
    diagnostics_rate_hz: float
    map_resolution: float
    map_margin: float
    map_max_points: int
    unobserved_variance: float


def _num(value: float | None) -> str:
    return str(value) if isinstance(value, int) else f'{value:g}'


def descriptor(name: str, spec: ParamSpec) -> ParameterDescriptor:
    """The read-only descriptor of ``spec`` (description with unit, range, choices)."""
    unit = f' [{spec.unit}]' if spec.unit else ''
    desc = ParameterDescriptor(name=name, description=spec.description + unit, read_only=True)
    if spec.choices:
        desc.additional_constraints = 'one of: ' + ', '.join(spec.choices)
    if spec.low is not None and spec.high is not None:
        if isinstance(spec.default, float):
            desc.floating_point_range = [FloatingPointRange(
                from_value=float(spec.low), to_value=float(spec.high), step=0.0)]
        elif isinstance(spec.default, int) and not isinstance(spec.default, bool):
            desc.integer_range = [IntegerRange(
                from_value=int(spec.low), to_value=int(spec.high), step=1)]
    return desc


def _override_text(node: Node, name: str) -> str:
    # rclpy keeps the rejected command-line/YAML value only in the node's overrides
    override = getattr(node, '_parameter_overrides', {}).get(name)
    return 'an invalid value' if override is None else repr(override.value)


def declare(node: Node, name: str, spec: ParamSpec) -> Any:
    """Declare one parameter and return its value (``None`` for an unset float list).

    Raises:
        ValidationError: wrong type or out of range (one line naming the parameter).
    """
    desc = descriptor(name, spec)
    try:
        if spec.default is None:
            node.declare_parameter(name, Parameter.Type.DOUBLE_ARRAY, desc)
            try:
                value = node.get_parameter(name).value
            except ParameterUninitializedException:
                return None
            return None if value is None else list(value)
        value = node.declare_parameter(name, spec.default, desc).value
    except InvalidParameterTypeException:
        kind = type(spec.default) if spec.default is not None else list
        msg = f'{name}: expected {_TYPE_NAMES[kind]}, got {_override_text(node, name)}'
        raise ValidationError(msg) from None
    except InvalidParameterValueException:
        unit = f' {spec.unit}' if spec.unit else ''
        msg = (f'{name}: {_override_text(node, name)} is outside [{_num(spec.low)}, '
               f'{_num(spec.high)}]{unit} ({spec.description})')
        raise ValidationError(msg) from None
    if isinstance(spec.default, list):
        value = list(value)
    if spec.choices and value not in spec.choices:
        msg = f'{name}: expected one of {", ".join(spec.choices)}, got {value!r}'
        raise ValidationError(msg)
    return value


def read_parameters(node: Node) -> NodeSettings:
    """Declare every parameter of :data:`PARAMETERS` on ``node``, validate, return the settings.

    Raises:
        ValidationError: the first invalid parameter, named in the message.
    """
    values = {name: declare(node, name, spec) for name, spec in PARAMETERS.items()}
    mapper = MapperConfig(**{k: values[k] for k in MAPPER_PARAMETERS})
    return NodeSettings(mapper=mapper, **{k: values[k] for k in NODE_PARAMETERS})
