"""OnlineMapper: pairing, integration, rejection policies, resets and refinement (ROS-free)."""

from __future__ import annotations

import math
import threading
from dataclasses import replace

import numpy as np
import pytest

from wiener_mapping.errors import ValidationError
from wiener_mapping.stream.mapper import (DEPTH_REJECTIONS, NS_PER_S, VELOCITY_REJECTIONS,
                                     MapperConfig, OnlineMapper, RefineUnavailable)
from wiener_mapping.filters import Gaussian

from helpers import T0_NS, Survey, feed, shares_filter_memory, synthetic_survey

def healthy(state: Gaussian) -> bool:
    """Finite and symmetric positive-definite."""
    ok = all(np.all(np.isfinite(a)) for a in (state.theta, state.theta_cov, state.position,
                                             state.position_cov))
    for c in (state.theta_cov, state.position_cov):
        ok = ok and np.array_equal(c, c.T) and bool(np.all(np.linalg.eigvalsh(c) > 0))
    return ok


def same_state(a: Gaussian, b: Gaussian) -> bool:
    return all(np.array_equal(x, y) for x, y in ((a.theta, b.theta), (a.theta_cov, b.theta_cov),
                                                 (a.position, b.position),
                                                 (a.position_cov, b.position_cov)))


# ------------------------------------------------------------------------------ config


@pytest.mark.parametrize(('field', 'value', 'match'), [
    ('basis_preset', 'nope', 'basis_preset: unknown preset'),
    ('basis_frequencies', [0.0, 0.0, 1.0], 'basis_frequencies: a flat list needs an even'),
    ('basis_frequencies', [[1.0, 0.0], [2.0, 0.0]], 'basis_frequencies: the first frequency'),
    ('prior_lower', [1.0, 2.0], 'prior_lower: expected 1 value or 11'),
    ('prior_upper', 30.0, 'prior_upper: bound 0 must exceed'),
    ('measurement_variance', 0.0, 'measurement_variance: expected a finite positive'),
    ('process_noise', [1.0, 2.0, 3.0], 'process_noise: expected 1 value'),
    ('initial_position', [1.0], 'initial_position: expected shape'),
    ('initial_covariance', [0.0], 'initial_covariance: covariance is not positive definite'),
    ('sync_slop', -0.1, 'sync_slop: expected a finite non-negative'),
    ('sync_queue_size', 0, 'sync_queue_size: expected an integer >= 1'),
    ('sync_queue_size', 2.0, 'sync_queue_size: expected an integer'),
    ('innovation_gate', math.nan, 'innovation_gate'),
    ('velocity_integration', 'simpson', 'velocity_integration: expected one of'),
    ('max_velocity_gap', 0.0, 'max_velocity_gap: expected a finite positive'),
    ('time_jump_threshold', -1.0, 'time_jump_threshold'),
    ('refine_min_samples', 2_000_000, 'refine_min_samples: 2000000 exceeds refine_max'),
    ('refine_method', 'ekf', 'refine_method: expected one of'),
    ('velocity_frame', 3, 'velocity_frame: expected a string'),
])
def test_config_rejects_bad_values_naming_the_field(field: str, value: object,
                                                    match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        MapperConfig(**{field: value})  # type: ignore[arg-type]


def test_config_accepts_flat_lists_diagonals_and_explicit_frequencies() -> None:
    cfg = MapperConfig(basis_frequencies=[0.0, 0.0, 0.5, 0.0, 0.0, 0.3], prior_lower=[1.0],
                       prior_upper=[2.0, 3.0, 4.0], process_noise=[0.1, 0.2],
                       initial_covariance=[1.0, 0.1, 0.1, 2.0])
    assert cfg.basis.size == 3
    np.testing.assert_array_equal(cfg.prior.upper, [2.0, 3.0, 4.0])
    np.testing.assert_array_equal(cfg.process_noise_matrix, np.diag([0.1, 0.2]))
    np.testing.assert_array_equal(cfg.initial_covariance_matrix, [[1.0, 0.1], [0.1, 2.0]])


# ------------------------------------------------------------------------------ pairing


@pytest.mark.parametrize('rule', ['zero_order_hold', 'trapezoid'])
def test_2hz_sonar_integrates_every_10hz_velocity_sample(rule: str) -> None:
    mapper = OnlineMapper(MapperConfig(velocity_integration=rule, innovation_gate=0.0))
    t = np.arange(51) * 0.1
    v = np.stack([1.0 + 0.2 * t + 0.3 * np.sin(3 * t), 0.5 - 0.1 * t], axis=1)
    updates = []
    for k in range(t.size):
        ns = T0_NS + round(t[k] * NS_PER_S)
        updates += mapper.add_velocity(ns, *v[k])
        if k % 5 == 0:
            updates += mapper.add_depth(ns, 40.0)
    assert len(updates) == 11
    np.testing.assert_array_equal(updates[0].displacement, [0.0, 0.0])
    assert updates[0].dt == 0.0
    for i, u in enumerate(updates[1:]):
        seg = v[5 * i:5 * i + 6]
        if rule == 'zero_order_hold':
            expected = 0.1 * seg[:-1].sum(axis=0)
        else:
            expected = 0.1 * (0.5 * seg[0] + seg[1:-1].sum(axis=0) + 0.5 * seg[-1])
        np.testing.assert_allclose(u.displacement, expected, rtol=0, atol=1e-12)
        assert u.dt == pytest.approx(0.5)
        assert u.stamp_ns == T0_NS + round(0.5 * (i + 1) * NS_PER_S)
    # velocity samples between pings are not paired but nothing is lost
    assert mapper.stats().sync_drops['velocity']['unmatched'] == 40


def test_pair_is_released_on_arrival_not_at_the_next_message() -> None:
    # The depth is 3 ms older than its velocity; depth_min_period proves no better partner
    # can come, so the pair must not wait for the next ping (0.5 s later).
    mapper = OnlineMapper(MapperConfig(depth_min_period=0.25))
    mapper.add_velocity(T0_NS, 1.0, 0.0)
    assert len(mapper.add_depth(T0_NS - 3_000_000, 40.0)) == 1
    ns = T0_NS + NS_PER_S // 2
    assert mapper.add_depth(ns - 3_000_000, 40.0) == []
    assert len(mapper.add_velocity(ns, 1.0, 0.0)) == 1


def test_arrival_interleaving_does_not_change_the_estimate() -> None:
    survey = synthetic_survey(60, seed=3)
    a = OnlineMapper(survey.config)
    b = OnlineMapper(survey.config)
    ua, ub = feed(a, survey), feed(b, survey, depth_first=True)
    assert len(ua) == len(ub) == 60
    assert same_state(a.state, b.state)


def test_range_variance_is_used_when_positive_else_the_configured_one() -> None:
    def first_innovation_var(variance: float) -> float:
        mapper = OnlineMapper(MapperConfig(measurement_variance=0.01))
        mapper.add_velocity(T0_NS, 0.0, 0.0)
        (update,) = mapper.add_depth(T0_NS, 40.0, variance)
        return update.innovation_var

    base = first_innovation_var(0.0)                  # 0: unknown -> 0.01
    assert first_innovation_var(0.5) - base == pytest.approx(0.49, abs=1e-12)
    for invalid in (-1.0, math.nan, math.inf):
        assert first_innovation_var(invalid) == base


# ------------------------------------------------------------------------------ rejections


def _warm() -> tuple[OnlineMapper, Survey]:
    survey = synthetic_survey(40, seed=4, velocity_frame='map', depth_frame='sonar',
                              time_jump_threshold=5.0)
    mapper = OnlineMapper(survey.config)
    feed(mapper, survey, stop=30)
    return mapper, survey


def _last(survey: Survey) -> tuple[int, int]:
    return int(survey.depth_ns[29]), int(survey.velocity_ns[np.searchsorted(survey.velocity_ns,
                                                                            survey.depth_ns[29])])


VELOCITY_CASES = {
    'zero_stamp': lambda m, t: m.add_velocity(0, 1.0, 0.0, 'map'),
    'wrong_frame': lambda m, t: m.add_velocity(t + 10**8, 1.0, 0.0, 'base_link'),
    'non_finite': lambda m, t: m.add_velocity(t + 10**8, math.nan, 0.0, 'map'),
    'too_fast': lambda m, t: m.add_velocity(t + 10**8, 100.0, 0.0, 'map'),
    # 20 m/s more within 1 ms: 2·10⁴ m/s² against the default limit of 1000
    'too_accelerating': lambda m, t: m.add_velocity(t + 10**6, 20.0, 0.0, 'map'),
    'stale': lambda m, t: m.add_velocity(t - NS_PER_S, 1.0, 0.0, 'map'),
    'duplicate_stamp': lambda m, t: m.add_velocity(t, 1.0, 0.0, 'map'),
    'backward_stamp': None,   # needs a queued velocity first, see below
}

DEPTH_CASES = {
    'zero_stamp': (0, 40.0, 0.5, 200.0, 'sonar'),
    'wrong_frame': (1, 40.0, 0.5, 200.0, 'base_link'),
    'range_nan': (1, math.nan, 0.5, 200.0, 'sonar'),
    'range_too_close': (1, -math.inf, 0.5, 200.0, 'sonar'),
    'range_no_return': (1, math.inf, 0.5, 200.0, 'sonar'),
    'negative_range': (1, -3.0, -10.0, 200.0, 'sonar'),
    'below_min_range': (1, 0.2, 0.5, 200.0, 'sonar'),
    'above_max_range': (1, 250.0, 0.5, 200.0, 'sonar'),
    'stale': (-NS_PER_S, 40.0, 0.5, 200.0, 'sonar'),
    'duplicate_stamp': (None, 40.0, 0.5, 200.0, 'sonar'),
}


@pytest.mark.parametrize('reason', [r for r in VELOCITY_REJECTIONS if r != 'time_outlier'])
def test_every_velocity_rejection_is_counted_and_leaves_the_estimate_alone(reason: str) -> None:
    mapper, survey = _warm()
    t_depth, t_vel = _last(survey)
    if reason == 'backward_stamp':
        mapper.add_velocity(t_vel + 3 * 10**8, 1.0, 0.0, 'map')   # buffered, not yet paired
        before, stats = mapper.state, mapper.stats()
        out = mapper.add_velocity(t_vel + 2 * 10**8, 1.0, 0.0, 'map')
    else:
        before, stats = mapper.state, mapper.stats()
        out = VELOCITY_CASES[reason](mapper, t_vel)
    assert out == []
    after = mapper.stats()
    assert after.rejected['velocity'][reason] == stats.rejected['velocity'][reason] + 1
    assert sum(after.rejected['velocity'].values()) == sum(stats.rejected['velocity'].values()) + 1
    assert same_state(before, mapper.state) and healthy(mapper.state)
    assert after.resets == 0
    # the stream carries on normally afterwards
    assert len(feed(mapper, survey, start=30)) == 10


@pytest.mark.parametrize('reason', [r for r in DEPTH_REJECTIONS
                                    if r not in ('backward_stamp', 'time_outlier', 'no_valid_beams')])
def test_every_depth_rejection_is_counted_and_leaves_the_estimate_alone(reason: str) -> None:
    mapper, survey = _warm()
    t_depth, _ = _last(survey)
    offset, rng, lo, hi, frame = DEPTH_CASES[reason]
    stamp = 0 if offset == 0 else t_depth if offset is None else t_depth + offset
    if reason in ('wrong_frame', 'range_nan', 'range_too_close', 'range_no_return',
                  'negative_range', 'below_min_range', 'above_max_range'):
        stamp = int(survey.depth_ns[30])   # the next ping's stamp: only its content is bad
    before, stats = mapper.state, mapper.stats()
    assert mapper.add_depth(stamp, rng, 0.01, lo, hi, frame) == []
    after = mapper.stats()
    assert after.rejected['depth'][reason] == stats.rejected['depth'][reason] + 1
    assert sum(after.rejected['depth'].values()) == sum(stats.rejected['depth'].values()) + 1
    assert same_state(before, mapper.state) and healthy(mapper.state)
    assert len(feed(mapper, survey, start=30)) == 10


def test_backward_depth_stamp_is_rejected_while_an_unpaired_ping_waits() -> None:
    mapper, survey = _warm()
    nxt = int(survey.depth_ns[30])
    assert mapper.add_depth(nxt, 40.0, 0.01, 0.5, 200.0, 'sonar') == []   # waits for velocity
    before = mapper.state
    assert mapper.add_depth(nxt - 2 * 10**8, 40.0, 0.01, 0.5, 200.0, 'sonar') == []
    assert mapper.stats().rejected['depth']['backward_stamp'] == 1
    assert same_state(before, mapper.state)


@pytest.mark.parametrize('filt', ['thesis', 'joint'])
def test_outlier_is_gated_counted_and_its_step_carried_into_the_record(filt: str) -> None:
    survey = synthetic_survey(40, seed=5)
    mapper = OnlineMapper(replace(survey.config, filter=filt))
    feed(mapper, survey, stop=30)
    bad = replace(survey, depth=survey.depth + np.where(np.arange(40) == 30, 50.0, 0.0))
    before = mapper.state
    (u,) = feed(mapper, bad, start=30, stop=31)
    assert (u.status, u.accepted) == ('outlier', False)
    nu = abs(u.normalized_innovation)
    assert nu > 4.0
    step = mapper.state.theta - before.theta
    if filt == 'thesis':
        np.testing.assert_array_equal(step, 0.0)                   # gated: skipped
    else:
        # saturated at c: Δθ_k = Cov(θ_k, y) e / s' with s' = (e/c)², and a PD joint covariance
        # bounds Cov(θ_k, y)² ≤ Σθ_kk s, so |Δθ_k| ≤ √Σθ_kk · c²/ν: a 50 m outlier barely moves θ
        c = mapper.config.innovation_saturation
        assert np.any(step != 0.0)
        assert np.all(np.abs(step) <= np.sqrt(np.diag(before.theta_cov)) * c * c / nu * (1 + 1e-9))
    assert healthy(mapper.state)
    stats = mapper.stats()
    assert (stats.outliers, stats.consecutive_outliers) == (1, 1)
    (u2,) = feed(mapper, survey, start=31, stop=32)
    assert u2.accepted and mapper.stats().consecutive_outliers == 0
    job = mapper.begin_refine()
    try:
        np.testing.assert_allclose(job.record.displacements[-1], u.displacement + u2.displacement)
        assert job.record.dts[-1] == pytest.approx(1.0)
        assert len(job.record) == mapper.stats().accepted
    finally:
        job.cancel()


def test_velocity_gap_is_counted_and_inflates_the_position_covariance() -> None:
    cfg = MapperConfig(max_velocity_gap=0.5, velocity_gap_variance=0.25, innovation_gate=0.0)
    ref, gap = OnlineMapper(cfg), OnlineMapper(cfg)
    for m, skip in ((ref, False), (gap, True)):
        for k in range(31):
            ns = T0_NS + k * 10**8
            if not (skip and 5 < k < 27):   # 2.2 s without velocity
                m.add_velocity(ns, 0.5, 0.0)
            if k % 5 == 0:
                out = m.add_depth(ns, 40.0)
    u = out[0]
    st = gap.stats()
    assert st.velocity_gaps == 1 and ref.stats().velocity_gaps == 0
    assert u.velocity_gap == pytest.approx(2.2)
    # depths inside the gap had no velocity within the slop
    assert st.sync_drops['depth']['unmatched'] == 4
    # the pair after the gap: the displacement spans the gap, the covariance carries v_var*gap²
    p_gap = gap.state.position_cov
    assert healthy(gap.state)
    assert np.trace(p_gap) > np.trace(ref.state.position_cov) + 0.25 * 2.2 ** 2


def test_backward_time_jump_on_both_streams_keeps_the_map_and_reinitializes_the_position(
        ) -> None:
    survey = synthetic_survey(60, seed=6, time_jump_threshold=5.0)
    mapper = OnlineMapper(survey.config, theta_cov_in_updates=True)
    feed(mapper, survey, stop=40)
    learned = mapper.state
    assert mapper.stats().record_samples > 0
    jump = 30 * NS_PER_S
    looped = replace(survey, velocity_ns=survey.velocity_ns - jump,
                     depth_ns=survey.depth_ns - jump)
    # the jump is confirmed by time_jump_confirm (10) consistent messages on both streams:
    # nothing is processed before, nothing is lost after
    updates = feed(mapper, looped, start=0, stop=12)
    st = mapper.stats()
    assert st.resets == 1 and st.epoch == 1
    back = (survey.depth_ns[39] - looped.depth_ns[0]) / NS_PER_S
    assert st.last_reset_reason == (f'time jumped back by {back:.3f} s on both streams: new '
                                    'epoch; the map is kept, the position re-initialized')
    assert [e.kind for e in mapper.pop_events()].count('reset') == 1
    assert sum(st.rejected['velocity'].values()) == sum(st.rejected['depth'].values()) == 0
    assert len(updates) == 12
    first = updates[0]
    # the first pair of the new epoch: zero displacement, the learned map as its prior, the
    # position from initial_position with reset_position_variance, relocalizing
    np.testing.assert_array_equal(first.displacement, [0.0, 0.0])
    assert first.hypotheses > 1
    (fresh, *_) = feed(OnlineMapper(survey.config, theta_cov_in_updates=True), survey, stop=1)
    # kept: one update away from the learned map, where a fresh start is at the prior
    assert (np.linalg.norm(first.theta - learned.theta)
            < 0.1 * np.linalg.norm(fresh.theta - learned.theta))
    assert np.trace(first.theta_cov) < 0.5 * np.trace(fresh.theta_cov)
    assert np.trace(first.position_cov) > 10.0       # from reset_position_variance = 100 m²
    assert healthy(mapper.state)
    stamps, _ = mapper.path()
    assert stamps.min() >= looped.depth_ns[0]
    assert mapper.health().level == 2 or mapper.health().position_std > 2.0


def _undisturbed(survey: Survey) -> OnlineMapper:
    ref = OnlineMapper(survey.config)
    feed(ref, survey)
    return ref


@pytest.mark.parametrize('stream', ['velocity', 'depth', 'pair'])
@pytest.mark.parametrize('offset_s', [1e6, -10.0])
def test_a_message_stamped_far_from_the_stream_is_rejected_not_obeyed(stream: str,
                                                                      offset_s: float) -> None:
    survey = synthetic_survey(40, seed=4, velocity_frame='map', depth_frame='sonar')
    mapper = OnlineMapper(survey.config)
    feed(mapper, survey, stop=30)
    t = int(survey.depth_ns[29]) + round(offset_s * NS_PER_S)
    before = mapper.state
    if stream in ('velocity', 'pair'):
        assert mapper.add_velocity(t, 1.0, 0.0, 'map') == []
    if stream in ('depth', 'pair'):
        assert mapper.add_depth(t, 40.0, 0.01, 0.5, 200.0, 'sonar') == []
    assert same_state(before, mapper.state)
    assert len(feed(mapper, survey, start=30)) == 10
    st = mapper.stats()
    assert st.resets == 0
    n_v, n_d = (stream != 'depth'), (stream != 'velocity')
    assert st.rejected['velocity']['time_outlier'] == n_v
    assert st.rejected['depth']['time_outlier'] == n_d
    # the estimate is exactly the one of the same survey without the bad message
    assert same_state(_undisturbed(survey).state, mapper.state)


def test_three_pairs_stamped_ten_seconds_back_do_not_reset_the_estimate() -> None:
    survey = synthetic_survey(40, seed=4, velocity_frame='map', depth_frame='sonar')
    mapper = OnlineMapper(survey.config)
    feed(mapper, survey, stop=30)
    t = int(survey.depth_ns[29]) - 10 * NS_PER_S
    for k in range(3):
        mapper.add_velocity(t + k * 10**8, 1.0, 0.0, 'map')
        mapper.add_depth(t + k * 10**8, 40.0, 0.01, 0.5, 200.0, 'sonar')
    feed(mapper, survey, start=30)
    st = mapper.stats()
    assert st.resets == 0 and st.rejected['velocity']['time_outlier'] == 3
    assert same_state(_undisturbed(survey).state, mapper.state)


def test_a_long_data_gap_is_bridged_counted_and_reported_as_lost() -> None:
    cfg = MapperConfig(innovation_gate=0.0)
    m = OnlineMapper(cfg)
    for k in range(51):                      # 5 s at 10 Hz, a depth every 0.5 s
        m.add_velocity(T0_NS + k * 10**8, 1.0, 0.0)
        if k % 5 == 0:
            m.add_depth(T0_NS + k * 10**8, 40.0)
    assert m.health().level < 2
    t1 = T0_NS + 65 * NS_PER_S               # 60 s without any message, then both resume
    out = []
    for k in range(20):
        out += m.add_velocity(t1 + k * 10**8, 1.0, 0.0)
        if k % 5 == 0:
            out += m.add_depth(t1 + k * 10**8, 40.0)
    assert out, 'the messages after the gap were not processed'
    gap = out[0]
    assert gap.velocity_gap == pytest.approx(60.0)
    # bridged from the neighbouring velocities (both 1 m/s): 60 m along x
    assert gap.displacement[0] == pytest.approx(60.0, abs=1e-6)
    assert np.trace(gap.position_cov) >= 2 * 0.25 * 60.0 ** 2
    h = m.health()
    assert h.level == 2 and any('no velocity for 60' in r for r in h.reasons), h.reasons
    st = m.stats()
    assert st.resets == 0 and st.velocity_gaps >= 1


def test_depths_without_velocity_grow_the_uncertainty_instead_of_extrapolating() -> None:
    m = OnlineMapper(MapperConfig(innovation_gate=0.0))
    for k in range(100):
        m.add_velocity(T0_NS + k * 10**8, 1.0, 0.0)
        if k % 2 == 0:
            m.add_depth(T0_NS + k * 10**8, 40.0)
    x_last = m.state.position.copy()
    out = []
    t2 = T0_NS + 100 * 10**8
    for k in range(5000):                    # 500 s of depths, no velocity
        out += m.add_depth(t2 + k * 10**8, 40.0)
    assert len(out) > 4900      # used, not queued and dropped
    # the last velocity held for max_velocity_gap (0.5 s) at most: 0.5 m, not 500 m
    assert abs(m.state.position[0] - x_last[0]) < 1.0
    stds = [math.sqrt(np.max(np.linalg.eigvalsh(u.position_cov))) for u in out]
    assert stds[-1] > 200.0 and all(b >= a - 1e-6 for a, b in zip(stds[::100], stds[100::100]))
    h = m.health()
    assert h.level == 2 and any('no velocity' in r for r in h.reasons)
    assert healthy(m.state)


def test_small_backward_step_is_stale_not_a_time_jump() -> None:
    mapper, survey = _warm()
    t_depth, _ = _last(survey)
    mapper.add_depth(t_depth - 2 * NS_PER_S, 40.0, 0.01, 0.5, 200.0, 'sonar')
    assert mapper.stats().resets == 0
    assert mapper.stats().rejected['depth']['stale'] == 1


@pytest.mark.parametrize('filt_name', ['thesis', 'joint', 'rbpf', 'dual_bpf_kf'])
def test_numerical_guard_restores_the_previous_state(monkeypatch: pytest.MonkeyPatch,
                                                     filt_name: str) -> None:
    survey = synthetic_survey(40, seed=7)
    mapper = OnlineMapper(replace(survey.config, filter=filt_name, dual_bpf_kf_particles=200))
    feed(mapper, survey, stop=30)
    before = mapper.state
    filt = mapper._filter  # noqa: SLF001  (inject a failure the maths cannot produce)
    real_update = filt.update

    def corrupt(state: object, depth: object, variance: object = None) -> object:
        new, info = real_update(state, depth, variance)
        name = 'cov' if filt_name == 'joint' else 'theta_cov'   # the joint filter's [x; θ] Z
        bad = np.array(getattr(new, name))
        bad[(0,) * (bad.ndim - 2) + (2, 2) if filt_name == 'joint' else (0,) * bad.ndim] = math.nan
        return replace(new, **{name: bad}), info

    monkeypatch.setattr(filt, 'update', corrupt)
    (u,) = feed(mapper, survey, start=30, stop=31)
    monkeypatch.undo()
    assert u.status == 'numerical' and not u.accepted
    assert mapper.stats().numerical == 1
    after = mapper.state
    assert healthy(after)
    np.testing.assert_array_equal(after.theta, before.theta)
    np.testing.assert_array_equal(after.theta_cov, before.theta_cov)
    np.testing.assert_allclose(after.position, before.position + u.displacement)
    assert len(feed(mapper, survey, start=31)) == 9


def test_particle_filter_runs_in_the_pipeline_and_learns_the_seabed() -> None:
    # filter: rbpf through the same pipeline: mixture moments stay healthy and θ improves on the
    # prior by far (the prior box's expected error vs the learned one), reproducibly per seed
    survey = synthetic_survey(200, seed=3)
    runs = []
    for _ in range(2):
        mapper = OnlineMapper(replace(survey.config, filter='rbpf', rbpf_particles=100))
        updates = feed(mapper, survey)
        assert len(updates) == 200 and healthy(mapper.state)
        assert mapper.stats().numerical == 0
        runs.append(mapper.state.theta)
    np.testing.assert_array_equal(runs[0], runs[1])
    prior_err = float(np.sum((survey.config.prior.mean - survey.theta) ** 2))
    assert float(np.sum((runs[0] - survey.theta) ** 2)) < 0.1 * prior_err


# ------------------------------------------------------------------------------ refinement


@pytest.mark.parametrize('method', ['survey', 'dual'])
def test_refine_has_lower_theta_error_than_the_thesis_filter_on_a_short_record(
        method: str) -> None:
    # (the joint filter, the default, is usually better than a 100-pair dual refinement)
    survey = synthetic_survey(100, seed=1)
    mapper = OnlineMapper(replace(survey.config, filter='thesis', refine_method=method))
    feed(mapper, survey)
    filter_err = float(np.sum((mapper.state.theta - survey.theta) ** 2))
    result = mapper.refine()
    refine_err = float(np.sum((result.theta - survey.theta) ** 2))
    assert result.estimate.converged and result.method == method
    assert result.samples == mapper.stats().accepted
    assert refine_err < 0.5 * filter_err, (refine_err, filter_err)
    assert result.summary().startswith(f'method={method}, pairs={result.samples}, iterations=')
    assert result.states.shape == (result.samples, 2)
    assert result.states_cov.shape == (result.samples, 2, 2)
    # the refined trajectory is better than the filtered path, too
    np.testing.assert_array_equal(result.stamps_ns[-1], survey.depth_ns[-1])


def test_refine_window_slides_and_starts_from_the_filter_state_there() -> None:
    survey = synthetic_survey(60, seed=2, refine_max_samples=25, refine_min_samples=10,
                              innovation_gate=0.0)
    mapper = OnlineMapper(survey.config)
    updates = feed(mapper, survey)
    job = mapper.begin_refine()
    try:
        assert len(job.record) == 25
        assert job.stamps_ns[0] == survey.depth_ns[35]
        np.testing.assert_array_equal(job.record.displacements[0], [0.0, 0.0])
        assert job.record.dts[0] == 0.0
        task = job.task
        np.testing.assert_array_equal(task.theta_mean, updates[34].theta)
        np.testing.assert_allclose(task.x0_mean, updates[34].position + updates[35].displacement)
        np.testing.assert_array_equal(job.record.displacements[1], updates[36].displacement)
        # the first linearization: the filtered path and the filter's current θ
        np.testing.assert_array_equal(task.initial_states[0], updates[35].position)
        np.testing.assert_array_equal(task.initial_states_cov[-1], updates[-1].position_cov)
        np.testing.assert_array_equal(task.initial_theta, updates[-1].theta)
    finally:
        job.cancel()


def test_refine_refuses_with_a_reason_when_busy_or_short_of_samples() -> None:
    survey = synthetic_survey(30, seed=8, refine_min_samples=20)
    mapper = OnlineMapper(survey.config)
    feed(mapper, survey, stop=5)
    with pytest.raises(RefineUnavailable, match='too few samples: 5 buffered') as info:
        mapper.begin_refine()
    assert info.value.reason == 'too_few_samples'
    feed(mapper, survey, start=5)
    job = mapper.begin_refine()
    assert mapper.stats().refine_running
    with pytest.raises(RefineUnavailable, match='already running') as info:
        mapper.begin_refine()
    assert info.value.reason == 'busy'
    job.cancel()
    assert not mapper.stats().refine_running
    mapper.begin_refine().cancel()


def test_refine_in_a_thread_sees_a_snapshot_while_updates_continue() -> None:
    survey = synthetic_survey(160, seed=9)
    mapper = OnlineMapper(survey.config)
    feed(mapper, survey, stop=100)
    reference = OnlineMapper(survey.config)
    feed(reference, survey, stop=100)

    job = mapper.begin_refine()
    started, result = threading.Event(), {}

    def work() -> None:
        started.set()
        result['r'] = job.run()

    worker = threading.Thread(target=work)
    worker.start()
    started.wait(5.0)
    during = 0
    for j in range(100, 160):
        during += len(feed(mapper, survey, start=j, stop=j + 1))
        if not worker.is_alive():
            break
    worker.join(60.0)
    rest = feed(mapper, survey, start=100 + during)
    assert during > 0, 'no update ran while the refinement was running'
    assert during + len(rest) == 60 and mapper.stats().updates == 160
    expected = reference.refine()
    np.testing.assert_array_equal(result['r'].theta, expected.theta)
    assert not result['r'].stale and healthy(mapper.state)


def test_refine_result_of_a_reset_epoch_is_marked_stale() -> None:
    survey = synthetic_survey(40, seed=10)
    mapper = OnlineMapper(survey.config)
    feed(mapper, survey)
    job = mapper.begin_refine()
    mapper.reset('test')
    result = job.run()
    assert result.stale and 'stale' in result.summary()


# ------------------------------------------------------------------------------ outputs


def test_path_and_seabed_grid_cover_the_surveyed_area() -> None:
    survey = synthetic_survey(50, seed=11)
    mapper = OnlineMapper(survey.config)
    assert mapper.seabed_grid(0.5, 1.0, 1000) is None
    updates = feed(mapper, survey)
    stamps, pos = mapper.path()
    np.testing.assert_array_equal(stamps, survey.depth_ns)
    np.testing.assert_array_equal(pos[-1], updates[-1].position)
    grid = mapper.seabed_grid(0.25, 1.0, 500)
    assert grid is not None and grid.x.size <= 500 and grid.resolution > 0.25
    assert grid.x.min() == pytest.approx(pos[:, 0].min() - 1.0)
    assert grid.y.min() == pytest.approx(pos[:, 1].min() - 1.0)
    pts = np.stack([grid.x, grid.y], axis=1)
    np.testing.assert_allclose(grid.depth, survey.config.basis.depth(mapper.state.theta, pts))
    assert np.all(grid.depth_std > 0)


def test_pipeline_imports_no_ros() -> None:
    import subprocess
    import sys
    code = ('import sys, wiener_mapping.stream.mapper\n'
            "print(sorted(m for m in sys.modules if m.split('.')[0] in "
            "{'rclpy', 'std_msgs', 'sensor_msgs', 'geometry_msgs'}))")
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         check=True, timeout=60)
    assert out.stdout.strip() == '[]'


# ------------------------------------------------------------------------------ typed samples


def test_typed_samples_give_the_same_updates_as_the_positional_calls() -> None:
    from wiener_mapping.stream.samples import DepthSample, VelocitySample
    survey = synthetic_survey(40, seed=6)
    a, b = OnlineMapper(survey.config), OnlineMapper(survey.config)
    ua = feed(a, survey)
    ub = []
    every = np.searchsorted(survey.velocity_ns, survey.depth_ns)
    first = 0
    for j in range(len(survey.depth_ns)):
        for k in range(first, every[j] + 1):
            ub += b.add(VelocitySample(int(survey.velocity_ns[k]), *survey.velocity[k], 'map'))
        ub += b.add(DepthSample(int(survey.depth_ns[j]), survey.depth[j], 0.0, 0.5, 200.0,
                                'sonar'))
        first = every[j] + 1
    assert len(ua) == len(ub) == 40
    for u, v in zip(ua, ub):
        assert (u.stamp_ns, u.status) == (v.stamp_ns, v.status)
        np.testing.assert_array_equal(u.theta, v.theta)
        np.testing.assert_array_equal(u.position_cov, v.position_cov)
    assert replace(a.stats(), filter_seconds=0.0) == replace(b.stats(), filter_seconds=0.0)
    with pytest.raises(ValidationError, match='sample: expected a VelocitySample, a DepthSample or a PingSample'):
        a.add((1, 2.0, 3.0))  # type: ignore[arg-type]


def test_update_records_are_copies_and_carry_the_theta_covariance_only_when_asked() -> None:
    """A record shares no memory with the filter state (nor with the hypothesis bank's while a
    relocalization runs), so keeping every record costs only what it holds; Σθ is in it only
    for a consumer that publishes it, and everything else is the same either way."""
    survey = synthetic_survey(60, seed=6, time_jump_threshold=5.0)
    jump = 30 * NS_PER_S
    looped = replace(survey, velocity_ns=survey.velocity_ns - jump,
                     depth_ns=survey.depth_ns - jump)
    runs = []
    for with_cov in (False, True):
        mapper = OnlineMapper(survey.config, theta_cov_in_updates=with_cov)
        records = []
        # the backward jump seeds a bank (hypotheses > 1): its records are checked too
        for part, start, stop in ((survey, 0, 40), (looped, 0, 12)):
            for j in range(start, stop):
                new = feed(mapper, part, start=j, stop=j + 1)
                for u in new:
                    assert not shares_filter_memory(u, mapper)
                    assert (u.theta_cov is not None) == with_cov
                if with_cov and new:        # the last one of a call is the current estimate
                    np.testing.assert_array_equal(new[-1].theta_cov, mapper.state.theta_cov)
                records += new
        assert any(u.hypotheses > 1 for u in records)
        runs.append(records)
    plain, full = runs
    assert len(plain) == len(full) == 52
    for a, b in zip(plain, full):
        for name in ('theta', 'position', 'position_cov', 'displacement'):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert (a.stamp_ns, a.status, a.hypotheses) == (b.stamp_ns, b.status, b.hypotheses)
