# SPDX-License-Identifier: Apache-2.0
"""Run logs, metrics, reports and rosbag2 bags: what a run leaves behind (no ROS)."""
