"""bench/real_seabed.py on a short survey: its settings, feed, references and table (docs/real_seabed.md §6)."""

from __future__ import annotations

from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from helpers import load_bench_script
from wiener_mapping.stream.mapper import OnlineMapper


@pytest.fixture(scope='module')
def rs() -> ModuleType:
    return load_bench_script('real_seabed')


def test_the_bench_reads_config_real_seabed(rs: ModuleType) -> None:
    cfg = rs.config('local')
    assert cfg.map_model == 'local' and cfg.map_bounds == (0.0, 60.0, 0.0, 60.0)
    assert cfg.process_noise == (rs.PROCESS_NOISE,)


def test_a_short_survey_feeds_the_mapper(rs: ModuleType) -> None:
    seabed = rs.terrain('jacksboro_a', 0)
    log = rs.simulate(seabed, 0, duration=60.0)
    mapper = OnlineMapper(rs.config('local'))
    updates, times = rs.feed(mapper, log)
    assert len(updates) > 200 and np.all(times >= 0.0)
    # the pings are the survey's: outliers and dropouts as configured, truth at the ping positions
    good = np.isfinite(log.sonar_depths) & ~log.sonar_outliers
    err = log.sonar_depths[good] - seabed.depth(log.sonar_positions[good])
    assert abs(float(np.std(err)) - np.sqrt(rs.SONAR_VARIANCE)) < 0.03
    assert 0.0 < log.sonar_outliers.mean() < 0.1


def test_summary_table_has_a_row_per_terrain_and_method(rs: ModuleType) -> None:
    rec = {'terrain': 't', 'method': 'local', 'seed': 0, 'settings': {}, 'map_rmse': 0.3,
           'map_rmse_track': 0.2, 'position_rmse': 1.0, 'final_error': 3.0, 'nees_median': 2.0,
           'dr_rmse': 3.0, 'us_median': 900.0, 'us_mean': 1000.0, 'grid_dr': 0.5}
    table = rs.summary_table([rec, {**rec, 'seed': 1, 'final_error': 1.0}])
    lines = table.splitlines()
    assert len(lines) == 3 and '| t | local | 2 |' in lines[2] and '| 1/2 |' in lines[2]


def test_the_diagnosis_runs_the_filter_as_the_mapper_does(rs: ModuleType, tmp_path: Path) -> None:
    """bench/real_seabed_diagnose.py drives the local filter ping by ping without the mapper;
    on a short survey it gives the mapper's positions (the same filter and integration)."""
    dg = load_bench_script('real_seabed_diagnose')
    out = tmp_path / 'd.jsonl'
    assert dg.main(['--duration', '60', '--trace', '--results', str(out)]) == 0
    true, est, _cov = dg.run.last
    seabed = rs.terrain('jacksboro_a', 0)
    log = rs.simulate(seabed, 0, duration=60.0)
    updates, _ = rs.feed(OnlineMapper(rs.config('local')), log)
    accepted = np.array([u.position for u in updates])
    # the mapper drops a ping whose velocity has not arrived yet at the end; compare the common part
    n = min(len(accepted), len(est)) - 5
    assert n > 200
    assert np.max(np.abs(accepted[:n] - est[:n])) < 0.05
    line = out.read_text().splitlines()
    assert len(line) == 1 and '"trace"' in line[0]
