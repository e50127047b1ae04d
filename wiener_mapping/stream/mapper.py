"""Online estimation pipeline: stamped velocity and sonar streams in, seabed and position out.

This module is ROS-free (numpy only) so that the ROS node (:mod:`wiener_mapping.ros.estimator_node`)
and offline tools replaying a bag call exactly the same code: the same messages give the same
estimate. The node only converts messages and publishes what :class:`OnlineMapper` returns.

Data flow (docs/model.md §1, §3)::

    add_velocity(stamp, vx, vy, frame) ──┬─> velocity buffer (by stamp)
                                         └─> ApproximateTimeMatcher input 0
    add_depth(stamp, range, var, ...)   ───> ApproximateTimeMatcher input 1
    matched (velocity, depth) pair ──> displacement = ∫ v dt since the previous pair
                                   ──> filter predict + update (wiener_mapping.filters), numerical guard
                                   ──> record buffer (for refine) + path + EstimateUpdate

Conventions and policies
------------------------
* **Pairing.** Depth and velocity are matched by header stamp with
  :class:`~wiener_mapping.stream.matcher.ApproximateTimeMatcher` (``sync_slop``,
  ``sync_queue_size``, minimum periods ``velocity_min_period``/``depth_min_period`` so that a
  complete pair is released without waiting for the next message). A depth with no velocity
  within the slop is dropped by the matcher (counted under ``sync_drops``). Velocity samples
  that are not part of a pair show up as ``sync_drops.velocity.unmatched`` but are **not lost**:
  every accepted velocity sample also goes to the velocity buffer and is integrated.
* **Time of a pair** is the depth stamp (the measurement time); ``dt`` is the time since the
  previous pair's depth stamp. The first pair (and the first after a reset) initializes the
  filter: displacement 0, ``dt = 0``, the prior ``N(initial_position, initial_covariance)``
  applies to that first measurement (docs/model.md §3 "Start").
* **Integration rule** (``velocity_integration``). The displacement is the exact integral over
  ``[previous pair, this pair]`` of a velocity signal built from *all* buffered samples (m/s, in
  a frame aligned with the map frame; a body-frame twist would need a heading this pipeline
  does not take):

  - ``'zero_order_hold'`` (default): each sample holds until the next one (the first also
    before it). This is the model of docs/model.md §1 (``x_{t+1} = x_t + B u_t``) and of the simulator,
    whose truth moves by ``v(t_k)·dt`` over ``[t_k, t_{k+1})``.
  - ``'trapezoid'``: piecewise-linear interpolation between samples, held before the first and
    after the last; exact for piecewise-linear velocity, second-order accurate for a smooth one
    (a better choice for a real DVL).

  Only samples stamped at or before the pair's own velocity sample are used, so the result does
  not depend on how arrivals on the two streams interleave.
* **Velocity gap.** If the longest interval without a velocity sample that the integration spans
  exceeds ``max_velocity_gap`` seconds, the pair is still used (the vehicle moved; skipping it
  would not remove the unknown displacement), the gap is counted, and the position covariance is
  inflated by ``velocity_gap_variance · gap²`` (m², isotropic): a velocity error of standard
  deviation √velocity_gap_variance held over the gap. In the refine record the inflation is
  carried as extra step length ``velocity_gap_variance · gap² / (tr(Q)/2)``.
* **Rejections** (counted per stream and reason, see :data:`VELOCITY_REJECTIONS` and
  :data:`DEPTH_REJECTIONS`; a rejected message never touches the estimate): zero (or negative)
  stamps; wrong frame id (``velocity_frame``/``depth_frame``, ``''`` accepts any, a leading
  ``/`` is ignored); non-finite velocity; REP-117 ranges: NaN (erroneous), ``-Inf`` (too close),
  ``+Inf`` (no return), negative, below ``min_range`` or above ``max_range`` (NaN limits do
  not reject); a stamp equal to the previous one of its stream (``duplicate_stamp``); stamps at
  or before the last processed pair (``stale``; for velocity strictly before, since a sample at
  the pair time still shapes the next interval); other stamps behind the previous one of their
  stream (``backward_stamp``).
* **Measurement variance.** ``Range.variance`` is used when it is finite and > 0 (0 means
  unknown, REP/common_interfaces#181), otherwise ``measurement_variance``.
* **Outliers.** The filter's innovation gate (``innovation_gate`` standard deviations, 0
  disables) skips the measurement update; the time update still applies, the pair counts as an
  outlier, and its displacement is carried into the next record sample.
* **Time jump.** A stamp more than ``time_jump_threshold`` seconds before the last accepted
  stamp of its own stream (bag loop or seek, docs/ros.md §7) resets filter, matcher queues,
  velocity buffer, record buffer and path to the initial prior; ``resets`` counts it and
  :attr:`MapperStats.last_reset_reason` says ``"time jumped back by X s on <stream>: reset"``.
  The message that revealed the jump is then processed as the first of the new epoch.
* **Numerical guard.** After every update the estimate must be finite and both covariances
  symmetric positive definite; otherwise (not expected) the previous state is restored, only the
  time update is applied, and ``numerical`` is counted.
* **Refinement.** The last ``refine_max_samples`` accepted pairs are kept with the filter's
  predicted state at each; :meth:`OnlineMapper.begin_refine` copies them under the lock and
  returns a :class:`RefineJob` whose :meth:`RefineJob.run` runs the dual estimator (docs/model.md §4)
  without the lock, so updates continue meanwhile. The window's first sample supplies the
  priors: the filter's predicted position ``N(m⁻, P⁻)`` and its ``(θ̂, Σθ)`` there (for a window
  that starts at the first pair these are the configured priors).

Thread safety: every public method may be called from any thread; one internal lock serializes
them. The stream inputs are meant to come from one thread (the ROS executor thread).
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Final

import numpy as np

from wiener_mapping.models.fourier import PRESETS, FourierBasis, UniformPrior, check_frequencies
from wiener_mapping.batch.dual_estimator import DualResult, dual_estimate
from wiener_mapping.errors import ValidationError, WienerMappingError
from wiener_mapping.filters import FILTERS as FILTER_CLASSES
from wiener_mapping.filters import FilterPrior, Gaussian, OnlineFilter, make_filter
from wiener_mapping.record import Record
from wiener_mapping.stream.guard import healthy
from wiener_mapping.stream.matcher import ApproximateTimeMatcher
from wiener_mapping.validation import as_covariance, as_float_array

NS_PER_S: Final = 1_000_000_000

#: Stream names, in matcher input order.
STREAMS: Final[tuple[str, str]] = ('velocity', 'depth')
_VEL: Final = 0
_DEP: Final = 1

VELOCITY_REJECTIONS: Final[tuple[str, ...]] = (
    'zero_stamp', 'wrong_frame', 'non_finite', 'duplicate_stamp', 'stale', 'backward_stamp')
"""Reasons a velocity sample is rejected (checked in this order; the first that applies)."""

DEPTH_REJECTIONS: Final[tuple[str, ...]] = (
    'zero_stamp', 'wrong_frame', 'range_nan', 'range_too_close', 'range_no_return',
    'negative_range', 'below_min_range', 'above_max_range', 'duplicate_stamp', 'stale',
    'backward_stamp')
"""Reasons a depth (Range) reading is rejected (checked in this order).

``range_nan``, ``range_too_close`` (-Inf) and ``range_no_return`` (+Inf) are the REP-117 special
values; all are rejections here because none carries a usable depth.
"""

#: Default prior box for the thesis preset over a 40 m deep survey area (docs/model.md §7 example):
#: θ₀ ∈ [35, 45] m (mean depth), θ₁…θ₁₀ ∈ [0.2, 0.8] m (relief).
DEFAULT_PRIOR_LOWER: Final[tuple[float, ...]] = (35.0,) + (0.2,) * 10
DEFAULT_PRIOR_UPPER: Final[tuple[float, ...]] = (45.0,) + (0.8,) * 10

#: Accepted values of ``MapperConfig.velocity_integration``.
INTEGRATION_RULES: Final[tuple[str, ...]] = ('zero_order_hold', 'trapezoid')

FILTERS: Final[tuple[str, ...]] = tuple(FILTER_CLASSES)
"""Online filters (the registry names of :mod:`wiener_mapping.filters`): ``'thesis'`` is the
parallel point filter (thesis Algorithm 6, docs/model.md §3); ``'joint'`` keeps the x–θ
cross-covariance (docs/model.md §8, :mod:`wiener_mapping.filters.joint`); ``'rbpf'`` is the
Rao-Blackwellized particle filter (:mod:`wiener_mapping.filters.rbpf`); ``'dual_bpf_kf'`` the
thesis's dual BPF-KF baseline (docs/model.md §5, :mod:`wiener_mapping.filters.dual_bpf_kf`)."""

#: Hard cap on buffered velocity samples, so a stream without sonar cannot grow memory forever.
VELOCITY_BUFFER_MAX: Final = 100_000


class RefineUnavailable(WienerMappingError):
    """A refinement cannot start now; :attr:`reason` is ``'busy'`` or ``'too_few_samples'``."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


# --------------------------------------------------------------------------------- config


def _positive(name: str, value: object, *, allow_zero: bool = False, unit: str = '') -> float:
    try:
        x = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        msg = f'{name}: expected a number{unit and " in " + unit}, got {value!r}'
        raise ValidationError(msg) from None
    if not math.isfinite(x) or x < 0.0 or (x == 0.0 and not allow_zero):
        want = 'non-negative' if allow_zero else 'positive'
        msg = f'{name}: expected a finite {want} number{unit and " in " + unit}, got {value!r}'
        raise ValidationError(msg)
    return x


def _integer(name: str, value: object, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        msg = f'{name}: expected an integer, got {value!r}'
        raise ValidationError(msg)
    if value < minimum:
        msg = f'{name}: expected an integer >= {minimum}, got {value}'
        raise ValidationError(msg)
    return int(value)


def _covariance2(name: str, value: object, *, allow_singular: bool = False) -> np.ndarray:
    """A 2×2 covariance from a scalar, 2 variances, 4 row-major values or a 2×2 matrix."""
    arr = as_float_array(value, name, ndim=None)
    if arr.ndim == 1 and arr.shape[0] == 1:
        arr = arr.reshape(())
    elif arr.ndim == 1 and arr.shape[0] == 4:
        arr = arr.reshape(2, 2)
    elif arr.ndim not in (0, 2) and not (arr.ndim == 1 and arr.shape[0] == 2):
        msg = (f'{name}: expected 1 value (isotropic), 2 (diagonal) or 4 (row-major 2x2), '
               f'got {arr.size}')
        raise ValidationError(msg)
    return as_covariance(arr, name, 2, allow_singular=allow_singular)


@dataclass(frozen=True, eq=False)
class MapperConfig:
    """Validated configuration of :class:`OnlineMapper` (field names = ROS parameter names).

    Attributes:
        basis_preset: named frequency set of :meth:`FourierBasis.preset` (docs/model.md §1), used unless
            ``basis_frequencies`` is given.
        basis_frequencies: explicit frequencies, ``K×2`` rad/m or a flat list of ``2K`` values
            ``[fx0, fy0, fx1, fy1, ...]``; the first must be ``[0, 0]``.
        prior_lower, prior_upper: uniform prior box of θ in metres, one value (all
            coefficients) or ``K`` values (docs/model.md §1, §7).
        measurement_variance: default sonar noise variance σv² in m² (when ``Range.variance``
            is 0 or invalid).
        process_noise: process-noise density ``Q`` in m²/s (``Σw = Q·dt``): 1 value
            (isotropic), 2 (diagonal) or 4 (row-major 2×2); positive semi-definite.
        initial_position: ``[x, y]`` prior mean of the first measured position, metres (map).
        initial_covariance: its covariance in m², 1, 2 or 4 values like ``process_noise``;
            positive definite (the numerical guard requires a PD position covariance).
        sync_slop: maximum stamp spread of a velocity/depth pair, seconds.
        sync_queue_size: messages held per input while waiting for a partner (keep it above
            velocity rate / sonar rate).
        velocity_min_period, depth_min_period: lower bounds on the stamp gap between
            consecutive messages of each stream, seconds (0: no bound). Used only to release a
            complete pair without waiting for the next message; must not exceed the true gap.
        velocity_frame, depth_frame: expected ``header.frame_id`` values; ``''`` accepts any.
        filter: online filter, one of :data:`FILTERS` (``'thesis'``: Algorithm 6 as published;
            ``'joint'``: the same affine update of x and θ with their cross-covariance kept;
            ``'rbpf'``: particles for x with a Kalman filter on θ per particle;
            ``'dual_bpf_kf'``: the thesis's dual BPF-KF baseline, no outlier handling).
        rbpf_particles: particle count of the ``'rbpf'`` filter.
        rbpf_outlier_probability: prior probability that a depth is an outlier in the
            ``'rbpf'`` filter's contaminated likelihood.
        rbpf_seed: seed of the ``'rbpf'`` filter's random numbers (runs are reproducible).
        dual_bpf_kf_particles: particle count of the ``'dual_bpf_kf'`` filter (seed 0).
        innovation_gate: outlier gate in standard deviations of the innovation (0 disables);
            not used by ``'rbpf'``, whose likelihood models outliers.
        innovation_saturation: ``'joint'`` filter only: normalized innovation beyond which an
            update is applied with its variance raised so that it acts like one of this many
            standard deviations (0 disables). With it, pairs beyond ``innovation_gate`` are
            still counted as outliers but applied saturated instead of skipped
            (:mod:`wiener_mapping.filters.joint`).
        velocity_integration: ``'zero_order_hold'`` or ``'trapezoid'`` (module docstring).
        max_velocity_gap: longest tolerated interval without velocity samples, seconds.
        velocity_gap_variance: velocity error variance assumed over a gap, m²/s².
        time_jump_threshold: a stamp this many seconds before the previous stamp on its stream
            is a backward time jump and resets the estimator.
        refine_max_samples: length of the record window kept for refinement (pairs).
        refine_min_samples: fewest buffered pairs a refinement accepts.
        refine_epsilon: dual-estimator convergence threshold on ‖Δθ̂‖ (docs/model.md §4, thesis 1e-4).
        refine_max_iterations: dual-estimator iteration cap.
        path_max_poses: length of the filtered path history (poses).
        innovation_window: number of recent normalized innovations in the RMS statistic.
    """

    basis_preset: str = 'thesis'
    basis_frequencies: object | None = None
    prior_lower: object = DEFAULT_PRIOR_LOWER
    prior_upper: object = DEFAULT_PRIOR_UPPER
    measurement_variance: float = 0.01
    process_noise: object = 0.01
    initial_position: object = (0.0, 0.0)
    initial_covariance: object = 0.01
    sync_slop: float = 0.05
    sync_queue_size: int = 50
    velocity_min_period: float = 0.0
    depth_min_period: float = 0.05
    velocity_frame: str = ''
    depth_frame: str = ''
    filter: str = 'joint'
    rbpf_particles: int = 200
    rbpf_outlier_probability: float = 0.01
    rbpf_seed: int = 0
    dual_bpf_kf_particles: int = 1000
    innovation_gate: float = 4.0
    innovation_saturation: float = 2.0
    velocity_integration: str = 'zero_order_hold'
    max_velocity_gap: float = 0.5
    velocity_gap_variance: float = 0.25
    time_jump_threshold: float = 5.0
    refine_max_samples: int = 300
    refine_min_samples: int = 20
    refine_epsilon: float = 1e-4
    refine_max_iterations: int = 100
    path_max_poses: int = 10_000
    innovation_window: int = 50

    basis: FourierBasis = field(init=False, repr=False)
    prior: UniformPrior = field(init=False, repr=False)
    process_noise_matrix: np.ndarray = field(init=False, repr=False)
    initial_position_vector: np.ndarray = field(init=False, repr=False)
    initial_covariance_matrix: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        if self.basis_frequencies is None or np.size(self.basis_frequencies) == 0:
            if self.basis_preset not in PRESETS:
                msg = (f'basis_preset: unknown preset {self.basis_preset!r}; known: '
                       f'{", ".join(PRESETS)} (or give basis_frequencies)')
                raise ValidationError(msg)
            basis = FourierBasis.preset(self.basis_preset)
        else:
            f = as_float_array(self.basis_frequencies, 'basis_frequencies', ndim=None)
            if f.ndim == 1:
                if f.shape[0] % 2:
                    msg = (f'basis_frequencies: a flat list needs an even number of values '
                           f'[fx0, fy0, fx1, fy1, ...], got {f.shape[0]}')
                    raise ValidationError(msg)
                f = f.reshape(-1, 2)
            basis = FourierBasis(check_frequencies(f, 'basis_frequencies'))
        set_(self, 'basis', basis)
        k = basis.size
        bounds = {}
        for name in ('prior_lower', 'prior_upper'):
            arr = as_float_array(getattr(self, name), name, ndim=None)
            if arr.ndim > 1 or (arr.ndim == 1 and arr.shape[0] not in (1, k)):
                msg = f'{name}: expected 1 value or {k} (one per coefficient), got {arr.size}'
                raise ValidationError(msg)
            bounds[name] = arr.reshape(-1)[0] if arr.size == 1 else arr
        hi_ok = np.broadcast_to(bounds['prior_upper'], (k,)) > np.broadcast_to(
            bounds['prior_lower'], (k,))
        if not np.all(hi_ok):
            idx = int(np.flatnonzero(~hi_ok)[0])
            msg = f'prior_upper: bound {idx} must exceed prior_lower[{idx}]'
            raise ValidationError(msg)
        set_(self, 'prior', UniformPrior.from_bounds(bounds['prior_lower'],
                                                     bounds['prior_upper'], k))
        _positive('measurement_variance', self.measurement_variance, unit='m^2')
        q = _covariance2('process_noise', self.process_noise, allow_singular=True)
        set_(self, 'process_noise_matrix', q)
        set_(self, 'initial_position_vector',
             as_float_array(self.initial_position, 'initial_position', shape=(2,)))
        set_(self, 'initial_covariance_matrix',
             _covariance2('initial_covariance', self.initial_covariance))
        for name in ('sync_slop', 'velocity_min_period', 'depth_min_period',
                     'velocity_gap_variance', 'innovation_gate', 'innovation_saturation'):
            _positive(name, getattr(self, name), allow_zero=True)
        for name in ('max_velocity_gap', 'time_jump_threshold', 'refine_epsilon'):
            _positive(name, getattr(self, name))
        _integer('sync_queue_size', self.sync_queue_size, 1)
        _integer('refine_max_samples', self.refine_max_samples, 2)
        _integer('refine_min_samples', self.refine_min_samples, 2)
        _integer('refine_max_iterations', self.refine_max_iterations, 1)
        _integer('path_max_poses', self.path_max_poses, 1)
        _integer('innovation_window', self.innovation_window, 1)
        _integer('rbpf_particles', self.rbpf_particles, 1)
        _integer('rbpf_seed', self.rbpf_seed, 0)
        _integer('dual_bpf_kf_particles', self.dual_bpf_kf_particles, 1)
        p_out = self.rbpf_outlier_probability
        if not (isinstance(p_out, (int, float)) and 0.0 <= p_out < 1.0):
            msg = f'rbpf_outlier_probability: expected a probability in [0, 1), got {p_out!r}'
            raise ValidationError(msg)
        if self.refine_min_samples > self.refine_max_samples:
            msg = (f'refine_min_samples: {self.refine_min_samples} exceeds refine_max_samples '
                   f'({self.refine_max_samples})')
            raise ValidationError(msg)
        if self.filter not in FILTERS:
            msg = f'filter: expected one of {", ".join(FILTERS)}, got {self.filter!r}'
            raise ValidationError(msg)
        if self.velocity_integration not in INTEGRATION_RULES:
            msg = (f'velocity_integration: expected one of {", ".join(INTEGRATION_RULES)}, '
                   f'got {self.velocity_integration!r}')
            raise ValidationError(msg)
        for name in ('velocity_frame', 'depth_frame'):
            if not isinstance(getattr(self, name), str):
                msg = f'{name}: expected a string, got {getattr(self, name)!r}'
                raise ValidationError(msg)


# --------------------------------------------------------------------------------- outputs


@dataclass(frozen=True, eq=False)
class EstimateUpdate:
    """The estimate after one processed pair (copies; safe to keep).

    Attributes:
        stamp_ns: depth stamp of the pair (ns); outputs are stamped with it.
        theta: ``(K,)`` θ̂ in metres.
        theta_cov: ``(K, K)`` Σθ in m².
        position: ``(2,)`` position estimate, metres (map frame).
        position_cov: ``(2, 2)`` its covariance, m².
        innovation: ``e = y - μφᵀθ̂`` in metres.
        innovation_var: ``s`` in m².
        normalized_innovation: ``e / √s``.
        accepted: whether the measurement update was applied.
        status: ``'accepted'``, ``'outlier'`` (gated) or ``'numerical'`` (update undone).
        displacement: ``(2,)`` integrated displacement of this step, metres.
        dt: step length in seconds.
        velocity_gap: longest interval without velocity samples in this step, seconds.
    """

    stamp_ns: int
    theta: np.ndarray
    theta_cov: np.ndarray
    position: np.ndarray
    position_cov: np.ndarray
    innovation: float
    innovation_var: float
    normalized_innovation: float
    accepted: bool
    status: str
    displacement: np.ndarray
    dt: float
    velocity_gap: float


@dataclass(frozen=True)
class MapperEvent:
    """Something worth a log line: ``kind`` is ``'reset'``, ``'rejected'``, ``'velocity_gap'``,
    ``'numerical'``; rejections and gaps are reported on their first occurrence only."""

    kind: str
    message: str


@dataclass(frozen=True)
class MapperStats:
    """A consistent snapshot of the counters (see :meth:`OnlineMapper.stats`).

    Attributes:
        received: messages offered per stream.
        rejected: ``rejected[stream][reason]`` counts (all reasons present, zeros included).
        sync_drops: matcher drops ``sync_drops[stream][reason]`` (velocity ``unmatched`` samples
            are still integrated).
        updates: pairs processed (one :class:`EstimateUpdate` each).
        accepted: measurement updates applied.
        outliers: pairs gated out by the innovation gate.
        consecutive_outliers: gated pairs since the last accepted one; a long run means the
            gate locks the estimate out (e.g. a wrong ``initial_position``).
        numerical: updates undone by the numerical guard.
        velocity_gaps: steps whose velocity gap exceeded ``max_velocity_gap``.
        resets: backward time jumps that reset the estimator.
        last_reset_reason: message of the last reset ('' if none).
        innovation_rms: RMS of the recent normalized innovations (NaN before the first).
        theta_cov_trace: ``tr Σθ`` in m².
        position_cov_trace: ``tr P`` in m².
        record_samples: pairs in the refine window.
        refine_running: whether a refinement is in progress.
        epoch: number of resets so far (identifies the current estimate's history).
        last_stamp_ns: last accepted stamp per stream (None before the first).
        filter_seconds: wall time spent in the filter's time and measurement updates (s), for
            the cost per update of the chosen ``filter``.
    """

    received: dict[str, int]
    rejected: dict[str, dict[str, int]]
    sync_drops: dict[str, dict[str, int]]
    updates: int
    accepted: int
    outliers: int
    consecutive_outliers: int
    numerical: int
    velocity_gaps: int
    resets: int
    last_reset_reason: str
    innovation_rms: float
    theta_cov_trace: float
    position_cov_trace: float
    record_samples: int
    refine_running: bool
    epoch: int
    last_stamp_ns: dict[str, int | None]
    filter_seconds: float = 0.0


@dataclass(frozen=True, eq=False)
class SeabedGrid:
    """The seabed estimate on a regular grid (flattened, row-major in y then x).

    Attributes:
        x, y: ``(n,)`` grid coordinates, metres (map frame).
        depth: ``(n,)`` ``h_θ̂(x)`` in metres (positive down, as the sonar measures it).
        depth_std: ``(n,)`` ``√(φᵀ Σθ φ)``, metres: parameter uncertainty at a known position.
        resolution: grid spacing actually used, metres.
    """

    x: np.ndarray
    y: np.ndarray
    depth: np.ndarray
    depth_std: np.ndarray
    resolution: float


@dataclass(frozen=True, eq=False)
class RefineResult:
    """Output of a refinement run.

    Attributes:
        dual: the dual estimator's result (θ̂, Σθ, trajectory and its covariance).
        stamps_ns: ``(T+1,)`` depth stamps of the record samples (ns).
        epoch: the mapper epoch the record came from.
        stale: the mapper was reset while the refinement ran (the result describes the record
            before the reset).
        seconds: wall time of the whole run (s).
    """

    dual: DualResult
    stamps_ns: np.ndarray
    epoch: int
    stale: bool
    seconds: float

    @property
    def samples(self) -> int:
        """Number of record samples (T+1)."""
        return int(self.stamps_ns.shape[0])

    def summary(self) -> str:
        """``"samples=…, iterations=…, converged=…, seconds=…"`` (plus a stale note)."""
        text = (f'samples={self.samples}, iterations={self.dual.iterations}, '
                f'converged={self.dual.converged}, seconds={self.seconds:.3f}')
        if self.stale:
            text += ' (stale: the estimator was reset while refining)'
        return text


@dataclass(frozen=True)
class _Sample:
    """One accepted pair of the refine window, with the Gaussian summary of the filter's
    predicted state at it."""

    stamp_ns: int
    displacement: tuple[float, float]
    dt: float
    depth: float
    variance: float
    prior: Gaussian


class RefineJob:
    """A refinement whose inputs are already copied; :meth:`run` may be called from any thread.

    Created by :meth:`OnlineMapper.begin_refine`, which marks the mapper busy until :meth:`run`
    finishes or :meth:`cancel` is called (exactly one of them must be called).
    """

    def __init__(self, mapper: OnlineMapper, record: Record, stamps_ns: np.ndarray,
                 prior: Gaussian, epoch: int) -> None:
        self._mapper = mapper
        self.record = record
        self.stamps_ns = stamps_ns
        self.prior = prior
        self.epoch = epoch
        self._done = False

    def run(self) -> RefineResult:
        """Run the dual estimator (docs/model.md §4) on the copied window.

        Raises:
            EstimatorError: the record is numerically degenerate.
            ValidationError: the window's priors are invalid (e.g. a covariance lost PD).
        """
        if self._done:
            msg = 'RefineJob.run: this job has already finished'
            raise WienerMappingError(msg)
        t0 = time.perf_counter()
        cfg = self._mapper.config
        try:
            dual = dual_estimate(cfg.basis, self.record, self.prior.position,
                                 self.prior.position_cov, self.prior.theta, self.prior.theta_cov,
                                 cfg.process_noise_matrix, epsilon=cfg.refine_epsilon,
                                 max_iterations=cfg.refine_max_iterations)
        finally:
            self.cancel()
        stale = self._mapper.epoch != self.epoch
        return RefineResult(dual, self.stamps_ns, self.epoch, stale, time.perf_counter() - t0)

    def cancel(self) -> None:
        """Release the mapper's busy flag without running (idempotent)."""
        if not self._done:
            self._done = True
            self._mapper._finish_refine()  # noqa: SLF001  (the mapper owns the flag)


# --------------------------------------------------------------------------------- mapper


def _frame_matches(expected: str, frame_id: str) -> bool:
    return not expected or expected.lstrip('/') == (frame_id or '').lstrip('/')


class OnlineMapper:
    """The online estimation pipeline (see the module docstring for every policy).

    Args:
        config: a validated :class:`MapperConfig`.

    Example::

        mapper = OnlineMapper(MapperConfig(velocity_frame='map'))
        mapper.add_velocity(stamp_ns, 1.2, 0.0, 'map')
        for update in mapper.add_depth(stamp_ns, 40.3, 0.01, 0.5, 200.0, 'sonar'):
            print(update.position, update.theta[0])
    """

    def __init__(self, config: MapperConfig) -> None:
        if not isinstance(config, MapperConfig):
            msg = f'config: expected a MapperConfig, got {type(config).__name__}'
            raise ValidationError(msg)
        self.config = config
        self.basis = config.basis
        self._lock = threading.Lock()
        q = config.process_noise_matrix
        self._q_iso = float(np.trace(q)) / 2.0
        self._jump_ns = round(config.time_jump_threshold * NS_PER_S)
        self._matcher = _make_matcher(config)
        self._filter, self._state = self._new_filter()
        self._summary: Gaussian = self._filter.summary(self._state)
        self._velocity: deque[tuple[int, float, float]] = deque()
        self._samples: deque[_Sample] = deque(maxlen=config.refine_max_samples)
        self._path: deque[tuple[int, float, float]] = deque(maxlen=config.path_max_poses)
        self._nis: deque[float] = deque(maxlen=config.innovation_window)
        self._pending_disp = np.zeros(2)
        self._pending_dt = 0.0
        self._last_stamp: list[int | None] = [None, None]
        self._last_pair_ns: int | None = None
        self._received = [0, 0]
        self._rejected = [dict.fromkeys(VELOCITY_REJECTIONS, 0),
                          dict.fromkeys(DEPTH_REJECTIONS, 0)]
        self._updates = 0
        self._filter_seconds = 0.0
        self._accepted = 0
        self._outliers = 0
        self._run_outliers = 0
        self._numerical = 0
        self._gaps = 0
        self._resets = 0
        self._epoch = 0
        self._last_reset_reason = ''
        self._refine_running = False
        self._events: deque[MapperEvent] = deque(maxlen=100)
        self._reported: set[tuple[str, str]] = set()

    # ---------------------------------------------------------------------------- inputs

    def add_velocity(self, stamp_ns: int, vx: float, vy: float,
                     frame_id: str = '') -> list[EstimateUpdate]:
        """Offer one planar velocity sample.

        Args:
            stamp_ns: header stamp (ns).
            vx, vy: velocity in m/s, in a frame aligned with the map frame (ENU, REP-103).
            frame_id: header frame id (checked against ``velocity_frame``).

        Returns:
            The updates this sample released (usually none or one).
        """
        stamp = int(stamp_ns)
        vx, vy = float(vx), float(vy)
        with self._lock:
            self._received[_VEL] += 1
            reason = self._check_header(_VEL, stamp, frame_id)
            if reason is None and not (math.isfinite(vx) and math.isfinite(vy)):
                reason = 'non_finite'
            if reason is None:
                reason = self._check_order(_VEL, stamp)
            if reason is not None:
                self._reject(_VEL, reason, stamp)
                return []
            self._last_stamp[_VEL] = stamp
            sample = (stamp, vx, vy)
            self._velocity.append(sample)
            if len(self._velocity) > VELOCITY_BUFFER_MAX:
                self._velocity.popleft()
            pairs = self._matcher.add(_VEL, stamp, sample)
            return [self._process_pair(v, d) for v, d in pairs] if pairs else []

    def add_depth(self, stamp_ns: int, range_m: float, variance: float = 0.0,
                  min_range: float = 0.0, max_range: float = math.inf,
                  frame_id: str = '') -> list[EstimateUpdate]:
        """Offer one sonar depth reading (the fields of a ``sensor_msgs/Range``).

        Args:
            stamp_ns: header stamp (ns).
            range_m: measured range to the seabed, metres (positive down).
            variance: its variance in m²; 0 (unknown) or invalid uses ``measurement_variance``.
            min_range, max_range: the sensor's valid interval, metres (REP-117).
            frame_id: header frame id (checked against ``depth_frame``).

        Returns:
            The updates this reading released (usually none or one).
        """
        stamp = int(stamp_ns)
        y = float(range_m)
        var = float(variance)
        if not (math.isfinite(var) and var > 0.0):
            var = self.config.measurement_variance
        with self._lock:
            self._received[_DEP] += 1
            reason = self._check_header(_DEP, stamp, frame_id)
            if reason is None:
                reason = self._check_range(y, float(min_range), float(max_range))
            if reason is None:
                reason = self._check_order(_DEP, stamp)
            if reason is not None:
                self._reject(_DEP, reason, stamp)
                return []
            self._last_stamp[_DEP] = stamp
            pairs = self._matcher.add(_DEP, stamp, (stamp, y, var))
            return [self._process_pair(v, d) for v, d in pairs] if pairs else []

    def reset(self, reason: str = 'reset requested') -> None:
        """Return to the initial prior and drop all queued data (counted in ``resets``)."""
        with self._lock:
            self._reset(reason)

    # ---------------------------------------------------------------------------- outputs

    @property
    def state(self) -> Gaussian:
        """The Gaussian summary of the current filter state (read-only arrays)."""
        with self._lock:
            return self._summary

    def stats(self) -> MapperStats:
        """A consistent snapshot of all counters and health figures."""
        with self._lock:
            st = self._summary
            nis = np.asarray(self._nis)
            drops = self._matcher.drops
            return MapperStats(
                received=dict(zip(STREAMS, self._received)),
                rejected={s: dict(r) for s, r in zip(STREAMS, self._rejected)},
                sync_drops={s: dict(drops[i]) for i, s in enumerate(STREAMS)},
                updates=self._updates, accepted=self._accepted, outliers=self._outliers,
                consecutive_outliers=self._run_outliers,
                numerical=self._numerical, velocity_gaps=self._gaps, resets=self._resets,
                last_reset_reason=self._last_reset_reason,
                innovation_rms=float(np.sqrt(np.mean(nis ** 2))) if nis.size else math.nan,
                theta_cov_trace=float(np.trace(st.theta_cov)),
                position_cov_trace=float(np.trace(st.position_cov)),
                record_samples=len(self._samples), refine_running=self._refine_running,
                epoch=self._epoch,
                last_stamp_ns=dict(zip(STREAMS, self._last_stamp)),
                filter_seconds=self._filter_seconds)

    @property
    def epoch(self) -> int:
        """Number of resets so far; a result carrying an older epoch predates the last reset."""
        with self._lock:
            return self._epoch

    def pop_events(self) -> list[MapperEvent]:
        """Return and forget the events since the last call (for logging)."""
        with self._lock:
            events = list(self._events)
            self._events.clear()
            return events

    def path(self) -> tuple[np.ndarray, np.ndarray]:
        """Filtered path since the last reset: ``(stamps_ns (n,), positions (n, 2) metres)``."""
        with self._lock:
            data = list(self._path)
        stamps = np.array([p[0] for p in data], dtype=np.int64)
        positions = np.array([(p[1], p[2]) for p in data], dtype=float).reshape(-1, 2)
        return stamps, positions

    def seabed_grid(self, resolution: float, margin: float,
                    max_points: int) -> SeabedGrid | None:
        """The current seabed estimate over the surveyed area (None before the first update).

        The area is the bounding box of the filtered path grown by ``margin``; the spacing is
        ``resolution``, coarsened if the grid would exceed ``max_points``.

        Args:
            resolution: grid spacing, metres (> 0).
            margin: border around the path, metres (≥ 0).
            max_points: maximum number of grid points (≥ 1).
        """
        res = _positive('resolution', resolution, unit='m')
        pad = _positive('margin', margin, allow_zero=True, unit='m')
        cap = _integer('max_points', max_points, 1)
        with self._lock:
            if not self._path:
                return None
            xy = np.array([(p[1], p[2]) for p in self._path])
            theta = self._summary.theta
            sig = self._summary.theta_cov
        lo = xy.min(axis=0) - pad
        hi = xy.max(axis=0) + pad
        span = hi - lo
        n = np.floor(span / res).astype(int) + 1
        if int(n[0]) * int(n[1]) > cap:
            res *= math.sqrt(int(n[0]) * int(n[1]) / cap)
            n = np.maximum(np.floor(span / res).astype(int) + 1, 1)
            while int(n[0]) * int(n[1]) > cap:   # floor rounding can still overshoot by a row
                res *= 1.01
                n = np.maximum(np.floor(span / res).astype(int) + 1, 1)
        gx = lo[0] + res * np.arange(n[0])
        gy = lo[1] + res * np.arange(n[1])
        xx, yy = np.meshgrid(gx, gy)
        pts = np.stack([xx.ravel(), yy.ravel()], axis=1)
        phi = self.basis.features(pts)
        depth = phi @ theta
        var = np.einsum('nk,kl,nl->n', phi, sig, phi)
        return SeabedGrid(pts[:, 0], pts[:, 1], depth, np.sqrt(np.maximum(var, 0.0)), res)

    # ---------------------------------------------------------------------------- refine

    def begin_refine(self) -> RefineJob:
        """Copy the refine window and mark a refinement as running.

        Raises:
            RefineUnavailable: one is already running (``'busy'``) or fewer than
                ``refine_min_samples`` pairs are buffered (``'too_few_samples'``).
        """
        with self._lock:
            if self._refine_running:
                msg = 'a refinement is already running; try again when it has finished'
                raise RefineUnavailable('busy', msg)
            n = len(self._samples)
            if n < self.config.refine_min_samples:
                msg = (f'too few samples: {n} buffered, refine_min_samples is '
                       f'{self.config.refine_min_samples}')
                raise RefineUnavailable('too_few_samples', msg)
            samples = list(self._samples)
            epoch = self._epoch
            self._refine_running = True
        try:
            disp = np.array([s.displacement for s in samples], dtype=float)
            dts = np.array([s.dt for s in samples], dtype=float)
            # The window's first sample carries its prior, so nothing happens "before" it.
            disp[0] = 0.0
            dts[0] = 0.0
            record = Record.create(disp, dts, [s.depth for s in samples],
                                   [s.variance for s in samples])
            stamps = np.array([s.stamp_ns for s in samples], dtype=np.int64)
        except BaseException:
            self._finish_refine()
            raise
        return RefineJob(self, record, stamps, samples[0].prior, epoch)

    def refine(self) -> RefineResult:
        """:meth:`begin_refine` and :meth:`RefineJob.run` in the calling thread."""
        return self.begin_refine().run()

    def _finish_refine(self) -> None:
        with self._lock:
            self._refine_running = False

    # ---------------------------------------------------------------------------- internals

    def _new_filter(self) -> tuple[OnlineFilter, object]:
        """The configured filter and its initial state (the priors of θ and of the first position)."""
        cfg = self.config
        gate = cfg.innovation_gate if cfg.innovation_gate > 0 else None
        if cfg.filter == 'rbpf':
            # no gate: the particle filter's contaminated likelihood is its outlier model, and a
            # gate on its predictive mixture starves a cloud that has spread out
            options = {'particles': cfg.rbpf_particles,
                       'outlier_probability': cfg.rbpf_outlier_probability, 'seed': cfg.rbpf_seed}
        elif cfg.filter == 'dual_bpf_kf':
            options = {'particles': cfg.dual_bpf_kf_particles}
        elif cfg.filter == 'joint':
            sat = cfg.innovation_saturation if cfg.innovation_saturation > 0 else None
            options = {'gate': gate, 'saturation': sat}
        else:
            options = {'gate': gate}
        filt = make_filter(cfg.filter, cfg.basis, cfg.process_noise_matrix,
                           cfg.measurement_variance, **options)
        prior = FilterPrior(cfg.prior.mean, cfg.prior.cov, cfg.initial_position_vector,
                            cfg.initial_covariance_matrix)
        return filt, filt.initial(prior)

    def _event(self, kind: str, message: str, once_key: tuple[str, str] | None = None) -> None:
        if once_key is not None:
            if once_key in self._reported:
                return
            self._reported.add(once_key)
        self._events.append(MapperEvent(kind, message))

    def _reject(self, stream: int, reason: str, stamp: int) -> None:
        self._rejected[stream][reason] += 1
        name = STREAMS[stream]
        self._event('rejected', f'{name} message rejected ({reason}, stamp {stamp} ns); '
                    'further rejections are only counted', (name, reason))

    def _check_header(self, stream: int, stamp: int, frame_id: str) -> str | None:
        if stamp <= 0:
            return 'zero_stamp'
        expected = self.config.velocity_frame if stream == _VEL else self.config.depth_frame
        if frame_id != expected and not _frame_matches(expected, frame_id):
            return 'wrong_frame'
        last = self._last_stamp[stream]
        if last is not None and stamp < last - self._jump_ns:
            back = (last - stamp) / NS_PER_S
            self._reset(f'time jumped back by {back:.3f} s on {STREAMS[stream]}: reset')
        return None

    @staticmethod
    def _check_range(y: float, lo: float, hi: float) -> str | None:
        if math.isnan(y):
            return 'range_nan'
        if y == -math.inf:
            return 'range_too_close'
        if y == math.inf:
            return 'range_no_return'
        if y < 0.0:
            return 'negative_range'
        if y < lo:            # False for a NaN limit: an unusable limit rejects nothing
            return 'below_min_range'
        if y > hi:
            return 'above_max_range'
        return None

    def _check_order(self, stream: int, stamp: int) -> str | None:
        last = self._last_stamp[stream]
        if last is not None and stamp == last:
            return 'duplicate_stamp'    # a re-sent message, whether or not it was paired yet
        last_pair = self._last_pair_ns
        if last_pair is not None and (stamp <= last_pair if stream == _DEP else stamp < last_pair):
            return 'stale'
        if last is not None and stamp < last:
            return 'backward_stamp'
        return None

    def _reset(self, reason: str) -> None:
        self._filter, self._state = self._new_filter()
        self._summary = self._filter.summary(self._state)
        self._matcher.reset()
        self._velocity.clear()
        self._samples.clear()
        self._path.clear()
        self._nis.clear()
        self._pending_disp = np.zeros(2)
        self._pending_dt = 0.0
        self._run_outliers = 0
        self._last_stamp = [None, None]
        self._last_pair_ns = None
        self._resets += 1
        self._epoch += 1
        self._last_reset_reason = reason
        self._event('reset', reason)

    def _integrate(self, t0: int, t1: int, cap: int) -> tuple[np.ndarray, float]:
        """Integral of the velocity over ``[t0, t1]`` (ns) from the samples stamped ≤ ``cap``.

        The rule is ``velocity_integration`` (module docstring). Returns the displacement (m)
        and the longest interval without samples (s).
        """
        span = (t1 - t0) / NS_PER_S
        if self.config.velocity_integration == 'trapezoid':
            return self._integrate_trapezoid(t0, span, cap)
        # Zero-order hold: each sample holds until the next (the first one also before it).
        # One pass over the buffer, which is strictly increasing in stamp (backward and
        # duplicate stamps are rejected) and usually holds a handful of samples: plain Python
        # beats numpy here. Times are seconds relative to t0 from integer ns, which keeps µs
        # precision at epoch-sized stamps.
        vx = vy = math.nan
        held = False            # a sample holds the velocity (vx, vy) from knot on
        edge = 0.0              # last sample at or before t0 (else t0), then the last inner one
        knot = 0.0
        dx = dy = 0.0
        gap = -math.inf         # longest interval between edges: lo, inner samples, hi
        hi = span               # first sample at or after t1 (else t1)
        for stamp, svx, svy in self._velocity:
            if stamp > cap:
                break
            t = (stamp - t0) / NS_PER_S
            if t <= 0.0:
                edge, vx, vy, held = t, svx, svy, True
                continue
            if not held:        # no sample before t0: the first one holds from t0 on
                vx, vy, held = svx, svy, True
            if t >= span:
                hi = t
                break
            if t - edge > gap:
                gap = t - edge
            edge = t
            h = t - knot
            dx += h * vx
            dy += h * vy
            knot = t
            vx, vy = svx, svy
        if not held:
            return np.zeros(2), span
        if hi - edge > gap:
            gap = hi - edge
        h = span - knot
        return np.array([dx + h * vx, dy + h * vy]), gap

    def _integrate_trapezoid(self, t0: int, span: float, cap: int) -> tuple[np.ndarray, float]:
        """:meth:`_integrate` with the ``'trapezoid'`` rule (``span`` = ``t1 - t0`` in s)."""
        buf = [s for s in self._velocity if s[0] <= cap]
        if not buf:
            return np.zeros(2), span
        ts = [(s[0] - t0) / NS_PER_S for s in buf]
        first = 0                       # first sample after t0
        while first < len(ts) and ts[first] <= 0.0:
            first += 1
        stop = first                    # first sample at or after t1
        while stop < len(ts) and ts[stop] < span:
            stop += 1
        inner = ts[first:stop]
        lo = ts[first - 1] if first else 0.0
        hi = ts[stop] if stop < len(ts) else span
        edges = [lo, *inner, hi]
        gap = max(b - a for a, b in zip(edges[:-1], edges[1:]))
        arr = np.array(buf, dtype=float)
        tsa = np.array(ts)
        knots = np.array([0.0, *inner, span])
        h = np.diff(knots)
        vx = np.interp(knots, tsa, arr[:, 1])
        vy = np.interp(knots, tsa, arr[:, 2])
        disp = np.array([0.5 * np.dot(vx[:-1] + vx[1:], h),
                         0.5 * np.dot(vy[:-1] + vy[1:], h)])
        return disp, gap

    def _trim_velocity(self, t1: int) -> None:
        # Keep the last sample at or before t1: it brackets the start of the next interval.
        buf = self._velocity
        while len(buf) >= 2 and buf[1][0] <= t1:
            buf.popleft()

    def _process_pair(self, vel: tuple[int, float, float],
                      dep: tuple[int, float, float]) -> EstimateUpdate:
        t1, y, var = dep
        if self._last_pair_ns is None:
            disp, dt, gap = np.zeros(2), 0.0, 0.0
        else:
            disp, gap = self._integrate(self._last_pair_ns, t1, vel[0])
            dt = (t1 - self._last_pair_ns) / NS_PER_S
        self._last_pair_ns = t1
        self._trim_velocity(t1)
        filt = self._filter
        extra_var = 0.0
        if gap > self.config.max_velocity_gap:
            self._gaps += 1
            extra_var = self.config.velocity_gap_variance * gap * gap
            self._event('velocity_gap', f'no velocity for {gap:.3f} s before the pair at {t1} ns '
                        f'(max_velocity_gap {self.config.max_velocity_gap:g} s): position '
                        'covariance inflated; further gaps are only counted', ('gap', 'gap'))
        t_filter = time.perf_counter()
        predicted = filt.predict(self._state, disp, dt, extra_var)
        new, info = filt.update(predicted, y, var)
        status = 'accepted' if info.accepted else 'outlier'
        after = filt.summary(new)
        if not healthy(after):
            self._numerical += 1
            # states are values: undoing the update is keeping the predicted state
            new = predicted
            after = filt.summary(new)
            status = 'numerical'
            self._event('numerical', f'update at {t1} ns gave a non-finite or indefinite '
                        'estimate; it was undone (only the time update applied)')
        self._state, self._summary = new, after
        self._filter_seconds += time.perf_counter() - t_filter
        dt_eff = dt + (extra_var / self._q_iso if self._q_iso > 0.0 else 0.0)
        self._pending_dt += dt_eff
        if status == 'accepted':
            self._accepted += 1
            self._run_outliers = 0
            (px, py), (dx, dy) = self._pending_disp.tolist(), disp.tolist()
            self._samples.append(_Sample(t1, (px + dx, py + dy), self._pending_dt, y, var,
                                         filt.summary(predicted)))
            self._pending_disp = np.zeros(2)
            self._pending_dt = 0.0
        else:
            self._pending_disp = self._pending_disp + disp
            if status == 'outlier':
                self._outliers += 1
                self._run_outliers += 1
        self._updates += 1
        e, s = float(info.innovation), float(info.innovation_var)
        nis = e / math.sqrt(s) if s > 0.0 and math.isfinite(s) else math.nan
        if math.isfinite(nis):
            self._nis.append(nis)
        x, y_pos = after.position.tolist()
        self._path.append((t1, x, y_pos))
        return EstimateUpdate(t1, after.theta, after.theta_cov, after.position,
                              after.position_cov, e, s, nis, status == 'accepted', status,
                              disp, dt, gap)


def _make_matcher(config: MapperConfig) -> ApproximateTimeMatcher:
    """A fresh velocity (input 0) / depth (input 1) matcher for ``config``."""
    return ApproximateTimeMatcher(
        2, config.sync_queue_size, round(config.sync_slop * NS_PER_S),
        min_period_ns=[round(config.velocity_min_period * NS_PER_S),
                       round(config.depth_min_period * NS_PER_S)])


__all__ = [
    'DEPTH_REJECTIONS', 'STREAMS', 'VELOCITY_REJECTIONS', 'EstimateUpdate', 'MapperConfig',
    'MapperEvent', 'MapperStats', 'OnlineMapper', 'RefineJob', 'RefineResult',
    'RefineUnavailable', 'SeabedGrid',
]
