"""bench/cloud_trace.py: the companion cloud's mode along one survey (docs/health.md §5.14)."""

from __future__ import annotations

import numpy as np

from helpers import load_bench_script


def test_the_trace_is_the_run_of_the_bench_and_shows_the_cloud_on_the_track() -> None:
    ct = load_bench_script('cloud_trace')
    sv = load_bench_script('surveys')
    s = ct.series('A', 'mild', 0, 'nominal', 'joint_margin_cloud')
    record = sv.run_one('lawnmower', 'mild', 0, 'joint_margin_cloud', 'A', 'nominal')
    # fed in the bench's order: the same run (its final raw error over the last tenth, and
    # the same re-centrings)
    tail = max(1, len(s['error']) // 10)
    assert np.mean(s['error'][-tail:]) == record['final_raw_error']
    assert s['recentres'][-1] == record['recentres']
    # a nominal run: the cloud's main mode holds the weight and stays on the track
    assert np.median(s['mode_weight']) > 0.9
    assert np.max(s['mode_error'][len(s['t']) // 10:]) < 1.5
    lines = ct.table(s, 60.0)
    assert len(lines) == 1 + 10 and lines[0].split()[:3] == ['t,', 's', 'error']
