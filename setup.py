# SPDX-License-Identifier: Apache-2.0
"""ament_python package tensegrity_mpc (also pip-installable into a venv)."""

from glob import glob

from setuptools import find_packages, setup

package_name = 'tensegrity_mpc'

setup(
    name=package_name,
    version='0.1.0',
    packages=find_packages(include=['tensegrity_mpc*', 'tensegrity_hw*', 'tensegrity_sim*']),
    data_files=[
        ('share/ament_index/resource_index/packages', ['resource/' + package_name]),
        ('share/' + package_name, ['package.xml']),
        ('share/' + package_name + '/config', glob('config/*')),
        ('share/' + package_name + '/launch', glob('launch/*_launch.py')),
    ],
    # ROS packages (rclpy, messages) come from the system in a ROS install and from the
    # ros-jazzy-* wheels in the venv (requirements.txt); they are not forced on anyone here.
    install_requires=['setuptools'],
    # `tensegrity-experiment sweep --scheduler tcp://HOST:PORT` runs on a Dask cluster.
    extras_require={'cluster': ['dask[distributed]']},
    zip_safe=True,
    maintainer='tensegrity_mpc maintainers',
    maintainer_email='maintainers@tensegrity-mpc.invalid',
    description='MPC position and stiffness control of a planar tensegrity mechanism',
    license='Apache-2.0',
    entry_points={
        'console_scripts': [
            # ROS nodes (ros2 run tensegrity_mpc <name>)
            'plant_sim = tensegrity_sim.plant_sim:main',
            'mpc_controller = tensegrity_mpc.nodes.mpc_controller:main',
            'tension_loop = tensegrity_mpc.nodes.tension_loop:main',
            'experiment = tensegrity_mpc.nodes.experiment:main',
            'recorder = tensegrity_mpc.nodes.recorder:main',
            'hw_interface = tensegrity_hw.hw_interface:main',
            # plant_sim, mpc_controller, tension_loop in one process (composition)
            'composed = tensegrity_mpc.nodes.composed:main',
            # Tools
            'tensegrity-experiment = tensegrity_mpc.experiments.runner:main',
            'tensegrity-bringup = tensegrity_mpc.experiments.bringup:main',
            'tensegrity-analyse = tensegrity_mpc.analysis.analyse:main',
            'tensegrity-identify = tensegrity_mpc.identification.identify:main',
        ],
    },
)
