# SPDX-License-Identifier: Apache-2.0
"""A busy rig PC (issue 18): the loop keeps its quality, or says loudly that it did not.

In process (deterministic), the two causes of the violent runs of a starved graph. First,
commands that act late: the tension loop's crossover (k R kp = 38 rad/s) leaves it ~65 deg of
phase margin with the nominal one-period delay and none with three or four more, so a
starved graph's loop oscillated (17-30 rad/s commands); the tension loop now divides its
gains by the delay it sees. Second, gaps: the drives
get no command for a while (the tension loop's process starved: the drives hold the last
velocity for ``watchdog_cycles`` periods, then stop) while the MPC runs on; when commands
come back, the tension loop faces the tension error the gap left. Servoing it at once (the
loop before issue 18, ``recovery_time: 0``) commanded several times the idle peak; the
recovery blend keeps it within twice the idle peak at a small cost in tracking.

On the graph: both cores busy for the whole run (one ``while True: pass`` per CPU, nice 0),
with and without real-time scheduling. With it (the default) the run keeps its idle quality;
without it a run that lost accuracy or commanded more than twice the idle peak is flagged as
degraded.
The idle references are the lockstep loop's (the graph on an idle machine is within a few
hundredths of a degree of it).
"""

import dataclasses
import os
import subprocess
import sys

from graph_probe import fresh_domain_id
import numpy as np
import pytest

from tensegrity_mpc.experiments.definitions import get_experiment
from tensegrity_mpc.experiments.lockstep import _exp_kwargs, build_stack, ClosedLoop, reference_of

WATCHDOG = 5        # plant_sim.watchdog_cycles


def _closed_loop(s, name, actuate):
    """Run experiment ``name`` on stack ``s`` in lockstep; return (RMSE deg, peak rad/s).

    ``actuate(k, meas, res)`` returns the command the drives apply in period k.
    """
    exp = get_experiment(name, s.p, s.limits, **_exp_kwargs(s))
    s.plant.reset_equilibrium(exp.theta0, np.asarray(exp.tau0, dtype=float))
    s.mpc.request_mode(exp.phases[0].mode)
    seg = exp.segments[0]
    loop = ClosedLoop(s)
    loop._clamped = 0
    previews = loop._segment_previews(reference_of(seg), seg, exp, 0)
    ref_now = previews[0]
    err, peak = [], 0.0
    for k in range(int(round(exp.duration / s.ts))):
        meas = s.plant.measure()
        err.append(meas.theta - ref_now[2])
        x_ref = previews[k + 1:k + 1 + s.mpc.hp]
        ref_now = x_ref[0]
        x_hat = s.estimator.update(meas.t, meas.theta, meas.rho, meas.rho_dot, meas.tau)
        res = s.mpc.step(x_hat, x_ref, meas.tau, s.estimator.bias_torque)
        applied = actuate(k, meas, res)
        peak = max(peak, float(np.max(np.abs(applied))))
        s.plant.step(np.asarray(applied, dtype=float))
    return float(np.degrees(np.sqrt(np.mean(np.square(err))))), peak


def _run_with_drive_outages(outages, recovery_time=None, name='track_5s'):
    """Lockstep loop where the drives get no command in ``outages`` [(k0, periods)].

    Return (RMSE deg, largest motor command rad/s).
    """
    s = build_stack()
    if recovery_time is not None:
        s.tension.cfg = dataclasses.replace(s.tension.cfg, recovery_time=recovery_time)
    out = {k for k0, m in outages for k in range(k0, k0 + m)}
    state = {'held': np.zeros(2), 'since': 0}

    def actuate(k, meas, res):
        if k in out:
            # the tension loop's process is starved: no step, the drives hold, then stop
            state['since'] += 1
            return state['held'] if state['since'] < WATCHDOG else np.zeros(2)
        state['held'] = s.tension.step(res.tension_setpoint, meas.tau, t=meas.t)
        state['since'] = 0
        return state['held']
    return _closed_loop(s, name, actuate)


@pytest.fixture(scope='module')
def lockstep_idle():
    return _run_with_drive_outages([])


def test_a_drive_outage_costs_tracking_not_a_command_spike(lockstep_idle):
    rmse0, peak0 = lockstep_idle
    # six outages of 40 periods (0.28 s) during the 5 s trajectory
    outages = [(k, 40) for k in range(100, 900, 150)]
    rmse_old, peak_old = _run_with_drive_outages(outages, recovery_time=0.0)
    rmse, peak = _run_with_drive_outages(outages)
    print(f'idle RMSE {rmse0:.3f} deg, peak {peak0:.2f} rad/s; outages: servo at once '
          f'{rmse_old:.3f} deg, {peak_old:.2f} rad/s; recovery {rmse:.3f} deg, {peak:.2f} rad/s')
    assert peak_old > 3.0 * peak0            # the cause: the spike the issue measured
    assert peak <= 2.0 * peak0               # the fix: bounded ...
    assert rmse <= 1.2 * rmse_old            # ... at no real cost in tracking
    assert rmse > rmse0                      # (a gap does cost accuracy)


def test_without_gaps_the_recovery_changes_nothing(lockstep_idle):
    assert _run_with_drive_outages([], recovery_time=0.0) == lockstep_idle


def _run_with_late_commands(delay, window, scale_gains, name='track_5s'):
    """Lockstep loop whose motor commands act ``delay`` periods late in ``window`` (k0, k1).

    As on a starved graph: every command still comes, but after its period. The tension
    loop is told the delay (``delay_periods``, what the node counts from the measurement's
    age) when ``scale_gains``. Return (RMSE deg, largest motor command rad/s).
    """
    s = build_stack()
    state = {'pending': [], 'applied': np.zeros(2)}     # pending: (period it acts in, cmd)

    def actuate(k, meas, res):
        d = delay if window[0] <= k < window[1] else 1
        cmd = s.tension.step(res.tension_setpoint, meas.tau,
                             delay_periods=d if scale_gains else 1)
        state['pending'].append((k + d, cmd))
        due = [c for kk, c in state['pending'] if kk <= k + 1]
        if due:
            state['applied'] = due[-1]       # the newest command that has arrived (ZOH)
        state['pending'] = [(kk, c) for kk, c in state['pending'] if kk > k + 1]
        return state['applied']
    return _closed_loop(s, name, actuate)


def test_late_commands_made_the_tension_loop_oscillate_and_slower_gains_keep_it_damped(
        lockstep_idle):
    # The root cause of the violent starts: commands acting 3 periods late for 2.1 s.
    rmse0, peak0 = lockstep_idle
    rmse_old, peak_old = _run_with_late_commands(3, (100, 400), scale_gains=False)
    rmse, peak = _run_with_late_commands(3, (100, 400), scale_gains=True)
    print(f'idle RMSE {rmse0:.3f} deg, peak {peak0:.2f} rad/s; commands 3 periods late: gains '
          f'as designed {rmse_old:.3f} deg, {peak_old:.2f} rad/s; divided by the delay '
          f'{rmse:.3f} deg, {peak:.2f} rad/s')
    assert peak_old > 5.0 * peak0 and rmse_old > 3.0 * rmse0     # violent, as measured
    assert peak <= 1.2 * peak0 and rmse <= 1.2 * rmse0           # as if on time


# --- on the graph, both cores busy ---------------------------------------------------------

def _can_rt():
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
    except (OSError, AttributeError):
        return False
    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return True


@pytest.fixture
def busy_cores():
    hogs = [subprocess.Popen([sys.executable, '-c', 'while True: pass'])
            for _ in range(os.cpu_count() or 2)]
    yield
    for h in hogs:
        h.kill()
        h.wait()


@pytest.fixture(scope='module')
def idle_track_1s():
    from tensegrity_mpc.analysis import metrics
    from tensegrity_mpc.experiments.lockstep import run_lockstep
    m = metrics.compute(run_lockstep('track_1s'))
    return m['rmse_deg'], m['motor_cmd_max_abs']


def _graph_run(tmp_path, monkeypatch, rt):
    from tensegrity_mpc.analysis import metrics
    from tensegrity_mpc.experiments.graph_runner import run_graph_experiment
    monkeypatch.setenv('TENSEGRITY_RT_PRIORITY', rt)
    log = run_graph_experiment('track_1s', tmp_path, domain_id=fresh_domain_id())
    m = metrics.compute(log)
    print(f'RT {rt}: RMSE {m["rmse_deg"]:.3f} deg, peak {m["motor_cmd_max_abs"]:.2f} rad/s, '
          f'degraded {m["degraded_reasons"]}, scheduling {m["loop"]["scheduling"]}')
    return m


@pytest.mark.graph
@pytest.mark.slow
@pytest.mark.skipif(not _can_rt(), reason='SCHED_FIFO not allowed here')
def test_with_real_time_scheduling_a_busy_machine_keeps_the_idle_quality(
        tmp_path, monkeypatch, idle_track_1s, busy_cores):
    rmse0, peak0 = idle_track_1s
    m = _graph_run(tmp_path, monkeypatch, '50')
    assert set(m['loop']['scheduling'].values()) == {'SCHED_FIFO 50, memory locked'}
    assert m['rmse_deg'] <= 1.2 * rmse0
    assert m['motor_cmd_max_abs'] <= 1.2 * peak0


@pytest.mark.graph
@pytest.mark.slow
def test_without_it_a_run_that_lost_accuracy_or_spiked_is_flagged(
        tmp_path, monkeypatch, idle_track_1s, busy_cores):
    # Known gap (doc/performance.md, "Busy machine"): without real-time scheduling the
    # issue's bound (no command above twice the idle peak) is not met in every run: track_1s
    # reached 16-25 rad/s against 6 idle in about one run in four, at the end of its fast
    # move where the set-points sit on the tension limits. What is asserted is that such a
    # run never passes for a good one.
    rmse0, peak0 = idle_track_1s
    m = _graph_run(tmp_path, monkeypatch, 'off')
    assert set(m['loop']['scheduling'].values()) == {'SCHED_OTHER 0'}
    if m['rmse_deg'] > 1.2 * rmse0 or m['motor_cmd_max_abs'] > 2.0 * peak0:
        assert m['degraded'], m['loop']


def test_the_tension_loop_counts_the_periods_a_command_is_late_on_any_time_base():
    import math
    from types import SimpleNamespace

    from tensegrity_mpc.nodes.tension_loop import TensionLoop

    def node():
        return SimpleNamespace(_ts=0.007, _offset_min=math.inf, _offset_prev=math.inf,
                               _offset_n=0)
    n = node()
    # receive - stamp: 2 ms on time, 9 ms one period late, 30 ms four periods late
    assert [TensionLoop._delay_periods(n, x) for x in (0.002, 0.003, 0.009, 0.03, 0.002)] == [
        1, 1, 2, 5, 1]
    n = node()      # a sender 1e9 s off this clock: only the lateness against the stream
    assert [TensionLoop._delay_periods(n, 1e9 + x) for x in (0.0, 0.002, 0.009, 0.02)] == [
        1, 1, 2, 3]
