"""The thesis's online study with the pipeline's health and recovery (docs/health.md §5.8):
the batched joint filter with the batched health statistics of bench/reproduce.py against the
same runs fed message by message through ``OnlineMapper``."""

from __future__ import annotations

from types import ModuleType

import numpy as np
import pytest

from helpers import load_bench_script
from wiener_mapping.filters import FilterPrior, make_filter
from wiener_mapping.stream.health import WARN, HealthMonitor
from wiener_mapping_sim.survey import ThesisDesign

T = 300
#: (0, 0) and (1, 1) never reach a trigger within T; (61, 83) (one of the study's three runs
#: above 1) reaches it at pair 49, as soon as the window is full.
PAIRS = [(0, 0), (1, 1), (61, 83)]


@pytest.fixture(scope='module')
def rp() -> ModuleType:
    return load_bench_script('reproduce')


def _batched(rp: ModuleType, d: ThesisDesign) -> tuple[list[np.ndarray], object, object,
                                                      np.ndarray]:
    """The batched filter over PAIRS step by step through the bench's health block; the levels
    after every pair ``(T + 1, B)``, the BatchHealth, the final summary and the guard steps."""
    f = make_filter('joint', d.basis, d.process_noise_density, d.sigma_v2, gate=4.0,
                    saturation=2.0)
    b = len(PAIRS)
    state = f.initial(FilterPrior(d.prior.mean, d.prior.cov, d.x0_mean, d.step_cov), (b,))
    rec = d.record(*PAIRS[0])
    thetas = np.stack([d.theta(j) for _, j in PAIRS])
    xs = {i: d.trajectory(i) for i, _ in PAIRS}
    y = np.stack([d.basis.features(xs[i]) @ thetas[k] + d.noise(i)
                  for k, (i, _) in enumerate(PAIRS)], axis=1)
    health = rp.BatchHealth(rp.study_mapper_config(d, 4.0, 2.0), b)
    guard = np.full(b, -1)
    levels = []
    for t in range(T + 1):
        state, _, _ = rp._health_block(f, state, rec.displacements[t:t + 1], rec.dts[t:t + 1],
                                       y[t:t + 1], np.zeros(0, dtype=int), health, guard)
        levels.append(health.level.copy())
    return levels, health, f.summary(state), guard


def test_pipeline_equals_the_batched_filter_until_it_acts_and_levels_agree(rp: ModuleType
                                                                          ) -> None:
    d = ThesisDesign(n_steps=T, sigma_w2=0.01)
    levels, health, final, guard = _batched(rp, d)
    levels = np.array(levels)
    assert np.all(guard < 0)
    for k, (i, j) in enumerate(PAIRS):
        r = rp.mapper_run(d, i, j, 4.0, 2.0, levels=True)
        assert r['updates'] == T + 1 and r['rejected'] == 0 and r['velocity_gaps'] == 0
        mine = np.array([lv for lv, _ in r['levels']])
        trig = int(health.trigger_step[k])
        if trig < 0:
            # nothing fired: the same estimate (up to the rounding of u·dt) and the same level
            # after every pair
            assert r['relocalizations'] == 0 and r['first_relocalization_step'] is None
            assert np.allclose(r['theta'], final.theta[k], rtol=0, atol=1e-9)
            assert np.allclose(r['position'], final.position[k], rtol=0, atol=1e-9)
            np.testing.assert_array_equal(mine, levels[:, k])
        else:
            # the pipeline starts its relocalization at the pair the batched trigger names,
            # and agrees on every level before it
            assert r['first_relocalization_step'] == trig == 49
            np.testing.assert_array_equal(mine[:trig], levels[:trig, k])
        # the codes the batched statistics evaluate are the only ones the pipeline raised
        # before it acted
        upto = T + 1 if trig < 0 else trig
        seen = {c for _, codes in r['levels'][:upto] for c in codes}
        assert seen <= set(rp.BATCH_CODES)
    # the trigger of (61, 83) is a gated share of at least 20 %: WARN at least, as the pipeline
    assert levels[49, 2] >= WARN


def test_health_option_writes_its_own_records_and_the_summary(rp: ModuleType, tmp_path) -> None:
    args = ['online', '--methods', 'joint', '--sigma-w2', '0.01', '--steps', '120',
            '--pairs', '0,0', '61,83', '--batch', '2', '--history', '4', '--health',
            '--workers', '1', '--quiet', '--results-dir', str(tmp_path)]
    assert rp.main(args) == 0
    lines = rp.load_results(tmp_path / 'online_0.01_health.jsonl')
    assert not (tmp_path / 'online_0.01.jsonl').exists()
    assert {(ln['i'], ln['j']) for ln in lines} == {(0, 0), (61, 83)}
    by = {(ln['i'], ln['j']): ln for ln in lines}
    assert by[(61, 83)]['acts'] and by[(61, 83)]['trigger_step'] == 49
    assert not by[(0, 0)]['acts'] and by[(0, 0)]['trigger_step'] is None
    assert rp.main(['pipeline', '--results-dir', str(tmp_path)]) == 0
    pipe = rp.load_results(tmp_path / 'pipeline_0.01.jsonl')
    assert [(ln['i'], ln['j']) for ln in pipe] == [(61, 83)]
    assert pipe[0]['relocalizations'] >= 1
    rows = rp.health_rows(lines, {(61, 83): pipe[0]})
    assert rows[2].startswith('| 2 |')
    # the study's summary reads the tagged file as its own group
    groups = rp.load_groups(tmp_path)
    assert [g.label for g in groups] == ["T=120, gate=4σ, saturation=2σ, with the pipeline's "
                                         'health statistics']


def test_observe_truth_counts_the_raw_error_and_the_trigger_pairs_off(rp: ModuleType) -> None:
    """Two constructed runs over 60 pairs: run 0 never gated, its raw error 0.05·t m (first
    beyond OFF_M = 1.5 m at pair 31, max 2.95 m); run 1 gated at every pair, 2 m off all along,
    so every pair from the first full 50-pair window on (pair 49, 11 pairs) is a gated-share
    trigger pair with the position off. Nothing is folded modulo the lattice: a 10 m offset
    counts as 10 m."""
    d = ThesisDesign(n_steps=10, sigma_w2=0.01)
    health = rp.BatchHealth(rp.study_mapper_config(d, 4.0, 2.0), 2)
    window = health.th.window
    steps = window + 10
    truth = np.zeros(2)
    cov = np.broadcast_to(0.01 * np.eye(2), (2, 2, 2))
    for t in range(steps):
        position = np.array([[0.05 * t, 0.0], [0.0, 2.0]])
        health.observe(np.array([0.5, 10.0]), position, cov, np.zeros(2), 1e-4 * np.eye(2))
        health.observe_truth(position, truth, t)
    assert rp.OFF_M == 1.5
    np.testing.assert_allclose(health.max_position_error, [0.05 * (steps - 1), 2.0])
    assert health.first_off_step.tolist() == [31, 0]
    assert health.share_pairs.tolist() == [0, steps - window + 1]
    assert health.share_pairs_off.tolist() == [0, steps - window + 1]
    # a run a whole lattice period away is off by the period
    far = rp.BatchHealth(rp.study_mapper_config(d, 4.0, 2.0), 1)
    far.observe(np.array([0.5]), np.array([[10.0, 0.0]]), cov[:1], np.zeros(2), 1e-4 * np.eye(2))
    far.observe_truth(np.array([[10.0, 0.0]]), truth, 0)
    assert far.max_position_error.tolist() == [10.0] and far.first_off_step.tolist() == [0]


@pytest.mark.parametrize('axes', [(0.7, 0.1), (0.7, 0.7), (0.4, 0.3), (1.2, 0.05)])
def test_the_accuracy_level_is_the_monitor_s_exact_test(rp: ModuleType, axes) -> None:
    """One pair with the position covariance diag(a², b²): the batched level equals the
    monitor's, also for an elongated covariance whose 95 % radius of the major axis (1.71 m
    for 0.7 m × 0.1 m) exceeds the 1.5 m accuracy while the exact probability (0.033) does
    not exceed 5 %."""
    d = ThesisDesign(n_steps=10, sigma_w2=0.01)
    cfg = rp.study_mapper_config(d, 4.0, 2.0)
    cov = np.diag(np.square(axes))
    batch = rp.BatchHealth(cfg, 1)
    level = batch.observe(np.array([0.5]), np.zeros((1, 2)), cov[None], np.zeros(2),
                          1e-4 * np.eye(2))
    monitor = HealthMonitor(cfg.health_thresholds)
    monitor.observe(0.5, cov, 0.0)
    assert int(level[0]) == int(monitor.assess().level), axes
