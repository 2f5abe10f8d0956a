# SPDX-License-Identifier: Apache-2.0
"""Fault suite, limits: tensions stay in their band whatever the controller does.

* Commanded tensions stay within [tau_min, tau_max] and the true cables never go slack under
  the faults of the other modules, injected together into the in-process loop.
* The actuator side enforces velocity and tension limits on its own: a rogue
  ``motor_velocity_command`` publisher (+inf, NaN, huge, bang-bang) against plant_sim
  (TensionGuard + SwingGuard + clamp + watchdog) and against hw_interface's SafetyMonitor.
Extends test_hw_rig.py (clamp, slack/overload trips on the emulated rig); the swing guard's
own tests are in test_swing_guard.py.
"""

import math

from graph_probe import InProcessLoop
import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.parameter import Parameter

from tensegrity_hw.safety import SafetyLimits, SafetyMonitor, TensionGuard
from tensegrity_mpc.control.qp import QPSolution, QPStatus
from tensegrity_mpc.ros import diagnostics as diag
from tensegrity_mpc.ros import messages as msgs


@pytest.fixture
def ctx():
    c = Context()
    rclpy.init(context=c, args=['--ros-args', '-r', '__ns:=/faults_limits'])
    yield c
    rclpy.try_shutdown(context=c)


def _combined_faults_run(ctx, seed=8, plant_overrides=(), formulation='torque'):
    mpc_overrides = [Parameter('formulation', value=formulation)]
    lp = InProcessLoop(ctx, plant_overrides=plant_overrides, mpc_overrides=mpc_overrides)
    velocity = formulation == 'velocity'
    # What the controller published, copied: it fills and publishes one reused message
    # (msgs.ArrayMsg), so the messages kept in lp.sent all show its last value.
    outputs = []
    forward = lp.mpc._pub_cmd.publish
    if velocity:
        # The velocity MPC commands the motors itself; the graph then runs no tension loop
        # (graph_runner), so its rogue set-points below have nobody to reach.
        lp.loop_enabled = False
        forward = lp.plant._on_command

    def record(msg):
        outputs.append(np.array(msg.data, dtype=float))
        forward(msg)
    lp.mpc._pub_cmd.publish = record
    rng = np.random.default_rng(seed)
    qp = lp.mpc._qp = lp.mpc._mpc._qp
    real_solve = qp.solve

    def flaky_solve(*a, **kw):
        # The solver runs (and keeps the matrices it was given, as one that ran out of
        # iterations would); only its answer is replaced.
        sol = real_solve(*a, **kw)
        if rng.random() < 0.2:
            return QPSolution(np.full(qp.n, np.nan), np.zeros(qp.n_in),
                              QPStatus.MAX_ITER, 200)
        return sol
    qp.solve = flaky_solve
    lp.mpc._on_reference(msgs.trajectory_msg(
        [0.0, 0.5, 1.0, 1.5, 2.0], ['theta'],
        np.radians([[90.0], [130.0], [170.0], [20.0], [90.0]])))   # partly infeasible

    def faults(k):
        lp.drop_measurements = 100 <= k < 110 or 300 <= k < 303
        if k % 17 == 0:
            bad = msgs.joint_state_msg(0.0, math.nan, [0, 0], 0, [0, 0], [6, 6])
            lp.mpc._on_measurement(bad)
        if k % 23 == 0:
            rogue = msgs.array_msg([rng.uniform(-50, 50), rng.uniform(-50, 50)])
            if not velocity:
                lp.loop._on_setpoint(rogue)
        if 200 <= k < 220:
            lp.plant._plant.set_external_torque(0.05)       # a push on the end effector
        elif k == 220:
            lp.plant._plant.set_external_torque(0.0)
    try:
        lp.run(430, faults)
        # Torque: the tension set-points; velocity: the motor velocity commands.
        sp = np.array(outputs)
        lp.final_theta = float(lp.plant._plant.true_state[2])
        return sp, np.array(lp.tau_true), lp.loop._clamped, lp.mpc._fallbacks, lp
    finally:
        lp.destroy()


def test_commanded_tensions_stay_within_the_limits_under_combined_faults(ctx):
    sp, tau, clamped, fallbacks, _ = _combined_faults_run(ctx)
    assert len(sp) > 380
    assert np.all(np.isfinite(sp))
    # Pushed out of the range the limits hold, the MPC may use recovery_margin more to bring
    # the rig back (issue 15); never more than that.
    from tensegrity_mpc.config import load_params
    m = float(load_params('mpc_controller').get('recovery_margin', 0.0))
    assert np.all((sp >= 4.0 - m - 1e-9) & (sp <= 10.0 + m + 1e-9)), (sp.min(), sp.max())
    # The inner loop only ever tracks clamped set-points (the rogue ones were clamped).
    assert clamped > 0 and fallbacks > 20
    print(f'combined faults: set-points [{sp.min():.2f}, {sp.max():.2f}] N, true '
          f'tensions [{tau.min():.2f}, {tau.max():.2f}] N, {fallbacks} fallbacks')


def test_the_velocity_formulation_commands_stay_within_the_clamp_under_combined_faults(ctx):
    cmd, tau, _, fallbacks, lp = _combined_faults_run(ctx, formulation='velocity')
    vmax = lp.mpc._cfg.velocity.max_motor_velocity
    assert lp.mpc._cfg.formulation == 'velocity'
    assert len(cmd) > 380 and np.all(np.isfinite(cmd))
    assert np.all(np.abs(cmd) <= vmax + 1e-9), np.abs(cmd).max()
    assert fallbacks > 20
    print(f'combined faults, velocity formulation: |commands| <= {np.abs(cmd).max():.1f} '
          f'rad/s (clamp {vmax:g}), true tensions [{tau.min():.2f}, {tau.max():.2f}] N, '
          f'{fallbacks} fallbacks')


VELOCITY_SEEDS = [8, 2, 4, 7]


# Seed 4, torque, used to end 16-48 deg from 90 in 2-3 of 8 runs (an xfail): after the
# reference's dip to 20 deg the rig hovered at the feasible range's edge (42-44 deg), where
# the limits leave no restoring torque. The MPC widened its set-points by recovery_margin
# there, but the tension loop node clamped them back to [4, 10] N; it now lets the margin
# through (tension_loop.recovery_margin, doc/mpc.md). 0 of 16 runs of each seed end off.
@pytest.mark.parametrize('formulation, seed', [('torque', s) for s in (8, 2, 4, 7)]
                         + [('velocity', s) for s in VELOCITY_SEEDS])
def test_the_cables_never_go_slack_under_combined_faults(ctx, formulation, seed):
    """The swing guard keeps the rig where the controller can bring it back from.

    Beyond 136.4 deg no set-point inside [4, 10] N has a restoring torque, so without the
    plant's swing guard the rig stays there (one cable at 2-3 N) until the push slackens a
    cable; with it the rig stays within 3 deg of the range and is back at 90 deg at the end.
    """
    _, tau, _, _, lp = _combined_faults_run(ctx, seed, formulation=formulation)
    print(f'{formulation}, seed {seed}: true tensions [{tau.min():.2f}, {tau.max():.2f}] N, '
          f'final angle {math.degrees(lp.final_theta):.1f} deg, {lp.plant._swing_limited} '
          'swing-limited')
    # The swing guard's band starts at 1 N. The torque runs reach it (seed 8: 1.01 N in one
    # run, 1.74 N in another: the in-process loop is not bitwise repeatable), so they are
    # held to 'not slack'; the velocity runs keep 2.9 N or more and are held to the band.
    floor = 1.0 if formulation == 'velocity' else 0.5
    assert np.all(tau >= floor), f'a cable went slack: min {tau.min():.2f} N'
    assert np.all(tau < 15.0), f'overload: max {tau.max():.2f} N'
    assert lp.plant._swing_limited > 0
    # Not trapped outside the feasible range: the reference ends at 90 deg.
    off = abs(math.degrees(lp.final_theta) - 90.0)
    assert off < 5.0


ROGUES = {
    '+inf': lambda k: [math.inf, math.inf],
    'nan': lambda k: [math.nan, 0.0],
    'huge wind in': lambda k: [1e9, 1e9],
    'huge pay out': lambda k: [-1e9, -1e9],
    'wind one, pay out the other': lambda k: [1e6, -1e6],
    'bang-bang': lambda k: [1e3, -1e3] if (k // 10) % 2 else [-1e3, 1e3],
}


SWINGING = ('wind one, pay out the other', 'bang-bang')


@pytest.mark.parametrize('name', list(ROGUES))
def test_plant_sim_enforces_velocity_and_tension_limits_against_a_rogue_publisher(ctx, name):
    """No controller: only a rogue publisher of motor_velocity_command at 1 kHz-ish.

    Winding one cable in and paying the other out at the clamp moves the equilibrium faster
    than the barely damped end effector follows: it swings past by as much again and, with
    the per-cable band alone, a cable is slack within ~12 samples (the measured tensions
    and angle still inside the band). The swing guard cuts such commands.
    """
    lp = InProcessLoop(ctx)
    lp.mpc_enabled = lp.loop_enabled = False
    rogue = ROGUES[name]
    try:
        def each(k):
            lp.extra_commands = [msgs.array_msg(rogue(k))]
        lp.run(430, each)          # 3 s
        tau = np.array(lp.tau_true)
        applied = np.array(lp.applied)
        vmax = lp.plant._vmax
        assert np.all(np.isfinite(applied)) and np.all(np.abs(applied) <= vmax + 1e-9)
        g = lp.plant._guard
        assert np.all(tau > 0.5), f'{name}: cable slack, min {tau.min():.2f} N'
        assert np.all(tau < g.tau_max + 2.0), f'{name}: overload, max {tau.max():.2f} N'
        level, message, values = lp.diagnostics(lp.plant)
        if name in ('+inf', 'nan'):
            # Dropped: nothing valid ever arrived, the motors never moved.
            assert int(values['dropped_inputs']) == 430 and not np.any(applied)
        else:
            assert int(values['clamped_commands']) > 0
            assert int(values['tension_guard_limited']) + int(values['swing_guard_limited']) > 0
            assert level == diag.WARN and 'tension guard' in message
        if name in SWINGING:
            assert int(values['swing_guard_limited']) > 0
        print(f'rogue {name}: true tensions [{tau.min():.2f}, {tau.max():.2f}] N')
    finally:
        lp.destroy()


def test_tension_guard_only_limits_commands_that_leave_the_band():
    g = TensionGuard(2.0, 15.0, 10.0)
    assert g.limit([5.0, -5.0], [8.0, 8.0]) == ([5.0, -5.0], False)     # normal operation
    out, limited = g.limit([100.0, -100.0], [14.0, 3.0])
    assert limited and out == pytest.approx([10.0, -10.0])
    # Beyond the band: no further, back is allowed.
    assert g.limit([100.0, -100.0], [16.0, 1.0])[0] == [0.0, 0.0]
    assert g.limit([-50.0, 50.0], [16.0, 1.0]) == ([-50.0, 50.0], False)
    # Angle below theta_min: paying cable 1 out / winding cable 2 in would turn it further
    # (test_swing_guard checks the directions against eq. 4).
    assert g.limit([-5.0, 5.0], [8.0, 8.0], math.radians(20.0))[0] == [0.0, 0.0]
    assert g.limit([5.0, -5.0], [8.0, 8.0], math.radians(20.0))[0] == [5.0, -5.0]
    assert g.limit([5.0, -5.0], [8.0, 8.0], math.radians(160.0))[0] == [0.0, 0.0]
    assert g.limit([-5.0, 5.0], [8.0, 8.0], math.radians(160.0))[0] == [-5.0, 5.0]
    assert g.limit([1.0, 1.0], [math.nan, 8.0]) == ([0.0, 1.0], True)  # no reading: stop
    with pytest.raises(ValueError, match='tau_min'):
        TensionGuard(10.0, 5.0)
    with pytest.raises(ValueError, match='gain'):
        TensionGuard(gain=math.nan)


@pytest.mark.parametrize('cmd, expect', [
    ((math.inf, 0.0), (0.0, 0.0)), ((math.nan, 1.0), (0.0, 0.0)),
    ((1e9, -1e9), (30.0, -30.0)), ((-math.inf, -math.inf), (0.0, 0.0)),
    ((5.0, -5.0), (5.0, -5.0)),
])
def test_hw_safety_monitor_clamps_and_zeroes_rogue_commands(cmd, expect):
    mon = SafetyMonitor(SafetyLimits())
    assert mon.command(cmd, 0) == expect
    assert mon.command(cmd, mon.limits.watchdog_cycles + 1) == (0.0, 0.0)    # stale


def test_hw_interface_drops_non_finite_commands(ctx):
    from tensegrity_hw.hw_interface import HwInterface
    node = HwInterface(context=ctx, parameter_overrides=[
        Parameter('emulate_devices', value=False), Parameter('autostart', value=False)])
    try:
        for data in ([math.inf, 0.0], [math.nan, 1.0], [1.0], []):
            node._on_command(msgs.array_msg(data))
        assert node._drops == 4
    finally:
        node.destroy_node()


def test_the_tension_loop_lets_the_recovery_margin_through_and_clamps_beyond_it(ctx):
    """Set-points may pass the limits by the MPC's recovery_margin.

    The MPC uses it while the end effector is outside the range the limits hold; clamped to
    the bare limits those set-points never reached the drives on the graph.
    """
    from tensegrity_mpc.config import load_params
    from tensegrity_mpc.nodes.tension_loop import TensionLoop
    m = float(load_params('mpc_controller')['recovery_margin'])
    assert m > 0.0
    node = TensionLoop(context=ctx)
    try:
        assert node._tc.cfg.recovery_margin == m
        node._on_setpoint(msgs.array_msg([4.0 - m, 10.0 + m]))
        np.testing.assert_allclose(node._setpoint, [4.0 - m, 10.0 + m])
        assert node._clamped == 0
        node._on_setpoint(msgs.array_msg([4.0 - m - 0.5, 10.0 + m + 0.5]))
        np.testing.assert_allclose(node._setpoint, [4.0 - m, 10.0 + m])
        assert node._clamped == 1
    finally:
        node.destroy_node()
