# SPDX-License-Identifier: Apache-2.0
"""The MPC's QPs solved by proxsuite (warm, cold), DAQP, OSQP and quadprog.

The QPs are captured from the ``mpc_step`` replay (torque formulation, Hp = Hu = 40, the
recorded ``paper`` lockstep states; see bench/mpc_step.py): exactly the
``min 1/2 x'Hx + g'x, l <= Cx <= u`` that ``tensegrity_mpc.control.qp.DenseQP`` receives, in the
order
the loop solves them. Every solver gets the same scaled, normalised problem ``DenseQP`` hands
proxsuite (variables scaled by ``x_scale``, cost divided by its largest diagonal entry, so that
one absolute tolerance means the same for all), with the same tolerance (``eps_abs`` 1e-8 of
config/mpc.yaml where the solver has one; DAQP's ``primal_tol``; quadprog is exact):

* ``proxsuite_warm``: one persistent dense ProxQP, ``update`` + warm start from the shifted
  previous solution exactly as the MPC does (cold guess when nothing was active);
* ``proxsuite_cold``: the same object, always the equality-constrained initial guess;
* ``proxsuite_warm_gap``: as ``proxsuite_warm`` with ``check_duality_gap`` (gap <= eps_abs);
* ``proxsuite_densqp``: ``tensegrity_mpc.control.qp.DenseQP.solve`` with the proxsuite backend
  (scaling included), as the MPC would call it with ``solver.backend: proxsuite``;
* ``daqp``: dual active set, one call per QP (``daqp.solve``), cold, every row general;
* ``densqp_mpc``: ``DenseQP.solve`` exactly as the shipped MPC calls it (DAQP backend, one
  persistent model, the rows of C that are bounds passed as bounds, the unconstrained
  minimiser tried first), i.e. what ``MPCResult.timings['qp']`` measures;
* ``osqp``: one OSQP workspace, ``update`` of P, A, q, l, u, OSQP's own warm start, polish on;
* ``quadprog``: Goldfarb-Idnani dual active set (exact), cold; the reference solution.

Agreement: max over the QPs of ``|x - x_quadprog|_inf`` in the scaled variables (O(1)), and
the largest relative objective gap.
"""

from __future__ import annotations

from dataclasses import replace
import math
import sys
import time
from typing import Any, NamedTuple

from tensegrity_mpc.ros._threads import limit_blas_threads

limit_blas_threads()

import numpy as np  # noqa: E402

from bench import common, mpc_step  # noqa: E402

NAME = 'qp_solvers'
SOLVERS = ('proxsuite_warm', 'proxsuite_cold', 'proxsuite_warm_gap', 'proxsuite_densqp', 'daqp',
           'densqp_mpc', 'osqp', 'quadprog')


class CapturedQP(NamedTuple):
    """One QP as DenseQP received it, plus its scaled, normalised form."""

    H: np.ndarray
    g: np.ndarray
    C: np.ndarray
    l: np.ndarray  # noqa: E741
    u: np.ndarray
    x0: np.ndarray | None
    z0: np.ndarray | None
    Hs: np.ndarray
    gs: np.ndarray
    Cs: np.ndarray
    s: np.ndarray
    c: float


def capture(seq, wins, hp: int = 40, limit: int | None = None) -> tuple[list[CapturedQP], Any]:
    """Replay windows through a torque MPC and capture every QP (in solve order)."""
    rep = mpc_step.Replay(seq, 'torque', hp)
    qp = rep.mpc._qp
    out: list[CapturedQP] = []
    orig = qp.solve
    last_c: list[np.ndarray] = []

    def solve(H, g, C, l, u, x0=None, z0=None):  # noqa: E741
        # C = None (newer qp.py): the constraint matrix of the previous call.
        s = qp._s
        if C is not None:
            last_c[:] = [np.array(C), np.array(C) * s]
        Cm, Cms = last_c
        Hs = H * np.outer(s, s)
        c = float(np.max(np.abs(np.diag(Hs))))
        c = c if math.isfinite(c) and c > 0.0 else 1.0
        out.append(CapturedQP(H.copy(), g.copy(), Cm, l.copy(), u.copy(),
                              None if x0 is None else np.array(x0),
                              None if z0 is None else np.array(z0),
                              Hs / c, (g * s) / c, Cms, s.copy(), c))
        return orig(H, g, C, l, u, x0, z0)

    qp.solve = solve
    for a, b in wins:
        rep.run_window(a, b)
        if limit is not None and len(out) >= limit:
            break
    return out, qp.settings


def _objective(q: CapturedQP, xs: np.ndarray) -> float:
    return float(0.5 * xs @ q.Hs @ xs + q.gs @ xs)


class Result(NamedTuple):
    """Per-QP outcome of one solver (scaled variables)."""

    x: np.ndarray
    t: float
    it: int
    ok: bool
    cpu: float = math.nan   # thread CPU time of the same call (blind to preemption)


def run_proxsuite(qps: list[CapturedQP], settings, warm: bool, gap: bool = False,
                  ) -> list[Result]:
    import proxsuite
    n, m = qps[0].Hs.shape[0], qps[0].Cs.shape[0]
    solver = proxsuite.proxqp.dense.QP(n, 0, m)
    solver.settings.eps_abs = settings.eps_abs
    solver.settings.eps_rel = settings.eps_rel
    solver.settings.max_iter = settings.max_iter
    solver.settings.verbose = False
    if gap:
        # Also require the duality gap below the tolerance: without it ProxQP can stop with
        # small residuals on a wrong active set.
        solver.settings.check_duality_gap = True
        solver.settings.eps_duality_gap_abs = settings.eps_abs
        solver.settings.eps_duality_gap_rel = 0.0
    IG = proxsuite.proxqp.InitialGuess
    ok_status = proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
    res = []
    first = True
    prev_c = None
    for q in qps:
        t0, c0 = time.perf_counter(), time.thread_time()
        if first:
            solver.init(q.Hs, q.gs, None, None, q.Cs, q.l, q.u)
            first = False
        elif q.Cs is prev_c:
            solver.update(H=q.Hs, g=q.gs, l=q.l, u=q.u,
                          update_preconditioner=settings.update_preconditioner)
        else:
            solver.update(H=q.Hs, g=q.gs, C=q.Cs, l=q.l, u=q.u,
                          update_preconditioner=settings.update_preconditioner)
        prev_c = q.Cs
        if warm and q.x0 is not None:
            solver.settings.initial_guess = IG.WARM_START
            solver.solve(q.x0 / q.s, None, None if q.z0 is None else q.z0 / q.c)
        else:
            solver.settings.initial_guess = IG.EQUALITY_CONSTRAINED_INITIAL_GUESS
            solver.solve()
        t, cpu = time.perf_counter() - t0, time.thread_time() - c0
        r = solver.results
        res.append(Result(np.array(r.x), t, int(r.info.iter), r.info.status == ok_status, cpu))
    return res


def run_densqp(qps: list[CapturedQP], settings) -> list[Result]:
    from tensegrity_mpc.control.qp import DenseQP, QPStatus
    qp = DenseQP(qps[0].Hs.shape[0], qps[0].Cs.shape[0], settings, qps[0].s)
    res = []
    prev_c = None
    for q in qps:
        # Newer DenseQP: C = None reuses the previous constraint matrix, as the MPC does.
        C = None if (q.C is prev_c and _accepts_none()) else q.C
        prev_c = q.C
        t0, c0 = time.perf_counter(), time.thread_time()
        sol = qp.solve(q.H, q.g, C, q.l, q.u, q.x0, q.z0)
        t, cpu = time.perf_counter() - t0, time.thread_time() - c0
        res.append(Result(sol.x / q.s, t, sol.iterations, sol.status == QPStatus.SOLVED, cpu))
    return res


def _accepts_none() -> bool:
    import inspect

    from tensegrity_mpc.control.qp import DenseQP
    return 'None' in str(inspect.signature(DenseQP.solve).parameters['C'].annotation)


def run_daqp(qps: list[CapturedQP], settings) -> list[Result]:
    import daqp
    res = []
    for q in qps:
        # DAQP wants C-contiguous float64; the copy is part of the cost of using it.
        t0, c0 = time.perf_counter(), time.thread_time()
        x, _, flag, info = daqp.solve(np.ascontiguousarray(q.Hs), q.gs,
                                      np.ascontiguousarray(q.Cs), q.u, q.l,
                                      np.zeros(q.l.size, dtype=np.intc),
                                      primal_tol=settings.eps_abs)
        t, cpu = time.perf_counter() - t0, time.thread_time() - c0
        res.append(Result(np.array(x), t, int(info.get('iterations', -1)), flag >= 1, cpu))
    return res


def run_osqp(qps: list[CapturedQP], settings, max_iter: int = 20000) -> list[Result]:
    import osqp
    import scipy.sparse as sp
    n = qps[0].Hs.shape[0]
    iu = np.triu_indices(n)
    # Dense patterns as sparse matrices; only the values change between QPs.
    P0 = sp.csc_matrix(np.triu(np.ones((n, n))))
    A0 = sp.csc_matrix(np.ones(qps[0].Cs.shape))
    # csc data order of the dense triangle / dense matrix (column-major).
    p_order = np.lexsort((iu[0], iu[1]))
    rows, cols = iu[0][p_order], iu[1][p_order]
    solver = osqp.OSQP()
    q0 = qps[0]
    solver.setup(P=sp.csc_matrix((q0.Hs[rows, cols], P0.indices, P0.indptr), shape=(n, n)),
                 q=q0.gs,
                 A=sp.csc_matrix((q0.Cs.T.reshape(-1), A0.indices, A0.indptr),
                                 shape=q0.Cs.shape),
                 l=q0.l, u=q0.u, eps_abs=settings.eps_abs, eps_rel=settings.eps_rel,
                 max_iter=max_iter, polishing=True, verbose=False, warm_starting=True)
    res = []
    for i, q in enumerate(qps):
        t0, c0 = time.perf_counter(), time.thread_time()
        if i:
            solver.update(Px=q.Hs[rows, cols], Ax=q.Cs.T.reshape(-1), q=q.gs, l=q.l, u=q.u)
        r = solver.solve()
        t, cpu = time.perf_counter() - t0, time.thread_time() - c0
        status = str(r.info.status).lower()
        res.append(Result(np.array(r.x), t, int(r.info.iter),
                          'solved' in status and 'inaccurate' not in status, cpu))
    return res


def _quiet_fd1(fn, *args):
    """Run fn with file descriptor 1 on /dev/null (OSQP's C code prints when polishing)."""
    import os
    sys.stdout.flush()
    saved = os.dup(1)
    null = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(null, 1)
        return fn(*args)
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(null)


def run_quadprog(qps: list[CapturedQP]) -> list[Result]:
    import quadprog
    res = []
    for q in qps:
        t0, c0 = time.perf_counter(), time.thread_time()
        # max 1/2 x'Gx - a'x ... quadprog: min 1/2 x'Gx - a'x s.t. C'x >= b.
        Cq = np.vstack([q.Cs, -q.Cs]).T
        b = np.concatenate([q.l, -q.u])
        try:
            x, _, _, iters, _, _ = quadprog.solve_qp(q.Hs, -q.gs, Cq, b, 0)
            ok = True
        except ValueError:
            x, iters, ok = np.full(q.Hs.shape[0], np.nan), (0, 0), False
        t, cpu = time.perf_counter() - t0, time.thread_time() - c0
        res.append(Result(np.array(x), t, int(iters[0]), ok, cpu))
    return res


def summarise(qps: list[CapturedQP], res: list[Result], ref: list[Result]) -> dict[str, Any]:
    dev = []
    gap = []
    for q, r, r0 in zip(qps, res, ref, strict=True):
        if not (r.ok and r0.ok):
            continue
        dev.append(float(np.max(np.abs(r.x - r0.x))))
        f, f0 = _objective(q, r.x), _objective(q, r0.x)
        gap.append(abs(f - f0) / max(1.0, abs(f0)))
    it = np.array([r.it for r in res], dtype=float)
    return {
        'time_ms': common.stats([r.t for r in res]),
        'cpu_ms': common.stats([r.cpu for r in res]),
        'iterations': {'p50': float(np.median(it)), 'p99': float(np.percentile(it, 99)),
                       'max': int(it.max())},
        'failed': int(sum(not r.ok for r in res)),
        'max_deviation_vs_quadprog': max(dev) if dev else None,
        'max_rel_objective_gap_vs_quadprog': max(gap) if gap else None,
    }


def main(argv: list[str] | None = None) -> int:
    ap = common.parser(NAME, __doc__.splitlines()[0])
    ap.add_argument('--max-qps', type=int, default=None,
                    help='number of QPs (default 1600, quick 40)')
    ap.add_argument('--skip', nargs='*', default=(), choices=SOLVERS,
                    help='solvers to leave out')
    args = ap.parse_args(argv)
    experiments = mpc_step.QUICK if args.quick else mpc_step.PAPER
    limit = args.max_qps or (40 if args.quick else 1600)
    seq = mpc_step.load_sequence(experiments, args.out_dir, accept_stale=True,
                                 log=lambda m: print(m, file=sys.stderr))
    n_exp = len(seq['experiments'])
    per_exp = 1 if args.quick else 4
    length = max(10, min(400, limit // max(1, n_exp * per_exp)))
    wins = mpc_step.windows(seq, per_exp, length)
    qps, settings = capture(seq, wins, 40, limit)
    qps = qps[:limit]
    load = common.LoadMonitor()
    print(f'  {len(qps)} QPs: n = {qps[0].Hs.shape[0]}, {qps[0].Cs.shape[0]} two-sided rows',
          file=sys.stderr)
    runs: dict[str, list[Result]] = {}
    runners = {
        'proxsuite_warm': lambda: run_proxsuite(qps, settings, True),
        'proxsuite_cold': lambda: run_proxsuite(qps, settings, False),
        'proxsuite_warm_gap': lambda: run_proxsuite(qps, settings, True, gap=True),
        'proxsuite_densqp': lambda: run_densqp(qps, replace(settings, backend='proxsuite',
                                                            unconstrained_first=False)),
        'densqp_mpc': lambda: run_densqp(qps, settings),
        'daqp': lambda: run_daqp(qps, settings),
        'osqp': lambda: _quiet_fd1(run_osqp, qps, settings),
        'quadprog': lambda: run_quadprog(qps),
    }
    errors = {}
    for name in ('quadprog',) + tuple(s for s in SOLVERS if s != 'quadprog'):
        if name in args.skip and name != 'quadprog':
            continue
        print(f'  {name} ...', file=sys.stderr, flush=True)
        try:
            runs[name] = runners[name]()
        except Exception as exc:  # noqa: BLE001 - report a broken solver, keep the others
            errors[name] = f'{type(exc).__name__}: {exc}'
    ld = load.snapshot()
    ref = runs['quadprog']
    active = [bool(np.any(np.abs(q.Cs @ r.x - q.l) < 1e-6) or np.any(np.abs(q.Cs @ r.x - q.u)
                                                                         < 1e-6))
              for q, r in zip(qps, ref, strict=True) if r.ok]
    results: dict[str, Any] = {
        'qps': len(qps), 'n_variables': int(qps[0].Hs.shape[0]),
        'n_constraints': int(qps[0].Cs.shape[0]),
        'active_constraint_share': round(float(np.mean(active)), 3) if active else None,
        'sequence_stale': bool(seq['stale']),
        'warm_started_share': round(float(np.mean([q.x0 is not None for q in qps])), 3),
        'tolerance': {'eps_abs': settings.eps_abs, 'eps_rel': settings.eps_rel,
                      'max_iter': settings.max_iter},
        'solvers': {n: summarise(qps, r, ref) for n, r in runs.items()},
        'errors': errors,
        'load': ld,
    }
    base = results['solvers'].get('proxsuite_warm', {}).get('time_ms', {}).get('p50')
    for s in results['solvers'].values():
        s['p50_ratio_vs_proxsuite_warm'] = common.ratio(s['time_ms']['p50'], base)
    path = common.write_result(NAME, results, args.out_dir, args, ld)
    rows = []
    for n, s in results['solvers'].items():
        rows.append([n, s['time_ms']['p50'], s['time_ms']['p99'], s['time_ms']['max'],
                     s['cpu_ms']['p99'],
                     s['p50_ratio_vs_proxsuite_warm'], s['iterations']['p50'],
                     s['iterations']['max'], s['failed'],
                     f'{s["max_deviation_vs_quadprog"]:.1e}'
                     if s['max_deviation_vs_quadprog'] is not None else '-'])
    common.print_table(
        f'QP solvers over {len(qps)} MPC QPs (torque, Hp=Hu=40; {results["n_variables"]} vars, '
        f'{results["n_constraints"]} rows, active in {results["active_constraint_share"]})',
        ['solver', 'p50 ms', 'p99 ms', 'max ms', 'cpu p99', 'p50/prox warm', 'iter p50',
         'iter max', 'failed', 'max |dx|'], rows)
    for n, e in errors.items():
        print(f'  {n}: {e}')
    print('  ' + common.load_line(ld))
    print(f'  wrote {path}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
