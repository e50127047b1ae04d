#!/usr/bin/env python3
"""Wall and CPU seconds of CI: ``.ci/run`` in a fresh clone of the committed tree.

Clones ``HEAD`` of this repository into a temporary directory, runs ``bash .ci/run`` there and
records its wall seconds, the user and system CPU seconds of the whole process tree (the pip
install, both pytest runs, their workers and every node process they waited for), the wall
seconds and counts of each pytest run (from its last line), the exit status and the load
average before and after. ``--busy N`` runs N ``yes`` loops meanwhile (at this process's
priority), for the suite under contention. Appended to ``bench/results/ci_wall.jsonl``; the
run's output goes to ``--log``.

Usage::

    nice -n 10 .venv/bin/python bench/ci_wall.py --label xdist --log /tmp/ci.log
    nice -n 10 .venv/bin/python bench/ci_wall.py --label xdist-busy --busy 2 --log /tmp/ci.log
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

from suite_cpu import commit_of_tree

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / 'bench' / 'results' / 'ci_wall.jsonl'
# pytest's last line, e.g. "==== 1093 passed, 9 deselected in 682.31s (0:11:22) ====" (no '='
# with -q)
SUMMARY = re.compile(r'^=* ?(\d+ (?:passed|failed|errors?|skipped|deselected|xfailed|xpassed)'
                     r'.*) in ([0-9.]+)s(?: \([0-9:]+\))?(?: =+)?$')


def pytest_runs(text: str) -> list[dict[str, Any]]:
    """The counts and wall seconds of every pytest run in ``text``, in order."""
    runs = []
    for line in text.splitlines():
        m = SUMMARY.match(line.strip())
        if m:
            counts = dict((k, int(n)) for n, k in re.findall(r'(\d+) (\w+)', m.group(1)))
            runs.append({'counts': counts, 'wall_s': float(m.group(2))})
    return runs


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--label', required=True)
    p.add_argument('--busy', type=int, default=0, help='yes loops running meanwhile')
    p.add_argument('--log', type=Path, required=True)
    p.add_argument('--out', type=Path, default=OUT)
    a = p.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix='wm-ci-'))
    busy = [subprocess.Popen(['yes'], stdout=subprocess.DEVNULL) for _ in range(a.busy)]
    try:
        subprocess.run(['git', 'clone', '-q', str(ROOT), str(work / 'repo')], check=True)
        load0 = os.getloadavg()
        kids0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.monotonic()
        with a.log.open('w', encoding='utf-8') as log:
            rc = subprocess.run(['bash', '.ci/run'], cwd=work / 'repo', stdout=log,
                                stderr=subprocess.STDOUT).returncode
        wall = time.monotonic() - t0
        kids1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        load1 = os.getloadavg()
    finally:
        for proc in busy:
            proc.terminate()
            proc.wait()
        shutil.rmtree(work, ignore_errors=True)
    rec = {'label': a.label, 'commit': commit_of_tree(), 'busy': a.busy, 'rc': rc,
           'wall_s': round(wall, 1),
           'user_s': round(kids1.ru_utime - kids0.ru_utime, 1),
           'sys_s': round(kids1.ru_stime - kids0.ru_stime, 1),
           'pytest_runs': pytest_runs(a.log.read_text(encoding='utf-8', errors='replace')),
           'loadavg_before': [round(x, 2) for x in load0],
           'loadavg_after': [round(x, 2) for x in load1],
           'ros_domain_id': os.environ.get('ROS_DOMAIN_ID', ''),
           'date': time.strftime('%Y-%m-%dT%H:%M:%SZ', time.gmtime())}
    print(json.dumps(rec))
    with a.out.open('a', encoding='utf-8') as f:
        f.write(json.dumps(rec) + '\n')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
