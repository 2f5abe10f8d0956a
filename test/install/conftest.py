# SPDX-License-Identifier: Apache-2.0
"""Fixtures of the install-mode layer (marker ``install``): see ros_user.py."""

import os
import shutil
import subprocess

from graph_probe import fresh_domain_id
import pytest
from ros_user import (
    _interpreter,
    COPY_IGNORE,
    ensure_runtime_deps,
    PKG,
    Proc,
    ROOT,
    RosInstall,
)


@pytest.fixture(scope='session')
def ros_install(tmp_path_factory) -> RosInstall:
    """Build the package with colcon in a temporary workspace, as a ROS user does."""
    ros2 = shutil.which('ros2')
    if ros2 is None:
        pytest.skip('no `ros2` on PATH (no ROS 2 install; `. ~/.cache/ros2-client/env.sh` '
                    'or `. /opt/ros/jazzy/setup.bash` first)')
    if shutil.which('colcon') is None:
        pytest.skip('`ros2` is on PATH but `colcon` is not')
    python = _interpreter(ros2)
    if python:
        ensure_runtime_deps(python)
    tmp = tmp_path_factory.mktemp('ros_ws')
    ws = tmp / 'ws'
    shutil.copytree(ROOT, ws / 'src' / PKG, ignore=COPY_IGNORE)
    env = dict(os.environ)
    env.pop('PYTHONPATH', None)
    proc = subprocess.run(['bash', '-c', 'colcon build --packages-select tensegrity_mpc'],
                          cwd=ws, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                          text=True, timeout=600)
    assert proc.returncode == 0, f'colcon build failed:\n{proc.stdout[-4000:]}'
    inst = RosInstall(ws=ws, ros2=ros2, tmp=tmp)
    assert inst.setup.is_file(), proc.stdout
    return inst


@pytest.fixture
def domain(ros_install):
    """Yield a fresh ROS domain for one test; its ros2 daemon is stopped afterwards."""
    d = fresh_domain_id()
    yield d
    ros_install.stop_daemon(d)


@pytest.fixture
def procs():
    """Long-running commands a test started; killed (whole group) if still there at the end."""
    started: list[Proc] = []
    yield started
    for p in started:
        p.stop_or_kill()


