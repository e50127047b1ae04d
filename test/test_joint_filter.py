"""Joint affine x–θ filter (SPEC §8)."""

from __future__ import annotations

import numpy as np
import pytest

from wiener_mapping.basis import FourierBasis
from wiener_mapping.errors import ValidationError
from wiener_mapping.joint_filter import JointPointFilter
from wiener_mapping.point_filter import PointFilter
from wiener_mapping_sim.survey import ThesisDesign

BASIS = FourierBasis.preset('thesis')


def test_known_state_reduces_to_bayesian_linear_regression() -> None:
    rng = np.random.default_rng(0)
    t1 = 150
    steps = np.vstack([np.zeros(2), rng.normal(size=(t1 - 1, 2))])
    x = np.cumsum(steps, axis=0)
    theta = rng.uniform(2, 8, 11)
    sv2 = 0.02
    y = BASIS.depth(theta, x) + np.sqrt(sv2) * rng.standard_normal(t1)
    f = JointPointFilter(BASIS, np.full(11, 5.0), 3.0 * np.eye(11), x[0], np.zeros((2, 2)), 0.0, sv2)
    for t in range(t1):
        f.step(steps[t], 0.1, y[t])
    phi = BASIS.features(x)
    cov = np.linalg.inv(np.eye(11) / 3.0 + phi.T @ phi / sv2)
    mean = cov @ (np.full(11, 5.0) / 3.0 + phi.T @ y / sv2)
    np.testing.assert_allclose(f.theta, mean, atol=1e-8)
    np.testing.assert_allclose(f.theta_cov, cov, atol=1e-8)
    np.testing.assert_allclose(f.cross_cov, 0.0, atol=1e-12)


def _runs(design: ThesisDesign, n_i: int, n_j: int) -> tuple[np.ndarray, np.ndarray]:
    thetas = np.stack([design.theta(j) for j in range(n_j)])
    y = np.stack([BASIS.features(design.trajectory(i)) @ thetas.T + design.noise(i)[:, None]
                  for i in range(n_i)], axis=1)
    return thetas, y


def test_batch_equals_single_and_joint_covariance_stays_positive_definite() -> None:
    design = ThesisDesign(n_steps=3000, sigma_w2=0.01, seed=3)
    thetas, y = _runs(design, 1, 3)
    rec = design.record(0, 0)
    args = (BASIS, design.prior.mean, design.prior.cov, design.x0_mean, design.step_cov,
            design.process_noise_density, design.sigma_v2)
    batch = JointPointFilter(*args, batch_shape=(3,), gate=4.0)
    single = JointPointFilter(*args, gate=4.0)
    for t in range(len(rec)):
        batch.step(rec.displacements[t], rec.dts[t], y[t, 0])
        single.step(rec.displacements[t], rec.dts[t], y[t, 0, 1])
        if t % 500 == 0:
            Z = batch.joint_cov
            np.testing.assert_array_equal(Z, np.swapaxes(Z, -1, -2))
            assert np.all(np.linalg.eigvalsh(Z) > 0), f'joint covariance indefinite at step {t}'
    np.testing.assert_allclose(batch.theta[1], single.theta, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(batch.joint_cov[1], single.joint_cov, rtol=1e-8, atol=1e-14)


def test_cross_covariance_improves_on_the_thesis_filter_at_high_process_noise() -> None:
    """σw² = 0.01 (Table 6-1's hard case), 40 runs, T = 5000: the joint update's median error
    must be below the thesis filter's on the same records (SPEC §8 reports a sixfold cut)."""
    design = ThesisDesign(n_steps=5000, sigma_w2=0.01, seed=21)
    thetas, y = _runs(design, 8, 5)
    rec = design.record(0, 0)
    errs = {}
    for cls in (PointFilter, JointPointFilter):
        f = cls(BASIS, design.prior.mean, design.prior.cov, design.x0_mean, design.step_cov,
                design.process_noise_density, design.sigma_v2, batch_shape=(8, 5))
        for t in range(len(rec)):
            f.step(rec.displacements[t], rec.dts[t], y[t])
        errs[cls.__name__] = np.median(np.sum((f.theta - thetas[None]) ** 2, axis=-1))
    assert errs['JointPointFilter'] < errs['PointFilter'], errs


def test_bad_input_is_named() -> None:
    f = JointPointFilter(BASIS, np.full(11, 5.0), 3.0 * np.eye(11), [0, 0], 0.01, 0.01, 0.01)
    with pytest.raises(ValidationError, match='depth: expected a finite value'):
        f.step([0.0, 0.0], 0.1, np.nan)
    with pytest.raises(ValidationError, match='dt: expected a finite non-negative'):
        f.step([0.0, 0.0], -1.0, 1.0)
    with pytest.raises(ValidationError, match='theta_cov: covariance is not positive definite'):
        JointPointFilter(BASIS, np.full(11, 5.0), -np.eye(11), [0, 0], 0.01, 0.01, 0.01)
