#!/usr/bin/env python3
"""Survey benchmark: does each online filter keep the vehicle localized on realistic surveys?

Every run generates a survey and feeds it, message by message, through
:class:`~wiener_mapping.stream.mapper.OnlineMapper` — the code ``estimator_node`` runs — with
the chosen ``filter``. Two independent generators (docs/health.md §5):

* ``A``: :class:`~wiener_mapping_sim.trajectories.SurveySimulator` (the simulator node's code):
  process noise on the true track, exact velocities, pings at jittered times on the velocity
  clock (10 Hz velocity, 5 Hz sonar, ±20 ms), exact stamps, 5 % dropouts, 2 % outliers of ±5 m,
  the vehicle starts exactly at the prior mean.
* ``B``: written here, sharing nothing with A but the velocity profile: the true track is the
  exact path, the *measured* velocity carries white noise of variance ``q/Δt`` per axis (so
  dead reckoning drifts with density ``q``), velocity (10 Hz) and sonar (5 Hz) run on unrelated
  clocks (each with its own phase and a rate error up to ±200 ppm), every stamp carries its own
  error (±2 ms velocity, ±10 ms sonar), 2 % dropouts, 1 % outliers of 2–5 m of random sign, and
  the start position is drawn from the prior the mapper is given (σ = 0.5 m per axis).

Variants: ``nominal`` (the above) and ``5x`` (process noise ×5, 5 % outliers, 10 % dropouts);
its parts alone (docs/health.md §5.7): ``5x_noise`` (process noise ×5, the generator's own
outliers and dropouts) and ``5x_faults`` (nominal process noise, 5 % outliers, 10 % dropouts).

Scenarios:

* surveys: ``lawnmower`` (600 s, 30 m legs 2.3 m apart, 1 m/s) and ``multisine`` (the thesis's
  online input, docs/model.md §6, up to 22.5 m/s);
* seabed relief: ``mild`` (θₙ ∈ [0.2, 0.8] m), ``medium`` ([0.5, 2]) and ``thesis`` ([2, 8]) on
  the thesis frequencies, mean depth 40 m (60 m and 180 m for the larger reliefs so every range
  stays positive), prior box θ₀ ± 5 m and θₙ ∈ relief;
* methods: ``thesis`` (Algorithm 6 with the node's 4σ gate), ``joint_gate`` (docs/model.md §8 with
  the 4σ gate), ``joint`` (docs/model.md §8 with 2σ innovation saturation and relocalization: the
  node's default), ``joint_norecovery`` (the same without relocalization), ``joint_sat3`` (3σ),
  ``rbpf`` (Rao-Blackwellized particle filter, 200 particles; ``rbpf500`` with 500,
  ``rbpf2000`` with 2000);
  references that are given the true map (docs/health.md §5.7): θ's prior mean is the true θ
  with covariance :data:`KNOWN_MAP_VARIANCE` · I, i.e. terrain-aided navigation against the
  true seabed: ``known_map`` (the settings of ``joint_margin``), ``known_map_norecovery`` (of
  ``joint_norecovery``), ``rbpf_known_map`` (of ``rbpf``) and ``rbpf2000_known_map`` (2000
  particles); ``known_map_r4`` and ``joint_margin_r4`` tell the filter four times the sonar
  variance (room for the linearization error of a curved seabed, docs/health.md §5.7);
  the Gaussian sum of joint filters (docs/bank.md, docs/health.md §5.10): ``joint_bank``
  (``joint_margin``'s settings with 45 components), ``joint_bank_norecovery`` (without
  relocalization), ``joint_bank_nomap`` (without it and splitting also where the map is not
  known), ``known_map_bank`` (given the true map); ``joint_bank_frozen`` and
  ``joint_margin_frozen`` weigh the relocalization's hypotheses by the rewound map
  (``recovery_frozen_map``, docs/health.md §5.11); ``joint_margin_consistency`` and
  ``joint_bank_consistency`` turn on the consistency CUSUM's ERROR (docs/health.md §5.12).

Measured per run (docs/model.md §7): final ``‖θ − θ̂‖²`` (the thesis's measure); the **raw**
final position error (mean over the last 10 % of updates, not folded: a lattice slip is a
failure) and the same folded modulo the seabed's period lattice; position RMSE over all
updates (folded); the fraction of updates whose folded error lies inside the filter's 3σ
ellipse (χ²₂ ≤ 11.83); the dead-reckoning RMSE; the health levels the pipeline reported after
every update (first WARN and ERROR, the time spent in each) and the relocalizations; filter µs
per update (from ``MapperStats.filter_seconds``) and pipeline µs per update. A run is **lost**
when its raw final error exceeds :data:`DIVERGED_M` metres; ``diverged`` keeps the folded
criterion of earlier results.

Results are appended per run to ``bench/results/surveys.jsonl``; reruns skip what is there.

Usage::

    python bench/surveys.py run --seeds 20 --nice 19
    python bench/surveys.py run --generators A B --surveys lawnmower --reliefs mild medium \
        --methods joint --seeds 100 --workers 1
    python bench/surveys.py run --variants 5x --surveys lawnmower --methods joint --seeds 100
    python bench/surveys.py summary            # Markdown table + docs/figures/robustness.png
    python bench/surveys.py health             # detection and false-alarm rates of the flags
    python bench/surveys.py compare --methods known_map --other OTHER.jsonl \
        --other-methods joint_margin            # two methods on the same surveys, by seed
    python bench/surveys.py trace --methods known_map joint_margin --seed 9   # where they depart
    python bench/surveys.py departures --methods known_map   # where each lost run went off
    python bench/surveys.py timing --seeds 3   # µs per update, one process (idle machine)
"""

from __future__ import annotations

import os

for _var in ('OMP_NUM_THREADS', 'OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS'):
    os.environ.setdefault(_var, '1')

import argparse
import json
import math
import sys
import time
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from tqdm import tqdm

from wiener_mapping.metrics import CHI2_2_3SIGMA, theta_error, track_errors
from wiener_mapping.stream.health import CHI2_2_95, ERROR, WARN
from wiener_mapping.stream.mapper import NS_PER_S, EstimateUpdate, MapperConfig, OnlineMapper
from wiener_mapping.tools.executor import run_tasks
from wiener_mapping_sim.trajectories import (LawnmowerVelocity, MultisineVelocity, Seabed,
                                             SurveyLog, SurveySimulator, VelocityProfile)

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / 'bench' / 'results' / 'surveys.jsonl'
FIGURE = ROOT / 'docs' / 'figures' / 'robustness.png'
TIMING = ROOT / 'bench' / 'results' / 'surveys_timing.jsonl'

GENERATORS = ('A', 'B')
VARIANTS = ('nominal', '5x', '5x_noise', '5x_faults')
SURVEYS = ('lawnmower', 'multisine')
RELIEFS = {'mild': (0.2, 0.8), 'medium': (0.5, 2.0), 'thesis': (2.0, 8.0)}
MEAN_DEPTH = {'mild': 40.0, 'medium': 60.0, 'thesis': 180.0}
METHODS: dict[str, dict[str, Any]] = {
    'thesis': {'filter': 'thesis', 'recovery': False},
    'joint': {'filter': 'joint', 'innovation_saturation': 2.0},
    # relocalization variants of docs/health.md §5.4
    'joint_margin': {'filter': 'joint', 'innovation_saturation': 2.0,
                     'recovery_cell_margin': 10.0},
    # the consistency CUSUM's settings spelt out (docs/health.md §5.12)
    'joint_margin_consistency': {'filter': 'joint', 'innovation_saturation': 2.0,
                                 'recovery_cell_margin': 10.0,
                                 'health_consistency_alpha': 0.01,
                                 'health_consistency_warmup': 0,
                                 'health_consistency_drift_pairs': 250},
    # the drift test at 1 % over 10⁵ pairs instead of 10⁻⁴ per pair (docs/health.md §5.9)
    'joint_margin_horizon': {'filter': 'joint', 'innovation_saturation': 2.0,
                             'recovery_cell_margin': 10.0, 'health_drift_alpha': 0.01,
                             'health_drift_horizon': 100000},
    'joint_rewind500': {'filter': 'joint', 'innovation_saturation': 2.0, 'recovery_rewind': 500},
    'joint_norecovery': {'filter': 'joint', 'innovation_saturation': 2.0, 'recovery': False},
    'joint_sat3': {'filter': 'joint', 'innovation_saturation': 3.0, 'recovery': False},
    'joint_gate': {'filter': 'joint', 'innovation_saturation': 0.0, 'recovery': False},
    # the saturation sweep of docs/robustness.md
    'joint_sat1': {'filter': 'joint', 'innovation_saturation': 1.0, 'recovery': False},
    'joint_sat1.5': {'filter': 'joint', 'innovation_saturation': 1.5, 'recovery': False},
    'joint_sat2.5': {'filter': 'joint', 'innovation_saturation': 2.5, 'recovery': False},
    'joint_sat4': {'filter': 'joint', 'innovation_saturation': 4.0, 'recovery': False},
    'rbpf': {'filter': 'rbpf', 'rbpf_particles': 200},
    'rbpf500': {'filter': 'rbpf', 'rbpf_particles': 500},
    'rbpf2000': {'filter': 'rbpf', 'rbpf_particles': 2000},
    # references given the true map (docs/health.md §5.7)
    'known_map': {'filter': 'joint', 'innovation_saturation': 2.0,
                  'recovery_cell_margin': 10.0, 'map_prior': 'truth'},
    'known_map_norecovery': {'filter': 'joint', 'innovation_saturation': 2.0,
                             'recovery': False, 'map_prior': 'truth'},
    'rbpf_known_map': {'filter': 'rbpf', 'rbpf_particles': 200, 'map_prior': 'truth'},
    'rbpf2000_known_map': {'filter': 'rbpf', 'rbpf_particles': 2000, 'map_prior': 'truth'},
    # the sonar variance told the filter ×4 (0.04 m²): room for the seabed's curvature (§5.7)
    'known_map_r4': {'filter': 'joint', 'innovation_saturation': 2.0,
                     'recovery_cell_margin': 10.0, 'map_prior': 'truth',
                     'measurement_variance': 0.04},
    'joint_margin_r4': {'filter': 'joint', 'innovation_saturation': 2.0,
                        'recovery_cell_margin': 10.0, 'measurement_variance': 0.04},
    # a permanent Gaussian sum of joint filters (docs/bank.md, docs/health.md §5.10)
    'joint_bank': {'filter': 'joint', 'innovation_saturation': 2.0, 'bank_components': 45},
    'joint_bank_mode': {'filter': 'joint', 'innovation_saturation': 2.0, 'bank_components': 45,
                        'bank_publish': 'mode'},
    'joint_bank_norecovery': {'filter': 'joint', 'innovation_saturation': 2.0,
                              'bank_components': 45, 'recovery': False},
    'joint_bank_nomap': {'filter': 'joint', 'innovation_saturation': 2.0, 'bank_components': 45,
                         'bank_map_ratio': 1e12, 'recovery': False},
    'known_map_bank': {'filter': 'joint', 'innovation_saturation': 2.0, 'bank_components': 45,
                       'map_prior': 'truth'},
    # joint_bank with the consistency CUSUM of joint_margin_consistency (docs/health.md §5.12)
    'joint_bank_consistency': {'filter': 'joint', 'innovation_saturation': 2.0,
                               'bank_components': 45, 'health_consistency_alpha': 0.01,
                               'health_consistency_warmup': 0,
                               'health_consistency_drift_pairs': 250},
    # joint_margin with the companion position cloud (docs/health.md §5.14)
    'joint_margin_cloud': {'filter': 'joint', 'innovation_saturation': 2.0,
                           'recovery_cell_margin': 10.0, 'companion_particles': 1000},
    'joint_margin_cloud2000': {'filter': 'joint', 'innovation_saturation': 2.0,
                               'recovery_cell_margin': 10.0, 'companion_particles': 2000},
    # the same cloud against the true map (θ prior at the truth, as known_map)
    'known_map_cloud': {'filter': 'joint', 'innovation_saturation': 2.0,
                        'recovery_cell_margin': 10.0, 'companion_particles': 1000,
                        'map_prior': 'truth'},
    # the relocalization's hypotheses weighed by the rewound map (docs/health.md §5.11)
    'joint_bank_frozen': {'filter': 'joint', 'innovation_saturation': 2.0,
                          'bank_components': 45, 'recovery_frozen_map': True},
    'joint_margin_frozen': {'filter': 'joint', 'innovation_saturation': 2.0,
                            'recovery_cell_margin': 10.0, 'recovery_frozen_map': True},
}
#: Settings of :data:`METHODS` that the bench reads itself (not :class:`MapperConfig` fields).
BENCH_SETTINGS = ('map_prior',)
#: Prior variance of each θ coefficient of the known-map references (m²): the true map, as
#: good as known (its standard deviation 1e-4 m is far below the sonar's 0.1 m).
KNOWN_MAP_VARIANCE = 1e-8
DEFAULT_METHODS = ('thesis', 'joint_gate', 'joint', 'rbpf')

#: Survey settings (the simulators' and the mapper's).
DURATION_S = 600.0
VELOCITY_DT = 0.1
SONAR_HZ = 5.0
SONAR_VARIANCE = 0.01            # σv², m²
PROCESS_NOISE = 0.01             # q, m²/s (dead reckoning drifts ≈ 2.4 m per axis in 600 s)
JITTER_S = 0.02
DROPOUT = 0.05
OUTLIER = 0.02
OUTLIER_M = 5.0
START_NS = NS_PER_S              # stamps must be positive
DIVERGED_M = 1.5

#: Generator B's settings (module docstring).
B_VELOCITY_STAMP_S = 0.002
B_SONAR_STAMP_S = 0.010
B_CLOCK_PPM = 200.0
B_DROPOUT = 0.02
B_OUTLIER = 0.01
B_OUTLIER_M = (2.0, 5.0)
B_START_STD = 0.5

#: The ``5x`` variant: process noise ×5, these outlier and dropout probabilities.
X5_NOISE = 5.0
X5_OUTLIER = 0.05
X5_DROPOUT = 0.10


def velocity_profile(survey: str) -> VelocityProfile:
    """The velocity of a ``survey`` kind (module docstring)."""
    if survey == 'lawnmower':
        return LawnmowerVelocity(leg_length=30.0, leg_spacing=2.3, n_legs=10, speed=1.0)
    if survey == 'multisine':
        return MultisineVelocity()
    msg = f'unknown survey {survey!r}'
    raise ValueError(msg)


@dataclass(frozen=True)
class Survey:
    """One generated survey: the messages, the truth and what the mapper is told.

    Attributes:
        velocity_ns: ``(n,)`` velocity stamps (ns), increasing.
        velocities: ``(n, 2)`` measured velocities (m/s).
        ping_ns: ``(m,)`` sonar stamps (ns), increasing.
        depths: ``(m,)`` measured depths (m).
        truth: ``(m, 2)`` true positions at the pings (m).
        seabed: the true seabed (θ, basis, prior box).
        process_noise: ``q`` the mapper is given (m²/s).
        initial_position: ``(2,)`` prior mean of the first position (m).
        initial_variance: its variance per axis (m²).
        outliers: number of outlier depths generated.
    """

    velocity_ns: np.ndarray
    velocities: np.ndarray
    ping_ns: np.ndarray
    depths: np.ndarray
    truth: np.ndarray
    seabed: Seabed
    process_noise: float
    initial_position: np.ndarray
    initial_variance: float
    outliers: int


def _noise(variant: str) -> tuple[float, float, float]:
    """(process-noise factor, outlier probability or None, dropout probability or None)."""
    if variant == 'nominal':
        return 1.0, math.nan, math.nan
    if variant == '5x':
        return X5_NOISE, X5_OUTLIER, X5_DROPOUT
    if variant == '5x_noise':          # the parts of 5x alone (docs/health.md §5.7)
        return X5_NOISE, math.nan, math.nan
    if variant == '5x_faults':
        return 1.0, X5_OUTLIER, X5_DROPOUT
    msg = f'unknown variant {variant!r}'
    raise ValueError(msg)


def generate_a(survey: str, relief: str, seed: int, variant: str = 'nominal') -> Survey:
    """Generator A: the simulator node's :class:`SurveySimulator` (module docstring)."""
    factor, outlier, dropout = _noise(variant)
    q = PROCESS_NOISE * factor
    seabed, log = simulate(survey, relief, seed, process_noise_density=q,
                           dropout_probability=DROPOUT if math.isnan(dropout) else dropout,
                           outlier_probability=OUTLIER if math.isnan(outlier) else outlier)
    return Survey(START_NS + np.round(log.times * NS_PER_S).astype(np.int64), log.velocities,
                  START_NS + np.round(log.sonar_times * NS_PER_S).astype(np.int64),
                  log.sonar_depths, log.sonar_positions, seabed, q, np.zeros(2), 0.01,
                  int(log.sonar_outliers.sum()))


def generate_b(survey: str, relief: str, seed: int, variant: str = 'nominal') -> Survey:
    """Generator B: noise on the measured velocity, unrelated clocks, stamp errors, a start
    position drawn from the prior (module docstring)."""
    factor, outlier, dropout = _noise(variant)
    q = PROCESS_NOISE * factor
    p_out = B_OUTLIER if math.isnan(outlier) else outlier
    p_drop = B_DROPOUT if math.isnan(dropout) else dropout
    # independent streams of one seed; B's seabed is drawn from its own stream as well
    rng = np.random.default_rng([seed, 0xB0B])
    lo, hi = RELIEFS[relief]
    base = Seabed.survey(seed=0, mean_depth=MEAN_DEPTH[relief], relief=RELIEFS[relief])
    theta = np.array(base.theta)
    theta[1:] = rng.uniform(lo, hi, size=theta.size - 1)
    seabed = Seabed(base.basis, theta, 'survey', base.prior)
    profile = velocity_profile(survey)
    start = rng.normal(0.0, B_START_STD, size=2)
    # two clocks, each with its own phase and rate error
    ppm_v, ppm_s = rng.uniform(-B_CLOCK_PPM, B_CLOCK_PPM, size=2) * 1e-6
    phase_v, phase_s = rng.uniform(0.0, VELOCITY_DT), rng.uniform(0.0, 1.0 / SONAR_HZ)
    tv = phase_v + np.arange(int(DURATION_S / VELOCITY_DT) + 1) * VELOCITY_DT * (1.0 + ppm_v)
    ts = phase_s + np.arange(int(DURATION_S * SONAR_HZ)) / SONAR_HZ * (1.0 + ppm_s)
    ts = ts[ts < tv[-1]]
    v_true = np.asarray(profile(tv), dtype=float).reshape(-1, 2)
    v_meas = v_true + rng.normal(0.0, math.sqrt(q / VELOCITY_DT), size=v_true.shape)
    truth = start + np.asarray(profile.position(ts), dtype=float).reshape(-1, 2) \
        - np.asarray(profile.position(np.zeros(1)), dtype=float).reshape(2)
    depth = seabed.depth(truth) + rng.normal(0.0, math.sqrt(SONAR_VARIANCE), size=ts.size)
    is_out = rng.uniform(size=ts.size) < p_out
    mags = rng.uniform(*B_OUTLIER_M, size=ts.size) * rng.choice([-1.0, 1.0], size=ts.size)
    depth = np.where(is_out, depth + mags, depth)
    keep = rng.uniform(size=ts.size) >= p_drop
    stamp_v = tv + rng.uniform(-B_VELOCITY_STAMP_S, B_VELOCITY_STAMP_S, size=tv.size)
    stamp_s = ts + rng.uniform(-B_SONAR_STAMP_S, B_SONAR_STAMP_S, size=ts.size)
    # the stamp errors must keep each stream in order (they are far below its period)
    vel_ns = START_NS + np.round(stamp_v * NS_PER_S).astype(np.int64)
    ping_ns = START_NS + np.round(stamp_s[keep] * NS_PER_S).astype(np.int64)
    # the mapper is told the prior the start was drawn from (correct noise parameters)
    return Survey(vel_ns, v_meas, ping_ns, depth[keep], truth[keep], seabed, q, np.zeros(2),
                  B_START_STD ** 2, int((is_out & keep).sum()))


def simulate(survey: str, relief: str, seed: int, *, duration_s: float = DURATION_S,
             **overrides: Any) -> tuple[Seabed, SurveyLog]:
    """The seabed and the simulated log of one generator-A run with the nominal settings
    above (``overrides`` replace :class:`SurveySimulator` arguments, e.g.
    ``outlier_probability``); bench/refine.py builds on it."""
    seabed = Seabed.survey(seed=seed, mean_depth=MEAN_DEPTH[relief], relief=RELIEFS[relief])
    options: dict[str, Any] = {
        'dt': VELOCITY_DT, 'process_noise_density': PROCESS_NOISE, 'sonar_rate_hz': SONAR_HZ,
        'sonar_variance': SONAR_VARIANCE, 'sonar_jitter': JITTER_S,
        'dropout_probability': DROPOUT, 'outlier_probability': OUTLIER,
        'outlier_magnitude': OUTLIER_M, 'seed': seed, **overrides}
    sim = SurveySimulator(velocity_profile(survey), seabed, **options)
    return seabed, sim.run(round(duration_s / VELOCITY_DT) + 1)


def mapper_config(seabed: Seabed, method: str, **extra: Any) -> MapperConfig:
    """The pipeline's configuration for ``seabed`` (its prior box) and ``method``; ``extra``
    replaces any setting (e.g. ``process_noise``, ``initial_position``)."""
    prior = seabed.prior
    assert prior is not None
    options: dict[str, Any] = {
        'prior_lower': tuple(prior.lower), 'prior_upper': tuple(prior.upper),
        'measurement_variance': SONAR_VARIANCE, 'process_noise': PROCESS_NOISE,
        'velocity_min_period': 0.9 * VELOCITY_DT,
        'depth_min_period': 0.9 * (1.0 / SONAR_HZ - 2.0 * JITTER_S),
        **METHODS[method], **extra}
    return MapperConfig(**{k: v for k, v in options.items() if k not in BENCH_SETTINGS})


def feed(mapper: OnlineMapper, log: SurveyLog) -> tuple[list[EstimateUpdate], np.ndarray, float]:
    """Feed a log to the pipeline message by message: ``(updates, ping stamps (ns), seconds)``."""
    ping_ns = START_NS + np.round(log.sonar_times * NS_PER_S).astype(np.int64)
    tick_ns = START_NS + np.round(log.times * NS_PER_S).astype(np.int64)
    updates: list[EstimateUpdate] = []
    j, n_ping = 0, len(ping_ns)
    t0 = time.perf_counter()
    for k, stamp in enumerate(tick_ns.tolist()):
        # a ping at or before this tick arrives before the tick's velocity sample
        while j < n_ping and ping_ns[j] <= stamp:
            updates += mapper.add_depth(int(ping_ns[j]), float(log.sonar_depths[j]), 0.0,
                                        0.1, 1000.0)
            j += 1
        vx, vy = log.velocities[k]
        updates += mapper.add_velocity(stamp, float(vx), float(vy))
    return updates, ping_ns, time.perf_counter() - t0


GENERATE = {'A': generate_a, 'B': generate_b}


def offer(mapper: OnlineMapper, data: Survey, take: Any) -> None:
    """Offer a survey's messages to the pipeline in the bench's order (a ping at or before a
    velocity tick first), passing each call's updates to ``take``: the one feed of
    :func:`run_one` and of the trace scripts."""
    j = 0
    for k, stamp in enumerate(data.velocity_ns.tolist()):
        while j < len(data.ping_ns) and data.ping_ns[j] <= stamp:
            take(mapper.add_depth(int(data.ping_ns[j]), float(data.depths[j]), 0.0, 0.1,
                                  1000.0))
            j += 1
        vx, vy = data.velocities[k]
        take(mapper.add_velocity(stamp, float(vx), float(vy)))


def add_run_arguments(parser: argparse.ArgumentParser, method: str) -> None:
    """The options that name one run (generator, relief, seed, variant, method; the
    lawnmower survey), for the scripts that trace one (bench/bank_trace.py,
    bench/health_trace.py, bench/cloud_trace.py)."""
    parser.add_argument('--generator', choices=GENERATORS, default='A')
    parser.add_argument('--relief', choices=tuple(RELIEFS), default='mild')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--variant', choices=VARIANTS, default='5x')
    parser.add_argument('--method', choices=tuple(METHODS), default=method)


def run_one(survey: str, relief: str, seed: int, method: str, generator: str = 'A',
            variant: str = 'nominal', overrides: dict[str, Any] | None = None,
            trace: dict[str, np.ndarray] | None = None) -> dict[str, Any]:
    """Generate one survey, run ``method`` through the pipeline and measure it; ``trace``, if
    given, receives the per-update series (:func:`_fill_trace`)."""
    data = GENERATE[generator](survey, relief, seed, variant)
    seabed = data.seabed
    settings = {**METHODS[method], **(overrides or {})}
    cfg = mapper_config(seabed, method, process_noise=data.process_noise,
                        initial_position=tuple(data.initial_position),
                        initial_covariance=(data.initial_variance,), **(overrides or {}))
    map_prior = None
    if settings.get('map_prior') == 'truth':     # the known-map references
        theta = np.asarray(seabed.theta, dtype=float)
        map_prior = (theta, np.full(theta.size, KNOWN_MAP_VARIANCE))
    mapper = OnlineMapper(cfg, map_prior=map_prior)
    truth = dict(zip(data.ping_ns.tolist(), data.truth))
    updates = []
    levels = []
    # ERROR by the round-disk bound rule of the accuracy (r95 > accuracy) instead of the exact
    # exceedance, the other reasons unchanged: the same run judged by both (docs/health.md §2)
    bound_error: list[bool] = []
    # ERROR without the consistency CUSUM (docs/health.md §1), the other reasons unchanged:
    # the level changes no state, so the same run judged with and without it (§5.12)
    plain_error: list[bool] = []
    exceedance: list[float] = []
    accuracy = cfg.health_accuracy
    error_codes: set[str] = set()
    warn_codes: set[str] = set()

    jumps: list[float] = []

    def assess(count: int) -> None:
        h = mapper.health()
        levels.extend([h.level] * count)
        other = any(c != 'accuracy' for c in h.codes[:h.errors])
        bound_error.extend([other or (accuracy > 0 and h.position_radius > accuracy)] * count)
        plain_error.extend([any(c != 'consistency' for c in h.codes[:h.errors])] * count)
        exceedance.extend([h.position_exceedance] * count)
        if h.relocalizations and not math.isnan(h.last_jump) and (
                not jumps or h.last_jump != jumps[-1]):
            jumps.append(h.last_jump)     # the published move of each relocalization (m)
        error_codes.update(h.codes[:h.errors])
        warn_codes.update(h.codes[h.errors:])

    in_take = 0.0

    def take(new: list) -> None:
        nonlocal in_take
        t0 = time.perf_counter()
        updates.extend(new)
        if new:
            assess(len(new))
        in_take += time.perf_counter() - t0

    cpu = time.process_time()
    t0 = time.perf_counter()
    offer(mapper, data, take)
    # the pipeline's time: the feed less the bookkeeping of each call's updates
    wall = time.perf_counter() - t0 - in_take
    cpu = time.process_time() - cpu
    stats = mapper.stats()
    true = np.array([truth[u.stamp_ns] for u in updates])
    est = np.array([u.position for u in updates])
    cov = np.array([u.position_cov for u in updates])
    stamps = np.array([u.stamp_ns for u in updates])
    # the truth is known at every update's stamp, so no estimate falls outside it
    errors = track_errors(stamps, est, stamps, true, model=seabed.basis, covariances=cov)
    raw, err, nees = errors.error, errors.wrapped, errors.nees
    dist = np.hypot(err[:, 0], err[:, 1])
    raw_dist = np.hypot(raw[:, 0], raw[:, 1])
    tail = max(1, len(dist) // 10)
    dead = np.cumsum([u.displacement for u in updates], axis=0) + data.initial_position - true
    th = updates[-1].theta
    if trace is not None:
        _fill_trace(trace, updates, t_rel=(stamps - START_NS) / NS_PER_S, raw=raw, dead=dead,
                    seabed=seabed, truth=true, levels=levels,
                    process_noise=data.process_noise)
    final = float(dist[-tail:].mean())
    final_raw = float(raw_dist[-tail:].mean())
    lv = np.array(levels)
    t_rel = (stamps - START_NS) / NS_PER_S

    def first(level: int) -> float | None:
        idx = np.flatnonzero(lv >= level)
        return float(t_rel[idx[0]]) if idx.size else None

    bound = np.flatnonzero(bound_error)
    # the final stretch off the track (raw error > DIVERGED_M up to the last update; for a
    # run back within it at the last update, the tail the lost criterion averages over): is
    # it flagged ERROR there, not only at some earlier time of the run?
    on = np.flatnonzero(~(raw_dist > DIVERGED_M))
    off_from = (on[-1] + 1) if on.size else 0
    ends_off = off_from < len(raw_dist)
    if not ends_off and final_raw > DIVERGED_M:
        off_from, ends_off = len(raw_dist) - tail, True
    bound_lv = np.array(bound_error, dtype=bool)
    plain = np.flatnonzero(plain_error)
    plain_lv = np.array(plain_error, dtype=bool)

    return {
        'generator': generator, 'variant': variant,
        'survey': survey, 'relief': relief, 'seed': seed, 'method': method,
        'settings': settings,
        'theta_error': float(theta_error(seabed.theta, th)),
        'position_rmse': float(np.sqrt(np.mean(dist ** 2))),
        'final_position_error': final,
        'final_raw_error': final_raw,
        'max_raw_error': float(raw_dist.max()),
        'diverged': bool(not math.isfinite(final) or final > DIVERGED_M),
        'lost': bool(not math.isfinite(final_raw) or final_raw > DIVERGED_M),
        'within_3sigma': float(np.mean(nees <= CHI2_2_3SIGMA)),
        'dead_reckoning_rmse': float(np.sqrt(np.mean(np.sum(dead ** 2, axis=1)))),
        'first_warn_s': first(WARN), 'first_error_s': first(ERROR),
        'first_error_bound_s': float(t_rel[bound[0]]) if bound.size else None,
        'position_exceedance_max': float(np.nanmax(exceedance)) if exceedance else math.nan,
        'first_off_s': float(t_rel[np.argmax(raw_dist > DIVERGED_M)])
        if np.any(raw_dist > DIVERGED_M) else None,
        'final_off_s': float(t_rel[off_from]) if ends_off else None,
        'error_while_final_off': bool(ends_off and np.any(lv[off_from:] == ERROR)),
        'error_while_final_off_bound': bool(ends_off and np.any(bound_lv[off_from:])),
        'first_error_plain_s': float(t_rel[plain[0]]) if plain.size else None,
        'error_while_final_off_plain': bool(ends_off and np.any(plain_lv[off_from:])),
        'final_error_plain': bool(plain_lv[-1]),
        'warn_share': float(np.mean(lv == WARN)), 'error_share': float(np.mean(lv == ERROR)),
        'final_level': int(lv[-1]),
        'error_codes': sorted(error_codes), 'warn_codes': sorted(warn_codes),
        'relocalizations': stats.relocalizations,
        'recentres': stats.recentres,
        # the filter's 95 % position radius sqrt(chi2_2(0.95) lambda_max(P)) (docs/health.md §2)
        'position_radius_95_max': float(np.sqrt(CHI2_2_95 * np.linalg.eigvalsh(cov)[:, -1].max())),
        'position_radius_95_final': float(np.sqrt(CHI2_2_95 * np.linalg.eigvalsh(cov[-1])[-1])),
        'jumps': [j if math.isfinite(j) else None for j in jumps],
        'updates': stats.updates, 'accepted': stats.accepted, 'outliers': stats.outliers,
        'numerical': stats.numerical, 'true_outliers': data.outliers,
        'sync_drops_depth': int(sum(stats.sync_drops['depth'].values())),
        'filter_us': 1e6 * stats.filter_seconds / max(stats.updates, 1),
        'pipeline_us': 1e6 * wall / max(stats.updates, 1),
        # CPU seconds of the whole feed (pipeline and health assessments; one process)
        'cpu_s': cpu,
        # hypotheses of a relocalization, or components of the Gaussian-sum filter
        'components_mean': float(np.mean([u.hypotheses for u in updates])),
        'components_max': int(max(u.hypotheses for u in updates)),
    }


def _fill_trace(trace: dict[str, np.ndarray], updates: list[EstimateUpdate], *,
                t_rel: np.ndarray, raw: np.ndarray, dead: np.ndarray, seabed: Seabed,
                truth: np.ndarray, levels: list[int], process_noise: float) -> None:
    """Per-update series of a run, one row per update: ``t`` (s since the first stamp),
    ``error`` (raw position error, m, ``(n, 2)``), ``std`` (√λmax of the position covariance,
    m), ``gated`` (the depth was not applied), ``nis`` (normalized innovation), ``hypotheses``
    (of the bank, 1 outside a relocalization), ``theta_error`` (‖θ − θ̂‖², m²),
    ``dead_reckoning`` (its raw error, m, ``(n, 2)``), ``slope`` (|∇h| of the true seabed at
    the true position), ``curvature_var`` (the variance the true seabed's curvature adds to
    the depth predicted from the estimate, m², below) and ``level`` (health after the update).

    ``curvature_var`` is ``½ tr((H P⁻)²)``, the variance of the second-order term ``½ δᵀHδ``
    of the depth for a position error ``δ ~ N(0, P⁻)``: ``H = −2 Σₙ θₙ cos(fₙ·x̂) fₙfₙᵀ`` is the
    Hessian of the true seabed at the estimate and ``P⁻`` the predicted position covariance
    (the previous update's plus ``q Δt I``). A first-order (extended Kalman) update ignores
    it; where it is not small against the sonar variance the linearization misleads the filter
    (docs/health.md §5.7)."""
    basis = seabed.basis
    theta = np.asarray(seabed.theta, dtype=float)
    cov = np.array([u.position_cov for u in updates])
    est = np.array([u.position for u in updates])
    f = np.asarray(basis.frequencies, dtype=float)[1:]                     # (N, 2)
    weights = -2.0 * theta[1:] * np.cos(est @ f.T)                         # (n, N)
    hess = np.einsum('kn,ni,nj->kij', weights, f, f)                       # (n, 2, 2)
    q_dt = np.array([u.dt for u in updates]) * process_noise
    pred = np.concatenate((cov[:1], cov[:-1])) + q_dt[:, None, None] * np.eye(2)
    hp = hess @ pred
    trace.update(
        curvature_var=0.5 * np.einsum('kij,kji->k', hp, hp),
        t=t_rel, error=raw, dead_reckoning=dead,
        std=np.sqrt(np.linalg.eigvalsh(np.array([u.position_cov for u in updates]))[:, -1]),
        gated=np.array([not u.accepted for u in updates]),
        nis=np.array([u.normalized_innovation for u in updates]),
        hypotheses=np.array([u.hypotheses for u in updates]),
        theta_error=np.array([theta_error(theta, u.theta) for u in updates]),
        slope=np.hypot(*np.asarray(basis.gradient(theta, truth), dtype=float).reshape(-1, 2).T),
        level=np.array(levels[:len(updates)]))


def _key(r: dict[str, Any]) -> tuple[Any, ...]:
    return (r.get('generator', 'A'), r.get('variant', 'nominal'), r['survey'], r['relief'],
            int(r['seed']), r['method'], json.dumps(r['settings'], sort_keys=True))


def load(path: Path = RESULTS) -> list[dict[str, Any]]:
    """All run records in ``path`` (a missing file is empty; a torn last line is skipped)."""
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            continue
    return out


def _run_task(task: tuple[str, str, int, str, str, str]) -> dict[str, Any]:
    return run_one(*task)


def cmd_run(a: argparse.Namespace) -> int:
    done = {_key(r) for r in load(a.results)}
    tasks = [(s, rel, seed, m, g, v) for g in a.generators for v in a.variants
             for s in a.surveys for rel in a.reliefs
             for m in a.methods for seed in range(a.first_seed, a.seeds)
             if (g, v, s, rel, seed, m, json.dumps(METHODS[m], sort_keys=True)) not in done]
    if a.relocalized_in is not None:
        # a change to the relocalization alone leaves every run without one bit-identical:
        # rerun only the runs that relocalized in an earlier results file (any method)
        moved = {(r['generator'], r['variant'], r['survey'], r['relief'], r['seed'])
                 for r in load(a.relocalized_in) if r['relocalizations'] > 0}
        tasks = [t for t in tasks if (t[4], t[5], t[0], t[1], t[2]) in moved]
    print(f'{len(tasks)} runs to do ({len(done)} already in {a.results})', file=sys.stderr)
    a.results.parent.mkdir(parents=True, exist_ok=True)
    failures = 0
    with open(a.results, 'a', encoding='utf-8') as out:
        for done in tqdm(run_tasks(_run_task, tasks, workers=a.workers, scheduler=a.scheduler,
                                   nice=a.nice), total=len(tasks), disable=a.quiet):
            if done.error is not None:   # report and keep going; the run stays to do
                failures += 1
                print(f'error: {done.task}: {done.error!r}', file=sys.stderr)
                continue
            out.write(json.dumps(done.result) + '\n')
            out.flush()
    if failures:
        return 1
    return 0


def _median(values: Sequence[float]) -> float:
    return float(np.median(values)) if len(values) else math.nan


def _groups(records: list[dict[str, Any]]) -> list[tuple[tuple[str, ...], list[dict[str, Any]]]]:
    """Records by (generator, variant, survey, relief, method), in table order."""
    groups: dict[tuple[str, ...], list[dict[str, Any]]] = defaultdict(list)
    for r in records:
        groups[(r.get('generator', 'A'), r.get('variant', 'nominal'), r['survey'], r['relief'],
                r['method'])].append(r)
    order = {name: i for i, name in enumerate((*GENERATORS, *VARIANTS, *SURVEYS, *RELIEFS,
                                               *METHODS))}
    return [(k, groups[k]) for k in sorted(groups, key=lambda k: tuple(order.get(x, 99)
                                                                          for x in k))]


def _share(n: int, total: int) -> str:
    return f'{n} ({100 * n / total:.0f} %)' if total else '–'


def summary_table(records: list[dict[str, Any]]) -> str:
    """Markdown table: one row per (generator, variant, survey, relief, method), medians over
    seeds; ``lost`` counts runs whose raw final error exceeds :data:`DIVERGED_M`."""
    lines = ['| generator | variant | survey | relief | method | runs | θ error (median) | '
             'θ error Q1–Q3 | position RMSE, m (median) | final raw error, m (median) | lost '
             '(raw > 1.5 m) | diverged (folded) | within 3σ | dead reckoning RMSE, m | '
             'filter µs/update | pipeline µs/update |',
             '|' + '---|' * 16]
    for key, g in _groups(records):
        te = [r['theta_error'] for r in g]
        q1, q3 = np.percentile(te, [25, 75])
        div = sum(r['diverged'] for r in g)
        lost = [r['lost'] for r in g if 'lost' in r]
        raw = [r['final_raw_error'] for r in g if 'final_raw_error' in r]
        lines.append(
            f'| {" | ".join(key)} | {len(g)} | {_median(te):.3g} | '
            f'{q1:.3g}–{q3:.3g} | {_median([r["position_rmse"] for r in g]):.3g} | '
            f'{_median(raw):.3g} | {_share(sum(lost), len(lost))} | '
            f'{_share(div, len(g))} | '
            f'{100 * _median([r["within_3sigma"] for r in g]):.0f} % | '
            f'{_median([r["dead_reckoning_rmse"] for r in g]):.2f} | '
            f'{_median([r["filter_us"] for r in g]):.0f} | '
            f'{_median([r["pipeline_us"] for r in g]):.0f} |')
    return '\n'.join(lines)


def health_table(records: list[dict[str, Any]]) -> str:
    """Markdown table of the health flags: detection (lost runs flagged ERROR before they
    end) and false alarms, per scenario.

    A good run (raw final error ≤ :data:`DIVERGED_M`) may still have been lost for a while and
    recovered (its raw error exceeded :data:`DIVERGED_M` at some update, ``max_raw_error``):
    ERROR is then a correct detection (column "recovered"). A *false* ERROR is one on a run
    whose raw error never exceeded :data:`DIVERGED_M`. A lost run's ERROR may come before it
    went off (e.g. at the start); "while off" counts the lost runs flagged ERROR during their
    final stretch beyond :data:`DIVERGED_M`, or for a run back within it at its last update
    the last tenth of the run that the lost criterion averages over (records with
    ``error_while_final_off``)."""
    lines = ['| generator | variant | survey | relief | method | runs | lost | lost flagged '
             'ERROR | lost flagged ERROR while off | recovered (off > 1.5 m for a while) flagged '
             'ERROR | never off: flagged ERROR (false) | good flagged WARN | relocalizations '
             '(runs with one) |',
             '|' + '---|' * 13]
    for key, g in _groups([r for r in records if 'lost' in r]):
        lost = [r for r in g if r['lost']]
        good = [r for r in g if not r['lost']]
        recovered = [r for r in good if r['max_raw_error'] > DIVERGED_M]
        never = [r for r in good if r['max_raw_error'] <= DIVERGED_M]
        flagged = sum(r['first_error_s'] is not None for r in lost)
        known = [r for r in lost if 'error_while_final_off' in r]
        while_off = (f'{sum(r["error_while_final_off"] for r in known)} of {len(known)}'
                     if known or not lost else '–')
        rec_err = sum(r['first_error_s'] is not None for r in recovered)
        false_err = sum(r['first_error_s'] is not None for r in never)
        false_warn = sum(r['first_warn_s'] is not None for r in good)
        reloc = sum(r['relocalizations'] > 0 for r in g)
        lines.append(f'| {" | ".join(key)} | {len(g)} | {len(lost)} | '
                     f'{flagged} of {len(lost)} | {while_off} | {rec_err} of {len(recovered)} | '
                     f'{false_err} of {len(never)} ({_pct(false_err, len(never))}) | '
                     f'{_share(false_warn, len(good))} | '
                     f'{sum(r["relocalizations"] for r in g)} ({reloc}) |')
    return '\n'.join(lines)


def _pct(n: int, total: int) -> str:
    return f'{100 * n / total:.0f} %' if total else '–'


def make_figure(records: list[dict[str, Any]], path: Path) -> None:
    """Box plots of position RMSE and θ error per method, one column per scenario."""
    import matplotlib  # noqa: PLC0415  (only the summary needs it)
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt  # noqa: PLC0415

    scen = [(s, r) for s in SURVEYS for r in RELIEFS
            if any(x['survey'] == s and x['relief'] == r for x in records)]
    methods = [m for m in METHODS if any(x['method'] == m for x in records)]
    fig, axes = plt.subplots(2, len(scen), figsize=(3.2 * len(scen), 6), squeeze=False)
    for col, (s, rel) in enumerate(scen):
        for row, (field, label) in enumerate((('position_rmse', 'position RMSE mod lattice (m)'),
                                              ('theta_error', '‖θ − θ̂‖²'))):
            ax = axes[row][col]
            here = [m for m in methods if any((x['survey'], x['relief'], x['method'])
                                              == (s, rel, m) for x in records)]
            data = [[x[field] for x in records if (x['survey'], x['relief'], x['method'])
                     == (s, rel, m)] for m in here]
            ax.boxplot(data, tick_labels=here, whis=(5, 95), showfliers=True)
            ax.tick_params(axis='x', rotation=60)
            ax.set_yscale('log')
            if row == 0:
                ax.set_title(f'{s}, {rel} relief')
                ax.axhline(0.5, color='tab:green', lw=0.8, ls='--')
            if col == 0:
                ax.set_ylabel(label)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def cmd_summary(a: argparse.Namespace) -> int:
    records = _select(a)
    if not records:
        print(f'no results in {a.results}', file=sys.stderr)
        return 1
    print(summary_table(records))
    if not a.no_figure:
        make_figure(records, a.figure)
        print(f'\nfigure: {a.figure.relative_to(ROOT) if a.figure.is_relative_to(ROOT) else a.figure}')
    return 0


def _select(a: argparse.Namespace) -> list[dict[str, Any]]:
    return [r for r in load(a.results)
            if (a.seeds is None or r['seed'] < a.seeds)
            and (not a.methods or r['method'] in a.methods)
            and (not a.surveys or r['survey'] in a.surveys)
            and (not a.reliefs or r['relief'] in a.reliefs)
            and (not a.generators or r.get('generator', 'A') in a.generators)
            and (not a.variants or r.get('variant', 'nominal') in a.variants)]


def _with_baseline(records: list[dict[str, Any]], base: list[dict[str, Any]]
                   ) -> list[dict[str, Any]]:
    """The scenarios of ``base`` with their runs from ``records`` (``run --relocalized-in``):
    one missing from ``records`` that did not relocalize in ``base`` is taken from there,
    named after the method of ``records`` (one method only); one that relocalized there and is
    missing here is an error."""
    methods = {r['method'] for r in records}
    if len(methods) != 1:
        msg = f'--baseline needs the records of one method, got {sorted(methods)}'
        raise SystemExit(msg)
    (method,) = methods
    scen = lambda r: (r.get('generator', 'A'), r.get('variant', 'nominal'), r['survey'],  # noqa: E731
                      r['relief'], r['seed'])
    mine = {scen(r): r for r in records}
    out = []
    for r in base:
        if scen(r) in mine:
            out.append(mine[scen(r)])
        elif r['relocalizations'] > 0:
            msg = f'{scen(r)} relocalized in the baseline but has no rerun in the results'
            raise SystemExit(msg)
        else:
            out.append({**r, 'method': method})
    return out


def _by_rule(records: list[dict[str, Any]], rule: str) -> list[dict[str, Any]]:
    """The records with ERROR judged by the accuracy ``rule``: ``exact`` as recorded (the
    exceedance, docs/health.md §2), ``bound`` by the round-disk bound ``r₉₅ > accuracy`` of the
    same run (``first_error_bound_s``; records from before it was recorded are left out);
    ``plain``: the exact rule without the consistency CUSUM's ERROR (``first_error_plain_s``,
    docs/health.md §5.12)."""
    if rule == 'exact':
        return records
    if rule == 'plain':
        return [{**r, 'first_error_s': r['first_error_plain_s'],
                 'error_while_final_off': r['error_while_final_off_plain']} for r in records
                if 'first_error_plain_s' in r]
    return [{**r, 'first_error_s': r['first_error_bound_s'],
             'error_while_final_off': r['error_while_final_off_bound']} for r in records
            if 'first_error_bound_s' in r and 'error_while_final_off_bound' in r]


def cmd_health(a: argparse.Namespace) -> int:
    records = _by_rule(_select(a), a.accuracy_rule)
    if records and a.baseline is not None:
        base = argparse.Namespace(**{**vars(a), 'results': a.baseline, 'methods': None})
        records = _with_baseline(records, _select(base))
    if not records:
        print(f'no results in {a.results}', file=sys.stderr)
        return 1
    print(health_table(records))
    return 0


def paired_table(records: list[dict[str, Any]], other: list[dict[str, Any]]) -> str:
    """Markdown table pairing two methods' runs of the same surveys: per scenario the runs
    both have, how many each lost (raw final error > :data:`DIVERGED_M`) and flagged ERROR,
    and which seeds only one of them lost. ``records`` and ``other`` hold one method each."""
    def one(recs: list[dict[str, Any]], name: str) -> tuple[str, dict[tuple[Any, ...], Any]]:
        methods = {r['method'] for r in recs}
        if len(methods) != 1:
            msg = f'compare: {name} needs the records of one method, got {sorted(methods)}'
            raise SystemExit(msg)
        return methods.pop(), {(r.get('generator', 'A'), r.get('variant', 'nominal'),
                                r['survey'], r['relief'], int(r['seed'])): r for r in recs}

    name_a, a = one(records, 'the results')
    name_b, b = one(other, 'the other results')
    lines = [f'| generator | variant | survey | relief | paired runs | {name_a} lost | '
             f'{name_a} lost flagged ERROR | {name_b} lost | {name_b} lost flagged ERROR | both '
             f'lost | only {name_a} lost (seeds) | only {name_b} lost (seeds) |',
             '|' + '---|' * 12]
    rows: dict[tuple[Any, ...], list[tuple[int, Any, Any]]] = defaultdict(list)
    for key in sorted(a.keys() & b.keys()):
        rows[key[:4]].append((key[4], a[key], b[key]))
    order = {name: i for i, name in enumerate((*GENERATORS, *VARIANTS, *SURVEYS, *RELIEFS))}
    for row in sorted(rows, key=lambda k: tuple(order.get(x, 99) for x in k)):
        runs = rows[row]
        lost_a = [(s, x) for s, x, _ in runs if x['lost']]
        lost_b = [(s, y) for s, _, y in runs if y['lost']]
        flag = lambda lost: sum(r['first_error_s'] is not None for _, r in lost)  # noqa: E731
        only_a = [s for s, x, y in runs if x['lost'] and not y['lost']]
        only_b = [s for s, x, y in runs if y['lost'] and not x['lost']]
        both = sum(x['lost'] and y['lost'] for _, x, y in runs)
        lines.append(f'| {" | ".join(row)} | {len(runs)} | {len(lost_a)} | {flag(lost_a)} of '
                     f'{len(lost_a)} | {len(lost_b)} | {flag(lost_b)} of {len(lost_b)} | {both} '
                     f'| {len(only_a)} ({", ".join(map(str, only_a)) or "–"}) | {len(only_b)} '
                     f'({", ".join(map(str, only_b)) or "–"}) |')
    return '\n'.join(lines)


def cmd_compare(a: argparse.Namespace) -> int:
    records = _by_rule(_select(a), a.accuracy_rule)
    other = _by_rule(_select(argparse.Namespace(**{**vars(a), 'results': a.other,
                                                   'methods': a.other_methods})),
                     a.accuracy_rule)
    if not records or not other:
        print(f'no results in {a.results if not records else a.other}', file=sys.stderr)
        return 1
    print(paired_table(records, other))
    return 0


def departure(trace: dict[str, np.ndarray], *, threshold: float = DIVERGED_M,
              window_s: float = 20.0) -> dict[str, float] | None:
    """Where a run's raw error first exceeds ``threshold`` (m): the time (s), the error and
    dead reckoning's (m), √λmax (m), ‖θ − θ̂‖², and over the ``window_s`` before it the gated
    share, the longest stretch without an applied depth (s), the median slope |∇h| (m/m) and
    the median ``curvature_var`` over the sonar variance (:func:`_fill_trace`); None if it
    never does."""
    dist = np.hypot(*trace['error'].T)
    idx = np.flatnonzero(dist > threshold)
    if not idx.size:
        return None
    i = int(idx[0])
    t = trace['t']
    start = max(t[i] - window_s, t[0])
    win = (t >= start) & (t <= t[i])
    applied = t[win & ~trace['gated']]
    edges = np.concatenate(([start], applied, [t[i]]))
    return {'t': float(t[i]), 'error': float(dist[i]),
            'dead_reckoning': float(np.hypot(*trace['dead_reckoning'][i])),
            'std': float(trace['std'][i]), 'theta_error': float(trace['theta_error'][i]),
            'gated_share': float(trace['gated'][win].mean()),
            'longest_blind_s': float(np.diff(edges).max()),
            'slope_median': float(np.median(trace['slope'][win])),
            'curvature_ratio': float(np.median(trace['curvature_var'][win])) / SONAR_VARIANCE}


def cmd_trace(a: argparse.Namespace) -> int:
    """One survey through several methods: where each first departs from the truth and
    where the first method's estimate first departs from each other's."""
    traces = {}
    for m in a.methods:
        tr: dict[str, np.ndarray] = {}
        r = run_one(a.survey, a.relief, a.seed, m, a.generator, a.variant, trace=tr)
        traces[m] = tr
        d = departure(tr, threshold=a.threshold)
        print(f'{m}: final raw error {r["final_raw_error"]:.2f} m, lost {r["lost"]}, first '
              f'ERROR {r["first_error_s"]}, relocalizations {r["relocalizations"]}')
        if d is not None:
            print('  first off > {:.1f} m at {t:.1f} s: error {error:.2f} m (dead reckoning '
                  '{dead_reckoning:.2f} m), std {std:.2f} m, theta error {theta_error:.3g}; '
                  'last {w:.0f} s: gated {gated_share:.0%}, longest without a depth '
                  '{longest_blind_s:.1f} s, median slope {slope_median:.2f}'.format(
                      a.threshold, w=20.0, **d))
    first, *rest = a.methods
    for m in rest:
        ta, tb = traces[first], traces[m]
        _, ia, ib = np.intersect1d(ta['t'], tb['t'], return_indices=True)
        gap = np.hypot(*(ta['error'][ia] - tb['error'][ib]).T)
        off = np.flatnonzero(gap > a.threshold)
        if off.size:
            k = off[0]
            print(f'{first} vs {m}: estimates first {a.threshold:.1f} m apart at '
                  f'{ta["t"][ia[k]]:.1f} s (errors {np.hypot(*ta["error"][ia[k]]):.2f} / '
                  f'{np.hypot(*tb["error"][ib[k]]):.2f} m)')
        else:
            print(f'{first} vs {m}: never {a.threshold:.1f} m apart')
    return 0


def cmd_departures(a: argparse.Namespace) -> int:
    """Rerun the lost runs of the selected records (``--all``: every run) with a trace and
    table where each first went more than ``--threshold`` off (:func:`departure`), with the
    run's median slope and curvature variance."""
    lost = [r for r in _select(a) if r.get('lost') or a.all]
    if not lost:
        print(f'no lost runs in {a.results}', file=sys.stderr)
        return 1
    print('| generator | variant | relief | method | seed | first off, s | error, m | dead '
          'reckoning error, m | √λmax, m | ‖θ − θ̂‖² | gated (last 20 s) | longest without a depth, s '
          '| median slope last 20 s / whole run | curvature variance / σv², last 20 s / whole '
          'run |')
    print('|' + '---|' * 14)
    for r in sorted(lost, key=lambda r: (r['generator'], r['variant'], r['relief'], r['method'],
                                         r['seed'])):
        tr: dict[str, np.ndarray] = {}
        run_one(r['survey'], r['relief'], r['seed'], r['method'], r['generator'],
                r['variant'], trace=tr)
        d = departure(tr, threshold=a.threshold)
        seed = r['seed'] if r['lost'] else f'{r["seed"]} (good)'
        if d is None:       # a good run (--all): the whole run's medians only
            print(f'| {r["generator"]} | {r["variant"]} | {r["relief"]} | {r["method"]} | {seed} '
                  '| never '
                  f'| | | | | | | – / {float(np.median(tr["slope"])):.2f} | – / '
                  f'{float(np.median(tr["curvature_var"])) / SONAR_VARIANCE:.2f} |', flush=True)
            continue
        print(f'| {r["generator"]} | {r["variant"]} | {r["relief"]} | {r["method"]} | {seed} | '
              f'{d["t"]:.1f} | {d["error"]:.2f} | {d["dead_reckoning"]:.2f} | {d["std"]:.2f} '
              f'| {d["theta_error"]:.2g} | {100 * d["gated_share"]:.0f} % | '
              f'{d["longest_blind_s"]:.1f} | {d["slope_median"]:.2f} / '
              f'{float(np.median(tr["slope"])):.2f} | {d["curvature_ratio"]:.2f} / '
              f'{float(np.median(tr["curvature_var"])) / SONAR_VARIANCE:.2f} |', flush=True)
    return 0


def cmd_timing(a: argparse.Namespace) -> int:
    """Cost per update, one process, runs in sequence (run it on an otherwise idle machine)."""
    rows = []
    for m in a.methods:
        runs = [run_one(a.survey, a.relief, seed, m, a.generator) for seed in range(a.seeds)]
        row = {'method': m, 'survey': a.survey, 'relief': a.relief, 'runs': a.seeds,
               'updates': int(sum(r['updates'] for r in runs)),
               'filter_us': float(np.median([r['filter_us'] for r in runs])),
               'pipeline_us': float(np.median([r['pipeline_us'] for r in runs])),
               'load_average': os.getloadavg()[0], 'cpus': os.cpu_count()}
        rows.append(row)
        print(f"{m:10s} filter {row['filter_us']:7.1f} µs/update, pipeline "
              f"{row['pipeline_us']:7.1f} µs/update (median of {a.seeds} runs, load "
              f"{row['load_average']:.2f})", flush=True)
    if a.output:
        a.output.parent.mkdir(parents=True, exist_ok=True)
        with open(a.output, 'a', encoding='utf-8') as out:
            for row in rows:
                out.write(json.dumps(row) + '\n')
    return 0


def _copy_filters(source: argparse.ArgumentParser, target: argparse.ArgumentParser) -> None:
    """Give ``target`` the record filters of ``source`` (the summary's: results file, seeds,
    methods, surveys, reliefs, generators, variants)."""
    for action in source._actions:
        if action.dest in ('results', 'seeds', 'methods', 'surveys', 'reliefs', 'generators',
                           'variants'):
            target._add_action(action)


def _survey_args(parser: argparse.ArgumentParser) -> None:
    """The options naming one scenario: survey, relief and generator."""
    parser.add_argument('--survey', choices=SURVEYS, default='lawnmower')
    parser.add_argument('--relief', choices=tuple(RELIEFS), default='mild')
    parser.add_argument('--generator', choices=GENERATORS, default='A')


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=__doc__.split('\n')[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    sub = p.add_subparsers(dest='command', required=True)
    r = sub.add_parser('run', help='run the survey benchmark (resumable)',
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    r.add_argument('--surveys', nargs='+', choices=SURVEYS, default=list(SURVEYS))
    r.add_argument('--reliefs', nargs='+', choices=tuple(RELIEFS), default=list(RELIEFS))
    r.add_argument('--methods', nargs='+', choices=tuple(METHODS), default=list(DEFAULT_METHODS))
    r.add_argument('--generators', nargs='+', choices=GENERATORS, default=['A'])
    r.add_argument('--variants', nargs='+', choices=VARIANTS, default=['nominal'])
    r.add_argument('--seeds', type=int, default=20, help='seeds first..n-1 per scenario')
    r.add_argument('--first-seed', type=int, default=0)
    r.add_argument('--workers', type=int, default=2)
    r.add_argument('--nice', type=int, default=0, help='niceness increment of the workers')
    r.add_argument('--scheduler', default=None, metavar='ADDRESS',
                   help='run on a dask.distributed cluster (tcp://host:8786) instead of local '
                        'worker processes')
    r.add_argument('--quiet', action='store_true', help='no progress bar')
    r.add_argument('--results', type=Path, default=RESULTS)
    r.add_argument('--relocalized-in', type=Path, default=None, metavar='RESULTS',
                   help='only the runs that relocalized in this results file')
    r.set_defaults(func=cmd_run)
    t = sub.add_parser('timing', help='cost per update of each method, runs in sequence',
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    t.add_argument('--methods', nargs='+', choices=tuple(METHODS), default=list(DEFAULT_METHODS))
    _survey_args(t)
    t.add_argument('--seeds', type=int, default=3)
    t.add_argument('--output', type=Path, default=TIMING, help='JSONL file the rows are appended to')
    t.set_defaults(func=cmd_timing)
    s = sub.add_parser('summary', help='table and figure from the results',
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    s.add_argument('--results', type=Path, default=RESULTS)
    s.add_argument('--figure', type=Path, default=FIGURE)
    s.add_argument('--no-figure', action='store_true')
    s.add_argument('--seeds', type=int, default=None, help='only seeds below this (paired subsets)')
    s.add_argument('--methods', nargs='+', default=None, help='only these methods')
    s.add_argument('--surveys', nargs='+', default=None, help='only these surveys')
    s.add_argument('--reliefs', nargs='+', default=None, help='only these reliefs')
    s.add_argument('--generators', nargs='+', default=None, help='only these generators')
    s.add_argument('--variants', nargs='+', default=None, help='only these variants')
    s.set_defaults(func=cmd_summary)
    h = sub.add_parser('health', help='detection and false-alarm rates of the health flags',
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    _copy_filters(s, h)
    h.add_argument('--baseline', type=Path, default=None, metavar='RESULTS',
                   help='complete the results (of one method, rerun with run --relocalized-in) '
                   "with this file's runs that did not relocalize, restricted to its scenarios")
    h.set_defaults(func=cmd_health)
    rule_help = ('judge ERROR by the exact exceedance of the accuracy (as run), by the round '
                 'bound r95 > accuracy of the same run (docs/health.md §2), or as run without '
                 'the consistency CUSUM (plain, §5.12)')
    h.add_argument('--accuracy-rule', choices=('exact', 'bound', 'plain'), default='exact',
                   help=rule_help)
    tr = sub.add_parser('trace', help='one survey through several methods: where each departs',
                        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    tr.add_argument('--methods', nargs='+', choices=tuple(METHODS), required=True)
    _survey_args(tr)
    tr.add_argument('--variant', choices=VARIANTS, default='5x')
    tr.add_argument('--seed', type=int, default=0)
    tr.add_argument('--threshold', type=float, default=DIVERGED_M, help='metres')
    tr.set_defaults(func=cmd_trace)
    dp = sub.add_parser('departures', help='where each lost run first went off (reruns them)',
                        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    _copy_filters(s, dp)
    dp.add_argument('--threshold', type=float, default=DIVERGED_M, help='metres')
    dp.add_argument('--all', action='store_true', help='the good runs too')
    dp.set_defaults(func=cmd_departures)
    c = sub.add_parser('compare', help='two methods on the same surveys, paired by seed',
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    _copy_filters(s, c)
    c.add_argument('--other', type=Path, required=True, metavar='RESULTS',
                   help='the results of the method to pair with')
    c.add_argument('--other-methods', nargs='+', required=True, metavar='METHOD',
                   help='its method (one)')
    c.add_argument('--accuracy-rule', choices=('exact', 'bound', 'plain'), default='exact',
                   help=rule_help)
    c.set_defaults(func=cmd_compare)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    return int(a.func(a))


if __name__ == '__main__':
    sys.exit(main())
