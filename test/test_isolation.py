"""Every pytest-xdist worker of a run, and the processes it starts, in a ROS domain of its own
(test/isolation.py, test/conftest.py; docs/ros.md §5)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from isolation import DOMAIN_COUNT, worker_domain

TEST_DIR = Path(__file__).resolve().parent

# One test that each worker runs (--dist each): it records its worker, its domain and the domain a
# process it starts sees.
PROBE = '''
import os, subprocess, sys
from pathlib import Path

def test_probe():
    child = subprocess.run([sys.executable, '-c', 'import os; print(os.environ["ROS_DOMAIN_ID"])'],
                           capture_output=True, text=True, check=True).stdout.strip()
    worker = os.environ['PYTEST_XDIST_WORKER']
    Path(os.environ['PROBE_OUT'], worker).write_text(os.environ['ROS_DOMAIN_ID'] + ' ' + child)
'''


@pytest.mark.parametrize('workers', [2, 8])
def test_the_workers_of_a_run_have_distinct_valid_domains(workers: int) -> None:
    for base in range(DOMAIN_COUNT):
        domains = [worker_domain(base, f'gw{n}') for n in range(workers)]
        assert len(set(domains)) == workers, (base, domains)
        assert all(0 <= d < DOMAIN_COUNT for d in domains)
        assert worker_domain(base, None) == worker_domain(base, '') == base


def test_a_bad_base_or_worker_name_is_refused() -> None:
    with pytest.raises(ValueError, match='0..101'):
        worker_domain(102, 'gw0')
    with pytest.raises(ValueError, match='gw<number>'):
        worker_domain(5, 'worker1')


@pytest.mark.parametrize('base', ['101', None])
def test_two_workers_and_their_processes_get_two_domains(tmp_path: Path, base: str | None) -> None:
    # the suite's own conftest over a probe file, on two workers, in a clean environment: with
    # ROS_DOMAIN_ID set (as .ci/run does) and without it (spread by the process id)
    run = tmp_path / 'run'
    run.mkdir()
    shutil.copy(TEST_DIR / 'conftest.py', run / 'conftest.py')
    (run / 'test_probe.py').write_text(PROBE)
    (run / 'pytest.ini').write_text('[pytest]\n')
    out = tmp_path / 'out'
    out.mkdir()
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(('PYTEST_', 'ROS_DOMAIN_ID'))}
    env.update(PYTHONPATH=str(TEST_DIR), PROBE_OUT=str(out))
    if base is not None:
        env['ROS_DOMAIN_ID'] = base
    proc = subprocess.run([sys.executable, '-m', 'pytest', '-q', '-p', 'no:cacheprovider',
                           '-n', '2', '--dist', 'each', str(run)], cwd=run, env=env,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    seen = {p.name: p.read_text().split() for p in out.iterdir()}
    assert sorted(seen) == ['gw0', 'gw1']
    for own, child in seen.values():
        assert own == child     # a node process a worker starts is in the worker's domain
    d0, d1 = (int(seen[w][0]) for w in ('gw0', 'gw1'))
    assert d0 != d1 and 0 <= d0 < DOMAIN_COUNT and 0 <= d1 < DOMAIN_COUNT
    if base is not None:
        assert (d0, d1) == (101, 0)
