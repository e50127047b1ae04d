"""Seabed model: frequency sets, h_θ and its gradient, the uniform prior (docs/model.md §1, §7)."""

from __future__ import annotations

import numpy as np
import pytest

from wiener_mapping.models.fourier import FourierBasis, UniformPrior, grid_frequencies, thesis_frequencies
from wiener_mapping.errors import ValidationError


def test_thesis_preset_matches_spec() -> None:
    f = FourierBasis.preset('thesis').frequencies
    assert f.shape == (11, 2)
    np.testing.assert_array_equal(f[0], [0.0, 0.0])
    np.testing.assert_allclose(f[1:4, 0], np.arange(1, 4) * 2 * np.pi / 10)
    np.testing.assert_allclose(f[4:, 0], (np.arange(4, 11) - 7) * 2 * np.pi / 10)
    np.testing.assert_allclose(f[4:, 1], 2 * np.pi / 6)
    np.testing.assert_allclose(FourierBasis.preset('thesis').periods, [10.0, 6.0])


def test_unknown_preset_is_named_in_the_error() -> None:
    with pytest.raises(ValidationError, match="unknown frequency preset 'lake'"):
        FourierBasis.preset('lake')


@pytest.mark.parametrize(('nx', 'ny'), [(1, 0), (0, 2), (3, 2), (5, 5)])
def test_grid_has_half_plane_count_and_no_duplicates(nx: int, ny: int) -> None:
    f = grid_frequencies(nx, ny, 50.0, 40.0)
    assert f.shape == (1 + nx * (2 * ny + 1) + ny, 2)
    FourierBasis(f)  # validates: no ±f duplicates, one zero row
    np.testing.assert_allclose(FourierBasis(f).periods[[i for i, n in enumerate((nx, ny)) if n]],
                               np.array([50.0, 40.0])[[i for i, n in enumerate((nx, ny)) if n]])


@pytest.mark.parametrize(('freqs', 'match'), [
    (np.zeros((3, 3)), r'expected shape \(\*, 2\)'),
    (np.array([[0.0, 0.0], [np.nan, 1.0]]), 'non-finite'),
    (np.array([[1.0, 0.0], [0.5, 1.0]]), 'first frequency must be'),
    (np.array([[0.0, 0.0], [0.0, 0.0]]), 'frequency 1 is zero'),
    (np.array([[0.0, 0.0], [1.0, 2.0], [-1.0, -2.0]]), 'duplicate frequency'),
    (np.zeros((0, 2)), 'is empty'),
])
def test_bad_frequency_arrays_are_rejected(freqs: np.ndarray, match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        FourierBasis(freqs)


def test_grid_arguments_are_validated() -> None:
    with pytest.raises(ValidationError, match='n_x'):
        grid_frequencies(-1, 2, 10.0, 10.0)
    with pytest.raises(ValidationError, match='period_y'):
        grid_frequencies(1, 2, 10.0, 0.0)


def test_depth_and_gradient_are_vectorized_and_consistent() -> None:
    rng = np.random.default_rng(3)
    basis = FourierBasis(thesis_frequencies())
    theta = rng.uniform(2, 8, size=11)
    x = rng.normal(size=(4, 5, 2)) * 7
    h = basis.depth(theta, x)
    assert h.shape == (4, 5)
    np.testing.assert_allclose(h[1, 2], theta[0] + 2 * np.sum(theta[1:] * np.cos(basis.frequencies[1:] @ x[1, 2])))
    grad = basis.gradient(theta, x)
    step = 1e-6
    fd = np.stack([(basis.depth(theta, x + step * np.eye(2)[k]) - basis.depth(theta, x - step * np.eye(2)[k]))
                   / (2 * step) for k in range(2)], axis=-1)
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-6)


def test_theta_of_wrong_length_is_rejected() -> None:
    with pytest.raises(ValidationError, match=r'theta: expected shape \(11,\)'):
        FourierBasis.preset('thesis').depth(np.ones(10), np.zeros(2))


def test_uniform_prior_moments_per_coefficient_and_sampling() -> None:
    lower = np.r_[35.0, np.full(10, 0.2)]
    upper = np.r_[45.0, np.full(10, 0.8)]
    prior = UniformPrior.from_bounds(lower, upper, 11)
    np.testing.assert_allclose(prior.mean, np.r_[40.0, np.full(10, 0.5)])
    np.testing.assert_allclose(np.diag(prior.cov), np.r_[100 / 12, np.full(10, 0.36 / 12)])
    draws = prior.sample(np.random.default_rng(0), 200_000)
    assert np.all((draws >= lower) & (draws <= upper))
    # sample mean within 5 standard errors of the analytic mean
    se = np.sqrt(np.diag(prior.cov) / draws.shape[0])
    assert np.all(np.abs(draws.mean(axis=0) - prior.mean) < 5 * se)
    scalar = UniformPrior.from_bounds(2.0, 8.0, 11)
    np.testing.assert_allclose(scalar.cov, 3.0 * np.eye(11))


def test_bad_prior_bounds_are_rejected() -> None:
    with pytest.raises(ValidationError, match='must exceed lower bound'):
        UniformPrior.from_bounds(2.0, 2.0, 3)
    with pytest.raises(ValidationError, match='expected a scalar or 3 values'):
        UniformPrior.from_bounds([1.0, 2.0], 5.0, 3)
