# SPDX-License-Identifier: Apache-2.0
"""``python -m bench`` (``make bench``): run every benchmark, each in a fresh process.

Order: mpc_step (records the state sequence the next one reuses), qp_solvers, sim_speed,
loop_latency. Each writes ``bench/results/<name>.json`` and prints its table; at the end a
summary of the headline figures against the targets of issue 7. Exit code 1 if a benchmark
failed (the others still run). ``--quick`` runs the tiny configurations of the smoke test.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
import subprocess
import sys
import time
from typing import Any

from tensegrity_mpc._threads import limit_blas_threads

limit_blas_threads()

from bench import common  # noqa: E402

BENCHMARKS = ('mpc_step', 'qp_solvers', 'sim_speed', 'loop_latency')
# Per-benchmark wall-time limits (s), full run; make bench must stay under 10 minutes.
TIMEOUTS = {'mpc_step': 200, 'qp_solvers': 120, 'sim_speed': 150, 'loop_latency': 420}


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
    lat = load('loop_latency')
    if lat:
        for label, c in _get(lat, 'results', 'configs').items():
            if 'error' in c:
                rows.append([f'Graph {label}', 'error', '', False, ''])
                continue
            rows.append([f'Graph {label}: latency p99, ms / misses',
                         f'{c["latency_ms"]["p99"]} / {c["deadline_misses"]}',
                         '<= 3 / 0' if not c['cpu_hog'] else 'report', c['target_met']
                         if not c['cpu_hog'] else '', c['load']['contaminated']])
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = common.parser('', 'Run all benchmarks (make bench).')
    ap.prog = 'python -m bench'
    ap.add_argument('--only', nargs='+', choices=BENCHMARKS, default=list(BENCHMARKS))
    ap.add_argument('--duration', type=float, default=None,
                    help='loop_latency seconds per configuration (default 60, quick 5)')
    args = ap.parse_args(argv)
    env = dict(os.environ)
    env.update(OPENBLAS_NUM_THREADS='1', OMP_NUM_THREADS='1', MKL_NUM_THREADS='1',
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', MPLBACKEND='Agg')
    failed = []
    t0 = time.monotonic()
    for name in args.only:
        cmd = [sys.executable, '-m', f'bench.{name}', '--out-dir', str(args.out_dir)]
        if args.quick:
            cmd.append('--quick')
        if name == 'loop_latency' and args.duration is not None:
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
