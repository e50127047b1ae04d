"""Parameters of the estimator node on rclpy, from the parameter table of :mod:`wiener_mapping.params`.

Every parameter is declared read-only with a descriptor (description with unit, range or
choices), read once at startup and validated; an invalid value raises
:class:`~wiener_mapping.errors.ValidationError` with a one-line message that names the parameter
(the table's :meth:`~wiener_mapping.params.ParamSpec.check` writes it). Estimator parameters have
the names of the :class:`~wiener_mapping.stream.config.MapperConfig` fields, so its messages name
the parameter too. Names the node is given but does not have (a misspelling) and parameter files
without a block for the node are logged as warnings: rclpy would ignore both silently.

The table's names are re-exported here for the code that imported them from this module.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import (InvalidParameterTypeException, InvalidParameterValueException,
                              ParameterUninitializedException)
from rclpy.node import Node
from rclpy.parameter import Parameter

from wiener_mapping.errors import ValidationError
from wiener_mapping.io.params_file import params_file_paths, unmatched_params_file
from wiener_mapping.params import (MAPPER_PARAMETERS, NODE_PARAMETERS, PARAMETERS, QOS_CHOICES,
                                   NodeSettings, ParamSpec, node_settings)

__all__ = ['MAPPER_PARAMETERS', 'NODE_PARAMETERS', 'PARAMETERS', 'QOS_CHOICES', 'NodeSettings',
           'ParamSpec', 'declare', 'descriptor', 'read_parameters', 'unknown_parameters',
           'warn_about_params_files']


def descriptor(name: str, spec: ParamSpec) -> ParameterDescriptor:
    """The read-only descriptor of ``spec`` (description with unit, range, choices)."""
    unit = f' [{spec.unit}]' if spec.unit else ''
    desc = ParameterDescriptor(name=name, description=spec.description + unit, read_only=True)
    if spec.choices:
        desc.additional_constraints = 'one of: ' + ', '.join(spec.choices)
    if spec.low is not None and spec.high is not None:
        if spec.kind is float:
            desc.floating_point_range = [FloatingPointRange(
                from_value=float(spec.low), to_value=float(spec.high), step=0.0)]
        elif spec.kind is int:
            desc.integer_range = [IntegerRange(
                from_value=int(spec.low), to_value=int(spec.high), step=1)]
    return desc


def _override(node: Node, name: str) -> Parameter | None:
    # rclpy keeps the rejected command-line/YAML value only in the node's overrides
    return getattr(node, '_parameter_overrides', {}).get(name)


def declare(node: Node, name: str, spec: ParamSpec) -> Any:
    """Declare one parameter and return its checked value (``None`` for an unset double array).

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
            return None if value is None else spec.check(name, value)
        default = list(spec.default) if spec.kind is list else spec.default
        value = node.declare_parameter(name, default, desc).value
    except (InvalidParameterTypeException, InvalidParameterValueException):
        override = _override(node, name)
        if override is not None:
            spec.check(name, override.value)      # raises the table's message for the value
        msg = f'{name}: invalid value ({spec.type_name} expected)'
        raise ValidationError(msg) from None
    return spec.check(name, value)


def unknown_parameters(node: Node) -> list[str]:
    """Names the node was given (``-p`` or a params file) but has not declared."""
    return [name for name in getattr(node, '_parameter_overrides', {})
            if not node.has_parameter(name)]


def read_parameters(node: Node) -> NodeSettings:
    """Declare every parameter of :data:`PARAMETERS` on ``node``, validate, return the settings.

    Given names the node does not have are logged as warnings.

    Raises:
        ValidationError: the first invalid parameter, named in the message.
    """
    values = {name: declare(node, name, spec) for name, spec in PARAMETERS.items()}
    for name in unknown_parameters(node):
        node.get_logger().warning(
            f'parameter {name!r} is not a parameter of this node and is ignored (misspelt? '
            'docs/parameters.md lists them all)')
    return node_settings(values)


def warn_about_params_files(node: Node, argv: Sequence[str]) -> None:
    """Log a warning for each ``--params-file`` in ``argv`` with no block for ``node``.

    rclpy applies nothing from such a file and says nothing; the usual cause is a node started
    in a namespace with a plain ``estimator_node:`` key (docs/ros.md §4).
    """
    for path in params_file_paths(argv):
        message = unmatched_params_file(path, node.get_fully_qualified_name())
        if message is not None:
            node.get_logger().warning(message)
