#!/usr/bin/env python3
"""Monte Carlo reproduction of the thesis's Tables 5-1 and 6-1 (docs/model.md §5, §6) with its baselines.

Studies (each run is one ``(i, j)`` pair of the seeded :class:`ThesisDesign`: trajectory ``x̄^i``
with its measurement noise ``v̄^i``, parameter draw ``θ^j``):

* ``batch`` (thesis Section 5-1): T = 100, i.i.d. U[-200, 200]² input (the documented substitute
  for the unpublished sequence), methods ``dual`` (Algorithm 1), ``psem``, ``pgas`` and, as a cheap
  extra on the same records, ``point`` (Algorithm 6);
* ``online`` (thesis Section 6-4): T = 10⁵, multisine input with ``t = k·Δt`` seconds, methods
  ``point`` (the thesis filter), ``joint`` (the docs/model.md §8 variant) and ``bpfkf`` (dual BPF-KF);
* ``summary``: Markdown tables in the Table 5-1 / 6-1 format beside the thesis's values, run-time
  tables, and the figures (Figure 5-2, 6-3 and 6-4 counterparts) under ``docs/figures/``.

Results are appended per run to ``bench/results/<study>_<σw²>.jsonl``; a rerun skips every
``(method, i, j, settings)`` already there, so an interrupted study resumes where it stopped.
Run long studies with ``--nice 19`` (or under ``nice -n 19``) so a shared machine stays usable.

Usage::

    python bench/reproduce.py online --sigma-w2 0.001 0.01 --methods point --nice 19
    python bench/reproduce.py batch --methods dual point --runs 1000
    python bench/reproduce.py batch --methods psem pgas --runs 50 \\
        --psem-particles 1000 --psem-smooth 100 --psem-iterations 200
    python bench/reproduce.py summary --output docs/reproduction_tables.md
"""

from __future__ import annotations

import os

# Every worker is one single-threaded job; BLAS threads on top of ``--workers`` processes would
# oversubscribe the cores (this has to happen before numpy is imported).
for _var in ('OMP_NUM_THREADS', 'OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS'):
    os.environ.setdefault(_var, '1')

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np
from tqdm import tqdm

from wiener_mapping.batch.dual_estimator import dual_estimate
from wiener_mapping.errors import EstimatorError
from wiener_mapping.filters import FilterPrior, make_filter, run
from wiener_mapping.filters.exceedance import centred_exceeds
from wiener_mapping.metrics import theta_error
from wiener_mapping.smc import pgas, psem
from wiener_mapping.stream.config import MapperConfig
from wiener_mapping.stream.health import (ACCURACY_LEVEL, ERROR, OK, WARN, HealthMonitor,
                                         HealthThresholds, drift_bound)
from wiener_mapping.tools.executor import run_tasks
from wiener_mapping_sim.survey import ThesisDesign

ROOT = Path(__file__).resolve().parents[1]
RESULTS_DIR = ROOT / 'bench' / 'results'
FIGURES_DIR = ROOT / 'docs' / 'figures'

STUDIES = ('batch', 'online')
METHODS = {'batch': ('dual', 'psem', 'pgas', 'point'), 'online': ('point', 'joint', 'bpfkf')}
DEFAULT_METHODS = {'batch': ('dual', 'psem', 'pgas'), 'online': ('point', 'bpfkf')}
DEFAULT_INPUT = {'batch': 'uniform', 'online': 'multisine'}
LABELS = {'dual': 'dual state-parameter (Alg. 1)', 'psem': 'PSEM', 'pgas': 'PGAS',
          'point': 'parallel point filter (Alg. 6)', 'joint': 'joint filter (docs/model.md §8)',
          'bpfkf': 'dual BPF-KF'}
COLOURS = {'dual': 'tab:red', 'psem': 'tab:blue', 'pgas': 'tab:green', 'point': 'tab:red',
           'joint': 'tab:purple', 'bpfkf': 'tab:green'}
#: Batch-study colour of the point filter (red is the dual estimator there).
BATCH_POINT_COLOUR = 'tab:grey'

#: Per-method salt of the SMC methods' random streams ``default_rng([seed, salt, i, j])``; the
#: design uses salts 0-3 (input, trajectories, θ draws, measurement noise).
RNG_SALT = {'psem': 101, 'pgas': 102, 'bpfkf': 103}

#: Thesis values (docs/model.md §6; 10,000 runs per σw²): mean, std, median, Q1, Q3, IQR.
THESIS: dict[tuple[str, float, str], tuple[float, float, float, float, float, float]] = {
    ('batch', 0.001, 'dual'): (0.0180, 0.0162, 0.0133, 0.0081, 0.0220, 0.0139),
    ('batch', 0.001, 'psem'): (0.1543, 1.9447, 0.0076, 0.0047, 0.0122, 0.0075),
    ('batch', 0.001, 'pgas'): (4.0977, 7.7215, 1.0107, 0.0117, 4.7839, 4.7721),
    ('batch', 0.01, 'dual'): (0.7596, 1.478, 0.5065, 0.2959, 0.8446, 0.5487),
    ('batch', 0.01, 'psem'): (7.3624, 19.5159, 0.8700, 0.2911, 3.7117, 3.4205),
    ('batch', 0.01, 'pgas'): (50.3419, 45.6790, 35.8833, 10.9081, 82.1095, 71.2014),
    ('online', 0.001, 'point'): (0.0005, 0.0013, 0.0002, 0.0001, 0.0005, 0.0004),
    ('online', 0.001, 'bpfkf'): (0.9983, 19.4941, 0.0285, 0.0109, 0.0854, 0.0745),
    ('online', 0.01, 'point'): (9.2179, 51.7310, 0.0037, 0.0018, 0.0081, 0.0063),
    ('online', 0.01, 'bpfkf'): (99.5941, 161.3111, 2.7550, 0.7559, 166.5449, 165.7890),
}
STAT_NAMES = ('mean', 'std', 'median', 'Q1', 'Q3', 'IQR')
#: Error above which the tables count a run as failed/diverged (θ's prior variance is 3 per
#: coefficient, so ‖θ - μθ‖² ≈ 33 for no information at all; a converged run is far below 1).
DIVERGED = 1.0


# ================================================================================ run selection
def run_pairs(n_trajectories: int, n_thetas: int, runs: int | None = None) -> list[tuple[int, int]]:
    """The design's ``(i, j)`` pairs in a fixed order whose every prefix is a spread-out subset.

    Pair ``r`` is ``i = r mod n_trajectories``, ``j = (i + d) mod n_thetas`` with
    ``d = r div n_trajectories``: the first ``n_trajectories`` runs are the diagonal
    ``(0, 0), (1, 1), …``, the next ones the shifted diagonal ``(0, 1), (1, 2), …``, and so on. Every
    prefix therefore uses as many distinct trajectories and θ draws as its length allows, and the
    whole list visits each of the ``n_trajectories × n_thetas`` pairs once. ``runs`` keeps the
    first ``runs`` pairs, so subsets of different sizes are nested (paired across methods).
    """
    pairs = [(i, (i + d) % n_thetas) for d in range(n_thetas) for i in range(n_trajectories)]
    return pairs if runs is None else pairs[:max(0, int(runs))]


def history_grid(n_steps: int, points: int) -> np.ndarray:
    """Step indices ``t`` (1..T, log-spaced, unique) at which online runs record ``‖θ - θ̂_t‖²``."""
    if points <= 0:
        return np.zeros(0, dtype=int)
    return np.unique(np.round(np.geomspace(1, n_steps, points)).astype(int))


# ================================================================================ results I/O
def result_path(results_dir: Path, study: str, sigma_w2: float, tag: str = '') -> Path:
    """``<results_dir>/<study>_<σw²>.jsonl`` (``<study>_<σw²>_<tag>.jsonl`` with a tag)."""
    return Path(results_dir) / f'{study}_{sigma_w2:g}{"_" + tag if tag else ""}.jsonl'


def settings_json(settings: dict[str, Any]) -> str:
    """Canonical text of a settings dict (the key part that distinguishes configurations)."""
    return json.dumps(settings, sort_keys=True, separators=(',', ':'))


def run_key(line: dict[str, Any]) -> tuple[str, int, int, str]:
    """The resume key ``(method, i, j, settings)`` of a result line."""
    return line['method'], int(line['i']), int(line['j']), settings_json(line['settings'])


def load_results(path: Path) -> list[dict[str, Any]]:
    """Result lines of one JSONL file; an unparsable line (a write cut short by a kill) is skipped."""
    path = Path(path)
    if not path.exists():
        return []
    out = []
    with path.open() as fh:
        for n, text in enumerate(fh, 1):
            text = text.strip()
            if not text:
                continue
            try:
                out.append(json.loads(text))
            except json.JSONDecodeError:
                print(f'warning: {path}:{n}: skipping an unparsable line', file=sys.stderr)
    return out


def _sig(x: float | None, digits: int = 6) -> float | None:
    """``x`` rounded to ``digits`` significant digits (None for missing or non-finite values)."""
    if x is None or not math.isfinite(x):
        return None
    return float(f'{x:.{digits}g}')


class ResultWriter:
    """Appends result lines to the per-(study, σw²) JSONL files (only the main process writes)."""

    def __init__(self, results_dir: Path) -> None:
        self.results_dir = Path(results_dir)
        self.results_dir.mkdir(parents=True, exist_ok=True)

    def append(self, study: str, sigma_w2: float, lines: Iterable[dict[str, Any]],
               tag: str = '') -> None:
        path = result_path(self.results_dir, study, sigma_w2, tag)
        text = ''.join(json.dumps(ln, separators=(',', ':')) + '\n' for ln in lines)
        # A kill during an earlier write can leave a partial last line; start on a fresh one so
        # that only the damaged line is lost.
        needs_newline = path.exists() and path.stat().st_size > 0 and not _ends_with_newline(path)
        with path.open('a') as fh:
            fh.write(('\n' if needs_newline else '') + text)
            fh.flush()
            os.fsync(fh.fileno())


def _ends_with_newline(path: Path) -> bool:
    with path.open('rb') as fh:
        fh.seek(-1, os.SEEK_END)
        return fh.read(1) == b'\n'


# ================================================================================ tasks
@dataclass
class Task:
    """A unit of work for one worker: one method on a list of ``(i, j)`` runs of one design."""

    study: str
    method: str
    sigma_w2: float
    pairs: list[tuple[int, int]]
    settings: dict[str, Any] = field(default_factory=dict)


def method_settings(study: str, method: str, a: argparse.Namespace) -> dict[str, Any]:
    """Everything that determines a run's result besides ``(σw², i, j)``: part of its resume key."""
    base: dict[str, Any] = {'steps': a.steps, 'input': a.input, 'seed': a.seed}
    if method == 'dual':
        base.update(epsilon=a.epsilon, max_iterations=a.max_iterations)
    elif method == 'psem':
        base.update(n_particles=a.psem_particles, n_smooth=a.psem_smooth,
                    n_iterations=a.psem_iterations)
    elif method == 'pgas':
        base.update(n_particles=a.pgas_particles, n_iterations=a.pgas_iterations,
                    burn_in=a.pgas_burn_in)
    elif method == 'point':
        base.update(history=a.history)
    elif method == 'joint':
        base.update(gate=a.joint_gate, history=a.history)
        if a.joint_saturation > 0:
            base.update(saturation=a.joint_saturation)
        if getattr(a, 'health', False):
            base.update(health=True)
            if getattr(a, 'drift_horizon', None) is not None:
                # the drift test's false-alarm probability over a horizon (docs/health.md §1)
                base.update(drift_alpha=a.drift_alpha, drift_horizon=a.drift_horizon)
    elif method == 'bpfkf':
        base.update(n_particles=a.bpfkf_particles, h_weights='predicted', history=a.history)
    else:
        msg = f'unknown method {method!r}'
        raise ValueError(msg)
    return base


def _design(task: Task) -> ThesisDesign:
    s = task.settings
    return ThesisDesign(n_steps=int(s['steps']), sigma_w2=task.sigma_w2, input_kind=s['input'],
                        seed=int(s['seed']))


def _line(task: Task, i: int, j: int, error: float | None, seconds: float,
          iterations: int | None = None, converged: bool | None = None,
          history: Sequence[float] | None = None, **extra: Any) -> dict[str, Any]:
    out: dict[str, Any] = {'method': task.method, 'i': int(i), 'j': int(j),
                           'sigma_w2': task.sigma_w2, 'settings': task.settings,
                           'error': _sig(error), 'iterations': iterations, 'converged': converged,
                           'seconds': _sig(seconds, 4)}
    if history is not None:
        # four digits are plenty for a log-scale figure and keep the committed files small
        out['history'] = [_sig(float(h), 4) for h in history]
    out.update(extra)
    return out


def run_task(task: Task) -> list[dict[str, Any]]:
    """Run one task (in a worker process) and return its result lines."""
    with np.errstate(all='ignore'):     # diverging runs overflow; their errors are recorded as is
        if task.method in ('point', 'joint'):
            return _filter_chunk(task)
        return [_single_run(task, i, j) for i, j in task.pairs]


def _single_run(task: Task, i: int, j: int) -> dict[str, Any]:
    d = _design(task)
    s = task.settings
    rec = d.record(i, j)
    theta = d.theta(j)
    t0 = time.perf_counter()
    if task.method == 'dual':
        try:
            res = dual_estimate(d.basis, rec, d.x0_mean, d.step_cov, d.prior.mean, d.prior.cov,
                                d.process_noise_density, epsilon=s['epsilon'],
                                max_iterations=s['max_iterations'])
        except EstimatorError as exc:
            return _line(task, i, j, None, time.perf_counter() - t0, None, False, failure=str(exc))
        return _line(task, i, j, float(theta_error(theta, res.theta)), res.seconds,
                     res.iterations, bool(res.converged))
    rng = np.random.default_rng([int(s['seed']), RNG_SALT[task.method], i, j])
    if task.method == 'psem':
        res = psem(d.basis, rec, d.x0_mean, d.step_cov, d.prior, d.process_noise_density,
                   s['n_particles'], s['n_smooth'], s['n_iterations'], rng)
        # PSEM has no stopping rule; "converged" applies the dual estimator's criterion
        # ‖θ̂_K - θ̂_{K-1}‖ < 1e-4 to the last iteration.
        last = float(np.linalg.norm(res.history[-1] - res.history[-2]))
        return _line(task, i, j, float(theta_error(theta, res.theta)), res.seconds,
                     s['n_iterations'], last < 1e-4, last_step=_sig(last, 4))
    if task.method == 'pgas':
        res = pgas(d.basis, rec, d.x0_mean, d.step_cov, d.prior, d.process_noise_density,
                   s['n_particles'], s['n_iterations'], s['burn_in'], rng)
        return _line(task, i, j, float(theta_error(theta, res.theta)), res.seconds,
                     s['n_iterations'])
    if task.method == 'bpfkf':
        filt = make_filter('dual_bpf_kf', d.basis, d.process_noise_density, d.sigma_v2,
                           particles=s['n_particles'], h_weights=s['h_weights'])
        grid = history_grid(d.n_steps, s['history'])
        res = run(filt, filt.initial(_prior(d), rng=rng), rec.displacements, rec.dts,
                  rec.depths, rec.variances, record_steps=grid if grid.size else None)
        final = res.summary
        if not (np.all(np.isfinite(final.theta)) and np.all(np.isfinite(final.theta_cov))):
            msg = 'dual BPF-KF produced a non-finite estimate'
            raise EstimatorError(msg)
        hist = theta_error(theta, res.theta) if grid.size else None
        return _line(task, i, j, float(theta_error(theta, final.theta)),
                     time.perf_counter() - t0, len(rec), history=hist)
    msg = f'unknown method {task.method!r}'
    raise ValueError(msg)


#: Time steps per block of synthesized depths in :func:`_filter_chunk` (bounds the memory).
_Y_BLOCK = 2048


def _prior(d: ThesisDesign) -> FilterPrior:
    """The design's priors of θ (the box's moments) and of the first position."""
    return FilterPrior(d.prior.mean, d.prior.cov, d.x0_mean, d.step_cov)


def _filter_chunk(task: Task) -> list[dict[str, Any]]:
    """Point or joint filter on all runs of ``task`` as one batch (shared displacements, per-run y).

    The depths ``ȳ^{ij} = Φ(x̄^i)ᵀθ^j + v̄^i`` are synthesized block by block in time, so a chunk
    of 1000 runs at T = 10⁵ needs the trajectories (1.6 MB each) but never the full ``(T+1) × B``
    depth matrix. ``seconds`` per run is the filter's wall time (not the depth synthesis) divided
    by the batch size.
    """
    d = _design(task)
    s = task.settings
    pairs = task.pairs
    b = len(pairs)
    n1 = d.n_steps + 1
    traj_ids = sorted({i for i, _ in pairs})
    states = {i: d.trajectory(i) for i in traj_ids}
    noise = {i: d.noise(i) for i in traj_ids}
    cols = {i: np.array([k for k, (ii, _) in enumerate(pairs) if ii == i]) for i in traj_ids}
    thetas = np.stack([d.theta(j) for _, j in pairs])             # (B, K)
    rec = d.record(*pairs[0], trajectory=states[pairs[0][0]])    # displacements, dts (shared)
    disp, dts = rec.displacements, rec.dts
    options = ({'gate': s.get('gate'), 'saturation': s.get('saturation')}
               if task.method == 'joint' else {})
    f = make_filter('thesis' if task.method == 'point' else 'joint', d.basis,
                    d.process_noise_density, d.sigma_v2, **options)
    state = f.initial(_prior(d), (b,))
    grid = history_grid(d.n_steps, int(s.get('history', 0)))
    hist = np.empty((grid.size, b))
    g = 0
    busy = 0.0
    y = np.empty((_Y_BLOCK, b))
    health = (BatchHealth(study_mapper_config(d, s['gate'], s.get('saturation'),
                                              **health_overrides(s)), b)
              if s.get('health') else None)
    guard_step = np.full(b, -1)
    for a in range(0, n1, _Y_BLOCK):
        e = min(a + _Y_BLOCK, n1)
        for i in traj_ids:
            c = cols[i]
            y[:e - a, c] = d.basis.features(states[i][a:e]) @ thetas[c].T + noise[i][a:e, None]
        here = grid[(grid >= a) & (grid < e)]
        if health is None:
            out = run(f, state, disp[a:e], dts[a:e], y[:e - a], record_steps=here - a)
            state = out.state
            rows = list(out.theta)
            busy += out.seconds
        else:
            truth = np.empty((e - a, b, 2))
            for i in traj_ids:
                truth[:, cols[i]] = states[i][a:e, None]
            state, rows, seconds = _health_block(f, state, disp[a:e], dts[a:e], y[:e - a],
                                                 here - a, health, guard_step, truth)
            busy += seconds
        for row in rows:
            hist[g] = theta_error(thetas, row)
            g += 1
    final = theta_error(thetas, f.summary(state).theta)
    final_position = np.asarray(f.summary(state).position)
    per_run = busy / b
    extra: list[dict[str, Any]] = [{} for _ in pairs]
    if health is not None:
        for k, ex in enumerate(extra):
            trig, guard = int(health.trigger_step[k]), int(guard_step[k])
            ex.update(trigger_step=trig if trig >= 0 else None,
                      guard_step=guard if guard >= 0 else None,
                      acts=bool(trig >= 0 or guard >= 0),
                      first_error_step=(int(health.first_error_step[k])
                                        if health.first_error_step[k] >= 0 else None),
                      ok_steps=int(health.steps[OK, k]), warn_steps=int(health.steps[WARN, k]),
                      error_steps=int(health.steps[ERROR, k]),
                      final_level=int(health.level[k]),
                      code_steps={c: int(v[k]) for c, v in health.code_steps.items()},
                      max_share=_sig(float(health.max_share[k]), 4),
                      max_drift=_sig(float(health.max_drift[k]), 4),
                      position_error=_sig(float(np.linalg.norm(
                          final_position[k] - states[pairs[k][0]][-1])), 4),
                      max_position_error=_sig(float(health.max_position_error[k]), 4),
                      first_off_step=(int(health.first_off_step[k])
                                      if health.first_off_step[k] >= 0 else None),
                      drift_pairs=int(health.drift_pairs[k]),
                      drift_tail=[int(v) for v in health.drift_tail[:, k]],
                      share_pairs=int(health.share_pairs[k]),
                      share_pairs_off=int(health.share_pairs_off[k]))
    return [_line(task, i, j, float(final[k]), per_run, n1, None,
                  history=hist[:, k] if grid.size else None, batch=b, **extra[k])
            for k, (i, j) in enumerate(pairs)]


def _health_block(f: Any, state: Any, disp: np.ndarray, dts: np.ndarray, y: np.ndarray,
                  record: np.ndarray, health: BatchHealth, guard_step: np.ndarray,
                  truth: np.ndarray | None = None) -> tuple[Any, list[np.ndarray], float]:
    """The steps of one block as :func:`wiener_mapping.filters.run` takes them, with the
    pipeline's health statistics and numerical guard after every update (``guard_step``: the
    first failing step per run, updated in place) and, given the true positions ``truth``
    ``(steps, B, 2)`` (m), the raw position error (:meth:`BatchHealth.observe_truth`). Returns
    the state, θ̂ at the ``record`` steps and the filter's seconds."""
    rows: list[np.ndarray] = []
    busy = 0.0
    slot = 0
    eye = np.eye(2)
    for t in range(y.shape[0]):
        t0 = time.perf_counter()
        state = f.predict(state, disp[t], dts[t])
        state, info = f.update(state, y[t])
        busy += time.perf_counter() - t0
        e, s = np.asarray(info.innovation), np.asarray(info.innovation_var)
        with np.errstate(invalid='ignore', divide='ignore'):
            nu = np.where((s > 0.0) & np.isfinite(s), e / np.sqrt(s), math.nan)
        g = f.summary(state)
        step = health.count
        health.observe(nu, g.position, g.position_cov, disp[t], f.process_noise * dts[t] + 0.0 * eye)
        if truth is not None:
            health.observe_truth(np.asarray(g.position), truth[t], step)
        bad = guard_failures(state.mean, state.cov)
        guard_step[(guard_step < 0) & bad] = step
        if slot < record.size and record[slot] == t:
            rows.append(np.array(g.theta))
            slot += 1
    return state, rows, busy


# ================================================================================ health
#: Offset (m) added to the design's depths when they are fed to the pipeline as sonar ranges:
#: ``ȳ = Φ(x)ᵀθ + v`` is negative in places (θ ∈ [2, 8]¹¹, |φ_k| ≤ 2, so ``ȳ ≥ −160 m``), and
#: the pipeline rejects negative ranges. The constant feature is φ₀ = 1, so a range ``ȳ + c``
#: is the same seabed with θ₀ shifted by ``c``; the prior box of θ₀ is shifted with it, and the
#: joint filter's moments are invariant to it (φ₀ has no spread and no gradient).
RANGE_OFFSET = 200.0

#: Health codes the batched statistics evaluate (docs/health.md §2); the others cannot occur on
#: the design's data (regular stamps on both streams, no gaps, no relocalization before the
#: first trigger, which hands the run to the pipeline).
BATCH_CODES = ('gated', 'position_std', 'accuracy', 'drift', 'nis')


def health_overrides(settings: dict[str, Any]) -> dict[str, Any]:
    """The pipeline's settings a run's recorded ``settings`` change from the node's defaults:
    the drift test's α and horizon when the run was made with ``--drift-horizon``."""
    if settings.get('drift_horizon') is None:
        return {}
    return {'health_drift_alpha': float(settings['drift_alpha']),
            'health_drift_horizon': int(settings['drift_horizon'])}


def study_mapper_config(d: ThesisDesign, gate: float, saturation: float | None,
                        **overrides: Any) -> MapperConfig:
    """The pipeline's configuration equivalent to the batched joint filter on design ``d``.

    Thesis basis, A = I, B = dt·I (the velocity ``u`` held over each step of ``dt`` s), process
    noise density ``Σw/dt``, σv², the 4σ gate and the saturation, the prior box of θ (θ₀'s moved
    by :data:`RANGE_OFFSET`) and of x₀ (mean ``x0_mean``, covariance Σw). The defaults of
    ``max_speed`` (30 m/s) and ``max_acceleration`` (1000 m/s²) hold: the multisine input's
    speed is at most 5·4.5 = 22.5 m/s and its sampled change at most
    ``9 Σ_v |sin(v·dt/2)| / dt`` = 241 m/s² (docs/health.md §5.8). Everything else is the
    node's default, the health monitor and the relocalization bank included.
    """
    k = d.basis.size
    lo = [d.prior_low + RANGE_OFFSET] + [d.prior_low] * (k - 1)
    hi = [d.prior_high + RANGE_OFFSET] + [d.prior_high] * (k - 1)
    options: dict[str, Any] = dict(
        basis_preset='thesis', prior_lower=lo, prior_upper=hi,
        measurement_variance=d.sigma_v2, process_noise=[d.sigma_w2 / d.dt],
        initial_position=list(d.x0_mean), initial_covariance=[d.sigma_w2], filter='joint',
        innovation_gate=gate, innovation_saturation=saturation or 0.0)
    options.update(overrides)
    return MapperConfig(**options)


def mapper_run(d: ThesisDesign, i: int, j: int, gate: float, saturation: float | None,
               levels: bool = False, **overrides: Any) -> dict[str, Any]:
    """Run ``(i, j)`` of design ``d`` message by message through ``OnlineMapper``.

    Velocity ``u_k`` and depth ``ȳ_k + RANGE_OFFSET`` are both stamped ``t_k = 1 s + k·dt``;
    under zero-order hold the pair at ``t_{k+1}`` integrates ``u_k·dt``, the design's
    displacement. Returns the final θ (θ₀ moved back), position, the pipeline's counters, the
    updates that carried each health code (``code_updates``) and the health per update (level and codes of every update when ``levels``) and the update at
    which the first relocalization started.
    """
    from wiener_mapping.stream.mapper import OnlineMapper   # heavier import, only here

    mapper = OnlineMapper(study_mapper_config(d, gate, saturation, **overrides))
    rec = d.record(i, j)
    disp, y = rec.displacements, rec.depths
    dt_ns = round(d.dt * 1e9)
    n1 = d.n_steps + 1
    per_step: list[tuple[int, tuple[str, ...]]] = []
    counts = np.zeros(3, dtype=int)
    first_error = first_reloc = None
    code_updates: dict[str, int] = {}
    updates = 0
    t0 = time.process_time()
    for k in range(n1):
        stamp = 1_000_000_000 + k * dt_ns
        v = disp[min(k + 1, n1 - 1)] / d.dt
        mapper.add_velocity(stamp, float(v[0]), float(v[1]))
        got = mapper.add_depth(stamp, float(y[k]) + RANGE_OFFSET)
        for _ in got:
            if first_reloc is None and any(ev.kind == 'relocalizing'
                                           for ev in mapper.pop_events()):
                first_reloc = updates
            h = mapper.health()
            counts[h.level] += 1
            for c in h.codes:
                code_updates[c] = code_updates.get(c, 0) + 1
            if h.level == ERROR and first_error is None:
                first_error = updates
            if levels:
                per_step.append((h.level, h.codes))
            updates += 1
    seconds = time.process_time() - t0
    g = mapper.state
    theta = np.array(g.theta)
    theta[0] -= RANGE_OFFSET
    st = mapper.stats()
    rejected = sum(n for per in st.rejected.values() for n in per.values())
    out = {'theta': theta, 'position': np.array(g.position), 'updates': updates,
           'relocalizations': st.relocalizations, 'numerical': st.numerical,
           'rejected': rejected, 'velocity_gaps': st.velocity_gaps, 'ok_steps': int(counts[OK]),
           'warn_steps': int(counts[WARN]), 'error_steps': int(counts[ERROR]),
           'first_error_step': first_error, 'first_relocalization_step': first_reloc,
           'code_updates': code_updates,
           'final_level': int(mapper.health().level),
           'seconds': seconds}
    if levels:
        out['levels'] = per_step
    return out


class BatchHealth:
    """The health level and the relocalization trigger of ``OnlineMapper`` over a batch of runs.

    The statistics of :class:`~wiener_mapping.stream.health.HealthMonitor` (docs/health.md §1)
    computed with the same operations in the same order, vectorized over the runs: the gated
    share and NIS of the last ``window`` pairs (running sums, as the monitor keeps them), the
    position std ``√λmax(P)``, the drift test over ``drift_window`` pairs. :meth:`observe`
    returns the level of every run after the pair, and records per run the first pair at which
    the pipeline would start a relocalization (window full and gated share ≥
    ``recovery_trigger``, or the drift test failing). Only the codes of :data:`BATCH_CODES`
    are evaluated; ``test/bench/test_reproduce_health.py`` checks the levels per pair against the
    pipeline's own monitor.
    """

    def __init__(self, config: MapperConfig, batch: int, displacement_dim: int = 2) -> None:
        th: HealthThresholds = config.health_thresholds
        self.th = th
        self.trigger_share = config.recovery_settings.trigger
        self.recovery = config.recovery_settings.enabled
        monitor = HealthMonitor(th)
        self.drift_bound = monitor.drift_bound
        self.nis_hi = np.array([math.nan] + [monitor.nis_bounds(k)[1]
                                            for k in range(1, th.window + 1)])
        b = batch
        self.count = 0
        self._gated = np.zeros((th.window, b), dtype=bool)
        self._nu2 = np.zeros((th.window, b))
        self._n_gated = np.zeros(b, dtype=int)
        self._nis_sum = np.zeros(b)
        n = th.drift_window + 1
        self._x = np.zeros((n, b, 2))
        self._p = np.zeros((n, b, 2, 2))
        self._d = np.zeros((n, displacement_dim))
        self._c = np.zeros((n, 2, 2))
        self._disp_sum = np.zeros(displacement_dim)
        self._cov_sum = np.zeros((2, 2))
        self.trigger_step = np.full(b, -1)
        self.first_error_step = np.full(b, -1)
        self.steps = np.zeros((3, b), dtype=int)
        self.code_steps = {c: np.zeros(b, dtype=int) for c in BATCH_CODES}
        self.max_share = np.zeros(b)           # over full windows
        self.max_drift = np.zeros(b)
        self.level = np.zeros(b, dtype=int)
        self.max_position_error = np.zeros(b)
        self.first_off_step = np.full(b, -1)
        # pairs with a full drift window, and of them those beyond each of DRIFT_TAIL
        self.drift_pairs = np.zeros(b, dtype=int)
        self.drift_tail = np.zeros((len(DRIFT_TAIL), b), dtype=int)
        self._share_fires = np.zeros(b, dtype=bool)
        self.share_pairs = np.zeros(b, dtype=int)       # full windows, share ≥ trigger
        self.share_pairs_off = np.zeros(b, dtype=int)   # … and the position off (observe_truth)

    def observe(self, nu: np.ndarray, position: np.ndarray, position_cov: np.ndarray,
                displacement: np.ndarray, step_cov: np.ndarray) -> np.ndarray:
        """One pair of every run: normalized innovations ``nu`` ``(B,)``, the updated position
        ``(B, 2)`` (m) and its covariance ``(B, 2, 2)`` (m²), the step's displacement ``(2,)``
        (m, shared) and its covariance ``(2, 2)`` (m²). Returns the level of every run."""
        th = self.th
        t = self.count
        # drift (HealthMonitor._observe_track)
        self._disp_sum = self._disp_sum + displacement
        self._cov_sum = self._cov_sum + step_cov
        n = th.drift_window
        slot = t % (n + 1)
        self._x[slot], self._p[slot] = position, position_cov
        self._d[slot], self._c[slot] = self._disp_sum, self._cov_sum
        drift = np.full(nu.shape, math.nan)
        if t >= n:
            old = (t - n) % (n + 1)
            d = (position - self._x[old]) - (self._disp_sum - self._d[old])
            cov = position_cov + self._p[old] + (self._cov_sum - self._c[old])
            drift = _mahalanobis(d, 0.5 * (cov + np.swapaxes(cov, -1, -2)))
        # the window (HealthMonitor.observe)
        with np.errstate(invalid='ignore'):
            gated = ~np.isfinite(nu) | (np.abs(nu) > th.gate)
        nu2 = np.where(gated, 0.0, nu * nu)
        w = th.window
        slot = t % w
        self._n_gated = self._n_gated + gated
        self._nis_sum = self._nis_sum + nu2
        if t >= w:
            self._n_gated = self._n_gated - self._gated[slot]
            self._nis_sum = self._nis_sum - self._nu2[slot]
        self._gated[slot], self._nu2[slot] = gated, nu2
        self.count = t + 1
        a, b, dd = position_cov[:, 0, 0], position_cov[:, 0, 1], position_cov[:, 1, 1]
        half = 0.5 * (a + dd)
        rad = np.sqrt(np.maximum(0.25 * (a - dd) ** 2 + b * b, 0.0))
        std = np.sqrt(np.maximum(half + rad, 0.0))
        # the assessment (HealthMonitor.assess), codes of BATCH_CODES only
        nw = min(self.count, w)
        share = self._n_gated / nw
        k = nw - self._n_gated
        with np.errstate(invalid='ignore', divide='ignore'):
            nis = np.where(k > 0, np.maximum(self._nis_sum, 0.0) / np.maximum(k, 1), math.nan)
        big = nw >= min(w, 10)
        gated_error = big & (share >= th.gated_error)
        gated_warn = big & ~gated_error & (share >= th.gated_warn)
        std_error = std > th.position_std_error
        std_warn = ~std_error & (std > th.position_std_warn)
        # the monitor's exact test (docs/health.md §2), decided by its bounds where they can
        accuracy = centred_exceeds(position_cov, th.accuracy, 1.0 - ACCURACY_LEVEL) \
            if th.accuracy > 0.0 else np.zeros_like(std_error)
        drifting = np.isfinite(drift) & (drift > self.drift_bound)
        nis_warn = (k >= 10) & (nis > self.nis_hi[k])
        error = gated_error | std_error | accuracy
        warn = gated_warn | std_warn | drifting | nis_warn
        level = np.where(error, ERROR, np.where(warn, WARN, OK))
        for code, hit in (('gated', gated_error | gated_warn), ('position_std', std_error | std_warn),
                          ('accuracy', accuracy), ('drift', drifting), ('nis', nis_warn)):
            self.code_steps[code] += hit
        self.steps[level, np.arange(level.size)] += 1
        self.first_error_step = np.where((self.first_error_step < 0) & error, t,
                                         self.first_error_step)
        if self.count >= w:
            self.max_share = np.maximum(self.max_share, share)
            self._share_fires = share >= self.trigger_share
            self.share_pairs += self._share_fires
            fire = self._share_fires | drifting
            if self.recovery:
                self.trigger_step = np.where((self.trigger_step < 0) & fire, t, self.trigger_step)
        self.max_drift = np.fmax(self.max_drift, drift)
        if t >= n:
            self.drift_pairs += np.isfinite(drift)
            with np.errstate(invalid='ignore'):
                self.drift_tail += drift[None, :] > np.array(DRIFT_TAIL)[:, None]
        self.level = level
        return level


    def observe_truth(self, position: np.ndarray, truth: np.ndarray, step: int) -> None:
        """The raw position error ``|x̂ − x|`` (m, not folded modulo the map's lattice) of
        every run after pair ``step``: its maximum, the first pair at which it exceeds
        :data:`OFF_M` (the survey bench's "lost", docs/health.md §5), and how many of the pairs
        whose window reached the gated-share trigger had it beyond :data:`OFF_M`. Not a health
        statistic: the truth is known to the study only. Call after :meth:`observe`."""
        err = np.linalg.norm(position - truth, axis=-1)
        self.share_pairs_off += self._share_fires & (err > OFF_M)
        self.max_position_error = np.fmax(self.max_position_error, err)
        self.first_off_step = np.where((self.first_off_step < 0) & (err > OFF_M), step,
                                       self.first_off_step)


#: Levels of the drift statistic whose exceedances the batched health counts: against
#: P(χ²₂ > c) = exp(−c/2), the statistic's tail (docs/health.md §1, §5.9); 18.42 and 32.24 are
#: the bounds at 10⁻⁴ and 10⁻⁷ per pair.
DRIFT_TAIL = (6.0, 10.0, 14.0, 18.42, 24.0, 32.24)

#: Raw position error (m) beyond which a run of the study counts as off (lost while it lasts),
#: the survey bench's criterion (docs/health.md §5).
OFF_M = 1.5


def _mahalanobis(d: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """``dᵀ cov⁻¹ d`` per run by the Cholesky factor (NaN where it fails), as the monitor."""
    try:
        low = np.linalg.cholesky(cov)
        z = np.linalg.solve(low, d[..., None])[..., 0]
        return np.einsum('...i,...i->...', z, z)
    except np.linalg.LinAlgError:
        out = np.full(d.shape[:-1], math.nan)
        for r in range(d.shape[0]):
            try:
                z = np.linalg.solve(np.linalg.cholesky(cov[r]), d[r])
            except np.linalg.LinAlgError:
                continue
            out[r] = float(z @ z)
        return out


def guard_failures(z: np.ndarray, Z: np.ndarray) -> np.ndarray:
    """Runs whose joint state fails the pipeline's numerical guard (``stream.guard.healthy``:
    a non-finite estimate, an asymmetric Σθ or P beyond 1e-9 of their largest entry, Σθ not
    positive definite, P not positive definite); ``z`` ``(B, 2 + K)``, ``Z`` ``(B, 2 + K, 2 + K)``."""
    bad = ~np.isfinite(z).all(axis=-1) | ~np.isfinite(Z).all(axis=(-2, -1))
    for block in (Z[:, 2:, 2:], Z[:, :2, :2]):
        scale = np.abs(block).max(axis=(-2, -1))
        asym = np.abs(block - np.swapaxes(block, -1, -2)).max(axis=(-2, -1))
        bad |= asym > 1e-9 * scale
    p = Z[:, :2, :2]
    with np.errstate(invalid='ignore', divide='ignore'):
        bad |= ~((p[:, 0, 0] > 0.0) & (p[:, 1, 1] - p[:, 1, 0] ** 2 / p[:, 0, 0] > 0.0))
    sig = np.where(bad[:, None, None], np.eye(Z.shape[-1] - 2), Z[:, 2:, 2:])
    try:
        np.linalg.cholesky(sig)
    except np.linalg.LinAlgError:
        for r in np.flatnonzero(~bad):
            try:
                np.linalg.cholesky(sig[r])
            except np.linalg.LinAlgError:
                bad[r] = True
    return bad


def build_tasks(study: str, a: argparse.Namespace, done: set[tuple[str, int, int, str]]
                ) -> list[Task]:
    """Pending tasks of a study: per-run tasks, or chunks of ``--batch`` runs for the filters."""
    pairs = (run_pairs(a.trajectories, a.thetas, a.runs) if getattr(a, 'pairs', None) is None
             else [tuple(p) for p in a.pairs])
    tasks: list[Task] = []
    for sigma in a.sigma_w2:
        for method in a.methods:
            settings = method_settings(study, method, a)
            sj = settings_json(settings)
            todo = [p for p in pairs if (method, p[0], p[1], sj) not in done]
            if method in ('point', 'joint'):
                # sorted by trajectory, so that a chunk needs as few trajectories as possible
                todo.sort()
                for k in range(0, len(todo), a.batch):
                    tasks.append(Task(study, method, sigma, todo[k:k + a.batch], settings))
            else:
                tasks.extend(Task(study, method, sigma, [p], settings) for p in todo)
    return tasks


def run_study(study: str, a: argparse.Namespace) -> int:
    """Run every pending run of ``study``; returns the number of failed tasks."""
    if a.nice and a.workers <= 1 and a.scheduler is None:
        os.nice(a.nice)   # in-process run; pool workers get the niceness from run_tasks
    writer = ResultWriter(a.results_dir)
    done: set[tuple[str, int, int, str]] = set()
    tag = 'health' if getattr(a, 'health', False) else ''
    for sigma in a.sigma_w2:
        done.update(run_key(ln) for ln in load_results(result_path(a.results_dir, study, sigma,
                                                                   tag)))
    tasks = build_tasks(study, a, done)
    total = sum(len(t.pairs) for t in tasks)
    n_pairs = (len(run_pairs(a.trajectories, a.thetas, a.runs))
               if getattr(a, 'pairs', None) is None else len(a.pairs))
    print(f'{study}: {n_pairs} runs per method and σw² selected, {total} pending '
          f'({len(tasks)} tasks), T = {a.steps}, workers = {a.workers}', flush=True)
    if not tasks:
        return 0
    failures = 0
    t_start = time.perf_counter()
    bar: tqdm | None = None

    def start_bar() -> tqdm:
        return tqdm(total=total, unit='run', desc=study, smoothing=0.05, disable=a.quiet)

    def finish(task: Task, lines: list[dict[str, Any]]) -> None:
        writer.append(task.study, task.sigma_w2, lines, tag)
        if bar is not None:
            bar.update(len(lines))

    for done in run_tasks(run_task, tasks, workers=a.workers, scheduler=a.scheduler,
                          nice=a.nice):
        if bar is None:   # tqdm's monitor thread starts after the workers are forked
            bar = start_bar()
        if done.error is not None:   # report and keep going; the runs stay pending
            failures += 1
            task = done.task
            print(f'error: {task.method} σw²={task.sigma_w2} runs {task.pairs[:3]}…: '
                  f'{done.error!r}', file=sys.stderr)
        else:
            finish(done.task, done.result)
    if bar is not None:
        bar.close()
    wall = time.perf_counter() - t_start
    print(f'{study}: {total} runs in {wall:.0f} s wall ({failures} failed tasks)', flush=True)
    return failures


# ================================================================================ summary
def summarize(errors: Sequence[float | None]) -> dict[str, float]:
    """Table 5-1 / 6-1 statistics of the finite errors: mean, std (ddof 0), median, Q1, Q3, IQR,
    n (finite runs) and n_failed (runs without a finite error)."""
    e = np.array([x for x in errors if x is not None and math.isfinite(x)], dtype=float)
    failed = len(errors) - e.size
    if e.size == 0:
        return {'n': 0, 'n_failed': failed}
    q1, med, q3 = np.percentile(e, [25, 50, 75])
    return {'mean': float(np.mean(e)), 'std': float(np.std(e)), 'median': float(med),
            'Q1': float(q1), 'Q3': float(q3), 'IQR': float(q3 - q1), 'n': int(e.size),
            'n_failed': failed}


def _fmt(x: float | None) -> str:
    """Four significant digits (the thesis prints four decimals; small errors need digits)."""
    if x is None or not math.isfinite(x):
        return '–'
    return f'{x:.4g}'


def settings_label(study: str, method: str, s: dict[str, Any]) -> str:
    """Compact human-readable settings of a group (T and the method's own parameters)."""
    parts = [f'T={s["steps"]}']
    if s.get('input') != DEFAULT_INPUT.get(study):
        parts.append(f'{s.get("input")} input')
    if method == 'dual':
        parts.append(f'ε={s["epsilon"]:g}')
    elif method == 'psem':
        parts += [f'N_f={s["n_particles"]}', f'N_s={s["n_smooth"]}', f'K={s["n_iterations"]}']
    elif method == 'pgas':
        parts += [f'N_f={s["n_particles"]}', f'K={s["n_iterations"]}', f'L={s["burn_in"]}']
    elif method == 'bpfkf':
        parts.append(f'N_f={s["n_particles"]}')
    elif method == 'joint' and s.get('gate') is not None:
        parts.append(f'gate={s["gate"]:g}σ')
        if s.get('saturation') is not None:
            parts.append(f'saturation={s["saturation"]:g}σ')
        if s.get('health'):
            parts.append('with the pipeline\'s health statistics')
    if s.get('seed', 0) != 0:
        parts.append(f'seed={s["seed"]}')
    return ', '.join(parts)


@dataclass
class Group:
    """All result lines of one (study, σw², method, settings)."""

    study: str
    sigma_w2: float
    method: str
    settings: dict[str, Any]
    lines: list[dict[str, Any]]

    @property
    def errors(self) -> list[float | None]:
        return [ln['error'] for ln in self.lines]

    @property
    def pairs(self) -> set[tuple[int, int]]:
        return {(int(ln['i']), int(ln['j'])) for ln in self.lines}

    @property
    def label(self) -> str:
        return settings_label(self.study, self.method, self.settings)


def load_groups(results_dir: Path) -> list[Group]:
    """Every (study, σw², method, settings) group in ``results_dir`` (duplicate keys counted once)."""
    groups: dict[tuple[str, float, str, str], Group] = {}
    for path in sorted(Path(results_dir).glob('*.jsonl')):
        study, _, rest = path.stem.partition('_')
        sigma_text = rest.partition('_')[0]      # <study>_<σw²>[_<tag>]
        if study not in STUDIES:
            continue
        seen: set[tuple[str, int, int, str]] = set()
        for ln in load_results(path):
            key = run_key(ln)
            if key in seen:
                continue
            seen.add(key)
            gk = (study, float(sigma_text), ln['method'], key[3])
            if gk not in groups:
                groups[gk] = Group(study, float(sigma_text), ln['method'], ln['settings'], [])
            groups[gk].lines.append(ln)
    order = {m: k for k, m in enumerate(('dual', 'psem', 'pgas', 'point', 'joint', 'bpfkf'))}
    return sorted(groups.values(), key=lambda g: (STUDIES.index(g.study), g.sigma_w2,
                                                  order.get(g.method, 99), -len(g.lines), g.label))


def _stats_row(cells: list[str], st: dict[str, float] | tuple[float, ...] | None,
               tail: str = '–') -> str:
    if st is None:
        vals = ['–'] * 6
    elif isinstance(st, tuple):
        vals = [_fmt(v) for v in st]
    else:
        vals = [_fmt(st.get(k)) for k in STAT_NAMES]
    return '| ' + ' | '.join([*cells, *vals, tail]) + ' |'


def stats_table(groups: list[Group], restrict: set[tuple[int, int]] | None = None) -> list[str]:
    """Markdown rows: each group's statistics (on ``restrict`` pairs if given), then the thesis's."""
    out = ['| σw² | method | source | n | ' + ' | '.join(STAT_NAMES) + ' | runs > 1 |',
           '|---|---|---|---|' + '---|' * (len(STAT_NAMES) + 1)]
    shown: set[tuple[float, str]] = set()
    for g in groups:
        lines = g.lines if restrict is None else [ln for ln in g.lines
                                                  if (int(ln['i']), int(ln['j'])) in restrict]
        st = summarize([ln['error'] for ln in lines])
        n = f'{st["n"]}' + (f' (+{st["n_failed"]} failed)' if st['n_failed'] else '')
        above = sum(1 for ln in lines if ln['error'] is None or ln['error'] > DIVERGED)
        out.append(_stats_row([f'{g.sigma_w2:g}', LABELS.get(g.method, g.method),
                               f'this run: {g.label}', n], st if st['n'] else None, f'{above}'))
        th = THESIS.get((g.study, g.sigma_w2, g.method))
        # the thesis row once per (σw², method), after its largest group (groups come sorted so)
        if th is not None and (g.sigma_w2, g.method) not in shown:
            shown.add((g.sigma_w2, g.method))
            out.append(_stats_row([f'{g.sigma_w2:g}', LABELS.get(g.method, g.method),
                                   'thesis', '10000'], th))
    return out


def runtime_table(groups: list[Group]) -> list[str]:
    """Markdown rows: iterations, convergence and seconds per run (and run-steps/s online)."""
    out = ['| study | σw² | method | settings | n | iterations or updates: median (min–max) | '
           'converged | seconds/run: median (mean) | run-steps/s per process (median) | '
           'CPU hours |',
           '|---|---|---|---|---|---|---|---|---|---|']
    for g in groups:
        its = [ln['iterations'] for ln in g.lines if ln.get('iterations') is not None]
        conv = [ln['converged'] for ln in g.lines if ln.get('converged') is not None]
        secs = np.array([ln['seconds'] for ln in g.lines if ln.get('seconds') is not None])
        it_txt = (f'{np.median(its):g} ({min(its)}–{max(its)})' if its else '–')
        conv_txt = f'{sum(conv)}/{len(conv)}' if conv else '–'
        sec_txt = f'{np.median(secs):.3g} ({np.mean(secs):.3g})' if secs.size else '–'
        rate = ''
        if g.study == 'online' and secs.size:
            rate = f'{np.median((g.settings["steps"] + 1) / secs):.3g}'
        out.append(f'| {g.study} | {g.sigma_w2:g} | {g.method} | {g.label} | {len(g.lines)} | '
                   f'{it_txt} | {conv_txt} | {sec_txt} | {rate or "–"} | '
                   f'{secs.sum() / 3600:.2f} |')
    return out


def _main_groups(groups: list[Group]) -> list[Group]:
    """Per (study, σw², method) the group with the most runs (what the figures show)."""
    best: dict[tuple[str, float, str], Group] = {}
    for g in groups:
        k = (g.study, g.sigma_w2, g.method)
        if k not in best or len(g.lines) > len(best[k].lines):
            best[k] = g
    return [g for g in groups if best[(g.study, g.sigma_w2, g.method)] is g]


def pairwise_table(groups: list[Group]) -> list[str]:
    """Markdown rows comparing every two main groups of a (study, σw²) on the runs they share."""
    out = ['| study | σw² | A vs B | common runs | median A | median B | A > 1 | B > 1 | '
           'A > 1 and B ≤ 1 | B > 1 and A ≤ 1 |', '|---|---|---|---|---|---|---|---|---|---|']
    main = _main_groups(groups)
    for ka, ga in enumerate(main):
        for gb in main[ka + 1:]:
            if (gb.study, gb.sigma_w2) != (ga.study, ga.sigma_w2):
                continue
            ea = {(int(ln['i']), int(ln['j'])): ln['error'] for ln in ga.lines}
            eb = {(int(ln['i']), int(ln['j'])): ln['error'] for ln in gb.lines}
            common = sorted(set(ea) & set(eb))
            if not common:
                continue
            bad_a = {p for p in common if ea[p] is None or ea[p] > DIVERGED}
            bad_b = {p for p in common if eb[p] is None or eb[p] > DIVERGED}
            med_a = summarize([ea[p] for p in common]).get('median')
            med_b = summarize([eb[p] for p in common]).get('median')
            out.append(f'| {ga.study} | {ga.sigma_w2:g} | {ga.method} vs {gb.method} | '
                       f'{len(common)} | {_fmt(med_a)} | {_fmt(med_b)} | {len(bad_a)} | '
                       f'{len(bad_b)} | {len(bad_a - bad_b)} | {len(bad_b - bad_a)} |')
    return out if len(out) > 2 else []


def summary_text(groups: list[Group]) -> str:
    """The whole Markdown summary: statistics, paired statistics and run times."""
    out: list[str] = []
    for study, title in (('batch', 'Table 5-1 (batch, Section 5-1)'),
                         ('online', 'Table 6-1 (online, Section 6-4)')):
        sg = [g for g in groups if g.study == study]
        if not sg:
            continue
        out += [f'### {title}: ‖θ − θ̂‖², all recorded runs', '']
        out += stats_table(sg) + ['']
        # Paired view: the runs every method has in common, so that methods with fewer runs
        # are compared on the same records.
        paired_rows: list[str] = []
        for sigma in sorted({g.sigma_w2 for g in sg}):
            mg = [g for g in _main_groups(sg) if g.sigma_w2 == sigma]
            if len(mg) < 2:
                continue
            common = set.intersection(*(g.pairs for g in mg))
            if all(len(g.pairs) == len(common) for g in mg) or not common:
                continue
            rows = stats_table(mg, common)
            paired_rows += rows[2:] if paired_rows else rows
        if paired_rows:
            out += [f'### {title}: paired subset (the runs all methods of a σw² have in common)',
                    ''] + paired_rows + ['']
    pw = pairwise_table(groups)
    if pw:
        out += ['### Pairwise comparison on shared runs (largest group per method; '
                f'"> 1": ‖θ − θ̂‖² > {DIVERGED:g} or no finite estimate)', ''] + pw + ['']
    if groups:
        out += ['### Iterations and run time', ''] + runtime_table(groups) + ['']
    return '\n'.join(out)


def make_figures(groups: list[Group], figures_dir: Path) -> list[Path]:
    """Figure 5-2 (error histograms), 6-3 (error vs t) and 6-4 (final-error box plots) as PNGs."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt

    figures_dir = Path(figures_dir)
    figures_dir.mkdir(parents=True, exist_ok=True)
    main = _main_groups(groups)
    written: list[Path] = []

    def finite(g: Group) -> np.ndarray:
        return np.array([x for x in g.errors if x is not None and x > 0 and math.isfinite(x)])

    def colour(g: Group) -> str:
        return BATCH_POINT_COLOUR if (g.study, g.method) == ('batch', 'point') else COLOURS[g.method]

    def legend(g: Group, n: int) -> str:
        return f'{LABELS.get(g.method, g.method)} (n={n})'

    batch = [g for g in main if g.study == 'batch']
    if batch:
        sigmas = sorted({g.sigma_w2 for g in batch})
        fig, axes = plt.subplots(1, len(sigmas), figsize=(6 * len(sigmas), 4.2), squeeze=False)
        for ax, sigma in zip(axes[0], sigmas):
            gs = [g for g in batch if g.sigma_w2 == sigma]
            logs = [np.log10(finite(g)) for g in gs]
            allv = np.concatenate([v for v in logs if v.size] or [np.zeros(1)])
            bins = np.linspace(allv.min(), allv.max() + 1e-9, 40)
            for g, v in zip(gs, logs):
                if not v.size:
                    continue
                ax.hist(v, bins=bins, density=True, histtype='stepfilled', alpha=0.25, color=colour(g))
                ax.hist(v, bins=bins, density=True, histtype='step', lw=1.4, color=colour(g),
                        label=legend(g, v.size))
                ax.axvline(np.log10(np.mean(10.0 ** v)), color=colour(g), ls='--', lw=1.5)
            ax.set_title(f'batch, T = {gs[0].settings["steps"]}, σw² = {sigma:g}')
            ax.set_xlabel('log10 ‖θ − θ̂‖²  (dashed: MSE)')
            ax.set_ylabel('density')
            ax.legend(fontsize=8)
        fig.tight_layout()
        p = figures_dir / 'reproduction_batch_error_hist.png'
        fig.savefig(p, dpi=120)
        plt.close(fig)
        written.append(p)

    online = [g for g in main if g.study == 'online']
    if online:
        sigmas = sorted({g.sigma_w2 for g in online})
        fig, axes = plt.subplots(1, len(sigmas), figsize=(6 * len(sigmas), 4.2), squeeze=False)
        for ax, sigma in zip(axes[0], sigmas):
            for g in (g for g in online if g.sigma_w2 == sigma):
                hist = [ln['history'] for ln in g.lines if ln.get('history')]
                if not hist:
                    continue
                grid = history_grid(g.settings['steps'], g.settings['history'])
                h = np.array([[np.nan if v is None else v for v in row] for row in hist], dtype=float)
                h = np.where(np.isfinite(h), h, np.inf)   # a diverged run sits above every band
                with np.errstate(all='ignore'):
                    mean = np.mean(h, axis=0)
                    lo, med, hi = np.percentile(h, [2, 50, 98], axis=0)
                ax.fill_between(grid, lo, hi, color=colour(g), alpha=0.2)
                ax.plot(grid, mean, color=colour(g), label=legend(g, h.shape[0]))
                # the median as well: a few diverged runs dominate the mean at σw² = 0.01
                ax.plot(grid, med, color=colour(g), ls=':', lw=1.2)
            ax.set_xscale('log')
            ax.set_yscale('log')
            ax.set_title(f'online, σw² = {sigma:g}')
            ax.set_xlabel('t (measurements)')
            ax.set_ylabel('‖θ − θ̂_t‖²  (solid: mean, dotted: median,\n'
                          'band: 2nd–98th percentile)')
            ax.legend(fontsize=8)
            ax.grid(True, which='major', alpha=0.3)
        fig.tight_layout()
        p = figures_dir / 'reproduction_online_error_vs_t.png'
        fig.savefig(p, dpi=120)
        plt.close(fig)
        written.append(p)

        fig, axes = plt.subplots(1, len(sigmas), figsize=(5 * len(sigmas), 4.2), squeeze=False)
        for ax, sigma in zip(axes[0], sigmas):
            gs = [g for g in online if g.sigma_w2 == sigma and finite(g).size]
            data = [finite(g) for g in gs]
            if not data:
                continue
            ax.boxplot(data, showmeans=True, whis=(0, 100),
                       meanprops={'marker': 'x', 'markeredgecolor': 'k'})
            ax.set_xticks(range(1, len(gs) + 1),
                          [f'{g.method}\n(n={d.size})' for g, d in zip(gs, data)])
            ax.set_yscale('log')
            ax.set_title(f'final error at t = T, σw² = {sigma:g}')
            ax.set_ylabel('‖θ − θ̂_T‖²  (x: mean; whiskers: min–max)')
        fig.tight_layout()
        p = figures_dir / 'reproduction_online_final_box.png'
        fig.savefig(p, dpi=120)
        plt.close(fig)
        written.append(p)
    return written


def run_summary(a: argparse.Namespace) -> int:
    groups = load_groups(a.results_dir)
    if not groups:
        print(f'no results in {a.results_dir}', file=sys.stderr)
        return 1
    text = summary_text(groups)
    print(text)
    if a.output:
        Path(a.output).write_text(text + '\n')
    if not a.no_figures:
        for p in make_figures(groups, a.figures_dir):
            print(f'figure: {p}')
    return 0


# ================================================================================ pipeline
def _health_lines(results_dir: Path, sigma_w2: float) -> list[dict[str, Any]]:
    """The batched runs with health statistics (``online_<σw²>_health.jsonl``), one per (i, j)."""
    seen: dict[tuple[int, int], dict[str, Any]] = {}
    for ln in load_results(result_path(results_dir, 'online', sigma_w2, 'health')):
        if ln.get('method') == 'joint' and ln['settings'].get('health'):
            seen.setdefault((int(ln['i']), int(ln['j'])), ln)
    return list(seen.values())


def _design_order(lines: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Lines sorted by the position of their (i, j) in :func:`run_pairs`' order."""
    order = {p: k for k, p in enumerate(run_pairs(100, 100))}
    return sorted(lines, key=lambda ln: order.get((int(ln['i']), int(ln['j'])), 10 ** 9))


def run_pipeline(a: argparse.Namespace) -> int:
    """Every batched run the pipeline would act on (``acts``: a relocalization trigger or the
    numerical guard), message by message through ``OnlineMapper`` (:func:`mapper_run`), in the
    design's order; appended to ``pipeline_<σw²>.jsonl`` (resumable)."""
    if a.nice:
        os.nice(a.nice)
    writer = ResultWriter(a.results_dir)
    failures = 0
    for sigma in a.sigma_w2:
        lines = _design_order(_health_lines(a.results_dir, sigma))
        want = [ln for ln in lines if ln.get('acts')]
        if a.pairs:
            chosen = {tuple(p) for p in a.pairs}
            want = [ln for ln in lines if (int(ln['i']), int(ln['j'])) in chosen]
        done = {(int(ln['i']), int(ln['j'])) for ln in load_results(
            result_path(a.results_dir, 'pipeline', sigma))}
        todo = [ln for ln in want if (int(ln['i']), int(ln['j'])) not in done]
        if a.limit is not None:
            todo = todo[:a.limit]
        print(f'pipeline σw²={sigma:g}: {len(want)} runs selected, {len(todo)} pending',
              flush=True)
        for ln in todo:
            s = ln['settings']
            d = ThesisDesign(n_steps=int(s['steps']), sigma_w2=sigma, input_kind=s['input'],
                             seed=int(s['seed']))
            i, j = int(ln['i']), int(ln['j'])
            try:
                r = mapper_run(d, i, j, float(s['gate']), s.get('saturation'),
                               **health_overrides(s))
            except Exception as exc:      # report and keep going; the run stays pending
                failures += 1
                print(f'error: pipeline run ({i}, {j}): {exc!r}', file=sys.stderr)
                continue
            err = float(theta_error(d.theta(j), r.pop('theta')))
            # raw, not folded modulo the map's lattice (the pipeline's frame is the design's)
            off = float(np.linalg.norm(r.pop('position') - d.trajectory(i)[-1]))
            out = {'method': 'pipeline', 'i': i, 'j': j, 'sigma_w2': sigma,
                   'settings': {k: v for k, v in s.items() if k != 'history'},
                   'error': _sig(err), 'batch_error': ln['error'],
                   'position_error': _sig(off, 4),
                   'batch_position_error': ln.get('position_error'),
                   'seconds': _sig(r.pop('seconds'), 4), **r}
            writer.append('pipeline', sigma, [out])
            print(f'  ({i}, {j}): error {err:.4g} (batched {ln["error"]}), '
                  f'{out["relocalizations"]} relocalizations, {out["error_steps"]} ERROR and '
                  f'{out["warn_steps"]} WARN updates, {out["seconds"]} s', flush=True)
    return failures


def health_rows(health: Sequence[dict[str, Any]], pipeline: dict[tuple[int, int], dict[str, Any]],
                runs: int | None = None) -> list[str]:
    """The §5.8 table of docs/health.md: the study's runs with the product's path.

    A run the pipeline does not act on is the batched run (its statistics never reach a
    relocalization trigger or the guard), so its error and its health are the batched ones;
    a run it acts on is taken from ``pipeline`` (message by message through ``OnlineMapper``).
    ``runs`` keeps the first ``runs`` of the design's order.
    """
    lines = _design_order(health)
    if runs is not None:
        order = set(run_pairs(100, 100, runs))
        lines = [ln for ln in lines if (int(ln['i']), int(ln['j'])) in order]
    prod, batch = [], []
    acted = pending = relocated = err_runs = warn_runs = final_err = 0
    bad_flagged = bad = false_err = good = 0
    for ln in lines:
        batch.append(ln['error'])
        key = (int(ln['i']), int(ln['j']))
        rec = pipeline.get(key) if ln.get('acts') else ln
        if ln.get('acts'):
            acted += 1
            if rec is None:
                pending += 1
                continue
            relocated += rec['relocalizations'] > 0
        e = rec['error']
        prod.append(e)
        flagged = rec['error_steps'] > 0
        err_runs += flagged
        warn_runs += rec['warn_steps'] > 0
        final_err += rec['final_level'] == ERROR
        if e is None or e > DIVERGED:
            bad += 1
            bad_flagged += flagged
        else:
            good += 1
            false_err += flagged
    sp, sb = summarize(prod), summarize(batch)
    above = sum(1 for e in prod if e is None or e > DIVERGED)
    above_b = sum(1 for e in batch if e is None or e > DIVERGED)
    n = len(lines)
    return ['| runs | with the product\'s path: > 1 | median | batched filter alone: > 1 | median | '
            'acted on (trigger or guard) | not yet through the pipeline | relocalized | '
            'flagged ERROR | flagged WARN | ERROR at the end | runs > 1 flagged ERROR | '
            'runs ≤ 1 flagged ERROR (false) |',
            '|---|---|---|---|---|---|---|---|---|---|---|---|---|',
            f'| {n} | {above} ({100 * above / max(len(prod), 1):.2f} %) | {_fmt(sp.get("median"))} | '
            f'{above_b} ({100 * above_b / max(n, 1):.2f} %) | {_fmt(sb.get("median"))} | {acted} | '
            f'{pending} | {relocated} | {err_runs} | {warn_runs} | {final_err} | '
            f'{bad_flagged} of {bad} | {false_err} of {good} |']


def position_lines(health: Sequence[dict[str, Any]],
                   pipeline: dict[tuple[int, int], dict[str, Any]],
                   runs: int | None = None) -> list[str]:
    """The runs by their raw position error (not folded modulo the map's lattice; records
    with ``max_position_error`` only): off by more than :data:`OFF_M` at some pair or at the
    end in the batched filter, the end with the product's path, and the runs never off that
    the product acts on or flags ERROR (false alarms by the survey bench's criterion)."""
    lines = [ln for ln in _design_order(health) if ln.get('max_position_error') is not None]
    if runs is not None:
        order = set(run_pairs(100, 100, runs))
        lines = [ln for ln in lines if (int(ln['i']), int(ln['j'])) in order]
    if not lines:
        return []
    ever = [ln for ln in lines if ln['max_position_error'] > OFF_M]
    never = [ln for ln in lines if ln['max_position_error'] <= OFF_M]
    end_b = sum(ln['position_error'] > OFF_M for ln in lines)
    prod = [pipeline.get((int(ln['i']), int(ln['j']))) if ln.get('acts') else ln for ln in lines]
    have = [r for r in prod if r is not None and r.get('position_error') is not None]
    end_p = sum(r['position_error'] > OFF_M for r in have)
    acts_never = sum(bool(ln.get('acts')) for ln in never)
    flag_never = [pipeline.get((int(ln['i']), int(ln['j']))) if ln.get('acts') else ln
                  for ln in never]
    false_err = sum(r['error_steps'] > 0 for r in flag_never if r is not None)
    pend = sum(r is None for r in flag_never)
    tails = [ln for ln in lines if ln.get('drift_tail') is not None]
    drift = []
    if tails:
        n = sum(ln['drift_pairs'] for ln in tails)
        cnt = np.sum([ln['drift_tail'] for ln in tails], axis=0)
        drift = [f'  drift statistic over {n} pairs of {len(tails)} runs: share beyond c '
                 + ', '.join(f'{c:g}: {k / n:.2e} (χ²₂ {math.exp(-c / 2):.2e})'
                             for c, k in zip(DRIFT_TAIL, cnt))]
    sp = sum(ln.get('share_pairs', 0) for ln in lines)
    so = sum(ln.get('share_pairs_off', 0) for ln in lines)
    shares = ([f'  pairs whose window reached the gated-share trigger (batched filter): {sp}, '
               f'of them with the position off by more than {OFF_M:g} m: {so} '
               f'({100 * so / sp:.1f} %)'] if sp else [])
    return drift + shares + [
            f'  raw position error > {OFF_M:g} m (batched filter): at some pair in {len(ever)} '
            f'of {len(lines)} runs, at the end in {end_b}; with the product\'s path at the end '
            f'in {end_p} of {len(have)} runs through it',
            f'  runs never off: {len(never)}; acted on {acts_never}; flagged ERROR {false_err}'
            f'{f" ({pend} not yet through the pipeline)" if pend else ""}',
            '  batched final position errors beyond the limit (m): '
            + ', '.join(f'{ln["position_error"]:.3g}' for ln in sorted(
                (ln for ln in lines if ln['position_error'] > OFF_M),
                key=lambda ln: ln['position_error'])),
            '  never off and acted on (largest position error, m): '
            + ', '.join(f'({ln["i"]}, {ln["j"]}) {ln["max_position_error"]:.3g}'
                        for ln in never if ln.get('acts'))]


def paired_line(health: Sequence[dict[str, Any]],
                pipeline: dict[tuple[int, int], dict[str, Any]], runs: int | None = None) -> str:
    """The product's and the bare filter's median map error on the same runs: those whose
    product error is known (not acted on, or through the pipeline), while some are pending."""
    lines = _design_order(health)
    if runs is not None:
        order = set(run_pairs(100, 100, runs))
        lines = [ln for ln in lines if (int(ln['i']), int(ln['j'])) in order]
    pairs = []
    for ln in lines:
        rec = pipeline.get((int(ln['i']), int(ln['j']))) if ln.get('acts') else ln
        if rec is not None:
            pairs.append((rec['error'], ln['error']))
    if not pairs:
        return '  no run with a known product error'
    prod = [p for p, _ in pairs]
    bare = [b for _, b in pairs]
    above = sum(1 for p in prod if p is None or p > DIVERGED)
    above_b = sum(1 for b in bare if b is None or b > DIVERGED)
    return (f'  on the {len(pairs)} runs whose product error is known: median '
            f'{_fmt(summarize(prod).get("median"))} with the product\'s path, '
            f'{_fmt(summarize(bare).get("median"))} for the bare filter; > 1: {above} and '
            f'{above_b}')


def run_health_summary(a: argparse.Namespace) -> int:
    """Print the §5.8 table for every σw² with health records."""
    for sigma in a.sigma_w2:
        health = _health_lines(a.results_dir, sigma)
        if not health:
            print(f'no health records for σw² = {sigma:g} in {a.results_dir}', file=sys.stderr)
            continue
        pipe = {(int(ln['i']), int(ln['j'])): ln
                for ln in load_results(result_path(a.results_dir, 'pipeline', sigma))}
        print(f'σw² = {sigma:g}')
        print('\n'.join(health_rows(health, pipe, a.runs)))
        for row in position_lines(health, pipe, a.runs):
            print(row)
        print(paired_line(health, pipe, a.runs))
        acting = [ln for ln in _design_order(health) if ln.get('acts')]
        for ln in acting:
            p = pipe.get((int(ln['i']), int(ln['j'])))
            why = 'guard' if ln.get('guard_step') is not None else f'trigger at pair {ln["trigger_step"]}'
            tail = ('pending' if p is None else
                    f'pipeline {p["error"]}, {p["relocalizations"]} relocalizations, '
                    f'first ERROR at {p["first_error_step"]}, final level {p["final_level"]}')
            print(f'  ({ln["i"]}, {ln["j"]}) {why}: batched {ln["error"]}; {tail}')
        ran = [(ln, pipe[(int(ln['i']), int(ln['j']))]) for ln in acting
               if (int(ln['i']), int(ln['j'])) in pipe and ln.get('guard_step') is None]
        same = sum(p.get('first_relocalization_step') == ln['trigger_step'] for ln, p in ran)
        print(f'  the pipeline\'s first relocalization started at the batched trigger pair in '
              f'{same} of {len(ran)} runs')
        ratio = [p['error'] / ln['error'] for ln, p in ran
                 if p.get('error') and ln.get('error') and ln['error'] <= DIVERGED]
        if ratio:
            q = np.percentile(ratio, [0, 50, 100])
            print(f'  acted-on runs ≤ 1 in the batched filter: pipeline error / batched error '
                  f'median {q[1]:.4g} (range {q[0]:.4g}–{q[2]:.4g}, {len(ratio)} runs)')
        calm = [ln['max_drift'] for ln in health if not ln.get('acts') and ln.get('max_drift')]
        share = [ln['max_share'] for ln in health if not ln.get('acts') and ln.get('max_share') is not None]
        if calm:
            print(f'  runs not acted on: largest drift statistic {max(calm):.4g} (bound '
                  f'{drift_bound(MapperConfig().health_thresholds):.4g}), largest gated share '
                  f'of a full window {max(share):.3g}')
    return 0


# ================================================================================ CLI
def _positive_int(text: str) -> int:
    v = int(text)
    if v < 1:
        raise argparse.ArgumentTypeError(f'expected a positive integer, got {text}')
    return v


def _pair(text: str) -> tuple[int, int]:
    try:
        i, j = (int(v) for v in text.split(','))
    except ValueError:
        raise argparse.ArgumentTypeError(f'expected I,J (two integers), got {text!r}') from None
    return i, j


def build_parser() -> argparse.ArgumentParser:
    """The command-line interface (``batch``, ``online``, ``summary``)."""
    p = argparse.ArgumentParser(description=__doc__.split('\n\n')[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog='Long studies: add --nice 19 (or run under nice -n 19).')
    sub = p.add_subparsers(dest='command', required=True)
    for study, T in (('batch', 100), ('online', 100_000)):
        s = sub.add_parser(study, help=f'run the {study} study (thesis Section '
                                       f'{"5-1" if study == "batch" else "6-4"})',
                           formatter_class=argparse.ArgumentDefaultsHelpFormatter)
        s.add_argument('--methods', nargs='+', choices=METHODS[study],
                       default=list(DEFAULT_METHODS[study]))
        s.add_argument('--sigma-w2', nargs='+', type=float, default=[0.001, 0.01],
                       help='per-step process-noise variances σw²')
        s.add_argument('--trajectories', type=_positive_int, default=100,
                       help='process-noise realizations i = 0..n-1 in the design')
        s.add_argument('--thetas', type=_positive_int, default=100,
                       help='θ draws j = 0..n-1 in the design')
        s.add_argument('--runs', type=int, default=None,
                       help='keep the first RUNS pairs of the spread-out (i, j) order (see '
                            'run_pairs); default: all trajectories × thetas')
        s.add_argument('--steps', type=_positive_int, default=T, help='T (T + 1 measurements)')
        s.add_argument('--input', choices=('uniform', 'multisine'), default=DEFAULT_INPUT[study],
                       help='input sequence: i.i.d. U[-200, 200]² (the Section 5-1 substitute) or '
                            'the Section 6-4 multisine (t = k·Δt seconds)')
        s.add_argument('--seed', type=int, default=0, help='root seed of the design and methods')
        s.add_argument('--workers', type=_positive_int, default=os.cpu_count() or 1,
                       help='worker processes (1: run in this process)')
        s.add_argument('--batch', type=_positive_int, default=1000,
                       help='runs per batched point/joint filter task')
        s.add_argument('--history', type=int, default=50 if study == 'online' else 0,
                       help='log-spaced points of the error-vs-t history (0: none)')
        s.add_argument('--nice', type=int, default=0, help='niceness increment for all processes')
        s.add_argument('--scheduler', default=None, metavar='ADDRESS',
                       help='run the tasks on a dask.distributed cluster (tcp://host:8786) '
                            'instead of local worker processes')
        s.add_argument('--results-dir', type=Path, default=RESULTS_DIR,
                       help='where the <study>_<σw²>.jsonl files are appended')
        s.add_argument('--quiet', action='store_true', help='no progress bar')
        if study == 'batch':
            s.add_argument('--epsilon', type=float, default=1e-4, help='dual: stopping threshold')
            s.add_argument('--max-iterations', type=_positive_int, default=1000,
                           help='dual: iteration cap')
            s.add_argument('--psem-particles', type=_positive_int, default=7000, help='PSEM N_f')
            s.add_argument('--psem-smooth', type=_positive_int, default=750, help='PSEM N_s')
            s.add_argument('--psem-iterations', type=_positive_int, default=1000, help='PSEM K')
            s.add_argument('--pgas-particles', type=_positive_int, default=7000, help='PGAS N_f')
            s.add_argument('--pgas-iterations', type=_positive_int, default=1000, help='PGAS K')
            s.add_argument('--pgas-burn-in', type=int, default=500, help='PGAS L')
        else:
            s.add_argument('--bpfkf-particles', type=_positive_int, default=6000,
                           help='dual BPF-KF N_f')
            s.add_argument('--joint-gate', type=float, default=4.0,
                           help='joint filter: innovation gate in standard deviations')
            s.add_argument('--joint-saturation', type=float, default=2.0,
                           help='joint filter: innovation saturation in standard deviations '
                           '(0: none, gated updates are skipped)')
            s.add_argument('--health', action='store_true',
                           help='joint filter: also the pipeline\'s health statistics and '
                           'relocalization trigger per run, into <study>_<σw²>_health.jsonl '
                           '(docs/health.md §5.8)')
            s.add_argument('--drift-horizon', type=_positive_int, default=None,
                           help='with --health: the drift test holds --drift-alpha over this '
                           'many pairs (docs/health.md §1, §5.9); default: the node\'s '
                           'health_drift_alpha and health_drift_horizon')
            s.add_argument('--drift-alpha', type=float, default=0.01,
                           help='with --drift-horizon: the false-alarm probability over it')
        if study == 'online':
            s.add_argument('--pairs', type=_pair, nargs='+', default=None, metavar='I,J',
                           help='run these (i, j) instead of the first RUNS of the order')
    s = sub.add_parser('pipeline', help='the runs the pipeline acts on (health records), '
                       'message by message through OnlineMapper (docs/health.md §5.8)',
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument('--sigma-w2', nargs='+', type=float, default=[0.01])
    s.add_argument('--pairs', type=_pair, nargs='+', default=None, metavar='I,J',
                   help='these recorded runs instead of the acted-on ones')
    s.add_argument('--limit', type=int, default=None, help='at most this many runs now')
    s.add_argument('--nice', type=int, default=0, help='niceness increment')
    s.add_argument('--results-dir', type=Path, default=RESULTS_DIR)
    s = sub.add_parser('health-summary', help='the docs/health.md §5.8 table from the health '
                       'and pipeline records', formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument('--sigma-w2', nargs='+', type=float, default=[0.01])
    s.add_argument('--runs', type=int, default=None, help='the first RUNS of the design order')
    s.add_argument('--results-dir', type=Path, default=RESULTS_DIR)
    s = sub.add_parser('summary', help='tables and figures from the JSONL results',
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument('--results-dir', type=Path, default=RESULTS_DIR)
    s.add_argument('--figures-dir', type=Path, default=FIGURES_DIR)
    s.add_argument('--output', type=Path, default=None, help='also write the Markdown here')
    s.add_argument('--no-figures', action='store_true')
    return p


def main(argv: Sequence[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    if a.command == 'summary':
        return run_summary(a)
    if a.command == 'pipeline':
        return 1 if run_pipeline(a) else 0
    if a.command == 'health-summary':
        return run_health_summary(a)
    return 1 if run_study(a.command, a) else 0


if __name__ == '__main__':
    sys.exit(main())
