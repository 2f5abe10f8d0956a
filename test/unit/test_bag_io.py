# SPDX-License-Identifier: Apache-2.0
"""Bags written with rosbags read back into RunLogs; an independent MCAP reader; bad bags."""

import math
import struct
import zlib

from bagtools import DEG, installed_type_hash, mcap_records, SAMPLE, write_tracking_bag
import numpy as np
import pytest
import yaml

from tensegrity_mpc.analysis import bag_io, metrics
from tensegrity_mpc.analysis.bag_io import BagError, NAMESPACE
from tensegrity_mpc.analysis.runlog import PHASES


def test_a_synthetic_bag_reads_back_into_an_aligned_runlog(tmp_path):
    _, exp = write_tracking_bag(tmp_path / 'bag', n=300, err=0.01)
    logs = bag_io.bag_to_runlogs(tmp_path / 'bag')
    assert list(logs) == ['track_test']
    log = logs['track_test']
    assert len(log) == 300
    assert log.source == 'simulation' and log.formulation == 'torque'
    assert log.sample_time == SAMPLE
    np.testing.assert_allclose(log['t'], np.arange(300) * SAMPLE, atol=1e-9)
    np.testing.assert_allclose(log['theta_ref'], exp['theta_ref'], atol=1e-12)
    np.testing.assert_allclose(log['theta_ref'] - log['theta_meas'], 0.01, atol=1e-12)
    np.testing.assert_allclose(log['theta_ref'] - log['theta_true'], 0.005, atol=1e-12)
    # the set-point computed from sample k (arrives before sample k+1) is held at sample k
    np.testing.assert_allclose(log['tau_cmd'][:, 0], np.arange(300))
    np.testing.assert_allclose(log['solve_ms'], 1.0 + np.arange(300) % 10)
    assert log.deadline_misses == int(np.count_nonzero(1.0 + np.arange(300) % 10 > 7.0))
    m = metrics.compute(log)
    assert m['rmse_deg'] == pytest.approx(0.01 / DEG)
    assert m['rmse_true_deg'] == pytest.approx(0.005 / DEG)


def test_phases_come_from_the_reference_and_the_mode_switch(tmp_path):
    write_tracking_bag(tmp_path / 'bag', n=400, move_s=1.0, stiffness_at=300)
    log = bag_io.bag_to_runlogs(tmp_path / 'bag')['track_test']
    t, phase = log['t'], log['phase']
    assert np.all(phase[t < 0.99] == PHASES.index('tracking'))
    # the switch arrives after sample 300: it applies from sample 301 on
    assert np.all(phase[(t > 1.01) & (t < 300.5 * SAMPLE)] == PHASES.index('hold'))
    assert np.all(phase[t > 300.5 * SAMPLE] == PHASES.index('stiffness'))
    assert log.modes == ['tracking', 'stiffness']
    assert log['mode'][0] == 0 and log['mode'][-1] == 1
    assert metrics.compute(log)['kind'] == 'stiffness'


def test_the_bag_has_ros2_bag_metadata_and_run_info(tmp_path):
    write_tracking_bag(tmp_path / 'bag', n=50, run_info={'seed': 3, 'plant_profile': 'ideal'})
    doc = yaml.safe_load((tmp_path / 'bag' / 'metadata.yaml').read_text())
    info = doc['rosbag2_bagfile_information']
    assert info['version'] == 9 and info['storage_identifier'] == 'mcap'
    assert info['relative_file_paths'] == ['bag.mcap']
    topics = {t['topic_metadata']['name']: t for t in info['topics_with_message_count']}
    assert topics[f'{NAMESPACE}/joint_states']['message_count'] == 50
    assert topics[f'{NAMESPACE}/joint_states']['topic_metadata']['type'] == \
        'sensor_msgs/msg/JointState'
    assert 'best_effort' in str(topics[f'{NAMESPACE}/joint_states']['topic_metadata'])
    assert '"seed": 3' in info['custom_data']['tensegrity.run_info']
    log = bag_io.bag_to_runlogs(tmp_path / 'bag')['track_test']
    assert log.meta['seed'] == 3 and log.meta['plant_profile'] == 'ideal'


def test_an_independent_mcap_reader_decodes_the_bag(tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    write_tracking_bag(tmp_path / 'bag', n=40)
    counts = {}
    with open(tmp_path / 'bag' / 'bag.mcap', 'rb') as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == 'ros2'
        for _schema, channel, message, decoded in reader.iter_decoded_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.topic.endswith('/joint_states'):
                assert list(decoded.name) == ['theta', 'cable_1', 'cable_2']
                assert decoded.header.stamp.sec == 1000
            assert message.log_time > 0
        summary = reader.get_summary()
    assert counts[f'{NAMESPACE}/joint_states'] == 40
    assert summary.statistics.message_count == sum(counts.values())


def _channels(mcap_path):
    from mcap.reader import make_reader
    with open(mcap_path, 'rb') as f:
        summary = make_reader(f).get_summary()
    return {c.topic: (summary.schemas[c.schema_id].name, dict(c.metadata))
            for c in summary.channels.values()}


def test_channels_and_metadata_carry_qos_and_the_installed_type_hash(tmp_path):
    """As Jazzy's rosbag2 writes them (rosbag2_storage_mcap create_topic, yaml.hpp v9)."""
    write_tracking_bag(tmp_path / 'bag', n=10)
    channels = _channels(tmp_path / 'bag' / 'bag.mcap')
    assert set(channels) == {t.name for t in bag_io.TOPICS}
    doc = yaml.safe_load((tmp_path / 'bag' / 'metadata.yaml').read_text())
    info = doc['rosbag2_bagfile_information']
    assert info['version'] == 9 and info['ros_distro'] == 'jazzy'
    topics = {t['topic_metadata']['name']: t['topic_metadata']
              for t in info['topics_with_message_count']}
    for spec in bag_io.TOPICS:
        msgtype, meta = channels[spec.name]
        assert msgtype == spec.msgtype
        assert set(meta) == {'offered_qos_profiles', 'topic_type_hash'}
        expected = installed_type_hash(spec.msgtype)
        if expected is None:
            pytest.skip(f'no installed type description for {spec.msgtype} (no ROS messages)')
        assert meta['topic_type_hash'] == expected, spec.name
        assert topics[spec.name]['type_description_hash'] == expected
        # the QoS string is rosbag2's version-9 YAML, the same profiles as metadata.yaml
        qos = yaml.safe_load(meta['offered_qos_profiles'])
        assert qos == topics[spec.name]['offered_qos_profiles']
        assert list(qos[0]) == ['history', 'depth', 'reliability', 'durability', 'deadline',
                                'lifespan', 'liveliness', 'liveliness_lease_duration',
                                'avoid_ros_namespace_conventions']
        assert qos[0]['reliability'] == ('best_effort' if spec.qos == 'sensor' else 'reliable')
    # rosbags' reader sees the same hashes (from metadata.yaml)
    from rosbags.rosbag2 import Reader
    with Reader(tmp_path / 'bag') as reader:
        assert {c.topic: c.digest for c in reader.connections} == \
            {t: m['topic_type_hash'] for t, (_, m) in channels.items()}


def test_crcs_are_present_and_correct(tmp_path):
    from mcap.records import Chunk, DataEnd, Footer
    from mcap.stream_reader import CRCValidationError
    write_tracking_bag(tmp_path / 'bag', n=300, flush_every=100)
    mcap = tmp_path / 'bag' / 'bag.mcap'
    records, chunks = mcap_records(mcap)      # raises on a wrong chunk or data CRC
    assert len(chunks) >= 3
    assert all(c.uncompressed_crc != 0 for c, _ in chunks)
    assert all(zlib.crc32(c.data) == c.uncompressed_crc for c, _ in chunks)
    data_end = next(r for r in records if isinstance(r, DataEnd))
    footer = next(r for r in records if isinstance(r, Footer))
    raw = mcap.read_bytes()
    # data section CRC: every byte from the magic up to the DataEnd record (MCAP spec)
    end = raw.index(struct.pack('<BQI', 0x0F, 4, data_end.data_section_crc))
    assert data_end.data_section_crc == zlib.crc32(raw[:end]) != 0
    # summary CRC: the summary through the footer's summary_offset_start field
    assert footer.summary_crc == zlib.crc32(raw[footer.summary_start:-8 - 4]) != 0
    # and the reader does check them: one flipped byte inside a chunk is caught
    first = chunks[0][0]
    at = raw.index(first.data) + len(first.data) // 2
    bad = tmp_path / 'bad.mcap'
    bad.write_bytes(raw[:at] + bytes([raw[at] ^ 0xFF]) + raw[at + 1:])
    with pytest.raises(CRCValidationError):
        mcap_records(bad)
    assert isinstance(first, Chunk)


def test_every_chunk_holds_messages_and_its_times_are_theirs(tmp_path):
    from mcap.records import Message
    w, _ = write_tracking_bag(tmp_path / 'bag', n=120, close=False, flush_every=40)
    w.flush()
    w.flush()       # a flush with nothing new writes nothing
    w.close()
    _, chunks = mcap_records(tmp_path / 'bag' / 'bag.mcap')
    assert len(chunks) == 4      # flushes after samples 0, 40 and 80, then the close
    for chunk, inner in chunks:
        times = [r.log_time for r in inner if isinstance(r, Message)]
        assert times, 'empty chunk'
        assert (chunk.message_start_time, chunk.message_end_time) == (min(times), max(times))
    # the schemas and channels travel with the first messages, in the first chunk
    kinds = [type(r).__name__ for r in chunks[0][1]]
    assert kinds.index('Message') > kinds.index('Channel') > kinds.index('Schema')


def test_full_chunks_close_and_every_index_points_at_its_record(tmp_path):
    """Chunk and message indexes (what indexed readers, rosbag2's among them, seek with)."""
    from bagtools import ser, string
    from mcap.reader import make_reader
    from mcap.records import ChunkIndex
    from mcap_ros2.decoder import DecoderFactory
    w = bag_io.BagWriter(tmp_path / 'bag', topics=bag_io.TOPICS)
    texts = [f'{k:04d}' + 'x' * 20_000 for k in range(100)]     # 2 MB: chunks close by size
    for k, text in enumerate(texts):
        w.write(bag_io.RUN_INFO_TOPIC, 1_000 + k, ser(string(text)))
        w.write(f'{NAMESPACE}/stiffness', 1_000 + k, ser(bag_io._typestore().types[
            'std_msgs/msg/Float64'](data=float(k))))
    w.close()
    mcap = tmp_path / 'bag' / 'bag.mcap'
    raw = mcap.read_bytes()
    records, chunks = mcap_records(mcap)
    assert len(chunks) >= 2
    indexes = [r for r in records if isinstance(r, ChunkIndex)]
    assert len(indexes) == len(chunks)
    n_indexed = 0
    for ci, (chunk, _) in zip(indexes, chunks, strict=True):
        op, length = struct.unpack_from('<BQ', raw, ci.chunk_start_offset)
        assert op == 0x06 and 9 + length == ci.chunk_length
        assert (ci.message_start_time, ci.message_end_time) == \
            (chunk.message_start_time, chunk.message_end_time)
        for cid, offset in ci.message_index_offsets.items():
            # message index record: opcode, length, channel id, array of (log time, offset)
            op, _, ch, size = struct.unpack_from('<BQHI', raw, offset)
            assert (op, ch) == (0x07, cid)
            entries = struct.unpack_from(f'<{size // 8}Q', raw, offset + 15)
            for log_time, at in zip(entries[::2], entries[1::2], strict=True):
                op, _, ch, _, log, _ = struct.unpack_from('<BQHIQQ', chunk.data, at)
                assert (op, ch, log) == (0x05, cid, log_time)
                n_indexed += 1
    assert n_indexed == 200
    got = []
    with open(mcap, 'rb') as f:
        for _, _, _, msg in make_reader(f, decoder_factories=[DecoderFactory()]) \
                .iter_decoded_messages(topics=[bag_io.RUN_INFO_TOPIC]):
            got.append(msg.data)
    assert got == texts


def test_a_bag_without_messages_has_its_channels_and_no_chunk(tmp_path):
    w = bag_io.BagWriter(tmp_path / 'bag', topics=bag_io.TOPICS[:2])
    w.flush()
    w.close()
    records, chunks = mcap_records(tmp_path / 'bag' / 'bag.mcap')
    assert chunks == []
    assert set(_channels(tmp_path / 'bag' / 'bag.mcap')) == {t.name for t in bag_io.TOPICS[:2]}
    assert bag_io.topic_counts(tmp_path / 'bag') == {}


def test_a_topic_without_messages_is_listed_and_a_flush_before_any_message_loses_nothing(
        tmp_path):
    """The MCAP library drops a chunk without messages: the schemas and channels must not go."""
    from bagtools import ser, string
    from mcap.records import Channel, Header, Message, Schema
    from rosbags.rosbag2 import Reader
    names = {t.name for t in bag_io.TOPICS}
    w = bag_io.BagWriter(tmp_path / 'bag', topics=bag_io.TOPICS)
    mcap = tmp_path / 'bag' / 'bag.mcap'
    w.flush()                   # before the first message: nothing is written
    records, chunks = mcap_records(mcap, unfinished=True)
    assert [type(r) for r in records] == [Header] and chunks == []
    w.write(bag_io.RUN_INFO_TOPIC, 100, ser(string('{}')))
    w.flush()
    w.flush()
    killed = tmp_path / 'killed'     # SIGKILL now: run_info is the only topic with a message
    killed.mkdir()
    (killed / 'killed.mcap').write_bytes(mcap.read_bytes())
    for k in range(3):
        w.write(bag_io.RUN_INFO_TOPIC, 200 + k, ser(string(str(k))))
        w.flush()
    w.close()
    # the killed file: every schema and channel in the first chunk, ahead of its message
    _, chunks = mcap_records(killed / 'killed.mcap', unfinished=True)
    assert len(chunks) == 1
    inner = chunks[0][1]
    assert {r.topic for r in inner if isinstance(r, Channel)} == names
    assert {r.name for r in inner if isinstance(r, Schema)} == {t.msgtype for t in bag_io.TOPICS}
    assert isinstance(inner[-1], Message) and sum(isinstance(r, Message) for r in inner) == 1
    recovered = bag_io.recover(killed)
    assert set(_channels(recovered / 'killed.recovered.mcap')) == names
    assert bag_io.topic_counts(recovered) == {bag_io.RUN_INFO_TOPIC: 1}
    # the finished bag after five flushes: one chunk per flush that had messages, all indexed
    from mcap.reader import make_reader
    _, chunks = mcap_records(mcap)
    assert len(chunks) == 4
    with open(mcap, 'rb') as f:
        summary = make_reader(f).get_summary()
    assert len(summary.chunk_indexes) == summary.statistics.chunk_count == 4
    assert summary.statistics.message_count == 4
    assert dict(summary.statistics.channel_message_counts) == {1 + [t.name for t in
                                                               bag_io.TOPICS].index(
        bag_io.RUN_INFO_TOPIC): 4}
    assert set(_channels(mcap)) == names
    info = yaml.safe_load((tmp_path / 'bag' / 'metadata.yaml').read_text())[
        'rosbag2_bagfile_information']
    counts = {t['topic_metadata']['name']: t['message_count']
              for t in info['topics_with_message_count']}
    assert counts == {n: 4 if n == bag_io.RUN_INFO_TOPIC else 0 for n in names}
    with Reader(tmp_path / 'bag') as reader:
        assert {c.topic for c in reader.connections} == names


def test_the_rosbag2_metadata_record_is_metadata_yaml_after_the_last_chunk(tmp_path):
    """As rosbag2_storage_mcap's update_metadata stores it, indexed in the summary."""
    from mcap.reader import make_reader
    from mcap.records import Chunk, DataEnd, Metadata
    write_tracking_bag(tmp_path / 'bag', n=100, flush_every=30)
    mcap = tmp_path / 'bag' / 'bag.mcap'
    records, _ = mcap_records(mcap)
    top = [r for r in records if isinstance(r, (Chunk, Metadata, DataEnd))]
    assert [type(r) for r in top[-2:]] == [Metadata, DataEnd]     # after every chunk
    with open(mcap, 'rb') as f:
        reader = make_reader(f)
        [index] = reader.get_summary().metadata_indexes
        [meta] = list(reader.iter_metadata())
    assert index.name == meta.name == 'rosbag2'
    raw = mcap.read_bytes()
    assert raw[index.offset] == 0x0C and \
        struct.unpack_from('<Q', raw, index.offset + 1)[0] + 9 == index.length
    doc = yaml.safe_load((tmp_path / 'bag' / 'metadata.yaml').read_text())
    assert set(meta.metadata) == {'serialized_metadata'}
    assert yaml.safe_load(meta.metadata['serialized_metadata']) == \
        doc['rosbag2_bagfile_information']


def test_an_unfinished_bag_is_readable_up_to_the_last_flush_and_recoverable(tmp_path):
    w, exp = write_tracking_bag(tmp_path / 'bag', n=200, close=False, flush_every=50)
    # as after SIGKILL: the file holds what reached the OS, i.e. everything up to the last
    # flush (k = 150); the open chunk is still in the writer's memory
    mcap = tmp_path / 'bag' / 'bag.mcap'
    size = mcap.stat().st_size
    raw = mcap.read_bytes()
    killed = tmp_path / 'killed'
    killed.mkdir()
    (killed / 'killed.mcap').write_bytes(raw[:size])
    assert bag_io.is_unfinished(killed)
    log = bag_io.bag_to_runlogs(killed)['track_test']
    assert len(log) == 151       # samples 0..150 were flushed
    assert log.meta['bag_unfinished'] is True
    # cut in the middle of a chunk: still readable up to the previous complete chunk
    cut = tmp_path / 'cut'
    cut.mkdir()
    (cut / 'cut.mcap').write_bytes(raw[:size - 100])
    assert 0 < len(bag_io.bag_to_runlogs(cut)['track_test']) <= 151
    out = bag_io.recover(killed)
    assert out.name == 'killed.recovered' and (out / 'metadata.yaml').exists()
    assert not bag_io.is_unfinished(out)
    assert bag_io.topic_counts(out)[f'{NAMESPACE}/joint_states'] == 151
    assert bag_io.main(['recover', str(killed), str(tmp_path / 'again')]) == 0
    # recovery keeps all of it: the channels with their QoS and type hash, and every
    # message that had been flushed, byte for byte, in a bag with valid CRCs
    w.close()
    assert _channels(out / 'killed.recovered.mcap') == _channels(mcap)
    recovered = list(bag_io.iter_messages(out))
    assert recovered == list(bag_io.iter_messages(killed))
    assert recovered == list(bag_io.iter_messages(tmp_path / 'bag'))[:len(recovered)]
    _, chunks = mcap_records(out / 'killed.recovered.mcap')
    assert chunks and all(c.uncompressed_crc for c, _ in chunks)
    meta = yaml.safe_load((out / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert {t['topic_metadata']['name']: t['topic_metadata']['type_description_hash']
            for t in meta['topics_with_message_count']} == \
        {t: m['topic_type_hash'] for t, (_, m) in _channels(mcap).items()}


@pytest.mark.parametrize('case, match', [
    ('missing', 'does not exist'),
    ('empty_dir', 'not a rosbag2 MCAP bag .an empty directory'),
    ('not_a_bag', 'not a rosbag2 MCAP bag .a directory with no .mcap'),
    ('empty_file', 'is empty'),
    ('garbage', 'bad magic|cannot read bag'),
    ('wrong_topics', 'has no /tensegrity/joint_states topic'),
    ('corrupt_chunk', 'corrupted|cannot read bag|cannot decode'),
])
def test_bad_bags_give_a_clear_bag_error(tmp_path, case, match):
    bag = tmp_path / case
    if case == 'empty_dir':
        bag.mkdir()
    elif case == 'not_a_bag':
        bag.mkdir()
        (bag / 'notes.txt').write_text('hello')
    elif case == 'empty_file':
        bag.mkdir()
        (bag / 'x.mcap').write_bytes(b'')
    elif case == 'garbage':
        bag.mkdir()
        (bag / 'x.mcap').write_bytes(b'this is not an mcap file at all' * 10)
    elif case == 'wrong_topics':
        w = bag_io.BagWriter(bag, topics=[bag_io.TOPICS[-2]])
        w.close()
    elif case == 'corrupt_chunk':
        write_tracking_bag(bag, n=100)
        mcap = bag / f'{case}.mcap'
        data = bytearray(mcap.read_bytes())
        mid = len(data) // 2
        data[mid:mid + 200] = b'\xff' * 200
        mcap.write_bytes(bytes(data))
    with pytest.raises(BagError, match=match):
        bag_io.bag_to_runlogs(bag)


def test_without_the_mcap_package_writing_a_bag_is_a_clear_error_and_creates_nothing(
        tmp_path, monkeypatch):
    import sys
    monkeypatch.setitem(sys.modules, 'mcap.writer', None)       # import fails
    with pytest.raises(BagError, match=r"needs the 'mcap' package .pip install 'mcap>=1.6'"):
        bag_io.BagWriter(tmp_path / 'bag')
    assert not (tmp_path / 'bag').exists()


def test_csv_export_has_one_column_per_component(tmp_path):
    write_tracking_bag(tmp_path / 'bag', n=20)
    log = bag_io.bag_to_runlogs(tmp_path / 'bag')['track_test']
    path = bag_io.write_csv(log, tmp_path / 'x.csv')
    head = path.read_text().splitlines()[0].split(',')
    assert head[:2] == ['t', 'theta_ref'] and 'tau_meas_2' in head
    data = np.loadtxt(path, delimiter=',', skiprows=1)
    assert data.shape == (20, len(head))
    assert math.isclose(data[1, 0], SAMPLE)
