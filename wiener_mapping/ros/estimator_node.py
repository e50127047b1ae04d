"""ROS 2 estimator node: online seabed mapping and localization from velocity and sonar.

A thin adapter around :class:`wiener_mapping.stream.mapper.OnlineMapper` (all estimation logic,
pairing, integration, rejection and reset policies live there): it reads messages with the
readers of :mod:`wiener_mapping.io.messages`, feeds the pipeline, and publishes what the pipeline
returns through a :class:`~wiener_mapping.io.messages.MessageSink` bound to rclpy's classes (the
offline mapper writes the same sink's messages to a bag).

Run::

    estimator_node --ros-args --params-file config/estimator.yaml
    python -m wiener_mapping.ros.estimator_node --ros-args -p qos:=sensor_data

Inputs (QoS ``qos``: reliable keep-last ``qos_depth`` by default, or best-effort sensor data):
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
    ``~/path`` ``nav_msgs/Path`` of the filtered positions, at ``path_rate_hz``.
    ``~/map`` ``PointCloud2`` (fields ``x, y, z, depth_std``, float32; ``z = -depth`` in ENU
    with ``z = 0`` at the sonar) over the surveyed area, at ``map_rate_hz``, reliable +
    transient-local (REP-2003 map QoS).
    ``~/basis`` ``Float64MultiArray`` (dims ``term``, ``axis``) of the frequencies in rad/m,
    reliable + transient-local (latched), once at startup.
    ``/diagnostics`` ``diagnostic_msgs/DiagnosticArray`` at ``diagnostics_rate_hz``: two
    statuses, ``<node>: estimate`` and ``<node>: inputs``, with the keys listed in
    :meth:`EstimatorNode.diagnostics`.
    ``~/refined/theta``, ``~/refined/theta_covariance`` (``Float64MultiArray``, m, m²),
    ``~/refined/path`` (``nav_msgs/Path``) and ``~/refined/path_covariance``
    (``Float64MultiArray``, dims ``pose``, ``row``, ``col``: each pose's 2×2 covariance, m²)
    after each successful refinement, reliable + transient-local (docs/refinement.md §7).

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

import math
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.task import Future
from std_srvs.srv import Trigger

from wiener_mapping.errors import ValidationError, WienerMappingError
from wiener_mapping.io import cdr, messages
from wiener_mapping.io.messages import OUTPUTS, MessageSink
from wiener_mapping.params import NODE_NAME, PARAMETERS
from wiener_mapping.ros.conversions import RCLPY, message_class
from wiener_mapping.ros.inputs import input_subscriptions
from wiener_mapping.ros.params import NodeSettings, read_parameters, warn_about_params_files
from wiener_mapping.ros.runner import EXIT_CONFIG_ERROR, NodeRunner, run_node, usage_text  # noqa: F401 (re-exported)
from wiener_mapping.stream.mapper import (EstimateUpdate, OnlineMapper, RefineJob, RefineResult,
                                          RefineUnavailable)
from wiener_mapping.stream.vehicle import VehicleInputs
from wiener_mapping.tools.refine_worker import Outcome, RefineWorker

#: Normalized-innovation RMS above which the estimate status turns WARN (consistent filter: ≈ 1).
INNOVATION_RMS_WARN = 3.0

#: Run of gated-out pairs after which the estimate status turns WARN.
CONSECUTIVE_OUTLIERS_WARN = 20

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


class EstimatorNode(Node):
    """Node A: input subscriptions, per-update outputs, periodic outputs and diagnostics.

    Raises:
        ValidationError: a parameter is invalid (the node is destroyed before raising).
    """

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        self._latencies: deque[float] = deque(maxlen=10_000)
        self._internal_errors = 0
        self._diag_updates = 0
        self._diag_time = time.monotonic()
        try:
            self.settings: NodeSettings = read_parameters(self)
            self.mapper = OnlineMapper(self.settings.mapper)
            self.vehicle = VehicleInputs(self.mapper, self.settings.vehicle,
                                         self.settings.mapper.sync_queue_size)
            self._create_interfaces()
        except ValidationError:
            self.destroy_node()
            raise
        self._publish_basis()
        self._log_configuration()


    def _create_interfaces(self) -> None:
        s = self.settings
        qos_in = input_qos(s.qos, s.qos_depth)
        for name, kind, topic, handler in input_subscriptions(s, self.mapper, self.vehicle):
            try:
                self.create_subscription(kind, topic, self._input_callback(name, handler), qos_in)
            except Exception as exc:  # noqa: BLE001 - an invalid name is a configuration error
                first = (str(exc).splitlines() or [type(exc).__name__])[0].rstrip(':')
                msg = f'{name}: {topic!r} is not a valid topic name ({first})'
                raise ValidationError(msg) from None
        publishers = create_publishers(self, '~', ['pose', 'odometry', 'theta', 'theta_covariance',
                                                   'path', 'map', 'basis'])
        self.sink = ros_sink(publishers, s.map_frame, s.unobserved_variance, s.base_frame)
        self._pub_odometry = publishers['odometry']
        self._pub_diag = self.create_publisher(DiagnosticArray, '/diagnostics', _reliable(10))
        if s.path_rate_hz > 0:
            self.create_timer(1.0 / s.path_rate_hz, self._guarded(self._publish_path))
        if s.map_rate_hz > 0:
            self.create_timer(1.0 / s.map_rate_hz, self._guarded(self._publish_map))
        self.create_timer(1.0 / s.diagnostics_rate_hz, self._guarded(self._publish_diagnostics))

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

    def _input_callback(self, name: str, handler: Any) -> Any:
        """A subscription callback: the handler's updates are published, a failure is counted
        and logged (never raised), the latency recorded."""
        label = name.removesuffix('_topic')

        def callback(msg: Any) -> None:
            t0 = time.perf_counter()
            try:
                self._emit(handler(msg))
            except Exception as exc:  # noqa: BLE001 - see _guarded
                self._internal_errors += 1
                self.get_logger().error(f'{label} callback failed: {exc}',
                                        throttle_duration_sec=5.0)
            self._latencies.append(time.perf_counter() - t0)
        return callback

    def _emit(self, updates: list[EstimateUpdate]) -> None:
        if updates:
            # ~/odometry repeats ~/pose: built and published only while someone listens (it
            # costs about as much as the pose, which matters at hundreds of updates per second)
            self.sink.odometry_child_frame = (self.settings.base_frame
                                              if self._pub_odometry.get_subscription_count()
                                              else None)
            self.sink.updates(updates)
        for event in self.mapper.pop_events():
            self.get_logger().warning(event.message)


    def _publish_path(self) -> None:
        self.sink.path(*self.mapper.path())

    def _publish_map(self) -> None:
        s = self.settings
        grid = self.mapper.seabed_grid(s.map_resolution, s.map_margin, s.map_max_points)
        if grid is None:
            return
        stamps, _ = self.mapper.path()
        stamp = int(stamps[-1]) if stamps.size else self.get_clock().now().nanoseconds
        self.sink.map(stamp, grid)

    def diagnostics(self) -> DiagnosticArray:
        """The diagnostics message.

        Status ``<node>: estimate`` keys: ``updates``, ``accepted``, ``update_rate_hz``,
        ``outliers``, ``consecutive_outliers``, ``numerical``, ``velocity_gaps``, ``resets``, ``last_reset``,
        ``normalized_innovation_rms``, ``theta_cov_trace`` (m²), ``position_cov_trace`` (m²),
        ``filter_update_mean_us`` (filter cost per update), ``callback_latency_mean_ms``,
        ``callback_latency_max_ms`` (since the previous message),
        ``refine_samples``, ``refine_running``, ``internal_errors``.

        Status ``<node>: inputs`` keys: ``received.<stream>``, ``rejected.<stream>.<reason>``,
        ``sync_drops.<stream>.<reason>`` (velocity ``unmatched`` samples are still integrated),
        ``stamp_age_s.<stream>`` (node clock minus the last accepted stamp: a large value
        means stale stamps or a clock mismatch, e.g. a bag played without ``use_sim_time``).
        """
        st = self.mapper.stats()
        now = time.monotonic()
        rate = (st.updates - self._diag_updates) / max(now - self._diag_time, 1e-9)
        self._diag_updates, self._diag_time = st.updates, now
        lat = np.array(self._latencies) * 1e3
        self._latencies.clear()
        name = self.get_fully_qualified_name()
        estimate = {
            'updates': st.updates, 'accepted': st.accepted, 'update_rate_hz': float(rate),
            'outliers': st.outliers, 'consecutive_outliers': st.consecutive_outliers,
            'numerical': st.numerical,
            'velocity_gaps': st.velocity_gaps, 'resets': st.resets,
            'last_reset': st.last_reset_reason or 'none',
            'normalized_innovation_rms': st.innovation_rms,
            'theta_cov_trace': st.theta_cov_trace, 'position_cov_trace': st.position_cov_trace,
            'filter_update_mean_us': 1e6 * st.filter_seconds / st.updates if st.updates else 0.0,
            'callback_latency_mean_ms': float(lat.mean()) if lat.size else 0.0,
            'callback_latency_max_ms': float(lat.max()) if lat.size else 0.0,
            'refine_samples': st.record_samples, 'refine_running': st.refine_running,
            'internal_errors': self._internal_errors,
        }
        if st.updates == 0:
            level, message = messages.WARN, 'waiting for velocity/depth pairs'
        elif st.consecutive_outliers >= CONSECUTIVE_OUTLIERS_WARN:
            level, message = (messages.WARN, f'the last {st.consecutive_outliers} '
                              'pairs were gated out: the estimate may be lost')
        elif st.numerical or self._internal_errors:
            level, message = messages.WARN, 'updates were undone or callbacks failed'
        elif math.isfinite(st.innovation_rms) and st.innovation_rms > INNOVATION_RMS_WARN:
            level, message = messages.WARN, 'innovations larger than the model expects'
        else:
            level, message = messages.OK, 'tracking'
        inputs: dict[str, object] = {}
        now_ns = self.get_clock().now().nanoseconds
        for stream in st.received:
            inputs[f'received.{stream}'] = st.received[stream]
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
        return messages.diagnostic_array(RCLPY, self.get_clock().now().nanoseconds, [
            messages.diagnostic_status(RCLPY, f'{name}: estimate', level, message, estimate),
            messages.diagnostic_status(
                RCLPY, f'{name}: inputs', messages.WARN if rejected else messages.OK,
                f'{rejected} messages rejected' if rejected else 'all inputs accepted', inputs),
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
        self._worker = RefineWorker()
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
