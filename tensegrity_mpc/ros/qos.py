# SPDX-License-Identifier: Apache-2.0
"""The rclpy QoS profiles of the package's topics, built from the one table in ``ros.names``."""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from tensegrity_mpc.ros.names import QOS


def profile(kind: str, depth: int | None = None) -> QoSProfile:
    """Return the QoS profile of a topic kind (:data:`.names.QOS`), optionally deeper."""
    spec = QOS[kind]
    return QoSProfile(history=HistoryPolicy.KEEP_LAST,
                      depth=spec.depth if depth is None else depth,
                      reliability=ReliabilityPolicy[spec.reliability.upper()],
                      durability=DurabilityPolicy[spec.durability.upper()])


SENSOR_QOS = profile('sensor')
COMMAND_QOS = profile('command')
LATCHED_QOS = profile('latched')
INFO_QOS = profile('info')
DIAGNOSTICS_QOS = profile('default')
# A logger that wants every sample it can get (experiment node): deeper queue, still best
# effort so that it is compatible with the best-effort sensor publishers.
SENSOR_LOG_QOS = profile('sensor', depth=50)
COMMAND_LOG_QOS = profile('command', depth=50)
