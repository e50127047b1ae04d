"""The joint filter over the active tiles of a local map (docs/real_seabed.md §5)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from wiener_mapping.errors import ValidationError
from wiener_mapping.filters import FilterPrior
from wiener_mapping.filters.local import FIXED, LocalJointFilter
from wiener_mapping.models.local import LocalBasis

R = 0.01
Q = 0.01


def _model(side: float = 40.0) -> LocalBasis:
    return LocalBasis((0.0, side, 0.0, side), 'matern32', 6.0, 1.5)


def _truth(model: LocalBasis, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    theta = rng.standard_normal(model.size) * np.sqrt(model.prior_variance)
    theta[0] = 40.0
    return theta


def _unknown_map(seed: int) -> tuple[LocalBasis, np.ndarray, np.ndarray, np.ndarray]:
    """The 40 m model, a seabed drawn from it, and a prior of mean depth 40 m (std 0.5 m)."""
    model = _model()
    mean, var = model.prior(40.0, 0.5)
    mean[0] = 40.0
    return model, _truth(model, seed), mean, var


def _prior(model: LocalBasis, theta_mean: np.ndarray, var: np.ndarray,
           x0: tuple[float, float]) -> FilterPrior:
    return FilterPrior(theta_mean, var, np.array(x0), 0.01 * np.eye(2))


def _track(n: int, seed: int, start=(5.0, 5.0), heading=(0.5, 0.0)):
    """True positions and noisy displacements of a straight run at 0.5 m per step (dt 1 s)."""
    rng = np.random.default_rng(seed)
    d = np.tile(np.asarray(heading, float), (n, 1))
    x = np.asarray(start, float) + np.vstack([np.zeros(2), np.cumsum(d, 0)[:-1]])
    noisy = d + math.sqrt(Q) * rng.standard_normal((n, 2))
    return x, noisy


def _run(filt, state, model, theta, x, disp, seed):
    rng = np.random.default_rng(seed)
    errs, sizes = [], []
    for t in range(len(x)):
        if t:
            state = filt.predict(state, disp[t - 1], 1.0)
        y = float(model.features(x[t]) @ theta) + math.sqrt(R) * rng.standard_normal()
        state, _ = filt.update(state, y)
        errs.append(float(np.hypot(*(state.position - x[t]))))
        sizes.append(state.features.size)
        cov = state.cov
        assert np.all(np.isfinite(state.mean))
        np.testing.assert_allclose(cov, cov.T, atol=1e-12)
    return state, np.array(errs), np.array(sizes)


def test_known_map_localizes_better_than_dead_reckoning() -> None:
    model = _model()
    theta = _truth(model, 0)
    var = np.full(model.size, 1e-8)
    filt = LocalJointFilter(model, Q, R, residual_std=0.0)
    x, disp = _track(60, 1)
    state, errs, _ = _run(filt, filt.initial(_prior(model, theta, var, (5.0, 5.0))), model,
                          theta, x, disp, 2)
    dr = np.hypot(*(x[0] + np.vstack([np.zeros(2), np.cumsum(disp, 0)[:-1]]) - x).T)
    assert np.linalg.eigvalsh(state.cov[:2, :2]).min() > 0
    # dead reckoning's error grows like √(2 Q t) (≈ 1.1 m after 60 s); the map holds it
    assert errs[-10:].mean() < 0.5 * max(dr[-10:].mean(), math.sqrt(2 * Q * 50))


def test_active_set_does_not_grow_with_the_area() -> None:
    sizes = []
    for side in (40.0, 160.0):
        model = _model(side)
        mean, var = model.prior(40.0, 2.0)
        filt = LocalJointFilter(model, Q, R)
        state = filt.initial(_prior(model, mean, var, (15.0, 15.0)))
        sizes.append(state.features.size)
    assert sizes[0] == sizes[1] > 0
    assert sizes[1] < 0.05 * _model(160.0).size


@pytest.mark.parametrize('lag', [0.0, 30.0])
def test_a_revisit_reactivates_the_stored_tiles_and_corrects_the_position(lag: float) -> None:
    model, theta, mean, var = _unknown_map(4)
    # with a lag the return (50–100 s) is linearized on the map of the way out: still a fix
    filt = LocalJointFilter(model, Q, R, residual_std=0.0, jacobian_lag=lag)
    state = filt.initial(_prior(model, mean, var, (5.0, 5.0)))
    out, d_out = _track(50, 5, (5.0, 5.0), (0.5, 0.0))          # east to x = 30 m
    state, _, _ = _run(filt, state, model, theta, out, d_out, 6)
    stored = set(state.stored)
    assert stored, 'tiles near the start left the active set'
    back, d_back = _track(50, 7, (30.0, 5.0), (-0.5, 0.0))      # back over the same line
    state = filt.predict(state, d_out[-1], 1.0)
    p_far = float(state.cov[0, 0])
    state, errs, _ = _run(filt, state, model, theta, back, d_back, 8)
    assert set(state.tiles) & stored, 'the return re-activated tiles mapped on the way out'
    # the return over mapped ground shrinks the along-track uncertainty below the outbound
    # peak (a single beam on one line says nothing across it), which dead reckoning doubles
    assert float(state.cov[0, 0]) < p_far
    # and the error stays within the filter's own 3σ (a consistent covariance)
    assert errs[-1] < 3.0 * math.sqrt(float(np.trace(state.cov[:2, :2])))


def test_a_first_pass_gives_no_position_information_with_a_lagged_jacobian() -> None:
    # one pass over unknown ground: shifting the track and the profile together explains the
    # depths equally well, so the position may only follow dead reckoning (P0 + Q t), while
    # the current map's gradient credits it with information along the track
    model, theta, mean, var = _unknown_map(9)
    x, disp = _track(40, 10)
    dead = 0.01 * np.eye(2) + Q * (len(x) - 1) * np.eye(2)
    lagged = LocalJointFilter(model, Q, R, residual_std=0.0, jacobian_lag=60.0)
    state, _, _ = _run(lagged, lagged.initial(_prior(model, mean, var, (5.0, 5.0))), model,
                       theta, x, disp, 11)
    np.testing.assert_allclose(state.cov[:2, :2], dead, rtol=1e-9, atol=1e-12)
    assert len(state.snapshots) >= 2 and state.clock == pytest.approx(len(x) - 1)
    current = LocalJointFilter(model, Q, R, residual_std=0.0)
    state, _, _ = _run(current, current.initial(_prior(model, mean, var, (5.0, 5.0))), model,
                       theta, x, disp, 11)
    assert state.cov[0, 0] < 0.8 * dead[0, 0]


def test_rejects_a_batch_and_a_foreign_model() -> None:
    model = _model()
    mean, var = model.prior(40.0, 2.0)
    filt = LocalJointFilter(model, Q, R)
    with pytest.raises(ValidationError, match='batch_shape'):
        filt.initial(_prior(model, mean, var, (1.0, 1.0)), (3,))
    from wiener_mapping.models import FourierBasis
    with pytest.raises(ValidationError, match='LocalBasis'):
        LocalJointFilter(FourierBasis.preset('thesis'), Q, R)  # type: ignore[arg-type]


def test_summary_and_map_blocks_cover_the_active_map() -> None:
    model = _model()
    mean, var = model.prior(40.0, 2.0)
    filt = LocalJointFilter(model, Q, R)
    state = filt.initial(_prior(model, mean, var, (10.0, 10.0)))
    state, _ = filt.update(state, 41.0)
    s = filt.summary(state)
    assert s.theta.shape == (1 + state.features.size,)
    assert state.mean.shape == (FIXED + state.features.size,)
    th = filt.map_mean(state)
    assert th.shape == (model.size,) and th[0] == pytest.approx(float(s.theta[0]))


def _lawn(n: int, seed: int):
    """A short zig-zag over the 40 m model (0.5 m steps, turning every 20 steps) with noisy
    displacements: tiles enter and leave the active set."""
    rng = np.random.default_rng(seed)
    heading = np.where((np.arange(n) // 20) % 2 == 0, 0.5, -0.5)
    d = np.stack([heading, np.full(n, 0.1)], axis=1)
    x = np.array([8.0, 6.0]) + np.vstack([np.zeros(2), np.cumsum(d, 0)[:-1]])
    return x, d + math.sqrt(Q) * rng.standard_normal((n, 2))


def test_the_memoized_active_set_is_the_one_computed_afresh() -> None:
    # _activate skips the pass over the lattices while the position stays within the margin
    # of the last one; a filter that forgets that memo before every depth must give the same
    # bits, tiles and stored marginals
    model, theta, mean, var = _unknown_map(12)
    x, disp = _lawn(120, 13)
    fast = LocalJointFilter(model, Q, R, residual_std=0.2, jacobian_lag=10.0)
    fresh = LocalJointFilter(model, Q, R, residual_std=0.2, jacobian_lag=10.0)
    a = fast.initial(_prior(model, mean, var, tuple(x[0])))
    b = fresh.initial(_prior(model, mean, var, tuple(x[0])))
    rng = np.random.default_rng(14)
    skipped = changed = 0
    for t in range(len(x)):
        if t:
            a = fast.predict(a, disp[t - 1], 1.0)
            b = fresh.predict(b, disp[t - 1], 1.0)
        y = float(model.features(x[t]) @ theta) + math.sqrt(R) * rng.standard_normal()
        memo = fast._reach_memo
        tiles = a.tiles
        a, _ = fast.update(a, y)
        skipped += fast._reach_memo is memo
        changed += a.tiles != tiles
        fresh._reach_memo = None
        b, _ = fresh.update(b, y)
        assert a.tiles == b.tiles
        assert np.array_equal(a.mean, b.mean) and np.array_equal(a.cov, b.cov)
        assert a.stored.keys() == b.stored.keys()
    assert skipped > 10 and changed > 3, (skipped, changed)


def test_covariances_are_exactly_symmetric_through_depths_pings_and_activation() -> None:
    # the pipeline's guard skips its symmetry test for this filter (exact_symmetry)
    assert LocalJointFilter.exact_symmetry
    model, theta, mean, var = _unknown_map(15)
    x, disp = _lawn(60, 16)
    filt = LocalJointFilter(model, Q, R, residual_std=0.2, jacobian_lag=10.0)
    state = filt.initial(_prior(model, mean, var, tuple(x[0])))
    rng = np.random.default_rng(17)
    offsets = np.stack([np.zeros(5), np.linspace(-3.0, 3.0, 5)], axis=1)
    for t in range(len(x)):
        if t:
            state = filt.predict(state, disp[t - 1], 1.0)
            assert np.array_equal(state.cov, state.cov.T)
        if t % 3:
            y = float(model.features(x[t]) @ theta) + math.sqrt(R) * rng.standard_normal()
            state, _ = filt.update(state, y)
        else:
            ys = model.features(x[t] + offsets) @ theta + math.sqrt(R) * rng.standard_normal(5)
            state, _ = filt.update_points(state, ys, offsets)
        assert np.array_equal(state.cov, state.cov.T)
    assert state.stored, 'tiles left the active set'


@pytest.mark.parametrize('P', [[[0.5, 0.1], [0.1, 0.3]], [[0.4, 0.0], [0.0, 0.0]],
                               [[0.0, 0.0], [0.0, 0.0]], [[0.2, 0.2], [0.2, 0.2]]])
@pytest.mark.parametrize('rank', [7, 4])
def test_lag_variance_is_the_trace_of_its_definition(P: list, rank: int) -> None:
    """Against the trace of its definition, for a singular P and (rank 4) a singular Σθ, whose
    Cholesky fails and which takes the direct product; exactly symmetric."""
    from wiener_mapping.filters.local import lag_variance
    rng = np.random.default_rng(18)
    b, k = 5, 7
    jac = rng.standard_normal((b, k, 2))
    delta = rng.standard_normal(k)
    a = rng.standard_normal((k, rank))
    sig = a @ a.T
    P = np.array(P)
    M = sig + np.outer(delta, delta)
    want = np.array([[np.trace(P @ jac[j].T @ M @ jac[i]) for j in range(b)] for i in range(b)])
    got = lag_variance(np.moveaxis(jac, -1, 0), delta, sig, P)        # (2, B, k) planes
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    assert np.array_equal(got, got.T)


@pytest.mark.parametrize('n', [0, 1, 2, 63, 64, 65, 128, 150])
def test_the_mirror_of_an_upper_triangle_is_exactly_symmetric(n: int) -> None:
    """``symmetric_from_upper`` (the ping's downdate and the lag's variance): the upper
    triangle of a Fortran-ordered matrix kept to the bit, mirrored over block edges and a
    ragged last block, whatever the lower triangle held."""
    from wiener_mapping.filters.joint import symmetric_from_upper
    rng = np.random.default_rng(n)
    U = np.asfortranarray(rng.standard_normal((n, n)))
    want = np.triu(U) + np.triu(U, 1).T
    got = symmetric_from_upper(U.copy(order='F'))
    assert got.flags.c_contiguous
    assert np.array_equal(got, want)


@pytest.mark.parametrize(('b', 'k'), [(5, 7), (1, 3), (1, 7), (4, 0)])
@pytest.mark.parametrize('zero_bump', [False, True])
def test_lag_variance_at_every_shape_and_a_bump_known_exactly(b: int, k: int,
                                                             zero_bump: bool) -> None:
    """``lag_variance`` by the Cholesky factor (k < 6B), by the direct product (k ≥ 6B) and
    with no bump (k = 0), also when a bump's variance is zero (a semi-definite Σθ whose
    Cholesky factor does not exist): the trace of its definition, finite and exactly
    symmetric."""
    from wiener_mapping.filters.local import lag_variance
    rng = np.random.default_rng(19)
    jac = rng.standard_normal((b, k, 2))
    delta = rng.standard_normal(k)
    a = rng.standard_normal((k, k))
    sig = a @ a.T + 0.1 * np.eye(k)
    if zero_bump and k:
        sig[0, :] = sig[:, 0] = 0.0
    P = np.array([[0.5, 0.1], [0.1, 0.3]])
    M = sig + np.outer(delta, delta)
    want = np.array([[np.trace(P @ jac[j].T @ M @ jac[i]) for j in range(b)] for i in range(b)])
    got = lag_variance(np.moveaxis(jac, -1, 0), delta, sig, P)
    assert got.shape == (b, b) and np.isfinite(got).all()
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    assert np.array_equal(got, got.T)
