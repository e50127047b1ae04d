"""``bag_record``: record ROS 2 topics into a rosbag2 bag (v8, MCAP), like ``ros2 bag record``.

Usage::

    bag_record --output bags/run1 --topics /auv/velocity /auv/altimeter
    bag_record --output bags/run1 --all --max-duration 60 --ros-args -r __ns:=/sim

Behaviour:

* Subscriptions take raw CDR bytes (``raw=True``): nothing is deserialized, the bytes go
  straight to the bag.
* A topic is subscribed once a publisher for it is seen (the graph is polled every 0.5 s, so
  topics that appear later are picked up; with ``--all`` every non-hidden topic is).
  The subscription adapts to the publishers' offered QoS, like rosbag2: reliable unless a
  publisher is best-effort, transient-local when every publisher is (latched topics such as
  ``/auv/ground_truth/theta``, whose last message is then received even if it was published
  before the recorder started). The offered profiles are stored in the bag.
* Log time = receive time: the DDS reception timestamp of each message on the system clock
  (ns), as rosbag2 does; the header stamp inside the message is left untouched.
* SIGINT/SIGTERM (or ``--max-duration``) stop the recording and finalize the bag (index,
  footer, ``metadata.yaml``), then the process exits with status 0.
* Crash safety: every message is written through to the disk (chunk closed, ``os.fsync``)
  within :data:`FLUSH_PERIOD_S` of its reception, so after a SIGKILL or a power loss
  ``wiener-mapping bag-recover`` gets back all but at most the last 0.5 s.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.utilities import remove_ros_args
from rosbags.interfaces import (
    Qos,
    QosDurability,
    QosHistory,
    QosLiveliness,
    QosReliability,
    QosTime,
)

from wiener_mapping.io.bags import BagError, BagWriter
from wiener_mapping.ros.runner import NodeRunner, run_node

#: Graph polling period (s) for new topics and publishers.
DISCOVERY_PERIOD_S = 0.5

#: Subscription queue depth: absorbs bursts while the recorder writes (keep-last).
SUBSCRIPTION_DEPTH = 1000

#: Pause (s) after a round that emptied a queue, so that the next round finds a batch queued:
#: an executor round costs far more than taking one more message, and without the pause a busy
#: topic keeps the recorder at one core whatever the rate. The reader caches
#: (``SUBSCRIPTION_DEPTH``) hold 5 ms of up to 200 000 msgs/s per topic.
BATCH_PERIOD_S = 0.005

#: At most this many queued messages are taken per callback before yielding to the executor,
#: so one busy topic cannot starve the others (or the graph polling).
DRAIN_MAX = 500

#: Longest time (s) a received message stays in memory before it is written through to the
#: disk (chunk closed, ``os.fsync``): a SIGKILL or a power loss costs at most this much of the
#: recording (docs/bags.md, "Crash safety"); at most two fsyncs per second.
FLUSH_PERIOD_S = 0.5

_NS_PER_S = 1_000_000_000


def message_class(msgtype: str) -> Any:
    """Import the Python message class of ``pkg/msg/Name`` (None if it is not installed)."""
    parts = msgtype.split('/')
    if len(parts) != 3:
        return None
    pkg, sub, name = parts
    try:
        return getattr(importlib.import_module(f'{pkg}.{sub}'), name)
    except (ImportError, AttributeError):
        return None


def _same_enum(cls: Any, policy: Any, unknown: Any) -> Any:
    # rclpy's policy enums and rosbags' Qos enums share rmw's numbering
    try:
        return cls(int(policy))
    except ValueError:
        return unknown


def _bag_time(duration: Any) -> QosTime:
    ns = int(duration.nanoseconds)
    return QosTime(ns // _NS_PER_S, ns % _NS_PER_S)


def qos_to_bag(profile: QoSProfile) -> Qos:
    """An rclpy QoS profile (e.g. a publisher's, from the graph) as a bag's offered QoS.

    Discovery does not carry history and depth of remote endpoints: rclpy reports them as
    UNKNOWN / 0, and they are stored that way (as rosbag2 does).
    """
    return Qos(_same_enum(QosHistory, profile.history, QosHistory.UNKNOWN), int(profile.depth),
               _same_enum(QosReliability, profile.reliability, QosReliability.UNKNOWN),
               _same_enum(QosDurability, profile.durability, QosDurability.UNKNOWN),
               _bag_time(profile.deadline), _bag_time(profile.lifespan),
               _same_enum(QosLiveliness, profile.liveliness, QosLiveliness.UNKNOWN),
               _bag_time(profile.liveliness_lease_duration),
               bool(profile.avoid_ros_namespace_conventions))


def subscription_qos(offered: Sequence[QoSProfile], depth: int = SUBSCRIPTION_DEPTH) -> QoSProfile:
    """The subscription QoS that receives from every publisher in ``offered``.

    Reliable only if every publisher is reliable (a reliable subscription never matches a
    best-effort publisher); transient-local only if every publisher is (a transient-local
    subscription never matches a volatile publisher). With no publishers known: reliable,
    volatile.
    """
    reliable = all(p.reliability == ReliabilityPolicy.RELIABLE for p in offered)
    latched = bool(offered) and all(p.durability == DurabilityPolicy.TRANSIENT_LOCAL
                                    for p in offered)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


def _describe(q: QoSProfile) -> str:
    rel = 'reliable' if q.reliability == ReliabilityPolicy.RELIABLE else 'best_effort'
    dur = 'transient_local' if q.durability == DurabilityPolicy.TRANSIENT_LOCAL else 'volatile'
    return f'{rel}, {dur}'


def _is_hidden(topic: str) -> bool:
    return any(part.startswith('_') for part in topic.split('/'))


class BagRecorder(Node):
    """Subscribes (raw) to the chosen topics and writes every message to a :class:`BagWriter`.

    Args:
        writer: an open bag writer; the recorder does not close it.
        topics: topic names to record (relative ones resolve against the node namespace), or
            None for every non-hidden topic.
        discovery_period_s: graph polling period (s).
    """

    def __init__(self, writer: BagWriter, topics: Sequence[str] | None,
                 discovery_period_s: float = DISCOVERY_PERIOD_S, **kwargs: Any) -> None:
        super().__init__('bag_record', **kwargs)
        self._writer = writer
        # relative names resolve against the node's namespace, and remaps apply (as in rosbag2)
        self._wanted = None if topics is None else [self.resolve_topic_name(t) for t in topics]
        self._subs: dict[str, Any] = {}
        self.counts: dict[str, int] = {}
        self._total = 0
        #: True when the last callback stopped at DRAIN_MAX with messages still queued.
        self.backlog = False
        self._warned: set[str] = set()
        self.create_timer(discovery_period_s, self.discover)
        self.discover()

    @property
    def total(self) -> int:
        """Messages recorded so far."""
        return self._total

    @property
    def subscribed(self) -> list[str]:
        """Topics subscribed so far."""
        return list(self._subs)

    @property
    def missing(self) -> list[str]:
        """Requested topics that have not been subscribed (no publisher seen yet)."""
        return [] if self._wanted is None else [t for t in self._wanted if t not in self._subs]

    def _warn_once(self, key: str, text: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self.get_logger().warning(text)

    def discover(self) -> None:
        """Subscribe to every wanted topic that now has a publisher."""
        for name, types in self.get_topic_names_and_types():
            if name in self._subs:
                continue
            if self._wanted is None:
                if _is_hidden(name):
                    continue
            elif name not in self._wanted:
                continue
            if len(types) != 1:
                self._warn_once(name, f'not recording {name}: it has several types {types}')
                continue
            infos = self.get_publishers_info_by_topic(name)
            if not infos:
                continue  # only subscribers so far: the offered QoS is not known yet
            self._subscribe(name, types[0], [i.qos_profile for i in infos],
                            infos[0].topic_type_hash)

    def _subscribe(self, topic: str, msgtype: str, offered: list[QoSProfile],
                   type_hash: Any) -> None:
        cls = message_class(msgtype)
        if cls is None:
            self._warn_once(topic, f'not recording {topic}: message type {msgtype} is not '
                                   'installed in this Python environment')
            return
        try:
            self._writer.add_topic(topic, msgtype, [qos_to_bag(q) for q in offered])
        except BagError:
            # Not a ROS 2 Jazzy type: store it without a schema (raw replay still works;
            # decoding needs the type).
            rihs = str(type_hash) if str(type_hash).startswith('RIHS01_') else 'RIHS01_' + '0' * 64
            try:
                self._writer.add_topic(topic, msgtype, [qos_to_bag(q) for q in offered],
                                       msgdef='', rihs01=rihs)
            except BagError as exc:
                self._warn_once(topic, f'not recording {topic}: {exc}')
                return
            self._warn_once(topic + '#schema', f'{msgtype} is not a ROS 2 Jazzy type: {topic} '
                                               'is recorded without a message definition')
        qos = subscription_qos(offered)
        self.counts[topic] = 0
        sub = self.create_subscription(cls, topic, self._callback(topic), qos, raw=True)
        self._subs[topic] = sub
        self.get_logger().info(f'recording {topic} [{msgtype}] ({_describe(qos)}, '
                               f'{len(offered)} publisher(s))')

    def drain(self) -> int:
        """Write every message already received but not yet taken; returns how many.

        Called before the bag is finalized: whatever a reliable publisher saw acknowledged
        is then in the bag.
        """
        total = 0
        for topic, sub in self._subs.items():
            with sub.handle:
                while (taken := sub.handle.take_message(sub.msg_type, True)) is not None:
                    self._writer.write_raw(topic, taken[1]['received_timestamp'] or time.time_ns(),
                                           taken[0])
                    self.counts[topic] += 1
                    total += 1
        self._total += total
        return total

    def _callback(self, topic: str) -> Callable[[bytes, dict[str, Any]], None]:
        write = self._writer.write_raw
        counts = self.counts

        def on_message(raw: bytes, info: dict[str, Any]) -> None:
            # The executor takes one message per wake-up; taking the rest of the queue here
            # costs a fraction of a full executor round per message (>= 10^4 msgs/s).
            write(topic, info['received_timestamp'] or time.time_ns(), raw)
            n = 1
            sub = self._subs.get(topic)
            if sub is not None:
                handle = sub.handle
                with handle:
                    while n < DRAIN_MAX:
                        taken = handle.take_message(sub.msg_type, True)
                        if taken is None:
                            break
                        write(topic, taken[1]['received_timestamp'] or time.time_ns(), taken[0])
                        n += 1
            counts[topic] += n
            self._total += n
            self.backlog = n >= DRAIN_MAX

        return on_message


def build_parser() -> argparse.ArgumentParser:
    """The ``bag_record`` argument parser (ROS arguments are removed before parsing)."""
    p = argparse.ArgumentParser(
        prog='bag_record',
        description='Record ROS 2 topics into a rosbag2 bag (metadata v8, MCAP storage).',
        epilog='Arguments after --ros-args go to rclpy (remaps, parameters, log level).')
    p.add_argument('-o', '--output', required=True, type=Path,
                   help='bag folder to create (must not exist)')
    p.add_argument('--topics', nargs='+', metavar='T', default=None, help='topics to record')
    p.add_argument('-a', '--all', action='store_true',
                   help='record every non-hidden topic, including ones that appear later')
    p.add_argument('--max-duration', type=float, metavar='S', default=None,
                   help='stop after S seconds of wall time')
    p.add_argument('--overwrite', action='store_true',
                   help='replace an existing bag folder at --output')
    return p


def _error(text: str) -> int:
    print(f'bag_record: error: {text}', file=sys.stderr)
    return 1


def main(argv: Sequence[str] | None = None) -> int:
    """Run the recorder until SIGINT/SIGTERM or ``--max-duration``; returns the exit status."""
    argv = list(sys.argv if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(remove_ros_args(argv)[1:])
    if not args.all and not args.topics:
        parser.error('choose what to record: --topics T [T ...] or --all')
    if args.all and args.topics:
        parser.error('--topics and --all are exclusive')
    if args.max_duration is not None and args.max_duration <= 0:
        parser.error(f'--max-duration must be > 0 s, got {args.max_duration}')

    try:
        writer = BagWriter(args.output, overwrite=args.overwrite,
                           flush_period_s=FLUSH_PERIOD_S).open()
    except BagError as exc:
        return _error(str(exc))

    def body(run: NodeRunner) -> int:
        node = run.own(BagRecorder(writer, None if args.all else args.topics))
        executor = run.executor(node)
        status = 0
        try:
            what = 'all topics' if args.all else ' '.join(args.topics)
            node.get_logger().info(f'recording {what} to {args.output}')
            deadline = (time.monotonic() + args.max_duration) if args.max_duration else None
            while run.ok():
                before = node.total
                executor.spin_once(timeout_sec=0.1)
                if node.total != before and not node.backlog:
                    run.stop.wait(BATCH_PERIOD_S)
                writer.maybe_flush()   # also when no message came: the last ones reach the disk
                if deadline is not None and time.monotonic() >= deadline:
                    node.get_logger().info(f'--max-duration {args.max_duration:g} s reached')
                    break
        except (BagError, OSError) as exc:
            status = _error(str(exc))
        finally:
            # whatever reached the reader caches was acknowledged to reliable publishers: it
            # goes into the bag before the bag is finalized
            if status == 0:
                try:
                    node.drain()
                except (BagError, OSError) as exc:
                    status = _error(str(exc))
            status = _finalize(writer, node, args.output) or status
        return status

    try:
        return run_node('bag_record', body, argv)
    finally:
        _finalize(writer, None, args.output)   # rclpy could not start: still a valid bag


def _finalize(writer: BagWriter, node: BagRecorder | None, output: Path) -> int:
    """Close the bag (idempotent) and report what it holds; 1 if it could not be finalized."""
    status = 0
    try:
        writer.close()
    except BagError as exc:
        status = _error(str(exc))
    if node is not None:
        total = sum(node.counts.values())
        node.get_logger().info(
            f'bag {output} finalized: {total} messages on {len(node.counts)} topic(s)')
        if node.missing:
            node.get_logger().warning('no publisher was seen for: ' + ' '.join(node.missing))
    return status


if __name__ == '__main__':
    sys.exit(main())
