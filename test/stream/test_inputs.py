"""Per-stream input checks on their own: each rejection reason, its order, the stamp gate."""

from __future__ import annotations

import math

import pytest

from wiener_mapping.errors import ValidationError
from wiener_mapping.stream.inputs import (ACCELERATION_REANCHOR, DEPTH, DEPTH_REJECTIONS,
                                          REJECTIONS, VELOCITY, VELOCITY_REJECTIONS, InputChecks,
                                          StampGate, depth_variance, frame_matches,
                                          range_rejection)

S = 1_000_000_000
T = 1_700_000_000 * S


def test_rejection_tables_are_per_stream_and_in_check_order() -> None:
    assert REJECTIONS[VELOCITY] == VELOCITY_REJECTIONS
    assert REJECTIONS[DEPTH] == DEPTH_REJECTIONS
    assert VELOCITY_REJECTIONS[:2] == DEPTH_REJECTIONS[:2] == ('zero_stamp', 'wrong_frame')
    assert VELOCITY_REJECTIONS[-4:] == DEPTH_REJECTIONS[-4:] == (
        'duplicate_stamp', 'stale', 'backward_stamp', 'time_outlier')


@pytest.mark.parametrize(('expected', 'frame', 'ok'), [
    ('', 'anything', True), ('map', 'map', True), ('map', '/map', True), ('/map', 'map', True),
    ('map', 'odom', False), ('map', '', False), ('sonar', None, False)])
def test_frame_match_ignores_a_leading_slash_and_empty_accepts_any(expected: str, frame: str,
                                                                   ok: bool) -> None:
    assert frame_matches(expected, frame) is ok


@pytest.mark.parametrize(('y', 'lo', 'hi', 'reason'), [
    (math.nan, 0.5, 200.0, 'range_nan'), (-math.inf, 0.5, 200.0, 'range_too_close'),
    (math.inf, 0.5, 200.0, 'range_no_return'), (-1.0, -5.0, 200.0, 'negative_range'),
    (0.2, 0.5, 200.0, 'below_min_range'), (250.0, 0.5, 200.0, 'above_max_range'),
    (40.0, 0.5, 200.0, None), (40.0, math.nan, math.nan, None), (0.5, 0.5, 0.5, None)])
def test_rep117_range_reasons(y: float, lo: float, hi: float, reason: str | None) -> None:
    assert range_rejection(y, lo, hi) == reason


def test_depth_variance_falls_back_unless_finite_and_positive() -> None:
    assert depth_variance(0.5, 0.01) == 0.5
    for bad in (0.0, -1.0, math.nan, math.inf):
        assert depth_variance(bad, 0.01) == 0.01


def test_velocity_checks_in_order_and_accepted_stamps_are_remembered() -> None:
    c = InputChecks('map', 'sonar', max_speed=10.0, max_acceleration=5.0)
    assert c.check_velocity_value(0, 1.0, 0.0, 'map') == 'zero_stamp'
    assert c.check_velocity_value(0, math.nan, 0.0, 'odom') == 'zero_stamp'   # first applies
    assert c.check_velocity_value(T, math.nan, 0.0, 'odom') == 'wrong_frame'
    assert c.check_velocity_value(T, math.nan, 0.0, 'map') == 'non_finite'
    assert c.check_velocity_value(T, 8.0, 6.1, 'map') == 'too_fast'          # 10.06 m/s
    assert c.check_velocity_value(T, 8.0, 6.0, '/map') is None               # exactly 10
    assert c.last_stamp == [None, None]
    assert c.check_velocity(T, 1.0, 0.0, None) is None
    assert c.last_stamp == [T, None]
    assert c.check_velocity(T, 1.0, 0.0, None) == 'duplicate_stamp'
    assert c.check_velocity(T - 1, 1.0, 0.0, None) == 'backward_stamp'
    # stale: strictly before the last pair (a sample at the pair time shapes the next step)
    assert c.check_velocity(T + 5, 1.0, 0.0, T + 6) == 'stale'
    assert c.check_velocity(T + 6, 1.0, 0.0, T + 6) is None


def test_depth_checks_in_order() -> None:
    c = InputChecks('map', 'sonar')
    assert c.check_depth_value(T, math.nan, 0.5, 200.0, 'base_link') == 'wrong_frame'
    assert c.check_depth_value(T, math.nan, 0.5, 200.0, 'sonar') == 'range_nan'
    assert c.check_depth_value(T, 40.0, 0.5, 200.0, 'sonar') is None
    assert c.check_depth(T, None) is None
    assert c.check_depth(T, None) == 'duplicate_stamp'
    # stale: at or before the last pair
    assert c.check_depth(T + 5, T + 5) == 'stale'
    assert c.check_depth(T - 1, None) == 'backward_stamp'
    assert c.last_stamp == [None, T]


def test_acceleration_limit_rejects_a_jump_and_reanchors_after_a_run() -> None:
    c = InputChecks(max_acceleration=5.0)
    assert c.check_velocity(T, 1.0, 0.0, None) is None
    # 0.6 m/s in 0.1 s = 6 m/s^2: too much; 0.5 m/s in 0.1 s is exactly the limit
    assert c.check_velocity(T + S // 10, 1.6, 0.0, None) == 'too_accelerating'
    assert c.check_velocity(T + 2 * S // 10, 2.0, 0.0, None) is None     # 1 m/s in 0.2 s
    # a lasting change (the sensor was right): rejected ACCELERATION_REANCHOR times, then taken
    reasons = [c.check_velocity(T + S // 5 + (1 + k) * S // 100, 9.0, 0.0, None)
               for k in range(7)]
    assert reasons == ['too_accelerating'] * ACCELERATION_REANCHOR + [None, None]


def _gate_run(gate: StampGate, items: list[tuple[int, int]]) -> list:
    return [gate.offer(stream, stamp, (stream, stamp)) for stream, stamp in items]


def test_a_lone_far_stamp_is_held_then_voided_by_the_next_normal_message() -> None:
    g = StampGate(threshold=5.0, confirm=4)
    assert g.offer(VELOCITY, T, 'a').released == [(VELOCITY, T, 'a')]
    for far in (T + 10**6 * S, T - 10 * S):
        res = g.offer(VELOCITY, far, 'x')
        assert res.released == [] and res.outliers == [] and g.held(VELOCITY) == 1
        res = g.offer(DEPTH, T + S // 10, 'b')     # a normal message on either stream
        assert res.released == [(DEPTH, T + S // 10, 'b')]
        assert res.outliers == [(VELOCITY, far)] and res.jump is None
    # three pairs stamped 10 s back, then the streams go on: all six are outliers
    back = [(s, T - 10 * S + k * S // 10) for k in range(3) for s in (VELOCITY, DEPTH)]
    held = _gate_run(g, back)
    assert all(r.released == [] for r in held)
    res = g.offer(VELOCITY, T + 2 * S // 10, 'c')
    assert sorted(res.outliers) == sorted(back) and res.jump is None


def test_a_forward_run_on_one_stream_confirms_a_gap_and_releases_every_held_message() -> None:
    g = StampGate(threshold=5.0, confirm=3)
    _gate_run(g, [(VELOCITY, T), (DEPTH, T)])
    later = [(VELOCITY, T + 60 * S + k * S // 10) for k in range(3)]
    res = _gate_run(g, later)
    assert [r.jump for r in res] == [None, None, 'forward']
    assert res[-1].released == [(s, t, (s, t)) for s, t in later]
    assert res[-1].jump_s == pytest.approx(60.0)
    # the depth stream then resumes normally (within the threshold of the velocity)
    assert g.offer(DEPTH, T + 60 * S, 'd').released == [(DEPTH, T + 60 * S, 'd')]


def test_a_backward_jump_needs_a_consistent_run_on_both_streams() -> None:
    g = StampGate(threshold=5.0, confirm=3)
    _gate_run(g, [(VELOCITY, T), (DEPTH, T)])
    back = T - 60 * S
    res = _gate_run(g, [(VELOCITY, back + k * S // 10) for k in range(4)])
    assert all(r.jump is None and not r.released for r in res)    # velocity alone: held
    res = _gate_run(g, [(DEPTH, back + k * S // 10 + 1) for k in range(3)])
    assert [r.jump for r in res] == [None, None, 'backward']
    released = res[-1].released
    assert len(released) == 7 and [m[1] for m in released] == sorted(m[1] for m in released)
    assert res[-1].jump_s == pytest.approx(-60.0)
    assert g.newest == [back + 3 * S // 10, back + 2 * S // 10 + 1]


def test_the_held_run_is_bounded_and_restarts_on_an_inconsistent_stamp() -> None:
    g = StampGate(threshold=5.0, confirm=2, max_held=8)
    _gate_run(g, [(VELOCITY, T), (DEPTH, T)])
    # backward on velocity only: at most max_held held, the oldest become outliers
    res = _gate_run(g, [(VELOCITY, T - 60 * S + k) for k in range(10)])
    assert g.held(VELOCITY) == 8 and sum(len(r.outliers) for r in res) == 2
    # a held stamp that does not continue the run (far from it) starts it over
    res = g.offer(VELOCITY, T - 30 * S, 'x')
    assert len(res.outliers) == 8 and g.held(VELOCITY) == 1


@pytest.mark.parametrize(('kwargs', 'match'), [
    ({'velocity_frame': 3}, 'velocity_frame: expected a string'),
    ({'depth_frame': None}, 'depth_frame: expected a string'),
    ({'max_speed': 0.0}, 'max_speed: expected a finite positive'),
    ({'max_acceleration': -1.0}, 'max_acceleration: expected a finite positive'),
])
def test_bad_settings_name_the_parameter(kwargs: dict, match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        InputChecks(**kwargs)


def test_bad_gate_settings_name_the_parameter() -> None:
    with pytest.raises(ValidationError, match='time_jump_threshold: expected a finite positive'):
        StampGate(threshold=0.0)
