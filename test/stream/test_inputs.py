"""Per-stream input checks on their own: each rejection reason, its order, the time jump."""

from __future__ import annotations

import math

import pytest

from wiener_mapping.errors import ValidationError
from wiener_mapping.stream.inputs import (DEPTH, DEPTH_REJECTIONS, REJECTIONS, VELOCITY,
                                          VELOCITY_REJECTIONS, InputChecks, depth_variance,
                                          frame_matches, range_rejection)

S = 1_000_000_000
T = 1_700_000_000 * S


def test_rejection_tables_are_per_stream_and_in_check_order() -> None:
    assert REJECTIONS[VELOCITY] == VELOCITY_REJECTIONS
    assert REJECTIONS[DEPTH] == DEPTH_REJECTIONS
    assert VELOCITY_REJECTIONS[:2] == DEPTH_REJECTIONS[:2] == ('zero_stamp', 'wrong_frame')
    assert VELOCITY_REJECTIONS[-3:] == DEPTH_REJECTIONS[-3:] == (
        'duplicate_stamp', 'stale', 'backward_stamp')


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
    c = InputChecks('map', 'sonar')
    assert c.check_velocity(0, 1.0, 0.0, 'map', None) == 'zero_stamp'
    assert c.check_velocity(0, math.nan, 0.0, 'odom', None) == 'zero_stamp'   # first applies
    assert c.check_velocity(T, math.nan, 0.0, 'odom', None) == 'wrong_frame'
    assert c.check_velocity(T, math.nan, 0.0, 'map', None) == 'non_finite'
    assert c.last_stamp == [None, None]
    assert c.check_velocity(T, 1.0, 0.0, '/map', None) is None
    assert c.last_stamp == [T, None]
    assert c.check_velocity(T, 1.0, 0.0, 'map', None) == 'duplicate_stamp'
    assert c.check_velocity(T - 1, 1.0, 0.0, 'map', None) == 'backward_stamp'
    # stale: strictly before the last pair (a sample at the pair time shapes the next step)
    assert c.check_velocity(T + 5, 1.0, 0.0, 'map', T + 6) == 'stale'
    assert c.check_velocity(T + 6, 1.0, 0.0, 'map', T + 6) is None


def test_depth_checks_in_order() -> None:
    c = InputChecks('map', 'sonar')
    assert c.check_depth(T, math.nan, 0.5, 200.0, 'base_link', None) == 'wrong_frame'
    assert c.check_depth(T, math.nan, 0.5, 200.0, 'sonar', None) == 'range_nan'
    assert c.check_depth(T, 40.0, 0.5, 200.0, 'sonar', None) is None
    assert c.check_depth(T, 40.0, 0.5, 200.0, 'sonar', None) == 'duplicate_stamp'
    # stale: at or before the last pair
    assert c.check_depth(T + 5, 40.0, 0.5, 200.0, 'sonar', T + 5) == 'stale'
    assert c.check_depth(T - 1, 40.0, 0.5, 200.0, 'sonar', None) == 'backward_stamp'
    assert c.last_stamp == [None, T]


def test_a_backward_jump_calls_the_hook_then_checks_the_message_as_new() -> None:
    messages: list[str] = []
    c = InputChecks(time_jump_threshold=5.0)

    def hook(message: str) -> None:
        messages.append(message)
        c.reset()

    c = InputChecks(time_jump_threshold=5.0, on_time_jump=hook)
    assert c.check_velocity(T, 1.0, 0.0, '', None) is None
    assert c.check_depth(T, 40.0, 0.0, math.inf, '', None) is None
    # 4.9 s back: an ordinary backward stamp
    assert c.check_velocity(T - 49 * S // 10, 1.0, 0.0, '', T) == 'stale'
    assert messages == []
    # 6 s back: a new epoch; the message is then checked against nothing (not stale)
    assert c.check_velocity(T - 6 * S, 1.0, 0.0, '', T) is None
    assert messages == ['time jumped back by 6.000 s on velocity: reset']
    assert c.last_stamp == [T - 6 * S, None]
    # the jump is detected before the value checks: a bad reading still resets, then is rejected
    assert c.check_depth(T - 7 * S, math.nan, 0.0, math.inf, '', None) == 'range_nan'
    assert messages == messages[:1]      # depth had no stamp left after the first reset
    # zero stamps and wrong frames never reset
    c2 = InputChecks('map', time_jump_threshold=1.0, on_time_jump=hook)
    assert c2.check_velocity(T, 1.0, 0.0, 'map', None) is None
    assert c2.check_velocity(T - 10 * S, 1.0, 0.0, 'odom', None) == 'wrong_frame'
    assert len(messages) == 1


def test_without_a_hook_a_jump_only_forgets_the_stamps() -> None:
    c = InputChecks(time_jump_threshold=1.0)
    assert c.check_velocity(T, 1.0, 0.0, '', None) is None
    assert c.check_depth(T, 40.0, 0.0, math.inf, '', None) is None
    assert c.check_depth(T - 2 * S, 40.0, 0.0, math.inf, '', T) is None
    assert c.last_stamp == [None, T - 2 * S]


@pytest.mark.parametrize(('kwargs', 'match'), [
    ({'velocity_frame': 3}, 'velocity_frame: expected a string'),
    ({'depth_frame': None}, 'depth_frame: expected a string'),
    ({'time_jump_threshold': 0.0}, 'time_jump_threshold: expected a finite positive'),
])
def test_bad_settings_name_the_parameter(kwargs: dict, match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        InputChecks(**kwargs)
