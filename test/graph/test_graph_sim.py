# SPDX-License-Identifier: Apache-2.0
"""The simulated graph as separate processes over DDS (loopback): rate, modes, faults.

One graph (plant_sim, mpc_controller, tension_loop from their console scripts) serves the
tests of this module in order; the last one kills the controller.
"""

import math
import time

from graph_probe import fresh_domain_id, Probe
import numpy as np
import pytest
from rclpy.parameter import Parameter

from tensegrity_mpc.config import load_params
from tensegrity_mpc.experiments.graph_runner import Graph, SIM_NODES, start_sim_graph
from tensegrity_mpc.nodes import tension_loop
from tensegrity_mpc.ros import diagnostics as diag
from tensegrity_mpc.ros import messages as msgs
from tensegrity_mpc.ros.names import (
    TOPIC_DIAGNOSTICS,
    TOPIC_GROUND_TRUTH,
    TOPIC_JOINT_STATES,
    TOPIC_MODE,
    TOPIC_MOTOR_VELOCITY,
    TOPIC_STEP_INFO,
    TOPIC_STIFFNESS,
    TOPIC_TENSION_SETPOINT,
)

pytestmark = pytest.mark.graph

TS = 0.007


@pytest.fixture(scope='module')
def graph(tmp_path_factory):
    work = tmp_path_factory.mktemp('graph_sim')
    domain = fresh_domain_id()
    g = Graph(work, domain_id=domain)
    probe = None
    try:
        start_sim_graph(g, work, mode='tracking')
        probe = Probe(domain)
        # Up = the controller steps and its parameter services answer.
        probe.wait_count(TOPIC_STEP_INFO, 50, timeout=60.0)
        # DDS discovery of each publisher takes its own time (up to a few s here).
        for topic in (TOPIC_JOINT_STATES, TOPIC_GROUND_TRUTH, TOPIC_MOTOR_VELOCITY):
            probe.wait_count(topic, 20, timeout=30.0)
        probe.wait_for(lambda: all(probe.diagnostics(n) for n in SIM_NODES), 10.0,
                       'diagnostics of every node')
        probe.wait_for(probe.params.services_are_ready, 30.0, 'parameter services')
        yield g, probe
    finally:
        if probe is not None:
            probe.close()
        codes = g.stop()
        print('exit codes', codes)


def _step_stamps(probe):
    return [m.data[0] for _, m in probe.get(TOPIC_STEP_INFO)]


def test_graph_comes_up_and_samples_flow_every_7_ms(graph):
    g, probe = graph
    g.check_alive()
    probe.clear(TOPIC_JOINT_STATES)
    time.sleep(3.0)
    js = probe.get(TOPIC_JOINT_STATES)
    stamps = np.array([msgs.stamp_to_sec(m.header.stamp) for _, m in js])
    rx = np.array([t for t, _ in js])
    assert len(js) > 350
    # The stamps are the sample times: whole periods apart (best effort: a sample lost on a
    # busy machine shows as a gap of two), in order, few lost.
    periods = np.diff(stamps) / TS
    np.testing.assert_allclose(periods, np.round(periods), atol=1e-3)
    assert np.all(np.round(periods) >= 1)
    n_sent = round((stamps[-1] - stamps[0]) / TS) + 1
    assert len(js) >= 0.95 * n_sent
    # The sample clock keeps real time within a few percent: 1 / 7 ms as seen by a receiver.
    # A delivery can only be late, so the least delay of each third of the window is the
    # transport's; a clock that ran slow or fast shows as a trend in it. (The first and last
    # arrival alone are not: one sample delivered 130 ms late by a starved receiver read as a
    # 4 % fast clock on CI's machine.)
    delay = rx - stamps
    thirds = np.array_split(np.arange(len(js)), 3)
    early, late = thirds[0][np.argmin(delay[thirds[0]])], thirds[2][np.argmin(delay[thirds[2]])]
    drift = (delay[late] - delay[early]) / (stamps[late] - stamps[early])
    assert abs(drift) < 0.03, drift


def test_controller_answers_each_sample_with_tensions_inside_the_limits(graph):
    _, probe = graph
    probe.clear()
    time.sleep(1.5)
    sp = np.array([m.data for _, m in probe.get(TOPIC_TENSION_SETPOINT)])
    info = np.array([m.data for _, m in probe.get(TOPIC_STEP_INFO)])
    cmds = probe.get(TOPIC_MOTOR_VELOCITY)
    n_js = len(probe.get(TOPIC_JOINT_STATES))
    # Keep-last-1 inputs: a step that overruns skips a sample; allow some on a busy machine.
    assert len(info) >= 0.6 * n_js and len(cmds) >= 0.6 * n_js
    assert np.all((sp >= 4.0 - 1e-9) & (sp <= 10.0 + 1e-9))
    assert np.all(info[:, 4] == 0), 'MPC fell back'
    assert np.median(info[:, 1]) < TS * 1e3
    k = [m.data for _, m in probe.get(TOPIC_STIFFNESS)]
    assert k and all(0.5 < v < 1.5 for v in k)


def test_every_node_publishes_diagnostics_at_1_hz(graph):
    _, probe = graph
    probe.clear(TOPIC_DIAGNOSTICS)
    time.sleep(2.6)
    for prefix in ('plant_sim', 'mpc_controller', 'tension_loop'):
        st = probe.diagnostics(prefix)
        assert 2 <= len(st) <= 4, prefix
        _, level, message, values = st[-1]
        # WARN is allowed: a late tick on a loaded machine is reported, not hidden.
        assert level in (diag.OK, diag.WARN), (prefix, message, values)
        assert 'dropped_inputs' in values and 'deadline_misses' in values
    mpc = probe.diagnostics('mpc_controller')[-1][3]
    assert mpc['mode'] == 'tracking'
    for key in ('solve_ms_last', 'solve_ms_max', 'iterations'):
        assert key in mpc
    # prepare_ahead as shipped: at SCHED_FIFO the steps take the model made for them after
    # the last one; at normal priority none is prepared
    if mpc['scheduling'] == 'SCHED_FIFO':
        assert int(mpc['prepared_ahead']) >= 0.5 * int(mpc['steps']) > 0, mpc
    else:
        assert int(mpc['prepared_ahead']) == 0, mpc
    assert mpc['prepare_priority_refused'] == '', mpc


def test_mode_switch_through_the_parameter_service_applies_within_one_step(graph):
    _, probe = graph
    assert probe.get(TOPIC_MODE)[-1][1].data == 'tracking'
    last_before = _step_stamps(probe)[-1]
    t_request = time.monotonic()
    res = probe.set_params([Parameter('mode', Parameter.Type.STRING, 'stiffness')])
    round_trip = time.monotonic() - t_request
    assert res[0].successful, res[0].reason
    reply_stamp = _step_stamps(probe)[-1]
    probe.wait_for(lambda: probe.get(TOPIC_MODE)[-1][1].data == 'stiffness', 2.0,
                   'mode topic to say stiffness')
    # The mode is echoed after the step that applied it: the step after the request, or the
    # one in flight while the reply travelled. The probe's view of both stamps can lag by a
    # few samples on a loaded machine (it may handle the reply before queued step_info
    # messages and the mode message after later ones), hence 6 periods, not 2; that the
    # switch lands at the very next step is asserted in-process (test_mpc.py).
    applied_stamp = _step_stamps(probe)[-1]
    assert applied_stamp - reply_stamp <= 6 * TS + 1e-6
    # From the last step before the request: the service's round trip (0.126 s once on a
    # starved VM, against a fixed 0.1 s bound then) and the probe's lag on both ends.
    assert applied_stamp - last_before <= round_trip + 12 * TS, (
        f'{applied_stamp - last_before:.3f} s, service round trip {round_trip:.3f} s')
    # ros2 param get shows the preset's weights now in use.
    got = probe.get_params(['mode', 'q_diag', 'r_diag'])
    assert got['mode'] == 'stiffness'
    preset = load_params('mpc_controller')['presets']['stiffness']
    assert list(got['q_diag']) == pytest.approx([float(v) for v in preset['q_diag']])
    assert list(got['r_diag']) == pytest.approx([float(v) for v in preset['r_diag']])
    # The QP kept running through the switch: no fallback, no stall (a busy machine may
    # skip the odd sample whatever the mode does).
    time.sleep(0.1)
    info = probe.get(TOPIC_STEP_INFO)
    around = [m.data for _, m in info if abs(m.data[0] - applied_stamp) < 0.1]
    assert all(d[4] == 0 for d in around)
    stamps = sorted(d[0] for d in around)
    gaps = [(round(a - applied_stamp, 3), round(b - a, 3))
            for a, b in zip(stamps[:-1], stamps[1:], strict=True) if b - a > 1.5 * TS]
    assert len(stamps) > 10 and max(np.diff(stamps)) < 6 * TS, (
        f'step gaps (s after the switch, gap s): {gaps}')
    res = probe.set_params([Parameter('mode', Parameter.Type.STRING, 'tracking')])
    assert res[0].successful
    probe.wait_for(lambda: probe.get(TOPIC_MODE)[-1][1].data == 'tracking', 2.0,
                   'mode topic to say tracking')


@pytest.mark.parametrize('name, value, words', [
    ('mode', 'fast', ['fast', 'tracking']),
    ('q_diag', [1.0, 1.0, 1.0, 1.0, 1.0], ['q_diag', '6']),
    ('q_diag', [1.0, -1.0, 1.0, 1.0, 1.0, 1.0], ['q_diag', '-1']),
    ('q_diag', [1.0, math.nan, 1.0, 1.0, 1.0, 1.0], ['q_diag', 'finite']),
    ('r_diag', [0.0, 9.0e8], ['r_diag', '> 0']),
    ('horizon_p', 20, ['read-only']),
])
def test_bad_values_are_refused_with_a_reason_and_change_nothing(graph, name, value, words):
    _, probe = graph
    before = probe.get_params(['mode', 'q_diag', 'r_diag'])
    n_steps = len(probe.get(TOPIC_STEP_INFO))
    if isinstance(value, str):
        prm = Parameter(name, Parameter.Type.STRING, value)
    elif isinstance(value, list):
        prm = Parameter(name, Parameter.Type.DOUBLE_ARRAY, value)
    else:
        prm = Parameter(name, Parameter.Type.INTEGER, value)
    res = probe.set_params([prm])[0]
    assert not res.successful
    for w in words:
        assert w in res.reason.lower() or w in res.reason, res.reason
    after = probe.get_params(['mode', 'q_diag', 'r_diag'])
    assert after['mode'] == before['mode']
    assert list(after['q_diag']) == list(before['q_diag'])
    assert list(after['r_diag']) == list(before['r_diag'])
    time.sleep(0.1)
    assert len(probe.get(TOPIC_STEP_INFO)) > n_steps + 5, 'controller stopped stepping'
    assert probe.get(TOPIC_MODE)[-1][1].data == before['mode']


def test_direct_weights_override_the_preset_from_the_next_step(graph):
    _, probe = graph
    q = [1.0e-3, 1.0e-3, 1.0e5, 1.0e-3, 1.0e-3, 20.0]
    res = probe.set_params([Parameter('q_diag', Parameter.Type.DOUBLE_ARRAY, q)])
    assert res[0].successful, res[0].reason
    probe.wait_for(lambda: probe.get(TOPIC_MODE)[-1][1].data == 'custom', 2.0,
                   'mode topic to say custom')
    assert list(probe.get_params(['q_diag'])['q_diag']) == pytest.approx(q)
    res = probe.set_params([Parameter('mode', Parameter.Type.STRING, 'tracking')])
    assert res[0].successful
    probe.wait_for(lambda: probe.get(TOPIC_MODE)[-1][1].data == 'tracking', 2.0,
                   'mode topic to say tracking')


def test_killing_the_controller_stops_the_motors_and_diagnostics_say_so(graph):
    g, probe = graph
    import signal
    probe.clear()
    time.sleep(0.3)
    # Kill only while the probe is current: it runs at normal priority beside SCHED_FIFO
    # nodes, and once it was 0.2 s behind at the kill (a fresh clone's full run): 28 commands
    # published before the kill arrived in a 1 ms-spaced burst after it and were counted.
    deadline = time.monotonic() + 3.0
    while time.monotonic() < deadline:
        now = time.monotonic()
        ts = [t for t, _ in probe.get(TOPIC_MOTOR_VELOCITY) if t > now - 0.1]
        if len(ts) >= 10 and now - ts[-1] < 0.015 and float(np.min(np.diff(ts))) > 0.002:
            break
        time.sleep(0.01)
    g.procs['mpc_controller'].signal(signal.SIGKILL)
    t_kill = time.monotonic()
    g.procs['mpc_controller'].wait(5.0)
    # The tension loop stops commanding a few periods later ...
    probe.wait_for(lambda: probe.diagnostics('tension_loop')
                   and probe.diagnostics('tension_loop')[-1][1] == diag.ERROR, 6.0,
                   'tension_loop diagnostics ERROR')   # 1 Hz diagnostics on a busy machine
    # Counted, not timed by arrival: the probe may get a reliable sample long after it was
    # published (repaired at the writer's next heartbeat), never more than were published.
    # After the kill the loop may close the open period and hold the set-point for
    # setpoint_timeout_cycles measurements; one more each for a set-point and a command
    # already in flight.
    timeout = int(load_params('tension_loop').get(
        'setpoint_timeout_cycles', tension_loop.NODE_DEFAULTS['setpoint_timeout_cycles']))
    # By when each was published, not when the probe took it: a starved probe took a 1-3 ms
    # spaced burst of earlier commands after the kill (30 counted, twice in one day's runs).
    # Its lag at a moment is that of the joint_states it took then (stamped when published).
    wall_to_mono = time.time() - time.monotonic()
    js = probe.get(TOPIC_JOINT_STATES)
    js_rx = np.array([t for t, _ in js])
    js_lag = js_rx - (np.array([msgs.stamp_to_ns(m.header.stamp) for _, m in js]) * 1e-9
                      - wall_to_mono)
    rx = np.array([t for t, _ in probe.get(TOPIC_MOTOR_VELOCITY) if t > t_kill])
    sent = rx - np.interp(rx, js_rx, js_lag) if rx.size else rx
    after = [round(t - t_kill, 3) for t in sent if t > t_kill]
    assert len(after) <= timeout + 3, (
        f'motor commands published {after} s after the kill (received '
        f'{[round(t - t_kill, 3) for t in rx]})')
    # ... and the plant's watchdog stops the motors and says so.
    st = probe.wait_for(
        lambda: [s for s in probe.diagnostics('plant_sim') if s[0] > t_kill
                 and s[1] == diag.ERROR], 6.0, 'plant_sim diagnostics ERROR')
    _, _, message, values = st[-1]
    assert 'watchdog' in message and values['watchdog_tripped'] == 'True'
    # Motors at rest: the cables stop moving (ground truth rho_dot).
    time.sleep(0.3)
    gt = probe.get(TOPIC_GROUND_TRUTH)[-20:]
    rho_dot = np.array([m.velocity[1:] for _, m in gt])
    assert np.max(np.abs(rho_dot)) < 1e-3
    assert g.procs['plant_sim'].poll() is None and g.procs['tension_loop'].poll() is None
