"""The refine window: the last accepted pairs as a record for the batch dual estimator.

Policies
--------
* **Window.** The last ``refine_max_samples`` accepted pairs are kept, each with the filter's
  predicted state at it (an object the mapper passes in and converts back when a refinement
  starts; this module does not look inside it).
* **Carry.** A pair that is not accepted (an outlier, or an update undone by the numerical
  guard) is not a record sample, but the vehicle still moved: its displacement and step length
  are carried into the next accepted sample.
* **Velocity gaps.** A position-covariance inflation ``v`` (m², a velocity gap) enters the
  record as extra step length ``v / (tr(Q)/2)`` seconds, so that the dual estimator's process
  noise ``Q·dt`` carries the same extra variance.
* **Start.** The window's first sample supplies the priors: the filter's predicted position
  ``N(m⁻, P⁻)`` and its ``(θ̂, Σθ)`` there (for a window that starts at the first pair these are
  the configured priors). Its displacement and step length are therefore zero in the record:
  nothing happens "before" it.
* **One at a time.** :meth:`RefineWindow.begin` copies the window and marks it busy until
  :meth:`RefineWindow.finish`; a second refinement meanwhile is refused (``'busy'``), as is one
  with fewer than ``refine_min_samples`` pairs (``'too_few_samples'``). :class:`RefineJob` runs
  the dual estimator (docs/model.md §4) on the copy, so updates continue meanwhile.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np

from wiener_mapping.batch.dual_estimator import DualResult, dual_estimate
from wiener_mapping.errors import ValidationError, WienerMappingError
from wiener_mapping.record import Record
from wiener_mapping.validation import as_int, as_real

if TYPE_CHECKING:
    from wiener_mapping.stream.config import MapperConfig


class RefineUnavailable(WienerMappingError):
    """A refinement cannot start now; :attr:`reason` is ``'busy'`` or ``'too_few_samples'``."""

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


@dataclass(frozen=True)
class WindowSample:
    """One accepted pair of the refine window.

    Attributes:
        stamp_ns: depth stamp (ns).
        displacement: displacement since the previous window sample, metres.
        dt: step length since the previous window sample, seconds (gap inflation included).
        depth: measured depth, metres.
        variance: its variance, m².
        prior: the filter's predicted state at this pair, as the mapper stored it.
    """

    stamp_ns: int
    displacement: tuple[float, float]
    dt: float
    depth: float
    variance: float
    prior: object


class RefineWindow:
    """The window of accepted pairs, the carry over the others, and the busy flag.

    Args:
        max_samples: window length (pairs, ≥ 2).
        min_samples: fewest pairs a refinement accepts (≥ 2, ≤ ``max_samples``).
        noise_rate: ``tr(Q)/2`` in m²/s, the isotropic process-noise density that turns a
            variance inflation into step length (0: inflations are not carried).

    Not thread-safe: the mapper calls it under its lock.
    """

    def __init__(self, max_samples: int, min_samples: int, noise_rate: float) -> None:
        self.max_samples = as_int(max_samples, 'refine_max_samples', 2)
        self.min_samples = as_int(min_samples, 'refine_min_samples', 2, self.max_samples)
        self._rate = as_real(noise_rate, 'noise_rate', minimum=0.0, unit='m^2/s')
        self._samples: deque[WindowSample] = deque(maxlen=self.max_samples)
        self._carry_x = 0.0
        self._carry_y = 0.0
        self._carry_dt = 0.0
        self._busy = False

    def __len__(self) -> int:
        return len(self._samples)

    @property
    def busy(self) -> bool:
        """Whether a refinement holds the window (between :meth:`begin` and :meth:`finish`)."""
        return self._busy

    def add(self, stamp_ns: int, displacement: np.ndarray, dt: float, extra_variance: float,
            depth: float, variance: float, prior: object, accepted: bool) -> None:
        """Account for one processed pair.

        Args:
            stamp_ns: its depth stamp (ns).
            displacement: ``(2,)`` displacement of its step, metres.
            dt: its step length, seconds.
            extra_variance: position-covariance inflation applied in the step, m².
            depth, variance: the measurement (m, m²).
            prior: the filter's predicted state at the pair (stored as given).
            accepted: whether the measurement update was applied; if not, the step is carried.
        """
        rate = self._rate
        self._carry_dt += dt + (extra_variance / rate if rate > 0.0 else 0.0)
        dx, dy = displacement.tolist()
        if accepted:
            self._samples.append(WindowSample(stamp_ns, (self._carry_x + dx, self._carry_y + dy),
                                              self._carry_dt, depth, variance, prior))
            self._carry_x = self._carry_y = self._carry_dt = 0.0
        else:
            self._carry_x += dx
            self._carry_y += dy

    def clear(self) -> None:
        """Drop every sample and the carry (a reset); a running refinement keeps the flag."""
        self._samples.clear()
        self._carry_x = self._carry_y = self._carry_dt = 0.0

    def begin(self) -> list[WindowSample]:
        """Copy the window and mark it busy.

        Raises:
            RefineUnavailable: busy, or fewer than ``min_samples`` pairs.
        """
        if self._busy:
            msg = 'a refinement is already running; try again when it has finished'
            raise RefineUnavailable('busy', msg)
        n = len(self._samples)
        if n < self.min_samples:
            msg = f'too few samples: {n} buffered, refine_min_samples is {self.min_samples}'
            raise RefineUnavailable('too_few_samples', msg)
        self._busy = True
        return list(self._samples)

    def finish(self) -> None:
        """Release the busy flag."""
        self._busy = False


def window_record(samples: Sequence[WindowSample]) -> tuple[Record, np.ndarray]:
    """The record of ``samples`` (first step zeroed: its prior is the start) and their stamps."""
    if not samples:
        msg = 'samples: the refine window is empty'
        raise ValidationError(msg)
    disp = np.array([s.displacement for s in samples], dtype=float)
    dts = np.array([s.dt for s in samples], dtype=float)
    # The window's first sample carries its prior, so nothing happens "before" it.
    disp[0] = 0.0
    dts[0] = 0.0
    record = Record.create(disp, dts, [s.depth for s in samples], [s.variance for s in samples])
    stamps = np.array([s.stamp_ns for s in samples], dtype=np.int64)
    return record, stamps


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


class RefineJob:
    """A refinement whose inputs are already copied; :meth:`run` may be called from any thread.

    Created by :meth:`OnlineMapper.begin_refine`, which marks the mapper busy until :meth:`run`
    finishes or :meth:`cancel` is called (exactly one of them must be called).

    Args:
        record: the window's record.
        stamps_ns: its depth stamps (ns).
        prior: the priors at the window's first sample.
        epoch: the mapper epoch the window belongs to.
        config: the mapper's configuration (basis, ``Q``, dual-estimator settings).
        current_epoch: returns the mapper's epoch now (a different one marks the result stale).
        release: releases the mapper's busy flag.
    """

    def __init__(self, record: Record, stamps_ns: np.ndarray, prior: GaussianPrior, epoch: int,
                 config: MapperConfig, *, current_epoch: Callable[[], int],
                 release: Callable[[], None]) -> None:
        self.record = record
        self.stamps_ns = stamps_ns
        self.prior = prior
        self.epoch = epoch
        self._config = config
        self._current_epoch = current_epoch
        self._release = release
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
        cfg = self._config
        try:
            dual = dual_estimate(cfg.basis, self.record, self.prior.position,
                                 self.prior.position_cov, self.prior.theta, self.prior.theta_cov,
                                 cfg.process_noise_matrix, epsilon=cfg.refine_epsilon,
                                 max_iterations=cfg.refine_max_iterations)
        finally:
            self.cancel()
        stale = self._current_epoch() != self.epoch
        return RefineResult(dual, self.stamps_ns, self.epoch, stale, time.perf_counter() - t0)

    def cancel(self) -> None:
        """Release the mapper's busy flag without running (idempotent)."""
        if not self._done:
            self._done = True
            self._release()


__all__ = ['GaussianPrior', 'RefineJob', 'RefineResult', 'RefineUnavailable', 'RefineWindow',
           'WindowSample', 'window_record']
