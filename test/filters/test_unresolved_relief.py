"""The hsgp model's relief above its cut-off as a per-beam model error (docs/multibeam.md §11)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import quad
from scipy.special import j0

from wiener_mapping.errors import ValidationError
from wiener_mapping.filters import FilterPrior, JointFilter
from wiener_mapping.models import FourierBasis
from wiener_mapping.models.hilbert import HilbertGP
from wiener_mapping.models.spectral import spectral_density
from wiener_mapping.stream.config import MapperConfig

#: A small box (few sines) so the filter tests stay fast.
MODEL = HilbertGP((0.0, 20.0, 0.0, 20.0), length_scale=4.0, relief_std=1.0, tail=0.05)


def _prior(model: HilbertGP, x0: object, p0: object) -> FilterPrior:
    mean = np.zeros(model.size)
    mean[0] = 40.0
    var = model.prior_variance.copy()
    var[0] = 1.0
    return FilterPrior(mean, np.diag(var), np.asarray(x0, float), np.asarray(p0, float))


@pytest.mark.parametrize('kernel', ['matern32', 'matern52', 'se'])
def test_unresolved_covariance_is_the_spectral_tail(kernel: str) -> None:
    """ρ_u(r) against the tail integral done independently (adaptive quadrature from ω_max to
    ∞); its value at 0 is the tail fraction by the cut-off's construction."""
    model = HilbertGP((0.0, 30.0, 0.0, 30.0), kernel=kernel, length_scale=5.0, relief_std=2.0)
    assert model.unresolved_variance() == pytest.approx(model.tail * 4.0, rel=1e-6)
    offsets = np.array([[0.0, 0.0], [0.4, 0.0], [0.0, 1.5], [3.0, 4.0], [-6.0, 2.0]])
    cov = model.unresolved_covariance(offsets)
    for j in range(1, len(offsets)):
        d = float(np.hypot(*offsets[j]))
        ref = quad(lambda w: spectral_density(w, kernel, 5.0, 4.0) * j0(w * d) * w / (2 * np.pi),
                   model.max_frequency, np.inf, limit=400)[0]
        # the table's linear interpolation at ℓ/500 spacing: relative error ~1e-5 of the variance
        assert cov[0, j] == pytest.approx(ref, abs=1e-5 * cov[0, 0])
    np.testing.assert_allclose(cov, cov.T)


def test_unresolved_covariance_of_a_swath_is_positive_semidefinite() -> None:
    ang = np.linspace(-np.pi / 3, np.pi / 3, 128)
    offsets = np.stack([np.zeros(128), 4.0 * np.tan(ang)], axis=1)
    cov = MODEL.unresolved_covariance(offsets)
    w = np.linalg.eigvalsh(cov)
    # beams closer than ~1/ω_max share their unresolved relief: far from diagonal
    assert cov[63, 64] > 0.5 * cov[63, 63]
    assert w.min() > -1e-8 * w.max()


def test_one_beam_at_nadir_is_the_single_update_with_the_tail_variance() -> None:
    filt = JointFilter(MODEL, 0.01, 0.01, unresolved=True)
    state = filt.initial(_prior(MODEL, [9.3, 10.1], 0.3 * np.eye(2)))
    one, _ = filt.update(state, 40.7)
    ping, _ = filt.update_points(state, [40.7], [[0.0, 0.0]])
    np.testing.assert_allclose(ping.mean, one.mean, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(ping.cov, one.cov, rtol=1e-8, atol=1e-12)
    plain = JointFilter(MODEL, 0.01, 0.01).update(state, 40.7, 0.01 + MODEL.unresolved_variance())
    np.testing.assert_allclose(one.mean, plain[0].mean, rtol=1e-12)


def test_known_position_ping_is_regression_with_the_correlated_error() -> None:
    """With P = 0 the ping is linear in θ: the update is the posterior of a linear regression
    whose noise covariance is diag(r) plus the unresolved relief's covariance."""
    rng = np.random.default_rng(3)
    filt = JointFilter(MODEL, 0.01, 0.01, unresolved=True)
    prior = _prior(MODEL, [10.0, 9.0], np.zeros((2, 2)))
    state = filt.initial(prior)
    offsets = np.stack([np.zeros(16), np.linspace(-5.0, 5.0, 16)], axis=1)
    y = 40.0 + rng.normal(size=16)
    r = np.full(16, 0.02)
    post, _ = filt.update_points(state, y, offsets, r)
    H = MODEL.features(np.array([10.0, 9.0]) + offsets)
    R = np.diag(r) + MODEL.unresolved_covariance(offsets)
    S0 = np.asarray(prior.theta_cov)
    K = S0 @ H.T @ np.linalg.inv(H @ S0 @ H.T + R)
    np.testing.assert_allclose(post.theta, prior.theta_mean + K @ (y - H @ prior.theta_mean),
                               rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(post.cov[2:, 2:], S0 - K @ H @ S0, rtol=1e-7, atol=1e-10)


def test_a_model_without_a_tail_is_refused() -> None:
    with pytest.raises(ValidationError, match='unresolved'):
        JointFilter(FourierBasis.preset('thesis'), 0.01, 0.01, unresolved=True)


def test_the_mapper_passes_the_option_to_the_hsgp_filter() -> None:
    from wiener_mapping.stream.mapper import OnlineMapper
    cfg = MapperConfig(map_model='hsgp', map_bounds=(0.0, 20.0, 0.0, 20.0),
                       seabed_length_scale=4.0, unresolved_relief=True)
    assert OnlineMapper(cfg)._filter.unresolved   # noqa: SLF001
    with pytest.raises(ValidationError, match='unresolved_relief'):
        MapperConfig(map_model='hsgp', map_bounds=(0.0, 20.0, 0.0, 20.0), unresolved_relief=1.0)
