"""estimator_node with config/real_seabed.yaml (the local map model, docs/real_seabed.md §8)."""

from __future__ import annotations

import signal
from pathlib import Path as FsPath

import numpy as np
from geometry_msgs.msg import PoseWithCovarianceStamped, TwistStamped
from ros_harness import ProbeNode, assert_clean_exit, latched_qos, reliable_qos, start_node
from sensor_msgs.msg import PointCloud2, Range

from wiener_mapping.ros.conversions import ns_to_stamp, point_cloud_fields

MODULE = 'wiener_mapping.ros.estimator_node'
NODE = '/estimator_node'
CONFIG = FsPath(__file__).resolve().parents[2] / 'config' / 'real_seabed.yaml'


def test_node_maps_with_the_local_model_and_stops_cleanly() -> None:
    with start_node(MODULE, {'map_rate_hz': 5.0}, params_file=CONFIG) as proc, \
            ProbeNode('real_seabed_probe') as probe:
        qos = reliable_qos(500)
        poses = probe.subscribe(PoseWithCovarianceStamped, f'{NODE}/pose', qos)
        maps = probe.subscribe(PointCloud2, f'{NODE}/map', latched_qos())
        vel = probe.node.create_publisher(TwistStamped, '/auv/velocity', qos)
        dep = probe.node.create_publisher(Range, '/auv/sonar/depth', qos)
        probe.wait_for(lambda: vel.get_subscription_count() > 0 and dep.get_subscription_count() > 0,
                       what='matching with estimator_node', process=proc)
        t0 = 10**9
        n = 40
        for k in range(n):
            stamp = t0 + k * 10**8
            v = TwistStamped()
            v.header.stamp = ns_to_stamp(stamp)
            v.twist.linear.x = 1.0
            vel.publish(v)
            r = Range()
            r.header.stamp = ns_to_stamp(stamp + 5 * 10**7)
            r.radiation_type = Range.ULTRASOUND
            r.range, r.variance, r.min_range, r.max_range = 40.0 + 0.1 * np.sin(k), 0.01, 0.5, 200.0
            dep.publish(r)
            if k % 5 == 4:
                probe.wait_for(lambda k=k: len(poses) >= k - 8, 15.0, what='poses', process=proc)
        probe.wait_for(lambda: len(poses) >= n - 2 and len(maps) > 0, 15.0,
                       what='poses and a map', process=proc)
        last = poses.messages[-1]
        cov = np.asarray(last.pose.covariance).reshape(6, 6)
        assert np.all(np.isfinite(cov)) and np.all(np.linalg.eigvalsh(cov[:2, :2]) > 0)
        assert 2.0 < last.pose.pose.position.x < 6.0          # 1 m/s for ~4 s from x = 0
        cloud = point_cloud_fields(maps.messages[-1])
        assert cloud['x'].size > 0 and np.all(np.isfinite(cloud['z']))
        # the seabed models mark the cells the survey informed (map.nc's mask)
        assert set(cloud) == {'x', 'y', 'z', 'depth_std', 'observed'}
        assert set(np.unique(cloud['observed'])) <= {0.0, 1.0}
        assert proc.stop(signal.SIGTERM) == 0
        assert_clean_exit(proc)
