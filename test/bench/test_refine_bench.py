"""The refinement benchmark (bench/refine.py): one run, the generators and the summary."""

from __future__ import annotations

from types import ModuleType

import numpy as np
import pytest

from helpers import load_bench_script


@pytest.fixture(scope='module')
def rb() -> ModuleType:
    return load_bench_script('refine')


def test_one_run_refines_the_path_to_its_known_map_bound(rb: ModuleType) -> None:
    # seed 0, lawnmower, mild relief: ~2800 pairs; the refined path is the smoother's
    r = rb.run_one('lawnmower', 'mild', 'default', 0)
    assert not r['online_diverged'] and r['converged'] and r['pairs'] > 2500
    assert r['refined_path_rmse'] < 0.8 * r['online_path_rmse']
    # the known map bounds the path: the refined one is within 10 % of it
    assert r['refined_path_rmse'] < 1.1 * r['known_map_path_rmse']
    assert 0.5 < r['refined_nees_median'] < 5.0
    # the regression on the true positions bounds θ: both estimates that must also find the
    # path are far above it (docs/refinement.md §8: 10–30× on this bench)
    assert r['known_position_theta_error'] < 0.3 * min(r['online_theta_error'],
                                                      r['refined_theta_error'])
    assert 0.5 < r['known_position_theta_error'] / r['known_position_theta_bound'] < 2.0
    table = rb.summary_table([r])
    assert '| default | lawnmower | mild | 1 | 0 |' in table


def test_the_generators_differ_as_documented(rb: ModuleType) -> None:
    _, base = rb.simulate('multisine', 'mild', 1, 'default', 120.0)
    _, faults = rb.simulate('multisine', 'mild', 1, 'faults', 120.0)
    _, noisy = rb.simulate('multisine', 'mild', 1, 'velocity_noise', 120.0)
    gaps = np.diff(faults.sonar_times)
    assert np.sum(gaps >= rb.GAP_S - 0.5) == rb.GAPS
    assert len(faults.sonar_times) < len(base.sonar_times)
    # measured velocity = the profile's (the default generator's measured one) + white noise
    # of density Q + the current; the mean to 5 standard errors of the noise
    extra = noisy.velocities - base.velocities
    std = np.sqrt(rb.sv.PROCESS_NOISE / rb.sv.VELOCITY_DT)
    assert abs(float(np.mean(extra)) - rb.CURRENT_MS) < 5 * std / np.sqrt(extra.size)
    assert abs(float(np.std(extra)) / std - 1.0) < 0.05


def test_the_seabed_table_has_one_row_per_terrain_and_model(rb: ModuleType) -> None:
    row = {'terrain': 'fractal', 'seed': 0, 'method': 'hsgp', 'K': 378, 'pairs': 4300,
           'online_map_rmse': 0.4, 'refined_map_rmse': 0.3, 'online_map_rmse_track': 0.3,
           'refined_map_rmse_track': 0.2, 'online_path_rmse': 0.5, 'refined_path_rmse': 0.4,
           'online_nees_median': 2.0, 'refined_nees_median': 1.5, 'iterations': 20,
           'converged': True, 'seconds': 30.0, 'load': 3.0}
    table = rb.seabed_table([row, {**row, 'seed': 1, 'refined_map_rmse': 0.5}])
    assert '| fractal | hsgp (378) | 2 | 4300 | 0.400 → 0.400 | 0.300 → 0.200 | 50 % |' in table
    assert table.rstrip().endswith('| 0.80 | – | – | 1.5–1.5 |')
    bound = {**row, 'known_map_path_rmse': 0.2, 'true_start_path_rmse': 0.1,
             'true_start_map_rmse': 0.25}
    table = rb.seabed_table([bound, {**bound, 'seed': 1, 'known_map_path_rmse': 0.3}])
    assert table.rstrip().endswith('| 0.80 | 0.250 (0.50) | 0.100 / 0.250 | 1.5–1.5 |')


@pytest.mark.slow
def test_the_prior_variants_refine_one_window_two_ways(rb: ModuleType) -> None:
    # a one-minute survey (~300 pairs): every variant refines the same window from the online
    # path and from the truth, and the fitted prior rebuilds the model from the fit
    rows = rb.prior_one('jacksboro_a', 0, ('config', 'fitted prior'), duration_s=60.0)
    config, fitted = rows
    assert config['pairs'] == fitted['pairs'] > 250
    assert config['residual_std'] == 0.75
    assert fitted['residual_std'] == pytest.approx(
        np.sqrt(max(fitted['fit_noise_std'] ** 2 - 0.01, 0.0)))
    assert 2.0 <= fitted['fit_length_scale'] <= 40.0
    for r in rows:
        for start in ('refined', 'true_start'):
            assert np.isfinite(r[f'{start}_cost']) and np.isfinite(r[f'{start}_log_det'])
            assert r[f'{start}_path_rmse'] > 0.0
    table = rb.prior_table(rows)
    assert table.count('| jacksboro_a |') == 2
    pref = (config['true_start_cost'] + config['true_start_log_det'] - config['refined_cost']
            - config['refined_log_det'])
    assert f'| {pref:+.0f} … {pref:+.0f} | {int(pref < 0)} of 1 |' in table


def test_the_prior_table_counts_where_the_truth_is_preferred(rb: ModuleType) -> None:
    row = {'terrain': 'fractal', 'seed': 0, 'variant': 'config', 'K': 1148, 'residual_std': 0.75,
           'online_path_rmse': 2.0, 'refined_path_rmse': 1.6, 'online_map_rmse': 0.6,
           'refined_map_rmse': 0.5, 'refined_nees_median': 2.0, 'true_start_path_rmse': 1.0,
           'true_start_map_rmse': 0.4, 'true_start_cost': -10.0, 'true_start_log_det': 5.0,
           'refined_cost': -20.0, 'refined_log_det': 4.0, 'refined_iterations': 10}
    # J + log_det from the truth − from the online path: +11 and −9 (the truth preferred)
    table = rb.prior_table([row, {**row, 'seed': 1, 'refined_cost': 0.0},
                            {**row, 'variant': 'sigma_b 0.5', 'residual_std': 0.5}])
    lines = table.splitlines()
    assert len(lines) == 4 and '| config |' in lines[2] and '| sigma_b 0.5 |' in lines[3]
    assert lines[2].endswith('| 0.80 | 0.600 → 0.500 | 2.00 | 1.00 / 0.400 | -9 … +11 | '
                             '1 of 2 | 10 |')
