# SPDX-License-Identifier: Apache-2.0
"""Install-mode layer helpers: the package as a ROS user gets it (colcon, real ``ros2``).

One session fixture copies the checkout (without .venv/, runs/, build/, install/, log/, .git)
into ``<tmp>/src/tensegrity_mpc`` and runs ``colcon build`` there. Tests then drive it only
through ``bash -c '. install/setup.bash && ros2 ...'`` with the ``ros2`` found on PATH (a ROS 2
Jazzy install, or ``~/.cache/ros2-client``); without one they skip and say why.

Every ROS process gets ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` and a ``ROS_DOMAIN_ID`` of
its own from ``TENSEGRITY_TEST_DOMAINS`` (graph_probe.fresh_domain_id); the ros2 daemon of
each domain is stopped (``ros2 daemon stop``) when the test that used it ends.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import os
from pathlib import Path
import re
import shlex
import shutil
import signal
import subprocess
import time

import pytest

ROOT = Path(__file__).resolve().parents[2]
PKG = 'tensegrity_mpc'
# as ros2-client's bin/fg: own process group, SIGINT at default (a terminal's job)
FG = Path.home() / '.cache' / 'ros2-client' / 'bin' / 'fg'
COPY_IGNORE = shutil.ignore_patterns('.venv', '.git', 'runs', 'build', 'install', 'log',
                                     '__pycache__', '*.egg-info', '.pytest_cache',
                                     '.ruff_cache')


def runtime_requirements() -> list[str]:
    """requirements.txt's non-ROS runtime lines (before '# build, test and tooling')."""
    out = []
    for line in (ROOT / 'requirements.txt').read_text().splitlines():
        if line.startswith('# build'):
            break
        line = line.split('#', 1)[0].strip()
        if line and not line.startswith('ros-'):
            out.append(line)
    return out


def _interpreter(script: str) -> str | None:
    """Return the Python that runs a console script (its shebang), or None."""
    with open(script, 'rb') as f:
        first = f.readline().decode(errors='replace').strip()
    if not first.startswith('#!'):
        return None
    parts = shlex.split(first[2:])
    if parts and os.path.basename(parts[0]) == 'env':
        parts = parts[1:]
    return shutil.which(parts[0]) if parts else None


def ensure_runtime_deps(python: str) -> None:
    """Install requirements.txt's runtime lines into the ROS Python if some are missing.

    That is what README tells a ROS user (``pip install`` into the Python the ``ros2`` CLI
    runs on); done only in a virtual environment (ros2-client's venv), never into a system
    Python: there the test skips with the missing names.
    """
    names = [re.split(r'[<>=!~\[ ]', r, maxsplit=1)[0] for r in runtime_requirements()]
    probe = ('import importlib.metadata as m, sys\n'
             'miss = []\n'
             'for n in sys.argv[1:]:\n'
             '    try: m.version(n)\n'
             '    except m.PackageNotFoundError: miss.append(n)\n'
             'print(" ".join(miss))\n')
    missing = subprocess.run([python, '-c', probe, *names], capture_output=True, text=True,
                             timeout=60).stdout.split()
    if not missing:
        return
    in_venv = subprocess.run([python, '-c', 'import sys; print(sys.prefix != sys.base_prefix)'],
                             capture_output=True, text=True, timeout=60).stdout.strip()
    if in_venv != 'True':
        pytest.skip(f'the ROS Python {python} lacks {missing}: pip install them (README)')
    proc = subprocess.run([python, '-m', 'pip', 'install', '--quiet', *runtime_requirements()],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f'pip install into {python} failed:\n{proc.stderr[-3000:]}'


@dataclass
class Proc:
    """A long-running command started as from a terminal (its own process group)."""

    popen: subprocess.Popen
    log: Path
    cmd: str
    rc: int | None = None

    @property
    def pgid(self) -> int:
        return self.popen.pid

    def output(self) -> str:
        return self.log.read_text(errors='replace')

    def wait_for(self, pattern: str, timeout: float,
                 fail: str = r'process has died') -> re.Match:
        """Wait until the output matches ``pattern`` (regex).

        Fail if the command exits, prints ``fail`` (ros2 launch: a node died) or times out.
        """
        deadline = time.monotonic() + timeout
        rx, bad = re.compile(pattern, re.M), re.compile(fail, re.M)
        while True:
            out = self.output()
            m = rx.search(out)
            if m:
                return m
            if self.popen.poll() is not None or bad.search(out):
                raise AssertionError(f'{self.cmd!r} exited {self.popen.returncode} before '
                                     f'{pattern!r}:\n{self.output()[-4000:]}')
            if time.monotonic() > deadline:
                raise AssertionError(f'{self.cmd!r}: no {pattern!r} after {timeout} s:\n'
                                     f'{self.output()[-4000:]}')
            time.sleep(0.1)

    def ctrl_c(self) -> None:
        """SIGINT to the whole process group, as a terminal sends on Ctrl-C."""
        try:
            os.killpg(self.pgid, signal.SIGINT)
        except ProcessLookupError:
            pass

    def wait(self, timeout: float) -> int:
        try:
            self.rc = self.popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(f'{self.cmd!r} still running {timeout} s after Ctrl-C:\n'
                                 f'{self.output()[-4000:]}') from None
        return self.rc

    def stop(self, timeout: float = 30.0) -> int:
        """Ctrl-C, then wait for the command to exit; return its exit code."""
        self.ctrl_c()
        return self.wait(timeout)

    def left_running(self) -> list[str]:
        """Return the processes still in the command's process group (after it exited)."""
        return group_members(self.pgid)

    def stop_or_kill(self, timeout: float = 20.0) -> None:
        """Teardown: Ctrl-C if still running (DDS shared memory released), then SIGKILL."""
        if self.popen.poll() is None:
            self.ctrl_c()
            try:
                self.popen.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                pass
        if self.popen.poll() is None or group_members(self.pgid):
            self.kill()

    def kill(self) -> None:
        try:
            os.killpg(self.pgid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        try:
            self.popen.wait(timeout=10)
        except subprocess.TimeoutExpired:
            pass


def group_members(pgid: int) -> list[str]:
    """Command lines of the live processes in process group ``pgid``."""
    found = []
    for d in Path('/proc').iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / 'stat').read_text()
            fields = stat[stat.rindex(')') + 2:].split()
            if fields[0] != 'Z' and int(fields[2]) == pgid:
                found.append((d / 'cmdline').read_bytes().replace(b'\0', b' ').decode())
        except (OSError, ValueError, IndexError):
            continue
    return found


@dataclass
class RosInstall:
    """A colcon workspace with the package built, and the ``ros2`` CLI that drives it."""

    ws: Path
    ros2: str
    tmp: Path
    daemons: set = field(default_factory=set)

    @property
    def setup(self) -> Path:
        return self.ws / 'install' / 'setup.bash'

    @property
    def share(self) -> Path:
        return self.ws / 'install' / PKG / 'share' / PKG

    def env(self, domain: int) -> dict:
        env = dict(os.environ, ROS_DOMAIN_ID=str(domain),
                   ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', PYTHONUNBUFFERED='1')
        env.pop('PYTHONPATH', None)
        return env

    def _script(self, cmd: str) -> str:
        return f'. {shlex.quote(str(self.setup))} && {cmd}'

    def run(self, cmd: str, domain: int, *, cwd: Path | None = None,
            timeout: float = 90.0, retries: int = 2) -> subprocess.CompletedProcess:
        """Run ``cmd`` in bash with the workspace sourced; stdout and stderr merged.

        A verb that answers ``Node not found`` is run again (up to ``retries`` times, 1 s
        apart): the daemon's view of the graph is eventually consistent (``ros2 node list``
        right after a node started, or a fresh daemon, can miss it), so a user who sees it
        retries too.
        """
        self.daemons.add(domain)
        for attempt in range(retries + 1):
            try:
                proc = subprocess.run(['bash', '-c', self._script(cmd)], env=self.env(domain),
                                      cwd=cwd or self.ws, stdout=subprocess.PIPE,
                                      stderr=subprocess.STDOUT, text=True, timeout=timeout)
            except subprocess.TimeoutExpired as e:
                out = e.output.decode(errors='replace') if isinstance(e.output, bytes) \
                    else e.output
                raise AssertionError(f'{cmd!r} did not finish in {timeout} s:\n{out}') \
                    from None
            if 'Node not found' not in proc.stdout or attempt == retries:
                return proc
            time.sleep(1.0)
        raise AssertionError('unreachable')

    def start(self, cmd: str, domain: int, log: Path, *, cwd: Path | None = None) -> Proc:
        """Start ``cmd`` as a terminal's foreground job (own process group, SIGINT default)."""
        self.daemons.add(domain)
        return start_fg(['bash', '-c', self._script(f'exec {cmd}')], self.env(domain), log,
                        cwd or self.ws, cmd)

    def nodes(self, domain: int) -> list[str]:
        """``ros2 node list`` (through the domain's daemon, as a user runs it)."""
        out = self.run('ros2 node list', domain, timeout=60).stdout
        return sorted(line.strip() for line in out.splitlines() if line.startswith('/'))

    def wait_nodes(self, domain: int, names: set[str], timeout: float = 60.0) -> list[str]:
        deadline = time.monotonic() + timeout
        while True:
            have = self.nodes(domain)
            if names <= set(have):
                return have
            if time.monotonic() > deadline:
                raise AssertionError(f'ros2 node list: {have}, expected {sorted(names)}')
            time.sleep(0.5)

    def stop_daemon(self, domain: int) -> None:
        """``ros2 daemon stop`` in ``domain`` (if a command here may have started one)."""
        if domain in self.daemons:
            subprocess.run(['bash', '-c', 'ros2 daemon stop'], env=self.env(domain),
                           capture_output=True, timeout=60)
            self.daemons.discard(domain)


def start_fg(argv: list[str], env: dict, log: Path, cwd: Path, label: str) -> Proc:
    """Start argv as a terminal's foreground job: ``fg`` when there is one, else the same."""
    f = open(log, 'w')
    try:
        if FG.is_file():
            popen = subprocess.Popen([str(FG), *argv], env=env, cwd=cwd, stdout=f,
                                     stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        else:
            def reset():
                os.setsid()
                signal.signal(signal.SIGINT, signal.SIG_DFL)
            popen = subprocess.Popen(argv, env=env, cwd=cwd, stdout=f,
                                     stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                     preexec_fn=reset)
    finally:
        f.close()
    return Proc(popen, log, label)


def died(output: str) -> list[str]:
    """ros2 launch's lines about a node that did not end cleanly, and Python crash lines."""
    bad = re.compile(r'process has died|Traceback \(most recent call last\)|Fatal Python error'
                     r'|KeyboardInterrupt|Segmentation fault|core dumped')
    return [line for line in output.splitlines() if bad.search(line)]
