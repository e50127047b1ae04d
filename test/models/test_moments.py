"""Dynamic Basis Statistics against Monte Carlo sampling (docs/model.md §2, Lemma 3-2.1).

Tolerances are a few sampling standard errors: each statistic is the mean of i.i.d. per-sample
products, whose standard error is their sample standard deviation over √n.
"""

from __future__ import annotations

import numpy as np
import pytest

from wiener_mapping.models.fourier import FourierBasis
from wiener_mapping.models.moments import (DIRECT_FORM_MAX, TrajectoryDBS, point_dbs,
                                           relief_moments)
from wiener_mapping.errors import ValidationError

N_SAMPLES = 250_000
Z = 5.0  # standard errors allowed (about 1e-6 per-entry false-alarm rate)
BASIS = FourierBasis.preset('thesis')


def _assert_mc(samples: np.ndarray, exact: np.ndarray) -> None:
    """Per entry: |mean(samples) - exact| < Z · std(samples)/√n (samples along axis 0)."""
    mean = samples.mean(axis=0)
    se = samples.std(axis=0) / np.sqrt(samples.shape[0])
    err = np.abs(mean - exact)
    assert np.all(err <= Z * se + 1e-12), f'max error / SE = {np.max(err / (se + 1e-300)):.2f}'


def test_point_dbs_mean_cov_and_jacobian_match_sampling() -> None:
    rng = np.random.default_rng(11)
    m = np.array([3.2, 2.8])
    P = np.array([[0.09, 0.05], [0.05, 0.04]])     # correlated, non-isotropic
    d = point_dbs(BASIS.frequencies, m, P)
    x = rng.multivariate_normal(m, P, size=N_SAMPLES)
    phi = BASIS.features(x)
    _assert_mc(phi, d.mean)
    centred = phi - d.mean
    _assert_mc(centred[:, :, None] * centred[:, None, :], d.cov)
    jac = -2.0 * np.sin(x @ BASIS.frequencies.T)[:, :, None] * BASIS.frequencies[None]
    _assert_mc(jac, d.jacobian)
    np.testing.assert_allclose(d.cov, d.cov.T, atol=0)
    assert np.all(d.cov[0] == 0) and np.all(d.jacobian[0] == 0)


def test_point_dbs_is_vectorized_over_batch_axes() -> None:
    rng = np.random.default_rng(2)
    m = rng.normal(size=(3, 4, 2))
    A = rng.normal(size=(3, 4, 2, 2)) * 0.2
    P = A @ np.swapaxes(A, -1, -2)
    d = point_dbs(BASIS.frequencies, m, P)
    one = point_dbs(BASIS.frequencies, m[2, 1], P[2, 1])
    np.testing.assert_allclose(d.cov[2, 1], one.cov, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(d.mean[2, 1], one.mean, rtol=1e-12)


def _correlated_trajectory(rng: np.random.Generator, t1: int) -> tuple[np.ndarray, np.ndarray]:
    means = np.cumsum(rng.normal(size=(t1, 2)), axis=0)
    A = rng.normal(size=(2 * t1, 2 * t1)) * 0.12
    cov = A @ A.T + np.diag(np.tile([0.02, 0.005], t1))
    return means, cov


def test_trajectory_cross_time_contractions_match_sampling() -> None:
    rng = np.random.default_rng(5)
    t1 = 4
    means, cov = _correlated_trajectory(rng, t1)
    traj = TrajectoryDBS.from_joint(BASIS.frequencies, means, cov)
    x = rng.multivariate_normal(means.ravel(), cov, size=N_SAMPLES).reshape(N_SAMPLES, t1, 2)
    phi = BASIS.features(x)                       # (n, T1, K)
    centred = phi - traj.mean
    for q_seed in range(3):
        B = np.random.default_rng(100 + q_seed).normal(size=(11, 11))
        Q = B @ B.T
        M = traj.contract(Q)
        # per-sample (φ_t - μ_t)ᵀ Q (φ_t' - μ_t') has mean tr(Σφ^{tt'} Q)
        prod = np.einsum('ntm,mk,nsk->nts', centred, Q, centred)
        _assert_mc(prod, M)
    _assert_mc(phi, traj.mean)
    jac = -2.0 * np.sin(x @ BASIS.frequencies.T)[..., None] * BASIS.frequencies
    _assert_mc(jac, traj.jacobian)


def test_random_walk_fast_path_equals_general_contraction() -> None:
    rng = np.random.default_rng(8)
    t1 = 60
    means = np.cumsum(rng.normal(size=(t1, 2)), axis=0)
    x0 = np.array([[0.03, 0.01], [0.01, 0.02]])
    q = np.array([[0.004, 0.001], [0.001, 0.002]])
    tau = np.cumsum(rng.uniform(0.05, 0.2, size=t1))
    same = x0 + tau[:, None, None] * q
    tmin = np.minimum.outer(tau, tau)
    joint = (x0[None, :, None, :] + tmin[:, None, :, None] * q[None, :, None, :]).reshape(2 * t1, 2 * t1)
    B = rng.normal(size=(11, 11))
    Q = B @ B.T
    fast = TrajectoryDBS.random_walk(BASIS.frequencies, means, same).contract(Q)
    general = TrajectoryDBS.from_joint(BASIS.frequencies, means, joint).contract(Q)
    np.testing.assert_allclose(fast, general, rtol=1e-10, atol=1e-10)
    np.testing.assert_array_equal(general, general.T)
    # the diagonal is the same-time DBS
    for t in (0, 17, t1 - 1):
        np.testing.assert_allclose(general[t, t], np.trace(point_dbs(BASIS.frequencies, means[t], same[t]).cov @ Q),
                                   rtol=1e-10)


def test_zero_covariance_gives_zero_contraction() -> None:
    means = np.random.default_rng(0).normal(size=(5, 2))
    traj = TrajectoryDBS.from_joint(BASIS.frequencies, means, np.zeros((10, 10)))
    # exact zero up to the rounding of the uᵀQu cancellation in the joint path
    np.testing.assert_allclose(traj.contract(np.eye(11)), 0.0, atol=1e-12)
    np.testing.assert_allclose(traj.mean, BASIS.features(means), rtol=1e-14)


def test_dbs_input_validation() -> None:
    with pytest.raises(ValidationError, match='m, P'):
        point_dbs(BASIS.frequencies, np.zeros(3), np.eye(2))
    with pytest.raises(ValidationError, match='non-finite'):
        point_dbs(BASIS.frequencies, np.array([np.nan, 0.0]), np.eye(2))
    with pytest.raises(ValidationError, match=r'cov: expected shape \(8, 8\)'):
        TrajectoryDBS.from_joint(BASIS.frequencies, np.zeros((4, 2)), np.eye(6))
    traj = TrajectoryDBS.from_joint(BASIS.frequencies, np.zeros((2, 2)), np.eye(4))
    with pytest.raises(ValidationError, match=r'Q: expected shape \(11, 11\)'):
        traj.contract(np.eye(3))


def test_relief_moments_reach_the_no_fix_limit_without_overflow() -> None:
    # x ~ N(m, P) with P huge: every phase is uniform, so Var φ_n = Var(2 cos) = 2 (H_nn = 1/2)
    # and distinct frequencies are uncorrelated (H_mn = 0); the direct cosh form would overflow.
    f1 = FourierBasis.preset('thesis').frequencies[1:]
    P = np.array([[1e6, 2e5], [2e5, 3e6]])
    u, w, h = relief_moments(f1 @ np.array([3.0, -1.0]), f1 @ P @ f1.T)
    assert np.all(np.isfinite(h))
    np.testing.assert_allclose(np.diag(h), 0.5, atol=1e-12)
    np.testing.assert_allclose(h - np.diag(np.diag(h)), 0.0, atol=1e-12)
    np.testing.assert_allclose(np.concatenate([u, w]), 0.0, atol=1e-12)


def test_relief_moments_are_continuous_across_the_switch_to_the_stable_form() -> None:
    f1 = FourierBasis.preset('thesis').frequencies[1:]
    a = f1 @ np.array([0.7, 2.1])
    base = f1 @ np.array([[1.0, 0.2], [0.2, 0.5]]) @ f1.T
    scale = 600.0 / np.diag(base).max()
    below = relief_moments(a, base * scale * (1 - 1e-9))       # direct form
    above = relief_moments(a, base * scale * (1 + 1e-9))       # combined exponents
    for lo, hi in zip(below, above):
        np.testing.assert_allclose(lo, hi, rtol=1e-6, atol=1e-12)


def _random_walk_case(scale: float) -> tuple[np.ndarray, ...]:
    """Means, same-time covariances, joint covariance, times, a PSD contraction matrix and the
    process-noise density of a seeded walk whose start covariance is ``scale`` m² (isotropic)."""
    rng = np.random.default_rng(11)
    t1 = 25
    means = np.cumsum(rng.normal(size=(t1, 2)), axis=0)
    q_noise = np.array([[0.3, 0.05], [0.05, 0.2]])
    tau = np.cumsum(rng.uniform(0.1, 1.0, t1))
    start = scale * np.eye(2)
    same = start[None] + tau[:, None, None] * q_noise
    tmin = np.minimum.outer(tau, tau)
    joint = (start[None, :, None, :] + tmin[:, None, :, None]
             * q_noise[None, :, None, :]).reshape(2 * t1, 2 * t1)
    q = rng.normal(size=(11, 11))
    return means, same, joint, tau, q @ q.T, q_noise


def test_cosh_sinh_m1_has_no_division_by_zero_for_negative_arguments() -> None:
    # 0.5 / (1 + expm1(G)) divided by zero for G < -37 (a window with ~15 m² of covariance)
    from wiener_mapping.models.moments import _cosh_sinh_m1
    G = np.array([-700.0, -40.0, -1e-9, 0.0, 1e-9, 3.0, 700.0])
    with np.errstate(all='raise'):
        ch, sh = _cosh_sinh_m1(G)
    np.testing.assert_allclose(ch, 2.0 * np.sinh(0.5 * G) ** 2, rtol=1e-12, atol=0)   # cosh G − 1
    np.testing.assert_allclose(sh, np.sinh(G), rtol=1e-12, atol=0)


@pytest.mark.parametrize('kind', ['random_walk', 'joint'])
def test_contractions_are_continuous_across_the_switch_to_the_stable_form(kind: str) -> None:
    means, same, joint, _, q, _ = _random_walk_case(1.0)
    f1 = BASIS.frequencies[1:]
    scale = DIRECT_FORM_MAX / np.einsum('mi,tij,mj->tm', f1, same, f1).max()

    def contract(s: float) -> np.ndarray:
        if kind == 'random_walk':
            return TrajectoryDBS.random_walk(BASIS.frequencies, means, same * s).contract(q)
        return TrajectoryDBS.from_joint(BASIS.frequencies, means, joint * s).contract(q)

    below, above = contract(scale * (1 - 1e-9)), contract(scale * (1 + 1e-9))
    # both sides agree to the conditioning of the direct form's products (e^{±300} factors)
    np.testing.assert_allclose(below, above, rtol=0, atol=1e-8 * np.abs(below).max())


@pytest.mark.parametrize('scale', [1e3, 1e5, 1e8])
def test_contractions_reach_the_no_fix_limit_without_overflow(scale: float) -> None:
    """With a huge start covariance every feature's phase is uniform at every time, so only the
    same-frequency difference term survives: ``E[φ_n(x_t) φ_n(x_t')] = 2 cos(f_n·(m_t − m_t'))
    e^{−½ f_nᵀ Q f_n |τ_t − τ_t'|}`` (the walk between the two times) and the means vanish."""
    means, same, joint, tau, q, q_noise = _random_walk_case(scale)
    f = BASIS.frequencies
    ref = np.zeros((len(tau), len(tau)))
    for n in range(1, 11):
        decay = np.exp(-0.5 * (f[n] @ q_noise @ f[n]) * np.abs(tau[:, None] - tau[None, :]))
        phase = np.cos((means @ f[n])[:, None] - (means @ f[n])[None, :])
        ref += q[n, n] * 2.0 * phase * decay
    with np.errstate(over='raise', invalid='raise', divide='raise'):
        rw = TrajectoryDBS.random_walk(f, means, same).contract(q)
        jt = TrajectoryDBS.from_joint(f, means, joint).contract(q)
    # the exponents are differences of numbers of size scale: absolute error ~ scale·1e-16
    tol = 50 * scale * 1e-16 * np.abs(ref).max() + 1e-12
    np.testing.assert_allclose(rw, ref, rtol=0, atol=tol)
    np.testing.assert_allclose(jt, ref, rtol=0, atol=tol)
