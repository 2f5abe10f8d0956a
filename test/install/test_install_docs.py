# SPDX-License-Identifier: Apache-2.0
"""Every command of README.md and doc/*.md runs as shown (doc_commands.py: which, and how).

Venv commands (``.venv/bin/...``, ``tensegrity-*``, ``python -m ...``) run with the venv;
``ros2 ...`` commands on the colcon install (they skip without ``ros2``). Commands that need a
graph (``ros2 param/topic/service``, ``ros2 run ... experiment/recorder``) share one: the
docs' own ``ros2 launch tensegrity_mpc tensegrity_sim_launch.py``, stopped with Ctrl-C last.
A failure names the file, the line and the command.
"""

from __future__ import annotations

import os
from pathlib import Path
import re
import shutil
import subprocess
import sys
import time
import uuid

from bagtools import write_tracking_bag
import doc_commands as dc
from graph_probe import fresh_domain_id
import pytest
from ros_user import died, start_fg

COMMANDS = dc.all_commands()
GRAPH = next((c for c in COMMANDS if c.text == dc.GRAPH), None)
RUN = [c for c in COMMANDS if c.text not in dc.NOT_RUN and c is not GRAPH]
STANDALONE = [c for c in RUN if not c.needs_graph]
ON_GRAPH = [c for c in RUN if c.needs_graph]


def params(cmds):
    return [pytest.param(c, id=f'{c.where} {c.text[:60]}') for c in cmds]


@pytest.fixture(scope='module')
def bag_dir(tmp_path_factory) -> Path:
    """Finished bags of each formulation and one whose recorder was killed -9."""
    d = tmp_path_factory.mktemp('doc_bags')
    write_tracking_bag(d / 'track_5s', run_info={'experiment': 'track_5s'})
    write_tracking_bag(d / 'track_1s', run_info={'experiment': 'track_1s'}, move_s=0.5)
    write_tracking_bag(d / 'velocity', run_info={'experiment': 'track_5s',
                                                 'formulation': 'velocity'})
    write_tracking_bag(d / 'full', n=200, close=False, flush_every=50)
    # as after SIGKILL: the file holds what the writer's flushes handed to the OS
    (d / 'killed').mkdir()
    (d / 'killed' / 'killed.mcap').write_bytes((d / 'full' / 'full.mcap').read_bytes())
    return d


def scratch(base: Path, bags: Path, text: str) -> tuple[Path, dict]:
    """Make a working directory that looks like a clone, with the files the docs' commands read."""
    cwd = base / 'clone'
    cwd.mkdir()
    for entry in dc.ROOT.iterdir():
        if entry.name not in ('.git', 'runs', 'build', 'install', 'log'):
            (cwd / entry.name).symlink_to(entry)
    for src, dst, read_as in (('track_5s', 'runs/today/bags/track_5s', 'runs/today/bags/'),
                              ('track_1s', 'runs/today/bags/track_1s', 'runs/today/bags/'),
                              ('track_5s', 'torque_bag', 'torque_bag/'),
                              ('velocity', 'velocity_bag', 'velocity_bag/'),
                              ('killed', 'runs/bags/track_5s', 'runs/bags/track_5s'),
                              ('killed', 'killed', 'BAG')):
        # only what the command reads (the recorder's output:= must not exist)
        if re.search(r'(?<!output:=)' + re.escape(read_as), text):
            shutil.copytree(bags / src, cwd / dst)
    (base / 'tmp').mkdir()
    values = {'bag': str(bags / 'track_5s'), 'bag2': str(bags / 'track_1s'),
              'killed': str(cwd / 'killed'), 'out': str(base / 'out'),
              'channel': f'doc_{uuid.uuid4().hex[:8]}', 'tmp': str(base / 'tmp')}
    return cwd, values


def venv_env(cwd: Path, domain: int) -> dict:
    venv = Path(sys.executable).parent
    env = dict(os.environ, PATH=f'{venv}:{os.environ.get("PATH", "")}',
               VIRTUAL_ENV=str(venv.parent), ROS_DOMAIN_ID=str(domain),
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', PYTHONUNBUFFERED='1')
    env.pop('PYTHONPATH', None)
    return env


def check_output(cmd: dc.DocCommand, shown: str, rc: int, out: str, codes=(0,)) -> None:
    head = f'{cmd.where}: `{cmd.text}` does not run as shown'
    if shown != cmd.text:
        head += f' (ran `{shown}`)'
    assert rc in codes, f'{head}: exit {rc}\n{out[-4000:]}'
    if rc != 0:             # an accepted interrupted exit (Ctrl-C of a run): nothing more
        return
    bad = dc.FAILED.findall(out)
    assert not bad, f'{head}: {bad[:3]}\n{out[-4000:]}'
    for want in cmd.expected():
        assert re.search(want, out), f'{head}: no {want!r} in its output\n{out[-4000:]}'


def run_long(cmd, shown, proc, how: dc.Long) -> None:
    """Wait until it is up and working, Ctrl-C, judge the exit and what is left running."""
    try:
        for rx in how.up:
            proc.wait_for(rx, 180)
        time.sleep(how.settle)
        rc = proc.stop(timeout=60)
    except AssertionError as exc:
        raise AssertionError(f'{cmd.where}: `{cmd.text}` (ran `{shown}`): {exc}') from None
    out = proc.output()
    check_output(cmd, shown, rc, out, how.codes)
    if rc == 0:
        assert not died(out), f'{cmd.where}: `{cmd.text}`: {died(out)[:5]}\n{out[-3000:]}'
    assert not proc.left_running(), f'{cmd.where}: left running {proc.left_running()}'


def run_command(cmd, tmp_path, bags, ros=None, domain=None):
    cwd, values = scratch(tmp_path, bags, cmd.text)
    shown = dc.substitute(cmd.text, values)
    domain = domain if domain is not None else fresh_domain_id()
    how = cmd.long
    if cmd.ros:
        if how:
            proc = ros.start(shown, domain, tmp_path / 'out.log', cwd=cwd)
            try:
                run_long(cmd, shown, proc, how)
            finally:
                proc.kill()
        else:
            p = ros.run(shown, domain, cwd=cwd, timeout=300)
            check_output(cmd, shown, p.returncode, p.stdout)
        return
    env = venv_env(cwd, domain)
    if how:
        proc = start_fg(['bash', '-c', f'exec {shown}'], env, tmp_path / 'out.log', cwd,
                        shown)
        try:
            run_long(cmd, shown, proc, how)
        finally:
            proc.kill()
    else:
        try:
            p = subprocess.run(['bash', '-c', shown], env=env, cwd=cwd, timeout=600,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        except subprocess.TimeoutExpired:
            raise AssertionError(f'{cmd.where}: `{cmd.text}` still running after 600 s') \
                from None
        check_output(cmd, shown, p.returncode, p.stdout)


def test_the_docs_show_commands_and_every_exemption_is_still_there():
    texts = {c.text for c in COMMANDS}
    assert GRAPH is not None, f'no `{dc.GRAPH}` in the docs to run the graph commands on'
    assert len(RUN) >= 20, [c.text for c in RUN]
    stale = [t for t in dc.NOT_RUN if t not in texts]
    assert not stale, f'doc_commands.NOT_RUN names commands no longer in the docs: {stale}'


@pytest.mark.parametrize('cmd', params(STANDALONE))
def test_doc_command_runs_as_shown(cmd, tmp_path, bag_dir, request):
    ros = request.getfixturevalue('ros_install') if cmd.ros else None
    domain = None
    if ros is not None:
        domain = request.getfixturevalue('domain')
    run_command(cmd, tmp_path, bag_dir, ros, domain)


@pytest.fixture(scope='module')
def doc_graph(ros_install, tmp_path_factory):
    """Start the docs' own ``ros2 launch ... tensegrity_sim_launch.py`` for the module."""
    d = fresh_domain_id()
    tmp = tmp_path_factory.mktemp('doc_graph')
    proc = ros_install.start(GRAPH.text, d, tmp / 'launch.log', cwd=tmp)
    try:
        proc.wait_for(dc.MPC_UP, 120)
        ros_install.wait_nodes(d, {'/tensegrity/plant_sim', '/tensegrity/mpc_controller',
                                   '/tensegrity/tension_loop'})
        yield ros_install, d, proc
    finally:
        proc.stop_or_kill()
        ros_install.stop_daemon(d)


@pytest.mark.parametrize('cmd', params(ON_GRAPH))
def test_doc_command_runs_as_shown_on_the_graph(cmd, tmp_path, bag_dir, doc_graph):
    ros, d, launch = doc_graph
    assert launch.popen.poll() is None, f'{GRAPH.where}: the graph is gone:\n' + \
        launch.output()[-3000:]
    run_command(cmd, tmp_path, bag_dir, ros, d)


def test_doc_graph_launch_stops_on_ctrl_c(doc_graph):
    ros, d, proc = doc_graph
    assert proc.popen.poll() is None, proc.output()[-3000:]
    rc = proc.stop(timeout=60)
    out = proc.output()
    assert rc == 0 and not died(out), (f'{GRAPH.where}: `{GRAPH.text}` after Ctrl-C: exit '
                                       f'{rc}, {died(out)[:6]}')
    assert not proc.left_running()
