#!/usr/bin/env python3
"""Does ``estimator_node`` lose input on a loaded machine? The simulator at 10x, recorded.

One run:

1. ``--load N`` busy processes (default 2, one per core of the project machine: ``yes``
   writing to /dev/null), started and stopped by this script by PID, at nice 0 like the nodes;
2. ``estimator_node`` with ``config/estimator.yaml`` and ``bag_record`` of the inputs, the ground
   truth, the estimator's ``~/pose`` and ``/diagnostics``;
3. ``sim_node`` with ``config/sim.yaml`` at ``--speed`` (10x: velocity, sonar and ground truth
   at 100 Hz each) for ``--duration`` s of survey time (600), its reliable publishers keeping
   ``--sim-qos-depth`` samples (1000), started once both listen;
4. after the simulator ends, ``--settle`` s for the estimator to drain, then the recorder and the
   estimator are stopped with SIGINT (the bag is finalized);
5. offline: ``wiener-mapping map`` of the recorded bag with the same parameters file.

Reported (and appended to ``bench/results/node_load.jsonl``):

* input loss at the node: messages in the bag per input topic against the estimator's own
  ``received.<stream>`` of its last ``/diagnostics``, its ``dds_lost``, ``missing`` (stamp
  intervals), ``shed`` and ``velocity_gaps`` counters, and its ``backlog`` (must be 0: every
  received message processed);
* the estimate: the node's last ``~/pose`` against the pose of the same stamp in the offline
  mapping of the recorded bag (metres), and both against the ground truth;
* the machine: ``os.getloadavg()`` before and at the end, CPU count.

Usage::

    python bench/node_load.py                        # 600 s of survey at 10x, 2 busy loops
    python bench/node_load.py --duration 120 --load 0 --keep    # keep bag, mapping and logs
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from wiener_mapping.io.bags import deserialize, open_bag
from wiener_mapping.ros.demo import _Process, config_file
from wiener_mapping.tools.offline import run_map

RESULTS = Path(__file__).resolve().parent / 'results' / 'node_load.jsonl'
INPUTS = {'velocity': '/auv/velocity', 'depth': '/auv/sonar/depth'}
POSE = '/estimator_node/pose'
TRUTH = '/auv/ground_truth/pose'
DIAG = '/diagnostics'


def _stamp(msg: Any) -> int:
    return int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)


def _wait_log(proc: _Process, text: str, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while text not in proc.log_path.read_text(errors='replace'):
        if not proc.running() or time.monotonic() > deadline:
            msg = f'{proc.name} did not log {text!r}:\n{proc.tail()}'
            raise RuntimeError(msg)
        time.sleep(0.2)


def _poses(bag_path: Path, topic: str) -> dict[int, tuple[float, float]]:
    """``{header stamp (ns): (x, y)}`` of the pose messages on ``topic``."""
    out = {}
    with open_bag(bag_path) as bag:
        for m in bag.messages([topic]):
            msg = deserialize(m.raw, m.msgtype)
            p = msg.pose.pose.position if hasattr(msg.pose, 'pose') else msg.pose.position
            out[_stamp(msg)] = (float(p.x), float(p.y))
    return out


def _last_diagnostics(bag_path: Path) -> dict[str, str]:
    """Key/values of the estimator's statuses in the last ``/diagnostics`` message."""
    last = None
    with open_bag(bag_path) as bag:
        for m in bag.messages([DIAG]):
            last = deserialize(m.raw, m.msgtype)
    values: dict[str, str] = {}
    for status in last.status if last is not None else []:
        if 'estimator_node' in status.name:
            values.update({kv.key: kv.value for kv in status.values})
            values[f'level.{status.name.split(": ")[-1]}'] = str(int(status.level[0])
                                                                 if isinstance(status.level, bytes)
                                                                 else int(status.level))
    return values


def run(args: argparse.Namespace) -> dict[str, Any]:
    work = Path(tempfile.mkdtemp(prefix='node_load_'))
    bag = work / 'recorded'
    py = sys.executable
    env = dict(os.environ)
    load_before = os.getloadavg()
    loads = [subprocess.Popen(['yes'], stdout=subprocess.DEVNULL) for _ in range(args.load)]
    procs: list[_Process] = []
    try:
        est_cfg, sim_cfg = config_file('estimator.yaml'), config_file('sim.yaml')
        est = _Process('estimator_node', [py, '-m', 'wiener_mapping.ros.estimator_node',
                                          '--ros-args', '--params-file', str(est_cfg)], work, env)
        procs.append(est)
        rec = _Process('bag_record', [py, '-m', 'wiener_mapping.ros.bag_record', '--output',
                                      str(bag), '--topics', *INPUTS.values(), TRUTH, POSE, DIAG],
                       work, env)
        procs.append(rec)
        # the recorder must hold the estimator's pose before the survey starts
        _wait_log(rec, f'recording {POSE}', 120.0)
        _wait_log(rec, f'recording {DIAG}', 120.0)
        sim = _Process('sim_node', [py, '-m', 'wiener_mapping_sim.sim_node', '--ros-args',
                                    '--params-file', str(sim_cfg),
                                    '-p', f'duration_sec:={float(args.duration)}',
                                    '-p', f'speed_factor:={float(args.speed)}',
                                    '-p', f'qos_depth:={args.sim_qos_depth}',
                                    '-p', 'wait_for_subscribers:=2',
                                    '-p', 'wait_for_ground_truth_subscribers:=1'], work, env)
        procs.append(sim)
        t0 = time.monotonic()
        sim.proc.wait(timeout=args.duration / args.speed * 3 + 120)
        wall = time.monotonic() - t0
        time.sleep(args.settle)
        rec_code = rec.stop(30.0)
        est_code = est.stop(30.0)
        load_end = os.getloadavg()
    finally:
        for p in procs:
            if p.running():
                p.stop()
        for ld in loads:
            ld.kill()
            ld.wait()
    if rec_code != 0 or est_code != 0 or sim.proc.returncode != 0:
        msg = (f'exit codes: sim {sim.proc.returncode}, recorder {rec_code}, estimator {est_code}'
               f'\n{est.tail()}\n{rec.tail()}')
        raise RuntimeError(msg)

    with open_bag(bag) as b:
        in_bag = {s: b.topics[t].count for s, t in INPUTS.items()}
    diag = _last_diagnostics(bag)
    node = _poses(bag, POSE)
    t_map = time.monotonic()
    run_map(bag, work / 'offline', params_file=est_cfg, progress=False)
    offline_s = time.monotonic() - t_map
    offline = _poses(work / 'offline' / 'estimates', POSE)
    truth = _poses(bag, TRUTH)
    last = max(node)
    common = sorted(set(node) & set(offline))
    diffs = np.array([np.hypot(node[s][0] - offline[s][0], node[s][1] - offline[s][1])
                      for s in common])
    ts = np.array(sorted(truth))
    t_near = int(ts[np.argmin(np.abs(ts - last))])

    def err(p: tuple[float, float]) -> float:
        return float(np.hypot(p[0] - truth[t_near][0], p[1] - truth[t_near][1]))

    result = {
        'duration_s': args.duration, 'speed': args.speed, 'load_processes': args.load,
        'sim_qos_depth': args.sim_qos_depth,
        'sim_wall_s': round(wall, 1), 'cpus': os.cpu_count(),
        'loadavg_before': [round(x, 2) for x in load_before],
        'loadavg_end': [round(x, 2) for x in load_end],
        'in_bag': in_bag,
        'received': {s: int(diag.get(f'received.{s}', -1)) for s in INPUTS},
        'dds_lost': {s: int(diag.get(f'dds_lost.{s}', -1)) for s in INPUTS},
        'missing': {s: int(diag.get(f'missing.{s}', -1)) for s in INPUTS},
        'shed': int(diag.get('shed', -1)), 'velocity_gaps': int(diag.get('velocity_gaps', -1)),
        'backlog': int(diag.get('backlog', -1)), 'backlog_peak': int(diag.get('backlog_peak', -1)),
        'updates': int(diag.get('updates', -1)),
        'queue_latency_max_ms': float(diag.get('queue_latency_max_ms', 'nan')),
        'node_poses': len(node), 'offline_poses': len(offline), 'common_poses': len(common),
        'last_pose_diff_m': float(np.hypot(node[last][0] - offline[last][0],
                                           node[last][1] - offline[last][1]))
        if last in offline else None,
        'max_pose_diff_m': float(diffs.max()) if diffs.size else None,
        'node_final_error_m': err(node[last]),
        'offline_final_error_m': err(offline[last]) if last in offline else None,
        'offline_map_s': round(offline_s, 1),
    }
    if args.keep:
        result['work'] = str(work)
    else:
        shutil.rmtree(work, ignore_errors=True)
    return result


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--duration', type=float, default=600.0, help='survey time (s), default 600')
    p.add_argument('--speed', type=float, default=10.0, help='speed factor, default 10')
    p.add_argument('--load', type=int, default=2, help='busy processes, default 2')
    p.add_argument('--sim-qos-depth', type=int, default=1000,
                   help="history depth of the simulator's reliable publishers (default 1000; "
                        "its built-in default 50 is 0.5 s at 10x: docs/health.md §6)")
    p.add_argument('--settle', type=float, default=15.0,
                   help='wall seconds between the end of the survey and stopping the nodes')
    p.add_argument('--results', type=Path, default=RESULTS)
    p.add_argument('--keep', action='store_true',
                   help='keep the work folder (recorded bag, offline mapping, node logs)')
    args = p.parse_args(argv)
    result = run(args)
    print(json.dumps(result, indent=1))
    with args.results.open('a') as f:
        f.write(json.dumps(result) + '\n')
    ok = (all(result['received'][s] == result['in_bag'][s] for s in INPUTS)
          and result['shed'] == 0 and result['backlog'] == 0
          and all(v == 0 for v in result['dds_lost'].values())
          and result['last_pose_diff_m'] is not None and result['last_pose_diff_m'] <= 0.01)
    print('PASS' if ok else 'FAIL: input lost or estimate differs from the offline mapping')
    return 0 if ok else 1


if __name__ == '__main__':
    sys.exit(main())
