"""The real-seabed map models: spectral priors, the Hilbert-space GP and the local bumps
(docs/real_seabed.md §2-§4), checked against their definitions and Monte Carlo."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import integrate

from wiener_mapping.errors import ValidationError
from wiener_mapping.models.hilbert import HilbertGP
from wiener_mapping.models.local import DEFAULT_SCALES, LocalBasis, bump_moments, bump_values
from wiener_mapping.models.spectral import (KERNELS, correlation, cutoff, se_mixture,
                                            spectral_density, tail_fraction)

#: Monte Carlo draws of the position; a moment's sampling error is ≈ std / √n.
DRAWS = 200_000


@pytest.mark.parametrize('kernel', sorted(KERNELS))
def test_spectral_density_integrates_to_the_variance(kernel: str) -> None:
    # ∫ S(|ω|) dω / (2π)² = ∫ S(w) w dw / (2π) = σh² in 2-D
    ell, var = 3.0, 2.25
    val, _ = integrate.quad(lambda w: spectral_density(w, kernel, ell, var) * w / (2 * math.pi),
                            0.0, np.inf, limit=400)
    assert val == pytest.approx(var, rel=1e-6)


@pytest.mark.parametrize('kernel', sorted(KERNELS))
def test_cutoff_leaves_the_requested_tail(kernel: str) -> None:
    w = cutoff(kernel, 4.0, 0.02)
    assert tail_fraction(w, kernel, 4.0) == pytest.approx(0.02, rel=1e-9)
    total, _ = integrate.quad(lambda u: spectral_density(u, kernel, 4.0) * u / (2 * math.pi),
                              w, np.inf, limit=400)
    assert total == pytest.approx(0.02, rel=1e-5)


def test_se_mixture_fits_the_matern_correlation() -> None:
    ell = 8.0
    scales = np.array([0.35, 0.8, 1.8]) * ell
    a = se_mixture('matern32', ell, scales)
    r = np.linspace(0.0, 4.0 * ell, 200)
    fit = np.exp(-0.5 * (r[:, None] / scales) ** 2) @ a
    assert np.all(a >= 0.0) and a.sum() <= 1.0 + 1e-12
    assert np.max(np.abs(fit - correlation(r, 'matern32', ell))) < 0.05


# ----------------------------------------------------------------------------- HSGP
HS = HilbertGP((-10.0, 50.0, -5.0, 35.0), 'matern32', 6.0, 1.5)


def test_hsgp_features_are_the_dirichlet_sines() -> None:
    x = np.array([[3.0, 7.0], [-10.0, 0.0], [50.0, 35.0]])
    phi = HS.features(x)
    dx, dy = 60.0, 40.0
    i, j = HS.indices[:, 0], HS.indices[:, 1]
    expect = 2 / math.sqrt(dx * dy) * np.sin(i * math.pi * (x[:, :1] + 10) / dx) \
        * np.sin(j * math.pi * (x[:, 1:] + 5) / dy)
    np.testing.assert_allclose(phi[:, 1:], expect, atol=1e-12)
    assert np.all(phi[:, 0] == 1.0)
    np.testing.assert_allclose(phi[1:, 1:], 0.0, atol=1e-12)       # pinned at the box edge
    np.testing.assert_allclose(HS.frequencies[1:], np.stack([i * math.pi / dx, j * math.pi / dy], 1))
    assert HS.frequencies.shape == (HS.size, 2) and not HS.frequencies[0].any()


def test_hsgp_prior_variance_approaches_the_relief_inside_the_box() -> None:
    # Var h(x) = Σ S(ω) ψ(x)²: at the centre, averaged over a cell, ≈ σh² (1 − tail)
    pts = np.stack(np.meshgrid(np.linspace(15, 25, 21), np.linspace(10, 20, 21)), -1).reshape(-1, 2)
    var = (HS.features(pts)[:, 1:] ** 2) @ HS.prior_variance[1:]
    assert var.mean() == pytest.approx(1.5 ** 2 * (1 - HS.tail), rel=0.05)


def test_hsgp_jacobian_is_the_derivative() -> None:
    x = np.array([[3.3, 7.1], [21.0, -2.0]])
    h = 1e-6
    num = np.stack([(HS.features(x + [h, 0]) - HS.features(x - [h, 0])) / (2 * h),
                    (HS.features(x + [0, h]) - HS.features(x - [0, h])) / (2 * h)], axis=-1)
    np.testing.assert_allclose(HS.feature_jacobian(x), num, atol=1e-6)


def test_hsgp_point_moments_match_monte_carlo() -> None:
    model = HilbertGP((0.0, 20.0, 0.0, 16.0), 'se', 5.0, 1.0)
    m = np.array([7.0, 5.0])
    P = np.array([[0.6, 0.2], [0.2, 0.4]])
    rng = np.random.default_rng(7)
    xs = rng.multivariate_normal(m, P, DRAWS)
    phi = model.features(xs)
    mo = model.point_moments(m, P)
    tol = 5 * np.abs(phi).max() / math.sqrt(DRAWS)
    np.testing.assert_allclose(mo.mean, phi.mean(0), atol=tol)
    np.testing.assert_allclose(mo.cov, np.cov(phi.T), atol=2 * tol * np.abs(phi).max())
    jac = model.feature_jacobian(xs)
    np.testing.assert_allclose(mo.jacobian, jac.mean(0), atol=5 * np.abs(jac).max() / math.sqrt(DRAWS))


def test_hsgp_trajectory_moments_reduce_to_point_moments() -> None:
    model = HilbertGP((0.0, 20.0, 0.0, 16.0), 'se', 5.0, 1.0)
    means = np.array([[7.0, 5.0], [8.0, 5.5]])
    cov = np.diag([0.3, 0.2, 0.5, 0.4])
    tm = model.trajectory_moments(means, cov)
    for t in range(2):
        pm = model.point_moments(means[t], cov[2 * t:2 * t + 2, 2 * t:2 * t + 2])
        np.testing.assert_allclose(tm.mean[t], pm.mean, atol=1e-12)
        np.testing.assert_allclose(tm.jacobian[t], pm.jacobian, atol=1e-12)


def test_hsgp_rejects_a_box_without_terms() -> None:
    with pytest.raises(ValidationError, match='length_scale'):
        HilbertGP((0.0, 1.0, 0.0, 1.0), 'se', 50.0, 1.0)


# ----------------------------------------------------------------------------- local
def test_bump_moments_match_monte_carlo() -> None:
    rng = np.random.default_rng(3)
    c = np.array([[0.0, 0.0], [1.0, 0.5], [-0.5, 1.5]])
    w2 = np.array([1.0, 0.5, 2.0])
    m = np.array([0.3, 0.4])
    P = np.array([[0.5, 0.1], [0.1, 0.3]])
    xs = rng.multivariate_normal(m, P, DRAWS)
    g = bump_values(xs, c, w2)
    eg, cov, grad = bump_moments(m, P, c, w2)
    tol = 5 / math.sqrt(DRAWS)
    np.testing.assert_allclose(eg, g.mean(0), atol=tol)
    np.testing.assert_allclose(cov, np.cov(g.T), atol=tol)
    dg = -(xs[:, None, :] - c) / w2[:, None] * g[..., None]
    np.testing.assert_allclose(grad, dg.mean(0), atol=3 * tol)
    eg0, none, grad0 = bump_moments(m, np.zeros((2, 2)), c, w2, pairs=False)
    assert none is None
    np.testing.assert_allclose(eg0, bump_values(m, c, w2))


def test_local_prior_variance_is_the_represented_relief() -> None:
    model = LocalBasis((0.0, 40.0, 0.0, 40.0), 'matern32', 8.0, 1.5)
    pts = np.random.default_rng(0).uniform(10.0, 30.0, (400, 2))
    var = (model.features(pts)[:, 1:] ** 2) @ model.prior_variance[1:]
    # the process convolution's variance ripples by 2 exp(−π² w²/h²) < 1 % on the lattice
    np.testing.assert_allclose(var, 1.5 ** 2 * model.represented_fraction, rtol=0.02)


def test_local_lattice_scale_narrows_the_bumps_under_the_same_correlation() -> None:
    """``lattice_scale`` Λ builds the lattices for Λ (widths f_s Λ/√2) while the weights fit the
    correlation of ℓ (docs/multibeam.md §12); Λ = ℓ is the default model bit for bit."""
    box, ell = (0.0, 40.0, 0.0, 40.0), 6.0
    base = LocalBasis(box, 'matern32', ell, 1.5)
    same = LocalBasis(box, 'matern32', ell, 1.5, lattice_scale=ell)
    for name in ('widths', 'centres', 'prior_variance', 'weights', 'scale_widths',
                 'tile_slices', 'tile_rects'):
        np.testing.assert_array_equal(getattr(same, name), getattr(base, name))
    fine = LocalBasis(box, 'matern32', ell, 1.5, lattice_scale=4.0)
    np.testing.assert_allclose(fine.scale_widths, base.scale_widths * 4.0 / ell, rtol=1e-12)
    assert fine.size > 1.8 * base.size       # (6/4)² more bumps over the padded box
    np.testing.assert_allclose(fine.weights, se_mixture('matern32', ell, np.array(
        DEFAULT_SCALES['matern32']) * 4.0), rtol=1e-12)
    # the prior covariance of two depths r apart is σh² Σ a_s exp(−r²/(2ℓ_s²)) ≈ σh² ρ_ℓ(r):
    # the mixture's fit (0.009 at Λ = 4 m, ℓ = 6 m) plus the lattice's ripple (< 1 %)
    rng = np.random.default_rng(1)
    p = rng.uniform(15.0, 25.0, (200, 2))
    r = rng.uniform(0.0, 12.0, 200)
    ang = rng.uniform(0.0, 2.0 * np.pi, 200)
    q = p + r[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=1)
    cov = np.einsum('nk,k,nk->n', fine.features(p), fine.prior_variance, fine.features(q))
    np.testing.assert_allclose(cov / 1.5 ** 2, correlation(r, 'matern32', ell), atol=0.03)
    with pytest.raises(ValidationError, match='lattice_scale'):
        LocalBasis(box, 'matern32', ell, 1.5, lattice_scale=-1.0)


def test_local_tiles_near_cover_every_bump_in_reach() -> None:
    model = LocalBasis((0.0, 60.0, 0.0, 60.0), 'matern32', 8.0, 1.5)
    m = np.array([21.3, 37.9])
    tiles = model.tiles_near(m, 1.0)
    feats = np.concatenate([model.tile_features(t) for t in tiles])
    d = np.hypot(*(model.centres - m).T)
    reach = 3.0 * model.widths + 1.0
    assert set(np.flatnonzero(d <= reach) + 1) <= set(feats.tolist())
    assert feats.size < 0.2 * model.size        # a small part of the map


def test_local_map_moments_match_the_dense_sums() -> None:
    model = LocalBasis((0.0, 20.0, 0.0, 20.0), 'se', 6.0, 1.0)
    rng = np.random.default_rng(1)
    theta = np.concatenate(([40.0], rng.standard_normal(model.size - 1)))
    pts = rng.uniform(0.0, 20.0, (50, 2))
    tile = model.tile_features(0)
    cov = np.diag(np.full(tile.size, 0.01))
    blocks = [(np.array([0]), theta[:1], np.array([[0.04]])), (tile, theta[tile], cov)]
    mean, var = model.map_moments(pts, blocks)
    phi = model.features(pts)
    th = np.zeros(model.size)
    th[0] = 40.0
    th[tile] = theta[tile]
    sig = model.prior_variance.copy()
    sig[0] = 0.04
    sig[tile] = 0.01
    np.testing.assert_allclose(mean, phi @ th, atol=0.03)                # bumps cut at 3 widths
    np.testing.assert_allclose(var, (phi ** 2) @ sig, rtol=0.03)


def test_local_tiles_within_every_spread_are_the_tiles_in_reach() -> None:
    """One pass for several spreads gives, for each, exactly the tiles whose rectangle lies
    within 3 w_s + spread of the point (brute force over every tile)."""
    model = LocalBasis((0.0, 60.0, 0.0, 40.0), length_scale=6.0)
    rect = model.tile_rects
    reach = 3.0 * model.scale_widths[model.tile_scale]
    rng = np.random.default_rng(7)
    spreads = (0.3, 2.0, 7.5)
    for m in rng.uniform((-10.0, -10.0), (70.0, 50.0), size=(40, 2)):
        dx = np.maximum(np.maximum(rect[:, 0] - m[0], m[0] - rect[:, 1]), 0.0)
        dy = np.maximum(np.maximum(rect[:, 2] - m[1], m[1] - rect[:, 3]), 0.0)
        d = np.hypot(dx, dy)
        got = model.tiles_within(m, spreads)
        for tiles, spread in zip(got, spreads):
            want = np.flatnonzero(d <= reach + spread)
            # a tile exactly at the boundary may fall either way by rounding
            assert np.setxor1d(tiles, want).size == 0 or np.all(
                np.abs(d[np.setxor1d(tiles, want)] - (reach + spread)[np.setxor1d(tiles, want)])
                < 1e-9)
        assert np.array_equal(got[0], model.tiles_near(m, spreads[0]))


def test_local_tiles_within_of_a_swath_are_the_tiles_in_reach_of_any_footprint() -> None:
    """For points ``(B, 2)`` (a ping's footprints, the local filter's activation), each
    spread gives exactly the tiles within 3 w_s + spread of the nearest point (brute force)."""
    model = LocalBasis((0.0, 60.0, 0.0, 40.0), length_scale=6.0)
    rect = model.tile_rects
    reach = 3.0 * model.scale_widths[model.tile_scale]
    rng = np.random.default_rng(8)
    spreads = (0.3, 7.5)
    for m in rng.uniform((-10.0, -10.0), (70.0, 50.0), size=(20, 2)):
        pts = m + np.stack([rng.normal(0, 0.1, 33), np.linspace(-7.0, 7.0, 33)], axis=1)
        dx = np.maximum(np.maximum(rect[:, None, 0] - pts[:, 0], pts[:, 0] - rect[:, None, 1]),
                        0.0)
        dy = np.maximum(np.maximum(rect[:, None, 2] - pts[:, 1], pts[:, 1] - rect[:, None, 3]),
                        0.0)
        d = np.hypot(dx, dy).min(axis=1)
        got = model.tiles_within(pts, spreads)
        for tiles, spread in zip(got, spreads):
            odd = np.setxor1d(tiles, np.flatnonzero(d <= reach + spread))
            assert np.all(np.abs(d[odd] - (reach + spread)[odd]) < 1e-9)
            assert np.array_equal(tiles, model.tiles_near_points(pts, spread))
