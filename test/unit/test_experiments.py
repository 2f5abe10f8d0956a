# SPDX-License-Identifier: Apache-2.0
"""Experiment definitions: trajectories, tension references, phases."""

import math

import numpy as np
import pytest

from tensegrity_mpc import model as M
from tensegrity_mpc.experiments import definitions as E

P = M.MechanismParams()
LIM = M.TensionLimits()
DEG = math.pi / 180


def test_quintic_is_rest_to_rest_and_its_velocity_is_the_derivative():
    t = np.linspace(0, 5, 5001)
    pos, vel = E.quintic(t, 5.0, 1.0, 0.5)
    assert pos[0] == 1.0 and pos[-1] == pytest.approx(0.5)
    assert vel[0] == 0.0 and vel[-1] == pytest.approx(0.0, abs=1e-12)
    np.testing.assert_allclose(np.gradient(pos, t)[1:-1], vel[1:-1], atol=1e-5)
    # peak speed of a quintic is 15/8 of the mean speed
    assert np.abs(vel).max() == pytest.approx(15 / 8 * 0.5 / 5.0, rel=1e-6)


@pytest.mark.parametrize('theta_deg', [45, 60, 70, 90, 120, 135])
def test_pretension_reference_stays_strictly_inside_the_tension_band(theta_deg):
    th = theta_deg * DEG
    tau = M.tensions_for_lambda(P, th, E.pretension_lambda(P, th, LIM))
    assert np.all(tau > LIM.tau_min) and np.all(tau < LIM.tau_max)
    assert M.cable_torque(P, tau, th) == pytest.approx(0.0, abs=1e-12)


def test_pretension_is_nominal_where_the_band_allows_and_off_the_limits_at_45_degrees():
    lam70 = E.pretension_lambda(P, 70 * DEG, LIM)
    assert P.L * lam70 == pytest.approx(E.DEFAULT_PRETENSION)
    b = M.lambda_bounds(P, 45 * DEG, LIM)
    lam45 = E.pretension_lambda(P, 45 * DEG, LIM)
    width = b.lam_max - b.lam_min
    assert b.lam_min + 0.2 * width < lam45 < b.lam_max - 0.2 * width


def test_stiffness_experiment_modulates_from_end_of_tracking_to_lambda_max():
    exp = E.get_experiment('stiffness_70deg', P, LIM)
    assert exp.extra['k_theta_i'] == pytest.approx(0.985, abs=2e-3)
    assert exp.extra['k_theta_f'] == pytest.approx(0.895, abs=2e-3)
    seg = exp.segment_at(exp.duration)
    assert seg.joint_names == ('theta', 'cable_1', 'cable_2')
    rho_end = seg.positions[-1, 1:]
    tau_end = M.cable_tensions(P, rho_end, 70 * DEG)
    assert max(tau_end) == pytest.approx(LIM.tau_max)
    assert exp.mode_at(exp.duration - 1) == 'stiffness' and exp.mode_at(1.0) == 'tracking'


@pytest.mark.parametrize('name', E.EXPERIMENTS)
def test_phases_tile_the_experiment(name):
    exp = E.get_experiment(name, P, LIM)
    assert exp.phases[0].start == 0.0 and exp.phases[-1].end == pytest.approx(exp.duration)
    for a, b in zip(exp.phases, exp.phases[1:], strict=False):
        assert a.end == b.start


def test_tracking_experiments_use_the_fast_preset_for_short_trajectories():
    assert E.get_experiment('track_30s', P, LIM).mode_at(0) == 'tracking'
    assert E.get_experiment('track_1s', P, LIM).mode_at(0) == 'tracking_fast'


def test_unknown_experiment_names_list_the_known_ones():
    with pytest.raises(ValueError, match='known: track_30s'):
        E.expand(['track_2s'])
    assert E.expand(['paper']) == list(E.GROUPS['paper'])


def test_lockstep_parameter_cache_rereads_an_edited_file_and_hands_out_copies(tmp_path):
    from tensegrity_mpc import config as cfgmod
    from tensegrity_mpc.experiments.lockstep import _load_params
    shipped = sorted(str(p) for p in cfgmod.config_dir().glob('*.yaml') if p.name != 'hw.yaml')
    extra = tmp_path / 'override.yaml'
    files = shipped + [str(extra)]
    for horizon in (30, 25):
        # A different size as well as a new mtime: the edit is seen even on coarse clocks.
        extra.write_text('/**/mpc_controller:\n  ros__parameters:\n'
                         f'    horizon_p: {horizon}\n    horizon_u: {horizon}\n' + '#' * horizon)
        got = _load_params('mpc_controller', files)
        assert got == cfgmod.load_params('mpc_controller', files)
        assert got['horizon_p'] == horizon
        got['solver']['backend'] = 'changed'          # must not reach the cache
        assert _load_params('mpc_controller', files)['solver']['backend'] != 'changed'
    assert _load_params('tension_loop', None) == cfgmod.load_params('tension_loop')


@pytest.mark.parametrize('kw, words', [
    ({'levels': 0}, ['levels']),
    ({'levels': 2.0}, ['levels']),
    ({'levels': True}, ['levels']),
    ({'torque': 0.0}, ['torque', '> 0']),
    ({'torque': float('nan')}, ['torque', 'finite']),
    ({'settle': -1.0}, ['settle', '>= 0']),
    ({'ramp': 0.0}, ['ramp']),
    ({'step_time': 0.001}, ['step_time']),
    ({'step_time': 1e9}, ['3600']),
    ({'tension_margin': -0.1}, ['tension_margin']),
    ({'theta_deg': 180.0}, ['theta_deg']),
    ({'theta_deg': 20.0}, ['theta', 'feasible']),
    ({'torque': 5.0}, ['torque', 'smaller']),
])
def test_stiffness_probe_refuses_bad_arguments_naming_them(kw, words):
    # experiment_args come from users (JSON): a one-line error naming the value, never a
    # numpy exception or a multi-terabyte allocation
    with pytest.raises(ValueError) as info:
        E.stiffness_probe_experiment(P, LIM, **kw)
    for w in words:
        assert w in str(info.value), str(info.value)


def test_a_shorter_stiffness_experiment_keeps_its_shape():
    # experiment_args of stiffness_70deg (a short run for a test): the same protocol,
    # compressed; the default arguments are the paper's run
    assert E.build_experiment('stiffness_70deg', P, LIM, args={}).duration == \
        E.get_experiment('stiffness_70deg', P, LIM).duration == 42.0
    short = E.build_experiment('stiffness_70deg', P, LIM,
                               args={'track_time': 4.0, 'hold_time': 1.0,
                                     'modulation_time': 5.0})
    full = E.get_experiment('stiffness_70deg', P, LIM)
    assert short.duration == pytest.approx(10.0)
    assert [(ph.start, ph.end) for ph in short.phases] == [(0.0, 4.0), (4.0, 5.0), (5.0, 10.0)]
    assert [ph.mode for ph in short.phases] == [ph.mode for ph in full.phases]
    # same start and end: 90 deg at the tracking pretension -> 70 deg at lambda_max
    np.testing.assert_allclose(short.tau0, full.tau0)
    np.testing.assert_allclose(short.extra['tau_f'], full.extra['tau_f'])
    np.testing.assert_allclose(short.segments[1].positions[-1], full.segments[1].positions[-1])


@pytest.mark.parametrize('kw, words', [
    ({'track_time': 0.0}, ['track_time']),
    ({'modulation_time': float('nan')}, ['modulation_time', 'finite']),
    ({'hold_time': -1.0}, ['hold_time']),
    ({'theta_deg': 200.0}, ['theta_deg']),
    ({'track_time': 1e9}, ['3600']),
    ({'theta_deg': True}, ['theta_deg']),
])
def test_stiffness_experiment_refuses_bad_arguments_naming_them(kw, words):
    with pytest.raises(ValueError) as info:
        E.build_experiment('stiffness_70deg', P, LIM, args=kw)
    for w in words:
        assert w in str(info.value), str(info.value)
