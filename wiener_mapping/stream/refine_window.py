"""The refine window: the accepted pairs since the last reset, as a record for a refinement.

Policies
--------
* **Window.** Every accepted pair since the last reset is kept, up to ``refine_max_samples``;
  when the window is full the oldest ``refine_max_samples // 16`` pairs (at least one) are
  dropped at once, so a long survey keeps between 15/16 of the cap and the cap.
* **What is stored** (memory-bounded: about 100 bytes per pair, whatever the map model): per
  pair the stamp, the displacement and step length since the previous sample, the depth and
  its variance, and the filter's *filtered* position and covariance (the refinement's first
  linearization point). The filter's predicted state (its Gaussian summary, ``K × K``) is kept
  only at *checkpoints*: the first sample, and every sample where a block drop can start a new
  window, so at most 17 summaries exist at any time.
* **Beams.** Each sample also keeps its depths by beam (depth, variance and the offset from the
  vehicle to the footprint in the map frame, 32 bytes a beam): a reading is one beam at offset
  0; a multibeam ping keeps the beams the filter accepted, at most ``ping_beams`` of them
  spread evenly over the ping (docs/refinement.md §11). A 15-minute survey at 5 pings/s keeps
  4.6 MB with 32 beams a ping, 18 MB with all 128 of a 128-beam ping. The local map model's
  refinement uses them (:class:`~wiener_mapping.record.Soundings`); the global models'
  refinements use the per-sample depth (a ping's beam nearest to nadir).
* **Carry.** A pair that is not accepted (an outlier, or an update undone by the numerical
  guard) is not a record sample, but the vehicle still moved: its displacement and step length
  are carried into the next accepted sample. Outliers are therefore excluded as online.
* **Velocity gaps.** A position-covariance inflation ``v`` (m², a velocity gap) enters the
  record as extra step length ``v / (tr(Q)/2)`` seconds, so that the refinement's process
  noise ``Q·dt`` carries the same extra variance.
* **Start.** The window's first sample supplies the priors: the filter's predicted position
  ``N(m⁻, P⁻)`` and its ``(θ̂, Σθ)`` there (for a window that starts at the first pair these are
  the configured priors). Its displacement and step length are therefore zero in the record:
  nothing happens "before" it.
* **One at a time.** :meth:`RefineWindow.begin` copies the window and marks it busy until
  :meth:`RefineWindow.finish`; a second refinement meanwhile is refused (``'busy'``), as is one
  with fewer than ``refine_min_samples`` pairs (``'too_few_samples'``), or a window longer than
  :data:`DUAL_MAX_SAMPLES` for the dual estimator (``'too_many_samples'``).

A refinement runs on a :class:`RefineTask` (plain data, picklable: it can be sent to a worker
process) with :func:`run_task`; :class:`RefineJob` ties a task to the mapper's busy flag and
epoch.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Final, Protocol, Union

import numpy as np

from wiener_mapping.batch.dual_estimator import DualResult, dual_estimate
from wiener_mapping.batch.local_map import refine_local
from wiener_mapping.batch.smoother import SurveyEstimate, refine_survey
from wiener_mapping.errors import ValidationError, WienerMappingError
from wiener_mapping.models.base import MapModel
from wiener_mapping.models.local import LocalBasis
from wiener_mapping.params import REFINE_METHODS
from wiener_mapping.record import Record, Soundings
from wiener_mapping.validation import as_int, as_real

if TYPE_CHECKING:
    from wiener_mapping.stream.config import MapperConfig

#: Longest window the dual estimator accepts: it forms ``2(T+1)``-square matrices and costs
#: ``O(T³)`` per iteration (2 000 pairs: 128 MB and about a second per iteration).
DUAL_MAX_SAMPLES: Final = 2000

#: A full window drops ``1 / DROP_FRACTION`` of its samples at once (module docstring).
DROP_FRACTION: Final = 16

Estimate = Union[SurveyEstimate, DualResult]


class RefineUnavailable(WienerMappingError):
    """A refinement cannot start now; :attr:`reason` is ``'busy'``, ``'too_few_samples'`` or
    ``'too_many_samples'``."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


class GaussianPrior(Protocol):
    """The priors a refinement starts from: position ``N(position, position_cov)`` (m, m²) and
    seabed ``N(theta, theta_cov)`` (m, m²), e.g. a filter state."""

    @property
    def position(self) -> np.ndarray: ...
    @property
    def position_cov(self) -> np.ndarray: ...
    @property
    def theta(self) -> np.ndarray: ...
    @property
    def theta_cov(self) -> np.ndarray: ...


@dataclass(frozen=True, eq=False)
class WindowCopy:
    """A copy of the refine window (arrays owned by the copy).

    Attributes:
        stamps_ns: ``(n,)`` depth stamps (ns).
        displacements: ``(n, 2)`` displacement since the previous sample (m).
        dts: ``(n,)`` step length since the previous sample (s, gap inflation included).
        depths, variances: ``(n,)`` measured depths (m) and their variances (m²).
        positions, position_covs: ``(n, 2)``, ``(n, 2, 2)`` the filtered position after each
            update (m, m²).
        prior: the filter's predicted state at the first sample, as the mapper stored it.
        beam_counts: ``(n,)`` beams of each sample (≥ 1).
        beams: ``(Σ beam_counts, 4)`` per beam, in sample order: depth (m), variance (m²),
            offset x, y from the vehicle (m, map frame).
    """

    stamps_ns: np.ndarray
    displacements: np.ndarray
    dts: np.ndarray
    depths: np.ndarray
    variances: np.ndarray
    positions: np.ndarray
    position_covs: np.ndarray
    prior: object
    beam_counts: np.ndarray | None = None
    beams: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.stamps_ns.shape[0])

    def soundings(self) -> Soundings | None:
        """The depths by beam (None when the copy holds none)."""
        if self.beams is None or self.beam_counts is None:
            return None
        n = len(self)
        samples = np.repeat(np.arange(n), self.beam_counts)
        return Soundings.create(samples, self.beams[:, 0], self.beams[:, 1], self.beams[:, 2:],
                                n)


#: Columns of the float block of :class:`RefineWindow` (one row per sample).
_DX, _DY, _DT, _DEPTH, _VAR, _PX, _PY, _P00, _P01, _P10, _P11 = range(11)
_COLUMNS = 11


class RefineWindow:
    """The window of accepted pairs, the carry over the others, and the busy flag.

    Args:
        max_samples: window cap (pairs, ≥ 2).
        min_samples: fewest pairs a refinement accepts (≥ 2, ≤ ``max_samples``).
        noise_rate: ``tr(Q)/2`` in m²/s, the isotropic process-noise density that turns a
            variance inflation into step length (0: inflations are not carried).
        ping_beams: beams kept of a multibeam ping (0: all).

    Not thread-safe: the mapper calls it under its lock.
    """

    def __init__(self, max_samples: int, min_samples: int, noise_rate: float,
                 ping_beams: int = 0) -> None:
        self.max_samples = as_int(max_samples, 'refine_max_samples', 2)
        self.min_samples = as_int(min_samples, 'refine_min_samples', 2, self.max_samples)
        self._rate = as_real(noise_rate, 'noise_rate', minimum=0.0, unit='m^2/s')
        self.ping_beams = as_int(ping_beams, 'refine_ping_beams', 0)
        self._counts = np.zeros(0, dtype=np.int64)      # beams of each sample
        self._beams = np.zeros((0, 4))                   # depth, variance, offset x, y
        self._nbeams = 0
        self._block = max(1, self.max_samples // DROP_FRACTION)
        self._stamps = np.zeros(0, dtype=np.int64)
        self._data = np.zeros((0, _COLUMNS))
        self._n = 0
        self._first = 0                      # absolute index of the first sample
        self._priors: dict[int, object] = {}  # checkpoints: absolute index -> predicted state
        self._carry_x = 0.0
        self._carry_y = 0.0
        self._carry_dt = 0.0
        self._busy = False

    def __len__(self) -> int:
        return self._n

    @property
    def busy(self) -> bool:
        """Whether a refinement holds the window (between :meth:`begin` and :meth:`finish`)."""
        return self._busy

    def add(self, stamp_ns: int, displacement: np.ndarray, dt: float, extra_variance: float,
            depth: float, variance: float, accepted: bool, *, prior: Callable[[], object],
            position: np.ndarray, position_cov: np.ndarray,
            beams: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> None:
        """Account for one processed pair.

        Args:
            stamp_ns: its depth stamp (ns).
            displacement: ``(2,)`` displacement of its step, metres.
            dt: its step length, seconds.
            extra_variance: position-covariance inflation applied in the step, m².
            depth, variance: the measurement (m, m²).
            accepted: whether the measurement update was applied; if not, the step is carried.
            prior: returns the filter's predicted state at the pair (called only when the
                sample is a checkpoint; stored as returned).
            position, position_cov: the filtered position after the update (m, m²).
            beams: a multibeam ping's accepted beams ``(depths (B,) m, variances (B,) m²,
                offsets (B, 2) m)``; at most ``ping_beams`` are kept, evenly spread. None:
                the one beam ``(depth, variance)`` at offset 0.
        """
        rate = self._rate
        self._carry_dt += dt + (extra_variance / rate if rate > 0.0 else 0.0)
        dx, dy = displacement.tolist()
        if not accepted:
            self._carry_x += dx
            self._carry_y += dy
            return
        if self._n == self.max_samples:
            self._drop(self._block)
        if self._n == self._stamps.shape[0]:
            self._grow()
        i = self._n
        index = self._first + i
        if i == 0 or index % self._block == 0:
            self._priors[index] = prior()
        self._stamps[i] = stamp_ns
        (p00, p01), (p10, p11) = position_cov.tolist()
        px, py = position.tolist()
        self._data[i] = (self._carry_x + dx, self._carry_y + dy, self._carry_dt, depth,
                         variance, px, py, p00, p01, p10, p11)
        self._add_beams(i, depth, variance, beams)
        self._n += 1
        self._carry_x = self._carry_y = self._carry_dt = 0.0

    def _add_beams(self, i: int, depth: float, variance: float,
                   beams: tuple[np.ndarray, np.ndarray, np.ndarray] | None) -> None:
        """Store sample ``i``'s beams (at least one: a ping with none accepted is not a
        sample)."""
        if beams is None or len(beams[0]) == 0:
            rows = np.array([[depth, variance, 0.0, 0.0]])
        else:
            y, r, o = beams
            b = len(y)
            keep = (np.arange(b) if self.ping_beams == 0 or b <= self.ping_beams
                    else np.unique(np.round(np.linspace(0, b - 1, self.ping_beams)).astype(int)))
            rows = np.column_stack((np.asarray(y, float)[keep], np.asarray(r, float)[keep],
                                    np.asarray(o, float).reshape(-1, 2)[keep]))
        m = rows.shape[0]
        if self._nbeams + m > self._beams.shape[0]:
            size = max(4096, 2 * (self._nbeams + m))
            grown = np.zeros((size, 4))
            grown[:self._nbeams] = self._beams[:self._nbeams]
            self._beams = grown
        self._beams[self._nbeams:self._nbeams + m] = rows
        self._nbeams += m
        self._counts[i] = m

    def _grow(self) -> None:
        size = min(self.max_samples, max(1024, 2 * self._stamps.shape[0]))
        stamps = np.zeros(size, dtype=np.int64)
        data = np.zeros((size, _COLUMNS))
        counts = np.zeros(size, dtype=np.int64)
        stamps[:self._n] = self._stamps[:self._n]
        data[:self._n] = self._data[:self._n]
        counts[:self._n] = self._counts[:self._n]
        self._stamps, self._data, self._counts = stamps, data, counts

    def _drop(self, count: int) -> None:
        """Drop the oldest samples up to the next checkpoint at least ``count`` ahead."""
        first = self._first + count
        first = -(-first // self._block) * self._block       # a checkpoint
        count = min(first - self._first, self._n - 1)
        n = self._n - count
        gone = int(self._counts[:count].sum())
        self._beams[:self._nbeams - gone] = self._beams[gone:self._nbeams]
        self._nbeams -= gone
        self._stamps[:n] = self._stamps[count:self._n]
        self._data[:n] = self._data[count:self._n]
        self._counts[:n] = self._counts[count:self._n]
        self._first += count
        self._n = n
        self._priors = {i: p for i, p in self._priors.items() if i >= self._first}
        if self._first not in self._priors:      # cannot happen: the new first is a checkpoint
            msg = 'refine window: no prior at the first sample'
            raise WienerMappingError(msg)

    def clear(self) -> None:
        """Drop every sample and the carry (a reset); a running refinement keeps the flag."""
        self._n = 0
        self._nbeams = 0
        self._first = 0
        self._priors = {}
        self._carry_x = self._carry_y = self._carry_dt = 0.0

    def begin(self, method: str = 'survey') -> WindowCopy:
        """Copy the window and mark it busy.

        Raises:
            RefineUnavailable: busy, fewer than ``min_samples`` pairs, or more than
                :data:`DUAL_MAX_SAMPLES` for ``method='dual'``.
        """
        if self._busy:
            msg = 'a refinement is already running; try again when it has finished'
            raise RefineUnavailable('busy', msg)
        n = self._n
        if n < self.min_samples:
            msg = f'too few samples: {n} buffered, refine_min_samples is {self.min_samples}'
            raise RefineUnavailable('too_few_samples', msg)
        if method == 'dual' and n > DUAL_MAX_SAMPLES:
            msg = (f'too many samples for the dual estimator: {n} buffered, it accepts at most '
                   f'{DUAL_MAX_SAMPLES} (use refine_method survey, or a refine_max_samples of '
                   f'at most {DUAL_MAX_SAMPLES})')
            raise RefineUnavailable('too_many_samples', msg)
        self._busy = True
        d = self._data[:n].copy()
        return WindowCopy(self._stamps[:n].copy(), d[:, [_DX, _DY]], d[:, _DT], d[:, _DEPTH],
                          d[:, _VAR], d[:, [_PX, _PY]],
                          d[:, [_P00, _P01, _P10, _P11]].reshape(n, 2, 2),
                          self._priors[self._first], self._counts[:n].copy(),
                          self._beams[:self._nbeams].copy())

    def finish(self) -> None:
        """Release the busy flag."""
        self._busy = False


def window_record(window: WindowCopy) -> Record:
    """The record of a window copy (first step zeroed: its prior is the start)."""
    if not len(window):
        msg = 'window: the refine window is empty'
        raise ValidationError(msg)
    disp = window.displacements.copy()
    dts = window.dts.copy()
    # The window's first sample carries its prior, so nothing happens "before" it.
    disp[0] = 0.0
    dts[0] = 0.0
    return Record.create(disp, dts, window.depths, window.variances)


@dataclass(frozen=True, eq=False)
class RefineTask:
    """Everything a refinement needs, as plain data (picklable, for a worker process).

    Attributes:
        method: one of :data:`REFINE_METHODS`.
        model: the map model.
        record: the window's record.
        stamps_ns: ``(T+1,)`` its depth stamps (ns).
        x0_mean, x0_cov: prior of the first position (m, m²).
        theta_mean, theta_cov: prior of θ at the first sample (m, m²).
        process_noise: ``Q`` (m²/s).
        initial_states, initial_states_cov: the filtered path, the survey method's first
            linearization point (m, m²).
        initial_theta, initial_theta_cov: the filter's current θ moments (m, m²).
        saturation: robust threshold of the survey method (σ; None: off).
        epsilon: convergence threshold on ``‖Δθ̂‖`` (m).
        max_iterations: iteration cap.
        residual_std, residual_length: the local model's along-track residual σ_b (m; 0:
            none) and its correlation length λ (m); unused by the global models.
        soundings: the window's depths by beam for the local map model (None: the record's,
            one per sample; the global models always use the record's).

    For the local map model ``theta_mean``/``initial_theta`` hold every feature (``(K,)``)
    and ``theta_cov``/``initial_theta_cov`` the ``(K,)`` prior variances.
    """

    method: str
    model: MapModel
    record: Record
    stamps_ns: np.ndarray
    x0_mean: np.ndarray
    x0_cov: np.ndarray
    theta_mean: np.ndarray
    theta_cov: np.ndarray
    process_noise: np.ndarray
    initial_states: np.ndarray
    initial_states_cov: np.ndarray
    initial_theta: np.ndarray
    initial_theta_cov: np.ndarray
    saturation: float | None
    epsilon: float
    max_iterations: int
    residual_std: float = 0.0
    residual_length: float = 2.0
    soundings: Soundings | None = None

    @property
    def samples(self) -> int:
        """Number of record samples (T+1)."""
        return len(self.record)


def run_task(task: RefineTask, should_stop: Callable[[], bool] | None = None
             ) -> tuple[Estimate, float]:
    """Run a task's refinement in this thread: ``(estimate, seconds)``.

    ``'survey'`` is :func:`~wiener_mapping.batch.smoother.refine_survey` started from the
    filtered path and the filter's θ (for the local map model
    :func:`~wiener_mapping.batch.local_map.refine_local`, docs/refinement.md §10); ``'dual'`` is thesis Algorithm 1 as published
    (:func:`~wiener_mapping.batch.dual_estimator.dual_estimate`, from dead reckoning and the
    window's priors; it cannot be cancelled).

    Raises:
        EstimatorError: the window is numerically degenerate (the message says why).
        RefineCancelled: ``should_stop`` returned True (survey method).
        ValidationError: the window's priors are invalid (e.g. a covariance lost PD).
    """
    t0 = time.perf_counter()
    if task.method == 'dual':
        est: Estimate = dual_estimate(task.model, task.record, task.x0_mean, task.x0_cov,
                                      task.theta_mean, task.theta_cov, task.process_noise,
                                      epsilon=task.epsilon, max_iterations=task.max_iterations)
    elif task.method == 'survey' and isinstance(task.model, LocalBasis):
        est = refine_local(task.model, task.record, task.x0_mean, task.x0_cov, task.theta_mean,
                           task.theta_cov, task.process_noise,
                           residual_std=task.residual_std, residual_length=task.residual_length,
                           initial_states=task.initial_states, initial_theta=task.initial_theta,
                           saturation=task.saturation, epsilon=task.epsilon,
                           max_iterations=task.max_iterations, soundings=task.soundings,
                           should_stop=should_stop)
    elif task.method == 'survey':
        est = refine_survey(task.model, task.record, task.x0_mean, task.x0_cov,
                            task.theta_mean, task.theta_cov, task.process_noise,
                            initial_states=task.initial_states,
                            initial_states_cov=task.initial_states_cov,
                            initial_theta=task.initial_theta,
                            initial_theta_cov=task.initial_theta_cov,
                            saturation=task.saturation, epsilon=task.epsilon,
                            max_iterations=task.max_iterations, should_stop=should_stop)
    else:
        msg = f'method: expected one of {", ".join(REFINE_METHODS)}, got {task.method!r}'
        raise ValidationError(msg)
    return est, time.perf_counter() - t0


@dataclass(frozen=True, eq=False)
class RefineResult:
    """Output of a refinement run.

    Attributes:
        method: the method that ran (:data:`REFINE_METHODS`).
        estimate: its result (:class:`~wiener_mapping.batch.smoother.SurveyEstimate` or
            :class:`~wiener_mapping.batch.dual_estimator.DualResult`).
        stamps_ns: ``(T+1,)`` depth stamps of the record samples (ns).
        epoch: the mapper epoch the record came from.
        stale: the mapper was reset while the refinement ran (the result describes the record
            before the reset).
        seconds: wall time of the computation (s).
    """

    method: str
    estimate: Estimate
    stamps_ns: np.ndarray
    epoch: int
    stale: bool
    seconds: float

    @property
    def samples(self) -> int:
        """Number of record samples (T+1)."""
        return int(self.stamps_ns.shape[0])

    @property
    def theta(self) -> np.ndarray:
        """``(K,)`` refined θ̂ (m)."""
        return self.estimate.theta

    @property
    def theta_cov(self) -> np.ndarray:
        """``(K, K)`` its covariance (m²)."""
        return self.estimate.theta_cov

    @property
    def states(self) -> np.ndarray:
        """``(T+1, 2)`` refined positions (m)."""
        return self.estimate.states

    @property
    def states_cov(self) -> np.ndarray:
        """``(T+1, 2, 2)`` per-pose covariances (m²)."""
        return self.estimate.state_marginals()

    def summary(self) -> str:
        """``"method=…, pairs=…, iterations=…, converged=…, seconds=…"`` (plus a stale note),
        with ``stop=…`` before the seconds when the estimate says why its iteration ended
        (the local refinement: ``converged``, ``line_search``, ``max_iterations``)."""
        est = self.estimate
        stop = getattr(est, 'stop', '')
        text = (f'method={self.method}, pairs={self.samples}, iterations={est.iterations}, '
                f'converged={est.converged}, ' + (f'stop={stop}, ' if stop else '')
                + f'seconds={self.seconds:.3f}')
        if self.stale:
            text += ' (stale: the estimator was reset while refining)'
        return text


class RefineJob:
    """A refinement whose inputs are already copied, tied to the mapper's busy flag.

    Created by :meth:`OnlineMapper.begin_refine`, which marks the mapper busy until
    :meth:`run` or :meth:`complete` finishes or :meth:`cancel` is called (one of them must be
    called). :meth:`run` computes here (any thread); a worker process computes
    :attr:`task` elsewhere and hands the estimate to :meth:`complete`.

    Args:
        task: the refinement's inputs.
        epoch: the mapper epoch the window belongs to.
        current_epoch: returns the mapper's epoch now (a different one marks the result stale).
        release: releases the mapper's busy flag.
    """

    def __init__(self, task: RefineTask, epoch: int, *, current_epoch: Callable[[], int],
                 release: Callable[[], None]) -> None:
        self.task = task
        self.epoch = epoch
        self._current_epoch = current_epoch
        self._release = release
        self._done = False

    @property
    def record(self) -> Record:
        """The window's record."""
        return self.task.record

    @property
    def stamps_ns(self) -> np.ndarray:
        """Its depth stamps (ns)."""
        return self.task.stamps_ns

    def run(self, should_stop: Callable[[], bool] | None = None) -> RefineResult:
        """Run the refinement (:func:`run_task`) here and release the mapper.

        Raises:
            EstimatorError: the record is numerically degenerate, or the run was cancelled
                (:class:`~wiener_mapping.batch.smoother.RefineCancelled`).
            ValidationError: the window's priors are invalid.
        """
        if self._done:
            msg = 'RefineJob.run: this job has already finished'
            raise WienerMappingError(msg)
        try:
            est, seconds = run_task(self.task, should_stop)
        finally:
            self.cancel()
        return self.complete(est, seconds)

    def complete(self, estimate: Estimate, seconds: float) -> RefineResult:
        """The result of an estimate computed for :attr:`task` (releases the mapper)."""
        self.cancel()
        stale = self._current_epoch() != self.epoch
        return RefineResult(self.task.method, estimate, self.task.stamps_ns, self.epoch, stale,
                            seconds)

    def cancel(self) -> None:
        """Release the mapper's busy flag without a result (idempotent)."""
        if not self._done:
            self._done = True
            self._release()


def make_task(window: WindowCopy, prior: GaussianPrior, current: GaussianPrior,
              config: MapperConfig,
              local_map: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None) -> RefineTask:
    """The task of a window copy: priors from its first sample, the initialization from the
    filtered path and the filter's current θ, settings from ``config``.

    ``local_map``: for the local map model, whose filter summaries hold only the active
    tiles, ``(prior mean (K,), prior variances (K,), current θ̂ (K,))`` of every feature.
    """
    sat = config.innovation_saturation if config.innovation_saturation > 0 else None
    if local_map is not None:
        mean, var, now = (np.array(a, dtype=np.float64) for a in local_map)
        return RefineTask(
            method=config.refine_method, model=config.basis, record=window_record(window),
            stamps_ns=window.stamps_ns, x0_mean=np.array(prior.position),
            x0_cov=np.array(prior.position_cov), theta_mean=mean, theta_cov=var,
            process_noise=config.process_noise_matrix, initial_states=window.positions,
            initial_states_cov=window.position_covs, initial_theta=now, initial_theta_cov=var,
            saturation=sat, epsilon=config.refine_epsilon,
            max_iterations=config.refine_max_iterations,
            residual_std=config.refine_residual_std or config.residual_std,
            residual_length=config.residual_length, soundings=window.soundings())
    return RefineTask(
        method=config.refine_method, model=config.basis, record=window_record(window),
        stamps_ns=window.stamps_ns, x0_mean=np.array(prior.position),
        x0_cov=np.array(prior.position_cov), theta_mean=np.array(prior.theta),
        theta_cov=np.array(prior.theta_cov), process_noise=config.process_noise_matrix,
        initial_states=window.positions, initial_states_cov=window.position_covs,
        initial_theta=np.array(current.theta), initial_theta_cov=np.array(current.theta_cov),
        saturation=sat, epsilon=config.refine_epsilon,
        max_iterations=config.refine_max_iterations)


__all__ = ['DROP_FRACTION', 'DUAL_MAX_SAMPLES', 'REFINE_METHODS', 'Estimate', 'GaussianPrior',
           'RefineJob', 'RefineResult', 'RefineTask', 'RefineUnavailable', 'RefineWindow',
           'WindowCopy', 'make_task', 'run_task', 'window_record']
