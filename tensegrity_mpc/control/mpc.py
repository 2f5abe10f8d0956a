# SPDX-License-Identifier: Apache-2.0
"""The paper's linear MPC (section 3): condensed prediction (17), QP (18)-(19) on proxsuite.

Every step linearises the mechanism at the current state (eq. 13-14, corrected signs),
discretises it with a zero-order hold, condenses the prediction over Hp steps and solves

    min_dU  dU' H dU + G' dU,   H = Theta' Q Theta + R,   G = -2 Theta' Q eps,
    eps = T - Psi x - gamma u_{k-1} - D,

(the sign of G as derived in NOTES.md) subject to the limits of the absolute inputs
``u_{k+j} = u_{k-1} + sum_{i<=j} du_{k+i}`` (block lower-triangular in dU) and, where the
formulation asks for them, the cable tension limits as linear constraints on the predicted
states.

What differs between the paper's torque-input MPC and the velocity-input one of issue 6 (state,
model, input limits, state constraints, what the output means) lives in one
:class:`Formulation` object; everything else is shared.
"""

from __future__ import annotations

import abc
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
import enum
import math
import time
from typing import Any, NamedTuple

import numpy as np
import scipy.linalg

from tensegrity_mpc import model as M
from tensegrity_mpc.control.prediction import (
    AbsoluteInputPredictor,
    input_integrator,
    Predictor,
    PreparedPrediction,
)
from tensegrity_mpc.control.qp import BACKENDS, DenseQP, QPSettings, QPStatus
from tensegrity_mpc.model import ConfigError

FORMULATIONS = ('torque', 'velocity')
_FAR = 1.0e4            # far bound of one-sided tension rows (N)
_SLACK_SCALE = 1.0      # typical slack (N), its QP variable scale
_SLACK_PENALTY = 1.0e3  # linear slack weight, relative to the largest scaled curvature
# A model prepared ahead is used only at a sample this close to where it was linearised: one
# further off (an estimator restart, a push the prediction missed) is linearised afresh.
AHEAD_THETA_TOL = 0.02    # rad
AHEAD_RHO_TOL = 5.0e-4    # m (0.24 N of spring force at k = 480 N/m)
TENSION_CONVERSIONS = ('predicted', 'static')


# --- configuration ---------------------------------------------------------------------------

class Weights(NamedTuple):
    """Diagonals of Q (per predicted state) and R (per input increment)."""

    q: tuple[float, ...]
    r: tuple[float, ...]


def _number(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ConfigError(f'{name} must be a number, got {value!r}')
    v = float(value)
    if not math.isfinite(v):
        raise ConfigError(f'{name} must be finite, got {value!r}')
    return v


def _positive(name: str, value: Any) -> float:
    v = _number(name, value)
    if v <= 0.0:
        raise ConfigError(f'{name} must be > 0, got {value!r}')
    return v


def _integer(name: str, value: Any, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ConfigError(f'{name} must be an integer, got {value!r}')
    if value < minimum:
        raise ConfigError(f'{name} must be >= {minimum}, got {value!r}')
    return int(value)


def validate_weights(name: str, q_diag: Any, r_diag: Any, nx: int, nu: int) -> Weights:
    """Check lengths and values of a weight pair; raises ConfigError naming ``name``."""
    out = []
    for what, values, n, strict in (('q_diag', q_diag, nx, False), ('r_diag', r_diag, nu, True)):
        field_name = f'{name}.{what}'
        try:
            arr = [float(v) for v in values]
        except (TypeError, ValueError):
            raise ConfigError(f'{field_name} must be a list of {n} numbers, got {values!r}'
                              ) from None
        if len(arr) != n:
            raise ConfigError(f'{field_name} must have {n} entries, got {len(arr)}: {arr}')
        for i, v in enumerate(arr):
            if not math.isfinite(v):
                raise ConfigError(f'{field_name}[{i}] must be finite, got {v!r}')
            if v < 0.0 or (strict and v == 0.0):
                bound = '> 0 (H must stay positive definite)' if strict else '>= 0'
                raise ConfigError(f'{field_name}[{i}] must be {bound}, got {v!r}')
        out.append(tuple(arr))
    return Weights(*out)


@dataclass(frozen=True)
class VelocityLimits:
    """Motor limits of the velocity formulation (motor shaft, rad/s and rad/s^2)."""

    max_motor_velocity: float = 30.0
    max_motor_acceleration: float = 3000.0


@dataclass(frozen=True)
class MPCConfig:
    """Validated MPC settings; build with :meth:`from_params`."""

    sample_time: float = 0.007
    formulation: str = 'torque'
    horizon_p: int = 40
    horizon_u: int = 40
    mode: str = 'tracking'
    presets: Mapping[str, Weights] = field(default_factory=dict)
    tension_conversion: str = 'static'
    tension_lookahead: int = 1
    tension_constraints: bool = False
    tension_margin: float = 0.0
    offset_free: bool = True           # correct the model with measured tensions + bias torque
    offset_filter_time: float = 0.1    # s, low-pass on the tension correction (sensor noise)
    #: torque formulation: the load cells' uncertainty (N). Input bounds and set-points may
    #: pass the tension limits by this much, because the limits hold for the true tensions
    #: and the set-points are servoed on readings (see doc/mpc.md, "sensor tolerance").
    sensor_tolerance: float = 0.0
    #: torque formulation: N more the set-points may use while the end effector is outside
    #: the angle range the (tolerance-widened) limits can hold. Out there no tension inside
    #: the limits brings it back (the cables push it further out); with this it returns.
    recovery_margin: float = 0.0
    #: torque formulation: N the input box keeps above tau_min where the current angle
    #: leaves room (``lower_margin``): a cable servoed onto its lower limit has nothing left
    #: for a measurement gap, during which the stopped motors let it sag (doc/mpc.md,
    #: "Measurement gaps"). 0 = off.
    lower_margin: float = 0.0
    #: the margin is the room above tau_min at the current angle minus this (N), capped at
    #: lower_margin: zero where the band is narrow (45 deg: 0.14 N of room)
    lower_margin_room: float = 0.5
    #: torque formulation: samples of transport delay the measurements are known to have.
    #: The state is predicted over them with the inputs sent meanwhile before the solve
    #: (doc/mpc.md, "Delay compensation"); 0 = off. Pair with tension_loop.measurement_delay.
    delay_compensation: int = 0
    #: torque formulation: linearise, discretise and condense for the predicted next sample
    #: in :meth:`MPC.prepare`, after the set-point is out, so that a sample costs only the
    #: free response, the gradient and the QP (real-time iteration; doc/mpc.md).
    prepare_ahead: bool = False
    velocity: VelocityLimits = VelocityLimits()
    solver: QPSettings = QPSettings()
    #: velocity formulation: move blocking, block lengths in steps (one increment per block,
    #: input held within it and after the last; cut at horizon_p); empty = Hu single steps.
    #: Replaces horizon_u when given.
    move_blocks: tuple[int, ...] = ()

    @property
    def nx(self) -> int:
        """State dimension of the formulation."""
        return 6 if self.formulation == 'torque' else 4

    @property
    def nu(self) -> int:
        """Input dimension."""
        return M.NU

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> MPCConfig:
        """Build from ``load_params('mpc_controller')`` (nested dict); ConfigError on bad input.

        The weight presets are read from ``presets.<mode>`` for the torque formulation and
        from ``velocity.presets.<mode>`` for the velocity formulation.
        """
        pre = 'mpc_controller'
        p = dict(params)
        ts = _positive('sample_time', p.get('sample_time', cls.sample_time))
        form = p.get('formulation', cls.formulation)
        if form not in FORMULATIONS:
            raise ConfigError(f'{pre}.formulation must be one of {list(FORMULATIONS)}, '
                              f'got {form!r}')
        hp = _integer(f'{pre}.horizon_p', p.get('horizon_p', cls.horizon_p), 1)
        hu = _integer(f'{pre}.horizon_u', p.get('horizon_u', cls.horizon_u), 1)
        if hu > hp:
            raise ConfigError(f'{pre}.horizon_u ({hu}) must be <= {pre}.horizon_p ({hp})')
        nx = 6 if form == 'torque' else 4
        vel = dict(p.get('velocity') or {})
        raw_presets = (vel.get('presets') if form == 'velocity' else p.get('presets')) or {}
        where = f'{pre}.velocity.presets' if form == 'velocity' else f'{pre}.presets'
        if not isinstance(raw_presets, Mapping) or not raw_presets:
            raise ConfigError(f'{where} must map mode names to q_diag/r_diag, got '
                              f'{raw_presets!r}')
        presets = {}
        for name, w in raw_presets.items():
            if not isinstance(w, Mapping) or 'q_diag' not in w or 'r_diag' not in w:
                raise ConfigError(f'{where}.{name} needs q_diag and r_diag')
            presets[str(name)] = validate_weights(f'{where}.{name}', w['q_diag'], w['r_diag'],
                                                  nx, M.NU)
        mode = p.get('mode', cls.mode)
        if mode not in presets:
            raise ConfigError(f'{pre}.mode {mode!r} is not a preset; known: {sorted(presets)}')
        conv = p.get('tension_conversion', cls.tension_conversion)
        if conv not in TENSION_CONVERSIONS:
            raise ConfigError(f'{pre}.tension_conversion must be one of '
                              f'{list(TENSION_CONVERSIONS)}, got {conv!r}')
        look = _integer(f'{pre}.tension_lookahead',
                        p.get('tension_lookahead', cls.tension_lookahead), 1)
        if look > hp:
            raise ConfigError(f'{pre}.tension_lookahead ({look}) must be <= horizon_p ({hp})')
        tc = p.get('tension_constraints', cls.tension_constraints)
        if not isinstance(tc, bool):
            raise ConfigError(f'{pre}.tension_constraints must be true or false, got {tc!r}')
        margin = _number(f'{pre}.tension_margin', p.get('tension_margin', cls.tension_margin))
        if margin < 0.0:
            raise ConfigError(f'{pre}.tension_margin must be >= 0, got {margin!r}')
        of = p.get('offset_free', cls.offset_free)
        if not isinstance(of, bool):
            raise ConfigError(f'{pre}.offset_free must be true or false, got {of!r}')
        oft = _number(f'{pre}.offset_filter_time',
                      p.get('offset_filter_time', cls.offset_filter_time))
        if oft < 0.0:
            raise ConfigError(f'{pre}.offset_filter_time must be >= 0 (s), got {oft!r}')
        tol = _number(f'{pre}.sensor_tolerance',
                      p.get('sensor_tolerance', cls.sensor_tolerance))
        if tol < 0.0:
            raise ConfigError(f'{pre}.sensor_tolerance must be >= 0 (N), got {tol!r}')
        rec = _number(f'{pre}.recovery_margin', p.get('recovery_margin', cls.recovery_margin))
        if rec < 0.0:
            raise ConfigError(f'{pre}.recovery_margin must be >= 0 (N), got {rec!r}')
        lmg = _number(f'{pre}.lower_margin', p.get('lower_margin', cls.lower_margin))
        lmr = _number(f'{pre}.lower_margin_room',
                      p.get('lower_margin_room', cls.lower_margin_room))
        for nm, v in (('lower_margin', lmg), ('lower_margin_room', lmr)):
            if v < 0.0:
                raise ConfigError(f'{pre}.{nm} must be >= 0 (N), got {v!r}')
        dcomp = _integer(f'{pre}.delay_compensation',
                         p.get('delay_compensation', cls.delay_compensation), 0)
        ahead = p.get('prepare_ahead', cls.prepare_ahead)
        if not isinstance(ahead, bool):
            raise ConfigError(f'{pre}.prepare_ahead must be true or false, got {ahead!r}')
        vl = VelocityLimits(
            _positive(f'{pre}.velocity.max_motor_velocity',
                      vel.get('max_motor_velocity', VelocityLimits.max_motor_velocity)),
            _positive(f'{pre}.velocity.max_motor_acceleration',
                      vel.get('max_motor_acceleration', VelocityLimits.max_motor_acceleration)))
        blocks: tuple[int, ...] = ()
        raw_blocks = vel.get('move_blocks') or []
        if form == 'velocity' and raw_blocks:
            where_b = f'{pre}.velocity.move_blocks'
            if not isinstance(raw_blocks, (list, tuple)):
                raise ConfigError(f'{where_b} must be a list of block lengths, got '
                                  f'{raw_blocks!r}')
            blocks = tuple(_integer(f'{where_b}[{i}]', b, 1) for i, b in enumerate(raw_blocks))
            # A shorter horizon keeps the blocks that start inside it, the last one cut.
            ends = np.cumsum(blocks)
            n = int(np.searchsorted(ends, hp, side='left')) + 1
            blocks = blocks[:n]
            if ends[min(n, len(ends)) - 1] > hp:
                blocks = blocks[:-1] + (hp - int(sum(blocks[:-1])),)
        s = dict(p.get('solver') or {})
        d = QPSettings()
        ws = s.get('warm_start', d.warm_start)
        up = s.get('update_preconditioner', d.update_preconditioner)
        for nm, v in (('warm_start', ws), ('update_preconditioner', up)):
            if not isinstance(v, bool):
                raise ConfigError(f'{pre}.solver.{nm} must be true or false, got {v!r}')
        eps_rel = _number(f'{pre}.solver.eps_rel', s.get('eps_rel', d.eps_rel))
        if eps_rel < 0.0:
            raise ConfigError(f'{pre}.solver.eps_rel must be >= 0, got {eps_rel!r}')
        # One backend per formulation: the velocity formulation's QP (more rows, tension
        # constraints) is solved far faster by DAQP's active set (doc/mpc.md).
        backends = {}
        for nm, dflt in (('backend', d.backend), ('velocity_backend', 'daqp')):
            v = s.get(nm, dflt)
            if v not in BACKENDS:
                raise ConfigError(f'{pre}.solver.{nm} must be one of {list(BACKENDS)}, '
                                  f'got {v!r}')
            backends[nm] = v
        solver = QPSettings(
            eps_abs=_positive(f'{pre}.solver.eps_abs', s.get('eps_abs', d.eps_abs)),
            eps_rel=eps_rel,
            max_iter=_integer(f'{pre}.solver.max_iter', s.get('max_iter', d.max_iter), 1),
            warm_start=ws, update_preconditioner=up,
            backend=backends['velocity_backend' if form == 'velocity' else 'backend'])
        return cls(sample_time=ts, formulation=form, horizon_p=hp, horizon_u=hu, mode=mode,
                   presets=presets, tension_conversion=conv, tension_lookahead=look,
                   tension_constraints=tc, tension_margin=margin, offset_free=of,
                   offset_filter_time=oft, sensor_tolerance=tol, recovery_margin=rec,
                   lower_margin=lmg, lower_margin_room=lmr, delay_compensation=dcomp,
                   prepare_ahead=ahead, velocity=vl, solver=solver,
                   move_blocks=blocks)


# --- formulations ----------------------------------------------------------------------------

def tension_map(p: M.MechanismParams, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linearised eq. (11) about x0 on (rho1, rho2, theta): tau ~= K [rho; theta] + k0."""
    f1, f2, f3, f4, _, _ = M.linearization_coefficients(p, x0)
    K = np.array([[p.k, 0.0, -f1], [0.0, p.k, f2]])
    return K, np.array([f3, f4])


class Formulation(abc.ABC):
    """Everything that differs between MPC formulations; the MPC itself is shared.

    The formulation state ``xs`` is a function of the full state
    ``x = [rho1, rho2, theta, rho1_dot, rho2_dot, theta_dot]``; its first three entries are
    always (rho1, rho2, theta) so that tensions are ``K xs[:3] + k0``.
    """

    name: str
    nx: int
    nu: int = M.NU
    #: indices of the formulation state in the full state
    state_index: tuple[int, ...]
    #: whether the tension limits become linear constraints on the predicted states
    tension_constraints: bool

    def __init__(self, p: M.MechanismParams, limits: M.TensionLimits, cfg: MPCConfig) -> None:
        self.p, self.limits, self.cfg = p, limits, cfg
        self.ts = cfg.sample_time
        self._idx = np.array(self.state_index)

    def state(self, x: np.ndarray) -> np.ndarray:
        """Formulation state from the full state."""
        return x[self._idx]

    def reference(self, x_ref: np.ndarray) -> np.ndarray:
        """Formulation states (Hp, nx) from desired full states (Hp, 6)."""
        return x_ref[:, self._idx]

    @abc.abstractmethod
    def model(self, x: np.ndarray, tau_measured: np.ndarray | None = None,
              disturbance: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Discrete affine model (A, B, d) linearised at the full state x.

        With ``tau_measured`` the model's tensions at x are replaced by the measured ones, and
        ``disturbance`` (N m) adds an estimated unmodelled torque on the end effector: the
        affine model then reproduces the estimator's accelerations at x, which removes the
        static error that spring-constant, sensor-gain and offset mismatch leave otherwise
        (offset-free MPC).
        """

    def _corrected(self, x: np.ndarray, tau_measured: np.ndarray | None,
                   disturbance: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """Return (A_c, B_c, d_c, theta_ddot correction) of eq. (13)-(14) at x."""
        A_c, B_c, d_c = M.linearize(self.p, x)
        corr = self.affine_correction(x, tau_measured, disturbance)
        d_c[3:] += corr
        return A_c, B_c, d_c, float(corr[2])

    def affine_correction(self, x: np.ndarray, tau_measured: np.ndarray | None,
                          disturbance: float) -> np.ndarray:
        """Return what the offset-free model adds to rows 3..5 of d_c at the state x (3,).

        Measured minus model tensions at x and the estimated torque, as accelerations.
        """
        corr = np.zeros(3)
        acc = disturbance / self.p.J
        if tau_measured is not None:
            dtau = np.asarray(tau_measured, dtype=float) - M.cable_tensions(self.p, x[:2], x[2])
            corr[:2] = -(self.p.R ** 2 / self.p.I_m) * dtau
            acc += M.cable_torque(self.p, dtau, x[2]) / self.p.J
        corr[2] = acc
        return corr

    @abc.abstractmethod
    def input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Absolute input limits (u_min, u_max), each (nu,)."""

    def rate_bound(self) -> np.ndarray | None:
        """Limit of |du| per step (nu,), or None."""
        return None

    @abc.abstractmethod
    def initial_input(self, x: np.ndarray, tau_measured: np.ndarray | None = None
                      ) -> np.ndarray:
        """u_{k-1} to assume at the first step (bumpless start from the state x)."""

    def input_scale(self) -> np.ndarray:
        """Typical size of du (nu,), to scale the QP variables."""
        lo, hi = self.input_bounds()
        return 0.01 * (hi - lo)


class TorqueFormulation(Formulation):
    """The paper's MPC: full state, input motor torques C (N m), limits C = R tau."""

    name = 'torque'
    nx = 6
    state_index = (0, 1, 2, 3, 4, 5)

    def __init__(self, p: M.MechanismParams, limits: M.TensionLimits, cfg: MPCConfig) -> None:
        super().__init__(p, limits, cfg)
        self.tension_constraints = cfg.tension_constraints

    def model(self, x: np.ndarray, tau_measured: np.ndarray | None = None,
              disturbance: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """ZOH discretisation of eq. (13)-(14) at x (see Formulation.model)."""
        A_c, B_c, d_c, _ = self._corrected(x, tau_measured, disturbance)
        return M.discretize(A_c, B_c, d_c, self.ts)

    def model_ahead(self, x_lin: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Return (A, B, d_c, Gamma) linearised at x_lin, for the affine term of a later sample.

        ``d = Gamma @ (d_c + [0, 0, 0, affine_correction(x, ...)])`` is :meth:`model`'s d
        for the model linearised at x_lin and corrected at the sample x: ZOH is linear in
        the constant term, Gamma = int_0^Ts exp(A_c s) ds.
        """
        A_c, B_c, d_c = M.linearize(self.p, x_lin)
        n, m = B_c.shape
        Mx = np.zeros((2 * n + m, 2 * n + m))
        Mx[:n, :n] = A_c
        Mx[:n, n:n + m] = B_c
        Mx[:n, n + m:] = np.eye(n)
        E = scipy.linalg.expm(Mx * self.ts)
        return E[:n, :n], E[:n, n:n + m], d_c, E[:n, n + m:]

    def input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Torque limits from the tension limits: at rest R C_i = R^2 tau_i (eq. 9)."""
        R, tol = self.p.R, self.cfg.sensor_tolerance
        return (np.full(self.nu, R * (self.limits.tau_min - tol)),
                np.full(self.nu, R * (self.limits.tau_max + tol)))

    def initial_input(self, x: np.ndarray, tau_measured: np.ndarray | None = None
                      ) -> np.ndarray:
        """Return the static torque that holds the present tensions.

        With readings, the tensions read: the set-point C / R is servoed on the load cells,
        so starting from the model's tensions (nominal k) would step every set-point by the
        spring and load-cell error (0.3 N on some seeds, as large as the band at 45 deg) and
        kick the end effector at the start.
        """
        lo, hi = self.input_bounds()
        tau = M.cable_tensions(self.p, x[:2], x[2])
        if tau_measured is not None and np.all(np.isfinite(tau_measured)):
            tau = np.asarray(tau_measured, dtype=float)
        return np.clip(self.p.R * tau + self.p.C_v * x[3:5] / self.p.R, lo, hi)


class VelocityFormulation(Formulation):
    """Issue 6: state (rho1, rho2, theta, theta_dot), input cable velocity rho_dot (m/s).

    The motor dynamics leave the model (the drives' velocity loop replaces them), so the
    tension limits, no longer implied by an input bound, become state constraints.
    """

    name = 'velocity'
    nx = 4
    state_index = (0, 1, 2, 5)
    tension_constraints = True

    def model(self, x: np.ndarray, tau_measured: np.ndarray | None = None,
              disturbance: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """ZOH discretisation of rho_dot = u and the theta row of eq. (13)-(14) at x."""
        A6, _, d6, _ = self._corrected(x, tau_measured, disturbance)
        A = np.zeros((4, 4))
        A[2, 3] = 1.0
        A[3, :3] = A6[5, :3]
        B = np.zeros((4, 2))
        B[0, 0] = B[1, 1] = 1.0
        d = np.array([0.0, 0.0, 0.0, d6[5]])
        return M.discretize(A, B, d, self.ts)

    def input_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Cable velocity limits from the motor velocity limit."""
        v = self.p.R * self.cfg.velocity.max_motor_velocity
        return np.full(self.nu, -v), np.full(self.nu, v)

    def rate_bound(self) -> np.ndarray:
        """Cable velocity change per step from the motor acceleration limit."""
        return np.full(self.nu, self.p.R * self.cfg.velocity.max_motor_acceleration * self.ts)

    def initial_input(self, x: np.ndarray, tau_measured: np.ndarray | None = None
                      ) -> np.ndarray:
        """Return the measured cable velocities."""
        lo, hi = self.input_bounds()
        return np.clip(x[3:5], lo, hi)


def make_formulation(p: M.MechanismParams, limits: M.TensionLimits,
                     cfg: MPCConfig) -> Formulation:
    """Return the formulation named by ``cfg.formulation``."""
    return {'torque': TorqueFormulation, 'velocity': VelocityFormulation}[cfg.formulation](
        p, limits, cfg)


# --- the controller --------------------------------------------------------------------------

class MPCStatus(enum.IntEnum):
    """Step outcome; anything but OK means the output is a fallback."""

    OK = 0
    MAX_ITER = 1
    INFEASIBLE = 2
    NOT_FINITE = 3
    SOLVER_ERROR = 4
    BAD_INPUT = 5


_FROM_QP = {QPStatus.MAX_ITER: MPCStatus.MAX_ITER,
            QPStatus.PRIMAL_INFEASIBLE: MPCStatus.INFEASIBLE,
            QPStatus.DUAL_INFEASIBLE: MPCStatus.INFEASIBLE,
            QPStatus.NOT_FINITE: MPCStatus.NOT_FINITE,
            QPStatus.ERROR: MPCStatus.SOLVER_ERROR}


class Plan(NamedTuple):
    """The optimal open-loop plan of one step (rows k..k+Hp-1 for inputs, k+1.. for states)."""

    du: np.ndarray        # (Hu, nu) input increments
    u: np.ndarray         # (Hp, nu) absolute inputs (held after Hu)
    x: np.ndarray         # (Hp, nx) predicted formulation states x_{k+1..k+Hp}
    tau: np.ndarray       # (Hp, 2) predicted tensions (linearised eq. 11) (N)
    slack: float = 0.0    # tension-limit violation the plan needed (N); 0 when feasible


class _Ahead(NamedTuple):
    """A step's model and condensed matrices, made before its sample (:meth:`MPC.prepare`)."""

    x_lin: np.ndarray           # the state they are linearised at
    A: np.ndarray
    B: np.ndarray
    d_c: np.ndarray             # continuous affine term at x_lin, uncorrected
    Gamma: np.ndarray           # ZOH of a constant term: d = Gamma d_c
    pred: PreparedPrediction
    H2: np.ndarray              # the QP's Hessian
    grad: np.ndarray            # -2 Theta' Q: G = grad (T - free) before the u_prev term
    weights: Weights            # the weights H2 and grad are made with


class MPCResult(NamedTuple):
    """Output of :meth:`MPC.step`."""

    u: np.ndarray                   # input to apply now (N m, or m/s for 'velocity')
    tension_setpoint: np.ndarray | None  # tau^d (N) within the limits; None for 'velocity'
    motor_velocity_command: np.ndarray | None  # pulley rad/s, velocity formulation only, else None
    plan: Plan | None               # None when no plan exists (hold fallback)
    status: MPCStatus
    fallback: str                   # '' (none), 'shifted' or 'hold'
    iterations: int
    timings: dict[str, float]       # s: linearise, condense, qp, total


class MPC:
    """Linear time-varying MPC of the tensegrity mechanism (paper section 3).

    Args:
        p: the controller's mechanism model.
        limits: cable tension limits.
        cfg: validated configuration (see :meth:`MPCConfig.from_params`).

    """

    def __init__(self, p: M.MechanismParams, limits: M.TensionLimits, cfg: MPCConfig) -> None:
        self.p, self.limits, self.cfg = p, limits, cfg
        self.form = make_formulation(p, limits, cfg)
        f = self.form
        nx, nu, hp, hu = f.nx, f.nu, cfg.horizon_p, cfg.horizon_u
        # Move blocking (velocity formulation): one increment per block; hu then counts the
        # increments (decision steps ``_starts``), not steps.
        blocks = cfg.move_blocks if f.name == 'velocity' else ()
        self._starts = (np.concatenate([[0], np.cumsum(blocks[:-1])]).astype(int) if blocks
                        else None)
        if blocks:
            hu = len(blocks)
        self.nx, self.nu, self.hp, self.hu = nx, nu, hp, hu
        # plan.u row j = absolute input of the last decision step <= j
        starts = np.arange(hu) if self._starts is None else self._starts
        self._hold = np.searchsorted(starts, np.arange(hp), side='right') - 1
        self._hold_identity = bool(np.array_equal(self._hold, np.arange(hp)))
        self._full_state = tuple(f.state_index) == tuple(range(M.NX))
        self._u_lo, self._u_hi = f.input_bounds()
        n_u = hu * nu
        # Constraint rows: absolute inputs; optionally |du| per step; optionally tensions.
        rows = [input_integrator(hu, nu)]
        # (rows per step, rows) of each constraint group, to shift its multipliers.
        self._blocks = [(nu, n_u)]
        rate = f.rate_bound()
        if rate is not None:
            rows.append(np.eye(n_u))
            self._blocks.append((nu, n_u))
        self._rate = rate
        self._state_rows = bool(f.tension_constraints)
        # Without rate or state rows (the torque formulation) the QP is posed in the absolute
        # inputs U instead of dU: the input limits are then simple bounds, constant from step
        # to step, which an active-set solver handles without general rows (doc/mpc.md).
        self._absolute = rate is None and not self._state_rows and self._starts is None
        if self._absolute:
            rows = [np.eye(n_u)]
            self._pred = AbsoluteInputPredictor(nx, nu, hp, hu)
        else:
            self._pred = Predictor(nx, nu, hp, hu, self._starts)
        self._n_fixed = sum(r.shape[0] for r in rows)
        # With state constraints a state may already violate a limit that the plan cannot
        # restore at once. One slack s >= 0 (N) softens all tension rows,
        # tau_min - s <= tau <= tau_max + s, so the QP stays feasible; an exact (linear)
        # penalty keeps s at zero whenever the hard problem is feasible. (proxsuite's own
        # closest-feasible mode was tried: thousands of iterations on such states.)
        n_var = n_u + (1 if self._state_rows else 0)
        n_in = self._n_fixed + (4 * hp + 1 if self._state_rows else 0)
        if self._state_rows:
            self._blocks += [(2, 2 * hp), (2, 2 * hp), (1, 1)]
        self._C = np.zeros((n_in, n_var))
        self._C[:self._n_fixed, :n_u] = np.vstack(rows)
        self._l = np.empty(n_in)
        self._u = np.empty(n_in)
        if self._state_rows:
            r0, nt = self._n_fixed, 2 * hp
            self._C[r0:r0 + nt, -1] = 1.0
            self._C[r0 + nt:r0 + 2 * nt, -1] = -1.0
            self._C[-1, -1] = 1.0
            # One-sided rows get a finite far bound: 1e20 upsets proxsuite's scaling.
            self._u[r0:r0 + nt] = _FAR
            self._l[r0 + nt:r0 + 2 * nt] = -_FAR
            self._l[-1], self._u[-1] = 0.0, _FAR
        scale = np.tile(f.input_scale(), hu)
        if self._absolute:
            # Absolute inputs are O(limits), not O(increments).
            scale = np.tile(0.5 * (self._u_hi - self._u_lo), hu)
            self._l[:n_u] = np.tile(self._u_lo, hu)
            self._u[:n_u] = np.tile(self._u_hi, hu)
        if self._state_rows:
            scale = np.append(scale, _SLACK_SCALE)
        self._scale = scale
        # Posed in U, most steps' optimum is inside the limits (one Cholesky solve, exact).
        self._qp = DenseQP(n_var, n_in, replace(cfg.solver, unconstrained_first=self._absolute),
                           scale)
        self._H = np.zeros((n_var, n_var))
        self._n_u, self._n_var = n_u, n_var
        self._diag = np.diag_indices(n_u)
        self._weights = cfg.presets[cfg.mode]
        self._mode = cfg.mode
        self._pending: tuple[str, Weights] | None = None
        self._apply_weights(self._weights)
        self._u_prev: np.ndarray | None = None
        self._u_sent: list[np.ndarray] = []   # inputs of the last delay_compensation steps
        self._last_plan: Plan | None = None
        self._plan_age = 0
        self._last_du: np.ndarray | None = None
        self._last_z: np.ndarray | None = None
        self._last_tau_sp: np.ndarray | None = None
        self._tau_err: np.ndarray | None = None   # filtered measured-minus-model tension (N)
        self.steps = 0
        # Recovery: the angle range the limits in force can hold (the torque formulation's
        # set-points may pass them by sensor_tolerance, the velocity one's tensions not).
        tol = cfg.sensor_tolerance if f.name == 'torque' else 0.0
        lo_t = max(limits.tau_min - tol, 1e-9)
        ratio = lo_t / (limits.tau_max + tol)        # tan(theta / 2) at the low end
        self._theta_range = (2.0 * math.atan(ratio), 2.0 * math.atan(1.0 / ratio))
        self._recovering = False
        self.recoveries = 0      # times the end effector was found outside that range
        self.recovery_steps = 0  # velocity formulation: steps with the widened band
        self._ahead: _Ahead | None = None
        self._x_next: np.ndarray | None = None    # predicted state of the next sample
        self.ahead_steps = 0     # steps that used a model prepared ahead
        self.ahead_misses = 0    # steps whose sample was too far from it (linearised afresh)
        self.prepare_s = 0.0     # wall time of the last prepare() (s)

    # --- weights and modes ---------------------------------------------------------------

    @property
    def config(self) -> MPCConfig:
        """The configuration this controller was built with."""
        return self.cfg

    @property
    def mode(self) -> str:
        """Name of the weights in use ('custom' after :meth:`request_weights`)."""
        return self._mode

    @property
    def weights(self) -> Weights:
        """Diagonals of Q and R in use (immutable)."""
        return self._weights

    @property
    def pending(self) -> str | None:
        """Name of the weights that will apply at the next step, if any."""
        return None if self._pending is None else self._pending[0]

    @property
    def u_prev(self) -> np.ndarray | None:
        """The last applied input u_{k-1}, None before the first step."""
        return None if self._u_prev is None else self._u_prev.copy()

    def request_mode(self, name: str) -> None:
        """Switch to a preset at the start of the next step; ValueError if unknown."""
        if name not in self.cfg.presets:
            raise ValueError(f'unknown mode {name!r}; known: {sorted(self.cfg.presets)}')
        self._pending = (name, self.cfg.presets[name])

    def request_weights(self, q_diag: Any = None, r_diag: Any = None) -> None:
        """Use custom weights from the next step; omitted ones keep their current value.

        Raises ValueError (and changes nothing) if a value is of the wrong length, negative,
        not finite, or an R entry is zero.
        """
        base = self._pending[1] if self._pending is not None else self._weights
        q = base.q if q_diag is None else q_diag
        r = base.r if r_diag is None else r_diag
        w = validate_weights('weights', q, r, self.nx, self.nu)   # ConfigError is a ValueError
        self._pending = ('custom', w)

    def _apply_weights(self, w: Weights) -> None:
        self._qv = np.tile(np.asarray(w.q), self.hp)
        self._sqrt_qv = np.sqrt(self._qv)
        self._rv = np.tile(np.asarray(w.r), self.hu)
        if self._absolute:
            # dU = Dm U - [u_prev; 0...]: dU' R dU = U' (Dm' R Dm) U - 2 r_0 u_prev' U_0 + c.
            Dm = np.eye(self._n_u) - np.eye(self._n_u, k=-self.nu)
            self._RD = Dm.T @ (self._rv[:, None] * Dm)
            self._RD2 = 2.0 * self._RD

    # --- the step ------------------------------------------------------------------------

    def reset(self, u_prev: np.ndarray | None = None) -> None:
        """Forget the previous plan and the warm start; weights and pending requests stay.

        ``u_prev`` sets u_{k-1} for the first step (clipped to the input limits); without it
        the formulation's bumpless start from the first state is used.
        """
        self._u_sent = []
        self._u_prev = (None if u_prev is None else
                        np.clip(np.asarray(u_prev, dtype=float).reshape(self.nu),
                                self._u_lo, self._u_hi))
        self._last_plan = None
        self._last_du = None
        self._last_z = None
        self._last_tau_sp = None
        self._tau_err = None
        self._ahead = None
        self._x_next = None
        self._qp.reset()

    def prepare(self, x_lin: np.ndarray | None = None) -> bool:
        """Linearise, discretise and condense for the next sample before it arrives.

        Real-time iteration (Diehl et al.): the model of the next step is linearised at
        ``x_lin``, by default the state the last plan predicts for the next sample, so that
        :meth:`step` is left with the free response from the measured state, the gradient
        and the QP. The sample is then taken at a model linearised up to a prediction error
        away from it (first-order accurate; a sample further than ``AHEAD_*_TOL`` is
        linearised afresh). Only with ``prepare_ahead`` and the torque formulation; returns
        whether a model was prepared. Never raises: a failure leaves the next step to do
        everything itself.
        """
        t0 = time.perf_counter()
        self._ahead = None
        if not (self.cfg.prepare_ahead and self._absolute):
            return False
        x_lin = self._x_next if x_lin is None else np.asarray(x_lin, dtype=float).reshape(-1)
        if (x_lin is None or x_lin.shape != (M.NX,) or not 0.0 < x_lin[2] < math.pi
                or not math.isfinite(float(x_lin.sum()))):
            return False
        try:
            A, B, d_c, Gamma = self.form.model_ahead(x_lin)
            pred = self._pred.build_ahead(A, B)
            w = self._weights
            H2 = self._pred.weighted_gram(pred.Theta, self._sqrt_qv[:self.nx], 2.0)
            H2 += self._RD2
            grad = pred.Theta.T * (-2.0 * self._qv)
            if not math.isfinite(float(H2.sum() + grad.sum() + Gamma.sum() + d_c.sum())):
                return False
        except (ArithmeticError, ValueError, np.linalg.LinAlgError, RuntimeError):
            return False
        self._ahead = _Ahead(x_lin.copy(), A, B, d_c, Gamma, pred, H2, grad, w)
        self.prepare_s = time.perf_counter() - t0
        return True

    def _take_ahead(self, x: np.ndarray) -> _Ahead | None:
        """Return the prepared model if it was made for this sample's neighbourhood and weights."""
        a, self._ahead = self._ahead, None
        if a is None or a.weights is not self._weights:
            return None
        if (abs(x[2] - a.x_lin[2]) > AHEAD_THETA_TOL
                or max(abs(x[0] - a.x_lin[0]), abs(x[1] - a.x_lin[1])) > AHEAD_RHO_TOL):
            self.ahead_misses += 1
            return None
        self.ahead_steps += 1
        return a

    def step(self, x: np.ndarray, x_ref: np.ndarray, tau_measured: np.ndarray | None = None,
             disturbance: float = 0.0) -> MPCResult:
        """One MPC step from the full state x (6,) to desired full states x_ref (Hp, 6).

        ``tau_measured`` (N, 2) and ``disturbance`` (estimated external torque, N m) make the
        model offset-free (see :meth:`Formulation.model`); without them it is the paper's.
        """
        t0 = time.perf_counter()
        if self._pending is not None:
            # Committed here, never half-way through a step.
            self._mode, self._weights = self._pending
            self._pending = None
            self._apply_weights(self._weights)
        x = np.asarray(x, dtype=float).reshape(-1)
        x_ref = np.asarray(x_ref, dtype=float)
        timings = {'linearise': 0.0, 'condense': 0.0, 'qp': 0.0, 'total': 0.0}
        if (x.shape != (M.NX,) or x_ref.shape != (self.hp, M.NX)
                or not math.isfinite(float(x.sum() + x_ref.sum()))):
            return self._fallback(MPCStatus.BAD_INPUT, 0, timings, t0)
        if not self._plausible(x, tau_measured):
            return self._fallback(MPCStatus.BAD_INPUT, 0, timings, t0)
        try:
            return self._solve(x, x_ref, tau_measured, disturbance, timings, t0)
        except (ArithmeticError, ValueError, np.linalg.LinAlgError, RuntimeError):
            # A numerical failure anywhere in linearise/condense/solve is a fallback, never
            # an exception out of the control loop.
            return self._fallback(MPCStatus.SOLVER_ERROR, 0, timings, t0)

    def _plausible(self, x: np.ndarray, tau_measured: np.ndarray | None) -> bool:
        """Refuse states no rig can be in: the QP on them only burns the period."""
        if not 0.0 < x[2] < math.pi:
            return False
        bound = 3.0 * self.limits.tau_max
        t1, t2 = M.cable_tensions(self.p, x[:2], x[2])
        if not (abs(t1) <= bound and abs(t2) <= bound):
            return False
        if tau_measured is None:
            return True
        try:
            m1, m2 = (float(v) for v in tau_measured)
        except (TypeError, ValueError):
            return False
        # NaN readings pass here on purpose: the offset correction ignores them.
        return not (abs(m1) > bound or abs(m2) > bound)

    def _solve(self, x: np.ndarray, x_ref: np.ndarray, tau_measured: np.ndarray | None,
               disturbance: float, timings: dict[str, float], t0: float) -> MPCResult:
        f = self.form
        if self._absolute and self.cfg.recovery_margin > 0.0:
            self._recovery_bounds(float(x[2]))
        u_floor = self._u_lo
        if self._absolute and self.cfg.lower_margin > 0.0:
            # From the current angle only: there the margin leaves at least
            # lower_margin_room of restoring tension either way. Taken from the reference's
            # angles it removed it where the rig was far from them (near 136 deg under the
            # combined faults, a cable held 0.3 N up, trapped: 133.4 deg was then the end).
            # (scalar: the array form cost 80 us of a 450 us step on a slow host)
            m1, m2 = lower_margin(float(x[2]), self.limits.tau_min, self.limits.tau_max,
                                  self.cfg.lower_margin, self.cfg.lower_margin_room)
            u_floor = self._u_lo + self.p.R * np.array((m1, m2))
            self._l[:self._n_u].reshape(self.hu, self.nu)[:] = u_floor
        if self._u_prev is None:
            self._u_prev = f.initial_input(x, tau_measured)
        u_prev = self._u_prev
        xs = f.state(x)

        tau_measured, disturbance = self._offset_correction(x, tau_measured, disturbance)
        ahead = self._take_ahead(x) if self._ahead is not None else None
        if ahead is not None:
            # Linearised at the predicted state; the offset correction is the sample's.
            A, B = ahead.A, ahead.B
            d_c = ahead.d_c.copy()
            d_c[3:] += f.affine_correction(x, tau_measured, disturbance)
            d = ahead.Gamma @ d_c
        else:
            A, B, d = f.model(x, tau_measured, disturbance)
        t1 = time.perf_counter()
        x_next = None
        if self._absolute:
            if self._u_sent:
                # The measurement is delay_compensation samples old: the inputs sent since
                # act on the rig already. Start the prediction where they have taken it.
                xs = xs.copy()
                for u_d in self._u_sent:
                    xs = A @ xs + B @ u_d + d
                    if x_next is None:
                        x_next = xs     # what the next (as old) sample will measure
            if ahead is not None:
                free = ahead.pred.Psi @ xs + ahead.pred.Sigma @ d
                Theta = ahead.pred.Theta
            else:
                pr = self._pred.build(A, B, d, xs)
                free, Theta = pr.free, pr.Theta
        else:
            pr = self._pred.build(A, B, d)
            Theta = pr.Theta
        shift = self._tau_err is not None and tau_measured is not None
        if self._full_state:
            # The formulation state is the full state: no gather (a copy only if shifted).
            T = x_ref.copy() if shift else x_ref
        else:
            T = f.reference(x_ref)
        if shift:
            # Cable references come from tensions through eq. (2) with the nominal k: shift
            # them by the measured tension error so the rig reaches the tensions (and so the
            # stiffness) they stand for, not just the nominal cable lengths.
            T[:, :2] -= self._tau_err / self.p.k
        T = T.reshape(-1)
        hu, nu, n_u = self.hu, self.nu, self._n_u
        if self._absolute:
            # Y = free + Theta_U U; dU' R dU in U (see _apply_weights). The solvers minimise
            # 1/2 x' H x + g' x: 2H for the paper's U' H U, doubled exactly in the Gram.
            if ahead is not None:
                H2 = ahead.H2
                Guu = ahead.grad @ (T - free)
            else:
                H2 = self._pred.weighted_gram(Theta, self._sqrt_qv[:self.nx], 2.0)
                H2 += self._RD2
                Guu = -2.0 * (Theta.T @ (self._qv * (T - free)))
            Guu[:nu] -= 2.0 * self._rv[:nu] * u_prev
        else:
            free = pr.Psi @ xs + pr.gamma @ u_prev + pr.D      # prediction with dU = 0
            W = pr.Theta * self._sqrt_qv[:, None]
            Huu = W.T @ W
            Huu[self._diag] += self._rv
            Guu = -2.0 * (W.T @ (self._sqrt_qv * (T - free)))
            self._l[:n_u] = np.tile(self._u_lo - u_prev, hu)
            self._u[:n_u] = np.tile(self._u_hi - u_prev, hu)
        row = n_u
        if self._rate is not None:
            self._l[row:row + n_u] = -np.tile(self._rate, hu)
            self._u[row:row + n_u] = np.tile(self._rate, hu)
            row += n_u
        if self._state_rows:
            H = self._H          # slack row/column stay zero but for the diagonal
            H[:n_u, :n_u] = Huu
            G = np.append(Guu, 0.0)
            # Slack weights relative to the problem's own curvature, so that the scaled QP
            # stays balanced whatever the mode; the linear part makes the penalty exact.
            w = float(np.max(Huu[self._diag] * self._scale[:n_u] ** 2)) / _SLACK_SCALE ** 2
            H[-1, -1] = w
            G[-1] = _SLACK_PENALTY * w * _SLACK_SCALE
            K, k0 = tension_map(self.p, x)
            # Tensions of all predicted states: blockdiag(K) (free + Theta dU) + k0. K acts
            # on (rho1, rho2, theta) with K = [[k, 0, -f1], [0, k, f2]]: elementwise on the
            # state rows of Theta instead of Hp small products.
            nt = 2 * self.hp
            Y3 = free.reshape(self.hp, self.nx)[:, :3]
            tau_free = (Y3 @ K.T + k0).reshape(-1)
            T3 = pr.Theta.reshape(self.hp, self.nx, n_u)
            KTh = self._C[row:row + nt, :n_u].reshape(self.hp, 2, n_u)
            np.multiply(T3[:, 0], K[0, 0], out=KTh[:, 0])
            KTh[:, 0] += K[0, 2] * T3[:, 2]
            np.multiply(T3[:, 1], K[1, 1], out=KTh[:, 1])
            KTh[:, 1] += K[1, 2] * T3[:, 2]
            self._C[row + nt:row + 2 * nt, :n_u] = self._C[row:row + nt, :n_u]
            # A hair inside, so that the solver's tolerance cannot put the plan outside.
            m = self.cfg.tension_margin + 1e-6
            lo_t, hi_t = self._theta_range
            if not lo_t <= x[2] <= hi_t:
                # Outside the range the limits hold, the slack alone would only keep the
                # violation least, never bring the end effector back.
                m -= self.cfg.recovery_margin
                self.recovery_steps += 1
            self._l[row:row + nt] = self.limits.tau_min + m - tau_free
            self._u[row + nt:row + 2 * nt] = self.limits.tau_max - m - tau_free
        elif not self._absolute:
            H, G = Huu, Guu
        else:
            G = Guu
        if not self._absolute:
            # The solvers minimise 1/2 x' H x + g' x: pass 2H for the paper's dU' H dU.
            H2 = 2.0 * H
        # One sum: NaN and inf propagate (an overflow to inf is a fallback too).
        if not math.isfinite(float(H2.sum() + G.sum())):
            return self._fallback(MPCStatus.NOT_FINITE, 0, timings, t0)
        x0, z0 = self._warm_start()
        # The input-limit rows never change; only tension rows follow the linearisation.
        # Asked of the QP, not remembered here: a solve that never reached it (a replaced or
        # failing solver) must not leave it without C for good.
        C = self._C if (self._state_rows or not self._qp.has_constraint_matrix) else None
        t2 = time.perf_counter()
        sol = self._qp.solve(H2, G, C, self._l, self._u, x0, z0)
        t3 = time.perf_counter()
        timings.update(linearise=t1 - t0, condense=t2 - t1, qp=t3 - t2)
        if sol.status != QPStatus.SOLVED:
            return self._fallback(_FROM_QP[sol.status], sol.iterations, timings, t0)
        v = sol.x[:n_u].reshape(hu, nu)
        # Solver tolerance may leave inputs a hair outside; clipping keeps the plan feasible.
        # (two ufuncs: np.clip's Python wrapper costs more than the clipping)
        u_abs = np.minimum(np.maximum(v if self._absolute else u_prev + np.cumsum(v, axis=0),
                                      u_floor), self._u_hi)
        du = np.empty_like(u_abs)
        du[0] = u_abs[0] - u_prev
        np.subtract(u_abs[1:], u_abs[:-1], out=du[1:])
        # With Hu = Hp nothing is held: the plan's inputs are u_abs itself (never mutated).
        u_plan = u_abs if self._hold_identity else u_abs[self._hold]
        y = (free + Theta @ (u_abs if self._absolute else du).reshape(-1)).reshape(
            self.hp, self.nx)
        K, k0 = tension_map(self.p, x)
        tau_plan = y[:, :3] @ K.T + k0
        slack = float(sol.x[-1]) if self._state_rows else 0.0
        plan = Plan(du, u_plan, y, tau_plan, slack if slack > 1e-6 else 0.0)
        self._last_du, self._last_z = sol.x, sol.z
        self._last_plan, self._plan_age = plan, 0
        self._u_prev = u_abs[0].copy()
        if self._absolute:
            self._x_next = y[0].copy() if x_next is None else x_next
        if self.cfg.delay_compensation > 0:
            self._u_sent = (self._u_sent + [self._u_prev])[-self.cfg.delay_compensation:]
        self.steps += 1
        tau_sp = self._tension_setpoint(plan, 0)
        timings['total'] = time.perf_counter() - t0
        return MPCResult(self._u_prev.copy(), tau_sp, self._motor_velocity(self._u_prev), plan,
                         MPCStatus.OK, '', sol.iterations, timings)

    def _recovery_bounds(self, theta: float) -> None:
        """Widen the input box by recovery_margin while theta is outside the holdable range."""
        tol = self.cfg.sensor_tolerance
        lo, hi = self._theta_range
        outside = not lo <= theta <= hi
        if outside == self._recovering:
            return
        self._recovering = outside
        extra = self.cfg.recovery_margin if outside else 0.0
        R, lim = self.p.R, self.limits
        self._u_lo = np.full(self.nu, R * (lim.tau_min - tol - extra))
        self._u_hi = np.full(self.nu, R * (lim.tau_max + tol + extra))
        n_u = self.hu * self.nu
        self._l[:n_u] = np.tile(self._u_lo, self.hu)
        self._u[:n_u] = np.tile(self._u_hi, self.hu)
        self.recoveries += outside

    def _offset_correction(self, x: np.ndarray, tau_measured: np.ndarray | None,
                           disturbance: float) -> tuple[np.ndarray | None, float]:
        """Low-pass the model's tension error so load-cell noise does not reach the plan."""
        if not self.cfg.offset_free or tau_measured is None:
            return None, 0.0
        tau_measured = np.asarray(tau_measured, dtype=float)
        if not math.isfinite(float(tau_measured[0] + tau_measured[1])):
            return None, 0.0
        tau_model = M.cable_tensions(self.p, x[:2], x[2])
        err = tau_measured - tau_model
        a = self.cfg.sample_time / (self.cfg.sample_time + self.cfg.offset_filter_time)
        self._tau_err = err if self._tau_err is None else self._tau_err + a * (err - self._tau_err)
        return tau_model + self._tau_err, (disturbance if math.isfinite(disturbance) else 0.0)

    def _warm_start(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        if self.cfg.solver.backend == 'daqp' or self._starts is not None:
            # DAQP starts from its previous working set by itself; a blocked plan has no
            # one-step shift.
            return None, None
        if self._last_du is None or not np.any(self._last_z):
            # Nothing was binding: proxsuite's cold guess (the equality-constrained, here the
            # unconstrained, optimum) is then most likely the answer and beats any shift.
            return None, None
        # The previous plan shifted by one step: du_{k+j} ~ du_{(k-1)+(j+1)}, last one zero
        # (absolute inputs: the last one held).
        x0 = np.zeros(self._n_var)
        x0[:self._n_u - self.nu] = self._last_du[self.nu:self._n_u]
        x0[self._n_u:] = self._last_du[self._n_u:]
        if self._absolute:
            x0[self._n_u - self.nu:self._n_u] = self._last_du[self._n_u - self.nu:self._n_u]
        z0 = np.empty_like(self._last_z)
        start = 0
        for width, size in self._blocks:
            seg = self._last_z[start:start + size]
            z0[start:start + size - width] = seg[width:]
            z0[start + size - width:start + size] = 0.0
            start += size
        return x0, z0

    def _tension_setpoint(self, plan: Plan, shift: int) -> np.ndarray | None:
        if self.form.name == 'velocity':
            return None
        lo, hi = self._u_lo[0] / self.p.R, self._u_hi[0] / self.p.R
        if self.form.name == 'torque' and self.cfg.tension_conversion == 'static':
            u0, u1 = plan.u[min(shift, self.hp - 1)].tolist()
            t0, t1 = u0 / self.p.R, u1 / self.p.R
        else:
            t0, t1 = plan.tau[min(shift + self.cfg.tension_lookahead - 1, self.hp - 1)].tolist()
        tau = np.array([min(max(t0, lo), hi), min(max(t1, lo), hi)])
        self._last_tau_sp = tau
        return tau.copy()

    def _motor_velocity(self, u: np.ndarray) -> np.ndarray | None:
        if self.form.name != 'velocity':
            return None
        return u / self.p.R

    def _fallback(self, status: MPCStatus, iterations: int, timings: dict[str, float],
                  t0: float) -> MPCResult:
        # Never NaN: replay the previous plan while it lasts, else hold the last input.
        self._last_du = None
        self._last_z = None
        self._x_next = None      # no prediction to prepare the next step at
        plan = self._last_plan
        if plan is not None and self._plan_age + 1 < self.hp:
            self._plan_age += 1
            j = self._plan_age
            u = plan.u[j].copy()
            self._u_prev = u.copy()
            tau_sp = self._tension_setpoint(plan, j)
            kind = 'shifted'
        else:
            self._last_plan = None
            if self._u_prev is None:
                # No state to start from either: the middle of the admissible range.
                self._u_prev = 0.5 * (self._u_lo + self._u_hi)
                if self.form.name == 'velocity':
                    self._u_prev = np.zeros(self.nu)
            u = self._u_prev.copy()
            if self.form.name == 'velocity':
                tau_sp = None
            elif self._last_tau_sp is not None:
                tau_sp = self._last_tau_sp.copy()
            else:
                tau_sp = np.clip(u / self.p.R, self.limits.tau_min, self.limits.tau_max)
            plan = None
            kind = 'hold'
            if self.form.name == 'velocity':
                # Holding a velocity is not holding still.
                u = np.zeros(self.nu)
                self._u_prev = u.copy()
        if self.cfg.delay_compensation > 0:
            self._u_sent = (self._u_sent + [u.copy()])[-self.cfg.delay_compensation:]
        timings['total'] = time.perf_counter() - t0
        return MPCResult(u, tau_sp, self._motor_velocity(u), plan, status, kind, iterations,
                         timings)


def lower_margin(theta: float, tau_min: float, tau_max: float, margin: float,
                 room_reserve: float) -> tuple[float, float]:
    """N to keep each cable above ``tau_min`` at the angle ``theta`` (rad), per cable.

    At rest at theta the tensions satisfy ``tau2 / tau1 = tan(theta / 2)`` (eq. 4), so with both
    inside [tau_min, tau_max] cable 1 can rise to ``min(tau_max, tau_max / r)`` and cable 2 to
    ``min(tau_max, r tau_max)``, ``r = tan(theta / 2)``. The room above ``tau_min`` less
    ``room_reserve``, clipped to [0, margin]: the full margin where the band is wide, none
    where it is narrow (at 45 deg cable 2 has 0.14 N of room) or outside the range.
    """
    r = max(math.tan(0.5 * theta), 1e-9)
    room1 = min(tau_max, tau_max / r) - tau_min - room_reserve
    room2 = min(tau_max, r * tau_max) - tau_min - room_reserve
    return min(max(room1, 0.0), margin), min(max(room2, 0.0), margin)


def with_mode(cfg: MPCConfig, mode: str) -> MPCConfig:
    """Return a copy of cfg starting in another preset; ConfigError if unknown."""
    if mode not in cfg.presets:
        raise ConfigError(f'mpc_controller.mode {mode!r} is not a preset; known: '
                          f'{sorted(cfg.presets)}')
    return replace(cfg, mode=mode)
