# SPDX-License-Identifier: Apache-2.0
"""Fault suite, parameters: every parameter of every node refuses bad values, atomically.

In-process (own rclpy Context, callbacks and ``set_parameters`` called directly) for breadth;
the real SetParameters service path under load is in test_faults_graph.py. Extends
test_nodes_inprocess.py (a few mpc_controller values) and test_graph_sim.py (refusals over
the service).
"""

import math
from pathlib import Path
import random
import subprocess
import tempfile

from graph_probe import fresh_domain_id
import numpy as np
import pytest
import rclpy
from rclpy.context import Context
from rclpy.exceptions import ParameterException
from rclpy.parameter import Parameter

from tensegrity_mpc.config import load_params
from tensegrity_mpc.experiments.graph_runner import node_command, ros_env
from tensegrity_mpc.model import ConfigError
from tensegrity_mpc.ros import messages as msgs
from tensegrity_mpc.ros import params as ros_params


@pytest.fixture
def ctx(tmp_path):
    c = Context()
    rclpy.init(context=c, args=['--ros-args', '-r', '__ns:=/faults_params'])
    c.scratch = tmp_path            # where a recorder or experiment node writes (pytest's)
    yield c
    rclpy.try_shutdown(context=c)


def _make(name, ctx, overrides=()):
    kw = {'context': ctx, 'parameter_overrides': list(overrides)}
    if name == 'plant_sim':
        from tensegrity_sim.plant_sim import PlantSim
        return PlantSim(**kw)
    if name == 'mpc_controller':
        from tensegrity_mpc.nodes.mpc_controller import MPCController
        return MPCController(**kw)
    if name == 'tension_loop':
        from tensegrity_mpc.nodes.tension_loop import TensionLoop
        return TensionLoop(**kw)
    if name == 'hw_interface':
        from tensegrity_hw.hw_interface import HwInterface
        kw['parameter_overrides'] = [Parameter('emulate_devices', value=False),
                                     Parameter('autostart', value=False)] + list(overrides)
        return HwInterface(**kw)
    if name == 'recorder':
        from tensegrity_mpc.nodes.recorder import Recorder
        bag = Path(tempfile.mkdtemp(dir=ctx.scratch)) / 'bag'
        kw['parameter_overrides'] = [Parameter('output', value=str(bag))] + list(overrides)
        return Recorder(**kw)
    if name == 'experiment':
        from tensegrity_mpc.nodes.experiment import ExperimentNode
        out = Path(tempfile.mkdtemp(dir=ctx.scratch)) / 'run.npz'
        kw['parameter_overrides'] = [Parameter('output', value=str(out))] + list(overrides)
        return ExperimentNode(**kw)
    raise KeyError(name)


def _running(node):
    """Return what the node runs with (compared before/after a refused set)."""
    n = node.get_name()
    if n == 'plant_sim':
        return (node._vmax, node._watchdog_cycles, node._guard, node._catch_up_max)
    if n == 'mpc_controller':
        return (node._mpc.weights, node._mpc.pending, node._mpc.mode, node._stale_cycles)
    if n == 'tension_loop':
        return (node._timeout, node._tau_lo, node._tau_hi, node._tc.cfg)
    if n == 'recorder':
        return (node.output, node._flush_period, node._queue.maxsize, node._snapshot_nodes)
    if n == 'experiment':
        return (node._exp.name, node._exp.duration, node._output, node._lead, node._tail)
    return (node._cfg,)


def _same(a, b):
    if isinstance(a, float) and isinstance(b, float):
        return a == b or (math.isnan(a) and math.isnan(b))
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        return len(a) == len(b) and all(_same(x, y) for x, y in zip(a, b, strict=True))
    return a == b


def _bad_values(value, live):
    """Yield (label, value) pairs that must be refused for a parameter with this default."""
    if isinstance(value, bool):
        yield 'string for bool', 'yes'
        yield 'int for bool', 1
        return
    if isinstance(value, int):
        yield 'string for int', 'x'
        yield 'double for int', 1.5
        yield 'negative', -1
        yield 'huge', 10 ** 12
        return
    if isinstance(value, float):
        yield 'string for double', 'x'
        yield 'array for double', [value]
        yield 'nan', math.nan
        yield 'inf', math.inf
        yield '-inf', -math.inf
        yield 'negative', -1.0
        return
    if isinstance(value, str):
        yield 'int for string', 3
        if live:
            yield 'unknown value', 'no_such_value'
        return
    if isinstance(value, list) and value and isinstance(value[0], float):
        yield 'string for array', 'x'
        yield 'scalar for array', 1.0
        yield 'one too many', list(value) + [1.0]
        yield 'one too few', list(value)[:-1]
        yield 'nan entry', [math.nan] + list(value)[1:]
        yield 'inf entry', [math.inf] + list(value)[1:]
        yield 'negative entry', [-1.0] + list(value)[1:]
        yield 'all zero', [0.0] * len(value)
        return
    if isinstance(value, list):
        yield 'string for array', 'x'
        yield 'scalar for array', 1.0
        return
    yield 'string', 'x'


# Bad-looking values that are legitimate for a live parameter (documented, not refused).
VALID_ANYWAY = {
    ('mpc_controller', 'q_diag', 'all zero'),       # Q >= 0: a zero weight ignores a state
}

NODES = ('plant_sim', 'mpc_controller', 'tension_loop', 'hw_interface', 'recorder',
         'experiment')


@pytest.mark.parametrize('node_name', NODES)
def test_every_parameter_refuses_bad_values_with_a_reason_and_keeps_running_values(
        ctx, node_name):
    node = _make(node_name, ctx)
    tried = refused = 0
    try:
        params = {name: p.value for name, p in node._parameters.items()}
        assert len(params) > 3
        for name, value in sorted(params.items()):
            desc = node.describe_parameter(name)
            value = list(value) if isinstance(value, (list, tuple, np.ndarray)) else value
            for label, bad in _bad_values(value, not desc.read_only):
                if (node_name, name, label) in VALID_ANYWAY:
                    continue
                before_param = node.get_parameter(name).value
                before = _running(node)
                res = node.set_parameters([Parameter(name, value=bad)])[0]
                tried += 1
                assert not res.successful, f'{node_name}.{name} accepted {label} {bad!r}'
                assert res.reason, f'{node_name}.{name}: refusal without a reason'
                refused += 1
                after_param = node.get_parameter(name).value
                assert _same(list(after_param) if isinstance(after_param, (list, tuple,
                             np.ndarray)) else after_param,
                             list(before_param) if isinstance(before_param, (list, tuple,
                             np.ndarray)) else before_param), (node_name, name, label)
                assert _running(node) == before, (node_name, name, label)
        print(f'{node_name}: {refused}/{tried} bad parameter values refused')
        if isinstance(node, ros_params.CountsRefusedSets):   # the live nodes count every refusal
            assert node.rejected_parameter_sets == refused
    finally:
        node.destroy_node()


@pytest.mark.parametrize('name, value, words', [
    ('mode', 'fast', ['fast', 'tracking']),
    ('q_diag', [1.0] * 5, ['q_diag', '6']),
    ('q_diag', [1.0, -1.0, 1.0, 1.0, 1.0, 1.0], ['q_diag[1]', '-1']),
    ('q_diag', [1.0, 1.0, math.nan, 1.0, 1.0, 1.0], ['q_diag[2]', 'finite']),
    ('r_diag', [0.0, 9.0e8], ['r_diag[0]', '> 0']),
    ('r_diag', [9.0e8, math.inf], ['r_diag[1]', 'finite']),
    ('stale_cycles', 0, ['stale_cycles']),
    ('horizon_p', 400, ['read-only']),
    ('horizon_u', 50, ['read-only']),
    ('limits.tau_min', 12.0, ['read-only']),
    ('formulation', 'quadratic', ['read-only']),
    ('sample_time', 0.0, ['read-only']),
])
def test_mpc_controller_refusals_name_the_value(ctx, name, value, words):
    node = _make('mpc_controller', ctx)
    try:
        res = node.set_parameters([Parameter(name, value=value)])[0]
        assert not res.successful
        for w in words:
            assert w in res.reason, res.reason
    finally:
        node.destroy_node()


def test_an_atomic_set_with_one_bad_member_changes_nothing(ctx):
    node = _make('mpc_controller', ctx)
    try:
        w0, q0 = node._mpc.weights, list(node.get_parameter('q_diag').value)
        res = node.set_parameters_atomically([
            Parameter('mode', value='stiffness'),
            Parameter('r_diag', value=[1.0, -5.0])])
        assert not res.successful and 'r_diag' in res.reason
        assert node.get_parameter('mode').value == 'tracking'
        assert list(node.get_parameter('q_diag').value) == q0
        assert node._mpc.pending is None and node._mpc.weights == w0
    finally:
        node.destroy_node()


def test_plant_sim_tension_guard_band_is_cross_checked(ctx):
    node = _make('plant_sim', ctx)
    try:
        g0 = node._guard
        res = node.set_parameters([Parameter('tension_guard.tau_min', value=20.0)])[0]
        assert not res.successful and 'tau_min' in res.reason, res.reason
        res = node.set_parameters([Parameter('tension_guard.gain', value=math.nan)])[0]
        assert not res.successful and 'gain' in res.reason, res.reason
        assert node._guard == g0
        res = node.set_parameters([Parameter('tension_guard.tau_max', value=16.0)])[0]
        assert res.successful and node._guard.tau_max == 16.0
    finally:
        node.destroy_node()


@pytest.mark.parametrize('node_name, overrides, words', [
    ('mpc_controller', [('horizon_p', 0)], ['horizon_p']),
    ('mpc_controller', [('horizon_u', 41)], ['horizon_u', 'horizon_p']),
    ('mpc_controller', [('limits.tau_min', 10.0), ('limits.tau_max', 4.0)], ['tau_min']),
    ('mpc_controller', [('limits.tau_max', math.nan)], ['tau_max']),
    ('mpc_controller', [('formulation', 'quadratic')], ['formulation']),
    ('mpc_controller', [('mode', 'fast')], ['mode']),
    ('mpc_controller', [('q_diag', [1.0] * 7)], ['q_diag']),
    ('mpc_controller', [('r_diag', [0.0, 1.0])], ['r_diag']),
    ('mpc_controller', [('sample_time', math.nan)], ['sample_time']),
    ('mpc_controller', [('solver.max_iter', 0)], ['max_iter']),
    ('mpc_controller', [('stale_cycles', 0)], ['stale_cycles']),
    ('tension_loop', [('kp', -1.0)], ['kp']),
    ('tension_loop', [('ki', math.nan)], ['ki']),
    ('tension_loop', [('max_motor_velocity', 0.0)], ['max_motor_velocity']),
    ('tension_loop', [('limits.tau_min', 10.0), ('limits.tau_max', 10.0)], ['tau_min']),
    ('tension_loop', [('setpoint_timeout_cycles', 0)], ['setpoint_timeout_cycles']),
    ('plant_sim', [('watchdog_cycles', 0)], ['watchdog_cycles']),
    ('plant_sim', [('tension_guard.tau_min', 20.0)], ['tau_min']),
    ('plant_sim', [('profile', 'perfect')], ['profile']),
    ('plant_sim', [('max_motor_velocity', -1.0)], ['max_motor_velocity']),
    # a queue of 0 is unbounded, a flush period <= 0 stopped the writer thread (bag lost)
    ('recorder', [('queue_size', 0)], ['queue_size']),
    ('recorder', [('flush_period', 0.0)], ['flush_period']),
    ('recorder', [('flush_period', -1.0)], ['flush_period']),
    ('recorder', [('flush_period', math.nan)], ['flush_period']),
    ('recorder', [('snapshot_nodes', ['mpc_controller', 'tension loop'])], ['snapshot_nodes']),
    ('recorder', [('run_info', '[1, 2]')], ['run_info']),
    ('experiment', [('experiment', 'track_2s')], ['track_2s', 'track_5s']),
    ('experiment', [('controller', '')], ['controller']),
    ('experiment', [('lead', -0.1)], ['lead']),
    ('experiment', [('source', 'lab')], ['source']),
    ('experiment', [('horizon_p', 0)], ['horizon']),
    ('experiment', [('experiment', 'stiffness_probe'), ('experiment_args', '{"levels": 0}')],
     ['levels']),
    ('experiment', [('experiment', 'stiffness_probe'),
                    ('experiment_args', '{"step_time": 1e9}')], ['3600']),
    ('experiment', [('experiment_args', '{"levels": 2}')], ['stiffness_probe']),
    ('hw_interface', [('boot_timeout', -1.0)], ['boot_timeout']),
    ('hw_interface', [('state_timeout', math.nan)], ['state_timeout']),
    # a PC heartbeat slower than the drives' consumer time faults them at once
    ('hw_interface', [('master_heartbeat_ms', 150)], ['master_heartbeat_ms', '100']),
    ('hw_interface', [('master_heartbeat_ms', 0)], ['master_heartbeat_ms']),
    ('hw_interface', [('sensor_node_id', 0)], ['sensor_node_id']),
    ('hw_interface', [('cycle_priority', 120)], ['cycle_priority']),
    ('hw_interface', [('drives.mode', 7)], ['mode']),
    ('hw_interface', [('rx_window', 0.007)], ['rx_window']),
    # NaN compares False and inf is never reached: either would switch a trip off silently
    ('hw_interface', [('safety.heartbeat_factor', math.nan)], ['heartbeat_factor']),
    ('hw_interface', [('safety.heartbeat_factor', math.inf)], ['heartbeat_factor']),
    ('hw_interface', [('safety.tau_overload', math.inf)], ['tau_overload']),
    ('hw_interface', [('safety.theta_max', math.nan)], ['theta_max']),
    ('hw_interface', [('safety.swing_angle_margin', math.nan)], ['swing_theta']),
    ('plant_sim', [('initial_tau', [100.0, 100.0])], ['initial_tau']),
])
def test_a_bad_parameter_file_is_refused_at_start_naming_the_value(ctx, node_name, overrides,
                                                                   words):
    prms = [Parameter(n, value=v) for n, v in overrides]
    with pytest.raises((ConfigError, ParameterException, ValueError)) as info:
        node = _make(node_name, ctx, prms)
        node.destroy_node()
    text = str(info.value)
    for w in words:
        assert w in text, text


def _preset(mode):
    w = load_params('mpc_controller')['presets'][mode]
    return [float(v) for v in w['q_diag']], [float(v) for v in w['r_diag']]


def test_hundreds_of_sets_between_steps_are_never_half_applied(ctx):
    """Random valid and invalid sets between MPC steps: parameters == weights in use."""
    node = _make('mpc_controller', ctx)
    modes_pub = [node._mode_published]
    node._pub_mode.publish = lambda msg: modes_pub.append(msg.data)
    node._pub_cmd.publish = lambda msg: None
    rng = random.Random(8)
    presets = sorted(node._cfg.presets)
    accepted = refused = 0
    try:
        t = 1.0
        for i in range(300):
            kind = rng.choice(['mode', 'mode', 'q', 'r', 'qr', 'mode+q', 'bad'])
            q_ok = [rng.choice([1e-3, 1.0, 8e4, 2e5]) for _ in range(6)]
            r_ok = [rng.choice([7e7, 9e8]) for _ in range(2)]
            if kind == 'mode':
                prms = [Parameter('mode', value=rng.choice(presets + ['bogus']))]
            elif kind == 'q':
                prms = [Parameter('q_diag', value=q_ok)]
            elif kind == 'r':
                prms = [Parameter('r_diag', value=r_ok)]
            elif kind == 'qr':
                prms = [Parameter('q_diag', value=q_ok), Parameter('r_diag', value=r_ok)]
            elif kind == 'mode+q':
                prms = [Parameter('mode', value=rng.choice(presets)),
                        Parameter('q_diag', value=q_ok)]
            else:
                prms = [Parameter('q_diag', value=q_ok),
                        Parameter('r_diag', value=rng.choice([[0.0, 1.0], [1.0, math.nan],
                                                              [1.0]]))]
            res = node.set_parameters_atomically(prms)
            expect_ok = not (kind == 'bad' or (kind == 'mode' and prms[0].value == 'bogus'))
            assert res.successful == expect_ok, (i, kind, res.reason)
            accepted += res.successful
            refused += not res.successful
            if rng.random() < 0.7:
                t += 0.007
                node._step(msgs.joint_state_to_sample(msgs.joint_state_msg(
                    t, math.pi / 2, [0.0, 0.0], 0.0, [0.0, 0.0], [6.0, 6.0])))
                q = tuple(node.get_parameter('q_diag').value)
                r = tuple(node.get_parameter('r_diag').value)
                assert node._mpc.pending is None
                assert node._mpc.weights == (q, r), i      # param get shows what is in use
                mode = node.get_parameter('mode').value
                if node._mpc.mode != 'custom':
                    assert node._mpc.mode == mode
                    assert (list(q), list(r)) == _preset(mode), i
                assert modes_pub[-1] == node._mpc.mode     # the latched mode topic agrees
                assert node._status == 0, 'a weight change made the QP fall back'
        assert accepted > 150 and refused > 30
        assert node.rejected_parameter_sets == refused        # counted in diagnostics
    finally:
        node.destroy_node()


@pytest.mark.parametrize('node_name, arg, words', [
    ('plant_sim', 'watchdog_cycles:=0', ['watchdog_cycles']),
    ('mpc_controller', 'horizon_u:=41', ['horizon_u']),
    ('tension_loop', 'kp:=-1.0', ['kp']),
    ('recorder', 'flush_period:=0.0', ['flush_period']),
    ('experiment', 'experiment:=track_2s', ['track_2s']),
    ('hw_interface', 'boot_timeout:=-1.0', ['boot_timeout']),
    ('hw_interface', 'drives.mode:=7', ['mode', '7']),
    # refused by the model's classes (plain ValueError) while the node is built
    ('mpc_controller', 'reference.pretension:=-1.0', ['pretension']),
    ('plant_sim', 'initial_tau:=[-5.0, 5.0]', ['initial_tau']),
])
def test_a_node_started_with_a_bad_value_exits_2_with_one_line_naming_it(tmp_path, node_name,
                                                                          arg, words):
    # What `ros2 run tensegrity_mpc NODE --ros-args -p ...` shows a user: the reason, no
    # traceback, exit 2 (a launch file sees the node die at once, not hang half configured).
    cmd = node_command(node_name) + ['--ros-args', '-p', arg]
    if node_name == 'recorder':
        cmd += ['-p', f'output:={tmp_path / "bag"}']
    proc = subprocess.run(cmd, env=ros_env(fresh_domain_id()), cwd=tmp_path,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, (proc.returncode, proc.stderr[-2000:])
    assert 'Traceback' not in proc.stderr, proc.stderr[-2000:]
    line = [ln for ln in proc.stderr.splitlines() if 'configuration error' in ln]
    assert len(line) == 1, proc.stderr[-2000:]
    for w in words:
        assert w in line[0], line[0]


def test_a_misspelt_parameter_is_reported_not_silently_ignored(ctx):
    # ROS ignores overrides for undeclared names; a typo in a parameter file would leave the
    # default in force without a word. The mechanism file's /** names feed every node.
    node = _make('tension_loop', ctx, [Parameter('kp_gain', value=3.0),
                                       Parameter('setpoint_timeout_cycle', value=9),
                                       Parameter('mechanism.L', value=0.05),
                                       Parameter('kp', value=2.0)])
    try:
        assert ros_params.unknown_overrides(node) == ['kp_gain', 'setpoint_timeout_cycle']
        logged = []
        node.get_logger().warning = logged.append
        ros_params.warn_unknown_overrides(node)
        assert len(logged) == 1
        assert 'setpoint_timeout_cycle (did you mean setpoint_timeout_cycles?)' in logged[0]
        assert 'kp_gain' in logged[0]
    finally:
        node.destroy_node()
