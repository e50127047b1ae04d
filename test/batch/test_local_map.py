"""The local-model refinement (docs/refinement.md §10): its sparse linear algebra against dense
references, its behaviour on a simulated survey of a seabed drawn from the model, bad input
and cancellation."""

from __future__ import annotations

import math

import numpy as np
import pytest

import wiener_mapping.batch.local_map as lm
from wiener_mapping.batch.local_map import refine_local
from wiener_mapping.batch.smoother import RefineCancelled
from wiener_mapping.errors import EstimatorError, ValidationError
from wiener_mapping.models import FourierBasis
from wiener_mapping.models.local import LocalBasis
from wiener_mapping.record import Record, Soundings

MODEL = LocalBasis((0.0, 12.0, 0.0, 8.0), kernel='matern32', length_scale=4.0, relief_std=1.0)
Q = 0.01          # m²/s
R = 0.01          # m²


def _dense(diag: np.ndarray, sub: np.ndarray) -> np.ndarray:
    n, nb = diag.shape[0], diag.shape[1]
    a = np.zeros((nb * n, nb * n))
    for t in range(n):
        a[nb * t:nb * t + nb, nb * t:nb * t + nb] = diag[t]
    for t in range(n - 1):
        a[nb * (t + 1):nb * (t + 2), nb * t:nb * t + nb] = sub[t]
        a[nb * t:nb * t + nb, nb * (t + 1):nb * (t + 2)] = sub[t].T
    return a


@pytest.mark.parametrize('nb', [2, 3])
@pytest.mark.parametrize('n', [1, 2, 7])
def test_block_marginals_equal_the_dense_inverse(nb: int, n: int) -> None:
    rng = np.random.default_rng(10 * nb + n)
    x = rng.normal(size=(n, nb, nb))
    diag = x @ np.swapaxes(x, 1, 2) + 4.0 * nb * np.eye(nb)
    sub = rng.normal(size=(n - 1, nb, nb))
    inv = np.linalg.inv(_dense(diag, sub))
    ref = np.array([inv[nb * t:nb * t + nb, nb * t:nb * t + nb] for t in range(n)])
    got = lm._block_marginals(lm.block_tridiagonal_factor(diag, sub), nb)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-13)


#: Waypoints (m): three rows along x, then three columns along y across them (the crossings
#: are what make the path's drift observable against a map that is learned with it).
WAYPOINTS = np.array([[0.5, 1.0], [11.5, 1.0], [11.5, 4.0], [0.5, 4.0], [0.5, 7.0], [11.5, 7.0],
                      [10.0, 7.5], [10.0, 0.5], [6.0, 0.5], [6.0, 7.5], [2.0, 7.5], [2.0, 0.5]])


def _survey(seed: int, n: int = 400, speed: float = 0.6) -> tuple[Record, np.ndarray,
                                                                    np.ndarray]:
    """The waypoint survey at ``speed`` m/s, a depth every 0.2 s from θ drawn from the model's
    prior; the odometry is the nominal track (the truth adds the random walk of ``Q``)."""
    rng = np.random.default_rng(seed)
    dt = 0.2
    seg = np.hypot(*np.diff(WAYPOINTS, axis=0).T)
    arc = np.r_[0.0, np.cumsum(seg)]
    s = np.minimum(np.arange(n) * dt * speed, arc[-1])
    nominal = np.stack([np.interp(s, arc, WAYPOINTS[:, 0]), np.interp(s, arc, WAYPOINTS[:, 1])],
                       axis=1)
    odo = np.diff(nominal, axis=0)
    true = nominal[0] + np.vstack([np.zeros((1, 2)), np.cumsum(
        odo + math.sqrt(Q * dt) * rng.standard_normal((n - 1, 2)), axis=0)])
    theta = np.zeros(MODEL.size)
    theta[0] = 20.0
    theta[1:] = rng.standard_normal(MODEL.size - 1) * np.sqrt(MODEL.prior_variance[1:])
    depth = MODEL.features(true) @ theta + math.sqrt(R) * rng.standard_normal(n)
    disp = np.vstack([np.zeros((1, 2)), odo])
    rec = Record.create(disp, np.r_[0.0, np.full(n - 1, dt)], depth, np.full(n, R))
    return rec, true, theta


def _prior() -> tuple[np.ndarray, np.ndarray]:
    mean = np.zeros(MODEL.size)
    mean[0] = 20.0
    var = MODEL.prior_variance.copy()
    var[0] = 4.0
    return mean, var


def _refine(rec: Record, true: np.ndarray, **kw: object):
    mean, var = _prior()
    return refine_local(MODEL, rec, true[0], 1e-4 * np.eye(2), mean, var, Q * np.eye(2), **kw)


def test_normal_equations_solve_and_covariances_equal_the_dense_reference() -> None:
    """The sparse LU solve and the Schur-complement covariances against the dense inverse of
    the same linearized system (with the residual: 3 × 3 path blocks)."""
    rec, true, theta = _survey(1, n=120)
    mean, var = _prior()
    prior = lm._Prior(rec, true[0], 1e-4 * np.eye(2), Q * np.eye(2), 0.25, 2.0)
    design = lm._Design(MODEL, lm._trees(MODEL), true, theta)
    w = np.full(len(rec), 1.0 / R)
    ne = lm._Normal(prior, design, w, var[design.features])
    nb, t1 = prior.nb, len(rec)
    uu = _dense(ne.diag, prior.sub)
    border = ne.border.toarray()
    full = np.block([[uu, border], [border.T, ne.info_theta.toarray()]])
    z = rec.depths + np.einsum('ti,ti->t', design.grad, true)
    eta = np.concatenate([(prior.eta + ne.ju * (w * z)[:, None]).ravel(),
                          mean[design.features] / var[design.features] + design.phi.T @ (w * z)])
    ref = np.linalg.solve(full, eta)
    u, th = ne.solve(z, mean[design.features])
    np.testing.assert_allclose(np.concatenate([u.ravel(), th]), ref, rtol=0, atol=1e-8)
    inv = np.linalg.inv(full)
    sig, pos = ne.covariances()
    n = nb * t1
    np.testing.assert_allclose(sig, inv[n:, n:], rtol=0, atol=1e-10)
    ref_pos = np.array([inv[nb * t:nb * t + 2, nb * t:nb * t + 2] for t in range(t1)])
    np.testing.assert_allclose(pos, ref_pos, rtol=0, atol=1e-10)


def test_refinement_beats_dead_reckoning_and_is_consistent_on_a_model_seabed() -> None:
    """Seabed drawn from the model's prior, odometry without its noise, the residual as the
    refinement uses it on real seabeds: the refined path is closer to the truth than dead
    reckoning, the map explains most of the relief along the track, and the smoothed poses are
    consistent (median NEES of χ²₂ is 1.39; over 400 strongly correlated poses the median of
    one run is far from that — the drift is one slow error — so the bound is a factor of 3)."""
    for seed in (0, 1, 2):
        rec, true, theta = _survey(seed)
        est = _refine(rec, true, residual_std=0.5)
        # ended by its criteria, not the cap (most local refinements end on the line search:
        # the support cut's jumps, docs/refinement.md §11.3)
        assert est.stop in ('converged', 'line_search')
        dr = true[0] + np.cumsum(rec.displacements, axis=0)
        rmse = np.sqrt(np.mean(np.sum((est.states - true) ** 2, axis=1)))
        rmse_dr = np.sqrt(np.mean(np.sum((dr - true) ** 2, axis=1)))
        assert rmse < rmse_dr, (seed, rmse, rmse_dr)
        h_err = MODEL.features(true) @ (est.theta - theta)
        relief = MODEL.features(true)[:, 1:] @ theta[1:]
        assert np.sqrt(np.mean(h_err ** 2)) < 0.5 * np.std(relief)
        e = est.states - true
        nees = np.einsum('ti,ti->t', e, np.linalg.solve(est.states_cov, e[..., None])[..., 0])
        assert 1.39 / 3 < np.median(nees) < 1.39 * 3, (seed, np.median(nees))
        assert np.all(np.linalg.eigvalsh(est.states_cov) > 0.0)
        np.testing.assert_allclose(est.theta_cov, est.theta_cov.T)


def test_the_residual_and_the_stages_run_and_untouched_bumps_keep_their_prior() -> None:
    rec, true, _ = _survey(4, n=200)
    mean, var = _prior()
    for kw in ({'residual_std': 0.25}, {'coarse_to_fine': False}):
        est = _refine(rec, true, **kw)
        assert np.all(np.isfinite(est.theta)) and np.all(np.isfinite(est.states))
        # a bump far from every pose is untouched: prior mean, prior variance, no correlation
        far = np.flatnonzero(np.hypot(*(MODEL.centres - [12.0, 8.0]).T) > 8.0)
        far = far[np.min(np.hypot(*(MODEL.centres[far, None] - true[None]).transpose(2, 0, 1)),
                         axis=1) > 3.0 * MODEL.widths[far] + 2.0] + 1
        if far.size:
            np.testing.assert_array_equal(est.theta[far], mean[far])
            np.testing.assert_array_equal(np.diagonal(est.theta_cov)[far], var[far])


def test_bad_input_is_a_clear_error_and_cancellation_stops() -> None:
    rec, true, _ = _survey(5, n=60)
    mean, var = _prior()
    with pytest.raises(ValidationError, match='LocalBasis'):
        refine_local(FourierBasis.preset('thesis'), rec, true[0], np.eye(2), mean, var, Q)
    with pytest.raises(ValidationError, match='theta_var'):
        refine_local(MODEL, rec, true[0], np.eye(2), mean, np.zeros_like(var), Q)
    with pytest.raises(RefineCancelled):
        _refine(rec, true, should_stop=lambda: True)
    # depths of 10¹⁵⁵ m: the squared residuals overflow, an error with the reason, never NaN
    huge = Record.create(rec.displacements, rec.dts, np.full(len(rec), 1e155), rec.variances)
    with pytest.raises(EstimatorError, match='degenerate'):
        _refine(huge, true)


def test_map_variance_terms_are_the_gradient_and_curvature_of_the_map_variance() -> None:
    """``½ w_t φ_t(x)ᵀΣθφ_t(x)`` over the design's features: the value against the dense
    product, the gradient against central differences of the value (the bumps are smooth, so
    a 10⁻⁶ m step leaves an error of order 10⁻¹²), the Gauss–Newton Hessian ``w J_tᵀΣθJ_t``
    against central differences of the features, on a random SPD Σθ."""
    rng = np.random.default_rng(3)
    rec, true, theta = _survey(1, n=40)
    trees = lm._trees(MODEL)
    design = lm._Design(MODEL, trees, true, theta)
    a = rng.normal(size=(MODEL.size, MODEL.size))
    sig = a @ a.T / MODEL.size + np.eye(MODEL.size)
    w = rng.uniform(0.5, 2.0, size=len(rec))
    v, grad, hess = lm._map_variance_terms(design, sig, w, step=True)

    def dense(d: lm._Design) -> np.ndarray:
        out = np.zeros((len(rec), MODEL.size))
        out[:, d.features] = d.phi.toarray()
        return out

    phi = dense(design)
    np.testing.assert_allclose(v, np.einsum('ti,ij,tj->t', phi, sig, phi), rtol=1e-12)
    h = 1e-6
    num = np.zeros_like(grad)
    jac = np.zeros((len(rec), 2, MODEL.size))
    for i in range(2):
        step = np.zeros(2)
        step[i] = h
        vp = lm._map_variance_terms(lm._Design(MODEL, trees, true + step, theta), sig, w,
                                    step=False)[0]
        vm = lm._map_variance_terms(lm._Design(MODEL, trees, true - step, theta), sig, w,
                                    step=False)[0]
        num[:, i] = 0.5 * w * (vp - vm) / (2 * h)
        jac[:, i] = (dense(lm._Design(MODEL, trees, true + step, theta))
                     - dense(lm._Design(MODEL, trees, true - step, theta))) / (2 * h)
    np.testing.assert_allclose(grad, num, rtol=1e-5, atol=1e-8)
    ref = np.einsum('tik,kl,tjl->tij', jac, sig, jac) * w[:, None, None]
    np.testing.assert_allclose(hess, ref, rtol=1e-5, atol=1e-8)


def test_the_marginalized_map_does_not_slide_from_the_truth_as_the_joint_mode_does() -> None:
    """Started at the true path and map on a seabed drawn from the model (plain least squares,
    no residual), the joint mode slides away: path and map drift together, trading the map's
    prior term against the path (docs/refinement.md §10). Marginalizing the map removes that
    trade; what is left is the path's own posterior spread. Measured 0.23 against 0.37 m on
    this seed (0.32 against 0.53 m on seed 1, 0.26 against 0.61 m on seed 2); asserted: at
    most 0.8 of the joint mode's error."""
    for seed in (0,):
        rec, true, theta = _survey(seed)
        err = []
        for marginal in (False, True):
            est = _refine(rec, true, initial_states=true, initial_theta=theta, saturation=None,
                          marginal_map=marginal)
            assert np.all(np.isfinite(est.states)) and np.all(np.isfinite(est.theta_cov))
            err.append(np.sqrt(np.mean(np.sum((est.states - true) ** 2, axis=1))))
        assert err[1] < 0.8 * err[0], (seed, err)


def test_with_the_map_held_the_iteration_runs_until_the_path_has_converged() -> None:
    """A known map (θ's prior at the truth with a tiny variance): θ cannot move, so only the
    path's step can tell whether the Gauss–Newton iteration has converged. The default
    ``epsilon`` must give the same path as iterating to the cost tolerance (epsilon far below
    any step), not stop after the first iteration."""
    rec, true, theta = _survey(3, n=200)
    dr = true[0] + np.cumsum(rec.displacements, axis=0)
    var = np.full(MODEL.size, 1e-10)

    def refine(epsilon: float):
        return refine_local(MODEL, rec, true[0], 1e-4 * np.eye(2), theta, var, Q * np.eye(2),
                            initial_states=dr + 0.3, initial_theta=theta, epsilon=epsilon)

    default, tight = refine(1e-4), refine(1e-12)
    assert default.stop in ('converged', 'line_search') and default.iterations > 1
    # the converged paths agree to well below the default epsilon's scale (1e-4 m per step)
    assert np.max(np.abs(default.states - tight.states)) < 1e-3


#: Across-track beam offsets of the multibeam tests (m): a swath of ±1.5 m.
SWATH = np.linspace(-1.5, 1.5, 5)


def _pings(rec: Record, true: np.ndarray, theta: np.ndarray, seed: int) -> Soundings:
    """Every sample of ``rec`` as a ping of ``SWATH`` beams across the track (x offsets 0, y
    the swath), depths of the true seabed at the footprints with noise ``R``."""
    rng = np.random.default_rng(seed)
    n, b = len(rec), SWATH.size
    off = np.zeros((n * b, 2))
    off[:, 1] = np.tile(SWATH, n)
    samples = np.repeat(np.arange(n), b)
    depth = MODEL.features(true[samples] + off) @ theta \
        + math.sqrt(R) * rng.standard_normal(n * b)
    return Soundings.create(samples, depth, np.full(n * b, R), off, n)


def test_a_single_beam_record_is_the_one_beam_case_of_the_pings() -> None:
    """The record's own depths as soundings (one beam per sample, offset 0) give the same
    estimate bit for bit; each depth split into two beams of twice its variance (the same
    information) gives the same estimate through the per-beam sums (plain least squares: the
    robust weight's threshold depends on the variance), to rounding."""
    rec, true, _ = _survey(2, n=150)
    base = _refine(rec, true, residual_std=0.3)
    same = _refine(rec, true, residual_std=0.3, soundings=Soundings.of_record(rec))
    for f in ('theta', 'theta_cov', 'states', 'states_cov', 'weights'):
        np.testing.assert_array_equal(getattr(same, f), getattr(base, f))
    assert same.iterations == base.iterations
    n = len(rec)
    split = Soundings.create(np.repeat(np.arange(n), 2), np.repeat(rec.depths, 2),
                             np.repeat(2.0 * rec.variances, 2), np.zeros((2 * n, 2)), n)
    plain = _refine(rec, true, residual_std=0.3, saturation=None, max_iterations=5)
    two = _refine(rec, true, residual_std=0.3, saturation=None, max_iterations=5,
                  soundings=split)
    assert two.iterations == plain.iterations
    np.testing.assert_allclose(two.states, plain.states, rtol=0, atol=1e-9)
    np.testing.assert_allclose(two.theta, plain.theta, rtol=0, atol=1e-9)
    np.testing.assert_allclose(two.states_cov, plain.states_cov, rtol=0, atol=1e-12)


def test_ping_normal_equations_equal_the_dense_reference() -> None:
    """With several beams per sample the sparse solve and the covariances equal the dense
    inverse of ``Λ0 + Jᵀ W J`` built row by row from each beam's regressors ``[g_i; 1]`` on
    its sample's ``u_t`` and ``φ_i`` on θ."""
    rec, true, theta = _survey(1, n=60)
    snd = _pings(rec, true, theta, 1)
    mean, var = _prior()
    prior = lm._Prior(rec, true[0], 1e-4 * np.eye(2), Q * np.eye(2), 0.25, 2.0)
    design = lm._Design(MODEL, lm._trees(MODEL), true, theta, snd)
    nbeam = len(snd)
    w = np.random.default_rng(4).uniform(0.5, 1.0, nbeam) / R
    ne = lm._Normal(prior, design, w, var[design.features])
    nb, t1 = prior.nb, len(rec)
    jac = np.zeros((nbeam, nb * t1))
    for i, t in enumerate(snd.samples):
        jac[i, nb * t:nb * t + 2] = design.grad[i]
        jac[i, nb * t + 2] = 1.0
    jj = np.hstack([jac, design.phi.toarray()])
    full = jj.T @ (w[:, None] * jj)
    full[:nb * t1, :nb * t1] += _dense(prior.diag, prior.sub)
    nf = design.features.size
    full[nb * t1:, nb * t1:] += np.diag(1.0 / var[design.features])
    z = snd.depths + np.einsum('ti,ti->t', design.grad, true[snd.samples])
    eta = jj.T @ (w * z)
    eta[:nb * t1] += prior.eta.ravel()
    eta[nb * t1:] += mean[design.features] / var[design.features]
    ref = np.linalg.solve(full, eta)
    u, th = ne.solve(z, mean[design.features])
    np.testing.assert_allclose(np.concatenate([u.ravel(), th]), ref, rtol=0, atol=1e-8)
    inv = np.linalg.inv(full)
    sig, pos = ne.covariances()
    assert sig.shape == (nf, nf)
    np.testing.assert_allclose(sig, inv[nb * t1:, nb * t1:], rtol=0, atol=1e-10)
    ref_pos = np.array([inv[nb * t:nb * t + 2, nb * t:nb * t + 2] for t in range(t1)])
    np.testing.assert_allclose(pos, ref_pos, rtol=0, atol=1e-10)


def test_pings_refine_path_and_map_better_than_their_nadir_beams() -> None:
    """The same surveys sounded by a 5-beam swath: refined from all beams the path and the map
    along the swath are closer to the truth than refined from the nadir beam alone (five times
    the depths, over a swath wider than the finest bumps), and the smoothed poses consistent
    (median NEES of χ²₂ 1.39, within a factor of 3 as in the single-beam test). The depths are
    the model's, without an along-track residual, and so is the refinement (with a residual
    the data do not have, σ_b 0.3 m, the ping's shared residual soaks up relief and the joint
    mode's slide leaves the poses overconfident: median NEES 8 on seed 0)."""
    for seed in (0, 1):
        rec, true, theta = _survey(seed, n=300)
        snd = _pings(rec, true, theta, 10 + seed)
        centre = snd.offsets[:, 1] == 0.0
        nadir = Record.create(rec.displacements, rec.dts, snd.depths[centre], rec.variances)
        one = _refine(nadir, true)
        many = _refine(rec, true, soundings=snd)
        assert many.stop != 'max_iterations' and many.weights.shape == (len(snd),)
        pts = true[snd.samples] + snd.offsets

        def errors(est) -> tuple[float, float]:
            path = np.sqrt(np.mean(np.sum((est.states - true) ** 2, axis=1)))
            return path, np.sqrt(np.mean((MODEL.features(pts) @ (est.theta - theta)) ** 2))
        (p1, m1), (pm, mm) = errors(one), errors(many)
        assert pm < p1 and mm < m1, (seed, p1, pm, m1, mm)
        e = many.states - true
        nees = np.einsum('ti,ti->t', e, np.linalg.solve(many.states_cov, e[..., None])[..., 0])
        assert 1.39 / 3 < np.median(nees) < 1.39 * 3, (seed, np.median(nees))


def test_soundings_are_validated() -> None:
    rec, true, _ = _survey(5, n=20)
    n = len(rec)
    with pytest.raises(ValidationError, match='every'):
        Soundings.create(np.arange(n - 1), np.zeros(n - 1), np.ones(n - 1),
                         np.zeros((n - 1, 2)), n)
    with pytest.raises(ValidationError, match='non-decreasing'):
        Soundings.create(np.arange(n)[::-1], np.zeros(n), np.ones(n), np.zeros((n, 2)), n)
    with pytest.raises(ValidationError, match='positive'):
        Soundings.create(np.arange(n), np.zeros(n), np.zeros(n), np.zeros((n, 2)), n)
    with pytest.raises(ValidationError, match='every'):
        _refine(rec, true, soundings=Soundings(np.arange(n + 1), np.zeros(n + 1),
                                               np.ones(n + 1), np.zeros((n + 1, 2))))


def _ping_covariance(snd: Soundings, r: np.ndarray, rho: np.ndarray, sb2: float, lam: float
                     ) -> np.ndarray:
    """``blockdiag_t C_t`` built entry by entry: ``r_i`` on the diagonal, ``σ_b²(exp(−|o_i −
    o_j|/λ) − ρ_iρ_j)`` between two beams of one sample, 0 between samples."""
    n = len(snd)
    c = np.zeros((n, n))
    for i in range(n):
        for j in range(n):
            if i == j:
                c[i, j] = r[i]
            elif snd.samples[i] == snd.samples[j]:
                d = math.hypot(*(snd.offsets[i] - snd.offsets[j]))
                c[i, j] = sb2 * (math.exp(-d / lam) - rho[i] * rho[j])
    return c


def test_whitened_ping_normal_equations_equal_the_dense_gls() -> None:
    """Each ping's rows whitened by the Cholesky factor of its ``C_t`` give the normal
    equations, the solution and the covariances of the dense generalized least squares
    ``Λ0 + JᵀC⁻¹J`` with ``C`` built entry by entry, and the whitened residuals' squared norm is
    ``eᵀC⁻¹e``, to rounding (docs/refinement.md §11.2)."""
    rec, true, theta = _survey(1, n=40)
    snd = _pings(rec, true, theta, 1)
    mean, var = _prior()
    sb, lam = 0.3, 2.0
    rho = np.exp(-np.hypot(snd.offsets[:, 0], snd.offsets[:, 1]) / lam)
    r = snd.variances + sb * sb * (1.0 - rho * rho)
    cov = _ping_covariance(snd, r, rho, sb * sb, lam)
    wh = lm._whitening(snd, r, rho, sb * sb, lam)
    np.testing.assert_allclose(wh.toarray() @ cov @ wh.toarray().T, np.eye(len(snd)),
                               rtol=0, atol=1e-11)
    prior = lm._Prior(rec, true[0], 1e-4 * np.eye(2), Q * np.eye(2), sb, lam)
    trees = lm._trees(MODEL)
    raw = lm._Design(MODEL, trees, true, theta, snd, rho)
    design = lm._Design(MODEL, trees, true, theta, snd, wh @ rho, wh)
    np.testing.assert_array_equal(design.features, raw.features)
    nbeam, nb, t1 = len(snd), prior.nb, len(rec)
    ne = lm._Normal(prior, design, np.ones(nbeam), var[design.features])
    jac = np.zeros((nbeam, nb * t1))
    for i, t in enumerate(snd.samples):
        jac[i, nb * t:nb * t + 2] = raw.grad[i]
        jac[i, nb * t + 2] = rho[i]
    jj = np.hstack([jac, raw.phi.toarray()])
    cinv = np.linalg.inv(cov)
    full = jj.T @ cinv @ jj
    full[:nb * t1, :nb * t1] += _dense(prior.diag, prior.sub)
    full[nb * t1:, nb * t1:] += np.diag(1.0 / var[design.features])
    got = np.block([[_dense(ne.diag, prior.sub), ne.border.toarray()],
                    [ne.border.toarray().T, ne.info_theta.toarray()]])
    np.testing.assert_allclose(got, full, rtol=1e-10, atol=1e-8)
    z = snd.depths + np.einsum('ti,ti->t', raw.grad, true[snd.samples])
    eta = jj.T @ cinv @ z
    eta[:nb * t1] += prior.eta.ravel()
    eta[nb * t1:] += mean[design.features] / var[design.features]
    ref = np.linalg.solve(full, eta)
    u, th = ne.solve(wh @ z, mean[design.features])
    np.testing.assert_allclose(np.concatenate([u.ravel(), th]), ref, rtol=0, atol=1e-8)
    inv = np.linalg.inv(full)
    sig, pos = ne.covariances()
    np.testing.assert_allclose(sig, inv[nb * t1:, nb * t1:], rtol=0, atol=1e-10)
    ref_pos = np.array([inv[nb * t:nb * t + 2, nb * t:nb * t + 2] for t in range(t1)])
    np.testing.assert_allclose(pos, ref_pos, rtol=0, atol=1e-10)
    ub = np.zeros((t1, nb))
    ub[:, :2] = true
    ub[:, 2] = np.random.default_rng(3).normal(0.0, sb, t1)
    e = lm._residuals(raw, snd.depths, ub)
    ew = lm._residuals(design, wh @ snd.depths, ub)
    assert float(ew @ ew) == pytest.approx(float(e @ cinv @ e), rel=1e-10)


def test_beams_at_one_footprint_count_as_one_depth() -> None:
    """A ping of B beams all at the same footprint carries one depth's information: with the
    beams' residual correlated within the ping, ``C_t = r I + σ_b²(1 − ρ²) 11ᵀ``, the refinement
    equals that of one beam there with the mean depth and its own variance ``r/B`` (to which
    the refinement adds ``σ_b²(1 − ρ²)``), to rounding. Treated as independent (the model
    before docs/refinement.md §11.2) the same ping carried ``B/(r + σ_b²(1 − ρ²))``, here 7
    times ``1/(r/B + σ_b²(1 − ρ²))``, and the poses' covariances were far smaller."""
    rec, true, theta = _survey(3, n=150)
    n, b, sb, lam = len(rec), 8, 0.3, 2.0
    off = np.array([0.0, 1.0])
    rng = np.random.default_rng(30)
    samples = np.repeat(np.arange(n), b)
    depth = MODEL.features(true[samples] + off) @ theta + math.sqrt(R) * rng.standard_normal(n * b)
    ping = Soundings.create(samples, depth, np.full(n * b, R), np.tile(off, (n * b, 1)), n)
    one = Soundings.create(np.arange(n), depth.reshape(n, b).mean(axis=1), np.full(n, R / b),
                           np.tile(off, (n, 1)), n)
    kw = {'residual_std': sb, 'residual_length': lam, 'saturation': None, 'max_iterations': 5}
    many = _refine(rec, true, soundings=ping, **kw)
    single = _refine(rec, true, soundings=one, **kw)
    assert many.iterations == single.iterations
    np.testing.assert_allclose(many.states, single.states, rtol=0, atol=1e-8)
    np.testing.assert_allclose(many.theta, single.theta, rtol=0, atol=1e-8)
    np.testing.assert_allclose(many.states_cov, single.states_cov, rtol=1e-8, atol=1e-12)


def test_the_marginalized_map_refuses_correlated_beams() -> None:
    rec, true, theta = _survey(1, n=20)
    snd = _pings(rec, true, theta, 1)
    with pytest.raises(ValidationError, match='marginal_map'):
        _refine(rec, true, soundings=snd, residual_std=0.3, marginal_map=True)


def test_the_estimate_says_why_the_iteration_stopped(monkeypatch: pytest.MonkeyPatch) -> None:
    """``stop`` tells a converged iteration from one the cap ended and from one whose line
    search found no fraction of the step that decreased the cost (docs/refinement.md §10):
    only the first is ``converged``. The failed search keeps the last accepted iterate (here
    the start, the search offered no fraction at all) and still gives finite, positive
    definite covariances."""
    rec, true, _ = _survey(2, n=150)
    done = _refine(rec, true, epsilon=0.2)
    assert done.stop == 'converged' and done.converged and done.step_norms[-1] < 0.2
    capped = _refine(rec, true, max_iterations=1)
    assert capped.stop == 'max_iterations' and not capped.converged
    assert capped.iterations == 1
    monkeypatch.setattr(lm, '_LINE_SEARCH', ())
    failed = _refine(rec, true, initial_states=true)
    assert failed.stop == 'line_search' and not failed.converged
    assert failed.iterations == 1 and failed.step_norms.tolist() == [0.0]
    np.testing.assert_array_equal(failed.states, true)
    assert np.linalg.eigvalsh(failed.states_cov).min() > 0.0


def test_the_whitening_cut_changes_the_refinement_by_rounding_only(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Entries of a ping's ``L_t⁻¹`` below ``_WHITEN_DROP`` of their row's diagonal are left
    out (docs/refinement.md §11.3): with 24 beams over a 16 m swath (λ 2 m) that drops about half
    each factor's entries, and the refinement equals the one with the whole factor to far below
    the estimate's own scale."""
    rec, true, theta = _survey(4, n=80)
    n, b = len(rec), 24
    rng = np.random.default_rng(41)
    off = np.stack([np.zeros(b), np.linspace(-8.0, 8.0, b)], axis=1)
    samples = np.repeat(np.arange(n), b)
    offsets = np.tile(off, (n, 1))
    depth = MODEL.features(true[samples] + offsets) @ theta \
        + math.sqrt(R) * rng.standard_normal(n * b)
    snd = Soundings.create(samples, depth, np.full(n * b, R), offsets, n)
    sb, lam = 0.3, 2.0
    rho = np.exp(-np.hypot(offsets[:, 0], offsets[:, 1]) / lam)
    r = snd.variances + sb * sb * (1.0 - rho * rho)
    cut = lm._whitening(snd, r, rho, sb * sb, lam)
    kw = {'residual_std': sb, 'residual_length': lam, 'soundings': snd, 'max_iterations': 6}
    got = _refine(rec, true, **kw)
    monkeypatch.setattr(lm, '_WHITEN_DROP', 0.0)
    whole = lm._whitening(snd, r, rho, sb * sb, lam)
    assert cut.nnz < 0.6 * whole.nnz
    ref = _refine(rec, true, **kw)
    assert got.iterations == ref.iterations
    np.testing.assert_allclose(got.states, ref.states, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.theta, ref.theta, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got.states_cov, ref.states_cov, rtol=1e-8, atol=0)


class _NoPrior:
    """A prior of zero cost: the robust loss's part of ``_cost`` alone."""

    @staticmethod
    def cost(u: np.ndarray) -> float:
        return 0.0


@pytest.mark.parametrize('kappa', [1.0, 2.0, 3.5])
def test_the_line_search_cost_has_the_gradient_of_the_weighted_normal_equations(kappa):
    """The weighted Gauss–Newton step minimizes ``½ Σ w_t e_t²/r_t`` locally, whose gradient
    in ``e_t`` is ``w_t e_t / r_t``; the cost the line search evaluates must have the same
    gradient, or the step is not aimed at it (docs/refinement.md §10). Central differences of
    ``_cost`` in each residual against ``_weights(e) e / r``, inside and beyond κ (a Huber
    loss, linear beyond κ, fails beyond it: its derivative there is ``κ/√r``, not
    ``κ² √r / e``); the loss is continuous at κ."""
    rng = np.random.default_rng(7)
    r = rng.uniform(0.01, 0.5, 40)
    e = rng.normal(0.0, 1.0, 40) * np.sqrt(r) * rng.choice([0.5, 3.0, 20.0], 40)
    empty = np.zeros(0)
    h = 1e-6 * np.sqrt(r)
    grad = np.empty_like(e)
    for i in range(e.size):
        ep, em = e.copy(), e.copy()
        ep[i] += h[i]
        em[i] -= h[i]
        grad[i] = (lm._cost(_NoPrior, empty, empty, empty, empty, ep, r, kappa)
                   - lm._cost(_NoPrior, empty, empty, empty, empty, em, r, kappa)) / (2 * h[i])
    want = lm._weights(e, r, kappa) * e / r
    assert np.sum(np.abs(e) / np.sqrt(r) > kappa) >= 10      # the tail is exercised
    np.testing.assert_allclose(grad, want, rtol=1e-5, atol=1e-8 * np.max(np.abs(want)))
    at = np.sqrt(r[:1]) * kappa * np.array([1 - 1e-12])
    above = np.sqrt(r[:1]) * kappa * np.array([1 + 1e-12])
    assert math.isclose(lm._cost(_NoPrior, empty, empty, empty, empty, at, r[:1], kappa),
                        lm._cost(_NoPrior, empty, empty, empty, empty, above, r[:1], kappa),
                        rel_tol=1e-9)
