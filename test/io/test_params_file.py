"""Parameter files read without ROS, by rcl's rules (test/ros/test_params_file_vs_rclpy.py
checks the same files against rclpy itself)."""

from __future__ import annotations

import logging
import math
from pathlib import Path

import pytest

from wiener_mapping.errors import ValidationError
from wiener_mapping.io.params_file import (load_node_settings, node_pattern, params_file_paths,
                                           read_blocks, unmatched_params_file)


def _file(tmp_path: Path, text: str) -> Path:
    f = tmp_path / 'p.yaml'
    f.write_text(text)
    return f


@pytest.mark.parametrize(('key', 'matches'), [
    ('estimator_node', ['/estimator_node']),
    ('/estimator_node', ['/estimator_node']),
    ('/**', ['/estimator_node', '/ns/estimator_node', '/a/b/estimator_node']),
    ('/**/estimator_node', ['/estimator_node', '/ns/estimator_node', '/a/b/estimator_node']),
    ('/ns/estimator_node', ['/ns/estimator_node']),
    ('/ns/*', ['/ns/estimator_node']),
    ('/*/estimator_node', ['/ns/estimator_node']),
    ('/*', ['/estimator_node']),
])
def test_block_keys_match_like_rclpy(key: str, matches: list[str]) -> None:
    names = ['/estimator_node', '/ns/estimator_node', '/a/b/estimator_node']
    got = [n for n in names if node_pattern(key).fullmatch(n)]
    assert got == matches


def test_blocks_nest_names_merge_repeats_and_flatten_parameters(tmp_path: Path) -> None:
    f = _file(tmp_path, '/**:\n  ros__parameters:\n    a: 1\n'
                        'ns:\n  estimator_node:\n    ros__parameters:\n      b: {c: 2, d: 3}\n'
                        '/**:\n  ros__parameters:\n    a: 4\n    e: 5\n')
    blocks = read_blocks(f)
    assert list(blocks) == ['/**', 'ns/estimator_node']       # order of first appearance
    assert blocks['/**'] == {'a': 4, 'e': 5}
    assert blocks['ns/estimator_node'] == {'b.c': 2, 'b.d': 3}


@pytest.mark.parametrize(('text', 'value'), [
    ('1', 1), ('010', 8), ('0x10', 16), ('+5', 5), ('1.0', 1.0), ('1.', 1.0), ('.5', 0.5),
    ('1e-4', 1e-4), ('1.0e5', 1e5), ('08', 8.0), ('99999999999999999999', 1e20),
    ('.inf', math.inf), ('-.inf', -math.inf), ('inf', math.inf), ('0x1p3', 8.0),
    ('true', True), ('yes', True), ('On', True), ('n', False), ('off', False),
    ('null', 'null'), ('~', '~'), ('1_000', '1_000'), ("'1.0'", '1.0'), ('"true"', 'true'),
    ('abc', 'abc'), ('[1.0, 2.0]', [1.0, 2.0]), ('[]', []), ("''", ''),
])
def test_scalars_are_typed_as_rcl_types_them(tmp_path: Path, text: str, value: object) -> None:
    f = _file(tmp_path, f'estimator_node:\n  ros__parameters:\n    x: {text}\n')
    got = read_blocks(f)['estimator_node']['x']
    assert got == value and type(got) is type(value)


def test_nan_is_a_double(tmp_path: Path) -> None:
    f = _file(tmp_path, 'estimator_node:\n  ros__parameters:\n    x: .nan\n    y: nan\n')
    assert all(math.isnan(v) for v in read_blocks(f)['estimator_node'].values())


@pytest.mark.parametrize(('text', 'match'), [
    ('estimator_node:\n  ros__parameters:\n    x:\n', r'estimator_node: x: no value \(line 3\)'),
    ('estimator_node:\n  ros__parameters:\n    x: [1, 2.0]\n', 'a list must hold values of one'),
    ('estimator_node:\n  x: 1\n', 'has a value before "ros__parameters"'),
    ('ros__parameters:\n  x: 1\n', 'needs a node name'),
    ('/ns/estimator_node/:\n  ros__parameters:\n    x: 1\n', 'must not be empty or end with'),
    ('- 1\n', 'expected a mapping of node names'),
    ('estimator_node: [1, 2\n', 'not valid YAML'),
])
def test_malformed_files_are_refused_in_one_line(tmp_path: Path, text: str, match: str) -> None:
    f = _file(tmp_path, text)
    with pytest.raises(ValidationError, match=match) as info:
        read_blocks(f)
    assert '\n' not in str(info.value) and str(f) in str(info.value)


def test_settings_apply_matching_blocks_in_order_later_winning(tmp_path: Path) -> None:
    f = _file(tmp_path, '/**/estimator_node:\n  ros__parameters:\n    sync_slop: 0.02\n'
                        '    map_frame: world\n'
                        '/auv/estimator_node:\n  ros__parameters:\n    sync_slop: 0.03\n'
                        'estimator_node:\n  ros__parameters:\n    sync_slop: 0.04\n')
    root, _ = load_node_settings(f)
    assert root.mapper.sync_slop == 0.04 and root.map_frame == 'world'
    ns, _ = load_node_settings(f, '/auv/estimator_node')
    assert ns.mapper.sync_slop == 0.03
    with pytest.raises(ValidationError, match='no parameters for /other/estimator_node'):
        load_node_settings(_file(tmp_path, 'estimator_node:\n  ros__parameters: {}\n'),
                           '/other/estimator_node')


def test_unset_basis_frequencies_and_strict_types(tmp_path: Path) -> None:
    f = _file(tmp_path, 'estimator_node:\n  ros__parameters:\n    basis_frequencies: []\n'
                        '    refine_epsilon: 1e-5\n')
    s, _ = load_node_settings(f)
    assert s.mapper.basis_frequencies is None and s.mapper.refine_epsilon == 1e-5
    f = _file(tmp_path, 'estimator_node:\n  ros__parameters:\n    refine_epsilon: "1e-5"\n')
    with pytest.raises(ValidationError, match="refine_epsilon: expected a floating-point number"):
        load_node_settings(f)
    f = _file(tmp_path, 'estimator_node:\n  ros__parameters:\n    refine_min_samples: 400\n'
                        '    refine_max_samples: 300\n')
    with pytest.raises(ValidationError, match=r'p.yaml: refine_min_samples: 400 exceeds'):
        load_node_settings(f)


def test_unknown_names_are_returned_and_misspellings_warned(tmp_path: Path,
                                                            caplog: pytest.LogCaptureFixture
                                                            ) -> None:
    f = _file(tmp_path, 'estimator_node:\n  ros__parameters:\n    use_sim_time: false\n'
                        '    sync_slpo: 0.1\n    qos_overrides:\n      x: 1\n')
    with caplog.at_level(logging.WARNING, logger='wiener_mapping.io.params_file'):
        _, ignored = load_node_settings(f)
    assert ignored == ['use_sim_time', 'sync_slpo', 'qos_overrides.x']
    (record,) = caplog.records
    assert "unknown parameter 'sync_slpo' for /estimator_node, ignored (misspelt?" in \
        record.getMessage()


def test_params_file_arguments_and_unmatched_files(tmp_path: Path) -> None:
    argv = ['prog', '--params-file', 'not_ros.yaml', '--ros-args', '-p', 'a:=1', '--params-file',
            'a.yaml', '-r', '__ns:=/x', '--', '--params-file', 'b.yaml', '--ros-args',
            '--params-file', 'c.yaml']
    assert params_file_paths(argv) == ['a.yaml', 'c.yaml']
    f = _file(tmp_path, 'estimator_node:\n  ros__parameters:\n    qos_depth: 10\n')
    assert unmatched_params_file(f, '/estimator_node') is None
    message = unmatched_params_file(f, '/auv/estimator_node')
    assert message is not None and 'no block applies to /auv/estimator_node' in message
    assert '"/**/estimator_node:"' in message
    assert unmatched_params_file(tmp_path / 'missing.yaml', '/estimator_node') is None
