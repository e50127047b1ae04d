#!/usr/bin/env python3
"""The consistency CUSUM (docs/health.md §1) replayed on recorded survey runs.

Reads the per-update series that ``bench/health_trace.py --batch DIR`` wrote (one ``.npz`` per
run of ``bench/surveys.py``'s surveys: normalized innovation, gated, raw error, the level the
health monitor gave), feeds each run's normalized innovations through
:class:`~wiener_mapping.stream.health.ConsistencyCusum` (the monitor's own statistic) and
counts, with the ERROR level the monitor gave plus the CUSUM's alarm:

* lost runs (raw error over the last tenth > 1.5 m) flagged ERROR during their final stretch
  off (the rule of ``surveys.run_one``);
* runs never more than 1.5 m off flagged ERROR at some update (false ERROR);
* runs not lost that end at ERROR (their last update).

The level is a function of the innovations the pipeline already produced and changes no state,
so the replay gives the levels the pipeline would give with the CUSUM in the monitor. With
``--drift-pairs`` it is not exact: the series record the drift statistic after each update,
and a drift failure that starts a relocalization is cleared before it is recorded, so the
replay sees fewer drift failures than the monitor and its ERROR is a subset of the
pipeline's (docs/health.md §5.12 measures that setting through ``bench/surveys.py``)::

    python bench/health_trace.py --batch /tmp/series --method joint_margin --variant 5x --seeds 15
    python bench/health_trace.py --batch /tmp/series --method joint_margin --variant nominal --seeds 10
    python bench/health_cusum.py --series /tmp/series --methods joint_margin \\
        --results bench/results/surveys_consistency.jsonl

``--grid`` replays a list of alternatives ``p0,p1,kappa`` at the same false-alarm setting.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any, Sequence

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

import surveys  # noqa: E402  (DIVERGED_M)

from wiener_mapping.stream.health import (ERROR, ConsistencyCusum,  # noqa: E402
                                         HealthThresholds, drift_bound)


def replay(s: Any, p0: float, p1: float, kappa: float, alpha: float, horizon: int,
           warmup: int = 0, drift_pairs: int = 0, gate: float = 4.0) -> dict[str, Any]:
    """One run's counts (module docstring) with and without the CUSUM's ERROR; with
    ``drift_pairs`` the ERROR also asks for the recorded drift statistic above the monitor's
    default bound (:func:`~wiener_mapping.stream.health.drift_bound`)."""
    cusum = ConsistencyCusum(gate, p0, p1, kappa, alpha, horizon, warmup, drift_pairs)
    bound = drift_bound(HealthThresholds())
    drifting = np.nan_to_num(s['drift'], nan=-1.0) > bound
    alarm = np.array([cusum.add(float(nu), bool(d)) for nu, d in zip(s['nu'], drifting)])
    err = s['error']
    t = s['t']
    before = s['level'].astype(int) == ERROR
    after = before | alarm
    tail = max(1, len(err) // 10)
    final_raw = float(err[-tail:].mean())
    lost = final_raw > surveys.DIVERGED_M
    on = np.flatnonzero(~(err > surveys.DIVERGED_M))
    off_from = (on[-1] + 1) if on.size else 0
    ends_off = off_from < len(err)
    if not ends_off and lost:
        off_from, ends_off = len(err) - tail, True
    first_alarm = np.flatnonzero(alarm[off_from:]) if ends_off else np.array([], int)
    # alarm episodes (runs of consecutive alarmed updates) during which the raw error never
    # exceeded the lost distance: alarms on an estimate that was on the track
    edges = np.flatnonzero(np.diff(np.concatenate(([0], alarm.astype(np.int8), [0]))))
    episodes = list(zip(edges[::2], edges[1::2]))
    on_track = sum(1 for i, j in episodes if err[i:j].max() <= surveys.DIVERGED_M)
    return {
        'final_raw_error': final_raw, 'max_raw_error': float(err.max()), 'lost': bool(lost),
        'final_off_s': float(t[off_from]) if ends_off else None,
        'error_while_final_off_before': bool(ends_off and before[off_from:].any()),
        'error_while_final_off': bool(ends_off and after[off_from:].any()),
        # the share of the final stretch's updates at ERROR
        'off_error_share_before': float(before[off_from:].mean()) if ends_off else None,
        'off_error_share': float(after[off_from:].mean()) if ends_off else None,
        'cusum_delay_s': float(t[off_from + first_alarm[0]] - t[off_from])
        if first_alarm.size else None,
        'error_before': bool(before.any()), 'error': bool(after.any()),
        'final_error_before': bool(before[-1]), 'final_error': bool(after[-1]),
        'cusum_alarms': cusum.alarms, 'cusum_alarms_on_track': on_track,
        'cusum_share': float(alarm.mean()),
        **_stretch(s, off_from if ends_off else len(err)),
    }


def _stretch(s: Any, start: int) -> dict[str, Any]:
    """What the monitor saw during the final stretch off (from update ``start``): its length
    (s), the share of depths gated, the mean ``ν²`` inside the gate, the median position std
    (m), and the largest 50-pair gated share and mean ``ν²`` inside the gate in it."""
    if start >= len(s['t']):
        return {}
    gated = s['gated'][start:]
    nu = s['nu'][start:]
    inside = ~gated & np.isfinite(nu)
    nu2 = np.where(inside, nu * nu, 0.0)
    n = 50
    csum = np.concatenate(([0.0], np.cumsum(gated)))
    isum = np.concatenate(([0.0], np.cumsum(inside)))
    vsum = np.concatenate(([0.0], np.cumsum(nu2)))
    k = len(gated)
    w = min(n, k)
    win_gated = (csum[w:] - csum[:-w]) / w
    win_nis = (vsum[w:] - vsum[:-w]) / np.maximum(isum[w:] - isum[:-w], 1)
    return {'off_duration_s': float(s['t'][-1] - s['t'][start]),
            'off_gated_share': float(gated.mean()),
            'off_nis': float(nu2[inside].mean()) if inside.any() else math.nan,
            'off_std_median': float(np.median(s['std'][start:])),
            'off_window_gated_max': float(win_gated.max()),
            'off_window_nis_max': float(win_nis.max()),
            'off_codes': sorted({c for cs in s['codes'][start:] for c in str(cs).split(',') if c})}


def detail(rows: list[dict[str, Any]]) -> list[str]:
    """Markdown rows of the lost runs: their final stretch off and what the monitor saw."""
    out = ['| run | final raw error, m | off from, s (for s) | gated share off (max of 50) | '
           'ν² inside off (max of 50) | position std off, m | reasons off, without the CUSUM | '
           'ERROR off: before → with the CUSUM | CUSUM delay, s |', '|' + '---|' * 9]
    for r in sorted(rows, key=lambda r: (r['generator'], r['relief'], r['seed'])):
        if not r['lost']:
            continue
        d = r['cusum_delay_s']
        out.append(
            f'| {r["generator"]} {r["relief"]} {r["seed"]} | {r["final_raw_error"]:.2f} | '
            f'{r["final_off_s"]:.0f} ({r["off_duration_s"]:.0f}) | {r["off_gated_share"]:.2f} '
            f'({r["off_window_gated_max"]:.2f}) | {r["off_nis"]:.2f} ({r["off_window_nis_max"]:.2f})'
            f' | {r["off_std_median"]:.2f} | {", ".join(r["off_codes"]) or "–"} | '
            f'{"yes" if r["error_while_final_off_before"] else "no"} → '
            f'{"yes" if r["error_while_final_off"] else "no"} | '
            f'{"–" if d is None else f"{d:.1f}"} |')
    return out


def table(rows: list[dict[str, Any]]) -> list[str]:
    """Markdown rows per (method, variant) of the counts, before → with the CUSUM."""
    out = ['| method | variant | alternative p0, p1, κ | warm-up, pairs | bound h | with a drift '
           'failure within, pairs | runs | lost | lost flagged ERROR while '
           'off | never off | never off flagged ERROR | not lost, ERROR at the end | '
           'CUSUM delay after going off, s (median, max) | CUSUM alarms (of them on the track) | '
           'share of the lost runs\' final stretch at ERROR |',
           '|' + '---|' * 15]
    fields = ('method', 'variant', 'p0', 'p1', 'kappa', 'warmup', 'bound', 'drift_pairs')
    keys = sorted({tuple(r.get(f, 0) for f in fields) for r in rows})
    for m, v, p0, p1, k, w, h, dp in keys:
        rs = [r for r in rows if tuple(r.get(f, 0) for f in fields)
              == (m, v, p0, p1, k, w, h, dp)]
        lost = [r for r in rs if r['lost']]
        never = [r for r in rs if r['max_raw_error'] <= surveys.DIVERGED_M]
        good = [r for r in rs if not r['lost']]
        delays = [r['cusum_delay_s'] for r in lost if r['cusum_delay_s'] is not None]
        d = (f'{np.median(delays):.1f}, {max(delays):.1f}' if delays else '–')
        out.append(
            f'| {m} | {v} | {p0:g}, {p1:g}, {k:g} | {w} | {h:.1f} | {dp} | {len(rs)} | {len(lost)} | '
            f'{sum(r["error_while_final_off_before"] for r in lost)} → '
            f'**{sum(r["error_while_final_off"] for r in lost)}** of {len(lost)} | {len(never)} | '
            f'{sum(r["error_before"] for r in never)} → **{sum(r["error"] for r in never)}** | '
            f'{sum(r["final_error_before"] for r in good)} → {sum(r["final_error"] for r in good)}'
            f' of {len(good)} | {d} | {sum(r["cusum_alarms"] for r in rs)} '
            f'({sum(r["cusum_alarms_on_track"] for r in rs)}) | '
            f'{_mean(lost, "off_error_share_before")} → {_mean(lost, "off_error_share")} |')
    return out


def _mean(rows: list[dict[str, Any]], key: str) -> str:
    vals = [r[key] for r in rows if r.get(key) is not None]
    return f'{np.mean(vals):.2f}' if vals else '–'


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument('--series', type=Path, required=True, help='directory of health_trace.py')
    p.add_argument('--methods', nargs='+', default=['joint_margin'])
    p.add_argument('--variants', nargs='+', default=['5x', 'nominal'])
    p.add_argument('--alpha', type=float, nargs='+', default=[0.01],
                   help='false-alarm probabilities over --horizon (one replay each)')
    p.add_argument('--horizon', type=int, default=10_000)
    p.add_argument('--grid', nargs='+', default=['0.05,0.25,3'], metavar='P0,P1,KAPPA')
    p.add_argument('--warmups', nargs='+', type=int, default=[0], metavar='PAIRS')
    p.add_argument('--drift-pairs', nargs='+', type=int, default=[0], metavar='PAIRS',
                   help='ERROR also asks for a drift failure within PAIRS (0: not asked)')
    p.add_argument('--results', type=Path, default=None, help='JSONL the per-run rows go to')
    p.add_argument('--detail', action='store_true', help='also a row per lost run')
    p.add_argument('--seed-range', nargs=2, type=int, default=(0, 10**9), metavar=('FIRST', 'END'),
                   help='only seeds FIRST..END-1')
    a = p.parse_args(argv)
    rows = []
    for alt, warmup, alpha, dp in ((g, w, x, d) for g in a.grid for w in a.warmups
                                   for x in a.alpha for d in a.drift_pairs):
        p0, p1, kappa = (float(x) for x in alt.split(','))
        for m in a.methods:
            for v in a.variants:
                for f in sorted(a.series.glob(f'{m}_{v}_*.npz')):
                    _, _, g, rel, seed = f.stem.rsplit('_', 4)
                    if not a.seed_range[0] <= int(seed) < a.seed_range[1]:
                        continue
                    with np.load(f) as s:
                        r = replay(s, p0, p1, kappa, alpha, a.horizon, warmup, dp)
                    rows.append({'generator': g, 'variant': v, 'survey': 'lawnmower',
                                 'relief': rel, 'seed': int(seed), 'method': m, 'p0': p0,
                                 'p1': p1, 'kappa': kappa, 'warmup': warmup,
                                 'drift_pairs': dp, 'alpha': alpha,
                                 'horizon': a.horizon, 'bound': -math.log(alpha / a.horizon),
                                 **r})
    for line in table(rows):
        print(line)
    if a.detail:
        print()
        for line in detail(rows):
            print(line)
    if a.results is not None:
        with a.results.open('a') as fh:
            for r in rows:
                fh.write(json.dumps(r) + '\n')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
