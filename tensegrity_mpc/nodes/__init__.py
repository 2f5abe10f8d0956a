# SPDX-License-Identifier: Apache-2.0
"""The ROS 2 nodes of the controller side: thin wiring of the control core to topics."""
