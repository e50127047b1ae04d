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


def test_acceptance_table_takes_each_runs_ratio_to_its_own_references(rs: ModuleType) -> None:
    rec = {'terrain': 't', 'method': 'local', 'seed': 0, 'map_rmse': 0.3, 'grid_true': 0.2,
           'grid_dr': 0.5, 'position_rmse': 1.0, 'known_rmse': 0.5, 'dr_rmse': 2.0,
           'final_error': 3.0, 'nees_median': 2.0}
    other = {**rec, 'terrain': 'u', 'seed': 1, 'map_rmse': 0.6, 'grid_true': 0.3,
             'position_rmse': 3.0, 'known_rmse': 1.0, 'final_error': 1.0, 'nees_median': 4.0}
    lines = rs.acceptance_table([rec, other]).splitlines()
    assert len(lines) == 5 and '(≤ 1.3)' in lines[0]
    assert lines[2] == '| t | local | 1 | 1.50 | 1/1 | 2.00 | 0.50 | 1/1 | 2.00 |'
    # pooled last: medians of the per-run ratios (1.5 and 2.0; 2.0 and 3.0; 0.5 and 1.5)
    assert lines[4] == '| all | local | 2 | 1.75 | 1/2 | 2.50 | 1.00 | 1/2 | 3.00 |'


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


def test_a_short_multibeam_survey_runs_through_the_vehicle_inputs(rs: ModuleType,
                                                                  monkeypatch) -> None:
    monkeypatch.setattr(rs, 'DURATION_S', 8.0)
    rec = rs.run_beams('fractal', 0, 16)
    assert rec['beams'] == 16 and rec['updates'] >= 30
    assert np.isfinite(rec['map_rmse']) and np.isfinite(rec['position_rmse'])
    single = {**rec, 'beams': 0, 'map_rmse': 2 * rec['map_rmse'],
              'position_rmse': 3 * rec['position_rmse']}
    lines = rs.beams_table([single, rec]).splitlines()
    assert len(lines) == 4 and '| 2.0 | 3.0 |' in lines[3]
    assert rec['beams_corrupted'] > 0 and not rec['known_map']
    # the bench's split of the checks is the vehicle inputs' own count: every beam the spike
    # test dropped was corrupted or not, every corrupted beam was dropped (above the sonar or
    # as a spike) or passed, and the count without the filter is the same
    assert rec['beams_spiked'] == rec['beams_corrupted_spiked'] + rec['beams_clean_spiked']
    assert rec['beams_above_sonar'] == rec['beams_corrupted_above'] > 0
    assert rec['beams_corrupted'] == rec['beams_corrupted_above'] + \
        rec['beams_corrupted_spiked'] + rec['beams_corrupted_passed']
    drops = rs.beam_drops('fractal', 0, 16)
    assert drops['corrupted'] == rec['beams_corrupted']
    assert all(drops[k] == rec[f'beams_{k}'] for k in ('corrupted_above', 'corrupted_spiked',
                                                       'corrupted_passed', 'clean_spiked'))


@pytest.mark.slow  # an 8 s multibeam survey with 1148 bumps
def test_the_known_map_reference_starts_from_the_fitted_terrain(rs: ModuleType,
                                                                 monkeypatch) -> None:
    """``--known-map`` (docs/multibeam.md §9): the map starts as the ridge fit to the truth,
    held with a prior variance of 1e-6 m², and the table marks the row."""
    monkeypatch.setattr(rs, 'DURATION_S', 8.0)
    rec = rs.run_beams('fractal', 0, 16, known_map=True)
    assert rec['known_map'] and np.isfinite(rec['position_rmse'])
    table = rs.beams_table([{**rec, 'beams': 0, 'known_map': False}, rec])
    assert 'fractal (known map)' in table


def test_the_footprint_cover_keeps_every_bump_within_reach() -> None:
    from wiener_mapping.filters.local import footprint_cover
    from wiener_mapping.models.local import LocalBasis
    model = LocalBasis((0.0, 30.0, 0.0, 30.0), 'matern32', 6.0, 1.5)
    rng = np.random.default_rng(2)
    offsets = np.stack([rng.normal(0, 0.05, 128), np.linspace(-7.0, 7.0, 128)], axis=1)
    cover, slack = footprint_cover(offsets, 0.25)
    assert cover.shape[0] < 64 and slack == 0.25
    d = np.linalg.norm(offsets[:, None, :] - cover[None, :, :], axis=-1).min(axis=1)
    assert d.max() <= slack
    m = np.array([15.0, 15.0])
    feats = np.arange(1, model.size)
    full = set(model.support_points(m + offsets, 0.5, feats).tolist())
    assert full <= set(model.support_points(m + cover, 0.5 + slack, feats).tolist())
    assert set(model.tiles_near_points(m + offsets, 0.5).tolist()) <= \
        set(model.tiles_near_points(m + cover, 0.5 + slack).tolist())
    few = offsets[:4]
    assert footprint_cover(few, 0.25)[0] is few


def test_the_grid_ridge_fit_is_the_dense_one(rs: ModuleType) -> None:
    """grid_ridge_fit (1-D factors) solves the normal equations of ridge_fit (every feature at
    every grid point): the same fitted surface. The two normal matrices differ by rounding alone
    (relative ~1e-16 per entry, K ~ 300 terms), and the fitted depths by that times the ridge
    system's condition: measured 2e-10 m on the 80 m box with 1852 bumps; 1e-8 m here."""
    from wiener_mapping.models.local import LocalBasis
    model = LocalBasis((0.0, 20.0, 0.0, 20.0), 'matern32', 4.0, 1.5, lattice_scale=3.0)
    box = (-5.0, 25.0, -4.0, 24.5)   # not square: rows and columns are not swapped
    pts = rs.grid_points(box)
    depth = rs.terrain('fractal', 0).depth(pts + 20.0)
    dense = rs.ridge_fit(model, pts, depth)
    grid = rs.grid_ridge_fit(model, box, depth)
    phi = model.features(pts)
    assert model.size > 200
    np.testing.assert_allclose(phi @ grid, phi @ dense, rtol=0, atol=1e-8)
    assert float(np.sqrt(np.mean((phi @ grid - depth) ** 2))) < 0.2   # a fit, not a constant


@pytest.mark.slow  # two ridge fits of 1148 and 1852 bumps and their 14641-point maps
def test_the_floor_is_the_ridge_fit_of_the_model_to_the_terrain(rs: ModuleType, capsys) -> None:
    """``floor`` (docs/multibeam.md §9, §12): a finer lattice (smaller
    ``seabed_lattice_scale``, the length scale kept) represents the same terrain at least as
    well."""
    assert rs.main(['floor', '--terrains', 'fractal', '--length-scales', '8',
                    '--lattice-scales', '0', '6']) == 0
    rows = [line.split('|') for line in capsys.readouterr().out.splitlines()[2:]]
    assert [float(r[4]) for r in rows] == [8.0, 6.0]
    rmse = [float(r[7]) for r in rows]
    assert len(rmse) == 2 and 0.0 < rmse[1] <= rmse[0] < 0.2


def test_a_traced_run_says_where_its_error_grows(rs: ModuleType, monkeypatch,
                                                 tmp_path: Path) -> None:
    monkeypatch.setattr(rs, 'DURATION_S', 8.0)
    monkeypatch.setattr(rs, 'TRACE_DIR', tmp_path)
    rec = rs.run_beams('fractal', 0, 8)
    with np.load(rs.trace_path(tmp_path, 'fractal', 0, 8)) as f:
        trace = dict(f)
    assert trace['estimate'].shape == trace['truth'].shape == (rec['updates'], 2)
    dist = np.hypot(*(trace['estimate'] - trace['truth']).T)
    assert np.sqrt(np.mean(dist ** 2)) == pytest.approx(rec['position_rmse'], rel=1e-12)
    lines = rs.drift_table(trace).splitlines()
    assert len(lines) == 3 and lines[2].startswith('| 0 | 0 |')   # 8 s: the first line only
    # the first line has no map: the filter's error there is the dead reckoning's, to the
    # few centimetres the pings' relief moves it in 8 s
    dr = rs.dead_reckoning_error('fractal', 0, [8.0])[0]
    assert dist[-1] == pytest.approx(dr, abs=0.1)
    # the per-ping probe: a row per filtered ping, a finite NIS, a covariance the ping does
    # not grow, and the filter's own update back in place after the run
    import wiener_mapping.filters.joint as joint
    import wiener_mapping.filters.local as local
    assert local.ping_update is joint.ping_update
    n = trace['ping_nis'].size
    assert n == rec['updates'] and np.all(np.isfinite(trace['ping_nis']))
    assert np.all(trace['ping_nis'] > 0.0) and np.all(trace['ping_beams'] <= 8)
    before, after = trace['ping_cov_before'], trace['ping_cov_after']
    assert np.all(np.trace(after, axis1=1, axis2=2) <= np.trace(before, axis1=1, axis2=2) + 1e-12)
    assert len(rs.ping_table(trace, 4.0).splitlines()) == 2 + 2          # 8 s in 4 s rows


def test_beams_nice_lowers_the_priority_of_runs_made_in_process(tmp_path: Path) -> None:
    """``beams --workers 1 --nice N`` runs in the script's own process, at N above the
    caller's niceness (a child process here: the test's own priority stays)."""
    import json
    import os
    import subprocess
    import sys
    out = tmp_path / 'b.jsonl'
    base = os.nice(0)
    script = Path(__file__).resolve().parents[2] / 'bench' / 'real_seabed.py'
    subprocess.run([sys.executable, str(script), 'beams', '--terrains', 'fractal', '--seeds', '1',
                    '--beams', '8', '--duration', '1', '--workers', '1', '--nice', '3',
                    '--results', str(out)], check=True, capture_output=True, timeout=120)
    (rec,) = [json.loads(line) for line in out.read_text().splitlines()]
    assert rec['niceness'] == min(base + 3, 19)

