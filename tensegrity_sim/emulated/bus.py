# SPDX-License-Identifier: Apache-2.0
"""The emulated devices' end of a ``virtual`` channel: each frame handled as it is sent.

Real drives answer a SYNC in tens of microseconds, on processors of their own. Emulated in
the rig's process they share the GIL with the rig cycle, its notifier thread and the ROS
executor. With a notifier thread of their own, a SYNC took three GIL hand-offs before the
PC had the answers (cycle thread -> emulator notifier -> PC notifier), and on a slow VM the
answers came after the 2 ms receive window in 5-30 % of the cycles.

This bus takes the emulated devices' place in the channel: a frame sent to them is handed to
their ``canopen.Network`` (``notify``, canopen's entry point for custom back ends) at once,
in the sending thread, one frame at a time (a lock), so they see the frames in the order
they were sent, as on a wire. What the devices send goes to every other receiver's queue as
usual. The PC side is untouched: it still receives through its own notifier thread.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any, Optional

import can
from can.interfaces import virtual
import canopen

from tensegrity_hw.virtual_bus import VirtualBus

logger = logging.getLogger(__name__)


class _Deliver:
    """Stands in for a receiver's queue in the channel: hands each frame to the devices."""

    def __init__(self, network: canopen.Network) -> None:
        self._network = network
        self._lock = threading.Lock()

    def put(self, msg: can.Message, block: bool = True, timeout: Optional[float] = None) -> None:
        if msg.is_error_frame or msg.is_remote_frame:
            return          # canopen's MessageListener ignores them too
        with self._lock:
            try:
                self._network.notify(msg.arbitration_id, msg.data, msg.timestamp)
            except Exception:  # noqa: BLE001 - a device's fault must not reach the sender
                logger.exception('emulated device: frame 0x%03X', msg.arbitration_id)

    def empty(self) -> bool:
        return True         # nothing ever waits: each frame was handled when it was sent


class DeviceBus(VirtualBus):
    """A virtual bus whose received frames go straight to ``network.notify``."""

    def __init__(self, channel: Any, network: canopen.Network) -> None:
        super().__init__(channel=channel, receive_own_messages=False)
        with virtual.channels_lock:
            i = next(k for k, q in enumerate(self.channel) if q is self.queue)
            self.queue = _Deliver(network)          # type: ignore[assignment]
            self.channel[i] = self.queue            # type: ignore[call-overload]

    def _recv_internal(self, timeout: Optional[float]):
        # nothing is queued for this bus (no notifier reads it)
        if timeout:
            time.sleep(timeout)
        return None, False


def connect_devices(channel: Any) -> canopen.Network:
    """Return a ``canopen.Network`` for emulated devices on a virtual channel (no notifier)."""
    network = canopen.Network()
    network.bus = DeviceBus(channel, network)
    return network
