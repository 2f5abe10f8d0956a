# SPDX-License-Identifier: Apache-2.0
"""Lockstep closed loop: estimator -> MPC -> tension loop -> plant, in one process.

This is the do-mpc style loop (``u = mpc.make_step(x); y = simulator.make_step(u)``) with the
paper's cascade. It runs exactly the cores the ROS nodes run, in the order the graph runs them
within one 7 ms period: the plant publishes a measurement, the controller answers before the
next tick, the plant holds that command for the following period. Deterministic for a seed.
"""

from __future__ import annotations

from collections.abc import Callable
import copy
from dataclasses import dataclass
import math
import os
import time
from typing import Any

import numpy as np

from tensegrity_mpc import config as cfgmod
from tensegrity_mpc import model as M
from tensegrity_mpc.analysis.runlog import PHASES, RunLog
from tensegrity_mpc.control.reference import ReferenceTrajectory, StateReferenceBuilder
from tensegrity_mpc.experiments.definitions import Experiment, get_experiment, Segment

Progress = Callable[[str, float, float], None]


def reference_of(seg: Segment) -> ReferenceTrajectory:
    """Return the ReferenceTrajectory a segment's JointTrajectory message would carry."""
    return ReferenceTrajectory(seg.times, seg.joint_names, seg.positions, seg.velocities)


@dataclass
class Stack:
    """Everything one closed loop needs, built from the same parameter files as the nodes."""

    p: M.MechanismParams
    limits: M.TensionLimits
    ts: float
    mpc: Any
    estimator: Any
    tension: Any
    plant: Any
    builder: StateReferenceBuilder
    meta: dict[str, Any]
    # hw_interface's load-cell calibration (offset (2,), gain (2,)) when the parameter files
    # give one (an identified.yaml): applied to the plant's readings as hw_interface would
    load_cells: tuple[np.ndarray, np.ndarray] | None = None


def build_stack(seed: int = 0, plant_profile: str = 'realistic',
                formulation: str | None = None,
                params_files: list[str] | None = None,
                variation: dict[str, float] | None = None) -> Stack:
    """Build controller and plant from parameter files (defaults: the shipped config).

    ``variation`` (tensegrity_sim.variation) sets some plant errors instead of the seed's
    draws; its scenario keys (``gap_ms``, ``gap_at``) are kept for :class:`ClosedLoop`.
    """
    from tensegrity_mpc.control.estimator import StateEstimator
    from tensegrity_mpc.control.mpc import MPC, MPCConfig
    from tensegrity_mpc.control.tension_control import TensionControlConfig, TensionController
    from tensegrity_sim.plant import Plant

    ctrl_params = _load_params('mpc_controller', params_files)
    if formulation is not None:
        ctrl_params['formulation'] = formulation
    p, limits, ts = cfgmod.mechanism_from_params(ctrl_params)
    mpc_cfg = MPCConfig.from_params(ctrl_params)
    tc_cfg = TensionControlConfig.from_params(_load_params('tension_loop', params_files))
    mpc = MPC(p, limits, mpc_cfg)
    variation = dict(variation or {})
    plant_var = {k: v for k, v in variation.items() if k not in ('gap_ms', 'gap_at')}
    # plant_sim's rig, as on the graph (built from the controller's mechanism, a seed's rig
    # had k 461.6 N/m with an identified file and 470.5 N/m without)
    plant = Plant.from_params(_load_params('plant_sim', params_files), plant_profile, seed,
                              plant_var)
    builder = StateReferenceBuilder(p, limits, ts, mpc_cfg.horizon_p,
                                    **_pretension_kwargs(ctrl_params))
    meta = {
        'mechanism': p.to_dict(),
        'limits': {'tau_min': limits.tau_min, 'tau_max': limits.tau_max},
        'sample_time': ts,
        'controller': _jsonable(ctrl_params),
        'plant_profile': plant_profile,
        'seed': seed,
        'plant_true_params': plant.true_params.to_dict(),
        'variation': variation,
    }
    cells = _load_params('hw_interface', params_files).get('load_cells') if params_files \
        else None
    if cells:
        cells = (np.asarray(cells.get('offset', [0.0, 0.0]), float),
                 np.asarray(cells.get('gain', [1.0, 1.0]), float))
        meta['load_cells'] = {'offset': cells[0].tolist(), 'gain': cells[1].tolist()}
    return Stack(p, limits, ts, mpc, StateEstimator(p, ts), TensionController(tc_cfg, ts), plant,
                 builder, meta, cells or None)


_PARAMS_CACHE: dict[tuple[Any, ...], dict[str, Any]] = {}


def _load_params(node: str, files: list[str] | None) -> dict[str, Any]:
    """``config.load_params``, parsed once per process while the files stay unchanged.

    A ``paper`` run builds a stack per experiment, and PyYAML's pure-Python parser took
    ~25 ms of each 27 ms build (three nodes x every config file). The key holds the files'
    sizes and modification times, so an edited file is read again; callers get a copy.
    """
    try:
        paths = (list(files) if files is not None
                 else sorted(cfgmod.config_dir().glob('*.yaml')))
        key = (node, files is None) + tuple(
            (str(f), st.st_mtime_ns, st.st_size) for f in paths for st in (os.stat(f),))
    except OSError:
        return cfgmod.load_params(node, files)     # let it report the missing file
    hit = _PARAMS_CACHE.get(key)
    if hit is None:
        hit = _PARAMS_CACHE[key] = cfgmod.load_params(node, files)
    return copy.deepcopy(hit)


def _pretension_kwargs(params: dict[str, Any]) -> dict[str, float]:
    ref = params.get('reference') or {}
    return {k: float(v) for k, v in ref.items() if k in ('pretension', 'margin_fraction',
                                                          'max_margin')}


def _jsonable(d: Any) -> Any:
    if isinstance(d, dict):
        return {str(k): _jsonable(v) for k, v in d.items()}
    if isinstance(d, (list, tuple)):
        return [_jsonable(v) for v in d]
    return d


# plant_sim's command watchdog (``watchdog_cycles``): a command is held this many periods
# without a new one, then the motors get zero velocity.
WATCHDOG_CYCLES = 5


class ClosedLoop:
    """Run experiments on a :class:`Stack`, filling a RunLog step by step.

    A measurement gap (``gap_ms`` from ``gap_at`` s on, from the stack's variation) is what a
    lost link looks like on the graph: no sample reaches the estimator, the MPC or the
    tension loop; the plant holds the last command for ``WATCHDOG_CYCLES`` periods, then
    commands zero velocity, as plant_sim's watchdog does.
    """

    def __init__(self, stack: Stack) -> None:
        self.s = stack
        var = stack.meta.get('variation') or {}
        gap = float(var.get('gap_ms', 0.0)) * 1e-3
        self.gap = (float(var.get('gap_at', 0.0)), gap) if gap > 0.0 else None

    def run(self, exp: Experiment, progress: Progress | None = None) -> RunLog:
        """Play the experiment from rest; return its RunLog."""
        s = self.s
        n = int(round(exp.duration / s.ts))
        modes = list(s.mpc.cfg.presets)
        formulation = s.mpc.cfg.formulation
        log = RunLog.allocate(exp.name, s.ts, n, formulation=formulation, modes=modes,
                              meta=dict(s.meta, experiment=exp.description, extra=exp.extra))
        d = log.data
        s.plant.reset_equilibrium(exp.theta0, np.asarray(exp.tau0, dtype=float))
        s.plant.set_external_torque(0.0)
        s.estimator.reset()
        s.mpc.reset()
        s.tension.reset()
        mode = None
        seg = None
        ref = None
        hp = s.mpc.hp
        self._clamped = 0
        # reference state at the current sample: the first preview point of the step before
        x_ref_now = np.concatenate([M.rho_for_tensions(s.p, exp.theta0, exp.tau0),
                                    [exp.theta0, 0.0, 0.0, 0.0]])
        deadline = s.ts
        misses = 0
        gap_lo, gap_hi = ((self.gap[0], self.gap[0] + self.gap[1]) if self.gap
                          else (math.inf, math.inf))
        held = 0
        cmd = np.zeros(2)
        for k in range(n):
            t = k * s.ts
            phase = exp.phase_at(t)
            if phase.mode != mode:
                s.mpc.request_mode(phase.mode)
                mode = phase.mode
            new_seg = exp.segment_at(t)
            if new_seg is not seg:
                seg, ref = new_seg, reference_of(new_seg)
                previews, k_seg = self._segment_previews(ref, seg, exp, k), k
            if gap_lo - 1e-9 <= t < gap_hi - 1e-9:
                # Nothing reaches the controller: the plant holds, then its watchdog stops.
                held += 1
                if held > WATCHDOG_CYCLES:
                    cmd = np.zeros(2)
                s.plant.set_external_torque(exp.external_torque_at(t))
                self._log_gap(d, k, t, cmd, x_ref_now, modes, mode, exp)
                x_ref_now = previews[k - k_seg + 1]
                s.plant.step(cmd)
                continue
            held = 0
            torque = exp.external_torque_at(t)
            s.plant.set_external_torque(torque)
            meas = s.plant.measure()
            if s.load_cells is not None:
                meas = meas._replace(tau=s.load_cells[1] * (meas.tau - s.load_cells[0]))
            t0 = time.perf_counter()
            x_hat = s.estimator.update(meas.t, meas.theta, meas.rho, meas.rho_dot, meas.tau)
            x_ref = previews[k - k_seg + 1:k - k_seg + 1 + hp]
            res = s.mpc.step(x_hat, x_ref, meas.tau, s.estimator.bias_torque)
            if res.motor_velocity_command is None:
                cmd = s.tension.step(res.tension_setpoint, meas.tau)
            else:
                cmd = res.motor_velocity_command
            elapsed = time.perf_counter() - t0
            misses += elapsed > deadline
            # As the node: the next step's model is made after the command is out.
            s.mpc.prepare()
            # log the sample at time t (what the rig shows at t)
            d['t'][k] = t
            d['theta_ref'][k] = x_ref_now[2]
            d['rho_ref'][k] = x_ref_now[:2]
            x_ref_now = x_ref[0]
            d['theta_meas'][k] = meas.theta
            d['theta_true'][k] = s.plant.true_state[2]
            d['rho_meas'][k] = meas.rho
            d['tau_meas'][k] = meas.tau
            d['tau_true'][k] = s.plant.true_tensions
            d['tau_cmd'][k] = (np.nan if res.tension_setpoint is None
                               else res.tension_setpoint)
            d['motor_vel_cmd'][k] = cmd
            d['k_theta'][k] = M.angular_stiffness(s.p, meas.theta, meas.tau)
            d['ext_torque'][k] = torque
            d['solve_ms'][k] = 1e3 * elapsed
            d['qp_iter'][k] = res.iterations
            d['phase'][k] = PHASES.index(phase.name)
            d['mode'][k] = modes.index(mode) if mode in modes else -1
            cmd = np.asarray(cmd, dtype=float)
            s.plant.step(cmd)
            if progress is not None and (k % 200 == 0 or k == n - 1):
                progress(exp.name, (k + 1) * s.ts, exp.duration)
        log.deadline_misses = int(misses)
        log.meta['reference_clamped'] = int(self._clamped)
        return log

    def _log_gap(self, d: dict, k: int, t: float, cmd: np.ndarray, x_ref_now: np.ndarray,
                 modes: list[str], mode: str | None, exp: Experiment) -> None:
        """Log a sample no one measured: the truth and the held command, no measurement."""
        s = self.s
        d['t'][k] = t
        d['theta_ref'][k] = x_ref_now[2]
        d['rho_ref'][k] = x_ref_now[:2]
        meas = s.plant.measure()     # what the rig would have shown, for the log only
        d['theta_meas'][k] = meas.theta
        d['theta_true'][k] = s.plant.true_state[2]
        d['rho_meas'][k] = meas.rho
        d['tau_meas'][k] = meas.tau
        d['tau_true'][k] = s.plant.true_tensions
        d['tau_cmd'][k] = np.nan
        d['motor_vel_cmd'][k] = cmd
        d['k_theta'][k] = M.angular_stiffness(s.p, meas.theta, meas.tau)
        d['ext_torque'][k] = exp.external_torque_at(t)
        d['solve_ms'][k] = 0.0
        d['qp_iter'][k] = 0
        d['phase'][k] = PHASES.index(exp.phase_at(t).name)
        d['mode'][k] = modes.index(mode) if mode in modes else -1

    def _segment_previews(self, ref: ReferenceTrajectory, seg: Segment, exp: Experiment,
                          k0: int) -> np.ndarray:
        """Desired states at every sample of a segment's reign (+ a horizon), in one call.

        Row m is the desired state at sample k0 + m; the preview of step k is rows
        k - k0 + 1 .. k - k0 + Hp, exactly what ``builder.build(ref, t_k)`` returns (the
        central differences are local), at a fraction of the cost of one call per step.
        """
        s = self.s
        ends = [g.start for g in exp.segments if g.start > seg.start + 1e-12]
        end = min(ends) if ends else exp.duration
        n = int(round((end - k0 * s.ts) / s.ts)) + s.mpc.hp + 2
        b = self._long_builder(n)
        pv = b.build(ref, k0 * s.ts - seg.start - s.ts)
        self._clamped += pv.clamped
        return pv.x_ref

    def _long_builder(self, horizon: int) -> StateReferenceBuilder:
        b = self.s.builder
        return StateReferenceBuilder(b.p, b.limits, b.ts, horizon, b.pretension,
                                     b.margin_fraction, b.max_margin)


def run_lockstep(name: str, seed: int = 0, plant_profile: str = 'realistic',
                 formulation: str | None = None, params_files: list[str] | None = None,
                 progress: Progress | None = None,
                 variation: dict[str, float] | None = None) -> RunLog:
    """Run one named experiment in lockstep on a freshly built stack."""
    stack = build_stack(seed, plant_profile, formulation, params_files, variation)
    exp = get_experiment(name, stack.p, stack.limits, **_exp_kwargs(stack))
    return ClosedLoop(stack).run(exp, progress)


def _exp_kwargs(stack: Stack) -> dict[str, float]:
    pre = stack.builder.pretension
    return {} if math.isclose(pre, 8.6) else {'pretension': pre}
