# SPDX-License-Identifier: Apache-2.0
"""Smoke test of bench/: every benchmark runs in its tiny configuration and writes the schema.

No timing assertions: the numbers depend on the machine and its load.
"""

import json
import os
from pathlib import Path
import subprocess
import sys

import pytest

REPO = Path(__file__).resolve().parents[2]
MACHINE_KEYS = {'cpu_model', 'cores', 'python', 'numpy', 'blas', 'load_average', 'date'}
STAT_KEYS = {'p50', 'p99', 'max'}
STAGES = ('linearise_ms', 'condense_ms', 'qp_ms', 'total_ms')


def _run(name: str, out: Path, *extra: str, timeout: float = 240.0) -> dict:
    env = dict(os.environ, OPENBLAS_NUM_THREADS='1', OMP_NUM_THREADS='1',
               ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
    proc = subprocess.run([sys.executable, '-m', f'bench.{name}', '--quick', '--out-dir',
                           str(out), *extra], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=timeout)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    doc = json.loads((out / f'{name}.json').read_text())
    assert doc['benchmark'] == name
    assert MACHINE_KEYS <= set(doc['machine'])
    assert doc['machine']['cores'] >= 1
    assert isinstance(doc['machine']['blas'], list)
    assert len(doc['machine']['load_average']) == 3
    assert isinstance(doc['results'], dict)
    assert name in proc.stdout        # the human table names the output file
    return doc['results']


def _is_stats(d: dict) -> bool:
    return STAT_KEYS <= set(d) and all(d[k] is None or isinstance(d[k], (int, float))
                                       for k in STAT_KEYS)


@pytest.fixture(scope='module')
def out(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp('bench')


def test_mpc_step_schema(out):
    r = _run('mpc_step', out)
    for hp in ('hp10', 'hp40'):
        entry = r['torque'][hp]
        for stage in STAGES:
            assert _is_stats(entry[stage]), (hp, stage, entry[stage])
            assert _is_stats(entry['cpu'][stage])
        assert entry['steps'] > 0
        assert entry['total_ms']['p50'] > 0.0
    vel = r['velocity']
    assert vel.get('absent') is True or _is_stats(vel['hp40']['total_ms'])
    blas = r['blas_threads']
    assert _is_stats(blas['threads_one']['total_ms'])
    assert _is_stats(blas['threads_default']['total_ms'])
    assert 'total_p50' in blas['ratio_default_over_one']
    assert r['sequence']['recorded_steps'] > 0
    assert 'contaminated' in r['load']


def test_qp_solvers_schema(out):
    r = _run('qp_solvers', out)
    assert r['qps'] > 0
    for name in ('proxsuite_warm', 'proxsuite_cold', 'daqp', 'osqp', 'quadprog'):
        s = r['solvers'][name]
        assert _is_stats(s['time_ms'])
        assert STAT_KEYS <= set(s['iterations'])
        assert s['failed'] == 0
        # Same tolerance, same problem: every solver finds the same minimiser.
        assert s['max_deviation_vs_quadprog'] < 1e-3


def test_sim_speed_schema(out):
    r = _run('sim_speed', out)
    assert r['lockstep']['total']['real_time_factor'] > 0.0
    assert r['plant']['real_time_factor'] > 0.0
    assert _is_stats(r['plant']['step_plus_measure_ms'])
    assert 'mpc_step' in r['breakdown']['stages']


@pytest.mark.graph
def test_emulated_rig_schema(out):
    r = _run('emulated_rig', out)
    for config in ('shipped', 'upstream_pc_bus'):
        c = r[config]
        assert c['cycles'] > 50, c            # 1 s of 7 ms SYNCs
        assert _is_stats(c['answer_ms']) and _is_stats(c['first_answer_ms'])
        assert 0.0 <= c['after_3ms_share'] <= c['after_2ms_share'] <= 1.0
        assert c['cpu_per_cycle_ms'] > 0.0
    assert set(r['ratio_upstream_over_shipped']) == {'answer_p50', 'answer_p99'}
    assert _is_stats(r['python_loop_ms'])


def test_loop_latency_schema(out):
    # one configuration, the hog's (its start, its core and its stop are the extra code;
    # a graph start is most of the test's time)
    r = _run('loop_latency', out, '--duration', '2', '--executors', 'single', '--hog', 'on')
    assert list(r['configs']) == ['single_hog']
    for label in ('single_hog',):
        c = r['configs'][label]
        assert 'error' not in c, c.get('error')
        assert c['samples'] > 0
        for key in ('latency_ms', 'jitter_ms', 'sample_period_ms', 'mpc_step_ms'):
            assert _is_stats(c[key]), key
        assert isinstance(c['deadline_misses'], int)
        assert set(c['exit_codes'].values()) <= {0}
        from bench.loop_latency import STAGES
        assert list(c['stages_ms']) == list(STAGES)


def test_the_stages_of_the_loop_add_up_to_the_plants_stamp_to_command_median():
    from bench.loop_latency import STAGES, stages_ms
    node = {'plant_sim.stamp_latency_median_ms': 3.5, 'plant_sim.latency_median_ms': 2.9,
            'mpc_controller.input_latency_median_ms': 1.2,
            'mpc_controller.setpoint_latency_median_ms': 2.7,
            'tension_loop.latency_median_ms': 3.2}
    st = stages_ms(node)
    assert sum(st.values()) == pytest.approx(3.5)
    assert st[STAGES[0]] == pytest.approx(0.6) and st[STAGES[2]] == pytest.approx(1.5)
    # a node that did not report leaves its two stages open, not a wrong figure
    del node['tension_loop.latency_median_ms']
    st = stages_ms(node)
    assert st[STAGES[3]] is None and st[STAGES[4]] is None
    assert st[STAGES[2]] == pytest.approx(1.5)
