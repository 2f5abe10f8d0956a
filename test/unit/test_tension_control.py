# SPDX-License-Identifier: Apache-2.0
"""Tension loop on an integrating cable model: step response, anti-windup and limits."""

import math

import numpy as np
import pytest

from tensegrity_mpc.config import load_params
from tensegrity_mpc.control.tension_control import TensionControlConfig, TensionController
from tensegrity_mpc.model import ConfigError

TS = 0.007
K, R = 480.0, 0.01


def cable(cfg, setpoint, n, tau0=(6.0, 6.0), drive_tc=0.005, disturbance=0.0):
    """Run the loop on tau_dot = k R omega + disturbance, drive as a first-order lag."""
    tc = TensionController(cfg, TS)
    tau = np.array(tau0, dtype=float)
    omega = np.zeros(2)
    taus, cmds = [], []
    h = TS / 20
    for k in range(n):
        sp = setpoint(k * TS) if callable(setpoint) else np.asarray(setpoint, dtype=float)
        cmd = tc.step(sp, tau)
        cmds.append(cmd)
        for _ in range(20):
            omega += h / drive_tc * (cmd - omega)
            tau += h * (K * R * omega + disturbance)
        taus.append(tau.copy())
    return np.array(taus), np.array(cmds), tc


def test_shipped_gains_load_and_give_a_fast_loop():
    cfg = TensionControlConfig.from_params(load_params('tension_loop'))
    assert cfg.cable_stiffness == K and cfg.pulley_radius == R
    # Much faster than the paper's ~1 s loop: crossover k R kp of tens of rad/s.
    assert 20.0 <= cfg.bandwidth() <= 60.0


def test_step_response_settles_without_steady_state_error():
    cfg = TensionControlConfig.from_params(load_params('tension_loop'))
    taus, _, _ = cable(cfg, [7.0, 5.0], 200)
    np.testing.assert_allclose(taus[-1], [7.0, 5.0], atol=1e-3)
    # Rise time (10 -> 90 %) of a loop with crossover ~38 rad/s is ~2.2 / 38 s ~ 60 ms.
    rise = taus[:, 0] - 6.0
    t10 = np.argmax(rise >= 0.1) * TS
    t90 = np.argmax(rise >= 0.9) * TS
    assert 0.02 < t90 - t10 < 0.12
    assert np.max(taus[:, 0]) < 7.0 + 0.3     # modest overshoot


def test_integral_action_rejects_a_constant_tension_drift():
    cfg = TensionControlConfig()
    taus, _, tc = cable(cfg, [6.0, 6.0], 400, disturbance=-2.0)
    np.testing.assert_allclose(taus[-1], [6.0, 6.0], atol=1e-3)
    np.testing.assert_allclose(tc.integral, 2.0 / (K * R), rtol=1e-3)


def test_velocity_and_acceleration_limits_hold():
    cfg = TensionControlConfig(max_motor_velocity=5.0, max_motor_acceleration=200.0)
    _, cmds, _ = cable(cfg, [10.0, 4.0], 150)
    assert np.all(np.abs(cmds) <= 5.0 + 1e-12)
    steps = np.diff(np.vstack([np.zeros(2), cmds]), axis=0)
    assert np.all(np.abs(steps) <= 200.0 * TS + 1e-12)
    assert np.any(np.isclose(np.abs(cmds), 5.0))


def test_anti_windup_keeps_the_integrator_bounded_and_the_overshoot_small():
    limited = TensionControlConfig(max_motor_velocity=2.0)
    no_aw = TensionControlConfig(max_motor_velocity=2.0, antiwindup_gain=0.0)
    t_aw, _, tc_aw = cable(limited, [9.5, 4.5], 300)
    t_no, _, _ = cable(no_aw, [9.5, 4.5], 300)
    over_aw = np.max(t_aw[:, 0]) - 9.5
    over_no = np.max(t_no[:, 0]) - 9.5
    assert over_aw < 0.5 * over_no
    assert over_aw < 0.3
    np.testing.assert_allclose(t_aw[-1], [9.5, 4.5], atol=1e-2)


@pytest.mark.parametrize(('sp', 'meas', 'sign'), [
    ([10.0, 6.0], [10.3, 6.0], +1),    # on tau_max, spring above it: may wind, never unwind
    ([6.0, 4.0], [6.0, 3.7], -1),      # on tau_min, spring below it: may unwind, never wind
])
def test_a_set_point_on_a_limit_holds_the_motor_instead_of_servoing_against_the_spring(
        sp, meas, sign):
    i = 0 if sign > 0 else 1
    yielding = TensionController(TensionControlConfig(), TS)
    servo = TensionController(TensionControlConfig(yield_at_limits=False), TS)
    for _ in range(20):
        v_y = yielding.step(sp, meas)
        v_s = servo.step(sp, meas)
    assert sign * v_s[i] < -0.1           # a plain servo pulls the tension back to the limit
    assert v_y[i] == 0.0                  # the yielding loop holds the cable where it is
    assert yielding.integral[i] == 0.0    # and does not wind up meanwhile
    # inside the limits both are the same PI loop
    a, b = (TensionController(TensionControlConfig(yield_at_limits=y), TS) for y in (True, False))
    np.testing.assert_array_equal(a.step([9.0, 5.0], [9.3, 4.7]), b.step([9.0, 5.0], [9.3, 4.7]))


def test_setpoint_feedforward_follows_a_ramp_with_less_lag():
    ramp = lambda t: np.array([6.0 + 2.0 * t, 6.0])  # noqa: E731
    with_ff = TensionControlConfig(feedforward=1.0)
    without = TensionControlConfig(feedforward=0.0)
    t_ff, _, _ = cable(with_ff, ramp, 100)
    t_no, _, _ = cable(without, ramp, 100)
    lag = lambda taus: abs(taus[-1, 0] - ramp(100 * TS)[0])  # noqa: E731
    assert lag(t_ff) < 0.5 * lag(t_no)


def test_non_finite_inputs_stop_the_motors_through_the_acceleration_limit():
    cfg = TensionControlConfig(max_motor_acceleration=100.0)
    tc = TensionController(cfg, TS)
    v = tc.step([10.0, 10.0], [6.0, 6.0])
    assert np.all(v > 0)
    stop = tc.step([math.nan, 10.0], [6.0, 6.0])
    assert np.all(np.abs(stop) <= np.abs(v)) and np.all(np.isfinite(stop))


@pytest.mark.parametrize('kw, field', [
    ({'kp': 0.0}, 'kp'), ({'kp': -1.0}, 'kp'), ({'ki': math.nan}, 'ki'),
    ({'max_motor_velocity': 0.0}, 'max_motor_velocity'),
    ({'max_motor_acceleration': -3.0}, 'max_motor_acceleration'),
    ({'feedforward': 1.5}, 'feedforward'), ({'kp': 'fast'}, 'kp'),
])
def test_bad_gains_fail_naming_the_field(kw, field):
    with pytest.raises(ConfigError, match=f'tension_loop.{field}'):
        TensionControlConfig(**kw)


# --- recovery after a gap (issue 18) ---------------------------------------------------------

def _gap_case(recovery_time):
    """Settle at 6 N, then a measurement 10 periods late with 1.5 N of error left by the gap."""
    cfg = TensionControlConfig(recovery_time=recovery_time)
    tc = TensionController(cfg, TS)
    for k in range(50):
        tc.step([6.0, 6.0], [6.0, 6.0], t=k * TS)
    t_gap = 60 * TS
    first = tc.step([6.0, 6.0], [7.5, 4.5], t=t_gap)
    return tc, first, t_gap


def test_after_a_gap_the_loop_blends_in_instead_of_servoing_the_left_error_at_once():
    _, plain, _ = _gap_case(0.0)        # the loop before issue 18
    # proportional action on what the gap left: kp * 1.5 N = 12 rad/s at once
    assert np.allclose(np.abs(plain), 8.0 * 1.5, rtol=0.05)
    tc, first, t_gap = _gap_case(0.1)
    n = math.ceil(0.1 / TS)
    assert tc.recoveries == 1
    # the set-point starts at the measured tension and moves 1/n of the way per period
    assert np.all(np.abs(first) <= 8.0 * 1.5 / n * 1.01)
    cmds = [first]
    for k in range(1, n + 2):
        cmds.append(tc.step([6.0, 6.0], [7.5, 4.5], t=t_gap + k * TS))
    mags = np.abs(np.array(cmds))[:, 0]
    assert np.all(np.diff(mags[:n]) > 0.0)          # ramps up ...
    assert not tc.recovering                         # ... and servos on the set-point again
    assert mags[-1] >= 8.0 * 1.5                     # (plus the integral meanwhile)


def test_a_regular_stream_never_recovers_and_commands_exactly_as_without_recovery():
    a = TensionController(TensionControlConfig(recovery_time=0.1), TS)
    b = TensionController(TensionControlConfig(recovery_time=0.0), TS)
    rng = np.random.default_rng(1)
    for k in range(400):
        # every period, and a few periods missing (no more than recovery_gap_cycles)
        t = k * TS + (3 * TS if k > 200 else 0.0)
        sp = 6.0 + np.sin(k * TS * 3.0) * np.array([2.0, -2.0])
        meas = sp + rng.normal(0.0, 0.2, 2)
        assert np.array_equal(a.step(sp, meas, t=t), b.step(sp, meas, t=t))
    assert a.recoveries == 0


def test_recover_restarts_from_the_measured_tension_and_config_checks_the_new_fields():
    tc = TensionController(TensionControlConfig(), TS)
    tc.step([6.0, 6.0], [6.0, 6.0])
    tc.recover()
    assert tc.recovering
    cmd = tc.step([8.0, 8.0], [6.0, 6.0])
    assert np.all(np.abs(cmd) < 8.0 * 2.0 / 5)      # far less than kp * 2 N
    with pytest.raises(ConfigError, match='recovery_time'):
        TensionControlConfig(recovery_time=-1.0)
    with pytest.raises(ConfigError, match='recovery_gap_cycles'):
        TensionControlConfig(recovery_gap_cycles=0.5)
    shipped = TensionControlConfig.from_params(load_params('tension_loop'))
    assert shipped.recovery_time == 0.1 and shipped.recovery_gap_cycles == 4


def test_a_late_command_is_computed_with_the_gains_divided_by_its_delay():
    plain = TensionController(TensionControlConfig(), TS)
    on_time = TensionController(TensionControlConfig(), TS)
    late = TensionController(TensionControlConfig(), TS)
    third = TensionController(TensionControlConfig(kp=8.0 / 3, ki=80.0 / 3), TS)
    for k in range(20):
        sp, meas = [7.0, 5.0], [6.0 + 0.02 * k, 6.0 - 0.03 * k]
        assert np.array_equal(plain.step(sp, meas), on_time.step(sp, meas, delay_periods=1))
        assert np.allclose(late.step(sp, meas, delay_periods=3), third.step(sp, meas),
                           rtol=1e-12)


def test_a_cable_sagging_far_below_a_lower_limit_set_point_is_wound_in():
    """yield_band_low: at tau_min the loop yields only within the band, then winds in.

    A reading further below is a cable heading for slack. The upper limit still yields
    however far the reading passes it (servoing it back slackened cables under combined
    faults, test_faults_limits.py).
    """
    cfg = TensionControlConfig(yield_band_low=0.2)
    near, far, high = (TensionController(cfg, TS) for _ in range(3))
    for _ in range(10):
        v_near = near.step([4.0, 6.0], [3.9, 6.0])      # 0.1 N below: yields
        v_far = far.step([4.0, 6.0], [3.6, 6.0])        # 0.4 N below: winds in
        v_high = high.step([10.0, 6.0], [10.8, 6.0])    # 0.8 N above the upper limit
    assert v_near[0] == 0.0 and near.integral[0] == 0.0
    assert v_far[0] > 0.5                                # pulls the tension back up
    assert v_high[0] == 0.0                              # the upper limit yields whole
    # default (off): the lower limit yields however far the reading sags, as before
    off = TensionController(TensionControlConfig(), TS)
    assert off.step([4.0, 6.0], [3.0, 6.0])[0] == 0.0
    with pytest.raises(ConfigError):
        TensionControlConfig(yield_band_low=-0.1)




@pytest.mark.parametrize('delay', [2, 4])
def test_a_set_point_toggling_on_and_off_a_limit_does_not_swing_a_late_command(delay):
    # Measured on the graph (issue 18, doc/performance.md "No-RT command spikes"): at 45 deg
    # after starved periods the readings were 10.99 / 3.76 N, beyond the limits, while the
    # MPC's set-points toggled between the limits (10.30 / 3.70, clamped to 10 / 4) and
    # 9.84 / 4.92 from one period to the next. The loop switched between holding and
    # servoing the whole 1.15 N from the reading, with the integrator wound up before the
    # hold: the command swung 0 -> -12.4 -> 0 and 4.6 -> 16.7 -> 9.7 rad/s.
    cfg = TensionControlConfig()
    kp = cfg.kp / delay                      # the gains of a command acting late
    tc = TensionController(cfg, TS)
    for _ in range(30):                      # an integrator wound up winding cable 2 in
        tc.step([8.0, 6.0], [8.0, 5.5], delay_periods=delay)
    assert tc.integral[1] > 1.0
    meas = np.array([10.99, 3.76])
    on, off = np.array([10.0, 4.0]), np.array([9.84, 4.92])
    cmds = np.array([tc.step(on if k % 2 else off, meas, delay_periods=delay)
                     for k in range(12)])
    swing = np.abs(np.diff(cmds, axis=0)).max()
    # the set-point's move inside the limit times the proportional gain: the reading's
    # excursion beyond the limit and the integrator are not released in one step
    bound = kp * np.abs(on - off).max()
    assert swing <= bound + 1e-9, (swing, bound, cmds)
    assert np.abs(cmds).max() <= bound + 1e-9
    # on time the loop still servoes a reading beyond a limit from the reading (issue 15)
    on_time = TensionController(cfg, TS)
    assert on_time.step(off, meas)[0] == pytest.approx(cfg.kp * (off[0] - meas[0]), rel=0.02)


@pytest.mark.parametrize('seed', range(3))
def test_a_late_command_beyond_a_limit_is_kp_lipschitz_in_the_set_point(seed):
    # e = min(s - hi, 0) is 1-Lipschitz in s, max(kp e + c, kp e) is kp-Lipschitz in e and
    # the velocity and acceleration limits are 1-Lipschitz: from the same state, one step
    # moves by at most kp |ds| (kp of the late command, cfg.kp / delay).
    rng = np.random.default_rng(seed)
    cfg = TensionControlConfig()
    for _ in range(50):
        meas = np.array([rng.uniform(10.01, 11.5), rng.uniform(2.5, 3.99)])
        # set-points near the limits, a third of them on one (where the hold starts)
        sa, sb = (np.array([10.0 if rng.random() < 0.3 else rng.uniform(9.0, 10.0),
                            4.0 if rng.random() < 0.3 else rng.uniform(4.0, 5.0)])
                  for _ in range(2))
        warm = [rng.uniform(4.5, 9.5, 2) for _ in range(5)]
        a, b = TensionController(cfg, TS), TensionController(cfg, TS)
        for w in warm:                                   # the same integrator in both
            a.step(w, w - 0.3, delay_periods=2)
            b.step(w, w - 0.3, delay_periods=2)
        d = np.abs(a.step(sa, meas, delay_periods=2) - b.step(sb, meas, delay_periods=2))
        assert np.all(d <= cfg.kp / 2 * np.abs(sa - sb) + 1e-9), (d, sa, sb, meas)
