"""The refine window on its own: the whole survey up to a cap, block drops at checkpoints,
carry, gap inflation as step length, the busy flag, bounded memory."""

from __future__ import annotations

import numpy as np
import pytest

from wiener_mapping.errors import ValidationError
from wiener_mapping.stream.refine_window import (DUAL_MAX_SAMPLES, RefineUnavailable,
                                                 RefineWindow, window_record)

PRIORS: list[int] = []


def _add(w: RefineWindow, k: int, accepted: bool = True, extra: float = 0.0) -> None:
    def prior() -> tuple[str, int]:
        PRIORS.append(k)
        return ('prior', k)

    w.add(1000 + k, np.array([1.0 * k, -0.5]), 0.5, extra, 40.0 + k, 0.01, accepted,
          prior=prior, position=np.array([k, -k]), position_cov=np.array([[k, 0.5], [0.5, 1.0]]))


def test_the_window_holds_every_accepted_pair_until_the_cap() -> None:
    w = RefineWindow(1000, 2, 0.01)
    for k in range(700):
        _add(w, k)
    copy = w.begin()
    assert len(copy) == 700 and copy.stamps_ns[0] == 1000 and copy.stamps_ns[-1] == 1699
    np.testing.assert_array_equal(copy.positions[5], [5.0, -5.0])
    np.testing.assert_array_equal(copy.position_covs[5], [[5.0, 0.5], [0.5, 1.0]])
    assert copy.prior == ('prior', 0)
    assert copy.stamps_ns.dtype == np.int64


def test_a_full_window_drops_a_block_and_starts_at_a_checkpoint() -> None:
    """Cap 32: blocks of 2; the window holds between 30 and 32 samples and its first sample's
    prior is the one stored there; priors are only asked for at checkpoints."""
    PRIORS.clear()
    w = RefineWindow(32, 2, 0.01)
    for k in range(101):
        _add(w, k)
        assert 30 <= len(w) <= 32 or k < 32
    copy = w.begin()
    first = int(copy.stamps_ns[0]) - 1000
    assert first % 2 == 0 and copy.stamps_ns[-1] == 1100
    assert copy.prior == ('prior', first)
    assert PRIORS == list(range(0, 101, 2))
    assert len(w._priors) <= 32 // 2 + 1


def test_non_accepted_steps_are_carried_into_the_next_sample() -> None:
    w = RefineWindow(10, 2, 0.01)
    _add(w, 0)
    _add(w, 1, accepted=False)
    _add(w, 2, accepted=False)
    _add(w, 3)
    assert len(w) == 2
    copy = w.begin()
    np.testing.assert_array_equal(copy.displacements[-1], (1.0 + 2.0 + 3.0, -1.5))
    assert copy.dts[-1] == pytest.approx(1.5)
    assert copy.depths[-1] == 43.0


def test_gap_inflation_enters_as_extra_step_length() -> None:
    w = RefineWindow(10, 2, noise_rate=0.02)
    _add(w, 0)
    _add(w, 1, extra=0.1)                       # 0.1 m² / 0.02 m²/s = 5 s
    assert w.begin().dts[-1] == pytest.approx(5.5)
    w0 = RefineWindow(10, 2, noise_rate=0.0)    # no process noise: nothing to carry it in
    _add(w0, 0)
    _add(w0, 1, extra=0.1)
    assert w0.begin().dts[-1] == 0.5


def test_record_starts_at_the_first_sample() -> None:
    w = RefineWindow(10, 2, 0.01)
    for k in range(4):
        _add(w, k)
    copy = w.begin()
    record = window_record(copy)
    np.testing.assert_array_equal(record.displacements[0], [0.0, 0.0])
    assert record.dts[0] == 0.0
    np.testing.assert_array_equal(record.displacements[1:, 0], [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(copy.stamps_ns, [1000, 1001, 1002, 1003])
    # the copy owns its arrays: the window can go on
    _add(w, 4)
    assert len(copy) == 4


def test_busy_too_few_and_too_many_are_refused_with_a_reason() -> None:
    w = RefineWindow(10_000, 3, 0.01)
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
    for k in range(DUAL_MAX_SAMPLES + 1):
        _add(w, k)
    with pytest.raises(RefineUnavailable, match='too many samples for the dual') as info:
        w.begin('dual')
    assert info.value.reason == 'too_many_samples' and not w.busy
    assert len(w.begin('survey')) == DUAL_MAX_SAMPLES + 1


def test_clear_drops_the_carry_and_starts_a_new_first_prior() -> None:
    w = RefineWindow(10, 2, 0.01)
    _add(w, 0)
    _add(w, 1, accepted=False)
    w.clear()
    _add(w, 2)
    _add(w, 3)
    copy = w.begin()
    np.testing.assert_array_equal(copy.displacements[0], (2.0, -0.5))
    assert copy.prior == ('prior', 2)


def test_memory_per_sample_does_not_depend_on_the_prior_size() -> None:
    """About 100 bytes per pair: the K × K summaries are kept at checkpoints only."""
    w = RefineWindow(100_000, 2, 0.01)
    big = np.zeros((600, 600))
    for k in range(5000):
        w.add(k + 1, np.zeros(2), 0.2, 0.0, 40.0, 0.01, True, prior=lambda: big,
              position=np.zeros(2), position_cov=np.eye(2))
    assert len(w._priors) == 1
    assert w._data.nbytes + w._stamps.nbytes <= 96 * 8192


@pytest.mark.parametrize(('args', 'match'), [
    ((1, 1, 0.0), 'refine_max_samples'), ((5, 6, 0.0), 'refine_min_samples'),
    ((5, 2, -1.0), 'noise_rate')])
def test_bad_settings_name_the_parameter(args: tuple, match: str) -> None:
    with pytest.raises(ValidationError, match=match):
        RefineWindow(*args)


def test_pings_keep_their_beams_spread_over_the_swath_through_drops_and_resets() -> None:
    """A ping keeps at most ``ping_beams`` of its beams, evenly spread (both edges and the
    middle of 9 for 5), with depth, variance and offset; a reading is one beam at offset 0;
    the beams follow their samples through a block drop; a reset empties them."""
    w = RefineWindow(32, 2, 0.01, ping_beams=5)
    o = np.stack([np.zeros(9), np.linspace(-4.0, 4.0, 9)], axis=1)
    for k in range(40):
        if k % 2:
            _add(w, k)
        else:
            w.add(1000 + k, np.array([1.0, 0.0]), 0.5, 0.0, 40.0 + k, 0.01, True,
                  prior=lambda: ('prior', 0), position=np.zeros(2), position_cov=np.eye(2),
                  beams=(40.0 + k + np.arange(9.0), np.full(9, 1e-4), o))
    copy = w.begin()
    snd = copy.soundings()
    assert snd is not None and 30 <= len(copy) <= 32
    counts = np.bincount(snd.samples, minlength=len(copy))
    first = int(copy.stamps_ns[0]) - 1000
    for i, k in enumerate(range(first, 40)):
        rows = snd.samples == i
        if k % 2:
            assert counts[i] == 1
            np.testing.assert_array_equal(snd.depths[rows], [40.0 + k])
            np.testing.assert_array_equal(snd.offsets[rows], [[0.0, 0.0]])
        else:
            assert counts[i] == 5
            np.testing.assert_array_equal(snd.depths[rows], 40.0 + k + np.array([0, 2, 4, 6, 8]))
            np.testing.assert_array_equal(snd.offsets[rows, 1], [-4.0, -2.0, 0.0, 2.0, 4.0])
            np.testing.assert_array_equal(snd.variances[rows], 1e-4)
    w.finish()
    w.clear()
    _add(w, 0)
    _add(w, 1)
    assert len(w.begin().soundings()) == 2
