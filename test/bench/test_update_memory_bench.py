"""bench/update_memory.py on a short survey: what the kept update records hold."""

from __future__ import annotations

from helpers import load_bench_script


def test_the_memory_bench_reports_the_records_of_a_short_local_survey() -> None:
    um = load_bench_script('update_memory')
    r = um.measure('local', 10.0)
    assert r['updates'] > 20 and r['theta_size'] > 0
    # each record keeps at least its own θ and 2×2 covariance alive
    assert r['held_mb_per_update'] * 1e6 > 8 * (r['theta_size'] + 4)
    assert isinstance(r['shares_filter_memory'], bool)
    assert r['max_rss_mb'] > 0 and len(r['estimates_sha256']) == 16
