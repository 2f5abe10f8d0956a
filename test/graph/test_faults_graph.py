# SPDX-License-Identifier: Apache-2.0
"""Fault suite on the real graph (separate processes over DDS, loopback): params, load, kills.

One graph (plant_sim, mpc_controller, tension_loop, recorder) serves the tests in order:
hundreds of parameter sets through the SetParameters service while running, a CPU hog plus a
flood of malformed input messages, then kill -9 of each node with a restart. Extends
test_graph_sim.py (controller killed, refused values) and test_recorder.py (SIGKILL of a
lone recorder).
"""

import math
import signal
import subprocess
import sys
import time

from graph_probe import fresh_domain_id, Probe
import numpy as np
import pytest
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from trajectory_msgs.msg import JointTrajectory

from tensegrity_mpc.analysis import bag_io
from tensegrity_mpc.config import load_params
from tensegrity_mpc.experiments.graph_runner import Graph, start_sim_graph, write_params_file
from tensegrity_mpc.ros import diagnostics as diag
from tensegrity_mpc.ros import messages as msgs
from tensegrity_mpc.ros import qos
from tensegrity_mpc.ros.names import (
    TOPIC_DIAGNOSTICS,
    TOPIC_GROUND_TRUTH,
    TOPIC_JOINT_STATES,
    TOPIC_MODE,
    TOPIC_MOTOR_VELOCITY,
    TOPIC_REFERENCE,
    TOPIC_STEP_INFO,
    TOPIC_TENSION_SETPOINT,
)

pytestmark = pytest.mark.graph

TS = 0.007


@pytest.fixture(scope='module')
def graph(tmp_path_factory):
    work = tmp_path_factory.mktemp('faults_graph')
    domain = fresh_domain_id()
    g = Graph(work, domain_id=domain)
    probe = None
    try:
        start_sim_graph(g, work, mode='tracking')
        g.start('recorder', params={'output': str(work / 'bag1'), 'flush_period': 0.2})
        probe = Probe(domain)
        probe.wait_count(TOPIC_STEP_INFO, 50, timeout=60.0)
        for topic in (TOPIC_GROUND_TRUTH, TOPIC_MOTOR_VELOCITY):
            probe.wait_count(topic, 20, timeout=30.0)
        probe.wait_for(probe.params.services_are_ready, 30.0, 'parameter services')
        yield g, probe, work
    finally:
        if probe is not None:
            probe.close()
        g.stop()


def _diag(probe, prefix, after=0.0):
    st = [s for s in probe.diagnostics(prefix) if s[0] > after]
    return st[-1] if st else None


def _watching(probe, timeout=15.0):
    """Clear the probe, then wait until the plant's ground truth reaches it again.

    After a node restart DDS discovery between the probe and the new participant takes its
    own time (seconds on a loaded machine); a standstill measured before the probe sees the
    plant would report the time of the first sample it got, not when the cables stopped.
    """
    probe.clear()
    probe.wait_count(TOPIC_GROUND_TRUTH, 40, timeout)
    # and the plant's counters before the fault (its 1 Hz diagnostics), to set against after
    probe.wait_for(lambda: _diag(probe, 'plant_sim'), 3.0, 'plant_sim diagnostics')


def _standstill_time(probe, t0, limit=3.0):
    """Return s from t0 until ground-truth cable velocities stay below 1 mm/s (or None).

    Measured on the samples' own stamps (the plant's clock), not on when the probe received
    them: a probe thread starved for a moment on a loaded machine must not count as motion.
    Returns it with the (s after t0, cable speed) of every sample received. Samples the
    probe lost (best effort) only make the figure an upper bound.
    """
    t0_stamp = time.time() - (time.monotonic() - t0)     # t0 on the ROS (system) clock
    deadline = t0 + limit
    while time.monotonic() < deadline:
        time.sleep(0.05)
    gt = [(msgs.stamp_to_sec(m.header.stamp), m) for _, m in probe.get(TOPIC_GROUND_TRUTH)]
    gt = [(t, m) for t, m in sorted(gt, key=lambda e: e[0]) if t > t0_stamp]
    speed = [(t - t0_stamp, max(abs(v) for v in m.velocity[1:])) for t, m in gt]
    for i, (t, _v) in enumerate(speed):
        rest = speed[i:i + 20]
        if len(rest) == 20 and all(v < 1e-3 for _, v in rest):
            return t, speed
    return None, speed


def _assert_standstill_within(probe, t_kill, bound=0.5):
    """Assert the simulated cables stop within ``bound`` s of simulated time after a kill.

    A kill -9 can stall the surviving processes, plant_sim included, for about a second:
    Fast DDS's shared-memory transport checks a dead peer's port before it gives up on it
    (``healthy_check_timeout_ms``, 1000 ms by default), and a publish to it waits meanwhile.
    A stalled plant simulates nothing: after the stall it steps at most 1 + catch_up_max
    periods, drops the rest (counted, ``dropped_periods``) and re-anchors its stamps to the
    wall clock, so the stamps jump while the simulated cables did not move. Their time to
    rest is therefore the stamp time minus the dropped periods; both are reported.
    """
    before = _diag(probe, 'plant_sim', 0.0)
    t_zero, speed = _standstill_time(probe, t_kill)
    t_end = time.monotonic()
    after = probe.wait_for(lambda: _diag(probe, 'plant_sim', t_end), 3.0,
                           'plant_sim diagnostics after the standstill window')
    slips = {k: int(after[3][k]) - int(before[3][k]) for k in ('late_ticks', 'dropped_periods')}
    moving = [(round(t, 3), f'{v:.1e}') for t, v in speed if v >= 1e-3][-5:]
    stamps = [t for t, _ in speed]
    gap = max((b - a for a, b in zip(stamps, stamps[1:], strict=False)), default=None)
    sim_zero = None if t_zero is None else max(0.0, t_zero - slips['dropped_periods'] * TS)
    if (sim_zero is not None and not moving and slips['dropped_periods'] > 0
            and speed and speed[0][0] >= bound):
        # The stall hid the stop itself: the probe (a DDS participant too) got its first
        # sample only after it, already at rest. The timing is the in-process test's
        # (test_faults_timing); here the reaction is asserted: at rest, watchdog ERROR.
        print(f'\nplant_sim stalled after the kill {slips}; the first sample the probe got '
              f'came {speed[0][0]:.3f} s after it, at rest: time to rest not measured')
        return None, math.nan
    assert sim_zero is not None and sim_zero < bound, (
        f'cables at rest after {t_zero} s of stamp time, {sim_zero} s of simulated time '
        f'(bound {bound} s); the probe got {len(speed)} ground-truth samples after the kill, '
        f'the first stamped {speed[0][0] if speed else None} s after it, the largest stamp '
        f'gap {gap} s; last moving (s, m/s): {moving}; plant since the kill: {slips}')
    if slips['dropped_periods']:
        print(f'\nplant_sim stalled after the kill: {slips}; cables at rest after '
              f'{t_zero * 1e3:.0f} ms of stamp time, {sim_zero * 1e3:.0f} ms simulated')
    # How fast the cables were going when the kill came: at rest already (the rig holding
    # its reference), the figure only says that nothing set them moving.
    v_kill = max((v for t, v in speed if t < 0.02), default=math.nan)
    return sim_zero, v_kill


def _ms(t):
    return 'an unmeasured time (DDS stall)' if t is None else f'{t * 1e3:.0f} ms'


def test_hundreds_of_sets_through_the_service_while_running_are_never_half_applied(graph):
    g, probe, _ = graph
    presets = {m: (list(map(float, w['q_diag'])), list(map(float, w['r_diag'])))
               for m, w in load_params('mpc_controller')['presets'].items()}
    probe.clear()
    before = _diag_after(probe, time.monotonic())
    modes = ['stiffness', 'tracking_fast', 'tracking', 'bogus']
    refused = 0
    t0 = time.monotonic()
    for i in range(200):
        mode = modes[i % len(modes)]
        res = probe.set_params([Parameter('mode', Parameter.Type.STRING, mode)])[0]
        if mode == 'bogus':
            assert not res.successful and 'bogus' in res.reason
            refused += 1
        else:
            assert res.successful, res.reason
        if i % 20 == 0:
            bad = probe.set_params([Parameter('q_diag', Parameter.Type.DOUBLE_ARRAY,
                                              [1.0, math.nan, 1.0, 1.0, 1.0, 1.0])])[0]
            assert not bad.successful
        if i % 25 == 3:
            got = probe.get_params(['mode', 'q_diag', 'r_diag'])
            assert (list(got['q_diag']), list(got['r_diag'])) == presets[got['mode']], i
    elapsed = time.monotonic() - t0
    got = probe.get_params(['mode', 'q_diag', 'r_diag'])
    assert got['mode'] == 'tracking'
    assert (list(got['q_diag']), list(got['r_diag'])) == presets['tracking']
    probe.wait_for(lambda: probe.get(TOPIC_MODE)[-1][1].data == 'tracking', 2.0, 'mode')
    info = np.array([m.data for t, m in probe.get(TOPIC_STEP_INFO) if t0 <= t <= t0 + elapsed])
    after = _diag_after(probe, time.monotonic())
    # The loop kept running while the sets went on, never falling back: the controller's one
    # thread handles the sets between steps, so it steps on fewer samples (54-68 % of the
    # periods on a machine as slow as CI's, every one on a fast one), but the commands never
    # went stale: no plant watchdog trip, no stop of the tension loop.
    assert np.all(info[:, 4] == 0)
    assert int(after['plant_sim'][1]['watchdog_trips']) == int(
        before['plant_sim'][1]['watchdog_trips'])
    assert int(after['tension_loop'][1]['stops']) == int(before['tension_loop'][1]['stops'])
    assert len(info) > 0.25 * elapsed / TS
    gaps = np.diff(info[:, 0])
    print(f'{200 + 10} sets in {elapsed:.1f} s, {refused + 10} refused; {len(info)} steps '
          f'({len(info) * TS / elapsed:.0%} of the periods), longest gap '
          f'{gaps.max() * 1e3:.0f} ms')


NODES = ('plant_sim', 'mpc_controller', 'tension_loop')


def _diag_after(probe, after, timeout=3.0):
    """Wait for a diagnostics status of every node received after ``after`` (steady s).

    Returns {node: (stamp s, values)}, the stamp being the node's own clock when it
    published, so that a node's counters can be set against the periods that passed.
    """
    def latest():
        out = {}
        for t, arr in probe.get(TOPIC_DIAGNOSTICS):
            for st in arr.status:
                name = next((n for n in NODES if st.name.startswith(n)), None)
                if t > after and name is not None:
                    out[name] = (msgs.stamp_to_sec(arr.header.stamp),
                                 {kv.key: kv.value for kv in st.values})
        return len(out) == len(NODES) and out
    return probe.wait_for(latest, timeout, f'diagnostics of {NODES} after the mark')


def test_a_cpu_hog_and_a_message_flood_degrade_visibly_never_silently(graph):
    """A 3.5 s busy loop and 3 s of malformed inputs on every input topic of the loop.

    Accounting, per node over the same window (its own diagnostics before and after):
    the periods that passed, (t_after - t_before) / Ts, are the plant's simulated periods
    plus its dropped ones; the samples the controller did not step on are at most what the
    plant did not publish (a late tick publishes one sample for up to 1 + catch_up_max
    periods, and dropped periods none), plus one per MPC deadline miss and per malformed
    joint_states it took (each can stand for a real sample overwritten in its depth-1
    queue), within a tolerance of 2 % of the periods + 5 (DDS losses nobody can count). And
    a rate that fell by more than the tolerance shows in late ticks or dropped periods.
    """
    g, probe, _ = graph
    # The flood's publishers live on a node of their own that no executor spins: destroying
    # an entity of the probe's node while its executor thread waits on that node raised
    # InvalidHandle in that thread, and the probe heard nothing more (4 later tests failed).
    flooder = Node('flooder', namespace=probe.node.get_namespace(), context=probe.ctx)
    pub_js = flooder.create_publisher(JointState, TOPIC_JOINT_STATES, qos.SENSOR_QOS)
    pub_cmd = flooder.create_publisher(Float64MultiArray, TOPIC_MOTOR_VELOCITY,
                                       qos.COMMAND_QOS)
    pub_sp = flooder.create_publisher(Float64MultiArray, TOPIC_TENSION_SETPOINT,
                                      qos.COMMAND_QOS)
    pub_ref = flooder.create_publisher(JointTrajectory, TOPIC_REFERENCE, qos.LATCHED_QOS)
    try:
        _hog_and_flood(g, probe, pub_js, pub_cmd, pub_sp, pub_ref)
    finally:
        flooder.destroy_node()


def _hog_and_flood(g, probe, pub_js, pub_cmd, pub_sp, pub_ref) -> None:
    # Discovery of the new publishers, then every node's counters before the load.
    before = _diag_after(probe, time.monotonic() + 0.5)
    hog = subprocess.Popen([sys.executable, '-c',
                            'import time\nt = time.monotonic() + 3.5\n'
                            'while time.monotonic() < t: pass'])
    probe.clear(TOPIC_JOINT_STATES)
    t0 = time.monotonic()
    bad = msgs.joint_state_msg(0.0, math.pi / 2, [0, 0], 0, [0, 0], [6, 6])
    bad.position = [math.nan, 0.0, 0.0]
    # Not monotonic in time: refused, the reference in use stays.
    bad_ref = msgs.trajectory_msg([0.0, 0.5, 0.5], ['theta'], np.radians([[90.0], [95.0],
                                                                         [100.0]]))
    sent = {'joint_states': 0, 'motor_velocity_command': 0, 'tension_setpoint': 0,
            'reference': 0}
    while (now := time.monotonic()) - t0 < 3.0:
        # The last 0.5 s without joint_states, so that each node's last drop names the
        # other topics: the reference (controller) and the set-point (tension loop).
        js_phase = now - t0 < 2.5
        for i in range(20):
            if js_phase:
                pub_js.publish(bad)
                sent['joint_states'] += 1
            pub_cmd.publish(msgs.array_msg([math.nan, math.inf]))
            sent['motor_velocity_command'] += 1
            if not js_phase:
                pub_sp.publish(msgs.array_msg([math.nan, 1.0] if i % 2 else [5.0]))
                sent['tension_setpoint'] += 1
                if i % 4 == 0:
                    pub_ref.publish(bad_ref)
                    sent['reference'] += 1
        time.sleep(0.002)
    elapsed = time.monotonic() - t0
    hog.wait(10.0)
    after = _diag_after(probe, time.monotonic() + 0.3)
    js = [m for t, m in probe.get(TOPIC_JOINT_STATES) if t < t0 + elapsed
          and math.isfinite(m.position[0])]
    rate = len(js) / elapsed
    g.check_alive()

    def delta(node, key):
        return int(after[node][1][key]) - int(before[node][1][key])

    def periods(node):
        return (after[node][0] - before[node][0]) / TS

    for n in NODES:
        assert delta(n, 'dropped_inputs') > 0, n
    # Each node's last drop is of the topic flooded last: those drops are counted too.
    assert after['mpc_controller'][1]['last_drop'].startswith('reference'), after[
        'mpc_controller'][1]['last_drop']
    assert after['tension_loop'][1]['last_drop'].startswith('tension_setpoint'), after[
        'tension_loop'][1]['last_drop']
    assert after['plant_sim'][1]['last_drop'].startswith('motor_velocity_command')
    # The plant loses no period without counting it.
    late, dropped = delta('plant_sim', 'late_ticks'), delta('plant_sim', 'dropped_periods')
    simulated = delta('plant_sim', 'samples')
    expected = periods('plant_sim')
    tol = 0.02 * expected + 5
    assert abs(expected - simulated - dropped) <= tol, (expected, simulated, dropped)
    # The controller's missing samples are explained by what the diagnostics count.
    catch_up = int(load_params('plant_sim').get('catch_up_max', 5))
    steps = delta('mpc_controller', 'steps')
    misses = delta('mpc_controller', 'deadline_misses')
    drops = delta('mpc_controller', 'dropped_inputs')
    missing = periods('mpc_controller') - steps
    explained = dropped + catch_up * late + misses + drops
    assert missing <= explained + tol, (missing, explained, tol)
    if missing > tol:
        assert late + dropped > 0, (missing, late, dropped)     # never silent
    loop_steps = delta('tension_loop', 'steps')
    print(f'hog + flood of {sum(sent.values())} bad messages {sent} in {elapsed:.1f} s: '
          f'probe got samples at {rate * TS:.0%} of 1/7 ms; over '
          f'{periods("mpc_controller"):.0f} periods the controller stepped {steps} '
          f'(missing {missing:.0f}, explained by {explained}: plant late ticks +{late} x '
          f'{catch_up}, dropped periods +{dropped}, MPC deadline misses +{misses}, '
          f'controller drops +{drops}; tolerance {tol:.0f}); plant simulated {simulated} + '
          f'dropped {dropped} of {expected:.0f} periods; tension loop stepped {loop_steps}, '
          f'drops +{delta("tension_loop", "dropped_inputs")}, plant drops '
          f'+{delta("plant_sim", "dropped_inputs")}')


def _kill(g, name):
    g.procs[name].signal(signal.SIGKILL)
    t = time.monotonic()
    assert g.procs[name].wait(5.0) is not None
    return t


def _restart(g, work, name):
    f = write_params_file(work / f'{name}_restart.yaml', name, None)
    return g.start(name, [f], label=name)


def test_kill_9_of_the_tension_loop_stops_the_motors_and_a_restart_resumes(graph):
    g, probe, work = graph
    _watching(probe)
    t_kill = _kill(g, 'tension_loop')
    t_zero, v_kill = _assert_standstill_within(probe, t_kill)
    st = probe.wait_for(lambda: _diag(probe, 'plant_sim', t_kill + 0.05)
                        and _diag(probe, 'plant_sim', t_kill + 0.05)[1] == diag.ERROR, 3.0,
                        'plant watchdog ERROR')
    assert st
    _restart(g, work, 'tension_loop')
    t_re = time.monotonic()
    probe.wait_for(lambda: len([t for t, _ in probe.get(TOPIC_MOTOR_VELOCITY)
                                if t > t_re]) > 50, 30.0, 'commands after restart')
    probe.wait_for(lambda: _diag(probe, 'plant_sim', time.monotonic() - 0.1)
                   and _diag(probe, 'plant_sim', time.monotonic() - 1.5)[1] != diag.ERROR,
                   5.0, 'plant watchdog cleared')
    print(f'tension_loop kill -9 -> cables at rest after {_ms(t_zero)} '
          f'({v_kill * 1e3:.1f} mm/s at the kill)')


def test_kill_9_of_the_recorder_leaves_a_readable_bag_and_a_restart_records_again(graph):
    g, probe, work = graph
    time.sleep(1.0)
    _kill(g, 'recorder')
    bag = work / 'bag1'
    fixed = bag_io.recover(bag)
    counts = bag_io.topic_counts(fixed)
    assert counts.get('/tensegrity/joint_states', 0) > 100, counts
    for n in ('plant_sim', 'mpc_controller', 'tension_loop'):
        assert g.procs[n].poll() is None, n
    g.start('recorder', params={'output': str(work / 'bag2'), 'flush_period': 0.2},
            label='recorder')
    t_re = time.monotonic()
    # Receiving (its 1 Hz diagnostics count what it got), then 3 s more: after a kill -9 the
    # publishers' discovery of the new recorder took from under 1 s to over 5 s here, so a
    # fixed wait from the start (or from its first diagnostics) sometimes recorded nothing.
    probe.wait_for(lambda: (d := _diag(probe, '/tensegrity/recorder', t_re))
                   and int(d[3].get('received', 0)) > 300, 30.0,
                   'the restarted recorder receiving the graph')
    time.sleep(3.0)
    g.stop(['recorder'])
    counts2 = bag_io.topic_counts(work / 'bag2')
    # Records again. (joint_states is best effort: a CPU-starved recorder loses some at the
    # DDS level, which nothing can count; the reliable topics show it kept up otherwise.)
    assert counts2.get('/tensegrity/joint_states', 0) > 10, counts2
    assert counts2.get('/tensegrity/tension_setpoint', 0) > 50, counts2


def test_kill_9_of_the_plant_makes_the_controller_hold_and_a_restart_resumes(graph):
    g, probe, work = graph
    t_kill = _kill(g, 'plant_sim')
    probe.wait_for(lambda: _diag(probe, 'mpc_controller', t_kill)
                   and _diag(probe, 'mpc_controller', t_kill)[1] == diag.ERROR, 4.0,
                   'mpc_controller stale ERROR')
    time.sleep(0.3)
    # Counted, not timed by arrival: a reliable writer keeps its last sample (depth 1) and
    # may repair it to the probe at its next heartbeat, long after it was published; more
    # than that one sample means the node went on publishing.
    for topic in (TOPIC_TENSION_SETPOINT, TOPIC_MOTOR_VELOCITY):
        late = [round(t - t_kill, 3) for t, _ in probe.get(topic) if t > t_kill + 0.2]
        assert len(late) <= 1, f'{topic}: received {late} s after the plant was killed'
    _restart(g, work, 'plant_sim')
    t_re = time.monotonic()
    probe.wait_for(lambda: len([t for t, _ in probe.get(TOPIC_STEP_INFO)
                                if t > t_re]) > 50, 30.0, 'steps after restart')
    info = [m.data for t, m in probe.get(TOPIC_STEP_INFO) if t > t_re]
    assert all(d[4] == 0 for d in info[5:])
    probe.wait_for(lambda: [t for t, _ in probe.get(TOPIC_GROUND_TRUTH) if t > t_re], 15.0,
                   'ground truth from the restarted plant')


def test_kill_9_of_the_controller_stops_the_motors_and_a_restart_resumes(graph):
    g, probe, work = graph
    _watching(probe)
    t_kill = _kill(g, 'mpc_controller')
    t_zero, v_kill = _assert_standstill_within(probe, t_kill)
    # The chain that stops the motors: the tension loop's set-point timeout, then the
    # plant's watchdog (both long reported by now: the standstill wait is 3 s).
    for node, what in (('tension_loop', 'set-point timeout'), ('plant_sim', 'watchdog')):
        probe.wait_for(lambda node=node: (d := _diag(probe, node, t_kill + 0.05))
                       and d[1] == diag.ERROR, 3.0, f'{node} {what} ERROR')
    f = write_params_file(work / 'mpc_restart.yaml', 'mpc_controller', None,
                          {'mode': 'tracking'})
    g.start('mpc_controller', [f], label='mpc_controller')
    t_re = time.monotonic()
    probe.wait_for(lambda: len([t for t, _ in probe.get(TOPIC_MOTOR_VELOCITY)
                                if t > t_re]) > 50, 40.0, 'commands after restart')
    sp = np.array([m.data for t, m in probe.get(TOPIC_TENSION_SETPOINT) if t > t_re])
    assert np.all((sp >= 4.0) & (sp <= 10.0))
    print(f'mpc_controller kill -9 -> cables at rest after {_ms(t_zero)} '
          f'({v_kill * 1e3:.1f} mm/s at the kill)')
