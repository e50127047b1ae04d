#!/usr/bin/env python3
"""Real-seabed benchmark: map non-periodic terrain and stay localized (docs/real_seabed.md §6).

Every run simulates a lawnmower survey over a real (or fractal) elevation model rescaled to a
60 m × 60 m box (relief std 1.5 m, mean depth 40 m, 1 m per cell, bicubic interpolant as the
truth; :mod:`wiener_mapping_sim.terrain`): 16 lines 4 m apart, 15 min, velocity at 10 Hz with
process noise 0.012 m²/s (dead reckoning drifts ≈ 3 m RMS), a single beam at 5 Hz with σv² =
0.01 m², ±20 ms stamp jitter, 5 % dropouts and 2 % outliers of ±5 m. The survey goes message by
message through :class:`~wiener_mapping.stream.mapper.OnlineMapper`, the code ``estimator_node``
runs, configured from ``config/real_seabed.yaml`` (with ``--params``) plus the method's settings.

Measured per run: map RMSE over the surveyed box and within 2 m of the true track (0.5 m grid);
position RMSE over all updates, final error (last update), median NEES (``eᵀP⁻¹e``; 2 for a
consistent filter); filter cost per update (median and mean of each update's wall time). The
references of the same survey (docs/real_seabed.md §6):

* ``flat``: the best flat seabed (the relief's standard deviation over the box);
* ``grid_true`` / ``grid_dr``: the depths (outliers removed) linearly interpolated at the true /
  dead-reckoned ping positions (a survey processed without navigation errors / without SLAM);
* ``dr``: dead reckoning (the integrated velocity);
* ``known``: the same filter with the map known (fitted to the true terrain by ridge regression,
  prior variance 1e-6 m²): terrain-aided navigation against a perfect map;
* ``bound``: the filtering information bound: the Kalman filter of the model linearized at the
  truth (true positions, true terrain gradient), i.e. what no filter of this model can beat.

Results are appended per run to ``bench/results/real_seabed.jsonl``; reruns skip what is there.

Usage::

    python bench/real_seabed.py run --seeds 20 --nice 15
    python bench/real_seabed.py summary
    python bench/real_seabed.py cost            # 60 m and 240 m boxes in one run
    python bench/real_seabed.py beams --seeds 5  # single beam against 32 and 128 beams
    python bench/real_seabed.py beams --summary  # the table of the beams records
    python bench/real_seabed.py floor            # ridge-fit RMSE of the model to the terrains
    python bench/real_seabed.py beams --first-seed 2 --seeds 3 --terrains fractal --beams 32 0 \
        --trace DIR --results OTHER.jsonl         # keep each run's track
    python bench/real_seabed.py drift --trace DIR --terrain fractal --seed 2 --dr-seeds 3
    python bench/real_seabed.py pings --trace DIR --terrain topobathy --seed 1   # per ping

``beams`` maps the same surveys from a vehicle's sensors (docs/multibeam.md §9): terrain
following at ``ALTITUDE`` m, a pressure sensor, an AHRS, and either the altimeter (single
beam: the survey's pings, with their jitter, dropouts and outliers) or a multibeam of 32 or 128
beams over a 120° swath (the same pings; ``BEAM_OUTLIER`` of the beams get a ±5 m range
error), through :class:`~wiener_mapping.stream.vehicle.VehicleInputs`.
"""

from __future__ import annotations

import os

for _var in ('OMP_NUM_THREADS', 'OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS'):
    os.environ.setdefault(_var, '1')

import argparse
import contextlib
import json
import math
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from wiener_mapping.io.params_file import read_blocks
from wiener_mapping.params import MAPPER_PARAMETERS
from wiener_mapping.stream.mapper import NS_PER_S, MapperConfig, OnlineMapper
from wiener_mapping.stream.health import ERROR, WARN
from wiener_mapping_sim.terrain import GriddedSeabed, make_terrain
from wiener_mapping.tools.executor import run_tasks
from wiener_mapping_sim.trajectories import LawnmowerVelocity, SurveySimulator

sys.path.insert(0, str(Path(__file__).resolve().parent))
import surveys as sv  # noqa: E402  (the survey bench's results file format)

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / 'bench' / 'results' / 'real_seabed.jsonl'
COST = ROOT / 'bench' / 'results' / 'real_seabed_cost.jsonl'

#: Terrains: source, (row, col) of the window's south-west cell, seeded per run (fractal).
TERRAINS: dict[str, dict[str, Any]] = {
    'jacksboro_a': {'source': 'jacksboro', 'window': (0, 0)},
    'jacksboro_b': {'source': 'jacksboro', 'window': (180, 250)},
    'topobathy': {'source': 'topobathy', 'window': (0, 20)},
    'fractal': {'source': 'fractal', 'window': (0, 0), 'length_scale': 8.0},
}
DEFAULT_TERRAINS = ('jacksboro_a', 'jacksboro_b', 'fractal')

#: Methods: estimator parameters on top of the survey's (config/real_seabed.yaml's values).
METHODS: dict[str, dict[str, Any]] = {
    'local': {},
    'local_nolag': {'jacobian_lag': 0.0},
    'local_nores': {'residual_std': 0.0},
    'local_gauss': {'map_linearization': 'gaussian'},
    'hsgp': {'map_model': 'hsgp'},
}
DEFAULT_METHODS = ('local',)

BOX = (0.0, 60.0, 0.0, 60.0)
LINE_SPACING = 4.0
DURATION_S = 900.0
#: A run is lost when its final position error exceeds this (m), as in bench/surveys.py.
LOST_M = 1.5
VELOCITY_DT = 0.1
SONAR_HZ = 5.0
SONAR_VARIANCE = 0.01
PROCESS_NOISE = 0.012
JITTER_S = 0.02
DROPOUT = 0.05
OUTLIER = 0.02
OUTLIER_M = 5.0
RELIEF_STD = 1.5
MEAN_DEPTH = 40.0
START_NS = NS_PER_S
GRID_STEP = 0.5
# the ridge fits of the model to the truth: the box grown by 10 m, so that the bumps near its edges
# are fitted too
FIT_BOX = (BOX[0] - 10.0, BOX[1] + 10.0, BOX[2] - 10.0, BOX[3] + 10.0)
NEAR_TRACK_M = 2.0
FINAL_BAD_M = 2.0

#: The estimator settings: config/real_seabed.yaml, with the simulated sensors' noise (the
#: survey-specific entries of the file describe this benchmark's 60 m box).
PARAMS_FILE = ROOT / 'config' / 'real_seabed.yaml'
SURVEY_SETTINGS: dict[str, Any] = {
    **next(iter(read_blocks(PARAMS_FILE).values())),
    'measurement_variance': SONAR_VARIANCE, 'process_noise': [PROCESS_NOISE],
}


def terrain(name: str, seed: int, box: tuple[float, float, float, float] = BOX) -> GriddedSeabed:
    """The seabed of a terrain (fractal: drawn with ``seed``)."""
    spec = TERRAINS[name]
    return make_terrain(spec['source'], window=spec['window'], relief_std=RELIEF_STD,
                        mean_depth=MEAN_DEPTH, box=box, margin=15.0,
                        length_scale=spec.get('length_scale', 8.0), seed=1000 + seed)


def lawnmower(box: tuple[float, float, float, float] = BOX,
              duration: float = DURATION_S) -> LawnmowerVelocity:
    """Lines along x, ``LINE_SPACING`` apart, over ``box``, at the speed that takes ``duration``."""
    n = int(round((box[3] - box[2]) / LINE_SPACING)) + 1
    probe = LawnmowerVelocity(leg_length=box[1] - box[0], leg_spacing=LINE_SPACING, n_legs=n,
                              speed=1.0, origin=(box[0], box[2]))
    return LawnmowerVelocity(leg_length=box[1] - box[0], leg_spacing=LINE_SPACING, n_legs=n,
                             speed=probe.path_length / duration, origin=(box[0], box[2]))


def simulate(seabed: GriddedSeabed, seed: int, duration: float = DURATION_S,
             box: tuple[float, float, float, float] = BOX) -> Any:
    """The survey log (true track, velocities, pings)."""
    sim = SurveySimulator(lawnmower(box), seabed, dt=VELOCITY_DT,  # type: ignore[arg-type]
                          process_noise_density=PROCESS_NOISE, sonar_rate_hz=SONAR_HZ,
                          sonar_variance=SONAR_VARIANCE, sonar_jitter=JITTER_S,
                          dropout_probability=DROPOUT, outlier_probability=OUTLIER,
                          outlier_magnitude=OUTLIER_M, initial_position=(box[0], box[2]),
                          seed=seed)
    return sim.run(round(duration / VELOCITY_DT) + 1)


def config(method: str, **extra: Any) -> MapperConfig:
    """The mapper configuration of a method."""
    settings = {k: v for k, v in {**SURVEY_SETTINGS, **METHODS[method], **extra}.items()
                if k in MAPPER_PARAMETERS}           # the node's output settings do not apply
    settings['map_bounds'] = tuple(settings['map_bounds'])
    for key in ('initial_position', 'initial_covariance', 'process_noise'):
        settings[key] = tuple(settings[key])
    return MapperConfig(velocity_min_period=0.9 * VELOCITY_DT,
                        depth_min_period=0.9 * (1.0 / SONAR_HZ - 2.0 * JITTER_S), **settings)


def feed(mapper: OnlineMapper, log: Any, cpu: list[float] | None = None,
         keep: Callable[[Any], Any] | None = None,
         levels: list[int] | None = None) -> tuple[list[Any], np.ndarray]:
    """Every message of the survey into the mapper in stamp order; the updates and the
    filter's wall time of each (s). With ``cpu``, the CPU time of this thread (s) of every
    message call that gave an update is appended to it: the whole pipeline of that update,
    less sensitive than the wall time to other jobs on the machine. With ``keep``, each update
    is stored as ``keep(update)`` (the cost run keeps nothing, as a node keeps no records).
    With ``levels``, the health level after every update (docs/health.md §2) is appended to
    it."""
    ping_ns = START_NS + np.round(log.sonar_times * NS_PER_S).astype(np.int64)
    tick_ns = START_NS + np.round(log.times * NS_PER_S).astype(np.int64)
    updates: list[Any] = []
    times: list[float] = []
    j, n_ping = 0, len(ping_ns)
    last = 0.0
    clock = time.thread_time

    def record(out: list[Any], c0: float) -> None:
        """The updates of one message call, its CPU time, the filter's time, the levels."""
        nonlocal last
        if not out:
            return
        if cpu is not None:
            cpu.append(clock() - c0)
        busy = mapper.stats().filter_seconds
        times.append(busy - last)
        last = busy
        updates.extend(out if keep is None else [keep(u) for u in out])
        if levels is not None:
            levels.extend([mapper.health().level] * len(out))

    for k, stamp in enumerate(tick_ns.tolist()):
        while j < n_ping and ping_ns[j] <= stamp:
            c0 = clock()
            record(mapper.add_depth(int(ping_ns[j]), float(log.sonar_depths[j]), 0.0, 0.1,
                                    1000.0), c0)
            j += 1
        vx, vy = log.velocities[k]
        c0 = clock()
        record(mapper.add_velocity(stamp, float(vx), float(vy)), c0)
    return updates, np.array(times)


def grid_points(box: tuple[float, float, float, float] = BOX) -> np.ndarray:
    """The evaluation grid over the box (``GRID_STEP`` m)."""
    gx = np.arange(box[0], box[1] + 1e-9, GRID_STEP)
    gy = np.arange(box[2], box[3] + 1e-9, GRID_STEP)
    xx, yy = np.meshgrid(gx, gy)
    return np.stack([xx.ravel(), yy.ravel()], axis=1)


def near_track(points: np.ndarray, track: np.ndarray, radius: float) -> np.ndarray:
    """Mask of the points within ``radius`` of the track (a KD-tree query)."""
    from scipy.spatial import cKDTree
    d, _ = cKDTree(track).query(points, distance_upper_bound=radius)
    return np.isfinite(d)


def gridding_rmse(xy: np.ndarray, depth: np.ndarray, points: np.ndarray,
                  truth: np.ndarray) -> float:
    """RMSE of depths linearly interpolated from scattered pings (inside their hull)."""
    from scipy.interpolate import griddata
    est = griddata(xy, depth, points, method='linear')
    ok = np.isfinite(est)
    return float(np.sqrt(np.mean((est[ok] - truth[ok]) ** 2)))


def _first(levels: list[int], updates: list[Any], level: int) -> float | None:
    """Survey time (s) of the first update at ``level`` or above (None if never)."""
    idx = np.flatnonzero(np.array(levels) >= level)
    return float((updates[idx[0]].stamp_ns - START_NS) / NS_PER_S) if idx.size else None


def run_one(terrain_name: str, seed: int, method: str, references: bool = True) -> dict[str, Any]:
    """Simulate one survey, map it with ``method`` and measure it against the truth."""
    seabed = terrain(terrain_name, seed)
    log = simulate(seabed, seed)
    cfg = config(method)
    mapper = OnlineMapper(cfg)
    t0 = time.perf_counter()
    levels: list[int] = []
    updates, times = feed(mapper, log, levels=levels)
    wall = time.perf_counter() - t0
    health = mapper.health()
    truth_at = dict(zip((START_NS + np.round(log.sonar_times * NS_PER_S).astype(np.int64)).tolist(),
                        log.sonar_positions))
    true = np.array([truth_at[u.stamp_ns] for u in updates])
    est = np.array([u.position for u in updates])
    cov = np.array([u.position_cov for u in updates])
    err = est - true
    dist = np.hypot(err[:, 0], err[:, 1])
    nees = np.einsum('ni,ni->n', err, np.linalg.solve(cov, err[:, :, None])[:, :, 0])
    dead = np.cumsum([u.displacement for u in updates], axis=0) + true[0] - true
    pts = grid_points()
    h_true = seabed.depth(pts)
    grid = mapper.seabed_grid(GRID_STEP, 0.0, 10**7, points=pts)
    assert grid is not None
    near = near_track(pts, log.positions, NEAR_TRACK_M)
    e_map = grid.depth - h_true
    rec: dict[str, Any] = {
        'terrain': terrain_name, 'seed': seed, 'method': method, 'settings': METHODS[method],
        'map_rmse': float(np.sqrt(np.mean(e_map ** 2))),
        'map_rmse_track': float(np.sqrt(np.mean(e_map[near] ** 2))),
        'position_rmse': float(np.sqrt(np.mean(dist ** 2))),
        'final_error': float(dist[-1]),
        'nees_median': float(np.median(nees)),
        'dr_rmse': float(np.sqrt(np.mean(np.sum(dead ** 2, axis=1)))),
        'updates': len(updates),
        'us_median': 1e6 * float(np.median(times)), 'us_mean': 1e6 * float(np.mean(times)),
        'pipeline_us': 1e6 * wall / max(len(updates), 1),
        # health (docs/health.md §2): lost as in bench/surveys.py (final error > 1.5 m, here
        # the last update's: no lattice), and whether ERROR was reported before the end
        'lost': bool(dist[-1] > LOST_M), 'max_error': float(dist.max()),
        'flagged_error': bool(np.any(np.array(levels) >= ERROR)),
        'flagged_warn': bool(np.any(np.array(levels) >= WARN)),
        'final_level': int(levels[-1]), 'error_share': float(np.mean(np.array(levels) >= ERROR)),
        'health_codes': list(health.codes), 'relocalizations': health.relocalizations,
        # the filter's own position spread at the end (docs/health.md §2): sqrt(lambda_max),
        # its 95 % radius, and the sqrt(trace) `cost` prints
        'position_std_max_axis': float(np.sqrt(np.linalg.eigvalsh(cov[-1])[-1])),
        'position_radius_95': float(health.position_radius),
        'position_std_trace': float(np.sqrt(np.trace(cov[-1]))),
        'first_error_s': _first(levels, updates, ERROR),
    }
    if references:
        rec.update(references_of(seabed, log, updates, pts, h_true, method))
    return rec


def references_of(seabed: GriddedSeabed, log: Any, updates: list[Any], pts: np.ndarray,
                  h_true: np.ndarray, method: str) -> dict[str, float]:
    """The references of docs/real_seabed.md §6 for one survey."""
    good = np.isfinite(log.sonar_depths) & ~log.sonar_outliers
    xy_true = log.sonar_positions[good]
    y = log.sonar_depths[good]
    # dead reckoning at every ping: the integrated velocity, zero-order hold
    t = log.sonar_times
    k = np.minimum(np.floor(t / VELOCITY_DT + 1e-9).astype(int), len(log.times) - 1)
    steps = np.vstack([np.zeros(2), np.cumsum(log.velocities * VELOCITY_DT, axis=0)])
    dr = log.positions[0] + steps[k] + log.velocities[k] * (t - k * VELOCITY_DT)[:, None]
    out = {'flat': float(np.std(h_true)),
           'grid_true': gridding_rmse(xy_true, y, pts, h_true),
           'grid_dr': gridding_rmse(dr[good], y, pts, h_true)}
    out.update(known_map_run(seabed, log, method))
    out['bound'] = information_bound(seabed, log, method)
    return out


def known_map_run(seabed: GriddedSeabed, log: Any, method: str) -> dict[str, float]:
    """The method with the map known: θ fitted to the truth, prior variance 1e-6 m²."""
    cfg = config(method)
    model = cfg.model
    pts = grid_points(FIT_BOX)
    theta = grid_ridge_fit(model, FIT_BOX, seabed.depth(pts))
    mapper = OnlineMapper(cfg, map_prior=(theta, np.full(model.size, 1e-6)))
    updates, _ = feed(mapper, log)
    truth_at = dict(zip((START_NS + np.round(log.sonar_times * NS_PER_S).astype(np.int64)).tolist(),
                        log.sonar_positions))
    err = np.array([u.position for u in updates]) - np.array([truth_at[u.stamp_ns] for u in updates])
    cov = np.array([u.position_cov for u in updates])
    dist = np.hypot(err[:, 0], err[:, 1])
    nees = np.einsum('ni,ni->n', err, np.linalg.solve(cov, err[:, :, None])[:, :, 0])
    return {'known_rmse': float(np.sqrt(np.mean(dist ** 2))), 'known_final': float(dist[-1]),
            'known_nees': float(np.median(nees))}


def ridge_fit(model: Any, pts: np.ndarray, depth: np.ndarray, ridge: float = 1e-4) -> np.ndarray:
    """θ minimising ``‖Φθ − h‖² + ridge·‖θ‖²`` (the bumps; d0 is the mean)."""
    phi = model.features(pts)
    a = phi.T @ phi + ridge * np.eye(model.size)
    return np.linalg.solve(a, phi.T @ depth)


def grid_ridge_fit(model: Any, box: tuple[float, float, float, float], depth: np.ndarray,
                   ridge: float = 1e-4) -> np.ndarray:
    """:func:`ridge_fit` on ``grid_points(box)`` (``depth`` in its order), from 1-D factors.

    A Gaussian bump is separable, ``g_c(x, y) = u_c(x) v_c(y)``, and the grid is the product of
    its ``n_x`` columns and ``n_y`` rows, so ``ΦᵀΦ = (UᵀU) ∘ (VᵀV)`` (element-wise) and
    ``Φᵀh = diag(Vᵀ H U)`` with ``H`` the depths as an ``n_y × n_x`` array: ``(n_x + n_y) K²``
    operations instead of ``n_x n_y K²`` (the 80 m box at 0.5 m: 80 times fewer). The same θ
    to rounding (test/bench/test_real_seabed_bench.py); a model that is not a
    :class:`~wiener_mapping.models.local.LocalBasis` takes :func:`ridge_fit`."""
    from wiener_mapping.models.local import LocalBasis
    if not isinstance(model, LocalBasis):
        return ridge_fit(model, grid_points(box), depth, ridge)
    gx = np.arange(box[0], box[1] + 1e-9, GRID_STEP)
    gy = np.arange(box[2], box[3] + 1e-9, GRID_STEP)
    w2 = model.widths ** 2
    # column 0 is the constant feature: a factor of ones on both axes
    u = np.ones((gx.size, model.size))
    v = np.ones((gy.size, model.size))
    u[:, 1:] = np.exp(-0.5 * (gx[:, None] - model.centres[:, 0]) ** 2 / w2)
    v[:, 1:] = np.exp(-0.5 * (gy[:, None] - model.centres[:, 1]) ** 2 / w2)
    a = (u.T @ u) * (v.T @ v) + ridge * np.eye(model.size)
    b = np.einsum('yk,yk->k', v, np.reshape(depth, (gy.size, gx.size)) @ u)
    return np.linalg.solve(a, b)


def information_bound(seabed: GriddedSeabed, log: Any, method: str) -> float:
    """RMS of ``√tr P`` of the filter linearized at the truth (module docstring), m.

    The covariance recursion of the Kalman filter on ``[x; θ]`` (every bump, dense) with the
    measurement Jacobian at the true position: ``∂y/∂x`` the true terrain gradient, ``∂y/∂θ``
    the features there. No filter of this model and survey has a smaller expected error.
    """
    cfg = config(method)
    model = cfg.model
    _, var = cfg.theta_prior
    good = np.isfinite(log.sonar_depths)
    xs = log.sonar_positions[good]
    ts = log.sonar_times[good]
    k = model.size
    Z = np.zeros((2 + k, 2 + k))
    Z[:2, :2] = np.diag(cfg.initial_covariance_matrix.diagonal())
    Z[2:, 2:] = np.diag(var)
    r = cfg.measurement_variance
    q = PROCESS_NOISE
    out = np.empty(len(xs))
    prev = 0.0
    grads = seabed.gradient(xs)
    for i, (x, tt) in enumerate(zip(xs, ts)):
        Z[0, 0] += q * (tt - prev)
        Z[1, 1] += q * (tt - prev)
        prev = tt
        h = np.concatenate((grads[i], model.features(x)))
        nz = np.flatnonzero(np.abs(h) > 1e-6)
        c = Z[:, nz] @ h[nz]
        s = float(h[nz] @ c[nz]) + r
        Z -= np.outer(c, c) / s
        out[i] = math.sqrt(max(Z[0, 0] + Z[1, 1], 0.0))
    return float(np.sqrt(np.mean(out ** 2)))


# ------------------------------------------------------------------------------ records
def _key(r: dict[str, Any]) -> tuple[Any, ...]:
    return (r['terrain'], int(r['seed']), r['method'], json.dumps(r['settings'], sort_keys=True))


def load(path: Path = RESULTS) -> list[dict[str, Any]]:
    """All run records in ``path`` (as :func:`surveys.load`)."""
    return sv.load(path)


def _task(task: tuple[str, int, str, bool]) -> dict[str, Any]:
    return run_one(*task)


def cmd_run(a: argparse.Namespace) -> int:
    done = {_key(r) for r in load(a.results)}
    tasks = [(t, seed, m, not a.no_references) for t in a.terrains for m in a.methods
             for seed in range(a.first_seed, a.first_seed + a.seeds)
             if (t, seed, m, json.dumps(METHODS[m], sort_keys=True)) not in done]
    print(f'{len(tasks)} runs to do ({len(done)} already in {a.results})', file=sys.stderr)

    def line(rec: dict[str, Any]) -> str | None:
        return None if a.quiet else (
            f'{rec["method"]}: map {rec["map_rmse"]:.3f} m, position '
            f'{rec["position_rmse"]:.2f} m (DR {rec["dr_rmse"]:.2f}), NEES {rec["nees_median"]:.2f}')
    failures = _append_records(_task, tasks, a, line, scheduler=a.scheduler)
    return 1 if failures else 0


def _append_records(fn: Any, tasks: list[Any], a: argparse.Namespace,
                    line: Any, scheduler: str | None = None) -> int:
    """Run ``fn`` over ``tasks`` (``a.workers``, ``a.nice``), append each record to
    ``a.results`` as it arrives and print ``line(record)`` after its terrain and seed; a task
    that fails is reported and stays to do. With one worker the runs are made in this process,
    which is reniced by ``a.nice`` first. Returns the number of failures."""
    a.results.parent.mkdir(parents=True, exist_ok=True)
    if a.workers == 1 and a.nice and tasks:
        # the runs are made in this process, which the executor does not renice (its pool's
        # workers are): lower its priority here, for good (it cannot be raised back)
        os.nice(a.nice)
    failures = 0
    with open(a.results, 'a', encoding='utf-8') as out:
        for i, done_ in enumerate(run_tasks(fn, tasks, workers=a.workers,
                                            scheduler=scheduler, nice=a.nice)):
            if done_.error is not None:   # report and keep going; the run stays to do
                failures += 1
                print(f'error: {done_.task}: {done_.error!r}', file=sys.stderr)
                continue
            rec = done_.result
            out.write(json.dumps(rec) + '\n')
            out.flush()
            text = line(rec)
            if text is not None:
                print(f'[{i + 1}/{len(tasks)}] {rec["terrain"]} seed {rec["seed"]} {text}',
                      file=sys.stderr, flush=True)
    return failures


def _med(values: Sequence[float]) -> float:
    return float(np.median(values)) if len(values) else math.nan


def summary_table(records: list[dict[str, Any]]) -> str:
    """Markdown table: one row per (terrain, method), medians over seeds, references beside."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in records:
        groups[(r['terrain'], r['method'])].append(r)
    head = ('| terrain | method | runs | map RMSE box, m | map RMSE ≤ 2 m of track, m | '
            'grid_true | grid_dr | flat | map < grid_dr | position RMSE, m | known map | '
            'bound | DR | final > 2 m | NEES | known NEES | µs/update median (mean) |')
    lines = [head, '|' + '---|' * 17]
    for key in sorted(groups):
        g = groups[key]

        def col(name: str) -> float:
            return _med([r[name] for r in g if name in r])
        below = sum(r['map_rmse'] < r.get('grid_dr', math.inf) for r in g)
        bad = sum(r['final_error'] > FINAL_BAD_M for r in g)
        lines.append(
            f'| {key[0]} | {key[1]} | {len(g)} | {col("map_rmse"):.3f} | '
            f'{col("map_rmse_track"):.3f} | {col("grid_true"):.3f} | {col("grid_dr"):.3f} | '
            f'{col("flat"):.2f} | {below}/{len(g)} | {col("position_rmse"):.2f} | '
            f'{col("known_rmse"):.2f} | {col("bound"):.2f} | {col("dr_rmse"):.2f} | '
            f'{bad}/{len(g)} | {col("nees_median"):.2f} | {col("known_nees"):.2f} | '
            f'{col("us_median"):.0f} ({col("us_mean"):.0f}) |')
    return '\n'.join(lines)


#: The acceptance of issue 11 (docs/real_seabed.md §6): the column, its target.
ACCEPTANCE = (('map / grid_true', '≤ 1.3'), ('map < grid_dr', '≥ 95 %'),
              ('position / known', '≤ 1.5'), ('position / DR', '≤ 0.25'),
              ('final > 2 m', '≤ 5 %'), ('NEES', '[0.5, 5]'))


def acceptance_table(records: list[dict[str, Any]]) -> str:
    """Markdown table of the acceptance columns per (terrain, method) and pooled per method.

    The ratios are medians over runs of each run's ratio to its own survey's reference (map
    RMSE over the box to ``grid_true``, position RMSE to ``known_rmse`` and to ``dr_rmse``);
    the shares count runs; NEES is the median over runs of each run's median.
    """
    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in records:
        groups[(r['terrain'], r['method'])].append(r)
        groups[('all', r['method'])].append(r)
    head = ('| terrain | method | runs | '
            + ' | '.join(f'{name} ({target})' for name, target in ACCEPTANCE) + ' |')
    lines = [head, '|' + '---|' * (3 + len(ACCEPTANCE))]

    def ratio(g: list[dict[str, Any]], num: str, den: str) -> str:
        v = [r[num] / r[den] for r in g if den in r and r[den] > 0.0]
        return f'{_med(v):.2f}' if v else '–'
    for key in sorted(groups, key=lambda k: (k[0] == 'all', k)):
        g = groups[key]
        with_dr = [r for r in g if 'grid_dr' in r]
        below = sum(r['map_rmse'] < r['grid_dr'] for r in with_dr)
        bad = sum(r['final_error'] > FINAL_BAD_M for r in g)
        lines.append(
            f'| {key[0]} | {key[1]} | {len(g)} | {ratio(g, "map_rmse", "grid_true")} | '
            f'{below}/{len(with_dr)} | {ratio(g, "position_rmse", "known_rmse")} | '
            f'{ratio(g, "position_rmse", "dr_rmse")} | {bad}/{len(g)} | '
            f'{_med([r["nees_median"] for r in g]):.2f} |')
    return '\n'.join(lines)


def cmd_summary(a: argparse.Namespace) -> int:
    records = [r for r in load(a.results) if (a.seeds is None or r['seed'] < a.seeds)
               and (not a.methods or r['method'] in a.methods)
               and (not a.terrains or r['terrain'] in a.terrains)]
    if not records:
        print(f'no results in {a.results}', file=sys.stderr)
        return 1
    print(summary_table(records))
    print()
    print(acceptance_table(records))
    return 0


def cmd_cost(a: argparse.Namespace) -> int:
    """Cost per update on the 60 m and the 240 m box, same spacing and ℓ, one process."""
    rows = []
    for side, duration in ((60.0, a.duration), (240.0, a.duration)):
        box = (0.0, side, 0.0, side)
        seabed = make_terrain('jacksboro', window=(0, 0), relief_std=RELIEF_STD,
                              mean_depth=MEAN_DEPTH, box=box, margin=15.0)
        sim = SurveySimulator(lawnmower(box, duration=DURATION_S * side / 60.0 * (side / 60.0)),
                              seabed, dt=VELOCITY_DT, process_noise_density=PROCESS_NOISE,
                              sonar_rate_hz=SONAR_HZ, sonar_variance=SONAR_VARIANCE,
                              sonar_jitter=JITTER_S, dropout_probability=DROPOUT,
                              outlier_probability=OUTLIER, outlier_magnitude=OUTLIER_M,
                              initial_position=(0.0, 0.0), seed=0)
        log = sim.run(round(duration / VELOCITY_DT) + 1)
        cfg = config(a.method, map_bounds=box)
        mapper = OnlineMapper(cfg)
        cpu: list[float] = []
        if a.profile:       # where an update's CPU time goes (the thread clock)
            import cProfile
            import pstats
            prof = cProfile.Profile(time.thread_time)
            prof.enable()
        # (active coefficients, position covariance) of each update: what a node keeps
        updates, times = feed(mapper, log, cpu,
                              keep=lambda u: (u.theta.size, np.array(u.position_cov)))
        if a.profile:
            prof.disable()
            pstats.Stats(prof).sort_stats('cumulative').print_stats(30)
        last = updates[-1]
        row = {'box_m': side, 'features': cfg.model.size, 'updates': len(times),
               'active_final': int(last[0]),
               'position_std_final': float(np.sqrt(np.trace(last[1]))),
               'us_median': 1e6 * float(np.median(times)), 'us_mean': 1e6 * float(np.mean(times)),
               'us_p95': 1e6 * float(np.percentile(times, 95)), 'method': a.method,
               'cpu_us_median': 1e6 * float(np.median(cpu)),
               'active_median': float(np.median([u[0] for u in updates])),
               'settings': METHODS[a.method],
               'load_average': os.getloadavg()[0], 'cpus': os.cpu_count()}
        rows.append(row)
        print(f'{side:5.0f} m box, {row["features"]} features: {row["us_median"]:.0f} µs median, '
              f'{row["us_mean"]:.0f} µs mean, {row["us_p95"]:.0f} µs p95 per update over '
              f'{len(times)} updates (load {row["load_average"]:.2f}); pipeline CPU time '
              f'{row["cpu_us_median"]:.0f} µs median; {row["active_median"]:.0f} active '
              f'coefficients median, {row["active_final"]} at the end, position std '
              f'{row["position_std_final"]:.2f} m', flush=True)
    print(f'ratio 240 m / 60 m (median): {rows[1]["us_median"] / rows[0]["us_median"]:.2f} wall, '
          f'{rows[1]["cpu_us_median"] / rows[0]["cpu_us_median"]:.2f} CPU')
    if a.profile:           # the profiler's overhead makes these no cost records
        return 0
    COST.parent.mkdir(parents=True, exist_ok=True)
    with open(COST, 'a', encoding='utf-8') as out:
        for row in rows:
            out.write(json.dumps(row) + '\n')
    return 0


# ------------------------------------------------------------------------------ multibeam
BEAMS_RESULTS = ROOT / 'bench' / 'results' / 'real_seabed_beams.jsonl'
#: Vehicle altitude (m) for the beams runs: the 120° swath is 2·tan 60°·4 ≈ 14 m wide, so
#: neighbouring lines (4 m apart) overlap by about 70 %.
ALTITUDE = 4.0
SWATH = 2.0 * math.pi / 3.0
HEADING_STD = 0.005
PRESSURE_STD = 50.0
BEAM_OUTLIER = 0.02

#: Velocity process-noise density of the simulated vehicle in ``beams`` runs (m²/s;
#: ``--sim-process-noise``; the filter's is ``process_noise`` of the settings).
SIM_PROCESS_NOISE = PROCESS_NOISE
#: Simulated seconds of a ``beams`` survey (``--duration``: the first lines of the plan, at
#: its speed; the record's ``map_rmse_near`` is then the map's measure; None: ``DURATION_S``).
BEAMS_DURATION_S: float | None = None
#: Folder for the per-update traces of ``beams`` runs (``--trace``; None: none written).
TRACE_DIR: Path | None = None


def trace_path(folder: Path, terrain_name: str, seed: int, beams: int) -> Path:
    """The trace file of one ``beams`` run in ``folder``."""
    return folder / f'{terrain_name}_seed{seed}_beams{beams}.npz'


class PingProbe:
    """Per ping of the local filter (a bench probe around its vector update, docs/multibeam.md
    §14): the normalized innovation ``eᵀ(S + diag r)⁻¹e`` and the beam count B (the χ² of B
    dof it is judged against), the position's correction, and its covariance before and after
    the ping. Installed for a run with ``with PingProbe() as probe:``."""

    def __init__(self) -> None:
        self.rows: list[list[float]] = []

    def __enter__(self) -> 'PingProbe':
        import wiener_mapping.filters.local as local
        self._module, self._inner = local, local.ping_update

        def probe(z: np.ndarray, Z: np.ndarray, c: np.ndarray, S: np.ndarray, e: np.ndarray,
                  r: np.ndarray, *rest: Any) -> Any:
            z2, Z2, info = self._inner(z, Z, c, S, e, r, *rest)
            chol = np.linalg.cholesky(0.5 * (S + S.T) + np.diag(r))
            w = np.linalg.solve(chol, e)
            after = Z2[:2, :2] if Z2 is not None else Z[:2, :2]
            dx = z2[:2] - z[:2] if z2 is not None else np.zeros(2)
            self.rows.append([float(w @ w), float(e.size), *dx, *Z[:2, :2].ravel(),
                              *after.ravel()])
            return z2, Z2, info
        local.ping_update = probe
        return self

    def __exit__(self, *exc: Any) -> None:
        self._module.ping_update = self._inner

    def arrays(self) -> dict[str, np.ndarray]:
        """``ping_nis`` ``(n,)``, ``ping_beams``, ``ping_correction`` ``(n, 2)`` (m),
        ``ping_cov_before`` / ``ping_cov_after`` ``(n, 2, 2)`` (m²)."""
        a = np.array(self.rows).reshape(-1, 12)
        return {'ping_nis': a[:, 0], 'ping_beams': a[:, 1], 'ping_correction': a[:, 2:4],
                'ping_cov_before': a[:, 4:8].reshape(-1, 2, 2),
                'ping_cov_after': a[:, 8:12].reshape(-1, 2, 2)}


def ping_table(trace: dict[str, np.ndarray], window: float) -> str:
    """Per ``window`` seconds of a traced multibeam run (``beams --trace``): the error at the
    window's start (along x / y, m), the median of NIS / B (1 for a consistent filter), the
    largest position correction of a ping (m) and the position's standard deviations (m) at
    the start."""
    t = (trace['stamp_ns'] - trace['stamp_ns'][0]) / NS_PER_S
    err = trace['estimate'] - trace['truth']
    n = min(t.size, trace['ping_nis'].size)      # one probe row per filtered ping
    nis = trace['ping_nis'][:n] / trace['ping_beams'][:n]
    dx = np.hypot(*trace['ping_correction'][:n].T)
    cov = trace['ping_cov_before'][:n]
    rows = ['| time, s | error x / y, m | NIS / B, median | largest correction, m | '
            'σx / σy, m |', '|---|---|---|---|---|']
    for lo in np.arange(0.0, t[n - 1], window):
        idx = np.flatnonzero((t[:n] >= lo) & (t[:n] < lo + window))
        if idx.size == 0:
            continue
        i = idx[0]
        rows.append(f'| {t[i]:.0f} | {err[i, 0]:+.2f} / {err[i, 1]:+.2f} | '
                    f'{float(np.median(nis[idx])):.3f} | {float(dx[idx].max()):.3f} | '
                    f'{math.sqrt(cov[i, 0, 0]):.2f} / {math.sqrt(cov[i, 1, 1]):.2f} |')
    return '\n'.join(rows)


def vehicle_simulator(seabed: GriddedSeabed, seed: int, beams: int) -> Any:
    """The simulated vehicle of a ``beams`` survey (module docstring) over ``seabed``."""
    from wiener_mapping_sim.trajectories import VehicleSimulator
    sim = SurveySimulator(lawnmower(), seabed, dt=VELOCITY_DT,  # type: ignore[arg-type]
                          process_noise_density=SIM_PROCESS_NOISE, sonar_rate_hz=SONAR_HZ,
                          sonar_variance=SONAR_VARIANCE, sonar_jitter=JITTER_S,
                          dropout_probability=DROPOUT, outlier_probability=OUTLIER,
                          outlier_magnitude=OUTLIER_M, initial_position=(BOX[0], BOX[2]),
                          seed=seed)
    return VehicleSimulator(sim, altitude=ALTITUDE, beams=beams, swath=SWATH,
                            heading_std=HEADING_STD, pressure_std=PRESSURE_STD)


def corrupt_returns(returns: np.ndarray, rng: np.random.Generator
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The returns ``(B, 3)`` of one ping (sonar frame, m) with ``BEAM_OUTLIER`` of the beams
    given a ±``OUTLIER_M`` range error along the beam, and the mask of those beams. A −5 m
    error on a slant range under 5 m (beams within 37° of nadir at 4 m altitude) puts the
    return above the sonar."""
    pts = returns.copy()
    bad = rng.uniform(size=pts.shape[0]) < BEAM_OUTLIER
    if bad.any():
        rng_ = np.linalg.norm(pts[bad], axis=1, keepdims=True)
        sign = rng.choice([-1.0, 1.0], size=(int(bad.sum()), 1))
        pts[bad] *= 1.0 + sign * OUTLIER_M / np.maximum(rng_, 1e-6)
    return pts, bad


def corruption_rng(seed: int) -> np.random.Generator:
    """The generator of the beams' range errors of survey ``seed`` (its own stream)."""
    return np.random.default_rng([seed, 5])


def beam_drops(terrain_name: str, seed: int, beams: int) -> dict[str, Any]:
    """:func:`dropped_beams` summed over the pings of a ``beams`` survey, without the filter
    (the checks act before the ping reaches it): the same pings and range errors as
    :func:`run_beams`."""
    from wiener_mapping.stream.vehicle import VehicleConfig
    vehicle = vehicle_simulator(terrain(terrain_name, seed), seed, beams)
    rng, threshold = corruption_rng(seed), VehicleConfig().multibeam_spike_threshold
    out = {'terrain': terrain_name, 'seed': seed, 'beams': beams, 'corrupted': 0, 'clean': 0}
    duration = DURATION_S if BEAMS_DURATION_S is None else BEAMS_DURATION_S
    for _ in range(round(duration / VELOCITY_DT) + 1):
        for ping in vehicle.tick().pings:
            pts, bad = corrupt_returns(ping.returns, rng)
            out['corrupted'] += int(bad.sum())
            out['clean'] += int((~bad).sum())
            for k, v in dropped_beams(pts, bad, threshold).items():
                out[k] = out.get(k, 0) + v
    return out


def dropped_beams(pts: np.ndarray, bad: np.ndarray, threshold: float) -> dict[str, int]:
    """What the range checks of :class:`~wiener_mapping.stream.vehicle.VehicleInputs` do with
    one ping of the level simulated sonar (depth below it = −z), split by the beams
    :func:`corrupt_returns` corrupted: ``corrupted_above`` (dropped as above the sonar),
    ``corrupted_spiked`` (dropped by the spike test, docs/multibeam.md §10, of the beams it
    sees), ``corrupted_passed`` (neither) and ``clean_spiked`` (an uncorrupted beam the spike
    test dropped)."""
    from wiener_mapping.stream.vehicle import SPIKE_WINDOW, spikes
    below = -pts[:, 2] > 0.0
    spiked = np.zeros_like(bad)
    if threshold > 0.0 and int(below.sum()) >= SPIKE_WINDOW:
        spiked[below] = spikes(-pts[below, 2], threshold)
    return {'corrupted_above': int((bad & ~below).sum()),
            'corrupted_spiked': int((bad & spiked).sum()),
            'corrupted_passed': int((bad & below & ~spiked).sum()),
            'clean_spiked': int((~bad & spiked).sum())}


def run_beams(terrain_name: str, seed: int, beams: int, method: str = 'local',
              known_map: bool = False, **extra: Any) -> dict[str, Any]:
    """One survey of ``terrain_name`` mapped from the vehicle's altimeter (``beams = 0``) or
    multibeam (module docstring); map RMSE over the box, position RMSE, cost per ping.

    With ``known_map`` the map starts as the ridge fit of the model to the true terrain with a
    prior variance of 1e-6 m² (as :func:`known_map_run`): terrain-aided navigation against the
    best map the model holds, the position reference of docs/multibeam.md §9. The record counts
    the beams given a range error (``beams_corrupted``), the beams the spike test dropped
    (``beams_spiked``, docs/multibeam.md §10) and, of :func:`dropped_beams`, the corrupted beams
    among them (``beams_corrupted_spiked``), the corrupted beams dropped as above the sonar
    (``beams_corrupted_above``), those neither dropped (``beams_corrupted_passed``) and the
    uncorrupted beams the spike test dropped (``beams_clean_spiked``)."""
    from wiener_mapping.stream.samples import DepthSample
    from wiener_mapping.stream.vehicle import (SPIKE_SIGMAS, VehicleConfig, VehicleInputs,
                                               yaw_quaternion)
    seabed = terrain(terrain_name, seed)
    vehicle = vehicle_simulator(seabed, seed, beams)
    cfg = config(method, **extra)
    prior = None
    if known_map:
        fit = grid_points(FIT_BOX)
        prior = (grid_ridge_fit(cfg.model, FIT_BOX, seabed.depth(fit)),
                 np.full(cfg.model.size, 1e-6))
    mapper = OnlineMapper(cfg, map_prior=prior)
    corrupted = 0
    drops = dict.fromkeys(('corrupted_above', 'corrupted_spiked', 'corrupted_passed',
                           'clean_spiked'), 0)
    inputs = VehicleInputs(mapper, VehicleConfig(
        sonar_input='multibeam' if beams else 'range', vehicle_depth_input='pressure',
        heading_variance=HEADING_STD ** 2))
    rng = corruption_rng(seed)
    spike_m = inputs.config.multibeam_spike_threshold
    truth_at: dict[int, np.ndarray] = {}
    kept: list[tuple[int, np.ndarray, np.ndarray]] = []      # stamp, position, covariance

    def keep(out: list[Any]) -> None:      # the updates hold the active map: keep the pose
        kept.extend((u.stamp_ns, u.position, u.position_cov) for u in out)
    duration = DURATION_S if BEAMS_DURATION_S is None else BEAMS_DURATION_S
    n_ticks = round(duration / VELOCITY_DT) + 1
    probe = PingProbe() if TRACE_DIR is not None and beams else None
    t0 = time.perf_counter()
    with probe if probe is not None else contextlib.nullcontext():
        for _ in range(n_ticks):
            vt = vehicle.tick()
            tk = vt.tick
            stamp = START_NS + round(tk.time * NS_PER_S)
            keep(inputs.add_attitude(stamp, yaw_quaternion(vt.measured_heading),
                                     HEADING_STD ** 2))
            keep(inputs.add_pressure(stamp, vt.pressure, PRESSURE_STD ** 2))
            keep(mapper.add_velocity(stamp, float(tk.velocity[0]), float(tk.velocity[1])))
            for ping in vt.pings:
                ps = START_NS + round(ping.sonar.time * NS_PER_S)
                truth_at[ps] = ping.sonar.position
                if beams:
                    pts, bad = corrupt_returns(ping.returns, rng)
                    corrupted += int(bad.sum())
                    for k, v in dropped_beams(pts, bad, spike_m).items():
                        drops[k] += v
                    keep(inputs.add_returns(ps, pts))
                else:
                    keep(inputs.add_altitude(DepthSample(ps, ping.altitude, SONAR_VARIANCE, 0.1,
                                                         1000.0)))
    wall = time.perf_counter() - t0
    est = np.array([k[1] for k in kept])
    true = np.array([truth_at[k[0]] for k in kept])
    cov = np.array([k[2] for k in kept])
    err = est - true
    dist = np.hypot(err[:, 0], err[:, 1])
    nees = np.einsum('ni,ni->n', err, np.linalg.solve(cov, err[:, :, None])[:, :, 0])
    pts_ = grid_points()
    grid = mapper.seabed_grid(GRID_STEP, 0.0, 10**7, points=pts_)
    assert grid is not None
    e_map = grid.depth - seabed.depth(pts_)
    near = near_track(pts_, true, NEAR_TRACK_M)
    st = mapper.stats()
    if TRACE_DIR is not None:   # the run's track, to see where its error grows (cmd_drift)
        TRACE_DIR.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(trace_path(TRACE_DIR, terrain_name, seed, beams),
                            stamp_ns=np.array([k[0] for k in kept]), estimate=est, truth=true,
                            covariance=cov, nees=nees,
                            **(probe.arrays() if probe is not None else {}))
    return {'terrain': terrain_name, 'seed': seed, 'beams': beams, 'method': method,
            'settings': {**METHODS[method], **extra}, 'altitude': ALTITUDE,
            'known_map': known_map, 'beams_corrupted': corrupted,
            'beams_spiked': int(inputs.rejected['beams']['spike']),
            'beams_above_sonar': int(inputs.rejected['beams']['above_sonar']),
            **{f'beams_{k}': v for k, v in drops.items()},
            'beam_outlier': BEAM_OUTLIER, 'sim_process_noise': SIM_PROCESS_NOISE,
            'spike_threshold': inputs.config.multibeam_spike_threshold if beams else 0.0,
            'spike_sigmas': SPIKE_SIGMAS if beams else 0.0,
            'map_rmse': float(np.sqrt(np.mean(e_map ** 2))),
            'map_rmse_near': float(np.sqrt(np.mean(e_map[near] ** 2))),
            'position_rmse': float(np.sqrt(np.mean(dist ** 2))),
            'final_error': float(dist[-1]), 'nees_median': float(np.median(nees)),
            'updates': len(kept), 'duration': duration,
            'filter_ms_per_ping': 1e3 * st.filter_seconds / max(st.updates, 1),
            'pipeline_ms_per_ping': 1e3 * wall / max(len(kept), 1),
            'load_average': os.getloadavg()[0], 'niceness': os.nice(0)}


def time_ping(beams: int = 128, repeats: int = 200, method: str = 'local',
              **extra: Any) -> dict[str, float]:
    """Best-of-``repeats`` and median wall and CPU time (ms) of one ``update_points`` with
    ``beams`` beams over the 120° swath at ``ALTITUDE``, on the local filter's state after a
    minute of a jacksboro survey (the active tiles of a survey in progress)."""
    from wiener_mapping.filters.points import PingErrors
    rec_mapper = OnlineMapper(config(method, **extra))
    seabed = terrain('jacksboro_a', 0)
    log = simulate(seabed, 0, duration=60.0)
    feed(rec_mapper, log)
    filt, state = rec_mapper._filter, rec_mapper._state   # noqa: SLF001 (a bench probe)
    angles = np.linspace(-SWATH / 2, SWATH / 2, beams)
    offsets = np.stack([np.zeros(beams), ALTITUDE * np.tan(angles)], axis=1)
    x = np.asarray(state.position)
    y = seabed.depth(x + offsets)
    r = np.full(beams, SONAR_VARIANCE)
    rng = np.random.default_rng(0)
    errors = PingErrors(rng.normal(0, 0.05, (beams, 2)), rng.normal(0, 0.05, (beams, 2, 2)),
                        np.tile([0.0, 0.005], (beams, 1)),
                        np.concatenate([HEADING_STD * offsets[:, ::-1, None] * [[1.0], [-1.0]],
                                        np.zeros((beams, 2, 1))], axis=2))
    # a ping whose swath brings tiles into the state (the vehicle's first ping over them),
    # and the pings after it, whose tiles are already active (most pings: the swath moves
    # by a fraction of a tile from one ping to the next)
    activating = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        new, _ = filt.update_points(state, y, offsets, r, errors)
        activating.append(time.perf_counter() - t0)
    # wall time, and the process's CPU time: on a shared machine the wall median grows with
    # the load (the process waits for a CPU), the CPU time is the cost itself
    times, cpu = [], []
    for _ in range(repeats):
        c0, t0 = time.process_time(), time.perf_counter()
        filt.update_points(new, y, offsets, r, errors)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return {'beams': beams, 'best_ms': 1e3 * min(times),
            'median_ms': 1e3 * float(np.median(times)),
            'cpu_median_ms': 1e3 * float(np.median(cpu)), 'cpu_best_ms': 1e3 * min(cpu),
            'activating_best_ms': 1e3 * min(activating),
            'activating_median_ms': 1e3 * float(np.median(activating)),
            'active': int(getattr(new, 'features', np.zeros(0)).size),
            'load_average': os.getloadavg()[0]}


def _spike(threshold: float, sigmas: float) -> str:
    """The spike test of a run: ``—`` (none), ``1 m`` (fixed) or ``1 m, 4σ`` (with its robust
    scale)."""
    if not threshold:
        return '—'
    return f'{threshold:g} m' + (f', {sigmas:g}σ' if sigmas else '')


def beams_table(records: list[dict[str, Any]]) -> str:
    """Markdown table: single beam against multibeam, medians over seeds, and the medians of
    the per-survey ratios single / multibeam (× better)."""
    groups: dict[tuple[str, str, float, int], list[dict[str, Any]]] = defaultdict(list)
    for r in records:
        # runs before these fields existed had 2 % beam outliers and no spike test
        # a spike test before its robust scale had a fixed threshold only (spike_sigmas 0)
        name = r['terrain'] + (' (known map)' if r.get('known_map') else '')
        groups[(name, json.dumps(r['settings'], sort_keys=True),
                r.get('beam_outlier', 0.02), r['beams'],
                _spike(r.get('spike_threshold', 0.0), r.get('spike_sigmas', 0.0)))].append(r)
    lines = ['| terrain | settings | beam outliers | spike test | beams | runs | '
             'map RMSE box, m | position RMSE, m | map ×better | position ×better | NEES | '
             'filter ms/ping |', '|' + '---|' * 12]
    # the single-beam run of the same survey (terrain and seed) is the reference of a row
    single = {(r['terrain'], r['seed']): r for r in records
              if r['beams'] == 0 and not r.get('known_map')}
    for key in sorted(groups):
        g = groups[key]

        def ratio(name: str) -> str:
            rs = [single[(r['terrain'], r['seed'])][name] / r[name] for r in g
                  if (r['terrain'], r['seed']) in single]
            return f'{_med(rs):.1f}' if rs and (key[3] or 'known' in key[0]) else '—'
        lines.append(
            f'| {key[0]} | {key[1]} | {"—" if not key[3] else f"{100 * key[2]:g} %"} | '
            f'{key[4]} | '
            f'{key[3] or "single"} | {len(g)} | '
            f'{_med([r["map_rmse"] for r in g]):.3f} | {_med([r["position_rmse"] for r in g]):.2f} | '
            f'{ratio("map_rmse")} | {ratio("position_rmse")} | '
            f'{_med([r["nees_median"] for r in g]):.2f} | '
            f'{_med([r["filter_ms_per_ping"] for r in g]):.2f} |')
    return '\n'.join(lines)


def _beams_task(task: tuple[str, int, int, str, bool, dict[str, Any]]) -> dict[str, Any]:
    t, seed, b, m, known, extra = task
    return run_beams(t, seed, b, m, known, **extra)


def cmd_beams(a: argparse.Namespace) -> int:
    base = json.loads(a.set) if a.set else {}
    multi = json.loads(a.beam_set) if a.beam_set else {}
    if a.summary:
        recs = [r for r in load(a.results) if a.seeds is None or r['seed'] < a.seeds]
        print(beams_table(recs))
        return 0
    if a.timing:
        for b in a.beams:
            if b:
                t = time_ping(b, method=a.method, **{**base, **multi})
                print(f'update_points, {b} beams, {t["active"]} active coefficients: best '
                      f'{t["best_ms"]:.2f} ms, median {t["median_ms"]:.2f} ms of 200 (CPU time best '
                      f'{t["cpu_best_ms"]:.2f} ms, median {t["cpu_median_ms"]:.2f} ms); a ping '
                      f'that activates its tiles: best {t["activating_best_ms"]:.2f} ms, '
                      f'median {t["activating_median_ms"]:.2f} ms (load '
                      f'{t["load_average"]:.2f}, {os.cpu_count()} CPUs)', flush=True)
        return 0
    def extra(b: int) -> dict[str, Any]:
        return {**base, **multi} if b else base
    global BEAM_OUTLIER, SIM_PROCESS_NOISE, TRACE_DIR, BEAMS_DURATION_S
    BEAM_OUTLIER = a.beam_outlier             # before the worker processes fork
    BEAMS_DURATION_S = a.duration
    SIM_PROCESS_NOISE = a.sim_process_noise
    TRACE_DIR = a.trace
    from wiener_mapping.stream.vehicle import SPIKE_SIGMAS, VehicleConfig
    spike = _spike(VehicleConfig().multibeam_spike_threshold, SPIKE_SIGMAS)
    done = {(r['terrain'], int(r['seed']), int(r['beams']), json.dumps(r['settings'], sort_keys=True),
             r.get('beam_outlier', 0.02) if r['beams'] else 0.0,
             _spike(r.get('spike_threshold', 0.0), r.get('spike_sigmas', 0.0)) if r['beams']
             else '—', bool(r.get('known_map'))) for r in load(a.results)}
    tasks = [(t, seed, b, a.method, a.known_map, extra(b))
             for seed in range(a.first_seed, a.seeds)
             for t in a.terrains for b in a.beams
             if (t, seed, b, json.dumps({**METHODS[a.method], **extra(b)}, sort_keys=True),
                 a.beam_outlier if b else 0.0, spike if b else '—', a.known_map) not in done]
    print(f'{len(tasks)} runs to do', file=sys.stderr)
    failures = _append_records(_beams_task, tasks, a, lambda rec: (
        f'beams {rec["beams"]}: map {rec["map_rmse"]:.3f} m, position '
        f'{rec["position_rmse"]:.2f} m, NEES {rec["nees_median"]:.2f}, '
        f'{rec["filter_ms_per_ping"]:.2f} ms/ping'))
    print(beams_table([r for r in load(a.results) if r['seed'] < a.seeds]))
    return 1 if failures else 0


def drift_table(trace: dict[str, np.ndarray]) -> str:
    """Where a run's position error grows: per survey line (leg i along y = 4i m; a ping
    belongs to the nearest leg by its true y), the updates in the line's straight part and in
    the turns (true x within ``LINE_SPACING / 2`` of the box's ends, where the semicircles
    are), the error (m) at the line's first and last update, its largest, the RMS error, and
    the median NEES."""
    truth, err = trace['truth'], trace['estimate'] - trace['truth']
    dist = np.hypot(err[:, 0], err[:, 1])
    t = (trace['stamp_ns'] - trace['stamp_ns'][0]) / NS_PER_S
    leg = np.rint((truth[:, 1] - BOX[2]) / LINE_SPACING).astype(int)
    turn = (truth[:, 0] < BOX[0] + LINE_SPACING / 2) | (truth[:, 0] > BOX[1] - LINE_SPACING / 2)
    rows = ['| line | y, m | time, s | updates (turn) | error first, m | error last, m | '
            'error max, m | RMS error (line / turn), m | along / across at the end, m | NEES |',
            '|---|---|---|---|---|---|---|---|---|---|']
    # runs of consecutive updates on one leg: the survey flies each leg once
    change = np.flatnonzero(np.diff(leg)) + 1
    for idx in np.split(np.arange(leg.size), change):
        if idx.size < 5:      # the crossing between two legs in a turn
            continue
        d, tr = dist[idx], turn[idx]
        rms_line = math.sqrt(float(np.mean(d[~tr] ** 2))) if (~tr).any() else math.nan
        rms_turn = math.sqrt(float(np.mean(d[tr] ** 2))) if tr.any() else math.nan
        rows.append(f'| {leg[idx[0]]} | {BOX[2] + LINE_SPACING * leg[idx[0]]:.0f} | '
                    f'{t[idx[0]]:.0f}–{t[idx[-1]]:.0f} | {idx.size} ({int(tr.sum())}) | '
                    f'{d[0]:.2f} | {d[-1]:.2f} | {d.max():.2f} | {rms_line:.2f} / '
                    f'{rms_turn:.2f} | {err[idx[-1], 0]:+.2f} / {err[idx[-1], 1]:+.2f} | '
                    f'{float(np.median(trace["nees"][idx])):.2f} |')
    return '\n'.join(rows)


def dead_reckoning_error(terrain_name: str, seed: int, times: Sequence[float]) -> list[float]:
    """The dead-reckoning position error (m) of a ``beams`` survey at ``times`` (s): the
    simulated vehicle's measured velocity integrated (Euler, held over each tick, as the
    simulator applies it) against its true position; no map, no filter. On the first line
    the mapper has no map to correct it, so this is what any run carries at its end."""
    vehicle = vehicle_simulator(terrain(terrain_name, seed), seed, 0)
    out, dr, want = [], None, sorted(times)
    for _ in range(round(max(want) / VELOCITY_DT) + 1):
        tk = vehicle.tick().tick
        if dr is None:
            dr = np.asarray(tk.position, dtype=np.float64).copy()
        while want and tk.time >= want[0] - 1e-9:
            out.append(float(np.hypot(*(dr - tk.position))))
            want.pop(0)
        dr = dr + VELOCITY_DT * np.asarray(tk.velocity)
    return out


def cmd_drift(a: argparse.Namespace) -> int:
    """Print :func:`drift_table` of the traces written by ``beams --trace`` and the dead
    reckoning's error at the end of the first line for ``--dr-seeds``."""
    for seed in range(a.dr_seeds):
        e = dead_reckoning_error(a.terrain, seed, [a.first_line, DURATION_S])
        print(f'{a.terrain} seed {seed}: dead reckoning error {e[0]:.2f} m at {a.first_line:g} s '
              f'(the end of the first line), {e[1]:.2f} m at {DURATION_S:g} s')
    for b in a.beams:
        path = trace_path(a.trace, a.terrain, a.seed, b)
        with np.load(path) as f:
            trace = dict(f)
        print(f'{a.terrain} seed {a.seed}, {b or "single"} beams ({path}):')
        print(drift_table(trace))
    return 0


def cmd_pings(a: argparse.Namespace) -> int:
    """Print :func:`ping_table` of a multibeam run traced by ``beams --trace``."""
    path = trace_path(a.trace, a.terrain, a.seed, a.beams)
    with np.load(path) as f:
        trace = dict(f)
    print(f'{a.terrain} seed {a.seed}, {a.beams} beams ({path}):')
    print(ping_table(trace, a.window))
    return 0


def cmd_drops(a: argparse.Namespace) -> int:
    """Print :func:`beam_drops` per terrain, seed and beam count."""
    global BEAMS_DURATION_S
    BEAMS_DURATION_S = a.duration
    print('| terrain | seed | beams | corrupted | dropped above the sonar | spiked | passed | '
          'uncorrupted spiked | spike test total |\n|---|---|---|---|---|---|---|---|---|')
    for name in a.terrains:
        for seed in range(a.first_seed, a.seeds):
            for b in a.beams:
                d = beam_drops(name, seed, b)
                print(f'| {name} | {seed} | {b} | {d["corrupted"]} | {d["corrupted_above"]} | '
                      f'{d["corrupted_spiked"]} | {d["corrupted_passed"]} | '
                      f'{d["clean_spiked"]} ({100 * d["clean_spiked"] / d["clean"]:.2f} %) | '
                      f'{d["corrupted_spiked"] + d["clean_spiked"]} |', flush=True)
    return 0


def cmd_floor(a: argparse.Namespace) -> int:
    """The local model's representational floor (docs/multibeam.md §9, §12): the RMSE over the
    box (``GRID_STEP`` grid) of the ridge fit (:func:`grid_ridge_fit`, on ``FIT_BOX``) of
    the model to the true terrain, per terrain, ``seabed_length_scale`` and
    ``seabed_lattice_scale`` (the lattices' spacing is proportional to it; 0: the length
    scale; the length scale sets the lattices' weights, so which lattices are kept). No filter
    of that model maps the box better."""
    fit = grid_points(FIT_BOX)
    box = grid_points()
    print('| terrain | seed | seabed_length_scale, m | seabed_lattice_scale, m | finest bump '
          'spacing, m | coefficients | ridge-fit RMSE on the box, m |\n'
          '|---|---|---|---|---|---|---|')
    for name in a.terrains:
        for seed in range(a.seeds):
            seabed = terrain(name, seed)
            for ell in a.length_scales:
                for lattice in a.lattice_scales:
                    model = config('local', seabed_length_scale=ell,
                                   seabed_lattice_scale=lattice).model
                    theta = grid_ridge_fit(model, FIT_BOX, seabed.depth(fit))
                    err = model.features(box) @ theta - seabed.depth(box)
                    spacing = model.spacing * float(model.scale_widths.min())
                    print(f'| {name} | {seed} | {ell:g} | {lattice or ell:g} | {spacing:.2f} | '
                          f'{model.size} | {math.sqrt(float(np.mean(err ** 2))):.3f} |',
                          flush=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    sub = p.add_subparsers(dest='cmd', required=True)
    r = sub.add_parser('run', help='run surveys and append the records')
    r.add_argument('--terrains', nargs='+', default=list(DEFAULT_TERRAINS), choices=TERRAINS)
    r.add_argument('--methods', nargs='+', default=list(DEFAULT_METHODS), choices=METHODS)
    r.add_argument('--seeds', type=int, default=20, help='number of seeds')
    r.add_argument('--first-seed', type=int, default=0,
                   help='the first seed (the runs are seeds first-seed .. first-seed + seeds - 1)')
    r.add_argument('--workers', type=int, default=2)
    r.add_argument('--nice', type=int, default=15)
    r.add_argument('--scheduler', default=None, metavar='ADDRESS',
                   help='run on a dask.distributed cluster (tcp://host:8786) instead of local '
                        'worker processes')
    r.add_argument('--no-references', action='store_true')
    r.add_argument('--quiet', action='store_true')
    r.add_argument('--results', type=Path, default=RESULTS)
    r.set_defaults(func=cmd_run)
    s = sub.add_parser('summary', help='print the table of medians')
    s.add_argument('--terrains', nargs='+', choices=TERRAINS)
    s.add_argument('--methods', nargs='+', choices=METHODS)
    s.add_argument('--seeds', type=int)
    s.add_argument('--results', type=Path, default=RESULTS)
    s.set_defaults(func=cmd_summary)
    c = sub.add_parser('cost', help='cost per update, 60 m and 240 m boxes, one process')
    c.add_argument('--method', default='local', choices=METHODS)
    c.add_argument('--duration', type=float, default=DURATION_S,
                   help='simulated seconds of each survey (s; at most the 60 m plan, 900 s)')
    c.add_argument('--profile', action='store_true',
                   help='print a profile of each box (thread CPU time; slows the updates)')
    c.set_defaults(func=cmd_cost)
    b = sub.add_parser('beams', help='single beam against multibeam on the same surveys')
    b.add_argument('--terrains', nargs='+', default=['jacksboro_a', 'fractal'], choices=TERRAINS)
    b.add_argument('--beams', nargs='+', type=int, default=[0, 32, 128],
                   help='0: the single-beam altimeter')
    b.add_argument('--method', default='local', choices=METHODS)
    b.add_argument('--set', default=None, metavar='JSON',
                   help='extra estimator parameters, e.g. \'{"residual_std": 0.0}\'')
    b.add_argument('--beam-set', default=None, metavar='JSON',
                   help='extra estimator parameters of the multibeam runs only')
    b.add_argument('--beam-outlier', type=float, default=BEAM_OUTLIER,
                   help='share of the beams with a ±5 m range error')
    b.add_argument('--sim-process-noise', type=float, default=PROCESS_NOISE,
                   help='velocity process-noise density of the simulated vehicle (m^2/s); '
                   'give the filter the same with --set \'{"process_noise": [Q]}\'')
    b.add_argument('--seeds', type=int, default=5)
    b.add_argument('--first-seed', type=int, default=0,
                   help='run the seeds from this one to --seeds - 1')
    b.add_argument('--workers', type=int, default=2)
    b.add_argument('--nice', type=int, default=15,
                   help='niceness increment of the runs (of this process with --workers 1)')
    b.add_argument('--known-map', action='store_true',
                   help='start from the ridge fit of the model to the true terrain (prior '
                   'variance 1e-6 m²): localization against a known map')
    b.add_argument('--timing', action='store_true', help='only time one ping update per B')
    b.add_argument('--summary', action='store_true', help='only print the table')
    b.add_argument('--results', type=Path, default=BEAMS_RESULTS)
    b.add_argument('--duration', type=float, default=None,
                   help='simulated seconds (the first lines of the 900 s plan; use another '
                   '--results: the records of a shorter survey are not comparable)')
    b.add_argument('--trace', type=Path, default=None, metavar='DIR',
                   help='write each run\'s per-update track to DIR (for drift)')
    b.set_defaults(func=cmd_beams)
    d = sub.add_parser('drift', help='where the position error of a traced beams run grows')
    d.add_argument('--terrain', default='fractal', choices=TERRAINS)
    d.add_argument('--seed', type=int, default=2)
    d.add_argument('--beams', nargs='*', type=int, default=[32, 0])
    d.add_argument('--trace', type=Path, required=True, metavar='DIR')
    d.add_argument('--dr-seeds', type=int, default=0,
                   help='also print the dead reckoning error of seeds 0..N-1')
    d.add_argument('--first-line', type=float, default=54.0,
                   help='time (s) at the end of the first line')
    d.set_defaults(func=cmd_drift)
    g = sub.add_parser('pings', help='per ping of a traced multibeam run: NIS, corrections, '
                       'position spread')
    g.add_argument('--terrain', default='topobathy', choices=TERRAINS)
    g.add_argument('--seed', type=int, default=1)
    g.add_argument('--beams', type=int, default=32)
    g.add_argument('--trace', type=Path, required=True, metavar='DIR')
    g.add_argument('--window', type=float, default=10.0, help='seconds per row')
    g.set_defaults(func=cmd_pings)
    k = sub.add_parser('drops', help='the beams the range checks of beams runs drop, '
                       'without the filter')
    k.add_argument('--terrains', nargs='+', default=['jacksboro_a', 'fractal'], choices=TERRAINS)
    k.add_argument('--beams', nargs='+', type=int, default=[32, 128])
    k.add_argument('--seeds', type=int, default=2)
    k.add_argument('--first-seed', type=int, default=0)
    k.add_argument('--duration', type=float, default=None, help='simulated seconds (default: '
                   'the survey)')
    k.set_defaults(func=cmd_drops)

    f = sub.add_parser('floor', help='ridge-fit RMSE of the local model to the true terrains')
    f.add_argument('--terrains', nargs='+', default=list(TERRAINS), choices=TERRAINS)
    f.add_argument('--seeds', type=int, default=1)
    f.add_argument('--length-scales', nargs='+', type=float, default=[8.0, 6.0, 5.0])
    f.add_argument('--lattice-scales', nargs='+', type=float, default=[0.0],
                   help='seabed_lattice_scale values (m; 0: the length scale)')
    f.set_defaults(func=cmd_floor)
    a = p.parse_args(argv)
    return int(a.func(a))


if __name__ == '__main__':
    sys.exit(main())
