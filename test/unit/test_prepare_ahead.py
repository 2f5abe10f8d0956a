# SPDX-License-Identifier: Apache-2.0
"""Real-time iteration (``prepare_ahead``) against the step made after the sample.

And its pieces against independent derivations (quadrature, rollouts, the nonlinear model).
"""

import math

import numpy as np
import pytest
import scipy.integrate
from test_mpc import config, equilibrium, LIM, P  # the same controller and states

from tensegrity_mpc import model as M
from tensegrity_mpc.control.mpc import AHEAD_THETA_TOL, MPC, TorqueFormulation
from tensegrity_mpc.control.prediction import AbsoluteInputPredictor
from tensegrity_mpc.control.reference import ReferenceTrajectory, StateReferenceBuilder
from tensegrity_mpc.model import ConfigError

DEG = math.pi / 180.0
TS = 0.007


def off_equilibrium(rng, theta_deg=70.0):
    return equilibrium(theta_deg * DEG) + rng.normal(scale=[2e-4, 2e-4, 0.02, 5e-3, 5e-3, 0.2])


# --- the pieces ------------------------------------------------------------------------------

def test_gamma_is_the_integral_of_the_matrix_exponential_and_a_b_are_the_zoh_ones():
    x = off_equilibrium(np.random.default_rng(1))
    form = TorqueFormulation(P, LIM, config())
    A, B, d_c, Gamma = form.model_ahead(x)
    A_c, B_c, d_c_ref = M.linearize(P, x)
    # Independent: quadrature of int_0^Ts exp(A_c s) ds, and the ZOH of the model itself.
    quad, _ = scipy.integrate.quad_vec(lambda s: scipy.linalg.expm(A_c * s), 0.0, TS,
                                       epsabs=1e-14, epsrel=1e-12)
    np.testing.assert_allclose(Gamma, quad, rtol=1e-9, atol=1e-14)
    A_z, B_z, d_z = M.discretize(A_c, B_c, d_c_ref, TS)
    np.testing.assert_allclose(A, A_z, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(B, B_z, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(Gamma @ d_c, d_z, rtol=1e-10, atol=1e-15)
    np.testing.assert_array_equal(d_c, d_c_ref)


def test_affine_correction_makes_the_models_d_of_a_measured_sample():
    rng = np.random.default_rng(2)
    x = off_equilibrium(rng)
    form = TorqueFormulation(P, LIM, config())
    tau = M.cable_tensions(P, x[:2], x[2]) + np.array([0.3, -0.2])
    A, B, d_c, Gamma = form.model_ahead(x)
    d_c = d_c.copy()
    d_c[3:] += form.affine_correction(x, tau, 0.01)
    _, _, d = form.model(x, tau, 0.01)
    np.testing.assert_allclose(Gamma @ d_c, d, rtol=1e-10, atol=1e-15)
    # Independent: at x the corrected model is the nonlinear one with the measured tensions.
    A_c, B_c, _ = M.linearize(P, x)
    u = np.array([0.07, 0.09])
    rho_dd = (P.R * u - P.C_v * x[3:5] - P.R ** 2 * tau) / P.I_m
    theta_dd = (M.cable_torque(P, tau, x[2]) + 0.01) / P.J
    np.testing.assert_allclose(A_c @ x + B_c @ u + d_c,
                               np.concatenate([x[3:6], rho_dd, [theta_dd]]), rtol=1e-9,
                               atol=1e-12)


@pytest.mark.parametrize('hp, hu', [(40, 40), (40, 10), (5, 1), (1, 1)])
def test_prediction_built_ahead_is_the_rollout_for_any_later_state_and_affine_term(hp, hu):
    rng = np.random.default_rng(hp + hu)
    A, B, _ = M.discretize(*M.linearize(P, off_equilibrium(rng)), TS)
    pred = AbsoluteInputPredictor(6, 2, hp, hu)
    ahead = pred.build_ahead(A, B)
    for _ in range(3):
        x = off_equilibrium(rng)
        d = rng.normal(scale=1e-3, size=6)
        U = 0.08 + rng.normal(scale=1e-3, size=(hu, 2))
        # explicit rollout, the last input held after Hu
        xs, rows = x.copy(), []
        for j in range(hp):
            xs = A @ xs + B @ U[min(j, hu - 1)] + d
            rows.append(xs)
        Y = ahead.Psi @ x + ahead.Sigma @ d + ahead.Theta @ U.reshape(-1)
        np.testing.assert_allclose(Y, np.concatenate(rows), rtol=1e-9, atol=1e-13)
        full = pred.build(A, B, d, x)
        np.testing.assert_allclose(ahead.Theta, full.Theta, rtol=1e-12, atol=1e-16)


# --- the controller --------------------------------------------------------------------------

def _reference(cfg, theta0, theta1):
    ref = ReferenceTrajectory([0.0, 0.5], ['theta'], [[theta0], [theta1]])
    b = StateReferenceBuilder(P, LIM, cfg.sample_time, cfg.horizon_p)
    return lambda k: b.build(ref, k * cfg.sample_time).x_ref


def _plant_step(x, u, n=20):
    h = TS / n
    for _ in range(n):
        x = x + h * M.dynamics(P, x, u)
    return x


def _tensions(x, bias=(0.2, -0.1)):
    return M.cable_tensions(P, x[:2], x[2]) + np.asarray(bias)


def test_prepared_at_the_sample_itself_the_step_is_the_one_made_after_it():
    """Prepared exactly at the sample's state, only the order of the work differs."""
    cfg = config(prepare_ahead=True)
    plain, ahead = MPC(P, LIM, config(prepare_ahead=False)), MPC(P, LIM, cfg)
    x = equilibrium(90 * DEG)
    x_ref = _reference(cfg, 90 * DEG, 60 * DEG)
    for k in range(60):
        tau = _tensions(x)
        r0 = plain.step(x, x_ref(k), tau, 0.002)
        assert ahead.prepare(x)
        r1 = ahead.step(x, x_ref(k), tau, 0.002)
        np.testing.assert_allclose(r1.u, r0.u, rtol=1e-7, atol=1e-10)
        np.testing.assert_allclose(r1.tension_setpoint, r0.tension_setpoint, rtol=1e-7)
        np.testing.assert_allclose(r1.plan.x, r0.plan.x, rtol=1e-7, atol=1e-10)
        x = _plant_step(x, r0.u)
    assert ahead.ahead_steps == 60 and ahead.ahead_misses == 0
    assert abs(x[2] - 90 * DEG) > 20 * DEG      # the run went somewhere


def test_prepared_at_the_prediction_the_closed_loop_tracks_as_well():
    """Linearised one prediction error away: first-order accurate, the loop is the same."""
    runs = {}
    for name, cfg in (('plain', config(prepare_ahead=False)),
                      ('ahead', config(prepare_ahead=True))):
        mpc = MPC(P, LIM, cfg)
        x_ref = _reference(cfg, 90 * DEG, 55 * DEG)
        x = equilibrium(90 * DEG)
        err, u = [], []
        for k in range(150):
            res = mpc.step(x, x_ref(k), _tensions(x), 0.0)
            mpc.prepare()
            u.append(res.u)
            x = _plant_step(x, res.u)
            err.append(x[2] - x_ref(k)[0, 2])
        runs[name] = (np.sqrt(np.mean(np.square(err))), np.array(u), mpc)
    (e0, u0, _), (e1, u1, mpc) = runs['plain'], runs['ahead']
    assert mpc.ahead_steps == 149 and mpc.ahead_misses == 0    # all but the first
    assert e1 == pytest.approx(e0, rel=0.01)
    # the inputs differ by far less than they move (second order in the prediction error)
    assert np.abs(u1 - u0).max() < 1e-2 * np.ptp(u0, axis=0).max()
    assert np.abs(u1 - u0).max() > 0.0     # and it is not the same computation


def test_a_sample_far_from_the_prediction_is_linearised_afresh():
    cfg = config(prepare_ahead=True)
    plain, ahead = MPC(P, LIM, config(prepare_ahead=False)), MPC(P, LIM, cfg)
    x = equilibrium(80 * DEG)
    x_ref = _reference(cfg, 80 * DEG, 80 * DEG)
    ahead.prepare(x + np.array([0, 0, 3 * AHEAD_THETA_TOL, 0, 0, 0]))
    r1 = ahead.step(x, x_ref(0), _tensions(x), 0.0)
    r0 = plain.step(x, x_ref(0), _tensions(x), 0.0)
    assert ahead.ahead_misses == 1 and ahead.ahead_steps == 0
    np.testing.assert_array_equal(r1.u, r0.u)


def test_a_mode_switch_after_prepare_is_not_served_the_old_weights():
    cfg = config(prepare_ahead=True)
    plain, ahead = MPC(P, LIM, config(prepare_ahead=False)), MPC(P, LIM, cfg)
    x = equilibrium(80 * DEG)
    x_ref = _reference(cfg, 80 * DEG, 60 * DEG)
    for m in (plain, ahead):
        m.step(x, x_ref(0), _tensions(x), 0.0)
    other = next(n for n in cfg.presets if n != cfg.mode)
    ahead.prepare(x)
    for m in (plain, ahead):
        m.request_mode(other)
    r0 = plain.step(x, x_ref(1), _tensions(x), 0.0)
    r1 = ahead.step(x, x_ref(1), _tensions(x), 0.0)
    assert ahead.mode == other and ahead.ahead_steps == 0
    np.testing.assert_array_equal(r1.u, r0.u)


def test_prepare_is_off_when_switched_off_and_for_the_velocity_formulation_and_refuses_garbage():
    x = equilibrium(80 * DEG)
    assert not MPC(P, LIM, config(prepare_ahead=False)).prepare(x)
    assert not MPC(P, LIM, config(formulation='velocity', prepare_ahead=True)).prepare(x)
    mpc = MPC(P, LIM, config(prepare_ahead=True))
    assert not mpc.prepare()                      # no step yet: nothing predicted
    for bad in (np.full(6, np.nan), x[:3], x * np.array([1, 1, 0, 1, 1, 1])):
        assert not mpc.prepare(bad)
    with pytest.raises(ConfigError, match='prepare_ahead'):
        config(prepare_ahead='yes')
