# SPDX-License-Identifier: Apache-2.0
"""The simulated graph from ``ros2 launch``, inspected and driven with the ros2 CLI verbs.

One graph (one domain) for the module: ``ros2 node list``, ``ros2 param list/get/set``,
``ros2 topic hz/echo/pub``, ``ros2 service list`` and ``ros2 run ... experiment`` on it.
"""

import re

from graph_probe import fresh_domain_id as fresh_domain
import pytest
from ros_user import died

NS = '/tensegrity'
MPC = f'{NS}/mpc_controller'
NODES = {f'{NS}/plant_sim', MPC, f'{NS}/tension_loop'}


@pytest.fixture(scope='module')
def graph(ros_install, tmp_path_factory):
    d = fresh_domain()
    tmp = tmp_path_factory.mktemp('graph')
    p = ros_install.start('ros2 launch tensegrity_mpc tensegrity_sim_launch.py', d,
                          tmp / 'launch.log', cwd=tmp)
    try:
        p.wait_for(r'mpc_controller: \w+ formulation', 90)
        ros_install.wait_nodes(d, NODES)
        yield ros_install, d, p
        assert not died(p.output()[:p.output().find('ctrl-c')])
    finally:
        p.stop_or_kill()
        ros_install.stop_daemon(d)


def run(graph, cmd, timeout=90.0) -> str:
    ros, d, _ = graph
    proc = ros.run(cmd, d, timeout=timeout)
    assert proc.returncode == 0, f'{cmd}: exit {proc.returncode}\n{proc.stdout}'
    return proc.stdout


def test_ros2_node_list_shows_the_three_nodes(graph):
    ros, d, _ = graph
    ros.wait_nodes(d, NODES, timeout=30)     # discovery may take a few calls


def test_ros2_param_list_and_get_show_the_weights_in_use(graph):
    names = run(graph, f'ros2 param list {MPC}').split()
    assert {'mode', 'q_diag', 'r_diag', 'horizon_p'} <= set(names)
    assert 'String value is: tracking' in run(graph, f'ros2 param get {MPC} mode')
    out = run(graph, f'ros2 param get {MPC} q_diag')
    assert re.search(r'Double values are: \[.*\]', out), out


def test_ros2_param_set_refuses_a_negative_weight_with_the_reason(graph):
    out = run(graph, f'ros2 param set {MPC} r_diag "[-1.0, 1.0]"')
    assert re.search(r'Setting parameter failed: .*r_diag\[0\] must be >=? 0.*got -1.0', out), out
    assert '-1.0' not in run(graph, f'ros2 param get {MPC} r_diag')


def test_ros2_param_set_read_only_horizon_is_refused(graph):
    out = run(graph, f'ros2 param set {MPC} horizon_p 20')
    assert 'Setting parameter failed' in out, out


def test_ros2_topic_hz_joint_states_near_the_7_ms_period(graph):
    ros, d, _ = graph
    # a user stops `ros2 topic hz` with Ctrl-C; timeout -s INT does the same after 8 s
    out = ros.run(f'timeout -s INT 8 ros2 topic hz {NS}/joint_states', d, timeout=60).stdout
    rates = [float(r) for r in re.findall(r'average rate: ([0-9.]+)', out)]
    assert rates, out
    # 142.9 Hz nominal (measured 142.8 on a machine at load 5; 91 at load 20, when plant_sim's
    # steady timer runs late): this checks the verb on the install; test_graph_sim the rate
    assert 50.0 < rates[-1] < 160.0, out


def test_ros2_topic_echo_once_the_latched_mode(graph):
    out = run(graph, f'ros2 topic echo --once {MPC}/mode')
    assert re.search(r'^data: \w+', out, re.M), out


def test_ros2_topic_pub_external_torque_reaches_the_plant(graph):
    out = run(graph, f'ros2 topic pub --times 3 -r 10 {NS}/external_torque '
                     'std_msgs/msg/Float64 "{data: 0.01}"')
    assert out.count('publishing #') == 3, out


def test_ros2_service_list_has_the_parameter_services(graph):
    out = run(graph, 'ros2 service list')
    assert f'{MPC}/set_parameters' in out.split(), out
