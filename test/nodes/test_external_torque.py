# SPDX-License-Identifier: Apache-2.0
"""The external torque on the rig side (clamp, timeout, NaN) and the experiment's inputs.

ExternalTorqueInput as a plain class, then plant_sim, hw_interface's emulation and the
experiment node in-process (own rclpy Context): a push ends when its publisher stops
re-sending it, an absurd value is clamped, and no malformed message ends a run.
"""

import math
import time
import uuid

from graph_probe import SpinThread
import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from std_msgs.msg import Float64, String

from tensegrity_mpc.ros import diagnostics as ros_diag
from tensegrity_mpc.ros import messages as msgs
from tensegrity_mpc.ros import qos
from tensegrity_mpc.ros.names import TOPIC_EXTERNAL_TORQUE
from tensegrity_sim.disturbance import ExternalTorqueInput

PROBE_ARGS = '{"levels": 2, "settle": 1.0, "step_time": 1.5}'


# --- the plain class -------------------------------------------------------------------------

def test_a_torque_is_released_after_the_timeout_unless_it_is_re_sent():
    tin = ExternalTorqueInput(max_torque=0.1, timeout=0.5)
    assert tin.offer(0.02, now=10.0) == 0.02
    assert not tin.expire(10.5) and tin.torque == 0.02       # exactly the timeout: kept
    assert tin.offer(0.02, now=10.4) == 0.02                 # re-sent: a new deadline
    assert not tin.expire(10.8)
    assert tin.expire(10.91) and tin.torque == 0.0 and tin.released == 1
    assert not tin.expire(20.0) and tin.released == 1        # released once, not every tick
    assert tin.age(20.0) == pytest.approx(9.6)


def test_a_zero_torque_is_never_counted_as_released():
    tin = ExternalTorqueInput(0.1, 0.5)
    tin.offer(0.0, now=0.0)
    assert not tin.expire(5.0) and tin.released == 0
    assert not ExternalTorqueInput(0.1, 0.5).expire(5.0)      # nothing received yet


def test_timeout_zero_keeps_a_torque_until_the_next_message():
    tin = ExternalTorqueInput(0.1, 0.0)
    tin.offer(-0.03, now=0.0)
    assert not tin.expire(1e6) and tin.torque == -0.03
    assert tin.offer(0.0, now=1e6) == 0.0


@pytest.mark.parametrize('value, applied', [
    (0.05, 0.05), (0.1, 0.1), (0.1000001, 0.1), (-1e3, -0.1), (1e300, 0.1), (-1e-9, -1e-9)])
def test_the_torque_is_clamped_to_the_maximum_and_a_clamp_is_counted(value, applied):
    tin = ExternalTorqueInput(0.1, 0.5)
    assert tin.offer(value, now=0.0) == applied and tin.torque == applied
    assert tin.clamped == (abs(value) > 0.1)


@pytest.mark.parametrize('value', [math.nan, math.inf, -math.inf, None, 'x'])
def test_a_non_finite_torque_is_dropped_and_does_not_refresh_the_one_in_effect(value):
    tin = ExternalTorqueInput(0.1, 0.5)
    tin.offer(0.02, now=0.0)
    assert tin.offer(value, now=0.4) is None
    assert tin.dropped == 1 and tin.torque == 0.02 and 'not finite' in tin.last_drop
    assert tin.expire(0.51) and tin.torque == 0.0     # the NaN did not keep it alive


@pytest.mark.parametrize('max_torque, timeout, word', [
    (0.0, 0.5, 'external_torque_max'), (-0.1, 0.5, 'external_torque_max'),
    (math.nan, 0.5, 'external_torque_max'), (math.inf, 0.5, 'external_torque_max'),
    (0.1, -1.0, 'external_torque_timeout'), (0.1, math.nan, 'external_torque_timeout'),
    (0.1, math.inf, 'external_torque_timeout')])
def test_bad_limits_are_refused_with_the_name_and_value(max_torque, timeout, word):
    with pytest.raises(ValueError, match=word):
        ExternalTorqueInput(max_torque, timeout)


def test_the_stiffness_probe_and_the_fault_suite_push_within_the_shipped_maximum():
    from tensegrity_mpc.config import load_params
    from tensegrity_mpc.experiments.definitions import get_experiment
    from tensegrity_mpc.model import MechanismParams, TensionLimits
    params = load_params('plant_sim')
    p = MechanismParams.from_dict(params['mechanism'])
    exp = get_experiment('stiffness_probe', p, TensionLimits(**params['limits']))
    peak = max(abs(exp.external_torque_at(t)) for t in np.arange(0.0, exp.duration, 0.007))
    # 0.02 N m (the probe), 0.05 N m (test_faults_limits' push): both pass unclamped
    assert 0.0 < peak <= 0.05 <= params['external_torque_max']
    assert params['external_torque_timeout'] > 0.0


# --- plant_sim -------------------------------------------------------------------------------

@pytest.fixture
def ctx():
    c = Context()
    rclpy.init(context=c, args=['--ros-args', '-r', f'__ns:=/ext_{uuid.uuid4().hex[:8]}'])
    yield c
    rclpy.try_shutdown(context=c)


def _plant(ctx, timeout=0.05):
    from tensegrity_sim.plant_sim import PlantSim
    node = PlantSim(context=ctx, parameter_overrides=[
        Parameter('external_torque_timeout', value=timeout)])
    node._timer.cancel()         # ticks by hand
    gt, diag = [], []
    node._pub_gt.publish = gt.append
    node._pub_diag.publish = diag.append
    return node, gt, diag


def _tick(node, due=1):
    # exactly `due` periods due, however long the test took since the last tick (more than
    # one due is a late tick, which does not release a torque)
    node._s0 = time.monotonic() - (node._k + due) * node._ts
    node._tick()


def test_plant_sim_releases_a_torque_its_publisher_stopped_sending_and_says_so(ctx):
    node, gt, diag = _plant(ctx, timeout=0.05)
    try:
        node._on_command(msgs.array_msg([0.0, 0.0]))
        node._on_torque(Float64(data=0.02))
        _tick(node)
        assert node._plant.external_torque == 0.02 and gt[-1].effort[0] == 0.02
        node._torque_in._t_last -= 0.08      # 80 ms without a message (no sleep: no catch-up)
        node._on_command(msgs.array_msg([0.0, 0.0]))
        _tick(node)
        # ground truth of the sample after the release: nothing applied over that period
        assert node._plant.external_torque == 0.0 and gt[-1].effort[0] == 0.0
        assert node._ext_torque == 0.0 and node._torque_in.released == 1
        node._publish_diagnostics()
        st = diag[-1].status[0]
        vals = {kv.key: kv.value for kv in st.values}
        assert ros_diag.status_level(st) == ros_diag.WARN and 'released' in st.message
        assert vals['external_torque_released'] == '1' and float(vals['external_torque']) == 0.0
        node._publish_diagnostics()        # the next second: no new release
        assert 'released' not in diag[-1].status[0].message
    finally:
        node.destroy_node()


def test_plant_sim_keeps_a_torque_that_is_re_sent_every_sample(ctx):
    node, gt, _ = _plant(ctx, timeout=0.05)
    try:
        for _ in range(15):             # 0.6 s in all, 12 timeouts
            node._on_torque(Float64(data=-0.02))
            node._torque_in._t_last -= 0.04     # each message 40 ms old at the next tick
            _tick(node)
        assert [m.effort[0] for m in gt[-15:]] == [-0.02] * 15
        assert node._torque_in.released == 0
    finally:
        node.destroy_node()


def test_plant_sim_does_not_release_a_torque_on_a_tick_after_a_stall(ctx):
    # After a stall the torque messages sent meanwhile are still queued behind the tick:
    # releasing then would drop a live push. The next on-time tick decides.
    node, gt, _ = _plant(ctx, timeout=0.05)
    try:
        node._on_torque(Float64(data=0.02))
        _tick(node)
        node._torque_in._t_last -= 0.08
        _tick(node, due=3)                # a late tick
        assert node._plant.external_torque == 0.02 and node._torque_in.released == 0
        _tick(node)                       # on time, and no message came: released
        assert node._plant.external_torque == 0.0 and node._torque_in.released == 1
    finally:
        node.destroy_node()


def test_plant_sim_clamps_a_huge_torque_and_the_end_effector_stays_in_range(ctx):
    node, gt, diag = _plant(ctx, timeout=0.5)
    try:
        node._on_torque(Float64(data=1e3))
        for _ in range(50):
            _tick(node)
        assert node._plant.external_torque == pytest.approx(0.1)
        assert node._torque_in.clamped == 1
        assert math.radians(60.0) < node._plant.true_state[2] < math.radians(120.0)
        node._publish_diagnostics()
        vals = {kv.key: kv.value for kv in diag[-1].status[0].values}
        assert vals['external_torque_clamped'] == '1'
    finally:
        node.destroy_node()


@pytest.mark.parametrize('name, value', [
    ('external_torque_timeout', math.nan), ('external_torque_timeout', -1.0),
    ('external_torque_max', 0.0), ('external_torque_max', math.nan),
    ('external_torque_max', math.inf)])
def test_plant_sim_refuses_bad_torque_limits_and_keeps_its_own(ctx, name, value):
    node, _, _ = _plant(ctx, timeout=0.5)
    try:
        res = node.set_parameters([Parameter(name, value=value)])[0]
        assert not res.successful and res.reason
        assert (node._torque_in.max_torque, node._torque_in.timeout) == (0.1, 0.5)
        assert node.set_parameters([Parameter(name, value=0.2)])[0].successful
        assert 0.2 in (node._torque_in.max_torque, node._torque_in.timeout)
    finally:
        node.destroy_node()


# --- hw_interface's emulation ------------------------------------------------------------------

def test_the_emulated_rig_clamps_and_releases_the_external_torque(ctx):
    from tensegrity_hw.hw_interface import HwInterface
    node = HwInterface(context=ctx, parameter_overrides=[
        Parameter('channel', value=f'ext-{uuid.uuid4().hex[:8]}'),
        Parameter('emulation.external_torque_timeout', value=0.05)])
    try:
        plant = node._emu.plant
        node._on_torque(Float64(data=-5.0))
        assert plant.external_torque == pytest.approx(-0.1) and node._torque_in.clamped == 1
        node._on_torque(Float64(data=math.nan))
        assert node._drops == 1 and plant.external_torque == pytest.approx(-0.1)
        node._expire_torque()
        assert plant.external_torque == pytest.approx(-0.1)
        time.sleep(0.08)
        node._expire_torque()
        assert plant.external_torque == 0.0 and node._torque_in.released == 1
    finally:
        node.destroy_node()


# --- the experiment node -----------------------------------------------------------------------

def _experiment(ctx, tmp_path, experiment='stiffness_probe', args=PROBE_ARGS):
    from tensegrity_mpc.nodes.experiment import ExperimentNode
    node = ExperimentNode(context=ctx, parameter_overrides=[
        Parameter('experiment', value=experiment), Parameter('experiment_args', value=args),
        Parameter('output', value=str(tmp_path / 'run.npz'))])
    node._timer.cancel()
    return node


def _start(node, t0):
    node._last_js_ns = int(round(t0 * 1e9))
    node._start_delay = node._ts
    node._start()


def _js(t):
    msg = msgs.joint_state_msg(t, math.radians(70.0), [0.0, 0.0], 0.0, [0.0, 0.0], [8.0, 9.0])
    msg.header.stamp = msgs.ns_to_stamp(int(round(t * 1e9)))
    return msg


def test_the_experiment_re_sends_its_torque_every_sample_and_releases_it_when_destroyed(
        ctx, tmp_path):
    node = _experiment(ctx, tmp_path)
    sent = []
    node._pub_torque.publish = lambda m: sent.append(m.data)
    destroyed = False
    try:
        t0 = time.time() - 60.0
        _start(node, t0)
        # the probe's first push starts after its settle time: feed samples into it
        k_push = next(k for k in range(node._n)
                      if node._exp.external_torque_at(k * node._ts) != 0.0)
        for k in range(k_push + 10):
            node._on_js(_js(node._t_start + k * node._ts))
        assert len(sent) == k_push + 10           # one per sample, pushed or not
        assert sent[-10:] == [node._exp.external_torque_at(k * node._ts)
                              for k in range(k_push, k_push + 10)]
        assert sent[-1] != 0.0
        node.destroy_node()                       # Ctrl-C mid-push
        destroyed = True
        assert sent[-1] == 0.0
    finally:
        if not destroyed:
            node.destroy_node()


def test_the_experiment_keeps_its_push_alive_while_samples_pause(ctx, tmp_path):
    # joint_states are best effort: while none come, the poll timer re-sends the torque in
    # effect, faster than the rig side's external_torque_timeout.
    from tensegrity_mpc.nodes.experiment import _TORQUE_KEEPALIVE
    node = _experiment(ctx, tmp_path)
    sent = []
    node._pub_torque.publish = lambda m: sent.append(m.data)
    try:
        _start(node, time.time() - 60.0)
        k_push = next(k for k in range(node._n)
                      if node._exp.external_torque_at(k * node._ts) != 0.0)
        for k in range(k_push + 3):
            node._on_js(_js(node._t_start + k * node._ts))
        n, push = len(sent), sent[-1]
        node._poll()
        assert len(sent) == n                          # just sent with the sample
        node._torque_sent_at -= _TORQUE_KEEPALIVE + 0.01
        node._poll()
        assert sent[n:] == [push] and push != 0.0
        assert _TORQUE_KEEPALIVE < 0.5 / 2             # well inside the plant's timeout
    finally:
        node.destroy_node()


def test_the_experiment_releases_its_torque_to_a_listener_when_destroyed(tmp_path):
    # What Ctrl-C does through run_nodes: the node is destroyed while the context still runs
    # (test_ros_io), so the 0 goes out on the node's own publisher and is waited for.
    ns = f'/ext_{uuid.uuid4().hex[:8]}'
    listen = Context()
    rclpy.init(context=listen)
    got = []
    lnode = rclpy.create_node('listener', namespace=ns, context=listen)
    lnode.create_subscription(Float64, TOPIC_EXTERNAL_TORQUE, lambda m: got.append(m.data),
                              qos.COMMAND_QOS)
    ex = SingleThreadedExecutor(context=listen)
    ex.add_node(lnode)
    spinner = SpinThread(ex)
    c = Context()
    rclpy.init(context=c, args=['--ros-args', '-r', f'__ns:={ns}'])
    node = _experiment(c, tmp_path)
    try:
        deadline = time.monotonic() + 5.0
        while node._pub_torque.get_subscription_count() == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        node._torque_sent = 0.02                 # mid-push
        t = time.monotonic()
        node.destroy_node()
        dt = time.monotonic() - t
        deadline = time.monotonic() + 2.0
        while not got and time.monotonic() < deadline:
            time.sleep(0.01)
        assert got == [0.0] and node._torque_sent == 0.0
        assert dt < 1.0                          # bounded by the acknowledgement wait
        print(f'release on destroy: {dt * 1e3:.0f} ms')
    finally:
        rclpy.try_shutdown(context=c)
        spinner.stop()
        lnode.destroy_node()
        rclpy.try_shutdown(context=listen)


@pytest.mark.parametrize('data', [
    [math.nan, 1.0, 1.0, 1.0, 0.0], [math.inf, 1.0, 1.0, 1.0, 0.0],
    [-math.inf, 1.0, 1.0, 1.0, 0.0], [1.0, math.nan, 1.0, 1.0, 0.0], [], [1.0, 2.0]])
def test_a_malformed_step_info_is_dropped_and_counted_never_a_crash(ctx, tmp_path, data):
    node = _experiment(ctx, tmp_path, 'track_5s', '')
    try:
        _start(node, time.time() - 60.0)
        node._on_info(msgs.array_msg(data))
        assert node._drops_by == {'step_info': 1} and node._infos == 0
        assert np.all(np.isnan(node._log.data['solve_ms']))
        t1 = node._t_start + node._ts
        node._on_info(msgs.array_msg([t1, 1.5, 1.0, 7.0, 0.0]))     # a good one is taken
        assert node._log.data['solve_ms'][1] == 1.5 and node._infos == 1
    finally:
        node.destroy_node()


@pytest.mark.parametrize('topic, data', [
    ('tension_setpoint', [math.nan, 6.0]), ('tension_setpoint', [6.0]),
    ('tension_setpoint', []), ('motor_velocity_command', [math.inf, 0.0]),
    ('motor_velocity_command', [0.0, 0.0, 0.0])])
def test_malformed_set_points_and_commands_are_dropped_and_counted(ctx, tmp_path, topic, data):
    node = _experiment(ctx, tmp_path, 'track_5s', '')
    try:
        t0 = time.time() - 60.0
        _start(node, t0)
        node._on_js(_js(node._t_start))
        cb = node._on_sp if topic == 'tension_setpoint' else node._on_cmd
        cb(msgs.array_msg(data))
        col = 'tau_cmd' if topic == 'tension_setpoint' else 'motor_vel_cmd'
        assert node._drops_by == {topic: 1} and np.all(np.isnan(node._log.data[col][0]))
    finally:
        node.destroy_node()


def test_an_unknown_mode_and_a_broken_diagnostic_are_dropped(ctx, tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    node = _experiment(ctx, tmp_path, 'track_5s', '')
    try:
        node._on_mode(String(data='warp'))
        assert node._mode_now is None and node._drops_by == {'mode': 1}
        st = DiagnosticStatus(name='x')
        st.level = b''
        node._on_diag(DiagnosticArray(status=[st]))
        assert node._drops_by['diagnostics'] == 1 and 'x' not in node._diag
    finally:
        node.destroy_node()


def test_a_joint_state_stamped_in_the_future_does_not_end_the_run(ctx, tmp_path):
    node = _experiment(ctx, tmp_path, 'track_5s', '')
    try:
        now = time.time()
        _start(node, now - 1.0)
        for k in range(1, 4):
            node._on_js(_js(node._t_start + k * node._ts))
        assert node._k_last == 3
        bad = _js(node._t_start + 4 * node._ts)
        bad.header.stamp.sec = 2 ** 31 - 1              # 2038
        node._on_js(bad)
        assert 'after the last one' in node._drops.last_reason
        node._on_js(_js(node._t_start + 2 * node._ts))  # older than the last one taken
        assert 'not newer' in node._drops.last_reason
        node._on_js(_js(node._t_start + 3 * node._ts))  # repeated
        assert node._k_last == 3 and node._drops_by == {'joint_states': 3}
        node._poll()
        assert node._end_wall is None and not node.done.done()
        node._on_js(_js(node._t_start + 4 * node._ts))  # the run goes on
        assert node._k_last == 4 and node._received[1:5].all()
    finally:
        node.destroy_node()


def test_a_malformed_joint_state_is_counted(ctx, tmp_path):
    node = _experiment(ctx, tmp_path, 'track_5s', '')
    try:
        bad = _js(time.time())
        bad.position = [math.nan, 0.0, 0.0]
        node._on_js(bad)
        assert node._drops_by == {'joint_states': 1} and node._last_js_t is None
    finally:
        node.destroy_node()


def test_a_segment_the_controller_refuses_fails_the_run(ctx, tmp_path):
    # e.g. the controller runs with other tension limits than this node: without a word the
    # run would go on with the previous segment and exit 0
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    node = _experiment(ctx, tmp_path, experiment='track_5s', args='')
    node._pub_ref.publish = lambda m: None

    def diag(refused, last):
        st = DiagnosticStatus(name='mpc_controller: MPC', level=DiagnosticStatus.OK,
                              message='running', values=[
                                  KeyValue(key='refused_references', value=str(refused)),
                                  KeyValue(key='last_drop', value=last)])
        return DiagnosticArray(status=[st])
    try:
        node._on_diag(diag(0, ''))                 # before any segment
        _start(node, time.time() - 60.0)
        node._on_js(_js(node._t_start))
        node._poll()                               # the first segment goes out
        assert node._next_seg > 0
        node._on_diag(diag(0, ''))
        assert node._ref_refused == []
        node._on_diag(diag(1, 'reference: reference point 3 ... outside [4, 9] N'))
        assert node._ref_refused == ['reference: reference point 3 ... outside [4, 9] N']
        node._end_wall = time.monotonic() - 10.0
        node._k_last = node._n - 1
        node._poll()
        assert node.done.done() and node.exit_code == 1
    finally:
        node.destroy_node()
