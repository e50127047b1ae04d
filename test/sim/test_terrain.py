"""Seabeds from gridded elevation models (wiener_mapping_sim.terrain, docs/real_seabed.md §1)."""

from __future__ import annotations

import numpy as np
import pytest

from wiener_mapping.errors import ValidationError
from wiener_mapping_sim.terrain import (GriddedSeabed, fractal_grid, make_terrain, read_grid,
                                        rescale, sample_dem)

BOX = (0.0, 60.0, 0.0, 60.0)


def _core(seabed: GriddedSeabed) -> np.ndarray:
    xs = np.arange(0.0, 60.5, 1.0)
    return seabed.depth(np.stack(np.meshgrid(xs, xs), -1).reshape(-1, 2))


@pytest.mark.parametrize('source', ['jacksboro', 'topobathy'])
def test_sample_models_rescale_to_the_survey(source: str) -> None:
    seabed = make_terrain(source, relief_std=1.5, mean_depth=40.0, box=BOX, margin=15.0)
    d = _core(seabed)
    # the rescaling is made on the nodes; the interpolant at the nodes reproduces them
    assert d.mean() == pytest.approx(40.0, abs=1e-9)
    assert d.std() == pytest.approx(1.5, rel=1e-9)
    assert seabed.extent == (-15.0, 75.0, -15.0, 75.0)
    assert seabed.kind == 'real' and 'matplotlib' in seabed.describe()


def test_interpolant_passes_through_the_nodes_and_has_the_gradient() -> None:
    rng = np.random.default_rng(0)
    depths = 40.0 + rng.standard_normal((12, 15))
    seabed = GriddedSeabed(depths, (-2.0, 3.0), 0.5)
    ys, xs = np.mgrid[0:12, 0:15]
    pts = np.stack([-2.0 + 0.5 * xs, 3.0 + 0.5 * ys], -1)
    np.testing.assert_allclose(seabed.depth(pts), depths, atol=1e-10)
    x = np.array([[0.3, 5.2], [2.9, 6.1]])
    h = 1e-6
    num = np.stack([(seabed.depth(x + [h, 0]) - seabed.depth(x - [h, 0])) / (2 * h),
                    (seabed.depth(x + [0, h]) - seabed.depth(x - [0, h])) / (2 * h)], -1)
    np.testing.assert_allclose(seabed.gradient(x), num, atol=1e-5)


def test_fractal_grid_is_seeded_and_normalised() -> None:
    a = fractal_grid((40, 50), 1.0, 8.0, seed=3)
    b = fractal_grid((40, 50), 1.0, 8.0, seed=3)
    np.testing.assert_array_equal(a, b)
    assert a.mean() == pytest.approx(0.0, abs=1e-12) and a.std() == pytest.approx(1.0)
    assert not np.array_equal(a, fractal_grid((40, 50), 1.0, 8.0, seed=4))


def test_read_grid_from_npz(tmp_path) -> None:
    g = sample_dem('topobathy')
    path = tmp_path / 'dem.npz'
    np.savez(path, elevation=g)
    np.testing.assert_array_equal(read_grid(path, 'elevation'), g)


def test_bad_windows_are_named() -> None:
    g = sample_dem('topobathy')
    with pytest.raises(ValidationError, match='window'):
        rescale(g, window=(0, 0, 10, 10), box=BOX)
    with pytest.raises(ValidationError, match='flat'):
        rescale(np.ones((100, 100)), box=BOX)
