"""The same suite for every registered online filter, through the registry and the interface
(wiener_mapping.filters.base.OnlineFilter, docs/architecture.md §2)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from wiener_mapping.errors import ValidationError
from wiener_mapping.filters import FILTERS, FilterPrior, OnlineFilter, make_filter
from wiener_mapping.filters.points import PingErrors
from wiener_mapping.models import FourierBasis, UniformPrior
from wiener_mapping.models.hilbert import HilbertGP
from wiener_mapping_sim.survey import ThesisDesign, multisine_input

BASIS = FourierBasis.preset('thesis')
NAMES = sorted(FILTERS)
#: Options per filter: few particles keep the suite fast; the moment filters with their gates.
OPTIONS: dict[str, dict[str, object]] = {
    'thesis': {'gate': 6.0},
    'joint': {'gate': 4.0, 'saturation': 2.0},
    'rbpf': {'particles': 48},
    'dual_bpf_kf': {'particles': 48},
}
#: docs/model.md §7's example box for the thesis frequencies: 40 m mean depth, metre-scale relief.
MILD = UniformPrior.from_bounds([35.0] + [0.2] * 10, [45.0] + [0.8] * 10, 11)


def _make(name: str, q: object = 0.1, r: float = 0.01, **extra: object) -> OnlineFilter:
    return make_filter(name, BASIS, q, r, **{**OPTIONS[name], **extra})


def _initial(filt: OnlineFilter, prior: FilterPrior, batch_shape: tuple[int, ...] = (),
             seeds: object = None) -> object:
    if filt.stochastic:
        return filt.initial(prior, batch_shape, rng=seeds)
    return filt.initial(prior, batch_shape)


def _survey(n: int, seed: int, runs: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Displacements ``(T, 2)``, step lengths ``(T,)`` and depths ``(T, runs)`` of a multisine
    survey over the mild seabed (one true θ per run)."""
    rng = np.random.default_rng(seed)
    u = multisine_input(n - 1, 0.1)
    disp = np.vstack([np.zeros(2), 0.1 * u])
    dts = np.full(n, 0.1)
    dts[0] = 0.0
    x = np.array([3.2, 2.8]) + np.cumsum(disp + 0.03 * rng.standard_normal((n, 2)), axis=0)
    thetas = MILD.sample(rng, runs)
    y = BASIS.features(x) @ thetas.T + 0.1 * rng.standard_normal((n, runs))
    return disp, dts, y


def _arrays(obj: object) -> dict[str, np.ndarray]:
    """Every numeric array field of a state or summary (dataclass with slots or dict)."""
    names = getattr(obj, '__slots__', None) or list(getattr(obj, '__dataclass_fields__'))
    out = {}
    for n in names:
        v = getattr(obj, n)
        if isinstance(v, np.ndarray) and v.dtype != object:
            out[n] = v
    return out


# ----------------------------------------------------------------------------- batching
@pytest.mark.parametrize('name', NAMES)
def test_batched_run_equals_the_runs_one_at_a_time(name: str) -> None:
    disp, dts, y = _survey(120, seed=1, runs=6)
    y = y.reshape(-1, 2, 3)
    rng = np.random.default_rng(2)
    x0 = np.array([3.2, 2.8]) + 0.05 * rng.standard_normal((2, 3, 2))       # per-run priors
    var = rng.uniform(0.005, 0.02, (len(y), 2, 3))                           # per-run σv²
    filt = _make(name)
    seeds = np.arange(6).reshape(2, 3) + 100
    batch = _initial(filt, FilterPrior(MILD.mean, MILD.cov, x0, 0.01), (2, 3), seeds)
    singles = [[_initial(filt, FilterPrior(MILD.mean, MILD.cov, x0[a, b], 0.01), (),
                         int(seeds[a, b])) for b in range(3)] for a in range(2)]
    for t in range(len(y)):
        gap = 0.3 if t == 60 else 0.0                       # a velocity gap for everyone
        batch = filt.predict(batch, disp[t], dts[t], gap)
        batch, info = filt.update(batch, y[t], var[t])
        g = filt.summary(batch)
        for a in range(2):
            for b in range(3):
                one = filt.predict(singles[a][b], disp[t], dts[t], gap)
                one, one_info = filt.update(one, y[t, a, b], var[t, a, b])
                singles[a][b] = one
                assert bool(np.asarray(info.accepted)[a, b]) == bool(one_info.accepted)
                for key, got in _arrays(filt.summary(one)).items():
                    want = getattr(g, key)[a, b]
                    if filt.stochastic:
                        np.testing.assert_array_equal(want, got, err_msg=f'{key} at step {t}')
                    else:
                        np.testing.assert_allclose(want, got, rtol=1e-10, atol=1e-13,
                                                   err_msg=f'{key} at step {t}')
                np.testing.assert_allclose(np.asarray(info.innovation)[a, b],
                                           one_info.innovation, rtol=1e-10, atol=1e-13)


@pytest.mark.parametrize('name', NAMES)
@pytest.mark.parametrize('batch_shape', [(), (3,), (2, 3)])
def test_summary_shapes(name: str, batch_shape: tuple[int, ...]) -> None:
    filt = _make(name)
    state = _initial(filt, FilterPrior(MILD.mean, MILD.cov, [0.0, 0.0], 0.01), batch_shape)
    state = filt.predict(state, [0.1, 0.0], 0.1)
    state, info = filt.update(state, np.full(batch_shape, 40.0))
    g = filt.summary(state)
    k = BASIS.size
    assert g.position.shape == (*batch_shape, 2)
    assert g.position_cov.shape == (*batch_shape, 2, 2)
    assert g.theta.shape == (*batch_shape, k)
    assert g.theta_cov.shape == (*batch_shape, k, k)
    assert g.cross_cov.shape == (*batch_shape, 2, k)
    for field in (info.innovation, info.innovation_var, info.accepted):
        assert np.shape(field) == batch_shape


# ------------------------------------------------------------------------- exactness
@pytest.mark.parametrize('name', NAMES)
def test_known_position_reduces_to_bayesian_linear_regression(name: str) -> None:
    """x₀ covariance 0 and Q = 0: the position is the true path, Σφ = 0, and the θ recursion
    is sequential Bayesian linear regression; it must equal the closed-form posterior."""
    rng = np.random.default_rng(0)
    t1 = 200
    steps = np.vstack([np.zeros(2), rng.normal(size=(t1 - 1, 2))])
    x = np.array([1.0, -2.0]) + np.cumsum(steps, axis=0)
    theta_true = rng.uniform(2, 8, 11)
    sv2 = 0.04
    y = BASIS.depth(theta_true, x) + math.sqrt(sv2) * rng.standard_normal(t1)
    mu0, sig0 = np.full(11, 5.0), 3.0 * np.eye(11)
    options = dict(OPTIONS[name])
    options.pop('gate', None)                   # a regression gates and saturates nothing
    options.pop('saturation', None)
    if name == 'rbpf':
        options['outlier_probability'] = 0.0    # the plain Gaussian likelihood
    filt = make_filter(name, BASIS, 0.0, sv2, **options)
    state = _initial(filt, FilterPrior(mu0, sig0, x[0], np.zeros((2, 2))), (), 5)
    for t in range(t1):
        state = filt.predict(state, steps[t], 0.1)
        state, _ = filt.update(state, y[t])
    g = filt.summary(state)
    phi = BASIS.features(x)
    prec = np.linalg.inv(sig0) + phi.T @ phi / sv2
    post_cov = np.linalg.inv(prec)
    post_mean = np.linalg.solve(prec, np.linalg.solve(sig0, mu0) + phi.T @ y / sv2)
    np.testing.assert_allclose(g.theta, post_mean, rtol=0, atol=1e-8)
    np.testing.assert_allclose(g.theta_cov, post_cov, rtol=0, atol=1e-8)
    np.testing.assert_allclose(g.position, x[-1], rtol=0, atol=1e-9)
    np.testing.assert_allclose(g.cross_cov, 0.0, rtol=0, atol=1e-12)


# -------------------------------------------------------------------------- stability
def _check_healthy(g: object, where: str) -> None:
    z = np.block([[g.position_cov, g.cross_cov], [np.swapaxes(g.cross_cov, -1, -2), g.theta_cov]])
    for label, a in (('position', g.position), ('theta', g.theta), ('joint cov', z)):
        assert np.all(np.isfinite(a)), f'{label} not finite {where}'
    for label, c in (('position_cov', g.position_cov), ('theta_cov', g.theta_cov), ('joint', z)):
        np.testing.assert_array_equal(c, np.swapaxes(c, -1, -2),
                                      err_msg=f'{label} asymmetric {where}')
        assert np.linalg.eigvalsh(c).min() > 0, f'{label} not positive definite {where}'


#: The particle filters' long runs take seconds each: they run in the slow suite (CI runs both).
LONG_RUN = [pytest.param(n, marks=pytest.mark.slow) if FILTERS[n].stochastic else n
            for n in NAMES]


@pytest.mark.parametrize('name', LONG_RUN)
def test_long_run_stays_finite_symmetric_positive_definite(name: str) -> None:
    """3·10⁴ steps of the thesis design at σw² = 0.01 (its hard case, θ ∈ [2, 8]¹¹)."""
    design = ThesisDesign(n_steps=30_000, sigma_w2=0.01, seed=9)
    rec = design.record(0, 0)
    filt = make_filter(name, design.basis, design.process_noise_density, design.sigma_v2,
                       **OPTIONS[name])
    state = _initial(filt, FilterPrior(design.prior.mean, design.prior.cov, design.x0_mean,
                                       design.step_cov), (), 3)
    for t in range(len(rec)):
        state = filt.predict(state, rec.displacements[t], rec.dts[t])
        state, _ = filt.update(state, rec.depths[t])
        if t % 3000 == 0 or t == len(rec) - 1:
            _check_healthy(filt.summary(state), f'at step {t}')


@pytest.mark.parametrize('name', NAMES)
def test_a_start_without_a_fix_stays_finite(name: str) -> None:
    """A 10⁸ m² position covariance (no fix yet): the moments of the features reach their
    limits without overflow (warnings are errors in this suite) and the estimate stays usable."""
    disp, dts, y = _survey(40, seed=4)
    filt = _make(name, 0.01)
    state = _initial(filt, FilterPrior(MILD.mean, MILD.cov, [3.0, -2.0], 1e8 * np.eye(2)), (),
                     1)
    for t in range(len(y)):
        state = filt.predict(state, disp[t], dts[t])
        state, info = filt.update(state, y[t, 0])
        assert np.isfinite(info.innovation) and np.isfinite(info.innovation_var)
        _check_healthy(filt.summary(state), f'at step {t}')


# --------------------------------------------------------------------------- values
def _frozen(state: object) -> dict[str, np.ndarray]:
    return {k: v.copy() for k, v in _arrays(state).items()}


@pytest.mark.parametrize('name', NAMES)
def test_predict_and_update_never_modify_the_input_state(name: str) -> None:
    disp, dts, y = _survey(30, seed=6)
    filt = _make(name)
    state = _initial(filt, FilterPrior(MILD.mean, MILD.cov, [3.2, 2.8], 0.01), (), 2)
    for t in range(20):
        state = filt.predict(state, disp[t], dts[t])
        state, _ = filt.update(state, y[t, 0])
    before = _frozen(state)
    rng_before = getattr(state, 'rng', None)
    rng_copy = None if rng_before is None else [dict(d) for d in rng_before.reshape(-1)]
    moved = filt.predict(state, disp[20], dts[20], 0.2)
    new, _ = filt.update(moved, y[20, 0])
    filt.update(moved, y[20, 0] + 500.0)                     # an outlier too
    filt.summary(new)
    for key, arr in _arrays(state).items():
        np.testing.assert_array_equal(arr, before[key], err_msg=key)
        assert not arr.flags.writeable, f'{key} is writable'
        with pytest.raises(ValueError):
            arr[...] = 0.0
    if rng_copy is not None:
        assert [dict(d) for d in state.rng.reshape(-1)] == rng_copy
    moved_before = _frozen(moved)
    filt.update(moved, y[20, 0])
    for key, arr in _arrays(moved).items():
        np.testing.assert_array_equal(arr, moved_before[key], err_msg=key)


@pytest.mark.parametrize('name', NAMES)
def test_a_state_replays_deterministically(name: str) -> None:
    disp, dts, y = _survey(25, seed=7)
    filt = _make(name)
    state = _initial(filt, FilterPrior(MILD.mean, MILD.cov, [3.2, 2.8], 0.01), (), 8)
    for t in range(15):
        state = filt.predict(state, disp[t], dts[t])
        state, _ = filt.update(state, y[t, 0])
    runs = []
    for _ in range(2):
        s = state
        for t in range(15, 25):
            s = filt.predict(s, disp[t], dts[t])
            s, _ = filt.update(s, y[t, 0])
        runs.append(_arrays(filt.summary(s)))
    for key in runs[0]:
        np.testing.assert_array_equal(runs[0][key], runs[1][key], err_msg=key)


@pytest.mark.parametrize('name', NAMES)
@pytest.mark.parametrize(('call', 'match'), [
    (lambda f, s: f.predict(s, [math.nan, 0.0], 0.1), 'displacement'),
    (lambda f, s: f.predict(s, [0.0, 0.0, 0.0], 0.1), 'displacement'),
    (lambda f, s: f.predict(s, [0.0, 0.0], -0.1), 'dt'),
    (lambda f, s: f.predict(s, [0.0, 0.0], 'soon'), 'dt'),
    (lambda f, s: f.predict(s, [0.0, 0.0], 0.1, -1.0), 'extra_variance'),
    (lambda f, s: f.update(s, math.inf), 'depth'),
    (lambda f, s: f.update(s, 'deep'), 'depth'),
    (lambda f, s: f.update(s, np.zeros(2)), 'depth'),
    (lambda f, s: f.update(s, 40.0, 0.0), 'variance'),
    (lambda f, s: f.update(s, 40.0, math.nan), 'variance'),
])
def test_bad_step_input_raises_a_named_error(name: str, call: object, match: str) -> None:
    filt = _make(name)
    state = _initial(filt, FilterPrior(MILD.mean, MILD.cov, [3.2, 2.8], 0.01))
    with pytest.raises(ValidationError, match=match):
        call(filt, state)  # type: ignore[operator]


@pytest.mark.parametrize('name', NAMES)
def test_bad_priors_and_settings_are_named(name: str) -> None:
    filt = _make(name)
    with pytest.raises(ValidationError, match='prior.theta_cov'):
        _initial(filt, FilterPrior(MILD.mean, -MILD.cov, [0.0, 0.0], 0.01))
    with pytest.raises(ValidationError, match='prior.theta_mean'):
        _initial(filt, FilterPrior(MILD.mean[:5], MILD.cov, [0.0, 0.0], 0.01))
    with pytest.raises(ValidationError, match='prior.position_cov'):
        _initial(filt, FilterPrior(MILD.mean, MILD.cov, [0.0, 0.0], -1.0))
    with pytest.raises(ValidationError, match='prior.theta_mean'):
        _initial(filt, FilterPrior(np.ones((3, 11)), MILD.cov, [0.0, 0.0], 0.01), (4,))
    with pytest.raises(ValidationError, match='measurement_variance'):
        make_filter(name, BASIS, 0.01, -1.0)
    with pytest.raises(ValidationError, match='process_noise'):
        make_filter(name, BASIS, [[1.0, 2.0], [2.0, 1.0]], 0.01)
    with pytest.raises(ValidationError, match='model'):
        make_filter(name, 'thesis', 0.01, 0.01)


def test_the_registry_names_its_errors() -> None:
    assert set(FILTERS) == {'thesis', 'joint', 'rbpf', 'dual_bpf_kf'}
    for name, cls in FILTERS.items():
        assert cls.name == name
        assert isinstance(make_filter(name, BASIS, 0.01, 0.01), cls)
    with pytest.raises(ValidationError, match="filter: expected one of .*got 'kalman'"):
        make_filter('kalman', BASIS, 0.01, 0.01)
    with pytest.raises(ValidationError, match='thesis: invalid options'):
        make_filter('thesis', BASIS, 0.01, 0.01, saturation=2.0)


# ----------------------------------------------------------------------------- multibeam
@pytest.mark.parametrize('name', NAMES)
def test_one_beam_at_zero_offset_is_the_scalar_update(name: str) -> None:
    filt = _make(name)
    prior = FilterPrior(MILD.mean, MILD.cov, [3.2, 2.8], np.diag([0.3, 0.2]))
    state = _initial(filt, prior, seeds=5)
    one, info = filt.update(state, 41.0, 0.02)
    ping, pinfo = filt.update_points(state, [41.0], [[0.0, 0.0]], [0.02])
    a, b = filt.summary(one), filt.summary(ping)
    # the joint filter's vector form sums the same terms in another order
    for field in ('position', 'position_cov', 'theta', 'theta_cov'):
        np.testing.assert_allclose(getattr(b, field), getattr(a, field), rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(pinfo.innovation_var, [info.innovation_var], rtol=1e-12)
    assert pinfo.innovation.shape == (1,)


@pytest.mark.parametrize('name', NAMES)
def test_a_ping_keeps_the_state_finite_and_the_input_unchanged(name: str) -> None:
    filt = _make(name)
    prior = FilterPrior(MILD.mean, MILD.cov, [3.2, 2.8], np.diag([0.3, 0.2]))
    state = _initial(filt, prior, seeds=3)
    before = {k: v.copy() for k, v in _arrays(state).items()}
    rng = np.random.default_rng(4)
    offsets = np.stack([np.zeros(16), np.linspace(-20.0, 20.0, 16)], axis=1)
    y = BASIS.features(np.array([3.2, 2.8]) + offsets) @ MILD.sample(rng, 1)[0]
    new, info = filt.update_points(state, y, offsets)
    for k, v in _arrays(state).items():
        np.testing.assert_array_equal(v, before[k])
    # error sources acting through the slope (per beam and shared) are taken by every filter
    errors = PingErrors(np.full((16, 1), 0.05), np.full((16, 2, 1), 0.02), np.full((16, 1), 0.1),
                        np.stack([offsets[:, 1], -offsets[:, 0]], axis=1)[:, :, None] * 0.005)
    with_errors, info_e = filt.update_points(state, y, offsets, None, errors)
    assert np.all(info_e.innovation_var > info.innovation_var)
    assert np.all(np.isfinite(filt.summary(with_errors).theta))
    g = filt.summary(new)
    assert np.all(np.isfinite(g.theta)) and np.all(np.linalg.eigvalsh(g.theta_cov) > 0)
    assert info.innovation.shape == info.innovation_var.shape == info.accepted.shape == (16,)


@pytest.mark.parametrize('call, match', [
    (lambda f, s: f.update_points(s, [40.0, 41.0], [[0.0, 0.0]]), 'offsets'),
    (lambda f, s: f.update_points(s, [40.0, math.nan], np.zeros((2, 2))), 'depths'),
    (lambda f, s: f.update_points(s, [40.0], [[math.inf, 0.0]]), 'offsets'),
    (lambda f, s: f.update_points(s, [40.0], [[0.0, 0.0]], [0.0]), 'variances'),
])
@pytest.mark.parametrize('name', NAMES)
def test_bad_ping_input_raises_a_named_error(name: str, call: object, match: str) -> None:
    filt = _make(name)
    state = _initial(filt, FilterPrior(MILD.mean, MILD.cov, [0.0, 0.0], 0.1), seeds=0)
    with pytest.raises(ValidationError, match=match):
        call(filt, state)  # type: ignore[operator]
#: A real-seabed model with a Gaussian prior (docs/real_seabed.md §3), small enough for every filter.
HSGP = HilbertGP((0.0, 12.0, 0.0, 8.0), 'se', 3.0, 1.0)


@pytest.mark.parametrize('name', NAMES)
def test_known_position_regression_on_the_hilbert_space_model(name: str) -> None:
    """As the known-position test, with the Hilbert-space GP model: the filters see a map model
    only through its interface."""
    rng = np.random.default_rng(1)
    t1 = 150
    steps = np.vstack([np.zeros(2), rng.normal(scale=0.4, size=(t1 - 1, 2))])
    x = np.array([6.0, 4.0]) + np.cumsum(steps, axis=0)
    k = HSGP.size
    mu0, var0 = HSGP.prior(40.0, 2.0)
    theta_true = mu0 + np.sqrt(var0) * rng.standard_normal(k)
    sv2 = 0.04
    y = HSGP.depth(theta_true, x) + math.sqrt(sv2) * rng.standard_normal(t1)
    options = dict(OPTIONS[name])
    options.pop('gate', None)
    options.pop('saturation', None)
    if name == 'rbpf':
        options['outlier_probability'] = 0.0
    filt = make_filter(name, HSGP, 0.0, sv2, **options)
    sig0 = np.diag(var0)
    state = _initial(filt, FilterPrior(mu0, sig0, x[0], np.zeros((2, 2))), (), 5)
    for t in range(t1):
        state = filt.predict(state, steps[t], 0.1)
        state, _ = filt.update(state, y[t])
    g = filt.summary(state)
    phi = HSGP.features(x)
    prec = np.diag(1.0 / var0) + phi.T @ phi / sv2
    post_mean = np.linalg.solve(prec, mu0 / var0 + phi.T @ y / sv2)
    np.testing.assert_allclose(g.theta, post_mean, rtol=0, atol=1e-7)
    np.testing.assert_allclose(g.theta_cov, np.linalg.inv(prec), rtol=0, atol=1e-8)
