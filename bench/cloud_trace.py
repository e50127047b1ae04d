#!/usr/bin/env python3
"""One survey of the survey bench with the companion position cloud, in time bins.

For one run of ``bench/surveys.py`` (the same generator, settings and message order) with a
method that has the companion cloud (``companion_particles`` > 0, docs/health.md §5.14), per
bin of ``--bin`` seconds: the raw position error of the filter and of the cloud's main mode
(m, not folded), the mode's weight and standard deviation ``√λmax`` (m), the filter's
``√λmax(P)``, the map error ``‖θ − θ̂‖²`` at the end of the bin, and the re-centrings and
relocalizations in the bin::

    python bench/cloud_trace.py --generator A --relief mild --seed 1 --method joint_margin_cloud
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

from wiener_mapping.stream.mapper import NS_PER_S, OnlineMapper  # noqa: E402


def series(generator: str, relief: str, seed: int, variant: str, method: str
           ) -> dict[str, np.ndarray]:
    """Per-update series: ``t`` (s), ``error`` and ``mode_error`` (raw, m), ``mode_weight``,
    ``mode_std`` and ``std`` (m), ``theta_error``, ``recentres`` and ``relocalizations``
    (cumulative); fed exactly as :func:`surveys.run_one` feeds it."""
    data = surveys.GENERATE[generator]('lawnmower', relief, seed, variant)
    cfg = surveys.mapper_config(data.seabed, method, process_noise=data.process_noise,
                                initial_position=tuple(data.initial_position),
                                initial_covariance=(data.initial_variance,))
    if not cfg.companion_particles:
        raise SystemExit(f'{method}: no companion cloud (companion_particles 0)')
    mapper = OnlineMapper(cfg)
    truth = dict(zip(data.ping_ns.tolist(), data.truth))
    theta = np.asarray(data.seabed.theta, dtype=float)
    rows: list[tuple[float, ...]] = []

    def take(updates: list) -> None:
        if not updates:
            return
        mode = mapper.companion_mode()
        assert mode is not None
        st = mapper.stats()
        for u in updates:
            x = truth[u.stamp_ns]
            rows.append(((u.stamp_ns - surveys.START_NS) / NS_PER_S,
                         float(np.hypot(*(u.position - x))), float(np.hypot(*(mode.mean - x))),
                         mode.weight, math.sqrt(max(np.linalg.eigvalsh(mode.cov)[-1], 0.0)),
                         math.sqrt(max(np.linalg.eigvalsh(u.position_cov)[-1], 0.0)),
                         float(np.sum((u.theta - theta) ** 2)), st.recentres,
                         st.relocalizations))

    surveys.offer(mapper, data, take)
    names = ('t', 'error', 'mode_error', 'mode_weight', 'mode_std', 'std', 'theta_error',
             'recentres', 'relocalizations')
    return {n: np.array(c, dtype=float) for n, c in zip(names, zip(*rows))}


def table(s: dict[str, np.ndarray], width: float) -> list[str]:
    """The binned lines of the module docstring."""
    lines = ['      t, s  error  mode_error  mode_weight  mode_std    std  theta_err  '
             'recentres  relocalizations']
    t = s['t']
    for lo in np.arange(0.0, t[-1] + width, width):
        m = np.flatnonzero((t >= lo) & (t < lo + width))
        if not m.size:
            continue
        prev = m[0] - 1
        rec = s['recentres'][m[-1]] - (s['recentres'][prev] if prev >= 0 else 0.0)
        rel = s['relocalizations'][m[-1]] - (s['relocalizations'][prev] if prev >= 0 else 0.0)
        lines.append(f"{lo:10.0f} {s['error'][m].mean():6.2f} {s['mode_error'][m].mean():11.2f} "
                     f"{s['mode_weight'][m].mean():12.2f} {s['mode_std'][m].mean():9.2f} "
                     f"{s['std'][m].mean():6.2f} {s['theta_error'][m[-1]]:10.3g} "
                     f"{rec:10.0f} {rel:16.0f}")
    return lines


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    surveys.add_run_arguments(p, 'joint_margin_cloud')
    p.add_argument('--bin', type=float, default=30.0, help='seconds')
    a = p.parse_args(argv)
    print('\n'.join(table(series(a.generator, a.relief, a.seed, a.variant, a.method), a.bin)))
    return 0


if __name__ == '__main__':
    sys.exit(main())
