"""estimator_node as a real process on a real DDS graph: outputs, robustness, refine, shutdown.

One node instance serves the survey, refine and bad-input tests (in file order; each test only
checks changes it caused, and later ones publish the survey prefix themselves if run alone); a
second instance checks config/estimator.yaml and SIGTERM; invalid parameters each get a short
process. Inputs come from the seeded synthetic survey of test_pipeline.py, so the node's
estimate can be compared with the ROS-free pipeline fed the very same messages.
"""

from __future__ import annotations

import math
import re
import signal
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path as FsPath

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseWithCovarianceStamped, TwistStamped
from nav_msgs.msg import Path
from rclpy.qos import QoSProfile, qos_profile_sensor_data
from rcl_interfaces.srv import GetParameters
from ros_harness import (NodeProcess, ProbeNode, assert_clean_exit, latched_qos, reliable_qos,
                         start_node, stamp_ns)
from sensor_msgs.msg import PointCloud2, Range
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger
from helpers import Survey, synthetic_survey

from wiener_mapping.stream.mapper import NS_PER_S, MapperConfig, OnlineMapper
from wiener_mapping.ros.conversions import multiarray_to_numpy, ns_to_stamp, point_cloud_fields
from wiener_mapping.ros.params import MAPPER_PARAMETERS

MODULE = 'wiener_mapping.ros.estimator_node'
NODE = '/estimator_node'
CONFIG = FsPath(__file__).resolve().parents[2] / 'config' / 'estimator.yaml'

N_SURVEY = 150        # pairs before the first refinement
N_DURING = 60         # pairs published while it runs
#: Start-up wait (s): a node's imports and discovery take tens of seconds on a loaded 2-core
#: machine (15 s was exceeded there), so waits for a node to come up use this, not 15 s.
STARTUP_S = 120.0
# Refinement beat the filter in 18 of 20 seeds of this survey (median error ratio 0.15 at 150
# pairs, 0.12 for this seed); the test is deterministic for the seed it uses.
SEED = 5


def node_params(cfg: MapperConfig, **extra: object) -> dict[str, object]:
    """ROS parameters that make the node's pipeline identical to ``OnlineMapper(cfg)``."""
    out: dict[str, object] = {}
    for name, spec in MAPPER_PARAMETERS.items():
        value = getattr(cfg, name)
        if value is None or value == '':
            continue
        if spec.default is None or isinstance(spec.default, list):
            value = [float(v) for v in np.ravel(value)]
        out[name] = value
    out.update(extra)
    return out


def _float32(x: float) -> float:
    return float(np.float32(x))


@dataclass
class Session:
    """The running node, the probe, and what has been sent so far."""

    proc: NodeProcess
    probe: ProbeNode
    survey: Survey
    offline: OnlineMapper
    poses: object
    thetas: object
    diags: object
    vel_pub: object
    dep_pub: object
    pairs_sent: int = 0          # depth messages that must produce an update
    next_pair: int = 0           # next survey ping to publish
    done: set[str] = field(default_factory=set)

    # --------------------------------------------------------------- publishing
    def velocity(self, stamp: int, vx: float, vy: float, frame: str = 'map') -> None:
        msg = TwistStamped()
        msg.header.stamp = ns_to_stamp(stamp)
        msg.header.frame_id = frame
        msg.twist.linear.x, msg.twist.linear.y = float(vx), float(vy)
        self.vel_pub.publish(msg)

    def depth(self, stamp: int, rng: float, variance: float = 0.01, lo: float = 0.5,
              hi: float = 200.0, frame: str = 'sonar') -> None:
        msg = Range()
        msg.header.stamp = ns_to_stamp(stamp)
        msg.header.frame_id = frame
        msg.radiation_type = Range.ULTRASOUND
        msg.range, msg.variance, msg.min_range, msg.max_range = rng, variance, lo, hi
        self.dep_pub.publish(msg)

    def publish_pairs(self, count: int, *, offset_ns: int = 0, depth_offset: float = 0.0,
                      window: int = 4) -> None:
        """Publish the next ``count`` pings with their velocity ticks; at most ``window`` pairs
        in flight (each pair releases one ~/pose), so the node's queues never overflow."""
        s = self.survey
        ticks = np.searchsorted(s.velocity_ns, s.depth_ns)
        for _ in range(count):
            j = self.next_pair
            first = 0 if j == 0 else ticks[j - 1] + 1
            for k in range(first, ticks[j] + 1):
                self.velocity(int(s.velocity_ns[k]) - offset_ns, *s.velocity[k])
                if offset_ns == 0 and depth_offset == 0.0:
                    self.offline.add_velocity(int(s.velocity_ns[k]), *s.velocity[k], 'map')
            y = float(s.depth[j]) + depth_offset
            self.depth(int(s.depth_ns[j]) - offset_ns, y)
            if offset_ns == 0 and depth_offset == 0.0:
                self.offline.add_depth(int(s.depth_ns[j]), _float32(y), _float32(0.01), 0.5,
                                       200.0, 'sonar')
            self.next_pair += 1
            self.pairs_sent += 1
            target = self.pairs_sent - window
            if len(self.poses) < target:
                self.probe.wait_for(lambda t=target: len(self.poses) >= t, 15.0,
                                    what=f'{target} poses', process=self.proc)

    def wait_updates(self, n: int | None = None) -> None:
        n = self.pairs_sent if n is None else n
        self.probe.wait_for(lambda: len(self.poses) >= n, 15.0, what=f'{n} poses',
                            process=self.proc)

    # --------------------------------------------------------------- diagnostics
    def diagnostics(self) -> dict[str, str]:
        values: dict[str, str] = {}
        for msg in self.diags.messages[-1:]:
            for status in msg.status:
                for kv in status.values:
                    values[kv.key] = kv.value
        return values

    def wait_diag(self, expected: dict[str, int], what: str) -> dict[str, str]:
        """Wait for a /diagnostics message published after now with these integer values."""
        start = len(self.diags)

        def ok() -> bool:
            if len(self.diags) <= start:
                return False
            d = self.diagnostics()
            return all(d.get(k) == str(v) for k, v in expected.items())

        try:
            self.probe.wait_for(ok, 15.0, what=what, process=self.proc)
        except AssertionError:
            got = {k: self.diagnostics().get(k) for k in expected}
            msg = f'{what}: expected {expected}, got {got}'
            raise AssertionError(msg) from None
        return self.diagnostics()

    def ensure_survey(self) -> None:
        if 'survey' not in self.done:
            self.publish_pairs(N_SURVEY)
            self.wait_updates()
            self.done.add('survey')

    def call(self, client: object, request: object, timeout: float = 60.0) -> object:
        future = client.call_async(request)
        self.probe.wait_for(future.done, timeout, what='service response', process=self.proc)
        return future.result()


@contextmanager
def open_session(survey: Survey, params: dict[str, object], probe_name: str,
                 startup: float = STARTUP_S) -> Iterator[Session]:
    """Start the node with ``params``, a probe publishing its inputs and recording its outputs,
    and wait until they matched (at most ``startup`` s)."""
    with start_node(MODULE, params) as proc, ProbeNode(probe_name) as probe:
        qos = reliable_qos(2000)
        s = Session(
            proc=proc, probe=probe, survey=survey, offline=OnlineMapper(survey.config),
            poses=probe.subscribe(PoseWithCovarianceStamped, f'{NODE}/pose', qos),
            thetas=probe.subscribe(Float64MultiArray, f'{NODE}/theta', qos),
            diags=probe.subscribe(DiagnosticArray, '/diagnostics', reliable_qos(50)),
            vel_pub=probe.node.create_publisher(TwistStamped, '/auv/velocity', qos),
            dep_pub=probe.node.create_publisher(Range, '/auv/sonar/depth', qos))
        probe.wait_for(lambda: (s.vel_pub.get_subscription_count() > 0
                                and s.dep_pub.get_subscription_count() > 0
                                and probe.node.count_publishers(f'{NODE}/pose') > 0
                                and len(s.diags) > 0),
                       timeout=startup, what='matching with estimator_node', process=proc)
        yield s


@pytest.fixture(scope='module')
def session() -> Iterator[Session]:
    survey = synthetic_survey(400, SEED, velocity_frame='map', depth_frame='sonar',
                              refine_max_samples=N_SURVEY, refine_min_samples=30,
                              time_jump_threshold=5.0)
    params = node_params(survey.config, diagnostics_rate_hz=20.0, path_rate_hz=5.0,
                         map_rate_hz=5.0, map_max_points=2000)
    with open_session(survey, params, 'estimator_test') as s:
        yield s


def _assert_pose_ok(msg: PoseWithCovarianceStamped) -> None:
    cov = np.asarray(msg.pose.covariance).reshape(6, 6)
    assert np.all(np.isfinite(cov)) and np.array_equal(cov, cov.T)
    assert np.all(np.linalg.eigvalsh(cov[:2, :2]) > 0)
    np.testing.assert_array_equal(np.diag(cov)[2:], 1e6)
    assert math.isfinite(msg.pose.pose.position.x) and math.isfinite(msg.pose.pose.position.y)
    assert msg.header.frame_id == 'map'


# ---------------------------------------------------------------------------------- tests


def test_survey_updates_match_the_offline_pipeline_exactly(session: Session) -> None:
    session.ensure_survey()
    assert len(session.poses) == N_SURVEY
    poses = session.poses.snapshot()
    for msg in poses:
        _assert_pose_ok(msg)
    # stamped with the depth stamps, in order
    assert [stamp_ns(m.header.stamp) for m in poses] == session.survey.depth_ns[:N_SURVEY].tolist()
    # same messages -> same estimate; ~/theta is a topic of its own, whose last message may
    # arrive after the last pose
    session.probe.wait_for(lambda: len(session.thetas) >= N_SURVEY, 15.0,
                           what=f'{N_SURVEY} theta messages', process=session.proc)
    theta = np.asarray(session.thetas.messages[-1].data)
    np.testing.assert_allclose(theta, session.offline.state.theta, rtol=0, atol=1e-10)
    last = poses[-1].pose.pose.position
    np.testing.assert_allclose([last.x, last.y], session.offline.state.position, rtol=0,
                               atol=1e-10)
    d = session.wait_diag({'updates': N_SURVEY}, 'diagnostics after the survey')
    assert d['rejected.velocity.wrong_frame'] == '0' and d['resets'] == '0'
    assert float(d['normalized_innovation_rms']) < 3.0
    # the consistency CUSUM and its bound log(H/alpha) at the defaults (docs/health.md §1)
    assert float(d['consistency_cusum']) >= 0.0
    assert float(d['consistency_bound']) == pytest.approx(math.log(1e4 / 0.01), rel=1e-5)


def test_latched_basis_and_periodic_path_and_map(session: Session) -> None:
    session.ensure_survey()
    probe = session.probe
    basis = probe.subscribe(Float64MultiArray, f'{NODE}/basis', latched_qos())
    maps = probe.subscribe(PointCloud2, f'{NODE}/map', latched_qos())
    paths = probe.subscribe(Path, f'{NODE}/path', reliable_qos(10))
    probe.wait_for(lambda: len(basis) and len(maps) and len(paths), 15.0,
                   what='basis, map and path', process=session.proc)
    freq = multiarray_to_numpy(basis.messages[-1])
    np.testing.assert_array_equal(freq, session.survey.config.basis.frequencies)
    assert [d.label for d in basis.messages[-1].layout.dim] == ['term', 'axis']
    cloud = point_cloud_fields(maps.messages[-1])
    assert set(cloud) == {'x', 'y', 'z', 'depth_std'} and 0 < cloud['x'].size <= 2000
    assert np.all(np.isfinite(cloud['z'])) and np.all(cloud['z'] < 0)   # ENU: seabed below
    path = paths.messages[-1]
    assert path.header.frame_id == 'map' and len(path.poses) >= 1


def _offline_until(survey: object, last_ns: int) -> OnlineMapper:
    """A fresh pipeline fed the survey's pairs up to the depth stamp ``last_ns`` (inclusive),
    exactly as ``Session.publish_pairs`` feeds the node."""
    s = survey
    mapper = OnlineMapper(s.config)
    ticks = np.searchsorted(s.velocity_ns, s.depth_ns)
    for j in range(len(s.depth_ns)):
        if int(s.depth_ns[j]) > last_ns:
            break
        first = 0 if j == 0 else ticks[j - 1] + 1
        for k in range(first, ticks[j] + 1):
            mapper.add_velocity(int(s.velocity_ns[k]), *s.velocity[k], 'map')
        mapper.add_depth(int(s.depth_ns[j]), _float32(float(s.depth[j])), _float32(0.01), 0.5,
                         200.0, 'sonar')
    return mapper


def test_refine_learns_the_seabed_and_updates_continue_meanwhile(session: Session) -> None:
    session.ensure_survey()
    probe = session.probe
    # deep enough for the burst of calls below (the default service QoS keeps 10 responses)
    client = probe.node.create_client(Trigger, f'{NODE}/refine',
                                      qos_profile=QoSProfile(depth=100))
    assert client.wait_for_service(timeout_sec=15.0)
    refined = probe.subscribe(Float64MultiArray, f'{NODE}/refined/theta', latched_qos())
    refined_path = probe.subscribe(Path, f'{NODE}/refined/path', latched_qos())
    refined_cov = probe.subscribe(Float64MultiArray, f'{NODE}/refined/path_covariance',
                                  latched_qos())
    theta_true = session.survey.theta
    filter_err = float(np.sum((session.offline.state.theta - theta_true) ** 2))
    expected = session.offline.refine()

    n_before = len(session.poses)
    first = client.call_async(Trigger.Request())
    # while the first one runs: more calls than the default service QoS keeps (10)
    others = [client.call_async(Trigger.Request()) for _ in range(14)]
    at_answer: list[int] = []
    first.add_done_callback(lambda _f: at_answer.append(len(session.poses)))
    session.publish_pairs(N_DURING)
    probe.wait_for(lambda: first.done() and all(f.done() for f in others), 60.0,
                   what='all refine answers', process=session.proc)
    # rclpy runs done-callbacks as executor tasks, possibly one spin after done() turns True
    probe.wait_for(lambda: at_answer, 5.0, what='the done callback', process=session.proc)
    answers = sorted([first.result()] + [f.result() for f in others],
                     key=lambda r: not r.success)
    ok = answers[0]
    assert ok.success, ok.message
    # every call is answered: busy while one runs, or refined again after it has finished
    for b in answers[1:]:
        assert b.success or b.message.startswith('busy: a refinement of'), b.message
    assert any(not b.success for b in answers[1:])     # the burst met a running one
    assert 'converged=True' in ok.message and 'seconds=' in ok.message
    # the filter kept publishing updates while the refinement ran
    assert at_answer and at_answer[0] > n_before, (at_answer, n_before)
    # no filter input lost while refining
    session.wait_updates()
    assert len(session.poses) == session.pairs_sent == N_SURVEY + N_DURING
    probe.wait_for(lambda: len(refined) and len(refined_path) and len(refined_cov), 15.0,
                   what='refined outputs', process=session.proc)
    # The window is copied when the service thread starts the job, which under load can be a
    # few pairs into the ones published meanwhile: rebuild the same window offline from the
    # refined path's last stamp.
    last = refined_path.messages[-1].poses[-1].header.stamp
    last_ns = last.sec * 1_000_000_000 + last.nanosec
    if last_ns != int(session.survey.depth_ns[N_SURVEY - 1]):
        mirror = _offline_until(session.survey, last_ns)
        expected = mirror.refine()
        filter_err = float(np.sum((mirror.state.theta - theta_true) ** 2))
    assert ok.message.startswith(f'method=survey, pairs={expected.samples}, iterations='), \
        ok.message
    theta_refined = np.asarray(refined.messages[-1].data)
    # computed in the node's worker process: the same numbers as in this process
    np.testing.assert_allclose(theta_refined, expected.theta, rtol=0, atol=1e-9)
    path_cov = multiarray_to_numpy(refined_cov.messages[-1])
    assert [d.label for d in refined_cov.messages[-1].layout.dim] == ['pose', 'row', 'col']
    np.testing.assert_allclose(path_cov, expected.states_cov, rtol=0, atol=1e-12)
    xy = [[p.pose.position.x, p.pose.position.y] for p in refined_path.messages[-1].poses]
    np.testing.assert_allclose(xy, expected.states, rtol=0, atol=1e-9)
    refine_err = float(np.sum((theta_refined - theta_true) ** 2))
    prior_err = float(np.sum((session.offline.config.prior.mean - theta_true) ** 2))
    assert refine_err < 0.5 * prior_err, (refine_err, prior_err, filter_err)
    assert len(refined_path.messages[-1].poses) == expected.samples
    session.done.add('refine')


def test_every_bad_input_is_counted_and_the_estimate_stays_sane(session: Session) -> None:
    session.ensure_survey()
    s, survey = session, session.survey
    s.wait_updates()
    base = s.wait_diag({'updates': s.pairs_sent}, 'diagnostics before the bad inputs')
    t_last = int(survey.depth_ns[s.next_pair - 1])        # the last processed pair
    j = s.next_pair
    t_next = int(survey.depth_ns[j])
    # -- depth: REP-117 values, limits, stamps, frame
    s.depth(t_next, math.nan)
    s.depth(t_next, -math.inf)
    s.depth(t_next, math.inf)
    s.depth(t_next, -3.0, lo=-10.0)
    s.depth(t_next, 0.2)
    s.depth(t_next, 250.0)
    s.depth(0, 40.0)
    s.depth(t_last - 2 * NS_PER_S, 40.0)                  # old: before the last pair
    s.depth(t_next, float(survey.depth[j]), frame='base_link')
    s.depth(t_next, float(survey.depth[j]))               # valid, waits for its velocity
    s.depth(t_next, float(survey.depth[j]))               # duplicate
    # The node merges the topics in stamp order (a sample waits up to reorder_timeout for the
    # other topic), so a backward stamp queued with the later one would simply be put first:
    # it is sent once the valid depth was taken (its duplicate counted).
    depth_reasons = ('range_nan', 'range_too_close', 'range_no_return', 'negative_range',
                     'below_min_range', 'above_max_range', 'zero_stamp', 'stale', 'wrong_frame',
                     'duplicate_stamp')
    expected = {f'rejected.depth.{r}': int(base[f'rejected.depth.{r}']) + 1
                for r in depth_reasons}
    expected['received.depth'] = int(base['received.depth']) + 11
    s.wait_diag(expected, 'the depth rejection reasons counted once')
    s.depth(t_next - 2 * 10**8, 40.0)                     # backward (after the last pair)
    expected['rejected.depth.backward_stamp'] = int(base['rejected.depth.backward_stamp']) + 1
    expected['received.depth'] += 1
    s.wait_diag(expected, 'every depth rejection reason counted once')
    # -- velocity
    s.velocity(0, 1.0, 0.0)
    s.velocity(t_last + 10**8, math.nan, 0.0)
    s.velocity(t_last + 10**8, 1.0, 0.0, frame='base_link')
    s.velocity(t_last + 10**8, 100.0, 0.0)                # beyond max_speed
    s.velocity(t_last - NS_PER_S, 1.0, 0.0)               # old
    # the valid ping's velocity ticks, with a duplicate in between
    ticks = np.searchsorted(survey.velocity_ns, survey.depth_ns)
    for k in range(ticks[j - 1] + 1, ticks[j] + 1):
        s.velocity(int(survey.velocity_ns[k]), *survey.velocity[k])
        if k == ticks[j - 1] + 2:
            s.velocity(int(survey.velocity_ns[k]), *survey.velocity[k])
    s.next_pair += 1
    s.pairs_sent += 1
    s.wait_updates()
    # a backward sample: behind the newest velocity, after the last pair (sent once that
    # newest one was taken, for the reason above)
    k_next = ticks[j] + 1
    s.velocity(int(survey.velocity_ns[k_next]), *survey.velocity[k_next])
    s.wait_diag({'received.velocity': int(base['received.velocity']) + 5 + (k_next - ticks[j - 1])
                 + 1}, 'the next velocity sample taken')
    s.velocity(int(survey.velocity_ns[k_next]) - 10**7, 1.0, 0.0)
    expected.update({f'rejected.velocity.{r}': int(base[f'rejected.velocity.{r}']) + 1 for r in (
        'zero_stamp', 'non_finite', 'wrong_frame', 'too_fast', 'stale', 'duplicate_stamp',
        'backward_stamp')})
    expected['updates'] = s.pairs_sent
    s.wait_diag(expected, 'every velocity rejection reason counted once')

    # -- an outlier: gated, counted, still one update
    outliers = int(base['outliers'])
    s.publish_pairs(1, depth_offset=50.0)
    s.publish_pairs(3)
    s.wait_updates()
    d = s.wait_diag({'updates': s.pairs_sent, 'outliers': outliers + 1}, 'outlier counted')

    # -- a velocity gap: 2 s without velocity; the pings inside it cannot be paired
    gap_start = s.next_pair
    unmatched = int(d['sync_drops.depth.unmatched'])
    for jj in range(gap_start, gap_start + 4):
        s.depth(int(survey.depth_ns[jj]), float(survey.depth[jj]))
    s.next_pair = gap_start + 4
    k_first = ticks[gap_start + 3] + 1
    for k in range(k_first, ticks[s.next_pair] + 1):
        s.velocity(int(survey.velocity_ns[k]), *survey.velocity[k])
    s.depth(int(survey.depth_ns[s.next_pair]), float(survey.depth[s.next_pair]))
    s.next_pair += 1
    s.pairs_sent += 1
    s.publish_pairs(2)
    s.wait_updates()
    d = s.wait_diag({'updates': s.pairs_sent, 'velocity_gaps': int(base['velocity_gaps']) + 1,
                     'sync_drops.depth.unmatched': unmatched + 4}, 'velocity gap counted')

    # -- a backward time jump (bag loop), confirmed on both streams: a new epoch that keeps the
    # map, logged, and the node carries on
    s.publish_pairs(12, offset_ns=60 * NS_PER_S, window=20)   # held until confirmed
    s.wait_updates()
    d = s.wait_diag({'updates': s.pairs_sent, 'resets': 1}, 'time jump reset')
    assert re.fullmatch(r'time jumped back by 59\.\d{3} s on both streams: new epoch; the map '
                        r'is kept, the position re-initialized', d['last_reset']), d['last_reset']
    assert 'time jumped back by' in s.proc.stderr_text()
    assert int(d['refine_samples']) <= 12
    assert s.proc.poll() is None
    for msg in s.poses.snapshot():
        _assert_pose_ok(msg)
    for msg in s.thetas.snapshot():
        assert np.all(np.isfinite(msg.data))
    assert d['numerical'] == '0' and d['internal_errors'] == '0'


def test_sigint_stops_the_node_cleanly(session: Session) -> None:
    assert session.proc.stop(signal.SIGINT) == 0
    assert session.proc.signals_sent == ['SIGINT']
    assert_clean_exit(session.proc)


def test_sensor_data_qos_superseding_cancelling_and_sigint_during_a_refine() -> None:
    """A tiny epsilon keeps a refinement iterating for minutes. With ``refine_when_busy:
    supersede`` a second call supersedes the first (answered at once), ``~/refine_cancel``
    cancels the second, and SIGINT during a third must not wait for it."""
    survey = synthetic_survey(300, SEED, velocity_frame='map', depth_frame='sonar',
                              refine_min_samples=20, refine_epsilon=1e-15,
                              refine_max_iterations=100000)
    params = node_params(survey.config, qos='sensor_data', diagnostics_rate_hz=20.0,
                         refine_when_busy='supersede')
    with start_node(MODULE, params) as proc, ProbeNode('sensor_probe') as probe:
        s = Session(
            proc=proc, probe=probe, survey=survey, offline=OnlineMapper(survey.config),
            poses=probe.subscribe(PoseWithCovarianceStamped, f'{NODE}/pose', reliable_qos()),
            thetas=probe.subscribe(Float64MultiArray, f'{NODE}/theta', reliable_qos()),
            diags=probe.subscribe(DiagnosticArray, '/diagnostics', reliable_qos(50)),
            vel_pub=probe.node.create_publisher(TwistStamped, '/auv/velocity',
                                                qos_profile_sensor_data),
            dep_pub=probe.node.create_publisher(Range, '/auv/sonar/depth',
                                                qos_profile_sensor_data))
        probe.wait_for(lambda: (s.vel_pub.get_subscription_count() > 0
                                and s.dep_pub.get_subscription_count() > 0
                                and probe.node.count_publishers(f'{NODE}/pose') > 0),
                       STARTUP_S, what='matching with estimator_node', process=proc)
        # Best effort may lose the first messages while discovery completes on the node's side:
        # pace by rate, not by a count of answers that might never come, and keep going (up to
        # the whole survey) until enough have arrived.
        for _ in range(len(survey.depth)):
            if len(s.poses) >= 30:
                break
            s.publish_pairs(1, window=10**6)
            probe.spin_for(0.005)
        probe.wait_for(lambda: len(s.poses) >= 30, what='30 updates from best-effort inputs',
                       process=proc)
        client = probe.node.create_client(Trigger, f'{NODE}/refine')
        cancel = probe.node.create_client(Trigger, f'{NODE}/refine_cancel')
        assert client.wait_for_service(timeout_sec=15.0)
        assert cancel.wait_for_service(timeout_sec=15.0)
        no_run = s.call(cancel, Trigger.Request(), 15.0)
        assert not no_run.success and no_run.message == 'no refinement is running'
        first = client.call_async(Trigger.Request())
        probe.wait_for(lambda: s.diagnostics().get('refine_running') == 'True',
                       what='a running refinement', process=proc)
        second = client.call_async(Trigger.Request())
        probe.wait_for(first.done, 15.0, what='the superseded answer', process=proc)
        assert not first.result().success
        assert first.result().message == 'superseded by a newer ~/refine call'
        assert not second.done()
        stopped = s.call(cancel, Trigger.Request(), 15.0)
        assert stopped.success and stopped.message.startswith('cancelling: a refinement of')
        probe.wait_for(second.done, 15.0, what='the cancelled answer', process=proc)
        assert not second.result().success
        # at the next iteration, or, when a loaded machine starves the niced worker for
        # HARD_CANCEL_S, by stopping the worker: both answer the call cancelled
        assert second.result().message.startswith(('cancelled: refinement cancelled at '
                                                    'iteration',
                                                    'cancelled: refinement cancelled (worker '
                                                    'stopped)')), second.result().message
        probe.wait_for(lambda: s.diagnostics().get('refine_running') == 'False',
                       what='the window released', process=proc)
        third = client.call_async(Trigger.Request())
        probe.wait_for(lambda: s.diagnostics().get('refine_running') == 'True',
                       what='a running refinement', process=proc)
        assert proc.stop(signal.SIGINT) == 0
        assert proc.signals_sent == ['SIGINT'] and not third.done()
        assert_clean_exit(proc)


def test_yaml_config_loads_refuses_early_refine_and_stops_on_sigterm() -> None:
    with start_node(MODULE, params_file=CONFIG) as proc, ProbeNode('yaml_probe') as probe:
        params = probe.node.create_client(GetParameters, f'{NODE}/get_parameters')
        refine = probe.node.create_client(Trigger, f'{NODE}/refine')
        probe.wait_for(lambda: params.service_is_ready() and refine.service_is_ready(),
                       STARTUP_S, what='estimator_node services', process=proc)
        names = ['velocity_frame', 'depth_frame', 'qos_depth', 'prior_upper',
                 'velocity_integration']
        future = params.call_async(GetParameters.Request(names=names))
        probe.wait_for(future.done, 15.0, what='GetParameters', process=proc)
        values = future.result().values
        assert values[0].string_value == 'map'          # built-in default is ''
        assert values[1].string_value == 'sonar'
        assert values[2].integer_value == 1000
        assert list(values[3].double_array_value) == [45.0] + [0.8] * 10
        assert values[4].string_value == 'zero_order_hold'
        future = refine.call_async(Trigger.Request())
        probe.wait_for(future.done, 15.0, what='refine answer', process=proc)
        answer = future.result()
        assert not answer.success
        assert answer.message == 'too few samples: 0 buffered, refine_min_samples is 20'
        assert proc.stop(signal.SIGTERM) == 0
        assert proc.signals_sent == ['SIGTERM']
        assert_clean_exit(proc)


@pytest.mark.parametrize(('params', 'message'), [
    ({'qos': 'fast'}, 'qos: expected one of reliable, sensor_data'),
    ({'qos_depth': 0}, 'qos_depth: 0 is outside [1, 100000]'),
    ({'sync_slop': 1}, 'sync_slop: expected a floating-point number'),
    ({'prior_lower': [1.0, 2.0]}, 'prior_lower: expected 1 value or 11'),
    ({'refine_min_samples': 500, 'refine_max_samples': 300},
     'refine_min_samples: 500 exceeds refine_max_samples'),
    ({'refine_when_busy': 'queue'}, 'refine_when_busy: expected one of reject, supersede'),
])
def test_invalid_parameters_exit_with_one_clear_line(params: dict[str, object],
                                                     message: str) -> None:
    with start_node(MODULE, params) as proc:
        rc = proc.wait(STARTUP_S)
        err = proc.stderr_text()
    assert rc == 2, err
    assert 'Traceback' not in err
    lines = [ln for ln in err.splitlines() if 'invalid configuration' in ln]
    assert len(lines) == 1 and message in lines[0], err
