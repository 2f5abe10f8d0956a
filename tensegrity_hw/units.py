# SPDX-License-Identifier: Apache-2.0
"""Unit conversions between drive / sensor-board integers and SI, in one place.

Conventions:

* The ``motor_velocity_command`` topic and the model's motor angle ``alpha`` are the *pulley*
  axis: ``rho = R alpha`` (m), velocities in rad/s. ``gear_ratio`` motor revolutions make one
  pulley revolution; the drive's encoder and velocity objects count on the motor shaft.
* ``direction = +1`` means a positive drive velocity winds the cable in (rho and the tension
  grow); ``-1`` flips it for a motor mounted the other way round.
* Drive velocity unit (0x606C, 0x60FF, 0x607F): ``velocity_unit_rpm`` motor-shaft rev/min per
  unit (EPOS4 with 0x60A9 = 0xFDB44700 -> 1e-3 rpm; plain rpm -> 1.0).
* End-effector encoder: ``counts_per_rev`` counts per revolution (1600 -> 0.225 deg), counted
  from ``zero_counts`` in the positive theta direction.
* Load cells: ``tau = gain * (reading - offset)`` (N), reading being the DBC-decoded force.
"""

from __future__ import annotations

from dataclasses import dataclass
import math

INT32_MIN = -(1 << 31)
INT32_MAX = (1 << 31) - 1
TWO_PI = 2.0 * math.pi


def _positive(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError(f'{name} must be finite and > 0, got {value!r}')
    return value


def saturate_int32(value: float) -> int:
    """Round to the nearest integer and clamp to the int32 range of a CiA 402 object."""
    if not math.isfinite(value):
        raise ValueError(f'cannot convert {value!r} to a drive integer')
    return max(INT32_MIN, min(INT32_MAX, round(value)))


@dataclass(frozen=True)
class DriveUnits:
    """Scaling of one cable drive: motor encoder, gear, pulley and velocity unit."""

    increments_per_rev: int = 4096   # motor encoder increments per motor rev (quadrature)
    gear_ratio: float = 1.0          # motor revolutions per pulley revolution
    pulley_radius: float = 0.01      # R (m)
    velocity_unit_rpm: float = 0.001  # motor rev/min per drive velocity unit
    direction: int = 1               # +1: positive drive velocity winds the cable in

    def __post_init__(self) -> None:
        if isinstance(self.increments_per_rev, bool) or int(self.increments_per_rev) <= 0 \
                or int(self.increments_per_rev) != self.increments_per_rev:
            raise ValueError('increments_per_rev must be a positive integer, got '
                             f'{self.increments_per_rev!r}')
        _positive('gear_ratio', self.gear_ratio)
        _positive('pulley_radius', self.pulley_radius)
        _positive('velocity_unit_rpm', self.velocity_unit_rpm)
        if self.direction not in (1, -1):
            raise ValueError(f'direction must be +1 or -1, got {self.direction!r}')

    @property
    def rad_s_per_unit(self) -> float:
        """Pulley angular velocity (rad/s) of one drive velocity unit."""
        return self.direction * self.velocity_unit_rpm * TWO_PI / 60.0 / self.gear_ratio

    @property
    def rad_per_increment(self) -> float:
        """Pulley angle (rad) of one motor encoder increment."""
        return self.direction * TWO_PI / (self.increments_per_rev * self.gear_ratio)

    def velocity_to_drive(self, omega: float) -> int:
        """Convert a pulley velocity (rad/s) to drive units (int32, rounded, saturated)."""
        return saturate_int32(omega / self.rad_s_per_unit)

    def velocity_from_drive(self, value: int) -> float:
        """Convert drive velocity units to a pulley velocity (rad/s)."""
        return value * self.rad_s_per_unit

    def angle_from_drive(self, increments: int) -> float:
        """Convert a motor position actual (increments) to a pulley angle (rad)."""
        return increments * self.rad_per_increment

    def angle_to_drive(self, alpha: float) -> int:
        """Convert a pulley angle (rad) to motor increments (the emulator's side)."""
        return saturate_int32(alpha / self.rad_per_increment)

    def cable_from_drive(self, increments: int, offset: float = 0.0) -> float:
        """Convert a position actual (increments) to rho = R alpha + offset (m)."""
        return self.pulley_radius * self.angle_from_drive(increments) + offset

    def cable_velocity_from_drive(self, value: int) -> float:
        """Convert drive velocity units to a cable velocity rho_dot (m/s)."""
        return self.pulley_radius * self.velocity_from_drive(value)


@dataclass(frozen=True)
class EncoderUnits:
    """End-effector encoder on the sensor board."""

    counts_per_rev: int = 1600
    zero_counts: int = 0      # count at theta = 0
    direction: int = 1

    def __post_init__(self) -> None:
        if isinstance(self.counts_per_rev, bool) or int(self.counts_per_rev) <= 0 \
                or int(self.counts_per_rev) != self.counts_per_rev:
            raise ValueError(f'counts_per_rev must be a positive integer, got '
                             f'{self.counts_per_rev!r}')
        if self.direction not in (1, -1):
            raise ValueError(f'direction must be +1 or -1, got {self.direction!r}')

    @property
    def rad_per_count(self) -> float:
        """Angle (rad) of one count (0.225 deg at 1600 counts/rev)."""
        return TWO_PI / self.counts_per_rev

    def angle_from_counts(self, counts: int) -> float:
        """Convert encoder counts to theta (rad)."""
        return self.direction * (counts - self.zero_counts) * self.rad_per_count

    def counts_from_angle(self, theta: float) -> int:
        """Convert theta (rad) to the nearest encoder count (the emulator's side)."""
        return math.floor(self.direction * theta / self.rad_per_count + 0.5) + self.zero_counts


@dataclass(frozen=True)
class LoadCellCalibration:
    """Offset / gain of one load cell: ``tau = gain * (reading - offset)`` (N)."""

    offset: float = 0.0
    gain: float = 1.0

    def __post_init__(self) -> None:
        if not math.isfinite(self.offset):
            raise ValueError(f'load cell offset must be finite, got {self.offset!r}')
        _positive('load cell gain', self.gain)

    def tension(self, reading: float) -> float:
        """Calibrated tension (N) of a DBC-decoded reading."""
        return self.gain * (reading - self.offset)

    def reading(self, tension: float) -> float:
        """Raw reading that gives ``tension`` (the emulator's side)."""
        return tension / self.gain + self.offset
