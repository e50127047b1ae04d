"""``wiener-mapping map`` on a bag of every vehicle input mode equals the node on the same data.

The bag is the simulator's vehicle survey (``vehicle_sensors``: body-frame DVL, IMU, odometry,
altimeter, pressure, 32-beam multibeam; docs/vehicle.md §5), written by the package's bag
writer from the messages ``sim_node`` publishes (``make_sample_bags.write_survey_bag``), with
sonar stamp jitter and dropouts, so the stamp merge reorders and the vertical matcher pairs.
For each input mode a ``--params`` file chooses the inputs as it would for ``estimator_node``,
and ``run_map`` (what ``wiener-mapping map BAG --params FILE`` runs) maps the bag.

The node's side is its own message path without DDS: the bag's messages deserialized by rclpy
(as the node receives them), handed to the node's subscriptions (``ros.inputs``) through the
node's ``Inbox`` in log order, taken as the worker takes them. Both sides then run the same
handlers, mapper and filter on the same values in the same order, so the estimates can differ
only by the floating-point reduction order inside numpy (below 1e-12 m over a few hundred
updates); 1e-9 m on every position is three orders above that, and any message lost,
reordered or read differently fails it.

The last test is the accuracy acceptance of ``test/ros/test_vehicle_inputs.py`` offline, on
this bag: each mode's position RMSE within 1.2× the map-frame inputs' (+2 cm). Measured: every
single-beam mode 0.058 m, the multibeam 0.066 m (with the vehicle depth taken at the nearest
sample instead of interpolated, docs/vehicle.md §3, the multibeam was at 0.65 m).

The products record the vertical datum and the map origin: with a vehicle-depth input the
depths are below ``vertical_datum`` (map.nc ``vertical_datum`` and the CF standard name, the
summary's settings), without one below the survey plane.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from rclpy.serialization import deserialize_message
from scipy.io import netcdf_file

from wiener_mapping.io.bags import open_bag, read_messages
from wiener_mapping.io.messages import stamp_to_ns
from wiener_mapping.io.params_file import load_node_settings
from wiener_mapping.ros.estimator_node import Inbox
from wiener_mapping.ros.inputs import input_subscriptions
from wiener_mapping.stream.mapper import OnlineMapper
from wiener_mapping.stream.vehicle import VehicleInputs
from wiener_mapping.tools.offline import run_map
from wiener_mapping_sim.make_sample_bags import write_survey_bag

TOLERANCE_M = 1e-9
ORIGIN = [43.6, 7.3]

#: sim_node parameters of the survey: 20 s at 10 Hz, pings at times jittered by ±20 ms between
#: the ticks and 5 % of them lost (so the merge reorders and the vertical matcher pairs and
#: interpolates), the AHRS noise-free as in test/ros/test_vehicle_inputs.py (so the accuracy
#: test below compares like with like).
SIM = {'vehicle_sensors': True, 'multibeam_beams': 32, 'sonar_rate_hz': 10.0, 'seed': 5,
       'heading_std': 0.0, 'process_noise_density': 0.002, 'sonar_jitter_sec': 0.02,
       'dropout_probability': 0.05}

COMMON: dict[str, Any] = {'initial_covariance': [0.01], 'process_noise': [0.002],
                          'sync_queue_size': 200, 'map_origin': ORIGIN}

MODES: dict[str, dict[str, Any]] = {
    'map': {},
    'body': {'motion_input': 'body_twist', 'velocity_topic': '/auv/dvl/twist',
             'velocity_message': 'TwistWithCovarianceStamped', 'heading_variance': 2.5e-5},
    'odometry': {'motion_input': 'odometry'},
    'pressure': {'vehicle_depth_input': 'pressure', 'depth_topic': '/auv/altimeter',
                 'depth_min_period': 0.0},
    'multibeam': {'sonar_input': 'multibeam', 'vehicle_depth_input': 'pressure',
                  'depth_min_period': 0.0},
}


@pytest.fixture(scope='module')
def vehicle_bag(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp('vehicle_bag') / 'survey'
    write_survey_bag(path, SIM, 20.0)
    return path


def _params(folder: Path, mode: str) -> Path:
    path = folder / f'{mode}.yaml'
    path.write_text(yaml.safe_dump(
        {'estimator_node': {'ros__parameters': {**COMMON, **MODES[mode]}}}))
    return path


def _node_path(bag: Path, params: Path) -> tuple[np.ndarray, np.ndarray, OnlineMapper]:
    """The node's inputs on the bag: rclpy messages, its subscriptions, its inbox."""
    settings, _ = load_node_settings(params)
    mapper = OnlineMapper(settings.mapper)
    vehicle = VehicleInputs(mapper, settings.vehicle, settings.mapper.sync_queue_size)
    subs = {s.topic: s for s in input_subscriptions(settings, mapper, vehicle)}
    # an inbox that never releases on a wall-clock timeout: the order is the stamps', as in a
    # node whose inputs all keep arriving
    inbox = Inbox(math.inf)
    stamps: list[int] = []
    xy: list[np.ndarray] = []

    def work(items: list[tuple[int, int, Any, float]]) -> None:
        for _, _, (handler, msg), _ in items:
            for u in handler(msg):
                stamps.append(u.stamp_ns)
                xy.append(u.position)

    with open_bag(bag) as b:
        for m in b.messages(list(subs)):
            sub = subs[m.topic]
            msg = deserialize_message(m.raw, sub.msgtype)
            inbox.put(stamp_to_ns(msg.header.stamp), sub.stream, (sub.handler, msg))
            work(inbox.take(1 << 20, 0.0))
    work(inbox.flush())
    return np.array(stamps), np.array(xy), mapper


@pytest.mark.parametrize('mode', [m for m in MODES if m != 'map'])
def test_offline_map_equals_the_node_in_every_vehicle_input_mode(
        vehicle_bag: Path, tmp_path: Path, mode: str) -> None:
    params = _params(tmp_path, mode)
    summary, ignored = run_map(vehicle_bag, tmp_path / 'out', params_file=params,
                               progress=False)
    assert ignored == []
    poses = list(read_messages(tmp_path / 'out' / 'estimates', ['/estimator_node/pose']))
    off_stamps = np.array([stamp_to_ns(p.msg.header.stamp) for p in poses])
    off_xy = np.array([[p.msg.pose.pose.position.x, p.msg.pose.pose.position.y]
                       for p in poses])
    stamps, xy, mapper = _node_path(vehicle_bag, params)
    assert summary['samples'] == len(stamps) == len(off_stamps) > 150
    np.testing.assert_array_equal(off_stamps, stamps)
    np.testing.assert_allclose(off_xy, xy, rtol=0, atol=TOLERANCE_M)
    np.testing.assert_allclose(summary['final_pose'], mapper.state.position, rtol=0,
                               atol=TOLERANCE_M)
    # the vehicle inputs' own counters and settings are in the summary
    with_depth = 'vehicle_depth_input' in MODES[mode]
    assert summary['vehicle']['received']['vehicle_depth' if with_depth else 'attitude'] > 150
    assert summary['settings']['motion_input'] == MODES[mode].get('motion_input', 'map_twist')

    # datum and origin in the products
    with netcdf_file(tmp_path / 'out' / 'map.nc', 'r', mmap=False) as nc:
        datum = nc.vertical_datum.decode()
        assert (nc.map_origin_latitude, nc.map_origin_longitude) == tuple(ORIGIN)
        name = nc.variables['depth'].standard_name.decode()
    assert datum == ('sea_surface' if with_depth else 'survey_plane')
    assert summary['settings']['vertical_datum'] == (datum if with_depth else None)
    assert summary['settings']['map_origin'] == ORIGIN
    if with_depth:
        assert name == 'sea_floor_depth_below_sea_surface'



def test_every_vehicle_input_mode_localizes_offline_as_the_map_frame_inputs(
        vehicle_bag: Path, tmp_path: Path) -> None:
    """The acceptance of test/ros/test_vehicle_inputs.py, offline: each mode's position RMSE
    within 1.2× the map-frame inputs' on the same survey (+2 cm, see that test)."""
    rmse = {}
    for mode in MODES:
        summary, _ = run_map(vehicle_bag, tmp_path / mode, params_file=_params(tmp_path, mode),
                             progress=False)
        rmse[mode] = summary['ground_truth']['position_rmse_m']
    assert rmse['map'] < 0.2, rmse
    for mode, value in rmse.items():
        assert value <= 1.2 * rmse['map'] + 0.02, (mode, rmse)


def test_a_bag_without_the_inputs_of_the_mode_is_refused_by_topic(tmp_path: Path) -> None:
    """The map-frame sample bag has no IMU: body-frame mapping names the missing topic."""
    from wiener_mapping.io.bags import BagError
    bag = Path(__file__).resolve().parents[2] / 'bags' / 'lawnmower_2hz'
    with pytest.raises(BagError, match='/auv/imu'):
        run_map(bag, tmp_path / 'out', params_file=_params(tmp_path, 'body'), progress=False)
    assert not (tmp_path / 'out').exists()
