# SPDX-License-Identifier: Apache-2.0
"""Cost of one MPC step: linearise+discretise / condense / QP / total, per formulation and Hp.

The states come from a lockstep run of the ``paper`` experiments (torque formulation, the
shipped config): every step's (x_hat, x_ref, u_prev, mode) is recorded once and cached in
``bench/results/mpc_sequence.npz`` (re-recorded when the code or config it came from changes,
or with ``--record``). Replaying the sequence through a fresh MPC gives the QPs of the real
closed loop, with active constraints, for every formulation and horizon:

* ``torque`` Hp = Hu in {10, 20, 40, 80} (Hp = Hu = 40 is the paper's, and the target);
* ``velocity`` the same, when ``MPCConfig`` accepts ``formulation='velocity'`` (its u_prev is
  its own: the sequence's torques mean nothing to it, so each window starts bumpless);
* a BLAS-threading baseline: torque Hp = 40 with threadpoolctl at one thread (what every
  process sets) and at the default (one per core), interleaved window by window, and their
  ratio. This is the regression ``tensegrity_mpc.ros._threads`` exists for.

The sequence is replayed in windows of contiguous steps spread over every experiment (warm
start works as in the loop; each window starts from the recorded u_prev). Each configuration
has a wall-time budget; a slow configuration reports fewer steps and ``truncated: true``.
"""

from __future__ import annotations

import hashlib
import math
from pathlib import Path
import sys
import time
from typing import Any

from tensegrity_mpc.ros._threads import limit_blas_threads

limit_blas_threads()

import numpy as np  # noqa: E402

from bench import common  # noqa: E402

NAME = 'mpc_step'
HORIZONS = (10, 20, 40, 80)
HMAX = max(HORIZONS)
PAPER = ('track_30s', 'track_5s', 'track_1s', 'stiffness_70deg')
QUICK = ('track_1s',)
# Sources whose change makes a recorded sequence stale.
_SOURCES = ('tensegrity_mpc/control/mpc.py', 'tensegrity_mpc/control/prediction.py',
            'tensegrity_mpc/control/qp.py',
            'tensegrity_mpc/model.py', 'tensegrity_mpc/control/estimator.py',
            'tensegrity_mpc/control/reference.py', 'tensegrity_mpc/experiments/lockstep.py',
            'tensegrity_mpc/control/tension_control.py',
            'tensegrity_mpc/experiments/definitions.py',
            'tensegrity_sim/plant.py')
SEQUENCE_FILE = 'mpc_sequence.npz'


# --- recording -------------------------------------------------------------------------------

def _source_key(experiments: tuple[str, ...]) -> str:
    h = hashlib.sha256()
    files = [common.REPO / s for s in _SOURCES]
    files += sorted((common.REPO / 'config').glob('*.yaml'))
    for f in files:
        try:
            h.update(f.read_bytes())
        except OSError:
            h.update(b'missing ' + str(f).encode())
    h.update(','.join(experiments).encode())
    return h.hexdigest()[:16]


def record_sequence(experiments: tuple[str, ...]) -> dict[str, Any]:
    """Run the experiments in lockstep (torque, seed 0) and record every MPC step's inputs."""
    from tensegrity_mpc.control.reference import StateReferenceBuilder
    from tensegrity_mpc.experiments.definitions import get_experiment
    from tensegrity_mpc.experiments.lockstep import (
        _exp_kwargs,
        build_stack,
        ClosedLoop,
        reference_of,
    )

    xs, xrefs, uprevs, modes, exps, wall = [], [], [], [], [], {}
    extras: list[dict[str, Any]] = []
    mode_names: list[str] = []
    for ei, name in enumerate(experiments):
        stack = build_stack(seed=0, formulation='torque')
        b = stack.builder
        long_builder = StateReferenceBuilder(stack.p, stack.limits, stack.ts, HMAX,
                                             pretension=b.pretension,
                                             margin_fraction=b.margin_fraction,
                                             max_margin=b.max_margin)
        mpc = stack.mpc
        orig_step = mpc.step
        exp = get_experiment(name, stack.p, stack.limits, **_exp_kwargs(stack))
        counter = [0]

        def step(x, x_ref, *extra, _orig=orig_step, _mpc=mpc, _ei=ei, _exp=exp, _k=counter,
                 _long=long_builder, _ts=stack.ts, **kw):
            # Whatever else the loop passes (tau_measured, disturbance, ...) is replayed too.
            extras.append(_extra_args(_orig, extra, kw))
            xs.append(np.array(x, dtype=float))
            # A preview long enough for every horizon the benchmark replays (the loop's own
            # is Hp long), from the reference segment in force at this step.
            t = _k[0] * _ts
            _k[0] += 1
            seg = _exp.segment_at(t)
            xrefs.append(_long.build(reference_of(seg), t - seg.start).x_ref)
            u = _mpc.u_prev
            uprevs.append(np.full(2, np.nan) if u is None else u)
            mode = _mpc.pending or _mpc.mode
            if mode not in mode_names:
                mode_names.append(mode)
            modes.append(mode_names.index(mode))
            exps.append(_ei)
            return _orig(x, x_ref, *extra, **kw)

        mpc.step = step
        t0 = time.perf_counter()
        ClosedLoop(stack).run(exp)
        wall[name] = time.perf_counter() - t0
    seq = {}
    for name in sorted({k for e in extras for k in e}):
        vals = [e.get(name) for e in extras]
        shape = np.shape(next(v for v in vals if v is not None))
        seq[f'arg_{name}'] = np.array([np.full(shape, np.nan) if v is None else v
                                       for v in vals], dtype=float)
    return seq | {'x': np.array(xs), 'x_ref': np.array(xrefs), 'u_prev': np.array(uprevs),
            'mode': np.array(modes), 'experiment': np.array(exps),
            'mode_names': np.array(mode_names), 'experiments': np.array(experiments),
            'record_wall_s': np.array([wall[n] for n in experiments])}


def _extra_args(fn, args: tuple, kwargs: dict) -> dict[str, Any]:
    """Name the arguments of ``fn(x, x_ref, *args, **kwargs)`` beyond x and x_ref."""
    import inspect
    names = [n for n in inspect.signature(fn).parameters][2:]
    out = {n: v for n, v in zip(names, args, strict=False)}
    out.update(kwargs)
    return {k: (None if v is None else np.asarray(v, dtype=float)) for k, v in out.items()}


def load_sequence(experiments: tuple[str, ...], out_dir: Path, force: bool = False,
                  log=print, accept_stale: bool = False) -> dict[str, Any]:
    """Return the recorded sequence, recording it first if missing, stale or forced.

    ``accept_stale`` uses a cached sequence even if the sources changed since (qp_solvers
    right after mpc_step in one ``make bench``, while others edit the code); ``stale`` in
    the returned dict says so.
    """
    key = _source_key(experiments)
    path = Path(out_dir) / (SEQUENCE_FILE if experiments == PAPER
                            else f'mpc_sequence_{"_".join(experiments)}.npz')
    if path.exists() and not force:
        with np.load(path, allow_pickle=False) as z:
            if str(z['key']) == key or accept_stale:
                seq = {k: z[k] for k in z.files}
                seq['cached'] = True
                seq['stale'] = str(z['key']) != key
                return seq
    log(f'recording the MPC inputs of a lockstep run of {", ".join(experiments)} ...')
    seq = record_sequence(experiments)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, key=np.array(key), **seq)
    seq['key'] = np.array(key)
    seq['cached'] = False
    seq['stale'] = False
    return seq


def windows(seq: dict[str, Any], per_experiment: int, length: int) -> list[tuple[int, int]]:
    """Return (start, end) index windows, ``per_experiment`` evenly spread in each experiment."""
    out = []
    exp = seq['experiment']
    for ei in range(len(seq['experiments'])):
        idx = np.flatnonzero(exp == ei)
        if idx.size == 0:
            continue
        lo, hi = int(idx[0]), int(idx[-1]) + 1
        n = hi - lo
        if per_experiment * length >= n:
            out.append((lo, hi))
            continue
        starts = np.linspace(lo, hi - length, per_experiment).round().astype(int)
        out.extend((int(s), int(s) + length) for s in starts)
    return out


# --- replay ----------------------------------------------------------------------------------

def velocity_available() -> tuple[bool, str]:
    """Whether MPCConfig accepts formulation='velocity' (and an MPC can be built with it)."""
    try:
        make_mpc('velocity', 40, 40)
    except Exception as exc:  # noqa: BLE001 - any failure means 'absent'
        return False, f'{type(exc).__name__}: {exc}'
    return True, ''


def make_mpc(formulation: str, hp: int, hu: int, ahead: bool = False):
    """Build an MPC from the shipped config with another formulation/horizons.

    ``ahead``: prepare_ahead on (the replay then calls prepare() after each step, as the node
    does); off, every step does all the work after its sample, the figure of the main table.
    """
    from tensegrity_mpc import config as cfgmod
    from tensegrity_mpc.control.mpc import MPC, MPCConfig
    params = cfgmod.load_params('mpc_controller')
    params.update(formulation=formulation, horizon_p=int(hp), horizon_u=int(hu))
    params['tension_lookahead'] = min(int(params.get('tension_lookahead', 1)), int(hp))
    params['prepare_ahead'] = bool(ahead)
    p, limits, _ = cfgmod.mechanism_from_params(params)
    return MPC(p, limits, MPCConfig.from_params(params))


class Replay:
    """Replay (part of) a recorded sequence through one MPC, collecting step timings."""

    def __init__(self, seq: dict[str, Any], formulation: str, hp: int, hu: int | None = None,
                 ahead: bool = False) -> None:
        self.seq = seq
        self.formulation = formulation
        self.hp, self.hu = int(hp), int(hu if hu is not None else hp)
        self.ahead = ahead
        self.mpc = make_mpc(formulation, self.hp, self.hu, ahead)
        self.prepare: list[float] = []       # wall time of prepare() after each step (s)
        import inspect
        accepted = set(list(inspect.signature(self.mpc.step).parameters)[2:])
        self._extra_keys = [k for k in seq if k.startswith('arg_') and k[4:] in accepted]
        self.mode_names = [str(m) for m in seq['mode_names']]
        self.t: dict[str, list[float]] = {k: [] for k in ('linearise', 'condense', 'qp',
                                                          'total')}
        # The same split in CPU time of this thread (time.thread_time): unlike the wall
        # clock it does not count time the scheduler gave to other processes, so its p99 is
        # what the step costs on an idle machine. Marks: step entry, model() exit, qp.solve
        # entry and exit, step exit.
        self.cpu: dict[str, list[float]] = {k: [] for k in self.t}
        self._marks: dict[str, float] = {}
        self._wrap_cpu_marks()
        self.iterations: list[int] = []
        self.status: list[int] = []
        self.active: list[bool] = []
        self.steps = 0

    def _wrap_cpu_marks(self) -> None:
        form, qp, marks = self.mpc.form, self.mpc._qp, self._marks
        model, solve = form.model, qp.solve
        clock = time.thread_time

        def timed_model(*a, **kw):
            out = model(*a, **kw)
            marks['model_end'] = clock()
            return out

        def timed_solve(*a, **kw):
            marks['qp_start'] = clock()
            out = solve(*a, **kw)
            marks['qp_end'] = clock()
            return out

        form.model = timed_model
        qp.solve = timed_solve

    def _extra(self, k: int) -> dict[str, Any]:
        """Return the recorded extra arguments of step k that this MPC accepts."""
        out = {}
        for key in self._extra_keys:
            v = self.seq[key][k]
            if not np.all(np.isnan(v)):
                out[key[4:]] = v if v.ndim else float(v)
        return out

    def run_window(self, start: int, end: int, deadline: float = math.inf) -> bool:
        """Replay steps start..end-1 (from a reset); False if the deadline stopped it."""
        seq, mpc = self.seq, self.mpc
        u0 = seq['u_prev'][start]
        mpc.reset(u0 if self.formulation == 'torque' and np.all(np.isfinite(u0)) else None)
        for k in range(start, end):
            mode = self.mode_names[int(seq['mode'][k])]
            if mode != (mpc.pending or mpc.mode) and mode in mpc.cfg.presets:
                mpc.request_mode(mode)
            x, x_ref = seq['x'][k], seq['x_ref'][k, :self.hp]
            self._marks.clear()
            c0 = time.thread_time()
            res = mpc.step(x, x_ref, **self._extra(k))
            c3 = time.thread_time()
            for key in self.t:
                self.t[key].append(res.timings.get(key, math.nan))
            m = self._marks
            if len(m) == 3:
                self.cpu['linearise'].append(m['model_end'] - c0)
                self.cpu['condense'].append(m['qp_start'] - m['model_end'])
                self.cpu['qp'].append(m['qp_end'] - m['qp_start'])
            else:
                for key in ('linearise', 'condense', 'qp'):
                    self.cpu[key].append(math.nan)
            self.cpu['total'].append(c3 - c0)
            if self.ahead:
                w0 = time.perf_counter()
                mpc.prepare()
                self.prepare.append(time.perf_counter() - w0)
            self.iterations.append(int(res.iterations))
            self.status.append(int(res.status))
            z = getattr(mpc, '_last_z', None)
            self.active.append(bool(z is not None and np.any(z != 0.0)))
            self.steps += 1
            if time.perf_counter() > deadline:
                return False
        return True

    def summary(self) -> dict[str, Any]:
        """Return {linearise_ms, condense_ms, qp_ms, total_ms: stats} and counts."""
        out: dict[str, Any] = {f'{k}_ms': common.stats(v) for k, v in self.t.items()}
        parts = np.asarray(self.t['linearise']) + np.asarray(self.t['condense']) + np.asarray(
            self.t['qp'])
        # Rest of the step: weights commit, plan, tension set-point (total minus the parts).
        out['other_ms'] = common.stats(np.asarray(self.t['total']) - parts)
        out['cpu'] = {f'{k}_ms': common.stats(v) for k, v in self.cpu.items()}
        it = np.asarray(self.iterations)
        st = np.asarray(self.status)
        out['qp_iterations'] = {'p50': float(np.median(it)) if it.size else None,
                                'p99': float(np.percentile(it, 99)) if it.size else None,
                                'max': int(it.max()) if it.size else None}
        out['steps'] = self.steps
        if self.ahead:
            out['prepare_ms'] = common.stats(self.prepare)
            out['ahead_steps'] = int(self.mpc.ahead_steps)
            out['ahead_misses'] = int(self.mpc.ahead_misses)
        out['fallback_steps'] = int(np.count_nonzero(st != 0))
        out['active_constraint_share'] = (round(float(np.mean(self.active)), 3)
                                          if self.active else None)
        return out


def run_config(seq, wins, formulation: str, hp: int, budget_s: float) -> dict[str, Any]:
    """Replay all windows (until the budget) for one configuration; return its summary."""
    rep = Replay(seq, formulation, hp)
    deadline = time.perf_counter() + budget_s
    done = True
    for a, b in wins:
        if not rep.run_window(a, b, deadline):
            done = False
            break
    out = rep.summary()
    out['horizon_p'] = hp
    out['horizon_u'] = hp
    out['truncated'] = not done
    return out


def blas_baseline(seq, wins, hp: int, budget_s: float) -> dict[str, Any]:
    """Torque Hp step with BLAS at 1 thread vs the default, interleaved by window."""
    from threadpoolctl import threadpool_limits
    cores = __import__('os').cpu_count() or 1
    one = Replay(seq, 'torque', hp)
    dflt = Replay(seq, 'torque', hp)
    deadline = time.perf_counter() + budget_s
    threads_default = None
    for a, b in wins:
        with threadpool_limits(limits=1):
            one.run_window(a, b)
        with threadpool_limits(limits=cores):
            threads_default = [d['num_threads'] for d in common.blas_info()]
            dflt.run_window(a, b)
        if time.perf_counter() > deadline:
            break
    s1, sd = one.summary(), dflt.summary()
    return {
        'horizon_p': hp,
        'threads_one': s1, 'threads_default': sd,
        'default_num_threads': threads_default,
        'ratio_default_over_one': {
            'total_p50': common.ratio(sd['total_ms']['p50'], s1['total_ms']['p50']),
            'total_p99': common.ratio(sd['total_ms']['p99'], s1['total_ms']['p99']),
            'condense_p50': common.ratio(sd['condense_ms']['p50'], s1['condense_ms']['p50']),
            'qp_p50': common.ratio(sd['qp_ms']['p50'], s1['qp_ms']['p50']),
        },
    }


def ahead_baseline(seq, wins, hp: int, budget_s: float) -> dict[str, Any]:
    """Torque Hp step with and without prepare_ahead, interleaved by window.

    What a sample costs (``total``: the step after it) and what is moved before it
    (``prepare``), against the step that does everything after the sample.
    """
    plain = Replay(seq, 'torque', hp)
    ahead = Replay(seq, 'torque', hp, ahead=True)
    deadline = time.perf_counter() + budget_s
    for a, b in wins:
        plain.run_window(a, b)
        ahead.run_window(a, b)
        if time.perf_counter() > deadline:
            break
    sp, sa = plain.summary(), ahead.summary()
    return {
        'horizon_p': hp, 'plain': sp, 'ahead': sa,
        'ratio_ahead_over_plain': {
            'total_p50': common.ratio(sa['total_ms']['p50'], sp['total_ms']['p50']),
            'total_p99': common.ratio(sa['total_ms']['p99'], sp['total_ms']['p99']),
            'cpu_total_p99': common.ratio(sa['cpu']['total_ms']['p99'],
                                          sp['cpu']['total_ms']['p99']),
        },
    }


def main(argv: list[str] | None = None) -> int:
    ap = common.parser(NAME, __doc__.splitlines()[0])
    ap.add_argument('--record', action='store_true',
                    help='re-record the state sequence even if a current one is cached')
    ap.add_argument('--windows', type=int, default=None,
                    help='windows per experiment (default 4, quick 1)')
    ap.add_argument('--window-length', type=int, default=None,
                    help='steps per window (default 200, quick 30)')
    ap.add_argument('--budget', type=float, default=None,
                    help='wall-time budget per configuration, s (default 15, quick 3)')
    ap.add_argument('--horizons', type=int, nargs='+', default=None,
                    help=f'Hp = Hu values (default {" ".join(map(str, HORIZONS))}, quick 10 40)')
    args = ap.parse_args(argv)
    experiments = QUICK if args.quick else PAPER
    n_win = args.windows or (1 if args.quick else 4)
    length = args.window_length or (30 if args.quick else 200)
    budget = args.budget or (3.0 if args.quick else 15.0)
    horizons = tuple(args.horizons or ((10, 40) if args.quick else HORIZONS))
    if any(h > HMAX for h in horizons):
        ap.error(f'horizons must be <= {HMAX}')

    t_rec = time.perf_counter()
    seq = load_sequence(experiments, args.out_dir, args.record,
                        log=lambda m: print(m, file=sys.stderr))
    t_rec = time.perf_counter() - t_rec
    wins = windows(seq, n_win, length)
    n_steps = sum(b - a for a, b in wins)
    load = common.LoadMonitor()
    vel_ok, vel_why = velocity_available()
    results: dict[str, Any] = {
        'sequence': {
            'experiments': [str(e) for e in seq['experiments']],
            'recorded_steps': int(len(seq['x'])),
            'replayed_steps_per_config': n_steps,
            'windows': [list(w) for w in wins],
            'cached': bool(seq['cached']),
            'stale': bool(seq['stale']),
            'key': str(seq['key']),
            'record_or_load_s': round(t_rec, 2),
            'source': 'lockstep, torque formulation, shipped config, realistic plant, seed 0',
        },
    }
    rows = []
    for form in ('torque', 'velocity'):
        if form == 'velocity' and not vel_ok:
            results[form] = {'absent': True, 'reason': vel_why}
            rows.append([form, '-', 'absent: ' + vel_why[:60]] + [''] * 11)
            continue
        results[form] = {}
        for hp in horizons:
            print(f'  {form} Hp=Hu={hp} ...', file=sys.stderr, flush=True)
            r = run_config(seq, wins, form, hp, budget)
            results[form][f'hp{hp}'] = r
            rows.append([form, hp, r['steps'], r['linearise_ms']['p50'],
                         r['condense_ms']['p50'], r['qp_ms']['p50'], r['total_ms']['p50'],
                         r['total_ms']['p99'], r['total_ms']['max'], r['qp_ms']['p99'],
                         r['cpu']['total_ms']['p99'], r['cpu']['qp_ms']['p99'],
                         r['qp_iterations']['p50'], r['qp_iterations']['max'],
                         r['active_constraint_share'],
                         'yes' if r['truncated'] else ''])
    base_hp = 40 if 40 in horizons else horizons[0]
    print(f'  BLAS threads 1 vs default, torque Hp={base_hp} ...', file=sys.stderr, flush=True)
    base_wins = wins[::max(1, len(wins) // 4)] if not args.quick else wins
    results['blas_threads'] = blas_baseline(seq, base_wins, base_hp, budget)
    print(f'  prepare_ahead off vs on, torque Hp={base_hp} ...', file=sys.stderr, flush=True)
    results['prepare_ahead'] = ahead_baseline(seq, wins, base_hp, budget)
    ld = load.snapshot()
    results['load'] = ld
    targets = results.get('torque', {}).get(f'hp{base_hp}')
    if base_hp == 40 and targets:
        results['targets'] = {
            'total_p99_ms': {'target': 1.0, 'measured': targets['total_ms']['p99'],
                             'measured_cpu': targets['cpu']['total_ms']['p99'],
                             'met': (targets['total_ms']['p99'] or math.inf) <= 1.0},
            'qp_p99_ms': {'target': 0.3, 'measured': targets['qp_ms']['p99'],
                          'measured_cpu': targets['cpu']['qp_ms']['p99'],
                          'met': (targets['qp_ms']['p99'] or math.inf) <= 0.3},
        }
    path = common.write_result(NAME, results, args.out_dir, args, ld)

    common.print_table(
        f'MPC step (ms) over {n_steps} replayed steps of {", ".join(experiments)}',
        ['formulation', 'Hp=Hu', 'steps', 'lin p50', 'cond p50', 'qp p50', 'total p50',
         'total p99', 'total max', 'qp p99', 'cpu total p99', 'cpu qp p99', 'iter p50',
         'iter max', 'active', 'truncated'], rows)
    print('  (wall clock from MPCResult.timings; "cpu" = thread CPU time, blind to preemption)')
    b = results['blas_threads']
    common.print_table(
        f'BLAS threads, torque Hp={base_hp} (same windows, interleaved)',
        ['threads', 'steps', 'cond p50', 'qp p50', 'total p50', 'total p99'],
        [['1', b['threads_one']['steps'], b['threads_one']['condense_ms']['p50'],
          b['threads_one']['qp_ms']['p50'], b['threads_one']['total_ms']['p50'],
          b['threads_one']['total_ms']['p99']],
         [f'default {b["default_num_threads"]}', b['threads_default']['steps'],
          b['threads_default']['condense_ms']['p50'], b['threads_default']['qp_ms']['p50'],
          b['threads_default']['total_ms']['p50'], b['threads_default']['total_ms']['p99']],
         ['ratio default/1', '', b['ratio_default_over_one']['condense_p50'],
          b['ratio_default_over_one']['qp_p50'], b['ratio_default_over_one']['total_p50'],
          b['ratio_default_over_one']['total_p99']]])
    r = results['prepare_ahead']
    pa, pl = r['ahead'], r['plain']
    common.print_table(
        f'prepare_ahead, torque Hp={base_hp} (same windows, interleaved): the step after the '
        'sample, and prepare() after the command',
        ['variant', 'steps', 'total p50', 'total p99', 'cpu total p99', 'prepare p50',
         'prepare p99', 'prepared / misses'],
        [['off (all after the sample)', pl['steps'], pl['total_ms']['p50'],
          pl['total_ms']['p99'], pl['cpu']['total_ms']['p99'], '', '', ''],
         ['on', pa['steps'], pa['total_ms']['p50'], pa['total_ms']['p99'],
          pa['cpu']['total_ms']['p99'], pa['prepare_ms']['p50'], pa['prepare_ms']['p99'],
          f'{pa["ahead_steps"]} / {pa["ahead_misses"]}'],
         ['ratio on/off', '', r['ratio_ahead_over_plain']['total_p50'],
          r['ratio_ahead_over_plain']['total_p99'],
          r['ratio_ahead_over_plain']['cpu_total_p99'], '', '', '']])
    print('  ' + common.load_line(ld))
    print(f'  wrote {path}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
