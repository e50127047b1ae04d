"""The survey benchmark (bench/surveys.py): one run per filter, resume and summary."""

from __future__ import annotations

import json
from pathlib import Path
from types import ModuleType

import pytest

from helpers import load_bench_script


@pytest.fixture(scope='module')
def sv() -> ModuleType:
    return load_bench_script('surveys')


def test_default_filter_localizes_on_a_lawnmower_survey(sv: ModuleType) -> None:
    # seed 0, mild relief: 600 s, ~2800 pairs with jitter, 5 % dropouts and 2 % 5 m outliers
    r = sv.run_one('lawnmower', 'mild', 0, 'joint')
    assert r['updates'] > 2500 and r['true_outliers'] > 20
    assert not r['diverged']
    assert r['position_rmse'] < 0.5 < r['dead_reckoning_rmse']
    assert r['theta_error'] < 0.01
    assert r['within_3sigma'] > 0.9          # consistent: the 3σ ellipse holds ~99.7 % ideally
    assert r['numerical'] == 0


def test_thesis_filter_is_overconfident_on_the_same_survey(sv: ModuleType) -> None:
    r = sv.run_one('lawnmower', 'mild', 0, 'thesis')
    assert r['within_3sigma'] < 0.9


def test_run_resumes_and_summary_tables_the_records(sv: ModuleType, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / 'runs.jsonl'
    args = ['run', '--surveys', 'multisine', '--reliefs', 'mild', '--methods', 'joint',
            '--seeds', '2', '--workers', '1', '--quiet', '--results', str(out)]
    assert sv.main(args) == 0
    lines = [json.loads(x) for x in out.read_text().splitlines()]
    assert sorted(r['seed'] for r in lines) == [0, 1]
    assert sv.main(args) == 0                                    # nothing left to do
    assert len(out.read_text().splitlines()) == 2
    capsys.readouterr()
    assert sv.main(['summary', '--results', str(out), '--no-figure']) == 0
    table = capsys.readouterr().out
    assert '| multisine | mild | joint | 2 |' in table


def test_health_table_counts_a_recovered_loss_as_detected_not_as_a_false_alarm(
        sv: ModuleType) -> None:
    def rec(seed: int, final: float, worst: float, error: bool) -> dict:
        return {'generator': 'B', 'variant': 'nominal', 'survey': 'lawnmower', 'relief': 'mild',
                'method': 'joint', 'seed': seed, 'lost': final > sv.DIVERGED_M,
                'max_raw_error': worst, 'first_error_s': 10.0 if error else None,
                'first_warn_s': 5.0, 'relocalizations': 1,
                'error_while_final_off': error and final > sv.DIVERGED_M}

    records = [rec(0, 0.1, 0.3, False), rec(1, 0.1, 0.4, True),      # never off: 1 false of 2
               rec(2, 0.2, 4.0, True), rec(3, 0.2, 3.0, False),      # recovered: 1 of 2 flagged
               rec(4, 6.0, 6.5, True)]                                # lost: 1 of 1 flagged
    row = sv.health_table(records).splitlines()[2]
    assert '| 5 | 1 | 1 of 1 | 1 of 1 | 1 of 2 | 1 of 2 (50 %) | 4 (100 %) | 5 (5) |' in row
    # flagged at the start only, not while it was off: detected by the first count only
    records[-1]['error_while_final_off'] = False
    row = sv.health_table(records).splitlines()[2]
    assert '| 5 | 1 | 1 of 1 | 0 of 1 | 1 of 2 |' in row


def test_a_rerun_of_the_relocalized_runs_is_completed_from_its_baseline(sv: ModuleType) -> None:
    """``health --baseline``: the reruns replace their scenarios, the baseline's runs without a
    relocalization stand for themselves (under the rerun's method), a relocalized scenario
    without a rerun is refused."""
    def rec(seed: int, method: str, relocs: int, final: float) -> dict:
        return {'generator': 'B', 'variant': 'nominal', 'survey': 'lawnmower', 'relief': 'mild',
                'method': method, 'seed': seed, 'relocalizations': relocs,
                'final_raw_error': final}

    base = [rec(0, 'joint', 0, 0.1), rec(1, 'joint', 2, 5.0), rec(2, 'joint', 0, 0.2)]
    out = sv._with_baseline([rec(1, 'joint_margin', 1, 0.1)], base)  # noqa: SLF001
    assert [(r['seed'], r['method'], r['final_raw_error']) for r in out] == [
        (0, 'joint_margin', 0.1), (1, 'joint_margin', 0.1), (2, 'joint_margin', 0.2)]
    with pytest.raises(SystemExit, match='no rerun'):
        sv._with_baseline([rec(0, 'joint_margin', 0, 0.1)], base)  # noqa: SLF001


def test_the_known_map_reference_keeps_the_true_map(sv: ModuleType) -> None:
    """``known_map``: θ's prior is the true θ with variance 1e-8 m² per coefficient, so its
    estimate stays there (‖θ − θ̂‖² ≪ the learning filter's 1e-4..1e-3) and the vehicle is
    localized against the true seabed."""
    r = sv.run_one('lawnmower', 'mild', 0, 'known_map')
    assert r['settings']['map_prior'] == 'truth'
    # 11 coefficients of prior variance 1e-8: E‖θ − θ̂‖² = tr Σθ ≤ 1.1e-7 (depths only shrink
    # Σθ); Markov's inequality puts 10 times that at probability ≤ 10 %, and it is far lower
    # for a sum of 11 squared Gaussians
    assert r['theta_error'] < 1.1e-6
    assert not r['lost'] and r['numerical'] == 0


def test_compare_pairs_two_methods_by_seed(sv: ModuleType, tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    def rec(seed: int, method: str, lost: bool, flagged: bool) -> dict:
        return {'generator': 'A', 'variant': '5x', 'survey': 'lawnmower', 'relief': 'mild',
                'method': method, 'seed': seed, 'lost': lost,
                'first_error_s': 3.0 if flagged else None}

    ref = [rec(0, 'known_map', True, False), rec(1, 'known_map', False, False),
           rec(2, 'known_map', True, True), rec(3, 'known_map', False, False)]
    learn = [rec(0, 'joint_margin', True, True), rec(1, 'joint_margin', True, True),
             rec(2, 'joint_margin', False, False)]          # seed 3 not run: not paired
    row = sv.paired_table(ref, learn).splitlines()[2]
    assert row == '| A | 5x | lawnmower | mild | 3 | 2 | 1 of 2 | 2 | 2 of 2 | 1 | 1 (2) | 1 (1) |'
    with pytest.raises(SystemExit, match='one method'):
        sv.paired_table(ref + learn, learn)
    # the command line: each file's method picked from files holding several
    mine, other = tmp_path / 'mine.jsonl', tmp_path / 'other.jsonl'
    mine.write_text(''.join(json.dumps(r) + '\n' for r in ref + learn))
    other.write_text(''.join(json.dumps(r) + '\n' for r in learn + ref))
    capsys.readouterr()
    assert sv.main(['compare', '--results', str(mine), '--methods', 'known_map', '--other',
                    str(other), '--other-methods', 'joint_margin']) == 0
    assert capsys.readouterr().out.splitlines()[2] == row


@pytest.mark.parametrize(('variant', 'noise', 'outlier', 'dropout'), [
    ('5x_noise', 5.0, 0.01, 0.02), ('5x_faults', 1.0, 0.05, 0.10), ('5x', 5.0, 0.05, 0.10)])
def test_the_parts_of_the_5x_variant(sv: ModuleType, variant: str, noise: float,
                                     outlier: float, dropout: float) -> None:
    """Generator B under each part of ``5x``: its process noise and the measured shares of
    outliers and dropouts (3000 pings: binomial, within 4 standard deviations)."""
    data = sv.generate_b('lawnmower', 'mild', 0, variant)
    assert data.process_noise == pytest.approx(noise * sv.PROCESS_NOISE)
    pings = int(sv.DURATION_S * sv.SONAR_HZ)
    kept = data.depths.size
    assert abs(1 - kept / pings - dropout) < 4 * (dropout * (1 - dropout) / pings) ** 0.5
    assert abs(data.outliers / kept - outlier) < 4 * (outlier * (1 - outlier) / kept) ** 0.5


def test_departure_is_the_first_update_off_with_the_window_before_it(sv: ModuleType) -> None:
    import numpy as np  # noqa: PLC0415

    t = np.arange(100) * 0.2                      # 20 s of updates at 5 Hz
    error = np.zeros((100, 2))
    error[60:, 1] = 2.0                           # off by 2 m from 12 s on
    gated = np.zeros(100, dtype=bool)
    gated[50:55] = True                           # 10 s..10.8 s gated: 1.2 s without a depth
    trace = {'t': t, 'error': error, 'dead_reckoning': np.ones((100, 2)),
             'std': np.full(100, 0.3), 'theta_error': np.zeros(100), 'gated': gated,
             'slope': np.full(100, 0.5), 'curvature_var': np.full(100, 0.005)}
    d = sv.departure(trace, threshold=1.5, window_s=20.0)
    assert d is not None
    assert d['t'] == pytest.approx(12.0) and d['error'] == pytest.approx(2.0)
    assert d['dead_reckoning'] == pytest.approx(2 ** 0.5)
    assert d['gated_share'] == pytest.approx(5 / 61)       # updates 0..60, window from t[0]
    assert d['longest_blind_s'] == pytest.approx(1.2)
    assert d['curvature_ratio'] == pytest.approx(0.005 / sv.SONAR_VARIANCE)
    assert sv.departure({**trace, 'error': np.zeros((100, 2))}) is None
