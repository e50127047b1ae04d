"""Dual BPF-KF (thesis Section 6-2, docs/model.md §5) as an online filter: exactness with known
states, convergence on the thesis design, batches of records, its options. What every filter
must do is in test_conformance.py."""

from __future__ import annotations

import numpy as np
import pytest

from wiener_mapping.errors import ValidationError
from wiener_mapping.filters import DualBpfKf, FilterPrior, run_records
from wiener_mapping.models import FourierBasis
from wiener_mapping.record import Record
from wiener_mapping_sim.survey import ThesisDesign

from helpers import known_state_survey

BASIS = FourierBasis.preset('thesis')


def _prior(design: ThesisDesign) -> FilterPrior:
    return FilterPrior(design.prior.mean, design.prior.cov, design.x0_mean, design.step_cov)


def test_with_exact_states_it_is_bayesian_linear_regression() -> None:
    """Zero process and x₀ noise: every particle sits on the true path, H_t = φ(x_t), and the
    Kalman filter over the record equals the closed-form Gaussian posterior."""
    rec, _, x = known_state_survey(60, 161)
    mu0, sig0 = np.full(11, 5.0), 3.0 * np.eye(11)
    res = run_records(DualBpfKf(BASIS, 0.0, 0.01, particles=5),
                      FilterPrior(mu0, sig0, (3.2, 2.8), 0.0), rec, rng=162)
    phi = BASIS.features(x)
    post_cov = np.linalg.inv(np.linalg.inv(sig0) + phi.T @ phi / 0.01)
    post_mean = post_cov @ (np.linalg.solve(sig0, mu0) + phi.T @ rec.depths / 0.01)
    np.testing.assert_allclose(res.summary.theta, post_mean, atol=1e-6)
    np.testing.assert_allclose(res.summary.theta_cov, post_cov, atol=1e-9)
    np.testing.assert_allclose(res.position[-1], x[-1], atol=1e-9)


def test_converges_on_a_thesis_design_record() -> None:
    design = ThesisDesign(n_steps=2000, sigma_w2=1e-6, seed=3)
    rec, theta = design.record(0, 0), design.theta(0)
    f = DualBpfKf(design.basis, design.process_noise_density, design.sigma_v2, particles=1000)
    res = run_records(f, _prior(design), rec, record_every=100, rng=np.random.default_rng(171))
    assert res.steps[-1] == 2000 and res.theta.shape == (21, 11)
    errs = np.sum((res.theta - theta) ** 2, axis=1)
    assert errs[-1] < 0.05, errs[-1]
    assert errs[-1] < 2e-3 * np.sum((design.prior.mean - theta) ** 2)
    assert errs[-1] < errs[1]
    cov = res.summary.theta_cov
    np.testing.assert_array_equal(cov, cov.T)
    assert np.linalg.eigvalsh(cov).min() > 0
    assert np.max(np.linalg.norm(res.position - design.trajectory(0)[res.steps], axis=1)) < 0.05


def test_a_batch_of_records_equals_the_records_one_at_a_time() -> None:
    design = ThesisDesign(n_steps=150, sigma_w2=0.001, seed=4)
    recs = [design.record(i, i) for i in range(3)]
    for h_weights in ('predicted', 'filtered'):
        f = DualBpfKf(design.basis, design.process_noise_density, design.sigma_v2,
                      particles=200, h_weights=h_weights)
        batch = run_records(f, _prior(design), recs, record_every=50,
                            rng=[np.random.default_rng(s) for s in (1, 2, 3)])
        assert batch.summary.theta.shape == (3, 11) and batch.theta.shape == (4, 3, 11)
        for i, s in enumerate((1, 2, 3)):
            one = run_records(f, _prior(design), recs[i], record_every=50,
                              rng=np.random.default_rng(s))
            np.testing.assert_array_equal(batch.theta[:, i], one.theta)
            np.testing.assert_array_equal(batch.summary.theta_cov[i], one.summary.theta_cov)
            np.testing.assert_array_equal(batch.position[:, i], one.position)
        assert np.all(np.isfinite(batch.summary.theta))


def test_the_first_update_draws_the_prior_cloud_and_later_ones_resample() -> None:
    design = ThesisDesign(n_steps=10, sigma_w2=0.001, seed=5)
    f = DualBpfKf(design.basis, design.process_noise_density, design.sigma_v2, particles=4000)
    state = f.initial(FilterPrior(design.prior.mean, design.prior.cov, [1.0, 2.0],
                                  np.diag([0.04, 0.09])), rng=6)
    g = f.summary(state)                                 # the prior, before any draw
    np.testing.assert_allclose(g.position, [1.0, 2.0])
    np.testing.assert_allclose(g.position_cov, np.diag([0.04, 0.09]), rtol=1e-9, atol=1e-20)
    state = f.predict(state, [0.5, 0.0], 1.0)
    np.testing.assert_allclose(f.summary(state).position_cov,
                               np.diag([0.04, 0.09]) + design.process_noise_density, rtol=1e-9,
                               atol=1e-20)
    drawn, info = f.update(state, 40.0, 1e6)             # an uninformative depth
    assert info.accepted and drawn.started and not state.started
    cloud = drawn.particles
    np.testing.assert_allclose(cloud.mean(axis=0), [1.5, 2.0], atol=0.02)
    # sample covariance of 4000 draws: a standard error of about 2 % of the variances
    np.testing.assert_allclose(np.cov(cloud.T), np.diag([0.04, 0.09]) + design.process_noise_density,
                               rtol=0.08, atol=0.004)


def test_options_are_validated() -> None:
    with pytest.raises(ValidationError, match='h_weights'):
        DualBpfKf(BASIS, 0.01, 0.01, h_weights='mean')
    with pytest.raises(ValidationError, match='particles'):
        DualBpfKf(BASIS, 0.01, 0.01, particles=0)
    with pytest.raises(ValidationError, match='seed'):
        DualBpfKf(BASIS, 0.01, 0.01, seed=-3)
    rec, _, _ = known_state_survey(10, 181)
    f = DualBpfKf(BASIS, 0.01, 0.01, particles=10)
    prior = FilterPrior(np.full(11, 5.0), np.eye(11), (0.0, 0.0), 0.01)
    with pytest.raises(ValidationError, match='rng'):
        run_records(f, prior, [rec, rec], rng=[np.random.default_rng(0)])
    with pytest.raises(ValidationError, match='record'):
        run_records(f, prior, [rec, Record.create(rec.displacements[:5], rec.dts[:5],
                                                  rec.depths[:5], 0.01)])
