"""The refine window on its own: sliding, carry, gap inflation as step length, busy flag."""

from __future__ import annotations

import numpy as np
import pytest

from wiener_mapping.errors import ValidationError
from wiener_mapping.stream.refine_window import (RefineUnavailable, RefineWindow,
                                                 window_record)


def _add(w: RefineWindow, k: int, accepted: bool = True, extra: float = 0.0) -> None:
    w.add(1000 + k, np.array([1.0 * k, -0.5]), 0.5, extra, 40.0 + k, 0.01, ('prior', k),
          accepted)


def test_window_slides_and_keeps_the_prior_object_as_given() -> None:
    w = RefineWindow(3, 2, 0.01)
    for k in range(5):
        _add(w, k)
    samples = w.begin()
    assert [s.stamp_ns for s in samples] == [1002, 1003, 1004]
    assert samples[0].prior == ('prior', 2)
    w.finish()


def test_non_accepted_steps_are_carried_into_the_next_sample() -> None:
    w = RefineWindow(10, 2, 0.01)
    _add(w, 0)
    _add(w, 1, accepted=False)
    _add(w, 2, accepted=False)
    _add(w, 3)
    assert len(w) == 2
    last = w.begin()[-1]
    assert last.displacement == (1.0 + 2.0 + 3.0, -1.5)
    assert last.dt == pytest.approx(1.5)
    assert last.depth == 43.0


def test_gap_inflation_enters_as_extra_step_length() -> None:
    w = RefineWindow(10, 2, noise_rate=0.02)
    _add(w, 0)
    _add(w, 1, extra=0.1)                       # 0.1 m² / 0.02 m²/s = 5 s
    assert w.begin()[-1].dt == pytest.approx(5.5)
    w0 = RefineWindow(10, 2, noise_rate=0.0)    # no process noise: nothing to carry it in
    _add(w0, 0)
    _add(w0, 1, extra=0.1)
    assert w0.begin()[-1].dt == 0.5


def test_record_starts_at_the_first_sample() -> None:
    w = RefineWindow(10, 2, 0.01)
    for k in range(4):
        _add(w, k)
    record, stamps = window_record(w.begin())
    np.testing.assert_array_equal(record.displacements[0], [0.0, 0.0])
    assert record.dts[0] == 0.0
    np.testing.assert_array_equal(record.displacements[1:, 0], [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(stamps, [1000, 1001, 1002, 1003])
    assert stamps.dtype == np.int64


def test_busy_and_too_few_are_refused_with_a_reason() -> None:
    w = RefineWindow(10, 3, 0.01)
    _add(w, 0)
    with pytest.raises(RefineUnavailable, match='too few samples: 1 buffered') as info:
        w.begin()
    assert info.value.reason == 'too_few_samples' and not w.busy
    for k in range(1, 3):
        _add(w, k)
    w.begin()
    assert w.busy
    with pytest.raises(RefineUnavailable) as info:
        w.begin()
    assert info.value.reason == 'busy'
    w.clear()            # a reset drops the samples but not the running refinement's flag
    assert len(w) == 0 and w.busy
    w.finish()
    assert not w.busy


def test_clear_drops_the_carry() -> None:
    w = RefineWindow(10, 2, 0.01)
    _add(w, 0)
    _add(w, 1, accepted=False)
    w.clear()
    _add(w, 2)
    _add(w, 3)
    assert w.begin()[0].displacement == (2.0, -0.5)


@pytest.mark.parametrize(('args', 'match'), [
    ((1, 1, 0.0), 'refine_max_samples'), ((5, 6, 0.0), 'refine_min_samples'),
    ((5, 2, -1.0), 'noise_rate')])
def test_bad_settings_name_the_parameter(args: tuple, match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        RefineWindow(*args)


def test_an_empty_window_has_no_record() -> None:
    with pytest.raises(ValidationError, match='empty'):
        window_record([])
