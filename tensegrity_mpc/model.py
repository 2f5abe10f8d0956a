# SPDX-License-Identifier: Apache-2.0
"""Static, stiffness and dynamic model of the planar tensegrity mechanism (paper section 2).

State ``x = [rho1, rho2, theta, rho1_dot, rho2_dot, theta_dot]`` (m, m, rad, m/s, m/s, rad/s),
input ``u = [C1, C2]`` motor torques (N m). All functions are plain numpy and are shared by
the controller and the simulated plant; the plant adds what this model lacks (slack cables,
friction, drive loop, sensors).

Corrections to the printed paper (derived in ../shared/paper/NOTES.md, checked in tests):
eq. (10) multiplies the mass matrix by the *accelerations* and its viscous term is
``C_v * rho_dot``; in eq. (14) ``d_c[3], d_c[4]`` are ``-R^2 f3 / I_m`` and ``-R^2 f4 / I_m``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
import math
from typing import Any, NamedTuple

import numpy as np
import scipy.linalg

SQRT2 = math.sqrt(2.0)
NX = 6
NU = 2


class ConfigError(ValueError):
    """A configuration value is missing, of the wrong type or out of range."""


def _finite_positive(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ConfigError(f'{name} must be a number, got {value!r} ({type(value).__name__})')
    value = float(value)
    if not math.isfinite(value) or value <= 0.0:
        raise ConfigError(f'{name} must be finite and > 0, got {value!r}')
    return value


@dataclass(frozen=True)
class MechanismParams:
    """Physical parameters of the mechanism, SI units, validated on construction.

    The defaults are assumptions (the paper gives none of them); see config/mechanism.yaml.
    """

    L: float = 0.05       # bar length (m)
    k: float = 480.0      # spring stiffness (N/m)
    m: float = 0.1        # mass of one bar (kg)
    R: float = 0.01       # pulley radius (m)
    I_m: float = 3.6e-4   # motor + pulley inertia (kg m^2)
    C_v: float = 1.0e-3   # motor viscous coefficient (N m s/rad)

    def __post_init__(self) -> None:
        for f in fields(self):
            object.__setattr__(self, f.name,
                               _finite_positive(f'mechanism.{f.name}', getattr(self, f.name)))

    @property
    def J(self) -> float:  # noqa: N802 - the paper's symbol
        """Moment of inertia of the parallelogram about its pivot, 5/3 m L^2 (kg m^2)."""
        return 5.0 / 3.0 * self.m * self.L ** 2

    @classmethod
    def from_dict(cls, values: Mapping[str, Any]) -> MechanismParams:
        """Build from a mapping (e.g. the ``mechanism`` section of a parameter file)."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError(f'unknown mechanism parameter(s) {unknown}; known: {sorted(known)}')
        return cls(**dict(values))

    def to_dict(self) -> dict[str, float]:
        """Return the parameters as a plain dict (for reports and bag metadata)."""
        return asdict(self)

    def scaled(self, **factors: float) -> MechanismParams:
        """Return a copy with some parameters multiplied by the given factors."""
        d = self.to_dict()
        for name, factor in factors.items():
            if name not in d:
                raise ConfigError(f'unknown mechanism parameter {name!r}')
            d[name] *= factor
        return MechanismParams(**d)


@dataclass(frozen=True)
class TensionLimits:
    """Cable tension limits (N)."""

    tau_min: float = 4.0
    tau_max: float = 10.0

    def __post_init__(self) -> None:
        lo = _finite_positive('limits.tau_min', self.tau_min)
        hi = _finite_positive('limits.tau_max', self.tau_max)
        if lo >= hi:
            raise ConfigError(f'limits.tau_min ({lo}) must be < limits.tau_max ({hi})')
        object.__setattr__(self, 'tau_min', lo)
        object.__setattr__(self, 'tau_max', hi)


# --- static model, eq. (1)-(5) -------------------------------------------------------------

def cable_elongations(p: MechanismParams, rho: np.ndarray, theta: float) -> np.ndarray:
    """Spring elongations dl_i (m) of eq. (2); negative means the cable would be slack."""
    h = 0.5 * theta
    return np.array([rho[0] + 2.0 * p.L * math.cos(h) - p.L * SQRT2,
                     rho[1] + 2.0 * p.L * math.sin(h) - p.L * SQRT2])


def cable_tensions(p: MechanismParams, rho: np.ndarray, theta: float,
                   slack: bool = False) -> np.ndarray:
    """Cable tensions tau_i = k dl_i (N), eq. (2).

    With ``slack=True`` a cable that would be compressed carries zero tension, as in the real
    mechanism; the MPC's model (``slack=False``) ignores that, as the paper does.
    """
    tau = p.k * cable_elongations(p, rho, theta)
    return np.maximum(tau, 0.0) if slack else tau


def potential_energy(p: MechanismParams, rho: np.ndarray, theta: float,
                     slack: bool = False) -> float:
    """Elastic energy of the two springs (J), eq. (3)."""
    dl = cable_elongations(p, rho, theta)
    if slack:
        dl = np.maximum(dl, 0.0)
    return 0.5 * p.k * float(dl @ dl)


def wrench_matrix(p: MechanismParams, theta: float) -> np.ndarray:
    """W of eq. (1), so that the cable torque on the end effector is Gamma = W tau (N m)."""
    h = 0.5 * theta
    return np.array([p.L * math.sin(h), -p.L * math.cos(h)])


def cable_torque(p: MechanismParams, tau: np.ndarray, theta: float) -> float:
    """Torque of the cables on the end effector, Gamma = W tau = -dU/dtheta (N m)."""
    return float(wrench_matrix(p, theta) @ tau)


def equilibrium_angle(p: MechanismParams, rho: np.ndarray) -> float:
    """Equilibrium orientation (rad) for cable displacements rho, eq. (4)."""
    return 2.0 * math.atan2(p.L * SQRT2 - rho[1], p.L * SQRT2 - rho[0])


def angular_stiffness(p: MechanismParams, theta: float, tau: np.ndarray) -> float:
    """Angular stiffness K_theta = d2U/dtheta2 (N m/rad) at tensions tau, eq. (5)."""
    h = 0.5 * theta
    return p.k * p.L ** 2 - 0.5 * p.L * (math.cos(h) * tau[0] + math.sin(h) * tau[1])


def feasible_angle_range(limits: TensionLimits) -> tuple[float, float]:
    """Angles (rad) at which a static equilibrium with tensions inside the limits exists.

    At equilibrium tau2 / tau1 = tan(theta / 2), so tan(theta / 2) must lie in
    [tau_min / tau_max, tau_max / tau_min].
    """
    r = limits.tau_min / limits.tau_max
    return 2.0 * math.atan(r), 2.0 * math.atan(1.0 / r)


# --- tension distribution, eq. (21)-(22) ----------------------------------------------------

class LambdaBounds(NamedTuple):
    """Admissible range of the null-space coordinate lambda at one angle."""

    lam_min: float  # lowest pretension inside the limits
    lam_max: float  # highest pretension inside the limits


def null_space(p: MechanismParams, theta: float) -> np.ndarray:
    """Basis N of the null space of W, oriented so that tau = N lambda with lambda >= 0.

    The paper prints N = -L [cos(theta/2), sin(theta/2)], for which lambda <= 0 and its
    'lambda_max' (highest tension) can only mean the largest magnitude. We flip the sign so that
    lambda_min / lambda_max are the lowest / highest pretension and |tau| = L lambda.
    """
    h = 0.5 * theta
    return np.array([p.L * math.cos(h), p.L * math.sin(h)])


def lambda_bounds(p: MechanismParams, theta: float, limits: TensionLimits) -> LambdaBounds:
    """Bounds of lambda such that tau_min <= N lambda <= tau_max (eq. 22) at equilibrium.

    Raises ValueError when no equilibrium inside the limits exists at this angle.
    """
    n = null_space(p, theta)
    if np.any(n <= 0.0):
        raise ValueError(f'theta = {math.degrees(theta):.2f} deg is outside (0, 180) deg')
    lo = float(np.max(limits.tau_min / n))
    hi = float(np.min(limits.tau_max / n))
    if lo > hi:
        a, b = (math.degrees(v) for v in feasible_angle_range(limits))
        raise ValueError(
            f'no tensions in [{limits.tau_min}, {limits.tau_max}] N hold theta = '
            f'{math.degrees(theta):.2f} deg in equilibrium (feasible: {a:.2f} to {b:.2f} deg)')
    return LambdaBounds(lo, hi)


def tensions_for_lambda(p: MechanismParams, theta: float, lam: float) -> np.ndarray:
    """Equilibrium tensions tau = N lambda (N) at angle theta, eq. (21) with Gamma = 0."""
    return null_space(p, theta) * lam


def rho_for_tensions(p: MechanismParams, theta: float, tau: np.ndarray) -> np.ndarray:
    """Cable displacements rho (m) that produce tensions tau at angle theta (inverse of eq. 2)."""
    h = 0.5 * theta
    return np.array([tau[0] / p.k - 2.0 * p.L * math.cos(h) + p.L * SQRT2,
                     tau[1] / p.k - 2.0 * p.L * math.sin(h) + p.L * SQRT2])


# --- dynamics, eq. (8)-(10) -----------------------------------------------------------------

def dynamics(p: MechanismParams, x: np.ndarray, u: np.ndarray, gamma_ext: float = 0.0,
             slack: bool = False) -> np.ndarray:
    """Nonlinear right-hand side dx/dt of eq. (8)-(10) with motor torques u (N m).

    ``R C_i = I_m rho_i_ddot + C_v rho_i_dot + R^2 tau_i`` (eq. 9 times R) and
    ``J theta_ddot = Gamma + Gamma_ext``.
    """
    tau = cable_tensions(p, x[:2], x[2], slack=slack)
    gamma = cable_torque(p, tau, x[2])
    rho_dd = (p.R * np.asarray(u, dtype=float) - p.C_v * x[3:5] - p.R ** 2 * tau) / p.I_m
    return np.array([x[3], x[4], x[5], rho_dd[0], rho_dd[1], (gamma + gamma_ext) / p.J])


def linearization_coefficients(p: MechanismParams, x0: np.ndarray) -> np.ndarray:
    """Return the paper's f1..f6 of eq. (11)-(12) at x0 as an array f[0..5]."""
    rho10, rho20, th0 = float(x0[0]), float(x0[1]), float(x0[2])
    h = 0.5 * th0
    f1 = p.k * p.L * math.sin(h)
    f2 = p.k * p.L * math.cos(h)
    f3 = 2.0 * f2 + f1 * th0 - p.k * p.L * SQRT2
    f4 = 2.0 * f1 - f2 * th0 - p.k * p.L * SQRT2
    g = p.L * SQRT2 / 2.0 * (f1 + f2) - (f1 * rho20 / 2.0 + f2 * rho10 / 2.0)
    f5 = -g
    f6 = p.L * SQRT2 * (f2 - f1) + g * th0
    return np.array([f1, f2, f3, f4, f5, f6])


def linearize(p: MechanismParams, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Continuous-time affine model dx/dt = A_c x + B_c u + d_c about x0, eq. (13)-(14).

    Uses the corrected signs of d_c (see the module docstring): A_c x0 + B_c u0 + d_c equals
    ``dynamics(p, x0, u0)`` for any u0.
    """
    f1, f2, f3, f4, f5, f6 = linearization_coefficients(p, x0)
    a = p.R ** 2 / p.I_m
    inv_j = 1.0 / p.J
    A = np.zeros((NX, NX))
    A[0, 3] = A[1, 4] = A[2, 5] = 1.0
    A[3, 0] = -p.k * a
    A[3, 2] = a * f1
    A[3, 3] = -p.C_v / p.I_m
    A[4, 1] = -p.k * a
    A[4, 2] = -a * f2
    A[4, 4] = -p.C_v / p.I_m
    A[5, 0] = f1 * inv_j
    A[5, 1] = -f2 * inv_j
    A[5, 2] = f5 * inv_j
    B = np.zeros((NX, NU))
    B[3, 0] = B[4, 1] = p.R / p.I_m
    d = np.array([0.0, 0.0, 0.0, -a * f3, -a * f4, f6 * inv_j])
    return A, B, d


def discretize(A_c: np.ndarray, B_c: np.ndarray, d_c: np.ndarray,  # noqa: N803
               ts: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of dx/dt = A_c x + B_c u + d_c at period ts (s).

    The affine term is treated as a constant input, so x+ = A x + B u + d holds exactly for
    the linear model with u held over the period.
    """
    n, m = B_c.shape
    M = np.zeros((n + m + 1, n + m + 1))
    M[:n, :n] = A_c
    M[:n, n:n + m] = B_c
    M[:n, n + m] = d_c
    E = scipy.linalg.expm(M * ts)
    return E[:n, :n], E[:n, n:n + m], E[:n, n + m]
