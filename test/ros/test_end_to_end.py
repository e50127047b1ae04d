"""sim_node → estimator_node → ~/refine, each in its own process over real DDS (wiener-mapping demo).

Thresholds. The survey seabed's prior box (θ₀ ∈ [35, 45], θₙ ∈ [0.2, 0.8]) has an expected squared
error of 10²/12 + 10·0.6²/12 ≈ 8.6 m² before any data. On this 120 s lawnmower the thesis filter
reaches 0.09 and the joint filter 0.001 (the core's accuracy tests show the same ordering on the
thesis design, test_joint_filter.py); the bounds below leave a factor of about 5 for the
discretization of the simulation and run-to-run timing, while staying two orders of magnitude
below the prior. "Within 3σ" is the fraction of poses whose Mahalanobis distance to ground truth
is below the 99.73 % point of χ²₂: a consistent filter scores ≈ 1; the thesis filter is known to
become overconfident on lawnmower surveys (docs/model.md §8; 56 % within 3σ in the median of 100
lawnmower runs, and run-to-run DDS timing changes the pairing), so for it the test asks only for
a fifth of the poses.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest


def _demo(tmp_path: Path, *args: str) -> dict:
    out = tmp_path / 'demo.json'
    cmd = [sys.executable, '-m', 'wiener_mapping.tools.cli', 'demo', '--json', str(out),
           '--log-dir', str(tmp_path / 'logs'), *args]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert 'Traceback' not in proc.stderr
    result = json.loads(out.read_text())
    # every node stopped cleanly on SIGINT
    assert result['exit_codes'] == {'sim_node': 0, 'estimator_node': 0}, result['exit_codes']
    for log in (tmp_path / 'logs').glob('*.log'):
        assert 'Traceback' not in log.read_text(), log.name
    return result


@pytest.mark.parametrize(('filt', 'max_theta_error', 'min_within'), [
    ('thesis', 0.5, 0.2),
    ('joint', 0.02, 0.9),
])
def test_sim_to_estimator_end_to_end(tmp_path: Path, filt: str, max_theta_error: float,
                                     min_within: float) -> None:
    res = _demo(tmp_path, '--duration', '120', '--speed', '20', '--seed', '0', '--filter', filt)
    f = res['filter']
    # the statistics below need most of the 1200 poses; the input queues (qos_depth 1000) and
    # the demo's drain-until-quiet keep them on a loaded machine, where the pipeline lags
    assert f['n'] >= 1000, f'only {f["n"]} of 1200 pose estimates matched to ground truth'
    assert f['theta_error'] < max_theta_error, f
    assert f['within_3sigma'] > min_within, f
    assert f['rmse'] < 0.5, f
    assert res['refine']['success'], res['refine']


def test_refine_from_another_process_beats_the_filter_on_a_short_record(tmp_path: Path) -> None:
    """30 s at 10 Hz: the refine window (about 300 pairs) is the whole record from the initial prior,
    so the refinement and the filter see exactly the same data."""
    res = _demo(tmp_path, '--duration', '30', '--speed', '10', '--seed', '0', '--filter', 'thesis')
    assert res['refine']['success'], res['refine']
    # 30 s at 10 Hz: about 300 pairs (the window holds all of them; one more or less at the
    # ends depending on when the simulator's first and last messages are paired)
    assert re.search(r'pairs=(299|30[01]),', res['refine']['message']), res['refine']
    assert 'converged=True' in res['refine']['message']
    assert res['refined']['theta_error'] < res['filter']['theta_error'], res


def test_demo_on_a_real_seabed_maps_with_the_local_model(tmp_path: Path) -> None:
    """``--seabed real``: sim_node over a rescaled DEM, estimator_node with
    config/real_seabed.yaml; ~/refine refines the local model (docs/refinement.md §10), poses
    matched to truth."""
    res = _demo(tmp_path, '--seabed', 'real', '--duration', '30', '--speed', '10', '--seed', '0')
    assert res['seabed'] == 'real'
    assert res['refine']['success'], res['refine']
    assert 'method=survey' in res['refine']['message'], res['refine']
    assert res['refined']['n'] >= 200, res['refined']
    f = res['filter']
    assert f['n'] >= 200, f
    # 30 s of dead reckoning at q = 0.01 m²/s drift ~0.8 m RMS; the estimate stays near it
    assert f['rmse'] < 3.0, f
    logs = {p.name: p.read_text() for p in (tmp_path / 'logs').glob('*.log')}
    assert any("seabed 'real'" in text for text in logs.values()), list(logs)
