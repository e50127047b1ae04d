"""Independent tasks on the local pool and on a dask.distributed cluster give the same results."""

from __future__ import annotations

import math

import numpy as np
import pytest

from wiener_mapping.errors import ValidationError
from wiener_mapping.tools.executor import run_tasks


def _seeded_run(seed: int) -> float:
    """A small seeded Monte Carlo run: the answer depends on the seed only."""
    if seed == 13:
        msg = 'unlucky seed'
        raise RuntimeError(msg)
    rng = np.random.default_rng(seed)
    return float(np.mean(rng.standard_normal(1000) ** 2))


def _results(**kw: object) -> dict[int, float | str]:
    out: dict[int, float | str] = {}
    for done in run_tasks(_seeded_run, range(20), **kw):
        out[done.task] = f'error: {done.error}' if done.error is not None else done.result
    return out


def test_in_process_and_pool_give_the_same_results_and_report_a_failing_task() -> None:
    serial = _results(workers=1)
    assert sorted(serial) == list(range(20))
    assert serial[13] == 'error: unlucky seed'
    assert all(math.isfinite(v) for k, v in serial.items() if k != 13)
    assert _results(workers=2) == serial


def test_a_dask_local_cluster_gives_the_results_of_the_local_pool() -> None:
    distributed = pytest.importorskip('distributed')
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None, host='127.0.0.1') as cluster:
        on_cluster = _results(scheduler=cluster.scheduler_address)
    assert on_cluster == _results(workers=2)


def test_bad_settings_and_an_unreachable_scheduler_are_one_line_errors() -> None:
    with pytest.raises(ValidationError, match='workers: expected an integer'):
        list(run_tasks(_seeded_run, [1], workers=0.5))
    with pytest.raises(ValidationError, match='scheduler: cannot reach'):
        list(run_tasks(_seeded_run, [1], scheduler='tcp://127.0.0.1:9', connect_timeout=1.0))


def test_map_folder_maps_every_sample_bag_like_map_does(tmp_path) -> None:
    """``wiener-mapping map-folder bags/`` on two workers: one output folder per bag, each with
    the θ̂ that ``map`` computes for that bag alone."""
    import json
    from pathlib import Path

    from wiener_mapping.tools import cli
    from wiener_mapping.tools.offline import find_bags, run_map

    bags = Path(__file__).resolve().parents[2] / 'bags'
    assert cli.main(['map-folder', str(bags), '--out', str(tmp_path / 'all'),
                     '--workers', '2']) == 0
    names = [b.name for b in find_bags(bags)]
    assert sorted(p.name for p in (tmp_path / 'all').iterdir()) == names
    one = names[0]
    alone, _ = run_map(bags / one, tmp_path / 'one', progress=False)
    together = json.loads((tmp_path / 'all' / one / 'summary.json').read_text())
    assert together['theta'] == alone['theta']
    assert together['samples'] == alone['samples']
