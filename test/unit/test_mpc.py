# SPDX-License-Identifier: Apache-2.0
"""MPC core against independent derivations: rollouts, closed forms, cost comparisons."""

import copy
import math

import numpy as np
import pytest

from tensegrity_mpc import model as M
from tensegrity_mpc.config import load_params
from tensegrity_mpc.control.mpc import lower_margin, MPC, MPCConfig, MPCStatus, tension_map
from tensegrity_mpc.control.prediction import AbsoluteInputPredictor, matrix_powers, Predictor
from tensegrity_mpc.control.qp import QPSolution, QPStatus
from tensegrity_mpc.control.reference import ReferenceTrajectory, StateReferenceBuilder
from tensegrity_mpc.model import ConfigError, MechanismParams, TensionLimits

P = MechanismParams()
LIM = TensionLimits(4.0, 10.0)
WIDE = TensionLimits(1e-3, 1e3)     # limits that never bind in these tests
DEG = math.pi / 180.0
PARAMS = load_params('mpc_controller')


def config(**over):
    params = copy.deepcopy(PARAMS)
    params.update(over)
    return MPCConfig.from_params(params)


def equilibrium(theta, tau_norm=8.6):
    tau = M.tensions_for_lambda(P, theta, tau_norm / P.L)
    rho = M.rho_for_tensions(P, theta, tau)
    return np.array([rho[0], rho[1], theta, 0.0, 0.0, 0.0])


def preview(cfg, theta_deg, t=0.0):
    ref = ReferenceTrajectory([0.0, 1.0], ['theta'], [[90.0 * DEG], [theta_deg * DEG]])
    return StateReferenceBuilder(P, LIM, cfg.sample_time, cfg.horizon_p).build(ref, t).x_ref


def rollout(A, B, d, x0, u_prev, dU, hp):
    """Explicit simulation of x+ = A x + B u + d, input held after the control horizon."""
    u = u_prev.copy()
    x = x0.copy()
    out = []
    for j in range(hp):
        if j < len(dU):
            u = u + dU[j]
        x = A @ x + B @ u + d
        out.append(x)
    return np.array(out)


# --- prediction ------------------------------------------------------------------------------

@pytest.mark.parametrize('n', [0, 1, 2, 3, 7, 40, 41])
def test_matrix_powers_equal_repeated_products(n):
    A = np.random.default_rng(n).normal(size=(6, 6)) * 0.4
    P_ = matrix_powers(A, n)
    for i in range(n + 1):
        np.testing.assert_allclose(P_[i], np.linalg.matrix_power(A, i), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize('hp, hu', [(40, 40), (40, 10), (5, 1), (1, 1)])
def test_condensed_prediction_equals_a_step_by_step_simulation(hp, hu):
    rng = np.random.default_rng(hp * 100 + hu)
    x_lin = equilibrium(70 * DEG) + rng.normal(scale=[1e-3, 1e-3, 0.05, 0.01, 0.01, 0.3])
    A, B, d = M.discretize(*M.linearize(P, x_lin), 0.007)
    pr = Predictor(6, 2, hp, hu).build(A, B, d)
    x0 = x_lin + rng.normal(scale=1e-3, size=6)
    u_prev = np.array([0.06, 0.05])
    dU = rng.normal(scale=1e-3, size=(hu, 2))
    Y = pr.Psi @ x0 + pr.gamma @ u_prev + pr.D + pr.Theta @ dU.reshape(-1)
    np.testing.assert_allclose(Y.reshape(hp, 6), rollout(A, B, d, x0, u_prev, dU, hp),
                               rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize('hp, hu', [(40, 40), (40, 10), (5, 1), (1, 1)])
def test_absolute_input_prediction_equals_a_step_by_step_simulation(hp, hu):
    rng = np.random.default_rng(hp * 10 + hu)
    x_lin = equilibrium(110 * DEG) + rng.normal(scale=[1e-3, 1e-3, 0.05, 0.01, 0.01, 0.3])
    A, B, d = M.discretize(*M.linearize(P, x_lin), 0.007)
    x0 = x_lin + rng.normal(scale=1e-3, size=6)
    U = 0.06 + rng.normal(scale=1e-3, size=(hu, 2))
    pr = AbsoluteInputPredictor(6, 2, hp, hu).build(A, B, d, x0)
    Y = pr.free + pr.Theta @ U.reshape(-1)
    # The same inputs as increments from u_prev = 0 for the explicit rollout.
    dU = np.diff(np.vstack([np.zeros(2), U]), axis=0)
    np.testing.assert_allclose(Y.reshape(hp, 6), rollout(A, B, d, x0, np.zeros(2), dU, hp),
                               rtol=1e-9, atol=1e-12)
    # Theta_U' Q Theta_U (the Toeplitz shortcut when Hu = Hp) against the explicit product.
    sq = rng.uniform(0.1, 3.0, 6)
    W = pr.Theta * np.tile(sq, hp)[:, None]
    ap = AbsoluteInputPredictor(6, 2, hp, hu)
    ap.build(A, B, d, x0)
    np.testing.assert_allclose(ap.weighted_gram(pr.Theta, sq), W.T @ W, rtol=1e-12,
                               atol=1e-12 * np.abs(W.T @ W).max())
    # Scaled by a power of two inside the shortcut: exactly the doubled result.
    np.testing.assert_array_equal(ap.weighted_gram(pr.Theta, sq, 2.0),
                                  2.0 * ap.weighted_gram(pr.Theta, sq))


def test_torque_plans_agree_between_backends_on_a_binding_state():
    cfg = config(mode='tracking_fast')
    x = equilibrium(90 * DEG)
    x_ref = np.repeat(equilibrium(50 * DEG, 9.5)[None], cfg.horizon_p, axis=0)
    plans = {}
    for backend in ('daqp', 'proxsuite'):
        c = config(mode='tracking_fast', solver={**PARAMS['solver'], 'backend': backend,
                                                 'eps_abs': 1e-10})
        res = MPC(P, LIM, c).step(x, x_ref)
        assert res.status == MPCStatus.OK and res.iterations > 0     # the solver ran
        plans[backend] = res.plan.u
    span = P.R * (LIM.tau_max - LIM.tau_min)
    np.testing.assert_allclose(plans['proxsuite'], plans['daqp'], atol=1e-6 * span)


def test_control_horizon_longer_than_prediction_horizon_is_refused():
    with pytest.raises(ValueError, match='Hu <= Hp'):
        Predictor(6, 2, 5, 6)


# --- the QP ----------------------------------------------------------------------------------

def closed_form_and_rollout_solutions(mpc, x, x_ref, u_prev):
    """Return the unconstrained optimum via the condensed matrices and via explicit rollouts."""
    q, r = (np.asarray(w) for w in mpc.weights)
    A, B, d = mpc.form.model(x)
    hp, hu = mpc.hp, mpc.hu
    x_ref = mpc.form.reference(x_ref)
    x = mpc.form.state(x)
    starts = getattr(mpc, '_starts', None)          # move blocking (velocity formulation)
    steps = np.arange(hu) if starts is None else starts
    pr = Predictor(x.size, 2, hp, hu, starts).build(A, B, d)
    Q = np.diag(np.tile(q, hp))
    R = np.diag(np.tile(r, hu))
    eps = x_ref.reshape(-1) - pr.Psi @ x - pr.gamma @ u_prev - pr.D
    H = pr.Theta.T @ Q @ pr.Theta + R
    closed = np.linalg.solve(H, pr.Theta.T @ Q @ eps)
    # Cost (16) written as a least-squares problem over an explicit rollout: linear in dU,
    # so its Jacobian columns are rollouts of unit increments.
    n = hu * 2

    def per_step(e):
        """Increments at their decision steps, zero in between (input held in a block)."""
        out = np.zeros((steps[-1] + 1, 2))
        out[steps] = e.reshape(hu, 2)
        return out
    Y0 = rollout(A, B, d, x, u_prev, np.zeros((hu, 2)), hp).reshape(-1)
    J = np.column_stack([rollout(A, B, d, x, u_prev, per_step(e), hp).reshape(-1) - Y0
                         for e in np.eye(n)])
    lhs = np.vstack([np.sqrt(Q) @ J, np.sqrt(R)])
    rhs = np.concatenate([np.sqrt(Q) @ (x_ref.reshape(-1) - Y0), np.zeros(n)])
    lsq = np.linalg.lstsq(lhs, rhs, rcond=None)[0]
    return closed, lsq


@pytest.mark.parametrize('hu', [40, 12])
def test_unconstrained_solution_equals_the_closed_form_and_the_rollout_optimum(hu):
    cfg = config(horizon_u=hu)
    mpc = MPC(P, WIDE, cfg)
    x = equilibrium(88 * DEG) + np.array([1e-4, -2e-4, 0.0, 0.0, 1e-3, 0.05])
    x_ref = preview(cfg, 80.0)
    u_prev = mpc.form.initial_input(x)
    res = mpc.step(x, x_ref)
    assert res.status == MPCStatus.OK
    closed, lsq = closed_form_and_rollout_solutions(mpc, x, x_ref, u_prev)
    np.testing.assert_allclose(closed, lsq, rtol=1e-6, atol=1e-9 * np.abs(closed).max())
    np.testing.assert_allclose(res.plan.du.reshape(-1), closed, rtol=1e-4,
                               atol=1e-6 * np.abs(closed).max())
    assert np.abs(closed).max() > 1e-5     # the test is not trivially about zeros


def qp_cost(mpc, x, x_ref, u_prev, dU):
    q, r = (np.asarray(w) for w in mpc.weights)
    A, B, d = mpc.form.model(x)
    Y = rollout(A, B, d, x, u_prev, dU, mpc.hp)
    E = x_ref - Y
    return float(np.sum(E ** 2 * q) + np.sum(dU ** 2 * r))


def test_input_limits_bind_on_a_large_step_and_the_plan_never_violates_them():
    cfg = config(mode='tracking_fast')
    mpc = MPC(P, LIM, cfg)
    x = equilibrium(90 * DEG)
    x_ref = np.repeat(equilibrium(50 * DEG, 9.5)[None], cfg.horizon_p, axis=0)
    u_prev = mpc.form.initial_input(x)
    res = mpc.step(x, x_ref)
    assert res.status == MPCStatus.OK
    lo, hi = P.R * LIM.tau_min, P.R * LIM.tau_max
    u = res.plan.u
    assert np.all(u >= lo) and np.all(u <= hi)
    np.testing.assert_allclose(np.cumsum(res.plan.du, axis=0) + u_prev, u[:cfg.horizon_u])
    assert np.any(np.isclose(u, lo, atol=1e-9)) or np.any(np.isclose(u, hi, atol=1e-9))
    # The constrained optimum: better than the clipped unconstrained plan and than holding.
    wide = MPC(P, WIDE, cfg)
    free = wide.step(x, x_ref).plan.du
    assert np.any(u_prev + np.cumsum(free, axis=0) < lo) or np.any(
        u_prev + np.cumsum(free, axis=0) > hi)
    clipped = np.diff(np.vstack([u_prev, np.clip(u_prev + np.cumsum(free, axis=0), lo, hi)]),
                      axis=0)
    best = qp_cost(mpc, x, x_ref, u_prev, res.plan.du)
    assert best <= qp_cost(mpc, x, x_ref, u_prev, clipped) * (1 + 1e-9)
    assert best <= qp_cost(mpc, x, x_ref, u_prev, np.zeros_like(free)) * (1 + 1e-9)
    assert np.all((res.tension_setpoint >= LIM.tau_min) & (res.tension_setpoint <= LIM.tau_max))


def simulate(mpc, x0, theta_deg, n, xs=None):
    """Run n steps on the nonlinear model (explicit Euler substeps); return states, results."""
    cfg = mpc.cfg
    ref = ReferenceTrajectory([0.0, 0.5], ['theta'], [[x0[2]], [theta_deg * DEG]])
    b = StateReferenceBuilder(P, LIM, cfg.sample_time, cfg.horizon_p)
    x = x0.copy()
    states, results = [], []
    for k in range(n):
        if xs is not None:
            x = xs[k]
        states.append(x.copy())
        res = mpc.step(x, b.build(ref, k * cfg.sample_time).x_ref)
        results.append(res)
        h = cfg.sample_time / 20
        for _ in range(20):
            x = x + h * M.dynamics(P, x, res.u)
    return states, results


@pytest.mark.parametrize('target_deg, binding', [(44.0, True), (80.0, False)])
def test_warm_start_reduces_iterations(target_deg, binding):
    x0 = equilibrium(90 * DEG)
    cfg = config(mode='tracking_fast')
    states, warm = simulate(MPC(P, LIM, cfg), x0, target_deg, 80)
    cold_cfg = config(mode='tracking_fast', solver={**PARAMS['solver'], 'warm_start': False})
    _, cold = simulate(MPC(P, LIM, cold_cfg), x0, target_deg, 80, xs=states)
    assert all(r.status == MPCStatus.OK for r in warm + cold)
    lo, hi = P.R * LIM.tau_min, P.R * LIM.tau_max
    active = sum(bool(np.any(np.isclose(r.plan.u, lo) | np.isclose(r.plan.u, hi)))
                 for r in warm)
    assert (active > 20) == binding
    it_warm = sum(r.iterations for r in warm[1:])
    it_cold = sum(r.iterations for r in cold[1:])
    # With limits binding the shifted plan helps; without, the cold guess (the unconstrained
    # optimum) is already the answer and the MPC uses it.
    assert it_warm < it_cold if binding else it_warm <= it_cold
    np.testing.assert_allclose(warm[-1].u, cold[-1].u, rtol=1e-4, atol=1e-7)


def test_tension_setpoints_stay_within_the_limits_in_closed_loop():
    cfg = config(mode='tracking_fast')
    _, results = simulate(MPC(P, LIM, cfg), equilibrium(90 * DEG), 44.0, 150)
    tau = np.array([r.tension_setpoint for r in results])
    # Overshooting 43.6 deg (the range the limits hold) the MPC may use recovery_margin
    # more to come back (issue 15, test_feasibility_recovery.py); never more than that.
    m = cfg.recovery_margin + cfg.sensor_tolerance
    assert np.all(tau >= LIM.tau_min - m) and np.all(tau <= LIM.tau_max + m)
    assert np.all(np.isfinite(tau))



@pytest.mark.parametrize('theta_deg', [44.0, 45.0, 48.0, 52.0, 60.0, 90.0, 120.0, 135.0])
def test_lower_margin_is_the_room_the_equilibrium_leaves_above_tau_min(theta_deg):
    """Brute force over the equilibrium pairs of eq. (4).

    The highest tension each cable can carry at rest at theta with both cables inside the
    limits, minus tau_min.
    """
    th = theta_deg * DEG
    t0, t1 = (np.asarray(M.tensions_for_lambda(P, th, v)) for v in (0.0, 1.0))
    np.testing.assert_allclose(M.tensions_for_lambda(P, th, 2.5), t0 + 2.5 * (t1 - t0))
    lam = np.linspace(0.0, 3.0 * LIM.tau_max / np.min(np.abs(t1 - t0)), 2000001)
    taus = t0 + lam[:, None] * (t1 - t0)         # linear in lambda (checked above)
    ok = np.all((taus >= LIM.tau_min) & (taus <= LIM.tau_max), axis=1)
    room = taus[ok].max(axis=0) - LIM.tau_min
    got = lower_margin(th, LIM.tau_min, LIM.tau_max, 1e9, 0.0)
    np.testing.assert_allclose(got, room, atol=2e-3)
    capped = lower_margin(th, LIM.tau_min, LIM.tau_max, 0.3, 0.5)
    np.testing.assert_allclose(capped, np.clip(room - 0.5, 0.0, 0.3), atol=2e-3)


def test_lower_margin_keeps_set_points_off_the_lower_limit_where_the_angle_leaves_room():
    """A fast move from 90 deg drives cable 2 onto 4 N at 53 deg without the margin.

    With it the set-points stay lower_margin above wherever the angle leaves that much room.
    """
    runs = {}
    for lm in (0.0, 0.3):
        cfg = config(mode='tracking_fast', lower_margin=lm, lower_margin_room=0.5)
        states, results = simulate(MPC(P, LIM, cfg), equilibrium(90 * DEG), 45.0, 80)
        runs[lm] = (np.array(states), np.array([r.tension_setpoint for r in results]))
    # at 52 deg cable 2 has 10 tan(26 deg) - 4 = 0.88 N of room: margin min(0.88 - 0.5, 0.3)
    th, tau = runs[0.0]
    wide = th[:, 2] >= 52 * DEG
    assert np.any(np.isclose(tau[wide, 1], LIM.tau_min))
    th, tau = runs[0.3]
    wide = th[:, 2] >= 52 * DEG
    assert np.count_nonzero(wide) > 40
    assert np.all(tau[wide] >= LIM.tau_min + 0.3 - 1e-6)
    assert np.min(tau[~wide, 1]) < LIM.tau_min + 0.3       # narrower band: margin shrinks

# --- modes -----------------------------------------------------------------------------------

def test_a_mode_switch_changes_the_weights_and_nothing_else():
    cfg = config()
    a, b = MPC(P, LIM, cfg), MPC(P, LIM, cfg)
    x0 = equilibrium(90 * DEG)
    states, ra = simulate(a, x0, 70.0, 20)
    simulate(b, x0, 70.0, 20, xs=states)
    x, x_ref = states[-1] + np.array([0, 0, 0.01, 0, 0, 0.1]), preview(cfg, 70.0, 0.5)
    u_before = b.u_prev
    b.request_mode('tracking_fast')
    assert b.mode == 'tracking' and b.pending == 'tracking_fast'   # not before the next step
    assert b.weights == cfg.presets['tracking']
    res_a, res_b = a.step(x, x_ref), b.step(x, x_ref)
    assert b.mode == 'tracking_fast' and b.weights == cfg.presets['tracking_fast']
    assert a.steps == b.steps
    assert not np.allclose(res_a.plan.du, res_b.plan.du)
    # Same u_{k-1} and state as the unswitched controller: the new weights' unconstrained
    # optimum from exactly that point (nothing was reset).
    wide = MPC(P, WIDE, config(mode='tracking_fast'))
    closed, _ = closed_form_and_rollout_solutions(wide, x, x_ref, u_before)
    free = u_before + np.cumsum(closed.reshape(-1, 2), axis=0)
    assert np.all((free >= P.R * LIM.tau_min) & (free <= P.R * LIM.tau_max))  # none binds
    np.testing.assert_allclose(res_b.plan.du.reshape(-1), closed, rtol=1e-4,
                               atol=1e-6 * np.abs(closed).max())
    np.testing.assert_allclose(res_b.plan.u[0] - res_b.plan.du[0], u_before, atol=1e-12)


def test_switching_back_before_a_step_is_a_no_op():
    cfg = config()
    a, b = MPC(P, LIM, cfg), MPC(P, LIM, cfg)
    x, x_ref = equilibrium(90 * DEG), preview(cfg, 80.0)
    b.request_mode('stiffness')
    b.request_mode('tracking')
    np.testing.assert_array_equal(a.step(x, x_ref).u, b.step(x, x_ref).u)


def test_custom_weights_apply_at_the_next_step_and_bad_ones_change_nothing():
    mpc = MPC(P, LIM, config())
    before = mpc.weights
    for bad, match in [({'q_diag': [1.0] * 5}, '6 entries'),
                       ({'q_diag': [1.0] * 5 + [-1.0]}, r'q_diag\[5\] must be >= 0'),
                       ({'r_diag': [1.0, math.nan]}, 'finite'),
                       ({'r_diag': [1.0, 0.0]}, r'> 0'),
                       ({'q_diag': 'abc'}, 'list of 6 numbers')]:
        with pytest.raises(ValueError, match=match):
            mpc.request_weights(**bad)
        assert mpc.weights == before and mpc.pending is None
    mpc.request_weights(r_diag=[1e8, 2e8])
    assert mpc.weights == before
    mpc.step(equilibrium(90 * DEG), preview(mpc.cfg, 85.0))
    assert mpc.weights.r == (1e8, 2e8) and mpc.weights.q == before.q and mpc.mode == 'custom'
    with pytest.raises(ValueError, match='unknown mode'):
        mpc.request_mode('turbo')


# --- fallbacks -------------------------------------------------------------------------------

def test_bad_state_gives_the_shifted_previous_plan_then_a_hold_never_nan():
    cfg = config(horizon_p=5, horizon_u=5)
    mpc = MPC(P, LIM, cfg)
    x, x_ref = equilibrium(90 * DEG), preview(cfg, 80.0)
    good = mpc.step(x, x_ref)
    bad = np.full(6, np.nan)
    out = [mpc.step(bad, x_ref) for _ in range(6)]
    assert all(r.status == MPCStatus.BAD_INPUT for r in out)
    assert [r.fallback for r in out] == ['shifted'] * 4 + ['hold'] * 2
    np.testing.assert_array_equal(out[0].u, good.plan.u[1])
    np.testing.assert_array_equal(out[3].u, good.plan.u[4])
    np.testing.assert_array_equal(out[5].u, out[3].u)
    for r in out:
        assert np.all(np.isfinite(r.u)) and np.all(np.isfinite(r.tension_setpoint))
        assert np.all((r.tension_setpoint >= 4.0) & (r.tension_setpoint <= 10.0))
    # And it recovers.
    assert mpc.step(x, x_ref).status == MPCStatus.OK


def test_solver_failure_falls_back_with_a_status_code(monkeypatch):
    cfg = config()
    mpc = MPC(P, LIM, cfg)
    x, x_ref = equilibrium(90 * DEG), preview(cfg, 80.0)
    first = mpc.step(x, x_ref)
    monkeypatch.setattr(mpc._qp, 'solve', lambda *a, **k: QPSolution(
        np.full(80, np.nan), np.zeros(80), QPStatus.MAX_ITER, 200))
    res = mpc.step(x, x_ref)
    assert res.status == MPCStatus.MAX_ITER and res.fallback == 'shifted'
    np.testing.assert_array_equal(res.u, first.plan.u[1])


def test_a_first_solve_that_never_reached_the_solver_does_not_cost_later_steps():
    mpc = MPC(P, LIM, config())
    x = equilibrium(90 * DEG)
    x_ref = preview(mpc.cfg, 80.0)
    real = mpc._qp.solve
    mpc._qp.solve = lambda *a, **k: QPSolution(np.full(mpc._qp.n, np.nan),
                                               np.zeros(mpc._qp.n_in), QPStatus.MAX_ITER, 9)
    assert mpc.step(x, x_ref).status == MPCStatus.MAX_ITER
    mpc._qp.solve = real
    # The constraint matrix is sent again, since the QP never received it.
    assert mpc.step(x, x_ref).status == MPCStatus.OK


def test_first_step_failure_holds_the_static_torque():
    cfg = config()
    mpc = MPC(P, LIM, cfg)
    res = mpc.step(np.full(6, np.nan), preview(cfg, 80.0))
    assert res.fallback == 'hold' and np.all(np.isfinite(res.u))


# --- configuration ---------------------------------------------------------------------------

def test_shipped_config_loads_with_all_presets():
    cfg = MPCConfig.from_params(PARAMS)
    assert cfg.horizon_p == cfg.horizon_u == 40 and cfg.sample_time == pytest.approx(0.007)
    assert {'tracking', 'tracking_fast', 'stiffness'} <= set(cfg.presets)
    vel = config(formulation='velocity')
    assert {'tracking', 'tracking_fast', 'stiffness'} <= set(vel.presets)
    assert all(len(w.q) == 4 for w in vel.presets.values())


def _bad(**over):
    p = copy.deepcopy(PARAMS)
    for k, v in over.items():
        node = p
        *parents, leaf = k.split('.')
        for part in parents:
            node = node[part]
        node[leaf] = v
    return p


@pytest.mark.parametrize('params, field', [
    (_bad(horizon_u=41), 'horizon_u'),
    (_bad(horizon_p=0), 'horizon_p'),
    (_bad(horizon_p=40.5), 'horizon_p'),
    (_bad(sample_time=0.0), 'sample_time'),
    (_bad(sample_time=-0.007), 'sample_time'),
    (_bad(sample_time=math.nan), 'sample_time'),
    (_bad(**{'presets.tracking.q_diag': [1.0] * 5}), 'presets.tracking.q_diag'),
    (_bad(**{'presets.stiffness.r_diag': [1.0]}), 'presets.stiffness.r_diag'),
    (_bad(**{'presets.tracking.q_diag': [1.0] * 5 + [-3.0]}), r'tracking.q_diag\[5\]'),
    (_bad(**{'presets.tracking.q_diag': [1.0] * 5 + [math.nan]}), r'tracking.q_diag\[5\]'),
    (_bad(**{'presets.tracking_fast.r_diag': [1.0, math.nan]}), r'r_diag\[1\]'),
    (_bad(mode='turbo'), 'mode'),
    (_bad(formulation='thrust'), 'formulation'),
    (_bad(tension_conversion='magic'), 'tension_conversion'),
    (_bad(tension_lookahead=0), 'tension_lookahead'),
    (_bad(lower_margin=-0.1), 'lower_margin'),
    (_bad(lower_margin_room=math.nan), 'lower_margin_room'),
    (_bad(**{'solver.max_iter': 0}), 'solver.max_iter'),
    (_bad(**{'solver.eps_abs': -1.0}), 'solver.eps_abs'),
    (_bad(**{'velocity.max_motor_velocity': -1.0}), 'velocity.max_motor_velocity'),
    (_bad(formulation='velocity', **{'velocity.presets.tracking.q_diag': [1.0] * 6}),
     'velocity.presets.tracking.q_diag'),
])
def test_bad_configuration_fails_naming_the_field(params, field):
    with pytest.raises(ConfigError, match=field):
        MPCConfig.from_params(params)


def test_tension_map_is_the_linearisation_of_eq_2():
    x0 = equilibrium(70 * DEG)
    K, k0 = tension_map(P, x0)
    dx = np.array([1e-4, -2e-4, 0.01])
    lin = K @ (x0[:3] + dx) + k0
    exact = M.cable_tensions(P, x0[:2] + dx[:2], x0[2] + dx[2])
    np.testing.assert_allclose(K @ x0[:3] + k0, M.cable_tensions(P, x0[:2], x0[2]), atol=1e-9)
    np.testing.assert_allclose(lin, exact, atol=1e-3)


# --- velocity formulation (issue 6) ----------------------------------------------------------

def velocity_config(**over):
    return config(formulation='velocity', **over)


def test_velocity_model_matches_the_nonlinear_dynamics_over_one_step():
    cfg = velocity_config()
    mpc = MPC(P, LIM, cfg)
    x = equilibrium(70 * DEG) + np.array([1e-4, -1e-4, 0.01, 0.0, 0.0, 0.2])
    u = np.array([0.002, -0.001])            # cable velocities (m/s)
    A, B, d = mpc.form.model(x)
    pred = A @ mpc.form.state(x) + B @ u + d
    # Independent: integrate rho_dot = u and J theta_ddot = W(theta) tau(rho, theta).
    z = x.copy()
    z[3:5] = u
    h = cfg.sample_time / 200
    for _ in range(200):
        tau = M.cable_tensions(P, z[:2], z[2])
        z = z + h * np.array([u[0], u[1], z[5], 0.0, 0.0, M.cable_torque(P, tau, z[2]) / P.J])
    err = np.abs(pred - z[[0, 1, 2, 5]])
    # Euler's own error on theta is ~ h T theta_ddot / 2 ~ 3e-6 rad; rho is exact.
    assert np.all(err <= [1e-12, 1e-12, 1e-5, 1e-4]), err


def test_velocity_unconstrained_solution_equals_the_closed_form():
    cfg = velocity_config()
    mpc = MPC(P, WIDE, cfg)
    x = equilibrium(88 * DEG) + np.array([1e-4, -2e-4, 0.0, 0.0, 0.0, 0.05])
    x_ref = preview(cfg, 85.0)
    res = mpc.step(x, x_ref)
    assert res.status == MPCStatus.OK and res.plan.slack == 0.0
    closed, lsq = closed_form_and_rollout_solutions(mpc, x, x_ref, mpc.form.initial_input(x))
    np.testing.assert_allclose(closed, lsq, rtol=1e-6, atol=1e-9 * np.abs(closed).max())
    np.testing.assert_allclose(res.plan.du.reshape(-1), closed, rtol=1e-4,
                               atol=1e-5 * np.abs(closed).max())
    assert res.tension_setpoint is None
    np.testing.assert_allclose(res.motor_velocity_command, res.u / P.R)


def test_velocity_plan_keeps_predicted_tensions_inside_the_limits():
    cfg = velocity_config(mode='tracking_fast')
    mpc = MPC(P, LIM, cfg)
    # Asked to go far beyond what the cables allow: tensions would have to leave the band.
    x = equilibrium(50 * DEG, 10.0)          # tau = [9.06, 4.23] N, inside the band
    x_ref = np.repeat(equilibrium(30 * DEG, 9.0)[None], cfg.horizon_p, axis=0)
    res = mpc.step(x, x_ref)
    assert res.status == MPCStatus.OK and res.plan.slack == 0.0
    tau = res.plan.tau
    assert np.all(tau >= LIM.tau_min) and np.all(tau <= LIM.tau_max)
    assert np.any(np.isclose(tau, LIM.tau_min, atol=1e-4) | np.isclose(tau, LIM.tau_max,
                                                                      atol=1e-4))
    # Motor velocity and acceleration limits too.
    v = cfg.velocity
    assert np.all(np.abs(res.plan.u) <= P.R * v.max_motor_velocity + 1e-12)
    assert np.all(np.abs(res.plan.du) <= P.R * v.max_motor_acceleration * cfg.sample_time
                  + 1e-9)
    # The tension map is the model's: predicted states give the same tensions via eq. (2).
    K, k0 = tension_map(P, x)
    np.testing.assert_allclose(tau, res.plan.x[:, :3] @ K.T + k0)


def test_an_unavoidable_tension_violation_is_softened_not_a_failure():
    cfg = velocity_config()
    mpc = MPC(P, LIM, cfg)
    x = equilibrium(90 * DEG, 8.6)
    x[0] -= 5.0 / P.k            # cable 1 at ~1 N: the drives cannot restore 4 N in one step
    res = mpc.step(x, preview(cfg, 90.0))
    assert res.status == MPCStatus.OK and 0.0 < res.plan.slack < 3.0
    assert np.all(np.isfinite(res.u))
    assert np.all(res.plan.tau >= LIM.tau_min - res.plan.slack - 1e-6)


@pytest.mark.parametrize('formulation', ['torque', 'velocity'])
def test_offset_free_model_reproduces_measured_tensions_and_estimated_torque_at_x(formulation):
    # The corrected affine model must give, at the linearisation point, the accelerations
    # the measurements imply: motors driven against the measured tensions, and the end
    # effector by their torque plus the estimated disturbance (independent of f1..f6).
    mpc = MPC(P, LIM, config(formulation=formulation))
    x = equilibrium(math.radians(63)) + np.array([2e-4, -1e-4, 0.01, 0.0, 0.0, 0.2])
    tau_meas = M.cable_tensions(P, x[:2], x[2]) + np.array([0.3, -0.2])
    gamma = 4e-3
    A_c, B_c, d_c, _ = mpc.form._corrected(x, tau_meas, gamma)
    u = np.array([0.07, 0.05])
    xdot = A_c @ x + B_c @ u + d_c
    J = P.J
    assert xdot[5] == pytest.approx((M.cable_torque(P, tau_meas, x[2]) + gamma) / J, rel=1e-9)
    np.testing.assert_allclose(
        xdot[3:5], (P.R * u - P.C_v * x[3:5] - P.R ** 2 * tau_meas) / P.I_m, rtol=1e-9)
    # the Jacobian is the paper's: only the affine term moves
    np.testing.assert_array_equal(A_c, M.linearize(P, x)[0])


def test_offset_correction_is_low_passed_and_can_be_switched_off():
    x = equilibrium(math.radians(70))
    tau = M.cable_tensions(P, x[:2], x[2])
    mpc = MPC(P, LIM, config(offset_filter_time=0.07))
    seen = []
    for _ in range(10):
        tau_eff, _ = mpc._offset_correction(x, tau + 1.0, 0.0)
        seen.append(tau_eff[0] - tau[0])
    a = 0.007 / (0.007 + 0.07)
    # first sample taken as is, then a first-order lag towards the constant error
    np.testing.assert_allclose(seen, [1.0] * 10)
    mpc.reset()
    mpc._offset_correction(x, tau, 0.0)
    tau_eff, _ = mpc._offset_correction(x, tau + 1.0, 0.0)
    assert tau_eff[0] - tau[0] == pytest.approx(a)
    off = MPC(P, LIM, config(offset_free=False))
    assert off._offset_correction(x, tau + 1.0, 0.5) == (None, 0.0)


# --- solver backends and move blocking (velocity formulation) --------------------------------

def _random_qp(rng, n=12, m=20):
    L = rng.standard_normal((n, n))
    H = L @ L.T + n * np.eye(n)
    g = rng.standard_normal(n) * 10.0
    # Unit rows (become DAQP's simple bounds, one of them with a negative coefficient) and
    # dense rows, some one-sided.
    C = np.vstack([np.eye(n)[:n // 2], -2.0 * np.eye(n)[n // 2:n // 2 + 1],
                   rng.standard_normal((m, n))])
    lo = np.concatenate([-np.full(n // 2, 0.3), [-0.4], -rng.uniform(0.5, 2.0, m)])
    hi = np.concatenate([np.full(n // 2, 0.3), [0.8], rng.uniform(0.5, 2.0, m)])
    hi[-3:] = 1e4
    return H, g, C, lo, hi


def test_daqp_and_proxsuite_agree_on_the_same_qp():
    from tensegrity_mpc.control.qp import DenseQP, QPSettings
    rng = np.random.default_rng(3)
    for _ in range(5):
        H, g, C, lo, hi = _random_qp(rng)
        scale = rng.uniform(0.5, 2.0, H.shape[0])
        sols = [DenseQP(H.shape[0], C.shape[0], QPSettings(eps_abs=1e-10, backend=b),
                        scale).solve(H, g, C, lo, hi) for b in ('proxsuite', 'daqp')]
        for sol in sols:
            assert sol.status == QPStatus.SOLVED
            r = C @ sol.x
            assert np.all(r >= lo - 1e-7) and np.all(r <= hi + 1e-7)
        prox, dq = sols
        np.testing.assert_allclose(dq.x, prox.x, atol=1e-6 * max(1.0, np.abs(prox.x).max()))
        # the same multipliers, in the caller's rows and sign convention (+ upper, - lower)
        np.testing.assert_allclose(dq.z, prox.z, atol=1e-5 * max(1.0, np.abs(prox.z).max()))
        assert np.any(np.abs(dq.z) > 1e-6)       # something was binding


@pytest.mark.parametrize('backend', ['daqp', 'proxsuite'])
def test_unconstrained_first_returns_the_same_optimum_and_leaves_binding_qps_to_the_solver(
        backend):
    from tensegrity_mpc.control.qp import DenseQP, QPSettings
    rng = np.random.default_rng(5)
    H, g, C, lo, hi = _random_qp(rng)
    x_free = np.linalg.solve(H, -g)
    wide_lo, wide_hi = C @ x_free - 1.0, C @ x_free + 1.0       # the free optimum inside
    for lo_, hi_, binding in ((wide_lo, wide_hi, False), (lo, hi, True)):
        fast, ref = (DenseQP(H.shape[0], C.shape[0], QPSettings(
            eps_abs=1e-10, backend=backend, unconstrained_first=first)).solve(H, g, C, lo_, hi_)
            for first in (True, False))
        assert fast.status == ref.status == QPStatus.SOLVED
        np.testing.assert_allclose(fast.x, ref.x, atol=1e-7 * max(1.0, np.abs(ref.x).max()))
        # Solver iterations only when a constraint binds; no multipliers when none does.
        assert (fast.iterations > 0) == binding
        assert np.any(fast.z != 0.0) == binding
    assert not np.all((C @ x_free >= lo) & (C @ x_free <= hi))    # the binding case binds


def test_bounds_the_unconstrained_minimiser_violates_start_daqp_nearer_the_optimum():
    from tensegrity_mpc.control.qp import DenseQP, QPSettings
    rng = np.random.default_rng(1)
    n = 40
    L = rng.standard_normal((n, n))
    H = L @ L.T + n * np.eye(n)
    g = rng.standard_normal(n) * 200.0
    C, lo, hi = np.eye(n), -np.ones(n), np.ones(n)
    x_free = np.linalg.solve(H, -g)
    assert np.sum((x_free > hi) | (x_free < lo)) > n // 2       # most bounds bind
    guessed, plain = (DenseQP(n, n, QPSettings(backend='daqp', unconstrained_first=first))
                      .solve(H, g, C, lo, hi) for first in (True, False))
    assert guessed.status == plain.status == QPStatus.SOLVED
    np.testing.assert_allclose(guessed.x, plain.x, atol=1e-9)
    assert guessed.iterations < plain.iterations / 2


def test_bounds_only_qps_solved_on_the_checks_factor_match_quadprog_and_the_kkt_conditions():
    # DAQP on y = R x (H = R'R, identity Hessian) must give the box QP's own optimum: checked
    # against quadprog (an independent exact solver) and the KKT conditions of the caller's
    # problem, over a sequence of QPs (the factored model is set up once, then updated), with
    # and without the first working set from the unconstrained minimiser.
    import quadprog

    from tensegrity_mpc.control.qp import DenseQP, QPSettings
    rng = np.random.default_rng(11)
    n = 30
    scale = rng.uniform(0.01, 0.1, n)
    bound = 0
    for warm in (True, False):
        qp = DenseQP(n, n, QPSettings(backend='daqp', unconstrained_first=True,
                                      warm_start=warm), scale)
        for k in range(6):
            L = rng.standard_normal((n, n))
            H = (L @ L.T + n * np.eye(n)) * 1e4
            g = rng.standard_normal(n) * 3e4 * (k + 1)
            lo, hi = -scale * rng.uniform(0.5, 1.0, n), scale * rng.uniform(0.5, 1.0, n)
            sol = qp.solve(H, g, np.eye(n) if k == 0 else None, lo, hi)
            assert sol.status == QPStatus.SOLVED
            x_free = np.linalg.solve(H, -g)
            binding = not np.all((x_free >= lo) & (x_free <= hi))
            assert (qp._solver.fmodel is not None) or not binding
            Cq = np.hstack([np.eye(n), -np.eye(n)])
            xq = quadprog.solve_qp(H, -g, Cq, np.concatenate([lo, -hi]), 0)[0]
            np.testing.assert_allclose(sol.x, xq, atol=1e-9 * np.abs(scale).max())
            # Stationarity H x + g + z = 0 with z >= 0 at upper, <= 0 at lower bounds.
            np.testing.assert_allclose(H @ sol.x + g + sol.z, 0.0,
                                       atol=1e-7 * np.abs(g).max())
            assert np.all(sol.z[sol.z > 0] == sol.z[(sol.z > 0) & np.isclose(sol.x, hi)])
            assert np.all(sol.z[sol.z < 0] == sol.z[(sol.z < 0) & np.isclose(sol.x, lo)])
            assert np.any(sol.z != 0.0) == binding
            bound += binding
    assert bound >= 8        # most of them went to the factored DAQP path


def test_daqp_reuses_its_model_and_a_changed_layout_is_set_up_anew():
    from tensegrity_mpc.control.qp import DenseQP, QPSettings
    rng = np.random.default_rng(4)
    H, g, C, lo, hi = _random_qp(rng)
    qp = DenseQP(H.shape[0], C.shape[0], QPSettings(backend='daqp'))
    ref = DenseQP(H.shape[0], C.shape[0], QPSettings(eps_abs=1e-10))
    for k in range(4):
        g2 = g * (1.0 + 0.1 * k)
        C2 = C.copy()
        if k == 3:
            C2[0, 1] = 0.5        # a bound row becomes a general row
        a, b = qp.solve(H, g2, C2 if k != 1 else None, lo, hi), ref.solve(H, g2, C2, lo, hi)
        np.testing.assert_allclose(a.x, b.x, atol=1e-6)


def test_shipped_configs_use_daqp_velocity_blocks_moves_torque_has_bounds_only():
    vel, tq = velocity_config(), config()
    assert vel.solver.backend == 'daqp' and tq.solver.backend == 'daqp'
    assert sum(vel.move_blocks) == vel.horizon_p and len(vel.move_blocks) < vel.horizon_p
    assert tq.move_blocks == ()
    mpc = MPC(P, LIM, vel)
    assert mpc.hu == len(vel.move_blocks) and mpc._qp.n == 2 * mpc.hu + 1
    # Torque: posed in the absolute inputs, its only constraints are the variables' bounds.
    mpc = MPC(P, LIM, tq)
    np.testing.assert_array_equal(mpc._C, np.eye(2 * tq.horizon_u))


@pytest.mark.parametrize('field, value', [
    ('velocity.move_blocks', [1, 0, 3]), ('velocity.move_blocks', [2, 1.5]),
    ('velocity.move_blocks', 'fine'), ('solver.velocity_backend', 'cvxopt'),
    ('solver.backend', 'osqp')])
def test_bad_blocking_or_backend_fails_naming_the_field(field, value):
    params = _bad(**{field: value})
    params['formulation'] = 'velocity'
    with pytest.raises(ConfigError, match=field.split('.')[-1]):
        MPCConfig.from_params(params)


def test_a_blocked_plan_holds_the_input_within_blocks_and_changes_it_only_at_their_starts():
    cfg = velocity_config(mode='tracking_fast')
    mpc = MPC(P, LIM, cfg)
    x = equilibrium(80 * DEG)
    res = mpc.step(x, preview(cfg, 60.0))
    assert res.status == MPCStatus.OK
    starts = np.concatenate([[0], np.cumsum(cfg.move_blocks[:-1])])
    u_prev = mpc.form.initial_input(x)
    np.testing.assert_allclose(u_prev + np.cumsum(res.plan.du, axis=0), res.plan.u[starts])
    steps = np.diff(np.vstack([u_prev, res.plan.u]), axis=0)
    inside = np.setdiff1d(np.arange(cfg.horizon_p), starts)
    assert np.all(steps[inside] == 0.0) and np.abs(steps[starts]).max() > 1e-4


@pytest.mark.parametrize('backend', ['daqp', 'proxsuite'])
def test_velocity_backends_agree_and_keep_tensions_inside_on_a_binding_state(backend):
    cfg = velocity_config(mode='tracking_fast', solver=dict(PARAMS['solver'],
                                                            velocity_backend=backend))
    mpc = MPC(P, LIM, cfg)
    x = equilibrium(50 * DEG, 10.0)
    x_ref = np.repeat(equilibrium(30 * DEG, 9.0)[None], cfg.horizon_p, axis=0)
    plans = []
    for _ in range(5):       # warm-started steps from the same state
        res = mpc.step(x, x_ref)
        assert res.status == MPCStatus.OK and res.plan.slack == 0.0
        tau = res.plan.tau
        assert np.all(tau >= LIM.tau_min) and np.all(tau <= LIM.tau_max)
        plans.append(res.plan.u)
    other = MPC(P, LIM, velocity_config(mode='tracking_fast', solver=dict(
        PARAMS['solver'], velocity_backend='proxsuite' if backend == 'daqp' else 'daqp')))
    np.testing.assert_allclose(other.step(x, x_ref).plan.u, plans[0], atol=1e-6)


def test_velocity_closed_loop_plans_and_plant_stay_inside_the_tension_limits():
    from tensegrity_mpc.experiments.definitions import get_experiment
    from tensegrity_mpc.experiments.lockstep import build_stack, ClosedLoop
    s = build_stack(formulation='velocity')
    worst = []
    step = s.mpc.step

    def checked(*a, **kw):
        res = step(*a, **kw)
        if res.plan is not None:
            tau, sl = res.plan.tau, res.plan.slack
            worst.append(max(float(np.max(s.limits.tau_min - sl - tau)),
                             float(np.max(tau - s.limits.tau_max - sl))))
        return res
    s.mpc.step = checked
    log = ClosedLoop(s).run(get_experiment('track_1s', s.p, s.limits))
    assert len(worst) > 500 and max(worst) <= 1e-6
    assert log['tau_meas'].min() >= s.limits.tau_min - 0.5
    assert log['tau_meas'].max() <= s.limits.tau_max + 0.5


@pytest.mark.parametrize('hp, expect', [(40, (1, 2, 3, 34)), (10, (1, 2, 3, 4)), (6, (1, 2, 3)),
                                        (5, (1, 2, 2)), (80, (1, 2, 3, 34))])
def test_move_blocks_are_cut_at_a_shorter_horizon(hp, expect):
    params = _bad(**{'velocity.move_blocks': [1, 2, 3, 34]})
    params.update(formulation='velocity', horizon_p=hp, horizon_u=min(hp, 40))
    cfg = MPCConfig.from_params(params)
    assert cfg.move_blocks == expect
    mpc = MPC(P, LIM, cfg)
    res = mpc.step(equilibrium(80 * DEG), preview(cfg, 70.0))
    assert res.status == MPCStatus.OK and res.plan.u.shape == (hp, 2)
