# SPDX-License-Identifier: Apache-2.0
"""Back into the feasible set: measurement gaps and drives with or without integral action."""

import math

import numpy as np
import pytest

from tensegrity_mpc.analysis import metrics
from tensegrity_mpc.config import load_params
from tensegrity_mpc.experiments.lockstep import build_stack, ClosedLoop, run_lockstep
from tensegrity_mpc.model import MechanismParams
from tensegrity_sim.plant import Plant, PlantConfig

STATIC = 0.225          # deg, one encoder count
BAND = (3.5, 10.5)      # N, measured


def _plant(integral_corner, profile='ideal'):
    params = load_params('plant_sim')
    params['drive'] = dict(params['drive'], integral_corner=integral_corner)
    cfg = PlantConfig.from_params(params, profile=profile)
    return Plant(MechanismParams.from_dict(params['mechanism']), cfg)


def test_a_proportional_only_drive_droops_by_load_over_gain():
    """Steady state of C = kp (w_c - w) against C_v w + R tau: w_c - w = (C_v w + R tau) / kp."""
    plant = _plant(0.0)
    theta = math.radians(60.0)
    tau = 8.0 * np.array([math.cos(theta / 2), math.sin(theta / 2)])
    plant.reset_equilibrium(theta, tau)
    p = plant.true_params
    w_c = 0.3                                  # rad/s, winding in
    for _ in range(3):                         # 21 ms: the motor loop settles in ~3 ms
        plant.step(np.array([w_c, w_c]))
    x, t = plant.true_state, plant.true_tensions
    w = x[3:5] / p.R
    expected = (p.C_v * w + p.R * t) / plant.kp
    np.testing.assert_allclose(w_c - w, expected, rtol=0.02)
    assert np.all(w_c - w > 0.2)              # a real droop, not a rounding: 0.3-0.5 rad/s


def test_an_integral_drive_holds_the_commanded_velocity():
    plant = _plant(100.0)
    theta = math.radians(60.0)
    plant.reset_equilibrium(theta, 8.0 * np.array([math.cos(theta / 2), math.sin(theta / 2)]))
    for _ in range(6):
        plant.step(np.array([0.3, 0.3]))
    w = plant.true_state[3:5] / plant.true_params.R
    np.testing.assert_allclose(w, 0.3, atol=0.02)


def test_proportional_drive_starts_without_integrator_torque():
    assert np.all(_plant(0.0).drive_integrators == 0.0)
    assert np.all(_plant(100.0).drive_integrators > 0.0)


# A gap at 0.6 s (just past the trajectory's peak speed, 1.7 rad/s) is the worst moment: the
# MPC drives cable 2 onto its lower limit to keep up, its motor winding in at ~5 rad/s to hold
# it while the end effector swings on. When the watchdog stops the motors (35 ms into the
# gap) cable 2 sags by ~0.6 N within the gap, where no sample reaches the controller; after
# a 140 ms gap the end effector is 7 deg behind and catching up dipped cable 2 again while
# the tension loop yielded at the 4 N set-point. Before mpc_controller.lower_margin: 3.48 N
# inside the gap (70 and 140 ms, proportional-only drive), 3.40 N after it (140 ms,
# integral drive). Now the input box keeps cable 2 up to 0.2 N above 4 N where the angle
# leaves room, so it starts the gap higher and its set-point is off the limit (no yield).
GAP_CASES = [(at, ms, ic) for at in (0.6, 1.65) for ms in (35.0, 70.0, 140.0)
             for ic in (0.0, 100.0)]


def _gap_run(gap_at, gap_ms, integral_corner):
    return run_lockstep('track_1s', seed=0, formulation='torque',
                        variation={'gap_at': gap_at, 'gap_ms': gap_ms,
                                   'integral_corner': integral_corner})


@pytest.mark.parametrize('integral_corner', [0.0, 100.0])
@pytest.mark.parametrize('gap_ms', [35.0, 70.0, 140.0])
@pytest.mark.parametrize('gap_at', [0.6, 1.65])
def test_torque_formulation_ends_at_45_deg_after_a_measurement_gap(gap_at, gap_ms,
                                                                     integral_corner):
    """0.6 s: just past the peak speed of track_1s (the worst moment); 1.65 s: the issue's."""
    log = _gap_run(gap_at, gap_ms, integral_corner)
    m = metrics.compute(log)
    d = log.data
    gap = (d['t'] >= gap_at - 1e-9) & (d['t'] < gap_at + gap_ms * 1e-3 - 1e-9)
    assert np.count_nonzero(gap) == round(gap_ms / 7.0)
    assert np.all(np.isnan(d['tau_cmd'][gap, 0]))          # the gap happened
    assert m['static_err_deg'] <= STATIC
    assert abs(math.degrees(d['theta_true'][-1]) - 45.0) <= STATIC


@pytest.mark.parametrize('gap_at, gap_ms, integral_corner', GAP_CASES)
def test_tensions_stay_in_the_band_through_a_measurement_gap(gap_at, gap_ms, integral_corner):
    m = metrics.compute(_gap_run(gap_at, gap_ms, integral_corner))
    assert BAND[0] <= m['tension_min_n'] and m['tension_max_n'] <= BAND[1]


@pytest.mark.parametrize('gap_ms', [35.0, 70.0, 140.0])
def test_velocity_formulation_recovers_from_a_measurement_gap(gap_ms):
    """Before the estimator restarted its angle after a gap, 140 ms ended 2.5 deg short."""
    log = run_lockstep('track_1s', seed=0, formulation='velocity',
                       variation={'gap_at': 1.65, 'gap_ms': gap_ms})
    m = metrics.compute(log)
    assert m['static_err_deg'] <= STATIC
    assert abs(math.degrees(log.data['theta_true'][-1]) - 45.0) <= STATIC
    assert BAND[0] <= m['tension_min_n'] and m['tension_max_n'] <= BAND[1]


@pytest.mark.parametrize('seed', [1, 10])
def test_torque_formulation_reaches_45_deg_on_seeds_whose_load_cells_empty_the_band(seed):
    """Seeds 1 and 10 read cable 1 high or cable 2 low by about the band's width at 45 deg."""
    m = metrics.compute(run_lockstep('track_1s', seed=seed, formulation='torque'))
    assert m['static_err_deg'] <= STATIC
    assert m['rmse_deg'] <= 1.0
    assert BAND[0] <= m['tension_min_n'] and m['tension_max_n'] <= BAND[1]


def test_the_first_set_point_is_the_measured_tension():
    """Bumpless start: the loop servoes readings, so u_{-1} = R x the readings."""
    stack = build_stack(10, formulation='torque')
    loop = ClosedLoop(stack)
    from tensegrity_mpc.experiments.definitions import get_experiment
    exp = get_experiment('track_30s', stack.p, stack.limits)
    stack.plant.reset_equilibrium(exp.theta0, exp.tau0)
    meas = stack.plant.measure()
    x = stack.estimator.update(meas.t, meas.theta, meas.rho, meas.rho_dot, meas.tau)
    x_ref = np.tile(x, (stack.mpc.hp, 1))
    res = stack.mpc.step(x, x_ref, meas.tau, 0.0)
    assert loop is not None
    np.testing.assert_allclose(res.tension_setpoint, meas.tau, atol=0.02)


@pytest.mark.parametrize('formulation', ['torque', 'velocity'])
@pytest.mark.parametrize('integral_corner', [0.0, 100.0])
def test_a_start_outside_the_feasible_range_is_brought_back(formulation, integral_corner):
    """Bring the end effector back from 40 deg, cable 1 at 10 N.

    There every tension inside the limits pushes it further out (tau2 / tau1 >= 0.38 >
    tan 20 deg); before the recovery margin the torque cascade fell through to the other side
    and the velocity MPC stayed at 42.5-43 deg.
    """
    import dataclasses

    from tensegrity_mpc.experiments.definitions import tracking_experiment
    stack = build_stack(0, formulation=formulation,
                        variation={'integral_corner': integral_corner})
    exp = tracking_experiment('track_1s', 1.0, stack.p, stack.limits, start_deg=40.0,
                              end_deg=45.0)
    h = math.radians(40.0) / 2
    exp = dataclasses.replace(exp, tau0=10.0 / math.cos(h) * np.array([math.cos(h),
                                                                       math.sin(h)]))
    assert math.tan(h) < 4.0 / 10.0
    log = ClosedLoop(stack).run(exp)
    m = metrics.compute(log)
    assert abs(math.degrees(log.data['theta_true'][-1]) - 45.0) <= STATIC
    assert m['static_err_deg'] <= STATIC
    assert BAND[0] <= m['tension_min_n'] and m['tension_max_n'] <= BAND[1]


def test_tracking_fast_holds_with_one_sample_of_transport_delay():
    """hw_interface adds one sample of delay; the weights must not oscillate with it.

    Q_theta 1e6 met the 20-seed track_1s bar in lockstep but gave 1.09 deg here (1.13 deg
    through hw_interface and the emulated CAN rig, test_graph_hw.py), 7e5 0.54 deg; 5e5
    0.25 deg, 2.1e5 0.30 deg.
    """
    m = metrics.compute(run_lockstep('track_5s', seed=0, formulation='torque',
                                     variation={'delay': 1}))
    assert m['rmse_deg'] <= 0.4
    assert m['static_err_deg'] <= STATIC
