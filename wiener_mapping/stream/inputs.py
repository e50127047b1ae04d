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
  - ``too_fast``: speed above ``max_speed`` (m/s, the vehicle's limit);
  - ``too_accelerating``: the change from the previous accepted velocity sample, over their
    stamp interval, exceeds ``max_acceleration`` (m/s²). After
    :data:`ACCELERATION_REANCHOR` such rejections in a row the next sample is accepted (and
    counted as ``too_accelerating`` no more): a wrong sample must not lock the stream out;
  - REP-117 ranges (docs/ros.md §7): ``range_nan`` (erroneous), ``range_too_close`` (-Inf),
    ``range_no_return`` (+Inf), ``negative_range``, ``below_min_range``, ``above_max_range``
    (a NaN limit rejects nothing);
  - ``duplicate_stamp``: the same stamp as the previous accepted one of the stream (a re-sent
    message, whether or not it was paired yet);
  - ``stale``: at or before the last processed pair (for velocity strictly before, since a
    sample at the pair time still shapes the next interval);
  - ``backward_stamp``: other stamps behind the previous accepted one of the stream;
  - ``time_outlier``: a stamp far from the stream's recent stamps that no consistent run of
    messages confirmed (:class:`StampGate`).
* **Time sanity** (:class:`StampGate`, docs/health.md §4). A stamp more than
  ``time_jump_threshold`` seconds after the newest accepted stamp of either stream, or more than
  that before the newest of its own stream, is *held*, not obeyed. Held messages are released
  only when ``time_jump_confirm`` consecutive messages of the stream agree with each other
  (increasing, each within the threshold of the previous): forward on one stream while the
  other is silent or holds messages of the same stretch (a gap in the data, bridged by the
  pipeline), backward on both streams (a
  bag loop or seek: the pipeline starts a new epoch, keeping the learned map). Any message
  that is not held voids what is held on both streams: those are counted as
  ``time_outlier``. So a single message stamped 10⁶ s ahead, or three pairs stamped 10 s back,
  never move the estimate. At most ``100 · time_jump_confirm`` messages are held per stream
  (room for a fast stream while a slow one confirms); the oldest beyond that are counted as
  ``time_outlier``.
* **Measurement variance.** ``Range.variance`` is used when it is finite and > 0 (0 means
  unknown, REP/common_interfaces#181), otherwise the configured ``measurement_variance``
  (:func:`depth_variance`).
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any, Final, NamedTuple

from wiener_mapping.stream.integration import NS_PER_S
from wiener_mapping.validation import as_real, as_string

#: Stream names, in matcher input order.
STREAMS: Final[tuple[str, str]] = ('velocity', 'depth')
VELOCITY: Final = 0
DEPTH: Final = 1

VELOCITY_REJECTIONS: Final[tuple[str, ...]] = (
    'zero_stamp', 'wrong_frame', 'non_finite', 'too_fast', 'too_accelerating',
    'duplicate_stamp', 'stale', 'backward_stamp', 'time_outlier')
"""Reasons a velocity sample is rejected (checked in this order; the first that applies)."""

DEPTH_REJECTIONS: Final[tuple[str, ...]] = (
    'zero_stamp', 'wrong_frame', 'range_nan', 'range_too_close', 'range_no_return',
    'negative_range', 'below_min_range', 'above_max_range', 'no_valid_beams', 'duplicate_stamp',
    'stale', 'backward_stamp', 'time_outlier')
"""Reasons a depth (Range) reading or a multibeam ping is rejected (checked in this order).

``no_valid_beams``: a ping without a finite sounding (its single beams are checked, and counted,
where the returns are converted: :mod:`wiener_mapping.stream.vehicle`).

``range_nan``, ``range_too_close`` (-Inf) and ``range_no_return`` (+Inf) are the REP-117 special
values; all are rejections here because none carries a usable depth.
"""

#: Consecutive ``too_accelerating`` rejections after which the next sample is accepted.
ACCELERATION_REANCHOR: Final = 5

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


def _limit(value: object, name: str, unit: str) -> float:
    """A positive limit; ``inf`` disables it."""
    if isinstance(value, float) and value == math.inf:
        return math.inf
    return as_real(value, name, minimum=0.0, open_minimum=True, unit=unit)


class InputChecks:
    """The per-message checks of both streams and the stamps they compare against.

    Args:
        velocity_frame, depth_frame: expected frame ids (``''`` accepts any).
        max_speed: largest accepted speed (m/s, > 0; ``inf`` disables).
        max_acceleration: largest accepted velocity change per second (m/s², > 0; ``inf``
            disables).

    :meth:`check_velocity_value` / :meth:`check_depth_value` test a message on its own (before
    the :class:`StampGate`); :meth:`check_velocity` / :meth:`check_depth` test its stamp
    against the stream (after the gate) and remember it. Each returns ``None`` for an accepted
    message or the rejection reason. ``last_pair_ns`` is the depth stamp of the last processed
    pair (None before the first), for the ``stale`` test.
    """

    def __init__(self, velocity_frame: str = '', depth_frame: str = '',
                 max_speed: float = math.inf, max_acceleration: float = math.inf) -> None:
        self._velocity_frame = as_string(velocity_frame, 'velocity_frame')
        self._depth_frame = as_string(depth_frame, 'depth_frame')
        self._max_speed = _limit(max_speed, 'max_speed', 'm/s')
        self._max_accel = _limit(max_acceleration, 'max_acceleration', 'm/s^2')
        #: Last accepted stamp per stream (ns), None before the first (or after a reset).
        self.last_stamp: list[int | None] = [None, None]
        self._last_velocity: tuple[int, float, float] | None = None
        self._accel_run = 0

    def reset(self) -> None:
        """Forget the last accepted stamps (a new epoch)."""
        self.last_stamp = [None, None]
        self._last_velocity = None
        self._accel_run = 0

    def check_velocity_value(self, stamp: int, vx: float, vy: float,
                             frame_id: str) -> str | None:
        """Stamp, frame and value of one velocity sample (ns, m/s) on their own."""
        if stamp <= 0:
            return 'zero_stamp'
        expected = self._velocity_frame
        if frame_id != expected and not frame_matches(expected, frame_id):
            return 'wrong_frame'
        if not (math.isfinite(vx) and math.isfinite(vy)):
            return 'non_finite'
        if vx * vx + vy * vy > self._max_speed * self._max_speed:
            return 'too_fast'
        return None

    def check_depth_value(self, stamp: int, y: float, min_range: float, max_range: float,
                          frame_id: str) -> str | None:
        """Stamp, frame and REP-117 range of one reading (ns, m) on their own."""
        if stamp <= 0:
            return 'zero_stamp'
        expected = self._depth_frame
        if frame_id != expected and not frame_matches(expected, frame_id):
            return 'wrong_frame'
        return range_rejection(y, min_range, max_range)

    def check_velocity(self, stamp: int, vx: float, vy: float,
                       last_pair_ns: int | None) -> str | None:
        """Order and acceleration of a velocity sample the gate passed; see the module policies."""
        last = self.last_stamp[VELOCITY]
        if last is not None and stamp == last:
            return 'duplicate_stamp'
        if last_pair_ns is not None and stamp < last_pair_ns:
            return 'stale'
        if last is not None and stamp < last:
            return 'backward_stamp'
        prev = self._last_velocity
        if prev is not None and math.isfinite(self._max_accel):
            dt = (stamp - prev[0]) / NS_PER_S
            dv = math.hypot(vx - prev[1], vy - prev[2])
            if dv > self._max_accel * dt:
                self._accel_run += 1
                if self._accel_run <= ACCELERATION_REANCHOR:
                    return 'too_accelerating'
        self._accel_run = 0
        self.last_stamp[VELOCITY] = stamp
        self._last_velocity = (stamp, vx, vy)
        return None

    def check_depth(self, stamp: int, last_pair_ns: int | None) -> str | None:
        """Order of a reading the gate passed; see the module policies."""
        last = self.last_stamp[DEPTH]
        if last is not None and stamp == last:
            return 'duplicate_stamp'
        if last_pair_ns is not None and stamp <= last_pair_ns:
            return 'stale'
        if last is not None and stamp < last:
            return 'backward_stamp'
        self.last_stamp[DEPTH] = stamp
        return None


Held = tuple[int, int, Any]
"""A message released by the gate: ``(stream, stamp_ns, payload)``."""


class GateResult(NamedTuple):
    """What one offered message released (see :meth:`StampGate.offer`).

    Attributes:
        released: messages to process now, in stamp order (the offered one, or the run a
            confirmed jump released).
        outliers: ``(stream, stamp_ns)`` of held messages voided by this one.
        jump: ``None``, ``'forward'`` (a gap) or ``'backward'`` (a new epoch: reset the
            pipeline, keeping the map, before processing ``released``).
        jump_s: the size of the jump in seconds (signed; 0 without a jump).
    """

    released: list[Held]
    outliers: list[tuple[int, int]]
    jump: str | None
    jump_s: float


class StampGate:
    """Holds stamps far from the streams' recent ones until a consistent run confirms them.

    Args:
        threshold: distance (s) beyond which a stamp is far (``time_jump_threshold``).
        confirm: consecutive consistent messages of a stream that confirm a jump.
        max_held: most messages held per stream (default ``100 · confirm``).

    See the module docstring for the policy.
    """

    def __init__(self, threshold: float = 5.0, confirm: int = 10,
                 max_held: int | None = None) -> None:
        jump = as_real(threshold, 'time_jump_threshold', minimum=0.0, open_minimum=True,
                       unit='s')
        self._thr = round(jump * NS_PER_S)
        self._confirm = max(int(confirm), 1)
        self._cap = max(int(max_held), 1) if max_held is not None else 100 * self._confirm
        self._held: list[deque[Held]] = [deque(), deque()]
        #: Newest stamp the gate passed per stream (ns), None before the first.
        self.newest: list[int | None] = [None, None]

    def reset(self) -> None:
        """Forget everything (a reset requested from outside)."""
        self._held = [deque(), deque()]
        self.newest = [None, None]

    def held(self, stream: int) -> int:
        """Messages held on ``stream``."""
        return len(self._held[stream])

    def _far(self, stream: int, stamp: int) -> int:
        """+1 (far ahead), -1 (far behind its own stream) or 0."""
        ahead = [n for n in self.newest if n is not None]
        if ahead and stamp > max(ahead) + self._thr:
            return 1
        own = self.newest[stream]
        if own is not None and stamp < own - self._thr:
            return -1
        return 0

    def _consistent(self, run: deque[Held]) -> int:
        """Direction of a confirmed run (+1/-1), 0 if it is not (yet) confirmed."""
        if len(run) < self._confirm:
            return 0
        stamps = [m[1] for m in run]
        if any(b <= a or b - a > self._thr for a, b in zip(stamps, stamps[1:])):
            return 0
        return self._far(run[0][0], stamps[0])

    def offer(self, stream: int, stamp: int, payload: Any) -> GateResult:
        """Offer one message that passed its value checks (see the module policies)."""
        far = self._far(stream, stamp)
        if far == 0:
            outliers = [(m[0], m[1]) for run in self._held for m in run]
            self._held = [deque(), deque()]
            self._pass(stream, stamp)
            return GateResult([(stream, stamp, payload)], outliers, None, 0.0)
        run = self._held[stream]
        outliers = []
        if run and (stamp <= run[-1][1] or stamp - run[-1][1] > self._thr):
            outliers = [(m[0], m[1]) for m in run]     # not a continuation: start over
            run.clear()
        run.append((stream, stamp, payload))
        while len(run) > self._cap:
            old = run.popleft()
            outliers.append((old[0], old[1]))
        other = self._held[1 - stream]
        direction = self._consistent(run)
        if direction > 0 and all(self._far(m[0], m[1]) > 0
                                 and abs(m[1] - run[-1][1]) <= self._thr for m in other):
            # a gap in the data: what the other stream holds came after it as well
            ref = max(n for n in self.newest if n is not None)
            released = sorted([*run, *other], key=lambda m: (m[1], m[0]))
            self._held = [deque(), deque()]
            for m in released:
                self._pass(m[0], m[1])
            return GateResult(released, outliers, 'forward', (released[0][1] - ref) / NS_PER_S)
        if direction < 0 and self._consistent(other) < 0:
            own = self.newest[stream]
            back = (run[0][1] - own) / NS_PER_S if own is not None else 0.0
            released = sorted([*run, *other], key=lambda m: (m[1], m[0]))
            self._held = [deque(), deque()]
            self.newest = [None, None]
            for m in released:
                self._pass(m[0], m[1])
            return GateResult(released, outliers, 'backward', back)
        return GateResult([], outliers, None, 0.0)

    def _pass(self, stream: int, stamp: int) -> None:
        cur = self.newest[stream]
        if cur is None or stamp > cur:
            self.newest[stream] = stamp


__all__ = ['ACCELERATION_REANCHOR', 'DEPTH', 'DEPTH_REJECTIONS', 'REJECTIONS', 'STREAMS',
           'VELOCITY', 'VELOCITY_REJECTIONS', 'GateResult', 'InputChecks', 'StampGate',
           'depth_variance', 'frame_matches', 'range_rejection']
