# SPDX-License-Identifier: Apache-2.0
"""tensegrity-bringup --sim starts the graph as processes and stops all of them on SIGTERM."""

import os
from pathlib import Path
import re
import signal
import subprocess
import sys

from graph_probe import Probe, start_bringup
import pytest

from tensegrity_mpc.ros.names import TOPIC_JOINT_STATES, TOPIC_MOTOR_VELOCITY, TOPIC_STEP_INFO

pytestmark = pytest.mark.graph


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # A zombie is gone for our purposes.
    stat = Path(f'/proc/{pid}/stat')
    return stat.exists() and stat.read_text().split()[2] != 'Z'


@pytest.mark.parametrize('sig', [signal.SIGTERM, signal.SIGINT])
def test_bringup_starts_the_sim_graph_and_stops_it_cleanly(tmp_path, sig):
    proc, domain = start_bringup(tmp_path, '--sim')
    probe = Probe(domain)
    try:
        probe.wait_count(TOPIC_MOTOR_VELOCITY, 20, timeout=60.0)
        probe.wait_count(TOPIC_JOINT_STATES, 20, timeout=30.0)
    finally:
        probe.close()
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    pids = [int(p) for p in re.findall(r'pid (\d+)', err)]
    assert len(pids) == 3, err
    assert not any(_alive(p) for p in pids)
    assert re.search(r'stopped tension_loop \(0\), mpc_controller \(0\), plant_sim \(0\)', err)


def test_bringup_composed_runs_the_three_nodes_in_one_process_and_stops_it(tmp_path):
    proc, domain = start_bringup(tmp_path, '--sim', '--composed')
    probe = Probe(domain)
    try:
        probe.wait_count(TOPIC_MOTOR_VELOCITY, 50, timeout=60.0)
        probe.wait_count(TOPIC_STEP_INFO, 50, timeout=30.0)
        names = set(probe.node.get_node_names_and_namespaces())
    finally:
        probe.close()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert {(n, '/tensegrity') for n in ('plant_sim', 'mpc_controller', 'tension_loop')} <= names
    pids = [int(p) for p in re.findall(r'pid (\d+)', err)]
    assert len(pids) == 1 and not _alive(pids[0]), err
    assert re.search(r'stopped composed \(0\)', err), err
    log = (tmp_path / 'composed.log').read_text()
    assert 'tension_loop' in log and 'latency over' in log, log[-2000:]


def test_bringup_composed_is_refused_for_the_real_rig():
    proc = subprocess.run([str(Path(sys.executable).parent / 'tensegrity-bringup'), '--hw',
                           '--composed'], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and '--composed needs --sim' in proc.stderr


def test_bringup_record_closes_its_bag_on_sigint(tmp_path):
    import json

    from tensegrity_mpc.analysis import bag_io
    bag = tmp_path / 'bag'
    proc, domain = start_bringup(tmp_path / 'logs', '--sim', '--seed', '3', '--record',
                                 '--bag', str(bag))
    probe = Probe(domain)
    try:
        probe.wait_count(TOPIC_MOTOR_VELOCITY, 100, timeout=60.0)
        # the recorder is its own process, started last: wait until it says it receives
        # (its /diagnostics counts), not merely until the loop runs
        def recorder_receives():
            st = probe.diagnostics('/tensegrity/recorder')
            return st and all(int(st[-1][3].get(f'received {t}', 0)) > 50 for t in
                              ('/tensegrity/joint_states', '/tensegrity/motor_velocity_command'))
        probe.wait_for(recorder_receives, timeout=60.0, what='the recorder receiving')
    finally:
        probe.close()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err
    assert re.search(r'stopped recorder \(0\), tension_loop \(0\), mpc_controller \(0\), '
                     r'plant_sim \(0\)', err), err
    assert (bag / 'metadata.yaml').exists()
    info = json.loads(bag_io.custom_data(bag)[bag_io.CUSTOM_DATA_RUN_INFO])
    assert info['seed'] == 3 and info['plant'] == 'sim' and 'experiment' not in info
    counts = bag_io.topic_counts(bag)
    assert counts['/tensegrity/joint_states'] > 50
    assert counts['/tensegrity/motor_velocity_command'] > 50


@pytest.mark.skipif(len(os.sched_getaffinity(0)) < 2, reason='needs two CPUs to split')
def test_bringup_cpus_split_pins_the_mpc_to_a_core_of_its_own(tmp_path):
    proc, domain = start_bringup(tmp_path, '--sim', '--cpus', 'split')
    probe = Probe(domain)
    try:
        probe.wait_count(TOPIC_MOTOR_VELOCITY, 20, timeout=60.0)
        pids = {}
        # -ww: without a terminal ps cuts args at 80 columns, which a long checkout path
        # fills before the node's name
        out = subprocess.run(['ps', '-ww', '-o', 'pid=,args=', '--ppid', str(proc.pid)],
                             capture_output=True, text=True, check=True).stdout
        for line in out.splitlines():
            pid, args = line.split(None, 1)
            for name in ('plant_sim', 'mpc_controller', 'tension_loop'):
                if name in args.split('--ros-args')[0]:
                    pids[name] = int(pid)
        cpus = {name: os.sched_getaffinity(pid) for name, pid in pids.items()}
    finally:
        probe.close()
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    allowed = os.sched_getaffinity(0)
    top = max(allowed)
    assert cpus == {'mpc_controller': {top}, 'plant_sim': allowed - {top},
                    'tension_loop': allowed - {top}}, (cpus, out)
