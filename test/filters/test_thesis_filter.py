"""Parallel point filter (docs/model.md §3, thesis Algorithm 6): the update against its equations,
gating, accuracy on the thesis design, a start without a fix.

What every filter must do (batching, Bayesian linear regression at a known position, long runs,
immutable states, named errors) is in test_conformance.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from wiener_mapping.errors import ValidationError
from wiener_mapping.filters import FilterPrior, JointFilter, ThesisFilter
from wiener_mapping.models import FourierBasis, UniformPrior
from wiener_mapping_sim.survey import ThesisDesign

BASIS = FourierBasis.preset('thesis')


def _thesis_filter(design: ThesisDesign, **kw: object) -> tuple[ThesisFilter, FilterPrior]:
    return (ThesisFilter(design.basis, design.process_noise_density, design.sigma_v2, **kw),
            FilterPrior(design.prior.mean, design.prior.cov, design.x0_mean, design.step_cov))


def _run(f: ThesisFilter, state: object, rec: object, depths: np.ndarray) -> object:
    for t in range(len(rec)):
        state = f.predict(state, rec.displacements[t], rec.dts[t])
        state, _ = f.update(state, depths[t])
    return state


def test_one_update_is_algorithm_6_with_c_from_the_pre_update_theta() -> None:
    """The update against docs/model.md §3 written out with the DBS of the model."""
    rng = np.random.default_rng(3)
    m, P = np.array([1.2, 0.7]), np.array([[0.02, 0.006], [0.006, 0.015]])
    theta = np.concatenate([[40.0], rng.uniform(0.2, 0.8, 10)])
    sig = np.diag(np.concatenate([[0.5], np.full(10, 0.03)]))
    r, y = 0.01, 41.3
    f = ThesisFilter(BASIS, 0.0, r)
    state, info = f.update(f.initial(FilterPrior(theta, sig, m, P)), y)
    mo = BASIS.point_moments(m, P)
    mu, cov, C = mo.mean, mo.cov, mo.jacobian
    s = mu @ sig @ mu + np.trace(cov @ (sig + np.outer(theta, theta))) + r
    e = y - mu @ theta
    c = C.T @ theta                                     # θ̂ before the update
    np.testing.assert_allclose([info.innovation, info.innovation_var], [e, s], rtol=1e-13)
    np.testing.assert_allclose(state.theta, theta + sig @ mu * e / s, rtol=1e-13)
    np.testing.assert_allclose(state.theta_cov, sig - np.outer(sig @ mu, sig @ mu) / s,
                               rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(state.position, m + P @ c * e / s, rtol=1e-13)
    np.testing.assert_allclose(state.position_cov, P - np.outer(P @ c, P @ c) / s, rtol=1e-12,
                               atol=1e-16)


@pytest.mark.slow
def test_online_accuracy_on_the_thesis_design() -> None:
    """Table 6-1 settings (σw² = 0.001, multisine with t in seconds), 50 runs (10 trajectories ×
    5 θ draws), T = 2·10⁴: the median final ‖θ - θ̂‖² must be below 0.01 (the thesis reports
    0.0002 at T = 10⁵; errors fall roughly as 1/T, so ≈0.001-0.003 is expected at 2·10⁴)."""
    design = ThesisDesign(n_steps=20_000, sigma_w2=0.001, seed=2026)
    n_i, n_j = 10, 5
    thetas = np.stack([design.theta(j) for j in range(n_j)])
    y = np.stack([BASIS.features(design.trajectory(i)) @ thetas.T + design.noise(i)[:, None]
                  for i in range(n_i)], axis=1)               # (T+1, I, J)
    f, prior = _thesis_filter(design)
    state = _run(f, f.initial(prior, (n_i, n_j)), design.record(0, 0), y)
    err = np.sum((f.summary(state).theta - thetas[None]) ** 2, axis=-1)
    assert np.all(np.isfinite(err))
    assert np.median(err) < 0.01, f'median error {np.median(err):.4g}'


def test_a_large_batch_equals_its_runs_one_at_a_time() -> None:
    """40 runs (a batch large enough for the one-exponential path of the point moments)."""
    design = ThesisDesign(n_steps=150, sigma_w2=0.01, n_thetas=40, seed=6)
    thetas = np.stack([design.theta(j) for j in range(40)])
    y = BASIS.features(design.trajectory(0)) @ thetas.T + design.noise(0)[:, None]
    rec = design.record(0, 0)
    f, prior = _thesis_filter(design)
    batch = _run(f, f.initial(prior, (40,)), rec, y)
    for j in (0, 17, 39):
        one = _run(f, f.initial(prior), rec, y[:, j])
        for key in ('theta', 'theta_cov', 'position', 'position_cov'):
            np.testing.assert_allclose(getattr(batch, key)[j], getattr(one, key), rtol=1e-10,
                                       atol=1e-13, err_msg=key)


def test_innovation_gate_rejects_an_outlier_and_keeps_the_predicted_state() -> None:
    design = ThesisDesign(n_steps=300, sigma_w2=0.001, seed=5)
    rec = design.record(0, 0)
    f, prior = _thesis_filter(design, gate=4.0)
    state = _run(f, f.initial(prior), rec, rec.depths)
    predicted = f.predict(state, np.zeros(2), 0.0)
    after, info = f.update(predicted, rec.depths[-1] + 500.0)
    assert not info.accepted and abs(info.normalized) > 4.0
    assert after is predicted


def test_bad_constructor_arguments_are_named() -> None:
    with pytest.raises(ValidationError, match='gate'):
        ThesisFilter(BASIS, 0.01, 0.01, gate=0.0)
    with pytest.raises(ValidationError, match='measurement_variance'):
        ThesisFilter(BASIS, 0.01, -1.0)
    with pytest.raises(ValidationError, match='process_noise: covariance is not positive'):
        ThesisFilter(BASIS, -0.01, 0.01)


@pytest.mark.parametrize('p0', [1e3, 1e8])
def test_a_start_without_a_fix_updates_without_overflow(p0: float) -> None:
    # A position variance of thousands of m² makes cosh(f P fᵀ) overflow in the direct form; the
    # update must stay finite (warnings are errors here) and agree with the joint filter, which
    # has the same θ update while the cross-covariance is still zero.
    prior = UniformPrior.from_bounds(0.2, 0.8, 11)
    start = FilterPrior(prior.mean, prior.cov, [3.0, -2.0], p0 * np.eye(2))
    pf, jf = ThesisFilter(BASIS, 0.01, 0.01), JointFilter(BASIS, 0.01, 0.01)
    ps, info = pf.update(pf.predict(pf.initial(start), [0.0, 0.0], 0.1), 4.0)
    js, _ = jf.update(jf.predict(jf.initial(start), [0.0, 0.0], 0.1), 4.0)
    assert np.isfinite(info.innovation_var) and np.all(np.isfinite(ps.theta_cov))
    np.testing.assert_allclose(ps.theta, jf.summary(js).theta, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ps.theta_cov, jf.summary(js).theta_cov, rtol=0, atol=1e-12)
