# SPDX-License-Identifier: Apache-2.0
"""``tensegrity-experiment``: run the paper's experiments closed loop and report.

``--lockstep`` runs estimator, MPC, tension loop and plant in this process, deterministic for a
seed and much faster than real time. Without it the experiment runs on the ROS 2 graph
(separate processes over DDS, real time), exactly as on the rig but with the simulated plant.
Both write the same outputs: ``metrics.json``, ``report.md``, figures and one ``.npz`` RunLog
per experiment.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
from pathlib import Path
import sys
import time

from tensegrity_mpc.ros._threads import limit_blas_threads


def _parser() -> argparse.ArgumentParser:
    from tensegrity_mpc.experiments.definitions import EXPERIMENTS, GROUPS
    ap = argparse.ArgumentParser(
        prog='tensegrity-experiment',
        description='Run named experiments of the paper on the simulated rig and report.',
        epilog=f'experiments: {", ".join(EXPERIMENTS)}; groups: {", ".join(GROUPS)}. '
               'Many seeds and plant variations at once: tensegrity-experiment sweep -h')
    ap.add_argument('names', nargs='+', metavar='NAME', help='experiment or group name')
    ap.add_argument('--lockstep', action='store_true',
                    help='run the core in this process (deterministic, faster than real time) '
                         'instead of on the ROS 2 graph')
    ap.add_argument('--seed', type=int, default=0, help='plant seed (default 0)')
    ap.add_argument('--plant-profile', choices=('realistic', 'ideal'), default='realistic')
    ap.add_argument('--formulation', choices=('torque', 'velocity', 'both'), default=None,
                    help='MPC formulation (default: as in config/mpc.yaml); both: run each '
                         'into OUT/<formulation>/ and write a side-by-side report in OUT')
    ap.add_argument('--params-file', action='append', default=None, metavar='YAML',
                    help='ROS 2 parameter file(s) replacing the shipped config (repeatable)')
    ap.add_argument('--out', type=Path, default=None,
                    help='output directory (default runs/<timestamp>, runs/latest -> it)')
    ap.add_argument('--hw-emulated', action='store_true',
                    help='graph mode: hw_interface with emulated CANopen drives and sensor '
                         'board (same plant, seed, profile) in place of plant_sim')
    ap.add_argument('--record', action='store_true',
                    help='graph mode: record one rosbag per experiment under OUT/bags/')
    ap.add_argument('--vary', action='append', default=[], metavar='NAME=VALUE',
                    help="lockstep: set one plant error instead of the seed's draw, e.g. "
                         'k=-5%% or offset1=0.1 (repeatable; tensegrity_sim/variation.py); '
                         'grids of them: tensegrity-experiment sweep')
    ap.add_argument('--quiet', action='store_true', help='no progress output')
    ap.add_argument('--fail-on-degraded', action='store_true',
                    help='graph mode: exit 3 if a run was degraded (its loop did not keep its '
                         'period: watchdog trips, controller holds, late commands, ...; '
                         'metrics.json "degraded_reasons")')
    ap.add_argument('--rt-priority', default=None, metavar='N',
                    help='graph mode: SCHED_FIFO priority of the control-path nodes (1-99, '
                         '0 = off; default: TENSEGRITY_RT_PRIORITY, else 50)')
    return ap


def _variation(args: argparse.Namespace) -> dict[str, float] | None:
    """Return the --vary values as a variation (ConfigError / ValueError on bad input)."""
    if not args.vary:
        return None
    from tensegrity_mpc import config as cfgmod
    from tensegrity_sim import variation as V
    from tensegrity_sim.plant import PlantConfig
    texts = {}
    for spec in args.vary:
        name, values = V.parse_axis(spec)
        if len(values) != 1:
            raise ValueError(f'--vary {spec}: one value here (grids: tensegrity-experiment '
                             'sweep)')
        texts[name] = values[0]
    pcfg = PlantConfig.from_params(cfgmod.load_params('plant_sim', args.params_file),
                                   profile=args.plant_profile)
    return V.resolve(texts, pcfg.drive, pcfg.delay_samples)


def _out_dir(arg: Path | None) -> Path:
    if arg is not None:
        arg.mkdir(parents=True, exist_ok=True)
        return arg
    runs = Path('runs')
    stamp = dt.datetime.now().strftime('%Y%m%d-%H%M%S')
    out = runs / stamp
    n = 1
    while out.exists():
        n += 1
        out = runs / f'{stamp}-{n}'
    out.mkdir(parents=True)
    latest = runs / 'latest'
    try:
        if latest.is_symlink() or latest.exists():
            latest.unlink()
        latest.symlink_to(out.name)
    except OSError:
        pass
    return out


class _Progress:
    """One status line on stderr, rewritten in place on a terminal."""

    def __init__(self, quiet: bool) -> None:
        self.quiet = quiet
        self.tty = sys.stderr.isatty()
        self._last = 0.0

    def __call__(self, name: str, t: float, duration: float) -> None:
        if self.quiet:
            return
        now = time.monotonic()
        done = t >= duration - 1e-9
        if not done and now - self._last < (0.2 if self.tty else 5.0):
            return
        self._last = now
        line = f'  {name:<16} {t:6.1f} / {duration:5.1f} s'
        if self.tty:
            sys.stderr.write('\r' + line + ('\n' if done else ''))
        else:
            sys.stderr.write(line + '\n')
        sys.stderr.flush()


def table(metrics: dict) -> str:
    """Return a compact text table of the metrics, with the paper's hardware numbers."""
    from tensegrity_mpc.analysis.report import PAPER_K_THETA, PAPER_RMSE_DEG

    def f(v, d=2):
        return '-' if v is None else f'{v:.{d}f}'
    lines = [f'source: {metrics["source"]} (not hardware), formulation: '
             f'{metrics["formulation"]}',
             f'{"experiment":<16} {"RMSE deg":>9} {"paper MPC":>9} {"static deg":>10} '
             f'{"tau min..max N":>15} {"solve p99 ms":>12}  loop']
    for name, m in metrics['experiments'].items():
        loop = ('' if 'degraded' not in m else '  DEGRADED' if m['degraded'] else
                '  noted' if m.get('loop_verdict') == 'noted' else '  ok')
        tau = f'{f(m.get("tension_min_n"))}..{f(m.get("tension_max_n"))}'
        p99 = f(m.get('solve_ms_p99'), 3)
        if m.get('kind') == 'probe':
            pts = ', '.join(f'{f(r["k_measured"], 3)}/{f(r["k_eq5"], 3)}'
                            for r in m.get('probe') or [])
            lines.append(f'{name:<16} K_theta measured/eq.(5): {pts} N m/rad (max error '
                         f'{f(100 * (m.get("k_probe_max_rel_err") or 0), 1)} %)')
        elif 'k_theta_start' in m:
            lines.append(f'{name:<16} K_theta {f(m["k_theta_start"], 3)} -> '
                         f'{f(m["k_theta_end"], 3)} N m/rad (paper {PAPER_K_THETA[0]} -> '
                         f'{PAPER_K_THETA[1]}), max dev {f(m.get("theta_max_dev_deg"), 3)} deg'
                         f'  {tau:>15} {p99:>12}{loop}')
        else:
            paper = PAPER_RMSE_DEG.get(name, (None, None))[1]
            lines.append(f'{name:<16} {f(m.get("rmse_deg")):>9} {f(paper):>9} '
                         f'{f(m.get("static_err_deg"), 3):>10} {tau:>15} {p99:>12}{loop}')
    for name, m in metrics['experiments'].items():
        why = (m.get('degraded_reasons') or []) + (m.get('loop_notes') or [])
        if m.get('degraded'):
            lines.append(f'DEGRADED {name}: the loop did not run as designed, its figures '
                         f'measure the machine as much as the controller: {"; ".join(why)}')
        elif m.get('loop_verdict') == 'noted':
            lines.append(f'noted {name} (not degraded): {"; ".join(m.get("loop_notes") or [])}')
    return '\n'.join(lines)


def _run_all(args: argparse.Namespace, names: list[str], formulation: str | None, out: Path,
             mode: str, plant: str, progress: _Progress) -> tuple[dict, dict]:
    """Run the experiments with one formulation; write metrics, report and RunLogs to out."""
    from tensegrity_mpc.analysis import metrics as metrics_mod
    from tensegrity_mpc.analysis import report
    logs = {}
    t0 = time.monotonic()
    for name in names:
        from tensegrity_mpc.experiments.definitions import PREFERRED_FORMULATION
        form = formulation if formulation is not None else PREFERRED_FORMULATION.get(name)
        if args.lockstep:
            from tensegrity_mpc.experiments.lockstep import run_lockstep
            log = run_lockstep(name, seed=args.seed, plant_profile=args.plant_profile,
                               formulation=form, params_files=args.params_file,
                               progress=progress, variation=args.variation)
        else:
            from tensegrity_mpc.experiments.graph_runner import run_graph_experiment
            log = run_graph_experiment(name, out_dir=out, seed=args.seed,
                                       plant_profile=args.plant_profile,
                                       formulation=form,
                                       params_files=args.params_file, record=args.record,
                                       progress=progress, plant=plant)
        log.meta['runner'] = mode
        log.save_npz(str(out / f'{name}.npz'))
        logs[name] = log
    wall = time.monotonic() - t0
    metrics = metrics_mod.summarise(logs)
    metrics['degraded'] = sorted(n for n, m in metrics['experiments'].items()
                                 if m.get('degraded'))
    metrics['runner'] = {'mode': mode, 'seed': args.seed, 'plant_profile': args.plant_profile,
                         'variation': args.variation or {},
                         'plant': None if args.lockstep else plant,
                         'wall_time_s': wall,
                         'simulated_time_s': sum(len(lg) * lg.sample_time for lg in logs.values())}
    metrics_mod.write_json(metrics, out / 'metrics.json')
    report.write_report(metrics, logs, out)
    print(table(metrics))
    rtf = metrics['runner']['simulated_time_s'] / max(wall, 1e-9)
    print(f'wrote {out}/metrics.json, report.md and figures '
          f'({metrics["runner"]["simulated_time_s"]:.0f} s simulated in {wall:.1f} s, '
          f'{rtf:.1f}x real time)')
    return metrics, logs


def main(argv: list[str] | None = None) -> int:
    """Run the experiments named on the command line; return the exit code."""
    limit_blas_threads()
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ['sweep']:
        from tensegrity_mpc.experiments import sweep
        return sweep.main(argv[1:])
    args = _parser().parse_args(argv)
    from tensegrity_mpc.analysis import report
    from tensegrity_mpc.experiments.definitions import expand
    from tensegrity_mpc.model import ConfigError
    try:
        names = expand(args.names)
        args.variation = _variation(args)
        if args.variation and not args.lockstep:
            raise ValueError('--vary needs --lockstep')
    except (ValueError, ConfigError) as exc:
        print(f'tensegrity-experiment: {exc}', file=sys.stderr)
        return 2
    out = _out_dir(args.out)
    progress = _Progress(args.quiet)
    mode = 'lockstep' if args.lockstep else 'graph'
    if args.lockstep and (args.hw_emulated or args.record):
        print('tensegrity-experiment: --hw-emulated and --record need graph mode (no '
              '--lockstep)', file=sys.stderr)
        return 2
    if mode == 'graph':
        from tensegrity_mpc.ros import dds_profile
        try:
            dds_profile.profile_env()       # the nodes' transport profile (doc/ros.md)
        except ValueError as exc:
            print(f'tensegrity-experiment: {exc}', file=sys.stderr)
            return 2
    plant = 'hw-emulated' if args.hw_emulated else 'sim'
    if args.rt_priority is not None:
        # the graph's nodes inherit this process's environment (graph_runner.ros_env)
        try:
            rt = int(args.rt_priority)
        except ValueError:
            rt = -1
        if not 0 <= rt <= 99:
            print(f'tensegrity-experiment: --rt-priority must be 0-99, got '
                  f'{args.rt_priority!r}', file=sys.stderr)
            return 2
        os.environ['TENSEGRITY_RT_PRIORITY'] = str(rt) if rt else 'off'
    if not args.quiet:
        print(f'tensegrity-experiment: {", ".join(names)} ({mode}'
              f'{", " + plant if mode == "graph" else ""}, plant {args.plant_profile}, seed '
              f'{args.seed}) -> {out}', file=sys.stderr)
    if args.formulation == 'both':
        runs = []
        for form in ('torque', 'velocity'):
            sub = out / form
            sub.mkdir(parents=True, exist_ok=True)
            metrics, logs = _run_all(args, names, form, sub, mode, plant, progress)
            runs.append((form, metrics, logs))
        report.write_report([(f, m) for f, m, _ in runs], {f: lg for f, _, lg in runs}, out)
        print(f'wrote {out}/report.md (torque and velocity side by side) and '
              f'{out}/<formulation>/metrics.json')
        return _exit_code(args, [m for _, m, _ in runs])
    metrics, logs = _run_all(args, names, args.formulation, out, mode, plant, progress)
    if os.environ.get('TENSEGRITY_PRINT_METRICS'):
        print(json.dumps(metrics, indent=2))
    return _exit_code(args, [metrics])


def _exit_code(args: argparse.Namespace, metrics: list[dict]) -> int:
    """0, or 3 with --fail-on-degraded when a run was degraded."""
    degraded = [n for m in metrics for n in m.get('degraded', [])]
    if degraded and args.fail_on_degraded:
        print(f'tensegrity-experiment: degraded run(s): {", ".join(degraded)} '
              '(--fail-on-degraded)', file=sys.stderr)
        return 3
    return 0


if __name__ == '__main__':
    sys.exit(main())
