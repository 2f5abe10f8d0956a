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
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from tensegrity_mpc import bag_io
from tensegrity_mpc import ros_io as io
from tensegrity_mpc.config import load_params
from tensegrity_mpc.graph_runner import Graph, start_sim_graph, write_params_file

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
        probe.wait_count(io.TOPIC_STEP_INFO, 50, timeout=60.0)
        for topic in (io.TOPIC_GROUND_TRUTH, io.TOPIC_MOTOR_VELOCITY):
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
    probe.wait_count(io.TOPIC_GROUND_TRUTH, 40, timeout)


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
    gt = [(io.stamp_to_sec(m.header.stamp), m) for _, m in probe.get(io.TOPIC_GROUND_TRUTH)]
    gt = [(t, m) for t, m in sorted(gt, key=lambda e: e[0]) if t > t0_stamp]
    speed = [(t - t0_stamp, max(abs(v) for v in m.velocity[1:])) for t, m in gt]
    for i, (t, _v) in enumerate(speed):
        rest = speed[i:i + 20]
        if len(rest) == 20 and all(v < 1e-3 for _, v in rest):
            return t, speed
    return None, speed


def _assert_standstill_within(probe, t_kill, bound=0.5):
    t_zero, speed = _standstill_time(probe, t_kill)
    moving = [(round(t, 3), f'{v:.1e}') for t, v in speed if v >= 1e-3][-5:]
    assert t_zero is not None and t_zero < bound, (
        f'cables at rest after {t_zero} s (bound {bound} s); the probe got {len(speed)} '
        f'ground-truth samples after the kill, the first stamped '
        f'{speed[0][0] if speed else None} s after it; last moving (s, m/s): {moving}')
    return t_zero


def test_hundreds_of_sets_through_the_service_while_running_are_never_half_applied(graph):
    g, probe, _ = graph
    presets = {m: (list(map(float, w['q_diag'])), list(map(float, w['r_diag'])))
               for m, w in load_params('mpc_controller')['presets'].items()}
    probe.clear()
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
    probe.wait_for(lambda: probe.get(io.TOPIC_MODE)[-1][1].data == 'tracking', 2.0, 'mode')
    info = np.array([m.data for _, m in probe.get(io.TOPIC_STEP_INFO)])
    # The loop kept stepping at its period while the sets went on, never falling back.
    assert np.all(info[:, 4] == 0)
    assert len(info) >= 0.6 * elapsed / TS
    print(f'{200 + 10} sets in {elapsed:.1f} s, {refused + 10} refused; {len(info)} steps '
          f'({len(info) * TS / elapsed:.0%} of the periods)')


def test_a_cpu_hog_and_a_message_flood_degrade_visibly_never_silently(graph):
    g, probe, _ = graph
    hog = subprocess.Popen([sys.executable, '-c',
                            'import time\nt = time.monotonic() + 4.0\n'
                            'while time.monotonic() < t: pass'])
    pub_js = probe.node.create_publisher(JointState, io.TOPIC_JOINT_STATES, io.SENSOR_QOS)
    pub_cmd = probe.node.create_publisher(Float64MultiArray, io.TOPIC_MOTOR_VELOCITY,
                                          io.COMMAND_QOS)
    time.sleep(1.0)                                  # discovery of the new publishers
    before = {n: _diag(probe, n) for n in ('plant_sim', 'mpc_controller', 'tension_loop')}
    probe.clear(io.TOPIC_JOINT_STATES)
    t0 = time.monotonic()
    bad = io.joint_state_msg(0.0, math.pi / 2, [0, 0], 0, [0, 0], [6, 6])
    bad.position = [math.nan, 0.0, 0.0]
    n_flood = 0
    while time.monotonic() - t0 < 3.0:
        for _ in range(20):
            pub_js.publish(bad)
            pub_cmd.publish(io.array_msg([math.nan, math.inf]))
            n_flood += 2
        time.sleep(0.002)
    elapsed = time.monotonic() - t0
    hog.wait(10.0)
    time.sleep(1.2)
    js = [m for t, m in probe.get(io.TOPIC_JOINT_STATES) if t < t0 + elapsed
          and math.isfinite(m.position[0])]
    rate = len(js) / elapsed
    after = {n: _diag(probe, n) for n in ('plant_sim', 'mpc_controller', 'tension_loop')}
    for n in ('mpc_controller', 'tension_loop', 'plant_sim'):
        assert int(after[n][3]['dropped_inputs']) > int(before[n][3]['dropped_inputs']), n
    plant_v = after['plant_sim'][3]
    late = int(plant_v['late_ticks']) - int(before['plant_sim'][3]['late_ticks'])
    misses = int(after['mpc_controller'][3]['deadline_misses']) - int(
        before['mpc_controller'][3]['deadline_misses'])
    # Either the 7 ms clock held, or the slip shows in the counters.
    assert rate >= 0.9 / TS or late > 0 or misses > 0, (rate, late, misses)
    g.check_alive()
    print(f'hog + flood of {n_flood} bad messages in {elapsed:.1f} s: samples at '
          f'{rate * TS:.0%} of 1/7 ms, plant late ticks +{late}, MPC deadline misses '
          f'+{misses}, drops mpc {after["mpc_controller"][3]["dropped_inputs"]}')
    probe.node.destroy_publisher(pub_js)
    probe.node.destroy_publisher(pub_cmd)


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
    t_zero = _assert_standstill_within(probe, t_kill)
    st = probe.wait_for(lambda: _diag(probe, 'plant_sim', t_kill + 0.05)
                        and _diag(probe, 'plant_sim', t_kill + 0.05)[1] == io.ERROR, 3.0,
                        'plant watchdog ERROR')
    assert st
    _restart(g, work, 'tension_loop')
    t_re = time.monotonic()
    probe.wait_for(lambda: len([t for t, _ in probe.get(io.TOPIC_MOTOR_VELOCITY)
                                if t > t_re]) > 50, 30.0, 'commands after restart')
    probe.wait_for(lambda: _diag(probe, 'plant_sim', time.monotonic() - 0.1)
                   and _diag(probe, 'plant_sim', time.monotonic() - 1.5)[1] != io.ERROR,
                   5.0, 'plant watchdog cleared')
    print(f'tension_loop kill -9 -> cables at rest after {t_zero * 1e3:.0f} ms')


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
                   and _diag(probe, 'mpc_controller', t_kill)[1] == io.ERROR, 4.0,
                   'mpc_controller stale ERROR')
    time.sleep(0.3)
    # Counted, not timed by arrival: a reliable writer keeps its last sample (depth 1) and
    # may repair it to the probe at its next heartbeat, long after it was published; more
    # than that one sample means the node went on publishing.
    for topic in (io.TOPIC_TENSION_SETPOINT, io.TOPIC_MOTOR_VELOCITY):
        late = [round(t - t_kill, 3) for t, _ in probe.get(topic) if t > t_kill + 0.2]
        assert len(late) <= 1, f'{topic}: received {late} s after the plant was killed'
    _restart(g, work, 'plant_sim')
    t_re = time.monotonic()
    probe.wait_for(lambda: len([t for t, _ in probe.get(io.TOPIC_STEP_INFO)
                                if t > t_re]) > 50, 30.0, 'steps after restart')
    info = [m.data for t, m in probe.get(io.TOPIC_STEP_INFO) if t > t_re]
    assert all(d[4] == 0 for d in info[5:])
    probe.wait_for(lambda: [t for t, _ in probe.get(io.TOPIC_GROUND_TRUTH) if t > t_re], 15.0,
                   'ground truth from the restarted plant')


def test_kill_9_of_the_controller_stops_the_motors_and_a_restart_resumes(graph):
    g, probe, work = graph
    _watching(probe)
    t_kill = _kill(g, 'mpc_controller')
    t_zero = _assert_standstill_within(probe, t_kill)
    f = write_params_file(work / 'mpc_restart.yaml', 'mpc_controller', None,
                          {'mode': 'tracking'})
    g.start('mpc_controller', [f], label='mpc_controller')
    t_re = time.monotonic()
    probe.wait_for(lambda: len([t for t, _ in probe.get(io.TOPIC_MOTOR_VELOCITY)
                                if t > t_re]) > 50, 40.0, 'commands after restart')
    sp = np.array([m.data for t, m in probe.get(io.TOPIC_TENSION_SETPOINT) if t > t_re])
    assert np.all((sp >= 4.0) & (sp <= 10.0))
    print(f'mpc_controller kill -9 -> cables at rest after {t_zero * 1e3:.0f} ms')
