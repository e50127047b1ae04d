"""Message builders, readers and CDR block codecs, checked against rosbags (no ROS needed).

The block encoders of ``io.cdr`` must give the bytes rosbags serializes for the builders'
messages (rosbags writes zero padding, so here bytes can be compared), and the block decoder
must read what rosbags deserializes, falling back to per-message decoding for anything that
does not have the expected layout. The comparison with rclpy's classes is in
``test/ros/test_offline_vs_node.py``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest

from wiener_mapping.io import cdr
from wiener_mapping.io import messages as M
from wiener_mapping.io.bags import deserialize, message_types, serialize, typestore
from wiener_mapping.stream.samples import DepthSample, VelocitySample

B = message_types()
T = typestore().types
RNG_SEED = 5


def _stamps(rng: np.random.Generator, n: int) -> np.ndarray:
    # every int32 second, also 0, and nanoseconds up to 10^9 - 1
    sec = rng.integers(0, 2**31, size=n)
    sec[:2] = (0, 2**31 - 1)
    return sec * M.NS_PER_S + rng.integers(0, M.NS_PER_S, size=n)


@pytest.mark.parametrize('frame', ['map', '', 'odom_frame_with_a_long_name', 'ü'])
def test_pose_block_is_the_builder_serialized_by_rosbags(frame: str) -> None:
    rng = np.random.default_rng(RNG_SEED)
    n = 40
    stamps = _stamps(rng, n)
    pos, pcov = rng.normal(size=(n, 2)) * 100.0, rng.normal(size=(n, 2, 2))
    rows = cdr.rows(cdr.PoseBlockEncoder(frame, 1e6).encode(stamps, pos, pcov))
    assert len(rows) == n
    for i, raw in enumerate(rows):
        msg = M.pose_with_covariance(B, int(stamps[i]), frame, pos[i], pcov[i], 1e6)
        assert bytes(raw) == serialize(msg, M.POSE_COV_TYPE)


@pytest.mark.parametrize(('shape', 'labels'), [((11,), ('coefficient',)),
                                               ((11, 11), ('row', 'col')),
                                               ((1,), ('x',)), ((3, 2), ('term', 'axis'))])
def test_array_block_is_the_builder_serialized_by_rosbags(shape: tuple[int, ...],
                                                          labels: tuple[str, ...]) -> None:
    rng = np.random.default_rng(RNG_SEED)
    data = rng.normal(size=(30, *shape))
    data[0].flat[0] = math.inf   # any float64, also non-finite ones
    rows = cdr.rows(cdr.ArrayBlockEncoder(shape, labels).encode(data))
    for i, raw in enumerate(rows):
        assert bytes(raw) == serialize(M.multiarray(B, data[i], labels), M.ARRAY_TYPE)
        assert np.array_equal(M.multiarray_to_numpy(deserialize(raw, M.ARRAY_TYPE)), data[i])


@pytest.mark.parametrize('frame', ['map', '', 'odom', 'abcd', 'odom_frame_with_a_long_name', 'ü'])
@pytest.mark.parametrize('n', [0, 1, 2, 7])
def test_path_encoding_is_the_builder_serialized_by_rosbags(frame: str, n: int) -> None:
    # frame lengths of every residue modulo 8: the first pose's padding differs from the rest
    rng = np.random.default_rng(RNG_SEED)
    stamps, pos = _stamps(rng, n + 2)[2:], rng.normal(size=(n, 2)) * 100.0
    raw = cdr.encode_path(stamps, pos, frame, 123 * M.NS_PER_S + 4)
    assert raw == serialize(M.path_msg(B, stamps, pos, frame, 123 * M.NS_PER_S + 4),
                            M.PATH_TYPE)


def test_refined_encoding_is_the_sinks_messages_serialized_by_rosbags() -> None:
    from wiener_mapping.batch.smoother import SurveyEstimate
    from wiener_mapping.stream.refine_window import RefineResult
    rng = np.random.default_rng(RNG_SEED)
    n, k = 9, 11
    cov = rng.normal(size=(n, 2, 2))
    est = SurveyEstimate(rng.normal(size=k), rng.normal(size=(k, k)), rng.normal(size=(n, 2)),
                         cov @ np.swapaxes(cov, 1, 2), np.ones(n), 3, True, np.zeros(3))
    result = RefineResult('survey', est, _stamps(rng, n), 0, False, 1.0)
    built: dict[str, Any] = {}
    M.MessageSink(B, 'map', 1e6, lambda name, stamp, msg: built.setdefault(name, msg)).refined(
        int(result.stamps_ns[-1]), result)
    encoded = cdr.encode_refined(result, 'map', int(result.stamps_ns[-1]))
    assert set(encoded) == set(built) == set(M.REFINED_OUTPUTS)
    for name, msg in built.items():
        assert encoded[name] == serialize(msg, M.OUTPUTS[name].msgtype), name
    back = M.multiarray_to_numpy(deserialize(encoded['refined/path_covariance'], M.ARRAY_TYPE))
    np.testing.assert_array_equal(back, result.states_cov)


def test_block_encoders_refuse_what_a_message_cannot_hold() -> None:
    enc = cdr.PoseBlockEncoder('map', 1.0)
    with pytest.raises(ValueError, match='int32 seconds'):
        enc.encode(np.array([2**31 * M.NS_PER_S]), np.zeros((1, 2)), np.zeros((1, 2, 2)))
    with pytest.raises(ValueError, match='expected'):
        enc.encode(np.zeros(2, dtype=np.int64), np.zeros((2, 3)), np.zeros((2, 2, 2)))
    with pytest.raises(ValueError, match='labels'):
        cdr.ArrayBlockEncoder((2, 2), ('row',))
    with pytest.raises(ValueError, match='expected'):
        cdr.ArrayBlockEncoder((2,), ('x',)).encode(np.zeros((4, 3)))


def _header(stamp: int, frame: str) -> Any:
    sec, nsec = divmod(stamp, M.NS_PER_S)
    return T['std_msgs/msg/Header'](T['builtin_interfaces/msg/Time'](sec, nsec), frame)


def _inputs(rng: np.random.Generator, n: int) -> tuple[list[Any], list[Any], list[Any]]:
    frames = ['map', 'base_link', '', 'a' * 13, 'sonar', 'é']
    stamps = _stamps(rng, n)
    vec = T['geometry_msgs/msg/Vector3']
    twists, ranges, poses = [], [], []
    for i in range(n):
        h = _header(int(stamps[i]), frames[i % len(frames)])
        v = rng.normal(size=7)
        twists.append(T['geometry_msgs/msg/TwistStamped'](
            h, T['geometry_msgs/msg/Twist'](vec(*v[:3]), vec(*v[3:6]))))
        f32 = [float(x) for x in rng.uniform(0.0, 80.0, size=5).astype(np.float32)]
        if i % 7 == 3:
            f32[3] = math.inf if i % 2 else math.nan      # REP-117 ranges pass through
        ranges.append(T['sensor_msgs/msg/Range'](h, i % 2, *f32))
        poses.append(T['geometry_msgs/msg/PoseStamped'](h, T['geometry_msgs/msg/Pose'](
            T['geometry_msgs/msg/Point'](*v[:3]), T['geometry_msgs/msg/Quaternion'](*v[3:]))))
    return twists, ranges, poses


def test_block_decoder_reads_what_rosbags_and_the_readers_read() -> None:
    twists, ranges, poses = _inputs(np.random.default_rng(RNG_SEED), 120)
    raws = [serialize(m, 'geometry_msgs/msg/TwistStamped') for m in twists]
    block = cdr.decode_stamped(raws, cdr.TWIST_STAMPED)
    assert block.undecoded == []
    for i, m in enumerate(twists):
        lin = block.fields['linear'][i]
        assert VelocitySample(int(block.stamps_ns[i]), float(lin[0]), float(lin[1]),
                              block.frame_ids[i]) == M.velocity_sample(m)
    raws = [serialize(m, 'sensor_msgs/msg/Range') for m in ranges]
    block = cdr.decode_stamped(raws, cdr.RANGE)
    assert block.undecoded == []
    for i, m in enumerate(ranges):
        f = block.fields
        got = DepthSample(int(block.stamps_ns[i]), float(f['range'][i]), float(f['variance'][i]),
                          float(f['min_range'][i]), float(f['max_range'][i]), block.frame_ids[i])
        assert repr(got) == repr(M.depth_sample(m))     # repr: NaN equals NaN
    raws = [serialize(m, 'geometry_msgs/msg/PoseStamped') for m in poses]
    block = cdr.decode_stamped(raws, cdr.POSE_STAMPED)
    assert block.undecoded == []
    for i, m in enumerate(poses):
        x, y = block.fields['position'][i, :2].tolist()
        assert (int(block.stamps_ns[i]), x, y) == M.pose_stamped_xy(m)


def test_block_decoder_leaves_odd_bytes_to_the_caller() -> None:
    twists, _, _ = _inputs(np.random.default_rng(RNG_SEED), 6)
    good = [serialize(m, 'geometry_msgs/msg/TwistStamped') for m in twists]
    big_endian = b'\x00\x00' + good[0][2:]
    padded = good[1] + bytes(8)                    # longer than its layout
    bad_utf8 = bytearray(good[5])                  # frame id 'é'
    bad_utf8[16] = 0xFF                            # its first byte
    no_nul = bytearray(good[0])
    no_nul[16 + 3] = ord('x')                      # 'map' loses its terminator
    raws = [good[3], big_endian, b'\x00\x01', padded, bytes(bad_utf8), bytes(no_nul), good[4]]
    block = cdr.decode_stamped(raws, cdr.TWIST_STAMPED)
    assert block.undecoded == [1, 2, 3, 4, 5]
    for i, m in ((0, twists[3]), (6, twists[4])):
        want = M.velocity_sample(m)
        assert (int(block.stamps_ns[i]), block.frame_ids[i]) == (want.stamp_ns, want.frame_id)
