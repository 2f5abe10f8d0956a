# SPDX-License-Identifier: Apache-2.0
"""Fault suite, timing: stale measurements and silent controllers end in zero motor velocity.

The three nodes in one process (graph_probe.InProcessLoop: plant_sim, mpc_controller,
tension_loop wired by direct calls, one plant period per tick), so the reaction is counted
in periods, deterministically. The real-time numbers (ms from a kill to standstill) come from
the multi-process runs in test_faults_graph.py and test_graph_sim.py.
"""

import math
import time

from graph_probe import InProcessLoop
import numpy as np
import pytest
import rclpy
from rclpy.context import Context

from tensegrity_mpc import ros_io as io

TS = 0.007


@pytest.fixture
def ctx():
    c = Context()
    rclpy.init(context=c, args=['--ros-args', '-r', '__ns:=/faults_timing'])
    yield c
    rclpy.try_shutdown(context=c)


@pytest.fixture
def loop(ctx):
    lp = InProcessLoop(ctx)
    yield lp
    lp.destroy()


def _first_zero(applied, start):
    """Index (periods after ``start``) of the first applied command that is exactly zero."""
    for i, c in enumerate(applied[start:]):
        if not np.any(c):
            return i
    return None


def test_the_loop_runs_in_process_and_commands_the_plant(loop):
    loop.run(100)
    assert len(loop.sent[io.TOPIC_TENSION_SETPOINT]) == 100
    assert len(loop.sent[io.TOPIC_MOTOR_VELOCITY]) >= 99   # the first sample predates wiring
    level, _, values = loop.diagnostics(loop.mpc)
    assert level == io.OK and values['fallbacks'] == '0'


def test_stale_measurements_hold_the_motors_then_resume_with_consistent_data(loop):
    loop.run(60)
    # joint_states stop reaching the controller side (sensor path lost, plant alive).
    loop.drop_measurements = True
    n_cmd = len(loop.sent[io.TOPIC_MOTOR_VELOCITY])
    start = len(loop.applied)
    loop.run(20)
    # Nothing commands the motors any more: the plant's watchdog zeroes them.
    assert len(loop.sent[io.TOPIC_MOTOR_VELOCITY]) == n_cmd
    zero_after = _first_zero(loop.applied, start)
    assert zero_after is not None and zero_after <= loop.plant._watchdog_cycles
    assert all(not np.any(c) for c in loop.applied[start + zero_after:])
    level, message, _ = loop.diagnostics(loop.plant)
    assert level == io.ERROR and 'watchdog' in message
    # The controller's own stale check (steady clock): ERROR, holding.
    loop.mpc._last_rx = time.monotonic() - 1.0
    loop.mpc._check_stale()
    level, message, values = loop.diagnostics(loop.mpc)
    assert level == io.ERROR and 'stale' in message and values['stale_events'] == '1'
    # Samples return: estimator restarted, set-points and commands resume, watchdog clears.
    loop.drop_measurements = False
    loop.run(30)
    assert not loop.mpc._stale
    assert len(loop.sent[io.TOPIC_MOTOR_VELOCITY]) > n_cmd + 25
    assert not loop.plant._watchdog_tripped
    tau = np.array(loop.tau_true)
    assert np.all(tau > 1.0) and np.all(tau < 15.0)
    print(f'stale measurements: motors at zero {zero_after} periods '
          f'({zero_after * TS * 1e3:.0f} ms) after the last sample')


def test_after_a_stale_hold_a_lone_sample_does_not_restart_the_controller(ctx):
    from tensegrity_mpc.mpc_controller import MPCController
    node = MPCController(context=ctx)
    sent = []
    node._pub_cmd.publish = lambda m: sent.append(list(m.data))
    js = io.joint_state_msg
    try:
        for k in range(5):
            node._on_measurement(js(1.0 + k * TS, math.pi / 2, [0, 0], 0, [0, 0], [6, 6]))
        node._last_rx = time.monotonic() - 1.0
        node._check_stale()
        assert node._stale
        n = len(sent)
        # One stray sample 10 s later (a delayed packet, a clock jump): not consistent yet.
        node._on_measurement(js(11.0, math.pi / 2, [0, 0], 0, [0, 0], [6, 6]))
        assert len(sent) == n, 'resumed on a single sample'
        # The next one a period later: consistent, resume.
        node._on_measurement(js(11.0 + TS, math.pi / 2, [0, 0], 0, [0, 0], [6, 6]))
        assert len(sent) == n + 1 and not node._stale
    finally:
        node.destroy_node()


def test_a_silent_controller_stops_the_motors_within_the_watchdog_bound(loop):
    loop.run(60)
    loop.mpc_enabled = False            # controller dead: no set-points
    start = len(loop.applied)
    loop.run(30)
    # The tension loop stops after setpoint_timeout_cycles, the plant after its watchdog.
    assert loop.loop._stopped
    level, message, _ = loop.diagnostics(loop.loop)
    assert level == io.ERROR and 'set-point' in message
    zero_after = _first_zero(loop.applied, start)
    bound = loop.loop._timeout + loop.plant._watchdog_cycles + 1
    assert zero_after is not None and zero_after <= bound
    assert all(not np.any(c) for c in loop.applied[start + zero_after:])
    # The controller comes back: the inner loop resumes with a reset integrator.
    loop.mpc_enabled = True
    loop.run(30)
    assert not loop.loop._stopped and not loop.plant._watchdog_tripped
    print(f'silent controller: motors at zero {zero_after} periods '
          f'({zero_after * TS * 1e3:.0f} ms) later (bound {bound})')


def test_a_silent_tension_loop_stops_the_motors_within_the_plant_watchdog(loop):
    loop.run(60)
    loop.loop_enabled = False
    loop.plant._cmd_fresh = False      # the command of this period was the last one
    start = len(loop.applied)
    loop.run(15)
    zero_after = _first_zero(loop.applied, start)
    assert zero_after is not None and zero_after <= loop.plant._watchdog_cycles
    level, message, values = loop.diagnostics(loop.plant)
    assert level == io.ERROR and values['watchdog_tripped'] == 'True'
