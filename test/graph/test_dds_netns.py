# SPDX-License-Identifier: Apache-2.0
"""The rig-network profile across network namespaces (issue 17).

Four namespaces made here, nothing in the machine's own: a bridge (``br``) and three hosts on
it through veth pairs, on private test addresses that exist only inside them:

* ``rig`` 10.231.0.1: plant_sim + tension_loop (the rig PC's side),
* ``op``  10.231.0.2: mpc_controller + the experiment node running track_5s (the operator PC),
* ``x``   10.231.0.3: a stock ROS participant on the same link and domain, not in the profile
  (rmw's default discovery: multicast on its link).

Both PCs run with ``TENSEGRITY_DDS_PROFILE=rig``, ``TENSEGRITY_DDS_INTERFACE=eth1`` and the
other's address in ``TENSEGRITY_DDS_PEERS``, set for itself by each node (the ``ros2 run``
path). track_5s runs across them; every socket of theirs is bound to their own address; the
third host discovers none of them and none of them sees it. Needs root and ``ip netns``
(skipped otherwise); the namespaces are deleted whatever happens.
"""

import json
import os
from pathlib import Path
import shutil
import subprocess
import sys
import textwrap
import time
import uuid

from dds_sockets import bound_sockets
from graph_probe import fresh_domain_id
import numpy as np
import pytest
from test_graph_hw import _overloaded

from tensegrity_mpc.experiments import graph_runner as gr

pytestmark = [pytest.mark.graph, pytest.mark.slow]

HOSTS = {'rig': '10.231.0.1', 'op': '10.231.0.2', 'x': '10.231.0.3'}
IFACE = 'eth1'


def _ip(*args: str) -> None:
    subprocess.run(['ip', *args], check=True, capture_output=True, text=True)


def _netns_usable() -> str:
    if os.geteuid() != 0:
        return 'needs root'
    if shutil.which('ip') is None:
        return 'no ip command'
    probe = f't17probe{os.getpid()}'
    r = subprocess.run(['ip', 'netns', 'add', probe], capture_output=True, text=True)
    if r.returncode != 0:
        return f'ip netns does not work here: {r.stderr.strip()}'
    subprocess.run(['ip', 'netns', 'del', probe], capture_output=True)
    return ''


@pytest.fixture
def link():
    """Make the bridge and the three hosts; yield {host: namespace}; delete them all."""
    why = _netns_usable()
    if why:
        pytest.skip(why)
    tag = uuid.uuid4().hex[:6]
    names = {h: f't17{h}{tag}' for h in ('br', *HOSTS)}
    try:
        for ns in names.values():
            _ip('netns', 'add', ns)
        br = names['br']
        _ip('-n', br, 'link', 'add', 'br0', 'type', 'bridge')
        _ip('-n', br, 'link', 'set', 'br0', 'up')
        for host, addr in HOSTS.items():
            ns = names[host]
            # veth pair created inside the namespaces: the machine's own never sees it
            _ip('-n', ns, 'link', 'add', IFACE, 'type', 'veth', 'peer', 'name', f'p{host}',
                'netns', br)
            _ip('-n', br, 'link', 'set', f'p{host}', 'master', 'br0', 'up')
            _ip('-n', ns, 'addr', 'add', f'{addr}/24', 'dev', IFACE)
            _ip('-n', ns, 'link', 'set', IFACE, 'up')
            _ip('-n', ns, 'link', 'set', 'lo', 'up')
            # multicast goes out on the link, so that a multicast of anyone would be seen
            _ip('-n', ns, 'route', 'add', '224.0.0.0/4', 'dev', IFACE)
        yield {h: names[h] for h in HOSTS}
    finally:
        for ns in names.values():
            pids = subprocess.run(['ip', 'netns', 'pids', ns], capture_output=True,
                                  text=True).stdout.split()
            for pid in pids:
                subprocess.run(['kill', '-9', pid], capture_output=True)
            subprocess.run(['ip', 'netns', 'del', ns], capture_output=True)
        left = subprocess.run(['ip', 'netns', 'list'], capture_output=True, text=True).stdout
        assert tag not in left, left


_WATCHER = textwrap.dedent("""
    import json, os, sys, time
    {apply}
    import rclpy
    from rclpy.node import Node
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray
    from rclpy.qos import qos_profile_sensor_data
    rclpy.init()
    node = Node(sys.argv[1], namespace='/tensegrity')
    got = []
    node.create_subscription(JointState, 'joint_states', lambda m: got.append(1),
                             qos_profile_sensor_data)
    pub = node.create_publisher(Float64MultiArray, 'motor_velocity_command', 1)
    names, topics, matched = set(), set(), 0
    end = time.monotonic() + float(sys.argv[2])
    next_look = 0.0
    # until the run is over (the test writes the stop file) or at the latest after argv[2] s
    while time.monotonic() < end and not os.path.exists(sys.argv[3]):
        rclpy.spin_once(node, timeout_sec=0.05)
        if sys.argv[1] == 'outsider':
            pub.publish(Float64MultiArray(data=[25.0, -25.0]))
        matched = max(matched, pub.get_subscription_count())
        if time.monotonic() > next_look:      # the graph queries cost CPU: twice a second
            next_look = time.monotonic() + 0.5
            names |= {{ns + '/' + n for n, ns in node.get_node_names_and_namespaces()}}
            topics |= {{t for t, _ in node.get_topic_names_and_types()}}
    print(json.dumps({{'nodes': sorted(names), 'topics': sorted(topics),
                       'joint_states': len(got), 'matched_readers': matched}}), flush=True)
    node.destroy_node()
    rclpy.shutdown()
""")


def _watcher(tmp_path: Path, name: str, rig_profile: bool) -> Path:
    apply = ('from tensegrity_mpc.ros import dds_profile; dds_profile.apply()' if rig_profile
             else '')
    path = tmp_path / f'{name}.py'
    path.write_text(_WATCHER.format(apply=apply))
    return path


def test_track_5s_across_two_hosts_with_the_rig_profile_and_a_third_sees_nothing(
        tmp_path, link, monkeypatch):
    from tensegrity_mpc.analysis.runlog import RunLog
    from tensegrity_mpc.config import load_params, mechanism_from_params
    from tensegrity_mpc.nodes.experiment import CONTROLLER_KEYS, NODE_DEFAULTS

    domain = fresh_domain_id()
    orig = gr.node_command
    host_of = {}

    def in_ns(host):
        peer = HOSTS['op' if host == 'rig' else 'rig']
        prefix = ['ip', 'netns', 'exec', link[host], 'env', 'TENSEGRITY_DDS_PROFILE=rig',
                  f'TENSEGRITY_DDS_INTERFACE={IFACE}', f'TENSEGRITY_DDS_PEERS={peer}']
        monkeypatch.setattr(gr, 'node_command', lambda name: prefix + orig(name))

    ctrl = load_params('mpc_controller')
    p, limits, _ts = mechanism_from_params(ctrl)
    exp = gr.build_experiment('track_5s', p, limits,
                              float(ctrl['reference'].get('pretension', 8.6)))
    npz = tmp_path / 'track_5s.npz'
    stop = tmp_path / 'stop_watching'
    # The test process decides nothing about the profile: each node selects it for itself
    # inside its namespace (env TENSEGRITY_DDS_PROFILE=rig set by the prefix above).
    g = gr.Graph(tmp_path / 'logs', domain_id=domain,
                 env_extra={'TENSEGRITY_DDS_PROFILE': 'rmw'})
    third = None
    try:
        third = subprocess.Popen(
            ['ip', 'netns', 'exec', link['x'], sys.executable,
             str(_watcher(tmp_path, 'outsider', False)), 'outsider', '60', str(stop)],
            env=dict(g.env, ROS_AUTOMATIC_DISCOVERY_RANGE='SUBNET'),
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        in_ns('rig')
        g.start('plant_sim', [gr.write_params_file(
            tmp_path / 'plant_sim.yaml', 'plant_sim', None,
            {'initial_theta': float(exp.theta0), 'initial_tau': [float(v) for v in exp.tau0]})])
        host_of['plant_sim'] = 'rig'
        g.start('tension_loop', [gr.write_params_file(tmp_path / 'tension_loop.yaml',
                                                      'tension_loop', None)])
        host_of['tension_loop'] = 'rig'
        in_ns('op')
        g.start('mpc_controller', [gr.write_params_file(
            tmp_path / 'mpc_controller.yaml', 'mpc_controller', None,
            {'mode': exp.mode_at(0.0)})])
        host_of['mpc_controller'] = 'op'
        exp_file = gr.write_params_file(
            tmp_path / 'experiment.yaml', 'mpc_controller', None,
            {'experiment': 'track_5s', 'output': str(npz), 'source': 'simulation'},
            keys=(*CONTROLLER_KEYS, *NODE_DEFAULTS))
        proc = g.start('experiment', [exp_file])
        host_of['experiment'] = 'op'
        rig_watch = subprocess.Popen(
            ['ip', 'netns', 'exec', link['rig'], 'env', 'TENSEGRITY_DDS_PROFILE=rig',
             f'TENSEGRITY_DDS_INTERFACE={IFACE}', f'TENSEGRITY_DDS_PEERS={HOSTS["op"]}',
             sys.executable, str(_watcher(tmp_path, 'rig_watch', True)), 'rig_watch', '60',
             str(stop)],
            env=g.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        sockets = {}
        t0 = time.monotonic()
        while proc.poll() is None:
            for n in ('plant_sim', 'tension_loop', 'mpc_controller'):
                assert g.procs[n].poll() is None, g.procs[n].output()[-2000:]
                if time.monotonic() - t0 > 10.0 and n not in sockets:
                    sockets[n] = bound_sockets(g.procs[n].pid)     # talking by then
            assert time.monotonic() - t0 < exp.duration + 120.0, 'track_5s did not finish'
            time.sleep(0.25)
        stop.touch()        # the watchers saw the whole run: they report now
        rig_out, rig_err = rig_watch.communicate(timeout=60)
        out, err = third.communicate(timeout=60)
    finally:
        codes = g.stop()
        if third is not None and third.poll() is None:
            third.kill()
    print(f'exit codes {codes}')
    assert codes['experiment'] == 0 and npz.exists(), g.procs['experiment'].output()[-3000:]
    log = RunLog.load_npz(str(npz))
    m = log.phase_mask('tracking')
    rmse = float(np.degrees(np.sqrt(np.mean((log['theta_meas'][m] - log['theta_ref'][m]) ** 2))))
    print(f'track_5s across the namespaces: {len(log)} samples, tracking RMSE {rmse:.3f} deg, '
          f'lost samples {log.meta.get("lost_samples")}')
    for n, socks in sockets.items():
        addr = HOSTS[host_of[n]]
        print(f'  {n} ({host_of[n]}): {socks}')
        assert socks and all(s[1] == addr for s in socks), (n, socks)
    seen_by_rig = json.loads(rig_out.strip().splitlines()[-1] if rig_out.strip() else rig_err)
    seen_by_x = json.loads(out.strip().splitlines()[-1] if out.strip() else err)
    print(f'  rig watcher saw {seen_by_rig}\n  outsider saw {seen_by_x}')
    # the watcher on the rig PC sees the whole graph (both hosts) and not the outsider
    assert {'/tensegrity/plant_sim', '/tensegrity/mpc_controller'} <= set(seen_by_rig['nodes'])
    assert seen_by_rig['joint_states'] > 100
    assert not any('outsider' in n for n in seen_by_rig['nodes'])
    # the outsider on the same link and domain sees and receives nothing of it
    assert [n for n in seen_by_x['nodes'] if 'outsider' not in n] == []
    assert seen_by_x['joint_states'] == 0
    ours = {'/tensegrity/tension_setpoint', '/tensegrity/mpc_controller/step_info', '/diagnostics'}
    assert ours <= set(seen_by_rig['topics']) and not ours & set(seen_by_x['topics'])
    # and its motor commands (25 / -25 rad/s, 20 Hz all along) matched no reader: they
    # reached no motor, and the tracking is the controller's
    assert seen_by_x['matched_readers'] == 0
    # The link carried the loop: the experiment got its samples and tracked. On a machine
    # starved of CPU (MPC steps over the period, samples lost) any graph run degrades; that
    # is reported, not blamed on the link.
    assert log.meta['lost_samples'] < 0.5 * len(log)
    overloaded = _overloaded(log)
    if overloaded:
        print(f'  overloaded run ({overloaded}): RMSE {rmse:.3f} deg not judged')
    else:
        assert rmse < 1.0
