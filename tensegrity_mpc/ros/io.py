# SPDX-License-Identifier: Apache-2.0
"""What every node of the graph shares: msg <-> numpy conversions, QoS, parameters, diagnostics.

The conversions are strict: a message with NaN/inf values, wrong lengths, unknown or missing
joint names raises :class:`MessageError` (a ``ValueError``) with the reason, so that a node can
drop it, count it and keep its last valid input. Nothing here holds control logic.

QoS (see doc/ros.md for the reasoning):

* ``SENSOR_QOS`` (``joint_states``, ``plant_sim/ground_truth``): best effort, keep last 1,
  volatile. A measurement that arrives late is worth less than none; retransmitting it would
  only delay the next one.
* ``COMMAND_QOS`` (``tension_setpoint``, ``motor_velocity_command``, ``stiffness``,
  ``external_torque``): reliable, keep last 1, volatile. A command must not vanish silently on
  the wire, but only the newest one matters (ZOH on the receiving side).
* ``LATCHED_QOS`` (``reference``, ``mpc_controller/mode``): reliable, transient local, keep
  last 1, so that a late joiner gets the current reference / mode at once.
* ``INFO_QOS`` (``mpc_controller/step_info``): reliable, keep last 10, for loggers.
* ``DIAGNOSTICS_QOS`` (``/diagnostics``): the ROS default (reliable, keep last 10), like
  diagnostic_updater.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
import difflib
import gc
import math
import os
import signal
import sys
import threading
import time
import traceback
from typing import Any, NamedTuple

from builtin_interfaces.msg import Time as TimeMsg
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
import numpy as np
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
import rclpy
from rclpy.exceptions import ParameterException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
import rclpy.logging
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from tensegrity_mpc.config import config_file, flatten, load_params, load_yaml, unflatten
from tensegrity_mpc.model import ConfigError
from tensegrity_mpc.ros import dds_profile

# --- names ----------------------------------------------------------------------------------

JOINT_NAMES = ('theta', 'cable_1', 'cable_2')
NAMESPACE = '/tensegrity'

# Topic names relative to the node's namespace (remappable).
TOPIC_JOINT_STATES = 'joint_states'
TOPIC_GROUND_TRUTH = 'plant_sim/ground_truth'
TOPIC_REFERENCE = 'reference'
TOPIC_TENSION_SETPOINT = 'tension_setpoint'
TOPIC_MOTOR_VELOCITY = 'motor_velocity_command'
TOPIC_STIFFNESS = 'stiffness'
TOPIC_EXTERNAL_TORQUE = 'external_torque'
TOPIC_MODE = 'mpc_controller/mode'
TOPIC_STEP_INFO = 'mpc_controller/step_info'
TOPIC_DIAGNOSTICS = '/diagnostics'

# Column layout of mpc_controller/step_info.
STEP_INFO_FIELDS = ('stamp', 'step_ms', 'solve_ms', 'iterations', 'status')


class MessageError(ValueError):
    """A received message is malformed (NaN/inf, wrong length, unknown names, bad times)."""


# --- QoS ------------------------------------------------------------------------------------

SENSOR_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                        reliability=ReliabilityPolicy.BEST_EFFORT,
                        durability=DurabilityPolicy.VOLATILE)
COMMAND_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
LATCHED_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.TRANSIENT_LOCAL)
INFO_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)
DIAGNOSTICS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)
# A logger that wants every sample it can get (experiment node): deeper queue, still best
# effort so that it is compatible with the best-effort sensor publishers.
SENSOR_LOG_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=50,
                            reliability=ReliabilityPolicy.BEST_EFFORT,
                            durability=DurabilityPolicy.VOLATILE)
COMMAND_LOG_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=50,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)


# --- time -----------------------------------------------------------------------------------

def stamp_to_sec(stamp: TimeMsg) -> float:
    """Return a builtin_interfaces/Time as seconds (float)."""
    return float(stamp.sec) + 1e-9 * float(stamp.nanosec)


def stamp_to_ns(stamp: TimeMsg) -> int:
    """Return a builtin_interfaces/Time as integer nanoseconds."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def sec_to_stamp(t: float) -> TimeMsg:
    """Return seconds (>= 0) as builtin_interfaces/Time."""
    if not math.isfinite(t) or t < 0.0:
        raise ValueError(f'stamp must be finite and >= 0 s, got {t!r}')
    ns = int(round(t * 1e9))
    return TimeMsg(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def ns_to_stamp(ns: int) -> TimeMsg:
    """Return integer nanoseconds (>= 0) as builtin_interfaces/Time."""
    return TimeMsg(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


# --- joint states ---------------------------------------------------------------------------

class JointSample(NamedTuple):
    """One measurement as carried by ``joint_states`` (SI units)."""

    t: float                 # sample time (s), from header.stamp
    theta: float             # end-effector angle (rad)
    rho: np.ndarray          # cable displacements (m) (2,)
    theta_dot: float         # rad/s
    rho_dot: np.ndarray      # m/s (2,)
    tau: np.ndarray          # measured cable tensions (N) (2,)
    ext_torque: float        # external torque on the end effector (N m), 0 if unknown


def joint_state_msg(t: float, theta: float, rho: Sequence[float], theta_dot: float,
                    rho_dot: Sequence[float], tau: Sequence[float],
                    ext_torque: float = 0.0, frame_id: str = '') -> JointState:
    """Build a ``joint_states`` message; ``t`` (s) becomes header.stamp."""
    msg = JointState()
    msg.header.stamp = sec_to_stamp(t)
    msg.header.frame_id = frame_id
    msg.name = list(JOINT_NAMES)
    msg.position = [float(theta), float(rho[0]), float(rho[1])]
    msg.velocity = [float(theta_dot), float(rho_dot[0]), float(rho_dot[1])]
    msg.effort = [float(ext_torque), float(tau[0]), float(tau[1])]
    return msg


def state_to_joint_state(t: float, x: Sequence[float], tau: Sequence[float],
                         ext_torque: float = 0.0) -> JointState:
    """Build a JointState from a state x = [rho1, rho2, theta, rho1_dot, rho2_dot, theta_dot]."""
    return joint_state_msg(t, x[2], (x[0], x[1]), x[5], (x[3], x[4]), tau, ext_torque)


def _check_stamp(stamp: TimeMsg, what: str) -> None:
    """Raise MessageError if a Time/Duration is not a normalised, non-negative time."""
    # nanosec is a uint32: up to 4.29 s more than sec says, which no publisher means.
    if stamp.nanosec >= 1_000_000_000:
        raise MessageError(f'{what} has nanosec {stamp.nanosec} (must be < 1e9)')
    if stamp.sec < 0:
        raise MessageError(f'{what} is negative ({stamp.sec} s)')


def joint_state_to_sample(msg: JointState) -> JointSample:
    """Parse a ``joint_states`` message (names in any order); raise MessageError if malformed."""
    _check_stamp(msg.header.stamp, 'header.stamp')
    # The common case (names in the published order, three finite values each) in scalar
    # Python: it runs on the loop's critical path in two nodes, where numpy's per-call
    # overhead was most of the parse (15 us warm, 3-5x that after a period asleep). Anything
    # else, including a sum that overflows, takes the checked path below.
    if len(msg.name) == 3 and tuple(msg.name) == JOINT_NAMES:
        pos, vel, eff = msg.position, msg.velocity, msg.effort
        if len(pos) == 3 and len(vel) == 3 and len(eff) == 3:
            p0, p1, p2 = pos
            v0, v1, v2 = vel
            e0, e1, e2 = eff
            if math.isfinite(p0 + p1 + p2 + v0 + v1 + v2 + e0 + e1 + e2):
                return JointSample(t=stamp_to_sec(msg.header.stamp),
                                   theta=float(p0), rho=np.array((p1, p2), dtype=float),
                                   theta_dot=float(v0), rho_dot=np.array((v1, v2), dtype=float),
                                   tau=np.array((e1, e2), dtype=float), ext_torque=float(e0))
    names = list(msg.name)
    if sorted(names) != sorted(JOINT_NAMES):
        raise MessageError(f'joint names must be {list(JOINT_NAMES)} (any order), got {names}')
    n = len(names)
    arrays = {}
    for field_name in ('position', 'velocity', 'effort'):
        values = np.asarray(getattr(msg, field_name), dtype=float)
        if values.shape != (n,):
            raise MessageError(f'{field_name} has {values.size} values for {n} joint names')
        if not np.all(np.isfinite(values)):
            raise MessageError(f'{field_name} is not finite: {values.tolist()}')
        arrays[field_name] = values
    idx = [names.index(j) for j in JOINT_NAMES]
    pos, vel, eff = (arrays[f][idx] for f in ('position', 'velocity', 'effort'))
    return JointSample(t=stamp_to_sec(msg.header.stamp), theta=float(pos[0]), rho=pos[1:].copy(),
                       theta_dot=float(vel[0]), rho_dot=vel[1:].copy(), tau=eff[1:].copy(),
                       ext_torque=float(eff[0]))


# How far a sample's stamp may run ahead of its stream: of the last stamp taken plus the
# steady time since then. Judged against the stream, not against the receiver's clock: the
# senders tie their time base to their own clock once (plant_sim at start, hw_interface at
# activate), and the receiver's clock may be sim time, another PC's, or stepped by NTP.
FUTURE_STAMP_TOLERANCE = 0.5    # s


class StampGate:
    """Take a sample stream's stamps in order; refuse old ones and jumps ahead of the stream.

    Refused: a stamp not newer than the last one taken, or further ahead of it than the
    steady time since then plus ``tolerance`` (one far-future stamp, taken, made every honest
    sample after it look old and locked the loop out). The first stamp anchors the stream.
    ``resync`` consecutive refused stamps that form a stream of their own (each newer than the
    one before it, by no more than the steady time between them plus the tolerance) mean that
    the stamp taken was the outlier or that the sender's time base moved (a restart, a clock
    step): the gate re-anchors on them, counted in ``resyncs``.
    """

    def __init__(self, tolerance: float = FUTURE_STAMP_TOLERANCE, resync: int = 5) -> None:
        self.tolerance = float(tolerance)
        self.resync = int(resync)
        self.last_t = -math.inf           # stamp of the last sample taken (s)
        self.resyncs = 0
        self._steady: float | None = None
        self._run_t = 0.0                 # the latest refused stamp of a run, and when
        self._run_steady = 0.0
        self._run_n = 0

    def _follows(self, t: float, last_t: float, steady: float, last_steady: float) -> bool:
        return last_t < t <= last_t + (steady - last_steady) + self.tolerance

    def check(self, t: float, steady: float) -> str | None:
        """Return why the sample stamped ``t`` must be dropped, or None (it is taken).

        ``steady`` is the receiver's steady clock (s, ``time.monotonic()``) at its arrival.
        """
        if self._steady is None or self._follows(t, self.last_t, steady, self._steady):
            self._take(t, steady)
            return None
        if t <= self.last_t:
            why = f'stamp {t:.6f} s not newer than {self.last_t:.6f} s'
        else:
            why = (f'stamp {t:.6f} s is {t - self.last_t:.3f} s after the last one, '
                   f'{steady - self._steady:.3f} s later (tolerance {self.tolerance:g} s)')
        if self._run_n and self._follows(t, self._run_t, steady, self._run_steady):
            self._run_n += 1
        else:
            self._run_n = 1
        self._run_t, self._run_steady = t, steady
        if self._run_n >= self.resync:
            self.resyncs += 1
            self._take(t, steady)
            return None
        return why

    def _take(self, t: float, steady: float) -> None:
        self.last_t, self._steady = t, steady
        self._run_n = 0


def sample_state(s: JointSample) -> np.ndarray:
    """Return the sample as a state vector x (6,)."""
    return np.array([s.rho[0], s.rho[1], s.theta, s.rho_dot[0], s.rho_dot[1], s.theta_dot])


# --- arrays ---------------------------------------------------------------------------------

def array_msg(values: Iterable[float], label: str = '') -> Float64MultiArray:
    """Build a 1-D Float64MultiArray."""
    data = [float(v) for v in values]
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label=label, size=len(data), stride=len(data))]
    msg.data = data
    return msg


class ArrayMsg:
    """A reusable 1-D Float64MultiArray of fixed length, for the messages of the loop.

    ``array_msg`` builds the layout (a MultiArrayDimension) for every message; on the loop's
    critical path only ``data`` changes. rclpy converts a message when it is published, so
    one instance can be filled and published again and again from one thread.
    """

    def __init__(self, n: int, label: str = '') -> None:
        self.msg = array_msg([0.0] * n, label)
        self._n = n

    def fill(self, values: Iterable[float]) -> Float64MultiArray:
        """Return the message holding ``values`` (exactly n of them)."""
        data = [float(v) for v in values]
        if len(data) != self._n:
            raise ValueError(f'{self._n} values expected, got {len(data)}')
        self.msg.data = data
        return self.msg


def array_from_msg(msg: Float64MultiArray, n: int, what: str = 'array') -> np.ndarray:
    """Return the data of a Float64MultiArray as (n,); raise MessageError if malformed."""
    if n == 2 and len(msg.data) == 2:
        # the set-points and commands on the loop's critical path, without numpy's checks
        a, b = msg.data
        if math.isfinite(a + b):
            return np.array((a, b), dtype=float)
    data = np.asarray(msg.data, dtype=float)
    if data.shape != (n,):
        raise MessageError(f'{what} must have {n} values, got {data.size}')
    if not np.all(np.isfinite(data)):
        raise MessageError(f'{what} is not finite: {data.tolist()}')
    return data


def finite_scalar(value: float, what: str = 'value') -> float:
    """Return ``value`` as float; raise MessageError if NaN/inf."""
    v = float(value)
    if not math.isfinite(v):
        raise MessageError(f'{what} is not finite: {v!r}')
    return v


# --- reference trajectories -----------------------------------------------------------------

@dataclass(frozen=True)
class TrajectoryData:
    """A reference trajectory as plain arrays (what JointTrajectory carries)."""

    start: float             # header.stamp (s); 0 means 'from when it is received'
    names: tuple[str, ...]   # subset of JOINT_NAMES
    times: np.ndarray        # (n,) time_from_start (s), strictly increasing
    positions: np.ndarray    # (n, len(names))
    velocities: np.ndarray | None = None   # (n, len(names)) or None


def trajectory_msg(times: Sequence[float], names: Sequence[str], positions: np.ndarray,
                   velocities: np.ndarray | None = None, start: float = 0.0,
                   ) -> JointTrajectory:
    """Build a JointTrajectory; ``start`` (s) is header.stamp (0 = now on receipt)."""
    positions = np.asarray(positions, dtype=float).reshape(len(times), len(names))
    msg = JointTrajectory()
    msg.header.stamp = sec_to_stamp(start)
    msg.joint_names = list(names)
    for i, t in enumerate(times):
        pt = JointTrajectoryPoint()
        pt.positions = positions[i].tolist()
        if velocities is not None:
            pt.velocities = np.asarray(velocities[i], dtype=float).tolist()
        ns = int(round(float(t) * 1e9))
        pt.time_from_start.sec = ns // 1_000_000_000
        pt.time_from_start.nanosec = ns % 1_000_000_000
        msg.points.append(pt)
    return msg


def trajectory_from_msg(msg: JointTrajectory) -> TrajectoryData:
    """Parse a reference JointTrajectory; raise MessageError with the reason if unusable."""
    names = tuple(msg.joint_names)
    if not names:
        raise MessageError('reference has no joint names')
    unknown = [n for n in names if n not in JOINT_NAMES]
    if unknown:
        raise MessageError(f'reference has unknown joint name(s) {unknown}; '
                           f'known: {list(JOINT_NAMES)}')
    if len(set(names)) != len(names):
        raise MessageError(f'reference repeats joint names: {list(names)}')
    if not msg.points:
        raise MessageError('reference has no points')
    _check_stamp(msg.header.stamp, 'reference header.stamp')
    m = len(names)
    for i, p in enumerate(msg.points):
        # A negative time_from_start would put a point before the reference's own start.
        _check_stamp(p.time_from_start, f'reference point {i} time_from_start')
    times = np.array([stamp_to_sec(p.time_from_start) for p in msg.points])
    if np.any(np.diff(times) <= 0.0):
        raise MessageError('reference time_from_start must be strictly increasing')
    pos = []
    vel = []
    # Velocities on every point or on none: given on some only, they were dropped without a
    # word (the preview then differentiated positions where the sender meant velocities).
    has_vel = any(len(p.velocities) > 0 for p in msg.points)
    for i, p in enumerate(msg.points):
        if len(p.positions) != m:
            raise MessageError(f'reference point {i} has {len(p.positions)} positions for '
                               f'{m} joint names')
        pos.append(list(p.positions))
        if has_vel:
            if len(p.velocities) != m:
                raise MessageError(f'reference point {i} has {len(p.velocities)} velocities '
                                   f'for {m} joint names (velocities go on every point or '
                                   'on none)')
            vel.append(list(p.velocities))
    positions = np.asarray(pos, dtype=float)
    if not np.all(np.isfinite(positions)):
        raise MessageError('reference positions are not finite')
    velocities = np.asarray(vel, dtype=float) if has_vel else None
    if velocities is not None and not np.all(np.isfinite(velocities)):
        raise MessageError('reference velocities are not finite')
    return TrajectoryData(start=stamp_to_sec(msg.header.stamp), names=names, times=times,
                          positions=positions, velocities=velocities)


# --- parameters -----------------------------------------------------------------------------

@dataclass(frozen=True)
class ParamSpec:
    """Schema entry of one parameter: description, unit and validation (descriptor)."""

    description: str
    read_only: bool = False
    lo: float | None = None          # inclusive bounds, scalar parameters only
    hi: float | None = None
    step: float = 0.0
    length: int | None = None        # required length of an array parameter
    choices: tuple[str, ...] = ()    # allowed values of a string parameter


def descriptor(name: str, value: Any, spec: ParamSpec) -> ParameterDescriptor:
    """Return the ParameterDescriptor for a parameter with default ``value``."""
    extra = []
    if spec.length is not None:
        extra.append(f'{spec.length} values')
    if spec.choices:
        extra.append('one of ' + ', '.join(spec.choices))
    d = ParameterDescriptor(name=name, description=spec.description, read_only=spec.read_only,
                            additional_constraints='; '.join(extra))
    if spec.lo is not None and spec.hi is not None and not isinstance(value, (list, tuple)):
        if isinstance(value, bool):
            pass
        elif isinstance(value, int):
            d.integer_range = [IntegerRange(from_value=int(spec.lo), to_value=int(spec.hi),
                                            step=int(spec.step))]
        elif isinstance(value, float):
            d.floating_point_range = [FloatingPointRange(from_value=float(spec.lo),
                                                         to_value=float(spec.hi),
                                                         step=float(spec.step))]
    return d


def _coerce_default(value: Any) -> Any:
    """Make YAML values ROS parameter values (int lists that are float become float)."""
    if isinstance(value, (list, tuple)):
        if value and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
            if any(isinstance(v, float) for v in value):
                return [float(v) for v in value]
        return list(value)
    return value


# --- parameter precedence -------------------------------------------------------------------
#
# The ROS convention, and this package's (doc/ros.md, "Parameter precedence"): the node's
# shipped defaults < earlier --params-file < later --params-file < -p (wherever it stands); in
# a file, sections apply in the order they are written, whatever their key (``/**``,
# ``/**/name``, ``/ns/name``). rcl merges every file and -p into one table keyed by section
# name, kept in the order a name was first seen, and rclpy applies that table in that order:
# a ``/**`` section seen first (config/mechanism.yaml) loses to a ``/**/hw_interface`` section
# of a later file, and ``-p`` values (stored under ``/**``) with it. The nodes therefore apply
# their command line themselves, in order (:func:`apply_override_order`).

_ROS_ARGS: list[str] | None = None     # this process's command line (run_nodes, recorder)
_ARG_OPTIONS = {'-r', '--remap', '-e', '--enclave', '--log-level', '--log-config-file',
                '--log-file-name'}     # --ros-args options with a value, besides -p, files


def set_process_args(args: Sequence[str] | None) -> None:
    """Remember the process's command line for :func:`apply_override_order`."""
    global _ROS_ARGS
    _ROS_ARGS = None if args is None else list(args)


def ros_arg_items(args: Sequence[str]) -> list[tuple[str, str]]:
    """Return ``('file', path)`` and ``('param', '[node:]name:=value')`` in command-line order.

    Only what is inside ``--ros-args`` sections (up to ``--``) counts, as for rcl.
    """
    items: list[tuple[str, str]] = []
    inside = False
    it = iter(args)
    for a in it:
        if a == '--ros-args':
            inside = True
        elif a == '--':
            inside = False
        elif not inside:
            continue
        elif a in ('-p', '--param'):
            items.append(('param', next(it, '')))
        elif a == '--params-file':
            items.append(('file', next(it, '')))
        elif a in _ARG_OPTIONS:
            next(it, None)
    return items


def ordered_overrides(node_fqn: str, args: Sequence[str]) -> dict[str, Any]:
    """Return the parameter values the command line gives node ``node_fqn``, later winning.

    The files in command-line order, a file's sections in document order, each applied if
    its key matches the node (rcl's ``/**`` and ``*`` wildcards); then every ``-p``, in
    order, wherever it stands among the files. ``-p`` values are YAML as for rcl;
    ``-p node:name:=value`` applies to the node ``node`` only.
    """
    import yaml

    from tensegrity_mpc.config import _node_matches, _Yaml12Loader
    out: dict[str, Any] = {}
    items = ros_arg_items(args)
    items = [i for i in items if i[0] == 'file'] + [i for i in items if i[0] == 'param']
    for kind, text in items:
        if kind == 'file':
            try:
                doc = load_yaml(text) or {}
            except (OSError, yaml.YAMLError):
                continue            # rcl refused it already, with its own message
            if not isinstance(doc, dict):
                continue
            for key, section in doc.items():
                params = (section or {}).get('ros__parameters') \
                    if isinstance(section, dict) else None
                if isinstance(params, dict) and _node_matches(str(key), node_fqn):
                    out.update(flatten(params))
        else:
            lhs, sep, value = text.partition(':=')
            if not sep:
                continue
            target, colon, name = lhs.rpartition(':')
            if colon and not _node_matches(target, node_fqn):
                continue
            try:
                out[name] = yaml.load(value, Loader=_Yaml12Loader)  # noqa: S506 - SafeLoader
            except yaml.YAMLError:
                continue
    return out


def apply_override_order(node: Node) -> None:
    """Make the node's parameter overrides follow command-line order (see above).

    Only for a node of a process whose command line :func:`set_process_args` recorded
    (the entry points); a node built in-process with ``parameter_overrides=`` keeps rclpy's.
    """
    if _ROS_ARGS is None or getattr(node, '_tensegrity_ordered', False):
        return
    node._tensegrity_ordered = True
    overrides = getattr(node, '_parameter_overrides', None)
    if overrides is None:
        return
    for name, value in ordered_overrides(node.get_fully_qualified_name(), _ROS_ARGS).items():
        try:
            param = Parameter(name, value=_coerce_default(value))
        except (TypeError, ValueError):
            continue                # a value rclpy cannot hold: keep what rcl made of it
        overrides[name] = param


def declare_from_defaults(node: Node, defaults: Mapping[str, Any],
                          schema: Mapping[str, ParamSpec], default_spec: ParamSpec | None = None,
                          ) -> dict[str, Any]:
    """Declare every flattened default of ``defaults`` with its schema descriptor.

    Names not in ``schema`` get ``default_spec`` (read-only by default: structure the node
    reads once at start-up). Parameter overrides (``--params-file``) win over the defaults,
    as with any ROS node; an integer override of a float parameter is accepted as float.
    Return the nested values in effect.
    """
    default_spec = default_spec or ParamSpec('from the shipped configuration', read_only=True)
    apply_override_order(node)
    flat = flatten(dict(defaults))
    overrides = getattr(node, '_parameter_overrides', {})
    values = {}
    for name, value in flat.items():
        value = _coerce_default(value)
        ov = overrides.get(name)
        if ov is not None and isinstance(value, float) and ov.type_ == Parameter.Type.INTEGER:
            overrides[name] = Parameter(name, Parameter.Type.DOUBLE, float(ov.value))
        if (ov is not None and isinstance(value, list) and value
                and isinstance(value[0], float) and ov.type_ == Parameter.Type.INTEGER_ARRAY):
            overrides[name] = Parameter(name, Parameter.Type.DOUBLE_ARRAY,
                                        [float(v) for v in ov.value])
        spec = schema.get(name, default_spec)
        p = node.declare_parameter(name, value, descriptor(name, value, spec))
        values[name] = p.value
    for name in schema:
        if name not in flat:
            raise KeyError(f'parameter {name!r} is in the schema but has no default in the '
                           f'configuration files')
    return unflatten({k: (list(v) if isinstance(v, (list, tuple, np.ndarray)) else v)
                      for k, v in values.items()})


def merge_defaults(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    """Return ``base`` (a node's own defaults) deep-merged with ``over`` (the config files)."""
    out = dict(base)
    for k, v in over.items():
        if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
            out[k] = merge_defaults(out[k], v)
        else:
            out[k] = v
    return out


def node_defaults(node_name: str) -> dict[str, Any]:
    """Return the shipped defaults of a node (config/*.yaml as ROS would read them)."""
    return load_params(node_name)


def check_vector(name: str, value: Any, length: int, positive: bool = False,
                 nonnegative: bool = False) -> str | None:
    """Return why ``value`` is not a valid ``length``-vector (None when valid)."""
    try:
        v = np.asarray(list(value), dtype=float)
    except (TypeError, ValueError):
        return f'{name} must be a list of {length} numbers, got {value!r}'
    if v.shape != (length,):
        return f'{name} must have {length} values, got {v.size}: {v.tolist()}'
    if not np.all(np.isfinite(v)):
        return f'{name} must be finite, got {v.tolist()}'
    if positive and np.any(v <= 0.0):
        return f'{name} must be > 0, got {v.tolist()}'
    if nonnegative and np.any(v < 0.0):
        return f'{name} must be >= 0, got {v.tolist()}'
    return None


def rejected(reason: str) -> SetParametersResult:
    """Return a refusing SetParametersResult with ``reason``."""
    return SetParametersResult(successful=False, reason=reason)


def accepted() -> SetParametersResult:
    """Return an accepting SetParametersResult."""
    return SetParametersResult(successful=True)


class CountsRefusedSets:
    """Node mixin (before ``Node`` in the bases): count every refused parameter set.

    rclpy refuses a wrong type, an out-of-range or a read-only value in its descriptor checks
    before any on-set callback runs, so a count kept in that callback misses them. Both
    public entry points are wrapped (the parameter services call ``set_parameters_atomically``,
    once per parameter for SetParameters); the flag counts a set once should one call the
    other. The count is ``rejected_parameter_sets`` in the node's diagnostics.
    """

    rejected_parameter_sets = 0
    _in_set = False

    def set_parameters(self, parameter_list):
        """Set parameters one at a time (rclpy); each refusal counts as a rejected set."""
        return self._count_refusals(super().set_parameters, parameter_list)

    def set_parameters_atomically(self, parameter_list):
        """Set parameters all at once (rclpy, and the SetParameters services); count a refusal."""
        return self._count_refusals(super().set_parameters_atomically, parameter_list)

    def _count_refusals(self, call, parameter_list):
        outer = not self._in_set
        self._in_set = True
        try:
            out = call(parameter_list)
        except Exception:
            if outer:
                # e.g. ParameterNotDeclaredException: the service answers it as a refusal too
                self.rejected_parameter_sets += 1
            raise
        finally:
            if outer:
                self._in_set = False
        if outer:
            self.rejected_parameter_sets += sum(
                not r.successful for r in (out if isinstance(out, list) else [out]))
        return out


# --- diagnostics ----------------------------------------------------------------------------

# Levels as ints (the message field is a byte).
OK, WARN, ERROR, STALE = 0, 1, 2, 3
LEVEL_NAMES = ('OK', 'WARN', 'ERROR', 'STALE')


def diagnostic_status(name: str, hardware_id: str, level: int, message: str,
                      values: Mapping[str, Any]) -> DiagnosticStatus:
    """Build a DiagnosticStatus; ``values`` are formatted as key/value strings."""
    st = DiagnosticStatus()
    st.level = bytes([int(level)])
    st.name = name
    st.hardware_id = hardware_id
    st.message = message
    st.values = [KeyValue(key=str(k), value=_fmt(v)) for k, v in values.items()]
    return st


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f'{v:.6g}'
    if isinstance(v, (list, tuple, np.ndarray)):
        return '[' + ', '.join(_fmt(float(x)) for x in v) + ']'
    return str(v)


def diagnostic_array(node: Node, statuses: Sequence[DiagnosticStatus]) -> DiagnosticArray:
    """Wrap statuses in a DiagnosticArray stamped with the node's clock."""
    arr = DiagnosticArray()
    arr.header.stamp = node.get_clock().now().to_msg()
    arr.status = list(statuses)
    return arr


def status_level(st: DiagnosticStatus) -> int:
    """Return the level of a DiagnosticStatus as int (bytes or int in message)."""
    lv = st.level
    return lv[0] if isinstance(lv, (bytes, bytearray)) else int(lv)


class TimingStats:
    """Running statistics of a per-step duration (last/max/mean, deadline misses)."""

    def __init__(self, deadline: float) -> None:
        self.deadline = deadline
        self.last = 0.0
        self.max = 0.0
        self.total = 0.0
        self.count = 0
        self.misses = 0

    def add(self, dt: float) -> None:
        """Record one duration (s)."""
        self.last = dt
        self.max = max(self.max, dt)
        self.total += dt
        self.count += 1
        if dt > self.deadline:
            self.misses += 1

    @property
    def mean(self) -> float:
        """Mean duration (s)."""
        return self.total / self.count if self.count else 0.0


class DropCounter:
    """Count dropped inputs per reason; log a throttled warning naming the reason."""

    def __init__(self, node: Node, period: float = 2.0) -> None:
        self._node = node
        self._period = period
        self._last_log = -math.inf
        self.count = 0
        self.last_reason = ''

    def drop(self, what: str, reason: str) -> None:
        """Count one dropped input of kind ``what`` and why."""
        self.count += 1
        self.last_reason = f'{what}: {reason}'
        self.warn_throttled(f'dropped {what} ({reason}); {self.count} dropped so far')

    def warn_throttled(self, text: str) -> bool:
        """Log ``text`` as a warning unless one was logged in the last period; return if so."""
        now = time.monotonic()
        if now - self._last_log < self._period:
            return False
        self._last_log = now
        self._node.get_logger().warning(text)
        return True


class LatencyWindow:
    """The last ``maxlen`` latencies (s) with median / p99 / max in O(bins), not O(n log n).

    A node reports its latency statistics from a 1 Hz timer in the executor thread that also
    runs the control callbacks; sorting 20000 samples there (1-5 ms) delayed the next sample
    about once a second, which is 1 % of the samples: the p99. Here every sample also goes into
    a histogram of ``resolution`` s bins (samples are evicted from both), so a summary is a
    cumulative sum over the bins. Median and p99 are bin centres (within ``resolution`` / 2
    of the exact order statistic; past ``top`` s the maximum, an upper bound), the maximum is
    exact.
    """

    def __init__(self, maxlen: int = 20000, resolution: float = 1e-6, top: float = 0.05,
                 ) -> None:
        self._values = np.zeros(int(maxlen))
        self._bins = np.zeros(int(round(top / resolution)) + 1, dtype=np.int64)
        self._bin_of = np.zeros(int(maxlen), dtype=np.int64)
        self._scale = 1.0 / resolution
        self._resolution = resolution
        self._n = 0          # samples held
        self._i = 0          # next slot

    def __len__(self) -> int:
        return self._n

    def append(self, latency: float) -> None:
        """Add one latency (s); the oldest one goes when the window is full."""
        i = self._i
        if self._n == len(self._values):
            self._bins[self._bin_of[i]] -= 1
        else:
            self._n += 1
        b = min(max(int(latency * self._scale), 0), len(self._bins) - 1)
        self._bins[b] += 1
        self._bin_of[i] = b
        self._values[i] = latency
        self._i = (i + 1) % len(self._values)

    def values(self) -> np.ndarray:
        """Return the latencies held (s), in no particular order."""
        return self._values[:self._n].copy()

    def summary(self, prefix: str = 'latency') -> dict[str, Any]:
        """Return ``{prefix}_n``, ``_median_ms``, ``_p99_ms``, ``_max_ms``."""
        n = self._n
        if n == 0:
            return {f'{prefix}_n': 0}
        mx = float(self._values[:n].max())
        cum = np.cumsum(self._bins)
        # the first bin whose cumulative count reaches the rank (np.percentile's 'lower')
        ranks = (int(np.floor(0.5 * (n - 1))) + 1, int(np.floor(0.99 * (n - 1))) + 1)
        last = len(self._bins) - 1
        med, p99 = (mx if b == last else min((b + 0.5) * self._resolution, mx)
                    for b in (int(np.searchsorted(cum, r)) for r in ranks))
        return {f'{prefix}_n': n, f'{prefix}_median_ms': med * 1e3,
                f'{prefix}_p99_ms': p99 * 1e3, f'{prefix}_max_ms': mx * 1e3}


def latency_summary(samples: Any) -> dict[str, Any]:
    """Return median / p99 / max (ms) of latencies given in s, for diagnostics and logs."""
    if isinstance(samples, LatencyWindow):
        return samples.summary()
    lat = np.fromiter(samples, dtype=float)
    if lat.size == 0:
        return {'latency_n': 0}
    med, p99 = np.percentile(lat, [50, 99])
    return {'latency_n': int(lat.size),
            'latency_median_ms': float(med * 1e3),
            'latency_p99_ms': float(p99 * 1e3),
            'latency_max_ms': float(lat.max() * 1e3)}


def log_latency_at_exit(node: Node, what: str, summary: dict[str, Any], extra: str) -> None:
    """Log a node's latency summary as it is destroyed (nothing if it measured none)."""
    if not summary.get('latency_n'):
        return
    # A plain logger: the node's own would try to publish to /rosout after shutdown.
    rclpy.logging.get_logger(node.get_name()).info(
        f'{what} latency over {summary["latency_n"]} steps: median '
        f'{summary["latency_median_ms"]:.3f} ms, p99 {summary["latency_p99_ms"]:.3f} ms, max '
        f'{summary["latency_max_ms"]:.3f} ms; {extra}')


# --- process entry point --------------------------------------------------------------------

EXECUTORS = ('single', 'events')


def make_executor(kind: str):
    """Return an executor: 'single' (SingleThreadedExecutor) or 'events' (EventsExecutor)."""
    if kind == 'single':
        return SingleThreadedExecutor()
    if kind == 'events':
        from rclpy.experimental import EventsExecutor
        return EventsExecutor()
    raise ValueError(f'unknown executor {kind!r}; known: {EXECUTORS}')


def executor_kind() -> str:
    """Return the executor selected by TENSEGRITY_EXECUTOR (default: DEFAULT_EXECUTOR)."""
    return os.environ.get('TENSEGRITY_EXECUTOR', DEFAULT_EXECUTOR)


DEFAULT_EXECUTOR = 'events'   # measured in doc/ros.md


# Control-path nodes: real-time scheduling and locked memory by default (as ros2_control's
# controller manager); every other process (experiment, recorder) stays SCHED_OTHER.
RT_NODES = frozenset({'plant_sim', 'hw_interface', 'mpc_controller', 'tension_loop'})
DEFAULT_RT_PRIORITY = 50    # ros2_control's default; below the kernel's IRQ threads (50 on RT)
# The experiment logs every sample and sends the simulated external torque per sample: it
# runs real-time too, 10 below the loop, so that the loop always comes first but a busy
# machine does not starve the run's record (it lost 10 % of the samples otherwise).
OBSERVER_NODES = frozenset({'experiment'})
OBSERVER_BELOW = 10
_OFF = ('', '0', 'off', 'false', 'no')

# What raise_priority applied in this process (a node puts it in its diagnostics).
SCHEDULING: dict[str, Any] = {'policy': 'SCHED_OTHER', 'priority': 0, 'memory_locked': False,
                              'refused': ''}


def _mlockall() -> None:
    """Lock this process's memory (MCL_CURRENT | MCL_FUTURE); OSError if refused."""
    import ctypes
    import resource
    soft, _ = resource.getrlimit(resource.RLIMIT_MEMLOCK)
    if os.geteuid() != 0 and soft != resource.RLIM_INFINITY:
        # Locked with a finite limit, every allocation beyond it would fail later.
        raise OSError(f'RLIMIT_MEMLOCK is {soft // 1024} KiB, not unlimited')
    libc = ctypes.CDLL(None, use_errno=True)
    if libc.mlockall(1 | 2) != 0:      # MCL_CURRENT | MCL_FUTURE
        err = ctypes.get_errno()
        raise OSError(err, os.strerror(err))


def raise_priority(env: Mapping[str, str] | None = None,
                   nodes: Sequence[str] = ()) -> str:
    """Apply the scheduling of a process; return what was applied ('' for nothing).

    A process running a control-path node (:data:`RT_NODES`: plant_sim, hw_interface,
    mpc_controller, tension_loop) asks for SCHED_FIFO at ``TENSEGRITY_RT_PRIORITY``
    (default :data:`DEFAULT_RT_PRIORITY`; ``0`` or ``off`` turns it off) and locks its memory
    (``TENSEGRITY_MLOCK``, default on with real-time scheduling; ``0`` turns it off). The
    experiment node (:data:`OBSERVER_NODES`) gets the same, ``OBSERVER_BELOW`` lower. Other
    processes get SCHED_FIFO only when ``TENSEGRITY_RT_PRIORITY`` is set for them. Refused
    (no root, CAP_SYS_NICE or ``rtprio`` / ``memlock`` in limits.conf), the process says so in
    one line on stderr and runs on at normal priority. ``TENSEGRITY_NICE=-10``: a lower nice
    value. Call it before ``rclpy.init``: Linux schedules threads, and the DDS threads inherit
    from the thread that creates them. The result is kept in :data:`SCHEDULING`.
    """
    env = os.environ if env is None else env
    done = []
    refused = []
    control = bool(RT_NODES & set(nodes))
    observer = not control and bool(OBSERVER_NODES & set(nodes))
    nice = env.get('TENSEGRITY_NICE')
    if nice:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, int(nice))
            done.append(f'nice {int(nice)}')
        except (OSError, ValueError) as exc:
            refused.append(f'nice {nice}: {exc}')
    rt_text = env.get('TENSEGRITY_RT_PRIORITY')
    if rt_text is None:
        rt_text = str(DEFAULT_RT_PRIORITY) if control or observer else ''
    rt = 0
    if rt_text.strip().lower() not in _OFF:
        try:
            rt = int(rt_text)
            if observer and 1 <= rt <= 99:
                rt = max(1, rt - OBSERVER_BELOW)
            if not 1 <= rt <= 99:
                raise ValueError(f'TENSEGRITY_RT_PRIORITY must be 1-99 or off, got {rt_text!r}')
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(rt))
            done.append(f'SCHED_FIFO {rt}')
            SCHEDULING.update(policy='SCHED_FIFO', priority=rt)
        except (OSError, ValueError) as exc:
            refused.append(f'SCHED_FIFO {rt_text}: {exc}')
            rt = 0
    if rt and env.get('TENSEGRITY_MLOCK', '1').strip().lower() not in _OFF:
        try:
            _mlockall()
            done.append('memory locked')
            SCHEDULING['memory_locked'] = True
        except OSError as exc:
            refused.append(f'mlockall: {exc}')
    who = ', '.join(nodes) or os.path.basename(sys.argv[0] or 'process')
    if refused:
        SCHEDULING['refused'] = '; '.join(refused)
        print(f'{who}: real-time scheduling refused ({SCHEDULING["refused"]}); running on '
              f'with {", ".join(done) or "normal priority"} (a rig needs rtprio and memlock in '
              '/etc/security/limits.conf, see README "Real-time scheduling")', file=sys.stderr)
    elif done:
        print(f'{who}: {", ".join(done)}', file=sys.stderr)
    return ', '.join(done)


def scheduling_status() -> dict[str, Any]:
    """Return the scheduling of this process for diagnostics (policy, priority, mlock)."""
    return {'scheduling': SCHEDULING['policy'], 'rt_priority': SCHEDULING['priority'],
            'memory_locked': SCHEDULING['memory_locked'],
            'scheduling_refused': SCHEDULING['refused']}


CONTROLLER_NODES = frozenset({'mpc_controller'})


def _parse_cpu_list(text: str) -> set[int]:
    """Return the CPUs of a list like ``0``, ``0,2`` or ``0-3`` (raise ValueError if not one)."""
    cpus: set[int] = set()
    for part in text.split(','):
        part = part.strip()
        lo, sep, hi = part.partition('-')
        if not lo.strip().isdigit() or (sep and not hi.strip().isdigit()):
            raise ValueError(f'not a CPU list: {text!r} (give e.g. 0, 0,2 or 0-3)')
        a, b = int(lo), int(hi) if sep else int(lo)
        if b < a:
            raise ValueError(f'not a CPU list: {text!r} ({part} runs backwards)')
        cpus.update(range(a, b + 1))
    return cpus


def affinity_for(spec: str, nodes: Sequence[str], allowed: Iterable[int]) -> set[int] | None:
    """Return the CPUs a process running ``nodes`` is pinned to by ``spec`` (None: unpinned).

    ``spec`` (``TENSEGRITY_CPUS``):

    * ``''`` or ``off``: no pinning;
    * ``split``: the MPC on a core of its own (the highest allowed CPU), every other process
      (plant, tension loop, recorder, hardware interface, unnamed ones) on the other allowed
      CPUs; a process holding both kinds (composed) stays unpinned, and so does everything
      on a single CPU;
    * a CPU list (``1``, ``0-1``): this process on those CPUs;
    * ``node=CPUS;node=CPUS;...`` (e.g. ``mpc_controller=1;plant_sim=0;tension_loop=0``):
      per node; a process runs on the union of its nodes' CPUs, unpinned if none is named.

    Only CPUs in ``allowed`` (the process's current affinity) are used; a spec that leaves
    none raises ValueError, as does a malformed one.
    """
    spec = spec.strip()
    allowed_set = set(allowed)
    if spec in ('', 'off'):
        return None
    if spec == 'split':
        if len(allowed_set) < 2:
            return None
        ctrl = {max(allowed_set)}
        kinds = {n in CONTROLLER_NODES for n in nodes} or {False}
        if len(kinds) > 1:
            return None
        return ctrl if kinds == {True} else allowed_set - ctrl
    if '=' in spec:
        want: set[int] = set()
        for item in filter(None, (i.strip() for i in spec.split(';'))):
            name, sep, cpus = item.partition('=')
            if not sep or not name.strip():
                raise ValueError(f'TENSEGRITY_CPUS item {item!r} is not node=CPUS')
            if name.strip() in nodes:
                want |= _parse_cpu_list(cpus)
        if not want:
            return None
    else:
        want = _parse_cpu_list(spec)
    got = want & allowed_set
    if not got:
        raise ValueError(f'TENSEGRITY_CPUS={spec!r} leaves no CPU of the allowed '
                         f'{sorted(allowed_set)}')
    return got


def pin_cpus(nodes: Sequence[str], env: Mapping[str, str] | None = None) -> str:
    """Pin this process to the CPUs ``TENSEGRITY_CPUS`` gives ``nodes`` (see affinity_for).

    Call it before ``rclpy.init`` so that the DDS threads inherit it. A malformed spec or
    one this machine cannot follow is reported on stderr and changes nothing (a node is
    better unpinned than not running). Return what was applied ('' for nothing).
    """
    env = os.environ if env is None else env
    spec = env.get('TENSEGRITY_CPUS', '')
    if not spec or not hasattr(os, 'sched_setaffinity'):
        return ''
    try:
        cpus = affinity_for(spec, nodes, os.sched_getaffinity(0))
        if cpus is None:
            return ''
        os.sched_setaffinity(0, cpus)
    except (OSError, ValueError) as exc:
        print(f'CPU affinity unchanged: {exc}', file=sys.stderr)
        return ''
    return 'CPUs ' + ','.join(str(c) for c in sorted(cpus))


def freeze_startup_objects() -> None:
    """Exclude everything alive now from the cyclic garbage collector.

    After start-up a node holds ~50k long-lived objects (numpy, scipy, rclpy, the MPC); every
    full collection walks all of them (~10-20 ms, in the middle of a period). Frozen, a full
    collection sees only what was allocated since, and the per-message garbage is young.
    No ``gc.collect()`` first: it would stall the executor for those 10-20 ms just after
    plant_sim's timer started, and plant_sim's catch-up turns the burst of ticks after such a
    stall into stamps that run a period ahead of the clock for good (the start-up garbage
    frozen with the rest is a few kB).
    """
    gc.freeze()


def run_node(factory: Callable[[], Node], args: list[str] | None = None,
             name: str | None = None) -> int:
    """Init rclpy, build the node, spin until Ctrl-C/SIGTERM/shutdown, clean up; return 0.

    The shape of ``demo_nodes_py`` talker's main. rclpy's own signal handlers turn SIGINT and
    SIGTERM into a context shutdown, so bringup can stop its children with SIGTERM and they
    still destroy their nodes. A node with a ``done`` future (the experiment) ends the spin
    when it completes; its ``exit_code`` attribute becomes the return value. A ConfigError
    while building the node, or a parameter value rclpy refuses (out of its range, wrong
    type), is reported on one line and returns 2.
    """
    return run_nodes([factory], args, None if name is None else [name])


def unknown_overrides(node: Node) -> list[str]:
    """Return the parameter overrides (-p, --params-file) that name no declared parameter.

    The names of config/mechanism.yaml's ``/**`` section are left out: that file feeds every
    node of the graph, including those that need none of it (recorder).
    """
    shared = set(flatten(load_yaml(config_file('mechanism.yaml'))['/**']['ros__parameters']))
    overrides = getattr(node, '_parameter_overrides', {})
    return sorted(n for n in overrides if not node.has_parameter(n) and n not in shared)


def warn_unknown_overrides(node: Node) -> None:
    """Warn about overrides the node ignores: a misspelt name would otherwise go unnoticed.

    A warning, not a refusal: ROS applies ``/**`` sections and global ``-p`` values to every
    node of a process, so a value meant for another node is legitimate.
    """
    unknown = unknown_overrides(node)
    if unknown:
        known = sorted(node._parameters)
        hints = []
        for n in unknown:
            close = difflib.get_close_matches(n, known, n=1)
            hints.append(f'{n} (did you mean {close[0]}?)' if close else n)
        node.get_logger().warning('ignoring parameters this node does not have: '
                                  + ', '.join(hints))


_STOP: threading.Event | None = None      # the process's stop request (stop_on_signals)


def stop_requested() -> bool:
    """Return True once SIGINT/SIGTERM asked this process to stop (see stop_on_signals).

    For a callback that blocks for long (hw_interface configuring the drives at autostart):
    the spin loop only sees the request when the callback returns.
    """
    return _STOP is not None and _STOP.is_set()


TEARDOWN_TIMEOUT = 10.0     # s a stopping process may take to tear down (env overrides)


class _SignalStop(threading.Event):
    """Set by SIGINT/SIGTERM; ``restore()`` puts the previous handlers back.

    The stop contract of every node process (run_node, run_nodes, the recorder), as rclpy's
    own handler has it:

    * SIGINT is idempotent. A Ctrl-C in the terminal running ``ros2 launch`` reaches every
      process of the group and launch then forwards its own SIGINT to each node: the second
      one must not interrupt the teardown the first one started (a KeyboardInterrupt inside
      ``destroy_node`` left the drives without their quick stop and the bag unclosed).
    * The first SIGINT or SIGTERM stops the spin; the nodes are destroyed, then the context
      is shut down, and the process exits 0.
    * A SIGTERM after the stop was requested (launch escalates to it ``sigterm_timeout``,
      5 s, after its SIGINT) means the teardown hangs: the process ends at once, killed by
      SIGTERM (exit -15), without waiting for the rest of the teardown.
    * The teardown is bounded anyway (:func:`teardown_guard`, ``TEARDOWN_TIMEOUT``).
    """

    def __init__(self) -> None:
        global _STOP
        super().__init__()
        self.signals: list[int] = []
        self._previous = {sig: signal.signal(sig, self._on_signal)
                          for sig in (signal.SIGINT, signal.SIGTERM)}
        _STOP = self

    def _on_signal(self, signum, frame) -> None:
        self.signals.append(signum)
        if not self.is_set():
            self.set()
            return
        if signum == signal.SIGTERM:
            _die_now('SIGTERM during teardown: exiting without finishing it', signum)
        # a repeated SIGINT: the stop is already under way

    def restore(self) -> None:
        """Put the previous handlers back; after a SIGINT stop, SIGINT stays ignored.

        A process that a Ctrl-C stopped is on its way out: launch's forwarded SIGINT can
        still come after the teardown (between here and the interpreter's exit), and must
        not turn a clean exit 0 into a KeyboardInterrupt (exit -2).
        """
        global _STOP
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)
        if signal.SIGINT in self.signals:
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        if _STOP is self:
            _STOP = None


def _die_now(why: str, signum: int | None = None) -> None:
    """End the process at once (a hung teardown): by ``signum`` at its default, else exit 1."""
    try:
        os.write(2, f'[{os.path.basename(sys.argv[0] or "node")}] {why}\n'.encode())
    except OSError:
        pass
    if signum is not None:
        signal.signal(signum, signal.SIG_DFL)
        os.kill(os.getpid(), signum)
    os._exit(1)


class teardown_guard:  # noqa: N801 - used as a context manager, named like one
    """Bound the teardown of a stopping process: ``with teardown_guard(): destroy...``.

    Past ``TEARDOWN_TIMEOUT`` s (env ``TENSEGRITY_TEARDOWN_TIMEOUT``) a watchdog thread
    prints that the teardown hangs and ends the process with exit 1: a stuck driver or DDS
    call cannot keep a node alive for good when nobody escalates to SIGTERM / SIGKILL.
    """

    def __init__(self, timeout: float | None = None) -> None:
        if timeout is None:
            try:
                timeout = float(os.environ.get('TENSEGRITY_TEARDOWN_TIMEOUT', TEARDOWN_TIMEOUT))
            except ValueError:
                timeout = TEARDOWN_TIMEOUT
        self.timeout = timeout
        self._timer: threading.Timer | None = None

    def __enter__(self) -> teardown_guard:
        if self.timeout > 0:
            self._timer = threading.Timer(
                self.timeout, _die_now, (f'teardown did not finish within {self.timeout:g} s '
                                         '(TENSEGRITY_TEARDOWN_TIMEOUT): exiting',))
            self._timer.daemon = True
            self._timer.start()
        return self

    def __exit__(self, *exc: object) -> None:
        if self._timer is not None:
            self._timer.cancel()


def stop_on_signals() -> _SignalStop:
    """Take SIGINT and SIGTERM from rclpy: an Event the spin loop checks (see run_nodes).

    With rclpy's own handlers (``rclpy.init`` without ``SignalHandlerOptions.NO``) the
    context went down first, while the executor could still be inside a callback: a publish
    there logged a FATAL "context is invalid" on most Ctrl-C, and a node's ``destroy_node``
    could no longer publish (the experiment's release of the external torque). Here the spin
    ends, the nodes are destroyed, then the context is shut down. What repeated signals do:
    :class:`_SignalStop`.
    """
    return _SignalStop()


def shutdown_follows(wait: float = 0.5, poll: float = 0.01) -> bool:
    """Return True if rclpy's context is, or within ``wait`` s becomes, shut down."""
    deadline = time.monotonic() + wait
    while rclpy.ok():
        if time.monotonic() >= deadline:
            return False
        time.sleep(poll)
    return True


def run_nodes(factories: Sequence[Callable[[], Node]], args: list[str] | None = None,
              names: Sequence[str] | None = None) -> int:
    """Run several nodes in one process on one executor (composition); see :func:`run_node`.

    The nodes are built in order and destroyed in reverse order. The spin ends when any
    node's ``done`` future completes; the exit code is the first non-zero ``exit_code``.
    ``names`` (the nodes' names) select the CPUs of ``TENSEGRITY_CPUS`` (:func:`pin_cpus`).
    """
    pin_cpus(list(names or ()))
    raise_priority(nodes=list(names or ()))
    dds_profile.apply()     # the shipped Fast DDS profile unless the user set one
    stop = stop_on_signals()
    args = args if args is not None else sys.argv
    set_process_args(args)
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    nodes: list[Node] = []
    executor = None
    try:
        for factory in factories:
            try:
                nodes.append(factory())
            except ValueError as exc:
                # A value the node's own classes refuse while it is built (a parameter out of
                # what the model allows): the same one-line report as a ConfigError. Only
                # here: a ValueError while running is a bug and keeps its traceback.
                raise ConfigError(str(exc)) from None
            warn_unknown_overrides(nodes[-1])
        executor = make_executor(executor_kind())
        for node in nodes:
            executor.add_node(node)
        dones = [d for d in (getattr(n, 'done', None) for n in nodes) if d is not None]
        freeze_startup_objects()
        # spin_once in a loop rather than spin(): rclpy's EventsExecutor.spin() (Jazzy) does
        # not return on SIGINT/SIGTERM; spin_once does, for both executors.
        while not stop.is_set() and rclpy.ok() and not any(d.done() for d in dones):
            try:
                executor.spin_once(timeout_sec=0.1)
            except RuntimeError:
                # EventsExecutor may raise from a callback interrupted by shutdown, a moment
                # before rclpy.ok() turns False (seen once on SIGTERM in a loaded test run:
                # "Unable to convert call argument '0' to Python object", exit 1).
                if stop.is_set() or shutdown_follows():
                    break
                raise
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ConfigError, ParameterException) as exc:
        # A parameter file or -p value the node refuses (range, type, cross-check): one line
        # naming the value, no traceback.
        print(f'configuration error: {exc}', file=sys.stderr)
        return 2
    finally:
        # Teardown after a requested stop: a failure here (seen once in ~20 loaded runs, at
        # the executor's shutdown) must not skip the remaining steps or turn a clean run into
        # exit 1; it is printed with its traceback for the log.
        steps = [getattr(executor, 'shutdown', None)]
        steps += [getattr(n, 'destroy_node', None) for n in reversed(nodes)]
        with teardown_guard():
            for step in steps + [rclpy.try_shutdown]:
                if step is None:
                    continue
                try:
                    step()
                except Exception:  # noqa: BLE001 - teardown goes on, the traceback is printed
                    print('teardown error (ignored):', file=sys.stderr)
                    traceback.print_exc()
        stop.restore()
    codes = [int(getattr(n, 'exit_code', 0)) for n in nodes]
    return next((c for c in codes if c != 0), 0)
