# SPDX-License-Identifier: Apache-2.0
"""CiA 402 drive profile: states, statusword decoding, controlword commands, transitions.

Plain data and functions, shared by the master (``drive.py``) and the emulated drive; both
sides are tested against the bit patterns of CiA 402 (IEC 61800-7-201), not against each other.
"""

from __future__ import annotations

from enum import Enum, IntEnum
from typing import Optional


class State(Enum):
    """States of the CiA 402 power state machine."""

    NOT_READY_TO_SWITCH_ON = 'NOT READY TO SWITCH ON'
    SWITCH_ON_DISABLED = 'SWITCH ON DISABLED'
    READY_TO_SWITCH_ON = 'READY TO SWITCH ON'
    SWITCHED_ON = 'SWITCHED ON'
    OPERATION_ENABLED = 'OPERATION ENABLED'
    QUICK_STOP_ACTIVE = 'QUICK STOP ACTIVE'
    FAULT_REACTION_ACTIVE = 'FAULT REACTION ACTIVE'
    FAULT = 'FAULT'


# statusword (0x6041) bit 0..6 masks and values, CiA 402 table 30
_SW_PATTERNS: tuple[tuple[int, int, State], ...] = (
    (0x4F, 0x00, State.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, State.SWITCH_ON_DISABLED),
    (0x6F, 0x21, State.READY_TO_SWITCH_ON),
    (0x6F, 0x23, State.SWITCHED_ON),
    (0x6F, 0x27, State.OPERATION_ENABLED),
    (0x6F, 0x07, State.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, State.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, State.FAULT),
)

SW_VOLTAGE_ENABLED = 1 << 4
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_INTERNAL_LIMIT = 1 << 11

CW_FAULT_RESET = 1 << 7
CW_HALT = 1 << 8


def decode_statusword(statusword: int) -> State:
    """Return the CiA 402 state encoded in a statusword; ValueError if none matches."""
    for mask, value, state in _SW_PATTERNS:
        if statusword & mask == value:
            return state
    raise ValueError(f'statusword 0x{statusword:04X} encodes no CiA 402 state')


def encode_statusword(state: State, extra: int = SW_REMOTE | SW_VOLTAGE_ENABLED) -> int:
    """Return a statusword for ``state`` with the extra bits (device side, bits 4, 7, 9..15)."""
    for _mask, value, s in _SW_PATTERNS:
        if s is state:
            return value | (extra & ~0x6F)
    raise ValueError(state)  # pragma: no cover - every State has a pattern


class Command(IntEnum):
    """Device control commands of the controlword (0x6040, bits 0..3 and 7)."""

    SHUTDOWN = 0x06
    SWITCH_ON = 0x07            # also 'disable operation' from OPERATION ENABLED
    ENABLE_OPERATION = 0x0F     # also 'switch on + enable operation' (transition 3+4)
    DISABLE_VOLTAGE = 0x00
    QUICK_STOP = 0x02
    FAULT_RESET = 0x80          # acts on the rising edge of bit 7 only


def decode_controlword(controlword: int) -> Command:
    """Return the command a controlword encodes (bit 7 set counts as FAULT_RESET).

    CiA 402 table 28: shutdown 0xxx x110, switch on 0xxx 0111, enable operation 0xxx 1111,
    disable voltage 0xxx xx0x, quick stop 0xxx x01x, fault reset 0->1 on bit 7.
    """
    if controlword & CW_FAULT_RESET:
        return Command.FAULT_RESET
    if controlword & 0x02 == 0:
        return Command.DISABLE_VOLTAGE
    if controlword & 0x04 == 0:
        return Command.QUICK_STOP
    if controlword & 0x01 == 0:
        return Command.SHUTDOWN
    if controlword & 0x08:
        return Command.ENABLE_OPERATION
    return Command.SWITCH_ON


class QuickStopOption(IntEnum):
    """Quick stop option code 0x605A."""

    DISABLE_DRIVE = 0
    SLOW_DOWN_RAMP = 1
    QUICK_STOP_RAMP = 2
    CURRENT_LIMIT = 3
    VOLTAGE_LIMIT = 4
    SLOW_DOWN_RAMP_STAY = 5
    QUICK_STOP_RAMP_STAY = 6
    CURRENT_LIMIT_STAY = 7
    VOLTAGE_LIMIT_STAY = 8


def stays_in_quick_stop(option: int) -> bool:
    """Return True if the drive stays energised in QUICK STOP ACTIVE (options 5..8)."""
    return 5 <= option <= 8


# Device-side transitions driven by the controlword (CiA 402 figure 'state machine'):
# (state, command) -> next state. Transitions 0, 1, 13, 14 happen inside the device.
DEVICE_TRANSITIONS: dict[tuple[State, Command], State] = {
    (State.SWITCH_ON_DISABLED, Command.SHUTDOWN): State.READY_TO_SWITCH_ON,        # 2
    (State.READY_TO_SWITCH_ON, Command.SWITCH_ON): State.SWITCHED_ON,              # 3
    (State.READY_TO_SWITCH_ON, Command.ENABLE_OPERATION): State.OPERATION_ENABLED,  # 3+4
    (State.SWITCHED_ON, Command.ENABLE_OPERATION): State.OPERATION_ENABLED,        # 4
    (State.OPERATION_ENABLED, Command.SWITCH_ON): State.SWITCHED_ON,               # 5
    (State.SWITCHED_ON, Command.SHUTDOWN): State.READY_TO_SWITCH_ON,               # 6
    (State.READY_TO_SWITCH_ON, Command.DISABLE_VOLTAGE): State.SWITCH_ON_DISABLED,  # 7
    (State.READY_TO_SWITCH_ON, Command.QUICK_STOP): State.SWITCH_ON_DISABLED,      # 7
    (State.OPERATION_ENABLED, Command.SHUTDOWN): State.READY_TO_SWITCH_ON,         # 8
    (State.OPERATION_ENABLED, Command.DISABLE_VOLTAGE): State.SWITCH_ON_DISABLED,  # 9
    (State.SWITCHED_ON, Command.DISABLE_VOLTAGE): State.SWITCH_ON_DISABLED,        # 10
    (State.SWITCHED_ON, Command.QUICK_STOP): State.SWITCH_ON_DISABLED,             # 10
    (State.OPERATION_ENABLED, Command.QUICK_STOP): State.QUICK_STOP_ACTIVE,        # 11
    (State.QUICK_STOP_ACTIVE, Command.DISABLE_VOLTAGE): State.SWITCH_ON_DISABLED,  # 12
    (State.QUICK_STOP_ACTIVE, Command.ENABLE_OPERATION): State.OPERATION_ENABLED,  # 16
    (State.FAULT, Command.FAULT_RESET): State.SWITCH_ON_DISABLED,                  # 15
}

# Master side: the command that moves a drive one step towards OPERATION ENABLED.
_TOWARDS_ENABLED: dict[State, Command] = {
    State.SWITCH_ON_DISABLED: Command.SHUTDOWN,
    State.READY_TO_SWITCH_ON: Command.SWITCH_ON,
    State.SWITCHED_ON: Command.ENABLE_OPERATION,
    State.OPERATION_ENABLED: Command.ENABLE_OPERATION,
    State.QUICK_STOP_ACTIVE: Command.ENABLE_OPERATION,
}


def command_towards(current: State, target: State) -> Optional[Command]:
    """Return the controlword command for the next step from ``current`` to ``target``.

    ``target`` is OPERATION_ENABLED, QUICK_STOP_ACTIVE or SWITCH_ON_DISABLED. None means
    'nothing to send, wait' (the device is busy: NOT READY, FAULT REACTION ACTIVE) or that a
    fault must be reset first (FAULT; use :func:`fault_reset_sequence`).
    """
    if current in (State.NOT_READY_TO_SWITCH_ON, State.FAULT_REACTION_ACTIVE, State.FAULT):
        return None
    if target is State.OPERATION_ENABLED:
        return _TOWARDS_ENABLED[current]
    if target is State.QUICK_STOP_ACTIVE:
        if current in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE):
            return Command.QUICK_STOP
        return Command.DISABLE_VOLTAGE
    if target is State.SWITCH_ON_DISABLED:
        return Command.DISABLE_VOLTAGE
    raise ValueError(f'{target.value} is not a target the master steers to')


def fault_reset_sequence() -> tuple[int, int]:
    """Return the two controlwords of a fault reset: bit 7 low, then high (the rising edge).

    Sent in consecutive SYNC cycles, so the drive sees the edge even if bit 7 was left high.
    """
    return (int(Command.DISABLE_VOLTAGE), int(Command.FAULT_RESET))


class OperationMode(IntEnum):
    """Modes of operation 0x6060 / 0x6061 used here."""

    PROFILE_VELOCITY = 3
    CYCLIC_SYNC_VELOCITY = 9


# EMCY error codes (CiA 301 / 402) a drive of this class sends; the rest by class.
EMCY_TEXT: dict[int, str] = {
    0x0000: 'error reset / no error',
    0x1000: 'generic error',
    0x2310: 'continuous over-current',
    0x3210: 'DC link over-voltage',
    0x3220: 'DC link under-voltage',
    0x4210: 'excess temperature device',
    0x5530: 'EEPROM error',
    0x6100: 'internal software error',
    0x7305: 'incremental sensor 1 fault',
    0x8110: 'CAN overrun (objects lost)',
    0x8120: 'CAN in error passive mode',
    0x8130: 'life guard error or heartbeat error',
    0x8140: 'recovered from bus off',
    0x8250: 'RPDO timeout',
    0x8400: 'velocity speed controller',
    0x8611: 'following error',
    0xFF01: 'device specific: injected by the emulator',
}

_EMCY_CLASSES: tuple[tuple[int, int, str], ...] = (
    (0xF000, 0x2000, 'current'), (0xF000, 0x3000, 'voltage'),
    (0xF000, 0x4000, 'temperature'), (0xFF00, 0x5000, 'device hardware'),
    (0xF000, 0x6000, 'device software'), (0xFF00, 0x7000, 'additional modules'),
    (0xF000, 0x8000, 'monitoring'), (0xFF00, 0x9000, 'external error'),
    (0xFF00, 0xFF00, 'device specific'),
)


def emcy_text(code: int) -> str:
    """Human-readable text of an EMCY error code."""
    if code in EMCY_TEXT:
        return EMCY_TEXT[code]
    for mask, value, text in _EMCY_CLASSES:
        if code & mask == value:
            return f'{text} (0x{code:04X})'
    return f'unknown (0x{code:04X})'
