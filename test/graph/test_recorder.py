# SPDX-License-Identifier: Apache-2.0
"""Recorder node: round trip in process, SIGTERM and SIGKILL of the recorder as a subprocess."""

import json
import os
from pathlib import Path
import signal
import subprocess
import sys
import time

from bagtools import installed_type_hash, mcap_records
from graph_probe import SpinThread
import numpy as np
import pytest
import yaml

rclpy = pytest.importorskip('rclpy')

from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from rosbags.typesys import get_typestore, Stores  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64MultiArray, String  # noqa: E402

from tensegrity_mpc.analysis import bag_io  # noqa: E402
from tensegrity_mpc.nodes.recorder import Recorder  # noqa: E402

NS = '/tensegrity'
RELIABLE = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
BEST_EFFORT = QoSProfile(depth=1000, reliability=ReliabilityPolicy.BEST_EFFORT)
LATCHED = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)


def wait_for(cond, timeout=10.0, step=0.02):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(step)
    return cond()


class Publisher:
    """A node publishing joint_states and step_info like the controller side would."""

    def __init__(self, context):
        self.node = rclpy.create_node('fake_publisher', namespace=NS, context=context)
        self.js = self.node.create_publisher(JointState, 'joint_states', BEST_EFFORT)
        self.step = self.node.create_publisher(Float64MultiArray, 'mpc_controller/step_info',
                                               RELIABLE)
        self.sp = self.node.create_publisher(Float64MultiArray, 'tension_setpoint', RELIABLE)
        self.mode = self.node.create_publisher(String, 'mpc_controller/mode', LATCHED)
        self.count = 0

    def matched(self):
        return all(p.get_subscription_count() > 0 for p in (self.js, self.step, self.sp))

    def publish(self, k):
        t = 100.0 + 0.007 * k
        msg = JointState()
        msg.header.stamp.sec = int(t)
        msg.header.stamp.nanosec = int(round((t - int(t)) * 1e9))
        msg.name = ['theta', 'cable_1', 'cable_2']
        msg.position = [1.0, 0.0, 0.0]
        msg.velocity = [0.0, 0.0, 0.0]
        msg.effort = [0.0, 8.0, 6.0]
        self.js.publish(msg)
        self.step.publish(Float64MultiArray(data=[t, 1.0, 0.5, 3.0, 0.0]))
        self.sp.publish(Float64MultiArray(data=[8.0, float(k)]))
        self.count += 1


@pytest.fixture
def context():
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    yield ctx
    rclpy.try_shutdown(context=ctx)


def test_round_trip_in_process_counts_match_and_stamps_are_monotonic(context, tmp_path):
    bag = tmp_path / 'bag'
    rec = Recorder(context=context, parameter_overrides=[
        Parameter('output', value=str(bag)), Parameter('flush_period', value=0.1),
        Parameter('run_info', value=json.dumps({'experiment': 'rt', 'seed': 7})),
        Parameter('snapshot_nodes', value=['mpc_controller'])])
    ctrl = rclpy.create_node('mpc_controller', namespace=NS, context=context)
    ctrl.declare_parameter('formulation', 'torque')
    ctrl.declare_parameter('mechanism.k', 480.0)
    pub = Publisher(context)
    ex = SingleThreadedExecutor(context=context)
    for n in (rec, ctrl, pub.node):
        ex.add_node(n)
    spinner = SpinThread(ex)
    try:
        assert wait_for(pub.matched), 'recorder did not subscribe'
        pub.mode.publish(String(data='tracking'))
        for k in range(100):
            pub.publish(k)
            time.sleep(0.002)
        assert wait_for(lambda: rec.received[f'{NS}/mpc_controller/step_info'] == 100)
        assert wait_for(lambda: f'{NS}/mpc_controller' in rec._snapped)
        assert wait_for(lambda: rec.received[f'{NS}/joint_states'] == 100, timeout=3.0)
    finally:
        spinner.stop()
        rec.destroy_node()
        ctrl.destroy_node()
        pub.node.destroy_node()
    assert sum(rec.dropped.values()) == 0
    counts = bag_io.topic_counts(bag)
    for topic in ('joint_states', 'mpc_controller/step_info', 'tension_setpoint'):
        assert counts[f'{NS}/{topic}'] == 100, topic
    assert counts[f'{NS}/mpc_controller/mode'] == 1
    ts = get_typestore(Stores.ROS2_JAZZY)
    log_times, stamps = [], []
    for m in bag_io.iter_messages(bag):
        msg = ts.deserialize_cdr(m.data, m.msgtype)   # every type decodes with Jazzy's store
        log_times.append(m.log_ns)
        if m.topic.endswith('/joint_states'):
            stamps.append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
    assert np.all(np.diff(log_times) >= 0) and np.all(np.diff(stamps) > 0)
    info = bag_io.custom_data(bag)
    assert json.loads(info['tensegrity.run_info'])['seed'] == 7
    assert json.loads(info['tensegrity.recorder_stats'])['dropped'][f'{NS}/joint_states'] == 0
    params = [json.loads(ts.deserialize_cdr(m.data, m.msgtype).data)
              for m in bag_io.iter_messages(bag, [f'{NS}/run_info'])]
    snap = next(p for p in params if p.get('node') == f'{NS}/mpc_controller')
    assert snap['parameters']['formulation'] == 'torque'
    assert snap['parameters']['mechanism.k'] == 480.0


def _channel_metadata(mcap_path):
    """Return topic -> MCAP channel metadata, read with the ``mcap`` package."""
    from mcap.records import Channel
    records, _ = mcap_records(mcap_path, unfinished=True)
    return {r.topic: dict(r.metadata) for r in records if isinstance(r, Channel)}


def test_the_recorded_type_hashes_are_those_rclpy_reports(context, tmp_path):
    """topic_type_hash of every channel = the publishers' topic_type_hash in the ROS graph."""
    import importlib
    bag = tmp_path / 'bag'
    rec = Recorder(context=context, parameter_overrides=[
        Parameter('output', value=str(bag)), Parameter('snapshot_nodes', value=[''])])
    node = rclpy.create_node('type_hash_probe', namespace=NS, context=context)
    for spec in bag_io.TOPICS:
        if spec.name in ('/diagnostics', '/parameter_events'):
            continue        # published by the recorder and every node themselves
        pkg, _, name = spec.msgtype.split('/')
        qos = LATCHED if spec.qos == 'latched' else RELIABLE
        node.create_publisher(getattr(importlib.import_module(f'{pkg}.msg'), name), spec.name,
                              qos)
    try:
        def graph_hashes():
            out = {}
            for spec in bag_io.TOPICS:
                infos = node.get_publishers_info_by_topic(spec.name)
                if infos:
                    out[spec.name] = str(infos[0].topic_type_hash)
            return out
        assert wait_for(lambda: len(graph_hashes()) == len(bag_io.TOPICS))
        reported = graph_hashes()
    finally:
        rec.destroy_node()
        node.destroy_node()
    assert all(h.startswith('RIHS01_') for h in reported.values()), reported
    channels = _channel_metadata(bag / 'bag.mcap')
    assert {t: m['topic_type_hash'] for t, m in channels.items()} == reported
    meta = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert {t['topic_metadata']['name']: t['topic_metadata']['type_description_hash']
            for t in meta['topics_with_message_count']} == reported


def _start_recorder(bag, flush_period=0.2, **env_extra):
    env = dict(os.environ, **env_extra)
    cmd = [sys.executable, '-m', 'tensegrity_mpc.nodes.recorder', '--ros-args',
           '-p', f'output:={bag}', '-p', f'flush_period:={flush_period}',
           '-p', 'snapshot_nodes:=[""]']
    return subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def _publish_for(context, proc, n, bag=None):
    pub = Publisher(context)
    ex = SingleThreadedExecutor(context=context)
    ex.add_node(pub.node)
    try:
        assert wait_for(lambda: (ex.spin_once(timeout_sec=0.05), pub.matched())[1],
                        timeout=20.0), 'recorder subprocess did not subscribe'
        for k in range(n):
            pub.publish(k)
            ex.spin_once(timeout_sec=0.0)
            # the graph's rate: keep-last publishers on a starved machine otherwise overwrite
            # samples the recorder has not taken yet, which no recorder could save
            time.sleep(0.007)
        # let the last messages arrive and a flush happen
        time.sleep(1.5)
    finally:
        ex.shutdown()
        pub.node.destroy_node()
    return pub.count


def test_sigterm_closes_the_bag_with_every_message(context, tmp_path):
    bag = tmp_path / 'bag'
    # asked for the control path's real-time priority, the recorder still stays below it
    proc = _start_recorder(bag, TENSEGRITY_RT_PRIORITY='10')
    try:
        sent = _publish_for(context, proc, 150)
        assert os.sched_getscheduler(proc.pid) == os.SCHED_OTHER
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, out
    assert (bag / 'metadata.yaml').exists()
    counts = bag_io.topic_counts(bag)
    assert counts[f'{NS}/mpc_controller/step_info'] == sent
    assert counts[f'{NS}/tension_setpoint'] == sent


def test_sigkill_leaves_a_bag_readable_up_to_the_last_flush(context, tmp_path):
    bag = tmp_path / 'bag'
    proc = _start_recorder(bag, flush_period=0.1)
    try:
        sent = _publish_for(context, proc, 150)
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert not (bag / 'metadata.yaml').exists()
    assert bag_io.is_unfinished(bag)
    counts = bag_io.topic_counts(bag)
    # everything published had been flushed (0.8 s idle > flush period) before the kill
    assert counts[f'{NS}/mpc_controller/step_info'] == sent
    stamps = [m.log_ns for m in bag_io.iter_messages(bag)]
    assert np.all(np.diff(stamps) >= 0)
    fixed = bag_io.recover(bag)
    assert (Path(fixed) / 'metadata.yaml').exists()
    assert bag_io.topic_counts(fixed) == counts
    # the documented command keeps all of it: every channel with its QoS and type hash
    # (rosbag2's channel metadata), every message byte for byte, valid CRCs
    out = tmp_path / 'out'
    res = subprocess.run([sys.executable, '-m', 'tensegrity_mpc.analysis.bag_io', 'recover',
                          str(bag), str(out)], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert f'recovered {sum(counts.values())} messages into {out}' in res.stdout
    assert list(bag_io.iter_messages(out)) == list(bag_io.iter_messages(bag))
    killed = _channel_metadata(bag / 'bag.mcap')
    assert set(killed) == {s.name for s in bag_io.TOPICS}
    assert _channel_metadata(out / 'out.mcap') == killed
    for spec in bag_io.TOPICS:
        expected = installed_type_hash(spec.msgtype)
        assert expected is not None, spec.msgtype      # rclpy is here: so are the messages
        assert killed[spec.name]['topic_type_hash'] == expected
    _, chunks = mcap_records(out / 'out.mcap')
    assert chunks and all(c.uncompressed_crc for c, _ in chunks)


def test_a_recorded_experiment_waits_until_the_recorder_receives_what_it_receives(context,
                                                                                 tmp_path):
    """A recorded run starts only once the recorder has had what the experiment node has had.

    The recorder's diagnostics say so: a subscription visible in the graph is not yet matched
    to every publisher (a recorder once lost a run's first 1.2 s that way).
    """
    from diagnostic_msgs.msg import DiagnosticArray

    from tensegrity_mpc.nodes.experiment import ExperimentNode
    rec = Recorder(context=context, parameter_overrides=[
        Parameter('output', value=str(tmp_path / 'bag')),
        Parameter('snapshot_nodes', value=[''])])
    exp = ExperimentNode(context=context, namespace=NS, parameter_overrides=[
        Parameter('experiment', value='track_1s'),
        Parameter('output', value=str(tmp_path / 'run.npz')),
        Parameter('wait_for_nodes', value='recorder')])
    reports = []
    rec._diag_pub.publish = reports.append         # the recorder's reports, handed over below
    pub = Publisher(context)
    ex = SingleThreadedExecutor(context=context)
    for n in (rec, exp, pub.node):
        ex.add_node(n)
    spinner = SpinThread(ex)
    try:
        assert wait_for(lambda: exp.get_subscriptions_info_by_topic(f'{NS}/joint_states')
                        and pub.matched())
        # the recorder's subscriptions are in the graph, but it has received nothing yet
        rec._publish_diagnostics()
        before = reports[-1]
        assert exp._missing_nodes() == ['recorder']        # no report from it yet
        for k in range(5):
            pub.publish(k)
        assert wait_for(lambda: {f'{NS}/joint_states', f'{NS}/mpc_controller/step_info'}
                        <= exp._seen_topics
                        and rec.received[f'{NS}/joint_states'] == 5
                        and rec.received[f'{NS}/mpc_controller/step_info'] == 5)
        exp._on_diag(before)
        assert exp._missing_nodes() == ['recorder']        # it said: nothing received
        rec._publish_diagnostics()
        exp._on_diag(reports[-1])
        assert exp._missing_nodes() == []
        # a node that reports no receive counts is never taken as ready
        other = DiagnosticArray(status=[reports[-1].status[0]])
        other.status[0].name = f'{NS}/recorder: bag'
        other.status[0].values = [v for v in other.status[0].values
                                  if not v.key.startswith('received ')]
        exp._diag.clear()
        exp._on_diag(other)
        assert exp._missing_nodes() == ['recorder']
    finally:
        spinner.stop()
        for n in (rec, exp, pub.node):
            n.destroy_node()
