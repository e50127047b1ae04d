#!/usr/bin/env python3
"""Why the joint filter on real terrain is overconfident: one survey, the filter run directly
(docs/real_seabed.md §6.1).

The survey of ``bench/real_seabed.py`` (same terrain, seed, noise and settings from
``config/real_seabed.yaml``) goes ping by ping through
:class:`~wiener_mapping.filters.local.LocalJointFilter` without the mapper: the displacement
between pings is the dead reckoning of the velocity stream (zero-order hold), every ping that
was not dropped is one update. This reproduces the mapper's figures (the same filter, the same
integration) and lets the filter's own options vary, one at a time:

* ``--hysteresis H``: tiles leave the active set ``H`` tile widths beyond reach (a large value
  keeps every tile active: the dense joint filter over the whole map, no retirement);
* ``--jacobian-lag L``: the position's Jacobian from the map as it was ``L`` s ago (0: the
  current map, the filter before docs/real_seabed.md §6.2);
* ``--linearization``, ``--residual-std``, ``--measurement-variance``,
  ``--process-noise-scale`` (the filter's Q as a multiple of the simulated one), ``--gate``,
  ``--saturation``;
* ``--known``: the map fitted to the true terrain, prior variance 1e-6 m² (terrain-aided
  navigation against a perfect map, as the benchmark's ``known`` reference).

Printed (and appended to ``bench/results/real_seabed_diagnose.jsonl``): map RMSE over the box,
position RMSE, final error, median NEES, dead reckoning RMSE, RMS of the filter's ``√tr P``,
and with ``--trace`` one row per survey line (lines run along x, so x is along-track and y
cross-track; the lines are told apart by time, the plan's lines taking equal times): RMS error of the filter and of dead reckoning per axis and the filter's median
standard deviation per axis.

Usage::

    python bench/real_seabed_diagnose.py --terrain jacksboro_a --seed 0 --trace
    python bench/real_seabed_diagnose.py --terrain jacksboro_a --seed 0 --hysteresis 100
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
from typing import Any, Sequence

import numpy as np

from wiener_mapping.filters.base import FilterPrior
from wiener_mapping.filters.local import LINEARIZATIONS, LocalJointFilter

sys.path.insert(0, str(Path(__file__).resolve().parent))
import real_seabed as rs  # noqa: E402  (the benchmark's survey, settings and references)

RESULTS = rs.ROOT / 'bench' / 'results' / 'real_seabed_diagnose.jsonl'
#: Lines of the benchmark's lawnmower over the 60 m box (4 m apart).
LINES = int(round((rs.BOX[3] - rs.BOX[2]) / rs.LINE_SPACING)) + 1


def dead_reckoning(log: Any) -> np.ndarray:
    """Dead-reckoned position at every ping (integrated velocity, zero-order hold), m."""
    t = log.sonar_times
    k = np.minimum(np.floor(t / rs.VELOCITY_DT + 1e-9).astype(int), len(log.times) - 1)
    steps = np.vstack([np.zeros(2), np.cumsum(log.velocities * rs.VELOCITY_DT, axis=0)])
    return log.positions[0] + steps[k] + log.velocities[k] * (t - k * rs.VELOCITY_DT)[:, None]


def run(a: argparse.Namespace) -> dict[str, Any]:
    """One survey through the filter with the options of ``a``; the metrics (module docstring)."""
    seabed = rs.terrain(a.terrain, a.seed)
    log = rs.simulate(seabed, a.seed, duration=a.duration)
    cfg = rs.config('local')
    model = cfg.model
    theta, var = cfg.theta_prior
    if a.known:
        pts = rs.grid_points(rs.FIT_BOX)
        theta = rs.grid_ridge_fit(model, rs.FIT_BOX, seabed.depth(pts))
        var = np.full(model.size, 1e-6)
    residual = cfg.residual_std if a.residual_std is None else a.residual_std
    r = cfg.measurement_variance if a.measurement_variance is None else a.measurement_variance
    lag = cfg.jacobian_lag if a.jacobian_lag is None else a.jacobian_lag
    filt = LocalJointFilter(model, cfg.process_noise_matrix * a.process_noise_scale, r,
                            gate=(cfg.innovation_gate if a.gate is None else a.gate) or None,
                            saturation=(cfg.innovation_saturation if a.saturation is None
                                        else a.saturation) or None,
                            residual_std=residual, residual_length=cfg.residual_length,
                            linearization=a.linearization, hysteresis=a.hysteresis,
                            jacobian_lag=lag)
    state = filt.initial(FilterPrior(theta, var, cfg.initial_position_vector,
                                     cfg.initial_covariance_matrix))
    dr = dead_reckoning(log)
    good = np.flatnonzero(np.isfinite(log.sonar_depths))
    prev_t, prev_dr = 0.0, log.positions[0]
    est = np.empty((good.size, 2))
    cov = np.empty((good.size, 2, 2))
    cost = np.empty(good.size)
    for n, i in enumerate(good):
        state = filt.predict(state, dr[i] - prev_dr, log.sonar_times[i] - prev_t)
        prev_t, prev_dr = log.sonar_times[i], dr[i]
        t0 = time.perf_counter()
        state, _info = filt.update(state, float(log.sonar_depths[i]))
        cost[n] = time.perf_counter() - t0
        est[n], cov[n] = state.mean[:2], state.cov[:2, :2]
    true = log.sonar_positions[good]
    err = est - true
    err_dr = dr[good] - true
    dist = np.hypot(err[:, 0], err[:, 1])
    nees = np.einsum('ni,ni->n', err, np.linalg.solve(cov, err[:, :, None])[:, :, 0])
    pts = rs.grid_points()
    depth, _v = model.map_moments(pts, filt.map_blocks(state))
    run.last = (true, est, cov)  # type: ignore[attr-defined]  (for the tests)
    rec: dict[str, Any] = {
        'terrain': a.terrain, 'seed': a.seed, 'known': bool(a.known),
        'hysteresis': a.hysteresis, 'linearization': a.linearization, 'residual_std': residual,
        'measurement_variance': r, 'process_noise_scale': a.process_noise_scale,
        'gate': a.gate, 'saturation': a.saturation, 'jacobian_lag': lag,
        'map_rmse': float(np.sqrt(np.mean((depth - seabed.depth(pts)) ** 2))),
        'position_rmse': float(np.sqrt(np.mean(dist ** 2))), 'final_error': float(dist[-1]),
        'nees_median': float(np.median(nees)),
        'dr_rmse': float(np.sqrt(np.mean(np.sum(err_dr ** 2, axis=1)))),
        'std_rms': float(np.sqrt(np.mean(np.trace(cov, axis1=1, axis2=2)))),
        'us_median': 1e6 * float(np.median(cost)), 'load_average': os.getloadavg()[0],
    }
    if a.trace:
        # survey lines by time: the plan flies LINES lines of equal duration (turns included)
        t = log.sonar_times[good]
        line = np.minimum((t / (a.duration / LINES)).astype(int), LINES - 1) if \
            a.duration == rs.DURATION_S else np.zeros(t.size, dtype=int)
        rows = []
        for k in np.unique(line):
            s = line == k
            rows.append([int(k), int(s.sum())]
                        + np.sqrt(np.mean(err[s] ** 2, axis=0)).tolist()
                        + np.sqrt(np.mean(err_dr[s] ** 2, axis=0)).tolist()
                        + np.median(np.sqrt(np.diagonal(cov[s], axis1=1, axis2=2)),
                                    axis=0).tolist())
        rec['trace'] = rows
    return rec


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--terrain', default='jacksboro_a', choices=rs.TERRAINS)
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--known', action='store_true', help='the map known (module docstring)')
    p.add_argument('--hysteresis', type=float, default=0.5)
    p.add_argument('--jacobian-lag', type=float, default=None,
                   help='s: the position Jacobian from the map this old (0: the current map; '
                        'default: the file)')
    p.add_argument('--linearization', default='point', choices=LINEARIZATIONS)
    p.add_argument('--residual-std', type=float, default=None, help='m (default: the file)')
    p.add_argument('--measurement-variance', type=float, default=None,
                   help='m² (default: the simulated sonar variance)')
    p.add_argument('--process-noise-scale', type=float, default=1.0)
    p.add_argument('--gate', type=float, default=None,
                   help='innovation gate in σ (0 disables; default: the file)')
    p.add_argument('--saturation', type=float, default=None,
                   help='innovation saturation in σ (0 disables; default: the file)')
    p.add_argument('--trace', action='store_true', help='one row per survey line')
    p.add_argument('--duration', type=float, default=rs.DURATION_S,
                   help='simulated seconds (s; the survey plan is 900 s)')
    p.add_argument('--results', type=Path, default=RESULTS)
    a = p.parse_args(argv)
    rec = run(a)
    a.results.parent.mkdir(parents=True, exist_ok=True)
    with open(a.results, 'a', encoding='utf-8') as out:
        out.write(json.dumps(rec) + '\n')
    print(f'{a.terrain} seed {a.seed}: map {rec["map_rmse"]:.3f} m, position '
          f'{rec["position_rmse"]:.2f} m (DR {rec["dr_rmse"]:.2f}), final '
          f'{rec["final_error"]:.2f} m, NEES {rec["nees_median"]:.2f}, RMS √tr P '
          f'{rec["std_rms"]:.2f} m, {rec["us_median"]:.0f} µs/update median '
          f'(load {rec["load_average"]:.1f})')
    if a.trace:
        print('| line | updates | error x (along) | error y (cross) | DR x | DR y | std x | std y |')
        print('|---|---|---|---|---|---|---|---|')
        for row in rec['trace']:
            print(f'| {row[0]} | {row[1]} | ' + ' | '.join(f'{v:.2f}' for v in row[2:]) + ' |')
    return 0


if __name__ == '__main__':
    sys.exit(main())
