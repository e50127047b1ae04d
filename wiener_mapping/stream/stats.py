"""Counters, health figures and log events of the online pipeline.

Policies
--------
* Every offered message is counted (``received``); every rejection per stream and reason
  (all reasons present, zeros included); every processed pair by its status: ``accepted``,
  ``outlier`` (the filter's innovation gate), ``numerical`` (undone by the numerical guard) or
  ``shed`` (time update only, under overload).
* ``consecutive_outliers`` counts gated pairs since the last accepted one: a long run means the
  gate locks the estimate out (e.g. a wrong ``initial_position``).
* ``innovation_rms`` is the RMS of the last ``innovation_window`` finite normalized innovations.
* Events are for log lines: each rejection reason and the velocity gap are reported on their
  first occurrence only (later ones are only counted); resets and numerical failures every
  time. At most :data:`EVENTS_MAX` events wait for :meth:`Counters.pop_events`.
* A reset clears the innovation window and the outlier run, and starts a new ``epoch``; the
  counters themselves survive it.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass
from typing import Final

import numpy as np

from wiener_mapping.stream.health import Health
from wiener_mapping.stream.inputs import REJECTIONS, STREAMS

#: Events kept until they are popped; older ones are dropped.
EVENTS_MAX: Final = 100


@dataclass(frozen=True)
class MapperEvent:
    """Something worth a log line: ``kind`` is ``'reset'``, ``'rejected'``, ``'velocity_gap'``,
    ``'velocity_timeout'``, ``'time_jump'``, ``'numerical'``, ``'relocalizing'``,
    ``'relocalized'`` or ``'set_pose'``; rejections and gaps are reported on their first
    occurrence only."""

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
        shed: pairs processed with the time update only (an overloaded node).
        relocalizations: relocalizations started (stream.recovery).
        pose_resets: positions set from outside (``set_pose``).
        recentres: re-centrings on the companion cloud's main mode (docs/health.md §5.14).
        health: the health assessment (stream.health), None if not computed.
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
    shed: int = 0
    relocalizations: int = 0
    pose_resets: int = 0
    recentres: int = 0
    health: Health | None = None


class Counters:
    """The pipeline's mutable counters; :meth:`snapshot` gives a :class:`MapperStats`.

    Args:
        innovation_window: number of recent normalized innovations in ``innovation_rms``.

    Not thread-safe: the mapper calls it under its lock.
    """

    def __init__(self, innovation_window: int = 50) -> None:
        self.received = [0, 0]
        self.rejected = [dict.fromkeys(reasons, 0) for reasons in REJECTIONS]
        self.updates = 0
        self.accepted = 0
        self.outliers = 0
        self.consecutive_outliers = 0
        self.numerical = 0
        self.velocity_gaps = 0
        self.resets = 0
        self.epoch = 0
        self.last_reset_reason = ''
        self.filter_seconds = 0.0
        self.shed = 0
        self.relocalizations = 0
        self.pose_resets = 0
        self.recentres = 0
        self._nis: deque[float] = deque(maxlen=innovation_window)
        self._events: deque[MapperEvent] = deque(maxlen=EVENTS_MAX)
        self._reported: set[tuple[str, str]] = set()

    def event(self, kind: str, message: str, once_key: tuple[str, str] | None = None) -> None:
        """Queue an event; with ``once_key``, only the first event of that key is queued."""
        if once_key is not None:
            if once_key in self._reported:
                return
            self._reported.add(once_key)
        self._events.append(MapperEvent(kind, message))

    def pop_events(self) -> list[MapperEvent]:
        """Return and forget the queued events."""
        events = list(self._events)
        self._events.clear()
        return events

    def reject(self, stream: int, reason: str, stamp_ns: int) -> None:
        """Count a rejected message (its first rejection for ``reason`` also gives an event)."""
        self.rejected[stream][reason] += 1
        name = STREAMS[stream]
        self.event('rejected', f'{name} message rejected ({reason}, stamp {stamp_ns} ns); '
                   'further rejections are only counted', (name, reason))

    def count_reset(self, reason: str) -> None:
        """Count a reset: a new epoch, an empty innovation window, no outlier run."""
        self._nis.clear()
        self.consecutive_outliers = 0
        self.resets += 1
        self.epoch += 1
        self.last_reset_reason = reason
        self.event('reset', reason)

    def count_update(self, status: str, normalized_innovation: float) -> None:
        """Count a processed pair by ``status`` and keep its normalized innovation if finite."""
        if status == 'accepted':
            self.accepted += 1
            self.consecutive_outliers = 0
        elif status == 'outlier':
            self.outliers += 1
            self.consecutive_outliers += 1
        elif status == 'shed':
            self.shed += 1
        self.updates += 1
        if math.isfinite(normalized_innovation):
            self._nis.append(normalized_innovation)

    def innovation_rms(self) -> float:
        """RMS of the normalized innovations in the window (NaN when it is empty)."""
        nis = np.asarray(self._nis)
        return float(np.sqrt(np.mean(nis ** 2))) if nis.size else math.nan

    def snapshot(self, *, sync_drops: dict[str, dict[str, int]], theta_cov_trace: float,
                 position_cov_trace: float, record_samples: int, refine_running: bool,
                 last_stamp: list[int | None], health: Health | None = None) -> MapperStats:
        """The counters with the figures other parts hold, as one :class:`MapperStats`."""
        return MapperStats(
            received=dict(zip(STREAMS, self.received)),
            rejected={s: dict(r) for s, r in zip(STREAMS, self.rejected)},
            sync_drops=sync_drops,
            updates=self.updates, accepted=self.accepted, outliers=self.outliers,
            consecutive_outliers=self.consecutive_outliers,
            numerical=self.numerical, velocity_gaps=self.velocity_gaps, resets=self.resets,
            last_reset_reason=self.last_reset_reason,
            innovation_rms=self.innovation_rms(),
            theta_cov_trace=theta_cov_trace, position_cov_trace=position_cov_trace,
            record_samples=record_samples, refine_running=refine_running,
            epoch=self.epoch, last_stamp_ns=dict(zip(STREAMS, last_stamp)),
            filter_seconds=self.filter_seconds, shed=self.shed,
            relocalizations=self.relocalizations, pose_resets=self.pose_resets,
            recentres=self.recentres, health=health)


__all__ = ['EVENTS_MAX', 'Counters', 'MapperEvent', 'MapperStats']
