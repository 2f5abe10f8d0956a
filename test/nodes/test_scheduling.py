# SPDX-License-Identifier: Apache-2.0
"""Real-time scheduling of the control-path nodes (ros.process.raise_priority, issue 18).

Nothing here changes the test process's scheduling: os.sched_setscheduler and mlockall are
replaced by recorders.
"""

import os

import pytest

from tensegrity_mpc.ros import process as proc


@pytest.fixture
def sched(monkeypatch):
    calls = []
    monkeypatch.setattr(os, 'sched_setscheduler',
                        lambda pid, policy, param: calls.append(('fifo', param.sched_priority)))
    monkeypatch.setattr(proc, '_mlockall', lambda: calls.append(('mlock',)))
    monkeypatch.setattr(proc, 'SCHEDULING', dict(proc.SCHEDULING, policy='SCHED_OTHER',
                                               priority=0, memory_locked=False, refused=''))
    return calls


@pytest.mark.parametrize('node', sorted(proc.RT_NODES))
def test_control_path_nodes_ask_for_sched_fifo_and_lock_memory_by_default(sched, node, capfd):
    expected = f'SCHED_FIFO {proc.DEFAULT_RT_PRIORITY}, memory locked'
    assert proc.raise_priority({}, [node]) == expected
    assert sched == [('fifo', proc.DEFAULT_RT_PRIORITY), ('mlock',)]
    assert proc.scheduling_status()['scheduling'] == 'SCHED_FIFO'
    assert capfd.readouterr().err.count('\n') == 1


@pytest.mark.parametrize('env, want', [
    ({'TENSEGRITY_RT_PRIORITY': '20'}, [('fifo', 20), ('mlock',)]),
    ({'TENSEGRITY_RT_PRIORITY': '20', 'TENSEGRITY_MLOCK': '0'}, [('fifo', 20)]),
    ({'TENSEGRITY_RT_PRIORITY': '0'}, []),
    ({'TENSEGRITY_RT_PRIORITY': 'off'}, []),
    ({'TENSEGRITY_RT_PRIORITY': ''}, []),
])
def test_the_priority_is_configurable_and_can_be_turned_off(sched, env, want):
    proc.raise_priority(env, ['mpc_controller'])
    assert sched == want


def test_the_experiment_runs_real_time_below_the_loop(sched):
    proc.raise_priority({}, ['experiment'])
    proc.raise_priority({'TENSEGRITY_RT_PRIORITY': '30'}, ['experiment'])
    proc.raise_priority({'TENSEGRITY_RT_PRIORITY': 'off'}, ['experiment'])
    below = proc.DEFAULT_RT_PRIORITY - proc.OBSERVER_BELOW
    assert [c for c in sched if c[0] == 'fifo'] == [('fifo', below), ('fifo', 20)]


def test_other_processes_keep_normal_scheduling_unless_asked(sched):
    assert proc.raise_priority({}, ['recorder']) == ''
    assert proc.raise_priority({}, []) == ''
    assert sched == []
    proc.raise_priority({'TENSEGRITY_RT_PRIORITY': '10'}, ['recorder'])
    assert sched[0] == ('fifo', 10)


def test_a_refusal_is_one_clear_line_and_the_node_runs_on(monkeypatch, sched, capfd):
    def refuse(*_):
        raise PermissionError(1, 'Operation not permitted')
    monkeypatch.setattr(os, 'sched_setscheduler', refuse)
    assert proc.raise_priority({}, ['tension_loop']) == ''
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1
    assert 'real-time scheduling refused' in err[0] and 'limits.conf' in err[0]
    assert 'Operation not permitted' in err[0]
    st = proc.scheduling_status()
    assert st['scheduling'] == 'SCHED_OTHER' and 'SCHED_FIFO 50' in st['scheduling_refused']
    assert sched == []             # no memory lock without the real-time priority


def test_a_bad_priority_is_refused_with_its_value(sched, capfd):
    proc.raise_priority({'TENSEGRITY_RT_PRIORITY': '200'}, ['plant_sim'])
    assert sched == []
    assert "'200'" in capfd.readouterr().err


def test_mlockall_is_not_attempted_under_a_finite_memlock_limit(monkeypatch):
    import resource
    monkeypatch.setattr(os, 'geteuid', lambda: 1000)
    monkeypatch.setattr(resource, 'getrlimit', lambda _: (8 << 20, 8 << 20))
    with pytest.raises(OSError, match='RLIMIT_MEMLOCK is 8192 KiB'):
        proc._mlockall()


def _in_a_fifo_thread(body, priority=2):
    """Run body() in a thread of its own at SCHED_FIFO; skip where that is not allowed."""
    import threading
    out = {}

    def run():
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        except PermissionError as exc:
            out['skip'] = str(exc)
            return
        try:
            out['result'] = body()
        except BaseException as exc:  # noqa: BLE001 - re-raised in the test's thread
            out['error'] = exc
        out['after'] = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))

    t = threading.Thread(target=run)
    t.start()
    t.join(10.0)
    if 'skip' in out:
        pytest.skip(f'SCHED_FIFO not allowed here: {out["skip"]}')
    if 'error' in out:
        raise out['error']
    return out


def _policy():
    return os.sched_getscheduler(0), os.sched_getparam(0).sched_priority


def test_work_off_the_path_runs_one_fifo_level_below_and_the_thread_returns():
    off = proc.OffThePath()
    seen = []
    out = _in_a_fifo_thread(lambda: [off(lambda: seen.append(_policy())) for _ in range(3)]
                            and off(lambda: 42), priority=10)
    assert seen == [(os.SCHED_FIFO, 9)] * 3
    assert out['result'] == 42 and out['after'] == (os.SCHED_FIFO, 10) and off.refused == ''


def test_at_the_lowest_fifo_level_or_normal_priority_the_work_runs_as_it_is(monkeypatch):
    seen = []
    out = _in_a_fifo_thread(lambda: proc.OffThePath()(lambda: seen.append(_policy())),
                            priority=1)
    assert seen == [(os.SCHED_FIFO, 1)] and out['after'] == (os.SCHED_FIFO, 1)
    calls = []
    monkeypatch.setattr(os, 'sched_getscheduler', lambda pid: os.SCHED_OTHER)
    monkeypatch.setattr(os, 'sched_setscheduler', lambda *a: calls.append(a))
    assert proc.OffThePath()(lambda: 'done') == 'done'
    assert calls == []


def test_a_refused_return_is_reported_and_the_work_still_runs(monkeypatch):
    off = proc.OffThePath()
    real = os.sched_setscheduler

    def refuse_raising(pid, policy, param):
        if param.sched_priority >= 10:
            raise PermissionError(1, 'Operation not permitted')
        return real(pid, policy, param)

    def body():
        monkeypatch.setattr(os, 'sched_setscheduler', refuse_raising)
        try:
            return [off(lambda: 1), off(lambda: 2), _policy()]
        finally:
            monkeypatch.setattr(os, 'sched_setscheduler', real)

    out = _in_a_fifo_thread(body, priority=10)
    assert out['result'] == [1, 2, (os.SCHED_FIFO, 9)]     # one level below, runs on
    assert 'back to SCHED_FIFO 10 refused' in off.refused and 'not permitted' in off.refused
