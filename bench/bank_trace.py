"""One survey of the survey bench through the pipeline, the bank's components printed per update.

What docs/health.md §5.11 reads off the runs the bank filter loses: per update in a time range,
the published position's error (m), the accuracy test's probability ``p`` that the position
lies farther than ``health_accuracy`` from the published one, the 95 % radius of the published
covariance (m), the health level and its reason codes, and the heaviest components: weight,
distance from the published position ``d`` and from the truth ``e`` (m), and the standard
deviation along the worst axis ``s`` (m), and over all components the smallest distance from
the truth ``nearest`` (m: whether any component is where the vehicle is)::

    python bench/bank_trace.py --generator A --relief mild --seed 7 --variant 5x \\
        --start 318 --stop 345 --every 6
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import surveys  # noqa: E402  (the bench's generators and settings)

from wiener_mapping.stream.mapper import NS_PER_S, EstimateUpdate, OnlineMapper  # noqa: E402


def trace(generator: str, relief: str, seed: int, variant: str, method: str, start: float,
          stop: float, every: int, top: int) -> list[str]:
    """The printed lines (module docstring) for updates stamped ``start``–``stop`` s into the
    survey, every ``every``-th one."""
    data = surveys.GENERATE[generator]('lawnmower', relief, seed, variant)
    cfg = surveys.mapper_config(data.seabed, method, process_noise=data.process_noise,
                                initial_position=tuple(data.initial_position),
                                initial_covariance=(data.initial_variance,))
    mapper = OnlineMapper(cfg)
    truth = dict(zip(data.ping_ns.tolist(), data.truth))
    lines: list[str] = []
    count = 0

    def show(updates: list[EstimateUpdate]) -> None:
        nonlocal count
        for u in updates:
            t = (u.stamp_ns - surveys.START_NS) / NS_PER_S
            if not start <= t <= stop:
                continue
            count += 1
            if (count - 1) % every:
                continue
            h = mapper.health()
            err = float(np.hypot(*(u.position - truth[u.stamp_ns])))
            line = (f'{t:8.2f} s  error {err:5.2f} m  p {h.position_exceedance:6.3f}  '
                    f'r95 {h.position_radius:5.2f} m  {h.level_name:5s} '
                    f'{",".join(h.codes) or "-":24s}')
            state = mapper._state                   # noqa: SLF001 (a bench probe)
            if mapper._bank is not None:            # noqa: SLF001
                line += 'relocalizing'
            elif hasattr(state, 'log_weights'):
                w = np.exp(state.log_weights)
                pos, cov = state.components.mean[:, :2], state.components.cov[:, :2, :2]
                tr = truth[u.stamp_ns]
                parts = [f'[{w[i]:.2f} d={np.hypot(*(pos[i] - u.position)):.2f} '
                         f'e={np.hypot(*(pos[i] - tr)):.2f} '
                         f's={math.sqrt(np.linalg.eigvalsh(cov[i])[-1]):.2f}]'
                         for i in np.argsort(-w)[:top]]
                near = float(np.hypot(*(pos - tr).T).min())
                line += f'M {state.size} nearest {near:5.2f} ' + ' '.join(parts)
            lines.append(line)

    j = 0
    for k, stamp in enumerate(data.velocity_ns.tolist()):
        while j < len(data.ping_ns) and data.ping_ns[j] <= stamp:
            show(mapper.add_depth(int(data.ping_ns[j]), float(data.depths[j]), 0.0, 0.1, 1000.0))
            j += 1
        vx, vy = data.velocities[k]
        show(mapper.add_velocity(stamp, float(vx), float(vy)))
        if (stamp - surveys.START_NS) / NS_PER_S > stop:
            break
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    surveys.add_run_arguments(p, 'joint_bank')
    p.add_argument('--start', type=float, default=0.0, help='s into the survey')
    p.add_argument('--stop', type=float, default=60.0, help='s into the survey')
    p.add_argument('--every', type=int, default=1, help='print every n-th update')
    p.add_argument('--top', type=int, default=4, help='components printed')
    a = p.parse_args(argv)
    for line in trace(a.generator, a.relief, a.seed, a.variant, a.method, a.start, a.stop,
                      max(a.every, 1), a.top):
        print(line)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
