#!/usr/bin/env python3
"""Where the test suite's CPU time goes: user + system seconds per test, per file and in all.

``run`` starts pytest in a child process with this module as a plugin (``-p suite_cpu``). For
every test the plugin records the CPU seconds of the pytest process (all its threads, e.g. a
probe node's DDS threads) and of the child processes it waited for (nodes, ``subprocess.run``,
and their own waited-for children such as the refine worker), over the test's setup, call and
teardown, so a module fixture's start-up and shutdown are charged to the tests around it. Wall
seconds are recorded beside them but are not comparable on a shared machine; CPU seconds are.

One line per test, then one summary line per pytest run (its CPU from the parent's rusage of
the whole child, which includes collection), are appended to ``--out`` (JSON lines), with the
commit and the load average before and after.

Usage::

    nice -n 10 .venv/bin/python bench/suite_cpu.py run --out bench/results/suite_cpu.jsonl \\
        --label before                       # the default run, then `-m slow`
    .venv/bin/python bench/suite_cpu.py run --label x --out r.jsonl -- test/ros/test_help.py
    .venv/bin/python bench/suite_cpu.py summary bench/results/suite_cpu.jsonl --by file
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from collections import defaultdict
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
_OUT_ENV = 'SUITE_CPU_OUT'
_LABEL_ENV = 'SUITE_CPU_LABEL'


def _cpu() -> tuple[float, float]:
    """(own, children) user + system CPU seconds so far."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime, kids.ru_utime + kids.ru_stime


def _append(path: str, record: dict[str, Any]) -> None:
    with open(path, 'a', encoding='utf-8') as f:
        f.write(json.dumps(record) + '\n')


# ------------------------------------------------------------------------------ plugin hooks


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None) -> Iterator[None]:
    """Charge each test the CPU spent in its setup, call and teardown."""
    out = os.environ.get(_OUT_ENV)
    if not out:
        yield
        return
    own0, kids0 = _cpu()
    wall0 = time.monotonic()
    yield
    own1, kids1 = _cpu()
    _append(out, {'kind': 'test', 'label': os.environ.get(_LABEL_ENV, ''),
                  'nodeid': item.nodeid, 'file': item.nodeid.split('::')[0],
                  'cpu_s': round(own1 - own0 + kids1 - kids0, 3),
                  'own_cpu_s': round(own1 - own0, 3), 'children_cpu_s': round(kids1 - kids0, 3),
                  'wall_s': round(time.monotonic() - wall0, 3)})


# ------------------------------------------------------------------------------ commands


def commit_of_tree() -> str:
    """The short commit of this tree, with '+changes' if tracked files differ from it."""
    res = subprocess.run(['git', 'rev-parse', '--short', 'HEAD'], cwd=ROOT, capture_output=True,
                         text=True, check=False)
    dirty = subprocess.run(['git', 'status', '--porcelain', '--untracked-files=no'], cwd=ROOT,
                           capture_output=True, text=True, check=False).stdout.strip()
    return res.stdout.strip() + ('+changes' if dirty else '')


def run(out: Path, label: str, pytest_args: list[str]) -> int:
    """Run the default suite and ``-m slow`` (or ``pytest_args`` once), recording CPU seconds."""
    runs = [pytest_args] if pytest_args else [[], ['-m', 'slow']]
    env = {**os.environ, _OUT_ENV: str(out.resolve()), _LABEL_ENV: label,
           'PYTHONPATH': os.pathsep.join(filter(None, [str(Path(__file__).parent),
                                                       os.environ.get('PYTHONPATH')]))}
    status = 0
    for args in runs:
        load0 = os.getloadavg()
        kids0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        wall0 = time.monotonic()
        rc = subprocess.run([sys.executable, '-m', 'pytest', '-p', 'suite_cpu', '-q', *args],
                            cwd=ROOT, env=env, check=False).returncode
        kids1 = resource.getrusage(resource.RUSAGE_CHILDREN)
        record = {'kind': 'run', 'label': label, 'args': args, 'returncode': rc,
                  'commit': commit_of_tree(),
                  'user_s': round(kids1.ru_utime - kids0.ru_utime, 2),
                  'sys_s': round(kids1.ru_stime - kids0.ru_stime, 2),
                  'wall_s': round(time.monotonic() - wall0, 1),
                  'loadavg_before': [round(v, 2) for v in load0],
                  'loadavg_after': [round(v, 2) for v in os.getloadavg()],
                  'cpus': os.cpu_count(), 'date': time.strftime('%Y-%m-%dT%H:%M:%SZ',
                                                                time.gmtime())}
        _append(str(out), record)
        print(json.dumps(record))
        status = status or rc
    return status


def summary(path: Path, by: str, labels: list[str]) -> None:
    """Print CPU seconds per ``by`` (file or test) for each label, and the run totals."""
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    labels = labels or list(dict.fromkeys(r['label'] for r in rows))
    key = 'file' if by == 'file' else 'nodeid'
    table: dict[str, dict[str, float]] = defaultdict(lambda: defaultdict(float))
    for r in rows:
        if r['kind'] == 'test' and r['label'] in labels:
            table[r[key]][r['label']] += r['cpu_s']
    first = labels[0]
    width = max(12, *(len(lab) + 2 for lab in labels))
    print(f'{by:<70}' + ''.join(f'{lab:>{width}}' for lab in labels))
    for name in sorted(table, key=lambda n: -table[n].get(first, 0.0)):
        print(f'{name[-70:]:<70}' + ''.join(f'{table[name].get(lab, 0.0):{width}.1f}'
                                          for lab in labels))
    for lab in labels:
        tests = sum(v.get(lab, 0.0) for v in table.values())
        for r in rows:
            if r['kind'] == 'run' and r['label'] == lab:
                print(f'{lab}: pytest {" ".join(r["args"]) or "(default)"}: user {r["user_s"]} '
                      f'+ sys {r["sys_s"]} s CPU, wall {r["wall_s"]} s, load '
                      f'{r["loadavg_before"][0]}->{r["loadavg_after"][0]}, rc {r["returncode"]}')
        print(f'{lab}: tests {tests:.1f} s CPU in all')


def main(argv: list[str] | None = None) -> int:
    """Command line: ``run`` or ``summary``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest='command', required=True)
    r = sub.add_parser('run', help='run pytest and record CPU seconds per test')
    r.add_argument('--out', type=Path, default=ROOT / 'bench' / 'results' / 'suite_cpu.jsonl')
    r.add_argument('--label', required=True, help='name of this measurement (e.g. the commit)')
    r.add_argument('pytest_args', nargs='*', help='after --: one pytest run with these arguments')
    s = sub.add_parser('summary', help='CPU seconds per file or test, per label')
    s.add_argument('path', type=Path)
    s.add_argument('--by', choices=('file', 'test'), default='file')
    s.add_argument('--labels', nargs='*', default=[])
    args = parser.parse_args(argv)
    if args.command == 'run':
        return run(args.out, args.label, args.pytest_args)
    summary(args.path, args.by, args.labels)
    return 0


if __name__ == '__main__':
    sys.exit(main())
