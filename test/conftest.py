"""Test-session isolation for real ROS 2 graphs.

Every pytest process gets its own ROS_DOMAIN_ID (unless one is set) and discovery confined to
loopback, so concurrent test runs never see each other or the network. This module runs before any
test imports rclpy, which reads these variables at init.

BLAS runs one thread per process (unless set): the suite's nodes and tests already share the
machine's cores, and a multithreaded BLAS on a loaded machine spins its threads against them.
"""

from __future__ import annotations

import os
import tempfile

os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
# Valid domain ids on Linux are 0..101; spread by pid so parallel runs rarely collide.
os.environ.setdefault('ROS_DOMAIN_ID', str(5 + os.getpid() % 90))
os.environ.setdefault('ROS_LOG_DIR', tempfile.mkdtemp(prefix='wm-roslog-'))
os.environ.setdefault('PYTHONUNBUFFERED', '1')
for _blas in ('OMP_NUM_THREADS', 'OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS'):
    os.environ.setdefault(_blas, '1')
