# SPDX-License-Identifier: Apache-2.0
"""Actuator-side safety of the rig, independent of the controller.

Plain logic, evaluated once per cycle by the rig on the cycle thread:

* command watchdog: no fresh ``motor_velocity_command`` for ``watchdog_cycles`` -> target 0
  (not a trip: the drives stay enabled and hold);
* velocity clamp to ``max_velocity`` (counted);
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

    def __post_init__(self) -> None:
        if not (self.max_velocity > 0 and math.isfinite(self.max_velocity)):
            raise ValueError(f'max_velocity must be finite and > 0, got {self.max_velocity!r}')
        if not 0.0 <= self.tau_slack < self.tau_overload:
            raise ValueError(f'need 0 <= tau_slack ({self.tau_slack}) < tau_overload '
                             f'({self.tau_overload})')
        if not self.theta_min < self.theta_max:
            raise ValueError(f'need theta_min ({self.theta_min}) < theta_max ({self.theta_max})')
        if self.watchdog_cycles < 1 or self.stale_cycles < 1:
            raise ValueError('watchdog_cycles and stale_cycles must be >= 1')
        if self.heartbeat_factor < 1.0:
            raise ValueError(f'heartbeat_factor must be >= 1, got {self.heartbeat_factor!r}')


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
    """Latching safety check plus command watchdog and clamp."""

    def __init__(self, limits: SafetyLimits) -> None:
        self.limits = limits
        self.trip: Optional[Trip] = None
        self.trip_count = 0
        self.clamped = 0
        self.watchdog_zeroed = 0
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

    def command(self, cmd: Sequence[float], age_cycles: int) -> tuple[float, float]:
        """Return the velocity to send (rad/s): zero if tripped or stale, else clamped."""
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
        return out[0], out[1]


@dataclass(frozen=True)
class TensionGuard:
    """Actuator-side tension envelope around the motor velocity commands.

    Independent of the controller. With the end effector still, winding a cable in at ``v``
    rad/s raises its tension at ``k R v`` N/s. The command of cable ``i`` is limited to
    ``[gain (tau_min - tau_i), gain (tau_max - tau_i)]`` (rad/s, ``gain`` in rad/s per N,
    ``tau`` the measured tension): inside the band a command towards its edge is cut so that
    the tension only approaches the edge (exponentially, time constant ``1 / (gain k R)``);
    outside the band (the end effector swinging, a rogue command that got there first) the
    motor is driven back into it (a proportional tension servo at the edges), which also takes
    energy out of the barely damped angle mode. Commands that keep the tension inside the
    band are never changed: the band lies outside the controller's own limits.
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

    def limit(self, cmd: Sequence[float], tau: Sequence[float],
              theta: float = math.pi / 2) -> tuple[list[float], bool]:
        """Return the command limited to the envelope (rad/s) and whether it was limited.

        ``theta`` is the measured angle (rad). At equilibrium tan(theta / 2) = tau_2 / tau_1,
        so winding cable 1 in or paying cable 2 out turns the end effector towards 0: below
        ``theta_min`` those motions are refused (zero), above ``theta_max`` the mirror ones.
        Two tensions each inside the band can still ask for an angle the geometry cannot
        hold (their ratio), and the angle mode is barely damped, so the band alone is not
        enough.
        """
        out = []
        limited = False
        if not math.isfinite(theta):
            return [0.0 for _ in cmd], any(float(v) != 0.0 for v in cmd)
        for i, (v, t) in enumerate(zip(cmd, tau, strict=True)):
            v = float(v)
            t = float(t)
            if not math.isfinite(t):
                # No usable tension reading: nothing may move the motor.
                out.append(0.0)
                limited = limited or v != 0.0
                continue
            hi = max(0.0, self.gain * (self.tau_max - t))
            lo = min(0.0, self.gain * (self.tau_min - t))
            towards_zero = v > 0.0 if i == 0 else v < 0.0     # turns theta towards 0
            if (theta < self.theta_min and towards_zero) or (
                    theta > self.theta_max and not towards_zero and v != 0.0):
                hi, lo = min(hi, 0.0), max(lo, 0.0)
            w = min(max(v, lo), hi)
            limited = limited or w != v
            out.append(w)
        return out, limited
