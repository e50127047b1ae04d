#!/usr/bin/env python3
"""Benchmark of offline mapping (``wiener-mapping map``): depth-velocity pairs per second.

Generates a simulated survey bag with ``--pairs`` depth-velocity pairs (the sim.yaml scenario:
lawnmower on the survey seabed, 10 Hz velocity and sonar, plus the ground-truth topics) in a
temporary directory, then times :func:`wiener_mapping.tools.offline.map_bag` on it with
``config/estimator.yaml`` (or ``--params``, and ``--filter``), end to end: bag decode, the estimator pipeline,
the estimates bag, map.nc, report.png and summary.json. The bag generation is not timed
(``--bag`` reuses a bag kept with ``--keep``).

Each run reports its wall time and CPU time (user + system; mapping runs in one process, so
on an idle machine the two are close); the load average is printed before the first and after
the last run, since other work on the machine lengthens the wall time.

Usage: ``python bench/offline_map.py [--pairs 100000] [--repeats 1] [--params FILE]
[--filter thesis|joint|rbpf] [--refine] [--keep DIR] [--bag DIR]``
"""

from __future__ import annotations

import os

# One BLAS thread unless the caller sets another count, as ``wiener-mapping map`` runs
# (wiener_mapping/tools/cli.py); set before numpy loads OpenBLAS. (On this bench two threads made no
# measurable difference: the filters' matrices are small.)
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')

import argparse
import dataclasses
import platform
import resource
import shutil
import tempfile
import time
from pathlib import Path

from wiener_mapping.stream.mapper import FILTERS
from wiener_mapping.tools.offline import OutputSettings, load_node_settings, map_bag
from wiener_mapping_sim.make_sample_bags import write_survey_bag

ROOT = Path(__file__).resolve().parents[1]

#: sim_node parameters of the benchmark survey (config/sim.yaml's scenario).
SURVEY = {'trajectory': 'lawnmower', 'seabed': 'survey', 'velocity_rate_hz': 10.0,
          'sonar_rate_hz': 10.0, 'seed': 0}


def _cpu(usage: resource.struct_rusage) -> float:
    return usage.ru_utime + usage.ru_stime


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--pairs', type=int, default=100_000,
                        help='depth-velocity pairs in the bag (default 100000)')
    parser.add_argument('--repeats', type=int, default=1, help='timed runs (default 1)')
    parser.add_argument('--params', type=Path, default=ROOT / 'config' / 'estimator.yaml',
                        help='estimator parameters (default config/estimator.yaml)')
    parser.add_argument('--filter', choices=FILTERS, default=None,
                        help='online filter instead of the one in --params')
    parser.add_argument('--refine', action='store_true', help='also refine (like --refine)')
    parser.add_argument('--keep', type=Path, default=None,
                        help='keep the bag and the last output under this directory')
    parser.add_argument('--bag', type=Path, default=None,
                        help='map this bag (e.g. DIR/survey from --keep) instead of a new one')
    args = parser.parse_args()

    work = Path(tempfile.mkdtemp(prefix='wm-offline-bench-'))
    try:
        if args.bag is not None:
            bag = args.bag
        else:
            bag = work / 'survey'
            t0 = time.perf_counter()
            # 10 Hz velocity and sonar: one ping per tick, ticks at t = 0 .. (pairs - 1) / 10 s
            made = write_survey_bag(bag, SURVEY, (args.pairs - 1) / 10.0)
            print(f'bag: {sum(made.counts.values())} messages ({made.size_bytes / 1e6:.1f} MB), '
                  f'generated in {time.perf_counter() - t0:.1f} s')
        settings, _ = load_node_settings(args.params)
        if args.filter is not None:
            settings = dataclasses.replace(
                settings, mapper=dataclasses.replace(settings.mapper, filter=args.filter))
        print(f'params: {args.params} (filter {settings.mapper.filter}); OPENBLAS_NUM_THREADS='
              f'{os.environ["OPENBLAS_NUM_THREADS"]}; load average {os.getloadavg()[0]:.1f}')
        runs: list[tuple[float, float]] = []
        summary: dict = {}
        for i in range(args.repeats):
            out = work / f'out{i}'
            cpu0 = resource.getrusage(resource.RUSAGE_SELF)
            t0 = time.perf_counter()
            summary = map_bag(bag, out, config=settings.mapper, refine=args.refine,
                              progress=False, output=OutputSettings.from_node(settings))
            wall = time.perf_counter() - t0
            cpu1 = resource.getrusage(resource.RUSAGE_SELF)
            runs.append((wall, _cpu(cpu1) - _cpu(cpu0)))
            pairs = summary['samples']
            print(f'run {i + 1}: {wall:.2f} s wall ({pairs / wall:,.0f} pairs/s), CPU '
                  f'{runs[-1][1]:.2f} s; load average {os.getloadavg()[0]:.1f}', flush=True)
            if i + 1 < args.repeats:
                shutil.rmtree(out)
        pairs = summary['samples']
        best, cpu = min(runs)
        est = sum(summary['estimates'].values())
        print(f'map_bag: {pairs} pairs in {best:.2f} s (best of {len(runs)}: '
              f'{", ".join(f"{r[0]:.2f}" for r in runs)} s) = {pairs / best:,.0f} pairs/s, '
              f'{best / pairs * 1e6:.1f} us/pair; {est} estimate messages written')
        print(f'CPU time of the best run: {cpu:.2f} s ({cpu / pairs * 1e6:.1f} us/pair)')
        gt = summary.get('ground_truth', {})
        print(f'theta error {gt.get("theta_error")}, final position error '
              f'{gt.get("final_position_error_m")} m')
        print(f'host: {platform.processor() or platform.machine()}, {os.cpu_count()} cores, '
              f'load average {os.getloadavg()[0]:.1f}, python {platform.python_version()}')
        if args.keep is not None:
            args.keep.mkdir(parents=True, exist_ok=True)
            if args.bag is None:
                shutil.move(str(bag), args.keep / 'survey')
            shutil.move(str(work / f'out{args.repeats - 1}'), args.keep / 'out')
    finally:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == '__main__':
    main()
