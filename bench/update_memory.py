#!/usr/bin/env python3
"""Memory the pipeline's update records hold (issue: long hsgp/local runs reach gigabytes).

Feeds one real-seabed survey (bench/real_seabed.py: fractal terrain, seed 0) through
:class:`~wiener_mapping.stream.mapper.OnlineMapper` for ``--duration`` seconds of survey time,
keeping every :class:`~wiener_mapping.stream.mapper.EstimateUpdate` as a consumer that records
them does, and reports per method: the updates, the memory they keep alive (tracemalloc, bytes
still allocated after the run divided by the updates), the array the last record's
``theta_cov`` is a view of, and whether the last record shares memory with the filter state.

Usage::

    python bench/update_memory.py --methods hsgp local --duration 60
"""

from __future__ import annotations

import os

for _var in ('OMP_NUM_THREADS', 'OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS'):
    os.environ.setdefault(_var, '1')

import argparse
import sys
import time
import tracemalloc
from pathlib import Path
from typing import Sequence

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import real_seabed as rs  # noqa: E402


def measure(method: str, duration: float) -> dict[str, object]:
    """One survey of ``duration`` s with ``method``: the figures of the module docstring."""
    seabed = rs.terrain('fractal', 0)
    log = rs.simulate(seabed, 0, duration=duration)
    mapper = rs.OnlineMapper(rs.config(method))
    tracemalloc.start()
    t0 = time.perf_counter()
    updates, _ = rs.feed(mapper, log)
    held, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    last = updates[-1]
    base = last.theta_cov if last.theta_cov.base is None else last.theta_cov.base
    state = mapper.state
    shares = any(np.shares_memory(a, b) for a in (last.position, last.position_cov, last.theta,
                                                  last.theta_cov)
                 for b in (state.position, state.position_cov, state.theta, state.theta_cov))
    return {'method': method, 'updates': len(updates), 'seconds': time.perf_counter() - t0,
            'theta_size': int(last.theta.size), 'held_mb_per_update': held / len(updates) / 1e6,
            'peak_mb': peak / 1e6, 'theta_cov_base': tuple(base.shape),
            'shares_filter_memory': bool(shares)}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--methods', nargs='+', default=['hsgp', 'local'], choices=tuple(rs.METHODS))
    p.add_argument('--duration', type=float, default=60.0, help='survey time (s)')
    a = p.parse_args(argv)
    for m in a.methods:
        r = measure(m, a.duration)
        print(f"{r['method']:8s} {r['updates']} updates in {r['seconds']:.1f} s, K = "
              f"{r['theta_size']}: {r['held_mb_per_update']:.3f} MB held per update, peak "
              f"{r['peak_mb']:.0f} MB; theta_cov is a view of {r['theta_cov_base']}; shares "
              f"memory with the filter state: {r['shares_filter_memory']}", flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
