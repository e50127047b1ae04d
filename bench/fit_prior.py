#!/usr/bin/env python3
"""Sampling error of ``fit-prior`` (docs/real_seabed.md §9): seabeds drawn from the prior.

Each seed draws a seabed from the Hilbert-space GP prior (matern32, ℓ and σh given, a finer
basis than the fit's: tail 0.5 %, 20 m margin) over the 60 m box, samples it along the
benchmark's lawnmower (lines 4 m apart, a depth every 0.2 m) at the true positions with noise
0.1 m, and fits ℓ, σh, σn and d0 (:func:`~wiener_mapping.models.prior_fit.fit_prior`); it
prints each fit and the mean and standard deviation over the seeds.

Usage::

    python bench/fit_prior.py --seeds 8 --length-scale 8
"""

from __future__ import annotations

import os

for _var in ('OMP_NUM_THREADS', 'OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS'):
    os.environ.setdefault(_var, '1')

import argparse
import sys
import time

import numpy as np

from wiener_mapping.models.hilbert import HilbertGP
from wiener_mapping.models.prior_fit import PriorFit, fit_prior

BOX = (0.0, 60.0, 0.0, 60.0)
NOISE = 0.1
MEAN_DEPTH = 40.0


def lawnmower(box: tuple[float, float, float, float] = BOX, spacing: float = 4.0,
              step: float = 0.2) -> np.ndarray:
    """Points ``(n, 2)`` of a lawnmower over ``box``: lines ``spacing`` m apart, ``step`` m."""
    xs = np.arange(box[0], box[1] + 1e-9, step)
    rows = np.arange(box[2], box[3] + 1e-9, spacing)
    return np.concatenate([np.stack([xs if i % 2 == 0 else xs[::-1], np.full(xs.size, y)], 1)
                           for i, y in enumerate(rows)])


def survey(seed: int, length_scale: float, relief_std: float) -> tuple[np.ndarray, np.ndarray]:
    """Positions and noisy depths of one seabed drawn from the prior (module docstring)."""
    truth = HilbertGP.around(BOX, kernel='matern32', length_scale=length_scale,
                             relief_std=relief_std, margin=20.0, tail=0.005)
    rng = np.random.default_rng(seed)
    theta = rng.standard_normal(truth.size) * np.sqrt(truth.prior_variance)
    theta[0] = MEAN_DEPTH
    pts = lawnmower()
    return pts, truth.features(pts) @ theta + NOISE * rng.standard_normal(len(pts))


def one(seed: int, length_scale: float, relief_std: float) -> tuple[PriorFit, float]:
    pts, y = survey(seed, length_scale, relief_std)
    t0 = time.process_time()
    fit = fit_prior(pts, y, bounds=BOX)
    return fit, time.process_time() - t0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--seeds', type=int, default=8)
    p.add_argument('--length-scale', type=float, default=8.0)
    p.add_argument('--relief-std', type=float, default=1.5)
    a = p.parse_args(argv)
    rows = []
    for seed in range(a.seeds):
        fit, cpu = one(seed, a.length_scale, a.relief_std)
        rows.append((fit.length_scale, fit.relief_std, fit.noise_std, fit.mean_depth))
        print(f'seed {seed}: l {fit.length_scale:.2f} m, sigma_h {fit.relief_std:.3f} m, '
              f'noise {fit.noise_std:.3f} m, d0 {fit.mean_depth:.2f} m ({fit.terms} terms, '
              f'{fit.evaluations} evaluations, {cpu:.1f} s CPU)', flush=True)
    r = np.array(rows)
    lg = np.log(r[:, :2])
    print(f'truth: l {a.length_scale:g} m, sigma_h {a.relief_std:g} m, noise {NOISE:g} m, '
          f'd0 {MEAN_DEPTH:g} m')
    print('mean:  l {:.2f}, sigma_h {:.3f}, noise {:.3f}, d0 {:.2f}'.format(*r.mean(axis=0)))
    if len(r) > 1:
        print('std:   l {:.2f}, sigma_h {:.3f}, noise {:.4f}, d0 {:.2f}'.format(
            *r.std(axis=0, ddof=1)))
        print('std of log l {:.3f}, of log sigma_h {:.3f}; mean log error l {:+.3f}, '
              'sigma_h {:+.3f}'.format(*lg.std(axis=0, ddof=1),
                                       *(lg.mean(axis=0) - np.log([a.length_scale,
                                                                   a.relief_std]))))
    return 0


if __name__ == '__main__':
    sys.exit(main())
