# SPDX-License-Identifier: Apache-2.0
"""``tensegrity-experiment sweep``: many plants at once, one table.

Runs lockstep experiments over seeds and a grid of plant variations
(:mod:`tensegrity_sim.variation`), for one or both formulations, on a process pool that
uses every core (or on a Dask cluster given ``--scheduler``), and writes

* ``sweep.csv``: one row per (experiment, formulation, seed, variation) with the metrics;
* ``report.md``: distributions per experiment and formulation, where the paper's hardware
  numbers hold, and the worst cases with the command that reproduces each;
* ``rmse.png``, ``static.png``, ``tensions.png``: the distributions.

Each run builds its own stack from (seed, variation) and is deterministic, so a row does not
depend on which worker ran it or in which order; the rows are sorted before writing.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable, Iterable, Sequence
import csv
import itertools
import math
import os
from pathlib import Path
import sys
import time
from typing import Any, NamedTuple

from tensegrity_mpc.ros._threads import limit_blas_threads

FORMULATIONS = ('torque', 'velocity')
# Deterministic columns (equal between runs and backends); wall_s is the only timing column.
COLUMNS = ('experiment', 'formulation', 'seed', 'variation', 'rmse_deg', 'static_err_deg',
           'max_abs_err_deg', 'final_err_deg', 'tension_min_n', 'tension_max_n',
           'tension_true_min_n', 'tension_true_max_n', 'tension_cmd_min_n',
           'tension_cmd_max_n', 'k_theta_start', 'k_theta_end')
TIMING_COLUMNS = ('wall_s',)
# The paper's acceptance band for measured tensions in a sweep (issue 15): the 4-10 N limits
# plus what load cells 0.1 N + 1 % off can read beyond them.
TENSION_BAND = (3.5, 10.5)
STATIC_LIMIT_DEG = 0.225


class Task(NamedTuple):
    """One lockstep run."""

    experiment: str
    formulation: str
    seed: int
    variation: tuple[tuple[str, float], ...]   # sorted (name, value) pairs
    plant_profile: str = 'realistic'
    params_files: tuple[str, ...] | None = None

    def command(self) -> str:
        """Return the ``tensegrity-experiment`` command that reproduces this run."""
        from tensegrity_sim.variation import cli_args
        parts = ['.venv/bin/tensegrity-experiment', self.experiment, '--lockstep',
                 '--seed', str(self.seed), '--formulation', self.formulation]
        if self.plant_profile != 'realistic':
            parts += ['--plant-profile', self.plant_profile]
        parts += cli_args(dict(self.variation))
        for f in self.params_files or ():
            parts += ['--params-file', f]
        return ' '.join(parts)


def parse_seeds(text: str) -> list[int]:
    """``0-19``, ``3``, ``0,4,6-8`` -> sorted unique seeds. ValueError if malformed."""
    out: set[int] = set()
    for part in str(text).split(','):
        part = part.strip()
        if not part:
            continue
        lo, sep, hi = part.partition('-')
        try:
            a = int(lo)
            b = int(hi) if sep else a
        except ValueError:
            raise ValueError(f'seeds are N, A-B or a comma list of those, got {text!r}') from None
        if a < 0 or b < a:
            raise ValueError(f'seed range {part!r} must be 0 <= A <= B')
        out.update(range(a, b + 1))
    if not out:
        raise ValueError(f'no seeds in {text!r}')
    return sorted(out)


def grid(axes: Sequence[tuple[str, list[str]]], mode: str, drive: Any = None,
         delay_samples: int = 0) -> list[dict[str, float]]:
    """Return the variations of a grid of ``--vary`` axes (value texts).

    ``oat``: each value of each axis alone, plus nominal; ``full``: every combination.
    """
    from tensegrity_sim import variation as V
    if not axes:
        return [{}]
    names = [a for a, _ in axes]
    if len(set(names)) != len(names):
        raise ValueError(f'an axis is given twice: {names}')
    if mode == 'full':
        out = [V.resolve(dict(zip(names, combo, strict=True)), drive, delay_samples)
               for combo in itertools.product(*(v for _, v in axes))]
    elif mode == 'oat':
        out = [{}] + [V.resolve({n: t}, drive, delay_samples) for n, vals in axes for t in vals]
    else:
        raise ValueError(f'grid mode must be oat or full, got {mode!r}')
    seen, unique = set(), []
    for v in out:
        key = tuple(sorted(v.items()))
        if key not in seen:
            seen.add(key)
            unique.append(v)
    return unique


def tasks(experiments: Iterable[str], formulations: Iterable[str], seeds: Iterable[int],
          variations: Iterable[dict[str, float]], plant_profile: str = 'realistic',
          params_files: Sequence[str] | None = None) -> list[Task]:
    """Every combination, longest experiments first (so the pool ends evenly)."""
    files = tuple(params_files) if params_files else None
    out = [Task(e, f, s, tuple(sorted(v.items())), plant_profile, files)
           for e in experiments for f in formulations for s in seeds for v in variations]
    return sorted(out, key=lambda t: -_duration(t.experiment))


def _duration(name: str) -> float:
    return {'track_30s': 33.0, 'track_5s': 8.0, 'track_1s': 4.0, 'stiffness_70deg': 42.0,
            'stiffness_probe': 82.5}.get(name, 10.0)


def run_task(task: Task) -> dict[str, Any]:
    """Run one task in this process and return its row (deterministic but for wall_s)."""
    from tensegrity_mpc.analysis import metrics
    from tensegrity_mpc.experiments.lockstep import run_lockstep
    limit_blas_threads()
    t0 = time.perf_counter()
    log = run_lockstep(task.experiment, seed=task.seed, plant_profile=task.plant_profile,
                       formulation=task.formulation,
                       params_files=list(task.params_files) if task.params_files else None,
                       variation=dict(task.variation))
    m = metrics.compute(log)
    d = log.data
    final = math.degrees(float(d['theta_meas'][-1] - d['theta_ref'][-1]))
    from tensegrity_sim.variation import label
    row = {'experiment': task.experiment, 'formulation': task.formulation, 'seed': task.seed,
           'variation': label(dict(task.variation)), 'final_err_deg': final}
    for c in COLUMNS:
        if c not in row:
            row[c] = m.get(c)
    row['wall_s'] = time.perf_counter() - t0
    row['_task'] = task
    return row


def _sort_key(row: dict[str, Any]) -> tuple:
    return (row['experiment'], row['formulation'], row['variation'], row['seed'])


def run(task_list: Sequence[Task], jobs: int | None = None, scheduler: str | None = None,
        progress: Callable[[int, int, dict[str, Any]], None] | None = None
        ) -> list[dict[str, Any]]:
    """Run every task (pool of ``jobs`` processes, or the Dask scheduler); sorted rows."""
    rows: list[dict[str, Any]] = []
    n = len(task_list)
    if scheduler:
        try:
            from distributed import as_completed, Client
        except ImportError:
            raise RuntimeError('--scheduler needs dask.distributed: pip install '
                               '"dask[distributed]"') from None
        with Client(scheduler) as client:
            futures = client.map(run_task, list(task_list), pure=False)
            for fut in as_completed(futures):
                rows.append(fut.result())
                if progress:
                    progress(len(rows), n, rows[-1])
    elif (jobs or 1) <= 1:
        for t in task_list:
            rows.append(run_task(t))
            if progress:
                progress(len(rows), n, rows[-1])
    else:
        import concurrent.futures as cf
        import multiprocessing as mp
        # fork: workers start in milliseconds with the imports already done.
        ctx = mp.get_context('fork') if 'fork' in mp.get_all_start_methods() else None
        with cf.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx,
                                    initializer=limit_blas_threads) as pool:
            futs = [pool.submit(run_task, t) for t in task_list]
            for fut in cf.as_completed(futs):
                rows.append(fut.result())
                if progress:
                    progress(len(rows), n, rows[-1])
    return sorted(rows, key=_sort_key)


def comparable(rows: Iterable[dict[str, Any]]) -> list[tuple]:
    """Return the deterministic content of rows (timing dropped), for equality checks."""
    return [tuple(r[c] for c in COLUMNS) for r in sorted(rows, key=_sort_key)]


# --- outputs ---------------------------------------------------------------------------------

def write_csv(rows: Sequence[dict[str, Any]], path: Path) -> Path:
    """One row per run, the deterministic columns then the timing."""
    with open(path, 'w', newline='') as fh:
        w = csv.writer(fh)
        w.writerow(COLUMNS + TIMING_COLUMNS)
        for r in rows:
            w.writerow([_cell(r[c]) for c in COLUMNS + TIMING_COLUMNS])
    return path


def _cell(v: Any) -> Any:
    if v is None:
        return ''
    if isinstance(v, float):
        return repr(v)
    return v


def _groups(rows: Sequence[dict[str, Any]]) -> dict[tuple[str, str], list[dict[str, Any]]]:
    out: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for r in rows:
        out.setdefault((r['experiment'], r['formulation']), []).append(r)
    return out


def _vals(rows: Sequence[dict[str, Any]], col: str) -> list[float]:
    return [float(r[col]) for r in rows if r.get(col) is not None]


def holds(row: dict[str, Any]) -> dict[str, bool]:
    """Which of the paper's hardware numbers a tracking row holds (RMSE, static, band)."""
    from tensegrity_mpc.analysis.report import PAPER_RMSE_DEG
    paper = PAPER_RMSE_DEG.get(row['experiment'], (None, None))[1]
    rmse = row.get('rmse_deg')
    out = {}
    if paper is not None and rmse is not None:
        out['rmse'] = rmse <= paper
    if row.get('static_err_deg') is not None:
        out['static'] = row['static_err_deg'] <= STATIC_LIMIT_DEG
    lo, hi = row.get('tension_min_n'), row.get('tension_max_n')
    if lo is not None and hi is not None:
        out['band'] = TENSION_BAND[0] <= lo and hi <= TENSION_BAND[1]
    return out


def report_md(rows: Sequence[dict[str, Any]], meta: dict[str, Any]) -> str:
    """Return the report: distributions, where the paper's numbers hold, worst cases."""
    from tensegrity_mpc.analysis.report import PAPER_RMSE_DEG
    lines = ['# Sweep (simulation, lockstep)', '',
             f'{meta["runs"]} runs: experiments {", ".join(meta["experiments"])}; '
             f'formulations {", ".join(meta["formulations"])}; seeds {meta["seeds"]}; '
             f'{meta["n_variations"]} variation(s) ({meta["grid"]}); plant profile '
             f'{meta["plant_profile"]}. Wall time {meta["wall_s"]:.1f} s on '
             f'{meta["workers"]} worker(s) ({meta["backend"]}); slowest run '
             f'{meta["slowest_s"]:.2f} s, sum of runs {meta["sum_s"]:.1f} s.', '',
             'Angles in degrees, tensions in N (measured = load-cell readings). Paper '
             '(hardware): RMSE 0.47 / 1.28 / 4.36 deg (30 s / 5 s / 1 s), static error <= '
             f'{STATIC_LIMIT_DEG} deg; tension band of this sweep {TENSION_BAND[0]}-'
             f'{TENSION_BAND[1]} N.', '',
             '## Distributions', '',
             '| experiment | formulation | runs | RMSE median | RMSE max | static max | '
             'tension min | tension max | paper RMSE held | static held | band held |',
             '|---|---|---|---|---|---|---|---|---|---|---|']
    worst: list[tuple[str, dict[str, Any]]] = []
    for (exp, form), rs in sorted(_groups(rows).items()):
        rm, st = _vals(rs, 'rmse_deg'), _vals(rs, 'static_err_deg')
        lo, hi = _vals(rs, 'tension_min_n'), _vals(rs, 'tension_max_n')
        h = [holds(r) for r in rs]

        def count(key: str, h: list[dict[str, bool]] = h) -> str:
            n = sum(1 for x in h if key in x)
            return '-' if not n else f'{sum(1 for x in h if x.get(key))}/{n}'
        med = sorted(rm)[len(rm) // 2] if rm else None
        lines.append(f'| {exp} | {form} | {len(rs)} | {_f(med)} | {_f(max(rm, default=None))} '
                     f'| {_f(max(st, default=None), 3)} | {_f(min(lo, default=None))} | '
                     f'{_f(max(hi, default=None))} | '
                     f'{count("rmse") if exp in PAPER_RMSE_DEG else "-"} | {count("static")} | '
                     f'{count("band")} |')
        for col, fn, what in (('rmse_deg', max, 'largest RMSE'),
                              ('static_err_deg', max, 'largest static error'),
                              ('tension_max_n', max, 'highest tension'),
                              ('tension_min_n', min, 'lowest tension')):
            cand = [r for r in rs if r.get(col) is not None]
            if cand:
                worst.append((f'{exp} {form}: {what}', fn(cand, key=lambda r, c=col: r[c])))
    if meta.get('variations_table'):
        lines += ['', '## By variation', '', meta['variations_table']]
    lines += ['', '## Worst cases', '',
              '| case | seed | variation | RMSE | static | tensions | reproduce |',
              '|---|---|---|---|---|---|---|']
    for what, r in worst:
        lines.append(f'| {what} | {r["seed"]} | {r["variation"]} | {_f(r["rmse_deg"])} | '
                     f'{_f(r["static_err_deg"], 3)} | {_f(r["tension_min_n"])}..'
                     f'{_f(r["tension_max_n"])} | `{r["_task"].command()}` |')
    return '\n'.join(lines) + '\n'


def variation_table(rows: Sequence[dict[str, Any]]) -> str:
    """Per variation and formulation: worst RMSE per tracking experiment, static, band."""
    from tensegrity_mpc.analysis.report import PAPER_RMSE_DEG
    exps = [e for e in PAPER_RMSE_DEG if any(r['experiment'] == e for r in rows)]
    if not exps:
        return ''
    forms = sorted({r['formulation'] for r in rows})
    head = ('| variation | ' + ' | '.join(f'{f} {e[6:]}' for f in forms for e in exps)
            + ' | ' + ' | '.join(f'{f} holds' for f in forms) + ' |')
    lines = [head, '|' + '---|' * (1 + len(forms) * len(exps) + len(forms))]
    by_var: dict[str, list[dict[str, Any]]] = {}
    for r in rows:
        by_var.setdefault(r['variation'], []).append(r)
    for var in sorted(by_var, key=lambda v: (v != 'nominal', v)):
        rs = by_var[var]
        cells, held = [], []
        for f in forms:
            ok = True
            for e in exps:
                sel = [r for r in rs if r['formulation'] == f and r['experiment'] == e]
                rm = max(_vals(sel, 'rmse_deg'), default=None)
                cells.append(_f(rm))
                for r in sel:
                    ok = ok and all(holds(r).values())
            held.append('yes' if ok else 'no')
        for f in forms:
            for r in rs:
                if r['formulation'] == f and r['experiment'] not in exps:
                    ok = all(holds(r).get(k, True) for k in ('band',))
                    if not ok:
                        held[forms.index(f)] = 'no'
        lines.append(f'| {var} | ' + ' | '.join(cells) + ' | ' + ' | '.join(held) + ' |')
    return '\n'.join(lines)


def _f(v: Any, d: int = 2) -> str:
    return '-' if v is None else f'{float(v):.{d}f}'


def plots(rows: Sequence[dict[str, Any]], out: Path) -> list[Path]:
    """Strip plots of RMSE, static error and tension extremes per experiment x formulation."""
    import matplotlib
    matplotlib.use('Agg')
    from matplotlib.figure import Figure
    groups = sorted(_groups(rows).items())
    labels = [f'{e}\n{f}' for (e, f), _ in groups]
    paths = []
    specs = (('rmse.png', (('rmse_deg', 'C0'),), 'RMSE (deg)'),
             ('static.png', (('static_err_deg', 'C1'),), 'static error (deg)'),
             ('tensions.png', (('tension_min_n', 'C2'), ('tension_max_n', 'C3')),
              'measured tension extremes (N)'))
    for name, cols, ylabel in specs:
        fig = Figure(figsize=(max(6.0, 1.1 * len(groups)), 4.0))
        ax = fig.add_subplot()
        for i, (_, rs) in enumerate(groups):
            for col, colour in cols:
                v = _vals(rs, col)
                # deterministic jitter: spread the points by their order
                xs = [i + 0.3 * ((j % 7) / 6.0 - 0.5) for j in range(len(v))]
                ax.plot(xs, v, 'o', ms=3, color=colour, alpha=0.7)
        if name == 'tensions.png':
            for y in TENSION_BAND:
                ax.axhline(y, color='k', lw=0.8, ls='--')
        if name == 'static.png':
            ax.axhline(STATIC_LIMIT_DEG, color='k', lw=0.8, ls='--')
        ax.set_xticks(range(len(groups)), labels, fontsize=7)
        ax.set_ylabel(ylabel)
        ax.set_title('simulation sweep: one point per run')
        fig.tight_layout()
        p = out / name
        fig.savefig(p, dpi=100)
        paths.append(p)
    return paths


# --- command line ----------------------------------------------------------------------------

def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog='tensegrity-experiment sweep',
        description='Run lockstep experiments over seeds and plant variations in parallel.')
    ap.add_argument('names', nargs='+', metavar='NAME', help='experiment or group name')
    ap.add_argument('--seeds', default='0', help='seeds: N, A-B, comma list (default 0)')
    ap.add_argument('--vary', action='append', default=[], metavar='NAME=V1,V2',
                    help='a grid axis, e.g. k=-5%%,+5%% (repeatable; names: '
                         'tensegrity_sim/variation.py)')
    ap.add_argument('--grid', choices=('oat', 'full'), default='oat',
                    help='oat: each value of each axis alone plus nominal (default); full: '
                         'every combination')
    ap.add_argument('--formulation', choices=('torque', 'velocity', 'both'), default='both')
    ap.add_argument('--plant-profile', choices=('realistic', 'ideal'), default='realistic')
    ap.add_argument('--params-file', action='append', default=None, metavar='YAML')
    ap.add_argument('--jobs', type=int, default=None,
                    help='worker processes (default: every core)')
    ap.add_argument('--scheduler', default=None, metavar='ADDRESS',
                    help='run on a Dask cluster, e.g. tcp://127.0.0.1:8786 (optional '
                         'dependency dask[distributed])')
    ap.add_argument('--out', type=Path, default=None, help='output directory')
    ap.add_argument('--quiet', action='store_true', help='no progress output')
    return ap


def main(argv: list[str] | None = None) -> int:
    """``tensegrity-experiment sweep ...``; return the exit code."""
    limit_blas_threads()
    args = _parser().parse_args(argv)
    from tensegrity_mpc import config as cfgmod
    from tensegrity_mpc.experiments.definitions import expand
    from tensegrity_mpc.model import ConfigError
    from tensegrity_sim import variation as V
    from tensegrity_sim.plant import PlantConfig
    try:
        names = expand(args.names)
        seeds = parse_seeds(args.seeds)
        axes = [V.parse_axis(a) for a in args.vary]
        pcfg = PlantConfig.from_params(cfgmod.load_params('plant_sim', args.params_file),
                                       profile=args.plant_profile)
        variations = grid(axes, args.grid, pcfg.drive, pcfg.delay_samples)
    except (ValueError, ConfigError) as exc:
        print(f'tensegrity-experiment sweep: {exc}', file=sys.stderr)
        return 2
    if args.jobs is not None and args.jobs < 1:
        print('tensegrity-experiment sweep: --jobs must be >= 1', file=sys.stderr)
        return 2
    forms = FORMULATIONS if args.formulation == 'both' else (args.formulation,)
    task_list = tasks(names, forms, seeds, variations, args.plant_profile, args.params_file)
    jobs = args.jobs or os.cpu_count() or 1
    out = args.out or Path('runs') / time.strftime('sweep-%Y%m%d-%H%M%S')
    out.mkdir(parents=True, exist_ok=True)
    backend = f'dask {args.scheduler}' if args.scheduler else f'process pool of {jobs}'
    if not args.quiet:
        print(f'tensegrity-experiment sweep: {len(task_list)} runs ({len(names)} experiments x '
              f'{len(forms)} formulations x {len(seeds)} seeds x {len(variations)} '
              f'variations) on {backend} -> {out}', file=sys.stderr)
    t0 = time.monotonic()
    tty = sys.stderr.isatty()

    def progress(done: int, total: int, row: dict[str, Any]) -> None:
        if args.quiet:
            return
        el = time.monotonic() - t0
        eta = el / done * (total - done)
        msg = (f'  [{done:>4}/{total}] {el:6.1f} s, ~{eta:5.0f} s left   {row["experiment"]} '
               f'{row["formulation"]} seed {row["seed"]} {row["variation"]}: RMSE '
               f'{_f(row["rmse_deg"])}')
        sys.stderr.write(('\r' + msg[:110].ljust(110)) if tty else msg + '\n')
        if tty and done == total:
            sys.stderr.write('\n')
        sys.stderr.flush()
    try:
        rows = run(task_list, jobs=jobs, scheduler=args.scheduler, progress=progress)
    except RuntimeError as exc:
        print(f'tensegrity-experiment sweep: {exc}', file=sys.stderr)
        return 2
    wall = time.monotonic() - t0
    meta = {'runs': len(rows), 'experiments': names, 'formulations': list(forms),
            'seeds': args.seeds, 'n_variations': len(variations), 'grid': args.grid,
            'plant_profile': args.plant_profile, 'wall_s': wall,
            'workers': 'cluster' if args.scheduler else jobs, 'backend': backend,
            'slowest_s': max(r['wall_s'] for r in rows), 'sum_s': sum(r['wall_s'] for r in rows),
            'variations_table': variation_table(rows) if len(variations) > 1 else ''}
    write_csv(rows, out / 'sweep.csv')
    (out / 'report.md').write_text(report_md(rows, meta))
    plots(rows, out)
    bound = meta['slowest_s'] * len(rows) / (jobs if not args.scheduler else 1)
    print(f'wrote {out}/sweep.csv, report.md, rmse.png, static.png, tensions.png '
          f'({len(rows)} runs in {wall:.1f} s; slowest run {meta["slowest_s"]:.2f} s, '
          f'slowest x runs / workers = {bound:.1f} s)')
    print((out / 'report.md').read_text().split('## Worst cases')[0].split('## Distributions')[1])
    return 0
