# SPDX-License-Identifier: Apache-2.0
"""Condensed prediction of eq. (17) for a linear time-invariant model over the horizon.

``Y = Psi x_k + gamma u_{k-1} + D + Theta dU`` with ``x+ = A x + B u + d``, input held
after the control horizon Hu (``du_{k+j} = 0`` for j >= Hu). Move blocking generalises Hu:
the input may change only at given steps ``starts`` (``0 = s_0 < s_1 < ... < Hp``) and is
held in between and after the last one; ``dU`` then holds one increment per start (Hu = n
is ``starts = 0..n-1``).

Everything is built from the matrix powers ``A^0..A^Hp``, obtained by repeated doubling
(about log2(Hp) batched products), and cumulative sums; Theta is gathered from the cumulative
sums by a precomputed index table. There is no Python loop over the horizon.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Prediction(NamedTuple):
    """Matrices of eq. (17), row blocks k+1..k+Hp."""

    Psi: np.ndarray     # (Hp nx, nx)
    gamma: np.ndarray   # (Hp nx, nu)
    D: np.ndarray       # (Hp nx,)
    Theta: np.ndarray   # (Hp nx, Hu nu)


def matrix_powers(A: np.ndarray, n: int) -> np.ndarray:
    """Return ``A^0, A^1, ..., A^n`` stacked as (n + 1, nx, nx), by repeated doubling."""
    nx = A.shape[0]
    P = np.empty((n + 1, nx, nx))
    P[0] = np.eye(nx)
    if n == 0:
        return P
    P[1] = A
    have = 2                      # P[0:have] are known
    Ak = A @ A                    # A^have
    while have <= n:
        take = min(have, n + 1 - have)
        np.matmul(P[:take], Ak, out=P[have:have + take])
        have += take
        if have <= n:
            Ak = Ak @ Ak
    return P


class Predictor:
    """Build Psi, gamma, D, Theta of eq. (17) for fixed dimensions and horizons.

    Args:
        nx, nu: state and input dimensions.
        hp: prediction horizon (steps), >= 1.
        hu: control horizon (steps), 1 <= hu <= hp; the number of increments.
        starts: optional move blocking, the steps (hu of them, increasing, first 0, < hp)
            at which the input may change; default ``0..hu-1``.

    """

    def __init__(self, nx: int, nu: int, hp: int, hu: int,
                 starts: np.ndarray | None = None) -> None:
        if not 1 <= hu <= hp:
            raise ValueError(f'need 1 <= Hu <= Hp, got Hp = {hp}, Hu = {hu}')
        s = np.arange(hu) if starts is None else np.asarray(starts, dtype=int).reshape(-1)
        if (s.size != hu or s[0] != 0 or s[-1] >= hp or np.any(np.diff(s) <= 0)):
            raise ValueError(f'move-blocking starts must be {hu} increasing steps from 0 to '
                             f'< Hp = {hp}, got {s.tolist()}')
        self.nx, self.nu, self.hp, self.hu = nx, nu, hp, hu
        self.starts = s
        j = np.arange(hp)[:, None]
        i = s[None, :]
        # Block (j, i) of Theta is S_{j-s_i+1} = sum_{l=0}^{j-s_i} A^l B for j >= s_i, else 0;
        # index 0 of the padded table below is the zero block.
        self._theta_index = np.where(j >= i, j - i + 1, 0)

    def build(self, A: np.ndarray, B: np.ndarray, d: np.ndarray) -> Prediction:
        """Return the condensed prediction for x+ = A x + B u + d."""
        nx, nu, hp, hu = self.nx, self.nu, self.hp, self.hu
        P = matrix_powers(A, hp)                        # A^0 .. A^Hp
        # S[j] = sum_{l<=j} A^l [B d], j = 0..Hp-1: B and d share one batched product.
        Bd = np.concatenate([B, d[:, None]], axis=1)
        S = np.cumsum(P[:hp] @ Bd, axis=0)              # (Hp, nx, nu + 1)
        Psi = P[1:].reshape(hp * nx, nx)
        gamma = S[:, :, :nu].reshape(hp * nx, nu)
        D = S[:, :, nu].reshape(hp * nx)
        Spad = np.concatenate([np.zeros((1, nx, nu)), S[:, :, :nu]], axis=0)
        Theta = Spad[self._theta_index]                 # (Hp, Hu, nx, nu)
        Theta = Theta.transpose(0, 2, 1, 3).reshape(hp * nx, hu * nu)
        return Prediction(Psi, gamma, D, Theta)


def input_integrator(hu: int, nu: int) -> np.ndarray:
    """Block lower-triangular ones: absolute inputs ``u_{k+j} = u_{k-1} + (this @ dU)_j``."""
    return np.kron(np.tril(np.ones((hu, hu))), np.eye(nu))



class AbsolutePrediction(NamedTuple):
    """Prediction ``Y = free + Theta_U U`` in the absolute inputs, row blocks k+1..k+Hp."""

    free: np.ndarray     # (Hp nx,) states with U = 0: A^{j+1} x + sum_{l<=j} A^l d
    Theta: np.ndarray    # (Hp nx, Hu nu) Theta_U


class PreparedPrediction(NamedTuple):
    """The part of an :class:`AbsolutePrediction` that depends on A and B only."""

    Psi: np.ndarray      # (Hp nx, nx) A^1 .. A^Hp stacked
    Sigma: np.ndarray    # (Hp nx, nx) sum_{l<=j} A^l, j = 0..Hp-1, stacked
    Theta: np.ndarray    # (Hp nx, Hu nu) Theta_U


class AbsoluteInputPredictor:
    """Condensed prediction in absolute inputs ``U = (u_k, ..., u_{k+Hu-1})``, held after Hu.

    Block (j, i) of Theta_U is the impulse response ``A^{j-i} B`` (j >= i) for i < Hu - 1 and
    the step response ``S_{j-Hu+1} = sum_{l <= j-Hu+1} A^l B`` for the held last input, so
    Theta_U is one gather from a table of both; the powers of A only ever act on the
    columns [B d x] (repeated doubling, about log2(Hp) batched products).

    Args:
        nx, nu: state and input dimensions.
        hp: prediction horizon (steps), >= 1.
        hu: control horizon (steps), 1 <= hu <= hp.

    """

    def __init__(self, nx: int, nu: int, hp: int, hu: int) -> None:
        if not 1 <= hu <= hp:
            raise ValueError(f'need 1 <= Hu <= Hp, got Hp = {hp}, Hu = {hu}')
        self.nx, self.nu, self.hp, self.hu = nx, nu, hp, hu
        # Table rows: 0 = zero block, 1..Hp = G_0..G_{Hp-1}, Hp+1..2Hp = S_0..S_{Hp-1}.
        j = np.arange(hp)[:, None]
        i = np.arange(hu)[None, :]
        blk = np.where(j >= i, j - i + 1, 0)
        blk[:, hu - 1] = np.where(j[:, 0] >= hu - 1, hp + 1 + j[:, 0] - (hu - 1), 0)
        r = np.arange(nx)[None, :, None, None]
        c = np.arange(nu)[None, None, None, :]
        idx = blk[:, None, :, None] * (nx * nu) + r * nu + c      # (Hp, nx, Hu, nu)
        self._index = np.ascontiguousarray(idx.reshape(hp * nx, hu * nu))
        self._table = np.zeros((2 * hp + 1, nx, nu))
        self._gram = np.empty((hp * nu, hp * nu))
        self._gram_masks: dict[float, np.ndarray] = {}

    def build(self, A: np.ndarray, B: np.ndarray, d: np.ndarray,
              x: np.ndarray) -> AbsolutePrediction:
        """Return the prediction from x for x+ = A x + B u + d."""
        nx, nu, hp = self.nx, self.nu, self.hp
        # Z[m] = A^m [B d x], m = 0..Hp.
        Z = np.empty((hp + 1, nx, nu + 2))
        Z[0, :, :nu] = B
        Z[0, :, nu] = d
        Z[0, :, nu + 1] = x
        theta = self._propagate(A, Z)
        free = Z[1:, :, nu + 1] + np.cumsum(Z[:hp, :, nu], axis=0)
        return AbsolutePrediction(free.reshape(hp * nx), theta)

    def _propagate(self, A: np.ndarray, Z: np.ndarray) -> np.ndarray:
        """Fill ``Z[m] = A^m Z[0]`` (m = 0..Hp) in place and the gather table; return Theta_U.

        The first nu columns of ``Z[0]`` must be B.
        """
        nu, hp = self.nu, self.hp
        have, Ak = 1, A
        while have <= hp:
            take = min(have, hp + 1 - have)
            np.matmul(Ak, Z[:take], out=Z[have:have + take])
            have += take
            if have <= hp:
                Ak = Ak @ Ak
        tab = self._table
        tab[1:hp + 1] = Z[:hp, :, :nu]
        if self.hu < hp:
            np.cumsum(Z[:hp, :, :nu], axis=0, out=tab[hp + 1:])
        else:
            # Hu = Hp: the held input's column is only ever S_0 = G_0 (last block row).
            tab[hp + 1] = Z[0, :, :nu]
        return np.take(tab, self._index)

    def build_ahead(self, A: np.ndarray, B: np.ndarray) -> PreparedPrediction:
        """Return what :meth:`build` needs of A and B alone, before x and d are known.

        ``free = Psi @ x + Sigma @ d`` is then the free response of :meth:`build` for any x
        and d (two (Hp nx, nx) products after the sample instead of the powers of A), and
        ``Theta`` is its Theta_U; the gather table is left as :meth:`build` leaves it, so
        :meth:`weighted_gram` may follow.
        """
        nx, nu, hp = self.nx, self.nu, self.hp
        # Z[m] = A^m [B I], m = 0..Hp.
        Z = np.empty((hp + 1, nx, nu + nx))
        Z[0, :, :nu] = B
        Z[0, :, nu:] = np.eye(nx)
        theta = self._propagate(A, Z)
        Psi = np.ascontiguousarray(Z[1:, :, nu:]).reshape(hp * nx, nx)
        Sigma = np.cumsum(Z[:hp, :, nu:], axis=0).reshape(hp * nx, nx)
        return PreparedPrediction(Psi, Sigma, theta)

    def weighted_gram(self, theta: np.ndarray, sqrt_q: np.ndarray,
                      scale: float = 1.0) -> np.ndarray:
        """Return ``scale * Theta_U' Q Theta_U`` of the last :meth:`build` (Theta_U: ``theta``).

        ``sqrt_q`` (nx,) is the square root of Q's diagonal, the same at every step; ``scale``
        a power of two keeps the result bitwise that of scaling afterwards. With Hu = Hp,
        Theta_U is block lower-triangular Toeplitz, so block (i, k) is
        ``sum_{j >= max(i, k)} G_{j-i}' Q G_{j-k}``: the sum along its block diagonal, from
        (i, k) on, of ``V = Gr' Q Gr`` (Gr: the impulse responses in reverse order). One
        (nx x Hp nu) Gram product and log2(Hp) shifted additions replace the
        (Hp nx x Hp nu) product.

        The additions run on the upper triangle of V only, as flat contiguous slices: in a
        row-major (N x N) array the shift by (s, s) is the offset s (N + 1), and the entries
        it reads past the last column are strictly lower ones, kept zero. Row-by-row 2-D
        slices cost 2.5x as much (6.6 vs 2.5 us per pass at N = 80). The diagonal is halved
        beforehand, so ``U + U'`` is the symmetric result.
        """
        nx, nu, hp = self.nx, self.nu, self.hp
        if self.hu != hp:
            W = theta * np.tile(sqrt_q, hp)[:, None]
            H = W.T @ W
            return H * scale if scale != 1.0 else H
        n = hp * nu
        mask = self._gram_masks.get(scale)
        if mask is None:
            mask = np.triu(np.full((n, n), float(scale)), 1)
            mask[np.diag_indices(n)] = 0.5 * scale
            self._gram_masks[scale] = mask
        G = self._table[1:hp + 1]
        Gr = (G[::-1] * sqrt_q[None, :, None]).transpose(1, 0, 2).reshape(nx, n)
        V = self._gram
        np.matmul(Gr.T, Gr, out=V)
        V *= mask
        flat = V.reshape(-1)
        s = nu
        while s < n:
            o = s * (n + 1)
            flat[:n * n - o] += flat[o:]
            s *= 2
        return V + V.T
