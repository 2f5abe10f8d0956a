# SPDX-License-Identifier: Apache-2.0
"""The graph's names and the one QoS table: joint and topic names, each topic kind's QoS.

Plain Python (no rclpy), so that the bag tools and the analysis use the same table as the
nodes: :mod:`tensegrity_mpc.ros.qos` builds the rclpy profiles from :data:`QOS`,
:mod:`tensegrity_mpc.analysis.bag_io` a bag's ``offered_qos_profiles`` and the recorder its
subscriptions. Why each kind has its QoS: doc/ros.md, "QoS".
"""

from __future__ import annotations

from typing import NamedTuple

JOINT_NAMES = ('theta', 'cable_1', 'cable_2')
MOTOR_NAMES = ('motor_1', 'motor_2')
NAMESPACE = '/tensegrity'

# Topic names relative to the node's namespace (remappable).
TOPIC_JOINT_STATES = 'joint_states'
TOPIC_GROUND_TRUTH = 'plant_sim/ground_truth'
TOPIC_REFERENCE = 'reference'
TOPIC_TENSION_SETPOINT = 'tension_setpoint'
TOPIC_MOTOR_VELOCITY = 'motor_velocity_command'
# hw_interface: the pulley velocities sent with each SYNC (what the drives apply until the
# next one, in their velocity unit), stamped as that SYNC's joint_states
TOPIC_APPLIED_COMMAND = 'hw_interface/motor_velocity_applied'
# plant_sim: the same for each period it stepped (after its watchdog and tension guard),
# stamped as the sample the step started from, catch-up steps after a stall included
TOPIC_PLANT_APPLIED_COMMAND = 'plant_sim/motor_velocity_applied'
TOPIC_STIFFNESS = 'stiffness'
TOPIC_EXTERNAL_TORQUE = 'external_torque'
TOPIC_MODE = 'mpc_controller/mode'
TOPIC_STEP_INFO = 'mpc_controller/step_info'
TOPIC_DIAGNOSTICS = '/diagnostics'

# Column layout of mpc_controller/step_info.
STEP_INFO_FIELDS = ('stamp', 'step_ms', 'solve_ms', 'iterations', 'status')


class QosSpec(NamedTuple):
    """A topic kind's publisher QoS (history is always keep last)."""

    reliability: str    # 'reliable' or 'best_effort'
    durability: str     # 'volatile' or 'transient_local'
    depth: int


QOS: dict[str, QosSpec] = {
    # joint_states, plant_sim/ground_truth: a late measurement is worth less than none
    'sensor': QosSpec('best_effort', 'volatile', 1),
    # tension_setpoint, motor_velocity_command, stiffness, external_torque: never lost
    # silently on the wire, but only the newest matters (ZOH on the receiving side)
    'command': QosSpec('reliable', 'volatile', 1),
    # reference, mpc_controller/mode, run_info: a late joiner gets the current one at once
    'latched': QosSpec('reliable', 'transient_local', 1),
    # mpc_controller/step_info, for loggers
    'info': QosSpec('reliable', 'volatile', 10),
    # /diagnostics: the ROS default, like diagnostic_updater
    'default': QosSpec('reliable', 'volatile', 10),
    # /parameter_events: rclpy's qos_profile_parameter_events
    'parameter_events': QosSpec('reliable', 'volatile', 1000),
}
