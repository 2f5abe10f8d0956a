# SPDX-License-Identifier: Apache-2.0
"""The sweep: many plants in parallel, equal to one at a time, reproducible by its commands."""

import csv
import math
import shlex

import pytest

from tensegrity_mpc.experiments import runner, sweep
from tensegrity_sim import variation as V


def small_tasks():
    variations = sweep.grid([V.parse_axis('k=-5%'), V.parse_axis('offset1=0.1')], 'oat')
    return sweep.tasks(['track_1s'], ['torque', 'velocity'], [0, 1], variations)


def test_seed_lists_and_ranges_parse():
    assert sweep.parse_seeds('0-3,7,2') == [0, 1, 2, 3, 7]
    with pytest.raises(ValueError, match='seed'):
        sweep.parse_seeds('3-1')
    with pytest.raises(ValueError, match='seeds are'):
        sweep.parse_seeds('a-b')


def test_grid_one_at_a_time_and_full():
    axes = [V.parse_axis('k=-5%,+5%'), V.parse_axis('m=10%')]
    oat = sweep.grid(axes, 'oat')
    assert oat == [{}, {'k': -0.05}, {'k': 0.05}, {'m': 0.1}]
    full = sweep.grid(axes, 'full')
    assert full == [{'k': -0.05, 'm': 0.1}, {'k': 0.05, 'm': 0.1}]


@pytest.mark.parametrize('spec, match', [
    ('kk=1', 'unknown plant variation'), ('k=abc', 'not a number'), ('k', 'NAME=V1'),
    ('k=80%', 'relative error'), ('delay=1.5', 'samples'), ('bandwidth=-1', '> 0'),
])
def test_bad_variations_are_refused_with_the_reason(spec, match):
    with pytest.raises(Exception, match=match):
        name, texts = V.parse_axis(spec)
        V.resolve(dict.fromkeys([name], texts[0]))


def test_percentages_of_absolute_values_refer_to_the_configured_value():
    from tensegrity_sim.plant import DriveConfig
    v = V.resolve({'bandwidth': '-25%', 'k': '-5%', 'offset': '0.1'}, DriveConfig())
    assert v == {'bandwidth': 300.0, 'k': -0.05, 'offset': 0.1}


@pytest.mark.slow
def test_pool_of_two_equals_serial_and_order_does_not_matter():
    tl = small_tasks()
    serial = sweep.run(tl, jobs=1)
    pooled = sweep.run(list(reversed(tl)), jobs=2)
    assert len(serial) == len(tl) == 12
    assert sweep.comparable(serial) == sweep.comparable(pooled)


def test_a_run_is_deterministic_per_seed_and_variation():
    t = sweep.Task('track_1s', 'torque', 3, (('k', -0.05),))
    a, b = sweep.run_task(t), sweep.run_task(t)
    assert sweep.comparable([a]) == sweep.comparable([b])
    other = sweep.run_task(t._replace(variation=(('k', 0.05),)))
    assert other['rmse_deg'] != a['rmse_deg']


def test_variation_sets_exactly_what_it_names_and_keeps_the_rest_of_the_seed():
    from tensegrity_mpc.experiments.lockstep import build_stack
    base = build_stack(4).plant.mismatch
    var = build_stack(4, variation={'k': 0.05, 'offset2': -0.1, 'gain': 0.01}).plant.mismatch
    assert var['param_rel_error']['k'] == 0.05
    assert var['param_rel_error']['m'] == base['param_rel_error']['m']
    assert var['force_offset'] == [base['force_offset'][0], -0.1]
    assert var['force_gain'] == [1.01, 1.01]
    assert var['coulomb_torque'] == base['coulomb_torque']


@pytest.mark.slow
def test_cli_writes_table_report_plots_and_worst_case_commands_that_reproduce(tmp_path, capsys):
    out = tmp_path / 'sw'
    rc = runner.main(['sweep', 'track_1s', '--seeds', '0-1', '--vary', 'k=-5%',
                      '--formulation', 'torque', '--jobs', '2', '--quiet', '--out', str(out)])
    assert rc == 0
    rows = list(csv.DictReader(open(out / 'sweep.csv')))
    assert len(rows) == 4
    for f in ('report.md', 'rmse.png', 'static.png', 'tensions.png'):
        assert (out / f).stat().st_size > 0
    report = (out / 'report.md').read_text()
    assert '## Worst cases' in report
    line = next(ln for ln in report.splitlines() if 'largest RMSE' in ln)
    cmd = line.split('`')[1]
    worst = max(rows, key=lambda r: float(r['rmse_deg']))
    # the command, run as written (but for the output directory), gives the same RMSE
    argv = shlex.split(cmd)[1:] + ['--quiet', '--out', str(tmp_path / 'one')]
    capsys.readouterr()
    assert runner.main(argv) == 0
    import json
    m = json.loads((tmp_path / 'one' / 'metrics.json').read_text())
    assert math.isclose(m['experiments']['track_1s']['rmse_deg'], float(worst['rmse_deg']),
                        rel_tol=1e-12)


def test_vary_on_the_single_command_needs_one_value_and_lockstep(capsys):
    assert runner.main(['track_1s', '--lockstep', '--vary', 'k=-5%,5%']) == 2
    assert 'one value here' in capsys.readouterr().err
    assert runner.main(['track_1s', '--vary', 'k=-5%']) == 2
    assert 'needs --lockstep' in capsys.readouterr().err


@pytest.mark.slow
def test_dask_cluster_gives_the_local_results():
    distributed = pytest.importorskip('distributed')
    tl = small_tasks()[:4]
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  host='127.0.0.1', dashboard_address=None) as cluster:
        remote = sweep.run(tl, scheduler=cluster.scheduler_address)
    assert sweep.comparable(remote) == sweep.comparable(sweep.run(tl, jobs=1))
