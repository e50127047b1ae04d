#!/usr/bin/env python3
"""Benchmark of the point filters: the parallel point filter (thesis Algorithm 6) or the joint one.

* single run, plain Python loop of ``predict`` + ``update``: µs per (displacement, depth) step;
* batch-dimension path: run-steps per second in one process and across worker processes.

Usage: ``python bench/point_filter.py [--filter thesis|joint] [--steps 20000] [--batch 1024]
[--workers 2]`` (the joint filter with the node's gate and saturation).
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from wiener_mapping.filters import FilterPrior, OnlineFilter, make_filter
from wiener_mapping_sim.survey import ThesisDesign

#: The filters' options: the joint filter as the node runs it (4σ gate, 2σ saturation).
OPTIONS = {'thesis': {}, 'joint': {'gate': 4.0, 'saturation': 2.0}}


def _filter(design: ThesisDesign, name: str) -> tuple[OnlineFilter, FilterPrior]:
    filt = make_filter(name, design.basis, design.process_noise_density, design.sigma_v2,
                       **OPTIONS[name])
    return filt, FilterPrior(design.prior.mean, design.prior.cov, design.x0_mean,
                             design.step_cov)


def single_run(steps: int, repeats: int, name: str) -> list[float]:
    """µs per step (predict + update) of one unbatched filter over a thesis record (each of
    ``repeats`` runs)."""
    design = ThesisDesign(n_steps=steps, sigma_w2=0.001, seed=0)
    rec = design.record(0, 0)
    disp, dts, ys = rec.displacements, rec.dts.tolist(), rec.depths.tolist()
    f, prior = _filter(design, name)
    out = []
    for _ in range(repeats):
        state = f.initial(prior)
        t0 = time.perf_counter()
        for t in range(len(ys)):
            state = f.predict(state, disp[t], dts[t])
            state, _ = f.update(state, ys[t])
        out.append((time.perf_counter() - t0) / len(ys) * 1e6)
    return out


def batch_run(args: tuple[int, int, int, str]) -> float:
    """Run-steps per second of one batched filter (``batch`` θ draws on one trajectory)."""
    steps, batch, seed, name = args
    design = ThesisDesign(n_steps=steps, sigma_w2=0.001, n_thetas=batch, seed=seed)
    thetas = np.stack([design.theta(j) for j in range(batch)])
    y = design.basis.features(design.trajectory(0)) @ thetas.T + design.noise(0)[:, None]
    rec = design.record(0, 0)
    f, prior = _filter(design, name)
    state = f.initial(prior, (batch,))
    t0 = time.perf_counter()
    for t in range(len(rec)):
        state = f.predict(state, rec.displacements[t], rec.dts[t])
        state, _ = f.update(state, y[t])
    return len(rec) * batch / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--steps', type=int, default=20_000)
    parser.add_argument('--batch-steps', type=int, default=2_000)
    parser.add_argument('--batch', type=int, default=1024)
    parser.add_argument('--workers', type=int, default=os.cpu_count() or 1)
    parser.add_argument('--repeats', type=int, default=3)
    parser.add_argument('--filter', choices=('thesis', 'joint'), default='thesis')
    a = parser.parse_args()
    print(f'machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, '
          f'python {platform.python_version()}, numpy {np.__version__}')
    us = single_run(a.steps, a.repeats, a.filter)
    print(f'{a.filter} filter, single run, N = 11, {a.steps} steps: {min(us):.1f} us/step (best of {a.repeats}; all: '
          + ', '.join(f'{u:.1f}' for u in us) + ')')
    for b in (64, 256, a.batch, 4 * a.batch):
        rate = batch_run((a.batch_steps, b, 1, a.filter))
        print(f'batch {b:5d}, 1 process : {rate / 1e6:.3f} M run-steps/s')
    with ProcessPoolExecutor(a.workers) as pool:
        t0 = time.perf_counter()
        rates = list(pool.map(batch_run, [(a.batch_steps, a.batch, s, a.filter)
                                          for s in range(a.workers)]))
        wall = time.perf_counter() - t0
    total = a.workers * (a.batch_steps + 1) * a.batch / wall
    print(f'batch {a.batch:5d}, {a.workers} processes: {sum(rates) / 1e6:.3f} M run-steps/s summed over workers, '
          f'{total / 1e6:.3f} M run-steps/s by wall clock (incl. start-up)')


if __name__ == '__main__':
    main()
