# SPDX-License-Identifier: Apache-2.0
"""The mechanism model against independent derivations (finite differences, minimisation)."""

import math

import numpy as np
import pytest
import scipy.integrate
import scipy.optimize

from tensegrity_mpc import model as M
from tensegrity_mpc.model import ConfigError, MechanismParams, TensionLimits

P = MechanismParams()
LIM = TensionLimits(4.0, 10.0)
DEG = math.pi / 180.0


def equilibrium_state(theta, lam, p=P):
    tau = M.tensions_for_lambda(p, theta, lam)
    rho = M.rho_for_tensions(p, theta, tau)
    return np.array([rho[0], rho[1], theta, 0.0, 0.0, 0.0]), tau


def random_states(n, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        theta = rng.uniform(50, 130) * DEG
        x, _ = equilibrium_state(theta, rng.uniform(150, 250))
        x += rng.normal(scale=[1e-3, 1e-3, 0.05, 0.01, 0.01, 0.5])
        out.append(x)
    return out


def numeric_jacobian(f, x, eps=1e-7):
    f0 = f(x)
    J = np.zeros((f0.size, x.size))
    for i in range(x.size):
        dx = np.zeros_like(x)
        dx[i] = eps * max(1.0, abs(x[i]))
        J[:, i] = (f(x + dx) - f(x - dx)) / (2 * dx[i])
    return J


@pytest.mark.parametrize('x0', random_states(5), ids=lambda x: f'theta={x[2] / DEG:.1f}deg')
def test_linearisation_matches_finite_differences_of_the_nonlinear_dynamics(x0):
    u0 = np.array([0.07, 0.05])
    A, B, d = M.linearize(P, x0)
    A_fd = numeric_jacobian(lambda x: M.dynamics(P, x, u0), x0)
    B_fd = numeric_jacobian(lambda u: M.dynamics(P, x0, u), u0)
    np.testing.assert_allclose(A, A_fd, rtol=1e-6, atol=1e-6 * np.abs(A).max())
    np.testing.assert_allclose(B, B_fd, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize('x0', random_states(5, seed=1))
def test_affine_model_equals_the_nonlinear_dynamics_at_the_linearisation_point(x0):
    u0 = np.array([0.03, 0.09])
    A, B, d = M.linearize(P, x0)
    np.testing.assert_allclose(A @ x0 + B @ u0 + d, M.dynamics(P, x0, u0), rtol=1e-10,
                               atol=1e-10)


def test_paper_sign_of_d_c_would_not_match_the_nonlinear_dynamics():
    # Documents the typo in eq. (14): with +R^2 f3 / I_m the affine model is off at x0.
    x0, _ = equilibrium_state(70 * DEG, 180.0)
    A, B, d = M.linearize(P, x0)
    f = M.linearization_coefficients(P, x0)
    d_printed = d.copy()
    d_printed[3:5] = P.R ** 2 * f[2:4] / P.I_m
    u0 = np.zeros(2)
    err = np.abs(A @ x0 + B @ u0 + d_printed - M.dynamics(P, x0, u0)).max()
    assert err > 1.0


def test_f5_is_minus_the_angular_stiffness():
    x0, tau = equilibrium_state(70 * DEG, 172.0)
    f = M.linearization_coefficients(P, x0)
    assert f[4] == pytest.approx(-M.angular_stiffness(P, x0[2], tau), rel=1e-12)


@pytest.mark.parametrize('rho', [(0.0, 0.0), (0.004, -0.003), (-0.01, 0.006), (0.02, 0.015)])
def test_equilibrium_angle_minimises_the_potential_energy(rho):
    rho = np.array(rho)
    res = scipy.optimize.minimize_scalar(lambda th: M.potential_energy(P, rho, th),
                                         bounds=(0.05, math.pi - 0.05), method='bounded',
                                         options={'xatol': 1e-12})
    assert M.equilibrium_angle(P, rho) == pytest.approx(res.x, abs=1e-7)


@pytest.mark.parametrize('theta_deg', [50, 70, 90, 120])
def test_stiffness_equals_second_derivative_of_energy(theta_deg):
    x0, tau = equilibrium_state(theta_deg * DEG, 190.0)
    rho = x0[:2]
    h = 1e-4
    th = x0[2]
    d2u = (M.potential_energy(P, rho, th + h) - 2 * M.potential_energy(P, rho, th)
           + M.potential_energy(P, rho, th - h)) / h ** 2
    assert M.angular_stiffness(P, th, tau) == pytest.approx(d2u, rel=1e-5)
    # and -dGamma/dtheta by central differences of the cable torque
    dg = (M.cable_torque(P, M.cable_tensions(P, rho, th + h), th + h)
          - M.cable_torque(P, M.cable_tensions(P, rho, th - h), th - h)) / (2 * h)
    assert M.angular_stiffness(P, th, tau) == pytest.approx(-dg, rel=1e-6)


def test_cable_torque_is_minus_the_energy_gradient():
    rho, th, h = np.array([0.003, -0.002]), 1.1, 1e-6
    du = (M.potential_energy(P, rho, th + h) - M.potential_energy(P, rho, th - h)) / (2 * h)
    assert M.cable_torque(P, M.cable_tensions(P, rho, th), th) == pytest.approx(-du, rel=1e-7)


def test_feasible_angle_range_matches_tension_ratio_bounds():
    lo, hi = M.feasible_angle_range(LIM)
    assert lo / DEG == pytest.approx(43.6, abs=0.05)
    assert hi / DEG == pytest.approx(136.4, abs=0.05)
    M.lambda_bounds(P, lo + 1e-6, LIM)
    with pytest.raises(ValueError, match='feasible'):
        M.lambda_bounds(P, lo - 0.01, LIM)


def test_tension_band_at_45_degrees_is_narrow():
    b = M.lambda_bounds(P, 45 * DEG, LIM)
    t_lo = M.tensions_for_lambda(P, 45 * DEG, b.lam_min)
    t_hi = M.tensions_for_lambda(P, 45 * DEG, b.lam_max)
    assert t_lo[0] == pytest.approx(9.66, abs=0.01) and t_lo[1] == pytest.approx(4.0)
    assert t_hi[0] == pytest.approx(10.0) and t_hi[1] == pytest.approx(4.14, abs=0.01)


def test_null_space_tensions_are_in_equilibrium_and_within_limits():
    for theta in np.linspace(45, 135, 7) * DEG:
        b = M.lambda_bounds(P, theta, LIM)
        for lam in np.linspace(b.lam_min, b.lam_max, 5):
            tau = M.tensions_for_lambda(P, theta, lam)
            assert M.cable_torque(P, tau, theta) == pytest.approx(0.0, abs=1e-12)
            assert np.all(tau >= LIM.tau_min - 1e-9) and np.all(tau <= LIM.tau_max + 1e-9)
            assert np.linalg.norm(tau) == pytest.approx(P.L * lam)


def test_stiffness_at_70_degrees_reproduces_the_papers_range():
    theta = 70 * DEG
    b = M.lambda_bounds(P, theta, LIM)
    assert P.L * b.lam_max == pytest.approx(10 / math.cos(35 * DEG), rel=1e-9)
    k_end = M.angular_stiffness(P, theta, M.tensions_for_lambda(P, theta, b.lam_max))
    k_start = M.angular_stiffness(P, theta, M.tensions_for_lambda(P, theta, 8.6 / P.L))
    assert k_end == pytest.approx(0.895, abs=1e-3)
    assert k_start == pytest.approx(0.985, abs=1e-3)


def test_rho_for_tensions_inverts_cable_tensions_and_gives_the_equilibrium_angle():
    theta = 62 * DEG
    tau = M.tensions_for_lambda(P, theta, 180.0)
    rho = M.rho_for_tensions(P, theta, tau)
    np.testing.assert_allclose(M.cable_tensions(P, rho, theta), tau, rtol=1e-12)
    assert M.equilibrium_angle(P, rho) == pytest.approx(theta, abs=1e-12)


def test_slack_cables_carry_no_tension():
    rho = np.array([-0.05, 0.0])
    theta = math.pi / 2
    assert M.cable_tensions(P, rho, theta)[0] < 0
    assert M.cable_tensions(P, rho, theta, slack=True)[0] == 0.0


def test_zero_order_hold_discretisation_matches_integrating_the_linear_model():
    x0, _ = equilibrium_state(80 * DEG, 190.0)
    A_c, B_c, d_c = M.linearize(P, x0)
    A, B, d = M.discretize(A_c, B_c, d_c, 0.007)
    x = x0 + np.array([1e-3, -5e-4, 0.02, 0.0, 0.01, 0.1])
    u = np.array([0.06, 0.08])
    sol = scipy.integrate.solve_ivp(lambda t, z: A_c @ z + B_c @ u + d_c, (0, 0.007), x,
                                    rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(A @ x + B @ u + d, sol.y[:, -1], rtol=1e-8, atol=1e-12)


@pytest.mark.parametrize(('field', 'value', 'match'), [
    ('k', -480.0, 'mechanism.k must be finite and > 0'),
    ('m', 0.0, 'mechanism.m'),
    ('L', float('nan'), 'mechanism.L'),
    ('R', float('inf'), 'mechanism.R'),
    ('I_m', '3e-4', 'mechanism.I_m must be a number'),
    ('C_v', True, 'mechanism.C_v must be a number'),
])
def test_bad_mechanism_parameters_are_refused_naming_the_field(field, value, match):
    with pytest.raises(ConfigError, match=match):
        MechanismParams(**{field: value})


def test_unknown_mechanism_parameter_is_refused():
    with pytest.raises(ConfigError, match='unknown mechanism parameter'):
        MechanismParams.from_dict({'L': 0.05, 'mass': 0.1})


def test_tension_limits_must_be_ordered():
    with pytest.raises(ConfigError, match='tau_min .* must be < limits.tau_max'):
        TensionLimits(10.0, 4.0)
