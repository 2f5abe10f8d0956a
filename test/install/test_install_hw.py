# SPDX-License-Identifier: Apache-2.0
"""hw_interface from a colcon install, against emulated devices, driven with ros2 CLI verbs.

``ros2 run``, ``ros2 lifecycle nodes/get/set/list``, ``ros2 service call`` and the hardware
launch file with ``emulated:=true``, as doc/hardware.md tells a user to run them.
"""

import os
import re
import signal
import time

from ros_user import died, group_members

NS = '/tensegrity'
HW = f'{NS}/hw_interface'
ACTIVE = r'active: drives enabled'


def channel(domain: int) -> str:
    return f'hw_i13_{os.getpid()}_{domain}'


def hw_run(extra: str, domain: int) -> str:
    return (f'ros2 run tensegrity_mpc hw_interface --ros-args -r __ns:={NS} '
            f'-p channel:={channel(domain)} {extra}')


def lifecycle_state(ros, domain) -> str:
    out = ros.run(f'ros2 lifecycle get {HW}', domain, timeout=60).stdout
    m = re.search(r'^(unconfigured|inactive|active|finalized|\w+ing)\b', out, re.M)
    assert m, f'ros2 lifecycle get {HW}:\n{out}'
    return m.group(1)


def trigger(ros, domain, service: str) -> tuple[bool, str]:
    """``ros2 service call NS/hw_interface/SERVICE std_srvs/srv/Trigger``: (success, message)."""
    out = ros.run(f'ros2 service call {HW}/{service} std_srvs/srv/Trigger', domain,
                  timeout=90).stdout
    m = re.search(r"success=(True|False), message=(['\"])(.*)\2\)", out)
    assert m, f'ros2 service call {HW}/{service}:\n{out}'
    return m.group(1) == 'True', m.group(3)


def start_hw(ros, procs, tmp_path, domain, extra='-p autostart:=true', ready=ACTIVE):
    p = ros.start(hw_run(extra, domain), domain, tmp_path / 'hw.log', cwd=tmp_path)
    procs.append(p)
    p.wait_for(ready, 90)
    return p


def hw_pid(proc) -> int:
    for d in os.listdir('/proc'):
        if d.isdigit():
            try:
                cmd = open(f'/proc/{d}/cmdline', 'rb').read().replace(b'\0', b' ').decode()
                if (os.getpgid(int(d)) == proc.pgid
                        and 'lib/tensegrity_mpc/hw_interface' in cmd):
                    return int(d)
            except OSError:
                continue
    raise AssertionError(f'no hw_interface process in group {proc.pgid}: '
                         f'{group_members(proc.pgid)}')


def test_ros2_run_hw_interface_autostarts_emulated_and_is_listed_active(
        ros_install, domain, procs, tmp_path):
    p = start_hw(ros_install, procs, tmp_path, domain)
    # A freshly started daemon may not have discovered the node yet: ask again until it has.
    deadline = time.monotonic() + 60
    while True:
        nodes = ros_install.run('ros2 lifecycle nodes', domain, timeout=60).stdout
        if HW in nodes.split() or time.monotonic() > deadline:
            break
        time.sleep(1.0)
    assert HW in nodes.split(), nodes
    assert lifecycle_state(ros_install, domain) == 'active'
    assert p.stop() == 0, p.output()[-3000:]
    assert not died(p.output()) and not p.left_running(), p.output()[-3000:]


def test_ros2_lifecycle_set_configures_and_activates_an_unconfigured_hw_interface(
        ros_install, domain, procs, tmp_path):
    p = start_hw(ros_install, procs, tmp_path, domain, extra='',
                 ready=r'emulated drives \+ sensor board')
    ros_install.wait_nodes(domain, {HW})
    assert lifecycle_state(ros_install, domain) == 'unconfigured'
    for transition, state in (('configure', 'inactive'), ('activate', 'active')):
        out = ros_install.run(f'ros2 lifecycle set {HW} {transition}', domain).stdout
        assert 'Transitioning successful' in out, out
        assert lifecycle_state(ros_install, domain) == state
    assert p.stop() == 0, p.output()[-3000:]


def test_tare_is_refused_on_an_active_tensioned_rig(ros_install, domain, procs, tmp_path):
    start_hw(ros_install, procs, tmp_path, domain)
    ok, message = trigger(ros_install, domain, 'tare')
    assert not ok, f'tare accepted on an active rig: {message!r}'
    assert lifecycle_state(ros_install, domain) == 'active'


def test_deactivate_with_both_drives_faulted_leaves_active_or_offers_a_way_out(
        ros_install, domain, procs, tmp_path):
    """Drives in FAULT (the process stopped for 300 ms), then ``ros2 lifecycle set deactivate``.

    After one stop the PC's own heartbeat check often trips first and the drives only quick
    stop (a race on resume); five stops in a row leave both drives in FAULT (their heartbeat
    consumer, EMCY 0x8130), as the issue's reporter had them.

    ROS convention: a failed transition is FAILURE (state unchanged, and then the node still
    accepts what gets it out: recover, then deactivate) or ERROR (on_error to a state with a
    way out). Never active with a rig that says it is inactive.
    """
    p = start_hw(ros_install, procs, tmp_path, domain)
    pid = hw_pid(p)
    for _ in range(5):
        os.kill(pid, signal.SIGSTOP)
        time.sleep(0.3)
        os.kill(pid, signal.SIGCONT)
        time.sleep(0.05)
    time.sleep(1.0)
    out = ros_install.run(f'ros2 lifecycle set {HW} deactivate', domain, timeout=90).stdout
    state = lifecycle_state(ros_install, domain)
    if state == 'active':
        ok, message = trigger(ros_install, domain, 'recover')
        assert ok, f'deactivate said {out!r}, then recover refused: {message!r}'
        out = ros_install.run(f'ros2 lifecycle set {HW} deactivate', domain).stdout
        assert 'Transitioning successful' in out, out
        state = lifecycle_state(ros_install, domain)
    assert state in ('inactive', 'unconfigured'), (state, out)
    offered = ros_install.run(f'ros2 lifecycle list {HW}', domain).stdout
    assert ('activate' if state == 'inactive' else 'configure') in offered, offered
    assert p.stop() == 0, p.output()[-3000:]


def test_hw_launch_emulated_comes_up_and_stops_on_ctrl_c(ros_install, domain, procs,
                                                         tmp_path):
    p = ros_install.start('ros2 launch tensegrity_mpc tensegrity_hw_launch.py emulated:=true '
                          f'channel:={channel(domain)}', domain, tmp_path / 'launch.log',
                          cwd=tmp_path)
    procs.append(p)
    p.wait_for(ACTIVE, 90)
    p.wait_for(r'mpc_controller: \w+ formulation', 60)
    time.sleep(1.0)
    rc = p.stop()
    assert rc == 0 and not died(p.output()), p.output()[-4000:]
    assert not p.left_running()
