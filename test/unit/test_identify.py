# SPDX-License-Identifier: Apache-2.0
"""Identification (issue 16): recovery, refusal, parameter file, a safe experiment.

The fit recovers known parameters, refuses bad ones and writes a parameter file the
configuration loader reads; the identify experiment stays inside the limits.

The synthetic data come from a simulator written here from the model's equations (motor
with a PI velocity drive, eq. 9; bar, eq. 8; sensors), not from the fit's own model code.
The 11-seed acceptance is ``python -m tensegrity_mpc.identification.check`` (README).
"""

import json
import math

import numpy as np
import pytest

from tensegrity_mpc import config as cfgmod
from tensegrity_mpc import model as M
from tensegrity_mpc.experiments import definitions as E
from tensegrity_mpc.identification import fit as F
from tensegrity_mpc.identification import identify as ID

P = M.MechanismParams()
LIM = M.TensionLimits()
TS = 0.007
Q_ENC = 2 * math.pi / 1600
Q_MOT = 2 * math.pi / (2048 * 19)

TRUE = dict(k=500.0, m=0.09, I_m=3.8e-4, C_v=1.3e-3, g=(1.008, 0.993), o=(0.05, -0.04),
            cc=(4e-3, 6e-3), cj=2e-4, kp=0.15, ki=15.0)


def _synthetic(true, seconds=60.0, seed=1, noise=0.03, vs=0.05):
    """Simulate the rig from eq. (8), (9) and a PI drive; return a Record and the cables.

    Commands: each motor follows smooth moves between cable positions of several
    equilibria, with 30 ms steps (free oscillations) and small random velocity steps.
    RK4 at 0.5 ms (the fit integrates differently: ZOH transfer functions, RK4 at 7 ms).
    """
    rng = np.random.default_rng(seed)
    k, J = true['k'], 5.0 / 3.0 * true['m'] * P.L ** 2
    Im, Cv, kp, ki, cj = true['I_m'], true['C_v'], true['kp'], true['ki'], true['cj']
    R, L = P.R, P.L
    n = int(seconds / TS)
    # planned cable positions: a few equilibria, moved between in 4 s, 0.4 N steps
    pts = [(90, 7.0), (70, 8.0), (110, 7.5), (60, 7.5), (90, 9.0), (120, 7.5)]
    t = np.arange(n) * TS
    plan = np.zeros((n, 2))
    seg = seconds / len(pts)
    for j, (deg, mag) in enumerate(pts):
        th = math.radians(deg)
        tau = mag * np.array([math.cos(th / 2), math.sin(th / 2)])
        rho = np.array([tau[0] / P.k - 2 * L * math.cos(th / 2) + L * math.sqrt(2),
                        tau[1] / P.k - 2 * L * math.sin(th / 2) + L * math.sqrt(2)])
        sel = t >= j * seg
        if j == 0:
            plan[:] = rho
            continue
        prev = plan[np.argmax(sel) - 1].copy()
        s = np.clip((t[sel] - j * seg) / 4.0, 0, 1)
        plan[sel] = prev + (10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5)[:, None] * (rho - prev)
        for m_, a in enumerate((5.0, 6.5)):
            on = t >= j * seg + a
            plan[on, m_] += 0.4 / P.k * np.clip((t[on] - j * seg - a) / 0.03, 0, 1)
    cmd = np.gradient(plan, TS, axis=0) / R
    cmd += np.repeat(rng.normal(0.0, 0.15, (n // 10 + 1, 2)), 10, axis=0)[:n]
    h = 0.0005
    sub = int(round(TS / h))
    th0 = M.equilibrium_angle(P, plan[0])
    dl = np.array([plan[0, 0] + 2 * L * math.cos(th0 / 2) - L * math.sqrt(2),
                   plan[0, 1] + 2 * L * math.sin(th0 / 2) - L * math.sqrt(2)])
    x = np.array([plan[0, 0] / R, plan[0, 1] / R, 0, 0, R * k * dl[0], R * k * dl[1], th0, 0])

    def f(x, c):
        a1, a2, w1, w2, z1, z2, th, om = x
        hh = th / 2
        t1 = k * (R * a1 + 2 * L * math.cos(hh) - L * math.sqrt(2))
        t2 = k * (R * a2 + 2 * L * math.sin(hh) - L * math.sqrt(2))
        u1 = kp * (c[0] - w1) + z1 - true['cc'][0] * math.tanh(w1 / vs)
        u2 = kp * (c[1] - w2) + z2 - true['cc'][1] * math.tanh(w2 / vs)
        return np.array([w1, w2, (u1 - Cv * w1 - R * t1) / Im, (u2 - Cv * w2 - R * t2) / Im,
                         ki * (c[0] - w1), ki * (c[1] - w2), om,
                         (L * (math.sin(hh) * t1 - math.cos(hh) * t2) - cj * om) / J])

    rows = []
    for i in range(n):
        a1, a2, _, _, _, _, th, _ = x
        tau = k * np.array([R * a1 + 2 * L * math.cos(th / 2) - L * math.sqrt(2),
                            R * a2 + 2 * L * math.sin(th / 2) - L * math.sqrt(2)])
        rows.append([np.round(th / Q_ENC) * Q_ENC, R * np.round(a1 / Q_MOT) * Q_MOT,
                     R * np.round(a2 / Q_MOT) * Q_MOT,
                     *(np.array(true['g']) * tau + np.array(true['o'])
                       + noise * rng.standard_normal(2))])
        c = cmd[i]
        for _ in range(sub):
            k1 = f(x, c)
            k2 = f(x + 0.5 * h * k1, c)
            k3 = f(x + 0.5 * h * k2, c)
            k4 = f(x + h * k3, c)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    a = np.array(rows)
    return F.Record('synthetic', TS, t, a[:, 0], a[:, 1:3], a[:, 3:5], cmd)


def _known(**kw):
    kw.setdefault('drive_kp', TRUE['kp'])
    kw.setdefault('drive_ki', TRUE['ki'])
    return F.Known(L=P.L, R=P.R, encoder_step=Q_ENC, motor_step=Q_MOT, friction_velocity=0.05,
                   **kw)


@pytest.fixture(scope='module')
def synthetic():
    return _synthetic(TRUE)


def _assert_recovered(res):
    """Assert the synthetic rig's k, m, I_m, C_v and load cells within the tests' tolerances."""
    e = {n: x.value for n, x in res.estimates.items()}
    assert e['k'] == pytest.approx(TRUE['k'], rel=0.005)
    assert e['m'] == pytest.approx(TRUE['m'], rel=0.01)
    assert e['I_m'] == pytest.approx(TRUE['I_m'], rel=0.03)
    assert e['C_v'] == pytest.approx(TRUE['C_v'], rel=0.2)
    for i in (1, 2):
        assert e[f'load_cell_gain_{i}'] == pytest.approx(TRUE['g'][i - 1], rel=0.003)
        assert e[f'load_cell_offset_{i}'] == pytest.approx(TRUE['o'][i - 1], abs=0.02)
    return e


@pytest.mark.slow
def test_fit_recovers_the_parameters_of_synthetic_data_from_the_equations(synthetic):
    res = F.identify([synthetic], _known(), P)
    e = _assert_recovered(res)
    for i in (1, 2):
        assert e[f'coulomb_{i}'] == pytest.approx(TRUE['cc'][i - 1], rel=0.1)
    assert e['joint_damping'] == pytest.approx(TRUE['cj'], rel=0.1)
    assert abs(e['encoder_offset']) < Q_ENC
    # the intervals are of the size of the errors (coverage over seeds: identify_check)
    for name, t in (('k', TRUE['k']), ('m', TRUE['m']),
                    ('load_cell_gain_1', TRUE['g'][0]), ('load_cell_offset_2', TRUE['o'][1])):
        est = res.estimates[name]
        assert abs(est.value - t) < est.hi - est.lo, name


def test_forces_are_known_only_up_to_one_factor_without_an_anchor():
    """Scale every force by s and the load-cell gains by 1/s: no measurement changes.

    doc/identification.md ("the scale"): hence the anchor.
    """
    s = 1.07
    scaled = dict(TRUE, k=TRUE['k'] * s, m=TRUE['m'] * s, I_m=TRUE['I_m'] * s,
                  C_v=TRUE['C_v'] * s, g=tuple(g / s for g in TRUE['g']),
                  cc=tuple(c * s for c in TRUE['cc']), cj=TRUE['cj'] * s, kp=TRUE['kp'] * s,
                  ki=TRUE['ki'] * s)
    a = _synthetic(TRUE, seconds=8.0, noise=0.0)
    b = _synthetic(scaled, seconds=8.0, noise=0.0)
    # identical up to floating-point rounding (a count may flip where theta sits on an edge)
    assert np.mean(np.abs(a.theta - b.theta) > 0.5 * Q_ENC) < 0.01
    assert np.allclose(a.rho, b.rho, atol=1e-9)
    assert np.allclose(a.tau, b.tau, atol=1e-9)
    # while the mechanism itself differs: k moved by 7 %
    assert not np.allclose(TRUE['k'], scaled['k'], rtol=0.05)


@pytest.mark.slow
def test_load_cell_anchor_gives_the_products_and_ratios(synthetic):
    res = F.identify([synthetic], _known(anchor='load-cells', drive_kp=None, drive_ki=None,
                                         bandwidth=TRUE['kp'] / TRUE['I_m'],
                                         integral_corner=TRUE['ki'] / TRUE['kp']), P)
    e = {n: x.value for n, x in res.estimates.items()}
    # g1 g2 = 1 by assumption; k g_i (what the cells see) and g1 / g2 are identified
    assert e['load_cell_gain_1'] * e['load_cell_gain_2'] == pytest.approx(1.0, abs=1e-9)
    for i in (1, 2):
        assert e['k'] * e[f'load_cell_gain_{i}'] == pytest.approx(
            TRUE['k'] * TRUE['g'][i - 1], rel=0.003)
    true_scale = math.sqrt(TRUE['g'][0] * TRUE['g'][1])
    assert e['k'] == pytest.approx(TRUE['k'] * true_scale, rel=0.005)


def _result(**values):
    base = {'k': 480.0, 'm': 0.1, 'J': P.J, 'I_m': 3.6e-4, 'C_v': 1e-3, 'coulomb_1': 5e-3,
            'coulomb_2': 5e-3, 'load_cell_gain_1': 1.0, 'load_cell_gain_2': 1.0,
            'load_cell_offset_1': 0.0, 'load_cell_offset_2': 0.0, 'encoder_offset': 0.0,
            'cable_offset_1': 0.0, 'cable_offset_2': 0.0, 'joint_damping': 2e-4}
    base.update(values)
    est = {n: F.Estimate(n, v, v * 0.99 if v > 0 else v - 1e-3, v * 1.01 if v > 0 else v + 1e-3,
                         '') for n, v in base.items()}
    return F.FitResult(est, bar={'rms': {'theta_rad': 1e-3, 'tau_n': 0.03}},
                       motor={'delay': 0, 'rms_rad': [1e-4, 1e-4], 'x': np.ones(6)})


@pytest.mark.parametrize('values, match', [
    ({'I_m': -1e-4}, 'I_m = -0.0001 is not positive'),
    ({'m': -0.05, 'J': -0.05 * 5 / 3 * P.L ** 2}, 'm = -0.05 is not positive'),
    ({'k': 150.0}, 'k = 150 is 0.312 x the nominal'),
    ({'load_cell_gain_2': 1.4}, 'load cell 2 gain 1.4'),
    ({'encoder_offset': math.radians(3.0)}, "the paper's 45 deg lies outside the equilibrium"),
])
def test_implausible_or_infeasible_values_are_refused(values, match):
    why = ID.check_plausible(_result(**values), P, LIM)
    assert any(match in w for w in why), why


def test_nominal_values_pass_the_checks():
    assert ID.check_plausible(_result(), P, LIM) == []


def test_softer_spring_that_leaves_no_stable_equilibrium_is_refused():
    """K_theta = k L^2 - L/2 |tau| <= 0 at lambda_max: independent of the 0.5x band."""
    lim = M.TensionLimits(4.0, 10.0)
    th = math.radians(45)
    tau = M.tensions_for_lambda(P, th, M.lambda_bounds(P, th, lim).lam_max)
    k_crit = 0.5 * P.L * (math.cos(th / 2) * tau[0] + math.sin(th / 2) * tau[1]) / P.L ** 2
    why = ID.check_plausible(_result(k=0.9 * k_crit), P, lim)
    assert any('K_theta' in w for w in why) and any('x the nominal' in w for w in why)


def test_cli_refuses_to_write_and_exits_non_zero(tmp_path, monkeypatch, capsys):
    rec = _synthetic(TRUE, seconds=12.0)
    log = _as_runlog(rec)
    path = tmp_path / 'identify.npz'
    log.save_npz(str(path))
    monkeypatch.setattr(F, 'identify', lambda *a, **k: _result(I_m=-2e-4))
    code = ID.main([str(path), '--drive-gains', '0.15', '15', '--out', str(tmp_path / 'o'),
                    '--quiet'])
    assert code == ID.EXIT_REFUSED
    assert not (tmp_path / 'o' / ID.PARAMS_FILE).exists()
    assert 'refused to write a parameter file' in capsys.readouterr().err
    assert 'Refused' in (tmp_path / 'o' / 'report.md').read_text()


def test_cli_needs_drive_gains_for_the_drive_anchor(tmp_path, capsys):
    code = ID.main([str(tmp_path / 'x.npz'), '--out', str(tmp_path / 'o')])
    assert code == 2 and 'anchor drive needs the drive gains' in capsys.readouterr().err


def _as_runlog(rec, truth_garbage=True):
    from tensegrity_mpc.analysis.runlog import RunLog
    log = RunLog.allocate('identify', rec.ts, len(rec))
    log.data['t'][:] = rec.t
    log.data['theta_meas'][:] = rec.theta
    log.data['rho_meas'][:] = rec.rho
    log.data['tau_meas'][:] = rec.tau
    log.data['motor_vel_cmd'][:] = rec.cmd
    if truth_garbage:
        log.data['theta_true'][:] = 1e3
        log.data['tau_true'][:] = -1e3
        log.meta['plant_true_params'] = {'k': -1.0}
    return log


def test_the_fit_reads_only_measured_series():
    rec = _synthetic(TRUE, seconds=2.0)
    a = F.Record.from_runlog(_as_runlog(rec, truth_garbage=False))
    b = F.Record.from_runlog(_as_runlog(rec, truth_garbage=True))
    for name in ('t', 'theta', 'rho', 'tau', 'cmd'):
        assert np.array_equal(getattr(a, name), getattr(b, name))


def test_parameter_file_round_trips_through_load_params(tmp_path):
    res = _result(k=471.5, m=0.0953, I_m=3.48e-4, C_v=1.05e-3, load_cell_gain_1=0.994,
                  load_cell_gain_2=1.009, load_cell_offset_1=-0.05, load_cell_offset_2=0.07,
                  encoder_offset=2.0 * Q_ENC)
    text = ID.param_document(res, ['bag'], ((0.02, 1.001), (0.0, 1.0)), Q_ENC)
    f = tmp_path / ID.PARAMS_FILE
    f.write_text(text)
    shipped = [str(p) for p in sorted(cfgmod.config_dir().glob('*.yaml'))]
    ctrl = cfgmod.load_params('mpc_controller', shipped + [str(f)])
    p, _, _ = cfgmod.mechanism_from_params(ctrl)
    assert (p.k, p.m, p.I_m) == (471.5, 0.0953, 3.48e-4)
    # the motor's C_v is reported, not given to the torque MPC, whose C_v is a tuning constant
    # of its motor block (doc/identification.md): the controller keeps the shipped value
    assert p.C_v == P.C_v != 1.05e-3
    assert 'C_v (0.00105 N m s/rad) is reported, not written' in text
    assert p.L == P.L and p.R == P.R
    assert cfgmod.load_params('experiment', shipped + [str(f)])['mechanism']['k'] == 471.5
    # the simulated plant keeps the nominal mechanism it draws its rig around
    assert cfgmod.load_params('plant_sim', shipped + [str(f)])['mechanism']['k'] == 480.0
    hw = cfgmod.load_params('hw_interface', shipped + [str(f)])
    assert hw['encoder']['zero_counts'] == 2
    # the composed calibration turns a reading back into the true tension
    for i, (o0, g0) in enumerate(((0.02, 1.001), (0.0, 1.0))):
        g, o = (0.994, 1.009)[i], (-0.05, 0.07)[i]
        tau_true = 7.3
        tau_m = g * tau_true + o                  # what the fit saw (through calibration 0)
        reading = tau_m / g0 + o0                 # the raw reading behind it
        cal = hw['load_cells']
        assert cal['gain'][i] * (reading - cal['offset'][i]) == pytest.approx(tau_true,
                                                                              abs=1e-5)


def test_unexcited_values_are_left_out_of_the_parameter_file():
    res = _result(k=471.5)
    res.estimates['I_m'].excited = False
    text = ID.param_document(res, ['bag'])
    assert 'k: 471.5' in text and 'I_m' not in text


def test_identify_experiment_stays_inside_the_limits_and_under_two_minutes():
    exp = E.get_experiment('identify', P, LIM)
    assert exp.duration < 120.0
    assert exp.mode_at(1.0) == 'identify'
    lo, hi = M.feasible_angle_range(LIM)
    for seg in exp.segments:
        for rho in seg.positions[:, 1:]:
            th = M.equilibrium_angle(P, rho)
            assert lo < th < hi
            tau = M.cable_tensions(P, rho, th)
            assert LIM.tau_min + 0.3 < tau.min() and tau.max() < LIM.tau_max - 0.3


def test_identify_experiment_runs_with_the_velocity_formulation_by_default():
    assert E.PREFERRED_FORMULATION['identify'] == 'velocity'


@pytest.mark.slow
@pytest.mark.parametrize('seed', [4])
def test_identification_on_the_simulated_plant(tmp_path, seed):
    """Identify the realistic plant from a short identify experiment in lockstep.

    Fitted from the RunLog, judged against Plant.truth() with the issue's tolerances.
    """
    from tensegrity_mpc.experiments.lockstep import build_stack, ClosedLoop
    from tensegrity_mpc.identification.check import judge, truth
    stack = build_stack(seed, 'realistic', 'velocity')
    exp = E.identify_experiment(stack.p, stack.limits, points=E.IDENTIFY_POINTS[:6])
    log = ClosedLoop(stack).run(exp)
    path = tmp_path / 'identify.npz'
    log.save_npz(str(path))
    assert ID.run([path], tmp_path, drive_gains=ID.sim_drive_gains(seed), quiet=True) == 0
    doc = json.loads((tmp_path / 'identification.json').read_text())
    judged = judge(doc['estimates'], truth(seed))
    bad = {n: j for n, j in judged.items() if not j['ok']}
    assert not bad
    assert doc['validation']['identified']['tau_rms_n'][0] < 0.5 * \
        doc['validation']['nominal']['tau_rms_n'][0]
    assert (tmp_path / 'fit_bar.png').stat().st_size > 10_000
    assert 'Validation on held-out data' in (tmp_path / 'report.md').read_text()


def _write_bag(path, rec, drop=(), no_cmd=()):
    """Write rec as a recorder would: joint_states (stamped) and commands after them."""
    import bagtools as B

    from tensegrity_mpc.analysis.bag_io import BagWriter, NAMESPACE
    w = BagWriter(path)
    for k in range(len(rec)):
        s_ns = B.T0_NS + int(round(k * TS * 1e9))
        log_ns = 5_000_000_000 + int(round(k * TS * 1e9))
        if k not in drop:
            js = B.T['sensor_msgs/msg/JointState'](
                header=B.header(s_ns), name=['theta', 'cable_1', 'cable_2'],
                position=np.array([rec.theta[k], rec.rho[k, 0], rec.rho[k, 1]]),
                velocity=np.zeros(3), effort=np.array([0.0, rec.tau[k, 0], rec.tau[k, 1]]))
            w.write(f'{NAMESPACE}/joint_states', log_ns, B.ser(js))
        # the command answering sample k arrives 2 ms after it (also when the recorder
        # lost the sample: commands are reliable)
        if k not in no_cmd:
            w.write(f'{NAMESPACE}/motor_velocity_command', log_ns + 2_000_000,
                    B.ser(B.array(rec.cmd[k])))
    w.close()


def test_a_bag_is_read_onto_the_sample_grid_with_lost_samples_marked(tmp_path):
    rec = _synthetic(TRUE, seconds=4.0)
    drop = {100, 101, 300}
    _write_bag(tmp_path / 'b', rec, drop)
    got = ID.record_from_bag(tmp_path / 'b')
    assert len(got) == len(rec) and got.ts == pytest.approx(TS)
    assert np.array_equal(got.cmd, rec.cmd)
    keep = np.ones(len(rec), bool)
    keep[list(drop)] = False
    assert np.array_equal(got.theta[keep], rec.theta[keep])
    assert np.allclose(got.rho[keep], rec.rho[keep]) and np.allclose(got.tau[keep], rec.tau[keep])
    # lost rows and the half second after each gap are left out of the fit
    assert not got.valid[100] and not got.valid[101 + 50] and got.valid[101 + 80]
    assert not got.valid[300] and got.valid[299]


def test_a_stall_without_commands_is_left_out_and_restarts_the_motor_window(tmp_path):
    """A stall is left out and restarts the motor block's window constant.

    Rows that got no fresh command (the controller stalled; the drive held or its watchdog
    stopped, the bag does not say which) are left out with the settling after them.
    """
    rec = _synthetic(TRUE, seconds=4.0)
    _write_bag(tmp_path / 'b', rec, no_cmd=set(range(200, 210)))
    got = ID.record_from_bag(tmp_path / 'b')
    assert got.valid[198] and not got.valid[199] and not got.valid[209]
    assert not got.valid[210 + 60] and got.valid[210 + 80]
    assert np.flatnonzero(got.breaks).tolist() == [210]
    assert np.array_equal(got.cmd[200:210], np.repeat(rec.cmd[199:200], 10, axis=0))
    # the motor block gives the stretch after the stall a constant of its own
    y, A, nwin = F._motor_design([got], 0, TRUE['I_m'], TRUE['C_v'], TRUE['kp'], TRUE['ki'],
                                 _known(), 0, 0, 6.0, 1.0, 0.0)
    assert nwin == 2


def test_a_can_rig_bag_gets_the_commands_as_sent_with_each_sync(tmp_path):
    """On the CAN rig a command reaches the drives at the first SYNC after it arrives.

    The controller answers sample k 4-9 ms after its SYNC (a 7 ms period): the drives apply
    it from SYNC k+1, or from k+2 when it came late, and the recorder cannot tell which
    from its arrival. hw_interface records what it sent with each SYNC
    (``hw_interface/motor_velocity_applied``, stamped as that SYNC's sample), and the
    fit's command for row k is exactly that, lost joint_states rows included. With only the
    controller's topic, 1 in 6 rows here got a command that acted one sample later.
    """
    import bagtools as B

    from tensegrity_mpc.analysis.bag_io import BagWriter, NAMESPACE
    rec = _synthetic(TRUE, seconds=4.0)
    n = len(rec)
    rng = np.random.default_rng(3)
    answer = rec.cmd + 0.01 * np.arange(n)[:, None]     # every answer differs
    late = rng.random(n) < 1 / 6                          # arrives after the next SYNC
    lat_ns = np.where(late, rng.uniform(7.2e6, 9e6, n), rng.uniform(4e6, 6.8e6, n))
    applied = np.zeros((n, 2))
    for j in range(1, n):                                 # what the drives got at SYNC j
        arrived = [k for k in range(max(0, j - 3), j) if k * TS * 1e9 + lat_ns[k]
                   < j * TS * 1e9]
        applied[j] = answer[max(arrived)] if arrived else applied[j - 1]
    w = BagWriter(tmp_path / 'b')
    for k in range(n):
        s_ns = B.T0_NS + int(round(k * TS * 1e9))
        log_ns = 5_000_000_000 + int(round(k * TS * 1e9))
        if k != 100:    # the recorder lost one sample; the applied command is reliable
            js = B.T['sensor_msgs/msg/JointState'](
                header=B.header(s_ns), name=['theta', 'cable_1', 'cable_2'],
                position=np.array([rec.theta[k], rec.rho[k, 0], rec.rho[k, 1]]),
                velocity=np.zeros(3), effort=np.array([0.0, rec.tau[k, 0], rec.tau[k, 1]]))
            w.write(f'{NAMESPACE}/joint_states', log_ns + 2_000_000, B.ser(js))
        ap = B.T['sensor_msgs/msg/JointState'](
            header=B.header(s_ns), name=['motor_1', 'motor_2'], position=np.zeros(0),
            velocity=applied[k].copy(), effort=np.zeros(0))
        w.write(f'{NAMESPACE}/hw_interface/motor_velocity_applied', log_ns + 2_000_000,
                B.ser(ap))
        w.write(f'{NAMESPACE}/motor_velocity_command', log_ns + int(lat_ns[k]),
                B.ser(B.array(answer[k])))
    w.close()
    got = ID.record_from_bag(tmp_path / 'b')
    assert len(got) == n
    assert np.array_equal(got.cmd, applied)
    assert not got.breaks.any() and got.valid[99] and not got.valid[100]


@pytest.mark.parametrize('with_applied', [True, False])
def test_a_plant_sim_bag_is_fitted_through_a_controller_stall_with_what_the_plant_applied(
        tmp_path, with_applied):
    """plant_sim records what each period ran on (``plant_sim/motor_velocity_applied``).

    The controller stalls for 20 samples: the plant holds its last command for the
    watchdog's 5 periods, then stops the motors. The controller's topic says only that no
    command came, so without the plant's record those rows and the settling after them are
    left out (a slow machine lost half a 98 s identify run that way); with it the fit gets
    exactly what the plant did and keeps every row.
    """
    import bagtools as B

    from tensegrity_mpc.analysis.bag_io import BagWriter, NAMESPACE
    rec = _synthetic(TRUE, seconds=4.0)
    n = len(rec)
    answer = rec.cmd + 0.01 * np.arange(n)[:, None]
    stall = range(200, 220)
    applied = answer.copy()
    applied[200:205] = answer[199]          # held
    applied[205:220] = 0.0                  # watchdog
    w = BagWriter(tmp_path / 'b')
    for k in range(n):
        s_ns = B.T0_NS + int(round(k * TS * 1e9))
        log_ns = 5_000_000_000 + int(round(k * TS * 1e9))
        js = B.T['sensor_msgs/msg/JointState'](
            header=B.header(s_ns), name=['theta', 'cable_1', 'cable_2'],
            position=np.array([rec.theta[k], rec.rho[k, 0], rec.rho[k, 1]]),
            velocity=np.zeros(3), effort=np.array([0.0, rec.tau[k, 0], rec.tau[k, 1]]))
        w.write(f'{NAMESPACE}/joint_states', log_ns + 1_000_000, B.ser(js))
        if k not in stall:
            w.write(f'{NAMESPACE}/motor_velocity_command', log_ns + 4_000_000,
                    B.ser(B.array(answer[k])))
        if with_applied:
            ap = B.T['sensor_msgs/msg/JointState'](
                header=B.header(s_ns), name=['motor_1', 'motor_2'], position=np.zeros(0),
                velocity=applied[k].copy(), effort=np.zeros(0))
            w.write(f'{NAMESPACE}/plant_sim/motor_velocity_applied',
                    log_ns + TS * 1e9 + 1_500_000, B.ser(ap))
    w.close()
    got = ID.record_from_bag(tmp_path / 'b')
    assert len(got) == n
    if with_applied:
        assert np.array_equal(got.cmd, applied)
        assert got.valid.all() and not got.breaks.any()
    else:
        assert not got.valid[200:220].any() and got.breaks[220]
        assert np.count_nonzero(~got.valid) >= 20 + round(ID.GAP_SETTLE_S / TS)


def test_a_sync_sent_late_keeps_its_own_slot():
    """A SYNC 4.5 ms late rounds onto the next one's slot; it is the slot before (never early)."""
    ms = np.array([0.0, 7.0, 14.0 + 4.5, 21.0, 28.0, 42.2])
    got = ID._grid_slots((ms * 1e6).astype(np.int64), TS)
    assert got.tolist() == [0, 1, 2, 3, 4, 6]


def test_a_bag_gets_the_configured_period_when_its_stamps_are_within_half_a_percent(tmp_path):
    """The SYNC cycle keeps the configured period on average; its stamps' median need not.

    An emulated-CAN run's median interval was 6.99955 ms; the motor block integrates the
    commands over the period, and the 64 ppm read as 2.6 % on k and the gains.
    """
    import bagtools as B

    from tensegrity_mpc.analysis.bag_io import BagWriter, NAMESPACE
    w = BagWriter(tmp_path / 'b')
    for k in range(300):
        s_ns = B.T0_NS + int(round(k * 6.99955e6))
        js = B.T['sensor_msgs/msg/JointState'](
            header=B.header(s_ns), name=['theta', 'cable_1', 'cable_2'],
            position=np.array([1.5, 0.0, 0.0]), velocity=np.zeros(3),
            effort=np.array([0.0, 6.0, 6.0]))
        w.write(f'{NAMESPACE}/joint_states', s_ns, B.ser(js))
        w.write(f'{NAMESPACE}/motor_velocity_command', s_ns + 2_000_000,
                B.ser(B.array(np.zeros(2))))
    w.close()
    assert ID.record_from_bag(tmp_path / 'b').ts == pytest.approx(6.99955e-3, rel=1e-6)
    assert ID.record_from_bag(tmp_path / 'b', 0.007).ts == 0.007
    assert ID.record_from_bag(tmp_path / 'b', 0.0071).ts == pytest.approx(6.99955e-3, rel=1e-6)


def test_a_bag_that_lost_many_samples_is_refused_with_the_reason(tmp_path):
    rec = _synthetic(TRUE, seconds=4.0)
    _write_bag(tmp_path / 'b', rec, set(range(10, len(rec), 20)))
    with pytest.raises(F.IdentificationError,
                       match=r'4.9 % of the samples are missing \(28 gaps.* 2 % of the run '
                             r'remains, at least 50 %'):
        ID.record_from_bag(tmp_path / 'b')


@pytest.mark.slow
def test_a_bag_with_a_few_gaps_is_fitted_without_the_windows_after_them(tmp_path, synthetic):
    """A few gaps (a loaded graph) no longer refuse the bag.

    3 % lost in 12 gaps of 2-45 samples: the fit skips the settling after each and still
    meets the tolerances; before, any bag above 2 % was refused.
    """
    n = len(synthetic)
    rng = np.random.default_rng(5)
    drop = set()
    for k, m in zip(np.linspace(600, n - 800, 12).astype(int),
                    [2, 4, 45, 2, 5, 45, 2, 4, 45, 2, 45, 45], strict=True):
        drop.update(range(int(k + rng.integers(0, 100)), int(k) + 100 + m)[:m])
    assert len(drop) / n > 0.02
    _write_bag(tmp_path / 'b', synthetic, drop)
    got = ID.record_from_bag(tmp_path / 'b')
    assert 0.5 < np.mean(got.valid) < 0.97
    _assert_recovered(F.identify([got], _known(), P))


def test_lockstep_applies_the_hw_interface_load_cell_calibration_of_a_parameter_file(tmp_path):
    from tensegrity_mpc.experiments.lockstep import build_stack
    f = tmp_path / 'cells.yaml'
    f.write_text('/**/hw_interface:\n  ros__parameters:\n    load_cells:\n'
                 '      offset: [0.1, -0.2]\n      gain: [0.99, 1.01]\n')
    shipped = [str(p) for p in sorted(cfgmod.config_dir().glob('*.yaml')) if p.name != 'hw.yaml']
    assert build_stack(0, params_files=shipped).load_cells is None
    off, gain = build_stack(0, params_files=shipped + [str(f)]).load_cells
    assert off.tolist() == [0.1, -0.2] and gain.tolist() == [0.99, 1.01]


def test_lockstep_tries_a_controller_file_on_the_same_rig_and_a_shared_one_on_another(tmp_path):
    """An identified.yaml is for the controller: the seed's rig stays the seed's rig.

    A ``/**`` mechanism section is the rig's description for every node, plant_sim's too,
    as on the graph (plant_sim reads its own section).
    """
    from tensegrity_mpc.experiments.lockstep import build_stack
    ctrl = tmp_path / 'ctrl.yaml'
    ctrl.write_text('/**/mpc_controller:\n  ros__parameters:\n    mechanism: {k: 450.0, '
                    'm: 0.12}\n')
    shared = tmp_path / 'shared.yaml'
    shared.write_text('/**:\n  ros__parameters:\n    mechanism: {k: 450.0}\n')
    shipped = [str(p) for p in sorted(cfgmod.config_dir().glob('*.yaml'))]
    base, tried, other = (build_stack(7, params_files=f) for f in (
        shipped, shipped + [str(ctrl)], shipped + [str(shared)]))
    assert (tried.p.k, tried.p.m) == (450.0, 0.12) and base.p.k == P.k
    assert tried.plant.true_params == base.plant.true_params
    # the seed's relative error, drawn around the shared file's k instead of the shipped one
    assert other.plant.true_params.k == pytest.approx(
        base.plant.true_params.k * 450.0 / P.k, rel=1e-12)
    assert other.p.k == 450.0


def _motor_only(seconds=30.0, seed=3, vs=0.05, cmd_step=0.0):
    """Pulley angles of two PI-driven motors with Coulomb friction, exact (no quantisation).

    The command reverses often (a slow sine through zero plus random steps), so the motors
    spend much of the time where friction is steep (C_c / v_s ~ 0.1 N m s/rad, 100 x C_v).
    RK4 at 0.25 ms on eq. (9) with the PI loop; the tension is a slow measured input.
    ``cmd_step``: the drives get the command rounded to it (a CAN drive's velocity unit);
    the record keeps the command as sent.
    """
    rng = np.random.default_rng(seed)
    Im, Cv, kp, ki, R = TRUE['I_m'], TRUE['C_v'], TRUE['kp'], TRUE['ki'], P.R
    n = int(seconds / TS)
    t = np.arange(n) * TS
    cmd = 0.4 * np.column_stack([np.sin(2 * math.pi * 0.3 * t), np.cos(2 * math.pi * 0.23 * t)])
    cmd += np.repeat(rng.normal(0.0, 0.1, (n // 20 + 1, 2)), 20, axis=0)[:n]
    tau = np.column_stack([6.0 + 0.5 * np.sin(2 * math.pi * 0.1 * t),
                           7.0 + 0.5 * np.cos(2 * math.pi * 0.13 * t)])
    sub = 28
    h = TS / sub
    rho = np.zeros((n, 2))
    for i in range(2):
        cc = TRUE['cc'][i]

        def f(w, z, c, load, cc=cc):
            e = c - w
            return (kp * e + z - Cv * w - R * load - cc * math.tanh(w / vs)) / Im, ki * e
        a, w, z = 0.0, 0.0, R * tau[0, i]
        for k in range(n):
            rho[k, i] = R * a
            c = cmd_step * round(cmd[k, i] / cmd_step) if cmd_step else cmd[k, i]
            t0, t1 = tau[k, i], tau[min(k + 1, n - 1), i]
            for j in range(sub):
                la, lm, lb = (t0 + (t1 - t0) * (j + s) / sub for s in (0.0, 0.5, 1.0))
                k1 = f(w, z, c, la)
                k2 = f(w + 0.5 * h * k1[0], z + 0.5 * h * k1[1], c, lm)
                k3 = f(w + 0.5 * h * k2[0], z + 0.5 * h * k2[1], c, lm)
                k4 = f(w + h * k3[0], z + h * k3[1], c, lb)
                a += h / 6 * (w + 2 * (w + 0.5 * h * k1[0]) + 2 * (w + 0.5 * h * k2[0])
                              + w + h * k3[0])
                w += h / 6 * (k1[0] + 2 * (k2[0] + k3[0]) + k4[0])
                z += h / 6 * (k1[1] + 2 * (k2[1] + k3[1]) + k4[1])
    return F.Record('motors', TS, t, np.full(n, math.pi / 2), rho, tau, cmd)


@pytest.mark.slow
def test_motor_block_is_unbiased_where_friction_is_steep():
    """Exact data, true drive gains: the motor block must return the true I_m and C_v.

    Friction evaluated at the start of each of the fit's 1 ms substeps acts half a substep
    late; near a reversal (slope C_c / v_s) that lag reads as an inertia of C_c / v_s * h / 2
    and I_m came out ~1-4 % high on the simulated plant (issue 16).
    """
    rec = _motor_only()
    res = F.fit_motor([rec], _known(), P)
    I_m = P.I_m * res['x'][0]
    C_v = P.C_v * res['x'][1]
    assert I_m == pytest.approx(TRUE['I_m'], rel=0.003)
    assert C_v == pytest.approx(TRUE['C_v'], rel=0.05)
    for i in (0, 1):
        assert res['x'][2 + 2 * i] == pytest.approx(1.0, rel=1e-3)          # 1 / g
        assert res['x'][3 + 2 * i] == pytest.approx(TRUE['cc'][i], rel=0.02)


@pytest.mark.slow
def test_motor_block_rounds_the_commands_as_a_can_drive_does():
    """A drive on CAN gets integer rpm: 1 motor rpm = 5.5e-3 rad/s at the pulley.

    Its integrator adds up the rounding errors; told the unit (``--drive-velocity-unit``),
    the fit rounds the recorded commands the same way and stays unbiased.
    """
    step = 2 * math.pi / 60.0 / 19.0
    rec = _motor_only(cmd_step=step)
    res = F.fit_motor([rec], _known(command_step=step), P)
    assert P.I_m * res['x'][0] == pytest.approx(TRUE['I_m'], rel=0.003)
    assert P.C_v * res['x'][1] == pytest.approx(TRUE['C_v'], rel=0.05)
    blind = F.fit_motor([rec], _known(), P)
    assert res['rms_rad'][0] < 0.5 * blind['rms_rad'][0]


def test_a_motor_model_that_misses_the_data_withdraws_what_rests_on_it():
    """Residual at 2 x the quantisation: I_m, C_v, gains and (drive anchor) k, J, m are out."""
    q = Q_MOT / math.sqrt(12.0)
    res = _result()
    res.motor['rms_rad'] = [1.05 * q, 1.1 * q]
    F._motor_misfit(res, _known())
    assert all(e.excited for e in res.estimates.values()) and not res.warnings
    res.motor['rms_rad'] = [1.05 * q, 2.0 * q]
    F._motor_misfit(res, _known())
    out = {n for n, e in res.estimates.items() if not e.excited}
    assert out == {'I_m', 'C_v', 'load_cell_gain_1', 'load_cell_gain_2', 'coulomb_1',
                   'coulomb_2', 'k', 'J', 'm'}
    assert 'motor model misfit' in res.warnings[0] and '2.0 x the encoder' in res.warnings[0]


def test_the_checks_file_of_true_values_calibrates_the_plants_load_cells(tmp_path):
    # The check's "perfect identification" column is only a reference if its file turns the
    # simulated load cells' readings into the tensions the cables carry.
    from tensegrity_mpc.identification import check
    from tensegrity_sim.plant import Plant, PlantConfig
    pr = cfgmod.load_params('plant_sim')
    plant = Plant(P, PlantConfig.from_params(pr, profile='realistic'), seed=4)
    true = plant.truth()
    f = tmp_path / 'truth.yaml'
    f.write_text(check.truth_document(true))
    shipped = [str(p) for p in sorted(cfgmod.config_dir().glob('*.yaml'))]
    p, _, _ = cfgmod.mechanism_from_params(cfgmod.load_params('mpc_controller',
                                                              shipped + [str(f)]))
    assert (p.k, p.m, p.I_m) == pytest.approx((true['k'], true['m'], true['I_m']), rel=1e-8)
    cal = cfgmod.load_params('hw_interface', shipped + [str(f)])['load_cells']
    assert true['load_cell_offset_1'] != 0.0 and true['load_cell_gain_2'] != 1.0
    for _ in range(20):
        plant.step(np.zeros(2))
    readings, carried = [], []
    for _ in range(200):
        plant.step(np.zeros(2))
        readings.append(plant.measure().tau)
        carried.append(plant.true_tensions)
    corrected = np.asarray(cal['gain']) * (np.asarray(readings) - np.asarray(cal['offset']))
    # the sensor noise averages out; the uncorrected readings are off by the offsets
    assert np.abs(np.mean(corrected - np.asarray(carried), axis=0)).max() < 0.005
    assert np.abs(np.mean(np.asarray(readings) - np.asarray(carried), axis=0)).max() > 0.02
