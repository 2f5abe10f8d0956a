# SPDX-License-Identifier: Apache-2.0
"""The hw_interface lifecycle node in-process (own rclpy Context) against the emulation."""

import math
import time
import uuid

from graph_probe import SpinThread
import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.lifecycle import TransitionCallbackReturn
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from std_srvs.srv import Trigger

from tensegrity_hw.cia402 import State
from tensegrity_hw.hw_interface import HwInterface
from tensegrity_hw.rig import Phase
from tensegrity_mpc.ros import messages as ros_msgs
from tensegrity_mpc.ros import process as proc
from tensegrity_mpc.ros import qos
from tensegrity_mpc.ros.names import TOPIC_JOINT_STATES, TOPIC_MOTOR_VELOCITY


def _graph(overrides=()):
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    channel = f'node-{uuid.uuid4().hex[:8]}'
    node = HwInterface(context=ctx, parameter_overrides=[Parameter('channel', value=channel),
                                                         *overrides])
    probe = rclpy.create_node('probe', context=ctx)
    probe.msgs = []
    probe.create_subscription(JointState, TOPIC_JOINT_STATES, probe.msgs.append,
                              qos.SENSOR_QOS)
    probe.pub = probe.create_publisher(Float64MultiArray, TOPIC_MOTOR_VELOCITY,
                                       qos.COMMAND_QOS)
    probe.clients_ = {n: probe.create_client(Trigger, f'/hw_interface/{n}')
                      for n in ('recover', 'halt', 'enable')}
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    ex.add_node(probe)
    spinner = SpinThread(ex)
    yield node, probe
    spinner.stop()
    node.destroy_node()
    probe.destroy_node()
    rclpy.try_shutdown(context=ctx)


@pytest.fixture
def graph():
    yield from _graph()


@pytest.fixture
def patient_graph():
    """Yield the node with a stale trip only after 1000 cycles, for tests of other things.

    The emulated devices answer from this process's threads: a machine that starves the
    process for 5 cycles trips the rig (stale data, as it must), and what such a test checks
    after it (the command watchdog, the samples published after a short freeze) never comes.
    """
    yield from _graph([Parameter('safety.stale_cycles', value=1000)])


def _tripped(node) -> str:
    # The emulated devices answer SYNCs from this process's threads: on a machine too slow
    # for the rig cycle, the emulation and the executor in one GIL they answer late, the
    # stale trip stops the drives (as it must), and the commands never reach them.
    trip = node._rig.safety.trip
    return 'no safety trip' if trip is None else (
        f'the rig tripped: {trip.reason.value}: {trip.detail}; stale cycles '
        f'{node._rig.stale_counts}')


def _call(probe, name):
    cli = probe.clients_[name]
    assert cli.wait_for_service(timeout_sec=2.0)
    fut = cli.call_async(Trigger.Request())
    end = time.monotonic() + 5.0
    while not fut.done() and time.monotonic() < end:
        time.sleep(0.01)
    return fut.result()


def test_lifecycle_configure_activate_publish_command_deactivate(patient_graph):
    node, probe = patient_graph
    msgs, pub = probe.msgs, probe.pub
    assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
    assert node.trigger_activate() == TransitionCallbackReturn.SUCCESS
    end = time.monotonic() + 3.0
    while len(msgs) < 20 and time.monotonic() < end:
        time.sleep(0.01)
    assert len(msgs) >= 20
    m = msgs[-1]
    assert list(m.name) == ['theta', 'cable_1', 'cable_2']
    assert m.position[0] == pytest.approx(math.pi / 2, abs=math.radians(0.5))
    assert m.effort[0] == 0.0 and m.effort[1] > 3.0
    stamps = [ros_msgs.stamp_to_sec(x.header.stamp) for x in msgs[-10:]]
    gaps = sorted(b - a for a, b in zip(stamps[:-1], stamps[1:], strict=True))
    assert gaps[0] > 0.0 and 0.005 < gaps[len(gaps) // 2] < 0.009     # best effort may drop
    # commands reach the drives
    end = time.monotonic() + 0.3
    while time.monotonic() < end:
        pub.publish(ros_msgs.array_msg([1.0, -1.0]))
        time.sleep(0.005)
    assert node._emu.demands() == pytest.approx((1.0, -1.0), abs=0.01), _tripped(node)
    # a fault, then recover through the service
    node._emu.drives[0].inject_fault(0x2310)
    end = time.monotonic() + 1.0
    while node._rig.safety.trip is None and time.monotonic() < end:
        time.sleep(0.005)
    assert node._rig.safety.trip is not None
    res = _call(probe, 'recover')
    assert res.success, res.message
    assert node._rig._last.states == (State.OPERATION_ENABLED, State.OPERATION_ENABLED)
    assert node.trigger_deactivate() == TransitionCallbackReturn.SUCCESS
    assert node._emu.demands() == (0.0, 0.0)
    assert node.trigger_cleanup() == TransitionCallbackReturn.SUCCESS
    assert all(d.nmt_state == 'STOPPED' for d in node._emu.drives)


def test_the_rig_status_counts_the_loop_as_plant_sim_does(patient_graph):
    """The loop counters the experiment's verdict reads (issue 18), under plant_sim's names.

    Samples, each sample's first command (latency; late after the next SYNC), held periods,
    watchdog and safety trips.
    """
    node, probe = patient_graph
    assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
    assert node.trigger_activate() == TransitionCallbackReturn.SUCCESS
    rig = node._rig

    def values():
        return {k: float(v) for k, v in node._loop_values(rig).items()
                if k in ('samples', 'late_commands', 'held_periods', 'watchdog_trips',
                         'safety_trips', 'stamp_latency_n', 'stamp_latency_max_ms')}
    end = time.monotonic() + 0.3
    while time.monotonic() < end:        # a controller at work
        probe.pub.publish(ros_msgs.array_msg([0.2, -0.2]))
        time.sleep(0.005)
    v0 = values()
    assert v0['samples'] > 5 and v0['stamp_latency_n'] > 0, (v0, _tripped(node))
    # The first command after a sample counts, from that sample's SYNC: after the next SYNC
    # it is late. (Set here: which sample a command on the graph answers is the machine's.)
    cmd = ros_msgs.array_msg([0.2, -0.2])
    node._due = time.monotonic() - 0.009
    node._on_command(cmd)
    node._on_command(cmd)                # a second one for the same sample: not counted
    node._due = time.monotonic() - 0.002
    node._on_command(cmd)
    v1 = values()
    assert v1['stamp_latency_n'] - v0['stamp_latency_n'] >= 2 and v1['late_commands'] - v0[
        'late_commands'] >= 1, (v0, v1)
    assert v1['stamp_latency_max_ms'] >= 9.0
    end = time.monotonic() + 2.0             # no more commands: held, then the watchdog
    while values()['watchdog_trips'] < 1 and time.monotonic() < end:
        time.sleep(0.01)
    v2 = values()
    wd = rig.cfg.limits.watchdog_cycles
    assert v2['held_periods'] - v1['held_periods'] >= wd and v2['watchdog_trips'] == 1, v2
    assert v2['safety_trips'] == 0, _tripped(node)
    node._emu.drives[0].inject_fault(0x2310)
    end = time.monotonic() + 1.0
    while rig.safety.trip is None and time.monotonic() < end:
        time.sleep(0.005)
    assert values()['safety_trips'] == 1


def test_configure_failure_names_the_missing_node(graph):
    node, _probe = graph
    node._emu.drives[1].go_silent()
    assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
    assert node._rig is None and node._bus is None


def test_autostart_does_not_enable_the_drives_after_a_stop_request_during_configure():
    # Ctrl-C while configure waits for the devices: the spin loop sees it only afterwards,
    # so the autostart itself must not go on to activate (enable) the drives.
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx)
    stop = proc.stop_on_signals()
    node = HwInterface(context=ctx, parameter_overrides=[
        Parameter('channel', value=f'node-{uuid.uuid4().hex[:8]}')])
    try:
        configure = node.trigger_configure

        def configure_then_ctrl_c():
            res = configure()
            stop.set()                       # the signal arrived meanwhile
            return res
        node.trigger_configure = configure_then_ctrl_c
        node._autostart_timer = node.create_timer(10.0, lambda: None)
        node._autostart()
        assert node._rig is not None
        assert all(d.state is not State.OPERATION_ENABLED for d in node._emu.drives)
        assert node._rig.phase is Phase.CONFIGURED
    finally:
        stop.restore()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
    assert not proc.stop_requested()


def test_each_sync_records_the_command_it_sent_and_a_stale_sample_is_not_published(
        patient_graph):
    """``hw_interface/motor_velocity_applied``: the velocities each SYNC's RPDOs carried.

    Stamped as that SYNC's joint_states, rounded to the drive's velocity unit (1 motor rpm),
    what the emulated drive applies from that SYNC on. A sample some device did not answer
    in time (the sensor board's counter frozen for 2 SYNCs, below the stale trip) is not
    published as joint_states: it holds the previous SYNC's readings under this one's stamp.
    """
    from tensegrity_mpc.ros.names import TOPIC_APPLIED_COMMAND
    node, probe = patient_graph
    applied = []
    probe.create_subscription(JointState, TOPIC_APPLIED_COMMAND, applied.append,
                              qos.profile('info'))
    assert node.trigger_configure() == TransitionCallbackReturn.SUCCESS
    assert node.trigger_activate() == TransitionCallbackReturn.SUCCESS
    emu = node._emu
    end = time.monotonic() + 0.3
    while time.monotonic() < end:
        probe.pub.publish(ros_msgs.array_msg([1.0, -0.3]))
        time.sleep(0.005)
    unit = node._rig.drives[0].cfg.units.rad_s_per_unit
    got = [tuple(m.velocity) for m in applied[-5:]]
    assert got[-1] == pytest.approx((round(1.0 / unit) * unit, round(-0.3 / unit) * unit),
                                    abs=1e-12), _tripped(node)
    assert emu.demands() == pytest.approx(got[-1], abs=1e-12), _tripped(node)
    counts = node._rig.stale_counts
    before, counts_before = node._unpublished, dict(counts)
    mark = len(applied)
    emu.sensors.freeze_counter = True
    emu.wait_syncs(2)
    emu.sensors.freeze_counter = False
    emu.wait_syncs(10)
    time.sleep(0.05)
    sensor = counts['sensor board'] - counts_before['sensor board']
    stale = node._unpublished - before
    either = sum(counts.values()) - sum(counts_before.values())
    # The frozen SYNCs are stale, and so is any SYNC a device answered after the receive
    # window on a starved machine: every sample the sensor board left stale is unpublished
    # (less the one the cycle may have counted and not yet handed over), and no other.
    assert sensor >= 1
    assert sensor - 1 <= stale <= either, (sensor, stale, counts, counts_before)
    assert node._rig.safety.trip is None
    js = {ros_msgs.stamp_to_sec(m.header.stamp) for m in probe.msgs}
    ap = [ros_msgs.stamp_to_sec(m.header.stamp) for m in applied]
    # every SYNC is recorded; the stale ones have no joint_states of that stamp
    assert np.all(np.diff(ap) > 0.0)
    assert js <= set(ap)
    # Every SYNC since the freeze that was not published has its applied record and no
    # joint_states (counted over all of them: on a slow machine the frozen SYNCs and the late
    # ones can lie more than 0.2 s before the last sample, or after it).
    since = [ros_msgs.stamp_to_sec(m.header.stamp) for m in applied[mark:]]
    assert sum(t not in js for t in since) >= stale, (since, sorted(js)[-20:], stale)
