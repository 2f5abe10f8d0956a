# SPDX-License-Identifier: Apache-2.0
"""Acceptance check of the identification over seeds (issue 16), in lockstep.

``python -m tensegrity_mpc.identification.check --seeds 0-10 --out /tmp/idcheck [--paper]``

For each seed: the ``identify`` experiment in lockstep, ``tensegrity-identify`` on its RunLog
(measured series only), then the estimates against the plant's true values
(:meth:`tensegrity_sim.plant.Plant.truth`, which only this check reads) with the issue's
tolerances, and whether each 95 % interval covers the truth. ``--paper`` also runs the
paper's experiments with the nominal and with the identified parameter file and compares
RMSE, static error and tension extremes, and a third time with a file of the plant's true
values in the identified file's place (what a perfect identification would give: the
reference for "as good as it gets" with the shipped tuning). Prints tables; writes
``check.json``.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
import sys
import time
from typing import Any

# name: (tolerance, relative?) from the acceptance
TOLERANCES = {'k': (0.01, True), 'm': (0.05, True), 'I_m': (0.05, True), 'C_v': (0.20, True),
              'load_cell_offset_1': (0.03, False), 'load_cell_offset_2': (0.03, False),
              'load_cell_gain_1': (0.005, True), 'load_cell_gain_2': (0.005, True)}
COVERAGE = ('k', 'm', 'I_m', 'C_v', 'load_cell_offset_1', 'load_cell_offset_2',
            'load_cell_gain_1', 'load_cell_gain_2')


def _seeds(text: str) -> list[int]:
    out: list[int] = []
    for part in text.split(','):
        a, _, b = part.partition('-')
        out.extend(range(int(a), int(b or a) + 1))
    return out


def shipped_files() -> list[str]:
    """Return the shipped parameter files a lockstep run reads by default."""
    from tensegrity_mpc.config import config_dir
    return [str(p) for p in sorted(config_dir().glob('*.yaml')) if p.name != 'hw.yaml']


def truth(seed: int, profile: str = 'realistic') -> dict[str, float]:
    """Return the plant's true values for a seed (never given to the fit)."""
    from tensegrity_mpc.config import load_params
    from tensegrity_sim.plant import Plant
    return Plant.from_params(load_params('plant_sim'), profile, seed).truth()


def truth_document(true: dict[str, float]) -> str:
    """Return the parameter file a perfect identification would write (YAML text).

    The same values as ``identified.yaml`` (identify.MECHANISM_WRITTEN and the load cells'
    calibration as hw_interface applies it), taken from the plant's truth: the plant reads
    ``tau_m = g tau + o``, so the calibration is ``tau = (1 / g)(reading - o)``.
    """
    from tensegrity_mpc.identification import identify
    mech = {n: true[n] for n in identify.MECHANISM_WRITTEN}
    cells = [(true[f'load_cell_offset_{i}'], 1.0 / true[f'load_cell_gain_{i}']) for i in (1, 2)]
    return identify.param_text(["# The simulated plant's true values (identification check)."],
                               mech, cells)


def judge(est: dict[str, Any], true: dict[str, float]) -> dict[str, Any]:
    """Errors against the truth, within tolerance or not, and interval coverage."""
    out: dict[str, Any] = {}
    for name, (tol, rel) in TOLERANCES.items():
        v, t = est[name]['value'], true[name]
        err = (v - t) / t if rel else v - t
        out[name] = {'value': v, 'true': t, 'error': err, 'ok': abs(err) <= tol,
                     'covered': est[name]['lo'] <= t <= est[name]['hi']}
    return out


def paper_metrics(seed: int, params_files: list[str] | None, formulation: str = 'torque',
                  ) -> dict[str, dict[str, float]]:
    """Run the paper's experiments in lockstep; RMSE, static error, tension extremes."""
    from tensegrity_mpc.analysis import metrics
    from tensegrity_mpc.experiments.definitions import expand
    from tensegrity_mpc.experiments.lockstep import run_lockstep
    out = {}
    for name in expand(['paper']):
        log = run_lockstep(name, seed=seed, formulation=formulation, params_files=params_files)
        m = metrics.compute(log)
        out[name] = {'rmse_deg': m.get('rmse_deg'), 'static_deg': m.get('static_err_deg'),
                     'tau_min': m.get('tension_min_n'), 'tau_max': m.get('tension_max_n'),
                     # what the rig's cables really carried: the limits are for these
                     'tau_true_min': m.get('tension_true_min_n'),
                     'tau_true_max': m.get('tension_true_max_n'),
                     'k_theta_end': m.get('k_theta_end')}
    return out


def check_seed(seed: int, out: Path, formulation: str, paper: bool) -> dict[str, Any]:
    """Identify one seed and judge it; optionally compare the paper's runs."""
    from tensegrity_mpc.experiments.lockstep import run_lockstep
    from tensegrity_mpc.identification import identify
    d = out / f'seed{seed}'
    d.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    log = run_lockstep('identify', seed=seed, formulation=formulation)
    npz = d / 'identify.npz'
    log.save_npz(str(npz))
    t1 = time.monotonic()
    code = identify.run([npz], d, drive_gains=identify.sim_drive_gains(seed), quiet=True)
    t2 = time.monotonic()
    doc = json.loads((d / 'identification.json').read_text())
    row: dict[str, Any] = {'seed': seed, 'exit': code, 'rig_time_s': len(log) * log.sample_time,
                           'experiment_wall_s': t1 - t0, 'fit_wall_s': t2 - t1,
                           'judged': judge(doc['estimates'], truth(seed)),
                           'warnings': doc['warnings'], 'refused': doc['refused']}
    if paper and code == 0:
        row['paper_nominal'] = paper_metrics(seed, None)
        row['paper_identified'] = paper_metrics(seed, shipped_files()
                                                + [str(d / identify.PARAMS_FILE)])
        true_file = d / 'truth.yaml'
        true_file.write_text(truth_document(truth(seed)))
        row['paper_truth'] = paper_metrics(seed, shipped_files() + [str(true_file)])
    return row


def print_tables(rows: list[dict[str, Any]]) -> None:
    """Print the per-seed error table, coverage and (if run) the paper comparison."""
    names = list(TOLERANCES)
    short = {'k': 'k %', 'm': 'm %', 'I_m': 'I_m %', 'C_v': 'C_v %',
             'load_cell_offset_1': 'o1 N', 'load_cell_offset_2': 'o2 N',
             'load_cell_gain_1': 'g1 %', 'load_cell_gain_2': 'g2 %'}
    print("errors against the plant's truth (* = outside the tolerance, ! = 95 % interval "
          'misses the truth)')
    print('seed ' + ' '.join(f'{short[n]:>9}' for n in names) + '  rig s   fit s')
    for r in rows:
        cells = []
        for n in names:
            j = r['judged'][n]
            v = 100 * j['error'] if TOLERANCES[n][1] else j['error']
            mark = ('' if j['ok'] else '*') + ('' if j['covered'] else '!')
            cells.append(f'{v:+7.3f}{mark:<2}')
        print(f'{r["seed"]:>4} ' + ' '.join(f'{c:>9}' for c in cells)
              + f'  {r["rig_time_s"]:5.0f} {r["fit_wall_s"]:7.1f}')
    tol = ' '.join(f'{(100 * t if rel else t):>9.3g}' for t, rel in TOLERANCES.values())
    print(f'tol  {tol}')
    n = len(rows)
    ok = ' '.join(f'{sum(r["judged"][x]["ok"] for r in rows):>6}/{n:<2}' for x in names)
    cov = ' '.join(f'{sum(r["judged"][x]["covered"] for r in rows):>6}/{n:<2}' for x in names)
    print(f'ok   {ok}')
    print(f'cov  {cov}')
    if any('paper_nominal' in r for r in rows):
        print('\npaper --lockstep (torque): nominal -> identified parameter file (the '
              "plant's true values in its place)")
        print('seed experiment        RMSE deg                 static deg               '
              'true tau min .. max N')
        for r in rows:
            if 'paper_nominal' not in r:
                continue
            for name, a in r['paper_nominal'].items():
                b, c = r['paper_identified'][name], r.get('paper_truth', {}).get(name, {})

                def f(x, d=3):
                    return '-' if x is None or (isinstance(x, float) and math.isnan(x)) \
                        else f'{x:.{d}f}'

                def span(m):
                    return f'{f(m.get("tau_true_min"), 2)}..{f(m.get("tau_true_max"), 2)}'
                print(f'{r["seed"]:>4} {name:<16} {f(a["rmse_deg"]):>6} -> '
                      f'{f(b["rmse_deg"]):<6} ({f(c.get("rmse_deg"))})  '
                      f'{f(a["static_deg"]):>6} -> {f(b["static_deg"]):<6} '
                      f'({f(c.get("static_deg"))})  {span(a)} -> {span(b)} ({span(c)})')


def main(argv: list[str] | None = None) -> int:
    """Run the check; exit 0 when every seed meets every tolerance."""
    from tensegrity_mpc.ros._threads import limit_blas_threads
    limit_blas_threads()
    ap = argparse.ArgumentParser(prog='python -m tensegrity_mpc.identification.check',
                                 description=__doc__.split('\n\n')[0])
    ap.add_argument('--seeds', default='0-10', help='e.g. 0-10 or 0,3,10 (default 0-10)')
    ap.add_argument('--out', type=Path, default=Path('/tmp/identify_check'))
    ap.add_argument('--formulation', choices=('torque', 'velocity'), default='velocity',
                    help='controller formulation during the identify experiment')
    ap.add_argument('--paper', action='store_true',
                    help='also compare paper --lockstep with nominal and identified files')
    args = ap.parse_args(argv)
    rows = []
    for seed in _seeds(args.seeds):
        rows.append(check_seed(seed, args.out, args.formulation, args.paper))
        print(f'seed {seed}: done ({rows[-1]["fit_wall_s"]:.0f} s fit)', file=sys.stderr)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / 'check.json').write_text(json.dumps(rows, indent=2, default=float) + '\n')
    print_tables(rows)
    good = all(all(j['ok'] for j in r['judged'].values()) for r in rows)
    return 0 if good else 1


if __name__ == '__main__':
    sys.exit(main())
