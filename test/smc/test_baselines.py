"""SMC baselines of docs/model.md §5 (thesis Chapter 4, Appendix A) against known answers.

The particle machinery (BPF, FFBSi, CPF-AS, resampling) is checked on a linear-Gaussian model,
where the Kalman filter and the RTS smoother are exact; the θ samplers against closed-form
truncated-normal moments and a quadrature reference; PSEM and PGAS on small seeded surveys. The
online dual BPF-KF is a filter: test/filters/test_dual_bpf_kf.py.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import lsq_linear
from scipy.stats import kstest, truncnorm

from wiener_mapping.errors import ValidationError
from wiener_mapping.models import FourierBasis, UniformPrior
from wiener_mapping.smc import (ParticleFilterOutput, bootstrap_particle_filter,
                                conditional_pf_ancestor_sampling, ffbsi, pgas, psem, psem_m_step,
                                systematic_indices, systematic_resample, theta_conditional,
                                truncated_gaussian_gibbs, truncated_normal)
from wiener_mapping.smc.resampling import (categorical_rows, effective_sample_size, logsumexp,
                                           multinomial, normalize_log_weights)
from wiener_mapping.record import Record
from wiener_mapping_sim.survey import (ThesisDesign, measure, record_from_inputs, simulate_states,
                                       uniform_input)

from helpers import known_state_survey

BASIS = FourierBasis.preset('thesis')
#: A mild seabed (docs/model.md §7): 40 m mean depth, metre-scale relief; per-coefficient prior box.
MILD_LOW = np.r_[35.0, np.full(10, 0.2)]
MILD_HIGH = np.r_[45.0, np.full(10, 0.8)]


# ------------------------------------------------------------------ linear-Gaussian reference
H_ROW = np.array([1.0, 0.5])
LIN_Q = np.diag([0.2, 0.1])          # m²/s
LIN_X0 = np.array([1.0, -2.0])
LIN_P0 = np.diag([0.5, 0.3])


def _linear_record(rng: np.random.Generator, n: int = 26, dt: float = 0.5,
                   var: float = 0.2) -> tuple[Record, np.ndarray]:
    disp = np.zeros((n, 2))
    disp[1:] = rng.normal(size=(n - 1, 2))
    dts = np.full(n, dt)
    dts[0] = 0.0
    x = np.empty((n, 2))
    x[0] = rng.multivariate_normal(LIN_X0, LIN_P0)
    for t in range(1, n):
        x[t] = x[t - 1] + disp[t] + rng.multivariate_normal(np.zeros(2), LIN_Q * dt)
    y = x @ H_ROW + np.sqrt(var) * rng.standard_normal(n)
    return Record.create(disp, dts, y, var), x


def _kalman_rts(rec: Record) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """Exact filtered and smoothed moments and log-likelihood of y = Hx + v (A = I)."""
    n = len(rec)
    mp, pp = np.empty((n, 2)), np.empty((n, 2, 2))
    mf, pf = np.empty((n, 2)), np.empty((n, 2, 2))
    m, p = LIN_X0.copy(), LIN_P0.copy()
    ll = 0.0
    for t in range(n):
        m = m + rec.displacements[t]
        p = p + LIN_Q * rec.dts[t]
        mp[t], pp[t] = m, p
        s = H_ROW @ p @ H_ROW + rec.variances[t]
        k = p @ H_ROW / s
        e = rec.depths[t] - H_ROW @ m
        ll += -0.5 * (np.log(2 * np.pi * s) + e * e / s)
        m = m + k * e
        p = p - np.outer(k, k) * s
        mf[t], pf[t] = m, p
    ms, ps = mf.copy(), pf.copy()
    for t in range(n - 2, -1, -1):
        c = np.linalg.solve(pp[t + 1].T, pf[t].T).T          # P_t P⁻_{t+1}⁻¹ (A = I)
        ms[t] = mf[t] + c @ (ms[t + 1] - mp[t + 1])
        ps[t] = pf[t] + c @ (ps[t + 1] - pp[t + 1]) @ c.T
    return mf, pf, ms, ps, ll


def _linear_h(x: np.ndarray) -> np.ndarray:
    return x @ H_ROW


def _mild_survey(seed: int, n_steps: int, sigma_w2: float = 0.001, dt: float = 0.1,
                 speed: float = 200.0) -> tuple[Record, np.ndarray, np.ndarray]:
    """Record, true θ and true states of a mild-seabed survey with i.i.d. uniform inputs."""
    rng = np.random.default_rng(seed)
    prior = UniformPrior.from_bounds(MILD_LOW, MILD_HIGH, 11)
    theta = prior.sample(rng)
    u = uniform_input(n_steps, rng, -speed, speed)
    x = simulate_states(u, dt, (3.2, 2.8), sigma_w2, sigma_w2, rng)
    y = measure(BASIS, theta, x, 0.1 * rng.standard_normal(n_steps + 1))
    return record_from_inputs(u, dt, y, 0.01), theta, x


# ------------------------------------------------------------------ BPF and FFBSi
@pytest.mark.parametrize('threshold', [1.0, 0.5])
def test_bpf_matches_the_kalman_filter_on_a_linear_gaussian_model(threshold: float) -> None:
    rec, _ = _linear_record(np.random.default_rng(11))
    mf, pf_cov, _, _, ll = _kalman_rts(rec)
    out = bootstrap_particle_filter(None, rec, None, LIN_X0, LIN_P0, LIN_Q, 4000,
                                    np.random.default_rng(12), resample_threshold=threshold,
                                    measurement_fn=_linear_h)
    assert out.particles.shape == (len(rec), 4000, 2)
    np.testing.assert_allclose(np.exp(out.log_weights).sum(axis=1), 1.0, rtol=1e-12)
    z = (out.filtered_mean() - mf) / np.sqrt(np.diagonal(pf_cov, axis1=1, axis2=2))
    # tolerances: about 5 Monte Carlo standard deviations of the worst of 52 (t, coordinate) pairs
    assert np.max(np.abs(z)) < 0.3, np.max(np.abs(z))
    ratio = np.diagonal(out.filtered_cov(), axis1=1, axis2=2) / np.diagonal(pf_cov, axis1=1, axis2=2)
    assert np.max(np.abs(ratio - 1)) < 0.35, ratio
    assert abs(out.log_likelihood - ll) < 0.35, (out.log_likelihood, ll)
    assert np.sqrt(np.mean(z ** 2)) < 0.12
    if threshold == 1.0:
        assert out.resampled[1:].all()
    else:
        assert not out.resampled.all()
        assert np.all(out.ess[:-1][~out.resampled[1:]] >= 0.5 * 4000)


@pytest.mark.parametrize('trials', [16, 0])
def test_ffbsi_matches_the_rts_smoother_on_a_linear_gaussian_model(trials: int) -> None:
    """Both backward samplers: rejection with exact fallback (default) and the exact draw."""
    rec, _ = _linear_record(np.random.default_rng(21))
    _, _, ms, ps, _ = _kalman_rts(rec)
    out = bootstrap_particle_filter(None, rec, None, LIN_X0, LIN_P0, LIN_Q, 3000,
                                    np.random.default_rng(22), measurement_fn=_linear_h)
    trajs = ffbsi(out, rec, LIN_Q, 600, np.random.default_rng(23), max_rejection_trials=trials)
    assert trajs.shape == (600, len(rec), 2)
    sd = np.sqrt(np.diagonal(ps, axis1=1, axis2=2))
    z = (trajs.mean(axis=0) - ms) / sd
    assert np.max(np.abs(z)) < 0.4, np.max(np.abs(z))
    assert np.sqrt(np.mean(z ** 2)) < 0.25
    ratio = trajs.var(axis=0) / sd ** 2
    assert np.max(np.abs(ratio - 1)) < 0.4, ratio
    # lag-one cross-covariance of the smoothed path, Cov(x_t, x_{t+1}) = P_t P⁻_{t+1}⁻¹ P^s_{t+1}
    # summarised by the correlation of successive x-coordinates, should be high (random walk)
    corr = np.corrcoef(trajs[:, 10, 0], trajs[:, 11, 0])[0, 1]
    assert corr > 0.3
    # each smoothed point is one of the forward particles at that time
    t = 7
    assert np.all(np.isin(trajs[:, t, 0], out.particles[t, :, 0]))


@pytest.mark.parametrize('trials', [0, 1, 16])
def test_ffbsi_backward_draws_have_the_exact_discrete_law(trials: int) -> None:
    """One backward step on hand-made particles: the frequencies of (b_0, b_1) match
    P(b_1 = j) P(b_0 = i | b_1 = j) ∝ ν̄_1^j ν̄_0^i N(x_1^j; x_0^i + d_1, Q·dt_1), whether the draw
    comes from rejection sampling, the exact fallback, or a mixture of both (trials = 1)."""
    x0 = np.array([[0.0, 0.0], [0.5, 0.1], [-0.4, 0.3], [1.2, -0.2]])
    x1 = np.array([[0.3, 0.0], [1.0, 0.4], [-0.2, -0.1]])
    w0, w1 = np.array([0.1, 0.4, 0.3, 0.2]), np.array([0.5, 0.2, 0.3])
    rec = Record.create([[0.0, 0.0], [0.1, 0.0]], [0.0, 1.0], [0.0, 0.0], 1.0)
    q = np.array([[0.3, 0.05], [0.05, 0.2]])
    pad = np.vstack([x1, x1[:1]])                         # the output needs equal counts per step
    pf = ParticleFilterOutput(np.stack([x0, pad]), np.log(np.stack([w0, np.r_[w1, 0.0] + 1e-300])),
                              np.zeros((2, 4), dtype=np.intp), 0.0, np.ones(2), np.zeros(2, bool))
    n = 100_000
    trajs = ffbsi(pf, rec, q, n, np.random.default_rng(191), max_rejection_trials=trials)
    i0 = np.argmin(np.abs(trajs[:, 0, None, 0] - x0[None, :, 0]), axis=1)
    i1 = np.argmin(np.abs(trajs[:, 1, None, 0] - x1[None, :, 0]), axis=1)
    freq = np.zeros((4, 3))
    np.add.at(freq, (i0, i1), 1.0 / n)
    r = x1[None, :, :] - x0[:, None, :] - rec.displacements[1]
    dens = np.exp(-0.5 * np.einsum('ijk,kl,ijl->ij', r, np.linalg.inv(q), r))
    cond = w0[:, None] * dens
    exact = cond / cond.sum(axis=0) * w1[None, :]
    np.testing.assert_allclose(freq, exact, atol=4 * np.sqrt(exact.max() / n) + 1e-4)


def test_ffbsi_follows_the_ancestry_across_point_mass_steps() -> None:
    rec, _ = _linear_record(np.random.default_rng(31), n=8)
    dts = rec.dts.copy()
    dts[4] = 0.0                                    # x_4 = x_3 + d_4 exactly
    rec = Record.create(rec.displacements, dts, rec.depths, rec.variances)
    out = bootstrap_particle_filter(None, rec, None, LIN_X0, LIN_P0, LIN_Q, 200,
                                    np.random.default_rng(32), measurement_fn=_linear_h)
    trajs = ffbsi(out, rec, LIN_Q, 50, np.random.default_rng(33))
    np.testing.assert_allclose(trajs[:, 4] - trajs[:, 3], np.broadcast_to(rec.displacements[4], (50, 2)),
                               atol=1e-12)


def test_batched_resampling_equals_each_row_alone() -> None:
    rng = np.random.default_rng(43)
    w = rng.random((5, 300)) ** 4
    u = rng.random(5)
    batch = systematic_indices(w, u)
    for r in range(5):
        np.testing.assert_array_equal(batch[r], systematic_indices(w[r], u[r]))


def test_weights_in_the_log_domain() -> None:
    lw = np.array([[-1e4, -1e4 + 1.0, -1e4 - 2.0], [0.0, 0.0, 0.0]])
    logw, w = normalize_log_weights(lw)          # nothing underflows to 0/0
    np.testing.assert_allclose(w.sum(axis=1), 1.0, rtol=1e-15)
    np.testing.assert_allclose(np.exp(logw), w, rtol=1e-14)
    np.testing.assert_allclose(w[0], np.exp(lw[0] - lw[0].max()) / np.exp(lw[0] - lw[0].max()).sum())
    np.testing.assert_allclose(effective_sample_size(w), [1.0 / (w[0] ** 2).sum(), 3.0])
    assert logsumexp(np.array([-np.inf, -np.inf])) == -np.inf
    assert logsumexp(np.array([1000.0, 1000.0])) == pytest.approx(1000.0 + np.log(2.0))
    rng = np.random.default_rng(44)
    draws = multinomial(np.log(np.array([0.2, 0.0, 0.8]) + 1e-300), 20_000, rng)
    np.testing.assert_allclose(np.bincount(draws, minlength=3) / 20_000, [0.2, 0.0, 0.8],
                               atol=0.015)
    rows = categorical_rows(np.log(np.array([[1.0, 1e-300, 1e-300], [1e-300, 1e-300, 1.0]])), rng)
    np.testing.assert_array_equal(rows, [0, 2])


def test_systematic_resampling_is_unbiased_and_skips_zero_weights() -> None:
    rng = np.random.default_rng(41)
    w = np.array([0.0, 0.5, 0.0, 0.3, 0.2])
    with np.errstate(divide='ignore'):
        lw = np.log(w)
    counts = np.zeros(5)
    for _ in range(200):
        idx = systematic_resample(lw, rng)
        assert not np.isin(idx, [0, 2]).any()
        c = np.bincount(idx, minlength=5)
        # systematic resampling: each count is floor or ceil of N·w
        assert np.all(np.abs(c - 5 * w) < 1)
        counts += c
    np.testing.assert_allclose(counts / (200 * 5), w, atol=0.02)
    with np.errstate(divide='ignore'):
        lwb = np.log(np.array([[0.5, 0.5, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0], [0.25, 0.25, 0.25, 0.25]]))
    batch = systematic_resample(lwb, rng)
    assert batch.shape == (3, 4)
    np.testing.assert_array_equal(np.sort(batch, axis=1), [[0, 0, 1, 1], [3, 3, 3, 3], [0, 1, 2, 3]])


# ------------------------------------------------------------------ CPF-AS
def test_cpf_as_keeps_the_reference_and_returns_a_lineage() -> None:
    rec, x = _linear_record(np.random.default_rng(51), n=15)
    ref = x + 0.3
    out = conditional_pf_ancestor_sampling(None, rec, None, ref, LIN_X0, LIN_P0, LIN_Q, 30,
                                           np.random.default_rng(52), measurement_fn=_linear_h)
    np.testing.assert_array_equal(out.particles[:, -1], ref)
    assert out.trajectory.shape == ref.shape
    for t in range(len(rec)):
        assert np.any(np.all(out.particles[t] == out.trajectory[t], axis=1))
    # with a single particle the kernel must return the reference
    one = conditional_pf_ancestor_sampling(None, rec, None, ref, LIN_X0, LIN_P0, LIN_Q, 1,
                                           np.random.default_rng(53), measurement_fn=_linear_h)
    np.testing.assert_array_equal(one.trajectory, ref)


@pytest.mark.parametrize('ancestor_sampling', [True, False])
def test_cpf_kernel_leaves_the_smoothing_distribution_invariant(ancestor_sampling: bool) -> None:
    """Iterating x̄ ← CPF(-AS)(x̄) at fixed parameters is an MCMC chain for p(x̄ | ȳ): its
    long-run moments equal the RTS smoother's."""
    rec, x = _linear_record(np.random.default_rng(61), n=8)
    _, _, ms, ps, _ = _kalman_rts(rec)
    rng = np.random.default_rng(62)
    traj = x + 2.0                                           # a poor start, forgotten in burn-in
    keep = []
    for it in range(3000):
        traj = conditional_pf_ancestor_sampling(None, rec, None, traj, LIN_X0, LIN_P0, LIN_Q, 15,
                                                rng, ancestor_sampling=ancestor_sampling,
                                                measurement_fn=_linear_h).trajectory
        if it >= 200:
            keep.append(traj)
    chain = np.array(keep)
    sd = np.sqrt(np.diagonal(ps, axis1=1, axis2=2))
    z = (chain.mean(axis=0) - ms) / sd
    assert np.max(np.abs(z)) < 0.15, np.max(np.abs(z))
    ratio = chain.var(axis=0) / sd ** 2
    assert np.max(np.abs(ratio - 1)) < 0.3, ratio


# ------------------------------------------------------------------ truncated Gaussians
@pytest.mark.parametrize(('a', 'b'), [(-1.0, 2.0), (3.0, 5.0), (8.0, 9.0), (30.0, 31.0),
                                      (-np.inf, -20.0), (-0.5, np.inf), (-np.inf, np.inf),
                                      (5.0, 5.001), (-40.0, -39.5)])
def test_truncated_normal_matches_scipy_moments_even_in_the_tails(a: float, b: float) -> None:
    mu, sd, n = 2.0, 3.0, 20000
    lo, hi = mu + sd * a, mu + sd * b
    x = truncated_normal(np.full(n, mu), sd, lo, hi, np.random.default_rng(71))
    ref = truncnorm(a, b, loc=mu, scale=sd)
    assert np.all((x >= lo) & (x <= hi))
    assert abs(x.mean() - ref.mean()) < 5 * np.sqrt(ref.var() / n)
    assert abs(x.var() / ref.var() - 1) < 0.08
    assert kstest(x, ref.cdf).pvalue > 1e-3


def test_gibbs_kernel_in_one_dimension_reproduces_the_truncated_normal() -> None:
    rng = np.random.default_rng(81)
    prec, mean = 4.0, 0.3                      # N(0.3, 0.25) truncated to [0.5, 3]
    th = np.array([1.0])
    draws = np.empty(4000)
    for i in range(draws.size):
        th = truncated_gaussian_gibbs(th, [[prec]], [prec * mean], 0.5, 3.0, rng)
        draws[i] = th[0]
    ref = truncnorm((0.5 - mean) * 2, (3.0 - mean) * 2, loc=mean, scale=0.5)
    assert draws.min() >= 0.5 and draws.max() <= 3.0
    assert abs(draws.mean() - ref.mean()) < 5 * np.sqrt(ref.var() / draws.size)
    assert abs(draws.var() / ref.var() - 1) < 0.1


def _grid_moments(mean: np.ndarray, cov: np.ndarray, lo: np.ndarray,
                  hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = 1200
    gx = lo[0] + (np.arange(n) + 0.5) * (hi[0] - lo[0]) / n
    gy = lo[1] + (np.arange(n) + 0.5) * (hi[1] - lo[1]) / n
    pts = np.stack(np.meshgrid(gx, gy, indexing='ij'), axis=-1) - mean
    dens = np.exp(-0.5 * np.einsum('...i,ij,...j->...', pts, np.linalg.inv(cov), pts))
    dens /= dens.sum()
    m = np.einsum('xy,xyi->i', dens, pts)
    r = pts - m
    return m + mean, np.einsum('xy,xyi,xyj->ij', dens, r, r)


@pytest.mark.parametrize('axes_only', [False, True])
def test_gibbs_kernel_on_a_correlated_truncated_gaussian(axes_only: bool) -> None:
    mean = np.array([1.0, 0.5])
    cov = 0.5 * np.array([[1.0, 0.9], [0.9, 1.0]])
    lo, hi = np.array([0.0, -0.2]), np.array([2.0, 0.6])      # both bounds of y bind
    prec = np.linalg.inv(cov)
    ref_mean, ref_cov = _grid_moments(mean, cov, lo, hi)
    rng = np.random.default_rng(91 + axes_only)
    th = 0.5 * (lo + hi)
    draws = np.empty((6000, 2))
    for i in range(draws.shape[0]):
        th = truncated_gaussian_gibbs(th, prec, prec @ mean, lo, hi, rng,
                                      directions=np.eye(2) if axes_only else None)
        draws[i] = th
    assert np.all((draws >= lo) & (draws <= hi))
    np.testing.assert_allclose(draws.mean(axis=0), ref_mean, atol=0.012)
    np.testing.assert_allclose(np.cov(draws.T), ref_cov, atol=0.007)
    # the box matters: the untruncated moments are far off
    assert np.max(np.abs(ref_mean - mean)) > 0.1 and np.max(np.abs(ref_cov - cov)) > 0.1


def test_gibbs_kernel_stays_in_a_box_far_in_the_tail() -> None:
    """11-D: the untruncated mass in the box is about Φ(-20)¹¹ (rejection is hopeless); with a
    diagonal precision the target factorizes, so each coordinate is an exact 1-D tail law."""
    rng = np.random.default_rng(101)
    k = 11
    prec = np.eye(k) / 0.01
    th = np.full(k, 5.0)
    draws = np.empty((600, k))
    for i in range(draws.shape[0]):
        th = truncated_gaussian_gibbs(th, prec, np.zeros(k), 2.0, 8.0, rng)
        draws[i] = th
    assert np.all((draws >= 2.0) & (draws <= 8.0))
    ref = truncnorm(20.0, 80.0, loc=0.0, scale=0.1)
    assert abs(draws[100:].mean() - ref.mean()) < 5 * np.sqrt(ref.var() / draws[100:].size)
    # a correlated precision as far out: still valid, finite and inside the box
    q, _ = np.linalg.qr(rng.normal(size=(k, k)))
    prec2 = q @ np.diag(np.geomspace(1.0, 1e4, k)) @ q.T
    th = np.full(k, 5.0)
    for _ in range(50):
        th = truncated_gaussian_gibbs(th, prec2, np.zeros(k), 2.0, 8.0, rng)
        assert np.all(np.isfinite(th)) and np.all((th >= 2.0) & (th <= 8.0))


def test_theta_conditional_is_bayesian_linear_regression() -> None:
    rng = np.random.default_rng(111)
    x = rng.normal(size=(40, 2)) * 4
    var = rng.uniform(0.005, 0.05, 40)
    y = rng.normal(size=40)
    gram, gvec = theta_conditional(BASIS.features(x), y, var)
    phi = BASIS.features(x)
    np.testing.assert_allclose(gram, phi.T @ np.diag(1 / var) @ phi, rtol=1e-12)
    np.testing.assert_allclose(np.linalg.solve(gram, gvec),
                               np.linalg.lstsq(phi / np.sqrt(var)[:, None], y / np.sqrt(var),
                                               rcond=None)[0], rtol=1e-8)


# ------------------------------------------------------------------ PSEM
def test_psem_m_step_equals_bounded_least_squares() -> None:
    rng = np.random.default_rng(121)
    ns, t1, k = 5, 30, 6
    phi = rng.normal(size=(ns, t1, k))
    var = rng.uniform(0.01, 0.1, t1)
    y = phi[0] @ np.array([3.0, -2.0, 0.5, 1.0, 4.0, 0.0]) + 0.1 * rng.normal(size=t1)
    a = (phi / np.sqrt(var)[None, :, None]).reshape(-1, k)
    b = np.broadcast_to(y / np.sqrt(var), (ns, t1)).ravel()
    free = np.linalg.lstsq(a, b, rcond=None)[0]
    lo, hi = free - 1.0, free + 1.0
    hi[0] = free[0] - 0.3                          # exclude the unconstrained optimum
    lo[1] = free[1] + 0.2
    est = psem_m_step(phi, y, var, lo, hi)
    ref = lsq_linear(a, b, bounds=(lo, hi), method='bvls', tol=1e-12).x
    np.testing.assert_allclose(est, ref, atol=1e-8)
    assert np.all((est >= lo) & (est <= hi))
    assert np.sum((est == lo) | (est == hi)) >= 2                 # the bounds are active
    # a rank-deficient problem (fewer rows than unknowns): same optimal objective
    est2 = psem_m_step(phi[:1, :3], y[:3], var[:3], lo, hi)
    ref2 = lsq_linear(a[:3], b[:3], bounds=(lo, hi), method='bvls').x
    assert np.all((est2 >= lo) & (est2 <= hi))
    obj = lambda th: np.sum((a[:3] @ th - b[:3]) ** 2)  # noqa: E731
    assert obj(est2) <= obj(ref2) + 1e-8


@pytest.mark.parametrize('noise', [0.0, 1e-10])
def test_psem_with_known_states_is_the_bounded_least_squares_fit(noise: float) -> None:
    rec, _, x = known_state_survey(25, 131)
    ref = lsq_linear(BASIS.features(x) / 0.1, rec.depths / 0.1, bounds=(2.0, 8.0), method='bvls').x
    res = psem(BASIS, rec, (3.2, 2.8), noise, (2.0, 8.0), noise, 50, 20, 3,
               np.random.default_rng(132))
    assert res.history.shape == (4, 11)
    np.testing.assert_allclose(res.history[0], 5.0)
    np.testing.assert_allclose(res.theta, ref, atol=1e-8 if noise == 0 else 1e-3)


def test_psem_recovers_a_mild_seabed() -> None:
    rec, theta, _ = _mild_survey(141, 50)
    res = psem(BASIS, rec, (3.2, 2.8), 0.001, (MILD_LOW, MILD_HIGH), 0.01, 300, 50, 8,
               np.random.default_rng(142))
    assert np.all((res.history >= MILD_LOW) & (res.history <= MILD_HIGH))
    err = np.sum((res.theta - theta) ** 2)
    assert err < 0.05, err
    assert err < 0.1 * np.sum((res.history[0] - theta) ** 2)
    assert res.log_likelihoods[-1] > res.log_likelihoods[0]


# ------------------------------------------------------------------ PGAS
def test_pgas_recovers_a_mild_seabed_and_samples_stay_in_the_box() -> None:
    rec, theta, x = _mild_survey(151, 40)
    res = pgas(BASIS, rec, (3.2, 2.8), 0.001, UniformPrior(MILD_LOW, MILD_HIGH), 0.01, 100, 150,
               50, np.random.default_rng(152))
    assert res.samples.shape == (150, 11)
    assert np.all((res.samples >= MILD_LOW) & (res.samples <= MILD_HIGH))
    np.testing.assert_allclose(res.theta, res.samples[50:].mean(axis=0))
    err = np.sum((res.theta - theta) ** 2)
    assert err < 0.05, err
    assert np.max(np.abs(res.states_mean - x)) < 0.4
    assert res.update_rate[-1] > 0.3             # ancestor sampling keeps the chain moving


def test_pgas_on_a_thesis_design_record_with_tiny_process_noise() -> None:
    """Thesis box [2, 8]¹¹ and seabed; σw² = 1e-6 so that 200 particles can follow the sharp
    likelihood (the thesis's σw² needs thousands). θ⁽⁰⁾ is a prior draw, as in Algorithm 3."""
    design = ThesisDesign(n_steps=30, sigma_w2=1e-6, input_kind='uniform', seed=2)
    rec, theta = design.record(0, 0), design.theta(0)
    res = pgas(design.basis, rec, design.x0_mean, design.step_cov, design.prior,
               design.process_noise_density, 200, 80, 30, np.random.default_rng(2))
    assert np.all((res.samples >= 2.0) & (res.samples <= 8.0))
    assert np.all((res.theta_init >= 2.0) & (res.theta_init <= 8.0))
    err = np.sum((res.theta - theta) ** 2)
    assert err < 0.05, err


# ------------------------------------------------------------------ validation
def test_arguments_are_validated_with_named_errors() -> None:
    rec, _, _ = known_state_survey(10, 181)
    rng = np.random.default_rng(0)
    th = np.full(11, 5.0)
    q = 0.01
    cases = [
        ('n_particles', lambda: bootstrap_particle_filter(BASIS, rec, th, (0, 0), q, q, 0, rng)),
        ('theta', lambda: bootstrap_particle_filter(BASIS, rec, th[:5], (0, 0), q, q, 10, rng)),
        ('x0_mean', lambda: bootstrap_particle_filter(BASIS, rec, th, (0, 0, 0), q, q, 10, rng)),
        ('record', lambda: bootstrap_particle_filter(BASIS, 'rec', th, (0, 0), q, q, 10, rng)),
        ('rng', lambda: bootstrap_particle_filter(BASIS, rec, th, (0, 0), q, q, 10, 3)),
        ('resample_threshold',
         lambda: bootstrap_particle_filter(BASIS, rec, th, (0, 0), q, q, 10, rng, resample_threshold=2)),
        ('measurement_fn', lambda: bootstrap_particle_filter(None, rec, None, (0, 0), q, q, 10, rng,
                                                             measurement_fn=lambda x: x)),
        ('n_trajectories', lambda: ffbsi(bootstrap_particle_filter(BASIS, rec, th, (0, 0), q, q, 10, rng),
                                         rec, q, 0, rng)),
        ('upper', lambda: psem(BASIS, rec, (0, 0), q, (8, 2), q, 10, 5, 1, rng)),
        ('theta_prior_bounds', lambda: psem(BASIS, rec, (0, 0), q, 5.0, q, 10, 5, 1, rng)),
        ('n_smooth', lambda: psem(BASIS, rec, (0, 0), q, (2, 8), q, 10, 0, 1, rng)),
        ('theta_init', lambda: psem(BASIS, rec, (0, 0), q, (2, 8), q, 10, 5, 1, rng, np.full(11, 9.0))),
        ('burn_in', lambda: pgas(BASIS, rec, (0, 0), q, (2, 8), q, 10, 5, 5, rng)),
        ('reference', lambda: conditional_pf_ancestor_sampling(BASIS, rec, th, np.zeros((3, 2)), (0, 0),
                                                               q, q, 10, rng)),
        ('theta', lambda: truncated_gaussian_gibbs(np.full(2, 9.0), np.eye(2), np.zeros(2), 0, 1, rng)),
    ]
    for name, call in cases:
        with pytest.raises(ValidationError, match=name):
            call()
