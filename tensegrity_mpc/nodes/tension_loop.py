# SPDX-License-Identifier: Apache-2.0
"""``tension_loop`` node: the inner tension loop, tension set-point -> motor velocity command.

Thin wiring of :class:`tensegrity_mpc.control.tension_control.TensionController`, stepped once
per measurement period as in the lockstep loop. Late set-points, timeouts, recovery, clamping
and dropped inputs: doc/ros.md, "tension_loop".
"""

from __future__ import annotations

from collections.abc import Callable
import math
import time

from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from tensegrity_mpc.config import load_params
from tensegrity_mpc.ros import diagnostics as diag
from tensegrity_mpc.ros import messages as msgs
from tensegrity_mpc.ros import params as ros_params
from tensegrity_mpc.ros import process as proc
from tensegrity_mpc.ros import (
    qos,
)
from tensegrity_mpc.ros._threads import limit_blas_threads
from tensegrity_mpc.ros.names import (
    TOPIC_DIAGNOSTICS,
    TOPIC_JOINT_STATES,
    TOPIC_MOTOR_VELOCITY,
    TOPIC_TENSION_SETPOINT,
)
from tensegrity_mpc.ros.params import ParamSpec

NODE_NAME = 'tension_loop'

NODE_DEFAULTS = {
    'setpoint_timeout_cycles': 5,
}

SCHEMA = {
    'sample_time': ParamSpec('period of the loop (s)', read_only=True, lo=1e-4, hi=1.0),
    'setpoint_timeout_cycles': ParamSpec(
        'measurements without a set-point before the loop stops commanding', lo=1, hi=1000),
}

LATENCY_WINDOW = 20000
MAX_DELAY_PERIODS = 10   # the gains are divided by at most this (a stale sample: a gap)


class TensionLoop(ros_params.CountsRefusedSets, Node):
    """Inner tension loop node."""

    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **kwargs)
        from tensegrity_mpc.control.tension_control import TensionControlConfig, TensionController
        defaults = ros_params.merge_defaults(NODE_DEFAULTS, load_params(NODE_NAME))
        params = ros_params.declare_from_defaults(self, defaults, SCHEMA)
        self._ts = float(params['sample_time'])
        self._timeout = int(params['setpoint_timeout_cycles'])
        self.add_post_set_parameters_callback(self._post_set)
        self._tc = TensionController(TensionControlConfig.from_params(params), self._ts)
        from tensegrity_mpc.config import mechanism_from_params
        _, limits, _ = mechanism_from_params(params)
        # Set-points are clamped to what the MPC may send: the limits widened by the load
        # cells' tolerance and the recovery margin (used while the end effector is outside
        # the range the limits hold). Clamped to the bare limits, the recovery never reached
        # the drives on the graph: under the combined faults the rig hovered at 42-44 deg.
        widen = self._tc.cfg.sensor_tolerance + self._tc.cfg.recovery_margin
        self._tau_lo, self._tau_hi = limits.tau_min - widen, limits.tau_max + widen
        self._tau_bound = 3.0 * limits.tau_max     # the MPC's plausibility bound, mpc.py
        self._clamped = 0

        self._pub = self.create_publisher(Float64MultiArray, TOPIC_MOTOR_VELOCITY,
                                          qos.COMMAND_QOS)
        self._cmd_msg = msgs.ArrayMsg(2, 'motor_velocity')
        self._pub_diag = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS,
                                               qos.DIAGNOSTICS_QOS)
        self.create_subscription(JointState, TOPIC_JOINT_STATES, self._on_measurement,
                                 qos.SENSOR_QOS)
        self.create_subscription(Float64MultiArray, TOPIC_TENSION_SETPOINT, self._on_setpoint,
                                 qos.COMMAND_QOS)
        self._drops = diag.DropCounter(self)
        # Run after each command published (see PlantSim.after_command).
        self.after_command: list[Callable[[], None]] = []
        self._setpoint: np.ndarray | None = None
        self._pending: msgs.JointSample | None = None   # measurement waiting for its set-point
        self._stamps = msgs.StampGate()
        self._since_setpoint = 0         # measurements since the last set-point
        self._stopped = False
        self._stops = 0
        self._slowed = 0                 # steps answered late, with reduced gains
        self._offset_min = self._offset_prev = math.inf   # least receive - stamp (s)
        # False: commands never count as late (a synchronous in-process loop, tests)
        self.measure_lateness = True
        self._offset_n = 0
        self._steps = 0
        self._late = 0
        self._cmd = np.zeros(2)
        self._step_stats = diag.TimingStats(self._ts)
        self._latency = diag.LatencyWindow(LATENCY_WINDOW)
        self._clock = self.get_clock()
        self._diag_drops = 0
        self._diag_clamped = 0
        self.create_timer(1.0, self._publish_diagnostics,
                          clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _post_set(self, parameters) -> None:
        for prm in parameters:
            if prm.name == 'setpoint_timeout_cycles':
                self._timeout = int(prm.value)

    def _on_measurement(self, msg: JointState) -> None:
        try:
            s = msgs.joint_state_to_sample(msg)
        except msgs.MessageError as exc:
            self._drops.drop('joint_states', str(exc))
            return
        # A far-future stamp taken as the newest made every honest sample after it 'not
        # newer': the loop never stepped again.
        why = self._stamps.check(s.t, time.monotonic())
        if why is not None:
            self._drops.drop('joint_states', why)
            return
        t0, t1 = float(s.tau[0]), float(s.tau[1])
        if abs(t0) > self._tau_bound or abs(t1) > self._tau_bound:
            # No cable carries this (the MPC refuses it too): fed to the PI loop, a finite
            # 1e300 N left its integrator absurd for good.
            self._drops.drop('joint_states', f'tensions {s.tau.tolist()} N beyond '
                                             f'{self._tau_bound:g} N (3 tau_max)')
            return
        if self._pending is not None and self._setpoint is not None and not self._stopped:
            self._late += 1
            self._step(self._pending, self._setpoint)
        self._pending = s
        if self._setpoint is None:
            return          # not started yet: nothing to hold, the actuator side stays at rest
        self._since_setpoint += 1
        if self._since_setpoint > self._timeout and not self._stopped:
            self._stopped = True
            self._stops += 1
            self._pending = None
            self.get_logger().error(
                f'no tension set-point for {self._since_setpoint} measurements: stopped '
                'commanding the motors')

    def _on_setpoint(self, msg: Float64MultiArray) -> None:
        try:
            sp = msgs.array_from_msg(msg, 2, 'tension_setpoint')
        except msgs.MessageError as exc:
            self._drops.drop('tension_setpoint', str(exc))
            return
        # scalar: this runs between the set-point's arrival and the motor command
        lo, hi = self._tau_lo, self._tau_hi
        a, b = float(sp[0]), float(sp[1])
        clamped = np.array((min(max(a, lo), hi), min(max(b, lo), hi)))
        if clamped[0] != a or clamped[1] != b:
            self._clamped += 1
            self._drops.warn_throttled(
                f'tension_setpoint {sp.tolist()} outside [{self._tau_lo:g}, {self._tau_hi:g}] '
                f'N: clamped; {self._clamped} clamped so far')
        sp = clamped
        self._setpoint = sp
        self._since_setpoint = 0
        if self._stopped:
            self._stopped = False
            self._tc.reset()
            self._tc.recover()
            self.get_logger().info('tension set-points are back: commanding again')
        if self._pending is not None:
            self._step(self._pending, sp)
            self._pending = None

    def _step(self, s: msgs.JointSample, sp: np.ndarray) -> None:
        t0 = time.perf_counter()
        # The command acts at the plant's first tick after it arrives: a measurement older
        # than a period when it is answered means a command one or more periods late.
        delay = (self._delay_periods(self._clock.now().nanoseconds * 1e-9 - s.t)
                 if self.measure_lateness else 1)
        if delay > 1:
            self._slowed += 1
        cmd = np.asarray(self._tc.step(sp, s.tau, t=s.t, delay_periods=delay), dtype=float)
        if not (math.isfinite(float(cmd[0])) and math.isfinite(float(cmd[1]))):
            self._drops.drop('tension controller output', f'not finite: {cmd.tolist()} '
                                                          '(controller reset)')
            # A NaN integrator stays NaN: without the reset the loop never commanded again.
            self._tc.reset(self._cmd)
            return
        self._pub.publish(self._cmd_msg.fill(cmd))
        self._step_stats.add(time.perf_counter() - t0)
        self._latency.append(self._clock.now().nanoseconds * 1e-9 - s.t)
        self._cmd = cmd
        self._steps += 1
        for fn in self.after_command:
            fn()

    def _delay_periods(self, offset: float) -> int:
        """Return the periods between a measurement and the period its command acts in.

        ``offset``: receive time minus stamp. Its least value over the last ~2000 samples is
        the stream's own latency; outside [0, Ts] it is a sender on another time base (a
        clock offset, sim time), whose samples then read as on time, not as late for good.
        """
        if not math.isfinite(offset):
            return 1
        self._offset_min = min(self._offset_min, offset)
        self._offset_n += 1
        if self._offset_n >= 1000:
            self._offset_prev, self._offset_min, self._offset_n = self._offset_min, offset, 0
        base = min(self._offset_min, self._offset_prev)
        age = offset - base + (base if 0.0 <= base <= self._ts else 0.0)
        return min(int(age / self._ts) + 1, MAX_DELAY_PERIODS) if age > self._ts else 1

    def latency_summary(self) -> dict:
        """Return measurement-stamp -> command latency statistics (ms)."""
        return diag.latency_summary(self._latency)

    def _publish_diagnostics(self) -> None:
        if self._stopped:
            level, text = diag.ERROR, (f'no tension set-point for {self._since_setpoint} '
                                     'measurements: not commanding')
        elif self._setpoint is None:
            level, text = diag.WARN, 'waiting for tension set-points'
        elif self._drops.count != self._diag_drops or self._clamped != self._diag_clamped:
            level, text = diag.WARN, ('running; dropped inputs or clamped set-points in the last '
                                    'second')
        else:
            level, text = diag.OK, 'running'
        values = {'steps': self._steps, 'late_setpoints': self._late,
                  'recoveries': self._tc.recoveries, 'stops': self._stops,
                  'slowed_steps': self._slowed,
                  'deadline_misses': self._step_stats.misses,
                  'step_ms_last': self._step_stats.last * 1e3,
                  'step_ms_max': self._step_stats.max * 1e3,
                  'setpoint': [] if self._setpoint is None else self._setpoint.tolist(),
                  'command': self._cmd.tolist(),
                  'dropped_inputs': self._drops.count, 'last_drop': self._drops.last_reason,
                  'clamped_setpoints': self._clamped,
                  'rejected_parameter_sets': self.rejected_parameter_sets,
                  'stamp_resyncs': self._stamps.resyncs,
                  'tension_limits': [self._tau_lo, self._tau_hi]}
        values.update(self.latency_summary())
        values.update(proc.scheduling_status())
        self._diag_drops = self._drops.count
        self._diag_clamped = self._clamped
        st = diag.diagnostic_status(f'{self.get_name()}: tension loop', 'controller', level, text,
                                  values)
        self._pub_diag.publish(diag.diagnostic_array(self, [st]))

    def destroy_node(self) -> None:
        """Log the latency summary, then destroy the node."""
        diag.log_latency_at_exit(self, 'measurement stamp -> motor command',
                               self.latency_summary(), f'late set-points {self._late}')
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """Run the tension_loop node (``ros2 run tensegrity_mpc tension_loop``)."""
    limit_blas_threads()
    return proc.run_node(TensionLoop, args, NODE_NAME)


if __name__ == '__main__':
    raise SystemExit(main())
