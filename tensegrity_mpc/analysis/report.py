# SPDX-License-Identifier: Apache-2.0
"""``report.md`` against the paper's Table 1 and PNG figures in the spirit of its Fig. 3 and 4.

One run (a ``metrics.json`` document plus its RunLogs) or several labelled runs (e.g. torque vs
velocity formulation, or simulation vs rig) side by side: one table with a column per run,
figures with the runs overlaid. Figures use matplotlib's object API on the Agg canvas (no
pyplot state, no display needed).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
import math
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from tensegrity_mpc.analysis import metrics as M
from tensegrity_mpc.analysis.runlog import PHASE_STIFFNESS, PHASES, RunLog

# The paper's hardware results (Table 1 and section 4).
PAPER_RMSE_DEG = {  # trajectory: (PID [10], paper MPC)
    'track_30s': (0.97, 0.47),
    'track_5s': (3.6, 1.28),
    'track_1s': (None, 4.36),
}
PAPER_STATIC_ERR_DEG = 0.225   # "less than or equal to", one encoder count
PAPER_K_THETA = (0.98, 0.89)   # N m/rad, start -> end of the stiffness modulation
TRACK_ORDER = ('track_30s', 'track_5s', 'track_1s')

FIG_TRACKING = 'fig3_tracking.png'
FIG_STIFFNESS = 'fig4_stiffness.png'
FIG_SOLVE = 'solve_times.png'


class Run(NamedTuple):
    """One labelled set of results: a metrics.json document and (optionally) its RunLogs."""

    label: str
    metrics: Mapping[str, Any]
    logs: Mapping[str, RunLog] | None = None


def default_label(metrics: Mapping[str, Any]) -> str:
    """Return a column label such as ``simulation, torque``."""
    return f"{metrics.get('source', '?')}, {metrics.get('formulation', '?')}"


def as_runs(metrics: Any, logs: Any = None) -> list[Run]:
    """Normalise the accepted inputs of :func:`write_report` to a list of :class:`Run`.

    ``metrics`` is one metrics.json document (``{"source", "formulation", "experiments"}``), a
    comparison document (``{"runs": {label: document}}``), a sequence of :class:`Run` or of
    ``(label, document)`` pairs. ``logs`` is, accordingly, one ``{experiment: RunLog}`` dict,
    a ``{label: {experiment: RunLog}}`` dict or a sequence aligned with the runs, or None.
    """
    if isinstance(metrics, Mapping) and 'experiments' in metrics:
        return [Run(default_label(metrics), metrics, logs)]
    if isinstance(metrics, Mapping) and 'runs' in metrics:
        pairs = list(metrics['runs'].items())
    elif isinstance(metrics, Sequence) and not isinstance(metrics, (str, bytes)):
        pairs = [tuple(r[:2]) if not isinstance(r, Run) else (r.label, r.metrics)
                 for r in metrics]
        if logs is None and all(isinstance(r, Run) for r in metrics):
            logs = [r.logs for r in metrics]
    else:
        raise TypeError(f'metrics must be a metrics.json dict or a list of runs, got '
                        f'{type(metrics).__name__}')
    labels = [str(label) for label, _ in pairs]
    if len(set(labels)) != len(labels):
        raise ValueError(f'run labels must be unique, got {labels}')
    if logs is None:
        per_run = [None] * len(pairs)
    elif isinstance(logs, Mapping):
        per_run = [logs.get(label) for label in labels]
    else:
        per_run = list(logs)
        if len(per_run) != len(pairs):
            raise ValueError(f'{len(pairs)} runs but {len(per_run)} sets of logs')
    return [Run(label, doc, lg) for (label, doc), lg in zip(pairs, per_run, strict=True)]


# --- markdown --------------------------------------------------------------------------------

def _fmt(v: Any, digits: int = 2) -> str:
    if v is None:
        return '-'
    if isinstance(v, bool):
        return 'yes' if v else 'no'
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    v = float(v)
    if not math.isfinite(v):
        return '-'
    return f'{v:.{digits}f}'


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    out = ['| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header)]
    out += ['| ' + ' | '.join(r) + ' |' for r in rows]
    return out


def _get(run: Run, exp: str, key: str) -> Any:
    return run.metrics.get('experiments', {}).get(exp, {}).get(key)


def _experiments(runs: list[Run]) -> list[str]:
    seen: list[str] = []
    for r in runs:
        for name in r.metrics.get('experiments', {}):
            if name not in seen:
                seen.append(name)
    order = {n: i for i, n in enumerate(TRACK_ORDER)}
    return sorted(seen, key=lambda n: (n.startswith('stiffness'), order.get(n, 99), n))


def _kind(runs: list[Run], exp: str) -> str:
    for r in runs:
        kind = r.metrics.get('experiments', {}).get(exp, {}).get('kind')
        if kind:
            return kind
    return 'stiffness' if exp.startswith('stiffness') else 'tracking'


def markdown(runs: list[Run], figures: Sequence[str] = ()) -> str:
    """Return the text of report.md for one or several runs."""
    exps = _experiments(runs)
    tracking = [e for e in exps if _kind(runs, e) == 'tracking']
    stiffness = [e for e in exps if _kind(runs, e) == 'stiffness']
    lines = ['# Results against the paper (Jurado Realpe et al., Table 1 and Fig. 3/4)', '']
    for r in runs:
        src = r.metrics.get('source', '?')
        where = ('**simulation** (the simulated plant, not the rig)' if src == 'simulation'
                 else f'**{src}**')
        lines.append(f'- Column **{r.label}**: our numbers come from {where}; formulation '
                     f"`{r.metrics.get('formulation', '?')}`.")
    lines += ["- The paper's numbers (PID [10] and paper MPC) were measured on **hardware**.",
              '- RMSE over the whole run including the hold, on the measured (encoder) angle; '
              'static error = mean |error| over the last second (paper: <= '
              f'{PAPER_STATIC_ERR_DEG} deg, one encoder count).', '']

    if tracking:
        lines += ['## Trajectory tracking (Table 1)', '']
        header = ['trajectory', 'PID [10] RMSE (hw)', 'paper MPC RMSE (hw)']
        for r in runs:
            header += [f'{r.label} RMSE', f'{r.label} RMSE true', f'{r.label} static err']
        rows = []
        for e in tracking:
            pid, mpc = PAPER_RMSE_DEG.get(e, (None, None))
            row = [e, _fmt(pid), _fmt(mpc)]
            for r in runs:
                row += [_fmt(_get(r, e, 'rmse_deg')), _fmt(_get(r, e, 'rmse_true_deg')),
                        _fmt(_get(r, e, 'static_err_deg'), 3)]
            rows.append(row)
        lines += _table(header, rows) + ['', 'All angles in degrees.', '']

    if stiffness:
        lines += ['## Stiffness modulation (Fig. 4)', '']
        for e in stiffness:
            header = ['quantity', 'paper (hw)'] + [r.label for r in runs]
            spec = [
                ('K_theta start (N m/rad)', 'k_theta_start', _fmt(PAPER_K_THETA[0]), 3),
                ('K_theta end (N m/rad)', 'k_theta_end', _fmt(PAPER_K_THETA[1]), 3),
                ('K_theta linearity R^2', 'k_theta_linearity_r2', 'linear', 3),
                ('K_theta monotonic', 'k_theta_monotonic', 'yes', 0),
                ('max angle deviation (deg)', 'theta_max_dev_deg', '-', 3),
                ('tension min / max (N)', None, '-', 2),
                ('RMSE whole run (deg)', 'rmse_deg', '-', 2),
            ]
            rows = []
            for title, key, paper, digits in spec:
                row = [title, paper]
                for r in runs:
                    if key is None:
                        row.append(f"{_fmt(_get(r, e, 'tension_min_n'))} / "
                                   f"{_fmt(_get(r, e, 'tension_max_n'))}")
                    else:
                        row.append(_fmt(_get(r, e, key), digits))
                rows.append(row)
            lines += [f'### {e}', ''] + _table(header, rows) + ['']

    for e in [e for e in exps if _kind(runs, e) == 'probe']:
        lines += ['## Measured stiffness (stiffness_probe)', '',
                  'K_theta = dGamma/dtheta from external torque steps with the cables held, '
                  'against eq. (5) from the measured tensions (N m/rad).', '']
        header = ['lambda', 'norm of tau (N)', 'eq. (5)']
        for r in runs:
            header += [f'{r.label} measured', f'{r.label} error']
        base = next(r for r in runs if _get(r, e, 'probe'))
        rows = []
        for i, ref in enumerate(_get(base, e, 'probe')):
            row = [_fmt(ref['lambda'], 1), _fmt(ref['tau_norm_n']), _fmt(ref['k_eq5'], 3)]
            for r in runs:
                pr = _get(r, e, 'probe') or []
                k = pr[i]['k_measured'] if i < len(pr) else None
                err = (None if k is None or not pr[i]['k_eq5']
                       else f'{100 * (k / pr[i]["k_eq5"] - 1):+.1f} %')
                row += [_fmt(k, 3), err or '-']
            rows.append(row)
        lines += _table(header, rows)
        lines += ['', 'Decreases with tension: ' + ', '.join(
            f"{r.label} {'yes' if _get(r, e, 'k_probe_decreases_with_tension') else 'no'}"
            for r in runs), '']

    lines += ['## Tensions and MPC timing', '']
    header = ['experiment', 'run', 'tau meas min/max (N)', 'tau cmd min/max (N)',
              'solve median / p99 / max (ms)', 'deadline (ms)', 'misses']
    rows = []
    for e in exps:
        for r in runs:
            if e not in r.metrics.get('experiments', {}):
                continue
            rows.append([
                e, r.label,
                f"{_fmt(_get(r, e, 'tension_min_n'))} / {_fmt(_get(r, e, 'tension_max_n'))}",
                f"{_fmt(_get(r, e, 'tension_cmd_min_n'))} / "
                f"{_fmt(_get(r, e, 'tension_cmd_max_n'))}",
                f"{_fmt(_get(r, e, 'solve_ms_median'))} / {_fmt(_get(r, e, 'solve_ms_p99'))} / "
                f"{_fmt(_get(r, e, 'solve_ms_max'))}",
                _fmt(_get(r, e, 'deadline_ms'), 1),
                _fmt(_get(r, e, 'deadline_misses'))])
    lines += _table(header, rows) + ['']
    lines += _loop_lines(runs, exps)
    if figures:
        lines += ['## Figures', ''] + [f'![{Path(f).stem}]({Path(f).name})' for f in figures]
        lines.append('')
    return '\n'.join(lines)


def _loop_lines(runs: list[Run], exps: list[str]) -> list[str]:
    """Return the loop-quality table of graph runs (issue 18); none for lockstep runs."""
    rows = []
    for e in exps:
        for r in runs:
            m = r.metrics.get('experiments', {}).get(e)
            if not m or 'degraded' not in m:
                continue
            lp = m.get('loop') or {}
            late = lp.get('late_command_fraction')
            rows.append([
                e, r.label, '**DEGRADED**' if m['degraded'] else
                'noted' if m.get('loop_verdict') == 'noted' else 'ok',
                _fmt(lp.get('real_time_factor'), 3),
                '-' if late is None else f'{100 * late:.1f} %',
                f"{_fmt(lp.get('command_latency_p99_ms'), 1)} / "
                f"{_fmt(lp.get('sample_time_ms'), 0)}",
                _fmt(lp.get('watchdog_trips')), _fmt(lp.get('controller_holds')),
                _fmt(lp.get('tension_loop_recoveries')),
                '; '.join((m.get('degraded_reasons') or []) + (m.get('loop_notes') or []))
                or '-'])
    if not rows:
        return []
    header = ['experiment', 'run', 'loop', 'plant x real time', 'commands late',
              'latency p99 / period (ms)', 'watchdog trips', 'controller holds',
              'gap recoveries', 'why']
    return (['## Loop quality (graph runs)', '',
             'A degraded run did not keep its period (a busy machine): its figures measure the '
             'machine as much as the controller. A noted run had one short stall that cost '
             'no accuracy (its cause is in the notes: host steal time or local load). '
             'Thresholds: '
             'tensegrity_mpc/analysis/loop_quality.py.',
             ''] + _table(header, rows) + [''])


# --- figures ---------------------------------------------------------------------------------

def _new_figure(rows: int, cols: int, width: float = 4.2, height: float = 2.4) -> Any:
    from matplotlib.figure import Figure
    fig = Figure(figsize=(width * cols, height * rows), layout='constrained')
    axes = np.asarray(fig.subplots(rows, cols, squeeze=False, sharex='col'))
    return fig, axes


def _shade_stiffness(ax: Any, log: RunLog) -> None:
    if 'phase' not in log.data:
        return
    idx = np.flatnonzero(np.asarray(log['phase']) == PHASES.index(PHASE_STIFFNESS))
    if idx.size:
        ax.axvspan(log['t'][idx[0]], log['t'][idx[-1]], color='0.9', zorder=0)


def _with_logs(runs: list[Run], exp: str) -> list[tuple[str, RunLog]]:
    return [(r.label, r.logs[exp]) for r in runs if r.logs and exp in r.logs]


def figure_tracking(runs: list[Run], exps: list[str], path: Path) -> Path:
    """Fig. 3: desired vs measured angle (deg) and tracking error (deg), runs overlaid."""
    fig, axes = _new_figure(2, len(exps))
    for j, e in enumerate(exps):
        top, bot = axes[0, j], axes[1, j]
        for i, (label, log) in enumerate(_with_logs(runs, e)):
            t = log['t']
            if i == 0:
                top.plot(t, np.degrees(log['theta_ref']), 'k--', lw=1.0, label='desired')
            top.plot(t, np.degrees(log['theta_meas']), lw=1.0, label=f'measured ({label})')
            bot.plot(t, np.degrees(M.tracking_error(log)), lw=0.8, label=label)
        top.set_title(e)
        top.set_ylabel('theta (deg)')
        bot.set_ylabel('error (deg)')
        bot.set_xlabel('time (s)')
        for ax in (top, bot):
            ax.grid(True, alpha=0.3)
        top.legend(fontsize='small')
    fig.savefig(path, dpi=110)
    return path


def figure_stiffness(runs: list[Run], exps: list[str], path: Path) -> Path:
    """Fig. 4: angle, tensions against their limits, K_theta over time, runs overlaid."""
    fig, axes = _new_figure(3, len(exps), height=2.2)
    for j, e in enumerate(exps):
        ax_th, ax_tau, ax_k = axes[:, j]
        logs = _with_logs(runs, e)
        for i, (label, log) in enumerate(logs):
            t = log['t']
            sfx = f' ({label})' if len(logs) > 1 else ''
            if i == 0:
                for ax in (ax_th, ax_tau, ax_k):
                    _shade_stiffness(ax, log)
                ax_th.plot(t, np.degrees(log['theta_ref']), 'k--', lw=1.0, label='desired')
                lim = M.limits_of(log)
                for v in (lim.tau_min, lim.tau_max):
                    ax_tau.axhline(v, color='r', ls=':', lw=1.0)
            ax_th.plot(t, np.degrees(log['theta_meas']), lw=1.0, label='measured' + sfx)
            tau = np.asarray(log['tau_meas']).reshape(-1, 2)
            ax_tau.plot(t, tau[:, 0], lw=0.9, label='tau_1' + sfx)
            ax_tau.plot(t, tau[:, 1], lw=0.9, label='tau_2' + sfx)
            ax_k.plot(t, M.k_theta_series(log), lw=0.9, label='K_theta' + sfx)
        ax_th.set_title(f'{e} (grey: stiffness modulation)')
        ax_th.set_ylabel('theta (deg)')
        ax_tau.set_ylabel('tension (N)')
        ax_k.set_ylabel('K_theta (N m/rad)')
        ax_k.set_xlabel('time (s)')
        for ax in (ax_th, ax_tau, ax_k):
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize='x-small')
    fig.savefig(path, dpi=110)
    return path


def figure_solve_times(runs: list[Run], exps: list[str], path: Path) -> Path:
    """MPC step times (ms) per experiment against the control-period deadline."""
    fig, axes = _new_figure(1, len(exps), height=2.6)
    for j, e in enumerate(exps):
        ax = axes[0, j]
        deadline = None
        for label, log in _with_logs(runs, e):
            s = np.asarray(log.data.get('solve_ms', []), dtype=float)
            if s.size and np.any(np.isfinite(s)):
                ax.plot(log['t'], s, '.', ms=1.5, label=label)
            deadline = 1000.0 * log.sample_time
        if deadline is not None:
            ax.axhline(deadline, color='r', ls='--', lw=1.0, label=f'deadline {deadline:g} ms')
        ax.set_title(e)
        ax.set_xlabel('time (s)')
        ax.set_ylabel('MPC step (ms)')
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize='x-small')
    fig.savefig(path, dpi=110)
    return path


def write_figures(runs: list[Run], out_dir: str | Path) -> list[Path]:
    """Write the PNG figures for the runs that have logs; return their paths."""
    out = Path(out_dir)
    have = [e for e in _experiments(runs) if _with_logs(runs, e)]
    written: list[Path] = []
    track = [e for e in have if _kind(runs, e) == 'tracking']
    stiff = [e for e in have if _kind(runs, e) == 'stiffness']
    if track:
        written.append(figure_tracking(runs, track, out / FIG_TRACKING))
    if stiff:
        written.append(figure_stiffness(runs, stiff, out / FIG_STIFFNESS))
    if have:
        written.append(figure_solve_times(runs, have, out / FIG_SOLVE))
    return written


def write_report(metrics: Any, logs: Any = None, out_dir: str | Path = '.') -> list[Path]:
    """Write report.md and the figures to ``out_dir``; return the paths written.

    See :func:`as_runs` for the accepted forms of ``metrics`` and ``logs``; figures are drawn
    only for runs whose RunLogs are given. metrics.json is written by the caller
    (:func:`tensegrity_mpc.analysis.metrics.write_json`).
    """
    runs = as_runs(metrics, logs)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    figures = write_figures(runs, out)
    md = out / 'report.md'
    md.write_text(markdown(runs, [str(f) for f in figures]), encoding='utf-8')
    return [md, *figures]
