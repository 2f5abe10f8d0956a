# SPDX-License-Identifier: Apache-2.0
"""A run's loop verdict: ok, noted (one short stall that cost nothing) or degraded (issue 18).

Synthetic figures: a tracking error and motor commands per sample built here, a stall placed
in them, and the loop summary the experiment node would save. What a stall cost is judged
from the run itself (the error and the command over the stall and its recovery against the
rest of the run), so each case below is decided by where the synthetic bump is put.
"""

import math

import numpy as np
import pytest

from tensegrity_mpc.analysis import loop_quality as lq
from tensegrity_mpc.analysis import metrics
from tensegrity_mpc.analysis.runlog import RunLog
from tensegrity_mpc.ros.process import cpu_wait_status

TS = 0.007
N = 4700                      # 33 s, track_30s
STALL = (4286, 4292)          # 6 samples (42 ms) at 30.0 s, as in the idle make demo runs


def _run(seed=0):
    """Return (err rad, cmd rad/s) of a clean run: small error, a 1.7 rad/s command peak."""
    rng = np.random.default_rng(seed)
    t = np.arange(N) * TS
    err = (math.radians(0.1) * np.sin(2 * np.pi * t / 5)
           + math.radians(0.02) * rng.standard_normal(N))
    cmd = np.column_stack([1.7 * np.sin(2 * np.pi * t / 5), -1.7 * np.sin(2 * np.pi * t / 5)])
    return err, cmd


def _loop(stalls=(STALL,), cause='host steal 30 ms around it: the VM host took the CPU', **kw):
    loop = {'sample_time_ms': 1e3 * TS, 'watchdog_trips': 1, 'controller_holds': 1,
            'estimator_resets': 0, 'tension_loop_stops': 0, 'tension_loop_recoveries': 0,
            'dropped_periods': 0, 'late_command_fraction': 0.001,
            'held_period_fraction': 0.002, 'real_time_factor': 0.9995,
            'stalls': [{'first': a, 'end': b, 'cause': cause} for a, b in stalls]}
    loop.update(kw)
    return loop


def test_one_short_stall_that_cost_nothing_is_noted_with_its_cause():
    err, cmd = _run()
    loop = _loop()
    reasons = lq.degraded_reasons(loop)
    assert reasons                                       # the old flag: DEGRADED
    v = lq.classify(loop, reasons, err, cmd, TS)
    assert v['verdict'] == 'noted', v
    text = ' '.join(v['notes'])
    assert 'one stall of 42 ms at 30.00 s' in text and 'watchdog' in text
    assert 'host steal' in text and 'tracking not affected' in text


def _log(err, cmd, loop):
    log = RunLog.allocate('track_30s', TS, N)
    log.data['t'][:] = np.arange(N) * TS
    log.data['theta_ref'][:] = math.radians(90.0)
    log.data['theta_meas'][:] = math.radians(90.0) - err
    log.data['motor_vel_cmd'][:] = cmd
    log.meta['loop'] = loop
    log.meta['degraded'] = lq.degraded_reasons(loop)
    return log


def test_metrics_of_an_idle_run_with_one_harmless_stall_do_not_flag_it():
    # fails on the code before the verdict: any event made the run DEGRADED
    err, cmd = _run()
    m = metrics.compute(_log(err, cmd, _loop()))
    assert m['degraded'] is False and m['degraded_reasons'] == []
    assert m['loop_verdict'] == 'noted'
    assert any('watchdog' in n for n in m['loop_notes'])


def test_metrics_still_flag_a_run_whose_stall_made_its_worst_error():
    err, cmd = _run()
    a, b = STALL
    err[b + 10] = math.radians(0.5)        # in the recovery window, above the rest's peak
    m = metrics.compute(_log(err, cmd, _loop()))
    assert m['degraded'] is True and m['loop_verdict'] == 'degraded'
    assert any('error reached 0.50 deg' in n for n in m['loop_notes'])
    assert m['degraded_reasons']


def test_a_command_spike_after_the_stall_flags_the_run():
    err, cmd = _run()
    cmd[STALL[1] + 3, 0] = 3.4
    v = lq.classify(_loop(), lq.degraded_reasons(_loop()), err, cmd, TS)
    assert v['verdict'] == 'degraded'
    assert 'motor command reached 3.40 rad/s' in v['notes'][-1]


def test_an_error_spread_over_the_window_that_raises_the_rmse_flags_the_run():
    _, cmd = _run()
    rng = np.random.default_rng(1)
    err = math.radians(0.02) * rng.standard_normal(N)
    err[1000] = math.radians(0.2)                # the run's peak, far from the stall
    a, b = STALL
    win = slice(a, b + math.ceil(0.5 / TS))      # the stall and its 0.5 s recovery
    err[win] = math.radians(0.19)                # below that peak, but for 0.54 s
    c = lq.stall_cost(err, cmd, STALL, TS)
    assert c['err_max_in'] < c['err_max_out']
    rest = np.ones(N, bool)
    rest[a - 1:win.stop] = False
    assert c['rmse_without'] == pytest.approx(math.sqrt(np.mean(err[rest] ** 2)))
    assert c['rmse'] / c['rmse_without'] > 1.3  # sqrt of the mean squares, by hand
    v = lq.classify(_loop(), lq.degraded_reasons(_loop()), err, cmd, TS)
    assert v['verdict'] == 'degraded' and 'RMSE' in v['notes'][-1]


@pytest.mark.parametrize('change, words', [
    ({'stalls': [{'first': 1000, 'end': 1004}, {'first': 4286, 'end': 4292}]}, '2 stalls'),
    ({'stalls': [{'first': 4286, 'end': 4306}]}, 'a stall of 140 ms'),
    ({'stalls': []}, 'not located'),
    ({'watchdog_trips': 2}, 'watchdog_trips 2x'),
    ({'late_command_fraction': 0.03}, 'late_command_fraction'),
    ({'real_time_factor': 0.95}, 'real_time_factor'),
    ({'safety_trips': 1}, 'the rig tripped'),        # even with one short, harmless stall
])
def test_more_than_one_short_stall_or_a_starved_rate_stays_degraded(change, words):
    err, cmd = _run()
    loop = _loop()
    loop.update(change)
    v = lq.classify(loop, lq.degraded_reasons(loop) or ['forced'], err, cmd, TS)
    assert v['verdict'] == 'degraded'
    assert words in v['notes'][-1], v


def test_single_missing_samples_elsewhere_do_not_make_a_second_stall():
    err, cmd = _run()
    loop = _loop(stalls=((1000, 1001), STALL, (3000, 3001)))
    v = lq.classify(loop, lq.degraded_reasons(loop), err, cmd, TS)
    assert v['verdict'] == 'noted' and 'one stall of 42 ms at 30.00 s' in v['notes'][0]
    loop = _loop(stalls=((1000, 1002), STALL))
    v = lq.classify(loop, lq.degraded_reasons(loop), err, cmd, TS)
    assert v['verdict'] == 'degraded' and '2 stalls' in v['notes'][-1]


def test_a_run_saved_before_stalls_were_recorded_keeps_the_old_flag():
    err, cmd = _run()
    loop = _loop()
    del loop['stalls']
    assert lq.classify(loop, lq.degraded_reasons(loop), err, cmd, TS)['verdict'] == 'degraded'
    assert lq.classify(loop, [], err, cmd, TS) == {'verdict': 'ok', 'notes': []}


def test_stalls_come_from_lost_samples_missing_steps_and_long_command_gaps():
    n = 200
    received, stepped, commanded = (np.ones(n, bool) for _ in range(3))
    received[50:52] = False
    stepped[53] = False                   # 1 sample later: the same stall
    commanded[100] = False                # one late command: not a stall
    commanded[150:150 + lq.CMD_GAP_MIN] = False
    mask = lq.stall_mask(received, stepped, commanded)
    assert np.flatnonzero(mask).tolist() == [50, 51, 53, 150, 151, 152, 153]
    assert lq.stalls(mask, TS, merge_s=0.1) == [(50, 54), (150, 154)]
    assert lq.stalls(mask, TS, merge_s=1.0) == [(50, 154)]


def test_the_cause_tells_host_steal_from_local_load():
    assert lq.stall_cause(0.042, 0.030, 2.0).startswith('host steal 30 ms')
    assert lq.stall_cause(0.042, 0.0, 30.0).startswith('local load')
    assert lq.stall_cause(0.042, 0.0, 14.0).startswith('cause not seen')   # idle background
    assert lq.stall_cause(0.014, 0.0, 14.0).startswith('cause not seen')   # under 20 ms
    assert lq.stall_cause(0.119, 0.0, 108.0).startswith('local load')
    assert lq.stall_cause(0.042, None, None) == 'cause not seen (no CPU figures around it)'


def test_the_host_series_measures_steal_over_a_window_and_its_worst_burst():
    values = iter([{'steal': s, 'busy': 0.0, 'total': 0.0}
                   for s in (0.0, 0.0, 0.01, 0.04, 0.04, 0.04)])
    h = lq.HostCpuSeries(period=0.05, reader=lambda: next(values))
    for i in range(6):
        h.sample(10.0 + 0.06 * i)
        h.sample(10.0 + 0.06 * i + 0.01)     # too soon: not read
    assert len(h.t) == 6
    assert h.total() == pytest.approx(0.04)
    assert h.steal_between(10.07, 10.17) == pytest.approx(0.04)   # samples 1..3
    assert h.steal_between(10.25, 10.29) == pytest.approx(0.0)
    assert h.steal_between(20.0, 21.0) is None
    steal, at = h.worst(0.1)
    assert steal == pytest.approx(0.04) and at == pytest.approx(10.18)


def test_host_cpu_is_read_from_the_cpu_line_in_clock_ticks(tmp_path):
    hz = float(__import__('os').sysconf('SC_CLK_TCK'))
    p = tmp_path / 'stat'
    p.write_text('cpu  100 5 50 1000 7 1 2 13 0 0\ncpu0 50 2 25 500 3 0 1 6 0 0\n')
    v = lq.read_host_cpu(str(p))
    assert v['steal'] == pytest.approx(13 / hz)
    assert v['busy'] == pytest.approx((100 + 5 + 50 + 1 + 2) / hz)
    assert v['total'] == pytest.approx(1178 / hz)
    p.write_text('intr 1 2 3\n')
    assert lq.read_host_cpu(str(p)) is None
    assert lq.read_host_cpu(str(tmp_path / 'missing')) is None


def test_a_thread_reports_its_run_queue_wait_and_preemptions(tmp_path):
    (tmp_path / 'schedstat').write_text('123456789 42000000 17\n')
    (tmp_path / 'status').write_text('Name:\tx\nvoluntary_ctxt_switches:\t9\n'
                                     'nonvoluntary_ctxt_switches:\t4\n')
    assert cpu_wait_status(str(tmp_path)) == {'runqueue_wait_ms': 42.0,
                                              'involuntary_switches': 4}
    assert cpu_wait_status(str(tmp_path / 'gone')) == {}
    own = cpu_wait_status()
    assert own['runqueue_wait_ms'] >= 0 and own['involuntary_switches'] >= 0


def test_the_run_queue_wait_is_a_counter_of_the_loop_summary():
    def snap(wait):
        return {'plant': {'samples': '0', 'runqueue_wait_ms': str(wait),
                          'involuntary_switches': '3'}}
    loop = lq.loop_summary(snap(10.25), snap(52.75), TS)
    assert loop['plant_runqueue_wait_ms'] == pytest.approx(42.5)
    assert loop['plant_involuntary_switches'] == 0


def test_the_printed_table_says_noted_and_keeps_degraded_loud():
    from tensegrity_mpc.experiments.runner import table
    err, cmd = _run()
    noted = metrics.compute(_log(err, cmd, _loop()))
    err2 = err.copy()
    err2[STALL[1] + 10] = math.radians(0.5)
    bad = metrics.compute(_log(err2, cmd, _loop()))
    text = table({'source': 'simulation', 'formulation': 'torque',
                  'experiments': {'track_30s': noted, 'track_5s': bad}})
    rows = {line.split()[0]: line for line in text.splitlines()[2:4]}
    assert rows['track_30s'].endswith('noted') and rows['track_5s'].endswith('DEGRADED')
    assert 'noted track_30s (not degraded): one stall of 42 ms' in text
    assert 'DEGRADED track_5s:' in text and 'error reached 0.50 deg' in text
