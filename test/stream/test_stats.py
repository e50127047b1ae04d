"""Counters and events on their own."""

from __future__ import annotations

import math

import pytest

from wiener_mapping.stream.inputs import DEPTH, DEPTH_REJECTIONS, VELOCITY, VELOCITY_REJECTIONS
from wiener_mapping.stream.stats import EVENTS_MAX, Counters, MapperStats


def _snapshot(c: Counters) -> MapperStats:
    return c.snapshot(sync_drops={}, theta_cov_trace=1.0, position_cov_trace=2.0,
                      record_samples=3, refine_running=False, last_stamp=[5, None])


def test_rejections_are_counted_per_reason_and_reported_once() -> None:
    c = Counters()
    for _ in range(3):
        c.reject(VELOCITY, 'stale', 7)
    c.reject(DEPTH, 'range_nan', 8)
    st = _snapshot(c)
    assert set(st.rejected['velocity']) == set(VELOCITY_REJECTIONS)
    assert set(st.rejected['depth']) == set(DEPTH_REJECTIONS)
    assert st.rejected['velocity']['stale'] == 3 and st.rejected['depth']['range_nan'] == 1
    events = c.pop_events()
    assert [e.kind for e in events] == ['rejected', 'rejected']
    assert events[0].message == ('velocity message rejected (stale, stamp 7 ns); further '
                                 'rejections are only counted')
    assert c.pop_events() == []


def test_updates_outlier_runs_and_innovation_rms() -> None:
    c = Counters(innovation_window=2)
    assert math.isnan(c.innovation_rms())
    c.count_update('outlier', 5.0)
    c.count_update('outlier', math.nan)
    assert c.consecutive_outliers == 2
    c.count_update('numerical', 3.0)
    assert c.consecutive_outliers == 2
    c.count_update('accepted', 4.0)
    st = _snapshot(c)
    assert (st.updates, st.accepted, st.outliers, st.consecutive_outliers) == (4, 1, 2, 0)
    assert st.innovation_rms == pytest.approx(math.sqrt((9.0 + 16.0) / 2))   # the last two


def test_reset_starts_an_epoch_and_keeps_the_counters() -> None:
    c = Counters()
    c.count_update('outlier', 1.0)
    c.count_reset('time jumped back by 6.000 s on velocity: reset')
    st = _snapshot(c)
    assert (st.resets, st.epoch, st.updates, st.consecutive_outliers) == (1, 1, 1, 0)
    assert st.last_reset_reason.startswith('time jumped back')
    assert math.isnan(st.innovation_rms)
    assert [e.kind for e in c.pop_events()] == ['reset']
    assert st.last_stamp_ns == {'velocity': 5, 'depth': None}


def test_events_are_bounded() -> None:
    c = Counters()
    for k in range(EVENTS_MAX + 10):
        c.event('numerical', str(k))
    events = c.pop_events()
    assert len(events) == EVENTS_MAX and events[0].message == '10'
