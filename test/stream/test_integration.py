"""Velocity integration on its own: both rules, the gap, trimming, the first step."""

from __future__ import annotations

import numpy as np
import pytest

from wiener_mapping.errors import ValidationError
from wiener_mapping.stream.integration import NS_PER_S, VelocityIntegrator

T = 1_700_000_000 * NS_PER_S
MS = 1_000_000


def _feed(rule: str, samples: list[tuple[float, float, float]]) -> VelocityIntegrator:
    vi = VelocityIntegrator(rule)
    for t, vx, vy in samples:
        vi.append(T + round(t * 1000) * MS, vx, vy)
    return vi


def test_first_step_is_zero_and_sets_the_start() -> None:
    vi = _feed('zero_order_hold', [(0.0, 1.0, 2.0)])
    disp, dt, gap = vi.step(T, T)
    np.testing.assert_array_equal(disp, [0.0, 0.0])
    assert (dt, gap, vi.last_pair_ns) == (0.0, 0.0, T)


def test_zero_order_hold_holds_each_sample_until_the_next() -> None:
    vi = _feed('zero_order_hold', [(0.0, 1.0, 0.0), (0.3, 2.0, -1.0), (0.7, 0.0, 4.0)])
    vi.step(T, T)
    t1 = T + 1000 * MS
    disp, dt, gap = vi.step(t1, t1)
    np.testing.assert_allclose(disp, [0.3 * 1.0 + 0.4 * 2.0, 0.4 * -1.0 + 0.3 * 4.0], atol=1e-12)
    assert dt == 1.0
    assert gap == pytest.approx(0.4)


def test_trapezoid_is_exact_for_piecewise_linear_velocity() -> None:
    ts = np.linspace(0.0, 1.0, 11)
    vi = _feed('trapezoid', [(t, 1.0 + 2.0 * t, -t) for t in ts])
    vi.step(T, T)
    disp, _, gap = vi.step(T + NS_PER_S, T + NS_PER_S)
    np.testing.assert_allclose(disp, [2.0, -0.5], atol=1e-12)
    assert gap == pytest.approx(0.1)


def test_samples_after_the_pairs_velocity_stamp_are_not_used() -> None:
    # the cap makes the result independent of how the two streams interleave
    vi = _feed('zero_order_hold', [(0.0, 1.0, 0.0), (0.5, 3.0, 0.0), (0.9, 100.0, 0.0)])
    vi.step(T, T)
    disp, _, _ = vi.step(T + NS_PER_S, T + 500 * MS)
    np.testing.assert_allclose(disp, [0.5 + 0.5 * 3.0, 0.0], atol=1e-12)


def test_no_samples_in_a_step_is_one_gap_of_the_whole_step() -> None:
    vi = VelocityIntegrator()
    vi.step(T, T)
    disp, dt, gap = vi.step(T + 2 * NS_PER_S, T)
    np.testing.assert_array_equal(disp, [0.0, 0.0])
    assert dt == gap == 2.0


def test_trim_keeps_the_last_sample_at_or_before_the_pair() -> None:
    vi = _feed('zero_order_hold', [(0.0, 1.0, 0.0), (0.1, 1.0, 0.0), (0.2, 5.0, 0.0),
                                   (0.3, 1.0, 0.0)])
    vi.step(T + 250 * MS, T + 200 * MS)
    assert len(vi) == 2       # 0.2 (brackets the next step) and 0.3
    disp, _, _ = vi.step(T + 350 * MS, T + 300 * MS)
    np.testing.assert_allclose(disp, [0.05 * 5.0 + 0.05 * 1.0, 0.0], atol=1e-12)


def test_buffer_is_capped_and_clear_forgets_everything() -> None:
    vi = VelocityIntegrator(max_samples=3)
    for k in range(5):
        vi.append(T + k, 1.0, 0.0)
    assert len(vi) == 3
    vi.step(T + 10, T + 10)
    vi.clear()
    assert len(vi) == 0 and vi.last_pair_ns is None


def test_unknown_rule_names_the_parameter() -> None:
    with pytest.raises(ValidationError, match='velocity_integration: expected one of'):
        VelocityIntegrator('simpson')
