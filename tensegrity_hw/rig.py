# SPDX-License-Identifier: Apache-2.0
"""The rig over CAN: two CiA 402 drives + the sensor board, behind read()/write().

Shaped like ros2_control's hardware component: lifecycle methods (:meth:`Rig.configure`,
:meth:`activate`, :meth:`deactivate`, :meth:`cleanup`, :meth:`emergency_stop`) and the cyclic
:meth:`write` (RPDO1 to each drive, then SYNC) and :meth:`read` (what the devices sampled at
that SYNC). The bus is passed in (``canopen.Network(bus=...)``), so tests run it on python-can's
``virtual`` interface against the emulators.

Threads: CAN callbacks run on the notifier thread and only copy data under locks; the cycle
(:meth:`start_cycle`, one thread, absolute 7 ms deadlines) does write -> receive window ->
read -> ``on_sample``; lifecycle and operator calls come from the caller's thread and only set
targets under a lock, then wait for the cycle to get there. No SDO in the cycle.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from enum import Enum
import logging
import math
import os
import threading
import time
from typing import Any, NamedTuple, Optional

import can
import canopen
from canopen.sdo import SdoAbortedError, SdoCommunicationError
import numpy as np

from tensegrity_hw import cia402
from tensegrity_hw.cia402 import State
from tensegrity_hw.drive import Cia402Drive, DriveConfig
from tensegrity_hw.errors import DeviceMissingError, HwConfigError, HwError, StateTransitionError
from tensegrity_hw.safety import (
    DeviceHealth,
    SafetyInputs,
    SafetyLimits,
    SafetyMonitor,
    SwingState,
    Trip,
)
from tensegrity_hw.sensor_board import sensor_board_od, SensorBoard
from tensegrity_hw.units import DriveUnits, EncoderUnits, LoadCellCalibration
from tensegrity_mpc.config import config_file
from tensegrity_mpc.model import (
    feasible_angle_range,
    MechanismParams,
    rho_for_tensions,
    TensionLimits,
)

logger = logging.getLogger(__name__)

# SocketCAN error classes in the error frame's id (linux/can/error.h)
CAN_ERR_CRTL = 0x004
CAN_ERR_BUSOFF = 0x040
CAN_ERR_CRTL_PASSIVE = 0x10 | 0x20   # data[1]: RX / TX error passive


class Phase(Enum):
    """Where the rig is in its lifecycle."""

    UNCONFIGURED = 'unconfigured'
    CONFIGURED = 'configured'        # nodes booted and configured, NMT pre-operational
    INACTIVE = 'inactive'            # cycle running, states readable, no motion commands
    ACTIVE = 'active'                # drives enabled, commands applied


@dataclass(frozen=True)
class RigConfig:
    """Everything the rig needs, validated (SI units)."""

    drives: tuple[DriveConfig, DriveConfig]
    # the shipped files, found as the YAML files are (colcon install, pip install, checkout)
    eds_path: str = field(default_factory=lambda: str(config_file('tensegrity_drive.eds')))
    dbc_path: str = field(default_factory=lambda: str(config_file('tensegrity_sensors.dbc')))
    sensor_node_id: int = 3
    encoder: EncoderUnits = EncoderUnits()
    cells: tuple[LoadCellCalibration, LoadCellCalibration] = (LoadCellCalibration(),
                                                              LoadCellCalibration())
    sync_period: float = 0.007          # s
    rx_window: float = 0.002            # s after SYNC to collect the devices' answers
    master_node_id: int = 127
    master_heartbeat_ms: int = 20
    sensor_heartbeat_ms: int = 50
    boot_timeout: float = 2.0           # s
    state_timeout: float = 1.0          # s for CiA 402 transitions
    limits: SafetyLimits = SafetyLimits()
    mechanism: MechanismParams = MechanismParams()
    cable_zero: str = 'tension'         # 'tension': rho offsets from tau and theta at activate
    cable_offset: tuple[float, float] = (0.0, 0.0)   # m, with cable_zero = 'fixed'
    deactivate_disable: bool = True     # deactivate ends in SWITCH ON DISABLED (else QS)
    cycle_priority: int = 0             # SCHED_FIFO priority of the cycle thread, 0 = off

    def __post_init__(self) -> None:
        if len(self.drives) != 2:
            raise HwConfigError(f'need 2 drives, got {len(self.drives)}')
        ids = [d.node_id for d in self.drives] + [self.sensor_node_id, self.master_node_id]
        if len(set(ids)) != len(ids):
            raise HwConfigError(f'node ids must differ (drives, sensor board, master): {ids}')
        if not 0.0 < self.rx_window < self.sync_period:
            raise HwConfigError(f'rx_window ({self.rx_window}) must be in (0, sync_period '
                                f'= {self.sync_period})')
        for d in self.drives:
            if d.sync_period_us != round(self.sync_period * 1e6):
                raise HwConfigError(f'drive node {d.node_id}: sync_period_us '
                                    f'{d.sync_period_us} != sync_period {self.sync_period} s')
        for name in ('sensor_node_id', 'master_node_id'):
            if not 1 <= getattr(self, name) <= 127:
                raise HwConfigError(f'{name} must be in 1..127, got {getattr(self, name)}')
        for name in ('boot_timeout', 'state_timeout'):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise HwConfigError(f'{name} must be a finite number > 0 (s), got {v}')
        if self.sensor_heartbeat_ms <= 0:
            raise HwConfigError(f'sensor_heartbeat_ms must be > 0, got '
                                f'{self.sensor_heartbeat_ms}')
        # The drives' consumer must outlast the PC's heartbeat period, or they fault at once.
        for d in self.drives:
            if not 0 < self.master_heartbeat_ms < d.heartbeat_consumer_ms:
                raise HwConfigError(f'master_heartbeat_ms must be in (0, drives.'
                                    f'heartbeat_consumer_ms = {d.heartbeat_consumer_ms}), got '
                                    f'{self.master_heartbeat_ms}')
        if not 0 <= self.cycle_priority <= 99:
            raise HwConfigError(f'cycle_priority must be in 0..99 (SCHED_FIFO), got '
                                f'{self.cycle_priority}')
        if not all(math.isfinite(v) for v in self.cable_offset):
            raise HwConfigError(f'cable_offset must be finite, got {self.cable_offset}')
        if self.cable_zero not in ('tension', 'fixed'):
            raise HwConfigError(f"cable_zero must be 'tension' or 'fixed', got "
                                f'{self.cable_zero!r}')
        for p in (self.eds_path, self.dbc_path):
            if not os.path.isfile(p):
                raise HwConfigError(f'no such file: {p}')

    @classmethod
    def from_params(cls, params: Mapping[str, Any]) -> RigConfig:
        """Build from the nested ``hw_interface`` parameters (config/hw.yaml + mechanism)."""
        try:
            return cls._from_params(params)
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, HwConfigError):
                raise
            msg = f'hw_interface parameters: {exc}'
            raise HwConfigError(msg) from None

    @classmethod
    def _from_params(cls, p: Mapping[str, Any]) -> RigConfig:
        mech = MechanismParams.from_dict(p.get('mechanism', {}))
        period = float(p.get('sample_time', 0.007))
        dr = p.get('drives', {})
        un = p.get('units', {})
        ids = list(dr.get('node_ids', [1, 2]))
        direction = list(dr.get('direction', [1, 1]))
        if len(ids) != 2 or len(direction) != 2:
            raise HwConfigError(f'drives.node_ids and drives.direction need 2 entries, got '
                                f'{ids} and {direction}')
        drives = tuple(DriveConfig(
            node_id=int(nid),
            units=DriveUnits(increments_per_rev=int(un.get('increments_per_rev', 2048)),
                             gear_ratio=float(un.get('gear_ratio', 19.0)),
                             pulley_radius=mech.R,
                             velocity_unit_rpm=float(un.get('velocity_unit_rpm', 1.0)),
                             direction=int(direction[i])),
            mode=int(dr.get('mode', 9)),
            fallback_mode=(None if int(dr.get('fallback_mode', 3)) == 0
                           else int(dr.get('fallback_mode', 3))),
            sync_period_us=round(period * 1e6),
            heartbeat_producer_ms=int(dr.get('heartbeat_producer_ms', 50)),
            heartbeat_consumer_ms=int(dr.get('heartbeat_consumer_ms', 100)),
            master_node_id=int(p.get('master_node_id', 127)),
            quick_stop_option=int(dr.get('quick_stop_option', 6)),
            max_velocity=float(p.get('safety', {}).get('max_velocity', 30.0)),
            quick_stop_decel=float(dr.get('quick_stop_decel', 500.0)),
            profile_accel=float(dr.get('profile_accel', 200.0)),
        ) for i, nid in enumerate(ids))
        enc = p.get('encoder', {})
        lc = p.get('load_cells', {})
        off, gain = list(lc.get('offset', [0.0, 0.0])), list(lc.get('gain', [1.0, 1.0]))
        if len(off) != 2 or len(gain) != 2:
            raise HwConfigError(f'load_cells.offset and .gain need 2 entries, got {off}, {gain}')
        sf = dict(p.get('safety', {}))
        margin = sf.pop('swing_angle_margin', None)
        if margin is not None:
            # The band the controller can bring the end effector back from: the feasible
            # range of the tension limits (see tensegrity_sim/plant_sim.py), widened.
            lo, hi = feasible_angle_range(TensionLimits(**p.get('limits', {})))
            sf.setdefault('swing_theta_min', lo - float(margin))
            sf.setdefault('swing_theta_max', hi + float(margin))
        kwargs: dict[str, Any] = {
            'drives': drives,
            'encoder': EncoderUnits(int(enc.get('counts_per_rev', 1600)),
                                    int(enc.get('zero_counts', 0)),
                                    int(enc.get('direction', 1))),
            'cells': (LoadCellCalibration(float(off[0]), float(gain[0])),
                      LoadCellCalibration(float(off[1]), float(gain[1]))),
            'sync_period': period,
            'limits': SafetyLimits(**{k: (int(v) if k in ('watchdog_cycles', 'stale_cycles',
                                                         'swing_hold_cycles')
                                          else v if k == 'swing_guard'
                                          else float(v)) for k, v in sf.items()}),
            'mechanism': mech,
        }
        for key, conv in (('eds_path', str), ('dbc_path', str), ('sensor_node_id', int),
                          ('rx_window', float), ('master_node_id', int),
                          ('master_heartbeat_ms', int), ('sensor_heartbeat_ms', int),
                          ('boot_timeout', float), ('state_timeout', float),
                          ('cable_zero', str), ('deactivate_disable', bool),
                          ('cycle_priority', int)):
            if key in p and p[key] not in ('', None):
                kwargs[key] = conv(p[key])
        if 'cable_offset' in p:
            co = [float(v) for v in p['cable_offset']]
            if len(co) != 2:
                raise HwConfigError(f'cable_offset needs 2 entries, got {co}')
            kwargs['cable_offset'] = (co[0], co[1])
        return cls(**kwargs)


class RigSample(NamedTuple):
    """One cycle's measurement (SI), sampled by the devices at the SYNC sent at ``t``."""

    t: float                          # monotonic time of the SYNC (s)
    theta: float                      # rad
    theta_dot: float                  # rad/s, backward difference of the encoder
    rho: tuple[float, float]          # m
    rho_dot: tuple[float, float]      # m/s
    tau: tuple[float, float]          # N
    fresh: bool                       # every device answered this SYNC
    states: tuple[Optional[State], Optional[State]]
    command: tuple[float, float]      # pulley velocity sent with this SYNC (rad/s)
    trip: Optional[Trip]


class _BusMonitor(can.Listener):
    """Counts frames and error frames on the notifier thread."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.frames = 0
        self.error_frames = 0
        self.bus_off = False
        self.error_passive = False

    def on_message_received(self, msg: can.Message) -> None:
        with self.lock:
            self.frames += 1
            if not msg.is_error_frame:
                return
            self.error_frames += 1
            if msg.arbitration_id & CAN_ERR_BUSOFF:
                self.bus_off = True
            if msg.arbitration_id & CAN_ERR_CRTL and len(msg.data) > 1 \
                    and msg.data[1] & CAN_ERR_CRTL_PASSIVE:
                self.error_passive = True

    def clear(self) -> None:
        with self.lock:
            self.bus_off = self.error_passive = False


# _cmd_cycle before any command: every age is then beyond any watchdog
_NO_COMMAND = -(1 << 30)


@dataclass
class CycleStats:
    """Timing of the cycle thread."""

    cycles: int = 0
    overruns: int = 0                    # deadline missed by more than one period
    # SYNCs sent with a command older than a period (none came since the last SYNC), and
    # the times the command watchdog started zeroing them, once a command had come
    held_commands: int = 0
    watchdog_trips: int = 0
    late: deque = field(default_factory=lambda: deque(maxlen=20000))  # SYNC - deadline (s)
    periods: deque = field(default_factory=lambda: deque(maxlen=20000))  # SYNC intervals (s)

    def summary(self, period: float) -> dict[str, float]:
        """Return jitter figures in ms (period deviation and lateness)."""
        if len(self.periods) < 2:
            return {'cycles': float(self.cycles), 'overruns': float(self.overruns)}
        dev = np.abs(np.array(self.periods) - period) * 1e3
        late = np.array(self.late) * 1e3
        return {'cycles': float(self.cycles), 'overruns': float(self.overruns),
                'period_dev_mean_ms': float(dev.mean()),
                'period_dev_p99_ms': float(np.percentile(dev, 99)),
                'period_dev_max_ms': float(dev.max()),
                'late_mean_ms': float(late.mean()), 'late_max_ms': float(late.max())}


class Rig:
    """The rig's hardware interface over one CAN bus (owned by the caller)."""

    def __init__(self, bus: can.BusABC, cfg: RigConfig) -> None:
        self.bus = bus
        self.cfg = cfg
        self.phase = Phase.UNCONFIGURED
        self.safety = SafetyMonitor(cfg.limits, cfg.limits.swing(cfg.mechanism, cfg.sync_period))
        self.sensors = SensorBoard(cfg.dbc_path, cfg.encoder, cfg.cells)
        self.network: Optional[canopen.Network] = None
        self.drives: list[Cia402Drive] = []
        self.modes: list[int] = []
        self.stats = CycleStats()
        self._bus = _BusMonitor()
        self._lock = threading.Lock()
        self._target = State.SWITCH_ON_DISABLED
        self._reset_pending = [0, 0]
        self._cmd = (0.0, 0.0)
        self._cmd_cycle = _NO_COMMAND
        self._cycle = 0
        self._sensor_node: Optional[canopen.RemoteNode] = None
        self._sensor_booted = threading.Event()
        self._sensor_hb = 0.0
        self._hb_task: Optional[canopen.network.PeriodicMessageTask] = None
        self._thread: Optional[threading.Thread] = None
        self._stop = threading.Event()
        self._last: Optional[RigSample] = None
        self._prev_sync = 0.0
        # The cycle reads as soon as every device has answered the SYNC sent at
        # _awaited (monotonic s), and at rx_window at the latest: on a real bus the answers
        # are in after about 1 ms, and each millisecond waited is loop latency.
        self._awaited: Optional[float] = None
        self._answered = threading.Event()
        self._prev_theta: Optional[float] = None
        self._theta_dot = 0.0
        self._emcy_seen = [0, 0]
        self._send_failed: Optional[str] = None
        self._offset: Optional[tuple[float, float]] = None
        self.stale_counts = {'drive 1': 0, 'drive 2': 0, 'sensor board': 0}
        self.halted = False

    # --- lifecycle ------------------------------------------------------------------------

    def configure(self) -> None:
        """Open the network, reset communication, wait for boot-up, configure and map by SDO.

        Raises DeviceMissingError naming the silent nodes, DriveConfigError naming the object.
        The rig is left UNCONFIGURED (network closed) on failure.
        """
        if self.phase is not Phase.UNCONFIGURED:
            raise HwError(f'configure: rig is {self.phase.value}')
        cfg = self.cfg
        net = canopen.Network(bus=self.bus)
        net.listeners.append(self._bus)
        net.NOTIFIER_CYCLE = 0.1     # bounds the time cleanup waits for the notifier thread
        net.connect()
        self.network = net
        try:
            self.drives = [Cia402Drive(net, canopen.import_od(cfg.eds_path, d.node_id), d)
                           for d in cfg.drives]
            self._sensor_node = canopen.RemoteNode(cfg.sensor_node_id,
                                                   sensor_board_od(cfg.sensor_node_id))
            net.add_node(self._sensor_node)
            self._sensor_node.nmt.add_heartbeat_callback(self._on_sensor_heartbeat)
            for fid in self.sensors.frame_ids:
                net.subscribe(fid, self._on_sensor_frame)
            for d in self.drives:
                d.clear_boot()
            self._sensor_booted.clear()
            net.nmt.send_command(0x82)          # reset communication, all nodes
            self._wait_boot()
            self.modes = [d.configure() for d in self.drives]
            sw = self.safety.swing
            if sw is not None and any(m != 9 for m in self.modes):
                # Profile velocity ramps at profile_accel: slower to stop than CSV.
                decel = min(d.cfg.profile_accel for d in self.drives)
                self.safety.swing = replace(sw, deceleration=min(sw.deceleration, decel))
            for d in self.drives:
                d.map_pdos()
                for n in (1, 2):        # after the drive's own callback: its sample is set
                    d.node.tpdo[n].add_callback(self._on_drive_answer)
            self._sensor_node.sdo[0x1017].raw = cfg.sensor_heartbeat_ms
        except (SdoAbortedError, SdoCommunicationError) as exc:
            self._close_network()
            msg = f'sensor board node {cfg.sensor_node_id}: configuration failed: {exc}'
            raise HwError(msg) from None
        except Exception:
            self._close_network()
            raise
        self._offset = None if cfg.cable_zero == 'tension' else cfg.cable_offset
        self.phase = Phase.CONFIGURED

    def _wait_boot(self) -> None:
        deadline = time.monotonic() + self.cfg.boot_timeout
        waits: list[tuple[str, int, Callable[[float], bool]]] = [
            (f'drive {i + 1}', d.cfg.node_id, d.wait_boot) for i, d in enumerate(self.drives)]
        waits.append(('sensor board', self.cfg.sensor_node_id, self._sensor_booted.wait))
        missing = [(name, nid) for name, nid, wait in waits
                   if not wait(max(0.0, deadline - time.monotonic()))]
        if missing:
            names = ', '.join(f'{name} (node {nid})' for name, nid in missing)
            msg = (f'no boot-up message within {self.cfg.boot_timeout:g} s from {names}; '
                   'check power, wiring, termination, node id and bitrate')
            raise DeviceMissingError(msg, tuple(nid for _n, nid in missing))

    def activate(self) -> None:
        """NMT start, PC heartbeat, start the cycle, enable operation with zero target."""
        if self.phase is Phase.UNCONFIGURED:
            raise HwError('activate: rig is not configured')
        if self.phase is Phase.CONFIGURED:
            assert self.network is not None
            self.network.nmt.send_command(0x01)      # start remote nodes, all
            self._hb_task = self.network.send_periodic(
                0x700 + self.cfg.master_node_id, [0x05], self.cfg.master_heartbeat_ms / 1e3)
            self.start_cycle()
            self.phase = Phase.INACTIVE
        self._wait(lambda s: s.fresh, 'every device answering SYNC', self._stale_names)
        if self._offset is None:
            self._offset = self._cable_offsets(self._last)
        self.safety.rearm()
        self._recover_faults()
        with self._lock:
            self._cmd, self._cmd_cycle = (0.0, 0.0), _NO_COMMAND
            self._target = State.OPERATION_ENABLED
            self.halted = False
        self._wait_states(State.OPERATION_ENABLED)
        self.phase = Phase.ACTIVE

    def deactivate(self) -> None:
        """Zero velocity, quick stop, then disable (SWITCH ON DISABLED) if so configured.

        A drive in FAULT counts as stopped (its power stage is off, as in SWITCH ON
        DISABLED): deactivate succeeds with a warning and the fault stays latched until the
        next activate (or ``recover``) resets it. Raises StateTransitionError if the drives
        reach none of these states at standstill in ``state_timeout``; the rig is then
        INACTIVE (no motion commands) but its drives are in an unknown state.
        """
        if self.phase is not Phase.ACTIVE:
            raise HwError(f'deactivate: rig is {self.phase.value}')
        self.phase = Phase.INACTIVE
        with self._lock:
            self._target = State.QUICK_STOP_ACTIVE
        self._wait_states(State.QUICK_STOP_ACTIVE, State.SWITCH_ON_DISABLED, State.FAULT,
                          standstill=True)
        if self.cfg.deactivate_disable:
            with self._lock:
                self._target = State.SWITCH_ON_DISABLED
            self._wait_states(State.SWITCH_ON_DISABLED, State.FAULT)
        last = self._last
        if last is not None and State.FAULT in last.states:
            logger.warning('deactivate: %s (the fault is reset at the next activate)',
                           self._fault_text())

    def cleanup(self) -> None:
        """Disable the drives, stop the cycle, NMT stop all nodes, close the network."""
        if self.phase in (Phase.ACTIVE, Phase.INACTIVE):
            with self._lock:
                self._target = State.SWITCH_ON_DISABLED
            try:
                # FAULT is as off as SWITCH ON DISABLED (power stage disabled): a drive that
                # faulted on the PC's vanishing heartbeat during shutdown is done too.
                self._wait_states(State.SWITCH_ON_DISABLED, State.FAULT, timeout=0.3)
            except HwError as exc:
                logger.warning('cleanup: %s', exc)
        self.stop_cycle()
        if self.network is not None and self.network.bus is not None:
            try:
                self.network.nmt.send_command(0x02)
            except can.CanError as exc:
                logger.warning('cleanup: NMT stop failed: %s', exc)
        self._close_network()
        self.phase = Phase.UNCONFIGURED

    def emergency_stop(self) -> None:
        """Quick-stop the drives, best effort, never raising (on_error, shutdown)."""
        try:
            with self._lock:
                self._target = State.QUICK_STOP_ACTIVE
                self._cmd, self._cmd_cycle = (0.0, 0.0), _NO_COMMAND
            if self._thread is not None and self._thread.is_alive():
                try:
                    self._wait_states(State.QUICK_STOP_ACTIVE, State.SWITCH_ON_DISABLED,
                                      State.FAULT, standstill=True, timeout=0.5)
                except HwError as exc:
                    logger.warning('emergency stop: %s', exc)
            elif self.network is not None and self.drives and self.phase is not \
                    Phase.CONFIGURED:
                for d in self.drives:
                    d.send(int(cia402.Command.QUICK_STOP), 0.0)
                self.network.sync.transmit()
        except Exception as exc:  # noqa: BLE001 - best effort by definition
            logger.error('emergency stop failed: %s', exc)

    def _close_network(self) -> None:
        if self._hb_task is not None:
            self._hb_task.stop()
            self._hb_task = None
        net, self.network = self.network, None
        if net is not None:
            if net.notifier is not None:
                net.notifier.stop(1.0)
            for nid in list(net.nodes):
                del net[nid]
        self.drives = []
        self._sensor_node = None
        self._last = None

    # --- operator requests (services) -----------------------------------------------------

    def enable(self) -> None:
        """Enable operation (from SWITCH ON DISABLED or a halt) with zero target."""
        if self.phase is not Phase.ACTIVE:
            raise HwError(f'enable: rig is {self.phase.value}, not active')
        if self.safety.trip is not None:
            raise HwError(f'enable: tripped ({self.safety.trip.reason.value}: '
                          f'{self.safety.trip.detail}); use recover')
        with self._lock:
            self._cmd, self._cmd_cycle = (0.0, 0.0), _NO_COMMAND
            self._target = State.OPERATION_ENABLED
            self.halted = False
        self._wait_states(State.OPERATION_ENABLED)

    def halt(self) -> None:
        """Quick-stop both drives and keep them there (energised per 0x605A) until enable."""
        with self._lock:
            self._target = State.QUICK_STOP_ACTIVE
            self.halted = True
        if self._thread is not None:
            self._wait_states(State.QUICK_STOP_ACTIVE, State.SWITCH_ON_DISABLED, State.FAULT,
                              standstill=True)

    def recover(self) -> None:
        """Fault reset (bit-7 edge) the drives in FAULT, clear the trip, re-enable at zero.

        Raises HwError (the trip stays latched) if a fault persists or a check still fails.
        """
        if self.phase is not Phase.ACTIVE:
            raise HwError(f'recover: rig is {self.phase.value}, not active')
        self._bus.clear()
        self._send_failed = None
        self._recover_faults()
        with self._lock:
            self._cmd, self._cmd_cycle = (0.0, 0.0), _NO_COMMAND
            self._target = State.OPERATION_ENABLED
            self.halted = False
        self.safety.rearm()
        self._wait_states(State.OPERATION_ENABLED)

    def _recover_faults(self) -> None:
        """Reset drive faults and clear the latched trip; HwError if either stays."""
        self._wait(lambda s: s.fresh, 'fresh data', self._stale_names, cycles=2)
        last = self._last
        if last is not None and any(s in (State.FAULT, State.FAULT_REACTION_ACTIVE)
                                    for s in last.states):
            with self._lock:
                self._reset_pending = [2 if s in (State.FAULT, State.FAULT_REACTION_ACTIVE)
                                       else 0 for s in last.states]
            try:
                self._wait(lambda s: all(x not in (State.FAULT, State.FAULT_REACTION_ACTIVE)
                                         for x in s.states) and s.fresh,
                           'fault reset', self._fault_text, timeout=self.cfg.state_timeout)
            except StateTransitionError as exc:
                msg = f'fault persists after reset: {exc}'
                raise HwError(msg) from None
        self._wait(lambda s: s.fresh, 'fresh data', self._stale_names, cycles=2)
        reason = self.safety.clear()
        if reason is not None:
            msg = f'cannot recover, {reason}'
            raise HwError(msg)
        with self._lock:
            self._emcy_seen = [len(d.emcy_log()) for d in self.drives]

    def tare_refusal(self) -> Optional[str]:
        """Return why taring the load cells now would be unsafe (None: it is safe).

        Safe means: the rig is INACTIVE (the SYNC cycle runs, so the readings are fresh, and
        no motion command is applied), no drive is energised (a drive in QUICK STOP ACTIVE or
        OPERATION ENABLED can hold the cables in tension), and both cells read below the
        slack threshold ``safety.tau_slack``: the cables are unloaded, as far as the rig can
        tell. A tare under tension zeroes the cells at that tension, and every later reading
        (and the slack and overload trips) is off by as much.
        """
        if self.phase is not Phase.INACTIVE:
            return (f'rig is {self.phase.value}; tare only when inactive (after deactivate, '
                    'drives disabled, cables unloaded)')
        fresh: list[RigSample] = []
        try:        # one cycle in ~15 answers late on a loaded PC: wait for a fresh one
            self._wait(lambda x: bool(x.fresh and not fresh.append(x)), 'fresh data',
                       self._stale_names, timeout=0.5)
        except StateTransitionError as exc:
            return f'no fresh load-cell reading ({exc})'
        s = fresh[-1]
        energised = [f'drive {i + 1} in {x.value}' for i, x in enumerate(s.states)
                     if x in (State.OPERATION_ENABLED, State.QUICK_STOP_ACTIVE)]
        if energised:
            return ', '.join(energised) + ' (energised, can hold tension); disable it first'
        slack = self.cfg.limits.tau_slack
        loaded = [f'cable {i + 1} reads {t:.2f} N' for i, t in enumerate(s.tau)
                  if not abs(t) < slack]
        if loaded:
            return (', '.join(loaded) + f', not below the slack threshold {slack:g} N '
                    '(safety.tau_slack): unload the cables first')
        return None

    def tare(self) -> tuple[float, float]:
        """Tare the load cells (cables unloaded); return the new offsets (N).

        Raises HwError with the reason when :meth:`tare_refusal` says it is unsafe. With
        ``cable_zero: tension`` the cable offsets are found again at the next activate.
        """
        why = self.tare_refusal()
        if why is not None:
            raise HwError(f'refused: {why}')
        try:
            offsets = self.sensors.tare()
        except RuntimeError as exc:
            raise HwError(str(exc)) from None
        if self.cfg.cable_zero == 'tension':
            self._offset = None
        return offsets

    def set_command(self, velocity: tuple[float, float]) -> None:
        """Set the pulley velocity command (rad/s), applied from the next SYNC on."""
        with self._lock:
            self._cmd = (float(velocity[0]), float(velocity[1]))
            self._cmd_cycle = self._cycle

    # --- the cycle ------------------------------------------------------------------------

    def start_cycle(self, on_sample: Optional[Callable[[RigSample], None]] = None) -> None:
        """Start the cycle thread (write, receive window, read, ``on_sample``)."""
        if on_sample is not None:
            self._on_sample = on_sample
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name='rig-cycle', daemon=True)
        self._thread.start()

    def set_on_sample(self, on_sample: Optional[Callable[[RigSample], None]]) -> None:
        """Set the per-cycle callback (runs on the cycle thread)."""
        self._on_sample = on_sample

    def cycle_thread_id(self) -> Optional[int]:
        """Return the cycle thread's native id (None when it is not running)."""
        t = self._thread
        return t.native_id if t is not None else None

    def stop_cycle(self) -> None:
        """Stop the cycle thread (no more SYNC)."""
        if self._thread is not None:
            self._stop.set()
            self._thread.join(2.0)
            self._thread = None

    def _run(self) -> None:
        if self.cfg.cycle_priority > 0:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO,
                                      os.sched_param(self.cfg.cycle_priority))
            except (PermissionError, OSError, AttributeError) as exc:
                logger.warning('cycle thread: no real-time priority (%s)', exc)
        period = self.cfg.sync_period
        deadline = time.monotonic()
        while not self._stop.is_set():
            deadline += period
            delay = deadline - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif -delay > period:
                self.stats.overruns += 1
                deadline = time.monotonic()
            t = time.monotonic()
            self.stats.late.append(t - deadline)
            try:
                self._answered.clear()
                self._awaited = t
                self.write(t, t - self._prev_sync if self._prev_sync else period)
                self._answered.wait(max(0.0, t + self.cfg.rx_window - time.monotonic()))
                self._awaited = None
                sample = self.read(t, period)
                cb = self._on_sample
                if cb is not None:
                    cb(sample)
            except Exception:  # noqa: BLE001 - the cycle must survive a callback error
                logger.exception('rig cycle')

    def write(self, time_: float, period: float) -> None:
        """Send RPDO1 (controlword, target velocity) to each drive, then SYNC."""
        last = self._last
        with self._lock:
            self._cycle += 1
            target = self._target
            cmd, age = self._cmd, self._cycle - self._cmd_cycle
            pending = list(self._reset_pending)
            self._reset_pending = [max(0, n - 1) for n in pending]
        tripped = self.safety.trip is not None
        if tripped and target is State.OPERATION_ENABLED:
            target = State.QUICK_STOP_ACTIVE
        moving = self.phase is Phase.ACTIVE and target is State.OPERATION_ENABLED
        state = None
        if last is not None:
            r = self.cfg.mechanism.R
            # Sampled at the last SYNC; until this one the drives follow what was sent then.
            state = SwingState(last.tau, last.theta, last.theta_dot,
                               (last.rho_dot[0] / r, last.rho_dot[1] / r),
                               max(0.0, time_ - last.t), self._sent)
        v = self.safety.command(cmd, age, state) if moving else (0.0, 0.0)
        if moving and 2 <= age < -_NO_COMMAND // 2:     # (else no command since activation)
            self.stats.held_commands += 1
            if age == self.cfg.limits.watchdog_cycles + 1:
                self.stats.watchdog_trips += 1
        states = last.states if last is not None else (None, None)
        sent = [0.0, 0.0]
        try:
            for i, d in enumerate(self.drives):
                if pending[i]:
                    cw = cia402.fault_reset_sequence()[2 - pending[i]]
                elif states[i] is None:
                    cw = int(cia402.Command.DISABLE_VOLTAGE)
                else:
                    c = cia402.command_towards(states[i], target)
                    cw = int(c) if c is not None else int(cia402.Command.DISABLE_VOLTAGE)
                if states[i] is State.OPERATION_ENABLED and moving:
                    sent[i] = v[i]
                d.send(cw, sent[i])
            assert self.network is not None
            self.network.sync.transmit()
        except (can.CanError, RuntimeError) as exc:
            self._send_failed = f'{type(exc).__name__}: {exc}'
        if self._prev_sync:
            self.stats.periods.append(time_ - self._prev_sync)
        self._prev_sync = time_
        self.stats.cycles += 1
        self._sent = (sent[0], sent[1])

    def read(self, time_: float, period: float) -> RigSample:
        """Collect what the devices sampled at the SYNC sent at ``time_`` and run safety."""
        now = time.monotonic()
        ds = [d.sample() for d in self.drives]
        sr = self.sensors.poll()
        sensor_fresh = sr.forces_fresh and sr.encoder_fresh and sr.forces_time >= time_ \
            and sr.encoder_time >= time_
        drive_fresh = [s.status_time >= time_ and s.position_time >= time_ for s in ds]
        # late (answer to the previous SYNC arriving now) is counted, not stale
        since = self._prev_read_sync or time_
        drive_answered = [s.status_time >= since and s.position_time >= since for s in ds]
        self._prev_read_sync = time_
        for i, f in enumerate(drive_fresh):
            if not f:
                self.stale_counts[f'drive {i + 1}'] += 1
        if not sensor_fresh:
            self.stale_counts['sensor board'] += 1
        if sr.encoder_fresh:
            if self._prev_theta is not None and self._prev_sync_theta_t:
                dt = time_ - self._prev_sync_theta_t
                self._theta_dot = (sr.theta - self._prev_theta) / dt if dt > 0 else 0.0
            self._prev_theta, self._prev_sync_theta_t = sr.theta, time_
        devices = []
        for i, (d, s) in enumerate(zip(self.drives, ds, strict=True)):
            log = d.emcy_log()
            emcy = None
            if len(log) > self._emcy_seen[i]:
                new = [e for e in log[self._emcy_seen[i]:] if e.code != 0]
                if new:
                    emcy = f'0x{new[-1].code:04X} {new[-1].text}'
                self._emcy_seen[i] = len(log)     # an EMCY is an event: seen once, latched
            fault = None
            if s.state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
                fault = f'{s.state.value}' + (f' (last EMCY 0x{log[-1].code:04X} '
                                              f'{log[-1].text})' if log else '')
            hb = d.heartbeat_time()
            devices.append(DeviceHealth(f'drive {i + 1} (node {d.cfg.node_id})',
                                        now - hb if hb else math.inf,
                                        d.cfg.heartbeat_producer_ms / 1e3, drive_answered[i],
                                        fault, emcy))
        status = None
        if sr.forces_status or sr.encoder_status:
            status = (f'status bits forces 0x{sr.forces_status:02X} '
                      f'encoder 0x{sr.encoder_status:02X}')
        devices.append(DeviceHealth(f'sensor board (node {self.cfg.sensor_node_id})',
                                    now - self._sensor_hb if self._sensor_hb else math.inf,
                                    self.cfg.sensor_heartbeat_ms / 1e3, sensor_fresh,
                                    status, None))
        with self._bus.lock:
            bus_off, passive = self._bus.bus_off, self._bus.error_passive
        stats = self.sensors.stats_copy()
        trip = self.safety.check(SafetyInputs(now, sr.tau, sr.theta, sr.valid, devices,
                                              bus_off, passive, self._send_failed,
                                              stats.wrong_length))
        if trip is not None:
            logger.error('safety trip: %s: %s', trip.reason.value, trip.detail)
        off = self._offset or (0.0, 0.0)
        units = [d.cfg.units for d in self.drives]
        sample = RigSample(
            time_, sr.theta, self._theta_dot,
            (units[0].cable_from_drive(ds[0].position, off[0]),
             units[1].cable_from_drive(ds[1].position, off[1])),
            (units[0].cable_velocity_from_drive(ds[0].velocity),
             units[1].cable_velocity_from_drive(ds[1].velocity)),
            sr.tau, all(drive_fresh) and sensor_fresh, (ds[0].state, ds[1].state),
            self._sent, self.safety.trip)
        self._last = sample
        return sample

    _prev_sync_theta_t = 0.0
    _prev_read_sync = 0.0
    _sent = (0.0, 0.0)
    _on_sample: Optional[Callable[[RigSample], None]] = None

    # --- notifier-thread callbacks --------------------------------------------------------

    def _on_sensor_frame(self, can_id: int, data: bytearray, timestamp: float) -> None:
        self.sensors.on_frame(can_id, bytes(data), time.monotonic())
        self._check_answered()

    def _on_drive_answer(self, pdo: canopen.pdo.PdoMap) -> None:
        self._check_answered()

    def _check_answered(self) -> None:
        since = self._awaited
        if since is None:
            return
        for d in self.drives:
            s = d.sample()
            if s.status_time < since or s.position_time < since:
                return
        forces, encoder = self.sensors.arrival_times()
        if forces >= since and encoder >= since:
            self._answered.set()

    def _on_sensor_heartbeat(self, state: int) -> None:
        self._sensor_hb = time.monotonic()
        if state == 0:
            self._sensor_booted.set()

    # --- helpers --------------------------------------------------------------------------

    def _cable_offsets(self, s: Optional[RigSample]) -> tuple[float, float]:
        """Offsets so that rho matches the tensions and angle through eq. (2) (nominal k, L)."""
        assert s is not None
        rho = rho_for_tensions(self.cfg.mechanism, s.theta, np.array(s.tau))
        off = self._offset or (0.0, 0.0)
        return (float(rho[0] - (s.rho[0] - off[0])), float(rho[1] - (s.rho[1] - off[1])))

    def _stale_names(self) -> str:
        s = self._last
        if s is None:
            return 'no cycle completed'
        return 'stale: ' + ', '.join(k for k, v in self.stale_counts.items() if v) or 'none'

    def _fault_text(self) -> str:
        parts = []
        for i, d in enumerate(self.drives):
            log = d.emcy_log()
            st = self._last.states[i] if self._last else None
            parts.append(f'drive {i + 1}: {st.value if st else "?"}' +
                         (f', last EMCY 0x{log[-1].code:04X} {log[-1].text}' if log else ''))
        return '; '.join(parts)

    def _wait(self, pred: Callable[[RigSample], bool], what: str,
              detail: Callable[[], str], timeout: Optional[float] = None,
              cycles: int = 1) -> None:
        timeout = self.cfg.state_timeout if timeout is None else timeout
        deadline = time.monotonic() + timeout
        ok = 0
        seen: Optional[RigSample] = None
        while time.monotonic() < deadline:
            s = self._last
            if s is not None and s is not seen:
                seen = s
                ok = ok + 1 if pred(s) else 0
                if ok >= cycles:
                    return
            time.sleep(0.002)
        msg = f'timeout after {timeout:g} s waiting for {what} ({detail()})'
        raise StateTransitionError(msg)

    def _wait_states(self, *states: State, standstill: bool = False,
                     timeout: Optional[float] = None) -> None:
        def pred(s: RigSample) -> bool:
            if not all(x in states for x in s.states):
                return False
            return not standstill or all(abs(v) < 1e-4 for v in s.rho_dot)

        def detail() -> str:
            s = self._last
            if s is None:
                return 'no data'
            return ', '.join(f'drive {i + 1} in {x.value if x else "?"}'
                             for i, x in enumerate(s.states)) + (
                f'; trip: {s.trip.reason.value}: {s.trip.detail}' if s.trip else '')

        names = ' or '.join(s.value for s in states)
        self._wait(pred, names + (' at standstill' if standstill else ''), detail, timeout)

    def diagnostics(self) -> list[dict[str, Any]]:
        """Return one status dict per device plus the bus: name, level (0/1/2), message, values."""
        out = []
        now = time.monotonic()
        s = self._last
        trip = self.safety.trip
        for i, d in enumerate(self.drives):
            log = d.emcy_log()
            st = s.states[i] if s else None
            hb = d.heartbeat_time()
            fault = st in (State.FAULT, State.FAULT_REACTION_ACTIVE)
            level = 2 if fault or (trip and f'drive {i + 1}' in trip.detail) else 0
            out.append({'name': f'drive {i + 1} (node {d.cfg.node_id})', 'level': level,
                        'message': st.value if st else 'no data',
                        'values': {'nmt_state': d.nmt_state,
                                   'heartbeat_age_ms': f'{(now - hb) * 1e3:.0f}' if hb else 'inf',
                                   'cia402_state': st.value if st else '?',
                                   'mode': str(self.modes[i] if self.modes else '?'),
                                   'last_emcy_code': f'0x{log[-1].code:04X}' if log else '-',
                                   'last_emcy_text': log[-1].text if log else '-',
                                   'stale_cycles': str(self.stale_counts[f'drive {i + 1}'])}})
        st = self.sensors.stats_copy()
        out.append({'name': f'sensor board (node {self.cfg.sensor_node_id})',
                    'level': 2 if trip and 'sensor' in trip.detail else 0,
                    'message': 'ok' if not (trip and 'sensor' in trip.detail) else trip.detail,
                    'values': {'nmt_state': (self._sensor_node.nmt.state
                                             if self._sensor_node else '?'),
                               'heartbeat_age_ms': (f'{(now - self._sensor_hb) * 1e3:.0f}'
                                                    if self._sensor_hb else 'inf'),
                               'stale_cycles': str(self.stale_counts['sensor board']),
                               'wrong_length_frames': str(st.wrong_length),
                               'forces_frames': str(st.forces_frames),
                               'encoder_frames': str(st.encoder_frames)}})
        with self._bus.lock:
            bus = {'frames': str(self._bus.frames), 'error_frames': str(self._bus.error_frames),
                   'bus_off': str(self._bus.bus_off),
                   'error_passive': str(self._bus.error_passive)}
        bus.update({k: f'{v:.3f}' for k, v in self.stats.summary(self.cfg.sync_period).items()})
        out.append({'name': 'rig', 'level': 2 if trip else (1 if self.halted else 0),
                    'message': (f'TRIPPED: {trip.reason.value}: {trip.detail}' if trip
                                else ('halted' if self.halted else self.phase.value)),
                    'values': {**bus, 'phase': self.phase.value,
                               'watchdog_zeroed': str(self.safety.watchdog_zeroed),
                               'clamped': str(self.safety.clamped),
                               'swing_limited': str(self.safety.swing_limited)}})
        return out
