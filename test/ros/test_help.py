"""``estimator_node --help`` and ``sim_node -h`` print usage and exit 0 without ROS.

One process per node (a node's start-up is most of the cost of these tests): each runs the
module as ``python -m`` does and is given one of the two flags; that both flags are recognised,
before and only before ``--ros-args``, is :func:`wants_help`'s test below.
"""

from __future__ import annotations

import subprocess
import sys

import pytest

from wiener_mapping.params import PARAMETERS
from wiener_mapping.ros.runner import wants_help
from wiener_mapping_sim.sim_node import PARAMETERS as SIM_PARAMETERS

#: Runs a module as ``python -m MODULE ARGS`` does, then reports whether ROS was ever
#: initialised (rclpy's default context is valid only after rclpy.init) and which of the
#: packages a node does not need at start-up it imported (scipy.stats and scipy.optimize cost
#: about 1.5 s and 0.5 s of CPU at every start, bench/node_startup.py).
_PROBE = """
import runpy, sys
sys.argv = sys.argv[1:]
try:
    runpy.run_module(sys.argv[0], run_name='__main__', alter_sys=True)
    rc = 0
except SystemExit as stop:
    rc = stop.code
import rclpy
print('ROS-INITIALISED' if rclpy.ok() else 'ROS-NOT-INITIALISED', file=sys.stderr)
heavy = sorted({'scipy.stats', 'scipy.optimize'} & set(sys.modules))
print('HEAVY-IMPORTS:' + ','.join(heavy), file=sys.stderr)
sys.exit(rc)
"""


@pytest.mark.parametrize(('module', 'name', 'flag', 'parameters'), [
    ('wiener_mapping.ros.estimator_node', 'estimator_node', '--help', PARAMETERS),
    ('wiener_mapping_sim.sim_node', 'sim_node', '-h', SIM_PARAMETERS)],
    ids=['estimator_node', 'sim_node'])
def test_help_lists_every_parameter_and_exits_without_starting_a_node(
        module: str, name: str, flag: str, parameters: dict[str, object]) -> None:
    out = subprocess.run([sys.executable, '-c', _PROBE, module, flag], capture_output=True,
                         text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith(f'usage: {name}'), out.stdout[:200]
    for key in parameters:
        assert f'  {key} (default' in out.stdout, key
    assert 'ROS-NOT-INITIALISED' in out.stderr, out.stderr
    assert 'HEAVY-IMPORTS:\n' in out.stderr, out.stderr


def test_help_after_ros_args_is_not_ours() -> None:
    assert wants_help(['--help']) and wants_help(['-h'])
    assert wants_help(['-h', '--ros-args', '-p', 'a:=1'])
    assert wants_help(['--help', '--ros-args', '-p', 'a:=1'])
    assert not wants_help(['--ros-args', '--help']) and not wants_help(['--ros-args', '-h'])
    assert not wants_help([])
