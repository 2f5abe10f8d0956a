# SPDX-License-Identifier: Apache-2.0
"""Message <-> numpy conversions, QoS choices and parameter helpers of ros_io (no DDS)."""

import math
import os
import signal
import time

import numpy as np
import pytest
from rcl_interfaces.msg import ParameterType
import rclpy
from rclpy.context import Context
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from tensegrity_mpc.ros import diagnostics as diag
from tensegrity_mpc.ros import messages as msgs
from tensegrity_mpc.ros import (
    params,
    qos,
)
from tensegrity_mpc.ros import process as proc
from tensegrity_mpc.ros.names import JOINT_NAMES
from tensegrity_mpc.ros.params import ParamSpec


def test_joint_state_round_trip_keeps_every_field():
    msg = msgs.joint_state_msg(12.345, 1.2, [0.001, -0.002], 0.3, [0.01, 0.02], [6.0, 7.0], 0.05)
    s = msgs.joint_state_to_sample(msg)
    assert list(msg.name) == list(JOINT_NAMES)
    assert s.t == pytest.approx(12.345, abs=1e-9)
    assert s.theta == 1.2 and s.theta_dot == 0.3 and s.ext_torque == 0.05
    np.testing.assert_allclose(s.rho, [0.001, -0.002])
    np.testing.assert_allclose(s.rho_dot, [0.01, 0.02])
    np.testing.assert_allclose(s.tau, [6.0, 7.0])
    np.testing.assert_allclose(msgs.sample_state(s), [0.001, -0.002, 1.2, 0.01, 0.02, 0.3])


def test_joint_state_accepts_names_in_any_order():
    msg = JointState()
    msg.name = ['cable_2', 'theta', 'cable_1']
    msg.position = [0.2, 1.0, 0.1]
    msg.velocity = [2.0, 10.0, 1.0]
    msg.effort = [7.0, 0.0, 6.0]
    s = msgs.joint_state_to_sample(msg)
    assert s.theta == 1.0 and s.theta_dot == 10.0
    np.testing.assert_allclose(s.rho, [0.1, 0.2])
    np.testing.assert_allclose(s.tau, [6.0, 7.0])


def test_state_to_joint_state_uses_the_state_layout():
    x = np.array([0.001, 0.002, 1.5, 0.01, 0.02, 0.7])
    s = msgs.joint_state_to_sample(msgs.state_to_joint_state(1.0, x, [5.0, 6.0], 0.1))
    np.testing.assert_allclose(msgs.sample_state(s), x)


def _bad(**changes):
    msg = msgs.joint_state_msg(1.0, 1.2, [0.0, 0.0], 0.0, [0.0, 0.0], [6.0, 6.0])
    for k, v in changes.items():
        setattr(msg, k, v)
    return msg


@pytest.mark.parametrize('msg, match', [
    (_bad(position=[math.nan, 0.0, 0.0]), 'position is not finite'),
    (_bad(velocity=[0.0, math.inf, 0.0]), 'velocity is not finite'),
    (_bad(effort=[0.0, 1.0]), 'effort has 2 values'),
    (_bad(name=['theta', 'cable_1', 'cable_3']), 'joint names'),
    (_bad(name=['theta', 'cable_1']), 'joint names'),
])
def test_malformed_joint_states_are_refused_with_a_reason(msg, match):
    with pytest.raises(msgs.MessageError, match=match):
        msgs.joint_state_to_sample(msg)


def test_arrays_round_trip_and_refuse_wrong_length_and_nan():
    np.testing.assert_allclose(msgs.array_from_msg(msgs.array_msg([1.0, 2.0]), 2), [1.0, 2.0])
    with pytest.raises(msgs.MessageError, match='must have 2 values, got 3'):
        msgs.array_from_msg(msgs.array_msg([1.0, 2.0, 3.0]), 2, 'set-point')
    m = Float64MultiArray()
    m.data = [1.0, math.nan]
    with pytest.raises(msgs.MessageError, match='not finite'):
        msgs.array_from_msg(m, 2)


def test_trajectory_round_trip():
    times = np.array([0.0, 0.5, 1.0])
    pos = np.array([[1.5, 0.0], [1.4, 0.001], [1.3, 0.002]])
    vel = np.array([[0.0, 0.0], [-0.2, 0.002], [0.0, 0.0]])
    msg = msgs.trajectory_msg(times, ['theta', 'cable_1'], pos, vel, start=3.25)
    tr = msgs.trajectory_from_msg(msg)
    assert tr.names == ('theta', 'cable_1') and tr.start == pytest.approx(3.25)
    np.testing.assert_allclose(tr.times, times)
    np.testing.assert_allclose(tr.positions, pos)
    np.testing.assert_allclose(tr.velocities, vel)
    tr = msgs.trajectory_from_msg(msgs.trajectory_msg(times, ['theta'], pos[:, :1]))
    assert tr.velocities is None and tr.start == 0.0


@pytest.mark.parametrize('names, times, pos, match', [
    (['theta', 'elbow'], [0.0, 1.0], [[1.0, 0.0], [1.0, 0.0]], 'unknown joint name'),
    (['theta'], [0.0, 1.0, 0.5], [[1.0], [1.0], [1.0]], 'strictly increasing'),
    (['theta'], [0.0, 0.0], [[1.0], [1.0]], 'strictly increasing'),
    (['theta'], [], np.zeros((0, 1)), 'no points'),
    (['theta'], [0.0], [[math.nan]], 'not finite'),
    ([], [0.0], np.zeros((1, 0)), 'no joint names'),
])
def test_bad_trajectories_are_refused_with_a_reason(names, times, pos, match):
    msg = msgs.trajectory_msg(times, names, np.asarray(pos, dtype=float))
    with pytest.raises(msgs.MessageError, match=match):
        msgs.trajectory_from_msg(msg)


def test_qos_profiles_are_the_documented_ones():
    assert qos.SENSOR_QOS.reliability == ReliabilityPolicy.BEST_EFFORT
    assert qos.SENSOR_QOS.depth == 1
    assert qos.COMMAND_QOS.reliability == ReliabilityPolicy.RELIABLE
    assert qos.COMMAND_QOS.depth == 1
    assert qos.LATCHED_QOS.durability == DurabilityPolicy.TRANSIENT_LOCAL
    # Loggers must be able to connect to the best-effort sensor publishers.
    assert qos.SENSOR_LOG_QOS.reliability == ReliabilityPolicy.BEST_EFFORT


@pytest.mark.parametrize('value, kw, ok', [
    ([1.0] * 6, {}, True),
    ([1.0] * 5, {}, False),
    ([1.0, -1.0, 1, 1, 1, 1], {'nonnegative': True}, False),
    ([1.0, 0.0, 1, 1, 1, 1], {'nonnegative': True}, True),
    ([1.0, math.nan, 1, 1, 1, 1], {}, False),
    ([0.0, 1.0], {'positive': True}, False),
    ('abc', {}, False),
])
def test_check_vector(value, kw, ok):
    n = 2 if len(value) == 2 else 6
    reason = params.check_vector('q', value, n, **kw)
    assert (reason is None) == ok
    if not ok:
        assert 'q' in reason


def test_stamps():
    st = msgs.sec_to_stamp(1.5)
    assert (st.sec, st.nanosec) == (1, 500_000_000)
    assert msgs.stamp_to_sec(st) == 1.5
    assert msgs.stamp_to_ns(msgs.ns_to_stamp(123_456_789_012)) == 123_456_789_012
    with pytest.raises(ValueError, match='finite'):
        msgs.sec_to_stamp(math.nan)


@pytest.fixture
def node():
    ctx = Context()
    rclpy.init(context=ctx, args=['--ros-args', '-p', 'gain:=3', '-p', 'vec:=[1, 2]'])
    n = Node('ros_io_test', context=ctx)
    yield n
    n.destroy_node()
    rclpy.shutdown(context=ctx)


def test_declare_from_defaults_builds_descriptors_and_accepts_int_overrides(node):
    schema = {
        'gain': ParamSpec('a gain (1/s)', lo=0.0, hi=10.0),
        'mode': ParamSpec('mode', choices=('a', 'b')),
        'vec': ParamSpec('vector', length=2),
    }
    values = params.declare_from_defaults(
        node, {'gain': 1.0, 'mode': 'a', 'vec': [0.5, 0.5], 'nested': {'x': 2}}, schema)
    assert values == {'gain': 3.0, 'mode': 'a', 'vec': [1.0, 2.0], 'nested': {'x': 2}}
    assert node.get_parameter('gain').type_ == Parameter.Type.DOUBLE
    d = node.describe_parameter('gain')
    assert d.floating_point_range[0].to_value == 10.0 and not d.read_only
    assert node.describe_parameter('nested.x').read_only
    assert node.describe_parameter('vec').type == ParameterType.PARAMETER_DOUBLE_ARRAY
    res = node.set_parameters([Parameter('gain', value=11.0)])[0]
    assert not res.successful and 'gain' in res.reason


def test_schema_entry_without_default_is_a_programming_error(node):
    with pytest.raises(KeyError, match='missing'):
        params.declare_from_defaults(node, {'a': 1.0}, {'missing': ParamSpec('x')})


def test_diagnostic_status_formats_values():
    st = diag.diagnostic_status('n: x', 'sim', diag.WARN, 'msg', {'a': 1.23456789, 'b': [1.0, 2.0],
                                                            'c': 3})
    assert diag.status_level(st) == diag.WARN
    assert {kv.key: kv.value for kv in st.values} == {'a': '1.23457', 'b': '[1, 2]', 'c': '3'}


def test_timing_stats_count_deadline_misses():
    ts = diag.TimingStats(0.007)
    for dt in (0.001, 0.008, 0.002):
        ts.add(dt)
    assert ts.misses == 1 and ts.max == 0.008 and ts.last == 0.002
    assert ts.mean == pytest.approx(0.011 / 3)


def test_latency_window_keeps_the_last_samples_and_their_order_statistics():
    rng = np.random.default_rng(1)
    w = diag.LatencyWindow(maxlen=500)
    assert w.summary('x') == {'x_n': 0}
    lat = rng.gamma(2.0, 1e-3, 1700)
    lat[100] = 0.2                       # past the histogram's top, then evicted
    lat[-3] = -1e-4                      # clock offsets can make one negative
    for v in lat:
        w.append(float(v))
    last = lat[-500:]
    s = w.summary()
    assert len(w) == s['latency_n'] == 500
    assert s['latency_max_ms'] == pytest.approx(last.max() * 1e3)
    for key, q in (('latency_median_ms', 50), ('latency_p99_ms', 99)):
        exact = np.percentile(last, q, method='lower') * 1e3
        assert abs(s[key] - exact) <= 0.5e-3 + 1e-12, key      # half a 1 us bin
    assert diag.latency_summary(w) == s
    assert sorted(w.values()) == sorted(last)


def test_latency_window_reports_the_maximum_for_quantiles_past_its_top():
    w = diag.LatencyWindow(maxlen=10, top=0.01)
    for _ in range(10):
        w.append(0.5)
    s = w.summary()
    assert s['latency_median_ms'] == s['latency_p99_ms'] == s['latency_max_ms'] == 500.0


def test_latency_summary_of_a_plain_sequence_is_numpy_percentiles():
    lat = [0.001, 0.002, 0.004, 0.003]
    s = diag.latency_summary(iter(lat))
    assert s['latency_n'] == 4 and s['latency_max_ms'] == pytest.approx(4.0)
    assert s['latency_median_ms'] == pytest.approx(2.5)
    assert s['latency_p99_ms'] == pytest.approx(np.percentile(lat, 99) * 1e3)


@pytest.mark.parametrize('spec, nodes, allowed, want', [
    ('', ['mpc_controller'], {0, 1}, None),
    ('off', ['plant_sim'], {0, 1}, None),
    ('split', ['mpc_controller'], {0, 1}, {1}),
    ('split', ['plant_sim'], {0, 1}, {0}),
    ('split', ['tension_loop'], {0, 1, 2, 3}, {0, 1, 2}),
    ('split', [], {0, 1}, {0}),                                   # unnamed: not the MPC
    ('split', ['plant_sim', 'mpc_controller'], {0, 1}, None),     # composed: unpinned
    ('split', ['mpc_controller'], {3}, None),                     # one CPU: nothing to split
    ('1', ['plant_sim'], {0, 1}, {1}),
    ('0-3', ['plant_sim'], {0, 1}, {0, 1}),                       # only the allowed ones
    ('0,2', ['plant_sim'], {0, 1, 2}, {0, 2}),
    ('mpc_controller=1; plant_sim=0;tension_loop=0', ['tension_loop'], {0, 1}, {0}),
    ('mpc_controller=1;plant_sim=0', ['plant_sim', 'mpc_controller'], {0, 1}, {0, 1}),
    ('mpc_controller=1', ['recorder'], {0, 1}, None),             # not named: unpinned
])
def test_affinity_spec(spec, nodes, allowed, want):
    assert proc.affinity_for(spec, nodes, allowed) == want


@pytest.mark.parametrize('spec, match', [
    ('x', 'not a CPU list'), ('1-0', 'backwards'), ('0,', 'not a CPU list'),
    ('5', 'leaves no CPU'), ('mpc_controller', 'not a CPU list'),
    ('=1', 'not node=CPUS'), ('mpc_controller=a', 'not a CPU list'),
])
def test_bad_affinity_specs_are_refused(spec, match):
    with pytest.raises(ValueError, match=match):
        proc.affinity_for(spec, ['mpc_controller'], {0, 1})


def test_pin_cpus_applies_the_spec_and_leaves_a_bad_one_alone(capfd):
    import os
    before = os.sched_getaffinity(0)
    try:
        one = min(before)
        assert proc.pin_cpus(['plant_sim'], {'TENSEGRITY_CPUS': str(one)}) == f'CPUs {one}'
        assert os.sched_getaffinity(0) == {one}
        os.sched_setaffinity(0, before)
        assert proc.pin_cpus(['plant_sim'], {'TENSEGRITY_CPUS': 'nonsense'}) == ''
        assert 'CPU affinity unchanged' in capfd.readouterr().err
        assert os.sched_getaffinity(0) == before
        assert proc.pin_cpus(['plant_sim'], {}) == ''
    finally:
        os.sched_setaffinity(0, before)


def test_joint_state_fast_path_agrees_with_the_checked_one():
    msg = msgs.joint_state_msg(3.5, 1.1, [0.01, -0.02], -0.4, [0.1, 0.2], [5.0, 9.0], 0.25)
    fast = msgs.joint_state_to_sample(msg)
    msg.name = ['cable_1', 'theta', 'cable_2']          # other order: the checked path
    msg.position = [0.01, 1.1, -0.02]
    msg.velocity = [0.1, -0.4, 0.2]
    msg.effort = [5.0, 0.25, 9.0]
    slow = msgs.joint_state_to_sample(msg)
    for a, b in zip(fast, slow, strict=True):
        np.testing.assert_array_equal(a, b)
    # values whose sum overflows are still finite, and accepted
    big = msgs.joint_state_msg(1.0, 1e308, [1e308, 0.0], 0.0, [0.0, 0.0], [6.0, 7.0])
    assert msgs.joint_state_to_sample(big).theta == 1e308
    with pytest.raises(msgs.MessageError, match='effort is not finite'):
        msgs.joint_state_to_sample(msgs.joint_state_msg(1.0, 1.0, [0, 0], 0, [0, 0],
                                                        [6.0, np.inf]))


def test_array_msg_reuse_and_two_value_fast_path():
    a = msgs.ArrayMsg(2, 'tension')
    msg = a.fill(np.array([6.5, 7.5]))
    assert list(msg.data) == [6.5, 7.5] and msg.layout.dim[0].label == 'tension'
    assert a.fill([1.0, 2.0]) is msg and list(msg.data) == [1.0, 2.0]
    with pytest.raises(ValueError, match='2 values expected'):
        a.fill([1.0])
    np.testing.assert_array_equal(msgs.array_from_msg(msg, 2), [1.0, 2.0])
    msg.data = [1e308, 1e308]
    np.testing.assert_array_equal(msgs.array_from_msg(msg, 2), [1e308, 1e308])
    msg.data = [1.0, math.nan]
    with pytest.raises(msgs.MessageError, match='not finite'):
        msgs.array_from_msg(msg, 2)


class _RaisingExecutor:
    """Stands in for the EventsExecutor: spin_once raises, optionally during a shutdown."""

    def __init__(self, shut_down_after: float | None) -> None:
        self.shut_down_after = shut_down_after
        self.calls = 0

    def add_node(self, node) -> None:
        pass

    def spin_once(self, timeout_sec=None) -> None:
        self.calls += 1
        if self.shut_down_after is not None:
            import threading
            threading.Timer(self.shut_down_after, rclpy.try_shutdown).start()
        raise RuntimeError('Unable to convert call argument to Python object')

    def shutdown(self) -> None:
        pass


@pytest.mark.parametrize('shut_down_after', [0.0, 0.05])
def test_run_nodes_treats_an_executor_error_during_a_stop_as_a_clean_exit(monkeypatch,
                                                                          shut_down_after):
    # The context is shut down (by the signal handler) a moment after spin_once raised.
    ex = _RaisingExecutor(shut_down_after)
    monkeypatch.setattr(proc, 'make_executor', lambda kind: ex)
    monkeypatch.setattr(proc, 'freeze_startup_objects', lambda: None)
    assert proc.run_nodes([lambda: Node('stop_probe')], []) == 0
    assert ex.calls == 1


def test_run_nodes_raises_an_executor_error_while_running(monkeypatch):
    ex = _RaisingExecutor(None)
    monkeypatch.setattr(proc, 'make_executor', lambda kind: ex)
    monkeypatch.setattr(proc, 'freeze_startup_objects', lambda: None)
    follows = proc.shutdown_follows
    monkeypatch.setattr(proc, 'shutdown_follows', lambda: follows(wait=0.05))
    with pytest.raises(RuntimeError, match='convert'):
        proc.run_nodes([lambda: Node('run_probe')], [])
    assert not rclpy.ok()     # torn down all the same


def test_run_nodes_keeps_a_hidden_graph_anchor_until_after_its_nodes(monkeypatch):
    # The anchor keeps the DDS participant GRAPH_SETTLE s past the real nodes, so that a
    # ros2 daemon hears their end before the participant's removal (doc/ros.md, Stopping).
    from rclpy.task import Future
    seen: dict = {}
    order: list = []

    class Probe(Node):
        def __init__(self):
            super().__init__('probe')
            self.done = Future()
            self.create_timer(0.01, self._tick)

        def _tick(self):
            seen['names'] = {n for n, _ in self.get_node_names_and_namespaces()}
            self.done.set_result(None)

        def destroy_node(self):
            order.append(('probe', time.monotonic()))
            super().destroy_node()

    made = proc.graph_anchor

    def spied():
        anchor = made()
        destroy = anchor.destroy_node
        anchor.destroy_node = lambda: (order.append(('anchor', time.monotonic())), destroy())
        return anchor

    monkeypatch.setattr(proc, 'graph_anchor', spied)
    monkeypatch.setattr(proc, 'freeze_startup_objects', lambda: None)
    assert proc.run_nodes([Probe], ['prog', '--ros-args', '-r', '__node:=renamed']) == 0
    assert 'renamed' in seen['names'] and 'probe' not in seen['names']
    # the command line's __node remap did not rename the anchor; hidden by its name
    assert [n for n in seen['names'] if n.startswith('_graph_anchor_')] == [
        f'_graph_anchor_{os.getpid()}']
    assert [who for who, _ in order] == ['probe', 'anchor']
    assert order[1][1] - order[0][1] >= 0.9 * proc.GRAPH_SETTLE


def test_the_stamp_gate_refuses_old_stamps_and_jumps_ahead_of_the_stream():
    g = msgs.StampGate(tolerance=0.5, resync=5)
    assert g.check(1e9, steady=100.0) is None              # the first stamp anchors
    assert g.check(1e9 + 0.007, steady=100.001) is None
    why = g.check(1e9 + 0.007, steady=100.002)
    assert why is not None and 'not newer' in why
    why = g.check(2**31 - 1.0, steady=100.003)             # 2038: ahead of the stream
    assert why is not None and 'after the last one' in why
    assert g.check(1e9 + 0.014, steady=100.008) is None    # honest samples go on
    # a stall of the receiver: 2 s of steady time allow a 2 s step of the stamps
    assert g.check(1e9 + 2.014, steady=102.008) is None
    assert g.check(1e9 + 2.014 + 0.49, steady=102.009) is None   # within the tolerance
    assert g.resyncs == 0


def test_the_stamp_gate_follows_a_stream_whose_time_base_moved():
    # The first stamp taken was the outlier (or the sender restarted on another time base,
    # or its clock stepped back): consistent refused samples re-anchor the gate.
    g = msgs.StampGate(tolerance=0.5, resync=5)
    assert g.check(2**31 - 1.0, steady=0.0) is None        # anchored on a 2038 stamp
    taken = [g.check(1e9 + 0.007 * k, steady=0.007 * k) for k in range(1, 8)]
    assert all(why and 'not newer' in why for why in taken[:4])    # refused at first
    assert taken[4:] == [None, None, None] and g.resyncs == 1
    assert g.last_t == pytest.approx(1e9 + 0.049)
    # the same old stamp repeated is no stream of its own: never re-anchored on
    g = msgs.StampGate(tolerance=0.5, resync=5)
    g.check(1e9, steady=0.0)
    assert all(g.check(1e9 - 1.0, steady=0.007 * k) for k in range(1, 20))
    assert g.resyncs == 0


class _SignalsItself(Node):
    """Sends its own process a signal once spinning; records what destroy_node could do."""

    def __init__(self, sig) -> None:
        super().__init__('signal_probe')
        self.context_ok_at_destroy = None
        self._timer = self.create_timer(0.1, lambda: (self._timer.cancel(),
                                                      os.kill(os.getpid(), sig)))
        self._pub = self.create_publisher(Float64MultiArray, '~/probe', 1)

    def destroy_node(self) -> None:
        self.context_ok_at_destroy = self.context.ok()
        self._pub.publish(Float64MultiArray(data=[0.0]))    # raised once the context was gone
        super().destroy_node()


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_a_signal_ends_the_spin_and_the_nodes_are_destroyed_before_the_context(sig):
    # rclpy's own handlers shut the context down first: a callback publishing at that moment
    # logged a FATAL, and destroy_node could no longer publish (the experiment's release).
    before = signal.getsignal(sig)
    made = []
    try:
        assert proc.run_nodes([lambda: made.append(_SignalsItself(sig)) or made[-1]], []) == 0
        assert made[0].context_ok_at_destroy is True
        assert not rclpy.ok()
        if sig == signal.SIGTERM:
            assert signal.getsignal(sig) is before        # the caller's handler is back
        else:
            # stopped by Ctrl-C: launch's forwarded SIGINT may still come before the exit
            assert signal.getsignal(sig) is signal.SIG_IGN
    finally:
        signal.signal(sig, before)


def test_sigint_is_idempotent():
    # A terminal's Ctrl-C under ros2 launch arrives twice (the group, then launch's own):
    # the second must neither raise KeyboardInterrupt nor restore a handler that would.
    before = signal.getsignal(signal.SIGINT)
    stop = proc.stop_on_signals()
    try:
        assert signal.getsignal(signal.SIGINT) is not before and not stop.is_set()
        for _ in range(3):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.01)
        assert stop.wait(1.0)
        assert signal.getsignal(signal.SIGINT) is not before
        assert stop.signals == [signal.SIGINT] * 3
    finally:
        stop.restore()
        signal.signal(signal.SIGINT, before)
    assert signal.getsignal(signal.SIGINT) is before


# --- thinning long references ---------------------------------------------------------------

def _quintic(t, t_end, a, b):
    s = np.clip(t / t_end, 0.0, 1.0)
    return a + (b - a) * (10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5)


def test_a_slow_reference_is_thinned_to_what_linear_interpolation_reproduces():
    """track_30s's shape: 90 -> 45 deg in 30 s and a 3 s hold, sampled every 10 ms."""
    from rclpy.serialization import deserialize_message, serialize_message
    from trajectory_msgs.msg import JointTrajectory

    from tensegrity_mpc.control.reference import ReferenceTrajectory
    t = np.arange(3301) * 0.01
    th = _quintic(t, 30.0, math.radians(90), math.radians(45))
    vel = np.gradient(th, t)
    idx = msgs.thin_trajectory(t, ['theta'], th[:, None], vel[:, None])
    assert len(idx) < len(t) / 4
    assert idx[0] == 0 and idx[-1] == len(t) - 1
    # what the controller gets, through the wire, sampled where the experiment defined it
    msg = msgs.trajectory_msg(t[idx], ['theta'], th[idx, None], vel[idx, None])
    tr = msgs.trajectory_from_msg(deserialize_message(serialize_message(msg), JointTrajectory))
    ref = ReferenceTrajectory(tr.times, tr.names, tr.positions, tr.velocities)
    got = ref.sample(t)[:, 0]
    assert np.max(np.abs(got - th)) <= msgs.THIN_TOLERANCE['theta']
    # the bound is the interpolation error h^2 / 8 max|theta''| of the longest span it kept
    h = np.max(np.diff(t[idx]))
    acc = np.max(np.abs(np.gradient(vel, t)))
    assert np.max(np.abs(got - th)) <= h ** 2 / 8 * acc * 1.05 + 1e-12


def _reproduced(t, names, pos, vel=None):
    """Return (kept indices, the largest error of what the controller interpolates)."""
    from tensegrity_mpc.control.reference import ReferenceTrajectory
    idx = msgs.thin_trajectory(t, names, pos, vel)
    ref = ReferenceTrajectory(t[idx], names, pos[idx], None if vel is None else vel[idx])
    return idx, np.max(np.abs(ref.sample(t) - pos), axis=0)


def test_a_fast_reference_keeps_what_interpolation_needs_and_a_step_its_corners():
    t = np.arange(401) * 0.0025
    th = _quintic(t, 1.0, math.radians(90), math.radians(45))
    idx, err = _reproduced(t, ['theta'], th[:, None])
    assert len(idx) > len(t) / 4 and err[0] <= msgs.THIN_TOLERANCE['theta']
    rho = np.where(t < 0.5, 0.0, 1e-3)          # a 1 mm step in a cable
    pos = np.column_stack([np.full_like(t, 1.0), rho, rho])
    names = ['theta', 'cable_1', 'cable_2']
    idx, err = _reproduced(t, names, pos)
    assert np.all(err == 0.0)                   # both sides of the step are kept
    assert {199, 200} <= set(idx.tolist()) and len(idx) < 12
    # and nothing is ever more than max_step apart
    flat = np.zeros((len(t), 1))
    idx = msgs.thin_trajectory(t, ['theta'], flat, max_step=0.05)
    assert np.max(np.diff(t[idx])) <= 0.05 + 1e-12 and len(idx) < len(t)


def test_stiffness_70deg_cable_segment_is_thinned_within_the_tolerances():
    # a 2 s hold, then a 10 s ramp of the cables: the corner at 2 s defeated a uniform
    # stride, and all 1201 points (106 kB) held the controller's thread for ~25 ms
    from tensegrity_mpc.config import load_params, mechanism_from_params
    from tensegrity_mpc.experiments.definitions import get_experiment
    p, lim, _ = mechanism_from_params(load_params('mpc_controller'))
    seg = get_experiment('stiffness_70deg', p, lim).segments[1]
    t, pos = np.asarray(seg.times), np.asarray(seg.positions)
    vel = np.asarray(seg.velocities)
    assert len(t) == 1201 and list(seg.joint_names) == ['theta', 'cable_1', 'cable_2']
    idx, err = _reproduced(t, list(seg.joint_names), pos, vel)
    assert len(idx) < 0.1 * len(t)
    tol = np.array([msgs.THIN_TOLERANCE[n] for n in seg.joint_names])
    assert np.all(err <= tol)
    assert np.max(np.diff(t[idx])) <= 0.25 + 1e-9
