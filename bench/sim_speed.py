# SPDX-License-Identifier: Apache-2.0
"""Lockstep real-time factor of the ``paper`` experiments, of the plant alone, and where it goes.

* ``lockstep``: ``tensegrity_mpc.experiments.lockstep.run_lockstep`` per experiment (what
  ``tensegrity-experiment paper --lockstep`` runs, without the report): simulated time over
  wall time. Target: >= 20x for the whole group (7 ms / 20 = 0.35 ms per loop step).
* ``plant``: ``Plant.step`` + ``Plant.measure`` alone (realistic profile, 1 kHz RK4, seven
  substeps per sample) with a constant small command, as many samples as the group has.
* ``breakdown``: one experiment again with every stage of the loop timed (estimator,
  reference preview, MPC step, tension loop, plant measure, plant step; the rest is the
  RunLog bookkeeping of ``ClosedLoop.run``). The timers add a little; the shares are what
  to optimise.
"""

from __future__ import annotations

from collections.abc import Callable
import sys
import time
from typing import Any

from tensegrity_mpc.ros._threads import limit_blas_threads

limit_blas_threads()

import numpy as np  # noqa: E402

from bench import common  # noqa: E402

NAME = 'sim_speed'
PAPER = ('track_30s', 'track_5s', 'track_1s', 'stiffness_70deg')
TARGET_RTF = 20.0


def lockstep(names: tuple[str, ...]) -> dict[str, Any]:
    """Run each experiment in lockstep; return wall, simulated time and RTF."""
    from tensegrity_mpc.experiments.lockstep import run_lockstep
    out: dict[str, Any] = {}
    sim_total = wall_total = 0.0
    cpu_total = 0.0
    for name in names:
        t0, c0 = time.perf_counter(), time.process_time()
        log = run_lockstep(name)
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        cpu_total += cpu
        sim = len(log) * log.sample_time
        out[name] = {'simulated_s': round(sim, 3), 'wall_s': round(wall, 3),
                     'real_time_factor': round(sim / wall, 2), 'steps': len(log),
                     'cpu_s': round(cpu, 3), 'cpu_real_time_factor': round(sim / cpu, 2),
                     'ms_per_step': round(1e3 * wall / max(1, len(log)), 4),
                     'deadline_misses': int(log.deadline_misses)}
        sim_total += sim
        wall_total += wall
    out['total'] = {'simulated_s': round(sim_total, 3), 'wall_s': round(wall_total, 3),
                    'real_time_factor': round(sim_total / wall_total, 2),
                    'cpu_s': round(cpu_total, 3),
                    'cpu_real_time_factor': round(sim_total / cpu_total, 2),
                    'target': TARGET_RTF, 'met': sim_total / wall_total >= TARGET_RTF}
    return out


def plant_alone(n_samples: int) -> dict[str, Any]:
    """Step the realistic plant n_samples times; return per-sample cost and RTF."""
    from tensegrity_mpc import config as cfgmod
    from tensegrity_sim.plant import Plant, PlantConfig
    params = cfgmod.load_params('plant_sim')
    p, _, ts = cfgmod.mechanism_from_params(cfgmod.load_params('mpc_controller'))
    plant = Plant(p, PlantConfig.from_params(params, profile='realistic'), seed=0)
    cmd = np.array([0.01, -0.01])
    per = np.empty(n_samples)
    t_start = time.perf_counter()
    for i in range(n_samples):
        t0 = time.perf_counter()
        plant.step(cmd)
        plant.measure()
        per[i] = time.perf_counter() - t0
    wall = time.perf_counter() - t_start
    return {'samples': n_samples, 'substeps': plant.cfg.substeps,
            'wall_s': round(wall, 3), 'real_time_factor': round(n_samples * ts / wall, 1),
            'step_plus_measure_ms': common.stats(per)}


class _Timed:
    """Wrap a bound method, accumulating its per-call durations."""

    def __init__(self, fn: Callable) -> None:
        self.fn = fn
        self.t: list[float] = []

    def __call__(self, *a, **kw):
        t0 = time.perf_counter()
        try:
            return self.fn(*a, **kw)
        finally:
            self.t.append(time.perf_counter() - t0)


def breakdown(name: str) -> dict[str, Any]:
    """Run one experiment with each loop stage timed; return per-stage stats and shares."""
    from tensegrity_mpc.experiments.definitions import get_experiment
    from tensegrity_mpc.experiments.lockstep import _exp_kwargs, build_stack, ClosedLoop
    stack = build_stack(seed=0)
    stages = {
        'estimator': (stack.estimator, 'update'),
        'reference_preview': (stack.builder, 'build'),
        'mpc_step': (stack.mpc, 'step'),
        'tension_loop': (stack.tension, 'step'),
        'plant_measure': (stack.plant, 'measure'),
        'plant_step': (stack.plant, 'step'),
    }
    timers = {}
    for key, (obj, meth) in stages.items():
        timers[key] = _Timed(getattr(obj, meth))
        setattr(obj, meth, timers[key])
    exp = get_experiment(name, stack.p, stack.limits, **_exp_kwargs(stack))
    t0 = time.perf_counter()
    log = ClosedLoop(stack).run(exp)
    wall = time.perf_counter() - t0
    n = len(log)
    out: dict[str, Any] = {'experiment': name, 'steps': n, 'wall_s': round(wall, 3),
                           'ms_per_step': round(1e3 * wall / n, 4), 'stages': {}}
    accounted = 0.0
    for key, tm in timers.items():
        tot = float(np.sum(tm.t))
        accounted += tot
        out['stages'][key] = {'ms': common.stats(tm.t), 'share': round(tot / wall, 3),
                              'ms_per_loop_step': round(1e3 * tot / n, 4)}
    rest = wall - accounted
    out['stages']['loop_bookkeeping'] = {'ms': None, 'share': round(rest / wall, 3),
                                         'ms_per_loop_step': round(1e3 * rest / n, 4)}
    return out


def main(argv: list[str] | None = None) -> int:
    ap = common.parser(NAME, __doc__.splitlines()[0])
    ap.add_argument('--experiments', nargs='+', default=None,
                    help='experiments for the lockstep RTF (default: the paper group, quick '
                         'track_1s)')
    args = ap.parse_args(argv)
    names = tuple(args.experiments or (('track_1s',) if args.quick else PAPER))
    load = common.LoadMonitor()
    print(f'  lockstep {", ".join(names)} ...', file=sys.stderr, flush=True)
    ls = lockstep(names)
    ls_load = load.snapshot()
    load.start()
    steps = 300 if args.quick else int(sum(v['steps'] for k, v in ls.items() if k != 'total'))
    print(f'  plant alone, {steps} samples ...', file=sys.stderr, flush=True)
    pl = plant_alone(steps)
    pl_load = load.snapshot()
    load.start()
    bd_name = 'track_1s' if args.quick else 'track_5s'
    print(f'  breakdown of {bd_name} ...', file=sys.stderr, flush=True)
    bd = breakdown(bd_name)
    bd_load = load.snapshot()
    ls['load'], pl['load'], bd['load'] = ls_load, pl_load, bd_load
    # Lockstep loop cost over the plant-only cost: how much the controller side costs.
    ls['ms_per_step_over_plant'] = common.ratio(
        1e3 * ls['total']['wall_s'] / max(1, steps) if not args.quick else None,
        pl['step_plus_measure_ms']['mean'])
    results = {'lockstep': ls, 'plant': pl, 'breakdown': bd}
    worst = max((ls_load, pl_load, bd_load), key=lambda d: d.get('others_cpu_share') or 0.0)
    path = common.write_result(NAME, results, args.out_dir, args, worst)

    rows = [[k, v['simulated_s'], v['wall_s'], v['real_time_factor'],
             v.get('cpu_real_time_factor'), v.get('ms_per_step', '')]
            for k, v in ls.items() if isinstance(v, dict) and 'real_time_factor' in v]
    rows.append(['plant alone', round(pl['samples'] * 0.007, 2), pl['wall_s'],
                 pl['real_time_factor'], '', pl['step_plus_measure_ms']['mean']])
    common.print_table(f'Lockstep real-time factor (target >= {TARGET_RTF:g}x; "cpu": simulated '
                       'time over the CPU time of this process)',
                       ['run', 'simulated s', 'wall s', 'x real time', 'x (cpu)', 'ms/step'],
                       rows)
    print('  lockstep: ' + common.load_line(ls_load))
    print('  plant:    ' + common.load_line(pl_load))
    common.print_table(
        f'Where a lockstep step goes ({bd["experiment"]}, {bd["ms_per_step"]:.3f} ms/step)',
        ['stage', 'ms/step', 'share', 'p50 ms', 'p99 ms', 'max ms'],
        [[k, v['ms_per_loop_step'], v['share'],
          (v['ms'] or {}).get('p50'), (v['ms'] or {}).get('p99'), (v['ms'] or {}).get('max')]
         for k, v in bd['stages'].items()])
    print('  breakdown: ' + common.load_line(bd_load))
    print(f'  wrote {path}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
