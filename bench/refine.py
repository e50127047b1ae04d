#!/usr/bin/env python3
"""Refinement benchmark: the online filter against the survey-scale refinement, side by side.

Every run simulates a survey of ``bench/surveys.py`` (lawnmower or multisine, 600 s; seabed
relief ``mild`` or ``medium`` on the thesis frequencies), feeds it message by message through
:class:`~wiener_mapping.stream.mapper.OnlineMapper` with the node's defaults (joint filter, 2σ
saturation, 4σ gate), then refines the refine window — the whole survey — exactly as
``~/refine`` does (``mapper.begin_refine().run()``, ``refine_method: survey``). Generators, so
that the defaults are judged on data they were not tuned on:

* ``default``: the survey bench's (process noise on the track, 5 Hz sonar with 20 ms stamp
  jitter, 5 % dropouts, 2 % outliers of 5 m);
* ``velocity_noise``: the vehicle follows the profile exactly and the *measured* velocity
  carries the noise (white, the same density) plus an unmodelled constant current of
  5 mm/s per axis, so the dead-reckoning error is not the model's random walk;
* ``faults``: 15 % dropouts, 5 % outliers, and three sonar gaps of 15 s (the velocity goes
  on), which put 15 m²-scale position covariances into the window.

Measured per run, for the online filter (at the window's samples: the accepted pairs) and for
the refinement: θ error ``‖θ − θ̂‖²`` (m²); map RMSE ``√mean (h_θ̂ − h_θ)²`` over a 0.25 m grid
within 2 m of the true track (m); path RMSE with errors folded modulo the seabed's lattice
(docs/model.md §7; m); the median NEES of the poses against their covariances (χ²₂: median
1.39 when consistent); the refinement's iterations and seconds. For scale, ``known_map``: the
same smoother with the true θ (the path's bound: what a perfect map allows). A run whose
online estimate diverged (final error above 1.5 m, ``bench/surveys.py``) is reported but left
out of the ratios: the refinement starts from its path and cannot repair it.

Subcommands::

    python bench/refine.py run --seeds 20 --workers 2 --nice 15   # results/refine.jsonl
    python bench/refine.py summary                               # the table of docs/refinement.md
    python bench/refine.py cost --sizes 1000 10000 100000        # seconds vs pairs, one run
    python bench/refine.py convergence --seeds 5                 # coupled vs plain alternation
    python bench/refine.py theta --seeds 8 --workers 2 --nice 15  # the θ diagnosis
    python bench/refine.py seabed --method local --seeds 5 --workers 1 --nice 15  # real seabeds
    python bench/refine.py beams --seeds 3 --workers 1 --nice 15  # multibeam real seabeds
"""

from __future__ import annotations

import os

for _var in ('OMP_NUM_THREADS', 'OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS'):
    os.environ.setdefault(_var, '1')

import argparse
import contextlib
import cProfile
import dataclasses
import hashlib
import json
import math
import pickle
import platform
import pstats
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from scipy.spatial import cKDTree
from tqdm import tqdm

sys.path.insert(0, str(Path(__file__).resolve().parent))
import surveys as sv  # noqa: E402  (the survey bench's generator and pipeline feed)

from wiener_mapping.batch.smoother import refine_survey  # noqa: E402
from wiener_mapping.metrics import theta_error, track_errors  # noqa: E402
from wiener_mapping.models import FourierBasis  # noqa: E402
from wiener_mapping.stream.mapper import OnlineMapper  # noqa: E402
from wiener_mapping.stream.refine_window import RefineTask, run_task  # noqa: E402
from wiener_mapping.tools.executor import run_tasks  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / 'bench' / 'results' / 'refine.jsonl'
COST = ROOT / 'bench' / 'results' / 'refine_cost.jsonl'
CONVERGENCE = ROOT / 'bench' / 'results' / 'refine_convergence.jsonl'
THETA = ROOT / 'bench' / 'results' / 'refine_theta.jsonl'
SEABED = ROOT / 'bench' / 'results' / 'refine_seabed.jsonl'
SEABED_PRIOR = ROOT / 'bench' / 'results' / 'refine_seabed_prior.jsonl'
BEAMS = ROOT / 'bench' / 'results' / 'refine_beams.jsonl'

SURVEYS = ('lawnmower', 'multisine')
RELIEFS = ('mild', 'medium')
GENERATORS = ('default', 'velocity_noise', 'faults')
#: Map error is measured this close to the true track (m), on a grid of this spacing (m).
MAP_RADIUS_M = 2.0
MAP_GRID_M = 0.25
#: The unmodelled current of the velocity_noise generator (m/s per axis).
CURRENT_MS = 0.005
#: The faults generator's sonar gaps: count and length (s).
GAPS, GAP_S = 3, 15.0
#: Relinearizations of the known-map smoother (θ fixed, the state step only).
KNOWN_MAP_PASSES = 3


def simulate(survey: str, relief: str, seed: int, generator: str,
             duration_s: float = sv.DURATION_S) -> tuple[Any, Any]:
    """Seabed and log of one run of ``generator`` (module docstring)."""
    if generator == 'default':
        return sv.simulate(survey, relief, seed, duration_s=duration_s)
    if generator == 'velocity_noise':
        seabed, log = sv.simulate(survey, relief, seed, duration_s=duration_s,
                                  process_noise_density=0.0)
        rng = np.random.default_rng([seed, 1])
        noise = rng.normal(size=log.velocities.shape) * math.sqrt(sv.PROCESS_NOISE
                                                                  / sv.VELOCITY_DT)
        return seabed, dataclasses.replace(log, velocities=log.velocities + noise + CURRENT_MS)
    if generator == 'faults':
        seabed, log = sv.simulate(survey, relief, seed, duration_s=duration_s,
                                  dropout_probability=0.15, outlier_probability=0.05)
        starts = np.linspace(0.2, 0.8, GAPS) * duration_s
        keep = np.ones(log.sonar_times.shape, dtype=bool)
        for t0 in starts:
            keep &= ~((log.sonar_times >= t0) & (log.sonar_times < t0 + GAP_S))
        fields = ('sonar_times', 'sonar_depths', 'sonar_true_depths', 'sonar_positions',
                  'sonar_outliers')
        return seabed, dataclasses.replace(log, **{f: getattr(log, f)[keep] for f in fields})
    msg = f'unknown generator {generator!r}'
    raise ValueError(msg)


def map_rmse(model: Any, theta_true: np.ndarray, theta: np.ndarray,
             track: np.ndarray) -> float:
    """RMSE (m) of ``h_θ − h_θtrue`` on a grid within :data:`MAP_RADIUS_M` of ``track``."""
    lo, hi = track.min(axis=0) - MAP_RADIUS_M, track.max(axis=0) + MAP_RADIUS_M
    xx, yy = np.meshgrid(np.arange(lo[0], hi[0], MAP_GRID_M), np.arange(lo[1], hi[1], MAP_GRID_M))
    pts = np.stack([xx.ravel(), yy.ravel()], axis=1)
    dist, _ = cKDTree(track).query(pts, distance_upper_bound=MAP_RADIUS_M)
    pts = pts[np.isfinite(dist)]
    return float(np.sqrt(np.mean((model.features(pts) @ (theta - theta_true)) ** 2)))


def _path_figures(task: RefineTask, states: np.ndarray, covs: np.ndarray, ping_ns: np.ndarray,
                  log: Any, model: Any) -> tuple[float, float]:
    """Path RMSE (folded, m) and median NEES of ``states`` at the window's stamps."""
    err = track_errors(task.stamps_ns, states, ping_ns, log.sonar_positions, model=model,
                       covariances=covs)
    assert err.nees is not None
    return err.rmse(wrapped=True), float(np.median(err.nees))


def run_one(survey: str, relief: str, generator: str, seed: int) -> dict[str, Any]:
    """One run: online filter, refinement and the known-map smoother (module docstring)."""
    seabed, log = simulate(survey, relief, seed, generator)
    mapper = OnlineMapper(sv.mapper_config(seabed, 'joint'))
    updates, ping_ns, _ = sv.feed(mapper, log)
    job = mapper.begin_refine()
    task = job.task
    t0 = time.perf_counter()
    result = job.run()
    seconds = time.perf_counter() - t0
    model = task.model
    truth_at = track_errors(task.stamps_ns, task.initial_states, ping_ns, log.sonar_positions)
    true_track = task.initial_states[truth_at.inside] - truth_at.error
    on_rmse, on_nees = _path_figures(task, task.initial_states, task.initial_states_cov,
                                     ping_ns, log, model)
    ref_rmse, ref_nees = _path_figures(task, result.states, result.states_cov, ping_ns, log,
                                       model)
    known_states, known_cov = task.initial_states, task.initial_states_cov
    for _ in range(KNOWN_MAP_PASSES):   # θ fixed: each call is one posterior relinearization
        known = refine_survey(model, task.record, task.x0_mean, task.x0_cov, seabed.theta,
                              1e-12 * np.eye(model.size), task.process_noise,
                              initial_states=known_states, initial_states_cov=known_cov,
                              initial_theta=seabed.theta, saturation=task.saturation)
        known_states, known_cov = known.states, known.states_cov
    known_rmse, _ = _path_figures(task, known.states, known.states_cov, ping_ns, log, model)
    all_err = track_errors(np.array([u.stamp_ns for u in updates]),
                           np.array([u.position for u in updates]), ping_ns,
                           log.sonar_positions, model=model)
    dist = np.hypot(all_err.wrapped[:, 0], all_err.wrapped[:, 1])
    final = float(dist[-max(1, len(dist) // 10):].mean())
    online_theta = updates[-1].theta
    est = result.estimate
    known_theta, known_bound = known_position_theta(task, true_track, truth_at.inside,
                                                    est.weights)
    return {
        'survey': survey, 'relief': relief, 'generator': generator, 'seed': seed,
        'pairs': result.samples,
        'online_diverged': bool(not math.isfinite(final) or final > sv.DIVERGED_M),
        'online_theta_error': float(theta_error(seabed.theta, online_theta)),
        'refined_theta_error': float(theta_error(seabed.theta, result.theta)),
        'online_map_rmse': map_rmse(model, seabed.theta, online_theta, true_track),
        'refined_map_rmse': map_rmse(model, seabed.theta, result.theta, true_track),
        'online_path_rmse': on_rmse, 'refined_path_rmse': ref_rmse,
        'known_map_path_rmse': known_rmse,
        'known_position_theta_error': float(theta_error(seabed.theta, known_theta)),
        'known_position_theta_bound': known_bound,
        'online_nees_median': on_nees, 'refined_nees_median': ref_nees,
        'iterations': est.iterations, 'converged': bool(est.converged), 'seconds': seconds,
    }


def known_position_theta(task: RefineTask, true_track: np.ndarray, inside: np.ndarray,
                         weights: np.ndarray) -> tuple[np.ndarray, float]:
    """The Bayesian linear regression of θ on the window's depths at the *true* positions
    (the window's θ prior, the refinement's robust weights): the θ no estimator that must also
    find the path can beat on average, and its expected error ``tr Σ`` (m²)."""
    phi = task.model.features(true_track)
    y, r = task.record.depths[inside], task.record.variances[inside]
    w = weights[inside] / r
    prior_info = np.linalg.inv(task.theta_cov)
    info = prior_info + (phi * w[:, None]).T @ phi
    theta = np.linalg.solve(info, prior_info @ task.theta_mean + phi.T @ (w * y))
    return theta, float(np.trace(np.linalg.inv(info)))


def _joint_gauss_newton_theta(task: RefineTask, est: Any) -> np.ndarray:
    """θ of the joint Gaussian of (path, θ) linearized at the refinement's solution (the
    θ-marginal mean of the arrow precision, docs/refinement.md §5): one Gauss–Newton step."""
    from scipy.linalg import cho_solve_banded

    import wiener_mapping.batch.smoother as sm
    rec = task.record
    y, r = rec.depths, rec.variances
    chain = sm._Chain(rec, task.x0_mean, task.x0_cov, task.process_noise)
    prior_info = np.linalg.inv(task.theta_cov)
    m, P, th = est.states, est.states_cov, est.theta
    lin = sm._linearize(task.model, m, P, th, est.theta_cov, y, r, task.saturation)
    g = np.einsum('tkj,k->tj', lin.jac, th)
    w = lin.weight / (np.maximum(lin.relief - sm._quad2(g, P), 0.0) + r)
    t1, k = m.shape[0], task.model.size
    cb = sm._factor(chain.diag + (g[:, :, None] * g[:, None, :]) * w[:, None, None], chain.sub)
    z = y + np.einsum('ti,ti->t', g, m)
    eta_x = (chain.eta + g * (w * z)[:, None]).reshape(2 * t1)
    border = ((g * w[:, None])[:, :, None] * lin.mean[:, None, :]).reshape(2 * t1, k)
    schur = (prior_info + (lin.mean * w[:, None]).T @ lin.mean
             - border.T @ cho_solve_banded((cb, True), border, check_finite=False))
    rhs = (prior_info @ task.theta_mean + lin.mean.T @ (w * z)
           - border.T @ cho_solve_banded((cb, True), eta_x, check_finite=False))
    return np.linalg.solve(schur, rhs)


def theta_one(survey: str, relief: str, generator: str, seed: int) -> dict[str, Any]:
    """Why the refined θ is not better than the online filter's (docs/refinement.md §8): the
    θ errors (m²) of the online filter, the refinement, the refinement with ε = 10⁻⁷ (the
    stopping rule), without robust weights, the joint Gauss–Newton θ at its solution, the
    regression on the refined path, the known-position regression with the refined path's
    mean error added (the frame shift alone), and the known-position regression with its
    bound."""
    seabed, log = simulate(survey, relief, seed, generator)
    mapper = OnlineMapper(sv.mapper_config(seabed, 'joint'))
    updates, ping_ns, _ = sv.feed(mapper, log)
    task = mapper.begin_refine().task
    est, _ = run_task(task)
    at = track_errors(task.stamps_ns, task.initial_states, ping_ns, log.sonar_positions)
    true_track = task.initial_states[at.inside] - at.error

    def err(theta: np.ndarray) -> float:
        return float(theta_error(seabed.theta, theta))

    def variant(**kw: Any) -> np.ndarray:
        t = dataclasses.replace(task, **kw)
        return run_task(t)[0].theta

    known, bound = known_position_theta(task, true_track, at.inside, est.weights)
    on_path, _ = known_position_theta(task, est.states[at.inside], at.inside, est.weights)
    # the refined path's mean error (a shift of the whole frame, which a map absorbs) alone
    shift = np.mean(est.states[at.inside] - true_track, axis=0)
    shifted, _ = known_position_theta(task, true_track + shift, at.inside, est.weights)
    return {'survey': survey, 'relief': relief, 'generator': generator, 'seed': seed,
            'online': err(updates[-1].theta), 'refined': err(est.theta),
            'refined_eps_1e-7': err(variant(epsilon=1e-7, max_iterations=1000)),
            'refined_no_saturation': err(variant(saturation=None)),
            'joint_gauss_newton': err(_joint_gauss_newton_theta(task, est)),
            'regression_on_refined_path': err(on_path),
            'known_position_shifted': err(shifted), 'frame_shift_m': float(np.hypot(*shift)),
            'known_position': err(known), 'known_position_bound': bound}


def _theta_task(task: tuple[str, str, str, int]) -> dict[str, Any]:
    return theta_one(*task)


def cmd_theta(a: argparse.Namespace) -> int:
    """The θ diagnosis of :func:`theta_one`: medians and how often each beats the online θ."""
    done = {_key(r) for r in sv.load(THETA)}
    tasks = [(s, rel, g, seed) for s in a.surveys for rel in a.reliefs for g in a.generators
             for seed in range(a.seeds) if (s, rel, g, seed) not in done]
    failures = _append(THETA, run_tasks(_theta_task, tasks, workers=a.workers,
                                        scheduler=a.scheduler, nice=a.nice), len(tasks), a.quiet)
    rows = sv.load(THETA)
    fields = ('online', 'refined', 'refined_eps_1e-7', 'refined_no_saturation',
              'joint_gauss_newton', 'regression_on_refined_path', 'known_position_shifted',
              'known_position', 'known_position_bound')
    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        groups[(r['survey'], r['relief'])].append(r)
    groups[('all', '')] = rows
    print('| survey | relief | runs | ' + ' | '.join(fields) + ' |')
    print('|' + '---|' * (3 + len(fields)))
    for (survey, relief), g in groups.items():
        cells = []
        for f in fields:
            med = _median([r[f] for r in g])
            better = 100 * np.mean([r[f] <= r['online'] for r in g])
            cells.append(f'{med:.2g}' + ('' if f in ('online', 'known_position_bound')
                                         else f' ({better:.0f} %)'))
        print(f'| {survey} | {relief} | {len(g)} | ' + ' | '.join(cells) + ' |')
    return 1 if failures else 0


class _WithoutThetaCov:
    """The mapper, with the updates it returns cut down to copies of their small arrays: an
    update's arrays are views into the filter's state (``(K+2)²`` floats, 1.2 MB with a
    378-term map), so a 15-minute survey's list of updates otherwise keeps 10 GB of states."""

    def __init__(self, mapper: OnlineMapper) -> None:
        self._mapper = mapper

    def __getattr__(self, name: str) -> Any:
        return getattr(self._mapper, name)

    @staticmethod
    def _slim(updates: list[Any]) -> list[Any]:
        return [dataclasses.replace(u, **{
            f.name: None if f.name == 'theta_cov' else np.array(getattr(u, f.name))
            for f in dataclasses.fields(u) if isinstance(getattr(u, f.name), np.ndarray)})
            for u in updates]

    def add_depth(self, *args: Any) -> list[Any]:
        return self._slim(self._mapper.add_depth(*args))

    def add_velocity(self, *args: Any) -> list[Any]:
        return self._slim(self._mapper.add_velocity(*args))


def _window_task(mapper: OnlineMapper) -> RefineTask:
    """The refine window's task as :meth:`OnlineMapper.begin_refine` makes it, also for the
    local model (which the mapper refuses to refine: its θ moments are the active tiles')."""
    from wiener_mapping.stream.refine_window import make_task  # noqa: PLC0415

    window = mapper._window.begin(mapper.config.refine_method)          # noqa: SLF001
    try:
        return make_task(window, mapper._window_prior(window.prior),     # noqa: SLF001
                         mapper._summary, mapper.config)                 # noqa: SLF001
    finally:
        mapper._finish_refine()                                          # noqa: SLF001


def _refine_local(task: RefineTask, coarse_to_fine: bool = False, marginal_map: bool = False,
                  **override: Any) -> tuple[Any, float]:
    """The local refinement of a task with its options and overrides of its fields:
    ``(estimate, seconds)``."""
    from wiener_mapping.batch.local_map import refine_local  # noqa: PLC0415

    task = dataclasses.replace(task, **override)
    t0 = time.perf_counter()
    est = refine_local(task.model, task.record, task.x0_mean, task.x0_cov, task.theta_mean,
                       task.theta_cov, task.process_noise, residual_std=task.residual_std,
                       residual_length=task.residual_length,
                       initial_states=task.initial_states, initial_theta=task.initial_theta,
                       saturation=task.saturation, epsilon=task.epsilon,
                       max_iterations=task.max_iterations, coarse_to_fine=coarse_to_fine,
                       marginal_map=marginal_map)
    return est, time.perf_counter() - t0


#: Prior variance (m²) of every feature in the known-map bound: the map held at its fit.
KNOWN_MAP_VARIANCE = 1e-8


def seabed_one(terrain: str, seed: int, method: str = 'hsgp',
               duration_s: float | None = None, residual_std: float | None = None,
               coarse_to_fine: bool = False, marginal_map: bool = False,
               bounds: bool = False) -> dict[str, Any]:
    """One real-seabed survey of ``bench/real_seabed.py`` (15 min, 60 m box), mapped online and
    refined with the hsgp model as ``~/refine`` does: map RMSE over the box and within 2 m of
    the track (0.5 m grid), path RMSE at the window's samples, NEES, iterations, seconds.

    ``method``: ``'local'`` maps online with the local model (the real-seabed default) and
    refines the local model itself over its window (docs/refinement.md §10); ``'hsgp'`` maps
    online with the hsgp model and refines its window;
    ``'local_to_hsgp'`` maps online with the local model (the real-seabed default, seconds
    instead of minutes online) and refines its window — the same record, its filtered path as
    the first linearization — with the hsgp model from that model's prior.

    ``residual_std`` (m) and ``coarse_to_fine`` override the local refinement's residual
    (``refine_residual_std``) and stages (docs/refinement.md §10), ``marginal_map`` solves for
    the path under the map's marginal (§10); the record's ``method`` then names them
    (:func:`seabed_label`).

    ``bounds`` (local only) adds two refinements of the same window for scale, with the
    row's options: ``known_map_*``, the map known — every feature held at the ridge fit of
    the true terrain (:func:`real_seabed.grid_ridge_fit`, prior variance ``KNOWN_MAP_VARIANCE``),
    only path and residual solved, from the online path; ``true_start_*``, the refinement
    started from the true path and that fitted map (does it stay there?).
    """
    import real_seabed as rs    # noqa: PLC0415 (the real-seabed bench's generator)

    online_method = 'local' if method in ('local', 'local_to_hsgp') else method
    seabed, log, mapper, online_seconds = _seabed_online(terrain, seed, online_method,
                                                         duration_s)
    pts = rs.grid_points()
    online_map = mapper.seabed_grid(rs.GRID_STEP, 0.0, 10**7, points=pts)
    assert online_map is not None
    if method == 'local_to_hsgp':
        hsgp = rs.config('hsgp')
        mean, cov = hsgp.theta_prior
        task = dataclasses.replace(_window_task(mapper), model=hsgp.model, theta_mean=mean,
                                   theta_cov=cov, initial_theta=mean, initial_theta_cov=cov)
    else:
        job = mapper.begin_refine()
        job.cancel()
        task = job.task
    if method == 'local' and (residual_std is not None or coarse_to_fine or marginal_map):
        task = dataclasses.replace(task, residual_std=task.residual_std
                                   if residual_std is None else residual_std)
        est, seconds = _refine_local(task, coarse_to_fine, marginal_map)
    else:
        est, seconds = run_task(task)
    h_true = seabed.depth(pts)
    near = rs.near_track(pts, log.positions, rs.NEAR_TRACK_M)
    true = _true_path(log, task)

    def path(states: np.ndarray, covs: np.ndarray) -> tuple[float, float]:
        return _path_error(states, covs, true)

    out: dict[str, Any] = {'terrain': terrain, 'seed': seed,
                           'method': seabed_label(method, residual_std, coarse_to_fine,
                                                  marginal_map),
                           'online_jacobian_lag': mapper.config.jacobian_lag,
                           'K': task.model.size, 'pairs': task.samples,
                           'online_seconds': online_seconds}
    for name, depth, states, covs in (
            ('online', online_map.depth, task.initial_states, task.initial_states_cov),
            ('refined', task.model.features(pts) @ est.theta, est.states, est.states_cov)):
        e_map = depth - h_true
        rmse, nees = path(states, covs)
        out.update({f'{name}_map_rmse': float(np.sqrt(np.mean(e_map ** 2))),
                    f'{name}_map_rmse_track': float(np.sqrt(np.mean(e_map[near] ** 2))),
                    f'{name}_path_rmse': rmse, f'{name}_nees_median': nees})
    out.update({'iterations': est.iterations, 'converged': bool(est.converged),
                'seconds': seconds, 'load': os.getloadavg()[0],
                'refined_cost': est.cost, 'refined_log_det': est.log_det})
    if bounds and method == 'local':
        wide = rs.grid_points(rs.FIT_BOX)
        fit = rs.grid_ridge_fit(task.model, rs.FIT_BOX, seabed.depth(wide))
        # θ cannot move: iterate to the cost tolerance (epsilon far below any step)
        known, _ = _refine_local(task, coarse_to_fine, False, initial_theta=fit,
                                 theta_mean=fit, epsilon=1e-12,
                                 theta_cov=np.full(task.model.size, KNOWN_MAP_VARIANCE))
        start, _ = _refine_local(task, coarse_to_fine, marginal_map, initial_states=true,
                                 initial_theta=fit)
        out['fit_map_rmse'] = float(np.sqrt(np.mean((task.model.features(pts) @ fit
                                                     - h_true) ** 2)))
        for name, e in (('known_map', known), ('true_start', start)):
            rmse, nees = path(e.states, e.states_cov)
            e_map = task.model.features(pts) @ e.theta - h_true
            out.update({f'{name}_path_rmse': rmse, f'{name}_nees_median': nees,
                        f'{name}_map_rmse': float(np.sqrt(np.mean(e_map ** 2))),
                        f'{name}_iterations': e.iterations, f'{name}_cost': e.cost,
                        f'{name}_log_det': e.log_det})
    return out


def _seabed_online(terrain: str, seed: int, method: str = 'local',
                   duration_s: float | None = None) -> tuple[Any, Any, OnlineMapper, float]:
    """A real-seabed survey of ``bench/real_seabed.py`` mapped online with ``method``:
    ``(seabed, log, mapper, online seconds)``."""
    import real_seabed as rs    # noqa: PLC0415 (the real-seabed bench's generator)

    seabed = rs.terrain(terrain, seed)
    log = rs.simulate(seabed, seed, rs.DURATION_S if duration_s is None else duration_s)
    mapper = OnlineMapper(rs.config(method))
    t0 = time.perf_counter()
    rs.feed(_WithoutThetaCov(mapper), log)
    return seabed, log, mapper, time.perf_counter() - t0


def _true_path(log: Any, task: RefineTask) -> np.ndarray:
    """The true sonar positions (m) at the window's depth stamps."""
    import real_seabed as rs    # noqa: PLC0415

    ping_ns = rs.START_NS + np.round(log.sonar_times * rs.NS_PER_S).astype(np.int64)
    truth = dict(zip(ping_ns.tolist(), log.sonar_positions))
    return np.array([truth[s] for s in task.stamps_ns.tolist()])


def _path_error(states: np.ndarray, covs: np.ndarray, true: np.ndarray) -> tuple[float, float]:
    """Path RMSE (m) and median NEES of poses ``states`` with covariances ``covs``."""
    e = states - true
    nees = np.einsum('ti,ti->t', e, np.linalg.solve(covs, e[:, :, None])[..., 0])
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1)))), float(np.median(nees))


#: The refinement's model variants of ``bench/refine.py prior`` (docs/refinement.md §10):
#: name -> (seabed prior fitted to the window's depths?, σ_b in m; None: the config's
#: ``refine_residual_std``, 'fit': from the fitted noise).
PRIOR_VARIANTS: dict[str, tuple[bool, float | str | None]] = {
    'config': (False, None),
    'sigma_b 0.5': (False, 0.5),
    'sigma_b 0.35': (False, 0.35),
    'fitted prior': (True, 'fit'),
    'fitted prior, sigma_b 0.5': (True, 0.5),
    'fitted prior, sigma_b 0.35': (True, 0.35),
}


def prior_one(terrain: str, seed: int, variants: Sequence[str] = tuple(PRIOR_VARIANTS),
              duration_s: float | None = None) -> list[dict[str, Any]]:
    """One real-seabed survey mapped online with the local model, its window refined under
    each model variant of :data:`PRIOR_VARIANTS`, twice: from the online path and map (as
    ``~/refine`` does) and from the true path with the ridge fit of the true terrain onto the
    variant's basis. One record per variant: path RMSE, NEES, map RMSE of both solutions and
    their ``J`` and ``½ log det Λθθ``, so that the path's Laplace posterior ``J + log_det``
    says which of the two the variant's model prefers.

    The fitted prior is :func:`~wiener_mapping.models.prior_fit.fit_prior` on the window's
    depths at the online filter's path (what the refinement has): ℓ, σh and d0 rebuild the
    local model and its prior (``seabed_length_scale``, ``seabed_relief_std``,
    ``seabed_mean_depth``); its noise std σn gives ``σ_b = √(max(σn² − r̄, 0))`` with ``r̄``
    the depths' mean variance (the fit's white noise is sonar noise plus what the basis and
    the path's error leave, which σ_b is meant to carry). The online map is then projected
    onto the new basis (ridge fit on the 0.5 m grid) as the first linearization."""
    import real_seabed as rs    # noqa: PLC0415
    from wiener_mapping.models.prior_fit import fit_prior  # noqa: PLC0415

    seabed, log, mapper, online_seconds = _seabed_online(terrain, seed, 'local', duration_s)
    pts = rs.grid_points()
    online_map = mapper.seabed_grid(rs.GRID_STEP, 0.0, 10**7, points=pts)
    assert online_map is not None
    job = mapper.begin_refine()
    job.cancel()
    base = job.task
    true = _true_path(log, base)
    h_true = seabed.depth(pts)
    wide = rs.grid_points(rs.FIT_BOX)
    cfg = mapper.config
    t0 = time.perf_counter()
    fit = fit_prior(base.initial_states, base.record.depths, bounds=cfg.map_bounds,
                    kernel=cfg.seabed_kernel)
    fit_seconds = time.perf_counter() - t0
    fit_sigma_b = math.sqrt(max(fit.noise_std ** 2 - float(np.mean(base.record.variances)),
                                0.0))
    online_rmse, online_nees = _path_error(base.initial_states, base.initial_states_cov, true)
    common = {'terrain': terrain, 'seed': seed, 'pairs': base.samples,
              'online_seconds': online_seconds, 'online_path_rmse': online_rmse,
              'online_nees_median': online_nees,
              'online_map_rmse': float(np.sqrt(np.mean((online_map.depth - h_true) ** 2))),
              'fit_length_scale': fit.length_scale, 'fit_relief_std': fit.relief_std,
              'fit_noise_std': fit.noise_std, 'fit_mean_depth': fit.mean_depth,
              'fit_sigma_b': fit_sigma_b, 'fit_seconds': fit_seconds}
    fitted_task = None
    out = []
    for name in variants:
        fitted, sigma_b = PRIOR_VARIANTS[name]
        task = base
        if fitted:
            if fitted_task is None:
                c2 = rs.config('local', seabed_length_scale=fit.length_scale,
                               seabed_relief_std=fit.relief_std,
                               seabed_mean_depth=fit.mean_depth)
                mean, cov = c2.theta_prior
                theta0 = rs.grid_ridge_fit(c2.model, rs.BOX, online_map.depth)
                fitted_task = dataclasses.replace(base, model=c2.model, theta_mean=mean,
                                                  theta_cov=cov, initial_theta=theta0)
            task = fitted_task
        sb = (fit_sigma_b if sigma_b == 'fit' else
              task.residual_std if sigma_b is None else float(sigma_b))
        task = dataclasses.replace(task, residual_std=sb)
        truth_theta = rs.grid_ridge_fit(task.model, rs.FIT_BOX, seabed.depth(wide))
        rec = {**common, 'variant': name, 'K': task.model.size, 'residual_std': sb,
               'load': os.getloadavg()[0]}
        for label, kw in (('refined', {}),
                          ('true_start', {'initial_states': true,
                                          'initial_theta': truth_theta})):
            est, seconds = _refine_local(task, **kw)
            rmse, nees = _path_error(est.states, est.states_cov, true)
            e_map = task.model.features(pts) @ est.theta - h_true
            rec.update({f'{label}_path_rmse': rmse, f'{label}_nees_median': nees,
                        f'{label}_map_rmse': float(np.sqrt(np.mean(e_map ** 2))),
                        f'{label}_iterations': est.iterations, f'{label}_seconds': seconds,
                        f'{label}_converged': bool(est.converged),
                        f'{label}_cost': est.cost, f'{label}_log_det': est.log_det})
        out.append(rec)
    return out


def _prior_task(task: tuple[str, int, tuple[str, ...]]) -> list[dict[str, Any]]:
    return prior_one(task[0], task[1], task[2])


def prior_table(rows: list[dict[str, Any]]) -> str:
    """Markdown: one row per (terrain, variant), medians over the seeds; the preference is
    ``(J + log_det)`` from the truth minus from the online path (negative: the model prefers
    the solution near the truth)."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        groups[(r['terrain'], r['variant'])].append(r)
    order = {v: i for i, v in enumerate(PRIOR_VARIANTS)}
    lines = ['| terrain | variant | runs | K | σ_b, m | path RMSE online → refined, m | path ratio '
             '| map RMSE online → refined, m | NEES refined | from truth: path, m / map, m | '
             '`J + log_det` truth − online (min … max) | truth preferred | iterations |',
             '|' + '---|' * 13]
    for (terrain, variant), g in sorted(groups.items(), key=lambda kv: (kv[0][0],
                                                                        order[kv[0][1]])):
        def med(f: str, g: list[dict[str, Any]] = g) -> float:
            return _median([r[f] for r in g])
        pref = [r['true_start_cost'] + r['true_start_log_det'] - r['refined_cost']
                - r['refined_log_det'] for r in g]
        lines.append(
            f'| {terrain} | {variant} | {len(g)} | {med("K"):.0f} | {med("residual_std"):.2f} | '
            f'{med("online_path_rmse"):.2f} → {med("refined_path_rmse"):.2f} | '
            f'{_median([r["refined_path_rmse"] / r["online_path_rmse"] for r in g]):.2f} | '
            f'{med("online_map_rmse"):.3f} → {med("refined_map_rmse"):.3f} | '
            f'{med("refined_nees_median"):.2f} | {med("true_start_path_rmse"):.2f} / '
            f'{med("true_start_map_rmse"):.3f} | {min(pref):+.0f} … {max(pref):+.0f} | '
            f'{sum(p < 0 for p in pref)} of {len(g)} | {med("refined_iterations"):.0f} |')
    return '\n'.join(lines)


def cmd_prior(a: argparse.Namespace) -> int:
    """The model variants of :func:`prior_one` per terrain and seed, then the table."""
    variants = tuple(a.variants)
    done = {(r['terrain'], r['seed'], r['variant']) for r in sv.load(a.results)}
    tasks = [(t, seed, variants) for seed in range(a.first_seed, a.seeds) for t in a.terrains
             if any((t, seed, v) not in done for v in variants)]
    failures = _append(a.results, run_tasks(_prior_task, tasks, workers=a.workers,
                                            scheduler=a.scheduler, nice=a.nice),
                       len(tasks), a.quiet)
    print(prior_table(sv.load(a.results)))
    return 1 if failures else 0


def seabed_label(method: str, residual_std: float | None, coarse_to_fine: bool,
                 marginal_map: bool = False) -> str:
    """The record's method: ``method``, plus the local refinement's overrides."""
    return (method + ('' if residual_std is None else f' sigma_b {residual_std:g}')
            + (' coarse to fine' if coarse_to_fine else '')
            + (' marginal map' if marginal_map else ''))


def _seabed_task(task: tuple[str, int, str, float | None, bool, bool, bool]) -> dict[str, Any]:
    terrain, seed, method, residual_std, c2f, marginal, bounds = task
    return seabed_one(terrain, seed, method, residual_std=residual_std, coarse_to_fine=c2f,
                      marginal_map=marginal, bounds=bounds)


def seabed_table(rows: list[dict[str, Any]]) -> str:
    """Markdown: one row per (terrain, method), medians over the seeds."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        groups[(r['terrain'], r['method'])].append(r)
    lines = ['| terrain | model (K) | runs | pairs | map RMSE online → refined, m | near track, m '
             '| map better | path RMSE online → refined, m | NEES refined | iterations | '
             'seconds | load | path ratio | known map: path, m (ratio) | from truth: path, '
             'm / map, m | NEES min–max |', '|' + '---|' * 16]
    for (terrain, method), g in sorted(groups.items()):
        def med(f: str, g: list[dict[str, Any]] = g) -> float:
            return _median([r[f] for r in g])
        better = 100 * np.mean([r['refined_map_rmse'] <= r['online_map_rmse'] for r in g])
        lines.append(
            f'| {terrain} | {method} ({g[0]["K"]}) | {len(g)} | {med("pairs"):.0f} | '
            f'{med("online_map_rmse"):.3f} → {med("refined_map_rmse"):.3f} | '
            f'{med("online_map_rmse_track"):.3f} → {med("refined_map_rmse_track"):.3f} | '
            f'{better:.0f} % | {med("online_path_rmse"):.3f} → {med("refined_path_rmse"):.3f} | '
            f'{med("refined_nees_median"):.2f} | {med("iterations"):.0f} | '
            f'{med("seconds"):.1f} (max {max(r["seconds"] for r in g):.1f}) | '
            f'{min(r["load"] for r in g):.0f}–{max(r["load"] for r in g):.0f} | '
            f'{_median([r["refined_path_rmse"] / r["online_path_rmse"] for r in g]):.2f} | '
            + _bound_cells(g) + ' | '
            f'{min(r["refined_nees_median"] for r in g):.1f}–'
            f'{max(r["refined_nees_median"] for r in g):.1f} |')
    return '\n'.join(lines)


def _bound_cells(g: list[dict[str, Any]]) -> str:
    """The known-map and from-truth cells of a seabed row (medians over the runs that have
    them; ``–`` when none does)."""
    b = [r for r in g if 'known_map_path_rmse' in r]
    if not b:
        return '– | –'
    ratio = _median([r['known_map_path_rmse'] / r['online_path_rmse'] for r in b])
    return (f'{_median([r["known_map_path_rmse"] for r in b]):.3f} ({ratio:.2f}) | '
            f'{_median([r["true_start_path_rmse"] for r in b]):.3f} / '
            f'{_median([r["true_start_map_rmse"] for r in b]):.3f}')


def cmd_seabed(a: argparse.Namespace) -> int:
    """Real-seabed rows: :func:`seabed_one` per terrain and seed, then the table."""
    done = {(r['terrain'], r['seed'], r['method']) for r in sv.load(a.results)}
    label = seabed_label(a.method, a.residual_std, a.coarse_to_fine, a.marginal_map)
    tasks = [(t, seed, a.method, a.residual_std, a.coarse_to_fine, a.marginal_map, a.bounds)
             for t in a.terrains for seed in range(a.seeds) if (t, seed, label) not in done]
    failures = _append(a.results, run_tasks(_seabed_task, tasks, workers=a.workers,
                                            scheduler=a.scheduler, nice=a.nice),
                       len(tasks), a.quiet)
    print(seabed_table(sv.load(a.results)))
    return 1 if failures else 0



#: The multibeam settings of docs/multibeam.md §14.3 (``bench/real_seabed.py beams``), on top
#: of config/real_seabed.yaml; the single-beam runs (``beams = 0``) keep the file's settings.
BEAM_SETTINGS: dict[str, Any] = {'residual_std': 1.0, 'seabed_length_scale': 6.0,
                                 'seabed_lattice_scale': 4.0, 'jacobian_blur': True}


def _survey_with_mapper(terrain: str, seed: int, beams: int, duration_s: float | None,
                        settings: dict[str, Any]) -> tuple[dict[str, Any], OnlineMapper,
                                                           dict[int, np.ndarray]]:
    """``bench/real_seabed.py``'s ``run_beams`` survey, unchanged, with its mapper and the
    true sonar position at every ping stamp kept: ``(its record, the mapper, truth)``.

    ``run_beams`` returns figures only; its mapper and the vehicle are taken from the module's
    own constructors, wrapped for the length of the call."""
    import real_seabed as rs    # noqa: PLC0415 (the real-seabed bench's generator)

    made: list[OnlineMapper] = []
    truth: dict[int, np.ndarray] = {}
    make_vehicle, make_mapper, duration = rs.vehicle_simulator, rs.OnlineMapper, \
        rs.BEAMS_DURATION_S

    class Vehicle:
        def __init__(self, inner: Any) -> None:
            self._inner = inner

        def tick(self) -> Any:
            vt = self._inner.tick()
            for ping in vt.pings:
                stamp = rs.START_NS + round(ping.sonar.time * rs.NS_PER_S)
                truth[stamp] = np.array(ping.sonar.position, dtype=float)
            return vt

    def mapper(*args: Any, **kw: Any) -> OnlineMapper:
        made.append(make_mapper(*args, **kw))
        return made[-1]

    rs.vehicle_simulator = lambda *args: Vehicle(make_vehicle(*args))
    rs.OnlineMapper = mapper
    rs.BEAMS_DURATION_S = duration_s
    try:
        record = rs.run_beams(terrain, seed, beams, 'local', **settings)
    finally:
        rs.vehicle_simulator, rs.OnlineMapper, rs.BEAMS_DURATION_S = \
            make_vehicle, make_mapper, duration
    return record, made[0], truth


#: Online runs of :func:`beams_one`, pickled (gitignored): the refinement variants of one
#: survey are compared on the identical online run without mapping it again.
BEAMS_CACHE = ROOT / 'bench' / 'results' / 'cache'
#: The refinement's model of a ping's beams, recorded with each run: ``correlated``, their
#: residuals correlated within the ping (docs/refinement.md §11.2); the records made before
#: the field treated them as ``independent``.
BEAM_MODEL = 'correlated'


def _online_beams(terrain: str, seed: int, beams: int, duration_s: float | None,
                  settings: dict[str, Any]) -> tuple[dict[str, Any], RefineTask, np.ndarray]:
    """The online run of one multibeam survey and its refine window: ``(the run's figures,
    the window's task, the true sonar position at each window sample)``, from
    :data:`BEAMS_CACHE` when this survey (terrain, seed, beams, duration, settings) was mapped
    before."""
    key = json.dumps([terrain, seed, beams, duration_s, settings], sort_keys=True)
    name = f'beams_{terrain}_{seed}_{beams}_{hashlib.sha1(key.encode()).hexdigest()[:12]}.pkl'
    path = BEAMS_CACHE / name
    if path.exists():
        with path.open('rb') as fh:
            cached = pickle.load(fh)
        if cached['key'] == key:
            return cached['online'], cached['task'], cached['true']
    online, mapper, truth = _survey_with_mapper(terrain, seed, beams, duration_s, settings)
    job = mapper.begin_refine()
    job.cancel()
    task = job.task
    true = np.array([truth[s] for s in task.stamps_ns.tolist()])
    BEAMS_CACHE.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix('.tmp')
    with tmp.open('wb') as fh:
        pickle.dump({'key': key, 'online': online, 'task': task, 'true': true}, fh)
    tmp.replace(path)
    return online, task, true


def thin_soundings(snd: Any, ping_beams: int) -> Any:
    """The soundings with at most ``ping_beams`` beams per sample, chosen as the refine window
    chooses them (evenly spread over the sample's beams, ``stream/refine_window.py``): the
    window of a mapper with ``refine_ping_beams = ping_beams`` from one that kept more."""
    from wiener_mapping.record import Soundings  # noqa: PLC0415

    counts = np.bincount(snd.samples)
    starts = np.concatenate(([0], np.cumsum(counts)[:-1]))
    keep = np.concatenate([
        s + (np.arange(b) if ping_beams == 0 or b <= ping_beams else
             np.unique(np.round(np.linspace(0, b - 1, ping_beams)).astype(int)))
        for s, b in zip(starts.tolist(), counts.tolist())])
    return Soundings(snd.samples[keep], snd.depths[keep], snd.variances[keep],
                     snd.offsets[keep])


def beams_one(terrain: str, seed: int, beams: int = 32, duration_s: float | None = None,
              settings: dict[str, Any] | None = None, nadir: bool = False,
              ping_beams: int | None = None, online_only: bool = False,
              variant: dict[str, Any] | None = None, profile: int = 0,
              label: str = '') -> dict[str, Any]:
    """One survey of ``bench/real_seabed.py beams`` (15 min, 60 m box, ``beams`` beams over
    120°, 0: the altimeter) mapped online with the local model, its refine window refined as
    ``~/refine`` does: map RMSE over the box (0.5 m grid), path RMSE and median NEES at the
    window's samples, iterations, CPU and wall seconds of the refinement.

    ``settings``: the mapper's (default :data:`BEAM_SETTINGS` for a multibeam, the file's for
    ``beams = 0``). ``nadir``: refine from the beam nearest to nadir of each ping only.
    ``ping_beams``: refine from at most this many beams of each ping (the window's
    ``refine_ping_beams``; None: the mapper's, 32). ``online_only``: map (and cache) the
    online run, no refinement: the online figures only. ``variant``: the refinement's
    ``residual_std`` and ``saturation`` replaced, or ``independent`` (the beams' residuals
    uncorrelated, the model before docs/refinement.md §11.2: each ping whitened by its
    diagonal only). ``profile``: the refinement run under ``cProfile`` (CPU time), the
    ``profile`` most expensive functions by cumulative CPU seconds recorded. ``label``: kept
    in the record (e.g. which code ran)."""
    import real_seabed as rs    # noqa: PLC0415

    if settings is None:
        settings = BEAM_SETTINGS if beams else {}
    online, task, true = _online_beams(terrain, seed, beams, duration_s, settings)
    if online_only:
        return {'terrain': terrain, 'seed': seed, 'beams': beams, 'online_only': True,
                'online_map_rmse': online['map_rmse']}
    if nadir:
        task = dataclasses.replace(task, soundings=None)
    elif ping_beams is not None and task.soundings is not None:
        task = dataclasses.replace(task, soundings=thin_soundings(task.soundings, ping_beams))
    variant = dict(variant or {})
    task = dataclasses.replace(task, **{k: v for k, v in variant.items()
                                        if k in ('residual_std', 'saturation')})
    prof = cProfile.Profile(time.process_time) if profile else None
    c0 = time.process_time()
    with _independent_beams(bool(variant.get('independent'))):
        if prof is not None:
            prof.enable()
        est, seconds = run_task(task)
        if prof is not None:
            prof.disable()
    cpu = time.process_time() - c0
    pts = rs.grid_points()
    h_true = rs.terrain(terrain, seed).depth(pts)
    n_beams = len(task.record) if task.soundings is None else len(task.soundings)
    out: dict[str, Any] = {
        'terrain': terrain, 'seed': seed, 'beams': beams, 'nadir': bool(nadir and beams),
        'settings': settings, 'duration': online['duration'], 'K': task.model.size,
        'pairs': task.samples, 'refined_beams': n_beams,
        'ping_beams': None if nadir or not beams else (32 if ping_beams is None else ping_beams),
        'beam_model': 'independent' if variant.get('independent') else BEAM_MODEL,
        'variant': variant or None, 'online_run_map_rmse': online['map_rmse'],
        'online_run_position_rmse': online['position_rmse'],
        'online_run_nees_median': online['nees_median'],
        'online_map_rmse': online['map_rmse']}
    rmse, nees = _path_error(task.initial_states, task.initial_states_cov, true)
    out.update({'online_path_rmse': rmse, 'online_nees_median': nees})
    e_map = task.model.features(pts) @ est.theta - h_true
    rmse, nees = _path_error(est.states, est.states_cov, true)
    out.update({'refined_map_rmse': float(np.sqrt(np.mean(e_map ** 2))),
                'refined_path_rmse': rmse, 'refined_nees_median': nees,
                'iterations': est.iterations, 'converged': bool(est.converged),
                'step_norms': np.asarray(est.step_norms).tolist(),
                'seconds': seconds, 'cpu_seconds': cpu, 'load': os.getloadavg()[0]})
    if prof is not None:
        out['profile'] = _profile_top(prof, profile)
    if label:
        out['label'] = label
    return out


def _profile_top(prof: cProfile.Profile, n: int) -> list[dict[str, Any]]:
    """The ``n`` functions with the most cumulative CPU seconds: name, calls, cumulative and
    own seconds."""
    stats = pstats.Stats(prof).stats    # type: ignore[attr-defined]
    rows = sorted(stats.items(), key=lambda kv: -kv[1][3])[:n]
    return [{'function': f'{Path(f).name}:{line}({name})', 'calls': int(nc),
             'cumulative_s': float(ct), 'own_s': float(tt)}
            for (f, line, name), (_cc, nc, tt, ct, _callers) in rows]


@contextlib.contextmanager
def _independent_beams(on: bool) -> Any:
    """With ``on``, the local refinement's ping whitening keeps only the diagonal of each
    ``C_t`` (σ_b² 0 between beams): the independent beams of docs/refinement.md §11.1."""
    import wiener_mapping.batch.local_map as lm  # noqa: PLC0415

    whitening = lm._whitening                                             # noqa: SLF001
    if on:
        lm._whitening = lambda snd, r, rho, sb2, lam: whitening(snd, r, rho, 0.0, lam)
    try:
        yield
    finally:
        lm._whitening = whitening


def _beams_task(task: tuple[str, int, int, float | None, bool, int | None, bool,
                            dict[str, Any] | None, int, str]) -> dict[str, Any]:
    terrain, seed, beams, duration, nadir, ping_beams, online_only, variant, profile, label = task
    return beams_one(terrain, seed, beams, duration, nadir=nadir, ping_beams=ping_beams,
                     online_only=online_only, variant=variant, profile=profile, label=label)


def _beam_group(r: dict[str, Any]) -> tuple[str, int, bool, int, str]:
    """A record's row of the table: terrain, beams, nadir, beams refined per ping (the
    window's 32 on records made before the field) and the refinement's beam model (records
    made before the field: ``independent``), with the variant's changed settings."""
    ping = r.get('ping_beams', 32)
    model = r.get('beam_model', 'independent')
    changed = {k: v for k, v in (r.get('variant') or {}).items() if k != 'independent'}
    if changed:
        model += ' ' + json.dumps(changed, sort_keys=True)
    return (r['terrain'], int(r['beams']), bool(r['nadir']),
            0 if ping is None or r['nadir'] or not r['beams'] else int(ping), model)


def beams_table(rows: list[dict[str, Any]]) -> str:
    """Markdown: one row per (terrain, beams, nadir), medians over the seeds."""
    groups: dict[tuple[str, int, bool, int, str], list[dict[str, Any]]] = defaultdict(list)
    for r in rows:
        if not r.get('online_only'):
            groups[_beam_group(r)].append(r)
    lines = ['| terrain | beams (refined from) | beam model | runs | pairs | map RMSE online '
             '→ refined, m | map better | path RMSE online → refined, m | path ratio | NEES '
             'online → refined | iterations | CPU s | load |', '|' + '---|' * 13]
    for (terrain, beams, nadir, ping, model), g in sorted(groups.items()):
        def med(f: str, g: list[dict[str, Any]] = g) -> float:
            return _median([r[f] for r in g])
        better = 100 * np.mean([r['refined_map_rmse'] <= r['online_map_rmse'] for r in g])
        source = 'altimeter' if not beams else ('nadir beam' if nadir else f'{ping} a ping')
        lines.append(
            f'| {terrain} | {beams} ({source}) | {model if beams and not nadir else ""} | '
            f'{len(g)} | {med("pairs"):.0f} | '
            f'{med("online_map_rmse"):.3f} → {med("refined_map_rmse"):.3f} | {better:.0f} % | '
            f'{med("online_path_rmse"):.3f} → {med("refined_path_rmse"):.3f} | '
            f'{_median([r["refined_path_rmse"] / r["online_path_rmse"] for r in g]):.2f} | '
            f'{med("online_nees_median"):.2f} → {med("refined_nees_median"):.2f} | '
            f'{med("iterations"):.0f} | {med("cpu_seconds"):.1f} (max '
            f'{max(r["cpu_seconds"] for r in g):.1f}) | '
            f'{min(r["load"] for r in g):.0f}–{max(r["load"] for r in g):.0f} |')
    return '\n'.join(lines)


def cmd_beams(a: argparse.Namespace) -> int:
    """Multibeam rows: :func:`beams_one` per terrain, seed and beam count, then the table."""
    import real_seabed as rs    # noqa: PLC0415
    duration = rs.DURATION_S if a.duration is None else a.duration
    if a.online_only:
        tasks = [(t, seed, b, a.duration, False, None, True, None, 0, '') for t in a.terrains
                 for seed in range(a.first_seed, a.seeds) for b in a.beams]
        results = run_tasks(_beams_task, tasks, workers=a.workers, scheduler=a.scheduler,
                            nice=a.nice)
        failures = 0
        for done in results:
            if done.error is not None:
                failures += 1
                print(f'error: {done.task}: {done.error!r}', file=sys.stderr)
            else:
                print(json.dumps(done.result), flush=True)
        return 1 if failures else 0
    done = {(r['terrain'], r['seed'], r['duration']) + _beam_group(r)[1:]
            for r in sv.load(a.results) if not r.get('online_only')}
    tasks = [(t, seed, b, a.duration, a.nadir, a.ping_beams) for t in a.terrains
             for seed in range(a.first_seed, a.seeds) for b in a.beams
             if (t, seed, duration, b, a.nadir and b > 0,
                 0 if a.nadir or not b else (32 if a.ping_beams is None else a.ping_beams),
                 BEAM_MODEL) not in done]
    variant = json.loads(a.variant) if a.variant else None
    if variant or a.profile or a.label:
        # a variant, a profile or a labelled run is run whatever the records hold (they key
        # the default model only)
        tasks = [(t, seed, b, a.duration, a.nadir, a.ping_beams) for t in a.terrains
                 for seed in range(a.first_seed, a.seeds) for b in a.beams]
    failures = _append(a.results, run_tasks(_beams_task,
                                            [t + (False, variant, a.profile, a.label)
                                             for t in tasks],
                                            workers=a.workers, scheduler=a.scheduler,
                                            nice=a.nice),
                       len(tasks), a.quiet)
    print(beams_table(sv.load(a.results)))
    return 1 if failures else 0


def _key(r: dict[str, Any]) -> tuple[Any, ...]:
    return (r['survey'], r['relief'], r['generator'], int(r['seed']))


def _run_task(task: tuple[str, str, str, int]) -> dict[str, Any]:
    return run_one(*task)


def _append(path: Path, records: Any, total: int, quiet: bool) -> int:
    """Write each finished task's record to ``path`` as it arrives; the count of failures."""
    failures = 0
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, 'a', encoding='utf-8') as out:
        for done in tqdm(records, total=total, disable=quiet):
            if done.error is not None:
                failures += 1
                print(f'error: {done.task}: {done.error!r}', file=sys.stderr)
                continue
            for result in done.result if isinstance(done.result, list) else [done.result]:
                out.write(json.dumps(result) + '\n')
            out.flush()
    return failures


def cmd_run(a: argparse.Namespace) -> int:
    done = {_key(r) for r in sv.load(a.results)}
    tasks = [(s, rel, g, seed) for s in a.surveys for rel in a.reliefs for g in a.generators
             for seed in range(a.seeds) if (s, rel, g, seed) not in done]
    print(f'{len(tasks)} runs to do ({len(done)} already in {a.results})', file=sys.stderr)
    records = run_tasks(_run_task, tasks, workers=a.workers, scheduler=a.scheduler,
                        nice=a.nice)
    return 1 if _append(a.results, records, len(tasks), a.quiet) else 0


def _median(values: Sequence[float]) -> float:
    return float(np.median(values)) if len(values) else math.nan


def summary_table(records: list[dict[str, Any]]) -> str:
    """Markdown: one row per (generator, survey, relief), medians over the seeds."""
    groups: dict[tuple[str, str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in records:
        groups[(r['generator'], r['survey'], r['relief'])].append(r)
    order = {n: i for i, n in enumerate((*GENERATORS, *SURVEYS, *RELIEFS))}
    lines = ['| generator | survey | relief | runs | online diverged | path RMSE online → '
             'refined, m | ratio | known map, m (ratio) | map RMSE online → refined, m | map better | '
             'θ error online → refined, m² | θ better | NEES online / refined | iterations | '
             'seconds |', '|' + '---|' * 15]
    for key in sorted(groups, key=lambda k: tuple(order.get(x, 99) for x in k)):
        g = groups[key]
        ok = [r for r in g if not r['online_diverged']]
        div = len(g) - len(ok)

        def med(field: str, rows: list[dict[str, Any]] = ok) -> float:
            return _median([r[field] for r in rows])

        ratio = _median([r['refined_path_rmse'] / r['online_path_rmse'] for r in ok])
        known = _median([r['known_map_path_rmse'] / r['online_path_rmse'] for r in ok])
        map_better = sum(r['refined_map_rmse'] <= r['online_map_rmse'] for r in ok)
        th_better = sum(r['refined_theta_error'] <= r['online_theta_error'] for r in ok)
        n = max(len(ok), 1)
        lines.append(
            f'| {key[0]} | {key[1]} | {key[2]} | {len(g)} | {div} | '
            f'{med("online_path_rmse"):.3f} → {med("refined_path_rmse"):.3f} | {ratio:.2f} | '
            f'{med("known_map_path_rmse"):.3f} ({known:.2f}) | '
            f'{med("online_map_rmse"):.4f} → {med("refined_map_rmse"):.4f} | '
            f'{100 * map_better / n:.0f} % | '
            f'{med("online_theta_error"):.2g} → {med("refined_theta_error"):.2g} | '
            f'{100 * th_better / n:.0f} % | '
            f'{med("online_nees_median"):.2f} / {med("refined_nees_median"):.2f} | '
            f'{med("iterations", g):.0f} | {med("seconds", g):.2f} |')
    ok = [r for r in records if not r['online_diverged']]
    if ok:
        ratio = _median([r['refined_path_rmse'] / r['online_path_rmse'] for r in ok])
        known = _median([r['known_map_path_rmse'] / r['online_path_rmse'] for r in ok])
        lines += ['', f'All {len(ok)} non-diverged runs ({len(records) - len(ok)} diverged '
                      f'online): median path RMSE ratio refined/online {ratio:.2f} '
                      f'(known map: {known:.2f}); refined map RMSE ≤ online in '
                      f'{100 * np.mean([r["refined_map_rmse"] <= r["online_map_rmse"] for r in ok]):.0f} %'
                      f', θ error in '
                      f'{100 * np.mean([r["refined_theta_error"] <= r["online_theta_error"] for r in ok]):.0f} %'
                      f'; median smoothed-pose NEES {_median([r["refined_nees_median"] for r in ok]):.2f}; '
                      f'{sum(not r["converged"] for r in records)} runs not converged.']
    return '\n'.join(lines)


def cmd_summary(a: argparse.Namespace) -> int:
    records = sv.load(a.results)
    if not records:
        print(f'no results in {a.results}', file=sys.stderr)
        return 1
    print(summary_table(records))
    return 0


def _cost_task(model_name: str, pairs: int, seed: int) -> tuple[RefineTask, float]:
    """A refinement task of about ``pairs`` pairs (lawnmower, mild relief) and the seconds the
    online filter took; ``grid545``: the same survey with a 545-term cosine grid containing the
    thesis frequencies, started from the true path plus 0.1 m noise (the online filter with
    that many terms costs minutes and is not what is timed here)."""
    duration = pairs / (sv.SONAR_HZ * (1.0 - sv.DROPOUT))
    seabed, log = simulate('lawnmower', 'mild', seed, 'default', duration)
    mapper = OnlineMapper(sv.mapper_config(seabed, 'joint'))
    t0 = time.perf_counter()
    sv.feed(mapper, log)
    online = time.perf_counter() - t0
    job = mapper.begin_refine()
    job.cancel()
    task = job.task
    if model_name == 'grid545':
        model = FourierBasis.grid(16, 16, 10.0, 6.0)
        ping_ns = sv.START_NS + np.round(log.sonar_times * sv.NS_PER_S).astype(np.int64)
        err = track_errors(task.stamps_ns, task.initial_states, ping_ns, log.sonar_positions)
        rng = np.random.default_rng(seed)
        true = task.initial_states - err.error
        k = model.size
        mean = np.zeros(k)
        mean[0] = sv.MEAN_DEPTH['mild']
        cov = np.diag(np.r_[25.0, np.full(k - 1, 0.1)])
        task = dataclasses.replace(task, model=model, theta_mean=mean, theta_cov=cov,
                                   initial_theta=mean, initial_theta_cov=cov,
                                   initial_states=true + 0.1 * rng.normal(size=true.shape))
    return task, online


def cmd_cost(a: argparse.Namespace) -> int:
    """Refinement seconds against pairs in one process; the fitted exponent."""
    rows = []
    for pairs in a.sizes:
        task, online = _cost_task(a.model, pairs, a.seed)
        if a.max_iterations is not None:
            task = dataclasses.replace(task, max_iterations=a.max_iterations)
        best, est = math.inf, None
        for _ in range(a.repeat):
            est, seconds = run_task(task)
            best = min(best, seconds)
        assert est is not None
        row = {'model': a.model, 'K': task.model.size, 'pairs': task.samples,
               'seconds_best': best, 'repeat': a.repeat, 'iterations': est.iterations,
               'converged': bool(est.converged), 'seconds_per_iteration': best / est.iterations,
               'online_seconds': online, 'load': os.getloadavg(), 'host': platform.node()}
        rows.append(row)
        print(json.dumps(row), flush=True)
    COST.parent.mkdir(parents=True, exist_ok=True)
    with open(COST, 'a', encoding='utf-8') as out:
        for row in rows:
            out.write(json.dumps(row) + '\n')
    if len(rows) > 1:
        n = np.log([r['pairs'] for r in rows])
        for field in ('seconds_best', 'seconds_per_iteration'):
            slope = float(np.polyfit(n, np.log([r[field] for r in rows]), 1)[0])
            print(f'{field}: fitted exponent {slope:.2f} over {rows[0]["pairs"]}..'
                  f'{rows[-1]["pairs"]} pairs')
    return 0


def _convergence_one(task_args: tuple[str, str, int]) -> dict[str, Any]:
    survey, relief, seed = task_args
    seabed, log = simulate(survey, relief, seed, 'default')
    mapper = OnlineMapper(sv.mapper_config(seabed, 'joint'))
    sv.feed(mapper, log)
    job = mapper.begin_refine()
    job.cancel()
    t = job.task
    args = (t.model, t.record, t.x0_mean, t.x0_cov, t.theta_mean, t.theta_cov, t.process_noise)
    kw: dict[str, Any] = {'initial_states': t.initial_states,
                          'initial_states_cov': t.initial_states_cov,
                          'initial_theta': t.initial_theta,
                          'initial_theta_cov': t.initial_theta_cov, 'saturation': t.saturation}
    fixed = refine_survey(*args, **kw, epsilon=1e-9, max_iterations=2000)
    out: dict[str, Any] = {'survey': survey, 'relief': relief, 'seed': seed,
                           'fixed_point_iterations': fixed.iterations}
    for acc in ('coupled', 'anderson', 'none'):
        est = refine_survey(*args, **kw, acceleration=acc, max_iterations=1000)
        out[acc] = {'iterations': est.iterations, 'converged': bool(est.converged),
                    'distance_m': float(np.linalg.norm(est.theta - fixed.theta))}
    return out


def cmd_convergence(a: argparse.Namespace) -> int:
    tasks = [(s, rel, seed) for s in a.surveys for rel in a.reliefs for seed in range(a.seeds)]
    records = run_tasks(_convergence_one, tasks, workers=a.workers, scheduler=a.scheduler,
                        nice=a.nice)
    failures = _append(CONVERGENCE, records, len(tasks), a.quiet)
    rows = sv.load(CONVERGENCE)
    for acc in ('coupled', 'anderson', 'none'):
        its = [r[acc]['iterations'] for r in rows]
        dist = [r[acc]['distance_m'] for r in rows]
        print(f'{acc}: iterations median {np.median(its):.0f} (range {min(its)}–{max(its)}), '
              f'distance to the fixed point median {np.median(dist):.2g} m (max '
              f'{max(dist):.2g}), {sum(not r[acc]["converged"] for r in rows)} of {len(rows)} '
              'not converged')
    return 1 if failures else 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest='cmd', required=True)

    def pool(q: argparse.ArgumentParser) -> None:
        q.add_argument('--workers', type=int, default=None)
        q.add_argument('--scheduler', default=None, help='dask scheduler address')
        q.add_argument('--nice', type=int, default=0)
        q.add_argument('--quiet', action='store_true')
        q.add_argument('--surveys', nargs='+', default=list(SURVEYS), choices=SURVEYS)
        q.add_argument('--reliefs', nargs='+', default=list(RELIEFS), choices=RELIEFS)

    q = sub.add_parser('run', help='online vs refined runs into results/refine.jsonl')
    pool(q)
    q.add_argument('--generators', nargs='+', default=list(GENERATORS), choices=GENERATORS)
    q.add_argument('--seeds', type=int, default=20)
    q.add_argument('--results', type=Path, default=RESULTS)
    q.set_defaults(fn=cmd_run)
    q = sub.add_parser('summary', help='the Markdown table')
    q.add_argument('--results', type=Path, default=RESULTS)
    q.set_defaults(fn=cmd_summary)
    q = sub.add_parser('cost', help='seconds against pairs, one process')
    q.add_argument('--sizes', nargs='+', type=int, default=[1000, 10_000, 100_000])
    q.add_argument('--model', choices=('thesis', 'grid545'), default='thesis')
    q.add_argument('--repeat', type=int, default=2, help='best of this many runs per size')
    q.add_argument('--seed', type=int, default=0)
    q.add_argument('--max-iterations', type=int, default=None,
                   help='cap the iterations (per-iteration cost of large models)')
    q.set_defaults(fn=cmd_cost)
    q = sub.add_parser('theta', help='why the refined θ is not better: candidates and the '
                                     'known-position bound (results/refine_theta.jsonl)')
    pool(q)
    q.add_argument('--generators', nargs='+', default=['default'], choices=GENERATORS)
    q.add_argument('--seeds', type=int, default=8)
    q.set_defaults(fn=cmd_theta)
    q = sub.add_parser('seabed', help='real-seabed surveys (bench/real_seabed.py), online vs '
                                      'refined (results/refine_seabed.jsonl)')
    pool(q)
    q.add_argument('--terrains', nargs='+', default=['jacksboro_a', 'jacksboro_b', 'fractal'])
    q.add_argument('--method', default='local', choices=('local', 'hsgp', 'local_to_hsgp'),
                   help='online model (and refined with hsgp); see seabed_one')
    q.add_argument('--seeds', type=int, default=2)
    q.add_argument('--residual-std', type=float, default=None,
                   help='local: the refinement residual sigma_b in m (default refine_residual_std)')
    q.add_argument('--coarse-to-fine', action='store_true',
                   help='local: the coarse-to-fine stages (default: all scales from the start)')
    q.add_argument('--marginal-map', action='store_true',
                   help='local: the path under the map\'s marginal (docs/refinement.md §10)')
    q.add_argument('--bounds', action='store_true',
                   help='local: also the known-map and from-truth refinements (seabed_one)')
    q.add_argument('--results', type=Path, default=SEABED,
                   help='records file (default results/refine_seabed.jsonl)')
    q.set_defaults(fn=cmd_seabed)
    q = sub.add_parser('beams', help='multibeam surveys (bench/real_seabed.py beams), online '
                                     'vs refined (results/refine_beams.jsonl)')
    pool(q)
    q.add_argument('--terrains', nargs='+', default=['jacksboro_a', 'fractal'])
    q.add_argument('--beams', nargs='+', type=int, default=[32, 0],
                   help='beams per ping (0: the altimeter, a single beam)')
    q.add_argument('--seeds', type=int, default=3, help='seeds first-seed .. seeds-1')
    q.add_argument('--first-seed', type=int, default=0)
    q.add_argument('--duration', type=float, default=None,
                   help='simulated seconds (default the 15-minute survey)')
    q.add_argument('--ping-beams', type=int, default=None,
                   help='refine from at most this many beams a ping (default the window\'s 32)')
    q.add_argument('--online-only', action='store_true',
                   help='map and cache the online runs only (results/cache/), no refinement')
    q.add_argument('--variant', default=None,
                   help='JSON: the refinement\'s residual_std and/or saturation replaced, or '
                        '{"independent": true} (the beams uncorrelated)')
    q.add_argument('--nadir', action='store_true',
                   help='refine from the beam nearest to nadir of each ping only')
    q.add_argument('--profile', type=int, default=0, metavar='N',
                   help='run each refinement under cProfile (CPU time) and record its N most '
                        'expensive functions')
    q.add_argument('--label', default='',
                   help='kept in each record (e.g. the commit whose code ran)')
    q.add_argument('--results', type=Path, default=BEAMS,
                   help='records file (default results/refine_beams.jsonl)')
    q.set_defaults(fn=cmd_beams)
    q = sub.add_parser('prior', help='real-seabed surveys refined under fitted priors and '
                                     'residuals, from the online path and from the truth '
                                     '(results/refine_seabed_prior.jsonl)')
    pool(q)
    q.add_argument('--terrains', nargs='+', default=['jacksboro_a', 'fractal'])
    q.add_argument('--seeds', type=int, default=3, help='seeds first-seed .. seeds-1')
    q.add_argument('--first-seed', type=int, default=0)
    q.add_argument('--variants', nargs='+', default=list(PRIOR_VARIANTS), choices=PRIOR_VARIANTS)
    q.add_argument('--results', type=Path, default=SEABED_PRIOR,
                   help='records file (default results/refine_seabed_prior.jsonl)')
    q.set_defaults(fn=cmd_prior)
    q = sub.add_parser('convergence', help='coupled step vs plain alternation')
    pool(q)
    q.add_argument('--seeds', type=int, default=5)
    q.set_defaults(fn=cmd_convergence)
    a = p.parse_args(argv)
    return int(a.fn(a))


if __name__ == '__main__':
    sys.exit(main())
