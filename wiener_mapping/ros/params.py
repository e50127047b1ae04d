"""Parameters of the estimator node as ROS parameters (the table is :mod:`wiener_mapping.params`).

Every parameter is declared read-only with a descriptor (description with unit, range or
choices), read once at startup and validated; an invalid value raises
:class:`~wiener_mapping.errors.ValidationError` with a one-line message that names the parameter.
Estimator parameters have the names of the :class:`~wiener_mapping.stream.mapper.MapperConfig`
fields, so its messages name the parameter too. ``config/estimator.yaml`` documents them all.
"""

from __future__ import annotations

from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import (InvalidParameterTypeException, InvalidParameterValueException,
                              ParameterUninitializedException)
from rclpy.node import Node
from rclpy.parameter import Parameter

from wiener_mapping.errors import ValidationError
from wiener_mapping.params import (MAPPER_PARAMETERS, NODE_PARAMETERS, PARAMETERS, QOS_CHOICES,
                                   NodeSettings, ParamSpec)
from wiener_mapping.stream.mapper import MapperConfig

__all__ = ['MAPPER_PARAMETERS', 'NODE_PARAMETERS', 'PARAMETERS', 'QOS_CHOICES', 'NodeSettings',
           'ParamSpec', 'declare', 'descriptor', 'read_parameters']

_TYPE_NAMES = {bool: 'a boolean (true/false)', int: 'an integer',
               float: 'a floating-point number (write 2.0, not 2)', str: 'a string',
               list: 'a list of floating-point numbers (write [1.0, 2.0])'}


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
