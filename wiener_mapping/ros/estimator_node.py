"""ROS 2 estimator node: online seabed mapping and localization from velocity and sonar.

A thin adapter around :class:`wiener_mapping.stream.mapper.OnlineMapper` (all estimation logic,
pairing, integration, rejection, health and recovery policies live there): it reads messages
with the readers of :mod:`wiener_mapping.io.messages`, feeds the pipeline, and publishes what the
pipeline returns through a :class:`~wiener_mapping.io.messages.MessageSink` bound to rclpy's
classes (the offline mapper writes the same sink's messages to a bag).

Threads (docs/ros.md §2): the subscription callbacks only read the message into a sample and
enqueue it (:class:`Inbox`); a worker thread drains the queue in stamp order through the
pipeline and publishes the updates, so a slow update never holds up the executor that takes
messages from DDS. Under overload (more than ``shed_backlog`` depths queued) every velocity is
still integrated and depths are *shed*: their pairs get the time update only, they join the
refine window all the same, and ``/diagnostics`` counts them (``shed``); docs/health.md §6.

Run::

    estimator_node --ros-args --params-file config/estimator.yaml
    python -m wiener_mapping.ros.estimator_node --ros-args -p qos:=sensor_data

Inputs (QoS ``qos``: reliable keep-last ``qos_depth`` (1000) by default, or best-effort sensor data):
    ``velocity_topic`` (default ``/auv/velocity``): ``geometry_msgs/TwistStamped``, planar
    velocity in a frame aligned with ``map_frame`` (only ``linear.x``/``linear.y`` are used).
    ``depth_topic`` (default ``/auv/sonar/depth``): ``sensor_msgs/Range`` seabed range, metres.

Outputs (``~`` is the node name; every frame is ``map_frame``):
    ``~/pose`` ``PoseWithCovarianceStamped``, every update, stamped with the depth stamp; the
    position covariance fills the top-left 2×2 block of the row-major 6×6, z and rotations get
    ``unobserved_variance`` (see :mod:`wiener_mapping.io.messages`).
    ``~/odometry`` ``nav_msgs/Odometry``, the pose of ``~/pose`` with ``child_frame_id``
    ``base_frame`` (twist not estimated: zero with ``unobserved_variance``), every update while
    it has a subscriber (for robot_localization or a controller).
    ``~/theta`` ``Float64MultiArray`` (dim ``coefficient``), every update, metres.
    ``~/theta_covariance`` ``Float64MultiArray`` (dims ``row``, ``col``), every update, m².
    ``~/path`` ``nav_msgs/Path`` of the filtered positions, at ``path_rate_hz``, decimated to at
    most ``path_max_published`` poses (the newest always included).
    ``~/map`` ``PointCloud2`` (fields ``x, y, z, depth_std``, float32; ``z = -depth`` in ENU
    with ``z = 0`` at the sonar) over the surveyed area, at ``map_rate_hz``, reliable +
    transient-local (REP-2003 map QoS). The seabed models (``map_model`` hsgp, local) add
    ``observed`` (1 where the survey informed the depth, 0 elsewhere: map.nc's mask).
    ``~/basis`` ``Float64MultiArray`` (dims ``term``, ``axis``) of the frequencies in rad/m,
    reliable + transient-local (latched), once at startup.
    ``/diagnostics`` ``diagnostic_msgs/DiagnosticArray`` at ``diagnostics_rate_hz``: two
    statuses, ``<node>: estimate`` (level from :mod:`wiener_mapping.stream.health`: OK, WARN when
    the estimate is inconsistent, ERROR when it is lost; docs/health.md) and ``<node>: inputs``,
    with the keys listed in :meth:`EstimatorNode.diagnostics`.
    ``~/refined/theta``, ``~/refined/theta_covariance`` (``Float64MultiArray``, m, m²),
    ``~/refined/path`` (``nav_msgs/Path``) and ``~/refined/path_covariance``
    (``Float64MultiArray``, dims ``pose``, ``row``, ``col``: each pose's 2×2 covariance, m²)
    after each successful refinement, reliable + transient-local (docs/refinement.md §7).

Position fixes (an operator or a USBL fix; robot_localization's ``set_pose``):
    ``~/set_pose`` topic ``geometry_msgs/PoseWithCovarianceStamped`` and service
    ``nav_msgs/srv/SetMap`` (its ``initial_pose``; the ``map`` field must be empty — the only
    standard service type that carries a ``PoseWithCovarianceStamped``): the position becomes
    the fix (x, y and the top-left 2×2 of the covariance), the map is kept
    (:meth:`OnlineMapper.set_pose`).

Services:
    ``~/refine`` ``std_srvs/Trigger``: refines the map and the path over the refine window (the
    accepted pairs since the last reset) with ``refine_method`` (docs/refinement.md) and answers
    ``method=…, pairs=…, iterations=…, converged=…, seconds=…``. It answers ``success=false``
    with the reason for a window that cannot be refined (too few pairs, numerically degenerate,
    cancelled) and, at once, for a call while another refinement runs: "busy" with
    ``refine_when_busy: reject``, or with ``supersede`` the running one is cancelled (its call
    answered "superseded") and the new call refines the newer window.
    ``~/refine_cancel`` ``std_srvs/Trigger``: cancels the running refinement (its ``~/refine``
    call is answered "cancelled").
    Both are served by a second node (``<node>_refine``) with its own SingleThreadedExecutor
    in its own thread (docs/ros.md §2-3: two single-threaded executors were lossless where a
    MultiThreadedExecutor dropped messages), and the computation runs in a worker process
    (:mod:`wiener_mapping.tools.refine_worker`), so it does not compete with the filter for
    the interpreter.

The timers (path, map, diagnostics) run on the steady clock, so they keep firing whatever the
node clock does; ``use_sim_time`` is read at startup and refused afterwards.

Exit status: 0 after SIGINT/SIGTERM, 2 for an invalid configuration (one line on stderr).
"""

from __future__ import annotations

import os

# One BLAS thread unless the user says otherwise (the environment is inherited by the refine
# worker process): the filter's small matrices gain nothing from threads, and multi-threaded
# OpenBLAS beside a refinement oversubscribed a 2-core machine (a 200-pair refinement ran 2-5x
# slower). Must precede the first numpy import (rclpy's message modules import numpy).
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')
os.environ.setdefault('OMP_NUM_THREADS', '1')

import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped
from nav_msgs.srv import SetMap
from rcl_interfaces.msg import SetParametersResult
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from std_srvs.srv import Trigger

from wiener_mapping.errors import ValidationError, WienerMappingError
from wiener_mapping.io import cdr, messages
from wiener_mapping.io.inputs import MOTION, SOUNDING
from wiener_mapping.io.inputs import OTHER as INPUT_OTHER
from wiener_mapping.io.messages import OUTPUTS, MessageSink
from wiener_mapping.params import NODE_NAME, PARAMETERS
from wiener_mapping.ros.conversions import RCLPY, message_class
from wiener_mapping.ros.inputs import input_subscriptions
from wiener_mapping.ros.params import NodeSettings, read_parameters, warn_about_params_files
from wiener_mapping.ros.runner import EXIT_CONFIG_ERROR, NodeRunner, run_node, usage_text  # noqa: F401 (re-exported)
from wiener_mapping.stream.health import ERROR, OK, WARN
from wiener_mapping.stream.mapper import (EstimateUpdate, OnlineMapper, RefineJob, RefineResult,
                                          RefineUnavailable)
from wiener_mapping.stream.reorder import StampMerge
from wiener_mapping.stream.vehicle import VehicleInputs
from wiener_mapping.tools.refine_worker import Outcome, RefineWorker

#: Diagnostic levels of the health levels (stream.health): OK, WARN, ERROR.
_LEVELS = {OK: messages.OK, WARN: messages.WARN, ERROR: messages.ERROR}

#: Samples the worker takes from the inbox per round.
_DRAIN_BATCH = 64

#: Inbox kinds, in the order they are processed for equal stamps: the motion topic and the
#: sonar topic are merged in stamp order (StampMerge streams 0 and 1); fixes and the other
#: inputs (IMU, vehicle depth) are released at once, in stamp order with the rest. Each input
#: subscription names its kind (wiener_mapping.io.inputs, which the offline mapper merges by).
VELOCITY, DEPTH, POSE, OTHER = MOTION, SOUNDING, 2, INPUT_OTHER

#: How long shutdown waits for the refine worker process to exit before it is killed (s).
REFINE_JOIN_TIMEOUT = 2.0


def _latched(depth: int = 1) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


def _reliable(depth: int) -> QoSProfile:
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def output_qos(name: str) -> QoSProfile:
    """QoS of an output (an :data:`~wiener_mapping.io.messages.OUTPUTS` name): latched or
    reliable keep-last 10."""
    return _latched() if OUTPUTS[name].latched else _reliable(10)


def create_publishers(node: Node, base: str, names: list[str]) -> dict[str, Any]:
    """Publishers of the outputs ``names`` on ``node``, under ``base`` (the estimator's name)."""
    return {name: node.create_publisher(message_class(OUTPUTS[name].msgtype),
                                        f'{base}/{name}', output_qos(name))
            for name in names}


def ros_sink(publishers: dict[str, Any], frame_id: str, unobserved_variance: float,
             odometry_child_frame: str | None = None) -> MessageSink:
    """A sink that publishes each message on ``publishers[output]`` (``~/odometry`` too when
    ``odometry_child_frame`` is given)."""
    def emit(name: str, stamp_ns: int, msg: Any) -> None:
        del stamp_ns    # the header stamps are the message's own
        publishers[name].publish(msg)

    return MessageSink(RCLPY, frame_id, unobserved_variance, emit, odometry_child_frame)


def input_qos(kind: str, depth: int) -> QoSProfile:
    """QoS of the input subscriptions: ``'reliable'`` or ``'sensor_data'`` (best effort)."""
    if kind == 'sensor_data':
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                          reliability=ReliabilityPolicy.BEST_EFFORT,
                          durability=DurabilityPolicy.VOLATILE)
    return _reliable(depth)


class Inbox:
    """Received samples not yet processed, taken in stamp order (thread-safe).

    The subscription callbacks :meth:`put`; the worker :meth:`take` s. Samples are merged in
    stamp order across the two input topics (:class:`~wiener_mapping.stream.reorder.StampMerge`:
    a sample is handed out once both topics have been received past its stamp, or once the
    lagging topic delivered nothing for ``timeout`` seconds), so a topic that DDS delivers late never makes the other look like it
    ran alone. Fixes (``~/set_pose``) go out at once.

    Args:
        timeout: wall seconds without a message on the lagging topic after which a waiting
            sample is handed out.
    """

    def __init__(self, timeout: float) -> None:
        self._merge = StampMerge(2, timeout)
        self._cond = threading.Condition()
        self._timeout = timeout
        self.depths = 0            # depth samples queued
        self.peak = 0              # largest backlog seen
        self.received = 0

    def put(self, stamp_ns: int, kind: int, sample: Any) -> None:
        """Queue one sample (called from a subscription callback)."""
        with self._cond:
            self._merge.put(kind, stamp_ns, sample, time.perf_counter())
            self.received += 1
            if kind == DEPTH:
                self.depths += 1
            n = len(self._merge)
            if n > self.peak:
                self.peak = n
            self._cond.notify()

    def take(self, limit: int, timeout: float) -> list[tuple[int, int, Any, float]]:
        """Up to ``limit`` samples ``(stamp, kind, sample, put_time)`` in stamp order, waiting
        at most ``timeout`` s for one to become ready."""
        with self._cond:
            out = self._merge.pop_ready(time.perf_counter(), limit)
            if not out:
                self._cond.wait(min(timeout, self._timeout))
                out = self._merge.pop_ready(time.perf_counter(), limit)
            self.depths -= sum(1 for item in out if item[1] == DEPTH)
            return out

    def flush(self) -> list[tuple[int, int, Any, float]]:
        """Every queued sample in stamp order (shutdown)."""
        with self._cond:
            out = self._merge.flush()
            self.depths = 0
            return out

    def __len__(self) -> int:
        with self._cond:
            return len(self._merge)

    def wake(self) -> None:
        """Wake a waiting :meth:`take` (shutdown)."""
        with self._cond:
            self._cond.notify_all()


class EstimatorNode(Node):
    """Node A: input subscriptions, per-update outputs, periodic outputs and diagnostics.

    Raises:
        ValidationError: a parameter is invalid (the node is destroyed before raising).
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        self._latencies: deque[float] = deque(maxlen=10_000)      # queue + processing, s
        self._processing: deque[float] = deque(maxlen=10_000)     # processing only, s
        self._internal_errors = 0
        self._diag_updates = 0
        self._diag_time = time.monotonic()
        self._diag_received = 0
        self._lost_events = [0, 0]
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        try:
            self.settings: NodeSettings = read_parameters(self)
            self.inbox = Inbox(self.settings.reorder_timeout)
            # ~/theta_covariance is published at every update
            self.mapper = OnlineMapper(self.settings.mapper, theta_cov_in_updates=True)
            self.vehicle = VehicleInputs(self.mapper, self.settings.vehicle,
                                         self.settings.mapper.sync_queue_size)
            self._create_interfaces()
        except ValidationError:
            self.destroy_node()
            raise
        self._started_sim_time = bool(self.get_parameter('use_sim_time').value)
        self.add_on_set_parameters_callback(self._refuse_sim_time)
        self._publish_basis()
        self._log_configuration()
        self._warn_about_cost()


    def _create_interfaces(self) -> None:
        s = self.settings
        qos_in = input_qos(s.qos, s.qos_depth)
        shed_at = s.shed_backlog
        subs = input_subscriptions(s, self.mapper, self.vehicle,
                                   shed=lambda: self.inbox.depths > shed_at)
        for name, kind, topic, handler, stream in subs:
            # DDS reports samples it knows it lost (best effort); counted in /diagnostics
            events = SubscriptionEventCallbacks(
                message_lost=self._counter(stream)) if stream in (VELOCITY, DEPTH) else None
            try:
                self.create_subscription(kind, topic, self._input_callback(name, stream, handler),
                                         qos_in, event_callbacks=events)
            except Exception as exc:  # noqa: BLE001 - an invalid name is a configuration error
                first = (str(exc).splitlines() or [type(exc).__name__])[0].rstrip(':')
                msg = f'{name}: {topic!r} is not a valid topic name ({first})'
                raise ValidationError(msg) from None
        self.create_subscription(PoseWithCovarianceStamped, '~/set_pose', self._on_set_pose,
                                 _reliable(10))
        self.create_service(SetMap, '~/set_pose', self._on_set_pose_service)
        publishers = create_publishers(self, '~', ['pose', 'odometry', 'theta', 'theta_covariance',
                                                   'path', 'map', 'basis'])
        self.sink = ros_sink(publishers, s.map_frame, s.unobserved_variance, s.base_frame)
        self._pub_odometry = publishers['odometry']
        self._pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', _reliable(10))
        # the steady clock: the periodic outputs must not stop with a node clock that stalls
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        if s.path_rate_hz > 0:
            self.create_timer(1.0 / s.path_rate_hz, self._guarded(self._publish_path),
                              clock=steady)
        if s.map_rate_hz > 0:
            self.create_timer(1.0 / s.map_rate_hz, self._guarded(self._publish_map),
                              clock=steady)
        self.create_timer(1.0 / s.diagnostics_rate_hz, self._guarded(self._publish_diagnostics),
                          clock=steady)

    def _counter(self, stream: int) -> Any:
        def lost(status: Any) -> None:
            self._lost_events[stream] += int(getattr(status, 'total_count_change', 1))
        return lost

    def _refuse_sim_time(self, params: list[Any]) -> SetParametersResult:
        for p in params:
            if p.name == 'use_sim_time' and bool(p.value) != self._started_sim_time:
                return SetParametersResult(
                    successful=False,
                    reason='use_sim_time is read at startup and cannot change while the node '
                           'runs (restart the node with --ros-args -p use_sim_time:=...)')
        return SetParametersResult(successful=True)

    def _warn_about_cost(self) -> None:
        cost = self.mapper.update_cost()
        budget = self.settings.update_cost_warn
        if cost > budget:
            cfg = self.settings.mapper
            self.get_logger().warning(
                f'one filter update costs {1e3 * cost:.3g} ms here ({cfg.filter}, '
                f'{cfg.basis.size} terms'
                + (f', {cfg.rbpf_particles} particles' if cfg.filter == 'rbpf' else '')
                + (f', {cfg.dual_bpf_kf_particles} particles' if cfg.filter == 'dual_bpf_kf'
                   else '')
                + f'): above update_cost_warn ({1e3 * budget:.3g} ms), so at most '
                f'{1.0 / cost:.3g} depths/s can be processed; further depths are shed')

    # ----------------------------------------------------------------------------- worker

    def start_worker(self) -> threading.Thread:
        """Start the thread that drains the inbox through the pipeline (once)."""
        if self._worker is None:
            self._worker = threading.Thread(target=self._work, name='estimator_worker',
                                            daemon=True)
            self._worker.start()
        return self._worker

    def stop_worker(self, timeout: float = 5.0) -> None:
        """Stop the worker after the queued samples (up to ``timeout`` s); before the node
        is destroyed (it publishes through this node)."""
        self._stop.set()
        self.inbox.wake()
        if self._worker is not None:
            self._worker.join(timeout)

    def _work(self) -> None:
        inbox = self.inbox
        while True:
            items = inbox.take(_DRAIN_BATCH, 0.1)
            if not items:
                if self._stop.is_set():
                    items = inbox.flush()       # what is left, in stamp order
                    if not items:
                        return
                else:
                    continue
            for stamp, kind, sample, queued in items:
                t0 = time.perf_counter()
                try:
                    if kind == POSE:
                        self.mapper.set_pose(stamp, *sample)
                        updates = []
                    else:       # an input message: its handler (ros.inputs) feeds the mapper
                        handler, msg = sample
                        updates = handler(msg)
                    self._emit(updates)
                except Exception as exc:  # noqa: BLE001 - the worker must survive anything
                    self._internal_errors += 1
                    self.get_logger().error(f'processing failed: {type(exc).__name__}: {exc}',
                                            throttle_duration_sec=5.0)
                t1 = time.perf_counter()
                self._processing.append(t1 - t0)
                self._latencies.append(t1 - queued)

    def _log_configuration(self) -> None:
        s, cfg = self.settings, self.settings.mapper
        gate = f'{cfg.innovation_gate:g} sigma' if cfg.innovation_gate > 0 else 'off'
        self.get_logger().info(
            f'{s.velocity_topic} + {s.depth_topic} ({s.qos}, depth {s.qos_depth}) -> '
            f'{self.get_fully_qualified_name()}/{{pose,theta,map,...}} in {s.map_frame}; '
            f'K={cfg.basis.size} terms, slop {cfg.sync_slop:g} s, gate {gate}, '
            f'refine: {cfg.refine_method}, window up to {cfg.refine_max_samples} pairs')

    def _publish_basis(self) -> None:
        # the local map model has no frequencies (its features are bumps): no ~/basis then
        frequencies = getattr(self.mapper.basis, 'frequencies', None)
        if frequencies is not None:
            self.sink.basis(0, frequencies)


    def _guarded(self, fn: Any) -> Any:
        # A callback must never take the node down: report and count instead.
        def call(*args: Any) -> None:
            try:
                fn(*args)
            except Exception as exc:  # noqa: BLE001
                self._internal_errors += 1
                self.get_logger().error(f'{fn.__name__} failed: {type(exc).__name__}: {exc}',
                                        throttle_duration_sec=5.0)
        call.__name__ = fn.__name__
        return call

    def _input_callback(self, name: str, stream: int, handler: Any) -> Any:
        """A subscription callback: it only enqueues ``(handler, msg)`` with the header stamp
        (the worker runs the handler in stamp order); a failure is counted and logged."""
        label = name.removesuffix('_topic')

        def callback(msg: Any) -> None:
            try:
                stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
                self.inbox.put(int(stamp), stream, (handler, msg))
            except Exception as exc:  # noqa: BLE001 - see _guarded
                self._internal_errors += 1
                self.get_logger().error(f'{label} callback failed: {exc}',
                                        throttle_duration_sec=5.0)
        return callback

    def _pose_fix(self, msg: PoseWithCovarianceStamped) -> tuple[int, tuple[Any, Any]]:
        c = msg.pose.covariance
        cov = np.array([[c[0], c[1]], [c[6], c[7]]], dtype=float)
        pos = np.array([msg.pose.pose.position.x, msg.pose.pose.position.y], dtype=float)
        frame = msg.header.frame_id.lstrip('/')
        if frame and frame != self.settings.map_frame.lstrip('/'):
            msg_ = (f'set_pose: frame {msg.header.frame_id!r} is not the map frame '
                    f'{self.settings.map_frame!r}')
            raise ValidationError(msg_)
        # validated here, so the caller gets the error; applied in stamp order by the worker
        from wiener_mapping.validation import as_covariance, as_float_array  # noqa: PLC0415
        as_float_array(pos, 'position', shape=(2,))
        as_covariance(cov, 'covariance', 2)
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        return stamp, (pos, cov)

    def _on_set_pose(self, msg: PoseWithCovarianceStamped) -> None:
        try:
            stamp, fix = self._pose_fix(msg)
        except ValidationError as exc:
            self.get_logger().warning(f'~/set_pose message ignored: {exc}')
            return
        # a fix applies now: queue it behind what is already queued
        self.inbox.put(stamp, POSE, fix)

    def _on_set_pose_service(self, request: SetMap.Request,
                             response: SetMap.Response) -> SetMap.Response:
        if request.map.data or request.map.info.width or request.map.info.height:
            self.get_logger().warning('~/set_pose: the map field must be empty (only '
                                      'initial_pose is used); request refused')
            response.success = False
            return response
        try:
            stamp, fix = self._pose_fix(request.initial_pose)
        except ValidationError as exc:
            self.get_logger().warning(f'~/set_pose refused: {exc}')
            response.success = False
            return response
        self.inbox.put(stamp, POSE, fix)
        response.success = True
        return response

    def _emit(self, updates: list[EstimateUpdate]) -> None:
        if updates:
            # ~/odometry repeats ~/pose: built and published only while someone listens (it
            # costs about as much as the pose, which matters at hundreds of updates per second)
            self.sink.odometry_child_frame = (self.settings.base_frame
                                              if self._pub_odometry.get_subscription_count()
                                              else None)
            self.sink.updates(updates)
        for event in self.mapper.pop_events():
            if event.kind in ('relocalizing', 'relocalized', 'set_pose'):
                self.get_logger().info(event.message)
            else:
                self.get_logger().warning(event.message)


    def _publish_path(self) -> None:
        self.sink.path(*self.mapper.path(self.settings.path_max_published))

    def _publish_map(self) -> None:
        s = self.settings
        grid = self.mapper.seabed_grid(s.map_resolution, s.map_margin, s.map_max_points)
        if grid is None:
            return
        last = self.mapper.last_update_stamp()
        stamp = last if last is not None else self.get_clock().now().nanoseconds
        self.sink.map(stamp, grid)

    def diagnostics(self) -> DiagnosticArray:
        """The diagnostics message (levels and thresholds: docs/health.md).

        Status ``<node>: estimate``: level and message from the health check
        (:mod:`wiener_mapping.stream.health`; WARN ``waiting for velocity/depth pairs`` before
        the first pair; WARN when callbacks failed). Keys: ``updates``, ``accepted``,
        ``update_rate_hz``, ``outliers``, ``consecutive_outliers``, ``numerical``, ``shed``,
        ``velocity_gaps``, ``resets``, ``last_reset``, ``relocalizations``, ``hypotheses``,
        ``pose_resets``, ``reasons`` (every health reason, ``; ``-separated),
        ``gated_share``, ``nis_mean``, ``nis_bound_low``, ``nis_bound_high``,
        ``position_std_m``, ``longest_velocity_gap_s``, ``velocity_silence_s``,
        ``last_relocalization_jump_m``, ``normalized_innovation_rms``, ``theta_cov_trace``
        (m²), ``position_cov_trace`` (m²), ``filter_update_mean_us`` (filter cost per update),
        ``processing_latency_mean_ms``, ``processing_latency_max_ms`` (pipeline time per
        sample), ``queue_latency_mean_ms``, ``queue_latency_max_ms`` (from the callback to the
        end of processing; since the previous message), ``backlog`` and ``backlog_peak``
        (samples queued for the worker), ``refine_samples``, ``refine_running``,
        ``internal_errors``.

        Status ``<node>: inputs`` keys: ``received.<stream>``, ``rate_hz.<stream>`` (accepted
        per second of stream time) and ``nominal_rate_hz.<stream>`` (learned), ``missing.<stream>``
        (messages the stamp intervals say are missing), ``dds_lost.<stream>`` (samples DDS
        reported lost), ``rejected.<stream>.<reason>``, ``sync_drops.<stream>.<reason>``
        (velocity ``unmatched`` samples are still integrated), ``stamp_age_s.<stream>`` (node
        clock minus the last accepted stamp: a large value means stale stamps or a clock
        mismatch, e.g. a bag played without ``use_sim_time``). WARN when a message was
        rejected or an input rate fell below ``health_rate_warn`` of its nominal rate.
        """
        st = self.mapper.stats()
        h = st.health
        assert h is not None
        now = time.monotonic()
        rate = (st.updates - self._diag_updates) / max(now - self._diag_time, 1e-9)
        self._diag_updates, self._diag_time = st.updates, now
        lat = np.array(self._latencies) * 1e3
        proc = np.array(self._processing) * 1e3
        self._latencies.clear()
        self._processing.clear()
        name = self.get_fully_qualified_name()
        estimate = {
            'updates': st.updates, 'accepted': st.accepted, 'update_rate_hz': float(rate),
            'outliers': st.outliers, 'consecutive_outliers': st.consecutive_outliers,
            'numerical': st.numerical, 'shed': st.shed,
            'velocity_gaps': st.velocity_gaps, 'resets': st.resets,
            'last_reset': st.last_reset_reason or 'none',
            'relocalizations': st.relocalizations, 'hypotheses': self.mapper.hypotheses(),
            'pose_resets': st.pose_resets,
            'reasons': '; '.join(h.reasons) or 'none',
            'gated_share': h.gated_share, 'nis_mean': h.nis_mean,
            'nis_bound_low': h.nis_bounds[0], 'nis_bound_high': h.nis_bounds[1],
            'position_std_m': h.position_std, 'position_radius_95_m': h.position_radius,
            'position_exceedance': h.position_exceedance,
            'longest_velocity_gap_s': h.longest_gap,
            'velocity_silence_s': h.velocity_silence,
            'last_relocalization_jump_m': h.last_jump,
            'drift_chi2': h.drift, 'drift_bound': h.drift_bound,
            'consistency_cusum': h.consistency, 'consistency_bound': h.consistency_bound,
            'normalized_innovation_rms': st.innovation_rms,
            'theta_cov_trace': st.theta_cov_trace, 'position_cov_trace': st.position_cov_trace,
            'filter_update_mean_us': 1e6 * st.filter_seconds / st.updates if st.updates else 0.0,
            'processing_latency_mean_ms': float(proc.mean()) if proc.size else 0.0,
            'processing_latency_max_ms': float(proc.max()) if proc.size else 0.0,
            'queue_latency_mean_ms': float(lat.mean()) if lat.size else 0.0,
            'queue_latency_max_ms': float(lat.max()) if lat.size else 0.0,
            'backlog': len(self.inbox), 'backlog_peak': self.inbox.peak,
            'refine_samples': st.record_samples, 'refine_running': st.refine_running,
            'internal_errors': self._internal_errors,
        }
        if st.updates == 0:
            level, message = messages.WARN, 'waiting for velocity/depth pairs'
        else:
            level, message = _LEVELS[h.level], h.message
            if self._internal_errors and level == messages.OK:
                level, message = messages.WARN, 'callbacks failed (see internal_errors)'
        inputs: dict[str, object] = {}
        now_ns = self.get_clock().now().nanoseconds
        for i, stream in enumerate(st.received):
            inputs[f'received.{stream}'] = st.received[stream]
            inputs[f'rate_hz.{stream}'] = h.rates_hz[stream]
            inputs[f'nominal_rate_hz.{stream}'] = h.nominal_rates_hz[stream]
            inputs[f'missing.{stream}'] = h.missing[stream]
            inputs[f'dds_lost.{stream}'] = self._lost_events[i]
            for reason, n in st.rejected[stream].items():
                inputs[f'rejected.{stream}.{reason}'] = n
            for reason, n in st.sync_drops[stream].items():
                inputs[f'sync_drops.{stream}.{reason}'] = n
            last = st.last_stamp_ns[stream]
            inputs[f'stamp_age_s.{stream}'] = (float((now_ns - last) / 1e9) if last is not None
                                              else 'none')
        v = self.vehicle
        for stream, n in v.received.items():
            if n:
                inputs[f'received.{stream}'] = n
                for reason, count in v.rejected[stream].items():
                    inputs[f'rejected.{stream}.{reason}'] = count
        if self.settings.vehicle.vehicle_depth_input != 'none':
            for stream, reasons in v.drops().items():
                for reason, n in reasons.items():
                    inputs[f'sync_drops.vertical.{stream}.{reason}'] = n
        rejected = sum(sum(r.values()) for r in st.rejected.values()) + sum(
            n for s_, r in v.rejected.items() if s_ != 'beams' for n in r.values())
        low = [r for r in h.reasons if ' rate ' in r]
        if low:
            in_level, in_message = messages.WARN, low[0]
        elif rejected:
            in_level, in_message = messages.WARN, f'{rejected} messages rejected'
        else:
            in_level, in_message = messages.OK, 'all inputs accepted'
        return messages.diagnostic_array(RCLPY, self.get_clock().now().nanoseconds, [
            messages.diagnostic_status(RCLPY, f'{name}: estimate', level, message, estimate),
            messages.diagnostic_status(RCLPY, f'{name}: inputs', in_level, in_message, inputs),
        ])

    def _publish_diagnostics(self) -> None:
        self._pub_diag.publish(self.diagnostics())


@dataclass
class _Call:
    """One ``~/refine`` call whose refinement runs in the worker."""

    job: RefineJob
    future: Future
    started: float
    job_id: int = -1
    superseded: bool = False


#: Requests ``~/refine`` and ``~/refine_cancel`` keep while their callbacks are busy.
REFINE_REQUEST_DEPTH = 1000


class RefineServer:
    """The ``~/refine`` and ``~/refine_cancel`` services and the refined outputs, on node B.

    The refinement runs in a worker process (:class:`~wiener_mapping.tools.refine_worker.RefineWorker`,
    started by the first call): the ``~/refine`` callback is a coroutine that copies the window,
    hands it to the worker and awaits the outcome, so node B's executor stays free to answer
    further calls at once (busy, or superseding the running one, per ``refine_when_busy``)
    and the filter thread keeps the interpreter (docs/refinement.md §7).
    """

    def __init__(self, node: Node, estimator: EstimatorNode) -> None:
        self._node = node
        self._mapper = estimator.mapper
        s = estimator.settings
        self._frame = s.map_frame
        self._policy = s.refine_when_busy
        base = estimator.get_fully_qualified_name()
        self._publishers = create_publishers(node, base, list(messages.REFINED_OUTPUTS))
        self._lock = threading.Lock()
        self._current: _Call | None = None
        # Started by the first call, not with the node: its second of numpy and scipy imports
        # would otherwise compete with the filter just when a survey starts.
        self._worker = RefineWorker(priority=s.refine_priority)
        # Reentrant: rclpy keeps a mutually exclusive group busy until a coroutine callback
        # completes, which would queue a concurrent call instead of answering it at once. With a
        # single-threaded executor this only lets calls interleave at the await.
        group = ReentrantCallbackGroup()
        # The default service QoS keeps 10 requests: a burst of more concurrent calls would
        # lose the rest unanswered instead of answering them busy.
        qos = QoSProfile(depth=REFINE_REQUEST_DEPTH, history=HistoryPolicy.KEEP_LAST,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
        node.create_service(Trigger, f'{base}/refine', self._on_refine, qos_profile=qos,
                            callback_group=group)
        node.create_service(Trigger, f'{base}/refine_cancel', self._on_cancel, qos_profile=qos,
                            callback_group=group)

    def _busy_text(self, call: _Call) -> str:
        return (f'a refinement of {call.job.task.samples} pairs has been running for '
                f'{time.monotonic() - call.started:.1f} s')

    async def _on_refine(self, request: Trigger.Request,
                         response: Trigger.Response) -> Trigger.Response:
        del request
        with self._lock:
            running = self._current
            if running is not None and self._policy == 'reject':
                response.success = False
                response.message = (f'busy: {self._busy_text(running)}; call again when it has '
                                    'finished, or cancel it with ~/refine_cancel')
                return response
            if running is not None:            # supersede: the newer window wins
                running.superseded = True
                self._worker.cancel(running.job_id)
                running.job.cancel()
                running.future.set_result(('superseded', 'superseded by a newer ~/refine call'))
                self._current = None
            try:
                job = self._mapper.begin_refine()
            except RefineUnavailable as exc:
                response.success = False
                response.message = str(exc)
                return response
            call = _Call(job, Future(), time.monotonic())
            try:
                call.job_id = self._worker.submit(job.task, lambda out: self._finished(call, out))
            except WienerMappingError as exc:
                job.cancel()
                response.success = False
                response.message = str(exc)
                return response
            self._current = call
        status, payload = await call.future
        if status != 'done':
            response.success = False
            response.message = f'{status}: {payload}' if status != 'superseded' else payload
            if status == 'failed':
                self._node.get_logger().warning(f'refinement failed: {payload}')
            return response
        result: RefineResult = payload
        self._publish(result)
        response.success = True
        response.message = result.summary()
        self._node.get_logger().info(f'refined: {response.message}')
        return response

    def _finished(self, call: _Call, outcome: Outcome) -> None:
        """The worker's outcome (reader thread): release the window, wake the coroutine."""
        with self._lock:
            if self._current is call:
                self._current = None
            if call.superseded:
                return
        if outcome.status == 'done' and outcome.estimate is not None:
            call.future.set_result(('done', call.job.complete(outcome.estimate,
                                                              outcome.seconds)))
        else:
            call.job.cancel()
            call.future.set_result((outcome.status, outcome.message))

    def _on_cancel(self, request: Trigger.Request,
                   response: Trigger.Response) -> Trigger.Response:
        del request
        with self._lock:
            call = self._current
            if call is None:
                response.success = False
                response.message = 'no refinement is running'
                return response
            response.success = self._worker.cancel(call.job_id)
            response.message = (f'cancelling: {self._busy_text(call)}' if response.success
                                else 'the refinement has just finished')
        return response

    def _publish(self, result: RefineResult) -> None:
        """Publish the refined outputs as serialized messages (docs/refinement.md §7)."""
        stamp = int(result.stamps_ns[-1])
        for name, raw in cdr.encode_refined(result, self._frame, stamp).items():
            self._publishers[name].publish(raw)

    def close(self, timeout: float) -> None:
        """Stop the worker process (shutdown); a running refinement is abandoned."""
        self._worker.close(timeout)


def main(args: list[str] | None = None) -> int:
    """Run the estimator until SIGINT/SIGTERM; returns the exit status (0, or 2 for bad config).

    Node A (inputs, outputs, diagnostics) spins in the main thread, node B (``~/refine``) with
    its own executor in a second thread (docs/ros.md §2-3, :mod:`wiener_mapping.ros.runner`).
    """
    def body(run: NodeRunner) -> None:
        node = run.own(EstimatorNode())
        warn_about_params_files(node, sys.argv if args is None else args)
        node.start_worker()
        run.on_shutdown(node.stop_worker)
        # Node B ignores global remaps (a -r __node:=x would otherwise rename it too) and has
        # no parameters of its own; its names are built from node A's.
        refine_node = run.own(Node(f'{node.get_name()}_refine', namespace=node.get_namespace(),
                                   use_global_arguments=False, start_parameter_services=False))
        server = RefineServer(refine_node, node)
        run.on_shutdown(lambda: server.close(REFINE_JOIN_TIMEOUT))
        exec_a = run.executor(node)
        run.spin_in_thread(run.executor(refine_node), 'refine executor')
        run.spin(exec_a)

    return run_node(NODE_NAME, body, args, usage=usage_text(
        'estimator_node', __doc__ or '', PARAMETERS) + '\nEvery parameter with type and range: '
        'docs/parameters.md.')


if __name__ == '__main__':
    sys.exit(main())
