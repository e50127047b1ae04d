"""Tests of the ROS-free survey simulation: velocity profiles, seabeds and the simulator."""

from __future__ import annotations

import math

import numpy as np
import pytest

from wiener_mapping.models.fourier import FourierBasis
from wiener_mapping.errors import ValidationError
from wiener_mapping_sim.survey import multisine_input
from wiener_mapping_sim.trajectories import (
    LawnmowerVelocity,
    MultisineVelocity,
    RandomWalkVelocity,
    Seabed,
    SurveySimulator,
    check_ranges_representable,
    make_seabed,
    make_velocity_profile,
)

# Tolerances in standard errors: wide enough that a seeded test never flakes on a code change
# that merely reorders random draws, narrow enough to catch a wrong variance or rate.
Z = 5.0


def _variance_tolerance(var: float, n: int) -> float:
    """5 standard errors of a sample variance of n Gaussian draws."""
    return Z * var * math.sqrt(2.0 / n)


def _binomial_tolerance(p: float, n: int) -> float:
    return Z * math.sqrt(p * (1.0 - p) * n)


# -- multisine --------------------------------------------------------------------------------


def test_multisine_matches_spec_formula_with_time_in_seconds():
    t = np.array([0.0, 0.1, 1.0, 2.5, 17.3])
    v = MultisineVelocity()(t)
    freqs = np.array([3.0, 5.0, 10.0, 20.0, 100.0])
    expected = 4.5 * np.stack([np.cos(np.outer(t, freqs)).sum(1),
                               np.sin(np.outer(t, freqs)).sum(1)], axis=1)
    np.testing.assert_allclose(v, expected, rtol=0, atol=1e-12)
    # t is seconds: the sample at step k = 10 of dt = 0.1 s is u(1.0 s), not u(10)
    np.testing.assert_allclose(v[2], 4.5 * np.array([np.cos(freqs).sum(), np.sin(freqs).sum()]))
    np.testing.assert_allclose(MultisineVelocity()(np.arange(200) * 0.1),
                               multisine_input(200, 0.1), atol=1e-12)
    assert MultisineVelocity()(0.0).shape == (2,)


def test_multisine_position_is_the_integral_of_velocity():
    m = MultisineVelocity()
    t = np.linspace(0.0, 3.0, 300001)
    v = m(t)
    integral = np.concatenate([[[0.0, 0.0]], np.cumsum(0.5 * (v[1:] + v[:-1]), 0) * 1e-5])
    np.testing.assert_allclose(m.position(t)[::1000], integral[::1000], atol=1e-5)


# -- lawnmower --------------------------------------------------------------------------------


def test_lawnmower_stays_in_its_rectangle():
    lm = LawnmowerVelocity(leg_length=30.0, leg_spacing=2.3, n_legs=7, speed=1.5,
                           origin=(5.0, -3.0))
    x0, x1, y0, y1 = lm.bounds
    assert (x0, x1, y0, y1) == pytest.approx((5.0, 35.0, -3.0, -3.0 + 6 * 2.3))
    t = np.arange(0.0, 2.2 * lm.pass_duration, 0.01)
    p = lm.position(t)
    assert np.all(p[:, 0] >= x0 - 1e-9) and np.all(p[:, 0] <= x1 + 1e-9)
    assert np.all(p[:, 1] >= y0 - 1e-9) and np.all(p[:, 1] <= y1 + 1e-9)
    # both extremes are reached (the turns touch the edges)
    assert p[:, 0].min() == pytest.approx(x0, abs=1e-3)
    assert p[:, 0].max() == pytest.approx(x1, abs=1e-3)
    # integrating the velocity from the origin follows the same path (no jumps anywhere)
    dt = 1e-3
    tt = np.arange(0.0, lm.pass_duration, dt)
    dead_reckoned = np.array(lm.origin) + np.cumsum(lm(tt) * dt, axis=0)
    np.testing.assert_allclose(dead_reckoned, lm.position(tt + dt), atol=0.05)


def test_lawnmower_path_is_continuous_at_constant_speed():
    lm = LawnmowerVelocity()
    dt = 0.01
    t = np.arange(0.0, 2.5 * lm.pass_duration, dt)
    p = lm.position(t)
    steps = np.linalg.norm(np.diff(p, axis=0), axis=1)
    assert steps.max() <= lm.speed * dt * (1 + 1e-9)
    assert np.linalg.norm(lm(t), axis=1) == pytest.approx(lm.speed)
    assert np.allclose(p[0], lm.origin)


def test_lawnmower_covers_legs_at_the_given_spacing():
    lm = LawnmowerVelocity(leg_length=40.0, leg_spacing=2.3, n_legs=10, speed=1.5)
    t = np.arange(0.0, lm.pass_duration, 0.01)
    p, v = lm.position(t), lm(t)
    on_leg = np.abs(v[:, 1]) < 1e-9
    ys = np.unique(np.round(p[on_leg, 1], 9))
    np.testing.assert_allclose(ys, lm.leg_ordinates, atol=1e-9)
    np.testing.assert_allclose(np.diff(ys), 2.3, atol=1e-9)
    for y in ys:
        xs = p[on_leg & (np.abs(p[:, 1] - y) < 1e-9), 0]
        assert xs.max() - xs.min() >= 40.0 - 2.3 - 0.05  # straight part of every leg
    # legs alternate direction: east on even legs, west on odd legs
    for i, y in enumerate(ys):
        vx = v[on_leg & (np.abs(p[:, 1] - y) < 1e-9), 0]
        assert np.all(np.sign(vx) == (1 if i % 2 == 0 else -1))


def test_lawnmower_default_spacing_is_incommensurate_with_the_seabed_y_period():
    lm = LawnmowerVelocity()
    period_y = FourierBasis.preset('thesis').periods[1]
    assert period_y == pytest.approx(6.0)
    phases = np.mod(lm.leg_ordinates, period_y)
    # every leg sees its own phase of the 6 m y-terms (3 m spacing would give only two)
    assert len(np.unique(np.round(phases, 3))) == lm.n_legs
    assert len(np.unique(np.round(np.mod(np.arange(10) * 3.0, period_y), 3))) == 2


@pytest.mark.parametrize(('kwargs', 'match'), [
    ({'leg_length': 2.0, 'leg_spacing': 2.3}, 'leg_length: must exceed leg_spacing'),
    ({'n_legs': 0}, 'n_legs'),
    ({'speed': 0.0}, 'speed'),
    ({'origin': (0.0, 1.0, 2.0)}, 'origin'),
])
def test_lawnmower_rejects_bad_geometry(kwargs, match):
    with pytest.raises(ValidationError, match=match):
        LawnmowerVelocity(**kwargs)


# -- random walk ------------------------------------------------------------------------------


def test_random_walk_is_seeded_and_independent_of_query_order():
    t = np.arange(0.0, 400.0, 0.05)  # crosses several generation blocks (102.4 s each)
    a = RandomWalkVelocity(seed=7)(t)
    b = RandomWalkVelocity(seed=7)
    late_first = b(t[::-1])[::-1]
    np.testing.assert_array_equal(a, late_first)
    np.testing.assert_array_equal(a[::97], np.stack([b(ti) for ti in t[::97]]))
    assert not np.allclose(a, RandomWalkVelocity(seed=8)(t))


def test_random_walk_is_smooth_with_bounded_acceleration():
    rw = RandomWalkVelocity(seed=3, mean_speed=1.5, speed_std=0.5, turn_rate_std=0.2,
                            correlation_time=5.0, max_acceleration=0.3)
    dt = 0.01
    t = np.arange(0.0, 3000.0, dt)
    v = rw(t)
    accel = np.linalg.norm(np.diff(v, axis=0), axis=1) / dt
    assert accel.max() <= rw.acceleration_bound * (1 + 1e-9)
    speed = np.linalg.norm(v, axis=1)
    assert speed.min() >= 0.0 and speed.max() <= rw.max_speed + 1e-9
    # it actually wanders: speed varies and the heading turns through more than a full circle
    assert speed.std() > 0.1
    heading = np.unwrap(np.arctan2(v[:, 1], v[:, 0]))
    assert np.ptp(heading) > 2 * np.pi


def test_random_walk_rejects_negative_time():
    with pytest.raises(ValidationError, match='t: the random walk starts at t = 0'):
        RandomWalkVelocity()(-1.0)


def test_make_velocity_profile_by_name():
    assert isinstance(make_velocity_profile('multisine'), MultisineVelocity)
    lm = make_velocity_profile('lawnmower', origin=(1.0, 2.0), leg_spacing=2.3)
    assert isinstance(lm, LawnmowerVelocity) and lm.origin == (1.0, 2.0)
    assert isinstance(make_velocity_profile('random_walk', seed=2), RandomWalkVelocity)
    with pytest.raises(ValidationError, match="unknown kind 'spiral'"):
        make_velocity_profile('spiral')
    with pytest.raises(ValidationError, match="trajectory 'multisine'"):
        make_velocity_profile('multisine', leg_spacing=1.0)


# -- seabeds ----------------------------------------------------------------------------------


@pytest.mark.parametrize('seed', range(5))
def test_survey_seabed_is_positive_over_the_survey_area_and_states_its_prior(seed):
    seabed = make_seabed('survey', seed=seed)
    theta = np.asarray(seabed.theta)
    assert theta[0] == 40.0
    assert np.all((theta[1:] >= 0.2) & (theta[1:] <= 0.8))
    prior = seabed.prior
    assert prior is not None
    np.testing.assert_allclose(prior.lower, [35.0] + [0.2] * 10)
    np.testing.assert_allclose(prior.upper, [45.0] + [0.8] * 10)
    lm = LawnmowerVelocity()
    x0, x1, y0, y1 = lm.bounds
    gx, gy = np.meshgrid(np.linspace(x0, x1, 401), np.linspace(y0, y1, 208))
    depth = seabed.depth(np.stack([gx, gy], axis=-1))
    assert depth.min() > 0.5  # above the default min_range of the sonar
    extremes = check_ranges_representable(seabed, 0.5, 200.0)
    assert extremes.exact and extremes.min <= depth.min() + 1e-9
    assert extremes.max >= depth.max() - 1e-9


def test_depth_range_finds_the_extremes_of_a_periodic_seabed():
    seabed = make_seabed('thesis', seed=4)
    ext = seabed.depth_range()
    pts = np.random.default_rng(0).uniform(-50.0, 50.0, size=(200000, 2))
    h = seabed.depth(pts)
    grad = float(np.abs(np.asarray(seabed.theta[1:])).sum() * 2 * 2 * np.pi / 6.0)
    slack = grad * 0.02  # the grid spacing times the steepest possible slope
    assert h.min() >= ext.min - slack and h.max() <= ext.max + slack
    assert seabed.depth(ext.argmin) == pytest.approx(ext.min)


def test_thesis_seabed_with_negative_depths_is_refused_clearly():
    seabed = make_seabed('thesis', seed=0)
    assert seabed.prior is not None
    np.testing.assert_allclose(seabed.prior.lower, 2.0)
    np.testing.assert_allclose(seabed.prior.upper, 8.0)
    assert np.all((np.asarray(seabed.theta) >= 2) & (np.asarray(seabed.theta) <= 8))
    assert seabed.depth_range().min < 0
    with pytest.raises(ValidationError, match=r"seabed 'thesis' has negative depths .*REP-117"
                       r".*allow_negative_ranges"):
        check_ranges_representable(seabed, 0.5, 200.0)


def test_seabed_beyond_max_range_is_refused():
    with pytest.raises(ValidationError, match='beyond max_range 30.0 m'):
        check_ranges_representable(make_seabed('survey'), 0.5, 30.0)


def test_explicit_seabed_needs_eleven_coefficients():
    theta = [20.0] + [0.5] * 10
    seabed = make_seabed('explicit', theta=theta)
    np.testing.assert_array_equal(seabed.theta, theta)
    assert seabed.prior is None and 'no matching prior box' in seabed.describe()
    with pytest.raises(ValidationError, match="'explicit' needs the coefficients"):
        make_seabed('explicit')
    with pytest.raises(ValidationError, match=r'theta: expected shape \(11,\)'):
        make_seabed('explicit', theta=[1.0, 2.0])
    with pytest.raises(ValidationError, match="unknown kind 'flat'"):
        make_seabed('flat')


# -- simulator --------------------------------------------------------------------------------


def _sim(**kwargs) -> SurveySimulator:
    velocity = kwargs.pop('velocity', MultisineVelocity())
    seabed = kwargs.pop('seabed', make_seabed('survey', seed=1))
    return SurveySimulator(velocity, seabed, **kwargs)


def test_process_noise_has_the_wiener_model_variance():
    q, dt, n = 0.02, 0.1, 20000
    log = _sim(process_noise_density=q, dt=dt, seed=11).run(n)
    np.testing.assert_allclose(log.times, np.arange(n) * dt)
    # the measured velocity is v(t_k); the true step differs from v(t_k)·dt by w_k ~ N(0, q dt I)
    np.testing.assert_allclose(log.velocities, MultisineVelocity()(log.times), atol=1e-12)
    w = np.diff(log.positions, axis=0) - log.velocities[:-1] * dt
    var = q * dt
    m = w.shape[0]
    assert np.abs(w.mean(axis=0)).max() < Z * math.sqrt(var / m)
    cov = np.cov(w.T)
    assert np.abs(np.diag(cov) - var).max() < _variance_tolerance(var, m)
    assert abs(cov[0, 1]) < Z * var / math.sqrt(m)


def test_zero_process_noise_dead_reckons_exactly_from_the_initial_position():
    log = _sim(process_noise_density=0.0, initial_position=(3.2, 2.8)).run(100)
    np.testing.assert_allclose(log.positions[0], [3.2, 2.8])
    expected = np.array([3.2, 2.8]) + np.concatenate(
        [[[0.0, 0.0]], np.cumsum(log.velocities[:-1] * 0.1, axis=0)])
    np.testing.assert_allclose(log.positions, expected, atol=1e-9)


def test_depths_are_h_theta_of_the_true_position_plus_noise_of_the_right_variance():
    sv2 = 0.04
    sim = _sim(sonar_variance=sv2, sonar_rate_hz=10.0, process_noise_density=0.01, seed=5)
    log = sim.run(20000)
    # pings aligned with the ticks see exactly the tick positions
    np.testing.assert_allclose(log.sonar_times, log.times, atol=1e-12)
    np.testing.assert_array_equal(log.sonar_positions, log.positions)
    np.testing.assert_allclose(log.sonar_true_depths, sim.seabed.depth(log.sonar_positions),
                               atol=1e-12)
    e = log.sonar_depths - log.sonar_true_depths
    n = e.size
    assert abs(e.mean()) < Z * math.sqrt(sv2 / n)
    assert abs(e.var(ddof=1) - sv2) < _variance_tolerance(sv2, n)
    assert np.all(log.sonar_depths > 0)


def test_sonar_rate_and_jitter_position_interpolated_at_the_ping_time():
    jitter = 0.05
    sim = _sim(sonar_rate_hz=2.0, sonar_jitter=jitter, dt=0.1, seed=2)
    log = sim.run(2001)  # 200 s
    nominal = np.arange(log.sonar_times.size) * 0.5
    assert log.sonar_times.size == 401
    offset = log.sonar_times - nominal
    assert np.all(np.abs(offset) <= jitter + 1e-12) and np.all(np.diff(log.sonar_times) > 0)
    assert offset.std() > jitter / 4  # really jittered (uniform: std = J/√3)
    # the ping sees the true position interpolated between the ticks around its time
    for axis in range(2):
        np.testing.assert_allclose(log.sonar_positions[:, axis],
                                   np.interp(log.sonar_times, log.times, log.positions[:, axis]),
                                   atol=1e-9)


def test_jitter_must_keep_pings_in_order():
    with pytest.raises(ValidationError, match='sonar_jitter: must be below half the sonar period'):
        _sim(sonar_rate_hz=2.0, sonar_jitter=0.25)


def test_dropout_and_outlier_rates_within_binomial_tolerance():
    p_drop, p_out, mag, sv2 = 0.2, 0.1, 5.0, 0.01
    n = 20000
    sim = _sim(dropout_probability=p_drop, outlier_probability=p_out, outlier_magnitude=mag,
               sonar_variance=sv2, seed=9)
    log = sim.run(n)
    assert sim.pings == n
    kept = log.sonar_times.size
    assert sim.dropped == n - kept
    assert abs(sim.dropped - p_drop * n) < _binomial_tolerance(p_drop, n)
    assert abs(int(log.sonar_outliers.sum()) - p_out * kept) < _binomial_tolerance(p_out, kept)
    assert sim.outliers == int(log.sonar_outliers.sum())
    e = log.sonar_depths - log.sonar_true_depths
    sd = math.sqrt(sv2)
    assert np.all(np.abs(np.abs(e[log.sonar_outliers]) - mag) < 6 * sd)
    assert np.all(np.abs(e[~log.sonar_outliers]) < 6 * sd)
    signs = np.sign(e[log.sonar_outliers])
    assert 0.4 < np.mean(signs > 0) < 0.6
    # independent streams: dropouts and outliers leave the trajectory unchanged
    plain = _sim(sonar_variance=sv2, seed=9).run(n)
    np.testing.assert_array_equal(plain.positions, log.positions)


def test_range_limits_turn_out_of_range_readings_into_rep117_infinities():
    sim = _sim(outlier_probability=0.5, outlier_magnitude=100.0, range_limits=(0.5, 100.0),
               seed=4)
    log = sim.run(2000)
    out = log.sonar_outliers
    up = log.sonar_depths[out & (log.sonar_depths > 0)]
    down = log.sonar_depths[out & (log.sonar_depths < 0)]
    assert up.size > 0 and down.size > 0
    assert np.all(np.isposinf(up)) and np.all(np.isneginf(down))
    assert np.all(np.isfinite(log.sonar_depths[~out]))


def test_raw_mode_returns_negative_depths_of_the_thesis_seabed():
    sim = _sim(seabed=make_seabed('thesis', seed=0), range_limits=None)
    log = sim.run(3000)
    assert np.any(log.sonar_depths < 0) and np.all(np.isfinite(log.sonar_depths))


def test_simulator_is_seeded():
    kwargs = {'velocity': RandomWalkVelocity(seed=1), 'sonar_jitter': 0.02,
              'dropout_probability': 0.1, 'outlier_probability': 0.05}
    a = _sim(seed=3, **kwargs).run(500)
    kwargs['velocity'] = RandomWalkVelocity(seed=1)
    b = _sim(seed=3, **kwargs).run(500)
    c = _sim(seed=4, **kwargs).run(500)
    for name in ('positions', 'sonar_times', 'sonar_depths', 'sonar_outliers'):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    assert not np.array_equal(a.positions, c.positions)


def test_tick_contract_and_argument_validation():
    sim = _sim(sonar_rate_hz=5.0, dt=0.1)
    first = sim.tick()
    assert first.index == 0 and first.time == 0.0 and len(first.sonar) == 1
    second = sim.tick()
    assert second.index == 1 and second.sonar == ()  # the 5 Hz pings fall on even ticks
    assert sim.tick().sonar[0].time == pytest.approx(0.2)
    assert sim.tick_index == 3 and sim.time == pytest.approx(0.3)
    for kwargs, match in [({'dropout_probability': 1.5}, 'dropout_probability'),
                          ({'sonar_rate_hz': 0.0}, 'sonar_rate_hz'),
                          ({'dt': -0.1}, 'dt'),
                          ({'range_limits': (5.0, 1.0)}, 'range_limits'),
                          ({'seed': -1}, 'seed'),
                          ({'initial_position': (1.0,)}, 'initial_position')]:
        with pytest.raises(ValidationError, match=match):
            _sim(**kwargs)
    assert isinstance(Seabed.survey(), Seabed)


# -- vehicle sensors ----------------------------------------------------------------------------


def test_a_jittered_ping_sees_the_heading_interpolated_between_the_ticks() -> None:
    """A ping between two ticks takes the heading of its own time (linear between the ticks'
    headings, as the position), so the returns rotated by the interpolated AHRS yaw (what
    ``VehicleInputs`` does, docs/vehicle.md §1) land on the true footprints. Noise-free beams
    (range and pointing std 0): the footprints must agree to rounding; a ping that took the
    later tick's heading would be off by the yaw rate × the offset × the beam's reach (cm on
    this fast-turning multisine survey)."""
    from wiener_mapping_sim.trajectories import VehicleSimulator
    velocity = MultisineVelocity(amplitude=1.0)
    survey = SurveySimulator(velocity, Seabed.survey(seed=1), dt=0.1, sonar_rate_hz=10.0,
                             sonar_jitter=0.03, seed=4)
    vehicle = VehicleSimulator(survey, altitude=10.0, heading_std=0.0, beams=16,
                               range_std=0.0, angle_std=0.0)
    prev = None
    worst = checked = 0
    for _ in range(300):
        vt = vehicle.tick()
        for ping in vt.pings:
            if prev is None or ping.returns is None:
                continue
            t0, t1 = vt.tick.time - survey.dt, vt.tick.time
            a = (ping.sonar.time - t0) / (t1 - t0)
            yaw = prev + a * math.remainder(vt.heading - prev, 2.0 * math.pi)
            assert ping.heading == pytest.approx(yaw, abs=1e-12)
            c, s = math.cos(yaw), math.sin(yaw)
            ok = np.isfinite(ping.returns).all(axis=1)
            across = ping.returns[ok, 1]
            points = ping.sonar.position + across[:, None] * np.array([-s, c])
            worst = max(worst, float(np.abs(points - ping.true_points[ok]).max()))
            checked += 1
        prev = vt.heading
    assert checked > 200
    assert worst < 1e-9
