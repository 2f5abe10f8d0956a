# SPDX-License-Identifier: Apache-2.0
"""``tensegrity-identify BAG... --out DIR``: the rig's parameters from a recorded experiment.

Reads rosbags (or lockstep RunLog ``.npz``) of the ``identify`` experiment, fits the model's
equations to what a rig records (encoder, motor encoders, load cells, motor commands; see
:mod:`tensegrity_mpc.identification.fit`), validates the result on held-out data and writes

* ``identified.yaml``: a ROS 2 parameter file with only the identified values, for
  ``--params-file`` (the controller's and the experiment's ``mechanism``; the hardware
  interface's load-cell calibration and encoder zero);
* ``identification.json``: every estimate with its 95 % interval and the warnings;
* ``report.md`` with ``fit_bar.png``, ``fit_motor.png`` (fit against measurement) and the
  held-out validation.

A fitted value that is infeasible or implausible (negative or far-off inertia, stiffness,
an equilibrium range or angular stiffness that excludes the paper's 90 -> 45 deg and 70 deg
experiments) is refused: nothing is written but the report, exit status 3. No ROS needed.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
import sys
from typing import Any

import numpy as np

from tensegrity_mpc import model as M
from tensegrity_mpc.identification import fit as F

EXIT_REFUSED = 3
MAX_LOST_SAMPLES = 0.10   # share of a bag's samples that may be missing
MIN_USABLE_SHARE = 0.5    # share of a bag's rows left once the windows after gaps are skipped
GAP_SETTLE_S = 0.5        # s after a lost sample left out of the residuals
PARAMS_FILE = 'identified.yaml'
#: mechanism values the parameter file carries. Not C_v: the only node that reads it is the
#: torque MPC, whose motor block (eq. 9, set-point C / R) stands for the drive *inside* its
#: velocity loop and the tension loop, which take the motor's viscous torque out; there it
#: acts as a tuning constant (track_1s tracks best near 5e-4 N m s/rad on seeds 0, 2 and 10,
#: whatever their motors have), and the motor's own value made track_1s 9-10 % worse on
#: seeds 0 and 2 (doc/identification.md, "With the identified file").
MECHANISM_WRITTEN = ('k', 'm', 'I_m')
# Plausibility: identified / nominal must lie in these bands (a rig built to the drawing is
# not off by a factor of two; a fit that says so has failed, whatever its interval).
PLAUSIBLE_RATIO = {'k': (0.5, 2.0), 'm': (0.5, 2.0), 'I_m': (0.5, 2.0), 'C_v': (0.05, 20.0)}
PLAUSIBLE_GAIN = (0.8, 1.25)
PLAUSIBLE_OFFSET_N = 1.0
# The paper's experiments: 90 -> 45 deg tracking and the stiffness modulation at 70 deg.
PAPER_ANGLES_DEG = (45.0, 70.0, 90.0)


# --- inputs ----------------------------------------------------------------------------------

def load_records(paths: list[Path], experiment: str | None = 'identify',
                 sample_time: float | None = None) -> list[F.Record]:
    """Read the measured series of every run in the given bags / RunLog .npz files.

    From a bag only the topics a rig records are used (joint_states, motor commands); a
    RunLog contributes its measured columns only. ``experiment`` picks runs by name when a
    file holds several (None: all). ``sample_time``: the configured period, which a bag's
    SYNC cycle keeps on average (:func:`record_from_bag`).
    """
    from tensegrity_mpc.analysis.runlog import RunLog
    recs: list[F.Record] = []
    for path in paths:
        if path.suffix != '.npz':
            recs.append(record_from_bag(path, sample_time))
            continue
        logs = {path.stem: RunLog.load_npz(str(path))}
        picked = {n: lg for n, lg in logs.items()
                  if experiment is None or lg.experiment == experiment or n == experiment}
        if not picked:
            picked = logs if len(logs) == 1 else {}
        if not picked:
            raise F.IdentificationError(f'{path}: no run named {experiment!r} (has: '
                                        f'{", ".join(logs)})')
        for name, lg in picked.items():
            recs.append(F.Record.from_runlog(lg, f'{path.name}:{name}'))
    return recs


def record_from_bag(path: Path, sample_time: float | None = None) -> F.Record:
    """Read joint_states and motor_velocity_command of a bag onto the rig's sample grid.

    The recorder subscribes best effort and loses samples on a loaded machine (8 % in one
    real-time run); the plant stepped through them all the same. Rows are placed by their
    stamps on a uniform grid; a lost row is marked invalid (left out of every residual) with
    its cables and tensions interpolated. A bag of hw_interface (the CAN rig) holds the
    command sent with each SYNC, stamped as that SYNC's sample: row k gets it exactly
    (:func:`_applied_commands`). Otherwise (plant_sim) every row gets the last command
    received before the next sample arrived, on the receive times interpolated over the grid
    (the commands are recorded reliably, so a lost sample does not lose its command).

    The period: ``sample_time`` (the configured one) where the stamps' median interval is
    within 0.5 % of it. A SYNC cycle on absolute deadlines keeps it on average, but the
    median of its jittered intervals is off by tens of ppm (6.99955 ms in an emulated-CAN
    run), and the motor block integrates the commands: an error of 64 ppm in the period
    moves the integrated command by 64 ppm of the pulley angle, which follows the cable
    and so the tension, and read as 2.6 % on the load cells' gains and k.
    """
    from tensegrity_mpc.analysis import bag_io
    s = bag_io._decode(Path(path))   # noqa: SLF001 - the package's own decoder, no RunLog
    if not s.js_stamp:
        raise F.IdentificationError(f'{path}: no joint_states in the bag')
    stamp = np.asarray(s.js_stamp, dtype=np.int64)
    order = np.argsort(stamp, kind='stable')
    stamp, uniq = np.unique(stamp[order], return_index=True)
    idx = order[uniq]
    log_ns = np.asarray(s.js_log, dtype=np.int64)[idx]
    pos = np.asarray(s.js_pos, dtype=float)[idx]
    tau = np.asarray(s.js_tau, dtype=float)[idx]
    ts = float(np.median(np.diff(stamp))) * 1e-9 if stamp.size > 1 else 0.007
    if sample_time is not None and abs(ts - sample_time) < 5e-3 * sample_time:
        ts = float(sample_time)
    # the applied commands' stamps are those of the SYNCs, also where no sample was published
    ap_stamp = np.fromiter(s.applied, dtype=np.int64, count=len(s.applied))
    every = np.union1d(stamp, ap_stamp)
    slot_of = _grid_slots(every, ts)
    slot_of -= slot_of[np.searchsorted(every, stamp[0])]
    slot = slot_of[np.searchsorted(every, stamp)]
    n = int(slot[-1]) + 1
    grid = np.arange(n)
    valid = np.zeros(n, dtype=bool)
    valid[slot] = True
    log_grid = np.interp(grid, slot, log_ns.astype(float))

    def fill(col):
        return np.interp(grid, slot, col)
    theta = fill(pos[:, 0])
    rho = np.column_stack([fill(pos[:, 1]), fill(pos[:, 2])])
    tau_g = np.column_stack([fill(tau[:, 0]), fill(tau[:, 1])])
    cmd = np.zeros((n, 2))
    if s.applied:
        cmd, fresh = _applied_commands(s.applied, every, slot_of, n)
    else:
        key = next((k for k in s.held if k.endswith('/motor_velocity_command')), None)
        if key is None:
            raise F.IdentificationError(f'{path}: no motor_velocity_command in the bag')
        ev, vals = s.held[key]
        ev = np.asarray(ev, dtype=float)
        vals = np.asarray(vals, dtype=float)
        nxt = np.append(log_grid[1:], np.inf)
        j = np.searchsorted(ev, nxt, side='left') - 1
        ok = j >= 0
        cmd[ok] = vals[j[ok]]
        fresh = np.concatenate([[True], np.diff(j) > 0])
    # A stall: rows without a fresh command (the controller missed them; the drive held the
    # last one or its watchdog stopped the motor, which the bag does not say). Leave them and
    # the settling after out, and let the motor block restart its window constant there.
    breaks = np.zeros(n, dtype=bool)
    stalled = np.zeros(n, dtype=bool)
    k = 1
    while k < n:
        if fresh[k]:
            k += 1
            continue
        end = k
        while end < n and not fresh[end]:
            end += 1
        stalled[k - 1:end + int(round(GAP_SETTLE_S / ts))] = True
        if end < n:
            breaks[end] = True
        k = end
    lost = 1.0 - float(np.mean(valid))
    gaps = int(np.count_nonzero(np.diff(slot) > 1))
    # The bar model is driven through a gap by interpolated cables: leave out what follows
    # (half a second; two after a gap of more than 3 samples, where a cable step may have
    # been lost), the windows around the gaps, not the run.
    after = np.zeros(n, dtype=bool)
    starts = slot[1:][np.diff(slot) > 1]
    lens = np.diff(slot)[np.diff(slot) > 1] - 1
    for k, m in zip(starts, lens, strict=True):
        settle = GAP_SETTLE_S if m <= 3 else 4 * GAP_SETTLE_S
        after[k:k + int(round(settle / ts))] = True
    valid &= ~after & ~stalled
    usable = float(np.mean(valid))
    if lost > MAX_LOST_SAMPLES or usable < MIN_USABLE_SHARE:
        raise F.IdentificationError(
            f'{path}: {100 * lost:.1f} % of the samples are missing ({gaps} gaps; the graph '
            'did not keep real time: plant_sim steps through a stall without publishing, '
            "see its late_ticks in /diagnostics). Between lost samples the cables' motion "
            'is unknown and the bar model cannot follow, so the settling time after each '
            f'gap is left out: {100 * usable:.0f} % of the run remains, at least '
            f'{100 * MIN_USABLE_SHARE:g} % is needed (and at most {100 * MAX_LOST_SAMPLES:g} '
            '% missing). Record again on a less loaded machine (or use --lockstep)')
    return F.Record(f'{Path(path).name}', ts, grid * ts, theta, rho, tau_g, cmd, valid, breaks)


def _grid_slots(stamp_ns: np.ndarray, ts: float) -> np.ndarray:
    """Sample slots of sorted, unique stamps: rounded to the period, strictly increasing.

    A SYNC cycle runs on absolute deadlines and is never early: a SYNC sent more than half a
    period late rounds to the slot of the next one, which comes on time. Where two stamps
    share a slot the earlier one is the late SYNC of the slot before (the emulated rig steps
    its plant once per SYNC, so its sample is that slot's; on a real rig it lies between).
    """
    slot = np.round((stamp_ns - stamp_ns[0]) * 1e-9 / ts).astype(int)
    for i in range(slot.size - 2, -1, -1):
        if slot[i] >= slot[i + 1]:
            slot[i] = slot[i + 1] - 1
    return slot


def _applied_commands(applied: dict[int, tuple[float, float]], every: np.ndarray,
                      slot_of: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Commands of a bag from hw_interface's ``motor_velocity_applied`` onto the sample grid.

    Each is stamped with the SYNC it was sent with and acts from that sample to the next (the
    drives apply synchronous RPDOs at the SYNC): row k gets the one stamped k, exactly, where
    the controller's own ``motor_velocity_command`` can only be placed by its arrival at the
    recorder, which does not say whether it reached the drives one or two SYNCs after the
    sample it answered. ``every`` / ``slot_of``: the sorted stamps and their slots
    (:func:`_grid_slots`). A slot without one (not recorded) holds the last, as the drive
    does, and is not fresh (left out with its settling, as a stall).
    """
    cmd = np.zeros((n, 2))
    fresh = np.zeros(n, dtype=bool)
    st = np.fromiter(applied, dtype=np.int64, count=len(applied))
    vals = np.array([applied[k] for k in st.tolist()], dtype=float)
    slot = slot_of[np.searchsorted(every, st)]
    keep = (slot >= 0) & (slot < n)
    cmd[slot[keep]] = vals[keep]
    fresh[slot[keep]] = True
    fresh[0] = True
    last = np.maximum.accumulate(np.where(fresh, np.arange(n), 0))
    return cmd[last], fresh


def known_from_params(params_files: list[str] | None, anchor: str,
                      drive_gains: tuple[float, float] | None, mass: float | None,
                      velocity_unit_rpm: float | None = None,
                      ) -> tuple[F.Known, M.MechanismParams, M.TensionLimits]:
    """Geometry, sensor resolutions and the drive from the parameter files."""
    from tensegrity_mpc.config import load_params, mechanism_from_params
    ctrl = load_params('mpc_controller', params_files)
    nominal, limits, _ = mechanism_from_params(ctrl)
    plant = load_params('plant_sim', params_files)
    sens = plant.get('sensors') or {}
    drive = plant.get('drive') or {}
    prof = (plant.get('profiles') or {}).get('realistic') or {}
    enc = float(sens.get('encoder_counts_per_rev', 1600))
    mot = float(sens.get('motor_counts_per_rev', 2048)) * float(sens.get('gear_ratio', 19.0))
    known = F.Known(
        L=nominal.L, R=nominal.R, encoder_step=2 * math.pi / enc, motor_step=2 * math.pi / mot,
        friction_velocity=float(prof.get('friction_velocity', 0.05)), anchor=anchor,
        drive_kp=drive_gains[0] if drive_gains else None,
        drive_ki=drive_gains[1] if drive_gains else None,
        bandwidth=float(drive.get('bandwidth', 400.0)),
        integral_corner=float(drive.get('integral_corner', 100.0)), mass=mass,
        # a drive on CAN gets the command in integer velocity units (motor rpm), rounded
        command_step=(velocity_unit_rpm * 2 * math.pi / 60.0
                      / float(sens.get('gear_ratio', 19.0))) if velocity_unit_rpm else 0.0)
    return known, nominal, limits


def sim_drive_gains(seed: int, params_files: list[str] | None = None) -> tuple[float, float]:
    """Return the simulated drives' gains for a seed, as a drive reports its tuning."""
    from tensegrity_mpc.config import load_params
    from tensegrity_sim.plant import Plant
    return Plant.from_params(load_params('plant_sim', params_files), seed=seed).drive_gains


# --- checks ----------------------------------------------------------------------------------

def check_plausible(res: F.FitResult, nominal: M.MechanismParams,
                    limits: M.TensionLimits) -> list[str]:
    """Return the reasons to refuse the identified values (empty: acceptable)."""
    why: list[str] = []
    v = {n: e.value for n, e in res.estimates.items()}
    for name in ('k', 'm', 'J', 'I_m', 'C_v'):
        if not math.isfinite(v[name]) or v[name] <= 0.0:
            why.append(f'{name} = {v[name]:.4g} is not positive (a negative inertia, stiffness '
                       'or damping is not a rig)')
    if why:
        return why
    for name, (lo, hi) in PLAUSIBLE_RATIO.items():
        r = v[name] / getattr(nominal, name)
        if not lo <= r <= hi:
            why.append(f'{name} = {v[name]:.4g} is {r:.3g} x the nominal '
                       f'{getattr(nominal, name):.4g}, outside [{lo:g}, {hi:g}] x')
    for i in (1, 2):
        g, o = v[f'load_cell_gain_{i}'], v[f'load_cell_offset_{i}']
        if not PLAUSIBLE_GAIN[0] <= g <= PLAUSIBLE_GAIN[1]:
            why.append(f'load cell {i} gain {g:.4g} outside {list(PLAUSIBLE_GAIN)}')
        if abs(o) > PLAUSIBLE_OFFSET_N:
            why.append(f'load cell {i} offset {o:.3g} N beyond +-{PLAUSIBLE_OFFSET_N:g} N')
    try:
        p = nominal.scaled(k=v['k'] / nominal.k, m=v['m'] / nominal.m)
    except M.ConfigError as exc:
        return why + [str(exc)]
    # The paper's experiments must stay possible with these values: at every angle an
    # equilibrium inside the limits (in the encoder's frame, which the offset shifts) with a
    # positive angular stiffness (eq. 5) at the highest admissible pretension.
    e = v['encoder_offset']
    lo_f, hi_f = M.feasible_angle_range(limits)
    for deg in PAPER_ANGLES_DEG:
        th = math.radians(deg) - e
        if not lo_f <= th <= hi_f:
            why.append(f"the paper's {deg:g} deg lies outside the equilibrium range "
                       f'{math.degrees(lo_f + e):.2f} .. {math.degrees(hi_f + e):.2f} deg '
                       f'(encoder offset {math.degrees(e):.3f} deg)')
            continue
        tau = M.tensions_for_lambda(p, th, M.lambda_bounds(p, th, limits).lam_max)
        kt = M.angular_stiffness(p, th, tau)
        if kt <= 0.0:
            why.append(f'K_theta = {kt:.3g} N m/rad <= 0 at {deg:g} deg and lambda_max with '
                       f'k = {v["k"]:.4g} N/m: no stable equilibrium for the paper\'s '
                       'experiments')
    return why


# --- validation ------------------------------------------------------------------------------

def _bar_prediction(rec: F.Record, known: F.Known, a: float, b: float, c: tuple[float, float],
                    e: float, G: np.ndarray, o: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    th, dl = F.simulate_bar(rec, known.L, a, b, c[0], c[1])
    return th + e, G * dl + o


def validate(res: F.FitResult, records: list[F.Record], known: F.Known,
             nominal: M.MechanismParams, skip_s: float = 1.0) -> dict[str, Any]:
    """RMS of the bar model's angle and load-cell predictions on ``records`` (held out).

    The cables drive the bar model as in the fit; "nominal" is the shipped configuration
    with ideal sensors (what the controller assumes without identification).
    """
    v = {n: e.value for n, e in res.estimates.items()}
    ident = dict(a=v['k'] / v['J'], b=v['joint_damping'] / v['J'],
                 c=(v['cable_offset_1'], v['cable_offset_2']), e=v['encoder_offset'],
                 G=np.array([v['load_cell_gain_1'], v['load_cell_gain_2']]) * v['k'],
                 o=np.array([v['load_cell_offset_1'], v['load_cell_offset_2']]))
    nom = dict(a=nominal.k / nominal.J, b=0.0, c=(0.0, 0.0), e=0.0,
               G=np.array([nominal.k, nominal.k]), o=np.zeros(2))
    out: dict[str, Any] = {'samples': 0}
    for label, pars in (('identified', ident), ('nominal', nom)):
        th_err, tau_err = [], []
        for r in records:
            skip = int(round(skip_s / r.ts))
            th, tau = _bar_prediction(r, known, **pars)
            v = r.valid[skip:]
            th_err.append((th[skip:] - r.theta[skip:])[v])
            tau_err.append((tau[skip:] - r.tau[skip:])[v])
        th_all, tau_all = np.concatenate(th_err), np.concatenate(tau_err)
        out[label] = {'theta_rms_deg': float(np.degrees(np.sqrt(np.mean(th_all ** 2)))),
                      'tau_rms_n': [float(np.sqrt(np.mean(tau_all[:, i] ** 2)))
                                    for i in range(2)],
                      'tau_max_n': float(np.max(np.abs(tau_all)))}
        out['samples'] = int(th_all.size)
    out['encoder_quantisation_rms_deg'] = math.degrees(known.encoder_step) / math.sqrt(12.0)
    return out


# --- outputs ---------------------------------------------------------------------------------

def param_document(res: F.FitResult, sources: list[str],
                   hw_cells: tuple[tuple[float, float], tuple[float, float]] = ((0.0, 1.0),
                                                                                (0.0, 1.0)),
                   encoder_step: float = 2 * math.pi / 1600, source: str = 'simulation',
                   ) -> str:
    """Return the ROS 2 parameter file (YAML text) with the identified values only.

    ``mechanism`` goes to the controller and the experiment node, never to ``/**``: the
    simulated plant draws its true rig around the mechanism it reads, which must stay the
    nominal one. The load cells' calibration composes with ``hw_cells`` (offset, gain) in
    effect while the bag was recorded: ``tau = gain (reading - offset)``. Values the data did
    not excite are left out (the nominal ones stay).
    """
    e = res.estimates
    mech = {n: e[n].value for n in MECHANISM_WRITTEN if e[n].excited}
    header = [f'# Identified by tensegrity-identify from {", ".join(sources)} ({source}).',
              '# Only identified values: give this file after the shipped ones (--params-file).',
              '# 95 % intervals and what was not excited: identification.json / report.md.',
              f'# The motor\'s C_v ({e["C_v"].value:.4g} N m s/rad) is reported, not written: '
              "the torque MPC's C_v",
              '# is a tuning constant of its motor block (doc/identification.md).']
    cells = None
    if all(e[f'load_cell_{w}_{i}'].excited for w in ('gain', 'offset') for i in (1, 2)):
        cells = []
        for i, (o0, g0) in enumerate(hw_cells, start=1):
            g, o = e[f'load_cell_gain_{i}'].value, e[f'load_cell_offset_{i}'].value
            # tau_m = g0 (r - o0) = g tau + o  ->  tau = (g0 / g) (r - (o0 + o / g0))
            cells.append((o0 + o / g0, g0 / g))
    counts = e['encoder_offset'].value / encoder_step
    zero = int(round(counts)) if e['encoder_offset'].excited and abs(counts) >= 0.5 else None
    return param_text(header, mech, cells, zero)


def param_text(header: list[str], mech: dict[str, float],
               cells: list[tuple[float, float]] | None = None,
               zero_counts: int | None = None) -> str:
    """Return a parameter file of mechanism values and a load-cell calibration (YAML text).

    ``cells``: (offset, gain) per load cell as hw_interface applies them, ``tau = gain
    (reading - offset)``; ``zero_counts``: the end-effector encoder's zero. Also for files
    of known values (the identification check's file of the plant's true values).
    """
    lines = list(header)
    if mech:
        body = ', '.join(f'{n}: {mech[n]:.9g}' for n in mech)
        for node in ('mpc_controller', 'experiment'):
            lines += [f'/**/{node}:', '  ros__parameters:', f'    mechanism: {{{body}}}']
    hw: list[str] = []
    if cells is not None:
        (o1, g1), (o2, g2) = cells
        hw += ['    load_cells:', f'      offset: [{o1:.9g}, {o2:.9g}]',
               f'      gain: [{g1:.9g}, {g2:.9g}]']
    if zero_counts is not None:
        hw += ['    encoder:', f'      zero_counts: {zero_counts}']
    if hw:
        lines += ['/**/hw_interface:', '  ros__parameters:'] + hw
    return '\n'.join(lines) + '\n'


def _fmt(v: float) -> str:
    return f'{v:.5g}'


def write_figures(res: F.FitResult, train: list[F.Record], held: list[F.Record],
                  known: F.Known, out: Path) -> list[Path]:
    """fit_bar.png (angle and tensions: fit and held out) and fit_motor.png."""
    from matplotlib.figure import Figure
    v = {n: e.value for n, e in res.estimates.items()}
    pars = dict(a=v['k'] / v['J'], b=v['joint_damping'] / v['J'],
                c=(v['cable_offset_1'], v['cable_offset_2']), e=v['encoder_offset'],
                G=np.array([v['load_cell_gain_1'], v['load_cell_gain_2']]) * v['k'],
                o=np.array([v['load_cell_offset_1'], v['load_cell_offset_2']]))
    paths = []
    fig = Figure(figsize=(11, 7), layout='constrained')
    axes = fig.subplots(3, 2, sharex='col', squeeze=False)
    for col, (label, recs) in enumerate((('fit', train), ('held out', held))):
        if not recs:
            continue
        r = recs[0]
        th, tau = _bar_prediction(r, known, **pars)
        # a window around the largest free oscillation: where the dynamics show
        dev = np.abs(tau[:, 0] - np.convolve(tau[:, 0], np.ones(51) / 51, 'same'))
        skip = int(1.0 / r.ts)
        k0 = skip + int(np.argmax(dev[skip:-skip])) if len(r) > 3 * skip else len(r) // 2
        sl = slice(max(k0 - int(0.6 / r.ts), 0), min(k0 + int(1.4 / r.ts), len(r)))
        t = r.t[sl]
        ax = axes[0, col]
        ax.step(t, np.degrees(r.theta[sl]), where='mid', lw=0.8, label='encoder')
        ax.plot(t, np.degrees(th[sl]), lw=1.2, label='model')
        ax.set_ylabel('theta (deg)')
        ax.set_title(f'{label}: {r.name}')
        ax.legend(fontsize=7)
        for i in range(2):
            ax = axes[1 + i, col]
            ax.plot(t, r.tau[sl, i], lw=0.6, label=f'load cell {i + 1}')
            ax.plot(t, tau[sl, i], lw=1.2, label='model')
            ax.set_ylabel(f'tau_{i + 1} (N)')
            ax.legend(fontsize=7)
        axes[2, col].set_xlabel('t (s)')
    p = out / 'fit_bar.png'
    fig.savefig(p, dpi=100)
    paths.append(p)

    if not (v['I_m'] > 0 and v['C_v'] >= 0 and all(v[f'load_cell_gain_{i}'] > 0
                                                    for i in (1, 2))):
        return paths          # a refused fit: its motor model would not even be stable
    fig = Figure(figsize=(11, 5), layout='constrained')
    axes = fig.subplots(2, 1, squeeze=False)
    r = train[0]
    m = res.motor
    mx = m['x']
    rec_m = F.model_tension_records([r], res.bar)[0] if res.bar.get('sims') else r
    I_m, C_v = v['I_m'], v['C_v']
    kp, ki = (known.drive_kp, known.drive_ki) if known.anchor == 'drive' else (
        known.bandwidth * I_m, known.bandwidth * I_m * known.integral_corner)
    for i in range(2):
        y_cmd, y_tau, y_f = F._motor_regressors(rec_m, i, I_m, C_v, kp, ki, known.R,
                                                known.friction_velocity, m['delay'],
                                                mx[2 + 2 * i], v[f'coulomb_{i + 1}'],
                                                cmd_step=known.command_step)
        alpha = r.rho[:, i] / known.R
        # the pulley's lag behind the integrated command: what the drive's integrator holds
        lag_meas = y_cmd - alpha
        lag_model = (1.0 / v[f'load_cell_gain_{i + 1}']) * y_tau + v[f'coulomb_{i + 1}'] * y_f
        lag_model += np.mean(lag_meas - lag_model)
        ax = axes[i, 0]
        ax.plot(r.t, np.degrees(lag_meas), lw=0.5, label='measured (integrated command - '
                'encoder)')
        ax.plot(r.t, np.degrees(lag_model), lw=1.0, label='model: (R tau / g + C_c friction) '
                'through the drive loop')
        ax.set_ylabel(f'motor {i + 1} lag (deg)')
        ax.legend(fontsize=7)
    axes[1, 0].set_xlabel('t (s)')
    p = out / 'fit_motor.png'
    fig.savefig(p, dpi=100)
    paths.append(p)
    return paths


def report_text(res: F.FitResult, nominal: M.MechanismParams, known: F.Known,
                val: dict[str, Any] | None, sources: list[str], refused: list[str],
                params_file: str | None) -> str:
    """Return report.md."""
    nom = {'k': nominal.k, 'm': nominal.m, 'J': nominal.J, 'I_m': nominal.I_m,
           'C_v': nominal.C_v, 'load_cell_gain_1': 1.0, 'load_cell_gain_2': 1.0}
    anchor = {'drive': f'the drive gains kp = {_fmt(known.drive_kp or 0)} N m s/rad, ki = '
                       f'{_fmt(known.drive_ki or 0)} N m/rad',
              'load-cells': "the load cells' calibration (g_1 g_2 = 1)",
              'mass': f'the weighed bar mass {known.mass} kg'}[known.anchor]
    lines = ['# Identification report', '',
             f'Data: {", ".join(sources)}. Force scale from {anchor} '
             '(doc/identification.md: without one, every force is known up to one factor).',
             '']
    if refused:
        lines += ['**Refused: no parameter file written.**', '']
        lines += [f'- {w}' for w in refused] + ['']
    elif params_file:
        lines += [f'Parameter file: `{params_file}` (only the identified values).', '']
    lines += ['| parameter | nominal | identified | 95 % interval | unit | excited |',
              '|---|---|---|---|---|---|']
    for name, e in res.estimates.items():
        n = nom.get(name)
        lines.append(f'| {name} | {"-" if n is None else _fmt(n)} | {_fmt(e.value)} | '
                     f'{_fmt(e.lo)} .. {_fmt(e.hi)} | {e.unit} | '
                     f'{"yes" if e.excited else "**no**"} |')
    lines += ['', f'Motor command delay found: {res.motor.get("delay")} sample(s). Fit '
              f'residuals: angle {math.degrees(res.bar["rms"]["theta_rad"]):.3f} deg rms '
              f'(encoder quantisation {math.degrees(known.encoder_step) / math.sqrt(12):.3f}), '
              f'load cells {res.bar["rms"]["tau_n"]:.4f} N rms, pulley angles '
              + ', '.join(f'{math.degrees(x):.4f}' for x in res.motor['rms_rad'])
              + f' deg rms (encoder quantisation '
              f'{math.degrees(known.motor_step) / math.sqrt(12):.4f}).', '']
    if res.warnings:
        lines += ['## Warnings', ''] + [f'- {w}' for w in res.warnings] + ['']
    if val:
        lines += ['## Validation on held-out data', '',
                  f'{val["samples"]} samples not used by the fit; the measured cables drive '
                  'the bar model, which predicts the encoder and the load cells.', '',
                  '| model | angle rms (deg) | load cell 1 rms (N) | load cell 2 rms (N) | '
                  'largest load-cell error (N) |', '|---|---|---|---|---|']
        for label in ('identified', 'nominal'):
            x = val[label]
            lines.append(f'| {label} | {x["theta_rms_deg"]:.3f} | {x["tau_rms_n"][0]:.4f} | '
                         f'{x["tau_rms_n"][1]:.4f} | {x["tau_max_n"]:.3f} |')
        lines += ['', f'(Encoder quantisation alone: {val["encoder_quantisation_rms_deg"]:.3f} '
                  'deg rms.)', '']
    lines += ['## Figures', '', '![bar](fit_bar.png)', '',
              'Angle and load cells, measured against the model driven by the measured cables '
              '(left: a free oscillation in the fitted part, right: held out).', '',
              '![motor](fit_motor.png)', '',
              "Each pulley's lag behind its integrated velocity command: the drive's "
              'integrator holding R tau plus friction. Its slope against the load weighs the '
              "cable with the drive's gain, which fixes the load cells' gain.", '']
    return '\n'.join(lines)


def data_line(r: F.Record) -> str:
    """Say what a record holds: what a fit that went wrong is read against first."""
    cmd_steps = int(np.count_nonzero(np.any(np.diff(r.cmd, axis=0) != 0.0, axis=1)))
    return (f'data {r.name}: {len(r)} rows at {1e3 * r.ts:.4f} ms ({len(r) * r.ts:.1f} s), '
            f'{100 * float(np.mean(r.valid)):.1f} % usable, {int(np.sum(r.breaks))} command '
            f'stalls, {cmd_steps} command changes; theta '
            f'{np.degrees(np.min(r.theta)):.1f}..{np.degrees(np.max(r.theta)):.1f} deg, '
            f'tensions {np.min(r.tau):.2f}..{np.max(r.tau):.2f} N')


def run(paths: list[Path], out: Path, *, anchor: str = 'drive',
        drive_gains: tuple[float, float] | None = None, mass: float | None = None,
        params_files: list[str] | None = None, holdout: float = 0.25,
        experiment: str | None = 'identify', quiet: bool = False,
        velocity_unit_rpm: float | None = None) -> int:
    """Fit, validate, write; return the exit status (0 written, 3 refused)."""
    known, nominal, limits = known_from_params(params_files, anchor, drive_gains, mass,
                                               velocity_unit_rpm)
    from tensegrity_mpc.config import load_params, mechanism_from_params
    _, _, sample_time = mechanism_from_params(load_params('mpc_controller', params_files))
    records = load_records(paths, experiment, sample_time)
    train, held = [], []
    for r in records:
        cut = int(round((1.0 - holdout) * len(r)))
        train.append(r.part(0, cut))
        if len(r) - cut > int(5.0 / r.ts):
            held.append(r.part(cut, len(r), r.name + ' (held out)'))
    res = F.identify(train, known, nominal)
    val = validate(res, held, known, nominal) if held else None
    refused = check_plausible(res, nominal, limits)
    out.mkdir(parents=True, exist_ok=True)
    sources = [str(p) for p in paths]
    params_name = None
    if not refused:
        from tensegrity_mpc.config import load_params
        hw = load_params('hw_interface', params_files).get('load_cells') or {}
        cells = tuple(zip(hw.get('offset', [0.0, 0.0]), hw.get('gain', [1.0, 1.0]),
                          strict=True))
        src = 'hardware' if any('hardware' in s for s in sources) else 'simulation'
        (out / PARAMS_FILE).write_text(param_document(res, sources, cells, known.encoder_step,
                                                      src))
        params_name = PARAMS_FILE
    doc = {'source_files': sources, 'anchor': anchor, 'holdout': holdout,
           'estimates': {n: {'value': e.value, 'lo': e.lo, 'hi': e.hi, 'unit': e.unit,
                             'excited': e.excited} for n, e in res.estimates.items()},
           'warnings': res.warnings, 'refused': refused, 'validation': val,
           'motor_delay_samples': res.motor.get('delay')}
    (out / 'identification.json').write_text(json.dumps(doc, indent=2) + '\n')
    write_figures(res, train, held, known, out)
    (out / 'report.md').write_text(report_text(res, nominal, known, val, sources, refused,
                                               params_name))
    if not quiet:
        for r in records:
            print(data_line(r))
        for name, e in res.estimates.items():
            print(f'{name:<20} {e.value:12.6g}  [{e.lo:.6g} .. {e.hi:.6g}] {e.unit}'
                  f'{"" if e.excited else "  (not excited)"}')
        for w in res.warnings:
            print(f'warning: {w}', file=sys.stderr)
    if refused:
        print('tensegrity-identify: refused to write a parameter file:', file=sys.stderr)
        for w in refused:
            print(f'  {w}', file=sys.stderr)
        return EXIT_REFUSED
    if not quiet:
        print(f'wrote {out / PARAMS_FILE}, {out / "report.md"}')
    return 0


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog='tensegrity-identify',
        description="Identify the rig's parameters from recorded runs of the identify "
                    'experiment (rosbags or lockstep RunLog .npz); no ROS needed.')
    ap.add_argument('paths', nargs='+', type=Path, metavar='BAG',
                    help='bag directories / .mcap files, or RunLog .npz files')
    ap.add_argument('--out', type=Path, required=True, help='output directory')
    ap.add_argument('--anchor', choices=F.ANCHORS, default='drive',
                    help='what sets the absolute force scale (doc/identification.md): the '
                         "drive gains (default), the load cells' calibration or the mass")
    ap.add_argument('--drive-gains', type=float, nargs=2, metavar=('KP', 'KI'),
                    help="the drives' velocity-loop gains at the pulley (N m s/rad, N m/rad), "
                         'as read from the drive (anchor drive)')
    ap.add_argument('--sim-drive-gains', type=int, metavar='SEED', default=None,
                    help='simulation: take the drive gains the simulated drives of this seed '
                         'report (instead of --drive-gains)')
    ap.add_argument('--mass', type=float, default=None, help='weighed mass of one bar (kg), '
                    'anchor mass')
    ap.add_argument('--params-file', action='append', default=None, metavar='YAML',
                    help='parameter files in effect while recording (default: the shipped '
                         'config); geometry, resolutions and load-cell calibration come from '
                         'them')
    ap.add_argument('--holdout', type=float, default=0.25,
                    help='share of each run kept out of the fit for validation (default 0.25)')
    ap.add_argument('--experiment', default='identify',
                    help='run name to take from files holding several (default identify)')
    ap.add_argument('--drive-velocity-unit', type=float, default=None, metavar='RPM',
                    help="a bag from drives on CAN: the drive's velocity unit in motor rpm "
                         '(config/hw.yaml units.velocity_unit_rpm, 1.0 shipped); the drive '
                         'rounds each command to it and the fit does the same (default: '
                         'commands applied as sent, plant_sim)')
    ap.add_argument('--quiet', action='store_true')
    return ap


def main(argv: list[str] | None = None) -> int:
    """Console entry point; returns the exit status (2 bad input, 3 refused)."""
    from tensegrity_mpc.ros._threads import limit_blas_threads
    limit_blas_threads()
    args = _parser().parse_args(argv)
    gains = tuple(args.drive_gains) if args.drive_gains else None
    if args.sim_drive_gains is not None:
        if gains:
            print('tensegrity-identify: give --drive-gains or --sim-drive-gains, not both',
                  file=sys.stderr)
            return 2
        gains = sim_drive_gains(args.sim_drive_gains, args.params_file)
    if not 0.0 <= args.holdout < 0.9:
        print(f'tensegrity-identify: --holdout must be in [0, 0.9), got {args.holdout}',
              file=sys.stderr)
        return 2
    try:
        return run(args.paths, args.out, anchor=args.anchor, drive_gains=gains, mass=args.mass,
                   params_files=args.params_file, holdout=args.holdout,
                   experiment=args.experiment, quiet=args.quiet,
                   velocity_unit_rpm=args.drive_velocity_unit)
    except (F.IdentificationError, ValueError, OSError) as exc:
        print(f'tensegrity-identify: {exc}', file=sys.stderr)
        return 2


if __name__ == '__main__':
    sys.exit(main())
