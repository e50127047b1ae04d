"""Online estimation pipeline: stamped velocity and sonar streams in, seabed and position out.

This package is ROS-free (numpy only) so that the ROS node (:mod:`wiener_mapping.ros.estimator_node`)
and offline tools replaying a bag call exactly the same code: the same messages give the same
estimate. The node only converts messages and publishes what :class:`OnlineMapper` returns.

Data flow (docs/model.md §1, §3)::

    add(VelocitySample) / add_velocity(stamp, vx, vy, frame)
        ──> input checks ──┬─> velocity buffer (by stamp)
                           └─> ApproximateTimeMatcher input 0
    add(DepthSample) / add_depth(stamp, range, var, ...)
        ──> input checks ───> ApproximateTimeMatcher input 1
    matched (velocity, depth) pair ──> displacement = ∫ v dt since the previous pair
                                   ──> filter predict + update, numerical guard
                                   ──> refine window + path + statistics + EstimateUpdate

Where each policy lives
-----------------------
* :mod:`~wiener_mapping.stream.inputs`: rejections (zero stamp, frame, non-finite velocity,
  REP-117 ranges, duplicate/stale/backward stamps, with the reason tables), the backward time
  jump that resets the pipeline, and which variance a reading gets.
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
* :mod:`~wiener_mapping.stream.stats`: counters, health figures and log events.
* :mod:`~wiener_mapping.stream.config`: the configuration and its validation.

In this module:

* **Start.** The first pair (and the first after a reset) initializes the filter: the prior
  ``N(initial_position, initial_covariance)`` applies to that first measurement
  (docs/model.md §3 "Start").
* **Velocity gap.** If the longest interval without a velocity sample in a step exceeds
  ``max_velocity_gap`` seconds, the pair is still used (the vehicle moved; skipping it would not
  remove the unknown displacement), the gap is counted, and the position covariance is inflated
  by ``velocity_gap_variance · gap²`` (m², isotropic): a velocity error of standard deviation
  √velocity_gap_variance held over the gap.
* **Outliers.** The filter's innovation gate (``innovation_gate`` standard deviations, 0
  disables) skips the measurement update; the time update still applies, the pair counts as an
  outlier, and its displacement is carried into the next record sample.
* **Numerical guard.** After every update the estimate must be finite and both covariances
  symmetric positive definite; otherwise (not expected) the previous state is restored, only the
  time update is applied, and ``numerical`` is counted.
* **Reset.** A backward time jump (or :meth:`OnlineMapper.reset`) returns filter, matcher
  queues, velocity buffer, refine window and path to the initial prior; ``resets`` counts it and
  :attr:`MapperStats.last_reset_reason` says why.

Thread safety: every public method may be called from any thread; one internal lock serializes
them. The stream inputs are meant to come from one thread (the ROS executor thread).
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Final, cast

import numpy as np
from scipy.spatial import cKDTree

from wiener_mapping.errors import ValidationError
from wiener_mapping.filters import FilterPrior, Gaussian, OnlineFilter, UpdateInfo, make_filter
from wiener_mapping.filters.local import LocalJointFilter
from wiener_mapping.models.base import MapModel
from wiener_mapping.models.hilbert import HilbertGP
from wiener_mapping.models.local import LocalBasis
from wiener_mapping.stream.config import (DEFAULT_PRIOR_LOWER, DEFAULT_PRIOR_UPPER, FILTERS,
                                          MapperConfig)
from wiener_mapping.stream.inputs import (DEPTH, DEPTH_REJECTIONS, STREAMS, VELOCITY,
                                          VELOCITY_REJECTIONS, InputChecks, depth_variance)
from wiener_mapping.stream.integration import (INTEGRATION_RULES, NS_PER_S, VELOCITY_BUFFER_MAX,
                                               VelocityIntegrator)
from wiener_mapping.stream.guard import healthy
from wiener_mapping.stream.matcher import ApproximateTimeMatcher
from wiener_mapping.stream.refine_window import (GaussianPrior, RefineJob, RefineResult,
                                                 RefineUnavailable, RefineWindow, make_task)
from wiener_mapping.stream.samples import DepthSample, PingSample, VelocitySample
from wiener_mapping.stream.stats import Counters, MapperEvent, MapperStats
from wiener_mapping.validation import as_float_array, as_int, as_real

_VEL: Final = VELOCITY
_DEP: Final = DEPTH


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
        theta_index: None when ``theta`` is every coefficient; for the local map model the
            indices (into the model's θ) of the active coefficients that ``theta`` and
            ``theta_cov`` hold (docs/real_seabed.md §5).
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

    def __init__(self, config: MapperConfig, *,
                 map_prior: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        if not isinstance(config, MapperConfig):
            msg = f'config: expected a MapperConfig, got {type(config).__name__}'
            raise ValidationError(msg)
        self.config = config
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
                                   config.time_jump_threshold, on_time_jump=self._reset)
        self._integrator = VelocityIntegrator(config.velocity_integration)
        self._matcher = _make_matcher(config)
        self._window = RefineWindow(config.refine_max_samples, config.refine_min_samples,
                                    float(np.trace(config.process_noise_matrix)) / 2.0)
        self._filter, self._state = self._new_filter()
        self._summary: Gaussian = self._filter.summary(self._state)
        self._path: deque[tuple[int, float, float]] = deque(maxlen=config.path_max_poses)
        self._ping_nis = math.nan
        #: Largest horizontal distance of a sounding from the vehicle so far (m).
        self._swath = 0.0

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


    def add(self, sample: VelocitySample | DepthSample | PingSample) -> list[EstimateUpdate]:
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
        if isinstance(sample, PingSample):
            return self.add_ping(sample)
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
            reason = self._inputs.check_velocity(stamp, vx, vy, frame_id,
                                                 self._integrator.last_pair_ns)
            if reason is not None:
                self._stats.reject(_VEL, reason, stamp)
                return []
            sample = self._integrator.append(stamp, vx, vy, var)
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
        var = depth_variance(float(variance), self.config.measurement_variance)
        with self._lock:
            self._stats.received[_DEP] += 1
            reason = self._inputs.check_depth(stamp, y, float(min_range), float(max_range),
                                              frame_id, self._integrator.last_pair_ns)
            if reason is not None:
                self._stats.reject(_DEP, reason, stamp)
                return []
            pairs = self._matcher.add(_DEP, stamp, (stamp, y, var))
            return [self._process_pair(v, d) for v, d in pairs] if pairs else []

    def add_ping(self, ping: PingSample) -> list[EstimateUpdate]:
        """Offer one multibeam ping (its soundings in the map frame, docs/multibeam.md §1).

        The ping is paired with velocity like a sonar reading and updates the filter with all
        its beams at once (:meth:`~wiener_mapping.filters.base.OnlineFilter.update_points`).
        Non-finite beams are dropped; a ping without a finite beam is rejected
        (``no_valid_beams``), as are the stamp rejections of a reading.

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
            reason = self._inputs.check_depth(stamp, abs(float(y[nadir])), 0.0, math.inf,
                                              ping.frame_id, self._integrator.last_pair_ns)
            if reason is not None:
                self._stats.reject(_DEP, reason, stamp)
                return []
            pairs = self._matcher.add(_DEP, stamp, (stamp, y, r, o, errors))
            return [self._process_pair(v, d) for v, d in pairs] if pairs else []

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
                last_stamp=self._inputs.last_stamp)

    @property
    def epoch(self) -> int:
        """Number of resets so far; a result carrying an older epoch predates the last reset."""
        with self._lock:
            return self._stats.epoch

    def pop_events(self) -> list[MapperEvent]:
        """Return and forget the events since the last call (for logging)."""
        with self._lock:
            return self._stats.pop_events()

    def path(self) -> tuple[np.ndarray, np.ndarray]:
        """Filtered path since the last reset: ``(stamps_ns (n,), positions (n, 2) metres)``."""
        with self._lock:
            data = list(self._path)
        stamps = np.array([p[0] for p in data], dtype=np.int64)
        positions = np.array([(p[1], p[2]) for p in data], dtype=float).reshape(-1, 2)
        return stamps, positions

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
        else:
            phi = model.features(pts)
            mean = phi @ summary.theta
            var = np.einsum('nk,kl,nl->n', phi, summary.theta_cov, phi)
        std = np.sqrt(np.maximum(var, 0.0))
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
        if self.config.map_model == 'local':
            msg = ("the local map model has no batch refinement (it needs a global basis: "
                   "map_model hsgp or fourier)")
            raise RefineUnavailable('not_supported', msg)
        with self._lock:
            window = self._window.begin(self.config.refine_method)
            epoch = self._stats.epoch
            current = self._summary
        try:
            task = make_task(window, self._window_prior(window.prior), current, self.config)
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
                               linearization=cfg.map_linearization)
        else:
            options = {'gate': gate}
        if cfg.map_model == 'local':     # the joint filter over the tiles near the vehicle
            filt: OnlineFilter = LocalJointFilter(cfg.model, cfg.process_noise_matrix,  # type: ignore[arg-type]
                                                  cfg.measurement_variance, **options)  # type: ignore[arg-type]
        else:
            filt = make_filter(cfg.filter, cfg.model, cfg.process_noise_matrix,
                               cfg.measurement_variance, **options)
        mean, cov = self._map_prior
        if cov.ndim == 1 and not isinstance(filt, LocalJointFilter):
            cov = np.diag(cov)
        prior = FilterPrior(mean, cov, cfg.initial_position_vector,
                            cfg.initial_covariance_matrix)
        return filt, filt.initial(prior)

    def _event(self, kind: str, message: str, once_key: tuple[str, str] | None = None) -> None:
        self._stats.event(kind, message, once_key)

    def _reset(self, reason: str) -> None:
        self._filter, self._state = self._new_filter()
        self._summary = self._filter.summary(self._state)
        self._matcher.reset()
        self._integrator.clear()
        self._window.clear()
        self._path.clear()
        self._swath = 0.0
        self._inputs.reset()
        self._stats.count_reset(reason)

    def _process_pair(self, vel: tuple[int, float, float],
                      dep: tuple[int, float, float] | tuple[int, np.ndarray, np.ndarray,
                                                             np.ndarray, object]
                      ) -> EstimateUpdate:
        t1, y, var = dep[:3]
        t0 = self._integrator.last_pair_ns
        noise = 0.0 if t0 is None else self._integrator.noise_variance(t0, t1, vel[0])
        disp, dt, gap = self._integrator.step(t1, vel[0])
        filt = self._filter
        extra_var = noise
        if gap > self.config.max_velocity_gap:
            self._gaps += 1
            extra_var += self.config.velocity_gap_variance * gap * gap
            self._event('velocity_gap', f'no velocity for {gap:.3f} s before the pair at {t1} ns '
                        f'(max_velocity_gap {self.config.max_velocity_gap:g} s): position '
                        'covariance inflated; further gaps are only counted', ('gap', 'gap'))
        t_filter = time.perf_counter()
        predicted = filt.predict(self._state, disp, dt, extra_var)
        if len(dep) == 5:       # a multibeam ping: all beams in one update
            new, info, y, var = self._update_ping(predicted, dep)
        else:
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
        self._window.add(t1, disp, dt, extra_var, y, var, status == 'accepted',
                         prior=lambda: filt.summary(predicted), position=after.position,
                         position_cov=after.position_cov)
        e, s = float(info.innovation), float(info.innovation_var)
        nis = e / math.sqrt(s) if s > 0.0 and math.isfinite(s) else math.nan
        if len(dep) == 5:
            nis = self._ping_nis
        self._stats.count_update(status, nis)
        x, y_pos = after.position.tolist()
        self._path.append((t1, x, y_pos))
        index = None
        if isinstance(filt, LocalJointFilter):
            index = np.concatenate(([0], new.features))  # type: ignore[attr-defined]
        return EstimateUpdate(t1, after.theta, after.theta_cov, after.position,
                              after.position_cov, e, s, nis, status == 'accepted', status,
                              disp, dt, gap, index)



    def _update_ping(self, predicted: object, dep: tuple[int, np.ndarray, np.ndarray,
                                                       np.ndarray, object]
                     ) -> tuple[object, UpdateInfo, float, float]:
        """The vector update of a ping; returns the state, diagnostics of the beam nearest to
        nadir (the refine window keeps that beam), its depth and variance.

        ``accepted`` is true when any beam passed the gate; the normalized innovation counted
        in the statistics is the RMS over the beams (kept in ``_ping_nis``), which is 1 for a
        consistent filter like the single-beam one.
        """
        _, y, r, o, errors = dep
        new, info = self._filter.update_points(predicted, y, o, r, errors)
        e = np.asarray(info.innovation, dtype=float)
        s = np.asarray(info.innovation_var, dtype=float)
        with np.errstate(invalid='ignore', divide='ignore'):
            z = e / np.sqrt(s)
        z = z[np.isfinite(z)]
        self._ping_nis = float(np.sqrt(np.mean(z * z))) if z.size else math.nan
        d2 = np.einsum('bi,bi->b', o, o)
        nadir = int(np.argmin(d2))
        self._swath = max(self._swath, float(np.sqrt(d2.max())))
        accepted = bool(np.any(info.accepted))
        return (new, UpdateInfo(float(e[nadir]), float(s[nadir]), accepted), float(y[nadir]),
                float(r[nadir]))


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
    phi = model.features(pts)
    var = np.einsum('nk,kl,nl->n', phi, theta_cov, phi)
    return SeabedGrid(pts[:, 0], pts[:, 1], phi @ theta, np.sqrt(np.maximum(var, 0.0)), res,
                      _near(pts, xy, float(swath) + res))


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
