# SPDX-License-Identifier: Apache-2.0
"""Fault suite, messages: malformed inputs are dropped (counted, throttled warning) or clamped.

In-process (own rclpy Context, callbacks called directly). The controller keeps its last
valid input. Extends test_nodes_inprocess.py (one NaN sample, one unknown joint, plant
commands) and test_ros_io.py (the conversions themselves).
"""

import math

from graph_probe import WarningLog
import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from std_msgs.msg import Float64

from tensegrity_mpc.ros import diagnostics as diag
from tensegrity_mpc.ros import messages as msgs

TS = 0.007


@pytest.fixture
def ctx():
    c = Context()
    rclpy.init(context=c, args=['--ros-args', '-r', '__ns:=/faults_messages'])
    yield c
    rclpy.try_shutdown(context=c)


def _js(t, theta=math.pi / 2, tau=(6.0, 6.0)):
    return msgs.joint_state_msg(t, theta, [0.0, 0.0], 0.0, [0.0, 0.0], tau)


def _bad_joint_states():
    def mod(**fields):
        m = _js(1.007)
        for k, v in fields.items():
            setattr(m, k, v)
        return m

    def stamp(sec, nanosec):
        m = _js(1.007)
        m.header.stamp.sec, m.header.stamp.nanosec = sec, nanosec
        return m
    return [
        ('nan position', mod(position=[math.nan, 0.0, 0.0]), 'not finite'),
        ('inf velocity', mod(velocity=[0.0, math.inf, 0.0]), 'not finite'),
        ('-inf effort', mod(effort=[0.0, 6.0, -math.inf]), 'not finite'),
        ('short effort', mod(effort=[0.0, 6.0]), 'effort has 2 values'),
        ('long position', mod(position=[0.0] * 4), 'position has 4 values'),
        ('empty', mod(name=[], position=[], velocity=[], effort=[]), 'joint names'),
        ('unknown name', mod(name=['theta', 'cable_1', 'elbow']), 'joint names'),
        ('repeated name', mod(name=['theta', 'cable_1', 'cable_1']), 'joint names'),
        ('two names', mod(name=['theta', 'cable_1']), 'joint names'),
        ('older stamp', _js(0.993), 'not newer'),
        ('same stamp', _js(1.000), 'not newer'),
        # taken, it made every later sample 'not newer': the controller stale for good
        ('future stamp', stamp(2**31 - 1, 0), 'after the last one'),
        ('nanosec out of range', stamp(1, 2_000_000_000), 'nanosec'),
        ('negative stamp', stamp(-5, 0), 'negative'),
    ]


@pytest.mark.parametrize('label, msg, words', _bad_joint_states(),
                         ids=[c[0] for c in _bad_joint_states()])
def test_mpc_controller_drops_bad_joint_states_and_keeps_its_last_valid_sample(
        ctx, label, msg, words):
    from tensegrity_mpc.nodes.mpc_controller import MPCController
    node = MPCController(context=ctx)
    sent = []
    node._pub_cmd.publish = lambda m: sent.append(list(m.data))
    try:
        node._on_measurement(_js(1.000))
        assert len(sent) == 1
        z_before = None if node._est._z is None else node._est._z.copy()
        node._on_measurement(msg)
        assert len(sent) == 1, 'a malformed sample produced a set-point'
        assert node._drops.count == 1 and words in node._drops.last_reason
        assert node._stamps.last_t == pytest.approx(1.000)   # last valid sample kept
        np.testing.assert_array_equal(node._est._z, z_before)   # estimator untouched
        node._on_measurement(_js(1.014))
        assert len(sent) == 2 and np.all(np.isfinite(sent[-1]))
    finally:
        node.destroy_node()


def _bad_references():
    good = msgs.trajectory_msg([0.0, 1.0], ['theta'], np.array([[1.5], [1.6]]))

    def pts(times, names, pos):
        return msgs.trajectory_msg(times, names, np.asarray(pos, dtype=float))
    nonmono = pts([0.0, 1.0, 2.0], ['theta'], [[1.5], [1.6], [1.7]])
    nonmono.points[2].time_from_start.sec = 0
    repeated = pts([0.0, 1.0], ['theta'], [[1.5], [1.6]])
    repeated.points[1].time_from_start.sec = 0
    empty = pts([0.0], ['theta'], [[1.5]])
    empty.points = []
    nonames = pts([0.0], ['theta'], [[1.5]])
    nonames.joint_names = []
    short = pts([0.0, 1.0], ['theta', 'cable_1'], [[1.5, 0.0], [1.6, 0.0]])
    short.points[1].positions = [1.6]
    nanpos = pts([0.0, 1.0], ['theta'], [[1.5], [math.nan]])
    infvel = msgs.trajectory_msg([0.0, 1.0], ['theta'], np.array([[1.5], [1.6]]),
                               velocities=np.array([[0.0], [math.inf]]))
    partial_vel = msgs.trajectory_msg([0.0, 1.0], ['theta'], np.array([[1.5], [1.6]]),
                                    velocities=np.array([[0.0], [0.1]]))
    partial_vel.points[1].velocities = []
    negative_t = pts([0.0, 1.0], ['theta'], [[1.5], [1.6]])
    negative_t.points[0].time_from_start.sec = -5
    bad_ns = pts([0.0, 1.0], ['theta'], [[1.5], [1.6]])
    bad_ns.points[0].time_from_start.nanosec = 2_000_000_000
    bad_stamp = pts([0.0, 1.0], ['theta'], [[1.5], [1.6]])
    bad_stamp.header.stamp.nanosec = 1_000_000_000
    return good, [
        ('non-monotonic time', nonmono, 'strictly increasing'),
        ('repeated time', repeated, 'strictly increasing'),
        ('empty trajectory', empty, 'no points'),
        ('no joint names', nonames, 'no joint names'),
        ('unknown joint', pts([0.0], ['elbow'], [[0.1]]), 'unknown joint'),
        ('repeated joint', pts([0.0], ['theta', 'theta'], [[1.5, 1.5]]), 'repeats'),
        ('wrong-length point', short, 'positions for 2 joint names'),
        ('nan position', nanpos, 'not finite'),
        ('inf velocity', infvel, 'not finite'),
        ('one cable only', pts([0.0], ['cable_1'], [[0.0]]), 'do not define the state'),
        ('velocities on some points only', partial_vel, '0 velocities for 1 joint names'),
        ('negative time_from_start', negative_t, 'point 0 time_from_start is negative'),
        ('time_from_start nanosec >= 1e9', bad_ns, 'nanosec 2000000000'),
        ('header stamp nanosec >= 1e9', bad_stamp, 'header.stamp has nanosec'),
        # cables outside the feasible set: refused (an angle-only reference is clamped)
        ('cables at an infeasible angle', pts([0.0], ['cable_1', 'cable_2'], [[5.0, -5.0]]),
         'outside the feasible range'),
    ]


@pytest.mark.parametrize('label', [c[0] for c in _bad_references()[1]])
def test_mpc_controller_refuses_bad_references_and_keeps_the_previous_one(ctx, label):
    from tensegrity_mpc.nodes.mpc_controller import MPCController
    good, cases = _bad_references()
    _, msg, words = next(c for c in cases if c[0] == label)
    node = MPCController(context=ctx)
    sent = []
    node._pub_cmd.publish = lambda m: sent.append(list(m.data))
    try:
        node._on_reference(good)
        node._on_measurement(_js(1.000))
        ref = node._ref
        assert ref is not None and ref.joint_names == ('theta',)
        node._on_reference(msg)
        assert node._drops.count == 1 and words in node._drops.last_reason, \
            node._drops.last_reason
        node._on_measurement(_js(1.007))
        assert node._ref is ref, 'the refused reference replaced the valid one'
        assert len(sent) == 2 and all(4.0 <= v <= 10.0 for v in sent[-1])
    finally:
        node.destroy_node()


def test_reference_outside_the_feasible_angle_range_is_clamped_and_reported(ctx):
    """Clamped (not rejected): the preview holds the nearest angle the cables allow."""
    from tensegrity_mpc.nodes.mpc_controller import MPCController
    node = MPCController(context=ctx)
    sent = []
    diags = []
    node._pub_cmd.publish = lambda m: sent.append(list(m.data))
    node._pub_diag.publish = diags.append
    try:
        lo, hi = node._builder.theta_range
        node._on_reference(msgs.trajectory_msg([0.0, 0.5], ['theta'],
                                             np.array([[math.radians(170.0)],
                                                       [math.radians(175.0)]])))
        for k in range(5):
            node._on_measurement(_js(1.0 + k * TS))
        assert node._drops.count == 0                        # not a drop: clamped
        assert node._builder.clamped_total >= 5 * node._cfg.horizon_p
        preview = node._builder.build(node._ref, 0.1)
        assert np.all(preview.x_ref[:, 2] <= hi) and preview.clamped > 0
        assert all(4.0 <= v <= 10.0 for s in sent for v in s)
        node._publish_diagnostics()
        values = {kv.key: kv.value for kv in diags[-1].status[0].values}
        assert int(values['reference_clamped']) >= 5 * node._cfg.horizon_p
        print(f'feasible angle range [{math.degrees(lo):.1f}, {math.degrees(hi):.1f}] deg; '
              f'170 deg clamped to {math.degrees(preview.x_ref[0, 2]):.1f}')
    finally:
        node.destroy_node()


def test_a_flood_of_bad_messages_is_counted_with_a_throttled_warning(ctx):
    from tensegrity_mpc.nodes.mpc_controller import MPCController
    node = MPCController(context=ctx)
    log = WarningLog()
    node._drops._node = log
    diags = []
    node._pub_diag.publish = diags.append
    try:
        bad = _js(1.0)
        bad.position = [math.nan, 0.0, 0.0]
        for _ in range(500):
            node._on_measurement(bad)
        assert node._drops.count == 500
        assert 1 <= len(log.warnings) <= 2, log.warnings    # one per 2 s, not 500
        # the one warning names the reason and the count so far
        assert 'not finite' in log.warnings[0] and '1 dropped so far' in log.warnings[0]
        assert node._drops.last_reason.startswith('joint_states: position is not finite')
        node._publish_diagnostics()
        st = diags[-1].status[0]
        values = {kv.key: kv.value for kv in st.values}
        assert values['dropped_inputs'] == '500' and 'not finite' in values['last_drop']
        assert diag.status_level(st) != diag.OK
    finally:
        node.destroy_node()


@pytest.mark.parametrize('data, what', [
    ([math.nan, 6.0], 'dropped'), ([6.0, math.inf], 'dropped'), ([6.0], 'dropped'),
    ([6.0, 6.0, 6.0], 'dropped'), ([], 'dropped'),
    ([50.0, 6.0], 'clamped'), ([-3.0, 0.0], 'clamped'), ([1e300, -1e300], 'clamped'),
])
def test_tension_loop_drops_malformed_and_clamps_out_of_range_setpoints(ctx, data, what):
    from tensegrity_mpc.nodes.tension_loop import TensionLoop
    node = TensionLoop(context=ctx)
    sent = []
    node._pub.publish = lambda m: sent.append(list(m.data))
    log = WarningLog()
    node._drops._node = log
    try:
        node._on_measurement(_js(1.0))
        node._on_setpoint(msgs.array_msg([6.0, 6.0]))
        node._on_measurement(_js(1.007))
        node._on_setpoint(msgs.array_msg(data))
        if what == 'dropped':
            assert node._drops.count == 1 and list(node._setpoint) == [6.0, 6.0]
            assert len(sent) == 1
        else:
            assert node._drops.count == 0 and node._clamped == 1
            assert np.all((node._setpoint >= node._tau_lo) & (node._setpoint <= node._tau_hi))
            assert len(sent) == 2 and np.all(np.abs(sent[-1]) <= 30.0)
            assert log.warnings and 'clamped' in log.warnings[-1]
    finally:
        node.destroy_node()


def test_tension_loop_drops_bad_joint_states(ctx):
    from tensegrity_mpc.nodes.tension_loop import TensionLoop
    node = TensionLoop(context=ctx)
    node._pub.publish = lambda m: None
    try:
        cases = [c for c in _bad_joint_states() if c[2] != 'not newer']
        node._on_measurement(_js(0.993))       # the stream's first sample anchors its stamps
        for _label, msg, _ in cases:
            node._on_measurement(msg)
        assert node._drops.count == len(cases) == 12
        assert node._pending.t == pytest.approx(0.993)
    finally:
        node.destroy_node()


@pytest.mark.parametrize('data', [[math.inf, 0.0], [-math.inf, 0.0], [math.nan, math.nan],
                                  [], [1.0, 2.0, 3.0]])
def test_plant_sim_drops_bad_commands_and_holds_the_last_valid_one(ctx, data):
    from tensegrity_sim.plant_sim import PlantSim
    node = PlantSim(context=ctx)
    try:
        node._on_command(msgs.array_msg([0.5, -0.5]))
        node._on_command(msgs.array_msg(data))
        assert node._drops.count == 1
        assert list(node._cmd) == [0.5, -0.5]
        node._on_torque(Float64(data=math.nan))
        assert node._drops.count == 2 and node._ext_torque == 0.0
    finally:
        node.destroy_node()
