# SPDX-License-Identifier: Apache-2.0
"""State estimator: the MPC's x from the rig's sensors.

rho and rho_dot come from the motor drives (fine encoders, velocity actual) and are used as
measured. The angle comes from a 0.225 deg encoder: at 7 ms its backward difference moves in
steps of 0.56 rad/s, useless as theta_dot. Instead a steady-state Kalman filter estimates
``(theta, theta_dot, b)`` from the quantised angle, driven by the cable torque the load cells
measure, ``J theta_ddot = W(theta) tau_measured + b``; the slowly varying torque b absorbs
what the load cells and the model get wrong (offsets, gain errors, pivot friction, an external
torque), so the velocity estimate does not drift from them.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Any

import numpy as np
import scipy.linalg

from tensegrity_mpc import model as M

ENCODER_RESOLUTION = 2.0 * math.pi / 1600.0   # rad, 0.225 deg


# A sample later than this many periods after the previous one follows a measurement gap.
_GAP_PERIODS = 2.5


@dataclass(frozen=True)
class EstimatorConfig:
    """Noise model of the angle filter (SI)."""

    encoder_resolution: float = ENCODER_RESOLUTION   # rad per count
    torque_noise: float = 2.0e-3      # std of the unmodelled cable torque per sample (N m)
    bias_drift: float = 2.0e-4        # std of the bias torque's random walk per sample (N m)
    use_bias: bool = True


class StateEstimator:
    """Full state x = [rho1, rho2, theta, rho1_dot, rho2_dot, theta_dot] from measurements.

    Args:
        p: the controller's mechanism model (J, L for the cable torque).
        sample_time: nominal measurement period (s); the filter gain is computed for it once.
        cfg: noise model.

    """

    def __init__(self, p: M.MechanismParams, sample_time: float,
                 cfg: EstimatorConfig | None = None) -> None:
        if not (math.isfinite(sample_time) and sample_time > 0.0):
            raise ValueError(f'sample_time must be finite and > 0, got {sample_time!r}')
        self.p = p
        self.ts = float(sample_time)
        self.cfg = cfg or EstimatorConfig()
        self._n = 3 if self.cfg.use_bias else 2
        self._F, self._G = self._transition(self.ts)
        # Uniform quantisation error has variance q^2 / 12.
        r = self.cfg.encoder_resolution ** 2 / 12.0
        # Torque noise enters like the input; the bias as a random walk.
        Gw = np.zeros((self._n, self._n - 1))
        Gw[:2, 0] = self._G[:2]
        qd = [self.cfg.torque_noise ** 2]
        if self.cfg.use_bias:
            Gw[2, 1] = 1.0
            qd.append(self.cfg.bias_drift ** 2)
        Qd = Gw @ np.diag(qd) @ Gw.T
        Hm = np.zeros((1, self._n))
        Hm[0, 0] = 1.0
        Pp = scipy.linalg.solve_discrete_are(self._F.T, Hm.T, Qd, np.array([[r]]))
        self.gain = (Pp @ Hm.T / (Pp[0, 0] + r)).reshape(-1)
        self._H = Hm
        self._z: np.ndarray | None = None
        self._t: float | None = None
        self._gamma = 0.0

    def _transition(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        # Constant angular acceleration (Gamma + b) / J over the period.
        n = self._n
        F = np.eye(n)
        F[0, 1] = dt
        G = np.zeros(n)
        G[0] = 0.5 * dt * dt / self.p.J
        G[1] = dt / self.p.J
        if n == 3:
            F[0, 2] = G[0]
            F[1, 2] = G[1]
        return F, G

    def reset(self, meas: Any = None) -> None:
        """Forget the state and start again from ``meas`` (or the next update), at rest.

        ``meas`` is an object with ``t, theta, rho, rho_dot, tau`` (e.g. a plant Measurement).
        """
        self._z = None
        self._t = None
        self._gamma = 0.0
        if meas is not None:
            self.update(meas)

    @property
    def bias_torque(self) -> float:
        """Estimated unmodelled torque on the end effector (N m)."""
        return 0.0 if self._z is None or self._n < 3 else float(self._z[2])

    def update(self, t: Any, theta: float | None = None, rho: np.ndarray | None = None,
               rho_dot: np.ndarray | None = None, tau: np.ndarray | None = None) -> np.ndarray:
        """Return x (6,) after the measurements taken at time t (s).

        theta: encoder angle (rad); rho, rho_dot: from the drives (m, m/s);
        tau: load-cell tensions (N), whose torque drives the prediction to the next sample.
        ``update(meas)`` with an object carrying those fields (``t, theta, rho, rho_dot,
        tau``, e.g. a plant Measurement) does the same.
        """
        if theta is None:
            m = t
            t, theta, rho, rho_dot, tau = m.t, m.theta, m.rho, m.rho_dot, m.tau
        rho = np.asarray(rho, dtype=float).reshape(2)
        rho_dot = np.asarray(rho_dot, dtype=float).reshape(2)
        tau = np.asarray(tau, dtype=float).reshape(2)
        theta = float(theta)
        if self._z is None:
            if not math.isfinite(theta):
                raise ValueError(f'the first angle measurement must be finite, got {theta!r}')
            self._z = np.zeros(self._n)
            self._z[0] = theta
        else:
            dt = self.ts if self._t is None else t - self._t
            if not (math.isfinite(dt) and dt > 0.0):
                dt = self.ts
            if abs(dt - self.ts) > 1e-9:
                F, G = self._transition(dt)
            else:
                F, G = self._F, self._G
            if dt > _GAP_PERIODS * self.ts and math.isfinite(theta):
                # After a gap in the measurements the torque read before it says nothing of
                # the motion since (0.03 N of load-cell noise held for 140 ms predicts 2 deg
                # that never happened, and the MPC kicked the cables to undo it): restart the
                # angle at the encoder, keep the velocity and the bias.
                self._z[0] = theta
            else:
                # The torque measured at the previous sample acted over the period.
                self._z = F @ self._z + G * self._gamma
                if math.isfinite(theta):
                    self._z += self.gain * (theta - self._z[0])
        self._t = t
        # Slack cables carry nothing; a negative load-cell reading is offset or noise.
        gamma = M.cable_torque(self.p, np.maximum(tau, 0.0), float(self._z[0]))
        self._gamma = gamma if math.isfinite(gamma) else 0.0
        return np.array([rho[0], rho[1], self._z[0], rho_dot[0], rho_dot[1], self._z[1]])
