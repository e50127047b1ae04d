#!/usr/bin/env python3
"""Survey benchmark: does each online filter keep the vehicle localized on realistic surveys?

Every run simulates a survey with :class:`~wiener_mapping_sim.trajectories.SurveySimulator`
(10 Hz velocity, 5 Hz sonar with stamp jitter, dropouts and outliers, process noise on the true
track) and feeds it, message by message, through :class:`~wiener_mapping.stream.mapper.OnlineMapper`
— the code ``estimator_node`` runs — with the chosen ``filter``. Scenarios:

* surveys: ``lawnmower`` (600 s, 30 m legs 2.3 m apart, 1 m/s) and ``multisine`` (the thesis's
  online input, docs/model.md §6, up to 22.5 m/s);
* seabed relief: ``mild`` (θₙ ∈ [0.2, 0.8] m), ``medium`` ([0.5, 2]) and ``thesis`` ([2, 8]) on
  the thesis frequencies, mean depth 40 m (60 m and 180 m for the larger reliefs so every range
  stays positive), prior box θ₀ ± 5 m and θₙ ∈ relief;
* methods: ``thesis`` (Algorithm 6 with the node's 4σ gate), ``joint_gate`` (docs/model.md §8 with the
  4σ gate), ``joint`` (docs/model.md §8 with 2σ innovation saturation: the node's default;
  ``joint_sat3`` with 3σ),
  ``rbpf`` (Rao-Blackwellized particle filter, 200 particles; ``rbpf500`` with 500).

Measured per run (docs/model.md §7): final ``‖θ − θ̂‖²`` (the thesis's measure); position RMSE over all
updates with errors folded modulo the seabed's period lattice (10 m × 6 m: a slip by a whole
period fits the depths equally well); the mean folded error over the last 10 % of updates; the
fraction of updates whose folded error lies inside the filter's 3σ ellipse (χ²₂ ≤ 11.83); the
dead-reckoning RMSE (integrated velocity only) for reference; filter µs per update (from
``MapperStats.filter_seconds``) and pipeline µs per update. A run **diverged** when its final
error (last 10 %) exceeds :data:`DIVERGED_M` metres: a quarter of the lattice diagonal, well
above any tracking error and below the 2.4 m that a uniformly wrong position would average.

Results are appended per run to ``bench/results/surveys.jsonl``; reruns skip what is there.

Usage::

    python bench/surveys.py run --seeds 20 --nice 19
    python bench/surveys.py run --surveys lawnmower --reliefs mild --methods joint --seeds 3
    python bench/surveys.py summary            # Markdown table + docs/figures/robustness.png
    python bench/surveys.py timing --seeds 3   # µs per update, one process (idle machine)
"""

from __future__ import annotations

import os

for _var in ('OMP_NUM_THREADS', 'OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS'):
    os.environ.setdefault(_var, '1')

import argparse
import json
import math
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from tqdm import tqdm

from wiener_mapping.metrics import CHI2_2_3SIGMA, theta_error, track_errors
from wiener_mapping.stream.mapper import NS_PER_S, MapperConfig, OnlineMapper
from wiener_mapping.tools.executor import run_tasks
from wiener_mapping_sim.trajectories import (LawnmowerVelocity, MultisineVelocity, Seabed,
                                             SurveySimulator, VelocityProfile)

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / 'bench' / 'results' / 'surveys.jsonl'
FIGURE = ROOT / 'docs' / 'figures' / 'robustness.png'
TIMING = ROOT / 'bench' / 'results' / 'surveys_timing.jsonl'

SURVEYS = ('lawnmower', 'multisine')
RELIEFS = {'mild': (0.2, 0.8), 'medium': (0.5, 2.0), 'thesis': (2.0, 8.0)}
MEAN_DEPTH = {'mild': 40.0, 'medium': 60.0, 'thesis': 180.0}
METHODS: dict[str, dict[str, Any]] = {
    'thesis': {'filter': 'thesis'},
    'joint': {'filter': 'joint', 'innovation_saturation': 2.0},
    'joint_sat3': {'filter': 'joint', 'innovation_saturation': 3.0},
    'joint_gate': {'filter': 'joint', 'innovation_saturation': 0.0},
    # the saturation sweep of docs/robustness.md
    'joint_sat1': {'filter': 'joint', 'innovation_saturation': 1.0},
    'joint_sat1.5': {'filter': 'joint', 'innovation_saturation': 1.5},
    'joint_sat2.5': {'filter': 'joint', 'innovation_saturation': 2.5},
    'joint_sat4': {'filter': 'joint', 'innovation_saturation': 4.0},
    'rbpf': {'filter': 'rbpf', 'rbpf_particles': 200},
    'rbpf500': {'filter': 'rbpf', 'rbpf_particles': 500},
}
DEFAULT_METHODS = ('thesis', 'joint_gate', 'joint', 'rbpf')

#: Survey settings (the simulator's and the mapper's).
DURATION_S = 600.0
VELOCITY_DT = 0.1
SONAR_HZ = 5.0
SONAR_VARIANCE = 0.01            # σv², m²
PROCESS_NOISE = 0.01             # q, m²/s (dead reckoning drifts ≈ 2.4 m per axis in 600 s)
JITTER_S = 0.02
DROPOUT = 0.05
OUTLIER = 0.02
OUTLIER_M = 5.0
START_NS = NS_PER_S              # stamps must be positive
DIVERGED_M = 1.5


def velocity_profile(survey: str) -> VelocityProfile:
    """The velocity of a ``survey`` kind (module docstring)."""
    if survey == 'lawnmower':
        return LawnmowerVelocity(leg_length=30.0, leg_spacing=2.3, n_legs=10, speed=1.0)
    if survey == 'multisine':
        return MultisineVelocity()
    msg = f'unknown survey {survey!r}'
    raise ValueError(msg)


def run_one(survey: str, relief: str, seed: int, method: str) -> dict[str, Any]:
    """Simulate one survey, run ``method`` through the pipeline and measure it."""
    seabed = Seabed.survey(seed=seed, mean_depth=MEAN_DEPTH[relief], relief=RELIEFS[relief])
    sim = SurveySimulator(velocity_profile(survey), seabed, dt=VELOCITY_DT,
                          process_noise_density=PROCESS_NOISE, sonar_rate_hz=SONAR_HZ,
                          sonar_variance=SONAR_VARIANCE, sonar_jitter=JITTER_S,
                          dropout_probability=DROPOUT, outlier_probability=OUTLIER,
                          outlier_magnitude=OUTLIER_M, seed=seed)
    log = sim.run(round(DURATION_S / VELOCITY_DT) + 1)
    prior = seabed.prior
    assert prior is not None
    cfg = MapperConfig(prior_lower=tuple(prior.lower), prior_upper=tuple(prior.upper),
                       measurement_variance=SONAR_VARIANCE, process_noise=PROCESS_NOISE,
                       velocity_min_period=0.9 * VELOCITY_DT,
                       depth_min_period=0.9 * (1.0 / SONAR_HZ - 2.0 * JITTER_S),
                       **METHODS[method])
    mapper = OnlineMapper(cfg)
    ping_ns = START_NS + np.round(log.sonar_times * NS_PER_S).astype(np.int64)
    tick_ns = START_NS + np.round(log.times * NS_PER_S).astype(np.int64)
    truth = dict(zip(ping_ns.tolist(), log.sonar_positions))
    updates = []
    j, n_ping = 0, len(ping_ns)
    t0 = time.perf_counter()
    for k, stamp in enumerate(tick_ns.tolist()):
        # a ping at or before this tick arrives before the tick's velocity sample
        while j < n_ping and ping_ns[j] <= stamp:
            updates += mapper.add_depth(int(ping_ns[j]), float(log.sonar_depths[j]), 0.0,
                                        0.1, 1000.0)
            j += 1
        vx, vy = log.velocities[k]
        updates += mapper.add_velocity(stamp, float(vx), float(vy))
    wall = time.perf_counter() - t0
    stats = mapper.stats()
    stamps = np.array([u.stamp_ns for u in updates], dtype=np.int64)
    errors = track_errors(stamps, np.array([u.position for u in updates]), ping_ns,
                          log.sonar_positions, model=seabed.basis,
                          covariances=np.array([u.position_cov for u in updates]))
    dist = np.hypot(errors.wrapped[:, 0], errors.wrapped[:, 1])
    tail = dist[-max(1, len(dist) // 10):]
    nees = errors.nees
    true = np.array([truth[u.stamp_ns] for u in updates])
    dead = np.cumsum([u.displacement for u in updates], axis=0) - true
    th = updates[-1].theta
    final = float(tail.mean())
    return {
        'survey': survey, 'relief': relief, 'seed': seed, 'method': method,
        'settings': METHODS[method],
        'theta_error': float(theta_error(seabed.theta, th)),
        'position_rmse': float(np.sqrt(np.mean(dist ** 2))),
        'final_position_error': final,
        'diverged': bool(not math.isfinite(final) or final > DIVERGED_M),
        'within_3sigma': float(np.mean(nees <= CHI2_2_3SIGMA)),
        'dead_reckoning_rmse': float(np.sqrt(np.mean(np.sum(dead ** 2, axis=1)))),
        'updates': stats.updates, 'accepted': stats.accepted, 'outliers': stats.outliers,
        'numerical': stats.numerical, 'true_outliers': int(log.sonar_outliers.sum()),
        'filter_us': 1e6 * stats.filter_seconds / max(stats.updates, 1),
        'pipeline_us': 1e6 * wall / max(stats.updates, 1),
    }


def _key(r: dict[str, Any]) -> tuple[Any, ...]:
    return (r['survey'], r['relief'], int(r['seed']), r['method'],
            json.dumps(r['settings'], sort_keys=True))


def load(path: Path = RESULTS) -> list[dict[str, Any]]:
    """All run records in ``path`` (a missing file is empty; a torn last line is skipped)."""
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def _run_task(task: tuple[str, str, int, str]) -> dict[str, Any]:
    return run_one(*task)


def cmd_run(a: argparse.Namespace) -> int:
    done = {_key(r) for r in load(a.results)}
    tasks = [(s, rel, seed, m) for s in a.surveys for rel in a.reliefs
             for m in a.methods for seed in range(a.seeds)
             if (s, rel, seed, m, json.dumps(METHODS[m], sort_keys=True)) not in done]
    print(f'{len(tasks)} runs to do ({len(done)} already in {a.results})', file=sys.stderr)
    a.results.parent.mkdir(parents=True, exist_ok=True)
    failures = 0
    with open(a.results, 'a', encoding='utf-8') as out:
        for done in tqdm(run_tasks(_run_task, tasks, workers=a.workers, scheduler=a.scheduler,
                                   nice=a.nice), total=len(tasks), disable=a.quiet):
            if done.error is not None:   # report and keep going; the run stays to do
                failures += 1
                print(f'error: {done.task}: {done.error!r}', file=sys.stderr)
                continue
            out.write(json.dumps(done.result) + '\n')
            out.flush()
    if failures:
        return 1
    return 0


def _median(values: Sequence[float]) -> float:
    return float(np.median(values)) if len(values) else math.nan


def summary_table(records: list[dict[str, Any]]) -> str:
    """Markdown table: one row per (survey, relief, method), medians over seeds."""
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in records:
        groups[(r['survey'], r['relief'], r['method'])].append(r)
    order = {name: i for i, name in enumerate((*SURVEYS, *RELIEFS, *METHODS))}
    lines = ['| survey | relief | method | runs | θ error (median) | θ error Q1–Q3 | '
             'position RMSE, m (median) | final error, m (median) | diverged | within 3σ | '
             'dead reckoning RMSE, m | filter µs/update | pipeline µs/update |',
             '|' + '---|' * 13]
    for key in sorted(groups, key=lambda k: tuple(order.get(x, 99) for x in k)):
        g = groups[key]
        te = [r['theta_error'] for r in g]
        q1, q3 = np.percentile(te, [25, 75])
        div = sum(r['diverged'] for r in g)
        lines.append(
            f'| {key[0]} | {key[1]} | {key[2]} | {len(g)} | {_median(te):.3g} | '
            f'{q1:.3g}–{q3:.3g} | {_median([r["position_rmse"] for r in g]):.3g} | '
            f'{_median([r["final_position_error"] for r in g]):.3g} | '
            f'{div} ({100 * div / len(g):.0f} %) | '
            f'{100 * _median([r["within_3sigma"] for r in g]):.0f} % | '
            f'{_median([r["dead_reckoning_rmse"] for r in g]):.2f} | '
            f'{_median([r["filter_us"] for r in g]):.0f} | '
            f'{_median([r["pipeline_us"] for r in g]):.0f} |')
    return '\n'.join(lines)


def make_figure(records: list[dict[str, Any]], path: Path) -> None:
    """Box plots of position RMSE and θ error per method, one column per scenario."""
    import matplotlib  # noqa: PLC0415  (only the summary needs it)
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt  # noqa: PLC0415

    scen = [(s, r) for s in SURVEYS for r in RELIEFS
            if any(x['survey'] == s and x['relief'] == r for x in records)]
    methods = [m for m in METHODS if any(x['method'] == m for x in records)]
    fig, axes = plt.subplots(2, len(scen), figsize=(3.2 * len(scen), 6), squeeze=False)
    for col, (s, rel) in enumerate(scen):
        for row, (field, label) in enumerate((('position_rmse', 'position RMSE mod lattice (m)'),
                                              ('theta_error', '‖θ − θ̂‖²'))):
            ax = axes[row][col]
            here = [m for m in methods if any((x['survey'], x['relief'], x['method'])
                                              == (s, rel, m) for x in records)]
            data = [[x[field] for x in records if (x['survey'], x['relief'], x['method'])
                     == (s, rel, m)] for m in here]
            ax.boxplot(data, tick_labels=here, whis=(5, 95), showfliers=True)
            ax.tick_params(axis='x', rotation=60)
            ax.set_yscale('log')
            if row == 0:
                ax.set_title(f'{s}, {rel} relief')
                ax.axhline(0.5, color='tab:green', lw=0.8, ls='--')
            if col == 0:
                ax.set_ylabel(label)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def cmd_summary(a: argparse.Namespace) -> int:
    records = [r for r in load(a.results)
               if (a.seeds is None or r['seed'] < a.seeds)
               and (not a.methods or r['method'] in a.methods)
               and (not a.surveys or r['survey'] in a.surveys)
               and (not a.reliefs or r['relief'] in a.reliefs)]
    if not records:
        print(f'no results in {a.results}', file=sys.stderr)
        return 1
    print(summary_table(records))
    if not a.no_figure:
        make_figure(records, a.figure)
        print(f'\nfigure: {a.figure.relative_to(ROOT) if a.figure.is_relative_to(ROOT) else a.figure}')
    return 0


def cmd_timing(a: argparse.Namespace) -> int:
    """Cost per update, one process, runs in sequence (run it on an otherwise idle machine)."""
    rows = []
    for m in a.methods:
        runs = [run_one(a.survey, a.relief, seed, m) for seed in range(a.seeds)]
        row = {'method': m, 'survey': a.survey, 'relief': a.relief, 'runs': a.seeds,
               'updates': int(sum(r['updates'] for r in runs)),
               'filter_us': float(np.median([r['filter_us'] for r in runs])),
               'pipeline_us': float(np.median([r['pipeline_us'] for r in runs])),
               'load_average': os.getloadavg()[0], 'cpus': os.cpu_count()}
        rows.append(row)
        print(f"{m:10s} filter {row['filter_us']:7.1f} µs/update, pipeline "
              f"{row['pipeline_us']:7.1f} µs/update (median of {a.seeds} runs, load "
              f"{row['load_average']:.2f})", flush=True)
    if a.output:
        a.output.parent.mkdir(parents=True, exist_ok=True)
        with open(a.output, 'a', encoding='utf-8') as out:
            for row in rows:
                out.write(json.dumps(row) + '\n')
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    sub = p.add_subparsers(dest='command', required=True)
    r = sub.add_parser('run', help='run the survey benchmark (resumable)',
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    r.add_argument('--surveys', nargs='+', choices=SURVEYS, default=list(SURVEYS))
    r.add_argument('--reliefs', nargs='+', choices=tuple(RELIEFS), default=list(RELIEFS))
    r.add_argument('--methods', nargs='+', choices=tuple(METHODS), default=list(DEFAULT_METHODS))
    r.add_argument('--seeds', type=int, default=20, help='seeds 0..n-1 per scenario')
    r.add_argument('--workers', type=int, default=2)
    r.add_argument('--nice', type=int, default=0, help='niceness increment of the workers')
    r.add_argument('--scheduler', default=None, metavar='ADDRESS',
                   help='run on a dask.distributed cluster (tcp://host:8786) instead of local '
                        'worker processes')
    r.add_argument('--quiet', action='store_true', help='no progress bar')
    r.add_argument('--results', type=Path, default=RESULTS)
    r.set_defaults(func=cmd_run)
    t = sub.add_parser('timing', help='cost per update of each method, runs in sequence',
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    t.add_argument('--methods', nargs='+', choices=tuple(METHODS), default=list(DEFAULT_METHODS))
    t.add_argument('--survey', choices=SURVEYS, default='lawnmower')
    t.add_argument('--relief', choices=tuple(RELIEFS), default='mild')
    t.add_argument('--seeds', type=int, default=3)
    t.add_argument('--output', type=Path, default=TIMING, help='JSONL file the rows are appended to')
    t.set_defaults(func=cmd_timing)
    s = sub.add_parser('summary', help='table and figure from the results',
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument('--results', type=Path, default=RESULTS)
    s.add_argument('--figure', type=Path, default=FIGURE)
    s.add_argument('--no-figure', action='store_true')
    s.add_argument('--seeds', type=int, default=None, help='only seeds below this (paired subsets)')
    s.add_argument('--methods', nargs='+', default=None, help='only these methods')
    s.add_argument('--surveys', nargs='+', default=None, help='only these surveys')
    s.add_argument('--reliefs', nargs='+', default=None, help='only these reliefs')
    s.set_defaults(func=cmd_summary)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    return int(a.func(a))


if __name__ == '__main__':
    sys.exit(main())
