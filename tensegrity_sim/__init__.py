# SPDX-License-Identifier: Apache-2.0
"""Simulated tensegrity rig: true plant, sensors and emulated CAN devices."""

import tensegrity_mpc  # noqa: F401  (installs the hook that keeps the old module paths)
