# SPDX-License-Identifier: Apache-2.0
"""``tensegrity-analyse BAG [BAG...] --out DIR [--csv]``: metrics, report and figures from bags.

Reads bags with ``rosbags`` only (no ROS needed), rebuilds one RunLog per experiment
(:func:`tensegrity_mpc.analysis.bag_io.bag_to_runlogs`) and writes what the experiment runner
writes:
``metrics.json``, ``report.md`` and the PNG figures.

Several bags: bags of the same configuration (source and formulation, or the same ``--label``)
with different experiments form one run; bags that repeat an experiment, or differ in source
or formulation, become further runs, side by side in one table and overlaid in the figures.
With one run ``metrics.json`` is exactly the runner's document; with several it is
``{"runs": {label: document, ...}}``.
"""

from __future__ import annotations

import argparse
from pathlib import Path
import re
import sys
from typing import Any

from tensegrity_mpc.ros._threads import limit_blas_threads


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog='tensegrity-analyse',
        description='Analyse recorded bags: metrics.json, report.md and figures.')
    ap.add_argument('bags', nargs='+', type=Path, metavar='BAG',
                    help='rosbag2 MCAP bag directory (or .mcap file); unfinished bags work')
    ap.add_argument('--out', type=Path, required=True, metavar='DIR', help='output directory')
    ap.add_argument('--csv', action='store_true',
                    help='also export the aligned time series as CSV, one file per experiment')
    ap.add_argument('--label', action='append', default=None, metavar='LABEL',
                    help='run label per bag, in order (default: source, formulation)')
    return ap


def _slug(text: str) -> str:
    return re.sub(r'[^A-Za-z0-9_.-]+', '_', text).strip('_') or 'run'


def group_runs(loaded: list[tuple[Path, dict[str, Any]]],
               labels: list[str] | None = None) -> list[tuple[str, dict[str, Any]]]:
    """Group the RunLogs of several bags into labelled runs (label -> {experiment: RunLog})."""
    runs: list[tuple[str, dict[str, Any]]] = []
    for i, (path, logs) in enumerate(loaded):
        first = next(iter(logs.values()))
        label = labels[i] if labels else f'{first.source}, {first.formulation}'
        target = next((r for lbl, r in runs if lbl == label and not set(r) & set(logs)), None)
        if target is None:
            if any(lbl == label for lbl, _ in runs):
                label = f'{label} ({path.name})'
            runs.append((label, dict(logs)))
        else:
            target.update(logs)
    return runs


def main(argv: list[str] | None = None) -> int:
    """Analyse the bags named on the command line; return the exit code."""
    limit_blas_threads()
    args = _parser().parse_args(argv)
    from tensegrity_mpc.analysis import bag_io, metrics, report
    if args.label and len(args.label) != len(args.bags):
        print(f'tensegrity-analyse: error: {len(args.label)} --label for {len(args.bags)} '
              f'bags', file=sys.stderr)
        return 2
    loaded = []
    for path in args.bags:
        try:
            logs = bag_io.bag_to_runlogs(path)
        except bag_io.BagError as exc:
            print(f'tensegrity-analyse: error: {exc}', file=sys.stderr)
            return 1
        for name, log in logs.items():
            note = ' (unfinished bag: read up to the last flushed chunk)' \
                if log.meta.get('bag_unfinished') else ''
            print(f'{path}: {name}, {len(log)} samples, {log.source}{note}', file=sys.stderr)
        loaded.append((path, logs))
    runs = group_runs(loaded, args.label)
    try:
        docs = [(label, metrics.summarise(logs)) for label, logs in runs]
    except ValueError as exc:
        print(f'tensegrity-analyse: error: {exc}', file=sys.stderr)
        return 1
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    for (_label, doc), path_logs in zip(docs, runs, strict=True):
        doc['bags'] = sorted({str(lg.meta.get('bag')) for lg in path_logs[1].values()})
    if len(docs) == 1:
        document: dict[str, Any] = docs[0][1]
    else:
        document = {'runs': dict(docs)}
    metrics.write_json(document, out / 'metrics.json')
    written = report.write_report(docs, [logs for _, logs in runs], out)
    if args.csv:
        for label, logs in runs:
            base = out / 'csv' / _slug(label) if len(runs) > 1 else out / 'csv'
            for name, log in logs.items():
                written.append(bag_io.write_csv(log, base / f'{_slug(name)}.csv'))
    print(f'wrote {out / "metrics.json"} and {len(written)} more file(s) to {out}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
