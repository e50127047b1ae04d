"""Tests of the approximate-time matcher (ROS-free), with cases ported from ROS's message_filters.

Sources of the ported cases:
* ros2/message_filters ``test/test_approxsync.py`` (``test_approx``): Python, mock filters.
* ros2/message_filters ``test/test_approximate_time_policy.cpp``: C++ timelines. C++ has no slop
  (unbounded ``max_interval_duration``); those ports use a slop of 100 s, far wider than any gap
  in the timelines, so the slop bound never triggers and the C++ outputs are reproduced.
"""

from __future__ import annotations

import random
from collections.abc import Callable, Sequence
from typing import Any

import pytest

from wiener_mapping.errors import ValidationError
from wiener_mapping.stream.matcher import DROP_REASONS, ApproximateTimeMatcher

S = 1_000_000_000  # ns per s
MS = 1_000_000  # ns per ms
WIDE_SLOP_NS = 100 * S  # "no slop" for the C++ ports (their timelines span < 20 s)


# ---------------------------------------------------------------- helpers


def run_matcher(
    events: Sequence[tuple[int, int]],
    n_inputs: int,
    queue_size: int,
    slop_ns: int = WIDE_SLOP_NS,
    **kwargs: Any,
) -> tuple[list[tuple[int, ...]], list[int], ApproximateTimeMatcher]:
    """Feed ``(stamp_ns, input)`` events; items are their own stamps.

    Returns the emitted sets (as stamps), the stamp of the arrival that released each set, and
    the matcher.
    """
    m = ApproximateTimeMatcher(n_inputs, queue_size, slop_ns, **kwargs)
    sets: list[tuple[int, ...]] = []
    released_at: list[int] = []
    for stamp, i in events:
        for matched in m.add(i, stamp, stamp):
            sets.append(matched)
            released_at.append(stamp)
    return sets, released_at, m


def secs(*values: float) -> tuple[int, ...]:
    return tuple(round(v * S) for v in values)


def check_invariants(
    n_inputs: int, sets: Sequence[tuple[Any, ...]], slop_ns: int,
    stamp_of: Callable[[Any], int] = lambda x: x, *, objects: bool = False,
) -> None:
    """At most once, strictly increasing per input, spread <= slop (inclusive).

    Strictly increasing stamps per input already rule out reuse within an input; with
    ``objects`` (distinct item objects) reuse is also checked by identity.
    """
    seen: set[int] = set()
    for s in sets:
        assert len(s) == n_inputs
        if objects:
            for item in s:
                assert id(item) not in seen, 'item emitted twice'
                seen.add(id(item))
        stamps = [stamp_of(item) for item in s]
        assert max(stamps) - min(stamps) <= slop_ns
    for k in range(n_inputs):
        column = [stamp_of(s[k]) for s in sets]
        assert all(a < b for a, b in zip(column, column[1:])), f'input {k} not in time order'


def stream(rng: random.Random, period_ns: int, jitter_ns: int, n: int, dropout: float,
           start_ns: int = 10 * S) -> list[int]:
    """Strictly increasing stamps at ``period_ns`` with jitter and random dropouts."""
    out: list[int] = []
    for k in range(n):
        if rng.random() < dropout:
            continue
        t = start_ns + k * period_ns + rng.randint(-jitter_ns, jitter_ns)
        if not out or t > out[-1]:
            out.append(t)
    return out


def interleave(rng: random.Random, streams: Sequence[Sequence[int]],
               max_delay_ns: int) -> list[tuple[int, int]]:
    """Arrival order: each stream stays in order, cross-stream order depends on random delays."""
    arrivals = []
    for i, st in enumerate(streams):
        arrive = 0
        for t in st:
            # Strictly increasing arrival times per stream keep each topic in order.
            arrive = max(arrive + 1, t + rng.randint(0, max_delay_ns))
            arrivals.append((arrive, rng.random(), t, i))
    arrivals.sort()
    return [(t, i) for _, _, t, i in arrivals]


class Collector:
    def __init__(self) -> None:
        self.sets: list[tuple[Any, ...]] = []
        self.drops: list[tuple[int, Any, str]] = []

    def on_set(self, *msgs: Any) -> None:
        self.sets.append(msgs)

    def on_drop(self, i: int, item: Any, reason: str) -> None:
        self.drops.append((i, item, reason))


# ---------------------------------------------------------------- port: test_approxsync.py


class Item:
    """A message stand-in: a stamp and a payload (compared by identity, like messages)."""

    def __init__(self, stamp_ns: int, data: object) -> None:
        self.stamp_ns = stamp_ns
        self.data = data


def _collect(m: ApproximateTimeMatcher, i: int, item: Item, out: list[tuple[Any, ...]]) -> None:
    out.extend(m.add(i, item.stamp_ns, item))


def test_approx_equal_stamp_pairs_queue_1():
    m = ApproximateTimeMatcher(2, 1, S // 10)
    for t in range(10):
        a, b = Item(t * S, 33), Item(t * S, 34)
        assert m.add(0, a.stamp_ns, a) == []
        assert m.add(1, b.stamp_ns, b) == [(a, b)]


@pytest.mark.parametrize('n', range(1, 10))
def test_approx_shuffled_first_topic_recombines(n):
    # ROS shuffles both topics. The matcher guarantees time order, so once both topics hold data
    # each topic must arrive in stamp order: topic 0 is shuffled (it arrives before any partner,
    # and is kept sorted), topic 1 is in order. The shuffled-topic-1 case is the next test.
    rng = random.Random(n)
    seq0 = [Item(t * S, rng.random()) for t in range(n)]
    seq1 = [Item(t * S, rng.random()) for t in range(n)]
    m = ApproximateTimeMatcher(2, n, S // 10)
    sets: list[tuple[Any, ...]] = []
    for item in rng.sample(seq0, n):
        _collect(m, 0, item, sets)
    assert sets == []
    for item in seq1:
        _collect(m, 1, item, sets)
    assert sets == list(zip(seq0, seq1))  # all recombined, and in time order


@pytest.mark.parametrize('n', range(1, 10))
def test_approx_shuffled_both_topics_keeps_invariants_and_accounts(n):
    # Where ROS 2 Python recombines everything (ignoring time order), the matcher emits what
    # time order allows and counts the rest: every message is emitted, dropped or still queued.
    rng = random.Random(100 + n)
    seq0 = [Item(t * S, rng.random()) for t in range(n)]
    seq1 = [Item(t * S, rng.random()) for t in range(n)]
    c = Collector()
    m = ApproximateTimeMatcher(2, n, S // 10, on_drop=c.on_drop)
    sets: list[tuple[Any, ...]] = []
    for item in rng.sample(seq0, n):
        _collect(m, 0, item, sets)
    for item in rng.sample(seq1, n):
        _collect(m, 1, item, sets)
    check_invariants(2, sets, S // 10, lambda item: item.stamp_ns, objects=True)
    assert all(a.stamp_ns == b.stamp_ns for a, b in sets)
    for k in range(2):
        dropped = sum(m.drops[k].values())
        assert len(sets) + dropped + m.queued[k] == n
        assert dropped == sum(1 for i, _, _ in c.drops if i == k)




# ---------------------------------------------------------------- port: C++ scenarios

# (name, n_inputs, queue_size, events [(stamp s, input)], expected sets (stamps s),
#  stamp (s) of the arrival that releases each set, read off the "Output" column of each diagram)
CPP_CASES = [
    ('ExactMatch', 2, 10,
     [(0, 0), (0, 1), (3, 0), (3, 1), (6, 0), (6, 1)],
     [(0, 0), (3, 3), (6, 6)], [0, 3, 6]),
    ('PerfectMatch', 2, 10,
     [(0, 0), (1, 1), (3, 0), (4, 1), (6, 0), (7, 1)],
     [(0, 1), (3, 4)], [3, 6]),
    # Input A:  a.xb..c.   Input B:  .A...B.C   Output: ..a...c. / ..A...B.
    ('ImperfectMatch', 2, 10,
     [(0, 0), (1, 1), (2, 0), (3, 0), (5, 1), (6, 0), (7, 1)],
     [(0, 1), (6, 5)], [2, 6]),
    ('Acceleration', 2, 10,
     [(0, 0), (7, 1), (12, 0), (15, 1), (17, 0), (18, 1)],
     [(12, 7), (17, 18)], [12, 18]),
    # Queue size 1 (too small):  Output .......b.....d. / .......B.....D.
    ('DroppedMessages_q1', 2, 1,
     [(0, 0), (1, 1), (3, 1), (4, 0), (7, 1), (8, 0), (10, 0), (11, 1), (13, 0), (14, 1)],
     [(4, 3), (10, 11)], [7, 13]),
    # Queue size 2 (just enough): Output ....a..b...c.d. / ....A..B...C.D.
    ('DroppedMessages_q2', 2, 2,
     [(0, 0), (1, 1), (3, 1), (4, 0), (7, 1), (8, 0), (10, 0), (11, 1), (13, 0), (14, 1)],
     [(0, 1), (4, 3), (8, 7), (10, 11)], [4, 7, 11, 13]),
    ('LongQueue', 2, 5,
     [(0, 0), (1, 0), (2, 0), (3, 0), (4, 0), (5, 0), (6, 0), (7, 0), (8, 0), (3, 1), (9, 0),
      (10, 0), (11, 0), (12, 0), (10, 1), (13, 0)],
     [(10, 10)], [10]),
    # Input A: a..b  Input B: .A.B  -> one arrival (b) releases two sets.
    ('DoublePublish', 2, 10,
     [(0, 0), (1, 1), (3, 1), (3, 0)],
     [(0, 1), (3, 3)], [3, 3]),
    # The diagram draws e..f at 11, but C++'s age check already proves (e, g, h, f) optimal
    # when i arrives at 8: any later set must span [h=6, i=8], wider than its spread of 1.
    # (The C++ test asserts only the sets, not when they come out.)
    ('FourTopics', 4, 10,
     [(0, 0), (1, 1), (2, 2), (3, 3), (5, 0), (5, 3), (6, 1), (6, 2), (8, 0), (9, 1), (10, 2),
      (11, 3), (10, 0), (13, 0), (14, 1)],
     [(0, 1, 2, 3), (5, 6, 6, 5), (10, 9, 10, 11)], [6, 8, 14]),
    # The set a..d is released by e, although no message arrived on B, C or D after it.
    ('EarlyPublish', 4, 10,
     [(0, 0), (1, 1), (2, 2), (3, 3), (7, 0)],
     [(0, 1, 2, 3)], [7]),
]


@pytest.mark.parametrize('age_penalty', [0.0, 0.1])  # ours defaults to 0, C++ to 0.1
@pytest.mark.parametrize(('name', 'n', 'q', 'events', 'expected', 'released'), CPP_CASES,
                         ids=[c[0] for c in CPP_CASES])
def test_cpp_scenario(name, n, q, events, expected, released, age_penalty):
    sets, released_at, m = run_matcher(
        [(t * S, i) for t, i in events], n, q, age_penalty=age_penalty)
    assert sets == [secs(*s) for s in expected], name
    assert released_at == [t * S for t in released], name
    check_invariants(n, sets, WIDE_SLOP_NS)
    # Accounting: every message is emitted, dropped or still queued.
    for k in range(n):
        total = sum(1 for _, i in events if i == k)
        assert len(sets) + sum(m.drops[k].values()) + m.queued[k] == total


@pytest.mark.parametrize(('bound_s', 'expected', 'released'), [
    # Diagram ".a..b...". With a bound of 1.5 s the next A could be at 1.5, closer to A=1
    # than a=0 is, so the C++ virtual search cannot prove (a, A) before b arrives at 3.
    (1.5, [(0, 1), (3, 4)], [3, 6]),
    # Diagram ".a..b..c": a bound of 2 s proves each pair as soon as it is complete.
    (2.0, [(0, 1), (3, 4), (6, 7)], [1, 4, 7]),
])
def test_cpp_rate_bound(bound_s, expected, released):
    events = [(0, 0), (1, 1), (3, 0), (4, 1), (6, 0), (7, 1)]
    sets, released_at, _ = run_matcher(
        [(t * S, i) for t, i in events], 2, 10, min_period_ns=[round(bound_s * S), 0])
    assert sets == [secs(*s) for s in expected]
    assert released_at == [t * S for t in released]


def test_cpp_dropped_messages_counts_overflow():
    events = [(0, 0), (1, 1), (3, 1), (4, 0), (7, 1), (8, 0), (10, 0), (11, 1), (13, 0), (14, 1)]
    _, _, m = run_matcher([(t * S, i) for t, i in events], 2, 1)
    assert m.drops[0]['queue_overflow'] + m.drops[1]['queue_overflow'] > 0


def test_slop_bounds_cpp_output():
    # Differs from C++ on purpose: Acceleration with slop 2 s keeps only the pair that is
    # within 2 s; the others are counted as unmatched.
    events = [(0, 0), (7, 1), (12, 0), (15, 1), (17, 0), (18, 1)]
    sets, _, m = run_matcher([(t * S, i) for t, i in events], 2, 10, slop_ns=2 * S)
    assert sets == [secs(17, 18)]
    assert m.drops[0]['unmatched'] == 2
    assert m.drops[1]['unmatched'] == 2


# ---------------------------------------------------------------- explicit semantics


def test_pair_exactly_slop_apart_is_matched():
    slop = 20 * MS
    # Released only once a later message proves nothing closer can come.
    sets, _, m = run_matcher([(0, 0), (slop, 1), (5 * S, 0)], 2, 10, slop_ns=slop)
    assert sets == [(0, slop)]
    sets, _, m = run_matcher([(0, 0), (slop + 1, 1), (5 * S, 0)], 2, 10, slop_ns=slop)
    assert sets == []
    assert m.drops[0]['unmatched'] == 1


def test_pair_waits_for_next_message_on_exhausted_input_unless_min_period():
    # (a0, b3) waits: a later A message could pair better with b3. Messages on B do not
    # release it (C++ searches only while every input has data); the next A message does.
    m = ApproximateTimeMatcher(2, 20, 10 * MS)
    assert m.add(0, 0, 'a0') == [] and m.add(1, 3 * MS, 'b3') == []
    assert m.add(1, 100 * MS, 'b100') == []
    assert m.add(0, 100 * MS, 'a100') == [('a0', 'b3'), ('a100', 'b100')]
    # With a lower bound on A's period, no A message can come before 15 ms: released at once.
    m = ApproximateTimeMatcher(2, 20, 10 * MS, min_period_ns=[15 * MS, 15 * MS])
    assert m.add(0, 0, 'a0') == []
    assert m.add(1, 3 * MS, 'b3') == [('a0', 'b3')]


def test_duplicate_stamp_keeps_first_and_counts_second():
    c = Collector()
    m = ApproximateTimeMatcher(2, 10, 10 * MS, on_drop=c.on_drop)
    assert m.add(0, S, 'first') == []
    assert m.add(0, S, 'second') == []
    assert m.drops[0]['duplicate_stamp'] == 1
    assert c.drops == [(0, 'second', 'duplicate_stamp')]
    assert m.add(1, S, 'partner') == [('first', 'partner')]
    # Same stamp as an already emitted message: also a duplicate, not a new candidate.
    assert m.add(1, S, 'again') == []
    assert m.drops[1]['duplicate_stamp'] == 1


def test_duplicate_stamp_out_of_order_is_detected():
    m = ApproximateTimeMatcher(2, 10, 10 * MS)
    m.add(0, 1 * S, 'a1')
    m.add(0, 3 * S, 'a3')
    m.add(0, 1 * S, 'a1 again')
    assert m.drops[0]['duplicate_stamp'] == 1
    assert m.queued == (2, 0)


def test_late_message_is_counted():
    c = Collector()
    m = ApproximateTimeMatcher(2, 10, 10 * MS, on_drop=c.on_drop)
    m.add(0, 5 * S, 'a5')
    assert m.add(1, 5 * S, 'b5') == [('a5', 'b5')]
    assert m.add(0, 3 * S, 'a3') == []
    assert m.drops[0]['late'] == 1
    assert c.drops == [(0, 'a3', 'late')]
    assert m.last_emitted_ns == (5 * S, 5 * S)


def test_out_of_order_newer_than_last_set_is_reinserted():
    m = ApproximateTimeMatcher(2, 10, 10 * MS)
    m.add(0, 2 * S, 'a2')
    m.add(0, 1 * S, 'a1')  # out of order, but nothing emitted yet
    assert m.reordered == (1, 0)
    assert m.add(1, 1 * S, 'b1') == [('a1', 'b1')]
    assert m.add(1, 2 * S, 'b2') == [('a2', 'b2')]


def test_queue_overflow_evicts_oldest_and_counts():
    c = Collector()
    m = ApproximateTimeMatcher(2, 2, 10 * MS, on_drop=c.on_drop)
    for k in range(4):
        m.add(0, k * S, f'a{k}')
    assert m.drops[0]['queue_overflow'] == 2
    assert c.drops == [(0, 'a0', 'queue_overflow'), (0, 'a1', 'queue_overflow')]
    assert m.queued == (2, 0)
    assert m.add(1, 3 * S, 'b3') == [('a3', 'b3')]


def test_drop_callback_sees_every_counted_drop_and_view_is_read_only():
    c = Collector()
    m = ApproximateTimeMatcher(2, 3, 50 * MS, on_drop=c.on_drop)
    rng = random.Random(7)
    for _ in range(300):
        m.add(rng.randrange(2), rng.randrange(0, 50) * 20 * MS, object())
    for k in range(2):
        for reason in DROP_REASONS:
            expected = sum(1 for i, _, r in c.drops if i == k and r == reason)
            assert m.drops[k][reason] == expected
    assert sum(sum(d.values()) for d in m.drops.values()) == len(c.drops) > 0
    with pytest.raises(TypeError):
        m.drops[0]['late'] = 0  # type: ignore[index]
    with pytest.raises(TypeError):
        m.drops[0] = {}  # type: ignore[index]


def test_reset_clears_queues_keeps_counters_and_forgets_history():
    c = Collector()
    m = ApproximateTimeMatcher(2, 10, 10 * MS, on_drop=c.on_drop)
    m.add(0, 5 * S, 'a5')
    m.add(1, 5 * S, 'b5')
    m.add(0, 3 * S, 'late')
    m.add(0, 6 * S, 'a6')
    m.reset()
    assert m.queued == (0, 0)
    assert m.drops[0]['late'] == 1  # kept
    assert m.drops[0]['reset'] == 1
    assert c.drops[-1] == (0, 'a6', 'reset')
    # After a backward time jump (bag loop) old stamps are valid again.
    m.add(0, 1 * S, 'a1')
    assert m.add(1, 1 * S, 'b1') == [('a1', 'b1')]


@pytest.mark.parametrize(('kwargs', 'match'), [
    ({'n_inputs': 0, 'queue_size': 1, 'slop_ns': 0}, 'n_inputs'),
    ({'n_inputs': 2, 'queue_size': 0, 'slop_ns': 0}, 'queue_size'),
    ({'n_inputs': 2, 'queue_size': True, 'slop_ns': 0}, 'queue_size'),
    ({'n_inputs': 2, 'queue_size': 2.0, 'slop_ns': 0}, 'queue_size'),
    ({'n_inputs': 2, 'queue_size': 1, 'slop_ns': -1}, 'slop_ns'),
    ({'n_inputs': 2, 'queue_size': 1, 'slop_ns': 0, 'age_penalty': -0.1}, 'age_penalty'),
    ({'n_inputs': 2, 'queue_size': 1, 'slop_ns': 0, 'age_penalty': float('nan')}, 'age_penalty'),
    ({'n_inputs': 2, 'queue_size': 1, 'slop_ns': 0, 'min_period_ns': [0]}, 'min_period_ns'),
    ({'n_inputs': 2, 'queue_size': 1, 'slop_ns': 0, 'min_period_ns': [0, -1]},
     r'min_period_ns\[1\]'),
])
def test_matcher_validation_names_argument(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ApproximateTimeMatcher(**kwargs)


def test_matcher_add_validation():
    m = ApproximateTimeMatcher(2, 1, 0)
    with pytest.raises(ValueError, match='input_index'):
        m.add(2, 0, 'x')
    with pytest.raises(ValueError, match='stamp_ns'):
        m.add(0, 1.5, 'x')  # type: ignore[arg-type]
    with pytest.raises(ValidationError, match='input_index'):
        m.record_drop(-1, 'x', 'headerless')


# ---------------------------------------------------------------- randomized properties


@pytest.mark.parametrize('seed', [0, 1, 2])
def test_stress_invariants_two_topics(seed):
    rng = random.Random(seed)
    slop = 8 * MS
    twist = stream(rng, 20 * MS, 3 * MS, 1100, dropout=0.1)     # ~50 Hz
    ranges = stream(rng, 20 * MS, 3 * MS, 1100, dropout=0.15)
    ranges = [t + 2 * MS for t in ranges]
    events = interleave(rng, [twist, ranges], max_delay_ns=60 * MS)
    assert len(events) >= 1800
    sets, _, m = run_matcher(events, 2, 20, slop_ns=slop)
    check_invariants(2, sets, slop)
    for k, st in enumerate([twist, ranges]):
        # No overflow with this queue, in-order topics: only 'unmatched' drops.
        assert m.drops[k]['queue_overflow'] == m.drops[k]['late'] == 0
        assert len(sets) + m.drops[k]['unmatched'] + m.queued[k] == len(st)
    assert len(sets) > 0.6 * min(len(twist), len(ranges))


@pytest.mark.parametrize('seed', [3, 4])
def test_stress_invariants_with_reordering_duplicates_and_overflow(seed):
    # Hostile input: out-of-order arrivals, duplicate stamps, tiny queue. Only the invariants
    # and the accounting are guaranteed here.
    rng = random.Random(seed)
    slop = 10 * MS
    c = Collector()
    m = ApproximateTimeMatcher(3, 3, slop, on_drop=c.on_drop)
    sent = [0, 0, 0]
    sets = []
    for _ in range(2000):
        i = rng.randrange(3)
        stamp = rng.randrange(0, 400) * 5 * MS + rng.choice([0, 0, 1, -1]) * MS
        sent[i] += 1
        sets.extend(m.add(i, stamp, (stamp, object())))
    check_invariants(3, sets, slop, stamp_of=lambda item: item[0], objects=True)
    for k in range(3):
        assert len(sets) + sum(m.drops[k].values()) + m.queued[k] == sent[k]
        assert m.queued[k] <= 3


@pytest.mark.parametrize(('seed', 'n_inputs', 'with_min_period'), [
    (10, 2, False), (11, 2, False), (12, 3, False), (13, 4, False), (14, 2, True), (15, 3, True)])
def test_output_independent_of_arrival_interleaving(seed, n_inputs, with_min_period):
    rng = random.Random(seed)
    slop = 15 * MS
    jitter = 5 * MS
    periods = [rng.choice([20, 25, 33]) * MS for _ in range(n_inputs)]
    streams = [stream(rng, p, jitter, 300, dropout=0.1) for p in periods]
    total = sum(len(st) for st in streams)
    kwargs: dict[str, Any] = {}
    if with_min_period:
        # A bound the streams honour: consecutive stamps are >= period - 2 * jitter apart.
        kwargs['min_period_ns'] = [p - 2 * jitter for p in periods]
    reference, _, _ = run_matcher(
        sorted((t, i) for i, st in enumerate(streams) for t in st), n_inputs, total, slop,
        **kwargs)
    assert len(reference) > 100
    check_invariants(n_inputs, reference, slop)
    orders = [interleave(rng, streams, max_delay_ns=rng.choice([5, 50, 200]) * MS)
              for _ in range(4)]
    # Extreme interleaving: every topic delivered completely, one after the other.
    orders.append([(t, i) for i, st in enumerate(streams) for t in st])
    for events in orders:
        sets, _, m = run_matcher(events, n_inputs, total, slop, **kwargs)
        assert sets == reference
        assert all(m.drops[k]['queue_overflow'] == 0 for k in range(n_inputs))
