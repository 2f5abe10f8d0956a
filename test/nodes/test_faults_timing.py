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

from tensegrity_mpc.ros import diagnostics as diag
from tensegrity_mpc.ros import messages as msgs
from tensegrity_mpc.ros.names import TOPIC_MOTOR_VELOCITY, TOPIC_TENSION_SETPOINT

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
    assert len(loop.sent[TOPIC_TENSION_SETPOINT]) == 100
    assert len(loop.sent[TOPIC_MOTOR_VELOCITY]) >= 99   # the first sample predates wiring
    level, _, values = loop.diagnostics(loop.mpc)
    assert level == diag.OK and values['fallbacks'] == '0'


def test_stale_measurements_hold_the_motors_then_resume_with_consistent_data(loop):
    loop.run(60)
    # joint_states stop reaching the controller side (sensor path lost, plant alive).
    loop.drop_measurements = True
    n_cmd = len(loop.sent[TOPIC_MOTOR_VELOCITY])
    start = len(loop.applied)
    loop.run(20)
    # Nothing commands the motors any more: the plant's watchdog zeroes them.
    assert len(loop.sent[TOPIC_MOTOR_VELOCITY]) == n_cmd
    zero_after = _first_zero(loop.applied, start)
    assert zero_after is not None and zero_after <= loop.plant._watchdog_cycles
    assert all(not np.any(c) for c in loop.applied[start + zero_after:])
    level, message, _ = loop.diagnostics(loop.plant)
    assert level == diag.ERROR and 'watchdog' in message
    # (No executor here, so the controller's steady-clock stale check never runs: it is
    # measured in real time by the next test.)
    # Samples return: set-points and commands resume, watchdog clears.
    loop.drop_measurements = False
    loop.run(30)
    assert not loop.mpc._stale
    assert len(loop.sent[TOPIC_MOTOR_VELOCITY]) > n_cmd + 25
    assert not loop.plant._watchdog_tripped
    tau = np.array(loop.tau_true)
    assert np.all(tau > 1.0) and np.all(tau < 15.0)
    print(f'stale measurements: motors at zero {zero_after} periods '
          f'({zero_after * TS * 1e3:.0f} ms) after the last sample')


def _timer_period(node, not_s=1.0):
    """Return the period (s) of the node's timer that is not the 1 Hz diagnostics one."""
    periods = [t.timer_period_ns * 1e-9 for t in node.timers]
    (period,) = [p for p in periods if abs(p - not_s) > 1e-9]
    return period


def test_stale_samples_measured_on_the_steady_clock_hold_then_the_plant_stops(ctx):
    """The three nodes on a real executor, the plant's 7 ms steady timer as the clock.

    Mid-motion the samples stop reaching the controller and the tension loop (sensor path
    lost, plant alive). Measured on the steady clock: the controller publishes nothing more,
    declares stale (ERROR) once no sample came for stale_cycles x Ts, checked on its own
    timer, so within (stale_cycles x Ts, stale_cycles x Ts + timer period]; the plant holds
    the last command for watchdog_cycles periods, then commands zero and the cables stop.
    """
    from rclpy.executors import SingleThreadedExecutor
    lp = InProcessLoop(ctx)
    ex = SingleThreadedExecutor(context=ctx)
    for node in (lp.plant, lp.mpc, lp.loop):
        ex.add_node(node)
    setpoint_t, command_t, steps = [], [], []     # steady times (s)
    for pub, times in ((lp.mpc._pub_cmd, setpoint_t), (lp.loop._pub, command_t)):
        def timed(msg, publish=pub.publish, times=times):
            times.append(time.monotonic())
            publish(msg)
        pub.publish = timed
    plant = lp.plant._plant
    step = plant.step

    def timed_step(cmd):
        step(cmd)
        steps.append((time.monotonic(), np.array(cmd, dtype=float),
                      float(np.max(np.abs(plant.true_state[3:5])))))
    plant.step = timed_step
    t_stale = None

    def spin(duration):
        nonlocal t_stale
        end = time.monotonic() + duration
        while (now := time.monotonic()) < end:
            ex.spin_once(timeout_sec=end - now)
            if t_stale is None and lp.mpc._stale:
                t_stale = time.monotonic()
    try:
        # Moving when the samples stop: 90 -> 120 deg over 1 s, cut 0.5 s into it.
        lp.mpc._on_reference(msgs.trajectory_msg([0.0, 1.0], ['theta'],
                                               np.radians([[90.0], [120.0]])))
        spin(0.8)
        assert len(setpoint_t) > 50 and not lp.mpc._stale
        # A slow machine can starve the executor past stale_cycles during the start (CI once
        # did, and the time of that hold, 0.34 s before the cut, was taken for the cut's):
        # time and count only the hold after the cut.
        early_holds = int(lp.diagnostics(lp.mpc)[2]['stale_events'])
        t_stale = None
        lp.drop_measurements = True
        t_drop = time.monotonic()
        lp.plant._tick_gap_max = 0.0
        spin(0.3)
        # How late this executor ran its timers meanwhile (the plant's tick gaps beyond one
        # period): the controller's stale check waits on the same executor, and a starved
        # machine (CI once: the loop's median latency 12 ms, the check 10 ms late) delays it
        # by as much whatever the node does.
        stall = max(0.0, lp.plant._tick_gap_max - lp.plant._ts)
        last_rx = lp.mpc._last_rx
        stale_cycles, ts = lp.mpc._stale_cycles, lp.mpc._ts
        check = _timer_period(lp.mpc)
        # Publishing stops with the samples: the last set-point answers the last sample.
        # (20 ms: a step is ~1 ms, but this thread can be preempted on a loaded CI machine)
        assert last_rx <= t_drop and max(setpoint_t) - last_rx < 0.020
        assert t_stale is not None, 'never declared stale'
        stale_after = t_stale - last_rx
        bound = stale_cycles * ts + check
        margin = 0.020 + stall      # the executor's own latency on a loaded machine
        assert stale_cycles * ts < stale_after <= bound + margin, (stale_after, bound, stall)
        level, message, values = lp.diagnostics(lp.mpc)
        assert level == diag.ERROR and 'stale' in message
        assert int(values['stale_events']) == early_holds + 1
        # The plant: the last command held for watchdog_cycles periods, then zero.
        last_cmd = max(command_t)
        assert last_cmd - last_rx < 0.020
        zero = [(t, v) for t, c, v in steps if t > last_cmd and not np.any(c)]
        assert zero, 'the plant never commanded zero'
        zero_after = zero[0][0] - last_cmd
        wd = lp.plant._watchdog_cycles
        assert zero_after <= (wd + 1) * ts + margin, zero_after
        assert all(not np.any(c) for t, c, _ in steps if t >= zero[0][0])
        # The cables at rest (truth < 1 mm/s) from then on.
        moving = [t for t, c, v in steps if t > last_cmd and v >= 1e-3]
        speed_at_cut = max(v for t, c, v in steps if t <= last_cmd)
        rest_after = (max(moving) - last_cmd + ts) if moving else 0.0
        assert rest_after <= zero_after + 0.05, (rest_after, zero_after)
        level, message, _ = lp.diagnostics(lp.plant)
        assert level == diag.ERROR and 'watchdog' in message
        # Samples return: two in rhythm restart the controller, the watchdog clears.
        lp.drop_measurements = False
        n = len(setpoint_t)
        spin(0.3)
        # resumed and stepping (43 periods; a starved executor runs fewer of them)
        assert not lp.mpc._stale and len(setpoint_t) > n + 10, (len(setpoint_t) - n, stall)
        assert not lp.plant._watchdog_tripped
        print(f'stale samples (steady clock): {early_holds} hold(s) before the cut; '
              f'controller stale {stale_after * 1e3:.1f} ms after '
              f'the last sample (bound {stale_cycles} x {ts * 1e3:.0f} + {check * 1e3:.0f} ms '
              f'timer = {bound * 1e3:.0f} ms); plant zero command {zero_after * 1e3:.1f} ms '
              f'after the last command (watchdog {wd} periods), cables at rest (< 1 mm/s, '
              f'{speed_at_cut * 1e3:.1f} mm/s at the cut) {rest_after * 1e3:.0f} ms after it')
    finally:
        ex.shutdown()
        lp.destroy()


def test_after_a_stale_hold_a_lone_sample_does_not_restart_the_controller(ctx):
    from tensegrity_mpc.nodes.mpc_controller import MPCController
    node = MPCController(context=ctx)
    sent = []
    node._pub_cmd.publish = lambda m: sent.append(list(m.data))
    js = msgs.joint_state_msg
    try:
        for k in range(5):
            node._on_measurement(js(1.0 + k * TS, math.pi / 2, [0, 0], 0, [0, 0], [6, 6]))
        # as if 10 s passed without a sample (the stale check and the stamp gate both read
        # the steady clock)
        node._last_rx = time.monotonic() - 10.0
        node._stamps._steady -= 10.0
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
    assert level == diag.ERROR and 'set-point' in message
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
    assert level == diag.ERROR and values['watchdog_tripped'] == 'True'
