# SPDX-License-Identifier: Apache-2.0
"""How the control loop ran during a graph run, and whether the run was degraded (issue 18).

A starved graph (a busy rig PC) tracks worse: samples come late or not at all, commands miss
their period, the controller holds, the drives' watchdog stops the motors. The RMSE alone
does not say whether it measured the controller or the machine. The experiment node takes
the counters the loop's nodes publish in ``/diagnostics`` (plant_sim or hw_interface,
mpc_controller, tension_loop) at the start and at the end of the run; :func:`loop_summary`
turns the two snapshots into the run's figures, :func:`degraded_reasons` says whether they
mean that the loop did not run as designed. Plain functions, no rclpy.

The thresholds (:data:`THRESHOLDS`) separate "the loop ran as designed" from "it did not":

* events the loop never has when it keeps its period, each one a step out of the design:
  a watchdog trip (no motor command for ``watchdog_cycles`` periods: the motors stopped), a
  safety trip of the rig (hw_interface: slack, overload, stale devices, ...), a
  controller hold (no measurement for ``stale_cycles`` periods) and the estimator restart
  after it, a tension-loop stop or gap recovery, a period the plant dropped (behind by more
  than ``catch_up_max``): any one flags the run;
* rates with a margin for the scheduling noise of an idle machine: more than 1 % of the
  samples answered after their period (the command latency's p99 beyond the period), more
  than 2 % of the periods run on a held command, or a plant real-time factor below 0.99.
  Idle runs on a shared 2-core VM stayed well below (doc/performance.md, "Loop quality").
"""

from __future__ import annotations

import bisect
from collections.abc import Mapping
import math
import os
from typing import Any

import numpy as np

# The status each loop node publishes, by the end of its name ('<node name>: ...').
# The plant role is plant_sim's status or hw_interface's rig status (the same counters).
ROLE_SUFFIXES = {'plant': (': simulated rig', ': rig'), 'controller': ': MPC',
                 'tension_loop': ': tension loop'}

# counter in the node's diagnostics -> name in the summary (deltas over the run)
COUNTERS = {
    'plant': {'samples': 'plant_samples', 'late_ticks': 'late_ticks',
              'dropped_periods': 'dropped_periods', 'held_periods': 'held_periods',
              'late_commands': 'late_commands', 'watchdog_trips': 'watchdog_trips',
              'safety_trips': 'safety_trips'},
    'controller': {'stale_events': 'controller_holds', 'estimator_resets': 'estimator_resets',
                   'deadline_misses': 'mpc_deadline_misses', 'steps': 'mpc_steps'},
    'tension_loop': {'stops': 'tension_loop_stops', 'recoveries': 'tension_loop_recoveries',
                     'late_setpoints': 'late_setpoints'},
}
# how long each loop node's control thread waited for a CPU in the guest (local load)
for _role in ('plant', 'controller', 'tension_loop'):
    COUNTERS[_role].update({'runqueue_wait_ms': f'{_role}_runqueue_wait_ms',
                            'involuntary_switches': f'{_role}_involuntary_switches'})

THRESHOLDS = {
    'watchdog_trips': 0, 'safety_trips': 0, 'controller_holds': 0, 'estimator_resets': 0,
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
            out[name] = (None if d is None else round(d, 1) if key == 'runqueue_wait_ms'
                         else int(round(d)))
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
              'safety_trips': "the rig's safety monitor tripped (drives stopped)",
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


# --- what happened, and did it cost accuracy: "degraded" against "noted" --------------------
#
# The events above flag a run whose loop left its design. On a VM an idle run can see one of
# them from a single stall of one process (the host took the vCPU: steal time), which the
# run's figures may not show at all. A run is therefore classified in three tiers:
#
# * ``ok``: no event, no rate beyond its threshold;
# * ``noted``: the events come from ONE short stall (:data:`ISOLATED`: at most
#   ``max_stall_s`` of missing samples or controller steps, besides which only single
#   missing samples (shorter than ``min_stall_samples``), each event kind at most once, no
#   rate beyond its threshold) AND that stall cost nothing measurable: over the stall and the
#   ``recovery_s`` after it, the tracking error and the motor command stay within what the
#   rest of the run reached, and the run's RMSE is within ``rmse_factor`` of its RMSE
#   without that window. The run is not flagged (exit status, table); what happened and its
#   likely cause are in its notes;
# * ``degraded``: everything else (more than one stall, a long one, a rate beyond its
#   threshold, a stall that could not be located in the run, or one that cost accuracy).

ISOLATED = {'max_stalls': 1, 'min_stall_samples': 2, 'max_stall_s': 0.1, 'max_events_each': 1,
            'merge_s': 0.3, 'recovery_s': 0.5, 'rmse_factor': 1.05,
            'err_floor_rad': math.radians(0.05)}
CMD_GAP_MIN = 4      # consecutive samples without a motor command that count as a stall
STEAL_SHARE = 0.5    # host steal of at least this share of a stall: the host took the CPU
# run-queue wait of at least this share of a stall and WAIT_MIN_MS, over the 1-2 s between
# two reports of the nodes (an idle machine's loop threads wait 4-7 ms per second): other
# local processes had the CPU
WAIT_SHARE = 0.5
WAIT_MIN_MS = 20.0
EVENT_KEYS = ('watchdog_trips', 'controller_holds', 'estimator_resets', 'tension_loop_stops',
              'tension_loop_recoveries', 'dropped_periods')
RATE_KEYS = ('late_command_fraction', 'held_period_fraction', 'real_time_factor')


def read_host_cpu(path: str = '/proc/stat') -> dict[str, float] | None:
    """Return the machine's CPU time so far (s): ``steal``, ``busy``, ``total``; None if unknown.

    ``steal`` is the time the hypervisor ran something else while a vCPU of this guest wanted
    to run (the 8th value of the ``cpu`` line); no priority inside the guest prevents it.
    """
    try:
        with open(path) as f:
            head = f.readline().split()
        v = [float(x) for x in head[1:]]
    except (OSError, ValueError, IndexError):
        return None
    if not head or head[0] != 'cpu' or len(v) < 8:
        return None
    hz = float(os.sysconf('SC_CLK_TCK')) if hasattr(os, 'sysconf') else 100.0
    user, nice, system, idle, iowait, irq, softirq, steal = v[:8]
    return {'steal': steal / hz, 'busy': (user + nice + system + irq + softirq) / hz,
            'total': sum(v[:8]) / hz}


class HostCpuSeries:
    """The host's steal time sampled through a run (at most every ``period`` s; plain class)."""

    def __init__(self, period: float = 0.05, reader=read_host_cpu) -> None:
        self.period = period
        self._read = reader
        self.t: list[float] = []        # monotonic s
        self.steal: list[float] = []    # cumulative s
        self.busy: list[float] = []

    def sample(self, now: float) -> None:
        """Read the host's CPU times if ``period`` passed since the last sample."""
        if self.t and now - self.t[-1] < self.period:
            return
        v = self._read()
        if v is not None:
            self.t.append(now)
            self.steal.append(v['steal'])
            self.busy.append(v['busy'])

    def steal_between(self, t0: float, t1: float) -> float | None:
        """Return the steal (s) from the last sample at or before t0 to the first after t1."""
        if len(self.t) < 2 or t1 < self.t[0] or t0 > self.t[-1]:
            return None
        i = max(0, bisect.bisect_right(self.t, t0) - 1)
        j = min(len(self.t) - 1, bisect.bisect_left(self.t, t1))
        return self.steal[j] - self.steal[i]

    def total(self) -> float | None:
        """Return the steal (s) over all samples (None: fewer than two)."""
        return self.steal[-1] - self.steal[0] if len(self.t) >= 2 else None

    def worst(self, window: float = 0.1) -> tuple[float, float] | None:
        """Return (steal s, monotonic time) of the largest steal within ``window`` s."""
        if len(self.t) < 2:
            return None
        best, at, j = 0.0, self.t[0], 0
        for i in range(len(self.t)):
            while self.t[i] - self.t[j] > window + self.period:
                j += 1
            d = self.steal[i] - self.steal[max(0, min(j, i - 1))]
            if d > best:
                best, at = d, self.t[i]
        return best, at


def stall_mask(received, stepped, commanded) -> np.ndarray:
    """Return the samples where the loop stalled (bool per sample).

    ``received``: the sample reached the experiment; ``stepped``: the controller reported a
    step for it; ``commanded``: a motor command was logged at it. A missing command counts
    only in runs of :data:`CMD_GAP_MIN` (commands are logged where they arrive, one late
    command leaves a row empty on an idle machine too).
    """
    received = np.asarray(received, dtype=bool)
    stepped = np.asarray(stepped, dtype=bool)
    no_cmd = ~np.asarray(commanded, dtype=bool)
    run = np.zeros(no_cmd.size, dtype=bool)
    k = 0
    while k < no_cmd.size:
        if no_cmd[k]:
            j = k
            while j < no_cmd.size and no_cmd[j]:
                j += 1
            if j - k >= CMD_GAP_MIN:
                run[k:j] = True
            k = j
        else:
            k += 1
    return ~received | ~stepped | run


def stalls(mask, sample_time: float, merge_s: float | None = None) -> list[tuple[int, int]]:
    """Return the stalls as [(first, last + 1)] sample ranges; gaps < ``merge_s`` join."""
    merge = ISOLATED['merge_s'] if merge_s is None else merge_s
    idx = np.flatnonzero(np.asarray(mask, dtype=bool))
    out: list[list[int]] = []
    for k in idx.tolist():
        if out and (k - out[-1][1]) * sample_time <= merge:
            out[-1][1] = k + 1
        else:
            out.append([k, k + 1])
    return [(a, b) for a, b in out]


def stall_cause(duration_s: float, steal_s: float | None, wait_ms: float | None) -> str:
    """Say what most likely took the CPU during a stall of ``duration_s``.

    ``steal_s``: host steal time around it (:class:`HostCpuSeries`); ``wait_ms``: how long the
    loop's processes waited in the guest's run queue around it (other local processes).
    """
    if steal_s is not None and steal_s >= STEAL_SHARE * duration_s:
        return (f'host steal {1e3 * steal_s:.0f} ms around it: the VM host took the CPU '
                '(environmental, no priority inside the guest prevents it)')
    if wait_ms is not None and wait_ms >= max(WAIT_MIN_MS, 1e3 * WAIT_SHARE * duration_s):
        return (f'local load: the loop processes waited {wait_ms:.0f} ms in the run queue '
                'around it (other processes on this machine)')
    parts = []
    if steal_s is not None:
        parts.append(f'host steal {1e3 * steal_s:.0f} ms')
    if wait_ms is not None:
        parts.append(f'run-queue wait {wait_ms:.0f} ms')
    return ('cause not seen (' + (', '.join(parts) or 'no CPU figures') + ' around it)')


def _abs_max(a: np.ndarray) -> float:
    a = np.abs(a[np.isfinite(a)])
    return float(a.max()) if a.size else 0.0


def _rms_of(a: np.ndarray) -> float | None:
    a = a[np.isfinite(a)]
    return float(np.sqrt(np.mean(a ** 2))) if a.size else None


def stall_cost(err, cmd, stall: tuple[int, int], sample_time: float,
               recovery_s: float | None = None) -> dict[str, float | None]:
    """Return what a stall cost: error and command over it and after it against the rest.

    ``err``: tracking error per sample (rad, NaN where unknown); ``cmd``: motor commands per
    sample (rad/s, one or more columns). The window is the stall plus ``recovery_s``.
    """
    rec = ISOLATED['recovery_s'] if recovery_s is None else recovery_s
    err = np.asarray(err, dtype=float)
    cmd = np.asarray(cmd, dtype=float).reshape(len(err), -1)
    a, b = stall
    lo = max(0, a - 1)
    hi = min(len(err), b + int(math.ceil(rec / sample_time)))
    inside = np.zeros(len(err), dtype=bool)
    inside[lo:hi] = True
    return {'err_max_in': _abs_max(err[inside]), 'err_max_out': _abs_max(err[~inside]),
            'cmd_max_in': _abs_max(cmd[inside]), 'cmd_max_out': _abs_max(cmd[~inside]),
            'rmse': _rms_of(err), 'rmse_without': _rms_of(err[~inside])}


def _cost_free(c: Mapping[str, float | None]) -> list[str]:
    """Return why a stall cost accuracy (empty: it did not)."""
    why = []
    if c['err_max_in'] > max(c['err_max_out'], ISOLATED['err_floor_rad']):
        why.append(f'the error reached {math.degrees(c["err_max_in"]):.2f} deg there '
                   f'({math.degrees(c["err_max_out"]):.2f} deg elsewhere)')
    if c['cmd_max_in'] > c['cmd_max_out']:
        why.append(f'the motor command reached {c["cmd_max_in"]:.2f} rad/s there '
                   f'({c["cmd_max_out"]:.2f} rad/s elsewhere)')
    if (c['rmse'] is not None and c['rmse_without']
            and c['rmse'] > ISOLATED['rmse_factor'] * c['rmse_without']):
        why.append(f'RMSE {math.degrees(c["rmse"]):.3f} deg, '
                   f'{math.degrees(c["rmse_without"]):.3f} without it')
    return why


def classify(loop: Mapping[str, Any], reasons: list[str], err, cmd,
             sample_time: float) -> dict[str, Any]:
    """Return the run's verdict: ``{'verdict': 'ok'|'noted'|'degraded', 'notes': [...]}``.

    ``reasons``: :func:`degraded_reasons` of the run; ``loop`` carries ``stalls`` (from the
    experiment: ``[{'first', 'end', 'cause'}]``, sample ranges); ``err`` / ``cmd``: the run's
    tracking error and motor commands per sample. See the comment above :data:`ISOLATED`.
    """
    if not reasons:
        return {'verdict': 'ok', 'notes': []}
    st = loop.get('stalls')
    why_not: list[str] = []
    if not isinstance(st, list):
        why_not.append('no stall record')
        st = []
    elif not st:
        why_not.append('the events are not located in the run')
    else:
        # a single missing sample elsewhere (one lost message, one skipped step) is the
        # noise of an idle machine, not a second stall; the longest stall is the episode
        long = [x for x in st if int(x['end']) - int(x['first']) >= ISOLATED['min_stall_samples']]
        if len(long) > ISOLATED['max_stalls']:
            why_not.append(f'{len(long)} stalls')
        else:
            st = [max(st, key=lambda x: int(x['end']) - int(x['first']))]
    for key in RATE_KEYS:
        th = THRESHOLDS['real_time_factor_min' if key == 'real_time_factor' else key]
        v = loop.get(key)
        if v is not None and (v < th if key == 'real_time_factor' else v > th):
            why_not.append(f'{key} beyond its threshold')
    for key in EVENT_KEYS:
        v = loop.get(key)
        if v is not None and v > ISOLATED['max_events_each'] and key != 'dropped_periods':
            why_not.append(f'{key} {v}x')
    if loop.get('safety_trips'):
        why_not.append('the rig tripped: its drives stayed stopped')   # never a passing stall
    notes: list[str] = []
    if len(st) == 1:
        s = st[0]
        a, b = int(s['first']), int(s['end'])
        dur = (b - a) * sample_time
        if dur > ISOLATED['max_stall_s']:
            why_not.append(f'a stall of {1e3 * dur:.0f} ms')
        dropped = loop.get('dropped_periods') or 0
        if dropped * sample_time > ISOLATED['max_stall_s']:
            why_not.append(f'{dropped} dropped periods')
        cost = stall_cost(err, cmd, (a, b), sample_time)
        hurt = _cost_free(cost)
        why_not += hurt
        notes.append(f'one stall of {1e3 * dur:.0f} ms at {a * sample_time:.2f} s '
                     f'({b - a} samples): ' + '; '.join(reasons))
        if s.get('cause'):
            notes.append(f'cause: {s["cause"]}')
        if not hurt:
            notes.append(f'tracking not affected: error up to '
                         f'{math.degrees(cost["err_max_in"]):.2f} deg there, '
                         f'{math.degrees(cost["err_max_out"]):.2f} elsewhere; command up to '
                         f'{cost["cmd_max_in"]:.2f} rad/s there, {cost["cmd_max_out"]:.2f} '
                         'elsewhere')
    else:
        for s in st[:3]:
            if s.get('cause'):
                notes.append(f'stall at {int(s["first"]) * sample_time:.2f} s: {s["cause"]}')
    if why_not:
        return {'verdict': 'degraded', 'notes': notes + [f'flagged: {"; ".join(why_not)}']}
    return {'verdict': 'noted', 'notes': notes}
