# SPDX-License-Identifier: Apache-2.0
"""Node logic in one process, callbacks called directly (no spinning, no other processes)."""

import math

import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.parameter import Parameter

from tensegrity_mpc.ros import messages as msgs


@pytest.fixture
def ctx():
    c = Context()
    rclpy.init(context=c, args=['--ros-args', '-r', '__ns:=/inprocess_test'])
    yield c
    rclpy.try_shutdown(context=c)


def _js(t, tau=(6.0, 6.0)):
    return msgs.joint_state_msg(t, math.pi / 2, [0.0, 0.0], 0.0, [0.0, 0.0], tau)


def test_plant_sim_holds_a_command_then_its_watchdog_stops_the_motors(ctx):
    from tensegrity_sim.plant_sim import PlantSim
    node = PlantSim(context=ctx)
    try:
        node._on_command(msgs.array_msg([1.0, -1.0]))
        assert np.array_equal(node._applied_command(), [1.0, -1.0])
        held = [node._applied_command().tolist() for _ in range(node._watchdog_cycles - 1)]
        assert held == [[1.0, -1.0]] * (node._watchdog_cycles - 1)
        assert np.array_equal(node._applied_command(), [0.0, 0.0])
        assert node._watchdog_tripped and node._watchdog_trips == 1
        node._on_command(msgs.array_msg([0.5, 0.5]))
        assert np.array_equal(node._applied_command(), [0.5, 0.5])
        assert not node._watchdog_tripped
    finally:
        node.destroy_node()


def test_plant_sim_measures_stamp_to_command_once_per_sample(ctx):
    import time

    from tensegrity_sim.plant_sim import PlantSim
    node = PlantSim(context=ctx)
    try:
        node._timer.cancel()
        time.sleep(0.002)
        node._on_command(msgs.array_msg([0.0, 0.0]))      # answers the sample of start-up
        node._on_command(msgs.array_msg([0.0, 0.0]))      # a second one is not a new latency
        stamp, pub = node._stamp_latency.values(), node._latency.values()
        assert len(stamp) == len(pub) == 1
        # from the sample's due time, so at least publish -> command and the 2 ms slept
        assert stamp[0] >= pub[0] >= 0.002
        assert node._stamp_latency.summary('stamp_latency')['stamp_latency_n'] == 1
    finally:
        node.destroy_node()


def test_plant_sim_anchors_its_stamps_on_its_timer_even_when_held_up_after_creating_it(
        ctx, monkeypatch):
    # A process held up between creating the tick timer and reading the clock (3 ms here;
    # more than 70 us did it) took every tick, which rcl fires on the timer's own schedule,
    # for one a hair before its due time: each sample went out one period late.
    import time

    from rclpy.node import Node

    from tensegrity_sim.plant_sim import PlantSim
    create = Node.create_timer

    def held_up(self, period, *args, **kw):
        timer = create(self, period, *args, **kw)
        if abs(period - 0.007) < 1e-9:
            time.sleep(0.003)
        return timer
    monkeypatch.setattr(Node, 'create_timer', held_up)
    node = PlantSim(context=ctx)
    try:
        ts = node._ts
        until = node._timer.time_until_next_call() * 1e-9
        first_call = time.monotonic() + until    # in the past if building took > Ts
        # the timer's first call is sample 1's due time
        assert abs((node._s0 + ts) - first_call) < 1e-3
        stamps = []
        node._pub_js.publish = lambda msg: stamps.append(msgs.stamp_to_ns(msg.header.stamp))
        # Which call of the timer a tick at t stands for. The node takes a tick up to 1 % of
        # a period early for the call it is due for (a timer fires a hair before its time),
        # and so must the test.
        def call(t):
            return math.floor((t - first_call) / ts + 0.01)
        # The first tick: the start-up catch-up, or the first call if the node was built in
        # less than a period after its timer (a warm process: ticking before the first call
        # published nothing, 1 sample of 2; failed a full suite on a slow machine).
        time.sleep(max(0.0, first_call + 1e-4 - time.monotonic()))
        node._tick()
        t1, k1 = node._last_tick, node._k
        # a tick just after the timer's next call publishes the one sample due at it
        j = call(time.monotonic()) + 1
        time.sleep(max(0.0, first_call + j * ts + 1e-4 - time.monotonic()))
        node._tick()
        due = call(node._last_tick) - call(t1)
        assert 1 <= due <= 1 + node._catch_up_max
        assert node._k - k1 == due
        assert len(stamps) == 2 and stamps[1] - stamps[0] == round(due * ts * 1e9)
        # stamps and due times on one base: the sample's stamp is its due time in ROS time
        now_ros = node.get_clock().now().nanoseconds * 1e-9
        assert abs((now_ros - stamps[1] * 1e-9)
                   - (time.monotonic() - (node._s0 + node._k * ts))) < 1e-3
    finally:
        node.destroy_node()


def test_plant_sim_records_the_command_each_period_ran_on_catch_up_steps_included(ctx):
    """``plant_sim/motor_velocity_applied``: one message per period stepped.

    Stamped as the sample the step started from, with what the plant applied: the command
    held through a stall, zero once the watchdog stopped the motors (the controller's topic
    says neither).
    """
    import time

    from tensegrity_sim.plant_sim import PlantSim
    node = PlantSim(context=ctx)
    samples, applied = [], []
    node._pub_js.publish = lambda m: samples.append(msgs.stamp_to_ns(m.header.stamp))
    node._pub_applied.publish = lambda m: applied.append(
        (msgs.stamp_to_ns(m.header.stamp), tuple(m.name), list(m.velocity)))
    try:
        node._timer.cancel()
        ts_ns = round(node._ts * 1e9)
        node._on_command(msgs.array_msg([1.0, -1.0]))

        def tick_behind(n):
            # as if the tick came n periods after the last sample (a stall of n - 1)
            node._s0 = time.monotonic() - (node._k + n + 0.5) * node._ts
            node._tick()
        tick_behind(1)
        tick_behind(3)                   # a stall: two catch-up steps on the held command
        wd = node._watchdog_cycles
        tick_behind(wd)                  # the watchdog trips inside this catch-up
        assert len(samples) == 3 and len(applied) == 1 + 3 + wd
        stamps = [a[0] for a in applied]
        # contiguous periods, each stamped as the sample before it; the last ends at a sample
        assert np.all(np.diff(stamps) == ts_ns)
        assert stamps[0] + ts_ns == samples[0] and stamps[-1] + ts_ns == samples[-1]
        assert {a[1] for a in applied} == {('motor_1', 'motor_2')}
        vel = [a[2] for a in applied]
        # the period of the command and wd - 1 more on it held, then the motors stopped
        assert vel == [[1.0, -1.0]] * wd + [[0.0, 0.0]] * 4
        # a catch-up longer than catch_up_max drops periods: what was stepped stays contiguous
        # and ends at the sample, which is stamped after the periods not simulated
        applied.clear()
        tick_behind(node._catch_up_max + 4)
        stamps = [a[0] for a in applied]
        assert len(stamps) == 1 + node._catch_up_max
        assert np.all(np.diff(stamps) == ts_ns) and stamps[-1] + ts_ns == samples[-1]
        assert samples[-1] - samples[-2] == (node._catch_up_max + 4) * ts_ns
    finally:
        node.destroy_node()


def test_plant_sim_clamps_and_drops_bad_commands(ctx):
    from tensegrity_sim.plant_sim import PlantSim
    node = PlantSim(context=ctx)
    try:
        node._on_command(msgs.array_msg([1e3, -1e3]))
        assert np.array_equal(node._cmd, [node._vmax, -node._vmax]) and node._clamped == 1
        node._on_command(msgs.array_msg([math.nan, 0.0]))
        node._on_command(msgs.array_msg([1.0]))
        assert node._drops.count == 2
        assert np.array_equal(node._cmd, [node._vmax, -node._vmax])
        res = node.set_parameters([Parameter('max_motor_velocity', value=-1.0)])[0]
        assert not res.successful
    finally:
        node.destroy_node()


def test_tension_loop_steps_once_per_period_and_stops_without_setpoints(ctx):
    from tensegrity_mpc.nodes.tension_loop import TensionLoop
    node = TensionLoop(context=ctx)
    sent = []
    node._pub.publish = lambda msg: sent.append(list(msg.data))
    try:
        node._on_measurement(_js(1.000))
        assert sent == []                      # nothing to hold before the first set-point
        node._on_setpoint(msgs.array_msg([6.5, 6.5]))
        assert len(sent) == 1
        node._on_setpoint(msgs.array_msg([6.5, 6.5]))
        assert len(sent) == 1                  # a second set-point for the same sample
        node._on_measurement(_js(1.007))
        node._on_measurement(_js(1.014))       # the set-point for 1.007 never came
        assert len(sent) == 2 and node._late == 1
        node._on_measurement(_js(1.014))       # duplicate stamp: dropped
        assert node._drops.count == 1
        for k in range(3, 3 + node._timeout + 1):
            node._on_measurement(_js(1.0 + 0.007 * k))
        assert node._stopped
        n = len(sent)
        node._on_measurement(_js(2.0))
        assert len(sent) == n
        node._on_setpoint(msgs.array_msg([6.0, 6.0]))
        assert not node._stopped and len(sent) == n + 1
    finally:
        node.destroy_node()


@pytest.mark.parametrize('prm, ok', [
    (Parameter('mode', Parameter.Type.STRING, 'stiffness'), True),
    (Parameter('mode', Parameter.Type.STRING, 'unknown'), False),
    (Parameter('q_diag', Parameter.Type.DOUBLE_ARRAY, [1.0] * 6), True),
    (Parameter('q_diag', Parameter.Type.DOUBLE_ARRAY, [1.0] * 7), False),
    (Parameter('q_diag', Parameter.Type.DOUBLE_ARRAY, [1.0, math.inf, 1.0, 1.0, 1.0, 1.0]), False),
    (Parameter('q_diag', Parameter.Type.STRING, 'abc'), False),
    (Parameter('r_diag', Parameter.Type.DOUBLE_ARRAY, [1.0, -1.0]), False),
    (Parameter('r_diag', Parameter.Type.DOUBLE_ARRAY, [1.0, 1.0]), True),
    (Parameter('horizon_p', Parameter.Type.INTEGER, 10), False),
    (Parameter('formulation', Parameter.Type.STRING, 'velocity'), False),
    (Parameter('limits.tau_max', Parameter.Type.DOUBLE, 20.0), False),
])
def test_mpc_controller_parameters_are_validated_and_applied_at_the_next_step(ctx, prm, ok):
    from tensegrity_mpc.nodes.mpc_controller import MPCController
    node = MPCController(context=ctx)
    try:
        w0 = node._mpc.weights
        res = node.set_parameters([prm])[0]
        assert res.successful == ok, res.reason
        if not ok:
            assert res.reason
            assert node._mpc.pending is None and node._mpc.weights == w0
            return
        assert node._mpc.pending is not None
        assert node._mpc.weights == w0          # not before the next step
        node._step(msgs.joint_state_to_sample(_js(1.0)))
        assert node._mpc.pending is None
        q = tuple(node.get_parameter('q_diag').value)
        assert node._mpc.weights.q == q         # the parameter shows the weights in use
    finally:
        node.destroy_node()


def test_mpc_controller_drops_malformed_inputs_and_keeps_stepping(ctx):
    from tensegrity_mpc.nodes.mpc_controller import MPCController
    node = MPCController(context=ctx)
    sent = []
    node._pub_cmd.publish = lambda msg: sent.append(list(msg.data))
    try:
        bad = _js(1.0)
        bad.position = [math.nan, 0.0, 0.0]
        node._on_measurement(bad)
        node._on_reference(msgs.trajectory_msg([0.0, 1.0], ['elbow'], np.zeros((2, 1))))
        assert node._drops.count == 2 and sent == []
        node._on_measurement(_js(1.0))
        node._on_measurement(_js(1.007))
        assert len(sent) == 2
        assert all(4.0 <= v <= 10.0 for v in sent[-1])
    finally:
        node.destroy_node()


class _BelowTheLoop:
    """OffThePath of a SCHED_FIFO thread, without changing the test's scheduling."""

    lowers = True
    refused = ''

    def __call__(self, fn):
        return fn()


def _mpc_and_counter(ctx, fifo=True):
    from tensegrity_mpc.nodes.mpc_controller import MPCController
    node = MPCController(context=ctx)
    node._pub_cmd.publish = lambda msg: None
    if fifo:
        node._off_path = _BelowTheLoop()
    calls = []
    real = node._mpc.prepare

    def counted():
        calls.append(node._mpc.steps)
        return real()
    node._mpc.prepare = counted
    return node, calls


def test_mpc_controller_prepares_the_next_step_after_each_set_point(ctx):
    node, calls = _mpc_and_counter(ctx)
    try:
        assert node._cfg.prepare_ahead          # as shipped
        for k in range(4):
            node._on_measurement(_js(1.0 + 0.007 * k))
        assert calls == [1, 2, 3, 4]             # after each step, none before the first
        assert node._mpc.ahead_steps == 3 and node._mpc.ahead_misses == 0
    finally:
        node.destroy_node()


def test_mpc_controller_at_normal_priority_does_all_the_work_after_the_sample(ctx):
    node, calls = _mpc_and_counter(ctx, fifo=False)
    try:
        assert not node._off_path.lowers        # pytest runs SCHED_OTHER
        for k in range(3):
            node._on_measurement(_js(1.0 + 0.007 * k))
        assert calls == [] and node._mpc.ahead_steps == 0 and node._mpc.steps == 3
    finally:
        node.destroy_node()


def test_composed_the_controller_prepares_when_the_plant_took_the_command(ctx):
    from tensegrity_mpc.nodes.tension_loop import TensionLoop
    from tensegrity_sim.plant_sim import PlantSim
    node, calls = _mpc_and_counter(ctx)
    plant, loop = PlantSim(context=ctx), TensionLoop(context=ctx)
    try:
        node.composed_with([plant, node, loop])     # what run_nodes does when composed
        assert plant.after_command == [node._run_owed_prepare] and loop.after_command == []
        node._on_measurement(_js(1.0))
        assert calls == []                       # not before the chain downstream ran
        plant._on_command(msgs.array_msg([0.0, 0.0]))
        plant._on_command(msgs.array_msg([0.0, 0.0]))
        assert calls == [1]                      # once per step
        node._on_measurement(_js(1.007))
        node._on_measurement(_js(1.014))         # the plant never answered the 2nd: dropped
        plant._on_command(msgs.array_msg([0.0, 0.0]))
        assert calls == [1, 3]
    finally:
        for n in (loop, plant, node):
            n.destroy_node()
