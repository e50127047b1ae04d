#!/usr/bin/env python3
"""The best position RMSE a single-beam survey of bench/real_seabed.py allows (docs/real_seabed.md §6.5).

For one survey (terrain, seed) of ``bench/real_seabed.py``: map it online with the local model
(the record the refine window keeps), then the survey's batch MAP over path, residual and map
(:func:`~wiener_mapping.batch.local_map.refine_local`, docs/refinement.md §10) started from the
*true* path and the map fitted to the true terrain (ridge regression, as the bench's ``known``
reference). Where it converges is the best estimate this geometry, sensor and model give from
the depths; its path RMSE against the true positions at the record's samples is printed beside
the online filter's and dead reckoning's. Each run is appended to
``bench/results/real_seabed_bound.jsonl``.

Usage::

    python bench/real_seabed_bound.py --terrains jacksboro_a fractal --seeds 3
    python bench/real_seabed_bound.py --first-seed 1 --seeds 2   # seeds 1 and 2 only
"""

from __future__ import annotations

import os

for _var in ('OMP_NUM_THREADS', 'OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS'):
    os.environ.setdefault(_var, '1')

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import real_seabed as rs  # noqa: E402
from refine import _WithoutThetaCov  # noqa: E402

from wiener_mapping.batch.local_map import refine_local  # noqa: E402
from wiener_mapping.stream.mapper import OnlineMapper  # noqa: E402

RESULTS = Path(__file__).resolve().parent / 'results' / 'real_seabed_bound.jsonl'


def bound_one(terrain: str, seed: int) -> dict[str, float]:
    """Path RMSE (m) of the online filter, dead reckoning and the MAP started from the truth."""
    seabed = rs.terrain(terrain, seed)
    log = rs.simulate(seabed, seed)
    mapper = OnlineMapper(rs.config('local'))
    rs.feed(_WithoutThetaCov(mapper), log)
    job = mapper.begin_refine()
    job.cancel()
    task = job.task
    ping_ns = rs.START_NS + np.round(log.sonar_times * rs.NS_PER_S).astype(np.int64)
    at = dict(zip(ping_ns.tolist(), log.sonar_positions))
    true = np.array([at[s] for s in task.stamps_ns.tolist()])
    pts = rs.grid_points(rs.FIT_BOX)
    theta = rs.grid_ridge_fit(task.model, rs.FIT_BOX, seabed.depth(pts))
    t0 = time.process_time()
    est = refine_local(task.model, task.record, task.x0_mean, task.x0_cov, task.theta_mean,
                       task.theta_cov, task.process_noise, residual_std=task.residual_std,
                       residual_length=task.residual_length, initial_states=true,
                       initial_theta=theta, saturation=task.saturation, epsilon=task.epsilon,
                       max_iterations=task.max_iterations)
    cpu = time.process_time() - t0
    dr = task.record.dead_reckoning(np.asarray(task.x0_mean, dtype=float))

    def rmse(states: np.ndarray) -> float:
        e = states[:len(true)] - true
        return float(np.sqrt(np.mean(np.sum(e * e, axis=1))))
    return {'online': rmse(task.initial_states), 'dr': rmse(dr), 'map_from_truth': rmse(est.states),
            'iterations': est.iterations, 'converged': bool(est.converged), 'cpu_s': cpu}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--terrains', nargs='+', default=['jacksboro_a', 'fractal'],
                   choices=rs.TERRAINS)
    p.add_argument('--seeds', type=int, default=1, help='number of seeds')
    p.add_argument('--first-seed', type=int, default=0)
    p.add_argument('--results', type=Path, default=RESULTS)
    a = p.parse_args(argv)
    a.results.parent.mkdir(parents=True, exist_ok=True)
    # seed-major, so a run stopped early leaves the same seeds on every terrain
    for seed in range(a.first_seed, a.first_seed + a.seeds):
        for terrain in a.terrains:
            r = bound_one(terrain, seed)
            with open(a.results, 'a', encoding='utf-8') as out:
                out.write(json.dumps({'terrain': terrain, 'seed': seed, **r}) + '\n')
            print(f'{terrain} seed {seed}: path RMSE online {r["online"]:.2f} m, dead reckoning '
                  f'{r["dr"]:.2f} m, MAP from the true path and map {r["map_from_truth"]:.2f} m '
                  f'({r["iterations"]} iterations, converged {r["converged"]}, '
                  f'{r["cpu_s"]:.1f} s CPU)', flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
