# SPDX-License-Identifier: Apache-2.0
"""Metrics of experiment runs (the ``metrics.json`` contract) computed from RunLogs only.

Everything here reads a :class:`~tensegrity_mpc.analysis.runlog.RunLog`, so the lockstep runner and
``tensegrity-analyse`` (which rebuilds RunLogs from bags) give the same numbers for the same
data. Angles are reported in degrees, tensions in N, stiffness in N m/rad, times in ms.

Tracking error is ``theta_ref - theta_meas`` on the *measured* (encoder) angle, as on the rig;
the simulator's true angle gives ``rmse_true_deg`` beside it. Samples where the reference or
the angle is NaN (e.g. before the first reference arrived in a bag) are left out.

A metric that cannot be computed from the log (no true angle on hardware, no tension
set-point in the velocity formulation, no MPC timing) is ``None`` (``null`` in JSON).
"""

from __future__ import annotations

from collections.abc import Mapping
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from tensegrity_mpc.analysis import loop_quality
from tensegrity_mpc.analysis.runlog import (
    PHASE_HOLD,
    PHASE_STIFFNESS,
    PHASE_TRACKING,
    PHASES,
    RunLog,
)
from tensegrity_mpc.model import angular_stiffness, MechanismParams, TensionLimits

# Window (s) averaged at the start and at the end of the stiffness phase for k_theta_start/end.
K_WINDOW_S = 0.25
# Number of equal-duration bins whose means must be monotonic for k_theta_monotonic.
K_MONOTONIC_BINS = 20
# The static error is the mean |error| over this last stretch of the run (s).
STATIC_WINDOW_S = 1.0

SOURCES = ('simulation', 'hardware')


def _deg(x: float | None) -> float | None:
    return None if x is None else math.degrees(x)


def _finite_or_none(x: Any) -> float | None:
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def mechanism_of(log: RunLog) -> MechanismParams:
    """Mechanism parameters in effect for a run (``meta['mechanism']``, else the defaults)."""
    mech = log.meta.get('mechanism') if isinstance(log.meta, Mapping) else None
    return MechanismParams.from_dict(mech) if mech else MechanismParams()


def limits_of(log: RunLog) -> TensionLimits:
    """Tension limits in effect for a run (``meta['limits']``, else the defaults)."""
    lim = log.meta.get('limits') if isinstance(log.meta, Mapping) else None
    if lim:
        return TensionLimits(float(lim['tau_min']), float(lim['tau_max']))
    return TensionLimits()


def k_theta_series(log: RunLog, p: MechanismParams | None = None) -> np.ndarray:
    """Angular stiffness (N m/rad) of eq. (5) from measured tensions and measured angle.

    Falls back to the recorded ``k_theta`` column where the measured tensions are missing.
    """
    p = p or mechanism_of(log)
    theta = np.asarray(log['theta_meas'], dtype=float)
    tau = np.asarray(log['tau_meas'], dtype=float).reshape(-1, 2)
    h = 0.5 * theta
    k = p.k * p.L ** 2 - 0.5 * p.L * (np.cos(h) * tau[:, 0] + np.sin(h) * tau[:, 1])
    if 'k_theta' in log.data:
        rec = np.asarray(log['k_theta'], dtype=float)
        k = np.where(np.isfinite(k), k, rec)
    return k


def tracking_error(log: RunLog, which: str = 'theta_meas') -> np.ndarray:
    """Return ``theta_ref - theta`` (rad) per sample, NaN where either is missing."""
    return np.asarray(log['theta_ref'], dtype=float) - np.asarray(log[which], dtype=float)


def _rms(e: np.ndarray) -> float | None:
    e = e[np.isfinite(e)]
    return float(np.sqrt(np.mean(e ** 2))) if e.size else None


def _max_abs(e: np.ndarray) -> float | None:
    e = e[np.isfinite(e)]
    return float(np.max(np.abs(e))) if e.size else None


def _mean_abs(e: np.ndarray) -> float | None:
    e = e[np.isfinite(e)]
    return float(np.mean(np.abs(e))) if e.size else None


def _min_max(a: np.ndarray) -> tuple[float | None, float | None]:
    a = np.asarray(a, dtype=float)
    a = a[np.isfinite(a)]
    if not a.size:
        return None, None
    return float(a.min()), float(a.max())


def _phase_index(log: RunLog, phase: str) -> np.ndarray:
    if 'phase' not in log.data:
        return np.zeros(0, dtype=int)
    return np.flatnonzero(np.asarray(log['phase']) == PHASES.index(phase))


def _solve_stats(log: RunLog) -> dict[str, Any]:
    deadline_ms = 1000.0 * float(log.sample_time)
    s = np.asarray(log.data.get('solve_ms', np.zeros(0)), dtype=float)
    s = s[np.isfinite(s)]
    it = np.asarray(log.data.get('qp_iter', np.zeros(0)), dtype=float)
    it = it[np.isfinite(it)]
    out: dict[str, Any] = {
        'deadline_ms': deadline_ms,
        'deadline_misses': int(log.deadline_misses),
        'solve_ms_median': None, 'solve_ms_p99': None, 'solve_ms_max': None,
        'solve_ms_over_deadline': None, 'qp_iter_median': None,
    }
    if s.size:
        out.update(solve_ms_median=float(np.median(s)), solve_ms_p99=float(np.percentile(s, 99)),
                   solve_ms_max=float(s.max()),
                   solve_ms_over_deadline=int(np.count_nonzero(s > deadline_ms)))
    if it.size:
        out['qp_iter_median'] = float(np.median(it))
    return out


def _window(t: np.ndarray, idx: np.ndarray, seconds: float, at_end: bool) -> np.ndarray:
    """Return the indices of ``idx`` within ``seconds`` of its first (or last) sample time."""
    if not idx.size:
        return idx
    tt = t[idx]
    if at_end:
        return idx[tt >= tt[-1] - seconds]
    return idx[tt <= tt[0] + seconds]


def linear_fit_r2(t: np.ndarray, y: np.ndarray) -> tuple[float | None, float | None]:
    """Slope and coefficient of determination R^2 of a least-squares line ``y(t)``."""
    ok = np.isfinite(t) & np.isfinite(y)
    t, y = t[ok], y[ok]
    if t.size < 3 or np.ptp(t) == 0.0:
        return None, None
    slope, icpt = np.polyfit(t, y, 1)
    ss_res = float(np.sum((y - (slope * t + icpt)) ** 2))
    ss_tot = float(np.sum((y - y.mean()) ** 2))
    r2 = 1.0 - ss_res / ss_tot if ss_tot > 0.0 else 1.0
    return float(slope), float(r2)


def monotonicity(t: np.ndarray, y: np.ndarray, bins: int = K_MONOTONIC_BINS) -> float | None:
    """Fraction of consecutive bin means of ``y`` that move in the direction of the overall change.

    Binning (equal durations) averages out sensor noise, so a noisy but steadily falling K_theta
    gives 1.0; a series that wanders back and forth gives about 0.5.
    """
    ok = np.isfinite(t) & np.isfinite(y)
    t, y = t[ok], y[ok]
    if t.size < 2 * bins or np.ptp(t) == 0.0:
        return None
    edges = np.linspace(t[0], t[-1], bins + 1)
    which = np.clip(np.searchsorted(edges, t, side='right') - 1, 0, bins - 1)
    means = np.array([y[which == b].mean() for b in range(bins) if np.any(which == b)])
    d = np.diff(means)
    direction = np.sign(means[-1] - means[0])
    if direction == 0.0:
        return 0.0
    return float(np.mean(np.sign(d) == direction))


def _stiffness_metrics(log: RunLog) -> dict[str, Any]:
    t = np.asarray(log['t'], dtype=float)
    idx = _phase_index(log, PHASE_STIFFNESS)
    out: dict[str, Any] = dict.fromkeys(
        ('k_theta_start', 'k_theta_end', 'k_theta_change', 'k_theta_slope_per_s',
         'k_theta_linearity_r2', 'k_theta_monotonicity', 'k_theta_monotonic',
         'theta_max_dev_deg', 'theta_max_dev_true_deg', 'stiffness_duration_s',
         'stiffness_tension_min_n', 'stiffness_tension_max_n'))
    if not idx.size:
        return out
    k = k_theta_series(log)
    k0 = float(np.nanmean(k[_window(t, idx, K_WINDOW_S, at_end=False)]))
    k1 = float(np.nanmean(k[_window(t, idx, K_WINDOW_S, at_end=True)]))
    slope, r2 = linear_fit_r2(t[idx], k[idx])
    mono = monotonicity(t[idx], k[idx])
    lo, hi = _min_max(np.asarray(log['tau_meas'])[idx])
    out.update(
        k_theta_start=_finite_or_none(k0), k_theta_end=_finite_or_none(k1),
        k_theta_change=_finite_or_none(k1 - k0), k_theta_slope_per_s=slope,
        k_theta_linearity_r2=r2, k_theta_monotonicity=mono,
        k_theta_monotonic=None if mono is None else bool(mono == 1.0),
        theta_max_dev_deg=_deg(_max_abs(tracking_error(log)[idx])),
        theta_max_dev_true_deg=_deg(_max_abs(tracking_error(log, 'theta_true')[idx])),
        stiffness_duration_s=float(t[idx[-1]] - t[idx[0]]),
        stiffness_tension_min_n=lo, stiffness_tension_max_n=hi)
    return out


def probe_metrics(log: RunLog) -> dict[str, Any]:
    """Stiffness measured by external torque steps (``stiffness_probe``) against eq. (5).

    Per pretension level, K is the least-squares slope of the applied torque against the
    steady mean angle of each step (measured encoder angle, and the true angle beside it);
    eq. (5) is evaluated from the mean measured tensions and angle of the zero-torque step.
    """
    extra = log.meta.get('extra') or {}
    windows = extra.get('probe_windows') or []
    t = np.asarray(log['t'], dtype=float)
    p = mechanism_of(log)
    levels: dict[int, dict[str, list[float]]] = {}
    for w in windows:
        idx = (t >= w['start']) & (t < w['end'])
        if not np.any(idx):
            continue
        lv = levels.setdefault(int(w['level']), {'lambda': w['lambda'], 'g': [], 'th': [],
                                                  'th_true': [], 'k5': []})
        lv['g'].append(float(np.mean(log['ext_torque'][idx])))
        lv['th'].append(float(np.mean(log['theta_meas'][idx])))
        lv['th_true'].append(float(np.nanmean(log['theta_true'][idx])))
        if w['torque'] == 0.0:
            tau = np.mean(log['tau_meas'][idx], axis=0)
            lv['k5'].append(angular_stiffness(p, lv['th'][-1], tau))

    def slope_k(g: list[float], th: list[float]) -> float | None:
        if len(g) < 2 or np.ptp(th) == 0.0:
            return None
        # Gamma_ext = K (theta - theta_0): K = -dGamma/dtheta of the cables.
        return float(np.polyfit(np.asarray(th), np.asarray(g), 1)[0])

    rows = []
    for i in sorted(levels):
        lv = levels[i]
        rows.append({'lambda': lv['lambda'], 'tau_norm_n': p.L * lv['lambda'],
                     'k_measured': slope_k(lv['g'], lv['th']),
                     'k_measured_true_angle': slope_k(lv['g'], lv['th_true']),
                     'k_eq5': lv['k5'][0] if lv['k5'] else None})
    errs = [abs(r['k_measured'] / r['k_eq5'] - 1.0) for r in rows
            if r['k_measured'] is not None and r['k_eq5']]
    km = [r['k_measured'] for r in rows if r['k_measured'] is not None]
    return {'probe': rows,
            'k_probe_max_rel_err': max(errs) if errs else None,
            'k_probe_decreases_with_tension': bool(len(km) > 1 and np.all(np.diff(km) < 0))}


def is_stiffness_experiment(log: RunLog) -> bool:
    """Tell whether a run has a stiffness-modulation phase (by name or by its phase labels)."""
    return log.experiment.startswith('stiffness') or bool(_phase_index(log, PHASE_STIFFNESS).size)


def _loop_metrics(log: RunLog) -> dict[str, Any]:
    """How the loop ran (graph runs, :mod:`.loop_quality`); {} in lockstep."""
    loop = log.meta.get('loop')
    if not isinstance(loop, dict):
        return {}
    reasons = list(log.meta.get('degraded') or [])
    cmd = log.data.get('motor_vel_cmd')
    v = loop_quality.classify(loop, reasons, tracking_error(log),
                              np.zeros((len(log), 0)) if cmd is None else cmd, log.sample_time)
    degraded = v['verdict'] == 'degraded'
    # degraded_reasons: what flags the run; a "noted" run's events are in loop_notes
    return {'loop': loop, 'degraded': degraded, 'degraded_reasons': reasons if degraded else [],
            'loop_verdict': v['verdict'], 'loop_notes': v['notes']}


def compute(log: RunLog) -> dict[str, Any]:
    """Metrics of one experiment run (one entry of ``metrics.json['experiments']``).

    Every run gets the tracking metrics (RMSE over the whole run incl. hold, on the measured
    angle; static error over the last second; tension ranges; MPC timing; the largest motor
    velocity command). A graph run also gets how its loop ran (``loop``) and whether it was
    ``degraded`` (with ``degraded_reasons``). Runs with a
    stiffness phase (``stiffness_*``) also get the stiffness metrics of that phase.
    """
    if len(log) == 0:
        raise ValueError(f'run {log.experiment!r} has no samples')
    t = np.asarray(log['t'], dtype=float)
    err = tracking_error(log)
    err_true = tracking_error(log, 'theta_true')
    last = np.flatnonzero(t >= t[-1] - STATIC_WINDOW_S)
    tau_lo, tau_hi = _min_max(log['tau_meas'])
    cmd_lo, cmd_hi = _min_max(log.data.get('tau_cmd', np.zeros(0)))
    true_lo, true_hi = _min_max(log.data.get('tau_true', np.zeros(0)))
    lim = limits_of(log)
    out: dict[str, Any] = {
        'kind': 'stiffness' if is_stiffness_experiment(log) else 'tracking',
        'duration_s': float(t[-1] - t[0]),
        'n_samples': len(log),
        'rmse_deg': _deg(_rms(err)),
        'rmse_true_deg': _deg(_rms(err_true)),
        'max_abs_err_deg': _deg(_max_abs(err)),
        'static_err_deg': _deg(_mean_abs(err[last])),
        'static_err_true_deg': _deg(_mean_abs(err_true[last])),
    }
    for phase in (PHASE_TRACKING, PHASE_HOLD):
        idx = _phase_index(log, phase)
        out[f'rmse_{phase}_deg'] = _deg(_rms(err[idx])) if idx.size else None
    out.update({
        'tension_min_n': tau_lo, 'tension_max_n': tau_hi,
        'tension_true_min_n': true_lo, 'tension_true_max_n': true_hi,
        'tension_cmd_min_n': cmd_lo, 'tension_cmd_max_n': cmd_hi,
        'tau_min_n': lim.tau_min, 'tau_max_n': lim.tau_max,
    })
    out.update(_solve_stats(log))
    cmd = np.asarray(log.data.get('motor_vel_cmd', np.zeros(0)), dtype=float)
    cmd = np.abs(cmd[np.isfinite(cmd)])
    out['motor_cmd_max_abs'] = float(cmd.max()) if cmd.size else None   # rad/s
    out.update(_loop_metrics(log))
    if log.experiment == 'stiffness_probe':
        out['kind'] = 'probe'
        out.update(probe_metrics(log))
    elif out['kind'] == 'stiffness':
        out.update(_stiffness_metrics(log))
    return {k: (_finite_or_none(v) if isinstance(v, float) else v) for k, v in out.items()}


def summarise(logs: Mapping[str, RunLog], formulation: str | None = None,
              source: str | None = None) -> dict[str, Any]:
    """Return the whole ``metrics.json`` document for the runs in ``logs`` (name -> RunLog).

    ``formulation`` and ``source`` default to those of the logs, which must then agree.
    """
    if not logs:
        raise ValueError('no runs to summarise')

    def common(attr: str) -> str:
        vals = sorted({getattr(lg, attr) for lg in logs.values()})
        if len(vals) != 1:
            raise ValueError(f'runs disagree on {attr}: {vals}; pass {attr}= explicitly')
        return vals[0]

    source = source or common('source')
    if source not in SOURCES:
        raise ValueError(f'source must be one of {SOURCES}, got {source!r}')
    return {
        'source': source,
        'formulation': formulation or common('formulation'),
        'experiments': {name: compute(log) for name, log in logs.items()},
    }


def to_json(metrics: Mapping[str, Any]) -> str:
    """Serialise metrics as strict JSON (NaN and inf become ``null``)."""
    def clean(v: Any) -> Any:
        if isinstance(v, Mapping):
            return {str(k): clean(x) for k, x in v.items()}
        if isinstance(v, (list, tuple)):
            return [clean(x) for x in v]
        if isinstance(v, (bool, np.bool_)):
            return bool(v)
        if isinstance(v, (np.integer,)):
            return int(v)
        if isinstance(v, (float, np.floating)):
            return _finite_or_none(v)
        return v
    return json.dumps(clean(metrics), indent=2, allow_nan=False) + '\n'


def write_json(metrics: Mapping[str, Any], path: str | Path) -> Path:
    """Write ``metrics.json`` (strict JSON) and return its path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(to_json(metrics), encoding='utf-8')
    return path
