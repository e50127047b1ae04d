"""The ROS domain of each test process, imported by test/conftest.py before anything imports rclpy.

A pytest run has one base domain: ``ROS_DOMAIN_ID`` when it is set (``.ci/run`` sets it), else one
spread by the process id. pytest-xdist starts its workers from the controlling process, so they
inherit that base; each worker then moves to the base plus its own number, so two workers of one run
never share a DDS domain, and the node processes a worker starts inherit the worker's domain.
"""

from __future__ import annotations

import os
import re

DOMAIN_COUNT = 102  # valid ROS_DOMAIN_ID values on Linux are 0..101 (docs/ros.md §5)


def worker_domain(base: int, worker: str | None) -> int:
    """The domain of pytest-xdist worker ``worker`` (``'gw0'``, ``'gw1'``, ...) of a run whose base
    domain is ``base``: ``(base + n) mod 102`` for worker ``gw<n>``, ``base`` itself without xdist
    (``worker`` None or empty). Distinct for up to 102 workers of one run."""
    if not 0 <= base < DOMAIN_COUNT:
        raise ValueError(f'ROS_DOMAIN_ID must be in 0..{DOMAIN_COUNT - 1}, got {base}')
    if not worker:
        return base
    match = re.fullmatch(r'gw(\d+)', worker)
    if match is None:
        raise ValueError(f"PYTEST_XDIST_WORKER must be 'gw<number>', got {worker!r}")
    return (base + int(match.group(1))) % DOMAIN_COUNT


def isolate_process() -> int:
    """Set this process's ``ROS_DOMAIN_ID`` (see the module docstring) and return it."""
    # A worker's ROS_DOMAIN_ID is still the base here: the controller set it (this module, imported
    # there first) before it started the workers, and a module is imported once per process.
    base = int(os.environ.setdefault('ROS_DOMAIN_ID', str(5 + os.getpid() % 90)))
    domain = worker_domain(base, os.environ.get('PYTEST_XDIST_WORKER'))
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    return domain
