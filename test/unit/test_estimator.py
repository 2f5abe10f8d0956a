# SPDX-License-Identifier: Apache-2.0
"""State estimator against a known motion seen through a 0.225 deg encoder and load cells."""

import math

import numpy as np
import pytest

from tensegrity_mpc import model as M
from tensegrity_mpc.control.estimator import ENCODER_RESOLUTION, StateEstimator
from tensegrity_mpc.model import MechanismParams

P = MechanismParams()
TS = 0.007
DEG = math.pi / 180.0


def known_motion(n, amp=5 * DEG, w=8.0, offset=(0.0, 0.0), noise=0.0, seed=0):
    """Return theta = 90 deg + amp sin(w t) and load-cell tensions that produce it exactly.

    The torque is J theta_ddot; the tensions are W^+ Gamma plus a pretension in the null
    space, then offset and noise are added as a load cell would.
    """
    rng = np.random.default_rng(seed)
    t = TS * np.arange(n)
    th = 90 * DEG + amp * np.sin(w * t)
    thd = amp * w * np.cos(w * t)
    thdd = -amp * w * w * np.sin(w * t)
    out = []
    for k in range(n):
        W = M.wrench_matrix(P, th[k])
        tau = W * (P.J * thdd[k]) / (W @ W) + M.tensions_for_lambda(P, th[k], 8.6 / P.L)
        out.append(tau + np.asarray(offset) + noise * rng.standard_normal(2))
    q = ENCODER_RESOLUTION
    return t, th, thd, np.floor(th / q + 0.5) * q, np.array(out)


def run(est, t, th_q, tau):
    rho = np.array([0.001, 0.002])
    rho_dot = np.array([-0.01, 0.02])
    return np.array([est.update(t[k], th_q[k], rho, rho_dot, tau[k]) for k in range(t.size)])


def test_velocity_from_the_quantised_encoder_tracks_a_known_motion():
    t, th, thd, th_q, tau = known_motion(600, noise=0.03)
    x = run(StateEstimator(P, TS), t, th_q, tau)
    settled = t > 1.0
    # The encoder difference is useless here (steps of 0.56 rad/s); the filter is not.
    raw = np.diff(th_q) / TS
    assert np.sqrt(np.mean((raw - thd[1:]) ** 2)) > 0.2
    assert np.sqrt(np.mean((x[settled, 5] - thd[settled]) ** 2)) < 0.06
    assert np.max(np.abs(x[settled, 2] - th[settled])) < ENCODER_RESOLUTION


def test_a_load_cell_offset_is_absorbed_by_the_bias_torque():
    offset = np.array([0.1, -0.1])
    t, th, thd, th_q, tau = known_motion(1500, offset=offset)
    est = StateEstimator(P, TS)
    x = run(est, t, th_q, tau)
    settled = t > 3.0
    expected = -M.cable_torque(P, offset, 90 * DEG)
    assert est.bias_torque == pytest.approx(expected, rel=0.15)
    assert np.sqrt(np.mean((x[settled, 5] - thd[settled]) ** 2)) < 0.06


def test_measured_cable_quantities_pass_through_and_nan_angles_are_skipped():
    est = StateEstimator(P, TS)
    x0 = est.update(0.0, 1.5, [0.001, 0.002], [0.1, -0.2], [6.0, 6.0])
    np.testing.assert_allclose(x0, [0.001, 0.002, 1.5, 0.1, -0.2, 0.0])
    x1 = est.update(TS, math.nan, [0.001, 0.002], [0.1, -0.2], [6.0, 6.0])
    assert np.all(np.isfinite(x1))
    with pytest.raises(ValueError, match='finite'):
        StateEstimator(P, TS).update(0.0, math.nan, [0, 0], [0, 0], [6, 6])


def test_update_accepts_a_measurement_record():
    class Meas:
        t, theta, rho, rho_dot = 0.0, 1.2, np.zeros(2), np.zeros(2)
        tau = M.tensions_for_lambda(P, 1.2, 8.0 / P.L)

    est = StateEstimator(P, TS)
    est.reset(Meas())
    Meas.t = TS
    np.testing.assert_allclose(est.update(Meas())[[2, 5]], [1.2, 0.0], atol=1e-9)
