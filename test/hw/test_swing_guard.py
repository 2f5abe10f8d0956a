# SPDX-License-Identifier: Apache-2.0
"""The actuator-side swing guard (tensegrity_hw.safety.SwingGuard) against independent physics.

* the closed-form turning points and tension extremes against an integration of the locked
  mechanism with the model's own tension map (``model.cable_tensions``, eq. 2) and torque;
* its tension map against ``model.cable_tensions`` and its slope against finite differences;
* the drive motion it assumes against a numerical integration of the velocity profile;
* the angle rule of TensionGuard against the equilibrium of eq. (4);
* the hardware side: SafetyMonitor applies it, hw.yaml switches it on, and on the emulated
  rig a rogue winding one cable in and paying the other out no longer slackens a cable.
"""

import math
import time
import uuid

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from tensegrity_hw.safety import (
    SafetyLimits,
    SafetyMonitor,
    SwingGuard,
    SwingState,
    TensionGuard,
    TripReason,
)
from tensegrity_mpc import model as M

P = M.MechanismParams()
TS = 0.007
WIDE = {'tau_min': 0.0, 'tau_max': 100.0, 'theta_min': 0.01, 'theta_max': math.pi - 0.01}


def _locked_swing(rho, theta0, rate0, t_end=0.3):
    """Integrate J theta'' = W(theta) tau(rho, theta) with rho held (no damping)."""
    def rhs(t, y):
        tau = M.cable_tensions(P, rho, y[0], slack=True)
        return [y[1], M.cable_torque(P, tau, y[0]) / P.J]
    sol = solve_ivp(rhs, (0.0, t_end), [theta0, rate0], max_step=2e-4, rtol=1e-10,
                    atol=1e-12, dense_output=True)
    th = sol.y[0]
    tau = np.array([M.cable_tensions(P, rho, x, slack=True) for x in th])
    return sol, th, tau


def _states(n, seed):
    rng = np.random.default_rng(seed)
    for _ in range(n):
        th = rng.uniform(math.radians(50.0), math.radians(130.0))
        lam = rng.uniform(140.0, 200.0)
        rho = M.rho_for_tensions(P, th, M.tensions_for_lambda(P, th, lam))
        rho = rho + rng.uniform(-1.5e-3, 1.5e-3, 2)
        yield rho, th, rng.uniform(-4.0, 4.0)


@pytest.mark.parametrize('seed', range(4))
def test_turning_points_and_tension_extremes_match_the_integrated_locked_mechanism(seed):
    g = SwingGuard.for_mechanism(P, TS, **WIDE)
    for rho, th, rate in _states(5, seed):
        tau0 = M.cable_tensions(P, rho, th)
        _, ths, tau = _locked_swing(rho, th, rate)
        assert tau.min() > 0.5                  # both cables taut: eq. (3) holds throughout
        lo, hi = g.swing(SwingState(tau0, th, rate))
        assert lo == pytest.approx(ths.min(), abs=1e-5)
        assert hi == pytest.approx(ths.max(), abs=1e-5)
        t1_min, t2_max = g.tensions_at(SwingState(tau0, th, rate), hi)
        t1_max, t2_min = g.tensions_at(SwingState(tau0, th, rate), lo)
        assert [t1_min, t1_max] == pytest.approx([tau[:, 0].min(), tau[:, 0].max()], abs=1e-3)
        assert [t2_min, t2_max] == pytest.approx([tau[:, 1].min(), tau[:, 1].max()], abs=1e-3)


def test_margin_from_the_encoders_backward_difference_predicts_the_lowest_tension():
    """The rate fed in is (theta(0) - theta(-Ts)) / Ts, as plant_sim and the rig measure it."""
    g = SwingGuard.for_mechanism(P, TS, tau_min=0.0, tau_max=100.0, theta_min=0.01,
                                 theta_max=math.pi - 0.01)
    worst = 0.0
    for rho, th, rate in _states(12, 7):
        def rhs(t, y, rho=rho):
            tau = M.cable_tensions(P, rho, y[0], slack=True)
            return [y[1], M.cable_torque(P, tau, y[0]) / P.J]
        back = solve_ivp(rhs, (0.0, -TS), [th, rate], rtol=1e-10, atol=1e-12)
        measured_rate = (th - back.y[0, -1]) / TS
        _, _, tau = _locked_swing(rho, th, rate)
        s = SwingState(M.cable_tensions(P, rho, th), th, measured_rate)
        worst = max(worst, abs(g.margin(s) - tau.min()))
    # Half a period of constant acceleration: the error is the change of the acceleration.
    assert worst < 0.05, worst


def test_the_tension_map_is_eq_2_and_its_slope_matches_finite_differences():
    g = SwingGuard.for_mechanism(P, TS)
    rng = np.random.default_rng(3)
    for _ in range(20):
        th, th1 = rng.uniform(0.5, 2.6, 2)
        rho = rng.uniform(0.0, 0.02, 2)
        shift = rng.uniform(-2e-3, 2e-3, 2)
        s = SwingState(M.cable_tensions(P, rho, th), th, 0.0)
        assert g.tensions_at(s, th1, shift) == pytest.approx(
            M.cable_tensions(P, rho + shift, th1), abs=1e-9)
        h = 1e-6
        fd = (np.array(g.tensions_at(s, th1 + h)) - g.tensions_at(s, th1 - h)) / (2 * h)
        fd_model = (M.cable_tensions(P, rho, th1 + h) - M.cable_tensions(P, rho, th1 - h)) / (
            2 * h)
        assert fd == pytest.approx(fd_model, rel=1e-6)
        # With the cables held, dtau/dtheta = k L [-sin, cos](theta / 2).
        assert fd == pytest.approx(P.k * P.L * np.array([-math.sin(th1 / 2),
                                                         math.cos(th1 / 2)]), rel=1e-6)


@pytest.mark.parametrize('w, v', [(0.0, 30.0), (30.0, -30.0), (-12.0, 5.0), (4.0, 4.5),
                                  (25.0, 0.0)])
def test_cable_shift_is_the_integral_of_the_rate_limited_velocity_then_braking(w, v):
    a = 600.0
    g = SwingGuard.for_mechanism(P, TS, deceleration=a)
    dt = 1e-6
    vel, dist, t = w, w * 0.004, 0.0
    while t < TS:                        # follow the command at a, to the end of the period
        vel += max(-a * dt, min(a * dt, v - vel))
        dist += vel * dt
        t += dt
    while abs(vel) > a * dt:             # then brake to rest
        vel -= math.copysign(a * dt, vel)
        dist += vel * dt
    s = SwingState((6.0, 6.0), math.pi / 2, 0.0, (w, -w), 0.004)     # a 4 ms old sample
    got = g.cable_shift(s, (v, -v))
    assert got[0] == pytest.approx(P.R * dist, abs=P.R * 2e-3)
    assert got[1] == pytest.approx(-P.R * dist, abs=P.R * 2e-3)


def test_cable_shift_follows_the_command_already_sent_during_the_delay():
    a, delay = 600.0, 0.007
    g = SwingGuard.for_mechanism(P, TS, deceleration=a)
    # From rest, 30 rad/s sent last cycle, hold now: 4.2 rad/s after the delay, then braking.
    s = SwingState((6.0, 6.0), math.pi / 2, 0.0, (0.0, 0.0), delay, (30.0, 0.0))
    w1 = a * delay
    expect = 0.5 * w1 * delay + w1 * w1 / (2 * a)      # ramp up, then down to rest
    assert g.cable_shift(s, (0.0, 0.0))[0] == pytest.approx(P.R * expect, rel=1e-9)
    assert g.cable_shift(s, (0.0, 0.0))[1] == 0.0
    # Held for two periods (a late next cycle): the ramp goes on for 2 Ts.
    g2 = SwingGuard.for_mechanism(P, TS, deceleration=a, hold_periods=2)
    w2 = a * (delay + 2 * TS)
    expect = 0.5 * w2 * (delay + 2 * TS) + w2 * w2 / (2 * a)
    assert g2.cable_shift(s, (30.0, 0.0))[0] == pytest.approx(P.R * expect, rel=1e-9)


def test_at_rest_in_equilibrium_the_margin_is_the_distance_to_the_band():
    g = SwingGuard.for_mechanism(P, TS, tau_min=1.0, tau_max=13.0,
                                 theta_min=math.radians(40.0), theta_max=math.radians(140.0))
    th = math.radians(80.0)
    tau = M.tensions_for_lambda(P, th, 150.0)
    m = g.margin(SwingState(tau, th, 0.0))
    assert m == pytest.approx(min(tau.min() - 1.0, 13.0 - tau.max()), abs=1e-9)
    assert g.margin(SwingState(tau, math.nan, 0.0)) == -math.inf
    assert g.margin(SwingState((math.inf, 6.0), th, 0.0)) == -math.inf


def test_limit_keeps_safe_commands_scales_unsafe_ones_and_recovers_when_holding_is_unsafe():
    g = SwingGuard.for_mechanism(P, TS, tau_min=1.0, tau_max=13.0)
    th = math.pi / 2
    tau = M.tensions_for_lambda(P, th, 170.0)
    s = SwingState(tau, th, 0.0)
    assert g.limit([3.0, -2.0], s) == ([3.0, -2.0], False)
    assert g.limit([30.0, -30.0], s) == ([30.0, -30.0], False)      # from rest: harmless
    # The motors already winding one in and paying the other out at 20 rad/s: going on at
    # the clamp would, with the braking after, slacken cable 2; holding would not.
    s = SwingState(tau, th, 0.0, (20.0, -20.0))
    assert g.margin(s, (30.0, -30.0)) < 0.0 <= g.margin(s)
    out, limited = g.limit([30.0, -30.0], s)
    assert limited and out[0] == pytest.approx(-out[1]) and 0.0 < out[0] < 30.0
    assert g.margin(s, out) == pytest.approx(0.0, abs=0.02)
    # Already swinging out of the band (fast, towards pi): the best command of the box.
    fast = SwingState(tau, th, 20.0)
    assert g.margin(fast) < 0.0
    box = [(-30.0, 30.0), (-30.0, 30.0)]
    out, limited = g.limit([0.0, 0.0], fast, box)
    assert limited and g.margin(fast, out) > g.margin(fast)
    assert all(lo <= v <= hi for v, (lo, hi) in zip(out, box, strict=True))
    # Cable 1 slackens at the top of that swing: the choice winds it in.
    assert out[0] > 0.0


def test_tension_guard_angle_rule_refuses_the_motions_eq_4_says_turn_further_out():
    th = math.radians(90.0)
    rho = M.rho_for_tensions(P, th, np.array([6.0, 6.0]))
    up1 = M.equilibrium_angle(P, rho + [1e-3, 0.0]) - M.equilibrium_angle(P, rho)
    up2 = M.equilibrium_angle(P, rho + [0.0, -1e-3]) - M.equilibrium_angle(P, rho)
    assert up1 > 0.0 and up2 > 0.0      # winding 1 in, paying 2 out: theta up
    g = TensionGuard()
    high, low = math.radians(155.0), math.radians(25.0)
    assert g.limit([5.0, -5.0], [8.0, 8.0], high) == ([0.0, 0.0], True)
    assert g.limit([-5.0, 5.0], [8.0, 8.0], high) == ([-5.0, 5.0], False)
    assert g.limit([-5.0, 5.0], [8.0, 8.0], low) == ([0.0, 0.0], True)
    assert g.limit([5.0, -5.0], [8.0, 8.0], low) == ([5.0, -5.0], False)


@pytest.mark.parametrize('kw, word', [
    ({'tau_min': 5.0, 'tau_max': 4.0}, 'tau_min'), ({'deceleration': 0.0}, 'deceleration'),
    ({'theta_max': 4.0}, 'theta_max'), ({'hold_periods': 0}, 'hold_periods'),
    ({'tau_max': math.nan}, 'tau_max'),
])
def test_swing_guard_refuses_bad_values(kw, word):
    with pytest.raises(ValueError, match=word):
        SwingGuard.for_mechanism(P, TS, **kw)
    with pytest.raises(ValueError, match='sample_time'):
        SwingGuard(P.k, P.L, P.J, P.R, 0.0)


@pytest.mark.parametrize('kw, word', [
    ({'swing_guard': 1}, 'swing_guard'), ({'swing_tau_min': 16.0}, 'swing_tau_min'),
    ({'swing_theta_min': 0.0}, 'swing_theta_min'),
    ({'swing_deceleration': -5.0}, 'swing_deceleration'),
    ({'swing_tau_max': math.inf}, 'swing_tau_max'),
    ({'swing_hold_cycles': 1.5}, 'swing_hold_cycles'),
])
def test_safety_limits_refuse_bad_swing_values(kw, word):
    with pytest.raises(ValueError, match=word):
        SafetyLimits(**kw)


def test_safety_monitor_applies_the_swing_guard_after_the_clamp():
    lim = SafetyLimits(swing_guard=True)
    mon = SafetyMonitor(lim, lim.swing(P, TS))
    th = math.pi / 2
    # Sampled a cycle ago, the drives winding 1 in and paying 2 out at 10 rad/s, 30 sent.
    s = SwingState(tuple(M.tensions_for_lambda(P, th, 170.0)), th, 0.0, (10.0, -10.0), TS,
                   (30.0, -30.0))
    v = mon.command((1e6, -1e6), 0, s)
    assert mon.clamped > 0 and mon.swing_limited == 1
    assert 0.0 < v[0] < lim.max_velocity and v[1] == pytest.approx(-v[0])
    rest = SwingState(s.tau, th, 0.0)
    assert mon.command((2.0, -2.0), 0, rest) == (2.0, -2.0)     # a normal command
    assert mon.command((1e6, -1e6), 0) == (30.0, -30.0)         # no sample yet: clamp only
    assert SafetyMonitor(SafetyLimits()).swing is None          # off unless asked for
    assert SafetyLimits().swing(P, TS) is None


def test_hw_yaml_switches_the_swing_guard_on_around_the_feasible_range():
    from tensegrity_hw.hw_interface import default_params
    from tensegrity_hw.rig import RigConfig
    cfg = RigConfig.from_params(default_params())
    lo, hi = M.feasible_angle_range(M.TensionLimits())
    assert cfg.limits.swing_guard
    assert cfg.limits.swing_tau_min > cfg.limits.tau_slack
    assert cfg.limits.swing_tau_max < cfg.limits.tau_overload
    assert cfg.limits.swing_theta_min == pytest.approx(lo - math.radians(3.0), abs=1e-3)
    assert cfg.limits.swing_theta_max == pytest.approx(hi + math.radians(3.0), abs=1e-3)
    g = cfg.limits.swing(cfg.mechanism, cfg.sync_period)
    assert g.sample_time == cfg.sync_period and g.hold_periods == 2


def _emulated_rogue(swing: bool):
    from test_hw_rig import Bench
    b = Bench(f'swing-{uuid.uuid4().hex[:8]}', limits=SafetyLimits(swing_guard=swing))
    tau = []
    plant = b.emu.plant
    step = plant.step

    def recorded(cmd):
        step(cmd)
        tau.append(tuple(plant.true_tensions))
    plant.step = recorded
    try:
        b.rig.configure()
        b.rig.activate()
        end = time.monotonic() + 0.6
        while time.monotonic() < end and b.rig.safety.trip is None:
            b.rig.set_command((1e3, -1e3))         # wind cable 1 in, pay cable 2 out
            time.sleep(0.002)
        return np.array(tau), b.rig.safety
    finally:
        b.close()


def test_on_the_emulated_rig_the_swing_guard_stops_a_rogue_before_a_cable_goes_slack():
    tau, safety = _emulated_rogue(True)
    print(f'\nrig, swing guard on: true tensions [{tau.min():.2f}, {tau.max():.2f}] N, '
          f'{safety.swing_limited} limited, trip {safety.trip}')
    assert safety.swing_limited > 0
    # Usually at the band's 3 N without a trip. On a loaded machine the emulated devices
    # can miss SYNCs (a stale-data trip ends the run) and the PC's cycle jitters, so the
    # slack trip (1 N, measured) stays the last line: the cable is never slack either way.
    assert tau.min() > 0.2 and tau.max() < safety.limits.tau_overload
    assert safety.trip is None or safety.trip.reason not in (TripReason.OVERLOAD,
                                                             TripReason.ANGLE_RANGE)


def test_on_the_emulated_rig_without_the_swing_guard_only_the_slack_trip_is_left():
    tau, safety = _emulated_rogue(False)
    print(f'\nrig, swing guard off: true tensions [{tau.min():.2f}, {tau.max():.2f}] N, '
          f'trip {safety.trip}')
    assert safety.trip is not None
    if safety.trip.reason not in (TripReason.SLACK, TripReason.ANGLE_RANGE):
        pytest.skip(f'the loaded machine tripped the emulated rig first: {safety.trip}')
    assert tau.min() < 0.2           # the trip comes when the cable is already slack


def test_plant_sim_swing_parameters_are_cross_checked_and_switch_the_guard():
    import rclpy
    from rclpy.context import Context
    from rclpy.parameter import Parameter

    from tensegrity_sim.plant_sim import PlantSim
    ctx = Context()
    rclpy.init(context=ctx, args=['--ros-args', '-r', '__ns:=/swing_guard'])
    try:
        node = PlantSim(context=ctx)
        try:
            g0, s0 = node._guard, node._swing
            assert s0 is not None and s0.theta_max == pytest.approx(
                M.feasible_angle_range(M.TensionLimits())[1] + math.radians(3.0))
            res = node.set_parameters([Parameter('tension_guard.swing_tau_min', value=20.0)])[0]
            assert not res.successful and 'tau_min' in res.reason, res.reason
            assert (node._guard, node._swing) == (g0, s0)
            def switch(on):
                return node.set_parameters([Parameter('tension_guard.swing', value=on)])[0]
            assert switch(False).successful and node._swing is None and node._guard == g0
            assert switch(True).successful and node._swing == s0
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)
