# SPDX-License-Identifier: Apache-2.0
"""Loop quality of a graph run from the nodes' diagnostics, and the degraded flag (issue 18)."""

import pytest

from tensegrity_mpc.analysis.loop_quality import (
    degraded_reasons,
    loop_summary,
    role_of,
    THRESHOLDS,
)

TS = 0.007


def _snap(samples, elapsed, **kw):
    plant = {'samples': samples, 'late_ticks': 0, 'dropped_periods': 0, 'held_periods': 0,
             'late_commands': 0, 'watchdog_trips': 0, 'safety_trips': 0,
             'simulated_s': samples * TS,
             'elapsed_s': elapsed, 'stamp_latency_p99_ms': 3.0, 'scheduling': 'SCHED_FIFO',
             'rt_priority': 50, 'memory_locked': True}
    ctrl = {'stale_events': 0, 'estimator_resets': 0, 'deadline_misses': 0, 'steps': samples}
    tl = {'stops': 0, 'recoveries': 0, 'late_setpoints': 0}
    for key, v in kw.items():
        role, name = key.split('__')
        {'plant': plant, 'controller': ctrl, 'tension_loop': tl}[role][name] = v
    # as a DiagnosticStatus carries them: strings
    return {r: {k: str(v) for k, v in d.items()}
            for r, d in (('plant', plant), ('controller', ctrl), ('tension_loop', tl))}


def test_roles_come_from_the_status_names_the_nodes_publish():
    assert role_of('plant_sim: simulated rig') == 'plant'
    assert role_of('mpc_controller: MPC') == 'controller'
    assert role_of('tension_loop: tension loop') == 'tension_loop'
    assert role_of('experiment: loop quality') is None
    assert role_of('hw_interface: drive 1') is None
    assert role_of('hw_interface: rig') == 'plant'         # the same counters as plant_sim's


def test_an_idle_run_gives_its_counters_as_differences_and_is_not_degraded():
    first = _snap(100, 0.7)
    last = _snap(1243, 8.7, plant__late_ticks=2, plant__held_periods=3,
                 plant__late_commands=1, tension_loop__late_setpoints=4)
    loop = loop_summary(first, last, TS, lost_samples=0)
    assert loop['plant_samples'] == 1143
    assert loop['late_ticks'] == 2 and loop['held_periods'] == 3
    assert loop['real_time_factor'] == pytest.approx(1143 * TS / 8.0)
    assert loop['late_command_fraction'] == pytest.approx(1 / 1143)
    assert loop['missing'] == []
    assert loop['scheduling']['plant'] == 'SCHED_FIFO 50, memory locked'
    assert degraded_reasons(loop) == []


@pytest.mark.parametrize('key, value, words', [
    ('plant__watchdog_trips', 1, 'watchdog'),
    ('plant__safety_trips', 1, 'safety monitor tripped'),
    ('controller__stale_events', 2, 'controller held'),
    ('controller__estimator_resets', 1, 'estimator'),
    ('tension_loop__stops', 1, 'tension loop stopped'),
    ('tension_loop__recoveries', 3, 'gap'),
    ('plant__dropped_periods', 6, 'dropped periods'),
    ('plant__late_commands', 30, 'after their period'),       # 2.6 % > 1 %
    ('plant__held_periods', 40, 'held command'),              # 3.5 % > 2 %
])
def test_each_sign_of_a_starved_loop_flags_the_run(key, value, words):
    loop = loop_summary(_snap(100, 0.7), _snap(1243, 8.7, **{key: value}), TS)
    why = degraded_reasons(loop)
    assert len(why) == 1 and words in why[0], why


def test_the_rig_reports_no_real_time_factor_and_its_trips_flag_the_run():
    # hw_interface: the same counters, no simulated time (the rig runs on the wall clock)
    first, last = _snap(100, 0.7), _snap(1243, 8.7, plant__safety_trips=1)
    for snap in (first, last):
        del snap['plant']['simulated_s'], snap['plant']['elapsed_s']
    loop = loop_summary(first, last, TS)
    assert loop['real_time_factor'] is None and loop['safety_trips'] == 1
    assert degraded_reasons(loop) == ["the rig's safety monitor tripped (drives stopped): 1x"]


def test_a_plant_behind_real_time_flags_the_run_and_thresholds_can_be_changed():
    # 1143 periods simulated in 8.5 s: 0.94x real time
    loop = loop_summary(_snap(100, 0.7), _snap(1243, 9.2), TS)
    assert loop['real_time_factor'] < THRESHOLDS['real_time_factor_min']
    assert 'real-time factor' in degraded_reasons(loop)[0]
    assert degraded_reasons(loop, {'real_time_factor_min': 0.9}) == []


def test_a_node_missing_from_a_snapshot_leaves_its_figures_unknown_not_zero():
    first = _snap(100, 0.7)
    del first['controller']
    loop = loop_summary(first, _snap(1243, 8.7), TS)
    assert loop['missing'] == ['controller']
    assert loop['controller_holds'] is None and loop['plant_samples'] == 1143
    assert degraded_reasons(loop) == []
