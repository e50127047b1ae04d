"""The joint filter's vector update of a multibeam ping and the point-set moments behind it
(docs/multibeam.md §2-3)."""

from __future__ import annotations

import numpy as np

from wiener_mapping.filters import FilterPrior, JointFilter
from wiener_mapping.filters.points import SequentialPoints
from wiener_mapping.models import FourierBasis, UniformPrior

BASIS = FourierBasis.preset('thesis')
MILD = UniformPrior.from_bounds([35.0] + [0.2] * 10, [45.0] + [0.8] * 10, 11)


def test_point_set_moments_match_monte_carlo() -> None:
    """Means, Jacobians and the depth covariance ``tr(Σφ^{ij} M)`` of three shifted points of one
    Gaussian position, against 400 000 samples: each statistic within 5 standard errors."""
    rng = np.random.default_rng(11)
    m = np.array([1.3, -0.4])
    P = np.array([[0.08, 0.02], [0.02, 0.05]])
    offsets = np.array([[0.0, 0.0], [0.7, -2.1], [-1.5, 3.2]])
    theta = MILD.sample(rng, 1)[0]
    n = 400_000
    x = rng.multivariate_normal(m, P, size=n)
    pts = x[:, None, :] + offsets                                    # (n, 3, 2)
    phi = BASIS.features(pts)                                        # (n, 3, K)
    mo = BASIS.point_set_moments(m, P, offsets)
    se = phi.std(axis=0) / np.sqrt(n)
    assert np.all(np.abs(phi.mean(axis=0) - mo.mean) <= 5 * se + 1e-12)
    h = phi @ theta                                                  # (n, 3)
    cov = np.cov(h, rowvar=False)
    # Σθ = 0: tr(Σφ^{ij} θθᵀ) is Cov(h(x+o_i), h(x+o_j)); its standard error from the 4th moment
    hc = h - h.mean(axis=0)
    se_cov = np.sqrt(np.var(hc[:, :, None] * hc[:, None, :], axis=0) / n)
    exact = mo.contract(np.outer(theta, theta))
    assert np.all(np.abs(cov - exact) <= 5 * se_cov), (cov, exact)
    g = mo.depth_gradients(theta)
    grad = BASIS.gradient(theta, pts.reshape(-1, 2)).reshape(n, 3, 2).mean(axis=0)
    np.testing.assert_allclose(g, grad, atol=5 * 0.03)
    # the residual D = A - G P Gᵀ is positive semi-definite and equals its definition
    D = mo.residual_covariance(theta, np.zeros((11, 11)))
    np.testing.assert_allclose(D, exact - g @ P @ g.T, atol=1e-10)
    assert np.linalg.eigvalsh(D).min() > -1e-12


def test_residual_covariance_is_positive_semidefinite_for_any_covariance() -> None:
    rng = np.random.default_rng(2)
    theta, sig = MILD.mean, MILD.cov
    offsets = np.stack([np.zeros(64), np.linspace(-30.0, 30.0, 64)], axis=1)
    for scale in (1e-8, 1e-3, 0.1, 10.0, 1e4, 1e8):
        P = scale * np.array([[1.0, 0.3], [0.3, 0.5]])
        D = BASIS.point_set_moments(rng.normal(size=2), P, offsets).residual_covariance(theta, sig)
        assert np.all(np.isfinite(D))
        w = np.linalg.eigvalsh(D)
        assert w.min() >= -1e-9 * max(w.max(), 1.0), (scale, w.min())


def test_known_position_vector_update_is_bayesian_linear_regression() -> None:
    """With P = 0 the ping is linear in θ: the vector update, the sequential updates and the
    closed-form posterior agree."""
    rng = np.random.default_rng(0)
    filt = JointFilter(BASIS, 0.01, 0.01)
    state = filt.initial(FilterPrior(MILD.mean, MILD.cov, [3.2, 2.8], np.zeros((2, 2))))
    offsets = rng.normal(size=(20, 2)) * 3.0
    y = 40.0 + rng.normal(size=20)
    r = np.full(20, 0.05)
    vec, _ = filt.update_points(state, y, offsets, r)
    seq, _ = SequentialPoints.update_points(filt, state, y, offsets, r)
    H = BASIS.features(np.array([3.2, 2.8]) + offsets)
    prec = np.linalg.inv(MILD.cov) + H.T @ H / 0.05
    cov = np.linalg.inv(prec)
    mean = cov @ (np.linalg.solve(MILD.cov, MILD.mean) + H.T @ y / 0.05)
    np.testing.assert_allclose(vec.theta, mean, rtol=1e-9)
    np.testing.assert_allclose(vec.cov[2:, 2:], cov, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(seq.theta, mean, rtol=1e-9)


def test_batched_ping_equals_the_runs_one_at_a_time() -> None:
    rng = np.random.default_rng(1)
    filt = JointFilter(BASIS, 0.01, 0.01, saturation=2.0)
    prior = FilterPrior(MILD.mean, MILD.cov, [3.2, 2.8], np.diag([0.3, 0.2]))
    batch = filt.initial(prior, (3,))
    one = filt.initial(prior)
    y = 40.0 + rng.normal(size=(3, 16))
    o = rng.normal(size=(3, 16, 2))
    new, info = filt.update_points(batch, y, o)
    for k in range(3):
        ref, ref_info = filt.update_points(one, y[k], o[k])
        np.testing.assert_allclose(new.mean[k], ref.mean, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(new.cov[k], ref.cov, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(info.innovation[k], ref_info.innovation, rtol=1e-12)


def test_a_gated_beam_leaves_the_update() -> None:
    """Without saturation, a beam beyond the gate changes nothing: the update equals the one
    without that beam."""
    filt = JointFilter(BASIS, 0.01, 0.01, gate=4.0)
    state = filt.initial(FilterPrior(MILD.mean, MILD.cov, [3.2, 2.8], np.diag([0.3, 0.2])))
    offsets = np.stack([np.zeros(5), np.linspace(-4.0, 4.0, 5)], axis=1)
    y = BASIS.features(np.array([3.2, 2.8]) + offsets) @ MILD.mean
    y_bad = y.copy()
    y_bad[2] += 500.0
    new, info = filt.update_points(state, y_bad, offsets)
    keep = np.array([0, 1, 3, 4])
    ref, _ = filt.update_points(state, y[keep], offsets[keep])
    assert info.accepted.tolist() == [True, True, False, True, True]
    np.testing.assert_allclose(new.mean, ref.mean, rtol=1e-12)
    np.testing.assert_allclose(new.cov, ref.cov, rtol=1e-10, atol=1e-14)


def test_a_ping_localizes_better_than_its_nadir_beam() -> None:
    """On the thesis seabed, 32 beams across a 12 m swath shrink the position covariance more
    than the nadir beam alone (the across-track beams see the seabed's gradient)."""
    filt = JointFilter(BASIS, 0.01, 0.01)
    theta = MILD.mean
    state = filt.initial(FilterPrior(theta, 1e-6 * np.eye(11), [3.2, 2.8], 0.05 * np.eye(2)))
    offsets = np.stack([np.zeros(32), np.linspace(-6.0, 6.0, 32)], axis=1)
    y = BASIS.features(np.array([3.2, 2.8]) + offsets) @ theta
    ping, _ = filt.update_points(state, y, offsets)
    nadir, _ = filt.update(state, float(BASIS.features(np.array([3.2, 2.8])) @ theta))
    assert np.trace(ping.cov[:2, :2]) < 0.5 * np.trace(nadir.cov[:2, :2])
