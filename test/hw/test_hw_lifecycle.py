# SPDX-License-Identifier: Apache-2.0
"""hw_interface transitions and services as ``ros2 lifecycle`` / ``ros2 service`` drive them.

In-process (own rclpy Context) against the emulated devices, through the lifecycle services
(``lifecycle_msgs/ChangeState``, ``GetState``) and the Trigger services (issue 13):

* a failing transition never leaves a half state: both drives in FAULT still deactivate
  (FAULT is as stopped as SWITCH ON DISABLED), and a deactivate that cannot reach a stopped
  state goes through on_error to unconfigured, from where configure works again;
* ``tare`` is refused unless the rig is inactive with unloaded cables, with the reason;
* replies name their service once; the rig's Python log lines come out through ROS logging.
"""

import logging
import math
import threading
import time
import uuid

from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from std_srvs.srv import Trigger

from tensegrity_hw.cia402 import State
from tensegrity_hw.hw_interface import HwInterface
from tensegrity_hw.rig import Phase


class _Graph:
    def __init__(self, **params):
        self.ctx = rclpy.context.Context()
        rclpy.init(context=self.ctx)
        overrides = [Parameter('channel', value=f'lc-{uuid.uuid4().hex[:8]}')]
        overrides += [Parameter(k, value=v) for k, v in params.items()]
        self.node = HwInterface(context=self.ctx, parameter_overrides=overrides)
        self.probe = rclpy.create_node('lc_probe', context=self.ctx)
        self.change = self.probe.create_client(ChangeState, '/hw_interface/change_state')
        self.get = self.probe.create_client(GetState, '/hw_interface/get_state')
        self.ex = SingleThreadedExecutor(context=self.ctx)
        self.ex.add_node(self.node)
        self.ex.add_node(self.probe)
        self.thread = threading.Thread(target=self.ex.spin, daemon=True)
        self.thread.start()

    def _wait(self, fut, timeout=10.0):
        end = time.monotonic() + timeout
        while not fut.done() and time.monotonic() < end:
            time.sleep(0.01)
        assert fut.done(), 'no reply'
        return fut.result()

    def transition(self, tid):
        assert self.change.wait_for_service(timeout_sec=5.0)
        return self._wait(self.change.call_async(ChangeState.Request(
            transition=Transition(id=tid)))).success

    def state(self):
        assert self.get.wait_for_service(timeout_sec=5.0)
        return self._wait(self.get.call_async(GetState.Request())).current_state.label

    def trigger(self, name):
        cli = self.probe.create_client(Trigger, f'/hw_interface/{name}')
        assert cli.wait_for_service(timeout_sec=5.0)
        res = self._wait(cli.call_async(Trigger.Request()))
        self.probe.destroy_client(cli)
        return res

    def close(self):
        self.ex.shutdown()
        self.thread.join(2.0)
        self.node.destroy_node()
        self.probe.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


@pytest.fixture
def graph():
    g = _Graph()
    yield g
    g.close()


def _active(g):
    assert g.transition(Transition.TRANSITION_CONFIGURE)
    assert g.transition(Transition.TRANSITION_ACTIVATE)
    assert g.state() == 'active'


def _wait_for(pred, timeout=2.0):
    end = time.monotonic() + timeout
    while not pred() and time.monotonic() < end:
        time.sleep(0.005)
    return pred()


def test_deactivate_with_both_drives_in_fault_reaches_inactive_and_back(graph):
    # Before: deactivate timed out waiting for QUICK STOP, the rig was marked inactive, the
    # lifecycle stayed active; then only shutdown worked.
    g = graph
    _active(g)
    for d in g.node._emu.drives:
        d.inject_fault(0x8130)          # heartbeat consumer: what a stalled PC causes
    assert _wait_for(lambda: g.node._rig._last.states == (State.FAULT, State.FAULT))
    assert g.transition(Transition.TRANSITION_DEACTIVATE)
    assert g.state() == 'inactive' and g.node._rig.phase is Phase.INACTIVE
    # a way on: activate resets the faults and enables again ...
    assert g.transition(Transition.TRANSITION_ACTIVATE)
    assert g.state() == 'active'
    assert g.node._rig._last.states == (State.OPERATION_ENABLED, State.OPERATION_ENABLED)
    # ... and a way out: deactivate, cleanup
    assert g.transition(Transition.TRANSITION_DEACTIVATE)
    assert g.transition(Transition.TRANSITION_CLEANUP)
    assert g.state() == 'unconfigured' and g.node._rig is None


def test_a_deactivate_that_cannot_stop_the_drives_goes_through_on_error(graph):
    g = graph
    _active(g)
    g.node._emu.drives[1].go_silent()   # no answer: the drive's state cannot be known
    assert not g.transition(Transition.TRANSITION_DEACTIVATE)
    assert g.state() == 'unconfigured'      # on_error: quick stop, bus closed
    assert g.node._rig is None and g.node._bus is None
    res = g.trigger('recover')
    assert not res.success and res.message == 'recover: not configured'


def test_tare_is_refused_on_an_active_tensioned_rig(graph):
    g = graph
    _active(g)
    offsets = list(g.node._rig.sensors._cells)
    res = g.trigger('tare')
    assert not res.success
    assert res.message.startswith('tare: refused: rig is active'), res.message
    assert list(g.node._rig.sensors._cells) == offsets          # nothing changed
    assert g.node._rig.safety.trip is None
    # inactive, drives disabled, but the cables still carry ~6 N (brake): refused too
    assert g.transition(Transition.TRANSITION_DEACTIVATE)
    res = g.trigger('tare')
    assert not res.success and 'not below the slack threshold 1 N' in res.message, res.message
    assert 'cable 1 reads' in res.message and list(g.node._rig.sensors._cells) == offsets


def test_tare_is_accepted_on_an_inactive_rig_with_unloaded_cables(graph):
    g = graph
    _active(g)
    assert g.transition(Transition.TRANSITION_DEACTIVATE)
    # the operator unloads the cables: the plant's tension goes to ~0 (emulated cells read
    # the plant's tension plus the board's noise)
    plant = g.node._emu.plant
    target = [float(v) - 0.05 for v in plant.true_state[:2]]    # 5 cm of slack each

    def unloaded():
        s = plant._s        # the plant steps on the emulator's thread: set it until it holds
        s[0], s[1] = target
        return max(abs(t) for t in g.node._rig._last.tau) < 0.5
    assert _wait_for(unloaded, 3.0), g.node._rig._last.tau
    res = g.trigger('tare')
    assert res.success, res.message
    assert res.message.startswith('tare: done, offsets '), res.message
    assert all(math.isfinite(c.offset) for c in g.node._rig.sensors._cells)


def test_service_replies_name_their_service_once(graph):
    g = graph
    res = g.trigger('enable')
    assert res.message == 'enable: not configured'
    assert g.transition(Transition.TRANSITION_CONFIGURE)
    res = g.trigger('enable')
    assert not res.success and res.message == 'enable: rig is configured, not active', \
        res.message
    res = g.trigger('init')
    assert not res.success and res.message == 'init: rig is configured, not active', \
        res.message
    assert g.transition(Transition.TRANSITION_ACTIVATE)
    res = g.trigger('halt')
    assert res.success and res.message == 'halt: done', res.message
    res = g.trigger('init')
    assert res.success and res.message == 'init: done', res.message


def test_rig_log_lines_go_through_the_ros_logger(graph, capfd):
    logging.getLogger('tensegrity_hw.rig').error('safety trip: %s: %s', 'test', 'detail')
    time.sleep(0.1)
    err = capfd.readouterr().err
    lines = [x for x in err.splitlines() if 'safety trip: test: detail' in x]
    assert lines == ['[ERROR] ' + lines[0][len('[ERROR] '):]], err      # once, ROS format
    assert lines[0].endswith('] [hw_interface]: safety trip: test: detail'), lines
