# SPDX-License-Identifier: Apache-2.0
"""``mpc_controller`` node: one MPC step per measurement, tension set-point out.

Thin wiring of :class:`tensegrity_mpc.control.mpc.MPC` (with the estimator and the reference
preview) to ``joint_states``, ``reference``, its parameters and its outputs. What it does with
parameters, stale and malformed inputs: doc/ros.md, "mpc_controller".
"""

from __future__ import annotations

import math
import time

from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, String
from trajectory_msgs.msg import JointTrajectory

from tensegrity_mpc import model as M
from tensegrity_mpc.config import load_params, mechanism_from_params
from tensegrity_mpc.model import ConfigError
from tensegrity_mpc.ros import diagnostics as diag
from tensegrity_mpc.ros import messages as msgs
from tensegrity_mpc.ros import params as ros_params
from tensegrity_mpc.ros import process as proc
from tensegrity_mpc.ros import qos
from tensegrity_mpc.ros._threads import limit_blas_threads
from tensegrity_mpc.ros.names import (
    JOINT_NAMES,
    TOPIC_DIAGNOSTICS,
    TOPIC_JOINT_STATES,
    TOPIC_MODE,
    TOPIC_MOTOR_VELOCITY,
    TOPIC_REFERENCE,
    TOPIC_STEP_INFO,
    TOPIC_STIFFNESS,
    TOPIC_TENSION_SETPOINT,
)
from tensegrity_mpc.ros.params import ParamSpec

NODE_NAME = 'mpc_controller'

NODE_DEFAULTS = {
    'stale_cycles': 5,
}

SCHEMA = {
    'sample_time': ParamSpec('control period (s)', read_only=True, lo=1e-4, hi=1.0),
    'formulation': ParamSpec('MPC input: motor torques (paper) or motor velocities',
                                read_only=True, choices=('torque', 'velocity')),
    'horizon_p': ParamSpec('prediction horizon Hp (steps)', read_only=True, lo=1, hi=500),
    'horizon_u': ParamSpec('control horizon Hu <= Hp (steps)', read_only=True, lo=1,
                              hi=500),
    # The choices are the configured presets, filled in when the node has read them.
    'mode': ParamSpec('weight preset in use; setting it also sets q_diag and r_diag'),
    'limits.tau_min': ParamSpec('lowest cable tension (N)', read_only=True, lo=0.0,
                                   hi=1000.0),
    'limits.tau_max': ParamSpec('highest cable tension (N)', read_only=True, lo=0.0,
                                   hi=1000.0),
    'stale_cycles': ParamSpec('periods without a measurement before the controller holds',
                                 lo=1, hi=1000),
}


# reference.* parameters, passed to StateReferenceBuilder under these names.
_REFERENCE_ARGS = ('pretension', 'margin_fraction', 'max_margin')


def _weights_schema(nx: int) -> dict[str, ParamSpec]:
    return {
        'q_diag': ParamSpec(f'diagonal of Q in use ({nx} values >= 0, SI units)',
                               length=nx),
        'r_diag': ParamSpec('diagonal of R in use (2 values > 0)', length=M.NU),
    }


class MPCController(ros_params.CountsRefusedSets, Node):
    """MPC node: measurements in, tension set-points out."""

    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **kwargs)
        from tensegrity_mpc.control.estimator import StateEstimator
        from tensegrity_mpc.control.mpc import MPC, MPCConfig
        from tensegrity_mpc.control.preview_cache import PreviewCache
        from tensegrity_mpc.control.reference import StateReferenceBuilder

        defaults = ros_params.merge_defaults(NODE_DEFAULTS, load_params(NODE_NAME))
        params = ros_params.declare_from_defaults(self, defaults, SCHEMA)
        self._p, self._limits, self._ts = mechanism_from_params(params)
        self._cfg = MPCConfig.from_params(params)
        self._mpc = MPC(self._p, self._limits, self._cfg)
        self._nx, self._nu = self._cfg.nx, self._cfg.nu
        preset = self._cfg.presets[self._cfg.mode]
        # Described with the presets of this formulation's configuration, so that
        # `ros2 param describe` lists every mode a set accepts (hold_cables too).
        d = self.describe_parameter('mode')
        d.additional_constraints = ros_params.descriptor(
            'mode', self._cfg.mode, ParamSpec('', choices=tuple(self._cfg.presets))
        ).additional_constraints
        self.set_descriptor('mode', d)
        # The weights in use are parameters too; their defaults are the start mode's preset,
        # an override (params file, -p) replaces them from the first step.
        weights = ros_params.declare_from_defaults(
            self, {'q_diag': list(preset.q), 'r_diag': list(preset.r)},
            _weights_schema(self._nx))
        self._check_start_weights(weights)
        self._stale_cycles = int(params['stale_cycles'])
        self._velocity_out = self._cfg.formulation == 'velocity'
        self._cmd_label = 'motor_velocity' if self._velocity_out else 'tension'
        ref_kw = {k: float(v) for k, v in (params.get('reference') or {}).items()
                  if k in _REFERENCE_ARGS}
        try:
            self._builder = StateReferenceBuilder(self._p, self._limits, self._ts,
                                                  self._cfg.horizon_p, **ref_kw)
        except ValueError as exc:
            # The builder names its argument: say which parameter that is.
            why = str(exc)
            if why.split(' ', 1)[0] in _REFERENCE_ARGS:
                why = f'reference.{why}'
            raise ConfigError(f'{NODE_NAME}: {why}') from None
        self._previews = PreviewCache(self._builder)
        self._est = StateEstimator(self._p, self._ts)
        self._off_path = proc.OffThePath()
        self._prepare_owed = False
        self._prepare_deferred = False    # composed: run at the end of the sample's chain

        self.add_pre_set_parameters_callback(self._pre_set)
        self.add_on_set_parameters_callback(self._on_set)
        self.add_post_set_parameters_callback(self._post_set)

        if self._velocity_out:
            self._pub_cmd = self.create_publisher(Float64MultiArray, TOPIC_MOTOR_VELOCITY,
                                                  qos.COMMAND_QOS)
        else:
            self._pub_cmd = self.create_publisher(Float64MultiArray, TOPIC_TENSION_SETPOINT,
                                                  qos.COMMAND_QOS)
        self._cmd_msg = msgs.ArrayMsg(self._nu, self._cmd_label)
        self._pub_info = self.create_publisher(Float64MultiArray, TOPIC_STEP_INFO,
                                               qos.INFO_QOS)
        self._pub_k = self.create_publisher(Float64, TOPIC_STIFFNESS, qos.COMMAND_QOS)
        self._pub_mode = self.create_publisher(String, TOPIC_MODE, qos.LATCHED_QOS)
        self._pub_diag = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS,
                                               qos.DIAGNOSTICS_QOS)
        self.create_subscription(JointState, TOPIC_JOINT_STATES, self._on_measurement,
                                 qos.SENSOR_QOS)
        self.create_subscription(JointTrajectory, TOPIC_REFERENCE, self._on_reference,
                                 qos.LATCHED_QOS)

        self._drops = diag.DropCounter(self)
        # Throttled warnings of their own, so that a flood of drops does not hide them.
        self._late_log = diag.DropCounter(self)
        self._slack_log = diag.DropCounter(self)
        self._clamp_log = diag.DropCounter(self)
        self._est_log = diag.DropCounter(self)
        self._est_resets = 0
        self._clamped_seen = 0
        self._diag_softened = 0
        self._ref = None                  # ReferenceTrajectory in use
        self._ref_start: float | None = None
        self._new_ref = None              # (ReferenceTrajectory, start or None) to switch to
        self._stamps = msgs.StampGate()
        self._last_rx = None              # steady time of the last accepted sample
        self._stale = False
        self._resume_t: float | None = None   # stamp of the first sample after a stale hold
        self._stale_events = 0
        self._initialised = False
        self._step_stats = diag.TimingStats(self._ts)
        self._qp_stats = diag.TimingStats(self._ts)
        # stamp -> callback and stamp -> set-point published (ROS time): what the timer and
        # the DDS hop cost before the step, and the whole of it.
        self._rx_latency = diag.LatencyWindow()
        self._tx_latency = diag.LatencyWindow()
        self._iterations = 0
        self._status = 0
        self._fallbacks = 0
        self._ref_late = 0                # references stamped more than a period late
        self._refs_refused = 0            # references refused (the sender can watch this)
        self._softened = 0                # steps whose plan needed the tension-row slack
        self._max_slack = 0.0             # N
        self._last_slack = 0.0            # N
        self._mode_published = None
        self._diag_drops = 0
        self._clock = self.get_clock()
        self._publish_mode()
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self.create_timer(1.0, self._publish_diagnostics, clock=steady)
        self.create_timer(max(self._ts, 0.01), self._check_stale, clock=steady)
        self.get_logger().info(
            f'mpc_controller: {self._cfg.formulation} formulation, Hp {self._cfg.horizon_p}, '
            f'Hu {self._cfg.horizon_u}, Ts {self._ts * 1e3:.1f} ms, mode {self._mpc.mode}')

    # --- parameters -------------------------------------------------------------------------

    def _check_start_weights(self, weights: dict) -> None:
        from tensegrity_mpc.control.mpc import validate_weights
        w = validate_weights(NODE_NAME, weights['q_diag'], weights['r_diag'], self._nx,
                             self._nu)
        if w != self._mpc.weights:
            self._mpc.request_weights(w.q, w.r)

    def _pre_set(self, parameters: list[Parameter]) -> list[Parameter]:
        """Complete a mode change with the preset's weights, set in the same atomic change."""
        names = {p.name for p in parameters}
        out = list(parameters)
        for prm in parameters:
            if prm.name == 'mode' and prm.value in self._cfg.presets:
                w = self._cfg.presets[prm.value]
                if 'q_diag' not in names:
                    out.append(Parameter('q_diag', Parameter.Type.DOUBLE_ARRAY, list(w.q)))
                if 'r_diag' not in names:
                    out.append(Parameter('r_diag', Parameter.Type.DOUBLE_ARRAY, list(w.r)))
        return out

    def _on_set(self, parameters: list[Parameter]):
        """Validate a change as a whole; refuse with a reason naming the value."""
        from tensegrity_mpc.control.mpc import validate_weights
        q = r = None
        for prm in parameters:
            # stale_cycles needs no check here: its descriptor's range (>= 1) refuses first.
            if prm.name == 'mode':
                if prm.value not in self._cfg.presets:
                    return ros_params.rejected(f'mode {prm.value!r} is not a preset; known: '
                                       f'{sorted(self._cfg.presets)}')
            elif prm.name == 'q_diag':
                q = list(prm.value)
            elif prm.name == 'r_diag':
                r = list(prm.value)
        if q is not None or r is not None:
            cur = self._pending_weights()
            try:
                validate_weights(NODE_NAME, cur.q if q is None else q,
                                 cur.r if r is None else r, self._nx, self._nu)
            except ConfigError as exc:
                return ros_params.rejected(str(exc))
        return ros_params.accepted()

    def _pending_weights(self):
        from tensegrity_mpc.control.mpc import Weights
        return Weights(tuple(self.get_parameter('q_diag').value),
                       tuple(self.get_parameter('r_diag').value))

    def _post_set(self, parameters: list[Parameter]) -> None:
        """Hand an accepted change to the core; it commits it at the start of the next step."""
        values = {p.name: p.value for p in parameters}
        if 'stale_cycles' in values:
            self._stale_cycles = int(values['stale_cycles'])
        mode = values.get('mode')
        q = list(values['q_diag']) if 'q_diag' in values else None
        r = list(values['r_diag']) if 'r_diag' in values else None
        if mode is not None:
            self._mpc.request_mode(mode)
            w = self._cfg.presets[mode]
            if (q is not None and tuple(q) != w.q) or (r is not None and tuple(r) != w.r):
                self._mpc.request_weights(q, r)
            self.get_logger().info(f'mode {mode!r} requested for the next step')
        elif q is not None or r is not None:
            self._mpc.request_weights(q, r)
            self.get_logger().info('custom weights requested for the next step')

    # --- inputs -----------------------------------------------------------------------------

    def _on_reference(self, msg: JointTrajectory) -> None:
        from tensegrity_mpc.control.reference import ReferenceTrajectory
        try:
            tr = msgs.trajectory_from_msg(msg)
            ref = ReferenceTrajectory(tr.times, tr.names, tr.positions, tr.velocities)
            if 'theta' not in tr.names and not {'cable_1', 'cable_2'} <= set(tr.names):
                raise msgs.MessageError(f'joints {list(tr.names)} do not define the state: give '
                                      'theta, or both cable_1 and cable_2')
            # Cable positions outside the feasible set: refused (reference.py says why).
            self._builder.check_reference(ref)
        except (msgs.MessageError, ValueError) as exc:
            self._refs_refused += 1
            self._drops.drop('reference', str(exc))
            return
        # Switched at the step its stamp is due (a zero stamp: the next one).
        self._new_ref = (ref, tr.start if tr.start > 0.0 else None)

    def _on_measurement(self, msg: JointState) -> None:
        rx_ns = self._clock.now().nanoseconds
        try:
            s = msgs.joint_state_to_sample(msg)
        except msgs.MessageError as exc:
            self._drops.drop('joint_states', str(exc))
            return
        # A stamp far ahead of the stream is refused, not taken as the newest: taken, it
        # made every honest sample after it 'not newer' and the controller stale for good.
        resyncs = self._stamps.resyncs
        now = time.monotonic()
        why = self._stamps.check(s.t, now)
        if why is not None:
            self._drops.drop('joint_states', why)
            return
        if self._stamps.resyncs != resyncs:
            self.get_logger().warning(f'joint_states time base moved: following the stream '
                                      f'from stamp {s.t:.6f} s (resync {resyncs + 1})')
        self._last_rx = now
        self._rx_latency.append(rx_ns * 1e-9 - s.t)
        self._step(s)

    def _check_stale(self) -> None:
        if self._last_rx is None or self._stale:
            return
        age = time.monotonic() - self._last_rx
        if age > self._stale_cycles * self._ts:
            self._stale = True
            self._stale_events += 1
            self.get_logger().error(f'no measurement for {age * 1e3:.0f} ms: holding (no '
                                    'set-points published)')

    # --- the step ---------------------------------------------------------------------------

    def _resume_ok(self, s: msgs.JointSample) -> bool:
        """After a stale hold, resume only on two consecutive samples one period apart."""
        prev, self._resume_t = self._resume_t, s.t
        return prev is not None and 0.0 < s.t - prev <= 1.5 * self._ts

    def _step(self, s: msgs.JointSample) -> None:
        from tensegrity_mpc.control.reference import ReferenceTrajectory
        t0 = time.perf_counter()
        self._prepare_owed = False     # one the chain never came back for is not run late
        if self._stale and not self._resume_ok(s):
            return      # a lone or out-of-rhythm sample does not restart the motors
        if self._stale or not self._initialised:
            if self._stale:
                self.get_logger().info('measurements are back: estimator restarted')
                self._resume_t = None
            self._stale = False
            self._initialised = True
            self._est.reset()
        if self._new_ref is not None and (self._new_ref[1] is None
                                          or s.t >= self._new_ref[1] - 0.5 * self._ts):
            self._ref, start = self._new_ref
            self._ref_start = s.t if start is None else start
            self._new_ref = None
            self._previews.set_reference(self._ref, self._ref_start)
            self._check_late(s.t)
        if self._ref is None:
            # No reference yet: hold the angle and cables where the rig is.
            self._ref = ReferenceTrajectory([0.0], list(JOINT_NAMES),
                                            [[s.theta, s.rho[0], s.rho[1]]])
            self._ref_start = s.t
            self._previews.set_reference(self._ref, self._ref_start)
        x_hat = np.asarray(self._est.update(s), dtype=float)
        # (one scalar sum: an inf or NaN anywhere, or values so absurd they overflow)
        if not (0.0 < x_hat[2] < math.pi and math.isfinite(float(x_hat.sum()))):
            # One finite garbage sample (an angle or a tension of 1e300) left the filter's
            # state absurd for good: every later step was a BAD_INPUT hold. Restart it from
            # this sample; if the sample itself is the garbage, the MPC refuses it (hold) and
            # the next one restarts the filter again.
            self._est_resets += 1
            self._est_log.warn_throttled(
                f'state estimate {x_hat.tolist()} is implausible: estimator restarted from the '
                f'sample at {s.t:.6f} s; {self._est_resets} restart(s) so far')
            self._est.reset()
            x_hat = np.asarray(self._est.update(s), dtype=float)
        x_ref = self._previews.preview(s.t)
        res = self._mpc.step(x_hat, x_ref, s.tau, self._est.bias_torque)
        out = res.motor_velocity_command if self._velocity_out else res.tension_setpoint
        self._pub_cmd.publish(self._cmd_msg.fill(out))
        step_s = time.perf_counter() - t0
        # Everything below runs after the set-point is out, on the controller's own time.
        self._tx_latency.append(self._clock.now().nanoseconds * 1e-9 - s.t)
        qp_s = float(res.timings.get('qp', 0.0))
        self._step_stats.add(step_s)
        self._qp_stats.add(qp_s)
        self._iterations = int(res.iterations)
        self._status = int(res.status)
        if self._status != 0:
            self._fallbacks += 1
        self._count_slack(res)
        if self._builder.clamped_total != self._clamped_seen:
            self._clamped_seen = self._builder.clamped_total
            self._clamp_log.warn_throttled(
                f'reference outside the feasible angle range: clamped to its edge; '
                f'{self._clamped_seen} preview sample(s) clamped so far')
        self._pub_info.publish(msgs.array_msg(
            [s.t, step_s * 1e3, qp_s * 1e3, float(res.iterations), float(res.status)],
            'step_info'))
        self._pub_k.publish(Float64(data=float(M.angular_stiffness(self._p, s.theta, s.tau))))
        if self._mpc.mode != self._mode_published:
            self._publish_mode()
        self._previews.prefetch()
        # Only below the loop's priority: at normal priority it is more work for a contended
        # CPU, not less on the path (20 rad/s command spikes with a CPU hog, bench.load_runs).
        if self._cfg.prepare_ahead and self._off_path.lowers:
            if self._prepare_deferred:
                self._prepare_owed = True
            else:
                # The next step's linearisation and condensing, off the sample's path and
                # below the priority of the nodes downstream that still have it to handle.
                self._off_path(self._mpc.prepare)

    def composed_with(self, nodes) -> None:
        """In a process shared with the nodes downstream, prepare after they took the sample.

        On one thread the tension loop and the plant would otherwise wait for the
        preparation (0.67 -> 1.5 ms median from set-point to command, composed, in
        ``bench.loop_latency --layouts composed --prepare-ahead off on``).
        """
        by_name = {n.get_name(): n for n in nodes}
        end = by_name.get('plant_sim') or by_name.get('tension_loop')
        if end is not None and hasattr(end, 'after_command'):
            end.after_command.append(self._run_owed_prepare)
            self._prepare_deferred = True

    def _run_owed_prepare(self) -> None:
        if self._prepare_owed:
            self._prepare_owed = False
            self._off_path(self._mpc.prepare)

    def _check_late(self, t: float) -> None:
        """Count and warn about a reference that started more than a period before t (s)."""
        # Used anyway (from where it is by now: the stamp may be the sender's 'now', and a
        # late reference is better than none), but never silently: the controller jumps into
        # its middle or to its end. Within one period is the normal 'start now' delay.
        late = t - self._ref_start
        if late <= self._ts:
            return
        self._ref_late += 1
        where = ('past its end: holding its last point' if late > self._ref.duration
                 else f'from {late:.3f} s into it')
        self._late_log.warn_throttled(
            f'reference stamped {late:.3f} s before the step that takes it: used {where}; '
            f'{self._ref_late} late reference(s) so far')

    def _count_slack(self, res) -> None:
        """Count a step whose plan needed the QP's slack on the tension rows, and warn."""
        slack = 0.0 if res.plan is None else float(res.plan.slack)
        self._last_slack = slack
        if slack <= 0.0:
            return
        self._softened += 1
        self._max_slack = max(self._max_slack, slack)
        self._slack_log.warn_throttled(
            f'step softened: the plan violates the tension limits by {slack:.3g} N (QP slack); '
            f'{self._softened} softened step(s) so far, largest {self._max_slack:.3g} N')

    def _publish_mode(self) -> None:
        self._mode_published = self._mpc.mode
        self._pub_mode.publish(String(data=self._mode_published))

    # --- diagnostics ------------------------------------------------------------------------

    def _publish_diagnostics(self) -> None:
        if self._stale:
            level, text = diag.ERROR, 'stale measurements: holding'
        elif not self._initialised:
            level, text = diag.WARN, 'waiting for joint_states'
        elif self._status != 0:
            level, text = diag.WARN, f'fallback (status {self._status})'
        elif self._drops.count != self._diag_drops:
            level, text = diag.WARN, 'running; dropped inputs in the last second'
        elif self._softened != self._diag_softened:
            level, text = diag.WARN, 'running; softened tension limits in the last second'
        else:
            level, text = diag.OK, 'running'
        w = self._mpc.weights
        values = {
            'mode': self._mpc.mode, 'pending': self._mpc.pending or '',
            'formulation': self._cfg.formulation, 'steps': self._step_stats.count,
            'solve_ms_last': self._qp_stats.last * 1e3, 'solve_ms_max': self._qp_stats.max * 1e3,
            'step_ms_last': self._step_stats.last * 1e3, 'step_ms_max': self._step_stats.max * 1e3,
            'step_ms_mean': self._step_stats.mean * 1e3,
            'iterations': self._iterations, 'status': self._status, 'fallbacks': self._fallbacks,
            'deadline_misses': self._step_stats.misses,
            'dropped_inputs': self._drops.count, 'last_drop': self._drops.last_reason,
            'stale_events': self._stale_events, 'stamp_resyncs': self._stamps.resyncs,
            'rejected_parameter_sets': self.rejected_parameter_sets,
            'reference_clamped': self._builder.clamped_total,
            'reference_late': self._ref_late, 'refused_references': self._refs_refused,
            'estimator_resets': self._est_resets,
            'softened_steps': self._softened, 'max_slack': self._max_slack,
            'last_slack': self._last_slack,
            'q_diag': list(w.q), 'r_diag': list(w.r),
            'preview_chunks': self._previews.chunks_built,
            'prepared_ahead': self._mpc.ahead_steps,
            'prepared_ahead_misses': self._mpc.ahead_misses,
            'prepare_ms_last': self._mpc.prepare_s * 1e3,
            'prepare_priority_refused': self._off_path.refused,
            **self._rx_latency.summary('input_latency'),
            **self._tx_latency.summary('setpoint_latency'),
            **proc.scheduling_status(),
        }
        self._diag_drops = self._drops.count
        self._diag_softened = self._softened
        st = diag.diagnostic_status(f'{self.get_name()}: MPC', 'controller', level, text, values)
        self._pub_diag.publish(diag.diagnostic_array(self, [st]))


def main(args: list[str] | None = None) -> int:
    """Run the mpc_controller node (``ros2 run tensegrity_mpc mpc_controller``)."""
    limit_blas_threads()
    return proc.run_node(MPCController, args, NODE_NAME)


if __name__ == '__main__':
    raise SystemExit(main())
