# SPDX-License-Identifier: Apache-2.0
"""Shared helpers of the benchmarks: machine info, load, percentile stats, JSON output.

Every benchmark writes ``bench/results/<name>.json`` =
``{"benchmark": name, "schema": SCHEMA_VERSION, "machine": {...}, "args": {...},
"results": {...}}``; times are in milliseconds. See bench/results/README.md.
"""

from __future__ import annotations

import argparse
from collections.abc import Iterable, Sequence
import datetime as dt
import json
import math
import os
from pathlib import Path
import platform
import subprocess
import sys
import time
from typing import Any

import numpy as np

SCHEMA_VERSION = 1
REPO = Path(__file__).resolve().parent.parent
RESULTS_DIR = REPO / 'bench' / 'results'
# Load (1-minute average) above which a result on this machine is marked contaminated: the
# benchmark itself keeps about one core busy, anything beyond half another core is someone else.
CONTAMINATION_LOAD_EXTRA = 0.5
MIN_SHARE_INTERVAL = 2.0   # s


def parser(name: str, description: str) -> argparse.ArgumentParser:
    """Return an argument parser with the flags every benchmark has."""
    ap = argparse.ArgumentParser(prog=f'python -m bench.{name}', description=description)
    ap.add_argument('--quick', action='store_true',
                    help='tiny configuration (seconds; for the smoke test)')
    ap.add_argument('--out-dir', type=Path, default=RESULTS_DIR,
                    help=f'where <name>.json goes (default {RESULTS_DIR.relative_to(REPO)})')
    return ap


# --- machine and load ----------------------------------------------------------------------

def _cpu_model() -> str:
    try:
        with open('/proc/cpuinfo', encoding='utf-8') as fh:
            for line in fh:
                if line.startswith('model name'):
                    return line.split(':', 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or 'unknown'


def _git_commit() -> str:
    try:
        out = subprocess.run(['git', '-C', str(REPO), 'rev-parse', '--short', 'HEAD'],
                             capture_output=True, text=True, timeout=5)
        dirty = subprocess.run(['git', '-C', str(REPO), 'status', '--porcelain', '-uno'],
                               capture_output=True, text=True, timeout=5)
        return out.stdout.strip() + ('+dirty' if dirty.stdout.strip() else '')
    except (OSError, subprocess.SubprocessError):
        return 'unknown'


def blas_info() -> list[dict[str, Any]]:
    """Return threadpoolctl's view of the BLAS/OpenMP libraries (current thread counts)."""
    from threadpoolctl import threadpool_info
    keep = ('user_api', 'internal_api', 'num_threads', 'version', 'threading_layer',
            'architecture', 'prefix')
    return [{k: d.get(k) for k in keep} for d in threadpool_info()]


def load_average() -> list[float]:
    """Return the 1, 5 and 15 minute load averages."""
    try:
        return [round(v, 2) for v in os.getloadavg()]
    except OSError:
        return [math.nan] * 3


def _proc_stat_busy() -> tuple[float, float]:
    """Return (busy, total) CPU seconds of the whole machine since boot from /proc/stat."""
    try:
        with open('/proc/stat', encoding='utf-8') as fh:
            fields = [float(v) for v in fh.readline().split()[1:]]
    except (OSError, ValueError):
        return math.nan, math.nan
    hz = os.sysconf('SC_CLK_TCK')
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0.0)
    total = sum(fields[:8])
    return (total - idle) / hz, total / hz


def _own_cpu() -> float:
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def proc_cpu_seconds(pid: int) -> float:
    """Return user + system CPU seconds of a running process (and its waited children)."""
    try:
        with open(f'/proc/{pid}/stat', encoding='utf-8') as fh:
            fields = fh.read().rsplit(')', 1)[1].split()
    except (OSError, IndexError):
        return math.nan
    hz = os.sysconf('SC_CLK_TCK')
    # fields[0] is the state (field 3): utime, stime, cutime, cstime are fields 14..17.
    return sum(float(v) for v in fields[11:15]) / hz


class LoadMonitor:
    """Measure how much of the machine other processes used while a benchmark ran.

    ``others_cpu_share`` is the busy CPU time of the whole machine minus this process (and its
    waited-for children, and the running processes ``pids`` the benchmark started), over
    ``cores x wall time``: 0 = the machine was ours, 0.5 = on two cores somebody else kept one
    core busy.
    """

    def __init__(self, pids: Sequence[int] = ()) -> None:
        self.pids = list(pids)
        self.start()

    def _pids_cpu(self) -> float:
        vals = [proc_cpu_seconds(p) for p in self.pids]
        return float(sum(v for v in vals if math.isfinite(v)))

    def start(self) -> None:
        """(Re)start the interval."""
        self._t0 = time.monotonic()
        self._busy0, _ = _proc_stat_busy()
        self._own0 = _own_cpu()
        self._pids0 = self._pids_cpu()
        self._load0 = load_average()

    def snapshot(self) -> dict[str, Any]:
        """Return the load figures of the interval so far."""
        wall = time.monotonic() - self._t0
        busy, _ = _proc_stat_busy()
        own = _own_cpu() - self._own0
        # Processes of the benchmark itself that are not (yet) waited-for children.
        own += self._pids_cpu() - self._pids0
        cores = os.cpu_count() or 1
        share = math.nan
        # /proc/stat counts in clock ticks (10 ms): below a few seconds the share is noise,
        # and the load-average rule decides.
        if wall >= MIN_SHARE_INTERVAL and math.isfinite(busy):
            share = max(0.0, (busy - self._busy0 - own) / (cores * wall))
        load1 = load_average()
        return {
            'load_average_start': self._load0,
            'load_average_end': load1,
            'others_cpu_share': round(share, 3) if math.isfinite(share) else None,
            'wall_s': round(wall, 3),
            'contaminated': is_contaminated(self._load0, load1, share),
        }


def is_contaminated(load_start: Sequence[float], load_end: Sequence[float],
                    share: float = math.nan) -> bool:
    """Whether other processes ran enough to distort timings (see CONTAMINATION_LOAD_EXTRA)."""
    if math.isfinite(share):
        return share > 0.15
    return max(load_start[0], load_end[0]) > 1.0 + CONTAMINATION_LOAD_EXTRA


def machine_info() -> dict[str, Any]:
    """Return the machine block of the JSON output."""
    import numpy
    return {
        'cpu_model': _cpu_model(),
        'cores': os.cpu_count(),
        'python': platform.python_version(),
        'numpy': numpy.__version__,
        'blas': blas_info(),
        'load_average': load_average(),
        'date': dt.datetime.now(dt.UTC).isoformat(timespec='seconds'),
        'hostname': platform.node(),
        'platform': platform.platform(),
        'git_commit': _git_commit(),
        'env': {k: os.environ.get(k) for k in ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS',
                                               'MKL_NUM_THREADS', 'ROS_DOMAIN_ID',
                                               'ROS_AUTOMATIC_DISCOVERY_RANGE',
                                               'RMW_IMPLEMENTATION')},
    }


# --- statistics ------------------------------------------------------------------------------

def stats(values_s: Iterable[float], scale: float = 1e3) -> dict[str, float | int | None]:
    """Return p50, p99, max, mean and n of ``values_s`` (seconds) in ms (``scale``).

    Non-finite values are dropped (and counted in ``n_nan``).
    """
    v = np.asarray(list(values_s), dtype=float) * scale
    finite = v[np.isfinite(v)]
    out: dict[str, float | int | None] = {'n': int(finite.size),
                                          'n_nan': int(v.size - finite.size)}
    if finite.size == 0:
        out.update(p50=None, p99=None, max=None, mean=None)
        return out
    p50, p99 = np.percentile(finite, [50, 99])
    out.update(p50=_r(p50), p99=_r(p99), max=_r(finite.max()), mean=_r(finite.mean()))
    return out


def _r(v: float, digits: int = 4) -> float:
    return float(f'{float(v):.{digits}g}')


def ratio(a: float | None, b: float | None) -> float | None:
    """Return a / b rounded, None if either is missing or b is zero."""
    if a is None or b is None or b == 0 or not (math.isfinite(a) and math.isfinite(b)):
        return None
    return _r(a / b)


# --- output ----------------------------------------------------------------------------------

def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        f = float(obj)
        return f if math.isfinite(f) else None
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, (np.bool_,)):
        return bool(obj)
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_result(name: str, results: dict[str, Any], out_dir: Path = RESULTS_DIR,
                 args: argparse.Namespace | None = None,
                 load: dict[str, Any] | None = None) -> Path:
    """Write ``<out_dir>/<name>.json``; return its path."""
    machine = machine_info()
    if load is not None:
        machine['load'] = load
    doc = {
        'benchmark': name,
        'schema': SCHEMA_VERSION,
        'machine': machine,
        'args': {k: v for k, v in vars(args).items()} if args is not None else {},
        'results': results,
    }
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / f'{name}.json'
    tmp = path.with_suffix('.json.tmp')
    tmp.write_text(json.dumps(_jsonable(doc), indent=2, allow_nan=False) + '\n',
                   encoding='utf-8')
    tmp.replace(path)
    return path


def fmt(v: Any, digits: int = 3) -> str:
    """Format a number for a table ('-' for None)."""
    if v is None:
        return '-'
    if isinstance(v, bool):
        return 'yes' if v else 'no'
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            return '-'
        return f'{v:.{digits}f}'
    return str(v)


def print_table(title: str, header: Sequence[str], rows: Sequence[Sequence[Any]],
                file=None) -> None:
    """Print a plain-text table with right-aligned columns (first column left-aligned)."""
    file = file or sys.stdout
    cells = [[str(h) for h in header]] + [[fmt(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    print(f'\n{title}', file=file)
    for j, r in enumerate(cells):
        line = '  '.join(c.ljust(widths[i]) if i == 0 else c.rjust(widths[i])
                         for i, c in enumerate(r))
        print('  ' + line, file=file)
        if j == 0:
            print('  ' + '  '.join('-' * w for w in widths), file=file)
    file.flush()


def load_line(load: dict[str, Any]) -> str:
    """One line describing the load during a benchmark."""
    share = load.get('others_cpu_share')
    share_s = '-' if share is None else f'{100 * share:.0f} %'
    tag = '  CONTAMINATED (other load)' if load.get('contaminated') else ''
    return (f'load average {load["load_average_start"][0]:.2f} -> '
            f'{load["load_average_end"][0]:.2f}, other processes used {share_s} of the CPUs '
            f'over {load["wall_s"]:.0f} s{tag}')
