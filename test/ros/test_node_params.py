"""estimator_node warns about what rclpy would ignore silently: misspelt names, unmatched files."""

from __future__ import annotations

import signal
from pathlib import Path

from ros_harness import assert_clean_exit, start_node, unique_namespace, wait_for

MODULE = 'wiener_mapping.ros.estimator_node'
CONFIG = Path(__file__).resolve().parents[2] / 'config' / 'estimator.yaml'


def test_misspelt_parameters_and_a_file_for_another_name_are_warned_about(request) -> None:
    ns = unique_namespace(request.node.name)
    with start_node(MODULE, {'sync_slpo': 0.1}, params_file=CONFIG,
                    remaps={'__ns': ns}) as proc:
        wait_for(lambda: 'no block applies' in proc.stderr_text()
                 or proc.poll() is not None, 30.0, what='the params-file warning')
        err = proc.stderr_text()
        assert "parameter 'sync_slpo' is not a parameter of this node" in err, err
        assert f'no block applies to {ns}/estimator_node' in err, err
        assert '"/**/estimator_node:"' in err
        assert proc.stop(signal.SIGINT) == 0
    assert_clean_exit(proc)
