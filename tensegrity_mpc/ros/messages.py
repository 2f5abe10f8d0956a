# SPDX-License-Identifier: Apache-2.0
"""Message <-> numpy conversions and the stamp gate the nodes judge their inputs by.

The conversions are strict: a message with NaN/inf values, wrong lengths, unknown or missing
joint names raises :class:`MessageError` (a ``ValueError``) with the reason, so that a node can
drop it, count it and keep its last valid input. Nothing here holds control logic.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
import math
from typing import NamedTuple

from builtin_interfaces.msg import Time as TimeMsg
import numpy as np
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from tensegrity_mpc.ros.names import JOINT_NAMES, MOTOR_NAMES


class MessageError(ValueError):
    """A received message is malformed (NaN/inf, wrong length, unknown names, bad times)."""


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


def applied_command_msg(stamp_ns: int, velocity: Sequence[float]) -> JointState:
    """Build a ``motor_velocity_applied`` message.

    The pulley velocities (rad/s) that act from the sample stamped ``stamp_ns`` to the next,
    as the drives (or plant_sim) applied them.
    """
    msg = JointState()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.name = list(MOTOR_NAMES)
    msg.velocity = [float(v) for v in velocity]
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


#: linear-interpolation error (rad, m; rad/s, m/s) :func:`thin_trajectory` may leave at a
#: dropped point: far below the encoders' resolution (0.2 deg, 1.6 um) and the tracking error
THIN_TOLERANCE = {'theta': 1e-5, 'cable_1': 1e-6, 'cable_2': 1e-6}
THIN_VELOCITY_TOLERANCE = {'theta': 1e-4, 'cable_1': 1e-5, 'cable_2': 1e-5}


def thin_trajectory(times: np.ndarray, names: Sequence[str], positions: np.ndarray,
                    velocities: np.ndarray | None = None, max_step: float = 0.25) -> np.ndarray:
    """Return the indices of the points worth sending (the first and the last among them).

    From each kept point, the farthest next one (at most ``max_step`` s on) whose straight
    line to it reproduces every point in between within :data:`THIN_TOLERANCE` (and the
    velocities within :data:`THIN_VELOCITY_TOLERANCE`): the controller interpolates
    linearly between points, so what it gets differs from the full reference by at most
    those tolerances at any time. A fast move keeps most points; a hold, a ramp or a step
    keeps its ends and corners. Why: rclpy turns a JointTrajectory into Python objects in
    the receiving node's executor thread, about 15 us per point; the 30 s reference at 7 ms
    (4714 points) held the controller's thread for 45-55 ms, so the tension loop got no
    set-point for 6 periods and stopped the motors just before track_30s began, and the
    1201-point cable segment of stiffness_70deg (a hold, then a ramp: a corner no uniform
    stride reproduces) held it for ~25 ms (issue 18, idle runs flagged).
    """
    t = np.asarray(times, dtype=float)
    n = len(t)
    cols = np.asarray(positions, dtype=float).reshape(n, len(names))
    tols = np.array([THIN_TOLERANCE.get(nm, 0.0) for nm in names])
    if velocities is not None:
        cols = np.hstack([cols, np.asarray(velocities, dtype=float).reshape(n, len(names))])
        tols = np.concatenate([tols, [THIN_VELOCITY_TOLERANCE.get(nm, 0.0) for nm in names]])
    if n <= 2:
        return np.arange(n)

    def fits(i: int, j: int) -> bool:
        w = ((t[i + 1:j] - t[i]) / (t[j] - t[i]))[:, None]
        line = cols[i] + w * (cols[j] - cols[i])
        return bool(np.all(np.abs(line - cols[i + 1:j]) <= tols))

    keep, i = [0], 0
    while i < n - 1:
        far = min(n - 1, max(i + 1, int(np.searchsorted(t, t[i] + max_step * (1 + 1e-9),
                                                         side='right')) - 1))
        # gallop out from i, then bisect between the last span that fits and the first that
        # does not (whichever j is taken, it fits: the guarantee never rests on monotonicity)
        good, bad, j = i + 1, None, i + 2
        while j < far:
            if not fits(i, j):
                bad = j
                break
            good, j = j, i + 2 * (j - i)
        if bad is None and far > good:
            if fits(i, far):
                good = far
            else:
                bad = far
        if bad is not None:
            while bad - good > 1:
                mid = (good + bad) // 2
                good, bad = (mid, bad) if fits(i, mid) else (good, mid)
        keep.append(good)
        i = good
    return np.asarray(keep)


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
