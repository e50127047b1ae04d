"""CPU time of a 128-beam ping at the 6 / 4 / 3 m lattices, with and without the blur, for
several revisions of the package, interleaved (docs/multibeam.md §15.1).

Each revision (a git revision of this repository, or ``.`` for the working tree) is exported
with ``git archive`` (or copied) into a temporary folder; every measurement is a fresh process that imports
the package from there and times it with this tree's ``bench/real_seabed.py beams --timing``
harness (:func:`real_seabed.time_ping`: the jacksboro_a state after a minute, 200 pings, CPU
time of the process). The settings of docs/multibeam.md §14.2 (``residual_std`` 1 m,
``seabed_length_scale`` 6 m). The revisions run one after the other for each setting, and the
whole table ``--rounds`` times, so that every revision sees the same load; the table gives the
best CPU time of any ping and the lowest of the rounds' medians, with the load average seen.
Run it with ``OMP_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1`` (single-threaded BLAS)::

    python bench/ping_cost.py 59604cd . --rounds 2

With ``--equal`` it checks instead that two revisions give the same pings: the first records
every 7th ping update of 120 s of 128-beam surveys (jacksboro_a at Λ = 4 m with the blur,
topobathy at 6 m, fractal at 3 m with the blur), its input state and its result; the second
recomputes them from the same inputs and prints the largest difference relative to each
array's largest entry (means, covariances, innovations and their variances), and whether
every covariance it gives is exactly symmetric::

    python bench/ping_cost.py 59604cd . --equal
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any, Sequence

ROOT = Path(__file__).resolve().parents[1]
LATTICES = (0.0, 4.0, 3.0)

EQUAL_CASES = (('jacksboro_a', 4.0, True), ('topobathy', 0.0, False), ('fractal', 3.0, True))

#: Records (``record``) or recomputes (``check``) the pings of one case (``--equal``).
EQUAL_CHILD = r'''
import copyreg, pickle, sys, types
sys.path.insert(0, sys.argv[1])
sys.path.insert(0, sys.argv[2])
import numpy as np
import real_seabed as rs
from wiener_mapping.filters.local import LocalJointFilter

def _proxy(d):
    return types.MappingProxyType(d)

copyreg.pickle(types.MappingProxyType, lambda mp: (_proxy, (dict(mp),)))
mode, path, terrain = sys.argv[3], sys.argv[4], sys.argv[5]
extra = {'residual_std': 1.0, 'seabed_length_scale': 6.0,
         'seabed_lattice_scale': float(sys.argv[6]), 'jacobian_blur': sys.argv[7] == '1'}
if mode == 'record':
    rec, seen, orig = [], [0], LocalJointFilter.update_points

    def wrap(self, state, *a, **k):
        res = orig(self, state, *a, **k)
        seen[0] += 1
        if seen[0] % 7 == 0:
            rec.append((state, a, k, res, self._prior_mean, self._prior_var))
        return res
    LocalJointFilter.update_points = wrap
    rs.BEAMS_DURATION_S = 120.0
    rs.run_beams(terrain, 0, 128, 'local', **extra)
    with open(path, 'wb') as fh:
        pickle.dump(rec, fh)
else:
    with open(path, 'rb') as fh:
        rec = pickle.load(fh)
    filt = rs.OnlineMapper(rs.config('local', **extra))._filter
    worst, symmetric = 0.0, True
    for state, a, k, (st0, info0), pm, pv in rec:
        filt._prior_mean, filt._prior_var = pm, pv
        st1, info1 = filt.update_points(state, *a, **k)
        for x0, x1 in ((st0.mean, st1.mean), (st0.cov, st1.cov),
                       (info0.innovation, info1.innovation),
                       (info0.innovation_var, info1.innovation_var)):
            worst = max(worst, float(np.abs(x1 - x0).max() / np.abs(x0).max()))
        assert np.array_equal(st0.features, st1.features)
        assert np.array_equal(info0.accepted, info1.accepted)
        symmetric &= bool(np.array_equal(st1.cov, st1.cov.T))
    print(f'{terrain}, lattice {float(sys.argv[6]) or 6:g} m, blur {sys.argv[7] == "1"}: '
          f'{len(rec)} pings, largest relative difference {worst:.1e}, '
          f'exactly symmetric: {symmetric}')
'''

CHILD = r'''
import json, sys
sys.path.insert(0, sys.argv[1])
sys.path.insert(0, sys.argv[2])
import real_seabed as rs
t = rs.time_ping(128, method='local', residual_std=1.0, seabed_length_scale=6.0,
                 seabed_lattice_scale=float(sys.argv[3]), jacobian_blur=sys.argv[4] == '1')
t['package'] = __import__('wiener_mapping').__file__
print(json.dumps(t))
'''


def export(rev: str, into: Path) -> Path:
    """The package of revision ``rev`` (``.``: the working tree, copied, so that editing it
    during a run changes nothing) as a folder holding it."""
    into.mkdir(parents=True, exist_ok=True)
    if rev == '.':
        shutil.copytree(ROOT / 'wiener_mapping', into / 'wiener_mapping',
                        ignore=shutil.ignore_patterns('__pycache__'))
        return into
    data = subprocess.run(['git', '-C', str(ROOT), 'archive', rev, 'wiener_mapping'],
                          check=True, capture_output=True).stdout
    subprocess.run(['tar', '-x', '-C', str(into)], input=data, check=True)
    return into


def measure(tree: Path, lattice: float, blur: bool, nice: int) -> dict[str, Any]:
    """One ``time_ping`` record of the package in ``tree``."""
    env = {**os.environ, 'OMP_NUM_THREADS': '1', 'OPENBLAS_NUM_THREADS': '1'}
    out = subprocess.run(['nice', '-n', str(nice), sys.executable, '-c', CHILD, str(tree),
                          str(ROOT / 'bench'), str(lattice), '1' if blur else '0'],
                         check=True, capture_output=True, text=True, env=env)
    rec = json.loads(out.stdout.strip().splitlines()[-1])
    if not rec['package'].startswith(str(tree)):
        msg = f'imported {rec["package"]}, not the package in {tree}'
        raise RuntimeError(msg)
    return rec


def equal(trees: dict[str, Path], tmp: Path, nice: int) -> int:
    """``--equal``: the first revision's pings recomputed by the second."""
    (_a, first), (_b, second) = list(trees.items())[:2]
    env = {**os.environ, 'OMP_NUM_THREADS': '1', 'OPENBLAS_NUM_THREADS': '1'}
    for terrain, lattice, blur in EQUAL_CASES:
        path = str(tmp / f'{terrain}.pkl')
        for mode, tree in (('record', first), ('check', second)):
            out = subprocess.run(['nice', '-n', str(nice), sys.executable, '-c', EQUAL_CHILD,
                                  str(tree), str(ROOT / 'bench'), mode, path, terrain,
                                  str(lattice), '1' if blur else '0'],
                                 check=True, capture_output=True, text=True, env=env)
        print(out.stdout.strip(), flush=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('revisions', nargs='+', help='git revisions; "." for the working tree')
    p.add_argument('--rounds', type=int, default=2)
    p.add_argument('--nice', type=int, default=15)
    p.add_argument('--equal', action='store_true',
                   help='check that the second revision gives the first one\'s pings')
    a = p.parse_args(argv)
    res: dict[tuple[float, bool, str], list[dict[str, Any]]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        trees = {rev: export(rev, Path(tmp) / f'rev{i}') for i, rev in enumerate(a.revisions)}
        if a.equal:
            return equal(trees, Path(tmp), a.nice)
        for rnd in range(a.rounds):
            for lat in LATTICES:
                for blur in (False, True):
                    for rev, tree in trees.items():
                        t = measure(tree, lat, blur, a.nice)
                        res.setdefault((lat, blur, rev), []).append(t)
                        print(f'round {rnd}, lattice {lat or 6:g} m, blur {blur}, {rev}: CPU best '
                              f'{t["cpu_best_ms"]:.2f} ms, median {t["cpu_median_ms"]:.2f} ms, '
                              f'{t["active"]} active, load {t["load_average"]:.2f}',
                              file=sys.stderr, flush=True)
    print('| lattice | blur | ' + ' | '.join(f'{r}: CPU best / median, ms' for r in a.revisions)
          + ' | load average |')
    print('|---|---|' + '---|' * len(a.revisions) + '---|')
    for lat in LATTICES:
        for blur in (False, True):
            cells, loads = [], []
            for rev in a.revisions:
                g = res[(lat, blur, rev)]
                cells.append(f'{min(x["cpu_best_ms"] for x in g):.2f} / '
                             f'{min(x["cpu_median_ms"] for x in g):.2f}')
                loads += [x['load_average'] for x in g]
            print(f'| {lat or 6:g} m | {"on" if blur else "off"} | ' + ' | '.join(cells)
                  + f' | {min(loads):.1f}–{max(loads):.1f} |')
    return 0


if __name__ == '__main__':
    sys.exit(main())
