"""launch/mapping.launch.py starts the simulator only once the estimator listens.

The PyPI ROS wheels ship no ``launch_ros``, so the launch description cannot be run here; its
behaviour is the simulator's ``wait_for_subscribers``, which ``wiener-mapping demo`` runs over
DDS (test/ros/test_end_to_end.py). This test checks that the launch file asks for it.
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _sim_parameters() -> dict[str, ast.expr]:
    tree = ast.parse((ROOT / 'launch' / 'mapping.launch.py').read_text())
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Call) and getattr(node.func, 'id', '') == 'Node'):
            continue
        kw = {k.arg: k.value for k in node.keywords}
        if isinstance(kw.get('executable'), ast.Constant) and kw['executable'].value == 'sim_node':
            params = kw['parameters']
            assert isinstance(params, ast.List)
            out: dict[str, ast.expr] = {}
            for item in params.elts:
                if isinstance(item, ast.Dict):
                    out.update({k.value: v for k, v in zip(item.keys, item.values)
                                if isinstance(k, ast.Constant)})
            return out
    raise AssertionError('no sim_node in launch/mapping.launch.py')


def test_the_simulator_waits_for_the_estimator_subscriptions() -> None:
    value = _sim_parameters().get('wait_for_subscribers')
    assert isinstance(value, ast.Constant) and value.value >= 1
