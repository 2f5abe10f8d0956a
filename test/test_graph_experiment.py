# SPDX-License-Identifier: Apache-2.0
"""track_5s on the ROS graph (real time, separate processes) against the lockstep loop."""

from graph_probe import fresh_domain_id
import numpy as np
import pytest

pytestmark = [pytest.mark.graph, pytest.mark.slow]


def _rmse_deg(log):
    m = log.phase_mask('tracking')
    err = np.degrees(log['theta_meas'][m] - log['theta_ref'][m])
    return float(np.sqrt(np.mean(err ** 2)))


def test_track_5s_on_the_graph_is_within_twice_its_lockstep_rmse(tmp_path):
    from tensegrity_mpc.closed_loop import run_lockstep
    from tensegrity_mpc.graph_runner import run_graph_experiment
    graph = run_graph_experiment('track_5s', tmp_path, seed=0, domain_id=fresh_domain_id())
    lock = run_lockstep('track_5s', seed=0)
    assert len(graph) == len(lock)
    assert graph.meta['lost_samples'] < 0.05 * len(graph)
    assert np.all(np.isfinite(graph['theta_meas'])) and np.all(np.isfinite(graph['tau_cmd']))
    assert np.all((graph['tau_cmd'] >= 4.0 - 1e-9) & (graph['tau_cmd'] <= 10.0 + 1e-9))
    rmse_graph, rmse_lock = _rmse_deg(graph), _rmse_deg(lock)
    print(f'track_5s RMSE: graph {rmse_graph:.3f} deg, lockstep {rmse_lock:.3f} deg')
    assert rmse_graph <= 2.0 * rmse_lock
    assert graph.meta['exit_codes'] == {'experiment': 0, 'tension_loop': 0,
                                        'mpc_controller': 0, 'plant_sim': 0}


def test_stiffness_experiment_switches_mode_through_the_parameter_service(tmp_path):
    from tensegrity_mpc.graph_runner import run_graph_experiment
    from tensegrity_mpc.runlog import PHASES
    log = run_graph_experiment('stiffness_70deg', tmp_path, domain_id=fresh_domain_id())
    reqs = log.meta['mode_requests']
    assert [r['mode'] for r in reqs] == ['stiffness'] and reqs[0]['accepted']
    stiff = log['phase'] == PHASES.index('stiffness')
    mode_idx = log.modes.index('stiffness')
    # Applied at the phase's first steps (a few samples of slack for the service round trip).
    first = int(np.argmax(stiff))
    assert np.all(log['mode'][first + 5:][stiff[first + 5:]] == mode_idx)
    k = log['k_theta'][stiff]
    assert k[-50:].mean() < k[:50].mean()       # stiffness goes down as tensions go up


def test_stiffness_probe_applies_its_torque_schedule_and_gives_the_probe_metrics(tmp_path):
    # A short probe (2 pretension levels, 1.5 s steps: 17 s) against the lockstep loop
    # playing the same protocol.
    from tensegrity_mpc import metrics
    from tensegrity_mpc.closed_loop import build_stack, ClosedLoop
    from tensegrity_mpc.graph_runner import build_experiment, run_graph_experiment
    args = {'levels': 2, 'settle': 1.0, 'step_time': 1.5}
    log = run_graph_experiment('stiffness_probe', tmp_path, domain_id=fresh_domain_id(),
                               experiment_args=args)
    stack = build_stack(0, 'realistic', None, None)
    exp = build_experiment('stiffness_probe', stack.p, stack.limits, args=args)
    lock = ClosedLoop(stack).run(exp)
    assert len(log) == len(lock)
    # the torque the node logged is the schedule, and plant_sim applied it after each sample
    sched = np.array([exp.external_torque_at(t) for t in log['t']])
    assert np.array_equal(log['ext_torque'], sched) and np.ptp(sched) > 0.0
    mism = log.meta['ext_torque_mismatch']
    assert mism['compared'] > 0.9 * len(log) and mism['differ'] <= 0.02 * mism['compared']
    m, ml = metrics.compute(log), metrics.compute(lock)
    assert m['kind'] == 'probe' and len(m['probe']) == 2
    print('probe K measured graph', [r['k_measured'] for r in m['probe']], 'lockstep',
          [r['k_measured'] for r in ml['probe']], 'eq5', [r['k_eq5'] for r in m['probe']])
    for g, lk in zip(m['probe'], ml['probe'], strict=True):
        assert g['k_measured'] == pytest.approx(lk['k_measured'], rel=0.25)
