# SPDX-License-Identifier: Apache-2.0
"""Time series of one experiment run: the common currency of runner, recorder and analysis.

The lockstep runner fills a RunLog step by step; ``tensegrity-analyse`` rebuilds one from a
rosbag. Metrics, reports and figures are computed from a RunLog only, so a bag and a live run
of the same experiment give the same numbers.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

# Phase labels, in the order an experiment passes through them.
PHASE_TRACKING = 'tracking'
PHASE_HOLD = 'hold'
PHASE_STIFFNESS = 'stiffness'
PHASES = (PHASE_TRACKING, PHASE_HOLD, PHASE_STIFFNESS)

_SERIES = {
    # name: columns (1 = a vector of length n)
    't': 1,                  # time since experiment start (s)
    'theta_ref': 1,          # desired angle (rad)
    'theta_meas': 1,         # measured (encoder) angle (rad)
    'theta_true': 1,         # simulator's true angle (rad); NaN on hardware
    'rho_ref': 2,            # desired cable displacements (m)
    'rho_meas': 2,           # measured cable displacements (m)
    'tau_meas': 2,           # measured tensions (N)
    'tau_true': 2,           # simulator's true tensions (N); NaN on hardware
    'tau_cmd': 2,            # commanded tension set-point (N); NaN where none (velocity form.)
    'motor_vel_cmd': 2,      # motor velocity command (rad/s)
    'ext_torque': 1,         # external torque applied to the end effector (N m); sim only
    'k_theta': 1,            # stiffness from measured tensions, eq. (5) (N m/rad)
    'solve_ms': 1,           # MPC step time (ms)
    'qp_iter': 1,            # QP iterations
    'phase': 1,              # index into PHASES
    'mode': 1,               # index into RunLog.modes
}


@dataclass
class RunLog:
    """Arrays of one run sampled at the control period, plus what is needed to interpret it."""

    experiment: str
    sample_time: float
    source: str = 'simulation'          # 'simulation' or 'hardware'
    formulation: str = 'torque'
    modes: list[str] = field(default_factory=list)
    meta: dict[str, Any] = field(default_factory=dict)  # parameters in effect, seed, profile
    deadline_misses: int = 0
    data: dict[str, np.ndarray] = field(default_factory=dict)

    @staticmethod
    def series_names() -> tuple[str, ...]:
        """Return the names of the time series a RunLog holds."""
        return tuple(_SERIES)

    @classmethod
    def allocate(cls, experiment: str, sample_time: float, n: int, **kw: Any) -> RunLog:
        """Return a RunLog with NaN-filled arrays for ``n`` samples."""
        log = cls(experiment=experiment, sample_time=sample_time, **kw)
        for name, cols in _SERIES.items():
            shape = (n,) if cols == 1 else (n, cols)
            log.data[name] = np.full(shape, np.nan)
        return log

    def truncate(self, n: int) -> None:
        """Keep the first ``n`` samples."""
        for name in self.data:
            self.data[name] = self.data[name][:n]

    def __len__(self) -> int:
        return 0 if 't' not in self.data else int(self.data['t'].shape[0])

    def __getitem__(self, name: str) -> np.ndarray:
        return self.data[name]

    def phase_mask(self, phase: str) -> np.ndarray:
        """Boolean mask of the samples in one phase."""
        return self.data['phase'] == PHASES.index(phase)

    def save_npz(self, path: str) -> None:
        """Write the arrays and header to an .npz (no pickles)."""
        header = {
            'experiment': self.experiment, 'sample_time': self.sample_time,
            'source': self.source, 'formulation': self.formulation, 'modes': self.modes,
            'deadline_misses': self.deadline_misses, 'meta': self.meta,
        }
        import json
        np.savez_compressed(path, header=np.array(json.dumps(header)), **self.data)

    @classmethod
    def load_npz(cls, path: str) -> RunLog:
        """Read a RunLog written by :meth:`save_npz`."""
        import json
        with np.load(path, allow_pickle=False) as z:
            header = json.loads(str(z['header']))
            data = {k: z[k] for k in z.files if k != 'header'}
        return cls(data=data, **header)
