# SPDX-License-Identifier: Apache-2.0
"""hw_interface (real rig or emulated devices) and the controller (``ros2 launch ...``).

The ROS-install twin of ``tensegrity-bringup --hw`` / ``--hw-emulated``::

    ros2 launch tensegrity_mpc tensegrity_hw_launch.py                      # rig on can0
    ros2 launch tensegrity_mpc tensegrity_hw_launch.py emulated:=true channel:=hw_mine
    ros2 launch tensegrity_mpc tensegrity_hw_launch.py emulated:=true seed:=3 record:=true

Parameters, later winning (doc/ros.md, "Parameter precedence"): the shipped files
(``hw_interface``: ``mechanism.yaml``, ``hw.yaml``; the controller: ``mechanism.yaml``,
``mpc.yaml``, ``plant.yaml``), then this launch file's defaults (``autostart`` true, the
interface and channel that ``emulated`` implies), then ``params_file``, then the launch
arguments given on the command line. So a ``params_file`` can set what a launch argument
left out would have set, and an argument given wins. ``autostart``: configure + activate at
start, no lifecycle manager needed. With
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
from tensegrity_mpc.ros.dds_profile import profile_env


def _truthy(text):
    return text.lower() in ('1', 'true', 'yes')


def _nodes(context):
    from tensegrity_mpc.config import load_params
    share = get_package_share_directory('tensegrity_mpc')
    cfg = os.path.join(share, 'config')

    def arg(name):
        return LaunchConfiguration(name).perform(context)

    user = arg('params_file')
    shared = [os.path.join(cfg, f) for f in ('mechanism.yaml', 'plant.yaml', 'mpc.yaml')]
    hw_files = [os.path.join(cfg, 'mechanism.yaml'), os.path.join(cfg, 'hw.yaml')]
    extra = [user] if user else []
    ns = arg('namespace').strip('/')
    fqn = ('/' + ns if ns else '') + '/{}'
    # hw_interface: the launch file's defaults (below params_file), the arguments given
    # (above it); what the graph then runs, for the recorder's run_info
    emulated = _truthy(arg('emulated') or 'false')
    defaults = {'autostart': True, 'emulate_devices': emulated,
                'interface': 'virtual' if emulated else 'socketcan',
                'channel': 'tensegrity_hw' if emulated else 'can0'}
    given = {}
    if arg('emulated'):
        given.update(emulate_devices=emulated, **({'interface': 'virtual'} if emulated else {}))
    for name in ('autostart', 'interface', 'channel'):
        if arg(name):
            given[name] = _truthy(arg(name)) if name == 'autostart' else arg(name)
    if arg('seed'):
        given['emulation.seed'] = int(arg('seed'))
    if arg('plant_profile'):
        given['emulation.profile'] = arg('plant_profile')
    hw = load_params(fqn.format('hw_interface'), hw_files)
    hw.update(defaults)
    hw.update(load_params(fqn.format('hw_interface'), extra) if extra else {})
    hw.update({k: v for k, v in given.items() if '.' not in k})
    controller = {'formulation': arg('formulation')} if arg('formulation') else {}
    formulation = controller.get('formulation') or load_params(
        fqn.format('mpc_controller'), shared + extra).get('formulation')

    def node(name, files, before_user=None, after_user=None):
        params = files + ([before_user] if before_user else []) + extra
        params += [after_user] if after_user else []
        return Node(package='tensegrity_mpc', executable=name, name=name, namespace='/' + ns,
                    output='screen', parameters=params)

    nodes = [node('hw_interface', hw_files, defaults, given),
             node('mpc_controller', shared, None, controller)]
    if formulation != 'velocity':
        nodes.append(node('tension_loop', shared))
    if _truthy(arg('record')):
        emulated = bool(hw.get('emulate_devices'))
        em = hw.get('emulation') or {}
        seed = int(given.get('emulation.seed', em.get('seed', 0)))
        profile = given.get('emulation.profile', em.get('profile', 'realistic'))
        info = {'source': 'simulation' if emulated else 'hardware',
                'plant': 'hw-emulated' if emulated else 'hw', 'formulation': formulation,
                'plant_profile': profile if emulated else None,
                'seed': seed if emulated else None}
        bag = arg('bag') or os.path.join('bags', time.strftime('%Y%m%d-%H%M%S'))
        nodes.append(node('recorder', [], None, {
            'output': bag, 'run_info': json.dumps(info),
            'snapshot_nodes': ['mpc_controller', 'tension_loop', 'hw_interface']}))
    return nodes


# Launch arguments whose '' means "not given": then the launch file's default (below
# params_file) or the files' value applies, not an override (doc/ros.md, parameter precedence).
_GIVEN_OR_DEFAULT = (
    ('emulated', 'true: emulated drives + sensor board (virtual); default false'),
    ('interface', 'python-can interface of the rig (default socketcan; emulated: virtual)'),
    ('channel', 'CAN channel (default can0; emulated: tensegrity_hw)'),
    ('autostart', 'configure + activate hw_interface at start (default true)'),
    ('seed', 'emulated plant seed (default: hw.yaml, 0)'),
    ('plant_profile', 'emulated plant: realistic | ideal (default: hw.yaml, realistic)'),
    ('formulation', 'torque (with tension_loop) | velocity (default: the files, torque)'),
)


def _dds_profile(_context):
    # The shipped Fast DDS profile (doc/ros.md "Transport") unless the user set one.
    return [SetEnvironmentVariable(k, v) for k, v in profile_env().items()]


def generate_launch_description():
    """Return the launch description of the hardware (or emulated hardware) graph."""
    return LaunchDescription([
        DeclareLaunchArgument('namespace', default_value='/tensegrity'),
        DeclareLaunchArgument('params_file', default_value='',
                              description='extra ROS 2 parameter file (optional)'),
        *[DeclareLaunchArgument(name, default_value='', description=text)
          for name, text in _GIVEN_OR_DEFAULT],
        DeclareLaunchArgument('record', default_value='false',
                              description='also run the recorder'),
        DeclareLaunchArgument('bag', default_value='', description='bag directory (record)'),
        OpaqueFunction(function=_dds_profile),
        OpaqueFunction(function=_nodes),
    ])
