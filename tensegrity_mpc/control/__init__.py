# SPDX-License-Identifier: Apache-2.0
"""The control core: prediction, QP, MPC, estimator, tension loop, references (no ROS)."""
