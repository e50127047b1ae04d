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
and the seconds each took to answer (median, max; overall and per status).

Usage: ``ROS_DOMAIN_ID=43 python bench/refine_latency.py [--rate 100] [--phase-seconds 30]
[--priority idle|low|normal]``
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from node_latency import Probe  # noqa: E402

PHASES = ('quiet', 'refining', 'concurrent')


def _status(success: bool, message: str) -> str:
    if success:
        return 'refined'
    for word in ('busy', 'superseded', 'cancelled'):
        if message.startswith(word) or word in message.split(':')[0]:
            return word
    return 'failed'


def run(rate: float, phase_seconds: float, concurrent: int,
        priority: str | None = None) -> dict[str, Any]:
    """One estimator, three phases (module docstring); the statistics per phase."""
    from rclpy.qos import QoSProfile
    from std_srvs.srv import Trigger

    calls: list[dict[str, Any]] = []
    pending: list[tuple[Any, dict[str, Any]]] = []
    per_phase = int(rate * phase_seconds)
    n = per_phase * len(PHASES)
    params = [] if priority is None else [f'refine_priority:={priority}']
    with Probe(rate, 'refine_latency_bench', params) as probe:
        # deep enough for a burst of concurrent calls (the default service QoS keeps 10 responses)
        client = probe.node.create_client(Trigger, '/estimator_node/refine',
                                          qos_profile=QoSProfile(depth=1000))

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

        def before(k: int) -> None:
            phase = PHASES[k // per_phase]
            collect()
            if phase == 'refining' and not pending:
                call(phase)
            elif phase == 'concurrent' and not pending:
                for _ in range(concurrent):
                    call(phase)

        probe.wait_ready(client.service_is_ready)
        sent_at = probe.send(n, before)
        probe.spin_until(lambda: len(probe.got) >= n and not pending, 120.0, collect)
    got = probe.got
    # pair k was sent in phase k // per_phase, and stamps increase with k
    sent = {s: (t, PHASES[k // per_phase]) for k, (s, t) in enumerate(sorted(sent_at.items()))}
    out: dict[str, Any] = {'rate': rate, 'phase_seconds': phase_seconds, 'priority': priority,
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
            'answer_s_by_status': {
                st: {'median': float(np.median(v)), 'max': float(max(v))}
                for st in sorted({c['status'] for c in mine})
                for v in [[c['seconds'] for c in mine if c['status'] == st]]},
            'refined_messages': [c['message'] for c in mine if c['status'] == 'refined'][-1:],
            'failures': [c['message'] for c in mine if c['status'] == 'failed'][:3],
        }
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--rate', type=float, default=100.0)
    parser.add_argument('--phase-seconds', type=float, default=30.0)
    parser.add_argument('--concurrent', type=int, default=20)
    parser.add_argument('--priority', choices=('idle', 'low', 'normal'), default=None,
                        help='refine_priority of the estimator (default: its default)')
    a = parser.parse_args()
    os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    print(f'machine: {platform.machine()}, {os.cpu_count()} cores, python '
          f'{platform.python_version()}, ROS_DOMAIN_ID={os.environ.get("ROS_DOMAIN_ID", "0")}, '
          f'load {os.getloadavg()[0]:.2f}')
    res = run(a.rate, a.phase_seconds, a.concurrent, a.priority)
    for phase in PHASES:
        s = res[phase]
        print(f'{phase:>10}: {s["received"]}/{s["sent"]} poses, latency p50 {s["p50_ms"]:.1f} ms, '
              f'p99 {s["p99_ms"]:.1f} ms, max {s["max_ms"]:.1f} ms, longest gap '
              f'{s["max_gap_s"]:.3f} s; calls {s["calls"]}, answered in median '
              f'{s["answer_s_median"]:.2f} s (max {s["answer_s_max"]:.2f} s); by status '
              + ', '.join(f'{k} {v["median"]:.3f}/{v["max"]:.3f} s'
                          for k, v in s['answer_s_by_status'].items()))
    print(json.dumps(res))
    print(f'load after: {os.getloadavg()[0]:.2f}')


if __name__ == '__main__':
    main()
