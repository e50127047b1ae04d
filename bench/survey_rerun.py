#!/usr/bin/env python3
"""The survey bench's health table before and after a change that only some runs can feel.

A change to a decision that a run never reached leaves that run bit-identical (docs/health.md
§5.4, §5.9), so only the runs that reached it are rerun (``bench/surveys.py run`` into a file of
their own). This script layers the runs of the change's state: ``--before`` files in order
(a run of a later file replaces the same survey of an earlier one, as ``health --baseline``
completes a rerun file), then prints ``bench/surveys.py``'s health table of that state and of
the same state with the ``--rerun`` runs in place of theirs.

``--select CODE --write PATH`` writes instead the runs of the before state that raised the WARN
or ERROR code ``CODE`` (with at least one relocalization, as ``run --relocalized-in`` reads
them): the runs a change to that decision can affect.

Usage (docs/health.md §5.9)::

    python bench/survey_rerun.py --method joint_margin --variants nominal \\
        --before bench/results/surveys_health_published.jsonl \\
                 bench/results/surveys_cell_margin.jsonl \\
        --select drift --write bench/results/surveys_drift_warned.jsonl
    python bench/surveys.py run ... --relocalized-in bench/results/surveys_drift_warned.jsonl \\
        --results bench/results/surveys_drift_horizon.jsonl
    python bench/survey_rerun.py --method joint_margin --variants nominal \\
        --before bench/results/surveys_health_published.jsonl \\
                 bench/results/surveys_cell_margin.jsonl \\
        --rerun bench/results/surveys_drift_horizon.jsonl
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any, Sequence

sys.path.insert(0, str(Path(__file__).resolve().parent))
import surveys  # noqa: E402  (the bench's loader and health table)


def _scenario(r: dict[str, Any]) -> tuple[Any, ...]:
    return (r.get('generator', 'A'), r.get('variant', 'nominal'), r['survey'], r['relief'],
            int(r['seed']))


def layered(files: Sequence[Path], method: str, variants: Sequence[str]
            ) -> dict[tuple[Any, ...], dict[str, Any]]:
    """The runs of ``files`` in order, a later file's run replacing the same survey's, named
    ``method`` (records of other methods than the first file's are skipped but for ``method``)."""
    state: dict[tuple[Any, ...], dict[str, Any]] = {}
    for k, path in enumerate(files):
        for r in surveys.load(path):
            if r.get('variant', 'nominal') not in variants:
                continue
            if k > 0 and r['method'] != method:
                continue
            state[_scenario(r)] = {**r, 'method': method}
    return state


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    p.add_argument('--method', required=True, help='the method the state is named after')
    p.add_argument('--variants', nargs='+', default=['nominal'])
    p.add_argument('--before', type=Path, nargs='+', required=True)
    p.add_argument('--rerun', type=Path, default=None)
    p.add_argument('--select', default=None, metavar='CODE')
    p.add_argument('--write', type=Path, default=None, metavar='PATH')
    a = p.parse_args(argv)
    before = layered(a.before, a.method, a.variants)
    if a.select is not None:
        if a.write is None:
            raise SystemExit('--select needs --write')
        chosen = [r for r in before.values() if r['relocalizations'] > 0
                  and (a.select in r['warn_codes'] or a.select in r['error_codes'])]
        with open(a.write, 'w', encoding='utf-8') as out:
            for r in chosen:
                out.write(json.dumps(r) + '\n')
        print(f'{len(chosen)} of {len(before)} runs raised {a.select!r}: {a.write}')
        return 0
    if a.rerun is None:
        raise SystemExit('--rerun or --select is needed')
    rerun = layered([a.rerun], a.method, a.variants)
    missing = sorted(set(rerun) - set(before))
    if missing:
        raise SystemExit(f'reruns of surveys not in the before state: {missing[:3]}')
    after = {**before, **rerun}
    changed = [k for k in rerun if (before[k]['final_raw_error'], before[k]['relocalizations'],
                                    before[k]['error_codes'])
               != (rerun[k]['final_raw_error'], rerun[k]['relocalizations'],
                   rerun[k]['error_codes'])]
    print(f'before ({len(before)} runs):')
    print(surveys.health_table(list(before.values())))
    print(f'\nafter ({len(rerun)} rerun, {len(changed)} of them changed):')
    print(surveys.health_table(list(after.values())))
    for k in sorted(rerun):
        b, r = before[k], rerun[k]
        print(f'  {"/".join(map(str, k))}: final raw error {b["final_raw_error"]:.3g} -> '
              f'{r["final_raw_error"]:.3g} m, relocalizations {b["relocalizations"]} -> '
              f'{r["relocalizations"]}, ERROR codes {b["error_codes"]} -> {r["error_codes"]}, '
              f'WARN codes {b["warn_codes"]} -> {r["warn_codes"]}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
