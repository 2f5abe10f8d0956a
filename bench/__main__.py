# SPDX-License-Identifier: Apache-2.0
"""``python -m bench`` (``make bench``): run every benchmark, each in a fresh process.

Order: mpc_step (records the state sequence the next one reuses), qp_solvers, sim_speed,
emulated_rig, loop_latency. Each writes ``bench/results/<name>.json`` and prints its table;
at the end a summary of the headline figures against the targets of issue 7. Exit code 1 if
a benchmark failed (the others still run). ``--quick`` runs the tiny configurations of the
smoke test.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
import subprocess
import sys
import time
from typing import Any

from tensegrity_mpc.ros._threads import limit_blas_threads

limit_blas_threads()

from bench import common  # noqa: E402

BENCHMARKS = ('mpc_step', 'qp_solvers', 'sim_speed', 'emulated_rig', 'loop_latency')
# Per-benchmark wall-time limits (s), full run; make bench must stay under 10 minutes.
TIMEOUTS = {'mpc_step': 200, 'qp_solvers': 120, 'sim_speed': 150, 'emulated_rig': 90,
            'loop_latency': 560}


def _get(d: Any, *keys: str) -> Any:
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def summary_rows(out_dir: Path) -> list[list[Any]]:
    """Return [figure, measured, target, met, contaminated] rows from the JSON results."""
    rows = []

    def load(name: str) -> dict[str, Any] | None:
        try:
            return json.loads((out_dir / f'{name}.json').read_text(encoding='utf-8'))
        except (OSError, ValueError):
            return None

    m = load('mpc_step')
    if m:
        r = _get(m, 'results', 'torque', 'hp40')
        cont = _get(m, 'results', 'load', 'contaminated')
        if r:
            rows.append(['MPC step total p99 (torque, Hp=Hu=40), ms', r['total_ms']['p99'],
                         '<= 1', r['total_ms']['p99'] <= 1.0, cont])
            rows.append(['  same, thread CPU time p99, ms', r['cpu']['total_ms']['p99'], '', '',
                         cont])
            rows.append(['MPC step total p50, ms', r['total_ms']['p50'], '', '', cont])
            rows.append(['QP solve p99, ms', r['qp_ms']['p99'], '<= 0.3',
                         r['qp_ms']['p99'] <= 0.3, cont])
        b = _get(m, 'results', 'blas_threads', 'ratio_default_over_one', 'total_p50')
        rows.append(['BLAS default threads / 1 thread, step p50', b, '~1 (pinned)', '', cont])
    q = load('qp_solvers')
    if q:
        for s, v in _get(q, 'results', 'solvers').items():
            rows.append([f'QP {s} p50 / p99, ms', f'{v["time_ms"]["p50"]} / '
                         f'{v["time_ms"]["p99"]}', '', '', _get(q, 'results', 'load',
                                                                'contaminated')])
    s = load('sim_speed')
    if s:
        t = _get(s, 'results', 'lockstep', 'total')
        rows.append(['Lockstep paper, x real time', t['real_time_factor'], '>= 20', t['met'],
                     _get(s, 'results', 'lockstep', 'load', 'contaminated')])
        rows.append(['Plant alone, x real time', _get(s, 'results', 'plant', 'real_time_factor'),
                     '', '', _get(s, 'results', 'plant', 'load', 'contaminated')])
    e = load('emulated_rig')
    if e:
        r = _get(e, 'results', 'shipped')
        if r:
            rows.append(['Emulated CAN rig: SYNC -> answers p99, ms / after 2 ms',
                         f'{r["answer_ms"]["p99"]} / {100 * r["after_2ms_share"]:.1f} %',
                         'report', '', _get(e, 'results', 'load', 'contaminated')])
    lat = load('loop_latency')
    if lat:
        for label, c in _get(lat, 'results', 'configs').items():
            if 'error' in c:
                rows.append([f'Graph {label}', 'error', '', False, ''])
                continue
            rows.append([f'Graph {label}: latency p99, ms / misses',
                         f'{c["latency_ms"]["p99"]} / {c["deadline_misses"]}',
                         # with real-time priority the hog must not matter (issue 18)
                         '<= 3 / 0' if not c['cpu_hog'] or c.get('rt_priority') else 'report',
                         c['target_met'] if not c['cpu_hog'] or c.get('rt_priority') else '',
                         c['load']['contaminated']])
    return rows


def _md_table(header: list[str], rows: list[list[Any]]) -> str:
    lines = ['| ' + ' | '.join(header) + ' |', '|' + '---|' * len(header)]
    lines += ['| ' + ' | '.join(common.fmt(c) for c in r) + ' |' for r in rows]
    return '\n'.join(lines)


def markdown(out_dir: Path) -> str:
    """Return the tables of doc/performance.md rendered from the JSON results."""
    parts = []

    def load(name: str) -> dict[str, Any] | None:
        try:
            return json.loads((out_dir / f'{name}.json').read_text(encoding='utf-8'))
        except (OSError, ValueError):
            return None

    def ld(load_: dict[str, Any]) -> str:
        share = load_.get('others_cpu_share')
        return (f'load average {load_["load_average_start"][0]} -> '
                f'{load_["load_average_end"][0]}, other processes '
                f'{"-" if share is None else f"{100 * share:.0f} %"} of the CPUs'
                + (' (**contaminated**)' if load_.get('contaminated') else ''))

    m = load('mpc_step')
    if m:
        mach = m['machine']
        parts.append(f'Machine: {mach["cpu_model"]}, {mach["cores"]} cores, Python '
                     f'{mach["python"]}, numpy {mach["numpy"]}, '
                     + ', '.join(f'{b["internal_api"]} {b.get("version")} '
                                 f'({b["num_threads"]} thread)' for b in mach['blas'])
                     + f'; commit {mach["git_commit"]}, {mach["date"]}.')
        rows = []
        for form in ('torque', 'velocity'):
            r = m['results'].get(form, {})
            if r.get('absent'):
                rows.append([form, 'absent', r.get('reason', '')] + [''] * 7)
                continue
            for hp, e in r.items():
                rows.append([form, hp[2:], e['steps'], e['linearise_ms']['p50'],
                             e['condense_ms']['p50'], e['qp_ms']['p50'], e['total_ms']['p50'],
                             e['total_ms']['p99'], e['cpu']['total_ms']['p99'],
                             e['cpu']['qp_ms']['p99'],
                             'yes' if e['truncated'] else ''])
        parts.append('### MPC step (ms), `bench.mpc_step`\n\n' + _md_table(
            ['formulation', 'Hp=Hu', 'steps', 'linearise p50', 'condense p50', 'QP p50',
             'total p50', 'total p99', 'total p99 (CPU)', 'QP p99 (CPU)', 'truncated'], rows)
            + f'\n\n{ld(m["results"]["load"])}.')
        b = m['results']['blas_threads']
        parts.append(_md_table(
            ['BLAS threads (torque, Hp=40)', 'total p50', 'total p99'],
            [['1 (limit_blas_threads)', b['threads_one']['total_ms']['p50'],
              b['threads_one']['total_ms']['p99']],
             [f'default {b["default_num_threads"]}', b['threads_default']['total_ms']['p50'],
              b['threads_default']['total_ms']['p99']],
             ['ratio default / 1', b['ratio_default_over_one']['total_p50'],
              b['ratio_default_over_one']['total_p99']]]))
    q = load('qp_solvers')
    if q:
        r = q['results']
        rows = [[n, v['time_ms']['p50'], v['time_ms']['p99'], v['cpu_ms']['p99'],
                 v['p50_ratio_vs_proxsuite_warm'], v['iterations']['p50'],
                 v['iterations']['max'], v['failed'],
                 f'{v["max_deviation_vs_quadprog"]:.1e}'] for n, v in r['solvers'].items()]
        parts.append(f'### QP solvers, `bench.qp_solvers` ({r["qps"]} QPs, '
                     f'{r["n_variables"]} variables, {r["n_constraints"]} rows, active '
                     f'constraints in {100 * r["active_constraint_share"]:.0f} %)\n\n'
                     + _md_table(['solver', 'p50 ms', 'p99 ms', 'p99 CPU ms',
                                  'p50 / proxsuite warm', 'iter p50', 'iter max', 'failed',
                                  'max dev. vs quadprog'], rows)
                     + f'\n\n{ld(r["load"])}.')
    s = load('sim_speed')
    if s:
        ls = s['results']['lockstep']
        rows = [[k, v['simulated_s'], v['wall_s'], v['real_time_factor'],
                 v.get('cpu_real_time_factor')] for k, v in ls.items()
                if isinstance(v, dict) and 'real_time_factor' in v]
        pl = s['results']['plant']
        rows.append(['plant alone', round(pl['samples'] * 0.007, 1), pl['wall_s'],
                     pl['real_time_factor'], ''])
        parts.append('### Lockstep speed, `bench.sim_speed`\n\n' + _md_table(
            ['run', 'simulated s', 'wall s', 'x real time', 'x real time (CPU)'], rows)
            + f'\n\n{ld(ls["load"])}.')
        bd = s['results']['breakdown']
        parts.append(_md_table(
            [f'stage ({bd["experiment"]})', 'ms per loop step', 'share', 'p50 ms', 'p99 ms'],
            [[k, v['ms_per_loop_step'], v['share'], (v['ms'] or {}).get('p50'),
              (v['ms'] or {}).get('p99')] for k, v in bd['stages'].items()]))
    lat = load('loop_latency')
    if lat:
        rows = []
        for label, c in lat['results']['configs'].items():
            if 'error' in c:
                rows.append([label, 'error: ' + c['error'][:80]] + [''] * 8)
                continue
            rows.append([label, c['latency_ms']['p50'], c['latency_ms']['p99'],
                         c['latency_ms']['max'], c['jitter_ms']['p99'],
                         c['deadline_misses'], c.get('late_setpoints'), c['samples'],
                         c['mpc_step_ms']['p99'], c['load'].get('others_cpu_share')])
        parts.append(f'### ROS graph, `bench.loop_latency` '
                     f'({lat["args"].get("duration") or 60:g} s per configuration)\n\n'
                     + _md_table(['config', 'latency p50', 'latency p99', 'latency max',
                                  'jitter p99', 'misses', 'late set-points', 'samples',
                                  'MPC step p99', 'others CPU share'], rows)
                     + f'\n\n{ld(lat["results"]["load"])}.')
    return '\n\n'.join(parts) + '\n'


def main(argv: list[str] | None = None) -> int:
    ap = common.parser('', 'Run all benchmarks (make bench).')
    ap.prog = 'python -m bench'
    ap.add_argument('--only', nargs='+', choices=BENCHMARKS, default=list(BENCHMARKS))
    ap.add_argument('--duration', type=float, default=None,
                    help='loop_latency seconds per configuration (default 60, quick 5)')
    ap.add_argument('--markdown', action='store_true',
                    help='only print the doc/performance.md tables from existing results')
    args = ap.parse_args(argv)
    if args.markdown:
        print(markdown(args.out_dir))
        return 0
    env = dict(os.environ)
    env.update(OPENBLAS_NUM_THREADS='1', OMP_NUM_THREADS='1', MKL_NUM_THREADS='1',
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', MPLBACKEND='Agg')
    failed = []
    t0 = time.monotonic()
    for name in args.only:
        cmd = [sys.executable, '-m', f'bench.{name}', '--out-dir', str(args.out_dir)]
        if args.quick:
            cmd.append('--quick')
        if name == 'loop_latency':
            # SingleThreadedExecutor vs EventsExecutor at normal priority, and EventsExecutor
            # at SCHED_FIFO 50 (the nodes' default since issue 18, what a rig runs;
            # unprivileged, the row says rt_applied false).
            cmd += ['--rt', '0', '50']
            if args.duration is not None:
                cmd += ['--duration', str(args.duration)]
        print(f'== {name} ({" ".join(cmd[1:])})', flush=True)
        t = time.monotonic()
        try:
            rc = subprocess.run(cmd, env=env, cwd=common.REPO,
                                timeout=TIMEOUTS[name] * (1 if not args.quick else 0.5)
                                ).returncode
        except subprocess.TimeoutExpired:
            rc = 'timeout'
        print(f'== {name}: {"ok" if rc == 0 else f"FAILED ({rc})"} in '
              f'{time.monotonic() - t:.0f} s', flush=True)
        if rc != 0:
            failed.append(name)
    common.print_table(
        f'Summary ({time.monotonic() - t0:.0f} s; machine load: {common.load_average()})',
        ['figure', 'measured', 'target', 'met', 'contaminated'], summary_rows(args.out_dir))
    if failed:
        print(f'failed: {", ".join(failed)}', file=sys.stderr)
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
