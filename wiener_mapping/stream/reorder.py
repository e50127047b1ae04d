"""Stamp-order merge of input streams that arrive out of order across topics.

DDS orders the messages of one topic, not of two: under load, or when a bag is played faster
than real time, the velocity topic can lag the sonar topic by many messages. The pipeline's
pairing does not care (:mod:`wiener_mapping.stream.matcher`), but its time policies do: a depth
that arrives before the velocity samples of the same stretch would look like a depth without
velocity (``velocity_timeout``). :class:`StampMerge` hands items out in stamp order once every
stream has been seen past their stamp (the *watermark*: the smallest of the streams' newest
stamps), or once they waited ``timeout`` seconds of wall time (a stream that is really silent
must not hold the other back for ever). A stream's watermark is its latest stamp (one topic
arrives in order), so after a backward jump a stream is only taken as seen up to its new
stamps. The node's inbox and the offline mapper both merge
this way, so they process the same messages in the same order.
"""

from __future__ import annotations

import heapq
import math
from collections import deque
from typing import Any


class StampMerge:
    """Items of ``streams`` input streams, released in stamp order (module docstring).

    Args:
        streams: number of watermarked streams (indices ``0..streams-1``); items put with a
            larger index (e.g. an operator's fix) are released at once, in stamp order with
            the rest.
        timeout: wall seconds after which an item is released whatever the watermark (None:
            never; :meth:`flush` releases the rest).

    Not thread-safe: callers serialize (the node's inbox holds a lock around it).
    """

    def __init__(self, streams: int = 2, timeout: float | None = None) -> None:
        self._n = int(streams)
        self._timeout = timeout
        self._heap: list[tuple[int, int, int, Any, float]] = []
        self._seq = 0
        self.newest = [-math.inf] * self._n
        # arrival order (put time, seq) with lazy deletion: the oldest waiting item in O(1)
        self._arrivals: deque[tuple[float, int]] = deque()
        self._popped: set[int] = set()

    def __len__(self) -> int:
        return len(self._heap)

    def put(self, stream: int, stamp_ns: int, item: Any, now: float = 0.0) -> None:
        """Queue ``item`` of ``stream`` stamped ``stamp_ns`` (``now``: wall time, s)."""
        heapq.heappush(self._heap, (int(stamp_ns), stream, self._seq, item, now))
        if self._timeout is not None:
            self._arrivals.append((now, self._seq))
        self._seq += 1
        if stream < self._n:
            # the latest stamp, not the largest: one topic arrives in order, and after a
            # backward jump (a bag loop) the stream is only known up to its new stamps
            self.newest[stream] = stamp_ns

    def watermark(self) -> float:
        """The stamp up to which every stream has been seen (``-inf`` before each has)."""
        return min(self.newest) if self._n else math.inf

    def pop_ready(self, now: float = 0.0, limit: int | None = None
                  ) -> list[tuple[int, int, Any, float]]:
        """Release ``(stamp, stream, item, put_time)`` in stamp order: items at or below the
        watermark, fixes, and items that waited ``timeout`` (at most ``limit``)."""
        out: list[tuple[int, int, Any, float]] = []
        heap = self._heap
        mark = self.watermark()
        cap = math.inf if limit is None else limit
        while heap and len(out) < cap:
            stamp, stream, seq, item, t = heap[0]
            if stamp <= mark or stream >= self._n or self._expired(now):
                heapq.heappop(heap)
                if self._timeout is not None:
                    self._popped.add(seq)
                out.append((stamp, stream, item, t))
            else:
                break
        return out

    def _expired(self, now: float) -> bool:
        """Whether any queued item has waited ``timeout`` (then the head goes, to keep order)."""
        if self._timeout is None:
            return False
        arrivals, popped = self._arrivals, self._popped
        while arrivals and arrivals[0][1] in popped:
            popped.discard(arrivals.popleft()[1])
        return bool(arrivals) and now - arrivals[0][0] >= self._timeout

    def flush(self) -> list[tuple[int, int, Any, float]]:
        """Release everything, in stamp order (end of a bag)."""
        out = []
        while self._heap:
            stamp, stream, _, item, t = heapq.heappop(self._heap)
            out.append((stamp, stream, item, t))
        self._arrivals.clear()
        self._popped.clear()
        return out


__all__ = ['StampMerge']
