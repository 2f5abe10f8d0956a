# SPDX-License-Identifier: Apache-2.0
"""Sensor board (load cells + end-effector encoder): DBC decoding, calibration, freshness.

The board answers each SYNC with two frames described in ``config/tensegrity_sensors.dbc``:
``Forces`` (two load cells, counter, status) and ``Encoder`` (angle counts, counter, status).
:meth:`SensorBoard.on_frame` runs on the CAN notifier thread and only decodes into a buffer
under a lock; :meth:`SensorBoard.poll` runs once per cycle on the cycle thread and says
whether each frame is fresh (its counter advanced since the last poll).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
import os
import threading
from typing import NamedTuple, Optional

from canopen import objectdictionary as odict
import cantools

from tensegrity_hw.errors import HwConfigError
from tensegrity_hw.units import EncoderUnits, LoadCellCalibration

FORCES = 'Forces'
ENCODER = 'Encoder'
_REQUIRED = {FORCES: ('Force1', 'Force2', 'ForcesCounter', 'ForcesStatus'),
             ENCODER: ('AngleCounts', 'EncoderCounter', 'EncoderStatus')}


def load_dbc(path: str | os.PathLike[str]) -> cantools.database.can.Database:
    """Load the sensor DBC and check that it has the frames and signals used here."""
    try:
        db = cantools.database.load_file(str(path))
    except (OSError, cantools.database.UnsupportedDatabaseFormatError) as exc:
        msg = f'cannot load sensor DBC {path}: {exc}'
        raise HwConfigError(msg) from None
    for frame, signals in _REQUIRED.items():
        try:
            m = db.get_message_by_name(frame)
        except KeyError:
            msg = f'sensor DBC {path} has no frame {frame!r}'
            raise HwConfigError(msg) from None
        missing = sorted(set(signals) - {s.name for s in m.signals})
        if missing:
            msg = f'sensor DBC {path}: frame {frame} lacks signal(s) {missing}'
            raise HwConfigError(msg)
    return db


def sensor_board_od(node_id: int) -> odict.ObjectDictionary:
    """Return the board's minimal object dictionary (device type, heartbeat, identity)."""
    od = odict.ObjectDictionary()
    od.node_id = node_id
    for index, name, dtype, access, default in (
            (0x1000, 'Device type', odict.UNSIGNED32, 'ro', 0x00000194),
            (0x1001, 'Error register', odict.UNSIGNED8, 'ro', 0),
            (0x1017, 'Producer heartbeat time', odict.UNSIGNED16, 'rw', 0)):
        var = odict.ODVariable(name, index)
        var.data_type, var.access_type, var.default = dtype, access, default
        od.add_object(var)
    ident = odict.ODRecord('Identity object', 0x1018)
    for sub, name, default in ((0, 'Highest sub-index supported', 2), (1, 'Vendor-ID', 0),
                               (2, 'Product code', 0x7E53)):
        var = odict.ODVariable(name, 0x1018, sub)
        var.data_type = odict.UNSIGNED8 if sub == 0 else odict.UNSIGNED32
        var.access_type, var.default = 'ro', default
        ident.add_member(var)
    od.add_object(ident)
    return od


class SensorReading(NamedTuple):
    """One cycle's view of the sensor board (SI units)."""

    tau: tuple[float, float]   # calibrated tensions (N)
    theta: float               # end-effector angle (rad)
    forces_fresh: bool         # the Forces counter advanced since the last poll
    encoder_fresh: bool
    forces_status: int         # 0 = OK
    encoder_status: int
    forces_time: float         # monotonic arrival time (s), 0 before the first frame
    encoder_time: float
    valid: bool                # both frames received at least once


@dataclass
class SensorStats:
    """Counters for diagnostics."""

    forces_frames: int = 0
    encoder_frames: int = 0
    wrong_length: int = 0
    stale_forces: int = 0      # polls in which the Forces counter had not advanced
    stale_encoder: int = 0


class SensorBoard:
    """PC side of the sensor board: decode, calibrate, tare, check freshness."""

    def __init__(self, dbc_path: str | os.PathLike[str], encoder: EncoderUnits,
                 cells: tuple[LoadCellCalibration, LoadCellCalibration]) -> None:
        self.db = load_dbc(dbc_path)
        self._forces = self.db.get_message_by_name(FORCES)
        self._encoder = self.db.get_message_by_name(ENCODER)
        self.encoder_units = encoder
        self._cells = list(cells)
        self._lock = threading.Lock()
        self._raw_force = (0.0, 0.0)
        self._counts = 0
        self._fcnt: Optional[int] = None
        self._ecnt: Optional[int] = None
        self._fstat = 0
        self._estat = 0
        self._ftime = 0.0
        self._etime = 0.0
        self._last_fcnt: Optional[int] = None
        self._last_ecnt: Optional[int] = None
        self.stats = SensorStats()

    @property
    def frame_ids(self) -> tuple[int, int]:
        """CAN ids of the Forces and Encoder frames."""
        return self._forces.frame_id, self._encoder.frame_id

    @property
    def calibration(self) -> tuple[LoadCellCalibration, LoadCellCalibration]:
        """Current load-cell calibrations."""
        with self._lock:
            return self._cells[0], self._cells[1]

    def on_frame(self, can_id: int, data: bytes, arrival: float) -> None:
        """Decode one frame (notifier thread). Wrong-length frames are counted and dropped."""
        if can_id == self._forces.frame_id:
            msg = self._forces
        elif can_id == self._encoder.frame_id:
            msg = self._encoder
        else:
            return
        if len(data) != msg.length:
            with self._lock:
                self.stats.wrong_length += 1
            return
        values = msg.decode(bytes(data), decode_choices=False)
        with self._lock:
            if msg is self._forces:
                self._raw_force = (float(values['Force1']), float(values['Force2']))
                self._fcnt = int(values['ForcesCounter'])
                self._fstat = int(values['ForcesStatus'])
                self._ftime = arrival
                self.stats.forces_frames += 1
            else:
                self._counts = int(values['AngleCounts'])
                self._ecnt = int(values['EncoderCounter'])
                self._estat = int(values['EncoderStatus'])
                self._etime = arrival
                self.stats.encoder_frames += 1

    def arrival_times(self) -> tuple[float, float]:
        """Return when the last Forces and Encoder frames arrived (monotonic s, 0 if never)."""
        with self._lock:
            return self._ftime, self._etime

    def poll(self) -> SensorReading:
        """Return the latest reading and whether each frame is new since the last poll."""
        with self._lock:
            f_fresh = self._fcnt is not None and self._fcnt != self._last_fcnt
            e_fresh = self._ecnt is not None and self._ecnt != self._last_ecnt
            if not f_fresh:
                self.stats.stale_forces += 1
            if not e_fresh:
                self.stats.stale_encoder += 1
            self._last_fcnt, self._last_ecnt = self._fcnt, self._ecnt
            tau = (self._cells[0].tension(self._raw_force[0]),
                   self._cells[1].tension(self._raw_force[1]))
            return SensorReading(
                tau, self.encoder_units.angle_from_counts(self._counts), f_fresh, e_fresh,
                self._fstat, self._estat, self._ftime, self._etime,
                self._fcnt is not None and self._ecnt is not None)

    def tare(self) -> tuple[float, float]:
        """Make the current load-cell readings read 0 N (cables unloaded!); return offsets (N)."""
        with self._lock:
            if self._fcnt is None:
                raise RuntimeError('tare: no Forces frame received yet')
            self._cells = [replace(c, offset=r) for c, r in zip(self._cells, self._raw_force,
                                                                  strict=True)]
            return self._cells[0].offset, self._cells[1].offset

    def stats_copy(self) -> SensorStats:
        """Return a copy of the counters."""
        with self._lock:
            return replace(self.stats)
