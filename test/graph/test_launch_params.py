# SPDX-License-Identifier: Apache-2.0
"""What the launch files give each node, through the real ``ros2 launch`` (issue 13).

The package is laid out as an install (share/ with config/ and launch/, the ament index,
lib/tensegrity_mpc/<executable>), but each executable is a stand-in that builds the real node
class from the command line launch gave it, prints the parameters in effect and exits.
Precedence: shipped files < the launch file's defaults < ``params_file`` (``/**:`` sections
included) < launch arguments given on the command line. Skipped without ``ros2`` (the
client of ../shared/ros2-client or a ROS install).
"""

import json
import os
from pathlib import Path
import shutil
import signal
import subprocess
import sys
import textwrap

from graph_probe import fresh_domain_id
import pytest

ROOT = Path(__file__).resolve().parents[2]
CLIENT = Path(os.environ.get('ROS2_CLIENT_HOME', Path.home() / '.cache' / 'ros2-client'))

pytestmark = [pytest.mark.graph, pytest.mark.skipif(
    shutil.which('ros2') is None and not (CLIENT / 'venv' / 'bin' / 'ros2').exists(),
    reason='no ros2 CLI on PATH and no ../shared/ros2-client build')]

EXECUTABLES = {
    'hw_interface': ('tensegrity_hw.hw_interface', 'HwInterface',
                     'autostart,channel,interface,emulate_devices,emulation.seed'),
    'mpc_controller': ('tensegrity_mpc.nodes.mpc_controller', 'MPCController', 'mode,formulation'),
    'tension_loop': ('tensegrity_mpc.nodes.tension_loop', 'TensionLoop', 'kp'),
    'plant_sim': ('tensegrity_sim.plant_sim', 'PlantSim', 'seed,profile'),
}

PRINTER = textwrap.dedent("""
    import importlib, json, sys
    from rclpy.task import Future
    from tensegrity_mpc.ros import process as proc

    exe, module, cls, names = sys.argv[1:5]
    base = getattr(importlib.import_module(module), cls)

    class Printing(base):
        def __init__(self):
            super().__init__()
            got = {n: self.get_parameter(n).value for n in names.split(',')}
            print('PARAMS ' + exe + ' ' + json.dumps(got), flush=True)
            self.done = Future()
            self.done.set_result(None)

    raise SystemExit(proc.run_node(Printing, [sys.argv[0]] + sys.argv[5:]))
""")


@pytest.fixture(scope='module')
def prefix(tmp_path_factory):
    pre = tmp_path_factory.mktemp('install')
    share = pre / 'share' / 'tensegrity_mpc'
    shutil.copytree(ROOT / 'config', share / 'config')
    shutil.copytree(ROOT / 'launch', share / 'launch')
    shutil.copy(ROOT / 'package.xml', share / 'package.xml')
    index = pre / 'share' / 'ament_index' / 'resource_index' / 'packages'
    index.mkdir(parents=True)
    (index / 'tensegrity_mpc').write_text('')
    lib = pre / 'lib' / 'tensegrity_mpc'
    lib.mkdir(parents=True)
    printer = pre / 'printer.py'
    printer.write_text(PRINTER)
    for exe, (module, cls, names) in EXECUTABLES.items():
        script = lib / exe
        script.write_text(f'#!/bin/sh\nexec {sys.executable} {printer} {exe} {module} {cls} '
                          f'{names} "$@"\n')
        script.chmod(0o755)
    return pre


def _threads_of_session(sid: int) -> str:
    """Each process of session ``sid``: command line, and per thread its state and wchan."""
    lines = []
    for pid in sorted(int(p) for p in os.listdir('/proc') if p.isdigit()):
        try:
            if os.getsid(pid) != sid:
                continue
            cmd = Path(f'/proc/{pid}/cmdline').read_bytes().replace(b'\0', b' ').decode()
            lines.append(f'{pid} {cmd[:160]}')
            for task in sorted(Path(f'/proc/{pid}/task').iterdir()):
                stat = (task / 'stat').read_text()
                state = stat[stat.rindex(')') + 2]
                lines.append(f'    {task.name} {(task / "comm").read_text().strip()} {state} '
                             f'{(task / "wchan").read_text().strip()}')
        except OSError:
            continue
    return '\n'.join(lines)


def _launch(prefix, tmp_path, launch_file, *args):
    env = dict(os.environ)
    env.update(ROS_DOMAIN_ID=str(fresh_domain_id()), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               AMENT_PREFIX_PATH=f'{prefix}:{env.get("AMENT_PREFIX_PATH", "")}'.rstrip(':'),
               # the launch files import tensegrity_mpc.config; keep the client's path (it
               # holds composition_interfaces, which launch_ros imports)
               PYTHONPATH=os.pathsep.join(p for p in (str(ROOT), env.get('PYTHONPATH')) if p))
    cmd = ['ros2', 'launch', 'tensegrity_mpc', launch_file, *args]
    if shutil.which('ros2') is None:       # the client's environment, as its README says
        cmd = ['bash', '-c', f'. {CLIENT / "env.sh"} && exec "$@"', 'ros2'] + cmd
    # its own session, so that a hang can be looked at and cleaned up whole
    proc = subprocess.Popen(cmd, cwd=tmp_path, env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        stdout, stderr = proc.communicate(timeout=90)
    except subprocess.TimeoutExpired:
        where = _threads_of_session(proc.pid)
        os.killpg(proc.pid, signal.SIGKILL)
        stdout, stderr = proc.communicate()
        raise AssertionError(f'ros2 launch still running after 90 s; its processes:\n{where}\n'
                             f'{stdout}{stderr}') from None
    out = subprocess.CompletedProcess(cmd, proc.returncode, stdout, stderr)
    got = {}
    for line in out.stdout.splitlines():
        if 'PARAMS ' in line:
            exe, _, text = line.split('PARAMS ', 1)[1].partition(' ')
            got[exe] = json.loads(text)
    assert out.returncode == 0 and got, out.stdout + out.stderr
    return got


def test_hw_launch_defaults_and_arguments(prefix, tmp_path):
    got = _launch(prefix, tmp_path, 'tensegrity_hw_launch.py', 'emulated:=true',
                  f'channel:=lp_{os.getpid()}', 'seed:=3')
    assert got['hw_interface'] == {'autostart': True, 'channel': f'lp_{os.getpid()}',
                                   'interface': 'virtual', 'emulate_devices': True,
                                   'emulation.seed': 3}
    assert got['mpc_controller'] == {'mode': 'tracking', 'formulation': 'torque'}
    assert 'tension_loop' in got


def test_a_params_file_with_a_wildcard_section_reaches_every_node(prefix, tmp_path):
    # Before: a /**: section of params_file lost to the shipped /**/<node> sections.
    user = tmp_path / 'mine.yaml'
    user.write_text('/**:\n  ros__parameters:\n    mode: stiffness\n    autostart: false\n'
                    '    channel: from_file\n    seed: 5\n    formulation: velocity\n')
    got = _launch(prefix, tmp_path, 'tensegrity_hw_launch.py', 'emulated:=true',
                  f'params_file:={user}')
    assert got['hw_interface']['autostart'] is False          # over the launch default
    assert got['hw_interface']['channel'] == 'from_file'
    assert got['mpc_controller'] == {'mode': 'stiffness', 'formulation': 'velocity'}
    assert 'tension_loop' not in got                          # the file's formulation
    # an argument given on the command line beats the file
    got = _launch(prefix, tmp_path, 'tensegrity_sim_launch.py', f'params_file:={user}',
                  'formulation:=torque', 'seed:=2')
    assert got['mpc_controller'] == {'mode': 'stiffness', 'formulation': 'torque'}
    assert got['plant_sim']['seed'] == 2 and 'tension_loop' in got
    got = _launch(prefix, tmp_path, 'tensegrity_sim_launch.py', f'params_file:={user}')
    assert got['plant_sim']['seed'] == 5 and 'tension_loop' not in got
