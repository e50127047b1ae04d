"""Drop-in replacements for the parts of ROS 2 ``message_filters`` (Python) we use.

There is no ``message_filters`` wheel on PyPI, so this module provides the same call shapes
(``Subscriber``, ``SimpleFilter``, ``ApproximateTimeSynchronizer`` with ``registerCallback``) on
top of :class:`wiener_mapping.stream.matcher.ApproximateTimeMatcher`. The matching semantics are
the C++ ApproximateTime policy bounded by ``slop``, not the ROS 2 Python heuristic; see
``docs/synchronizer.md`` for the differences.

Example::

    twist = Subscriber(node, TwistStamped, 'twist', qos_profile=50)
    rng = Subscriber(node, Range, 'range', qos_profile=50)
    sync = ApproximateTimeSynchronizer([twist, rng], queue_size=20, slop=0.02)
    sync.registerCallback(on_pair)            # on_pair(twist_msg, range_msg)
    sync.registerDropCallback(on_drop)        # on_drop(input_index, msg, reason)
"""

from __future__ import annotations

import math
import threading
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import rclpy.logging
from rclpy.clock import Clock, ROSClock

from wiener_mapping.errors import ValidationError
from wiener_mapping.stream.matcher import ApproximateTimeMatcher

if TYPE_CHECKING:
    from rclpy.node import Node
    from rclpy.qos import QoSProfile

_NS_PER_S = 1_000_000_000


class SimpleFilter:
    """Base of every filter: keeps callbacks and fans messages out to them.

    Same contract as ``message_filters.SimpleFilter``: a callback registered with extra
    ``args`` is called as ``cb(*msgs, *args)``.
    """

    def __init__(self) -> None:
        self.callbacks: dict[int, tuple[Callable[..., Any], tuple[Any, ...]]] = {}
        # Monotonic ids: ROS uses len(callbacks), which can hand out a live id again after a pop.
        self._next_connection = 0

    def registerCallback(self, cb: Callable[..., Any], *args: Any) -> int:  # noqa: N802
        """Register ``cb`` to receive this filter's output.

        Args:
            cb: called as ``cb(*msgs, *args)`` for every output.
            *args: extra arguments appended to every call.

        Returns:
            A connection id (key into :attr:`callbacks`).
        """
        conn = self._next_connection
        self._next_connection += 1
        self.callbacks[conn] = (cb, args)
        return conn

    def signalMessage(self, *msg: Any) -> None:  # noqa: N802
        """Call every registered callback with ``msg`` followed by its extra args."""
        for cb, args in list(self.callbacks.values()):
            cb(*(msg + args))


class Subscriber(SimpleFilter):
    """A ROS 2 subscription as the first filter of a chain.

    Args:
        node: the node that owns the subscription (its clock stamps headerless messages).
        msg_type: message class, e.g. ``geometry_msgs.msg.TwistStamped``.
        topic: topic name.
        qos_profile: a ``QoSProfile`` or a history depth (default 10: reliable, volatile, as in
            ``message_filters``). Publisher and subscriber QoS must be compatible, or nothing
            arrives and rclpy only logs a warning.
        **kwargs: passed on to ``node.create_subscription`` (e.g. ``callback_group``).
    """

    def __init__(
        self,
        node: Node,
        msg_type: type,
        topic: str,
        qos_profile: QoSProfile | int = 10,
        **kwargs: Any,
    ) -> None:
        super().__init__()
        self.node = node
        self.topic = topic
        self.sub = node.create_subscription(msg_type, topic, self.callback, qos_profile, **kwargs)

    def callback(self, msg: Any) -> None:
        """Subscription callback: forward ``msg`` to the connected filters."""
        self.signalMessage(msg)

    def getTopic(self) -> str:  # noqa: N802
        """Return the topic name given at construction."""
        return self.topic

    def __getattr__(self, key: str) -> Any:
        # Like message_filters: unknown attributes are served by the rclpy Subscription.
        sub = self.__dict__.get('sub')
        if sub is None:
            raise AttributeError(key)
        return getattr(sub, key)


def stamp_ns_of(msg: Any) -> int | None:
    """Return ``msg.header.stamp`` in ns, or None if the message has no header stamp.

    Accepts ``builtin_interfaces/Time`` (``sec``, ``nanosec``) and ``rclpy.time.Time``
    (``nanoseconds``) stamps.
    """
    header = getattr(msg, 'header', None)
    stamp = getattr(header, 'stamp', None) if header is not None else None
    if stamp is None:
        return None
    ns = getattr(stamp, 'nanoseconds', None)
    if ns is not None:
        return int(ns)
    return int(stamp.sec) * _NS_PER_S + int(stamp.nanosec)


class ApproximateTimeSynchronizer(SimpleFilter):
    """Approximately synchronize messages by their header stamps.

    Output callbacks registered with :meth:`registerCallback` get one message per input, in
    input order. They run outside the matching lock, in emission order, and never concurrently
    with each other (a second thread that releases a set while callbacks run queues it for the
    thread already dispatching). This avoids the callback-under-lock problems of ROS 2 Python
    (ros2/message_filters#65, #169).

    Args:
        fs: input filters (e.g. :class:`Subscriber`), anything with ``registerCallback``.
        queue_size: maximum messages held per input (>= 1).
        slop: maximum spread of a set, newest minus oldest stamp (s, >= 0, inclusive).
        allow_headerless: stamp messages without ``header.stamp`` with the clock's ``now()``;
            otherwise they are dropped with reason ``'headerless'`` (warned once).
        age_penalty: see :class:`~wiener_mapping.stream.matcher.ApproximateTimeMatcher`.
        min_period: optional per-input lower bound on the stamp gap between consecutive
            messages (s); lets a set be emitted without waiting for the next message.
        clock: clock for headerless messages; defaults to the clock of the first input that has
            a ``node`` (a :class:`Subscriber`), else a fresh ``ROSClock``.

    Raises:
        ValidationError: (a ValueError) an argument is invalid; the message names it.
    """

    def __init__(
        self,
        fs: Sequence[Any],
        queue_size: int,
        slop: float,
        allow_headerless: bool = False,  # noqa: FBT001, FBT002  (message_filters signature)
        *,
        age_penalty: float = 0.0,
        min_period: Sequence[float] | None = None,
        clock: Clock | None = None,
    ) -> None:
        super().__init__()
        self.slop = _seconds('slop', slop)
        self.queue_size = queue_size
        self.allow_headerless = bool(allow_headerless)
        periods_ns = None
        if min_period is not None:
            periods_ns = [
                round(_seconds(f'min_period[{k}]', p) * _NS_PER_S)
                for k, p in enumerate(min_period)]
        self._lock = threading.Lock()
        self._pending: deque[tuple[bool, tuple[Any, ...]]] = deque()  # (is_set, payload)
        self._dispatching = False
        self._drop_callbacks: dict[int, Callable[[int, Any, str], None]] = {}
        self._next_drop_connection = 0
        self._fs = list(fs)
        self._clock = clock
        self._warned_headerless = False
        # round(): 0.1 * 1e9 is 100000000.00000001, int() would truncate other values downwards.
        self._matcher = ApproximateTimeMatcher(
            len(self._fs), queue_size, round(self.slop * _NS_PER_S),
            age_penalty=age_penalty, min_period_ns=periods_ns,
            on_drop=self._queue_drop, extra_drop_reasons=('headerless',))
        self.connectInput(self._fs)

    def connectInput(self, fs: Sequence[Any]) -> None:  # noqa: N802
        """Connect the input filters (called by the constructor)."""
        self.input_connections = [f.registerCallback(self.add, k) for k, f in enumerate(fs)]

    def registerDropCallback(self, cb: Callable[[int, Any, str], None]) -> int:  # noqa: N802
        """Register ``cb(input_index, msg, reason)``, called for every dropped message.

        Reasons are those of :data:`wiener_mapping.stream.matcher.DROP_REASONS` plus
        ``'headerless'``. Drop callbacks run like output callbacks (outside the lock, in order).

        Returns:
            A connection id.
        """
        conn = self._next_drop_connection
        self._next_drop_connection += 1
        self._drop_callbacks[conn] = cb
        return conn

    @property
    def drops(self) -> Mapping[int, Mapping[str, int]]:
        """Live read-only drop counters: ``drops[input_index][reason] -> count``."""
        return self._matcher.drops

    @property
    def matcher(self) -> ApproximateTimeMatcher:
        """The underlying matcher (for diagnostics: ``queued``, ``reordered``...)."""
        return self._matcher

    def add(self, msg: Any, input_index: int) -> None:
        """Feed ``msg`` as input ``input_index`` (the input filters' callback)."""
        stamp = stamp_ns_of(msg)
        warn = False
        if stamp is None and self.allow_headerless:
            stamp = self._headerless_clock().now().nanoseconds
        with self._lock:
            if stamp is None:
                self._matcher.record_drop(input_index, msg, 'headerless')
                warn = not self._warned_headerless
                self._warned_headerless = True
            else:
                for matched in self._matcher.add(input_index, stamp, msg):
                    self._pending.append((True, matched))
        if warn:
            self._logger().warning(
                f'input {input_index}: dropping messages without header.stamp; pass '
                'allow_headerless=True to stamp them with the node clock (logged once)')
        self._dispatch()

    def reset(self) -> None:
        """Drop all queued messages (reason ``'reset'``), e.g. after a backward time jump."""
        with self._lock:
            self._matcher.reset()
        self._dispatch()

    # ------------------------------------------------------------------ internals

    def _queue_drop(self, input_index: int, msg: Any, reason: str) -> None:
        # Called by the matcher while self._lock is held: only enqueue.
        self._pending.append((False, (input_index, msg, reason)))

    def _dispatch(self) -> None:
        with self._lock:
            if self._dispatching:
                return  # the dispatching thread (maybe this one, re-entered) will deliver it
            self._dispatching = True
        try:
            while True:
                with self._lock:
                    if not self._pending:
                        self._dispatching = False
                        return
                    is_set, payload = self._pending.popleft()
                if is_set:
                    self.signalMessage(*payload)
                else:
                    for cb in list(self._drop_callbacks.values()):
                        cb(*payload)
        except BaseException:
            with self._lock:
                self._dispatching = False
            raise

    def _headerless_clock(self) -> Clock:
        if self._clock is None:
            for f in self._fs:
                node = getattr(f, 'node', None)
                if node is not None and hasattr(node, 'get_clock'):
                    self._clock = node.get_clock()
                    break
            else:
                self._clock = ROSClock()
        return self._clock

    def _logger(self) -> Any:
        for f in self._fs:
            node = getattr(f, 'node', None)
            if node is not None and hasattr(node, 'get_logger'):
                return node.get_logger().get_child('approximate_time_synchronizer')
        return rclpy.logging.get_logger('message_filters_approx')


def _seconds(name: str, value: float) -> float:
    try:
        seconds = float(value)
    except (TypeError, ValueError):
        msg = f'{name} must be a number of seconds, got {value!r}'
        raise ValidationError(msg) from None
    if not math.isfinite(seconds) or seconds < 0.0:
        msg = f'{name} must be finite and >= 0 (s), got {value!r}'
        raise ValidationError(msg)
    return seconds
