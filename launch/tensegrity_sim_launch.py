# SPDX-License-Identifier: Apache-2.0
"""Simulated rig and controller, one process per node (``ros2 launch tensegrity_mpc ...``).

The ROS-install twin of ``tensegrity-bringup --sim``::

    ros2 launch tensegrity_mpc tensegrity_sim_launch.py
    ros2 launch tensegrity_mpc tensegrity_sim_launch.py seed:=3 plant_profile:=ideal
    ros2 launch tensegrity_mpc tensegrity_sim_launch.py params_file:=/path/to/my.yaml

Every node gets the shipped ``config/*.yaml`` and then ``params_file`` if given. In the
``/tensegrity`` namespace rcl applies a section only if its key matches the fully qualified
node name: write ``/**/mpc_controller:`` (or ``/**:``) in your own files, not
``mpc_controller:`` (the nodes' defaults already are the shipped values).
"""

from glob import glob
import os

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument, OpaqueFunction, SetEnvironmentVariable
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from launch import LaunchDescription
from tensegrity_mpc.dds_profile import profile_env


def _nodes(context):
    share = get_package_share_directory('tensegrity_mpc')
    files = sorted(f for f in glob(os.path.join(share, 'config', '*.yaml'))
                   if os.path.basename(f) != 'hw.yaml')
    user = LaunchConfiguration('params_file').perform(context)
    if user:
        files.append(user)
    ns = LaunchConfiguration('namespace').perform(context)
    formulation = LaunchConfiguration('formulation').perform(context)
    seed = int(LaunchConfiguration('seed').perform(context))
    profile = LaunchConfiguration('plant_profile').perform(context)

    def node(name, extra=None):
        return Node(package='tensegrity_mpc', executable=name, name=name, namespace=ns,
                    output='screen', parameters=files + ([extra] if extra else []))

    nodes = [node('plant_sim', {'seed': seed, 'profile': profile}),
             node('mpc_controller', {'formulation': formulation})]
    if formulation != 'velocity':
        nodes.append(node('tension_loop'))
    return nodes


def _dds_profile(_context):
    # The shipped Fast DDS profile (doc/ros.md "Transport") unless the user set one.
    return [SetEnvironmentVariable(k, v) for k, v in profile_env().items()]


def generate_launch_description():
    """Return the launch description of the simulated graph."""
    return LaunchDescription([
        DeclareLaunchArgument('namespace', default_value='/tensegrity'),
        DeclareLaunchArgument('params_file', default_value='',
                              description='extra ROS 2 parameter file (optional)'),
        DeclareLaunchArgument('seed', default_value='0', description='plant seed'),
        DeclareLaunchArgument('plant_profile', default_value='realistic',
                              description='realistic | ideal'),
        DeclareLaunchArgument('formulation', default_value='torque',
                              description='torque (with tension_loop) | velocity'),
        OpaqueFunction(function=_dds_profile),
        OpaqueFunction(function=_nodes),
    ])
