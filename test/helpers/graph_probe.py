# SPDX-License-Identifier: Apache-2.0
"""Test-side observer of a running graph: an rclpy node spun in a background thread.

Records what the graph publishes (with receive times) and calls the controller's parameter
services through :class:`rclpy.parameter_client.AsyncParameterClient`, the service that
``ros2 param set`` uses. It has its own rclpy Context, so tests can start and stop several.
"""

from __future__ import annotations

from collections import defaultdict
import os
from pathlib import Path
import subprocess
import sys
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray
from domain_ids import domain_range, fresh_domain_id  # noqa: F401  re-exported
import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, String

from tensegrity_mpc.ros import diagnostics as diag
from tensegrity_mpc.ros import qos as ros_qos
from tensegrity_mpc.ros.names import (
    TOPIC_DIAGNOSTICS,
    TOPIC_GROUND_TRUTH,
    TOPIC_JOINT_STATES,
    TOPIC_MODE,
    TOPIC_MOTOR_VELOCITY,
    TOPIC_STEP_INFO,
    TOPIC_STIFFNESS,
    TOPIC_TENSION_SETPOINT,
)

# The VM host took this much CPU time during a run (tensegrity_mpc.analysis.loop_quality
# samples /proc/stat's steal): beyond it a real-time figure measures the host, not the code.
HOST_STEAL_FRACTION = 0.03     # of the run's duration, summed over the CPUs
HOST_STEAL_PEAK_MS = 50.0      # in any 100 ms


def xfail_if_the_host_took_the_cpu(log) -> None:
    """Make the rest of a test an xfail when the VM host stole the CPU during ``log``'s run.

    For the assertions on loop timing (lost samples, RMSE against lockstep): a fresh-clone
    run once lost 17 % of track_5s's samples with 470 ms of host steal in 8 s (up to 70 ms in
    100 ms), every node at SCHED_FIFO. Idle runs see 20-70 ms in 45 s.
    """
    from tensegrity_mpc.analysis.metrics import compute
    loop = compute(log).get('loop') or {}
    steal, peak = loop.get('host_steal_ms'), loop.get('host_steal_max_100ms_ms') or 0.0
    if steal is None:
        return
    duration_ms = 1000.0 * len(log) * log.sample_time
    if steal >= HOST_STEAL_FRACTION * duration_ms or peak >= HOST_STEAL_PEAK_MS:
        pytest.xfail(f'the VM host stole {steal:.0f} ms of CPU in {duration_ms:.0f} ms (up to '
                     f'{peak:.0f} ms in 100 ms): the loop timing measures the host')


def loop_story(log) -> str:
    """Say how a graph run's loop ran, for an assertion message on its timing.

    The figures a reader needs to tell the code from the machine: the loop's counters, host
    steal, and each stall with the cause the experiment gave it (steal, run-queue wait).
    """
    loop = log.meta.get('loop') or {}
    keys = ('late_ticks', 'dropped_periods', 'held_period_fraction', 'late_command_fraction',
            'real_time_factor', 'watchdog_trips', 'controller_holds', 'estimator_resets',
            'tension_loop_stops', 'command_latency_p99_ms', 'host_steal_ms',
            'host_steal_max_100ms_ms')
    figures = ', '.join(f'{k}={loop[k]}' for k in keys if loop.get(k) is not None)
    stalls = loop.get('stalls') or []
    lines = [f'loop: {figures}', f'{len(stalls)} stalls:']
    lines += [f'  samples {s["first"]}-{s["end"]} ({s["duration_ms"]} ms at {s["start_s"]} s):'
              f' steal {s["steal_ms"]} ms, run-queue wait {s["runqueue_wait_ms"]} ms; '
              f'{s["cause"]}' for s in stalls[:12]]
    lost = log.meta.get('lost_indices') or []
    if lost:
        lines.append(f'lost samples {len(lost)} listed, first {lost[:8]}, last {lost[-4:]}')
    return '\n'.join(lines)


def start_bringup(log_dir: Path, *flags: str) -> tuple[subprocess.Popen, int]:
    """Start ``tensegrity-bringup FLAGS --log-dir LOG_DIR`` in a fresh loopback-only domain.

    Returns the process (stderr piped, text) and its ROS_DOMAIN_ID.
    """
    domain = fresh_domain_id()
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    exe = Path(sys.executable).parent / 'tensegrity-bringup'
    proc = subprocess.Popen([str(exe), *flags, '--log-dir', str(log_dir)], env=env,
                            stderr=subprocess.PIPE, text=True)
    return proc, domain


class WarningLog:
    """Stands in for a DropCounter's node: keeps the throttled warnings it would log."""

    def __init__(self) -> None:
        self.warnings: list[str] = []

    def warning(self, text, **_kw) -> None:
        self.warnings.append(text)

    def get_logger(self):
        return self


# step_info as the controller publishes it (reliable) but with a deep reader queue: with
# INFO_QOS's 10 a probe thread starved for more than 70 ms (the pytest process on a loaded
# machine) lost samples, which a test then read as steps the controller skipped.
_DEEP_INFO_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=500,
                            reliability=ReliabilityPolicy.RELIABLE,
                            durability=DurabilityPolicy.VOLATILE)


class SpinThread:
    """Spin an executor in a daemon thread until :meth:`stop`, which joins it first.

    Jazzy's ``Executor.shutdown`` does not wait for a ``spin_once`` in progress (the wait is
    behind ``if not self._is_shutdown`` right after setting it): it destroys the guard
    condition under a thread in ``spin()``, which then dies with ``AttributeError`` or
    ``InvalidHandle`` (CI: an unhandled-thread-exception warning, or a deaf probe).
    """

    def __init__(self, executor: SingleThreadedExecutor) -> None:
        self.executor = executor
        #: what stopped the thread while its context was up and no stop was asked for
        self.died: Exception | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        try:
            while not self._stop.is_set() and self.executor.context.ok():
                # no timeout, as spin(): polling with a 50 ms one, the probe lost a quarter of
                # hw_interface's samples here (measured; why, not traced)
                self.executor.spin_once()
        except Exception as e:  # noqa: BLE001 - reported through died, unless shutting down
            if not self._stop.is_set() and self.executor.context.ok():
                self.died = e

    def stop(self, timeout: float = 5.0) -> None:
        """Let the spinning thread finish its callback, then shut the executor down."""
        self._stop.set()
        self.executor.wake()              # out of its wait
        self._thread.join(timeout)
        self.executor.shutdown()


class Probe:
    """Subscribe to the graph's topics in namespace /tensegrity; records (t_rx, msg)."""

    TOPICS = {
        TOPIC_JOINT_STATES: (JointState, ros_qos.SENSOR_LOG_QOS),
        TOPIC_GROUND_TRUTH: (JointState, ros_qos.SENSOR_LOG_QOS),
        TOPIC_TENSION_SETPOINT: (Float64MultiArray, ros_qos.COMMAND_LOG_QOS),
        TOPIC_MOTOR_VELOCITY: (Float64MultiArray, ros_qos.COMMAND_LOG_QOS),
        TOPIC_STEP_INFO: (Float64MultiArray, _DEEP_INFO_QOS),
        TOPIC_STIFFNESS: (Float64, ros_qos.COMMAND_LOG_QOS),
        TOPIC_MODE: (String, ros_qos.LATCHED_QOS),
        TOPIC_DIAGNOSTICS: (DiagnosticArray, ros_qos.DIAGNOSTICS_QOS),
    }

    def __init__(self, domain_id: int, namespace: str = '/tensegrity') -> None:
        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=domain_id)
        self.node = Node('probe', namespace=namespace, context=self.ctx)
        self.lock = threading.Lock()
        self.msgs: dict[str, list] = defaultdict(list)
        for topic, (typ, qos) in self.TOPICS.items():
            self.node.create_subscription(typ, topic, self._cb(topic), qos)
        self.params = AsyncParameterClient(self.node, 'mpc_controller')
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self._spinner = SpinThread(self.executor)

    def _cb(self, topic: str):
        def cb(msg) -> None:
            t = time.monotonic()
            with self.lock:
                self.msgs[topic].append((t, msg))
        return cb

    @property
    def died(self) -> Exception | None:
        """Return what stopped the executor thread (None while it spins).

        The probe is deaf then, and a wait for messages says so instead of timing out on a
        graph that runs.
        """
        return self._spinner.died

    def get(self, topic: str) -> list:
        """Return a copy of the (t_rx, msg) list of a topic."""
        with self.lock:
            return list(self.msgs[topic])

    def clear(self, topic: str | None = None) -> None:
        """Forget what was received (one topic, or all but the latched mode)."""
        with self.lock:
            if topic is None:
                for name in list(self.msgs):
                    if name != TOPIC_MODE:
                        self.msgs[name].clear()
            else:
                self.msgs[topic].clear()

    def wait_for(self, predicate, timeout: float, what: str = 'condition'):
        """Poll ``predicate()`` until it is truthy; return its value or raise AssertionError."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            v = predicate()
            if v:
                return v
            time.sleep(0.01)
        deaf = '' if self.died is None else f' (the probe stopped receiving: {self.died!r})'
        with self.lock:
            last = max((m[-1][0] for m in self.msgs.values() if m), default=None)
        heard = ('nothing kept' if last is None else
                 f'last message {time.monotonic() - last:.1f} s ago')
        raise AssertionError(f'timed out after {timeout} s waiting for {what}{deaf}; {heard}')

    def wait_count(self, topic: str, n: int, timeout: float) -> list:
        """Wait until ``n`` messages of a topic arrived."""
        return self.wait_for(lambda: len(self.get(topic)) >= n and self.get(topic), timeout,
                             f'{n} messages on {topic}')

    def diagnostics(self, name_prefix: str) -> list[tuple[float, int, str, dict]]:
        """Return (t_rx, level, message, values) of statuses whose name starts with a prefix."""
        out = []
        for t, arr in self.get(TOPIC_DIAGNOSTICS):
            for st in arr.status:
                if st.name.startswith(name_prefix):
                    out.append((t, diag.status_level(st), st.message,
                                {kv.key: kv.value for kv in st.values}))
        return out

    def set_params(self, params: list[Parameter], timeout: float = 5.0):
        """Call the controller's SetParameters service; return the list of results."""
        fut = self.params.set_parameters(params)
        self.wait_for(fut.done, timeout, 'set_parameters reply')
        return fut.result().results

    def get_params(self, names: list[str], timeout: float = 5.0) -> dict:
        """Return the controller's parameter values by name."""
        fut = self.params.get_parameters(names)
        self.wait_for(fut.done, timeout, 'get_parameters reply')
        return {n: Parameter.from_parameter_msg(
            _as_param_msg(n, v)).value for n, v in zip(names, fut.result().values, strict=True)}

    def close(self) -> None:
        """Stop spinning and shut the context down."""
        self._spinner.stop()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


def _as_param_msg(name, value):
    from rcl_interfaces.msg import Parameter as ParameterMsg
    return ParameterMsg(name=name, value=value)


class InProcessLoop:
    """plant_sim, mpc_controller and tension_loop in one process, wired by direct calls.

    No DDS and no executor: each :meth:`tick` runs one plant period (``PlantSim._tick``),
    hands its ``joint_states`` to the controller and the tension loop, the set-point to the
    tension loop and the motor command back to the plant, in the order the graph runs them.
    Hooks let a test drop, replace or add messages on any hop (fault injection), and every
    message published on each topic is kept in ``self.sent[topic]``.
    """

    def __init__(self, ctx, plant_overrides=(), mpc_overrides=(), loop_overrides=()) -> None:
        from tensegrity_mpc.nodes.mpc_controller import MPCController
        from tensegrity_mpc.nodes.tension_loop import TensionLoop
        from tensegrity_sim.plant_sim import PlantSim
        self.sent: dict[str, list] = defaultdict(list)
        self.applied: list[np.ndarray] = []    # motor command the plant applied, per step
        self.tau_true: list[np.ndarray] = []   # true tensions after each step (N)
        self.drop_measurements = False     # joint_states never reach the controller side
        self.mpc_enabled = True            # False: the controller is dead
        self.loop_enabled = True           # False: the tension loop is dead
        self.extra_commands: list = []     # rogue motor_velocity_command messages, one a tick
        self.plant = PlantSim(context=ctx, parameter_overrides=list(plant_overrides))
        self.mpc = MPCController(context=ctx, parameter_overrides=list(mpc_overrides))
        self.loop = TensionLoop(context=ctx, parameter_overrides=list(loop_overrides))
        # Synchronous: every command acts in the next period, however long the test machine
        # took for it (stamps then drift from the wall clock): none is late.
        self.loop.measure_lateness = False
        self._wire()

    def _wire(self) -> None:
        def hop(topic, *targets):
            def publish(msg) -> None:
                self.sent[topic].append(msg)
                for enabled, fn in targets:
                    if enabled():
                        fn(msg)
            return publish

        self.plant._pub_js.publish = hop(
            TOPIC_JOINT_STATES,
            (lambda: self.mpc_enabled and not self.drop_measurements, self.mpc._on_measurement),
            (lambda: self.loop_enabled and not self.drop_measurements,
             self.loop._on_measurement))
        if self.plant._pub_gt is not None:
            self.plant._pub_gt.publish = hop(TOPIC_GROUND_TRUTH)
        self.mpc._pub_cmd.publish = hop(TOPIC_TENSION_SETPOINT,
                                        (lambda: self.loop_enabled, self.loop._on_setpoint))
        self.loop._pub.publish = hop(TOPIC_MOTOR_VELOCITY,
                                     (lambda: True, self.plant._on_command))
        for node, topic in ((self.mpc, TOPIC_STEP_INFO),):
            node._pub_info.publish = hop(topic)
        self.mpc._pub_k.publish = hop(TOPIC_STIFFNESS)
        self.mpc._pub_mode.publish = hop(TOPIC_MODE)
        for node in (self.plant, self.mpc, self.loop):
            node._pub_diag.publish = hop(f'{TOPIC_DIAGNOSTICS}/{node.get_name()}')
        plant = self.plant._plant
        step = plant.step

        def recorded_step(cmd) -> None:
            self.applied.append(np.array(cmd, dtype=float))
            step(cmd)
            self.tau_true.append(np.array(plant.true_tensions, dtype=float))
        plant.step = recorded_step

    def tick(self) -> None:
        """Run one period: rogue commands, plant step + sample, controller, tension loop."""
        for msg in self.extra_commands:
            self.plant._on_command(msg)
        p = self.plant
        # Exactly one plant step per call, however fast or slow the machine is (until 5.5 ms
        # pass between here and the clock reading in _tick).
        p._s0 = time.monotonic() - (p._k + 1.2) * p._ts
        p._tick()

    def run(self, n: int, each=None) -> None:
        """Run ``n`` periods, calling ``each(k)`` before each one."""
        for k in range(n):
            if each is not None:
                each(k)
            self.tick()

    def diagnostics(self, node) -> tuple[int, str, dict]:
        """Publish the node's diagnostics now; return (level, message, values)."""
        node._publish_diagnostics()
        st = self.sent[f'{TOPIC_DIAGNOSTICS}/{node.get_name()}'][-1].status[0]
        return diag.status_level(st), st.message, {kv.key: kv.value for kv in st.values}

    def true_tensions(self) -> np.ndarray:
        """Return the plant's true tensions (N) (2,)."""
        return np.asarray(self.plant._plant.true_tensions, dtype=float)

    def destroy(self) -> None:
        """Destroy the three nodes."""
        for node in (self.loop, self.mpc, self.plant):
            node.destroy_node()
