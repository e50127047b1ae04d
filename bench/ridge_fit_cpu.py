#!/usr/bin/env python3
"""CPU seconds of the ridge fit of the local model to a true terrain, dense and from 1-D factors.

``real_seabed.ridge_fit`` evaluates every feature at every point of ``FIT_BOX``'s grid;
``real_seabed.grid_ridge_fit`` forms the same normal equations from the bumps' 1-D factors. For
each ``seabed_lattice_scale`` (ℓ = 8 m, the fractal terrain, seed 0): the process CPU seconds of
each, the largest difference of their fitted depths over ``BOX`` and both RMSEs to the terrain
(the ``floor`` number, docs/multibeam.md §9). Appended to ``bench/results/ridge_fit_cpu.jsonl``
with the commit and the load average.

Usage::

    nice -n 10 .venv/bin/python bench/ridge_fit_cpu.py --lattice-scales 0 6
"""

from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

import numpy as np

import real_seabed as rs
from suite_cpu import commit_of_tree

OUT = Path(__file__).resolve().parent / 'results' / 'ridge_fit_cpu.jsonl'


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--lattice-scales', nargs='+', type=float, default=[0.0, 6.0])
    p.add_argument('--out', type=Path, default=OUT)
    a = p.parse_args(argv)
    seabed = rs.terrain('fractal', 0)
    fit = rs.grid_points(rs.FIT_BOX)
    box = rs.grid_points()
    h_fit, h_box = seabed.depth(fit), seabed.depth(box)
    for lattice in a.lattice_scales:
        model = rs.config('local', seabed_length_scale=8.0, seabed_lattice_scale=lattice).model
        load = os.getloadavg()[0]
        t0 = time.process_time()
        dense = rs.ridge_fit(model, fit, h_fit)
        t1 = time.process_time()
        grid = rs.grid_ridge_fit(model, rs.FIT_BOX, h_fit)
        t2 = time.process_time()
        phi = model.features(box)
        rec = {'commit': commit_of_tree(), 'lattice_scale': lattice, 'K': model.size,
               'dense_cpu_s': round(t1 - t0, 3), 'grid_cpu_s': round(t2 - t1, 3),
               'max_depth_difference_m': float(np.abs(phi @ (dense - grid)).max()),
               'dense_rmse_m': float(np.sqrt(np.mean((phi @ dense - h_box) ** 2))),
               'grid_rmse_m': float(np.sqrt(np.mean((phi @ grid - h_box) ** 2))),
               'load': [load, os.getloadavg()[0]],
               'blas_threads': os.environ.get('OPENBLAS_NUM_THREADS', '')}
        print(json.dumps(rec), flush=True)
        with open(a.out, 'a', encoding='utf-8') as f:
            f.write(json.dumps(rec) + '\n')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
