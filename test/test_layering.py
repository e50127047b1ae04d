"""The estimation core must import no ROS: nodes are thin adapters around it."""

from __future__ import annotations

import subprocess
import sys

CORE = ['wiener_mapping.models.fourier', 'wiener_mapping.models.moments',
        'wiener_mapping.filters.thesis', 'wiener_mapping.filters.joint', 'wiener_mapping.filters.rbpf',
        'wiener_mapping.smc.baselines', 'wiener_mapping.batch.dual_estimator',
        'wiener_mapping.stream.mapper', 'wiener_mapping.stream.matcher', 'wiener_mapping.stream.samples',
        'wiener_mapping.io.messages', 'wiener_mapping.io.cdr', 'wiener_mapping.params',
        'wiener_mapping.models.base', 'wiener_mapping.filters.base',
        'wiener_mapping.record', 'wiener_mapping.metrics', 'wiener_mapping.validation',
        'wiener_mapping_sim.survey']


def test_core_modules_import_without_any_ros_package() -> None:
    code = ('import sys\n'
            f'for m in {CORE!r}: __import__(m)\n'
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in "
            "{'rclpy', 'rosidl_runtime_py', 'std_msgs', 'geometry_msgs', 'sensor_msgs', 'nav_msgs', 'rosbags', 'mcap'})\n"
            'print(",".join(bad))\n')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, check=True, timeout=60)
    assert out.stdout.strip() == '', f'core imports ROS modules: {out.stdout.strip()}'
