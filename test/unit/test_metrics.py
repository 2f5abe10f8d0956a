# SPDX-License-Identifier: Apache-2.0
"""Metrics against hand-computable synthetic RunLogs."""

import json
import math

import numpy as np
import pytest

from tensegrity_mpc.analysis import metrics
from tensegrity_mpc.analysis.runlog import PHASES, RunLog
from tensegrity_mpc.model import (
    angular_stiffness,
    lambda_bounds,
    MechanismParams,
    TensionLimits,
    tensions_for_lambda,
)

TS = 0.007
DEG = math.pi / 180.0
P = MechanismParams()


def synthetic_log(name='track_5s', duration=7.0, ref_deg=45.0, err_deg=None, phases=None,
                  tau=(8.0, 6.0), **kw):
    """Return a RunLog with theta_ref = ref_deg and theta_meas = ref - err(t)."""
    n = int(round(duration / TS)) + 1
    log = RunLog.allocate(name, TS, n, **kw)
    t = np.arange(n) * TS
    log.data['t'][:] = t
    log.data['theta_ref'][:] = ref_deg * DEG
    err = np.zeros(n) if err_deg is None else np.broadcast_to(err_deg(t), (n,))
    log.data['theta_meas'][:] = (ref_deg - err) * DEG
    log.data['theta_true'][:] = (ref_deg - 0.5 * err) * DEG
    log.data['tau_meas'][:] = tau
    log.data['tau_cmd'][:] = tau
    log.data['solve_ms'][:] = 1.0
    log.data['qp_iter'][:] = 5
    log.data['phase'][:] = 0 if phases is None else phases(t)
    return log


def test_a_constant_error_gives_that_rmse_max_and_static_error():
    m = metrics.compute(synthetic_log(err_deg=lambda t: np.full_like(t, 0.3)))
    assert m['kind'] == 'tracking'
    assert m['rmse_deg'] == pytest.approx(0.3)
    assert m['max_abs_err_deg'] == pytest.approx(0.3)
    assert m['static_err_deg'] == pytest.approx(0.3)
    assert m['rmse_true_deg'] == pytest.approx(0.15)


def test_a_sine_error_gives_amplitude_over_sqrt2():
    # 2 Hz over 7 s: an integer number of periods
    m = metrics.compute(synthetic_log(err_deg=lambda t: 2.0 * np.sin(2 * math.pi * 2.0 * t)))
    assert m['rmse_deg'] == pytest.approx(2.0 / math.sqrt(2.0), rel=1e-3)
    assert m['max_abs_err_deg'] == pytest.approx(2.0, rel=1e-3)
    assert m['static_err_deg'] == pytest.approx(2.0 * 2.0 / math.pi, rel=1e-2)  # mean |sin|


def test_static_error_covers_only_the_last_second():
    m = metrics.compute(synthetic_log(err_deg=lambda t: np.where(t < 5.9, 5.0, 0.1)))
    assert m['static_err_deg'] == pytest.approx(0.1)
    assert m['rmse_deg'] > 4.0


def test_rmse_per_phase_and_nan_samples_are_left_out():
    log = synthetic_log(err_deg=lambda t: np.where(t < 5.0, 1.0, 0.5),
                        phases=lambda t: np.where(t < 5.0, 0, 1))
    log.data['theta_ref'][:10] = np.nan  # before the first reference arrived
    m = metrics.compute(log)
    assert m['rmse_tracking_deg'] == pytest.approx(1.0)
    assert m['rmse_hold_deg'] == pytest.approx(0.5)
    assert math.isfinite(m['rmse_deg'])


def test_tension_ranges_solve_times_and_deadline_misses():
    log = synthetic_log(deadline_misses=2)
    log.data['tau_meas'][100] = [3.9, 10.2]
    log.data['tau_cmd'][:] = np.nan   # velocity formulation: no set-point
    log.data['solve_ms'][:] = np.linspace(0.0, 10.0, len(log))
    m = metrics.compute(log)
    assert (m['tension_min_n'], m['tension_max_n']) == (pytest.approx(3.9), pytest.approx(10.2))
    assert m['tension_cmd_min_n'] is None and m['tension_cmd_max_n'] is None
    assert m['solve_ms_max'] == pytest.approx(10.0)
    assert m['solve_ms_median'] == pytest.approx(5.0)
    assert m['solve_ms_p99'] == pytest.approx(9.9, abs=0.01)
    assert m['deadline_ms'] == pytest.approx(7.0)
    assert m['deadline_misses'] == 2
    assert m['solve_ms_over_deadline'] == int(np.count_nonzero(log['solve_ms'] > 7.0))


def test_hardware_runs_have_no_true_angle():
    log = synthetic_log(source='hardware')
    log.data['theta_true'][:] = np.nan
    log.data['tau_true'][:] = np.nan
    m = metrics.compute(log)
    assert m['rmse_true_deg'] is None and m['tension_true_min_n'] is None


def stiffness_log(k_noise=0.0, theta_err_deg=0.1):
    """30 s hold at 70 deg then 10 s of a linear pretension ramp to lambda_max."""
    theta = 70.0 * DEG
    lim = TensionLimits()
    lam_hi = lambda_bounds(P, theta, lim).lam_max
    lam_lo = 8.6 / P.L
    log = synthetic_log('stiffness_70deg', duration=40.0, ref_deg=70.0,
                        err_deg=lambda t: np.where(t > 35.0, theta_err_deg, 0.0),
                        phases=lambda t: np.where(t < 30.0, 0, PHASES.index('stiffness')))
    t = log['t']
    s = np.clip((t - 30.0) / 10.0, 0.0, 1.0)
    lam = lam_lo + s * (lam_hi - lam_lo)
    tau = np.array([tensions_for_lambda(P, theta, x) for x in lam])
    rng = np.random.default_rng(0)
    log.data['tau_meas'][:] = tau + rng.normal(scale=k_noise, size=tau.shape)
    return log, theta, tau, lam_hi


def test_k_theta_from_known_tensions_equals_eq5():
    log, theta, tau, _ = stiffness_log()
    log.data['theta_meas'][:] = theta
    k = metrics.k_theta_series(log)
    expect = [angular_stiffness(P, theta, x) for x in tau[::500]]
    np.testing.assert_allclose(k[::500], expect, rtol=1e-12)


def test_stiffness_metrics_of_a_linear_ramp_to_lambda_max():
    log, theta, tau, lam_hi = stiffness_log()
    log.data['theta_meas'][log['t'] <= 35.0] = theta
    m = metrics.compute(log)
    assert m['kind'] == 'stiffness'
    k_end = angular_stiffness(P, theta, tensions_for_lambda(P, theta, lam_hi))
    assert k_end == pytest.approx(0.895, abs=1e-3)
    # window averages on a linear ramp are off by half a window of slope at most
    slope = (k_end - 0.985) / 10.0
    assert m['k_theta_end'] == pytest.approx(k_end, abs=abs(slope) * metrics.K_WINDOW_S)
    assert m['k_theta_start'] == pytest.approx(0.985, abs=2e-3)
    assert m['k_theta_slope_per_s'] == pytest.approx(slope, rel=0.05)
    assert m['k_theta_linearity_r2'] > 0.99
    assert m['k_theta_monotonic'] is True and m['k_theta_monotonicity'] == 1.0
    assert m['theta_max_dev_deg'] == pytest.approx(0.1)
    assert m['stiffness_duration_s'] == pytest.approx(10.0, abs=TS)
    assert m['tension_max_n'] == pytest.approx(10.0, abs=1e-3)


def test_noisy_tension_sensors_keep_a_monotonic_ramp_monotonic():
    m = metrics.compute(stiffness_log(k_noise=0.05)[0])
    assert m['k_theta_monotonic'] is True
    assert m['k_theta_linearity_r2'] > 0.9


def test_a_flat_wandering_k_theta_is_not_monotonic():
    t = np.linspace(0, 10, 2000)
    assert metrics.monotonicity(t, np.sin(t * 3.0)) < 1.0
    assert metrics.linear_fit_r2(t, np.sin(t * 3.0))[1] < 0.5


def test_summarise_builds_the_metrics_json_contract_and_writes_strict_json(tmp_path):
    logs = {'track_5s': synthetic_log(), 'stiffness_70deg': stiffness_log()[0]}
    doc = metrics.summarise(logs, formulation='torque', source='simulation')
    assert doc['source'] == 'simulation' and doc['formulation'] == 'torque'
    for key in ('rmse_deg', 'max_abs_err_deg', 'static_err_deg', 'tension_min_n',
                'tension_max_n', 'rmse_true_deg'):
        assert key in doc['experiments']['track_5s']
    for key in ('k_theta_start', 'k_theta_end', 'theta_max_dev_deg', 'tension_min_n',
                'tension_max_n'):
        assert key in doc['experiments']['stiffness_70deg']
    logs['track_5s'].data['theta_true'][:] = np.nan
    path = metrics.write_json(metrics.summarise(logs), tmp_path / 'metrics.json')
    back = json.loads(path.read_text())   # strict: no NaN tokens
    assert back['experiments']['track_5s']['rmse_true_deg'] is None


def test_summarise_refuses_mixed_sources_and_bad_values():
    logs = {'a': synthetic_log(source='simulation'), 'b': synthetic_log(source='hardware')}
    with pytest.raises(ValueError, match='disagree on source'):
        metrics.summarise(logs)
    with pytest.raises(ValueError, match='source must be one of'):
        metrics.summarise({'a': synthetic_log()}, source='sim')
    with pytest.raises(ValueError, match='no samples'):
        metrics.compute(RunLog.allocate('x', TS, 0))


def test_mechanism_and_limits_come_from_the_log_meta():
    log = synthetic_log(meta={'mechanism': {'k': 500.0}, 'limits': {'tau_min': 3, 'tau_max': 9}})
    assert metrics.mechanism_of(log).k == 500.0
    assert metrics.limits_of(log).tau_max == 9.0
    assert metrics.compute(log)['tau_max_n'] == 9.0


def test_probe_recovers_a_known_stiffness_from_torque_steps():
    from tensegrity_mpc.experiments.definitions import stiffness_probe_experiment
    p, lim = MechanismParams(), TensionLimits()
    exp = stiffness_probe_experiment(p, lim, levels=3)
    ts = 0.007
    n = int(exp.duration / ts)
    log = RunLog.allocate('stiffness_probe', ts, n,
                          meta={'mechanism': p.to_dict(), 'extra': exp.extra})
    t = np.arange(n) * ts
    log.data['t'][:] = t
    g = np.array([exp.external_torque_at(x) for x in t])
    level = np.minimum((t // (exp.duration / 3)).astype(int), 2)
    k_true = np.array([0.9, 0.8, 0.7])[level]    # a stiffness that falls with pretension
    log.data['ext_torque'][:] = g
    log.data['theta_meas'][:] = exp.theta0 + g / k_true   # steady: Gamma_ext = K (theta - theta_0)
    log.data['theta_true'][:] = log.data['theta_meas']
    log.data['theta_ref'][:] = exp.theta0
    lam = np.array(exp.extra['lambdas'])[level]
    tau = np.stack([p.L * np.cos(exp.theta0 / 2) * lam, p.L * np.sin(exp.theta0 / 2) * lam], 1)
    log.data['tau_meas'][:] = tau
    m = metrics.compute(log)
    assert m['kind'] == 'probe'
    got = [r['k_measured'] for r in m['probe']]
    np.testing.assert_allclose(got, [0.9, 0.8, 0.7], rtol=1e-9)
    for r, lam_i in zip(m['probe'], exp.extra['lambdas'], strict=True):
        th = exp.theta0
        assert r['k_eq5'] == pytest.approx(angular_stiffness(
            p, th, [p.L * math.cos(th / 2) * lam_i, p.L * math.sin(th / 2) * lam_i]))
    assert m['k_probe_decreases_with_tension']
