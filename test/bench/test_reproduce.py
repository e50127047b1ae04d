"""The Monte Carlo reproduction script (bench/reproduce.py) at tiny sizes: run, resume, summary."""

from __future__ import annotations

import json
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from helpers import load_bench_script
from wiener_mapping.filters import FilterPrior, make_filter, run
from wiener_mapping_sim.survey import ThesisDesign


@pytest.fixture(scope='module')
def rp() -> ModuleType:
    return load_bench_script('reproduce')


BATCH = ['batch', '--methods', 'dual', 'psem', 'pgas', 'point', '--sigma-w2', '0.001', '0.01',
         '--trajectories', '3', '--thetas', '2', '--runs', '4', '--steps', '30',
         '--psem-particles', '60', '--psem-smooth', '10', '--psem-iterations', '3',
         '--pgas-particles', '60', '--pgas-iterations', '6', '--pgas-burn-in', '3',
         '--workers', '1', '--quiet']
ONLINE = ['online', '--methods', 'point', 'joint', 'bpfkf', '--sigma-w2', '0.01',
          '--trajectories', '2', '--thetas', '3', '--runs', '5', '--steps', '300', '--batch', '3',
          '--bpfkf-particles', '40', '--history', '12', '--workers', '1', '--quiet']


def _lines(path: Path) -> list[dict]:
    return [json.loads(t) for t in path.read_text().splitlines() if t.strip()]


def test_run_pairs_prefixes_are_spread_out_and_the_order_is_complete(rp: ModuleType) -> None:
    pairs = rp.run_pairs(4, 3)
    assert len(pairs) == len(set(pairs)) == 12
    assert set(pairs) == {(i, j) for i in range(4) for j in range(3)}
    assert pairs[:4] == [(0, 0), (1, 1), (2, 2), (3, 0)]
    assert rp.run_pairs(4, 3, 5) == pairs[:5]
    grid = rp.history_grid(100_000, 50)
    assert grid[0] == 1 and grid[-1] == 100_000 and np.all(np.diff(grid) > 0)


def test_tiny_batch_study_end_to_end_and_resume(rp: ModuleType, tmp_path: Path) -> None:
    assert rp.main([*BATCH, '--results-dir', str(tmp_path)]) == 0
    for sigma in ('0.001', '0.01'):
        lines = _lines(tmp_path / f'batch_{sigma}.jsonl')
        assert len(lines) == 4 * 4
        assert {ln['method'] for ln in lines} == {'dual', 'psem', 'pgas', 'point'}
        assert {(ln['i'], ln['j']) for ln in lines} == set(rp.run_pairs(3, 2, 4))
        for ln in lines:
            assert ln['error'] is not None and ln['error'] >= 0 and ln['seconds'] >= 0
            assert ln['settings']['steps'] == 30 and ln['settings']['input'] == 'uniform'
        dual = [ln for ln in lines if ln['method'] == 'dual']
        assert all(ln['iterations'] >= 1 and isinstance(ln['converged'], bool) for ln in dual)
        assert all(ln['iterations'] == 3 for ln in lines if ln['method'] == 'psem')
    before = {p.name: p.read_text() for p in tmp_path.glob('*.jsonl')}
    assert rp.main([*BATCH, '--results-dir', str(tmp_path)]) == 0      # everything done: no-op
    assert {p.name: p.read_text() for p in tmp_path.glob('*.jsonl')} == before
    # a larger subset runs only the new pairs
    bigger = [*BATCH, '--runs', '5', '--methods', 'dual', '--results-dir', str(tmp_path)]
    assert rp.main(bigger) == 0
    assert len(_lines(tmp_path / 'batch_0.001.jsonl')) == 4 * 4 + 1


def test_tiny_online_study_history_and_batched_filter(rp: ModuleType, tmp_path: Path) -> None:
    assert rp.main([*ONLINE, '--results-dir', str(tmp_path)]) == 0
    lines = _lines(tmp_path / 'online_0.01.jsonl')
    assert len(lines) == 3 * 5
    grid = rp.history_grid(300, 12)
    for ln in lines:
        assert len(ln['history']) == grid.size
        assert ln['iterations'] == 301 and ln['settings']['input'] == 'multisine'
        assert ln['history'][-1] == pytest.approx(ln['error'], rel=1e-3)   # t = T is the last point
    # the batched chunk equals the plain single-run filter on the design's own record
    design = ThesisDesign(n_steps=300, sigma_w2=0.01)
    for ln in (ln for ln in lines if ln['method'] == 'point'):
        rec = design.record(ln['i'], ln['j'])
        f = make_filter('thesis', design.basis, design.process_noise_density, design.sigma_v2)
        state = f.initial(FilterPrior(design.prior.mean, design.prior.cov, design.x0_mean,
                                      design.step_cov))
        out = run(f, state, rec.displacements, rec.dts, rec.depths)
        err = float(np.sum((out.summary.theta - design.theta(ln['j'])) ** 2))
        assert ln['error'] == pytest.approx(err, rel=1e-5)
    n = len(lines)
    assert rp.main([*ONLINE, '--results-dir', str(tmp_path)]) == 0
    assert len(_lines(tmp_path / 'online_0.01.jsonl')) == n


def test_summary_statistics_equal_numpy_and_figures_are_written(rp: ModuleType,
                                                               tmp_path: Path) -> None:
    res = tmp_path / 'results'
    assert rp.main([*ONLINE, '--methods', 'point', 'bpfkf', '--results-dir', str(res)]) == 0
    assert rp.main([*BATCH, '--methods', 'dual', 'point', '--results-dir', str(res)]) == 0
    groups = rp.load_groups(res)
    assert {(g.study, g.method) for g in groups} == {('online', 'point'), ('online', 'bpfkf'),
                                                      ('batch', 'dual'), ('batch', 'point')}
    for g in groups:
        e = np.array(g.errors, dtype=float)
        st = rp.summarize(g.errors)
        assert st['n'] == e.size and st['n_failed'] == 0
        assert st['mean'] == pytest.approx(np.mean(e))
        assert st['std'] == pytest.approx(np.std(e))
        assert st['median'] == pytest.approx(np.median(e))
        assert st['Q1'] == pytest.approx(np.percentile(e, 25))
        assert st['Q3'] == pytest.approx(np.percentile(e, 75))
        assert st['IQR'] == pytest.approx(np.percentile(e, 75) - np.percentile(e, 25))
    st = rp.summarize([1.0, None, 3.0])
    assert st['n'] == 2 and st['n_failed'] == 1 and st['mean'] == 2.0
    out = tmp_path / 'summary.md'
    figs = tmp_path / 'figures'
    assert rp.main(['summary', '--results-dir', str(res), '--figures-dir', str(figs),
                    '--output', str(out)]) == 0
    text = out.read_text()
    assert '| 0.01 | dual BPF-KF | thesis | 10000 | 99.59 |' in text
    assert 'Iterations and run time' in text
    for name in ('reproduction_batch_error_hist.png', 'reproduction_online_error_vs_t.png',
                 'reproduction_online_final_box.png'):
        assert (figs / name).stat().st_size > 1000


def test_same_seed_same_errors_also_across_worker_counts(rp: ModuleType, tmp_path: Path) -> None:
    args = ['batch', '--methods', 'dual', 'psem', '--sigma-w2', '0.01', '--trajectories', '2',
            '--thetas', '2', '--steps', '20', '--psem-particles', '40', '--psem-smooth', '8',
            '--psem-iterations', '2', '--quiet']

    def errors(path: Path) -> dict:
        return {(ln['method'], ln['i'], ln['j']): ln['error'] for ln in _lines(path)}

    assert rp.main([*args, '--workers', '1', '--results-dir', str(tmp_path / 'a')]) == 0
    assert rp.main([*args, '--workers', '2', '--results-dir', str(tmp_path / 'b')]) == 0
    assert rp.main([*args, '--workers', '1', '--seed', '1', '--results-dir', str(tmp_path / 'c')]) == 0
    a, b, c = (errors(tmp_path / d / 'batch_0.01.jsonl') for d in 'abc')
    assert len(a) == 8 and a == b
    assert a != c
