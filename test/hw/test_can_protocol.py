# SPDX-License-Identifier: Apache-2.0
"""CiA 402 bit patterns, EDS contents and DBC encode/decode with scripted frames."""

from pathlib import Path

import canopen
import pytest

from tensegrity_hw import cia402
from tensegrity_hw.cia402 import Command, State
from tensegrity_hw.sensor_board import SensorBoard
from tensegrity_hw.units import EncoderUnits, LoadCellCalibration

CONFIG = Path(__file__).resolve().parents[2] / 'config'
EDS = CONFIG / 'tensegrity_drive.eds'
DBC = CONFIG / 'tensegrity_sensors.dbc'


# --- statusword / controlword ---------------------------------------------------------------

@pytest.mark.parametrize('statusword, state', [
    (0x0000, State.NOT_READY_TO_SWITCH_ON),
    (0x0250, State.SWITCH_ON_DISABLED),        # EPOS4 after boot: remote + voltage + SOD
    (0x0231, State.READY_TO_SWITCH_ON),
    (0x0233, State.SWITCHED_ON),
    (0x0237, State.OPERATION_ENABLED),
    (0x1637, State.OPERATION_ENABLED),         # target reached + CSV-mode bit 12
    (0x0217, State.QUICK_STOP_ACTIVE),
    (0x021F, State.FAULT_REACTION_ACTIVE),
    (0x0218, State.FAULT),
    (0x0208, State.FAULT),
])
def test_statusword_decodes_to_the_cia402_state(statusword, state):
    assert cia402.decode_statusword(statusword) is state


def test_statusword_encoding_round_trips_every_state():
    for s in State:
        assert cia402.decode_statusword(cia402.encode_statusword(s)) is s


def test_statusword_without_a_state_is_refused():
    with pytest.raises(ValueError, match='0x0001'):
        cia402.decode_statusword(0x0001)


@pytest.mark.parametrize('controlword, command', [
    (0x0006, Command.SHUTDOWN), (0x000E, Command.SHUTDOWN),
    (0x0007, Command.SWITCH_ON),
    (0x000F, Command.ENABLE_OPERATION), (0x010F, Command.ENABLE_OPERATION),
    (0x0000, Command.DISABLE_VOLTAGE), (0x0005, Command.DISABLE_VOLTAGE),
    (0x0002, Command.QUICK_STOP), (0x000B, Command.QUICK_STOP),
    (0x0080, Command.FAULT_RESET), (0x008F, Command.FAULT_RESET),
])
def test_controlword_decodes_to_the_cia402_command(controlword, command):
    assert cia402.decode_controlword(controlword) is command


def test_enable_sequence_from_switch_on_disabled_is_6_7_15():
    state, sent = State.SWITCH_ON_DISABLED, []
    while state is not State.OPERATION_ENABLED:
        cmd = cia402.command_towards(state, State.OPERATION_ENABLED)
        sent.append(int(cmd))
        state = cia402.DEVICE_TRANSITIONS[(state, cmd)]
    assert sent == [0x06, 0x07, 0x0F]


def test_quick_stop_then_reenable_uses_transitions_11_and_16():
    cmd = cia402.command_towards(State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE)
    assert cmd is Command.QUICK_STOP
    assert cia402.DEVICE_TRANSITIONS[(State.OPERATION_ENABLED, cmd)] is State.QUICK_STOP_ACTIVE
    cmd = cia402.command_towards(State.QUICK_STOP_ACTIVE, State.OPERATION_ENABLED)
    assert cia402.DEVICE_TRANSITIONS[(State.QUICK_STOP_ACTIVE, cmd)] is State.OPERATION_ENABLED


def test_fault_needs_a_reset_edge_not_a_command():
    assert cia402.command_towards(State.FAULT, State.OPERATION_ENABLED) is None
    low, high = cia402.fault_reset_sequence()
    assert low & 0x80 == 0 and high & 0x80
    assert cia402.DEVICE_TRANSITIONS[(State.FAULT, Command.FAULT_RESET)] is \
        State.SWITCH_ON_DISABLED


def test_quick_stop_options_5_to_8_keep_the_drive_energised():
    assert [o for o in range(9) if cia402.stays_in_quick_stop(o)] == [5, 6, 7, 8]


def test_emcy_texts():
    assert cia402.emcy_text(0x8130) == 'life guard error or heartbeat error'
    assert cia402.emcy_text(0x2399).startswith('current')
    assert 'unknown' in cia402.emcy_text(0x0101)


# --- EDS ------------------------------------------------------------------------------------

def test_eds_has_the_profile_objects_with_pdo_mapping():
    od = canopen.import_od(str(EDS), 1)
    for index in (0x6040, 0x60FF, 0x6041, 0x6061, 0x6064, 0x606C):
        assert od[index].pdo_mappable, hex(index)
    for index in (0x1006, 0x1017, 0x605A, 0x6060, 0x607F, 0x6085):
        assert od[index].writable, hex(index)
    assert od[0x1016][1].writable
    assert od[0x60C2][1].writable and od[0x60C2][2].writable
    assert od[0x1400][1].default == 0x201     # $NODEID+0x200
    assert od[0x1800][1].default == 0x181
    assert od[0x1801][1].default == 0x281
    assert od[0x1000].default & 0xFFFF == 402


# --- DBC ------------------------------------------------------------------------------------

def _board(**kw):
    return SensorBoard(DBC, EncoderUnits(1600),
                       (LoadCellCalibration(**kw), LoadCellCalibration(**kw)))


def test_dbc_frames_decode_scripted_bytes():
    board = _board()
    forces_id, encoder_id = board.frame_ids
    assert (forces_id, encoder_id) == (0x183, 0x283)
    # Force1 = 6.0 N (1200 * 0.005), Force2 = -1.235 N (-247), counter 5, status 0
    board.on_frame(forces_id, bytes.fromhex('b00409ff0500'), 1.0)
    board.on_frame(encoder_id, bytes.fromhex('900100000700'), 1.0)   # 400 counts, counter 7
    r = board.poll()
    assert r.tau == pytest.approx((6.0, -1.235))
    assert r.theta == pytest.approx(3.14159265 / 2)
    assert r.forces_fresh and r.encoder_fresh and r.valid
    assert r.forces_status == 0


def test_dbc_encode_decode_round_trip():
    board = _board()
    m = board.db.get_message_by_name('Encoder')
    data = m.encode({'AngleCounts': -12345, 'EncoderCounter': 255, 'EncoderStatus': 2})
    assert m.decode(data) == {'AngleCounts': -12345, 'EncoderCounter': 255, 'EncoderStatus': 2}


def test_counter_that_does_not_advance_is_stale():
    board = _board()
    fid, eid = board.frame_ids
    board.on_frame(fid, bytes.fromhex('b00409ff0500'), 1.0)
    board.on_frame(eid, bytes.fromhex('900100000700'), 1.0)
    assert board.poll().forces_fresh
    board.on_frame(fid, bytes.fromhex('b00409ff0500'), 1.1)  # same counter 5 again
    r = board.poll()
    assert not r.forces_fresh and not r.encoder_fresh
    assert board.stats_copy().stale_forces == 1


def test_wrong_length_frames_are_counted_and_dropped():
    board = _board()
    fid, _ = board.frame_ids
    board.on_frame(fid, bytes.fromhex('b00409ff05'), 1.0)
    assert board.stats_copy().wrong_length == 1
    assert not board.poll().valid


def test_calibration_and_tare():
    board = _board(offset=0.5, gain=2.0)
    fid, eid = board.frame_ids
    board.on_frame(fid, bytes.fromhex('b00409ff0500'), 1.0)   # raw 6.0 N, -1.235 N
    assert board.poll().tau[0] == pytest.approx(2.0 * (6.0 - 0.5))
    assert board.tare() == pytest.approx((6.0, -1.235))
    assert board.poll().tau == pytest.approx((0.0, 0.0))


def test_tare_without_data_is_refused():
    with pytest.raises(RuntimeError, match='no Forces frame'):
        _board().tare()
