# SPDX-License-Identifier: Apache-2.0
"""Errors of the hardware interface.

``HwError`` is the root; the low-level errors of python-can and canopen (``CanError``,
``SdoAbortedError``, ``SdoCommunicationError``, ``NmtError``) are turned into these at the
driver boundary, with the node id and the object named in the message.
"""

from __future__ import annotations


class HwError(Exception):
    """Something on the CAN side of the rig went wrong."""


class HwConfigError(HwError, ValueError):
    """A hardware parameter is missing, of the wrong type or out of range."""


class DeviceMissingError(HwError):
    """A node did not boot up (or answer) in time.

    ``node_ids`` names the nodes that stayed silent.
    """

    def __init__(self, msg: str, node_ids: tuple[int, ...] = ()) -> None:
        super().__init__(msg)
        self.node_ids = node_ids


class DriveConfigError(HwError):
    """An SDO write or read-back during drive configuration failed."""


class StateTransitionError(HwError, TimeoutError):
    """A CiA 402 drive did not reach the requested state in time."""
