# SPDX-License-Identifier: Apache-2.0
"""``experiment`` node: play a named experiment on the running graph, record it, exit.

How a user scripts the paper's protocol on the rig (``ros2 run tensegrity_mpc experiment
--ros-args -p experiment:=track_5s``): references, mode switches, the external-torque schedule
and a RunLog of the run. The steps, exit codes and what makes a run degraded: doc/ros.md,
"experiment".
"""

from __future__ import annotations

import contextlib
import json
import math
import os
from pathlib import Path
import time

from diagnostic_msgs.msg import DiagnosticArray
import numpy as np
from rclpy._rclpy_pybind11 import RCLError
from rclpy.clock import Clock, ClockType
from rclpy.duration import Duration
from rclpy.exceptions import InvalidNodeNameException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rclpy.task import Future
from rclpy.validate_node_name import validate_node_name
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray, String
from trajectory_msgs.msg import JointTrajectory

from tensegrity_mpc import model as M
from tensegrity_mpc.analysis.loop_quality import (
    classify,
    degraded_reasons,
    HostCpuSeries,
    loop_summary,
    role_of,
    ROLE_SUFFIXES,
    stall_cause,
    stall_mask,
    stalls,
)
from tensegrity_mpc.analysis.runlog import PHASES, RunLog
from tensegrity_mpc.config import load_params, mechanism_from_params
from tensegrity_mpc.experiments.node_params import CONTROLLER_KEYS, NODE_DEFAULTS
from tensegrity_mpc.ros import diagnostics as diag
from tensegrity_mpc.ros import messages as msgs
from tensegrity_mpc.ros import params as ros_params
from tensegrity_mpc.ros import process as proc
from tensegrity_mpc.ros import qos
from tensegrity_mpc.ros._threads import limit_blas_threads
from tensegrity_mpc.ros.names import (
    TOPIC_DIAGNOSTICS,
    TOPIC_EXTERNAL_TORQUE,
    TOPIC_GROUND_TRUTH,
    TOPIC_JOINT_STATES,
    TOPIC_MODE,
    TOPIC_MOTOR_VELOCITY,
    TOPIC_REFERENCE,
    TOPIC_STEP_INFO,
    TOPIC_TENSION_SETPOINT,
)
from tensegrity_mpc.ros.params import ParamSpec

NODE_NAME = 'experiment'

SCHEMA = {
    'experiment': ParamSpec('named experiment (tensegrity_mpc.experiments.definitions)',
                               read_only=True),
    'output': ParamSpec('RunLog output (.npz)', read_only=True),
    'controller': ParamSpec('name of the MPC node', read_only=True),
    'start_delay': ParamSpec('delay between graph up and experiment start (s)',
                                read_only=True, lo=0.0, hi=60.0),
    'lead': ParamSpec('modes are requested this early (s)', read_only=True,
                         lo=0.0, hi=1.0),
    'reference_lead': ParamSpec('reference segments are published this early (s)',
                                   read_only=True, lo=0.0, hi=5.0),
    'ready_timeout': ParamSpec('time to wait for the graph (s)', read_only=True, lo=0.1,
                                  hi=3600.0),
    'tail': ParamSpec('wait after the end for late messages (s)', read_only=True, lo=0.0,
                         hi=10.0),
    'source': ParamSpec('source of the run', read_only=True,
                           choices=('simulation', 'hardware')),
    'wait_for_nodes': ParamSpec('nodes that must subscribe to joint_states and reference, '
                                   'and report in /diagnostics that they receive them, '
                                   'before the experiment starts (comma-separated)',
                                   read_only=True),
    'experiment_args': ParamSpec('JSON keyword arguments of the experiment factory',
                                    read_only=True),
}

def _check_writable(output: str) -> None:
    """Refuse at start an output the run could not be saved to (not after the run)."""
    parent = Path(output).resolve().parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise M.ConfigError(f'output {output!r}: cannot create {parent} ({exc})') from None
    if not os.access(parent, os.W_OK):
        raise M.ConfigError(f'output {output!r}: {parent} is not writable')


# s: the scheduled torque is re-sent at least this often while samples pause (plant_sim's
# external_torque_timeout is 0.5 s)
_TORQUE_KEEPALIVE = 0.1
# s: at the start and the end, wait at most this long for the loop nodes' next diagnostics
# (published every second) so that the run's counters cover it all
_LOOP_REPORT_WAIT = 1.5
_SETTLE_TIMEOUT = 10.0     # s: start at most this long after the graph is up


class ExperimentNode(Node):
    """Plays one experiment and records it."""

    def __init__(self, **kwargs) -> None:
        super().__init__(NODE_NAME, **kwargs)
        from tensegrity_mpc.control.reference import StateReferenceBuilder
        from tensegrity_mpc.experiments.definitions import build_experiment
        ctrl = load_params('mpc_controller')
        defaults = ros_params.merge_defaults(NODE_DEFAULTS,
                                     {k: v for k, v in ctrl.items() if k in CONTROLLER_KEYS})
        params = ros_params.declare_from_defaults(self, defaults, SCHEMA)
        self._p, self._limits, self._ts = mechanism_from_params(params)
        ref_kw = {k: float(v) for k, v in (params.get('reference') or {}).items()
                  if k in ('pretension', 'margin_fraction', 'max_margin')}
        try:
            exp_args = json.loads(params['experiment_args'] or '{}')
            if not isinstance(exp_args, dict):
                raise ValueError('not a JSON object')
            self._exp = build_experiment(params['experiment'], self._p, self._limits,
                                         ref_kw.get('pretension', 8.6), exp_args)
        except (ValueError, TypeError) as exc:
            raise M.ConfigError(f'experiment {params["experiment"]!r} with experiment_args '
                                f'{params["experiment_args"]!r}: {exc}') from None
        try:
            self._builder = StateReferenceBuilder(self._p, self._limits, self._ts,
                                                  int(params.get('horizon_p', 40)), **ref_kw)
        except ValueError as exc:
            raise M.ConfigError(str(exc)) from None
        try:
            validate_node_name(params['controller'].rsplit('/', 1)[-1])
        except InvalidNodeNameException as exc:
            raise M.ConfigError(f'controller {params["controller"]!r} is not a node name '
                                f'({str(exc).splitlines()[0]})') from None
        self._output = params['output'] or f'{self._exp.name}.npz'
        _check_writable(self._output)
        self._start_delay = float(params['start_delay'])
        self._lead = float(params['lead'])
        self._ref_lead = float(params['reference_lead'])
        self._ready_timeout = float(params['ready_timeout'])
        self._tail = float(params['tail'])
        self._modes = list((params.get('presets') or {}).keys()) or [
            'tracking', 'tracking_fast', 'stiffness']
        self._formulation = params.get('formulation', 'torque')
        if params['source'] not in ('simulation', 'hardware'):
            raise M.ConfigError(f"experiment.source must be 'simulation' or 'hardware', got "
                                f"{params['source']!r}")
        self._wait_for = [n.strip() for n in str(params['wait_for_nodes']).split(',')
                          if n.strip()]
        self._seen_topics: set[str] = set()   # topics this node has received (resolved)
        self._n = int(round(self._exp.duration / self._ts))
        self._log = RunLog.allocate(self._exp.name, self._ts, self._n,
                                    formulation=self._formulation, modes=self._modes,
                                    source=params['source'],
                                    meta={'experiment': self._exp.description,
                                          'extra': self._exp.extra, 'runner': 'graph'})
        self._refs = [self._reference_of(seg) for seg in self._exp.segments]
        # Built now: a 3300-point segment took 16 ms to build (and 6 ms to publish) when it
        # was due, which made it arrive after its start. Thinned where the controller's
        # linear interpolation loses nothing: taking a long message stalls its thread.
        self._ref_msgs = [self._segment_msg(seg) for seg in self._exp.segments]
        self._torque_schedule = bool(self._exp.extra.get('torque_schedule'))
        self._torque_sent: float | None = None
        self._torque_sent_at = 0.0            # steady time of the last send
        self._drops = diag.DropCounter(self)
        self._drops_by: dict[str, int] = {}
        self._gt_torque = np.full(self._n, np.nan)

        self.done = Future()
        self.exit_code = 0
        self._pub_ref = self.create_publisher(JointTrajectory, TOPIC_REFERENCE,
                                              qos.LATCHED_QOS)
        self._pub_torque = (self.create_publisher(Float64, TOPIC_EXTERNAL_TORQUE,
                                                  qos.COMMAND_QOS)
                            if self._torque_schedule else None)
        self.create_subscription(JointState, TOPIC_JOINT_STATES, self._on_js,
                                 qos.SENSOR_LOG_QOS)
        self.create_subscription(JointState, TOPIC_GROUND_TRUTH, self._on_gt,
                                 qos.SENSOR_LOG_QOS)
        # the logger's depth (reliable, 50): a few starved executor turns lose no step
        self.create_subscription(Float64MultiArray, TOPIC_STEP_INFO, self._on_info,
                                 qos.COMMAND_LOG_QOS)
        self.create_subscription(Float64MultiArray, TOPIC_TENSION_SETPOINT, self._on_sp,
                                 qos.COMMAND_LOG_QOS)
        self.create_subscription(Float64MultiArray, TOPIC_MOTOR_VELOCITY, self._on_cmd,
                                 qos.COMMAND_LOG_QOS)
        self.create_subscription(String, TOPIC_MODE, self._on_mode, qos.LATCHED_QOS)
        self.create_subscription(DiagnosticArray, TOPIC_DIAGNOSTICS, self._on_diag,
                                 qos.DIAGNOSTICS_QOS)
        self._params = AsyncParameterClient(self, params['controller'])

        self._t_start: float | None = None   # rig time (s) of sample 0
        self._t_start_ns: int | None = None  # the same, exact (stamps are integer ns)
        self._last_js_ns: int | None = None
        self._t_wait0 = time.monotonic()
        self._last_js_t: float | None = None
        self._stamps = msgs.StampGate()
        self._k_last = -1                    # index of the latest sample
        self._infos = 0
        self._mode_now: str | None = None
        self._next_seg = 0
        self._next_phase = 0
        self._mode_requests: list[dict] = []
        self._pending_mode: Future | None = None
        self._mode_refused: list[str] = []
        self._ref_refused: list[str] = []
        self._ctrl_status = f'{params["controller"].rsplit("/", 1)[-1]}: MPC'
        self._ctrl_refused: int | None = None   # the controller's refused_references
        self._diag: dict[str, dict[str, str]] = {}
        # loop quality: role -> values of its latest status, the baseline, receive times
        self._loop_last: dict[str, dict[str, str]] = {}
        self._loop_first: dict[str, dict[str, str]] = {}
        self._loop_rx: dict[str, float] = {}
        # where stalls came from (issue 18): the host's steal time, the loop threads' run-
        # queue wait per report (role -> [(monotonic, ms)]), each sample's arrival
        self._host = HostCpuSeries()
        self._waits: dict[str, list[tuple[float, float]]] = {}
        self._rx_mono = np.full(self._n, np.nan)
        self._ready_at: float | None = None
        self._settle_base: tuple[dict, float] | None = None
        self._pub_diag = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS,
                                               qos.DIAGNOSTICS_QOS)
        self.create_timer(1.0, self._publish_loop_status,
                          clock=Clock(clock_type=ClockType.STEADY_TIME))
        self._received = np.zeros(self._n, dtype=bool)
        self._end_wall: float | None = None
        self._step_ms: list[float] = []
        self._timer = self.create_timer(0.005, self._poll,
                                        clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.get_logger().info(f'experiment {self._exp.name}: {self._exp.description} '
                               f'({self._exp.duration:g} s, {self._n} samples) -> '
                               f'{self._output}')

    @staticmethod
    def _reference_of(seg):
        from tensegrity_mpc.control.reference import ReferenceTrajectory
        return ReferenceTrajectory(seg.times, seg.joint_names, seg.positions, seg.velocities)

    # --- time bookkeeping -------------------------------------------------------------------

    def _index(self, t: float) -> int:
        return int(round((t - self._t_start) / self._ts))

    def _poll(self) -> None:
        """Start when the graph is up; send segments and modes on time; finish at the end."""
        self._host.sample(time.monotonic())
        if self._t_start is None:
            missing = self._missing_nodes()
            if (self._last_js_t is not None and self._infos >= 3
                    and self._params.services_are_ready() and not missing):
                if self._ready_at is None:
                    self._ready_at = time.monotonic()
                if self._loop_settled():
                    self._start()
            elif time.monotonic() - self._t_wait0 > self._ready_timeout:
                self.get_logger().error(
                    f'graph not up after {self._ready_timeout:g} s (joint_states: '
                    f'{self._last_js_t is not None}, step_info: {self._infos}, parameter '
                    f'services: {self._params.services_are_ready()}, not subscribed yet: '
                    f'{missing or "none"})')
                self._finish(1, save=False)
            return
        if self._last_js_t is None:
            return
        if (self._torque_sent and self._end_wall is None
                and time.monotonic() - self._torque_sent_at > _TORQUE_KEEPALIVE):
            # samples paused (best effort, a starved turn): keep the push alive meanwhile,
            # or the rig side releases it after its external_torque_timeout
            self._pub_torque.publish(Float64(data=float(self._torque_sent)))
            self._torque_sent_at = time.monotonic()
        t_rel = self._last_js_t - self._t_start + self._lead
        t_ref = self._last_js_t - self._t_start + self._ref_lead
        while (self._next_seg < len(self._exp.segments)
               and self._exp.segments[self._next_seg].start <= t_ref + 1e-9):
            self._publish_segment(self._next_seg)
            self._next_seg += 1
        phases = self._exp.phases
        while self._next_phase < len(phases) and phases[self._next_phase].start <= t_rel + 1e-9:
            self._request_mode(phases[self._next_phase].mode, phases[self._next_phase].name)
            self._next_phase += 1
        if self._k_last >= self._n - 1 and self._end_wall is None:
            self._end_wall = time.monotonic()
        if (self._end_wall is not None and time.monotonic() - self._end_wall >= self._tail
                and self._loop_reported_since(self._end_wall)):
            self._finish(1 if self._mode_refused or self._ref_refused else 0)

    def _loop_settled(self) -> bool:
        """Return True once the loop ran as designed between two reports of its nodes.

        The first steps of a fresh graph are slow (imports, first solves, DDS discovery): a
        trajectory started then began on a loop that was not keeping its period yet. Waits
        at most ``_SETTLE_TIMEOUT`` s, then starts anyway (the run is then flagged).
        """
        if self._settle_base is None:
            if self._loop_reported_since(self._ready_at):
                self._settle_base = ({r: dict(v) for r, v in self._loop_last.items()},
                                     time.monotonic())
            return False
        base, t_base = self._settle_base
        if not self._loop_reported_since(t_base):
            return False
        why = degraded_reasons(loop_summary(base, self._loop_last, self._ts))
        if not why:
            return True
        if time.monotonic() - self._ready_at > _SETTLE_TIMEOUT:
            self.get_logger().warning(f'the loop has not settled after {_SETTLE_TIMEOUT:g} s '
                                      f'({"; ".join(why)}): starting anyway')
            return True
        self._settle_base = ({r: dict(v) for r, v in self._loop_last.items()},
                             time.monotonic())
        return False

    def _loop_reported_since(self, t0: float) -> bool:
        """Return True once each loop node reported since ``t0`` (or 1.5 s passed).

        A graph without one of them (hw_interface instead of plant_sim) waits the 1.5 s.
        """
        if time.monotonic() - t0 > _LOOP_REPORT_WAIT:
            return True
        return all(self._loop_rx.get(role, -math.inf) > t0 for role in ROLE_SUFFIXES)

    def _missing_nodes(self) -> list[str]:
        """Return the ``wait_for_nodes`` not yet receiving what this node receives.

        A subscription this node sees in the graph may not be matched to the publisher's
        participant yet (discovery is per pair of participants): a recorder started that way
        once missed the first 1.2 s of a run. So a waited-for node must also report, in its
        ``/diagnostics`` status (``received <topic>``), a message on every topic this node
        has received.
        """
        if not self._wait_for:
            return []
        subs = None
        for topic in (TOPIC_JOINT_STATES, TOPIC_REFERENCE):
            names = {i.node_name for i in self.get_subscriptions_info_by_topic(
                self.resolve_topic_name(topic))}
            subs = names if subs is None else subs & names
        ns = self.get_namespace().rstrip('/')
        missing = []
        for n in self._wait_for:
            counts = {}
            for name, vals in self._diag.items():
                if name.startswith(f'{ns}/{n}:'):
                    counts.update({k[len('received '):]: v for k, v in vals.items()
                                   if k.startswith('received ')})
            if (n not in subs or not counts
                    or not all(_positive(counts.get(t)) for t in self._seen_topics)):
                missing.append(n)
        return missing

    def _start(self) -> None:
        periods = max(1, int(round(self._start_delay / self._ts)))
        self._t_start_ns = self._last_js_ns + periods * int(round(self._ts * 1e9))
        self._t_start = self._t_start_ns * 1e-9
        self._k_last = -1
        self._loop_first = {r: dict(v) for r, v in self._loop_last.items()}
        self.get_logger().info(f'graph up: experiment starts at rig time {self._t_start:.3f} s')

    @staticmethod
    def _segment_msg(seg) -> JointTrajectory:
        idx = msgs.thin_trajectory(seg.times, seg.joint_names, seg.positions, seg.velocities)
        vel = None if seg.velocities is None else np.asarray(seg.velocities)[idx]
        return msgs.trajectory_msg(np.asarray(seg.times)[idx], seg.joint_names,
                                   np.asarray(seg.positions)[idx], vel, start=0.0)

    def _publish_segment(self, i: int) -> None:
        seg = self._exp.segments[i]
        msg = self._ref_msgs[i]
        # exact in ns: a float of ~1e9 s is only good to ~0.2 us, and the bag analysis starts
        # the run at the first sample stamped at or after the reference's stamp
        msg.header.stamp = msgs.ns_to_stamp(self._t_start_ns + int(round(seg.start * 1e9)))
        self._pub_ref.publish(msg)

    def _request_mode(self, mode: str, phase: str) -> None:
        if mode == self._mode_now and not self._mode_requests:
            return
        if self._mode_requests and self._mode_requests[-1]['mode'] == mode:
            return
        req = {'mode': mode, 'phase': phase, 'sent_wall': time.monotonic(),
               'sent_rig_t': self._last_js_t - self._t_start}
        self._mode_requests.append(req)
        fut = self._params.set_parameters([Parameter('mode', Parameter.Type.STRING, mode)])
        fut.add_done_callback(lambda f, r=req: self._mode_done(f, r))

    def _mode_done(self, fut: Future, req: dict) -> None:
        req['reply_ms'] = (time.monotonic() - req['sent_wall']) * 1e3
        res = fut.result()
        ok = res is not None and res.results and res.results[0].successful
        req['accepted'] = bool(ok)
        if not ok:
            reason = res.results[0].reason if res is not None and res.results else 'no reply'
            self._mode_refused.append(f'{req["mode"]}: {reason}')
            self.get_logger().error(f'controller refused mode {req["mode"]!r}: {reason}')

    # --- recording --------------------------------------------------------------------------

    def _drop(self, what: str, reason: str) -> None:
        self._drops_by[what] = self._drops_by.get(what, 0) + 1
        self._drops.drop(what, reason)

    def _on_js(self, msg: JointState) -> None:
        self._seen(TOPIC_JOINT_STATES)
        try:
            s = msgs.joint_state_to_sample(msg)
        except msgs.MessageError as exc:
            self._drop('joint_states', str(exc))
            return
        why = self._stamps.check(s.t, time.monotonic())
        if why is not None:
            # taken, a stamp years ahead would make its index the last sample's: the run
            # would end at once with every segment and mode request sent together
            self._drop('joint_states', why)
            return
        self._last_js_t = s.t
        self._last_js_ns = msgs.stamp_to_ns(msg.header.stamp)
        if self._t_start is None:
            return
        k = self._index(s.t)
        self._k_last = max(self._k_last, k)
        if not 0 <= k < self._n:
            return
        d = self._log.data
        t = k * self._ts
        torque = self._exp.external_torque_at(t)
        if self._pub_torque is not None:
            # re-sent every sample: the rig side releases a torque not refreshed in time
            self._pub_torque.publish(Float64(data=float(torque)))
            self._torque_sent = torque
            self._torque_sent_at = time.monotonic()
        d['ext_torque'][k] = torque
        self._received[k] = True
        self._rx_mono[k] = time.monotonic()
        d['t'][k] = t
        d['theta_meas'][k] = s.theta
        d['rho_meas'][k] = s.rho
        d['tau_meas'][k] = s.tau
        d['k_theta'][k] = M.angular_stiffness(self._p, s.theta, s.tau)
        phase = self._exp.phase_at(t)
        d['phase'][k] = PHASES.index(phase.name)
        d['mode'][k] = self._modes.index(self._mode_now) if self._mode_now in self._modes else -1
        seg = self._exp.segment_at(t)
        ref = self._refs[self._exp.segments.index(seg)]
        # The reference at t is the first preview point of a step one period earlier, as the
        # lockstep loop logs it.
        x_ref = self._builder.build(ref, t - seg.start - self._ts).x_ref[0]
        d['theta_ref'][k] = x_ref[2]
        d['rho_ref'][k] = x_ref[:2]

    def _on_gt(self, msg: JointState) -> None:
        if self._t_start is None:
            return
        try:
            s = msgs.joint_state_to_sample(msg)
        except msgs.MessageError as exc:
            self._drop('ground_truth', str(exc))
            return
        k = self._index(s.t)
        if 0 <= k < self._n:
            self._log.data['theta_true'][k] = s.theta
            self._log.data['tau_true'][k] = s.tau
            self._gt_torque[k] = s.ext_torque   # in effect over [t_k-1, t_k]

    def _values(self, msg: Float64MultiArray, what: str, n: int,
                exact: bool = True) -> list[float] | None:
        """Return the first ``n`` values of an array message, or None (dropped, counted)."""
        data = list(msg.data)
        if len(data) < n or (exact and len(data) != n):
            self._drop(what, f'{len(data)} values, expected {n}{"" if exact else " or more"}')
            return None
        if not all(math.isfinite(v) for v in data[:n]):
            self._drop(what, f'not finite: {data[:n]}')
            return None
        return data[:n]

    def _on_info(self, msg: Float64MultiArray) -> None:
        # (stamp s, step ms, QP ms, iterations, status); a later controller may add fields
        self._seen(TOPIC_STEP_INFO)
        data = self._values(msg, 'step_info', 5, exact=False)
        if data is None:
            return
        self._infos += 1
        if self._t_start is None:
            return
        k = self._index(data[0])
        if 0 <= k < self._n:
            self._log.data['solve_ms'][k] = data[1]
            self._log.data['qp_iter'][k] = data[3]
            self._step_ms.append(data[1])

    def _on_sp(self, msg: Float64MultiArray) -> None:
        self._seen(TOPIC_TENSION_SETPOINT)
        data = self._values(msg, 'tension_setpoint', 2)
        if data is not None and self._t_start is not None and 0 <= self._k_last < self._n:
            self._log.data['tau_cmd'][self._k_last] = data

    def _on_cmd(self, msg: Float64MultiArray) -> None:
        self._seen(TOPIC_MOTOR_VELOCITY)
        data = self._values(msg, 'motor_velocity_command', 2)
        if data is not None and self._t_start is not None and 0 <= self._k_last < self._n:
            self._log.data['motor_vel_cmd'][self._k_last] = data

    def _seen(self, topic: str) -> None:
        if self._t_start is None:
            self._seen_topics.add(self.resolve_topic_name(topic))

    def _on_mode(self, msg: String) -> None:
        if msg.data not in self._modes:
            self._drop('mode', f'unknown mode {msg.data!r} (known: {self._modes})')
            return
        self._mode_now = msg.data
        for req in self._mode_requests:
            if req['mode'] == msg.data and 'applied_rig_t' not in req and self._last_js_t:
                req['applied_rig_t'] = self._last_js_t - self._t_start

    def _torque_mismatch(self) -> dict[str, int] | None:
        """Compare the scheduled torque of sample k with what the plant applied after it.

        plant_sim reports the torque in effect over [t_k-1, t_k] in the ground truth of
        sample k; the torque scheduled at k should be in effect over [t_k, t_k+1]. Return the
        number of compared samples and of those where the plant had another value (a late
        external_torque message), None without ground truth.
        """
        sched = self._log.data['ext_torque'][:-1]
        applied = self._gt_torque[1:]
        ok = np.isfinite(sched) & np.isfinite(applied)
        if not np.any(ok):
            return None
        return {'compared': int(np.count_nonzero(ok)),
                'differ': int(np.count_nonzero(np.abs(sched[ok] - applied[ok]) > 1e-12))}

    def _on_diag(self, msg: DiagnosticArray) -> None:
        for st in msg.status:
            vals = {kv.key: kv.value for kv in st.values}
            try:
                vals['level'] = str(diag.status_level(st))
            except (IndexError, TypeError, ValueError) as exc:
                self._drop('diagnostics', f'{st.name}: level {st.level!r} ({exc})')
                continue
            vals['message'] = st.message
            self._diag[st.name] = vals
            role = role_of(st.name)
            if role is not None:
                self._loop_last[role] = vals
                self._loop_rx[role] = time.monotonic()
                with contextlib.suppress(KeyError, ValueError):
                    self._waits.setdefault(role, []).append(
                        (self._loop_rx[role], float(vals['runqueue_wait_ms'])))
            if st.name == self._ctrl_status:
                self._watch_references(vals)

    def _watch_references(self, vals: dict) -> None:
        # A segment the controller refuses (it runs with other limits than this node, say)
        # would leave the run on the previous one without a word: the run fails instead.
        try:
            refused = int(vals.get('refused_references', '0'))
        except ValueError:
            return
        if (self._ctrl_refused is not None and refused > self._ctrl_refused
                and self._next_seg > 0):
            why = vals.get('last_drop', '')
            self._ref_refused.append(why)
            self.get_logger().error(f'the controller refused a reference segment: {why}')
        self._ctrl_refused = refused

    def loop(self) -> dict:
        """Return the loop's figures since the start (:func:`loop_quality.loop_summary`)."""
        lost = None
        if self._t_start is not None:
            k = min(self._k_last + 1, self._n)
            lost = int(np.count_nonzero(~self._received[:k]))
        return loop_summary(self._loop_first, self._loop_last, self._ts, lost)

    def _publish_loop_status(self) -> None:
        if self._t_start is None or self.done.done():
            return
        self._pub_diag.publish(diag.diagnostic_array(self, [self._loop_status(self.loop())]))

    def _loop_status(self, loop: dict, verdict: dict | None = None):
        why = degraded_reasons(loop)
        level, text = ((diag.WARN, 'degraded: ' + '; '.join(why)) if why else
                       (diag.OK, 'loop ran as designed'))
        if verdict is not None and verdict['verdict'] == 'noted':
            level, text = diag.OK, 'noted (not degraded): ' + '; '.join(verdict['notes'])
        elif verdict is not None and verdict['verdict'] == 'degraded':
            text = 'degraded: ' + '; '.join(why + verdict['notes'])
        values = {k: v for k, v in loop.items() if not isinstance(v, (dict, list))}
        values['experiment'] = self._exp.name
        return diag.diagnostic_status(f'{self.get_name()}: loop quality', 'experiment', level,
                                    text, values)

    # --- the end ----------------------------------------------------------------------------

    def _finish(self, code: int, save: bool = True) -> None:
        if self.done.done():
            return
        self._timer.cancel()
        self._release_torque()
        if save:
            lost = int(np.count_nonzero(~self._received))
            log = self._log
            keep = ('tau_cmd',) if self._formulation == 'velocity' else ()
            mismatch = self._torque_mismatch()
            run_stalls = self._stalls()
            filled = _fill_gaps(log, keep)
            log.deadline_misses = int(sum(ms > self._ts * 1e3 for ms in self._step_ms))
            loop = self.loop()
            loop['stalls'] = run_stalls
            steal, worst = self._host.total(), self._host.worst(0.1)
            loop['host_steal_ms'] = None if steal is None else round(1e3 * steal, 1)
            loop['host_steal_max_100ms_ms'] = None if worst is None else round(1e3 * worst[0], 1)
            degraded = degraded_reasons(loop)
            verdict = classify(loop, degraded, log.data['theta_ref'] - log.data['theta_meas'],
                               log.data['motor_vel_cmd'], self._ts)
            with contextlib.suppress(RCLError):
                self._pub_diag.publish(diag.diagnostic_array(
                    self, [self._loop_status(loop, verdict)]))
            log.meta.update({
                'lost_samples': lost,
                # which ones: a sample plant_sim never published (late tick, caught up) is
                # missing in a bag too; one lost on this node's subscription is not
                'lost_indices': np.flatnonzero(~self._received)[:2000].tolist(),
                'received_samples': int(np.count_nonzero(self._received)),
                'start_stamp_ns': self._t_start_ns,
                'ext_torque_mismatch': mismatch,
                'filled_rows': filled,
                'loop': loop,
                'degraded': degraded,
                'mode_requests': self._mode_requests,
                'mode_refused': self._mode_refused,
                'reference_refused': self._ref_refused,
                'dropped_inputs': dict(self._drops_by),
                'last_drop': self._drops.last_reason,
                'diagnostics': self._diag,
                'sample_time': self._ts,
                'mechanism': self._p.to_dict(),
                'limits': {'tau_min': self._limits.tau_min, 'tau_max': self._limits.tau_max},
            })
            log.save_npz(self._output)
            self.get_logger().info(f'saved {self._output} ({self._n} samples, {lost} lost, '
                                   f'{log.deadline_misses} deadline misses)')
            if verdict['verdict'] == 'degraded':
                self.get_logger().error(f'{self._exp.name}: DEGRADED run, the loop did not run '
                                        f'as designed: {"; ".join(degraded + verdict["notes"])}')
            elif verdict['verdict'] == 'noted':
                self.get_logger().warning(f'{self._exp.name}: noted, not degraded: '
                                          f'{"; ".join(verdict["notes"])}')
        self.exit_code = code
        self.done.set_result(code)

    def _stalls(self) -> list[dict]:
        """Return the run's stalls with their likely cause (before the gaps are filled)."""
        d = self._log.data
        mask = stall_mask(self._received, np.isfinite(d['solve_ms']),
                          np.all(np.isfinite(d['motor_vel_cmd']), axis=1))
        k = np.flatnonzero(np.isfinite(self._rx_mono))
        # monotonic time of sample k on this machine: arrival of the received ones, less the
        # typical delivery delay, plus k periods
        t0 = float(np.median(self._rx_mono[k] - k * self._ts)) if k.size else None
        out = []
        for a, b in stalls(mask, self._ts):
            dur = (b - a) * self._ts
            steal = wait = None
            if t0 is not None:
                lo, hi = t0 + a * self._ts - 0.1, t0 + b * self._ts + 0.1
                steal = self._host.steal_between(lo, hi)
                waits = [_delta_between(series, lo, hi) for series in self._waits.values()]
                waits = [w for w in waits if w is not None]
                wait = max(waits) if waits else None
            out.append({'first': int(a), 'end': int(b), 'start_s': round(a * self._ts, 3),
                        'duration_ms': round(1e3 * dur, 1),
                        'steal_ms': None if steal is None else round(1e3 * steal, 1),
                        'runqueue_wait_ms': None if wait is None else round(wait, 1),
                        'cause': stall_cause(dur, steal, wait)})
        return out

    def _release_torque(self) -> None:
        """Publish 0 external torque if a nonzero one was sent (release the end effector)."""
        if self._pub_torque is None or not self._torque_sent:
            return
        try:
            self._pub_torque.publish(Float64(data=0.0))
            self._torque_sent = 0.0
            # on the way out (Ctrl-C): let it reach the plant before the process exits
            self._pub_torque.wait_for_all_acked(Duration(seconds=0.5))
        except RCLError:
            # The context is gone (a caller that kept rclpy's own signal handlers; run_nodes
            # destroys the nodes first): the plant releases it after external_torque_timeout.
            self.get_logger().warning('could not release the external torque; the plant '
                                      'drops it after its external_torque_timeout')

    def destroy_node(self) -> None:
        """Release the external torque (Ctrl-C mid-push), then destroy the node."""
        self._release_torque()
        super().destroy_node()


def _delta_between(series: list[tuple[float, float]], t0: float, t1: float) -> float | None:
    """Return how much a cumulative series grew over [t0, t1] (None: no value on a side).

    From its last value at or before t0 to its first at or after t1.
    """
    before = [v for t, v in series if t <= t0]
    after = [v for t, v in series if t >= t1]
    return after[0] - before[-1] if before and after else None


def _positive(count: str | None) -> bool:
    """Return True for a diagnostics count (a string) above zero."""
    try:
        return count is not None and int(count) > 0
    except ValueError:
        return False


def _fill_gaps(log: RunLog, keep_nan: tuple[str, ...] = ()) -> dict[str, int]:
    """Hold the last value over rows lost on the way (best-effort sensors, late messages).

    Leading gaps take the first value. Return the number of filled rows per series.
    """
    d = log.data
    n = len(log)
    d['t'][:] = np.arange(n) * log.sample_time
    filled = {}
    for name, arr in d.items():
        if name == 't' or name in keep_nan:
            continue
        missing = np.isnan(arr) if arr.ndim == 1 else np.all(np.isnan(arr), axis=1)
        if not missing.any() or missing.all():
            continue
        filled[name] = int(missing.sum())
        idx = np.where(~missing, np.arange(n), 0)
        np.maximum.accumulate(idx, out=idx)
        first = int(np.argmax(~missing))
        idx[:first] = first
        d[name] = arr[idx]
    return filled


def main(args: list[str] | None = None) -> int:
    """Run the experiment node (``ros2 run tensegrity_mpc experiment``); exit code 0 = ok."""
    limit_blas_threads()
    return proc.run_node(ExperimentNode, args, NODE_NAME)


if __name__ == '__main__':
    raise SystemExit(main())
