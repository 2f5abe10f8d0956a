# SPDX-License-Identifier: Apache-2.0
"""ROS plumbing every node shares: names and QoS, messages, parameters, diagnostics, processes.

Importing this package imports no rclpy: `names`, `dds_profile` and `_threads` are plain
Python (tools and analysis use them); the other modules are for nodes.
"""
