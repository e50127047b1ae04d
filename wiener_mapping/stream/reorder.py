"""Stamp-order merge of input streams that arrive out of order across topics.

DDS orders the messages of one topic, not of two: under load, or when a bag is played faster
than real time, the velocity topic can lag the sonar topic by many messages. The pipeline's
pairing does not care (:mod:`wiener_mapping.stream.matcher`), but its time policies do: a depth
that arrives before the velocity samples of the same stretch would look like a depth without
velocity (``velocity_timeout``). :class:`StampMerge` hands items out in stamp order once every
stream has been seen past their stamp (the *watermark*: the smallest of the streams' newest
stamps), or once every stream that lags them delivered nothing for ``timeout`` seconds of wall
time (a stream that is really silent must not hold the other back for ever; one that still
delivers, however late, is waited for). A stream's watermark is its latest stamp (one topic
arrives in order), so after a backward jump a stream is only taken as seen up to its new
stamps. The node's inbox and the offline mapper both merge
this way, so they process the same messages in the same order.
"""

from __future__ import annotations

import heapq
import math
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
        # wall time of the latest arrival per stream: a stream that still delivers is late,
        # not silent (under load an executor serves topics in turn, so the faster topic
        # falls behind the slower one by many messages)
        self._arrived = [-math.inf] * self._n

    def __len__(self) -> int:
        return len(self._heap)

    def put(self, stream: int, stamp_ns: int, item: Any, now: float = 0.0) -> None:
        """Queue ``item`` of ``stream`` stamped ``stamp_ns`` (``now``: wall time, s)."""
        heapq.heappush(self._heap, (int(stamp_ns), stream, self._seq, item, now))
        self._seq += 1
        if stream < self._n:
            # the latest stamp, not the largest: one topic arrives in order, and after a
            # backward jump (a bag loop) the stream is only known up to its new stamps
            self.newest[stream] = stamp_ns
            self._arrived[stream] = now

    def watermark(self) -> float:
        """The stamp up to which every stream has been seen (``-inf`` before each has)."""
        return min(self.newest) if self._n else math.inf

    def pop_ready(self, now: float = 0.0, limit: int | None = None
                  ) -> list[tuple[int, int, Any, float]]:
        """Release ``(stamp, stream, item, put_time)`` in stamp order: items at or below the
        watermark, fixes, and items every lagging stream has been silent for ``timeout``
        (at most ``limit``)."""
        out: list[tuple[int, int, Any, float]] = []
        heap = self._heap
        mark = self.watermark()
        cap = math.inf if limit is None else limit
        while heap and len(out) < cap:
            stamp, stream, _, item, t = heap[0]
            if stamp <= mark or stream >= self._n or self._silent(stamp, t, now):
                heapq.heappop(heap)
                out.append((stamp, stream, item, t))
            else:
                break
        return out

    def _silent(self, stamp: int, put: float, now: float) -> bool:
        """Whether every stream not yet seen up to ``stamp`` delivered nothing for ``timeout``
        seconds (counted from the item's own arrival at the earliest)."""
        if self._timeout is None:
            return False
        return all(now - max(self._arrived[s], put) >= self._timeout
                   for s in range(self._n) if self.newest[s] < stamp)

    def flush(self) -> list[tuple[int, int, Any, float]]:
        """Release everything, in stamp order (end of a bag)."""
        out = []
        while self._heap:
            stamp, stream, _, item, t = heapq.heappop(self._heap)
            out.append((stamp, stream, item, t))
        return out


__all__ = ['StampMerge']
