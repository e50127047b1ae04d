"""Rao-Blackwellized particle filter (wiener_mapping.filters.rbpf): exactness where the posterior is known."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.linalg import cho_factor, cho_solve

from wiener_mapping.errors import ValidationError
from wiener_mapping.filters import FilterPrior
from wiener_mapping.filters.rbpf import (POSITION_COV_FLOOR, PROPOSALS, RaoBlackwellizedFilter,
                                         RbpfState)
from wiener_mapping.models import FourierBasis, UniformPrior
from wiener_mapping_sim.survey import multisine_input

BASIS = FourierBasis.preset('thesis')
#: docs/model.md §7's example box for the thesis frequencies: 40 m mean depth, metre-scale relief.
MILD = UniformPrior.from_bounds([35.0] + [0.2] * 10, [45.0] + [0.8] * 10, 11)


def _survey(n_steps: int, sigma_w2: float, seed: int,
            prior: UniformPrior = MILD) -> tuple[np.ndarray, ...]:
    """Thesis-style record (multisine input, Δt = 0.1 s, σv² = 0.01): θ, x̄, displacements, dts, ȳ."""
    rng = np.random.default_rng(seed)
    theta = prior.sample(rng)
    u = multisine_input(n_steps, 0.1)
    x = np.empty((n_steps + 1, 2))
    x[0] = np.array([3.2, 2.8]) + math.sqrt(sigma_w2) * rng.standard_normal(2)
    x[1:] = x[0] + np.cumsum(0.1 * u + math.sqrt(sigma_w2) * rng.standard_normal((n_steps, 2)), axis=0)
    y = BASIS.depth(theta, x) + 0.1 * rng.standard_normal(n_steps + 1)
    disp = np.vstack([np.zeros(2), 0.1 * u])
    dts = np.full(n_steps + 1, 0.1)
    dts[0] = 0.0
    return theta, x, disp, dts, y


def _filter(sigma_w2: float = 0.01, prior: UniformPrior = MILD, seed: int = 0,
            **kw: object) -> tuple[RaoBlackwellizedFilter, RbpfState]:
    """A filter on the survey's model and its initial state (x₀ ~ N([3.2, 2.8], σw² I))."""
    f = RaoBlackwellizedFilter(BASIS, sigma_w2 / 0.1 * np.eye(2), 0.01, **kw)  # type: ignore[arg-type]
    return f, f.initial(FilterPrior(prior.mean, prior.cov, [3.2, 2.8], sigma_w2 * np.eye(2)),
                        rng=seed)


def _step(f: RaoBlackwellizedFilter, state: RbpfState, d: object, dt: float,
          y: float) -> tuple[RbpfState, object]:
    return f.update(f.predict(state, d, dt), y)


def _run(f: RaoBlackwellizedFilter, state: RbpfState, disp: np.ndarray, dts: np.ndarray,
         y: np.ndarray, steps: range) -> RbpfState:
    for t in steps:
        state, _ = _step(f, state, disp[t], dts[t], y[t])
    return state


def _arrays(state: RbpfState) -> list[np.ndarray]:
    return [state.positions, state.theta, state.theta_cov, state.weights, state.pending]


# ------------------------------------------------------------------------------ exactness
@pytest.mark.parametrize('proposal', PROPOSALS)
def test_known_state_reduces_to_bayesian_linear_regression(proposal: str) -> None:
    # x0_cov = 0 and Q = 0: every particle holds the true path, so each per-particle Kalman
    # filter is Bayesian linear regression on φ(x̄) and the weights stay uniform.
    _, x, _, _, y = _survey(150, 0.01, seed=4)
    steps = np.diff(x, axis=0, prepend=x[:1])         # the true displacements
    f = RaoBlackwellizedFilter(BASIS, 0.0, 0.01, particles=16, outlier_probability=0.0,
                               proposal=proposal)
    state = f.initial(FilterPrior(MILD.mean, MILD.cov, x[0], np.zeros((2, 2))))
    for t in range(len(y)):
        state, _ = _step(f, state, steps[t], 0.1, y[t])
    g = f.summary(state)
    phi = BASIS.features(x)
    prec0 = np.linalg.inv(MILD.cov)
    chol = cho_factor(prec0 + phi.T @ phi / 0.01)
    mean = cho_solve(chol, prec0 @ MILD.mean + phi.T @ y / 0.01)
    cov = cho_solve(chol, np.eye(11))
    np.testing.assert_allclose(g.theta, mean, rtol=0, atol=1e-8)
    np.testing.assert_allclose(g.theta_cov, cov, rtol=0, atol=1e-8)
    np.testing.assert_allclose(state.theta, np.broadcast_to(mean, (16, 11)), rtol=0, atol=1e-8)
    np.testing.assert_allclose(g.position, x[-1], rtol=0, atol=1e-9)
    # a collapsed cloud still reports a positive-definite position covariance (the floor)
    np.testing.assert_allclose(g.position_cov, POSITION_COV_FLOOR * np.eye(2), rtol=1e-6, atol=0)
    np.testing.assert_allclose(g.cross_cov, 0.0, rtol=0, atol=1e-20)
    assert state.effective_sample_size == pytest.approx(16.0, rel=1e-12)
    assert state.resamples == 0


def _grid_posterior(theta: np.ndarray, m0: np.ndarray, p0: float, q: float, sv2: float,
                    disps: np.ndarray, dts: np.ndarray, ys: np.ndarray) -> tuple[np.ndarray, ...]:
    """Bayes filter for x on a fine grid (θ known): exact up to the discretization.

    The transition ``N(x + d, q·dt·I)`` is separable, so a prediction is ``Kx p Kyᵀ`` with 1-D
    Gaussian kernels. Returns the posterior mean and variance per axis and its 4th central moment.
    """
    h = 0.01
    g = np.arange(-1.7, 1.7 + h / 2, h)
    centre = m0 + 0.5 * disps.sum(axis=0)
    gx, gy = centre[0] + g, centre[1] + g
    xx, yy = np.meshgrid(gx, gy, indexing='ij')
    p = np.exp(-0.5 * ((xx - m0[0]) ** 2 + (yy - m0[1]) ** 2) / p0)
    depth = BASIS.depth(theta, np.stack([xx, yy], axis=-1))
    for d, dt, y in zip(disps, dts, ys):
        if dt > 0:
            kx = np.exp(-0.5 * (gx[:, None] - gx[None, :] - d[0]) ** 2 / (q * dt))
            ky = np.exp(-0.5 * (gy[:, None] - gy[None, :] - d[1]) ** 2 / (q * dt))
            p = kx @ p @ ky.T
        p = p * np.exp(-0.5 * (y - depth) ** 2 / sv2)
        p /= p.sum()
    edge = p[0].sum() + p[-1].sum() + p[:, 0].sum() + p[:, -1].sum()
    assert edge < 1e-9, 'grid too small for the posterior'
    mean = np.array([(p * xx).sum(), (p * yy).sum()])
    dev = (xx - mean[0], yy - mean[1])
    var = np.array([(p * dev[0] ** 2).sum(), (p * dev[1] ** 2).sum()])
    m4 = np.array([(p * dev[0] ** 4).sum(), (p * dev[1] ** 4).sum()])
    return mean, var, m4


@pytest.mark.parametrize('proposal', PROPOSALS)
def test_known_theta_position_posterior_matches_grid_bayes_filter(proposal: str) -> None:
    rng = np.random.default_rng(3)
    theta = np.concatenate([[40.0], rng.uniform(0.2, 0.8, 10)])
    sv2, q, p0 = 0.25, 0.01, 0.04
    m0 = np.array([1.3, 0.7])
    disps = np.array([[0.0, 0.0], [0.3, 0.1], [-0.2, 0.25], [0.15, -0.3]])
    dts = np.array([0.0, 1.0, 1.0, 1.0])
    x = m0 + math.sqrt(p0) * rng.standard_normal(2)
    ys = []
    for d, dt in zip(disps, dts):
        x = x + d + math.sqrt(q * dt) * rng.standard_normal(2)
        ys.append(BASIS.depth(theta, x) + math.sqrt(sv2) * rng.standard_normal())
    mean, var, m4 = _grid_posterior(theta, m0, p0, q, sv2, disps, dts, np.array(ys))
    # θ known (Σθ tiny), no resampling: self-normalized importance sampling on the path space,
    # whose Monte Carlo standard error is ≈ std/√ESS (Kong's approximation)
    f = RaoBlackwellizedFilter(BASIS, q, sv2, particles=20000, resample_threshold=0.0,
                               outlier_probability=0.0, proposal=proposal, seed=11)
    state = f.initial(FilterPrior(theta, 1e-12 * np.eye(11), m0, p0))
    for d, dt, y in zip(disps, dts, ys):
        state, _ = _step(f, state, d, dt, y)
    g = f.summary(state)
    ess = state.effective_sample_size
    assert ess > 2000, f'weights degenerated (ESS {ess:.0f})'
    np.testing.assert_array_less(np.abs(g.position - mean), 4.5 * np.sqrt(var / ess))
    # variance: standard error of a weighted second moment ≈ √((μ4 − σ⁴)/ESS)
    np.testing.assert_array_less(np.abs(np.diag(g.position_cov) - var), 4.5 * np.sqrt((m4 - var ** 2) / ess))
    np.testing.assert_allclose(g.theta, theta, rtol=0, atol=1e-6)


# ------------------------------------------------------------------------------- outliers
def test_contaminated_update_matches_the_two_component_posterior_moments() -> None:
    # Known position: the exact θ posterior is ρ·Kalman posterior + (1−ρ)·prior; the filter keeps
    # its mean and covariance (moment matching). A 4σ innovation gives ρ of about one half.
    x0, m, cov, sv2, eps, span = np.array([0.7, -1.2]), np.full(11, 5.0), 0.05 * np.eye(11), 0.01, 0.01, 100.0
    phi = BASIS.features(x0)
    s = phi @ cov @ phi + sv2
    y = phi @ m + 4.0 * math.sqrt(s)
    f = RaoBlackwellizedFilter(BASIS, 0.0, sv2, particles=3, outlier_probability=eps,
                               outlier_span=span)
    state, info = f.update(f.initial(FilterPrior(m, cov, x0, 0.0)), y)
    g = f.summary(state)
    assert (info.innovation, info.innovation_var) == (pytest.approx(4.0 * math.sqrt(s)), pytest.approx(s))
    inlier = (1 - eps) * math.exp(-8.0) / math.sqrt(2 * math.pi * s)
    rho = inlier / (inlier + eps / span)
    assert 0.2 < rho < 0.8
    k = cov @ phi / s
    mean_k, cov_k = m + k * (y - phi @ m), cov - s * np.outer(k, k)
    mean = rho * mean_k + (1 - rho) * m
    d = mean_k - m
    expected = rho * cov_k + (1 - rho) * cov + rho * (1 - rho) * np.outer(d, d)
    np.testing.assert_allclose(g.theta, mean, rtol=0, atol=1e-12)
    np.testing.assert_allclose(g.theta_cov, expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize('proposal', PROPOSALS)
def test_gross_outlier_barely_moves_the_contaminated_filter(proposal: str) -> None:
    theta, x, disp, dts, y = _survey(60, 0.001, seed=5)
    moves = {}
    for eps in (0.01, 0.0):
        f, state = _filter(0.001, seed=3, outlier_probability=eps, proposal=proposal)
        state = f.predict(_run(f, state, disp, dts, y, range(60)), disp[60], dts[60])
        before = f.summary(state)
        state, info = f.update(state, y[60] + 50.0)
        after = f.summary(state)
        assert info.accepted
        assert info.normalized > 20.0
        assert all(np.isfinite(a).all() for a in _arrays(state))
        assert np.isfinite(after.theta_cov).all() and np.isfinite(after.position_cov).all()
        moves[eps] = (np.linalg.norm(after.theta - before.theta),
                      np.linalg.norm(after.position - before.position))
    (dth_robust, dpos_robust), (dth_plain, dpos_plain) = moves[0.01], moves[0.0]
    assert dth_plain > 1.0 and dpos_plain > 0.05          # the plain filter is dragged ...
    assert dth_robust < 1e-6 * dth_plain                  # ... the contaminated one is not
    assert dpos_robust < 0.1 * dpos_plain


@pytest.mark.parametrize('proposal', PROPOSALS)
def test_gate_rejects_without_changing_anything(proposal: str) -> None:
    _, _, disp, dts, y = _survey(20, 0.01, seed=1)
    f, state = _filter(seed=2, gate=4.0, proposal=proposal)
    for t in range(20):
        state, info = _step(f, state, disp[t], dts[t], y[t])
        assert info.accepted
    state = f.predict(state, disp[1], 0.1)
    after, info = f.update(state, y[19] + 30.0)
    assert not info.accepted and abs(info.normalized) > 4.0
    assert after is state                    # the random stream included: nothing was drawn


# ---------------------------------------------------------------------------- resampling
def test_systematic_resampling_copies_each_particle_floor_or_ceil_of_n_w() -> None:
    _, _, disp, dts, y = _survey(30, 0.01, seed=2)
    n = 500
    f, state = _filter(seed=4, particles=n, resample_threshold=0.0)
    state = _run(f, state, disp, dts, y, range(30))
    w = state.weights
    assert state.effective_sample_size < 0.9 * n          # the weights are far from uniform
    new, idx = f.resample(state)
    counts = np.bincount(idx, minlength=n)
    nw = n * w
    assert np.all(counts >= np.floor(nw - 1e-9)) and np.all(counts <= np.ceil(nw + 1e-9))
    assert np.all(np.diff(idx) >= 0)
    np.testing.assert_array_equal(new.positions, state.positions[idx])
    np.testing.assert_array_equal(new.theta, state.theta[idx])
    np.testing.assert_array_equal(new.theta_cov, state.theta_cov[idx])
    np.testing.assert_array_equal(new.weights, np.full(n, 1.0 / n))
    assert new.resamples == 1 and state.resamples == 0


def test_resampling_is_triggered_by_the_effective_sample_size() -> None:
    _, _, disp, dts, y = _survey(40, 0.01, seed=2)
    f, state = _filter(seed=4, particles=100, resample_threshold=0.5)
    for t in range(40):
        before = int(state.resamples)
        state, _ = _step(f, state, disp[t], dts[t], y[t])
        if state.resamples > before:
            assert state.effective_sample_size == pytest.approx(100.0)
        else:
            assert state.effective_sample_size >= 50.0
    assert state.resamples > 0


# ------------------------------------------------------------------------ reproducibility
@pytest.mark.parametrize('proposal', PROPOSALS)
def test_a_state_with_pending_noise_replays_bit_exactly(proposal: str) -> None:
    _, _, disp, dts, y = _survey(120, 0.01, seed=7)

    def run(state: RbpfState) -> list[np.ndarray]:
        out = []
        for t in range(60, 120):
            state, info = _step(f, state, disp[t], dts[t], y[t])
            g = f.summary(state)
            out += [g.theta, g.position, g.theta_cov, np.array([info.innovation, info.innovation_var])]
        return out + _arrays(state) + [np.array(state.resamples)]

    f, state = _filter(seed=5, proposal=proposal)
    state = _run(f, state, disp, dts, y, range(59))
    state = f.predict(state, disp[59], dts[59], 0.02)     # a state with pending process noise
    first, second = run(state), run(state)
    for a, b in zip(first, second):
        np.testing.assert_array_equal(a, b)


def test_same_seed_identical_different_seed_different() -> None:
    _, _, disp, dts, y = _survey(50, 0.01, seed=8)
    runs = []
    for seed in (3, 3, 4):
        f, state = _filter(seed=seed)
        runs.append(_arrays(_run(f, state, disp, dts, y, range(50))))
    f, state = _filter(seed=0)
    g = np.random.default_rng(3)                        # a Generator seeds the same stream
    state = f.initial(FilterPrior(MILD.mean, MILD.cov, [3.2, 2.8], 0.01 * np.eye(2)), rng=g)
    runs.append(_arrays(_run(f, state, disp, dts, y, range(50))))
    for a, b, c in zip(runs[0], runs[1], runs[3]):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, c)
    assert not np.array_equal(runs[0][0], runs[2][0])
    assert not np.array_equal(runs[0][1], runs[2][1])


# ----------------------------------------------------------------------------- moments
def test_predict_moves_the_moments_exactly() -> None:
    f, state = _filter(seed=1)
    before = f.summary(state)
    state = f.predict(state, [0.5, -0.25], 0.3)
    g = f.summary(state)
    np.testing.assert_allclose(g.position, before.position + [0.5, -0.25], rtol=0, atol=1e-12)
    np.testing.assert_allclose(g.position_cov, before.position_cov + 0.1 * 0.3 * np.eye(2),
                               rtol=0, atol=1e-15)
    state = f.predict(state, [0.0, 0.0], 0.0, 0.04)
    np.testing.assert_allclose(f.summary(state).position_cov,
                               before.position_cov + (0.03 + 0.04) * np.eye(2), rtol=0, atol=1e-15)


# --------------------------------------------------------------------------- long runs
def _check_covariances(f: RaoBlackwellizedFilter, state: RbpfState, t: int) -> None:
    g = f.summary(state)
    for name, cov in (('theta_cov', g.theta_cov), ('position_cov', g.position_cov)):
        np.testing.assert_array_equal(cov, cov.T, err_msg=f'{name} asymmetric at step {t}')
        assert np.linalg.eigvalsh(cov).min() > 0, f'{name} indefinite at step {t}'


def test_long_run_stays_symmetric_positive_definite_and_learns_theta() -> None:
    theta, x, disp, dts, y = _survey(3000, 0.01, seed=1)
    f, state = _filter(0.01, seed=1)
    err0 = float(((f.summary(state).theta - theta) ** 2).sum())
    for t in range(len(y)):
        state, _ = _step(f, state, disp[t], dts[t], y[t])
        if t % 100 == 0:
            _check_covariances(f, state, t)
    sig = state.theta_cov
    np.testing.assert_array_equal(sig, np.swapaxes(sig, 1, 2))
    assert np.linalg.eigvalsh(sig).min() > 0, 'a particle covariance lost positive definiteness'
    g = f.summary(state)
    err = float(((g.theta - theta) ** 2).sum())
    assert err < 0.2 * err0, f'θ error {err0:.3g} → {err:.3g}'
    assert np.linalg.norm(g.position - x[-1]) < 1.0


def test_thesis_relief_run_stays_finite_symmetric_positive_definite() -> None:
    # The thesis's steep seabed (θ ∈ [2, 8]¹¹, docs/model.md §1) with σw² = 0.01: the hardest case for the
    # covariance downdates (s/σv² up to ~10⁴); θ is not asserted to converge here (module docs).
    thesis = UniformPrior.from_bounds(2.0, 8.0, 11)
    _, _, disp, dts, y = _survey(1500, 0.01, seed=0, prior=thesis)
    f, state = _filter(0.01, prior=thesis, seed=2)
    for t in range(len(y)):
        state, _ = _step(f, state, disp[t], dts[t], y[t])
        if t % 100 == 0:
            _check_covariances(f, state, t)
    assert np.linalg.eigvalsh(state.theta_cov).min() > 0


# ------------------------------------------------------------------------------ arguments
@pytest.mark.parametrize(('args', 'name'), [
    (('thesis', 0.1, 0.01), 'model'),
    ((BASIS, [[1.0, 2.0], [2.0, 1.0]], 0.01), 'process_noise'),
    ((BASIS, 0.1, 0.0), 'measurement_variance'),
])
def test_invalid_constructor_arguments_name_the_argument(args: tuple, name: str) -> None:
    with pytest.raises(ValidationError, match=name):
        RaoBlackwellizedFilter(*args)


@pytest.mark.parametrize(('kwargs', 'name'), [
    ({'particles': 0}, 'particles'),
    ({'particles': 2.5}, 'particles'),
    ({'resample_threshold': 1.5}, 'resample_threshold'),
    ({'outlier_probability': 1.0}, 'outlier_probability'),
    ({'outlier_probability': -0.1}, 'outlier_probability'),
    ({'outlier_span': 0.0}, 'outlier_span'),
    ({'seed': -1}, 'seed'),
    ({'seed': 1.5}, 'seed'),
    ({'seed': True}, 'seed'),
    ({'gate': 0.0}, 'gate'),
    ({'proposal': 'optimal'}, 'proposal'),
])
def test_invalid_keyword_arguments_name_the_argument(kwargs: dict[str, object], name: str) -> None:
    with pytest.raises(ValidationError, match=name):
        RaoBlackwellizedFilter(BASIS, 0.1, 0.01, **kwargs)  # type: ignore[arg-type]


@pytest.mark.parametrize(('rng', 'shape'), [(-1, ()), ('abc', ()), ([1, 2], (3,)),
                                            (np.random.default_rng(0), (2,)), ([True, 1], (2,))])
def test_invalid_random_streams_are_named(rng: object, shape: tuple[int, ...]) -> None:
    f = RaoBlackwellizedFilter(BASIS, 0.1, 0.01, particles=8)
    with pytest.raises(ValidationError, match='rng'):
        f.initial(FilterPrior(MILD.mean, MILD.cov, [0.0, 0.0], 0.01), shape, rng=rng)
