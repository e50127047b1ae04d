"""The local filter's vector update of a multibeam ping (docs/multibeam.md §3, §7.2, §8) and
the joint filter's on the Hilbert-space GP."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from wiener_mapping.errors import ValidationError
from wiener_mapping.filters import FilterPrior, JointFilter
from wiener_mapping.filters.local import FIXED, LocalJointFilter
from wiener_mapping.models.hilbert import HilbertGP
from wiener_mapping.models.local import SUPPORT_WIDTHS, LocalBasis

R = 0.01
Q = 0.01
MODEL = LocalBasis((0.0, 40.0, 0.0, 40.0), 'matern32', 6.0, 1.5)


def _truth(model: object, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    theta = rng.standard_normal(model.size) * np.sqrt(model.prior_variance)  # type: ignore[attr-defined]
    theta[0] = 40.0
    return theta


def _state(filt: LocalJointFilter, x0=(15.0, 12.0), p=0.05):
    mean, var = MODEL.prior(40.0, 0.5)
    mean[0] = 40.0
    return filt.initial(FilterPrior(mean, var, np.array(x0), p * np.eye(2)))


def _swath(b: int, half: float = 8.0) -> np.ndarray:
    return np.stack([np.zeros(b), np.linspace(-half, half, b)], axis=1)


@pytest.mark.parametrize('linearization', ['point', 'gaussian'])
@pytest.mark.parametrize('residual', [0.0, 0.2])
@pytest.mark.parametrize('lag', [0.0, 2.0])
def test_one_beam_at_nadir_equals_the_single_point_update(linearization: str,
                                                          residual: float, lag: float) -> None:
    # lag 2 s: after 5 s the position's Jacobian comes from a map of 2–2.5 s ago
    filt = LocalJointFilter(MODEL, Q, R, residual_std=residual, linearization=linearization,
                            saturation=2.0, jacobian_lag=lag)
    state = _state(filt)
    # a few updates first, so that x, b and θ are correlated
    theta = _truth(MODEL, 1)
    for k in range(5):
        state = filt.predict(state, [0.5, 0.0], 1.0)
        state, _ = filt.update(state, float(MODEL.features(state.position) @ theta) + 0.05 * k)
    y = float(MODEL.features(state.position + [0.3, 0.1]) @ theta)
    a, ia = filt.update(state, y)
    b, ib = filt.update_points(state, [y], np.zeros((1, 2)))
    assert a.tiles == b.tiles
    np.testing.assert_allclose(b.mean, a.mean, rtol=0, atol=1e-10)
    np.testing.assert_allclose(b.cov, a.cov, rtol=0, atol=1e-10)
    assert float(ib.innovation[0]) == pytest.approx(float(ia.innovation), abs=1e-10)
    assert float(ib.innovation_var[0]) == pytest.approx(float(ia.innovation_var), rel=1e-10)


def test_the_active_tiles_cover_the_whole_swath() -> None:
    filt = LocalJointFilter(MODEL, Q, R)
    state = _state(filt, p=1e-4)
    offsets = _swath(64, 12.0)
    y = np.full(64, 40.0)
    new, _ = filt.update_points(state, y, offsets)
    assert len(new.tiles) > len(state.tiles)
    active = set(new.features.tolist())
    pts = new.position + offsets
    d = np.hypot(*(MODEL.centres[:, None, :] - pts[None, :, :]).transpose(2, 0, 1)).min(axis=1)
    # every bump within its support of any footprint is in the state
    reach = np.flatnonzero(d <= SUPPORT_WIDTHS * MODEL.widths) + 1
    assert set(reach.tolist()) <= active
    assert np.all(np.isfinite(new.mean))
    np.testing.assert_allclose(new.cov, new.cov.T, atol=1e-12)
    assert np.linalg.eigvalsh(new.cov).min() > 0.0


def test_a_ping_maps_and_localizes_better_than_its_nadir_beam() -> None:
    """Along one 20 m line with a position error, 32 beams over a 16 m swath end with a smaller
    position error and a smaller map error over the swath than the nadir beam alone."""
    theta = _truth(MODEL, 7)
    rng = np.random.default_rng(3)
    results = {}
    for beams in (1, 32):
        filt = LocalJointFilter(MODEL, Q, R, residual_std=0.0, saturation=2.0)
        state = _state(filt, x0=(8.0, 20.0), p=1.0)
        truth = np.array([8.0, 20.0]) + rng.standard_normal(2)
        offsets = _swath(beams) if beams > 1 else np.zeros((1, 2))
        noise = np.random.default_rng(11)
        for _ in range(25):
            y = MODEL.features(truth + offsets) @ theta + math.sqrt(R) * noise.standard_normal(beams)
            state, _ = filt.update_points(state, y, offsets)
            truth = truth + [0.5, 0.0]
            state = filt.predict(state, [0.5, 0.0], 1.0)
        gx, gy = np.meshgrid(np.arange(8.0, 20.0, 0.5), np.arange(14.0, 26.0, 0.5))
        pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
        h = MODEL.features(pts)
        map_rmse = float(np.sqrt(np.mean((h @ filt.map_mean(state) - h @ theta) ** 2)))
        results[beams] = (float(np.hypot(*(state.position - truth))), map_rmse)
        assert np.linalg.eigvalsh(state.cov).min() > 0.0
    assert results[32][0] < results[1][0]
    assert results[32][1] < 0.5 * results[1][1]


def test_hsgp_joint_filter_updates_a_ping() -> None:
    """The joint filter on the Hilbert-space GP: one beam at nadir equals its single update,
    and a ping over a known map leaves a finite, symmetric, positive-definite state with a
    smaller position covariance than the nadir beam's."""
    model = HilbertGP((0.0, 30.0, 0.0, 30.0), 'matern32', 6.0, 1.5)
    theta = _truth(model, 2)
    filt = JointFilter(model, Q, R, saturation=2.0)
    state = filt.initial(FilterPrior(theta, 1e-4 * np.eye(model.size), np.array([12.0, 14.0]),
                                     0.2 * np.eye(2)))
    y0 = float(model.features(np.array([12.3, 13.8])) @ theta)
    a, _ = filt.update(state, y0)
    b, _ = filt.update_points(state, [y0], np.zeros((1, 2)))
    np.testing.assert_allclose(b.mean, a.mean, atol=1e-10)
    np.testing.assert_allclose(b.cov, a.cov, atol=1e-10)
    offsets = _swath(32)
    c, info = filt.update_points(state, model.features(np.array([12.3, 13.8]) + offsets) @ theta,
                                 offsets)
    assert np.all(np.isfinite(c.mean)) and np.all(np.isfinite(info.innovation_var))
    np.testing.assert_allclose(c.cov, c.cov.T, atol=1e-12)
    assert np.linalg.eigvalsh(c.cov).min() > 0.0
    assert np.trace(c.cov[:2, :2]) < np.trace(a.cov[:2, :2])


@pytest.mark.parametrize('residual', [0.0, 0.2])
@pytest.mark.parametrize('lag', [0.0, 2.0])
def test_the_blurred_jacobian_at_a_vanishing_spread_is_the_point_update(residual: float,
                                                                        lag: float) -> None:
    """``blur_jacobian`` averages the gradients over N(m, P): for P → 0 it is the point update
    (the relative change is of order P / w², 1e-12 here)."""
    theta = _truth(MODEL, 2)
    offsets = _swath(16)
    runs = []
    for blur in (False, True):
        filt = LocalJointFilter(MODEL, Q, R, residual_std=residual, saturation=2.0,
                                jacobian_lag=lag, blur_jacobian=blur)
        state = _state(filt, p=1e-12)
        y = MODEL.features(state.position + [0.2, 0.1] + offsets) @ theta
        runs.append(filt.update_points(state, y, offsets)[0])
    np.testing.assert_allclose(runs[1].mean, runs[0].mean, rtol=0, atol=1e-9)
    np.testing.assert_allclose(runs[1].cov, runs[0].cov, rtol=0, atol=1e-9)


def test_the_blurred_jacobian_is_the_point_gradient_averaged_over_the_position() -> None:
    """The gradients the blurred ping update takes (docs/multibeam.md §14): those of
    :class:`BumpPointSet` at N(m, P), the Monte Carlo mean of the point gradients at m + ξ,
    ξ ~ N(0, P), within 5 standard errors of that mean."""
    from wiener_mapping.models.pointset import BumpPointSet
    rng = np.random.default_rng(5)
    theta = _truth(MODEL, 3)
    m, offsets = np.array([15.0, 12.0]), _swath(8, 4.0)
    P = np.array([[0.8, 0.2], [0.2, 0.5]])
    near = np.flatnonzero(np.hypot(*(MODEL.centres - m).T) < 12.0)
    c, w2 = MODEL.centres[near], MODEL.widths[near] ** 2
    th = np.concatenate(([theta[0]], theta[near + 1]))
    want = BumpPointSet(c, w2, m, P, offsets, pairs=False).depth_gradients(th)      # (B, 2)
    xi = rng.multivariate_normal(np.zeros(2), P, size=4000)
    zero = np.zeros((2, 2))
    g = np.array([BumpPointSet(c, w2, m + d, zero, offsets, pairs=False).depth_gradients(th)
                  for d in xi])                                                      # (n, B, 2)
    se = g.std(axis=0) / math.sqrt(len(xi))
    assert np.all(np.abs(g.mean(axis=0) - want) <= 5.0 * se + 1e-12)
    # and the blur matters at this spread: the average is not the gradient at m
    at_m = BumpPointSet(c, w2, m, zero, offsets, pairs=False).depth_gradients(th)
    assert np.abs(at_m - want).max() > 10.0 * se.max()


def test_a_matern_residual_lets_a_denser_swath_add_less() -> None:
    """``residual_kernel='matern32'`` (docs/multibeam.md §15.2): at one beam at nadir it is the
    single-point update (k(0) = 1, no residual of the beam's own); over a swath its smooth
    correlation makes 4× the beams on the same swath shrink the position's variance by less
    than the exponential's does, and the ping's covariance stays exactly symmetric."""
    theta = _truth(MODEL, 4)
    shrink = {}
    for kernel in ('exponential', 'matern32'):
        filt = LocalJointFilter(MODEL, Q, R, residual_std=0.5, residual_kernel=kernel,
                                saturation=2.0)
        # the map known (a flat prior mean has no gradient to tell the position)
        state = filt.initial(FilterPrior(theta, np.full(MODEL.size, 1e-4), np.array([15.0, 12.0]),
                                         0.5 * np.eye(2)))
        y = float(MODEL.features(state.position + [0.2, 0.1]) @ theta)
        a, _ = filt.update(state, y)
        b, _ = filt.update_points(state, [y], np.zeros((1, 2)))
        np.testing.assert_allclose(b.cov, a.cov, rtol=0, atol=1e-10)
        det = []
        for beams in (16, 64):
            offsets = _swath(beams, 6.0)
            ys = MODEL.features(state.position + [0.2, 0.1] + offsets) @ theta
            new, _ = filt.update_points(state, ys, offsets)
            assert np.array_equal(new.cov, new.cov.T)
            det.append(np.linalg.det(new.cov[:2, :2]))
        shrink[kernel] = det[0] / det[1]        # > 1: the denser swath told more
    assert shrink['matern32'] < shrink['exponential']


def test_an_unknown_residual_kernel_is_refused() -> None:
    with pytest.raises(ValidationError, match='residual_kernel'):
        LocalJointFilter(MODEL, Q, R, residual_kernel='gaussian')


def test_a_residual_of_each_beams_own_adds_its_variance_to_every_beam() -> None:
    """``residual_beam_std`` σ_n (docs/multibeam.md §15.3): every beam's predicted variance
    grows by σ_n² and nothing else in the moments moves; the single-point update ignores it."""
    theta = _truth(MODEL, 6)
    offsets = _swath(12, 6.0)
    out = []
    for sn in (0.0, 0.3):
        filt = LocalJointFilter(MODEL, Q, R, residual_std=0.5, saturation=2.0,
                                residual_beam_std=sn)
        state = _state(filt)
        ys = MODEL.features(state.position + [0.2, 0.1] + offsets) @ theta
        out.append((filt.update_points(state, ys, offsets)[1],
                    filt.update(state, float(ys[6]))[0]))
    (i0, one0), (i1, one1) = out
    np.testing.assert_allclose(i1.innovation_var - i0.innovation_var, 0.09, rtol=1e-9)
    np.testing.assert_allclose(i1.innovation, i0.innovation, rtol=0, atol=1e-12)
    assert np.array_equal(one1.cov, one0.cov)
    with pytest.raises(ValidationError, match='residual_beam_std'):
        LocalJointFilter(MODEL, Q, R, residual_beam_std=-1.0)


@pytest.mark.parametrize('order', ['C', 'F'])
def test_a_ping_leaves_the_state_it_was_given_unchanged(order: str) -> None:
    """The ping update (a symmetric rank-B downdate written by the BLAS into a matrix it is
    handed) returns a new covariance: the mean and covariance passed in, writable and in
    either memory order, keep every bit, for the local filter (lag, residual, blur) and the
    joint filter; the result is that of the filter's own read-only state."""
    theta = _truth(MODEL, 7)
    filt = LocalJointFilter(MODEL, Q, R, residual_std=0.3, saturation=2.0, jacobian_lag=2.0,
                            blur_jacobian=True)
    state = _state(filt)
    for k in range(3):
        state = filt.predict(state, [0.5, 0.0], 1.0)
        state, _ = filt.update(state, float(MODEL.features(state.position) @ theta))
    offsets = _swath(24, 6.0)
    ys = MODEL.features(state.position + [0.2, 0.1] + offsets) @ theta
    # a ping over tiles already active, so that the state's arrays reach the update as given
    state, _ = filt.update_points(state, ys, offsets)
    given = replace(state, mean=state.mean.copy(), cov=np.array(state.cov, order=order))
    mean0, cov0 = given.mean.copy(), given.cov.copy()
    new, _ = filt.update_points(given, ys, offsets)
    assert new.features.size == given.features.size
    assert np.array_equal(given.mean, mean0) and np.array_equal(given.cov, cov0)
    assert not np.shares_memory(new.cov, given.cov)
    assert np.array_equal(new.cov, new.cov.T)
    # and the memory order of the covariance given changes no bit of the result
    ref, _ = filt.update_points(state, ys, offsets)
    assert np.array_equal(new.mean, ref.mean) and np.array_equal(new.cov, ref.cov)

    model = HilbertGP((0.0, 30.0, 0.0, 30.0), 'matern32', 6.0, 1.5)
    th = _truth(model, 8)
    jf = JointFilter(model, Q, R, saturation=2.0)
    js = jf.initial(FilterPrior(th, 1e-2 * np.eye(model.size), np.array([12.0, 14.0]),
                                0.2 * np.eye(2)))
    js = replace(js, mean=js.mean.copy(), cov=np.array(js.cov, order=order))
    mean0, cov0 = js.mean.copy(), js.cov.copy()
    off = _swath(16, 6.0)
    new, _ = jf.update_points(js, model.features(np.array([12.3, 13.8]) + off) @ th, off)
    assert np.array_equal(js.mean, mean0) and np.array_equal(js.cov, cov0)
    assert np.array_equal(new.cov, new.cov.T)


def test_a_ping_with_no_bump_in_reach_tells_nothing_of_the_position() -> None:
    """A swath off the map (no bump within reach, the lag's variance over an empty block):
    finite, exactly symmetric, and the position's mean and covariance as predicted."""
    filt = LocalJointFilter(MODEL, Q, R, residual_std=0.3, saturation=2.0, jacobian_lag=2.0,
                            blur_jacobian=True)
    state = filt.predict(_state(filt, x0=(-30.0, -30.0)), [0.5, 0.1], 1.0)
    offsets = _swath(12, 3.0)
    new, info = filt.update_points(state, np.full(12, 41.0), offsets)
    assert np.isfinite(new.cov).all() and np.isfinite(info.innovation_var).all()
    assert np.array_equal(new.cov, new.cov.T)
    np.testing.assert_allclose(new.mean[:2], state.mean[:2], rtol=0, atol=1e-12)
    np.testing.assert_allclose(new.cov[:2, :2], state.cov[:2, :2], rtol=0, atol=1e-12)
    d0 = FIXED - 1                  # [x; b; d0; θ]: the depths still tell d0
    assert new.cov[d0, d0] < state.cov[d0, d0]


def test_a_ping_whose_every_beam_is_gated_leaves_the_state() -> None:
    """A gate without saturation that removes every beam of a ping: the state as activated
    (the swath's tiles already active: the state given), each beam reported as not accepted."""
    theta = _truth(MODEL, 9)
    filt = LocalJointFilter(MODEL, Q, R, residual_std=0.3, gate=3.0, jacobian_lag=2.0)
    state = filt.predict(_state(filt), [0.5, 0.0], 1.0)
    offsets = _swath(6, 4.0)
    ys = MODEL.features(state.position + offsets) @ theta
    state, _ = filt.update_points(state, ys, offsets)
    new, info = filt.update_points(state, ys + 50.0, offsets)
    assert not np.asarray(info.accepted).any()
    assert np.array_equal(new.mean, state.mean) and np.array_equal(new.cov, state.cov)
