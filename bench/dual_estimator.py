#!/usr/bin/env python3
"""Benchmark of the batch dual state-parameter estimator (thesis Algorithm 1).

For each record length T: seconds per iteration, seconds and iterations per converged run, and
peak traced memory; then the fitted growth exponent of seconds per iteration in T.

Usage: ``python bench/dual_estimator.py [--lengths 100 300 1000] [--runs 3]``
"""

from __future__ import annotations

import os

# One BLAS thread unless the caller sets another count: at these matrix sizes (a few hundred)
# multi-threaded OpenBLAS on 2 cores made Cholesky and small products 3-10x slower.
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')

import argparse
import platform
import tracemalloc

import numpy as np

from wiener_mapping.batch.dual_estimator import dual_estimate
from wiener_mapping_sim.survey import ThesisDesign


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--lengths', type=int, nargs='+', default=[100, 300, 1000])
    parser.add_argument('--runs', type=int, default=3)
    parser.add_argument('--sigma-w2', type=float, default=0.001)
    a = parser.parse_args()
    print(f'machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, '
          f'python {platform.python_version()}, numpy {np.__version__}, '
          f'OPENBLAS_NUM_THREADS={os.environ["OPENBLAS_NUM_THREADS"]}')
    print(f'design: thesis preset, uniform [-200, 200]^2 input, sigma_w^2 = {a.sigma_w2}, epsilon = 1e-4')
    per_iter = []
    for T in a.lengths:
        design = ThesisDesign(n_steps=T, sigma_w2=a.sigma_w2, input_kind='uniform', seed=7)
        secs, its, errs, peaks = [], [], [], []
        for r in range(a.runs):
            rec = design.record(r, r)
            tracemalloc.start()
            res = dual_estimate(design.basis, rec, design.x0_mean, design.step_cov, design.prior.mean,
                                design.prior.cov, design.process_noise_density)
            peaks.append(tracemalloc.get_traced_memory()[1] / 2**20)
            tracemalloc.stop()
            # a second, untraced run for the timing (tracing slows allocation-heavy code)
            res = dual_estimate(design.basis, rec, design.x0_mean, design.step_cov, design.prior.mean,
                                design.prior.cov, design.process_noise_density)
            secs.append(res.seconds)
            its.append(res.iterations)
            errs.append(float(np.sum((res.theta - design.theta(r)) ** 2)))
        spi = float(np.median(np.array(secs) / np.array(its)))
        per_iter.append(spi)
        print(f'T = {T:5d}: {spi * 1e3:8.1f} ms/iteration, {np.median(secs):6.2f} s/run '
              f'(median of {a.runs}; max {max(secs):.2f}), iterations {min(its)}-{max(its)}, '
              f'peak memory {max(peaks):.0f} MiB, median |theta err|^2 {np.median(errs):.4f}')
    if len(a.lengths) > 1:
        slope = np.polyfit(np.log(a.lengths), np.log(per_iter), 1)[0]
        print(f'growth exponent of seconds/iteration in T: {slope:.2f}')


if __name__ == '__main__':
    main()
