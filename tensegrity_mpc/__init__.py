# SPDX-License-Identifier: Apache-2.0
"""Model predictive position and stiffness control of a planar tensegrity mechanism."""
