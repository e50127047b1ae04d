#!/usr/bin/env python3
"""Micro-benchmark of the Rao-Blackwellized particle filter (:mod:`wiener_mapping.filters.rbpf`).

µs per step (:meth:`~wiener_mapping.filters.rbpf.RaoBlackwellizedFilter.predict` +
:meth:`~wiener_mapping.filters.rbpf.RaoBlackwellizedFilter.update`) over a thesis
record (preset K = 11, σw² = 0.01 per step, multisine input), best of ``--repeats``, for each
proposal and particle count: wall-clock time (``time.perf_counter``) and this process's CPU time
(``time.process_time``, which other processes on a shared machine disturb less). Run
single-threaded BLAS for stable numbers::

    OPENBLAS_NUM_THREADS=1 python bench/rbpf.py [--steps 5000] [--particles 100 200 500]
        [--proposals linearized bootstrap] [--repeats 3]

The resampling count is printed too: resampling copies every particle's K×K covariance, so its
frequency (set by how sharp the likelihood is) is part of the cost.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import numpy as np

from wiener_mapping.filters import FilterPrior, RaoBlackwellizedFilter
from wiener_mapping_sim.survey import ThesisDesign


def per_step_us(particles: int, steps: int, repeats: int,
                proposal: str = 'linearized') -> tuple[float, float, int]:
    """Best wall and CPU µs per step over ``repeats`` runs and the resampling count of the last."""
    design = ThesisDesign(n_steps=steps, sigma_w2=0.01, seed=0)
    rec = design.record(0, 0)
    disp, dts, ys = rec.displacements, rec.dts.tolist(), rec.depths.tolist()
    best, best_cpu, resamples = float('inf'), float('inf'), 0
    f = RaoBlackwellizedFilter(design.basis, design.process_noise_density, design.sigma_v2,
                               particles=particles, seed=1, proposal=proposal)
    prior = FilterPrior(design.prior.mean, design.prior.cov, design.x0_mean, design.step_cov)
    for _ in range(repeats):
        state = f.initial(prior)
        t0, c0 = time.perf_counter(), time.process_time()
        for t in range(len(ys)):
            state = f.predict(state, disp[t], dts[t])
            state, _ = f.update(state, ys[t])
        best = min(best, (time.perf_counter() - t0) / len(ys) * 1e6)
        best_cpu = min(best_cpu, (time.process_time() - c0) / len(ys) * 1e6)
        resamples = int(state.resamples)
    return best, best_cpu, resamples


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument('--steps', type=int, default=5000)
    ap.add_argument('--repeats', type=int, default=3)
    ap.add_argument('--particles', type=int, nargs='+', default=[100, 200, 500])
    ap.add_argument('--proposals', nargs='+', default=['linearized', 'bootstrap'])
    args = ap.parse_args()
    print(f'numpy {np.__version__}, python {platform.python_version()}, {platform.machine()}, '
          f'load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs')
    for proposal in args.proposals:
        for n in args.particles:
            us, cpu, res = per_step_us(n, args.steps, args.repeats, proposal)
            print(f'{proposal:10s} particles {n:5d}: {us:7.1f} µs/step wall, {cpu:7.1f} CPU  '
                  f'({res} resamplings in {args.steps + 1} steps)')


if __name__ == '__main__':
    main()
