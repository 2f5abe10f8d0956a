# SPDX-License-Identifier: Apache-2.0
"""Parameter precedence on a node's command line, as ``ros2 run`` / ``ros2 launch`` pass it.

shipped defaults < earlier ``--params-file`` < later ``--params-file`` < ``-p``; a file's
sections (``/**``, ``/**/name``, ``/ns/name``) apply in the order they are written (doc/ros.md,
"Parameter precedence"). rcl keys its merged table by section name in first-seen order, so
before issue 13 a ``/**`` value (a later file's, or any ``-p``) lost to a ``/**/name`` section
of an earlier file: ``-p autostart:=true`` after hw.yaml left autostart false.

Each case runs the node's real entry path (``ros.process.run_nodes`` with the process's argv) in a
subprocess that prints the parameters in effect and stops.
"""

import json
import os
from pathlib import Path
import subprocess
import sys
import textwrap

from graph_probe import fresh_domain_id
import pytest

from tensegrity_mpc.ros import params as ros_params

ROOT = Path(__file__).resolve().parents[2]
CFG = ROOT / 'config'

# Build the node as its main() does, print the parameters asked for, end the spin.
PRINT = textwrap.dedent("""
    import importlib, json, sys
    from rclpy.task import Future
    from tensegrity_mpc.ros import params as ros_params, process as proc

    module, cls, names = sys.argv[1], sys.argv[2], sys.argv[3].split(',')
    base = getattr(importlib.import_module(module), cls)

    class Printing(base):
        def __init__(self):
            super().__init__()
            print('PARAMS ' + json.dumps({n: self.get_parameter(n).value for n in names}),
                  flush=True)
            self.done = Future()
            self.done.set_result(None)

    raise SystemExit(proc.run_node(Printing, sys.argv))
""")


def _params(tmp_path, module, cls, names, ros_args):
    env = dict(os.environ, ROS_DOMAIN_ID=str(fresh_domain_id()),
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    out = subprocess.run([sys.executable, '-c', PRINT, module, cls, ','.join(names),
                          '--ros-args', *ros_args], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=120)
    line = next((x for x in out.stdout.splitlines() if x.startswith('PARAMS ')), None)
    assert out.returncode == 0 and line, out.stdout + out.stderr
    return json.loads(line[len('PARAMS '):])


def _shipped(*names):
    return [a for n in names for a in ('--params-file', str(CFG / n))]


def test_p_after_the_hw_files_wins(tmp_path):
    # doc/hardware.md's command line
    got = _params(tmp_path, 'tensegrity_hw.hw_interface', 'HwInterface',
                  ['autostart', 'channel'],
                  _shipped('mechanism.yaml', 'hw.yaml')
                  + ['-p', 'autostart:=true', '-p', f'channel:=order_{os.getpid()}'])
    assert got == {'autostart': True, 'channel': f'order_{os.getpid()}'}


def test_p_mode_after_the_shipped_files_starts_mpc_controller_in_that_mode(tmp_path):
    got = _params(tmp_path, 'tensegrity_mpc.nodes.mpc_controller', 'MPCController', ['mode'],
                  ['-r', '__ns:=/tensegrity']
                  + _shipped('mechanism.yaml', 'mpc.yaml', 'plant.yaml')
                  + ['-p', 'mode:=stiffness'])
    assert got == {'mode': 'stiffness'}


def test_a_later_wildcard_file_beats_an_earlier_node_section_and_p_beats_both(tmp_path):
    user = tmp_path / 'mine.yaml'
    user.write_text('/**:\n  ros__parameters:\n    mode: stiffness\n'
                    '    stale_cycles: 7\n')
    later = tmp_path / 'later.yaml'
    later.write_text('/tensegrity/mpc_controller:\n  ros__parameters:\n    stale_cycles: 9\n')
    args = ['-r', '__ns:=/tensegrity'] + _shipped('mechanism.yaml', 'mpc.yaml', 'plant.yaml')
    got = _params(tmp_path, 'tensegrity_mpc.nodes.mpc_controller', 'MPCController',
                  ['mode', 'stale_cycles'],
                  args + ['--params-file', str(user), '--params-file', str(later)])
    assert got == {'mode': 'stiffness', 'stale_cycles': 9}
    # -p wins wherever it stands, here before the files
    got = _params(tmp_path, 'tensegrity_mpc.nodes.mpc_controller', 'MPCController',
                  ['mode', 'stale_cycles'],
                  ['-p', 'stale_cycles:=4'] + args
                  + ['--params-file', str(user), '--params-file', str(later)])
    assert got == {'mode': 'stiffness', 'stale_cycles': 4}


def test_ordered_overrides_follows_the_documented_rules(tmp_path):
    a = tmp_path / 'a.yaml'
    a.write_text('/**/n:\n  ros__parameters:\n    x: 1\n    y: {z: 1.5}\n'
                 '/**:\n  ros__parameters:\n    x: 2\n')        # same file: written order
    b = tmp_path / 'b.yaml'
    b.write_text('/other/n:\n  ros__parameters:\n    x: 99\n'
                 '/ns/*:\n  ros__parameters:\n    w: 7.2e5\n')
    args = ['prog', '--ros-args', '-p', 'n:q:=3', '-p', '/ns/n:r:=[1, 2]', '--params-file',
            str(a), '--params-file', str(b), '-p', 'v:=true', '--', '-p', 'ignored:=1']
    assert ros_params.ordered_overrides('/ns/n', args) == {
        'x': 2, 'y.z': 1.5, 'w': 7.2e5, 'r': [1, 2], 'v': True}
    assert ros_params.ordered_overrides('/n', args)['q'] == 3


@pytest.mark.parametrize('bad', ['-p', '--params-file'])
def test_a_trailing_option_without_value_is_ignored(bad):
    assert ros_params.ordered_overrides('/n', ['prog', '--ros-args', bad]) == {}
