#!/usr/bin/env python3
"""Benchmark of ``bag_record``: messages per second recorded without loss, and CPU per message.

The bench process publishes pre-serialized ``sensor_msgs/Range`` bytes on two topics at a paced
total rate (reliable, keep-last 1000), a ``bag_record`` subprocess records them; after the
publishers' data is acknowledged the recorder is stopped with SIGINT and the bag is counted.
Reported per rate: sent, recorded, loss, achieved publish rate, and the recorder's CPU load
(user + system time from /proc over the publishing window, in % of one core).

Usage: ``python bench/bag_record.py [--rates 5000 10000 20000] [--seconds 3]``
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
from pathlib import Path

import rclpy
from rclpy.duration import Duration
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from sensor_msgs.msg import Range

from wiener_mapping.io.bags import open_bag

TOPICS = ('/bench/a', '/bench/b')


def _cpu_seconds(pid: int) -> float:
    fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def run(rate: float, seconds: float, workdir: Path) -> dict[str, float]:
    """Publish ``rate`` msgs/s (total over both topics) for ``seconds``; return the figures."""
    out = workdir / f'bag_{int(rate)}'
    env = dict(os.environ)
    rec = subprocess.Popen([sys.executable, '-m', 'wiener_mapping.ros.bag_record', '--output',
                            str(out), '--topics', *TOPICS], env=env,
                           stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node('bench_pub', context=ctx)
    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                     reliability=ReliabilityPolicy.RELIABLE)
    pubs = [node.create_publisher(Range, t, qos) for t in TOPICS]
    raw = serialize_message(Range(range=12.5, min_range=0.1, max_range=100.0))
    try:
        deadline = time.monotonic() + 20.0
        while any(p.get_subscription_count() == 0 for p in pubs):
            if time.monotonic() > deadline or rec.poll() is not None:
                raise RuntimeError('recorder did not subscribe: ' + rec.stderr.read().decode())
            time.sleep(0.01)
        cpu0 = _cpu_seconds(rec.pid)
        wall0 = time.monotonic()
        n_total = int(rate * seconds)
        t0 = time.monotonic()
        sent = 0
        # absolute schedule in 1 ms slots: bursts of rate/1000 messages, no drift
        while sent < n_total:
            due = min(n_total, int((time.monotonic() - t0) * rate) + 1)
            while sent < due:
                pubs[sent % 2].publish(raw)
                sent += 1
            nxt = t0 + sent / rate
            delay = nxt - time.monotonic()
            if delay > 0:
                time.sleep(delay)
        t_pub = time.monotonic() - t0
        cpu = _cpu_seconds(rec.pid) - cpu0
        cpu_wall = time.monotonic() - wall0
        for p in pubs:
            p.wait_for_all_acked(Duration(seconds=10))
        # acknowledged samples sit in the recorder's reader cache until taken; SIGINT drains
        # them anyway, the pause only keeps the stop out of the measured window
        time.sleep(0.5)
        rec.send_signal(signal.SIGINT)
        rc = rec.wait(timeout=20)
        if rc != 0:
            raise RuntimeError(f'recorder exited with {rc}: {rec.stderr.read().decode()}')
    finally:
        if rec.poll() is None:
            rec.kill()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    with open_bag(out, allow_empty=True) as bag:
        recorded = bag.message_count
    return {'rate': rate, 'sent': sent, 'recorded': recorded, 'loss': 1 - recorded / sent,
            'achieved': sent / t_pub, 'cpu_percent': 100.0 * cpu / cpu_wall}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--rates', type=float, nargs='+', default=[5000.0, 10000.0, 20000.0],
                        help='total publish rates (msgs/s)')
    parser.add_argument('--seconds', type=float, default=3.0, help='publish time per rate (s)')
    args = parser.parse_args()
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    os.environ.setdefault('ROS_DOMAIN_ID', str(5 + os.getpid() % 90))
    print(f'# {platform.python_version()} {platform.machine()} cpus={os.cpu_count()} '
          f'load={os.getloadavg()[0]:.2f}')
    print(f'{"rate":>8} {"sent":>8} {"recorded":>9} {"loss":>7} {"achieved/s":>11} '
          f'{"recorder CPU":>13}')
    with tempfile.TemporaryDirectory(prefix='wm-bench-') as tmp:
        for rate in args.rates:
            r = run(rate, args.seconds, Path(tmp))
            print(f'{r["rate"]:8.0f} {r["sent"]:8d} {r["recorded"]:9d} {r["loss"]:7.2%} '
                  f'{r["achieved"]:11.0f} {r["cpu_percent"]:12.0f}%', flush=True)


if __name__ == '__main__':
    main()
