"""Survey generation and the thesis's Monte Carlo design (docs/model.md §6)."""

from __future__ import annotations

import numpy as np
import pytest

from wiener_mapping.errors import ValidationError
from wiener_mapping_sim.survey import ThesisDesign, multisine_input, simulate_states


def test_multisine_uses_time_in_seconds() -> None:
    u = multisine_input(5, dt=0.1)
    t = 3 * 0.1
    expected = 4.5 * np.array([sum(np.cos(v * t) for v in (3, 5, 10, 20, 100)),
                               sum(np.sin(v * t) for v in (3, 5, 10, 20, 100))])
    np.testing.assert_allclose(u[3], expected)
    np.testing.assert_allclose(u[0], [4.5 * 5, 0.0])


def test_design_is_seeded_and_streams_are_independent() -> None:
    a = ThesisDesign(n_steps=50, sigma_w2=0.01, seed=3, n_thetas=10)
    b = ThesisDesign(n_steps=50, sigma_w2=0.01, seed=3, n_thetas=100)
    np.testing.assert_array_equal(a.trajectory(4), b.trajectory(4))
    np.testing.assert_array_equal(a.theta(7), b.theta(7))
    np.testing.assert_array_equal(a.record(4, 7).depths, b.record(4, 7).depths)
    c = ThesisDesign(n_steps=50, sigma_w2=0.01, seed=4)
    assert not np.array_equal(a.trajectory(4), c.trajectory(4))
    # one measurement-noise realization per trajectory, reused for every θ draw
    y1, y2 = a.record(2, 0).depths, a.record(2, 1).depths
    x = a.trajectory(2)
    np.testing.assert_allclose(y1 - a.basis.depth(a.theta(0), x), y2 - a.basis.depth(a.theta(1), x))


def test_process_and_measurement_noise_have_the_design_variances() -> None:
    design = ThesisDesign(n_steps=20_000, sigma_w2=0.01, seed=1)
    x = design.trajectory(0)
    w = np.diff(x, axis=0) - design.dt * design.inputs()
    n = w.shape[0]
    # sample variance within 5 standard errors (SE of s² ≈ σ²·√(2/n))
    assert np.all(np.abs(w.var(axis=0) - 0.01) < 5 * 0.01 * np.sqrt(2 / n))
    v = design.noise(0)
    assert abs(v.var() - 0.01) < 5 * 0.01 * np.sqrt(2 / v.size)
    rec = design.record(0, 0)
    assert rec.displacements[0].tolist() == [0.0, 0.0] and rec.dts[0] == 0.0
    np.testing.assert_allclose(rec.displacements[1:], design.dt * design.inputs())


def test_uniform_input_design_stays_in_its_box() -> None:
    design = ThesisDesign(n_steps=100, sigma_w2=0.001, input_kind='uniform')
    u = design.inputs()
    assert u.shape == (100, 2) and np.all(np.abs(u) <= 200)


def test_bad_design_arguments() -> None:
    with pytest.raises(ValidationError, match='n_steps'):
        ThesisDesign(n_steps=0, sigma_w2=0.01)
    with pytest.raises(ValidationError, match='input_kind'):
        ThesisDesign(n_steps=5, sigma_w2=0.01, input_kind='square')  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match='step_cov: covariance is not symmetric'):
        simulate_states(np.zeros((3, 2)), 0.1, [0, 0], 0.0, [[1.0, 2.0], [0.0, 1.0]],
                        np.random.default_rng(0))
