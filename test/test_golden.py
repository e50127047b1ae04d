"""Golden trajectories and independent checks of the state updates (docs/model.md §3, §4).

The golden files (``test/data/golden``, written by ``make_golden.py`` there) hold the outputs of
the point filter, the joint filter and the dual estimator's iterates on small seeded records, to
full precision. Rerunning the estimators must reproduce them to 1e-9: a change of the arithmetic
the algorithms define (e.g. the point filter's ``c`` from the post-update θ̂, or the dual
estimator's parameter step from the iterated instead of the prior θ moments) fails here even
when its effect on accuracy is small. The Monte Carlo checks below test the same updates
against their definition (affine MMSE from sampled joint moments), independently of the goldens.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from wiener_mapping.batch.dual_estimator import dual_estimate
from wiener_mapping.filters import FilterPrior, OnlineFilter, make_filter
from wiener_mapping.models import FourierBasis
from wiener_mapping.record import Record

GOLDEN = Path(__file__).resolve().parent / 'data' / 'golden'
BASIS = FourierBasis.preset('thesis')
RECORDS = ('thesis', 'irregular')
FIELDS = ('theta', 'theta_cov', 'position', 'position_cov', 'innovation', 'innovation_var')


def _load(name: str, prefix: str) -> dict[str, np.ndarray]:
    with np.load(GOLDEN / f'{name}.npz') as data:
        return {k[len(prefix):]: data[k] for k in data.files if k.startswith(prefix)}


def _make(name: str, rec: dict[str, np.ndarray]) -> tuple[OnlineFilter, FilterPrior]:
    """The golden's filter (``point_filter``: the thesis filter; ``joint_filter``: the joint
    filter with 4σ gate and 2σ saturation) and its prior."""
    var = float(np.median(rec['variances']))
    if name == 'point_filter':
        filt = make_filter('thesis', BASIS, rec['process_noise'], var)
    else:
        filt = make_filter('joint', BASIS, rec['process_noise'], var, gate=4.0, saturation=2.0)
    return filt, FilterPrior(rec['theta_mean'], rec['theta_cov'], rec['x0_mean'], rec['x0_cov'])


@pytest.mark.parametrize('name', ['point_filter', 'joint_filter'])
@pytest.mark.parametrize('record', RECORDS)
def test_filter_reproduces_its_golden_trajectory(name: str, record: str) -> None:
    rec = _load(name, f'{record}/')
    gold = _load(name, f'{record}/out/')
    f, prior = _make(name, rec)
    state = f.initial(prior)
    for t in range(rec['depths'].shape[0]):
        state = f.predict(state, rec['displacements'][t], rec['dts'][t])
        state, info = f.update(state, rec['depths'][t], rec['variances'][t])
        g = f.summary(state)
        got = {'theta': g.theta, 'theta_cov': g.theta_cov, 'position': g.position,
               'position_cov': g.position_cov, 'innovation': info.innovation,
               'innovation_var': info.innovation_var}
        for key in FIELDS:
            np.testing.assert_allclose(got[key], gold[key][t], rtol=1e-9, atol=1e-12,
                                       err_msg=f'{name} {record}: {key} at step {t}')


@pytest.mark.parametrize('name', ['point_filter', 'joint_filter'])
@pytest.mark.parametrize('record', RECORDS)
def test_batched_filter_reproduces_the_golden_trajectory(name: str, record: str) -> None:
    """The same record as three runs of a batch (per-run priors and depths)."""
    rec = _load(name, f'{record}/')
    gold = _load(name, f'{record}/out/')
    f, _ = _make(name, rec)
    prior = FilterPrior(np.tile(rec['theta_mean'], (3, 1)), rec['theta_cov'],
                        np.tile(rec['x0_mean'], (3, 1)), rec['x0_cov'])
    state = f.initial(prior, (3,))
    for t in range(rec['depths'].shape[0]):
        state = f.predict(state, np.tile(rec['displacements'][t], (3, 1)), rec['dts'][t])
        state, info = f.update(state, np.full(3, rec['depths'][t]), rec['variances'][t])
        g = f.summary(state)
        for key, got in (('theta', g.theta), ('theta_cov', g.theta_cov), ('position', g.position),
                         ('position_cov', g.position_cov), ('innovation', info.innovation),
                         ('innovation_var', info.innovation_var)):
            for run in range(3):
                np.testing.assert_allclose(got[run], gold[key][t], rtol=1e-9, atol=1e-12,
                                           err_msg=f'{name} {record}: {key} at step {t}')


def test_dual_estimator_reproduces_its_golden_iterates() -> None:
    rec = _load('dual_estimator', 'record/')
    gold = _load('dual_estimator', 'iterates/')
    record = Record.create(rec['displacements'], rec['dts'], rec['depths'], rec['variances'])
    for k in range(1, gold['theta'].shape[0] + 1):
        res = dual_estimate(BASIS, record, rec['x0_mean'], rec['x0_cov'], rec['theta_mean'],
                            rec['theta_cov'], rec['process_noise'], epsilon=1e-6,
                            max_iterations=k)
        for key, got in (('theta', res.theta), ('theta_cov', res.theta_cov),
                         ('states', res.states)):
            np.testing.assert_allclose(got, gold[key][k - 1], rtol=1e-9, atol=1e-12,
                                       err_msg=f'dual estimator iterate {k}: {key}')


def _mc_affine_update(x: np.ndarray, y: np.ndarray, y_obs: np.ndarray, m0: np.ndarray,
                      batches: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """Affine MMSE ``m0 + Cov(x, y) Cov(y)⁻¹ (y_obs − E y)`` from samples, and its standard error.

    ``x`` (S, dx) and ``y`` (S, dy) are joint samples; the estimate is formed on ``batches``
    disjoint sub-samples, whose spread gives the Monte Carlo standard error of the full-sample
    estimate (``std / √batches``).
    """
    def estimate(xs: np.ndarray, ys: np.ndarray) -> np.ndarray:
        xc = xs - xs.mean(axis=0)
        yc = ys - ys.mean(axis=0)
        cxy = xc.T @ yc / (xs.shape[0] - 1)
        cyy = yc.T @ yc / (xs.shape[0] - 1)
        return m0 + cxy @ np.linalg.solve(cyy, y_obs - ys.mean(axis=0))

    full = estimate(x, y)
    parts = np.stack([estimate(xs, ys) for xs, ys in
                      zip(np.array_split(x, batches), np.array_split(y, batches))])
    return full, parts.std(axis=0, ddof=1) / np.sqrt(batches)


def test_point_filter_updates_are_the_affine_mmse_of_sampled_moments() -> None:
    """One step of Algorithm 6 against its definition: x and θ independent Gaussians with the
    filter's prior moments, ``y = θᵀφ(x) + v``; the affine MMSE of x (and of θ) given y from
    2·10⁶ joint samples must match the filter's update within 5 Monte Carlo standard errors.
    Computing ``c`` from the post-update θ̂ moves the position by many standard errors."""
    rng = np.random.default_rng(7)
    m, P = np.array([1.2, 0.7]), np.array([[0.02, 0.006], [0.006, 0.015]])
    theta, sig = np.concatenate([[40.0], rng.uniform(0.2, 0.8, 10)]), np.diag(
        np.concatenate([[0.5], np.full(10, 0.03)]))
    sv2 = 0.01
    y_obs = float(BASIS.depth(theta, m)) + 1.5        # a large innovation: the θ update matters
    f = make_filter('thesis', BASIS, 0.0, sv2)
    state = f.predict(f.initial(FilterPrior(theta, sig, m, P)), [0.0, 0.0], 0.0)
    state, _ = f.update(state, y_obs)
    g = f.summary(state)
    n = 2_000_000
    xs = rng.multivariate_normal(m, P, n)
    ths = rng.multivariate_normal(theta, sig, n)
    ys = np.einsum('sk,sk->s', BASIS.features(xs), ths) + np.sqrt(sv2) * rng.standard_normal(n)
    xhat, se = _mc_affine_update(xs, ys[:, None], np.array([y_obs]), m)
    assert np.all(np.abs(g.position - xhat) < 5 * se + 1e-12), (g.position, xhat, se)
    that, tse = _mc_affine_update(ths, ys[:, None], np.array([y_obs]), theta)
    assert np.all(np.abs(g.theta - that) < 5 * tse + 1e-12), (g.theta - that, tse)


def test_dual_estimator_state_step_is_the_affine_mmse_of_the_trajectory() -> None:
    """The first state step of Algorithm 1 on a 4-point record: the dead-reckoning trajectory
    prior and θ ~ N(μθ, Σθ) sampled jointly, ``ȳ = Φ(x̄)ᵀθ + v̄``; the affine MMSE of x̄ given ȳ
    from 10⁶ samples must match the estimator's x̂⁽¹⁾ within 5 Monte Carlo standard errors."""
    rng = np.random.default_rng(3)
    t1 = 4
    disp = np.vstack([np.zeros(2), rng.normal(0.0, 0.3, (t1 - 1, 2))])
    dts = np.array([0.0, 0.5, 0.5, 0.5])
    q = np.array([[0.03, 0.01], [0.01, 0.02]])
    x0, p0 = np.array([0.4, -0.3]), np.diag([0.02, 0.03])
    theta_mean = np.concatenate([[40.0], np.full(10, 0.5)])
    theta_cov = np.diag(np.concatenate([[1.0], np.full(10, 0.03)]))
    sv2 = np.array([0.01, 0.02, 0.01, 0.015])
    y_obs = 40.0 + rng.normal(0.0, 1.0, t1)
    record = Record.create(disp, dts, y_obs, sv2)
    res = dual_estimate(BASIS, record, x0, p0, theta_mean, theta_cov, q, max_iterations=1)
    n = 1_000_000
    # random walk: x_t = x0 + Σ_{s≤t} d_s + w, Cov(x_t, x_t') = P0 + min(τ_t, τ_t')·Q
    start = rng.multivariate_normal(x0, p0, n)
    incr = np.stack([rng.multivariate_normal(np.zeros(2), q * dts[t], n) if dts[t] > 0
                     else np.zeros((n, 2)) for t in range(t1)], axis=1)
    xs = start[:, None, :] + np.cumsum(disp[None] + incr, axis=1)     # (S, T1, 2)
    ths = rng.multivariate_normal(theta_mean, theta_cov, n)
    ys = (np.einsum('stk,sk->st', BASIS.features(xs), ths)
          + np.sqrt(sv2) * rng.standard_normal((n, t1)))
    m0 = (x0 + np.cumsum(disp, axis=0)).ravel()
    xhat, se = _mc_affine_update(xs.reshape(n, -1), ys, y_obs, m0)
    got = res.states.ravel()
    assert np.all(np.abs(got - xhat) < 5 * se + 1e-12), (got - xhat, se)


def _make_golden_module():
    import importlib.util
    spec = importlib.util.spec_from_file_location('make_golden', GOLDEN / 'make_golden.py')
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize('filter_name', ['joint', 'thesis'])
def test_online_mapper_reproduces_its_golden_run_on_the_sample_bag(filter_name: str) -> None:
    """Pairing, integration, rejections, gating and the filter together: every update of the
    sample bag ``bags/lawnmower_2hz`` (stamp, status, position, covariance, θ̂) as recorded.

    Positions get an absolute floor of 1e-10 m: on the first leg the north coordinate is zero in
    exact arithmetic (the prior's equal coefficients keep the y-terms of ``Cᵀθ̂`` cancelling),
    and the golden holds the recording implementation's rounding noise there (up to 1.3e-11 m),
    which no other summation order reproduces. Every other entry agrees to 1e-9 relative."""
    from wiener_mapping.stream.mapper import MapperConfig, OnlineMapper
    gen = _make_golden_module()
    inputs = gen.bag_inputs(GOLDEN.parents[2] / 'bags' / 'lawnmower_2hz')
    got = gen.run_pipeline(OnlineMapper(MapperConfig(filter=filter_name, **gen.PIPELINE_CONFIG)),
                           inputs)
    gold = _load('pipeline', f'{filter_name}/')
    np.testing.assert_array_equal(got['stamp_ns'], gold['stamp_ns'])
    np.testing.assert_array_equal(got['status'], gold['status'])
    for key, atol in (('position', 1e-10), ('position_cov', 1e-12), ('theta', 1e-12)):
        np.testing.assert_allclose(got[key], gold[key], rtol=1e-9, atol=atol, err_msg=key)
