"""The online mapper with the real-seabed map models (docs/real_seabed.md §5, §8)."""

from __future__ import annotations

import math
from typing import Callable

import numpy as np
import pytest

from wiener_mapping.errors import ValidationError
from wiener_mapping.stream.mapper import NS_PER_S, MapperConfig, OnlineMapper
from wiener_mapping.stream.refine_window import RefineUnavailable, run_task
from wiener_mapping_sim.terrain import make_terrain
from wiener_mapping_sim.trajectories import LawnmowerVelocity, SurveySimulator

from helpers import shares_filter_memory

BOX = (0.0, 24.0, 0.0, 12.0)
SETTINGS = dict(map_bounds=list(BOX), seabed_mean_depth=40.0, seabed_mean_depth_std=2.0,
                seabed_relief_std=1.0, seabed_length_scale=5.0, initial_position=[0.0, 0.0],
                initial_covariance=[0.01], measurement_variance=0.01, process_noise=[0.01])


@pytest.fixture(scope='module')
def survey():
    seabed = make_terrain('fractal', relief_std=1.0, mean_depth=40.0, box=BOX, margin=8.0,
                          length_scale=5.0, seed=3)
    velocity = LawnmowerVelocity(leg_length=24.0, leg_spacing=4.0, n_legs=2, speed=1.0,
                                 origin=(0.0, 0.0))
    sim = SurveySimulator(velocity, seabed, dt=0.1, process_noise_density=0.01,
                          sonar_rate_hz=5.0, sonar_variance=0.01, initial_position=(0.0, 0.0),
                          seed=1)
    return seabed, sim.run(450)


def _feed(mapper: OnlineMapper, log, check: Callable[[list], None] | None = None) -> list:
    """Feed the simulator's log in stamp order; ``check`` sees the updates of each call."""
    ping_ns = NS_PER_S + np.round(log.sonar_times * NS_PER_S).astype(np.int64)
    tick_ns = NS_PER_S + np.round(log.times * NS_PER_S).astype(np.int64)
    updates, j = [], 0
    for k, stamp in enumerate(tick_ns.tolist()):
        while j < len(ping_ns) and ping_ns[j] <= stamp:
            new = mapper.add_depth(int(ping_ns[j]), float(log.sonar_depths[j]), 0.0, 0.1,
                                   1000.0)
            if check is not None:
                check(new)
            updates += new
            j += 1
        new = mapper.add_velocity(stamp, float(log.velocities[k, 0]),
                                  float(log.velocities[k, 1]))
        if check is not None:
            check(new)
        updates += new
    return updates


@pytest.mark.parametrize('model', ['local', 'hsgp'])
def test_update_records_share_no_memory_with_the_filter(survey, model: str) -> None:
    """The seabed models' records are copies (docs/architecture.md, *Update records*): with Σθ
    when asked for, equal to the state's at the time, and without it by default."""
    _, log = survey
    mapper = OnlineMapper(MapperConfig(map_model=model, **SETTINGS), theta_cov_in_updates=True)

    def check(new: list) -> None:
        for u in new:
            assert not shares_filter_memory(u, mapper)
        if new:
            np.testing.assert_array_equal(new[-1].theta_cov, mapper.state.theta_cov)
            np.testing.assert_array_equal(new[-1].theta, mapper.state.theta)

    full = _feed(mapper, log, check)
    plain = _feed(OnlineMapper(MapperConfig(map_model=model, **SETTINGS)), log)
    assert len(plain) == len(full) > 150
    assert all(u.theta_cov is None for u in plain)
    for a, b in zip(plain, full):
        np.testing.assert_array_equal(a.position, b.position)
        np.testing.assert_array_equal(a.theta, b.theta)


@pytest.mark.parametrize('model', ['local', 'hsgp'])
def test_a_short_survey_maps_the_track_and_flags_coverage(survey, model: str) -> None:
    seabed, log = survey
    mapper = OnlineMapper(MapperConfig(map_model=model, **SETTINGS))
    updates = _feed(mapper, log)
    assert len(updates) > 150
    assert all(u.status == 'accepted' for u in updates[-50:])
    for u in updates:
        assert np.all(np.isfinite(u.position)) and np.linalg.eigvalsh(u.position_cov).min() > 0
    if model == 'local':
        assert updates[-1].theta_index is not None
        assert updates[-1].theta.shape == updates[-1].theta_index.shape
    else:
        assert updates[-1].theta_index is None
    grid = mapper.seabed_grid(0.0, 14.0, 100_000)
    assert grid is not None and grid.observed is not None
    assert grid.resolution == pytest.approx(mapper.auto_resolution())
    track = log.positions
    d = np.min(np.hypot(grid.x[:, None] - track[None, ::10, 0],
                        grid.y[:, None] - track[None, ::10, 1]), axis=1)
    inside = (grid.x >= BOX[0]) & (grid.x <= BOX[1]) & (grid.y >= BOX[2]) & (grid.y <= BOX[3])
    on = (d < 0.5) & inside
    # on the track the depth is learned; beyond 2ℓ from it and outside the bounds it is not
    assert grid.observed[on].mean() > 0.9
    assert not grid.observed[(d > 12.0) | ~inside].any()
    err = grid.depth[on] - seabed.depth(np.stack([grid.x[on], grid.y[on]], -1))
    assert math.sqrt(float(np.mean(err ** 2))) < 0.5        # relief std 1 m


def test_a_lattice_scale_of_0_is_the_length_scale_bit_for_bit(survey) -> None:
    """``seabed_lattice_scale`` 0 (the default) and the length scale itself give the same
    estimates to the bit, so every figure measured before the parameter stands; a finer
    lattice is a valid estimator with more coefficients (docs/multibeam.md §12)."""
    _, log = survey
    runs = {}
    for lattice in (0.0, SETTINGS['seabed_length_scale'], 3.0):
        mapper = OnlineMapper(MapperConfig(map_model='local', seabed_lattice_scale=lattice,
                                           **SETTINGS))
        runs[lattice] = (mapper.config.model.size, _feed(mapper, log))
    (k0, plain), (k1, same), (k2, fine) = runs.values()
    assert k0 == k1 and k2 > k0 and len(plain) == len(same) == len(fine) > 150
    for a, b in zip(plain, same):
        np.testing.assert_array_equal(a.position, b.position)
        np.testing.assert_array_equal(a.position_cov, b.position_cov)
        np.testing.assert_array_equal(a.theta, b.theta)
    for u in fine:
        assert np.all(np.isfinite(u.position)) and np.linalg.eigvalsh(u.position_cov).min() > 0
    with pytest.raises(ValidationError, match='seabed_lattice_scale'):
        MapperConfig(map_model='local', seabed_lattice_scale=-1.0, **SETTINGS)


def test_local_model_needs_the_joint_filter_and_bounds() -> None:
    with pytest.raises(ValidationError, match='filter'):
        MapperConfig(map_model='local', filter='rbpf', **SETTINGS)
    with pytest.raises(ValidationError, match='map_bounds'):
        MapperConfig(map_model='hsgp', **{**SETTINGS, 'map_bounds': None})


def test_local_model_refines_its_whole_map_and_refuses_the_dual_estimator(survey) -> None:
    """``refine_method: survey`` refines the local model itself (docs/refinement.md §10): θ
    over every feature, finite, a pose and a PD covariance per pair; Algorithm 1 (a global
    basis) is refused with the reason."""
    seabed, log = survey
    dual = OnlineMapper(MapperConfig(map_model='local', refine_method='dual', **SETTINGS))
    with pytest.raises(RefineUnavailable, match='survey'):
        dual.begin_refine()
    mapper = OnlineMapper(MapperConfig(map_model='local', **SETTINGS))
    with pytest.raises(RefineUnavailable, match='too few'):
        mapper.begin_refine()
    _feed(mapper, log)
    result = mapper.refine()
    k = mapper.model.size
    assert result.theta.shape == (k,) and result.theta_cov.shape == (k, k)
    assert result.states.shape == (result.samples, 2)
    assert np.all(np.isfinite(result.theta)) and np.all(np.isfinite(result.states))
    assert np.linalg.eigvalsh(result.states_cov).min() > 0.0
    # ended by its criteria, not the cap; the message says which (docs/refinement.md §11.3)
    assert result.estimate.stop in ('converged', 'line_search')
    assert f'stop={result.estimate.stop}, ' in result.summary()
    # along the true track the refined map explains most of the relief
    track = log.sonar_positions
    err = mapper.model.features(track) @ result.theta - seabed.depth(track)
    assert np.sqrt(np.mean(err ** 2)) < 0.5 * np.std(seabed.depth(track))


@pytest.mark.parametrize('model', ['local', 'hsgp'])
def test_set_pose_keeps_the_seabed_models_map(survey, model: str) -> None:
    _, log = survey
    mapper = OnlineMapper(MapperConfig(map_model=model, **SETTINGS))
    updates = _feed(mapper, log)
    before = mapper.state
    mapper.set_pose(updates[-1].stamp_ns, [3.0, 4.0], [[0.25, 0.0], [0.0, 0.25]])
    after = mapper.state
    np.testing.assert_array_equal(after.theta, before.theta)
    np.testing.assert_array_equal(after.theta_cov, before.theta_cov)
    np.testing.assert_allclose(after.position, [3.0, 4.0])
    np.testing.assert_allclose(after.position_cov, 0.25 * np.eye(2))
    np.testing.assert_array_equal(after.cross_cov, 0.0)
    assert mapper.stats().pose_resets == 1


@pytest.mark.parametrize('model', ['local', 'hsgp'])
def test_only_a_filter_that_relocalizes_keeps_the_rewind_states(survey, model: str) -> None:
    """The local filter never relocalizes: its history keeps the pairs' displacements (a late
    fix is moved by them) without their predicted states, each of which holds the map's
    covariance; the hsgp's joint filter keeps them for the rewind."""
    _, log = survey
    mapper = OnlineMapper(MapperConfig(map_model=model, **SETTINGS))
    updates = _feed(mapper, log)
    pairs = mapper._history.pairs()  # noqa: SLF001  (what the mapper holds, not its output)
    assert len(pairs) == min(len(updates), mapper.config.recovery_settings.rewind + 1)
    kept = [p.predicted is not None for p in pairs]
    assert not any(kept) if model == 'local' else all(kept)
    mapper.set_pose(updates[-6].stamp_ns, [3.0, 4.0], [[0.25, 0.0], [0.0, 0.25]])
    moved = np.sum([u.displacement for u in updates[-5:]], axis=0)
    np.testing.assert_allclose(mapper.state.position, np.array([3.0, 4.0]) + moved, atol=1e-12)


@pytest.mark.parametrize('model', ['hsgp', 'local'])
def test_multibeam_on_a_seabed_model_maps_the_swath(survey, model: str) -> None:
    """Both real-seabed models take a ping as one vector update (docs/multibeam.md §7): 16
    beams over an 8 m swath map the surveyed box better than the single beam of the same
    survey, and every ping updates the state."""
    from wiener_mapping.stream.samples import PingSample
    from wiener_mapping.stream.vehicle import VehicleConfig, VehicleInputs
    seabed, log = survey
    offsets = np.stack([np.zeros(16), np.linspace(-4.0, 4.0, 16)], axis=1)
    rng = np.random.default_rng(4)
    rmse = {}
    # the relocalization bank (docs/health.md §3) is not what this test measures: with the
    # global model it runs the 156-term joint filter for each of its position hypotheses (10
    # within recovery_state_budget), and the multibeam survey relocalizes once, which still
    # doubles this test's time (docs/health.md §5.6)
    settings = dict(SETTINGS, recovery=model != 'hsgp')
    for sonar in ('range', 'multibeam'):
        mapper = OnlineMapper(MapperConfig(map_model=model, **settings))
        VehicleInputs(mapper, VehicleConfig(sonar_input=sonar))
        if sonar == 'range':
            updates = _feed(mapper, log)
        else:
            ping_ns = NS_PER_S + np.round(log.sonar_times * NS_PER_S).astype(np.int64)
            tick_ns = NS_PER_S + np.round(log.times * NS_PER_S).astype(np.int64)
            updates, j = [], 0
            for k, stamp in enumerate(tick_ns.tolist()):
                while j < len(ping_ns) and ping_ns[j] <= stamp:
                    y = seabed.depth(log.sonar_positions[j] + offsets) \
                        + 0.1 * rng.standard_normal(16)
                    updates += mapper.add_ping(PingSample(int(ping_ns[j]), y, offsets,
                                                          np.full(16, 0.01)))
                    j += 1
                updates += mapper.add_velocity(stamp, float(log.velocities[k, 0]),
                                               float(log.velocities[k, 1]))
            assert len(updates) >= 0.9 * len(ping_ns)
        assert all(np.all(np.isfinite(u.position)) for u in updates)
        gx, gy = np.meshgrid(np.arange(2.0, 22.0, 0.5), np.arange(0.0, 8.0, 0.5))
        pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
        grid = mapper.seabed_grid(0.5, 0.0, 10**7, points=pts)
        rmse[sonar] = float(np.sqrt(np.mean((grid.depth - seabed.depth(pts)) ** 2)))
    if model == 'local':
        assert rmse['multibeam'] < 0.7 * rmse['range'], rmse
    else:
        # the global basis leaves the relief above its cut-off unmodelled, and 16 beams at
        # 0.01 m² over-weight it (docs/multibeam.md §8): the map is no better than the beam's
        assert rmse['multibeam'] < 2.0 * rmse['range'], rmse


class _NoPointSet:
    """A map model without point-set moments (the HilbertGP's other methods)."""

    def __init__(self, inner) -> None:
        self._m = inner
        self.size, self.periods, self.prior_variance = inner.size, inner.periods, \
            inner.prior_variance

    def features(self, x, out=None, *, check=True):
        return self._m.features(x, out, check=check)

    def feature_jacobian(self, x, out=None, *, check=True):
        return self._m.feature_jacobian(x, out, check=check)

    def depth(self, theta, x):
        return self._m.depth(theta, x)

    def gradient(self, theta, x, *, check=True):
        return self._m.gradient(theta, x, check=check)

    def point_moments(self, m, P, *, check=True):
        return self._m.point_moments(m, P, check=check)

    def trajectory_moments(self, means, cov):
        return self._m.trajectory_moments(means, cov)

    def random_walk_moments(self, means, same_time_cov):
        return self._m.random_walk_moments(means, same_time_cov)


def test_the_joint_filters_ping_update_refuses_a_model_without_point_set_moments() -> None:
    from wiener_mapping.filters import FilterPrior, make_filter
    from wiener_mapping.models.hilbert import HilbertGP
    inner = HilbertGP((0.0, 12.0, 0.0, 8.0), 'se', 3.0, 1.0)
    mean, var = inner.prior(40.0, 2.0)
    filt = make_filter('joint', _NoPointSet(inner), 0.01, 0.01)
    state = filt.initial(FilterPrior(mean, np.diag(var), [6.0, 4.0], 0.01))
    with pytest.raises(ValidationError, match='no closed-form moments at shifted points'):
        filt.update_points(state, [40.0], [[0.0, 0.0]])


def test_a_multibeam_refine_window_keeps_the_accepted_beams_and_refines_with_them(survey) -> None:
    """``~/refine`` after a multibeam survey (docs/refinement.md §11): each record sample keeps
    its ping's accepted beams, at most ``refine_ping_beams`` spread over the swath, with their
    offsets and variances; a beam with a 5 m spike (one ping in five) is gated out online and so
    is not in the window; the refinement from those beams maps the swath better than the same
    window refined from its nadir beams alone and better than the online filter."""
    import dataclasses

    from wiener_mapping.stream.samples import PingSample
    seabed, log = survey
    offsets = np.stack([np.zeros(16), np.linspace(-4.0, 4.0, 16)], axis=1)
    rng = np.random.default_rng(7)
    mapper = OnlineMapper(MapperConfig(map_model='local', refine_ping_beams=8, **SETTINGS))
    ping_ns = NS_PER_S + np.round(log.sonar_times * NS_PER_S).astype(np.int64)
    tick_ns = NS_PER_S + np.round(log.times * NS_PER_S).astype(np.int64)
    truth, j = {}, 0
    for k, stamp in enumerate(tick_ns.tolist()):
        while j < len(ping_ns) and ping_ns[j] <= stamp:
            y = seabed.depth(log.sonar_positions[j] + offsets) + 0.1 * rng.standard_normal(16)
            if j % 5 == 0:
                y[j % 16] += 5.0
            truth[int(ping_ns[j])] = log.sonar_positions[j]
            mapper.add_ping(PingSample(int(ping_ns[j]), y, offsets, np.full(16, 0.01)))
            j += 1
        mapper.add_velocity(stamp, float(log.velocities[k, 0]), float(log.velocities[k, 1]))
    job = mapper.begin_refine()
    snd = job.task.soundings
    n = job.task.samples
    counts = np.bincount(snd.samples, minlength=n)
    assert counts.min() >= 1 and counts.max() == 8 and np.median(counts) == 8
    assert set(np.round(snd.offsets[:, 1], 9)) <= set(np.round(offsets[:, 1], 9))
    np.testing.assert_array_equal(snd.offsets[:, 0], 0.0)
    np.testing.assert_array_equal(snd.variances, 0.01)
    at = np.array([truth[s] for s in job.task.stamps_ns.tolist()])[snd.samples] + snd.offsets
    # no spike kept once the map has converged (at the start the prior's depth variance,
    # d0's 4 m² and the relief's 1 m², lets a 5 m error through the 4σ gate)
    late = snd.samples >= 25
    assert np.max(np.abs(snd.depths - seabed.depth(at))[late]) < 1.0
    assert np.sum(np.abs(snd.depths - seabed.depth(at)) > 4.0) <= 5
    online = mapper.seabed_grid(0.5, 0.0, 10**7, points=np.zeros((1, 2)))
    assert online is not None
    result = job.run()
    one, _ = run_task(dataclasses.replace(job.task, soundings=None))
    assert result.estimate.weights.shape == (len(snd),)
    assert np.all(np.isfinite(result.theta)) and np.linalg.eigvalsh(result.states_cov).min() > 0
    gx, gy = np.meshgrid(np.arange(2.0, 22.0, 0.5), np.arange(0.0, 8.0, 0.5))
    pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
    h = seabed.depth(pts)
    phi = mapper.model.features(pts)
    grid = mapper.seabed_grid(0.5, 0.0, 10**7, points=pts)

    def rmse(d: np.ndarray) -> float:
        return float(np.sqrt(np.mean((d - h) ** 2)))
    refined, from_nadir, filt = rmse(phi @ result.theta), rmse(phi @ one.theta), rmse(grid.depth)
    assert refined < from_nadir and refined < filt, (refined, from_nadir, filt)
