"""Bag I/O without ROS: write with BagWriter, read back with bagio and independently with mcap
and with rosbags' own writer as the reference.

No DDS here: everything runs on files in ``tmp_path``. Message values are drawn from a seeded
generator; float32 fields (``sensor_msgs/Range``) are drawn as float32 so that exact equality
holds after the round trip. Raw CDR bytes are never compared (docs/ros.md §6):
decoded fields are.
"""

from __future__ import annotations

import shutil
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.stream_reader import StreamReader
from mcap_ros2.decoder import DecoderFactory

from helpers import plain
from wiener_mapping.io import bags as bagio
from wiener_mapping.io.bags import BagError, BagWriter, make_qos, open_bag, read_messages
from wiener_mapping.errors import WienerMappingError

T = bagio.typestore().types
T0 = 1_700_000_000 * bagio.NS_PER_S
N = 30
TWIST, RANGE, POSE, GRID = ('geometry_msgs/msg/TwistStamped', 'sensor_msgs/msg/Range',
                            'geometry_msgs/msg/PoseWithCovarianceStamped',
                            'std_msgs/msg/Float64MultiArray')
TOPICS = {'/auv/velocity': TWIST, '/auv/altimeter': RANGE, '/auv/pose': POSE, '/map/grid': GRID}
QOS = {'/auv/velocity': make_qos(depth=50),
       '/auv/altimeter': make_qos('best_effort', depth=5),
       '/auv/pose': make_qos(depth=10),
       '/map/grid': make_qos('reliable', 'transient_local', depth=1)}


def _header(t_ns: int, frame: str) -> Any:
    sec, nsec = divmod(t_ns, bagio.NS_PER_S)
    return T['std_msgs/msg/Header'](T['builtin_interfaces/msg/Time'](sec, nsec), frame)


def _messages(seed: int = 7) -> list[tuple[str, int, Any]]:
    """``N`` messages per topic, interleaved in time, seeded values."""
    rng = np.random.default_rng(seed)
    vec, twist, pose = (T['geometry_msgs/msg/Vector3'], T['geometry_msgs/msg/Twist'],
                        T['geometry_msgs/msg/Pose'])
    out = []
    for i in range(N):
        t = T0 + i * 50_000_000
        v = rng.normal(size=6)
        out.append(('/auv/velocity', t, T[TWIST](_header(t, 'base_link'),
                                                 twist(vec(*v[:3]), vec(*v[3:])))))
        f32 = rng.uniform(0.5, 80.0, size=3).astype(np.float32)
        out.append(('/auv/altimeter', t + 5_000_000, T[RANGE](
            _header(t, 'altimeter'), 0, float(np.float32(0.05)), float(f32[0]),
            float(f32[0] + f32[1]), float(f32[2]), float(np.float32(0.01)))))
        cov = rng.normal(size=(6, 6))
        cov = (cov @ cov.T).ravel()
        p = rng.normal(size=7)
        out.append(('/auv/pose', t + 10_000_000, T[POSE](
            _header(t, 'map'), T['geometry_msgs/msg/PoseWithCovariance'](
                pose(T['geometry_msgs/msg/Point'](*p[:3]),
                     T['geometry_msgs/msg/Quaternion'](*p[3:])), cov))))
        if i % 3 == 0:
            cells = rng.normal(size=12)
            layout = T['std_msgs/msg/MultiArrayLayout'](
                [T['std_msgs/msg/MultiArrayDimension']('rows', 3, 12),
                 T['std_msgs/msg/MultiArrayDimension']('cols', 4, 4)], 0)
            out.append(('/map/grid', t + 20_000_000, T[GRID](layout, cells)))
    return out


def _write(path: Path, msgs: list[tuple[str, int, Any]]) -> None:
    with BagWriter(path) as w:
        for topic, msgtype in TOPICS.items():
            w.add_topic(topic, msgtype, QOS[topic])
        for topic, t, msg in msgs:
            w.write(topic, t, msg)


@pytest.fixture(scope='module')
def sample(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, list[tuple[str, int, Any]]]:
    path = tmp_path_factory.mktemp('bags') / 'sample'
    msgs = _messages()
    _write(path, msgs)
    return path, msgs


def _copy(sample_path: Path, dst: Path) -> tuple[Path, Path]:
    """A copy of the sample bag folder and its .mcap file."""
    shutil.copytree(sample_path, dst)
    return dst, dst / f'{sample_path.name}.mcap'


# ---------------------------------------------------------------------------------------------
# Round trip
# ---------------------------------------------------------------------------------------------


def test_roundtrip_matches_with_bagio_and_with_independent_mcap_reader(sample):
    path, msgs = sample
    expected = [(topic, t, plain(m)) for topic, t, m in sorted(msgs, key=lambda x: x[1])]

    ours = read_messages(path)
    assert [(m.topic, m.timestamp_ns, plain(m.msg)) for m in ours] == expected
    assert [m.msgtype for m in ours] == [TOPICS[t] for t, _, _ in expected]

    with (path / 'sample.mcap').open('rb') as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        theirs = [(channel.topic, message.log_time, schema.name, plain(decoded))
                  for schema, channel, message, decoded in reader.iter_decoded_messages()]
    theirs.sort(key=lambda x: x[1])
    assert [(topic, t, d) for topic, t, _, d in theirs] == expected
    assert {s for _, _, s, _ in theirs} == set(TOPICS.values())


def test_topic_info_counts_types_qos_and_times(sample):
    path, msgs = sample
    with open_bag(path) as bag:
        assert set(bag.topics) == set(TOPICS)
        for topic, info in bag.topics.items():
            assert info.msgtype == TOPICS[topic]
            assert info.count == sum(1 for t, _, _ in msgs if t == topic)
            assert info.offered_qos == (QOS[topic],)
        assert bag.message_count == len(msgs)
        assert bag.start_ns == min(t for _, t, _ in msgs)
        assert bag.end_ns == max(t for _, t, _ in msgs)
        assert bag.duration_ns == bag.end_ns - bag.start_ns
    assert bag.topics['/map/grid'].offered_qos[0].durability.name == 'TRANSIENT_LOCAL'
    assert bag.topics['/auv/altimeter'].offered_qos[0].reliability.name == 'BEST_EFFORT'


def test_single_mcap_file_reads_like_the_folder(sample):
    path, msgs = sample
    with open_bag(path / 'sample.mcap') as bag:
        assert bag.message_count == len(msgs)
        # without metadata.yaml the QoS comes from the MCAP channel metadata
        assert bag.topics['/auv/velocity'].offered_qos == (QOS['/auv/velocity'],)
        assert sum(1 for _ in bag.messages()) == len(msgs)


def test_messages_are_in_log_time_order_with_filter_and_start_offset(tmp_path):
    msgs = _messages(seed=3)
    shuffled = [msgs[i] for i in np.random.default_rng(0).permutation(len(msgs))]
    _write(tmp_path / 'shuffled', shuffled)
    with open_bag(tmp_path / 'shuffled') as bag:
        stamps = [m.timestamp_ns for m in bag.messages()]
        assert stamps == sorted(t for _, t, _ in msgs)

        only = list(bag.messages(['/auv/altimeter', '/map/grid']))
        assert {m.topic for m in only} == {'/auv/altimeter', '/map/grid'}
        assert len(only) == bag.topics['/auv/altimeter'].count + bag.topics['/map/grid'].count

        offset = 1_000_000_000
        late = list(bag.messages(['/auv/velocity'], start_offset_ns=offset))
        want = sorted(t for topic, t, _ in msgs
                      if topic == '/auv/velocity' and t >= bag.start_ns + offset)
        assert [m.timestamp_ns for m in late] == want
        assert late and len(late) < bag.topics['/auv/velocity'].count

        decoded = next(bag.decoded(['/auv/velocity']))
        assert decoded.msg.header.frame_id == 'base_link'


def test_deserialize_and_serialize_round_trip():
    _, _, msg = _messages()[1]
    raw = bagio.serialize(msg, RANGE)
    assert plain(bagio.deserialize(raw, RANGE)) == plain(msg)


# ---------------------------------------------------------------------------------------------
# Bad bags: one BagError each, with a message naming the problem
# ---------------------------------------------------------------------------------------------


def test_missing_path(tmp_path):
    with pytest.raises(BagError, match=r'^bag not found: .*nothing$'):
        open_bag(tmp_path / 'nothing')


def test_not_a_bag(tmp_path):
    (tmp_path / 'plain').mkdir()
    with pytest.raises(BagError, match='not a bag: .*folder without metadata.yaml'):
        open_bag(tmp_path / 'plain')
    (tmp_path / 'notes.txt').write_text('hello')
    with pytest.raises(BagError, match=r'not a bag: .*notes.txt \(expected a rosbag2 folder'):
        open_bag(tmp_path / 'notes.txt')


def test_truncated_mcap_is_detected_on_open(sample, tmp_path):
    folder, mcap = _copy(sample[0], tmp_path / 'cut')
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) // 2])
    for target in (folder, mcap):
        with pytest.raises(BagError, match='truncated or corrupted .mcap file'):
            open_bag(target)


def test_corrupted_bytes_in_the_middle_are_detected_while_reading(sample, tmp_path):
    folder, mcap = _copy(sample[0], tmp_path / 'corrupt')
    with mcap.open('rb') as f:
        chunk = make_reader(f).get_summary().chunk_indexes[0]
    data = bytearray(mcap.read_bytes())
    middle = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[middle:middle + 16] = bytes(16)  # zeros over message bytes inside the chunk
    mcap.write_bytes(bytes(data))
    with open_bag(folder) as bag, pytest.raises(BagError, match=r'corrupted .*checksum'):
        for _ in bag.messages():
            pass


def test_corrupted_file_start_is_detected_on_open(sample, tmp_path):
    folder, mcap = _copy(sample[0], tmp_path / 'badmagic')
    data = bytearray(mcap.read_bytes())
    data[:4] = b'JUNK'
    mcap.write_bytes(bytes(data))
    with pytest.raises(BagError, match='not an MCAP file'):
        open_bag(folder)


def test_chunk_index_pointing_outside_the_data_is_detected_on_open(sample, tmp_path):
    folder, mcap = _copy(sample[0], tmp_path / 'badindex')
    with mcap.open('rb') as f:
        chunk = make_reader(f).get_summary().chunk_indexes[0]
    data = bytearray(mcap.read_bytes())
    key = struct.pack('<QQQ', chunk.message_start_time, chunk.message_end_time,
                      chunk.chunk_start_offset)
    at = data.index(key) + 16        # the chunk start offset inside the chunk index record
    data[at:at + 8] = struct.pack('<Q', len(data) * 2)
    mcap.write_bytes(bytes(data))
    with pytest.raises(BagError, match=r'corrupted \.mcap file \(chunk index does not match'):
        open_bag(folder)


def test_empty_bag(tmp_path):
    with BagWriter(tmp_path / 'empty') as w:
        w.add_topic('/auv/velocity', TWIST)
    with pytest.raises(BagError, match=r'empty: no messages \(/auv/velocity\)'):
        open_bag(tmp_path / 'empty')
    with open_bag(tmp_path / 'empty', allow_empty=True) as bag:
        assert bag.message_count == 0
        assert list(bag.messages()) == []


def test_missing_topic_lists_what_is_there(sample):
    with pytest.raises(BagError, match=r'missing topic /nav/odom; it has .*/auv/altimeter '
                                       r'\(sensor_msgs/msg/Range\)'):
        open_bag(sample[0], require=['/auv/velocity', '/nav/odom'])
    with open_bag(sample[0]) as bag, pytest.raises(BagError, match='missing topic /nope'):
        bag.messages(['/nope'])


def test_wrong_type_names_expected_and_found(sample):
    with pytest.raises(BagError, match='topic /auv/velocity has type geometry_msgs/msg/'
                                       'TwistStamped, expected sensor_msgs/msg/Range'):
        read_messages(sample[0], {'/auv/velocity': RANGE})


def test_undecodable_bytes_and_unknown_types():
    with pytest.raises(BagError, match='cannot decode a sensor_msgs/msg/Range'):
        bagio.deserialize(b'\x00\x01\x00\x00\x01', RANGE)
    with pytest.raises(BagError, match='unknown message type'):
        bagio.deserialize(b'', 'my_pkg/msg/Nothing')


def test_bag_error_is_a_package_error_with_one_line_messages(sample, tmp_path):
    assert issubclass(BagError, WienerMappingError)
    folder, mcap = _copy(sample[0], tmp_path / 'oneline')
    mcap.write_bytes(mcap.read_bytes()[:100])
    with pytest.raises(BagError) as info:
        open_bag(folder)
    assert '\n' not in str(info.value)


# ---------------------------------------------------------------------------------------------
# Writer
# ---------------------------------------------------------------------------------------------


def test_writer_refuses_existing_output(sample, tmp_path):
    with pytest.raises(BagError, match='exists already'):
        BagWriter(sample[0])
    (tmp_path / 'data').mkdir()
    (tmp_path / 'data' / 'keep.txt').write_text('precious')
    with pytest.raises(BagError, match='not a bag folder; refusing'):
        BagWriter(tmp_path / 'data', overwrite=True)
    assert (tmp_path / 'data' / 'keep.txt').exists()


def test_writer_overwrite_replaces_a_bag(sample, tmp_path):
    folder, _ = _copy(sample[0], tmp_path / 'old')
    with BagWriter(folder, overwrite=True) as w:
        w.add_topic('/only', RANGE)
        w.write('/only', T0, _messages()[1][2])
    with open_bag(folder) as bag:
        assert list(bag.topics) == ['/only']
        assert bag.message_count == 1


def test_writer_finalizes_on_exception(tmp_path):
    msgs = _messages()[:10]
    with pytest.raises(RuntimeError, match='boom'), BagWriter(tmp_path / 'crash') as w:
        for topic, msgtype in TOPICS.items():
            w.add_topic(topic, msgtype)
        for topic, t, msg in msgs:
            w.write(topic, t, msg)
        raise RuntimeError('boom')
    assert (tmp_path / 'crash' / 'metadata.yaml').is_file()
    got = read_messages(tmp_path / 'crash')
    assert [(m.topic, m.timestamp_ns) for m in got] == [(t, s) for t, s, _ in msgs]


def test_writer_rejects_unknown_topic_and_type(tmp_path):
    with BagWriter(tmp_path / 'w') as w:
        with pytest.raises(BagError, match='topic /x was not added'):
            w.write_raw('/x', T0, b'')
        with pytest.raises(BagError, match='unknown message type'):
            w.add_topic('/x', 'my_pkg/msg/Nothing')
        w.add_topic('/x', RANGE)
        with pytest.raises(BagError, match='cannot add it again as'):
            w.add_topic('/x', TWIST)
        w.write_raw('/x', T0, bagio.serialize(_messages()[1][2], RANGE))
    assert read_messages(tmp_path / 'w', {'/x': RANGE})[0].msg.header.frame_id == 'altimeter'


def test_writer_output_matches_rosbags_own_writer(tmp_path):
    # BagWriter writes the .mcap with the mcap library and metadata.yaml itself; rosbags' own
    # writer is the reference for what a version-8 MCAP bag holds. Over several chunks (closed
    # past 1 MiB), both must read back the same through rosbags, and ours must carry chunk CRCs.
    from rosbags.rosbag2 import Reader, StoragePlugin, Writer

    rng = np.random.default_rng(11)
    msgs = _messages()
    payloads = [(T0 + int(t), bytes(rng.integers(0, 256, size=int(n), dtype=np.uint8)))
                for t, n in zip(rng.integers(0, 10**12, size=400),
                                rng.integers(1, 20_000, size=400))]
    ours = tmp_path / 'ours'
    with BagWriter(ours) as w:
        for topic, msgtype in TOPICS.items():
            w.add_topic(topic, msgtype, QOS[topic])
        for topic, t, msg in msgs:
            w.write(topic, t, msg)
        for i, (t, raw) in enumerate(payloads):
            w.write_raw('/map/grid' if i % 3 else '/auv/pose', t, raw)
    theirs = tmp_path / 'theirs'
    ref = Writer(theirs, version=8, storage_plugin=StoragePlugin.MCAP)
    ref.open()
    conns = {topic: ref.add_connection(topic, msgtype, typestore=bagio.typestore(),
                                       offered_qos_profiles=[QOS[topic]])
             for topic, msgtype in TOPICS.items()}
    for topic, t, msg in msgs:
        ref.write(conns[topic], t, bagio.serialize(msg, TOPICS[topic]))
    for i, (t, raw) in enumerate(payloads):
        ref.write(conns['/map/grid' if i % 3 else '/auv/pose'], t, raw)
    ref.close()

    def contents(path: Path) -> tuple[list, list]:
        with Reader(path) as r:
            info = sorted((c.topic, c.msgtype, c.msgdef, c.digest, c.msgcount,
                           tuple(c.ext.offered_qos_profiles)) for c in r.connections)
            data = [(c.topic, t, bytes(raw)) for c, t, raw in r.messages()]
        return info, data

    assert contents(ours) == contents(theirs)
    assert contents(ours / 'ours.mcap') == contents(theirs / 'theirs.mcap')
    meta = [yaml.safe_load((p / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
            for p in (ours, theirs)]
    for m in meta:
        m['relative_file_paths'] = m['files'][0]['path'] = None
        m.pop('ros_distro')
        for t in m['topics_with_message_count']:   # the same list, dumped by another library
            t['topic_metadata']['offered_qos_profiles'] = yaml.safe_load(
                t['topic_metadata']['offered_qos_profiles'])
    assert meta[0] == meta[1]
    with (ours / 'ours.mcap').open('rb') as f:
        chunks = [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]
    assert len(chunks) > 3 and all(c.uncompressed_crc != 0 for c in chunks)


@pytest.mark.parametrize('shuffled', [False, True])
def test_reader_order_matches_the_mcap_reader(tmp_path, shuffled):
    # Log-time order across chunks, ties in file order, also when the chunks overlap in time (a
    # writer that got its messages out of order): the mcap library's reader is the reference
    rng = np.random.default_rng(13)
    n = 3000
    stamps = T0 + (np.arange(n) // 2) * 1_000_000       # pairs of equal log times
    if shuffled:
        stamps = rng.permutation(stamps)
    with BagWriter(tmp_path / 'b') as w:
        for topic in ('/a', '/b', '/c'):
            w.add_topic(topic, GRID)
        for i, t in enumerate(stamps.tolist()):
            w.write_raw(('/a', '/b', '/c')[i % 3], t,
                        bytes(rng.integers(0, 256, size=int(rng.integers(1, 2000)),
                                           dtype=np.uint8)))
    mcap = tmp_path / 'b' / 'b.mcap'
    with mcap.open('rb') as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    assert len(chunks) > 3
    # in order, the chunks follow each other in time; shuffled, they overlap
    assert shuffled != all(a.message_end_time <= b.message_start_time
                           for a, b in zip(chunks, chunks[1:]))
    with open_bag(tmp_path / 'b') as bag:
        for topics, offset in ((None, 0), (['/a', '/c'], 0), (['/b'], 1_234_567_891)):
            ours = [(m.topic, m.timestamp_ns, m.raw)
                    for m in bag.messages(topics, start_offset_ns=offset)]
            with mcap.open('rb') as f:
                theirs = [(c.topic, m.log_time, m.data) for _, c, m in make_reader(
                    f, validate_crcs=True).iter_messages(topics, log_time_order=True,
                                                         starting_at=bag.start_ns + offset)]
            assert ours == theirs and len(ours) > 100


# ---------------------------------------------------------------------------------------------
# Crash safety: flushed chunks and bag-recover
# ---------------------------------------------------------------------------------------------


def _unfinished(path: Path, msgs: list[tuple[str, int, Any]], flush_every: int) -> tuple[Path, list[int]]:
    """A bag written with a flush after every ``flush_every`` messages and never closed (as a
    killed recorder leaves it: the writer's file is copied, then the writer is dropped); the
    message counts at each flush."""
    w = BagWriter(path).open()
    for topic, msgtype in TOPICS.items():
        w.add_topic(topic, msgtype, QOS[topic])
    flushed = []
    for i, (topic, t, msg) in enumerate(msgs, 1):
        w.write(topic, t, msg)
        if i % flush_every == 0:
            w.flush()
            flushed.append(i)
    w.write(*msgs[0][:2], msgs[0][2])   # unflushed: lost with the process
    copy = path.parent / (path.name + '_killed')
    shutil.copytree(path, copy)
    w.close()
    return copy, flushed


def test_unfinished_bag_is_refused_with_a_pointer_to_bag_recover(sample, tmp_path):
    killed, _ = _unfinished(tmp_path / 'rec', sample[1], 25)
    assert not (killed / 'metadata.yaml').exists()
    with pytest.raises(BagError, match=r'not finalized\).*wiener-mapping bag-recover'):
        open_bag(killed)


@pytest.mark.parametrize('cut', [0, 1, 17, 400, 4000])
def test_recover_keeps_every_flushed_message_in_order_with_types_and_qos(sample, tmp_path, cut):
    msgs = sample[1]
    killed, flushed = _unfinished(tmp_path / 'rec', msgs, 25)
    mcap = killed / 'rec.mcap'
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) - cut])       # a cut inside the last flushed chunk, too
    report = bagio.recover_bag(killed, tmp_path / 'out')
    # whole flushes survive: the last one if the cut missed it, else the one before
    assert report.messages in (flushed[-1], flushed[-2])
    assert report.messages == flushed[-1] or cut > 0
    assert report.stopped is not None
    assert report.bytes_total == len(data) - cut
    got = read_messages(tmp_path / 'out')
    assert [(m.topic, m.timestamp_ns) for m in got] == [(t, s) for t, s, _ in msgs[:report.messages]]
    assert [plain(m.msg) for m in got] == [plain(m) for _, _, m in msgs[:report.messages]]
    with open_bag(tmp_path / 'out') as bag:
        assert {t: i.msgtype for t, i in bag.topics.items()} == TOPICS
        assert {t: i.offered_qos for t, i in bag.topics.items()} == {t: (q,) for t, q in QOS.items()}
    # the mcap library reads it too, through its index (footer, summary), with CRCs checked
    with (tmp_path / 'out' / 'out.mcap').open('rb') as f:
        reader = make_reader(f, validate_crcs=True)
        assert sum(1 for _ in reader.iter_messages()) == report.messages


def test_recover_of_a_finalized_bag_copies_it_and_bad_inputs_are_one_line_errors(sample, tmp_path):
    report = bagio.recover_bag(sample[0], tmp_path / 'copy')
    assert report.stopped is None and report.messages == len(sample[1])
    assert report.bytes_read == report.bytes_total
    (tmp_path / 'empty.mcap').write_bytes(b'')
    with pytest.raises(BagError, match='no complete message'):
        bagio.recover_bag(tmp_path / 'empty.mcap', tmp_path / 'o1')
    assert not (tmp_path / 'o1').exists()
    with pytest.raises(BagError, match='exists already'):
        bagio.recover_bag(sample[0], tmp_path / 'copy')
    with pytest.raises(BagError, match='bag not found'):
        bagio.recover_bag(tmp_path / 'nothing', tmp_path / 'o2')


def test_flush_period_writes_through_without_explicit_flushes(tmp_path, monkeypatch):
    clock = [100.0]
    monkeypatch.setattr(bagio.time, 'monotonic', lambda: clock[0])
    w = BagWriter(tmp_path / 'p', flush_period_s=0.5).open()
    w.add_topic('/auv/altimeter', RANGE)
    msg = T[RANGE](_header(T0, 's'), 0, 0.1, 0.1, 100.0, 1.0, 0.0)
    w.write('/auv/altimeter', T0, msg)
    clock[0] += 0.4
    assert not w.maybe_flush() and w.flushes == 0
    clock[0] += 0.2
    assert w.maybe_flush() and w.flushes == 1       # idle recorder: its loop flushes
    w.write('/auv/altimeter', T0 + 1, msg)
    clock[0] += 0.6
    w.write('/auv/altimeter', T0 + 2, msg)           # a write past the period flushes
    assert w.flushes == 2
    assert bagio.recover_bag(w.path, tmp_path / 'r').messages == 3
    w.close()
    with pytest.raises(BagError, match='flush period must be > 0'):
        BagWriter(tmp_path / 'q', flush_period_s=0.0)
