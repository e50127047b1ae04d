"""The ROS-free params-file reader gives each node exactly what rclpy gives it."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

from wiener_mapping.io.params_file import matching_blocks, read_blocks

NAMESPACES = ['', '/ns', '/a/b']

PARAMS = """\
/**:
  ros__parameters:
    a: 1
    b: 1
    use_sim_time: false
/**/estimator_node:
  ros__parameters:
    b: 2
    c: 2
/ns/*:
  ros__parameters:
    c: 3
    d: 3
estimator_node:
  ros__parameters:
    e: 4
    types:
      octal: 010
      hex: 0x10
      exp: 1e-4
      dot: 1.
      half: .5
      big: 99999999999999999999
      inf: -.inf
      word: yes
      nul: null
      under: 1_000
      quoted: '1.0'
      doubles: [1e-4, 2.0]
      strings: [a, 'b']
      bools: [true, off]
/*/estimator_node:
  ros__parameters:
    f: 5
ns:
  estimator_node:
    ros__parameters:
      g: 6
/**:
  ros__parameters:
    a: 7
    e: 8
"""

SCRIPT = """
import json, sys
import rclpy
from rclpy.node import Node
rclpy.init(args=['--ros-args', '--params-file', sys.argv[1]])
out = {}
for ns in sys.argv[2:]:
    node = Node('estimator_node', namespace=ns or None)
    out[ns] = {k: (list(p.value) if isinstance(p.value, (list, tuple)) or
                   type(p.value).__name__ == 'array' else p.value)
               for k, p in node._parameter_overrides.items()}
    node.destroy_node()
rclpy.shutdown()
print(json.dumps(out))
"""


def _same(a: object, b: object) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a):
        return math.isnan(b)
    return a == b and type(a) is type(b)


def test_every_namespace_gets_what_rclpy_gives_it(tmp_path: Path) -> None:
    f = tmp_path / 'params.yaml'
    f.write_text(PARAMS)
    proc = subprocess.run([sys.executable, '-c', SCRIPT, str(f), *NAMESPACES],
                          capture_output=True, text=True, timeout=60, check=True)
    rclpy_view = json.loads(proc.stdout.strip().splitlines()[-1])
    blocks = read_blocks(f)
    for ns in NAMESPACES:
        ours: dict[str, object] = {}
        for key in matching_blocks(blocks, f'{ns}/estimator_node'):
            ours.update(blocks[key])
        theirs = rclpy_view[ns]
        assert set(ours) == set(theirs), ns
        for name, value in theirs.items():
            assert _same(ours[name], value), (ns, name, ours[name], value)
    # a repeated key merges into its first appearance: its e: 8 loses to estimator_node's e: 4
    assert rclpy_view['']['a'] == 7 and rclpy_view['']['e'] == 4
    assert rclpy_view['/ns']['g'] == 6
