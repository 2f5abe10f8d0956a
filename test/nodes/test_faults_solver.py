# SPDX-License-Identifier: Apache-2.0
"""Fault suite, solver: limit-violating states, failed solves, singular points -> safe output.

Against the MPC core (tensegrity_mpc/control/mpc.py) with crafted states and a sabotaged QP, and
the node's reporting of fallbacks. Extends test_mpc.py (solver basics).
"""

import math
import time
import warnings

import numpy as np
import pytest
import rclpy
from rclpy.context import Context
import yaml

from tensegrity_mpc import model as M
from tensegrity_mpc.control.mpc import MPCStatus
from tensegrity_mpc.control.qp import QPSolution, QPStatus
from tensegrity_mpc.experiments.lockstep import build_stack
from tensegrity_mpc.ros import diagnostics as diag
from tensegrity_mpc.ros import messages as msgs

FORMULATIONS = ('torque', 'velocity')


@pytest.fixture(scope='module', params=FORMULATIONS)
def stack(request):
    return build_stack(formulation=request.param)


def _state(p, theta, tau, vel=(0.0, 0.0, 0.0)):
    rho = M.rho_for_tensions(p, theta, np.asarray(tau, dtype=float))
    return np.array([rho[0], rho[1], theta, *vel])


def _ref(s, theta=math.pi / 2, tau=(7.0, 7.0)):
    return np.tile(_state(s.p, theta, tau), (s.mpc.hp, 1))


def _check_output(s, res):
    """Check that the output is finite and inside the limits, whatever the status."""
    if s.mpc.cfg.formulation == 'torque':
        sp = res.tension_setpoint
        assert sp is not None and np.all(np.isfinite(sp))
        assert np.all((sp >= s.limits.tau_min) & (sp <= s.limits.tau_max)), sp
    else:
        v = res.motor_velocity_command
        assert v is not None and np.all(np.isfinite(v))
        assert np.all(np.abs(v) <= s.mpc.cfg.velocity.max_motor_velocity + 1e-9), v


VIOLATING = [
    ('tau 2 N (below tau_min)', math.pi / 2, (2.0, 2.0), (0, 0, 0)),
    ('tau 12 N (above tau_max)', math.pi / 2, (12.0, 12.0), (0, 0, 0)),
    ('one slack, one overloaded', math.pi / 2, (0.5, 14.0), (0, 0, 0)),
    ('angle outside the feasible range', math.radians(30.0), (7.0, 7.0), (0, 0, 0)),
    ('fast end effector', math.pi / 2, (7.0, 7.0), (0.3, -0.3, 20.0)),
]
SINGULAR = [('singular geometry theta = 0', 0.0), ('singular geometry theta = pi', math.pi)]


@pytest.mark.parametrize('label, theta, tau, vel', VIOLATING, ids=[v[0] for v in VIOLATING])
def test_a_state_violating_a_limit_keeps_the_qp_feasible_and_the_output_inside(
        stack, label, theta, tau, vel):
    s = stack
    s.mpc.reset()
    res = s.mpc.step(_state(s.p, theta, tau, vel), _ref(s))
    # Torque formulation: no state constraints, the input limits are always feasible.
    # Velocity formulation: one slack softens every tension row (heavy exact penalty).
    assert res.status == MPCStatus.OK, (label, res.status)
    _check_output(s, res)
    if s.mpc.cfg.formulation == 'velocity' and 'tau' in label:
        assert res.plan.slack > 0.0         # says so: the plan needed the slack


@pytest.mark.parametrize('label, theta', SINGULAR, ids=[v[0] for v in SINGULAR])
def test_a_state_at_a_singular_angle_is_refused_as_bad_input_with_a_safe_output(
        stack, label, theta):
    # The bars fold at 0 and pi: no rig is there, so the step refuses the state (BAD_INPUT)
    # instead of solving a QP on a degenerate linearisation, and still outputs a hold.
    s = stack
    s.mpc.reset()
    res = s.mpc.step(_state(s.p, theta, (7.0, 7.0), (0, 0, 0)), _ref(s))
    assert res.status == MPCStatus.BAD_INPUT, (label, res.status)
    _check_output(s, res)


_STACKS = {}


def _stack(form):
    if form not in _STACKS:
        _STACKS[form] = build_stack(formulation=form)
    return _STACKS[form]


FAR_OUTSIDE = [
    # formulation, label, state entries, offset
    ('torque', 'cables 0.1 m too short (tau ~ +48 N)', (0, 1), 0.1),
    ('torque', 'angle 4 rad (beyond the geometry)', (2,), 4.0 - math.pi / 2),
    ('torque', 'cables 1 km (sensor garbage)', (0, 1), 1e3),
    ('torque', 'values near overflow', (0, 1, 2, 3, 4, 5), 1e150),
    ('velocity', 'cables 0.1 m too short (tau ~ +48 N)', (0, 1), 0.1),
    ('velocity', 'angle 4 rad (beyond the geometry)', (2,), 4.0 - math.pi / 2),
    ('velocity', 'cables 1 km (sensor garbage)', (0, 1), 1e3),
    ('velocity', 'values near overflow', (0, 1, 2, 3, 4, 5), 1e150),
]


def _far_outside(s, idx, delta):
    x = _state(s.p, math.pi / 2, (7.0, 7.0))
    x[list(idx)] += delta
    return x


@pytest.mark.parametrize('form, label, idx, delta', [
    pytest.param(*f, id=f'{f[0]}: {f[1]}') for f in FAR_OUTSIDE])
def test_an_implausible_state_is_refused_before_the_qp(form, label, idx, delta):
    # Refused by the plausibility check: the QP never runs (0 iterations), the output is a
    # hold. (Before the check, the 1 km and 1e150 states took up to 40200 proxsuite
    # iterations; test_a_qp_out_of_iterations_falls_back_within_its_budget below runs the
    # solver out of its budget for real.)
    s = _stack(form)
    s.mpc.reset()
    with warnings.catch_warnings():
        warnings.simplefilter('ignore', RuntimeWarning)
        res = s.mpc.step(_far_outside(s, idx, delta), _ref(s))
    s.mpc.reset()
    assert res.status == MPCStatus.BAD_INPUT, (label, res.status)
    assert res.iterations == 0 and res.fallback == 'hold', (label, res)
    _check_output(s, res)


def _config_files(tmp_path, form, backend, max_iter=None):
    """Return the shipped parameter files plus one that selects the QP backend (and budget).

    The backend is chosen per formulation in config/mpc.yaml (``solver.backend`` for the
    torque formulation, ``solver.velocity_backend`` for the velocity one); both default to
    DAQP, so proxsuite's budget split (qp.py: outer x inner) only runs when selected so.
    """
    from tensegrity_mpc.config import config_dir
    key = 'velocity_backend' if form == 'velocity' else 'backend'
    solver = {key: backend}
    if max_iter is not None:
        solver['max_iter'] = max_iter
    f = tmp_path / f'{form}_{backend}_{max_iter}.yaml'
    f.write_text(yaml.safe_dump({'/**/mpc_controller': {'ros__parameters': {
        'solver': solver}}}))
    shipped = sorted(p for p in config_dir().glob('*.yaml') if p.name != 'hw.yaml')
    return [str(p) for p in shipped] + [str(f)]


# Weights the parameter check accepts (finite, R > 0) whose QP no solver finishes within
# its budget: R 1e-12 against Q up to 8e4 (the tracking preset's R is 9e8), and Q 1e12 with
# R 1e-9. A plausible state, an accepted parameter set: nothing refuses them before the QP.
_R_TINY = 'accepted weights, R 1e-12'
_Q_HUGE = 'accepted weights, Q 1e12, R 1e-9'
_BYPASSED = 'cables 0.1 m too short, plausibility check bypassed'


def _hard_weights(nx, which):
    if which == _R_TINY:
        return (1e-3, 1e-3, 8e4) + (1e-3,) * (nx - 3), (1e-12, 1e-12)
    return (1e12,) * nx, (1e-9, 1e-9)


OUT_OF_ITERATIONS = [
    # formulation, backend, max_iter (None: the shipped 200), what makes the QP hard
    ('torque', 'daqp', None, _R_TINY),           # the shipped torque configuration
    # At 200 proxsuite solved every torque case tried; at 100 (10 outer iterations) it runs
    # out on R 1e-12 and still solves the presets (at 60 and below it fails them too).
    ('torque', 'proxsuite', 100, _R_TINY),
    ('velocity', 'daqp', None, _R_TINY),         # the shipped velocity configuration
    ('velocity', 'proxsuite', None, _Q_HUGE),
    ('velocity', 'proxsuite', None, _BYPASSED),  # the state that once took 40200 iterations
]


def _budget(s):
    """Most QP iterations one step may take (qp.py), and what bounds them."""
    st = s.mpc.cfg.solver
    if st.backend == 'proxsuite':
        # max(10, max_iter // 10) outer (ALM) iterations of up to min(max_iter, 50) inner; each
        # inner loop may run one more than its cap: 20 x 51 = 1020 for max_iter = 200.
        qs = s.mpc._qp._solver.settings
        assert qs.max_iter == max(10, st.max_iter // 10) and qs.max_iter_in == min(
            st.max_iter, 50)
        return qs.max_iter * (qs.max_iter_in + 1)
    # DAQP stops at iter_limit = max_iter; the torque formulation may try twice (on the
    # Cholesky factor, then the plain problem), both counted in the step's iterations.
    return st.max_iter * (2 if s.mpc.cfg.formulation == 'torque' else 1)


@pytest.mark.parametrize('form, backend, max_iter, hard', [
    pytest.param(*c, id=f'{c[0]}, {c[1]}, max_iter {c[2] or 200}: {c[3]}')
    for c in OUT_OF_ITERATIONS])
def test_a_qp_out_of_iterations_falls_back_within_its_budget(tmp_path, form, backend,
                                                             max_iter, hard):
    s = build_stack(formulation=form,
                    params_files=_config_files(tmp_path, form, backend, max_iter))
    cfg = s.mpc.cfg
    assert cfg.solver.backend == backend and (max_iter is None or cfg.solver.max_iter
                                              == max_iter)
    budget = _budget(s)
    # 'About 5 x max_iter' (doc/faults.md): 5 x max_iter plus one per outer iteration.
    assert budget <= 5 * cfg.solver.max_iter + max(1, cfg.solver.max_iter // 10)
    # On the way from 60 to 120 deg, swinging: the active set changes a lot.
    x = _state(s.p, math.radians(60.0), (6.0, 8.0), (0.01, -0.01, 2.0))
    tau = np.array([6.0, 8.0])
    ref = _ref(s, math.radians(120.0))
    for _ in range(3):
        ok = s.mpc.step(x, ref, tau)
        assert ok.status == MPCStatus.OK, ok.status     # a plan to fall back on
    if hard == _BYPASSED:
        s.mpc._plausible = lambda *a: True
        x = _far_outside(s, (0, 1), 0.1)
        tau = None
    else:
        s.mpc.request_weights(*_hard_weights(s.mpc.nx, hard))
    # The real solver runs out (nothing sabotaged): MAX_ITER, which the node counts as a
    # fallback (status != OK, test_the_node_counts_fallbacks_... below). On the bypassed
    # state proxsuite also declares some steps primal infeasible (after 300-700 iterations)
    # although the slack makes every such QP feasible: a fallback all the same.
    allowed = {MPCStatus.MAX_ITER}
    if hard == _BYPASSED:
        allowed.add(MPCStatus.INFEASIBLE)
    # Hp + 3 steps: the whole shifted plan, then hold. The bypassed state only 4: each of its
    # steps takes 0.1-0.5 s on proxsuite (the budget bounds iterations, not time).
    n = 4 if hard == _BYPASSED else s.mpc.hp + 3
    kinds, iterations, statuses, worst_s = [], [], [], 0.0
    for _ in range(n):
        t0 = time.perf_counter()
        res = s.mpc.step(x, ref, tau)
        worst_s = max(worst_s, time.perf_counter() - t0)
        assert res.status in allowed, (hard, res.status, res.iterations)
        _check_output(s, res)
        kinds.append(res.fallback)
        iterations.append(res.iterations)
        statuses.append(res.status)
    assert MPCStatus.MAX_ITER in statuses
    assert max(iterations) <= budget, (iterations, budget)
    if backend == 'daqp':
        assert min(iterations) >= cfg.solver.max_iter     # it did stop at its iter_limit
    # The documented fallback: the shifted previous plan while it lasts, then hold.
    assert kinds[:s.mpc.hp - 1] == ['shifted'] * min(n, s.mpc.hp - 1), kinds
    if n > s.mpc.hp - 1:
        assert kinds[s.mpc.hp - 1:] == ['hold'] * (n - s.mpc.hp + 1), kinds
        if form == 'velocity':
            assert not np.any(res.motor_velocity_command)     # holding still
        else:
            np.testing.assert_allclose(res.tension_setpoint, s.mpc._last_tau_sp)
    # The next solvable step is solved again.
    if hard == _BYPASSED:
        del s.mpc._plausible
        x, tau = _state(s.p, math.radians(60.0), (6.0, 8.0)), np.array([6.0, 8.0])
    else:
        s.mpc.request_mode('tracking')
    assert s.mpc.step(x, ref, tau).status == MPCStatus.OK
    print(f'{form}/{backend} max_iter {cfg.solver.max_iter}, {hard}: {len(kinds)} fallbacks '
          f'({statuses.count(MPCStatus.MAX_ITER)} MAX_ITER), iterations {min(iterations)}-'
          f'{max(iterations)} (budget {budget}), slowest step {worst_s * 1e3:.1f} ms')


def _sabotage(s, status, x_value=None):
    qp = s.mpc._qp

    def solve(H, g, C, l, u, x0=None, z0=None):  # noqa: E741
        x = np.full(qp.n, np.nan if x_value is None else x_value)
        return QPSolution(x, np.zeros(qp.n_in), status, 7)
    qp.solve = solve


@pytest.mark.parametrize('status, expect', [
    (QPStatus.MAX_ITER, MPCStatus.MAX_ITER),
    (QPStatus.PRIMAL_INFEASIBLE, MPCStatus.INFEASIBLE),
    (QPStatus.DUAL_INFEASIBLE, MPCStatus.INFEASIBLE),
    (QPStatus.NOT_FINITE, MPCStatus.NOT_FINITE),
    (QPStatus.ERROR, MPCStatus.SOLVER_ERROR),
])
def test_a_failed_solve_replays_the_shifted_plan_then_holds_never_nan(status, expect):
    for form in FORMULATIONS:
        s = build_stack(formulation=form)
        x = _state(s.p, math.pi / 2, (6.0, 6.0))
        ref = _ref(s, math.radians(100.0))
        for _ in range(3):
            ok = s.mpc.step(x, ref)
            assert ok.status == MPCStatus.OK
        _sabotage(s, status)
        kinds = []
        for _ in range(s.mpc.hp + 3):
            res = s.mpc.step(x, ref)
            assert res.status == expect
            _check_output(s, res)
            kinds.append(res.fallback)
        # The previous plan while it lasts (Hp - 1 steps), then hold.
        assert kinds[0] == 'shifted' and kinds[s.mpc.hp - 2] == 'shifted', (form, kinds)
        assert kinds[-1] == 'hold'
        if form == 'velocity':
            assert not np.any(res.motor_velocity_command)   # holding still = zero velocity
        else:
            np.testing.assert_allclose(res.tension_setpoint, s.mpc._last_tau_sp)


def test_solved_but_not_finite_is_caught(stack):
    s = build_stack(formulation=stack.mpc.cfg.formulation)
    x = _state(s.p, math.pi / 2, (6.0, 6.0))
    _sabotage(s, QPStatus.SOLVED, x_value=math.inf)
    res = s.mpc.step(x, _ref(s))
    # proxsuite said solved but x is inf: the plan must not be used.
    assert res.status != MPCStatus.OK or np.all(np.isfinite(res.u))
    _check_output(s, res)


@pytest.mark.parametrize('what', ['nan state', 'inf state', 'nan reference', 'short reference'])
def test_bad_inputs_to_the_core_hold_safely(stack, what):
    s = stack
    s.mpc.reset()
    x = _state(s.p, math.pi / 2, (6.0, 6.0))
    ref = _ref(s)
    if what == 'nan state':
        x[2] = math.nan
    elif what == 'inf state':
        x[3] = math.inf
    elif what == 'nan reference':
        ref[5, 2] = math.nan
    else:
        ref = ref[:-1]
    res = s.mpc.step(x, ref)
    assert res.status == MPCStatus.BAD_INPUT and res.fallback == 'hold'
    _check_output(s, res)


@pytest.fixture
def ctx():
    c = Context()
    rclpy.init(context=c, args=['--ros-args', '-r', '__ns:=/faults_solver'])
    yield c
    rclpy.try_shutdown(context=c)


def _captured_controller(ctx):
    """Return an mpc_controller whose set-points, step_info and diagnostics go to lists."""
    from tensegrity_mpc.nodes.mpc_controller import MPCController
    node = MPCController(context=ctx)
    sent, info, diags = [], [], []
    node._pub_cmd.publish = lambda m: sent.append(list(m.data))
    node._pub_info.publish = lambda m: info.append(list(m.data))
    node._pub_diag.publish = diags.append
    return node, sent, info, diags


def _js_at(k):
    return msgs.joint_state_msg(1.0 + 0.007 * k, math.pi / 2, [0.0, 0.0], 0.0, [0.0, 0.0],
                              [6.0, 6.0])


def test_the_node_counts_fallbacks_in_diagnostics_and_publishes_no_nan(ctx):
    node, sent, info, diags = _captured_controller(ctx)
    try:
        for k in range(3):
            node._on_measurement(_js_at(k))
        qp = node._mpc._qp
        qp.solve = lambda *a, **kw: QPSolution(np.full(qp.n, np.nan), np.zeros(qp.n_in),
                                               QPStatus.PRIMAL_INFEASIBLE, 3)
        for k in range(3, 60):
            node._on_measurement(_js_at(k))
        assert len(sent) == 60 and np.all(np.isfinite(sent))
        assert all(4.0 <= v <= 10.0 for s in sent for v in s)
        assert [row[4] for row in info[3:]] == [float(MPCStatus.INFEASIBLE)] * 57
        node._publish_diagnostics()
        st = diags[-1].status[0]
        values = {kv.key: kv.value for kv in st.values}
        assert values['fallbacks'] == '57' and values['status'] == str(int(MPCStatus.INFEASIBLE))
        assert diag.status_level(st) == diag.WARN and 'fallback' in st.message
    finally:
        node.destroy_node()


def test_an_exception_in_the_mpc_step_is_a_counted_fallback_not_a_crash(ctx):
    from tensegrity_mpc.nodes.mpc_controller import MPCController
    node = MPCController(context=ctx)
    sent = []
    node._pub_cmd.publish = lambda m: sent.append(list(m.data))
    try:
        js = msgs.joint_state_msg(1.0, math.pi / 2, [0.0, 0.0], 0.0, [0.0, 0.0], [6.0, 6.0])
        node._on_measurement(js)

        def boom(*a, **kw):
            raise np.linalg.LinAlgError('singular matrix')
        node._mpc._qp.solve = boom          # on the step's path, prepared ahead or not
        js2 = msgs.joint_state_msg(1.007, math.pi / 2, [0.0, 0.0], 0.0, [0.0, 0.0], [6.0, 6.0])
        node._on_measurement(js2)
        assert node._fallbacks == 1
        assert len(sent) == 2 and all(4.0 <= v <= 10.0 for v in sent[-1])
    finally:
        node.destroy_node()


def test_an_accepted_weight_set_that_no_qp_finishes_is_a_counted_fallback_in_the_node(ctx):
    # The shipped controller (torque, DAQP): R 1e-12 passes the parameter check (R > 0) but
    # every QP then stops at its iteration limit. Counted and visible, set-points stay safe.
    from rclpy.parameter import Parameter

    node, sent, info, diags = _captured_controller(ctx)
    try:
        node._on_reference(msgs.trajectory_msg([0.0, 0.5], ['theta'],
                                             np.radians([[90.0], [120.0]])))
        for k in range(5):
            node._on_measurement(_js_at(k))
        res = node.set_parameters([Parameter('r_diag', Parameter.Type.DOUBLE_ARRAY,
                                             [1e-12, 1e-12])])
        assert res[0].successful, res[0].reason
        for k in range(5, 60):
            node._on_measurement(_js_at(k))
        budget = 2 * node._cfg.solver.max_iter
        assert [int(row[4]) for row in info[5:]] == [int(MPCStatus.MAX_ITER)] * 55
        assert all(row[3] <= budget for row in info), max(row[3] for row in info)
        assert len(sent) == 60 and all(4.0 <= v <= 10.0 for s in sent for v in s)
        node._publish_diagnostics()
        st = diags[-1].status[0]
        values = {kv.key: kv.value for kv in st.values}
        assert values['fallbacks'] == '55' and diag.status_level(st) == diag.WARN
        assert 'fallback' in st.message
    finally:
        node.destroy_node()


@pytest.mark.parametrize('form', ['torque', 'velocity'])
@pytest.mark.parametrize('max_iter', [30, 60])
def test_a_small_proxsuite_budget_still_solves_ordinary_tracking_qps(tmp_path, form,
                                                                     max_iter):
    # With max_iter // 10 outer iterations (3 or 6 here) proxsuite ran out on the presets'
    # ordinary QPs: a small budget turned normal tracking into fallbacks.
    s = build_stack(formulation=form,
                    params_files=_config_files(tmp_path, form, 'proxsuite', max_iter))
    assert s.mpc._qp._solver.settings.max_iter == 10
    x = _state(s.p, math.radians(60.0), (6.0, 8.0), (0.01, -0.01, 2.0))
    tau = np.array([6.0, 8.0])
    ref = _ref(s, math.radians(120.0))
    statuses = [s.mpc.step(x, ref, tau).status for _ in range(5)]
    assert statuses == [MPCStatus.OK] * 5, statuses
