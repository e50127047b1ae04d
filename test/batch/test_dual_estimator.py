"""Batch dual state-parameter estimator (docs/model.md §4, thesis Algorithm 1)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from wiener_mapping.models.fourier import FourierBasis
from wiener_mapping.models.moments import TrajectoryDBS
from wiener_mapping.batch.dual_estimator import affine_parameter_step, dual_estimate
from wiener_mapping.errors import EstimatorError, ValidationError
from wiener_mapping.filters import FilterPrior, make_filter, run
from wiener_mapping.record import Record
from wiener_mapping_sim.survey import ThesisDesign

BASIS = FourierBasis.preset('thesis')


def _dual(design: ThesisDesign, rec: Record, **kw: object):  # noqa: ANN202
    return dual_estimate(design.basis, rec, design.x0_mean, design.step_cov, design.prior.mean,
                         design.prior.cov, design.process_noise_density, **kw)


def test_parameter_step_with_known_states_is_bayesian_linear_regression() -> None:
    rng = np.random.default_rng(7)
    x = rng.normal(size=(80, 2)) * 5
    theta = rng.uniform(2, 8, 11)
    var = rng.uniform(0.005, 0.05, 80)
    y = BASIS.depth(theta, x) + np.sqrt(var) * rng.standard_normal(80)
    mu0, sig0 = np.full(11, 5.0), 3.0 * np.eye(11)
    dbs = TrajectoryDBS.from_joint(BASIS.frequencies, x, np.zeros((160, 160)))
    est, cov = affine_parameter_step(dbs.mean, dbs.contract(sig0 + np.outer(mu0, mu0)), y, var, mu0, sig0)
    phi = BASIS.features(x)
    w = 1.0 / var
    post_cov = np.linalg.inv(np.linalg.inv(sig0) + (phi.T * w) @ phi)
    post_mean = post_cov @ (np.linalg.solve(sig0, mu0) + (phi.T * w) @ y)
    np.testing.assert_allclose(est, post_mean, rtol=0, atol=1e-8)
    np.testing.assert_allclose(cov, post_cov, rtol=0, atol=1e-8)


@pytest.mark.slow
def test_batch_accuracy_beats_the_point_filter_on_the_same_records() -> None:
    """Table 5-1 settings (T = 100, σw² = 0.001) with the documented substitute input: i.i.d.
    uniform in [-200, 200]² (the thesis's sequence is not available). 20 runs (trajectory i,
    θ draw i): every run converges, the median error is below 0.1 and below the point filter's."""
    design = ThesisDesign(n_steps=100, sigma_w2=0.001, input_kind='uniform', seed=5)
    dual_err, pf_err = [], []
    for i in range(20):
        rec = design.record(i, i)
        res = _dual(design, rec)
        assert res.converged, f'run {i} did not converge in {res.iterations} iterations'
        dual_err.append(np.sum((res.theta - design.theta(i)) ** 2))
        f = make_filter('thesis', design.basis, design.process_noise_density, design.sigma_v2)
        state = f.initial(FilterPrior(design.prior.mean, design.prior.cov, design.x0_mean,
                                      design.step_cov))
        out = run(f, state, rec.displacements, rec.dts, rec.depths)
        pf_err.append(np.sum((out.summary.theta - design.theta(i)) ** 2))
    assert np.median(dual_err) < 0.1, f'dual median {np.median(dual_err):.4g}'
    assert np.median(dual_err) < np.median(pf_err), (np.median(dual_err), np.median(pf_err))


def test_result_shapes_symmetry_and_iteration_cap() -> None:
    design = ThesisDesign(n_steps=40, sigma_w2=0.01, input_kind='uniform', seed=1)
    rec = design.record(0, 0)
    res = _dual(design, rec)
    assert res.theta.shape == (11,) and res.theta_cov.shape == (11, 11)
    assert res.states.shape == (41, 2) and res.states_cov.shape == (82, 82)
    assert res.state_marginals().shape == (41, 2, 2)
    np.testing.assert_allclose(res.theta_cov, res.theta_cov.T, atol=0)
    np.testing.assert_allclose(res.states_cov, res.states_cov.T, atol=1e-12)
    assert np.all(np.linalg.eigvalsh(res.theta_cov) > 0)
    assert np.all(np.linalg.eigvalsh(res.state_marginals()) > -1e-12)
    assert res.iterations == len(res.step_norms) and res.seconds > 0
    capped = _dual(design, rec, max_iterations=2, epsilon=1e-12)
    assert capped.iterations == 2 and not capped.converged


@pytest.mark.slow
def test_position_estimate_improves_on_dead_reckoning() -> None:
    design = ThesisDesign(n_steps=100, sigma_w2=0.01, input_kind='uniform', seed=8)
    errs_dr, errs_dual = [], []
    for i in range(8):
        rec = design.record(i, i)
        x = design.trajectory(i)
        res = _dual(design, rec)
        errs_dual.append(np.sqrt(np.mean(np.sum((res.states - x) ** 2, axis=1))))
        errs_dr.append(np.sqrt(np.mean(np.sum((rec.dead_reckoning(np.array(design.x0_mean)) - x) ** 2, axis=1))))
    assert np.median(errs_dual) < np.median(errs_dr)


@pytest.mark.parametrize(('kwargs', 'match'), [
    ({'epsilon': 0.0}, 'epsilon: expected a finite positive'),
    ({'max_iterations': 0}, 'max_iterations: expected a positive integer'),
    ({'theta_cov': np.ones((11, 11))}, 'theta_cov: covariance is not positive definite'),
    ({'x0_mean': [np.nan, 0.0]}, 'x0_mean: contains a non-finite'),
    ({'process_noise': -np.eye(2)}, 'process_noise: covariance is not positive semi-definite'),
    ({'theta_mean': np.ones(4)}, r'theta_mean: expected shape \(11,\)'),
])
def test_bad_arguments_are_named(kwargs: dict, match: str) -> None:
    design = ThesisDesign(n_steps=10, sigma_w2=0.01, input_kind='uniform')
    args = {'x0_mean': design.x0_mean, 'x0_cov': design.step_cov, 'theta_mean': design.prior.mean,
            'theta_cov': design.prior.cov, 'process_noise': design.process_noise_density}
    args.update(kwargs)
    eps = args.pop('epsilon', 1e-4)
    cap = args.pop('max_iterations', 500)
    with pytest.raises(ValidationError, match=match):
        dual_estimate(BASIS, design.record(0, 0), epsilon=eps, max_iterations=cap, **args)


@pytest.mark.parametrize(('fields', 'match'), [
    ({'depths': np.zeros(0), 'displacements': np.zeros((0, 2))}, 'depths: is empty'),
    ({'depths': np.array([1.0, np.nan])}, 'depths: contains a non-finite'),
    ({'displacements': np.zeros((3, 2))}, r'displacements: expected shape \(2, 2\)'),
    ({'dts': -1.0}, 'dts: step lengths must be non-negative'),
    ({'variances': [0.01, 0.0]}, 'variances: measurement variance 1 is 0.0'),
])
def test_bad_records_are_rejected(fields: dict, match: str) -> None:
    args = {'displacements': np.zeros((2, 2)), 'dts': 0.1, 'depths': np.array([1.0, 2.0]), 'variances': 0.01}
    args.update(fields)
    with pytest.raises(ValidationError, match=match):
        Record.create(**args)


@pytest.mark.parametrize('start_var', [15.0, 1e3, 1e8])
def test_any_window_covariance_gives_a_finite_result_without_warnings(start_var: float) -> None:
    """A window that starts without a fix (10⁸ m²) or after a long gap (≥ 15 m² used to divide by
    zero in the random-walk contraction) converges to finite, symmetric moments."""
    design = ThesisDesign(n_steps=60, sigma_w2=0.01, input_kind='uniform', seed=1)
    rec = design.record(0, 0)
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        res = dual_estimate(design.basis, rec, design.x0_mean, start_var * np.eye(2),
                            design.prior.mean, design.prior.cov, design.process_noise_density)
    for a in (res.theta, res.theta_cov, res.states, res.states_cov):
        assert np.all(np.isfinite(a))
    assert np.all(np.linalg.eigvalsh(res.theta_cov) > 0)


def test_a_data_gap_in_the_window_is_handled() -> None:
    """A 10 s gap (the step's process noise alone adds 0.1 m²/s · 10 s · … of variance, and the
    gap inflation more) inside a window: finite, no warnings."""
    design = ThesisDesign(n_steps=80, sigma_w2=0.01, input_kind='uniform', seed=2)
    rec = design.record(0, 0)
    dts = rec.dts.copy()
    dts[40] = 3000.0                       # Q·dt = 30 m² in one step
    gap = Record.create(rec.displacements, dts, rec.depths, rec.variances)
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        res = _dual(design, gap)
    assert np.all(np.isfinite(res.theta)) and np.all(np.isfinite(res.states_cov))


def test_overflow_is_an_estimator_error_with_the_reason() -> None:
    design = ThesisDesign(n_steps=20, sigma_w2=0.01, input_kind='uniform', seed=3)
    rec = design.record(0, 0)
    huge = Record.create(rec.displacements, rec.dts, np.full(len(rec), 1e200), rec.variances)
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        with pytest.raises(EstimatorError, match='dual estimator: floating-point'):
            _dual(design, huge)
