# SPDX-License-Identifier: Apache-2.0
"""``plant_sim`` node: the simulated rig, and the clock of the loop.

Steps :class:`tensegrity_sim.plant.Plant` every ``sample_time`` with the latest motor command
(zero-order hold) and publishes ``joint_states``; its actuator-side safety (watchdog, clamps,
tension and swing guards, the external torque's timeout) is independent of the controller:
doc/ros.md, "plant_sim".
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
from std_msgs.msg import Float64, Float64MultiArray

from tensegrity_mpc import model as M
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
    TOPIC_EXTERNAL_TORQUE,
    TOPIC_GROUND_TRUTH,
    TOPIC_JOINT_STATES,
    TOPIC_MOTOR_VELOCITY,
    TOPIC_PLANT_APPLIED_COMMAND,
)
from tensegrity_mpc.ros.params import ParamSpec
from tensegrity_sim.disturbance import ExternalTorqueInput

NODE_NAME = 'plant_sim'

# Node-level defaults (the plant model's own parameters come from the config files).
NODE_DEFAULTS = {
    'seed': 0,
    'profile': 'realistic',
    'initial_theta': math.pi / 2,
    'initial_tau': [0.0, 0.0],        # [0, 0]: nominal pretension at initial_theta
    'watchdog_cycles': 5,
    'max_motor_velocity': 30.0,
    'publish_ground_truth': True,
    'catch_up_max': 5,
    'external_torque_timeout': 0.5,
    'external_torque_max': 0.1,
    'tension_guard': {'tau_min': 3.0, 'tau_max': 12.0, 'gain': 10.0,
                      'theta_min': math.radians(30.0), 'theta_max': math.radians(150.0),
                      'swing': True, 'swing_tau_min': 1.0, 'swing_tau_max': 13.0,
                      'swing_angle_margin': math.radians(3.0), 'swing_deceleration': 600.0},
}

_SWING_KEYS = ('swing', 'swing_tau_min', 'swing_tau_max', 'swing_angle_margin',
               'swing_deceleration')

SCHEMA = {
    'sample_time': ParamSpec('simulation and publishing period (s)', read_only=True,
                                lo=1e-4, hi=1.0),
    'seed': ParamSpec('seed of the plant noise and mismatch', read_only=True,
                         lo=0, hi=2 ** 31 - 1),
    'profile': ParamSpec('plant profile', read_only=True, choices=('realistic', 'ideal')),
    'initial_theta': ParamSpec('initial angle, rig at rest in equilibrium (rad)',
                                  read_only=True, lo=0.1, hi=3.0),
    'initial_tau': ParamSpec('initial tensions (N); [0, 0] = nominal pretension',
                                read_only=True, length=2),
    'watchdog_cycles': ParamSpec('periods a command is held before the motors are stopped',
                                    lo=1, hi=1000),
    'max_motor_velocity': ParamSpec('motor velocity clamp (pulley rad/s)', lo=0.0, hi=1000.0),
    'publish_ground_truth': ParamSpec('publish plant_sim/ground_truth', read_only=True),
    'catch_up_max': ParamSpec('at most this many missed periods are simulated after a '
                                 'late tick (the rest are dropped and counted)',
                                 lo=0, hi=100),
    'external_torque_timeout': ParamSpec(
        'an external torque not re-sent for this long is released (s); its publisher sends '
        'it at least this often (the experiment node: every sample; by hand: ros2 topic pub '
        '-r 10 or faster); 0 = kept until the next message', lo=0.0, hi=60.0),
    'external_torque_max': ParamSpec('external torques are clamped to +- this (N m)',
                                        lo=1e-6, hi=10.0),
    'tension_guard.tau_min': ParamSpec('tension guard: no paying out below (N)', lo=0.0,
                                          hi=1000.0),
    'tension_guard.tau_max': ParamSpec('tension guard: no winding in above (N)', lo=0.0,
                                          hi=1000.0),
    'tension_guard.gain': ParamSpec('tension guard: allowed velocity per N of margin '
                                       '(rad/s per N)', lo=1e-3, hi=1e4),
    'tension_guard.theta_min': ParamSpec('tension guard: no turning below (rad)', lo=0.0,
                                            hi=math.pi),
    'tension_guard.theta_max': ParamSpec('tension guard: no turning above (rad)', lo=0.0,
                                            hi=math.pi),
    'tension_guard.swing': ParamSpec('swing guard on: scale back commands after which the '
                                        'held end effector would swing out of the band'),
    'tension_guard.swing_tau_min': ParamSpec('swing guard: lowest tension of the predicted '
                                                'swing (N)', lo=0.0, hi=1000.0),
    'tension_guard.swing_tau_max': ParamSpec('swing guard: highest tension of the '
                                                'predicted swing (N)', lo=0.0, hi=1000.0),
    'tension_guard.swing_angle_margin': ParamSpec(
        'swing guard: the swing may leave the angle range where the tension limits hold the '
        'end effector (model.feasible_angle_range) by this much (rad)', lo=0.0, hi=1.0),
    'tension_guard.swing_deceleration': ParamSpec('swing guard: pulley acceleration the '
                                                     'drives surely reach (rad/s^2)', lo=1.0,
                                                     hi=1e6),
}

LATENCY_WINDOW = 20000


class PlantSim(ros_params.CountsRefusedSets, Node):
    """Simulated rig: steps the Plant every period and publishes its sensors."""

    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **kwargs)
        defaults = ros_params.merge_defaults(NODE_DEFAULTS, load_params(NODE_NAME))
        params = ros_params.declare_from_defaults(self, defaults, SCHEMA)
        self._ts = float(params['sample_time'])
        self._watchdog_cycles = int(params['watchdog_cycles'])
        self._vmax = float(params['max_motor_velocity'])
        self._catch_up_max = int(params['catch_up_max'])
        self._mech = M.MechanismParams.from_dict(params['mechanism'])
        self._limits = M.TensionLimits(**params['limits'])
        # The measurement is this old when the command it answers starts to act.
        self._delay = int(params.get('delay_samples', 0)) * self._ts
        try:
            self._guard, self._swing = self._make_guards(dict(params['tension_guard']))
        except ValueError as exc:
            raise M.ConfigError(f'plant_sim.{exc}') from None
        self._guard_cfg = dict(params['tension_guard'])
        try:
            self._torque_in = ExternalTorqueInput(params['external_torque_max'],
                                                  params['external_torque_timeout'])
        except ValueError as exc:
            raise M.ConfigError(f'plant_sim.{exc}') from None
        self._torque_counts = (0, 0)      # (clamped, released) at the last diagnostics
        self._guard_limited = 0
        self._swing_limited = 0
        self.add_on_set_parameters_callback(self._on_set)
        self.add_post_set_parameters_callback(self._post_set)

        self._plant = self._make_plant(params)

        self._pub_js = self.create_publisher(JointState, TOPIC_JOINT_STATES, qos.SENSOR_QOS)
        self._pub_gt = (self.create_publisher(JointState, TOPIC_GROUND_TRUTH, qos.SENSOR_QOS)
                        if params['publish_ground_truth'] else None)
        # What each period ran on, for the record (as hw_interface's): the controller's
        # topic cannot say which period a command reached, nor that the plant held the last
        # one through a stall or its watchdog or guard changed it (doc/identification.md).
        self._pub_applied = self.create_publisher(JointState, TOPIC_PLANT_APPLIED_COMMAND,
                                                  qos.INFO_QOS)
        self._pub_diag = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS,
                                               qos.DIAGNOSTICS_QOS)
        self.create_subscription(Float64MultiArray, TOPIC_MOTOR_VELOCITY, self._on_command,
                                 qos.COMMAND_QOS)
        self.create_subscription(Float64, TOPIC_EXTERNAL_TORQUE, self._on_torque,
                                 qos.COMMAND_QOS)

        self._drops = diag.DropCounter(self)
        # Run after each command taken: in a composed process the end of a sample's chain,
        # where a node sharing the thread may do its work off the sample's path.
        self.after_command: list[Callable[[], None]] = []
        self._cmd = np.zeros(2)
        self._cmd_fresh = False
        self._have_cmd = False
        self._cycles_without_cmd = 0
        self._watchdog_tripped = False
        self._watchdog_trips = 0
        self._clamped = 0
        self._ext_torque = 0.0
        self._tau_meas = (math.nan, math.nan)   # tensions of the last published sample
        self._theta_meas = math.nan
        self._theta_dot_meas = math.nan
        self._motor_velocity_meas = (0.0, 0.0)
        self._k = 0                    # samples published
        self._late_ticks = 0
        self._dropped_periods = 0
        self._held_periods = 0          # periods stepped without a fresh command
        self._late_commands = 0         # commands that came after their sample's period
        self._tick_stats = diag.TimingStats(self._ts)
        # Longest time between two timer callbacks in the current diagnostics window (a
        # stalled process shows here even when the catch-up hides it from the stamps).
        self._last_tick: float | None = None
        self._tick_gap_max = 0.0
        self._latency = diag.LatencyWindow(LATENCY_WINDOW)
        # sample stamp -> first command at the actuator side (steady clock, due time of the
        # sample): issue 7's latency without an observer's own receive delay
        self._stamp_latency = diag.LatencyWindow(LATENCY_WINDOW)
        self._last_due = 0.0
        self._last_pub_steady: float | None = None
        self._latency_pending = False
        self._diag_counts = (0, 0, 0, 0)    # (late ticks, drops, guard, swing) at the last report

        steady = Clock(clock_type=ClockType.STEADY_TIME)
        # Anchor: sample k is stamped t0 + k Ts (ROS time), due at s0 + k Ts (steady), on the
        # timer's own schedule (its first call is due at s0 + Ts). Anchored at "now" after
        # the timer, a process held up for more than the tick's 0.01-period tolerance
        # between the two (70 us) saw every tick a hair before its due time for the whole
        # run: each sample went out stamped one period old, and nearly every command counted
        # late (one make demo track_5s in 13, 2026-12-24). Anchored before the timer, every
        # tick started ~0.25 ms after its own stamp.
        self._timer = self.create_timer(self._ts, self._tick, clock=steady)
        self._t0_ns, self._s0 = self._timer_anchor()
        self._steady_start = self._s0   # not re-anchored: the real-time factor's base
        self._publish_sample()
        self.create_timer(1.0, self._publish_diagnostics, clock=steady)
        self.get_logger().info(
            f'plant_sim: Ts {self._ts * 1e3:.1f} ms, profile {params["profile"]}, seed '
            f'{params["seed"]}, theta0 {math.degrees(params["initial_theta"]):.1f} deg, '
            f'watchdog {self._watchdog_cycles} cycles, |cmd| <= {self._vmax} rad/s')

    # --- set-up -----------------------------------------------------------------------------

    def _make_plant(self, params: dict):
        from tensegrity_sim.plant import Plant, PlantConfig
        p = M.MechanismParams.from_dict(params['mechanism'])
        limits = M.TensionLimits(**params['limits'])
        cfg = PlantConfig.from_params(params, profile=params['profile'])
        plant = Plant(p, cfg, seed=int(params['seed']))
        theta0 = float(params['initial_theta'])
        tau0 = np.asarray(params['initial_tau'], dtype=float)
        if not np.any(tau0):
            from tensegrity_mpc.experiments.definitions import pretension_lambda
            tau0 = M.tensions_for_lambda(p, theta0, pretension_lambda(p, theta0, limits))
        elif not (np.all(np.isfinite(tau0)) and np.all(tau0 > 0.0)
                  and np.all(tau0 <= 2.0 * limits.tau_max)):
            # outside the limits is allowed (fault experiments), absurd values are not
            raise M.ConfigError(f'initial_tau must be [0, 0] or two tensions in (0, '
                                f'{2.0 * limits.tau_max:g}] N, got {tau0.tolist()}')
        plant.reset_equilibrium(theta=theta0, tau=tau0)
        return plant

    def _on_set(self, parameters):
        guard = {}
        torque = {'external_torque_max': self._torque_in.max_torque,
                  'external_torque_timeout': self._torque_in.timeout}
        torque_set = False
        for prm in parameters:
            if prm.name in torque:
                torque[prm.name] = prm.value
                torque_set = True
            if prm.name == 'watchdog_cycles' and int(prm.value) < 1:
                return ros_params.rejected(f'watchdog_cycles must be >= 1, got {prm.value!r}')
            if prm.name == 'max_motor_velocity' and not (math.isfinite(prm.value)
                                                         and prm.value >= 0.0):
                return ros_params.rejected(f'max_motor_velocity must be finite and >= 0, got '
                                   f'{prm.value!r}')
            if prm.name.startswith('tension_guard.'):
                guard[prm.name.split('.', 1)[1]] = prm.value
        if guard:
            try:
                self._guard_with(guard)
            except ValueError as exc:
                return ros_params.rejected(str(exc))
        if torque_set:
            try:
                # the range check lets NaN through
                ExternalTorqueInput(torque['external_torque_max'],
                                    torque['external_torque_timeout'])
            except ValueError as exc:
                return ros_params.rejected(str(exc))
        return ros_params.accepted()

    def _make_guards(self, cfg: dict):
        """Return (TensionGuard, SwingGuard or None) for a ``tension_guard`` section."""
        from tensegrity_hw.safety import SwingGuard, TensionGuard
        guard = TensionGuard(**{k: float(v) for k, v in cfg.items() if k not in _SWING_KEYS})
        # Beyond the feasible range no set-point inside the limits has a restoring torque
        # (it needs tau_2 / tau_1 beyond tan(theta / 2)): a rig let go there stays there, one
        # cable low, and a push slackens it. The swing may only just leave the range.
        lo, hi = M.feasible_angle_range(self._limits)
        margin = float(cfg['swing_angle_margin'])
        # Built (so validated) even when off, so switching it on cannot fail.
        swing = SwingGuard.for_mechanism(
            self._mech, self._ts, tau_min=float(cfg['swing_tau_min']),
            tau_max=float(cfg['swing_tau_max']), theta_min=lo - margin, theta_max=hi + margin,
            deceleration=float(cfg['swing_deceleration']))
        return guard, (swing if cfg['swing'] else None)

    def _guard_with(self, changes: dict):
        cur = dict(self._guard_cfg)
        cur.update(changes)
        return self._make_guards(cur), cur

    def _post_set(self, parameters) -> None:
        guard = {}
        for prm in parameters:
            if prm.name == 'watchdog_cycles':
                self._watchdog_cycles = int(prm.value)
            elif prm.name == 'max_motor_velocity':
                self._vmax = float(prm.value)
            elif prm.name == 'external_torque_max':
                self._torque_in.configure(prm.value, self._torque_in.timeout)
            elif prm.name == 'external_torque_timeout':
                self._torque_in.configure(self._torque_in.max_torque, prm.value)
            elif prm.name.startswith('tension_guard.'):
                guard[prm.name.split('.', 1)[1]] = prm.value
        if guard:
            (self._guard, self._swing), self._guard_cfg = self._guard_with(guard)

    # --- inputs -----------------------------------------------------------------------------

    def _on_command(self, msg: Float64MultiArray) -> None:
        try:
            cmd = msgs.array_from_msg(msg, 2, 'motor_velocity_command')
        except msgs.MessageError as exc:
            self._drops.drop('motor_velocity_command', str(exc))
            return
        if self._latency_pending and self._last_pub_steady is not None:
            now = time.monotonic()
            self._latency.append(now - self._last_pub_steady)
            self._stamp_latency.append(now - self._last_due)
            if now - self._last_due > self._ts:
                self._late_commands += 1
            self._latency_pending = False
        clamped = np.clip(cmd, -self._vmax, self._vmax)
        if np.any(clamped != cmd):
            self._clamped += 1
        self._cmd = clamped
        self._cmd_fresh = True
        self._have_cmd = True
        for fn in self.after_command:
            fn()

    def _on_torque(self, msg: Float64) -> None:
        clamped = self._torque_in.clamped
        torque = self._torque_in.offer(msg.data, time.monotonic())
        if torque is None:
            self._drops.drop('external_torque', self._torque_in.last_drop)
            return
        if self._torque_in.clamped != clamped:
            self.get_logger().warning(
                f'external torque {msg.data!r} N m clamped to {torque:g} N m '
                f'(external_torque_max); {self._torque_in.clamped} clamped so far',
                throttle_duration_sec=2.0)
        self._ext_torque = torque
        self._plant.set_external_torque(torque)

    def _expire_torque(self) -> None:
        """Release the external torque if its publisher stopped re-sending it."""
        now = time.monotonic()
        age = self._torque_in.age(now)
        if not self._torque_in.expire(now):
            return
        self._ext_torque = 0.0
        self._plant.set_external_torque(0.0)
        # Once per release (a release needs a new nonzero message first), so never a flood.
        self.get_logger().warning(
            f'external torque released: not re-sent for {age * 1e3:.0f} ms '
            f'(external_torque_timeout {self._torque_in.timeout:g} s; its publisher died or '
            f'publishes too rarely); {self._torque_in.released} released so far')

    # --- the loop ---------------------------------------------------------------------------

    def _applied_command(self) -> np.ndarray:
        """Return the command for the coming period (ZOH, watchdog)."""
        if self._cmd_fresh:
            self._cmd_fresh = False
            self._cycles_without_cmd = 0
            if self._watchdog_tripped:
                self._watchdog_tripped = False
                self.get_logger().info('motor commands are back; watchdog cleared')
        else:
            self._cycles_without_cmd += 1
            if self._have_cmd:
                self._held_periods += 1     # this period runs on an old command (or none)
        if not self._have_cmd:
            return np.zeros(2)
        if self._cycles_without_cmd >= self._watchdog_cycles:
            if not self._watchdog_tripped:
                self._watchdog_tripped = True
                self._watchdog_trips += 1
                self.get_logger().error(
                    f'no motor command for {self._cycles_without_cmd} periods '
                    f'({self._cycles_without_cmd * self._ts * 1e3:.0f} ms): motors stopped')
            return np.zeros(2)
        cmd, limited = self._guard.limit(self._cmd, self._tau_meas, self._theta_meas)
        if limited:
            self._guard_limited += 1
        if self._swing is not None:
            from tensegrity_hw.safety import SwingState
            box = [(max(lo, -self._vmax), min(hi, self._vmax))
                   for lo, hi in self._guard.bounds(self._tau_meas, self._theta_meas)]
            cmd, swung = self._swing.limit(
                cmd, SwingState(self._tau_meas, self._theta_meas, self._theta_dot_meas,
                                self._motor_velocity_meas, self._delay), box)
            if swung:
                self._swing_limited += 1
        return np.asarray(cmd)

    def _timer_anchor(self) -> tuple[int, float]:
        """Return (ROS time ns, monotonic s) one period before the tick timer's next call.

        At start-up that is the timer's creation: its calls are due at creation + k Ts (rcl
        keeps that phase through late calls), and the stamps and due times must follow
        them, whatever held the process up since the timer was created.
        """
        until_ns = self._timer.time_until_next_call()
        mono = time.monotonic()
        ros_ns = self.get_clock().now().nanoseconds
        if until_ns is None:            # cancelled meanwhile (never at start-up)
            return ros_ns, mono
        # time_until_next_call counts from just before `mono`: the error is that call's cost
        offset = until_ns * 1e-9 - self._ts
        return ros_ns + int(round(offset * 1e9)), mono + offset

    def _tick(self) -> None:
        start = time.monotonic()
        if self._last_tick is not None:
            self._tick_gap_max = max(self._tick_gap_max, start - self._last_tick)
        self._last_tick = start
        # Periods elapsed since the anchor; the tolerance covers the timer created a few
        # microseconds before the anchor.
        due = int((start - self._s0) / self._ts + 0.01)
        behind = due - self._k
        if behind < 1:
            # A queued tick after a stall, not due yet: stepping now would stamp a sample a
            # period ahead of the clock.
            return
        if behind > 1:
            self._late_ticks += 1
        n_steps = min(behind, 1 + self._catch_up_max)
        self._dropped_periods += max(0, behind - n_steps)
        if behind == 1:
            # Not after a stall: the torque messages that came meanwhile are still queued
            # behind this tick, and a live push would be released.
            self._expire_torque()
        applied = []
        for _ in range(n_steps):
            cmd = self._applied_command()
            self._plant.step(cmd)
            applied.append(cmd)
            self._k += 1
        if behind > n_steps:
            # Re-anchor so that stamps stay t0 + k Ts and the schedule follows real time.
            self._s0 += (behind - n_steps) * self._ts
            self._t0_ns += int(round((behind - n_steps) * self._ts * 1e9))
        self._publish_sample()
        # after the sample: the controller waits for that one, the record can wait
        k0 = self._k - n_steps
        for i, cmd in enumerate(applied):
            self._pub_applied.publish(msgs.applied_command_msg(self._stamp_ns(k0 + i), cmd))
        self._tick_stats.add(time.monotonic() - start)

    def _stamp_ns(self, k: int) -> int:
        return self._t0_ns + int(round(k * self._ts * 1e9))

    def _publish_sample(self) -> None:
        stamp_ns = self._stamp_ns(self._k)
        t = stamp_ns * 1e-9
        m = self._plant.measure()
        self._tau_meas = (float(m.tau[0]), float(m.tau[1]))
        self._theta_meas = float(m.theta)
        self._theta_dot_meas = float(m.theta_dot)
        self._motor_velocity_meas = (float(m.rho_dot[0]) / self._mech.R,
                                     float(m.rho_dot[1]) / self._mech.R)
        msg = msgs.joint_state_msg(t, m.theta, m.rho, m.theta_dot, m.rho_dot, m.tau, 0.0)
        msg.header.stamp = msgs.ns_to_stamp(stamp_ns)
        self._pub_js.publish(msg)
        self._last_pub_steady = time.monotonic()
        self._last_due = self._s0 + self._k * self._ts
        self._latency_pending = True
        if self._pub_gt is not None:
            gt = msgs.state_to_joint_state(t, self._plant.true_state, self._plant.true_tensions,
                                         self._plant.external_torque)
            gt.header.stamp = msg.header.stamp
            self._pub_gt.publish(gt)

    # --- diagnostics ------------------------------------------------------------------------

    def latency_summary(self) -> dict:
        """Return sample -> command latency statistics (ms) seen by the plant."""
        return diag.latency_summary(self._latency)

    def _publish_diagnostics(self) -> None:
        if self._watchdog_tripped:
            level, text = diag.ERROR, (f'command watchdog: no motor command for '
                                     f'{self._cycles_without_cmd} periods, motors stopped')
        elif not self._have_cmd:
            level, text = diag.WARN, 'waiting for motor commands (motors stopped)'
        elif (self._guard_limited, self._swing_limited) != self._diag_counts[2:]:
            g = self._guard
            swing = ('' if self._swing is None else
                     f', swing [{self._swing.tau_min:g}, {self._swing.tau_max:g}] N')
            level, text = diag.WARN, ('tension guard limited motor commands in the last second '
                                    f'(band [{g.tau_min:g}, {g.tau_max:g}] N{swing})')
        elif (self._torque_in.clamped, self._torque_in.released) != self._torque_counts:
            level, text = diag.WARN, ('external torque clamped or released (not re-sent) in the '
                                    'last second')
        elif (self._late_ticks, self._drops.count) != self._diag_counts[:2]:
            level, text = diag.WARN, 'running; late ticks or dropped inputs in the last second'
        else:
            level, text = diag.OK, 'running'
        values = {
            'samples': self._k, 'sample_time_ms': self._ts * 1e3,
            'watchdog_tripped': self._watchdog_tripped, 'watchdog_trips': self._watchdog_trips,
            'cycles_without_command': self._cycles_without_cmd,
            'command': self._cmd.tolist(), 'clamped_commands': self._clamped,
            'dropped_inputs': self._drops.count, 'last_drop': self._drops.last_reason,
            'rejected_parameter_sets': self.rejected_parameter_sets,
            'late_ticks': self._late_ticks, 'dropped_periods': self._dropped_periods,
            'held_periods': self._held_periods, 'late_commands': self._late_commands,
            # simulated vs steady time since the first tick: the plant's real-time factor
            # over any window is d(simulated_s) / d(elapsed_s) (dropped periods lower it)
            'simulated_s': self._k * self._ts,
            'elapsed_s': time.monotonic() - self._steady_start,
            'deadline_misses': self._tick_stats.misses,
            'tick_ms_last': self._tick_stats.last * 1e3, 'tick_ms_max': self._tick_stats.max * 1e3,
            'tick_gap_ms_max': self._tick_gap_max * 1e3,
            'tension_guard_limited': self._guard_limited,
            'swing_guard_limited': self._swing_limited,
            'swing_guard': self._swing is not None,
        }
        values.update(self._torque_in.counters())
        values.update(self.latency_summary())
        values.update(self._stamp_latency.summary('stamp_latency'))
        self._tick_gap_max = 0.0
        values.update(proc.scheduling_status())
        self._diag_counts = (self._late_ticks, self._drops.count, self._guard_limited,
                             self._swing_limited)
        self._torque_counts = (self._torque_in.clamped, self._torque_in.released)
        st = diag.diagnostic_status(f'{self.get_name()}: simulated rig', 'plant_sim', level, text,
                                  values)
        self._pub_diag.publish(diag.diagnostic_array(self, [st]))

    def destroy_node(self) -> None:
        """Log the latency summary, then destroy the node."""
        diag.log_latency_at_exit(self, 'sample -> motor command', self.latency_summary(),
                               f'late ticks {self._late_ticks}, watchdog trips '
                               f'{self._watchdog_trips}')
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    """Run the plant_sim node (``ros2 run tensegrity_mpc plant_sim``)."""
    limit_blas_threads()
    return proc.run_node(PlantSim, args, NODE_NAME)


if __name__ == '__main__':
    raise SystemExit(main())
