# SPDX-License-Identifier: Apache-2.0
"""Grey-box identification of the rig's parameters from what a rig records (issue 16).

The measurements are the end-effector encoder ``theta_m``, the motor encoders ``rho_m``, the
load cells ``tau_m`` and the motor velocity commands ``cmd`` (pulley rad/s), one row per
sample. The sensor models are

* ``theta_m = theta + e``                        (encoder zero offset e),
* ``rho_m,i = rho_i + c_i``                      (cable zero offsets c_i, 0 when homed),
* ``tau_m,i = g_i tau_i + o_i``                  (load-cell gain and offset),

and the mechanism obeys eq. (2) ``tau_i = k dl_i``, the bar dynamics (8)
``J theta_ddot = L (sin(theta/2) tau_1 - cos(theta/2) tau_2) - c_j theta_dot`` and the motor
equation (9) with the drive's PI velocity loop, ``I_m alpha_ddot = C - C_v alpha_dot -
R tau - C_c tanh(alpha_dot / v_s)``, ``C = kp (cmd - alpha_dot) + z``, ``z_dot = ki (cmd -
alpha_dot)``. doc/identification.md derives which combinations each block determines:

* **bar block** (output error, the measured cables drive the bar model): ``k / J``,
  ``c_j / J``, ``c_i``, ``e`` and, from the load cells against the elongations, ``G_i = g_i k``
  and ``o_i``;
* **motor block** (linear in its coefficients for fixed I_m, C_v): with the drive's gains kp,
  ki in N m units, ``I_m``, ``C_v``, ``C_c,i`` and ``R / g_i`` (the drive's integrator holds
  ``R tau``: it weighs the cable);
* the absolute scale (one factor on every force) comes only from an **anchor**: the drive's
  gains (``drive``), the load cells' calibration (``load-cells``: g_1 g_2 = 1) or the bars'
  weighed mass (``mass``).

Plain numpy/scipy; no ROS. :mod:`tensegrity_mpc.identification.identify` is the CLI and the report.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
import math
from typing import Any

import numpy as np
import scipy.optimize
import scipy.signal

from tensegrity_mpc import model as M

SQRT2 = math.sqrt(2.0)
ANCHORS = ('drive', 'load-cells', 'mass')
CONFIDENCE = 0.95
_Z95 = 1.959963984540054


class IdentificationError(ValueError):
    """The data cannot support the fit (too short, slack cables, nothing excited, ...)."""


@dataclass(frozen=True)
class Record:
    """Measured time series of one run, sampled at ``ts`` (SI units)."""

    name: str
    ts: float
    t: np.ndarray          # (n,) s
    theta: np.ndarray      # (n,) rad, encoder
    rho: np.ndarray        # (n, 2) m, motor encoders
    tau: np.ndarray        # (n, 2) N, load cells
    cmd: np.ndarray        # (n, 2) pulley rad/s, command computed from sample k (held after)
    valid: np.ndarray | None = None   # (n,) rows measured (False: a sample the recorder lost,
    #                                   its inputs interpolated, left out of every residual)
    breaks: np.ndarray | None = None  # (n,) True: a stall ended here (no command reached the
    #                                   drive for a while): the motor block starts a new window

    def __post_init__(self) -> None:
        n = self.t.shape[0]
        if self.valid is None:
            object.__setattr__(self, 'valid', np.ones(n, dtype=bool))
        if self.breaks is None:
            object.__setattr__(self, 'breaks', np.zeros(n, dtype=bool))
        for name, a, shape in (('theta', self.theta, (n,)), ('rho', self.rho, (n, 2)),
                               ('tau', self.tau, (n, 2)), ('cmd', self.cmd, (n, 2))):
            if a.shape != shape:
                raise IdentificationError(f'{self.name}: {name} has shape {a.shape}, '
                                          f'expected {shape}')

    def __len__(self) -> int:
        return int(self.t.shape[0])

    def part(self, lo: int, hi: int, name: str | None = None) -> Record:
        """Rows lo..hi-1 as a record of their own (time kept)."""
        return Record(name or self.name, self.ts, self.t[lo:hi], self.theta[lo:hi],
                      self.rho[lo:hi], self.tau[lo:hi], self.cmd[lo:hi], self.valid[lo:hi],
                      self.breaks[lo:hi])

    @classmethod
    def from_runlog(cls, log: Any, name: str | None = None) -> Record:
        """Take only the measured series of a RunLog (never its simulator-only columns)."""
        d = log.data
        rec = cls(name or log.experiment, float(log.sample_time),
                  np.asarray(d['t'], float), np.asarray(d['theta_meas'], float),
                  np.asarray(d['rho_meas'], float), np.asarray(d['tau_meas'], float),
                  np.asarray(d['motor_vel_cmd'], float))
        return rec.clean()

    def clean(self) -> Record:
        """Drop rows with NaN in any measured series (a lost sample, a missing command)."""
        ok = (np.isfinite(self.t) & np.isfinite(self.theta) & np.all(np.isfinite(self.rho), 1)
              & np.all(np.isfinite(self.tau), 1))
        cmd = np.where(np.isfinite(self.cmd), self.cmd, 0.0)
        if np.all(ok):
            return Record(self.name, self.ts, self.t, self.theta, self.rho, self.tau, cmd)
        first_bad = int(np.argmin(ok))
        # keep the longest clean prefix: the models integrate over time and cannot jump gaps
        return Record(self.name, self.ts, self.t[:first_bad], self.theta[:first_bad],
                      self.rho[:first_bad], self.tau[:first_bad], cmd[:first_bad])


@dataclass(frozen=True)
class Known:
    """What the fit takes as known: geometry, sensors, the drive, and the scale anchor."""

    L: float
    R: float
    encoder_step: float          # rad per encoder count
    motor_step: float            # rad (pulley) per motor encoder count
    friction_velocity: float     # tanh width of the Coulomb friction (pulley rad/s)
    anchor: str = 'drive'
    drive_kp: float | None = None    # N m s/rad at the pulley (anchor drive)
    drive_ki: float | None = None    # N m/rad at the pulley (anchor drive)
    bandwidth: float = 400.0         # drive loop shape kp / I_m (anchors other than drive)
    command_step: float = 0.0        # pulley rad/s per drive velocity unit (0: as sent)
    integral_corner: float = 100.0   # ki / kp
    mass: float | None = None        # kg, one bar (anchor mass)

    def __post_init__(self) -> None:
        if self.anchor not in ANCHORS:
            raise ValueError(f'anchor must be one of {list(ANCHORS)}, got {self.anchor!r}')
        if self.anchor == 'drive' and not (self.drive_kp and self.drive_ki
                                           and self.drive_kp > 0 and self.drive_ki > 0):
            raise ValueError('anchor drive needs the drive gains kp > 0 (N m s/rad) and '
                             'ki > 0 (N m/rad) at the pulley')
        if self.anchor == 'mass' and not (self.mass and self.mass > 0):
            raise ValueError('anchor mass needs the weighed mass of one bar (kg) > 0')


@dataclass
class Estimate:
    """One identified value with its confidence interval."""

    name: str
    value: float
    lo: float
    hi: float
    unit: str
    excited: bool = True
    note: str = ''

    @property
    def rel_halfwidth(self) -> float:
        """Half the interval's width over the value (inf at 0)."""
        return 0.5 * (self.hi - self.lo) / abs(self.value) if self.value else math.inf


@dataclass
class FitResult:
    """Everything the fit found, plus what the report and the parameter file need."""

    estimates: dict[str, Estimate]
    warnings: list[str] = field(default_factory=list)
    bar: dict[str, Any] = field(default_factory=dict)
    motor: dict[str, Any] = field(default_factory=dict)

    def value(self, name: str) -> float:
        """Return the point estimate of one parameter."""
        return self.estimates[name].value


# --- statistics ------------------------------------------------------------------------------

def _integrated_autocorrelation(r: np.ndarray, max_lag: int = 400) -> float:
    """1 + 2 sum of the residual autocorrelation up to its first drop below 0.05."""
    r = np.asarray(r, float)
    r = r - r.mean()
    n = r.size
    if n < 10 or not np.any(r):
        return 1.0
    f = np.fft.rfft(r, 2 * n)
    ac = np.fft.irfft(f * np.conj(f))[:min(max_lag, n // 4)]
    ac = ac / ac[0]
    total = 1.0
    for v in ac[1:]:
        if v < 0.05:
            break
        total += 2.0 * v
    return float(total)


def _covariance(jac: np.ndarray, resid_groups: list[np.ndarray], extra_dof: int = 0,
                ) -> np.ndarray:
    """Parameter covariance of a weighted LS, inflated by the residuals' correlation time.

    The residuals are already divided by their assumed standard deviation; the scale comes
    from their mean square (so a wrong assumed sigma does not change the interval).
    """
    r = np.concatenate(resid_groups)
    dof = max(r.size - jac.shape[1] - extra_dof, 1)
    s2 = float(r @ r) / dof
    tau = max(_integrated_autocorrelation(g) for g in resid_groups if g.size)
    jtj = jac.T @ jac
    cov = np.linalg.pinv(jtj) * s2 * tau
    return cov


# --- bar block -------------------------------------------------------------------------------

def _equilibrium(L: float, r1: float, r2: float) -> float:
    return 2.0 * math.atan2(L * SQRT2 - r2, L * SQRT2 - r1)


def simulate_bar(rec: Record, L: float, a: float, b: float, c1: float, c2: float,
                 theta0: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Integrate the bar driven by the measured cables; return (theta (n,), dl (n, 2)).

    ``a = k / J`` (1/(m s^2) per rad... i.e. N/m / kg m^2), ``b = c_j / J`` (1/s); the cables
    enter as ``rho_m - c``. RK4 at the sample period with the cables interpolated linearly;
    starts at rest in equilibrium unless ``theta0`` is given.
    """
    r1 = rec.rho[:, 0] - c1
    r2 = rec.rho[:, 1] - c2
    n = len(r1)
    h = rec.ts
    L2, LS2 = 2.0 * L, L * SQRT2
    # The bar's acceleration is aL (s (r1 + L2 c - LS2) - c (r2 + L2 s - LS2)) - b w with
    # c, s = cos, sin(theta / 2): aL (s u1 - c u2) - b w with u = r - LS2, as s^2 + c^2 = 1
    # cancels the L2 terms. The fits call this ~90 times on ~14000 samples: the loop is kept
    # to scalar arithmetic, the inputs of each stage precomputed.
    aL = a * L
    u1 = (r1 - LS2) * aL
    u2 = (r2 - LS2) * aL
    ua1, ua2 = u1[:-1].tolist(), u2[:-1].tolist()
    um1, um2 = (0.5 * (u1[:-1] + u1[1:])).tolist(), (0.5 * (u2[:-1] + u2[1:])).tolist()
    ub1, ub2 = u1[1:].tolist(), u2[1:].tolist()
    cos, sin = math.cos, math.sin
    th = _equilibrium(L, float(r1[0]), float(r2[0])) if theta0 is None else float(theta0)
    w = 0.0
    out = [0.0] * n
    hh, h6 = 0.5 * h, h / 6.0
    for k in range(n - 1):
        out[k] = th
        x = 0.5 * th
        k1w = sin(x) * ua1[k] - cos(x) * ua2[k] - b * w
        k2t = w + hh * k1w
        x = 0.5 * (th + hh * w)
        s, c = sin(x), cos(x)
        m1, m2 = um1[k], um2[k]
        k2w = s * m1 - c * m2 - b * k2t
        k3t = w + hh * k2w
        x = 0.5 * (th + hh * k2t)
        k3w = sin(x) * m1 - cos(x) * m2 - b * k3t
        k4t = w + h * k3w
        x = 0.5 * (th + h * k3t)
        k4w = sin(x) * ub1[k] - cos(x) * ub2[k] - b * k4t
        th += h6 * (w + 2.0 * (k2t + k3t) + k4t)
        w += h6 * (k1w + 2.0 * (k2w + k3w) + k4w)
    if n:
        out[n - 1] = th
    theta = np.array(out)
    half = 0.5 * theta
    return theta, np.column_stack([r1 + L2 * np.cos(half) - LS2, r2 + L2 * np.sin(half) - LS2])


@dataclass
class _BarSetup:
    recs: list[Record]
    L: float
    sig_theta: float
    sig_tau: float
    skip: int
    a0: float


def _bar_outputs(x: np.ndarray, s: _BarSetup):
    """Simulate theta and the elongations of every record for nonlinear parameters x."""
    a = s.a0 * (1.0 + x[0])
    b, c1, c2 = x[1], x[2] * 1e-3, x[3] * 1e-3
    return [simulate_bar(r, s.L, a, b, c1, c2) for r in s.recs]


def _bar_linear(x: np.ndarray, s: _BarSetup, sims=None):
    """Solve the linear part (G_i, o_i) for nonlinear x; return residual groups and G, o."""
    sims = sims if sims is not None else _bar_outputs(x, s)
    G, o = np.zeros(2), np.zeros(2)
    dls = np.concatenate([dl[s.skip:][r.valid[s.skip:]] for (_, dl), r in zip(sims, s.recs,
                                                                                strict=True)])
    taus = np.concatenate([r.tau[s.skip:][r.valid[s.skip:]] for r in s.recs])
    for i in range(2):
        A = np.column_stack([dls[:, i], np.ones(dls.shape[0])])
        sol, *_ = np.linalg.lstsq(A, taus[:, i], rcond=None)
        G[i], o[i] = sol
    return _bar_linear_fixed(x, s, G, o, sims)


def fit_bar(recs: list[Record], known: Known, nominal: M.MechanismParams,
            skip_s: float = 1.0) -> dict[str, Any]:
    """Fit k/J, c_j/J, the cable and encoder zeros and the load cells' G = g k and o."""
    ts = recs[0].ts
    skip = int(round(skip_s / ts))
    s = _BarSetup(recs, known.L, known.encoder_step / math.sqrt(12.0), 0.03, skip,
                  nominal.k / nominal.J)

    def resid(x):
        groups, _, _ = _bar_linear(x, s)
        return np.concatenate(groups)

    # k/J from a coarse scan first: a few percent off, the free oscillations slip by half
    # a period over a step and least squares would settle in a side minimum.
    x = np.array([0.0, 0.5, 0.0, 0.0, 0.0])
    best = None
    for da in np.linspace(-0.15, 0.15, 31):
        x[0] = da
        cost = float(np.sum(resid(x) ** 2))
        if best is None or cost < best[0]:
            best = (cost, da)
    x[0] = best[1]
    # the load-cell noise level sets the weights: estimate it once from a first fit
    sol = scipy.optimize.least_squares(resid, x, method='lm', x_scale=[0.01, 0.5, 0.1, 0.1, 0.5],
                                       diff_step=1e-5)
    groups, _, _ = _bar_linear(sol.x, s)
    s.sig_tau = float(np.sqrt(np.mean(np.concatenate(groups[1:]) ** 2)) * s.sig_tau) or 0.03
    sol = scipy.optimize.least_squares(resid, sol.x, method='lm',
                                       x_scale=[0.01, 0.5, 0.1, 0.1, 0.5], diff_step=1e-5)
    x = sol.x
    groups, G, o = _bar_linear(x, s)
    # full Jacobian over (x, G, o) for the covariance
    sims = _bar_outputs(x, s)
    full0 = np.concatenate(groups)
    cols = []
    steps = [1e-4, 1e-3, 1e-3, 1e-3, 1e-3]
    for j, hstep in enumerate(steps):
        xp = x.copy()
        xp[j] += hstep
        gp, _, _ = _bar_linear_fixed(xp, s, G, o)
        cols.append((np.concatenate(gp) - full0) / hstep)
    dls = np.concatenate([dl[skip:][r.valid[skip:]] for (_, dl), r in zip(sims, recs,
                                                                          strict=True)])
    n_th = groups[0].size
    for i in range(2):
        colG = np.zeros_like(full0)
        colo = np.zeros_like(full0)
        sl = slice(n_th + i * dls.shape[0], n_th + (i + 1) * dls.shape[0])
        colG[sl] = dls[:, i] / s.sig_tau
        colo[sl] = 1.0 / s.sig_tau
        cols += [colG, colo]
    jac = np.column_stack(cols)
    cov = _covariance(jac, groups)
    names = ['a_rel', 'b', 'c1_mm', 'c2_mm', 'e_mrad', 'G1', 'o1', 'G2', 'o2']
    vec = np.concatenate([x, [G[0], o[0], G[1], o[1]]])
    return {'names': names, 'x': vec, 'cov': cov, 'a0': s.a0, 'sig_tau': s.sig_tau,
            'rms': {'theta_rad': float(np.sqrt(np.mean((groups[0] * s.sig_theta) ** 2))),
                    'tau_n': float(np.sqrt(np.mean((np.concatenate(groups[1:]) * s.sig_tau)
                                                   ** 2)))},
            'sims': sims, 'skip': skip}


def _bar_linear_fixed(x, s, G, o, sims=None):
    sims = sims if sims is not None else _bar_outputs(x, s)
    e = x[4] * 1e-3
    th_res, tau_res = [], [[], []]
    for (th, dl), r in zip(sims, s.recs, strict=True):
        v = r.valid[s.skip:]
        th_res.append(((th[s.skip:] + e - r.theta[s.skip:]) / s.sig_theta)[v])
        for i in range(2):
            tau_res[i].append(((G[i] * dl[s.skip:, i] + o[i] - r.tau[s.skip:, i])
                               / s.sig_tau)[v])
    return [np.concatenate(th_res), np.concatenate(tau_res[0]),
            np.concatenate(tau_res[1])], G, o


# --- motor block -----------------------------------------------------------------------------

_UP = 7   # substeps per sample for the motor model (the drive loop is faster than a sample)


def _discrete(num, den, h):
    b, a, _ = scipy.signal.cont2discrete((num, den), h, method='zoh')
    return np.ravel(b), np.ravel(a)


def _motor_regressors(rec: Record, i: int, I_m: float, C_v: float, kp: float, ki: float,
                      R: float, vs: float, delay: int, inv_g: float = 1.0, cc: float = 0.0,
                      passes: int = 3, cmd_step: float = 0.0,
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Responses of the pulley angle to the command, the load-cell reading and friction.

    Returns ``(y_cmd, y_tau, y_f)`` at the samples, so that the model is
    ``alpha = y_cmd - (1 / g) y_tau - C_c y_f + const`` (``y_tau`` is the response to
    ``R tau_m``). Friction acts on the velocity the motor really has, which friction itself
    slows near a reversal (by ~C_c / kp, as much as the tanh width): the velocity is found by
    ``passes`` fixed-point passes with the current ``inv_g`` and ``cc``.
    """
    h = rec.ts / _UP
    n = len(rec)
    cmd = rec.cmd[:, i]
    if cmd_step > 0.0:
        # the drive gets the command in its velocity unit (an integer): 1 motor rpm is
        # 5.5e-3 rad/s at the pulley, whose rounding error the drive's integrator adds up
        cmd = cmd_step * np.round(cmd / cmd_step)
    up_cmd = np.repeat(cmd, _UP)
    shift = int(round(delay * _UP))     # delay in samples, resolved to substeps
    if shift:
        up_cmd = np.concatenate([np.zeros(shift), up_cmd[:-shift]])
    tt = np.arange(n * _UP) / _UP
    # The filters below hold each substep's input over the substep (ZOH): hold the value at
    # the substep's middle, not at its start, or the load acts half a substep late.
    up_tau = R * np.interp(tt + 0.5 / _UP, np.arange(n), rec.tau[:, i])
    den = [I_m, kp + C_v, ki]
    b_c, a_c = _discrete([kp, ki], np.polymul(den, [1.0, 0.0]), h)
    b_l, a_l = _discrete([1.0], den, h)
    b_w, a_w = _discrete([kp, ki], den, h)
    b_v, a_v = _discrete([1.0, 0.0], den, h)
    y_cmd = scipy.signal.lfilter(b_c, a_c, up_cmd)
    y_tau = scipy.signal.lfilter(b_l, a_l, up_tau)
    w_cmd = scipy.signal.lfilter(b_w, a_w, up_cmd)
    w_load = scipy.signal.lfilter(b_v, a_v, inv_g * up_tau)
    w = w_cmd - w_load

    def friction(w):
        # friction over a substep at the velocity in its middle: evaluated at the substep's
        # start it would act half a substep late, and near a reversal (slope C_c / v_s,
        # ~0.1 N m s/rad, 100 x C_v) that lag reads as inertia: I_m + C_c / v_s * h / 2
        return np.tanh(0.5 * (w + np.append(w[1:], w[-1])) / vs)
    for _ in range(passes if cc else 1):
        w = w_cmd - w_load - cc * scipy.signal.lfilter(b_v, a_v, friction(w))
    y_f = scipy.signal.lfilter(b_l, a_l, friction(w))
    idx = np.arange(n) * _UP          # sample k is at substep k * _UP
    return y_cmd[idx], y_tau[idx], y_f[idx]


def _window_ids(n: int, ts: float, window_s: float) -> np.ndarray:
    return (np.arange(n) * ts // window_s).astype(int)


def _demean(v: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """Subtract the mean of each window (profiles out one constant per window)."""
    cnt = np.bincount(ids)
    if v.ndim == 1:
        return v - (np.bincount(ids, v) / cnt)[ids]
    return v - np.column_stack([np.bincount(ids, v[:, j]) / cnt
                                for j in range(v.shape[1])])[ids]


def _motor_design(recs, i, I_m, C_v, kp, ki, known, delay, skip, window_s, inv_g, cc):
    """Window-demeaned (y, A) of motor i: y = A [1/g, C_c] + residual."""
    ys, As, base = [], [], 0
    for r in recs:
        y_cmd, y_tau, y_f = _motor_regressors(r, i, I_m, C_v, kp, ki, known.R,
                                              known.friction_velocity, delay, inv_g, cc,
                                              cmd_step=known.command_step)
        alpha = r.rho[:, i] / known.R
        # one constant per window: a command the drive never got (a late sample on the
        # graph) shifts its integrator for good; windows keep that from biasing the record
        v = r.valid[skip:]
        # and a new window after each stall: what the drive did then (held the last command,
        # or its watchdog stopped it) is not recorded, and its integrator keeps the difference
        ids = _window_ids(len(r), r.ts, window_s) * (len(r) + 1) + np.cumsum(r.breaks)
        ids = np.unique(ids[skip:][v], return_inverse=True)[1]
        ys.append(_demean((alpha[skip:] - y_cmd[skip:])[v], ids))
        As.append(_demean(np.column_stack([-y_tau[skip:], -y_f[skip:]])[v], ids))
        base += int(ids.max()) + 1
    return np.concatenate(ys), np.concatenate(As), base


def fit_motor(recs: list[Record], known: Known, nominal: M.MechanismParams,
              skip_s: float = 0.5, window_s: float = 6.0) -> dict[str, Any]:
    """Fit I_m, C_v (shared), C_c and 1 / g per motor from the pulley angles.

    With ``known.anchor == 'drive'`` the drive gains are absolute and I_m, C_v come out in
    N m units. Otherwise kp = bandwidth * I_m, ki = integral_corner * kp and the fit runs with
    I_m = 1: it returns C_v / I_m, C_c / I_m and 1 / (g I_m), to be scaled by the anchor.
    """
    ts = recs[0].ts
    skip = int(round(skip_s / ts))
    sig = known.motor_step / math.sqrt(12.0)
    absolute = known.anchor == 'drive'
    state = {'coef': [np.array([1.0, 0.0]), np.array([1.0, 0.0])]}

    def physical(x):
        if absolute:
            I_m, C_v = nominal.I_m * x[0], nominal.C_v * x[1]
            kp = known.drive_kp
            return I_m, C_v, kp, known.drive_ki
        I_m, C_v = 1.0, x[1] * nominal.C_v / nominal.I_m
        kp = known.bandwidth * I_m
        return I_m, C_v, kp, kp * known.integral_corner

    def solve(x, delay, refresh=True):
        I_m, C_v, kp, ki = physical(x)
        res, coefs, designs = [], [], []
        for i in range(2):
            c_prev = state['coef'][i]
            y, A, nwin = _motor_design(recs, i, I_m, C_v, kp, ki, known, delay, skip,
                                       window_s, c_prev[0], c_prev[1])
            c, *_ = np.linalg.lstsq(A, y, rcond=None)
            res.append((y - A @ c) / sig)
            coefs.append(c)
            designs.append((y, A, nwin))
        if refresh:
            state['coef'] = coefs
        return res, coefs, designs

    best = None
    for delay in (0, 1, 2):
        state['coef'] = [np.array([1.0, 0.0]), np.array([1.0, 0.0])]
        for _ in range(2):
            res, _, _ = solve(np.array([1.0, 1.0]), delay)
        cost = float(sum(r @ r for r in res))
        if best is None or cost < best[0]:
            best = (cost, delay)
    # On a rig the drive applies a command a fraction of a sample after it was sent (bus
    # transfer, the drive's own cycle); at the loop's -200 rad/s poles 1 ms is 0.2 rad of
    # phase, which the fit would read as inertia. Refine the delay to substeps (1 ms).
    base = best[1]
    for frac in (-3, -2, -1, 1, 2, 3):
        cand = base + frac / _UP
        if cand < 0.0:
            continue
        state['coef'] = [np.array([1.0, 0.0]), np.array([1.0, 0.0])]
        for _ in range(2):
            res, _, _ = solve(np.array([1.0, 1.0]), cand)
        cost = float(sum(r @ r for r in res))
        if cost < best[0]:
            best = (cost, cand)
    delay = best[1]
    state['coef'] = [np.array([1.0, 0.0]), np.array([1.0, 0.0])]
    solve(np.array([1.0, 1.0]), delay)

    sizes = [g.size for g in solve(np.array([1.0, 1.0]), delay, refresh=False)[0]]

    def guarded(x, pick=None):
        # pick: one motor's residual (None: both)
        size = sum(sizes) if pick is None else sizes[pick]
        if not (x[0] > 0.05 and np.all(np.isfinite(x))):
            return np.full(size, 1e6)     # no inertia: the model has no meaning there
        with np.errstate(all='ignore'):
            try:
                groups = solve(x, delay, refresh=False)[0]
            except np.linalg.LinAlgError:
                return np.full(size, 1e6)
        r = np.concatenate(groups) if pick is None else groups[pick]
        return r if np.all(np.isfinite(r)) else np.full(size, 1e6)

    def resid(x):
        return guarded(x)

    x = np.array([1.0, 1.0])
    for _ in range(3):   # the friction velocity depends on the coefficients: alternate
        sol = scipy.optimize.least_squares(resid, x, method='lm', x_scale=[0.05, 0.2],
                                           diff_step=1e-4)
        x = sol.x
        solve(x, delay)
    res, coefs, designs = solve(x, delay, refresh=False)
    # covariance over (x0, x1, 1/g1, Cc1, 1/g2, Cc2); window constants profiled out
    base = np.concatenate([y - A @ c for (y, A, _), c in zip(designs, coefs, strict=True)])
    cols = []
    for j, hstep in enumerate((1e-3, 1e-2)):
        xp = x.copy()
        xp[j] += hstep
        _, _, dp = solve(xp, delay, refresh=False)
        pert = np.concatenate([y - A @ c for (y, A, _), c in zip(dp, coefs, strict=True)])
        cols.append((pert - base) / hstep / sig)
    n0 = designs[0][0].size
    for i, (_, A, _) in enumerate(designs):
        for j in range(A.shape[1]):
            col = np.zeros(base.size)
            col[slice(0, n0) if i == 0 else slice(n0, base.size)] = A[:, j] / sig
            cols.append(col)
    jac = np.column_stack(cols)
    n_const = sum(d[2] for d in designs)
    cov = _covariance(jac, res, extra_dof=n_const)
    # Both motors obey one model with one I_m and C_v: fitted apart, their spread measures
    # what the model leaves out (friction's shape, the drive's details) beyond the noise.
    split = []
    for i in range(2):
        def resid_i(xi, i=i):
            return guarded(xi, i)
        split.append(scipy.optimize.least_squares(resid_i, x, method='lm', x_scale=[0.05, 0.2],
                                                  diff_step=1e-4).x)
    spread = 0.5 * (split[0] - split[1])
    cov[0, 0] += spread[0] ** 2
    cov[1, 1] += spread[1] ** 2
    vec = np.array([x[0], x[1], coefs[0][0], coefs[0][1], coefs[1][0], coefs[1][1]])
    return {'names': ['I_rel', 'Cv_rel', 'h1', 'Cc1', 'h2', 'Cc2'], 'x': vec, 'cov': cov,
            'delay': round(float(delay), 4), 'absolute': absolute,
            'per_motor': [v.tolist() for v in split],
            'rms_rad': [float(np.sqrt(np.mean((r * sig) ** 2))) for r in res]}


# --- combining the blocks --------------------------------------------------------------------

def _draws(block: dict[str, Any], n: int, rng: np.random.Generator) -> dict[str, np.ndarray]:
    cov = 0.5 * (block['cov'] + block['cov'].T)
    d = rng.multivariate_normal(block['x'], cov, size=n, method='eigh')
    out = {name: d[:, j] for j, name in enumerate(block['names'])}
    for j, name in enumerate(block['names']):
        out[name][0] = block['x'][j]     # draw 0 is the point estimate
    return out


def combine(bar: dict[str, Any], motor: dict[str, Any], known: Known,
            nominal: M.MechanismParams, n_draws: int = 4000, seed: int = 0) -> FitResult:
    """Turn the blocks' coefficients into the physical parameters with 95 % intervals."""
    rng = np.random.default_rng(seed)
    b = _draws(bar, n_draws, rng)
    m = _draws(motor, n_draws, rng)
    L = known.L
    a = bar['a0'] * (1.0 + b['a_rel'])
    G = np.column_stack([b['G1'], b['G2']])
    if motor['absolute']:
        I_m = nominal.I_m * m['I_rel']
        C_v = nominal.C_v * m['Cv_rel']
        g = np.column_stack([1.0 / m['h1'], 1.0 / m['h2']])
        Cc = np.column_stack([m['Cc1'], m['Cc2']])
        kk = G / g
        # the two cables give two estimates of k: weight them by their spread
        v = np.var(kk, axis=0) + 1e-30
        wgt = (1.0 / v) / np.sum(1.0 / v)
        k = kk @ wgt
        g = G / k[:, None]
        J = k / a
    else:
        cv_over_i = m['Cv_rel'] * nominal.C_v / nominal.I_m
        if known.anchor == 'load-cells':
            k = np.sqrt(G[:, 0] * G[:, 1])
            J = k / a
        else:
            J = 5.0 / 3.0 * known.mass * L ** 2 * np.ones_like(a)
            k = a * J
        g = G / k[:, None]
        # 1 / (g I_m) per motor -> I_m; average the two motors' estimates
        im = np.column_stack([1.0 / (g[:, 0] * m['h1']), 1.0 / (g[:, 1] * m['h2'])])
        I_m = im.mean(axis=1)
        C_v = cv_over_i * I_m
        Cc = np.column_stack([m['Cc1'], m['Cc2']]) * I_m[:, None]
    mass = 3.0 * J / (5.0 * L ** 2)
    c_j = b['b'] * J
    values = {
        'k': (k, 'N/m'), 'm': (mass, 'kg'), 'J': (J, 'kg m^2'), 'I_m': (I_m, 'kg m^2'),
        'C_v': (C_v, 'N m s/rad'), 'coulomb_1': (Cc[:, 0], 'N m'),
        'coulomb_2': (Cc[:, 1], 'N m'), 'load_cell_gain_1': (g[:, 0], ''),
        'load_cell_gain_2': (g[:, 1], ''), 'load_cell_offset_1': (b['o1'], 'N'),
        'load_cell_offset_2': (b['o2'], 'N'), 'encoder_offset': (b['e_mrad'] * 1e-3, 'rad'),
        'cable_offset_1': (b['c1_mm'] * 1e-3, 'm'), 'cable_offset_2': (b['c2_mm'] * 1e-3, 'm'),
        'joint_damping': (c_j, 'N m s/rad'),
    }
    q = (1.0 - CONFIDENCE) / 2.0
    est = {}
    for name, (arr, unit) in values.items():
        arr = np.asarray(arr, float)
        lo, hi = np.quantile(arr[1:], [q, 1.0 - q])
        est[name] = Estimate(name, float(arr[0]), float(lo), float(hi), unit)
    res = FitResult(est, bar=bar, motor=motor)
    _excitation_warnings(res, known)
    return res


# What "excited" means: the 95 % interval narrower than this share of the value (or, for the
# offsets, than this many units). Wider: the data did not pin the parameter down.
EXCITED_REL = {'k': 0.02, 'm': 0.05, 'J': 0.05, 'I_m': 0.05, 'C_v': 0.3, 'coulomb_1': 0.5,
               'coulomb_2': 0.5, 'load_cell_gain_1': 0.005, 'load_cell_gain_2': 0.005,
               'joint_damping': 0.5}
EXCITED_ABS = {'load_cell_offset_1': 0.03, 'load_cell_offset_2': 0.03,
               'encoder_offset': math.radians(0.1), 'cable_offset_1': 1e-4,
               'cable_offset_2': 1e-4}


def _excitation_warnings(res: FitResult, known: Known) -> None:
    for name, e in res.estimates.items():
        half = 0.5 * (e.hi - e.lo)
        if name in EXCITED_REL:
            bad = not math.isfinite(e.rel_halfwidth) or e.rel_halfwidth > EXCITED_REL[name]
            what = f'+-{100 * e.rel_halfwidth:.2g} %'
            limit = f'{100 * EXCITED_REL[name]:g} %'
        elif name in EXCITED_ABS:
            bad = not math.isfinite(half) or half > EXCITED_ABS[name]
            what, limit = f'+-{half:.3g} {e.unit}', f'{EXCITED_ABS[name]:.3g} {e.unit}'
        else:
            continue
        if bad:
            e.excited = False
            res.warnings.append(f'{name}: not excited by these data (95 % interval {what}, '
                                f'wider than {limit}); add excitation or keep the nominal value')


def identify(records: list[Record], known: Known, nominal: M.MechanismParams) -> FitResult:
    """Fit every block on ``records`` and combine them."""
    if not records:
        raise IdentificationError('no data to fit')
    for r in records:
        if len(r) < int(10.0 / r.ts):
            raise IdentificationError(f'{r.name}: {len(r) * r.ts:.1f} s of clean data; the fit '
                                      'needs at least 10 s')
        if np.any(r.tau[r.valid] < 0.5):
            raise IdentificationError(f'{r.name}: a load cell reads below 0.5 N (slack cable); '
                                      'the models hold for taut cables only')
    bar = fit_bar(records, known, nominal)
    motor = fit_motor(model_tension_records(records, bar), known, nominal)
    res = combine(bar, motor, known, nominal)
    _motor_misfit(res, known)
    return res


MOTOR_MISFIT = 1.5   # pulley residual / encoder quantisation above which the model is wrong


def _motor_misfit(res: FitResult, known: Known) -> None:
    """Withdraw what rests on the motor block when its residual is well above quantisation.

    The motor block's intervals assume the model is right and the residual is the encoder's
    quantisation; a residual of twice that (e.g. a drive that applies commands at times the
    bag does not show) means a structural error the intervals do not contain, and the scale
    (k, J, m with the drive anchor), I_m, C_v and the gains would be wrong with narrow
    intervals. They are marked not excited, with the reason, and stay out of the file.
    """
    q = known.motor_step / math.sqrt(12.0)
    worst = max(res.motor.get('rms_rad', [0.0]))
    if worst <= MOTOR_MISFIT * q:
        return
    names = ['I_m', 'C_v', 'load_cell_gain_1', 'load_cell_gain_2', 'coulomb_1', 'coulomb_2']
    if known.anchor == 'drive':
        names += ['k', 'J', 'm']
    for name in names:
        res.estimates[name].excited = False
    res.warnings.append(
        f'motor model misfit: pulley residual {math.degrees(worst):.4f} deg rms, '
        f'{worst / q:.1f} x the encoder quantisation (the model leaves something out: the '
        "drive's command timing, saturation, ...); " + ', '.join(names)
        + ' rest on it and are left out of the parameter file')


def model_tension_records(records: list[Record], bar: dict[str, Any]) -> list[Record]:
    """Return the records with the load cells replaced by the bar model's readings G dl + o.

    The motor block regresses the pulley angle on the load; the load cells' noise in that
    regressor would bias 1 / g towards zero (errors in variables, ~1 % here), the bar
    model's reading is free of it and as accurate (its residual is the cells' noise).
    """
    G = bar['x'][[5, 7]]
    o = bar['x'][[6, 8]]
    return [dataclasses.replace(r, tau=G * dl + o)
            for r, (_, dl) in zip(records, bar['sims'], strict=True)]
