# SPDX-License-Identifier: Apache-2.0
"""python-can's in-process ``virtual`` interface, with a cheap copy per receiver.

The emulated drives and sensor board answer each SYNC from the same process as the rig
cycle (six frames back for three sent), and upstream's ``VirtualBus.send`` gives each
receiver a ``copy.deepcopy`` of the frame: 25-30 us per frame on a slow VM, about a tenth
of the time the emulation has to answer a SYNC within the 2 ms receive window. This bus
shares upstream's channels (a plain ``can.Bus(interface='virtual')`` on the same channel
sees its frames and the other way round) and gives each receiver the same independent copy,
built directly.
"""

from __future__ import annotations

import queue
import time
from typing import Any, Optional

import can
from can.interfaces import virtual


class VirtualBus(virtual.VirtualBus):
    """``can.interfaces.virtual.VirtualBus`` whose ``send`` copies a frame without deepcopy."""

    def send(self, msg: can.Message, timeout: Optional[float] = None) -> None:
        """Put an independent copy of ``msg`` in every other receiver's queue on the channel."""
        self._check_if_open()
        timestamp = msg.timestamp if self.preserve_timestamps else time.time()
        all_sent = True
        for bus_queue in self.channel:
            if bus_queue is self.queue and not self.receive_own_messages:
                continue
            copy = can.Message(
                timestamp=timestamp, arbitration_id=msg.arbitration_id,
                is_extended_id=msg.is_extended_id, is_remote_frame=msg.is_remote_frame,
                is_error_frame=msg.is_error_frame, channel=self.channel_id, dlc=msg.dlc,
                data=bytearray(msg.data), is_fd=msg.is_fd, is_rx=bus_queue is not self.queue,
                bitrate_switch=msg.bitrate_switch,
                error_state_indicator=msg.error_state_indicator,
                check=False)      # the sender's frame was checked when it was made
            try:
                bus_queue.put(copy, block=True, timeout=timeout)
            except queue.Full:
                all_sent = False
        if not all_sent:
            raise can.CanOperationError('Could not send message to one or more recipients')


def open_bus(**kwargs: Any) -> can.BusABC:
    """``can.Bus(**kwargs)``, except that ``interface='virtual'`` opens :class:`VirtualBus`."""
    if kwargs.get('interface') == 'virtual':
        rest = {k: v for k, v in kwargs.items() if k not in ('interface', 'bitrate')}
        return VirtualBus(**rest)
    return can.Bus(**kwargs)
