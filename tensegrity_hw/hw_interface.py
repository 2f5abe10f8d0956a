# SPDX-License-Identifier: Apache-2.0
"""``hw_interface`` lifecycle node: the real rig (or its emulation) in place of ``plant_sim``.

Same topics, units and period as ``plant_sim``: publishes ``joint_states`` every SYNC cycle
(7 ms) while active, applies ``motor_velocity_command``. The CAN work lives in
:class:`tensegrity_hw.rig.Rig`; this node owns the bus, parameters, services, diagnostics.
What each transition and service does, and when it fails: doc/hardware.md, "Lifecycle and
CiA 402".
"""

from __future__ import annotations

import logging
import math
import sys
import threading
import time
from typing import Any, Optional

import can
from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
from rclpy._rclpy_pybind11 import RCLError
from rclpy.clock import Clock, ClockType
from rclpy.lifecycle import Node as LifecycleNode
from rclpy.lifecycle import State as LcState
from rclpy.lifecycle import TransitionCallbackReturn
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray
from std_srvs.srv import Trigger

from tensegrity_hw.errors import HwConfigError, HwError
from tensegrity_hw.rig import Phase, Rig, RigConfig, RigSample
from tensegrity_hw.virtual_bus import open_bus
from tensegrity_mpc.config import config_file, load_params
from tensegrity_mpc.model import ConfigError
from tensegrity_mpc.ros import diagnostics as diag
from tensegrity_mpc.ros import messages as msgs
from tensegrity_mpc.ros import (
    params,
    qos,
)
from tensegrity_mpc.ros import process as proc
from tensegrity_mpc.ros._threads import limit_blas_threads
from tensegrity_mpc.ros.names import (
    TOPIC_APPLIED_COMMAND,
    TOPIC_DIAGNOSTICS,
    TOPIC_EXTERNAL_TORQUE,
    TOPIC_GROUND_TRUTH,
    TOPIC_JOINT_STATES,
    TOPIC_MOTOR_VELOCITY,
)
from tensegrity_sim.disturbance import ExternalTorqueInput

NODE_NAME = 'hw_interface'
LATENCY_WINDOW = 20000                # command latencies kept for the p99
EMULATION_SWITCH_INTERVAL = 0.0005   # s, the GIL hand-off while devices are emulated here
# Python loggers of the driver and emulation classes (no rclpy there): routed to the node's
# ROS logger, so that 'safety trip: ...' has the ROS format, severity and destinations.
PY_LOGGERS = ('tensegrity_hw', 'tensegrity_sim')


class _RosLogHandler(logging.Handler):
    """Forward Python ``logging`` records to the newest hw_interface's rclpy logger.

    One handler per process (:data:`_LOG_HANDLER`), pointed at the node built last and
    released by its ``destroy_node``; without a node the records propagate as usual.
    """

    def __init__(self) -> None:
        super().__init__()
        self.owner: Optional[object] = None
        self._ros = None

    def attach(self, node) -> None:
        self.owner, self._ros = node, node.get_logger()
        for name in PY_LOGGERS:
            py = logging.getLogger(name)
            if self not in py.handlers:
                py.addHandler(self)
            py.setLevel(logging.INFO)
            py.propagate = False

    def detach(self, node) -> None:
        if self.owner is not node:
            return
        self.owner = self._ros = None
        for name in PY_LOGGERS:
            py = logging.getLogger(name)
            py.removeHandler(self)
            py.propagate = True

    def emit(self, record: logging.LogRecord) -> None:
        if self._ros is None:
            return
        try:
            text = record.getMessage()
            if record.exc_info:
                text += '\n' + logging.Formatter().formatException(record.exc_info)
            if record.levelno >= logging.ERROR:
                self._ros.error(text)
            elif record.levelno >= logging.WARNING:
                self._ros.warning(text)
            elif record.levelno >= logging.INFO:
                self._ros.info(text)
            else:
                self._ros.debug(text)
        except Exception:  # noqa: BLE001 - logging must never raise into the cycle
            self.handleError(record)


_LOG_HANDLER = _RosLogHandler()


def default_params() -> dict[str, Any]:
    """Return the shipped parameters (mechanism.yaml + hw.yaml) as the node would see them."""
    return load_params(NODE_NAME, [config_file('mechanism.yaml'), config_file('hw.yaml')])


class HwInterface(LifecycleNode):
    """Lifecycle node around :class:`Rig`."""

    def __init__(self, **kwargs: Any) -> None:
        super().__init__(NODE_NAME, **kwargs)
        _LOG_HANDLER.attach(self)
        self._params = params.declare_from_defaults(self, default_params(), {})
        try:
            self._cfg = RigConfig.from_params(self._params)
        except HwConfigError as exc:
            raise ConfigError(str(exc)) from None      # one line and exit 2 (run_node)
        self._emu = None
        self._torque_in: Optional[ExternalTorqueInput] = None
        self._bus: Optional[can.BusABC] = None
        self._rig: Optional[Rig] = None
        self._stamp_offset = 0.0
        self._drops = 0
        self._unpublished = 0      # samples not every device answered in time (stale data)
        # How the loop ran, as plant_sim counts it (analysis/loop_quality.py reads both): the
        # samples published, and for each one the first command after it: its latency from
        # the sample's SYNC, late when it came after the next SYNC (it acts a period later).
        self._samples = 0
        self._late_commands = 0
        self._due: Optional[float] = None        # SYNC time of the sample not yet answered
        self._stamp_latency = diag.LatencyWindow(LATENCY_WINDOW)
        self._lock = threading.Lock()
        self._pub_js = self.create_publisher(JointState, TOPIC_JOINT_STATES, qos.SENSOR_QOS)
        # What each SYNC's RPDOs carried, for the record: the controller's command reaches
        # the drives at the first SYNC after it arrives, one or two samples after the one it
        # answered, and only this cycle knows which (doc/identification.md).
        self._pub_applied = self.create_publisher(JointState, TOPIC_APPLIED_COMMAND,
                                                  qos.profile('info'))
        self._pub_diag = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS,
                                               qos.DIAGNOSTICS_QOS)
        self.create_subscription(Float64MultiArray, TOPIC_MOTOR_VELOCITY, self._on_command,
                                 qos.COMMAND_QOS)
        for name, fn in (('init', self._srv_init), ('enable', self._srv_enable),
                         ('halt', self._srv_halt), ('recover', self._srv_recover),
                         ('tare', self._srv_tare)):
            self.create_service(Trigger, f'~/{name}', fn)
        self.create_timer(1.0, self._publish_diagnostics)
        self._pub_gt = None
        if self._params['emulate_devices']:
            try:
                self._start_emulation()
            except (HwError, ValueError) as exc:
                raise ConfigError(f'emulation: {exc}') from None
            # the emulated rig's truth, as plant_sim publishes it, and its external torque
            self._pub_gt = self.create_publisher(JointState, TOPIC_GROUND_TRUTH,
                                                 qos.SENSOR_QOS)
            self.create_subscription(Float64, TOPIC_EXTERNAL_TORQUE, self._on_torque,
                                     qos.COMMAND_QOS)
            # The emulated plant runs whatever the lifecycle state (physical time goes on),
            # so the torque's expiry has a timer of its own, on the steady clock.
            self.create_timer(0.01, self._expire_torque,
                              clock=Clock(clock_type=ClockType.STEADY_TIME))
        if self._params['autostart']:
            self._autostart_timer = self.create_timer(0.05, self._autostart)

    # --- emulation ------------------------------------------------------------------------

    def _start_emulation(self) -> None:
        from tensegrity_mpc.model import MechanismParams
        from tensegrity_sim.emulated.rig import EmulatedRig, EmulationConfig
        from tensegrity_sim.plant import Plant, PlantConfig
        if self._params['interface'] != 'virtual':
            raise HwError(f"emulate_devices needs interface 'virtual', got "
                          f"{self._params['interface']!r}")
        em = self._params['emulation']
        self._torque_in = ExternalTorqueInput(em['external_torque_max'],
                                              em['external_torque_timeout'])
        plant_params = load_params('plant_sim', [config_file('mechanism.yaml'),
                                                 config_file('plant.yaml')])
        plant = Plant(MechanismParams.from_dict(self._params['mechanism']),
                      PlantConfig.from_params(plant_params, profile=em['profile']),
                      seed=int(em['seed']))
        th = float(em['initial_theta'])
        tau = float(em['initial_tension'])
        plant.reset_equilibrium(th, np.array([tau * math.cos(th / 2), tau * math.sin(th / 2)]))
        c = self._cfg
        # The emulated devices answer a SYNC from this process's threads, which share the GIL
        # with the rig cycle and the executor: at Python's default 5 ms switch interval a
        # busy executor keeps them from answering within the 2 ms receive window (without
        # real-time scheduling, 13 % of an identify run's samples came late, not published).
        # Real devices answer in well under a millisecond.
        sys.setswitchinterval(min(sys.getswitchinterval(), EMULATION_SWITCH_INTERVAL))
        self._emu = EmulatedRig(EmulationConfig(
            channel=self._params['channel'], drive_ids=tuple(d.node_id for d in c.drives),
            sensor_id=c.sensor_node_id, eds_path=c.eds_path, dbc_path=c.dbc_path,
            units=tuple(d.units for d in c.drives), encoder=c.encoder, period=c.sync_period,
            supports_csv=bool(em['supports_csv']), brake=bool(em['brake'])), plant).start()
        self.get_logger().info(f'emulated drives + sensor board on virtual channel '
                               f'{self._params["channel"]!r} (plant {em["profile"]}, seed '
                               f'{em["seed"]})')

    def _autostart(self) -> None:
        self._autostart_timer.cancel()
        if self.trigger_configure() != TransitionCallbackReturn.SUCCESS:
            return
        if proc.stop_requested():
            # Ctrl-C while configure waited for the devices (up to boot_timeout): do not go
            # on to enable the drives just to quick-stop them in destroy_node.
            self.get_logger().info('stop requested during configure: not activating')
            return
        self.trigger_activate()

    # --- transitions ----------------------------------------------------------------------

    def on_configure(self, state: LcState) -> TransitionCallbackReturn:
        """Open the bus and configure every node; FAILURE leaves the node unconfigured."""
        p = self._params
        kwargs: dict[str, Any] = {'interface': p['interface'], 'channel': p['channel']}
        if p['interface'] not in ('virtual', 'socketcan'):
            kwargs['bitrate'] = int(p['bitrate'])
        try:
            self._bus = open_bus(**kwargs)
        except (can.CanError, OSError, ValueError) as exc:
            self.get_logger().error(f'configure: cannot open CAN {kwargs}: {exc}')
            return TransitionCallbackReturn.FAILURE
        self._rig = Rig(self._bus, self._cfg)
        try:
            self._rig.configure()
        except HwError as exc:
            self.get_logger().error(f'configure failed: {exc}')
            self._close_bus()
            return TransitionCallbackReturn.FAILURE
        self.get_logger().info(f'configured: drives in mode {self._rig.modes}')
        return TransitionCallbackReturn.SUCCESS

    def on_activate(self, state: LcState) -> TransitionCallbackReturn:
        """Start the cycle and enable operation; FAILURE quick-stops and stays inactive."""
        assert self._rig is not None
        self._stamp_offset = self.get_clock().now().nanoseconds * 1e-9 - time.monotonic()
        self._rig.set_on_sample(self._on_sample)
        try:
            self._rig.activate()
        except HwError as exc:
            self.get_logger().error(f'activate failed: {exc}')
            self._rig.emergency_stop()
            return TransitionCallbackReturn.FAILURE
        self.get_logger().info('active: drives enabled, commands applied')
        return super().on_activate(state)

    def on_deactivate(self, state: LcState) -> TransitionCallbackReturn:
        """Zero velocity, quick stop, disable operation (a drive in FAULT counts as stopped).

        ERROR if the drives do not get there: the rig has already stopped applying commands,
        so staying active would be a half state; on_error quick-stops, closes the bus and
        leaves the node unconfigured, from where configure starts again.
        """
        assert self._rig is not None
        try:
            self._rig.deactivate()
        except HwError as exc:
            self.get_logger().error(f'deactivate failed: {exc}')
            return TransitionCallbackReturn.ERROR
        return super().on_deactivate(state)

    def on_cleanup(self, state: LcState) -> TransitionCallbackReturn:
        """Disable, NMT stop, close the bus."""
        self._close_bus()
        return TransitionCallbackReturn.SUCCESS

    def on_shutdown(self, state: LcState) -> TransitionCallbackReturn:
        """Quick stop, then as cleanup."""
        if self._rig is not None:
            self._rig.emergency_stop()
        self._close_bus()
        return TransitionCallbackReturn.SUCCESS

    def on_error(self, state: LcState) -> TransitionCallbackReturn:
        """Best-effort quick stop, close the bus, go to unconfigured."""
        self.get_logger().error('error processing: quick stop')
        if self._rig is not None:
            self._rig.emergency_stop()
        self._close_bus()
        return TransitionCallbackReturn.SUCCESS

    def _close_bus(self) -> None:
        if self._rig is not None:
            try:
                self._rig.cleanup()
            except Exception as exc:  # noqa: BLE001 - closing must go on
                self.get_logger().error(f'cleanup: {exc}')
            self._rig = None
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    def destroy_node(self) -> None:
        """Stop the rig and the emulation, then destroy the node."""
        if self._rig is not None:
            self._rig.emergency_stop()
        self._close_bus()
        if self._emu is not None:
            self._emu.close()
            self._emu = None
        _LOG_HANDLER.detach(self)
        super().destroy_node()

    # --- data -----------------------------------------------------------------------------

    def _on_sample(self, s: RigSample) -> None:
        """Publish joint_states (cycle thread) while active."""
        rig = self._rig
        if rig is None or rig.phase is not Phase.ACTIVE or not self.context.ok():
            return
        try:
            msg = msgs.joint_state_msg(s.t + self._stamp_offset, s.theta, s.rho, s.theta_dot,
                                     s.rho_dot, s.tau)
            self._pub_applied.publish(self._applied_msg(rig, s, msg))
            if not s.fresh:
                # A device's answer to this SYNC came after the receive window: what the
                # rig holds is (partly) the previous SYNC's sample, and stamped with this
                # one it would be a sample taken 7 ms earlier than it says. Lost, as
                # plant_sim loses a sample it could not publish in time; the safety
                # monitor's stale trip still counts it.
                self._unpublished += 1
                return
            self._pub_js.publish(msg)
            self._samples += 1
            self._due = s.t
            truth = self._emu.truth_at(s.t) if self._pub_gt is not None else None
            if truth is not None:
                gt = msgs.state_to_joint_state(0.0, truth[0], truth[1], truth[2])
                gt.header.stamp = msg.header.stamp
                self._pub_gt.publish(gt)
        except RCLError:
            pass        # context shut down under the cycle thread (Ctrl-C): destroy follows

    @staticmethod
    def _applied_msg(rig: Rig, s: RigSample, js: JointState) -> JointState:
        """Return the velocities sent with the SYNC of ``s``, applied by the drives from it on.

        Rounded to each drive's velocity unit, as the RPDO carried them; stamped as that
        SYNC's ``joint_states`` (the sample taken before they act).
        """
        return msgs.applied_command_msg(
            msgs.stamp_to_ns(js.header.stamp),
            [d.cfg.units.velocity_from_drive(d.cfg.units.velocity_to_drive(v))
             for d, v in zip(rig.drives, s.command, strict=True)])

    def _on_torque(self, msg: Float64) -> None:
        # As plant_sim: clamped to emulation.external_torque_max, released after
        # emulation.external_torque_timeout without a new message (tensegrity_sim.disturbance).
        tin = self._torque_in
        if self._emu is None or tin is None:
            self._drops += 1
            return
        clamped = tin.clamped
        torque = tin.offer(msg.data, time.monotonic())
        if torque is None:
            self._drops += 1
            return
        if tin.clamped != clamped:
            self.get_logger().warning(
                f'external torque {msg.data!r} N m clamped to {torque:g} N m '
                f'(emulation.external_torque_max); {tin.clamped} clamped so far',
                throttle_duration_sec=2.0)
        self._emu.set_external_torque(torque)

    def _expire_torque(self) -> None:
        tin = self._torque_in
        if self._emu is None or tin is None:
            return
        now = time.monotonic()
        age = tin.age(now)
        if tin.expire(now):
            self._emu.set_external_torque(0.0)
            self.get_logger().warning(
                f'external torque released: not re-sent for {age * 1e3:.0f} ms '
                f'(emulation.external_torque_timeout {tin.timeout:g} s); {tin.released} '
                f'released so far')

    def _on_command(self, msg: Float64MultiArray) -> None:
        v = list(msg.data)
        if len(v) != 2 or not all(math.isfinite(x) for x in v):
            self._drops += 1
            self.get_logger().warning(f'dropped malformed motor_velocity_command {v!r}',
                                      throttle_duration_sec=1.0)
            return
        if self._rig is not None and self._rig.phase is Phase.ACTIVE:
            self._rig.set_command((v[0], v[1]))
            due, self._due = self._due, None
            if due is not None:
                latency = time.monotonic() - due
                self._stamp_latency.append(latency)
                if latency > self._cfg.sync_period:
                    self._late_commands += 1

    # --- services -------------------------------------------------------------------------

    def _call(self, what: str, op: str, fn, response: Trigger.Response) -> Trigger.Response:
        """Run ``fn`` for service ``what`` (rig operation ``op``); reply '<what>: <text>'."""
        if self._rig is None:
            response.success, response.message = False, f'{what}: not configured'
            return response
        try:
            out = fn()
        except HwError as exc:
            text = str(exc)
            if text.startswith(f'{op}: '):        # the rig's own messages name the operation
                text = text[len(op) + 2:]
            response.success, response.message = False, f'{what}: {text}'
            self.get_logger().warning(response.message)
            return response
        response.success = True
        response.message = f'{what}: done' + ('' if out is None else f', {out}')
        self.get_logger().info(response.message)
        return response

    def _srv_init(self, request: Trigger.Request, response: Trigger.Response):
        return self._call('init', 'enable', lambda: self._rig.enable(), response)

    def _srv_enable(self, request: Trigger.Request, response: Trigger.Response):
        return self._call('enable', 'enable', lambda: self._rig.enable(), response)

    def _srv_halt(self, request: Trigger.Request, response: Trigger.Response):
        return self._call('halt', 'halt', lambda: self._rig.halt(), response)

    def _srv_recover(self, request: Trigger.Request, response: Trigger.Response):
        return self._call('recover', 'recover', lambda: self._rig.recover(), response)

    def _srv_tare(self, request: Trigger.Request, response: Trigger.Response):
        def tare() -> str:
            off = self._rig.tare()
            return f'offsets {off[0]:.3f} N, {off[1]:.3f} N'
        return self._call('tare', 'tare', tare, response)

    def _loop_values(self, rig: Rig) -> dict[str, Any]:
        """Return the loop counters under plant_sim's names (analysis/loop_quality.py)."""
        out: dict[str, Any] = {
            'samples': self._samples, 'late_commands': self._late_commands,
            'held_periods': rig.stats.held_commands, 'watchdog_trips': rig.stats.watchdog_trips,
            'safety_trips': rig.safety.trip_count,
            'sample_time_ms': 1e3 * self._cfg.sync_period}
        out.update(self._stamp_latency.summary('stamp_latency'))
        out.update(proc.scheduling_status())
        cycle = rig.cycle_thread_id()
        if cycle is not None:       # the control thread here is the rig's cycle, not this one
            out.update(proc.cpu_wait_status(f'/proc/self/task/{cycle}'))
        return out

    def _publish_diagnostics(self) -> None:
        rig = self._rig
        statuses = []
        if rig is None:
            statuses.append(diag.diagnostic_status(f'{NODE_NAME}: rig', NODE_NAME, 1,
                                                 'not configured', {}))
        else:
            for d in rig.diagnostics():
                values = dict(d['values'])
                if d['name'] == 'rig':
                    values['dropped_commands'] = str(self._drops)
                    values['stale_samples_not_published'] = str(self._unpublished)
                    values.update({k: str(v) for k, v in self._loop_values(rig).items()})
                    if self._torque_in is not None:
                        values.update({k: str(v) for k, v in self._torque_in.counters().items()})
                    emu = self._emu
                    if emu is not None:
                        values.update({'emulation_free_steps': str(emu.free_steps),
                                       'emulation_late_syncs': str(emu.late_syncs),
                                       'emulation_sync_delay_max_ms':
                                           f'{1e3 * emu.sync_delay_max:.1f}'})
                statuses.append(diag.diagnostic_status(f'{NODE_NAME}: {d["name"]}', NODE_NAME,
                                                     d['level'], d['message'], values))
        self._pub_diag.publish(diag.diagnostic_array(self, statuses))


def main(args: list[str] | None = None) -> int:
    """Run the hw_interface node (``ros2 run tensegrity_mpc hw_interface``)."""
    limit_blas_threads()
    return proc.run_node(HwInterface, args, NODE_NAME)


if __name__ == '__main__':
    raise SystemExit(main())
