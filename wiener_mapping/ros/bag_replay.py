"""``bag_replay``: play a rosbag2 bag back onto the ROS graph, like ``ros2 bag play``.

Usage::

    bag_replay bags/run1
    bag_replay bags/run1 --rate 2.0 --topics /auv/velocity /auv/altimeter --clock
    bag_replay bags/run1.mcap --loop --start-offset 10 --delay 1 --wait-for-subscribers 0

Behaviour:

* Messages go out as the raw CDR bytes stored in the bag (no deserialization), each topic with
  the QoS its publishers offered while recording (reliable and volatile where the recorded
  offers disagree or are missing; depth as recorded, else 100).
* Timing follows the log times (for recorded bags: receive times) divided by ``--rate``, each
  message scheduled at an absolute monotonic wall time computed from the playback start, so
  errors do not accumulate.
* ``--clock [HZ]`` publishes ``rosgraph_msgs/Clock`` (default 40 Hz) with the bag time of the
  playback; a ``/clock`` recorded in the bag is then not played. Nodes replaying with
  ``use_sim_time:=true`` need it.
* ``--loop`` restarts at the end: bag time (and /clock) jumps back, which consumers must detect
  and handle (reset filters and synchronizer queues).
* Before starting, the player waits up to ``--wait-for-subscribers`` seconds (default 5) until
  every played topic has a matched subscriber, then starts anyway and logs what is unmatched.
* Exits 0 after the last message (after reliable subscribers acknowledged it), or on
  SIGINT/SIGTERM; a bad bag gives a one-line error and exit status 1.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from rclpy.duration import Duration
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.utilities import remove_ros_args
from rosbags.interfaces import Qos, QosDurability, QosHistory, QosReliability

from wiener_mapping.io.bags import NS_PER_S, Bag, BagError, open_bag
from wiener_mapping.ros.bag_record import message_class
from wiener_mapping.ros.runner import NodeRunner, run_node

#: Publisher depth when the bag has no usable recorded depth.
DEFAULT_DEPTH = 100

#: Default wait (s) for subscribers before playback starts.
DEFAULT_WAIT_FOR_SUBSCRIBERS_S = 5.0

#: Longest wait (s) for reliable subscribers to acknowledge the last messages at the end.
ACK_TIMEOUT_S = 3.0

CLOCK_TOPIC = '/clock'

#: Lateness samples kept per pass for the end-of-playback timing summary.
_MAX_LATENESS_SAMPLES = 200_000


def qos_from_bag(offered: Sequence[Qos], default_depth: int = DEFAULT_DEPTH) -> QoSProfile:
    """The publisher QoS for a topic recorded with the ``offered`` profiles.

    A policy is taken from the recording when every recorded offer agrees on it; otherwise
    (or with nothing recorded) the default is reliable, volatile, keep-last ``default_depth``.
    The depth is the largest recorded one, or ``default_depth`` when none is known (discovery
    reports remote depths as 0).
    """
    rel = {q.reliability for q in offered}
    dur = {q.durability for q in offered}
    hist = {q.history for q in offered}
    reliability = (ReliabilityPolicy.BEST_EFFORT if rel == {QosReliability.BEST_EFFORT}
                   else ReliabilityPolicy.RELIABLE)
    durability = (DurabilityPolicy.TRANSIENT_LOCAL if dur == {QosDurability.TRANSIENT_LOCAL}
                  else DurabilityPolicy.VOLATILE)
    depth = max((q.depth for q in offered), default=0) or default_depth
    history = HistoryPolicy.KEEP_ALL if hist == {QosHistory.KEEP_ALL} else HistoryPolicy.KEEP_LAST
    return QoSProfile(history=history, depth=depth, reliability=reliability,
                      durability=durability)


def _describe(q: QoSProfile) -> str:
    rel = 'reliable' if q.reliability == ReliabilityPolicy.RELIABLE else 'best_effort'
    dur = 'transient_local' if q.durability == DurabilityPolicy.TRANSIENT_LOCAL else 'volatile'
    return f'{rel}, {dur}, depth {q.depth}'


class BagPlayer:
    """Publishes a bag's messages on ``node`` in (scaled) real time.

    Args:
        node: the node that owns the publishers.
        bag: an open bag.
        topics: topics to play (all must be in the bag); None plays every topic.
        rate: playback speed factor (> 0): 2.0 plays twice as fast.
        start_offset_ns: start this far into the bag (ns, >= 0).
        clock_hz: publish /clock at this rate (Hz); None for no clock.
        stop: set to end playback early.
    """

    def __init__(self, node: Node, bag: Bag, topics: Sequence[str] | None, rate: float,
                 start_offset_ns: int, clock_hz: float | None, stop: threading.Event) -> None:
        if not rate > 0 or not math.isfinite(rate):
            msg = f'rate must be a finite number > 0, got {rate}'
            raise ValueError(msg)
        self.node = node
        self.bag = bag
        self.rate = rate
        self.start_offset_ns = start_offset_ns
        self.stop = stop
        log = node.get_logger()
        names = list(bag.topics) if topics is None else list(dict.fromkeys(topics))
        bag.require(names)
        if clock_hz is not None and CLOCK_TOPIC in names:
            names.remove(CLOCK_TOPIC)
            log.info('--clock: the /clock recorded in the bag is not played')
        self.publishers: dict[str, Any] = {}
        for name in names:
            info = bag.topics[name]
            cls = message_class(info.msgtype)
            if cls is None:
                log.warning(f'not playing {name}: message type {info.msgtype} is not installed')
                continue
            qos = qos_from_bag(info.offered_qos)
            self.publishers[name] = node.create_publisher(cls, name, qos)
            log.info(f'playing {name} [{info.msgtype}] ({_describe(qos)}, {info.count} msgs)')
        if not self.publishers:
            msg = f'bag {bag.path}: none of the selected topics can be played'
            raise BagError(msg)
        self.clock_pub = None
        self.clock_period_ns = 0
        if clock_hz is not None:
            from rosgraph_msgs.msg import Clock

            self._clock_cls = Clock
            self.clock_pub = node.create_publisher(
                Clock, CLOCK_TOPIC, QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE))
            self.clock_period_ns = round(NS_PER_S / clock_hz)
        self.published = 0
        self.lateness_ns: list[int] = []


    def _wait_until(self, target_ns: int) -> bool:
        """Sleep until monotonic time ``target_ns``; False if stopped meanwhile."""
        while True:
            dt = target_ns - time.monotonic_ns()
            if dt <= 0:
                return True
            # Event.wait returns at once on a stop signal; 0.1 s slices bound the reaction time
            if self.stop.wait(min(dt / NS_PER_S, 0.1)):
                return False

    def _publish_clock(self, bag_ns: int) -> None:
        msg = self._clock_cls()
        msg.clock.sec, msg.clock.nanosec = divmod(bag_ns, NS_PER_S)
        assert self.clock_pub is not None
        self.clock_pub.publish(msg)

    def wait_for_subscribers(self, timeout_s: float) -> list[str]:
        """Wait until every played topic and /clock has a matched subscriber (<= ``timeout_s`` s).

        The count is of DDS-matched subscriptions (``get_subscription_count``), so a reliable
        subscriber counted here receives the first message.

        Returns:
            The topics still without a subscriber.
        """
        log = self.node.get_logger()
        pubs = dict(self.publishers)
        if self.clock_pub is not None:
            pubs[CLOCK_TOPIC] = self.clock_pub
        unmatched = [t for t, p in pubs.items() if p.get_subscription_count() == 0]
        if not unmatched:
            log.info('all topics matched at once')
            return unmatched
        if timeout_s <= 0:
            log.warning('starting without subscribers on: ' + ' '.join(unmatched))
            return unmatched
        log.info(f'waiting up to {timeout_s:g} s for subscribers on {len(unmatched)} topic(s) '
                 '(--wait-for-subscribers)')
        t0 = time.monotonic()
        while unmatched and time.monotonic() - t0 < timeout_s:
            if self.stop.wait(0.01):
                break
            unmatched = [t for t in unmatched if pubs[t].get_subscription_count() == 0]
        if self.stop.is_set():
            return unmatched
        if unmatched:
            log.warning(f'starting after {time.monotonic() - t0:.1f} s without subscribers on: '
                        + ' '.join(unmatched))
        else:
            log.info(f'all topics matched after {time.monotonic() - t0:.2f} s')
        return unmatched


    def play_once(self) -> bool:
        """Play from the start offset to the end once; False if stopped early."""
        bag_t0 = self.bag.start_ns + self.start_offset_ns
        period = self.clock_period_ns
        rate = self.rate
        wall0 = time.monotonic_ns()
        next_clock = wall0
        lateness = self.lateness_ns
        pubs = self.publishers
        for m in self.bag.messages(list(pubs), start_offset_ns=self.start_offset_ns):
            target = wall0 + round((m.timestamp_ns - bag_t0) / rate)
            while period and next_clock <= target:
                if not self._wait_until(next_clock):
                    return False
                self._publish_clock(bag_t0 + round((next_clock - wall0) * rate))
                next_clock += period
            if not self._wait_until(target):
                return False
            pubs[m.topic].publish(m.raw)
            if len(lateness) < _MAX_LATENESS_SAMPLES:
                lateness.append(time.monotonic_ns() - target)
            self.published += 1
        return True

    def wait_for_acks(self, timeout_s: float = ACK_TIMEOUT_S) -> bool:
        """Wait (bounded) until reliable subscribers acknowledged everything published."""
        deadline = time.monotonic() + timeout_s
        ok = True
        for pub in [*self.publishers.values(), self.clock_pub]:
            if pub is None:
                continue
            left = max(0.0, deadline - time.monotonic())
            ok = pub.wait_for_all_acked(Duration(nanoseconds=int(left * NS_PER_S))) and ok
        return ok

    def timing_summary(self) -> str:
        """Median / p95 / max of publish time minus scheduled time (ms)."""
        if not self.lateness_ns:
            return 'no messages published'
        ms = sorted(x / 1e6 for x in self.lateness_ns)
        p95 = ms[min(len(ms) - 1, int(0.95 * len(ms)))]
        return (f'publish lateness median {statistics.median(ms):.3f} ms, p95 {p95:.3f} ms, '
                f'max {ms[-1]:.3f} ms')


def _positive(text: str) -> float:
    value = float(text)
    if not (value > 0 and math.isfinite(value)):
        msg = f'must be a number > 0, got {text}'
        raise argparse.ArgumentTypeError(msg)
    return value


def _non_negative(text: str) -> float:
    value = float(text)
    if not (value >= 0 and math.isfinite(value)):
        msg = f'must be a number >= 0, got {text}'
        raise argparse.ArgumentTypeError(msg)
    return value


def build_parser() -> argparse.ArgumentParser:
    """The ``bag_replay`` argument parser (ROS arguments are removed before parsing)."""
    p = argparse.ArgumentParser(
        prog='bag_replay',
        description='Play a rosbag2 bag (folder or .mcap) back onto the ROS 2 graph.',
        epilog='Arguments after --ros-args go to rclpy (remaps, log level).')
    p.add_argument('bag', type=Path, help='rosbag2 folder (metadata.yaml + .mcap) or .mcap file')
    p.add_argument('-r', '--rate', type=_positive, default=1.0,
                   help='playback speed factor (> 0, default 1.0)')
    p.add_argument('-l', '--loop', action='store_true', help='restart at the end (until stopped)')
    p.add_argument('--start-offset', type=_non_negative, default=0.0, metavar='S',
                   help='start S seconds (of bag time) after the first message')
    p.add_argument('--topics', nargs='+', metavar='T', default=None,
                   help='play only these topics (default: all)')
    p.add_argument('--clock', type=_positive, nargs='?', const=40.0, default=None, metavar='HZ',
                   help='publish /clock with the bag time at HZ (default 40 Hz when given)')
    p.add_argument('-d', '--delay', type=_non_negative, default=0.0, metavar='S',
                   help='wait S seconds (wall time) before playing')
    p.add_argument('--wait-for-subscribers', type=_non_negative,
                   default=DEFAULT_WAIT_FOR_SUBSCRIBERS_S, metavar='S',
                   help='wait up to S seconds until every topic has a subscriber '
                        f'(default {DEFAULT_WAIT_FOR_SUBSCRIBERS_S:g}; 0: do not wait)')
    return p


def _error(text: str) -> int:
    print(f'bag_replay: error: {text}', file=sys.stderr)
    return 1


def main(argv: Sequence[str] | None = None) -> int:
    """Play the bag; returns the exit status (0 done or stopped, 1 bad bag, 2 bad usage)."""
    argv = list(sys.argv if argv is None else argv)
    args = build_parser().parse_args(remove_ros_args(argv)[1:])
    offset_ns = round(args.start_offset * NS_PER_S)
    topics = None if args.topics is None else [t if t.startswith('/') else '/' + t
                                               for t in args.topics]
    try:
        bag = open_bag(args.bag, require=topics)
    except BagError as exc:
        return _error(str(exc))
    if offset_ns > bag.duration_ns:
        bag.close()
        return _error(f'--start-offset {args.start_offset:g} s is beyond the end of bag '
                      f'{args.bag} (duration {bag.duration_ns / NS_PER_S:.3f} s)')

    def body(run: NodeRunner) -> int:
        node = run.own(Node('bag_replay'))
        log = node.get_logger()
        try:
            player = BagPlayer(node, bag, topics, args.rate, offset_ns, args.clock, run.stop)
            player.wait_for_subscribers(args.wait_for_subscribers)
            if args.delay > 0 and not run.stop.is_set():
                log.info(f'--delay: starting in {args.delay:g} s')
                run.stop.wait(args.delay)
            t0 = time.monotonic()
            passes = 0
            while not run.stop.is_set():
                done = player.play_once()
                passes += done
                if not (done and args.loop):
                    break
                log.info(f'loop {passes} done: restarting (bag time jumps back)')
            elapsed = time.monotonic() - t0
            if not run.stop.is_set() and not player.wait_for_acks():
                log.warning('some subscribers did not acknowledge the last messages in time')
            what = 'stopped' if run.stop.is_set() else 'done'
            log.info(f'{what}: {player.published} messages in {elapsed:.2f} s '
                     f'(rate {args.rate:g}); {player.timing_summary()}')
        except BagError as exc:
            return _error(str(exc))
        return 0

    try:
        return run_node('bag_replay', body, argv)
    finally:
        bag.close()


if __name__ == '__main__':
    sys.exit(main())
