# SPDX-License-Identifier: Apache-2.0
"""CANopen hardware interface of the tensegrity rig (drives, sensor board)."""
