# SPDX-License-Identifier: Apache-2.0
"""Issue 18's acceptance: graph runs on a busy machine, with and without real-time scheduling.

``python -m bench.load_runs --runs 20`` runs every experiment (default track_5s and
track_1s) on the ROS graph, ``--runs`` times under each condition:

* ``idle``: no extra load, default scheduling (SCHED_FIFO for the control-path nodes);
* ``hog``: one busy loop (``python3 -c "while True: pass"``, nice 0) per CPU for the whole
  run, real-time scheduling off (``--rt-priority 0``);
* ``hog-rt``: the same load, real-time scheduling on.

It prints one row per run (RMSE, largest motor command, degraded or not, why) and then the
acceptance of issue 18 against the idle runs' medians: with RT every run within 1.2x of the
idle RMSE and of the idle command peak; without RT no command above 2x the idle peak, and
every run that lost accuracy (RMSE above 1.2x idle) flagged as degraded; no idle run flagged.
``--lock /tmp/bench.lock`` holds that lock (fcntl) for chunks of at most ``--chunk`` s, so
that timed work of others does not overlap; the machine's load average is recorded with
every run. Results go to ``OUT/load_runs.json`` (rewritten after every run: an interrupted
series keeps what it measured; ``--resume`` continues it).
"""

from __future__ import annotations

import argparse
import contextlib
import fcntl
import json
import os
from pathlib import Path
import subprocess
import sys
import time
from typing import Any

CONDITIONS = {'idle': (0, None), 'hog': (None, 'off'), 'hog-rt': (None, '50')}
ACCURACY_FACTOR = 1.2     # a run "lost accuracy" above this x the idle RMSE
RT_FACTOR = 1.2           # with RT: RMSE and command peak within this x idle
NO_RT_PEAK_FACTOR = 2.0   # without RT: command peak within this x idle


def _hogs(n: int) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, '-c', 'while True: pass'],
                             preexec_fn=lambda: os.sched_setscheduler(0, os.SCHED_OTHER,
                                                                      os.sched_param(0)))
            for _ in range(n)]


def run_one(exp: str, cond: str, out: Path, domain: int, hogs: int) -> dict[str, Any]:
    """Run one experiment on the graph under a condition; return its row."""
    n_hogs, rt = CONDITIONS[cond]
    n_hogs = hogs if n_hogs is None else n_hogs
    rt = rt or 'default'
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    cmd = [str(Path(sys.executable).with_name('tensegrity-experiment')), exp, '--out',
           str(out), '--quiet']
    if rt != 'default':
        cmd += ['--rt-priority', '0' if rt == 'off' else rt]
    load0 = os.getloadavg()[0]
    procs = _hogs(n_hogs)
    t0 = time.monotonic()
    try:
        res = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=180)
    finally:
        for p in procs:
            p.kill()
            p.wait()
    row: dict[str, Any] = {'experiment': exp, 'condition': cond, 'out': str(out),
                           'exit_code': res.returncode, 'wall_s': time.monotonic() - t0,
                           'load1_before': load0, 'load1_after': os.getloadavg()[0]}
    try:
        m = json.loads((out / 'metrics.json').read_text())['experiments'][exp]
    except (OSError, ValueError, KeyError):
        row['error'] = (res.stderr or res.stdout)[-800:]
        return row
    loop = m.get('loop') or {}
    row.update(rmse_deg=m.get('rmse_deg'), cmd_max=m.get('motor_cmd_max_abs'),
               degraded=bool(m.get('degraded')), reasons=m.get('degraded_reasons') or [],
               verdict=m.get('loop_verdict'), notes=m.get('loop_notes') or [],
               rtf=loop.get('real_time_factor'), watchdog_trips=loop.get('watchdog_trips'),
               late_command_fraction=loop.get('late_command_fraction'),
               latency_p99_ms=loop.get('command_latency_p99_ms'),
               scheduling=loop.get('scheduling'))
    return row


def _median(v: list[float]) -> float | None:
    v = sorted(x for x in v if x is not None)
    if not v:
        return None
    n = len(v)
    return v[n // 2] if n % 2 else 0.5 * (v[n // 2 - 1] + v[n // 2])


def acceptance(rows: list[dict[str, Any]], idle: dict[str, dict[str, float]] | None = None
               ) -> tuple[list[str], bool]:
    """Return the acceptance lines and whether every check passed.

    ``idle``: experiment -> {'rmse_deg', 'cmd_max'} references; default: the medians of the
    idle rows.
    """
    lines, ok = [], True
    exps = sorted({r['experiment'] for r in rows})
    for exp in exps:
        mine = [r for r in rows if r['experiment'] == exp and 'rmse_deg' in r]
        ref = (idle or {}).get(exp) or {
            'rmse_deg': _median([r['rmse_deg'] for r in mine if r['condition'] == 'idle']),
            'cmd_max': _median([r['cmd_max'] for r in mine if r['condition'] == 'idle'])}
        if ref['rmse_deg'] is None:
            lines.append(f'{exp}: no idle reference')
            ok = False
            continue
        lines.append(f'{exp}: idle reference RMSE {ref["rmse_deg"]:.3f} deg, command peak '
                     f'{ref["cmd_max"]:.2f} rad/s')
        for cond in CONDITIONS:
            rs = [r for r in mine if r['condition'] == cond]
            if not rs:
                continue
            bad = []
            for r in rs:
                lost = r['rmse_deg'] > ACCURACY_FACTOR * ref['rmse_deg']
                if cond == 'idle' and r['degraded']:
                    bad.append(f'{r["out"]}: idle run flagged')
                if cond == 'hog-rt' and (lost or r['cmd_max'] > RT_FACTOR * ref['cmd_max']):
                    bad.append(f'{r["out"]}: RMSE {r["rmse_deg"]:.3f}, peak {r["cmd_max"]:.2f}')
                if cond == 'hog':
                    if r['cmd_max'] > NO_RT_PEAK_FACTOR * ref['cmd_max']:
                        bad.append(f'{r["out"]}: peak {r["cmd_max"]:.2f} rad/s')
                    if lost and not r['degraded']:
                        bad.append(f'{r["out"]}: RMSE {r["rmse_deg"]:.3f} not flagged')
            n_lost = sum(r['rmse_deg'] > ACCURACY_FACTOR * ref['rmse_deg'] for r in rs)
            n_flag = sum(bool(r['degraded']) for r in rs)
            worst = max(r['rmse_deg'] for r in rs) / ref['rmse_deg']
            peak = max(r['cmd_max'] for r in rs) / ref['cmd_max']
            lines.append(f'  {cond:<7} {len(rs):3d} runs: RMSE up to {worst:.2f}x idle, command '
                         f'peak up to {peak:.2f}x, {n_lost} lost accuracy, {n_flag} flagged: '
                         + ('PASS' if not bad else 'FAIL ' + '; '.join(bad[:5])))
            ok &= not bad
    return lines, ok


@contextlib.contextmanager
def _locked(path: str | None):
    if not path:
        yield
        return
    with open(path, 'a') as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _table(rows: list[dict[str, Any]]) -> str:
    out = [f'{"experiment":<10} {"condition":<8} {"RMSE deg":>8} {"cmd max":>8} {"RTF":>6} '
           f'{"late %":>6} {"p99 ms":>7} {"load":>5}  flag']
    for r in rows:
        if 'rmse_deg' not in r:
            out.append(f'{r["experiment"]:<10} {r["condition"]:<8} FAILED '
                       f'({r.get("error", "")[:60]})')
            continue

        def f(v, fmt):
            return '-' if v is None else format(v, fmt)
        late = None if r['late_command_fraction'] is None else 100 * r['late_command_fraction']
        out.append(f'{r["experiment"]:<10} {r["condition"]:<8} {r["rmse_deg"]:8.3f} '
                   f'{r["cmd_max"]:8.2f} {f(r["rtf"], "6.3f")} {f(late, "6.1f")} '
                   f'{f(r["latency_p99_ms"], "7.1f")} {r["load1_before"]:5.1f}  '
                   + ('DEGRADED: ' + '; '.join(r['reasons'])[:100] if r['degraded'] else 'ok'))
    return '\n'.join(out)


def main(argv: list[str] | None = None) -> int:
    """Run the series; print the table and the acceptance; exit 1 if a check failed."""
    ap = argparse.ArgumentParser(prog='python -m bench.load_runs', description=__doc__.split(
        '\n\n')[0])
    ap.add_argument('--runs', type=int, default=20, help='runs per experiment and condition')
    ap.add_argument('--experiments', nargs='+', default=['track_5s', 'track_1s'])
    ap.add_argument('--conditions', nargs='+', default=list(CONDITIONS), choices=CONDITIONS)
    ap.add_argument('--hogs', type=int, default=os.cpu_count() or 2,
                    help='busy loops under load (default: one per CPU)')
    ap.add_argument('--out', type=Path, default=Path('runs/load'))
    ap.add_argument('--domain-id', type=int, default=int(os.environ.get('ROS_DOMAIN_ID', 150)))
    ap.add_argument('--lock', default=None, help='hold this lock file while running (flock)')
    ap.add_argument('--chunk', type=float, default=240.0,
                    help='release the lock at least this often (s)')
    ap.add_argument('--resume', action='store_true', help='continue OUT/load_runs.json')
    ap.add_argument('--idle-from', type=Path, default=None,
                    help='take the idle references from this load_runs.json')
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / 'load_runs.json'
    rows: list[dict[str, Any]] = []
    if args.resume and path.exists():
        rows = json.loads(path.read_text())['rows']
    todo = [(i, cond, exp) for i in range(args.runs) for cond in args.conditions
            for exp in args.experiments]
    done = {(r['run'], r['condition'], r['experiment']) for r in rows}
    todo = [t for t in todo if t not in done]
    while todo:
        with _locked(args.lock):
            t_chunk = time.monotonic()
            while todo and time.monotonic() - t_chunk < args.chunk - 30.0:
                i, cond, exp = todo.pop(0)
                row = run_one(exp, cond, args.out / cond / f'{exp}_{i}', args.domain_id,
                              args.hogs)
                row['run'] = i
                rows.append(row)
                print(_table([row]).splitlines()[1], flush=True)
                path.write_text(json.dumps({'rows': rows}, indent=1))
        time.sleep(1.0)
    idle = None
    if args.idle_from:
        ir = json.loads(args.idle_from.read_text())['rows']
        idle = {e: {'rmse_deg': _median([r['rmse_deg'] for r in ir if r['experiment'] == e
                                         and r['condition'] == 'idle' and 'rmse_deg' in r]),
                    'cmd_max': _median([r['cmd_max'] for r in ir if r['experiment'] == e
                                        and r['condition'] == 'idle' and 'cmd_max' in r])}
                for e in args.experiments}
    print(_table(rows))
    lines, ok = acceptance(rows, idle)
    print('\n'.join(lines))
    return 0 if ok else 1


if __name__ == '__main__':
    sys.exit(main())
