#!/usr/bin/env python3
"""What the health monitor sees of one survey of the survey bench, in time bins.

For one run of ``bench/surveys.py`` (the same generator, settings and message order), per bin
of ``--bin`` seconds: the raw position error (m, not folded), the position standard deviation
``√λmax(P)`` (m), the share of depths gated as outliers, the mean ``ν²`` of the depths inside
the gate (1 for a consistent filter), the mean normalized innovation ``ν̄`` (0 for a consistent
filter: a bias says the map's predicted depth is off), the RMS of the innovation ``e`` against
the RMS of its predicted standard deviation ``√s`` (m: the measured depths against the depths
the map predicts), the largest drift statistic ``dᵀS⁻¹d`` (docs/health.md §1), and the levels
and reason codes the monitor gave in the bin. The stretch at the end of a lost run during which
it is off (``final_off_s`` of its record) is marked ``*``::

    python bench/health_trace.py --generator A --relief medium --seed 7 --method joint_margin
    python bench/health_trace.py --generator B --relief mild --seed 10 --bin 20 --start 400

``--save FILE.npz`` keeps the per-update series (t, error, std, nu, gated, innovation,
innovation_var, level) for further reading.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Any, Sequence

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import surveys  # noqa: E402  (the bench's generators and settings)

from wiener_mapping.stream.health import LEVEL_NAMES  # noqa: E402
from wiener_mapping.stream.mapper import NS_PER_S, OnlineMapper  # noqa: E402


def series(generator: str, relief: str, seed: int, variant: str, method: str,
           overrides: dict[str, Any] | None = None) -> dict[str, np.ndarray]:
    """Per-update series of one run: ``t`` (s), ``error`` (raw, m), ``std`` (m), ``nu``,
    ``gated``, ``innovation`` (m), ``innovation_var`` (m²), ``level``, ``codes`` (object),
    ``drift``; fed exactly as :func:`surveys.run_one` feeds it."""
    data = surveys.GENERATE[generator]('lawnmower', relief, seed, variant)
    cfg = surveys.mapper_config(data.seabed, method, process_noise=data.process_noise,
                                initial_position=tuple(data.initial_position),
                                initial_covariance=(data.initial_variance,),
                                **(overrides or {}))
    mapper = OnlineMapper(cfg)
    truth = dict(zip(data.ping_ns.tolist(), data.truth))
    rows: list[tuple[Any, ...]] = []

    def take(updates: list) -> None:
        if not updates:
            return
        h = mapper.health()
        for u in updates:
            rows.append(((u.stamp_ns - surveys.START_NS) / NS_PER_S,
                         float(np.hypot(*(u.position - truth[u.stamp_ns]))),
                         math.sqrt(max(np.linalg.eigvalsh(u.position_cov)[-1], 0.0)),
                         u.normalized_innovation, not u.accepted, u.innovation,
                         u.innovation_var, h.level, ','.join(h.codes), h.drift))

    surveys.offer(mapper, data, take)
    cols = list(zip(*rows))
    names = ('t', 'error', 'std', 'nu', 'gated', 'innovation', 'innovation_var', 'level',
             'codes', 'drift')
    out = {n: np.array(c, dtype=object if n == 'codes' else float) for n, c in zip(names, cols)}
    out['gated'] = out['gated'].astype(bool)
    return out


def final_off(s: dict[str, np.ndarray]) -> float | None:
    """Start (s) of the final stretch more than the bench's lost distance off (the rule of
    ``surveys.run_one``), None if the run does not end off."""
    err = s['error']
    tail = max(1, len(err) // 10)
    on = np.flatnonzero(~(err > surveys.DIVERGED_M))
    off_from = (on[-1] + 1) if on.size else 0
    if off_from < len(err):
        return float(s['t'][off_from])
    if err[-tail:].mean() > surveys.DIVERGED_M:
        return float(s['t'][len(err) - tail])
    return None


def table(s: dict[str, np.ndarray], width: float, start: float = 0.0,
          stop: float = math.inf) -> list[str]:
    """The binned lines of the module docstring."""
    off = final_off(s)
    lines = [f'final stretch off from {off:.1f} s' if off is not None else 'does not end off',
             '      t, s  error    std  gated  nu2_in  nu_mean  rms_e / rms_sqrt_s   drift_max  '
             'levels  codes']
    t = s['t']
    edges = np.arange(max(start, 0.0), min(stop, t[-1]) + width, width)
    for lo in edges:
        m = (t >= lo) & (t < lo + width)
        if not m.any():
            continue
        inside = m & ~s['gated'] & np.isfinite(s['nu'])
        nu2 = float(np.mean(s['nu'][inside] ** 2)) if inside.any() else math.nan
        nu_mean = float(np.mean(s['nu'][inside])) if inside.any() else math.nan
        e = s['innovation'][m]
        v = s['innovation_var'][m]
        ok = np.isfinite(e) & np.isfinite(v)
        rms_e = float(np.sqrt(np.mean(e[ok] ** 2))) if ok.any() else math.nan
        rms_s = float(np.sqrt(np.mean(v[ok]))) if ok.any() else math.nan
        drift = s['drift'][m]
        dmax = float(np.nanmax(drift)) if np.isfinite(drift).any() else math.nan
        lv = s['level'][m].astype(int)
        levels = ''.join(LEVEL_NAMES[i][0] for i in sorted(set(lv.tolist())))
        codes = sorted({c for cs in s['codes'][m] for c in cs.split(',') if c})
        mark = '*' if off is not None and lo + width > off else ' '
        lines.append(f'{mark}{lo:8.1f}  {np.max(s["error"][m]):5.2f}  {np.median(s["std"][m]):5.2f}'
                     f'  {np.mean(s["gated"][m]):5.2f}  {nu2:6.2f}  {nu_mean:7.2f}  '
                     f'{rms_e:7.3f} / {rms_s:7.3f}  {dmax:10.3g}  {levels:6s}  {",".join(codes)}')
    return lines


def save(path: Path, s: dict[str, np.ndarray]) -> None:
    """Write the series of :func:`series` to ``path`` (.npz)."""
    np.savez_compressed(path, **{k: v.astype(str) if k == 'codes' else v for k, v in s.items()})


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    surveys.add_run_arguments(p, 'joint_margin')
    p.add_argument('--bin', type=float, default=10.0, help='seconds per line')
    p.add_argument('--start', type=float, default=0.0, help='s into the survey')
    p.add_argument('--stop', type=float, default=math.inf, help='s into the survey')
    p.add_argument('--save', type=Path, default=None, help='.npz of the per-update series')
    p.add_argument('--batch', type=Path, default=None, metavar='DIR',
                   help='instead: save the series of every run of --seeds seeds of '
                        '--generators x --reliefs into DIR (one .npz per run, existing kept)')
    p.add_argument('--generators', nargs='+', choices=surveys.GENERATORS, default=['A', 'B'])
    p.add_argument('--reliefs', nargs='+', choices=tuple(surveys.RELIEFS),
                   default=['mild', 'medium'])
    p.add_argument('--seeds', type=int, default=15, help='--batch: seeds first..n-1')
    p.add_argument('--first-seed', type=int, default=0)
    a = p.parse_args(argv)
    if a.batch is not None:
        a.batch.mkdir(parents=True, exist_ok=True)
        for g in a.generators:
            for rel in a.reliefs:
                for seed in range(a.first_seed, a.seeds):
                    out = a.batch / f'{a.method}_{a.variant}_{g}_{rel}_{seed}.npz'
                    if not out.exists():
                        # the levels without the consistency CUSUM, which
                        # bench/health_cusum.py replays on the innovations (no state changes)
                        save(out, series(g, rel, seed, a.variant, a.method,
                                         {'health_consistency_alpha': 0.0}))
                        print(out, flush=True)
        return 0
    s = series(a.generator, a.relief, a.seed, a.variant, a.method)
    if a.save is not None:
        save(a.save, s)
    for line in table(s, a.bin, a.start, a.stop):
        print(line)
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
