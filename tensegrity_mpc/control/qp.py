# SPDX-License-Identifier: Apache-2.0
"""A reusable dense QP ``min 1/2 x' H x + g' x  s.t.  l <= C x <= u``: ProxQP or DAQP.

Two backends behind one interface (``QPSettings.backend``):

* ``proxsuite``: ProxQP's dense augmented-Lagrangian solver. The solver object is created
  once and updated every control step (``QP.update``), so its workspace and preconditioner
  are reused.
* ``daqp``: DAQP's dual active-set solver (one ``daqp.Model`` reused; each solve starts from
  the previous working set). On small dense QPs with few active constraints it needs a
  handful of iterations where ProxQP needs tens (see doc/mpc.md). Rows of C with a single
  non-zero entry become DAQP's simple bounds (cheaper than general rows).

Two things make the MPC's QP well posed for an absolute-tolerance solver whatever the
weights' magnitudes (the paper's R is 9e8): variables are scaled by a fixed vector
(``x = s * z``) and the cost is normalised by its largest diagonal entry, which changes
neither the minimiser nor the feasible set.
"""

from __future__ import annotations

from dataclasses import dataclass
import enum
import math
from types import SimpleNamespace
from typing import NamedTuple

import daqp
import numpy as np
import proxsuite
from scipy.linalg.lapack import dpotrf as _dpotrf
from scipy.linalg.lapack import dpotrs as _dpotrs
from scipy.linalg.lapack import dtrtri as _dtrtri

BACKENDS = ('proxsuite', 'daqp')
_DAQP_INF = 1.0e30      # DAQP's infinity (no bound)


class QPStatus(enum.IntEnum):
    """Outcome of one solve."""

    SOLVED = 0
    MAX_ITER = 1
    PRIMAL_INFEASIBLE = 2
    DUAL_INFEASIBLE = 3
    NOT_FINITE = 4
    ERROR = 5


_PROXQP_STATUS = {
    proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED: QPStatus.SOLVED,
    proxsuite.proxqp.QPSolverOutput.PROXQP_MAX_ITER_REACHED: QPStatus.MAX_ITER,
    proxsuite.proxqp.QPSolverOutput.PROXQP_PRIMAL_INFEASIBLE: QPStatus.PRIMAL_INFEASIBLE,
    proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE: QPStatus.SOLVED,
    proxsuite.proxqp.QPSolverOutput.PROXQP_DUAL_INFEASIBLE: QPStatus.DUAL_INFEASIBLE,
}
# DAQP exit flags: 1 optimal, 2 soft optimal, -1 infeasible, -2 cycling, -3 unbounded,
# -4 iteration limit, -5 non-convex, -6 overdetermined initial working set.
_DAQP_STATUS = {1: QPStatus.SOLVED, 2: QPStatus.SOLVED, -1: QPStatus.PRIMAL_INFEASIBLE,
                -3: QPStatus.DUAL_INFEASIBLE, -4: QPStatus.MAX_ITER}


@dataclass(frozen=True)
class QPSettings:
    """Solver settings (tolerances apply to the scaled, normalised problem)."""

    eps_abs: float = 1e-8
    eps_rel: float = 0.0
    max_iter: int = 200
    warm_start: bool = True          # proxsuite: use x0/z0 (DAQP: its previous working set)
    update_preconditioner: bool = False   # proxsuite only
    closest_feasible: bool = False   # proxsuite only: if infeasible, the closest feasible x
    backend: str = 'proxsuite'       # one of BACKENDS
    # Try the unconstrained minimiser (one Cholesky solve) first and return it when it meets
    # every constraint: then it is the constrained optimum too, and the solver is skipped.
    unconstrained_first: bool = False


class QPSolution(NamedTuple):
    """Result of one solve, in the caller's (unscaled) variables."""

    x: np.ndarray           # primal solution
    z: np.ndarray           # inequality multipliers of the caller's problem
    status: QPStatus
    iterations: int
    closest_feasible: bool = False   # the constraints could not all be met (see QPSettings)


class DenseQP:
    """Dense inequality-constrained QP with a persistent solver (proxsuite or DAQP).

    Args:
        n: number of variables.
        n_in: number of two-sided inequality rows in C.
        settings: tolerances, iteration cap, warm start.
        x_scale: (n,) positive variable scales; good values make the solution O(1).

    """

    def __init__(self, n: int, n_in: int, settings: QPSettings | None = None,
                 x_scale: np.ndarray | None = None) -> None:
        self.n, self.n_in = int(n), int(n_in)
        self.settings = settings or QPSettings()
        s = np.ones(self.n) if x_scale is None else np.asarray(x_scale, dtype=float)
        if s.shape != (self.n,) or not np.all(np.isfinite(s)) or np.any(s <= 0.0):
            raise ValueError(f'x_scale must be ({self.n},) finite and > 0')
        self._s = s
        self._ss = np.outer(s, s)
        self._s2 = s * s
        self._diag = np.diag_indices(self.n)
        self._upper = np.triu(np.ones((self.n, self.n)))
        self._eye_c = False         # C is the identity: every row a simple bound
        self._factor: np.ndarray | None = None    # Cholesky of the last unconstrained check
        if self.settings.backend not in BACKENDS:
            raise ValueError(f'backend must be one of {list(BACKENDS)}, '
                             f'got {self.settings.backend!r}')
        self._daqp = self.settings.backend == 'daqp'
        self._Cs: np.ndarray | None = None
        self._C_raw: np.ndarray | None = None
        self._solver = self._new_solver()
        self._initialised = False

    def _new_solver(self) -> proxsuite.proxqp.dense.QP | SimpleNamespace:
        if self._daqp:
            return self._new_daqp()
        qp = proxsuite.proxqp.dense.QP(self.n, 0, self.n_in)
        qp.settings.eps_abs = self.settings.eps_abs
        qp.settings.eps_rel = self.settings.eps_rel
        # proxsuite runs up to max_iter outer (ALM) iterations of up to max_iter_in inner ones
        # each. Split the budget so the total stays bounded (about 5 x max_iter) instead of
        # max_iter^2: one implausible state once took 40200 iterations, over a minute. At
        # least 10 outer ones: with fewer (max_iter < 100) ordinary tracking QPs ran out.
        inner = min(self.settings.max_iter, 50)
        qp.settings.max_iter_in = inner
        qp.settings.max_iter = max(10, self.settings.max_iter // 10)
        qp.settings.verbose = False
        qp.settings.primal_infeasibility_solving = self.settings.closest_feasible
        # Our QPs are feasible by construction (inputs: dU = 0; tension rows: the slack);
        # proxsuite's infeasibility test gave false alarms on them at its default 1e-4.
        qp.settings.eps_primal_inf = 1e-14
        qp.settings.eps_dual_inf = 1e-14
        return qp

    def _new_daqp(self) -> SimpleNamespace:
        # The model plus the arrays it was set up with (kept alive, and reused in place).
        # fmodel: the factored problem of _solve_daqp_factored (set up at its first use).
        return SimpleNamespace(model=daqp.Model(), settings=SimpleNamespace(), layout=None,
                               data=None, fmodel=None, fdata=None)

    @property
    def has_constraint_matrix(self) -> bool:
        """Whether a previous call gave C (so that ``C = None`` may reuse it)."""
        return self._Cs is not None

    def reset(self) -> None:
        """Forget the previous problem (next solve re-initialises and cold-starts)."""
        self._solver = self._new_solver()
        self._initialised = False

    def solve(self, H: np.ndarray, g: np.ndarray, C: np.ndarray | None, l: np.ndarray,  # noqa: E741
              u: np.ndarray, x0: np.ndarray | None = None, z0: np.ndarray | None = None,
              ) -> QPSolution:
        """Solve; ``x0``/``z0`` warm-start the primal/dual variables when given.

        ``C = None`` reuses the constraint matrix of the previous call (it is then neither
        copied nor rescaled). Raises nothing for solver trouble: the status says what happened
        and x may then be unusable (check ``status`` first).
        """
        if C is not None:
            self._C_raw = C
            self._Cs = C * self._s
            self._eye_c = C.shape == (self.n, self.n) and bool(
                np.array_equal(C, np.eye(self.n)))
        elif self._Cs is None:
            raise ValueError('the first solve needs the constraint matrix C')
        guess = None
        # Iterations of a factored DAQP attempt that failed: the plain solve that follows
        # reports them too, so that a step's count is all the work it did (at most 2 x
        # max_iter on DAQP: each attempt stops at its iter_limit).
        spent = 0
        if self.settings.unconstrained_first:
            sol, r = self._unconstrained(H, g, l, u)
            if sol is not None:
                return sol
            if r is not None and self.settings.warm_start:
                # The rows the unconstrained minimiser violates are a better first working
                # set than DAQP's own last one (on the replayed paper QPs: 3x fewer
                # iterations, QP p99 0.31 -> 0.29 ms, even counting the Cholesky).
                guess = np.where(r > u, 1.0, np.where(r < l, -1.0, 0.0))
            if r is not None and self._daqp and self._eye_c:
                sol, spent = self._solve_daqp_factored(H, g, l, u, guess)
                if sol is not None:
                    return sol
        s = self._s
        Hs = H * self._ss
        c = float(np.max(np.abs(Hs[self._diag])))
        if not math.isfinite(c) or c <= 0.0:
            c = 1.0
        Hs *= 1.0 / c
        gs = g * (s / c)
        if self._daqp:
            sol = self._solve_daqp(Hs, gs, C is not None, l, u, c, guess)
            return sol._replace(iterations=sol.iterations + spent) if spent else sol
        qp = self._solver
        try:
            if not self._initialised:
                qp.init(Hs, gs, None, None, self._Cs, l, u)
                self._initialised = True
            elif C is not None:
                qp.update(H=Hs, g=gs, C=self._Cs, l=l, u=u,
                          update_preconditioner=self.settings.update_preconditioner)
            else:
                qp.update(H=Hs, g=gs, l=l, u=u,
                          update_preconditioner=self.settings.update_preconditioner)
            IG = proxsuite.proxqp.InitialGuess
            if self.settings.warm_start and x0 is not None:
                qp.settings.initial_guess = IG.WARM_START
                zs = None if z0 is None else np.asarray(z0, dtype=float) / c
                qp.solve(np.asarray(x0, dtype=float) / s, None, zs)
            else:
                qp.settings.initial_guess = IG.EQUALITY_CONSTRAINED_INITIAL_GUESS
                qp.solve()
        except (RuntimeError, ValueError):
            self.reset()
            return QPSolution(np.full(self.n, np.nan), np.zeros(self.n_in), QPStatus.ERROR, 0)
        res = qp.results
        status = _PROXQP_STATUS.get(res.info.status, QPStatus.ERROR)
        closest = (res.info.status
                   == proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED_CLOSEST_PRIMAL_FEASIBLE)
        x = res.x * s
        z = res.z * c
        if status == QPStatus.SOLVED and not math.isfinite(float(x.sum() + z.sum())):
            status = QPStatus.NOT_FINITE
        if status != QPStatus.SOLVED:
            # A failed solve leaves proxsuite's internal state unreliable as a warm start.
            self.reset()
        return QPSolution(x, z, status, int(res.info.iter), closest)

    def _unconstrained(self, H: np.ndarray, g: np.ndarray, l: np.ndarray,  # noqa: E741
                       u: np.ndarray) -> tuple[QPSolution | None, np.ndarray | None]:
        """Return (the unconstrained minimiser if feasible, else None; its rows C x)."""
        # LAPACK directly: scipy.linalg's wrappers cost as much as the 80 x 80 factorisation.
        self._factor = None
        factor, info = _dpotrf(H, lower=False, clean=False)
        if info != 0:
            return None, None       # not positive definite (or not finite): the solver decides
        x, info = _dpotrs(factor, -g, lower=False)
        if info != 0 or not math.isfinite(float(x.sum())):
            return None, None
        self._factor = factor
        r = x if self._eye_c else self._C_raw @ x
        if not ((r >= l).all() and (r <= u).all()):    # methods: no np.all wrapper
            return None, r
        return QPSolution(x, np.zeros(self.n_in), QPStatus.SOLVED, 0), r

    # --- DAQP ----------------------------------------------------------------------------

    def _solve_daqp_factored(self, H: np.ndarray, g: np.ndarray, l: np.ndarray,  # noqa: E741
                             u: np.ndarray, guess: np.ndarray | None,
                             ) -> tuple[QPSolution | None, int]:
        """Solve a bounds-only QP with DAQP on the Cholesky factor the check computed.

        With ``H = R' R`` and ``y = R x`` (scaled as in :meth:`solve`) the QP is
        ``min 1/2 y'y + (R^-T g)' y`` s.t. ``l <= R^-1 y <= u``: the same minimiser and
        multipliers, but DAQP's Hessian is the identity, set up once and never refactored.
        Given H, DAQP factors and inverts it in its own unblocked code (~0.1 ms at 80
        variables, half a binding step); LAPACK's triangular inverse of the factor we already
        have costs a quarter of that. Returns (solution, iterations); the solution is None
        (caller: the plain DAQP path) if the factor is missing or singular, or DAQP fails on
        it, and the iterations are what DAQP spent before it failed.
        """
        R = self._factor
        if R is None:
            return None, 0
        Ri, info = _dtrtri(R, lower=False)
        if info != 0:
            return None, 0
        # dpotrf(clean=False) left H's lower triangle in R and dtrtri copies it through.
        Ri *= self._upper
        s = self._s
        c = float(np.max(H[self._diag] * self._s2))
        if not math.isfinite(c) or c <= 0.0:
            c = 1.0
        sc = math.sqrt(c)
        # Scaled variables x_s = x / s = A y with A = R_s^-1, R_s = R diag(s) / sqrt(c).
        A = Ri * (sc / s)[:, None]
        f = (g @ Ri) * (1.0 / sc)
        bu = np.minimum(u / s, _DAQP_INF)
        bl = np.maximum(l / s, -_DAQP_INF)
        if guess is None:
            sense = np.zeros(self.n, dtype=np.intc)     # empty working set
        else:
            sense = np.where(guess > 0.0, 1, np.where(guess < 0.0, 3, 0)).astype(np.intc)
        sv = self._solver
        try:
            m = sv.fmodel
            if m is None:
                m = daqp.Model()
                flag, _ = m.setup(np.eye(self.n), f, A, bu, bl, sense)
                st = self.settings
                m.settings = {'iter_limit': int(st.max_iter),
                              'primal_tol': min(1e-6, float(st.eps_abs))}
                sv.fmodel = m
            else:
                flag = m.update(f=f, A=A, bupper=bu, blower=bl, sense=sense)
            sv.fdata = (f, A, bu, bl, sense)     # kept alive until the next call
            if flag < 0:
                raise RuntimeError(f'DAQP setup failed ({flag})')
            y, _, exitflag, info = m.solve()
        except (RuntimeError, ValueError, TypeError):
            sv.fmodel = sv.fdata = None
            return None, 0
        status = _DAQP_STATUS.get(int(exitflag), QPStatus.ERROR)
        iterations = int(info['iterations'])
        if status != QPStatus.SOLVED:
            sv.fmodel = sv.fdata = None
            return None, iterations
        x = Ri @ (sc * np.asarray(y, dtype=float))
        z = np.asarray(info['lam'], dtype=float) * (c / s)
        if not math.isfinite(float(x.sum() + z.sum())):
            sv.fmodel = sv.fdata = None
            return None, iterations
        return QPSolution(x, z, status, iterations), iterations

    def _daqp_layout(self, Cs: np.ndarray) -> SimpleNamespace:
        """Split C into simple bounds (rows with one non-zero, one per variable) and rows."""
        nz = Cs != 0.0
        single = np.flatnonzero(nz.sum(axis=1) == 1)
        var = np.argmax(nz[single], axis=1)
        # One bound row per variable at most; the first wins, others stay general rows.
        var, first = np.unique(var, return_index=True)
        brow = single[first]
        general = np.setdiff1d(np.arange(self.n_in), brow)
        nb = int(var[-1]) + 1 if var.size else 0    # DAQP bounds the first nb variables
        return SimpleNamespace(nb=nb, brow=brow, bcol=var, general=general, coef=Cs[brow, var])

    @staticmethod
    def _daqp_sense(lay: SimpleNamespace, guess: np.ndarray) -> np.ndarray:
        """DAQP's sense flags (1 active, + 2 at the lower bound) from per-row signs."""
        sense = np.zeros(lay.nb + lay.general.size, dtype=np.intc)
        gb = guess[lay.brow] * np.sign(lay.coef)
        sense[lay.bcol] = np.where(gb > 0.0, 1, np.where(gb < 0.0, 3, 0))
        gg = guess[lay.general]
        sense[lay.nb:] = np.where(gg > 0.0, 1, np.where(gg < 0.0, 3, 0))
        return sense

    def _solve_daqp(self, Hs: np.ndarray, gs: np.ndarray, new_c: bool, l: np.ndarray,  # noqa: E741
                    u: np.ndarray, c: float, guess: np.ndarray | None = None) -> QPSolution:
        """Solve with DAQP; ``guess`` (signs per row: + upper, - lower) sets its working set."""
        sv = self._solver
        lay, structural, A = sv.layout, False, None
        if new_c or lay is None:
            Cs = self._Cs
            # The bound rows found once stay bound rows while they keep their single entry
            # (the MPC's constant input rows); otherwise split again and set up anew.
            if lay is None or np.count_nonzero(Cs[lay.brow]) != lay.brow.size or not np.all(
                    Cs[lay.brow, lay.bcol]):
                lay = self._daqp_layout(Cs)
                structural = True
                sv.layout = lay
            else:
                lay.coef = Cs[lay.brow, lay.bcol]
            A = np.ascontiguousarray(Cs[lay.general])
        # Bounds of the first nb variables (from their single-entry rows), then the rows.
        nb = lay.nb
        bu = np.empty(nb + lay.general.size)
        bl = np.empty_like(bu)
        bu[:nb], bl[:nb] = _DAQP_INF, -_DAQP_INF
        a = lay.coef
        lo, hi = l[lay.brow] / a, u[lay.brow] / a
        neg = a < 0.0
        lo[neg], hi[neg] = hi[neg], lo[neg]
        bu[lay.bcol], bl[lay.bcol] = np.minimum(hi, _DAQP_INF), np.maximum(lo, -_DAQP_INF)
        bu[nb:] = np.minimum(u[lay.general], _DAQP_INF)
        bl[nb:] = np.maximum(l[lay.general], -_DAQP_INF)
        Hs = np.ascontiguousarray(Hs)
        m = sv.model
        try:
            # Without warm start every solve starts from an empty working set (a new model).
            if structural or not self._initialised or not self.settings.warm_start:
                if A is None:
                    A = sv.data[2]
                sv.model = m = daqp.Model()
                if guess is None:
                    flag, _ = m.setup(Hs, gs, A, bu, bl)
                else:
                    flag, _ = m.setup(Hs, gs, A, bu, bl, self._daqp_sense(lay, guess))
                st = self.settings
                m.settings = {'iter_limit': int(st.max_iter),
                              'primal_tol': min(1e-6, float(st.eps_abs))}
                self._initialised = True
            else:
                flag = m.update(H=Hs, f=gs, A=A, bupper=bu, blower=bl,
                                sense=None if guess is None else self._daqp_sense(lay, guess))
            # Keep what DAQP was given alive until the next call (A only when re-sent).
            sv.data = (Hs, gs, A if A is not None else sv.data[2], bu, bl)
            if flag < 0:
                raise RuntimeError(f'DAQP setup failed ({flag})')
            xs, _, exitflag, info = m.solve()
        except (RuntimeError, ValueError, TypeError):
            self.reset()
            return QPSolution(np.full(self.n, np.nan), np.zeros(self.n_in), QPStatus.ERROR, 0)
        status = _DAQP_STATUS.get(int(exitflag), QPStatus.ERROR)
        x = np.asarray(xs, dtype=float) * self._s
        lam = np.asarray(info['lam'], dtype=float)
        z = np.zeros(self.n_in)
        z[lay.general] = lam[nb:]
        z[lay.brow] = lam[lay.bcol] / a
        z *= c
        if status == QPStatus.SOLVED and not math.isfinite(float(x.sum() + z.sum())):
            status = QPStatus.NOT_FINITE
        if status != QPStatus.SOLVED:
            self.reset()
        return QPSolution(x, z, status, int(info['iterations']))
