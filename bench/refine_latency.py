#!/usr/bin/env python3
"""Pose latency of estimator_node while ``~/refine`` runs, and repeated and concurrent calls.

The estimator runs as its own process, started as in ``bench/node_latency.py``; this process
publishes (TwistStamped, Range) pairs at ``--rate`` (100 Hz) for three phases in one run:

1. ``quiet``: no refinement (the baseline);
2. ``refining``: ``~/refine`` called again as soon as each call is answered, so a refinement
   of the growing window (everything since the start) runs almost all the time;
3. ``concurrent``: ``--concurrent`` (20) calls sent at once, then again each time all are
   answered.

Per phase: the pairs sent, the poses received, pose latency p50/p99/max (the DDS reception
time of ``~/pose`` minus the system time just before its Range was published, as in
``bench/node_latency.py``) and the longest gap between poses; for the calls: how many were
answered with which status (``refined`` = success, ``busy``, ``superseded``, other failures)
and the seconds each took to answer (median, max).

Usage: ``ROS_DOMAIN_ID=43 python bench/refine_latency.py [--rate 100] [--phase-seconds 30]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from node_latency import _start_estimator, _stop, make_pair  # noqa: E402

PHASES = ('quiet', 'refining', 'concurrent')


def _status(success: bool, message: str) -> str:
    if success:
        return 'refined'
    for word in ('busy', 'superseded', 'cancelled'):
        if message.startswith(word) or word in message.split(':')[0]:
            return word
    return 'failed'


def run(rate: float, phase_seconds: float, concurrent: int) -> dict[str, Any]:
    """One estimator, three phases (module docstring); the statistics per phase."""
    import rclpy
    from geometry_msgs.msg import PoseWithCovarianceStamped, TwistStamped
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Range
    from std_srvs.srv import Trigger

    log = tempfile.mktemp(prefix='estimator-', suffix='.log')
    proc = _start_estimator(rate, log)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = rclpy.create_node('refine_latency_bench', context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
    pub_v = node.create_publisher(TwistStamped, '/auv/velocity', qos)
    pub_d = node.create_publisher(Range, '/auv/sonar/depth', qos)
    # deep enough for a burst of concurrent calls (the default service QoS keeps 10 responses)
    client = node.create_client(Trigger, '/estimator_node/refine',
                                qos_profile=QoSProfile(depth=1000))
    sent: dict[int, tuple[int, str]] = {}
    got: dict[int, int] = {}
    calls: list[dict[str, Any]] = []
    pending: list[tuple[Any, dict[str, Any]]] = []

    def on_pose(msg: PoseWithCovarianceStamped, info: dict) -> None:
        got[msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec] = int(
            info['received_timestamp'])

    def call(phase: str) -> None:
        rec: dict[str, Any] = {'phase': phase, 't0': time.monotonic()}
        pending.append((client.call_async(Trigger.Request()), rec))

    def collect() -> None:
        for fut, rec in list(pending):
            if fut.done():
                pending.remove((fut, rec))
                res = fut.result()
                rec['seconds'] = time.monotonic() - rec['t0']
                rec['status'] = _status(res.success, res.message)
                rec['message'] = res.message[:200]
                calls.append(rec)

    node.create_subscription(PoseWithCovarianceStamped, '/estimator_node/pose', on_pose, qos)
    try:
        deadline = time.monotonic() + 30
        while (pub_v.get_subscription_count() < 1 or pub_d.get_subscription_count() < 1
               or node.count_publishers('/estimator_node/pose') < 1
               or not client.service_is_ready()):
            if time.monotonic() > deadline or proc.poll() is not None:
                raise RuntimeError('estimator_node did not come up:\n' + open(log).read()[-2000:])
            ex.spin_once(timeout_sec=0.05)
        time.sleep(0.5)
        per_phase = int(rate * phase_seconds)
        n = per_phase * len(PHASES)
        period_ns = round(1e9 / rate)
        t0 = time.perf_counter_ns()
        stamp0 = time.time_ns()
        rng = np.random.default_rng(0)
        for k in range(n):
            phase = PHASES[k // per_phase]
            due = t0 + k * period_ns
            while True:
                now = time.perf_counter_ns()
                if now >= due:
                    break
                ex.spin_once(timeout_sec=min(0.001, (due - now) / 1e9))
            collect()
            if phase == 'refining' and not pending:
                call(phase)
            elif phase == 'concurrent' and not pending:
                for _ in range(concurrent):
                    call(phase)
            stamp = stamp0 + k * period_ns
            tw, r = make_pair(stamp, rng)
            pub_v.publish(tw)
            sent[stamp] = (time.time_ns(), phase)
            pub_d.publish(r)
        end = time.monotonic() + 120.0
        while (len(got) < n or pending) and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.01)
            collect()
    finally:
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        _stop(proc)
    out: dict[str, Any] = {'rate': rate, 'phase_seconds': phase_seconds,
                           'concurrent': concurrent, 'unanswered': len(pending)}
    for phase in PHASES:
        stamps = sorted(s for s, (_, p) in sent.items() if p == phase)
        lat = np.array([got[s] - sent[s][0] for s in stamps if s in got], dtype=float) / 1e6
        rx = np.sort(np.array([got[s] for s in stamps if s in got], dtype=float)) / 1e9
        mine = [c for c in calls if c['phase'] == phase]
        secs = [c['seconds'] for c in mine]
        out[phase] = {
            'sent': len(stamps), 'received': int(lat.size),
            'p50_ms': float(np.percentile(lat, 50)) if lat.size else float('nan'),
            'p99_ms': float(np.percentile(lat, 99)) if lat.size else float('nan'),
            'max_ms': float(lat.max()) if lat.size else float('nan'),
            'max_gap_s': float(np.diff(rx).max()) if rx.size > 1 else float('nan'),
            'calls': dict(Counter(c['status'] for c in mine)),
            'answer_s_median': float(np.median(secs)) if secs else float('nan'),
            'answer_s_max': float(max(secs)) if secs else float('nan'),
            'refined_messages': [c['message'] for c in mine if c['status'] == 'refined'][-1:],
            'failures': [c['message'] for c in mine if c['status'] == 'failed'][:3],
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--rate', type=float, default=100.0)
    parser.add_argument('--phase-seconds', type=float, default=30.0)
    parser.add_argument('--concurrent', type=int, default=20)
    a = parser.parse_args()
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    print(f'machine: {platform.machine()}, {os.cpu_count()} cores, python '
          f'{platform.python_version()}, ROS_DOMAIN_ID={os.environ.get("ROS_DOMAIN_ID", "0")}, '
          f'load {os.getloadavg()[0]:.2f}')
    res = run(a.rate, a.phase_seconds, a.concurrent)
    for phase in PHASES:
        s = res[phase]
        print(f'{phase:>10}: {s["received"]}/{s["sent"]} poses, latency p50 {s["p50_ms"]:.1f} ms, '
              f'p99 {s["p99_ms"]:.1f} ms, max {s["max_ms"]:.1f} ms, longest gap '
              f'{s["max_gap_s"]:.3f} s; calls {s["calls"]}, answered in median '
              f'{s["answer_s_median"]:.2f} s (max {s["answer_s_max"]:.2f} s)')
    print(json.dumps(res))
    print(f'load after: {os.getloadavg()[0]:.2f}')


if __name__ == '__main__':
    main()
