#!/usr/bin/env python3
"""Cost of a relocalization with a large map model (docs/health.md §3, §5.6).

The survey of ``test/stream/test_mapper_seabed.py``: a 45 s two-leg lawnmower over a 24 m ×
12 m fractal seabed (relief std 1 m), a 16-beam multibeam over an 8 m swath at 5 Hz (beam noise
0.1 m), the global ``hsgp`` model (156 terms). Its drift test starts one relocalization. Each
variant maps the survey once and records the process CPU seconds (all threads), the
relocalizations, the final position against the truth, and the map RMSE over the surveyed box
(0.5 m grid).

Variants: ``off`` (``recovery: false``), ``budget`` (the default ``recovery_state_budget``:
the bank's hypotheses capped to budget / (K + 2)²), ``unbounded`` (budget 10⁹: the 169 hypotheses
of the thesis model's grid, each a full 158-state joint filter).

Usage::

    nice -n 15 python bench/recovery_cost.py --variants off budget unbounded \
        --results bench/results/recovery_cost.jsonl
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from wiener_mapping.stream.mapper import NS_PER_S, MapperConfig, OnlineMapper
from wiener_mapping.stream.samples import PingSample
from wiener_mapping.stream.vehicle import VehicleConfig, VehicleInputs
from wiener_mapping_sim.terrain import make_terrain
from wiener_mapping_sim.trajectories import LawnmowerVelocity, SurveySimulator

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / 'bench' / 'results' / 'recovery_cost.jsonl'
BOX = (0.0, 24.0, 0.0, 12.0)
SETTINGS = dict(map_bounds=list(BOX), seabed_mean_depth=40.0, seabed_mean_depth_std=2.0,
                seabed_relief_std=1.0, seabed_length_scale=5.0, initial_position=[0.0, 0.0],
                initial_covariance=[0.01], measurement_variance=0.01, process_noise=[0.01],
                map_model='hsgp')
VARIANTS: dict[str, dict[str, Any]] = {
    'off': {'recovery': False},
    'budget': {},
    'unbounded': {'recovery_state_budget': 10**9},
}


def run(variant: str) -> dict[str, Any]:
    """Map the survey with ``variant``'s settings; CPU seconds, errors and the map RMSE."""
    seabed = make_terrain('fractal', relief_std=1.0, mean_depth=40.0, box=BOX, margin=8.0,
                          length_scale=5.0, seed=3)
    velocity = LawnmowerVelocity(leg_length=24.0, leg_spacing=4.0, n_legs=2, speed=1.0,
                                 origin=(0.0, 0.0))
    log = SurveySimulator(velocity, seabed, dt=0.1, process_noise_density=0.01,
                          sonar_rate_hz=5.0, sonar_variance=0.01, initial_position=(0.0, 0.0),
                          seed=1).run(450)
    offsets = np.stack([np.zeros(16), np.linspace(-4.0, 4.0, 16)], axis=1)
    rng = np.random.default_rng(4)
    mapper = OnlineMapper(MapperConfig(**{**SETTINGS, **VARIANTS[variant]}))
    VehicleInputs(mapper, VehicleConfig(sonar_input='multibeam'))
    ping_ns = NS_PER_S + np.round(log.sonar_times * NS_PER_S).astype(np.int64)
    tick_ns = NS_PER_S + np.round(log.times * NS_PER_S).astype(np.int64)
    updates, j = [], 0
    events: list[str] = []
    cpu0, wall0 = time.process_time(), time.perf_counter()
    for k, stamp in enumerate(tick_ns.tolist()):
        while j < len(ping_ns) and ping_ns[j] <= stamp:
            y = seabed.depth(log.sonar_positions[j] + offsets) + 0.1 * rng.standard_normal(16)
            updates += mapper.add_ping(PingSample(int(ping_ns[j]), y, offsets, np.full(16, 0.01)))
            j += 1
        updates += mapper.add_velocity(stamp, float(log.velocities[k, 0]),
                                       float(log.velocities[k, 1]))
        events += [e.message for e in mapper.pop_events() if e.kind.startswith('relocaliz')]
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    truth = dict(zip(ping_ns.tolist(), log.sonar_positions))
    final = np.asarray(updates[-1].position)
    true_final = truth[updates[-1].stamp_ns]
    gx, gy = np.meshgrid(np.arange(2.0, 22.0, 0.5), np.arange(0.0, 8.0, 0.5))
    pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
    grid = mapper.seabed_grid(0.5, 0.0, 10**7, points=pts)
    assert grid is not None
    return {
        'variant': variant, 'settings': VARIANTS[variant], 'cpu_s': cpu, 'wall_s': wall,
        'updates': len(updates), 'relocalizations': mapper.stats().relocalizations,
        'relocalization_events': events, 'hypotheses_at_end': mapper.hypotheses(),
        'final': final.tolist(), 'truth': np.asarray(true_final).tolist(),
        'final_error': float(np.hypot(*(final - true_final))),
        'map_rmse': float(np.sqrt(np.mean((grid.depth - seabed.depth(pts)) ** 2))),
    }


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    p.add_argument('--variants', nargs='+', choices=tuple(VARIANTS), default=list(VARIANTS))
    p.add_argument('--results', type=Path, default=RESULTS)
    a = p.parse_args(argv)
    for v in a.variants:
        rec = run(v)
        with a.results.open('a') as f:
            f.write(json.dumps(rec) + '\n')
        print(f"{v}: {rec['cpu_s']:.1f} s CPU ({rec['wall_s']:.1f} s wall), "
              f"{rec['relocalizations']} relocalizations, final {np.round(rec['final'], 2)} "
              f"(truth {np.round(rec['truth'], 2)}, error {rec['final_error']:.2f} m), map RMSE "
              f"{rec['map_rmse']:.3f} m; {rec['hypotheses_at_end']} hypotheses at the end",
              flush=True)
        for e in rec['relocalization_events']:
            print('   ', e, flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
