"""Offline mapping (``wiener-mapping map``) of the sample bags: accuracy, products, bad input.

The sample bags in ``bags/`` are seeded (``python -m wiener_mapping_sim.make_sample_bags``), and
the mapping is deterministic, so every figure below is exactly reproducible on one platform.
Measured with config/estimator.yaml (bags/README.md):

================  ==============  ===============  ==========================
bag               theta error     refined (whole   final position error
                  (online, m^2)   survey, m^2)     (online)
================  ==============  ===============  ==========================
lawnmower_2hz     2.4e-4          1.5e-4           0.14 m
thesis_survey     2.1e-4          2.6e-4           0.04 m
================  ==============  ===============  ==========================

For scale: the prior mean of the box (theta_n = 0.5 m) is off by about 0.3 m^2 on these seabeds.
The thresholds are 4x (lawnmower) and 3x (thesis) the measured values: far below the prior's
error, so a broken estimator fails, with room for floating-point differences between platforms
and BLAS builds, which shift such figures by far less than a factor of 2.
"""

from __future__ import annotations

import contextlib
import os
import io
import json
import re
import shutil
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory
from scipy.io import netcdf_file

from helpers import plain
from wiener_mapping.tools import cli
from wiener_mapping.io import messages
from wiener_mapping.io.bags import BagWriter, message_types as bag_types, open_bag, read_messages
from wiener_mapping.models.fourier import FourierBasis
from wiener_mapping.errors import ValidationError
from wiener_mapping.tools import offline
from wiener_mapping.tools.offline import OutputSettings, load_node_settings, map_bag
from wiener_mapping.params import PARAMETERS
from wiener_mapping.stream.mapper import OnlineMapper
from wiener_mapping_sim.make_sample_bags import SAMPLE_BAGS

ROOT = Path(__file__).resolve().parents[2]
BAGS = ROOT / 'bags'
CONFIG = ROOT / 'config' / 'estimator.yaml'

#: Upper bounds on |theta - theta_hat|^2 (m^2), online and refined (module docstring).
THETA_ERROR_MAX = {'lawnmower_2hz': 2e-3, 'thesis_survey': 1e-2}
REFINED_ERROR_MAX = {'lawnmower_2hz': 4e-3, 'thesis_survey': 1.5e-2}
#: Upper bound on the final position error (m): measured 0.14 and 0.04 m.
POSITION_ERROR_MAX = 0.3

#: What the node publishes, with the types it publishes them with (estimator_node docstring).
NODE_TOPICS = {
    '/estimator_node/basis': 'std_msgs/msg/Float64MultiArray',
    '/estimator_node/pose': 'geometry_msgs/msg/PoseWithCovarianceStamped',
    '/estimator_node/theta': 'std_msgs/msg/Float64MultiArray',
    '/estimator_node/theta_covariance': 'std_msgs/msg/Float64MultiArray',
    '/estimator_node/path': 'nav_msgs/msg/Path',
    '/estimator_node/map': 'sensor_msgs/msg/PointCloud2',
}
REFINED_TOPICS = {
    '/estimator_node/refined/theta': 'std_msgs/msg/Float64MultiArray',
    '/estimator_node/refined/theta_covariance': 'std_msgs/msg/Float64MultiArray',
    '/estimator_node/refined/path': 'nav_msgs/msg/Path',
    '/estimator_node/refined/path_covariance': 'std_msgs/msg/Float64MultiArray',
}
#: Offline only: one PoseWithCovarianceStamped per refined pose (docs/refinement.md §7).
REFINED_POSE = {'/estimator_node/refined/pose': 'geometry_msgs/msg/PoseWithCovarianceStamped'}
LATCHED = {'/estimator_node/basis', '/estimator_node/map', *REFINED_TOPICS}

SUMMARY_KEYS = {'samples', 'theta', 'theta_covariance', 'final_pose', 'final_pose_covariance',
                'rejected', 'seconds', 'settings', 'theta_error', 'ground_truth', 'products',
                'estimates', 'received', 'accepted', 'outliers', 'bag_info'}


def _run_cli(args: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str, str]:
    rc = cli.main(['map', *map(str, args)])
    out, err = capsys.readouterr()
    return rc, out, err


def _leftovers(out: Path) -> list[str]:
    """The output and any temporary directory the command left next to it."""
    if not out.parent.exists():
        return []
    return sorted(p.name for p in out.parent.iterdir() if p.name.lstrip('.').startswith(out.name))


@pytest.fixture(scope='module')
def mapped(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Path, dict[str, Any], str]]:
    """Each sample bag of the Fourier seabed mapped once through the CLI with
    config/estimator.yaml and --refine (the real-seabed bag: test_real_seabed_bag_*)."""
    base = tmp_path_factory.mktemp('mapped')
    results = {}
    for sample in SAMPLE_BAGS:
        if sample.name not in THETA_ERROR_MAX:
            continue
        out = base / sample.name
        stdout, stderr = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
            rc = cli.main(['map', str(BAGS / sample.name), '--out', str(out), '--params',
                           str(CONFIG), '--refine', '--no-progress'])
        assert rc == 0, stderr.getvalue()
        assert stderr.getvalue() == ''   # no progress bar, no notes
        results[sample.name] = (out, json.loads((out / 'summary.json').read_text()),
                                stdout.getvalue())
    return results


# --------------------------------------------------------------------------------- accuracy


@pytest.mark.parametrize('name', sorted(THETA_ERROR_MAX))
def test_sample_bags_map_to_a_small_theta_error(mapped: dict, name: str) -> None:
    _, summary, stdout = mapped[name]
    gt = summary['ground_truth']
    assert gt['theta_error'] == summary['theta_error']
    assert 0.0 <= gt['theta_error'] < THETA_ERROR_MAX[name], gt
    assert 0.0 <= gt['theta_error_refined'] < REFINED_ERROR_MAX[name], gt
    assert gt['final_position_error_m'] < POSITION_ERROR_MAX, gt
    assert gt['position_rmse_wrapped_m'] <= gt['position_rmse_m'] + 1e-12
    # the error is the squared distance to the true theta the bag carries
    true = np.array(gt['theta'])
    assert gt['theta_error'] == pytest.approx(float(np.sum((np.array(summary['theta'])
                                                             - true) ** 2)), rel=1e-12)
    assert f'{gt["theta_error"]:.3g}' in stdout and 'wrote' in stdout


# --------------------------------------------------------------------------------- summary


def test_summary_has_every_key_and_consistent_values(mapped: dict) -> None:
    for name, (_, s, _) in mapped.items():
        assert SUMMARY_KEYS <= set(s), (name, SUMMARY_KEYS - set(s))
        k = len(s['theta'])
        assert k == 11
        cov = np.array(s['theta_covariance'])
        assert cov.shape == (k, k) and np.allclose(cov, cov.T)
        assert np.all(np.linalg.eigvalsh(cov) > 0)
        assert len(s['final_pose']) == 2
        pcov = np.array(s['final_pose_covariance'])
        assert pcov.shape == (2, 2) and np.all(np.linalg.eigvalsh(pcov) > 0)
        assert s['seconds'] > 0
        # every rejection reason of both streams is listed, with its count
        assert 'velocity.wrong_frame' in s['rejected'] and 'depth.range_nan' in s['rejected']
        assert all(isinstance(v, int) and v >= 0 for v in s['rejected'].values())
        # one update per depth reading; the last one may still wait for its velocity partner
        depth = s['received']['depth']
        assert depth - 1 <= s['samples'] <= depth
        assert s['accepted'] + s['outliers'] == s['samples']
        assert s['estimates']['/estimator_node/pose'] == s['samples']
        settings = s['settings']
        assert settings['params_file'] == str(CONFIG)
        assert settings['velocity_frame'] == 'map' and settings['depth_frame'] == 'sonar'
        assert settings['refine'] is True and settings['map_frame'] == 'map'
        refined = s['refined']
        assert {'theta', 'theta_covariance', 'samples', 'iterations', 'converged'} <= set(refined)
        # the refine window is the whole survey (no reset in these bags)
        assert refined['samples'] == s['accepted'] and refined['converged'] is True
        assert refined['method'] == 'survey'
        assert s['products'] == {'estimates': 'estimates/', 'summary': 'summary.json',
                                 'map': 'map.nc', 'report': 'report.png',
                                 'map_refined': 'map_refined.nc',
                                 'geotiff': 'skipped: map_origin is not set'}
    # the lawnmower bag carries 2 % outliers of 5 m: the innovation gate catches them
    lawn = mapped['lawnmower_2hz'][1]
    assert 10 <= lawn['outliers'] <= 60, lawn['outliers']


# --------------------------------------------------------------------------------- map.nc


def _text(value: Any) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


@pytest.mark.parametrize('product', ['map.nc', 'map_refined.nc'])
def test_map_nc_reads_back_with_cf_attributes_and_sane_values(mapped: dict,
                                                              product: str) -> None:
    for name, (out, s, _) in mapped.items():
        theta_key = 'theta' if product == 'map.nc' else 'refined'
        with netcdf_file(out / product, 'r', mmap=False) as nc:
            assert _text(nc.Conventions) == 'CF-1.8'
            assert name in _text(nc.title) and 'wiener_mapping' in _text(nc.history)
            x, y = nc.variables['x'], nc.variables['y']
            assert x.dimensions == ('x',) and y.dimensions == ('y',)
            for var, axis in ((x, 'X'), (y, 'Y')):
                assert _text(var.units) == 'm' and _text(var.axis) == axis
                assert _text(var.standard_name) == f'projection_{axis.lower()}_coordinate'
            gx, gy = x[:].copy(), y[:].copy()
            assert np.all(np.diff(gx) > 0) and np.all(np.diff(gy) > 0)   # GMT needs monotonic
            depth, std = nc.variables['depth'], nc.variables['depth_std']
            assert depth.dimensions == ('y', 'x') and std.dimensions == ('y', 'x')
            for var in (depth, std):
                assert _text(var.units) == 'm' and _text(var.long_name)
            assert _text(depth.standard_name) == 'height_above_sea_floor'
            assert _text(std.standard_name) == 'height_above_sea_floor standard_error'
            d, sd = depth[:].astype(float), std[:].astype(float)
            observed = nc.variables['mask'][:] == 1
            fill = float(depth._FillValue)
            theta = np.asarray(nc.theta, dtype=float)
        assert d.shape == (gy.size, gx.size) and 10 <= d.size <= 20000
        # cells no sounding observed hold _FillValue (the grid's margin, at least)
        assert 0 < observed.sum() < observed.size
        assert np.all(d[~observed] == fill) and np.all(sd[~observed] == fill)
        d_obs, sd_obs = d[observed], sd[observed]
        # the survey seabed: 40 m mean depth, relief within 2 * sum(theta_n) < 16 m
        assert 24.0 < d_obs.min() and d_obs.max() < 56.0
        assert np.all(sd_obs > 0) and sd_obs.max() < 1.0
        # the grid covers the estimated track and holds h(x) = phi(x)^T theta_hat
        expected = s['theta'] if theta_key == 'theta' else s['refined']['theta']
        np.testing.assert_allclose(theta, expected, rtol=0, atol=0)
        assert gx[0] <= s['final_pose'][0] <= gx[-1] and gy[0] <= s['final_pose'][1] <= gy[-1]
        xx, yy = np.meshgrid(gx, gy)
        phi = FourierBasis.preset('thesis').features(np.stack([xx.ravel(), yy.ravel()], axis=1))
        np.testing.assert_allclose(d.ravel()[observed.ravel()], (phi @ theta)[observed.ravel()],
                                   rtol=0, atol=1e-4)   # float32


# --------------------------------------------------------------------------------- report


def test_map_origin_adds_a_georeferenced_map_tif(tmp_path: Path) -> None:
    rasterio = pytest.importorskip('rasterio')
    params = tmp_path / 'p.yaml'
    params.write_text('estimator_node:\n  ros__parameters:\n    map_origin: [59.91, 10.75]\n')
    out = tmp_path / 'out'
    stderr = io.StringIO()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(stderr):
        rc = cli.main(['map', str(BAGS / 'lawnmower_2hz'), '--out', str(out), '--params',
                       str(params), '--no-progress'])
    assert rc == 0, stderr.getvalue()
    summary = json.loads((out / 'summary.json').read_text())
    assert summary['products']['geotiff'] == 'map.tif'
    with rasterio.open(out / 'map.tif') as src, netcdf_file(out / 'map.nc', 'r', mmap=False) as nc:
        depth = nc.variables['depth']
        assert src.shape == depth.shape and src.crs is not None
        # the same cells, north-up
        np.testing.assert_array_equal(src.read(1, masked=True).mask[::-1],
                                      nc.variables['mask'][:] == 0)


def test_report_is_a_png_of_the_expected_size(mapped: dict) -> None:
    for out, _, _ in mapped.values():
        data = (out / 'report.png').read_bytes()
        assert data[:8] == b'\x89PNG\r\n\x1a\n' and data[12:16] == b'IHDR'
        width, height = struct.unpack('>II', data[16:24])
        assert (width, height) == (1300, 950) and len(data) > 50_000


# --------------------------------------------------------------------------------- estimates


def test_estimates_bag_has_the_node_topics_and_reads_with_bagio_and_mcap(mapped: dict) -> None:
    out, s, _ = mapped['lawnmower_2hz']
    bag_dir = out / 'estimates'
    expected = {**NODE_TOPICS, **REFINED_TOPICS, **REFINED_POSE}
    with open_bag(bag_dir) as bag:
        assert {t: i.msgtype for t, i in bag.topics.items()} == expected
        for topic, info in bag.topics.items():
            (qos,) = info.offered_qos
            assert (qos.durability.name == 'TRANSIENT_LOCAL') == (topic in LATCHED), topic
            assert qos.reliability.name == 'RELIABLE'
        n = s['samples']
        for topic in ('pose', 'theta', 'theta_covariance'):
            assert bag.topics[f'/estimator_node/{topic}'].count == n
        for topic in ('basis', 'path', 'map', *(f'refined/{t}' for t in
                                                 ('theta', 'theta_covariance', 'path',
                                                  'path_covariance'))):
            assert bag.topics[f'/estimator_node/{topic}'].count == 1
        assert bag.topics['/estimator_node/refined/pose'].count == s['refined']['samples']
    msgs = read_messages(bag_dir)
    by_topic: dict[str, list] = {}
    for m in msgs:
        by_topic.setdefault(m.topic, []).append(m)
    poses = by_topic['/estimator_node/pose']
    stamps = [p.msg.header.stamp.sec * 10**9 + p.msg.header.stamp.nanosec for p in poses]
    assert stamps == [p.timestamp_ns for p in poses] and stamps == sorted(stamps)
    assert all(p.msg.header.frame_id == 'map' for p in poses)
    last = poses[-1].msg.pose
    np.testing.assert_array_equal([last.pose.position.x, last.pose.position.y], s['final_pose'])
    cov = last.covariance.reshape(6, 6)
    np.testing.assert_array_equal(cov[:2, :2], s['final_pose_covariance'])
    np.testing.assert_array_equal(np.diag(cov)[2:], 1e6)
    theta = by_topic['/estimator_node/theta'][-1].msg
    assert [d.label for d in theta.layout.dim] == ['coefficient']
    np.testing.assert_array_equal(theta.data, s['theta'])
    tcov = by_topic['/estimator_node/theta_covariance'][-1].msg
    assert [(d.label, d.size, d.stride) for d in tcov.layout.dim] == [('row', 11, 121),
                                                                     ('col', 11, 11)]
    np.testing.assert_array_equal(tcov.data.reshape(11, 11), s['theta_covariance'])
    basis = by_topic['/estimator_node/basis'][0]
    assert basis.timestamp_ns == stamps[0]   # latched before the first update
    np.testing.assert_array_equal(basis.msg.data.reshape(11, 2),
                                  FourierBasis.preset('thesis').frequencies)
    path = by_topic['/estimator_node/path'][0].msg
    assert len(path.poses) == n and path.header.frame_id == 'map'
    cloud = by_topic['/estimator_node/map'][0].msg
    assert [f.name for f in cloud.fields] == ['x', 'y', 'z', 'depth_std']
    assert cloud.width * cloud.point_step == len(cloud.data)
    np.testing.assert_array_equal(by_topic['/estimator_node/refined/theta'][0].msg.data,
                                  s['refined']['theta'])
    # the refined path, its per-pose covariances and the per-pose messages agree
    rpath = by_topic['/estimator_node/refined/path'][0].msg
    rcov = messages.multiarray_to_numpy(by_topic['/estimator_node/refined/path_covariance'][0].msg)
    rposes = by_topic['/estimator_node/refined/pose']
    assert len(rpath.poses) == len(rposes) == rcov.shape[0] == s['refined']['samples']
    assert rcov.shape[1:] == (2, 2)
    last_pose = rposes[-1].msg
    np.testing.assert_array_equal([last_pose.pose.pose.position.x, last_pose.pose.pose.position.y],
                                  s['refined']['final_pose'])
    np.testing.assert_array_equal(last_pose.pose.covariance.reshape(6, 6)[:2, :2],
                                  s['refined']['final_pose_covariance'])
    np.testing.assert_array_equal(rcov[-1], s['refined']['final_pose_covariance'])
    assert [p.header.stamp.sec * 10**9 + p.header.stamp.nanosec for p in rpath.poses] == [
        p.msg.header.stamp.sec * 10**9 + p.msg.header.stamp.nanosec for p in rposes]

    # independently: the mcap library with the ROS 2 decoder
    seen: dict[str, int] = {}
    with (bag_dir / 'estimates.mcap').open('rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()], validate_crcs=True)
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            assert schema.name == expected[channel.topic] and channel.message_encoding == 'cdr'
            seen[channel.topic] = seen.get(channel.topic, 0) + 1
            if channel.topic == '/estimator_node/theta_covariance':
                last_cov = decoded
    assert seen == {t: bag.topics[t].count for t in expected}
    assert [d.label for d in last_cov.layout.dim] == ['row', 'col']
    np.testing.assert_array_equal(np.asarray(last_cov.data).reshape(11, 11),
                                  s['theta_covariance'])


def test_block_encoded_estimates_equal_the_sink_messages(tmp_path: Path) -> None:
    # BagSink encodes pose, theta, theta_covariance and the refined outputs a block at a time;
    # built one by one by the node's sink (fast=False) they must decode to the same messages,
    # in the same order
    settings, _ = load_node_settings(CONFIG)
    mapper = OnlineMapper(settings.mapper, theta_cov_in_updates=True)   # as the offline mapper
    updates = []
    with open_bag(BAGS / 'lawnmower_2hz') as bag:
        for m in bag.decoded(['/auv/velocity', '/auv/sonar/depth']):
            if m.topic == '/auv/velocity':
                updates += mapper.add_velocity(*messages.velocity_sample(m.msg))
            else:
                updates += mapper.add_depth(*messages.depth_sample(m.msg))
    assert len(updates) > 1000
    refined = mapper.refine()
    for fast in (True, False):
        with BagWriter(tmp_path / str(fast)) as w:
            sink = offline.BagSink(w, 'map', 1e6, fast=fast)
            for start in range(0, len(updates), 300):
                sink.updates(updates[start:start + 300])
            sink.refined(updates[-1].stamp_ns, refined)
            sink.refined_poses(updates[-1].stamp_ns, refined)
    a, b = read_messages(tmp_path / 'True'), read_messages(tmp_path / 'False')
    assert len(a) == len(b) == 3 * len(updates) + 4 + refined.samples
    for ma, mb in zip(a, b):
        assert (ma.topic, ma.timestamp_ns, ma.msgtype) == (mb.topic, mb.timestamp_ns, mb.msgtype)
        assert plain(ma.msg) == plain(mb.msg), ma.topic


# --------------------------------------------------------------------------------- bad input


def _bad_bag(case: str, tmp: Path) -> Path:
    src = BAGS / 'lawnmower_2hz'
    if case == 'missing':
        return tmp / 'no_such_bag'
    if case == 'not_a_bag':
        path = tmp / 'notes.txt'
        path.write_text('not a bag\n')
        return path
    if case in ('truncated', 'corrupted'):
        dst = tmp / case
        shutil.copytree(src, dst)
        mcap = dst / 'lawnmower_2hz.mcap'
        data = bytearray(mcap.read_bytes())
        if case == 'truncated':
            del data[len(data) // 2:]
        else:   # garbage inside the data: the chunk CRC catches it while reading
            mid = len(data) // 3
            data[mid:mid + 64] = b'\xa5' * 64
        mcap.write_bytes(bytes(data))
        return dst
    dst = tmp / case
    with open_bag(src) as bag, BagWriter(dst) as w:
        if case == 'empty':
            w.add_topic('/auv/velocity', 'geometry_msgs/msg/TwistStamped')
            w.add_topic('/auv/sonar/depth', 'sensor_msgs/msg/Range')
            return dst
        for m in bag.messages(['/auv/velocity', '/auv/sonar/depth', '/auv/ground_truth/pose']):
            if case == 'missing_topic' and m.topic != '/auv/velocity':
                continue
            topic, msgtype = m.topic, m.msgtype
            if case == 'wrong_type':
                if topic == '/auv/sonar/depth':
                    continue
                if topic == '/auv/ground_truth/pose':
                    topic = '/auv/sonar/depth'      # PoseStamped where Range belongs
            if case == 'wrong_frame' and topic == '/auv/ground_truth/pose':
                continue
            if topic not in w.topics:
                w.add_topic(topic, msgtype)
            w.write_raw(topic, m.timestamp_ns, m.raw)
    return dst


BAD_CASES = {
    'missing': r'bag not found: .*no_such_bag',
    'not_a_bag': r'not a bag: .*notes\.txt',
    'truncated': r'truncated or corrupted \.mcap file .*wiener-mapping bag-recover BAG OUT',
    'corrupted': r'corrupted or truncated data after \d+ messages.*checksum',
    'missing_topic': r'missing topic /auv/sonar/depth; it has /auv/velocity',
    'wrong_type': r'topic /auv/sonar/depth has type geometry_msgs/msg/PoseStamped, '
                  r'expected sensor_msgs/msg/Range',
    'empty': r'is empty: no messages',
    'wrong_frame': r'no velocity/depth pair could be formed .*depth\.wrong_frame',
}


@pytest.mark.parametrize('case', sorted(BAD_CASES))
def test_bad_bag_exits_2_with_one_line_and_leaves_no_output(
        case: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = _bad_bag(case, tmp_path)
    out = tmp_path / 'results' / 'run1'
    extra = []
    if case == 'wrong_frame':   # the params expect frame "sonar": every reading is rejected
        params = tmp_path / 'frames.yaml'
        params.write_text('estimator_node:\n  ros__parameters:\n    depth_frame: echosounder\n')
        extra = ['--params', str(params)]
    rc, stdout, stderr = _run_cli([bag, '--out', out, '--no-progress', *extra], capsys)
    assert rc == 2, stderr
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith('wiener-mapping: error: '), stderr
    assert re.search(BAD_CASES[case], lines[0]), lines[0]
    assert 'Traceback' not in stderr and stdout == ''
    assert not out.exists() and not (tmp_path / 'results').exists(), _leftovers(out)


def test_malformed_ground_truth_is_noted_and_ignored(tmp_path: Path) -> None:
    # ground truth is optional: a frequencies message whose layout does not fit its data is
    # left out with a note, and the map is made from the inputs as usual
    bag = tmp_path / 'odd_truth'
    odd = messages.multiarray(bag_types(), np.zeros((3, 2)), ('term', 'axis'))
    odd.data = np.zeros(5)                     # 5 values for a 3 x 2 layout
    with open_bag(BAGS / 'lawnmower_2hz') as src, BagWriter(bag) as w:
        w.add_topic('/auv/ground_truth/frequencies', 'std_msgs/msg/Float64MultiArray')
        w.write('/auv/ground_truth/frequencies', src.start_ns, odd)
        for m in src.messages(['/auv/velocity', '/auv/sonar/depth']):
            if m.topic not in w.topics:
                w.add_topic(m.topic, m.msgtype)
            w.write_raw(m.topic, m.timestamp_ns, m.raw)
    summary = map_bag(bag, tmp_path / 'out', config=load_node_settings(CONFIG)[0].mapper,
                      progress=False)
    assert summary['samples'] > 1000 and 'ground_truth' not in summary
    assert any('ignored a /auv/ground_truth/frequencies message' in e for e in summary['events'])


def test_bad_bag_from_the_console_script_exits_2_without_traceback(tmp_path: Path) -> None:
    bag = _bad_bag('corrupted', tmp_path)
    out = tmp_path / 'out'
    proc = subprocess.run([sys.executable, '-m', 'wiener_mapping.tools.cli', 'map', str(bag), '--out',
                           str(out)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.count('\n') == 1 and 'checksum' in proc.stderr, proc.stderr
    assert 'Traceback' not in proc.stderr and not out.exists() and _leftovers(out) == []


def test_existing_output_is_refused_and_overwrite_replaces_only_earlier_output(
        mapped: dict, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bag = BAGS / 'lawnmower_2hz'
    out = tmp_path / 'out'
    out.mkdir()
    (out / 'mine.txt').write_text('keep me')
    rc, _, err = _run_cli([bag, '--out', out, '--no-progress'], capsys)
    assert rc == 2 and 'exists and is not empty' in err
    rc, _, err = _run_cli([bag, '--out', out, '--no-progress', '--overwrite'], capsys)
    assert rc == 2 and 'does not look like mapping output' in err
    assert (out / 'mine.txt').read_text() == 'keep me'
    # an empty directory is fine; earlier output is replaced with --overwrite
    (out / 'mine.txt').unlink()
    rc, _, err = _run_cli([bag, '--out', out, '--no-progress'], capsys)
    assert rc == 0, err
    first = (out / 'summary.json').stat().st_mtime_ns
    rc, _, err = _run_cli([bag, '--out', out, '--no-progress'], capsys)
    assert rc == 2 and 'exists and is not empty' in err
    rc, _, err = _run_cli([bag, '--out', out, '--no-progress', '--overwrite'], capsys)
    assert rc == 0, err
    assert (out / 'summary.json').stat().st_mtime_ns >= first
    assert _leftovers(out) == ['out']
    summary = json.loads((out / 'summary.json').read_text())
    assert summary['theta'] == mapped['lawnmower_2hz'][1]['theta']   # same bag, same estimate


# --------------------------------------------------------------------------------- parameters


def test_params_file_uses_the_node_names_types_and_wildcards(tmp_path: Path) -> None:
    settings, ignored = load_node_settings(CONFIG)
    assert settings.mapper.velocity_frame == 'map' and settings.depth_topic == '/auv/sonar/depth'
    assert ignored == []
    defaults, _ = load_node_settings(None)
    assert defaults.mapper.velocity_frame == PARAMETERS['velocity_frame'].default == ''
    f = tmp_path / 'p.yaml'
    f.write_text('/**:\n  ros__parameters:\n    use_sim_time: true\n    sync_slop: 0.02\n'
                 'estimator_node:\n  ros__parameters:\n    sync_slop: 1e-2\n'
                 '    map_frame: world\n    prior_lower: [0.1]\n'
                 'sim_node:\n  ros__parameters:\n    sync_slop: 0.5\n')
    s, ignored = load_node_settings(f)
    assert s.mapper.sync_slop == 0.01 and s.map_frame == 'world'   # later block wins
    assert s.mapper.prior.lower[0] == 0.1 and ignored == ['use_sim_time']
    for text, pattern in (
            ('estimator_node:\n  ros__parameters:\n    sync_slop: 1\n',
             r'sync_slop: expected a floating-point number \(write 2.0, not 2\), got 1'),
            ('estimator_node:\n  ros__parameters:\n    sync_queue_size: 0\n',
             r'sync_queue_size: 0 is outside \[1, 100000\]'),
            ('estimator_node:\n  ros__parameters:\n    qos: fast\n',
             r'qos: expected one of reliable, sensor_data'),
            ('sim_node:\n  ros__parameters:\n    seed: 1\n', r'no parameters for estimator_node'),
            ('estimator_node: [1, 2\n', r'not valid YAML')):
        f.write_text(text)
        with pytest.raises(ValidationError, match=pattern) as info:
            load_node_settings(f)
        assert '\n' not in str(info.value) and str(f) in str(info.value)
    with pytest.raises(ValidationError, match='not found'):
        load_node_settings(tmp_path / 'missing.yaml')


# --------------------------------------------------------------------------------- samples


def test_regenerating_the_sample_bags_gives_identical_messages(tmp_path: Path) -> None:
    # the documented command (bags/README.md), into a fresh directory
    proc = subprocess.run([sys.executable, '-m', 'wiener_mapping_sim.make_sample_bags',
                           str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    for sample in SAMPLE_BAGS:
        with open_bag(BAGS / sample.name) as ours, open_bag(tmp_path / sample.name) as fresh:
            assert {t: (i.msgtype, i.count, i.offered_qos) for t, i in ours.topics.items()} == \
                {t: (i.msgtype, i.count, i.offered_qos) for t, i in fresh.topics.items()}
        a = read_messages(BAGS / sample.name)
        b = read_messages(tmp_path / sample.name)
        assert len(a) == len(b)
        for ma, mb in zip(a, b):   # decoded fields, never raw CDR bytes
            assert (ma.topic, ma.timestamp_ns, ma.msgtype) == (mb.topic, mb.timestamp_ns,
                                                               mb.msgtype)
            assert plain(ma.msg) == plain(mb.msg), (ma.topic, ma.timestamp_ns)


def test_sample_bags_carry_what_sim_node_publishes() -> None:
    with open_bag(BAGS / 'lawnmower_2hz') as bag:
        assert {t: i.msgtype for t, i in bag.topics.items()} == {
            '/auv/velocity': 'geometry_msgs/msg/TwistStamped',
            '/auv/sonar/depth': 'sensor_msgs/msg/Range',
            '/auv/ground_truth/pose': 'geometry_msgs/msg/PoseStamped',
            '/auv/ground_truth/theta': 'std_msgs/msg/Float64MultiArray',
            '/auv/ground_truth/frequencies': 'std_msgs/msg/Float64MultiArray',
            '/auv/ground_truth/prior_box': 'std_msgs/msg/Float64MultiArray'}
        for topic, info in bag.topics.items():
            (qos,) = info.offered_qos
            latched = topic.split('/')[-1] in ('theta', 'frequencies', 'prior_box')
            assert qos.durability.name == ('TRANSIENT_LOCAL' if latched else 'VOLATILE')
            assert qos.depth == (1 if latched else 1000) and qos.reliability.name == 'RELIABLE'
        msgs = list(bag.decoded(['/auv/sonar/depth', '/auv/velocity']))
    ranges = [m.msg for m in msgs if m.topic == '/auv/sonar/depth']
    assert all(r.header.frame_id == 'sonar' and r.radiation_type == 0 for r in ranges)
    assert all(r.min_range == 0.5 and r.max_range == 200.0 for r in ranges)
    assert all(abs(r.variance - 0.01) < 1e-9 for r in ranges)
    # stamp jitter: pings are not on the 0.1 s velocity grid
    offsets = {(r.header.stamp.nanosec % 100_000_000) for r in ranges}
    assert len(offsets) > len(ranges) // 2
    vel = [m.msg for m in msgs if m.topic == '/auv/velocity']
    assert all(v.header.frame_id == 'map' for v in vel)
    speeds = np.hypot([v.twist.linear.x for v in vel], [v.twist.linear.y for v in vel])
    np.testing.assert_allclose(speeds, 1.5, atol=1e-9)   # lawnmower at 1.5 m/s
    # 2 Hz for 600 s with 5 % dropouts
    assert 1100 <= len(ranges) <= 1160


# ------------------------------------------------------------------------------ real seabed


def test_real_seabed_bag_maps_with_config_real_seabed_into_a_masked_grid(tmp_path: Path) -> None:
    """bags/real_seabed (sim_node over a rescaled DEM) through ``wiener-mapping map`` with
    config/real_seabed.yaml: the local model's map.nc opens in xarray with its mask, unobserved
    cells are _FillValue (NaN there), and the position errors come from the true pose."""
    xr = pytest.importorskip('xarray')
    with open_bag(BAGS / 'real_seabed') as bag:
        assert set(bag.topics) == {'/auv/velocity', '/auv/sonar/depth', '/auv/ground_truth/pose',
                                   '/auv/ground_truth/seabed'}
    out = tmp_path / 'real'
    stdout, stderr = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
        rc = cli.main(['map', str(BAGS / 'real_seabed'), '--out', str(out), '--params',
                       str(ROOT / 'config' / 'real_seabed.yaml'), '--refine', '--no-progress'])
    assert rc == 0, stderr.getvalue()
    summary = json.loads((out / 'summary.json').read_text())
    assert summary['products']['report'] == 'report.png' and (out / 'report.png').stat().st_size
    gt = summary['ground_truth']
    # 150 s of dead reckoning at q = 0.012 m²/s drifts ~1.9 m RMS: the estimate stays near it
    assert 0.0 < gt['position_rmse_m'] < 5.0 and 'theta_error' not in gt
    # the bag carries the true depth grid: the map error over the observed cells, below the
    # relief's std (a flat seabed's error, 1.5 m)
    assert 0.0 < gt['map_rmse_m'] < 1.5 and gt['map_rmse_all_m'] > 0.0
    with xr.open_dataset(out / 'map.nc') as ds:
        mask = ds['mask'].values.astype(bool)
        depth, std = ds['depth'].values, ds['depth_std'].values
        assert ds.attrs['map_model'].startswith('local:') and 'basis_frequencies' not in ds.attrs
        # resolution from ℓ: a quarter of the finest bump scale (0.35 ℓ, ℓ = 8 m)
        assert ds.attrs['grid_resolution_m'] == pytest.approx(0.7, abs=0.05)
    assert 0.3 < mask.mean() < 1.0                    # the track is observed, the corners not
    # ~/map in the estimates bag: the same grid, with the mask as its 'observed' field
    with open_bag(out / 'estimates') as est:
        (cloud,) = [m.msg for m in est.decoded(['/estimator_node/map'])]
    fields = messages.point_cloud_fields(cloud)
    assert list(fields) == ['x', 'y', 'z', 'depth_std', 'observed']
    assert np.array_equal(fields['observed'].astype(bool), mask.ravel())
    assert np.isnan(depth[~mask]).all() and np.isnan(std[~mask]).all()
    assert np.isfinite(depth[mask]).all() and (std[mask] > 0).all()
    # over the observed cells the map is the seabed's depth (40 m mean, relief std 1.5 m)
    assert abs(float(np.mean(depth[mask])) - 40.0) < 1.5
    # --refine refines the local model itself (docs/refinement.md §10): every feature, the
    # whole window, and its map_refined.nc with the model's description
    refined = summary['refined']
    assert refined['method'] == 'survey' and refined['stop'] in ('converged', 'line_search')
    assert refined['converged'] is (refined['stop'] == 'converged')
    assert refined['samples'] == summary['accepted']
    with xr.open_dataset(out / 'map_refined.nc') as ds:
        assert ds.attrs['map_model'].startswith('local:')
        assert np.isfinite(ds['depth'].values[ds['mask'].values.astype(bool)]).all()
    with open_bag(out / 'estimates') as est:
        poses = list(est.decoded(['/estimator_node/refined/pose']))
    assert len(poses) == refined['samples']


def test_sigterm_removes_the_partial_output_and_killed_runs_are_cleaned_next_time(
        tmp_path: Path) -> None:
    out = tmp_path / 'out'
    argv = [sys.executable, '-m', 'wiener_mapping.tools.cli', 'map', str(BAGS / 'lawnmower_2hz'),
            '--out', str(out), '--no-progress']
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        # SIGTERM once the work folder exists (the run is mapping)
        deadline = time.monotonic() + 120
        while not _leftovers(out) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert proc.poll() is None, 'map ended before it could be interrupted'
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    assert 'Traceback' not in err and _leftovers(out) == []

    # what a SIGKILLed run leaves: a work folder of a process that no longer exists
    dead = subprocess.run([sys.executable, '-c', 'import os; print(os.getpid())'],
                          capture_output=True, text=True, check=True)
    stale = tmp_path / f'.out.partial-{int(dead.stdout)}-x1y2'
    live = tmp_path / f'.out.partial-{os.getpid()}-live'    # a run still going: kept
    other = tmp_path / '.other.partial-1-zz'                  # another output's: kept
    for p in (stale, live, other):
        p.mkdir()
        (p / 'summary.json').write_text('{}')
    rc = cli.main(['map', str(BAGS / 'lawnmower_2hz'), '--out', str(out), '--no-progress'])
    assert rc == 0
    assert not stale.exists() and live.is_dir() and other.is_dir()
    assert (out / 'summary.json').is_file()


def test_a_corrupt_message_is_named_by_topic_and_index_and_skipped_with_skip_corrupt(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # a valid bag whose depth message 7 is cut to 10 bytes (not a Range any more)
    src, dst = BAGS / 'lawnmower_2hz', tmp_path / 'corrupt_message'
    n_depth = 0
    with open_bag(src) as bag, BagWriter(dst) as w:
        for m in bag.messages(['/auv/velocity', '/auv/sonar/depth']):
            if m.topic not in w.topics:
                w.add_topic(m.topic, m.msgtype)
            raw = m.raw
            if m.topic == '/auv/sonar/depth':
                if n_depth == 7:
                    raw, bad_time = raw[:10], m.timestamp_ns
                n_depth += 1
            w.write_raw(m.topic, m.timestamp_ns, raw)
    rc, _, err = _run_cli([dst, '--out', tmp_path / 'a', '--no-progress'], capsys)
    assert rc == 2 and err.count('\n') == 1, err
    assert (f'/auv/sonar/depth message 7 (0-based; log time {bad_time} ns)' in err
            and '--skip-corrupt' in err), err
    rc, out, err = _run_cli([dst, '--out', tmp_path / 'b', '--no-progress', '--skip-corrupt'],
                            capsys)
    assert rc == 0, err
    summary = json.loads((tmp_path / 'b' / 'summary.json').read_text())
    assert summary['corrupt_skipped'] == {'/auv/velocity': 0, '/auv/sonar/depth': 1}
    assert any('skipped corrupt /auv/sonar/depth message 7' in e for e in summary['events'])
