# SPDX-License-Identifier: Apache-2.0
"""hw_interface (real rig or emulated devices) and the controller (``ros2 launch ...``).

The ROS-install twin of ``tensegrity-bringup --hw`` / ``--hw-emulated``::

    ros2 launch tensegrity_mpc tensegrity_hw_launch.py                      # rig on can0
    ros2 launch tensegrity_mpc tensegrity_hw_launch.py emulated:=true channel:=hw_mine
    ros2 launch tensegrity_mpc tensegrity_hw_launch.py emulated:=true seed:=3 record:=true

``hw_interface`` gets the shipped ``mechanism.yaml`` and ``hw.yaml`` (then ``params_file``),
``autostart`` (configure + activate at start, no lifecycle manager needed). With
``emulated:=true`` it runs emulated CANopen drives and the sensor board on the python-can
``virtual`` channel ``channel`` (one per graph on a machine), driven by the plant model with
``seed`` and ``plant_profile``. ``record:=true`` adds the recorder (bag in ``bag``).
"""

import json
import os
import time

from ament_index_python.packages import get_package_share_directory
from launch.actions import DeclareLaunchArgument, OpaqueFunction, SetEnvironmentVariable
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from launch import LaunchDescription
from tensegrity_mpc.dds_profile import profile_env


def _nodes(context):
    share = get_package_share_directory('tensegrity_mpc')
    cfg = os.path.join(share, 'config')

    def arg(name):
        return LaunchConfiguration(name).perform(context)

    user = arg('params_file')
    shared = [os.path.join(cfg, f) for f in ('mechanism.yaml', 'plant.yaml', 'mpc.yaml')]
    extra = [user] if user else []
    ns = arg('namespace')
    emulated = arg('emulated').lower() in ('1', 'true', 'yes')
    formulation = arg('formulation')
    seed = int(arg('seed'))
    profile = arg('plant_profile')
    hw = {'autostart': arg('autostart').lower() in ('1', 'true', 'yes'),
          'emulate_devices': emulated,
          'interface': 'virtual' if emulated else arg('interface'),
          'channel': arg('channel') or ('tensegrity_hw' if emulated else 'can0')}
    if emulated:
        hw.update({'emulation.seed': seed, 'emulation.profile': profile})

    def node(name, files, params=None):
        return Node(package='tensegrity_mpc', executable=name, name=name, namespace=ns,
                    output='screen', parameters=files + extra + ([params] if params else []))

    nodes = [node('hw_interface', [os.path.join(cfg, 'mechanism.yaml'),
                                   os.path.join(cfg, 'hw.yaml')], hw),
             node('mpc_controller', shared, {'formulation': formulation})]
    if formulation != 'velocity':
        nodes.append(node('tension_loop', shared))
    if arg('record').lower() in ('1', 'true', 'yes'):
        info = {'source': 'simulation' if emulated else 'hardware',
                'plant': 'hw-emulated' if emulated else 'hw', 'formulation': formulation,
                'plant_profile': profile if emulated else None,
                'seed': seed if emulated else None}
        bag = arg('bag') or os.path.join('bags', time.strftime('%Y%m%d-%H%M%S'))
        nodes.append(node('recorder', [], {
            'output': bag, 'run_info': json.dumps(info),
            'snapshot_nodes': ['mpc_controller', 'tension_loop', 'hw_interface']}))
    return nodes


def _dds_profile(_context):
    # The shipped Fast DDS profile (doc/ros.md "Transport") unless the user set one.
    return [SetEnvironmentVariable(k, v) for k, v in profile_env().items()]


def generate_launch_description():
    """Return the launch description of the hardware (or emulated hardware) graph."""
    return LaunchDescription([
        DeclareLaunchArgument('namespace', default_value='/tensegrity'),
        DeclareLaunchArgument('params_file', default_value='',
                              description='extra ROS 2 parameter file (optional)'),
        DeclareLaunchArgument('emulated', default_value='false',
                              description='true: emulated drives + sensor board (virtual)'),
        DeclareLaunchArgument('interface', default_value='socketcan',
                              description='python-can interface of the rig'),
        DeclareLaunchArgument('channel', default_value='',
                              description='CAN channel (default can0; emulated: tensegrity_hw)'),
        DeclareLaunchArgument('autostart', default_value='true',
                              description='configure + activate hw_interface at start'),
        DeclareLaunchArgument('seed', default_value='0', description='emulated plant seed'),
        DeclareLaunchArgument('plant_profile', default_value='realistic',
                              description='emulated plant: realistic | ideal'),
        DeclareLaunchArgument('formulation', default_value='torque',
                              description='torque (with tension_loop) | velocity'),
        DeclareLaunchArgument('record', default_value='false',
                              description='also run the recorder'),
        DeclareLaunchArgument('bag', default_value='', description='bag directory (record)'),
        OpaqueFunction(function=_dds_profile),
        OpaqueFunction(function=_nodes),
    ])
