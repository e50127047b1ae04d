"""Seabed model: frequency sets, the MapModel interface of the Fourier basis (features, Jacobian,
moments), the uniform prior (docs/model.md §1, §2, §7)."""

from __future__ import annotations

import numpy as np
import pytest

from wiener_mapping.errors import ValidationError
from wiener_mapping.models import MapModel, check_model
from wiener_mapping.models import FourierBasis, grid_frequencies, thesis_frequencies
from wiener_mapping.models.moments import TrajectoryDBS, point_dbs
from wiener_mapping.models.prior import UniformPrior, box_bounds, check_inside_box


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


def test_the_fourier_basis_is_a_map_model() -> None:
    basis = FourierBasis.preset('thesis')
    assert isinstance(basis, MapModel) and check_model(basis) is basis
    with pytest.raises(ValidationError, match='model: expected a map model'):
        check_model(basis.frequencies)


def test_features_into_a_buffer_and_their_jacobian() -> None:
    rng = np.random.default_rng(5)
    basis = FourierBasis.preset('thesis')
    x = rng.normal(size=(6, 2)) * 4
    buf = np.full((6, 11), np.nan)
    out = basis.features(x, out=buf)
    assert out is buf
    np.testing.assert_allclose(buf, np.c_[np.ones(6), 2 * np.cos(x @ basis.frequencies[1:].T)],
                               rtol=1e-15)
    with pytest.raises(ValidationError, match=r'out: expected a float64 array of shape \(6, 11\)'):
        basis.features(x, out=np.empty((6, 10)))
    with pytest.raises(ValidationError, match='x: contains a non-finite'):
        basis.features(np.array([np.nan, 0.0]))
    jac = basis.feature_jacobian(x)
    step = 1e-6
    for k in range(2):
        e = step * np.eye(2)[k]
        fd = (basis.features(x + e) - basis.features(x - e)) / (2 * step)
        np.testing.assert_allclose(jac[..., k], fd, rtol=1e-6, atol=1e-6)
    theta = rng.uniform(2, 8, (6, 11))              # one θ per point
    np.testing.assert_allclose(basis.gradient(theta, x), np.einsum('nk,nkd->nd', theta, jac),
                               rtol=1e-12)


@pytest.mark.parametrize('scale', [0.0, 1e-3, 1.0, 1e3, 1e8])
def test_point_moments_are_finite_for_every_psd_covariance(scale: float) -> None:
    basis = FourierBasis.preset('thesis')
    m = np.array([3.0, -1.0])
    for P in (scale * np.eye(2), scale * np.array([[1.0, 0.999], [0.999, 1.0]]),
              scale * np.array([[1.0, 1.0], [1.0, 1.0]]), np.diag([scale, 0.0])):
        mo = basis.point_moments(m, P)
        for a in (mo.mean, mo.cov, mo.jacobian):
            assert np.all(np.isfinite(a))
        assert np.all(mo.cov[0] == 0) and np.all(mo.jacobian[0] == 0) and mo.mean[0] == 1.0
        assert np.linalg.eigvalsh(0.5 * (mo.cov + mo.cov.T)).min() > -1e-12
        ref = point_dbs(basis.frequencies, m, P)
        np.testing.assert_array_equal(mo.cov, ref.cov)
    # no fix at all: features uncorrelated with the position, Var φ_n → 2
    big = basis.point_moments(m, 1e8 * np.eye(2))
    np.testing.assert_allclose(np.diag(big.cov)[1:], 2.0, rtol=1e-12)
    with pytest.raises(ValidationError, match=r'P: expected shape \(2, 2\)'):
        basis.point_moments(m, np.eye(3))
    with pytest.raises(ValidationError, match='m: contains a non-finite'):
        basis.point_moments([np.inf, 0.0], np.eye(2))


def test_trajectory_moments_wrap_the_trajectory_dbs() -> None:
    rng = np.random.default_rng(8)
    basis = FourierBasis.preset('thesis')
    means = np.cumsum(rng.normal(size=(5, 2)), axis=0)
    same = np.cumsum(np.broadcast_to(0.01 * np.eye(2), (5, 2, 2)), axis=0)
    Q = np.eye(11)
    np.testing.assert_array_equal(basis.random_walk_moments(means, same).contract(Q),
                                  TrajectoryDBS.random_walk(basis.frequencies, means, same).contract(Q))
    A = rng.normal(size=(10, 10)) * 0.1
    joint = A @ A.T
    np.testing.assert_array_equal(basis.trajectory_moments(means, joint).contract(Q),
                                  TrajectoryDBS.from_joint(basis.frequencies, means, joint).contract(Q))


def test_prior_box_helpers() -> None:
    prior = UniformPrior.from_bounds(2.0, 8.0, 3)
    lo, hi = box_bounds(prior, 3)
    np.testing.assert_array_equal(lo, [2.0, 2.0, 2.0])
    np.testing.assert_array_equal(box_bounds((1.0, [2.0, 3.0, 4.0]), 3)[1], [2.0, 3.0, 4.0])
    with pytest.raises(ValidationError, match='theta_prior_bounds: expected a UniformPrior'):
        box_bounds(5.0, 3)
    with pytest.raises(ValidationError, match='the prior has 3 coefficients, the model 4'):
        box_bounds(prior, 4)
    np.testing.assert_array_equal(check_inside_box([2.0, 5.0, 8.0], lo, hi), [2.0, 5.0, 8.0])
    with pytest.raises(ValidationError, match=r'theta: coefficient 1 \(9.0\) lies outside'):
        check_inside_box([2.0, 9.0, 8.0], lo, hi)


def test_point_moments_of_a_large_batch_equal_those_of_each_point() -> None:
    """A large batch takes cosh and sinh from one exponential; the moments agree with the
    per-point ones (the direct cosh and sinh) to rounding."""
    rng = np.random.default_rng(12)
    basis = FourierBasis.preset('thesis')
    m = rng.normal(size=(64, 2)) * 5
    A = rng.normal(size=(64, 2, 2)) * np.array([0.05, 0.5, 3.0, 20.0]).repeat(16)[:, None, None]
    P = A @ np.swapaxes(A, -1, -2)
    batch = basis.point_moments(m, P)
    for i in range(64):
        one = basis.point_moments(m[i], P[i])
        np.testing.assert_allclose(batch.mean[i], one.mean, rtol=0, atol=1e-14)
        np.testing.assert_allclose(batch.cov[i], one.cov, rtol=0, atol=1e-13)
        np.testing.assert_allclose(batch.jacobian[i], one.jacobian, rtol=0, atol=1e-13)
