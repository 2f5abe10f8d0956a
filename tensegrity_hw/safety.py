# SPDX-License-Identifier: Apache-2.0
"""Actuator-side safety of the rig, independent of the controller.

Plain logic, evaluated once per cycle by the rig on the cycle thread:

* command watchdog: no fresh ``motor_velocity_command`` for ``watchdog_cycles`` -> target 0
  (not a trip: the drives stay enabled and hold);
* velocity clamp to ``max_velocity`` (counted);
* swing guard (``swing_guard``, :class:`SwingGuard`): a command after which the end
  effector, the drives then stopped, would swing a tension out of [``swing_tau_min``,
  ``swing_tau_max``] or the angle out of [``swing_theta_min``, ``swing_theta_max``] is
  scaled back (counted); it acts before the trips below would, which only stop the rig;
* trips, latched until :meth:`SafetyMonitor.clear` (``recover`` or a lifecycle transition),
  each making the rig quick-stop the drives: tension below ``tau_slack`` (armed once that
  cable has been taut) or above ``tau_overload``, angle outside [theta_min, theta_max], drive
  FAULT or EMCY, heartbeat older than ``heartbeat_factor`` x the producer time, bus-off /
  error-passive error frames, failed sends, wrong-length sensor frames, sensor status bits,
  sensor or drive data stale (counter / TPDO not new) for ``stale_cycles`` cycles in a row.

A trip never clears itself: :meth:`clear` succeeds only when the inputs of the last cycle
are healthy, and even then the rig restarts from zero velocity.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from enum import Enum
import math
from typing import NamedTuple, Optional


class TripReason(Enum):
    """Why the rig stopped."""

    DRIVE_FAULT = 'drive fault'
    EMCY = 'emergency message'
    HEARTBEAT_LOST = 'heartbeat lost'
    BUS_OFF = 'bus off'
    ERROR_PASSIVE = 'error passive'
    SEND_FAILED = 'CAN send failed'
    SLACK = 'cable slack'
    OVERLOAD = 'cable overload'
    ANGLE_RANGE = 'angle out of range'
    STALE_SENSOR = 'stale sensor data'
    STALE_DRIVE = 'stale drive data'
    SENSOR_FRAME = 'malformed sensor frame'
    SENSOR_STATUS = 'sensor status error'


class Trip(NamedTuple):
    """A latched trip."""

    reason: TripReason
    detail: str
    time: float          # monotonic (s)


@dataclass(frozen=True)
class SafetyLimits:
    """Thresholds of the actuator-side checks (SI units)."""

    max_velocity: float = 30.0          # |pulley velocity| clamp (rad/s)
    watchdog_cycles: int = 5            # command older than this many cycles -> 0
    tau_slack: float = 1.0              # N
    tau_overload: float = 20.0          # N
    theta_min: float = math.radians(20.0)
    theta_max: float = math.radians(160.0)
    heartbeat_factor: float = 3.0       # lost after factor x producer time
    stale_cycles: int = 5               # consecutive stale cycles before a trip
    swing_guard: bool = False           # scale back commands that would swing out of the band
    # N, lowest tension of the predicted swing: 2 N above tau_slack, as the sample is a cycle
    # old and the drives lag (on the emulated rig the prediction misses by up to ~1.5 N).
    swing_tau_min: float = 3.0
    swing_tau_max: float = 15.0         # N, highest
    # Feasible range of the [4, 10] N limits (43.6, 136.4 deg) widened by 3 deg.
    swing_theta_min: float = math.radians(40.6)
    swing_theta_max: float = math.radians(139.4)
    swing_deceleration: float = 500.0   # pulley rad/s^2 the drives surely reach
    # The drives follow a command until the next SYNC; a stalled cycle thread sends it late.
    swing_hold_cycles: int = 2

    def __post_init__(self) -> None:
        if not (self.max_velocity > 0 and math.isfinite(self.max_velocity)):
            raise ValueError(f'max_velocity must be finite and > 0, got {self.max_velocity!r}')
        # Every trip threshold must be finite: NaN compares False and inf is never reached,
        # so either would switch the trip off without a word.
        for name in ('tau_slack', 'tau_overload', 'theta_min', 'theta_max', 'heartbeat_factor'):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f'{name} must be finite, got {getattr(self, name)!r}')
        if not 0.0 <= self.tau_slack < self.tau_overload:
            raise ValueError(f'need 0 <= tau_slack ({self.tau_slack}) < tau_overload '
                             f'({self.tau_overload})')
        if not self.theta_min < self.theta_max:
            raise ValueError(f'need theta_min ({self.theta_min}) < theta_max ({self.theta_max})')
        for name in ('watchdog_cycles', 'stale_cycles'):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f'{name} must be an integer >= 1, got {v!r}')
        if self.heartbeat_factor < 1.0:
            raise ValueError(f'heartbeat_factor must be >= 1, got {self.heartbeat_factor!r}')
        if not isinstance(self.swing_guard, bool):
            raise ValueError(f'swing_guard must be true or false, got {self.swing_guard!r}')
        for name in ('swing_tau_min', 'swing_tau_max', 'swing_theta_min', 'swing_theta_max',
                     'swing_deceleration'):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f'{name} must be finite, got {getattr(self, name)!r}')
        _check_swing_band('', 'swing_', self.swing_tau_min, self.swing_tau_max,
                          self.swing_theta_min, self.swing_theta_max)
        if self.swing_deceleration <= 0.0:
            raise ValueError(f'swing_deceleration must be > 0, got {self.swing_deceleration!r}')
        if isinstance(self.swing_hold_cycles, bool) or not isinstance(
                self.swing_hold_cycles, int) or self.swing_hold_cycles < 1:
            raise ValueError(f'swing_hold_cycles must be an integer >= 1, got '
                             f'{self.swing_hold_cycles!r}')

    def swing(self, mechanism, sample_time: float) -> Optional[SwingGuard]:
        """Return the swing guard of these limits (None if off)."""
        guard = SwingGuard.for_mechanism(
            mechanism, sample_time, tau_min=self.swing_tau_min, tau_max=self.swing_tau_max,
            theta_min=self.swing_theta_min, theta_max=self.swing_theta_max,
            deceleration=self.swing_deceleration, hold_periods=self.swing_hold_cycles)
        return guard if self.swing_guard else None


class DeviceHealth(NamedTuple):
    """One device's inputs to the safety check in one cycle."""

    name: str
    heartbeat_age: float          # s since the last heartbeat (inf if never)
    heartbeat_period: float       # producer time (s)
    fresh: bool                   # its process data of this cycle arrived
    fault: Optional[str]          # drive FAULT / status error text, None if healthy
    emcy: Optional[str]           # a new EMCY since the last cycle (text), None if none


class SafetyInputs(NamedTuple):
    """Everything the safety check looks at in one cycle."""

    now: float
    tau: Sequence[float]
    theta: float
    sensors_valid: bool           # sensor data received at least once
    devices: Sequence[DeviceHealth]
    bus_off: bool
    error_passive: bool
    send_failed: Optional[str]
    wrong_length_frames: int      # total so far


class SafetyMonitor:
    """Latching safety check plus command watchdog, clamp and swing guard."""

    def __init__(self, limits: SafetyLimits, swing: Optional[SwingGuard] = None) -> None:
        self.limits = limits
        self.swing = swing
        self.trip: Optional[Trip] = None
        self.trip_count = 0
        self.clamped = 0
        self.watchdog_zeroed = 0
        self.swing_limited = 0
        self._stale: dict[str, int] = {}
        self._taut = [False, False]
        self._wrong_length_seen = 0
        self._last_problem: Optional[tuple[TripReason, str]] = None

    def rearm(self) -> None:
        """Reset the slack arming and stale counters (start of activation)."""
        self._taut = [False, False]
        self._stale.clear()

    def problems(self, inp: SafetyInputs) -> Optional[tuple[TripReason, str]]:
        """Return the first problem in this cycle's inputs, None if healthy."""
        lim = self.limits
        if inp.bus_off:
            return TripReason.BUS_OFF, 'CAN controller reported bus off'
        if inp.error_passive:
            return TripReason.ERROR_PASSIVE, 'CAN controller reported error passive'
        if inp.send_failed:
            return TripReason.SEND_FAILED, inp.send_failed
        for d in inp.devices:
            if d.fault:
                reason = TripReason.SENSOR_STATUS if 'sensor' in d.name else TripReason.DRIVE_FAULT
                return reason, f'{d.name}: {d.fault}'
            if d.emcy:
                return TripReason.EMCY, f'{d.name}: EMCY {d.emcy}'
            if d.heartbeat_age > lim.heartbeat_factor * d.heartbeat_period:
                return TripReason.HEARTBEAT_LOST, (
                    f'{d.name}: no heartbeat for {d.heartbeat_age * 1e3:.0f} ms '
                    f'(> {lim.heartbeat_factor:g} x {d.heartbeat_period * 1e3:.0f} ms)')
            n = 0 if d.fresh else self._stale.get(d.name, 0) + 1
            self._stale[d.name] = n
            if n >= lim.stale_cycles:
                reason = TripReason.STALE_SENSOR if 'sensor' in d.name else TripReason.STALE_DRIVE
                return reason, f'{d.name}: no new data for {n} cycles'
        if inp.wrong_length_frames > self._wrong_length_seen:
            self._wrong_length_seen = inp.wrong_length_frames
            return TripReason.SENSOR_FRAME, (f'{inp.wrong_length_frames} sensor frame(s) of '
                                             'the wrong length')
        if not inp.sensors_valid:
            return None
        for i, tau in enumerate(inp.tau):
            if not math.isfinite(tau):
                return TripReason.SENSOR_STATUS, f'tension {i + 1} is {tau}'
            if tau > lim.tau_overload:
                return TripReason.OVERLOAD, (f'cable {i + 1}: {tau:.2f} N > '
                                             f'{lim.tau_overload:g} N')
            if tau > lim.tau_slack:
                self._taut[i] = True
            elif self._taut[i]:
                return TripReason.SLACK, f'cable {i + 1}: {tau:.2f} N < {lim.tau_slack:g} N'
        if not lim.theta_min <= inp.theta <= lim.theta_max:
            return TripReason.ANGLE_RANGE, (
                f'theta = {math.degrees(inp.theta):.2f} deg outside '
                f'[{math.degrees(lim.theta_min):.1f}, {math.degrees(lim.theta_max):.1f}] deg')
        return None

    def check(self, inp: SafetyInputs) -> Optional[Trip]:
        """Evaluate one cycle; return the trip if this cycle caused one (latched)."""
        problem = self.problems(inp)
        self._last_problem = problem
        if problem is None or self.trip is not None:
            return None
        self.trip = Trip(problem[0], problem[1], inp.now)
        self.trip_count += 1
        return self.trip

    def clear(self) -> Optional[str]:
        """Clear the latched trip if the last cycle was healthy; return why not, else None."""
        if self._last_problem is not None:
            return f'{self._last_problem[0].value}: {self._last_problem[1]}'
        self.trip = None
        return None

    def command(self, cmd: Sequence[float], age_cycles: int,
                state: Optional[SwingState] = None) -> tuple[float, float]:
        """Return the velocity to send (rad/s): zero if tripped or stale, else clamped.

        With a swing guard and the last measured ``state``, a command whose swing would
        leave the band is scaled back (recovery commands stay within the clamp).
        """
        if self.trip is not None:
            return 0.0, 0.0
        if age_cycles > self.limits.watchdog_cycles:
            self.watchdog_zeroed += 1
            return 0.0, 0.0
        vmax = self.limits.max_velocity
        out = []
        for v in cmd:
            if not math.isfinite(v):
                self.watchdog_zeroed += 1
                return 0.0, 0.0
            if abs(v) > vmax:
                self.clamped += 1
                v = math.copysign(vmax, v)
            out.append(float(v))
        if self.swing is not None and state is not None:
            out, limited = self.swing.limit(out, state, [(-vmax, vmax), (-vmax, vmax)])
            if limited:
                self.swing_limited += 1
        return out[0], out[1]


@dataclass(frozen=True)
class TensionGuard:
    """Actuator-side tension envelope around the motor velocity commands.

    Independent of the controller. With the end effector still, winding a cable in at ``v``
    rad/s raises its tension at ``k R v`` N/s. The command of cable ``i`` is limited to
    ``[min(0, gain (tau_min - tau_i)), max(0, gain (tau_max - tau_i))]`` (rad/s, ``gain`` in
    rad/s per N, ``tau`` the measured tension): inside the band a command towards its edge is
    cut so that the tension only approaches the edge (exponentially, time constant
    ``1 / (gain k R)``); outside the band the motor may only hold or move the tension back
    (it is not servoed back: a tension-servoed cable has no stiffness, and holding both lets
    the angle run away). Commands that keep the tension inside the band are never changed:
    the band lies outside the controller's own limits. The end effector's swing is the
    business of :class:`SwingGuard`.
    """

    tau_min: float = 3.0
    tau_max: float = 12.0
    gain: float = 10.0
    theta_min: float = math.radians(30.0)
    theta_max: float = math.radians(150.0)

    def __post_init__(self) -> None:
        for name in ('tau_min', 'tau_max', 'gain', 'theta_min', 'theta_max'):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f'tension guard {name} must be a finite number, got {v!r}')
        if not 0.0 <= self.tau_min < self.tau_max:
            raise ValueError(f'tension guard: need 0 <= tau_min ({self.tau_min}) < tau_max '
                             f'({self.tau_max})')
        if self.gain <= 0.0:
            raise ValueError(f'tension guard gain must be > 0, got {self.gain!r}')
        if not 0.0 < self.theta_min < self.theta_max < math.pi:
            raise ValueError(f'tension guard: need 0 < theta_min ({self.theta_min}) < '
                             f'theta_max ({self.theta_max}) < pi')

    def bounds(self, tau: Sequence[float], theta: float) -> list[tuple[float, float]]:
        """Return the allowed command interval (rad/s) of each motor; each contains 0.

        ``theta`` is the measured angle (rad). Winding cable 1 in or paying cable 2 out turns
        the end effector towards pi (the equilibrium of eq. 4 moves up, tan(theta / 2) =
        (L sqrt 2 - rho_2) / (L sqrt 2 - rho_1)): above ``theta_max`` those motions are
        refused, below ``theta_min`` the mirror ones. A non-finite reading allows nothing.
        """
        if not math.isfinite(theta):
            return [(0.0, 0.0) for _ in tau]
        out = []
        for i, t in enumerate(tau):
            t = float(t)
            if not math.isfinite(t):
                out.append((0.0, 0.0))
                continue
            lo = min(0.0, self.gain * (self.tau_min - t))
            hi = max(0.0, self.gain * (self.tau_max - t))
            # The motion of this motor that raises theta: winding 1 in, paying 2 out.
            if theta > self.theta_max:
                lo, hi = (lo, 0.0) if i == 0 else (0.0, hi)
            elif theta < self.theta_min:
                lo, hi = (0.0, hi) if i == 0 else (lo, 0.0)
            out.append((lo, hi))
        return out

    def limit(self, cmd: Sequence[float], tau: Sequence[float],
              theta: float = math.pi / 2) -> tuple[list[float], bool]:
        """Return the command limited to the envelope (rad/s) and whether it was limited."""
        out = []
        limited = False
        for v, (lo, hi) in zip(cmd, self.bounds(tau, theta), strict=True):
            v = float(v)
            w = min(max(v, lo), hi)
            limited = limited or w != v
            out.append(w)
        return out, limited


class SwingState(NamedTuple):
    """Measured state the swing guard predicts from (SI)."""

    tau: Sequence[float]          # cable tensions (N), load cells
    theta: float                  # end-effector angle (rad)
    theta_dot: float              # its rate (rad/s), backward difference of the encoder
    motor_velocity: Sequence[float] = (0.0, 0.0)   # pulley velocity actual (rad/s)
    # Age of the measurement when the command starts to act (s), and the command the drives
    # follow meanwhile (rad/s; None: they keep the measured velocity).
    age: float = 0.0
    previous_command: Optional[Sequence[float]] = None


def _check_swing_band(context: str, prefix: str, tau_min: float, tau_max: float,
                      theta_min: float, theta_max: float) -> None:
    """Refuse a swing band that is empty or outside (0, pi); names as the caller spells them."""
    if not 0.0 <= tau_min < tau_max:
        raise ValueError(f'{context}need 0 <= {prefix}tau_min ({tau_min}) < {prefix}tau_max '
                         f'({tau_max})')
    if not 0.0 < theta_min < theta_max < math.pi:
        raise ValueError(f'{context}need 0 < {prefix}theta_min ({theta_min}) < '
                         f'{prefix}theta_max ({theta_max}) < pi')


def _ramp(w: float, target: float, a: float, duration: float) -> tuple[float, float]:
    """Return (velocity, distance) after following ``target`` at acceleration ``a``."""
    t1 = min(abs(target - w) / a, duration)
    w1 = w + math.copysign(a * t1, target - w)
    return w1, 0.5 * (w + w1) * t1 + w1 * (duration - t1)


@dataclass(frozen=True)
class SwingGuard:
    """Refuse motor commands after which the end effector would swing out of a safe band.

    The angle mode is barely damped (about 48 rad/s, damping ratio below 1 %), so a command
    that shifts the equilibrium angle faster than the end effector follows (winding one cable
    in and paying the other out) stores energy that swings the end effector past the new
    equilibrium by as much again; a cable goes slack before the measured tension or angle
    leave any band. This guard predicts, from the measured tensions, angle and rate, the whole
    swing that would follow if the motors moved by the command over one period and were then
    held, and keeps the command only if that swing stays inside the band.

    With the motors held, the springs carry (eq. 2, with the measured tension as the anchor)
    ``tau_1(th) = c_1 + 2 k L cos(th / 2)`` and ``tau_2(th) = c_2 + 2 k L sin(th / 2)``, and
    the potential ``U = (tau_1^2 + tau_2^2) / (2 k)`` (eq. 3) is
    ``U_0 - 2 L r cos(th / 2 - h_eq)`` with ``r = |c|`` and ``tan h_eq = c_2 / c_1`` (the
    equilibrium of eq. 4). Energy conservation (damping and friction only take energy out)
    puts the turning points at ``th / 2 = h_eq +- acos(1 - D / (2 L r))``, ``D`` the energy
    above the well's bottom: closed form, no integration. Cable 1's tension is lowest (cable
    2's highest) at the upper turning point and the other way round at the lower one.

    The cables move by what the drives do (:meth:`cable_shift`): from the measured motor
    velocity they reach the command at ``deceleration``, hold it to the end of the period and
    brake to rest; at 30 rad/s the braking alone moves a cable 7.5 mm (3.6 N) at 600 rad/s^2.
    The shift is applied at once, which overestimates the swing that a motion spread over
    time excites from rest. The encoder's backward difference is the rate half a period ago:
    it is brought forward by the cables' torque (measured tensions) over half a period plus
    the measurement's age. External torques are not predicted; the band has to leave room
    for them.

    ``margin`` is the distance (N) of that swing from the band: tensions to
    ``[tau_min, tau_max]``, angles to ``[theta_min, theta_max]`` converted at ``k L`` N/rad.
    A command with a negative margin is scaled towards zero until the margin is zero; if even
    holding the motors has a negative margin (a push, a swing already under way), the command
    of the largest margin in the allowed box is taken, which moves the equilibrium towards the
    end effector and takes energy out of the swing.
    """

    stiffness: float              # k (N/m)
    bar_length: float             # L (m)
    inertia: float                # J of the end effector about the pivot (kg m^2)
    pulley_radius: float          # R (m)
    sample_time: float            # period the command is held (s)
    deceleration: float = 600.0   # pulley rad/s^2 the drives surely reach (to stop, to follow)
    # Periods the drives may follow one command: more than 1 if the next may come late.
    hold_periods: int = 1
    tau_min: float = 1.0          # N
    tau_max: float = 13.0         # N
    theta_min: float = math.radians(30.0)
    theta_max: float = math.radians(150.0)

    def __post_init__(self) -> None:
        for name in ('stiffness', 'bar_length', 'inertia', 'pulley_radius', 'sample_time',
                     'deceleration', 'tau_min', 'tau_max', 'theta_min', 'theta_max'):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise ValueError(f'swing guard {name} must be a finite number, got {v!r}')
        for name in ('stiffness', 'bar_length', 'inertia', 'pulley_radius', 'sample_time',
                     'deceleration'):
            if getattr(self, name) <= 0.0:
                raise ValueError(f'swing guard {name} must be > 0, got {getattr(self, name)!r}')
        if isinstance(self.hold_periods, bool) or not isinstance(self.hold_periods, int) or (
                self.hold_periods < 1):
            raise ValueError(f'swing guard hold_periods must be an integer >= 1, got '
                             f'{self.hold_periods!r}')
        _check_swing_band('swing guard: ', '', self.tau_min, self.tau_max, self.theta_min,
                          self.theta_max)

    @classmethod
    def for_mechanism(cls, p, sample_time: float, **band: float) -> SwingGuard:
        """Build from ``tensegrity_mpc.model.MechanismParams`` (k, L, J, R)."""
        return cls(float(p.k), float(p.L), float(p.J), float(p.R), float(sample_time),
                   **{k: (v if k == 'hold_periods' else float(v)) for k, v in band.items()})

    def cable_shift(self, s: SwingState, cmd: Sequence[float]) -> tuple[float, float]:
        """Return how far (m) each cable moves if the drives follow ``cmd`` and then stop.

        From the measured motor velocity the drive follows ``s.previous_command`` for
        ``s.age`` (the measured velocity if None), then ``cmd`` for ``hold_periods`` periods,
        each reached at ``deceleration``, then brakes to rest at ``deceleration``.
        """
        a = self.deceleration
        prev = s.motor_velocity if s.previous_command is None else s.previous_command
        out = []
        for w, p, v in zip(s.motor_velocity, prev, cmd, strict=True):
            w = float(w) if math.isfinite(w) else 0.0
            p = float(p) if math.isfinite(p) else 0.0
            w, d0 = _ramp(w, p, a, max(float(s.age), 0.0))
            w, d1 = _ramp(w, float(v), a, self.hold_periods * self.sample_time)
            out.append(self.pulley_radius * (d0 + d1 + w * abs(w) / (2.0 * a)))
        return out[0], out[1]

    def _rate(self, s: SwingState) -> float:
        """Return the angle rate (rad/s) now from the backward difference over one period."""
        # The difference is the mean rate over the last period, i.e. the rate half a period
        # (plus the age) ago; the cables' torque (measured tensions) has accelerated it since.
        h = 0.5 * s.theta
        gamma = self.bar_length * (math.sin(h) * s.tau[0] - math.cos(h) * s.tau[1])
        lag = 0.5 * self.sample_time + max(float(s.age), 0.0)
        return s.theta_dot + gamma / self.inertia * lag

    def swing(self, s: SwingState, cable_shift: Sequence[float] = (0.0, 0.0),
              theta_dot: Optional[float] = None) -> tuple[float, float]:
        """Return the turning points (rad) of the held swing after the cables moved (m).

        ``theta_dot`` (rad/s) defaults to ``s.theta_dot`` taken as the rate now.
        """
        k, L = self.stiffness, self.bar_length
        rate = s.theta_dot if theta_dot is None else theta_dot
        h = 0.5 * s.theta
        c1 = s.tau[0] + k * cable_shift[0] - 2.0 * k * L * math.cos(h)
        c2 = s.tau[1] + k * cable_shift[1] - 2.0 * k * L * math.sin(h)
        r = math.hypot(c1, c2)
        # c points away from the well (both c_i < 0 for any working rig).
        h_eq = math.atan2(-c2, -c1)
        depth = 2.0 * L * r                    # U(h_eq + pi) - U(h_eq) = 2 depth
        above = 0.5 * self.inertia * rate ** 2 + depth * (1.0 - math.cos(h - h_eq))
        if above >= 2.0 * depth:
            return -math.inf, math.inf         # over the top: it would turn round
        d = math.acos(1.0 - above / depth)
        return 2.0 * (h_eq - d), 2.0 * (h_eq + d)

    def tensions_at(self, s: SwingState, theta: float,
                    cable_shift: Sequence[float] = (0.0, 0.0)) -> tuple[float, float]:
        """Return the tensions (N) at angle ``theta`` with the cables moved and then held.

        Eq. (2) anchored on the measured tensions: ``tau_i + k shift_i`` plus the change of
        the spring lengths from ``s.theta`` to ``theta``.
        """
        k, L = self.stiffness, self.bar_length
        h, h1 = 0.5 * s.theta, 0.5 * theta
        return (s.tau[0] + k * cable_shift[0] + 2.0 * k * L * (math.cos(h1) - math.cos(h)),
                s.tau[1] + k * cable_shift[1] + 2.0 * k * L * (math.sin(h1) - math.sin(h)))

    def margin(self, s: SwingState, cmd: Sequence[float] = (0.0, 0.0)) -> float:
        """Return the distance (N) of the held swing after ``cmd`` (rad/s) from the band."""
        if not (all(math.isfinite(t) for t in s.tau) and math.isfinite(s.theta)
                and math.isfinite(s.theta_dot)):
            return -math.inf
        k, L = self.stiffness, self.bar_length
        shift = self.cable_shift(s, cmd)
        lo, hi = self.swing(s, shift, self._rate(s))
        if not math.isfinite(lo):
            return -math.inf
        # tau_1 falls and tau_2 rises with theta over (0, 2 pi): the extremes are at the
        # turning points.
        tau1_min, tau2_max = self.tensions_at(s, min(hi, 2.0 * math.pi), shift)
        tau1_max, tau2_min = self.tensions_at(s, max(lo, 0.0), shift)
        return min(tau1_min - self.tau_min, tau2_min - self.tau_min,
                   self.tau_max - tau1_max, self.tau_max - tau2_max,
                   k * L * (lo - self.theta_min), k * L * (self.theta_max - hi))

    def limit(self, cmd: Sequence[float], s: SwingState,
              box: Optional[Sequence[tuple[float, float]]] = None) -> tuple[list[float], bool]:
        """Return the command (rad/s) whose held swing stays in the band, and if it changed.

        ``box`` bounds each command (``[(lo_1, hi_1), (lo_2, hi_2)]``, each containing 0):
        the choices when holding is not safe either. Without it, the box of ``cmd``.
        """
        v = [float(cmd[0]), float(cmd[1])]
        if self.margin(s, v) >= 0.0:
            return v, False
        if self.margin(s) >= 0.0:
            # The largest share of the command that is still safe (margin is continuous).
            a, b = 0.0, 1.0
            for _ in range(12):
                m = 0.5 * (a + b)
                if self.margin(s, (m * v[0], m * v[1])) >= 0.0:
                    a = m
                else:
                    b = m
            return [a * v[0], a * v[1]], True
        if box is None:
            box = [(min(x, 0.0), max(x, 0.0)) for x in v]
        best, best_m = [0.0, 0.0], self.margin(s)
        for f1 in (-1.0, -0.5, 0.0, 0.5, 1.0):
            for f2 in (-1.0, -0.5, 0.0, 0.5, 1.0):
                c = [box[0][1] * f1 if f1 > 0 else -box[0][0] * f1,
                     box[1][1] * f2 if f2 > 0 else -box[1][0] * f2]
                m = self.margin(s, c)
                if m > best_m:
                    best, best_m = c, m
        if self.margin(s, v) >= best_m:
            return v, False
        return best, True
