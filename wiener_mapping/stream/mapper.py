"""Online estimation pipeline: stamped velocity and sonar streams in, seabed and position out.

This package is ROS-free (numpy only) so that the ROS node (:mod:`wiener_mapping.ros.estimator_node`)
and offline tools replaying a bag call exactly the same code: the same messages give the same
estimate. The node only converts messages and publishes what :class:`OnlineMapper` returns.

Data flow (docs/model.md §1, §3)::

    add(VelocitySample) / add_velocity(stamp, vx, vy, frame)
        ──> value checks ──> stamp gate ──> order checks ──┬─> velocity buffer (by stamp)
                                                           └─> ApproximateTimeMatcher input 0
    add(DepthSample) / add_depth(stamp, range, var, ...)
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
from dataclasses import dataclass
from typing import Final, cast

import numpy as np

from wiener_mapping.errors import ValidationError
from wiener_mapping.filters import FilterPrior, Gaussian, OnlineFilter, make_filter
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
                                                 RefineUnavailable, RefineWindow, window_record)
from wiener_mapping.stream.samples import DepthSample, VelocitySample
from wiener_mapping.stream.stats import Counters, MapperEvent, MapperStats
from wiener_mapping.validation import as_covariance_values, as_float_array, as_int, as_real

_VEL: Final = VELOCITY
_DEP: Final = DEPTH
#: bounding box (xmin, ymin, xmax, ymax) of an empty path
_EMPTY_BOX: Final = (math.inf, math.inf, -math.inf, -math.inf)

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
        status: ``'accepted'``, ``'outlier'`` (gated), ``'numerical'`` (update undone) or
            ``'shed'`` (time update only, under overload; the depth still joins the refine
            window).
        displacement: ``(2,)`` integrated displacement of this step, metres.
        dt: step length in seconds.
        velocity_gap: longest interval without velocity samples in this step, seconds.
        hypotheses: position hypotheses the estimate is the best of (1 outside a
            relocalization).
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
    hypotheses: int = 1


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


# --------------------------------------------------------------------------------- mapper


class OnlineMapper:
    """The online estimation pipeline (see the module docstring for every policy).

    Args:
        config: a validated :class:`MapperConfig`.

    Example::

        mapper = OnlineMapper(MapperConfig(velocity_frame='map'))
        mapper.add(VelocitySample(stamp_ns, 1.2, 0.0, 'map'))
        for update in mapper.add(DepthSample(stamp_ns, 40.3, 0.01, 0.5, 200.0, 'sonar')):
            print(update.position, update.theta[0])
    """

    def __init__(self, config: MapperConfig) -> None:
        if not isinstance(config, MapperConfig):
            msg = f'config: expected a MapperConfig, got {type(config).__name__}'
            raise ValidationError(msg)
        self.config = config
        self.basis = config.basis
        self._lock = threading.Lock()
        self._stats = Counters(config.innovation_window)
        self._inputs = InputChecks(config.velocity_frame, config.depth_frame,
                                   config.max_speed, config.max_acceleration)
        self._gate = StampGate(config.time_jump_threshold, config.time_jump_confirm)
        self._integrator = VelocityIntegrator(config.velocity_integration,
                                              bridge_gap=config.max_velocity_gap)
        self._matcher = _make_matcher(config)
        self._window = RefineWindow(config.refine_max_samples, config.refine_min_samples,
                                    float(np.trace(config.process_noise_matrix)) / 2.0)
        self._filter, self._state = self._new_filter()
        self._summary: Gaussian = self._filter.summary(self._state)
        self._path: deque[tuple[int, float, float]] = deque(maxlen=config.path_max_poses)
        self._bbox = _EMPTY_BOX
        self._health = HealthMonitor(config.health_thresholds)
        self._recovery = config.recovery_settings
        # a bank of particle filters would multiply their cost; their particles already
        # hold competing positions (stream.recovery)
        self._can_recover = self._recovery.enabled and not self._filter.stochastic
        self._history = History(self._recovery.rewind + 1)
        self._bank: HypothesisBank | None = None
        self._since_seed = self._recovery.cooldown
        self._seed_next: np.ndarray | None = None     # grid half-width for the next pair
        self._bank_forced = False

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

    # ---------------------------------------------------------------------------- inputs

    def add(self, sample: VelocitySample | DepthSample) -> list[EstimateUpdate]:
        """Offer one typed sample (:mod:`wiener_mapping.stream.samples`).

        The same as :meth:`add_velocity` / :meth:`add_depth` with the sample's fields.

        Returns:
            The updates this sample released (usually none or one).

        Raises:
            ValidationError: ``sample`` is neither a :class:`VelocitySample` nor a
                :class:`DepthSample`.
        """
        if isinstance(sample, VelocitySample):
            return self.add_velocity(*sample)
        if isinstance(sample, DepthSample):
            return self.add_depth(*sample)
        msg = f'sample: expected a VelocitySample or a DepthSample, got {type(sample).__name__}'
        raise ValidationError(msg)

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
            self._stats.received[_VEL] += 1
            reason = self._inputs.check_velocity_value(stamp, vx, vy, frame_id)
            if reason is not None:
                self._stats.reject(_VEL, reason, stamp)
                return []
            return self._gated(_VEL, stamp, (vx, vy))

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
            vx, vy = payload
            reason = self._inputs.check_velocity(stamp, vx, vy, last_pair)
            if reason is not None:
                self._stats.reject(_VEL, reason, stamp)
                return []
            self._health.observe_input(_VEL, stamp)
            sample = self._integrator.append(stamp, vx, vy)
            pairs = self._matcher.add(_VEL, stamp, sample)
        else:
            y, var, shed = payload
            reason = self._inputs.check_depth(stamp, last_pair)
            if reason is not None:
                self._stats.reject(_DEP, reason, stamp)
                return []
            self._health.observe_input(_DEP, stamp)
            newest = self._inputs.last_stamp[_VEL]
            if (newest is not None and len(self._integrator)
                    and stamp - newest > self.config.velocity_timeout * NS_PER_S):
                return [self._process_without_velocity(stamp, y, var, shed, newest)]
            pairs = self._matcher.add(_DEP, stamp, (stamp, y, var, shed))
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
            self._history.clear()
            self._health.reset()
            self._since_seed = self._recovery.cooldown
            self._stats.pose_resets += 1
            self._event('set_pose', f'position set to ({pos[0]:.3f}, {pos[1]:.3f}) m '
                        f'(std {math.sqrt(float(np.max(np.linalg.eigvalsh(cov)))):.3g} m) '
                        f'from a fix stamped {int(stamp_ns)} ns')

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
        """Position hypotheses held (1 outside a relocalization)."""
        with self._lock:
            return self._bank.size if self._bank is not None else 1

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
        res = as_real(resolution, 'resolution', minimum=0.0, open_minimum=True, unit='m')
        pad = as_real(margin, 'margin', minimum=0.0, unit='m')
        cap = as_int(max_points, 'max_points', 1)
        with self._lock:
            if not self._path:
                return None
            box = self._bbox
            theta = self._summary.theta
            sig = self._summary.theta_cov
        lo = np.array(box[:2]) - pad
        hi = np.array(box[2:]) + pad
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
            samples = self._window.begin()
            epoch = self._stats.epoch
        try:
            record, stamps = window_record(samples)
            prior = self._window_prior(samples[0].prior)
        except BaseException:
            self._finish_refine()
            raise
        return RefineJob(record, stamps, prior, epoch, self.config,
                         current_epoch=lambda: self.epoch, release=self._finish_refine)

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

    # ---------------------------------------------------------------------------- internals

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
        else:
            options = {'gate': gate}
        filt = make_filter(cfg.filter, cfg.basis, cfg.process_noise_matrix,
                           cfg.measurement_variance, **options)
        prior = FilterPrior(cfg.prior.mean, cfg.prior.cov, cfg.initial_position_vector,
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
        self._bbox = _EMPTY_BOX
        self._inputs.reset()
        self._history.clear()
        self._health.reset()
        self._bank = None
        self._seed_next = None
        self._since_seed = self._recovery.cooldown

    def _reset(self, reason: str) -> None:
        self._filter, self._state = self._new_filter()
        self._summary = self._filter.summary(self._state)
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
        prior = FilterPrior(np.array(g.theta), np.array(g.theta_cov), np.asarray(position),
                            np.asarray(cov))
        return self._filter.initial(prior)

    def _process_pair(self, vel: tuple[int, float, float],
                      dep: tuple[int, float, float, bool]) -> EstimateUpdate:
        t1, y, var, shed = dep
        disp, dt, gap = self._integrator.step(t1, vel[0])
        extra_var = 0.0
        if gap > self.config.max_velocity_gap:
            self._gaps += 1
            extra_var = self.config.velocity_gap_variance * gap * gap
            self._event('velocity_gap', f'no velocity for {gap:.3f} s before the pair at {t1} ns '
                        f'(max_velocity_gap {self.config.max_velocity_gap:g} s): bridged from the '
                        'neighbouring samples, position covariance inflated; further gaps are '
                        'only counted', ('gap', 'gap'))
        return self._step(PairRecord(t1, disp, dt, extra_var, y, var, None), gap, shed)

    def _process_without_velocity(self, t1: int, y: float, var: float, shed: bool,
                                  newest_ns: int) -> EstimateUpdate:
        """A depth with no velocity for ``velocity_timeout``: the last velocity holds for at
        most ``max_velocity_gap`` past its stamp, nothing after; the covariance grows as a
        velocity error of variance ``velocity_gap_variance + |v_last|²/2`` per axis held over
        the time without velocity (docs/health.md §4)."""
        integ = self._integrator
        t0 = integ.last_pair_ns
        hold_ns = newest_ns + round(self.config.max_velocity_gap * NS_PER_S)
        if t0 is None:
            disp, dt = np.zeros(2), 0.0
            start = t1
        else:
            end = min(t1, max(hold_ns, t0))
            disp = integ.integrate(t0, end, newest_ns)[0] if end > t0 else np.zeros(2)
            dt = (t1 - t0) / NS_PER_S
            start = max(t0, hold_ns)
        integ.last_pair_ns = t1
        integ.trim(t1)
        _, vx, vy = integ.last_sample() or (0, 0.0, 0.0)
        rate = self.config.velocity_gap_variance + 0.5 * (vx * vx + vy * vy)
        a = max((start - hold_ns) / NS_PER_S, 0.0)
        b = max((t1 - hold_ns) / NS_PER_S, 0.0)
        extra = rate * (b * b - a * a)
        silence = (t1 - newest_ns) / NS_PER_S
        self._gaps += 1
        self._event('velocity_timeout', f'no velocity for {silence:.3f} s at the depth {t1} ns '
                    f'(velocity_timeout {self.config.velocity_timeout:g} s): depths are used '
                    'without it, the position covariance grows with the time without velocity; '
                    'further ones are only counted', ('gap', 'timeout'))
        return self._step(PairRecord(t1, disp, dt, extra, y, var, None), silence, shed)

    def _step(self, rec: PairRecord, gap: float, shed: bool) -> EstimateUpdate:
        """Filter (or bank) time and measurement update of one pair, the guard, the window,
        health, statistics, path and the relocalization trigger."""
        if self._seed_next is not None and self._bank is None:
            self._seed_bank(self._state, self._seed_next, [], reason='new epoch')
            self._seed_next = None
        t_filter = time.perf_counter()
        if self._bank is not None:
            status, e, s, after, predicted = self._bank_step(rec, shed)
        else:
            status, e, s, after, predicted = self._filter_step(rec, shed)
        self._filter_seconds += time.perf_counter() - t_filter
        self._history.append(rec._replace(predicted=predicted))
        self._window.add(rec.stamp_ns, rec.displacement, rec.dt, rec.extra_variance, rec.depth,
                         rec.variance, self._filter.summary(predicted),
                         status in ('accepted', 'shed'))
        nis = e / math.sqrt(s) if s > 0.0 and math.isfinite(s) else math.nan
        self._stats.count_update(status, nis)
        if status != 'shed':
            self._health.observe(nis, after.position_cov, gap)
        x, y_pos = after.position.tolist()
        self._path.append((rec.stamp_ns, x, y_pos))
        b = self._bbox
        # the surveyed area grows with every pose, in O(1) (~/map's extent)
        self._bbox = (min(b[0], x), min(b[1], y_pos), max(b[2], x), max(b[3], y_pos))
        self._since_seed += 1
        hyps = self._bank.size if self._bank is not None else 1
        if (self._bank is None and self._can_recover and status != 'shed'
                and self._since_seed >= self._recovery.cooldown
                and self._health.window_pairs >= self._health.thresholds.window
                and self._health.gated_share >= self._recovery.trigger):
            self._relocalize()
        return EstimateUpdate(rec.stamp_ns, after.theta, after.theta_cov, after.position,
                              after.position_cov, e, s, nis, status == 'accepted', status,
                              rec.displacement, rec.dt, gap, hyps)

    def _filter_step(self, rec: PairRecord, shed: bool
                     ) -> tuple[str, float, float, Gaussian, object]:
        filt = self._filter
        predicted = filt.predict(self._state, rec.displacement, rec.dt, rec.extra_variance)
        if shed:
            new, status, e, s = predicted, 'shed', math.nan, math.nan
            after = filt.summary(new)
        else:
            new, info = filt.update(predicted, rec.depth, rec.variance)
            status = 'accepted' if info.accepted else 'outlier'
            e, s = float(info.innovation), float(info.innovation_var)
            after = filt.summary(new)
            if not healthy(after):
                self._numerical += 1
                # states are values: undoing the update is keeping the predicted state
                new = predicted
                after = filt.summary(new)
                status = 'numerical'
                self._event('numerical', f'update at {rec.stamp_ns} ns gave a non-finite or '
                            'indefinite estimate; it was undone (only the time update applied)')
        self._state, self._summary = new, after
        return status, e, s, after, predicted

    def _bank_step(self, rec: PairRecord, shed: bool
                   ) -> tuple[str, float, float, Gaussian, object]:
        bank = self._bank
        assert bank is not None
        info = bank.step(rec, measure=not shed)
        best = bank.best
        predicted = bank.best_predicted()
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
        self._state, self._summary = bank.best_state(), after
        forced = bank.pairs >= 2 * max(self._recovery.rewind, 1)
        if bank.converged() or forced:
            self._collapse(forced)
        else:
            self._health.relocalizing(bank.describe())
        return status, e, s, after, predicted

    def _seed_bank(self, base: object, half_width: np.ndarray | None,
                   replay: list[PairRecord], reason: str) -> None:
        bank = HypothesisBank.seed(self._filter, base, self._recovery, half_width)
        for i, rec in enumerate(replay):
            bank.step(rec, predict=i > 0, prune=False)
        bank.prune()
        self._bank = bank
        self._since_seed = 0
        self._stats.relocalizations += 1
        self._health.relocalizing(bank.describe())
        self._event('relocalizing', f'relocalizing ({reason}): {bank.describe()}')
        if replay:
            self._state = bank.best_state()
            self._summary = bank.summary()
            if bank.converged():
                self._collapse(False)

    def _relocalize(self) -> None:
        """Rewind to the oldest kept pair and seed a bank there (stream.recovery)."""
        pairs = self._history.pairs()
        share = self._health.gated_share
        self._seed_bank(pairs[0].predicted, None, pairs,
                        f'{100 * share:.0f} % of the last {self._health.window_pairs} depths '
                        f'gated; rewound {len(pairs)} pairs')

    def _collapse(self, forced: bool) -> None:
        bank = self._bank
        assert bank is not None
        jump = bank.jump()
        self._state = bank.best_state()
        self._summary = self._filter.summary(self._state)
        self._bank = None
        self._health.relocalized(math.inf if forced else jump)
        self._event('relocalized', f'relocalized after {bank.pairs} depths: the estimate moved '
                    f'{jump:.3f} m from its dead-reckoned position'
                    + (' (did not converge; the best hypothesis was taken)' if forced else ''))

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
    'RefineResult', 'RefineUnavailable', 'SeabedGrid',
]
