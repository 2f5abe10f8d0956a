# SPDX-License-Identifier: Apache-2.0
"""Reference sampling and the desired-state preview against the scalar model functions."""

import math

import numpy as np
import pytest

from tensegrity_mpc import model as M
from tensegrity_mpc.control.reference import (
    equilibrium_angles,
    lambda_band,
    pretension_lambda,
    ReferenceTrajectory,
    StateReferenceBuilder,
)
from tensegrity_mpc.model import MechanismParams, TensionLimits

P = MechanismParams()
LIM = TensionLimits(4.0, 10.0)
DEG = math.pi / 180.0
TS = 0.007


def test_sampling_interpolates_linearly_and_holds_the_ends():
    ref = ReferenceTrajectory([0.0, 1.0, 3.0], ['theta'], [[1.0], [2.0], [0.0]])
    got = ref.sample([-5.0, 0.0, 0.5, 1.0, 2.0, 3.0, 10.0])[:, 0]
    np.testing.assert_allclose(got, [1.0, 1.0, 1.5, 2.0, 1.0, 0.0, 0.0])


def test_a_single_point_is_held_forever():
    ref = ReferenceTrajectory([0.5], ['cable_2', 'theta'], [[0.01, 1.2]])
    np.testing.assert_allclose(ref.sample([0.0, 0.5, 99.0]), [[0.01, 1.2]] * 3)


def test_velocities_are_interpolated_and_zero_where_a_point_is_held():
    ref = ReferenceTrajectory([0.0, 1.0], ['theta'], [[0.0], [1.0]], velocities=[[1.0], [3.0]])
    np.testing.assert_allclose(ref.sample_velocity([-1.0, 0.5, 2.0])[:, 0], [0.0, 2.0, 0.0])
    assert ReferenceTrajectory([0.0], ['theta'], [[0.0]]).sample_velocity([0.0]) is None


@pytest.mark.parametrize('times, names, positions, match', [
    ([0.0, 1.0], ['alpha'], [[0.0], [1.0]], 'unknown joint'),
    ([0.0, 1.0], ['theta', 'theta'], [[0, 0], [1, 1]], 'repeated'),
    ([0.0, 1.0], [], np.zeros((2, 0)), 'at least one joint'),
    ([], ['theta'], np.zeros((0, 1)), 'at least one point'),
    ([0.0, 0.0], ['theta'], [[0.0], [1.0]], 'strictly increasing'),
    ([1.0, 0.5], ['theta'], [[0.0], [1.0]], 'strictly increasing'),
    ([0.0, math.nan], ['theta'], [[0.0], [1.0]], 'times must be finite'),
    ([0.0, 1.0], ['theta'], [[0.0], [math.inf]], 'positions must be finite'),
    ([0.0, 1.0], ['theta', 'cable_1'], [[0.0], [1.0]], r'shape \(2, 2\)'),
])
def test_invalid_references_are_refused_with_a_reason(times, names, positions, match):
    with pytest.raises(ValueError, match=match):
        ReferenceTrajectory(times, names, positions)


def test_velocity_shape_is_checked():
    with pytest.raises(ValueError, match='velocities must have shape'):
        ReferenceTrajectory([0.0, 1.0], ['theta'], [[0.0], [1.0]], velocities=[[0.0]])


@pytest.mark.parametrize('theta_deg', [44.0, 45.0, 60.0, 70.0, 90.0, 120.0, 136.0])
def test_vectorised_lambda_band_equals_the_model(theta_deg):
    th = theta_deg * DEG
    lo, hi = lambda_band(P, LIM, np.array([th]))
    b = M.lambda_bounds(P, th, LIM)
    assert lo[0] == pytest.approx(b.lam_min) and hi[0] == pytest.approx(b.lam_max)


def test_pretension_is_nominal_where_the_band_allows_and_mid_band_where_it_is_narrow():
    th = np.array([70.0, 90.0, 45.0]) * DEG
    lam = pretension_lambda(P, LIM, th, pretension=8.6)
    assert lam[0] * P.L == pytest.approx(8.6) and lam[1] * P.L == pytest.approx(8.6)
    b = M.lambda_bounds(P, th[2], LIM)
    # At 45 deg the band is [9.66, 10] N on tau1; the reference stays off both ends.
    assert b.lam_min < lam[2] < b.lam_max
    assert lam[2] == pytest.approx(0.5 * (b.lam_min + b.lam_max), rel=0.01)


def test_angle_only_preview_is_the_equilibrium_at_nominal_pretension():
    ref = ReferenceTrajectory([0.0, 1.0], ['theta'], [[90.0 * DEG], [70.0 * DEG]])
    b = StateReferenceBuilder(P, LIM, TS, 40)
    pv = b.build(ref, 0.3)
    assert pv.x_ref.shape == (40, 6) and pv.clamped == 0
    for j in (0, 17, 39):
        t = 0.3 + (j + 1) * TS
        th = (90.0 - 20.0 * t) * DEG
        assert pv.x_ref[j, 2] == pytest.approx(th)
        tau = M.tensions_for_lambda(P, th, 8.6 / P.L)
        np.testing.assert_allclose(pv.x_ref[j, :2], M.rho_for_tensions(P, th, tau), atol=1e-12)
        # The tensions of the reference state really are 8.6 N in norm and in equilibrium.
        tau_ref = M.cable_tensions(P, pv.x_ref[j, :2], th)
        assert np.linalg.norm(tau_ref) == pytest.approx(8.6)
        assert M.cable_torque(P, tau_ref, th) == pytest.approx(0.0, abs=1e-12)
    assert pv.x_ref[5, 5] == pytest.approx(-20.0 * DEG)


def test_preview_velocities_come_from_differentiating_the_preview():
    # A quintic without velocities: the central differences match its derivative.
    t = np.linspace(0.0, 1.0, 201)
    s = t
    pos = (10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5) * (-45.0 * DEG) + 90.0 * DEG
    vel = (30 * s ** 2 - 60 * s ** 3 + 30 * s ** 4) * (-45.0 * DEG)
    ref = ReferenceTrajectory(t, ['theta'], pos[:, None])
    pv = StateReferenceBuilder(P, LIM, TS, 40).build(ref, 0.2)
    tq = 0.2 + TS * np.arange(1, 41)
    np.testing.assert_allclose(pv.x_ref[:, 5], np.interp(tq, t, vel), atol=0.02)
    # rho_dot consistent with rho
    np.testing.assert_allclose(pv.x_ref[1:-1, 3], (pv.x_ref[2:, 0] - pv.x_ref[:-2, 0]) / (2 * TS),
                               rtol=1e-9, atol=1e-12)


def test_angles_outside_the_feasible_range_are_clamped_and_counted():
    ref = ReferenceTrajectory([0.0], ['theta'], [[30.0 * DEG]])
    b = StateReferenceBuilder(P, LIM, TS, 10)
    pv = b.build(ref, 0.0)
    lo, _ = M.feasible_angle_range(LIM)
    assert pv.clamped == 10 and b.clamped_total == 10
    np.testing.assert_allclose(pv.x_ref[:, 2], lo, atol=1e-8)
    tau = np.array([M.cable_tensions(P, x[:2], x[2]) for x in pv.x_ref])
    assert np.all(tau >= LIM.tau_min - 1e-6) and np.all(tau <= LIM.tau_max + 1e-6)
    assert np.all(np.isfinite(pv.x_ref))


def test_cable_references_are_used_as_given_and_theta_follows_from_equilibrium():
    th = 70.0 * DEG
    rho_i = M.rho_for_tensions(P, th, M.tensions_for_lambda(P, th, 8.6 / P.L))
    lam_max = M.lambda_bounds(P, th, LIM).lam_max
    rho_f = M.rho_for_tensions(P, th, M.tensions_for_lambda(P, th, lam_max))
    ref = ReferenceTrajectory([0.0, 10.0], ['cable_1', 'cable_2'], [rho_i, rho_f])
    pv = StateReferenceBuilder(P, LIM, TS, 40).build(ref, 5.0)
    t = 5.0 + TS * np.arange(1, 41)
    rho = rho_i + (t[:, None] / 10.0) * (rho_f - rho_i)
    np.testing.assert_allclose(pv.x_ref[:, :2], rho, atol=1e-12)
    np.testing.assert_allclose(pv.x_ref[:, 2], equilibrium_angles(P, rho))
    # Linear motion between rho^i and rho^f keeps the equilibrium angle (both at 70 deg)
    # only approximately; it stays within a small fraction of a degree.
    assert np.max(np.abs(pv.x_ref[:, 2] - th)) < 0.5 * DEG
    np.testing.assert_allclose(pv.x_ref[:, 3:5], np.broadcast_to((rho_f - rho_i) / 10.0,
                                                                   (40, 2)), rtol=1e-6)


def test_one_cable_with_the_angle_completes_the_other_in_equilibrium():
    th = 80.0 * DEG
    tau = M.tensions_for_lambda(P, th, 8.0 / P.L)
    rho = M.rho_for_tensions(P, th, tau)
    ref = ReferenceTrajectory([0.0], ['theta', 'cable_1'], [[th, rho[0]]])
    pv = StateReferenceBuilder(P, LIM, TS, 3).build(ref, 0.0)
    np.testing.assert_allclose(pv.x_ref[0, :2], rho, atol=1e-12)


def test_a_reference_that_does_not_define_the_state_is_refused():
    ref = ReferenceTrajectory([0.0], ['cable_1'], [[0.0]])
    with pytest.raises(ValueError, match='give theta'):
        StateReferenceBuilder(P, LIM, TS, 3).build(ref, 0.0)


@pytest.mark.parametrize('kwargs, match', [
    ({'margin_fraction': math.nan}, 'margin_fraction'),
    ({'margin_fraction': -0.01}, 'margin_fraction'),
    ({'margin_fraction': 0.51}, 'margin_fraction'),
    ({'max_margin': -1.0}, 'max_margin'),
    ({'max_margin': math.nan}, 'max_margin'),
    ({'max_margin': math.inf}, 'max_margin'),
    ({'pretension': math.inf}, 'pretension'),
    ({'pretension': -8.6}, 'pretension'),
    ({'pretension': '8.6'}, 'pretension'),
    ({'sample_time': math.nan}, 'sample_time'),
    ({'sample_time': 0.0}, 'sample_time'),
    ({'horizon': 0}, 'horizon'),
    ({'horizon': 2.5}, 'horizon'),
    ({'horizon': math.nan}, 'horizon'),
])
def test_builder_arguments_are_checked_naming_them(kwargs, match):
    args = {'sample_time': TS, 'horizon': 10, **kwargs}
    with pytest.raises(ValueError, match=match):
        StateReferenceBuilder(P, LIM, **args)


def test_the_margins_keep_the_pretension_inside_the_limits():
    # margin_fraction 0.5 is the band's middle; a negative max_margin is refused (above), so
    # the reference never leaves [tau_min, tau_max].
    th = np.linspace(45.0, 135.0, 19) * DEG
    for frac, mm in ((0.0, 0.0), (0.5, 100.0), (0.25, 0.5)):
        b = StateReferenceBuilder(P, LIM, TS, 3, pretension=50.0, margin_fraction=frac,
                                  max_margin=mm)
        tau = np.array([M.cable_tensions(P, r, t) for r, t in
                        zip(b.cable_reference(th), th, strict=True)])
        assert np.all(tau >= LIM.tau_min - 1e-9) and np.all(tau <= LIM.tau_max + 1e-9)


def _rho(theta_deg, tau):
    return M.rho_for_tensions(P, theta_deg * DEG, np.asarray(tau, dtype=float))


@pytest.mark.parametrize('names, pos, match', [
    (['cable_1', 'cable_2'], [[5.0, -5.0]], 'angle of 268.4 deg'),
    (['cable_1', 'cable_2'], [[*_rho(90.0, (8.0, 8.0))], [*_rho(170.0, (8.0, 8.0))]],
     r'point 1 \(t = 1 s\) asks for an angle of 191.0 deg'),
    (['theta', 'cable_1', 'cable_2'], [[170.0 * DEG, *_rho(170.0, (8.0, 8.0))]],
     'angle of 170.0 deg'),
    (['cable_1', 'cable_2'], [[*_rho(90.0, (12.0, 12.0))]], r'tensions \[12.0, 12.0\] N'),
    (['theta', 'cable_1', 'cable_2'], [[90.0 * DEG, *_rho(90.0, (3.0, 6.0))]],
     r'tensions \[3.0, 6.0\] N at 90.0 deg'),
    (['theta', 'cable_2'], [[90.0 * DEG, _rho(90.0, (11.0, 11.0))[1]]], 'tensions'),
])
def test_infeasible_cable_references_are_refused_naming_the_point(names, pos, match):
    ref = ReferenceTrajectory(np.arange(len(pos), dtype=float), names, pos)
    with pytest.raises(ValueError, match=match):
        StateReferenceBuilder(P, LIM, TS, 10).check_reference(ref)


def test_feasible_references_pass_the_check_including_the_shipped_experiments():
    from tensegrity_mpc.experiments import definitions as E
    b = StateReferenceBuilder(P, LIM, TS, 10)
    b.check_reference(ReferenceTrajectory([0.0], ['theta'], [[170.0 * DEG]]))  # clamped
    exps = [E.stiffness_experiment(P, LIM), E.stiffness_probe_experiment(P, LIM)]
    segs = [s for e in exps for s in e.segments]
    assert any('cable_1' in s.joint_names for s in segs)
    for s in segs:
        b.check_reference(ReferenceTrajectory(s.times, s.joint_names, s.positions,
                                              s.velocities))


@pytest.mark.parametrize('names, pos', [
    (['cable_1', 'cable_2'], [[5.0, -5.0]]),
    (['cable_1', 'cable_2'], [[*_rho(170.0, (8.0, 8.0))]]),
    (['theta', 'cable_1', 'cable_2'], [[170.0 * DEG, *_rho(170.0, (8.0, 8.0))]]),
])
def test_an_unchecked_cable_reference_outside_the_range_gets_the_cables_of_the_clamped_angle(
        names, pos):
    b = StateReferenceBuilder(P, LIM, TS, 10)
    pv = b.build(ReferenceTrajectory([0.0], names, pos), 0.0)
    _, hi = b.theta_range
    assert pv.clamped == 10 and b.clamped_total == 10
    np.testing.assert_allclose(pv.x_ref[:, 2], hi, atol=1e-8)
    # consistent: the cables hold the clamped angle, with tensions inside the limits
    np.testing.assert_allclose(equilibrium_angles(P, pv.x_ref[:, :2]), pv.x_ref[:, 2],
                               atol=1e-9)
    tau = np.array([M.cable_tensions(P, x[:2], x[2]) for x in pv.x_ref])
    assert np.all(tau >= LIM.tau_min - 1e-6) and np.all(tau <= LIM.tau_max + 1e-6)
    assert np.all(np.isfinite(pv.x_ref))
