# SPDX-License-Identifier: Apache-2.0
"""Emulated CiA 402 cable drive: a canopen ``LocalNode`` with the rig's EDS.

What it does, as a drive of this class does (and what the PC side must cope with):

* NMT slave: boot-up message on start and after reset node / reset communication, heartbeat
  at 0x1017, PDOs only in OPERATIONAL; SDO server on the object dictionary (canopen's).
* PDO configuration (0x1400.. / 0x1600.., 0x1800.. / 0x1A00..) is read from the object
  dictionary when the node goes OPERATIONAL ("applied at start"); synchronous RPDOs are
  latched and take effect at the next SYNC, synchronous TPDOs are sent on every n-th SYNC.
* CiA 402 state machine from controlword writes (PDO or SDO), fault reset on the bit-7 edge;
  modes 0x6060 = 9 (CSV) and 3 (PV) with 0x6061 following; 0x607F clamps the target.
* Quick stop as 0x605A says: ramp to zero at 0x6085, then stay in QUICK STOP ACTIVE
  (options 5..8, energised) or drop to SWITCH ON DISABLED (0..4).
* Heartbeat consumer 0x1016: PC heartbeat missing for the configured time -> EMCY 0x8130 and
  FAULT. Fault injection (:meth:`inject_fault`) -> EMCY, 0x603F, FAULT; ``silence`` stops
  all transmission (a dead node).

The physics is not here: :class:`tensegrity_sim.emulated.rig.EmulatedRig` calls
:meth:`sync_sample` / :meth:`sync_apply` around each SYNC and :meth:`advance` for the
periods no SYNC came.
"""

from __future__ import annotations

import logging
import os
import struct
import threading
import time
from typing import Optional

import canopen
from canopen.sdo import SdoAbortedError

from tensegrity_hw.cia402 import (
    Command,
    CW_FAULT_RESET,
    decode_controlword,
    DEVICE_TRANSITIONS,
    encode_statusword,
    OperationMode,
    State,
    stays_in_quick_stop,
    SW_REMOTE,
    SW_TARGET_REACHED,
    SW_VOLTAGE_ENABLED,
)
from tensegrity_hw.units import DriveUnits

logger = logging.getLogger(__name__)

ENERGISED = (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE, State.FAULT_REACTION_ACTIVE)
_PDO_INVALID = 1 << 31
_SUPPORTED_CSV_PV = (1 << 2) | (1 << 8)


class EmulatedDrive:
    """One emulated drive on an emulator-side ``canopen.Network``."""

    def __init__(self, network: canopen.Network, node_id: int,
                 eds_path: str | os.PathLike[str], units: DriveUnits,
                 supports_csv: bool = True) -> None:
        od = canopen.import_od(str(eds_path), node_id)
        self.node = canopen.LocalNode(node_id, od)
        self._objs: dict[tuple[int, int], canopen.objectdictionary.ODVariable] = {}
        self.id = node_id
        self.units = units
        self.network = network
        self._lock = threading.RLock()
        self.state = State.NOT_READY_TO_SWITCH_ON
        self.demand = 0.0           # pulley velocity the drive applies now (rad/s)
        self._target = 0.0          # latched target (rad/s), after the 0x607F clamp
        self._prev_cw = 0
        self._rpdo: dict[int, tuple[int, list[tuple[int, int, int]]]] = {}
        self._tpdo: list[tuple[int, int, list[tuple[int, int, int]]]] = []
        self._pending: dict[int, bytes] = {}     # synchronous RPDOs since the last SYNC
        self._latched: dict[int, bytes] = {}     # those the last SYNC took, not yet applied
        self._sync_count = 0
        self._pc_hb: Optional[tuple[int, float]] = None   # (node id, timeout s)
        self._pc_hb_last: Optional[float] = None
        self.silent = False
        self.fault_code = 0
        self.fault_persistent = False
        self.received_targets: list[int] = []             # raw 0x60FF values applied
        self.node.add_write_callback(self._on_write)
        network.add_node(self.node)
        network.subscribe(0, self._on_nmt_command)
        self._store(0x6502, 0, _SUPPORTED_CSV_PV if supports_csv else (1 << 2))
        self._set_state(State.NOT_READY_TO_SWITCH_ON)

    # --- object dictionary helpers --------------------------------------------------------

    def _obj(self, index: int, subindex: int):
        # The dictionary never changes: each SYNC touches a handful of objects, and
        # canopen's lookup (with its checks) was a fifth of what answering one cost.
        key = (index, subindex)
        obj = self._objs.get(key)
        if obj is None:
            obj = self._objs[key] = self.node._find_object(index, subindex)  # noqa: SLF001
        return obj

    def _store(self, index: int, subindex: int, value: int) -> None:
        self.node.data_store.setdefault(index, {})[subindex] = \
            self._obj(index, subindex).encode_raw(value)

    def _data(self, index: int, subindex: int) -> bytes:
        # as LocalNode.get_data (no read callbacks are registered): stored, else the default
        try:
            return self.node.data_store[index][subindex]
        except KeyError:
            return self.node.get_data(index, subindex)

    def read(self, index: int, subindex: int = 0) -> int:
        """Return the current raw value of an object (the emulator's own view)."""
        return self._obj(index, subindex).decode_raw(self._data(index, subindex))

    def _set_state(self, state: State) -> None:
        extra = SW_REMOTE | (SW_VOLTAGE_ENABLED if state in ENERGISED or
                             state in (State.READY_TO_SWITCH_ON, State.SWITCHED_ON) else 0)
        if state is State.OPERATION_ENABLED and abs(self.demand - self._target) < 1e-9:
            extra |= SW_TARGET_REACHED
        self.state = state
        self._store(0x6041, 0, encode_statusword(state, extra))

    # --- NMT ------------------------------------------------------------------------------

    def boot(self) -> None:
        """Power on: boot-up message, PRE-OPERATIONAL, heartbeat per 0x1017."""
        with self._lock:
            self._reset_application()
            self.node.nmt.send_command(0x82)      # state INITIALISING: sends the boot-up
            self.node.nmt.send_command(0x80)      # -> PRE-OPERATIONAL, starts the heartbeat

    def _reset_application(self) -> None:
        self._pending.clear()
        self._latched.clear()
        self._rpdo.clear()
        self._tpdo.clear()
        self.demand = self._target = 0.0
        self._prev_cw = 0
        self.fault_code = 0
        self._store(0x603F, 0, 0)
        self._set_state(State.SWITCH_ON_DISABLED)

    def _on_nmt_command(self, can_id: int, data: bytearray, timestamp: float) -> None:
        cmd, node_id = struct.unpack_from('BB', data)
        if node_id not in (0, self.id) or self.silent:
            return
        with self._lock:
            if cmd in (0x81, 0x82):   # reset node / reset communication: reboot
                self.node.nmt.stop_heartbeat()
                # both resets restore the communication objects, reset node everything
                supported = self.read(0x6502)
                for index in list(self.node.data_store):
                    if cmd == 0x81 or 0x1000 <= index < 0x2000:
                        del self.node.data_store[index]
                self._store(0x6502, 0, supported)
                self._pc_hb = None
                self._pc_hb_last = None
                self.boot()
            elif cmd == 0x01:
                self._apply_pdo_config()
            elif cmd in (0x02, 0x80):
                self._unsubscribe_rpdos()

    @property
    def nmt_state(self) -> str:
        """NMT state as canopen names it."""
        return self.node.nmt.state

    # --- PDOs -----------------------------------------------------------------------------

    def _mapping(self, map_index: int) -> list[tuple[int, int, int]]:
        n = self.read(map_index, 0)
        entries = []
        for sub in range(1, n + 1):
            v = self.read(map_index, sub)
            entries.append((v >> 16, (v >> 8) & 0xFF, v & 0xFF))
        return entries

    def _apply_pdo_config(self) -> None:
        self._unsubscribe_rpdos()
        for n in range(4):
            if 0x1400 + n in self.node.object_dictionary:
                cob = self.read(0x1400 + n, 1)
                if not cob & _PDO_INVALID:
                    self._rpdo[cob & 0x7FF] = (self.read(0x1400 + n, 2), self._mapping(0x1600 + n))
                    self.network.subscribe(cob & 0x7FF, self._on_rpdo)
            if 0x1800 + n in self.node.object_dictionary:
                cob = self.read(0x1800 + n, 1)
                if not cob & _PDO_INVALID:
                    self._tpdo.append((cob & 0x7FF, self.read(0x1800 + n, 2),
                                       self._mapping(0x1A00 + n)))

    def _unsubscribe_rpdos(self) -> None:
        for cob in list(self._rpdo):
            try:
                self.network.unsubscribe(cob, self._on_rpdo)
            except (KeyError, ValueError):
                pass
        self._rpdo.clear()
        self._tpdo.clear()

    def _on_rpdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self._lock:
            if self.silent or can_id not in self._rpdo:
                return
            trans, mapping = self._rpdo[can_id]
            if len(data) != sum(bits for _i, _s, bits in mapping) // 8:
                return     # wrong length: a real drive sends EMCY 0x8210; ignored here
            if trans <= 240:
                self._pending[can_id] = bytes(data)   # synchronous: takes effect at SYNC
            else:
                self._write_mapped(mapping, bytes(data))

    def _write_mapped(self, mapping: list[tuple[int, int, int]], data: bytes) -> None:
        offset = 0
        for index, sub, bits in mapping:
            n = bits // 8
            self.node.set_data(index, sub, data[offset:offset + n])
            offset += n

    def _tpdo_frames(self) -> list[tuple[int, bytes]]:
        frames = []
        for cob, trans, mapping in self._tpdo:
            if 1 <= trans <= 240 and self._sync_count % trans == 0:
                data = b''.join(self._data(i, s)[:bits // 8] for i, s, bits in mapping)
                frames.append((cob, data))
        return frames

    # --- SYNC: the emulated rig calls these around one plant step -------------------------

    def sync_sample(self, pulley_angle: float, pulley_velocity: float) -> None:
        """Sample the actual values at SYNC and send the synchronous TPDOs."""
        with self._lock:
            self._store(0x6064, 0, self.units.angle_to_drive(pulley_angle))
            self._store(0x606C, 0, self.units.velocity_to_drive(pulley_velocity))
            if self.silent or self.nmt_state != 'OPERATIONAL':
                return
            # the RPDOs received before this SYNC are the ones it applies, even when the
            # emulator applies them a little later (sync_apply)
            self._latched, self._pending = self._pending, {}
            self._sync_count += 1
            frames = self._tpdo_frames()
        for cob, data in frames:
            self.network.send_message(cob, data)

    def sync_apply(self, period: float) -> float:
        """Apply the RPDOs latched at the last SYNC, advance one period; return the demand."""
        with self._lock:
            latched, self._latched = self._latched, {}
            if not self.silent and self.nmt_state == 'OPERATIONAL':
                for cob, data in latched.items():
                    if cob in self._rpdo:
                        self._write_mapped(self._rpdo[cob][1], data)
            self._advance(period)
            return self.demand

    def advance(self, period: float) -> float:
        """Advance the drive by one period without a SYNC; return the demand.

        The latched synchronous RPDOs wait for the next SYNC (CiA 301): a drive whose PC is
        silent, or whose SYNC is late, keeps the demand the last SYNC applied.
        """
        with self._lock:
            self._advance(period)
            return self.demand

    def _advance(self, period: float) -> None:
        """Velocity demand over the next period (CSV: the target; quick stop: the ramp)."""
        if self.state is State.OPERATION_ENABLED:
            self.demand = self._target
        elif self.state is State.QUICK_STOP_ACTIVE:
            step = self._decel(0x6085) * period
            self.demand = 0.0 if abs(self.demand) <= step else \
                self.demand - step * (1.0 if self.demand > 0 else -1.0)
            if self.demand == 0.0 and not stays_in_quick_stop(self.read(0x605A)):
                self._set_state(State.SWITCH_ON_DISABLED)
        elif self.state is State.FAULT_REACTION_ACTIVE:
            self.demand = 0.0
            self._set_state(State.FAULT)
        else:
            self.demand = 0.0
        if self.state is State.OPERATION_ENABLED:
            self._set_state(State.OPERATION_ENABLED)   # refresh 'target reached'

    def _decel(self, index: int) -> float:
        """Return a deceleration object (velocity units per s) in pulley rad/s^2."""
        return abs(self.units.velocity_from_drive(self.read(index)))

    # --- controlword, mode, heartbeat consumer --------------------------------------------

    def _on_write(self, index: int, subindex: int, od, data: bytes) -> None:
        if index == 0x6040:
            self._on_controlword(struct.unpack('<H', data)[0])
        elif index == 0x60FF:
            raw = struct.unpack('<i', data)[0]
            self.received_targets.append(raw)
            vmax = abs(self.units.velocity_from_drive(self.read(0x607F)))
            v = self.units.velocity_from_drive(raw)
            self._target = max(-vmax, min(vmax, v))
        elif index == 0x6060:
            mode = struct.unpack('<b', data)[0]
            supported = self.read(0x6502)
            if mode not in (OperationMode.CYCLIC_SYNC_VELOCITY, OperationMode.PROFILE_VELOCITY) \
                    or not supported & (1 << (mode - 1)):
                raise SdoAbortedError(0x06090030)    # value range of parameter exceeded
            self._store(0x6061, 0, mode)
        elif index == 0x1016 and subindex == 1:
            value = struct.unpack('<I', data)[0]
            node, ms = (value >> 16) & 0x7F, value & 0xFFFF
            self._watch_heartbeat(node, ms / 1000.0 if node and ms else 0.0)

    def _on_controlword(self, cw: int) -> None:
        edge = bool(cw & CW_FAULT_RESET) and not self._prev_cw & CW_FAULT_RESET
        self._prev_cw = cw
        cmd = decode_controlword(cw)
        if cmd is Command.FAULT_RESET:
            if self.state is State.FAULT and edge and not self.fault_persistent:
                self.fault_code = 0
                self._store(0x603F, 0, 0)
                self._store(0x1001, 0, 0)
                self._set_state(State.SWITCH_ON_DISABLED)
                self._emcy(0x0000, 0)
            return
        if self.state is State.QUICK_STOP_ACTIVE and cmd is Command.ENABLE_OPERATION \
                and not stays_in_quick_stop(self.read(0x605A)):
            return
        nxt = DEVICE_TRANSITIONS.get((self.state, cmd))
        if nxt is not None and nxt is not self.state:
            self._set_state(nxt)

    def _watch_heartbeat(self, node: int, timeout: float) -> None:
        if self._pc_hb is not None:
            try:
                self.network.unsubscribe(0x700 + self._pc_hb[0], self._on_pc_heartbeat)
            except (KeyError, ValueError):
                pass
        self._pc_hb = (node, timeout) if timeout > 0 else None
        self._pc_hb_last = None
        if self._pc_hb is not None:
            self.network.subscribe(0x700 + node, self._on_pc_heartbeat)

    def _on_pc_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if not self.silent:
            self._pc_hb_last = time.monotonic()

    def check_heartbeat_consumer(self, now: float) -> None:
        """Fault with EMCY 0x8130 if the watched heartbeat (once seen) is overdue."""
        with self._lock:
            if self._pc_hb is None or self._pc_hb_last is None:
                return
            if now - self._pc_hb_last > self._pc_hb[1]:
                self._pc_hb_last = None      # one event per loss, re-armed by the next beat
                if self.state not in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                    self._fault(0x8130)

    # --- fault injection ------------------------------------------------------------------

    def _emcy(self, code: int, register: int) -> None:
        if not self.silent:
            self.node.emcy.send(code, register)

    def _fault(self, code: int) -> None:
        self.fault_code = code
        self._store(0x603F, 0, code)
        self._store(0x1001, 0, 0x01 | (0x10 if code & 0xFF00 == 0x8100 else 0))
        self._set_state(State.FAULT_REACTION_ACTIVE)
        self._emcy(code, self.read(0x1001))

    def inject_fault(self, code: int = 0xFF01, persistent: bool = False) -> None:
        """Raise a drive fault: EMCY ``code``, 0x603F, FAULT REACTION ACTIVE -> FAULT.

        ``persistent`` faults survive a fault reset until :meth:`clear_fault`.
        """
        with self._lock:
            self.fault_persistent = persistent
            self._fault(code)

    def clear_fault(self) -> None:
        """Let the next fault reset succeed (the cause has gone)."""
        with self._lock:
            self.fault_persistent = False

    def go_silent(self) -> None:
        """Cut the node off the bus (unplugged cable): nothing sent, nothing received.

        The drive itself keeps running at its last demand until its heartbeat consumer
        misses the PC and faults it, as a real drive would.
        """
        with self._lock:
            if not self.silent:
                self.network.unsubscribe(self.node.sdo.rx_cobid, self.node.sdo.on_request)
            self.silent = True
            self.node.nmt.stop_heartbeat()

    def stop(self) -> None:
        """Stop the heartbeat task (emulator shutdown)."""
        self.node.nmt.stop_heartbeat()
