# SPDX-License-Identifier: Apache-2.0
"""CANopen devices emulated on python-can's `virtual` bus, driven by the simulated plant."""
