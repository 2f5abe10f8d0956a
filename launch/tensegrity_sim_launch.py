# SPDX-License-Identifier: Apache-2.0
"""Simulated rig and controller, one process per node (``ros2 launch tensegrity_mpc ...``).

The ROS-install twin of ``tensegrity-bringup --sim``::

    ros2 launch tensegrity_mpc tensegrity_sim_launch.py
    ros2 launch tensegrity_mpc tensegrity_sim_launch.py seed:=3 plant_profile:=ideal
    ros2 launch tensegrity_mpc tensegrity_sim_launch.py params_file:=/path/to/my.yaml

Every node gets the shipped ``config/*.yaml``, then ``params_file`` if given, then the launch
arguments given on the command line (``seed``, ``plant_profile``, ``formulation``; left out,
they come from the files): later wins, and a file's ``/**:`` sections count as much as its
``/**/mpc_controller:`` ones (doc/ros.md, "Parameter precedence"). In the ``/tensegrity``
namespace a section applies only if its key matches the fully qualified node name: write
``/**/mpc_controller:`` (or ``/**:``) in your own files, not ``mpc_controller:``.
"""

from glob import glob
import os

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument, OpaqueFunction, SetEnvironmentVariable
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from launch import LaunchDescription
from tensegrity_mpc.ros.dds_profile import profile_env


def _nodes(context):
    from tensegrity_mpc.config import load_params
    share = get_package_share_directory('tensegrity_mpc')
    files = sorted(f for f in glob(os.path.join(share, 'config', '*.yaml'))
                   if os.path.basename(f) != 'hw.yaml')
    user = LaunchConfiguration('params_file').perform(context)
    if user:
        files.append(user)
    ns = LaunchConfiguration('namespace').perform(context).strip('/')
    given = {k: v for k in ('seed', 'plant_profile', 'formulation')
             if (v := LaunchConfiguration(k).perform(context)) != ''}
    plant = {}
    if 'seed' in given:
        plant['seed'] = int(given['seed'])
    if 'plant_profile' in given:
        plant['profile'] = given['plant_profile']
    controller = {'formulation': given['formulation']} if 'formulation' in given else {}
    formulation = controller.get('formulation') or load_params(
        f'/{ns}/mpc_controller' if ns else '/mpc_controller', files).get('formulation')

    def node(name, extra=None):
        return Node(package='tensegrity_mpc', executable=name, name=name, namespace='/' + ns,
                    output='screen', parameters=files + ([extra] if extra else []))

    nodes = [node('plant_sim', plant), node('mpc_controller', controller)]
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
        DeclareLaunchArgument('seed', default_value='',
                              description='plant seed (default: the files, 0)'),
        DeclareLaunchArgument('plant_profile', default_value='',
                              description='realistic | ideal (default: the files, realistic)'),
        DeclareLaunchArgument('formulation', default_value='',
                              description='torque (with tension_loop) | velocity (default: '
                                          'the files, torque)'),
        OpaqueFunction(function=_dds_profile),
        OpaqueFunction(function=_nodes),
    ])
