# SPDX-License-Identifier: Apache-2.0
"""Emulated sensor board (CANopen node 3): answers each SYNC with DBC-encoded frames.

An NMT slave (boot-up, heartbeat at 0x1017, SDO server on a minimal object dictionary) that,
in OPERATIONAL, sends ``Forces`` then ``Encoder`` (``config/tensegrity_sensors.dbc``) on
every SYNC, from the plant's load cells (noise, offset, gain error) and the true angle
quantised to the encoder's counts. Fault injection: frozen counters, wrong-length frames,
silence, status bits, and value overrides (e.g. an angle outside the mechanism's range).
"""

from __future__ import annotations

import os
import struct
import threading
from typing import Optional

import canopen

from tensegrity_hw.sensor_board import load_dbc, sensor_board_od
from tensegrity_hw.units import EncoderUnits


class EmulatedSensorBoard:
    """The sensor board's device side."""

    def __init__(self, network: canopen.Network, node_id: int,
                 dbc_path: str | os.PathLike[str], encoder: EncoderUnits) -> None:
        self.db = load_dbc(dbc_path)
        self._forces = self.db.get_message_by_name('Forces')
        self._encoder = self.db.get_message_by_name('Encoder')
        self.encoder_units = encoder
        self.node = canopen.LocalNode(node_id, sensor_board_od(node_id))
        self.id = node_id
        self.network = network
        network.add_node(self.node)
        network.subscribe(0, self._on_nmt_command)
        self._lock = threading.Lock()
        self.counter = 0
        self.freeze_counter = False
        self.wrong_length = False
        self.silent = False
        self.forces_status = 0
        self.encoder_status = 0
        self.theta_override: Optional[float] = None
        self.force_override: Optional[tuple[float, float]] = None

    def boot(self) -> None:
        """Power on: boot-up, PRE-OPERATIONAL, heartbeat per 0x1017."""
        self.node.nmt.send_command(0x82)
        self.node.nmt.send_command(0x80)

    def _on_nmt_command(self, can_id: int, data: bytearray, timestamp: float) -> None:
        cmd, node_id = struct.unpack_from('BB', data)
        if node_id in (0, self.id) and cmd in (0x81, 0x82) and not self.silent:
            self.node.nmt.stop_heartbeat()
            self.node.data_store.clear()
            self.boot()

    def sync(self, theta: float, tau: tuple[float, float]) -> None:
        """Answer one SYNC with Forces and Encoder frames (in OPERATIONAL only)."""
        with self._lock:
            if self.silent or self.node.nmt.state != 'OPERATIONAL':
                return
            if not self.freeze_counter:
                self.counter = (self.counter + 1) & 0xFF
            f = self.force_override if self.force_override is not None else tau
            lo, hi = self._forces.get_signal_by_name('Force1').minimum, \
                self._forces.get_signal_by_name('Force1').maximum
            forces = self._forces.encode({
                'Force1': min(hi, max(lo, f[0])), 'Force2': min(hi, max(lo, f[1])),
                'ForcesCounter': self.counter, 'ForcesStatus': self.forces_status})
            th = self.theta_override if self.theta_override is not None else theta
            encoder = self._encoder.encode({
                'AngleCounts': self.encoder_units.counts_from_angle(th),
                'EncoderCounter': self.counter, 'EncoderStatus': self.encoder_status})
            if self.wrong_length:
                forces = forces[:-1]
        self.network.send_message(self._forces.frame_id, forces)
        self.network.send_message(self._encoder.frame_id, encoder)

    def go_silent(self) -> None:
        """Stop every transmission (a dead board)."""
        with self._lock:
            if not self.silent:
                self.network.unsubscribe(self.node.sdo.rx_cobid, self.node.sdo.on_request)
            self.silent = True
            self.node.nmt.stop_heartbeat()

    def stop(self) -> None:
        """Stop the heartbeat task."""
        self.node.nmt.stop_heartbeat()
