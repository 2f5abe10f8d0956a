# SPDX-License-Identifier: Apache-2.0
"""The paper's experiments (section 4) as data: reference segments, phases and modes.

An experiment is a list of reference segments (each what one ``trajectory_msgs/JointTrajectory``
carries: joint names, times and points), a phase/mode schedule and the rig's initial state.
The lockstep runner and the ``experiment`` node both play it, so the same protocol runs in
simulation and on the rig.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
import inspect
import math
from typing import Any

import numpy as np

from tensegrity_mpc import model as M
from tensegrity_mpc.analysis.runlog import PHASE_HOLD, PHASE_STIFFNESS, PHASE_TRACKING
from tensegrity_mpc.control import reference

DEG = math.pi / 180.0
# Nominal pretension |tau| (N) the rig starts at and the tracking references keep where the
# cables allow; 8.6 N gives K_theta = 0.985 N m/rad at 70 deg, the start value of the paper's
# stiffness experiment (Fig. 4).
DEFAULT_PRETENSION = reference.DEFAULT_PRETENSION
HOLD_AFTER_TRACKING = 3.0   # s of hold after each tracking trajectory (static error window)
REFERENCE_PERIOD = 0.01     # s between reference points (linear interpolation error < 1e-4 rad)


@dataclass(frozen=True)
class Segment:
    """One reference message: published at ``start`` (s since experiment start)."""

    start: float
    joint_names: tuple[str, ...]
    times: np.ndarray        # (n,) s since ``start``
    positions: np.ndarray    # (n, len(joint_names))
    velocities: np.ndarray   # (n, len(joint_names))


@dataclass(frozen=True)
class Phase:
    """A phase of the protocol with the controller mode it runs in."""

    name: str
    start: float
    end: float
    mode: str


@dataclass(frozen=True)
class Experiment:
    """A named closed-loop experiment."""

    name: str
    duration: float
    theta0: float                 # initial angle (rad), the rig at rest in equilibrium
    tau0: np.ndarray              # initial tensions (N)
    segments: tuple[Segment, ...]
    phases: tuple[Phase, ...]
    description: str = ''
    extra: dict = field(default_factory=dict)

    def phase_at(self, t: float) -> Phase:
        """Return the phase running at time t (the last one after the end)."""
        for ph in self.phases:
            if t < ph.end:
                return ph
        return self.phases[-1]

    def mode_at(self, t: float) -> str:
        """Return the controller mode scheduled at time t."""
        return self.phase_at(t).mode

    def external_torque_at(self, t: float) -> float:
        """Return the external torque (N m) the protocol applies at time t (simulator only)."""
        for start, end, torque in self.extra.get('torque_schedule', ()):
            if start <= t < end:
                return float(torque)
        return 0.0

    def segment_at(self, t: float) -> Segment:
        """Return the reference segment in force at time t."""
        current = self.segments[0]
        for seg in self.segments:
            if seg.start <= t + 1e-12:
                current = seg
        return current


def quintic(t: np.ndarray, duration: float, start: float, end: float,
            ) -> tuple[np.ndarray, np.ndarray]:
    """Fifth-order polynomial from start to end over duration, rest to rest (pos, vel)."""
    s = np.clip(np.asarray(t, dtype=float) / duration, 0.0, 1.0)
    pos = start + (end - start) * (10 * s ** 3 - 15 * s ** 4 + 6 * s ** 5)
    vel = (end - start) / duration * (30 * s ** 2 - 60 * s ** 3 + 30 * s ** 4)
    return pos, vel


def pretension_lambda(p: M.MechanismParams, theta: float, limits: M.TensionLimits,
                      pretension: float = DEFAULT_PRETENSION) -> float:
    """Null-space coordinate of the reference pretension at theta (the MPC's own policy)."""
    return float(reference.pretension_lambda(p, limits, np.array([theta]), pretension)[0])


def _tracking_segment(duration: float, total: float, th0: float, th1: float) -> Segment:
    times = np.arange(0.0, total + 1e-9, REFERENCE_PERIOD)
    pos, vel = quintic(times, duration, th0, th1)
    return Segment(0.0, ('theta',), times, pos[:, None], vel[:, None])


def tracking_experiment(name: str, duration: float, p: M.MechanismParams,
                        limits: M.TensionLimits, pretension: float = DEFAULT_PRETENSION,
                        start_deg: float = 90.0, end_deg: float = 45.0,
                        mode: str | None = None) -> Experiment:
    """Quintic trajectory start -> end over ``duration`` then a hold (paper's Fig. 3)."""
    th0, th1 = start_deg * DEG, end_deg * DEG
    total = duration + HOLD_AFTER_TRACKING
    mode = mode or ('tracking' if duration >= 10.0 else 'tracking_fast')
    tau0 = M.tensions_for_lambda(p, th0, pretension_lambda(p, th0, limits, pretension))
    return Experiment(
        name=name, duration=total, theta0=th0, tau0=tau0,
        segments=(_tracking_segment(duration, total, th0, th1),),
        phases=(Phase(PHASE_TRACKING, 0.0, duration, mode),
                Phase(PHASE_HOLD, duration, total, mode)),
        description=f'{start_deg:g} -> {end_deg:g} deg in {duration:g} s (quintic), '
                    f'then {HOLD_AFTER_TRACKING:g} s hold',
    )


def stiffness_experiment(p: M.MechanismParams, limits: M.TensionLimits,
                         pretension: float = DEFAULT_PRETENSION, track_time: float = 30.0,
                         hold_time: float = 2.0, modulation_time: float = 10.0,
                         theta_deg: float = 70.0) -> Experiment:
    """90 -> 70 deg in 30 s, then stiffness modulation to lambda_max holding 70 deg (Fig. 4).

    tau^i are the reference tensions at the end of tracking, tau^f those of lambda_max
    (highest pretension the limits allow); the cables move linearly from rho^i to rho^f.
    The times and the angle can be given (``experiment_args``), e.g. a short run for a test.
    """
    _check_stiffness_args(track_time=track_time, hold_time=hold_time,
                          modulation_time=modulation_time, theta_deg=theta_deg)
    th0, thf = 90.0 * DEG, theta_deg * DEG
    t_mod = track_time + hold_time
    total = t_mod + modulation_time
    tau0 = M.tensions_for_lambda(p, th0, pretension_lambda(p, th0, limits, pretension))
    tau_i = M.tensions_for_lambda(p, thf, pretension_lambda(p, thf, limits, pretension))
    tau_f = M.tensions_for_lambda(p, thf, M.lambda_bounds(p, thf, limits).lam_max)
    rho_i, rho_f = M.rho_for_tensions(p, thf, tau_i), M.rho_for_tensions(p, thf, tau_f)
    # The modulation segment starts with the hold: the controller switches to the stiffness
    # weights as tracking ends and settles the cables at rho^i before they start to move,
    # so the ramp starts from rest instead of from wherever the tracking weights left them.
    times = np.arange(0.0, hold_time + modulation_time + 1e-9, REFERENCE_PERIOD)
    s = np.clip((times - hold_time) / modulation_time, 0.0, 1.0)[:, None]
    rho = rho_i + s * (rho_f - rho_i)
    rho_dot = np.where((times > hold_time)[:, None], (rho_f - rho_i) / modulation_time, 0.0)
    mod_pos = np.column_stack([np.full(times.size, thf), rho])
    mod_vel = np.column_stack([np.zeros(times.size), rho_dot])
    track = _tracking_segment(track_time, track_time, th0, thf)
    modulation = Segment(track_time, ('theta', 'cable_1', 'cable_2'), times, mod_pos, mod_vel)
    return Experiment(
        name='stiffness_70deg', duration=total, theta0=th0, tau0=tau0,
        segments=(track, modulation),
        phases=(Phase(PHASE_TRACKING, 0.0, track_time, 'tracking'),
                Phase(PHASE_HOLD, track_time, t_mod, 'stiffness'),
                Phase(PHASE_STIFFNESS, t_mod, total, 'stiffness')),
        description=f'90 -> {theta_deg:g} deg in {track_time:g} s, {hold_time:g} s hold at '
                    f'rho^i (stiffness weights), {modulation_time:g} s stiffness modulation '
                    'to lambda_max',
        extra={'tau_i': tau_i.tolist(), 'tau_f': tau_f.tolist(),
               'k_theta_i': M.angular_stiffness(p, thf, tau_i),
               'k_theta_f': M.angular_stiffness(p, thf, tau_f)},
    )


# The probe's arguments come from users (experiment_args, JSON): each is checked here so that
# a bad value is a one-line error naming it, not a numpy exception or a huge allocation.
_PROBE_LONGEST = 3600.0          # s, longest protocol accepted


def _number(name: str, v: Any, lo: float, lo_open: bool) -> None:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f'{name} must be a finite number, got {v!r}')
    if v < lo or (lo_open and v == lo):
        raise ValueError(f'{name} must be {">" if lo_open else ">="} {lo:g}, got {v!r}')


def _angle_deg(theta_deg: Any) -> None:
    _number('theta_deg', theta_deg, 0.0, True)
    if theta_deg >= 180.0:
        raise ValueError(f'theta_deg must be < 180, got {theta_deg!r}')


def _check_stiffness_args(*, track_time, hold_time, modulation_time, theta_deg) -> None:
    _number('track_time', track_time, REFERENCE_PERIOD, False)
    _number('hold_time', hold_time, 0.0, False)
    _number('modulation_time', modulation_time, REFERENCE_PERIOD, False)
    _angle_deg(theta_deg)
    total = track_time + hold_time + modulation_time
    if total > _PROBE_LONGEST:
        raise ValueError(f'the protocol would last {total:g} s (track_time + hold_time + '
                         f'modulation_time); at most {_PROBE_LONGEST:g} s')


def _check_probe_args(*, theta_deg, levels, torque, tension_margin, ramp, settle,
                      step_time) -> None:
    _angle_deg(theta_deg)
    if isinstance(levels, bool) or not isinstance(levels, int) or not 1 <= levels <= 100:
        raise ValueError(f'levels must be an integer in [1, 100], got {levels!r}')
    _number('torque', torque, 0.0, True)
    _number('tension_margin', tension_margin, 0.0, False)
    _number('ramp', ramp, 0.0, True)
    _number('settle', settle, 0.0, False)
    _number('step_time', step_time, REFERENCE_PERIOD, False)
    total = levels * (settle + 5 * step_time)
    if total > _PROBE_LONGEST:
        raise ValueError(f'the protocol would last {total:g} s (levels x (settle + 5 '
                         f'step_time)); at most {_PROBE_LONGEST:g} s')


def stiffness_probe_experiment(p: M.MechanismParams, limits: M.TensionLimits,
                               theta_deg: float = 70.0, levels: int = 5,
                               torque: float = 0.02, tension_margin: float = 0.3,
                               ramp: float = 1.0, settle: float = 1.5,
                               step_time: float = 3.0) -> Experiment:
    """Measure K_theta = dGamma/dtheta with external torque steps at several lambda.

    At each pretension level the controller (mode ``hold_cables``: cables held, angle free, as
    with the motors locked) holds the cables at the rho of that lambda while the end effector
    receives torque steps 0, +G, -G, +G/2, -G/2 (N m); the stiffness is the slope of the
    torque against the steady angle. The levels span the part of the band of eq. (22) where
    the deflection G / K_theta keeps both tensions ``tension_margin`` inside the limits
    (with the cables held, dtau/dtheta = k L [-sin, cos](theta / 2)).
    """
    _check_probe_args(theta_deg=theta_deg, levels=levels, torque=torque,
                      tension_margin=tension_margin, ramp=ramp, settle=settle,
                      step_time=step_time)
    th = theta_deg * DEG
    b = M.lambda_bounds(p, th, limits)
    grid = np.linspace(b.lam_min, b.lam_max, 2001)
    tau = np.outer(grid, M.null_space(p, th))
    k_theta = p.k * p.L ** 2 - 0.5 * p.L * (tau @ np.array([math.cos(th / 2),
                                                              math.sin(th / 2)]))
    swing = np.outer(torque / k_theta, p.k * p.L * np.array([math.sin(th / 2),
                                                              math.cos(th / 2)]))
    ok = np.all((tau - swing >= limits.tau_min + tension_margin)
                & (tau + swing <= limits.tau_max - tension_margin), axis=1)
    if not np.any(ok):
        raise ValueError(f'a torque of {torque} N m deflects the cables out of the limits at '
                         f'every pretension at {theta_deg} deg; use a smaller torque')
    lams = np.linspace(grid[ok][0], grid[ok][-1], levels)
    steps = (0.0, torque, -torque, 0.5 * torque, -0.5 * torque)
    per_level = settle + step_time * len(steps)
    rho = [M.rho_for_tensions(p, th, M.tensions_for_lambda(p, th, lam)) for lam in lams]
    segments, schedule, windows = [], [], []
    for i, lam in enumerate(lams):
        t0 = i * per_level
        start = rho[i - 1] if i else rho[0]
        times = np.arange(0.0, per_level + 1e-9, REFERENCE_PERIOD)
        s = np.clip(times / ramp, 0.0, 1.0)[:, None] if i else np.ones((times.size, 1))
        r = start + s * (rho[i] - start)
        rd = np.gradient(r, times, axis=0)
        pos = np.column_stack([np.full(times.size, th), r])
        vel = np.column_stack([np.zeros(times.size), rd])
        segments.append(Segment(t0, ('theta', 'cable_1', 'cable_2'), times, pos, vel))
        for j, g in enumerate(steps):
            a = t0 + settle + j * step_time
            schedule.append((a, a + step_time, g))
            # steady part of each step: its second half
            windows.append({'level': i, 'lambda': float(lam), 'torque': g,
                            'start': a + 0.5 * step_time, 'end': a + step_time})
    total = per_level * levels
    return Experiment(
        name='stiffness_probe', duration=total, theta0=th,
        tau0=M.tensions_for_lambda(p, th, lams[0]), segments=tuple(segments),
        phases=(Phase(PHASE_HOLD, 0.0, total, 'hold_cables'),),
        description=f'K_theta by torque steps of +-{torque:g} N m at {theta_deg:g} deg, '
                    f'{levels} pretension levels',
        extra={'torque_schedule': schedule, 'probe_windows': windows,
               'lambdas': lams.tolist(), 'theta': th,
               'k_theta_eq5': [M.angular_stiffness(p, th, M.tensions_for_lambda(p, th, lam))
                               for lam in lams]},
    )


# --- identification (issue 16) -------------------------------------------------------------
# Equilibria visited by ``identify``: (angle deg, share of the admissible pretension band).
# They span 55-125 deg and the band at each angle, so the static relation sees different
# theta and |tau| (what separates the load-cell offsets from the encoder and cable zeros).
IDENTIFY_POINTS = ((90.0, 0.5), (70.0, 0.2), (70.0, 0.8), (57.0, 0.5), (90.0, 0.85),
                   (110.0, 0.5), (122.0, 0.5), (105.0, 0.15), (90.0, 0.15), (90.0, 0.5))


def identify_experiment(p: M.MechanismParams, limits: M.TensionLimits,
                        tension_margin: float = 0.8, sweep_time: float = 4.0,
                        settle: float = 1.0, step_time: float = 1.2,
                        step_tension: float = 0.45, points=IDENTIFY_POINTS) -> Experiment:
    """Excitation for ``tensegrity-identify``: slow sweeps, cable steps, free oscillations.

    The controller holds the cables (mode ``hold_cables``: rho tracked, angle free) at the
    cable positions of a sequence of equilibria ``points`` (angle, share of the pretension
    band shrunk by ``tension_margin`` N on each side). Between points the cables move slowly
    (quintic over ``sweep_time``): quasi-static data for the static relation (2)/(4). At each
    point, after ``settle`` s, each cable in turn steps by ``step_tension / k`` (a 0.1 s
    quintic) and back, each held ``step_time`` s: the end effector oscillates freely against
    the held cables (bar dynamics (8)) and the drives answer fast velocity changes (motor
    equation (9)). The planned tensions stay ``tension_margin - step_tension`` N inside the
    limits with the nominal parameters, which absorbs a few percent of k and load-cell error.
    """
    for name, v in (('tension_margin', tension_margin), ('sweep_time', sweep_time),
                    ('settle', settle), ('step_time', step_time),
                    ('step_tension', step_tension)):
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                or v <= 0:
            raise ValueError(f'{name} must be a finite number > 0, got {v!r}')
    if step_tension >= tension_margin:
        raise ValueError(f'step_tension ({step_tension}) must be below tension_margin '
                         f'({tension_margin}) so that the steps stay inside the limits')
    inner = M.TensionLimits(limits.tau_min + tension_margin, limits.tau_max - tension_margin)
    targets = []
    for th_deg, share in points:
        th = th_deg * DEG
        try:
            b = M.lambda_bounds(p, th, inner)
        except ValueError as exc:
            raise ValueError(f'identify point {th_deg} deg: {exc}') from None
        lam = b.lam_min + float(share) * (b.lam_max - b.lam_min)
        tau = M.tensions_for_lambda(p, th, lam)
        targets.append((th, M.rho_for_tensions(p, th, tau), tau))
    step = 0.03
    per_point = sweep_time + settle + 4 * step_time
    drho = step_tension / p.k
    segments, t0 = [], 0.0
    for i, (_, rho, _) in enumerate(targets):
        prev = targets[i - 1][1] if i else rho
        times = np.arange(0.0, per_point + 1e-9, REFERENCE_PERIOD)
        s, sd = quintic(times, sweep_time, 0.0, 1.0) if i else (np.ones(times.size),
                                                                np.zeros(times.size))
        r = prev + s[:, None] * (rho - prev)
        rd = sd[:, None] * (rho - prev)
        for j in range(4):          # cable 1 up, back, cable 2 up, back
            a = sweep_time + settle + j * step_time
            cable, sign = j // 2, (1.0 if j % 2 == 0 else -1.0)
            ps, vs = quintic(times - a, step, 0.0, sign * drho)
            on = times >= a
            r[:, cable] += np.where(on, ps, 0.0)
            rd[:, cable] += np.where(on, vs, 0.0)
        theta = np.array([M.equilibrium_angle(p, x) for x in r])
        pos = np.column_stack([theta, r])
        vel = np.column_stack([np.gradient(theta, times), rd])
        segments.append(Segment(t0, ('theta', 'cable_1', 'cable_2'), times, pos, vel))
        t0 += per_point
    return Experiment(
        name='identify', duration=t0, theta0=targets[0][0],
        tau0=targets[0][2],
        segments=tuple(segments),
        phases=(Phase(PHASE_HOLD, 0.0, t0, 'identify'),),
        description=f'identification: {len(targets)} equilibria {min(pt[0] for pt in points):g}'
                    f'-{max(pt[0] for pt in points):g} deg, slow sweeps, cable steps of '
                    f'{step_tension:g} N with free oscillations ({t0:g} s)',
        extra={'identify_points': [list(pt) for pt in points],
               'step_tension': step_tension, 'tension_margin': tension_margin},
    )


# Formulation an experiment runs with unless one is given: identify needs the cables moved
# faster than the torque formulation's tension loop moves them, and smooth motor commands
# (the tension loop's steps saturate the drives, which the motor model leaves out).
PREFERRED_FORMULATION = {'identify': 'velocity'}

EXPERIMENTS = ('track_30s', 'track_5s', 'track_1s', 'stiffness_70deg', 'stiffness_probe',
               'identify')
GROUPS = {'paper': EXPERIMENTS[:4]}


def expand(names: list[str] | tuple[str, ...]) -> list[str]:
    """Expand group names (``paper``) and check every name; raises ValueError on unknowns."""
    out: list[str] = []
    for name in names:
        if name in GROUPS:
            out.extend(GROUPS[name])
        elif name in EXPERIMENTS:
            out.append(name)
        else:
            known = ', '.join(list(EXPERIMENTS) + list(GROUPS))
            raise ValueError(f'unknown experiment {name!r}; known: {known}')
    return out


def get_experiment(name: str, p: M.MechanismParams, limits: M.TensionLimits,
                   pretension: float = DEFAULT_PRETENSION) -> Experiment:
    """Return the named experiment for the given mechanism and limits."""
    if name.startswith('track_') and name.endswith('s') and name in EXPERIMENTS:
        return tracking_experiment(name, float(name[6:-1]), p, limits, pretension)
    if name == 'stiffness_70deg':
        return stiffness_experiment(p, limits, pretension)
    if name == 'stiffness_probe':
        return stiffness_probe_experiment(p, limits)
    if name == 'identify':
        return identify_experiment(p, limits)
    expand([name])  # raises with the list of known names
    raise ValueError(f'{name!r} is a group, not an experiment')


# Experiments whose protocol can be shortened with keyword arguments (``experiment_args``).
_EXPERIMENT_FACTORIES = {
    'stiffness_70deg': 'stiffness_experiment',
    'stiffness_probe': 'stiffness_probe_experiment',
    'identify': 'identify_experiment',
}


def build_experiment(name: str, p, limits, pretension: float = 8.6,
                     args: Mapping[str, Any] | None = None):
    """Return the named Experiment; ``args`` are keyword arguments of its factory.

    Without ``args`` this is :func:`get_experiment`. With them
    (``stiffness_70deg``: ``track_time``, ``hold_time``, ``modulation_time``, ``theta_deg``;
    ``stiffness_probe``: ``levels``, ``torque``, ``settle``, ``step_time``, ...;
    ``identify``: ``points``, a list of [angle deg, pretension share], ...) the
    protocol is built by its factory, e.g. a short probe for a test. The experiment node and
    the runner call this with the same values, so both see the same protocol.
    """
    pre = {} if math.isclose(pretension, 8.6) else {'pretension': pretension}
    if not args:
        return get_experiment(name, p, limits, **pre)
    if name not in _EXPERIMENT_FACTORIES:
        raise ValueError(f'experiment_args are supported for {sorted(_EXPERIMENT_FACTORIES)}, '
                         f'not {name!r}')
    factory = globals()[_EXPERIMENT_FACTORIES[name]]
    if 'pretension' in inspect.signature(factory).parameters:
        args = {**pre, **args}
    return factory(p, limits, **dict(args))
