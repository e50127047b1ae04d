"""Joint affine x–θ filter (docs/model.md §8)."""

from __future__ import annotations

import numpy as np
import pytest

from wiener_mapping.models.fourier import FourierBasis
from wiener_mapping.errors import ValidationError
from wiener_mapping.filters.joint import JointPointFilter
from wiener_mapping.filters.thesis import PointFilter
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
    must be below the thesis filter's on the same records (docs/model.md §8 reports a sixfold cut)."""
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


@pytest.mark.parametrize('batched', [False, True])
def test_saturation_is_the_update_with_variance_raised_to_e_over_c_squared(batched: bool) -> None:
    # Saturation c applies z += c e/s', Z -= c cᵀ/s' with s' = max(s, (e/c)²), where the plain
    # (ungated) update is z += c e/s, Z -= c cᵀ/s from the same prior.
    bs = (1,) if batched else ()

    def make(gate: float | None, saturation: float | None) -> JointPointFilter:
        f = JointPointFilter(BASIS, np.full(11, 5.0), 0.5 * np.eye(11), [0.3, -0.2], 0.04,
                             0.01, 0.01, batch_shape=bs, gate=gate, saturation=saturation)
        f.predict(np.zeros(bs + (2,)), 0.5)
        return f

    def z_of(f: JointPointFilter) -> np.ndarray:
        return np.concatenate([f.position, f.theta], axis=-1).ravel()

    probe = make(None, None)
    z0, Z0 = z_of(probe), probe.joint_cov.reshape(13, 13).copy()
    info = probe.update(np.zeros(bs))
    y_hat = -float(np.ravel(info.innovation)[0])                # E[y] of this prior
    s0 = float(np.ravel(info.innovation_var)[0])
    c = 3.0
    for offset_sd in (1.0, 2.9, 3.5, 50.0):
        e = offset_sd * np.sqrt(s0)
        plain, sat = make(None, None), make(4.0, c)
        plain.update(np.full(bs, y_hat + e))
        sat_info = sat.update(np.full(bs, y_hat + e))
        assert bool(np.ravel(sat_info.accepted)[0]) == (offset_sd <= 4.0)   # the gate still reports
        cvec = (z_of(plain) - z0) * s0 / e                      # Cov(z, y) of the plain update
        s_used = max(s0, (e / c) ** 2)
        np.testing.assert_allclose(z_of(sat) - z0, cvec * e / s_used, rtol=1e-9, atol=1e-15)
        np.testing.assert_allclose(Z0 - sat.joint_cov.reshape(13, 13), np.outer(cvec, cvec) / s_used,
                                   rtol=1e-8, atol=1e-15)
        assert np.all(np.linalg.eigvalsh(sat.joint_cov.reshape(13, 13)) > 0)


def test_saturation_is_validated() -> None:
    with pytest.raises(ValidationError, match='saturation'):
        JointPointFilter(BASIS, np.full(11, 5.0), np.eye(11), [0, 0], 0.01, 0.01, 0.01,
                         saturation=-1.0)
