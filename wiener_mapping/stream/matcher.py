"""Approximate-time matching of stamped message streams (ROS-free core).

This module holds the matching logic that pairs velocity and sonar messages in
:class:`wiener_mapping.stream.mapper.OnlineMapper` (docs/synchronizer.md compares it with ROS's
``message_filters``). It knows nothing about ROS: inputs are indices ``0..n-1``, stamps are
integer nanoseconds, items are opaque.

Policy
------
The matcher follows the C++ ``message_filters::sync_policies::ApproximateTime`` algorithm
(ros2/message_filters ``include/message_filters/sync_policies/approximate_time.hpp``) with its
``max_interval_duration`` set to ``slop_ns``:

1. Sets are *contiguous*: after a set is emitted, the next set is built from the messages that
   follow it on every input. Messages skipped over are dropped as ``'unmatched'``.
2. While the oldest queued message is more than ``slop_ns`` older than the newest queue head, it can
   never be part of a set (every other input has already moved past it), so it is dropped as
   ``'unmatched'``.
3. Otherwise the newest head becomes the *pivot*: the earliest message that any next set must
   contain. Among the sets that contain the pivot, the one with the smallest spread
   ``max(stamp) - min(stamp)`` wins (an optional age penalty favours older sets, as in C++).
4. A set is emitted only when it is *provably* optimal: either every candidate containing the
   pivot has been examined, or any candidate still to come would have to span
   ``[pivot, newest head]``, which is already wider than the current best. Optional per-input
   minimum periods let the proof use the fact that the next message on an input cannot come
   sooner than ``min_period_ns`` after the previous one (C++ "inter-message lower bound").

Guarantees (between two :meth:`ApproximateTimeMatcher.reset` calls)
-------------------------------------------------------------------
* Every item is emitted at most once.
* Output sets come out in time order: on each input, the stamps of consecutive sets strictly
  increase.
* The spread of every set is ``<= slop_ns`` (inclusive; ROS 2 Python requires ``< slop``).
* If every input delivers its messages in stamp order, no queue overflows, and the minimum
  periods (if given) hold, the output depends only on the stamps, not on how arrivals on
  different inputs interleave.

Messages that break the in-order assumption are still handled safely: a message newer than the
last set emitted on its input is inserted in stamp order and the search restarts; anything at
or before that set is dropped (``'late'`` or ``'duplicate_stamp'``).

Cost, with n inputs: one sweep over the queued messages costs O(n^2 * queue_size), i.e.
O(queue_size) for a fixed number of inputs. An arrival that releases r sets does at most
1 + r sweeps; every set consumes n queued messages, so the amortized cost per arrival is one
sweep. In steady streams r is 0 or 1.

The matcher is not thread-safe: callers serialize :meth:`ApproximateTimeMatcher.add` (the
rclpy adapter does).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from types import MappingProxyType
from typing import Any, Final

from wiener_mapping.errors import ValidationError
from wiener_mapping.validation import as_int, as_real

DROP_REASONS: Final[tuple[str, ...]] = (
    'queue_overflow',
    'duplicate_stamp',
    'late',
    'unmatched',
    'reset',
)
"""Drop reasons every matcher counts, per input.

* ``'queue_overflow'``: the input already held ``queue_size`` messages; its oldest was evicted.
* ``'duplicate_stamp'``: same stamp as a message already held or emitted on that input (the
  first one is kept).
* ``'late'``: older than the last set emitted on that input, so it can no longer be used
  without breaking time order.
* ``'unmatched'``: can never be part of a set: no partner within ``slop_ns`` remains, or a set
  that starts after it was chosen.
* ``'reset'``: still queued when :meth:`ApproximateTimeMatcher.reset` was called.
"""

DropCallback = Callable[[int, Any, str], None]
"""Signature of a drop hook: ``(input_index, item, reason)``."""

_Entry = tuple[int, Any]  # (stamp_ns, item)


class ApproximateTimeMatcher:
    """Match items from ``n_inputs`` stamped streams into sets of one item per input.

    See the module docstring for the policy and its guarantees.

    Args:
        n_inputs: number of inputs (>= 1).
        queue_size: maximum number of items held per input (>= 1). C++ recommends >= 2: with 1,
            a message that must wait for a better partner is evicted by its successor.
        slop_ns: maximum spread of a set, max stamp minus min stamp (ns, >= 0, inclusive).
        age_penalty: >= 0. A later candidate set replaces the current one only if
            ``(end - cand_end) * (1 + age_penalty) < (start - cand_start)``; 0 picks the set with
            the smallest spread (ties go to the older set), C++ uses 0.1.
        min_period_ns: optional per-input lower bound on the stamp gap between consecutive
            messages (ns, >= 0). It only lets sets be emitted earlier; a stream that violates it
            voids the arrival-order-independence guarantee (the other guarantees still hold).
        on_drop: optional hook called as ``on_drop(input_index, item, reason)`` for every
            dropped item, after the matcher state is updated and before :meth:`add` or
            :meth:`reset` returns. It must not raise or call back into the matcher.
        extra_drop_reasons: additional reason keys to pre-register (at 0) in :attr:`drops`, for
            adapters that reject items before matching (see :meth:`record_drop`).

    Raises:
        ValidationError: (a ValueError) an argument has the wrong type or is out of range; the
            message names the argument.
    """

    def __init__(
        self,
        n_inputs: int,
        queue_size: int,
        slop_ns: int,
        *,
        age_penalty: float = 0.0,
        min_period_ns: Sequence[int] | None = None,
        on_drop: DropCallback | None = None,
        extra_drop_reasons: Iterable[str] = (),
    ) -> None:
        self._n = as_int(n_inputs, 'n_inputs', 1)
        self._queue_size = as_int(queue_size, 'queue_size', 1)
        self._slop_ns = as_int(slop_ns, 'slop_ns', 0)
        age_penalty = as_real(age_penalty, 'age_penalty', minimum=0.0)
        self._age_penalty = age_penalty
        if min_period_ns is None:
            self._min_period = [0] * self._n
        else:
            periods = list(min_period_ns)
            if len(periods) != self._n:
                msg = f'min_period_ns must have n_inputs={self._n} entries, got {len(periods)}'
                raise ValidationError(msg)
            self._min_period = [
                as_int(p, f'min_period_ns[{k}]', 0) for k, p in enumerate(periods)
            ]
        self._on_drop = on_drop

        reasons = list(DROP_REASONS)
        for reason in extra_drop_reasons:
            if reason not in reasons:
                reasons.append(reason)
        self._counts: list[dict[str, int]] = [dict.fromkeys(reasons, 0) for _ in range(self._n)]
        self._drops_view: Mapping[int, Mapping[str, int]] = MappingProxyType(
            {k: MappingProxyType(c) for k, c in enumerate(self._counts)})
        self._reordered = [0] * self._n

        # C++ state: deques hold unexamined messages, past holds messages the sweep has moved
        # over while the current candidate is undecided (restored when the search restarts).
        self._deques: list[deque[_Entry]] = [deque() for _ in range(self._n)]
        self._past: list[list[_Entry]] = [[] for _ in range(self._n)]
        self._num_non_empty = 0
        self._candidate: list[_Entry] | None = None
        self._cand_start = 0
        self._cand_end = 0
        self._pivot: int | None = None
        self._pivot_time = 0
        # An input that lost messages to overflow must not become pivot until a set proves the
        # lost ones could not have been better (C++ has_dropped_messages_).
        self._has_dropped = [False] * self._n
        self._last_emitted: list[int | None] = [None] * self._n

        self._released: list[tuple[Any, ...]] = []
        self._dropped: list[tuple[int, Any, str]] = []


    @property
    def n_inputs(self) -> int:
        """Number of inputs."""
        return self._n

    @property
    def queue_size(self) -> int:
        """Maximum number of items held per input."""
        return self._queue_size

    @property
    def slop_ns(self) -> int:
        """Maximum spread of a set (ns, inclusive)."""
        return self._slop_ns

    @property
    def drops(self) -> Mapping[int, Mapping[str, int]]:
        """Live read-only drop counters: ``drops[input_index][reason] -> count``.

        Counters survive :meth:`reset`. Keys are :data:`DROP_REASONS` plus any extra reasons.
        """
        return self._drops_view

    @property
    def reordered(self) -> tuple[int, ...]:
        """Per input, how many items arrived out of stamp order and were still accepted."""
        return tuple(self._reordered)

    @property
    def queued(self) -> tuple[int, ...]:
        """Per input, how many items are currently held (waiting to be matched)."""
        return tuple(len(d) + len(p) for d, p in zip(self._deques, self._past))

    @property
    def last_emitted_ns(self) -> tuple[int | None, ...]:
        """Per input, the stamp of the last emitted item (ns), or None since the last reset."""
        return tuple(self._last_emitted)

    def add(self, input_index: int, stamp_ns: int, item: Any) -> list[tuple[Any, ...]]:
        """Offer one item and return the sets its arrival releases.

        Args:
            input_index: which input the item belongs to (0..n_inputs-1).
            stamp_ns: the item's stamp (ns).
            item: the payload; returned as is inside sets and drop notifications.

        Returns:
            The released sets in time order, each a tuple with one item per input in input
            order. Usually empty or one set.

        Raises:
            ValidationError: (a ValueError) ``stamp_ns`` is not an int or ``input_index`` is out
                of range.
        """
        # Plain ints skip the full checks (bool and other int subclasses take the long way).
        if type(input_index) is int and 0 <= input_index < self._n:
            i = input_index
        else:
            i = self._check_index(input_index)
        if type(stamp_ns) is not int and (isinstance(stamp_ns, bool)
                                          or not isinstance(stamp_ns, int)):
            msg = f'stamp_ns must be an int (ns), got {type(stamp_ns).__name__} {stamp_ns!r}'
            raise ValidationError(msg)
        try:
            self._add(i, stamp_ns, item)
        finally:
            released, self._released = self._released, []
        if self._dropped:
            self._flush_drops()
        return released

    def record_drop(self, input_index: int, item: Any, reason: str) -> None:
        """Count an item an adapter rejected before matching (e.g. ``'headerless'``).

        Args:
            input_index: the input the item arrived on.
            item: the rejected item (passed to the drop hook).
            reason: drop reason key; new keys are added to :attr:`drops`.

        Raises:
            ValidationError: (a ValueError) ``input_index`` is out of range.
        """
        i = self._check_index(input_index)
        self._drop(i, item, reason)
        self._flush_drops()

    def reset(self) -> None:
        """Drop every queued item (reason ``'reset'``) and forget the emission history.

        Use after a backward time jump (bag loop, seek): stamps may then restart lower without
        being counted as late. Drop counters are kept.
        """
        for k in range(self._n):
            for entry in self._past[k]:
                self._drop(k, entry[1], 'reset')
            for entry in self._deques[k]:
                self._drop(k, entry[1], 'reset')
            self._past[k].clear()
            self._deques[k].clear()
        self._num_non_empty = 0
        self._candidate = None
        self._pivot = None
        self._has_dropped = [False] * self._n
        self._last_emitted = [None] * self._n
        self._flush_drops()


    def _check_index(self, input_index: int) -> int:
        if isinstance(input_index, bool) or not isinstance(input_index, int) or not (
                0 <= input_index < self._n):
            msg = f'input_index must be an int in [0, {self._n - 1}], got {input_index!r}'
            raise ValidationError(msg)
        return input_index

    def _add(self, i: int, stamp: int, item: Any) -> None:
        last = self._last_emitted[i]
        if last is not None and stamp <= last:
            self._drop(i, item, 'duplicate_stamp' if stamp == last else 'late')
            return
        dq = self._deques[i]
        past = self._past[i]
        newest = dq[-1][0] if dq else (past[-1][0] if past else None)
        if newest is None or stamp > newest:
            # Normal in-order arrival: exactly the C++ add().
            dq.append((stamp, item))
            if len(dq) == 1:
                self._num_non_empty += 1
                if self._num_non_empty == self._n:
                    self._process()
        else:
            if stamp == newest or any(s == stamp for s, _ in past) or any(
                    s == stamp for s, _ in dq):
                self._drop(i, item, 'duplicate_stamp')
                return
            # Out of order but still usable: restart the search with the item in stamp order.
            # (C++ only warns here and keeps it at the tail, which breaks its own invariants.)
            self._reordered[i] += 1
            self._recover_all()
            self._abandon_candidate()
            pos = next((p for p, (s, _) in enumerate(dq) if s > stamp), len(dq))
            dq.insert(pos, (stamp, item))
            self._recount()
            if self._num_non_empty == self._n:
                self._process()
        # As in C++, the queue may briefly hold queue_size + 1 items during process() above.
        if len(dq) + len(past) > self._queue_size:
            had_candidate = self._pivot is not None
            self._recover_all()
            dropped = dq.popleft()
            self._drop(i, dropped[1], 'queue_overflow')
            self._has_dropped[i] = True
            if had_candidate:
                self._abandon_candidate()
                self._process()


    def _penalize(self, d: int) -> float:
        return d if self._age_penalty == 0.0 else d * (1.0 + self._age_penalty)

    def _process(self) -> None:
        """Port of ``ApproximateTime::process()``; assumes all deques are non-empty on entry."""
        n = self._n
        while self._num_non_empty == n:
            start_i, start_t, end_i, end_t = self._boundaries()
            for k in range(n):
                if k != end_i:
                    # No dropped message could have been better than the ones we have, so k may
                    # serve as pivot again.
                    self._has_dropped[k] = False
            if self._pivot is None:
                if end_t - start_t > self._slop_ns:
                    # Every other input is already past start + slop: start can never match.
                    self._delete_front(start_i, 'unmatched')
                    continue
                if self._has_dropped[end_i]:
                    # The would-be pivot input lost messages; one of them might have matched start
                    # better, so start is not safe to use.
                    self._delete_front(start_i, 'unmatched')
                    continue
                self._make_candidate()
                self._cand_start = start_t
                self._cand_end = end_t
                self._pivot = end_i
                self._pivot_time = end_t
                self._move_front_to_past(start_i)
            else:
                if self._penalize(end_t - self._cand_end) >= start_t - self._cand_start:
                    self._move_front_to_past(start_i)  # not better
                else:
                    # Better: strictly smaller spread, so still within slop.
                    self._make_candidate()
                    self._cand_start = start_t
                    self._cand_end = end_t
                    self._move_front_to_past(start_i)
            age_check = self._penalize(end_t - self._cand_end)
            if start_i == self._pivot:
                # All candidates containing the pivot have been examined.
                self._publish_candidate()
            elif age_check >= self._pivot_time - self._cand_start:
                # Any later candidate must span [pivot, end_t], already too wide.
                self._publish_candidate()
            elif self._num_non_empty < n:
                self._virtual_search()

    def _virtual_search(self) -> None:
        """Try to prove optimality with optimistic stamps for exhausted inputs (C++ port)."""
        n = self._n
        moves = [0] * n
        while True:
            vtimes = [self._virtual_time(k) for k in range(n)]
            start_i = 0
            end_i = 0
            for k in range(1, n):
                if vtimes[k] < vtimes[start_i]:
                    start_i = k
                if vtimes[k] >= vtimes[end_i]:
                    end_i = k
            v_end = self._penalize(vtimes[end_i] - self._cand_end)
            if v_end >= self._pivot_time - self._cand_start:
                self._publish_candidate()  # also undoes the virtual moves
                return
            if v_end < vtimes[start_i] - self._cand_start:
                # An optimistic future candidate would be better: wait for more data.
                for k in range(n):
                    self._recover(k, moves[k])
                self._recount()
                return
            # start_t < pivot_time here, so start_i is a real (non-empty) deque.
            self._move_front_to_past(start_i)
            moves[start_i] += 1

    def _virtual_time(self, k: int) -> int:
        dq = self._deques[k]
        if dq:
            return dq[0][0]
        # Exhausted input: its next message is no earlier than the last one plus the minimum
        # period, and any candidate contains the pivot anyway.
        bound = self._past[k][-1][0] + self._min_period[k]
        return bound if bound > self._pivot_time else self._pivot_time

    def _boundaries(self) -> tuple[int, int, int, int]:
        """Earliest head (first index on ties) and latest head (last index on ties)."""
        deques = self._deques
        start_i = end_i = 0
        start_t = end_t = deques[0][0][0]
        for k in range(1, self._n):
            t = deques[k][0][0]
            if t < start_t:
                start_i, start_t = k, t
            if t >= end_t:
                end_i, end_t = k, t
        return start_i, start_t, end_i, end_t

    def _make_candidate(self) -> None:
        self._candidate = [dq[0] for dq in self._deques]
        # Everything the sweep moved over precedes the new candidate and can never be used.
        for k, past in enumerate(self._past):
            if past:
                for entry in past:
                    self._drop(k, entry[1], 'unmatched')
                past.clear()

    def _publish_candidate(self) -> None:
        candidate = self._candidate
        assert candidate is not None  # noqa: S101  (internal invariant)
        self._released.append(tuple([entry[1] for entry in candidate]))
        for k in range(self._n):
            if self._past[k]:
                self._recover(k, len(self._past[k]))
            head = self._deques[k].popleft()
            assert head is candidate[k]  # noqa: S101  (the candidate is always the front)
            self._last_emitted[k] = head[0]
        self._candidate = None
        self._pivot = None
        self._recount()

    def _abandon_candidate(self) -> None:
        self._candidate = None
        self._pivot = None

    def _delete_front(self, k: int, reason: str) -> None:
        entry = self._deques[k].popleft()
        if not self._deques[k]:
            self._num_non_empty -= 1
        self._drop(k, entry[1], reason)

    def _move_front_to_past(self, k: int) -> None:
        dq = self._deques[k]
        self._past[k].append(dq.popleft())
        if not dq:
            self._num_non_empty -= 1

    def _recover(self, k: int, count: int) -> None:
        past = self._past[k]
        dq = self._deques[k]
        for _ in range(count):
            dq.appendleft(past.pop())

    def _recover_all(self) -> None:
        for k in range(self._n):
            self._recover(k, len(self._past[k]))
        self._recount()

    def _recount(self) -> None:
        count = 0
        for dq in self._deques:
            if dq:
                count += 1
        self._num_non_empty = count


    def _drop(self, k: int, item: Any, reason: str) -> None:
        counts = self._counts[k]
        counts[reason] = counts.get(reason, 0) + 1
        if self._on_drop is not None:
            self._dropped.append((k, item, reason))

    def _flush_drops(self) -> None:
        # Called once the state is consistent, so a hook sees (and may query) a sane matcher.
        if not self._dropped:
            return
        dropped, self._dropped = self._dropped, []
        hook = self._on_drop
        if hook is not None:
            for k, item, reason in dropped:
                hook(k, item, reason)
