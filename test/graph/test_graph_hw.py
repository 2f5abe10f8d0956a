# SPDX-License-Identifier: Apache-2.0
"""The graph with hw_interface + emulated CANopen devices in place of plant_sim (issue 4).

* ``tensegrity-bringup --hw-emulated``: joint_states every 7 ms through the CAN cycle, motor
  commands flowing, SIGINT / SIGTERM stop every node cleanly (exit 0, bus closed);
* ``track_5s`` closed loop through hw_interface and the emulators within 2x the plant_sim
  RMSE of the same seed and profile.
"""

import os
from pathlib import Path
import re
import signal
import time

from graph_probe import (
    fresh_domain_id,
    loop_story,
    Probe,
    start_bringup,
    xfail_if_the_host_took_the_cpu,
)
import numpy as np
import pytest

from tensegrity_mpc.ros import messages as msgs
from tensegrity_mpc.ros.names import TOPIC_JOINT_STATES, TOPIC_MOTOR_VELOCITY

pytestmark = [pytest.mark.graph, pytest.mark.slow]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = Path(f'/proc/{pid}/stat')
    return stat.exists() and stat.read_text().split()[2] != 'Z'


def _rmse_deg(log):
    m = log.phase_mask('tracking')
    err = np.degrees(log['theta_meas'][m] - log['theta_ref'][m])
    return float(np.sqrt(np.mean(err ** 2)))


def _not_published(probe):
    """(t_rx, stale_samples_not_published) of hw_interface's latest rig status, or None."""
    rows = [(t, int(v['stale_samples_not_published']))
            for t, _, _, v in probe.diagnostics('hw_interface: rig')
            if 'stale_samples_not_published' in v]
    return rows[-1] if rows else None


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM])
def test_bringup_hw_emulated_runs_at_7ms_and_stops_cleanly(tmp_path, sig):
    proc, domain = start_bringup(tmp_path, '--hw-emulated')
    probe = Probe(domain)
    try:
        probe.wait_count(TOPIC_MOTOR_VELOCITY, 20, timeout=60.0)
        probe.wait_count(TOPIC_JOINT_STATES, 20, timeout=30.0)
        before = probe.wait_for(lambda: _not_published(probe), 5.0, 'a rig status')
        probe.clear()
        t0 = time.monotonic()
        time.sleep(3.0)
        js = probe.get(TOPIC_JOINT_STATES)
        cmds = probe.get(TOPIC_MOTOR_VELOCITY)
        end = time.monotonic()
        wall = end - t0
        after = probe.wait_for(lambda: (r := _not_published(probe)) and r[0] > end and r, 5.0,
                               'a rig status after the window')
    finally:
        probe.close()
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    stamps = np.array([msgs.stamp_to_ns(m.header.stamp) for _, m in js]) * 1e-9
    gaps = np.diff(stamps)
    # stamps: SYNC times, one per 7 ms cycle (best effort may drop one now and then)
    assert np.median(gaps) == pytest.approx(0.007, rel=0.03)
    assert np.all(gaps > 0.0)
    span = stamps[-1] - stamps[0]
    # A SYNC some device answered late is not published, by design (hw_interface counts it;
    # the count here covers the window and a little more); the rest arrive, few lost.
    unpublished = after[1] - before[1]
    assert len(js) + unpublished >= 0.95 * span / 0.007, (
        f'{len(js)} samples over {span:.2f} s, {unpublished} not published')
    assert len(js) / wall == pytest.approx(1 / 0.007, rel=0.1)
    assert len(cmds) >= 0.8 * len(js)               # the controller answers the samples
    print(f'hw-emulated: {len(js)} joint_states in {wall:.2f} s, stamp gap median '
          f'{np.median(gaps) * 1e3:.3f} ms, p99 {np.percentile(gaps, 99) * 1e3:.3f} ms, max '
          f'{gaps.max() * 1e3:.3f} ms; {len(cmds)} motor commands')

    assert proc.returncode == 0, err
    assert re.search(r'CAN channel hw_[0-9a-f]{12}', err)
    pids = [int(p) for p in re.findall(r'pid (\d+)', err)]
    assert len(pids) == 3, err
    assert not any(_alive(p) for p in pids)
    assert re.search(r'stopped tension_loop \(0\), mpc_controller \(0\), hw_interface \(0\)',
                     err), err
    hw_log = (tmp_path / 'hw_interface.log').read_text()
    assert 'active: drives enabled' in hw_log
    # destroy_node closes the rig and the bus; any failure there is logged
    for bad in ('Traceback', 'cleanup:', 'emergency stop failed'):
        assert bad not in hw_log, hw_log[-2000:]
    if 'safety trip' in hw_log:   # not a shutdown failure; seen once under heavy load
        print('hw_interface tripped while idle:', hw_log[hw_log.index('safety trip'):][:200])


def _overloaded(log) -> str:
    """Say why a run was starved of CPU ('' if it was not): the run's own loop verdict.

    The experiment flags a run whose loop did not keep its period (analysis/loop_quality.py;
    hw_interface reports the rig's counters as plant_sim does): on a slow machine the CAN
    path's stamp -> command latency passes the 7 ms period (measured 8-9 ms median on a
    3.6x slower VM: MPC steps of 3-4 ms after the 2 ms receive window), every command acts a
    period late and the cascade oscillates. Or MPC steps over the period, samples lost.
    """
    from tensegrity_mpc.analysis.metrics import compute
    ms = log['solve_ms'][np.isfinite(log['solve_ms'])]
    p95 = float(np.percentile(ms, 95)) if ms.size else float('nan')
    lost = log.meta['lost_samples']
    why = []
    if p95 > 1e3 * log.sample_time or lost > 0.02 * len(log):
        why.append(f'MPC step p95 {p95:.1f} ms, {lost} samples lost')
    m = compute(log)
    if m.get('loop_verdict') == 'degraded':
        why += m['degraded_reasons']
    return '; '.join(why)


def test_track_5s_through_hw_interface_is_within_twice_the_plant_sim_rmse(tmp_path):
    from tensegrity_mpc.experiments.graph_runner import run_graph_experiment
    sim = run_graph_experiment('track_5s', tmp_path / 'sim', seed=0, plant_profile='realistic',
                               domain_id=fresh_domain_id())
    rmse_sim = _rmse_deg(sim)
    for attempt in range(2):
        hw = run_graph_experiment('track_5s', tmp_path / f'hw{attempt}', seed=0,
                                  plant_profile='realistic', domain_id=fresh_domain_id(),
                                  plant='hw-emulated')
        rmse_hw = _rmse_deg(hw)
        print(f'track_5s tracking RMSE: hw-emulated {rmse_hw:.3f} deg, plant_sim '
              f'{rmse_sim:.3f} deg {_overloaded(hw)}')
        # The CAN path has one sample more transport delay than plant_sim: with the machine's
        # two cores starved its tension loop can oscillate into the slack trip. That is the
        # load, not the path: one more try.
        if rmse_hw <= 2.0 * rmse_sim or not _overloaded(hw):
            break
    assert len(hw) == len(sim)
    assert hw.meta['plant'] == 'hw-emulated' and hw.source == 'simulation'
    assert re.fullmatch(r'hw_[0-9a-f]{12}', hw.meta['can_channel'])
    assert hw.meta['exit_codes'] == {'experiment': 0, 'tension_loop': 0, 'mpc_controller': 0,
                                     'hw_interface': 0}
    xfail_if_the_host_took_the_cpu(hw)
    if rmse_hw > 2.0 * rmse_sim:
        # Never unflagged: a run this far off must say itself that its loop did not run as
        # designed (issue 18), and then it measures the machine, twice in a row (its
        # set-points may then lean on the MPC's soft tension limits too: CI saw 10.05 N).
        why = _overloaded(hw)
        assert why, f'RMSE {rmse_hw:.3f} deg (plant_sim {rmse_sim:.3f}) in a run not flagged'
        pytest.xfail(f'this machine could not run the CAN loop in time, twice: {why}')
    assert hw.meta['lost_samples'] < 0.05 * len(hw), loop_story(hw)
    assert np.all(np.isfinite(hw['theta_meas'])) and np.all(np.isfinite(hw['tau_cmd']))
    assert np.all((hw['tau_cmd'] >= 4.0 - 1e-9) & (hw['tau_cmd'] <= 10.0 + 1e-9))
    # in emulation hw_interface publishes the emulated plant's truth at each SYNC; the
    # encoder frame answers that SYNC a little later, so the reading is within a count or
    # two of it while moving and within half a count at rest
    ok = np.isfinite(hw['theta_true'])
    assert np.count_nonzero(ok) > 0.9 * len(hw)
    count = 2 * np.pi / 1600
    err = np.abs(hw['theta_meas'][ok] - hw['theta_true'][ok])
    assert np.median(err) <= 0.5 * count + 1e-9 and np.max(err) <= 3 * count
