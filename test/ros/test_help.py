"""``estimator_node --help`` and ``sim_node --help`` print usage and exit 0 without ROS."""

from __future__ import annotations

import subprocess
import sys

import pytest

from wiener_mapping.params import PARAMETERS
from wiener_mapping.ros.runner import wants_help

#: Runs a node's main with --help, then reports whether ROS was ever initialised: rclpy's
#: default context is valid only after rclpy.init.
_PROBE = """
import sys, importlib
mod = importlib.import_module(sys.argv[1])
rc = mod.main([sys.argv[1], *sys.argv[2:]])
import rclpy
print('ROS-INITIALISED' if rclpy.ok() else 'ROS-NOT-INITIALISED', file=sys.stderr)
sys.exit(rc)
"""


@pytest.mark.parametrize(('module', 'name', 'param'), [
    ('wiener_mapping.ros.estimator_node', 'estimator_node', 'motion_input'),
    ('wiener_mapping_sim.sim_node', 'sim_node', 'vehicle_sensors')])
@pytest.mark.parametrize('flag', ['--help', '-h'])
def test_help_prints_usage_and_exits_without_starting_a_node(module: str, name: str,
                                                            param: str, flag: str) -> None:
    out = subprocess.run([sys.executable, '-c', _PROBE, module, flag], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith(f'usage: {name}'), out.stdout[:200]
    assert f'  {param} (default' in out.stdout
    assert 'ROS-NOT-INITIALISED' in out.stderr, out.stderr


def test_estimator_help_lists_every_parameter() -> None:
    out = subprocess.run([sys.executable, '-m', 'wiener_mapping.ros.estimator_node', '--help'],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    for key in PARAMETERS:
        assert f'  {key} (default' in out.stdout, key


def test_help_after_ros_args_is_not_ours() -> None:
    assert wants_help(['--help']) and wants_help(['-h', '--ros-args', '-p', 'a:=1'])
    assert not wants_help(['--ros-args', '--help']) and not wants_help([])
