# SPDX-License-Identifier: Apache-2.0
"""Fault suite, inputs: stamps, start values, cable references, parameter sets, softened steps.

In-process (own rclpy Context, callbacks called directly, publishers replaced), like
test_faults_messages.py. Each test states a reaction of mpc_controller or tension_loop that
the review of issue 8 found missing.
"""

import math

from graph_probe import WarningLog
import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.exceptions import ParameterNotDeclaredException
from rclpy.parameter import Parameter

from tensegrity_mpc import model as M
from tensegrity_mpc.model import ConfigError
from tensegrity_mpc.ros import diagnostics as ros_diag
from tensegrity_mpc.ros import messages as ros_msgs
from tensegrity_mpc.ros.names import JOINT_NAMES

TS = 0.007


@pytest.fixture
def ctx():
    c = Context()
    rclpy.init(context=c, args=['--ros-args', '-r', '__ns:=/faults_inputs'])
    yield c
    rclpy.try_shutdown(context=c)


def _js(t, theta=math.pi / 2, tau=(6.0, 6.0), rho=(0.0, 0.0)):
    return ros_msgs.joint_state_msg(t, theta, list(rho), 0.0, [0.0, 0.0], list(tau))


def _future(t):
    m = _js(t)
    m.header.stamp.sec = 2**31 - 1
    return m


def _controller(ctx, **overrides):
    from tensegrity_mpc.nodes.mpc_controller import MPCController
    node = MPCController(context=ctx, parameter_overrides=[
        Parameter(k, value=v) for k, v in overrides.items()])
    out = {'cmd': [], 'info': [], 'diag': []}
    node._pub_cmd.publish = lambda m: out['cmd'].append(list(m.data))
    node._pub_info.publish = lambda m: out['info'].append(list(m.data))
    node._pub_diag.publish = out['diag'].append
    return node, out


def _diag_values(node, out):
    node._publish_diagnostics()
    st = out['diag'][-1].status[0]
    return st, {kv.key: kv.value for kv in st.values}


# --- 1. future stamps -----------------------------------------------------------------------

def test_a_future_stamped_sample_is_dropped_and_the_controller_keeps_stepping(ctx):
    node, out = _controller(ctx)
    try:
        node._on_measurement(_js(1.0))
        node._on_measurement(_js(1.0 + TS))
        node._on_measurement(_future(1.0 + 2 * TS))
        assert node._drops.count == 1
        assert 'after the last one' in node._drops.last_reason
        for k in range(3, 50):
            node._on_measurement(_js(1.0 + k * TS))
        assert node._drops.count == 1, node._drops.last_reason
        assert len(out['cmd']) == 49 and not node._stale
    finally:
        node.destroy_node()


def test_a_future_stamped_sample_is_dropped_and_the_tension_loop_keeps_stepping(ctx):
    from tensegrity_mpc.nodes.tension_loop import TensionLoop
    node = TensionLoop(context=ctx)
    sent = []
    node._pub.publish = lambda m: sent.append(list(m.data))
    try:
        node._on_measurement(_js(1.0))
        node._on_setpoint(ros_msgs.array_msg([6.0, 6.0]))
        node._on_measurement(_future(1.0 + TS))
        node._on_setpoint(ros_msgs.array_msg([6.0, 6.0]))
        assert node._drops.count == 1 and 'after the last one' in node._drops.last_reason
        for k in range(2, 30):
            node._on_measurement(_js(1.0 + k * TS))
            node._on_setpoint(ros_msgs.array_msg([6.0, 6.0]))
        assert node._drops.count == 1 and len(sent) == 29 and node._steps == 29
    finally:
        node.destroy_node()


@pytest.mark.parametrize('offset', [5.0, -3600.0])
def test_a_stream_on_another_time_base_than_the_nodes_clock_is_taken(ctx, offset):
    # The rig PC's clock ahead of or behind the controller PC's, or use_sim_time: stamps are
    # judged against their own stream, never against this node's clock.
    node, out = _controller(ctx)
    try:
        now = node.get_clock().now().nanoseconds * 1e-9
        for k in range(10):
            node._on_measurement(_js(now + offset + k * TS))
        assert node._drops.count == 0 and len(out['cmd']) == 10
    finally:
        node.destroy_node()


def test_a_stream_whose_time_base_steps_back_is_followed_again(ctx):
    # plant_sim restarted after an NTP step back (or a first sample that was the outlier):
    # a few consistent samples and the controller follows the new time base, counted.
    node, out = _controller(ctx)
    try:
        for k in range(5):
            node._on_measurement(_js(100.0 + k * TS))
        for k in range(10):
            node._on_measurement(_js(50.0 + k * TS))
        assert node._drops.count == 4 and 'not newer' in node._drops.last_reason
        assert len(out['cmd']) == 5 + 6
        _, values = _diag_values(node, out)
        assert values['stamp_resyncs'] == '1'
    finally:
        node.destroy_node()


# --- 2. start values of the reference builder --------------------------------------------

@pytest.mark.parametrize('name, value', [
    ('reference.margin_fraction', math.nan), ('reference.margin_fraction', -0.1),
    ('reference.margin_fraction', 0.6), ('reference.max_margin', -1.0),
    ('reference.max_margin', math.inf), ('reference.pretension', math.nan),
    ('reference.pretension', 0.0),
])
def test_a_bad_reference_start_value_refuses_to_start_naming_the_parameter(ctx, name, value):
    from tensegrity_mpc.nodes.mpc_controller import MPCController
    with pytest.raises(ConfigError, match=name.replace('.', r'\.')):
        MPCController(context=ctx, parameter_overrides=[Parameter(name, value=value)])


# --- 3. cable references ------------------------------------------------------------------

def _cables(p, theta_deg, tau):
    return M.rho_for_tensions(p, math.radians(theta_deg), np.asarray(tau, dtype=float))


@pytest.mark.parametrize('label', ['cables for 170 deg', 'absurd cables', 'theta and cables',
                                   'cables at 30 N', 'one cable too long'])
def test_an_infeasible_cable_reference_is_refused_and_the_previous_one_kept(ctx, label):
    node, out = _controller(ctx)
    log = WarningLog()
    node._drops._node = log
    p = node._p
    rho170 = _cables(p, 170.0, (8.0, 8.0))
    msgs = {
        'cables for 170 deg': (['cable_1', 'cable_2'], [[*rho170]]),
        'absurd cables': (['cable_1', 'cable_2'], [[5.0, -5.0]]),
        'theta and cables': (['theta', 'cable_1', 'cable_2'],
                             [[math.radians(170.0), *rho170]]),
        'cables at 30 N': (['cable_1', 'cable_2'], [[*_cables(p, 90.0, (30.0, 30.0))]]),
        'one cable too long': (['theta', 'cable_1'], [[math.pi / 2, -0.5]]),
    }
    names, pos = msgs[label]
    try:
        node._on_reference(ros_msgs.trajectory_msg([0.0], ['theta'], [[1.4]]))
        node._on_measurement(_js(1.0))
        ref = node._ref
        node._on_reference(ros_msgs.trajectory_msg([0.0], names, pos))
        assert node._drops.count == 1 and node._drops.last_reason.startswith('reference: ')
        assert log.warnings and 'reference point 0' in log.warnings[-1]
        _, values = _diag_values(node, out)
        assert values['refused_references'] == '1'   # what the experiment node watches
        for k in range(1, 5):
            node._on_measurement(_js(1.0 + k * TS))
        assert node._ref is ref
        x = node._previews.preview(1.0 + 5 * TS)
        lo, hi = node._builder.theta_range
        assert np.all((x[:, 2] >= lo) & (x[:, 2] <= hi))
        assert all(4.0 <= v <= 10.0 for s in out['cmd'] for v in s)
    finally:
        node.destroy_node()


def test_a_feasible_cable_reference_is_used_as_given(ctx):
    node, out = _controller(ctx)
    try:
        # an equilibrium at 70 deg: tau2 / tau1 = tan(35 deg)
        rho = _cables(node._p, 70.0, (9.0, 9.0 * math.tan(math.radians(35.0))))
        node._on_reference(ros_msgs.trajectory_msg([0.0], ['cable_1', 'cable_2'], [[*rho]]))
        for k in range(3):
            node._on_measurement(_js(1.0 + k * TS))
        assert node._drops.count == 0 and node._ref.joint_names == ('cable_1', 'cable_2')
        x = node._previews.preview(1.0 + 3 * TS)
        np.testing.assert_allclose(x[:, :2], np.tile(rho, (len(x), 1)))
        np.testing.assert_allclose(x[:, 2], math.radians(70.0), atol=1e-9)
    finally:
        node.destroy_node()


# --- 4. late references -------------------------------------------------------------------

@pytest.mark.parametrize('start, late', [(0.2, True), (0.0, False), (1.0 + TS, False),
                                         (1.0 + 0.5 * TS, False), (2.0, False)])
def test_a_reference_stamped_in_the_past_is_used_but_counted_and_warned(ctx, start, late):
    # A zero stamp means 'from the step that takes it'; within one period is the normal delay
    # of a reference stamped 'now'; beyond that the controller jumps into it: counted.
    node, out = _controller(ctx)
    log = WarningLog()
    node._late_log._node = log
    try:
        node._on_measurement(_js(1.0))
        node._on_reference(ros_msgs.trajectory_msg([0.0, 0.5], ['theta'], [[1.4], [1.6]],
                                             start=start))
        node._on_measurement(_js(1.0 + TS))
        if start > 1.0 + TS:
            # stamped ahead: the reference in use (here the hold of the first sample) runs
            # on until the new one's stamp is due
            t = 1.0 + TS
            while t < start - 1.5 * TS:
                t += TS
                node._on_measurement(_js(t))
                assert node._ref.joint_names == tuple(JOINT_NAMES)
            node._on_measurement(_js(start))
        assert node._ref is not None and node._ref.joint_names == ('theta',)
        assert node._ref_start == pytest.approx(1.0 + TS if start == 0.0 else start)
        _, values = _diag_values(node, out)
        assert values['reference_late'] == ('1' if late else '0')
        assert bool(log.warnings) == late
        if late:
            assert 'past its end' in log.warnings[0]
    finally:
        node.destroy_node()


# --- 5. every refused parameter set counts ------------------------------------------------

MPC_REFUSALS = [
    ('type', [Parameter('q_diag', value='x')]),
    ('range', [Parameter('stale_cycles', value=0)]),
    ('read-only', [Parameter('horizon_p', value=3)]),
    ('on-set check', [Parameter('mode', value='bogus')]),
]
LOOP_REFUSALS = [
    ('type', [Parameter('setpoint_timeout_cycles', value=1.5)]),
    ('range', [Parameter('setpoint_timeout_cycles', value=0)]),
    ('read-only', [Parameter('sample_time', value=0.01)]),
]


def _node(ctx, which):
    if which == 'mpc_controller':
        return _controller(ctx)[0]
    from tensegrity_mpc.nodes.tension_loop import TensionLoop
    return TensionLoop(context=ctx)


@pytest.mark.parametrize('which, kind, params',
                         [('mpc_controller', *c) for c in MPC_REFUSALS]
                         + [('tension_loop', *c) for c in LOOP_REFUSALS],
                         ids=[f'mpc_controller-{c[0]}' for c in MPC_REFUSALS]
                         + [f'tension_loop-{c[0]}' for c in LOOP_REFUSALS])
def test_every_refused_parameter_set_is_counted(ctx, which, kind, params):
    node = _node(ctx, which)
    try:
        before = {p.name: node.get_parameter(p.name).value for p in params}
        assert not node.set_parameters(params)[0].successful
        assert node.rejected_parameter_sets == 1
        # the parameter services call set_parameters_atomically
        assert not node.set_parameters_atomically(params).successful
        assert node.rejected_parameter_sets == 2
        assert {p.name: node.get_parameter(p.name).value for p in params} == before
    finally:
        node.destroy_node()


def test_accepted_and_undeclared_sets_count_right_and_diagnostics_show_it(ctx):
    from tensegrity_mpc.nodes.tension_loop import TensionLoop
    node, out = _controller(ctx)
    loop = TensionLoop(context=ctx)
    diags = []
    loop._pub_diag.publish = diags.append
    try:
        assert node.set_parameters([Parameter('mode', value='stiffness')])[0].successful
        assert node.set_parameters([Parameter('stale_cycles', value=7),
                                    Parameter('horizon_u', value=3)]) [1].successful is False
        assert node.rejected_parameter_sets == 1
        with pytest.raises(ParameterNotDeclaredException):
            node.set_parameters_atomically([Parameter('no_such_parameter', value=1)])
        _, values = _diag_values(node, out)
        assert values['rejected_parameter_sets'] == '2'
        loop.set_parameters([Parameter('setpoint_timeout_cycles', value=-1)])
        loop._publish_diagnostics()
        lv = {kv.key: kv.value for kv in diags[-1].status[0].values}
        assert lv['rejected_parameter_sets'] == '1'
    finally:
        loop.destroy_node()
        node.destroy_node()


def test_the_mode_descriptor_lists_every_configured_preset(ctx):
    node, _ = _controller(ctx)
    try:
        text = node.describe_parameter('mode').additional_constraints
        assert 'hold_cables' in text
        for name in node._cfg.presets:
            assert name in text
            assert node.set_parameters([Parameter('mode', value=name)])[0].successful
    finally:
        node.destroy_node()


# --- 6. softened steps ----------------------------------------------------------------------

def test_the_velocity_formulation_reports_softened_steps(ctx):
    node, out = _controller(ctx, formulation='velocity')
    log = WarningLog()
    node._slack_log._node = log
    try:
        p = node._p
        rho6 = M.rho_for_tensions(p, math.pi / 2, np.array([6.0, 6.0]))
        for k in range(3):
            node._on_measurement(_js(1.0 + k * TS, rho=rho6))
        _, values = _diag_values(node, out)
        assert values['softened_steps'] == '0' and float(values['max_slack']) == 0.0
        # measured above tau_max (as in test_faults_solver): the plan needs the slack
        tau = (12.0, 12.0)
        rho = M.rho_for_tensions(p, math.pi / 2, np.array(tau))
        for k in range(3, 6):
            node._on_measurement(_js(1.0 + k * TS, tau=tau, rho=rho))
        assert [row[4] for row in out['info']] == [0.0] * 6      # solved, not a fallback
        st, values = _diag_values(node, out)
        assert int(values['softened_steps']) >= 1 and float(values['max_slack']) > 0.0
        assert ros_diag.status_level(st) == ros_diag.WARN and 'softened' in st.message
        assert len(log.warnings) == 1 and 'QP slack' in log.warnings[0]
    finally:
        node.destroy_node()


# --- malformed and garbage inputs never crash or lock a node out ---------------------------

def _garbage_samples(t):
    cases = []
    for field in ('position', 'velocity', 'effort'):
        for v in (math.nan, math.inf, -math.inf, 1e300, -1e308):
            for i in range(3):
                m = _js(t)
                vals = list(getattr(m, field))
                vals[i] = v
                setattr(m, field, vals)
                cases.append(m)
        for n in (0, 2, 4):
            m = _js(t)
            setattr(m, field, [0.0] * n)
            cases.append(m)
    m = _js(t)
    m.name = []
    cases.append(m)
    return cases


def test_garbage_joint_states_never_raise_and_never_lock_the_loop_out(ctx):
    from tensegrity_mpc.nodes.tension_loop import TensionLoop
    node, out = _controller(ctx)
    loop = TensionLoop(context=ctx)
    cmds = []
    loop._pub.publish = lambda m: cmds.append(list(m.data))
    try:
        t = 1.0
        for bad in _garbage_samples(0.0):
            for _ in range(2):         # an honest sample, then the garbage one
                t += TS
                node._on_measurement(_js(t))
                loop._on_measurement(_js(t))
                loop._on_setpoint(ros_msgs.array_msg(out['cmd'][-1]))
            t += TS
            bad.header.stamp = ros_msgs.sec_to_stamp(t)
            node._on_measurement(bad)
            loop._on_measurement(bad)
            if out['cmd']:
                loop._on_setpoint(ros_msgs.array_msg(out['cmd'][-1]))
        assert np.all(np.isfinite(out['cmd'])) and np.all(np.isfinite(cmds))
        # After the last garbage sample, honest ones: solved steps, commands again.
        n_cmd = len(cmds)
        for _ in range(5):
            t += TS
            node._on_measurement(_js(t))
            loop._on_measurement(_js(t))
            loop._on_setpoint(ros_msgs.array_msg(out['cmd'][-1]))
        assert [row[4] for row in out['info'][-3:]] == [0.0] * 3
        assert len(cmds) == n_cmd + 5
    finally:
        loop.destroy_node()
        node.destroy_node()


def test_a_garbage_angle_restarts_the_estimator_instead_of_holding_for_good(ctx):
    node, out = _controller(ctx)
    try:
        for k in range(3):
            node._on_measurement(_js(1.0 + k * TS))
        node._on_measurement(_js(1.0 + 3 * TS, theta=1e300))
        for k in range(4, 10):
            node._on_measurement(_js(1.0 + k * TS))
        assert [row[4] for row in out['info'][4:]] == [0.0] * 6
        _, values = _diag_values(node, out)
        assert int(values['estimator_resets']) >= 1
    finally:
        node.destroy_node()


def test_malformed_references_and_setpoints_never_raise(ctx):
    from tensegrity_mpc.nodes.tension_loop import TensionLoop
    node, _ = _controller(ctx)
    loop = TensionLoop(context=ctx)
    loop._pub.publish = lambda m: None
    try:
        good = ros_msgs.trajectory_msg([0.0, 1.0], ['theta'], [[1.5], [1.6]])
        bad = []
        for v in (math.nan, math.inf, 1e300, -1e308):
            m = ros_msgs.trajectory_msg([0.0, 1.0], ['theta', 'cable_1', 'cable_2'],
                                  [[1.5, 0.0, 0.0], [1.6, 0.0, 0.0]])
            m.points[1].positions = [1.6, v, -v]
            bad.append(m)
        empty = ros_msgs.trajectory_msg([0.0], ['theta'], [[1.5]])
        empty.points[0].positions = []
        bad.append(empty)
        for m in bad:
            node._on_reference(m)
        assert node._drops.count == len(bad)
        node._on_reference(good)
        node._on_measurement(_js(1.0))
        assert node._ref.joint_names == ('theta',)
        for data in ([], [math.nan] * 2, [1e308, -1e308], [0.0] * 3):
            loop._on_setpoint(ros_msgs.array_msg(data))
    finally:
        loop.destroy_node()
        node.destroy_node()
