#!/usr/bin/env python3
"""Memory the pipeline's update records hold (issue: long hsgp/local runs reach gigabytes).

Feeds one real-seabed survey (bench/real_seabed.py: fractal terrain, seed 0) through
:class:`~wiener_mapping.stream.mapper.OnlineMapper` for ``--duration`` seconds of survey time,
keeping every :class:`~wiener_mapping.stream.mapper.EstimateUpdate` as a consumer that records
them does, and reports per method: the updates, the memory they keep alive (tracemalloc, bytes
still allocated after the run divided by the updates, once with the mapper and once after it
is dropped: the records alone), the bytes the last record's arrays hold,
and whether the last record shares memory with the filter state; the process's peak resident
set (``resource.getrusage``: the whole run, simulation and tracing included, so compare runs of
the same command) and a digest of the estimates (every update's position and its covariance,
the last θ), which a change of what the mapper keeps must leave as it is. ``--theta-cov`` builds
the mapper as the node and the offline mapper do (Σθ in every record, for publishing).

Usage::

    python bench/update_memory.py --methods hsgp local --duration 120
    python bench/update_memory.py --methods hsgp local --duration 120 --theta-cov
    python bench/update_memory.py --methods local --duration 900   # the benchmark's survey
"""

from __future__ import annotations

import os

for _var in ('OMP_NUM_THREADS', 'OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS'):
    os.environ.setdefault(_var, '1')

import argparse
import dataclasses
import gc
import hashlib
import resource
import sys
import time
import tracemalloc
from pathlib import Path
from typing import Sequence

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import real_seabed as rs  # noqa: E402


def measure(method: str, duration: float, theta_cov: bool = False) -> dict[str, object]:
    """One survey of ``duration`` s with ``method``: the figures of the module docstring."""
    seabed = rs.terrain('fractal', 0)
    log = rs.simulate(seabed, 0, duration=duration)
    mapper = rs.OnlineMapper(rs.config(method), theta_cov_in_updates=theta_cov)
    tracemalloc.start()
    t0 = time.perf_counter()
    updates, _ = rs.feed(mapper, log)
    seconds = time.perf_counter() - t0
    held, peak = tracemalloc.get_traced_memory()
    last = updates[-1]
    digest = hashlib.sha256()
    for u in updates:
        digest.update(np.ascontiguousarray(u.position).tobytes())
        digest.update(np.ascontiguousarray(u.position_cov).tobytes())
    digest.update(np.ascontiguousarray(last.theta).tobytes())
    arrays = [a for a in (last.theta, last.theta_cov, last.position, last.position_cov,
                          last.displacement, last.theta_index) if a is not None]
    state = mapper._state  # noqa: SLF001  (the filter's own arrays, not only the summary)
    filt = [getattr(state, f.name) for f in dataclasses.fields(state)]
    filt += [mapper.state.theta, mapper.state.theta_cov, mapper.state.position,
             mapper.state.position_cov]
    shares = any(np.shares_memory(a, b) for a in arrays for b in filt
                 if isinstance(b, np.ndarray))
    # what the records alone keep alive: the mapper's own bounded buffers (the relocalization
    # history of recovery_rewind predicted states, the refine window, the path) go with it
    del state, filt, mapper
    gc.collect()
    records, _ = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return {'method': method, 'theta_cov_in_updates': theta_cov, 'updates': len(updates),
            'seconds': seconds, 'theta_size': int(last.theta.size),
            'held_mb_per_update': held / len(updates) / 1e6, 'peak_mb': peak / 1e6,
            'records_kb_per_update': records / len(updates) / 1e3, 'mapper_mb': (held - records) / 1e6,
            'record_kb': sum(a.nbytes for a in arrays) / 1e3,
            'shares_filter_memory': bool(shares),
            # ru_maxrss is in kB on Linux
            'max_rss_mb': resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3,
            'estimates_sha256': digest.hexdigest()[:16]}


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--methods', nargs='+', default=['hsgp', 'local'], choices=tuple(rs.METHODS))
    p.add_argument('--duration', type=float, default=60.0, help='survey time (s)')
    p.add_argument('--theta-cov', action='store_true',
                   help='records carry the theta covariance (as for the node and offline mapper)')
    a = p.parse_args(argv)
    for m in a.methods:
        r = measure(m, a.duration, a.theta_cov)
        print(f"{r['method']:8s} {r['updates']} updates in {r['seconds']:.1f} s, K = "
              f"{r['theta_size']}: the records keep {r['records_kb_per_update']:.1f} kB per "
              f"update alive (with the mapper {1e3 * r['held_mb_per_update']:.1f} kB: its "
              f"buffers {r['mapper_mb']:.0f} MB), peak {r['peak_mb']:.0f} MB; last record's "
              f"arrays {r['record_kb']:.1f} kB "
              f"(theta_cov_in_updates {r['theta_cov_in_updates']}); shares memory with the "
              f"filter state: {r['shares_filter_memory']}; max RSS {r['max_rss_mb']:.0f} MB, "
              f"estimates {r['estimates_sha256']}", flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
