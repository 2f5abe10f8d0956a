# SPDX-License-Identifier: Apache-2.0
"""Inner cable-tension loop C_tau of the torque formulation (paper Fig. 2).

Each cable is an integrator from motor velocity to tension: with the end effector still,
``d tau_i / dt = k R alpha_dot_i`` (4.8 N/s per rad/s with k = 480 N/m, R = 0.01 m). A discrete
PI on the tension error therefore closes a loop of crossover ``omega_c ~ k R kp``; the
integral removes what the angle's motion and the drives' friction add. The set-point rate is
fed forward through the same plant gain, so a ramping set-point does not need an error to
be followed. Output: motor (pulley-shaft) velocity commands (rad/s), limited in velocity and
acceleration, with back-calculation anti-windup against both limits.

After a gap in the loop (a measurement more than ``recovery_gap_cycles`` periods after the one
it last stepped on, or :meth:`TensionController.recover`, e.g. when set-points return after a
stop) the loop does not servo at once onto the set-point it is given: meanwhile the drives
held a stale velocity or stood, the set-point moved on, and the tension error is what the gap
left, not what the controller asked for. Proportional action on it was the 10x command spike
of a starved graph (issue 18). Instead the loop restarts from the measured tension and blends
its set-point linearly into the given one over ``recovery_time`` seconds, then follows it as
usual. A gap costs tracking, never a command far beyond what a trajectory needs. (A slew-rate
limit instead would never end while the MPC asks for more than it allows: the rate-limited
cascade went unstable after long outages.)

A command that acts late weakens the loop's margin: with crossover ``k R kp`` (38 rad/s) a
command applied one period late (the nominal case) leaves ~65 deg of phase margin, one applied
four periods late ~15 deg, and beyond that the loop oscillates; on a starved graph it did.
``step(..., delay_periods=D)``: the command will act ``D`` periods after its measurement
(the node counts them from the measurement's age); ``kp`` and ``ki`` are divided by ``D``,
which keeps the crossover times the delay, and so the margin, as designed. D = 1 (the
default) is the loop as designed.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
import math
from typing import Any

import numpy as np

from tensegrity_mpc.model import ConfigError, MechanismParams


def _num(name: str, value: Any, lo: float, strict: bool) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ConfigError(f'tension_loop.{name} must be a number, got {value!r}')
    v = float(value)
    if not math.isfinite(v) or v < lo or (strict and v == lo):
        raise ConfigError(f'tension_loop.{name} must be finite and {">" if strict else ">="} '
                          f'{lo}, got {value!r}')
    return v


@dataclass(frozen=True)
class TensionControlConfig:
    """Gains and limits of the tension loop (SI; velocities at the motor/pulley shaft)."""

    kp: float = 8.0                       # rad/s per N
    ki: float = 80.0                      # rad/s per N s
    feedforward: float = 0.0              # share of the set-point rate fed forward, 0..1
    max_motor_velocity: float = 30.0      # pulley rad/s
    max_motor_acceleration: float = 3000.0  # rad/s^2
    antiwindup_gain: float = 1.0          # back-calculation gain, in units of ki / kp
    cable_stiffness: float = 480.0        # k (N/m), for the feedforward
    pulley_radius: float = 0.01           # R (m), for the feedforward
    tau_min: float = 4.0                  # N, tension limits (from the limits section)
    tau_max: float = 10.0
    yield_at_limits: bool = True          # hold the motor when the set-point sits on a limit
    # After a gap: blend from the measured tension into the set-point over this time (s)
    recovery_time: float = 0.1
    # a measurement more than this many periods (+ half a period of jitter) after the last
    # one stepped on starts a recovery; 4: the drives' watchdog (5 periods) has stopped them
    recovery_gap_cycles: float = 4.0
    sensor_tolerance: float = 0.0         # N the set-points may pass the limits (mpc.py)
    # N more they may pass them while the end effector is outside the range the limits hold
    # (mpc_controller.recovery_margin): the node's clamp lets that through
    recovery_margin: float = 0.0
    # samples of transport delay the measurements are known to have (mpc_controller.
    # delay_compensation): the gains are divided as for a command that many periods late
    measurement_delay: float = 0.0
    yield_band: float = 1e9               # N beyond a limit set-point the loop still yields
    # N below a lower-limit set-point the loop still yields; a reading further below is a
    # cable sagging towards slack, wound back in (issue 15: catching up after a gap)
    yield_band_low: float = 1e9
    # with commands acting late, serve a reading beyond a limit from the limit (issue 18)
    late_yield_from_limit: bool = True

    def __post_init__(self) -> None:
        for name, lo, strict in (('kp', 0.0, True), ('ki', 0.0, False),
                                 ('feedforward', 0.0, False),
                                 ('max_motor_velocity', 0.0, True),
                                 ('max_motor_acceleration', 0.0, True),
                                 ('antiwindup_gain', 0.0, False),
                                 ('cable_stiffness', 0.0, True), ('pulley_radius', 0.0, True),
                                 ('tau_min', 0.0, True), ('tau_max', 0.0, True),
                                 ('recovery_time', 0.0, False),
                                 ('recovery_gap_cycles', 1.0, False),
                                 ('sensor_tolerance', 0.0, False),
                                 ('recovery_margin', 0.0, False),
                                 ('measurement_delay', 0.0, False), ('yield_band', 0.0, False),
                                 ('yield_band_low', 0.0, False)):
            object.__setattr__(self, name, _num(name, getattr(self, name), lo, strict))
        if self.measurement_delay != int(self.measurement_delay):
            raise ConfigError('tension_loop.measurement_delay is a number of samples, got '
                              f'{self.measurement_delay!r}')
        if self.tau_min >= self.tau_max:
            raise ConfigError(f'tension_loop: tau_min ({self.tau_min}) must be < tau_max '
                              f'({self.tau_max})')
        if not isinstance(self.late_yield_from_limit, bool):
            raise ConfigError('tension_loop.late_yield_from_limit must be true or false, got '
                              f'{self.late_yield_from_limit!r}')
        if not isinstance(self.yield_at_limits, bool):
            raise ConfigError('tension_loop.yield_at_limits must be true or false, got '
                              f'{self.yield_at_limits!r}')
        if self.feedforward > 1.0:
            raise ConfigError(f'tension_loop.feedforward must be <= 1, got {self.feedforward}')

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> TensionControlConfig:
        """Build from ``load_params('tension_loop')``; k and R come from ``mechanism``."""
        known = ('kp', 'ki', 'feedforward', 'max_motor_velocity', 'max_motor_acceleration',
                 'antiwindup_gain', 'yield_at_limits', 'recovery_time', 'recovery_gap_cycles',
                 'sensor_tolerance', 'recovery_margin', 'measurement_delay', 'yield_band',
                 'yield_band_low', 'late_yield_from_limit')
        kw = {k: params[k] for k in known if k in params}
        mech = MechanismParams.from_dict(params.get('mechanism') or {})
        lim = params.get('limits') or {}
        kw.update({k: lim[k] for k in ('tau_min', 'tau_max') if k in lim})
        return cls(cable_stiffness=mech.k, pulley_radius=mech.R, **kw)

    def bandwidth(self) -> float:
        """Continuous-time crossover of the proportional loop, k R kp (rad/s)."""
        return self.cable_stiffness * self.pulley_radius * self.kp


def _from_limit(r: float, e: float, s: float, m: float, kp: float, c: float, hi: float,
                lo: float, yb: float, ybl: float) -> tuple[float, float]:
    """Return (output, error) of a cable whose reading beyond a limit is served from it.

    The error is the set-point's distance inside the limit (0 on it: hold), and the output
    goes no further than its proportional part: continuous in the set-point, at most kp per
    N of set-point change. Inside the limits: ``(r, e)`` unchanged.
    """
    if hi < m < max(s, hi) + yb:                  # above tau_max: unwind no further
        e = min(s - hi, 0.0)
        return max(kp * e + c, kp * e), e
    if min(s, lo) - ybl < m < lo:                 # below tau_min: wind in no further
        e = max(s - lo, 0.0)
        return min(kp * e + c, kp * e), e
    return r, e


class TensionController:
    """Discrete PI tension controller with feedforward, limits and anti-windup (two cables).

    Args:
        cfg: gains and limits.
        sample_time: control period (s).

    """

    def __init__(self, cfg: TensionControlConfig, sample_time: float) -> None:
        if not (math.isfinite(sample_time) and sample_time > 0.0):
            raise ConfigError(f'sample_time must be finite and > 0, got {sample_time!r}')
        self.cfg = cfg
        self.ts = float(sample_time)
        self._plant_gain = cfg.cable_stiffness * cfg.pulley_radius   # N/s per rad/s
        self.recoveries = 0          # recoveries started (gaps), over the controller's life
        self.reset()

    def reset(self, motor_velocity: np.ndarray | None = None) -> None:
        """Clear the integrators; the acceleration limit starts from ``motor_velocity``."""
        self._integral = np.zeros(2)
        self._prev_out = (np.zeros(2) if motor_velocity is None
                          else np.asarray(motor_velocity, dtype=float).copy())
        self._prev_sp: np.ndarray | None = None
        self._last_t: float | None = None
        self._sp_from: np.ndarray | None = None  # measured tension at the recovery's start
        self._blend = 0                           # recovery steps done
        self._recover_next = False

    def recover(self) -> None:
        """Restart the next step from the measured tension (a gap in the loop), see module."""
        self._recover_next = True

    @property
    def recovering(self) -> bool:
        """True while the set-point is slewed after a gap."""
        return self._sp_from is not None or self._recover_next

    @property
    def integral(self) -> np.ndarray:
        """Integrator state (rad/s), a copy."""
        return self._integral.copy()

    def step(self, tau_setpoint: np.ndarray, tau_measured: np.ndarray,
             velocity_feedforward: np.ndarray | None = None,
             t: float | None = None, delay_periods: int = 1) -> np.ndarray:
        """Return the motor velocity command (pulley rad/s, (2,)) for this period.

        ``velocity_feedforward`` (rad/s) is added before the limits, e.g. the cable velocity
        a plan predicts divided by R. Non-finite inputs stop the motors (zero command through
        the acceleration limit) and leave the integrators untouched. ``t`` (s), the
        measurement's time: a gap of more than ``recovery_gap_cycles`` periods since the last
        step starts a recovery; ``delay_periods``: periods between the measurement and the
        period this command acts in, the gains are divided by it (module docstring).
        """
        cfg = self.cfg
        sp = np.asarray(tau_setpoint, dtype=float).reshape(2)
        meas = np.asarray(tau_measured, dtype=float).reshape(2)
        if t is not None:
            if (self._last_t is not None
                    and t - self._last_t > (cfg.recovery_gap_cycles + 0.5) * self.ts):
                self._recover_next = True
            self._last_t = t
        sp = self._slewed(sp, meas)
        ff = np.zeros(2)
        if velocity_feedforward is not None:
            ff = np.asarray(velocity_feedforward, dtype=float).reshape(2)
        # Two cables: plain floats, a tenth of the cost of two-element numpy arithmetic in
        # the lockstep loop.
        s0, s1, m0, m1, f0, f1 = (float(sp[0]), float(sp[1]), float(meas[0]), float(meas[1]),
                                  float(ff[0]), float(ff[1]))
        if not math.isfinite(s0 + s1 + m0 + m1 + f0 + f1):
            return self._limit(np.zeros(2))
        if self._prev_sp is not None and cfg.feedforward > 0.0:
            gain = cfg.feedforward / (self.ts * self._plant_gain)
            f0 += gain * (s0 - float(self._prev_sp[0]))
            f1 += gain * (s1 - float(self._prev_sp[1]))
        self._prev_sp = sp
        i0, i1 = float(self._integral[0]), float(self._integral[1])
        e0, e1 = s0 - m0, s1 - m1
        # a known transport delay of the measurements makes every command that much later
        slow = 1.0 / max(1, int(delay_periods), 1 + int(cfg.measurement_delay))
        kp, ki = cfg.kp * slow, cfg.ki * slow
        r0, r1 = kp * e0 + i0 + f0, kp * e1 + i1 + f1
        if cfg.yield_at_limits:
            # A set-point on a limit means the MPC asks for more than the cables may give.
            # Servoing the tension back onto the limit would then cancel the springs'
            # restoring stiffness (a tension-servoed cable has none) and, where the band is
            # narrow (45 deg) and the load cells a little off, the mechanism falls away.
            # Hold the motor instead and let the spring carry the excursion.
            eps = 1e-6 * cfg.tau_max
            tol = cfg.sensor_tolerance
            hi, lo = cfg.tau_max + tol - eps, cfg.tau_min - tol + eps
            # Only so far below the lower limit, though: a cable sagging further is on its
            # way to slack (after a gap, catching up), and winding it in restores the
            # spring. Above the upper limit the yield stays whole (yield_band): servoing
            # that cable back let the combined faults of test_faults_limits slacken cables.
            yb = cfg.yield_band
            ybl = min(yb, cfg.yield_band_low)
            # late: this step's commands (delay_periods), not a configured measurement delay
            if int(delay_periods) > 1 and cfg.late_yield_from_limit:
                # Commands acting late (a starved loop): a reading beyond a limit is served
                # from the limit, not from the reading, so that the command is continuous in
                # the set-point. A starved MPC's set-points toggle on and off the limit; the
                # switch between holding and servoing the whole excursion (with the
                # integrator released) swung the command 0 <-> 25 rad/s (issue 18). On time
                # the loop keeps servoing the reading, which issue 15's recovery needs.
                r0, e0 = _from_limit(r0, e0, s0, m0, kp, i0 + f0, hi, lo, yb, ybl)
                r1, e1 = _from_limit(r1, e1, s1, m1, kp, i1 + f1, hi, lo, yb, ybl)
            elif s0 >= hi and s0 < m0 < s0 + yb:          # would unwind
                r0, e0 = max(r0, 0.0), 0.0
            elif s0 <= lo and s0 - ybl < m0 < s0:         # would wind in
                r0, e0 = min(r0, 0.0), 0.0
            if s1 >= hi and s1 < m1 < s1 + yb:
                r1, e1 = max(r1, 0.0), 0.0
            elif s1 <= lo and s1 - ybl < m1 < s1:
                r1, e1 = min(r1, 0.0), 0.0
        out = self._limit(np.array([r0, r1]))
        # Back-calculation: while a limit cuts the output, bleed the integrator towards
        # what the limit allows instead of letting it wind up.
        aw = cfg.antiwindup_gain * cfg.ki / cfg.kp
        self._integral[0] = i0 + self.ts * (ki * e0 + aw * (float(out[0]) - r0))
        self._integral[1] = i1 + self.ts * (ki * e1 + aw * (float(out[1]) - r1))
        return out

    def _slewed(self, sp: np.ndarray, meas: np.ndarray) -> np.ndarray:
        """Return the set-point to servo on: ``sp``, or the recovery's blend into it."""
        n = int(math.ceil(self.cfg.recovery_time / self.ts - 1e-9))
        if self._recover_next and math.isfinite(float(meas[0] + meas[1])):
            self._recover_next = False
            if n > 0:
                self.recoveries += 1
                self._sp_from = np.clip(meas, self.cfg.tau_min, self.cfg.tau_max)
                self._blend = 0
                self._prev_sp = None       # no feedforward of the jump
        if self._sp_from is None or not math.isfinite(float(sp[0] + sp[1])):
            return sp
        self._blend += 1
        if self._blend >= n:
            self._sp_from = None           # blended in: follow the set-point again
            return sp
        w = self._blend / n
        return (1.0 - w) * self._sp_from + w * sp

    def _limit(self, v: np.ndarray) -> np.ndarray:
        cfg = self.cfg
        vmax = cfg.max_motor_velocity
        dv = cfg.max_motor_acceleration * self.ts
        out = np.empty(2)
        for i in (0, 1):
            w = min(max(float(v[i]), -vmax), vmax)
            p = float(self._prev_out[i])
            out[i] = min(max(w, p - dv), p + dv)
        self._prev_out = out
        return out.copy()
