"""Offline mapping and the live node agree on the same bag: same updates, same estimate, same
messages.

The first test compares the node's rclpy message path with the offline bag without DDS: the
bag's input messages are deserialized by rclpy, as the node receives them, fed to a mapper, and
the node's own sink (``estimator_node.ros_sink``, publishing into lists) builds the messages;
the refined outputs are the serialized messages the node's refine server publishes
(``io.cdr.encode_refined``), and the sink's rclpy-built ones must decode to the same; decoded,
they must equal the offline bag's messages field by field (the offline bag's per-pose
``refined/pose`` messages, which the node does not publish, are checked against the path).

A short survey bag (the lawnmower_2hz recipe at 5 Hz sonar for 40 s: stamp jitter, dropouts and
outliers included) is replayed with ``bag_replay`` into an ``estimator_node`` process; a probe
collects its ``~/theta`` and ``~/pose`` outputs. ``map_bag`` maps the same bag with the same
config/estimator.yaml, without DDS. The node gets that file's values as ``-p`` arguments and
every topic of the test lives under a namespace of its own, so that a node of a concurrent test
run that happens to share the ROS domain cannot feed it.

Tolerance: the node receives the bag's raw CDR bytes, so it sees the float32 Range fields exactly
as the bag stores them, and both sides run the same pipeline code on the same values in the
same order. The estimates can then differ only by floating-point reduction order inside numpy
(the node runs with one BLAS thread, the test process may not), which stays below 1e-12 m over a
few hundred updates. The test allows 1e-9 m on every θ̂ component and position: three orders
above that, and six below the estimator's own accuracy (θ error ~1e-3 m^2), so any difference in
what was fed (a lost, reordered or differently converted message) fails it.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from typing import Any

import numpy as np
import pytest
from geometry_msgs.msg import PoseWithCovarianceStamped, TwistStamped
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import Range
from ros_harness import (NodeProcess, ProbeNode, assert_clean_exit, reliable_qos, stamp_ns,
                         start_node)
from std_msgs.msg import Float64MultiArray

from helpers import plain
from wiener_mapping.io import cdr, messages
from wiener_mapping.io.bags import deserialize, open_bag, read_messages
from wiener_mapping.ros.conversions import message_class
from wiener_mapping.ros.estimator_node import ros_sink
from wiener_mapping.stream.mapper import OnlineMapper
from wiener_mapping.tools.offline import OutputSettings, load_node_settings, map_bag
from wiener_mapping.ros.params import MAPPER_PARAMETERS, NODE_PARAMETERS, NodeSettings
from wiener_mapping_sim.make_sample_bags import SAMPLE_BAGS, write_survey_bag

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / 'config' / 'estimator.yaml'
TOLERANCE_M = 1e-9
RATE = 4.0          # replay speed: 40 s of bag in 10 s


def _node_params(settings: NodeSettings, ns: str) -> dict[str, object]:
    """The settings as ``-p`` values (floats as floats, lists as float lists), topics in ``ns``."""
    out: dict[str, object] = {}
    for name, spec in {**MAPPER_PARAMETERS, **NODE_PARAMETERS}.items():
        source = settings.mapper if name in MAPPER_PARAMETERS else settings
        value = getattr(source, name)
        if value is None or value == '':
            continue
        if spec.default is None or isinstance(spec.default, list):
            value = [float(v) for v in np.ravel(value)]
        out[name] = value
    out.update(velocity_topic=f'{ns}/auv/velocity', depth_topic=f'{ns}/auv/sonar/depth',
               qos_depth=1000)
    return out


@pytest.fixture(scope='module')
def short_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    recipe = next(b for b in SAMPLE_BAGS if b.name == 'lawnmower_2hz')
    path = tmp_path_factory.mktemp('vs_node') / 'short'
    write_survey_bag(path, {**recipe.parameters, 'sonar_rate_hz': 5.0}, 40.0)
    return path


class _Collect:
    """Stands in for a publisher: keeps what the node would publish."""

    def __init__(self, name: str, out: list[tuple[str, Any]]) -> None:
        self._name, self._out = name, out

    def publish(self, msg: Any) -> None:
        self._out.append((self._name, msg))


def test_offline_bag_holds_the_messages_the_node_builds(short_bag: Path, tmp_path: Path) -> None:
    settings, _ = load_node_settings(CONFIG)
    map_bag(short_bag, tmp_path / 'offline', config=settings.mapper, progress=False,
            refine=True, output=OutputSettings.from_node(settings))
    offline = read_messages(tmp_path / 'offline' / 'estimates')

    # the node's path: rclpy messages in, the node's readers, mapper and sink, rclpy messages out
    published: list[tuple[str, Any]] = []
    sink = ros_sink({name: _Collect(name, published) for name in messages.OUTPUTS},
                    settings.map_frame, settings.unobserved_variance)
    mapper = OnlineMapper(settings.mapper, theta_cov_in_updates=True)   # as the node
    with open_bag(short_bag) as bag:
        for m in bag.messages([settings.velocity_topic, settings.depth_topic]):
            if m.topic == settings.velocity_topic:
                updates = mapper.add_velocity(*messages.velocity_sample(
                    deserialize_message(m.raw, TwistStamped)))
            else:
                updates = mapper.add_depth(*messages.depth_sample(
                    deserialize_message(m.raw, Range)))
            if updates and not published:
                sink.basis(0, mapper.basis.frequencies)
            sink.updates(updates)
    stamps, positions = mapper.path()
    sink.path(stamps, positions)
    sink.map(int(stamps[-1]), mapper.seabed_grid(settings.map_resolution, settings.map_margin,
                                                 settings.map_max_points))
    result = mapper.refine()
    built: list[tuple[str, Any]] = []
    ros_sink({name: _Collect(name, built) for name in messages.OUTPUTS}, settings.map_frame,
             settings.unobserved_variance).refined(int(stamps[-1]), result)
    raw = cdr.encode_refined(result, settings.map_frame, int(stamps[-1]))   # what the node sends
    for name, msg in built:
        cls = message_class(messages.OUTPUTS[name].msgtype)
        node_msg = deserialize_message(raw[name], cls)
        assert plain(deserialize(serialize_message(msg), messages.OUTPUTS[name].msgtype)) == \
            plain(deserialize(raw[name], messages.OUTPUTS[name].msgtype)), name
        published.append((name, node_msg))

    per_pose = [m for m in offline if m.topic == '/estimator_node/refined/pose']
    offline = [m for m in offline if m.topic != '/estimator_node/refined/pose']
    assert len(per_pose) == result.samples
    np.testing.assert_array_equal(
        [[m.msg.pose.pose.position.x, m.msg.pose.pose.position.y] for m in per_pose],
        result.states)
    assert len(offline) == len(published) > 3 * 150
    for (name, node_msg), m in zip(published, offline):
        assert m.topic == f'/estimator_node/{name}'
        assert m.msgtype == messages.OUTPUTS[name].msgtype
        node = deserialize(serialize_message(node_msg), m.msgtype)   # decoded, never raw bytes
        assert plain(node) == plain(m.msg), (name, m.timestamp_ns)


def test_offline_map_equals_the_node_on_a_replayed_bag(short_bag: Path, tmp_path: Path) -> None:
    settings, _ = load_node_settings(CONFIG)
    summary = map_bag(short_bag, tmp_path / 'offline', config=settings.mapper, progress=False,
                      output=OutputSettings.from_node(settings))
    n = summary['samples']
    assert n > 150 and summary['outliers'] > 0     # the bag exercises the gate as well
    offline: dict[str, list] = {}
    for m in read_messages(tmp_path / 'offline' / 'estimates',
                           ['/estimator_node/theta', '/estimator_node/pose']):
        offline.setdefault(m.topic, []).append(m.msg)
    off_theta = np.array([m.data for m in offline['/estimator_node/theta']])
    off_pose = offline['/estimator_node/pose']

    ns = f'/t_offline_vs_node_{os.getpid()}'
    node_ns = f'{ns}/estimator_node'
    with start_node('wiener_mapping.ros.estimator_node', _node_params(settings, ns),
                    remaps={'__ns': ns}) as node, ProbeNode('offline_vs_node') as probe:
        thetas = probe.subscribe(Float64MultiArray, f'{node_ns}/theta', reliable_qos(5000))
        poses = probe.subscribe(PoseWithCovarianceStamped, f'{node_ns}/pose',
                                reliable_qos(5000))
        probe.wait_for(lambda: probe.node.count_publishers(f'{node_ns}/theta') > 0
                       and probe.node.count_subscribers(f'{ns}/auv/sonar/depth') > 0,
                       what='estimator_node on the graph', process=node)
        with NodeProcess([sys.executable, '-m', 'wiener_mapping.ros.bag_replay', str(short_bag),
                          '--rate', str(RATE), '--topics', '/auv/velocity', '/auv/sonar/depth',
                          '--wait-for-subscribers', '15', '--ros-args',
                          '-r', f'/auv/velocity:={ns}/auv/velocity',
                          '-r', f'/auv/sonar/depth:={ns}/auv/sonar/depth']) as replay:
            probe.wait_for(lambda: replay.poll() is not None, 60.0, what='the replay to finish')
            assert_clean_exit(replay)
            assert 'without subscribers' not in replay.stderr_text()
            probe.wait_for(lambda: len(thetas) >= n and len(poses) >= n, 15.0,
                           what=f'{n} updates from the node', process=node)
            probe.spin_for(0.5)    # nothing more may come
        assert node.stop() == 0

    assert len(thetas) == n and len(poses) == n
    node_theta = np.array([m.data for m in thetas.messages])
    assert [stamp_ns(p.header.stamp) for p in poses.messages] == \
        [stamp_ns(p.header.stamp) for p in off_pose]
    np.testing.assert_allclose(node_theta, off_theta, rtol=0, atol=TOLERANCE_M)
    np.testing.assert_allclose(node_theta[-1], summary['theta'], rtol=0, atol=TOLERANCE_M)
    node_xy = np.array([[p.pose.pose.position.x, p.pose.pose.position.y] for p in poses.messages])
    off_xy = np.array([[p.pose.pose.position.x, p.pose.pose.position.y] for p in off_pose])
    np.testing.assert_allclose(node_xy, off_xy, rtol=0, atol=TOLERANCE_M)
