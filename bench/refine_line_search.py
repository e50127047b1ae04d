#!/usr/bin/env python3
"""Why the local refinement's line search fails: the MAP cost along the Gauss–Newton step.

Refines one cached multibeam survey of ``bench/refine.py beams`` (its online run and window,
``bench/results/cache/``) as ``~/refine`` does, and at the first iteration where no fraction
of the step down to 1/16 decreases the cost, evaluates the cost ``J(u + αδu, θ + αδθ)`` on a
grid of fractions α (the step's prior, map-prior and depth parts separately), with the bumps'
support cut at ``SUPPORT_WIDTHS`` widths as the refinement has it and, for comparison, with
the support widened (``--widths``), the step recomputed there; and the cost with the support
held at α = 0's pairs (smooth along the step; docs/refinement.md §11.3). Also
counts the (beam, bump) pairs that enter or leave the support between α = 0 and α (the
cut's jumps).

    nice -n 10 python bench/refine_line_search.py --terrain jacksboro_a --seed 0 --duration 120
    nice -n 10 python bench/refine_line_search.py --terrain fractal --seed 2

Records in ``bench/results/refine_line_search.jsonl``, one per (survey, support width).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import refine as rb  # noqa: E402  (the refine bench: cached online runs)

import wiener_mapping.batch.local_map as lm  # noqa: E402
from wiener_mapping.stream.refine_window import run_task  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / 'bench' / 'results' / 'refine_line_search.jsonl'

#: Fractions of the step evaluated: the line search's own, then finer and smaller ones.
ALPHAS = tuple(sorted({*(2.0 ** -k for k in range(0, 21)), *np.linspace(0.02, 1.0, 50).tolist()}))


def _pairs(design: lm._Design) -> set[tuple[int, int]]:
    """The (beam, bump) pairs within the support at the design's point."""
    r, c = design._pairs[:2]                                               # noqa: SLF001
    return set(zip(r.tolist(), c.tolist()))


def probe(args: tuple, out: tuple, widths: float, base: float) -> dict[str, Any]:
    """The cost along the Gauss–Newton step at the point ``out`` of ``_gauss_newton(*args)``,
    with the support cut at ``widths`` (the step recomputed with that support)."""
    (model, trees, snd, rho, y, r, prior, _u0, _th0, mu0, var0, kappa, _eps, _cap, _norms,
     _marginal, _stop, whiten) = args
    u, theta = out[0], out[1]
    saved = lm.SUPPORT_WIDTHS
    lm.SUPPORT_WIDTHS = widths
    try:
        design = lm._Design(model, trees, u[:, :2], theta, snd, rho, whiten)  # noqa: SLF001
        e = lm._residuals(design, y, u)                                      # noqa: SLF001
        f = design.features
        w = lm._weights(e, r, kappa) / r                                     # noqa: SLF001
        solve = lm._Normal(prior, design, w, var0[f])                        # noqa: SLF001
        xb = u[:, :2] if design.samples is None else u[design.samples, :2]
        u_new, th_new = solve.solve(y + np.einsum('ti,ti->t', design.grad, xb), mu0[f])
        du, dth = u_new - u, th_new - theta[f]
        here = _parts(prior, u, theta, mu0, var0, e, r, kappa)
        at0 = _pairs(design)
        rows = []
        for alpha in ALPHAS:
            u_try = u + alpha * du
            th_try = theta.copy()
            th_try[f] += alpha * dth
            d_try = lm._Design(model, trees, u_try[:, :2], th_try, snd, rho, whiten)  # noqa
            parts = _parts(prior, u_try, th_try, mu0, var0,
                           lm._residuals(d_try, y, u_try), r, kappa)          # noqa: SLF001
            crossed = len(at0.symmetric_difference(_pairs(d_try)))
            d_held = lm._Design(model, trees, u_try[:, :2], th_try, snd, rho, whiten,  # noqa
                                held=design)
            held = lm._cost(prior, u_try, th_try, mu0, var0,                     # noqa: SLF001
                            lm._residuals(d_held, y, u_try), r, kappa)          # noqa: SLF001
            rows.append({'alpha': alpha, 'change': parts['total'] - here['total'],
                         'change_held_support': held - here['total'],
                         'prior': parts['prior'] - here['prior'],
                         'map_prior': parts['map_prior'] - here['map_prior'],
                         'depths': parts['depths'] - here['depths'], 'crossed_pairs': crossed})
    finally:
        lm.SUPPORT_WIDTHS = saved
    # the first-order change the linearization predicts: the gradient along the step
    return {'support_widths': widths, 'cut_jump': float(np.exp(-0.5 * widths * widths)),
            'refined_support_widths': base, 'cost': here['total'],
            'step_max_m': float(max(np.max(np.abs(du[:, :2])), np.max(np.abs(dth)))),
            'pairs': len(at0), 'descent_at': [p['alpha'] for p in rows if p['change'] < 0],
            'held_descent_at': [p['alpha'] for p in rows if p['change_held_support'] < 0],
            'line': rows}


def _parts(prior: lm._Prior, u: np.ndarray, theta: np.ndarray, mu0: np.ndarray,
           var0: np.ndarray, e: np.ndarray, r: np.ndarray, kappa: float | None
           ) -> dict[str, float]:
    """The MAP cost and its three parts: the chain prior, the map's prior, the depths' loss."""
    total = lm._cost(prior, u, theta, mu0, var0, e, r, kappa)              # noqa: SLF001
    p = prior.cost(u)
    dth = theta - mu0
    m = 0.5 * float(np.sum(dth * dth / var0))
    return {'total': total, 'prior': p, 'map_prior': m, 'depths': total - p - m}


def run(terrain: str, seed: int, duration: float | None, widths: list[float],
        variant: dict[str, Any]) -> list[dict[str, Any]]:
    """Refine the cached survey; at its first failed line search, :func:`probe` per width."""
    settings = rb.BEAM_SETTINGS
    _online, task, _true = rb._online_beams(terrain, seed, 32, duration, settings)  # noqa
    task = dataclasses.replace(task, **{k: v for k, v in variant.items()
                                        if k in ('residual_std', 'saturation')})
    found: list[tuple[tuple, tuple]] = []
    orig = lm._gauss_newton                                                   # noqa: SLF001

    def watched(*args: Any) -> tuple:
        out = orig(*args)
        norms = args[14]
        if norms and norms[-1] == 0.0 and not found:
            found.append((args, out))
        return out

    lm._gauss_newton = watched                                                # noqa: SLF001
    c0 = time.process_time()
    try:
        est, _seconds = run_task(task)
    finally:
        lm._gauss_newton = orig                                               # noqa: SLF001
    head = {'terrain': terrain, 'seed': seed, 'duration': duration, 'variant': variant or None,
            'iterations': est.iterations, 'step_norms': np.asarray(est.step_norms).tolist(),
            'refine_cpu_seconds': time.process_time() - c0}
    if not found:
        return [dict(head, failed=False)]
    out = []
    for wdt in widths:
        c0 = time.process_time()
        rec = probe(*found[0], wdt, float(lm.SUPPORT_WIDTHS))
        out.append(dict(head, failed=True, **rec, cpu_seconds=time.process_time() - c0,
                        load=os.getloadavg()[0]))
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--terrain', default='jacksboro_a')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--duration', type=float, default=None)
    p.add_argument('--widths', nargs='+', type=float, default=[float(lm.SUPPORT_WIDTHS), 5.0])
    p.add_argument('--variant', default=None, help='JSON: residual_std and/or saturation')
    p.add_argument('--results', type=Path, default=RESULTS)
    a = p.parse_args(argv)
    rows = run(a.terrain, a.seed, a.duration, a.widths, json.loads(a.variant or '{}'))
    a.results.parent.mkdir(parents=True, exist_ok=True)
    with a.results.open('a') as fh:
        for r in rows:
            fh.write(json.dumps(r) + '\n')
    for r in rows:
        if not r['failed']:
            print('no failed line search:', r['iterations'], 'iterations')
            continue
        print(f"support {r['support_widths']} widths (jump {r['cut_jump']:.2g}): "
              f"step {r['step_max_m']:.3g} m, descent at {len(r['descent_at'])} of "
              f"{len(r['line'])} fractions")
        for q in r['line']:
            print(f"  α {q['alpha']:.3g}: ΔJ {q['change']:+.4g}, support held "
                  f"{q['change_held_support']:+.4g} (prior {q['prior']:+.3g}, map "
                  f"{q['map_prior']:+.3g}, depths {q['depths']:+.4g}), {q['crossed_pairs']} "
                  'pairs crossed')
    return 0


if __name__ == '__main__':
    sys.exit(main())
