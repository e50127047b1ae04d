#!/usr/bin/env python3
"""CPU seconds a node process spends before it does anything: the interpreter and its imports.

For each module, ``--repeat`` fresh interpreters of this venv run ``import MODULE``; reported
are the CPU seconds of the import alone (``time.process_time`` around it) and of the whole
process (user + system from its rusage, which includes the interpreter's start and the ROS
wheels' re-execution, docs/ros.md §1), the median over the repeats, and whether scipy.stats
was imported. The test suite starts dozens of node processes, so this is a floor of its cost.

Appended to ``bench/results/node_startup.jsonl`` with the commit and the load average.

Usage::

    nice -n 10 .venv/bin/python bench/node_startup.py --repeat 5
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

from suite_cpu import commit_of_tree

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / 'bench' / 'results' / 'node_startup.jsonl'
MODULES = ['wiener_mapping.ros.estimator_node', 'wiener_mapping_sim.sim_node',
           'wiener_mapping.ros.bag_replay', 'wiener_mapping.ros.bag_record',
           'wiener_mapping.tools.offline']
_CODE = ('import sys, time; t = time.process_time(); import {m}; '
         "print(time.process_time() - t, 'scipy.stats' in sys.modules)")


def measure(module: str) -> tuple[float, float, bool]:
    """(import CPU s, whole-process CPU s, scipy.stats imported) of one fresh interpreter."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    out = subprocess.run([sys.executable, '-c', _CODE.format(m=module)], capture_output=True,
                         text=True, check=True, cwd=ROOT).stdout.split()
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    process = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return float(out[0]), process, out[1] == 'True'


def main(argv: list[str] | None = None) -> int:
    """Measure every module of ``--modules`` and append one line per module."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--repeat', type=int, default=5)
    parser.add_argument('--modules', nargs='*', default=MODULES)
    parser.add_argument('--out', type=Path, default=RESULTS)
    args = parser.parse_args(argv)
    commit = commit_of_tree()
    for module in args.modules:
        load0 = os.getloadavg()
        runs = [measure(module) for _ in range(args.repeat)]
        record = {'module': module, 'commit': commit, 'repeat': args.repeat,
                  'import_cpu_s': round(statistics.median(r[0] for r in runs), 3),
                  'process_cpu_s': round(statistics.median(r[1] for r in runs), 3),
                  'scipy_stats': runs[0][2],
                  'bytecode_cache': not sys.dont_write_bytecode,
                  'loadavg_before': [round(v, 2) for v in load0],
                  'loadavg_after': [round(v, 2) for v in os.getloadavg()],
                  'date': time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())}
        print(json.dumps(record))
        with open(args.out, 'a', encoding='utf-8') as f:
            f.write(json.dumps(record) + '\n')
    return 0


if __name__ == '__main__':
    sys.exit(main())
