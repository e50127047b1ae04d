"""The estimation core must import no ROS: nodes are thin adapters around it."""

from __future__ import annotations

import subprocess
import sys

import pytest

CORE = ['wiener_mapping.models', 'wiener_mapping.models.fourier', 'wiener_mapping.models.moments',
        'wiener_mapping.models.prior', 'wiener_mapping.models.frequencies', 'wiener_mapping.models.base',
        'wiener_mapping.filters', 'wiener_mapping.filters.base', 'wiener_mapping.filters.thesis',
        'wiener_mapping.filters.joint', 'wiener_mapping.filters.rbpf',
        'wiener_mapping.filters.dual_bpf_kf', 'wiener_mapping.filters.driver', 'wiener_mapping.smc',
        'wiener_mapping.smc.resampling', 'wiener_mapping.smc.particle_filter',
        'wiener_mapping.smc.psem', 'wiener_mapping.smc.pgas', 'wiener_mapping.batch.dual_estimator',
        'wiener_mapping.batch.smoother', 'wiener_mapping.tools.refine_worker',
        'wiener_mapping.stream.mapper', 'wiener_mapping.stream.matcher', 'wiener_mapping.stream.samples',
        'wiener_mapping.stream.inputs', 'wiener_mapping.stream.integration', 'wiener_mapping.stream.guard',
        'wiener_mapping.stream.refine_window', 'wiener_mapping.stream.stats',
        'wiener_mapping.stream.config', 'wiener_mapping.params', 'wiener_mapping.io.params_file',
        'wiener_mapping.io.messages', 'wiener_mapping.io.cdr', 'wiener_mapping.io.products',
        'wiener_mapping.io.inputs', 'wiener_mapping.stream.vehicle',
        'wiener_mapping.record', 'wiener_mapping.metrics', 'wiener_mapping.validation',
        'wiener_mapping_sim.survey']

#: Bag files and offline mapping: rosbags and mcap, but no ROS client library or message package.
BAGS = ['wiener_mapping.io.bags', 'wiener_mapping.tools.offline', 'wiener_mapping.tools.cli']

ROS = ['rclpy', 'rosidl_runtime_py', 'std_msgs', 'geometry_msgs', 'sensor_msgs', 'nav_msgs',
       'builtin_interfaces', 'diagnostic_msgs', 'rcl_interfaces']


#: For the bag modules: the command line with its 'map' subcommand, as ``wiener-mapping map``
#: builds it.
_CLI = 'from wiener_mapping.tools.cli import build_parser\nbuild_parser()\n'


#: The bag player and recorder: no estimation stack (scipy and the filters are most of a
#: node's start-up CPU, bench/node_startup.py).
BAG_NODES = ['wiener_mapping.ros.bag_record', 'wiener_mapping.ros.bag_replay']


@pytest.mark.parametrize(('modules', 'forbidden', 'extra'),
                         [(CORE, [*ROS, 'rosbags', 'mcap'], ''), (BAGS, ROS, _CLI),
                          (BAG_NODES, ['scipy'], '')],
                         ids=['core', 'bags', 'bag-nodes'])
def test_modules_import_no_forbidden_package(modules: list[str], forbidden: list[str],
                                            extra: str) -> None:
    code = ('import sys\n'
            f'for m in {modules!r}: __import__(m)\n'
            + extra
            + f"bad = sorted(m for m in sys.modules if m.split('.')[0] in {set(forbidden)!r})\n"
            'print(",".join(bad))\n')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, check=True,
                         timeout=60)
    assert out.stdout.strip() == '', f'imports forbidden modules: {out.stdout.strip()}'


#: Packages of the estimation core in layer order: each imports only the ones before it
#: (docs/architecture.md).
LAYERS = ['models', 'smc', 'filters', 'batch']


def test_models_smc_and_filters_import_only_the_layers_before_them() -> None:
    import ast
    from pathlib import Path
    root = Path(__file__).resolve().parents[1] / 'wiener_mapping'
    bad = []
    for i, layer in enumerate(LAYERS):
        later = {f'wiener_mapping.{name}' for name in LAYERS[i + 1:]} | {
            'wiener_mapping.stream', 'wiener_mapping.io', 'wiener_mapping.tools',
            'wiener_mapping.ros'}
        for path in sorted((root / layer).glob('*.py')):
            for node in ast.walk(ast.parse(path.read_text())):
                names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                         else [node.module or ''] if isinstance(node, ast.ImportFrom) else [])
                bad += [f'{layer}/{path.name} imports {n}' for n in names
                        if any(n == p or n.startswith(p + '.') for p in later)]
    assert not bad, '\n'.join(bad)
