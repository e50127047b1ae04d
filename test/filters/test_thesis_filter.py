"""Parallel point filter (docs/model.md §3, thesis Algorithm 6): exactness checks, batching, stability, accuracy."""

from __future__ import annotations

import json

import numpy as np
import pytest

from wiener_mapping.models.fourier import FourierBasis, UniformPrior
from wiener_mapping.errors import ValidationError
from wiener_mapping.filters.joint import JointPointFilter
from wiener_mapping.filters.thesis import FilterState, PointFilter
from wiener_mapping_sim.survey import ThesisDesign

BASIS = FourierBasis.preset('thesis')


def _thesis_filter(design: ThesisDesign, **kw: object) -> PointFilter:
    return PointFilter(design.basis, design.prior.mean, design.prior.cov, design.x0_mean,
                       design.step_cov, design.process_noise_density, design.sigma_v2, **kw)


def test_known_state_reduces_to_bayesian_linear_regression() -> None:
    """With zero position covariance and no process noise, Σφ = 0 and the θ recursion is exact
    sequential Bayesian linear regression; it must equal the closed-form posterior to 1e-8."""
    rng = np.random.default_rng(0)
    t1 = 200
    steps = np.vstack([np.zeros(2), rng.normal(size=(t1 - 1, 2))])
    x = np.array([1.0, -2.0]) + np.cumsum(steps, axis=0)
    theta_true = rng.uniform(2, 8, 11)
    sv2 = 0.04
    y = BASIS.depth(theta_true, x) + np.sqrt(sv2) * rng.standard_normal(t1)
    mu0, sig0 = np.full(11, 5.0), 3.0 * np.eye(11)
    f = PointFilter(BASIS, mu0, sig0, x[0], np.zeros((2, 2)), 0.0, sv2)
    for t in range(t1):
        f.step(steps[t], 0.1, y[t])
    phi = BASIS.features(x)
    post_cov = np.linalg.inv(np.linalg.inv(sig0) + phi.T @ phi / sv2)
    post_mean = post_cov @ (np.linalg.solve(sig0, mu0) + phi.T @ y / sv2)
    np.testing.assert_allclose(f.theta, post_mean, rtol=0, atol=1e-8)
    np.testing.assert_allclose(f.theta_cov, post_cov, rtol=0, atol=1e-8)
    np.testing.assert_allclose(f.position, x[-1], atol=1e-12)    # P = 0: the state never moves


def test_batch_dimension_gives_the_same_numbers_as_single_runs() -> None:
    design = ThesisDesign(n_steps=300, sigma_w2=0.01, seed=4)
    rec = design.record(0, 0)
    rng = np.random.default_rng(1)
    thetas = np.stack([design.theta(j) for j in range(6)]).reshape(2, 3, 11)
    x = design.trajectory(0)
    y = np.einsum('tk,abk->tab', BASIS.features(x), thetas) + design.noise(0)[:, None, None]
    x0 = design.x0_mean + rng.normal(size=(2, 3, 2)) * 0.05            # per-run priors too
    batch = PointFilter(BASIS, design.prior.mean, design.prior.cov, x0, design.step_cov,
                        design.process_noise_density, design.sigma_v2, batch_shape=(2, 3), gate=6.0)
    singles = [[PointFilter(BASIS, design.prior.mean, design.prior.cov, x0[a, b], design.step_cov,
                            design.process_noise_density, design.sigma_v2, gate=6.0)
                for b in range(3)] for a in range(2)]
    for t in range(len(rec)):
        info = batch.step(rec.displacements[t], rec.dts[t], y[t])
        for a in range(2):
            for b in range(3):
                one = singles[a][b].step(rec.displacements[t], rec.dts[t], y[t, a, b])
                assert bool(info.accepted[a, b]) == bool(one.accepted)
    for a in range(2):
        for b in range(3):
            s = singles[a][b]
            np.testing.assert_allclose(batch.theta[a, b], s.theta, rtol=1e-10, atol=1e-10)
            np.testing.assert_allclose(batch.theta_cov[a, b], s.theta_cov, rtol=1e-9, atol=1e-13)
            np.testing.assert_allclose(batch.position[a, b], s.position, rtol=1e-10, atol=1e-10)
            np.testing.assert_allclose(batch.position_cov[a, b], s.position_cov, rtol=1e-9, atol=1e-14)


def test_covariances_stay_symmetric_positive_definite_over_long_runs() -> None:
    design = ThesisDesign(n_steps=30_000, sigma_w2=0.01, seed=9)
    x = design.trajectory(0)
    thetas = np.stack([design.theta(j) for j in range(4)])
    y = BASIS.features(x) @ thetas.T + design.noise(0)[:, None]
    rec = design.record(0, 0)
    f = _thesis_filter(design, batch_shape=(4,))
    single = _thesis_filter(design)
    for t in range(len(rec)):
        f.step(rec.displacements[t], rec.dts[t], y[t])
        single.step(rec.displacements[t], rec.dts[t], y[t, 0])
        if t % 2000 == 0 or t == len(rec) - 1:
            for sig, p in ((f.theta_cov, f.position_cov), (single.theta_cov[None], single.position_cov[None])):
                np.testing.assert_array_equal(sig, np.swapaxes(sig, -1, -2))
                np.testing.assert_array_equal(p, np.swapaxes(p, -1, -2))
                assert np.all(np.linalg.eigvalsh(sig) > 0), f'Σθ lost definiteness at step {t}'
                assert np.all(np.linalg.eigvalsh(p) > 0), f'P lost definiteness at step {t}'
                assert np.all(np.isfinite(sig)) and np.all(np.isfinite(p))


def test_online_accuracy_on_the_thesis_design() -> None:
    """Table 6-1 settings (σw² = 0.001, multisine with t in seconds), 50 runs (10 trajectories ×
    5 θ draws), T = 2·10⁴: the median final ‖θ - θ̂‖² must be below 0.01 (the thesis reports
    0.0002 at T = 10⁵; errors fall roughly as 1/T, so ≈0.001-0.003 is expected at 2·10⁴)."""
    design = ThesisDesign(n_steps=20_000, sigma_w2=0.001, seed=2026)
    n_i, n_j = 10, 5
    thetas = np.stack([design.theta(j) for j in range(n_j)])
    y = np.stack([BASIS.features(design.trajectory(i)) @ thetas.T + design.noise(i)[:, None]
                  for i in range(n_i)], axis=1)               # (T+1, I, J)
    rec = design.record(0, 0)
    f = _thesis_filter(design, batch_shape=(n_i, n_j))
    for t in range(len(rec)):
        f.step(rec.displacements[t], rec.dts[t], y[t])
    err = np.sum((f.theta - thetas[None]) ** 2, axis=-1)
    assert np.all(np.isfinite(err))
    assert np.median(err) < 0.01, f'median error {np.median(err):.4g}'


def test_state_round_trips_through_a_plain_dict_and_resumes_identically() -> None:
    design = ThesisDesign(n_steps=400, sigma_w2=0.001, seed=3)
    rec = design.record(1, 2)
    a = _thesis_filter(design)
    for t in range(200):
        a.step(rec.displacements[t], rec.dts[t], rec.depths[t])
    checkpoint = json.loads(json.dumps(a.state.to_dict()))
    b = _thesis_filter(design)
    b.state = FilterState.from_dict(checkpoint)
    assert b.steps == 200 and b.time == pytest.approx(a.time)
    for t in range(200, len(rec)):
        a.step(rec.displacements[t], rec.dts[t], rec.depths[t])
        b.step(rec.displacements[t], rec.dts[t], rec.depths[t])
    np.testing.assert_array_equal(a.theta, b.theta)
    np.testing.assert_array_equal(a.position_cov, b.position_cov)


def test_batched_state_round_trip() -> None:
    design = ThesisDesign(n_steps=10, sigma_w2=0.001)
    f = _thesis_filter(design, batch_shape=(3,))
    f.step(np.zeros(2), 0.0, np.array([40.0, 41.0, 42.0]))
    g = _thesis_filter(design, batch_shape=(3,))
    g.state = FilterState.from_dict(f.state.to_dict())
    np.testing.assert_array_equal(g.theta, f.theta)
    with pytest.raises(ValidationError, match='theta has shape'):
        _thesis_filter(design).state = f.state


def test_innovation_gate_rejects_an_outlier_and_leaves_the_estimate_unchanged() -> None:
    design = ThesisDesign(n_steps=300, sigma_w2=0.001, seed=5)
    rec = design.record(0, 0)
    f = _thesis_filter(design, gate=4.0)
    for t in range(len(rec)):
        f.step(rec.displacements[t], rec.dts[t], rec.depths[t])
    before = f.state
    info = f.step(np.zeros(2), 0.0, rec.depths[-1] + 500.0)
    assert not info.accepted and abs(info.normalized) > 4.0
    np.testing.assert_array_equal(f.theta, before.theta)
    np.testing.assert_array_equal(f.position, before.position)


@pytest.mark.parametrize(('call', 'match'), [
    (lambda f: f.step([np.nan, 0.0], 0.1, 1.0), 'displacement: expected finite'),
    (lambda f: f.step([0.0, 0.0], -0.1, 1.0), 'dt: expected a finite non-negative'),
    (lambda f: f.step([0.0, 0.0], 0.1, np.inf), 'depth: expected a finite'),
    (lambda f: f.step([0.0, 0.0], 0.1, 1.0, variance=0.0), 'variance: measurement variance'),
    (lambda f: f.step([0.0], 0.1, 1.0), r'displacement: expected finite values of shape \(2,\), got \(1,\)'),
    (lambda f: f.predict(np.zeros(3), 0.1), r'displacement: expected finite values of shape \(2,\), got \(3,\)'),
    (lambda f: f.step([0.0, 0.0], 'soon', 1.0), 'dt: expected a finite non-negative'),
    (lambda f: f.update('deep'), 'depth: expected finite values of shape'),
    (lambda f: f.update(np.zeros(2)), 'depth: expected finite values of shape'),
])
def test_bad_step_input_raises_a_named_error_and_keeps_the_state(call: object, match: str) -> None:
    design = ThesisDesign(n_steps=10, sigma_w2=0.001)
    f = _thesis_filter(design)
    before = f.state
    with pytest.raises(ValidationError, match=match):
        call(f)  # type: ignore[operator]
    np.testing.assert_array_equal(f.theta, before.theta)
    np.testing.assert_array_equal(f.position, before.position)


def test_bad_constructor_arguments_are_named() -> None:
    mu, sig = np.full(11, 5.0), 3.0 * np.eye(11)
    with pytest.raises(ValidationError, match='theta_cov: covariance is not symmetric'):
        PointFilter(BASIS, mu, sig + np.triu(np.ones((11, 11)), 1), [0, 0], 0.1, 0.01, 0.01)
    with pytest.raises(ValidationError, match='theta_cov: covariance is not positive definite'):
        PointFilter(BASIS, mu, -sig, [0, 0], 0.1, 0.01, 0.01)
    with pytest.raises(ValidationError, match=r'theta_mean: expected shape \(\.\.\., 11\)'):
        PointFilter(BASIS, mu[:5], sig, [0, 0], 0.1, 0.01, 0.01)
    with pytest.raises(ValidationError, match='measurement_variance'):
        PointFilter(BASIS, mu, sig, [0, 0], 0.1, 0.01, -1.0)
    with pytest.raises(ValidationError, match='batch_shape'):
        PointFilter(BASIS, np.ones((3, 11)), sig, [0, 0], 0.1, 0.01, 0.01, batch_shape=(4,))


@pytest.mark.parametrize('p0', [1e3, 1e8])
def test_a_start_without_a_fix_updates_without_overflow(p0: float) -> None:
    # A position variance of thousands of m² makes cosh(f P fᵀ) overflow in the direct form; the
    # update must stay finite (warnings are errors here) and agree with the joint filter, which
    # has the same θ update while the cross-covariance is still zero.
    prior = UniformPrior.from_bounds(0.2, 0.8, 11)
    args = (BASIS, prior.mean, prior.cov, [3.0, -2.0], p0 * np.eye(2), 0.01, 0.01)
    pf, jf = PointFilter(*args), JointPointFilter(*args)
    info = pf.step([0.0, 0.0], 0.1, 4.0)
    jf.step([0.0, 0.0], 0.1, 4.0)
    assert np.isfinite(info.innovation_var) and np.all(np.isfinite(pf.theta_cov))
    np.testing.assert_allclose(pf.theta, jf.theta, rtol=0, atol=1e-12)
    np.testing.assert_allclose(pf.theta_cov, jf.theta_cov, rtol=0, atol=1e-12)
