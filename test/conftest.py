"""Test-session isolation for real ROS 2 graphs.

Every pytest run gets its own ROS_DOMAIN_ID (unless one is set), every pytest-xdist worker of a run
a domain of its own (test/isolation.py), and discovery is confined to loopback, so concurrent test
runs and workers never see each other or the network. This module runs before any test imports
rclpy, which reads these variables at init; the node processes a test starts inherit them.

BLAS runs one thread per process (unless set): the suite's nodes and tests already share the
machine's cores, and a multithreaded BLAS on a loaded machine spins its threads against them.
"""

from __future__ import annotations

import os
import tempfile

from isolation import isolate_process

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
isolate_process()
os.environ.setdefault('ROS_LOG_DIR', tempfile.mkdtemp(prefix='wm-roslog-'))
os.environ.setdefault('PYTHONUNBUFFERED', '1')
for _blas in ('OMP_NUM_THREADS', 'OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS'):
    os.environ.setdefault(_blas, '1')
