"""The survey-scale refinement (docs/refinement.md): its linear algebra against dense
references, its behaviour on simulated surveys, cancellation, and bad input."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import wiener_mapping.batch.smoother as sm
from wiener_mapping.batch.smoother import (RefineCancelled, block_tridiagonal_marginals,
                                           refine_survey)
from wiener_mapping.errors import ValidationError
from wiener_mapping.metrics import wrap_to_lattice
from wiener_mapping.models import FourierBasis
from wiener_mapping.record import Record
from wiener_mapping.stream.mapper import OnlineMapper

from helpers import feed, synthetic_survey

BASIS = FourierBasis.preset('thesis')


def _dense(diag: np.ndarray, sub: np.ndarray) -> np.ndarray:
    n = diag.shape[0]
    a = np.zeros((2 * n, 2 * n))
    for t in range(n):
        a[2 * t:2 * t + 2, 2 * t:2 * t + 2] = diag[t]
    for t in range(n - 1):
        a[2 * t + 2:2 * t + 4, 2 * t:2 * t + 2] = sub[t]
        a[2 * t:2 * t + 2, 2 * t + 2:2 * t + 4] = sub[t].T
    return a


@pytest.mark.parametrize('n', [1, 2, 3, 4, 5, 17, 64])
def test_block_marginals_equal_the_dense_inverse(n: int) -> None:
    """Every length (the prefix scan's passes cover 1, 2, 4, …): the diagonal blocks of the
    inverse to rounding (the matrices are well conditioned)."""
    rng = np.random.default_rng(n)
    x = rng.normal(size=(n, 2, 2))
    diag = x @ np.swapaxes(x, 1, 2) + 4.0 * np.eye(2)
    sub = rng.normal(size=(n - 1, 2, 2))
    inv = np.linalg.inv(_dense(diag, sub))
    ref = np.array([inv[2 * t:2 * t + 2, 2 * t:2 * t + 2] for t in range(n)])
    np.testing.assert_allclose(block_tridiagonal_marginals(diag, sub), ref, rtol=0, atol=1e-13)


def _record_and_chain(n: int, seed: int) -> tuple[Record, sm._Chain, np.random.Generator]:
    rng = np.random.default_rng(seed)
    rec = Record.create(rng.normal(size=(n, 2)), rng.uniform(0.05, 0.5, n),
                        40.0 + rng.normal(size=n), rng.uniform(0.005, 0.02, n))
    chain = sm._Chain(rec, np.array([1.0, -2.0]), 0.3 * np.eye(2),
                      np.array([[0.02, 0.004], [0.004, 0.01]]))
    return rec, chain, rng


def test_state_step_is_the_dense_gaussian_posterior_of_the_linearized_model() -> None:
    rec, chain, rng = _record_and_chain(30, 1)
    n, k = len(rec), BASIS.size
    m = chain.dead_reckoning + 0.1 * rng.normal(size=(n, 2))
    P = np.tile(0.05 * np.eye(2), (n, 1, 1))
    theta = rng.uniform(0.2, 0.8, k)
    sig = 0.01 * np.eye(k)
    lin = sm._linearize(BASIS, m, P, theta, sig, rec.depths, rec.variances, None)
    mean, cov, _, _, _ = sm._state_step(chain, lin, theta, sig, m, P, rec.depths, rec.variances,
                                        True)
    # the same posterior from dense algebra: prior precision + Σ g gᵀ/Ω, information vector
    g = np.einsum('tkj,k->tj', lin.jac, theta)
    omega = (np.einsum('tk,kl,tl->t', lin.mean, sig, lin.mean)
             + np.maximum(lin.relief - np.einsum('ti,tij,tj->t', g, P, g), 0.0) + rec.variances)
    lam = _dense(chain.diag, chain.sub)
    eta = chain.eta.ravel().copy()
    for t in range(n):
        lam[2 * t:2 * t + 2, 2 * t:2 * t + 2] += np.outer(g[t], g[t]) / omega[t]
        eta[2 * t:2 * t + 2] += g[t] * (rec.depths[t] - lin.mean[t] @ theta + g[t] @ m[t]) / omega[t]
    inv = np.linalg.inv(lam)
    np.testing.assert_allclose(mean.ravel(), inv @ eta, rtol=0, atol=1e-9)
    ref = np.array([inv[2 * t:2 * t + 2, 2 * t:2 * t + 2] for t in range(n)])
    np.testing.assert_allclose(cov, ref, rtol=0, atol=1e-12)


def test_joint_covariances_are_the_dense_arrow_inverse() -> None:
    rec, chain, rng = _record_and_chain(25, 2)
    n, k = len(rec), BASIS.size
    m = chain.dead_reckoning
    P = np.tile(0.02 * np.eye(2), (n, 1, 1))
    theta = rng.uniform(0.2, 0.8, k)
    prior_info = np.eye(k) / 0.03
    lin = sm._linearize(BASIS, m, P, theta, 0.01 * np.eye(k), rec.depths, rec.variances, None)
    theta_cov, states_cov = sm._joint_covariances(chain, lin, theta, P, rec.variances,
                                                  prior_info)
    g = np.einsum('tkj,k->tj', lin.jac, theta)
    w = 1.0 / (np.maximum(lin.relief - np.einsum('ti,tij,tj->t', g, P, g), 0.0)
               + rec.variances)
    big = np.zeros((2 * n + k, 2 * n + k))
    big[:2 * n, :2 * n] = _dense(chain.diag, chain.sub)
    big[2 * n:, 2 * n:] = prior_info
    for t in range(n):
        v = np.concatenate([g[t], lin.mean[t]])
        idx = np.r_[2 * t, 2 * t + 1, 2 * n:2 * n + k]
        big[np.ix_(idx, idx)] += np.outer(v, v) * w[t]
    inv = np.linalg.inv(big)
    np.testing.assert_allclose(theta_cov, inv[2 * n:, 2 * n:], rtol=1e-9, atol=1e-14)
    ref = np.array([inv[2 * t:2 * t + 2, 2 * t:2 * t + 2] for t in range(n)])
    np.testing.assert_allclose(states_cov, ref, rtol=1e-9, atol=1e-14)


def _refine_from_mapper(n: int, seed: int, **kwargs: object):  # noqa: ANN202
    survey = synthetic_survey(n, seed=seed, refine_min_samples=10)
    mapper = OnlineMapper(survey.config)
    updates = feed(mapper, survey)
    job = mapper.begin_refine()
    task = job.task
    job.cancel()
    res = refine_survey(BASIS, task.record, task.x0_mean, task.x0_cov, task.theta_mean,
                        task.theta_cov, task.process_noise, initial_states=task.initial_states,
                        initial_states_cov=task.initial_states_cov,
                        initial_theta=task.initial_theta,
                        initial_theta_cov=task.initial_theta_cov, **kwargs)
    return survey, updates, task, res


def test_refined_path_beats_the_filtered_path_and_is_consistent() -> None:
    """400 pairs of a seeded survey: the smoothed path is closer to the truth than the online
    filter's (a smoother uses the future too), its NEES is near χ²₂'s mean of 2, and every
    output is finite and symmetric positive definite."""
    survey, updates, task, res = _refine_from_mapper(400, 3)
    assert res.converged and 1 <= res.iterations < 100
    truth = survey.positions
    online = np.array([u.position for u in updates])
    e_on = wrap_to_lattice(online - truth, BASIS)
    e_ref = wrap_to_lattice(res.states - truth, BASIS)
    rmse_on = np.sqrt(np.mean(np.sum(e_on ** 2, axis=1)))
    rmse_ref = np.sqrt(np.mean(np.sum(e_ref ** 2, axis=1)))
    assert rmse_ref < 0.9 * rmse_on, (rmse_ref, rmse_on)
    nees = np.einsum('ti,ti->t', e_ref, np.linalg.solve(res.states_cov, e_ref[:, :, None])[..., 0])
    # 400 correlated poses: the median of χ²₂ is 1.39; allow a wide band for the correlation
    assert 0.5 < float(np.median(nees)) < 5.0, np.median(nees)
    assert np.all(np.linalg.eigvalsh(res.states_cov) > 0)
    assert np.all(np.linalg.eigvalsh(res.theta_cov) > 0)
    np.testing.assert_array_equal(res.theta_cov, res.theta_cov.T)
    assert res.weights.shape == (400,) and np.all((res.weights > 0) & (res.weights <= 1))


def test_chunked_moments_equal_one_chunk(monkeypatch: pytest.MonkeyPatch) -> None:
    """The moments are formed a chunk of points at a time; the chunk size changes nothing."""
    _, _, _, whole = _refine_from_mapper(120, 4, max_iterations=5)
    monkeypatch.setattr(sm, '_CHUNK_ELEMENTS', 7 * BASIS.size ** 2)
    _, _, _, chunked = _refine_from_mapper(120, 4, max_iterations=5)
    np.testing.assert_allclose(chunked.theta, whole.theta, rtol=0, atol=1e-12)
    np.testing.assert_allclose(chunked.states, whole.states, rtol=0, atol=1e-12)


def test_a_huge_start_covariance_gives_finite_results_without_warnings() -> None:
    """No fix at the start (10⁸ m²) and dead reckoning as the first linearization."""
    survey = synthetic_survey(150, seed=5)
    mapper = OnlineMapper(survey.config)
    feed(mapper, survey)
    task = mapper.begin_refine().task
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        res = refine_survey(BASIS, task.record, task.x0_mean, 1e8 * np.eye(2),
                            task.theta_mean, task.theta_cov, task.process_noise)
    for a in (res.theta, res.theta_cov, res.states, res.states_cov):
        assert np.all(np.isfinite(a))
    assert np.all(np.linalg.eigvalsh(res.states_cov) > 0)


def test_should_stop_cancels_between_iterations() -> None:
    survey = synthetic_survey(60, seed=6)
    mapper = OnlineMapper(survey.config)
    feed(mapper, survey)
    task = mapper.begin_refine().task
    calls = []

    def stop() -> bool:
        calls.append(1)
        return len(calls) > 2

    with pytest.raises(RefineCancelled, match='cancelled at iteration 3'):
        refine_survey(BASIS, task.record, task.x0_mean, task.x0_cov, task.theta_mean,
                      task.theta_cov, task.process_noise, epsilon=1e-15, should_stop=stop)


@pytest.mark.parametrize(('kwargs', 'match'), [
    ({'epsilon': 0.0}, 'epsilon'), ({'max_iterations': 0}, 'max_iterations'),
    ({'initial_states': np.zeros((3, 2))}, r'initial_states: expected shape \(5, 2\)'),
    ({'initial_states_cov': np.zeros((5, 3, 3))}, 'initial_states_cov'),
    ({'theta_cov': np.ones((11, 11))}, 'theta_cov: covariance is not positive definite'),
    ({'saturation': -1.0}, 'saturation'),
    ({'acceleration': 'fast'}, 'acceleration: expected one of'),
    ({'moments': 'taylor'}, 'moments: expected one of'),
])
def test_bad_arguments_are_named(kwargs: dict, match: str) -> None:
    rec = Record.create(np.zeros((5, 2)), 0.1, np.full(5, 40.0), 0.01)
    args = {'x0_mean': [0.0, 0.0], 'x0_cov': 0.01, 'theta_mean': np.full(11, 0.5),
            'theta_cov': 0.01 * np.eye(11), 'process_noise': 0.01}
    args.update({k: v for k, v in kwargs.items() if k in args})
    rest = {k: v for k, v in kwargs.items() if k not in args}
    with pytest.raises(ValidationError, match=match):
        refine_survey(BASIS, rec, **args, **rest)


def test_the_coupled_step_has_the_alternations_fixed_point_and_gets_there_sooner() -> None:
    """docs/refinement.md §4: δ = 0 exactly at a fixed point of the plain alternation."""
    survey = synthetic_survey(150, seed=7)
    mapper = OnlineMapper(survey.config)
    feed(mapper, survey)
    task = mapper.begin_refine().task
    args = (BASIS, task.record, task.x0_mean, task.x0_cov, task.theta_mean, task.theta_cov,
            task.process_noise)
    kw = {'initial_states': task.initial_states, 'initial_states_cov': task.initial_states_cov,
          'initial_theta': task.initial_theta, 'initial_theta_cov': task.initial_theta_cov}
    tight = {'epsilon': 1e-9, 'max_iterations': 2000}
    coupled = refine_survey(*args, **kw, **tight)
    plain = refine_survey(*args, **kw, acceleration='anderson', **tight)
    assert coupled.converged and plain.converged
    np.testing.assert_allclose(coupled.theta, plain.theta, rtol=0, atol=1e-7)
    np.testing.assert_allclose(coupled.states, plain.states, rtol=0, atol=1e-7)
    fast = refine_survey(*args, **kw)
    slow = refine_survey(*args, **kw, acceleration='none', max_iterations=1000)
    assert fast.converged and fast.iterations < slow.iterations, (fast.iterations,
                                                                   slow.iterations)


def test_a_theta_at_its_fixed_point_still_smooths_the_path() -> None:
    """θ̂ known (a tiny prior at the truth) converges at once; the path returned is the state
    step's at that θ̂, not the online filter's path it started from."""
    survey, updates, task, _ = _refine_from_mapper(300, 5)
    theta = survey.theta
    res = refine_survey(BASIS, task.record, task.x0_mean, task.x0_cov, theta,
                        1e-12 * np.eye(BASIS.size), task.process_noise,
                        initial_states=task.initial_states,
                        initial_states_cov=task.initial_states_cov, initial_theta=theta)
    assert res.converged and res.iterations == 1
    assert not np.allclose(res.states, task.initial_states)
    truth = survey.positions
    e_on = wrap_to_lattice(task.initial_states - truth, BASIS)
    e_ref = wrap_to_lattice(res.states - truth, BASIS)
    assert np.sqrt(np.mean(np.sum(e_ref ** 2, axis=1))) < np.sqrt(np.mean(np.sum(e_on ** 2,
                                                                                  axis=1)))


def test_point_moments_are_the_dbs_to_first_order_in_the_position_covariance() -> None:
    """``moments='point'`` (docs/refinement.md §6): features and gradient at the mean and
    ``Σφ ≈ C P Cᵀ``. Against the exact moments, the means differ by the first-order factor
    ``e^{−ωᵀPω/2} − 1`` (quadrupling P quadruples the difference), while ``Σφ`` and the
    relief ``tr(Σφ(Σθ + θ̂θ̂ᵀ))``, themselves first order in P, are exact to first order:
    their difference is second order (quadrupling P multiplies it by 16)."""
    rng = np.random.default_rng(11)
    n, k = 40, BASIS.size
    m = rng.uniform(0.0, 10.0, (n, 2))
    a = rng.normal(size=(n, 2, 2))
    shape = (a @ np.swapaxes(a, 1, 2) + np.eye(2)) / 3.0
    theta = np.concatenate([[40.0], rng.normal(0.3, 0.1, k - 1)])
    sig = 1e-3 * np.eye(k)
    y = 40.0 + rng.normal(size=n)
    r = np.full(n, 0.01)

    def differences(scale: float) -> np.ndarray:
        P = scale * shape
        exact = sm._linearize(BASIS, m, P, theta, sig, y, r, None, 'dbs')
        point = sm._linearize(BASIS, m, P, theta, sig, y, r, None, 'point')
        return np.array([np.abs(point.mean - exact.mean).max(),
                         np.abs(point.jac - exact.jac).max(),
                         np.abs(point.relief - exact.relief).max(),
                         np.abs(point.gram - exact.gram).max()])

    # ωᵀPω ≤ 4.4·10⁻³ at the larger scale (ω ≤ 2.1 rad/m): the next orders are below 1 %
    small, large = differences(2.5e-4), differences(1e-3)
    np.testing.assert_allclose(large[:2] / small[:2], 4.0, rtol=0.02)
    np.testing.assert_allclose(large[2:] / small[2:], 16.0, rtol=0.03)


def test_auto_moments_take_the_point_moments_above_64_terms() -> None:
    """A 9 × 9 cosine grid (more than POINT_MOMENTS_MIN_TERMS terms): ``'auto'`` is
    ``'point'``, for the thesis preset it is ``'dbs'``."""
    survey = synthetic_survey(80, seed=8)
    mapper = OnlineMapper(survey.config)
    feed(mapper, survey)
    task = mapper.begin_refine().task
    grid = FourierBasis.grid(9, 9, 10.0, 6.0)
    assert grid.size > sm.POINT_MOMENTS_MIN_TERMS >= BASIS.size
    for model in (grid, BASIS):
        k = model.size
        args = (model, task.record, task.x0_mean, task.x0_cov, np.full(k, 0.1),
                0.01 * np.eye(k), task.process_noise)
        opts = {'initial_states': task.initial_states,
                'initial_states_cov': task.initial_states_cov, 'max_iterations': 3}
        auto = refine_survey(*args, **opts)
        same = refine_survey(*args, moments='point' if k > 64 else 'dbs', **opts)
        other = refine_survey(*args, moments='dbs' if k > 64 else 'point', **opts)
        np.testing.assert_array_equal(auto.theta, same.theta)
        assert not np.array_equal(auto.theta, other.theta)
