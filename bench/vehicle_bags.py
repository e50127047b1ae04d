#!/usr/bin/env python3
"""Every input mode of a simulated vehicle's bag mapped offline, over ping jitter and trajectory.

Each case writes the simulator's vehicle survey as a bag (``write_survey_bag`` with
``vehicle_sensors``: 10 Hz velocity, IMU, pressure and sonar, a 32-beam multibeam, the AHRS
noise-free; docs/vehicle.md §5) and maps it with ``run_map`` (``wiener-mapping map``) three
times: the map-frame inputs (TwistStamped + Range), the altimeter + pressure, and the multibeam
+ pressure. It prints the position RMSE of each (summary.json ``position_rmse_m``) per seed,
trajectory and ping jitter (``sonar_jitter_sec``: pings at irregular times between the ticks,
each stamped with its own time), so what the multibeam does with pings between the samples of
the vehicle's attitude and depth shows against the single beam.

Usage::

    python bench/vehicle_bags.py --seeds 3 5 7 --jitter 0 0.005 0.01 0.02 --duration 20
"""

from __future__ import annotations

import os

for _var in ('OMP_NUM_THREADS', 'OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS'):
    os.environ.setdefault(_var, '1')

import argparse
import sys
import tempfile
from pathlib import Path

import yaml

from wiener_mapping.tools.offline import run_map
from wiener_mapping_sim.make_sample_bags import write_survey_bag

#: The estimator's settings of every mode (test/ros/test_vehicle_inputs.py's).
COMMON = {'initial_covariance': [0.01], 'process_noise': [0.002], 'sync_queue_size': 200}

MODES = {
    'map': {},
    'pressure': {'vehicle_depth_input': 'pressure', 'depth_topic': '/auv/altimeter',
                 'depth_min_period': 0.0},
    'multibeam': {'sonar_input': 'multibeam', 'vehicle_depth_input': 'pressure',
                  'depth_min_period': 0.0},
}


def run_case(folder: Path, seed: int, jitter: float, trajectory: str,
             duration: float) -> dict[str, float]:
    """Position RMSE (m) per mode of one simulated bag."""
    bag = folder / 'bag'
    write_survey_bag(bag, {'vehicle_sensors': True, 'multibeam_beams': 32,
                           'sonar_rate_hz': 10.0, 'heading_std': 0.0,
                           'process_noise_density': 0.002, 'seed': seed,
                           'sonar_jitter_sec': jitter, 'trajectory': trajectory}, duration)
    out = {}
    for name, params in MODES.items():
        f = folder / f'{name}.yaml'
        f.write_text(yaml.safe_dump({'estimator_node': {'ros__parameters': {**COMMON,
                                                                            **params}}}))
        summary, _ = run_map(bag, folder / name, params_file=f, progress=False)
        out[name] = summary['ground_truth']['position_rmse_m']
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--seeds', type=int, nargs='+', default=[3, 5, 7])
    p.add_argument('--jitter', type=float, nargs='+', default=[0.0, 0.005, 0.01, 0.02],
                   help='sonar_jitter_sec values (s)')
    p.add_argument('--trajectories', nargs='+', default=['multisine', 'lawnmower'])
    p.add_argument('--duration', type=float, default=20.0, help='simulated seconds')
    a = p.parse_args(argv)
    print('| seed | trajectory | jitter, ms | ' + ' | '.join(f'{m} RMSE, m' for m in MODES)
          + ' |')
    print('|' + '---|' * (3 + len(MODES)))
    for seed in a.seeds:
        for trajectory in a.trajectories:
            for jitter in a.jitter:
                with tempfile.TemporaryDirectory() as tmp:
                    r = run_case(Path(tmp), seed, jitter, trajectory, a.duration)
                print(f'| {seed} | {trajectory} | {1e3 * jitter:g} | '
                      + ' | '.join(f'{r[m]:.3f}' for m in MODES) + ' |', flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
