# SPDX-License-Identifier: Apache-2.0
"""``ros2 launch`` of the simulated graph from a colcon install, stopped as a terminal stops it.

A terminal's Ctrl-C is SIGINT to every process of the foreground job's process group; launch
then forwards its own SIGINT to each node, so every node gets two. 20 times in a row: exit 0,
no node dies, nothing is left running, the daemon lists no node afterwards (it did, for
good, before the graph anchor of tensegrity_mpc.ros.process).
"""

import random
import time

from ros_user import died

SIM = 'ros2 launch tensegrity_mpc tensegrity_sim_launch.py'
NODES = {'/tensegrity/plant_sim', '/tensegrity/mpc_controller', '/tensegrity/tension_loop'}
PLANT_UP = r'\[tensegrity\.plant_sim\]: plant_sim: Ts'
MPC_UP = r'\[tensegrity\.mpc_controller\]: mpc_controller: \w+ formulation.*mode (\w+)'
LOOP_UP = r'\[tension_loop-\d+\]: process started'
TRIES = 20


def wait_up(proc, timeout=90.0) -> str:
    """Wait for the three nodes' start lines; return the controller's start mode."""
    proc.wait_for(PLANT_UP, timeout)
    proc.wait_for(LOOP_UP, timeout)
    return proc.wait_for(MPC_UP, timeout).group(1)


def test_ctrl_c_to_the_process_group_of_ros2_launch_20_times(ros_install, domain, procs,
                                                            tmp_path):
    ros_install.run('ros2 daemon start', domain, timeout=60)
    rng = random.Random(13)
    for k in range(TRIES):
        p = ros_install.start(SIM, domain, tmp_path / f'launch{k}.log', cwd=tmp_path)
        procs.append(p)
        wait_up(p)
        time.sleep(rng.uniform(0.2, 1.5))      # running: Ctrl-C at some point of a cycle
        rc = p.stop(timeout=30)
        bad = died(p.output())
        assert rc == 0 and not bad, f'try {k + 1}/{TRIES}: exit {rc}, ' + '\n'.join(bad[:12])
        assert not p.left_running(), f'try {k + 1}: {p.left_running()}'
    deadline = time.monotonic() + 10.0
    while (left := set(ros_install.nodes(domain)) & NODES) and time.monotonic() < deadline:
        time.sleep(1.0)
    # Before the graph anchor (tensegrity_mpc.ros.process.graph_anchor): the daemon went on
    # listing tension_loop or mpc_controller for good after 6-14 of these stops (upstream
    # ros2/ros2#1413); with it, 30 of 30 stops left nothing listed.
    assert not left, f'ros2 daemon still lists {sorted(left)} after {TRIES} clean stops'



def test_a_user_params_file_with_a_wildcard_section_reaches_the_nodes(ros_install, domain,
                                                                      procs, tmp_path):
    """doc/ros.md and the launch docstring offer ``/**:`` sections in ``params_file``."""
    user = tmp_path / 'mine.yaml'
    user.write_text('/**:\n  ros__parameters:\n    mode: stiffness\n')
    p = ros_install.start(f'{SIM} params_file:={user}', domain, tmp_path / 'launch.log',
                          cwd=tmp_path)
    procs.append(p)
    assert wait_up(p) == 'stiffness', p.output()[-3000:]


def test_ros2_run_p_overrides_the_parameter_files_before_it(ros_install, domain, procs,
                                                            tmp_path):
    cfg = ros_install.share / 'config'
    cmd = ('ros2 run tensegrity_mpc mpc_controller --ros-args -r __ns:=/tensegrity '
           f'--params-file {cfg}/mechanism.yaml --params-file {cfg}/mpc.yaml '
           '-p mode:=stiffness')
    p = ros_install.start(cmd, domain, tmp_path / 'mpc.log', cwd=tmp_path)
    procs.append(p)
    mode = p.wait_for(MPC_UP, 90).group(1)
    assert mode == 'stiffness', p.output()[-2000:]
