#!/usr/bin/env python3
"""End-to-end benchmark of estimator_node over real DDS on loopback.

* latency: a bench node publishes (TwistStamped, Range) pairs at a fixed rate; the latency of a
  pair is the DDS reception time of the node's ``~/pose`` for that stamp in the bench process
  (``received_timestamp``, system clock, so the bench's own callback queue does not count)
  minus the system time just before its Range was published (p50, p99, max);
* throughput: pairs are sent as fast as the rate allows for a few seconds; a rate is sustained
  when every pair produced a pose.

The estimator runs as its own process (``python -m wiener_mapping.ros.estimator_node``) with the
matcher's minimum periods set to half the pair period, so a complete pair is released at once.

Usage: ``python bench/node_latency.py [--latency-rates 10 100] [--throughput-rates 500 1000 2000]``
"""

from __future__ import annotations

import argparse
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from typing import Any, Sequence

import numpy as np


def _start_estimator(rate: float, log: str, params: Sequence[str] = ()) -> subprocess.Popen:
    half = 0.5 / rate
    argv = [sys.executable, '-m', 'wiener_mapping.ros.estimator_node', '--ros-args',
            '-p', f'velocity_min_period:={half}', '-p', f'depth_min_period:={half}',
            '-p', 'sync_slop:=0.001', '-p', 'qos_depth:=1000', '-p', 'innovation_gate:=0.0',
            '-p', 'path_rate_hz:=0.2', '-p', 'map_rate_hz:=0.01', '-p', 'diagnostics_rate_hz:=0.2']
    for p in params:
        argv += ['-p', p]
    return subprocess.Popen(argv, stdout=open(log, 'wb'), stderr=subprocess.STDOUT)


def make_pair(stamp: int, rng: np.random.Generator) -> tuple[Any, Any]:
    """The (TwistStamped, Range) pair stamped ``stamp`` (ns): 1 m/s along x over a 40 m flat
    seabed, depth noise 0.1 m."""
    from geometry_msgs.msg import TwistStamped
    from sensor_msgs.msg import Range
    tw = TwistStamped()
    tw.header.stamp.sec, tw.header.stamp.nanosec = divmod(stamp, 1_000_000_000)
    tw.header.frame_id = 'map'
    tw.twist.linear.x = 1.0
    r = Range()
    r.header.stamp = tw.header.stamp
    r.header.frame_id = 'sonar'
    r.min_range, r.max_range, r.variance = 0.5, 200.0, 0.01
    r.range = float(40.0 + rng.normal() * 0.1)
    return tw, r


def _stop(proc: subprocess.Popen) -> None:
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGKILL):
        if proc.poll() is not None:
            return
        proc.send_signal(sig)
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            pass


class Probe:
    """The bench side over DDS: an estimator process, a node publishing (TwistStamped, Range)
    pairs to it and recording the DDS reception time (ns) of its ``~/pose`` per stamp in
    :attr:`got` (``received_timestamp``, so this process's callback queue does not count).

    ``params``: further ``name:=value`` parameters of the estimator.
    Use as a context manager; :meth:`close` stops the node and the estimator.
    """

    def __init__(self, rate: float, name: str, params: Sequence[str] = ()) -> None:
        import rclpy
        from geometry_msgs.msg import PoseWithCovarianceStamped, TwistStamped
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import Range

        self.rate = rate
        self.log = tempfile.mktemp(prefix='estimator-', suffix='.log')
        self.proc = _start_estimator(rate, self.log, params)
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node(name, context=self.ctx)
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
        self.pub_v = self.node.create_publisher(TwistStamped, '/auv/velocity', qos)
        self.pub_d = self.node.create_publisher(Range, '/auv/sonar/depth', qos)
        self.got: dict[int, int] = {}

        def on_pose(msg: PoseWithCovarianceStamped, info: dict) -> None:
            self.got[msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec] = int(
                info['received_timestamp'])

        self.node.create_subscription(PoseWithCovarianceStamped, '/estimator_node/pose',
                                      on_pose, qos)

    def __enter__(self) -> Probe:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def wait_ready(self, ready: Callable[[], bool] = lambda: True, timeout: float = 30.0) -> None:
        """Spin until the estimator subscribes, publishes ``~/pose`` and ``ready()`` holds."""
        deadline = time.monotonic() + timeout
        while (self.pub_v.get_subscription_count() < 1 or self.pub_d.get_subscription_count() < 1
               or self.node.count_publishers('/estimator_node/pose') < 1 or not ready()):
            if time.monotonic() > deadline or self.proc.poll() is not None:
                raise RuntimeError('estimator_node did not come up:\n'
                                   + open(self.log).read()[-2000:])
            self.ex.spin_once(timeout_sec=0.05)
        time.sleep(0.5)

    def send(self, n: int, before: Callable[[int], None] = lambda k: None) -> dict[int, int]:
        """Publish ``n`` pairs at :attr:`rate`, spinning between them, calling ``before(k)``
        ahead of pair ``k``; returns the system time (ns) just before each Range, by stamp."""
        period_ns = round(1e9 / self.rate)
        t0 = time.perf_counter_ns()
        stamp0 = time.time_ns()
        rng = np.random.default_rng(0)
        sent: dict[int, int] = {}
        for k in range(n):
            due = t0 + k * period_ns
            while True:
                now = time.perf_counter_ns()
                if now >= due:
                    break
                self.ex.spin_once(timeout_sec=min(0.001, (due - now) / 1e9))
            before(k)
            stamp = stamp0 + k * period_ns
            tw, r = make_pair(stamp, rng)
            self.pub_v.publish(tw)
            sent[stamp] = time.time_ns()
            self.pub_d.publish(r)
        return sent

    def spin_until(self, done: Callable[[], bool], seconds: float,
                   each: Callable[[], None] = lambda: None) -> None:
        """Spin until ``done()`` or for at most ``seconds``, calling ``each()`` per round."""
        end = time.monotonic() + seconds
        while not done() and time.monotonic() < end:
            self.ex.spin_once(timeout_sec=0.01)
            each()

    def close(self) -> None:
        import rclpy
        self.ex.shutdown()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)
        _stop(self.proc)


def run(rate: float, seconds: float) -> dict[str, float]:
    """Send ``rate`` pairs/s for ``seconds``; return latency statistics and the loss."""
    n = int(rate * seconds)
    with Probe(rate, 'latency_bench') as probe:
        probe.wait_ready()
        sent = probe.send(n)
        probe.spin_until(lambda: len(probe.got) >= n, 5.0)
    got = probe.got
    lat = np.array([got[s] - sent[s] for s in sent if s in got], dtype=float) / 1e6
    return {'rate': rate, 'sent': len(sent), 'received': len(lat),
            'p50': float(np.percentile(lat, 50)) if lat.size else float('nan'),
            'p99': float(np.percentile(lat, 99)) if lat.size else float('nan'),
            'max': float(lat.max()) if lat.size else float('nan')}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--latency-rates', type=float, nargs='+', default=[10.0, 100.0])
    parser.add_argument('--latency-seconds', type=float, default=20.0)
    parser.add_argument('--throughput-rates', type=float, nargs='+', default=[500.0, 1000.0, 1500.0, 2000.0])
    parser.add_argument('--throughput-seconds', type=float, default=5.0)
    a = parser.parse_args()
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    print(f'machine: {platform.machine()}, {os.cpu_count()} cores, python {platform.python_version()}, '
          f'ROS_DOMAIN_ID={os.environ.get("ROS_DOMAIN_ID", "0")}')
    for r in a.latency_rates:
        s = run(r, a.latency_seconds)
        print(f'latency at {r:6.0f} pairs/s: p50 {s["p50"]:.2f} ms, p99 {s["p99"]:.2f} ms, '
              f'max {s["max"]:.2f} ms ({s["received"]}/{s["sent"]} poses)')
    for r in a.throughput_rates:
        s = run(r, a.throughput_seconds)
        ok = 'sustained' if s['received'] == s['sent'] else 'LOSS'
        print(f'throughput at {r:6.0f} pairs/s: {s["received"]}/{s["sent"]} poses ({ok}), '
              f'p50 latency {s["p50"]:.2f} ms, p99 {s["p99"]:.2f} ms')


if __name__ == '__main__':
    main()
