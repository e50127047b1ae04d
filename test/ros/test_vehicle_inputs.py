"""Every input mode of estimator_node on one simulated vehicle survey, over real DDS.

One ``sim_node`` with ``vehicle_sensors`` publishes, for the same survey (docs/vehicle.md §5),
the map-frame velocity and sonar depth, the body-frame DVL twist, the IMU, the odometry, the
altimeter, the pressure and a 32-beam multibeam. Five ``estimator_node`` processes, one per
input mode, map it at the same time:

* ``map``: map-frame TwistStamped + Range (the reference);
* ``body``: body-frame TwistWithCovarianceStamped + Imu yaw, the DVL topic reached by ROS
  remapping (``-r``), not by a parameter;
* ``odometry``: nav_msgs/Odometry;
* ``pressure``: the altimeter Range + FluidPressure (seabed depth = vehicle depth + altitude);
* ``multibeam``: PointCloud2 returns + Imu + FluidPressure.

The vehicle changes depth all along (terrain following), so the two depth inputs must add the
vehicle depth to be right. The AHRS is noise-free here: on a 48 s survey the filter's transients
make the RMSE sensitive to any perturbation of the velocities (a 0.03° white yaw noise already
moves it by 20 %), so one survey cannot judge the heading noise; ``bench/vehicle_inputs.py``
compares body-frame and map-frame inputs with yaw noise over many surveys. Each estimator's position RMSE against the ground truth must be
within 1.2× the reference's on the same survey (plus 2 cm: the reference error is a few
centimetres, and a 1.2 factor of it is below the position noise one sonar period adds,
√(q·0.1 s) = 1.4 cm); the multibeam, which sees the seabed gradient, must not be worse.
"""

from __future__ import annotations

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from nav_msgs.msg import Odometry
from ros_harness import (ProbeNode, assert_clean_exit, reliable_qos, stamp_ns, start_node,
                         unique_namespace)

from wiener_mapping.metrics import track_errors

SIM = 'wiener_mapping_sim.sim_node'
ESTIMATOR = 'wiener_mapping.ros.estimator_node'

#: sim seconds of the survey; at speed 3 it takes 16 s of wall time.
DURATION = 48.0


def _modes(ns: str) -> dict[str, tuple[dict[str, object], dict[str, str]]]:
    """Per mode: the estimator's parameters and remaps (topics of the sim in ``ns``)."""
    # deep input queues: a loaded machine delays the estimators but must not make them drop
    common: dict[str, object] = {'initial_covariance': [0.01], 'process_noise': [0.002],
                                 'qos_depth': 5000, 'sync_queue_size': 200,
                                 'path_rate_hz': 0.0, 'map_rate_hz': 0.0,
                                 'velocity_topic': f'{ns}/auv/velocity',
                                 'depth_topic': f'{ns}/auv/sonar/depth',
                                 'imu_topic': f'{ns}/auv/imu',
                                 'odometry_topic': f'{ns}/auv/odometry',
                                 'vehicle_depth_topic': f'{ns}/auv/pressure',
                                 'multibeam_topic': f'{ns}/auv/multibeam/points'}
    return {
        'map': ({**common}, {}),
        'body': ({**common, 'motion_input': 'body_twist', 'velocity_topic': '/dvl',
                  'velocity_message': 'TwistWithCovarianceStamped', 'heading_variance': 2.5e-5},
                 {'/dvl': f'{ns}/auv/dvl/twist'}),
        'odometry': ({**common, 'motion_input': 'odometry'}, {}),
        'pressure': ({**common, 'vehicle_depth_input': 'pressure',
                      'depth_topic': f'{ns}/auv/altimeter', 'depth_min_period': 0.0}, {}),
        'multibeam': ({**common, 'sonar_input': 'multibeam', 'vehicle_depth_input': 'pressure',
                       'depth_min_period': 0.0}, {}),
    }


def test_every_input_mode_localizes_as_well_as_the_map_frame_inputs(request) -> None:
    ns = unique_namespace(request.node.name)
    modes = _modes(ns)
    # which estimators read each sensor topic: the sim starts once all of them subscribe (its
    # own wait covers only velocity and sonar depth, read by three modes each)
    readers = {'auv/velocity': 3, 'auv/sonar/depth': 3, 'auv/dvl/twist': 1, 'auv/imu': 2,
               'auv/odometry': 1, 'auv/altimeter': 1, 'auv/pressure': 2,
               'auv/multibeam/points': 1}
    sim_params = {'speed_factor': 3.0, 'duration_sec': DURATION, 'seed': 3, 'qos_depth': 5000,
                  'vehicle_sensors': True, 'multibeam_beams': 32, 'sonar_rate_hz': 10.0,
                  'heading_std': 0.0,
                  'process_noise_density': 0.002,
                  'wait_for_subscribers': readers['auv/velocity'],
                  'wait_for_ground_truth_subscribers': 1,
                  'wait_for_subscribers_timeout_sec': 60.0}
    estimators = {name: start_node(ESTIMATOR, params,
                                   remaps={'__ns': f'{ns}/{name}', **remaps})
                  for name, (params, remaps) in modes.items()}
    try:
        with ProbeNode('vehicle_probe') as probe:
            truth = probe.subscribe(PoseStamped, f'{ns}/auv/ground_truth/pose',
                                    reliable_qos(2000))
            poses = {name: probe.subscribe(PoseWithCovarianceStamped,
                                           f'{ns}/{name}/estimator_node/pose',
                                           reliable_qos(2000)) for name in modes}
            odometry = probe.subscribe(Odometry, f'{ns}/multibeam/estimator_node/odometry',
                                       reliable_qos(2000))
            for name, proc in estimators.items():
                probe.wait_for(lambda n=name: probe.node.count_publishers(
                    f'{ns}/{n}/estimator_node/pose') > 0, 60.0, what=f'{name} estimator',
                    process=proc)
            for topic, n in readers.items():
                probe.wait_for(lambda t=f'{ns}/{topic}', n=n: probe.node.count_subscribers(t)
                               >= n, 60.0, what=f'{n} subscribers on {topic}')
            with start_node(SIM, sim_params, remaps={'__ns': ns}) as sim:
                probe.wait_for(lambda: sim.poll() is not None, 120.0 + DURATION,
                               what='the end of the survey', process=None)
                assert_clean_exit(sim)
                # every estimator works through its queue to the end of the survey (its pace
                # depends on the free CPU, not what it computes)
                end = stamp_ns(truth.messages[-1].header.stamp) - 300_000_000

                def done() -> bool:
                    return all(p.messages and stamp_ns(p.messages[-1].header.stamp) >= end
                               for p in poses.values())
                probe.wait_for(done, 120.0, what='every estimator at the end of the survey')
                n_expected = int(DURATION * 10) - 10
        truth_ns = np.array([stamp_ns(m.header.stamp) for m in truth.messages])
        truth_xy = np.array([[m.pose.position.x, m.pose.position.y] for m in truth.messages])
        rmse = {}
        for name, inbox in poses.items():
            st = np.array([stamp_ns(m.header.stamp) for m in inbox.messages])
            xy = np.array([[m.pose.pose.position.x, m.pose.pose.position.y]
                           for m in inbox.messages])
            err = track_errors(st, xy, truth_ns, truth_xy)
            assert err.error.shape[0] >= n_expected - 5, name
            rmse[name] = float(np.sqrt(np.mean(np.sum(err.error ** 2, axis=1))))
        ref = rmse['map']
        assert ref < 0.2, rmse
        for name, value in rmse.items():
            assert value <= 1.2 * ref + 0.02, (name, rmse)
        assert rmse['multibeam'] <= ref + 0.01, rmse
        # ~/odometry carries the corrected pose of ~/pose, in map with the configured child frame
        assert len(odometry) >= n_expected - 5
        last = odometry.messages[-1]
        assert last.header.frame_id == 'map' and last.child_frame_id == 'base_link'
        match = [p for p in poses['multibeam'].messages if p.header.stamp == last.header.stamp]
        assert match and match[0].pose.pose.position.x == pytest.approx(
            last.pose.pose.position.x)
    finally:
        for proc in estimators.values():
            proc.stop()
        for name, proc in estimators.items():
            err = proc.stderr_text()
            assert 'Traceback' not in err, (name, err)
            assert 'callback failed' not in err, (name, err)
            proc.close()
