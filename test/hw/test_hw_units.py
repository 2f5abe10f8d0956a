# SPDX-License-Identifier: Apache-2.0
"""Unit conversions between drive / sensor integers and SI (tensegrity_hw.units)."""

import math

import pytest

from tensegrity_hw.units import DriveUnits, EncoderUnits, LoadCellCalibration, saturate_int32


def test_velocity_round_trip_with_gear_and_rpm_unit():
    u = DriveUnits(increments_per_rev=2048, gear_ratio=19.0, pulley_radius=0.01,
                   velocity_unit_rpm=1.0)
    # 1 rad/s at the pulley = 19 rad/s at the motor = 181.4 rpm
    assert u.velocity_to_drive(1.0) == round(19.0 * 60.0 / (2.0 * math.pi))
    back = u.velocity_from_drive(u.velocity_to_drive(2.5))
    assert back == pytest.approx(2.5, abs=u.rad_s_per_unit)
    assert u.cable_velocity_from_drive(181) == pytest.approx(0.01 * 181 * 2 * math.pi / 60 / 19)


def test_milli_rpm_unit_is_finer():
    fine = DriveUnits(velocity_unit_rpm=0.001)
    assert fine.velocity_to_drive(1.0) == round(1000 * 60 / (2 * math.pi))


def test_position_increments_to_cable_displacement():
    u = DriveUnits(increments_per_rev=2048, gear_ratio=19.0, pulley_radius=0.01)
    one_pulley_rev = 2048 * 19
    assert u.angle_from_drive(one_pulley_rev) == pytest.approx(2.0 * math.pi)
    assert u.cable_from_drive(one_pulley_rev, offset=0.001) == pytest.approx(
        0.01 * 2.0 * math.pi + 0.001)
    assert u.angle_to_drive(2.0 * math.pi) == one_pulley_rev


def test_direction_flips_every_sign():
    u = DriveUnits(direction=-1)
    assert u.velocity_from_drive(100) < 0.0
    assert u.angle_from_drive(100) < 0.0
    assert u.velocity_to_drive(-1.0) > 0


def test_drive_integers_saturate_at_int32():
    assert saturate_int32(1e12) == 2 ** 31 - 1
    assert saturate_int32(-1e12) == -(2 ** 31)
    with pytest.raises(ValueError, match='nan'):
        saturate_int32(float('nan'))


def test_encoder_1600_counts_is_0_225_degrees():
    e = EncoderUnits(counts_per_rev=1600)
    assert math.degrees(e.rad_per_count) == pytest.approx(0.225)
    assert e.angle_from_counts(400) == pytest.approx(math.pi / 2)
    assert e.counts_from_angle(math.radians(90.1)) == 400
    assert e.counts_from_angle(math.radians(90.2)) == 401


def test_encoder_zero_and_direction():
    e = EncoderUnits(counts_per_rev=1600, zero_counts=100, direction=-1)
    assert e.angle_from_counts(100) == 0.0
    assert e.angle_from_counts(0) == pytest.approx(math.radians(22.5))
    assert e.counts_from_angle(math.radians(22.5)) == 0


def test_load_cell_offset_and_gain():
    c = LoadCellCalibration(offset=0.5, gain=1.02)
    assert c.tension(6.5) == pytest.approx(1.02 * 6.0)
    assert c.tension(c.reading(7.25)) == pytest.approx(7.25)


@pytest.mark.parametrize('kwargs, match', [
    ({'increments_per_rev': 0}, 'increments_per_rev'),
    ({'increments_per_rev': 2.5}, 'increments_per_rev'),
    ({'gear_ratio': -1.0}, 'gear_ratio'),
    ({'pulley_radius': float('inf')}, 'pulley_radius'),
    ({'velocity_unit_rpm': 0.0}, 'velocity_unit_rpm'),
    ({'direction': 2}, 'direction'),
])
def test_invalid_drive_units_are_refused_naming_the_field(kwargs, match):
    with pytest.raises(ValueError, match=match):
        DriveUnits(**kwargs)


def test_invalid_calibration_is_refused():
    with pytest.raises(ValueError, match='gain'):
        LoadCellCalibration(gain=0.0)
    with pytest.raises(ValueError, match='counts_per_rev'):
        EncoderUnits(counts_per_rev=0)
