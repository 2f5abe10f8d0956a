# SPDX-License-Identifier: Apache-2.0
"""A reusable dense QP ``min 1/2 x' H x + g' x  s.t.  l <= C x <= u`` on proxsuite's ProxQP.

The solver object is created once and updated every control step (``QP.update``), so its
workspace and preconditioner are reused. Two things make the MPC's QP well posed for an
absolute-tolerance solver whatever the weights' magnitudes (the paper's R is 9e8):
variables are scaled by a fixed vector (``x = s * z``) and the cost is normalised by its
largest diagonal entry, which changes neither the minimiser nor the feasible set.
"""

from __future__ import annotations

from dataclasses import dataclass
import enum
import math
from typing import NamedTuple

import numpy as np
import proxsuite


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


@dataclass(frozen=True)
class QPSettings:
    """Solver settings (tolerances apply to the scaled, normalised problem)."""

    eps_abs: float = 1e-8
    eps_rel: float = 0.0
    max_iter: int = 200
    warm_start: bool = True
    update_preconditioner: bool = False
    closest_feasible: bool = False   # if infeasible, return the closest feasible solution


class QPSolution(NamedTuple):
    """Result of one solve, in the caller's (unscaled) variables."""

    x: np.ndarray           # primal solution
    z: np.ndarray           # inequality multipliers of the caller's problem
    status: QPStatus
    iterations: int
    closest_feasible: bool = False   # the constraints could not all be met (see QPSettings)


class DenseQP:
    """Dense inequality-constrained QP with a persistent proxsuite solver.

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
        self._diag = np.diag_indices(self.n)
        self._Cs: np.ndarray | None = None
        self._solver = self._new_solver()
        self._initialised = False

    def _new_solver(self) -> proxsuite.proxqp.dense.QP:
        qp = proxsuite.proxqp.dense.QP(self.n, 0, self.n_in)
        qp.settings.eps_abs = self.settings.eps_abs
        qp.settings.eps_rel = self.settings.eps_rel
        # proxsuite runs up to max_iter outer (ALM) iterations of up to max_iter_in inner ones
        # each. Split the budget so the total stays bounded (about 5 x max_iter) instead of
        # max_iter^2: one implausible state once took 40200 iterations, over a minute.
        inner = min(self.settings.max_iter, 50)
        qp.settings.max_iter_in = inner
        qp.settings.max_iter = max(1, self.settings.max_iter // 10)
        qp.settings.verbose = False
        qp.settings.primal_infeasibility_solving = self.settings.closest_feasible
        # Our QPs are feasible by construction (inputs: dU = 0; tension rows: the slack);
        # proxsuite's infeasibility test gave false alarms on them at its default 1e-4.
        qp.settings.eps_primal_inf = 1e-14
        qp.settings.eps_dual_inf = 1e-14
        return qp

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
        s = self._s
        Hs = H * self._ss
        c = float(np.max(np.abs(Hs[self._diag])))
        if not math.isfinite(c) or c <= 0.0:
            c = 1.0
        Hs *= 1.0 / c
        gs = g * (s / c)
        if C is not None:
            self._Cs = C * s
        elif self._Cs is None:
            raise ValueError('the first solve needs the constraint matrix C')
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
