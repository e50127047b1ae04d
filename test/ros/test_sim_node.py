"""End-to-end tests of the simulator node: a real process, real DDS, a real rclpy subscriber."""

from __future__ import annotations

import math
import re
import signal
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import yaml
from geometry_msgs.msg import PoseStamped, TwistStamped
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import PointCloud2, Range
from std_msgs.msg import Float64MultiArray

from ros_harness import (
    NodeProcess,
    ProbeNode,
    assert_clean_exit,
    latched_qos,
    stamp_ns,
    start_node,
    unique_namespace,
)
from wiener_mapping.io.messages import cloud_points
from wiener_mapping.models import FourierBasis, thesis_frequencies

MODULE = 'wiener_mapping_sim.sim_node'
CONFIG = Path(__file__).resolve().parents[2] / 'config' / 'sim.yaml'
NS = 1_000_000_000

SPEED = 20.0
Q = 0.02            # m²/s
SONAR_VAR = 0.04    # m²
RUN_PARAMS = {'speed_factor': SPEED, 'sonar_rate_hz': 2.0, 'process_noise_density': Q,
              'sonar_variance': SONAR_VAR, 'seed': 3, 'min_range': 1.0, 'max_range': 120.0,
              'field_of_view': 0.2}


@dataclass
class Capture:
    """What a probe received from one running simulator."""

    proc: NodeProcess
    probe: ProbeNode
    launched_wall_ns: int
    velocity: list[TwistStamped]
    sonar: list[Range]
    pose: list[PoseStamped]
    velocity_arrivals: list[float]


def _stamps(msgs) -> np.ndarray:
    return np.array([stamp_ns(m.header.stamp) for m in msgs], dtype=np.int64)


def _spacing_ok(stamps: np.ndarray, period_ns: int) -> None:
    d = np.diff(stamps)
    assert np.median(d) == period_ns
    # a message the probe lost leaves a whole gap; how many it loses depends on the machine's
    # load, not on the simulator, so the rate is asserted by the median spacing only
    assert np.all(d > 0) and np.all(d % period_ns == 0)


def _namespace(request: pytest.FixtureRequest) -> dict[str, str]:
    """A remap putting the node in a namespace of its own, so no two tests share topics."""
    return {'__ns': unique_namespace(request.node.name)}


@pytest.fixture(scope='class')
def run():
    """A simulator at 20x with 2 Hz sonar, and a probe that captured a few hundred messages."""
    launched = time.time_ns()
    with start_node(MODULE, RUN_PARAMS) as proc, ProbeNode('capture') as probe:
        vel = probe.subscribe(TwistStamped, '/auv/velocity')
        son = probe.subscribe(Range, '/auv/sonar/depth')
        pose = probe.subscribe(PoseStamped, '/auv/ground_truth/pose')
        probe.wait_for(lambda: len(vel) >= 400 and len(pose) >= 400 and len(son) >= 60,
                       timeout=120.0, what='400 velocity/pose and 60 sonar messages',
                       process=proc)
        yield Capture(proc, probe, launched, vel.snapshot(), son.snapshot(), pose.snapshot(),
                      list(vel.arrivals))
        proc.stop(signal.SIGINT)
        assert_clean_exit(proc)


class TestRunningSimulator:
    """One simulator process shared by these tests; it is stopped before the tests below."""

    def test_velocity_at_10_hz_in_sim_time(self, run):
        _spacing_ok(_stamps(run.velocity), NS // 10)
        _spacing_ok(_stamps(run.pose), NS // 10)


    def test_sonar_at_2_hz_in_sim_time(self, run):
        _spacing_ok(_stamps(run.sonar), NS // 2)


    def test_speed_factor_scales_sim_time_against_wall_time(self, run):
        stamps = _stamps(run.velocity)
        sim_elapsed = (stamps[-1] - stamps[0]) / NS
        wall_elapsed = run.velocity_arrivals[-1] - run.velocity_arrivals[0]
        assert 0.6 * SPEED < sim_elapsed / wall_elapsed < 1.4 * SPEED


    def test_stamps_are_monotonic_nonzero_and_start_at_wall_time(self, run):
        for msgs in (run.velocity, run.sonar, run.pose):
            s = _stamps(msgs)
            assert np.all(s > 0) and np.all(np.diff(s) > 0)
            # default start_time_sec: wall time at startup; sim time then runs ahead 20x
            assert s[0] >= run.launched_wall_ns
            assert s[0] < time.time_ns() + 10 * 60 * NS


    def test_range_messages_are_filled_to_spec(self, run):
        for m in run.sonar:
            assert m.header.frame_id == 'sonar'
            assert m.radiation_type == Range.ULTRASOUND
            assert m.min_range == pytest.approx(1.0) and m.max_range == pytest.approx(120.0)
            assert m.field_of_view == pytest.approx(0.2)
            assert m.variance == pytest.approx(SONAR_VAR, rel=1e-6)
            assert math.isfinite(m.range) and 0 < m.min_range <= m.range <= m.max_range


    def test_velocity_and_pose_frames(self, run):
        assert {m.header.frame_id for m in run.velocity} == {'map'}
        assert {m.header.frame_id for m in run.pose} == {'map'}
        speeds = [math.hypot(m.twist.linear.x, m.twist.linear.y) for m in run.velocity]
        assert speeds == pytest.approx([1.5] * len(speeds))  # default lawnmower at 1.5 m/s
        assert {m.twist.linear.z for m in run.velocity} == {0.0}
        assert {m.pose.orientation.w for m in run.pose} == {1.0}


    def test_latched_ground_truth_reaches_a_late_subscriber(self, run):
        probe = run.probe
        theta_in = probe.subscribe(Float64MultiArray, '/auv/ground_truth/theta', latched_qos())
        freq_in = probe.subscribe(Float64MultiArray, '/auv/ground_truth/frequencies', latched_qos())
        prior_in = probe.subscribe(Float64MultiArray, '/auv/ground_truth/prior_box', latched_qos())
        probe.wait_for(lambda: len(theta_in) and len(freq_in) and len(prior_in),
                       what='latched ground truth', process=run.proc)
        theta = theta_in.messages[0]
        assert [(d.label, d.size, d.stride) for d in theta.layout.dim] == [('theta', 11, 11)]
        assert theta.data[0] == 40.0 and all(0.2 <= v <= 0.8 for v in theta.data[1:])
        freq = freq_in.messages[0]
        assert [(d.label, d.size, d.stride) for d in freq.layout.dim] == [('theta', 11, 22),
                                                                          ('axis', 2, 2)]
        np.testing.assert_allclose(np.reshape(freq.data, (11, 2)), thesis_frequencies())
        prior = prior_in.messages[0]
        assert [d.label for d in prior.layout.dim] == ['bound', 'theta']
        lower, upper = np.reshape(prior.data, (2, 11))
        np.testing.assert_allclose(lower, [35.0] + [0.2] * 10)
        np.testing.assert_allclose(upper, [45.0] + [0.8] * 10)
        _check_measurements_against_truth(run, np.array(theta.data))


def _check_measurements_against_truth(run: Capture, theta: np.ndarray) -> None:
    """Pose and sonar obey the Wiener model with the published θ (loose: few samples)."""
    pose = {stamp_ns(m.header.stamp): (m.pose.position.x, m.pose.position.y) for m in run.pose}
    vel = {stamp_ns(m.header.stamp): (m.twist.linear.x, m.twist.linear.y) for m in run.velocity}
    steps = []
    for t, x in pose.items():
        nxt = pose.get(t + NS // 10)
        if nxt is not None and t in vel:
            steps.append(np.subtract(nxt, x) - 0.1 * np.asarray(vel[t]))
    w = np.array(steps)
    assert w.shape[0] > 300
    ratio = w.var(axis=0) / (Q * 0.1)
    assert np.all((ratio > 0.5) & (ratio < 1.5)), ratio
    basis = FourierBasis.preset('thesis')
    residuals = []
    for m in run.sonar:
        x = pose.get(stamp_ns(m.header.stamp))  # 2 Hz pings fall on 10 Hz ticks (no jitter)
        if x is not None:
            residuals.append(m.range - float(basis.depth(theta, x)))
    r = np.array(residuals)
    assert r.size > 50
    assert np.abs(r).max() < 6 * math.sqrt(SONAR_VAR)
    assert 0.3 < r.var() / SONAR_VAR < 3.0


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_signal_stops_the_node_cleanly(sig, request):
    # Also proves that config/sim.yaml loads (a parse error would fail startup). Its plain
    # 'sim_node:' key only applies in the root namespace, so only the topic is moved aside.
    topic = _namespace(request)['__ns'] + '/velocity'
    with start_node(MODULE, {'speed_factor': 20.0}, params_file=CONFIG,
                    remaps={'auv/velocity': topic}) as proc, ProbeNode() as probe:
        inbox = probe.subscribe(TwistStamped, topic)
        probe.wait_for_messages(inbox, 20, process=proc)  # up and publishing under load
        rc = proc.stop(sig)
        assert proc.signals_sent == [signal.Signals(sig).name], 'needed escalation'
        assert rc == 0
        assert_clean_exit(proc)


def _run_to_exit(params: dict, request: pytest.FixtureRequest,
                 timeout: float = 15.0) -> NodeProcess:
    with start_node(MODULE, params, remaps=_namespace(request)) as proc:
        if proc.wait(timeout) is None:
            proc.stop()
    return proc


@pytest.mark.parametrize(('params', 'message'), [
    ({'sonar_rate_hz': 0.0}, r'sonar_rate_hz: 0\.0 is outside \[0\.01, 1000\] Hz'),
    ({'sonar_rate_hz': 2}, r'sonar_rate_hz: expected a floating-point number \(write 2\.0'),
    ({'trajectory': 'spiral'}, r'trajectory: expected one of multisine, lawnmower, random_walk'),
    ({'dropout_probability': 1.5}, r'dropout_probability: 1\.5 is outside \[0, 1\]'),
    ({'sonar_rate_hz': 2.0, 'sonar_jitter_sec': 0.3},
     r'sonar_jitter_sec: must be below half the sonar period'),
    ({'min_range': -5.0}, r'min_range: a Range cannot be negative'),
    ({'seabed': 'explicit', 'theta': [40.0, 1.0]}, r'theta: expected shape \(11,\)'),
    ({'lawnmower_leg_spacing': 50.0}, r'leg_length: must exceed leg_spacing'),
], ids=['zero-rate', 'int-for-float', 'bad-choice', 'probability', 'jitter', 'negative-min',
        'theta-size', 'geometry'])
def test_invalid_parameter_exits_nonzero_with_one_clear_line(params, message, request):
    proc = _run_to_exit(params, request)
    assert_clean_exit(proc, expected=2)
    fatal = [ln for ln in proc.stderr_text().splitlines() if 'FATAL' in ln]
    assert len(fatal) == 1, proc.stderr_text()
    assert re.search(message, fatal[0]), fatal[0]


def test_thesis_seabed_with_negative_depths_is_refused_at_startup(request):
    proc = _run_to_exit({'seabed': 'thesis'}, request)
    assert_clean_exit(proc, expected=2)
    err = proc.stderr_text()
    assert "seabed 'thesis' has negative depths" in err and 'allow_negative_ranges' in err


def test_thesis_seabed_publishes_raw_negative_ranges_only_when_allowed(request):
    params = {'seabed': 'thesis', 'allow_negative_ranges': True, 'min_range': -200.0,
              'speed_factor': 20.0, 'trajectory': 'random_walk'}
    ns = _namespace(request)
    with start_node(MODULE, params, remaps=ns) as proc, ProbeNode() as probe:
        inbox = probe.subscribe(Range, ns['__ns'] + '/auv/sonar/depth')
        probe.wait_for(lambda: sum(m.range < 0 for m in inbox.messages) >= 5,
                       what='negative raw ranges', process=proc)
        assert 'allow_negative_ranges is set' in proc.stderr_text()
        assert all(math.isfinite(m.range) for m in inbox.messages)
        assert proc.stop() == 0


def test_duration_stops_publishing_and_exits_zero_with_clock_and_jitter(request):
    start, duration, jitter = 1000.0, 60.0, 0.02
    params = {'start_time_sec': start, 'duration_sec': duration, 'speed_factor': 10.0,
              'publish_clock': True, 'sonar_jitter_sec': jitter}
    ns = _namespace(request)
    with start_node(MODULE, params, remaps=ns) as proc, ProbeNode() as probe:
        vel = probe.subscribe(TwistStamped, ns['__ns'] + '/auv/velocity')
        son = probe.subscribe(Range, ns['__ns'] + '/auv/sonar/depth')
        clk = probe.subscribe(Clock, '/clock')  # absolute: not moved by the namespace
        # 6 s of wall time at 10x; the node's start and a loaded machine add to it (it took > 20 s)
        probe.wait_for(lambda: proc.poll() is not None, timeout=120.0, what='exit at duration')
        last_ns = int((start + duration) * NS)
        probe.wait_for(lambda: bool(vel.messages) and
                       stamp_ns(vel.messages[-1].header.stamp) == last_ns, timeout=30.0,
                       what='the final velocity message')
        assert_clean_exit(proc)
        assert 'duration of 60 s reached' in proc.stderr_text()
    v = _stamps(vel.messages)
    assert v.min() >= start * NS and v.max() == last_ns and np.all(np.diff(v) == NS // 10)
    c = np.array([stamp_ns(m.clock) for m in clk.messages])
    assert c.size > 0 and np.all(np.diff(c) > 0) and start * NS <= c.min() and c.max() <= last_ns
    s = _stamps(son.messages) - int(start * NS)
    offset = s - np.round(s / (NS // 10)).astype(np.int64) * (NS // 10)
    assert np.all(np.diff(s) > 0)
    assert np.abs(offset).max() <= jitter * NS + 1 and np.abs(offset).max() > jitter * NS / 4


def test_config_file_lists_every_parameter_with_its_default():
    from wiener_mapping_sim.sim_node import PARAMETERS

    text = CONFIG.read_text()
    params = yaml.safe_load(text)['sim_node']['ros__parameters']
    for name, spec in PARAMETERS.items():
        if spec.default is None:  # no default: documented as a comment only
            assert f'# {name}:' in text
            continue
        assert name in params, name
        assert params[name] == spec.default and type(params[name]) is type(spec.default), name
    assert set(params) <= set(PARAMETERS)
    assert '/**/sim_node:' in text
    assert PARAMETERS['lawnmower_leg_spacing'].default == 2.3


def test_real_seabed_pings_are_the_rescaled_elevation_model(request):
    """seabed 'real': the depths are the bicubic interpolant of the rescaled DEM at the true
    positions (docs/real_seabed.md §1), within the sonar noise; no coefficients are latched."""
    from wiener_mapping_sim.sim_node import PARAMETERS, SimConfig, real_seabed

    params = {'seabed': 'real', 'terrain_source': 'jacksboro', 'terrain_window_row': 40,
              'terrain_window_col': 60, 'terrain_relief_std': 1.5, 'terrain_mean_depth': 30.0,
              'lawnmower_leg_length': 40.0, 'lawnmower_leg_spacing': 4.0, 'lawnmower_n_legs': 6,
              'speed_factor': SPEED, 'sonar_rate_hz': 2.0, 'sonar_variance': SONAR_VAR,
              'seed': 5}
    values = {k: ([] if v.default is None else v.default) for k, v in PARAMETERS.items()}
    seabed = real_seabed(SimConfig({**values, **params}))
    ns = _namespace(request)
    with start_node(MODULE, params, remaps=ns) as proc, ProbeNode() as probe:
        son = probe.subscribe(Range, ns['__ns'] + '/auv/sonar/depth')
        pose = probe.subscribe(PoseStamped, ns['__ns'] + '/auv/ground_truth/pose')
        theta = probe.subscribe(Float64MultiArray, ns['__ns'] + '/auv/ground_truth/theta',
                                latched_qos())
        grid = probe.subscribe(PointCloud2, ns['__ns'] + '/auv/ground_truth/seabed',
                               latched_qos())
        probe.wait_for(lambda: len(son) >= 30 and len(pose) >= 160 and len(grid) == 1,
                       timeout=120.0,
                       what='30 pings over the real seabed', process=proc)
        assert 'seabed \'real\'' in proc.stderr_text() and 'jacksboro' in proc.stderr_text()
        assert proc.stop() == 0
        assert len(theta) == 0
    # the latched truth: every node of the rescaled grid (float32), rows in y then x
    _, nodes, frame = cloud_points(grid.snapshot()[0])
    assert frame == 'map' and nodes.shape == (seabed.depths.size, 3)
    assert np.allclose(nodes[:, 2], seabed.depths.ravel(), atol=1e-4)
    at = {stamp_ns(m.header.stamp): (m.pose.position.x, m.pose.position.y) for m in pose.snapshot()}
    pairs = [(m.range, at[stamp_ns(m.header.stamp)]) for m in son.snapshot()
             if stamp_ns(m.header.stamp) in at]
    assert len(pairs) >= 25
    depth = np.array([p[0] for p in pairs])
    truth = seabed.depth(np.array([p[1] for p in pairs]))
    # the noise is N(0, 0.04 m²): beyond 5 σ = 1 m in 30 pings has probability ~1e-5
    assert np.max(np.abs(depth - truth)) < 5.0 * math.sqrt(SONAR_VAR)
    assert np.std(truth) > 0.3     # the track crosses relief, not a flat patch


def test_real_seabed_without_a_box_is_refused_for_other_trajectories(request):
    proc = _run_to_exit({'seabed': 'real', 'trajectory': 'random_walk'}, request)
    assert_clean_exit(proc, expected=2)
    assert "terrain_box: seabed 'real' with trajectory 'random_walk' needs the box" in \
        proc.stderr_text()
