# SPDX-License-Identifier: Apache-2.0
"""The emulated rig: two emulated drives + the sensor board on their own bus, one plant.

On each SYNC (handled in the thread that sent it: ``bus.py``): the drives send their TPDOs
with the values sampled now, the board sends Forces and Encoder, the drives apply the RPDOs
latched before the SYNC, and the plant advances one period with the drives' velocity
demands. A housekeeping thread watches the drives' heartbeat consumers and keeps physical
time running when no SYNC comes (a drive keeps its last demand until its own watchdog trips),
so the emulation shows what a silent PC does to a real rig.

Physical time is the wall clock, as on a rig: the plant's state stands for a time
(``physical_time``, monotonic s), and each SYNC samples it at the time the PC *sent* it
(the virtual bus stamps every frame), not when the emulator got round to it. A SYNC sent
late (the PC overran) finds the plant stepped on meanwhile with the demands in force.
Before, the plant stepped once per SYNC *handled*, and housekeeping stepped it (and applied
the next latched command, early) whenever a handling came more than two periods after the
previous one: a busy process gave its plant extra periods that no stamp showed.

``brake = True`` (default) models a holding brake / non-back-drivable gear: a drive that is
not energised holds its position. With ``False`` the plant's motors go free when no drive is
energised (the plant has one enable for both drives).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
import math
import threading
import time
from typing import Optional

import can
import numpy as np

from tensegrity_hw.units import DriveUnits, EncoderUnits
from tensegrity_mpc.config import config_file
from tensegrity_mpc.model import MechanismParams
from tensegrity_sim.emulated.bus import connect_devices
from tensegrity_sim.emulated.drive import EmulatedDrive, ENERGISED
from tensegrity_sim.emulated.sensors import EmulatedSensorBoard
from tensegrity_sim.plant import Plant, PlantConfig


@dataclass(frozen=True)
class EmulationConfig:
    """Devices to emulate and how."""

    channel: str
    interface: str = 'virtual'
    drive_ids: tuple[int, int] = (1, 2)
    sensor_id: int = 3
    eds_path: str = field(default_factory=lambda: str(config_file('tensegrity_drive.eds')))
    dbc_path: str = field(default_factory=lambda: str(config_file('tensegrity_sensors.dbc')))
    units: tuple[DriveUnits, DriveUnits] = (DriveUnits(2048, 19.0, 0.01, 1.0),
                                            DriveUnits(2048, 19.0, 0.01, 1.0))
    encoder: EncoderUnits = EncoderUnits(1600)
    period: float = 0.007
    missing: tuple[int, ...] = ()     # node ids that never boot
    supports_csv: bool = True
    brake: bool = True


class EmulatedRig:
    """Emulated devices + plant on a bus of their own (same channel as the PC)."""

    def __init__(self, cfg: EmulationConfig, plant: Optional[Plant] = None) -> None:
        self.cfg = cfg
        if plant is None:
            plant = Plant(MechanismParams(), PlantConfig(sample_time=cfg.period), seed=0)
        if abs(plant.cfg.sample_time - cfg.period) > 1e-9:
            raise ValueError(f'plant sample_time {plant.cfg.sample_time} != SYNC period '
                             f'{cfg.period}')
        self.plant = plant
        if cfg.interface != 'virtual':
            raise ValueError(f"the emulated devices need interface 'virtual', got "
                             f'{cfg.interface!r}')
        # the devices handle each frame in the thread that sent it (bus.py says why)
        self.network = connect_devices(cfg.channel)
        self.bus = self.network.bus
        self._lock = threading.Lock()
        self.drives = [EmulatedDrive(self.network, nid, cfg.eds_path, u, cfg.supports_csv)
                       for nid, u in zip(cfg.drive_ids, cfg.units, strict=True)]
        self.sensors = EmulatedSensorBoard(self.network, cfg.sensor_id, cfg.dbc_path,
                                           cfg.encoder)
        self._rho_boot = plant.true_state[:2].tolist()
        self.network.subscribe(0x80, self._on_sync)
        self.syncs = 0
        self.sync_times: list[float] = []       # when the PC sent each SYNC (monotonic s)
        # the wall time (monotonic s) the plant's state stands for
        self.physical_time = time.monotonic()
        self._stop = threading.Event()
        self._due: Optional[float] = None       # send time of that SYNC (monotonic s)
        self._thread: Optional[threading.Thread] = None
        self.free_steps = 0         # periods stepped without a SYNC (silent or late PC)
        # SYNCs this emulator handled more than a period after the PC sent them (it waited
        # for its lock that long), and the largest such delay (s)
        self.late_syncs = 0
        self.sync_delay_max = 0.0
        self.history: list[tuple[float, np.ndarray, tuple[float, float]]] = []
        # what the devices sampled at each SYNC: (monotonic time, true state, true tensions,
        # external torque), for the ground truth of the emulated rig
        self.truths: deque[tuple[float, np.ndarray, np.ndarray, float]] = deque(maxlen=64)

    def start(self) -> EmulatedRig:
        """Power on every device not listed as missing, start housekeeping."""
        for dev in (*self.drives, self.sensors):
            if dev.id in self.cfg.missing:
                dev.go_silent()
            else:
                dev.boot()
        self._thread = threading.Thread(target=self._housekeeping, name='emulator',
                                        daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        """Stop everything and release the bus."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(1.0)
        for d in self.drives:
            d.stop()
        self.sensors.stop()
        self.network.disconnect()

    def __enter__(self) -> EmulatedRig:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- physics --------------------------------------------------------------------------

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        # the virtual bus stamps a frame (time.time()) when it is sent
        delay = max(0.0, time.time() - timestamp)
        sent = time.monotonic() - delay
        period = self.cfg.period
        if delay > period:
            self.late_syncs += 1
        self.sync_delay_max = max(self.sync_delay_max, delay)
        with self._lock:
            self._finish_sync()
            # the physics between the last period stepped and this SYNC (a late SYNC): the
            # drives hold the demands in force, their latched RPDOs wait for this SYNC
            while self.physical_time < sent - 0.5 * period:
                self._free_step()
            self.syncs += 1
            self.sync_times.append(sent)
            x = self.plant.true_state
            m = self.plant.measure()
            # the answers first (Python floats: numpy scalars made the unit conversions
            # several times slower), the bookkeeping after
            xs, tau = x.tolist(), m.tau.tolist()
            r = self.plant.true_params.R
            for i, d in enumerate(self.drives):
                d.sync_sample((xs[i] - self._rho_boot[i]) / r, xs[3 + i] / r)
            self.sensors.sync(xs[2], (tau[0], tau[1]))
            self.truths.append((sent, x.copy(), self.plant.true_tensions.copy(),
                                self.plant.external_torque))
            # Applying the latched RPDOs and the plant's period are left to housekeeping,
            # half a period on: this runs in the PC's cycle thread (bus.py), and the PC's
            # notifier needs the GIL for the answers just sent. The next SYNC finishes it if
            # housekeeping has not.
            self._due = sent

    def _finish_sync(self) -> None:
        # under self._lock: what the last SYNC left to do
        sent, self._due = self._due, None
        if sent is None:
            return
        period = self.cfg.period
        demands = [d.sync_apply(period) for d in self.drives]
        # one period, unless the plant is already a period ahead of this SYNC (it was
        # stepped for a silent PC whose SYNC was on its way): then it waits for the next
        if self.physical_time < sent + 0.5 * period:
            self._step(demands)

    def _free_step(self) -> None:
        self._step([d.advance(self.cfg.period) for d in self.drives])
        self.free_steps += 1

    def _step(self, demands: list[float]) -> None:
        if not self.cfg.brake:
            self.plant.set_drive_enabled(any(d.state in ENERGISED for d in self.drives))
        self.plant.step(np.array(demands))
        self.physical_time += self.cfg.period
        self.history.append((self.plant.t, self.plant.true_state, (demands[0], demands[1])))
        del self.history[:-5000]

    def _housekeeping(self) -> None:
        period = self.cfg.period
        while True:
            due = self._due
            # a SYNC's deferred work at mid-period, when the PC has had the answers
            wait = period / 2 if due is None else due + period / 2 - time.monotonic()
            if self._stop.wait(max(0.0, min(period / 2, wait))):
                return
            now = time.monotonic()
            for d in self.drives:
                d.check_heartbeat_consumer(now)
            with self._lock:
                now = time.monotonic()        # the lock may have been held by a SYNC
                if self._due is not None and now >= self._due + period / 2 - 1e-4:
                    self._finish_sync()
                # no SYNC for two periods: physical time goes on with the demands in force
                # (after the period a SYNC left, never before it)
                while self._due is None and self.physical_time < now - 2.0 * period:
                    self._free_step()

    # --- injection helpers ----------------------------------------------------------------

    def inject_error_frame(self, bus_off: bool = True) -> None:
        """Put an error frame on the bus (bus off, else controller error passive)."""
        if bus_off:
            msg = can.Message(arbitration_id=0x040, is_error_frame=True, data=bytes(8),
                              is_extended_id=False)
        else:
            msg = can.Message(arbitration_id=0x004, is_error_frame=True,
                              data=bytes([0, 0x30, 0, 0, 0, 0, 0, 0]), is_extended_id=False)
        self.bus.send(msg)

    def truth_at(self, sync_time: float):
        """Return (true state, true tensions, external torque) sampled at a SYNC.

        ``sync_time`` is when the PC sent it (monotonic s); None if it was not seen (yet).
        """
        with self._lock:
            for t, x, tau, g in reversed(self.truths):
                if sync_time - 1e-4 <= t < sync_time + 0.5 * self.cfg.period:
                    return x, tau, g
        return None

    def set_external_torque(self, torque_nm: float) -> None:
        """Apply an external torque (N m) on the end effector from the next SYNC."""
        with self._lock:
            self.plant.set_external_torque(torque_nm)

    def demands(self) -> tuple[float, float]:
        """Velocity demands the drives apply now (rad/s)."""
        return self.drives[0].demand, self.drives[1].demand

    def true_velocity(self) -> np.ndarray:
        """Return the true pulley velocities (rad/s)."""
        x = self.plant.true_state
        return x[3:5] / self.plant.true_params.R

    def wait_syncs(self, n: int, timeout: float = 2.0) -> None:
        """Wait until n more SYNCs have arrived."""
        target = self.syncs + n
        deadline = time.monotonic() + timeout
        while self.syncs < target:
            if time.monotonic() > deadline:
                raise TimeoutError(f'only {self.syncs - target + n} of {n} SYNCs arrived')
            time.sleep(0.002)


def time_to_standstill(emu: EmulatedRig, t0: float, timeout: float = 2.0,
                       threshold: float = 0.05) -> float:
    """Wall time (s) from t0 until the drives' demands and true velocities are ~0."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if max(abs(v) for v in emu.demands()) < 1e-9 and \
                float(np.max(np.abs(emu.true_velocity()))) < threshold:
            return time.monotonic() - t0
        time.sleep(0.001)
    return math.inf
