# SPDX-License-Identifier: Apache-2.0
"""Simulated tensegrity rig: true plant, sensors and emulated CAN devices."""
