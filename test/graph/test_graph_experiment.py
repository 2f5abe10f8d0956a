# SPDX-License-Identifier: Apache-2.0
"""Experiments on the ROS graph (real time, separate processes) against the lockstep loop.

Also the experiment node killed mid-push (kill -9) and restarted on the same graph.
"""

import json
import signal
import time

from graph_probe import fresh_domain_id, loop_story, Probe, xfail_if_the_host_took_the_cpu
import numpy as np
import pytest

from tensegrity_mpc.ros import messages as msgs
from tensegrity_mpc.ros.names import TOPIC_GROUND_TRUTH, TOPIC_STEP_INFO, TOPIC_TENSION_SETPOINT

pytestmark = [pytest.mark.graph, pytest.mark.slow]


def _rmse_deg(log):
    m = log.phase_mask('tracking')
    err = np.degrees(log['theta_meas'][m] - log['theta_ref'][m])
    return float(np.sqrt(np.mean(err ** 2)))


def test_track_5s_on_the_graph_is_within_twice_its_lockstep_rmse(tmp_path):
    from tensegrity_mpc.experiments.graph_runner import run_graph_experiment
    from tensegrity_mpc.experiments.lockstep import run_lockstep
    lock = run_lockstep('track_5s', seed=0)
    rmse_lock = _rmse_deg(lock)
    # One more run when the first lost samples or accuracy: a CI run once lost 20 % of them
    # (228, RMSE 0.36 deg) with no host steal on record, and the other 30-odd graph runs of
    # that suite lost none. plant_sim's stamp anchor, fixed since, loses 13-14 % that way
    # when the process is held up ~0.1 ms at start-up (doc/performance.md); whatever else
    # does it once, a second such run fails the test, and its story says where the periods
    # went.
    for attempt in range(2):
        graph = run_graph_experiment('track_5s', tmp_path / f'run{attempt}', seed=0,
                                     domain_id=fresh_domain_id())
        rmse_graph = _rmse_deg(graph)
        print(f'track_5s RMSE: graph {rmse_graph:.3f} deg, lockstep {rmse_lock:.3f} deg, '
              f'{graph.meta["lost_samples"]} lost')
        if graph.meta['lost_samples'] < 0.05 * len(graph) and rmse_graph <= 2.0 * rmse_lock:
            break
        print(loop_story(graph))
    assert len(graph) == len(lock)
    assert graph.meta['exit_codes'] == {'experiment': 0, 'tension_loop': 0,
                                        'mpc_controller': 0, 'plant_sim': 0}
    finite = np.isfinite(graph['tau_cmd'])
    assert np.all(np.isfinite(graph['theta_meas'])) and np.all(finite)
    assert np.all((graph['tau_cmd'] >= 4.0 - 1e-9) & (graph['tau_cmd'] <= 10.0 + 1e-9))
    xfail_if_the_host_took_the_cpu(graph)
    assert graph.meta['lost_samples'] < 0.05 * len(graph), loop_story(graph)
    assert rmse_graph <= 2.0 * rmse_lock, loop_story(graph)


def test_stiffness_experiment_switches_mode_through_the_parameter_service(tmp_path):
    from tensegrity_mpc.analysis.runlog import PHASES
    from tensegrity_mpc.experiments.graph_runner import run_graph_experiment
    # The paper's protocol compressed (10 s instead of 42 s): the switch and the modulation
    # are the same; the full run is lockstep's (test_acceptance) and make demo's.
    args = {'track_time': 4.0, 'hold_time': 1.0, 'modulation_time': 5.0}
    log = run_graph_experiment('stiffness_70deg', tmp_path, domain_id=fresh_domain_id(),
                               experiment_args=args)
    assert log['t'][-1] - log['t'][0] == pytest.approx(10.0, abs=0.05)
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
    from tensegrity_mpc.analysis import metrics
    from tensegrity_mpc.experiments.graph_runner import build_experiment, run_graph_experiment
    from tensegrity_mpc.experiments.lockstep import build_stack, ClosedLoop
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


def _effort(probe, t0_stamp):
    """Return (stamp s after t0_stamp, ground-truth effort) of the samples after it, sorted."""
    gt = [(msgs.stamp_to_sec(m.header.stamp), m) for _, m in probe.get(TOPIC_GROUND_TRUTH)]
    gt.sort(key=lambda e: e[0])
    return [(t - t0_stamp, list(m.effort)) for t, m in gt if t > t0_stamp]


def test_kill_9_of_the_experiment_mid_push_releases_the_torque_and_a_restart_runs(tmp_path):
    # The experiment node is the only publisher of the external torque: killed mid-push it
    # cannot send 0, so plant_sim releases the torque once it is not re-sent for
    # external_torque_timeout. The controller must not notice (no fallback, set-points in the
    # limits, cables taut), and a new experiment node runs on the same graph.
    from tensegrity_mpc.analysis.runlog import RunLog
    from tensegrity_mpc.config import load_params, mechanism_from_params
    from tensegrity_mpc.experiments.graph_runner import (
        build_experiment,
        Graph,
        start_sim_graph,
        write_params_file,
    )
    ctrl = load_params('mpc_controller')
    p, limits, ts = mechanism_from_params(ctrl)
    timeout = float(load_params('plant_sim')['external_torque_timeout'])
    args = {'levels': 2, 'settle': 1.0, 'step_time': 1.5}
    exp = build_experiment('stiffness_probe', p, limits, args=args)
    domain = fresh_domain_id()
    g = Graph(tmp_path, domain_id=domain)
    probe = None

    def start_experiment(label, exp_args):
        f = write_params_file(tmp_path / f'{label}.yaml', 'mpc_controller', None, {
            'experiment': 'stiffness_probe', 'output': str(tmp_path / f'{label}.npz'),
            'experiment_args': json.dumps(exp_args)})
        return g.start('experiment', [f], label=label)

    def rig_alive():
        for n in ('plant_sim', 'mpc_controller', 'tension_loop'):
            assert g.procs[n].poll() is None, f'{n} exited: {g.procs[n].output()[-2000:]}'

    try:
        start_sim_graph(g, tmp_path, mode=exp.mode_at(0.0), initial_theta=exp.theta0,
                        initial_tau=list(exp.tau0))
        probe = Probe(domain)
        probe.wait_count(TOPIC_STEP_INFO, 50, timeout=60.0)
        first = start_experiment('experiment', args)
        # the first push (+0.02 N m) starts `settle` s into the run: wait until the plant
        # applies it, then a little more so that the push is established
        pushed = probe.wait_for(
            lambda: [m for _, m in probe.get(TOPIC_GROUND_TRUTH) if m.effort[0] != 0.0],
            40.0, 'the plant applying the pushed torque')
        assert pushed[0].effort[0] == pytest.approx(0.02)
        time.sleep(0.2)
        rig_alive()
        probe.clear()
        t_kill_stamp = time.time()          # the plant stamps its samples on this clock
        first.signal(signal.SIGKILL)
        assert first.wait(5.0) == -signal.SIGKILL
        time.sleep(timeout + 1.0)
        eff = _effort(probe, t_kill_stamp)
        assert eff and eff[0][1][0] == pytest.approx(0.02), eff[:3]   # still pushed at first
        released = next(t for t, e in eff if e[0] == 0.0)
        assert all(e[0] == 0.0 for t, e in eff if t >= released)
        # The release comes at the first on-time tick (7 ms) after the timeout, counted from
        # the last message, which left the experiment a period before the kill unless it was
        # starved (0.3 s of slack below; it re-sends at least every 0.1 s while running);
        # + 0.5 s above: on a loaded machine a late tick does not release (messages may be
        # queued behind it), the next on-time one does.
        assert timeout - 0.3 < released < timeout + 0.5, released
        print(f'experiment kill -9 -> external torque released {released * 1e3:.0f} ms after '
              f'the kill (external_torque_timeout {timeout:g} s)')
        # meanwhile the loop ran on as if nothing had happened
        info = np.array([m.data for _, m in probe.get(TOPIC_STEP_INFO)])
        window = eff[-1][0]
        assert len(info) >= 0.6 * window / ts and np.all(info[:, 4] == 0)
        sp = np.array([m.data for _, m in probe.get(TOPIC_TENSION_SETPOINT)])
        assert len(sp) > 0
        assert np.all((sp >= limits.tau_min - 1e-9) & (sp <= limits.tau_max + 1e-9))
        assert min(min(e[1:]) for _, e in eff) > 1.0
        print(f'after the kill: {len(info)} steps in {window:.2f} s, no fallback, set-points '
              f'{sp.min():.2f}..{sp.max():.2f} N, true tensions >= '
              f'{min(min(e[1:]) for _, e in eff):.2f} N')
        diag = probe.wait_for(lambda: [s for s in probe.diagnostics('plant_sim')
                                       if s[3].get('external_torque_released') == '1'],
                              3.0, 'plant_sim diagnostics counting the release')
        assert diag
        # a new (short) experiment runs to the end on the same graph
        short = {'levels': 1, 'settle': 0.5, 'step_time': 0.5}
        second = start_experiment('experiment_2', short)
        assert second.wait(40.0) == 0, second.output()[-2000:]
        rig_alive()
        log = RunLog.load_npz(str(tmp_path / 'experiment_2.npz'))
        n = int(round(build_experiment('stiffness_probe', p, limits, args=short).duration / ts))
        assert len(log) == n and log.meta['lost_samples'] < 0.05 * n
        assert np.all(np.isfinite(log['theta_meas'])) and np.ptp(log['ext_torque']) > 0.0
        mism = log.meta['ext_torque_mismatch']
        assert mism['compared'] > 0.9 * n and mism['differ'] <= 0.02 * mism['compared']
    finally:
        if probe is not None:
            probe.close()
        g.stop()
