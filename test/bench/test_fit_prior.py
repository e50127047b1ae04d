"""fit-prior: the seabed prior by maximum marginal likelihood (docs/real_seabed.md §9)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from helpers import load_bench_script
from wiener_mapping.errors import ValidationError
from wiener_mapping.models.prior_fit import fit_prior
from wiener_mapping.tools import cli
from wiener_mapping.tools.fit_prior import dead_reckoned_depths

ROOT = Path(__file__).resolve().parents[2]


def test_recovers_the_prior_of_a_seabed_drawn_from_it_within_the_sampling_error() -> None:
    # bench/fit_prior.py --seeds 8: over seeds the fits of l = 8 m, sigma_h = 1.5 m scatter
    # with a standard deviation of 0.09 in log l and 0.10 in log sigma_h (docs/real_seabed.md
    # §8): a finite box holds few correlation lengths. Three of those, bias included.
    fp = load_bench_script('fit_prior')
    fit, _ = fp.one(0, 8.0, 1.5)
    assert abs(math.log(fit.length_scale / 8.0)) < 3 * 0.09
    assert abs(math.log(fit.relief_std / 1.5)) < 3 * 0.10
    # thousands of depths pin the noise: its std to a few per cent
    assert fit.noise_std == pytest.approx(fp.NOISE, rel=0.05)
    # d0 carries the relief's mean over the box (std 0.57 m over the seeds)
    assert fit.mean_depth == pytest.approx(fp.MEAN_DEPTH, abs=3 * 0.57)


def test_dead_reckoning_integrates_the_velocity_and_drops_spikes() -> None:
    t = np.arange(0.0, 20.0, 0.1)
    v = np.stack([t, np.full(t.size, 0.5), 0.02 * t], axis=1)      # vy grows linearly
    td = np.arange(0.05, 19.9, 0.2)
    y = 40.0 + 0.1 * np.sin(td)
    y[30] += 5.0                                                     # an outlier
    pos, kept = dead_reckoned_depths(v, np.stack([td, y], axis=1), (1.0, 2.0),
                                     rule='trapezoid')
    assert kept.size == td.size - 1 and not np.any(kept > 41.0)
    tk = np.delete(td, 30)
    # x = 1 + 0.5 t, y = 2 + 0.01 t² (the trapezoid rule is exact for a linear velocity)
    np.testing.assert_allclose(pos[:, 0], 1.0 + 0.5 * tk, atol=1e-9)
    np.testing.assert_allclose(pos[:, 1], 2.0 + 0.01 * tk ** 2, atol=1e-9)


def test_dead_reckoning_holds_each_sample_by_default_as_the_mapper() -> None:
    # zero-order hold (velocity_integration's default): sample j = 0.1 j s holds vy = 0.02 t_j
    # until the next, so at t in [t_j, t_j+1): y = 2 + 0.02 (0.01 j (j - 1) / 2 + t_j (t - t_j))
    t = np.arange(0.0, 20.0, 0.1)
    v = np.stack([t, np.full(t.size, 0.5), 0.02 * t], axis=1)
    td = np.arange(0.05, 19.9, 0.2)
    pos, _ = dead_reckoned_depths(v, np.stack([td, np.full(td.size, 40.0)], axis=1), (1.0, 2.0))
    j = np.floor(td / 0.1 + 1e-9)
    np.testing.assert_allclose(pos[:, 0], 1.0 + 0.5 * td, atol=1e-9)
    np.testing.assert_allclose(
        pos[:, 1], 2.0 + 0.02 * (0.01 * j * (j - 1) / 2 + 0.1 * j * (td - 0.1 * j)), atol=1e-9)


def test_dead_reckoning_bridges_a_velocity_gap_with_its_neighbours() -> None:
    # vx = 1 m/s up to 5 s, none until 8 s, then 2 m/s: with bridge_gap 0.5 s (the mapper's
    # max_velocity_gap) the 3 s gap moves by their mean, 1.5 m/s; without bridging the hold
    t = np.concatenate((np.arange(0.0, 5.01, 0.1), np.arange(8.0, 10.0, 0.1)))
    v = np.stack([t, np.where(t < 6.0, 1.0, 2.0), np.zeros(t.size)], axis=1)
    d = np.array([[9.0, 40.0]])
    bridged, _ = dead_reckoned_depths(v, d, bridge_gap=0.5)
    held, _ = dead_reckoned_depths(v, d)
    np.testing.assert_allclose(bridged[0], [5.0 + 3.0 * 1.5 + 2.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(held[0], [5.0 + 3.0 * 1.0 + 2.0, 0.0], atol=1e-9)


def test_dead_reckoning_drops_bad_and_repeated_velocity_rows() -> None:
    t = np.arange(0.0, 10.0, 0.1)
    v = np.stack([t, np.ones(t.size), np.zeros(t.size)], axis=1)
    bad = np.vstack([v, [[3.0, np.nan, 0.0], [4.0, 50.0, 0.0]]])   # a NaN, a repeated stamp
    d = np.array([[5.0, 40.0], [9.5, 41.0]])
    pos, y = dead_reckoned_depths(bad, d)
    np.testing.assert_allclose(pos, [[5.0, 0.0], [9.5, 0.0]], atol=1e-9)
    np.testing.assert_array_equal(y, [40.0, 41.0])
    with pytest.raises(ValidationError, match='at least 2'):
        dead_reckoned_depths(v[:1], d)


def test_rejects_too_few_depths_and_a_bad_range() -> None:
    pts = np.zeros((10, 2))
    with pytest.raises(ValidationError, match='at least 20'):
        fit_prior(pts, np.ones(10))
    pts = np.random.default_rng(0).uniform(0, 10, (50, 2))
    with pytest.raises(ValidationError, match='length_range'):
        fit_prior(pts, np.ones(50), length_range=(5.0, 2.0))


@pytest.mark.slow
def test_fit_prior_on_the_real_seabed_bag_prints_the_parameters(capsys) -> None:
    rc = cli.main(['fit-prior', str(ROOT / 'bags' / 'real_seabed'), '--params',
                   str(ROOT / 'config' / 'real_seabed.yaml')])
    assert rc == 0
    out = capsys.readouterr().out
    got = dict(line.split(': ') for line in out.splitlines() if not line.startswith('#'))
    # the bag's terrain: relief std 1.5 m about 40 m (bench/bag_record.py), l of a few metres
    assert 2.0 < float(got['seabed_length_scale']) < 20.0
    assert 1.0 < float(got['seabed_relief_std']) < 2.5
    assert float(got['seabed_mean_depth']) == pytest.approx(40.0, abs=1.0)
