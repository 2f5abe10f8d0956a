# SPDX-License-Identifier: Apache-2.0
"""The true plant: what the controller's model leaves out, simulated at 1 kHz.

The mechanism obeys the full nonlinear dynamics (8)-(10) of ``tensegrity_mpc.model`` with
slack cables carrying no tension. Around it sit the parts a rig has and the model lacks:

* two motor drives in velocity mode: a PI velocity loop (conditional-integration anti-windup,
  torque saturation) turns the commanded pulley velocity, zero-order held over one sample,
  into the motor torque ``C_i`` of ``R C_i = I_m rho_ddot + C_v rho_dot + R^2 tau_i``;
* Coulomb friction on the motors (smoothed with tanh) and optional viscous pivot damping;
* sensors as on the rig: a 1600-count end-effector encoder, motor encoders and velocity
  actual on the drives, two load cells with gain error, offset and Gaussian noise, an
  optional transport delay;
* parameter mismatch: the ``realistic`` profile draws the true k, m, I_m, C_v, friction and
  sensor errors from the seed; ``ideal`` uses the nominal parameters.

Integration is classical RK4 with a fixed step (``integration_step``, 1 ms by default: seven
substeps per 7 ms sample), written out on Python floats because one sample must cost a few
tens of microseconds. ``Plant.rhs`` exposes the same right-hand side for tests. See
doc/plant.md for the values and why.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field, fields
import math
from typing import Any, NamedTuple

import numpy as np

from tensegrity_mpc import model
from tensegrity_mpc.model import ConfigError, MechanismParams

TWO_PI = 2.0 * math.pi
PROFILES = ('ideal', 'realistic')
MISMATCHED_PARAMS = ('k', 'm', 'I_m', 'C_v')
# RK4's stability interval on the negative real axis is about 2.785; keep a margin.
_RK4_MAX_RATE_STEP = 1.5
_NOISE_BLOCK = 4096


class Measurement(NamedTuple):
    """What the rig's sensors report at one sample (SI units)."""

    t: float               # sample time (s)
    theta: float           # end-effector angle, quantised encoder (rad)
    rho: np.ndarray        # cable displacements R alpha from the motor encoders (m), (2,)
    theta_dot: float       # backward difference of the quantised encoder (rad/s)
    rho_dot: np.ndarray    # R times the drives' velocity actual (m/s), (2,)
    tau: np.ndarray        # load-cell tensions with gain error, offset and noise (N), (2,)


# --- configuration -------------------------------------------------------------------------

def _number(name: str, value: Any, *, lo: float | None = None, lo_open: bool = False,
            hi: float | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise ConfigError(f'{name} must be a number, got {value!r} ({type(value).__name__})')
    v = float(value)
    if not math.isfinite(v):
        raise ConfigError(f'{name} must be finite, got {value!r}')
    if lo is not None and (v < lo or (lo_open and v == lo)):
        raise ConfigError(f'{name} must be {">" if lo_open else ">="} {lo}, got {v!r}')
    if hi is not None and v > hi:
        raise ConfigError(f'{name} must be <= {hi}, got {v!r}')
    return v


def _integer(name: str, value: Any, *, lo: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ConfigError(f'{name} must be an integer, got {value!r} ({type(value).__name__})')
    if value < lo:
        raise ConfigError(f'{name} must be >= {lo}, got {value!r}')
    return int(value)


def _section(name: str, values: Any, cls: type) -> Any:
    """Build the dataclass ``cls`` from a mapping, refusing unknown keys."""
    if not isinstance(values, Mapping):
        raise ConfigError(f'{name} must be a mapping, got {values!r}')
    known = {f.name for f in fields(cls)} - {'_prefix'}
    unknown = sorted(set(values) - known)
    if unknown:
        raise ConfigError(f'unknown parameter(s) {[f"{name}.{u}" for u in unknown]}; '
                          f'known: {sorted(known)}')
    return cls(**values, _prefix=name)


@dataclass(frozen=True)
class DriveConfig:
    """Velocity loop of each motor drive, in pulley-shaft units.

    The PI gains are given as a loop shape and turned into gains with the *true* I_m, as an
    auto-tuned drive would: ``kp = I_m * bandwidth``, ``ki = kp * integral_corner``.
    """

    bandwidth: float = 400.0       # kp / I_m (rad/s)
    integral_corner: float = 100.0  # ki / kp (rad/s), PI zero
    torque_limit: float = 0.4      # |C| saturation (N m at the pulley)
    velocity_limit: float = 50.0   # |command| clamp (rad/s at the pulley)
    _prefix: str = 'drive'

    def __post_init__(self) -> None:
        p = self._prefix
        object.__setattr__(self, 'bandwidth', _number(f'{p}.bandwidth', self.bandwidth,
                                                      lo=0.0, lo_open=True))
        object.__setattr__(self, 'integral_corner',
                           _number(f'{p}.integral_corner', self.integral_corner, lo=0.0))
        object.__setattr__(self, 'torque_limit', _number(f'{p}.torque_limit', self.torque_limit,
                                                         lo=0.0, lo_open=True))
        object.__setattr__(self, 'velocity_limit',
                           _number(f'{p}.velocity_limit', self.velocity_limit,
                                   lo=0.0, lo_open=True))


@dataclass(frozen=True)
class SensorConfig:
    """Resolutions of the encoders (properties of the hardware, kept in every profile)."""

    encoder_counts_per_rev: int = 1600    # end-effector encoder: 0.225 deg per count
    motor_counts_per_rev: int = 2048      # motor-shaft encoder (512 lines, quadrature)
    gear_ratio: float = 19.0              # motor revolutions per pulley revolution
    velocity_unit_rpm: float = 1.0        # resolution of the drive's velocity actual (motor rpm)
    _prefix: str = 'sensors'

    def __post_init__(self) -> None:
        p = self._prefix
        object.__setattr__(self, 'encoder_counts_per_rev',
                           _integer(f'{p}.encoder_counts_per_rev', self.encoder_counts_per_rev,
                                    lo=1))
        object.__setattr__(self, 'motor_counts_per_rev',
                           _integer(f'{p}.motor_counts_per_rev', self.motor_counts_per_rev,
                                    lo=1))
        object.__setattr__(self, 'gear_ratio', _number(f'{p}.gear_ratio', self.gear_ratio,
                                                       lo=0.0, lo_open=True))
        object.__setattr__(self, 'velocity_unit_rpm',
                           _number(f'{p}.velocity_unit_rpm', self.velocity_unit_rpm, lo=0.0))


@dataclass(frozen=True)
class ProfileConfig:
    """How far the true plant is from the controller's model (one named profile).

    Relative errors and spreads are *maximum* magnitudes: a seeded draw picks a magnitude
    uniformly between half and all of it, with a random sign, so every seed is mismatched.
    """

    param_error: Mapping[str, float] = field(default_factory=dict)  # relative, per parameter
    coulomb_torque: float = 0.0      # motor Coulomb friction (N m at the pulley)
    coulomb_spread: float = 0.0      # relative spread of the Coulomb torque between motors
    friction_velocity: float = 0.05  # tanh smoothing velocity (rad/s at the pulley)
    joint_damping: float = 0.0       # viscous damping of the end-effector pivot (N m s/rad)
    force_noise_std: float = 0.0     # load-cell noise standard deviation (N)
    force_offset_max: float = 0.0    # load-cell offset magnitude (N)
    force_gain_error: float = 0.0    # relative load-cell gain error
    _prefix: str = 'profile'

    def __post_init__(self) -> None:
        p = self._prefix
        if not isinstance(self.param_error, Mapping):
            raise ConfigError(f'{p}.param_error must be a mapping, got {self.param_error!r}')
        unknown = sorted(set(self.param_error) - set(MISMATCHED_PARAMS))
        if unknown:
            raise ConfigError(f'unknown parameter(s) {[f"{p}.param_error.{u}" for u in unknown]};'
                              f' known: {list(MISMATCHED_PARAMS)}')
        errs = {n: _number(f'{p}.param_error.{n}', self.param_error.get(n, 0.0), lo=0.0, hi=0.5)
                for n in MISMATCHED_PARAMS}
        object.__setattr__(self, 'param_error', errs)
        for name, hi in (('coulomb_torque', None), ('coulomb_spread', 1.0),
                         ('joint_damping', None), ('force_noise_std', None),
                         ('force_offset_max', None), ('force_gain_error', 0.5)):
            object.__setattr__(self, name, _number(f'{p}.{name}', getattr(self, name),
                                                   lo=0.0, hi=hi))
        object.__setattr__(self, 'friction_velocity',
                           _number(f'{p}.friction_velocity', self.friction_velocity,
                                   lo=0.0, lo_open=True))


@dataclass(frozen=True)
class PlantConfig:
    """Validated configuration of the simulated plant (``plant_sim`` parameters)."""

    sample_time: float = 0.007        # command hold / measurement period (s)
    integration_step: float = 0.001   # RK4 step (s); rounded so that it divides sample_time
    delay_samples: int = 0            # transport delay of the measurements (samples)
    profile: str = 'ideal'            # label of ``mismatch``; PlantConfig() is the ideal plant
    drive: DriveConfig = field(default_factory=DriveConfig)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    mismatch: ProfileConfig = field(default_factory=ProfileConfig)

    def __post_init__(self) -> None:
        ts = _number('sample_time', self.sample_time, lo=0.0, lo_open=True)
        dt = _number('integration_step', self.integration_step, lo=0.0, lo_open=True)
        if dt > ts:
            raise ConfigError(f'integration_step ({dt}) must be <= sample_time ({ts})')
        object.__setattr__(self, 'sample_time', ts)
        object.__setattr__(self, 'integration_step', dt)
        object.__setattr__(self, 'delay_samples',
                           _integer('delay_samples', self.delay_samples, lo=0))
        if self.profile not in PROFILES:
            raise ConfigError(f'profile must be one of {list(PROFILES)}, got {self.profile!r}')
        for name, cls in (('drive', DriveConfig), ('sensors', SensorConfig),
                          ('mismatch', ProfileConfig)):
            if not isinstance(getattr(self, name), cls):
                raise ConfigError(f'{name} must be a {cls.__name__}, got {getattr(self, name)!r}')

    @property
    def substeps(self) -> int:
        """RK4 steps per sample."""
        return max(1, round(self.sample_time / self.integration_step))

    @classmethod
    def from_params(cls, params: Mapping[str, Any], profile: str | None = None) -> PlantConfig:
        """Build from the nested ``plant_sim`` parameters (``load_params('plant_sim')``).

        ``profile`` overrides the ``profile`` parameter (default ``realistic``). The shared
        ``/**`` keys (``mechanism``, ``limits``, ...) are ignored here except ``sample_time``;
        unknown keys inside the plant's own sections are refused.
        """
        if not isinstance(params, Mapping):
            raise ConfigError(f'plant parameters must be a mapping, got {params!r}')
        name = profile if profile is not None else params.get('profile', 'realistic')
        if name not in PROFILES:
            raise ConfigError(f'profile must be one of {list(PROFILES)}, got {name!r}')
        profiles = params.get('profiles', {})
        if not isinstance(profiles, Mapping):
            raise ConfigError(f'profiles must be a mapping, got {profiles!r}')
        unknown = sorted(set(profiles) - set(PROFILES))
        if unknown:
            raise ConfigError(f'unknown profile(s) {[f"profiles.{u}" for u in unknown]}; '
                              f'known: {list(PROFILES)}')
        # Validate every profile, not only the selected one, so a typo fails at load.
        built = {n: _section(f'profiles.{n}', profiles.get(n, {}), ProfileConfig)
                 for n in PROFILES}
        kwargs: dict[str, Any] = {'profile': name, 'mismatch': built[name]}
        for key in ('sample_time', 'integration_step', 'delay_samples'):
            if key in params:
                kwargs[key] = params[key]
        if 'drive' in params:
            kwargs['drive'] = _section('drive', params['drive'], DriveConfig)
        if 'sensors' in params:
            kwargs['sensors'] = _section('sensors', params['sensors'], SensorConfig)
        return cls(**kwargs)


# --- the plant -----------------------------------------------------------------------------

def _signed_draw(rng: np.random.Generator, magnitude: float, n: int) -> np.ndarray:
    """Draw n errors of magnitude in [magnitude / 2, magnitude] with random signs."""
    mag = rng.uniform(0.5, 1.0, n) * magnitude
    sign = np.where(rng.random(n) < 0.5, -1.0, 1.0)
    return sign * mag + 0.0  # + 0.0: no -0.0 in reports when the magnitude is zero


class Plant:
    """The simulated rig: true mechanism, drives, friction and sensors.

    The plant is velocity-commanded: ``step(cmd)`` holds the pulley velocity command (rad/s)
    for one sample. Zero command locks the motors through the drives' integral action (a
    position stiffness ``ki`` on the motor, see :meth:`locked_angular_stiffness`).
    """

    @classmethod
    def from_params(cls, params: Mapping[str, Any], profile: str | None = None, seed: int = 0,
                    variation: Mapping[str, float] | None = None) -> Plant:
        """Build plant_sim's rig from its parameters (``load_params('plant_sim', files)``).

        The rig is drawn around plant_sim's own mechanism, never a controller's: a file for
        the controller alone (an identified.yaml) must not move the rig it is tried on.
        """
        return cls(MechanismParams.from_dict(params['mechanism']),
                   PlantConfig.from_params(params, profile=profile), seed=seed,
                   variation=variation)

    def __init__(self, params_nominal: MechanismParams, cfg: PlantConfig, seed: int = 0,
                 variation: Mapping[str, float] | None = None):
        """``variation`` (tensegrity_sim.variation) replaces some of the seed's draws."""
        if not isinstance(params_nominal, MechanismParams):
            raise TypeError(f'params_nominal must be MechanismParams, got {params_nominal!r}')
        if not isinstance(cfg, PlantConfig):
            raise TypeError(f'cfg must be PlantConfig, got {cfg!r}')
        var = dict(variation or {})
        if var:
            from tensegrity_sim import variation as variation_mod
            variation_mod.check(var)
            cfg = variation_mod.plant_config(cfg, var)
        self.params_nominal = params_nominal
        self.cfg = cfg
        self.seed = int(seed)
        self.variation = var
        ss = np.random.SeedSequence([self.seed, 0x7e5e])
        rng_params, rng_noise = (np.random.default_rng(s) for s in ss.spawn(2))
        prof = cfg.mismatch

        # Draw order is fixed so a seed always gives the same rig.
        errs = _signed_draw(rng_params, 1.0, len(MISMATCHED_PARAMS))
        rel = {n: float(var.get(n, e * prof.param_error[n]))
               for n, e in zip(MISMATCHED_PARAMS, errs, strict=True)}
        self.true_params = params_nominal.scaled(**{n: 1.0 + e for n, e in rel.items()})
        coulomb = prof.coulomb_torque * (1.0 + _signed_draw(rng_params, prof.coulomb_spread, 2))
        offset = _signed_draw(rng_params, prof.force_offset_max, 2)
        gain = 1.0 + _signed_draw(rng_params, prof.force_gain_error, 2)
        # The draws above happen whatever the variation, so the rest of the rig stays the
        # seed's: a variation changes only what it names.
        if 'coulomb' in var:
            coulomb = np.full(2, var['coulomb'])
        for i in (0, 1):
            offset[i] = var.get(f'offset{i + 1}', var.get('offset', offset[i]))
            gain[i] = 1.0 + var.get(f'gain{i + 1}', var.get('gain', gain[i] - 1.0))
        self.mismatch = {
            'profile': cfg.profile, 'seed': self.seed,
            'param_rel_error': rel,
            'coulomb_torque': [float(c) for c in coulomb],
            'joint_damping': prof.joint_damping,
            'force_offset': [float(o) for o in offset],
            'force_gain': [float(g) for g in gain],
            'force_noise_std': prof.force_noise_std,
            'variation': dict(var),
        }
        self._rng_noise = rng_noise

        p = self.true_params
        self.kp = p.I_m * cfg.drive.bandwidth
        self.ki = self.kp * cfg.drive.integral_corner
        self._n = cfg.substeps
        self._h = cfg.sample_time / self._n
        self._check_step_size()

        s = cfg.sensors
        self.encoder_resolution = TWO_PI / s.encoder_counts_per_rev          # rad
        self.motor_resolution = TWO_PI / (s.motor_counts_per_rev * s.gear_ratio)  # rad, pulley
        self.velocity_resolution = s.velocity_unit_rpm * TWO_PI / 60.0 / s.gear_ratio  # rad/s

        self._coulomb = (float(coulomb[0]), float(coulomb[1]))
        self._force = (float(gain[0]), float(gain[1]), float(offset[0]), float(offset[1]),
                       prof.force_noise_std)
        self._noise: list[list[float]] = []
        self._noise_i = 0
        self._gext = 0.0
        self._drive_on = True
        self._cmd = (0.0, 0.0)
        self._k = 0
        self._s = [0.0] * 8   # rho1, rho2, theta, rho1_dot, rho2_dot, theta_dot, z1, z2
        self._rhs = self._make_rhs()
        self._buf: deque[tuple[float, ...]] = deque(maxlen=cfg.delay_samples + 1)
        self._prev_theta_q = 0.0
        h = 0.5 * math.pi / 2.0
        tau0 = np.array([6.0 * math.cos(h), 6.0 * math.sin(h)])
        self.reset_equilibrium(math.pi / 2.0, tau0)

    # --- set-up ----------------------------------------------------------------------------

    def _check_step_size(self) -> None:
        p, prof, h = self.true_params, self.cfg.mismatch, self._h
        coulomb_max = prof.coulomb_torque * (1.0 + prof.coulomb_spread)
        rate = (self.kp + p.C_v + coulomb_max / prof.friction_velocity) / p.I_m
        if rate * h > _RK4_MAX_RATE_STEP:
            raise ConfigError(
                f'integration_step ({h} s) too long for the motor loop: (kp + C_v + '
                f'coulomb / friction_velocity) / I_m = {rate:.0f} 1/s needs a step below '
                f'{_RK4_MAX_RATE_STEP / rate:.2e} s (lower drive.bandwidth or raise '
                f'friction_velocity)')

    def _make_rhs(self):
        """Return the scalar right-hand side f(state8, cmd1, cmd2, gext, drive_on)."""
        p = self.true_params
        L = p.L
        L2 = 2.0 * p.L
        LS2 = p.L * model.SQRT2
        k, R, R2 = p.k, p.R, p.R ** 2
        inv_R, inv_Im, inv_J, cv = 1.0 / p.R, 1.0 / p.I_m, 1.0 / p.J, p.C_v
        kp, ki, cmax = self.kp, self.ki, self.cfg.drive.torque_limit
        cc1, cc2 = self._coulomb
        inv_vs = 1.0 / self.cfg.mismatch.friction_velocity
        cj = self.cfg.mismatch.joint_damping
        cos, sin, tanh = math.cos, math.sin, math.tanh

        def rhs(r1, r2, th, v1, v2, w, z1, z2, wc1, wc2, gext, on):
            hh = 0.5 * th
            c = cos(hh)
            s = sin(hh)
            t1 = k * (r1 + L2 * c - LS2)
            if t1 < 0.0:
                t1 = 0.0
            t2 = k * (r2 + L2 * s - LS2)
            if t2 < 0.0:
                t2 = 0.0
            a1 = v1 * inv_R
            a2 = v2 * inv_R
            if on:
                e1 = wc1 - a1
                u1 = kp * e1 + z1
                dz1 = ki * e1
                if u1 > cmax:
                    u1 = cmax
                    if dz1 > 0.0:
                        dz1 = 0.0
                elif u1 < -cmax:
                    u1 = -cmax
                    if dz1 < 0.0:
                        dz1 = 0.0
                e2 = wc2 - a2
                u2 = kp * e2 + z2
                dz2 = ki * e2
                if u2 > cmax:
                    u2 = cmax
                    if dz2 > 0.0:
                        dz2 = 0.0
                elif u2 < -cmax:
                    u2 = -cmax
                    if dz2 < 0.0:
                        dz2 = 0.0
            else:
                u1 = u2 = dz1 = dz2 = 0.0
            if cc1:
                u1 -= cc1 * tanh(a1 * inv_vs)
            if cc2:
                u2 -= cc2 * tanh(a2 * inv_vs)
            return (v1, v2, w,
                    (R * u1 - cv * v1 - R2 * t1) * inv_Im,
                    (R * u2 - cv * v2 - R2 * t2) * inv_Im,
                    (L * (s * t1 - c * t2) - cj * w + gext) * inv_J,
                    dz1, dz2)

        return rhs

    # --- state -----------------------------------------------------------------------------

    def reset_equilibrium(self, theta: float, tau: np.ndarray) -> None:
        """Start at rest in static equilibrium at theta (rad) with cable tensions tau (N).

        rho comes from ``model.rho_for_tensions`` with the *true* parameters and the drives'
        integrators hold the static torque ``R tau``. tau must be positive and balanced
        (``tau2 / tau1 = tan(theta / 2)`` within 1 % of ``L |tau|``), else ValueError.
        """
        tau = np.asarray(tau, dtype=float).reshape(2)
        theta = float(theta)
        if not (np.all(np.isfinite(tau)) and math.isfinite(theta)):
            raise ValueError(f'theta and tau must be finite, got {theta!r}, {tau!r}')
        if np.any(tau <= 0.0):
            raise ValueError(f'equilibrium needs taut cables, got tau = {tau} N')
        p = self.true_params
        imbalance = model.cable_torque(p, tau, theta)
        if abs(imbalance) > 1e-2 * p.L * float(np.hypot(*tau)):
            ratio = math.tan(0.5 * theta)
            raise ValueError(
                f'tau = {tau} N is not an equilibrium at theta = {math.degrees(theta):.3f} deg '
                f'(cable torque {imbalance:.3g} N m; needs tau2 / tau1 = {ratio:.4f})')
        rho = model.rho_for_tensions(p, theta, tau)
        self.reset(np.array([rho[0], rho[1], theta, 0.0, 0.0, 0.0]))

    def reset(self, x: np.ndarray) -> None:
        """Set the true state x (6,) at t = 0; the drive integrators hold the static torque.

        Clears the measurement history (the delay line is filled with the first sample).
        """
        x = np.asarray(x, dtype=float).reshape(6)
        if not np.all(np.isfinite(x)):
            raise ValueError(f'state must be finite, got {x!r}')
        tau = model.cable_tensions(self.true_params, x[:2], x[2], slack=True)
        # A drive without integral action (integral_corner 0) has no integrator to hold
        # the static torque: it starts at zero and the cable creeps until commanded.
        z = self.true_params.R * tau if self._drive_on and self.ki > 0.0 else np.zeros(2)
        z = np.clip(z, -self.cfg.drive.torque_limit, self.cfg.drive.torque_limit)
        self._s = [float(v) for v in x] + [float(z[0]), float(z[1])]
        self._k = 0
        self._cmd = (0.0, 0.0)
        self._prev_theta_q = self._quantise_theta(x[2])
        self._buf.clear()
        sample = self._sample()
        for _ in range(self._buf.maxlen):
            self._buf.append(sample)

    def set_external_torque(self, torque_nm: float) -> None:
        """Apply a constant external torque (N m) on the end effector from the next step."""
        v = float(torque_nm)
        if not math.isfinite(v):
            raise ValueError(f'external torque must be finite, got {torque_nm!r}')
        self._gext = v

    def set_drive_enabled(self, enabled: bool) -> None:
        """Enable (velocity loop on) or disable (zero torque, motors free) both drives.

        Enabling starts the PI integrators from zero, as a drive does on 'enable operation'.
        """
        enabled = bool(enabled)
        if enabled != self._drive_on:
            self._s[6] = self._s[7] = 0.0
        self._drive_on = enabled

    # --- simulation ------------------------------------------------------------------------

    def step(self, motor_velocity_cmd: np.ndarray) -> None:
        """Advance one sample with the pulley velocity command (rad/s, (2,)) held."""
        c1 = float(motor_velocity_cmd[0])
        c2 = float(motor_velocity_cmd[1])
        if len(motor_velocity_cmd) != 2 or not (math.isfinite(c1) and math.isfinite(c2)):
            raise ValueError(f'motor_velocity_cmd must be 2 finite values, got '
                             f'{motor_velocity_cmd!r}')
        vmax = self.cfg.drive.velocity_limit
        c1 = vmax if c1 > vmax else (-vmax if c1 < -vmax else c1)
        c2 = vmax if c2 > vmax else (-vmax if c2 < -vmax else c2)
        self._cmd = (c1, c2)
        f = self._rhs
        h = self._h
        h2 = 0.5 * h
        h6 = h / 6.0
        g = self._gext
        on = self._drive_on
        y0, y1, y2, y3, y4, y5, y6, y7 = self._s
        for _ in range(self._n):
            a0, a1, a2, a3, a4, a5, a6, a7 = f(y0, y1, y2, y3, y4, y5, y6, y7, c1, c2, g, on)
            b0, b1, b2, b3, b4, b5, b6, b7 = f(
                y0 + h2 * a0, y1 + h2 * a1, y2 + h2 * a2, y3 + h2 * a3, y4 + h2 * a4,
                y5 + h2 * a5, y6 + h2 * a6, y7 + h2 * a7, c1, c2, g, on)
            d0, d1, d2, d3, d4, d5, d6, d7 = f(
                y0 + h2 * b0, y1 + h2 * b1, y2 + h2 * b2, y3 + h2 * b3, y4 + h2 * b4,
                y5 + h2 * b5, y6 + h2 * b6, y7 + h2 * b7, c1, c2, g, on)
            e0, e1, e2, e3, e4, e5, e6, e7 = f(
                y0 + h * d0, y1 + h * d1, y2 + h * d2, y3 + h * d3, y4 + h * d4,
                y5 + h * d5, y6 + h * d6, y7 + h * d7, c1, c2, g, on)
            y0 += h6 * (a0 + 2.0 * (b0 + d0) + e0)
            y1 += h6 * (a1 + 2.0 * (b1 + d1) + e1)
            y2 += h6 * (a2 + 2.0 * (b2 + d2) + e2)
            y3 += h6 * (a3 + 2.0 * (b3 + d3) + e3)
            y4 += h6 * (a4 + 2.0 * (b4 + d4) + e4)
            y5 += h6 * (a5 + 2.0 * (b5 + d5) + e5)
            y6 += h6 * (a6 + 2.0 * (b6 + d6) + e6)
            y7 += h6 * (a7 + 2.0 * (b7 + d7) + e7)
        if not (math.isfinite(y2) and math.isfinite(y3) and math.isfinite(y4)):
            raise FloatingPointError(f'plant state diverged at t = {self.t:.4f} s')
        self._s = [y0, y1, y2, y3, y4, y5, y6, y7]
        self._k += 1
        self._buf.append(self._sample())

    def rhs(self, x: np.ndarray, z: np.ndarray, motor_velocity_cmd: np.ndarray,
            gamma_ext: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Return (dx/dt (6,), dz/dt (2,)) of the true plant with drive integrators z (N m)."""
        out = self._rhs(*(float(v) for v in x), float(z[0]), float(z[1]),
                        float(motor_velocity_cmd[0]), float(motor_velocity_cmd[1]),
                        float(gamma_ext), self._drive_on)
        return np.array(out[:6]), np.array(out[6:])

    # --- sensors ---------------------------------------------------------------------------

    def _quantise_theta(self, theta: float) -> float:
        q = self.encoder_resolution
        return math.floor(theta / q + 0.5) * q

    def _next_noise(self) -> tuple[float, float]:
        if self._noise_i >= len(self._noise):
            self._noise = self._rng_noise.standard_normal((_NOISE_BLOCK, 2)).tolist()
            self._noise_i = 0
        n = self._noise[self._noise_i]
        self._noise_i += 1
        return n[0], n[1]

    def _sample(self) -> tuple[float, ...]:
        """Read every sensor at the current instant (called once per sample)."""
        r1, r2, th, v1, v2 = self._s[:5]
        p = self.true_params
        floor = math.floor
        th_q = self._quantise_theta(th)
        th_dot = (th_q - self._prev_theta_q) / self.cfg.sample_time
        self._prev_theta_q = th_q
        qr = p.R * self.motor_resolution
        qv = p.R * self.velocity_resolution
        rq1 = floor(r1 / qr + 0.5) * qr
        rq2 = floor(r2 / qr + 0.5) * qr
        if qv > 0.0:
            vq1 = floor(v1 / qv + 0.5) * qv
            vq2 = floor(v2 / qv + 0.5) * qv
        else:
            vq1, vq2 = v1, v2
        t1, t2 = self._tensions(r1, r2, th)
        g1, g2, o1, o2, sd = self._force
        if sd > 0.0:
            n1, n2 = self._next_noise()
        else:
            n1 = n2 = 0.0
        return (th_q, rq1, rq2, th_dot, vq1, vq2, g1 * t1 + o1 + sd * n1, g2 * t2 + o2 + sd * n2)

    def _tensions(self, r1: float, r2: float, th: float) -> tuple[float, float]:
        p = self.true_params
        hh = 0.5 * th
        t1 = p.k * (r1 + 2.0 * p.L * math.cos(hh) - p.L * model.SQRT2)
        t2 = p.k * (r2 + 2.0 * p.L * math.sin(hh) - p.L * model.SQRT2)
        return (t1 if t1 > 0.0 else 0.0, t2 if t2 > 0.0 else 0.0)

    def measure(self) -> Measurement:
        """Return the sensor readings, ``delay_samples`` old, stamped with the current time."""
        th, r1, r2, thd, v1, v2, t1, t2 = self._buf[0]
        return Measurement(self.t, th, np.array((r1, r2)), thd, np.array((v1, v2)),
                           np.array((t1, t2)))

    # --- ground truth ----------------------------------------------------------------------

    @property
    def t(self) -> float:
        """Simulated time since the last reset (s)."""
        return self._k * self.cfg.sample_time

    @property
    def true_state(self) -> np.ndarray:
        """True state x = [rho1, rho2, theta, rho1_dot, rho2_dot, theta_dot] (6,), a copy."""
        return np.array(self._s[:6])

    @property
    def true_tensions(self) -> np.ndarray:
        """True cable tensions (N), zero for a slack cable."""
        return np.array(self._tensions(*self._s[:3]))

    def truth(self) -> dict[str, float]:
        """Return the rig's true values of what ``tensegrity-identify`` estimates (SI).

        For tests and benchmarks that judge an identification: nothing in a measurement,
        a RunLog's series or a bag carries these. The load-cell convention is the plant's,
        ``tau_m = gain * tau + offset``; the encoders are zero-referenced (offsets 0).
        """
        p, mm = self.true_params, self.mismatch
        return {
            'k': p.k, 'm': p.m, 'J': p.J, 'I_m': p.I_m, 'C_v': p.C_v,
            'coulomb_1': mm['coulomb_torque'][0], 'coulomb_2': mm['coulomb_torque'][1],
            'load_cell_gain_1': mm['force_gain'][0], 'load_cell_gain_2': mm['force_gain'][1],
            'load_cell_offset_1': mm['force_offset'][0],
            'load_cell_offset_2': mm['force_offset'][1],
            'encoder_offset': 0.0, 'cable_offset_1': 0.0, 'cable_offset_2': 0.0,
            'joint_damping': float(self.cfg.mismatch.joint_damping),
        }

    @property
    def drive_gains(self) -> tuple[float, float]:
        """The drives' velocity-loop gains (kp N m s/rad, ki N m/rad at the pulley).

        What a drive reports of its own tuning (its object dictionary); with the plant's
        auto-tuned drives they follow the true I_m (``kp = I_m * bandwidth``).
        """
        return self.kp, self.ki

    @property
    def drive_integrators(self) -> np.ndarray:
        """Integral parts of the drives' PI (N m)."""
        return np.array(self._s[6:8])

    @property
    def external_torque(self) -> float:
        """External torque on the end effector (N m)."""
        return self._gext

    @property
    def drive_enabled(self) -> bool:
        """Whether the drives' velocity loops are active (else the motors are free)."""
        return self._drive_on

    @property
    def motor_torque(self) -> np.ndarray:
        """Drive torque C (N m, before friction) for the held command at the current state."""
        if not self._drive_on:
            return np.zeros(2)
        cmax = self.cfg.drive.torque_limit
        inv_r = 1.0 / self.true_params.R
        out = []
        for i in range(2):
            u = self.kp * (self._cmd[i] - self._s[3 + i] * inv_r) + self._s[6 + i]
            out.append(min(cmax, max(-cmax, u)))
        return np.array(out)

    @property
    def friction_torque(self) -> np.ndarray:
        """Coulomb friction torque on the motors at the current state (N m)."""
        vs = self.cfg.mismatch.friction_velocity
        inv_r = 1.0 / self.true_params.R
        return np.array([c * math.tanh(self._s[3 + i] * inv_r / vs)
                         for i, c in enumerate(self._coulomb)])

    def energy(self) -> dict[str, float]:
        """Mechanical energy of the true plant (J); slack cables store nothing."""
        p = self.true_params
        r1, r2, th, v1, v2, w = self._s[:6]
        kin_m = 0.5 * p.I_m / p.R ** 2 * (v1 * v1 + v2 * v2)
        kin_e = 0.5 * p.J * w * w
        pot = model.potential_energy(p, np.array([r1, r2]), th, slack=True)
        return {'kinetic_motors': kin_m, 'kinetic_end_effector': kin_e,
                'kinetic': kin_m + kin_e, 'potential': pot, 'total': kin_m + kin_e + pot}

    def locked_angular_stiffness(self, theta: float, tau: np.ndarray) -> float:
        """Return the static K_theta (N m/rad) with the motors locked by the drives.

        The integral action makes each motor a torsion spring ``ki`` (N m/rad), i.e. a cable
        spring ``ki / R^2`` in series with k; eq. (5) holds with the series stiffness.
        """
        p = self.true_params
        k_motor = self.ki / p.R ** 2
        k_s = p.k * k_motor / (p.k + k_motor)
        h = 0.5 * float(theta)
        return k_s * p.L ** 2 - 0.5 * p.L * (math.cos(h) * tau[0] + math.sin(h) * tau[1])
