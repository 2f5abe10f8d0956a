# SPDX-License-Identifier: Apache-2.0
"""The true plant against independent derivations: energy, equilibria, frequencies, sensors."""

import math

import numpy as np
import pytest

from tensegrity_mpc import model as M
from tensegrity_mpc.config import load_params
from tensegrity_mpc.model import ConfigError, MechanismParams
from tensegrity_sim.plant import Measurement, Plant, PlantConfig, ProfileConfig

DEG = math.pi / 180.0
P = MechanismParams()
Q_ENC = 2.0 * math.pi / 1600.0
ZERO = np.zeros(2)


def ideal(**kw):
    """Return an ideal-profile config with some fields changed (profile fields via mismatch)."""
    prof = {k: kw.pop(k) for k in list(kw) if k in ProfileConfig.__dataclass_fields__}
    return PlantConfig(mismatch=ProfileConfig(**prof), **kw)


def equilibrium(p, theta, norm):
    tau = M.tensions_for_lambda(p, theta, norm / p.L)
    return tau, M.rho_for_tensions(p, theta, tau)


def run(plant, n, cmd=ZERO):
    out = []
    for _ in range(n):
        plant.step(cmd)
        out.append(plant.true_state)
    return np.array(out)


def zero_crossing_frequency(t, y):
    """Mean angular frequency (rad/s) from the upward zero crossings, linearly interpolated."""
    y = y - y.mean()
    i = np.nonzero((y[:-1] < 0.0) & (y[1:] >= 0.0))[0]
    tz = t[i] - y[i] * (t[i + 1] - t[i]) / (y[i + 1] - y[i])
    return 2.0 * math.pi * (len(tz) - 1) / (tz[-1] - tz[0])


def shipped(profile='realistic'):
    params = load_params('plant_sim')
    return MechanismParams.from_dict(params['mechanism']), PlantConfig.from_params(
        params, profile=profile)


# --- right-hand side --------------------------------------------------------------------

@pytest.mark.parametrize('drive_on', [True, False])
def test_rhs_equals_model_dynamics_with_slack_cables(drive_on):
    plant = Plant(P, ideal(), seed=0)
    plant.set_drive_enabled(drive_on)
    rng = np.random.default_rng(1)
    slack_seen = 0
    for _ in range(200):
        theta = rng.uniform(45, 135) * DEG
        _, rho = equilibrium(P, theta, rng.uniform(5, 12))
        x = np.r_[rho + rng.normal(scale=0.01, size=2), theta + rng.normal(scale=0.1),
                  rng.normal(scale=[0.01, 0.01, 1.0])]
        z = rng.normal(scale=0.1, size=2)
        cmd = rng.normal(scale=2.0, size=2)
        gext = rng.normal(scale=0.05)
        xdot, zdot = plant.rhs(x, z, cmd, gext)
        # The drive law, written independently: PI with saturation, conditional integration.
        err = cmd - x[3:5] / P.R
        c_raw = plant.kp * err + z
        c = np.clip(c_raw, -0.4, 0.4) if drive_on else ZERO
        windup = (np.abs(c_raw) > 0.4) & (np.sign(err) == np.sign(c_raw))
        zdot_expected = np.where(windup, 0.0, plant.ki * err) if drive_on else ZERO
        expected = M.dynamics(P, x, c, gext, slack=True)
        np.testing.assert_allclose(xdot, expected, rtol=1e-13, atol=1e-12)
        np.testing.assert_allclose(zdot, zdot_expected, rtol=1e-13, atol=1e-12)
        slack_seen += np.any(M.cable_elongations(P, x[:2], x[2]) < 0)
    assert slack_seen > 10


# --- energy -----------------------------------------------------------------------------

@pytest.mark.parametrize(('integration_step', 'bound'), [(0.001, 1e-5), (0.00025, 1e-6)])
def test_energy_is_conserved_with_friction_drive_and_inputs_off(integration_step, bound):
    # C_v must be > 0 in MechanismParams; 1e-12 N m s/rad dissipates ~1e-10 of the energy.
    p = MechanismParams(C_v=1e-12)
    plant = Plant(p, ideal(integration_step=integration_step), seed=0)
    plant.set_drive_enabled(False)
    theta = 70 * DEG
    _, rho = equilibrium(p, theta, 8.6)
    # Free motors unwind, so the cables go slack and taut again many times in 10 s.
    plant.reset(np.array([rho[0], rho[1], theta + 0.05, 0.002, -0.002, 0.5]))
    e0 = plant.energy()['total']
    drift, slack = [], 0
    for _ in range(1429):  # 10 s
        plant.step(ZERO)
        drift.append(plant.energy()['total'] / e0 - 1.0)
        slack += np.any(plant.true_tensions == 0.0)
    assert slack > 100
    assert np.max(np.abs(drift)) < bound


def test_energy_lost_equals_energy_dissipated_with_friction_drive_and_external_torque():
    cc, cj, vs = 0.01, 1e-3, 0.05
    h = 0.00025  # trapezoidal rule on samples h apart: error ~ (omega h)^2 / 12
    cfg = ideal(sample_time=h, integration_step=h, coulomb_torque=cc, joint_damping=cj,
                friction_velocity=vs)
    plant = Plant(P, cfg, seed=0)
    p = plant.true_params
    theta = 80 * DEG
    tau, rho = equilibrium(p, theta, 8.0)
    plant.reset(np.array([rho[0], rho[1], theta + 0.03, 0.003, -0.002, 0.3]))
    plant.set_external_torque(0.02)
    rng = np.random.default_rng(0)

    def power(x, z, cmd):
        """Net mechanical power into the plant (W), from its state, written independently."""
        w = x[3:5] / p.R
        c = np.clip(plant.kp * (cmd - w) + z, -0.4, 0.4)
        friction = cc * np.tanh(w / vs)
        return (w @ (c - friction) - p.C_v * (w @ w) - cj * x[5] ** 2 + 0.02 * x[5])

    e0 = plant.energy()['total']
    supplied, dissipated = 0.0, 0.0
    for k in range(8000):  # 2 s
        cmd = np.sin(2 * math.pi * 1.3 * k * h + np.array([0.0, 1.0])) + (
            rng.normal(scale=0.2, size=2) if k % 200 == 0 else 0.0)
        x0, z0 = plant.true_state, plant.drive_integrators
        plant.step(cmd)
        x1, z1 = plant.true_state, plant.drive_integrators
        supplied += 0.5 * h * (power(x0, z0, cmd) + power(x1, z1, cmd))
        w0, w1 = x0[3:5] / p.R, x1[3:5] / p.R
        dissipated += 0.5 * h * (p.C_v * (w0 @ w0 + w1 @ w1) + cj * (x0[5] ** 2 + x1[5] ** 2)
                                 + cc * (w0 @ np.tanh(w0 / vs) + w1 @ np.tanh(w1 / vs)))
    change = plant.energy()['total'] - e0
    assert dissipated > 0.01 * abs(change)  # the test is not vacuous
    assert change == pytest.approx(supplied, rel=0.0, abs=1e-2 * dissipated)


# --- statics and small oscillations -----------------------------------------------------

def test_released_near_equilibrium_it_settles_at_the_angle_of_eq4():
    plant = Plant(P, ideal(joint_damping=2e-3), seed=0)
    theta = 60 * DEG
    tau, rho = equilibrium(P, theta, 9.0)
    plant.reset_equilibrium(theta, tau)
    x = plant.true_state
    x[2] += 3 * DEG
    plant.reset(x)
    run(plant, 1429)
    x_end = plant.true_state
    theta_eq = M.equilibrium_angle(P, x_end[:2])
    assert abs(x_end[5]) < 1e-6
    assert x_end[2] == pytest.approx(theta_eq, abs=1e-7)
    assert abs(plant.measure().theta - theta_eq) <= Q_ENC / 2 + 1e-12
    # Released with the motors locked, the cables barely moved.
    np.testing.assert_allclose(x_end[:2], rho, atol=2e-5)


@pytest.mark.parametrize('profile', ['ideal', 'realistic'])
def test_equilibrium_reset_is_at_rest_and_stays_there(profile):
    plant = Plant(*shipped(profile), seed=4)
    p = plant.true_params
    theta = 100 * DEG
    tau, rho = equilibrium(p, theta, 8.0)
    plant.reset_equilibrium(theta, tau)
    np.testing.assert_allclose(plant.true_state, [rho[0], rho[1], theta, 0, 0, 0], atol=1e-15)
    run(plant, 200)
    np.testing.assert_allclose(plant.true_state[:3], [rho[0], rho[1], theta], atol=1e-12)
    np.testing.assert_allclose(plant.true_tensions, tau, rtol=1e-9)
    np.testing.assert_allclose(plant.motor_torque, p.R * tau, rtol=1e-9)


def test_a_positive_velocity_command_winds_the_cable_in_and_raises_its_tension():
    plant = Plant(P, ideal(), seed=0)
    tau = np.array([6.0, 6.0])
    plant.reset_equilibrium(90 * DEG, tau)
    run(plant, 30, np.array([0.5, 0.0]))
    assert plant.true_tensions[0] > tau[0] + 0.1
    assert plant.true_state[0] > M.rho_for_tensions(P, 90 * DEG, tau)[0]


def test_unbalanced_equilibrium_tensions_are_refused():
    plant = Plant(P, ideal(), seed=0)
    with pytest.raises(ValueError, match='not an equilibrium'):
        plant.reset_equilibrium(70 * DEG, np.array([6.0, 6.0]))
    with pytest.raises(ValueError, match='taut'):
        plant.reset_equilibrium(90 * DEG, np.array([0.0, 0.0]))


def test_small_oscillation_frequency_with_locked_motors_matches_eq5():
    plant = Plant(P, ideal(), seed=0)
    theta = 70 * DEG
    tau, _ = equilibrium(P, theta, 8.6)
    plant.reset_equilibrium(theta, tau)
    x = plant.true_state
    x[2] += 0.5 * DEG
    plant.reset(x)
    states = run(plant, 1429)
    t = plant.cfg.sample_time * np.arange(1, len(states) + 1)
    w = zero_crossing_frequency(t, states[:, 2])
    K = M.angular_stiffness(P, theta, tau)
    assert w == pytest.approx(math.sqrt(K / P.J), rel=3e-3)
    # The drives' integral action is a finite motor stiffness in series with the spring.
    assert w == pytest.approx(math.sqrt(plant.locked_angular_stiffness(theta, tau) / P.J),
                              rel=1e-3)


def test_locked_motors_deflect_under_external_torque_as_the_locked_stiffness_says():
    plant = Plant(P, ideal(joint_damping=2e-3), seed=0)
    theta = 70 * DEG
    tau, _ = equilibrium(P, theta, 8.6)
    plant.reset_equilibrium(theta, tau)
    torque = 0.01
    plant.set_external_torque(torque)
    run(plant, 1429)
    deflection = plant.true_state[2] - theta
    K = plant.locked_angular_stiffness(theta, tau)
    assert deflection == pytest.approx(torque / K, rel=1e-3)  # 0.6 deg, nearly linear
    assert K < M.angular_stiffness(P, theta, tau)


def test_a_slack_cable_carries_no_tension_and_only_the_other_cable_pulls():
    plant = Plant(P, ideal(sample_time=0.001), seed=0)
    theta = 80 * DEG
    tau, rho = equilibrium(P, theta, 8.0)
    rho2 = rho[1] - 15e-3  # 7.2 N off a 5.1 N tension: 2 N of slack
    plant.reset(np.array([rho[0], rho2, theta, 0.0, 0.0, 0.0]))
    assert plant.true_tensions[1] == 0.0
    assert plant.measure().tau[1] == 0.0
    assert plant.true_tensions[0] == pytest.approx(tau[0])
    states = run(plant, 3)
    # Only cable 1 pulls: J theta_ddot = L sin(theta/2) tau1 > 0 (W tau with tau2 = 0).
    acc = P.L * math.sin(theta / 2) * tau[0] / P.J
    t = 0.003
    assert states[-1, 2] - theta == pytest.approx(0.5 * acc * t ** 2, rel=0.01)
    assert plant.true_tensions[1] == 0.0
    # It keeps turning until cable 2 is taut again.
    states = run(plant, 200)
    elong = [M.cable_elongations(P, s[:2], s[2])[1] for s in states]
    assert max(elong) > 0.0
    assert states[:, 2].max() > theta + 1 * DEG


# --- drive ------------------------------------------------------------------------------

def test_drive_tracks_a_velocity_step_with_its_bandwidth_and_saturates():
    plant = Plant(P, ideal(sample_time=0.001), seed=0)
    theta = 90 * DEG
    tau, _ = equilibrium(P, theta, 8.0)
    plant.reset_equilibrium(theta, tau)
    cmd = np.array([1.0, -1.0])  # rad/s at the pulley
    states = run(plant, 50, cmd)
    w = states[:, 3:5] / P.R
    # Closed loop (I_m s^2 + kp s + ki) has a double pole at -200 rad/s: 95 % within 25 ms.
    np.testing.assert_allclose(w[25:], np.tile(cmd, (25, 1)), atol=0.05)
    assert np.all(np.abs(w[2]) < 0.9)
    plant.step(np.array([200.0, 0.0]))  # clamped to 50 rad/s, torque saturated at 0.4 N m
    assert plant.motor_torque[0] == pytest.approx(0.4)


# --- sensors ----------------------------------------------------------------------------

def test_encoder_is_quantised_in_exact_0_225_degree_steps():
    plant = Plant(P, ideal(), seed=0)
    thetas = np.linspace(60 * DEG, 60 * DEG + 10 * Q_ENC, 1001)
    _, rho = equilibrium(P, 60 * DEG, 8.0)
    seen = []
    for th in thetas:
        plant.reset(np.array([rho[0], rho[1], th, 0, 0, 0]))
        m = plant.measure()
        assert abs(m.theta - th) <= Q_ENC / 2 + 1e-15
        counts = m.theta / Q_ENC
        assert counts == pytest.approx(round(counts), abs=1e-9)
        seen.append(m.theta)
    steps = np.diff(np.unique(np.round(np.array(seen) / Q_ENC * 1e6)) / 1e6) * Q_ENC / DEG
    np.testing.assert_allclose(steps, 0.225, rtol=1e-9)
    assert len(steps) == 10


def test_theta_dot_is_the_backward_difference_of_the_quantised_encoder():
    plant = Plant(P, ideal(), seed=0)
    theta = 70 * DEG
    tau, _ = equilibrium(P, theta, 8.6)
    plant.reset_equilibrium(theta, tau)
    x = plant.true_state
    x[2] += 2 * DEG
    plant.reset(x)
    prev = plant.measure()
    assert prev.theta_dot == 0.0
    for _ in range(50):
        plant.step(ZERO)
        m = plant.measure()
        assert m.theta_dot == pytest.approx((m.theta - prev.theta) / 0.007, abs=1e-9)
        prev = m


def test_motor_encoders_and_velocity_actual_are_quantised():
    plant = Plant(P, ideal(), seed=0)
    q_rho = P.R * 2 * math.pi / (2048 * 19)
    q_v = P.R * 2 * math.pi / 60 / 19
    _, rho = equilibrium(P, 70 * DEG, 8.0)
    plant.reset(np.array([rho[0] + 0.3e-6, rho[1], 70 * DEG, 1.234e-3, -2e-5, 0.0]))
    m = plant.measure()
    for value, q in ((m.rho, q_rho), (m.rho_dot, q_v)):
        np.testing.assert_allclose(value / q, np.round(value / q), atol=1e-9)
    np.testing.assert_allclose(m.rho, plant.true_state[:2], atol=q_rho / 2 + 1e-15)
    np.testing.assert_allclose(m.rho_dot, plant.true_state[3:5], atol=q_v / 2 + 1e-15)


def test_measurements_are_delayed_by_delay_samples():
    plants = [Plant(P, ideal(delay_samples=d), seed=0) for d in (0, 3)]
    theta = 70 * DEG
    tau, _ = equilibrium(P, theta, 8.6)
    history = []
    for pl in plants:
        pl.reset_equilibrium(theta, tau)
        x = pl.true_state
        x[2] += 2 * DEG
        pl.reset(x)
    for _ in range(20):
        for pl in plants:
            pl.step(ZERO)
        history.append(plants[0].measure())
        delayed = plants[1].measure()
        assert delayed.t == history[-1].t
        if len(history) > 3:
            assert delayed.theta == history[-4].theta
            np.testing.assert_array_equal(delayed.tau, history[-4].tau)


def measurement_series(plant, n=30):
    theta = 70 * DEG
    tau, _ = equilibrium(plant.true_params, theta, 8.6)
    plant.reset_equilibrium(theta, tau)
    out = []
    for k in range(n):
        plant.step(np.array([0.2, -0.1]) * math.sin(k / 5))
        out.append(plant.measure())
    return out


def test_realistic_noise_and_rig_are_reproducible_for_a_seed_and_differ_across_seeds():
    p, cfg = shipped('realistic')
    a, b, c = (Plant(p, cfg, seed=s) for s in (7, 7, 8))
    ma, mb, mc = (measurement_series(pl) for pl in (a, b, c))
    assert a.true_params == b.true_params
    assert a.mismatch == b.mismatch
    for x, y in zip(ma, mb, strict=True):
        np.testing.assert_array_equal(x.tau, y.tau)
        assert x.theta == y.theta
    assert a.true_params != c.true_params
    assert not np.allclose([m.tau for m in ma], [m.tau for m in mc])
    # Noise on the load cells, of the configured size, around gain * tau + offset.
    tau_true = a.true_tensions
    m = a.measure()
    assert not np.array_equal(m.tau, tau_true)
    for name in ('k', 'm', 'I_m', 'C_v'):
        rel = getattr(a.true_params, name) / getattr(p, name) - 1.0
        limit = cfg.mismatch.param_error[name]
        assert limit / 2 - 1e-12 <= abs(rel) <= limit + 1e-12


def test_load_cell_noise_has_the_configured_offset_and_standard_deviation():
    p, cfg = shipped('realistic')
    plant = Plant(p, cfg, seed=3)
    theta = 90 * DEG
    tau = np.array([6.0, 6.0])
    plant.reset_equilibrium(theta, tau)
    readings = []
    for _ in range(3000):
        plant.step(ZERO)
        readings.append(plant.measure().tau)
    readings = np.array(readings)
    expected = np.array(plant.mismatch['force_gain']) * plant.true_tensions + np.array(
        plant.mismatch['force_offset'])
    sd = cfg.mismatch.force_noise_std
    np.testing.assert_allclose(readings.mean(axis=0), expected, atol=4 * sd / math.sqrt(3000))
    np.testing.assert_allclose(readings.std(axis=0), sd, rtol=0.05)


def test_ideal_profile_is_the_nominal_plant_with_perfect_load_cells():
    p, cfg = shipped('ideal')
    a, b = Plant(p, cfg, seed=1), Plant(p, cfg, seed=2)
    assert a.true_params == p == b.true_params
    ma = measurement_series(a)
    np.testing.assert_array_equal(ma[-1].tau, a.true_tensions)
    np.testing.assert_array_equal(ma[-1].tau, measurement_series(b)[-1].tau)


# --- configuration ----------------------------------------------------------------------

def test_load_params_merges_the_plant_section_with_the_mechanism():
    params = load_params('plant_sim')
    assert params['mechanism']['k'] == P.k
    assert params['sample_time'] == 0.007
    assert set(params['profiles']) == {'ideal', 'realistic'}
    cfg = PlantConfig.from_params(params)
    assert cfg.profile == 'realistic'
    assert cfg.substeps == 7
    assert cfg.mismatch.param_error['k'] > 0.0
    assert PlantConfig.from_params(params, profile='ideal').mismatch.coulomb_torque == 0.0


def _with(path, value):
    params = load_params('plant_sim')
    node = params
    *parents, leaf = path.split('.')
    for key in parents:
        node = node[key]
    node[leaf] = value
    return params


@pytest.mark.parametrize(('path', 'value', 'match'), [
    ('sample_time', -0.007, 'sample_time'),
    ('sample_time', float('nan'), 'sample_time'),
    ('integration_step', 0.01, 'integration_step'),
    ('delay_samples', 1.5, 'delay_samples'),
    ('delay_samples', -1, 'delay_samples'),
    ('profile', 'perfect', 'profile'),
    ('drive.bandwidth', 0.0, 'drive.bandwidth'),
    ('drive.torque_limit', 'big', 'drive.torque_limit'),
    ('drive.gain', 1.0, r'drive\.gain'),
    ('sensors.encoder_counts_per_rev', 1600.5, 'sensors.encoder_counts_per_rev'),
    ('profiles.realistic.param_error.k', -0.03, r'profiles\.realistic\.param_error\.k'),
    ('profiles.realistic.param_error.L', 0.01, r'profiles\.realistic\.param_error\.L'),
    ('profiles.ideal.force_noise_std', float('inf'), r'profiles\.ideal\.force_noise_std'),
    ('profiles.realistic.coulombtorque', 0.1, r'profiles\.realistic\.coulombtorque'),
    ('profiles.lab', {}, r'profiles\.lab'),
])
def test_bad_configuration_fails_naming_the_field(path, value, match):
    with pytest.raises(ConfigError, match=match):
        PlantConfig.from_params(_with(path, value))


def test_an_integration_step_too_long_for_the_drive_loop_is_refused():
    cfg = PlantConfig.from_params(_with('drive.bandwidth', 3000.0))
    with pytest.raises(ConfigError, match='integration_step'):
        Plant(P, cfg)
    Plant(P, PlantConfig.from_params(_with('drive.bandwidth', 3000.0) | {
        'integration_step': 0.0001}))


def test_bad_commands_are_refused():
    plant = Plant(P, ideal(), seed=0)
    with pytest.raises(ValueError, match='finite'):
        plant.step(np.array([float('nan'), 0.0]))
    with pytest.raises(ValueError, match='finite'):
        plant.set_external_torque(float('inf'))


def test_measurement_is_a_named_tuple_in_si_units():
    plant = Plant(P, ideal(), seed=0)
    plant.step(ZERO)
    m = plant.measure()
    assert isinstance(m, Measurement)
    assert m._fields == ('t', 'theta', 'rho', 'theta_dot', 'rho_dot', 'tau')
    assert m.t == pytest.approx(0.007)
    assert m.rho.shape == m.rho_dot.shape == m.tau.shape == (2,)
