"""Stamp-order merge of the two input topics (wiener_mapping/stream/reorder.py)."""

from __future__ import annotations

from wiener_mapping.stream.reorder import StampMerge

V, D = 0, 1


def _stamps(items: list) -> list[int]:
    return [it[0] for it in items]


def test_items_wait_for_the_other_stream_and_come_out_in_stamp_order() -> None:
    m = StampMerge(2)
    m.put(D, 20, 'd20')
    m.put(D, 40, 'd40')
    assert m.pop_ready() == []                    # velocity not seen yet
    m.put(V, 10, 'v10')
    m.put(V, 30, 'v30')
    assert _stamps(m.pop_ready()) == [10, 20, 30]
    m.put(V, 50, 'v50')
    assert _stamps(m.pop_ready()) == [40]
    assert _stamps(m.flush()) == [50]


def test_a_waiting_item_goes_after_the_timeout() -> None:
    m = StampMerge(2, timeout=0.5)
    m.put(V, 10, 'v', now=0.0)
    assert m.pop_ready(now=0.4) == []
    assert _stamps(m.pop_ready(now=0.5)) == [10]


def test_after_a_backward_jump_the_watermark_follows_the_new_stamps() -> None:
    m = StampMerge(2)
    m.put(V, 100, 'v')
    m.put(D, 100, 'd')
    assert len(m.pop_ready()) == 2
    # a bag loop: the depth topic is delivered first; its depths must wait for the velocities
    # of their own stretch, not be released against the old velocity stamps
    m.put(D, 15, 'd15')
    m.put(V, 10, 'v10')
    assert _stamps(m.pop_ready()) == [10]
    m.put(V, 20, 'v20')
    assert _stamps(m.pop_ready()) == [15]


def test_a_late_stream_that_still_delivers_is_waited_for() -> None:
    m = StampMerge(2, timeout=0.5)
    m.put(V, 10, 'v10', now=0.0)
    m.put(D, 100, 'd100', now=0.0)
    # velocity keeps arriving (late, behind the depth): the depth waits past the timeout
    for k in range(1, 9):
        m.put(V, 10 + 10 * k, 'v', now=0.3 * k)
        assert all(it[1] == V for it in m.pop_ready(now=0.3 * k))
    assert m.pop_ready(now=2.4 + 0.49) == []
    assert _stamps(m.pop_ready(now=2.4 + 0.5)) == [100]    # then silent for the timeout
