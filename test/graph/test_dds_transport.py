# SPDX-License-Identifier: Apache-2.0
"""The DDS transport (issue 17): loopback means loopback, and a dead node stalls nobody.

* Profile selection (``tensegrity_mpc.ros.dds_profile``): the shipped loopback profile by default,
  a user's own profile file wins, the rig profile is filled in from an interface and peers.
* Every node of ``tensegrity-bringup --sim --record`` and ``--hw-emulated``, and a node run
  on its own as ``ros2 run`` does, holds only loopback sockets and no shared memory (read
  from /proc against the process's socket inodes), and a stock ``ros2``-like participant
  (this process: rmw's own LOCALHOST transports) still talks to them.
* kill -9 of each of plant_sim's peers in turn (recorder, tension loop, controller) with the
  recorder running and the graph at SCHED_FIFO (where permitted, so that other load on a
  shared machine stays out of the figure), the case that stalled plant_sim for 0.7-1 s with
  rmw's shared memory: plant_sim's longest gap between ticks stays under 50 ms, and the
  controller's kill still brings the cables to rest within test_faults_graph's bound.
  ``TENSEGRITY_DDS_PROFILE=rmw`` runs it on the old transport (it failed 2 runs of 5).

The two-computer profile across network namespaces is test_dds_netns.py.
"""

from pathlib import Path
import signal
import subprocess
import sys
import time
import xml.etree.ElementTree as ET

from dds_sockets import bound_sockets, children, cmdline, shm_files
from graph_probe import fresh_domain_id, Probe, start_bringup
import pytest

from tensegrity_mpc.config import config_file
from tensegrity_mpc.experiments.graph_runner import (
    Graph,
    ros_env,
    start_sim_graph,
    write_params_file,
)
from tensegrity_mpc.model import ConfigError
from tensegrity_mpc.ros import dds_profile
from tensegrity_mpc.ros.names import TOPIC_JOINT_STATES, TOPIC_MOTOR_VELOCITY, TOPIC_STEP_INFO

NS = '{http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles}'
MAX_TICK_GAP_MS = 50.0


# --- selection ------------------------------------------------------------------------------

def test_default_is_the_shipped_loopback_profile_and_leaves_the_discovery_range_to_it():
    env = {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
    out = dds_profile.profile_env(env)
    path = Path(out['FASTRTPS_DEFAULT_PROFILES_FILE'])
    assert path == config_file('fastdds_loopback.xml') and path.is_file()
    assert out['FASTDDS_DEFAULT_PROFILES_FILE'] == str(path)
    # LOCALHOST would make rmw_fastrtps add shared memory and UDP on every interface
    assert out['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'SYSTEM_DEFAULT'
    assert dds_profile.profile_env({'ROS_AUTOMATIC_DISCOVERY_RANGE': 'OFF'}).get(
        'ROS_AUTOMATIC_DISCOVERY_RANGE') is None


@pytest.mark.parametrize('var', dds_profile.PROFILE_VARS)
def test_a_users_own_profile_file_wins_and_nothing_else_changes(var):
    env = {var: '/home/me/my_fastdds.xml', 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}
    assert dds_profile.profile_env(env) == {}
    assert dds_profile.apply(env) == {}
    assert env == {var: '/home/me/my_fastdds.xml', 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}


def test_another_middleware_or_rmw_leaves_the_environment_alone():
    assert dds_profile.profile_env({'RMW_IMPLEMENTATION': 'rmw_cyclonedds_cpp'}) == {}
    assert dds_profile.profile_env({'TENSEGRITY_DDS_PROFILE': 'rmw'}) == {}
    shm = dds_profile.profile_env({'TENSEGRITY_DDS_PROFILE': 'loopback_shm',
                                   'RMW_IMPLEMENTATION': 'rmw_fastrtps_cpp'})
    assert shm['FASTRTPS_DEFAULT_PROFILES_FILE'] == str(config_file('fastdds_loopback_shm.xml'))


def test_apply_sets_the_process_environment_and_a_bad_choice_exits_2(capsys):
    env = {}
    changes = dds_profile.apply(env)
    assert env == changes and env['FASTRTPS_DEFAULT_PROFILES_FILE']
    with pytest.raises(ConfigError, match='one of loopback'):
        dds_profile.profile_env({'TENSEGRITY_DDS_PROFILE': 'loopbak'})
    with pytest.raises(SystemExit) as exc:
        dds_profile.apply({'TENSEGRITY_DDS_PROFILE': 'loopbak'})
    assert exc.value.code == 2
    assert "got 'loopbak'" in capsys.readouterr().err


def test_graph_processes_get_the_profile_and_the_scheduling_flags_still_pass(monkeypatch):
    for var in dds_profile.PROFILE_VARS:        # an in-process run_nodes may have set them
        monkeypatch.delenv(var, raising=False)
    env = ros_env(130, {'TENSEGRITY_CPUS': 'split'})
    assert env['FASTRTPS_DEFAULT_PROFILES_FILE'] == str(config_file('fastdds_loopback.xml'))
    assert env['TENSEGRITY_CPUS'] == 'split' and env['ROS_DOMAIN_ID'] == '130'
    old = ros_env(130, {'TENSEGRITY_DDS_PROFILE': 'rmw'})
    assert old['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'LOCALHOST'
    assert 'FASTRTPS_DEFAULT_PROFILES_FILE' not in old


def _addresses(root) -> list[str]:
    return [e.text.strip() for e in root.iter() if e.tag in (NS + 'address',)]


def test_the_loopback_profiles_bind_everything_to_127_0_0_1():
    for name, shm in (('fastdds_loopback.xml', False), ('fastdds_loopback_shm.xml', True)):
        root = ET.parse(config_file(name)).getroot()
        assert set(_addresses(root)) == {'127.0.0.1'}, name
        kinds = [e.text for e in root.iter(NS + 'type')]
        assert kinds == (['UDPv4', 'SHM'] if shm else ['UDPv4']), name
        assert [e.text for e in root.iter(NS + 'useBuiltinTransports')] == ['false']
        # no multicast listening locator: unicast metatraffic towards 127.0.0.1 only
        assert not list(root.iter(NS + 'metatrafficMulticastLocatorList'))
        if shm:
            assert [e.text for e in root.iter(NS + 'healthy_check_timeout_ms')] == ['50']


def test_the_rig_profile_is_filled_in_from_the_interface_and_the_peers(tmp_path):
    env = {'TENSEGRITY_DDS_PROFILE': 'rig', 'TENSEGRITY_DDS_INTERFACE': 'lo',
           'TENSEGRITY_DDS_PEERS': '10.231.0.2, 10.231.0.5', 'XDG_RUNTIME_DIR': str(tmp_path)}
    out = dds_profile.profile_env(env)
    path = Path(out['FASTRTPS_DEFAULT_PROFILES_FILE'])
    assert path.parent.parent == tmp_path
    root = ET.parse(path).getroot()
    peers = [e.text for e in root.find(f'.//{NS}initialPeersList').iter(NS + 'address')]
    assert peers == ['127.0.0.1', '10.231.0.2', '10.231.0.5']
    assert set(_addresses(root)) - set(peers) == set()
    white = [e.text for e in root.find(f'.//{NS}interfaceWhiteList')]
    assert white == ['127.0.0.1']
    assert '@' not in path.read_text()
    for bad, match in (({'TENSEGRITY_DDS_INTERFACE': ''}, 'needs TENSEGRITY_DDS_INTERFACE'),
                       ({'TENSEGRITY_DDS_INTERFACE': 'nosuch0'}, 'no IPv4 address'),
                       ({'TENSEGRITY_DDS_PEERS': ''}, 'needs TENSEGRITY_DDS_PEERS'),
                       ({'TENSEGRITY_DDS_PEERS': '10.231.0.300'}, 'not an IPv4 address')):
        with pytest.raises(ConfigError, match=match):
            dds_profile.profile_env({**env, **bad})


def test_the_profiles_are_installed_with_the_package():
    setup = (Path(__file__).resolve().parents[2] / 'setup.py').read_text()
    assert "glob('config/*')" in setup
    for name in ('fastdds_loopback.xml', 'fastdds_loopback_shm.xml', 'fastdds_rig.xml'):
        assert config_file(name).is_file()


# --- what the running nodes hold ------------------------------------------------------------

def _assert_loopback_only(pids: dict[int, str]) -> None:
    report = {name: (bound_sockets(pid), shm_files(pid)) for pid, name in pids.items()}
    print('\n' + '\n'.join(f'  {n}: {s} shm {m}' for n, (s, m) in report.items()))
    for name, (socks, shm) in report.items():
        assert socks, f'{name}: no sockets found'
        elsewhere = [s for s in socks if s[1] not in ('127.0.0.1', '::1')]
        assert not elsewhere, f'{name} holds sockets beyond loopback: {elsewhere}'
        assert not shm, f'{name} uses Fast DDS shared memory: {shm}'


def _node_pids(parent: int, expected: int, timeout: float = 30.0) -> dict[int, str]:
    deadline = time.monotonic() + timeout
    while True:
        nodes = {p: cmdline(p) for p in children(parent)}
        if len(nodes) >= expected or time.monotonic() > deadline:
            return nodes
        time.sleep(0.2)


@pytest.mark.graph
@pytest.mark.parametrize('flags,expected', [(('--sim', '--record'), 4), (('--hw-emulated',), 3)])
def test_every_node_of_bringup_holds_loopback_sockets_only(tmp_path, flags, expected):
    args = list(flags) + (['--bag', str(tmp_path / 'bag')] if '--record' in flags else [])
    proc, domain = start_bringup(tmp_path / 'logs', *args)
    probe = Probe(domain)       # rmw's own LOCALHOST transports, as a ros2 tool has them
    try:
        probe.wait_count(TOPIC_MOTOR_VELOCITY, 50, timeout=90.0)
        probe.wait_count(TOPIC_JOINT_STATES, 20, timeout=30.0)
        pids = _node_pids(proc.pid, expected)
        assert len(pids) == expected, pids
        _assert_loopback_only(pids)
    finally:
        probe.close()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err[-2000:]


@pytest.mark.graph
def test_a_node_started_on_its_own_sets_the_profile_for_itself(tmp_path):
    """``ros2 run tensegrity_mpc plant_sim`` from a shell with rmw's LOCALHOST: loopback only."""
    domain = fresh_domain_id()
    env = {k: v for k, v in ros_env(domain).items()
           if k not in (*dds_profile.PROFILE_VARS, 'TENSEGRITY_DDS_PROFILE')}
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    exe = Path(sys.executable).parent / 'plant_sim'
    log = (tmp_path / 'plant_sim.log').open('w')
    proc = subprocess.Popen([str(exe), '--ros-args', '-r', '__ns:=/tensegrity'], env=env,
                            stdout=log, stderr=subprocess.STDOUT)
    probe = Probe(domain)
    try:
        probe.wait_count(TOPIC_JOINT_STATES, 20, timeout=60.0)
        _assert_loopback_only({proc.pid: 'plant_sim'})
    finally:
        probe.close()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(30) == 0
        log.close()


# --- kill -9 of plant_sim's peers -----------------------------------------------------------

def _plant_gaps(probe, after: float) -> list[float]:
    return [float(s[3]['tick_gap_ms_max']) for s in probe.diagnostics('plant_sim')
            if s[0] > after]


@pytest.mark.graph
@pytest.mark.slow
def test_kill_9_of_each_peer_of_the_plant_stalls_it_for_less_than_50_ms(tmp_path):
    from test_faults_graph import _assert_standstill_within, _watching

    domain = fresh_domain_id()
    # SCHED_FIFO (where permitted) keeps other sessions' load on a shared machine out of the
    # figure; a wait inside plant_sim's own publishing thread shows all the same.
    g = Graph(tmp_path, domain_id=domain, env_extra={'TENSEGRITY_RT_PRIORITY': '10'})
    probe = None
    gaps = {}
    try:
        start_sim_graph(g, tmp_path, mode='tracking')
        g.start('recorder', params={'output': str(tmp_path / 'bag0'), 'flush_period': 0.2})
        probe = Probe(domain)
        probe.wait_count(TOPIC_STEP_INFO, 50, timeout=60.0)
        for victim in ('recorder', 'tension_loop', 'mpc_controller'):
            _watching(probe)
            time.sleep(1.5)             # the recorder and the probe receiving everything
            t_kill = time.monotonic()
            g.procs[victim].signal(signal.SIGKILL)
            assert g.procs[victim].wait(5.0) is not None
            if victim == 'mpc_controller':
                sim_zero, _ = _assert_standstill_within(probe, t_kill)
                print(f'controller kill -9: cables at rest after {sim_zero} s simulated')
            # the 3 diagnostics seconds after the kill (a starved probe may get them late)
            probe.wait_for(lambda t_kill=t_kill: len(_plant_gaps(probe, t_kill)) >= 3, 20.0,
                           f'plant_sim diagnostics after the kill of {victim}')
            gaps[victim] = _plant_gaps(probe, t_kill)
            assert g.procs['plant_sim'].poll() is None
            if victim == 'recorder':
                g.start('recorder', params={'output': str(tmp_path / 'bag1'),
                                            'flush_period': 0.2}, label='recorder')
            elif victim == 'tension_loop':
                f = write_params_file(tmp_path / 'tl_restart.yaml', victim, None)
                g.start(victim, [f], label=victim)
            else:
                continue
            t_re = time.monotonic()
            probe.wait_for(lambda t_re=t_re: len([t for t, _ in probe.get(TOPIC_MOTOR_VELOCITY)
                                                  if t > t_re]) > 50,
                           40.0, f'commands after the restart of {victim}')
    finally:
        if probe is not None:
            probe.close()
        g.stop()
    print('plant_sim longest tick gap (ms) per diagnostics second after each kill: '
          + '; '.join(f'{v}: {[round(x, 1) for x in gs]}' for v, gs in gaps.items()))
    worst = {v: max(gs) for v, gs in gaps.items()}
    assert all(w < MAX_TICK_GAP_MS for w in worst.values()), worst


def test_the_module_prints_the_exports_for_a_shell(monkeypatch, capsys):
    monkeypatch.delenv('FASTRTPS_DEFAULT_PROFILES_FILE', raising=False)
    monkeypatch.delenv('FASTDDS_DEFAULT_PROFILES_FILE', raising=False)
    monkeypatch.setenv('TENSEGRITY_DDS_PROFILE', 'loopback')
    assert dds_profile.main() == 0
    lines = capsys.readouterr().out.splitlines()
    assert f'export FASTRTPS_DEFAULT_PROFILES_FILE={config_file("fastdds_loopback.xml")}' in lines
    monkeypatch.setenv('TENSEGRITY_DDS_PROFILE', 'rig')
    monkeypatch.delenv('TENSEGRITY_DDS_INTERFACE', raising=False)
    assert dds_profile.main() == 2


def test_bringup_and_the_runner_refuse_a_malformed_selection_in_one_line(monkeypatch, capsys):
    from tensegrity_mpc.experiments import bringup, runner
    monkeypatch.setenv('TENSEGRITY_DDS_PROFILE', 'rig')
    monkeypatch.delenv('TENSEGRITY_DDS_INTERFACE', raising=False)
    for var in dds_profile.PROFILE_VARS:
        monkeypatch.delenv(var, raising=False)
    assert runner.main(['track_5s', '--quiet']) == 2
    assert 'needs TENSEGRITY_DDS_INTERFACE' in capsys.readouterr().err
    handlers = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        with pytest.raises(SystemExit) as exc:
            bringup.main(['--sim'])
    finally:
        for sig, handler in handlers.items():       # bringup took them for its children
            signal.signal(sig, handler)
    assert exc.value.code == 2
    assert 'needs TENSEGRITY_DDS_INTERFACE' in capsys.readouterr().err


def test_a_profile_of_ours_set_already_keeps_rmw_from_adding_its_transports(tmp_path):
    """A shell that ran the exports, or a child of bringup: a launcher's LOCALHOST is undone."""
    env = {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST', 'XDG_RUNTIME_DIR': str(tmp_path)}
    env.update(dds_profile.profile_env(env))
    assert env['ROS_AUTOMATIC_DISCOVERY_RANGE'] == 'SYSTEM_DEFAULT'
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'        # what graph_runner.ros_env does
    assert dds_profile.profile_env(env) == {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SYSTEM_DEFAULT'}
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'SYSTEM_DEFAULT'
    assert dds_profile.profile_env(env) == {}
    rig = dict(env, TENSEGRITY_DDS_PROFILE='rig', TENSEGRITY_DDS_INTERFACE='lo',
               TENSEGRITY_DDS_PEERS='10.231.0.2', FASTRTPS_DEFAULT_PROFILES_FILE='',
               FASTDDS_DEFAULT_PROFILES_FILE='')
    filled = dds_profile.profile_env(rig)['FASTRTPS_DEFAULT_PROFILES_FILE']
    assert dds_profile.is_package_profile(filled, rig)
    # someone else's fastdds_*.xml is theirs: nothing changes
    other = tmp_path / 'fastdds_loopback.xml'
    other.write_text('<dds/>')
    assert not dds_profile.is_package_profile(str(other), {'XDG_RUNTIME_DIR': '/nonexistent'})
    assert dds_profile.profile_env({'FASTRTPS_DEFAULT_PROFILES_FILE': str(other),
                                    'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST',
                                    'XDG_RUNTIME_DIR': '/nonexistent'}) == {}
