# SPDX-License-Identifier: Apache-2.0
"""How a node process stops on signals, as a terminal and ``ros2 launch`` send them (issue 13).

A Ctrl-C in the terminal running ``ros2 launch`` sends SIGINT to every process of the group,
and launch then forwards its own SIGINT to each node, a moment later. Launch escalates to
SIGTERM ``sigterm_timeout`` (5 s) after its SIGINT and to SIGKILL after as much again. The
contract (tensegrity_mpc.ros.process._SignalStop): SIGINT is idempotent; the first SIGINT or
SIGTERM stops the node cleanly with exit 0; a SIGTERM during the teardown ends a hung process
at once; the teardown is bounded in any case.
"""

import os
from pathlib import Path
import signal
import subprocess
import sys
import textwrap
import time

from graph_probe import fresh_domain_id
import pytest

pytestmark = [pytest.mark.graph]

# A node whose destroy_node hangs (a stuck driver): a test stand-in for the worst teardown.
HUNG = textwrap.dedent("""
    import sys, time
    from rclpy.node import Node
    from tensegrity_mpc.ros import process as ros_proc

    class Hung(Node):
        def __init__(self):
            super().__init__('hung')
            self.create_timer(0.05, self._tick)
            self._said = False

        def _tick(self):
            if not self._said:
                print('spinning', flush=True)
                self._said = True

        def destroy_node(self):
            print('teardown', flush=True)
            time.sleep(float(sys.argv[1]))
            print('teardown done', flush=True)
            super().destroy_node()

    raise SystemExit(ros_proc.run_node(Hung, sys.argv))
""")


def _env(**extra: str) -> dict[str, str]:
    env = dict(os.environ, ROS_DOMAIN_ID=str(fresh_domain_id()),
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST', PYTHONUNBUFFERED='1')
    env.update(extra)
    return env


def _start(cmd: list[str], env: dict[str, str], cwd: Path) -> subprocess.Popen:
    # its own process group, as a terminal's foreground job
    return subprocess.Popen(cmd, env=env, cwd=cwd, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)


def _wait_line(proc: subprocess.Popen, text: str, timeout: float) -> list[str]:
    lines = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        if text in line:
            return lines
    proc.kill()
    raise AssertionError(f'no {text!r} within {timeout} s:\n' + ''.join(lines))


def _finish(proc: subprocess.Popen, timeout: float) -> str:
    try:
        out, _ = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate()
        raise AssertionError(f'still running after {timeout} s:\n{out}') from None
    return out


def _ctrl_c_when_spinning(proc: subprocess.Popen, timeout: float) -> tuple[str, float]:
    """Wait for 'spinning', Ctrl-C the group; return the output and the seconds it took."""
    _wait_line(proc, 'spinning', 60.0)
    t0 = time.monotonic()
    os.killpg(proc.pid, signal.SIGINT)
    out = _finish(proc, timeout)
    return out, time.monotonic() - t0


def _ctrl_c_as_a_terminal_under_launch(proc: subprocess.Popen, gap: float) -> None:
    os.killpg(proc.pid, signal.SIGINT)       # the terminal: the whole group
    time.sleep(gap)
    os.kill(proc.pid, signal.SIGINT)         # launch forwards its own SIGINT


def _more_sigints(proc: subprocess.Popen, every: float, n: int) -> None:
    # launch's forwarded SIGINT comes at some moment of the teardown: try several
    for _ in range(n):
        time.sleep(every)
        if proc.poll() is not None:
            return
        try:
            os.kill(proc.pid, signal.SIGINT)
        except ProcessLookupError:
            return


@pytest.mark.parametrize('gap', [0.0, 0.03])
def test_hw_interface_survives_a_second_sigint_during_its_teardown(tmp_path, gap):
    # Before: the second SIGINT raised KeyboardInterrupt inside destroy_node (exit -2 or 1,
    # the drives not quick-stopped, the bus not closed).
    channel = f'sig_{os.getpid()}_{int(gap * 100)}'
    proc = _start([sys.executable, '-m', 'tensegrity_hw.hw_interface', '--ros-args',
                   '-p', 'autostart:=true', '-p', f'channel:={channel}'], _env(), tmp_path)
    before = _wait_line(proc, 'active: drives enabled', 60.0)
    time.sleep(0.5)
    _ctrl_c_as_a_terminal_under_launch(proc, gap)
    _more_sigints(proc, 0.03, 20)
    out = ''.join(before) + _finish(proc, 20.0)
    assert proc.returncode == 0, out
    for bad in ('Traceback', 'KeyboardInterrupt', 'Fatal Python error', 'teardown error'):
        assert bad not in out, out


def test_recorder_survives_a_second_sigint_and_closes_its_bag(tmp_path):
    bag = tmp_path / 'bag'
    proc = _start([sys.executable, '-m', 'tensegrity_mpc.nodes.recorder', '--ros-args',
                   '-p', f'output:={bag}'], _env(), tmp_path)
    before = _wait_line(proc, 'recording', 60.0)
    time.sleep(0.3)
    _ctrl_c_as_a_terminal_under_launch(proc, 0.05)
    out = ''.join(before) + _finish(proc, 20.0)
    assert proc.returncode == 0, out
    assert 'Traceback' not in out and 'KeyboardInterrupt' not in out, out
    assert 'closed' in out and (bag / 'metadata.yaml').is_file(), out


def test_repeated_sigint_does_not_cut_a_teardown_short(tmp_path):
    proc = _start([sys.executable, '-c', HUNG, '1.5'], _env(), tmp_path)
    _wait_line(proc, 'spinning', 60.0)
    os.killpg(proc.pid, signal.SIGINT)
    _wait_line(proc, 'teardown', 10.0)
    for _ in range(3):
        os.killpg(proc.pid, signal.SIGINT)
        time.sleep(0.1)
    out = _finish(proc, 20.0)
    assert proc.returncode == 0, out
    assert 'teardown done' in out and 'KeyboardInterrupt' not in out, out


def test_sigterm_ends_a_hung_teardown_at_once(tmp_path):
    # launch's escalation: SIGINT, then SIGTERM after sigterm_timeout
    proc = _start([sys.executable, '-c', HUNG, '60'], _env(), tmp_path)
    _wait_line(proc, 'spinning', 60.0)
    os.killpg(proc.pid, signal.SIGINT)
    _wait_line(proc, 'teardown', 10.0)
    time.sleep(0.3)
    assert proc.poll() is None
    t0 = time.monotonic()
    os.kill(proc.pid, signal.SIGTERM)
    out = _finish(proc, 5.0)
    assert time.monotonic() - t0 < 2.0
    assert proc.returncode == -signal.SIGTERM, out
    assert 'SIGTERM during teardown' in out, out


def test_sigterm_alone_is_a_clean_stop(tmp_path):
    proc = _start([sys.executable, '-c', HUNG, '0.2'], _env(), tmp_path)
    _wait_line(proc, 'spinning', 60.0)
    os.kill(proc.pid, signal.SIGTERM)
    out = _finish(proc, 20.0)
    assert proc.returncode == 0, out
    assert 'teardown done' in out, out


def test_a_hung_teardown_is_bounded(tmp_path):
    proc = _start([sys.executable, '-c', HUNG, '60'],
                  _env(TENSEGRITY_TEARDOWN_TIMEOUT='1.0'), tmp_path)
    out, took = _ctrl_c_when_spinning(proc, 15.0)
    assert 0.9 < took < 10.0
    assert proc.returncode == 1, out
    assert 'teardown did not finish within 1 s' in out, out


# A teardown stuck in a C call that holds the GIL (a DDS destructor, a driver's ioctl):
# libc sleep() through ctypes.PyDLL, which keeps the GIL. Or an interpreter exit that waits
# for a non-daemon thread left behind. Or a native library that crashes after the teardown,
# in the interpreter's exit (hw_interface's SIGSEGV on one Ctrl-C: no traceback although
# faulthandler was on, so after its finalisation): an atexit handler stands in for the
# static destructors.
STUCK = textwrap.dedent("""
    import atexit, ctypes, sys, threading, time
    from rclpy.node import Node
    from tensegrity_mpc.ros import process as ros_proc

    class Stuck(Node):
        def __init__(self):
            super().__init__('stuck')
            self.create_timer(0.05, lambda: print('spinning', flush=True))

        def destroy_node(self):
            if sys.argv[1] == 'gil':
                print('teardown holds the GIL', flush=True)
                ctypes.PyDLL(None).sleep(60)
            elif sys.argv[1] == 'exit':
                threading.Thread(target=time.sleep, args=(60,), name='left-behind').start()
            print('teardown done', flush=True)
            super().destroy_node()

    if sys.argv[1] == 'crash_at_exit':
        atexit.register(ctypes.string_at, 0)

    raise SystemExit(ros_proc.run_node(Stuck, sys.argv))
""")


def test_a_teardown_stuck_without_the_gil_is_bounded_and_says_where(tmp_path):
    # Before: the Python watchdog could not run without the GIL (the process hung until
    # SIGKILL).
    proc = _start([sys.executable, '-c', STUCK, 'gil'],
                  _env(TENSEGRITY_TEARDOWN_TIMEOUT='1.0'), tmp_path)
    out, took = _ctrl_c_when_spinning(proc, 15.0)
    assert took < 10.0, out
    assert proc.returncode == 1, out
    # faulthandler's dump names the thread and the frame that hung
    assert 'Timeout (0:00:02)!' in out, out
    assert 'in destroy_node' in out, out


def test_a_thread_left_behind_does_not_hold_the_exit(tmp_path):
    # Before: the interpreter's exit joined it (a stand-in node of a launch test hung there
    # once in CI: ros2 launch waited 180 s), until the teardown guard's dump ended it, exit 1.
    proc = _start([sys.executable, '-c', STUCK, 'exit'],
                  _env(TENSEGRITY_TEARDOWN_TIMEOUT='5.0'), tmp_path)
    out, took = _ctrl_c_when_spinning(proc, 15.0)
    assert took < 4.0, out
    assert proc.returncode == 0, out
    assert 'Timeout (' not in out, out


def test_a_crash_in_the_interpreters_exit_cannot_follow_a_clean_stop(tmp_path):
    proc = _start([sys.executable, '-c', STUCK, 'crash_at_exit'], _env(), tmp_path)
    out, _ = _ctrl_c_when_spinning(proc, 15.0)
    assert proc.returncode == 0, out
    assert 'teardown done' in out and 'Fatal Python error' not in out, out


SLOW_START = textwrap.dedent("""
    import sys, time
    from rclpy.node import Node
    from tensegrity_mpc.ros import process as ros_proc

    class SlowStart(Node):
        def __init__(self):
            super().__init__('slow_start')
            time.sleep(2.5)       # a start that hangs for a while (DDS, a driver)
            self.create_timer(0.05, lambda: print('spinning', flush=True))

    raise SystemExit(ros_proc.run_node(SlowStart, sys.argv))
""")


def test_a_start_that_hangs_says_where_and_runs_on(tmp_path):
    proc = _start([sys.executable, '-c', SLOW_START],
                  _env(TENSEGRITY_STARTUP_DUMP='1.0'), tmp_path)
    lines = _wait_line(proc, 'spinning', 60.0)
    os.killpg(proc.pid, signal.SIGINT)
    out = ''.join(lines) + _finish(proc, 15.0)
    assert proc.returncode == 0, out
    assert 'Timeout (0:00:01)!' in out and 'in __init__' in out, out
    # nothing dumps once it runs (the spin is not a hang)
    assert out.count('Timeout (') == 1, out


# A crash in C (rclpy, the DDS, a driver) on the cycle thread of a node, as hw_interface's
# SIGSEGV on one Ctrl-C of a fresh-clone suite (exit -11, nothing else in the launch log).
CRASH = textwrap.dedent("""
    import ctypes, threading, time
    from rclpy.node import Node
    from tensegrity_mpc.ros import process as ros_proc

    def cycle_that_crashes():
        time.sleep(0.3)
        ctypes.string_at(0)

    class Crashes(Node):
        def __init__(self):
            super().__init__('crashes')
            threading.Thread(target=cycle_that_crashes, name='rig-cycle', daemon=True).start()
            self.create_timer(0.05, lambda: print('spinning', flush=True))

    raise SystemExit(ros_proc.run_node(Crashes, []))
""")


def test_a_node_that_crashes_in_c_says_which_thread_was_where(tmp_path):
    proc = _start([sys.executable, '-c', CRASH], _env(), tmp_path)
    out = _finish(proc, 60.0)
    assert proc.returncode == -signal.SIGSEGV, out
    assert 'Fatal Python error: Segmentation fault' in out, out
    assert 'in cycle_that_crashes' in out, out
    assert 'Current thread' in out and 'Thread 0x' in out, out     # the other threads too
