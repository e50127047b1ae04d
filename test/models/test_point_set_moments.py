"""Moments of the real-seabed features at the shifted points of a ping (docs/multibeam.md §7):
the Hilbert-space GP and the local bumps against Monte Carlo and against their single-point
moments."""

from __future__ import annotations

import numpy as np
import pytest

from wiener_mapping.errors import ValidationError
from wiener_mapping.models.base import PointSetModel
from wiener_mapping.models.hilbert import HilbertGP
from wiener_mapping.models.local import LocalBasis

HS = HilbertGP((0.0, 16.0, 0.0, 14.0), 'matern32', 5.0, 1.5)                # 23 features
LB = LocalBasis((0.0, 8.0, 0.0, 6.0), 'matern32', 5.0, 1.5, spacing=2.0)   # 84, 3 scales
MODELS = {'hsgp': HS, 'local': LB}

M = np.array([6.3, 4.4])
P = np.array([[0.30, 0.08], [0.08, 0.18]])
OFFSETS = np.array([[0.0, 0.0], [0.4, -2.6], [-1.8, 3.1], [2.2, 1.0]])
#: Monte Carlo draws of the position; a statistic's sampling error is ≈ its std / √n.
DRAWS = 60_000


def _theta(model: object, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    th = rng.standard_normal(model.size) * np.sqrt(model.prior_variance)  # type: ignore[attr-defined]
    th[0] = 40.0
    return th


def _mean_and_se(model: object, theta: np.ndarray, x: np.ndarray,
                 chunk: int = 20_000) -> list[tuple[np.ndarray, np.ndarray]]:
    """Sample means and their standard errors of φ, ∂φ/∂x and ∇h at ``x + o_i``, in chunks
    (the full arrays would take gigabytes)."""
    sums: list[list[np.ndarray]] = []
    for a in range(0, x.shape[0], chunk):
        pts = x[a:a + chunk, None, :] + OFFSETS
        phi = model.features(pts)                                       # type: ignore[attr-defined]
        jac = model.feature_jacobian(pts)                               # type: ignore[attr-defined]
        grad = np.einsum('...kd,k->...d', jac, theta)
        for k, v in enumerate((phi, jac, grad)):
            if len(sums) <= k:
                sums.append([np.zeros(v.shape[1:]), np.zeros(v.shape[1:])])
            sums[k][0] += v.sum(axis=0)
            sums[k][1] += (v * v).sum(axis=0)
    n = x.shape[0]
    out = []
    for s1, s2 in sums:
        mean = s1 / n
        var = np.maximum(s2 / n - mean * mean, 0.0)
        out.append((mean, np.sqrt(var / n)))
    return out


@pytest.mark.parametrize('name', sorted(MODELS))
def test_point_set_moments_match_monte_carlo(name: str) -> None:
    """Means, expected Jacobians and the depth covariance of four shifted points of one Gaussian
    position, against 60 000 draws: every statistic within 5 of its standard errors."""
    model = MODELS[name]
    assert isinstance(model, PointSetModel)
    rng = np.random.default_rng(5)
    theta = _theta(model, 3)
    x = rng.multivariate_normal(M, P, size=DRAWS)
    mo = model.point_set_moments(M, P, OFFSETS)
    phi, jac, grad = _mean_and_se(model, theta, x)
    assert np.all(np.abs(phi[0] - mo.mean) <= 5 * phi[1] + 1e-12)
    assert np.all(np.abs(jac[0] - mo.jacobian) <= 5 * jac[1] + 1e-12)
    # tr(Σφ^{ij} θθᵀ) = Cov(h(x + o_i), h(x + o_j)); its standard error from the 4th moment
    h = model.features(x[:, None, :] + OFFSETS) @ theta              # (n, B)
    hc = h - h.mean(axis=0)
    cov = hc.T @ hc / (DRAWS - 1)
    se_cov = np.sqrt(np.var(hc[:, :, None] * hc[:, None, :], axis=0) / DRAWS)
    exact = mo.contract(np.outer(theta, theta))
    assert np.all(np.abs(cov - exact) <= 5 * se_cov), (cov, exact)
    # g_i = E ∇h(x + o_i), and D = Cov(h) − G P Gᵀ (Σθ = 0) is positive semi-definite
    g = mo.depth_gradients(theta)
    assert np.all(np.abs(grad[0] - g) <= 5 * grad[1])
    D = mo.residual_covariance(theta, np.zeros((model.size, model.size)))
    np.testing.assert_allclose(D, exact - g @ P @ g.T, atol=1e-10)
    assert np.linalg.eigvalsh(D).min() > -1e-10


@pytest.mark.parametrize('name', sorted(MODELS))
def test_each_point_equals_the_single_point_moments(name: str) -> None:
    """Beam i's moments are the single-point moments at ``m + o_i`` (to rounding), and the
    diagonal of the contraction is their ``tr(Σφ Q)``."""
    model = MODELS[name]
    rng = np.random.default_rng(8)
    a = rng.standard_normal((model.size, model.size))
    Q = a @ a.T / model.size
    mo = model.point_set_moments(M, P, OFFSETS)
    diag = np.diagonal(mo.contract(Q))
    for i, o in enumerate(OFFSETS):
        one = model.point_moments(M + o, P)
        np.testing.assert_allclose(mo.mean[i], one.mean, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(mo.jacobian[i], one.jacobian, rtol=1e-12, atol=1e-14)
        assert diag[i] == pytest.approx(float(np.sum(one.cov * Q)), rel=1e-9, abs=1e-12)


def test_hsgp_residual_covariance_is_psd_and_finite_for_any_covariance() -> None:
    theta = _theta(HS, 1)
    sig = np.diag(HS.prior_variance + 1e-3)
    offsets = np.stack([np.zeros(32), np.linspace(-12.0, 12.0, 32)], axis=1)
    for scale in (1e-8, 1e-2, 1.0, 1e3, 1e6):
        D = HS.point_set_moments(M, scale * P, offsets).residual_covariance(theta, sig)
        assert np.all(np.isfinite(D))
        w = np.linalg.eigvalsh(D)
        assert w.min() >= -1e-9 * max(w.max(), 1.0), (scale, w.min())


def test_bad_shapes_are_named() -> None:
    with pytest.raises(ValidationError, match='offsets'):
        HS.point_set_moments(M, P, np.zeros(3))
    with pytest.raises(ValidationError, match='P'):
        LB.point_set_moments(M, np.eye(3), OFFSETS)
    with pytest.raises(ValidationError, match='one position'):
        LB.point_set_moments(np.stack([M, M]), np.stack([P, P]), OFFSETS)
