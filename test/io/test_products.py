"""wiener_mapping.io.products: the true depth from sim_node's ground-truth grid."""

from __future__ import annotations

import numpy as np
import pytest

from wiener_mapping.io.products import truth_depth
from wiener_mapping_sim.terrain import make_terrain


def test_truth_depth_is_the_simulators_interpolant() -> None:
    """Nodes in sim_node's order (rows in y, then x) give the bicubic interpolant of
    GriddedSeabed, in any order they come, and hold the edge depth beyond the grid."""
    seabed = make_terrain('jacksboro', box=(0.0, 20.0, 0.0, 10.0), margin=5.0)
    ny, nx = seabed.depths.shape
    yy, xx = np.meshgrid(seabed.origin[1] + seabed.cell_size * np.arange(ny),
                         seabed.origin[0] + seabed.cell_size * np.arange(nx), indexing='ij')
    nodes = np.stack([xx.ravel(), yy.ravel(), seabed.depths.ravel()], axis=1)
    rng = np.random.default_rng(4)
    pts = rng.uniform((-8.0, -8.0), (28.0, 18.0), size=(500, 2))     # partly beyond the grid
    expected = seabed.depth(pts)
    assert np.allclose(truth_depth(nodes, pts), expected, atol=1e-9)
    assert np.allclose(truth_depth(nodes[rng.permutation(len(nodes))], pts), expected,
                       atol=1e-9)


def test_truth_depth_refuses_scattered_nodes() -> None:
    nodes = np.random.default_rng(1).uniform(0.0, 10.0, size=(30, 3))
    with pytest.raises(ValueError, match='not a regular grid'):
        truth_depth(nodes, np.zeros((1, 2)))
