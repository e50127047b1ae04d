"""Per-stream input checks: which velocity and depth messages the pipeline accepts.

Policies
--------
* **Rejections** are counted per stream and reason (:data:`VELOCITY_REJECTIONS`,
  :data:`DEPTH_REJECTIONS`, checked in that order, the first that applies); a rejected message
  never touches the estimate:

  - ``zero_stamp``: zero (or negative) header stamp (an unset stamp);
  - ``wrong_frame``: ``frame_id`` differs from ``velocity_frame``/``depth_frame`` (``''``
    accepts any; a leading ``/`` is ignored on both sides);
  - ``non_finite``: NaN or ±Inf velocity;
  - REP-117 ranges (docs/ros.md §7): ``range_nan`` (erroneous), ``range_too_close`` (-Inf),
    ``range_no_return`` (+Inf), ``negative_range``, ``below_min_range``, ``above_max_range``
    (a NaN limit rejects nothing);
  - ``duplicate_stamp``: the same stamp as the previous accepted one of the stream (a re-sent
    message, whether or not it was paired yet);
  - ``stale``: at or before the last processed pair (for velocity strictly before, since a
    sample at the pair time still shapes the next interval);
  - ``backward_stamp``: other stamps behind the previous accepted one of the stream.
* **Time jump.** A stamp more than ``time_jump_threshold`` seconds before the last accepted
  stamp of its own stream (a bag loop or seek, docs/ros.md §7) is not rejected: it starts a new
  epoch. :class:`InputChecks` reports ``"time jumped back by X s on <stream>: reset"`` to its
  ``on_time_jump`` hook, which resets the pipeline, and then checks the message as the first of
  the new epoch. Zero stamps and wrong frames are rejected before this test, so they never
  reset anything.
* **Measurement variance.** ``Range.variance`` is used when it is finite and > 0 (0 means
  unknown, REP/common_interfaces#181), otherwise the configured ``measurement_variance``
  (:func:`depth_variance`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Final

from wiener_mapping.stream.integration import NS_PER_S
from wiener_mapping.validation import as_real, as_string

#: Stream names, in matcher input order.
STREAMS: Final[tuple[str, str]] = ('velocity', 'depth')
VELOCITY: Final = 0
DEPTH: Final = 1

VELOCITY_REJECTIONS: Final[tuple[str, ...]] = (
    'zero_stamp', 'wrong_frame', 'non_finite', 'duplicate_stamp', 'stale', 'backward_stamp')
"""Reasons a velocity sample is rejected (checked in this order; the first that applies)."""

DEPTH_REJECTIONS: Final[tuple[str, ...]] = (
    'zero_stamp', 'wrong_frame', 'range_nan', 'range_too_close', 'range_no_return',
    'negative_range', 'below_min_range', 'above_max_range', 'no_valid_beams', 'duplicate_stamp',
    'stale', 'backward_stamp')
"""Reasons a depth (Range) reading or a multibeam ping is rejected (checked in this order).

``no_valid_beams``: a ping without a finite sounding (its single beams are checked, and counted,
where the returns are converted: :mod:`wiener_mapping.stream.vehicle`).

``range_nan``, ``range_too_close`` (-Inf) and ``range_no_return`` (+Inf) are the REP-117 special
values; all are rejections here because none carries a usable depth.
"""

#: Rejection reasons per stream, in :data:`STREAMS` order.
REJECTIONS: Final[tuple[tuple[str, ...], tuple[str, ...]]] = (VELOCITY_REJECTIONS,
                                                              DEPTH_REJECTIONS)


def frame_matches(expected: str, frame_id: str) -> bool:
    """Whether ``frame_id`` is the ``expected`` frame (``''`` accepts any; leading ``/`` ignored)."""
    return not expected or expected.lstrip('/') == (frame_id or '').lstrip('/')


def range_rejection(y: float, min_range: float, max_range: float) -> str | None:
    """The REP-117 reason a range ``y`` (m) within ``[min_range, max_range]`` is unusable."""
    if math.isnan(y):
        return 'range_nan'
    if y == -math.inf:
        return 'range_too_close'
    if y == math.inf:
        return 'range_no_return'
    if y < 0.0:
        return 'negative_range'
    if y < min_range:       # False for a NaN limit: an unusable limit rejects nothing
        return 'below_min_range'
    if y > max_range:
        return 'above_max_range'
    return None


def depth_variance(variance: float, default: float) -> float:
    """The variance of a reading (m²): ``variance`` if finite and > 0, else ``default``."""
    return variance if math.isfinite(variance) and variance > 0.0 else default


class InputChecks:
    """The checks of both streams and the stamps they compare against.

    Args:
        velocity_frame, depth_frame: expected frame ids (``''`` accepts any).
        time_jump_threshold: backward step (s) that counts as a time jump (> 0).
        on_time_jump: called with the reset message when a time jump is detected; it must
            reset the pipeline (including this object, :meth:`reset`) before the check goes on.

    The check methods return ``None`` for an accepted message (and remember its stamp) or the
    rejection reason. ``last_pair_ns`` is the depth stamp of the last processed pair (None
    before the first), for the ``stale`` test.
    """

    def __init__(self, velocity_frame: str = '', depth_frame: str = '',
                 time_jump_threshold: float = 5.0,
                 on_time_jump: Callable[[str], None] | None = None) -> None:
        self._velocity_frame = as_string(velocity_frame, 'velocity_frame')
        self._depth_frame = as_string(depth_frame, 'depth_frame')
        jump = as_real(time_jump_threshold, 'time_jump_threshold', minimum=0.0,
                       open_minimum=True, unit='s')
        self._jump_ns = round(jump * NS_PER_S)
        self._on_time_jump = on_time_jump if on_time_jump is not None else self._forget
        #: Last accepted stamp per stream (ns), None before the first (or after a reset).
        self.last_stamp: list[int | None] = [None, None]

    def reset(self) -> None:
        """Forget the last accepted stamps (a new epoch)."""
        self.last_stamp = [None, None]

    def _forget(self, _message: str) -> None:
        self.reset()

    def _jumped(self, stream: int, back_ns: int) -> None:
        self._on_time_jump(f'time jumped back by {back_ns / NS_PER_S:.3f} s on '
                           f'{STREAMS[stream]}: reset')

    def check_velocity(self, stamp: int, vx: float, vy: float, frame_id: str,
                       last_pair_ns: int | None) -> str | None:
        """Check one velocity sample (stamp ns, velocity m/s); see the module policies."""
        if stamp <= 0:
            return 'zero_stamp'
        expected = self._velocity_frame
        if frame_id != expected and not frame_matches(expected, frame_id):
            return 'wrong_frame'
        last = self.last_stamp[VELOCITY]
        if last is not None and stamp < last - self._jump_ns:
            self._jumped(VELOCITY, last - stamp)
            last = last_pair_ns = None      # the hook has reset the pipeline
        if not (math.isfinite(vx) and math.isfinite(vy)):
            return 'non_finite'
        if last is not None and stamp == last:
            return 'duplicate_stamp'
        if last_pair_ns is not None and stamp < last_pair_ns:
            return 'stale'
        if last is not None and stamp < last:
            return 'backward_stamp'
        self.last_stamp[VELOCITY] = stamp
        return None

    def check_depth(self, stamp: int, y: float, min_range: float, max_range: float,
                    frame_id: str, last_pair_ns: int | None) -> str | None:
        """Check one range reading (stamp ns, range and limits m); see the module policies."""
        if stamp <= 0:
            return 'zero_stamp'
        expected = self._depth_frame
        if frame_id != expected and not frame_matches(expected, frame_id):
            return 'wrong_frame'
        last = self.last_stamp[DEPTH]
        if last is not None and stamp < last - self._jump_ns:
            self._jumped(DEPTH, last - stamp)
            last = last_pair_ns = None      # the hook has reset the pipeline
        reason = range_rejection(y, min_range, max_range)
        if reason is not None:
            return reason
        if last is not None and stamp == last:
            return 'duplicate_stamp'
        if last_pair_ns is not None and stamp <= last_pair_ns:
            return 'stale'
        if last is not None and stamp < last:
            return 'backward_stamp'
        self.last_stamp[DEPTH] = stamp
        return None


__all__ = ['DEPTH', 'DEPTH_REJECTIONS', 'REJECTIONS', 'STREAMS', 'VELOCITY',
           'VELOCITY_REJECTIONS', 'InputChecks', 'depth_variance', 'frame_matches',
           'range_rejection']
