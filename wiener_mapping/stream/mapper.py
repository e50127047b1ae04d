"""Online estimation pipeline: stamped velocity and sonar streams in, seabed and position out.

This package is ROS-free (numpy only) so that the ROS node (:mod:`wiener_mapping.ros.estimator_node`)
and offline tools replaying a bag call exactly the same code: the same messages give the same
estimate. The node only converts messages and publishes what :class:`OnlineMapper` returns.

Data flow (docs/model.md §1, §3)::

    add(VelocitySample) / add_velocity(stamp, vx, vy, frame)
        ──> value checks ──> stamp gate ──> order checks ──┬─> velocity buffer (by stamp)
                                                           └─> ApproximateTimeMatcher input 0
    add(DepthSample) / add_depth(stamp, range, var, ...)
    add(PingSample) / add_ping(ping)        (a multibeam ping: its beams, offsets, variances)
        ──> value checks ──> stamp gate ──> order checks ───> ApproximateTimeMatcher input 1
    matched (velocity, depth) pair ──> displacement = ∫ v dt since the previous pair
                                   ──> filter (or hypothesis bank) predict + update, guard
                                   ──> kept pairs, refine window, health, statistics, path
                                   ──> relocalization trigger, EstimateUpdate

Where each policy lives
-----------------------
* :mod:`~wiener_mapping.stream.inputs`: rejections (zero stamp, frame, non-finite,
  implausible speed or acceleration, REP-117 ranges, duplicate/stale/backward stamps, stamp
  outliers, with the reason tables), the stamp gate that holds far stamps until a consistent
  run confirms a jump, and which variance a reading gets.
* :mod:`~wiener_mapping.stream.matcher`: pairing by header stamp (``sync_slop``,
  ``sync_queue_size``, minimum periods ``velocity_min_period``/``depth_min_period`` so that a
  complete pair is released without waiting for the next message). A depth with no velocity
  within the slop is dropped by the matcher (counted under ``sync_drops``). Velocity samples
  that are not part of a pair show up as ``sync_drops.velocity.unmatched`` but are **not lost**:
  every accepted velocity sample also goes to the velocity buffer and is integrated.
* :mod:`~wiener_mapping.stream.integration`: the time of a pair and its step, the integration
  rules (``velocity_integration``), the longest velocity gap, the buffer trimming.
* :mod:`~wiener_mapping.stream.refine_window`: the window of accepted pairs, the carry over the
  others, the busy flag, the record and priors of a refinement.
* :mod:`~wiener_mapping.stream.stats`: counters and log events.
* :mod:`~wiener_mapping.stream.health`: the health statistics and levels (docs/health.md).
* :mod:`~wiener_mapping.stream.recovery`: the kept pairs and the bank of position hypotheses
  of a relocalization.
* :mod:`~wiener_mapping.stream.config`: the configuration and its validation.

In this module:

* **Start.** The first pair (and the first after a reset) initializes the filter: the prior
  ``N(initial_position, initial_covariance)`` applies to that first measurement
  (docs/model.md §3 "Start").
* **Velocity gap.** If the longest interval without a velocity sample in a step exceeds
  ``max_velocity_gap`` seconds, the pair is still used (the vehicle moved; skipping it would not
  remove the unknown displacement), the gap is bridged with the mean of the neighbouring
  velocities, counted, and the position covariance is inflated by
  ``velocity_gap_variance · gap²`` (m², isotropic): a velocity error of standard deviation
  √velocity_gap_variance held over the gap.
* **No velocity.** A depth more than ``velocity_timeout`` seconds ahead of the newest velocity
  sample is processed without one: the last velocity holds for at most ``max_velocity_gap``
  past its stamp, the position covariance grows with the time without velocity, and the health
  check reports the silence (:meth:`OnlineMapper._process_without_velocity`).
* **Outliers.** The filter's innovation gate (``innovation_gate`` standard deviations, 0
  disables) skips the measurement update; the time update still applies, the pair counts as an
  outlier, and its displacement is carried into the next record sample.
* **Numerical guard.** After every update the estimate must be finite and both covariances
  symmetric positive definite; otherwise (not expected) the previous state is restored, only the
  time update is applied, and ``numerical`` is counted.
* **Relocalization.** When the share of gated depths in the health window reaches
  ``recovery_trigger``, a bank of position hypotheses is seeded at the oldest kept pair and the
  kept pairs are replayed (:mod:`~wiener_mapping.stream.recovery`); while it runs, outputs are
  its best hypothesis with the covariance of the whole bank.
  The bank weighs each hypothesis with a scalar depth per pair: for a multibeam ping that is
  its beam nearest to nadir (the one the kept pairs and the refine window hold), so while a
  relocalization runs the other beams of a ping are not used; once the bank collapses, pings
  update the filter with all their beams again. The local map model (one survey at a time,
  no batch of hypotheses) is not relocalized.
* **Companion cloud** (``companion_particles`` > 0, joint filter; docs/health.md §5.14). A
  cloud of position particles moves with every pair's displacement and process noise and is
  weighed by its depth (a ping's nadir beam) against the filter's current map
  (:mod:`~wiener_mapping.filters.cloud`). Every ``CLOUD_TEST_EVERY`` pairs, outside a
  relocalization, the filter's position is tested against the cloud's main mode; when it has
  left it the filter is re-centred there, θ and Σθ kept, the kept pairs dropped, counted
  (``recentres``, also under ``relocalizations``) and reported as a relocalization's jump
  (ERROR above ``health_jump_error``).
* **Multibeam pings.** A ping is paired like a reading and updates the filter with all its
  beams at once (``update_points``); the refine window keeps the beams the gate accepted (at
  most ``refine_ping_beams``, docs/refinement.md §11) besides its nadir beam (the global
  models' refinements and the kept pairs use that one), and the counted normalized
  innovation is the RMS over its beams.
* **Velocity noise.** A velocity sample's own noise density (``add_velocity(variance=)``,
  e.g. a DVL's covariance) adds ``Σ q_k h_k`` to the position covariance of the step
  (:meth:`~wiener_mapping.stream.integration.VelocityIntegrator.noise_variance`).
* **New epoch.** A backward time jump confirmed on both streams (the stamp gate) drops the
  queued data and re-initializes the position at ``initial_position`` with
  ``reset_position_variance``, keeping θ and Σθ; a relocalization starts with the first pair.
  ``resets`` counts it and :attr:`MapperStats.last_reset_reason` says why.
* **Reset.** :meth:`OnlineMapper.reset` returns everything, the map included, to the initial
  prior.
* **Set pose.** :meth:`OnlineMapper.set_pose` replaces the position (an operator or a USBL
  fix), keeping the map.

Thread safety: every public method may be called from any thread; one internal lock serializes
them. The stream inputs are meant to come from one thread (the ROS executor thread).
"""

from __future__ import annotations

import itertools
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Final, cast

import numpy as np
from scipy.spatial import cKDTree

from wiener_mapping.errors import ValidationError
from wiener_mapping.filters import FilterPrior, Gaussian, OnlineFilter, UpdateInfo, make_filter
from wiener_mapping.filters.bank import BankState, JointBankFilter
from wiener_mapping.filters.cloud import CloudMode, PositionCloud
from wiener_mapping.filters.local import LocalJointFilter, LocalState
from wiener_mapping.models.base import MapModel
from wiener_mapping.models.hilbert import HilbertGP
from wiener_mapping.models.local import LocalBasis
from wiener_mapping.stream.config import (DEFAULT_PRIOR_LOWER, DEFAULT_PRIOR_UPPER, FILTERS,
                                          MapperConfig)
from wiener_mapping.stream.health import Health, HealthMonitor
from wiener_mapping.stream.inputs import (DEPTH, DEPTH_REJECTIONS, STREAMS, VELOCITY,
                                          VELOCITY_REJECTIONS, InputChecks, StampGate,
                                          depth_variance)
from wiener_mapping.stream.integration import (INTEGRATION_RULES, NS_PER_S, VELOCITY_BUFFER_MAX,
                                               VelocityIntegrator)
from wiener_mapping.stream.guard import healthy
from wiener_mapping.stream.recovery import History, HypothesisBank, PairRecord
from wiener_mapping.stream.matcher import ApproximateTimeMatcher
from wiener_mapping.stream.refine_window import (GaussianPrior, RefineJob, RefineResult,
                                                 RefineUnavailable, RefineWindow, make_task)
from wiener_mapping.stream.samples import DepthSample, PingSample, VelocitySample
from wiener_mapping.stream.stats import Counters, MapperEvent, MapperStats
from wiener_mapping.validation import as_covariance_values, as_float_array, as_int, as_real

_VEL: Final = VELOCITY
_DEP: Final = DEPTH


@dataclass(frozen=True, eq=False)
class EstimateUpdate:
    """The estimate after one processed pair: copies that share no memory with the filter
    state, so a consumer may keep every record (docs/architecture.md, *Update records*).

    Σθ is the only large part (``K²`` floats: 1.1 MB for K = 378); a record carries it only
    when the mapper was built with ``theta_cov_in_updates=True`` (the node and the offline
    mapper, which publish ``~/theta_covariance`` at every update), else it is None and the
    current Σθ is :attr:`OnlineMapper.state`'s.

    Attributes:
        stamp_ns: depth stamp of the pair (ns); outputs are stamped with it.
        theta: ``(K,)`` θ̂ in metres.
        theta_cov: ``(K, K)`` Σθ in m², or None (above).
        position: ``(2,)`` position estimate, metres (map frame).
        position_cov: ``(2, 2)`` its covariance, m².
        innovation: ``e = y - μφᵀθ̂`` in metres.
        innovation_var: ``s`` in m².
        normalized_innovation: ``e / √s``.
        accepted: whether the measurement update was applied.
        status: ``'accepted'``, ``'outlier'`` (gated), ``'numerical'`` (update undone) or
            ``'shed'`` (time update only, under overload; the depth still joins the refine
            window).
        displacement: ``(2,)`` integrated displacement of this step, metres.
        dt: step length in seconds.
        velocity_gap: longest interval without velocity samples in this step, seconds.
        hypotheses: position hypotheses the estimate is the best of during a relocalization,
            else the components of a Gaussian-sum filter (docs/bank.md; 1 for one Gaussian).
        theta_index: None when ``theta`` is every coefficient; for the local map model the
            indices (into the model's θ) of the active coefficients that ``theta`` and
            ``theta_cov`` hold (docs/real_seabed.md §5).
    """

    stamp_ns: int
    theta: np.ndarray
    theta_cov: np.ndarray | None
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
    hypotheses: int = 1
    theta_index: np.ndarray | None = None


@dataclass(frozen=True, eq=False)
class SeabedGrid:
    """The seabed estimate on a regular grid (flattened, row-major in y then x).

    Attributes:
        x, y: ``(n,)`` grid coordinates, metres (map frame).
        depth: ``(n,)`` ``h_θ̂(x)`` in metres (positive down, as the sonar measures it).
        depth_std: ``(n,)`` ``√(φᵀ Σθ φ)``, metres: parameter uncertainty at a known position.
        resolution: grid spacing actually used, metres.
        observed: ``(n,)`` whether the survey informed the depth there. For the fourier
            model (its coefficients are global): a sounding fell within ``resolution`` of the
            point (the filtered path grown by the widest multibeam footprint seen). For the
            seabed models (hsgp, local): inside ``map_bounds`` with ``depth_std`` below
            :data:`OBSERVED_STD_FRACTION` of the unobserved std (the relief at its prior plus
            the learned d0's variance). None if unknown.
        prior_std: the median unobserved standard deviation of the depth (m; hsgp, local),
            else None.
    """

    x: np.ndarray
    y: np.ndarray
    depth: np.ndarray
    depth_std: np.ndarray
    resolution: float
    observed: np.ndarray | None = None
    prior_std: float | None = None


#: A grid point counts as observed when its depth std is below this fraction of the prior's
#: (the data explain at least 1 − 0.8² = 36 % of the prior variance there).
OBSERVED_STD_FRACTION: Final = 0.8
#: The companion cloud's mode is tested every this many pairs (a slide of a lattice period
#: takes tens of seconds, docs/health.md §5.7; the mode search costs more than the update).
CLOUD_TEST_EVERY: Final = 5
#: Added to the mode's covariance when the filter is re-centred on it (m², per axis).
CLOUD_COV_FLOOR: Final = 1e-6


class OnlineMapper:
    """The online estimation pipeline (see the module docstring for every policy).

    Args:
        config: a validated :class:`MapperConfig`.
        map_prior: ``(mean, covariance)`` of θ replacing the configured prior.
        theta_cov_in_updates: whether every :class:`EstimateUpdate` carries a copy of Σθ (for
            a consumer that publishes it; a consumer that keeps the records leaves it off).

    Example::

        mapper = OnlineMapper(MapperConfig(velocity_frame='map'))
        mapper.add(VelocitySample(stamp_ns, 1.2, 0.0, 'map'))
        for update in mapper.add(DepthSample(stamp_ns, 40.3, 0.01, 0.5, 200.0, 'sonar')):
            print(update.position, update.theta[0])
    """

    def __init__(self, config: MapperConfig, *,
                 map_prior: tuple[np.ndarray, np.ndarray] | None = None,
                 theta_cov_in_updates: bool = False) -> None:
        if not isinstance(config, MapperConfig):
            msg = f'config: expected a MapperConfig, got {type(config).__name__}'
            raise ValidationError(msg)
        self.config = config
        self.theta_cov_in_updates = bool(theta_cov_in_updates)
        self.basis = config.basis
        self.model = config.model
        k = config.model.size
        if map_prior is None:
            self._map_prior = config.theta_prior
        else:
            mean = as_float_array(map_prior[0], 'map_prior mean', shape=(k,))
            cov = as_float_array(map_prior[1], 'map_prior covariance', ndim=None)
            if cov.shape not in ((k,), (k, k)):
                msg = f'map_prior covariance: expected ({k},) or ({k}, {k}), got {cov.shape}'
                raise ValidationError(msg)
            self._map_prior = (mean, cov)
        self._lock = threading.Lock()
        self._stats = Counters(config.innovation_window)
        self._inputs = InputChecks(config.velocity_frame, config.depth_frame,
                                   config.max_speed, config.max_acceleration)
        self._gate = StampGate(config.time_jump_threshold, config.time_jump_confirm)
        self._integrator = VelocityIntegrator(config.velocity_integration,
                                              bridge_gap=config.max_velocity_gap)
        self._matcher = _make_matcher(config)
        self._window = RefineWindow(config.refine_max_samples, config.refine_min_samples,
                                    float(np.trace(config.process_noise_matrix)) / 2.0,
                                    config.refine_ping_beams)
        # the beams of the last ping update the gate accepted (the refine window keeps them)
        self._ping_accepted: np.ndarray | None = None
        self._filter, self._state = self._new_filter()
        self._summary: Gaussian = self._filter.summary(self._state)
        self._path: deque[tuple[int, float, float]] = deque(maxlen=config.path_max_poses)
        self._health = HealthMonitor(config.health_thresholds)
        self._recovery = config.recovery_settings
        # a bank of particle filters would multiply their cost; their particles already
        # hold competing positions (stream.recovery)
        # nor of the local filter, which runs one survey at a time (no batch axis)
        # (a Gaussian sum relocalizes through its components' joint filter, docs/bank.md §5)
        self._can_recover = (self._recovery.enabled and not self._filter.stochastic
                             and not isinstance(self._filter, LocalJointFilter))
        # the last pairs: their displacements move a late set_pose fix; their predicted
        # states (each with the active map's covariance: 110 MB over 250 pairs of the local
        # filter on the 60 m box, bench/update_memory.py) are the rewind of a relocalization
        # and are kept only when this filter can relocalize
        self._history = History(self._recovery.rewind + 1)
        self._bank: HypothesisBank | None = None
        self._since_seed = self._recovery.cooldown
        self._seed_next: np.ndarray | None = None     # grid half-width for the next pair
        self._bank_forced = False
        #: Largest horizontal distance of a sounding from the vehicle so far (m).
        self._swath = 0.0
        self._cloud = self._new_cloud()
        self._start_cloud(self._summary.position, self._summary.position_cov)

    # Counters the filter step of _process_pair updates; they are kept in self._stats.
    @property
    def _gaps(self) -> int:
        return self._stats.velocity_gaps

    @_gaps.setter
    def _gaps(self, value: int) -> None:
        self._stats.velocity_gaps = value

    @property
    def _numerical(self) -> int:
        return self._stats.numerical

    @_numerical.setter
    def _numerical(self, value: int) -> None:
        self._stats.numerical = value

    @property
    def _filter_seconds(self) -> float:
        return self._stats.filter_seconds

    @_filter_seconds.setter
    def _filter_seconds(self, value: float) -> None:
        self._stats.filter_seconds = value


    def add(self, sample: VelocitySample | DepthSample | PingSample, *,
            shed: bool = False) -> list[EstimateUpdate]:
        """Offer one typed sample (:mod:`wiener_mapping.stream.samples`).

        The same as :meth:`add_velocity` / :meth:`add_depth` / :meth:`add_ping` with the
        sample's fields (``shed``: as for :meth:`add_depth`; ignored for a velocity).

        Returns:
            The updates this sample released (usually none or one).

        Raises:
            ValidationError: ``sample`` is neither a :class:`VelocitySample` nor a
                :class:`DepthSample`.
        """
        if isinstance(sample, VelocitySample):
            return self.add_velocity(*sample)
        if isinstance(sample, DepthSample):
            return self.add_depth(*sample, shed=shed)
        if isinstance(sample, PingSample):
            return self.add_ping(sample, shed=shed)
        msg = ('sample: expected a VelocitySample, a DepthSample or a PingSample, got '
               f'{type(sample).__name__}')
        raise ValidationError(msg)

    def add_velocity(self, stamp_ns: int, vx: float, vy: float, frame_id: str = '',
                     variance: float = 0.0) -> list[EstimateUpdate]:
        """Offer one planar velocity sample.

        Args:
            stamp_ns: header stamp (ns).
            vx, vy: velocity in m/s, in a frame aligned with the map frame (ENU, REP-103).
            frame_id: header frame id (checked against ``velocity_frame``).
            variance: extra process-noise density while the sample holds (m²/s per axis, ≥ 0;
                a non-finite or negative value counts as 0), added to the position covariance
                as the sample is integrated (:mod:`wiener_mapping.stream.integration`).

        Returns:
            The updates this sample released (usually none or one).
        """
        stamp = int(stamp_ns)
        vx, vy = float(vx), float(vy)
        var = float(variance)
        if not (var > 0.0 and math.isfinite(var)):
            var = 0.0
        with self._lock:
            self._stats.received[_VEL] += 1
            reason = self._inputs.check_velocity_value(stamp, vx, vy, frame_id)
            if reason is not None:
                self._stats.reject(_VEL, reason, stamp)
                return []
            return self._gated(_VEL, stamp, (vx, vy, var))

    def add_depth(self, stamp_ns: int, range_m: float, variance: float = 0.0,
                  min_range: float = 0.0, max_range: float = math.inf,
                  frame_id: str = '', *, shed: bool = False) -> list[EstimateUpdate]:
        """Offer one sonar depth reading (the fields of a ``sensor_msgs/Range``).

        Args:
            stamp_ns: header stamp (ns).
            range_m: measured range to the seabed, metres (positive down).
            variance: its variance in m²; 0 (unknown) or invalid uses ``measurement_variance``.
            min_range, max_range: the sensor's valid interval, metres (REP-117).
            frame_id: header frame id (checked against ``depth_frame``).
            shed: process the pair with the time update only (an overloaded node sheds the
                measurement updates, never the velocity integration); the depth still joins
                the refine window and is counted under ``shed``.

        Returns:
            The updates this reading released (usually none or one).
        """
        stamp = int(stamp_ns)
        y = float(range_m)
        var = depth_variance(float(variance), self.config.measurement_variance)
        with self._lock:
            self._stats.received[_DEP] += 1
            reason = self._inputs.check_depth_value(stamp, y, float(min_range),
                                                    float(max_range), frame_id)
            if reason is not None:
                self._stats.reject(_DEP, reason, stamp)
                return []
            return self._gated(_DEP, stamp, (y, var, bool(shed)))

    def _gated(self, stream: int, stamp: int, payload: tuple) -> list[EstimateUpdate]:
        """Pass a checked message through the stamp gate, then into the pipeline."""
        res = self._gate.offer(stream, stamp, payload)
        for s, st in res.outliers:
            self._stats.reject(s, 'time_outlier', st)
        if res.jump == 'backward':
            self._new_epoch(f'time jumped back by {-res.jump_s:.3f} s on both streams: new '
                            'epoch; the map is kept, the position re-initialized')
        elif res.jump == 'forward':
            self._event('time_jump', f'{STREAMS[stream]} stamps jumped {res.jump_s:.3f} s ahead, '
                        f'confirmed by {len(res.released)} messages: a gap in the data')
        out: list[EstimateUpdate] = []
        for s, st, p in res.released:
            out += self._accept(s, st, p)
        return out

    def _accept(self, stream: int, stamp: int, payload: tuple) -> list[EstimateUpdate]:
        """Ordering checks, then the velocity buffer and matcher (module docstring)."""
        last_pair = self._integrator.last_pair_ns
        if stream == _VEL:
            vx, vy, var = payload
            reason = self._inputs.check_velocity(stamp, vx, vy, last_pair)
            if reason is not None:
                self._stats.reject(_VEL, reason, stamp)
                return []
            self._health.observe_input(_VEL, stamp)
            sample = self._integrator.append(stamp, vx, vy, var)
            pairs = self._matcher.add(_VEL, stamp, sample)
        else:
            reason = self._inputs.check_depth(stamp, last_pair)
            if reason is not None:
                self._stats.reject(_DEP, reason, stamp)
                return []
            self._health.observe_input(_DEP, stamp)
            newest = self._inputs.last_stamp[_VEL]
            if (newest is not None and len(self._integrator)
                    and stamp - newest > self.config.velocity_timeout * NS_PER_S):
                return [self._process_without_velocity((stamp, *payload), newest)]
            pairs = self._matcher.add(_DEP, stamp, (stamp, *payload))
        return [self._process_pair(v, d) for v, d in pairs] if pairs else []

    def add_ping(self, ping: PingSample, *, shed: bool = False) -> list[EstimateUpdate]:
        """Offer one multibeam ping (its soundings in the map frame, docs/multibeam.md §1).

        The ping passes the stamp gate and is paired with velocity like a sonar reading and
        updates the filter with all its beams at once
        (:meth:`~wiener_mapping.filters.base.OnlineFilter.update_points`). Non-finite beams are
        dropped; a ping without a finite beam is rejected (``no_valid_beams``), as are the
        value and stamp rejections of a reading. ``shed`` as for :meth:`add_depth`. While a
        relocalization runs, the hypotheses are weighted with the beam nearest to nadir only
        (the one the refine window and the kept pairs hold).

        Returns:
            The updates this ping released (usually none or one).
        """
        stamp = int(ping.stamp_ns)
        y = np.asarray(ping.depths, dtype=float).reshape(-1)
        o = np.asarray(ping.offsets, dtype=float).reshape(-1, 2)
        r = np.asarray(ping.variances, dtype=float).reshape(-1)
        if not (y.shape[0] == o.shape[0] == r.shape[0]):
            msg = (f'ping: depths, offsets and variances differ in length ({y.shape[0]}, '
                   f'{o.shape[0]}, {r.shape[0]})')
            raise ValidationError(msg)
        r = np.where(np.isfinite(r) & (r > 0.0), r, self.config.measurement_variance)
        good = np.isfinite(y) & np.isfinite(o).all(axis=1)
        errors = ping.errors
        with self._lock:
            self._stats.received[_DEP] += 1
            if not good.any():
                self._stats.reject(_DEP, 'no_valid_beams', stamp)
                return []
            if not good.all():
                y, o, r = y[good], o[good], r[good]
                if errors is not None:
                    e = errors  # type: ignore[assignment]
                    errors = type(e)(e.beam_depth[good], e.beam_offset[good],  # type: ignore[attr-defined]
                                     e.shared_depth[good], e.shared_offset[good])  # type: ignore[attr-defined]
            nadir = int(np.argmin(np.einsum('bi,bi->b', o, o)))
            reason = self._inputs.check_depth_value(stamp, abs(float(y[nadir])), 0.0, math.inf,
                                                    ping.frame_id)
            if reason is not None:
                self._stats.reject(_DEP, reason, stamp)
                return []
            return self._gated(_DEP, stamp, (y, r, bool(shed), o, errors))

    def reset(self, reason: str = 'reset requested') -> None:
        """Return to the initial prior and drop all queued data (counted in ``resets``)."""
        with self._lock:
            self._reset(reason)


    @property
    def state(self) -> Gaussian:
        """The Gaussian summary of the current filter state (read-only arrays)."""
        with self._lock:
            return self._summary

    def stats(self) -> MapperStats:
        """A consistent snapshot of all counters and health figures."""
        with self._lock:
            st = self._summary
            drops = self._matcher.drops
            return self._stats.snapshot(
                sync_drops={s: dict(drops[i]) for i, s in enumerate(STREAMS)},
                theta_cov_trace=float(np.trace(st.theta_cov)),
                position_cov_trace=float(np.trace(st.position_cov)),
                record_samples=len(self._window), refine_running=self._window.busy,
                last_stamp=self._inputs.last_stamp, health=self._health.assess())

    def health(self) -> Health:
        """The health assessment of the current estimate (:mod:`wiener_mapping.stream.health`)."""
        with self._lock:
            return self._health.assess()

    def set_pose(self, stamp_ns: int, position: object, covariance: object) -> None:
        """Set the position from outside (an operator or a USBL fix; ``~/set_pose``).

        The map (θ, Σθ) is kept; a running relocalization ends; the position becomes
        ``N(position, covariance)`` at ``stamp_ns``, moved by the displacement integrated since
        then when ``stamp_ns`` lies within the kept pairs (a late fix), and the health windows
        start again. Counted under ``pose_resets``.

        Args:
            stamp_ns: stamp of the fix (ns).
            position: ``(2,)`` m, map frame.
            covariance: ``(2, 2)`` m², positive definite (or 1 or 2 values as for
                ``initial_covariance``).

        Raises:
            ValidationError: a non-finite position or an invalid covariance.
        """
        pos = as_float_array(position, 'position', shape=(2,))
        cov = as_covariance_values(covariance, 'covariance')
        with self._lock:
            moved = self._history.displacement_since(int(stamp_ns))
            if moved is not None:
                pos = pos + moved
            self._bank = None
            self._seed_next = None
            self._state = self._reseat(self._summary, pos, cov)
            self._summary = self._filter.summary(self._state)
            self._start_cloud(pos, cov)
            self._history.clear()
            self._health.reset()
            self._since_seed = self._recovery.cooldown
            self._stats.pose_resets += 1
            self._event('set_pose', f'position set to ({pos[0]:.3f}, {pos[1]:.3f}) m '
                        f'(std {math.sqrt(float(np.max(np.linalg.eigvalsh(cov)))):.3g} m) '
                        f'from a fix stamped {int(stamp_ns)} ns')

    def companion_mode(self) -> CloudMode | None:
        """The companion cloud's main mode now (:meth:`PositionCloud.main_mode` at
        ``companion_mode_radius``), None without a cloud (docs/health.md §5.14)."""
        with self._lock:
            if self._cloud is None:
                return None
            return self._cloud.main_mode(self.config.companion_mode_radius)

    @property
    def epoch(self) -> int:
        """Number of resets so far; a result carrying an older epoch predates the last reset."""
        with self._lock:
            return self._stats.epoch

    def pop_events(self) -> list[MapperEvent]:
        """Return and forget the events since the last call (for logging)."""
        with self._lock:
            return self._stats.pop_events()

    def path(self, max_poses: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Filtered path since the last reset: ``(stamps_ns (n,), positions (n, 2) metres)``.

        Args:
            max_poses: at most this many poses (≥ 2): every k-th of the history, oldest first,
                and always the newest one; None returns the whole history.
        """
        with self._lock:
            n = len(self._path)
            if max_poses is None or n <= max_poses:
                data = list(self._path)
            else:
                step = math.ceil((n - 1) / (max(int(max_poses), 2) - 1))
                data = list(itertools.islice(self._path, 0, n - 1, step))
                data.append(self._path[-1])
        stamps = np.array([p[0] for p in data], dtype=np.int64)
        positions = np.array([(p[1], p[2]) for p in data], dtype=float).reshape(-1, 2)
        return stamps, positions

    def last_update_stamp(self) -> int | None:
        """Stamp (ns) of the newest pose in the path (None before the first update)."""
        with self._lock:
            return self._path[-1][0] if self._path else None

    def hypotheses(self) -> int:
        """Position hypotheses held: a relocalization's, else the components of a
        Gaussian-sum filter (1 for one Gaussian)."""
        with self._lock:
            return self._hypothesis_count()

    def _hypothesis_count(self) -> int:
        """The relocalization's hypotheses, else the Gaussian sum's components, else 1."""
        if self._bank is not None:
            return self._bank.size
        return self._state.size if isinstance(self._state, BankState) else 1

    def update_cost(self, repeats: int = 3) -> float:
        """Wall time (s) of one time and measurement update of the configured filter, the
        best of ``repeats`` on the current state (the node's startup check)."""
        with self._lock:
            state = self._state
            filt = self._filter
            best = math.inf
            y = float(self._summary.theta[0])
            for _ in range(max(int(repeats), 1)):
                t0 = time.perf_counter()
                filt.update(filt.predict(state, np.zeros(2), 0.1), y)
                best = min(best, time.perf_counter() - t0)
            return best

    def seabed_grid(self, resolution: float, margin: float, max_points: int, *,
                    points: np.ndarray | None = None) -> SeabedGrid | None:
        """The current seabed estimate over the surveyed area (None before the first update).

        The area is the bounding box of the filtered path grown by ``margin``; the spacing is
        ``resolution`` (0: a quarter of the map model's finest length scale), coarsened if the
        grid would exceed ``max_points``. ``points`` (``(n, 2)`` m) evaluates those points
        instead (e.g. a benchmark's grid). ``observed`` is described at :class:`SeabedGrid`
        (for the fourier model the swath's edge is an upper bound where the swath narrows).

        Args:
            resolution: grid spacing, metres (≥ 0).
            margin: border around the path, metres (≥ 0).
            max_points: maximum number of grid points (≥ 1).
        """
        res = as_real(resolution, 'resolution', minimum=0.0, unit='m')
        pad = as_real(margin, 'margin', minimum=0.0, unit='m')
        cap = as_int(max_points, 'max_points', 1)
        if res == 0.0:
            res = self.auto_resolution()
        with self._lock:
            if not self._path:
                return None
            xy = np.array([(p[1], p[2]) for p in self._path])
            summary, state, filt = self._summary, self._state, self._filter
            swath = self._swath
        if points is not None:
            pts = as_float_array(points, 'points', shape=(None, 2))
        else:
            pts, res = _grid(xy.min(axis=0) - pad, xy.max(axis=0) + pad, res, cap)
        return self._grid_values(pts, res, summary, state, filt, xy, swath)

    def auto_resolution(self) -> float:
        """A quarter of the map model's finest length scale (m); 0.5 m for the fourier model."""
        model = self.model
        if isinstance(model, LocalBasis):
            return float(math.sqrt(2.0) * model.scale_widths.min() / 4.0)
        if isinstance(model, HilbertGP):
            return float(math.pi / float(np.hypot(*model.omegas[-1])) / 4.0)
        return 0.5

    def _grid_values(self, pts: np.ndarray, res: float, summary: Gaussian, state: object,
                     filt: OnlineFilter, path: np.ndarray, swath: float) -> SeabedGrid:
        model = self.model
        phi = None
        if isinstance(filt, LocalJointFilter):
            mean, var = model.map_moments(pts, filt.map_blocks(state))  # type: ignore[attr-defined,arg-type]
            std = np.sqrt(np.maximum(var, 0.0))
        else:
            phi, mean, std = _linear_depths(model, pts, summary.theta, summary.theta_cov)
        if self.config.map_model == 'fourier':
            return SeabedGrid(pts[:, 0], pts[:, 1], mean, std, res,
                              _near(pts, path, swath + res))
        # unobserved: the relief at its prior, d0 as now learned (it is global)
        d0_var = float(summary.theta_cov[0, 0])
        if isinstance(model, LocalBasis):
            relief = np.full(len(pts), self.config.seabed_relief_std ** 2
                             * model.represented_fraction)
        else:          # the sines are pinned at the box edge: their prior variance per point
            relief = (phi[:, 1:] ** 2) @ model.prior_variance[1:]  # type: ignore[index,attr-defined]
        prior = np.sqrt(d0_var + relief)
        x0, x1, y0, y1 = (float(v) for v in np.asarray(self.config.map_bounds, dtype=float))
        inside = (pts[:, 0] >= x0) & (pts[:, 0] <= x1) & (pts[:, 1] >= y0) & (pts[:, 1] <= y1)
        return SeabedGrid(pts[:, 0], pts[:, 1], mean, std, res,
                          inside & (std < OBSERVED_STD_FRACTION * prior), float(np.median(prior)))

    def begin_refine(self) -> RefineJob:
        """Copy the refine window and mark a refinement as running.

        The job's task starts from the window's first-sample priors, with the filtered path
        and the filter's current θ moments as the first linearization
        (:func:`~wiener_mapping.stream.refine_window.make_task`).

        Raises:
            RefineUnavailable: one is already running (``'busy'``), fewer than
                ``refine_min_samples`` pairs are buffered (``'too_few_samples'``), or the
                window is too long for ``refine_method='dual'`` (``'too_many_samples'``).
        """
        local = self.config.map_model == 'local'
        if local and self.config.refine_method == 'dual':
            msg = ("the local map model has no dual (Algorithm 1) refinement: it needs a global "
                   "basis; use refine_method survey")
            raise RefineUnavailable('not_supported', msg)
        with self._lock:
            window = self._window.begin(self.config.refine_method)
            epoch = self._stats.epoch
            current = self._summary
            # the local filter's summary holds the active tiles only: the whole map's mean
            full = (self._filter.map_mean(self._state)  # type: ignore[attr-defined]
                    if local else None)
        try:
            local_map = None
            if full is not None:
                # the configured prior: a window that starts after a reset does not carry the
                # map learned before it (docs/refinement.md §10)
                mean, var = self._map_prior
                local_map = (mean, var if var.ndim == 1 else np.diagonal(var), full)
            task = make_task(window, self._window_prior(window.prior), current, self.config,
                             local_map)
        except BaseException:
            self._finish_refine()
            raise
        return RefineJob(task, epoch, current_epoch=lambda: self.epoch,
                         release=self._finish_refine)

    def refine(self) -> RefineResult:
        """:meth:`begin_refine` and :meth:`RefineJob.run` in the calling thread."""
        return self.begin_refine().run()

    def _finish_refine(self) -> None:
        with self._lock:
            self._window.finish()

    @staticmethod
    def _window_prior(prior: object) -> GaussianPrior:
        """The refinement's priors from the state stored with a window sample."""
        # _process_pair stores the Gaussian summary of the filter's predicted state.
        return cast(Gaussian, prior)


    def _new_filter(self) -> tuple[OnlineFilter, object]:
        """The configured filter and its initial state (the priors of θ and of the first position)."""
        cfg = self.config
        gate = cfg.innovation_gate if cfg.innovation_gate > 0 else None
        if cfg.filter == 'rbpf':
            # no gate: the particle filter's contaminated likelihood is its outlier model, and a
            # gate on its predictive mixture starves a cloud that has spread out
            options: dict[str, object] = {
                'particles': cfg.rbpf_particles,
                'outlier_probability': cfg.rbpf_outlier_probability, 'seed': cfg.rbpf_seed}
        elif cfg.filter == 'dual_bpf_kf':
            options = {'particles': cfg.dual_bpf_kf_particles}
        elif cfg.filter == 'joint':
            sat = cfg.innovation_saturation if cfg.innovation_saturation > 0 else None
            options = {'gate': gate, 'saturation': sat}
            if cfg.map_model == 'local':
                options.update(residual_std=cfg.residual_std,
                               residual_length=cfg.residual_length,
                               linearization=cfg.map_linearization,
                               jacobian_lag=cfg.jacobian_lag,
                               blur_jacobian=cfg.jacobian_blur,
                               residual_kernel=cfg.residual_kernel,
                               residual_beam_std=cfg.residual_beam_std)
            elif cfg.map_model == 'hsgp' and cfg.unresolved_relief:
                options['unresolved'] = True
        else:
            options = {'gate': gate}
        if cfg.map_model == 'local':     # the joint filter over the tiles near the vehicle
            filt: OnlineFilter = LocalJointFilter(cfg.model, cfg.process_noise_matrix,  # type: ignore[arg-type]
                                                  cfg.measurement_variance, **options)  # type: ignore[arg-type]
        else:
            filt = make_filter(cfg.filter, cfg.model, cfg.process_noise_matrix,
                               cfg.measurement_variance, **options)
            if cfg.filter == 'joint' and cfg.bank_components > 1:
                # a Gaussian sum of joint filters (docs/bank.md), at most as many components
                # as the relocalization's state budget allows hypotheses (docs/health.md §3)
                comps = min(int(cfg.bank_components),
                            cfg.recovery_settings.cap(cfg.model.size))
                filt = JointBankFilter(filt, comps,  # type: ignore[arg-type]
                                       cfg.bank_split_threshold, cfg.bank_prune,
                                       cfg.bank_merge_distance,
                                       cfg.recovery_outlier_probability,
                                       cfg.recovery_outlier_width, cfg.bank_map_ratio,
                                       cfg.bank_publish)
        mean, cov = self._map_prior
        if cov.ndim == 1 and not isinstance(filt, LocalJointFilter):
            cov = np.diag(cov)
        prior = FilterPrior(mean, cov, cfg.initial_position_vector,
                            cfg.initial_covariance_matrix)
        return filt, filt.initial(prior)

    def _event(self, kind: str, message: str, once_key: tuple[str, str] | None = None) -> None:
        self._stats.event(kind, message, once_key)

    def _clear_streams(self) -> None:
        """Drop queued data of every stage (a reset or a new epoch)."""
        self._matcher.reset()
        self._integrator.clear()
        self._window.clear()
        self._path.clear()
        self._swath = 0.0
        self._inputs.reset()
        self._history.clear()
        self._health.reset()
        self._bank = None
        self._seed_next = None
        self._since_seed = self._recovery.cooldown

    def _reset(self, reason: str) -> None:
        self._filter, self._state = self._new_filter()
        self._summary = self._filter.summary(self._state)
        self._start_cloud(self._summary.position, self._summary.position_cov)
        self._gate.reset()
        self._clear_streams()
        self._stats.count_reset(reason)

    def _new_epoch(self, reason: str) -> None:
        """A confirmed backward jump: keep θ and Σθ, re-initialize the position at
        ``initial_position`` with ``reset_position_variance``, and relocalize from the first
        pair of the new epoch (docs/health.md §4)."""
        g = self._current()
        var = self.config.reset_position_variance
        self._state = self._reseat(g, self.config.initial_position_vector, var * np.eye(2))
        self._summary = self._filter.summary(self._state)
        self._start_cloud(self._summary.position, self._summary.position_cov)
        self._clear_streams()
        if self._can_recover:
            self._seed_next = np.full(2, 3.0 * math.sqrt(var))
        self._stats.count_reset(reason)

    def _current(self) -> Gaussian:
        """The Gaussian of the current estimate (the best hypothesis during a relocalization)."""
        return self._summary

    def _reseat(self, g: Gaussian, position: np.ndarray, cov: np.ndarray) -> object:
        """A filter state with the map of ``g`` (θ, Σθ) and a new position Gaussian (the
        cross-covariance is dropped: the new position is independent of the map)."""
        if isinstance(self._state, LocalState):
            # the local filter's summary holds the active tiles only: reseat its own state
            return _reseat_local(self._state, position, cov)
        prior = FilterPrior(np.array(g.theta), np.array(g.theta_cov), np.asarray(position),
                            np.asarray(cov))
        return self._filter.initial(prior)

    def _process_pair(self, vel: tuple[int, float, float], dep: tuple) -> EstimateUpdate:
        """One matched pair: the step's displacement and its variance, then :meth:`_step`.

        ``dep`` is ``(stamp, depth, variance, shed)`` for a reading or ``(stamp, depths,
        variances, shed, offsets, errors)`` for a multibeam ping."""
        t1, shed = dep[0], dep[3]
        t0 = self._integrator.last_pair_ns
        noise = 0.0 if t0 is None else self._integrator.noise_variance(t0, t1, vel[0])
        disp, dt, gap = self._integrator.step(t1, vel[0])
        extra_var = noise
        if gap > self.config.max_velocity_gap:
            self._gaps += 1
            extra_var += self.config.velocity_gap_variance * gap * gap
            self._event('velocity_gap', f'no velocity for {gap:.3f} s before the pair at {t1} ns '
                        f'(max_velocity_gap {self.config.max_velocity_gap:g} s): bridged from the '
                        'neighbouring samples, position covariance inflated; further gaps are '
                        'only counted', ('gap', 'gap'))
        y, var, beams = _measurement(dep)
        return self._step(PairRecord(t1, disp, dt, extra_var, y, var, None), gap, shed, beams)

    def _process_without_velocity(self, dep: tuple, newest_ns: int) -> EstimateUpdate:
        """A depth (``dep`` as for :meth:`_process_pair`) with no velocity for
        ``velocity_timeout``: the last velocity holds for at most ``max_velocity_gap`` past its
        stamp, nothing after; the covariance grows as a velocity error of variance
        ``velocity_gap_variance + |v_last|²/2`` per axis held over the time without velocity
        (docs/health.md §4)."""
        t1, shed = dep[0], dep[3]
        integ = self._integrator
        t0 = integ.last_pair_ns
        hold_ns = newest_ns + round(self.config.max_velocity_gap * NS_PER_S)
        if t0 is None:
            disp, dt = np.zeros(2), 0.0
            start = t1
            extra = 0.0
        else:
            end = min(t1, max(hold_ns, t0))
            disp = integ.integrate(t0, end, newest_ns)[0] if end > t0 else np.zeros(2)
            dt = (t1 - t0) / NS_PER_S
            start = max(t0, hold_ns)
            extra = integ.noise_variance(t0, end, newest_ns) if end > t0 else 0.0
        integ.last_pair_ns = t1
        integ.trim(t1)
        _, vx, vy = integ.last_sample() or (0, 0.0, 0.0)
        rate = self.config.velocity_gap_variance + 0.5 * (vx * vx + vy * vy)
        a = max((start - hold_ns) / NS_PER_S, 0.0)
        b = max((t1 - hold_ns) / NS_PER_S, 0.0)
        extra += rate * (b * b - a * a)
        silence = (t1 - newest_ns) / NS_PER_S
        self._gaps += 1
        self._event('velocity_timeout', f'no velocity for {silence:.3f} s at the depth {t1} ns '
                    f'(velocity_timeout {self.config.velocity_timeout:g} s): depths are used '
                    'without it, the position covariance grows with the time without velocity; '
                    'further ones are only counted', ('gap', 'timeout'))
        y, var, beams = _measurement(dep)
        return self._step(PairRecord(t1, disp, dt, extra, y, var, None), silence, shed, beams)

    def _step(self, rec: PairRecord, gap: float, shed: bool,
              beams: tuple | None = None) -> EstimateUpdate:
        """Filter (or bank) time and measurement update of one pair, the guard, the window,
        health, statistics, path and the relocalization trigger. ``beams`` ``(depths,
        variances, offsets, errors)`` of a multibeam ping (``rec`` holds its nadir beam)."""
        if self._seed_next is not None and self._bank is None:
            self._seed_bank(self._state, self._seed_next, [], reason='new epoch')
            self._seed_next = None
        self._ping_accepted = None
        t_filter = time.perf_counter()
        self._cloud_step(rec, shed)
        if self._bank is not None:
            # the hypotheses are weighted with the nadir beam of a ping (module docstring)
            status, e, s, nis, after, predicted = self._bank_step(rec, shed)
        else:
            status, e, s, nis, after, predicted = self._filter_step(rec, shed, beams)
        self._history.append(rec._replace(predicted=predicted) if self._can_recover else rec)
        jump = None
        if (self._cloud is not None and self._bank is None and status != 'shed'
                and self._stats.updates % CLOUD_TEST_EVERY == 0):
            jump = self._recentre(after)
            after = self._summary
        self._filter_seconds += time.perf_counter() - t_filter
        filt = self._filter
        self._window.add(rec.stamp_ns, rec.displacement, rec.dt, rec.extra_variance, rec.depth,
                         rec.variance, status in ('accepted', 'shed'),
                         prior=lambda: filt.summary(predicted), position=after.position,
                         position_cov=after.position_cov,
                         beams=self._window_beams(beams, status))
        self._stats.count_update(status, nis)
        if status != 'shed':
            self._health.observe(nis, after.position_cov, gap, after.position, rec.displacement,
                                 filt.process_noise * rec.dt + rec.extra_variance * np.eye(2),
                                 self._position_exceedance())
        if jump is not None:
            self._health.relocalizing('re-centred on the position cloud')
            self._health.relocalized(jump)
        x, y_pos = after.position.tolist()
        self._path.append((rec.stamp_ns, x, y_pos))
        self._since_seed += 1
        hyps = self._hypothesis_count()
        index = None
        if isinstance(filt, LocalJointFilter):
            index = np.concatenate(([0], self._state.features))  # type: ignore[attr-defined]
        if (self._bank is None and self._can_recover and status != 'shed'
                and self._since_seed >= self._recovery.cooldown
                and self._health.window_pairs >= self._health.thresholds.window
                and (self._health.gated_share >= self._recovery.trigger
                     or self._health.drifting)):
            self._relocalize()
        # copies: a view would keep the filter's whole (joint) covariance alive per record
        return EstimateUpdate(rec.stamp_ns, np.array(after.theta),
                              np.array(after.theta_cov) if self.theta_cov_in_updates else None,
                              np.array(after.position), np.array(after.position_cov), e, s, nis,
                              status == 'accepted', status, np.array(rec.displacement), rec.dt,
                              gap, hypotheses=hyps, theta_index=index)

    def _new_cloud(self) -> PositionCloud | None:
        """The companion position cloud (``companion_particles`` > 0; docs/health.md §5.14)."""
        cfg = self.config
        if not cfg.companion_particles:
            return None
        rec = self._recovery
        return PositionCloud(cfg.model, cfg.process_noise_matrix, cfg.companion_particles,
                             outlier_probability=rec.outlier_probability,
                             outlier_width=rec.outlier_width)

    def _start_cloud(self, position: np.ndarray, cov: np.ndarray) -> None:
        if self._cloud is not None:
            self._cloud.start(position, cov)

    def _cloud_step(self, rec: PairRecord, shed: bool) -> None:
        """Move the cloud as the filter moves, and weigh it by the pair's depth against the
        filter's map before this depth (the predictive likelihood of the depth)."""
        cloud = self._cloud
        if cloud is None:
            return
        cloud.predict(rec.displacement, rec.dt, rec.extra_variance)
        if not shed:
            g = self._summary
            cloud.update(rec.depth, rec.variance, np.asarray(g.theta), np.asarray(g.theta_cov))

    def _recentre(self, after: Gaussian) -> float | None:
        """Re-centre the filter on the cloud's main mode when its position leaves it: the
        mode holds more than half the weight and ``(x − m)ᵀ(P + Pₘ)⁻¹(x − m)`` exceeds
        ``χ²₂(1 − companion_alpha) = −2 log companion_alpha``. The map (θ, Σθ) is kept and the
        position becomes ``N(m, Pₘ)`` (the cross-covariance dropped, as for a fix); returns the
        move of the published estimate (m), or None."""
        cloud = self._cloud
        assert cloud is not None
        cfg = self.config
        mode = cloud.main_mode(cfg.companion_mode_radius)
        if mode.weight <= 0.5:
            return None
        d2 = cloud.distance(mode, np.asarray(after.position), np.asarray(after.position_cov))
        if not d2 > -2.0 * math.log(cfg.companion_alpha):
            return None
        # a floor keeps the reseated covariance positive definite if the mode is one particle
        cov = mode.cov + CLOUD_COV_FLOOR * np.eye(2)
        self._state = self._reseat(after, mode.mean, cov)
        self._summary = self._filter.summary(self._state)
        # the kept pairs predate the move: a relocalization must not rewind past it
        self._history.clear()
        self._stats.recentres += 1
        self._stats.relocalizations += 1
        jump = float(np.hypot(*(mode.mean - np.asarray(after.position))))
        self._event('relocalized', f're-centred on the position cloud: the published estimate '
                    f'moved {jump:.3f} m (Mahalanobis distance² {d2:.1f}, mode weight '
                    f'{mode.weight:.2f})')
        return jump

    def _position_exceedance(self) -> Callable[[], float] | None:
        """The probability that the position lies farther than ``health_accuracy`` from the
        published one, from a filter whose posterior is a Gaussian sum (its
        ``position_exceedance``), as a function of this pair's state that the health monitor
        calls only when it assesses (states are immutable); None for one Gaussian (the monitor
        evaluates it from the published covariance) and during a relocalization (the published
        covariance is then the hypotheses' spread about the best, docs/health.md §3)."""
        acc = self._health.thresholds.accuracy
        exceedance = getattr(self._filter, 'position_exceedance', None)
        if self._bank is not None or exceedance is None or not acc > 0.0:
            return None
        state = self._state
        return lambda: float(exceedance(state, acc))

    def _window_beams(self, beams: tuple | None, status: str
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """The beams of a ping the refine window keeps ``(depths, variances, offsets)``: those
        the gate accepted (all of a shed ping, which the filter did not see); None for a
        reading, or when a relocalization weighed the nadir beam only. A beam's variance is
        its own plus the depth parts of the ping's error sources (docs/refinement.md §11)."""
        if beams is None:
            return None
        y, r, o, errors = beams
        if errors is not None:
            # the error sources' depth parts (their slope parts need the seabed's gradient)
            r = r + np.sum(np.square(errors.beam_depth), axis=-1) \
                + np.sum(np.square(errors.shared_depth), axis=-1)
        if status == 'shed':
            return y, r, o
        keep = self._ping_accepted
        if keep is None:            # no ping update in this step: the bank's nadir beam
            return None
        return y[keep], r[keep], o[keep]

    def _filter_step(self, rec: PairRecord, shed: bool, beams: tuple | None
                     ) -> tuple[str, float, float, float, Gaussian, object]:
        filt = self._filter
        predicted = filt.predict(self._state, rec.displacement, rec.dt, rec.extra_variance)
        if shed:
            new, status, e, s, nis = predicted, 'shed', math.nan, math.nan, math.nan
            after = filt.summary(new)
        else:
            if beams is not None:       # a multibeam ping: all beams in one update
                new, info, nis = self._update_ping(predicted, beams)
            else:
                new, info = filt.update(predicted, rec.depth, rec.variance)
            status = 'accepted' if info.accepted else 'outlier'
            e, s = float(info.innovation), float(info.innovation_var)
            if beams is None:
                nis = e / math.sqrt(s) if s > 0.0 and math.isfinite(s) else math.nan
            after = filt.summary(new)
            if not healthy(after, getattr(filt, 'exact_symmetry', False)):
                self._numerical += 1
                # states are values: undoing the update is keeping the predicted state
                new = predicted
                after = filt.summary(new)
                status = 'numerical'
                self._event('numerical', f'update at {rec.stamp_ns} ns gave a non-finite or '
                            'indefinite estimate; it was undone (only the time update applied)')
        self._state, self._summary = new, after
        return status, e, s, nis, after, predicted

    def _bank_step(self, rec: PairRecord, shed: bool
                   ) -> tuple[str, float, float, float, Gaussian, object]:
        bank = self._bank
        assert bank is not None
        info = bank.step(rec, measure=not shed)
        best = bank.best
        predicted = self._from_hypothesis(bank.best_predicted())
        if info is None:
            status, e, s = 'shed', math.nan, math.nan
        else:
            e, s = float(info.innovation[best]), float(info.innovation_var[best])
            status = 'accepted' if bool(np.asarray(info.accepted)[best]) else 'outlier'
        after = bank.summary()
        if not healthy(after):
            # a hypothesis went non-finite: keep the others, report the predicted best
            self._numerical += 1
            status = 'numerical'
            after = self._filter.summary(predicted)
        self._state, self._summary = self._from_hypothesis(bank.best_state()), after
        forced = bank.pairs >= 2 * max(self._recovery.rewind, 1)
        if bank.converged() or forced:
            self._collapse(forced)
        else:
            self._health.relocalizing(bank.describe())
        nis = e / math.sqrt(s) if s > 0.0 and math.isfinite(s) else math.nan
        return status, e, s, nis, after, predicted

    def _update_ping(self, predicted: object, beams: tuple[np.ndarray, np.ndarray, np.ndarray,
                                                           object]
                     ) -> tuple[object, UpdateInfo, float]:
        """The vector update of a ping ``(depths, variances, offsets, errors)``; returns the
        state, diagnostics of the beam nearest to nadir (the refine window keeps that beam) and
        the normalized innovation counted in the statistics.

        ``accepted`` is true when any beam passed the gate; the normalized innovation is the
        RMS over the beams, which is 1 for a consistent filter like the single-beam one.
        """
        y, r, o, errors = beams
        new, info = self._filter.update_points(predicted, y, o, r, errors)
        self._ping_accepted = np.broadcast_to(np.asarray(info.accepted, dtype=bool),
                                              y.shape).copy()
        e = np.asarray(info.innovation, dtype=float)
        s = np.asarray(info.innovation_var, dtype=float)
        with np.errstate(invalid='ignore', divide='ignore'):
            z = e / np.sqrt(s)
        z = z[np.isfinite(z)]
        nis = float(np.sqrt(np.mean(z * z))) if z.size else math.nan
        d2 = np.einsum('bi,bi->b', o, o)
        nadir = int(np.argmin(d2))
        self._swath = max(self._swath, float(np.sqrt(d2.max())))
        accepted = bool(np.any(info.accepted))
        return new, UpdateInfo(float(e[nadir]), float(s[nadir]), accepted), nis

    def _seed_bank(self, base: object, half_width: np.ndarray | None,
                   replay: list[PairRecord], reason: str) -> None:
        filt = self._filter
        if isinstance(filt, JointBankFilter):   # the hypotheses are joint filters
            bank = HypothesisBank.seed(filt.inner, filt.as_joint(base),  # type: ignore[arg-type]
                                       self._recovery, half_width)
        else:
            bank = HypothesisBank.seed(filt, base, self._recovery, half_width)
        for i, rec in enumerate(replay):
            bank.step(rec, predict=i > 0, prune=False)
        bank.prune()
        # the jump is measured from what was published at the end of the replay
        bank.published_at(self._summary.position)
        self._bank = bank
        self._since_seed = 0
        self._stats.relocalizations += 1
        self._health.relocalizing(bank.describe())
        self._event('relocalizing', f'relocalizing ({reason}): {bank.describe()}')
        if replay:
            self._state = self._from_hypothesis(bank.best_state())
            self._summary = bank.summary()
            if bank.converged():
                self._collapse(False)

    def _from_hypothesis(self, state: object) -> object:
        """A relocalization hypothesis's state as the pipeline's filter state (a Gaussian sum
        of one component for the bank filter, docs/bank.md §5)."""
        if isinstance(self._filter, JointBankFilter):
            return self._filter.from_joint(state)  # type: ignore[arg-type]
        return state

    def _relocalize(self) -> None:
        """Rewind to the oldest kept pair and seed a bank there (stream.recovery); nothing
        when no pair is kept (a re-centring on the companion cloud dropped them at this pair:
        the trigger is tested again at the next one)."""
        pairs = self._history.pairs()
        if not pairs:
            return
        share = self._health.gated_share
        why = ('the estimate drifted against dead reckoning' if self._health.drifting
               and share < self._recovery.trigger else
               f'{100 * share:.0f} % of the last {self._health.window_pairs} depths gated')
        self._seed_bank(pairs[0].predicted, None, pairs, f'{why}; rewound {len(pairs)} pairs')

    def _collapse(self, forced: bool) -> None:
        bank = self._bank
        assert bank is not None
        jump = bank.jump()
        self._state = self._from_hypothesis(bank.best_state())
        self._summary = self._filter.summary(self._state)
        self._bank = None
        self._health.relocalized(math.inf if forced else jump)
        self._event('relocalized', f'relocalized after {bank.pairs} depths: the published '
                    f'estimate moved {jump:.3f} m ({bank.rewound_jump():.3f} m from the '
                    'dead-reckoned rewound estimate)'
                    + (' (did not converge; the best hypothesis was taken)' if forced else ''))

def _reseat_local(state: LocalState, position: np.ndarray, cov: np.ndarray) -> LocalState:
    """``state`` of the local filter with the position ``N(position, cov)``, independent of
    the map (its cross-covariances zeroed); the map blocks are kept."""
    z = np.array(state.mean)
    Z = np.array(state.cov)
    z[:2] = position
    Z[:2, :] = 0.0
    Z[:, :2] = 0.0
    Z[:2, :2] = cov
    z.setflags(write=False)
    Z.setflags(write=False)
    return replace(state, mean=z, cov=Z)


def _measurement(dep: tuple) -> tuple[float, float, tuple | None]:
    """The depth and variance a pair keeps (a ping's beam nearest to nadir) and the beams
    ``(depths, variances, offsets, errors)`` of a ping (None for a single reading)."""
    if len(dep) == 4:
        return dep[1], dep[2], None
    _, y, r, _, o, errors = dep
    nadir = int(np.argmin(np.einsum('bi,bi->b', o, o)))
    return float(y[nadir]), float(r[nadir]), (y, r, o, errors)


def _grid(lo: np.ndarray, hi: np.ndarray, res: float, cap: int) -> tuple[np.ndarray, float]:
    """Points of a regular grid over ``[lo, hi]`` (row-major in y then x) with at most ``cap``
    points: the spacing ``res`` is coarsened when needed. Returns the points and the spacing."""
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
    return np.stack([xx.ravel(), yy.ravel()], axis=1), res


def _linear_depths(model: MapModel, pts: np.ndarray, theta: np.ndarray,
                   theta_cov: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(φ (n, K), h_θ̂ (n,), √(φᵀΣθφ) (n,))`` at the points ``pts`` ``(n, 2)`` (m)."""
    phi = model.features(pts)
    # a BLAS product: the three-operand einsum loops over n·K² in C (minutes for 10³ terms)
    var = np.einsum('nk,nk->n', phi @ theta_cov, phi)
    return phi, phi @ theta, np.sqrt(np.maximum(var, 0.0))


def _near(pts: np.ndarray, path: np.ndarray, radius: float) -> np.ndarray:
    """``(n,)`` whether each of ``pts`` ``(n, 2)`` lies within ``radius`` (m) of ``path``."""
    dist, _ = cKDTree(path).query(pts, distance_upper_bound=radius)
    return np.isfinite(dist)


def seabed_grid(model: MapModel, positions: np.ndarray, theta: np.ndarray,
                theta_cov: np.ndarray, resolution: float, margin: float,
                max_points: int, *, swath: float = 0.0) -> SeabedGrid:
    """The seabed ``h_θ̂`` and its standard error ``√(φᵀΣθφ)`` on a grid over ``positions``.

    The area is the bounding box of ``positions`` ``(n, 2)`` (m, n ≥ 1) grown by ``margin``;
    the spacing is ``resolution``, coarsened if the grid would exceed ``max_points``.
    ``observed`` marks the points within ``swath + resolution`` of a position (``swath``:
    the widest sounding footprint from the vehicle, m; 0 for a single beam).
    """
    res = as_real(resolution, 'resolution', minimum=0.0, open_minimum=True, unit='m')
    pad = as_real(margin, 'margin', minimum=0.0, unit='m')
    cap = as_int(max_points, 'max_points', 1)
    xy = np.asarray(positions, dtype=float)
    pts, res = _grid(xy.min(axis=0) - pad, xy.max(axis=0) + pad, res, cap)
    _, depth, std = _linear_depths(model, pts, theta, theta_cov)
    return SeabedGrid(pts[:, 0], pts[:, 1], depth, std, res, _near(pts, xy, float(swath) + res))


def _make_matcher(config: MapperConfig) -> ApproximateTimeMatcher:
    """A fresh velocity (input 0) / depth (input 1) matcher for ``config``."""
    return ApproximateTimeMatcher(
        2, config.sync_queue_size, round(config.sync_slop * NS_PER_S),
        min_period_ns=[round(config.velocity_min_period * NS_PER_S),
                       round(config.depth_min_period * NS_PER_S)])


__all__ = [
    'DEFAULT_PRIOR_LOWER', 'DEFAULT_PRIOR_UPPER', 'DEPTH_REJECTIONS', 'FILTERS',
    'INTEGRATION_RULES', 'NS_PER_S', 'STREAMS', 'VELOCITY_BUFFER_MAX', 'VELOCITY_REJECTIONS',
    'EstimateUpdate', 'MapperConfig', 'MapperEvent', 'MapperStats', 'OnlineMapper', 'RefineJob',
    'RefineResult', 'RefineUnavailable', 'SeabedGrid', 'seabed_grid',
]
