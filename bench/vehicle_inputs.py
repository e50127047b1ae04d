#!/usr/bin/env python3
"""Body-frame DVL + AHRS against map-frame velocity: position RMSE on the same surveys.

Each seed simulates one lawnmower survey with :class:`~wiener_mapping_sim.trajectories.VehicleSimulator`
(10 Hz velocity and sonar, the AHRS yaw with white noise of ``--heading-std`` rad) and maps it
three times through :class:`~wiener_mapping.stream.mapper.OnlineMapper`: with the map-frame
velocity, with the body-frame velocity rotated by the measured yaw
(:class:`~wiener_mapping.stream.vehicle.VehicleInputs`, ``motion_input = 'body_twist'``), and with
the map-frame velocity turned by an independent heading error of the same size (``δψ J v``, the
perturbation the AHRS noise makes, in another realisation). The third run tells how much a
survey's RMSE moves under a perturbation of that size at all: the filter's transients make single
surveys sensitive to it, so the body+AHRS ratio is to be read against the perturbed one. It
prints the RMSEs and ratios per seed, and their medians and quartiles.

Usage::

    python bench/vehicle_inputs.py --seeds 10 --duration 120 --heading-std 0.005
"""

from __future__ import annotations

import os

for _var in ('OMP_NUM_THREADS', 'OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS'):
    os.environ.setdefault(_var, '1')

import argparse
import math
import sys

import numpy as np

from wiener_mapping.metrics import track_errors
from wiener_mapping.stream.mapper import NS_PER_S, MapperConfig, OnlineMapper
from wiener_mapping.stream.vehicle import VehicleConfig, VehicleInputs, yaw_quaternion
from wiener_mapping_sim.trajectories import (SurveySimulator, VehicleSimulator, make_seabed,
                                             make_velocity_profile)

T0_NS = 1_700_000_000 * NS_PER_S


def rmse(seed: int, duration: float, heading_std: float, mode: str) -> float:
    """Position RMSE (m) of one survey mapped from map-frame velocity (``map``), body-frame
    velocity and AHRS (``body``) or map-frame velocity turned by an independent heading error
    (``perturbed``)."""
    rng = np.random.default_rng([seed, 1414])
    seabed = make_seabed('survey', seed=seed)
    velocity = make_velocity_profile('lawnmower', seed=seed)
    survey = SurveySimulator(velocity, seabed, dt=0.1, process_noise_density=0.002,
                             sonar_rate_hz=10.0, sonar_variance=0.01,
                             range_limits=(0.5, 200.0), seed=seed)
    vehicle = VehicleSimulator(survey, heading_std=heading_std)
    mapper = OnlineMapper(MapperConfig(initial_covariance=(0.01,), process_noise=(0.002,)))
    inputs = VehicleInputs(mapper, VehicleConfig(motion_input='body_twist'))
    truth_ns, truth_xy = [], []
    for _ in range(int(round(duration / 0.1))):
        vt = vehicle.tick()
        tk = vt.tick
        stamp = T0_NS + round(tk.time * NS_PER_S)
        truth_ns.append(stamp)
        truth_xy.append(tk.position)
        if mode == 'body':
            inputs.add_attitude(stamp, yaw_quaternion(vt.measured_heading),
                                max(heading_std ** 2, 1e-12))
            inputs.add_body_velocity(stamp, *vt.body_velocity)
        elif mode == 'perturbed':
            v = np.asarray(tk.velocity, dtype=float)
            turn = rng.normal(0.0, heading_std) * np.array([-v[1], v[0]])    # δψ J v
            mapper.add_velocity(stamp, *(v + turn))
        else:
            mapper.add_velocity(stamp, *tk.velocity)
        for ping in tk.sonar:
            mapper.add_depth(T0_NS + round(ping.time * NS_PER_S), ping.depth, 0.01, 0.5, 200.0)
    stamps, path = mapper.path()
    err = track_errors(stamps, path, np.array(truth_ns), np.array(truth_xy))
    return math.sqrt(float(np.mean(np.sum(err.error ** 2, axis=1))))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    ap.add_argument('--seeds', type=int, default=10)
    ap.add_argument('--duration', type=float, default=120.0)
    ap.add_argument('--heading-std', type=float, default=0.005, help='AHRS yaw noise (rad)')
    args = ap.parse_args(argv)
    ratios, control = [], []
    for seed in range(args.seeds):
        ref = rmse(seed, args.duration, args.heading_std, 'map')
        body = rmse(seed, args.duration, args.heading_std, 'body')
        pert = rmse(seed, args.duration, args.heading_std, 'perturbed')
        ratios.append(body / ref)
        control.append(pert / ref)
        print(f'seed {seed}: map-frame {ref:.3f} m, body+AHRS {body:.3f} m (ratio '
              f'{body / ref:.2f}), map-frame perturbed {pert:.3f} m (ratio {pert / ref:.2f})',
              flush=True)
    for name, r in (('body+AHRS', ratios), ('perturbed map-frame', control)):
        print(f'{name}: median ratio {np.median(r):.2f} (quartiles {np.percentile(r, 25):.2f}, '
              f'{np.percentile(r, 75):.2f}) over {args.seeds} seeds, heading noise '
              f'{args.heading_std} rad, {args.duration:g} s')
    return 0


if __name__ == '__main__':
    sys.exit(main())
