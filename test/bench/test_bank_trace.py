"""bench/bank_trace.py: the components behind an accuracy ERROR (docs/health.md §5.11)."""

from __future__ import annotations

from helpers import load_bench_script


def test_the_trace_shows_the_light_mode_behind_the_nominal_accuracy_error() -> None:
    bt = load_bench_script('bank_trace')
    # nominal A mild seed 2: two equal modes about 2 m apart, then 0.84 : 0.16 at 29.4 s with
    # the light one 1.86 m from the published position, p = 0.16 > 0.05 (the only ERROR)
    lines = bt.trace('A', 'mild', 2, 'nominal', 'joint_bank', 29.0, 29.5, 1, 2)
    assert len(lines) >= 2
    assert 'OK' in lines[0] and 'M 2 nearest' in lines[0] and '[0.50' in lines[0]
    error = [x for x in lines if 'ERROR' in x]
    assert len(error) == 1 and 'accuracy' in error[0] and '[0.84' in error[0]
    p = float(error[0].split(' p ')[1].split()[0])
    assert 0.1 < p < 0.2
