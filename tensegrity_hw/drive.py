# SPDX-License-Identifier: Apache-2.0
"""PC side of one CiA 402 cable drive over a canopen ``RemoteNode``.

Configuration (SDO, only in :meth:`Cia402Drive.configure` / :meth:`map_pdos`, never in the
cycle) and the cyclic process data: RPDO1 = controlword 0x6040 + target velocity 0x60FF,
TPDO1 = statusword 0x6041 + mode display 0x6061, TPDO2 = position actual 0x6064 + velocity
actual 0x606C, all synchronous (transmission type 1). Callbacks (TPDO, heartbeat, EMCY) run on
the CAN notifier thread and only copy values under a lock.
"""

from __future__ import annotations

from dataclasses import dataclass
import logging
import struct
import threading
import time
from typing import NamedTuple, Optional

import canopen
from canopen.emcy import EmcyError
from canopen.objectdictionary.datatypes import INTEGER8, INTEGER32, UNSIGNED16
from canopen.sdo import SdoAbortedError, SdoCommunicationError

from tensegrity_hw import cia402
from tensegrity_hw.cia402 import OperationMode, QuickStopOption, State
from tensegrity_hw.errors import DriveConfigError
from tensegrity_hw.units import DriveUnits, saturate_int32

logger = logging.getLogger(__name__)

_RPDO1 = struct.Struct('<Hi')     # controlword (0x6040), target velocity (0x60FF)
_TPDO1 = struct.Struct('<Hb')     # statusword (0x6041), modes of operation display (0x6061)
_TPDO2 = struct.Struct('<ii')     # position actual (0x6064), velocity actual (0x606C)

OBJECT_NAMES = {
    0x1006: 'communication cycle period', 0x1016: 'consumer heartbeat time',
    0x1017: 'producer heartbeat time', 0x605A: 'quick stop option code',
    0x6060: 'modes of operation', 0x6061: 'modes of operation display',
    0x607F: 'max profile velocity', 0x6083: 'profile acceleration',
    0x6084: 'profile deceleration', 0x6085: 'quick stop deceleration',
    0x60C2: 'interpolation time period', 0x6502: 'supported drive modes',
}


@dataclass(frozen=True)
class DriveConfig:
    """Configuration of one drive (written by SDO at configure)."""

    node_id: int
    units: DriveUnits = DriveUnits()
    mode: int = OperationMode.CYCLIC_SYNC_VELOCITY
    fallback_mode: Optional[int] = OperationMode.PROFILE_VELOCITY
    sync_period_us: int = 7000             # 0x1006 and 0x60C2 (7 ms = 7 x 10^-3 s)
    heartbeat_producer_ms: int = 50        # 0x1017
    heartbeat_consumer_ms: int = 100       # 0x1016.1: how long the drive tolerates a silent PC
    master_node_id: int = 127              # whose heartbeat the drive watches
    quick_stop_option: int = QuickStopOption.QUICK_STOP_RAMP_STAY
    max_velocity: float = 30.0             # 0x607F, pulley rad/s
    quick_stop_decel: float = 500.0        # 0x6085, pulley rad/s^2
    profile_accel: float = 200.0           # 0x6083 / 0x6084 (PV fallback), pulley rad/s^2

    def __post_init__(self) -> None:
        if not 1 <= int(self.node_id) <= 127:
            raise ValueError(f'node_id must be in 1..127, got {self.node_id!r}')
        if self.mode not in (OperationMode.CYCLIC_SYNC_VELOCITY, OperationMode.PROFILE_VELOCITY):
            raise ValueError(f'mode must be 9 (CSV) or 3 (PV), got {self.mode!r}')
        if self.fallback_mode not in (None, OperationMode.PROFILE_VELOCITY):
            raise ValueError(f'fallback_mode must be 3 (PV) or None, got {self.fallback_mode!r}')
        if self.sync_period_us <= 0 or self.sync_period_us % 1000:
            raise ValueError('sync_period_us must be a positive multiple of 1000 (0x60C2 is in '
                             f'ms here), got {self.sync_period_us!r}')
        if not 0 <= self.quick_stop_option <= 8:
            raise ValueError(f'quick_stop_option must be in 0..8, got {self.quick_stop_option!r}')
        for name in ('max_velocity', 'quick_stop_decel', 'profile_accel'):
            if not getattr(self, name) > 0:
                raise ValueError(f'{name} must be > 0, got {getattr(self, name)!r}')
        if self.heartbeat_producer_ms <= 0 or self.heartbeat_consumer_ms <= 0:
            raise ValueError('heartbeat times must be > 0 ms')


class DriveSample(NamedTuple):
    """The latest process data of one drive (raw drive units)."""

    statusword: int
    state: Optional[State]          # None before the first TPDO1 or if undecodable
    mode_display: int
    position: int                   # increments
    velocity: int                   # drive velocity units
    status_time: float              # monotonic arrival of TPDO1 (s), 0 if never
    position_time: float            # monotonic arrival of TPDO2 (s), 0 if never


class EmcyRecord(NamedTuple):
    """An EMCY as received."""

    code: int
    register: int
    text: str
    time: float                     # monotonic (s)


class Cia402Drive:
    """One CiA 402 drive seen from the PC."""

    def __init__(self, network: canopen.Network, od: canopen.ObjectDictionary,
                 cfg: DriveConfig) -> None:
        self.cfg = cfg
        self.node = canopen.RemoteNode(cfg.node_id, od)
        network.add_node(self.node)
        self._lock = threading.Lock()
        self._booted = threading.Event()
        self._hb_time = 0.0
        self._sample = DriveSample(0, None, 0, 0, 0, 0.0, 0.0)
        self._emcy: list[EmcyRecord] = []
        self.mode = cfg.mode
        self.node.nmt.add_heartbeat_callback(self._on_heartbeat)
        self.node.emcy.add_callback(self._on_emcy)
        self._rpdo: Optional[canopen.pdo.PdoMap] = None

    # --- notifier-thread callbacks --------------------------------------------------------

    def _on_heartbeat(self, state: int) -> None:
        with self._lock:
            self._hb_time = time.monotonic()
        if state == 0:
            self._booted.set()

    def _on_emcy(self, err: EmcyError) -> None:
        with self._lock:
            self._emcy.append(EmcyRecord(err.code, err.register, cia402.emcy_text(err.code),
                                         time.monotonic()))
            del self._emcy[:-20]

    # The TPDO callbacks unpack the frames of the mapping map_pdos made (checked there):
    # canopen's PdoVariable getters took two thirds of the notifier's time per frame.
    def _on_tpdo1(self, pdo: canopen.pdo.PdoMap) -> None:
        if len(pdo.data) != _TPDO1.size:
            return          # not the mapping this PC configured: dropped
        sw, mode = _TPDO1.unpack(pdo.data)
        try:
            state: Optional[State] = cia402.decode_statusword(sw)
        except ValueError:
            state = None
        with self._lock:
            self._sample = self._sample._replace(statusword=sw, state=state, mode_display=mode,
                                                 status_time=time.monotonic())

    def _on_tpdo2(self, pdo: canopen.pdo.PdoMap) -> None:
        if len(pdo.data) != _TPDO2.size:
            return
        pos, vel = _TPDO2.unpack(pdo.data)
        with self._lock:
            self._sample = self._sample._replace(position=pos, velocity=vel,
                                                 position_time=time.monotonic())

    # --- state for the cycle and diagnostics ----------------------------------------------

    def sample(self) -> DriveSample:
        """Return the latest process data (a copy)."""
        with self._lock:
            return self._sample

    def heartbeat_time(self) -> float:
        """Monotonic time of the last heartbeat / boot-up (s), 0 if none."""
        with self._lock:
            return self._hb_time

    def emcy_log(self) -> list[EmcyRecord]:
        """Return the last EMCYs, oldest first."""
        with self._lock:
            return list(self._emcy)

    @property
    def nmt_state(self) -> str:
        """NMT state from the last heartbeat (canopen's names)."""
        return self.node.nmt.state

    # --- boot and SDO configuration (configure transition only) ---------------------------

    def clear_boot(self) -> None:
        """Forget an earlier boot-up (before sending reset communication)."""
        self._booted.clear()

    def wait_boot(self, timeout: float) -> bool:
        """Wait for a boot-up message; True if one came."""
        return self._booted.wait(timeout)

    def _write(self, index: int, subindex: Optional[int], value: int) -> None:
        try:
            obj = self.node.sdo[index] if subindex is None else self.node.sdo[index][subindex]
            obj.raw = value
        except (SdoAbortedError, SdoCommunicationError) as exc:
            where = f'0x{index:04X}' + ('' if subindex is None else f'.{subindex}')
            msg = (f'drive node {self.cfg.node_id}: writing {where} '
                   f'({OBJECT_NAMES.get(index, "?")}) = {value} failed: {exc}')
            raise DriveConfigError(msg) from None

    def _read(self, index: int, subindex: Optional[int] = None) -> int:
        try:
            obj = self.node.sdo[index] if subindex is None else self.node.sdo[index][subindex]
            return int(obj.raw)
        except (SdoAbortedError, SdoCommunicationError) as exc:
            msg = (f'drive node {self.cfg.node_id}: reading 0x{index:04X} '
                   f'({OBJECT_NAMES.get(index, "?")}) failed: {exc}')
            raise DriveConfigError(msg) from None

    def _units_per_s2(self, accel: float) -> int:
        return abs(saturate_int32(accel / self.cfg.units.rad_s_per_unit))

    def configure(self) -> int:
        """Write the drive parameters by SDO (NMT PRE-OPERATIONAL); return the mode in use.

        CSV (9) is used when 0x6502 says it is supported, else the PV fallback (3) if
        configured, else DriveConfigError. The mode display 0x6061 is read back.
        """
        c, u = self.cfg, self.cfg.units
        mode = c.mode
        if 0x6502 in self.node.object_dictionary:
            supported = self._read(0x6502)
            if not supported & (1 << (mode - 1)):
                if c.fallback_mode is None or not supported & (1 << (c.fallback_mode - 1)):
                    msg = (f'drive node {c.node_id} supports neither mode {mode} nor the '
                           f'fallback {c.fallback_mode} (0x6502 = 0x{supported:08X})')
                    raise DriveConfigError(msg)
                logger.warning('drive node %d: mode %d not supported, using fallback %d',
                               c.node_id, mode, c.fallback_mode)
                mode = c.fallback_mode
        self._write(0x6060, None, mode)
        shown = self._read(0x6061)
        if shown != mode:
            msg = f'drive node {c.node_id}: 0x6061 shows mode {shown} after writing {mode}'
            raise DriveConfigError(msg)
        self.mode = mode
        self._write(0x1006, None, c.sync_period_us)
        self._write(0x60C2, 1, c.sync_period_us // 1000)
        self._write(0x60C2, 2, -3)
        self._write(0x1017, None, c.heartbeat_producer_ms)
        self._write(0x1016, 1, (c.master_node_id << 16) | c.heartbeat_consumer_ms)
        self._write(0x605A, None, c.quick_stop_option)
        self._write(0x607F, None, abs(u.velocity_to_drive(c.max_velocity)))
        self._write(0x6085, None, self._units_per_s2(c.quick_stop_decel))
        self._write(0x6083, None, self._units_per_s2(c.profile_accel))
        self._write(0x6084, None, self._units_per_s2(c.profile_accel))
        return mode

    def map_pdos(self) -> None:
        """Map RPDO1 / TPDO1 / TPDO2 (synchronous) and disable every other PDO, by SDO."""
        try:
            self.node.rpdo.read()
            self.node.tpdo.read()
            layout = {('r', 1): (0x6040, 0x60FF), ('t', 1): (0x6041, 0x6061),
                      ('t', 2): (0x6064, 0x606C)}
            for kind, maps in (('r', self.node.rpdo), ('t', self.node.tpdo)):
                for n, pdo in maps.map.items():
                    entries = layout.get((kind, n))
                    if entries is None:
                        pdo.enabled = False
                    else:
                        pdo.clear()
                        for index in entries:
                            pdo.add_variable(index)
                        pdo.cob_id = pdo.predefined_cob_id
                        pdo.trans_type = 1
                        pdo.enabled = True
                    pdo.save()
        except (SdoAbortedError, SdoCommunicationError) as exc:
            msg = f'drive node {self.cfg.node_id}: PDO mapping failed: {exc}'
            raise DriveConfigError(msg) from None
        self.node.tpdo[1].add_callback(self._on_tpdo1)
        self.node.tpdo[2].add_callback(self._on_tpdo2)
        self._rpdo = self.node.rpdo[1]
        for name, pdo, want in (('RPDO1', self._rpdo, [UNSIGNED16, INTEGER32]),
                                ('TPDO1', self.node.tpdo[1], [UNSIGNED16, INTEGER8]),
                                ('TPDO2', self.node.tpdo[2], [INTEGER32, INTEGER32])):
            types = [v.od.data_type for v in pdo]
            if types != want:
                msg = (f'drive node {self.cfg.node_id}: the EDS gives the objects of {name} '
                       f'data types {types}, not {want}')
                raise DriveConfigError(msg)

    # --- cyclic path (no SDO) -------------------------------------------------------------

    def send(self, controlword: int, velocity: float) -> int:
        """Send RPDO1 with the controlword and the target velocity (pulley rad/s).

        Returns the raw target sent (drive units). Raises can.CanError if the bus refuses.
        """
        raw = self.cfg.units.velocity_to_drive(velocity)
        pdo = self._rpdo
        if pdo is None:
            raise RuntimeError(f'drive node {self.cfg.node_id}: PDOs are not mapped')
        # The frame of the mapping map_pdos made, packed here: through canopen's PdoVariable
        # setters it cost 130 us per drive and cycle on a slow PC, 10x the packing.
        self.node.network.send_message(pdo.cob_id, _RPDO1.pack(controlword & 0xFFFF, raw))
        return raw
