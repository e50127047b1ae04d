"""Joint affine x–θ filter (docs/model.md §8): the joint covariance, accuracy against the thesis
filter, innovation saturation. What every filter must do is in test_conformance.py."""

from __future__ import annotations

import numpy as np
import pytest

from wiener_mapping.errors import ValidationError
from wiener_mapping.filters import FilterPrior, JointFilter, ThesisFilter
from wiener_mapping.models import FourierBasis
from wiener_mapping_sim.survey import ThesisDesign

BASIS = FourierBasis.preset('thesis')


def _runs(design: ThesisDesign, n_i: int, n_j: int) -> tuple[np.ndarray, np.ndarray]:
    thetas = np.stack([design.theta(j) for j in range(n_j)])
    y = np.stack([BASIS.features(design.trajectory(i)) @ thetas.T + design.noise(i)[:, None]
                  for i in range(n_i)], axis=1)
    return thetas, y


def _prior(design: ThesisDesign) -> FilterPrior:
    return FilterPrior(design.prior.mean, design.prior.cov, design.x0_mean, design.step_cov)


def test_joint_covariance_stays_exactly_symmetric_positive_definite() -> None:
    design = ThesisDesign(n_steps=3000, sigma_w2=0.01, seed=3)
    _, y = _runs(design, 1, 3)
    rec = design.record(0, 0)
    f = JointFilter(BASIS, design.process_noise_density, design.sigma_v2, gate=4.0)
    state = f.initial(_prior(design), (3,))
    for t in range(len(rec)):
        state = f.predict(state, rec.displacements[t], rec.dts[t])
        state, _ = f.update(state, y[t, 0])
        if t % 500 == 0:
            Z = state.cov
            np.testing.assert_array_equal(Z, np.swapaxes(Z, -1, -2))
            assert np.all(np.linalg.eigvalsh(Z) > 0), f'joint covariance indefinite at step {t}'


def test_cross_covariance_improves_on_the_thesis_filter_at_high_process_noise() -> None:
    """σw² = 0.01 (Table 6-1's hard case), 40 runs, T = 5000: the joint update's median error
    must be below the thesis filter's on the same records (docs/model.md §8 reports a sixfold cut)."""
    design = ThesisDesign(n_steps=5000, sigma_w2=0.01, seed=21)
    thetas, y = _runs(design, 8, 5)
    rec = design.record(0, 0)
    errs = {}
    for cls in (ThesisFilter, JointFilter):
        f = cls(BASIS, design.process_noise_density, design.sigma_v2)
        state = f.initial(_prior(design), (8, 5))
        for t in range(len(rec)):
            state = f.predict(state, rec.displacements[t], rec.dts[t])
            state, _ = f.update(state, y[t])
        errs[cls.name] = np.median(np.sum((f.summary(state).theta - thetas[None]) ** 2, axis=-1))
    assert errs['joint'] < errs['thesis'], errs


@pytest.mark.parametrize('batched', [False, True])
def test_saturation_is_the_update_with_variance_raised_to_e_over_c_squared(batched: bool) -> None:
    # Saturation c applies z += c e/s', Z -= c cᵀ/s' with s' = max(s, (e/c)²), where the plain
    # (ungated) update is z += c e/s, Z -= c cᵀ/s from the same prior.
    bs = (1,) if batched else ()
    prior = FilterPrior(np.full(11, 5.0), 0.5 * np.eye(11), [0.3, -0.2], 0.04)

    def start(gate: float | None, saturation: float | None) -> tuple[JointFilter, object]:
        f = JointFilter(BASIS, 0.01, 0.01, gate=gate, saturation=saturation)
        return f, f.predict(f.initial(prior, bs), np.zeros(bs + (2,)), 0.5)

    probe, s_probe = start(None, None)
    z0, Z0 = s_probe.mean.ravel(), s_probe.cov.reshape(13, 13)
    _, info = probe.update(s_probe, np.zeros(bs))
    y_hat = -float(np.ravel(info.innovation)[0])                # E[y] of this prior
    s0 = float(np.ravel(info.innovation_var)[0])
    c = 3.0
    for offset_sd in (1.0, 2.9, 3.5, 50.0):
        e = offset_sd * np.sqrt(s0)
        plain, sp = start(None, None)
        sat, ss = start(4.0, c)
        plain_state, _ = plain.update(sp, np.full(bs, y_hat + e))
        sat_state, sat_info = sat.update(ss, np.full(bs, y_hat + e))
        assert bool(np.ravel(sat_info.accepted)[0]) == (offset_sd <= 4.0)   # the gate still reports
        cvec = (plain_state.mean.ravel() - z0) * s0 / e          # Cov(z, y) of the plain update
        s_used = max(s0, (e / c) ** 2)
        np.testing.assert_allclose(sat_state.mean.ravel() - z0, cvec * e / s_used, rtol=1e-9,
                                   atol=1e-15)
        Zs = sat_state.cov.reshape(13, 13)
        np.testing.assert_allclose(Z0 - Zs, np.outer(cvec, cvec) / s_used, rtol=1e-8, atol=1e-15)
        assert np.all(np.linalg.eigvalsh(Zs) > 0)


def test_gate_without_saturation_skips_the_update() -> None:
    f = JointFilter(BASIS, 0.01, 0.01, gate=4.0)
    state = f.predict(f.initial(FilterPrior(np.full(11, 5.0), 0.5 * np.eye(11), [0.3, -0.2],
                                            0.04)), [0.0, 0.0], 0.5)
    after, info = f.update(state, 1e4)
    assert not info.accepted and after is state


def test_options_are_validated() -> None:
    with pytest.raises(ValidationError, match='saturation'):
        JointFilter(BASIS, 0.01, 0.01, saturation=-1.0)
    with pytest.raises(ValidationError, match='gate'):
        JointFilter(BASIS, 0.01, 0.01, gate=0.0)
