# SPDX-License-Identifier: Apache-2.0
"""Reference trajectories and the MPC's desired-state preview.

:class:`ReferenceTrajectory` holds what one ``trajectory_msgs/JointTrajectory`` carries (any
subset of the joints ``theta``, ``cable_1``, ``cable_2``, times since its start) and samples it
the same way the nodes do: linear interpolation in time, the first point before the start and
the last point held after the end.

:class:`StateReferenceBuilder` turns it into the desired states ``x^d_{k+1..k+Hp}`` of eq. (16).
With only ``theta`` given (tracking), the cable references come from the null-space tension
distribution (21)-(22) at a nominal pretension; with ``cable_1``/``cable_2`` given (stiffness
modulation), the cable trajectory is used as is.

Infeasible references (what the tension limits cannot hold):

* an angle-only reference outside the feasible angle range is **clamped** sample by sample
  to the range edge and counted (``clamped_total``): its cables follow from the clamped angle,
  so the preview stays an equilibrium the limits allow;
* a reference that carries cable positions is **refused** as a whole when one of its points
  is infeasible (:meth:`StateReferenceBuilder.check_reference`: the angle, given or the one
  the cables hold by eq. 4, outside the feasible range, or the tensions the cables imply
  outside the limits). The cables fix both the angle and the pretension, so there is no
  single nearest feasible point to clamp to; the node drops the reference (counted, throttled
  warning) and keeps the previous one. Between feasible points the angle stays feasible (the
  range is a convex cone of cable positions); should a caller build a preview of an unchecked
  cable reference, samples whose angle is clamped get the cables of the clamped angle (the
  pretension the given cables imply, clipped into the band) and are counted, so the preview
  is never an angle with the cables of another.
"""

from __future__ import annotations

from collections.abc import Sequence
import math
from typing import NamedTuple

import numpy as np

from tensegrity_mpc import model as M

JOINT_NAMES = ('theta', 'cable_1', 'cable_2')
# Default pretension |tau| (N): K_theta = 0.985 N m/rad at 70 deg, the start of the paper's
# stiffness experiment (Fig. 4), and well inside [4, 10] N over most of the workspace.
DEFAULT_PRETENSION = 8.6


class ReferenceTrajectory:
    """A time-parameterised joint trajectory, sampled like ``trajectory_msgs/JointTrajectory``.

    Args:
        times: (n,) strictly increasing times since the trajectory start (s).
        joint_names: subset of ``theta``, ``cable_1``, ``cable_2``, any order, no repeats.
        positions: (n, len(joint_names)) positions (rad for theta, m for the cables).
        velocities: optional (n, len(joint_names)) velocities (rad/s, m/s).

    Raises:
        ValueError: on unknown or repeated names, shape mismatches, non-finite values or
            times that are not strictly increasing.

    """

    def __init__(self, times: Sequence[float] | np.ndarray, joint_names: Sequence[str],
                 positions: Sequence[Sequence[float]] | np.ndarray,
                 velocities: Sequence[Sequence[float]] | np.ndarray | None = None) -> None:
        names = tuple(str(n) for n in joint_names)
        unknown = [n for n in names if n not in JOINT_NAMES]
        if unknown:
            raise ValueError(f'unknown joint name(s) {unknown}; known: {list(JOINT_NAMES)}')
        if len(set(names)) != len(names):
            raise ValueError(f'repeated joint names in {list(names)}')
        if not names:
            raise ValueError('a reference needs at least one joint name')
        t = np.asarray(times, dtype=float).reshape(-1)
        if t.size == 0:
            raise ValueError('a reference needs at least one point')
        if not np.all(np.isfinite(t)):
            raise ValueError('reference times must be finite')
        if t.size > 1 and np.any(np.diff(t) <= 0.0):
            i = int(np.argmax(np.diff(t) <= 0.0))
            raise ValueError(f'reference times must be strictly increasing: '
                             f't[{i}] = {t[i]!r}, t[{i + 1}] = {t[i + 1]!r}')
        self._times = t
        self._names = names
        self._pos = self._matrix('positions', positions, t.size, len(names))
        self._vel = (None if velocities is None
                     else self._matrix('velocities', velocities, t.size, len(names)))

    @staticmethod
    def _matrix(what: str, values, n: int, m: int) -> np.ndarray:
        a = np.asarray(values, dtype=float)
        if a.ndim == 1 and m == 1 and a.size == n:
            a = a.reshape(n, 1)
        if a.shape != (n, m):
            raise ValueError(f'{what} must have shape ({n}, {m}) for {n} time(s) and {m} '
                             f'joint(s), got {a.shape}')
        if not np.all(np.isfinite(a)):
            raise ValueError(f'{what} must be finite')
        return a.copy()

    @property
    def joint_names(self) -> tuple[str, ...]:
        """Names of the joints this reference gives."""
        return self._names

    @property
    def times(self) -> np.ndarray:
        """Point times since the start (s), a copy."""
        return self._times.copy()

    @property
    def duration(self) -> float:
        """Time of the last point (s); the last point is held afterwards."""
        return float(self._times[-1])

    @property
    def has_velocities(self) -> bool:
        """Whether velocities were given."""
        return self._vel is not None

    def has(self, name: str) -> bool:
        """Whether the joint ``name`` is in this reference."""
        return name in self._names

    def _interp(self, table: np.ndarray, t: np.ndarray) -> np.ndarray:
        tt = self._times
        if tt.size == 1:
            return np.broadcast_to(table[0], (t.size, table.shape[1])).copy()
        # Clipping time holds the first point before the start and the last after the end.
        tc = np.clip(t, tt[0], tt[-1])
        i = np.clip(np.searchsorted(tt, tc, side='right') - 1, 0, tt.size - 2)
        w = ((tc - tt[i]) / (tt[i + 1] - tt[i]))[:, None]
        return (1.0 - w) * table[i] + w * table[i + 1]

    def sample(self, t: float | Sequence[float] | np.ndarray) -> np.ndarray:
        """Positions at times t (s since start): array (len(t), len(joint_names))."""
        return self._interp(self._pos, np.atleast_1d(np.asarray(t, dtype=float)).reshape(-1))

    def sample_velocity(self, t: float | Sequence[float] | np.ndarray) -> np.ndarray | None:
        """Velocities at times t, zero outside the time span; None if none were given."""
        if self._vel is None:
            return None
        tq = np.atleast_1d(np.asarray(t, dtype=float)).reshape(-1)
        v = self._interp(self._vel, tq)
        # Holding a point means standing still there.
        v[(tq < self._times[0]) | (tq > self._times[-1])] = 0.0
        return v

    def column(self, name: str, t: np.ndarray) -> np.ndarray:
        """Position of one joint at times t."""
        return self.sample(t)[:, self._names.index(name)]


# --- vectorised tension distribution, eq. (21)-(22) ------------------------------------------

def lambda_band(p: M.MechanismParams, limits: M.TensionLimits,
                theta: np.ndarray, margin: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised :func:`model.lambda_bounds` with each tension bound tightened by ``margin`` N.

    Returns (lam_lo, lam_hi); where lam_lo > lam_hi no equilibrium exists at that angle.
    """
    h = 0.5 * np.asarray(theta, dtype=float)
    n = np.stack([p.L * np.cos(h), p.L * np.sin(h)], axis=-1)
    lo = np.max((limits.tau_min + margin) / n, axis=-1)
    hi = np.min((limits.tau_max - margin) / n, axis=-1)
    return lo, hi


def pretension_lambda(p: M.MechanismParams, limits: M.TensionLimits, theta: np.ndarray,
                      pretension: float = DEFAULT_PRETENSION, margin_fraction: float = 0.25,
                      max_margin: float = 0.5) -> np.ndarray:
    """Null-space coordinate keeping |tau| = L lambda near ``pretension`` N inside the band.

    The band is shrunk on each side by ``margin_fraction`` of its width, at most
    ``max_margin`` N of |tau|, so that where it is narrow (45 deg: tau1 in [9.66, 10] N) the
    reference sits near its middle instead of on a limit. Same policy as
    ``experiments.pretension_lambda`` so references and initial states agree.
    Angles must be feasible (see :func:`model.feasible_angle_range`).
    """
    lo, hi = lambda_band(p, limits, theta)
    shrink = np.minimum(margin_fraction * (hi - lo), max_margin / p.L)
    return np.clip(pretension / p.L, lo + shrink, hi - shrink)


def equilibrium_rho(p: M.MechanismParams, theta: np.ndarray, tau: np.ndarray) -> np.ndarray:
    """Vectorised :func:`model.rho_for_tensions`: theta (n,), tau (n, 2) -> rho (n, 2) (m)."""
    h = 0.5 * np.asarray(theta, dtype=float)
    geom = np.stack([2.0 * p.L * np.cos(h), 2.0 * p.L * np.sin(h)], axis=-1)
    return np.asarray(tau, dtype=float) / p.k - geom + p.L * M.SQRT2


def equilibrium_tensions(p: M.MechanismParams, theta: np.ndarray, lam: np.ndarray
                         ) -> np.ndarray:
    """Vectorised :func:`model.tensions_for_lambda`: (n,) angles and lambdas -> (n, 2) (N)."""
    h = 0.5 * np.asarray(theta, dtype=float)
    return p.L * np.stack([np.cos(h), np.sin(h)], axis=-1) * np.asarray(lam)[..., None]


def equilibrium_angles(p: M.MechanismParams, rho: np.ndarray) -> np.ndarray:
    """Vectorised eq. (4): rho (n, 2) -> theta (n,) (rad)."""
    rho = np.asarray(rho, dtype=float)
    return 2.0 * np.arctan2(p.L * M.SQRT2 - rho[:, 1], p.L * M.SQRT2 - rho[:, 0])


def _is_number(v) -> bool:
    """Whether ``v`` is a finite real number (not a bool)."""
    return (not isinstance(v, bool) and isinstance(v, (int, float, np.integer, np.floating))
            and math.isfinite(v))


# Slack for reference points built exactly on a limit (lambda_max: one cable at tau_max) that
# rounding puts a hair outside it.
_TENSION_TOLERANCE = 1e-6   # N
_ANGLE_TOLERANCE = 1e-9     # rad


class StatePreview(NamedTuple):
    """Desired states over the horizon and what had to be changed to get them."""

    x_ref: np.ndarray   # (Hp, 6) desired states at t_k + Ts .. t_k + Hp Ts
    clamped: int        # number of preview samples whose angle was clamped into the range


class StateReferenceBuilder:
    """Build the MPC's desired-state preview from a :class:`ReferenceTrajectory`.

    Args:
        p: mechanism parameters (the controller's model).
        limits: cable tension limits.
        sample_time: control period Ts (s).
        horizon: prediction horizon Hp (steps).
        pretension: nominal |tau| (N) for angle-only references.
        margin_fraction, max_margin: pretension band margin, see :func:`pretension_lambda`.

    """

    def __init__(self, p: M.MechanismParams, limits: M.TensionLimits, sample_time: float,
                 horizon: int, pretension: float = DEFAULT_PRETENSION,
                 margin_fraction: float = 0.25, max_margin: float = 0.5) -> None:
        # Each argument is checked here, naming it: a NaN margin went through np.minimum into
        # every preview (each step then a BAD_INPUT hold), a negative one widened the band
        # beyond the limits, and neither said so at start-up.
        if not (_is_number(sample_time) and sample_time > 0.0):
            raise ValueError(f'sample_time must be finite and > 0 s, got {sample_time!r}')
        if not (_is_number(horizon) and int(horizon) == horizon and horizon >= 1):
            raise ValueError(f'horizon must be an integer >= 1, got {horizon!r}')
        if not (_is_number(pretension) and pretension > 0.0):
            raise ValueError(f'pretension must be finite and > 0 N, got {pretension!r}')
        # The band is shrunk by this share of its width on each side: at 0.5 it is its middle.
        if not (_is_number(margin_fraction) and 0.0 <= margin_fraction <= 0.5):
            raise ValueError(f'margin_fraction must be finite and in [0, 0.5], got '
                             f'{margin_fraction!r}')
        if not (_is_number(max_margin) and max_margin >= 0.0):
            raise ValueError(f'max_margin must be finite and >= 0 N, got {max_margin!r}')
        self.p = p
        self.limits = limits
        self.ts = float(sample_time)
        self.hp = int(horizon)
        self.pretension = float(pretension)
        self.margin_fraction = float(margin_fraction)
        self.max_margin = float(max_margin)
        self.theta_range = M.feasible_angle_range(limits)
        # Offsets of the samples t_k, t_k + Ts, ..., t_k + (Hp + 1) Ts: one extra on each side
        # of the preview for central differences.
        self._offsets = self.ts * np.arange(self.hp + 2)
        self.clamped_total = 0

    def cable_reference(self, theta: np.ndarray) -> np.ndarray:
        """Cable displacements (n, 2) (m) holding angles theta at the nominal pretension."""
        lam = pretension_lambda(self.p, self.limits, theta, self.pretension,
                                self.margin_fraction, self.max_margin)
        return equilibrium_rho(self.p, theta, equilibrium_tensions(self.p, theta, lam))

    def clamp_theta(self, theta: np.ndarray) -> tuple[np.ndarray, int]:
        """Clamp angles into the range where the tension limits allow an equilibrium."""
        lo, hi = self.theta_range
        # A hair inside: at the range ends the band is a single point and rounding could
        # make it empty.
        eps = 1e-9
        out = np.clip(theta, lo + eps, hi - eps)
        return out, int(np.count_nonzero(np.abs(out - theta) > 2 * eps))

    def _state_columns(self, ref: ReferenceTrajectory, t: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Return the clamped angle, the cables (None if not given) and the raw angle at t.

        The raw angle is the one the reference asks for (given, or held by its cables).
        """
        pos = ref.sample(t)
        names = ref.joint_names
        col = {n: pos[:, i] for i, n in enumerate(names)}
        if 'theta' in col:
            raw = col['theta']
            theta, _ = self.clamp_theta(raw)
            if 'cable_1' in col and 'cable_2' in col:
                rho = np.stack([col['cable_1'], col['cable_2']], axis=-1)
            elif 'cable_1' in col or 'cable_2' in col:
                rho = self._complete_cables(theta, col)
            else:
                return theta, None, raw
            return theta, rho, raw
        if 'cable_1' in col and 'cable_2' in col:
            rho = np.stack([col['cable_1'], col['cable_2']], axis=-1)
            raw = equilibrium_angles(self.p, rho)
            return self.clamp_theta(raw)[0], rho, raw
        raise ValueError(f'a reference with joints {list(names)} does not define the state: '
                         'give theta, or both cable_1 and cable_2')

    def implied_tensions(self, theta: np.ndarray, rho: np.ndarray) -> np.ndarray:
        """Tensions (n, 2) (N) of cables rho (n, 2) (m) with the end effector at theta (n,)."""
        h = 0.5 * np.asarray(theta, dtype=float)
        geom = np.stack([2.0 * self.p.L * np.cos(h), 2.0 * self.p.L * np.sin(h)], axis=-1)
        return self.p.k * (np.asarray(rho, dtype=float) + geom - self.p.L * M.SQRT2)

    def check_reference(self, ref: ReferenceTrajectory) -> None:
        """Raise ValueError naming the first infeasible point of a reference with cables.

        A point is infeasible when its angle (given, or held by the cables, eq. 4) lies
        outside the feasible range or the tensions its cables imply at that angle lie
        outside the limits. Angle-only references pass: they are clamped sample by sample.
        """
        if not any(ref.has(n) for n in ('cable_1', 'cable_2')):
            return
        t = ref.times
        _, rho, raw = self._state_columns(ref, t)
        lo, hi = self.theta_range
        out = (raw < lo - _ANGLE_TOLERANCE) | (raw > hi + _ANGLE_TOLERANCE)
        if np.any(out):
            i = int(np.argmax(out))
            raise ValueError(
                f'reference point {i} (t = {t[i]:g} s) asks for an angle of '
                f'{math.degrees(raw[i]):.1f} deg, outside the feasible range '
                f'[{math.degrees(lo):.1f}, {math.degrees(hi):.1f}] deg of the tension limits')
        tau = self.implied_tensions(raw, rho)
        lim = self.limits
        bad = np.any((tau < lim.tau_min - _TENSION_TOLERANCE)
                     | (tau > lim.tau_max + _TENSION_TOLERANCE), axis=1)
        if np.any(bad):
            i = int(np.argmax(bad))
            raise ValueError(
                f'reference point {i} (t = {t[i]:g} s): its cables {rho[i].tolist()} m imply '
                f'tensions {np.round(tau[i], 3).tolist()} N at '
                f'{math.degrees(raw[i]):.1f} deg, outside [{lim.tau_min:g}, {lim.tau_max:g}] N')

    def _cables_at(self, theta: np.ndarray, rho: np.ndarray) -> np.ndarray:
        """Equilibrium cables at theta keeping the pretension rho implies, inside the band."""
        tau = self.implied_tensions(theta, rho)
        h = 0.5 * theta
        lam = (tau[:, 0] * np.cos(h) + tau[:, 1] * np.sin(h)) / self.p.L
        lo, hi = lambda_band(self.p, self.limits, theta)
        # Garbage cables (inf - inf) give no pretension: take the lowest the limits allow.
        lam = np.clip(np.nan_to_num(lam, nan=-np.inf), lo, hi)
        return equilibrium_rho(self.p, theta, equilibrium_tensions(self.p, theta, lam))

    def build(self, ref: ReferenceTrajectory, t_k: float) -> StatePreview:
        """Desired states at t_k + j Ts, j = 1..Hp, with t_k in the reference's own time (s)."""
        t = t_k + self._offsets
        names = ref.joint_names
        theta, rho, raw = self._state_columns(ref, t)
        moved = theta != raw
        clamped = int(np.count_nonzero(moved[1:-1]))
        if rho is None:
            rho = self.cable_reference(theta)
        elif np.any(moved):
            # Cables given with an angle that had to be clamped: the cables of the clamped
            # angle, or the preview would ask for an angle and the cables of another.
            rho = rho.copy()
            rho[moved] = self._cables_at(theta[moved], rho[moved])
        x = np.empty((self.hp + 2, M.NX))
        x[:, 0:2] = rho
        x[:, 2] = theta
        # Central differences of the preview itself, so the velocity reference is consistent
        # with the positions the MPC is asked to reach (including clamping and the
        # tension distribution), not with a velocity the cables cannot follow.
        x[:, 3:] = np.gradient(x[:, :3], self.ts, axis=0)
        x_ref = x[1:-1].copy()
        if ref.has_velocities and 'theta' in names and clamped == 0:
            # Given velocities are exact where the interpolation is not (at knots).
            x_ref[:, 5] = ref.sample_velocity(t[1:-1])[:, names.index('theta')]
        self.clamped_total += clamped
        return StatePreview(x_ref, clamped)

    def _complete_cables(self, theta: np.ndarray, col: dict[str, np.ndarray]) -> np.ndarray:
        # One cable given with the angle: the other follows from equilibrium,
        # tau2 / tau1 = tan(theta / 2).
        h = 0.5 * theta
        geom1 = 2.0 * self.p.L * np.cos(h) - self.p.L * M.SQRT2
        geom2 = 2.0 * self.p.L * np.sin(h) - self.p.L * M.SQRT2
        if 'cable_1' in col:
            rho1 = col['cable_1']
            tau2 = self.p.k * (rho1 + geom1) * np.tan(h)
            rho2 = tau2 / self.p.k - geom2
        else:
            rho2 = col['cable_2']
            tau1 = self.p.k * (rho2 + geom2) / np.tan(h)
            rho1 = tau1 / self.p.k - geom1
        return np.stack([rho1, rho2], axis=-1)
