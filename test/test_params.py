"""The parameter table is the one source: MapperConfig and NodeSettings agree with it, and its
checks give the node's one-line messages."""

from __future__ import annotations

import dataclasses

import pytest

from wiener_mapping.errors import ValidationError
from wiener_mapping.params import (GROUPS, MAPPER_PARAMETERS, NODE_PARAMETERS, PARAMETERS,
                                   VEHICLE_PARAMETERS, NodeSettings, ParamSpec, node_settings)
from wiener_mapping.stream.config import MapperConfig

def test_mapper_config_fields_are_the_mapper_parameters_with_their_defaults() -> None:
    fields = [f for f in dataclasses.fields(MapperConfig) if f.init]
    assert [f.name for f in fields] == list(MAPPER_PARAMETERS)
    for f in fields:
        default = MAPPER_PARAMETERS[f.name].default
        assert f.default == (tuple(default) if isinstance(default, list) else default), f.name


def test_vehicle_config_fields_are_the_vehicle_parameters_with_their_defaults() -> None:
    from wiener_mapping.stream.vehicle import VehicleConfig

    fields = [f for f in dataclasses.fields(VehicleConfig) if f.init]
    assert [f.name for f in fields] == list(VEHICLE_PARAMETERS)
    for f in fields:
        assert f.default == VEHICLE_PARAMETERS[f.name].default, f.name


def test_map_origin_is_checked() -> None:
    values = {n: (list(s.default) if isinstance(s.default, list) else s.default)
              for n, s in PARAMETERS.items()}
    assert node_settings({**values, 'map_origin': [59.9, 10.7]}).map_origin == [59.9, 10.7]
    for bad in ([91.0, 0.0], [0.0, 181.0], [1.0]):
        with pytest.raises(ValidationError, match='map_origin'):
            node_settings({**values, 'map_origin': bad})


def test_node_settings_fields_are_the_node_parameters() -> None:
    names = [f.name for f in dataclasses.fields(NodeSettings)]
    assert names == ['mapper', 'vehicle', *NODE_PARAMETERS]
    values = {n: (list(s.default) if isinstance(s.default, list) else s.default)
              for n, s in PARAMETERS.items()}
    settings = node_settings(values)
    assert settings.qos_depth == 1000 and settings.mapper.sync_slop == 0.05


def test_every_entry_is_grouped_described_and_typed() -> None:
    assert set(PARAMETERS) == set(NODE_PARAMETERS) | set(MAPPER_PARAMETERS) | set(
        VEHICLE_PARAMETERS)
    for name, spec in PARAMETERS.items():
        assert spec.group in GROUPS, name
        assert spec.description and '\n' not in spec.description, name
        assert spec.kind in (bool, int, float, str, list), name
        if spec.low is not None:
            assert spec.kind in (int, float), name
        if spec.choices:
            assert spec.kind is str and spec.default in spec.choices, name


def test_a_default_that_fails_its_own_checks_is_refused_at_definition() -> None:
    with pytest.raises(ValueError, match='invalid default'):
        ParamSpec(5, 'Hz', 'rate', 0, 1)
    with pytest.raises(ValueError, match='invalid default'):
        ParamSpec('fast', '', 'qos', choices=('reliable',))
    with pytest.raises(ValueError, match='both low and high'):
        ParamSpec(1.0, '', 'x', low=0.0)


@pytest.mark.parametrize(('name', 'value', 'message'), [
    ('sync_slop', 1, 'sync_slop: expected a floating-point number (write 2.0, not 2), got 1'),
    ('sync_slop', True, 'sync_slop: expected a floating-point number (write 2.0, not 2), got True'),
    ('sync_queue_size', 2.0, 'sync_queue_size: expected an integer, got 2.0'),
    ('sync_queue_size', 0, 'sync_queue_size: 0 is outside [1, 100000] messages (messages held '
                           'per input while pairing)'),
    ('qos', 'fast', "qos: expected one of reliable, sensor_data, got 'fast'"),
    ('velocity_frame', 3, 'velocity_frame: expected a string, got 3'),
    ('process_noise', [1], 'process_noise: expected a list of floating-point numbers (write '
                           '[1.0, 2.0]), got [1]'),
    ('process_noise', [], 'process_noise: expected a list of floating-point numbers'),
    ('prior_lower', 0.5, 'prior_lower: expected a list of floating-point numbers'),
])
def test_check_gives_one_line_naming_the_parameter(name: str, value: object,
                                                   message: str) -> None:
    with pytest.raises(ValidationError) as info:
        PARAMETERS[name].check(name, value)
    assert str(info.value).startswith(message)


def test_check_returns_plain_values() -> None:
    assert PARAMETERS['basis_frequencies'].check('basis_frequencies', []) is None
    assert PARAMETERS['process_noise'].check('process_noise', (0.1, 0.2)) == [0.1, 0.2]
    assert PARAMETERS['sync_slop'].check('sync_slop', 0.02) == 0.02


def test_the_simulator_uses_the_same_spec_type() -> None:
    pytest.importorskip('rclpy')
    from wiener_mapping_sim.sim_node import PARAMETERS as SIM_PARAMETERS

    assert all(type(spec) is ParamSpec for spec in SIM_PARAMETERS.values())
