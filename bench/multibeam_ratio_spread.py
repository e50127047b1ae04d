#!/usr/bin/env python3
"""Spread over surveys of the multibeam / single-beam map RMSE ratio that
``test/stream/test_mapper_seabed.py::test_multibeam_on_a_seabed_model_maps_the_swath`` checks
on one survey (local model, 16 beams over an 8 m swath, two 24 m legs; docs/multibeam.md §9).

The test's survey is terrain seed 3, survey seed 1; this script repeats it on other terrain and
survey seeds with the test's settings (plus ``--set`` for the multibeam run) and prints the
ratio per survey.

Usage::

    python bench/multibeam_ratio_spread.py
    python bench/multibeam_ratio_spread.py --set '{"residual_std": 2.0}'
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / 'test' / 'stream'))
import test_mapper_seabed as tm  # noqa: E402  (the test's survey and settings)

from wiener_mapping.stream.mapper import NS_PER_S, MapperConfig, OnlineMapper  # noqa: E402
from wiener_mapping.stream.samples import PingSample  # noqa: E402
from wiener_mapping.stream.vehicle import VehicleConfig, VehicleInputs  # noqa: E402
from wiener_mapping_sim.terrain import make_terrain  # noqa: E402
from wiener_mapping_sim.trajectories import LawnmowerVelocity, SurveySimulator  # noqa: E402

SURVEYS = ((3, 1), (4, 1), (5, 2), (6, 3), (7, 4), (8, 5))


def survey(terrain_seed: int, survey_seed: int):
    """The test's seabed and survey log with other seeds."""
    seabed = make_terrain('fractal', relief_std=1.0, mean_depth=40.0, box=tm.BOX, margin=8.0,
                          length_scale=5.0, seed=terrain_seed)
    velocity = LawnmowerVelocity(leg_length=24.0, leg_spacing=4.0, n_legs=2, speed=1.0,
                                 origin=(0.0, 0.0))
    sim = SurveySimulator(velocity, seabed, dt=0.1, process_noise_density=0.01,
                          sonar_rate_hz=5.0, sonar_variance=0.01, initial_position=(0.0, 0.0),
                          seed=survey_seed)
    return seabed, sim.run(450)


def map_rmse(seabed, log, sonar: str, extra: dict) -> float:
    """Map RMSE (m) over the test's box after the survey with the single beam or 16 beams."""
    mapper = OnlineMapper(MapperConfig(map_model='local', **{**tm.SETTINGS, **extra}))
    VehicleInputs(mapper, VehicleConfig(sonar_input=sonar))     # as the test
    if sonar == 'range':
        tm._feed(mapper, log)  # noqa: SLF001
    else:
        offsets = np.stack([np.zeros(16), np.linspace(-4.0, 4.0, 16)], axis=1)
        rng = np.random.default_rng(4)
        ping_ns = NS_PER_S + np.round(log.sonar_times * NS_PER_S).astype(np.int64)
        tick_ns = NS_PER_S + np.round(log.times * NS_PER_S).astype(np.int64)
        j = 0
        for k, stamp in enumerate(tick_ns.tolist()):
            while j < len(ping_ns) and ping_ns[j] <= stamp:
                y = seabed.depth(log.sonar_positions[j] + offsets) + 0.1 * rng.standard_normal(16)
                mapper.add_ping(PingSample(int(ping_ns[j]), y, offsets, np.full(16, 0.01)))
                j += 1
            mapper.add_velocity(stamp, float(log.velocities[k, 0]), float(log.velocities[k, 1]))
    gx, gy = np.meshgrid(np.arange(2.0, 22.0, 0.5), np.arange(0.0, 8.0, 0.5))
    pts = np.stack([gx.ravel(), gy.ravel()], axis=1)
    grid = mapper.seabed_grid(0.5, 0.0, 10**7, points=pts)
    return float(np.sqrt(np.mean((grid.depth - seabed.depth(pts)) ** 2)))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--set', default='{}', help='extra parameters of the multibeam run (JSON)')
    a = p.parse_args()
    extra = json.loads(a.set)
    for ts, ss in SURVEYS:
        seabed, log = survey(ts, ss)
        single, multi = map_rmse(seabed, log, 'range', {}), map_rmse(seabed, log, 'multibeam', extra)
        print(f'terrain seed {ts}, survey seed {ss}: single beam {single:.3f} m, 16 beams '
              f'{multi:.3f} m, ratio {multi / single:.3f}', flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
