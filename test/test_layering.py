"""The estimation core must import no ROS: nodes are thin adapters around it."""

from __future__ import annotations

import subprocess
import sys

CORE = ['wiener_mapping.basis', 'wiener_mapping.dbs', 'wiener_mapping.point_filter',
        'wiener_mapping.rbpf',
        'wiener_mapping.dual_estimator', 'wiener_mapping.record', 'wiener_mapping.synchronizer',
        'wiener_mapping.joint_filter', 'wiener_mapping.metrics', 'wiener_mapping.baselines',
        'wiener_mapping.pipeline',
        'wiener_mapping.validation', 'wiener_mapping_sim.survey']


def test_core_modules_import_without_any_ros_package() -> None:
    code = ('import sys\n'
            f'for m in {CORE!r}: __import__(m)\n'
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in "
            "{'rclpy', 'rosidl_runtime_py', 'std_msgs', 'geometry_msgs', 'sensor_msgs', 'nav_msgs', 'rosbags', 'mcap'})\n"
            'print(",".join(bad))\n')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, check=True, timeout=60)
    assert out.stdout.strip() == '', f'core imports ROS modules: {out.stdout.strip()}'
