# SPDX-License-Identifier: Apache-2.0
"""How the control loop ran during a graph run, and whether the run was degraded (issue 18).

A starved graph (a busy rig PC) tracks worse: samples come late or not at all, commands miss
their period, the controller holds, the drives' watchdog stops the motors. The RMSE alone
does not say whether it measured the controller or the machine. The experiment node takes
the counters the loop's nodes publish in ``/diagnostics`` (plant_sim, mpc_controller,
tension_loop) at the start and at the end of the run; :func:`loop_summary` turns the two
snapshots into the run's figures, :func:`degraded_reasons` says whether they mean that the
loop did not run as designed. Plain functions, no rclpy.

The thresholds (:data:`THRESHOLDS`) separate "the loop ran as designed" from "it did not":

* events the loop never has when it keeps its period, each one a step out of the design:
  a watchdog trip (no motor command for ``watchdog_cycles`` periods: the motors stopped), a
  controller hold (no measurement for ``stale_cycles`` periods) and the estimator restart
  after it, a tension-loop stop or gap recovery, a period the plant dropped (behind by more
  than ``catch_up_max``): any one flags the run;
* rates with a margin for the scheduling noise of an idle machine: more than 1 % of the
  samples answered after their period (the command latency's p99 beyond the period), more
  than 2 % of the periods run on a held command, or a plant real-time factor below 0.99.
  Idle runs on a shared 2-core VM stayed well below (doc/performance.md, "Loop quality").
"""

from __future__ import annotations

from collections.abc import Mapping
import math
from typing import Any

# The status each loop node publishes, by the end of its name ('<node name>: ...').
ROLE_SUFFIXES = {'plant': ': simulated rig', 'controller': ': MPC',
                 'tension_loop': ': tension loop'}

# counter in the node's diagnostics -> name in the summary (deltas over the run)
COUNTERS = {
    'plant': {'samples': 'plant_samples', 'late_ticks': 'late_ticks',
              'dropped_periods': 'dropped_periods', 'held_periods': 'held_periods',
              'late_commands': 'late_commands', 'watchdog_trips': 'watchdog_trips'},
    'controller': {'stale_events': 'controller_holds', 'estimator_resets': 'estimator_resets',
                   'deadline_misses': 'mpc_deadline_misses', 'steps': 'mpc_steps'},
    'tension_loop': {'stops': 'tension_loop_stops', 'recoveries': 'tension_loop_recoveries',
                     'late_setpoints': 'late_setpoints'},
}

THRESHOLDS = {
    'watchdog_trips': 0, 'controller_holds': 0, 'estimator_resets': 0,
    'tension_loop_stops': 0, 'tension_loop_recoveries': 0, 'dropped_periods': 0,
    'late_command_fraction': 0.01, 'held_period_fraction': 0.02,
    'real_time_factor_min': 0.99,
}


def role_of(status_name: str) -> str | None:
    """Return 'plant', 'controller' or 'tension_loop' for a status name, else None."""
    for role, suffix in ROLE_SUFFIXES.items():
        if status_name.endswith(suffix):
            return role
    return None


def _num(values: Mapping[str, Any] | None, key: str) -> float | None:
    if not values or key not in values:
        return None
    try:
        v = float(values[key])
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _delta(first: Mapping[str, Any] | None, last: Mapping[str, Any] | None,
           key: str) -> float | None:
    a, b = _num(first, key), _num(last, key)
    return None if a is None or b is None else b - a


def loop_summary(first: Mapping[str, Mapping[str, Any]], last: Mapping[str, Mapping[str, Any]],
                 sample_time: float, lost_samples: int | None = None) -> dict[str, Any]:
    """Return the loop's figures over a run from per-role diagnostics at its start and end.

    ``first`` / ``last``: role -> the values of that node's status (strings, as in a
    DiagnosticStatus), the first one received after the run started and the last one,
    received after it ended. Counters are the differences; a role missing in either
    snapshot leaves its figures None (listed in ``missing``).
    """
    out: dict[str, Any] = {'sample_time_ms': 1e3 * sample_time, 'lost_samples': lost_samples,
                           'missing': sorted(r for r in ROLE_SUFFIXES
                                             if r not in first or r not in last)}
    for role, keys in COUNTERS.items():
        for key, name in keys.items():
            d = _delta(first.get(role), last.get(role), key)
            out[name] = None if d is None else int(round(d))
    plant_first, plant_last = first.get('plant'), last.get('plant')
    sim = _delta(plant_first, plant_last, 'simulated_s')
    wall = _delta(plant_first, plant_last, 'elapsed_s')
    out['real_time_factor'] = sim / wall if sim is not None and wall and wall > 0 else None
    n = out['plant_samples']
    for count, frac in (('late_commands', 'late_command_fraction'),
                        ('held_periods', 'held_period_fraction')):
        out[frac] = out[count] / n if out[count] is not None and n else None
    out['command_latency_p99_ms'] = _num(plant_last, 'stamp_latency_p99_ms')
    out['command_latency_max_ms'] = _num(plant_last, 'stamp_latency_max_ms')
    out['scheduling'] = {role: (f"{v.get('scheduling', '?')} {v.get('rt_priority', '')}".strip()
                                + (', memory locked' if str(v.get('memory_locked')) == 'True'
                                   else ''))
                         for role, v in sorted(last.items())}
    return out


def degraded_reasons(loop: Mapping[str, Any],
                     thresholds: Mapping[str, float] | None = None) -> list[str]:
    """Return why the run's loop did not run as designed (empty: it did), see the module."""
    th = dict(THRESHOLDS, **(thresholds or {}))
    why = []
    events = {'watchdog_trips': 'watchdog stopped the motors',
              'controller_holds': 'controller held (no measurement for stale_cycles)',
              'estimator_resets': 'estimator restarted on an implausible estimate',
              'tension_loop_stops': 'tension loop stopped (no set-point)',
              'tension_loop_recoveries': 'tension loop recovered from a measurement gap',
              'dropped_periods': 'plant dropped periods (fell behind real time)'}
    for key, text in events.items():
        v = loop.get(key)
        if v is not None and v > th[key]:
            why.append(f'{text}: {v}x')
    sample = loop.get('sample_time_ms')
    for key, text in (('late_command_fraction', 'commands after their period'),
                      ('held_period_fraction', 'periods on a held command')):
        v = loop.get(key)
        if v is not None and v > th[key]:
            extra = ''
            if key == 'late_command_fraction' and loop.get('command_latency_p99_ms'):
                extra = (f', latency p99 {loop["command_latency_p99_ms"]:.1f} ms against the '
                         f'{sample:g} ms period')
            why.append(f'{text}: {100 * v:.1f} % (> {100 * th[key]:g} %{extra})')
    rtf = loop.get('real_time_factor')
    if rtf is not None and rtf < th['real_time_factor_min']:
        why.append(f'plant real-time factor {rtf:.3f} (< {th["real_time_factor_min"]:g})')
    return why
